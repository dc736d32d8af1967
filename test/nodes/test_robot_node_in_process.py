"""RobotNode's input checks and parameter layer, driven in-process (ros.robot_node).

The leader and follower nodes are built in this process (their own rclpy context) and their
odometry callbacks are called with serialized Odometry; each command the node's CommandOutput
sends is recorded on its way out. This reaches the cases a DDS peer cannot time exactly: the
message order at a control tick and the state the node keeps between messages.
"""

import math
import time

import pytest

rclpy = pytest.importorskip('rclpy', reason='the node tests need rclpy')

from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from formation_control.controllers import ParameterError  # noqa: E402
from formation_control.plants.unicycle import odom_fields  # noqa: E402

from support.nodes import FOLLOWER, LEADER, NS, odom_msg, start_pair  # noqa: E402


@pytest.fixture
def make_node(domain_id):
    """Build a node class with parameters in a context of its own; destroyed at teardown.

    A RobotNode's commands are recorded as ``node.sent`` [(stamp, a, β)] as published.
    """
    made = []
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)

    def make(cls, params, namespace='/robot1'):
        node = cls(context=ctx, namespace=namespace, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()])
        made.append(node)
        out = getattr(node, '_out', None)
        if out is not None:
            sent = node.sent = []

            def record(stamp, a, b, v, w, publish=out._publish):
                sent.append((stamp, a, b))
                publish(stamp, a, b, v, w)
            out._publish = record
        return node
    yield make
    for node in made:
        node.destroy_node()
    rclpy.shutdown(context=ctx)


def leader_cls():
    from formation_control.nodes.leader_trajectory import LeaderNode
    return LeaderNode


def follower_cls():
    from formation_control.nodes.follower_controller import FollowerNode
    return FollowerNode


def raw(stamp, fields, robot='robot1'):
    return serialize_message(odom_msg(robot, stamp, fields=fields))


def test_stale_braking_after_an_absurd_message_brakes_from_the_trusted_one(make_node):
    node = make_node(leader_cls(), dict(LEADER, use_sim_time=False, mode='realtime',
                                        odom_timeout=0.3))
    leader, _, _ = start_pair()
    ok = odom_fields(leader.state)                    # forward: v = 0.2 m/s, omega = 0.1 rad/s
    absurd = (1e300,) + ok[1:4] + (-1.0, 0.0, 0.0)    # beyond the world, and v = -1 m/s
    trusted_brake = (-2.0 * ok[4], -2.0 * ok[6])
    now = node.get_clock().now().nanoseconds
    node._on_odom_realtime(raw(now - NS // 10, ok))
    node._on_timer()
    assert node.steps == 1
    node._on_odom_realtime(raw(now, absurd))
    node._on_timer()                                  # refused: brakes from the trusted one
    assert node.sent[-1][1:] == pytest.approx(trusted_brake)
    # the absurd message is 0.3 s + 0.1 s old: stale, within the 0.5 s of braking (1/k)
    time.sleep(0.4)
    node._on_timer()
    assert node.brakes == 2
    # from the trusted +0.2 m/s: a < 0; from the absurd -1 m/s it would be a = +2
    assert node.sent[-1][1:] == pytest.approx(trusted_brake)


def test_braking_before_the_first_step_is_reported_as_the_start_up_wait(make_node):
    # the verdict leaves these out of a follower's braking share (analysis/verdict): a robot
    # at rest waiting for usable odometry is not a controller in trouble
    node = make_node(leader_cls(), dict(LEADER, use_sim_time=False, mode='realtime',
                                        odom_timeout=0.3))
    leader, _, _ = start_pair()
    ok = odom_fields(leader.state)
    absurd = (1e300,) + ok[1:]
    now = node.get_clock().now().nanoseconds
    node._on_odom_realtime(raw(now - 3 * NS // 100, absurd))
    node._on_timer()                                  # refused before any step: waiting
    node._on_odom_realtime(raw(now - 2 * NS // 100, ok))
    node._on_timer()                                  # the first step
    node._on_odom_realtime(raw(now - NS // 100, absurd))
    node._on_timer()                                  # refused after it: braking proper
    report = node.exit_report()
    assert (report['steps'], report['braking_commands'],
            report['braking_before_first_step']) == (1, 2, 1), report


def test_stale_braking_after_the_last_step_is_reported_as_the_end_of_the_input(make_node):
    # the simulator finished: the node brakes on its stale odometry until it is stopped, which
    # the verdict leaves out of the braking share; braking that a step follows stays in it
    node = make_node(leader_cls(), dict(LEADER, use_sim_time=False, mode='realtime',
                                        odom_timeout=0.05))
    leader, _, _ = start_pair()
    ok = odom_fields(leader.state)

    def stale_brakes(n):
        stamp = node.get_clock().now().nanoseconds
        node._on_odom_realtime(raw(stamp, ok))
        node._on_timer()                              # a step
        time.sleep(0.06)
        for _ in range(n):
            node._on_timer()                          # own odometry older than 0.05 s
    stale_brakes(3)
    stale_brakes(2)
    report = node.exit_report()
    assert (report['steps'], report['braking_commands'],
            report['braking_after_odometry_ended']) == (2, 5, 2), report


def test_realtime_watchdog_coasts_when_a_step_is_missed(make_node):
    # with no new odometry the last acceleration is not sent again: held on by the base it
    # would integrate into the velocity long after the measurement it answered
    from formation_control.ros.robot_node import COAST_AFTER_PERIODS_X2
    node = make_node(leader_cls(), dict(LEADER, use_sim_time=False, mode='realtime',
                                        odom_timeout=0.5))
    leader, _, _ = start_pair()
    ok = odom_fields(leader.state)
    stamp = node.get_clock().now().nanoseconds
    node._on_odom_realtime(raw(stamp, ok))
    node._on_timer()
    assert node.steps == 1 and len(node.sent) == 1
    law = node.sent[-1]
    assert law[1:] != (0.0, 0.0), law
    node._on_timer()                      # within 3/2 T of the step: nothing to send
    assert len(node.sent) == 1, node.sent
    time.sleep(COAST_AFTER_PERIODS_X2 / 2 * 0.01 + 0.005)
    node._on_timer()                      # a step missed: coast at the last stamp
    assert node.sent[1:] == [(stamp, 0.0, 0.0)], node.sent
    assert node.exit_report()['coasting_commands'] == 1
    assert node.steps == 1 and node.brakes == 0
    # a brake, though, is sent again: it decelerates from the trusted velocity
    node._on_odom_realtime(raw(stamp + NS // 100, (math.nan,) + ok[1:]))
    node._on_timer()
    assert node.brakes == 1
    brake = node.sent[-1]
    assert brake[1:] == pytest.approx((-2.0 * ok[4], -2.0 * ok[6])), brake
    time.sleep(COAST_AFTER_PERIODS_X2 / 2 * 0.01 + 0.005)
    node._on_timer()
    assert node.sent[-1] == brake and node.exit_report()['coasting_commands'] == 1


@pytest.mark.parametrize('role', ['leader', 'follower'])
def test_lockstep_node_recovers_from_a_future_stamp_on_its_first_message(make_node, role):
    from formation_control.ros.robot_node import MAX_BACKWARDS
    leader, follower, _ = start_pair()
    lead, own = odom_fields(leader.state), odom_fields(follower.state)
    if role == 'leader':
        node = make_node(leader_cls(), dict(LEADER, clock_from_odom=True))

        def send(stamp):
            node._on_odom_lockstep(raw(stamp, lead))
    else:
        node = make_node(follower_cls(), dict(FOLLOWER, clock_from_odom=True), '/robot2')

        def send(stamp):
            node._on_leader_lockstep(raw(stamp, lead))
            node._on_own_lockstep(raw(stamp, own, 'robot2'))
    # before any /clock or step there is nothing to judge a stamp by: this one is taken
    send(10 ** 6 * NS)
    assert node.steps == 1
    real = MAX_BACKWARDS + 4
    for k in range(1, real + 1):
        send(k * 10_000_000)
    # real stamps brake (behind the forged step) until MAX_BACKWARDS of them agree: from that
    # one on the law steps on each
    assert node.brakes == MAX_BACKWARDS - 1
    assert node.steps == 1 + real - (MAX_BACKWARDS - 1), node.steps
    assert node.sent[-1][0] == real * 10_000_000


def test_follower_refuses_l_min_out_of_range_at_start(make_node):
    with pytest.raises(ParameterError) as err:
        make_node(follower_cls(), dict(FOLLOWER, l_min=50.0), '/robot2')
    assert err.value.name == 'l_min' and '[0, 10] m' in err.value.reason, err.value


def test_one_number_is_a_pair_only_for_gains(make_node):
    from sim_nodes.simulator_node import SimulatorNode
    with pytest.raises(ParameterError) as err:
        make_node(SimulatorNode, {'robots': ['robot1'], 'robot1.velocity': 0.5}, '/')
    assert err.value.name == 'robot1.velocity', err.value
    # integers are still doubles there, and a gain pair still takes one number
    sim = make_node(SimulatorNode, {'robots': ['robot1'], 'robot1.pose': [1, 2, 0]}, '/')
    assert sim.robot_params['robot1']['pose'] == [1.0, 2.0, 0.0]
    fol = make_node(follower_cls(), dict(FOLLOWER, **{'gains.K': 3.0}), '/robot2')
    assert list(fol.follower.controller.params['K']) == [3.0, 3.0]


def test_run_time_range_refusals_are_ours(make_node):
    node = make_node(leader_cls(), dict(LEADER, use_sim_time=False, mode='realtime'))
    result, = node.set_parameters([Parameter('odom_timeout', value=100.0)])
    assert not result.successful
    assert result.reason == 'odom_timeout: must be in (0, 60] s, got 100.0', result.reason
    result, = node.set_parameters([Parameter('odom_timeout', value=0.2)])
    assert result.successful, result.reason
    result, = node.set_parameters([Parameter('use_sim_time', value=True)])
    assert result.reason == ('use_sim_time: cannot be changed on a running node (set it at '
                             'start)'), result.reason
    from sim_nodes.simulator_node import SimulatorNode
    sim = make_node(SimulatorNode, {'robots': ['robot1']}, '/')
    for name, value, want in [('cmd_timeout', 100.0, 'must be in (0.001, 60] s, got 100.0'),
                              ('step_timeout', 0.0, 'must be in (0.001, 3600] s, got 0.0')]:
        result, = sim.set_parameters([Parameter(name, value=value)])
        assert not result.successful
        assert result.reason == f'{name}: {want}', result.reason
    assert sim.set_parameters([Parameter('cmd_timeout', value=1.0)])[0].successful
    assert sim.cmd_timeout == 1.0
