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

from rcl_interfaces.msg import ParameterType, SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from formation_control.ros import odometry, robot_node, runtime
from formation_control.core.closed_loop import build_trajectory
from formation_control.ros.parameters import coerce_parameters, declare, finite, INF, limit, ranged
from formation_control.ros.command_output import CommandOutput, declare_command_parameters
from formation_control.controllers import ParameterError
from formation_control.core.geometry import RobotMeasurement
from formation_control.core.interfaces import NS_PER_S
from formation_control.core.trajectories import LeaderController, TRAJECTORIES

NODE_NAME = 'leader_trajectory'
MODES = ('lockstep', 'realtime')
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


class LeaderNode(Node):
    """The leader_trajectory node (module docstring)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        runtime.configure(self, self._configure)

    def _configure(self):
        d = declare
        robot = self.get_namespace().strip('/')
        mode = d(self, 'mode', 'lockstep', 'time mode: lockstep | realtime', read_only=True)
        if mode not in MODES:
            raise ParameterError('mode', f'must be lockstep or realtime, got {mode!r}')
        period = d(self, 'control_period', 0.01, 'control period T (s), realtime timer',
                   read_only=True, lo=0.0, hi=INF)
        period = finite('control_period', period, 0.0)
        self.period_ns = int(round(period * 1e9))
        if self.period_ns <= 0:
            raise ParameterError('control_period', f'must be at least 1 ns, got {period!r}')
        timeout = d(self, 'odom_timeout', 0.5, 'odometry older than this (s) is stale '
                    '(realtime: brake)', lo=0.0, hi=INF)
        self._odom_timeout_ns = int(finite('odom_timeout', timeout, 0.0) * 1e9)
        interface, v_max, omega_max = declare_command_parameters(self)
        a_max = d(self, 'a_max', INF, 'velocity modes: acceleration limit (m/s^2, > 0, '
                  'inf allowed)', lo=0.0, hi=INF, check=lambda v: limit('a_max', v))
        beta_max = d(self, 'beta_max', INF, 'velocity modes: angular acceleration limit '
                     '(rad/s^2, > 0, inf allowed)', lo=0.0, hi=INF,
                     check=lambda v: limit('beta_max', v))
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
        clock_from_odom = d(self, 'clock_from_odom', False, 'lockstep with use_sim_time: take '
                            'the ROS time from odometry stamps (= /clock of the step) instead of '
                            'subscribing to /clock', read_only=True)
        world = d(self, 'world_frame', 'world', 'expected header.frame_id of odometry and '
                  'frame of the path', read_only=True)
        if not world:
            raise ParameterError('world_frame', 'must not be empty')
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
        self.mode = mode
        self.world_frame = world

        self._reader = odometry.OdometryReader(world)
        self._frames = odometry.declare_odom_frames(self, world)
        self._throttle = robot_node.Throttle(2.0)
        self._latest = None        # realtime: latest OdometrySample
        self._latest_meas = None
        self._problem = None
        self._t0_ns = None         # realtime: stamp of the first odometry (t = 0)
        self._done_ns = None
        self._cpu0 = None         # process CPU time at the first step
        self.steps = 0
        self.brakes = 0
        self.commands_sent = 0     # cmd_accel messages published (steps, brakes, re-sends)
        self.paths_sent = 0
        self._silent = False       # realtime: stopped commanding (no odometry for long)

        from nav_msgs.msg import Odometry, Path
        self._out = CommandOutput(self, interface, f'{robot}/base_link' if robot else
                                  'base_link', self.period_ns / 1e9, v_max, omega_max,
                                  limit('a_max', a_max), limit('beta_max', beta_max))
        self._path_pub = self.create_publisher(Path, 'path', PATH_QOS)
        cb = self._on_odom_lockstep if mode == 'lockstep' else self._on_odom_realtime
        self._sub = self.create_subscription(Odometry, 'odom', cb,
                                             odometry.declare_odom_qos(self, mode), raw=True,
                                             event_callbacks=odometry.odom_events(self, 'odom'))
        self._stamp_clock = odometry.StampClock.attach(self) \
            if mode == 'lockstep' and clock_from_odom else None
        self._timer = None
        if mode == 'realtime':
            self._timer = self.create_timer(self.period_ns / 1e9, self._on_timer)
        self.add_pre_set_parameters_callback(lambda ps: coerce_parameters(self, ps))
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        if path_duration > 0.0:
            self._publish_path(path_duration)
        self.get_logger().info(f'{kind} leader ({mode}, {interface}, '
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

    def exit_report(self):
        """Return this node's exit figures (see formation_control.ros.exit_report for the keys)."""
        report = {'node': self.get_fully_qualified_name(), 'role': 'leader',
                  'steps': self.steps, 'braking_commands': self.brakes}
        if self._cpu0 is not None and self.steps > 1:
            report['cpu_per_step_us'] = (time.process_time() - self._cpu0) / (self.steps - 1) * 1e6
        ns = self.get_namespace().rstrip('/')
        report['published'] = dict(self._out.counts(ns) + [(f'{ns}/path', self.paths_sent)])
        return report

    def summary(self, report=None):
        """Return the exit log line: the exit report in words."""
        r = self.exit_report() if report is None else report
        text = f'{r["steps"]} controller steps, {r["braking_commands"]} braking commands'
        if 'cpu_per_step_us' in r:
            text += f', {r["cpu_per_step_us"]:.0f} µs process CPU per step'
        return text + '; published: ' + ', '.join(f'{t} {n}' for t, n in r['published'].items())

    # --- helpers ---------------------------------------------------------------------------
    def _warn(self, key, text):
        if self._throttle(key):
            self.get_logger().warning(text)

    def _publish_command(self, stamp, a, b, fields, braking=False, cache=True):
        self.commands_sent += 1
        v, w = (None, None) if fields is None else (fields[4], fields[6])
        self._out.send(stamp, a, b, v, w, braking, cache)

    def _resend(self):
        self.commands_sent += 1
        self._out.resend()

    def _brake(self, stamp, fields, reason, cache=True):
        a, b = (0.0, 0.0) if fields is None else robot_node.brake(fields[4], fields[6])
        self.brakes += 1
        self._publish_command(stamp, a, b, fields, True, cache)
        self._warn(robot_node.warning_key(reason), f'braking: {reason}')

    def _read(self, data):
        try:
            return odometry.in_common_frame(self._reader.read(data), self._frames)
        except ValueError as exc:
            self._warn('bad', f'ignoring odometry: {exc}')
            return None

    def _step(self, stamp, sample, t):
        """Evaluate the law for ``sample`` at time ``t``, or brake when it is unusable."""
        if not sample.frame_ok:
            self._brake(stamp, sample.fields, f'odometry frame_id {sample.frame_id!r} is not '
                                              f'{self.world_frame!r}')
            return
        meas = RobotMeasurement.from_odom_fields(*sample.fields)
        if not meas.is_finite():
            self._brake(stamp, sample.fields, 'non-finite odometry')
            return
        a, b = self.law.step(meas, t)
        if self._cpu0 is None:
            self._cpu0 = time.process_time()
        self.steps += 1
        self._publish_command(stamp, a, b, sample.fields)

    # --- lockstep ----------------------------------------------------------------------------
    def _on_odom_lockstep(self, data):
        sample = self._read(data)
        if sample is None:
            return
        stamp = sample.stamp_ns
        if self._stamp_clock is not None:
            self._stamp_clock(stamp)
        done = self._done_ns
        if done is not None and stamp <= done:
            if stamp == done:
                self._resend()
            else:
                self._brake(stamp, sample.fields, f'odometry stamp {stamp} ns went backwards '
                                                  f'(last {done} ns)', cache=False)
            return
        self._done_ns = stamp
        self._step(stamp, sample, stamp / 1e9)

    # --- realtime ----------------------------------------------------------------------------
    def _on_odom_realtime(self, data):
        sample = self._read(data)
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
        age = now - sample.stamp_ns
        timeout = self._odom_timeout_ns
        if age > timeout:
            # brake on the last known velocity for as long as stopping takes, then one zero
            # command and no more until odometry comes back (nothing piles up for a
            # simulator or robot driver that is gone)
            if age <= timeout + NS_PER_S / robot_node.BRAKE_GAIN:
                self._brake(now, sample.fields, f'odometry is {age / 1e9:.3f} s old')
            elif not self._silent:
                self._silent = True
                self._brake(now, None, f'no odometry for {age / 1e9:.3f} s: stopped commanding '
                                       f'until {self._sub.topic_name} comes back')
            return
        self._silent = False
        if self._problem is not None:
            self._brake(sample.stamp_ns, sample.fields, self._problem)
            return
        stamp = sample.stamp_ns
        if stamp == self._done_ns:
            self._resend()
            return
        self._done_ns = stamp
        if self._t0_ns is None:
            self._t0_ns = stamp
        self._step(stamp, sample, (stamp - self._t0_ns) / 1e9)

    # --- parameters --------------------------------------------------------------------------
    def _check_parameters(self, params):
        out = {}
        for p in params:
            if p.name.startswith('tracking_gains.'):
                key = p.name[len('tracking_gains.'):]
                if key not in GAINS:
                    raise ParameterError(p.name, f'unknown tracking gain (known: '
                                                 f'{", ".join(GAINS)})')
                out[key] = finite(p.name, p.value, 0.0, strict=False)
            elif p.name == 'odom_timeout':
                out['odom_timeout'] = ranged(p.name, finite(p.name, p.value, 0.0))
            elif p.name in ('a_max', 'beta_max', 'v_max', 'omega_max'):
                out[p.name] = limit(p.name, p.value)
            elif p.name == 'use_sim_time':
                raise ParameterError(p.name, 'cannot be changed on a running node (set it at '
                                             'start)')
        return out

    def _validate_parameters(self, params):
        try:
            self._check_parameters(params)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=f'{exc.name}: {exc.reason}')
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params):
        try:
            changes = self._check_parameters(params)
        except ParameterError:
            return
        for key, value in changes.items():
            if key == 'odom_timeout':
                self._odom_timeout_ns = int(value * 1e9)
            elif key in ('a_max', 'beta_max', 'v_max', 'omega_max'):
                self._out.set_limits(**{key: value})
            else:
                setattr(self.law, key, value)


def main(args=None):
    """Run the leader_trajectory node; exit code 2 on bad parameters."""
    return runtime.run([LeaderNode], args, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
