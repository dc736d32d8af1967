"""formation-run end to end: whole formations over DDS, started from one scenario file.

* The lockstep run of config/scenarios/paper_circle.yaml reproduces the offline closed loop
  (closed_loop.simulate): final robot states and every metric within 1e-9 (a mismatch is
  reported with its first divergent step and quantity).
* Its bag reads with rosbags' AnyReader and with the mcap library: every expected topic with
  its type, message counts equal to those published.
* A realtime run holds its control period (p50/p99 of the follower command period, against a
  bare Python 100 Hz loop measured at the same time) and the formation converges.
* Failures: a bad scenario (exit 2, nothing started), a node refusing to start, a missing
  executable, a node dying mid-run (with and without ``respawn: true``) and Ctrl-C.

Each test has its own ROS_DOMAIN_ID (the domain_id fixture), is bounded in time and checks
afterwards that no process of the run is alive. Tests that kill a node use UDP only
(UDP_ONLY), so nothing is left in /dev/shm.
"""

import json
import math
import os
from pathlib import Path
import re
import signal
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from formation_control.formation import closed_loop
from formation_control.orchestration import orchestrator
from formation_control.orchestration import summary
from formation_control.orchestration import errors
from formation_control.orchestration import dds_env
from formation_control.core.metrics import METRIC_KEYS
from formation_control.formation import scenario_overrides
from formation_control.formation.scenario import load_scenario, ScenarioError

from support.runs import (assert_nothing_left, ClockWatch, Orchestrator, pid_of, run_env,
                          run_processes, UDP_ONLY)

rclpy = pytest.importorskip('rclpy', reason='the DDS tests need rclpy')

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'
FOLLOWER_TOPICS = ('measured', 'desired', 'error', 'sliding', 'disturbance_estimate')
TYPES = {'odom': 'nav_msgs/msg/Odometry', 'cmd_accel': 'geometry_msgs/msg/AccelStamped',
         'formation': 'geometry_msgs/msg/Vector3Stamped', '/clock': 'rosgraph_msgs/msg/Clock',
         '/unicycle_sim/min_distance': 'std_msgs/msg/Float64', 'path': 'nav_msgs/msg/Path'}


# --- helpers ------------------------------------------------------------------------------------


# --- pure parts ---------------------------------------------------------------------------------

def test_discovery_range_comes_from_the_option_the_variable_or_localhost(capsys):
    assert dds_env.discovery_range(None, {}) == 'LOCALHOST'
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}
    assert dds_env.discovery_range(None, env) == 'SUBNET'
    assert dds_env.discovery_range('OFF', env) == 'OFF'
    assert capsys.readouterr().err == ''
    with pytest.raises(errors.UsageError, match='ROS_AUTOMATIC_DISCOVERY_RANGE=.LAN.'):
        dds_env.discovery_range(None, {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LAN'})
    # UDP asked for under LOCALHOST: rmw_fastrtps would add shared memory anyway
    assert dds_env.discovery_range('LOCALHOST', env) == 'LOCALHOST'
    assert 'warning' in capsys.readouterr().err
    dds_env.discovery_range('LOCALHOST', {'FASTDDS_BUILTIN_TRANSPORTS': 'SHM'})
    assert capsys.readouterr().err == ''


def test_a_teardown_hang_is_a_warning_and_other_unclean_stops_are_problems():
    def proc(label, stop_signal, stop_code):
        return SimpleNamespace(label=label, stop_signal=stop_signal, stop_code=stop_code,
                               log_path=f'{label}.log', tail=lambda: 'last line')
    run = SimpleNamespace(procs=[proc('clean', signal.SIGINT, 0),
                                 proc('hung', signal.SIGINT, -signal.SIGALRM),
                                 proc('failed', signal.SIGINT, 1),
                                 proc('killed', signal.SIGKILL, -signal.SIGKILL)])
    hangs = orchestrator.Orchestrator.teardown_hangs(run)
    problems = orchestrator.Orchestrator.shutdown_problems(run)
    assert len(hangs) == 1 and hangs[0].startswith('warning: node hung hung in its DDS teardown')
    assert [line.split()[1] for line in problems] == ['failed', 'killed']
    assert 'exit code 1 after SIGINT' in problems[0]


def test_overrides_are_validated_and_written(tmp_path):
    sc, data, overrides = scenario_overrides.effective_scenario(PAPER, 'realtime', 2.5, 'smc')
    assert overrides == {'time_mode': 'realtime', 'duration': 2.5, 'controller': 'smc'}
    assert sc.time_mode == 'realtime' and sc.duration == 2.5
    assert {sc.robots[f].controller for f in sc.followers} == {'smc'}
    path = tmp_path / 'scenario.yaml'
    path.write_text(scenario_overrides.scenario_file_text(PAPER, data, overrides))
    again = load_scenario(path)
    reference = load_scenario(PAPER).with_controller('smc')
    for f in sc.followers:
        assert again.gains_for(f) == reference.gains_for(f) == sc.gains_for(f)
        assert again.robots[f].pose == reference.robots[f].pose
    assert again.duration == 2.5 and again.time_mode == 'realtime'
    assert PAPER.read_text().splitlines()[0] in path.read_text()   # the input, quoted
    same = tmp_path / 'same.yaml'
    _, data, none = scenario_overrides.effective_scenario(PAPER)
    same.write_text(scenario_overrides.scenario_file_text(PAPER, data, none))
    assert none == {} and same.read_text().endswith(PAPER.read_text())
    with pytest.raises(ScenarioError, match='duration'):
        scenario_overrides.effective_scenario(PAPER, duration=0.001)
    with pytest.raises(ScenarioError, match='unknown controller'):
        scenario_overrides.effective_scenario(PAPER, controller='pid')


def test_params_files_read_back_exactly_through_rcl(tmp_path, domain_id):
    """Check that rcl's parser (the nodes' one) reads the exact doubles of the files."""
    from formation_control.formation import node_params
    sc = load_scenario(PAPER)
    files = []
    for spec in node_params.node_plan(sc, 'lockstep', tmp_path / 'bag'):
        path = tmp_path / f'{spec.label}.yaml'
        path.write_text(node_params.params_file_text(spec.params))
        files.append((spec, path))
    for spec, path in files:
        args = ['--ros-args', '--params-file', str(path)]
        if spec.namespace:
            args += ['-r', f'__ns:={spec.namespace}']
        ctx = rclpy.Context()
        rclpy.init(context=ctx, args=args, domain_id=domain_id)
        try:
            node = rclpy.create_node(spec.node_name, context=ctx,
                                     automatically_declare_parameters_from_overrides=True)
            for key, want in node_params.params_file_dict(spec.params)[
                    '/**']['ros__parameters'].items():
                got = node.get_parameter(key).value
                got = list(got) if not isinstance(got, (str, bool, int, float)) else got
                assert got == (list(want) if isinstance(want, (list, tuple)) else want), key
            node.destroy_node()
        finally:
            rclpy.shutdown(context=ctx)


# --- the lockstep paper run ---------------------------------------------------------------------

@pytest.fixture(scope='module')
def paper_run(tmp_path_factory, domain_pool):
    """Run the paper scenario in lockstep (30 s of simulated time), once for the module."""
    out_dir = tmp_path_factory.mktemp('paper') / 'runs'
    with domain_pool.lease() as domain:
        return _paper_run(out_dir, domain)


def _paper_run(out_dir, domain):
    orch = Orchestrator([PAPER, '--mode', 'lockstep', '--domain-id', domain, '--quiet'], out_dir)
    try:
        started = time.monotonic()
        code, out, err = orch.wait(timeout=400)
        wall = time.monotonic() - started
        left = run_processes(out_dir)
    finally:
        orch.kill()
    print(out, err)
    assert code == 0, f'exit code {code}\n{out}\n{err}'
    run_dir = orch.run_dir()
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    print(f'paper run: {wall:.1f} s in all, stepping {metrics["wall_time_stepping"]:.2f} s, '
          f'real-time factor {metrics["real_time_factor"]:.2f}')
    return {'out_dir': out_dir, 'run_dir': run_dir, 'stdout': out, 'stderr': err,
            'metrics': metrics, 'left': left, 'wall': wall}


@pytest.fixture(scope='module')
def offline():
    return closed_loop.simulate(load_scenario(PAPER))


def _first_divergence(run, offline):
    """Return 'step n, quantity, DDS value vs offline value' of the first difference."""
    sc = offline.scenario
    for f, series in run.followers.items():
        ref = offline.followers[f]
        pairs = {'e_l': ref['e_l'], 'e_psi': ref['e_psi'], 'l': ref['l'], 'psi': ref['psi'],
                 's_l': ref['s_l'], 's_psi': ref['s_psi'], 'dhat_l': ref['dhat_l'],
                 'dhat_psi': ref['dhat_psi'], 'a': offline.commands[f][:, 0],
                 'beta': offline.commands[f][:, 1]}
        for n in range(min(len(series), sc.steps)):
            for key, values in pairs.items():
                got = getattr(series, key)[n]
                if got != values[n]:
                    return (f'{f} step {n} (t = {series.t[n]:.2f} s): {key} {got!r} vs '
                            f'{values[n]!r}')
    return 'no sample differs'


def test_lockstep_run_reproduces_the_offline_loop(paper_run, offline):
    from formation_control.analysis import runs as run_analysis
    run = run_analysis.load_run(paper_run['run_dir'] / 'bag')
    sc = offline.scenario
    assert run.scenario.robots.keys() == sc.robots.keys()
    for f, series in run.followers.items():
        assert len(series) == sc.steps, (f, len(series))
        assert np.array_equal(series.t, offline.t), f
    where = _first_divergence(run, offline)
    worst = 0.0
    for name in sc.robots:
        want = closed_loop.measure(offline.states[name][-1])
        got = run.final_measurement(name)
        for key in ('x', 'y', 'theta', 'v', 'v_lat', 'omega'):
            diff = abs(getattr(got, key) - getattr(want, key))
            worst = max(worst, diff)
            assert diff <= 1e-9, f'final {name}.{key}: {getattr(got, key)!r} vs ' \
                                 f'{getattr(want, key)!r}; first divergence: {where}'
        assert run.robots[name].stamps_ns[-1] == sc.steps * sc.period_ns
    expected = offline.metrics()
    for source, metrics in (('bag', run.metrics()), ('metrics.json',
                                                     paper_run['metrics']['metrics'])):
        for f, want in expected.items():
            for key in METRIC_KEYS:
                a, b = metrics[f][key], want[key]
                if b is None:
                    assert a is None, (source, f, key, a)
                    continue
                worst = max(worst, abs(a - b))
                assert abs(a - b) <= 1e-9, f'{source} {f}.{key}: {a!r} vs offline {b!r}; ' \
                                           f'first divergence: {where}'
    assert run.min_distance() == closed_loop.min_distance(offline)
    print(f'largest difference DDS vs offline: {worst!r} ({where})')
    assert paper_run['metrics']['missed_steps'] == 0


def test_no_process_of_the_paper_run_is_left(paper_run):
    assert paper_run['left'] == []
    assert_nothing_left(paper_run['out_dir'])


def test_run_directory_and_summary(paper_run):
    run_dir = paper_run['run_dir']
    assert run_dir.name.startswith('paper_circle-lockstep-')
    labels = ['unicycle_sim', 'robot1_leader_trajectory', 'robot2_follower_controller',
              'robot3_follower_controller', 'recorder']
    for label in labels:
        params = yaml.safe_load((run_dir / 'params' / f'{label}.yaml').read_text())
        assert list(params) == ['/**'] and params['/**']['ros__parameters']['use_sim_time']
        assert (run_dir / 'logs' / f'{label}.log').stat().st_size > 0
    assert load_scenario(run_dir / 'scenario.yaml').duration == 30.0
    assert (run_dir / 'scenario.yaml').read_text().endswith(PAPER.read_text())
    out = paper_run['stdout']
    for text in ('settling 2 %', 'robot2', 'robot3', 'minimum inter-robot distance',
                 'real-time factor', 'missed lockstep steps: 0', f'bag: {run_dir / "bag"}'):
        assert text in out, (text, out)
    assert paper_run['stderr'] == ''            # --quiet: no progress, no warnings
    assert paper_run['metrics']['completed'] is True


def _expected_topics(sc):
    topics = {'/clock': TYPES['/clock'],
              '/unicycle_sim/min_distance': TYPES['/unicycle_sim/min_distance']}
    for name, robot in sc.robots.items():
        topics[f'/{name}/odom'] = TYPES['odom']
        topics[f'/{name}/cmd_accel'] = TYPES['cmd_accel']
        if robot.leader is None:
            topics[f'/{name}/path'] = TYPES['path']
        else:
            for t in FOLLOWER_TOPICS:
                topics[f'/{name}/formation/{t}'] = TYPES['formation']
    return topics


def _check_counts(counts, sc, resends):
    published = sc.steps + 1
    for topic, count in counts.items():
        if topic == '/clock' or '/formation/' in topic:
            assert count == published, (topic, count)
        elif topic.endswith('/odom'):
            assert count == published + resends, (topic, count)
        elif topic.endswith('/cmd_accel'):     # cached commands are re-sent on re-sends
            assert published <= count <= published + resends, (topic, count)
        elif topic.endswith('/path'):
            assert count == 1, (topic, count)
        elif topic == '/unicycle_sim/min_distance':
            assert count >= 1, (topic, count)


def test_bag_reads_with_rosbags_and_mcap(paper_run):
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    sc = load_scenario(PAPER)
    bag = paper_run['run_dir'] / 'bag'
    expected = _expected_topics(sc)
    resends = paper_run['metrics']['resends']
    assert resends is not None
    with AnyReader([bag]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for topic, type_name in expected.items():
            assert types.get(topic) == type_name, (topic, types.get(topic))
        counts = {}
        last = {}
        for conn, _, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            last[conn.topic] = (conn, raw)
        _check_counts({t: counts.get(t, 0) for t in expected}, sc, resends)
        conn, raw = last['/robot2/odom']
        msg = reader.deserialize(raw, conn.msgtype)
        assert msg.child_frame_id == 'robot2/base_link' and msg.header.frame_id == 'world'
        assert msg.header.stamp.sec == 30 and msg.header.stamp.nanosec == 0
    mcap_files = sorted(bag.glob('*.mcap'))
    assert len(mcap_files) == 1
    with open(mcap_files[0], 'rb') as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert reader.get_header().profile == 'ros2'
        channels = {c.id: c for c in summary.channels.values()}
        schemas = summary.schemas
        stats = summary.statistics.channel_message_counts
        by_topic = {channels[i].topic: n for i, n in stats.items()}
        for topic, type_name in expected.items():
            channel = next(c for c in channels.values() if c.topic == topic)
            assert schemas[channel.schema_id].name == type_name
            assert schemas[channel.schema_id].encoding == 'ros2msg'
            assert channel.message_encoding == 'cdr'
            assert 'offered_qos_profiles' in channel.metadata
        _check_counts({t: by_topic.get(t, 0) for t in expected}, sc, resends)
        streamed = {}
        for _, channel, _ in reader.iter_messages():
            streamed[channel.topic] = streamed.get(channel.topic, 0) + 1
        assert streamed == {t: n for t, n in by_topic.items() if n}
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == sum(by_topic.values())


# --- realtime -----------------------------------------------------------------------------------

def _baseline_periods(stop, out, period=0.01):
    """Run a bare Python loop at ``period``; its periods (s) measure the machine's pauses."""
    last = time.monotonic()
    target = last
    while not stop.is_set():
        target += period
        time.sleep(max(0.0, target - time.monotonic()))
        now = time.monotonic()
        out.append(now - last)
        last = now


def test_realtime_run_holds_its_period_and_converges(launcher, tmp_path, domain_id):
    from formation_control.analysis import runs as run_analysis
    from formation_control.bag import open_bag
    duration = 8.0
    orch = launcher([PAPER, '--mode', 'realtime', '--duration', duration, '--domain-id', domain_id,
                     '--quiet'])
    stop, baseline = threading.Event(), []
    thread = threading.Thread(target=_baseline_periods, args=(stop, baseline), daemon=True)
    thread.start()
    try:
        code, out, err = orch.wait(timeout=120)
    finally:
        stop.set()
        thread.join()
    assert code == 0, f'{out}\n{err}'
    assert_nothing_left(orch.out_dir)
    run_dir = orch.run_dir()
    sc = load_scenario(run_dir / 'scenario.yaml')
    period = sc.control_period
    with open_bag(run_dir / 'bag') as bag:
        log_times = np.array([m.log_time_ns for m in bag.messages(['/robot2/cmd_accel'])])
    periods = np.diff(log_times) / 1e9
    p50, p99 = np.percentile(periods, [50, 99])
    base = np.array(baseline[10:])
    b50, b99 = np.percentile(base, [50, 99])
    print(f'realtime follower command period: p50 {p50 * 1e3:.2f} ms, p99 {p99 * 1e3:.2f} ms '
          f'({len(log_times)} commands in {duration:g} s); bare 100 Hz loop: p50 '
          f'{b50 * 1e3:.2f} ms, p99 {b99 * 1e3:.2f} ms')
    assert abs(p50 - period) <= 0.1 * period, p50
    assert p99 <= max(b99, period) + 2 * period, (p99, b99)
    assert len(log_times) >= 0.9 * duration / period
    run = run_analysis.load_run(run_dir / 'bag')
    for f, series in run.followers.items():
        # converged at the end (the paper's law holds < 1 mm once settled, at 3.5 s); a load
        # kick in the last seconds (tens of mm, decaying within ~1 s) is allowed, a follower
        # that is still off at the end, or ever further than its leader (l_d), is not
        desired_l = sc.robots[f].desired[0]
        late, end = series.t >= 4.0, series.t >= series.t[-1] - 0.5
        assert np.nanmax(np.abs(series.e_l[late])) < desired_l, f
        assert np.nanmax(np.abs(series.e_l[end])) < 5e-3, f
        assert np.nanmax(np.abs(series.e_psi[end])) < 0.05, f
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    assert 0.9 < metrics['real_time_factor'] < 1.1


# --- failures -----------------------------------------------------------------------------------

@pytest.mark.parametrize('change, key', [
    (('    desired: {l: 0.13, psi: pi/2}', '    desired: {l: -0.13, psi: pi/2}'),
     'robots.robot2.desired.l'),
    (('control_period: 0.01', 'control_period: 0.01\ncontrol_perod: 0.02'), 'control_perod'),
    (('trajectory: {type: circle', 'trajectory: {type: spiral'), 'robots.robot1.trajectory.type'),
])
def test_bad_scenario_exits_2_before_anything_starts(launcher, tmp_path, change, key, domain_id):
    bad = tmp_path / 'bad.yaml'
    text = PAPER.read_text()
    assert change[0] in text
    bad.write_text(text.replace(change[0], change[1], 1))
    orch = launcher([bad, '--domain-id', domain_id])
    code, out, err = orch.wait(timeout=60)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and key in lines[0], err
    assert 'Traceback' not in err and out == ''
    assert not orch.out_dir.exists() or not any(orch.out_dir.iterdir())
    assert run_processes(orch.out_dir) == []


def test_bad_override_exits_2(launcher, domain_id):
    orch = launcher([PAPER, '--duration', '0.001', '--domain-id', domain_id])
    code, _, err = orch.wait(timeout=60)
    assert code == 2 and 'duration' in err and '--duration' in err and 'Traceback' not in err
    orch = launcher([PAPER, '--controller', 'pid'])
    code, _, err = orch.wait(timeout=60)
    assert code == 2 and 'pid' in err


# formation-run with one thing broken on purpose, from a wrapper that patches the plan
_WRAPPER = """
import sys
from formation_control.formation import node_params
from formation_control.orchestration import orchestrator
{patch}
sys.argv[0] = 'formation-run'
sys.exit(orchestrator.main(sys.argv[1:]))
"""
_BAD_GAIN = """
_follower_params = node_params.follower_params
def follower_params(scenario, name, mode):
    params = _follower_params(scenario, name, mode)
    if name == 'robot2':
        params['gains.K'] = [-1.0, -1.0]    # the scenario's validation is bypassed
    return params
node_params.follower_params = follower_params
"""
_MISSING = "node_params.MODULES['leader'] = 'formation_control.no_such_node'"


@pytest.mark.parametrize('patch, label, words', [
    (_BAD_GAIN, 'robot2_follower_controller', ('exit code 2', 'gains.K')),
    (_MISSING, 'robot1_leader_trajectory', ('exit code 1', 'No module named')),
])
def test_node_failing_at_start(launcher, patch, label, words, domain_id):
    domain = domain_id
    orch = launcher([PAPER, '--domain-id', domain, '--quiet'],
                    wrapper=_WRAPPER.format(patch=patch))
    started = time.monotonic()
    code, out, err = orch.wait(timeout=90)
    assert code == 1, f'{out}\n{err}'
    assert time.monotonic() - started < 60
    assert f'node {label}' in err and 'while starting' in err, err
    for word in words:
        assert word in err, err
    assert 'Traceback (most recent call last)' not in err.split('last lines of')[0]
    assert_nothing_left(orch.out_dir)
    result = json.loads((orch.run_dir() / 'metrics.json').read_text())
    assert result['completed'] is False and label in result['failure']


def test_ctrl_c_stops_the_run_cleanly(launcher, domain_id):
    from formation_control.bag import open_bag
    orch = launcher([PAPER, '--domain-id', domain_id, '--quiet'])
    watch = ClockWatch(domain_id)
    try:
        watch.wait_for(2.0, timeout=90, proc=orch.proc)
    finally:
        watch.close()
    orch.proc.send_signal(signal.SIGINT)
    code, out, err = orch.wait(timeout=60)
    assert code == 130, f'{out}\n{err}'
    assert 'interrupted' in err
    # the steps after Ctrl-C did not run; every message published is in the bag: no loss
    assert 'messages lost' not in out + err, out + err
    # ... and the summary says why: most of them after the interrupt (the run stopped at ~2 s
    # of the scenario's 30 s)
    causes = re.search(r'robot2: (\d+) of the (\d+) control steps did not run \((\d+) '
                       r'interrupted', out)
    assert causes is not None, out
    missing, steps, interrupted = map(int, causes.groups())
    assert steps / 2 < interrupted <= missing <= steps, out
    assert_nothing_left(orch.out_dir)
    run_dir = orch.run_dir()
    with open_bag(run_dir / 'bag') as bag:
        assert not bag.truncated, bag.truncation_reason
        counts = {t.name: t.count for t in bag.topics()}
    assert 200 <= counts['/robot1/odom'] < 3001
    result = json.loads((run_dir / 'metrics.json').read_text())
    assert result['interrupted'] is True and result['metrics']['robot2'] is not None


def _kill_follower_mid_run(launcher, tmp_path, domain, respawn):
    scenario = tmp_path / 'death.yaml'
    text = PAPER.read_text()
    if respawn:
        text = text.replace('  robot3:\n', '  robot3:\n    respawn: true\n')
    scenario.write_text(text)
    assert load_scenario(scenario).robots['robot3'].respawn is respawn
    orch = launcher([scenario, '--domain-id', domain, '--quiet'],
                    env=run_env(**UDP_ONLY))
    watch = ClockWatch(domain)
    try:
        watch.wait_for(1.0, timeout=90, proc=orch.proc)
    finally:
        watch.close()
    os.kill(pid_of(orch.out_dir, 'robot3_follower_controller'), signal.SIGKILL)
    return orch


def test_node_dying_mid_run_ends_the_run(launcher, tmp_path, domain_id):
    from formation_control.bag import open_bag
    orch = _kill_follower_mid_run(launcher, tmp_path, domain_id, respawn=False)
    code, out, err = orch.wait(timeout=90)
    assert code == 1, f'{out}\n{err}'
    assert 'node robot3_follower_controller' in err and 'killed by SIGKILL' in err, err
    assert 'during the run' in err and 'last lines of' in err
    assert_nothing_left(orch.out_dir)
    with open_bag(orch.run_dir() / 'bag') as bag:
        assert not bag.truncated, bag.truncation_reason
        assert {t.name for t in bag.topics()} >= {'/robot3/odom', '/robot3/cmd_accel'}


def test_respawn_keeps_the_run_going(launcher, tmp_path, domain_id):
    orch = _kill_follower_mid_run(launcher, tmp_path, domain_id, respawn=True)
    code, out, err = orch.wait(timeout=120)
    assert code == 0, f'{out}\n{err}'
    assert 'respawning' in err
    assert_nothing_left(orch.out_dir)
    run_dir = orch.run_dir()
    log = (run_dir / 'logs' / 'robot3_follower_controller.log').read_text()
    assert 'respawned (1)' in log
    from formation_control.analysis import runs as run_analysis
    run = run_analysis.load_run(run_dir / 'bag')
    series = run.followers['robot3']
    assert series.t[-1] == pytest.approx(30.0 - 0.01)    # it answered up to the end
    assert math.isfinite(run.metrics()['robot3']['rms_l'])
    # robot2 is unaffected: every step of it is in the bag
    assert len(run.followers['robot2'].t) == 3000
    assert not np.isnan(run.followers['robot2'].s_l).any()
    # robot3's steps the bag lacks (those its killed process answered without publishing all,
    # and the new process's formation topics until the recorder matched its writers) are a
    # note of the summary, not a loss that fails the run
    partial = np.zeros(len(series.t), dtype=bool)
    for key in summary.SERIES_KEYS:
        partial |= np.isnan(getattr(series, key))
    lacking = 3000 - len(series.t) + int(partial.sum())
    assert ('robot3: ' in out and 'lack data in the bag' in out) == (lacking > 0), out
    assert 'messages lost' not in out + err, out + err


def test_nothing_outlives_a_killed_orchestrator(launcher, domain_id):
    """SIGKILL on formation-run itself: the kernel sends SIGTERM to every node (PDEATHSIG)."""
    from formation_control.bag import open_bag
    orch = launcher([PAPER, '--domain-id', domain_id, '--quiet'],
                    env=run_env(**UDP_ONLY))
    watch = ClockWatch(domain_id)
    try:
        watch.wait_for(1.0, timeout=90, proc=orch.proc)
    finally:
        watch.close()
    assert len(run_processes(orch.out_dir)) == 5
    os.kill(orch.proc.pid, signal.SIGKILL)
    orch.proc.wait(timeout=10)
    deadline = time.monotonic() + 20.0
    while run_processes(orch.out_dir) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert_nothing_left(orch.out_dir)
    with open_bag(orch.run_dir() / 'bag') as bag:     # SIGTERM: the recorder closed it
        assert not bag.truncated, bag.truncation_reason
