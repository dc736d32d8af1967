"""The simulator nodes as child processes (support.nodes.NodeProcess) and their odometry."""

import pytest

rclpy = pytest.importorskip('rclpy')

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from formation_control.ros.conversions import stamp_ns  # noqa: E402
from support.nodes import NodeProcess  # noqa: E402

NS = 1_000_000_000
QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                 reliability=ReliabilityPolicy.RELIABLE)


SIM_ENV = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}   # and the default transports


def start_sim(tmp_path, params, domain, key='/**', name='sim', module='sim_nodes.simulator_node'):
    """Start simulator node ``module`` with ``params`` under ``key``; return its NodeProcess."""
    return NodeProcess(tmp_path, module, None, {key: params}, domain, name, env=SIM_ENV)


def fields_of(msg):
    """Return the Odometry fields the simulator writes, in odom_fields order."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    t = msg.twist.twist
    return (p.x, p.y, q.z, q.w, t.linear.x, t.linear.y, t.angular.z)


class OdomLog:
    """Subscribe to robots' odometry; keep (stamp_ns, fields, msg) in arrival order."""

    def __init__(self, ros, robots, on_odom=None):
        self.log = {r: [] for r in robots}
        self.subs = [ros.node.create_subscription(Odometry, f'/{r}/odom',
                                                  self._callback(r, on_odom), QOS)
                     for r in robots]

    def _callback(self, robot, on_odom):
        def callback(msg):
            entry = (stamp_ns(msg.header.stamp), fields_of(msg), msg)
            self.log[robot].append(entry)
            if on_odom is not None:
                on_odom(robot, entry)
        return callback

    def last_stamp(self, robot):
        return self.log[robot][-1][0] if self.log[robot] else None

    def by_stamp(self, robot):
        out = {}
        for s, f, _ in self.log[robot]:
            out.setdefault(s, f)
        return out


def wait_matched(ros, sim, pubs=(), subs=(), timeout=30.0):
    """Spin until each of ``pubs`` has a subscriber and each of ``subs`` a publisher.

    Fails the test when ``sim`` exits or discovery times out, naming the unmatched topics.
    """
    def unmatched():
        return ([p.topic_name for p in pubs if p.get_subscription_count() == 0]
                + [s.topic_name for s in subs if s.get_publisher_count() == 0])
    try:
        ros.spin_until(lambda: not unmatched(), timeout, 'discovery of the simulator', sim)
    except AssertionError as exc:
        missing = unmatched()
        assert not missing, f'{exc}\nnot matched: {", ".join(missing)}'
        raise
