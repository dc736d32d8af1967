"""The simulator nodes' ROS parameters: declared, read and checked (ros.parameters).

Checked at start and at run time; every refusal is a ParameterError naming the parameter.
The ranges a real robot can have (periods, durations, timeouts, the base's limits) are those
of formation_control.core.limits.RANGES, the same the scenario and the controllers check.
"""

import math

from rcl_interfaces.msg import ParameterType

from formation_control.controllers import ParameterError
from formation_control.core import limits
from formation_control.core.interfaces import MODES
from formation_control.ros.parameters import (declare, declare_ranged, finite, ranged,
                                              refuse_clock_change)

MODELS = ('dynamic', 'kinematic')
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

    def _declare(self, name, default, description, ptype=None, *, read_only=True, **desc):
        """Declare one parameter (read-only unless said) and return its value."""
        return declare(self, name, default, description, ros_type=ptype, read_only=read_only,
                       **desc)

    def _declare_ranged(self, name, default, description, *, read_only=True, **kwargs):
        """Declare a number within limits.RANGES (``key``: its entry) and return it."""
        return declare_ranged(self, name, default, description, read_only=read_only, **kwargs)

    def _read_parameters(self):
        d = self._declare
        robots = d('robots', ['robot1'], 'names of the simulated robots (their namespaces)',
                   ParameterType.PARAMETER_STRING_ARRAY)
        if not robots:
            raise ParameterError('robots', 'must name at least one robot')
        for name in robots:
            if not isinstance(name, str) or not name.isidentifier():
                raise ParameterError('robots', f'robot names must be identifiers like robot1 '
                                               f'(they become namespaces), got {name!r}')
        if len(set(robots)) != len(robots):
            raise ParameterError('robots', f'names must be unique, got {robots!r}')
        self.robot_names = robots
        self.mode = d('mode', 'lockstep', "time mode: 'lockstep' (the simulator owns time, "
                      "steps when every controlled robot answered) or 'realtime' (wall clock)",
                      constraints="'lockstep' or 'realtime'")
        if self.mode not in MODES:
            raise ParameterError('mode', f"must be 'lockstep' or 'realtime', got {self.mode!r}")
        self.model = d('model', 'dynamic', "'dynamic' (cmd_accel: a, beta) or 'kinematic' "
                       '(cmd_vel: v, omega)', constraints="'dynamic' or 'kinematic'")
        if self.model not in MODELS:
            raise ParameterError('model', f"must be 'dynamic' or 'kinematic', got {self.model!r}")
        r = self._declare_ranged
        self.control_period = r('control_period', 0.01, 'control period T (s): one lockstep '
                                'step, the realtime integration timer')
        self.integration_step = r('integration_step', 0.001, 'RK4 step (s); substeps per '
                                  'period = round(control_period / integration_step)')
        if self.integration_step > self.control_period * (1.0 + 1e-9):
            raise ParameterError('integration_step', f'must not exceed control_period '
                                                     f'({self.control_period:g} s), got '
                                                     f'{self.integration_step:g}')
        self.duration = r('duration', 0.0, 'length of the run (s): after it the simulator '
                          'stops stepping and stays alive; 0 = no end', inclusive_low=True)
        if 0.0 < self.duration < self.control_period:
            raise ParameterError('duration', 'must be 0 (no end) or at least one control_period')
        self.seed = d('seed', 0, 'seed of the parameter fluctuations drawn per robot',
                      lo=limits.SEED_RANGE[0], hi=limits.SEED_RANGE[1])
        self.fluctuation_range = d('fluctuation_range', 0.15, 'half range of the drawn '
                                   'parameter fluctuations, eps ~ U(-range, range)',
                                   lo=0.0, hi=0.99)
        self.slip = d('slip', True, 'model lateral slip (eq. (2) literally); false: rolling '
                      'constraint, planar disturbance projected on the heading')
        self.slip_damping = r('slip_damping', 0.0, 'lateral friction rate of the tyres (1/s): '
                              'the slip speed decays as d(v_lat)/dt = -slip_damping * v_lat; 0: '
                              'eq. (2) literally', inclusive_low=True)
        self.velocity_lag = d('velocity_lag', 0.0, 'kinematic robots: time constant of the '
                              'first-order lag from the commanded to the actual (v, omega) '
                              '(s, 0: ideal)', lo=0.0, hi=1e6)
        self.world_frame = d('world_frame', 'world', 'frame_id of the odometry (world frame)')
        if not self.world_frame:
            raise ParameterError('world_frame', 'must be a non-empty string')
        self.step_timeout = r('step_timeout', 2.0, 'lockstep: wall seconds to wait for the '
                              'commands of a step before publishing its odometry again',
                              read_only=False)
        self.max_resends = d('max_resends', 5, 'lockstep: odometry re-publications of a step '
                             'before the missing robots hold their last command',
                             read_only=False, lo=0, hi=1_000_000)
        self.cmd_timeout = r('cmd_timeout', 0.5, 'realtime: a robot without commands for this '
                             'long (s) brakes', read_only=False)
        self.cmd_hold = d('cmd_hold', 0.0, 'realtime: an acceleration command is applied for '
                          'this long (s) after it arrived, then the robot coasts until '
                          'cmd_timeout; 0 = three control periods', read_only=False,
                          lo=0.0, hi=1e6)
        self.clock_subscribers = d('clock_subscribers', 0, 'lockstep: subscriptions the /clock '
                                   'writer must have matched before the run starts',
                                   lo=0, hi=1_000_000)
        self.autostart = d('autostart', True, 'start once every controlled robot has a command '
                           'publisher and an odometry subscriber; false: wait for ~/start')
        self.period_ns = int(round(self.control_period * 1e9))
        if self.period_ns <= 0:
            raise ParameterError('control_period', 'must be at least 1 ns')
        self.period = self.period_ns / 1e9
        self.substeps = max(1, int(round(self.control_period / self.integration_step)))
        if self.control_period / self.integration_step > limits.MAX_SUBSTEPS * (1 + 1e-9):
            raise ParameterError('integration_step', f'at most {limits.MAX_SUBSTEPS} RK4 steps '
                                                     f'per control_period, got {self.substeps}')
        self.total_steps = int(round(self.duration / self.control_period)) \
            if self.duration > 0.0 else None
        if self.mode == 'realtime' and self.get_parameter('use_sim_time').value:
            self.get_logger().warning('realtime mode with use_sim_time: odometry is stamped '
                                      'with /clock time, which nobody publishes; set '
                                      'use_sim_time false')
        self.robot_params = {name: self._read_robot(name) for name in robots}
        self._check_unknown()
        self.add_on_set_parameters_callback(refuse_clock_change)
        self.add_on_set_parameters_callback(self._check_run_time)
        self.add_post_set_parameters_callback(self._on_parameters_set)

    def _read_robot(self, name):
        values = {}
        for field, (default, description) in ROBOT_FIELDS.items():
            pname = f'{name}.{field}'
            ptype = ParameterType.PARAMETER_DOUBLE_ARRAY if default is None else None
            text = f'{name}: {description}'
            if field in _RANGED_FIELDS:
                value = self._declare_ranged(pname, default, text, key=field)
            else:
                ranges = {'lo': 0.0, 'hi': 1e6} if field == 'disturbance_frequency' else \
                    {'lo': 0, 'hi': 1_000_000} if field == 'odom_subscribers' else {}
                value = self._declare(pname, default, text, ptype, **ranges)
            if field in ARRAY_LENGTHS:
                if len(value) != ARRAY_LENGTHS[field]:
                    raise ParameterError(pname, f'must have {ARRAY_LENGTHS[field]} entries, got '
                                                f'{value!r}')
            if field == 'command_interface' and value not in ('',) + COMMAND_INTERFACES:
                raise ParameterError(pname, f'must be empty or one of '
                                            f'{", ".join(COMMAND_INTERFACES)}, got {value!r}')
            if field == 'fluctuation' and value:
                if len(value) != 2 or any(not abs(v) < 1.0 for v in value):
                    raise ParameterError(pname, f'must be empty or [eps_a, eps_beta] with entries '
                                                f'in (-1, 1), got {value!r}')
            for v in (value if isinstance(value, list) else [value]):
                if isinstance(v, float) and not math.isfinite(v):
                    raise ParameterError(pname, f'must be finite, got {value!r}')
            values[field] = value
        return values

    def _check_unknown(self):
        """Refuse unknown fields of a listed robot; warn about other unknown parameters."""
        known_fields = ', '.join(sorted(ROBOT_FIELDS))
        for pname in getattr(self, '_parameter_overrides', {}):
            if self.has_parameter(pname) or pname == 'use_sim_time' or \
                    pname.startswith('qos_overrides.'):
                continue
            head = pname.split('.', 1)[0]
            if head in self.robot_names:
                raise ParameterError(pname, f'unknown robot field (known: {known_fields})')
            self.get_logger().warning(f"ignoring unknown parameter '{pname}'")

    def _check_run_time(self, params):
        """on-set-parameters callback: the run-time timeouts within limits.RANGES."""
        from rcl_interfaces.msg import SetParametersResult
        for p in params:
            if p.name in ('step_timeout', 'cmd_timeout'):
                try:
                    ranged(p.name, finite(p.name, p.value))
                except ParameterError as exc:
                    return SetParametersResult(successful=False,
                                               reason=f'{exc.name}: {exc.reason}')
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, params):
        for p in params:
            if p.name in ('step_timeout', 'max_resends', 'cmd_timeout', 'cmd_hold'):
                setattr(self, p.name, p.value)
