"""Style checks: flake8 (pycodestyle, pyflakes) and PEP 257 docstrings (flake8-docstrings).

The rules live in setup.cfg's ``[flake8]`` section (99 columns, as in ROS 2 packages), so that
running ``flake8`` by hand from the repository root reports exactly what this test reports.
"""

from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHECKED = ('formation_control', 'sim_nodes', 'test')


def _flake8(*paths):
    """Run flake8 with the repository's configuration; return (exit code, report)."""
    result = subprocess.run(
        [sys.executable, '-m', 'flake8', '--config', str(ROOT / 'setup.cfg'), *paths],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    return result.returncode, (result.stdout + result.stderr).strip()


def test_flake8_and_docstrings():
    pytest.importorskip('flake8', reason='install the test extra: pip install ".[test]"')
    paths = [name for name in CHECKED if (ROOT / name).is_dir()]
    assert 'formation_control' in paths, 'formation_control/ is missing'
    code, report = _flake8(*paths)
    print(report)
    assert report == '' and code == 0, (
        'flake8 found style problems (settings: setup.cfg [flake8]):\n' + report)


def test_checker_catches_problems(tmp_path):
    """The checker is live: a badly styled module is reported (so the test above can fail)."""
    pytest.importorskip('flake8', reason='install the test extra: pip install ".[test]"')
    bad = tmp_path / 'bad_module.py'
    bad.write_text('import os\ndef f( x ):\n    return [x' + ', x' * 40 + ']\n')
    code, report = _flake8(str(bad))
    assert code != 0
    for rule in ('D100', 'D103', 'E501', 'F401', 'E201'):
        assert rule in report, report
