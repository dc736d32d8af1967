"""formation-run: run a whole formation from one scenario file (ROS 2 launch's role here).

    formation-run SCENARIO [--mode lockstep|realtime] [--duration S] [--out DIR]
                  [--domain-id N] [--controller NAME] [--quiet]

1. Validates the scenario (and the overrides) before anything starts: a bad file is one line
   on stderr naming the file, the key and the reason, exit code 2.
2. Creates the run directory ``DIR/<name>-<mode>-<YYYYmmdd-HHMMSS>/`` holding
   ``scenario.yaml`` (the effective scenario), ``params/<node>.yaml`` (one ROS params file per
   node, keyed ``/**:``), ``logs/<node>.log`` (each process's stdout and stderr), ``bag/``
   (the recorder's rosbag2/MCAP output), ``metrics.json`` and ``fastdds.xml`` (the run's
   Fast DDS transport profile: deeper shared-memory queues, so that the recorder cannot lose
   messages when it lags the lockstep loop; not written when the environment configures
   Fast DDS itself).
3. Starts every node as its own process, in its own session, with ``python -m <module>
   --ros-args [-r __ns:=/<robot>] --params-file params/<node>.yaml``: the simulator
   (autostart off), one leader_trajectory per leader, one follower_controller per follower and
   the recorder. The run is isolated: its own ROS_DOMAIN_ID (given, or the first free one from
   a pid-derived start) and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST by default.
4. Waits, from its own rclpy node, until the graph is connected (every expected publisher and
   subscription on every topic, the recorder on all of them, the start service), then calls
   ``/unicycle_sim/start`` until the simulator's writers have matched every subscription.
5. Shows progress on one line (stderr) unless ``--quiet``; ends when /clock reaches the
   duration (lockstep) or after the wall-clock duration (realtime), and stops the nodes
   gracefully (SIGINT, then SIGTERM, then SIGKILL to each process group): the controllers,
   then the simulator, the recorder last.
6. Prints the metrics table (formation_control.metrics, computed from the bag by
   formation_control.run_analysis), the minimum inter-robot distance, the real-time factor,
   missed lockstep steps and the bag's path, and writes metrics.json.

A node that dies is restarted when its robot has ``respawn: true``; otherwise the run ends with
a message naming the node, its exit code and the tail of its log (the bag is still
finalised). Ctrl-C (or SIGTERM) stops the run cleanly. No process of the run outlives it.

Exit codes: 0 success; 1 the run failed (a node died or refused to start, the graph did not
connect, the bag is unusable); 2 bad command line or scenario (nothing started); 130
interrupted.
"""

import argparse
import copy
import datetime
import json
import math
import os
from pathlib import Path
import signal
import socket
import struct
import subprocess
import sys
import time

import yaml

from formation_control import hosts, node_params, run_verdict
from formation_control.controllers import CONTROLLERS
from formation_control.scenario import load_scenario, parse_scenario, ScenarioError

PROG = 'formation-run'
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
EXIT_UNSAFE = 3      # a robot fault or non-finite state, a collision, a braking follower
DEFAULT_OUT = os.path.join('out', 'runs')
DISCOVERY_RANGES = ('LOCALHOST', 'SUBNET', 'SYSTEM_DEFAULT', 'OFF')
MAX_DOMAIN_ID = 232          # highest id whose Fast DDS ports stay below 65535
AUTO_DOMAIN_IDS = range(110, 230)  # derived ids (the test suite uses ids below 110)
FORMATION_TOPICS = ('measured', 'desired', 'error', 'sliding', 'disturbance_estimate')
START_SERVICE = '/unicycle_sim/start'
MIN_DISTANCE_TOPIC = '/unicycle_sim/min_distance'
IGNORED_TOPICS = ('/rosout', '/parameter_events')
RESPAWN_DELAY = 1.0          # s before a respawn
MAX_RESPAWNS = 10            # per node and run
STALL_TIMEOUT = 30.0         # s without progress of /clock (lockstep) before giving up
GRAPH_SETTLE = 0.3           # s the graph must stay connected (other participants' views lag)
# across hosts UDP discovery lags more (seen: the simulator's first odometry published before
# the leader's reader had matched it, so the step was re-sent after 2 s)
HOSTS_GRAPH_SETTLE = 1.0
RECORDER_IDLE_WINDOW = 0.3   # s; the recorder has caught up when it stays idle for two
RECORDER_IDLE_TICKS = 2      # windows in a row (CPU clock ticks, usually 10 ms, per window)
RECORDER_CATCH_UP_TIMEOUT = 30.0
FLUSH_TIMEOUT = 5.0          # s to wait for the last stamp's commands after the end
RECORDER_GRACE = 0.5         # s between the other nodes' exit and the recorder's SIGINT
STOP_TIMEOUTS = (10.0, 3.0, 2.0)          # SIGINT (nodes flush up to 5 s), SIGTERM, SIGKILL waits
RECORDER_STOP_TIMEOUTS = (20.0, 5.0, 2.0)
# realtime: after a node died (without respawn), the others keep running this long plus the
# largest odom_timeout, so the bag records how the formation reacts (followers braking)
FAILURE_GRACE = 3.0
LOG_TAIL_LINES = 15


class UsageError(Exception):
    """A bad command line or scenario: one line on stderr, exit code 2, nothing started."""


class RunError(Exception):
    """The run failed; the message says what happened (it may span several lines)."""


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


# --- command line and scenario --------------------------------------------------------------

def _domain_id(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'must be an integer, got {text!r}') from None
    if not 0 <= value <= MAX_DOMAIN_ID:
        raise argparse.ArgumentTypeError(f'must be in 0..{MAX_DOMAIN_ID}, got {value}')
    return value


def _seconds(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'must be a number of seconds, got {text!r}') from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'must be a positive number of seconds, got {text}')
    return value


def discovery_range(given, environ):
    """Return the discovery range: given, else $ROS_AUTOMATIC_DISCOVERY_RANGE, else LOCALHOST.

    Under LOCALHOST, rmw_fastrtps adds its own shared-memory transport whatever
    FASTDDS_BUILTIN_TRANSPORTS selects (measured: a node with FASTDDS_BUILTIN_TRANSPORTS=UDPv4
    maps /dev/shm/fastrtps_port* segments under LOCALHOST, none under SUBNET), so a request
    for UDP only on one machine gets a warning that names SUBNET.
    """
    value = given
    if value is None:
        value = environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '').strip() or 'LOCALHOST'
        if value not in DISCOVERY_RANGES:
            raise UsageError(f'ROS_AUTOMATIC_DISCOVERY_RANGE={value!r} is not one of '
                             + ', '.join(DISCOVERY_RANGES))
    transports = environ.get('FASTDDS_BUILTIN_TRANSPORTS', '')
    if value == 'LOCALHOST' and transports and not transports.upper().startswith(
            ('DEFAULT', 'SHM')):
        print(f'{PROG}: warning: FASTDDS_BUILTIN_TRANSPORTS={transports} with discovery range '
              'LOCALHOST: rmw_fastrtps still adds shared memory between processes on one '
              'machine; for UDP only use --discovery-range SUBNET', file=sys.stderr)
    return value


def build_parser():
    """Return the argument parser of formation-run."""
    parser = argparse.ArgumentParser(
        prog=PROG, description='Run a leader-follower formation from a scenario file: start '
        'the simulator, the leader and follower nodes and the recorder, run for the '
        "scenario's duration, stop everything and print the run's metrics.")
    parser.add_argument('scenario', help='scenario file (YAML, e.g. '
                                         'config/scenarios/paper_circle.yaml)')
    parser.add_argument('--mode', choices=node_params.MODES,
                        help="time mode (default: the scenario's time_mode)")
    parser.add_argument('--duration', type=_seconds, metavar='S',
                        help="run length in seconds (default: the scenario's duration)")
    parser.add_argument('--out', default=DEFAULT_OUT, metavar='DIR',
                        help=f'parent of the run directory (default: {DEFAULT_OUT})')
    parser.add_argument('--domain-id', type=_domain_id, metavar='N',
                        help='ROS_DOMAIN_ID of the run (default: a free one derived from the '
                             'pid)')
    parser.add_argument('--controller', metavar='NAME',
                        help='put every follower on this controller (one of: '
                             + ', '.join(CONTROLLERS) + ')')
    parser.add_argument('--quiet', action='store_true', help='no progress line')
    parser.add_argument('--discovery-range', choices=DISCOVERY_RANGES,
                        help='ROS_AUTOMATIC_DISCOVERY_RANGE of the run (default: that '
                             'variable, else LOCALHOST)')
    parser.add_argument('--start-timeout', type=_seconds, default=60.0, metavar='S',
                        help='how long to wait for the nodes to connect (default: 60)')
    parser.add_argument('--compression', choices=('zstd', 'lz4', 'none'),
                        help="the recorder's MCAP chunk compression (default: the recorder's)")
    parser.add_argument('--discovery-server', action='store_true',
                        help="discover through Fast DDS's fast-discovery-server (on the "
                             "scenario's network.discovery_server host, or 127.0.0.1) instead "
                             'of multicast; see formation_control.hosts')
    parser.add_argument('--followers-in-one-process', action='store_true',
                        help='host every follower_controller in one process (follower_node '
                             '--robots: one executor, one DDS participant)')
    return parser


def effective_scenario(path, mode=None, duration=None, controller=None):
    """Load and validate ``path`` with the command-line overrides applied.

    Returns (scenario, data, overrides): the validated Scenario, the scenario data (the parsed
    YAML with the overrides written in) and {key: value} of the overrides. Raises UsageError
    with one line naming the file, the key and the reason.
    """
    try:
        scenario = load_scenario(path)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    if controller is not None and controller not in CONTROLLERS:
        raise UsageError(f'--controller: unknown controller {controller!r} (known: '
                         f'{", ".join(CONTROLLERS)})')
    with open(path, encoding='utf-8') as stream:
        data = yaml.safe_load(stream)
    overrides = {}
    if mode is not None and mode != scenario.time_mode:
        overrides['time_mode'] = mode
        data['time_mode'] = mode
    if duration is not None and duration != scenario.duration:
        overrides['duration'] = duration
        data['duration'] = duration
    if controller is not None:
        overrides['controller'] = controller
        for name in scenario.followers:
            robot = data['robots'][name]
            robot['controller'] = controller
            robot.pop('gains', None)   # as Scenario.with_controller: the type's gains apply
    if overrides:
        try:
            scenario = parse_scenario(copy.deepcopy(data))
        except ScenarioError as exc:
            flags = ', '.join(f'--{k.replace("time_mode", "mode")} {v}'
                              for k, v in overrides.items())
            raise UsageError(f'{path} (with {flags}): {exc}') from None
        scenario.source = str(path)
    return scenario, data, overrides


def scenario_file_text(source, data, overrides):
    """Return the run's scenario.yaml: the input, verbatim or with the overrides applied."""
    original = Path(source).read_text(encoding='utf-8')
    if not overrides:
        return f'# formation-run: copy of {source} (no overrides)\n' + original
    listed = ', '.join(f'{k} = {v}' for k, v in overrides.items())
    body = yaml.safe_dump(data, sort_keys=False, allow_unicode=True, default_flow_style=None,
                          width=99)
    quoted = ''.join(f'# {line}'.rstrip() + '\n' for line in original.splitlines())
    return (f'# formation-run: effective scenario of this run: {source}\n'
            f'# with the overrides {listed}\n{body}'
            f'#\n# ---- {source}, as given ----\n{quoted}')


def make_run_dir(out, name, mode, now=None):
    """Create and return ``out/<name>-<mode>-<YYYYmmdd-HHMMSS>`` (suffix -2, -3... if taken)."""
    now = now or datetime.datetime.now()
    base = Path(out) / f'{name}-{mode}-{now.strftime("%Y%m%d-%H%M%S")}'
    Path(out).mkdir(parents=True, exist_ok=True)
    for i in range(1, 1000):
        candidate = base if i == 1 else Path(f'{base}-{i}')
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate.absolute()
    raise RunError(f'cannot create a run directory next to {base}')


def domain_in_use(domain_id):
    """Tell whether a DDS participant of ``domain_id`` seems to run on this host.

    Fast DDS participant p binds its unicast discovery port 7410 + 250 d + 2 p; if one of the
    first few cannot be bound, the domain is taken.
    """
    for participant in range(4):
        port = 7410 + 250 * domain_id + 2 * participant
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(('0.0.0.0', port))
            except OSError:
                return True
    return False


def pick_domain_id(pid=None):
    """Return a free ROS_DOMAIN_ID, starting from one derived from the pid."""
    pid = os.getpid() if pid is None else pid
    ids = list(AUTO_DOMAIN_IDS)
    start = pid % len(ids)
    for k in range(len(ids)):
        candidate = ids[(start + k) % len(ids)]
        if not domain_in_use(candidate):
            return candidate
    return ids[start]


# --- processes --------------------------------------------------------------------------------

def describe_exit(code):
    """Return 'exit code N' or 'killed by SIGxxx' for a Popen return code."""
    if code is None:
        return 'still running'
    if code < 0:
        try:
            return f'killed by {signal.Signals(-code).name}'
        except ValueError:
            return f'killed by signal {-code}'
    return f'exit code {code}'


def log_tail(path, lines=LOG_TAIL_LINES):
    """Return the last ``lines`` lines of a log file ('' if unreadable)."""
    try:
        with open(path, 'rb') as stream:
            stream.seek(0, os.SEEK_END)
            size = stream.tell()
            stream.seek(max(0, size - 16384))
            text = stream.read().decode('utf-8', 'replace')
    except OSError:
        return ''
    return '\n'.join(text.splitlines()[-lines:])


class NodeProcess:
    """One node's process (and process group): start, watch, signal, stop."""

    def __init__(self, spec, command, log_path, env, cwd):
        self.spec = spec
        self.command = command
        self.log_path = Path(log_path)
        self.env = env
        self.cwd = cwd
        self.popen = None
        self.starts = 0
        self.respawn_at = None     # monotonic time of a pending respawn
        self.stop_code = None      # exit code of the final stop
        self.stop_signal = None    # strongest signal the final stop needed
        self.niceness = 0          # added to the orchestrator's niceness (os.nice)

    @property
    def label(self):
        return self.spec.label

    def start(self):
        """Start (or restart) the process in its own session, logging to its log file."""
        self.starts += 1
        with open(self.log_path, 'ab') as log:
            stamp = datetime.datetime.now().isoformat(timespec='seconds')
            what = 'started' if self.starts == 1 else f'respawned ({self.starts - 1})'
            log.write(f'# formation-run: {what} at {stamp}: '
                      f'{" ".join(self.command)}\n'.encode())
            log.flush()
            self.popen = subprocess.Popen(self.command, stdout=log, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL, env=self.env, cwd=self.cwd,
                                          start_new_session=True,
                                          preexec_fn=_child_setup(self.niceness))
        self.respawn_at = None

    @property
    def pid(self):
        return self.popen.pid if self.popen is not None else None

    def poll(self):
        """Return the exit code of the current process, or None while it runs."""
        return None if self.popen is None else self.popen.poll()

    def group_alive(self):
        """Tell whether any process of the node's process group is still alive."""
        if self.popen is None:
            return False
        self.popen.poll()
        try:
            os.killpg(self.popen.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def signal(self, sig):
        """Send ``sig`` to the node's process group (ignored if it is gone)."""
        if self.popen is None:
            return
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def tail(self):
        return log_tail(self.log_path)

    def cpu_ticks(self):
        """Return the process's CPU time (user + system, all threads) in clock ticks."""
        try:
            with open(f'/proc/{self.popen.pid}/stat', 'rb') as stream:
                fields = stream.read().rsplit(b')', 1)[1].split()
        except (OSError, AttributeError, IndexError):
            return None
        return int(fields[11]) + int(fields[12])


def _child_setup(niceness):
    """Return what the child runs before exec: the parent-death signal and its niceness.

    PR_SET_PDEATHSIG (Linux, best effort): the child gets SIGTERM if the orchestrator dies,
    so even a SIGKILLed orchestrator leaves no node behind (SIGTERM stops a node cleanly).
    A niceness the user may not set (a negative one without privileges) is skipped.
    """
    def setup():
        try:
            import ctypes
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))
        except (OSError, AttributeError):
            pass
        if niceness:
            try:
                os.nice(niceness)
            except OSError:
                pass
    return setup


def stop_processes(procs, timeouts=STOP_TIMEOUTS):
    """Stop ``procs`` together: SIGINT, then SIGTERM, then SIGKILL, each after a timeout."""
    procs = [p for p in procs if p.popen is not None]
    for sig, timeout in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts):
        alive = [p for p in procs if p.group_alive()]
        if not alive:
            break
        for proc in alive:
            proc.signal(sig)
            proc.stop_signal = sig
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(p.group_alive() for p in alive):
            time.sleep(0.02)
    for proc in procs:
        try:
            proc.popen.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
        proc.stop_code = proc.popen.returncode


def kill_all(procs):
    """SIGKILL every process group of ``procs`` that is still alive and reap the leaders."""
    for proc in procs:
        if proc.group_alive():
            proc.signal(signal.SIGKILL)
    for proc in procs:
        if proc.popen is not None:
            try:
                proc.popen.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass


# --- the graph ------------------------------------------------------------------------------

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


def expected_graph(scenario, plan, mode):
    """Return the connections a run needs, as [(topic, 'pub'|'sub', node fqn)].

    Each robot's odom: the simulator publishes, the robot's own controller and every follower
    of the robot subscribe; each cmd_accel: the robot's controller publishes, the simulator
    subscribes; lockstep: the simulator publishes /clock. The recorder's subscriptions are
    checked separately (recorder_topics).
    """
    sim = f'/{node_params.SIM_NODE}'
    controller = {spec.robot: spec.fqn for spec in plan if spec.robot is not None}
    edges = []
    for name, robot in scenario.robots.items():
        edges.append((f'/{name}/odom', 'pub', sim))
        edges.append((f'/{name}/odom', 'sub', controller[name]))
        edges.append((f'/{name}/cmd_accel', 'pub', controller[name]))
        edges.append((f'/{name}/cmd_accel', 'sub', sim))
        if robot.leader is not None:
            edges.append((f'/{robot.leader}/odom', 'sub', controller[name]))
            for topic in FORMATION_TOPICS:
                edges.append((f'/{name}/formation/{topic}', 'pub', controller[name]))
    if mode == 'lockstep':
        # the controllers may take their time from the odometry stamps instead of /clock
        edges.append(('/clock', 'pub', sim))
    return edges


def recorder_topics(scenario, mode):
    """Return the topics the recorder must be subscribed to before the run starts.

    With ``record.topics`` those topics (the ones that have a publisher); otherwise every
    data topic of the run: odometry, commands, the followers' formation topics, /clock in
    lockstep and the simulator's min_distance (and leaders' paths when they publish one).
    """
    if scenario.record_topics:
        return list(scenario.record_topics), True
    topics = []
    for name, robot in scenario.robots.items():
        topics += [f'/{name}/odom', f'/{name}/cmd_accel']
        if robot.leader is not None:
            topics += [f'/{name}/formation/{t}' for t in FORMATION_TOPICS + ('saturation',)]
        else:
            topics.append(f'/{name}/path')
    topics.append(MIN_DISTANCE_TOPIC)
    if mode == 'lockstep':
        topics.append('/clock')
    return topics, False


class Monitor:
    """The orchestrator's own rclpy node: graph checks, the start call, progress, the end."""

    def __init__(self, scenario, plan, mode, domain_id):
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
        self.client = self.node.create_client(Trigger, START_SERVICE)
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

    def all_stamped(self, stamp_ns):
        """Tell whether the watched topics (errors, or commands) have reached ``stamp_ns``."""
        return all(self.last_stamp.get(t, -1) >= stamp_ns for t in self.stamped_topics)

    def spin(self, seconds=0.05):
        """Run callbacks for up to ``seconds``."""
        self.executor.spin_once(timeout_sec=seconds)

    def _endpoints(self, topic, kind):
        infos = (self.node.get_publishers_info_by_topic(topic) if kind == 'pub'
                 else self.node.get_subscriptions_info_by_topic(topic))
        return {f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in infos}

    def missing(self):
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
            if topic == MIN_DISTANCE_TOPIC or topic.endswith('/path') \
                    or self.explicit_record:
                if not endpoints(topic, 'pub'):
                    continue    # optional topic that nobody publishes: nothing to record
            if self.recorder not in endpoints(topic, 'sub'):
                lines.append(f'{self.recorder} subscribed to {topic}')
        if not self.client.service_is_ready():
            lines.append(f'the service {START_SERVICE}')
        return lines

    def call_start(self, timeout=10.0):
        """Call /unicycle_sim/start until it starts; RunError if it refuses or times out.

        The simulator answers 'waiting for ...' while its writers have not matched every
        subscription the run needs (node_params.start_subscribers): ask again until they have.
        """
        deadline = time.monotonic() + timeout
        while True:
            future = self.client.call_async(self._trigger.Request())
            while not future.done():
                if time.monotonic() > deadline:
                    raise RunError(f'{START_SERVICE} did not answer within {timeout:g} s')
                self.spin(0.05)
            response = future.result()
            if response.success:
                return response.message
            if not response.message.startswith('waiting for '):
                raise RunError(f'{START_SERVICE} refused to start: {response.message}')
            if time.monotonic() > deadline:
                raise RunError(f'{START_SERVICE} still {response.message} after {timeout:g} s')
            self.spin(0.05)

    def max_errors(self):
        """Return (max |e_l|, max |e_ψ|) over the followers' latest errors (None if none)."""
        if not self.errors:
            return None
        return (max(abs(e[1]) for e in self.errors.values()),
                max(abs(e[2]) for e in self.errors.values()))

    def close(self):
        try:
            self.executor.shutdown(timeout_sec=1.0)
        except Exception:  # noqa: BLE001 - best effort at exit
            pass
        try:
            self.node.destroy_node()
        finally:
            if self.context.ok():
                self._rclpy.shutdown(context=self.context)


# --- the run ---------------------------------------------------------------------------------

class Progress:
    """One updating status line on stderr (nothing when quiet)."""

    def __init__(self, quiet, stream=sys.stderr):
        self.quiet = quiet
        self.stream = stream
        self.tty = hasattr(stream, 'isatty') and stream.isatty()
        self.period = 0.2 if self.tty else 5.0
        self.last = 0.0
        self.width = 0

    def show(self, text, force=False):
        if self.quiet:
            return
        now = time.monotonic()
        if not force and now - self.last < self.period:
            return
        self.last = now
        if not self.tty:    # a log file: plain lines, now and then
            self.stream.write(text + '\n')
            self.stream.flush()
            return
        pad = ' ' * max(0, self.width - len(text))
        self.width = len(text)
        self.stream.write('\r' + text + pad)
        self.stream.flush()

    def done(self):
        if not self.quiet and self.width:
            self.stream.write('\n')
            self.stream.flush()
            self.width = 0

    def say(self, text):
        """Print a message on its own line (interrupting the status line)."""
        if self.width:
            self.done()
        print(f'{PROG}: {text}', file=sys.stderr, flush=True)


FASTDDS_PROFILE = """\
<?xml version="1.0" encoding="UTF-8"?>
<!-- Written by formation-run for the processes of one run (FASTRTPS_DEFAULT_PROFILES_FILE).
     Fast DDS's shared-memory transport queues at most 512 messages per receiving port by
     default: when the recorder falls behind the lockstep loop for a few tens of ms (a busy
     machine), later messages are dropped at the transport and the publishers' keep-last
     history (depth 10) is already past them when the reliable protocol asks again. Bigger
     port queues and segments let a reader lag by seconds without losing anything. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>formation_run_shm</transport_id>
        <type>SHM</type>
        <segment_size>{segment_size}</segment_size>
        <port_queue_capacity>{port_queue_capacity}</port_queue_capacity>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>formation_run_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="formation_run" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>formation_run_shm</transport_id>
          <transport_id>formation_run_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""
# The recorder must keep up with the lockstep loop (its subscriptions and the publishers hold
# 20000 messages per topic, recorder.RECORD_DEPTH): when the CPU is short it goes first, if
# permitted.
RECORDER_NICENESS = -10
SHM_SEGMENT_SIZE = 8 * 1024 * 1024   # bytes per participant (default 512 KiB)
SHM_PORT_QUEUE_CAPACITY = 16384      # messages per receiving port (default 512)
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def fastdds_profile(run_dir, environ=None):
    """Write the run's Fast DDS profile; return its path, or None if the user configures DDS.

    Nothing is written when the environment already names a profiles file or selects the
    builtin transports (FASTDDS_BUILTIN_TRANSPORTS), or uses another middleware.
    """
    environ = os.environ if environ is None else environ
    rmw = environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    if any(environ.get(v) for v in PROFILE_VARIABLES + ('FASTDDS_BUILTIN_TRANSPORTS',)) \
            or not rmw.startswith('rmw_fastrtps'):
        return None
    path = Path(run_dir) / 'fastdds.xml'
    path.write_text(FASTDDS_PROFILE.format(segment_size=SHM_SEGMENT_SIZE,
                                           port_queue_capacity=SHM_PORT_QUEUE_CAPACITY),
                    encoding='utf-8')
    return path


def child_environment(domain_id, discovery_range, run_dir):
    """Return the environment of the run's processes (and set the orchestrator's own)."""
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parents[1])
    path = [package_root] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep)
                             if p and p != package_root]
    env.update({
        'ROS_DOMAIN_ID': str(domain_id),
        'ROS_AUTOMATIC_DISCOVERY_RANGE': discovery_range,
        'PYTHONPATH': os.pathsep.join(path),
        'PYTHONUNBUFFERED': '1',
        'ROS_LOG_DIR': str(Path(run_dir) / 'logs' / 'ros'),
        'RCUTILS_COLORIZED_OUTPUT': '0',
    })
    env.pop('ROS_LOCALHOST_ONLY', None)
    profile = fastdds_profile(run_dir, env)
    if profile is not None:
        for variable in PROFILE_VARIABLES:
            env[variable] = str(profile)
    return env


def node_command(spec, params_path):
    """Return the argv that starts ``spec``'s node from the running Python."""
    cmd = [sys.executable, '-m', spec.module, '--ros-args']
    if spec.namespace:
        cmd += ['-r', f'__ns:={spec.namespace}']
    if spec.role == 'recorder':
        cmd += ['-r', f'__node:={spec.node_name}']
    return cmd + ['--params-file', str(params_path)]


def group_followers(procs, run_dir, env):
    """Replace the follower processes by one ``follower_node --robots ...`` process.

    Its params file ``params/followers_follower_controller.yaml`` holds every follower's
    parameters keyed by its node (``/<robot>/follower_controller:``); each node behaves
    exactly as when run alone (the lockstep run still reproduces the offline loop).
    """
    followers = [p for p in procs if p.spec.role == 'follower']
    if len(followers) < 2:
        return procs
    run_dir = Path(run_dir)
    label = f'followers_{node_params.FOLLOWER_NODE}'
    params_path = run_dir / 'params' / f'{label}.yaml'
    texts = []
    for proc in followers:
        text = node_params.params_file_text(proc.spec.params)
        texts.append(f'{proc.spec.fqn}:' + text[len('/**:'):])
    params_path.write_text(''.join(texts), encoding='utf-8')
    robots = [p.spec.robot for p in followers]
    spec = node_params.NodeSpec(label, 'follower', f'{node_params.FOLLOWER_NODE} (--robots '
                                f'{" ".join(robots)})', {},
                                respawn=any(p.spec.respawn for p in followers))
    command = [sys.executable, '-m', spec.module, '--robots', *robots, '--ros-args',
               '--params-file', str(params_path)]
    group = NodeProcess(spec, command, run_dir / 'logs' / f'{label}.log', env, str(run_dir))
    index = procs.index(followers[0])
    rest = [p for p in procs if p.spec.role != 'follower']
    return rest[:index] + [group] + rest[index:]


def sim_report(log_path):
    """Return what the simulator logged: {'steps', 'missed_steps', 'resends'} when found.

    Reads its exit summary (``N steps done ..., M missed steps``) and counts the re-published
    odometry (``publishing the odometry again``) lines.
    """
    import re
    try:
        text = Path(log_path).read_text(encoding='utf-8', errors='replace')
    except OSError:
        return {}
    report = {}
    for key, pattern in (('steps', r'(\d+) steps done'), ('missed_steps', r'(\d+) missed steps')):
        found = re.findall(pattern, text)
        if found:
            report[key] = int(found[-1])
    if 'steps' in report:
        report['resends'] = len(re.findall(r'publishing the odometry again', text))
    return report


class Orchestrator:
    """One formation run (see the module docstring)."""

    def __init__(self, args, scenario, data, overrides, progress):
        self.args = args
        self.scenario = scenario
        self.data = data
        self.overrides = overrides
        self.mode = scenario.time_mode
        self.progress = progress
        self.procs = []
        self.monitor = None
        self.run_dir = None
        self.bag_dir = None
        self.failure = None
        self.interrupted = False
        self.stepping = None       # (wall start, wall end) of the stepping phase
        self.sim_end_ns = None
        self.domain_id = None
        self.network = None        # formation_control.hosts.Placement of a multi-host run
        self.failed_node = None    # {'node', 'fqn', 'role', 'exit', 'phase', 't', ...}
        self.unsafe = []           # why the run was unsafe (run_verdict): exit EXIT_UNSAFE

    # -- set-up ----------------------------------------------------------------------------
    def prepare(self):
        """Create the run directory with scenario.yaml, params/ and logs/."""
        sc = self.scenario
        self.run_dir = make_run_dir(self.args.out, sc.name, self.mode)
        (self.run_dir / 'params').mkdir()
        (self.run_dir / 'logs').mkdir()
        self.bag_dir = self.run_dir / 'bag'
        (self.run_dir / 'scenario.yaml').write_text(
            scenario_file_text(self.args.scenario, self.data, self.overrides), encoding='utf-8')
        self.plan = node_params.node_plan(sc, self.mode, self.bag_dir, self.args.compression)
        self.domain_id = (self.args.domain_id if self.args.domain_id is not None
                          else pick_domain_id())
        env = child_environment(self.domain_id, self.args.discovery_range, self.run_dir)
        os.environ['ROS_DOMAIN_ID'] = env['ROS_DOMAIN_ID']
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = env['ROS_AUTOMATIC_DISCOVERY_RANGE']
        os.environ.pop('ROS_LOCALHOST_ONLY', None)
        for variable in PROFILE_VARIABLES:     # the monitor node uses the same transports
            if variable in env:
                os.environ[variable] = env[variable]
        for spec in self.plan:
            params_path = self.run_dir / 'params' / f'{spec.label}.yaml'
            comment = (f'{spec.fqn} of scenario {sc.name} ({self.mode}), written by {PROG}.\n'
                       f'Start by hand: python -m {spec.module} --ros-args'
                       + (f' -r __ns:={spec.namespace}' if spec.namespace else '')
                       + f' --params-file {params_path.name}')
            params_path.write_text(node_params.params_file_text(spec.params, comment),
                                   encoding='utf-8')
            proc = NodeProcess(spec, node_command(spec, params_path),
                               self.run_dir / 'logs' / f'{spec.label}.log', env,
                               str(self.run_dir))
            if spec.role == 'recorder':
                proc.niceness = RECORDER_NICENESS
            self.procs.append(proc)
        if getattr(self.args, 'followers_in_one_process', False):
            self.procs = group_followers(self.procs, self.run_dir, env)
        try:
            self.network = hosts.place(self, NodeProcess)   # hosts: namespaces, UDP, discovery
        except hosts.HostError as exc:
            raise RunError(f'cannot set up the hosts: {exc}') from None

    # -- watching ---------------------------------------------------------------------------
    def check_processes(self, phase):
        """Respawn or fail on a node that exited; ``phase`` names what the run was doing."""
        now = time.monotonic()
        for proc in self.procs:
            if proc.respawn_at is not None:
                if now >= proc.respawn_at:
                    proc.start()
                continue
            code = proc.poll()
            if code is None:
                continue
            when, t_run = self.when()
            if proc.spec.respawn and proc.starts <= MAX_RESPAWNS:
                self.progress.say(f'{proc.label} ({proc.spec.fqn}) {describe_exit(code)} '
                                  f'{phase} {when}; respawning it (respawn: true)')
                proc.respawn_at = now + RESPAWN_DELAY
                continue
            more = ' (after {} respawns)'.format(proc.starts - 1) if proc.starts > 1 else ''
            self.failed_node = {'node': proc.label, 'fqn': proc.spec.fqn, 'role': proc.spec.role,
                                'exit': describe_exit(code), 'phase': phase, 't': t_run,
                                'wall_clock': datetime.datetime.now().isoformat(
                                    timespec='milliseconds')}
            raise RunError(f'node {proc.label} ({proc.spec.fqn}) {describe_exit(code)} '
                           f'{phase}{more} {when}; last lines of {proc.log_path}:\n'
                           + _indent(proc.tail()))

    def when(self):
        """Return ('at t = ... s of the run (hh:mm:ss.sss)', t or None) for a message."""
        clock = datetime.datetime.now().strftime('%H:%M:%S.%f')[:-3]
        t_run = None
        if self.stepping is not None:
            if self.mode == 'lockstep':
                clock_ns = self.monitor.clock_ns if self.monitor is not None else None
                t_run = clock_ns / 1e9 if clock_ns is not None else 0.0
            else:
                t_run = time.monotonic() - self.stepping[0]
        if t_run is None:
            return f'at {clock}', None
        return f'at t = {t_run:.3f} s of the run ({clock})', t_run

    def keep_running_after_failure(self):
        """Realtime: let the other nodes run on for a while after a node died.

        The bag then shows how the rest of the formation reacted (followers braking on a
        silent leader, controllers going quiet without odometry). Skipped when the recorder
        itself died. At most until the end of the run's duration.
        """
        dead = self.failed_node
        if dead is None or dead['role'] == 'recorder' or self.monitor is None:
            return
        grace = FAILURE_GRACE + max(r.odom_timeout for r in self.scenario.robots.values())
        end = self.stepping[0] + self.scenario.duration
        deadline = min(time.monotonic() + grace, max(end, time.monotonic()))
        self.progress.say(f'node {dead["node"]} {dead["exit"]}: the other nodes keep running '
                          f'for {max(0.0, deadline - time.monotonic()):.1f} s to record how the '
                          'formation reacts, then the run stops')
        while time.monotonic() < deadline:
            self.monitor.spin(0.05)

    def wait_for_graph(self):
        """Poll the graph until every expected connection exists; RunError on timeout."""
        deadline = time.monotonic() + self.args.start_timeout
        next_check = 0.0
        missing = ['(not checked yet)']
        connected_since = None
        while True:
            self.check_processes('while starting')
            now = time.monotonic()
            if now >= next_check:
                missing = self.monitor.missing()
                if missing:
                    connected_since = None
                elif connected_since is None:
                    connected_since = now
                elif now - connected_since >= (GRAPH_SETTLE if self.network is None
                                               else HOSTS_GRAPH_SETTLE):
                    return
                next_check = now + 0.05
                self.progress.show(f'waiting for the nodes to connect ({len(missing)} '
                                   f'connections missing)')
            if now > deadline:
                raise RunError(f'the nodes did not connect within {self.args.start_timeout:g} '
                               f's; missing:\n' + _indent('\n'.join(missing)))
            self.monitor.spin(0.05)

    def status_line(self, sim_t):
        errors = self.monitor.max_errors()
        wall = time.monotonic() - self.stepping[0]
        text = f't = {sim_t:7.2f} / {self.scenario.duration:g} s'
        if errors is not None:
            text += f'   max |e_l| {errors[0]:.4f} m   max |e_psi| {errors[1]:.4f} rad'
        if wall > 0 and self.mode == 'lockstep':
            text += f'   {sim_t / wall:.2f}x real time'
        return text

    def run_lockstep(self):
        sc = self.scenario
        end_ns = sc.steps * sc.period_ns
        mon = self.monitor
        last_progress, last_change = mon.clock_ns, time.monotonic()
        while True:
            mon.spin(0.05)
            self.check_processes('during the run')
            reached = (mon.clock_ns is not None and mon.clock_ns >= end_ns) \
                or mon.all_stamped(end_ns)
            if reached:
                break
            now = time.monotonic()
            if mon.clock_ns != last_progress:
                last_progress, last_change = mon.clock_ns, now
            elif now - last_change > STALL_TIMEOUT:
                at = (mon.clock_ns or 0) / 1e9
                raise RunError(f'the simulation stalled: /clock stayed at {at:.3f} s for '
                               f'{STALL_TIMEOUT:g} s (see {self.run_dir / "logs"})')
            self.progress.show(self.status_line((mon.clock_ns or 0) / 1e9))
        self.stepping = (self.stepping[0], time.monotonic())
        self.sim_end_ns = end_ns
        self.progress.show(self.status_line(end_ns / 1e9), force=True)
        # let the controllers answer the final state, so the bag holds every last message
        deadline = time.monotonic() + FLUSH_TIMEOUT
        while time.monotonic() < deadline and not mon.all_stamped(end_ns):
            mon.spin(0.05)
            self.check_processes('at the end of the run')
        self.wait_for_recorder()

    def wait_for_recorder(self):
        """Wait until the recorder has caught up: no CPU use for two windows in a row.

        Under load the recorder can lag the lockstep loop by seconds; the publishers must stay
        alive until it has taken everything (a reliable writer's history dies with it).
        """
        recorder = next(p for p in self.procs if p.spec.role == 'recorder')
        deadline = time.monotonic() + RECORDER_CATCH_UP_TIMEOUT
        quiet, last = 0, recorder.cpu_ticks()
        while quiet < 2 and time.monotonic() < deadline and last is not None:
            window = time.monotonic() + RECORDER_IDLE_WINDOW
            while time.monotonic() < window:
                self.monitor.spin(0.05)
            self.check_processes('at the end of the run')
            ticks = recorder.cpu_ticks()
            if ticks is None:
                break
            quiet = quiet + 1 if ticks - last <= RECORDER_IDLE_TICKS else 0
            last = ticks

    def run_realtime(self):
        duration = self.scenario.duration
        start = self.stepping[0]
        while True:
            elapsed = time.monotonic() - start
            if elapsed >= duration:
                break
            self.monitor.spin(min(0.05, max(0.001, duration - elapsed)))
            try:
                self.check_processes('during the run')
            except RunError:
                self.keep_running_after_failure()
                raise
            self.progress.show(self.status_line(min(elapsed, duration)))
        self.stepping = (start, time.monotonic())
        self.progress.show(self.status_line(duration), force=True)
        self.wait_for_recorder()

    def execute(self):
        """Start the nodes, wait for the graph, run, and stop (always) in order."""
        try:
            for proc in self.procs:
                proc.start()
            self.monitor = Monitor(self.scenario, self.plan, self.mode, self.domain_id)
            self.wait_for_graph()
            self.stepping = (time.monotonic(), None)
            self.monitor.call_start()
            self.stepping = (time.monotonic(), None)
            if self.network is not None:
                self.network.started(self.stepping[0])    # scheduled link cuts
            if self.mode == 'lockstep':
                self.run_lockstep()
            else:
                self.run_realtime()
            self.progress.done()
        except RunError as exc:
            self.failure = str(exc)
        except KeyboardInterrupt:
            self.interrupted = True
        finally:
            self.progress.done()
            try:
                self.shutdown()
            except KeyboardInterrupt:
                self.interrupted = True
            finally:
                kill_all(self.procs)
                if self.monitor is not None:
                    self.monitor.close()

    def shutdown(self):
        """Stop the controllers, then the simulator (and a discovery server), then the recorder.

        Each stage's exit flush waits for its readers' acknowledgements, so the readers must
        still be there: stopped together with the simulator, every follower's cmd_accel flush
        of a 10-follower lockstep run over UDP timed out (8 of 8 runs), in this order none did
        (3 runs).
        """
        controllers = [p for p in self.procs if p.spec.role in ('leader', 'follower')]
        recorder = [p for p in self.procs if p.spec.role == 'recorder']
        rest = [p for p in self.procs if p not in controllers and p not in recorder]
        for proc in self.procs:
            proc.respawn_at = None
        stop_processes(controllers)
        stop_processes(rest)
        if recorder and recorder[0].group_alive():
            deadline = time.monotonic() + RECORDER_GRACE
            while time.monotonic() < deadline and recorder[0].poll() is None:
                if self.monitor is not None:
                    self.monitor.spin(0.05)
                else:
                    time.sleep(0.05)
        stop_processes(recorder, RECORDER_STOP_TIMEOUTS)

    def teardown_hangs(self):
        """Return lines about nodes whose teardown watchdog ended them (killed by SIGALRM).

        A node's exit flushes its messages first and then destroys its DDS entities under a
        watchdog (conversions.run); a hang there loses nothing, so it is a warning.
        """
        return [f'warning: node {proc.label} hung in its DDS teardown after flushing its '
                f'messages and was ended by its watchdog (SIGALRM); last lines of '
                f'{proc.log_path}:\n' + _indent(proc.tail())
                for proc in self.procs if proc.stop_code == -signal.SIGALRM]

    def shutdown_problems(self):
        """Return lines about nodes that did not stop cleanly (exit code 0 on SIGINT)."""
        lines = []
        for proc in self.procs:
            if proc.stop_code is None or proc.stop_signal is None \
                    or proc.stop_code == -signal.SIGALRM:
                continue
            if proc.stop_code != 0 or proc.stop_signal != signal.SIGINT:
                needed = proc.stop_signal.name
                how = describe_exit(proc.stop_code)
                lines.append(f'node {proc.label} did not stop cleanly ({how} after {needed}); '
                             f'last lines of {proc.log_path}:\n' + _indent(proc.tail()))
        return lines


def _indent(text, prefix='    '):
    return '\n'.join(prefix + line for line in text.splitlines()) if text else prefix + '(empty)'


def _json_value(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_value(v) for v in value]
    return value


def _read_log(path):
    try:
        return Path(path).read_text(encoding='utf-8', errors='replace')
    except OSError:
        return ''


def _published(orch):
    """Return {topic: n} the nodes' exit reports say they published."""
    out = {}
    for p in orch.procs:
        out.update(run_verdict.published_counts(_read_log(p.log_path)))
    return out


def report(orch, summary_out=sys.stdout):
    """Analyse the run's bag, print the summary and write metrics.json; return problems."""
    from formation_control import run_analysis
    problems = []
    sc = orch.scenario
    wall = None
    if orch.stepping and orch.stepping[1] is not None:
        wall = orch.stepping[1] - orch.stepping[0]
    sim_log = next(p.log_path for p in orch.procs if p.spec.role == 'sim')
    sim = sim_report(sim_log)
    result = {'scenario': sc.name, 'source': str(orch.args.scenario), 'mode': orch.mode,
              'overrides': orch.overrides, 'run_dir': str(orch.run_dir),
              'bag': str(orch.bag_dir), 'domain_id': orch.domain_id,
              'duration': sc.duration, 'control_period': sc.control_period,
              'steps': sc.steps if orch.mode == 'lockstep' else None,
              'wall_time_stepping': wall,
              'real_time_factor': (sc.duration / wall if wall else None),
              'missed_steps': sim.get('missed_steps'), 'resends': sim.get('resends'),
              'completed': orch.failure is None and not orch.interrupted,
              'failure': orch.failure, 'failed_node': orch.failed_node,
              'interrupted': orch.interrupted}
    run = None
    if orch.bag_dir.exists():
        try:
            run = run_analysis.load_run(orch.bag_dir, sc)
        except Exception as exc:  # noqa: BLE001 - report, do not crash the summary
            problems.append(f'cannot analyse the bag {orch.bag_dir}: {exc}')
    else:
        problems.append(f'the recorder wrote no bag ({orch.bag_dir} does not exist)')
    if run is not None:
        if run.truncated:
            ends = [s.t[-1] for s in run.robots.values() if len(s)]
            held = (f'; it holds {sum(run.topic_counts.values())} readable messages'
                    + (f', odometry up to t = {max(ends):.2f} s' if ends else ''))
            problems.append(f'the bag {orch.bag_dir} is not finalised: {run.truncated}{held}')
        gap_notes = []
        if orch.mode == 'lockstep':
            restarted = {p.spec.robot for p in orch.procs
                         if p.spec.role == 'follower' and p.starts > 1}
            if None in restarted:       # the followers' shared process was restarted
                restarted = set(sc.followers)
            lost, gap_notes = lockstep_gaps(run, sc, restarted, _published(orch))
            problems.extend(lost)
        elif orch.mode == 'realtime':
            gap_notes = [f'messages lost between the nodes and the recorder on {topic}: '
                         f'{n} published, {m} recorded'
                         for topic, (n, m) in sorted(run_verdict.lost_messages(
                             _published(orch), run.topic_counts).items())]
        orch.unsafe = list(run.unsafe) + run_verdict.log_problems(
            _read_log(sim_log), [_read_log(p.log_path) for p in orch.procs
                                 if p.spec.role == 'follower'])
        for line in orch.unsafe:
            print(f'UNSAFE: {line}', file=summary_out)
        metrics = run.metrics()
        result.update({'metrics': metrics, 'min_distance': run.min_distance(),
                       'min_distance_sim': run.min_distance_sim,
                       'samples': {f: len(s.t) for f, s in run.followers.items()},
                       'topics': run.topic_counts})
        print(run_analysis.format_table(metrics), file=summary_out)
        lines = []
        md = run.min_distance()
        if md is not None:
            extra = (f' (simulator: {run.min_distance_sim:.4f} m)'
                     if run.min_distance_sim is not None else '')
            lines.append(f'minimum inter-robot distance: {md:.4f} m{extra}')
        if wall:
            lines.append(f'real-time factor: {sc.duration / wall:.2f} ({sc.duration:g} s '
                         f'simulated in {wall:.2f} s of wall time)')
        if orch.mode == 'lockstep':
            missed = sim.get('missed_steps')
            lines.append('missed lockstep steps: '
                         + (str(missed) if missed is not None else 'not reported'))
        lines.extend(gap_notes)
        print('\n'.join(lines), file=summary_out)
    hosts.report(orch, run, result, summary_out)
    print(f'bag: {orch.bag_dir}', file=summary_out)
    result['problems'] = problems
    result['unsafe'] = list(getattr(orch, 'unsafe', []))
    problems = problems + [p for p in result['unsafe'] if p not in problems]
    write_metrics_json(orch, result)
    summary_out.flush()
    return problems


SERIES_KEYS = ('e_l', 'e_psi', 'l', 'psi', 's_l', 's_psi', 'dhat_l', 'dhat_psi', 'a', 'beta')


def lockstep_gaps(run, sc, restarted=(), published=None):
    """Return (problems, notes): a line per follower whose control steps are not all in the bag.

    In lockstep every step's command and formation topics exist (the simulator waited for
    them), so a missing or partial step was lost between the nodes and the recorder: a
    problem. For a follower in ``restarted`` a gap is expected, a note: its killed process may
    have answered a step without publishing all of it, and the recorder matches the new
    process's writers one by one while the run goes on (measured: up to about 800 steps of its
    formation topics missing, its cmd_accel complete, in 5 of 9 runs of
    test_respawn_keeps_the_run_going).
    """
    import numpy as np
    problems, notes = [], []
    for name, series in run.followers.items():
        partial = np.zeros(len(series.t), dtype=bool)
        for key in SERIES_KEYS:
            partial |= np.isnan(np.asarray(getattr(series, key), dtype=float))
        missing = sc.steps - len(series.t) + int(partial.sum())
        if not missing:
            continue
        held = {t: n for t, n in run.topic_counts.items() if t.startswith(f'/{name}/')}
        sent = {t: n for t, n in (published or {}).items() if t.startswith(f'/{name}/')}
        if name not in restarted and sent and not run_verdict.lost_messages(sent, held):
            # every message its node published is in the bag: the steps did not run
            # (the run was interrupted, the follower braked, or the simulator stalled)
            notes.append(f'{name}: {missing} of the {sc.steps} control steps did not run '
                         '(interrupted, braked or stalled); every message published is in '
                         'the bag')
        elif name in restarted:
            notes.append(f'{name}: {missing} of the {sc.steps} control steps lack data in the '
                         'bag, around its restart (the killed process\'s last step; what the '
                         'new process published before the recorder matched its writers)')
        else:
            problems.append(f'the bag lacks data of {missing} of the {sc.steps} control steps '
                            f'of {name} (messages lost between the nodes and the recorder)')
    return problems, notes


def write_metrics_json(orch, result):
    """Write the run's metrics.json (non-finite numbers as null)."""
    base = {'scenario': orch.scenario.name, 'mode': orch.mode, 'run_dir': str(orch.run_dir),
            'bag': str(orch.bag_dir)}
    base.update(result)
    (orch.run_dir / 'metrics.json').write_text(
        json.dumps(_json_value(base), indent=2) + '\n', encoding='utf-8')


def main(argv=None):
    """Entry point of formation-run; returns (and exits with) the exit code."""
    args = build_parser().parse_args(argv)
    try:
        args.discovery_range = discovery_range(args.discovery_range, os.environ)
        scenario, data, overrides = effective_scenario(args.scenario, args.mode, args.duration,
                                                       args.controller)
    except UsageError as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    progress = Progress(args.quiet)
    orch = Orchestrator(args, scenario, data, overrides, progress)
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        try:
            orch.prepare()
        except OSError as exc:
            print(f'{PROG}: error: cannot prepare the run directory: {exc}', file=sys.stderr)
            return EXIT_FAILED
        except RunError as exc:        # no run directory name left, or the hosts failed
            print(f'{PROG}: error: {exc}', file=sys.stderr)
            return EXIT_FAILED
        if not args.quiet:
            progress.say(f'{scenario.name} ({orch.mode}, {scenario.duration:g} s, '
                         f'ROS_DOMAIN_ID={orch.domain_id}) in {orch.run_dir}')
        orch.execute()
        code = EXIT_OK
        if orch.failure:
            progress.say(orch.failure)
            code = EXIT_FAILED
        if orch.interrupted:
            progress.say('interrupted: the run was stopped')
            code = EXIT_INTERRUPTED
        for line in orch.teardown_hangs():
            progress.say(line)
        for line in orch.shutdown_problems():
            progress.say(line)
            if code == EXIT_OK:
                code = EXIT_FAILED
        try:
            if orch.stepping is not None:
                problems = report(orch)
            else:
                problems = []
                write_metrics_json(orch, {'completed': False, 'failure': orch.failure,
                                          'interrupted': orch.interrupted})
        except KeyboardInterrupt:
            return EXIT_INTERRUPTED
        for line in problems:
            progress.say(line)
            if code == EXIT_OK:
                code = EXIT_UNSAFE if line in getattr(orch, 'unsafe', ()) else EXIT_FAILED
        return code
    finally:
        kill_all(orch.procs)
        hosts.teardown(orch.network)
        signal.signal(signal.SIGTERM, old_term)


if __name__ == '__main__':
    sys.exit(main())
