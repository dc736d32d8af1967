"""The load test (formation_control.bench.load_test) reports a refused run in one line.

When formation-run refuses its input (exit 2: a scenario value out of range, a bad option),
there is no run to compare: the load test says so in one line naming formation-run's
reason and exits 2, with no traceback. (The 10-follower load runs themselves are in
test/system/test_faults.py.)
"""

import subprocess
import sys

import pytest

from support.paths import ROOT


def load_test(tmp_path, *args):
    return subprocess.run([sys.executable, '-m', 'formation_control.bench.load_test',
                           '--followers', '1', '--duration', '1', '--out', str(tmp_path),
                           *args], capture_output=True, text=True, timeout=60, cwd=ROOT)


@pytest.mark.parametrize('args, reason', [
    (('--period', '1e-6'), 'control_period: must be in'),     # the scenario it writes
    (('--domain-id', '999'), 'argument --domain-id: must be in'),   # an option it passes on
])
def test_a_run_formation_run_refuses_is_one_line_and_exit_2(tmp_path, args, reason, domain_id):
    if '--domain-id' not in args:       # no automatic pick (it probes DDS)
        args += ('--domain-id', str(domain_id))
    proc = load_test(tmp_path, *args)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert 'formation-run exited 2' in lines[0] and reason in lines[0], lines
    assert 'Traceback' not in proc.stdout + proc.stderr
