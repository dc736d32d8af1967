"""The simulator nodes' ROS parameters: declared with descriptors, read and checked.

Checked at start and at run time; ConfigError names the parameter a bad value came in.
"""


import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rcl_interfaces.msg import ParameterType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.parameter import Parameter

from formation_control.core import limits
from formation_control.ros.conversions import refuse_clock_change as limits_callback


_TYPE_NAMES = {ParameterType.PARAMETER_BOOL: 'a bool', ParameterType.PARAMETER_INTEGER:
               'an integer', ParameterType.PARAMETER_DOUBLE: 'a number',
               ParameterType.PARAMETER_STRING: 'a string',
               ParameterType.PARAMETER_DOUBLE_ARRAY: 'a list of numbers',
               ParameterType.PARAMETER_STRING_ARRAY: 'a list of strings'}


class ConfigError(ValueError):
    """A parameter has a bad value; ``name`` is the parameter, ``reason`` says why."""

    def __init__(self, name, reason):
        super().__init__(f"parameter '{name}': {reason}")
        self.name = name
        self.reason = reason


def _descriptor(description, ptype, read_only=True, fp_range=None, int_range=None,
                constraints=''):
    desc = ParameterDescriptor(description=description, type=ptype, read_only=read_only,
                               additional_constraints=constraints)
    if fp_range is not None:
        desc.floating_point_range = [FloatingPointRange(from_value=float(fp_range[0]),
                                                        to_value=float(fp_range[1]))]
    if int_range is not None:
        desc.integer_range = [IntegerRange(from_value=int(int_range[0]),
                                           to_value=int(int_range[1]))]
    return desc


def _ptype_of(default):
    if isinstance(default, bool):
        return ParameterType.PARAMETER_BOOL
    if isinstance(default, int):
        return ParameterType.PARAMETER_INTEGER
    if isinstance(default, float):
        return ParameterType.PARAMETER_DOUBLE
    if isinstance(default, str):
        return ParameterType.PARAMETER_STRING
    if isinstance(default, list) and default and isinstance(default[0], str):
        return ParameterType.PARAMETER_STRING_ARRAY
    return ParameterType.PARAMETER_DOUBLE_ARRAY


MODES = ('lockstep', 'realtime')
MODELS = ('dynamic', 'kinematic')
NS_PER_S = 1_000_000_000
# realtime: a stall longer than this (s) is not integrated (the time is lost, and said so)
MAX_CATCH_UP = 1.0

# Per-robot parameters ``<robot>.<field>``: (default, description). ``None`` = no default.
ROBOT_FIELDS = {
    'pose': ([0.0, 0.0, 0.0], 'initial pose [x (m), y (m), theta (rad)] in the world frame'),
    'velocity': ([0.0, 0.0], 'initial velocity [v (m/s) forward, omega (rad/s)]'),
    'disturbance_amplitude': ([0.0, 0.0, 0.0],
                              'amplitude of the sinusoidal disturbance pi(t) on x, y, theta '
                              '(m/s^2, m/s^2, rad/s^2)'),
    'disturbance_frequency': (0.0, 'frequency of the disturbance (Hz)'),
    'disturbance_phase': (0.0, 'phase of the disturbance (rad)'),
    'disturbance_offset': ([0.0, 0.0, 0.0], 'constant part of the disturbance on x, y, theta'),
    'fluctuation': (None, 'parameter fluctuation [eps_a, eps_beta], each in (-1, 1); empty or '
                          'absent: drawn from seed and fluctuation_range'),
    'controlled': (True, 'a controller answers this robot: lockstep waits for its commands'),
    'odom_subscribers': (0, 'subscriptions the odometry writer must have matched before the '
                            'run starts (0: one, if the robot is controlled)'),
    'command_interface': ('', "accel (cmd_accel, dynamic model), twist_stamped or twist "
                              "(cmd_vel, kinematic model); empty: from 'model'"),
    'v_max': (limits.DEFAULT_V_MAX, 'top speed of the base (m/s)'),
    'omega_max': (limits.DEFAULT_OMEGA_MAX, 'top yaw rate of the base (rad/s; default '
                                            'v_max / robot_radius)'),
    'a_max': (limits.DEFAULT_A_MAX, 'acceleration limit of the base (m/s^2): commands clip'),
    'beta_max': (limits.DEFAULT_BETA_MAX, 'angular acceleration limit of the base (rad/s^2): '
                                          'commands clip'),
    'body_radius': (limits.DEFAULT_BODY_RADIUS, 'radius of the robot body (m)'),
}
# ROBOT_FIELDS with a physical range (formation_control.core.limits.RANGES)
_RANGED_FIELDS = ('v_max', 'omega_max', 'a_max', 'beta_max', 'body_radius')
COMMAND_INTERFACES = ('accel', 'twist_stamped', 'twist')
ARRAY_LENGTHS = {'pose': 3, 'velocity': 2, 'disturbance_amplitude': 3, 'disturbance_offset': 3}


class SimulatorParameters:
    """Mixin of SimulatorNode (and mujoco_sim's node): its parameters and their checks."""

    def _declare(self, name, default, description, ptype=None, **desc_kwargs):
        """Declare one parameter and return its value; raise ConfigError if it is bad."""
        ptype = _ptype_of(default) if ptype is None else ptype
        overrides = getattr(self, '_parameter_overrides', {})
        given = overrides.get(name)
        # Be lenient with YAML integers where a float is meant (`pose: [1, 2, 0]`).
        if given is not None:
            if ptype == ParameterType.PARAMETER_DOUBLE and \
                    given.type_ == Parameter.Type.INTEGER:
                overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(given.value))
            elif ptype == ParameterType.PARAMETER_DOUBLE_ARRAY and \
                    given.type_ == Parameter.Type.INTEGER_ARRAY:
                overrides[name] = Parameter(name, Parameter.Type.DOUBLE_ARRAY,
                                            [float(v) for v in given.value])
        desc = _descriptor(description, ptype, **desc_kwargs)
        self._declared.add(name)
        try:
            if default is None:
                # dynamically typed and NOT_SET, not uninitialized: an uninitialized parameter
                # empties the get_parameters answer of every name asked with it
                desc.dynamic_typing = True
                param = self.declare_parameter(name, None, desc)
                if param.value is not None and param.type_.value != ptype:
                    raise InvalidParameterTypeException(param, Parameter.Type(ptype))
            else:
                param = self.declare_parameter(name, default, desc)
        except InvalidParameterTypeException:
            value = overrides[name].value if name in overrides else None
            raise ConfigError(name, f'must be {_TYPE_NAMES.get(ptype, "another type")}, '
                                    f'got {value!r}') from None
        except InvalidParameterValueException:
            value = overrides[name].value if name in overrides else default
            if desc.floating_point_range:
                r = desc.floating_point_range[0]
                reason = f'{value!r} is out of range [{r.from_value:g}, {r.to_value:g}]'
            elif desc.integer_range:
                r = desc.integer_range[0]
                reason = f'{value!r} is out of range [{r.from_value}, {r.to_value}]'
            else:
                reason = f'invalid value {value!r}'
            raise ConfigError(name, reason) from None
        value = param.value
        if isinstance(value, (list, tuple)) or type(value).__name__ == 'array':
            value = list(value)
        return value

    def _read_parameters(self):
        d = self._declare
        robots = d('robots', ['robot1'], 'names of the simulated robots (their namespaces)',
                   ParameterType.PARAMETER_STRING_ARRAY)
        if not robots:
            raise ConfigError('robots', 'must name at least one robot')
        for name in robots:
            if not isinstance(name, str) or not name.isidentifier():
                raise ConfigError('robots', f'robot names must be identifiers like robot1 '
                                            f'(they become namespaces), got {name!r}')
        if len(set(robots)) != len(robots):
            raise ConfigError('robots', f'names must be unique, got {robots!r}')
        self.robot_names = robots
        self.mode = d('mode', 'lockstep', "time mode: 'lockstep' (the simulator owns time, "
                      "steps when every controlled robot answered) or 'realtime' (wall clock)",
                      constraints="'lockstep' or 'realtime'")
        if self.mode not in MODES:
            raise ConfigError('mode', f"must be 'lockstep' or 'realtime', got {self.mode!r}")
        self.model = d('model', 'dynamic', "'dynamic' (cmd_accel: a, beta) or 'kinematic' "
                       '(cmd_vel: v, omega)', constraints="'dynamic' or 'kinematic'")
        if self.model not in MODELS:
            raise ConfigError('model', f"must be 'dynamic' or 'kinematic', got {self.model!r}")
        self.control_period = d('control_period', 0.01, 'control period T (s): one lockstep '
                                'step, the realtime integration timer', fp_range=(1e-6, 3600.0))
        self.integration_step = d('integration_step', 0.001, 'RK4 step (s); substeps per '
                                  'period = round(control_period / integration_step)',
                                  fp_range=(1e-9, 3600.0))
        if self.integration_step > self.control_period * (1.0 + 1e-9):
            raise ConfigError('integration_step', f'must not exceed control_period '
                                                  f'({self.control_period:g} s), got '
                                                  f'{self.integration_step:g}')
        self.duration = d('duration', 0.0, 'length of the run (s): after it the simulator '
                          'stops stepping and stays alive; 0 = no end', fp_range=(0.0, 1e9))
        if 0.0 < self.duration < self.control_period:
            raise ConfigError('duration', 'must be 0 (no end) or at least one control_period')
        self.seed = d('seed', 0, 'seed of the parameter fluctuations drawn per robot',
                      int_range=(-(2 ** 63), 2 ** 63 - 1))
        self.fluctuation_range = d('fluctuation_range', 0.15, 'half range of the drawn '
                                   'parameter fluctuations, eps ~ U(-range, range)',
                                   fp_range=(0.0, 0.99))
        self.slip = d('slip', True, 'model lateral slip (eq. (2) literally); false: rolling '
                      'constraint, planar disturbance projected on the heading')
        self.slip_damping = d('slip_damping', 0.0, 'lateral friction rate of the tyres (1/s): '
                              'the slip speed decays as d(v_lat)/dt = -slip_damping * v_lat; 0: '
                              'eq. (2) literally', fp_range=limits.RANGES['slip_damping'][:2])
        self.velocity_lag = d('velocity_lag', 0.0, 'kinematic robots: time constant of the '
                              'first-order lag from the commanded to the actual (v, omega) '
                              '(s, 0: ideal)', fp_range=(0.0, 1e6))
        self.world_frame = d('world_frame', 'world', 'frame_id of the odometry (world frame)')
        if not self.world_frame:
            raise ConfigError('world_frame', 'must be a non-empty string')
        self.step_timeout = d('step_timeout', 2.0, 'lockstep: wall seconds to wait for the '
                              'commands of a step before publishing its odometry again',
                              read_only=False, fp_range=(1e-3, 1e6))
        self.max_resends = d('max_resends', 5, 'lockstep: odometry re-publications of a step '
                             'before the missing robots hold their last command',
                             read_only=False, int_range=(0, 1_000_000))
        self.cmd_timeout = d('cmd_timeout', 0.5, 'realtime: a robot without commands for this '
                             'long (s) brakes', read_only=False, fp_range=(1e-3, 1e6))
        self.cmd_hold = d('cmd_hold', 0.0, 'realtime: an acceleration command is applied for '
                          'this long (s) after it arrived, then the robot coasts until '
                          'cmd_timeout; 0 = three control periods', read_only=False,
                          fp_range=(0.0, 1e6))
        self.clock_subscribers = d('clock_subscribers', 0, 'lockstep: subscriptions the /clock '
                                   'writer must have matched before the run starts',
                                   int_range=(0, 1_000_000))
        self.autostart = d('autostart', True, 'start once every controlled robot has a command '
                           'publisher and an odometry subscriber; false: wait for ~/start')
        self.period_ns = int(round(self.control_period * 1e9))
        if self.period_ns <= 0:
            raise ConfigError('control_period', 'must be at least 1 ns')
        self.period = self.period_ns / 1e9
        self.substeps = max(1, int(round(self.control_period / self.integration_step)))
        if self.control_period / self.integration_step > limits.MAX_SUBSTEPS * (1 + 1e-9):
            raise ConfigError('integration_step', f'at most {limits.MAX_SUBSTEPS} RK4 steps per '
                                                  f'control_period, got {self.substeps}')
        self.total_steps = int(round(self.duration / self.control_period)) \
            if self.duration > 0.0 else None
        if self.mode == 'realtime' and self.get_parameter('use_sim_time').value:
            self.get_logger().warning('realtime mode with use_sim_time: odometry is stamped '
                                      'with /clock time, which nobody publishes; set '
                                      'use_sim_time false')
        self.robot_params = {name: self._read_robot(name) for name in robots}
        self._check_unknown()
        self.add_on_set_parameters_callback(limits_callback)
        self.add_post_set_parameters_callback(self._on_parameters_set)

    def _read_robot(self, name):
        values = {}
        for field, (default, description) in ROBOT_FIELDS.items():
            pname = f'{name}.{field}'
            ptype = ParameterType.PARAMETER_DOUBLE_ARRAY if default is None else None
            ranges = {'fp_range': (0.0, 1e6)} if field == 'disturbance_frequency' else \
                {'int_range': (0, 1_000_000)} if field == 'odom_subscribers' else {}
            if field in _RANGED_FIELDS:
                lo, hi, _ = limits.RANGES[field]
                ranges = {'fp_range': (lo + 1e-9, hi)}
            value = self._declare(pname, default, f'{name}: {description}', ptype, **ranges)
            if field in ARRAY_LENGTHS:
                if len(value) != ARRAY_LENGTHS[field]:
                    raise ConfigError(pname, f'must have {ARRAY_LENGTHS[field]} entries, got '
                                             f'{value!r}')
            if field == 'command_interface' and value not in ('',) + COMMAND_INTERFACES:
                raise ConfigError(pname, f'must be empty or one of '
                                         f'{", ".join(COMMAND_INTERFACES)}, got {value!r}')
            if field == 'fluctuation' and value:
                if len(value) != 2 or any(not abs(v) < 1.0 for v in value):
                    raise ConfigError(pname, f'must be empty or [eps_a, eps_beta] with entries '
                                             f'in (-1, 1), got {value!r}')
            for v in (value if isinstance(value, list) else [value]):
                if isinstance(v, float) and not math.isfinite(v):
                    raise ConfigError(pname, f'must be finite, got {value!r}')
            values[field] = value
        return values

    def _check_unknown(self):
        """Refuse unknown fields of a listed robot; warn about other unknown parameters."""
        known_fields = ', '.join(sorted(ROBOT_FIELDS))
        for pname in getattr(self, '_parameter_overrides', {}):
            if pname in self._declared or pname == 'use_sim_time' or \
                    pname.startswith('qos_overrides.'):
                continue
            head = pname.split('.', 1)[0]
            if head in self.robot_names:
                raise ConfigError(pname, f'unknown robot field (known: {known_fields})')
            self.get_logger().warning(f"ignoring unknown parameter '{pname}'")

    def _on_parameters_set(self, params):
        for p in params:
            if p.name in ('step_timeout', 'max_resends', 'cmd_timeout', 'cmd_hold'):
                setattr(self, p.name, p.value)
