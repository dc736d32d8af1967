"""The controller nodes as child processes and the test playing their simulator."""

import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip('rclpy')
yaml = pytest.importorskip('yaml')

from geometry_msgs.msg import AccelStamped, Vector3Stamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType  # noqa: E402
from rcl_interfaces.msg import ParameterValue  # noqa: E402
from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile  # noqa: E402
from rclpy.qos import ReliabilityPolicy  # noqa: E402

from formation_control.formation.closed_loop import build_trajectory  # noqa: E402
from formation_control.controllers import make_controller  # noqa: E402
from formation_control.core.follower import Follower  # noqa: E402
from formation_control.core.geometry import place_follower, RobotMeasurement  # noqa: E402
from formation_control.core.trajectories import LeaderController  # noqa: E402
from formation_control.plants.unicycle import odom_fields, UnicycleRobot  # noqa: E402
from support.paths import ROOT  # noqa: E402
from support.runs import UDP_ONLY  # noqa: E402

NS = 1_000_000_000
PERIOD_NS = 10_000_000
QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                 reliability=ReliabilityPolicy.RELIABLE)
PATH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
FORMATION = ('measured', 'desired', 'error', 'sliding', 'disturbance_estimate')
GAINS = {'K': [2.5, 2.0], 'c': [40.0, 40.0], 'eta': [0.2, 0.3]}
FOLLOWER_MODULE = 'formation_control.nodes.follower_controller'
LEADER_MODULE = 'formation_control.nodes.leader_trajectory'
FOLLOWER = {
    'use_sim_time': True, 'mode': 'lockstep', 'leader': 'robot1', 'desired_l': 0.26,
    'desired_psi': math.pi / 2, 'controller': 'dit_smc_ndob', 'control_period': 0.01,
    'robot_radius': 0.05, 'a_max': 8.0, 'beta_max': math.inf, 'transition_time': 0.05,
    # this test robot (unlimited beta, 0.05 s formation changes) spins up to 370 rad/s: give
    # it a top yaw rate it has, or its odometry is implausible (limits.SPEED_FACTOR x 40 rad/s)
    'omega_max': 1000.0,
    **{f'gains.{k}': v for k, v in GAINS.items()},
}


LEADER = {
    'use_sim_time': True, 'mode': 'lockstep', 'control_period': 0.01,
    'trajectory.type': 'figure_eight', 'trajectory.size': 1.5, 'trajectory.period': 20.0,
    'tracking_gains.k_v': 4.0, 'tracking_gains.k_x': 1.5, 'path_duration': 2.0,
}


class NoAliasDumper(yaml.SafeDumper):
    """A YAML dumper that writes shared values out (rcl's parser refuses aliases)."""

    def ignore_aliases(self, data):
        return True


def native_stacks(pid):
    """Return py-spy's dump of every thread of process pid (native frames too)."""
    spy = Path(sys.executable).with_name('py-spy')
    try:
        dump = subprocess.run([str(spy), 'dump', '--native', '--pid', str(pid)],
                              capture_output=True, text=True, timeout=30)
        return dump.stdout + dump.stderr
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f'(no stack dump: {exc})'


class NodeProcess:
    """A node module run as ``python -m`` in its own session.

    ``params`` is the node's parameters (under ``/**``) when ``namespace`` is given, else
    {node key: parameters} as in a params file; ``env`` the DDS environment (default UDP
    only, so a killed node leaves nothing in /dev/shm).
    """

    def __init__(self, tmp_path, module, namespace, params, domain, name, extra=(),
                 env=UDP_ONLY):
        self.params_file = tmp_path / f'{name}.yaml'
        sections = params if namespace is None else {'/**': params}
        self.params_file.write_text(yaml.dump(
            {key: {'ros__parameters': value} for key, value in sections.items()},
            Dumper=NoAliasDumper))
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), **env,
                   PYTHONUNBUFFERED='1', PYTHONPATH=os.pathsep.join(
                       [str(ROOT)] + [p for p in [os.environ.get('PYTHONPATH')] if p]))
        self.out_path = tmp_path / f'{name}.out'
        self.err_path = tmp_path / f'{name}.err'
        with open(self.out_path, 'w') as out, open(self.err_path, 'w') as err:
            self.proc = subprocess.Popen(
                [sys.executable, '-m', module, *extra, '--ros-args']
                + ([] if namespace is None else ['-r', f'__ns:={namespace}'])
                + ['--params-file', str(self.params_file)],
                cwd=ROOT, env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                start_new_session=True)

    def alive(self):
        return self.proc.poll() is None

    def wait(self, timeout):
        """Return the exit code after at most timeout s.

        A process still running then is a failure that shows where it hangs (its native and
        Python stacks, by py-spy); it is killed.
        """
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            stacks = native_stacks(self.proc.pid)
            self.stop()
            raise AssertionError(f'{self.proc.args} still running after {timeout} s; its '
                                 f'stacks:\n{stacks}\n{self.output()}') from None

    def stop(self, timeout=15.0):
        """SIGINT the process group, SIGKILL it if it does not exit; return the exit code."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGINT)
                return self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=timeout)
                raise
            except ProcessLookupError:
                pass
        return self.proc.wait(timeout=timeout)

    def output(self):
        return self.out_path.read_text() + self.err_path.read_text()


class Ros:
    """A test-side rclpy context, node and EventsExecutor on one domain.

    ``watch`` holds the NodeProcesses whose exit ends a wait with their output.
    """

    def __init__(self, domain, name='node_test'):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.watch = []

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def spin_until(self, predicate, timeout=20.0, what='condition', proc=None):
        """Spin until ``predicate()``; fail on timeout or when a watched node or ``proc`` exits."""
        watched = self.watch + ([proc] if proc is not None else [])
        end = time.monotonic() + timeout
        while not predicate():
            for p in watched:
                if not p.alive():
                    raise AssertionError(f'{p.proc.args[2]} exited while waiting for {what}:\n'
                                         + p.output())
            if time.monotonic() > end:
                detail = ''.join('\n' + p.output() for p in watched)
                raise AssertionError(f'timed out after {timeout} s waiting for {what}{detail}')
            self.executor.spin_once(timeout_sec=0.02)

    def call(self, client, request, timeout=10.0):
        self.spin_until(lambda: client.service_is_ready(), what=f'service {client.srv_name}')
        future = client.call_async(request)
        self.spin_until(future.done, timeout, what=f'reply of {client.srv_name}')
        return future.result()

    def close(self):
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.context.try_shutdown()


def stamp_of(msg):
    stamp = msg.header.stamp if hasattr(msg, 'header') else msg.stamp
    return stamp.sec * NS + stamp.nanosec


def odom_msg(robot, stamp, state=None, fields=None, frame='world'):
    """Return the Odometry the simulator publishes for ``state`` (or raw ``fields``)."""
    x, y, qz, qw, v, v_lat, w = fields if fields is not None else odom_fields(state)
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, NS)
    msg.header.frame_id = frame
    msg.child_frame_id = f'{robot}/base_link'
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = qz, qw
    msg.twist.twist.linear.x, msg.twist.twist.linear.y = v, v_lat
    msg.twist.twist.angular.z = w
    return msg


def measure(state):
    return RobotMeasurement.from_odom_fields(*odom_fields(state))


class Robot:
    """The test's side of one robot: its odometry publisher and its command log."""

    def __init__(self, ros, name, formation=False):
        self.name = name
        self.odom = ros.node.create_publisher(Odometry, f'/{name}/odom', QOS)
        self.commands = []
        self.cmd_sub = ros.node.create_subscription(AccelStamped, f'/{name}/cmd_accel',
                                                    self.commands.append, QOS)
        self.formation = {}
        self.formation_subs = []
        if formation:
            for topic in FORMATION:
                log = self.formation[topic] = []
                self.formation_subs.append(ros.node.create_subscription(
                    Vector3Stamped, f'/{name}/formation/{topic}', log.append, QOS))

    def publish(self, stamp, state=None, **kwargs):
        self.odom.publish(odom_msg(self.name, stamp, state, **kwargs))

    def formation_count(self):
        """Return how many complete sets of formation messages arrived."""
        return min(len(log) for log in self.formation.values())

    def command_for(self, stamp):
        """Return the (a, β) of the commands stamped ``stamp``, in arrival order."""
        return [(m.accel.linear.x, m.accel.angular.z) for m in self.commands
                if stamp_of(m) == stamp]


def wait_matched(ros, robots, odom_subscribers):
    """Wait until every robot's odom has its subscribers and its command topics a publisher."""
    def ready():
        for robot in robots:
            if robot.odom.get_subscription_count() < odom_subscribers[robot.name]:
                return False
            if robot.name in odom_subscribers.get('controlled', ()):
                subs = [robot.cmd_sub] + robot.formation_subs
                if any(s.get_publisher_count() < 1 for s in subs):
                    return False
        return True
    ros.spin_until(ready, 30.0, 'discovery')


def offline_follower(params, gains=GAINS):
    ctrl = make_controller(params['controller'], int(round(params['control_period'] * 1e9)) / 1e9,
                           params['robot_radius'], gains, a_max=params['a_max'],
                           beta_max=params['beta_max'])
    return Follower(ctrl, (params['desired_l'], params['desired_psi']),
                    transition_time=params['transition_time'])


def start_pair():
    """Return a leader robot on a circle law and a follower robot placed behind it."""
    leader = UnicycleRobot(0.0, 0.0, 0.0, v=0.2, omega=0.1)
    x, y = place_follower(0.0, 0.0, 0.0, 0.5, 3.2 * math.pi / 4, 0.0, 0.05)
    follower = UnicycleRobot(x, y, 0.0, v=0.1)
    law = LeaderController(build_trajectory('circle', {'v': 0.5, 'omega': 1.0}, (0, 0, 0)))
    return leader, follower, law


def check_formation(robot, stamp, fol, index):
    """Check that the formation topics carry what the offline Follower holds after a step."""
    ctrl = fol.controller
    ref = fol.reference(stamp / 1e9)
    want = {'measured': (fol.state.l, fol.state.psi), 'desired': (ref[0], ref[1]),
            'error': ctrl.e, 'sliding': ctrl.s, 'disturbance_estimate': ctrl.dhat}
    for topic, (x, y) in want.items():
        msg = robot.formation[topic][index]
        assert stamp_of(msg) == stamp, topic
        assert (msg.vector.x, msg.vector.y, msg.vector.z) == (x, y, 0.0), (topic, stamp)


def set_params(ros, client, **values):
    request = SetParameters.Request()
    for name, value in values.items():
        p = ParameterMsg(name=name)
        if isinstance(value, bool):
            p.value = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
        elif isinstance(value, float):
            p.value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        elif isinstance(value, list) and all(isinstance(v, int) for v in value):
            p.value = ParameterValue(type=ParameterType.PARAMETER_INTEGER_ARRAY,
                                     integer_array_value=value)
        elif isinstance(value, list):
            p.value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                     double_array_value=value)
        elif isinstance(value, int):
            p.value = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
        else:
            p.value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
        request.parameters.append(p)
    return ros.call(client, request).results


def get_params(ros, client, *names):
    values = ros.call(client, GetParameters.Request(names=list(names))).values
    out = []
    for v in values:
        out.append({ParameterType.PARAMETER_DOUBLE: v.double_value,
                    ParameterType.PARAMETER_INTEGER_ARRAY: list(v.integer_array_value),
                    ParameterType.PARAMETER_DOUBLE_ARRAY: list(v.double_array_value)}
                   .get(v.type, v))
    return out
