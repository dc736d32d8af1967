"""mujoco_sim: the MuJoCo bases against physics a reader can check, and the node's protocol.

Physics (in-process, formation_control.plants.mujoco_base): equal wheel speeds ω_w drive a
straight line at v = r ω_w; opposite speeds ±ω_w turn in place at 2 r ω_w / b; a wheel torque
limit τ caps the acceleration at a = 2 τ / (r (m + m_w)) (m the robot's mass, m_w one wheel's:
the two wheels' spin inertia ½ m_w r² each adds m_w to the mass the torques accelerate).

Node (DDS, child process): a lockstep run with TwistStamped commands reproduces the same
physics stepped in-process bit for bit; non-finite and wrong-frame commands are refused (the
last good one is held); in realtime a base whose commands stop is brought to rest.
"""

import math
import time

import pytest

pytest.importorskip('mujoco')

from formation_control.plants.mujoco_base import DEFAULTS, MujocoBase, wheel_speeds  # noqa: E402

R, B = DEFAULTS['wheel_radius'], DEFAULTS['wheel_separation']
T = 0.01


def drive(robot, command, seconds, t0=0.0):
    """Step ``robot`` with a constant (v, ω) for ``seconds``; return the states per period."""
    states = []
    for n in range(int(round(seconds / T))):
        robot.step(command, t0 + n * T, T)
        states.append(robot.state)
    return states


def test_wheel_speeds_are_diff_drive_controllers():
    left, right = wheel_speeds(0.5, 1.0, R, B)
    assert left == pytest.approx((0.5 - 0.08) / 0.033)
    assert right == pytest.approx((0.5 + 0.08) / 0.033)


def test_equal_wheel_speeds_drive_a_straight_line_at_r_omega():
    wheel = 12.0                        # rad/s
    robot = MujocoBase(1.0, -2.0, 0.7)
    states = drive(robot, (R * wheel, 0.0), 3.0)
    x, y, th, vx, vy, w = states[-1]
    assert math.hypot(vx, vy) == pytest.approx(R * wheel, rel=0.02)
    assert th == pytest.approx(0.7, abs=1e-3)
    # on the line through the start along θ = 0.7: no sideways drift
    lateral = -(x - 1.0) * math.sin(0.7) + (y + 2.0) * math.cos(0.7)
    assert abs(lateral) < 1e-3
    assert robot.wheel_velocities() == pytest.approx((wheel, wheel), rel=0.01)


def test_opposite_wheel_speeds_turn_in_place_at_2_r_omega_over_b():
    wheel = 6.0
    robot = MujocoBase()
    states = drive(robot, (0.0, 2.0 * R * wheel / B), 3.0)   # = wheels at -ω_w, +ω_w
    x, y, _, _, _, w = states[-1]
    assert robot.wheel_velocities() == pytest.approx((-wheel, wheel), rel=0.01)
    assert w == pytest.approx(2.0 * R * wheel / B, rel=0.02)
    assert math.hypot(x, y) < 5e-3                          # it turns on the spot


@pytest.mark.parametrize('tau', [0.02, 0.04])
def test_torque_limit_caps_the_acceleration(tau):
    robot = MujocoBase(geometry={'torque_max': tau})
    m, m_w = robot.mass, DEFAULTS['wheel_mass']
    a_cap = 2.0 * tau / (R * (m + m_w))
    for v_cmd in (2.0, 4.0):       # the servo saturates for either: the same acceleration
        robot.reset()
        states = drive(robot, (v_cmd, 0.0), 0.6)
        a = (states[50][3] - states[10][3]) / (40 * T)
        assert a == pytest.approx(a_cap, rel=0.03), (tau, v_cmd)


def test_disturbance_pushes_the_base_with_m_pi():
    from formation_control.plants.unicycle import Disturbance
    robot = MujocoBase(disturbance=Disturbance(offset=(0.0, 0.3, 0.0)))
    states = drive(robot, (0.0, 0.0), 0.5)
    # the wheels hold v = 0 along the heading (x); sideways only friction resists: it stays
    assert abs(states[-1][3]) < 0.01
    assert abs(states[-1][1]) < 0.01
    push = Disturbance(offset=(0.0, 0.3, 0.0))
    free = MujocoBase(geometry={'friction': 0.01}, disturbance=push)
    states = drive(free, (0.0, 0.0), 0.5)
    # On a slippery floor it slides sideways at π_y − μ N_w / m: only the wheels have friction,
    # and they carry the weight less the rear caster's share, m_base g / 6 (the chassis centre
    # of mass is caster_offset / 6 behind the axle: moments about the axle).
    m = free.mass
    wheel_load = (m - DEFAULTS['base_mass'] / 6.0) * 9.81
    assert states[-1][4] / 0.5 == pytest.approx(0.3 - 0.01 * wheel_load / m, rel=0.03)


# --- the node --------------------------------------------------------------------------------
rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import TwistStamped  # noqa: E402


from formation_control.plants.unicycle import odom_fields  # noqa: E402

from support.sim import OdomLog, QOS, start_sim, wait_matched  # noqa: E402

NS = 1_000_000_000


def mujoco_sim(tmp_path, params, domain):
    """Start mujoco_sim as a child process (support.sim.start_sim with its module)."""
    return start_sim(tmp_path, params, domain, name='mujoco_sim', module='sim_nodes.mujoco_node')


def twist(stamp, v, w, frame='robot1/base_link'):
    msg = TwistStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, NS)
    msg.header.frame_id = frame
    msg.twist.linear.x, msg.twist.angular.z = v, w
    return msg


def test_lockstep_twist_stamped_reproduces_the_physics_and_refuses_bad_commands(
        tmp_path, ros_factory, domain_id):
    params = {'use_sim_time': True, 'robots': ['robot1'], 'duration': 0.2,
              'robot1.pose': [0.5, 0.0, 0.3], 'base.torque_max': 0.2}
    period_ns = 10_000_000
    bad = {6: (math.nan, 0.5, 'robot1/base_link'), 9: (0.9, 0.5, 'world')}   # refused

    def command(n):
        v, w, frame = bad.get(n, (0.02 * n, 0.5, 'robot1/base_link'))
        return v, w, frame
    ros = ros_factory(domain_id)
    pub = ros.node.create_publisher(TwistStamped, '/robot1/cmd_vel', QOS)
    enabled = []

    def answer(robot, entry):
        if enabled:
            n = entry[0] // period_ns
            pub.publish(twist(entry[0], *command(n)[:2], frame=command(n)[2]))
    odom = OdomLog(ros, ['robot1'], answer)
    sim = mujoco_sim(tmp_path, params, domain_id)
    try:
        wait_matched(ros, sim, [pub], odom.subs)
        enabled.append(True)
        if odom.log['robot1']:
            answer('robot1', odom.log['robot1'][-1])
        ros.spin_until(lambda: odom.last_stamp('robot1') == 20 * period_ns, 60.0, 'the run',
                       sim)
        assert sim.stop() == 0
    finally:
        sim.stop()
    robot = MujocoBase(0.5, 0.0, 0.3, geometry={'torque_max': 0.2})
    got = odom.by_stamp('robot1')
    assert got[0] == odom_fields(robot.state)
    held = (0.0, 0.0)
    for n in range(20):
        v, w, frame = command(n)
        if math.isfinite(v) and frame == 'robot1/base_link':
            held = (v, w)
        robot.step(held, n * period_ns / 1e9, period_ns / 1e9)
        assert got[(n + 1) * period_ns] == odom_fields(robot.state), n + 1
    out = sim.output()
    assert '2 non-finite commands rejected' in out, out
    assert "cmd_vel frame_id 'world' is not 'robot1/base_link'" in out, out
    assert 'Traceback' not in out


def test_realtime_base_stops_when_commands_stop(tmp_path, ros_factory, domain_id):
    params = {'robots': ['robot1'], 'mode': 'realtime', 'cmd_timeout': 0.3}
    ros = ros_factory(domain_id)
    pub = ros.node.create_publisher(TwistStamped, '/robot1/cmd_vel', QOS)
    odom = OdomLog(ros, ['robot1'])
    sim = mujoco_sim(tmp_path, params, domain_id)
    try:
        wait_matched(ros, sim, [pub], odom.subs)
        ros.spin_until(lambda: odom.log['robot1'], 30.0, 'odometry', sim)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            pub.publish(twist(time.time_ns(), 0.4, 0.0))
            ros.spin_for(0.02)
        moving = odom.log['robot1'][-1][1][4]
        assert moving > 0.3, moving

        def at_rest():
            return abs(odom.log['robot1'][-1][1][4]) < 0.01
        # cmd_timeout, then the wheels' servos stop the base (0.4 m/s at the torque cap
        # of about 13 m/s² takes 0.03 s); 5 s of margin for a loaded machine
        ros.spin_until(at_rest, 0.3 + 5.0, 'the base to stop', sim)
        assert sim.stop() == 0
    finally:
        sim.stop()


@pytest.mark.parametrize('bad, name', [({'base.wheel_radius': -0.1}, 'base.wheel_radius'),
                                       ({'robot1.command_interface': 'accel'},
                                        'robot1.command_interface'),
                                       ({'base.caster_radius': 0.05}, 'base.caster_radius')])
def test_bad_parameters_exit_2_naming_the_parameter(tmp_path, bad, name, domain_id):
    params = {'robots': ['robot1']}
    params.update(bad)
    sim = mujoco_sim(tmp_path, params, domain_id)
    try:
        assert sim.wait(60.0) == 2
    finally:
        sim.stop()
    err = sim.err_path.read_text()
    assert name in err and 'Traceback' not in err + sim.out_path.read_text(), err
    assert len([line for line in err.splitlines() if 'error' in line.lower()]) == 1, err
