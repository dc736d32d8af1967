"""formation-run: run a whole formation from one scenario file (ROS 2 launch's role here).

    formation-run SCENARIO [--mode lockstep|realtime] [--duration S] [--out DIR]
                  [--domain-id N] [--controller NAME] [--quiet] [--offline]
                  [--no-priority]

(``--offline``: the closed loop in this process, no nodes nor DDS, the same run directory;
formation_control.orchestration.offline_run.)

1. Validates the scenario (and the overrides) before anything starts: a bad file is one line
   on stderr naming the file, the key and the reason, exit code 2.
2. Creates the run directory ``DIR/<name>-<mode>-<YYYYmmdd-HHMMSS>/`` holding
   ``scenario.yaml`` (the effective scenario), ``params/<node>.yaml`` (one ROS params file per
   node, keyed ``/**:``), ``logs/<node>.log`` (each process's stdout and stderr), ``bag/``
   (the recorder's rosbag2/MCAP output), ``metrics.json`` and ``fastdds.xml`` (the run's
   Fast DDS transport profile: deeper shared-memory queues, so that the recorder cannot lose
   messages when it lags the lockstep loop, and a 100 ms writer heartbeat; only the
   heartbeat when FASTDDS_BUILTIN_TRANSPORTS selects the transports; not written when the
   environment names a profiles file).
3. Starts every node as its own process, in its own session, with ``python -m <module>
   --ros-args [-r __ns:=/<robot>] --params-file params/<node>.yaml``: the simulator
   (autostart off), one leader_trajectory per leader, one follower_controller per follower and
   the recorder. The run is isolated: its own ROS_DOMAIN_ID (given, else $ROS_DOMAIN_ID, else
   the first free one from a pid-derived start; orchestration.domains: one run per domain)
   and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST by default. In realtime the simulator, leaders,
   followers and recorder start at niceness -10 (formation_control.orchestration.priority;
   one warning line when the OS refuses it, the run goes on; ``--no-priority``: none).
4. Waits, from its own rclpy node, until the graph is connected (every expected publisher and
   subscription on every topic, the recorder on all of them, the start service), then calls
   ``/unicycle_sim/start`` until the simulator's writers have matched every subscription.
5. Shows progress on one line (stderr) unless ``--quiet``; ends when /clock reaches the
   duration (lockstep) or after the wall-clock duration (realtime), and stops the nodes
   gracefully (SIGINT, then SIGTERM, then SIGKILL to each process group): the controllers,
   then the simulator, the recorder last.
6. Prints the metrics table (formation_control.core.metrics, computed from the bag by
   formation_control.analysis.runs), the minimum inter-robot distance, the real-time factor,
   missed lockstep steps and the bag's path, and writes metrics.json.

A node that dies is restarted when its robot has ``respawn: true``; otherwise the run ends with
a message naming the node, its exit code and the tail of its log (the bag is still
finalised). Ctrl-C (or SIGTERM) stops the run cleanly. No process of the run outlives it.

Exit codes: 0 success; 1 the run failed (a node died or refused to start, the graph did not
connect, the bag is unusable); 2 bad command line or scenario (nothing started); 130
interrupted.
"""

import argparse
import datetime
import math
import os
import signal
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, TextIO, Tuple, TYPE_CHECKING

from formation_control.formation import node_params
from formation_control.formation.scenario import ScenarioError
from formation_control.formation.scenario_overrides import effective_scenario, scenario_file_text
from formation_control.orchestration import hosts
from formation_control.orchestration import capacity
from formation_control.orchestration import domains
from formation_control.orchestration import graph_watch
from formation_control.orchestration import priority
from formation_control.orchestration import staged_stop
from formation_control.orchestration import stop_signals
from formation_control.controllers import CONTROLLERS
from formation_control.orchestration.errors import (
    EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_UNSAFE, EXIT_USAGE, PROG, RunError, UsageError)
from formation_control.orchestration.run_setup import make_run_dir
from formation_control.orchestration.processes import (
    describe_exit, kill_all, NodeProcess, stop_processes, STOP_TIMEOUTS)
from formation_control.orchestration.graph import Monitor
from formation_control.orchestration.dds_env import (
    child_environment, discovery_range, DISCOVERY_RANGES, group_followers, node_command,
    PROFILE_VARIABLES)
from formation_control.orchestration.summary import (
    _indent, bag_write_failure, report, write_metrics_json)

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario

DEFAULT_OUT = os.path.join('out', 'runs')
MAX_DOMAIN_ID = domains.MAX_DOMAIN_ID
AUTO_DOMAIN_IDS = domains.AUTO_DOMAIN_IDS
RESPAWN_DELAY = 1.0          # s before a respawn
MAX_RESPAWNS = 10            # per node and run
STALL_TIMEOUT = 30.0         # s without progress of /clock (lockstep) before giving up
GRAPH_SETTLE = 0.3           # s the graph must stay connected (other participants' views lag)
# across hosts UDP discovery lags more: a reader not yet matched misses the simulator's first
# odometry, and that step is then re-sent only after 2 s
HOSTS_GRAPH_SETTLE = 1.0
RECORDER_IDLE_WINDOW = 0.3   # s; the recorder has caught up when it stays idle for two
RECORDER_IDLE_TICKS = 2      # windows in a row (CPU clock ticks, usually 10 ms, per window)
RECORDER_CATCH_UP_TIMEOUT = 30.0
FLUSH_TIMEOUT = 5.0          # s to wait for the last stamp's commands after the end
RECORDER_GRACE = 0.5         # s between the other nodes' exit and the recorder's SIGINT
RECORDER_STOP_TIMEOUTS = (20.0, 5.0, 2.0)
# realtime: after a node died (without respawn), the others keep running this long plus the
# largest odom_timeout, so the bag records how the formation reacts (followers braking)
FAILURE_GRACE = 3.0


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


def build_parser() -> argparse.ArgumentParser:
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
                        help='ROS_DOMAIN_ID of the run, refused if in use (default: '
                             '$ROS_DOMAIN_ID, else a free one derived from the pid)')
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
                             'of multicast; see formation_control.orchestration.hosts')
    parser.add_argument('--offline', action='store_true',
                        help='run the closed loop in this process without DDS (no nodes): '
                             'the same run directory, bag topics and metrics as a lockstep '
                             'run (orchestration.offline_run); DDS options are ignored')
    parser.add_argument('--no-priority', action='store_true',
                        help='start every node at the normal CPU priority (default: in '
                             'realtime the simulator, leaders, followers and recorder run at '
                             f'niceness {priority.REALTIME_NICENESS}, in lockstep the recorder, '
                             'when the OS permits)')
    parser.add_argument('--followers-in-one-process', action='store_true',
                        help='host every follower_controller in one process (follower_controller '
                             '--robots: one executor, one DDS participant)')
    return parser


domain_in_use = domains.ports_in_use     # (kept for callers of the old name)


# --- processes --------------------------------------------------------------------------------


# --- the graph ------------------------------------------------------------------------------


# --- the run ---------------------------------------------------------------------------------

class Progress:
    """One updating status line on stderr (nothing when quiet)."""

    def __init__(self, quiet: bool, stream: TextIO = sys.stderr) -> None:
        self.quiet = quiet
        self.stream = stream
        self.tty = hasattr(stream, 'isatty') and stream.isatty()
        self.period = 0.2 if self.tty else 5.0
        self.last = 0.0
        self.width = 0

    def show(self, text: str, force: bool = False) -> None:
        """Redraw the status line with ``text`` (at most every REFRESH s unless ``force``)."""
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

    def done(self) -> None:
        """End the status line."""
        if not self.quiet and self.width:
            self.stream.write('\n')
            self.stream.flush()
            self.width = 0

    def say(self, text: str) -> None:
        """Print a message on its own line (interrupting the status line)."""
        if self.width:
            self.done()
        print(f'{PROG}: {text}', file=sys.stderr, flush=True)


class Orchestrator:
    """One formation run (see the module docstring)."""

    def __init__(self, args: argparse.Namespace, scenario: 'Scenario', data: Dict[str, Any],
                 overrides: Dict[str, Any], progress: 'Progress') -> None:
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
        self.domain_lease = None   # domains.DomainLease, held until the process ends
        self.graph_watch = None    # graph_watch.GraphWatch, from the monitor's start
        self.network = None        # orchestration.hosts.Placement of a multi-host run
        self.failed_node = None    # {'node', 'fqn', 'role', 'exit', 'phase', 't', ...}
        self.unsafe = []           # why the run was unsafe (analysis.verdict): exit EXIT_UNSAFE
        self.niceness = {}         # {label: niceness} each node started at (from /proc)

    # -- set-up ----------------------------------------------------------------------------
    def prepare(self) -> None:
        """Create the run directory with scenario.yaml, params/ and logs/."""
        sc = self.scenario
        self.run_dir = make_run_dir(self.args.out, sc.name, self.mode)
        (self.run_dir / 'params').mkdir()
        (self.run_dir / 'logs').mkdir()
        self.bag_dir = self.run_dir / 'bag'
        (self.run_dir / 'scenario.yaml').write_text(
            scenario_file_text(self.args.scenario, self.data, self.overrides), encoding='utf-8')
        self.plan = node_params.node_plan(sc, self.mode, self.bag_dir, self.args.compression)
        if self.domain_lease is None:       # main() takes it before anything is created
            self.domain_lease = domains.acquire(self.args.domain_id)
        self.domain_id = self.domain_lease.domain_id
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
            self.procs.append(proc)
        if getattr(self.args, 'followers_in_one_process', False):
            self.procs = group_followers(self.procs, self.run_dir, env)
        raise_priority = not getattr(self.args, 'no_priority', False)
        for proc in self.procs:
            proc.niceness = priority.target_niceness(proc.spec.role, self.mode, raise_priority)
        try:
            self.network = hosts.place(self, NodeProcess)   # hosts: namespaces, UDP, discovery
        except hosts.HostError as exc:
            raise RunError(f'cannot set up the hosts: {exc}') from None

    # -- watching ---------------------------------------------------------------------------
    def check_processes(self, phase: str) -> None:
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
            disk = bag_write_failure(proc, self.run_dir) if proc.spec.role == 'recorder' \
                else None
            if disk:
                self.failed_node = {'node': proc.label, 'fqn': proc.spec.fqn,
                                    'role': proc.spec.role, 'exit': describe_exit(code),
                                    'phase': phase, 't': t_run}
                raise RunError(f'{disk} ({phase}, {when})')
            self.failed_node = {'node': proc.label, 'fqn': proc.spec.fqn, 'role': proc.spec.role,
                                'exit': describe_exit(code), 'phase': phase, 't': t_run,
                                'wall_clock': datetime.datetime.now().isoformat(
                                    timespec='milliseconds')}
            raise RunError(f'node {proc.label} ({proc.spec.fqn}) {describe_exit(code)} '
                           f'{phase}{more} {when}; last lines of {proc.log_path}:\n'
                           + _indent(proc.tail()))
        if self.graph_watch is not None:
            problem = self.graph_watch.check(self.respawned_names())
            if problem:
                raise RunError(f'{problem} ({phase}, {self.when()[0]})')

    def respawned_names(self) -> List[str]:
        """Return the node names of processes that were restarted (graph_watch tolerance)."""
        names = set()
        for proc in self.procs:
            if proc.starts > 1:
                names |= ({s.fqn for s in self.plan if s.role == 'follower'}
                          if proc.spec.role == 'follower' and proc.spec.robot is None
                          else {proc.spec.fqn})
        return names

    def when(self) -> Tuple[str, Optional[float]]:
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

    def keep_running_after_failure(self) -> None:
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

    def wait_for_graph(self) -> None:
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

    def status_line(self, sim_t: float) -> str:
        """Return the progress line at simulated time ``sim_t`` s (with the largest errors)."""
        errors = self.monitor.max_errors()
        wall = time.monotonic() - self.stepping[0]
        text = f't = {sim_t:7.2f} / {self.scenario.duration:g} s'
        if errors is not None:
            text += f'   max |e_l| {errors[0]:.4f} m   max |e_psi| {errors[1]:.4f} rad'
        if wall > 0 and self.mode == 'lockstep':
            text += f'   {sim_t / wall:.2f}x real time'
        return text

    def run_lockstep(self) -> None:
        """Start the simulator and wait for every step (RunError on a stall or a failure)."""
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

    def wait_for_recorder(self) -> None:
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

    def run_realtime(self) -> None:
        """Start the simulator and let the run go for its duration (RunError on a failure)."""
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

    def execute(self) -> None:
        """Start the nodes, wait for the graph, run, and stop (always) in order."""
        try:
            for proc in self.procs:
                proc.start()
            self.niceness = priority.applied(self.procs)
            refused = priority.shortfall(self.procs, self.niceness)
            # lockstep: as before, silent (only its recorder is raised; metrics.json says it)
            if refused and self.mode == 'realtime':
                self.progress.say(refused)
            self.monitor = Monitor(self.scenario, self.plan, self.mode, self.domain_id)
            self.graph_watch = graph_watch.GraphWatch(
                self.monitor.node, self.plan, self.scenario,
                say=None if self.args.quiet else self.progress.say)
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
            # a further Ctrl-C is only noted until the bag is finished; the next one kills
            with stop_signals.ShutdownSignals(self.progress.say):
                try:
                    self.shutdown()
                except KeyboardInterrupt:
                    self.interrupted = True
                    self.progress.say('killing every node of the run now')
                finally:
                    kill_all(self.procs)
                    if self.monitor is not None:
                        self.monitor.close()

    def shutdown(self) -> None:
        """Stop the controllers, then the simulator (and a discovery server), then the recorder.

        Each stage's exit flush waits for its readers' acknowledgements, so the readers must
        still be there: a follower stopped together with the simulator loses its reader and
        its cmd_accel flush times out.
        """
        controllers = [p for p in self.procs if p.spec.role in ('leader', 'follower')]
        recorder = [p for p in self.procs if p.spec.role == 'recorder']
        rest = [p for p in self.procs if p not in controllers and p not in recorder]
        for proc in self.procs:
            proc.respawn_at = None
        signalled = {}
        flushed = (staged_stop.flush_probe(self.monitor.node, self.procs, self.plan,
                                           self.scenario.robots)
                   if self.monitor is not None else (lambda proc: False))
        staged_stop.stop_stage(controllers, flushed, STOP_TIMEOUTS[0], signalled, self._idle)
        staged_stop.stop_stage(rest, flushed, STOP_TIMEOUTS[0], signalled, self._idle)
        if recorder and recorder[0].group_alive():
            deadline = time.monotonic() + RECORDER_GRACE
            while time.monotonic() < deadline and recorder[0].poll() is None:
                if self.monitor is not None:
                    self.monitor.spin(0.05)
                else:
                    time.sleep(0.05)
        stop_processes(recorder, RECORDER_STOP_TIMEOUTS)
        staged_stop.reap(signalled, STOP_TIMEOUTS, self._idle)

    def _idle(self):
        if self.monitor is not None:
            self.monitor.spin(0.02)
        else:
            time.sleep(0.02)

    def teardown_hangs(self) -> List[str]:
        """Return lines about nodes whose teardown watchdog ended them (killed by SIGALRM).

        A node's exit flushes its messages first and then destroys its DDS entities under a
        watchdog (ros.runtime.run); a hang there loses nothing, so it is a warning.
        """
        return [f'warning: node {proc.label} hung in its DDS teardown after flushing its '
                f'messages and was ended by its watchdog (SIGALRM); last lines of '
                f'{proc.log_path}:\n' + _indent(proc.tail())
                for proc in self.procs if proc.stop_code == -signal.SIGALRM]

    def shutdown_problems(self) -> List[str]:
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


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of formation-run; returns (and exits with) the exit code."""
    args = build_parser().parse_args(argv)
    try:
        args.discovery_range = discovery_range(args.discovery_range, os.environ)
        scenario, data, overrides = effective_scenario(args.scenario, args.mode, args.duration,
                                                       args.controller)
        too_large = capacity.check(scenario, scenario.time_mode)
        if too_large:
            raise UsageError(f'{args.scenario}: {too_large}')
        # the look at a busy domain's graph must discover as the run will
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = args.discovery_range
        try:
            lease = domains.acquire(args.domain_id)
        except (domains.DomainInUse, ValueError) as exc:
            raise UsageError(str(exc)) from None
    except (UsageError, ScenarioError) as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    if args.offline:
        if args.mode == 'realtime':
            print(f'{PROG}: error: --offline runs in lockstep, not with --mode realtime',
                  file=sys.stderr)
            return EXIT_USAGE
        from formation_control.orchestration.offline_run import run_offline
        try:
            if scenario.time_mode != 'lockstep':   # the offline loop is lockstep's time
                scenario, data, overrides = effective_scenario(
                    args.scenario, 'lockstep', args.duration, args.controller)
            return run_offline(args, scenario, data, overrides)
        except OSError as exc:
            print(f'{PROG}: error: cannot write the run directory: {exc}', file=sys.stderr)
            return EXIT_FAILED
    progress = Progress(args.quiet)
    orch = Orchestrator(args, scenario, data, overrides, progress)
    orch.domain_lease = lease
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
        except OSError as exc:        # a full disk: metrics.json cannot be written
            progress.say(f'error: {exc.strerror}')
            return EXIT_FAILED if code == EXIT_OK else code
        for line in problems:
            progress.say(line)
            if code == EXIT_OK:
                code = EXIT_UNSAFE if line in orch.unsafe else EXIT_FAILED
        return code
    finally:
        kill_all(orch.procs)
        hosts.teardown(orch.network)
        signal.signal(signal.SIGTERM, old_term)


if __name__ == '__main__':
    sys.exit(main())
