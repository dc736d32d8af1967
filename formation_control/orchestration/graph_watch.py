"""Watch a run's ROS graph while it runs: foreign publishers and other runs fail it at once.

formation-run's monitor node looks at the graph every ``PERIOD`` seconds (from the start of the
nodes to their stop) and reports the first of:

* a publisher on a robot's command topic (``/<robot>/cmd_accel``, ``/<robot>/cmd_vel``) other
  than that robot's own controller, or a second publisher with the controller's name (a rogue
  controller can drive the robot anywhere);
* a node that is not one of the run's (by fully qualified name) publishing on any of the run's
  topics (``/<robot>/...``, ``/clock``, ``/unicycle_sim/...``);
* a second node with the name of one of the run's nodes, or another formation-run's monitor
  node: another run on the same ROS_DOMAIN_ID, whose data would mix with this run's.

Foreign nodes that only subscribe (``ros2 topic echo``, a plotter) are noted once and allowed.
A node that was respawned may appear twice until DDS drops its dead predecessor (its lease),
so duplicates of a respawned node's name are tolerated. The graph calls used are the monitor
node's own cached view (no network traffic): ~0.1 ms per robot and check.
"""

import os
import time
from typing import Callable, Collection, Optional, Sequence, TYPE_CHECKING

from formation_control.core.interfaces import COMMAND_TOPICS, UNKNOWN_NODE_NAME

if TYPE_CHECKING:
    from rclpy.node import Node

    from formation_control.formation.scenario import Scenario
    from formation_control.formation.node_params import NodeSpec

PERIOD = 0.2          # s between two looks: a rogue publisher is reported within ~0.2 s
MONITOR_PREFIX = 'formation_run_'
NAME_WAIT = 1.0       # s to wait for the name of such a publisher before reporting it anyway


def _fqn(name, namespace):
    return f'{namespace.rstrip("/")}/{name}'


class GraphWatch:
    """Checks of one run's graph (see the module docstring)."""

    def __init__(self, node: 'Node', plan: Sequence['NodeSpec'], scenario: 'Scenario',
                 say: Optional[Callable[[str], None]] = None) -> None:
        self.node = node
        self.own = _fqn(node.get_name(), node.get_namespace())
        self.expected = {spec.fqn for spec in plan} | {self.own}
        self.controller = {spec.robot: spec.fqn for spec in plan if spec.robot is not None}
        self.command_topics = {f'/{robot}/{kind}': robot
                               for robot in scenario.robots for kind in COMMAND_TOPICS}
        self.prefixes = tuple(f'/{robot}/' for robot in scenario.robots) + (
            '/unicycle_sim/',)
        self.say = say or (lambda text: None)
        self.noted = set()
        self.unnamed = {}     # topic: when a publisher without a node name was first seen
        self.next_check = 0.0

    def run_topic(self, topic: str) -> bool:
        """Tell whether ``topic`` is one of the run's topics."""
        return topic == '/clock' or topic.startswith(self.prefixes)

    def check(self, tolerated: Collection[str] = (), now: Optional[float] = None
              ) -> Optional[str]:
        """Return a one-line problem, or None; looks at most every PERIOD s.

        Args:
            tolerated: fully qualified names that may appear twice (respawned nodes).
        """
        now = time.monotonic() if now is None else now
        if now < self.next_check:
            return None
        self.next_check = now + PERIOD
        return self.command_problem(tolerated, now) or self.node_problem(tolerated)

    def command_problem(self, tolerated: Collection[str] = (), now: Optional[float] = None
                        ) -> Optional[str]:
        """Return the first foreign or duplicate publisher on a robot's command topic."""
        now = time.monotonic() if now is None else now
        for topic, robot in self.command_topics.items():
            infos = self.node.get_publishers_info_by_topic(topic)
            names = [_fqn(i.node_name, i.node_namespace) for i in infos]
            own = self.controller.get(robot)
            foreign = [n for n in names if n != own]
            if foreign and all(UNKNOWN_NODE_NAME in n for n in foreign):
                # the endpoint is discovered before its node's name (at the start, and again
                # when a controller is respawned): wait a little for the name
                first = self.unnamed.setdefault(topic, now)
                if now - first < NAME_WAIT:
                    continue
            else:
                self.unnamed.pop(topic, None)   # named: the next unnamed one waits afresh
            if not infos:
                continue
            if foreign:
                who = ('a node whose name is not known' if UNKNOWN_NODE_NAME in foreign[0]
                       else foreign[0])
                return (f'an unexpected publisher on {topic}: {who} (only {own} may '
                        f'command {robot}); the run is stopped')
            if len(names) > 1 and own not in tolerated:
                return (f'{len(names)} publishers named {own} on {topic} (a second controller '
                        f'of {robot}, or another run on this ROS_DOMAIN_ID); the run is stopped')
        return None

    def node_problem(self, tolerated: Collection[str] = ()) -> Optional[str]:
        """Return a problem with the nodes: another run, or a foreign node publishing ours."""
        seen = {}
        for name, namespace in self.node.get_node_names_and_namespaces():
            fqn = _fqn(name, namespace)
            seen[fqn] = seen.get(fqn, 0) + 1
        domain = os.environ.get('ROS_DOMAIN_ID', '?')
        for fqn, count in seen.items():
            if fqn == self.own:
                continue
            if fqn.lstrip('/').startswith(MONITOR_PREFIX) and fqn.count('/') == 1:
                return (f'another formation-run ({fqn}) is on ROS_DOMAIN_ID={domain}: the two '
                        "runs' data would mix; the run is stopped")
            if fqn in self.expected:
                if count > 1 and fqn not in tolerated:
                    return (f'{count} nodes named {fqn} on ROS_DOMAIN_ID={domain} (another run '
                            "on this domain): the runs' data would mix; the run is stopped")
                continue
            name, _, namespace = fqn[::-1].partition('/')
            name, namespace = name[::-1], namespace[::-1] or '/'
            try:
                published = self.node.get_publisher_names_and_types_by_node(name, namespace)
            except Exception:  # noqa: BLE001 - the node left between the two calls
                continue
            ours = sorted(t for t, _ in published if self.run_topic(t))
            if ours:
                return (f'an unexpected node {fqn} publishes on the run\'s topic '
                        f'{ours[0]}; the run is stopped')
            if fqn not in self.noted:
                self.noted.add(fqn)
                self.say(f'note: node {fqn} (not of this run) is on ROS_DOMAIN_ID={domain}; it '
                         "publishes nothing of the run's")
        return None
