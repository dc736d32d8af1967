"""formation-bench's DDS rows: lockstep and realtime formations, their floors, the recorder.

Rows (each figure beside a baseline measured in the same run):

3. lockstep over DDS: the real-time factor of ``formation-run`` (the real orchestrator, every
   node its own process, the recorder recording every topic) for the paper scenario (2
   followers) and for V formations of 5, 10 and 20 followers (``load_test.scenario_data``),
   against the offline closed loop of the same scenario (``closed_loop.simulate``) timed in
   the same run; 10 followers also with every follower in one process;
4. realtime 100 Hz: the followers' control timer rate, period error |Δt − T| p50/p99/max and
   odometry-to-command latency p50/p99 of ``formation-run --mode realtime`` with 2, 5, 10 and
   20 followers, each follower its own process and all followers in one process, from the
   followers' exit logs (medians over the followers); against the floor measured alone just
   before: a bare timer in an empty node (rate, period error) and a ping-pong of the same
   messages (Odometry out, AccelStamped back) between two processes (latency);
5. recorder: the messages/s the recorder took without loss in the largest realtime run
   (published counts from the nodes' exit logs against the bag), against the mcap-level
   ``BagWriter`` alone writing the same raw messages.

Every process is started in its own session with its own ROS_DOMAIN_ID (170-189), every wait
is bounded and every process group started is killed in a ``finally``. The child roles are
this module's command line: ``python -m formation_control.bench.dds {timer,echo,ping} ...``
(each prints one JSON line on stdout at its end).
"""

import argparse
import json
import math
import os
from pathlib import Path
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from typing import Any, Collection, Dict, Iterable, List, Optional, Sequence, Tuple

from formation_control.ros import exit_report

NS = 1_000_000_000
PING_TOPIC = '/bench/odom'
PONG_TOPIC = '/bench/cmd_accel'


# --- statistics ----------------------------------------------------------------------------

def percentile(values: Sequence[float], fraction: float) -> float:
    """Return the ``fraction`` quantile of ``values`` (nearest rank; nan when empty)."""
    if not values:
        return math.nan
    ordered = sorted(values)
    index = min(len(ordered) - 1, max(0, int(math.ceil(fraction * len(ordered))) - 1))
    return ordered[index]


def period_stats(times_ns: Sequence[int], period_ns: int) -> Dict[str, float]:
    """Return rate (Hz) and period error |Δt − T| p50/p99/max (s) of event times (ns)."""
    if len(times_ns) < 3:
        return {'rate': math.nan, 'err_p50': math.nan, 'err_p99': math.nan,
                'err_max': math.nan, 'count': len(times_ns)}
    errors = [abs(b - a - period_ns) / NS for a, b in zip(times_ns, times_ns[1:])]
    return {'rate': (len(times_ns) - 1) * NS / (times_ns[-1] - times_ns[0]),
            'err_p50': percentile(errors, 0.5), 'err_p99': percentile(errors, 0.99),
            'err_max': max(errors), 'count': len(times_ns)}


# --- child roles (each a small rclpy process) ------------------------------------------------

class _Child:
    """rclpy set-up of a child role: one context, one node, one EventsExecutor, a deadline."""

    def __init__(self, name):
        import rclpy
        from rclpy.experimental import EventsExecutor
        from rclpy.signals import SignalHandlerOptions
        self.rclpy = rclpy
        self.stop = []
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda s, f: self.stop.append(s))
        self.node = rclpy.create_node(name, start_parameter_services=False)
        self.executor = EventsExecutor()
        self.executor.add_node(self.node)

    def spin_until(self, done, timeout):
        """Spin until ``done()`` is true, a signal or ``timeout`` s; return done()."""
        deadline = time.monotonic() + timeout
        while not self.stop and not done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return done()

    def close(self, result):
        """Print the JSON result line and shut rclpy down."""
        print(json.dumps(result), flush=True)
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            self.rclpy.try_shutdown()


def _odometry_template():
    """Return (buffer, packers): the simulator's pre-serialized Odometry."""
    from nav_msgs.msg import Odometry
    from sim_nodes.sim_messages import ODOM_FIELDS, RawTemplate
    msg = Odometry()
    msg.header.frame_id = 'world'
    msg.child_frame_id = 'robot2/base_link'
    template = RawTemplate(msg, ODOM_FIELDS)
    return template.buffer, template.packers


def role_timer(args: argparse.Namespace) -> Optional[int]:
    """Record the callback times of a bare timer in an empty node for ``duration`` s."""
    child = _Child('bench_timer')
    times = []
    period_ns = int(round(args.period * NS))
    cpu0 = time.process_time()
    child.node.create_timer(args.period, lambda: times.append(time.monotonic_ns()))
    end = time.monotonic() + args.duration
    child.spin_until(lambda: time.monotonic() >= end, args.duration + 1.0)
    result = period_stats(times, period_ns)
    result['cpu_per_tick_us'] = (time.process_time() - cpu0) / max(1, len(times)) * 1e6
    child.close(result)


def role_echo(args: argparse.Namespace) -> Optional[int]:
    """Answer every Odometry on /bench/odom with an AccelStamped of its stamp (a follower)."""
    from geometry_msgs.msg import AccelStamped
    from nav_msgs.msg import Odometry
    from formation_control.ros import conversions, odometry, qos
    child = _Child('bench_echo')
    reader = odometry.OdometryReader('world')
    writer = conversions.accel_writer('robot2/base_link')
    pub = child.node.create_publisher(AccelStamped, PONG_TOPIC, qos.STATE_QOS)
    count = [0, None]

    def on_odom(data):
        sample = reader.read(data)
        pub.publish(writer.data(sample.stamp_ns, sample.fields[0], 0.0, 0.0, 0.0, 0.0, 0.0))
        if count[1] is None:
            count[1] = time.process_time()
        count[0] += 1
    child.node.create_subscription(Odometry, PING_TOPIC, on_odom, qos.INPUT_QOS, raw=True)
    child.spin_until(lambda: False, args.duration)
    cpu = time.process_time() - count[1] if count[1] is not None else math.nan
    child.close({'echoed': count[0], 'cpu_per_echo_us': cpu / max(1, count[0] - 1) * 1e6})


def role_ping(args: argparse.Namespace) -> Optional[int]:
    """Send Odometry to the echo and time the AccelStamped answers (RTT, CPU per round)."""
    from geometry_msgs.msg import AccelStamped
    from nav_msgs.msg import Odometry
    from formation_control.ros import qos
    child = _Child('bench_ping')
    node = child.node
    buf, packers = _odometry_template()
    (pack_sec, off_sec), (pack_nsec, off_nsec) = packers[0], packers[1]
    pub = node.create_publisher(Odometry, PING_TOPIC, qos.STATE_QOS)
    rtts = []
    state = {'sent': None, 'rounds': 0, 'chain': False}
    stamp_of = struct.Struct('<iI').unpack_from

    def send():
        now = time.time_ns()
        sec, nsec = divmod(now, NS)
        pack_sec(buf, off_sec, sec)
        pack_nsec(buf, off_nsec, nsec)
        state['sent'] = now
        pub.publish(bytes(buf))

    def on_pong(data):
        now = time.time_ns()
        sec, nsec = stamp_of(data, 4)
        rtts.append(now - (sec * NS + nsec))
        state['rounds'] += 1
        if state['chain'] and state['rounds'] < args.rounds:
            send()
    node.create_subscription(AccelStamped, PONG_TOPIC, on_pong, qos.INPUT_QOS, raw=True)
    matched = child.spin_until(lambda: pub.get_subscription_count() > 0
                               and node.count_publishers(PONG_TOPIC) > 0, args.timeout)
    if not matched:
        child.close({'error': 'the echo did not connect'})
        return 1
    # a few warm-up rounds, then the measurement
    for _ in range(20):
        before = state['rounds']
        send()
        child.spin_until(lambda: state['rounds'] > before, 1.0)
    rtts.clear()
    state['rounds'] = 0
    start, cpu0 = time.monotonic(), time.process_time()
    if args.rate == 0:
        state['chain'] = True
        send()
        child.spin_until(lambda: state['rounds'] >= args.rounds, args.timeout)
    else:
        node.create_timer(1.0 / args.rate, send)
        child.spin_until(lambda: time.monotonic() - start >= args.duration, args.timeout)
    wall, cpu = time.monotonic() - start, time.process_time() - cpu0
    lat = [r / NS for r in rtts]
    child.close({'rounds': state['rounds'], 'wall': wall,
                 'rounds_per_s': state['rounds'] / wall if wall else math.nan,
                 'cpu_per_round_us': cpu / max(1, state['rounds']) * 1e6,
                 'rtt_p50': percentile(lat, 0.5), 'rtt_p99': percentile(lat, 0.99),
                 'rtt_max': max(lat) if lat else math.nan})
    return 0


# --- the parent: processes, runs, rows -------------------------------------------------------

class Domains:
    """Hand out ROS_DOMAIN_IDs from ``ids`` in turn (a run's id is free again after its run)."""

    def __init__(self, ids: Iterable[int] = range(170, 190)) -> None:
        self.ids = list(ids)
        self.next = 0

    def take(self) -> int:
        """Return the next domain id."""
        value = self.ids[self.next % len(self.ids)]
        self.next += 1
        return value


def _environment(domain_id):
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _start(cmd, env, log=None):
    if log is None:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                start_new_session=True, text=True)
    with open(log, 'w', encoding='utf-8') as out:     # the child keeps its own descriptor
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True, text=True)


def _stop(procs, timeout=10.0):
    """SIGINT each process group, then SIGKILL whatever is left after ``timeout``."""
    for proc in procs:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + timeout
    for proc in procs:
        try:
            proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(5.0)


def _json_line(text):
    for line in reversed((text or '').splitlines()):
        if line.startswith('{'):
            return json.loads(line)
    raise RuntimeError(f'no result line in the output: {(text or "")[-300:]!r}')


def _child(role, args, domain_id, timeout):
    """Run one child role alone; return its JSON result."""
    cmd = [sys.executable, '-m', 'formation_control.bench.dds', role] + [str(a) for a in args]
    proc = _start(cmd, _environment(domain_id))
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        _stop([proc])
    result = _json_line(out)
    if 'error' in result:
        raise RuntimeError(f'bench_dds {role}: {result["error"]}')
    return result


def timer_floor(domains: 'Domains', period: float = 0.01, duration: float = 5.0
                ) -> Dict[str, Any]:
    """Return the bare timer's period statistics (an empty node on the EventsExecutor)."""
    return _child('timer', ['--period', period, '--duration', duration], domains.take(),
                  duration + 30.0)


def ping_pong(domains: 'Domains', rate: float = 100.0, duration: float = 5.0
              ) -> Dict[str, Any]:
    """Return the ping-pong RTT statistics at ``rate`` Hz (and, at rate 0, rounds/s)."""
    domain = domains.take()
    echo = _start([sys.executable, '-m', 'formation_control.bench.dds', 'echo', '--duration',
                   str(duration + 40.0)], _environment(domain))
    try:
        return _child('ping', ['--rate', rate, '--duration', duration, '--rounds', 2000,
                               '--timeout', duration + 30.0], domain, duration + 40.0)
    finally:
        _stop([echo])


def formation_scenario(base: Path, followers: int, mode: str, duration: float, work: Path
                       ) -> Path:
    """Write the scenario of a bench run; return its path.

    2 followers: the paper scenario ``base``; more: a V of ``followers`` (load_test). Lockstep
    runs use the paper's controller without input limits; realtime runs the load test's
    ``smooth_dit_smc_ndob`` with |a| ≤ 2, |β| ≤ 20 (the paper's sign law, unlimited, was seen
    to diverge with 10 followers on a saturated machine, where commands arrive late).

    Args:
        base: the paper scenario file.
        followers: the number of followers.
        mode: ``lockstep`` or ``realtime``.
        duration: the run's length in s.
        work: the directory to write into.
    """
    import yaml
    from formation_control.bench.load_test import scenario_data
    if followers == 2:
        return base
    if mode == 'lockstep':
        data = scenario_data(followers, duration, 0.01, controller='dit_smc_ndob', limits=None)
    else:
        data = scenario_data(followers, duration, 0.01)
    data['time_mode'] = mode
    path = Path(work) / f'v{followers}-{mode}.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding='utf-8')
    return str(path)


def run_formation(scenario: Path, mode: str, duration: float, domain_id: int, work: Path,
                  one_process: bool = False, timeout: Optional[float] = None
                  ) -> Tuple[Dict[str, Any], Path]:
    """Run formation-run; return (metrics.json data, run directory)."""
    out = Path(tempfile.mkdtemp(prefix=f'{mode}-', dir=work))
    cmd = [sys.executable, '-m', 'formation_control.cli.run', str(scenario), '--mode', mode,
           '--duration', str(duration), '--out', str(out), '--domain-id', str(domain_id),
           '--quiet']
    if one_process:
        cmd.append('--followers-in-one-process')
    proc = _start(cmd, _environment(domain_id), log=out / 'formation-run.txt')
    limit = timeout or 120.0 + 5.0 * duration
    try:
        proc.wait(limit)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f'formation-run did not finish within {limit:g} s: see '
                           f'{out}/formation-run.txt') from None
    finally:
        _stop([proc], timeout=30.0)
    found = sorted(out.glob('*/metrics.json'))
    if not found:
        raise RuntimeError(f'formation-run wrote no metrics.json: see {out}/formation-run.txt')
    data = json.loads(found[-1].read_text(encoding='utf-8'))
    if data.get('failure'):
        raise RuntimeError(f'formation-run failed: {data["failure"]} (see {found[-1].parent})')
    return data, found[-1].parent


def offline_rtf(scenario: Path, duration: float) -> float:
    """Return the offline closed loop's real-time factor for ``scenario`` over ``duration``."""
    from formation_control.formation.closed_loop import simulate
    from formation_control.formation.scenario import load_scenario
    sc = load_scenario(scenario)
    steps = int(round(duration / (sc.period_ns / 1e9)))
    start = time.perf_counter()
    simulate(sc, steps=steps)
    return duration / (time.perf_counter() - start)


def _first_line(exc, limit=300):
    return str(exc).splitlines()[0][:limit]


def _label(followers, one_process):
    where = 'all in one process' if one_process else 'a process each'
    return f'{followers} followers, {where}'


def cpu_per_step(log_dir: Path) -> Dict[str, float]:
    """Return {node: µs of process CPU per step} from the nodes' exit reports.

    The recorder reports its CPU per message; per step it is that times its messages over
    the simulator's steps (key 'recorder'). The simulator's key is 'unicycle_sim'.
    """
    out, steps, recorder_us = {}, None, None
    for r in exit_report.read(log_dir):
        if r.get('role') == 'simulator':
            out['unicycle_sim'] = round(r.get('cpu_per_step_us', 0))
            steps = r.get('steps')
        elif r.get('role') == 'recorder' and 'cpu_per_message_us' in r:
            recorder_us = sum(r['recorded'].values()) * r['cpu_per_message_us']
        elif 'cpu_per_step_us' in r:
            out[r['node'].lstrip('/').replace('/', '.')] = round(r['cpu_per_step_us'])
    if recorder_us is not None and steps:
        out['recorder'] = round(recorder_us / steps)
    return out


def _cpu_detail(cpu, single):
    """Return the CPU-per-step note of a run (in one process every node logs the process's)."""
    sim = cpu.get('unicycle_sim')
    fol = [v for k, v in cpu.items() if k.endswith('follower_controller')]
    lead = sum(v for k, v in cpu.items() if k.endswith('leader_trajectory'))
    if sim is None or not fol:
        return 'CPU per step: not in the logs'
    fol_total = max(fol) if single else sum(fol)
    each = 'one process' if single else f'{statistics.median(fol):.0f} each'
    nodes = sim + lead + fol_total
    text = (f'CPU µs/step: sim {sim}, leader {lead}, followers {fol_total} ({each}); '
            f'these nodes {nodes}')
    if 'recorder' in cpu:
        text += f', with the recorder {nodes + cpu["recorder"]} (recorder {cpu["recorder"]})'
    return text + ' (orchestrator not counted)'


def lockstep_rows(scenario: Path, domains: 'Domains', work: Path,
                  followers: Sequence[int] = (2, 5, 10, 20), duration: float = 10.0,
                  one_process: Collection[int] = (10,)) -> List[Dict[str, Any]]:
    """Row 3: lockstep real-time factor over DDS against the offline loop (and the floor)."""
    from formation_control.bench.rows import row
    rows = []
    configs = [(n, False) for n in followers] + [(n, True) for n in one_process
                                                 if n in followers]
    for n, single in configs:
        path = formation_scenario(scenario, n, 'lockstep', duration, work)
        base = offline_rtf(path, duration)
        target = {2: '≥ 20', 10: '≥ 5'}.get(n)
        try:
            data, run_dir = run_formation(path, 'lockstep', duration, domains.take(), work,
                                          single)
        except RuntimeError as exc:
            rows.append(row(f'lockstep over DDS, RTF at 10 ms, {_label(n, single)}', None,
                            '× real time', 'offline closed loop of the same scenario', base,
                            target=target, detail=f'FAILED: {_first_line(exc)}'))
            continue
        rtf = data['real_time_factor']
        detail = _cpu_detail(cpu_per_step(run_dir / 'logs'), single)
        if data.get('missed_steps'):     # each one is a step_timeout (2 s) of waiting
            detail += (f'; {data["missed_steps"]} missed lockstep step(s): the simulator '
                       'waited its step_timeout and re-sent the odometry')
        rows.append(row(f'lockstep over DDS, RTF at 10 ms, {_label(n, single)}', rtf,
                        '× real time', 'offline closed loop of the same scenario', base,
                        target=target, detail=detail))
        if n == 2 and not single:
            pong = ping_pong(domains, rate=0.0)
            rows.append(row('lockstep over DDS, RTF at 10 ms, paper scenario', rtf,
                            '× real time', 'one Odometry → AccelStamped round trip per step '
                            'between two processes (ping-pong without pause) × 10 ms',
                            pong['rounds_per_s'] * 0.01, target=target,
                            detail=f'ping-pong: {pong["cpu_per_round_us"]:.0f} µs CPU per '
                                   f'round, RTT p50 {pong["rtt_p50"] * 1e6:.0f} µs'))
    return rows


def follower_timing(log_dir: Path) -> Dict[str, float]:
    """Return the followers' own realtime timing (medians over the followers), in s and Hz.

    From each follower's exit report: its control timer's rate and period error |Δt − T|
    p50/p99/max, and the odometry-to-command latency p50/p99 (system time after the step's
    publications minus the odometry stamp, which the simulator takes from the system clock).
    """
    found = []
    for r in exit_report.of_role(exit_report.read(log_dir), 'follower'):
        if 'period_error_s' in r and 'latency_s' in r:
            e, lat = r['period_error_s'], r['latency_s']
            found.append([e['p50'], e['p99'], e['max'], r['timer_rate_hz'], lat['p50'],
                          lat['p99']])
    if not found:
        raise RuntimeError(f'no follower timing in the exit reports of {log_dir}')
    med = [statistics.median(column) for column in zip(*found)]
    return {'followers': len(found), 'err_p50': med[0], 'err_p99': med[1],
            'err_max': med[2], 'rate': med[3], 'lat_p50': med[4], 'lat_p99': med[5]}


def recorder_loss(run_dir: Path) -> Tuple[int, int, Dict[str, int]]:
    """Return (messages recorded, messages published, {topic: lost}) of a run."""
    from formation_control.bench.load_test import bag_counts, published_counts
    published = published_counts(Path(run_dir) / 'logs')
    recorded, _ = bag_counts(Path(run_dir) / 'bag')
    lost = {t: n - recorded.get(t, 0) for t, n in published.items() if n > recorded.get(t, 0)}
    return sum(recorded.values()), sum(published.values()), lost


def writer_rate(bag_dir: Path, repeat: int = 2) -> Tuple[float, float]:
    """Return (messages/s of BagWriter alone rewriting ``bag_dir``, the bag's sustained rate).

    The sustained rate is the median count of the 1 s bins of log time that hold at least half
    the busiest bin's messages (the run proper, not its start and end).

    Args:
        bag_dir: a recorded bag.
        repeat: timed repeats.
    """
    from formation_control.bag import BagWriter, open_bag
    with open_bag(bag_dir) as bag:
        topics = [(t.name, t.type) for t in bag.topics()]
        messages = [(m.topic, m.data, m.log_time_ns) for m in bag.messages()]
    times = []
    with tempfile.TemporaryDirectory(prefix='bench-writer-') as tmp:
        for k in range(repeat):
            start = time.perf_counter()
            with BagWriter(Path(tmp) / f'b{k}') as writer:
                for name, type_name in topics:
                    writer.add_topic(name, type_name)
                write = writer.write
                for topic, data, log_ns in messages:
                    write(topic, data, log_ns)
            times.append(time.perf_counter() - start)
    bins = {}
    for _, _, log_ns in messages:
        bins[log_ns // NS] = bins.get(log_ns // NS, 0) + 1
    busy = [n for n in bins.values() if n >= 0.5 * max(bins.values())] if bins else [math.nan]
    return len(messages) / statistics.median(times), statistics.median(busy)


def realtime_rows(scenario: Path, domains: 'Domains', work: Path,
                  followers: Sequence[int] = (2, 5, 10, 20), duration: float = 6.0,
                  one_process: Collection[int] = (2, 5, 10, 20)) -> List[Dict[str, Any]]:
    """Rows 4 and 5: realtime 100 Hz against the bare timer and the ping-pong; the recorder."""
    from formation_control.bench.rows import row
    rows = []
    pong = ping_pong(domains)
    # each size: the bare timer alone, then the formation with a process per follower and
    # (if asked) with all followers in one process
    configs = [(n, single) for n in followers for single in (False, True)
               if not single or n in one_process]
    runs = []
    floor = None
    for n, single in configs:
        if not single or floor is None:
            floor = timer_floor(domains)
        path = formation_scenario(scenario, n, 'realtime', duration, work)
        label = _label(n, single)
        try:
            data, run_dir = run_formation(path, 'realtime', duration, domains.take(), work,
                                          single)
            timing = follower_timing(run_dir / 'logs')
        except RuntimeError as exc:
            rows.append(row(f'realtime 100 Hz, control timer rate, {label}', None, 'Hz',
                            'bare timer in an empty node', floor['rate'],
                            detail=f'FAILED: {_first_line(exc)}'))
            continue
        target = n == 10
        rows.append(row(f'realtime 100 Hz, control timer rate, {label}', timing['rate'], 'Hz',
                        'bare timer in an empty node', floor['rate'],
                        target='≥ 0.99×' if target else None,
                        detail='medians over the followers (exit logs)'))
        rows.append(row(f'realtime 100 Hz, period error p99, {label}', timing['err_p99'] * 1e3,
                        'ms', 'bare timer in an empty node', floor['err_p99'] * 1e3,
                        target='≤ 2×' if target else None, higher_is_better=False,
                        detail=f'p50 {timing["err_p50"] * 1e3:.2f} ms, max '
                               f'{timing["err_max"] * 1e3:.1f} ms; timer p50 '
                               f'{floor["err_p50"] * 1e3:.2f} ms, max '
                               f'{floor["err_max"] * 1e3:.1f} ms'))
        rows.append(row(f'realtime 100 Hz, odometry-to-command latency p99, {label}',
                        timing['lat_p99'] * 1e3, 'ms', 'ping-pong Odometry → AccelStamped '
                        'at 100 Hz, RTT p99', pong['rtt_p99'] * 1e3, higher_is_better=False,
                        detail=f'p50 {timing["lat_p50"] * 1e3:.2f} ms (the follower\'s timer '
                               f'is not phase-locked to the odometry: up to one period of '
                               f'waiting); ping-pong p50 {pong["rtt_p50"] * 1e3:.2f} ms'))
        runs.append((n, single, run_dir))
    # the recorder: in the 10-follower runs (the target) and in the largest run
    largest = max((r[0] for r in runs), default=None)
    for n, single, run_dir in runs:
        if n not in (10, largest):
            continue
        recorded, published, lost = recorder_loss(run_dir)
        capacity, sustained = writer_rate(run_dir / 'bag')
        lost_text = 'no loss' if not lost else f'LOST {sum(lost.values())} on {len(lost)} topics'
        rows.append(row(f'recorder: messages/s recorded, {_label(n, single)} realtime, every '
                        f'topic: {lost_text}', sustained, 'msg/s',
                        'BagWriter alone, the same messages', capacity,
                        target='no loss at 10 followers × 100 Hz',
                        detail=f'{recorded} messages in the bag, {published} published by the '
                               'nodes (exit logs)'))
    return rows


def child_main(argv: Optional[Sequence[str]] = None) -> int:
    """Command line of the child roles."""
    parser = argparse.ArgumentParser(prog='python -m formation_control.bench.dds')
    sub = parser.add_subparsers(dest='role', required=True)
    p = sub.add_parser('timer')
    p.add_argument('--period', type=float, default=0.01)
    p.add_argument('--duration', type=float, default=5.0)
    p = sub.add_parser('echo')
    p.add_argument('--duration', type=float, default=60.0)
    p = sub.add_parser('ping')
    p.add_argument('--rate', type=float, default=0.0, help='Hz; 0: closed loop, no pause')
    p.add_argument('--rounds', type=int, default=2000)
    p.add_argument('--duration', type=float, default=5.0)
    p.add_argument('--timeout', type=float, default=30.0)
    args = parser.parse_args(argv)
    return {'timer': role_timer, 'echo': role_echo, 'ping': role_ping}[args.role](args) or 0


if __name__ == '__main__':
    sys.exit(child_main())
