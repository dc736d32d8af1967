"""``formation-run SCENARIO --offline``: the closed loop of any scenario, without DDS.

The scenario runs in the offline loop (formation_control.formation.closed_loop, the same numbers
as a lockstep run bit for bit) and the run directory is written as formation-run writes it:

    DIR/<name>-offline-<YYYYmmdd-HHMMSS>/
        scenario.yaml     the effective scenario (with the command-line overrides)
        bag/              rosbag2/MCAP: the topics and types a lockstep run records
        metrics.json      the same keys as a lockstep run's; metrics from the bag

so ``formation-analyze`` and ``formation-replay`` read it unchanged. The bag's content is
formation_control.analysis.offline_bag's (every data topic with the lockstep bag's count).
"""

import argparse
import datetime
import sys
import time
from typing import Any, Dict, TextIO, TYPE_CHECKING

from formation_control.analysis import runs as run_analysis
from formation_control.analysis.offline_bag import simulate_with_final_answer, write_bag
from formation_control.formation.scenario_overrides import scenario_file_text
from formation_control.orchestration import run_setup, summary
from formation_control.orchestration.errors import (
    EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_UNSAFE)

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario

MODE = 'offline'


def run_offline(args: argparse.Namespace, scenario: 'Scenario', data: Dict[str, Any],
                overrides: Dict[str, Any], out: TextIO = sys.stdout, err: TextIO = sys.stderr
                ) -> int:
    """Run ``scenario`` offline into a new run directory; print the summary; return exit code.

    Args:
        args: formation-run's parsed command line (``scenario``, ``out``, ``compression``,
            ``quiet``).
        scenario: the validated scenario.
        data, overrides: as returned by core.scenario_overrides.effective_scenario.
        out, err: where the summary and the errors are printed.

    Returns:
        formation-run's exit code (doc/exit_codes.md).
    """
    run_dir = run_setup.make_run_dir(args.out, scenario.name, MODE, datetime.datetime.now())
    bag_dir = run_dir / 'bag'
    (run_dir / 'scenario.yaml').write_text(
        scenario_file_text(args.scenario, data, overrides), encoding='utf-8')
    record = _Record(scenario, run_dir, bag_dir)
    if not args.quiet:
        print(f'{scenario.name} ({MODE}, {scenario.duration:g} s) in {run_dir}', file=err)
    try:
        start = time.monotonic()
        run = simulate_with_final_answer(scenario)
        wall = time.monotonic() - start
        write_bag(bag_dir, scenario, run, args.compression or 'zstd')
    except KeyboardInterrupt:
        summary.write_metrics_json(record, {'completed': False, 'failure': None,
                                            'interrupted': True})
        print('interrupted: the run was stopped', file=err)
        return EXIT_INTERRUPTED
    result = {'scenario': scenario.name, 'source': str(args.scenario), 'mode': MODE,
              'overrides': overrides, 'run_dir': str(run_dir), 'bag': str(bag_dir),
              'domain_id': None, 'duration': scenario.duration,
              'control_period': scenario.control_period, 'steps': scenario.steps,
              'wall_time_stepping': wall,
              'real_time_factor': scenario.duration / wall if wall > 0 else None,
              'missed_steps': 0, 'resends': 0, 'completed': True, 'failure': None,
              'failed_node': None, 'interrupted': False}
    loaded = run_analysis.load_run(bag_dir, scenario)
    problems = list(loaded.problems)
    problems += summary.lockstep_gaps(loaded, scenario)[0]
    metrics = loaded.metrics()
    result.update({'metrics': metrics, 'min_distance': loaded.min_distance(),
                   'min_distance_sim': loaded.min_distance_sim,
                   'samples': {f: len(s.t) for f, s in loaded.followers.items()},
                   'topics': loaded.topic_counts, 'problems': problems,
                   'unsafe': list(loaded.unsafe)})
    for line in loaded.unsafe:
        print(f'UNSAFE: {line}', file=out)
    print(run_analysis.format_table(metrics), file=out)
    md = loaded.min_distance()
    if md is not None:
        print(f'minimum inter-robot distance: {md:.4f} m', file=out)
    if wall > 0:
        print(f'real-time factor: {scenario.duration / wall:.2f} ({scenario.duration:g} s '
              f'simulated in {wall:.2f} s of wall time, offline)', file=out)
    print(f'bag: {bag_dir}', file=out)
    summary.write_metrics_json(record, result)
    for line in problems:
        print(line, file=err)
    # as formation-run's DDS runs: unsafe (a collision, a non-finite state) is exit 3, any
    # other problem exit 1 (doc/exit_codes.md)
    if any(line not in loaded.unsafe for line in problems):
        return EXIT_FAILED
    return EXIT_UNSAFE if loaded.unsafe else EXIT_OK


class _Record:
    """What summary.write_metrics_json reads of a run: scenario, mode and paths."""

    def __init__(self, scenario, run_dir, bag_dir):
        self.scenario = scenario
        self.mode = MODE
        self.run_dir = run_dir
        self.bag_dir = bag_dir
