"""From a Scenario to the ROS parameters of every node of a run (pure: no rclpy).

``node_plan(scenario, mode)`` lists the processes of a formation run — the simulator, one
``leader_trajectory`` per leader, one ``follower_controller`` per follower and the recorder —
each with its module, namespace and ROS parameters (the node contract's names). The parameter
values are the scenario's own floats, untouched, so a lockstep run computes exactly what the
offline loop (formation_control.formation.closed_loop) computes.

``params_file_text(params)`` renders one ROS 2 parameters file keyed ``/**:`` (it applies to
the node whatever its namespace). Floats are written with ``repr`` — the shortest text that
reads back as the same double — in a form both rcl's parser and YAML 1.1 read as a float
(``1.0e-05``, ``.inf``). Empty lists are left out: rcl cannot type an empty sequence and every
node treats a missing list parameter as empty.
"""

import inspect
import json
import math
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, TYPE_CHECKING, Union

from formation_control.controllers import CONTROLLERS
from formation_control.core.follower import Follower
from formation_control.core.trajectories import LeaderController, TRAJECTORIES
from formation_control.core.interfaces import MODES

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario

Params = Dict[str, Any]     # ROS parameter name -> value (bool, int, float, str or a list)

SIM_NODE = 'unicycle_sim'
LEADER_NODE = 'leader_trajectory'
FOLLOWER_NODE = 'follower_controller'
RECORDER_NODE = 'recorder'

MUJOCO_SIM_NODE = 'mujoco_sim'
MODULES = {
    'sim': 'sim_nodes.simulator_node',
    'mujoco_sim': 'sim_nodes.mujoco_node',
    'leader': 'formation_control.nodes.leader_trajectory',
    'follower': 'formation_control.nodes.follower_controller',
    'recorder': 'formation_control.nodes.recorder',
}


class NodeSpec:
    """One process of a run: what to start and with which parameters.

    ``label`` names its params and log files, ``role`` is sim/leader/follower/recorder,
    ``robot`` the robot it drives (None for the simulator and the recorder), ``namespace`` its
    ROS namespace ('' = root), ``node_name`` the node's name, ``params`` its ROS parameters and
    ``respawn`` whether the orchestrator restarts it when it dies.
    """

    def __init__(self, label: str, role: str, node_name: str, params: Params,
                 robot: Optional[str] = None, namespace: str = '', respawn: bool = False,
                 module_key: Optional[str] = None) -> None:
        self.label = label
        self.module_key = module_key or role
        self.role = role
        self.node_name = node_name
        self.params = params
        self.robot = robot
        self.namespace = namespace
        self.respawn = respawn

    @property
    def module(self) -> str:
        """The Python module run with ``python -m``."""
        return MODULES[self.module_key]

    @property
    def fqn(self) -> str:
        """The node's fully qualified name, e.g. ``/robot2/follower_controller``."""
        return f'{self.namespace}/{self.node_name}'

    def __repr__(self) -> str:
        return f'NodeSpec({self.label!r}, {self.fqn!r})'


def _floats(values: Iterable[float]) -> List[float]:
    return [float(v) for v in values]


def _defaults(func: Callable) -> Dict[str, Any]:
    """Return {parameter: default} of a callable's keyword parameters."""
    return {name: p.default for name, p in inspect.signature(func).parameters.items()
            if p.default is not inspect.Parameter.empty}


def sim_time_params(mode: str) -> Params:
    """Return ``{'use_sim_time': mode == 'lockstep'}``, every node's clock setting.

    Args:
        mode: ``lockstep`` or ``realtime``.

    Raises:
        ValueError: ``mode`` is not one of interfaces.MODES.
    """
    if mode not in MODES:
        raise ValueError(f'mode must be one of {", ".join(MODES)}, got {mode!r}')
    return {'use_sim_time': mode == 'lockstep'}


def controller_clock_params(mode: str) -> Params:
    """Return the controllers' time settings: in lockstep their clock follows the stamps.

    ``clock_from_odom`` replaces a controller's /clock subscription by the odometry stamps
    (which carry the step's /clock value): one received message less per node and step.

    Args:
        mode: ``lockstep`` or ``realtime``.

    Returns:
        ``use_sim_time`` and ``clock_from_odom``.

    Raises:
        ValueError: an unknown mode.
    """
    params = sim_time_params(mode)
    params['clock_from_odom'] = mode == 'lockstep'
    return params


def start_subscribers(scenario: 'Scenario', mode: str) -> Dict[str, int]:
    """Return the subscriptions the simulator's writers must match before it starts.

    A robot's odometry: its own controller, every follower of the robot and the recorder (if
    it records the topic). /clock in lockstep: the recorder's time source, its recording (if
    recorded) and the orchestrator's monitor. The simulator counts its writers' matches, so
    no first message is published before every reader can receive it.

    Args:
        scenario: the validated scenario.
        mode: ``lockstep`` or ``realtime``.

    Returns:
        {topic: number of subscriptions}.
    """
    recorded = set(scenario.record_topics)

    def recorder(topic: str) -> int:
        return 1 if not recorded or topic in recorded else 0
    counts = {}
    for name in scenario.robots:
        topic = f'/{name}/odom'
        followers = sum(1 for spec in scenario.robots.values() if spec.leader == name)
        counts[topic] = 1 + followers + recorder(topic)
    if mode == 'lockstep':
        counts['/clock'] = 2 + recorder('/clock')
    return counts


def sim_node_name(scenario: 'Scenario') -> str:
    """Return the simulator node of the scenario's plant: unicycle_sim or mujoco_sim."""
    return MUJOCO_SIM_NODE if getattr(scenario, 'plant', 'unicycle') == 'mujoco' else SIM_NODE


def sim_params(scenario: 'Scenario', mode: str) -> Params:
    """Return the simulator's parameters (the orchestrator starts it with autostart false).

    Args:
        scenario: the validated scenario.
        mode: ``lockstep`` or ``realtime``.

    Returns:
        The parameters, per robot under ``<robot>.`` (pose in m and rad, limits in SI units).
    """
    subscribers = start_subscribers(scenario, mode)
    params = sim_time_params(mode)
    params.update({
        'robots': list(scenario.robots),
        'mode': mode,
        'model': 'dynamic',
        'control_period': float(scenario.control_period),
        'integration_step': float(scenario.integration_step),
        'duration': float(scenario.duration),
        'seed': int(scenario.seed),
        'fluctuation_range': float(scenario.fluctuation_range),
        'slip': bool(scenario.slip),
        'slip_damping': float(scenario.slip_damping),
        'world_frame': scenario.world_frame,
        'autostart': False,
        'velocity_lag': float(scenario.velocity_lag),
    })
    if '/clock' in subscribers:
        params['clock_subscribers'] = subscribers['/clock']
    for name, spec in scenario.robots.items():
        dist = spec.disturbance
        params[f'{name}.pose'] = _floats(spec.pose)
        params[f'{name}.velocity'] = _floats(spec.velocity)
        params[f'{name}.disturbance_amplitude'] = _floats(dist['amplitude'])
        params[f'{name}.disturbance_frequency'] = float(dist['frequency'])
        params[f'{name}.disturbance_phase'] = float(dist['phase'])
        params[f'{name}.disturbance_offset'] = _floats(dist['offset'])
        if spec.fluctuation is not None:   # else: drawn by the sim from (seed, name)
            params[f'{name}.fluctuation'] = _floats(spec.fluctuation)
        body = spec.body
        params[f'{name}.v_max'] = float(body.v_max)
        params[f'{name}.omega_max'] = float(body.omega_max)
        params[f'{name}.a_max'] = float(body.a_max)
        params[f'{name}.beta_max'] = float(body.beta_max)
        params[f'{name}.body_radius'] = float(body.body_radius)
        params[f'{name}.controlled'] = True
        params[f'{name}.command_interface'] = spec.command_interface
        params[f'{name}.odom_subscribers'] = subscribers[f'/{name}/odom']
    if getattr(scenario, 'plant', 'unicycle') == 'mujoco':
        params['physics_step'] = float(scenario.physics_step)
        for key, value in scenario.base.items():
            params[f'base.{key}'] = _floats(value) if isinstance(value, (list, tuple)) \
                else float(value)
    return params


def leader_params(scenario: 'Scenario', name: str, mode: str) -> Params:
    """Return the leader_trajectory parameters of leader ``name``.

    Every trajectory and tracking parameter is written, the ones the scenario leaves out with
    the core's defaults, so the node cannot fall back on defaults of its own.

    Args:
        scenario: the validated scenario.
        name: a leader of it.
        mode: ``lockstep`` or ``realtime``.

    Returns:
        The node's parameters.

    Raises:
        ValueError: ``name`` is a follower.
    """
    spec = scenario.robots[name]
    if spec.leader is not None:
        raise ValueError(f'{name} is a follower, not a leader')
    kind, traj = spec.trajectory
    params = controller_clock_params(mode)
    params.update({
        'mode': mode,
        'control_period': float(scenario.control_period),
        'odom_timeout': float(spec.odom_timeout),
        'world_frame': scenario.world_frame,
        'path_duration': float(scenario.duration),
        'trajectory.type': kind,
        'trajectory.start_pose': _floats(spec.pose),
    })
    params.update(command_params(spec, scenario))
    params['a_max'] = float(spec.limits[0])
    params['beta_max'] = float(spec.limits[1])
    defaults = {k: v for k, v in _defaults(TRAJECTORIES[kind].__init__).items()
                if k not in ('x0', 'y0', 'theta0')}
    for key, default in defaults.items():
        value = traj.get(key, default)
        if key == 'points':
            params['trajectory.points'] = [float(c) for p in value for c in p]
        else:
            params[f'trajectory.{key}'] = float(value)
    for key, default in _defaults(LeaderController.__init__).items():
        params[f'tracking_gains.{key}'] = float(spec.tracking_gains.get(key, default))
    return params


def command_params(spec: Any, scenario: Optional['Scenario'] = None) -> Params:
    """Return a controller's command_interface, v_max, omega_max (and odom_frames) parameters.

    Args:
        spec: the robot's scenario.RobotSpec.
        scenario: its scenario, for ``odom_frames`` (None: none).

    Returns:
        The parameters (v_max in m/s, omega_max in rad/s, frame offsets in m and rad).
    """
    params = {'command_interface': spec.command_interface,
              'v_max': float(spec.velocity_limits[0]),
              'omega_max': float(spec.velocity_limits[1])}
    frames = getattr(scenario, 'odom_frames', None)
    if frames:
        params['odom_frames'] = list(frames)
        params['odom_frame_offsets'] = [float(v) for pose in frames.values() for v in pose]
    return params


def gain_params(kind: str, gains: Dict[str, Any]) -> Params:
    """Return ``gains.<name>`` ROS parameters for a controller's full, validated gain set.

    Pairs become double arrays, odd pairs integer arrays, floats doubles, bools bools.

    Args:
        kind: a key of controllers.CONTROLLERS.
        gains: the scenario's gains for it (missing ones take the defaults).

    Returns:
        {``gains.<name>``: value} for every gain of the law.

    Raises:
        ParameterError: a gain is unknown or out of range (the law's ``validate``).
    """
    cls = CONTROLLERS[kind]
    full = cls.validate(gains)
    out = {}
    for name, (ptype, _, _) in cls.spec.items():
        value = full[name]
        if ptype == 'pair':
            value = _floats(value)
        elif ptype == 'odd_pair':
            value = [int(v) for v in value]
        elif ptype == 'float':
            value = float(value)
        else:
            value = bool(value)
        out[f'gains.{name}'] = value
    return out


def follower_params(scenario: 'Scenario', name: str, mode: str) -> Params:
    """Return the follower_controller parameters of follower ``name``.

    Args:
        scenario: the validated scenario.
        name: a follower of it.
        mode: ``lockstep`` or ``realtime``.

    Returns:
        The node's parameters (lengths in m, angles in rad, times in s).

    Raises:
        ValueError: ``name`` is a leader.
    """
    spec = scenario.robots[name]
    if spec.leader is None:
        raise ValueError(f'{name} is a leader, not a follower')
    params = controller_clock_params(mode)
    params.update({
        'leader': spec.leader,
        'desired_l': float(spec.desired[0]),
        'desired_psi': float(spec.desired[1]),
        'controller': spec.controller,
        'control_period': float(scenario.control_period),
        'robot_radius': float(scenario.robot_radius),
        'a_max': float(spec.limits[0]),
        'beta_max': float(spec.limits[1]),
        'odom_timeout': float(spec.odom_timeout),
        'v_max': float(spec.body.v_max),
        'omega_max': float(spec.body.omega_max),
        'l_min': float(_defaults(Follower.__init__)['l_min']),
        'mode': mode,
        'world_frame': scenario.world_frame,
    })
    params.update(command_params(spec, scenario))
    params['transition_time'] = float(getattr(spec, 'transition_time', 3.0))
    schedule = list(getattr(spec, 'schedule', []) or [])
    if schedule:      # formation changes: parallel arrays, one entry per change
        params['schedule.t'] = [float(t) for t, _, _ in schedule]
        params['schedule.l'] = [float(l_d) for _, l_d, _ in schedule]
        params['schedule.psi'] = [float(p) for _, _, p in schedule]
    params.update(gain_params(spec.controller, scenario.gains_for(name)))
    return params


def recorder_topics(scenario: 'Scenario') -> List[str]:
    """Return the topics the recorder is told to record ([] = every topic)."""
    return list(scenario.record_topics)


def recorder_params(scenario: 'Scenario', mode: str, output: Union[str, Path],
                    compression: Optional[str] = None) -> Params:
    """Return the recorder parameters: bag directory ``output`` and the scenario's topics."""
    params = sim_time_params(mode)
    params['output'] = str(output)
    topics = recorder_topics(scenario)
    if topics:
        params['topics'] = topics
    if compression is not None:
        params['compression'] = str(compression)
    return params


def node_plan(scenario: 'Scenario', mode: str, bag_dir: Union[str, Path],
              compression: Optional[str] = None) -> List[NodeSpec]:
    """Return the processes of a run in start order: simulator, leaders, followers, recorder.

    Args:
        scenario: the validated scenario.
        mode: ``lockstep`` or ``realtime``.
        bag_dir: the recorder's output directory.
        compression: the recorder's chunk compression, or None for its default.

    Returns:
        One NodeSpec per process.
    """
    sim = sim_node_name(scenario)
    plan = [NodeSpec(sim, 'sim', sim, sim_params(scenario, mode),
                     module_key='mujoco_sim' if sim == MUJOCO_SIM_NODE else 'sim')]
    for name in scenario.leaders:
        plan.append(NodeSpec(f'{name}_{LEADER_NODE}', 'leader', LEADER_NODE,
                             leader_params(scenario, name, mode), robot=name,
                             namespace=f'/{name}', respawn=scenario.robots[name].respawn))
    for name in scenario.followers:
        plan.append(NodeSpec(f'{name}_{FOLLOWER_NODE}', 'follower', FOLLOWER_NODE,
                             follower_params(scenario, name, mode), robot=name,
                             namespace=f'/{name}', respawn=scenario.robots[name].respawn))
    plan.append(NodeSpec(RECORDER_NODE, 'recorder', RECORDER_NODE,
                         recorder_params(scenario, mode, bag_dir, compression)))
    return plan


# --- the params file ----------------------------------------------------------------------

def format_float(value: float) -> str:
    """Return ``value`` as YAML text that reads back as exactly the same double.

    ``repr`` is the shortest round-tripping form; a dot is added to exponent forms
    (``1e-05`` → ``1.0e-05``) because YAML 1.1 readers (PyYAML) need one, and the special
    values use YAML's spelling (rcl reads ``.inf``, ``-.inf``, ``.nan``).

    Args:
        value: the number.

    Returns:
        Its YAML text, e.g. ``1.0e-05``, ``0.1``, ``.inf``.
    """
    value = float(value)
    if math.isnan(value):
        return '.nan'
    if math.isinf(value):
        return '.inf' if value > 0 else '-.inf'
    text = repr(value)
    if 'e' in text:
        mantissa, exponent = text.split('e')
        if '.' not in mantissa:
            mantissa += '.0'
        if exponent[0] not in '+-':
            exponent = '+' + exponent
        text = f'{mantissa}e{exponent}'
    return text


def format_value(value: Any) -> str:
    """Return one parameter value as YAML flow text (lists on one line).

    Args:
        value: a bool, int, float, str or a list of them.

    Raises:
        TypeError: a type a ROS parameter cannot have.
    """
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return format_float(value)
    if isinstance(value, str):
        return json.dumps(value)   # a JSON string is a YAML double-quoted scalar
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(format_value(v) for v in value) + ']'
    raise TypeError(f'cannot write a parameter of type {type(value).__name__}')


def params_file_dict(params: Params) -> Dict[str, Any]:
    """Return the params file content as a dict: ``{'/**': {'ros__parameters': params}}``."""
    return {'/**': {'ros__parameters': {k: v for k, v in params.items()
                                        if not (isinstance(v, (list, tuple)) and not v)}}}


def params_file_text(params: Params, comment: Optional[str] = None) -> str:
    """Return the text of a ROS 2 parameters file keyed ``/**:`` holding ``params``."""
    lines = []
    if comment:
        lines += [f'# {line}' if line else '#' for line in comment.splitlines()]
    lines += ['/**:', '  ros__parameters:']
    for key, value in params_file_dict(params)['/**']['ros__parameters'].items():
        lines.append(f'    {key}: {format_value(value)}')
    return '\n'.join(lines) + '\n'
