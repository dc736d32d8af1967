"""A robot's physical limits and the plausibility checks of the numbers that enter a node.

One place for the follower, the leader and the simulator (pure Python, no rclpy).

Defaults, and how they follow from the robot's capabilities (doc/realtime_safety.md):

* top speed ``v_max`` = 2 m/s, a small fast robot (the paper's runs peak at 0.92 m/s);
* ``accel_time`` = 0.1 s, the time the base takes to reach ``v_max`` from rest, gives the
  acceleration limit a_max = v_max / accel_time = 20 m/s²;
* the reference point sits ``r`` = robot_radius ahead of the axle; its lateral speed is r ω
  and its lateral acceleration r β. A base that moves it as briskly sideways as forwards has
  ω_max = v_max / r (40 rad/s at r = 0.05 m; the paper's lockstep runs peak at 5.5 rad/s,
  realtime re-convergence after a restart at 10-15 rad/s) and β_max = a_max / r
  (400 rad/s²);
* ``body_radius`` = 0.03 m, a 60 mm round robot: the paper's tightest formation (l_d = 0.13 m
  between reference points) keeps centres 0.08-0.1 m apart. Two robots closer than the sum
  of their body radii have collided. It is not ``robot_radius``, the reference-point offset.

The paper scenario's lockstep runs peak at |a| = 13 m/s² and |β| = 214 rad/s² (all six laws,
``formation_control.formation.closed_loop``), inside these limits, so they run as before.
"""

import math
from typing import Tuple

DEFAULT_V_MAX = 2.0          # m/s
DEFAULT_ACCEL_TIME = 0.1     # s from rest to v_max at full acceleration
DEFAULT_BODY_RADIUS = 0.03   # m
DEFAULT_ROBOT_RADIUS = 0.05  # m, the reference-point offset r
DEFAULT_OMEGA_MAX = DEFAULT_V_MAX / DEFAULT_ROBOT_RADIUS     # rad/s
# |x|, |y| beyond this (m) is no place a robot of a formation can be: an absurd measurement
WORLD_BOUND = 1.0e4
# a measured speed beyond this multiple of the top speed is absurd (disturbances and slip may
# push a robot past its motors' top speed, not by this much)
SPEED_FACTOR = 3.0
# a stamp this far ahead of the receiving node's clock (s) is refused (forged or misconfigured)
MAX_STAMP_AHEAD = 1.0
# an internal value of a law beyond this is out of range (its state has diverged)
INTERNAL_BOUND = 1.0e6


def accel_limits(v_max=DEFAULT_V_MAX, accel_time=DEFAULT_ACCEL_TIME,
                 robot_radius=DEFAULT_ROBOT_RADIUS):
    """Return the default (a_max, β_max) of a robot: (v_max / accel_time, a_max / r).

    Args:
        v_max: top speed (m/s).
        accel_time: time from rest to v_max at full acceleration (s).
        robot_radius: reference-point offset r (m).

    Returns:
        (a_max in m/s², β_max in rad/s²).
    """
    a_max = v_max / accel_time
    return a_max, a_max / robot_radius


DEFAULT_A_MAX, DEFAULT_BETA_MAX = accel_limits()
# A law's own limits default to this multiple of the base's: finite (a diverging law is cut
# off), but above what the base can do, which clips at 1x. At 1x the law's anti-wind-up
# (the DIT surface restarts on every clipped step) engaged during stalls and, with the
# simulator frozen 0.15 s every second, kicked robot2 to 0.64 m / 2.6 rad; with the law's
# limit above the base's, 62 mm / 0.11 rad (doc/realtime_safety.md).
CONTROLLER_LIMIT_FACTOR = 4.0
DEFAULT_CONTROLLER_LIMITS = (CONTROLLER_LIMIT_FACTOR * DEFAULT_A_MAX,
                             CONTROLLER_LIMIT_FACTOR * DEFAULT_BETA_MAX)


class RobotLimits:
    """What a robot's base can do: speeds (m/s, rad/s), accelerations (m/s², rad/s²), body (m)."""

    __slots__ = ('v_max', 'omega_max', 'a_max', 'beta_max', 'body_radius')

    def __init__(self, v_max=DEFAULT_V_MAX, omega_max=DEFAULT_OMEGA_MAX, a_max=DEFAULT_A_MAX,
                 beta_max=DEFAULT_BETA_MAX, body_radius=DEFAULT_BODY_RADIUS):
        self.v_max = float(v_max)
        self.omega_max = float(omega_max)
        self.a_max = float(a_max)
        self.beta_max = float(beta_max)
        self.body_radius = float(body_radius)

    def clamp_command(self, a, b):
        """Return (a, β) clipped to ±a_max, ±β_max and whether it was clipped."""
        ca = a if -self.a_max <= a <= self.a_max else math.copysign(self.a_max, a)
        cb = b if -self.beta_max <= b <= self.beta_max else math.copysign(self.beta_max, b)
        return ca, cb, (ca != a or cb != b)

    def clamp_velocity(self, v, omega):
        """Return (v, ω) clipped to the kinematic model's top speeds (its commands)."""
        return (max(-self.v_max, min(self.v_max, v)),
                max(-self.omega_max, min(self.omega_max, omega)))

    def clamp_state(self, state):
        """Return (state, clipped): the planar speed at most v_max, |ω| at most ω_max.

        ``state`` = (x, y, θ, ẋ, ẏ, ω): the motors cannot turn faster than their top speed.
        """
        x, y, th, vx, vy, w = state
        speed = math.hypot(vx, vy)
        clipped = False
        if speed > self.v_max:
            k = self.v_max / speed
            vx, vy = vx * k, vy * k
            clipped = True
        if not -self.omega_max <= w <= self.omega_max:
            w = math.copysign(self.omega_max, w)
            clipped = True
        return (x, y, th, vx, vy, w), clipped

    def state_problem(self, state):
        """Return why ``state`` (x, y, θ, ẋ, ẏ, ω) is no state of this robot, or None."""
        if not all(math.isfinite(v) for v in state):
            return f'non-finite state {tuple(state)}'
        x, y, _, vx, vy, w = state
        return position_problem(x, y) or self.speed_problem(math.hypot(vx, vy), w)

    def speed_problem(self, speed, omega):
        """Return why |speed| (m/s) or |ω| (rad/s) is absurd for this robot, or None."""
        if not abs(speed) <= SPEED_FACTOR * self.v_max:
            return (f'speed {speed:.4g} m/s beyond {SPEED_FACTOR:g} x v_max = '
                    f'{SPEED_FACTOR * self.v_max:g} m/s')
        if not abs(omega) <= SPEED_FACTOR * self.omega_max:
            return (f'yaw rate {omega:.4g} rad/s beyond {SPEED_FACTOR:g} x omega_max = '
                    f'{SPEED_FACTOR * self.omega_max:g} rad/s')
        return None


def position_problem(x, y):
    """Return why the position (m) is absurd (non-finite or beyond WORLD_BOUND), or None."""
    if not (abs(x) <= WORLD_BOUND and abs(y) <= WORLD_BOUND):
        return f'position ({x:.4g}, {y:.4g}) m beyond ±{WORLD_BOUND:g} m'
    return None


def measurement_problem(meas, limits):
    """Return why a RobotMeasurement is implausible for a robot with ``limits``, or None."""
    if not meas.is_finite():
        return 'non-finite odometry'
    problem = position_problem(meas.x, meas.y)
    if problem is None:
        problem = limits.speed_problem(math.hypot(meas.v, meas.v_lat), meas.omega)
    return None if problem is None else f'implausible odometry: {problem}'


def internals_problem(values):
    """Return why a law's internal values (a flat iterable of floats) are unusable, or None."""
    for v in values:
        if not abs(v) <= INTERNAL_BOUND:
            return f'internal value {v:.4g} beyond ±{INTERNAL_BOUND:g}'
    return None


def stamp_problem(stamp_ns, now_ns, ahead=MAX_STAMP_AHEAD):
    """Return why a stamp (ns) that far ahead of the clock ``now_ns`` is refused, or None."""
    if stamp_ns - now_ns > ahead * 1e9:
        return (f'stamp {stamp_ns / 1e9:.9g} s is {(stamp_ns - now_ns) / 1e9:.4g} s ahead of '
                f'this node\'s clock (more than {ahead:g} s): refused')
    return None


# k (1/s) of the braking command (a, β) = (−k v, −k ω): a robot stops in about 1/k s
BRAKE_GAIN = 2.0


def brake_command(v: float, omega: float, gain: float = BRAKE_GAIN,
                  limits_a: float = math.inf, limits_b: float = math.inf) -> Tuple[float, float]:
    """Return the braking command (a, β) = (−k v, −k ω) clipped to ±limits; 0 if non-finite.

    Every braking node uses it (the follower through Follower.brake, the leader directly).
    It opposes the velocity, so it decelerates the robot and never speeds it up.

    Args:
        v: measured forward speed (m/s).
        omega: measured yaw rate ω (rad/s).
        gain: braking gain k (1/s).
        limits_a: linear acceleration limit a_max (m/s²).
        limits_b: angular acceleration limit β_max (rad/s²).

    Returns:
        (a in m/s², β in rad/s²); a component whose velocity is not finite is 0.
    """
    a = -gain * v if math.isfinite(v) else 0.0
    b = -gain * omega if math.isfinite(omega) else 0.0
    return max(-limits_a, min(limits_a, a)), max(-limits_b, min(limits_b, b))


# The ranges a real robot's settings can have: name -> (low, high, unit). Low is exclusive
# where a zero makes no sense (a period, a distance to keep), inclusive otherwise; both the
# scenario (before anything starts) and the nodes (at start and at run time) check them.
RANGES = {
    'desired_l': (0.0, 100.0, 'm'),           # a formation spans metres, not kilometres
    'odom_timeout': (0.0, 60.0, 's'),
    'transition_time': (0.0, 3600.0, 's'),
    'control_period': (1e-4, 1.0, 's'),       # 10 kHz to 1 Hz
    'integration_step': (1e-5, 1.0, 's'),
    'duration': (0.0, 1e6, 's'),              # 11.6 days
    'robot_radius': (0.0, 1.0, 'm'),
    'body_radius': (0.0, 5.0, 'm'),
    'v_max': (0.0, 100.0, 'm/s'),
    'omega_max': (0.0, 1000.0, 'rad/s'),
    'a_max': (0.0, 1000.0, 'm/s^2'),
    'beta_max': (0.0, 1e5, 'rad/s^2'),
    'accel_time': (1e-3, 60.0, 's'),
    'slip_damping': (0.0, 1e3, '1/s'),        # 0: eq. (2)'s frictionless slip
    'l_min': (0.0, 10.0, 'm'),
    'cmd_timeout': (1e-3, 60.0, 's'),
    'step_timeout': (1e-3, 3600.0, 's'),
}
# substeps of RK4 per control period beyond this stall the simulator (integration_step 1e-9)
MAX_SUBSTEPS = 1000
SEED_RANGE = (-(2 ** 63), 2 ** 63 - 1)      # a ROS integer parameter


def range_problem(name, value, inclusive_low=False):
    """Return why ``value`` is outside RANGES[name] (one line), or None."""
    lo, hi, unit = RANGES[name]
    ok_low = value >= lo if inclusive_low else value > lo
    if not (ok_low and value <= hi):
        bracket = '[' if inclusive_low else '('
        return f'must be in {bracket}{lo:g}, {hi:g}] {unit}, got {value!r}'
    return None
