"""Resource limits on input (doc/input_and_shutdown_faults.md): refused at once, one line, exit 2.

Each case is fed to the real parser and to formation-run (or formation-replay) as a user would:
an alias bomb, a file above the size limit, special files, robot names that are Python
identifiers but not ROS names, a scenario name that climbs out of --out, a formation larger
than the machine can run, and ``formation-replay --loop`` on a bag with nothing to replay.
The subprocess timeouts only guard against the hangs these cases caused; they are not speed
bounds.
"""

import math
import os
from pathlib import Path
import subprocess
import sys

import pytest
import yaml

from formation_control.orchestration import capacity
from formation_control.core import input_limits
from formation_control.bag import BagWriter
from formation_control.formation.scenario import load_scenario, ScenarioError

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'
HANG_GUARD = 60     # s; the alias bomb hung for minutes, /dev/zero filled memory


def _run(module, *args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, '-m', module, *map(str, args)], cwd=cwd or ROOT,
                          env=env, capture_output=True, text=True, timeout=HANG_GUARD)


def _assert_refused(result, *words):
    """Exit 2, one line on stderr naming ``words``, no traceback."""
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1, result.stderr
    assert 'Traceback' not in result.stderr
    for word in words:
        assert word in lines[0], lines[0]


def _paper_data():
    return yaml.safe_load(PAPER.read_text(encoding='utf-8'))


def _write(path, data):
    path.write_text(yaml.safe_dump(data, allow_unicode=True), encoding='utf-8')
    return path


def alias_bomb(levels=8, width=10):
    """Return a scenario whose ``seed`` expands to width**levels items (660 bytes for 10**8)."""
    body = ['  a0: &a0 [' + ', '.join(['x'] * width) + ']']
    for i in range(1, levels):
        body.append(f'  a{i}: &a{i} [' + ', '.join([f'*a{i - 1}'] * width) + ']')
    return ('name: bomb\ndescription:\n' + '\n'.join(body) + f'\nseed: *a{levels - 1}\n'
            'robots: {robot1: {pose: {x: 0, y: 0, theta: 0}, '
            'trajectory: {type: circle, v: 0.5, omega: 1.0}}}\n')


def test_alias_bomb_is_refused_by_the_parser(tmp_path):
    path = tmp_path / 'bomb.yaml'
    path.write_text(alias_bomb(), encoding='utf-8')
    assert path.stat().st_size < 1000
    with pytest.raises(ScenarioError, match=r'expands to 1111111 nodes'):
        load_scenario(path)        # 1 + 10 + ... + 10**6 nodes in the sixth level's list


def test_many_aliases_are_refused(tmp_path):
    count = input_limits.MAX_YAML_ALIASES + 1
    anchors = 'a: &a 1\n' + ''.join(f'k{i}: *a\n' for i in range(count))
    path = tmp_path / 'aliases.yaml'
    path.write_text('description:\n' + ''.join('  ' + line + '\n'
                                               for line in anchors.splitlines()),
                    encoding='utf-8')
    with pytest.raises(ScenarioError, match=rf'more than {input_limits.MAX_YAML_ALIASES} YAML '
                                            'aliases'):
        load_scenario(path)


def test_a_few_aliases_still_work(tmp_path):
    text = PAPER.read_text(encoding='utf-8').replace(
        'disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}',
        'disturbance: &dist {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}', 1)
    text = text.replace('disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}',
                        'disturbance: *dist')
    path = tmp_path / 'aliased.yaml'
    path.write_text(text, encoding='utf-8')
    assert load_scenario(path).robots['robot3'].name == 'robot3'


def test_file_above_the_size_limit(tmp_path):
    path = tmp_path / 'big.yaml'
    text = PAPER.read_text(encoding='utf-8')
    path.write_text(text + '#' * (input_limits.MAX_SCENARIO_BYTES - len(text.encode())) + '\n',
                    encoding='utf-8')
    assert path.stat().st_size == input_limits.MAX_SCENARIO_BYTES + 1
    with pytest.raises(ScenarioError, match=rf'{input_limits.MAX_SCENARIO_BYTES + 1} bytes, '
                                            'more than the limit'):
        load_scenario(path)


@pytest.mark.parametrize('special, kind', [('/dev/zero', 'a character device'),
                                           ('fifo', 'a FIFO'), ('dir', 'a directory')])
def test_special_files_are_refused(tmp_path, special, kind):
    if special == 'fifo':
        special = tmp_path / 'fifo.yaml'
        os.mkfifo(special)          # no writer: a blocking open would hang
    elif special == 'dir':
        special = tmp_path
    result = _run('formation_control.cli.run', special, '--out', tmp_path / 'out')
    _assert_refused(result, str(special), kind)
    assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize('name, words', [
    ('робот2', ['not a ROS name']),
    ('_robot2', ['not a ROS name']),
    ('robot__2', ['not a ROS name']),
    ('2robot', ['not a ROS name']),
    ('r' * 300, ['300 characters, more than 40']),
    ('a\0b', ['not a ROS name']),
])
def test_robot_names_that_are_not_ros_names(tmp_path, name, words):
    data = _paper_data()
    data['robots'][name] = data['robots'].pop('robot3')
    path = _write(tmp_path / 'names.yaml', data)
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    assert caught.value.key == 'robots'
    result = _run('formation_control.cli.run', path, '--out', tmp_path / 'out')
    _assert_refused(result, 'robots:', *words)
    assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize('name', ['../x', '/tmp/x', 'a/b', '..', 'x\0y', ''])
def test_scenario_name_cannot_leave_out(tmp_path, name):
    data = _paper_data()
    data['name'] = name
    path = _write(tmp_path / 'escape.yaml', data)
    out = tmp_path / 'deep' / 'out'
    result = _run('formation_control.cli.run', path, '--out', out, cwd=tmp_path)
    _assert_refused(result, 'name:')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['escape.yaml']


def test_the_step_cost_line_matches_the_bench():
    """The fitted CPU cost per step against formation-bench's measured table (README)."""
    bench = {2: 2508e-6, 5: 4358e-6, 10: 8147e-6, 20: 17283e-6}
    for n, measured in bench.items():
        fitted = capacity.STEP_CPU_BASE + capacity.STEP_CPU_PER_FOLLOWER * n
        assert abs(fitted - measured) / measured < 0.2, (n, fitted, measured)
    # 2 CPUs at 10 ms: at least 1/4 real time in lockstep
    assert capacity.max_followers('lockstep', 0.01, 2) == 95


def test_the_realtime_cost_line_matches_the_load_tests():
    """The realtime line against the nodes' CPU per period in 20 s load tests (capacity.py)."""
    measured = {2: 6140e-6, 5: 10180e-6, 9: 15805e-6, 3: 7256e-6, 4: 8551e-6}
    for n, cpu in measured.items():
        fitted = capacity.REALTIME_CPU_BASE + capacity.REALTIME_CPU_PER_FOLLOWER * n
        assert abs(fitted - cpu) / cpu < 0.05, (n, fitted, cpu)
    # 90 % of the CPUs in each 10 ms period: 18 ms of CPU on 2, 9 ms on one
    assert capacity.max_followers('realtime', 0.01, 2) == math.floor(
        (0.018 - capacity.REALTIME_CPU_BASE) / capacity.REALTIME_CPU_PER_FOLLOWER) == 10
    assert capacity.max_followers('realtime', 0.01, 1) == 4
    # the one-CPU run of 7 followers that went wrong needs 130 % of that CPU by the line
    assert capacity.REALTIME_CPU_BASE + 7 * capacity.REALTIME_CPU_PER_FOLLOWER > 0.0125


def _formation(followers, mode):
    data = _paper_data()
    data['time_mode'] = mode
    template = data['robots'].pop('robot3')
    data['robots'] = {'robot1': data['robots']['robot1']}
    for i in range(followers):
        robot = dict(template, initial={'l': 0.3 + 0.01 * i, 'psi': 2.0, 'theta': 0.0},
                     desired={'l': 0.2 + 0.1 * i, 'psi': 1.5708})
        data['robots'][f'robot{i + 2}'] = robot
    return data


@pytest.mark.parametrize('followers, mode, most', [(100, 'lockstep', 95), (20, 'realtime', 10)])
def test_formation_larger_than_the_machine(tmp_path, followers, mode, most):
    cores = capacity.cpu_count()
    expected = capacity.max_followers(mode, 0.01, cores)
    if cores == 2:
        assert expected == most
    if followers <= expected:
        pytest.skip(f'{cores} CPUs can run {followers} followers in {mode}')
    path = _write(tmp_path / 'many.yaml', _formation(followers, mode))
    result = _run('formation_control.cli.run', path, '--out', tmp_path / 'out')
    _assert_refused(result, f'{followers} followers', f'at most {expected}', mode)
    assert not (tmp_path / 'out').exists()


def test_the_ten_robot_column_in_realtime_is_not_refused():
    sc = load_scenario(ROOT / 'config' / 'scenarios' / 'column10.yaml')
    assert len(sc.followers) == 9
    assert capacity.check(sc, 'realtime', cores=2) is None
    assert 'at most 4' in capacity.check(sc, 'realtime', cores=1)   # 9 ms of CPU per period


def test_memory_limit_names_the_numbers():
    sc = load_scenario(PAPER)
    reason = capacity.check(sc, 'lockstep', cores=2, memory=400 * 2**20)
    assert reason.startswith('5 node processes need about 0.4 GiB'), reason
    assert 'at most 2 processes' in reason


def test_replay_loop_with_nothing_to_replay(tmp_path):
    bag = tmp_path / 'empty'
    with BagWriter(bag) as writer:
        writer.add_topic('/robot1/odom', 'nav_msgs/msg/Odometry')
    result = _run('formation_control.cli.replay', bag, '--loop')
    _assert_refused(result, '--loop: nothing to replay')
