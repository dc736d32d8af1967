"""The controller interface shared by every formation law, and parameter validation.

A controller maps the measured formation state of one leader–follower pair and the reference
(l_d, ψ_d and their first two derivatives) to the follower's acceleration command
u = (a, β) (m/s², rad/s²). Every law here is written in the output space: it chooses a
virtual input v (the wanted ÿ) and applies u = G(l, γ)⁻¹ v (doc/derivation.md §6). Internals
(errors, sliding variables s, disturbance estimate d̂) stay on the object for logging.

Parameters are plain Python values; ``spec`` lists each one's default and kind so nodes can
declare ROS parameters from it and scenarios can be checked before anything starts.
"""

import abc
import math

from formation_control.core.geometry import TWO_PI, wrap_angle


class ParameterError(ValueError):
    """A parameter value was refused; ``name`` is the parameter, ``reason`` says why."""

    def __init__(self, name, reason):
        super().__init__(f'{name}: {reason}')
        self.name = name
        self.reason = reason


# Parameter kinds: 'pair' (two floats, per channel l, ψ), 'float', 'odd_pair' (two odd
# positive integers), 'bool'.
def _check_number(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(name, f'must be a number, got {value!r}')
    if not math.isfinite(value):
        raise ParameterError(name, f'must be finite, got {value!r}')
    return float(value)


def check_value(name, kind, value, minimum=None):
    """Validate one parameter value of ``kind``; return it normalised or raise ParameterError."""
    if kind == 'bool':
        if not isinstance(value, bool):
            raise ParameterError(name, f'must be true or false, got {value!r}')
        return value
    if kind == 'float':
        v = _check_number(name, value)
        if minimum is not None and not v > minimum:
            raise ParameterError(name, f'must be > {minimum:g}, got {v:g}')
        return v
    if isinstance(value, (int, float)) and not isinstance(value, bool) and kind == 'pair':
        value = (value, value)
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ParameterError(name, f'must be a pair [l-channel, psi-channel], got {value!r}')
    if kind == 'pair':
        out = tuple(_check_number(name, v) for v in value)
        if minimum is not None and not all(v > minimum for v in out):
            raise ParameterError(name, f'both entries must be > {minimum:g}, got {list(out)}')
        return out
    if kind == 'odd_pair':
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int) and not (
                    isinstance(v, float) and v.is_integer()):
                raise ParameterError(name, f'must be integers, got {list(value)}')
        out = tuple(int(v) for v in value)
        if not all(v > 0 and v % 2 == 1 for v in out):
            raise ParameterError(name, f'must be odd positive integers, got {list(out)}')
        return out
    raise ValueError(f'unknown parameter kind {kind!r}')


class ContinuousAngle:
    """An angle tracked continuously from its wrapped samples (doc/bearing_wrap.md).

    Fed the wrapped error e_w,n ∈ (−π, π] once per control step, it returns
    e_n = e_w,n + 2π k_n, where the turn count k changes by ∓1 whenever consecutive wrapped
    samples differ by more than π (a wrap, not a motion: at the control period that would
    need |ė| > π / T). So e_n is continuous through ±π, and equals e_w,n bit for bit until the
    first wrap (k = 0).
    """

    __slots__ = ('_last', 'turns')

    def __init__(self):
        self._last = None
        self.turns = 0

    def update(self, wrapped):
        """Return the continuous angle (rad) for the next wrapped sample ``wrapped`` (rad)."""
        last = self._last
        if last is not None:
            jump = wrapped - last
            if jump > math.pi:
                self.turns -= 1
            elif jump < -math.pi:
                self.turns += 1
        self._last = wrapped
        return wrapped + TWO_PI * self.turns if self.turns else wrapped


def sign(x):
    """Return -1, 0 or 1 as x is negative, zero or positive (so the sign of 0 is 0)."""
    return (x > 0.0) - (x < 0.0)


def sig(x, a):
    """Return the signed power sig^a(x) = |x|^a sign(x), the real odd root for a = p/q."""
    return math.copysign(abs(x) ** a, x) if x != 0.0 else 0.0


class FormationController(abc.ABC):
    """Base class: parameters, reference handling, G⁻¹ and input saturation.

    Subclasses set ``spec`` = {name: (kind, default, minimum)} and implement ``_virtual_input``
    (returning v = (v1, v2), the commanded ÿ) and ``_reset_state``.

    Input limits ``a_max`` (m/s²) and ``beta_max`` (rad/s²) clip u after G⁻¹; every clipped
    step is counted in ``saturation_count``. Laws with an integral state protect it against
    wind-up on a clipped step (each law says how), and observers are told the clipped input
    that the robot really got.
    """

    name = 'base'
    spec = {}
    uses_observer = False

    def __init__(self, period, r, params=None, a_max=math.inf, beta_max=math.inf):
        self.period = check_value('control_period', 'float', period, minimum=0.0)
        self.r = check_value('robot_radius', 'float', r, minimum=0.0)
        self.a_max = self._check_limit('a_max', a_max)
        self.beta_max = self._check_limit('beta_max', beta_max)
        self.params = self.validate(params or {})
        self._configure()
        self.saturation_count = 0
        self.dt = self.period
        self.reset()

    @staticmethod
    def _check_limit(name, value):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0.0:
            raise ParameterError(name, f'must be a positive number or inf, got {value!r}')
        return float(value)

    @classmethod
    def defaults(cls):
        """Return {name: default} for this law."""
        return {name: default for name, (_, default, _) in cls.spec.items()}

    @classmethod
    def validate(cls, params):
        """Return the full, normalised parameter dict or raise ParameterError."""
        out = {}
        for key in params:
            if key not in cls.spec:
                raise ParameterError(key, f'unknown parameter of controller {cls.name!r} '
                                          f'(known: {", ".join(sorted(cls.spec))})')
        for name, (kind, default, minimum) in cls.spec.items():
            out[name] = check_value(name, kind, params.get(name, default), minimum)
        cls._check_relations(out)
        return out

    @classmethod
    def _check_relations(cls, p):
        """Check constraints between parameters (override)."""

    def set_params(self, changes):
        """Change parameters at run time; all or nothing (ParameterError keeps the old ones)."""
        merged = dict(self.params)
        merged.update(changes)
        self.params = self.validate(merged)
        self._configure()

    def _configure(self):
        """Derive the constants the step uses from ``self.params`` (override)."""

    def reset(self):
        """Forget all internal state (integrators, observer): the next step is a first step."""
        self.e = (0.0, 0.0)
        self.s = (0.0, 0.0)
        self.dhat = (0.0, 0.0)
        self.v = (0.0, 0.0)
        self._bearing = ContinuousAngle()
        self._reset_state()

    def _reset_state(self):
        """Reset the subclass's state (override)."""

    def bearing_error(self, psi, psi_d):
        """Return the bearing error e0_ψ = ψ − ψ_d (rad), continuous through ±π.

        wrap(ψ − ψ_d) unwrapped step to step (ContinuousAngle), so the law's states
        (integrals, sliding variables) never see the 2π jump of the wrapped error; call it once
        per control step.
        """
        return self._bearing.update(wrap_angle(psi - psi_d))

    def errors(self, fs, ref):
        """Return e0 = y − y_d (ψ part continuous, ``bearing_error``) and ė0 = ẏ − ẏ_d."""
        return (fs.l - ref[0], self.bearing_error(fs.psi, ref[1]),
                fs.l_dot - ref[2], fs.psi_dot - ref[3])

    def step(self, fs, ref, dt=None):
        """Return the saturated command u = (a, β) for formation state ``fs``.

        ``ref`` = (l_d, ψ_d, l̇_d, ψ̇_d, l̈_d, ψ̈_d). ``dt`` (s) is the time since the previous
        step's measurement, which the discrete-time parts (integrals, observer) integrate
        over; None means the nominal period (lockstep, offline). Internals are updated as a
        side effect.
        """
        self.dt = self.period if dt is None else dt
        v1, v2 = self._virtual_input(fs, ref)
        self.v = (v1, v2)
        a, b = fs.apply_inverse(v1, v2)
        a_max, b_max = self.a_max, self.beta_max
        saturated = a > a_max or a < -a_max or b > b_max or b < -b_max
        if saturated:
            self.saturation_count += 1
            a = max(-a_max, min(a_max, a))
            b = max(-b_max, min(b_max, b))
        self._applied(fs, a, b, saturated)
        return a, b

    @abc.abstractmethod
    def _virtual_input(self, fs, ref):
        """Return the virtual input v = (v1, v2), the commanded ÿ."""

    def _applied(self, fs, a, b, saturated):
        """Tell the law which (clipped) input was applied and whether it was clipped."""

    def internals(self):
        """Return the quantities worth logging as a flat dict of floats."""
        return {'e_l': self.e[0], 'e_psi': self.e[1], 's_l': self.s[0], 's_psi': self.s[1],
                'dhat_l': self.dhat[0], 'dhat_psi': self.dhat[1]}
