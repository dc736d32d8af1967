"""ROS conventions a robot's stack expects (issue 12, deliverable 5).

* realtime odometry subscriptions with ``odom_reliability: best_effort`` match best-effort
  publishers (robot drivers publish odometry with sensor-data QoS; with the default, reliable,
  the follower names the parameter in a warning), and odometry in a per-robot frame (REP 105
  ``robot2/odom``) is used through its static transform to the common frame: the follower
  steps and measures the formation from the transformed pose;
* ``ros2 param dump``'s service call, get_parameters for every name list_parameters gives,
  answers every parameter of every node (an uninitialized parameter empties the answer).
"""

import cmath
import math

import pytest

from formation_control.core.frames import OdomFrames
from formation_control.core.geometry import FormationState, RobotMeasurement

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import Vector3Stamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rcl_interfaces.srv import GetParameters, ListParameters  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from formation_control.plants.unicycle import odom_fields  # noqa: E402

from support.nodes import (FOLLOWER, FOLLOWER_MODULE, LEADER, LEADER_MODULE, measure,  # noqa: E402
                           odom_msg, QOS, start_pair)

BEST_EFFORT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.BEST_EFFORT)


def test_odom_frame_transform_composes_poses():
    frame = (1.0, -0.5, 2.4)            # the pose of robot2/odom in world
    frames = OdomFrames(['robot2/odom'], list(frame), 'world')
    x, y, th = 0.3, 0.7, -1.1           # a pose in robot2/odom
    fields = (x, y, math.sin(th / 2), math.cos(th / 2), 0.4, 0.01, 0.2)
    got = frames.to_common('robot2/odom', fields)
    # independently: complex numbers, p_world = p_F + e^{iθ_F} p
    p = complex(frame[0], frame[1]) + cmath.exp(1j * frame[2]) * complex(x, y)
    theta = RobotMeasurement.from_odom_fields(*got).theta
    assert got[:2] == pytest.approx((p.real, p.imag), abs=1e-12)
    assert theta == pytest.approx(math.remainder(frame[2] + th, 2 * math.pi), abs=1e-12)
    assert got[4:] == fields[4:]                   # body-frame twist unchanged
    with pytest.raises(ValueError, match='odom_frame_offsets'):
        OdomFrames(['robot2/odom'], [1.0, 2.0])
    with pytest.raises(ValueError, match='odom_frames'):
        OdomFrames(['world'], [0.0, 0.0, 0.0])


def test_follower_steps_on_best_effort_odometry_in_its_own_odom_frame(nodes, ros_factory,
                                                                      domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    frame = (1.0, -0.5, 0.7)
    params = dict(FOLLOWER, use_sim_time=False, mode='realtime', odom_timeout=0.5,
                  odom_frames=['robot2/odom'], odom_frame_offsets=list(frame),
                  odom_reliability='best_effort')
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', params, domain, 'f')
    ros.watch.append(proc)
    lead_pub = ros.node.create_publisher(Odometry, '/robot1/odom', BEST_EFFORT)
    own_pub = ros.node.create_publisher(Odometry, '/robot2/odom', BEST_EFFORT)
    measured = []
    ros.node.create_subscription(Vector3Stamped, '/robot2/formation/measured',
                                 measured.append, QOS)
    # a best-effort writer matches only a best-effort reader: this is the QoS check
    ros.spin_until(lambda: lead_pub.get_subscription_count() > 0
                   and own_pub.get_subscription_count() > 0, 30.0, 'best-effort matching')
    leader, follower, _ = start_pair()
    x, y, th = follower.state[:3]           # the follower's world pose, in robot2/odom:
    local = (complex(x, y) - complex(*frame[:2])) * complex(math.cos(-frame[2]),
                                                            math.sin(-frame[2]))
    f = odom_fields(follower.state)
    th_local = th - frame[2]
    own = (local.real, local.imag, math.sin(th_local / 2), math.cos(th_local / 2)) + f[4:]
    clock = ros.node.get_clock()

    def tick():
        now = clock.now().nanoseconds
        lead_pub.publish(odom_msg('robot1', now, leader.state))
        own_pub.publish(odom_msg('robot2', now, fields=own, frame='robot2/odom'))
        return len(measured) >= 3
    ros.spin_until(tick, 20.0, 'formation/measured from the follower')
    want = FormationState(measure(leader.state), measure(follower.state), 0.05)
    got = measured[-1].vector
    assert (got.x, got.y) == pytest.approx((want.l, want.psi), abs=1e-9)
    assert proc.stop() == 0
    assert ' 0 braking commands' in proc.output() and 'braking:' not in proc.output()


def test_reliable_follower_names_the_fix_for_a_best_effort_publisher(nodes, ros_factory,
                                                                     domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    params = dict(FOLLOWER, use_sim_time=False, mode='realtime')
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', params, domain, 'f')
    ros.watch.append(proc)
    ros.node.create_publisher(Odometry, '/robot2/odom', BEST_EFFORT)
    ros.spin_until(lambda: 'odom_reliability:=best_effort' in proc.output(), 30.0,
                   'the incompatible-QoS warning')
    assert proc.stop() == 0


def _all_parameters_answered(ros, fqn):
    lister = ros.node.create_client(ListParameters, f'{fqn}/list_parameters')
    getter = ros.node.create_client(GetParameters, f'{fqn}/get_parameters')
    ros.spin_until(lambda: lister.service_is_ready() and getter.service_is_ready(), 30.0,
                   f'{fqn} parameter services')
    names = ros.call(lister, ListParameters.Request()).result.names
    values = ros.call(getter, GetParameters.Request(names=names)).values
    return names, values


def test_get_parameters_answers_every_parameter_of_every_node(nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    started = [
        ('/robot2/follower_controller', nodes.start(FOLLOWER_MODULE,
                                                    '/robot2', FOLLOWER, domain, 'f')),
        ('/robot1/leader_trajectory', nodes.start(LEADER_MODULE, '/robot1',
                                                  LEADER, domain, 'l')),
        ('/unicycle_sim', nodes.start('sim_nodes.simulator_node', None,
                                      {'/**': {'robots': ['robot1']}}, domain, 'u')),
        ('/mujoco_sim', nodes.start('sim_nodes.mujoco_node', None,
                                    {'/**': {'robots': ['robot5']}}, domain, 'm')),
    ]
    for fqn, proc in started:
        ros.watch.append(proc)
        names, values = _all_parameters_answered(ros, fqn)
        # the ones declared without a value (empty lists) are among them
        expect = {'/robot2/follower_controller': 'schedule.t',
                  '/robot1/leader_trajectory': 'trajectory.points',
                  '/unicycle_sim': 'robot1.fluctuation',
                  '/mujoco_sim': 'robot5.fluctuation'}[fqn]
        assert expect in names, (fqn, names)
        assert len(values) == len(names) > 10, (fqn, len(values), len(names))
