"""The ``unicycle_sim`` node: N unicycle robots stepped in lockstep with their controllers.

A thin rclpy wrapper around ``sim_nodes.unicycle``: the robots are built from ROS parameters
exactly as ``formation_control.core.closed_loop.build_robot`` builds them from a scenario, and in
lockstep mode they are stepped with the very call the offline loop makes,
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
import signal
import struct
import sys
import time

from geometry_msgs.msg import AccelStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rcl_interfaces.msg import ParameterType
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.signals import SignalHandlerOptions
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from formation_control.core import limits
from formation_control.ros import exit_report
from formation_control.ros.conversions import flush_and_report, refuse_clock_change as \
    limits_callback, STATE_QOS
from sim_nodes.base_guard import BaseGuard
from sim_nodes.unicycle import Disturbance, draw_fluctuation, odom_fields, UnicycleRobot

NODE_NAME = 'unicycle_sim'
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


class RawTemplate:
    """A message serialized once by rclpy, with the offsets of the fields a step changes.

    Publishing ``bytes`` skips rclpy's Python-to-C message conversion (about 40 µs for an
    Odometry with its covariance arrays): a step only packs the changing fields into the
    buffer. The offsets are found by serializing sentinel values, so the layout is rclpy's own.
    """

    def __init__(self, msg, fields):
        # fields: [(setter(msg, value), kind 'i' | 'I' | 'd')]; sentinels are distinct values.
        sentinels = []
        for k, (setter, kind) in enumerate(fields):
            value = (0x3A5C0000 + k) if kind in 'iI' else 1.2345678901234567e-300 * (k + 1)
            setter(msg, value)
            sentinels.append((kind, value))
        data = serialize_message(msg)
        self.endian = '<' if data[1] & 1 else '>'
        self.buffer = bytearray(data)
        self.packers = []
        for kind, value in sentinels:
            packed = struct.pack(self.endian + kind, value)
            offset = data.find(packed)
            if offset < 0 or data.find(packed, offset + 1) >= 0:
                raise RuntimeError('cannot locate a field in the serialized message')
            self.packers.append((struct.Struct(self.endian + kind).pack_into, offset))
            self.buffer[offset:offset + len(packed)] = bytes(len(packed))


def _set(path):
    """Return setter(msg, value) assigning the dotted attribute ``path`` of a message."""
    *parents, leaf = path.split('.')

    def setter(msg, value):
        for name in parents:
            msg = getattr(msg, name)
        setattr(msg, leaf, value)
    return setter


ODOM_FIELDS = [(_set('header.stamp.sec'), 'i'), (_set('header.stamp.nanosec'), 'I'),
               (_set('pose.pose.position.x'), 'd'), (_set('pose.pose.position.y'), 'd'),
               (_set('pose.pose.orientation.z'), 'd'), (_set('pose.pose.orientation.w'), 'd'),
               (_set('twist.twist.linear.x'), 'd'), (_set('twist.twist.linear.y'), 'd'),
               (_set('twist.twist.angular.z'), 'd')]
CLOCK_FIELDS = [(_set('clock.sec'), 'i'), (_set('clock.nanosec'), 'I')]

_LE_STAMP = struct.Struct('<iII').unpack_from
_LE_DOUBLE = struct.Struct('<d').unpack_from


def parse_accel(data, msg_type=AccelStamped):
    """Return (stamp_ns, a, beta) of a serialized geometry_msgs/AccelStamped.

    Reads only the stamp, accel.linear.x and accel.angular.z of little-endian classic CDR (what
    Fast DDS sends here, ~1 µs against ~12 µs for a full conversion); anything else goes
    through rclpy's deserializer. A geometry_msgs/TwistStamped has the same layout
    (``parse_twist``: stamp, linear.x = v, angular.z = ω).
    """
    if data[0] == 0 and data[1] == 1 and len(data) >= 16:
        sec, nanosec, length = _LE_STAMP(data, 4)
        offset = 16 + length
        offset += -(offset - 4) % 8       # doubles are 8-aligned from the end of the header
        if offset + 48 <= len(data):
            return (sec * NS_PER_S + nanosec, _LE_DOUBLE(data, offset)[0],
                    _LE_DOUBLE(data, offset + 40)[0])
    msg = deserialize_message(data, msg_type)
    stamp = msg.header.stamp
    body = msg.accel if msg_type is AccelStamped else msg.twist
    return stamp.sec * NS_PER_S + stamp.nanosec, body.linear.x, body.angular.z


def parse_twist(data):
    """Return (stamp_ns, v, omega, frame_id) of a serialized geometry_msgs/TwistStamped."""
    if data[0] == 0 and data[1] == 1 and len(data) >= 16:
        length = struct.unpack_from('<I', data, 12)[0]
        frame = bytes(data[16:15 + length]).decode('utf-8', 'replace')
    else:
        frame = deserialize_message(data, TwistStamped).header.frame_id
    return parse_accel(data, TwistStamped) + (frame,)


class SimRobot:
    """One simulated robot: dynamics, held command, its odometry buffer and publisher."""

    __slots__ = ('name', 'robot', 'controlled', 'odom_subscribers', 'initial_cmd', 'cmd',
                 'answered_ns', 'last_cmd_wall', 'odom', 'packers', 'pub', 'sub', 'published',
                 'interface', 'guard')

    def __init__(self, name, robot, controlled, odom_subscribers, initial_cmd, world_frame,
                 interface='accel'):
        self.name = name
        self.interface = interface
        self.robot = robot
        self.controlled = controlled
        self.odom_subscribers = odom_subscribers
        self.initial_cmd = initial_cmd
        self.cmd = initial_cmd
        self.answered_ns = -1
        self.last_cmd_wall = 0.0
        msg = Odometry()
        msg.header.frame_id = world_frame
        msg.child_frame_id = f'{name}/base_link'
        template = RawTemplate(msg, ODOM_FIELDS)
        self.odom = template.buffer
        self.packers = template.packers
        self.pub = None
        self.sub = None
        self.published = 0     # odometry messages published

    def fill(self, sec, nanosec):
        """Write the stamp and the current state's odom_fields into the odometry buffer."""
        buf = self.odom
        values = (sec, nanosec) + odom_fields(self.robot.state)
        for (pack, offset), value in zip(self.packers, values):
            pack(buf, offset, value)

    def publish(self):
        """Publish the odometry buffer (serialized nav_msgs/Odometry)."""
        self.published += 1
        self.pub.publish(bytes(self.odom))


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


class SimulatorNode(Node):
    """Simulate N unicycle robots; lockstep (sim owns time) or realtime (wall clock)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        self._declared = set()
        self._read_parameters()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._build_robots()
        self._setup_interfaces()
        self._log_configuration()

    # --- parameters -------------------------------------------------------------------------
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

    # --- construction -----------------------------------------------------------------------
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
                                  velocity_lag=self.velocity_lag)
            # Kinematic robots keep their initial velocity until commanded; dynamic ones coast.
            initial_cmd = (float(p['velocity'][0]), float(p['velocity'][1])) \
                if model == 'kinematic' else (0.0, 0.0)
            self.robots.append(self._guarded(
                SimRobot(name, robot, bool(p['controlled']), p['odom_subscribers'], initial_cmd,
                         self.world_frame, interface), p))
        self.controlled = [r for r in self.robots if r.controlled]

    @staticmethod
    def _guarded(sim, p):
        """Give ``sim`` its base (sim_nodes.base_guard) with the robot's limits ``p``."""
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

    def shutdown(self):
        """Publish the final minimum distance and log the run's summary."""
        if rclpy.ok(context=self.context):
            self._publish_min_distance()
            flush_and_report(self)
        report = self.exit_report()
        self.get_logger().info(f'exiting: {self._summary()}; published: '
                               + ', '.join(f'{t} {n}' for t, n in report['published'].items()))
        exit_report.write(report)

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
    return serve(SimulatorNode, args)


def serve(node_class, args=None):
    """Run a simulator node of ``node_class`` until SIGINT/SIGTERM; return the exit code."""
    name = node_class.NODE_NAME
    stop = []

    def on_signal(signum, frame):
        stop.append(signum)

    try:
        # Our own signal handlers: the context must still be up at exit to publish the final
        # minimum distance (rclpy's handlers shut it down first).
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:    # bad --ros-args (e.g. an unreadable params file)
        print(f'{name}: error: {exc}', file=sys.stderr)
        return 2
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[signum] = signal.signal(signum, on_signal)
        except ValueError:      # not the main thread: the caller handles signals
            pass
    node = None
    try:
        try:
            node = node_class()
        except ConfigError as exc:
            print(f'{name}: error: {exc}', file=sys.stderr)
            return 2
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
        executor.add_node(node)
        try:
            # EventsExecutor.spin() and spin_once() without a timeout never run callbacks in
            # these wheels: drive it with a timeout.
            while not stop and rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        node.shutdown()
        executor.remove_node(node)
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)


if __name__ == '__main__':
    sys.exit(main())
