"""What a run shows about its network: loop timing, link-cut gaps, braking and re-convergence.

Every realtime run's summary (local ones too) has the loop timing of each robot's commands as
the recorder received them (``loop_timing``). Link faults (``network.partitions``, see
formation_control.orchestration.hosts) add, from the bag, each follower's gap in controller
steps, its braking commands, and the time it took to re-converge after the link came back.
"""

from pathlib import Path
import re
import struct
from typing import Any, Dict, List, Optional, Sequence, TextIO, TYPE_CHECKING, Union

from formation_control.ros import exit_report

if TYPE_CHECKING:
    from formation_control.analysis.runs import RunData

__all__ = ['GAP_PERIODS', 'loop_timing', 'partition_effects', 'report', 'timing_lines']

GAP_PERIODS = 5                # a follower gap: more than this many periods without a step


def _header_stamp(raw):
    fmt = '<iI' if raw[1] == 1 else '>iI'
    sec, nanosec = struct.unpack_from(fmt, raw, 4)
    return sec * 1_000_000_000 + nanosec


def loop_timing(bag_dir: Union[str, Path], robots: Sequence[str],
                start_ns: Optional[int] = None, end_ns: Optional[int] = None
                ) -> Dict[str, Optional[Dict[str, float]]]:
    """Return per robot the timing of its cmd_accel as recorded (realtime runs).

    Only commands that reached the recorder from ``start_ns`` to ``end_ns`` (wall clock, the
    run's stepping; not the braking at shutdown, when the simulator has stopped first) count.
    ``period_p50/p99`` (s): intervals between arrivals at the recorder; ``latency_p50/p99``
    (s): arrival time minus the command's stamp (the odometry it answers, stamped by the
    simulator on the same clock): odometry out → command back, the network both ways
    included. ``count``: commands recorded.

    Args:
        bag_dir: the run's bag.
        robots: the robots whose commands are timed.
        start_ns, end_ns: the window of arrival times (ns, wall clock), or None for open.

    Returns:
        {robot: {count, period_p50, period_p99, latency_p50, latency_p99} or None}.
    """
    import numpy as np
    from formation_control.bag import open_bag
    out = {}
    with open_bag(bag_dir) as bag:
        for robot in robots:
            log, lat = [], []
            for msg in bag.messages([f'/{robot}/cmd_accel']):
                if (start_ns is not None and msg.log_time_ns < start_ns) or \
                        (end_ns is not None and msg.log_time_ns >= end_ns):
                    continue
                log.append(msg.log_time_ns)
                lat.append(msg.log_time_ns - _header_stamp(msg.data))
            if len(log) < 3:
                out[robot] = None
                continue
            periods = np.diff(np.array(log, dtype=np.int64)) / 1e9
            latency = np.array(lat, dtype=np.int64) / 1e9
            p50, p99 = np.percentile(periods, [50, 99])
            l50, l99 = np.percentile(latency, [50, 99])
            out[robot] = {'count': len(log), 'period_p50': float(p50), 'period_p99': float(p99),
                          'latency_p50': float(l50), 'latency_p99': float(l99)}
    return out


def _band_exit(t, e, band):
    import numpy as np
    outside = np.abs(e) > band
    return float(t[np.flatnonzero(outside)[-1]]) if outside.any() else None


def partition_effects(run: 'RunData', cut_t: float, restore_t: float, period: float
                      ) -> Dict[str, Dict[str, object]]:
    """Return, per follower, what a link cut from ``cut_t`` to ``restore_t`` (run time) did.

    For each follower whose controller steps have a gap (more than GAP_PERIODS periods)
    overlapping the cut: the gap (last step before, first step after), the braking commands
    recorded inside it (commands whose stamp has no formation output: Follower.brake), and the
    re-convergence: the time after ``restore_t`` from which |e_l| and |e_ψ| stay inside the
    band they held in the 2 s before the cut (or 2 % of their peak after it, if larger).

    Args:
        run: the run's loaded bag.
        cut_t, restore_t: when the link went down and up again (s of run time).
        period: the control period in s.
    """
    import numpy as np
    effects = {}
    for name, s in run.followers.items():
        if len(s) < 2:
            continue
        gaps = np.flatnonzero(np.diff(s.t) > GAP_PERIODS * period)
        hit = [i for i in gaps if s.t[i + 1] >= cut_t and s.t[i] <= restore_t + 1.0]
        if not hit:
            continue
        i = max(hit, key=lambda k: s.t[k + 1] - s.t[k])
        start, end = float(s.t[i]), float(s.t[i + 1])
        steps = set(int(x) for x in s.stamps_ns)
        cmds = run.commands.get(name)
        braking = []
        if cmds is not None and len(cmds):
            braking = [float(t) for t, st in zip(cmds.t, cmds.stamps_ns)
                       if start < t < end and int(st) not in steps]
        before = (s.t >= cut_t - 2.0) & (s.t < cut_t)
        after = s.t >= end
        entry = {'gap_start': start, 'gap_end': end, 'gap': end - start,
                 'braking_commands': len(braking),
                 'braking_start': braking[0] if braking else None,
                 'braking_end': braking[-1] if braking else None,
                 'peak_e_l': None, 'peak_e_psi': None, 'reconverged_after': None}
        if after.any():
            t_after = s.t[after]
            exits = []
            for field in ('e_l', 'e_psi'):
                e = getattr(s, field)
                peak = float(np.nanmax(np.abs(e[after])))
                entry[f'peak_{field}'] = peak
                held = float(np.nanmax(np.abs(e[before]))) if before.any() else 0.0
                exits.append(_band_exit(t_after, e[after], max(held, 0.02 * peak)))
            last_out = max((x for x in exits if x is not None), default=float(t_after[0]))
            settled = last_out < float(t_after[-1])
            entry['reconverged_after'] = (max(0.0, last_out - restore_t) if settled else None)
        effects[name] = entry
    return effects


def _follower_log_brakes(orch, follower):
    """Return (braking warnings in its log, braking commands of its exit report)."""
    path = orch.run_dir / 'logs' / f'{follower}_follower_controller.log'
    try:
        text = path.read_text(encoding='utf-8', errors='replace')
    except OSError:
        return None, None
    warnings = len(re.findall(r'braking: ', text))
    reports = [r for r in exit_report.read(orch.run_dir / 'logs')
               if r.get('node') == f'/{follower}/follower_controller']
    return warnings, (reports[-1]['braking_commands'] if reports else None)


def timing_lines(timing: Dict[str, Optional[Dict[str, float]]]) -> List[str]:
    """Return the summary lines of ``loop_timing``'s result."""
    lines = []
    for robot, t in timing.items():
        if t is None:
            continue
        lines.append(f'  {robot} cmd_accel at the recorder: period p50 '
                     f'{t["period_p50"] * 1e3:.1f} ms, p99 {t["period_p99"] * 1e3:.1f} ms;'
                     f' odometry-to-command latency p50 {t["latency_p50"] * 1e3:.1f} ms, '
                     f'p99 {t["latency_p99"] * 1e3:.1f} ms')
    return lines


def report(orch: Any, run: 'RunData', result: Dict[str, object], out: TextIO
           ) -> None:
    """Add the loop timing (realtime runs) and the network section to the run's summary.

    Both go to metrics.json too (``loop_timing``, ``network``); a local lockstep run gets
    neither.

    Args:
        orch: the finished run's Orchestrator.
        run: its loaded bag.
        result: metrics.json's content (updated in place).
        out: where the summary is printed.
    """
    placement = getattr(orch, 'network', None)
    timing_text = []
    if run is not None and run.mode == 'realtime':
        end = run.origin_ns + run.end_ns if run.end_ns is not None else None
        timing = loop_timing(orch.bag_dir, list(orch.scenario.robots), run.origin_ns, end)
        result['loop_timing'] = timing
        timing_text = ['loop timing (realtime):'] + timing_lines(timing)
    if placement is None:
        if timing_text:
            print('\n'.join(timing_text), file=out)
        return
    plan = placement.plan
    section = {'discovery': plan.discovery, 'multicast': plan.multicast,
               'hosts': {h: {'address': plan.hosts.get(h), 'nodes': labels,
                             'namespace': (placement.network.namespace.get(h)
                                           if placement.network else None)}
                         for h, labels in placement.nodes.items()}}
    if placement.network is not None:
        section['switch'] = placement.network.switch
    lines = [f'network: {plan.describe()}']
    for host, info in section['hosts'].items():
        where = f'{host} {info["address"]}' if info['address'] else host
        lines.append(f'  {where}: {", ".join(info["nodes"])}')
    sc = orch.scenario
    events = list(placement.network.events) if placement.network is not None else []
    cuts = []
    for host, at, duration in plan.partitions:
        down = next((e for e in events if e['host'] == host and not e['up']
                     and 'error' not in e and e['monotonic'] >= orch.stepping[0] + at - 0.5),
                    None)
        up = next((e for e in events if e['host'] == host and e['up'] and down is not None
                   and e['monotonic'] >= down['monotonic']), None)
        cut = {'host': host, 'at': at, 'duration': duration, 'effects': {}}
        if down is None:
            cut['done'] = False
            lines.append(f'partition of {host} at {at:g} s: not done (the run ended first)')
            cuts.append(cut)
            continue
        cut['done'] = True
        cut['down_wall_ns'] = down['wall_ns']
        cut['up_wall_ns'] = up['wall_ns'] if up else None
        if run is not None and run.mode == 'realtime':
            cut_t = (down['wall_ns'] - run.origin_ns) / 1e9
            restore_t = ((up['wall_ns'] - run.origin_ns) / 1e9 if up
                         else cut_t + duration)
            cut['down_t'], cut['up_t'] = cut_t, restore_t
            lines.append(f'partition: link of {host} down at t = {cut_t:.2f} s, up at '
                         f't = {restore_t:.2f} s')
            effects = partition_effects(run, cut_t, restore_t, sc.control_period)
            for name, eff in effects.items():
                warnings, total = _follower_log_brakes(orch, name)
                eff['braking_warnings_in_log'] = warnings
                eff['braking_commands_at_exit'] = total
                brake = (f'{eff["braking_commands"]} braking commands recorded '
                         f'(t = {eff["braking_start"]:.2f}-{eff["braking_end"]:.2f} s)'
                         if eff['braking_commands'] else 'no braking command recorded')
                again = (f're-converged {eff["reconverged_after"]:.2f} s after the link came '
                         'back' if eff['reconverged_after'] is not None
                         else 'NOT re-converged by the end')
                peak = (f' (peak |e_l| {eff["peak_e_l"]:.3f} m, |e_psi| '
                        f'{eff["peak_e_psi"]:.3f} rad)' if eff['peak_e_l'] is not None else '')
                lines.append(f'  {name}: no controller step for {eff["gap"]:.2f} s (t = '
                             f'{eff["gap_start"]:.2f}-{eff["gap_end"]:.2f} s), {brake}; '
                             f'{again}{peak}')
            if not effects:
                lines.append('  no follower lost a controller step')
            cut['effects'] = effects
        else:
            lines.append(f'partition: link of {host} down for {duration:g} s at {at:g} s '
                         '(wall clock; lockstep waits for the link)')
        cuts.append(cut)
    section['partitions'] = cuts
    result['network'] = section
    print('\n'.join(lines + timing_text), file=out)
