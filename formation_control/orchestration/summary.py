"""The end of a run: the bag analysed, the summary printed, metrics.json written."""

import json
import math
import os
import sys

from formation_control.ros import exit_report
from formation_control.analysis import verdict
from formation_control.orchestration import host_report
from formation_control.orchestration import priority
from formation_control.orchestration.processes import log_tail


def sim_report(log_dir):
    """Return the simulator's exit report from the run's ``log_dir`` ({} when it has none).

    Keys as formation_control.ros.exit_report lists them: 'steps', 'missed_steps', 'resends', ...
    """
    sims = exit_report.of_role(exit_report.read(log_dir), 'simulator')
    return sims[-1] if sims else {}


def bag_write_failure(proc, run_dir):
    """Return one line when the recorder stopped because it could not write (None otherwise).

    Its log says so (``cannot write the bag ...``) when the line fitted on the disk; else a
    disk with (almost) no free space says it.
    """
    for line in reversed(log_tail(proc.log_path, lines=400).splitlines()):
        if 'cannot write the bag' in line:
            return 'the recorder stopped: ' + line.split(']: ', 1)[-1].strip()
    try:
        info = os.statvfs(run_dir)
    except OSError:
        return None
    free = info.f_bavail * info.f_frsize
    if free < 64 * 1024:
        return (f'the recorder stopped: the disk of {run_dir} is full ({free // 1024} KiB '
                'free); the bag keeps what was written before')
    return None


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


def report(orch, summary_out=sys.stdout):
    """Analyse the run's bag, print the summary and write metrics.json; return problems."""
    from formation_control.analysis import runs as run_analysis
    problems = []
    sc = orch.scenario
    wall = None
    if orch.stepping and orch.stepping[1] is not None:
        wall = orch.stepping[1] - orch.stepping[0]
    sim = sim_report(orch.run_dir / 'logs')
    reports = exit_report.read(orch.run_dir / 'logs')
    published = exit_report.published_counts(reports)     # what the nodes say they sent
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
        recorder_failed = (orch.failed_node or {}).get('role') == 'recorder'
        if orch.mode == 'lockstep' and not recorder_failed:   # else the failure says it
            restarted = {p.spec.robot for p in orch.procs
                         if p.spec.role == 'follower' and p.starts > 1}
            if None in restarted:       # the followers' shared process was restarted
                restarted = set(sc.followers)
            lost, gap_notes = lockstep_gaps(run, sc, restarted, published, reports)
            problems.extend(lost)
        elif orch.mode == 'realtime':
            gap_notes = [f'messages lost between the nodes and the recorder on {topic}: '
                         f'{n} published, {m} recorded'
                         for topic, (n, m) in sorted(verdict.lost_messages(
                             published, run.topic_counts).items())]
        orch.unsafe = list(run.unsafe) + verdict.report_problems(reports)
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
        niceness = priority.describe(getattr(orch, 'niceness', {}))
        if niceness:
            lines.append(niceness)
        lines.extend(gap_notes)
        print('\n'.join(lines), file=summary_out)
    host_report.report(orch, run, result, summary_out)
    print(f'bag: {orch.bag_dir}', file=summary_out)
    result['problems'] = problems
    result['unsafe'] = list(orch.unsafe)
    problems = problems + [p for p in result['unsafe'] if p not in problems]
    try:
        write_metrics_json(orch, result)
    except OSError as exc:          # a full disk
        problems.append(exc.strerror)
    summary_out.flush()
    return problems


SERIES_KEYS = ('e_l', 'e_psi', 'l', 'psi', 's_l', 's_psi', 'dhat_l', 'dhat_psi', 'a', 'beta')


def steps_not_run(missing, expected, sim_steps, braked):
    """Split a follower's ``missing`` control steps by why they did not run.

    In lockstep the simulator completes a step only when every follower answered it or
    stayed silent past its resends (formation_control.nodes: it then holds the last command),
    and a follower answers a step with a controller step (whose formation topics are in the
    bag) or a braking command (none). So of the ``expected`` steps:
    interrupted = expected - sim_steps (the run ended before the simulator reached them),
    braked = the follower's braking commands (at most what is left), stalled = the rest
    (steps the simulator completed without this follower's answer).

    Args:
        missing: steps of ``expected`` without a complete record in the bag.
        expected: the scenario's steps (duration / control_period).
        sim_steps: steps the simulator completed (its exit report's ``steps``; None: unknown,
            taken as all of them).
        braked: the follower's ``braking_commands`` (its exit reports, summed).

    Returns:
        {'interrupted': int, 'braked': int, 'stalled': int}, summing to ``missing``.
    """
    left = max(0, int(missing))
    interrupted = min(left, max(0, int(expected) - int(sim_steps))) \
        if sim_steps is not None else 0
    left -= interrupted
    braked = min(left, max(0, int(braked)))
    return {'interrupted': interrupted, 'braked': braked, 'stalled': left - braked}


def _braking_commands(reports, name):
    """Return the braking commands of robot ``name``'s follower over all its exit reports."""
    total = 0
    for r in exit_report.of_role(reports or [], 'follower'):
        if any(t.startswith(f'/{name}/') for t in (r.get('published') or {})):
            total += int(r.get('braking_commands') or 0)
    return total


def lockstep_gaps(run, sc, restarted=(), published=None, reports=None):
    """Return (problems, notes): a line per follower whose control steps are not all in the bag.

    In lockstep every step's command and formation topics exist (the simulator waited for
    them), so a missing or partial step was lost between the nodes and the recorder: a
    problem. For a follower in ``restarted`` a gap is expected, a note: its killed process may
    have answered a step without publishing all of it, and the recorder matches the new
    process's writers one by one while the run goes on (so hundreds of steps of its formation
    topics can be missing while its cmd_accel is complete). A follower whose node's exit
    report (``published``: {topic: messages}) says every message it published is in the bag
    lost nothing: its steps did not run, a note that counts them per cause (steps_not_run,
    from the simulator's and the follower's exit ``reports``: interrupted, braked, stalled).
    """
    import numpy as np
    problems, notes = [], []
    sims = exit_report.of_role(reports or [], 'simulator')
    sim_steps = sims[-1].get('steps') if sims else None
    for name, series in run.followers.items():
        partial = np.zeros(len(series.t), dtype=bool)
        for key in SERIES_KEYS:
            partial |= np.isnan(np.asarray(getattr(series, key), dtype=float))
        missing = sc.steps - len(series.t) + int(partial.sum())
        if not missing:
            continue
        held = {t: n for t, n in run.topic_counts.items() if t.startswith(f'/{name}/')}
        sent = {t: n for t, n in (published or {}).items() if t.startswith(f'/{name}/')}
        if name not in restarted and sent and not verdict.lost_messages(sent, held):
            causes = steps_not_run(missing, sc.steps, sim_steps,
                                   _braking_commands(reports, name))
            why = ', '.join(f'{n} {cause}' for cause, n in causes.items() if n)
            notes.append(f'{name}: {missing} of the {sc.steps} control steps did not run '
                         f'({why}); every message published is in the bag')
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
            'bag': str(orch.bag_dir), 'niceness': getattr(orch, 'niceness', {})}
    base.update(result)
    path = orch.run_dir / 'metrics.json'
    tmp = path.with_name(path.name + '.tmp')
    try:
        tmp.write_text(json.dumps(_json_value(base), indent=2) + '\n', encoding='utf-8')
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)     # no stray .tmp, no half file on a full disk
        raise OSError(exc.errno, f'cannot write {path}: {exc.strerror or exc}') from None
