"""follower_controller: one follower's formation controller as a ROS 2 node.

A thin wrapper around ``formation_control.core.follower.Follower``: it reads its own odometry
(``odom``) and its leader's (``/<leader>/odom``), calls ``Follower.command`` and publishes the
acceleration command on ``cmd_accel`` and the controller's internals on ``formation/measured``,
``formation/desired``, ``formation/error``, ``formation/sliding`` and
``formation/disturbance_estimate`` (geometry_msgs/Vector3Stamped, x = l channel, y = ψ
channel), every message stamped with the odometry stamp it was computed from. With
``command_interface`` twist_stamped / twist it also drives a velocity-commanded base on
``cmd_vel`` (formation_control.ros.command_output).

Time modes (parameter ``mode``):

* ``lockstep``: the controller steps exactly once per stamp, as soon as it holds its own and
  its leader's odometry with that stamp (t = stamp_ns / 1e9). A repeated stamp re-publishes
  the cached command; an older stamp, a wrong frame_id or missing leader odometry gives a
  braking command for that stamp (the controller is not stepped).
* ``realtime``: the controller steps when its measurements arrive. A new own stamp that has
  earned a step (rate limit below) steps at once if the leader's odometry with the same stamp
  is held (one simulator stamps all robots alike), else when that arrives, else half a period
  later with the newest leader sample (another source's stamps never match). Rate limit: each
  own stamp adds its advance over the previous one to a credit capped at 1.5 T; a step needs
  and spends T, so a flood steps at most once per T on average and never twice on one stamp.
  A watchdog timer at ``control_period`` brakes (``Follower.brake``, a throttled warning) on
  odometry older than ``odom_timeout``, non-finite, with a stamp going backwards or a wrong
  frame_id, and re-sends the last command when no step came for 1.5 control periods.

Parameters: doc/follower_controller.md. Bad parameters at start: one
error line naming the parameter, exit code 2.
"""

from array import array
import math
import sys
import time

from rcl_interfaces.msg import ParameterType
from rclpy.validate_topic_name import validate_topic_name

from formation_control.controllers import CONTROLLERS, make_controller, ParameterError
from formation_control.core import limits
from formation_control.core.follower import Follower
from formation_control.core.geometry import RobotMeasurement
from formation_control.ros import conversions, odometry, qos, runtime
from formation_control.ros.command_output import declare_command_parameters
from formation_control.ros.parameters import (declare, declare_gains, finite, gain_value, INF,
                                              pair_names, ranged)
from formation_control.ros.robot_node import RobotNode

NODE_NAME = 'follower_controller'
FORMATION_TOPICS = ('measured', 'desired', 'error', 'sliding', 'disturbance_estimate')
SATURATION_TOPIC = 'formation/saturation'
# lockstep: a stamp of ours re-sent this many times without the leader's odometry → brake
MAX_WAIT_REPEATS = 2
# realtime: histogram of the control timer's periods, 0.1 ms bins up to 1 s (exit log p50/p99)
PERIOD_BIN_NS = 100_000
PERIOD_BINS = 10_000
# realtime: the step credit (stamp time) is capped at this many control periods: bursts of
# odometry give at most one extra step, and a stamp jitter of up to half a period costs none
CREDIT_PERIODS = 1.5


def _weighted_percentiles(pairs, fractions):
    """Return the values at ``fractions`` of sorted (value, count) pairs (NaN when empty)."""
    total = sum(count for _, count in pairs)
    out = []
    for fraction in fractions:
        seen = 0
        for value, count in pairs:
            seen += count
            if seen >= fraction * total:
                out.append(value)
                break
        else:
            out.append(math.nan)
    return out


def period_percentiles(histogram, fractions, bin_ns=PERIOD_BIN_NS):
    """Return the periods (s) at ``fractions`` of a histogram of periods (bin centres)."""
    return _weighted_percentiles([((index + 0.5) * bin_ns / 1e9, count)
                                  for index, count in enumerate(histogram) if count], fractions)


def error_percentiles(histogram, period_ns, fractions, bin_ns=PERIOD_BIN_NS):
    """Return the period errors |Δt − T| (s) at ``fractions`` of a histogram of periods."""
    return _weighted_percentiles(sorted((abs((index + 0.5) * bin_ns - period_ns) / 1e9, count)
                                        for index, count in enumerate(histogram) if count),
                                 fractions)


class FollowerNode(RobotNode):
    """The follower_controller node (module docstring)."""

    NODE_NAME = NODE_NAME
    ROLE = 'follower'

    # --- set-up ----------------------------------------------------------------------------
    def _configure(self):
        d = declare
        robot = self.get_namespace().strip('/')
        self.robot = robot
        leader = d(self, 'leader', '', 'name of the leader robot: its odometry is '
                   '/<leader>/odom', read_only=True)
        leader = leader.strip('/')
        if not leader:
            raise ParameterError('leader', 'must name the leader robot (e.g. robot1), got ""')
        if leader == robot:
            raise ParameterError('leader', f'a robot cannot follow itself ({leader!r})')
        leader_topic = f'/{leader}/odom'
        try:
            validate_topic_name(leader_topic)
        except Exception as exc:  # noqa: B902 - rclpy raises its own exception types
            # rclpy's text goes on with the name and a caret on more lines: keep one line
            why = str(exc).splitlines()[0].rstrip(':')
            raise ParameterError('leader', f'{leader!r} is not a valid robot name ({why})') \
                from None
        self.leader = leader
        l_d = d(self, 'desired_l', 0.5, 'desired distance l_d from the leader (m), > 0',
                lo=0.0, hi=INF, check=lambda v: finite('desired_l', v, 0.0))
        psi_d = d(self, 'desired_psi', math.pi / 2, 'desired bearing psi_d from the leader '
                  'heading (rad)')
        finite('desired_l', l_d, 0.0)
        finite('desired_psi', psi_d)
        kind = d(self, 'controller', 'dit_smc_ndob',
                 f'formation law, one of: {", ".join(CONTROLLERS)}', read_only=True)
        if kind not in CONTROLLERS:
            raise ParameterError('controller', f'unknown controller {kind!r} '
                                               f'(known: {", ".join(CONTROLLERS)})')
        self._spec = CONTROLLERS[kind].spec
        self.PAIR_PARAMETERS = pair_names(CONTROLLERS[kind])
        gains = declare_gains(self, CONTROLLERS[kind])
        clock_from_odom = self._declare_common()
        mode = self.mode
        radius = d(self, 'robot_radius', 0.05, 'reference-point offset r (m)',
                   read_only=True, lo=0.0, hi=INF,
                   check=lambda v: finite('robot_radius', v, 0.0))
        a_max = self._declare_limit('a_max', limits.DEFAULT_CONTROLLER_LIMITS[0], 'the law\'s '
                                    'acceleration limit (m/s^2, > 0; default 4 x the base\'s, '
                                    'doc/realtime_safety.md)')
        beta_max = self._declare_limit('beta_max', limits.DEFAULT_CONTROLLER_LIMITS[1], 'the '
                                       'law\'s angular acceleration limit (rad/s^2, > 0; '
                                       'default 4 x the base\'s)')
        interface, v_max, omega_max = declare_command_parameters(self)
        l_min = d(self, 'l_min', 0.02, 'brake when l falls below this (m)', lo=0.0,
                  hi=INF, check=lambda v: finite('l_min', v, 0.0, strict=False))
        ranged('desired_l', l_d)
        l_min = ranged('l_min', finite('l_min', l_min, 0.0, strict=False),
                       inclusive_low=True)
        try:
            controller = make_controller(kind, self.period_ns / 1e9, radius, gains,
                                         a_max=a_max, beta_max=beta_max)
        except ParameterError as exc:
            name = f'gains.{exc.name}' if exc.name in self._spec else exc.name
            raise ParameterError(name, exc.reason) from None
        transition = d(self, 'transition_time', 3.0, 'duration of the minimum-jerk move of '
                       'the reference to a new desired (l, psi) (s), > 0', lo=0.0, hi=INF,
                       check=lambda v: finite('transition_time', v, 0.0))
        transition = finite('transition_time', transition, 0.0)
        ranged('transition_time', transition)
        schedule = self._declare_schedule()
        self.follower = Follower(controller, (l_d, psi_d), l_min=l_min,
                                 transition_time=transition, schedule=schedule)

        # --- state
        self._setup_robot(interface, v_max, omega_max, controller.a_max, controller.beta_max)
        self._own = None          # latest OdometrySample of this robot
        self._own_meas = None
        self._own_problem = None  # why the latest own odometry cannot be used (or None)
        self._own_repeats = 0
        self._lead = None
        self._lead_meas = None
        self._lead_problem = None
        self._lead_behind = None  # lockstep: newest leader odometry behind the last step
        self._own_raw = None      # realtime: newest own odometry bytes, parsed at the next tick
        self._lead_raw = None     # realtime: newest leader odometry bytes, likewise
        self._own_seen_ns = None  # realtime: newest own stamp the step gate has seen
        self._credit_ns = 0       # realtime: stamp time earned towards the next step
        self._pending_ns = None   # realtime: own stamp due a step, waiting for the leader's
        self.saturated = 0        # saturation messages published (= clipped controller steps)
        self._sat_seen = 0        # the controller's saturation_count at the last step
        self._lead_cmd_ns = None  # realtime: monotonic time of the leader's last command
        self._tick_ns = None      # realtime: monotonic time of the last timer tick
        self._periods = array('L', bytes(array('L').itemsize * (PERIOD_BINS + 1)))
        self._first_tick_ns = None
        # realtime: system time of the command minus its odometry stamp (same bins)
        self._latency = array('L', bytes(array('L').itemsize * (PERIOD_BINS + 1)))

        # --- interfaces
        self._vectors = [conversions.vector_writer('') for _ in FORMATION_TOPICS]
        from geometry_msgs.msg import AccelStamped, Vector3Stamped
        self._formation_pubs = [
            self.create_publisher(Vector3Stamped, f'formation/{name}', qos.STATE_QOS)
            for name in FORMATION_TOPICS]
        # one message per clipped controller step: x, y = 1 if a, β hit its limit, z = count
        self._sat_pub = self.create_publisher(Vector3Stamped, SATURATION_TOPIC, qos.STATE_QOS)
        self._sat_writer = conversions.vector_writer('')
        odom_qos = odometry.declare_odom_qos(self, mode)
        if mode == 'lockstep':
            own_cb, lead_cb = self._on_own_lockstep, self._on_leader_lockstep
        else:
            own_cb, lead_cb = self._keep_own_raw, self._keep_leader_raw
        self._own_sub = self._subscribe_odom('odom', own_cb, odom_qos)
        self._lead_sub = self._subscribe_odom(leader_topic, lead_cb, odom_qos)
        self._stamp_clock = self._attach_stamp_clock(clock_from_odom)
        self._timer = None
        self._lead_cmd_sub = None
        if mode == 'realtime':
            self._timer = self.create_timer(self.period_ns / 1e9, self._on_timer)
            # armed by an own stamp that waits for its leader's: then step without it
            self._deadline = self.create_timer(self.period_ns / 2e9, self._on_deadline)
            self._deadline.cancel()
            # the leader's commands tell whether its controller is alive: a robot whose
            # controller has died is not followed (see _on_timer)
            self._lead_cmd_sub = self.create_subscription(
                AccelStamped, f'/{leader}/cmd_accel', self._on_leader_command, qos.INPUT_QOS,
                raw=True)
        self._install_parameter_callbacks()
        self.get_logger().info(
            f'{kind} follower of {leader_topic} ({mode}, {interface}, '
            f'T = {self.period_ns / 1e9:g} s, '
            f'desired l = {l_d:g} m, psi = {psi_d:g} rad)')

    def _declare_schedule(self):
        """Declare schedule.t/l/psi (parallel arrays of formation changes); return them."""
        columns = {}
        for key, text in (('t', 'time of each formation change (s)'),
                          ('l', 'desired l of each change (m), > 0'),
                          ('psi', 'desired psi of each change (rad)')):
            value = declare(self, f'schedule.{key}', None, text, read_only=True,
                            ros_type=ParameterType.PARAMETER_DOUBLE_ARRAY)
            columns[key] = list(value or [])
        n = len(columns['t'])
        for key in ('l', 'psi'):
            if len(columns[key]) != n:
                raise ParameterError(f'schedule.{key}', f'needs one entry per schedule.t ({n}), '
                                                        f'got {len(columns[key])}')
        for t in columns['t']:
            finite('schedule.t', t, 0.0, strict=False)
        for l_d in columns['l']:
            finite('schedule.l', l_d, 0.0)
        for psi in columns['psi']:
            finite('schedule.psi', psi)
        return list(zip(columns['t'], columns['l'], columns['psi']))

    def exit_report(self):
        """Return this node's exit figures (see formation_control.ros.exit_report for the keys).

        ``published`` holds every topic with the number of messages this node published on
        it: what a recorder of the run must hold.
        """
        report = super().exit_report()
        report['saturated_steps'] = self.follower.controller.saturation_count
        ticks = sum(self._periods)
        if ticks:
            p50, p99, p100 = period_percentiles(self._periods, (0.5, 0.99, 1.0))
            report['period_s'] = {'p50': p50, 'p99': p99, 'max': p100, 'count': ticks}
            e50, e99, e100 = error_percentiles(self._periods, self.period_ns, (0.5, 0.99, 1.0))
            report['period_error_s'] = {'p50': e50, 'p99': e99, 'max': e100}
            report['timer_rate_hz'] = ticks * 1e9 / (self._tick_ns - self._first_tick_ns)
        measured = sum(self._latency)
        if measured:
            l50, l99 = period_percentiles(self._latency, (0.5, 0.99))
            report['latency_s'] = {'p50': l50, 'p99': l99, 'count': measured}
        return report

    def _published(self, namespace):
        return ([(f'{namespace}/formation/{name}', self.steps) for name in FORMATION_TOPICS]
                + [(f'{namespace}/{SATURATION_TOPIC}', self.saturated)])

    def _summary_text(self, r):
        return super()._summary_text(r) + f', {r["saturated_steps"]} saturated steps'

    def _summary_timing(self, r):
        text = ''
        if 'period_s' in r:
            p, e = r['period_s'], r['period_error_s']
            text += (f', control period p50 {p["p50"] * 1e3:.1f} ms, p99 {p["p99"] * 1e3:.1f} '
                     f'ms, max {p["max"] * 1e3:.1f} ms ({p["count"]} periods)')
            text += (f', period error p50 {e["p50"] * 1e3:.2f} ms, p99 {e["p99"] * 1e3:.2f} ms, '
                     f'max {e["max"] * 1e3:.1f} ms, timer rate {r["timer_rate_hz"]:.2f} Hz')
        if 'latency_s' in r:
            lat = r['latency_s']
            text += (f', odometry-to-command latency p50 {lat["p50"] * 1e3:.2f} ms, p99 '
                     f'{lat["p99"] * 1e3:.2f} ms ({lat["count"]} steps)')
        return text

    # --- helpers ---------------------------------------------------------------------------
    def _on_leader_command(self, data):
        self._lead_cmd_ns = time.monotonic_ns()

    def _brake_command(self, meas):
        return self.follower.brake(meas)

    def _step(self, stamp, dt=None):
        """Step the controller with the held pair (both usable) and publish everything.

        ``dt`` (s): the time since the previous step's odometry (realtime), None: nominal.
        """
        fol = self.follower
        own, lead = self._own_meas, self._lead_meas
        if own.is_finite() and lead.is_finite():   # (non-finite: Follower.command brakes)
            if self._refuse_implausible(stamp, own, lead):
                return
        a, b, problem = fol.command(self._lead_meas, self._own_meas, stamp / 1e9, dt)
        self._publish_command(stamp, a, b, self._own_meas, problem is not None)
        if problem is not None:
            self._count_brake()
            self._warn('cmd-' + problem.split()[0], f'braking: {problem}')
            return
        self._stepped(own)
        fs = fol.state
        ctrl = fol.controller
        # the reference the law tracked at t (idempotent for the t just stepped)
        ref = fol.reference(stamp / 1e9)
        values = ((fs.l, fs.psi), (ref[0], ref[1]), ctrl.e, ctrl.s, ctrl.dhat)
        for pub, writer, (x, y) in zip(self._formation_pubs, self._vectors, values):
            pub.publish(writer.data(stamp, x, y, 0.0))
        clipped = ctrl.saturation_count
        if clipped != self._sat_seen:
            self._sat_seen = clipped
            self.saturated += 1
            self._sat_pub.publish(self._sat_writer.data(
                stamp, float(not -ctrl.a_max < a < ctrl.a_max),
                float(not -ctrl.beta_max < b < ctrl.beta_max), float(clipped)))

    # --- lockstep ----------------------------------------------------------------------------
    def _on_own_lockstep(self, data):
        sample = self._read(data, 'own')
        if sample is None:
            return
        stamp = sample.stamp_ns
        if self._stamp_clock is not None:
            self._stamp_clock(stamp)
        # both robots' odometry agreeing (within a period, either arriving first) on a time
        # before our last step: that step's stamp was the odd one (forged or replayed from
        # the future); resume from the leader's newest message
        behind = self._lead_behind
        if self._forget_forged_step(stamp, behind is not None and
                                    abs(behind.stamp_ns - stamp) <= self.period_ns):
            self._own = None
            self._lead, self._lead_behind = behind, None
            self._lead_meas = RobotMeasurement.from_odom_fields(*behind.fields)
        done = self._done_ns
        if done is not None and stamp <= done:
            if stamp == done:
                self._republish()      # the simulator re-sent: same command, no new step
            else:
                self._brake(stamp, RobotMeasurement.from_odom_fields(*sample.fields),
                            f'odometry stamp {stamp} ns went backwards (last {done} ns)',
                            cache=False)
            return
        own = self._own
        self._own_repeats = self._own_repeats + 1 if own is not None and \
            own.stamp_ns == stamp else 0
        self._own = sample
        self._own_meas = RobotMeasurement.from_odom_fields(*sample.fields)
        self._try_step()

    def _on_leader_lockstep(self, data):
        sample = self._read(data, 'leader')
        if sample is None:
            return
        stamp = sample.stamp_ns
        done = self._done_ns
        if (done is not None and stamp <= done) or (
                self._lead is not None and stamp < self._lead.stamp_ns):
            if done is not None and stamp < done:
                self._lead_behind = sample
            if done is None or stamp < done:
                self._warn('back-leader', f'leader odometry stamp {stamp} ns went backwards: '
                                          'ignored')
            return
        self._lead = sample
        self._lead_meas = RobotMeasurement.from_odom_fields(*sample.fields)
        self._try_step()

    def _try_step(self):
        own, lead = self._own, self._lead
        if own is None:
            return
        stamp = own.stamp_ns
        if self._done_ns is not None and stamp <= self._done_ns:
            return
        if lead is not None and lead.stamp_ns == stamp:
            self._done_ns = stamp
            if not own.frame_ok:
                self._brake(stamp, self._own_meas, 'own odometry has the wrong frame_id')
            elif not lead.frame_ok:
                self._brake(stamp, self._own_meas, 'leader odometry has the wrong frame_id')
            else:
                self._step(stamp)
        elif (lead is not None and stamp - lead.stamp_ns > self._odom_timeout_ns) \
                or self._own_repeats >= MAX_WAIT_REPEATS:
            self._done_ns = stamp
            self._brake(stamp, self._own_meas, f'no odometry from /{self.leader}/odom for '
                                               f'stamp {stamp} ns')

    # --- realtime ----------------------------------------------------------------------------
    def _on_own_realtime(self, data):
        sample = self._read(data, 'own')
        if sample is None:
            return
        if self._own is not None and sample.stamp_ns < self._own.stamp_ns:
            self._own_problem = (f'own odometry stamp went backwards ({sample.stamp_ns} < '
                                 f'{self._own.stamp_ns} ns)')
            return
        self._own = sample
        self._own_meas = RobotMeasurement.from_odom_fields(*sample.fields)
        self._own_problem = None if sample.frame_ok else \
            f'own odometry frame_id {sample.frame_id!r} is not {self.world_frame!r}'

    def _on_leader_realtime(self, data):
        sample = self._read(data, 'leader')
        if sample is None:
            return
        if self._lead is not None and sample.stamp_ns < self._lead.stamp_ns:
            self._lead_problem = (f'leader odometry stamp went backwards ({sample.stamp_ns} < '
                                  f'{self._lead.stamp_ns} ns)')
            return
        self._lead = sample
        self._lead_meas = RobotMeasurement.from_odom_fields(*sample.fields)
        self._lead_problem = None if sample.frame_ok else \
            f'leader odometry frame_id {sample.frame_id!r} is not {self.world_frame!r}'

    # A flood costs a store and a stamp peek per message: the bytes are parsed once per
    # control step, the newest only, so surplus odometry cannot starve the timer (the
    # EventsExecutor runs events in arrival order; a callback slower than the arrival
    # interval delays the timer unboundedly).
    def _keep_own_raw(self, data):
        self._own_raw = data
        stamp = odometry.peek_stamp(data)
        seen = self._own_seen_ns
        if stamp is None or (seen is not None and stamp <= seen) or \
                limits.stamp_problem(stamp, self.get_clock().now().nanoseconds) is not None:
            return          # unreadable, repeated, backwards or from the future: the timer's
        period = self.period_ns
        self._credit_ns = period if seen is None else \
            min(self._credit_ns + stamp - seen, int(CREDIT_PERIODS * period))
        self._own_seen_ns = stamp
        if self._credit_ns < period:
            return
        first = self._pending_ns is None
        self._pending_ns = stamp
        lead = self._lead_raw
        lead_stamp = odometry.peek_stamp(lead) if lead is not None else \
            (None if self._lead is None else self._lead.stamp_ns)
        if lead_stamp == stamp:
            self._step_now()
        elif first:
            self._deadline.reset()

    def _keep_leader_raw(self, data):
        self._lead_raw = data
        if self._pending_ns is not None and odometry.peek_stamp(data) == self._pending_ns:
            self._step_now()

    def _on_deadline(self):
        self._deadline.cancel()
        if self._pending_ns is not None:
            self._step_now()

    def _step_now(self):
        """Step on the newest odometry now (the pending own stamp's time has come)."""
        self._deadline.cancel()
        self._pending_ns = None
        self._parse_newest()
        self._control(time.monotonic_ns(), event=True)

    def _parse_newest(self):
        own, lead = self._own_raw, self._lead_raw
        self._own_raw = self._lead_raw = None
        if own is not None:
            self._on_own_realtime(own)
        if lead is not None:
            self._on_leader_realtime(lead)

    def _on_timer(self):
        self._parse_newest()
        tick = time.monotonic_ns()
        if self._tick_ns is not None:
            self._periods[min((tick - self._tick_ns) // PERIOD_BIN_NS, PERIOD_BINS)] += 1
        else:
            self._first_tick_ns = tick
        self._tick_ns = tick
        self._control(tick, event=False)

    def _control(self, tick, event):
        """Step the controller on the held odometry if it is usable and new, else (timer) brake.

        ``event``: called for a measurement (step or nothing: braking is the watchdog's, so a
        flood of bad odometry cannot flood the commands); else by the watchdog timer.
        """
        own = self._own
        if own is None:
            if event:
                return
            if self._throttle('wait'):
                self.get_logger().info(f'waiting for odometry on {self._own_sub.topic_name}')
            return
        now = self.get_clock().now().nanoseconds
        if event and self._unusable(now, tick, own):
            return
        if self._brake_if_stale(now, own.stamp_ns, self._own_meas, 'own odometry',
                                self._own_sub.topic_name):
            return
        timeout = self._odom_timeout_ns
        lead_cmd = self._lead_cmd_ns
        if lead_cmd is not None and tick - lead_cmd > timeout:
            self._brake(own.stamp_ns, self._own_meas,
                        f'the leader /{self.leader} sent no command for '
                        f'{(tick - lead_cmd) / 1e9:.3f} s (its controller is not running)')
            return
        if self._own_problem is not None:
            self._brake(own.stamp_ns, self._own_meas, self._own_problem)
            return
        lead = self._lead
        if lead is None:
            self._brake(own.stamp_ns, self._own_meas, f'no odometry from /{self.leader}/odom')
            return
        if now - lead.stamp_ns > timeout:
            self._brake(own.stamp_ns, self._own_meas,
                        f'leader odometry is {(now - lead.stamp_ns) / 1e9:.3f} s old')
            return
        if self._lead_problem is not None:
            self._brake(own.stamp_ns, self._own_meas, self._lead_problem)
            return
        if not event and (self._pending_ns is not None or own.stamp_ns == self._done_ns or
                          own.stamp_ns <= (self._own_seen_ns or -1)):
            # a step is due on the leader's odometry or the deadline, or there is nothing
            # new the gate has not judged (only stamps it could not peek step on a tick)
            if self._pending_ns is None:
                self._coast_if_missed(tick)
            return
        if own.stamp_ns == self._done_ns:
            return
        previous = self._done_ns
        self._done_ns = own.stamp_ns
        # the discrete-time parts integrate over the time that really passed between the
        # measurements (the nominal period unless the machine stalled)
        dt = None
        if previous is not None and self.steps:
            elapsed = (own.stamp_ns - previous) / 1e9
            if 0.0 < elapsed <= self._odom_timeout_ns / 1e9:
                dt = elapsed
        self._step(own.stamp_ns, dt)
        if event:
            self._credit_ns -= self.period_ns
        # odometry stamp (the simulator's system time) to this command, on the system clock
        self._latency[min(max(0, time.time_ns() - own.stamp_ns) // PERIOD_BIN_NS,
                          PERIOD_BINS)] += 1

    def _unusable(self, now, tick, own):
        """Return True if the watchdog would brake on the held odometry now (no command)."""
        timeout = self._odom_timeout_ns
        lead, lead_cmd = self._lead, self._lead_cmd_ns
        return (now - own.stamp_ns > timeout or self._own_problem is not None or
                (lead_cmd is not None and tick - lead_cmd > timeout) or lead is None or
                now - lead.stamp_ns > timeout or self._lead_problem is not None)

    # --- parameters --------------------------------------------------------------------------
    def _check_parameter(self, name, value, out):
        if name.startswith('gains.'):
            key = name[len('gains.'):]
            if key not in self._spec:
                raise ParameterError(name, 'unknown gain of this controller')
            out.setdefault('gains', {})[key] = gain_value(self._spec[key][0], value)
        elif name == 'desired_l':
            out[name] = ranged(name, finite(name, value, 0.0))
        elif name == 'desired_psi':
            out[name] = finite(name, value)
        elif name == 'l_min':
            out[name] = ranged(name, finite(name, value, 0.0, strict=False),
                               inclusive_low=True)
        elif name == 'transition_time':
            out[name] = ranged(name, finite(name, value, 0.0))

    def _checked(self, out):
        if 'gains' in out:           # the relations between gains, with the unchanged ones
            ctrl = self.follower.controller
            merged = dict(ctrl.params)
            merged.update(out['gains'])
            try:
                ctrl.validate(merged)
            except ParameterError as exc:
                raise ParameterError(f'gains.{exc.name}', exc.reason) from None
        return out

    def _apply(self, changes):
        fol = self.follower
        ctrl = fol.controller
        if 'gains' in changes:
            ctrl.set_params(changes['gains'])
        if 'desired_l' in changes or 'desired_psi' in changes:
            fol.set_desired(changes.get('desired_l', fol.desired[0]),
                            changes.get('desired_psi', fol.desired[1]))
        if 'a_max' in changes:
            ctrl.a_max = changes['a_max']
        if 'beta_max' in changes:
            ctrl.beta_max = changes['beta_max']
        if 'l_min' in changes:
            fol.l_min = changes['l_min']
        if 'transition_time' in changes:
            fol.transition_time = changes['transition_time']


def _robots_argument(args):
    """Return the --robots names of the non-ROS arguments (None: one node, as usual)."""
    import argparse
    from rclpy.utilities import remove_ros_args
    try:
        argv = remove_ros_args(sys.argv if args is None else args)[1:]
    except Exception:  # noqa: B902 - invalid --ros-args: rclpy.init reports them (exit 2)
        return None
    parser = argparse.ArgumentParser(
        prog='follower_controller',
        description='Run the follower_controller node. With --robots, one process hosts the '
                    'followers /<robot>/follower_controller of several robots on one executor '
                    '(key their parameters /<robot>/follower_controller: or /**: in the '
                    'params files, and do not remap __ns).')
    parser.add_argument('--robots', nargs='+', metavar='ROBOT',
                        help='host the follower of each of these robots in this process')
    return parser.parse_args(argv).robots


def main(args=None):
    """Run the follower_controller node(s); exit code 2 on bad parameters."""
    robots = _robots_argument(args)
    if not robots:
        return runtime.run([FollowerNode], args, NODE_NAME)
    return runtime.run([lambda r=r: FollowerNode(namespace=r) for r in robots], args, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
