"""The ROS parameter layer of every node: declare, describe, validate, change at run time.

``declare`` declares one parameter with a descriptor (description, read-only, range) and
returns its value, coercing compatible types from a params file (``desired_l: 1``); every
refusal is a ``ParameterError(name, reason)`` naming the parameter. ``finite``, ``limit`` and
``ranged`` check a value (``ranged``: the physical ranges of formation_control.core.limits);
``declare_gains`` declares a controller's gains from its spec; ``coerce_parameters`` and
``refuse_clock_change`` are the set-parameters callbacks every node installs.
"""

import math

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.parameter import Parameter

from formation_control.controllers import ParameterError
from formation_control.controllers.base import check_value

INF = math.inf


def descriptor(description, *, read_only=False, lo=None, hi=None, integer=False,
               constraints=''):
    """Return a ParameterDescriptor; ``lo``/``hi`` give a (closed) numeric range."""
    d = ParameterDescriptor(description=description, read_only=read_only,
                            additional_constraints=constraints)
    if lo is not None or hi is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo if lo is not None else -2 ** 63),
                                            to_value=int(hi if hi is not None else 2 ** 63 - 1),
                                            step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo if lo is not None else -INF),
                to_value=float(hi if hi is not None else INF), step=0.0)]
    return d


def _number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def coerce_value(value, ros_type, pair=False):
    """Return ``value`` converted to ``ros_type`` when that is lossless, else unchanged.

    Integers are accepted for doubles (``desired_l: 1``), integer lists for double arrays and
    integral doubles for integer arrays (``p1: [9.0, 9.0]``); with ``pair`` (a controller
    gain [l channel, psi channel]) one number is both channels. Any other double array (a
    simulated robot's ``velocity``) must be given as a list.
    """
    if ros_type == ParameterType.PARAMETER_DOUBLE and _number(value):
        return float(value)
    if ros_type == ParameterType.PARAMETER_DOUBLE_ARRAY:
        if pair and _number(value):
            return [float(value), float(value)]
        if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
            items = list(value)
            if all(_number(v) for v in items):
                return [float(v) for v in items]
    if ros_type == ParameterType.PARAMETER_INTEGER_ARRAY and (
            isinstance(value, (list, tuple)) or hasattr(value, 'tolist')):
        items = list(value)
        if all(_number(v) and float(v).is_integer() for v in items):
            return [int(v) for v in items]
    return value


def _ros_type(value):
    return Parameter.Type.from_parameter_value(value).value


def declare(node, name, default, description, *, ros_type=None, check=None, pair=False,
            **desc):
    """Declare one parameter with a descriptor; return its value.

    A params-file value of a compatible type is coerced first (``coerce_value``; ``pair``:
    one number stands for both entries of this double pair). rclpy's
    refusals (type, range) are raised as ParameterError(name, reason); for a value out of
    range, ``check(value)`` (if given) raises the ParameterError with the precise reason.
    """
    want = ros_type if ros_type is not None else _ros_type(default)
    d = descriptor(description, integer=want == ParameterType.PARAMETER_INTEGER, **desc)
    overrides = getattr(node, '_parameter_overrides', None)
    if isinstance(overrides, dict) and name in overrides:
        given = overrides[name].value
        fixed = coerce_value(given, want, pair)
        if fixed is not given:
            overrides[name] = Parameter(name, value=fixed)
    try:
        if default is None:
            # No value (an empty list: rclpy cannot type one): dynamically typed and NOT_SET
            # rather than statically typed and uninitialized, whose get_parameters answer is
            # empty for every name asked with it (so `ros2 param dump` showed nothing).
            d.dynamic_typing = True
            param = node.declare_parameter(name, None, d)
            given = param.value
            if given is not None and _ros_type(given) != want:
                raise ParameterError(name, f'must be of type '
                                           f'{Parameter.Type(want).name.lower()}, got {given!r}')
        else:
            param = node.declare_parameter(name, default, d)
    except InvalidParameterTypeException:
        given = overrides[name].value if isinstance(overrides, dict) and name in overrides \
            else None
        raise ParameterError(name, f'must be of type {Parameter.Type(want).name.lower()}, '
                                   f'got {given!r}') from None
    except InvalidParameterValueException:
        given = overrides[name].value if isinstance(overrides, dict) and name in overrides \
            else default
        if check is not None:
            check(given)
        lo, hi = desc.get('lo'), desc.get('hi')
        if hi is None or hi == INF:
            raise ParameterError(name, f'must be >= {lo:g}, got {given!r}') from None
        raise ParameterError(name, f'must be within [{lo:g}, {hi:g}], got {given!r}') from None
    except ParameterUninitializedException:
        raise ParameterError(name, 'is required') from None
    value = param.value
    if hasattr(value, 'tolist'):   # array.array from a params file
        value = value.tolist()
    return value


_GAIN_TYPES = {'pair': ParameterType.PARAMETER_DOUBLE_ARRAY,
               'odd_pair': ParameterType.PARAMETER_INTEGER_ARRAY,
               'float': ParameterType.PARAMETER_DOUBLE,
               'bool': ParameterType.PARAMETER_BOOL}
_GAIN_TEXT = {'pair': 'pair [l channel, psi channel] of doubles',
              'odd_pair': 'pair [l channel, psi channel] of odd positive integers',
              'float': 'double', 'bool': 'bool'}


def gain_default(kind, default):
    """Return a spec default as a ROS parameter value."""
    if kind == 'pair':
        return [float(v) for v in default]
    if kind == 'odd_pair':
        return [int(v) for v in default]
    if kind == 'float':
        return float(default)
    return bool(default)


def gain_value(kind, value):
    """Return a ROS parameter value as the plain Python value a controller validates."""
    if hasattr(value, 'tolist'):
        value = value.tolist()
    if isinstance(value, tuple):
        value = list(value)
    return value


def _check_gain(name, kind, value, minimum):
    try:
        check_value(name, kind, value, minimum)
    except ParameterError as exc:
        raise ParameterError(name, exc.reason) from None


def declare_gains(node, controller_cls, prefix='gains.'):
    """Declare ``<prefix><name>`` for every entry of ``controller_cls.spec``; return the values.

    The values are returned unvalidated (the controller validates them with the relations
    between gains); pairs are double arrays, p/q integer arrays. A params-file entry under
    ``prefix`` that the controller does not have raises ParameterError.
    """
    values = {}
    for name, (kind, default, minimum) in controller_cls.spec.items():
        text = (f'{controller_cls.name} gain {name}: {_GAIN_TEXT[kind]}'
                + (f', each > {minimum:g}' if minimum is not None else ''))
        lo = minimum if kind == 'float' and minimum is not None else None
        values[name] = gain_value(kind, declare(
            node, prefix + name, gain_default(kind, default), text, ros_type=_GAIN_TYPES[kind],
            lo=lo, pair=kind == 'pair',
            check=lambda v, n=name, k=kind, m=minimum: _check_gain(prefix + n, k, v, m)))
    overrides = getattr(node, '_parameter_overrides', None)
    for key in sorted(overrides or ()):
        if key.startswith(prefix) and key[len(prefix):] not in controller_cls.spec:
            raise ParameterError(key, f'unknown gain of controller {controller_cls.name!r} '
                                      f'(known: {", ".join(sorted(controller_cls.spec))})')
    return values


def pair_names(controller_cls, prefix='gains.'):
    """Return the parameter names of ``controller_cls``'s pair gains (one number: both)."""
    return frozenset(prefix + name for name, (kind, _, _) in controller_cls.spec.items()
                     if kind == 'pair')


def coerce_parameters(node, params, pairs=frozenset()):
    """Pre-set callback body: convert compatible types of ``params`` to the declared ones.

    ``pairs``: the names of the double pairs that take one number (``pair_names``).
    """
    out = []
    for p in params:
        try:
            want = node.describe_parameter(p.name).type
        except Exception:  # noqa: B902 - undeclared: leave it to rclpy
            out.append(p)
            continue
        fixed = coerce_value(p.value, want, p.name in pairs)
        out.append(p if fixed is p.value else Parameter(p.name, value=fixed))
    return out


def finite(name, value, minimum=None, strict=True):
    """Return ``value`` as a finite float (> or ≥ ``minimum``) or raise ParameterError."""
    if not _number(value) or not math.isfinite(value):
        raise ParameterError(name, f'must be a finite number, got {value!r}')
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ParameterError(name, f'must be {">" if strict else ">="} {minimum:g}, '
                                   f'got {value!r}')
    return float(value)


def limit(name, value):
    """Return a positive number or inf as a float, or raise ParameterError."""
    if not _number(value) or not value > 0.0:
        raise ParameterError(name, f'must be a positive number or inf, got {value!r}')
    return float(value)


def ranged(name, value, inclusive_low=False, key=None):
    """Return ``value`` if it is within ``limits.RANGES[key or name]``, else raise ParameterError.

    ``key`` names the range when the parameter's name is not its key (``robot1.v_max``).
    """
    from formation_control.core.limits import range_problem
    problem = range_problem(key or name, value, inclusive_low)
    if problem:
        raise ParameterError(name, problem)
    return value


def declare_ranged(node, name, default, description, *, key=None, inclusive_low=False,
                   **desc):
    """Declare a number whose range is ``limits.RANGES[key or name]``; return it, checked.

    The range is stated in the descriptor's additional_constraints (``in (0, 60] s``), not
    as its numeric range: rclpy would refuse a run-time value out of that range with its own
    message (closed bounds, no unit) before the node's callback could give ours (``ranged``),
    which the node checks at start here and at run time in its on-set callback.
    """
    from formation_control.core.limits import RANGES
    lo, hi, unit = RANGES[key or name]
    text = f'in {"[" if inclusive_low else "("}{lo:g}, {hi:g}] {unit}'
    value = declare(node, name, default, description, constraints=text, **desc)
    return ranged(name, value, inclusive_low, key)


def refuse_clock_change(params):
    """on-set-parameters callback: ``use_sim_time`` cannot change on a running node.

    Switching the clock under a running controller or simulator silences it (its stamps and
    timeouts then refer to a clock nobody drives); it is chosen at start only.
    """
    from rcl_interfaces.msg import SetParametersResult
    for p in params:
        if p.name == 'use_sim_time':
            return SetParametersResult(successful=False, reason='use_sim_time: cannot be '
                                       'changed on a running node (set it at start)')
    return SetParametersResult(successful=True)
