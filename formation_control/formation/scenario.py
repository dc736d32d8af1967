"""Scenario files: one YAML file drives a whole formation run (doc/design.md §5).

``load_scenario(path)`` reads and validates a file and returns a ``Scenario``; any problem
raises ``ScenarioError`` naming the key (e.g. ``robots.robot2.desired.l``) and the reason,
before anything starts. Angles may be written as numbers or as simple expressions of ``pi``
(``3.2*pi/4``). Layout (SI units, radians)::

    name: paper_circle
    duration: 30.0              # s
    control_period: 0.01        # s
    integration_step: 0.001     # s, RK4 step (control_period is a multiple of it)
    time_mode: lockstep         # lockstep | realtime
    seed: 1                     # parameter fluctuations Δ are drawn from it
    fluctuation_range: 0.15     # Δ ~ U(−range, range), drawn once per robot (eq. (35))
    robot_radius: 0.05          # r, reference-point offset (m)
    slip: true                  # eq. (2) literally (lateral slip) or the no-slip model
    slip_damping: 0.0           # 1/s, tyres' lateral friction v̇⊥ = π⊥ − c v⊥ (0: eq. (2))
    world_frame: world
    velocity_lag: 0.0           # s, first-order lag of velocity-commanded bases (0: ideal)
    odom_frames:                # odometry frames accepted beside world_frame (REP 105)
      robot2/odom: {x: 0.0, y: 0.0, theta: 0.0}   # the frame's pose in world_frame
    controllers:                # gains per controller type (defaults: the paper's values)
      dit_smc_ndob: {K: [2.0, 2.0]}
    robots:
      robot1:                   # a leader: has a trajectory
        pose: {x: 0.0, y: 0.0, theta: 0.0}
        trajectory: {type: circle, v: 0.5, omega: 1.0}
        disturbance: {amplitude: [0.5, 0.5, 0.5], frequency: 1.0}
      robot2:                   # a follower: has a leader
        leader: robot1
        initial: {l: 0.5, psi: 3.2*pi/4, theta: 0.0}   # or pose: {x, y, theta}
        desired: {l: 0.13, psi: pi/2}
        schedule: [{t: 15.0, l: 0.2, psi: 2*pi/3}]     # optional formation changes
        command_interface: accel   # accel | twist_stamped | twist (cmd_vel, velocity mode)
        limits: {a_max: .inf, beta_max: .inf, v_max: .inf, omega_max: .inf}
        transition_time: 3.0                           # s, minimum-jerk to each new target
        controller: dit_smc_ndob
        disturbance: {amplitude: [0.2, 0.2, 0.2], frequency: 0.5}
    record: {topics: []}        # empty: every topic

Plants (doc/real_bases.md): ``plant: unicycle`` (default, unicycle_sim) or ``plant: mujoco``
(mujoco_sim: every robot a MuJoCo differential-drive base taking velocity commands, its
``command_interface`` twist_stamped unless given) with ``base: {wheel_radius: 0.033, ...}``
(formation_control.plants.mujoco_base.DEFAULTS) and ``physics_step: 0.0005`` (s).


Optional hosts (formation_control.orchestration.hosts, doc/hosts.md): ``host: NAME`` per
robot (default ``local``: this machine's own network) and, at the top level::

    hosts:                      # network namespaces the run creates, one per host
      base: {address: 10.201.0.1}   # address optional: the subnet's first free ones, in order
      pc2: {}
    network:
      subnet: 10.201.0.0/24     # the bridge between the hosts
      simulator: base           # host of unicycle_sim (default: the first leader's)
      recorder: base            # default: the simulator's host
      discovery: multicast      # multicast | peers (ROS_STATIC_PEERS) | server
      discovery_server: base    # host of fast-discovery-server (default: the simulator's)
      multicast: true           # the bridge forwards multicast (default: only for multicast)
      partitions: [{host: pc2, at: 6.0, duration: 2.0}]   # link cuts, wall-clock s from start
"""

import ast
import ipaddress
import math
import operator
from pathlib import Path
from typing import Any, Dict, Union

import yaml

from formation_control.core import limits
from formation_control.controllers import CONTROLLERS, ParameterError
from formation_control.core.input_limits import (
    AliasLimitMixin, check_robot_name, check_run_name, InputLimitError, read_limited_text)
from formation_control.core.trajectories import TRAJECTORIES
from formation_control.core.velocity_command import COMMAND_INTERFACES


class ScenarioError(ValueError):
    """A scenario file is invalid; ``key`` is the dotted path of the offending entry."""

    def __init__(self, key, reason, source=None):
        where = f'{source}: ' if source else ''
        super().__init__(f'{where}{key}: {reason}' if key else f'{where}{reason}')
        self.key = key
        self.reason = reason


_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
        ast.Div: operator.truediv, ast.USub: operator.neg, ast.UAdd: operator.pos}


def _eval_expr(node):
    if isinstance(node, ast.Expression):
        return _eval_expr(node.body)
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
            and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.Name) and node.id == 'pi':
        return math.pi
    if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
        return _OPS[type(node.op)](_eval_expr(node.left), _eval_expr(node.right))
    if isinstance(node, ast.UnaryOp) and type(node.op) in _OPS:
        return _OPS[type(node.op)](_eval_expr(node.operand))
    raise ValueError('not an arithmetic expression of numbers and pi')


def number(value, key, minimum=None, allow_equal=False, expression=False):
    """Return ``value`` as a finite float or raise ScenarioError for ``key``."""
    if isinstance(value, str) and expression:
        try:
            value = _eval_expr(ast.parse(value, mode='eval'))
        except (SyntaxError, ValueError, ZeroDivisionError) as exc:
            raise ScenarioError(key, f'cannot read {value!r} as a number ({exc})') from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(key, f'must be a number, got {value!r}')
    value = float(value)
    if not math.isfinite(value):
        raise ScenarioError(key, f'must be finite, got {value!r}')
    if minimum is not None:
        if allow_equal and value < minimum:
            raise ScenarioError(key, f'must be >= {minimum:g}, got {value:g}')
        if not allow_equal and not value > minimum:
            raise ScenarioError(key, f'must be > {minimum:g}, got {value:g}')
    return value


def _mapping(value, key):
    if not isinstance(value, dict):
        raise ScenarioError(key, f'must be a mapping, got {type(value).__name__}')
    return value


def _only(d, allowed, key):
    for k in d:
        if k not in allowed:
            raise ScenarioError(f'{key}.{k}' if key else str(k),
                                f'unknown key (allowed: {", ".join(sorted(allowed))})')


def _triple(value, key):
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * 3
    if not isinstance(value, list) or len(value) != 3:
        raise ScenarioError(key, f'must be a number or a list [x, y, theta], got {value!r}')
    return tuple(number(v, f'{key}[{i}]') for i, v in enumerate(value))


class RobotSpec:
    """One robot of a scenario (validated). ``leader`` is None for a trajectory leader."""

    def __init__(self, name):
        self.name = name
        self.leader = None
        self.trajectory = None        # (type, {params}) for leaders
        self.tracking_gains = {}
        self.pose = None              # (x, y, theta) once placed
        self.initial_relative = None  # (l, psi, theta) for followers given relative
        self.velocity = (0.0, 0.0)
        self.desired = None           # (l_d, psi_d) for followers
        self.controller = None
        self.gains = {}
        self.limits = limits.DEFAULT_CONTROLLER_LIMITS
        self.body = limits.RobotLimits()   # the base's physical limits and body size
        self.disturbance = {'amplitude': (0.0, 0.0, 0.0), 'frequency': 0.0,
                            'offset': (0.0, 0.0, 0.0), 'phase': 0.0}
        self.fluctuation = None       # explicit (eps_a, eps_b) or None to draw from the seed
        self.odom_timeout = 0.5
        self.respawn = False
        self.schedule = []            # [(t, l_d, psi_d)] formation changes
        self.transition_time = 3.0    # s, minimum-jerk transition to a new target
        self.host = 'local'           # the host its controller runs on (orchestration.hosts)
        self.command_interface = 'accel'   # accel | twist_stamped | twist (command_output)
        self.velocity_limits = (math.inf, math.inf)   # v_max (m/s), omega_max (rad/s)


class Scenario:
    """A validated scenario: global settings and robots in leader-before-follower order."""

    def __init__(self):
        self.name = ''
        self.duration = 30.0
        self.control_period = 0.01
        self.integration_step = 0.001
        self.time_mode = 'lockstep'
        self.seed = 0
        self.fluctuation_range = 0.15
        self.robot_radius = 0.05
        self.slip = True
        self.slip_damping = 0.0       # 1/s, lateral friction; 0 is eq. (2) literally
        self.world_frame = 'world'
        self.velocity_lag = 0.0       # s, first-order lag of velocity-commanded bases
        self.plant = 'unicycle'       # unicycle (unicycle_sim) | mujoco (mujoco_sim)
        self.base = {}                # mujoco: base geometry (plants.mujoco_base.DEFAULTS)
        self.physics_step = 0.0005    # mujoco: MuJoCo's timestep (s)
        self.odom_frames = {}         # frame -> (x, y, theta) in world_frame (real robots)
        self.controllers = {}
        self.robots = {}
        self.record_topics = []
        self.hosts = {}               # host name -> IPv4 address (network namespaces)
        self.network = {}             # the hosts' network: see _parse_hosts
        self.source = None

    @property
    def period_ns(self):
        """Control period in integer nanoseconds (the lockstep clock's tick)."""
        return int(round(self.control_period * 1e9))

    @property
    def substeps(self):
        """RK4 steps per control period."""
        return max(1, int(round(self.control_period / self.integration_step)))

    @property
    def steps(self):
        """Number of control periods in the run."""
        return int(round(self.duration / self.control_period))

    @property
    def leaders(self):
        """Names of the trajectory-driven robots."""
        return [n for n, r in self.robots.items() if r.leader is None]

    @property
    def followers(self):
        """Names of the controlled followers, leaders before their followers."""
        return [n for n, r in self.robots.items() if r.leader is not None]

    def gains_for(self, robot):
        """Return the controller gains of a follower: type defaults < scenario table < robot."""
        spec = self.robots[robot]
        merged = dict(self.controllers.get(spec.controller, {}))
        merged.update(spec.gains)
        return merged

    def with_controller(self, controller, period=None):
        """Return a copy with every follower on ``controller`` (and optionally a new period)."""
        import copy
        other = copy.deepcopy(self)
        if controller not in CONTROLLERS:
            raise ScenarioError('controller', f'unknown controller {controller!r}')
        for spec in other.robots.values():
            if spec.leader is not None:
                spec.controller = controller
                spec.gains = {}
        if period is not None:
            other.control_period = float(period)
            if other.integration_step > other.control_period:
                other.integration_step = other.control_period
        return other


class _UniqueKeyLoader(AliasLimitMixin, yaml.SafeLoader):
    """A SafeLoader that refuses duplicate keys (PyYAML silently keeps the last one).

    It also refuses more than input_limits.MAX_YAML_ALIASES aliases.
    """

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                line = key_node.start_mark.line + 1
                raise ScenarioError(str(key), f'duplicate key at line {line}')
            seen.add(key)
        return super().construct_mapping(node, deep)


_TOP = {'name', 'description', 'duration', 'control_period', 'integration_step', 'time_mode',
        'seed', 'fluctuation_range', 'robot_radius', 'slip', 'slip_damping', 'world_frame',
        'controllers', 'robots', 'record', 'hosts', 'network', 'velocity_lag', 'plant', 'base',
        'physics_step', 'odom_frames', 'body'}
PLANTS = ('unicycle', 'mujoco')
_ROBOT = {'leader', 'trajectory', 'tracking_gains', 'pose', 'initial', 'velocity', 'desired',
          'controller', 'gains', 'limits', 'disturbance', 'fluctuation', 'odom_timeout',
          'respawn', 'schedule', 'transition_time', 'host', 'command_interface', 'body'}
_BODY = {'radius', 'v_max', 'omega_max', 'a_max', 'beta_max', 'accel_time'}


def _ranged(value, key, name, inclusive_low=False, expression=False):
    """Return ``value`` as a float within limits.RANGES[name] or raise ScenarioError."""
    v = number(value, key, expression=expression)
    problem = limits.range_problem(name, v, inclusive_low)
    if problem:
        raise ScenarioError(key, problem)
    return v


def _parse_body(d, key, default, robot_radius):
    """Return the RobotLimits of a ``body`` mapping, missing keys from ``default`` (a dict)."""
    body = dict(default)
    given = _mapping(d, key) if d is not None else {}
    _only(given, _BODY, key)
    for k in ('radius', 'v_max', 'omega_max', 'accel_time', 'a_max', 'beta_max'):
        if k in given:
            body[k] = _ranged(given[k], f'{key}.{k}', 'body_radius' if k == 'radius' else k)
    a_max, beta_max = limits.accel_limits(body['v_max'], body['accel_time'], robot_radius)
    omega_max = body.get('omega_max', body['v_max'] / robot_radius)
    return limits.RobotLimits(body['v_max'], omega_max, body.get('a_max', a_max),
                              body.get('beta_max', beta_max), body['radius'])


def load_scenario(path: Union[str, Path]) -> Scenario:
    """Read and validate a scenario file; raise ScenarioError with the key and reason."""
    try:
        text = read_limited_text(path)
    except InputLimitError as exc:
        raise ScenarioError('', str(exc), path) from None
    except OSError as exc:
        raise ScenarioError('', f'cannot read scenario file: {exc.strerror}', path) from None
    except UnicodeDecodeError as exc:
        raise ScenarioError('', f'not a text file (not UTF-8 at byte {exc.start})', path) \
            from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except ScenarioError as exc:
        raise ScenarioError(exc.key, exc.reason, path) from None
    except InputLimitError as exc:
        raise ScenarioError('', str(exc), path) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark else ''
        # one line: a reader error (a control character, binary data) spans several
        problem = ' '.join(str(getattr(exc, 'problem', None) or exc).split())
        raise ScenarioError('', f'not valid YAML{where}: {problem}', path) from None
    try:
        scenario = parse_scenario(data)
    except ScenarioError as exc:
        raise ScenarioError(exc.key, exc.reason, path) from None
    scenario.source = str(path)
    return scenario


def parse_scenario(data: Dict[str, Any]) -> Scenario:
    """Validate scenario data (already parsed YAML) and return a Scenario."""
    if not isinstance(data, dict):
        raise ScenarioError('', 'a scenario must be a YAML mapping at the top level')
    _only(data, _TOP, '')
    sc = Scenario()
    sc.name = str(data.get('name', 'scenario'))
    try:
        check_run_name(sc.name)
    except InputLimitError as exc:
        raise ScenarioError('name', str(exc)) from None
    sc.duration = number(data.get('duration', sc.duration), 'duration', 0.0)
    sc.control_period = number(data.get('control_period', sc.control_period),
                               'control_period', 0.0)
    default_step = min(sc.integration_step, sc.control_period)
    sc.integration_step = number(data.get('integration_step', default_step),
                                 'integration_step', 0.0)
    if sc.integration_step > sc.control_period * (1 + 1e-9):
        raise ScenarioError('integration_step', 'must not exceed control_period')
    ratio = sc.control_period / sc.integration_step
    if abs(ratio - round(ratio)) > 1e-6:
        raise ScenarioError('integration_step', 'control_period must be a whole multiple of it')
    if sc.duration < sc.control_period:
        raise ScenarioError('duration', 'must be at least one control_period')
    sc.time_mode = data.get('time_mode', sc.time_mode)
    if sc.time_mode not in ('lockstep', 'realtime'):
        raise ScenarioError('time_mode', f"must be 'lockstep' or 'realtime', got "
                                         f'{sc.time_mode!r}')
    seed = data.get('seed', 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ScenarioError('seed', f'must be an integer, got {seed!r}')
    sc.seed = seed
    sc.fluctuation_range = number(data.get('fluctuation_range', sc.fluctuation_range),
                                  'fluctuation_range', 0.0, allow_equal=True)
    if sc.fluctuation_range >= 1.0:
        raise ScenarioError('fluctuation_range', 'must be < 1 (1 + ε must stay positive)')
    sc.robot_radius = _ranged(data.get('robot_radius', sc.robot_radius), 'robot_radius',
                              'robot_radius')
    for key in ('duration', 'control_period', 'integration_step'):
        problem = limits.range_problem(key, getattr(sc, key))
        if problem:
            raise ScenarioError(key, problem)
    if sc.control_period / sc.integration_step > limits.MAX_SUBSTEPS * (1 + 1e-9):
        raise ScenarioError('integration_step', f'at most {limits.MAX_SUBSTEPS} RK4 steps per '
                                                f'control_period, got '
                                                f'{sc.control_period / sc.integration_step:.4g}')
    if not limits.SEED_RANGE[0] <= sc.seed <= limits.SEED_RANGE[1]:
        raise ScenarioError('seed', f'must be a 64-bit signed integer, got {sc.seed}')
    default_body = {'radius': limits.DEFAULT_BODY_RADIUS, 'v_max': limits.DEFAULT_V_MAX,
                    'accel_time': limits.DEFAULT_ACCEL_TIME}
    if data.get('body') is not None:     # defaults of every robot's body
        _parse_body(data['body'], 'body', default_body, sc.robot_radius)   # checks it
        default_body.update({k: float(v) for k, v in data['body'].items()})
    sc.default_body = default_body
    slip = data.get('slip', True)
    if not isinstance(slip, bool):
        raise ScenarioError('slip', f'must be true or false, got {slip!r}')
    sc.slip = slip
    sc.slip_damping = _ranged(data.get('slip_damping', 0.0), 'slip_damping', 'slip_damping',
                              inclusive_low=True)
    sc.velocity_lag = number(data.get('velocity_lag', 0.0), 'velocity_lag', 0.0,
                             allow_equal=True)
    _parse_plant(sc, data)
    frames = _mapping(data.get('odom_frames', {}) or {}, 'odom_frames')
    for frame, pose in frames.items():
        pose = _mapping(pose, f'odom_frames.{frame}')
        _only(pose, {'x', 'y', 'theta'}, f'odom_frames.{frame}')
        sc.odom_frames[str(frame)] = tuple(
            number(pose.get(k, 0.0), f'odom_frames.{frame}.{k}', expression=(k == 'theta'))
            for k in ('x', 'y', 'theta'))
    sc.world_frame = data.get('world_frame', 'world')
    if not isinstance(sc.world_frame, str) or not sc.world_frame:
        raise ScenarioError('world_frame', 'must be a non-empty string')
    _parse_controllers(sc, data.get('controllers', {}) or {})
    robots = data.get('robots')
    if robots is None:
        raise ScenarioError('robots', 'missing: a scenario needs at least one robot')
    _mapping(robots, 'robots')
    if not robots:
        raise ScenarioError('robots', 'must name at least one robot')
    specs = {}
    for name, rdata in robots.items():
        try:
            check_robot_name(name)
        except InputLimitError as exc:
            raise ScenarioError('robots', str(exc)) from None
        specs[name] = _parse_robot(sc, name, _mapping(rdata, f'robots.{name}'))
    sc.robots = _order_and_place(sc, specs)
    if sc.plant == 'mujoco':      # MuJoCo bases take velocity commands
        for name, spec in sc.robots.items():
            if 'command_interface' not in robots[name]:
                spec.command_interface = 'twist_stamped'
            elif spec.command_interface == 'accel':
                raise ScenarioError(f'robots.{name}.command_interface',
                                    'plant mujoco takes velocity commands (twist_stamped or '
                                    "twist), got 'accel'")
    if not sc.leaders:
        raise ScenarioError('robots', 'no robot has a trajectory: one leader is needed')
    record = _mapping(data.get('record', {}) or {}, 'record')
    _only(record, {'topics'}, 'record')
    topics = record.get('topics', []) or []
    if not isinstance(topics, list) or not all(isinstance(t, str) and t.startswith('/')
                                               for t in topics):
        raise ScenarioError('record.topics', 'must be a list of absolute topic names')
    sc.record_topics = topics
    _parse_hosts(sc, data, robots)
    return sc


def _records(value, key, fields):
    """Yield (f'{key}[i]', entry) of a list of mappings that each hold exactly ``fields``."""
    value = value or []
    if not isinstance(value, list):
        raise ScenarioError(key, f'must be a list of {{{", ".join(fields)}}} entries')
    for i, entry in enumerate(value):
        ekey = f'{key}[{i}]'
        entry = _mapping(entry, ekey)
        _only(entry, set(fields), ekey)
        for k in fields:
            if k not in entry:
                raise ScenarioError(f'{ekey}.{k}', 'missing')
        yield ekey, entry


LOCAL_HOST = 'local'
DISCOVERY_MODES = ('multicast', 'peers', 'server')
DEFAULT_SUBNET = '10.201.0.0/24'
_NETWORK = {'subnet', 'simulator', 'recorder', 'discovery', 'discovery_server', 'multicast',
            'partitions'}


def _host_name(value, key, hosts, allow_local=False):
    if allow_local and value == LOCAL_HOST:
        return value
    if not isinstance(value, str) or value not in hosts:
        known = ', '.join(([LOCAL_HOST] if allow_local else []) + list(hosts)) or 'none'
        raise ScenarioError(key, f'unknown host {value!r} (hosts: {known})')
    return value


def _parse_hosts(sc, data, robots):
    """Read ``hosts:``, ``network:`` and each robot's ``host:`` into sc.hosts / sc.network.

    Without ``hosts`` every node runs locally. With them every robot names its host: the
    hosts' network (a bridge between namespaces) is not reachable from the local one.
    """
    hosts = _mapping(data.get('hosts', {}) or {}, 'hosts')
    net = _mapping(data.get('network', {}) or {}, 'network')
    _only(net, _NETWORK, 'network')
    for name, rdata in robots.items():
        if 'host' in rdata:
            sc.robots[name].host = _host_name(rdata['host'], f'robots.{name}.host', hosts,
                                              allow_local=True)
    if not hosts:
        if net:
            raise ScenarioError('network', 'needs hosts: (the network joins them)')
        return
    subnet_text = net.get('subnet', DEFAULT_SUBNET)
    try:
        subnet = ipaddress.IPv4Network(str(subnet_text))
    except ValueError as exc:
        raise ScenarioError('network.subnet', f'not an IPv4 network: {exc}') from None
    if not 16 <= subnet.prefixlen <= 29:
        raise ScenarioError('network.subnet', f'prefix length must be 16..29, got '
                                              f'/{subnet.prefixlen}')
    given = {}
    for name, hdata in hosts.items():
        key = f'hosts.{name}'
        if not isinstance(name, str) or not name.isidentifier() or len(name) > 40:
            raise ScenarioError(key, 'host names must be identifiers (at most 40 characters)')
        if name == LOCAL_HOST:
            raise ScenarioError(key, f'{LOCAL_HOST!r} is this machine; name the host otherwise')
        hdata = _mapping(hdata or {}, key)
        _only(hdata, {'address'}, key)
        if 'address' in hdata:
            try:
                address = ipaddress.IPv4Address(str(hdata['address']))
            except ValueError as exc:
                raise ScenarioError(f'{key}.address', f'not an IPv4 address: {exc}') from None
            if address not in subnet or address in (subnet.network_address,
                                                    subnet.broadcast_address):
                raise ScenarioError(f'{key}.address', f'{address} is not a host address of '
                                                      f'network.subnet {subnet}')
            if address in given.values():
                raise ScenarioError(f'{key}.address', f'{address} is taken by another host')
            given[name] = address
    free = (a for a in subnet.hosts() if a not in given.values())
    for name in hosts:
        if name not in given:
            try:
                given[name] = next(free)
            except StopIteration:
                raise ScenarioError('hosts', f'more hosts than addresses in {subnet}') from None
    sc.hosts = {name: str(given[name]) for name in hosts}
    for name, spec in sc.robots.items():
        if spec.host == LOCAL_HOST:
            what = 'missing' if 'host' not in robots[name] else f'{LOCAL_HOST!r} is not a host'
            raise ScenarioError(f'robots.{name}.host', f'{what}: with hosts every robot names '
                                                       'one of them (local nodes cannot reach '
                                                       'their network)')
    first_leader = sc.robots[sc.leaders[0]].host
    simulator = _host_name(net.get('simulator', first_leader), 'network.simulator', hosts)
    discovery = net.get('discovery', 'multicast')
    if discovery not in DISCOVERY_MODES:
        raise ScenarioError('network.discovery', f'must be one of {", ".join(DISCOVERY_MODES)}'
                                                 f', got {discovery!r}')
    multicast = net.get('multicast')
    if multicast is not None and not isinstance(multicast, bool):
        raise ScenarioError('network.multicast', f'must be true or false, got {multicast!r}')
    if multicast is False and discovery == 'multicast':
        raise ScenarioError('network.multicast', 'false needs discovery: peers or server')
    cuts = []
    for pkey, entry in _records(net.get('partitions'), 'network.partitions',
                                ('host', 'at', 'duration')):
        cuts.append((_host_name(entry['host'], f'{pkey}.host', hosts),
                     number(entry['at'], f'{pkey}.at', 0.0, allow_equal=True),
                     number(entry['duration'], f'{pkey}.duration', 0.0)))
    sc.network = {
        'subnet': str(subnet), 'simulator': simulator,
        'recorder': _host_name(net.get('recorder', simulator), 'network.recorder', hosts),
        'discovery': discovery,
        'discovery_server': _host_name(net.get('discovery_server', simulator),
                                       'network.discovery_server', hosts),
        'multicast': multicast, 'partitions': cuts}


def _parse_plant(sc, data):
    """Read plant, base and physics_step (the MuJoCo base of plant: mujoco)."""
    sc.plant = data.get('plant', 'unicycle')
    if sc.plant not in PLANTS:
        raise ScenarioError('plant', f'must be one of {", ".join(PLANTS)}, got {sc.plant!r}')
    for key in ('base', 'physics_step'):
        if key in data and sc.plant != 'mujoco':
            raise ScenarioError(key, 'only plant: mujoco takes it')
    if sc.plant != 'mujoco':
        return
    base = _mapping(data.get('base', {}) or {}, 'base')
    from formation_control.plants.mujoco_base import check_geometry
    try:
        geometry = check_geometry(base)
    except ValueError as exc:
        key, _, reason = str(exc).partition(': ')
        raise ScenarioError(f'base.{key}', reason) from None
    sc.base = {k: v for k, v in geometry.items() if k in base}
    sc.physics_step = number(data.get('physics_step', sc.physics_step), 'physics_step', 0.0)
    if sc.physics_step > sc.control_period:
        raise ScenarioError('physics_step', 'must not exceed control_period')


def _parse_controllers(sc, table):
    _mapping(table, 'controllers')
    for kind, gains in table.items():
        if kind not in CONTROLLERS:
            raise ScenarioError(f'controllers.{kind}', f'unknown controller (known: '
                                                       f'{", ".join(CONTROLLERS)})')
        gains = _mapping(gains or {}, f'controllers.{kind}')
        try:
            CONTROLLERS[kind].validate(gains)
        except ParameterError as exc:
            raise ScenarioError(f'controllers.{kind}.{exc.name}', exc.reason) from None
        sc.controllers[kind] = dict(gains)


def _parse_robot(sc, name, d):
    key = f'robots.{name}'
    _only(d, _ROBOT, key)
    spec = RobotSpec(name)
    spec.body = _parse_body(d.get('body'), f'{key}.body', sc.default_body, sc.robot_radius)
    has_leader, has_traj = 'leader' in d, 'trajectory' in d
    if has_leader == has_traj:
        raise ScenarioError(key, 'give exactly one of leader (a follower) or trajectory '
                                 '(a leader)')
    if 'disturbance' in d:
        dist = _mapping(d['disturbance'], f'{key}.disturbance')
        _only(dist, {'amplitude', 'frequency', 'offset', 'phase'}, f'{key}.disturbance')
        spec.disturbance = {
            'amplitude': _triple(dist.get('amplitude', 0.0), f'{key}.disturbance.amplitude'),
            'frequency': number(dist.get('frequency', 0.0), f'{key}.disturbance.frequency',
                                0.0, allow_equal=True),
            'offset': _triple(dist.get('offset', 0.0), f'{key}.disturbance.offset'),
            'phase': number(dist.get('phase', 0.0), f'{key}.disturbance.phase',
                            expression=True)}
    if 'fluctuation' in d:
        fl = d['fluctuation']
        if not isinstance(fl, list) or len(fl) != 2:
            raise ScenarioError(f'{key}.fluctuation', 'must be [eps_a, eps_beta]')
        spec.fluctuation = tuple(number(v, f'{key}.fluctuation[{i}]') for i, v in enumerate(fl))
        if any(abs(v) >= 1.0 for v in spec.fluctuation):
            raise ScenarioError(f'{key}.fluctuation', 'entries must be within (-1, 1)')
    if 'velocity' in d:
        vel = _mapping(d['velocity'], f'{key}.velocity')
        _only(vel, {'v', 'omega'}, f'{key}.velocity')
        spec.velocity = (number(vel.get('v', 0.0), f'{key}.velocity.v'),
                         number(vel.get('omega', 0.0), f'{key}.velocity.omega'))
    if 'pose' in d and 'initial' in d:
        raise ScenarioError(key, 'give the initial state as pose or as initial (l, psi), '
                                 'not both')
    if 'pose' in d:
        pose = _mapping(d['pose'], f'{key}.pose')
        _only(pose, {'x', 'y', 'theta'}, f'{key}.pose')
        spec.pose = tuple(number(pose.get(k, 0.0), f'{key}.pose.{k}', expression=(k == 'theta'))
                          for k in ('x', 'y', 'theta'))
    if 'command_interface' in d:
        spec.command_interface = d['command_interface']
        if spec.command_interface not in COMMAND_INTERFACES:
            raise ScenarioError(f'{key}.command_interface',
                                f'must be one of {", ".join(COMMAND_INTERFACES)}, got '
                                f'{spec.command_interface!r}')
    if has_leader:
        # a follower's law clips at a multiple of its base's limits unless given (limits.py)
        k = limits.CONTROLLER_LIMIT_FACTOR
        spec.limits = (k * spec.body.a_max, k * spec.body.beta_max)
    if 'limits' in d:
        lim = _mapping(d['limits'], f'{key}.limits')
        _only(lim, {'a_max', 'beta_max', 'v_max', 'omega_max'}, f'{key}.limits')
        spec.limits = tuple(_limit(lim.get(k, default), f'{key}.limits.{k}')
                            for k, default in zip(('a_max', 'beta_max'), spec.limits))
        spec.velocity_limits = tuple(_limit(lim.get(k, math.inf), f'{key}.limits.{k}')
                                     for k in ('v_max', 'omega_max'))
    if 'respawn' in d:
        if not isinstance(d['respawn'], bool):
            raise ScenarioError(f'{key}.respawn', 'must be true or false')
        spec.respawn = d['respawn']
    if has_traj:
        _parse_leader(spec, d, key)
    else:
        _parse_follower(sc, spec, d, key)
    return spec


def _parse_leader(spec, d, key):
    traj = _mapping(d['trajectory'], f'{key}.trajectory')
    kind = traj.get('type')
    if kind not in TRAJECTORIES:
        raise ScenarioError(f'{key}.trajectory.type', f'must be one of '
                                                      f'{", ".join(TRAJECTORIES)}, got {kind!r}')
    allowed = {'circle': {'v', 'omega'}, 'line': {'v'}, 'figure_eight': {'size', 'period'},
               'waypoints': {'points', 'v'}}[kind]
    params = {}
    for k, v in traj.items():
        if k == 'type':
            continue
        if k not in allowed:
            names = ', '.join(sorted(allowed))
            raise ScenarioError(f'{key}.trajectory.{k}',
                                f'unknown key for a {kind} (allowed: {names})')
        if k == 'points':
            if not isinstance(v, list) or len(v) < 2:
                raise ScenarioError(f'{key}.trajectory.points', 'needs at least two [x, y]')
            pts = []
            for i, p in enumerate(v):
                if not isinstance(p, list) or len(p) != 2:
                    raise ScenarioError(f'{key}.trajectory.points[{i}]', 'must be [x, y]')
                pts.append([number(c, f'{key}.trajectory.points[{i}]') for c in p])
            params[k] = pts
        else:
            minimum = 0.0 if k in ('size', 'period') else None
            params[k] = number(v, f'{key}.trajectory.{k}', minimum)
    spec.trajectory = (kind, params)
    gains = _mapping(d.get('tracking_gains', {}) or {}, f'{key}.tracking_gains')
    _only(gains, {'k_v', 'k_omega', 'k_x', 'k_y', 'k_theta'}, f'{key}.tracking_gains')
    spec.tracking_gains = {k: number(v, f'{key}.tracking_gains.{k}', 0.0)
                           for k, v in gains.items()}
    if spec.pose is None:
        spec.pose = (0.0, 0.0, 0.0)
    for bad in ('desired', 'controller', 'gains', 'initial', 'schedule', 'transition_time'):
        if bad in d:
            raise ScenarioError(f'{key}.{bad}', 'only followers (robots with a leader) take it')


def _parse_follower(sc, spec, d, key):
    leader = d['leader']
    if not isinstance(leader, str):
        raise ScenarioError(f'{key}.leader', f'must be a robot name, got {leader!r}')
    spec.leader = leader
    if 'tracking_gains' in d:
        raise ScenarioError(f'{key}.tracking_gains', 'only leaders take it')
    if 'initial' in d:
        ini = _mapping(d['initial'], f'{key}.initial')
        _only(ini, {'l', 'psi', 'theta'}, f'{key}.initial')
        for k in ('l', 'psi'):
            if k not in ini:
                raise ScenarioError(f'{key}.initial.{k}', 'missing')
        spec.initial_relative = (number(ini['l'], f'{key}.initial.l', 0.0),
                                 number(ini['psi'], f'{key}.initial.psi', expression=True),
                                 number(ini.get('theta', 0.0), f'{key}.initial.theta',
                                        expression=True))
    elif spec.pose is None:
        raise ScenarioError(key, 'a follower needs its initial state: pose or initial (l, psi)')
    if 'desired' not in d:
        raise ScenarioError(f'{key}.desired', 'missing: the desired (l, psi) of the follower')
    des = _mapping(d['desired'], f'{key}.desired')
    _only(des, {'l', 'psi'}, f'{key}.desired')
    for k in ('l', 'psi'):
        if k not in des:
            raise ScenarioError(f'{key}.desired.{k}', 'missing')
    spec.desired = (_ranged(des['l'], f'{key}.desired.l', 'desired_l'),
                    number(des['psi'], f'{key}.desired.psi', expression=True))
    spec.controller = d.get('controller', 'dit_smc_ndob')
    if spec.controller not in CONTROLLERS:
        raise ScenarioError(f'{key}.controller', f'unknown controller {spec.controller!r} '
                                                 f'(known: {", ".join(CONTROLLERS)})')
    spec.gains = dict(_mapping(d.get('gains', {}) or {}, f'{key}.gains'))
    try:
        CONTROLLERS[spec.controller].validate(dict(sc.controllers.get(spec.controller, {}),
                                                   **spec.gains))
    except ParameterError as exc:
        raise ScenarioError(f'{key}.gains.{exc.name}', exc.reason) from None
    if 'odom_timeout' in d:
        spec.odom_timeout = _ranged(d['odom_timeout'], f'{key}.odom_timeout', 'odom_timeout')
    if 'transition_time' in d:
        spec.transition_time = _ranged(d['transition_time'], f'{key}.transition_time',
                                       'transition_time')
    for ekey, entry in _records(d.get('schedule'), f'{key}.schedule', ('t', 'l', 'psi')):
        spec.schedule.append((number(entry['t'], f'{ekey}.t', 0.0, allow_equal=True),
                              number(entry['l'], f'{ekey}.l', 0.0),
                              number(entry['psi'], f'{ekey}.psi', expression=True)))


def _limit(value, key):
    if isinstance(value, str) and value.lower() in ('inf', '.inf'):
        return math.inf
    if isinstance(value, float) and math.isinf(value) and value > 0:
        return math.inf
    return number(value, key, 0.0)


def _order_and_place(sc, specs):
    """Order robots leaders-first, reject unknown leaders and cycles, place relative starts."""
    for name, spec in specs.items():
        if spec.leader is not None and spec.leader not in specs:
            raise ScenarioError(f'robots.{name}.leader', f'unknown robot {spec.leader!r}')
        if spec.leader == name:
            raise ScenarioError(f'robots.{name}.leader', 'a robot cannot follow itself')
    ordered = {}
    remaining = dict(specs)
    while remaining:
        ready = [n for n, s in remaining.items() if s.leader is None or s.leader in ordered]
        if not ready:
            cycle = ' -> '.join(sorted(remaining))
            raise ScenarioError(f'robots.{sorted(remaining)[0]}.leader',
                                f'the leader graph has a cycle among {cycle}')
        for n in ready:
            ordered[n] = remaining.pop(n)
    from formation_control.core.geometry import place_follower
    for spec in ordered.values():
        if spec.initial_relative is not None:
            lx, ly, lth = ordered[spec.leader].pose
            l0, psi0, th0 = spec.initial_relative
            x, y = place_follower(lx, ly, lth, l0, psi0, th0, sc.robot_radius)
            spec.pose = (x, y, th0)
    return ordered
