"""formation-paper: reproduce the seed paper's Section 4 offline (metrics and Figures 3–8).

For every controller and control period it runs the scenario in the offline closed loop
(``closed_loop.simulate``, each follower switched to the controller by
``Scenario.with_controller``), then writes

* ``--json`` (default DIR/metrics.json): ``{period_ms: {controller: {follower: metrics}}}``,
  period keys as strings ("1", "10", "20"), metric keys ``metrics.METRIC_KEYS`` in SI units,
  None (and non-finite values) as null;
* ``--markdown`` (default DIR/metrics.md): the same numbers as one table row per
  (period, controller, follower) in readable units, also printed to stdout;
* the figures (unless ``--no-figures``), for the 10 ms period (or the first period given):
  fig3_trajectories.png (DIT-SMC + NDOB), fig4_formation.png, fig5_inputs_<follower 1>.png,
  fig6_inputs_<follower 2>.png, fig7_sliding.png and fig8_ndob_error.png (DIT-SMC + NDOB),
  and fig9_periods.png comparing the periods.

The runs are spread over ``--jobs`` worker processes (default 2). Exit codes: 0 on success,
2 for bad arguments or an unreadable/invalid scenario (one error line on stderr), 1 when the
outputs cannot be written.
"""

import argparse
import json
import math
import multiprocessing
import os
from pathlib import Path
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from formation_control import SOURCE_ROOT
from formation_control.formation.closed_loop import Run, simulate
from formation_control.controllers import CONTROLLERS
from formation_control.core.metrics import format_metric, METRIC_KEYS
from formation_control.formation.scenario import load_scenario, Scenario, ScenarioError

PACKAGE = 'formation_control'
SCENARIO_FILE = os.path.join('config', 'scenarios', 'paper_circle.yaml')
DEFAULT_PERIODS_MS = (1, 10, 20)
FIGURE_PERIOD_MS = 10
MAIN_CONTROLLER = 'dit_smc_ndob'


class UsageError(Exception):
    """A problem with the command line or the scenario: reported in one line, exit code 2."""


def default_scenario() -> Path:
    """Return the path of paper_circle.yaml: installed share/ first, else the source tree."""
    candidates = [Path(sys.prefix) / 'share' / PACKAGE / SCENARIO_FILE]
    try:  # a colcon install: the share directory is not under sys.prefix
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory(PACKAGE)) / SCENARIO_FILE)
    except Exception:  # noqa: BLE001 - no ament index or the package is not in it
        pass
    candidates.append(SOURCE_ROOT / SCENARIO_FILE)
    for path in candidates:
        if path.is_file():
            return path
    return candidates[-1]


def period_key(period_ms: float) -> str:
    """Return the JSON key of a period in ms: "1", "10", "2.5"."""
    return f'{float(period_ms):g}'


def _clean(value):
    """Return a metric value fit for JSON: a float, or None for None / NaN / inf."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _run_job(job):
    """Run one (scenario, controller, period) case; return its metrics (and the Run if kept)."""
    scenario, controller, period_ms, keep = job
    run = simulate(scenario.with_controller(controller, period_ms / 1000.0))
    metrics = {name: {k: _clean(m[k]) for k in METRIC_KEYS} for name, m in run.metrics().items()}
    return period_ms, controller, metrics, (run if keep else None)


def run_all(scenario: Scenario, controllers: Sequence[str], periods_ms: Sequence[float],
            keep_period: Optional[float] = None, jobs: int = 2
            ) -> Tuple[Dict[str, Dict[str, Dict[str, Dict[str, Any]]]], Dict[str, Run]]:
    """Simulate every (period, controller) pair offline.

    Args:
        scenario: the validated scenario.
        controllers: controller types (keys of controllers.CONTROLLERS).
        periods_ms: control periods in ms.
        keep_period: the period (ms) whose Runs are kept for the figures, or None.
        jobs: worker processes.

    Returns:
        ({period key: {controller: {follower: metrics}}}, {controller: Run} of
        ``keep_period``), both in the order of ``periods_ms`` and ``controllers``.
    """
    cases = [(scenario, c, p, p == keep_period) for p in periods_ms for c in controllers]
    # longest first (short periods have the most steps), so two workers finish together
    order = sorted(cases, key=lambda case: case[2])
    if jobs > 1 and len(order) > 1:
        ctx = multiprocessing.get_context('fork' if 'fork' in
                                          multiprocessing.get_all_start_methods() else None)
        with ctx.Pool(min(jobs, len(order))) as pool:
            results = pool.map(_run_job, order, chunksize=1)
    else:
        results = [_run_job(case) for case in order]
    by_case = {(p, c): (m, run) for p, c, m, run in results}
    metrics = {period_key(p): {c: by_case[(p, c)][0] for c in controllers} for p in periods_ms}
    kept = {c: by_case[(keep_period, c)][1] for c in controllers
            if (keep_period, c) in by_case}
    return metrics, kept


# (header, metric key, scale, text for None)
MD_COLUMNS = (
    ('settling 2 % (s)', 'settling_time_2pct', 1.0, 'not settled'),
    ('settling 5 % (s)', 'settling_time_5pct', 1.0, 'not settled'),
    ('RMS l (mm)', 'rms_l', 1e3, '—'),
    ('RMS ψ (mrad)', 'rms_psi', 1e3, '—'),
    ('max l (mm)', 'max_l', 1e3, '—'),
    ('max ψ (mrad)', 'max_psi', 1e3, '—'),
    ('TV a (m/s² per s)', 'tv_a', 1.0, '—'),
    ('TV β (rad/s² per s)', 'tv_beta', 1.0, '—'),
    ('peak a (m/s²)', 'peak_a', 1.0, '—'),
    ('peak β (rad/s²)', 'peak_beta', 1.0, '—'),
    ('NDOB e_d(0)', 'ndob_error_0', 1.0, '—'),
    ('NDOB e_d RMS', 'ndob_error_rms', 1.0, '—'),
)


def markdown_table(metrics: Dict[str, Dict[str, Dict[str, Dict[str, Any]]]]) -> str:
    """Return the Markdown table of ``metrics``: one row per (period, controller, follower)."""
    header = ['period (ms)', 'controller', 'follower'] + [c[0] for c in MD_COLUMNS]
    lines = ['| ' + ' | '.join(header) + ' |',
             '|' + '|'.join(['---'] * 3 + ['---:'] * len(MD_COLUMNS)) + '|']
    for period, per_ctrl in metrics.items():
        for ctrl, per_f in per_ctrl.items():
            for follower, m in per_f.items():
                cells = [period, ctrl, follower] + [format_metric(m[key], scale, none)
                                                    for _, key, scale, none in MD_COLUMNS]
                lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def markdown_report(scenario: Scenario,
                    metrics: Dict[str, Dict[str, Dict[str, Dict[str, Any]]]]) -> str:
    """Return the Markdown document: a short heading, the notes and the table."""
    return '\n'.join([
        f'# formation-paper: {scenario.name}',
        '',
        f'Scenario `{scenario.source}`, {scenario.duration:g} s, offline closed loop. '
        'Settling: last time |e_l| or |e_ψ| is outside 2 % / 5 % of its initial value '
        '("not settled": still outside at the end). RMS and max errors over the last third '
        'of the run. TV: total variation of the input per second of run (chattering). NDOB '
        'e_d: observer error d − d̂ (SI units of ÿ, max of both channels at t = 0, RMS of '
        'both channels over the last third); "—" for controllers without an observer.',
        '',
        markdown_table(metrics),
        ''])


def figure_tasks(runs: Dict[str, Run], metrics: Dict[str, Dict[str, Dict[str, Any]]],
                 period_ms: float, scenario: Scenario
                 ) -> List[Tuple[str, str, tuple, Dict[str, Any]]]:
    """Return [(file name, plotting function name, args, kwargs)] of fig3–fig9."""
    from formation_control.analysis import plotting
    tag = f'{scenario.name}, {float(period_ms):g} ms control period'
    main = MAIN_CONTROLLER if MAIN_CONTROLLER in runs else next(iter(runs))
    label = plotting.controller_label(main)
    tasks = [
        ('fig3_trajectories.png', 'trajectory_figure', (runs[main],),
         {'title': f'Fig. 3 — trajectories with {label} ({tag}); triangles: poses every 2 s, '
                   'circles: start'}),
        ('fig4_formation.png', 'formation_figure', (runs,),
         {'title': f'Fig. 4 — formation outputs l and ψ, all controllers ({tag})'}),
    ]
    followers = list(runs[main].followers)
    for i, name in enumerate(followers):
        number = f'Fig. {5 + i}' if i < 2 else 'Inputs'
        prefix = f'fig{5 + i}' if i < 2 else 'fig_extra'
        tasks.append((f'{prefix}_inputs_{name}.png', 'inputs_figure', (runs, name),
                      {'title': f'{number} — inputs a and β of {name}, one row per controller '
                                f'({tag})'}))
    tasks.append(('fig7_sliding.png', 'sliding_figure', (runs[main],),
                  {'title': f'Fig. 7 — sliding variables of {label} ({tag})'}))
    if runs[main].followers[followers[0]].get('has_observer', True):
        gains = {}
        for name in followers:
            try:
                gains[name] = CONTROLLERS[main].validate(
                    scenario.with_controller(main).gains_for(name))['K']
            except (KeyError, ValueError):
                pass
        tasks.append(('fig8_ndob_error.png', 'ndob_error_figure', (runs[main],),
                      {'gain_levels': gains,
                       'title': f'Fig. 8 — NDOB estimation error e_d = d − d̂ of {label} '
                                f'({tag})'}))
    if len(metrics) > 1:
        tasks.append(('fig9_periods.png', 'period_comparison_figure', (metrics,),
                      {'title': f'Controllers across control periods ({scenario.name}, '
                                f'{scenario.duration:g} s; RMS over the last third)'}))
    return tasks


_TASKS = []  # the figure tasks, inherited by forked workers (nothing is pickled to them)


def _render(index, out_dir):
    from formation_control.analysis import plotting
    name, func, args, kwargs = _TASKS[index]
    fig = getattr(plotting, func)(*args, **kwargs)
    return str(plotting.save(fig, Path(out_dir) / name))


def write_figures(runs: Dict[str, Run], metrics: Dict[str, Dict[str, Dict[str, Any]]],
                  out_dir: Union[str, Path], period_ms: float, scenario: Scenario,
                  jobs: int = 2) -> List[Path]:
    """Write fig3–fig9 for the runs of one period into ``out_dir``; return the paths."""
    _TASKS[:] = figure_tasks(runs, metrics, period_ms, scenario)
    indices = range(len(_TASKS))
    try:
        if jobs > 1 and 'fork' in multiprocessing.get_all_start_methods():
            with multiprocessing.get_context('fork').Pool(jobs) as pool:
                paths = pool.starmap(_render, [(i, str(out_dir)) for i in indices],
                                     chunksize=1)
        else:
            paths = [_render(i, out_dir) for i in indices]
    finally:
        _TASKS.clear()
    return [Path(p) for p in paths]


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of formation-paper."""
    parser = argparse.ArgumentParser(
        prog='formation-paper',
        description='Reproduce the seed paper\'s simulation study offline: every controller at '
                    'several control periods; metrics as JSON and Markdown, Figures 3–8 as PNG.')
    parser.add_argument('scenario', nargs='?', default=None,
                        help='scenario YAML (default: the installed or source-tree '
                             'config/scenarios/paper_circle.yaml)')
    parser.add_argument('--out', default=os.path.join('out', 'paper'),
                        help='output directory (default: out/paper)')
    parser.add_argument('--json', default=None, help='metrics JSON (default: OUT/metrics.json)')
    parser.add_argument('--markdown', default=None,
                        help='metrics Markdown table (default: OUT/metrics.md)')
    parser.add_argument('--periods', nargs='+', type=float, default=list(DEFAULT_PERIODS_MS),
                        metavar='MS', help='control periods in ms (default: 1 10 20)')
    parser.add_argument('--controllers', nargs='+', choices=list(CONTROLLERS),
                        default=list(CONTROLLERS), metavar='NAME',
                        help=f'controllers to run (default: all: {", ".join(CONTROLLERS)})')
    parser.add_argument('--no-figures', action='store_true', help='skip the PNG figures')
    parser.add_argument('--jobs', type=int, default=2, help='worker processes (default: 2)')
    return parser


def _check_periods(scenario, periods_ms):
    out = []
    for p in periods_ms:
        if not (math.isfinite(p) and p > 0):
            raise UsageError(f'--periods: {p:g} is not a positive number of ms')
        period = p / 1000.0
        if period > scenario.duration:
            raise UsageError(f'--periods: {p:g} ms is longer than the scenario '
                             f'({scenario.duration:g} s)')
        step = min(scenario.integration_step, period)
        ratio = period / step
        if abs(ratio - round(ratio)) > 1e-6:
            raise UsageError(f'--periods: {p:g} ms is not a whole multiple of the integration '
                             f'step ({scenario.integration_step * 1e3:g} ms)')
        out.append(int(p) if float(p).is_integer() else p)
    return list(dict.fromkeys(out))


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the study; return the exit code (0 ok, 1 cannot write, 2 bad input)."""
    args = build_parser().parse_args(argv)
    start = time.monotonic()
    try:
        path = Path(args.scenario) if args.scenario else default_scenario()
        try:
            scenario = load_scenario(path)
        except ScenarioError as exc:
            raise UsageError(str(exc)) from None
        periods = _check_periods(scenario, args.periods)
        if args.jobs < 1:
            raise UsageError('--jobs must be at least 1')
    except UsageError as exc:
        print(f'formation-paper: error: {exc}', file=sys.stderr)
        return 2
    controllers = list(dict.fromkeys(args.controllers))
    fig_period = FIGURE_PERIOD_MS if FIGURE_PERIOD_MS in periods else periods[0]
    metrics, runs = run_all(scenario, controllers, periods,
                            keep_period=None if args.no_figures else fig_period, jobs=args.jobs)
    sim_time = time.monotonic() - start
    out_dir = Path(args.out)
    json_path = Path(args.json) if args.json else out_dir / 'metrics.json'
    md_path = Path(args.markdown) if args.markdown else out_dir / 'metrics.md'
    report = markdown_report(scenario, metrics)
    try:
        for p in {out_dir, json_path.parent, md_path.parent}:
            p.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(metrics, indent=2, allow_nan=False) + '\n',
                             encoding='utf-8')
        md_path.write_text(report, encoding='utf-8')
        written = [json_path, md_path]
        if not args.no_figures:
            written += write_figures(runs, metrics, out_dir, fig_period, scenario,
                                     jobs=args.jobs)
    except OSError as exc:
        print(f'formation-paper: error: cannot write outputs: {exc}', file=sys.stderr)
        return 1
    print(report)
    for p in written:
        print(f'formation-paper: wrote {p}', file=sys.stderr)
    print(f'formation-paper: {len(periods) * len(controllers)} runs in {sim_time:.1f} s, '
          f'total {time.monotonic() - start:.1f} s', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
