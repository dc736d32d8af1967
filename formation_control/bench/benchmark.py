"""formation-bench: measured speed of each part, beside its limit or baseline from the same run.

Every row names what it measures, the figure, the baseline it is compared with (measured in the
same run, on the same machine, seconds apart) and their ratio. Figures are medians over
repeats; this shared machine pauses, so only same-run ratios mean anything.

Rows:
1. controller step (µs) of every law in plain floats, against the same DIT-SMC + NDOB law
   written with small numpy arrays (controllers.numpy_reference);
2. offline closed loop (control steps/s) of the paper scenario at 1 ms, against the bare cost
   of the calls it is made of (3 RK4 robot steps + 2 controller steps + 3 odometry round trips
   per control step) timed alone.
3.-5. lockstep and realtime formations over DDS and the recorder (formation_control.bench.dds);
6. ``formation-analyze metrics`` against rosbags' AnyReader
   (formation_control.bench.analysis).

    formation-bench [--quick] [--rows GROUP ...] [--json FILE] [--followers N ...]

``--quick`` runs the DDS rows for 2 and 10 followers only, with shorter runs.
"""

import argparse
import json
import os
import statistics
from pathlib import Path
import sys
import time
import timeit
from typing import Any, Dict, List, Optional, Sequence, Union

from formation_control.formation.closed_loop import (
    build_follower, build_leader, build_robot, measure, simulate)
from formation_control.controllers import CONTROLLERS, make_controller
from formation_control.bench.numpy_reference import NumpyDitSmcNdob
from formation_control.core.geometry import FormationState, RobotMeasurement
from formation_control.bench import page
from formation_control.bench.rows import default_scenario, fmt, format_table, row
from formation_control.formation.scenario import load_scenario


def _median_time(fn, number, repeat):
    return statistics.median(timeit.repeat(fn, number=number, repeat=repeat)) / number


def controller_rows(repeat: int = 7, number: int = 20000) -> List[Dict[str, Any]]:
    """Row 1: µs per control step, floats vs the numpy reference of dit_smc_ndob."""
    leader = RobotMeasurement(0.0, 0.0, 0.2, 0.5, 0.01, 1.0)
    follower = RobotMeasurement(-0.3, 0.2, 0.1, 0.4, 0.0, 0.9)
    fs = FormationState(leader, follower, 0.05)
    ref = (0.13, 1.57, 0.0, 0.0, 0.0, 0.0)
    ctrl = make_controller('dit_smc_ndob', 0.01, 0.05)
    numpy_ctrl = NumpyDitSmcNdob(0.01, ctrl.params)
    numpy_ctrl.step(fs, ref)
    numpy_us = _median_time(lambda: numpy_ctrl.step(fs, ref), number // 10, repeat) * 1e6
    rows = []
    for kind in CONTROLLERS:
        c = make_controller(kind, 0.01, 0.05)
        c.step(fs, ref)
        us = _median_time(lambda: c.step(fs, ref), number, repeat) * 1e6
        rows.append(row(f'controller step: {kind}', us, 'µs', 'dit_smc_ndob in numpy arrays',
                        numpy_us, target='≤ 5 µs' if kind == 'dit_smc_ndob' else None,
                        higher_is_better=False))
    return rows


def offline_rows(scenario_path: Union[str, Path], steps: int = 5000, repeat: int = 3
                 ) -> List[Dict[str, Any]]:
    """Row 2: offline closed-loop control steps/s of the paper scenario at 1 ms."""
    sc = load_scenario(scenario_path).with_controller('dit_smc_ndob', 0.001)
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        simulate(sc, steps=steps)
        times.append(time.perf_counter() - start)
    loop_rate = steps / statistics.median(times)
    # the bare calls of one control step, timed alone
    robots = [build_robot(sc, n) for n in sc.robots]
    leader_law = build_leader(sc, sc.leaders[0])
    fols = [build_follower(sc, n) for n in sc.followers]
    meas = [measure(r.state) for r in robots]

    def parts():
        for r in robots:
            measure(r.state)
        leader_law.step(meas[0], 0.0)
        for f, m in zip(fols, meas[1:]):
            f.command(meas[0], m, 0.0)
        for r in robots:
            r.step((0.0, 0.0), 0.0, 0.001, 1)
    for r in robots:
        r.reset()
    bare = 1.0 / _median_time(parts, 2000, repeat)
    return [row('offline closed loop, paper scenario at 1 ms', loop_rate, 'steps/s',
                'its parts alone (RK4 + controllers + odometry round trips)', bare,
                target='≥ 20,000 steps/s')]


def _controller_group(args, domains, work):
    return controller_rows(repeat=args.repeat, number=args.number)


def _offline_group(args, domains, work):
    return offline_rows(args.scenario, steps=args.steps, repeat=args.repeat)


def _lockstep_group(args, domains, work):
    from formation_control.bench.dds import lockstep_rows
    return lockstep_rows(args.scenario, domains, work, followers=args.followers,
                         duration=args.lockstep_duration, one_process=args.one_process)


def _realtime_group(args, domains, work):
    from formation_control.bench.dds import realtime_rows
    return realtime_rows(args.scenario, domains, work, followers=args.followers,
                         duration=args.realtime_duration, one_process=args.one_process)


def _analysis_group(args, domains, work):
    from formation_control.bench.analysis import bench_rows
    return bench_rows(args.scenario, steps=args.analysis_steps, repeat=args.repeat)


# group name: (rows, function); realtime also gives the recorder row (5)
ROWS = {'controller': ('1', _controller_group), 'offline': ('2', _offline_group),
        'lockstep': ('3', _lockstep_group), 'realtime': ('4, 5', _realtime_group),
        'analysis': ('6', _analysis_group)}
QUICK = {'followers': [2, 10], 'one_process': [10], 'lockstep_duration': 5.0,
         'realtime_duration': 4.0}


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of formation-bench."""
    parser = argparse.ArgumentParser(prog='formation-bench', description=__doc__.splitlines()[0])
    parser.add_argument('--scenario', default=None, help='scenario file (default: paper_circle)')
    parser.add_argument('--json', default='out/bench/bench.json', help='JSON output file')
    parser.add_argument('--page', nargs='?', const=page.DEFAULT_PAGE, default=None,
                        metavar='PAGE', help='also write the table into PAGE between its '
                        f'bench-table markers (default {page.DEFAULT_PAGE})')
    parser.add_argument('--rows', nargs='+', default=None, choices=list(ROWS), metavar='GROUP',
                        help='run only these groups: ' + ', '.join(
                            f'{name} (row {rows})' for name, (rows, _) in ROWS.items()))
    parser.add_argument('--quick', action='store_true',
                        help='DDS rows for 2 and 10 followers only, shorter runs (about 2 '
                             'minutes in all)')
    parser.add_argument('--followers', nargs='+', type=int, default=[2, 5, 10, 20],
                        help='formation sizes of the DDS rows (2 is the paper scenario)')
    parser.add_argument('--one-process', nargs='*', type=int, default=None,
                        help='sizes also run with every follower in one process (default: 10 '
                             'in lockstep, every size in realtime)')
    parser.add_argument('--lockstep-duration', type=float, default=8.0, metavar='S')
    parser.add_argument('--realtime-duration', type=float, default=5.0, metavar='S')
    parser.add_argument('--repeat', type=int, default=5, help='repeats of the in-process rows')
    parser.add_argument('--number', type=int, default=20000, help='controller steps per repeat')
    parser.add_argument('--steps', type=int, default=5000, help='offline steps per repeat')
    parser.add_argument('--analysis-steps', type=int, default=None,
                        help="steps of the analysis row's bag (default: the scenario's)")
    parser.add_argument('--domain-id', type=int, default=170, metavar='N',
                        help='first ROS_DOMAIN_ID of the DDS runs (each run the next, up to '
                             'N + 19; default 170)')
    parser.add_argument('--against', metavar='TREE', default=None,
                        help='compare with another source tree (e.g. an older commit: git '
                             'archive COMMIT formation_control sim_nodes config | tar -x -C '
                             'TREE): run the chosen in-process rows (controller, offline) in '
                             'both trees alternately, --runs times, and print the medians')
    parser.add_argument('--runs', type=int, default=5, help='alternations of --against')
    parser.add_argument('--work', default=None, help='directory for the runs (default: a '
                                                     'temporary one, removed at the end)')
    return parser


def _check(parser, args):
    if args.quick:
        for key, value in QUICK.items():
            if parser.get_default(key) == getattr(args, key):
                setattr(args, key, value)
    for name in ('repeat', 'number', 'steps', 'runs'):
        if getattr(args, name) < 1:
            parser.error(f'--{name}: must be >= 1, got {getattr(args, name)}')
    for name in ('lockstep_duration', 'realtime_duration'):
        if not getattr(args, name) > 0.0:
            parser.error(f'--{name.replace("_", "-")}: must be > 0, got {getattr(args, name)}')
    if not 0 <= args.domain_id <= 232 - 20:
        parser.error(f'--domain-id: must be in 0..212, got {args.domain_id}')
    if any(n < 1 for n in args.followers):
        parser.error(f'--followers: must be >= 1, got {args.followers}')
    args.scenario = args.scenario or default_scenario()
    if not os.path.exists(args.scenario):
        parser.error(f'--scenario: no such file: {args.scenario}')
    from formation_control.formation.scenario import ScenarioError
    try:
        load_scenario(args.scenario)
    except ScenarioError as exc:
        parser.error(f'--scenario: {exc}')


def compare(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """Run this command's rows in ``args.against`` and in this tree alternately; print medians.

    Each run is a fresh process with PYTHONPATH set to the tree, so both see the same machine
    within seconds of each other; the ratio is this tree's median over the other's.

    Args:
        args: formation-bench's parsed command line (``against``, the rows to run).
        argv: the command line, rerun in both trees.

    Returns:
        The exit code.
    """
    import subprocess
    import tempfile
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    trees = {'other': os.path.abspath(args.against), 'this': here}
    rest, skip = [], False
    for item in argv:     # this command line without --against/--runs/--json
        if skip:
            skip = False
        elif item in ('--against', '--runs', '--json'):
            skip = True
        elif not item.startswith(('--against=', '--runs=', '--json=')):
            rest.append(item)
    rows = ['controller', 'offline'] if not args.rows else \
        [g for g in args.rows if g in ('controller', 'offline')]
    values = {name: {} for name in trees}
    with tempfile.TemporaryDirectory(prefix='formation-bench-ab-') as tmp:
        for k in range(args.runs):
            for name, tree in trees.items():
                out = os.path.join(tmp, f'{name}{k}.json')
                cmd = [sys.executable, '-m', 'formation_control.bench.benchmark', '--json', out,
                       '--scenario', os.path.abspath(args.scenario)] + rest
                if not args.rows:
                    cmd += ['--rows'] + rows
                subprocess.run(cmd, cwd=tree, env=dict(os.environ, PYTHONPATH=tree),
                               check=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, timeout=1800)
                with open(out) as f:
                    for r in json.load(f)['rows']:
                        values[name].setdefault(r['row'], []).append((r['value'], r['unit']))
    print(f'| row | {args.against} | this tree | this / other |\n|---|---|---|---|')
    for key, found in values['this'].items():
        other = values['other'].get(key)
        mine = statistics.median(v for v, _ in found)
        unit = found[0][1]
        if not other:
            print(f'| {key} | – | {fmt(mine)} {unit} | – |')
            continue
        theirs = statistics.median(v for v, _ in other)
        print(f'| {key} | {fmt(theirs)} {unit} | {fmt(mine)} {unit} | '
              f'{fmt(mine / theirs)} |')
    print(f'[formation-bench] medians of {args.runs} alternating runs each, load average '
          f'{os.getloadavg()[0]:.1f}', file=sys.stderr)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the benchmarks, print the table and write the JSON."""
    import tempfile
    from formation_control.bench.dds import Domains
    parser = build_parser()
    args = parser.parse_args(argv)
    _check(parser, args)
    if args.against is not None:
        if not os.path.isdir(os.path.join(args.against, 'formation_control')):
            parser.error(f'--against: {args.against} holds no formation_control package')
        return compare(args, sys.argv[1:] if argv is None else list(argv))
    groups = args.rows or list(ROWS)
    rows, failed = [], []
    start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix='formation-bench-') as tmp:
        work = args.work or tmp
        os.makedirs(work, exist_ok=True)
        domains = Domains(range(args.domain_id, args.domain_id + 20))
        for name in groups:
            one = args.one_process
            if one is None:
                args.one_process = [10] if name == 'lockstep' else list(args.followers)
            print(f'[formation-bench] {name} (row {ROWS[name][0]}) ...', file=sys.stderr,
                  flush=True)
            try:
                rows.extend(ROWS[name][1](args, domains, work))
            except RuntimeError as exc:   # a run that failed: say which, go on with the rest
                failed.append(name)
                print(f'formation-bench: error: {name}: {exc}', file=sys.stderr, flush=True)
            args.one_process = one
    print(format_table(rows))
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, 'w') as f:
        json.dump({'rows': rows, 'failed': failed, 'python': sys.version.split()[0],
                   'command': sys.argv,
                   'load_average': os.getloadavg(), 'cpus': os.cpu_count(),
                   'seconds': time.monotonic() - start,
                   'time': time.strftime('%Y-%m-%dT%H:%M:%S')}, f, indent=1)
    print(f'[formation-bench] {len(rows)} rows in {time.monotonic() - start:.0f} s, load '
          f'average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; JSON: {args.json}',
          file=sys.stderr)
    if args.page is not None:
        try:
            page.update_page(args.json, args.page)
        except page.PageError as exc:
            print(f'formation-bench: error: {exc}', file=sys.stderr)
            return 2
        print(f'[formation-bench] table written into {args.page}', file=sys.stderr)
    return 1 if failed else 0


if __name__ == '__main__':
    raise SystemExit(main())
