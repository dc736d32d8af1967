"""Load test: N followers in realtime with recording, and does the recorder lose anything.

    python -m formation_control.bench.load_test [--followers 10] [--duration 60] [--period 0.01]
                                          [--mode realtime|lockstep] [--out DIR]
                                          [--domain-id N] [--json FILE]

Writes a scenario of one leader (a circle, v = 0.5 m/s, ω = 0.25 rad/s) and ``--followers``
followers in a V behind it (pair k at l = 0.4 k m, ψ = ±3π/4, starting 5 cm off their places,
``smooth_dit_smc_ndob``, the paper's disturbances), runs it with ``formation-run`` in realtime
(or ``--mode lockstep``; every node a process, the recorder recording every topic) and then
compares, per topic, the messages each publisher says it published (the ``published``
counts of the nodes' exit reports, formation_control.ros.exit_report: unicycle_sim,
leader_trajectory, follower_controller) with the messages in the bag. It also reports each
follower's control period (p50, p99, max: the node's own timer periods, from its exit
report), the same percentiles of a bare Python loop at the control period run meanwhile in
this process (what the machine's pauses alone cost), the run's CPU use and
the formation's errors over the last third.

Exit code 0 when every topic of every publisher is in the bag complete, 1 otherwise (or when
the run failed), 2 on a bad command line or when formation-run refused its input (one line
naming formation-run's reason, no traceback).
"""

import argparse
import json
import math
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import threading
import time

import yaml

from formation_control import SOURCE_ROOT
from formation_control.ros import exit_report


class LoadTestError(Exception):
    """formation-run refused the load scenario or ended without a run to compare."""

    def __init__(self, exit_code, line):
        super().__init__(f'formation-run exited {exit_code} without a run to compare: {line}')
        self.exit_code = exit_code


def _last_line(text):
    lines = [line.strip() for line in (text or '').splitlines() if line.strip()]
    return lines[-1] if lines else ''


def scenario_data(followers=10, duration=60.0, period=0.01, controller='smooth_dit_smc_ndob',
                  limits=(2.0, 20.0), mode='realtime'):
    """Return the load scenario as YAML data (one leader, ``followers`` followers in a V)."""
    robots = {'robot1': {'pose': {'x': 0.0, 'y': 0.0, 'theta': 0.0},
                         'trajectory': {'type': 'circle', 'v': 0.5, 'omega': 0.25},
                         'disturbance': {'amplitude': [0.5, 0.5, 0.5], 'frequency': 1.0}}}
    for k in range(followers):
        pair = k // 2 + 1
        side = '3*pi/4' if k % 2 == 0 else '-3*pi/4'
        robots[f'robot{k + 2}'] = {
            'leader': 'robot1',
            'initial': {'l': 0.4 * pair + 0.05, 'psi': side, 'theta': 0.0},
            'desired': {'l': 0.4 * pair, 'psi': side},
            'controller': controller,
            'disturbance': {'amplitude': [0.2, 0.2, 0.2], 'frequency': 0.5}}
        if limits is not None:
            robots[f'robot{k + 2}']['limits'] = {'a_max': float(limits[0]),
                                                 'beta_max': float(limits[1])}
    return {'name': f'load{followers}', 'description': f'load test: {followers} followers',
            'duration': float(duration), 'control_period': float(period),
            'integration_step': float(period), 'time_mode': mode, 'seed': 7,
            'robot_radius': 0.05, 'robots': robots, 'record': {'topics': []}}


def published_counts(log_dir):
    """Return {topic: messages published} from the nodes' exit reports in ``log_dir``."""
    return exit_report.published_counts(exit_report.read(log_dir))


def control_periods(log_dir):
    """Return {node: (p50, p99, max, periods)} (s) from the followers' exit reports."""
    out = {}
    for r in exit_report.of_role(exit_report.read(log_dir), 'follower'):
        if 'period_s' in r:
            p = r['period_s']
            out[r['node']] = (p['p50'], p['p99'], p['max'], p['count'])
    return out


def cpu_per_period(log_dir, duration, period):
    """Return {role: µs of CPU per control period} of the run's nodes, from their exit reports.

    A node's ``cpu_per_step_us`` (after its first step) times its steps, or the recorder's
    ``cpu_per_message_us`` times the messages it recorded, over the run's duration / period
    control periods. orchestration/capacity.py's realtime line is fitted to the total.
    """
    periods = duration / period
    out = {}
    for r in exit_report.read(log_dir):
        if r.get('cpu_per_step_us') and r.get('steps'):
            cpu = r['cpu_per_step_us'] * r['steps']
        elif r.get('cpu_per_message_us'):
            cpu = r['cpu_per_message_us'] * sum((r.get('recorded') or {}).values())
        else:
            continue
        out[r['role']] = out.get(r['role'], 0.0) + cpu / periods
    return out


def bag_counts(bag_dir):
    """Return {topic: messages} of the run's bag."""
    from formation_control.bag import open_bag
    with open_bag(bag_dir) as bag:
        return {t.name: t.count for t in bag.topics()}, bag.truncated


def _bare_loop(stop, out, period):
    last = target = time.monotonic()
    while not stop.is_set():
        target += period
        time.sleep(max(0.0, target - time.monotonic()))
        now = time.monotonic()
        out.append(now - last)
        last = now


def _percentile(values, q):
    values = sorted(values)
    if not values:
        return math.nan
    return values[min(len(values) - 1, int(math.ceil(q * len(values))) - 1)]


def _cpu_seconds():
    with open('/proc/stat', encoding='ascii') as stream:
        fields = stream.readline().split()[1:]
    ticks = os.sysconf('SC_CLK_TCK')
    values = [int(v) for v in fields]
    return sum(values) / ticks, (values[3] + values[4]) / ticks   # total, idle + iowait


def run(followers=10, duration=60.0, period=0.01, out=None, domain_id=None, quiet=True,
        controller='smooth_dit_smc_ndob', limits=(2.0, 20.0), timeout=None, mode='realtime'):
    """Run the load test; return the result dict (see the module docstring)."""
    work = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix='load_test-'))
    work.mkdir(parents=True, exist_ok=True)
    scenario = work / f'load{followers}.yaml'
    scenario.write_text(yaml.safe_dump(scenario_data(followers, duration, period, controller,
                                                     limits, mode), sort_keys=False),
                        encoding='utf-8')
    cmd = [sys.executable, '-m', 'formation_control.cli.run', str(scenario),
           '--out', str(work / 'runs')]
    if quiet:
        cmd.append('--quiet')
    if domain_id is not None:
        cmd += ['--domain-id', str(domain_id)]
    env = dict(os.environ)
    root = str(SOURCE_ROOT)
    env['PYTHONPATH'] = os.pathsep.join([root] + [p for p in env.get('PYTHONPATH', '').split(
        os.pathsep) if p and p != root])
    stop, baseline = threading.Event(), []
    thread = threading.Thread(target=_bare_loop, args=(stop, baseline, period), daemon=True)
    cpu0, wall0 = _cpu_seconds(), time.monotonic()
    thread.start()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout or duration * 3 + 180)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        stdout, stderr = proc.communicate()
        raise RuntimeError(f'formation-run did not finish:\n{stdout}\n{stderr}') from None
    finally:
        stop.set()
        thread.join()
    cpu1, wall1 = _cpu_seconds(), time.monotonic()
    runs = sorted(p for p in (work / 'runs').glob('*') if p.is_dir())
    if proc.returncode == 2 or not runs or not (runs[-1] / 'metrics.json').exists():
        # formation-run refused its input (exit 2: one line on stderr) or wrote no run
        raise LoadTestError(proc.returncode, _last_line(stderr) or _last_line(stdout)
                            or 'no output')
    run_dir = runs[-1]
    published = published_counts(run_dir / 'logs')
    recorded, truncated = bag_counts(run_dir / 'bag')
    topics = {}
    for topic, count in sorted(published.items()):
        topics[topic] = {'published': count, 'recorded': recorded.get(topic, 0)}
    lost = {t: c['published'] - c['recorded'] for t, c in topics.items()
            if c['recorded'] != c['published']}
    periods = control_periods(run_dir / 'logs')
    base = baseline[10:]
    metrics = json.loads((run_dir / 'metrics.json').read_text(encoding='utf-8'))
    errors = {}
    for name, m in (metrics.get('metrics') or {}).items():
        if m:
            errors[name] = {'max_l': m['max_l'], 'max_psi': m['max_psi'],
                            'settling_time_2pct': m['settling_time_2pct']}
    total, idle = cpu1[0] - cpu0[0], cpu1[1] - cpu0[1]
    result = {
        'followers': followers, 'duration': duration, 'control_period': period, 'mode': mode,
        'exit_code': proc.returncode, 'run_dir': str(run_dir), 'truncated': truncated,
        'topics': topics, 'lost': lost,
        'messages_published': sum(c['published'] for c in topics.values()),
        'messages_recorded': sum(c['recorded'] for c in topics.values()),
        'control_period_by_node': {n: {'p50': p[0], 'p99': p[1], 'max': p[2], 'periods': p[3]}
                                   for n, p in periods.items()},
        'control_period_p99_worst': max((p[1] for p in periods.values()), default=None),
        'control_period_p50_median': (sorted(p[0] for p in periods.values())
                                      [len(periods) // 2] if periods else None),
        'bare_loop': {'p50': _percentile(base, 0.5), 'p99': _percentile(base, 0.99),
                      'max': max(base, default=math.nan), 'periods': len(base)},
        'machine_cpu_busy': (1.0 - idle / total) if total > 0 else None,
        'cpu_per_period_us': cpu_per_period(run_dir / 'logs', duration, period),
        'wall_time': wall1 - wall0,
        'real_time_factor': metrics.get('real_time_factor'),
        'errors_last_third': errors,
        'stderr': stderr,
    }
    return result


def format_result(r):
    """Return a plain-text report of a load test result."""
    lines = [f'{r["followers"]} followers, {r["mode"]} at {1 / r["control_period"]:g} Hz for '
             f'{r["duration"]:g} s; run directory {r["run_dir"]} (formation-run exit code '
             f'{r["exit_code"]})',
             f'messages: {r["messages_published"]} published, {r["messages_recorded"]} in the '
             f'bag on {len(r["topics"])} topics' + (' (bag truncated)' if r['truncated'] else '')]
    if r['lost']:
        lines.append('LOST: ' + ', '.join(f'{t} {n}' for t, n in r['lost'].items()))
    else:
        lines.append('no message lost: published = recorded on every topic')
    width = max(len(t) for t in r['topics']) if r['topics'] else 10
    for topic, c in r['topics'].items():
        lines.append(f'  {topic:<{width}}  {c["published"]:>7} published  '
                     f'{c["recorded"]:>7} recorded')
    lines.append('control period (follower timers, ms):')
    for node, p in r['control_period_by_node'].items():
        lines.append(f'  {node:<30} p50 {p["p50"] * 1e3:6.1f}  p99 {p["p99"] * 1e3:6.1f}  '
                     f'max {p["max"] * 1e3:6.1f}  ({p["periods"]} periods)')
    b = r['bare_loop']
    lines.append(f'  bare Python loop at the same period: p50 {b["p50"] * 1e3:.1f}, p99 '
                 f'{b["p99"] * 1e3:.1f}, max {b["max"] * 1e3:.1f} ms')
    if r['control_period_p99_worst'] is not None:
        lines.append(f'worst follower p99: {r["control_period_p99_worst"] * 1e3:.1f} ms')
    if r['machine_cpu_busy'] is not None:
        lines.append(f'machine CPU busy during the test: {r["machine_cpu_busy"] * 100:.0f} % '
                     f'of {os.cpu_count()} cores; wall time {r["wall_time"]:.1f} s')
    cpu = r.get('cpu_per_period_us') or {}
    if cpu:
        lines.append(f'CPU of the run\'s nodes per control period (exit reports): '
                     f'{sum(cpu.values()):.0f} µs (' + ', '.join(
                         f'{role} {us:.0f}' for role, us in sorted(cpu.items())) + ')')
    for name, e in r['errors_last_third'].items():
        lines.append(f'  {name}: max |e_l| {e["max_l"] * 1e3:.2f} mm, max |e_psi| '
                     f'{e["max_psi"] * 1e3:.2f} mrad over the last third')
    return '\n'.join(lines)


def main(argv=None):
    """Entry point: run the load test and print the report; exit 0 when nothing was lost."""
    parser = argparse.ArgumentParser(prog='python -m formation_control.bench.load_test',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--followers', type=int, default=10)
    parser.add_argument('--duration', type=float, default=60.0)
    parser.add_argument('--period', type=float, default=0.01)
    parser.add_argument('--controller', default='smooth_dit_smc_ndob')
    parser.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime')
    parser.add_argument('--a-max', type=float, default=2.0, help='m/s^2 (0: no limit)')
    parser.add_argument('--beta-max', type=float, default=20.0, help='rad/s^2 (0: no limit)')
    parser.add_argument('--out', help='work directory (default: a new temporary one)')
    parser.add_argument('--domain-id', type=int)
    parser.add_argument('--json', help='also write the result to this file')
    args = parser.parse_args(argv)
    if args.followers < 1 or not args.duration > 0 or not args.period > 0:
        parser.error('--followers, --duration and --period must be positive')
    limits = (args.a_max or math.inf, args.beta_max or math.inf)
    try:
        result = run(args.followers, args.duration, args.period, args.out, args.domain_id,
                     controller=args.controller, limits=limits, mode=args.mode)
    except LoadTestError as exc:
        print(f'{parser.prog}: error: {exc}', file=sys.stderr)
        return 2 if exc.exit_code == 2 else 1
    print(format_result(result))
    if result['exit_code'] != 0:
        print(result['stderr'], file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + '\n', encoding='utf-8')
    return 0 if result['exit_code'] == 0 and not result['lost'] else 1


if __name__ == '__main__':
    sys.exit(main())
