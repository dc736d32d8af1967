"""formation-analyze: information, metrics, figures, CSV and HTML reports of recorded runs.

Sub-commands (each a function of formation_control.analysis; ``bench`` of
formation_control.bench.analysis)::

    formation-analyze info BAG [--json FILE]
    formation-analyze metrics BAG [--scenario FILE] [--json FILE] [--require KEY<VALUE ...]
    formation-analyze plot BAG --out DIR            (and: plot --compare BAG BAG ... --out DIR)
    formation-analyze export BAG --csv DIR
    formation-analyze report BAG [BAG ...] --out FILE.html
    formation-analyze bench [--scenario FILE] [--durations S S ...]

A BAG is a rosbag2 directory (metadata.yaml + .mcap), a directory of .mcap files or one bare
.mcap file; the run's scenario.yaml next to the bag (a formation-run directory) is used when
found. ``info``: analysis.info; ``metrics`` and ``--require KEY<VALUE``: analysis.run_metrics;
``plot``: analysis.figures; ``export``: analysis.export; ``report``: analysis.html_report.

Exit codes: 0 success; 1 a ``--require`` threshold is not met (or an output cannot be
written); 2 bad usage (bad arguments, no bag there, an unknown metric key); 3 the bag is
damaged or holds messages that cannot be read: what could be read is analysed, what could
not is listed on stderr (never a traceback).
"""

import argparse
import json
import os
from pathlib import Path
import sys
from typing import Optional, Sequence

from formation_control.analysis.export import export_csv
from formation_control.analysis.figures import plot
from formation_control.analysis.html_report import report
from formation_control.analysis.info import format_info, info
from formation_control.analysis.loading import bag_name, load, UsageError
from formation_control.analysis.run_metrics import check_requirements, compute_metrics, \
    format_metrics, json_ready, parse_requirement

PROG = 'formation-analyze'


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of formation-analyze."""
    parser = argparse.ArgumentParser(
        prog=PROG, description='Information, metrics, figures, CSV and HTML reports of '
                               'recorded formation runs (rosbag2/MCAP bags).')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    p = sub.add_parser('info', help='topics, types, counts, rates, duration, size, '
                                    'compression (as ros2 bag info)')
    p.add_argument('bag')
    p.add_argument('--json', metavar='FILE', help="also write the info as JSON ('-': stdout "
                                                  'only)')
    p = sub.add_parser('metrics', help='per-follower metrics, loop timing, minimum distance, '
                                       'saturation; --require for CI')
    p.add_argument('bag')
    p.add_argument('--scenario', metavar='FILE', help="scenario (default: the run's "
                                                      'scenario.yaml beside the bag)')
    p.add_argument('--json', metavar='FILE', help="write the metrics as JSON ('-': stdout "
                                                  'only)')
    p.add_argument('--require', nargs='+', default=[], metavar='KEY<VALUE',
                   help="thresholds, e.g. robot2.settling_time_2pct<5 'robot3.rms_l<1e-3' "
                        'run.min_distance>0.05; exit code 1 if one fails')
    p = sub.add_parser('plot', help='PNG figures of a run, or of several runs compared')
    p.add_argument('bag', nargs='*')
    p.add_argument('--compare', nargs='+', default=[], metavar='BAG',
                   help='overlay these runs (with the positional one), one colour per run')
    p.add_argument('--labels', nargs='+', metavar='NAME', help='one label per bag')
    p.add_argument('--scenario', metavar='FILE', help='scenario of a single bag')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory')
    p = sub.add_parser('export', help='time-aligned CSV per robot and per follower')
    p.add_argument('bag')
    p.add_argument('--scenario', metavar='FILE')
    p.add_argument('--csv', required=True, metavar='DIR', help='output directory')
    p = sub.add_parser('report', help='one self-contained HTML page (table and figures)')
    p.add_argument('bag', nargs='+')
    p.add_argument('--labels', nargs='+', metavar='NAME', help='one label per bag')
    p.add_argument('--out', required=True, metavar='FILE.html')
    p = sub.add_parser('bench', help='throughput against rosbags AnyReader and memory against '
                                     "the bag's length, on offline bags of a scenario")
    p.add_argument('--scenario', metavar='FILE', help='scenario (default: paper_circle)')
    p.add_argument('--durations', nargs='+', type=float, default=[30.0, 120.0], metavar='S',
                   help='bag lengths in simulated seconds (default: 30 120)')
    p.add_argument('--repeat', type=int, default=3, help='timed repeats (median)')
    p.add_argument('--json', metavar='FILE', help='also write the results as JSON')
    return parser


def _problems(lines, stream=sys.stderr):
    from formation_control.analysis.verdict import is_unsafe_line
    for line in lines:
        # an unsafe run (run_verdict) is analysed; what it says is that the run was unsafe
        what = 'unsafe run' if is_unsafe_line(line) else 'not analysed'
        print(f'{PROG}: {what}: {line}', file=stream)


def _run_problems(runs):
    problems = []
    for run in runs:
        prefix = f'{bag_name(run.bag_path)}: ' if len(runs) > 1 else ''
        problems += [prefix + p for p in run.problems]
    return problems


def _cmd_info(args):
    data = info(args.bag)
    if args.json == '-':
        print(json.dumps(json_ready(data), indent=2))
    else:
        print(format_info(data))
        if args.json:
            _write_json(args.json, data)
    _problems(data['problems'])
    return 3 if data['problems'] else 0


def _write_json(path, data):
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(json_ready(data), indent=2, allow_nan=False) + '\n',
                              encoding='utf-8')
    except OSError as exc:
        raise OSError(f"cannot write '{path}': {exc.strerror or exc}") from None


def _cmd_metrics(args):
    requirements = [parse_requirement(r) for r in args.require]   # usage errors first
    run = load(args.bag, args.scenario)
    data = compute_metrics(run)
    results = check_requirements(data, requirements)
    out = sys.stdout if args.json != '-' else sys.stderr
    if args.json == '-':
        print(json.dumps(json_ready(data), indent=2, allow_nan=False))
    else:
        print(format_metrics(data), file=out)
    if args.json and args.json != '-':
        _write_json(args.json, data)
    failed = 0
    for text, value, ok in results:
        shown = 'None' if value is None else f'{value:.6g}'
        print(f"requirement {text}: {shown} {'ok' if ok else 'FAILED'}", file=out)
        if not ok:
            failed += 1
            print(f'{PROG}: requirement not met: {text} (value {shown})', file=sys.stderr)
    _problems(data['problems'])
    if data['problems']:
        return 3
    return 1 if failed else 0


def _cmd_plot(args):
    bags = list(args.bag) + list(args.compare)
    if not bags:
        raise UsageError('plot: give a BAG, or --compare BAG BAG ...')
    runs = [load(b, args.scenario if len(bags) == 1 else None) for b in bags]
    paths = plot(runs, args.out, labels=args.labels)
    for p in paths:
        print(f'{PROG}: wrote {p}', file=sys.stderr)
    problems = _run_problems(runs)
    _problems(problems)
    return 3 if problems else 0


def _cmd_export(args):
    run = load(args.bag, args.scenario)
    for p in export_csv(run, args.csv):
        print(f'{PROG}: wrote {p}', file=sys.stderr)
    _problems(run.problems)
    return 3 if run.problems else 0


def _cmd_report(args):
    runs = [load(b) for b in args.bag]
    path = report(runs, args.out, labels=args.labels)
    print(f'{PROG}: wrote {path}', file=sys.stderr)
    problems = _run_problems(runs)
    _problems(problems)
    return 3 if problems else 0


def _cmd_bench(args):
    from formation_control.bench.analysis import bench, format_bench
    from formation_control.bench.rows import default_scenario
    if any(not d > 0 for d in args.durations) or args.repeat < 1:
        raise UsageError('bench: --durations must be positive and --repeat at least 1')
    scenario = args.scenario or default_scenario()
    if not Path(scenario).is_file():
        raise UsageError(f"bench: no scenario file '{scenario}'")
    results = bench(scenario, args.durations, args.repeat)
    print(format_bench(results))
    if args.json:
        _write_json(args.json, {'scenario': str(scenario), 'results': results})
    return 0


COMMANDS = {'info': _cmd_info, 'metrics': _cmd_metrics, 'plot': _cmd_plot,
            'export': _cmd_export, 'report': _cmd_report, 'bench': _cmd_bench}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run formation-analyze; return the exit code (0, 1 threshold, 2 usage, 3 damaged bag)."""
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except UsageError as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f'{PROG}: interrupted', file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a bug or an unforeseen damage: no traceback
        if os.environ.get('FORMATION_ANALYZE_DEBUG'):
            raise
        print(f'{PROG}: error: unexpected {type(exc).__name__}: {exc} (set '
              'FORMATION_ANALYZE_DEBUG=1 for the traceback)', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
