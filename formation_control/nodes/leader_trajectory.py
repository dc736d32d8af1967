"""leader_trajectory: the leader robot's trajectory tracking as a ROS 2 node.

A thin wrapper around ``closed_loop.build_trajectory`` and
``trajectories.LeaderController``: it reads the leader's odometry (``odom``) and publishes its
acceleration command on ``cmd_accel`` (geometry_msgs/AccelStamped, linear.x = a,
angular.z = β), stamped with the odometry stamp it was computed from, and the reference path
once on ``path`` (nav_msgs/Path, transient local, so late subscribers such as viewers get it).
With ``command_interface`` twist_stamped / twist it also drives a velocity-commanded base on
``cmd_vel`` (formation_control.ros.command_output).

Time modes (parameter ``mode``):

* ``lockstep``: one command per odometry stamp, t = stamp_ns / 1e9; a repeated stamp
  re-publishes the cached command (the law is evaluated once per stamp).
* ``realtime``: a timer at ``control_period`` uses the latest odometry (t counted from the
  first odometry stamp); odometry older than ``odom_timeout`` gives a braking command
  (a = −2 v, β = −2 ω) and a throttled warning.

Parameters: doc/leader_trajectory.md.
"""

import math
import sys
import time

from rcl_interfaces.msg import ParameterType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from formation_control.controllers import ParameterError
from formation_control.formation.closed_loop import build_trajectory
from formation_control.core.geometry import RobotMeasurement
from formation_control.core.limits import brake_command
from formation_control.core.trajectories import LeaderController, TRAJECTORIES
from formation_control.ros import odometry, runtime
from formation_control.ros.command_output import declare_command_parameters
from formation_control.ros.parameters import declare, finite, INF
from formation_control.ros.robot_node import RobotNode

NODE_NAME = 'leader_trajectory'
PATH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
GAINS = ('k_v', 'k_omega', 'k_x', 'k_y', 'k_theta')
GAIN_DEFAULTS = {'k_v': 5.0, 'k_omega': 5.0, 'k_x': 1.0, 'k_y': 4.0, 'k_theta': 2.0}
MAX_PATH_POSES = 10000


def trajectory_params(kind, v, omega, size, period, points):
    """Return the keyword arguments of trajectory ``kind``; ParameterError if invalid."""
    if kind == 'circle':
        return {'v': finite('trajectory.v', v),
                'omega': finite('trajectory.omega', omega)}
    if kind == 'line':
        return {'v': finite('trajectory.v', v)}
    if kind == 'figure_eight':
        return {'size': finite('trajectory.size', size, 0.0),
                'period': finite('trajectory.period', period, 0.0)}
    points = list(points or [])
    if len(points) < 4 or len(points) % 2:
        raise ParameterError('trajectory.points', 'needs a flat list [x0, y0, x1, y1, ...] of '
                                                  f'at least two points, got {points}')
    for value in points:
        finite('trajectory.points', value)
    return {'points': [(float(points[i]), float(points[i + 1]))
                       for i in range(0, len(points), 2)],
            'v': finite('trajectory.v', v, 0.0)}


class LeaderNode(RobotNode):
    """The leader_trajectory node (module docstring)."""

    NODE_NAME = NODE_NAME
    ROLE = 'leader'

    def _configure(self):
        d = declare
        clock_from_odom = self._declare_common()
        interface, v_max, omega_max = declare_command_parameters(self)
        a_max = self._declare_limit('a_max', INF, 'velocity modes: acceleration limit '
                                    '(m/s^2, > 0, inf allowed)')
        beta_max = self._declare_limit('beta_max', INF, 'velocity modes: angular acceleration '
                                       'limit (rad/s^2, > 0, inf allowed)')
        kind = d(self, 'trajectory.type', 'circle',
                 f'reference trajectory, one of: {", ".join(TRAJECTORIES)}', read_only=True)
        if kind not in TRAJECTORIES:
            raise ParameterError('trajectory.type', f'unknown trajectory {kind!r} '
                                                    f'(known: {", ".join(TRAJECTORIES)})')
        v = d(self, 'trajectory.v', 0.5, 'reference speed (m/s)', read_only=True)
        omega = d(self, 'trajectory.omega', 1.0, 'circle: reference yaw rate (rad/s)',
                  read_only=True)
        size = d(self, 'trajectory.size', 2.0, 'figure_eight: half width A (m)',
                 read_only=True, lo=0.0, hi=INF)
        tperiod = d(self, 'trajectory.period', 30.0, 'figure_eight: period of one lap (s)',
                    read_only=True, lo=0.0, hi=INF)
        points = d(self, 'trajectory.points', None, 'waypoints: flat [x0, y0, x1, y1, ...] (m)',
                   ros_type=ParameterType.PARAMETER_DOUBLE_ARRAY, read_only=True)
        pose = d(self, 'trajectory.start_pose', [0.0, 0.0, 0.0],
                 'circle/line: start pose [x (m), y (m), theta (rad)]', read_only=True)
        if len(pose) != 3:
            raise ParameterError('trajectory.start_pose', f'must be [x, y, theta], got {pose}')
        pose = [finite('trajectory.start_pose', value) for value in pose]
        gains = {}
        for name in GAINS:
            value = d(self, f'tracking_gains.{name}', GAIN_DEFAULTS[name],
                      f'leader tracking gain {name} (>= 0)', lo=0.0, hi=INF)
            gains[name] = finite(f'tracking_gains.{name}', value, 0.0, strict=False)
        path_duration = d(self, 'path_duration', 30.0, 'seconds of reference published on '
                          'path (0: none)', read_only=True, lo=0.0, hi=INF)
        path_duration = finite('path_duration', path_duration, 0.0, strict=False)
        params = trajectory_params(kind, v, omega, size, tperiod, points)
        try:
            trajectory = build_trajectory(kind, params, pose)
        except (ValueError, TypeError) as exc:
            raise ParameterError(f'trajectory.{"points" if kind == "waypoints" else "type"}',
                                 str(exc)) from None
        self.law = LeaderController(trajectory, **gains)

        self._setup_robot(interface, v_max, omega_max, a_max, beta_max)
        self._latest = None        # realtime: latest OdometrySample
        self._problem = None
        self._t0_ns = None         # realtime: stamp of the first odometry (t = 0)
        self.paths_sent = 0

        from nav_msgs.msg import Path
        self._path_pub = self.create_publisher(Path, 'path', PATH_QOS)
        cb = self._on_odom_lockstep if self.mode == 'lockstep' else self._on_odom_realtime
        self._sub = self._subscribe_odom('odom', cb, odometry.declare_odom_qos(self, self.mode))
        self._stamp_clock = self._attach_stamp_clock(clock_from_odom)
        self._timer = None
        if self.mode == 'realtime':
            self._timer = self.create_timer(self.period_ns / 1e9, self._on_timer)
        self._install_parameter_callbacks()
        if path_duration > 0.0:
            self._publish_path(path_duration)
        self.get_logger().info(f'{kind} leader ({self.mode}, {interface}, '
                               f'T = {self.period_ns / 1e9:g} s)')

    def _publish_path(self, duration):
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path
        step = max(self.period_ns / 1e9, duration / MAX_PATH_POSES)
        msg = Path()
        msg.header.frame_id = self.world_frame
        msg.header.stamp = self.get_clock().now().to_msg()
        for x, y, th in self.law.trajectory.sample_path(duration, step):
            ps = PoseStamped()
            ps.header.frame_id = self.world_frame
            ps.pose.position.x = float(x)
            ps.pose.position.y = float(y)
            ps.pose.orientation.z = math.sin(0.5 * th)
            ps.pose.orientation.w = math.cos(0.5 * th)
            msg.poses.append(ps)
        self._path_pub.publish(msg)
        self.paths_sent += 1

    def _published(self, namespace):
        return [(f'{namespace}/path', self.paths_sent)]

    # --- helpers ---------------------------------------------------------------------------
    def _brake_command(self, meas):
        return brake_command(meas.v, meas.omega)

    def _step(self, stamp, sample, t):
        """Evaluate the law for ``sample`` at time ``t``, or brake when it is unusable."""
        meas = RobotMeasurement.from_odom_fields(*sample.fields)
        if not sample.frame_ok:
            self._brake(stamp, meas, f'odometry frame_id {sample.frame_id!r} is not '
                                     f'{self.world_frame!r}')
            return
        if not meas.is_finite():
            self._brake(stamp, meas, 'non-finite odometry')
            return
        if self._refuse_implausible(stamp, meas):
            return
        a, b = self.law.step(meas, t)
        self._stepped(meas)
        self._publish_command(stamp, a, b, meas)

    # --- lockstep ----------------------------------------------------------------------------
    def _on_odom_lockstep(self, data):
        sample = self._read(data, 'own')
        if sample is None:
            return
        stamp = sample.stamp_ns
        if self._stamp_clock is not None:
            self._stamp_clock(stamp)
        self._forget_forged_step(stamp)
        done = self._done_ns
        if done is not None and stamp <= done:
            if stamp == done:
                self._republish()
            else:
                self._brake(stamp, RobotMeasurement.from_odom_fields(*sample.fields),
                            f'odometry stamp {stamp} ns went backwards (last {done} ns)',
                            cache=False)
            return
        self._done_ns = stamp
        self._step(stamp, sample, stamp / 1e9)

    # --- realtime ----------------------------------------------------------------------------
    def _on_odom_realtime(self, data):
        sample = self._read(data, 'own')
        if sample is None:
            return
        if self._latest is not None and sample.stamp_ns < self._latest.stamp_ns:
            self._problem = (f'odometry stamp went backwards ({sample.stamp_ns} < '
                             f'{self._latest.stamp_ns} ns)')
            return
        self._problem = None
        self._latest = sample

    def _on_timer(self):
        sample = self._latest
        if sample is None:
            if self._throttle('wait'):
                self.get_logger().info(f'waiting for odometry on {self._sub.topic_name}')
            return
        now = self.get_clock().now().nanoseconds
        meas = RobotMeasurement.from_odom_fields(*sample.fields)
        if self._brake_if_stale(now, sample.stamp_ns, meas, 'odometry', self._sub.topic_name):
            return
        if self._problem is not None:
            self._brake(sample.stamp_ns, meas, self._problem)
            return
        stamp = sample.stamp_ns
        if stamp == self._done_ns:       # no new odometry since the last step
            self._coast_if_missed(time.monotonic_ns())
            return
        self._done_ns = stamp
        if self._t0_ns is None:
            self._t0_ns = stamp
        self._step(stamp, sample, (stamp - self._t0_ns) / 1e9)

    # --- parameters --------------------------------------------------------------------------
    def _check_parameter(self, name, value, out):
        if name.startswith('tracking_gains.'):
            key = name[len('tracking_gains.'):]
            if key not in GAINS:
                raise ParameterError(name, f'unknown tracking gain (known: {", ".join(GAINS)})')
            out[key] = finite(name, value, 0.0, strict=False)

    def _apply(self, changes):
        for key, value in changes.items():
            if key in GAINS:
                setattr(self.law, key, value)


def main(args=None):
    """Run the leader_trajectory node; exit code 2 on bad parameters."""
    return runtime.run([LeaderNode], args, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
