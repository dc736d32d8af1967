"""What a real robot base does to protect itself, for one simulated robot (pure Python).

A ``BaseGuard`` wraps a ``UnicycleRobot`` with the base's own rules, which hold whatever its
controller sends:

* commands are clipped to the base's limits (``limits.RobotLimits``: |a| ≤ a_max,
  |β| ≤ β_max; kinematic: |v| ≤ v_max, |ω| ≤ ω_max);
* the motors cannot exceed their top speeds: after each step the planar speed is at most
  v_max and |ω| at most ω_max;
* an acceleration command is a setpoint for the next control period or so: it is held for
  ``cmd_hold`` after it arrived (a few periods), then the base coasts (zero acceleration:
  it keeps its velocity) until ``cmd_timeout``, then it brakes, a = −k v, β = −k ω
  (k = ``brake_gain``) recomputed every integration step. A catch-up after a stall thus never
  integrates one sample of a chattering law (±150 rad/s² at 100 Hz) for the whole stall:
  held for 0.19 s it turned the robot by 1 rad (measured, doc/realtime_safety.md);
* a state that is non-finite or absurd (``RobotLimits.state_problem``) is a fault of that
  robot: it is stopped where it last was sane and stays stopped for the rest of the run.

In the paper's lockstep runs none of these engages (limits.py), so ``step`` is the
robot's own ``step`` bit for bit.
"""

import math

from formation_control.core.limits import RobotLimits


class BaseGuard:
    """One robot's base protection; ``fault`` is None or why the robot was stopped."""

    __slots__ = ('robot', 'limits', 'brake_gain', 'kinematic', 'fault', 'fault_time',
                 'clipped_commands', 'speed_clips', '_sane')

    def __init__(self, robot, limits=None, brake_gain=2.0):
        self.robot = robot
        self.limits = limits if limits is not None else RobotLimits()
        self.brake_gain = float(brake_gain)
        self.kinematic = robot.model == 'kinematic'
        self.reset()

    def reset(self):
        """Forget a fault and the counts (the robot is back at its initial state)."""
        self.fault = None
        self.fault_time = None
        self.clipped_commands = 0
        self.speed_clips = 0
        self._sane = self.robot.state

    def command(self, u0, u1):
        """Clip a command, (a, β) or (v, ω) for the kinematic model, to the base's limits."""
        if self.kinematic:
            c0, c1 = self.limits.clamp_velocity(u0, u1)
            clipped = (c0, c1) != (u0, u1)
        else:
            c0, c1, clipped = self.limits.clamp_command(u0, u1)
        if clipped:
            self.clipped_commands += 1
        return c0, c1

    def brake(self):
        """Return the base's braking command for its current state."""
        if self.kinematic:
            return 0.0, 0.0
        x, y, th, vx, vy, w = self.robot.state
        k = self.brake_gain
        return self.command(-k * (vx * math.cos(th) + vy * math.sin(th)), -k * w)

    def step(self, cmd, t0, duration, substeps):
        """Integrate ``cmd`` over [t0, t0 + duration]; return the fault it caused or None."""
        if self.fault is not None:
            return None
        self.robot.step(cmd, t0, duration, substeps)
        return self._check(t0 + duration)

    def catch_up(self, cmd, t0, duration, hold, step, coast=None):
        """Integrate ``duration`` s: ``cmd`` for ``hold`` s, coasting until ``coast`` s, braking.

        ``hold`` and ``coast`` count from t0 (coast None: no coasting, brake after ``hold``);
        ``step`` (s) is the RK4 step; braking is recomputed at each one. Kinematic robots
        keep their velocity command while coasting. Returns the fault it caused or None.
        """
        if self.fault is not None:
            return None
        hold = max(0.0, min(duration, hold))
        coast = hold if coast is None else max(hold, min(duration, coast))
        t = t0
        coasting = cmd if self.kinematic else (0.0, 0.0)
        for command, until in ((cmd, hold), (coasting, coast)):
            span = until - (t - t0)
            if span > 0.0:
                problem = self.step(command, t, span, max(1, int(round(span / step))))
                if problem is not None:
                    return problem
                t = t0 + until
        hold = coast
        rest = duration - hold
        while rest > 1e-12:
            h = min(step, rest)
            problem = self.step(self.brake(), t, h, 1)
            if problem is not None:
                return problem
            t += h
            rest -= h
        return None

    def _check(self, t):
        state, clipped = self.limits.clamp_state(self.robot.state)
        if clipped:
            self.speed_clips += 1
            self.robot.state = state
        problem = self.limits.state_problem(state)
        if problem is None:
            self._sane = state
            return None
        x, y, th = self._sane[0], self._sane[1], self._sane[2]
        self.robot.state = (x, y, th, 0.0, 0.0, 0.0)
        self.fault = problem
        self.fault_time = t
        return problem
