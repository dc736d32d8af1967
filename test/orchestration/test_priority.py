"""formation-run's CPU priority for the nodes (orchestration.priority), on live processes.

* Realtime: every thread of every node process (the DDS threads created after exec included)
  runs at niceness −10, read from /proc while the run steps; metrics.json and the summary
  say so; no warning.
* Without CAP_SYS_NICE (``setpriv`` drops it, as on a user's machine) the run goes on at the
  normal priority and says so in exactly one line; under RLIMIT_NICE 25 a node gets the −5
  the limit allows (where the test may set that limit).
* Lockstep raises only the recorder, and a refusal there is silent (as before).
* Which roles are raised in which mode, and ``--no-priority``.
"""

import json
import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

from formation_control.orchestration import priority

from support.runs import assert_nothing_left, run_processes

rclpy = pytest.importorskip('rclpy', reason='the DDS tests need rclpy')

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'
PAPER_NODES = {'unicycle_sim', 'robot1_leader_trajectory', 'robot2_follower_controller',
               'robot3_follower_controller', 'recorder'}
DROP_SYS_NICE = ['setpriv', '--inh-caps=-sys_nice', '--bounding-set=-sys_nice']
# formation-run under setpriv: the wrapper execs it, so the orchestrator and its nodes lack
# CAP_SYS_NICE
SETPRIV_WRAPPER = ('import os, sys; os.execvp("setpriv", ' + repr(DROP_SYS_NICE)
                   + ' + [sys.executable, "-m", "formation_control.cli.run"] + sys.argv[1:])')


def _may_raise_priority():
    probe = [sys.executable, '-c', 'import os; os.setpriority(os.PRIO_PROCESS, 0, -10)']
    return subprocess.run(probe, capture_output=True).returncode == 0


def _can_drop_sys_nice():
    if shutil.which('setpriv') is None or os.geteuid() != 0:
        return False
    probe = DROP_SYS_NICE + [sys.executable, '-c',
                             'import os; os.setpriority(os.PRIO_PROCESS, 0, -1)']
    return subprocess.run(probe, capture_output=True).returncode != 0


def _thread_niceness(pid):
    """Return the niceness of every thread of ``pid`` ([] if it is gone)."""
    values = []
    for task in Path(f'/proc/{pid}/task').glob('*'):
        try:
            fields = (task / 'stat').read_bytes().rsplit(b')', 1)[1].split()
        except OSError:
            continue
        values.append(int(fields[16]))
    return values


def _node_threads(out_dir):
    """Return {node label: [niceness of each thread]} of the run's live node processes."""
    found = {}
    for pid, args in run_processes(out_dir):
        label = next(Path(a).stem for a in args if '/params/' in a)
        found[label] = _thread_niceness(pid)
    return found


def _wait_until_stepping(orch, domain_id):
    from support.faults import TopicWatch
    watch = TopicWatch(domain_id, '/robot2/formation/error')
    try:
        watch.wait_seconds(0.5, timeout=120, proc=orch.proc)
    finally:
        watch.close()


def test_realtime_roles_are_raised_lockstep_only_the_recorder_and_the_switch_turns_it_off():
    for role in ('sim', 'leader', 'follower', 'recorder'):
        assert priority.target_niceness(role, 'realtime') == -10
        assert priority.target_niceness(role, 'realtime', enabled=False) is None
        assert priority.target_niceness(role, 'lockstep', enabled=False) is None
    assert priority.target_niceness('recorder', 'lockstep') == -10
    for role in ('sim', 'leader', 'follower'):
        assert priority.target_niceness(role, 'lockstep') is None
    assert priority.target_niceness('discovery_server', 'realtime') is None


@pytest.mark.skipif(not _can_drop_sys_nice(), reason='needs root and setpriv')
@pytest.mark.parametrize('limit', [0, 25])
def test_without_the_capability_a_node_gets_what_rlimit_nice_allows(limit):
    # RLIMIT_NICE n allows niceness 20 - n: asked for -10, a node gets -5 under 25 (not 0, not
    # -10) and stays at its parent's niceness under 0 (the default limit)
    if subprocess.run(['prlimit', f'--nice={limit}', 'true'], capture_output=True).returncode:
        pytest.skip(f'cannot set RLIMIT_NICE {limit} here (no CAP_SYS_RESOURCE)')
    expected = min(os.getpriority(os.PRIO_PROCESS, 0), max(20 - limit, -10))
    code = ('import os; from formation_control.orchestration import priority; '
            'priority.apply(-10); print(os.getpriority(os.PRIO_PROCESS, 0))')
    out = subprocess.run(['prlimit', f'--nice={limit}'] + DROP_SYS_NICE
                         + [sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert int(out) == expected, (limit, out)


@pytest.mark.skipif(not _may_raise_priority(), reason='this machine refuses niceness -10')
def test_realtime_nodes_and_all_their_threads_run_at_the_raised_priority(launcher, domain_id):
    orch = launcher([PAPER, '--mode', 'realtime', '--duration', 3, '--domain-id', domain_id,
                     '--quiet'])
    _wait_until_stepping(orch, domain_id)
    threads = _node_threads(orch.out_dir)
    code, out, err = orch.wait(timeout=120)
    assert set(threads) == PAPER_NODES, threads
    for label, values in threads.items():
        # rclpy and Fast DDS start several threads per process after exec; each inherits
        assert len(values) > 1 and set(values) == {-10}, (label, values)
    assert code == 0, f'{out}\n{err}'
    assert 'CPU priority' not in err, err
    assert 'node niceness: -10 (5 nodes)' in out, out
    metrics = json.loads((orch.run_dir() / 'metrics.json').read_text())
    assert metrics['niceness'] == {label: -10 for label in PAPER_NODES}
    assert_nothing_left(orch.out_dir)


@pytest.mark.skipif(not _can_drop_sys_nice(), reason='needs root and setpriv')
def test_refused_priority_is_one_line_and_the_run_goes_on(launcher, domain_id):
    normal = os.getpriority(os.PRIO_PROCESS, 0)      # the nodes inherit the test's niceness
    orch = launcher([PAPER, '--mode', 'realtime', '--duration', 2, '--domain-id', domain_id,
                     '--quiet'], wrapper=SETPRIV_WRAPPER)
    _wait_until_stepping(orch, domain_id)
    threads = _node_threads(orch.out_dir)
    code, out, err = orch.wait(timeout=120)
    assert code == 0, f'{out}\n{err}'
    warnings = [line for line in err.splitlines() if 'cannot raise the CPU priority' in line]
    assert len(warnings) == 1, err
    assert 'of 5 of the run' in warnings[0] and f'niceness {normal}' in warnings[0], warnings
    assert set(threads) == PAPER_NODES
    assert all(set(values) == {normal} for values in threads.values()), threads
    metrics = json.loads((orch.run_dir() / 'metrics.json').read_text())
    assert metrics['niceness'] == {label: normal for label in PAPER_NODES}
    assert_nothing_left(orch.out_dir)


@pytest.mark.skipif(not _can_drop_sys_nice() or not _may_raise_priority(),
                    reason='needs root and setpriv')
@pytest.mark.parametrize('refused', [False, True])
def test_lockstep_raises_only_the_recorder_and_a_refusal_stays_silent(launcher, domain_id,
                                                                      refused):
    normal = os.getpriority(os.PRIO_PROCESS, 0)
    orch = launcher([PAPER, '--duration', 1, '--domain-id', domain_id, '--quiet'],
                    wrapper=SETPRIV_WRAPPER if refused else None)
    code, out, err = orch.wait(timeout=120)
    assert code == 0, f'{out}\n{err}'
    assert 'CPU priority' not in err, err
    metrics = json.loads((orch.run_dir() / 'metrics.json').read_text())
    assert metrics['niceness'] == dict({label: normal for label in PAPER_NODES},
                                       recorder=normal if refused else -10)
