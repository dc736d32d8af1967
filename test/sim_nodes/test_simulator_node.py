"""Tests of the unicycle_sim node (sim_nodes/simulator_node.py).

The simulator runs as a child process (``python -m sim_nodes.simulator_node --ros-args
--params-file ...``, in its own session, stopped with SIGINT, killed if it hangs) and is driven
from a test-side rclpy node spun with the EventsExecutor in spin_once loops. Every test has its
own ROS_DOMAIN_ID (the domain_id fixture) and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; waits
poll for matched counts or messages, each bounded in time.
"""

import math
from pathlib import Path
import re
import struct
import time

import pytest

rclpy = pytest.importorskip('rclpy')
yaml = pytest.importorskip('yaml')

from geometry_msgs.msg import AccelStamped, Twist  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from sim_nodes.sim_messages import parse_accel, SimRobot  # noqa: E402
from formation_control.plants.unicycle import (  # noqa: E402
    Disturbance, draw_fluctuation, odom_fields, UnicycleRobot)

from formation_control.ros.conversions import stamp_ns  # noqa: E402
from support.sim import fields_of, NS, OdomLog, QOS, wait_matched  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


# --- helpers -----------------------------------------------------------------------------------


class Responder:
    """Answer every odometry message of a robot with a constant AccelStamped.

    Like a real controller it answers a re-published stamp again (the simulator ignores the
    duplicate). It stays silent until enable(), called once its publishers are matched, so no
    answer can be lost to discovery; enable() then answers the last stamp seen.
    """

    def __init__(self, ros, commands):
        self.commands = commands
        self.pubs = {r: ros.node.create_publisher(AccelStamped, f'/{r}/cmd_accel', QOS)
                     for r in commands}
        self.enabled = False
        self.last = {}
        self.hold_from = None         # stamps >= this are not answered (pause)
        self.override = {}            # (robot, stamp_ns) -> command, or None = stay silent

    def send(self, robot, stamp, command):
        msg = AccelStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, NS)
        msg.header.frame_id = 'world'
        msg.accel.linear.x, msg.accel.angular.z = command
        self.pubs[robot].publish(msg)

    def on_odom(self, robot, entry):
        stamp = entry[0]
        self.last[robot] = stamp
        if not self.enabled or (self.hold_from is not None and stamp >= self.hold_from):
            return
        command = self.override.get((robot, stamp), self.commands[robot])
        if command is not None:
            self.send(robot, stamp, command)

    def enable(self):
        self.enabled = True
        for robot, stamp in list(self.last.items()):
            self.on_odom(robot, (stamp, None, None))


def offline_robot(params, name, model='dynamic'):
    """Build a robot exactly as closed_loop.build_robot does, from the node's parameters."""
    p = {'pose': [0.0, 0.0, 0.0], 'velocity': [0.0, 0.0],
         'disturbance_amplitude': [0.0, 0.0, 0.0], 'disturbance_frequency': 0.0,
         'disturbance_phase': 0.0, 'disturbance_offset': [0.0, 0.0, 0.0], 'fluctuation': []}
    p.update({k.split('.', 1)[1]: v for k, v in params.items() if k.startswith(name + '.')})
    fluct = p['fluctuation'] or draw_fluctuation(params.get('seed', 0), name,
                                                 params.get('fluctuation_range', 0.15))
    x, y, th = p['pose']
    return UnicycleRobot(x, y, th, v=p['velocity'][0], omega=p['velocity'][1],
                         fluctuation=fluct,
                         disturbance=Disturbance(p['disturbance_amplitude'],
                                                 p['disturbance_frequency'],
                                                 p['disturbance_phase'],
                                                 p['disturbance_offset']),
                         slip=params.get('slip', True), model=model,
                         slip_damping=params.get('slip_damping', 0.0))


# --- in-process checks of the raw message paths -------------------------------------------------
@pytest.mark.parametrize('frame_id', ['', 'a', 'ab', 'abc', 'abcd', 'world', 'map_frame_12'])
def test_parse_accel_matches_rclpy(frame_id):
    msg = AccelStamped()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = 123, 456789
    msg.accel.linear.x, msg.accel.linear.y, msg.accel.linear.z = 0.1 / 3, 7.0, 8.0
    msg.accel.angular.x, msg.accel.angular.y, msg.accel.angular.z = 9.0, 10.0, -2.0 / 7
    assert parse_accel(serialize_message(msg)) == (123 * NS + 456789, 0.1 / 3, -2.0 / 7)


def test_odometry_buffer_round_trips_through_rclpy():
    robot = UnicycleRobot(1.25, -0.5, 2.5, v=0.3, omega=-0.7, v_lat=0.01)
    sim_robot = SimRobot('robot7', robot, True, 0, (0.0, 0.0), 'odom_world')
    sim_robot.fill(42, 999_999_999)
    msg = deserialize_message(bytes(sim_robot.odom), Odometry)
    assert stamp_ns(msg.header.stamp) == 42 * NS + 999_999_999
    assert msg.header.frame_id == 'odom_world'
    assert msg.child_frame_id == 'robot7/base_link'
    assert fields_of(msg) == odom_fields(robot.state)
    assert msg.pose.pose.position.z == 0.0 and msg.pose.pose.orientation.x == 0.0
    assert list(msg.pose.covariance) == [0.0] * 36


# --- lockstep -------------------------------------------------------------------------------
LOCKSTEP = {
    'use_sim_time': True, 'robots': ['robot1', 'robot2'], 'mode': 'lockstep',
    'control_period': 0.01, 'integration_step': 0.001, 'duration': 0.5, 'seed': 11,
    'fluctuation_range': 0.15, 'slip': True, 'step_timeout': 30.0,
    'robot1.velocity': [0.3, 0.1], 'robot1.disturbance_amplitude': [0.5, 0.4, 0.3],
    'robot1.disturbance_frequency': 1.0, 'robot1.disturbance_phase': 0.25,
    'robot1.disturbance_offset': [0.01, -0.02, 0.03],
    'robot2.pose': [-0.4, 0.35, 0.7], 'robot2.fluctuation': [0.1, -0.05],
    'robot2.disturbance_amplitude': [0.2, 0.2, 0.2], 'robot2.disturbance_frequency': 0.5,
}


def test_lockstep_reproduces_offline_robots_bit_for_bit(tmp_path, sims, ros_factory, domain_id):
    params = LOCKSTEP
    commands = {'robot1': (0.4, 0.25), 'robot2': (-0.3, 0.6)}
    period_ns, steps, pause = 10_000_000, 50, 20
    ros = ros_factory(domain_id)
    responder = Responder(ros, commands)
    responder.hold_from = pause * period_ns
    odom = OdomLog(ros, commands, responder.on_odom)
    clock = []
    ros.node.create_subscription(Clock, '/clock', lambda m: clock.append(stamp_ns(m.clock)),
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    sim = sims.start(tmp_path, params, domain_id)
    wait_matched(ros, sim, responder.pubs.values(), odom.subs)
    responder.enable()

    # Runs up to the pause, then does not advance while no command arrives ...
    ros.spin_until(lambda: all(odom.last_stamp(r) == pause * period_ns for r in commands),
                   30.0, 'the first steps', sim)
    for r in commands:     # ... nor on commands with a stale stamp
        responder.send(r, (pause - 1) * period_ns, commands[r])
    ros.spin_for(1.0)
    for r in commands:
        assert max(s for s, _, _ in odom.log[r]) == pause * period_ns
    assert max(clock) == pause * period_ns
    # Resume: answer the pending stamp, run to the end (duration 0.5 s = 50 steps).
    responder.hold_from = None
    for r in commands:
        responder.on_odom(r, (pause * period_ns, None, None))
    ros.spin_until(lambda: all(odom.last_stamp(r) == steps * period_ns for r in commands),
                   60.0, 'the last step', sim)
    ros.spin_for(0.5)      # stops stepping after the duration, stays alive
    assert sim.alive()
    for r in commands:
        assert odom.last_stamp(r) == steps * period_ns
        msg = odom.log[r][-1][2]
        assert msg.header.frame_id == 'world' and msg.child_frame_id == f'{r}/base_link'

    # Odometry equals the offline robots stepped the same way, exactly.
    for r, command in commands.items():
        robot = offline_robot(params, r)
        got = odom.by_stamp(r)
        assert sorted(got) == [n * period_ns for n in range(steps + 1)]
        assert got[0] == odom_fields(robot.state)
        for n in range(steps):
            robot.step(command, n * period_ns / 1e9, period_ns / 1e9, 10)
            assert got[(n + 1) * period_ns] == odom_fields(robot.state), f'{r} step {n + 1}'
    # /clock advanced by exactly one period per step, never backwards.
    assert clock == sorted(clock)
    ticks = sorted(set(clock))
    assert ticks == [n * period_ns for n in range(steps + 1)]

    assert sim.stop() == 0
    out = sim.output()
    assert '50 steps done' in out and '0 missed steps' in out, out
    assert '2 commands with a stale stamp ignored' in out, out
    assert 'Traceback' not in out


def test_lockstep_resends_then_holds_and_rejects_non_finite(tmp_path, sims, ros_factory,
                                                            domain_id):
    params = {'use_sim_time': True, 'robots': ['robot1'], 'duration': 0.1, 'seed': 3,
              'step_timeout': 0.3, 'max_resends': 2,
              'robot1.disturbance_amplitude': [0.3, 0.3, 0.3],
              'robot1.disturbance_frequency': 2.0}
    command, period_ns = (0.5, -0.2), 10_000_000
    ros = ros_factory(domain_id)
    responder = Responder(ros, {'robot1': command})
    responder.override[('robot1', 4 * period_ns)] = None                     # stays silent
    responder.override[('robot1', 6 * period_ns)] = (float('nan'), 1.0)      # rejected
    arrivals = []
    odom = OdomLog(ros, ['robot1'], lambda r, e: (arrivals.append((e[0], time.monotonic())),
                                                  responder.on_odom(r, e)))
    sim = sims.start(tmp_path, params, domain_id)
    wait_matched(ros, sim, responder.pubs.values(), odom.subs)
    responder.enable()
    ros.spin_until(lambda: odom.last_stamp('robot1') == 10 * period_ns, 30.0, 'the run', sim)

    at4 = [t for s, t in arrivals if s == 4 * period_ns]
    at5 = [t for s, t in arrivals if s == 5 * period_ns]
    assert len(at4) == 3, arrivals            # published once, then re-published twice
    assert at5[0] - at4[0] > 0.8              # three timeouts of 0.3 s before holding
    robot = offline_robot(params, 'robot1')   # the held command is the last good one
    got = odom.by_stamp('robot1')
    for n in range(10):
        robot.step(command, n * period_ns / 1e9, period_ns / 1e9, 10)
        assert got[(n + 1) * period_ns] == odom_fields(robot.state), n + 1
    assert sim.stop() == 0
    out = sim.output()
    # step 4's silence costs 3 missed steps; step 0 may cost more when its odometry reached
    # the responder before responder.enable() (each extra copy of stamp 0 is one missed step)
    missed = 3 + sum(1 for s, _ in arrivals if s == 0) - 1
    assert f'{missed} missed steps' in out and '1 non-finite commands rejected' in out, out
    assert 'non-finite' in out and 'Traceback' not in out


def test_lockstep_three_robots_report_their_real_time_factor(tmp_path, sims, ros_factory,
                                                             domain_id):
    """Three robots at 10 ms with an instant responder (raw odometry, stamp read from CDR)."""
    robots = ['robot1', 'robot2', 'robot3']
    duration, period = 5.0, 0.01
    params = {'use_sim_time': True, 'robots': robots, 'duration': duration, 'seed': 5,
              'robot1.disturbance_amplitude': [0.5, 0.5, 0.5],
              'robot1.disturbance_frequency': 1.0,
              'robot2.pose': [-0.5, 0.2, 0.0], 'robot3.pose': [-0.5, -0.2, 0.0]}
    ros = ros_factory(domain_id)
    final = int(round(duration * NS))
    start = 10 * int(round(period * NS))       # timed from step 10, past any start-up delay
    seen = {'first': None, 'last': None, 'done': set()}
    unpack = struct.Struct('<iI').unpack_from
    pubs, subs = [], []
    for r in robots:
        pub = ros.node.create_publisher(AccelStamped, f'/{r}/cmd_accel', QOS)
        msg = AccelStamped()
        msg.accel.linear.x, msg.accel.angular.z = 0.1, 0.2

        def answer(data, r=r, pub=pub, msg=msg, stamp=msg.header.stamp):
            stamp.sec, stamp.nanosec = unpack(data, 4)
            pub.publish(msg)
            now = time.monotonic()
            t = stamp.sec * NS + stamp.nanosec
            if t == start and seen['first'] is None:
                seen['first'] = now
            seen['last'] = now
            if t >= final:
                seen['done'].add(r)
        pubs.append(pub)
        subs.append(ros.node.create_subscription(Odometry, f'/{r}/odom', answer, QOS,
                                                 raw=True))
    sim = sims.start(tmp_path, params, domain_id)
    wait_matched(ros, sim, pubs, subs)
    ros.spin_until(lambda: len(seen['done']) == 3, 120.0, 'the run', sim)
    wall = seen['last'] - seen['first']
    steps = int(round(duration / period)) - 10
    rate = steps / wall
    assert sim.stop() == 0
    out = sim.output()
    reported = re.search(r'run complete: .*real-time factor ([0-9.e+]+)', out)
    print(f'\nlockstep, 3 robots, 10 ms period, 10 RK4 substeps: {steps} steps in {wall:.3f} s '
          f'= {rate:.0f} steps/s, real-time factor {rate * period:.1f} (the node reports '
          f'{reported.group(1) if reported else "?"})')
    assert reported, out
    # Speed is formation-bench's (its lockstep rows); here the node's own report must agree
    # with the rate this test measured over the same steps (both time the same run; the node
    # also counts the first 10 steps and its start-up, hence the factor 2)
    assert 0.5 < float(reported.group(1)) / (rate * period) < 2.0, (reported.group(1), rate)


# --- realtime ---------------------------------------------------------------------------------
def test_realtime_robot_brakes_after_cmd_timeout(tmp_path, sims, ros_factory, domain_id):
    params = {'robots': ['robot1'], 'mode': 'realtime', 'cmd_timeout': 0.5,
              'robot1.fluctuation': [0.0, 0.0], 'robot1.pose': [0.0, 0.0, 0.0]}
    ros = ros_factory(domain_id)
    pub = ros.node.create_publisher(AccelStamped, '/robot1/cmd_accel', QOS)
    odom = OdomLog(ros, ['robot1'])
    sim = sims.start(tmp_path, params, domain_id)
    wait_matched(ros, sim, [pub], odom.subs)
    ros.spin_until(lambda: odom.log['robot1'], 30.0, 'odometry', sim)
    msg = AccelStamped()
    msg.accel.linear.x, msg.accel.angular.z = 1.0, 1.0
    end = time.monotonic() + 0.6
    while time.monotonic() < end:          # commanded at ~50 Hz ...
        pub.publish(msg)
        ros.spin_for(0.02)
    stopped = time.monotonic()
    n_at_stop = len(odom.log['robot1'])
    _, f, m = odom.log['robot1'][-1]
    assert f[4] > 0.3 and f[6] > 0.3, f
    assert abs(stamp_ns(m.header.stamp) / 1e9 - time.time()) < 5.0     # wall-clock stamps

    def at_rest():
        _, f, _ = odom.log['robot1'][-1]
        return abs(f[4]) < 0.01 and abs(f[6]) < 0.01
    ros.spin_until(at_rest, 0.5 + 5.0, 'the robot to brake to a stop', sim)  # ... then silent
    assert time.monotonic() - stopped > 0.5
    after = [f[4] for _, f, _ in odom.log['robot1'][n_at_stop:]]
    assert max(after) >= f[4]              # zero-order hold of a = 1 for cmd_hold (30 ms) ...
    # ... then it coasts (a = 0: the speed stays) until cmd_timeout, then it brakes: holding
    # one sample of a chattering law through a stall is what kicked robots off the formation
    last_ns = stamp_ns(m.header.stamp)
    coasting = [f[4] for t, f, _ in odom.log['robot1'][n_at_stop:]
                if last_ns + 0.1 * 1e9 < t < last_ns + 0.35 * 1e9]
    assert len(coasting) > 5 and max(coasting) - min(coasting) < 1e-9, coasting
    assert sim.stop() == 0


# --- kinematic --------------------------------------------------------------------------------
def test_kinematic_cmd_vel_follows_the_arc(tmp_path, sims, ros_factory, domain_id):
    x0, y0, th0, v, w = 0.5, -0.2, 0.3, 0.4, 0.8
    params = {'use_sim_time': True, 'robots': ['robot1'], 'model': 'kinematic',
              'duration': 1.0, 'robot1.pose': [x0, y0, th0]}
    ros = ros_factory(domain_id)
    pub = ros.node.create_publisher(Twist, '/robot1/cmd_vel', QOS)
    cmd = Twist()
    cmd.linear.x, cmd.angular.z = v, w
    gate = []

    def answer(robot, entry):
        if gate:
            pub.publish(cmd)
    odom = OdomLog(ros, ['robot1'], answer)
    sim = sims.start(tmp_path, params, domain_id)
    wait_matched(ros, sim, [pub], odom.subs)
    gate.append(True)
    if odom.log['robot1']:
        pub.publish(cmd)
    ros.spin_until(lambda: odom.last_stamp('robot1') == NS, 30.0, 'the run', sim)
    r = v / w
    cx, cy = x0 - r * math.sin(th0), y0 + r * math.cos(th0)
    for s, f, _ in odom.log['robot1']:
        assert math.hypot(f[0] - cx, f[1] - cy) == pytest.approx(r, abs=1e-9)
        th = th0 + w * s / 1e9
        assert f[0] == pytest.approx(cx + r * math.sin(th), abs=1e-9)
        assert f[1] == pytest.approx(cy - r * math.cos(th), abs=1e-9)
        assert 2.0 * math.atan2(f[2], f[3]) == pytest.approx(th, abs=1e-9)
        if s > 0:
            assert (f[4], f[5], f[6]) == pytest.approx((v, 0.0, w), abs=1e-12)
    assert sim.stop() == 0


# --- services ---------------------------------------------------------------------------------
def call(ros, sim, service):
    client = ros.node.create_client(Trigger, f'/unicycle_sim/{service}')
    ros.spin_until(client.service_is_ready, 30.0, f'the {service} service', sim)
    future = client.call_async(Trigger.Request())
    ros.spin_until(future.done, 30.0, f'the {service} response', sim)
    return future.result()


def test_start_and_reset_services(tmp_path, sims, ros_factory, domain_id):
    params = {'use_sim_time': True, 'robots': ['robot1'], 'autostart': False, 'seed': 8,
              'robot1.pose': [1.0, 2.0, 0.5], 'robot1.velocity': [0.2, 0.0],
              'robot1.odom_subscribers': 2}
    command, period_ns = (0.5, 0.3), 10_000_000
    ros = ros_factory(domain_id)
    responder = Responder(ros, {'robot1': command})
    odom = OdomLog(ros, ['robot1'], responder.on_odom)
    sim = sims.start(tmp_path, params, domain_id)
    wait_matched(ros, sim, responder.pubs.values(), odom.subs)
    responder.enable()
    ros.spin_for(0.5)
    assert odom.log['robot1'] == []           # autostart false: waits for ~/start
    # Its odometry writer must have matched two subscriptions first: one is not enough.
    refused = call(ros, sim, 'start')
    assert not refused.success
    assert re.fullmatch(r'waiting for /robot1/odom: [01] of 2 subscriptions matched',
                        refused.message), refused.message
    second = OdomLog(ros, ['robot1'])
    ros.spin_until(lambda: call(ros, sim, 'start').success, 30.0, 'the start', sim)
    assert second.log['robot1'] and second.log['robot1'][0][0] == 0   # step 0 reached it
    ros.spin_until(lambda: odom.last_stamp('robot1') >= 30 * period_ns, 30.0, 'steps', sim)
    assert call(ros, sim, 'reset').success
    initial = odom_fields(offline_robot(params, 'robot1').state)
    ros.spin_until(lambda: sum(f == initial for _, f, _ in odom.log['robot1']) >= 2, 30.0,
                   'the initial pose again', sim)
    log = odom.log['robot1']
    k = next(i for i in range(1, len(log)) if log[i][1] == initial)
    assert log[k - 1][1] != initial and log[k][0] > log[k - 1][0]    # time keeps running
    assert log[k][1][:2] == (1.0, 2.0)
    # After the reset the robot moves on from its initial state, from the reset's time on.
    ros.spin_until(lambda: odom.last_stamp('robot1') >= log[k][0] + 20 * period_ns, 30.0,
                   'steps after the reset', sim)
    robot = offline_robot(params, 'robot1')
    got = odom.by_stamp('robot1')
    n0 = log[k][0] // period_ns
    for n in range(n0, n0 + 20):
        robot.step(command, n * period_ns / 1e9, period_ns / 1e9, 10)
        assert got[(n + 1) * period_ns] == odom_fields(robot.state)
    assert sim.stop() == 0


@pytest.mark.parametrize('key', ['/**', '/**/unicycle_sim'])
def test_two_uncontrolled_robots_publish_odometry_and_min_distance(tmp_path, sims, ros_factory,
                                                                   key, domain_id):
    domain = domain_id
    params = {'use_sim_time': True, 'robots': ['alpha', 'beta'], 'world_frame': 'map',
              'alpha.controlled': False, 'beta.controlled': False,
              'alpha.pose': [0, 0, 0], 'beta.pose': [3, 4, 1]}     # integers are accepted
    ros = ros_factory(domain)
    odom = OdomLog(ros, ['alpha', 'beta'])
    distances = []
    ros.node.create_subscription(Float64, '/unicycle_sim/min_distance',
                                 lambda m: distances.append(m.data), QOS)
    sim = sims.start(tmp_path, params, domain, key=key)
    ros.spin_until(lambda: len(odom.log['alpha']) > 5 and len(odom.log['beta']) > 5
                   and distances, 30.0, 'odometry of both robots', sim)
    for name in ('alpha', 'beta'):
        stamps = [s for s, _, _ in odom.log[name]]
        assert stamps == sorted(stamps) and stamps[-1] > stamps[0]
        assert odom.log[name][-1][2].header.frame_id == 'map'
    assert odom.log['beta'][0][1][:2] == (3.0, 4.0)
    assert distances[-1] == pytest.approx(5.0)
    assert sim.stop() == 0


# --- bad parameters ---------------------------------------------------------------------------
@pytest.mark.parametrize('bad,name', [
    ({'mode': 'fast'}, 'mode'),
    ({'mode': 3}, 'mode'),
    ({'control_period': -1.0}, 'control_period'),
    ({'model': 'holonomic'}, 'model'),
    ({'integration_step': 0.02}, 'integration_step'),
    ({'max_resends': -1}, 'max_resends'),
    ({'robots': ['robot-1']}, 'robots'),
    ({'robot1.posee': [0.0, 0.0, 0.0]}, 'robot1.posee'),
    ({'robot1.pose': [0.0, 0.0]}, 'robot1.pose'),
    ({'robot1.fluctuation': [0.5, 1.5]}, 'robot1.fluctuation'),
    ({'robot1.odom_subscribers': -1}, 'robot1.odom_subscribers'),
    ({'clock_subscribers': 0.5}, 'clock_subscribers'),
])
def test_bad_parameters_exit_2_naming_the_parameter(tmp_path, sims, bad, name, domain_id):
    params = {'robots': ['robot1']}
    params.update(bad)
    sim = sims.start(tmp_path, params, domain_id)
    assert sim.wait(60.0) == 2
    err = sim.err_path.read_text()
    assert name in err, err
    assert 'Traceback' not in err + sim.out_path.read_text()
    assert len([line for line in err.splitlines() if 'error' in line.lower()]) == 1, err
