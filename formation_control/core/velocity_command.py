"""Velocity commands from an acceleration law (pure core: no rclpy).

A differential-drive base takes velocity commands (v, ω) (``cmd_vel``), while the formation
laws compute accelerations u = (a, β). ``VelocityIntegrator`` turns one into the other at the
control period T, the way a base's own controller would integrate a commanded acceleration:

    a'   = clip(a, ±a_max),            β'   = clip(β, ±β_max),
    v_n  = clip(v_{n−1} + a' T, ±v_max),  ω_n = clip(ω_{n−1} + β' T, ±ω_max).

The clip is applied to the stored state, so there is no integrator wind-up: after a stretch
at v_max a decelerating a lowers v on the very next step. The integrator starts from the
measured twist (v_{−1} = clip(v_meas), ω_{−1} = clip(ω_meas)) and re-synchronises to it after a
braking command or when more than ``resync_gap`` seconds pass between two steps (an input
gap: the state it holds no longer describes the robot).

Braking ramps (v, ω) to zero within the acceleration limits: at the first braking step the
ramp rates are fixed to r_v = min(a_max, k |v|), r_ω = min(β_max, k |ω|) (k = ``brake_gain``,
1/s, so a ramp takes 1/k s unless a limit makes it longer), then every braking step moves v
and ω towards zero by at most r T.

``accel`` holds the acceleration actually integrated by the last step (a', β' or the braking
ramp), which the nodes publish on ``cmd_accel`` for the recorder and the analysis.
"""

import math

COMMAND_INTERFACES = ('accel', 'twist_stamped', 'twist')
VELOCITY_INTERFACES = ('twist_stamped', 'twist')
# an input gap longer than this many control periods re-synchronises the integrator
RESYNC_PERIODS = 10


def _clip(value, limit):
    return -limit if value < -limit else limit if value > limit else value


def _finite_or_zero(value):
    return value if math.isfinite(value) else 0.0


class VelocityIntegrator:
    """Integrate (a, β) into limited (v, ω) commands at the control period (module docstring).

    Args:
        period: control period T (s), > 0.
        v_max, omega_max: velocity limits (m/s, rad/s), > 0, inf allowed.
        a_max, beta_max: acceleration limits (m/s², rad/s²), > 0, inf allowed.
        resync_gap: a step more than this many seconds after the previous one starts again
            from the measured twist (default: RESYNC_PERIODS control periods).
        brake_gain: k of the braking ramp (1/s): a ramp from v takes 1/k s within the limits.
    """

    def __init__(self, period, v_max=math.inf, omega_max=math.inf, a_max=math.inf,
                 beta_max=math.inf, resync_gap=None, brake_gain=2.0):
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f'period must be finite and > 0, got {period!r}')
        for name, value in (('v_max', v_max), ('omega_max', omega_max), ('a_max', a_max),
                            ('beta_max', beta_max)):
            if not value > 0.0:
                raise ValueError(f'{name} must be > 0 (inf allowed), got {value!r}')
        self.period = float(period)
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        self.a_max, self.beta_max = float(a_max), float(beta_max)
        self.resync_gap = RESYNC_PERIODS * self.period if resync_gap is None \
            else float(resync_gap)
        self.brake_gain = float(brake_gain)
        self.v = 0.0
        self.omega = 0.0
        self.accel = (0.0, 0.0)
        self.synced = False        # False: the next step starts from the measured twist
        self.resyncs = 0           # times the state was taken from the measurement
        self._t = None             # time of the last step (s)
        self._ramp = None          # braking: (r_v, r_ω), fixed at the first braking step

    def reset(self):
        """Forget the state: the next step starts from the measured twist."""
        self.synced = False
        self._t = None
        self._ramp = None

    def _sync(self, v_meas, omega_meas, t):
        last = self._t
        self._t = t
        if self.synced and last is not None and 0.0 < t - last <= self.resync_gap:
            return
        self.v = _clip(_finite_or_zero(v_meas), self.v_max)
        self.omega = _clip(_finite_or_zero(omega_meas), self.omega_max)
        self.synced = True
        self.resyncs += 1

    def step(self, a, beta, v_meas, omega_meas, t):
        """Return the command (v, ω) for the law's (a, β) at time t (s).

        Args:
            a, beta: the law's accelerations (m/s², rad/s²).
            v_meas, omega_meas: the measured forward speed and yaw rate (m/s, rad/s), used
                when the integrator (re)starts.
            t: the time of the state the command answers (s).
        """
        if self._ramp is not None:     # the end of a braking: start again from the robot
            self._ramp = None
            self.synced = False
        self._sync(v_meas, omega_meas, t)
        a = _clip(a, self.a_max)
        beta = _clip(beta, self.beta_max)
        self.accel = (a, beta)
        self.v = _clip(self.v + a * self.period, self.v_max)
        self.omega = _clip(self.omega + beta * self.period, self.omega_max)
        return self.v, self.omega

    def brake(self, v_meas, omega_meas, t):
        """Return the braking command (v, ω) at time t: a ramp to zero (module docstring)."""
        if self._ramp is None:
            self._sync(v_meas, omega_meas, t)
            k = self.brake_gain
            self._ramp = (min(self.a_max, k * abs(self.v)),
                          min(self.beta_max, k * abs(self.omega)))
        else:
            self._t = t
        r_v, r_w = self._ramp
        dv = min(abs(self.v), r_v * self.period)
        dw = min(abs(self.omega), r_w * self.period)
        dv = -dv if self.v > 0.0 else dv
        dw = -dw if self.omega > 0.0 else dw
        self.v += dv
        self.omega += dw
        self.accel = (dv / self.period, dw / self.period)
        return self.v, self.omega


def check_interface(value, name='command_interface'):
    """Return ``value`` if it is a known command interface; ValueError naming ``name``."""
    if value not in COMMAND_INTERFACES:
        raise ValueError(f'{name}: must be one of {", ".join(COMMAND_INTERFACES)}, '
                         f'got {value!r}')
    return value
