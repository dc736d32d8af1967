"""The installed package has the ROS 2 layout that ``ros2 run`` and the ament index rely on.

Checked for the installation that this Python sees (``pip install .`` into the venv running the
tests), and for a ``colcon build`` of the source tree into a temporary workspace:

* ``share/ament_index/resource_index/packages/formation_control`` (the package marker),
* ``share/formation_control/package.xml`` and ``share/formation_control/config/``,
* an executable ``lib/formation_control/<name>`` for every console script: under pip a launcher
  whose target ``bin/<name>`` exists, under colcon the console script itself (no launcher).

Also checks that README.md's two commands share one set-up.
"""

from importlib import metadata
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys

import pytest

PACKAGE = 'formation_control'
ROOT = Path(__file__).resolve().parents[2]
NODES = ('unicycle_sim', 'mujoco_sim', 'leader_trajectory', 'follower_controller', 'recorder')
CONSOLE_SCRIPTS = NODES + ('formation-run', 'formation-paper', 'formation-analyze',
                           'formation-replay', 'formation-bench', 'formation-sweep')
LAUNCHER_MARKER = 'formation_control ros2-run launcher'


def _skip_or_fail(message):
    """Skip when run by hand; fail under CI, where everything must be there."""
    if os.environ.get('CI'):
        pytest.fail(message)
    pytest.skip(message)


def _installed_distribution():
    """Return the installed distribution, ignoring build metadata in the source tree.

    ``python -m pytest`` puts the repository root on ``sys.path``, where an in-tree build
    leaves ``formation_control.egg-info``: that one is not an installation.
    """
    for dist in metadata.distributions(name=PACKAGE):
        if Path(dist.locate_file('')).resolve() != ROOT:
            return dist
    return None


class Installation:
    """An install prefix of the package and its distribution metadata."""

    def __init__(self, kind, prefix, dist):
        self.kind, self.prefix, self.dist = kind, Path(prefix), dist

    def console_scripts(self):
        return {ep.name: ep for ep in self.dist.entry_points if ep.group == 'console_scripts'}


@pytest.fixture(scope='module')
def pip_install():
    dist = _installed_distribution()
    if dist is None:
        _skip_or_fail(f'{PACKAGE} is not installed (run the README test command)')
    # <prefix>/lib/pythonX.Y/site-packages holds the distribution's metadata
    prefix = Path(dist.locate_file('')).resolve().parents[2]
    if (dist.read_text('INSTALLER') or '').strip() == 'pip':
        assert prefix == Path(sys.prefix).resolve(), (prefix, sys.prefix)
    return Installation('pip', prefix, dist)


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    """``colcon build`` of the source tree into a temporary workspace (about 2 s)."""
    colcon = shutil.which('colcon', path=str(Path(sys.executable).parent)) \
        or shutil.which('colcon')
    if colcon is None:
        _skip_or_fail('colcon is not installed (install the test extra: pip install ".[test]")')
    work = tmp_path_factory.mktemp('colcon')
    env = dict(os.environ, COLCON_HOME=str(work / 'colcon_home'))
    built = subprocess.run([colcon, '--log-base', str(work / 'log'), 'build',
                            '--base-paths', str(ROOT), '--build-base', str(work / 'build'),
                            '--install-base', str(work / 'install'),
                            '--event-handlers', 'console_direct-'],
                           cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stdout + built.stderr
    prefix = work / 'install' / PACKAGE
    # colcon builds an ament_python package (which registers itself in AMENT_PREFIX_PATH) only
    # when it accepts package.xml (a valid maintainer e-mail...); else a plain Python package
    hook = prefix / 'share' / PACKAGE / 'hook' / 'ament_prefix_path.dsv'
    assert hook.is_file(), f'colcon did not build {PACKAGE} as ros.ament_python'
    site_packages = list(prefix.glob('lib/python*/site-packages'))
    assert len(site_packages) == 1, site_packages
    dists = [d for d in metadata.distributions(path=[str(site_packages[0])])
             if d.metadata['Name'].replace('-', '_') == PACKAGE]
    assert len(dists) == 1, dists
    return Installation('colcon', prefix, dists[0])


@pytest.fixture(scope='module', params=['pip', 'colcon'])
def installation(request):
    return request.getfixturevalue(request.param + '_install')


def test_ament_index_marker(installation):
    marker = installation.prefix / 'share/ament_index/resource_index/packages' / PACKAGE
    assert marker.is_file(), marker


def test_share_package_xml_and_config(installation):
    share = installation.prefix / 'share' / PACKAGE
    assert (share / 'package.xml').is_file()
    assert f'<name>{PACKAGE}</name>' in (share / 'package.xml').read_text()
    assert (share / 'config').is_dir()
    source_config = sorted(p.relative_to(ROOT / 'config').as_posix()
                           for p in (ROOT / 'config').rglob('*')
                           if p.is_file() and not p.name.startswith('.'))
    missing = [name for name in source_config if not (share / 'config' / name).is_file()]
    assert not missing, f'config files not installed (reinstall the package?): {missing}'


def test_console_scripts_declared(installation):
    assert set(installation.console_scripts()) == set(CONSOLE_SCRIPTS)


@pytest.mark.parametrize('name', CONSOLE_SCRIPTS)
def test_ros2_run_executable(installation, name):
    executable = installation.prefix / 'lib' / PACKAGE / name
    assert executable.is_file(), f'{executable} missing: `ros2 run {PACKAGE} {name}` fails'
    assert os.access(executable, os.X_OK), f'{executable} is not executable'
    text = executable.read_text(errors='replace')
    if installation.kind == 'pip':  # a launcher that execs <prefix>/bin/<name>
        assert LAUNCHER_MARKER in text, text
        assert f'"$(dirname "$0")/../../bin/{name}" "$@"' in text, text
        target = installation.prefix / 'bin' / name
        assert target.is_file() and os.access(target, os.X_OK), target
    else:  # colcon: the console script itself, never overwritten by a launcher
        assert LAUNCHER_MARKER not in text, text
        assert text.startswith('#!') and name in text, text


def _readme_command(marker):
    """Return the one-line command in README.md's fenced block after ``<!-- marker -->``."""
    match = re.search(r'<!-- ' + re.escape(marker) + r' -->\s*```[a-z]*\n(.*?)\n```',
                      (ROOT / 'README.md').read_text(), re.S)
    assert match, f'README.md has no fenced block after <!-- {marker} -->'
    command = match.group(1).strip()
    assert '\n' not in command, f'the {marker} must be a single line'
    return command


def test_readme_commands_share_the_set_up():
    run, test = _readme_command('run-command'), _readme_command('test-command')
    install = ' --no-build-isolation -c config/constraints.txt '
    run_setup, _, run_job = run.partition(install + '. && ')
    test_setup, _, test_job = test.partition(install + "'.[test]' && ")
    assert run_job and test_job, 'both commands must install with' + install
    assert run_setup == test_setup, 'the two README commands must share one set-up'
    assert test_job == '.venv/bin/python -m pytest -q test'
