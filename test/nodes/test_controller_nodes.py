"""Tests of the leader_trajectory and follower_controller nodes.

Each node runs as a child process (``python -m formation_control.nodes.follower_controller
--ros-args -r __ns:=/robot2 --params-file FILE``, in its own session, stopped with SIGINT,
killed if it hangs) and the test plays the simulator: a test-side rclpy node publishes the robots'
odometry, built with ``odom_fields`` from known states and stamped t, and checks the commands
and formation topics against what the pure core (Follower, LeaderController) computes offline
for the same measurements — with exact float equality. Every test has its own ROS_DOMAIN_ID
(the domain_id fixture) and UDP transport only (support.runs.UDP_ONLY: a killed process
leaves no shared memory behind); every wait polls matched counts or messages and is bounded.
"""

import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip('rclpy')
yaml = pytest.importorskip('yaml')

from geometry_msgs.msg import AccelStamped, Vector3Stamped  # noqa: E402
from nav_msgs.msg import Path as PathMsg  # noqa: E402
from rcl_interfaces.msg import ParameterEvent  # noqa: E402
from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from rclpy.qos import ReliabilityPolicy  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from formation_control.ros import conversions, odometry, runtime  # noqa: E402
from formation_control.formation.closed_loop import build_trajectory  # noqa: E402
from formation_control.core.trajectories import LeaderController  # noqa: E402
from formation_control.plants.unicycle import odom_fields, UnicycleRobot  # noqa: E402

from support.runs import UDP_ONLY  # noqa: E402
from support.nodes import (check_formation, FOLLOWER, FOLLOWER_MODULE, FORMATION,  # noqa: E402
                           get_params, LEADER, LEADER_MODULE, measure, NS, odom_msg,
                           offline_follower, PATH_QOS, PERIOD_NS, QOS, Robot, set_params, stamp_of,
                           start_pair, wait_matched)

ROOT = Path(__file__).resolve().parents[2]


# --- helpers -----------------------------------------------------------------------------------


# --- pure parts ----------------------------------------------------------------------------------
def test_odometry_reader_reads_the_serialized_fields_bit_for_bit():
    state = (1.25, -3.5, 2.9, 0.3, -0.2, 0.7)
    msg = odom_msg('robot2', 12 * NS + 345, state)
    sample = odometry.OdometryReader('world').read(serialize_message(msg))
    assert sample.stamp_ns == 12 * NS + 345
    assert sample.frame_ok and sample.frame_id is None
    assert sample.fields == odom_fields(state)
    other = odometry.OdometryReader('map').read(serialize_message(msg))
    assert not other.frame_ok and other.frame_id == 'world'
    assert other.fields == odom_fields(state)
    with pytest.raises(ValueError):
        odometry.OdometryReader('world').read(serialize_message(msg)[:200])


def test_writers_produce_what_rclpy_serializes():
    accel = conversions.accel_writer('robot2/base_link')
    assert accel.raw
    msg = AccelStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 3, 99
    msg.header.frame_id = 'robot2/base_link'
    msg.accel.linear.x, msg.accel.angular.z = -1.5, 0.25
    from rclpy.serialization import deserialize_message
    got = deserialize_message(accel.pack(3 * NS + 99, -1.5, 0.0, 0.0, 0.0, 0.0, 0.25),
                              AccelStamped)
    assert got == msg
    vec = conversions.vector_writer('')
    got = deserialize_message(vec.pack(7, 1.0, 2.0, 0.0), Vector3Stamped)
    assert (got.header.stamp.nanosec, got.vector.x, got.vector.y) == (7, 1.0, 2.0)


# --- follower ------------------------------------------------------------------------------------
def test_follower_commands_equal_the_offline_follower(nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', FOLLOWER, domain, 'f')
    ros.watch.append(proc)
    lead, fol = Robot(ros, 'robot1'), Robot(ros, 'robot2', formation=True)
    wait_matched(ros, [lead, fol], {'robot1': 1, 'robot2': 1, 'controlled': ('robot2',)})

    leader, follower, law = start_pair()
    offline = offline_follower(FOLLOWER)
    steps = 40
    for n in range(steps):
        stamp = n * PERIOD_NS
        t = stamp / 1e9
        lm, fm = measure(leader.state), measure(follower.state)
        u_lead = law.step(lm, t)
        a, b, problem = offline.command(lm, fm, t)
        assert problem is None
        if n % 2:   # either arrival order pairs the two odometries
            fol.publish(stamp, follower.state)
            lead.publish(stamp, leader.state)
        else:
            lead.publish(stamp, leader.state)
            fol.publish(stamp, follower.state)
        ros.spin_until(lambda: fol.command_for(stamp) and fol.formation_count() > n,
                       what=f'command {n}')
        assert fol.command_for(stamp) == [(a, b)]
        check_formation(fol, stamp, offline, n)
        if n == 20:
            # the simulator re-sends this step (with other numbers, which must be ignored)
            # and floods the leader's odometry: same command again, no new step
            fol.publish(stamp, (9.0, 9.0, 1.0, 0.0, 0.0, 0.0))
            for _ in range(20):
                lead.publish(stamp, (5.0, 5.0, 0.0, 0.0, 0.0, 0.0))
            ros.spin_until(lambda: len(fol.command_for(stamp)) == 2, what='the re-sent command')
            assert fol.command_for(stamp) == [(a, b), (a, b)]
        leader.step(u_lead, t, 0.01, 10)
        follower.step((a, b), t, 0.01, 10)
    # nothing more than one command per stamp (plus the one re-send) and one formation set
    assert len(fol.commands) == steps + 1
    assert all(len(log) == steps for log in fol.formation.values())
    assert proc.stop() == 0


def test_follower_runtime_parameters(nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    params = dict(FOLLOWER, clock_from_odom=True)
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', params, domain, 'f')
    ros.watch.append(proc)
    lead, fol = Robot(ros, 'robot1'), Robot(ros, 'robot2', formation=True)
    wait_matched(ros, [lead, fol], {'robot1': 1, 'robot2': 1, 'controlled': ('robot2',)})
    events = []
    ros.node.create_subscription(ParameterEvent, '/parameter_events', events.append, QOS)
    setter = ros.node.create_client(SetParameters, '/robot2/follower_controller/set_parameters')
    getter = ros.node.create_client(GetParameters, '/robot2/follower_controller/get_parameters')

    leader, follower, law = start_pair()
    offline = offline_follower(FOLLOWER)
    for n in range(30):
        if n == 5:
            results = set_params(ros, setter, desired_l=0.35)
            assert results[0].successful, results[0].reason
            offline.set_desired(0.35, FOLLOWER['desired_psi'])
            # clock_from_odom: no /clock subscription, the ROS time is the last stamp
            ros.spin_until(lambda: [e for e in events
                                    if e.node == '/robot2/follower_controller'],
                           what='the parameter event')
            event = [e for e in events if e.node == '/robot2/follower_controller'][-1]
            assert stamp_of(event) == 4 * PERIOD_NS
            assert [p.name for p in event.changed_parameters] == ['desired_l']
            # the graph is eventually consistent: the node's entry may come after its topics
            ros.spin_until(lambda: ('follower_controller', '/robot2')
                           in ros.node.get_node_names_and_namespaces(), what='the graph')
            subs = dict(ros.node.get_subscriber_names_and_types_by_node(
                'follower_controller', '/robot2'))
            assert '/robot2/odom' in subs and '/clock' not in subs
        if n == 8:
            bad = set_params(ros, setter, desired_l=-1.0)
            assert not bad[0].successful and 'desired_l' in bad[0].reason
            bad = set_params(ros, setter, **{'gains.p1': [8, 8]})
            assert not bad[0].successful and 'p1' in bad[0].reason and 'odd' in bad[0].reason
            bad = set_params(ros, setter, controller='smc')
            assert not bad[0].successful and bad[0].reason
            assert get_params(ros, getter, 'desired_l', 'gains.p1') == [0.35, [9, 9]]
        if n == 12:
            ok = set_params(ros, setter, **{'gains.K': [3.0, 3.0]})
            assert ok[0].successful, ok[0].reason
            offline.controller.set_params({'K': [3.0, 3.0]})
        if n == 15:   # an integer for a double parameter is taken as the double
            ok = set_params(ros, setter, desired_l=1)
            assert ok[0].successful, ok[0].reason
            offline.set_desired(1.0, FOLLOWER['desired_psi'])
            assert get_params(ros, getter, 'desired_l') == [1.0]
        stamp = n * PERIOD_NS
        t = stamp / 1e9
        lm, fm = measure(leader.state), measure(follower.state)
        u_lead = law.step(lm, t)
        a, b, problem = offline.command(lm, fm, t)
        lead.publish(stamp, leader.state)
        fol.publish(stamp, follower.state)
        ros.spin_until(lambda: fol.command_for(stamp) and fol.formation_count() > n,
                       what=f'step {n}')
        assert fol.command_for(stamp) == [(a, b)]
        check_formation(fol, stamp, offline, n)
        leader.step(u_lead, t, 0.01, 10)
        follower.step((a, b), t, 0.01, 10)
    desired = [m.vector.x for m in fol.formation['desired']]
    assert desired[:5] == [0.26] * 5
    assert desired[5] == 0.26 and 0.26 < desired[7] < 0.35    # a minimum-jerk move ...
    assert desired[14] == pytest.approx(0.35, abs=1e-12)      # ... that arrives in 50 ms
    assert proc.stop() == 0


def test_follower_brakes_on_bad_odometry(nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', FOLLOWER, domain, 'f')
    ros.watch.append(proc)
    lead, fol = Robot(ros, 'robot1'), Robot(ros, 'robot2', formation=True)
    wait_matched(ros, [lead, fol], {'robot1': 1, 'robot2': 1, 'controlled': ('robot2',)})
    leader, follower, _ = start_pair()
    offline = offline_follower(FOLLOWER)
    good = odom_fields(follower.state)

    def step(n, own_fields, lead_fields=None, frame='world'):
        stamp = n * PERIOD_NS
        lead.publish(stamp, fields=lead_fields or odom_fields(leader.state), frame=frame)
        fol.publish(stamp, fields=own_fields)
        ros.spin_until(lambda: fol.command_for(stamp), what=f'command {n}')
        return fol.command_for(stamp)[-1]

    assert step(0, good) == offline.command(measure(leader.state), measure(follower.state),
                                            0.0)[:2]
    v, w = good[4], good[6]
    nan_pose = (math.nan,) + good[1:]
    assert step(1, nan_pose) == (-2.0 * v, -2.0 * w)          # finite braking command
    nan_twist = good[:4] + (math.inf, 0.0, math.nan)
    assert step(2, nan_twist) == (0.0, 0.0)
    assert step(3, good, lead_fields=(math.nan,) * 7) == (-2.0 * v, -2.0 * w)
    assert step(4, good, frame='map') == (-2.0 * v, -2.0 * w)  # the leader's frame is wrong
    a_max = FOLLOWER['a_max']
    fast = good[:4] + (10.0,) + good[5:]
    assert step(5, fast, lead_fields=(math.nan,) * 7) == (-a_max, -2.0 * w)   # clipped
    # a stamp older than the last one: braking for that stamp, no controller step
    fol.publish(2 * PERIOD_NS, fields=good)
    ros.spin_until(lambda: len(fol.command_for(2 * PERIOD_NS)) == 2, what='old-stamp brake')
    assert fol.command_for(2 * PERIOD_NS)[-1] == (-2.0 * v, -2.0 * w)
    # the controller stepped once only (step 0): the next good step matches offline
    a, b, _ = offline.command(measure(leader.state), measure(follower.state), 0.06)
    assert step(6, good) == (a, b)
    ros.spin_until(lambda: fol.formation_count() == 2, what='formation topics of step 6')
    assert all(stamp_of(log[-1]) == 6 * PERIOD_NS for log in fol.formation.values())
    assert 'braking' in proc.output()
    assert proc.stop() == 0


def test_lockstep_follower_recovers_by_itself_from_a_forged_step(nodes, ros_factory, domain_id):
    # issue 11: a forged stamp must not become "the last stamp" for good. A pair stamped
    # 0.5 s ahead (within the 1 s window, so it is stepped) is followed by the real steps
    # 1, 2, ...: the follower brakes on those (behind its last step) until MAX_BACKWARDS of
    # them agree with the leader's, then forgets the forged step and steps the law again.
    from formation_control.ros.robot_node import MAX_BACKWARDS
    ros = ros_factory(domain_id)
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', FOLLOWER, domain_id, 'f')
    ros.watch.append(proc)
    lead, fol = Robot(ros, 'robot1'), Robot(ros, 'robot2', formation=True)
    wait_matched(ros, [lead, fol], {'robot1': 1, 'robot2': 1, 'controlled': ('robot2',)})
    leader, follower, _ = start_pair()
    good = odom_fields(follower.state)
    v, w = good[4], good[6]

    def step(n):
        stamp = n * PERIOD_NS
        lead.publish(stamp, fields=odom_fields(leader.state))
        fol.publish(stamp, fields=good)
        ros.spin_until(lambda: fol.command_for(stamp), what=f'command {n}')
        return fol.command_for(stamp)[-1]

    def stepped(n):
        return any(stamp_of(m) == n * PERIOD_NS for m in fol.formation['error'])

    step(0)
    step(50)                                       # the forged pair: stepped
    ros.spin_until(lambda: stepped(50), what='formation topics of the forged step')
    for n in range(1, MAX_BACKWARDS):
        assert step(n) == (-2.0 * v, -2.0 * w), n  # behind the last step: braking
    for n in range(MAX_BACKWARDS, MAX_BACKWARDS + 3):
        step(n)
        # the formation topics go out with the step's command: 2 s is ample
        ros.spin_until(lambda: stepped(n), 2.0, f'formation topics of step {n}')
    assert not any(stepped(n) for n in range(1, MAX_BACKWARDS))
    assert f'{MAX_BACKWARDS} odometry stamps agree on t = ' in proc.output()
    assert proc.stop() == 0


def test_follower_realtime_brakes_on_stale_and_invalid_odometry(nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    params = dict(FOLLOWER, use_sim_time=False, mode='realtime', odom_timeout=0.3)
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', params, domain, 'f')
    ros.watch.append(proc)
    lead, fol = Robot(ros, 'robot1'), Robot(ros, 'robot2', formation=True)
    wait_matched(ros, [lead, fol], {'robot1': 1, 'robot2': 1, 'controlled': ('robot2',)})
    leader, follower, _ = start_pair()
    lstate, fstate = leader.state, follower.state
    v, w = odom_fields(fstate)[4], odom_fields(fstate)[6]
    clock = ros.node.get_clock()

    def publish(lead_fields=None, own_fields=None, lead_offset=0):
        now = clock.now().nanoseconds
        lead.publish(now - lead_offset, fields=lead_fields or odom_fields(lstate))
        fol.publish(now, fields=own_fields or odom_fields(fstate))

    def publish_until(predicate, what, **kwargs):
        count = len(fol.commands)

        def tick():
            publish(**kwargs)
            return predicate(fol.commands[count:])
        ros.spin_until(tick, 10.0, what)

    def braking(msgs):
        return any((m.accel.linear.x, m.accel.angular.z) == (-2 * v, -2 * w) for m in msgs)

    # fresh, valid odometry: the timer steps the controller (formation topics flow) and does
    # not brake once it has both robots' odometry (a tick between the two first messages
    # rightly brakes: 'no odometry from /robot1/odom')
    publish_until(lambda msgs: len(fol.formation['error']) > 2, 'controller steps')
    first = fol.formation['error'][0].header.stamp
    first_ns = first.sec * NS + first.nanosec
    assert not braking([m for m in fol.commands
                        if m.header.stamp.sec * NS + m.header.stamp.nanosec >= first_ns])
    publish_until(braking, 'braking on NaN', own_fields=(math.nan,) + odom_fields(fstate)[1:])
    stepped = len(fol.formation['error'])
    # the leader's odometry is stale (stamped 1 s ago): braking
    publish_until(lambda msgs: len(msgs) > 3 and braking(msgs[-2:]),
                  'braking on stale leader odometry', lead_offset=NS)
    braked = len(fol.formation['error'])
    assert braked - stepped <= 2    # no steps while braking (but one in flight)
    assert 'braking' in proc.output()
    assert proc.stop() == 0


def test_follower_namespace_placement(nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    proc = nodes.start(FOLLOWER_MODULE, '/robot3', FOLLOWER, domain, 'f')
    ros.watch.append(proc)
    lead, fol = Robot(ros, 'robot1'), Robot(ros, 'robot3', formation=True)
    wait_matched(ros, [lead, fol], {'robot1': 1, 'robot3': 1, 'controlled': ('robot3',)})
    expected_pubs = {'/robot3/cmd_accel'} | {f'/robot3/formation/{n}' for n in FORMATION}
    graph = {}

    def in_graph():
        if ('follower_controller', '/robot3') not in ros.node.get_node_names_and_namespaces():
            return False
        graph['pubs'] = dict(ros.node.get_publisher_names_and_types_by_node(
            'follower_controller', '/robot3'))
        graph['subs'] = dict(ros.node.get_subscriber_names_and_types_by_node(
            'follower_controller', '/robot3'))
        return expected_pubs <= set(graph['pubs']) and \
            {'/robot3/odom', '/robot1/odom'} <= set(graph['subs'])
    ros.spin_until(in_graph, what='the node and its topics in the graph')
    topics, subs = graph['pubs'], graph['subs']
    assert topics['/robot3/cmd_accel'] == ['geometry_msgs/msg/AccelStamped']
    for name in FORMATION:
        assert topics[f'/robot3/formation/{name}'] == ['geometry_msgs/msg/Vector3Stamped']
    assert subs['/robot3/odom'] == subs['/robot1/odom'] == ['nav_msgs/msg/Odometry']
    assert subs['/clock'] == ['rosgraph_msgs/msg/Clock']     # use_sim_time
    leader, follower, _ = start_pair()
    lead.publish(0, leader.state)
    fol.publish(0, follower.state)
    ros.spin_until(lambda: fol.command_for(0), what='a command on /robot3/cmd_accel')
    assert fol.commands[0].header.frame_id == 'robot3/base_link'
    assert proc.stop() == 0


def test_one_process_hosts_several_followers(nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    params = {'/robot2/follower_controller': FOLLOWER,
              '/robot3/follower_controller': dict(FOLLOWER, desired_l=0.4, desired_psi=2.0)}
    proc = nodes.start(FOLLOWER_MODULE, None, params, domain, 'multi',
                       extra=('--robots', 'robot2', 'robot3'))
    ros.watch.append(proc)
    lead = Robot(ros, 'robot1')
    fols = {name: Robot(ros, name, formation=True) for name in ('robot2', 'robot3')}
    wait_matched(ros, [lead, *fols.values()],
                 {'robot1': 2, 'robot2': 1, 'robot3': 1, 'controlled': tuple(fols)})
    leader, follower, law = start_pair()
    offline = {name: offline_follower(params[f'/{name}/follower_controller']) for name in fols}
    for n in range(10):
        stamp = n * PERIOD_NS
        t = stamp / 1e9
        lm, fm = measure(leader.state), measure(follower.state)
        lead.publish(stamp, leader.state)
        for name, robot in fols.items():    # both follow robot1 from the same state
            robot.publish(stamp, follower.state)
        for name, robot in fols.items():
            a, b, _ = offline[name].command(lm, fm, t)
            ros.spin_until(lambda: robot.command_for(stamp), what=f'{name} command {n}')
            assert robot.command_for(stamp) == [(a, b)]
        leader.step(law.step(lm, t), t, 0.01, 10)
        follower.step(fols['robot2'].command_for(stamp)[0], t, 0.01, 10)
    assert fols['robot2'].commands[-1].header.frame_id == 'robot2/base_link'
    assert fols['robot3'].commands[-1].header.frame_id == 'robot3/base_link'
    assert proc.stop() == 0
    assert 'robot3.follower_controller]: exiting: 10 controller steps' in proc.output()


BAD_START = [
    ({'gains.p1': [8, 9]}, 'gains.p1'),                       # even p
    ({'gains.p1': [7, 7], 'gains.q1': [7, 7]}, 'gains.p1'),   # p <= q
    ({'gains.K': [-1.0, 2.0]}, 'gains.K'),                    # negative gain
    ({'desired_l': 0.0}, 'desired_l'),
    ({'desired_l': -0.5}, 'desired_l'),
    ({'controller': 'pid'}, 'controller'),
    ({'leader': ''}, 'leader'),
    ({'gains.c_s': [1.0, 1.0]}, 'gains.c_s'),                 # a gain the law does not have
    ({'schedule.t': [1.0], 'schedule.l': [0.3]}, 'schedule.psi'),
    ({'command_interface': 'velocity'}, 'command_interface'),
    ({'v_max': -1.0}, 'v_max'),
]


def test_bad_start_parameters_exit_2_naming_the_parameter(nodes, domain_id):
    domain = domain_id
    procs = []
    for i, (change, name) in enumerate(BAD_START):
        params = dict(FOLLOWER)
        params.update(change)
        procs.append((nodes.start(FOLLOWER_MODULE, '/robot2', params, domain,
                                  f'bad{i}'), name))
    leader_bad = [({'trajectory.type': 'spiral'}, 'trajectory.type'),
                  ({'trajectory.type': 'waypoints', 'trajectory.points': [0.0, 0.0, 1.0]},
                   'trajectory.points'),
                  ({'tracking_gains.k_v': -1.0}, 'tracking_gains.k_v'),
                  ({'command_interface': 'twist_stamp'}, 'command_interface'),
                  ({'omega_max': 0.0}, 'omega_max')]
    for i, (change, name) in enumerate(leader_bad):
        params = dict(LEADER)
        params.update(change)
        procs.append((nodes.start(LEADER_MODULE, '/robot1', params, domain,
                                  f'badl{i}'), name))
    for proc, name in procs:
        code = proc.proc.wait(timeout=60)
        err = proc.err_path.read_text()
        lines = [line for line in err.splitlines() if line.strip()]
        assert code == 2, (name, code, err)
        assert 'Traceback' not in err, err
        assert len(lines) == 1 and name in lines[0] and 'ERROR' in lines[0], (name, err)


ACK_READER = """
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64
rclpy.init()
node = rclpy.create_node('ack_reader')
node.create_subscription(Float64, '/acked', lambda msg: None,
                         QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
rclpy.spin(node)
"""


def test_flush_names_the_publishers_a_stopped_reader_has_not_acknowledged(ros_factory, domain_id):
    """A reader in a SIGSTOPped process acknowledges nothing: the flush says which topic."""
    from std_msgs.msg import Float64
    ros = ros_factory(domain_id)
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pub = ros.node.create_publisher(Float64, '/acked', reliable)
    quiet = ros.node.create_publisher(Float64, '/unread', reliable)   # no reader: nothing owed
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    proc = subprocess.Popen([sys.executable, '-c', ACK_READER], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        ros.spin_until(lambda: pub.get_subscription_count() == 1, 30.0, 'the reader')
        pub.publish(Float64(data=1.0))
        assert runtime.flush_publishers([quiet, pub], timeout=20.0) == []
        os.kill(proc.pid, signal.SIGSTOP)
        for k in range(10):
            pub.publish(Float64(data=float(k)))
        start = time.monotonic()
        assert runtime.flush_publishers([quiet, pub], timeout=1.0) == ['/acked']
        assert time.monotonic() - start < 5.0
        os.kill(proc.pid, signal.SIGCONT)
        assert runtime.flush_publishers([pub, quiet], timeout=20.0) == []
    finally:
        proc.kill()
        proc.wait()


HUNG_TEARDOWN = """
import sys, time
from rclpy.node import Node
from formation_control.ros import runtime

class HungTeardown(Node):
    def __init__(self):
        super().__init__('hung_teardown')
        self.get_logger().info('up')

    def exit_report(self):
        return {'node': self.get_fully_qualified_name(), 'role': 'test'}

    def summary(self, report):
        return 'flushed'

    def destroy_node(self):          # a middleware teardown that never returns
        time.sleep(60.0)

sys.exit(runtime.run([HungTeardown], [], 'hung_teardown', teardown_timeout=0.5))
"""


def test_a_hung_teardown_is_ended_by_sigalrm_after_the_exit_log(tmp_path, domain_id):
    """The node logs and flushes, then its teardown hangs: SIGALRM ends it, with its stack."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), **UDP_ONLY,
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    err_path = tmp_path / 'err.log'
    with open(err_path, 'w', encoding='utf-8') as err:
        proc = subprocess.Popen([sys.executable, '-c', HUNG_TEARDOWN], env=env, stderr=err,
                                stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 30.0
    while ']: up' not in err_path.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    start = time.monotonic()
    try:
        code = proc.wait(timeout=20.0)
    finally:
        proc.kill()
    text = err_path.read_text()
    assert code == -signal.SIGALRM, text
    assert time.monotonic() - start < 15.0       # the 0.5 s watchdog, not the 60 s sleep
    assert 'exiting: flushed' in text and 'in destroy_node' in text, text
    assert text.index('exiting: flushed') < text.index('in destroy_node')


# --- leader --------------------------------------------------------------------------------------
def test_leader_command_equals_the_leader_law(nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    proc = nodes.start(LEADER_MODULE, '/robot1', LEADER, domain, 'l')
    ros.watch.append(proc)
    robot = Robot(ros, 'robot1')
    paths = []
    ros.node.create_subscription(PathMsg, '/robot1/path', paths.append, PATH_QOS)
    ros.spin_until(lambda: robot.odom.get_subscription_count() >= 1
                   and robot.cmd_sub.get_publisher_count() >= 1, 30.0, 'discovery')
    trajectory = build_trajectory('figure_eight', {'size': 1.5, 'period': 20.0}, (0, 0, 0))
    law = LeaderController(trajectory, k_v=4.0, k_x=1.5)
    state = UnicycleRobot(0.1, -0.05, 0.3, v=0.2)
    for n in range(25):
        stamp = n * PERIOD_NS
        t = stamp / 1e9
        a, b = law.step(measure(state.state), t)
        robot.publish(stamp, state.state)
        ros.spin_until(lambda: robot.command_for(stamp), what=f'leader command {n}')
        assert robot.command_for(stamp) == [(a, b)]
        if n == 10:    # re-sent odometry: the cached command again
            robot.publish(stamp, (3.0, 3.0, 0.0, 1.0, 0.0, 0.0))
            ros.spin_until(lambda: len(robot.command_for(stamp)) == 2, what='re-sent command')
            assert robot.command_for(stamp) == [(a, b), (a, b)]
        state.step((a, b), t, 0.01, 10)
    # non-finite odometry: braking, a = -2 v, beta = -2 omega
    fields = (math.nan, 0.0, 0.0, 1.0, 0.4, 0.0, -0.3)
    robot.publish(25 * PERIOD_NS, fields=fields)
    ros.spin_until(lambda: robot.command_for(25 * PERIOD_NS), what='braking command')
    assert robot.command_for(25 * PERIOD_NS) == [(-0.8, 0.6)]
    # the reference path, transient local: 2 s at 10 ms
    ros.spin_until(lambda: paths, what='the path')
    poses = paths[0].poses
    assert paths[0].header.frame_id == 'world' and len(poses) == 201
    x, y, th = trajectory.reference(1.0)[:3]
    assert (poses[100].pose.position.x, poses[100].pose.position.y) == (x, y)
    assert poses[100].pose.orientation.z == math.sin(0.5 * th)
    assert proc.stop() == 0
