"""The recorder node, run as its own process, records what a publisher process sends.

A publisher child publishes N messages on three topics of different types (one of them
transient-local) once the recorder's subscriptions have matched its publishers; the recorder is
then stopped with SIGINT or SIGTERM, and the bag must open with rosbags and mcap with every
message, the right types and the publishers' QoS, and the recorder must have exited with 0.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import textwrap
import time

from mcap.reader import make_reader
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_typestore, Stores
import yaml

from formation_control import bag

from support.runs import UDP_ONLY

pytest.importorskip('rclpy')

ROOT = Path(__file__).resolve().parents[2]
N = 300
TYPES = {'/rec/odom': 'nav_msgs/msg/Odometry', '/rec/cmd_accel': 'geometry_msgs/msg/AccelStamped',
         '/clock': 'rosgraph_msgs/msg/Clock'}

PUBLISHER = textwrap.dedent('''
    """Publish N messages on three topics once each has a matched subscriber."""
    import sys
    import time

    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import AccelStamped
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock

    n = int(sys.argv[1])
    rclpy.init()
    node = rclpy.create_node('test_publisher')
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    odom = node.create_publisher(Odometry, '/rec/odom', reliable)
    accel = node.create_publisher(AccelStamped, '/rec/cmd_accel', latched)
    clock = node.create_publisher(Clock, '/clock', reliable)
    publishers = (odom, accel, clock)
    deadline = time.monotonic() + 60
    while not all(p.get_subscription_count() >= 1 for p in publishers):
        if time.monotonic() > deadline:
            print('TIMEOUT waiting for the recorder', flush=True)
            sys.exit(3)
        time.sleep(0.02)
    print('MATCHED', flush=True)
    for i in range(n):
        c = Clock()
        c.clock.sec, c.clock.nanosec = 1000 + i, 250
        clock.publish(c)
        o = Odometry()
        o.header.frame_id = 'world'
        o.child_frame_id = 'rec/base_link'
        o.pose.pose.position.x = float(i)
        odom.publish(o)
        a = AccelStamped()
        a.accel.linear.x = 0.5 * i
        accel.publish(a)
        if i % 50 == 49:
            time.sleep(0.01)
    acked = all(p.wait_for_all_acked(Duration(seconds=20)) for p in publishers)
    print('DONE' if acked else 'NOT ACKED', flush=True)
    node.destroy_node()
    rclpy.shutdown()
    sys.exit(0 if acked else 4)
''')


def run_env(domain):
    env = dict(os.environ)
    env.update(UDP_ONLY, ROS_DOMAIN_ID=str(domain),   # nothing left in /dev/shm if killed
               PYTHONUNBUFFERED='1')
    env['PYTHONPATH'] = os.pathsep.join(
        [str(ROOT)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    return env


@pytest.fixture
def processes():
    """Start children in their own session; whatever is left at the end is killed."""
    started = []

    def start(args, env, **kwargs):
        proc = subprocess.Popen(args, env=env, start_new_session=True, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, **kwargs)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=10)


def _recorder_args(output, *params):
    args = [sys.executable, '-m', 'formation_control.nodes.recorder', '--ros-args',
            '-p', f'output:={output}', '-p', 'discovery_period:=0.2']
    for param in params:
        args += ['-p', param]
    return args


def _run(tmp_path, processes, domain, stop_signal, *params, then=()):
    """Record one publisher run; return (recorder exit code, its output, the bag path).

    ``then``: signals sent over and over, every 2 ms, after ``stop_signal`` until the recorder
    ends (a user pressing Ctrl-C again while the bag is finalised).
    """
    env = run_env(domain)
    script = tmp_path / 'publisher.py'
    script.write_text(PUBLISHER)
    output = tmp_path / 'bag'
    recorder = processes(_recorder_args(output, *params), env)
    publisher = processes([sys.executable, str(script), str(N)], env)
    deadline = time.monotonic() + 120
    while publisher.poll() is None:
        if recorder.poll() is not None:
            pytest.fail('the recorder stopped early:\n' + recorder.communicate()[0])
        if time.monotonic() > deadline:
            pytest.fail('the publisher did not finish in time')
        time.sleep(0.05)
    pub_out = publisher.communicate()[0]
    assert publisher.returncode == 0, pub_out
    assert 'MATCHED' in pub_out and 'DONE' in pub_out, pub_out
    assert recorder.poll() is None, recorder.communicate()[0]
    os.killpg(recorder.pid, stop_signal)
    deadline = time.monotonic() + 30
    while then and recorder.poll() is None and time.monotonic() < deadline:
        for signum in then:
            try:
                os.killpg(recorder.pid, signum)
            except ProcessLookupError:
                break
        time.sleep(0.002)
    try:
        rec_out, _ = recorder.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail(f'the recorder did not stop on {stop_signal.name}')
    return recorder.returncode, rec_out, output


def _check_bag(output, topics):
    """Check that the bag opens with rosbags, mcap and our reader, N messages per topic."""
    with AnyReader([output], default_typestore=get_typestore(Stores.EMPTY)) as reader:
        counts = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        for topic in topics:
            assert counts[topic] == (TYPES[topic], N)
        xs = [reader.deserialize(raw, c.msgtype).pose.pose.position.x
              for c, _, raw in reader.messages() if c.topic == '/rec/odom']
        assert xs == [float(i) for i in range(N)]
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        assert qos['/rec/odom'][0].reliability.name == 'RELIABLE'
        assert qos['/rec/cmd_accel'][0].durability.name == 'TRANSIENT_LOCAL'
    with open(next(output.glob('*.mcap')), 'rb') as stream:
        mcap = make_reader(stream, validate_crcs=True)
        assert mcap.get_header().profile == 'ros2'
        summary = mcap.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        for topic in topics:
            channel = channels[topic]
            assert channel.message_encoding == 'cdr'
            assert summary.schemas[channel.schema_id].encoding == 'ros2msg'
            assert summary.schemas[channel.schema_id].name == TYPES[topic]
            assert summary.statistics.channel_message_counts[channel.id] == N
            assert channel.metadata['topic_type_hash'] == bag.type_description_hash(
                TYPES[topic])
    info = yaml.safe_load((output / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    recorded = {t['topic_metadata']['name']: t['message_count']
                for t in info['topics_with_message_count']}
    assert all(recorded[topic] == N for topic in topics)
    with bag.open_bag(output) as reader:
        assert not reader.truncated
        log_times = [m.log_time_ns for m in reader.messages()]
        assert log_times == sorted(log_times)
        return reader.topics(), list(reader.messages(topics=['/clock']))


def test_sigint_records_every_message_of_every_topic(tmp_path, processes):
    start = time.time_ns()
    code, out, output = _run(tmp_path, processes, 60, signal.SIGINT)
    assert code == 0, out
    assert 'Traceback' not in out, out
    topics, clock = _check_bag(output, TYPES)
    assert {t.name for t in topics} >= set(TYPES)  # everything, /rosout etc. too
    assert all(start <= m.log_time_ns <= time.time_ns() for m in clock)  # system time
    for topic in TYPES:
        assert f'{topic}: {N} messages' in out, out


def test_further_signals_during_the_shutdown_do_not_cut_the_bag_short(tmp_path, processes,
                                                                      domain_id):
    # SIGINT, then SIGINT and SIGTERM every 2 ms until it exits: the signals only ask the
    # runtime's loop to end, so the drain and the bag's summary and metadata.yaml are complete
    code, out, output = _run(tmp_path, processes, domain_id, signal.SIGINT,
                             then=(signal.SIGINT, signal.SIGTERM))
    assert code == 0, out
    assert 'Traceback' not in out and 'KeyboardInterrupt' not in out, out
    _check_bag(output, TYPES)
    for topic in TYPES:
        assert f'{topic}: {N} messages' in out, out


def test_sigterm_with_topic_list_and_sim_time(tmp_path, processes):
    code, out, output = _run(tmp_path, processes, 61, signal.SIGTERM,
                             'topics:=[/clock, rec/odom, /rec/cmd_accel]', 'use_sim_time:=true')
    assert code == 0, out
    assert 'Traceback' not in out, out
    topics, clock = _check_bag(output, TYPES)
    assert sorted(t.name for t in topics) == sorted(TYPES)  # only the listed ones
    # log time = the latest /clock at receipt: each /clock message carries its own time
    assert [m.log_time_ns for m in clock] == [(1000 + i) * 10**9 + 250 for i in range(N)]
    with bag.open_bag(output) as reader:
        for message in reader.messages():
            assert message.log_time_ns <= (1000 + N - 1) * 10**9 + 250


def test_refuses_to_overwrite_an_existing_bag(tmp_path, processes):
    output = tmp_path / 'old_bag'
    output.mkdir()
    (output / 'metadata.yaml').write_text('precious')
    recorder = processes(_recorder_args(output), run_env(62))
    out, _ = recorder.communicate(timeout=60)
    assert recorder.returncode == 1, out
    assert 'refusing to overwrite' in out, out
    assert (output / 'metadata.yaml').read_text() == 'precious'
    assert sorted(p.name for p in output.iterdir()) == ['metadata.yaml']


def test_output_is_required(processes):
    recorder = processes([sys.executable, '-m', 'formation_control.nodes.recorder'], run_env(63))
    out, _ = recorder.communicate(timeout=60)
    assert recorder.returncode == 2, out
    assert 'bad parameter output: is required' in out, out
    assert 'Traceback' not in out, out


@pytest.mark.parametrize('param, reason', [
    ('discovery_period:=100.0', 'bad parameter discovery_period: must be within [0.05, 60], '
                                'got 100.0'),
    ('compression:=gzip', "bad parameter compression: must be one of "),
    ('topics:=[/a b]', "bad parameter topics: '/a b' is not a valid topic name"),
    ('output:=5', 'bad parameter output: must be of type string, got 5')])
def test_bad_parameters_exit_2_naming_the_parameter(processes, tmp_path, param, reason):
    args = ([] if param.startswith('output') else ['-p', f'output:={tmp_path / "bag"}'])
    recorder = processes([sys.executable, '-m', 'formation_control.nodes.recorder',
                          '--ros-args', *args, '-p', param], run_env(63))
    out, _ = recorder.communicate(timeout=60)
    assert recorder.returncode == 2, out
    assert reason in out, out
    assert 'Traceback' not in out, out
    assert not (tmp_path / 'bag').exists()      # refused before the bag was created


def test_subscription_qos_follows_the_offers():
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from formation_control.ros.qos import STATE_QOS
    from formation_control.nodes.recorder import offered_qos, RECORD_DEPTH, subscription_qos
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         deadline=Duration(seconds=2, nanoseconds=5))
    qos = subscription_qos([reliable, reliable])
    assert qos.reliability == ReliabilityPolicy.RELIABLE and qos.depth == RECORD_DEPTH
    assert qos.history == HistoryPolicy.KEEP_LAST and RECORD_DEPTH >= STATE_QOS.depth
    assert qos.durability == DurabilityPolicy.VOLATILE
    assert subscription_qos([reliable, best_effort]).reliability == \
        ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos([latched]).durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert subscription_qos([latched, reliable]).durability == DurabilityPolicy.VOLATILE
    entry = offered_qos(latched)
    assert (entry['history'], entry['depth'], entry['reliability'], entry['durability']) == \
        ('keep_last', 1, 'reliable', 'transient_local')
    assert entry['deadline'] == {'sec': 2, 'nsec': 5}
    assert set(entry) == set(bag.qos_profile())


def test_drain_records_what_the_executor_has_not_handed_over(tmp_path, monkeypatch, domain_id):
    """Messages that arrived but were never dispatched are taken and recorded by close()."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from formation_control.nodes.recorder import Recorder
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.setenv('FASTDDS_BUILTIN_TRANSPORTS', 'UDPv4')
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id, args=[
        '--ros-args', '-p', f'output:={tmp_path / "drained"}', '-p', 'topics:=[/clock]'])
    try:
        recorder = Recorder(context=context)
        other = rclpy.create_node('drain_publisher', context=context)
        publisher = other.create_publisher(
            Clock, '/clock', QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE))
        deadline = time.monotonic() + 30
        while publisher.get_subscription_count() < 1:  # no executor: discover by hand
            assert time.monotonic() < deadline, 'the recorder never subscribed'
            recorder.discover()
            time.sleep(0.02)
        for i in range(200):
            msg = Clock()
            msg.clock.sec = i
            publisher.publish(msg)
        assert publisher.wait_for_all_acked(Duration(seconds=20))
        lines = recorder.close()  # nothing was spun: every message is still waiting
        assert 'closed: 200 messages on 1 topics (200 taken at shutdown)' in lines[-1], lines
        assert '/clock: 200 messages' in lines
        other.destroy_node()
        recorder.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    with bag.open_bag(tmp_path / 'drained') as reader:
        secs = [bag.deserialize(m.data, m.type).clock.sec for m in reader.messages()]
    assert secs == list(range(200))


def test_warns_about_a_later_publisher_it_cannot_match(tmp_path, monkeypatch, capfd, domain_id):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from formation_control.nodes.recorder import Recorder
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.setenv('FASTDDS_BUILTIN_TRANSPORTS', 'UDPv4')
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id,
               args=['--ros-args', '-p', f'output:={tmp_path / "mixed"}'])
    try:
        recorder = Recorder(context=context)
        other = rclpy.create_node('mixed_publishers', context=context)
        reliable = other.create_publisher(
            Clock, '/mixed', QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        deadline = time.monotonic() + 30
        while reliable.get_subscription_count() < 1:
            assert time.monotonic() < deadline, 'the recorder never subscribed'
            recorder.discover()
            time.sleep(0.02)
        recorder.discover()
        assert '/mixed' not in recorder._warned  # every publisher matches so far
        other.create_publisher(
            Clock, '/mixed', QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        while '/mixed' not in recorder._warned:
            assert time.monotonic() < deadline, 'no warning about the best-effort publisher'
            recorder.discover()
            time.sleep(0.02)
        recorder.close()
        other.destroy_node()
        recorder.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    assert "publishes '/mixed' with a QoS" in capfd.readouterr().err
