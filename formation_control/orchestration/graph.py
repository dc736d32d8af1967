"""The run's DDS graph: what it must hold before the start, and the orchestrator's monitor node."""

import os
import struct
import time
from typing import List, Optional, Sequence, Tuple, TYPE_CHECKING

from formation_control.formation import node_params
from formation_control.orchestration.errors import RunError
from formation_control.core.interfaces import FORMATION_TOPICS

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario
    from formation_control.formation.node_params import NodeSpec


def _stamp_ns(raw):
    """Return header.stamp (ns) of a CDR message starting with a header (or a Clock)."""
    fmt = '<iI' if raw[1] == 1 else '>iI'
    sec, nanosec = struct.unpack_from(fmt, raw, 4)
    return sec * 1_000_000_000 + nanosec


def _vector3_stamped(raw):
    """Return (stamp_ns, x, y) of a CDR geometry_msgs/Vector3Stamped."""
    little = raw[1] == 1
    end = '<' if little else '>'
    sec, nanosec, length = struct.unpack_from(end + 'iII', raw, 4)
    pos = 12 + length                 # after the frame_id, relative to the CDR body
    pos = (pos + 7) & ~7
    x, y = struct.unpack_from(end + 'dd', raw, 4 + pos)
    return sec * 1_000_000_000 + nanosec, x, y


def expected_graph(scenario: 'Scenario', plan: Sequence['NodeSpec'], mode: str
                   ) -> List[Tuple[str, str, str]]:
    """Return the connections a run needs, as [(topic, 'pub'|'sub', node fqn)].

    Each robot's odom: the simulator publishes, the robot's own controller and every follower
    of the robot subscribe; each cmd_accel: the robot's controller publishes, the simulator
    subscribes; lockstep: the simulator publishes /clock. The recorder's subscriptions are
    checked separately (recorder_topics).

    Args:
        scenario: the validated scenario.
        plan: the run's NodeSpecs (node_params.node_plan).
        mode: ``lockstep`` or ``realtime``.
    """
    sim = f'/{node_params.sim_node_name(scenario)}'
    controller = {spec.robot: spec.fqn for spec in plan if spec.robot is not None}
    edges = []
    for name, robot in scenario.robots.items():
        edges.append((f'/{name}/odom', 'pub', sim))
        edges.append((f'/{name}/odom', 'sub', controller[name]))
        edges.append((f'/{name}/cmd_accel', 'pub', controller[name]))
        # a velocity-commanded base takes cmd_vel (cmd_accel then only feeds the recorder)
        drive = 'cmd_accel' if getattr(robot, 'command_interface', 'accel') == 'accel' \
            else 'cmd_vel'
        if drive != 'cmd_accel':
            edges.append((f'/{name}/{drive}', 'pub', controller[name]))
        edges.append((f'/{name}/{drive}', 'sub', sim))
        if robot.leader is not None:
            edges.append((f'/{robot.leader}/odom', 'sub', controller[name]))
            for topic in FORMATION_TOPICS:
                edges.append((f'/{name}/formation/{topic}', 'pub', controller[name]))
    if mode == 'lockstep':
        # the controllers may take their time from the odometry stamps instead of /clock
        edges.append(('/clock', 'pub', sim))
    return edges


def recorder_topics(scenario: 'Scenario', mode: str) -> Tuple[List[str], bool]:
    """Return the topics the recorder must be subscribed to before the run starts.

    With ``record.topics`` those topics (the ones that have a publisher); otherwise every
    data topic of the run: odometry, commands, the followers' formation topics, /clock in
    lockstep and the simulator's min_distance (and leaders' paths when they publish one).

    Args:
        scenario: the validated scenario.
        mode: ``lockstep`` or ``realtime``.

    Returns:
        (topics, True if they are the scenario's ``record.topics``).
    """
    if scenario.record_topics:
        return list(scenario.record_topics), True
    topics = []
    for name, robot in scenario.robots.items():
        topics += [f'/{name}/odom', f'/{name}/cmd_accel']
        if getattr(robot, 'command_interface', 'accel') != 'accel':
            topics.append(f'/{name}/cmd_vel')
        if robot.leader is not None:
            topics += [f'/{name}/formation/{t}' for t in FORMATION_TOPICS + ('saturation',)]
        else:
            topics.append(f'/{name}/path')
    topics.append(f'/{node_params.sim_node_name(scenario)}/min_distance')
    if mode == 'lockstep':
        topics.append('/clock')
    return topics, False


class Monitor:
    """The orchestrator's own rclpy node: graph checks, the start call, progress, the end."""

    def __init__(self, scenario: 'Scenario', plan: Sequence['NodeSpec'], mode: str,
                 domain_id: int) -> None:
        import rclpy
        from rclpy.experimental import EventsExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from geometry_msgs.msg import AccelStamped, Vector3Stamped
        from rosgraph_msgs.msg import Clock
        from std_srvs.srv import Trigger

        self._rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(f'formation_run_{os.getpid()}', context=self.context,
                                      start_parameter_services=False)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.scenario, self.plan, self.mode = scenario, plan, mode
        self.edges = expected_graph(scenario, plan, mode)
        self.record_topics, self.explicit_record = recorder_topics(scenario, mode)
        self.recorder = next(s.fqn for s in plan if s.role == 'recorder')
        self.clock_ns = None
        self.clock_wall = None
        self.errors = {}
        self.last_stamp = {}
        self.stamped_topics = ([f'/{f}/formation/error' for f in scenario.followers]
                               or [f'/{n}/cmd_accel' for n in scenario.robots])
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._trigger = Trigger
        self.start_service = f'/{node_params.sim_node_name(scenario)}/start'
        self.client = self.node.create_client(Trigger, self.start_service)
        self._subs = []
        if mode == 'lockstep':
            self._subs.append(self.node.create_subscription(
                Clock, '/clock', self._on_clock,
                QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT), raw=True))
        # Few subscriptions (every reader costs the publishers): the followers' errors show
        # the progress and, with the leaders' commands when there is no follower, tell when
        # the final step has been answered.
        for name in scenario.followers:
            self._subs.append(self.node.create_subscription(
                Vector3Stamped, f'/{name}/formation/error',
                lambda raw, n=name: self._on_error(n, raw), reliable, raw=True))
        if not scenario.followers:
            for name in scenario.robots:
                self._subs.append(self.node.create_subscription(
                    AccelStamped, f'/{name}/cmd_accel',
                    lambda raw, t=f'/{name}/cmd_accel': self._on_stamped(t, raw), reliable,
                    raw=True))

    def _on_clock(self, raw):
        stamp = _stamp_ns(raw)
        if self.clock_ns is None or stamp > self.clock_ns:
            self.clock_ns = stamp
            self.clock_wall = time.monotonic()

    def _on_error(self, name, raw):
        self.errors[name] = values = _vector3_stamped(raw)
        self._seen(f'/{name}/formation/error', values[0])

    def _on_stamped(self, topic, raw):
        self._seen(topic, _stamp_ns(raw))

    def _seen(self, topic, stamp):
        if stamp > self.last_stamp.get(topic, -1):
            self.last_stamp[topic] = stamp

    def all_stamped(self, stamp_ns: int) -> bool:
        """Tell whether the watched topics (errors, or commands) have reached ``stamp_ns``."""
        return all(self.last_stamp.get(t, -1) >= stamp_ns for t in self.stamped_topics)

    def spin(self, seconds: float = 0.05) -> None:
        """Run callbacks for up to ``seconds``."""
        self.executor.spin_once(timeout_sec=seconds)

    def _endpoints(self, topic, kind):
        infos = (self.node.get_publishers_info_by_topic(topic) if kind == 'pub'
                 else self.node.get_subscriptions_info_by_topic(topic))
        return {f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in infos}

    def missing(self) -> List[str]:
        """Return what the graph still lacks, as readable lines ([] when connected)."""
        cache = {}

        def endpoints(topic, kind):
            if (topic, kind) not in cache:
                cache[topic, kind] = self._endpoints(topic, kind)
            return cache[topic, kind]

        lines = []
        for topic, kind, fqn in self.edges:
            if fqn not in endpoints(topic, kind):
                verb = 'publishing' if kind == 'pub' else 'subscribed to'
                lines.append(f'{fqn} {verb} {topic}')
        for topic in self.record_topics:
            if topic.endswith('/min_distance') or topic.endswith('/path') \
                    or self.explicit_record:
                if not endpoints(topic, 'pub'):
                    continue    # optional topic that nobody publishes: nothing to record
            if self.recorder not in endpoints(topic, 'sub'):
                lines.append(f'{self.recorder} subscribed to {topic}')
        if not self.client.service_is_ready():
            lines.append(f'the service {self.start_service}')
        return lines

    def call_start(self, timeout: float = 10.0) -> str:
        """Call /unicycle_sim/start until it starts; RunError if it refuses or times out.

        The simulator answers 'waiting for ...' while its writers have not matched every
        subscription the run needs (node_params.start_subscribers): ask again until they have.

        Args:
            timeout: the longest wait in s.

        Returns:
            The simulator's answer once it started.
        """
        deadline = time.monotonic() + timeout
        while True:
            future = self.client.call_async(self._trigger.Request())
            while not future.done():
                if time.monotonic() > deadline:
                    raise RunError(f'{self.start_service} did not answer within '
                                   f'{timeout:g} s')
                self.spin(0.05)
            response = future.result()
            if response.success:
                return response.message
            if not response.message.startswith('waiting for '):
                raise RunError(f'{self.start_service} refused to start: {response.message}')
            if time.monotonic() > deadline:
                raise RunError(f'{self.start_service} still {response.message} after '
                               f'{timeout:g} s')
            self.spin(0.05)

    def max_errors(self) -> Optional[Tuple[float, float]]:
        """Return (max |e_l|, max |e_ψ|) over the followers' latest errors (None if none)."""
        if not self.errors:
            return None
        return (max(abs(e[1]) for e in self.errors.values()),
                max(abs(e[2]) for e in self.errors.values()))

    def close(self) -> None:
        """Stop the executor and destroy the monitor node and its context (best effort)."""
        try:
            self.executor.shutdown(timeout_sec=1.0)
        except Exception:  # noqa: BLE001 - best effort at exit
            pass
        try:
            self.node.destroy_node()
        finally:
            if self.context.ok():
                self._rclpy.shutdown(context=self.context)
