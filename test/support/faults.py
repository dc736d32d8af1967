"""Helpers of the fault tests: a realtime follower's parameters, phases, recorders, watches."""

import os
import time

import rclpy

from geometry_msgs.msg import AccelStamped, Vector3Stamped

from support.nodes import FOLLOWER, LEADER, LEADER_MODULE, QOS, Robot

REALTIME_FOLLOWER = dict(FOLLOWER, use_sim_time=False, mode='realtime', odom_timeout=0.3,
                         a_max=2.0, beta_max=20.0)


def drive_phases(ros, phases, send):
    """Run each phase (name, seconds, rate (Hz), *args): call send(now_ns, *args) at that rate.

    Spins the test's node between sends; returns [(name, start, end, achieved rate)] once the
    last phase's commands have had 0.2 s to arrive.
    """
    clock = ros.node.get_clock()
    spans = []
    for name, seconds, rate, *args in phases:
        start = tick = time.monotonic()
        sent = 0
        while time.monotonic() < start + seconds:
            send(clock.now().nanoseconds, *args)
            sent += 1
            tick += 1.0 / rate
            # receive even when sending falls behind the rate (a slow machine), or the
            # commands are counted late, in the next phase
            ros.executor.spin_once(timeout_sec=0.0)
            while time.monotonic() < tick:
                ros.executor.spin_once(timeout_sec=max(0.0, tick - time.monotonic()))
        spans.append((name, start, time.monotonic(), sent / (time.monotonic() - start)))
    ros.spin_until(lambda: time.monotonic() > spans[-1][2] + 0.2, what='the last commands')
    return spans


def braking_warnings(out):
    """Return a node's braking warnings (their reasons) and their count per cause."""
    from formation_control.ros.robot_node import warning_key
    warnings = [line.split('braking: ', 1)[1] for line in out.splitlines() if 'braking: ' in line]
    by_cause = {}
    for text in warnings:
        by_cause[warning_key(text)] = by_cause.get(warning_key(text), 0) + 1
    return warnings, by_cause


class Recorder:
    """The test's side of a controller: its commands and errors with their arrival times."""

    def __init__(self, ros, robot='robot2'):
        self.commands, self.errors = [], []
        ros.node.create_subscription(AccelStamped, f'/{robot}/cmd_accel', lambda m: self.commands
                                     .append((time.monotonic(), m.accel.linear.x,
                                              m.accel.angular.z)), QOS)
        ros.node.create_subscription(Vector3Stamped, f'/{robot}/formation/error',
                                     lambda m: self.errors.append(time.monotonic()), QOS)

    def between(self, start, end):
        """Return (commands, error messages) that arrived in [start, end)."""
        return ([c for c in self.commands if start <= c[0] < end],
                [e for e in self.errors if start <= e < end])


class TopicWatch:
    """A test-side rclpy node that sees a Vector3Stamped topic of a run arrive."""

    def __init__(self, domain_id, topic):
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('test_fault_watch', context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.count = 0
        self.first = None
        self.node.create_subscription(
            Vector3Stamped, topic, self._on_message,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE), raw=True)

    def _on_message(self, data):
        self.count += 1
        if self.first is None:
            self.first = time.monotonic()

    def wait_seconds(self, seconds, timeout, proc):
        """Wait until ``seconds`` of wall time have passed since the first message."""
        deadline = time.monotonic() + timeout
        while self.first is None or time.monotonic() - self.first < seconds:
            assert proc.poll() is None, 'formation-run ended early'
            assert time.monotonic() < deadline, 'the run did not get going'
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def start_realtime_leader(nodes, ros, domain_id):
    """Start a realtime leader node of /robot1 (odom_timeout 0.3 s) and wait for discovery.

    Returns:
        (its NodeProcess, the test's Robot for /robot1, a Recorder of its commands).
    """
    params = dict(LEADER, use_sim_time=False, mode='realtime', odom_timeout=0.3)
    proc = nodes.start(LEADER_MODULE, '/robot1', params, domain_id, 'l')
    ros.watch.append(proc)
    lead = Robot(ros, 'robot1')
    seen = Recorder(ros, 'robot1')
    ros.spin_until(lambda: lead.odom.get_subscription_count() >= 1
                   and lead.cmd_sub.get_publisher_count() >= 1, 30.0, 'discovery')
    return proc, lead, seen
