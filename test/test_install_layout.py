"""The installed package has the ROS 2 layout that ``ros2 run`` and the ament index rely on.

Checked for the installation that this Python sees (``pip install .`` into the venv running
the tests, or a colcon install prefix on ``PYTHONPATH``):

* ``share/ament_index/resource_index/packages/formation_control`` (the package marker),
* ``share/formation_control/package.xml`` and ``share/formation_control/config/``,
* an executable ``lib/formation_control/<name>`` for every console script, and for pip installs
  a launcher there whose target ``bin/<name>`` exists.

Also checks that README.md's two commands share one set-up.
"""

from importlib import metadata
import os
from pathlib import Path
import re
import sys

import pytest

PACKAGE = 'formation_control'
ROOT = Path(__file__).resolve().parents[1]
NODES = ('unicycle_sim', 'leader_trajectory', 'follower_controller', 'recorder')
CONSOLE_SCRIPTS = NODES + ('formation-run', 'formation-paper', 'formation-analyze',
                           'formation-replay', 'formation-bench')
LAUNCHER_MARKER = 'formation_control ros2-run launcher'


def _installed_distribution():
    """Return the installed distribution, ignoring build metadata in the source tree.

    ``python -m pytest`` puts the repository root on ``sys.path``, where an in-tree build
    leaves ``formation_control.egg-info``: that one is not an installation.
    """
    for dist in metadata.distributions(name=PACKAGE):
        location = Path(dist.locate_file('')).resolve()
        if location != ROOT and ROOT not in location.parents:
            return dist
    return None


@pytest.fixture(scope='module')
def distribution():
    dist = _installed_distribution()
    if dist is None:
        pytest.skip(f'{PACKAGE} is not installed (run the README test command)')
    return dist


@pytest.fixture(scope='module')
def prefix(distribution):
    """Install prefix: <prefix>/lib/pythonX.Y/site-packages holds the distribution."""
    site_packages = Path(distribution.locate_file('')).resolve()
    found = site_packages.parents[2]
    if (distribution.read_text('INSTALLER') or '').strip() == 'pip':
        assert found == Path(sys.prefix).resolve(), (found, sys.prefix)
    return found


def test_ament_index_marker(prefix):
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE
    assert marker.is_file(), marker


def test_share_package_xml_and_config(prefix):
    share = prefix / 'share' / PACKAGE
    assert (share / 'package.xml').is_file()
    assert f'<name>{PACKAGE}</name>' in (share / 'package.xml').read_text()
    assert (share / 'config').is_dir()
    source_config = sorted(p.relative_to(ROOT / 'config').as_posix()
                           for p in (ROOT / 'config').rglob('*')
                           if p.is_file() and not p.name.startswith('.'))
    missing = [name for name in source_config if not (share / 'config' / name).is_file()]
    assert not missing, f'config files not installed (reinstall the package?): {missing}'


def test_console_scripts_declared(distribution):
    declared = {ep.name for ep in distribution.entry_points if ep.group == 'console_scripts'}
    assert declared == set(CONSOLE_SCRIPTS)


@pytest.mark.parametrize('name', CONSOLE_SCRIPTS)
def test_ros2_run_executable(prefix, name):
    executable = prefix / 'lib' / PACKAGE / name
    assert executable.is_file(), f'{executable} missing: `ros2 run {PACKAGE} {name}` fails'
    assert os.access(executable, os.X_OK), f'{executable} is not executable'
    text = executable.read_text(errors='replace')
    if LAUNCHER_MARKER in text:  # pip install: the launcher execs <prefix>/bin/<name>
        target = prefix / 'bin' / name
        assert f'/../../bin/{name}"' in text
        assert target.is_file() and os.access(target, os.X_OK), target
    else:  # colcon install: the console script itself
        assert f'from {ep_module(name)} import' in text or 'load_entry_point' in text \
            or 'entry_points' in text, text


def ep_module(name):
    """Return the module that console script ``name`` runs, from the installed metadata."""
    for ep in _installed_distribution().entry_points:
        if ep.group == 'console_scripts' and ep.name == name:
            return ep.module
    raise LookupError(name)


def _readme_command(marker):
    """Return the one-line command in README.md's fenced block after ``<!-- marker -->``."""
    match = re.search(r'<!-- ' + re.escape(marker) + r' -->\s*```[a-z]*\n(.*?)\n```',
                      (ROOT / 'README.md').read_text(), re.S)
    assert match, f'README.md has no fenced block after <!-- {marker} -->'
    command = match.group(1)
    assert '\n' not in command.strip(), f'the {marker} must be a single line'
    return command.strip()


def test_readme_commands_share_the_set_up():
    run, test = _readme_command('run-command'), _readme_command('test-command')
    install = ' --no-build-isolation -c config/constraints.txt '
    run_setup, _, run_job = run.partition(install + '. && ')
    test_setup, _, test_job = test.partition(install + "'.[test]' && ")
    assert run_job and test_job, 'both commands must install with' + install
    assert run_setup == test_setup, 'the two README commands must share one set-up'
    assert test_job == '.venv/bin/python -m pytest -q test'
