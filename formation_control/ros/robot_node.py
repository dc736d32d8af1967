"""RobotNode: what the leader and follower nodes share.

* odometry input: raw CDR samples (formation_control.ros.odometry) refused when their stamp is
  far ahead of the node's clock (never becoming "the last stamp"), transformed to the common
  frame, judged for physical plausibility (core.limits.measurement_problem) before a step;
* braking (core.limits.brake_command): on stale odometry for as long as stopping takes
  (1 / limits.BRAKE_GAIN s), then one zero command and silence until odometry comes back;
  from the latest trusted measurement (that of the last controller step) when a message is
  implausible;
* lockstep: recovery from a step whose stamp was forged (``_forget_forged_step``);
* the command output (formation_control.ros.command_output) and its counters;
* parameters: the common ones (mode, control_period, odom_timeout, clock_from_odom,
  world_frame, the command limits), the set-parameters callbacks (coercion, validation,
  application) and the refusal of ``use_sim_time`` on a running node;
* warnings throttled per cause (``warning_key``), the exit report's common keys.

A subclass sets NODE_NAME and ROLE and implements ``_configure`` (declares every
parameter, calling ``_declare_common`` where its order puts the common ones: the leader
first, the follower after its leader, formation, controller and gains; then
``_setup_robot``), ``_brake_command(meas)``, ``_check_parameter``, ``_apply``,
``_published`` and, if it has more figures, ``exit_report`` / ``summary``.
"""

import re
import time

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node

from formation_control.controllers import ParameterError
from formation_control.core import limits
from formation_control.core.interfaces import MODES, NS_PER_S
from formation_control.ros import odometry, runtime
from formation_control.ros.command_output import CommandOutput
from formation_control.ros.parameters import (coerce_parameters, declare, declare_ranged, finite,
                                              INF, limit, ranged, refuse_clock_change)

LIMIT_PARAMETERS = ('a_max', 'beta_max', 'v_max', 'omega_max')
# realtime: with no fresh command (a step or a brake) for 3/2 control periods the watchdog
# commands a = β = 0 (coast): a step was missed, and the last acceleration, held on, would
# integrate into the velocity long after the measurement it answered (a 100 ms gap after a
# corrective β of 400 rad/s² turned a follower of column10 at 35 rad/s)
COAST_AFTER_PERIODS_X2 = 3
# lockstep: this many consecutive own stamps behind the last step (the follower: each matched
# by its leader's) mean the last step's stamp was forged: forget it (the node recovers)
MAX_BACKWARDS = 10


_NUMBER = re.compile(r'[0-9][0-9.e+-]*')


def warning_key(reason):
    """Return the throttling key of a warning: its text without the numbers (one per cause)."""
    return _NUMBER.sub('#', reason)


class Throttle:
    """Let one message per key through every ``period`` wall seconds (warnings)."""

    def __init__(self, period=2.0):
        self.period = period
        self._last = {}

    def __call__(self, key):
        now = time.monotonic()
        last = self._last.get(key)
        if last is None or now - last >= self.period:
            self._last[key] = now
            return True
        return False


class RobotNode(Node):
    """Base of the controller nodes of one robot (module docstring)."""

    NODE_NAME = None
    ROLE = None
    # names of the double pairs that take one number at run time (the follower's pair gains)
    PAIR_PARAMETERS = frozenset()

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        runtime.configure(self, self._configure)

    def _configure(self):
        """Declare and check the node's parameters and create its interfaces (the subclass's)."""
        raise NotImplementedError

    # --- set-up ----------------------------------------------------------------------------
    def _declare_common(self):
        """Declare mode, control_period, odom_timeout, clock_from_odom and world_frame.

        Sets ``mode``, ``period_ns``, ``_odom_timeout_ns`` and ``world_frame``; returns
        clock_from_odom.
        """
        d = declare
        mode = d(self, 'mode', 'lockstep', 'time mode: lockstep | realtime', read_only=True)
        if mode not in MODES:
            raise ParameterError('mode', f'must be lockstep or realtime, got {mode!r}')
        period = declare_ranged(self, 'control_period', 0.01, 'control period T (s); realtime: '
                                'the control timer', read_only=True)
        self.period_ns = int(round(period * 1e9))
        if self.period_ns <= 0:
            raise ParameterError('control_period', f'must be at least 1 ns, got {period!r}')
        timeout = declare_ranged(self, 'odom_timeout', 0.5, 'odometry older than this (s) is '
                                 'stale (realtime: brake)')
        self._odom_timeout_ns = int(timeout * 1e9)
        clock_from_odom = d(self, 'clock_from_odom', False, 'lockstep with use_sim_time: take '
                            'the ROS time from odometry stamps (= /clock of the step) instead of '
                            'subscribing to /clock', read_only=True)
        world = d(self, 'world_frame', 'world', 'expected header.frame_id of odometry',
                  read_only=True)
        if not world:
            raise ParameterError('world_frame', 'must not be empty')
        self.mode = mode
        self.world_frame = world
        return clock_from_odom

    def _declare_limit(self, name, default, description):
        """Declare a positive limit (inf allowed) and return it as a float."""
        value = declare(self, name, default, description, lo=0.0, hi=INF,
                        check=lambda v: limit(name, v))
        return limit(name, value)

    def _setup_robot(self, interface, v_max, omega_max, a_max, beta_max):
        """Create the odometry reader, the counters and the command output."""
        robot = self.get_namespace().strip('/')
        self._reader = odometry.OdometryReader(self.world_frame)
        self._frames = odometry.declare_odom_frames(self, self.world_frame)
        self._limits = limits.RobotLimits(v_max, omega_max)
        self._throttle = Throttle(2.0)
        self._done_ns = None      # stamp of the last command (computed or braking)
        self._cpu0 = None         # process CPU time at the first step
        self._trusted = None      # own measurement of the last controller step
        self._silent = False      # realtime: stopped commanding (no odometry for long)
        self._backwards = 0       # lockstep: consecutive own stamps behind the last step
        self.steps = 0            # controller steps taken
        self.brakes = 0           # braking commands sent
        self.waiting_brakes = 0   # of them, before the first controller step (start-up)
        self._stale_tail = 0      # of them, since the last step, on own odometry gone stale
        self.coasts = 0           # realtime: coasting commands (a step missed)
        self._commanded_ns = None  # realtime: monotonic time of the last step or brake
        self._braking = False     # the cached command is a brake
        self.refused = 0          # odometry messages refused (stamp ahead, implausible)
        self._out = CommandOutput(self, interface, f'{robot}/base_link' if robot else
                                  'base_link', self.period_ns / 1e9, v_max, omega_max,
                                  a_max, beta_max)

    def _subscribe_odom(self, topic, callback, qos):
        from nav_msgs.msg import Odometry
        return self.create_subscription(Odometry, topic, callback, qos, raw=True,
                                        event_callbacks=odometry.odom_events(self, topic))

    def _attach_stamp_clock(self, clock_from_odom):
        return odometry.StampClock.attach(self) \
            if self.mode == 'lockstep' and clock_from_odom else None

    def _install_parameter_callbacks(self):
        self.add_pre_set_parameters_callback(
            lambda ps: coerce_parameters(self, ps, self.PAIR_PARAMETERS))
        self.add_on_set_parameters_callback(refuse_clock_change)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

    # --- odometry input --------------------------------------------------------------------
    def _warn(self, key, text):
        if self._throttle(key):
            self.get_logger().warning(text)

    def _ahead(self, stamp, who):
        """Return True (and warn) if ``stamp`` is too far ahead of this node's clock.

        Realtime: the system clock. Lockstep: the later of the ROS clock and the last step;
        before either exists there is no evidence to judge by, and the stamp is taken.
        """
        now = self.get_clock().now().nanoseconds
        if self.mode == 'lockstep':
            now = max(now, self._done_ns or 0)
            if now == 0:
                return False
        problem = limits.stamp_problem(stamp, now)
        if problem is None:
            return False
        self.refused += 1
        self._warn(f'ahead-{who}', f'ignoring {who} odometry: {problem}')
        return True

    def _read(self, data, who):
        """Return the OdometrySample of ``data`` in the common frame, or None if refused."""
        try:
            sample = self._reader.read(data)
        except ValueError as exc:
            self._warn(f'bad-{who}', f'ignoring {who} odometry: {exc}')
            return None
        if self._ahead(sample.stamp_ns, who):
            return None
        sample = odometry.in_common_frame(sample, self._frames)
        if not sample.frame_ok:
            self._warn(f'frame-{who}', f'{who} odometry has frame_id {sample.frame_id!r}, '
                                       f'expected {self.world_frame!r}: braking')
        return sample

    def _forget_forged_step(self, stamp, agreed=True):
        """Lockstep: count own ``stamp`` behind the last step; return True if that was forged.

        A stamp from the future taken before the first /clock (nothing to judge it by) would
        leave every real stamp behind it for ever. After MAX_BACKWARDS consecutive own stamps
        behind the last step, each ``agreed`` (the follower: its leader's odometry has the
        same stamp), the last step is forgotten and the node resumes from them.
        """
        done = self._done_ns
        if done is not None and stamp < done:
            if agreed:
                self._backwards += 1
                if self._backwards >= MAX_BACKWARDS:
                    self.get_logger().warning(
                        f'{self._backwards} odometry stamps agree on t = {stamp / 1e9:.9g} s, '
                        f'before the last step ({done / 1e9:.9g} s): resuming from them')
                    self._backwards = 0
                    self._done_ns = None
                    return True
        else:
            self._backwards = 0
        return False

    def _refuse_implausible(self, stamp, *measurements):
        """Brake (from the trusted measurement) and return True if one of them is absurd.

        An absurd message's velocity is no evidence: braking on it could push the robot on.
        """
        for meas in measurements:
            problem = limits.measurement_problem(meas, self._limits)
            if problem is not None:
                self.refused += 1
                self._brake(stamp, self._trusted, problem)
                return True
        return False

    def _brake_if_stale(self, now, stamp, meas, what, topic):
        """Realtime: brake and return True when the odometry of ``stamp`` is stale at ``now``.

        Brake on the last known velocity for as long as that takes to stop (1/k s), then send
        one zero command and stop commanding until odometry comes back: a stale v must not
        drive the robot backwards, and nothing piles up for a simulator (or robot driver)
        that is gone. When ``meas`` (the latest message) is implausible, the velocity braked
        on is the trusted one (``_refuse_implausible``), or none (a = β = 0).
        """
        age = now - stamp
        timeout = self._odom_timeout_ns
        if age <= timeout:
            self._silent = False
            return False
        if age <= timeout + NS_PER_S / limits.BRAKE_GAIN:
            if meas is not None and limits.measurement_problem(meas, self._limits) is not None:
                meas = self._trusted
            self._brake(now, meas, f'{what} is {age / 1e9:.3f} s old', stale=True)
        elif not self._silent:
            self._silent = True
            self._brake(now, None, f'no odometry for {age / 1e9:.3f} s: stopped commanding '
                                   f'until {topic} comes back', stale=True)
        return True

    # --- command output --------------------------------------------------------------------
    def _brake_command(self, meas):
        """Return the braking (a, β) for measurement ``meas``."""
        raise NotImplementedError

    def _publish_command(self, stamp, a, b, meas, braking=False, cache=True):
        v, w = (None, None) if meas is None else (meas.v, meas.omega)
        self._out.send(stamp, a, b, v, w, braking, cache)
        self._commanded_ns = time.monotonic_ns()
        if cache:
            self._braking = braking

    def _republish(self):
        """Lockstep: the step's command again (the simulator re-sent the step)."""
        self._out.resend()

    def _coast_if_missed(self, tick):
        """Realtime watchdog at monotonic ``tick`` (ns): coast when a step was missed.

        No step or brake for 3/2 T: publish a = β = 0 (``CommandOutput.coast``), so the base
        holds its velocity instead of integrating an old acceleration (and its command timeout
        is refreshed while the node is only waiting). A brake is sent again instead: it
        decelerates from a measured velocity and must not give way to coasting.
        """
        last = self._commanded_ns
        if last is None or 2 * (tick - last) > COAST_AFTER_PERIODS_X2 * self.period_ns:
            if self._braking:
                self._out.resend()
            else:
                self._out.coast()
                self.coasts += 1

    def _brake(self, stamp, meas, reason, cache=True, stale=False):
        a, b = (0.0, 0.0) if meas is None else self._brake_command(meas)
        self._count_brake(stale)
        self._publish_command(stamp, a, b, meas, True, cache)
        self._warn(warning_key(reason), f'braking: {reason}')

    def _count_brake(self, stale=False):
        """Count one braking command (``stale``: on own odometry gone stale).

        Before the first step a brake is the start-up wait; stale ones after the last step
        are the end of the input (the simulator or robot driver stopped). Neither is a
        controller in trouble (analysis/verdict leaves both out of the braking share).
        """
        self.brakes += 1
        self._stale_tail = self._stale_tail + 1 if stale else 0
        if not self.steps:
            self.waiting_brakes += 1

    def _stepped(self, meas):
        """Count one controller step taken with own measurement ``meas`` (now trusted)."""
        if self._cpu0 is None:
            self._cpu0 = time.process_time()
        self._trusted = meas
        self.steps += 1
        self._stale_tail = 0

    # --- parameters ------------------------------------------------------------------------
    def _check_parameters(self, params):
        """Return {name: value} of the changes ``params`` ask for; ParameterError if invalid."""
        out = {}
        for p in params:
            name, value = p.name, p.value
            if name == 'odom_timeout':
                out[name] = ranged(name, finite(name, value, 0.0))
            elif name in LIMIT_PARAMETERS:
                out[name] = limit(name, value)
            elif name != 'use_sim_time':     # refused before (refuse_clock_change)
                self._check_parameter(name, value, out)
        return self._checked(out)

    def _check_parameter(self, name, value, out):
        """Check one node-specific run-time change into ``out``; ParameterError if invalid."""

    def _checked(self, out):
        """Check the changes together (a subclass: gains' relations); return them."""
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
        except ParameterError:   # cannot happen: validated before
            return
        if 'odom_timeout' in changes:
            self._odom_timeout_ns = int(changes['odom_timeout'] * 1e9)
        self._out.set_limits(**{k: v for k, v in changes.items() if k in LIMIT_PARAMETERS})
        self._apply(changes)
        if changes:
            self.get_logger().info('parameters changed: ' + ', '.join(p.name for p in params))

    def _apply(self, changes):
        """Apply the node-specific checked changes."""

    # --- exit report -----------------------------------------------------------------------
    def _published(self, namespace):
        """Return [(topic, messages published)] beyond the command output's."""
        return []

    def exit_report(self):
        """Return this node's exit figures (see formation_control.ros.exit_report for the keys)."""
        report = {'node': self.get_fully_qualified_name(), 'role': self.ROLE,
                  'steps': self.steps, 'braking_commands': self.brakes,
                  'braking_before_first_step': self.waiting_brakes,
                  'braking_after_odometry_ended': self._stale_tail if self.steps else 0,
                  'coasting_commands': self.coasts,
                  'odometry_refused': self.refused}
        if self._cpu0 is not None and self.steps > 1:
            report['cpu_per_step_us'] = (time.process_time() - self._cpu0) / (self.steps - 1) * 1e6
        ns = self.get_namespace().rstrip('/')
        report['published'] = dict(self._out.counts(ns) + self._published(ns))
        return report

    def _summary_text(self, r):
        return (f'{r["steps"]} controller steps, {r["braking_commands"]} braking commands, '
                f'{r.get("coasting_commands", 0)} coasting commands, '
                f'{r["odometry_refused"]} odometry messages refused')

    def summary(self, report=None):
        """Return the exit log line: the exit report in words."""
        r = self.exit_report() if report is None else report
        text = self._summary_text(r)
        if 'cpu_per_step_us' in r:
            text += f', {r["cpu_per_step_us"]:.0f} µs process CPU per step'
        text += self._summary_timing(r)
        return text + '; published: ' + ', '.join(f'{t} {n}' for t, n in r['published'].items())

    def _summary_timing(self, r):
        return ''
