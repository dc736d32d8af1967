"""The unicycle_sim node as a child process and a test-side rclpy node to drive it."""

import os
import signal
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip('rclpy')
yaml = pytest.importorskip('yaml')

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from support.paths import ROOT  # noqa: E402

NS = 1_000_000_000
QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                 reliability=ReliabilityPolicy.RELIABLE)


class Sim:
    """The simulator as a child process in its own session."""

    def __init__(self, tmp_path, params, domain, key='/**', name='sim'):
        self.params_file = tmp_path / f'{name}.yaml'
        self.params_file.write_text(yaml.safe_dump({key: {'ros__parameters': params}}))
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1',
                   PYTHONPATH=os.pathsep.join(
                       [str(ROOT)] + [p for p in [os.environ.get('PYTHONPATH')] if p]))
        self.out_path = tmp_path / f'{name}.out'
        self.err_path = tmp_path / f'{name}.err'
        with open(self.out_path, 'w') as out, open(self.err_path, 'w') as err:
            self.proc = subprocess.Popen(
                [sys.executable, '-m', 'sim_nodes.simulator_node', '--ros-args',
                 '--params-file', str(self.params_file)],
                cwd=ROOT, env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                start_new_session=True)

    def alive(self):
        return self.proc.poll() is None

    def wait(self, timeout):
        return self.proc.wait(timeout=timeout)

    def stop(self, timeout=15.0):
        """SIGINT the process group, SIGKILL it if it does not exit; return the exit code."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGINT)
                return self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=timeout)
                raise
            except ProcessLookupError:
                pass
        return self.proc.wait(timeout=timeout)

    def output(self):
        return self.out_path.read_text() + self.err_path.read_text()


class Ros:
    """A test-side rclpy context, node and EventsExecutor on one domain."""

    def __init__(self, domain):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('sim_test', context=self.context)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def spin_until(self, predicate, timeout, what='condition', sim=None):
        end = time.monotonic() + timeout
        while not predicate():
            if sim is not None and not sim.alive():
                raise AssertionError(f'the simulator exited while waiting for {what}:\n'
                                     + sim.output())
            if time.monotonic() > end:
                detail = '\n' + sim.output() if sim is not None else ''
                raise AssertionError(f'timed out after {timeout} s waiting for {what}{detail}')
            self.executor.spin_once(timeout_sec=0.02)

    def close(self):
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.context.try_shutdown()


def stamp_ns(stamp):
    return stamp.sec * NS + stamp.nanosec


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
    ros.spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs)
                   and all(s.get_publisher_count() > 0 for s in subs),
                   timeout, 'discovery of the simulator', sim)
