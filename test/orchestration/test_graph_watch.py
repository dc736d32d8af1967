"""The run's graph is watched (doc/input_and_shutdown_faults.md): rogue publishers, other runs.

* A foreign publisher on a robot's command topic, a second node with a run node's name (another
  run's simulator or controller) or a foreign node publishing one of the run's topics, started
  while a real lockstep run steps, ends the run with exit 1 and the reason.
* ``--domain-id N`` held by another formation-run, or with a publisher already on N: exit 2,
  one line, nothing started; two runs started at once with the same id: one is refused.
* The automatic pick hands distinct ids to processes that start together; an exported
  ROS_DOMAIN_ID is the run's domain.

ROS_DOMAIN_IDs from the domain_id fixture (test/conftest.py).
"""

import json
import os
import re
import subprocess
import sys
import time

import pytest

from formation_control.orchestration import domains
from formation_control.orchestration import graph_watch

from support.paths import PAPER
from support.runs import assert_nothing_left, Orchestrator, run_env

rclpy = pytest.importorskip('rclpy', reason='the DDS tests need rclpy')


class Intruder:
    """A test-side node on the run's domain: follows /clock, may publish on one topic."""

    def __init__(self, domain_id, name='intruder', namespace='/'):
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, namespace=namespace, context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.t = 0.0
        self.publisher = None
        self.node.create_subscription(
            Clock, '/clock', self._on_clock,
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))

    def _on_clock(self, msg):
        self.t = max(self.t, msg.clock.sec + msg.clock.nanosec * 1e-9)

    def wait_for(self, seconds, timeout, proc):
        deadline = time.monotonic() + timeout
        while self.t < seconds:
            assert proc.poll() is None, 'formation-run ended early: ' + proc.stderr.read()
            assert time.monotonic() < deadline, f'/clock did not reach {seconds} s'
            self.executor.spin_once(timeout_sec=0.1)

    def publish_until_exit(self, topic, msg_type, proc, timeout):
        """Publish ``msg_type()`` on ``topic`` at 20 Hz until ``proc`` ends."""
        self.publisher = self.node.create_publisher(msg_type, topic, 10)
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            self.publisher.publish(msg_type())
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def _types():
    from geometry_msgs.msg import AccelStamped, Twist
    from nav_msgs.msg import Odometry
    return {'AccelStamped': AccelStamped, 'Twist': Twist, 'Odometry': Odometry}


@pytest.mark.parametrize('name, namespace, topic, kind, reason', [
    ('rogue', '/', '/robot2/cmd_accel', 'AccelStamped',
     r'an unexpected publisher on /robot2/cmd_accel: /rogue \(only '
     r'/robot2/follower_controller may command robot2\)'),
    ('rogue', '/robot3', '/robot3/cmd_vel', 'Twist',
     'an unexpected publisher on /robot3/cmd_vel: /robot3/rogue'),
    ('follower_controller', '/robot2', '/robot2/cmd_accel', 'AccelStamped',
     r'2 publishers named /robot2/follower_controller on'),
    ('unicycle_sim', '/', '/robot1/odom', 'Odometry',
     r'2 nodes named /unicycle_sim on ROS_DOMAIN_ID={domain} \(another run on this domain\)'),
    ('plotter', '/', '/robot1/odom', 'Odometry',
     "an unexpected node /plotter publishes on the run's topic /robot1/odom"),
])
def test_an_intruder_during_the_run_fails_it(launcher, name, namespace, topic, kind, reason,
                                             domain_id):
    domain = domain_id
    reason = reason.replace('{domain}', str(domain))
    duration = 30.0
    orch = launcher([PAPER, '--duration', duration, '--domain-id', domain, '--quiet'])
    watch = Intruder(domain, 'test_watch')      # subscribes only: allowed
    try:
        watch.wait_for(0.5, timeout=90, proc=orch.proc)
        at = watch.t
    finally:
        watch.close()
    intruder = Intruder(domain, name, namespace)   # named as a run node: only now
    try:
        intruder.publish_until_exit(topic, _types()[kind], orch.proc, timeout=60)
    finally:
        intruder.close()
    code, out, err = orch.wait(60)
    assert code == 1, err
    # a foreign endpoint can show in the graph before its node's name does (seen under load
    # for over a second): it is reported at once, as a publisher of unknown name
    if topic.endswith(('/cmd_accel', '/cmd_vel')):
        reason = (f'({reason}|an unexpected publisher on {re.escape(topic)}: a node whose '
                  'name is not known)')
    assert re.search(reason, err), err
    assert 'Traceback' not in err
    metrics = json.loads((orch.run_dir() / 'metrics.json').read_text())
    assert re.search(reason, metrics['failure'])
    stopped_at = float(metrics['failure'].rsplit('at t = ', 1)[1].split()[0])
    assert at <= stopped_at < duration, (at, stopped_at)    # during the run, not at its end
    assert_nothing_left(orch.out_dir)


def test_a_domain_held_by_another_run_is_refused(launcher, domain_id):
    lease = domains.acquire(domain_id)
    try:
        orch = launcher([PAPER, '--duration', 1.0, '--domain-id', domain_id, '--quiet'])
        code, out, err = orch.wait(60)
    finally:
        lease.release()
    assert code == 2, err
    assert err.strip() == (f'formation-run: error: --domain-id {domain_id} is in use by another '
                           f'formation-run (pid {os.getpid()}); choose another id or leave it '
                           'out for a free one')
    assert not orch.out_dir.exists()


def test_a_domain_with_a_publisher_is_refused(launcher, domain_id):
    from std_msgs.msg import String
    talker = Intruder(domain_id, 'talker')
    publisher = talker.node.create_publisher(String, '/chatter', 10)
    publisher.publish(String(data='hello'))
    try:
        orch = launcher([PAPER, '--duration', 1.0, '--domain-id', domain_id, '--quiet'])
        code, out, err = orch.wait(60)
    finally:
        talker.close()
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert f'--domain-id {domain_id} is in use: /talker publishes /chatter' in lines[0]
    assert not orch.out_dir.exists()


def test_two_runs_started_together_on_one_domain(tmp_path, domain_id):
    runs = [Orchestrator([PAPER, '--duration', 1.0, '--domain-id', domain_id, '--quiet'],
                         tmp_path / f'runs{i}') for i in range(2)]
    try:
        results = sorted(r.wait(120)[0] for r in runs)
    finally:
        for r in runs:
            r.kill()
    assert results == [0, 2], results


_HOLD = """
import sys
from formation_control.orchestration import domains
lease = domains.acquire(pid=4242)
print(lease.domain_id, flush=True)
sys.stdin.read()
"""


def test_the_automatic_pick_gives_distinct_ids_to_simultaneous_runs():
    env = dict(os.environ)
    env.pop('ROS_DOMAIN_ID', None)
    procs = [subprocess.Popen([sys.executable, '-c', _HOLD], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env) for _ in range(8)]
    try:
        ids = [int(p.stdout.readline()) for p in procs]     # all hold their lease now
    finally:
        for p in procs:
            p.communicate('', timeout=30)
    assert len(set(ids)) == 8, ids      # the same pid seed: without the lock all would be one
    assert all(i in domains.AUTO_DOMAIN_IDS for i in ids)


def test_an_exported_ros_domain_id_is_the_default(launcher, domain_id):
    orch = launcher([PAPER, '--duration', 1.0], env=run_env(ROS_DOMAIN_ID=str(domain_id)))
    code, out, err = orch.wait(120)
    assert code == 0, err
    assert f'ROS_DOMAIN_ID={domain_id}' in err
    assert json.loads((orch.run_dir() / 'metrics.json').read_text())['domain_id'] == domain_id


def test_a_bad_exported_ros_domain_id_is_refused(launcher):
    orch = launcher([PAPER, '--duration', 1.0], env=run_env(ROS_DOMAIN_ID='500'))
    code, out, err = orch.wait(60)
    assert code == 2
    assert err.strip() == 'formation-run: error: ROS_DOMAIN_ID=500 is not in 0..232'


def test_graph_watch_names_the_run_topics():
    class _Sc:
        robots = {'robot1': None, 'robot2': None}

    class _Node:
        def get_name(self):
            return 'formation_run_1'

        def get_namespace(self):
            return '/'

    watch = graph_watch.GraphWatch(_Node(), [], _Sc())
    assert watch.run_topic('/robot2/formation/error') and watch.run_topic('/clock')
    assert not watch.run_topic('/robot22/odom') and not watch.run_topic('/chatter')
    assert set(watch.command_topics) == {'/robot1/cmd_accel', '/robot1/cmd_vel',
                                         '/robot2/cmd_accel', '/robot2/cmd_vel'}


class _Graph:
    """The monitor node's graph view, as GraphWatch reads it: publishers per topic."""

    def __init__(self):
        self.publishers = {}

    def get_name(self):
        return 'formation_run_1'

    def get_namespace(self):
        return '/'

    def get_publishers_info_by_topic(self, topic):
        from types import SimpleNamespace
        return [SimpleNamespace(node_name=n.rpartition('/')[2], node_namespace=n.rpartition('/')[0]
                                or '/') for n in self.publishers.get(topic, [])]


def test_a_respawned_controller_discovered_before_its_name_gets_the_same_wait_as_at_start():
    # an endpoint is discovered before its node's name; the wait for the name (NAME_WAIT)
    # starts afresh each time, so a controller respawned long after the start is not an
    # intruder for being unnamed for its first moments, while one that stays unnamed is
    from types import SimpleNamespace
    from formation_control.core.interfaces import UNKNOWN_NODE_NAME
    from formation_control.formation.scenario import load_scenario
    graph = _Graph()
    spec = SimpleNamespace(fqn='/robot3/follower_controller', robot='robot3')
    watch = graph_watch.GraphWatch(graph, [spec], load_scenario(PAPER))
    topic, unnamed = '/robot3/cmd_accel', f'/{UNKNOWN_NODE_NAME}'
    graph.publishers[topic] = [unnamed]
    assert watch.command_problem(now=0.0) is None             # the start: waiting for a name
    graph.publishers[topic] = [spec.fqn]
    assert watch.command_problem(now=0.5) is None             # named: the controller
    graph.publishers[topic] = []                              # killed at 7 s ...
    assert watch.command_problem(now=7.0) is None
    graph.publishers[topic] = [unnamed]                       # ... respawned, unnamed at 10 s
    assert watch.command_problem(now=10.0) is None
    assert watch.command_problem(now=10.0 + 0.5 * graph_watch.NAME_WAIT) is None
    problem = watch.command_problem(now=10.0 + graph_watch.NAME_WAIT)
    assert problem and 'a node whose name is not known' in problem, problem
