"""The ``unicycle_sim`` node: N unicycle robots stepped in lockstep with their controllers.

A thin rclpy wrapper around ``formation_control.plants.unicycle``: the robots are built from ROS
parameters exactly as ``formation_control.formation.closed_loop.build_robot`` builds them from a
scenario, and in lockstep mode they are stepped with the very call the offline loop makes,
``robot.step(command, n * period_ns / 1e9, period_ns / 1e9, substeps)``, so a lockstep run
reproduces the offline closed loop bit for bit.

Topics (robot names come from the ``robots`` parameter):

* sub ``/<robot>/cmd_accel`` (geometry_msgs/AccelStamped, dynamic model): a = accel.linear.x,
  β = accel.angular.z, header.stamp = the stamp of the odometry it answers;
* sub ``/<robot>/cmd_vel`` (kinematic model; geometry_msgs/TwistStamped, or plain Twist):
  v = linear.x, ω = angular.z; a TwistStamped's header.stamp names the step it answers, as
  for cmd_accel. Each robot's ``command_interface`` (accel | twist_stamped | twist) picks its
  model and topic; empty: accel for the dynamic ``model``, twist for the kinematic one.
  ``velocity_lag`` (s) gives the kinematic robots a first-order velocity lag (0: ideal);
* pub ``/<robot>/odom`` (nav_msgs/Odometry): the fields of ``unicycle.odom_fields``;
* pub ``/clock`` (rosgraph_msgs/Clock, lockstep mode) and ``/unicycle_sim/min_distance``
  (std_msgs/Float64, running minimum distance between robot centres, 1 Hz and at exit);
* services ``/unicycle_sim/start`` and ``/unicycle_sim/reset`` (std_srvs/Trigger).

Time modes:

* ``lockstep``: step n publishes /clock = t_n and every robot's odometry stamped t_n, then waits
  for a command stamped exactly t_n from every controlled robot; the step runs inside the
  callback of the last awaited command. After ``step_timeout`` wall seconds without all answers
  the same odometry is published again (a missed step), up to ``max_resends`` times; then the
  robots that did not answer hold their last command and the step runs anyway.
* ``realtime``: a wall-clock timer at ``control_period`` integrates over the elapsed wall time;
  commands apply on arrival (zero-order hold), odometry is stamped with the wall clock, and a
  robot without commands for ``cmd_timeout`` brakes (a = -2 v, β = -2 ω; kinematic: stops).

Bad parameters stop the node before it starts: one error line naming the parameter, exit code 2.
"""

import math
import sys
import time

from geometry_msgs.msg import AccelStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from formation_control.core import limits
from formation_control.ros import runtime
from formation_control.ros.qos import STATE_QOS
from formation_control.plants.base_guard import BaseGuard
from formation_control.plants.unicycle import Disturbance, draw_fluctuation, UnicycleRobot
from sim_nodes.sim_messages import CLOCK_FIELDS, RawTemplate, SimRobot, parse_accel, parse_twist
from sim_nodes.sim_parameters import MAX_CATCH_UP, SimulatorParameters
from formation_control.core.interfaces import NS_PER_S

NODE_NAME = 'unicycle_sim'


class SimulatorNode(SimulatorParameters, Node):
    """Simulate N unicycle robots; lockstep (sim owns time) or realtime (wall clock)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        runtime.configure(self, self._configure)

    # --- construction -----------------------------------------------------------------------
    def _configure(self):
        self._read_parameters()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._build_robots()
        self._setup_interfaces()
        self._log_configuration()

    def _build_robots(self):
        """Build every UnicycleRobot exactly as closed_loop.build_robot does."""
        self.robots = []
        for name in self.robot_names:
            p = self.robot_params[name]
            fluct = p['fluctuation']
            if not fluct:
                fluct = draw_fluctuation(self.seed, name, self.fluctuation_range)
            x, y, th = p['pose']
            interface = p['command_interface'] or \
                ('accel' if self.model == 'dynamic' else 'twist')
            model = 'dynamic' if interface == 'accel' else 'kinematic'
            robot = UnicycleRobot(x, y, th, v=p['velocity'][0], omega=p['velocity'][1],
                                  fluctuation=fluct,
                                  disturbance=Disturbance(p['disturbance_amplitude'],
                                                          p['disturbance_frequency'],
                                                          p['disturbance_phase'],
                                                          p['disturbance_offset']),
                                  slip=self.slip, model=model,
                                  velocity_lag=self.velocity_lag, slip_damping=self.slip_damping)
            # Kinematic robots keep their initial velocity until commanded; dynamic ones coast.
            initial_cmd = (float(p['velocity'][0]), float(p['velocity'][1])) \
                if model == 'kinematic' else (0.0, 0.0)
            self.robots.append(self._guarded(
                SimRobot(name, robot, bool(p['controlled']), p['odom_subscribers'], initial_cmd,
                         self.world_frame, interface), p))
        self.controlled = [r for r in self.robots if r.controlled]

    @staticmethod
    def _guarded(sim, p):
        """Give ``sim`` its base (plants.base_guard) with the robot's limits ``p``."""
        sim.guard = BaseGuard(sim.robot, limits.RobotLimits(
            p['v_max'], p['omega_max'], p['a_max'], p['beta_max'], p['body_radius']))
        return sim

    def _setup_interfaces(self):
        qos = STATE_QOS
        lockstep = self.mode == 'lockstep'
        for r in self.robots:
            r.pub = self.create_publisher(Odometry, f'/{r.name}/odom', qos)
            if r.interface == 'accel':
                cb = self._accel_callback_lockstep if lockstep else self._accel_callback_realtime
                r.sub = self.create_subscription(AccelStamped, f'/{r.name}/cmd_accel',
                                                 self._bind(cb, r), qos, raw=True)
            elif r.interface == 'twist_stamped':
                cb = self._stamped_twist_lockstep if lockstep else self._stamped_twist_realtime
                r.sub = self.create_subscription(TwistStamped, f'/{r.name}/cmd_vel',
                                                 self._bind(cb, r), qos, raw=True)
            else:
                cb = self._twist_callback_lockstep if lockstep else self._twist_callback_realtime
                r.sub = self.create_subscription(Twist, f'/{r.name}/cmd_vel',
                                                 self._bind(cb, r), qos)
        self._clock_pub = self.create_publisher(ClockMsg, '/clock', qos) if lockstep else None
        clock = RawTemplate(ClockMsg(), CLOCK_FIELDS)
        self._clock_buf = clock.buffer
        (self._pack_sec, self._off_sec), (self._pack_nanosec, self._off_nanosec) = \
            clock.packers
        self._own_clock = self._take_over_clock() if lockstep else None
        self._min_pub = self.create_publisher(Float64, '~/min_distance', qos)
        self._min_msg = Float64()
        self.create_service(Trigger, '~/start', self._start_service)
        self.create_service(Trigger, '~/reset', self._reset_service)
        # Run state.
        self.running = False
        self.finished = False
        self.n = 0                  # lockstep: index of the step being awaited
        self.t_ns = 0               # lockstep: its stamp (ns)
        self.t0 = 0.0               # lockstep: its time t_n = n * period_ns / 1e9 (s)
        self.sim_time = 0.0         # realtime: integrated time (s)
        self.pending = 0            # lockstep: controlled robots still to answer step n
        self.resends = 0
        self.published_at = 0.0
        self.missed_steps = 0
        self.total_resends = 0         # odometry re-publications of the whole run
        self.ignored_commands = 0
        self.rejected_commands = 0
        self.clock_published = 0
        self.min_distance_published = 0
        self.steps_done = 0
        self.stalls = 0             # realtime: ticks more than 5 periods late
        self.faults = []            # (robot, t, why): robots stopped for a non-finite state
        self.wall_start = None
        self.wall_end = None
        self.cpu_start = self.cpu_end = None
        self.min_distance = math.inf
        self._update_min_distance()
        # Timers run on the steady clock: with use_sim_time the node's clock is our own /clock.
        if self.autostart:
            self._autostart_timer = self.create_timer(0.05, self._check_autostart,
                                                      clock=self._steady)
        else:
            self._autostart_timer = None
        self.create_timer(1.0, self._publish_min_distance_running, clock=self._steady)
        if lockstep:
            check = min(0.1, self.step_timeout / 5.0)
            self.create_timer(check, self._check_step_timeout, clock=self._steady)
            if not self.controlled:   # nobody to wait for: pace the steps at real time
                self.create_timer(self.period, self._free_step, clock=self._steady)
        else:
            self.last_tick = 0.0
            self.create_timer(self.period, self._realtime_tick, clock=self._steady)

    def _take_over_clock(self):
        """Set our own ROS clock directly instead of through our own /clock (use_sim_time).

        With use_sim_time the node's TimeSource subscribes to /clock, i.e. to this node's own
        publications: a DDS delivery and a callback per step (about 15 % of a step's CPU).
        The simulator is the time source, so it drops that subscription and sets its clock
        when it publishes /clock. Returns the clock, or None if nothing needs doing.
        """
        source = getattr(self, '_time_source', None)
        subscription = getattr(source, '_clock_sub', None)
        if subscription is None:
            return None
        self.destroy_subscription(subscription)
        source._clock_sub = None
        return self.get_clock()

    @staticmethod
    def _bind(callback, robot):
        return lambda msg: callback(robot, msg)

    def _log_configuration(self):
        steps = 'no end' if self.total_steps is None else \
            f'{self.duration:g} s = {self.total_steps} steps'
        names = ', '.join(r.name + ('' if r.controlled else ' (uncontrolled)')
                          for r in self.robots)
        self.get_logger().info(
            f'{self.mode}, {self.model} model: {len(self.robots)} robots ({names}), period '
            f'{self.control_period:g} s, {self.substeps} RK4 substeps, {steps}; '
            + ('waiting for controllers' if self.autostart else 'waiting for ~/start'))

    # --- starting ---------------------------------------------------------------------------
    def _unmatched(self):
        """Return the endpoints not matched yet, as readable lines ([] when ready to start).

        The counts are the writers' own matches (not the graph), so that the first odometry
        reaches every subscriber: a reader the graph shows may not be matched by the writer
        yet, and a sample published before that match is lost for it (seen under load: the
        first odometry of 7 robots missing from the bag).
        """
        lines = []
        for r in self.robots:
            need = r.odom_subscribers or (1 if r.controlled else 0)
            have = r.pub.get_subscription_count()
            if have < need:
                lines.append(f'/{r.name}/odom: {have} of {need} subscriptions matched')
            if r.controlled and r.sub.get_publisher_count() == 0:
                lines.append(f'{r.sub.topic_name}: no publisher matched')
        if self._clock_pub is not None:
            have = self._clock_pub.get_subscription_count()
            if have < self.clock_subscribers:
                lines.append(f'/clock: {have} of {self.clock_subscribers} subscriptions matched')
        return lines

    def _check_autostart(self):
        if self.running or self.finished:
            self._cancel_autostart()
        elif not self._unmatched():
            self.start()

    def _cancel_autostart(self):
        if self._autostart_timer is not None:
            self._autostart_timer.cancel()
            self.destroy_timer(self._autostart_timer)
            self._autostart_timer = None

    def start(self):
        """Start stepping: publish step 0 (lockstep) or start the wall-clock integration."""
        if self.running or self.finished:
            return False
        self._cancel_autostart()
        self.running = True
        now = time.monotonic()
        self.wall_start = now
        self.cpu_start = time.process_time()
        self.get_logger().info('starting')
        if self.mode == 'lockstep':
            self._publish_step()
            if self.total_steps == 0:
                self._finish()
        else:
            self.last_tick = now
            for r in self.robots:
                r.last_cmd_wall = now
            self._publish_realtime()
        return True

    def _start_service(self, request, response):
        if self.running:
            response.success, response.message = True, 'already running'
        elif self.finished:
            response.success, response.message = False, 'the run has finished'
        else:
            unmatched = self._unmatched()
            if unmatched:
                response.success = False
                response.message = 'waiting for ' + '; '.join(unmatched)
            else:
                self.start()
                response.success, response.message = True, 'started'
        return response

    # --- lockstep ---------------------------------------------------------------------------
    def _publish_step(self):
        """Publish /clock and every odometry for step n and await the commands."""
        sec, nanosec = self._publish_clock(self.t_ns)
        for r in self.robots:
            r.fill(sec, nanosec)
            r.publish()
        self.pending = len(self.controlled)
        self.resends = 0
        self.published_at = time.monotonic()

    def _publish_clock(self, t_ns):
        """Publish /clock = t_ns (and set our own ROS clock); return (sec, nanosec)."""
        sec, nanosec = divmod(t_ns, NS_PER_S)
        buf = self._clock_buf
        self._pack_sec(buf, self._off_sec, sec)
        self._pack_nanosec(buf, self._off_nanosec, nanosec)
        self._clock_pub.publish(bytes(buf))
        self.clock_published += 1
        if self._own_clock is not None:
            self._own_clock.set_ros_time_override(Time(nanoseconds=t_ns,
                                                       clock_type=ClockType.ROS_TIME))
        return sec, nanosec

    def _advance(self):
        """Complete step n (robots not stepped yet hold their command) and publish step n + 1.

        A controlled robot is stepped as soon as its command arrives (robots are independent,
        so the result is the same), which keeps the integration off the critical path: here
        only the robots still due are integrated before /clock and the odometry go out.
        """
        t0 = self.t0
        t_ns = self.t_ns
        period = self.period
        substeps = self.substeps
        for r in self.robots:
            if r.answered_ns != t_ns or not r.controlled:
                self._step(r, r.cmd, t0, period, substeps)
        self.n += 1
        self.steps_done += 1
        self.t_ns = self.n * self.period_ns
        self.t0 = self.n * self.period_ns / 1e9
        self._publish_step()
        self._update_min_distance()
        if self.total_steps is not None and self.n >= self.total_steps:
            self._finish()

    def _finish(self):
        self.running = False
        self.finished = True
        self.wall_end = time.monotonic()
        self.cpu_end = time.process_time()
        self.get_logger().info(f'run complete: {self._summary()}')

    def _accel_callback_lockstep(self, r, data):
        stamp_ns, a, b = parse_accel(data)
        if not r.controlled:
            self._accept_zoh(r, a, b)
        elif stamp_ns == self.t_ns and self.running:
            if r.answered_ns != stamp_ns:     # else a re-sent answer to re-sent odometry
                self._answer(r, a, b)
        elif self.running:
            self.ignored_commands += 1

    def _stamped_twist_lockstep(self, r, data):
        stamp_ns, v, w, frame = parse_twist(data)
        if not self._frame_ok(r, frame):
            v = w = math.nan         # refused like a non-finite command: hold the last one
        self._command_lockstep(r, stamp_ns, v, w)

    def _frame_ok(self, r, frame):
        """Return whether a TwistStamped frame_id is the robot's base frame (or empty)."""
        if frame in ('', f'{r.name}/base_link'):
            return True
        self.get_logger().warning(f'{r.name}: cmd_vel frame_id {frame!r} is not '
                                  f"'{r.name}/base_link'", throttle_duration_sec=2.0)
        return False

    def _command_lockstep(self, r, stamp_ns, u0, u1):
        """Lockstep: take a stamped command; the stamp must name the awaited step."""
        if not r.controlled:
            self._accept_zoh(r, u0, u1)
        elif stamp_ns == self.t_ns and self.running:
            if r.answered_ns != stamp_ns:     # else a re-sent answer to re-sent odometry
                self._answer(r, u0, u1)
        elif self.running:
            self.ignored_commands += 1

    def _twist_callback_lockstep(self, r, msg):
        if not r.controlled:
            self._accept_zoh(r, msg.linear.x, msg.angular.z)
        # A Twist has no stamp: the first one after step n was published answers step n.
        elif self.running and r.answered_ns != self.t_ns:
            self._answer(r, msg.linear.x, msg.angular.z)

    def _answer(self, r, u0, u1):
        """Take robot r's command for the current step, step r, and complete the step."""
        r.answered_ns = self.t_ns
        if math.isfinite(u0) and math.isfinite(u1):
            r.cmd = r.guard.command(u0, u1)
        else:
            self._reject(r, u0, u1)
        self._step(r, r.cmd, self.t0, self.period, self.substeps)
        self.pending -= 1
        if self.pending == 0:
            self._advance()

    def _step(self, r, cmd, t0, duration, substeps):
        problem = r.guard.step(cmd, t0, duration, substeps)
        if problem is not None:
            self._fault(r, problem)

    def _fault(self, r, problem):
        """Robot r's state went non-finite or absurd: it was stopped; say so, once."""
        self.faults.append((r.name, r.guard.fault_time, problem))
        self.get_logger().error(f'robot fault: {r.name} at t = {r.guard.fault_time:.3f} s: '
                                f'{problem}; the robot is stopped for the rest of the run')

    def _accept_zoh(self, r, u0, u1):
        if math.isfinite(u0) and math.isfinite(u1):
            r.cmd = r.guard.command(u0, u1)
            r.last_cmd_wall = time.monotonic()
        else:
            self._reject(r, u0, u1)

    def _reject(self, r, u0, u1):
        self.rejected_commands += 1
        self.get_logger().warning(
            f'{r.name}: ignoring non-finite command ({u0}, {u1}); holding {r.cmd}',
            throttle_duration_sec=2.0)

    def _check_step_timeout(self):
        if not self.running or self.mode != 'lockstep' or not self.controlled:
            return
        now = time.monotonic()
        if now - self.published_at < self.step_timeout:
            return
        self.missed_steps += 1
        self.resends += 1
        self.total_resends += 1
        missing = ', '.join(r.name for r in self.controlled if r.answered_ns != self.t_ns)
        t = self.t_ns / 1e9
        if self.resends <= self.max_resends:
            self.get_logger().warning(
                f't = {t:.9g} s: no command from {missing} within {self.step_timeout:g} s; '
                f'publishing the odometry again ({self.resends}/{self.max_resends})')
            for r in self.robots:
                r.publish()
            self.published_at = now
        else:
            self.get_logger().warning(f't = {t:.9g} s: {missing} still silent; holding the '
                                      f'last command and stepping')
            self._advance()

    def _free_step(self):
        if self.running:
            self._advance()

    # --- realtime ---------------------------------------------------------------------------
    def _accel_callback_realtime(self, r, data):
        _, a, b = parse_accel(data)
        self._accept_zoh(r, a, b)

    def _stamped_twist_realtime(self, r, data):
        _, v, w, frame = parse_twist(data)
        if not self._frame_ok(r, frame):
            v = w = math.nan
        self._accept_zoh(r, v, w)

    def _twist_callback_realtime(self, r, msg):
        self._accept_zoh(r, msg.linear.x, msg.angular.z)

    def _realtime_tick(self):
        if not self.running:
            return
        now = time.monotonic()
        dt = now - self.last_tick
        if dt <= 0.0:
            return
        self.last_tick = now
        if dt > MAX_CATCH_UP:
            self.get_logger().warning(f'the simulation stalled {dt:.3f} s; integrating '
                                      f'{MAX_CATCH_UP:g} s only', throttle_duration_sec=5.0)
            dt = MAX_CATCH_UP
        elif dt > 5.0 * self.period:
            self.stalls += 1
            self.get_logger().warning(
                f'the simulation fell {dt:.3f} s behind; catching up with each command held '
                f'for {self._hold():g} s after it arrived, coasting until cmd_timeout = '
                f'{self.cmd_timeout:g} s, then braking', throttle_duration_sec=5.0)
        if self.total_steps is not None:
            dt = min(dt, self.duration - self.sim_time)
        # what a real base does: a command is held until its timeout, then the base brakes
        start = now - dt
        held = self._hold()
        for r in self.robots:
            hold = r.last_cmd_wall + held - start
            coast = r.last_cmd_wall + self.cmd_timeout - start
            problem = r.guard.catch_up(r.cmd, self.sim_time, dt, hold, self.integration_step,
                                       coast)
            if problem is not None:
                self._fault(r, problem)
        self.sim_time += dt
        self.steps_done += 1
        self._update_min_distance()
        self._publish_realtime()
        if self.total_steps is not None and self.sim_time >= self.duration - 1e-12:
            self._finish()

    def _hold(self):
        """Return how long (s) a command is applied after it arrived (cmd_hold, or 3 T)."""
        return min(self.cmd_hold or 3.0 * self.period, self.cmd_timeout)

    def _publish_realtime(self):
        sec, nanosec = divmod(self.get_clock().now().nanoseconds, NS_PER_S)
        for r in self.robots:
            r.fill(sec, nanosec)
            r.publish()

    # --- reset, distance, summary -----------------------------------------------------------
    def _reset_service(self, request, response):
        for r in self.robots:
            r.robot.reset()
            r.guard.reset()
            r.cmd = r.initial_cmd
        if self.mode == 'lockstep' and self.running:
            # Time keeps running: the reset state is published as a new step (not integrated),
            # so controllers see it with a fresh stamp; answers to the old stamp are stale.
            self.n += 1
            self.t_ns = self.n * self.period_ns
            self.t0 = self.n * self.period_ns / 1e9
            self._publish_step()
            if self.total_steps is not None and self.n >= self.total_steps:
                self._finish()
        elif self.mode == 'lockstep' and self.finished:
            sec, nanosec = divmod(self.t_ns, NS_PER_S)
            for r in self.robots:
                r.fill(sec, nanosec)
                r.publish()
        elif self.running:
            self._publish_realtime()
        self._update_min_distance()
        response.success = True
        response.message = f'{len(self.robots)} robots back at their initial state'
        self.get_logger().info('reset: ' + response.message)
        return response

    def _update_min_distance(self):
        robots = self.robots
        best = self.min_distance
        for i in range(len(robots) - 1):
            si = robots[i].robot.state
            for j in range(i + 1, len(robots)):
                sj = robots[j].robot.state
                dist = math.hypot(si[0] - sj[0], si[1] - sj[1])
                if dist < best:
                    best = dist
        self.min_distance = best

    def _publish_min_distance_running(self):
        # from the start on: before it nobody (the recorder) need be listening, and
        # every message published is one a recorder of the run must hold
        if self.running or self.finished:
            self._publish_min_distance()

    def _publish_min_distance(self):
        self._min_msg.data = self.min_distance
        self._min_pub.publish(self._min_msg)
        self.min_distance_published += 1

    def _summary(self):
        if self.mode == 'lockstep':
            sim_time = self.n * self.period_ns / 1e9
        else:
            sim_time = self.sim_time
        text = (f'{self.steps_done} steps done (t = {sim_time:.9g} s), '
                f'{self.missed_steps} missed steps, min distance {self.min_distance:.6g} m')
        if self.mode == 'lockstep':
            text += (f', {self.ignored_commands} commands with a stale stamp ignored, '
                     f'{self.rejected_commands} non-finite commands rejected')
        clipped = sum(r.guard.clipped_commands for r in self.robots)
        speed = sum(r.guard.speed_clips for r in self.robots)
        text += (f', {clipped} commands clipped to the base limits, {speed} steps at top speed'
                 f', {self.stalls} stalls, {len(self.faults)} robot faults')
        for name, t, why in self.faults:
            text += f' [{name} at t = {t:.3f} s: {why}]'
        if self.wall_start is not None:
            wall = (self.wall_end or time.monotonic()) - self.wall_start
            if wall > 0.0:
                text += f', real-time factor {sim_time / wall:.3g}'
            cpu = (self.cpu_end or time.process_time()) - self.cpu_start
            if self.steps_done:
                text += f', {cpu / self.steps_done * 1e6:.0f} µs CPU per step'
        return text

    # --- hooks of formation_control.ros.runtime.run ----------------------------------------
    def finish(self):
        """Publish the final minimum distance (the runtime then reports and flushes)."""
        if rclpy.ok(context=self.context):
            self._publish_min_distance()

    def summary(self, report):
        """Return the exit log line: the run's summary and what was published."""
        return (f'{self._summary()}; published: '
                + ', '.join(f'{t} {n}' for t, n in report['published'].items()))

    def exit_report(self):
        """Return the simulator's exit figures (see formation_control.ros.exit_report)."""
        counts = {f'/{r.name}/odom': r.published for r in self.robots}
        if self._clock_pub is not None:
            counts['/clock'] = self.clock_published
        counts[self._min_pub.topic_name] = self.min_distance_published
        report = {'node': self.get_fully_qualified_name(), 'role': 'simulator',
                  'mode': self.mode, 'steps': self.steps_done,
                  'missed_steps': self.missed_steps, 'resends': self.total_resends,
                  'min_distance_m': self.min_distance, 'published': counts,
                  'stalls': self.stalls,
                  'clipped_commands': sum(r.guard.clipped_commands for r in self.robots),
                  'speed_clips': sum(r.guard.speed_clips for r in self.robots),
                  'robot_faults': [{'robot': name, 't': t, 'reason': why}
                                   for name, t, why in self.faults]}
        if self.steps_done and self.wall_start is not None:
            cpu = (self.cpu_end or time.process_time()) - self.cpu_start
            report['cpu_per_step_us'] = cpu / self.steps_done * 1e6
        return report


def main(args=None):
    """Run the unicycle_sim node until SIGINT/SIGTERM; return the exit code."""
    return runtime.run([SimulatorNode], args, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
