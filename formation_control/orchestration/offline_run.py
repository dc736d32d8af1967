"""``formation-run SCENARIO --offline``: the closed loop of any scenario, without DDS.

The scenario runs in the offline loop (formation_control.core.closed_loop, the same numbers as a
lockstep run bit for bit) and the run directory is written as formation-run writes it:

    DIR/<name>-offline-<YYYYmmdd-HHMMSS>/
        scenario.yaml     the effective scenario (with the command-line overrides)
        bag/              rosbag2/MCAP: the topics and types a lockstep run records
        metrics.json      the same keys as a lockstep run's; metrics from the bag

so ``formation-analyze`` and ``formation-replay`` read it unchanged. The bag holds, per control
step n = 0..N (log time t_n, N = duration / T): /clock, every robot's odometry, every command,
the followers' formation topics (measured, desired, error, sliding, disturbance_estimate) and,
on a clipped step, formation/saturation as the follower node publishes it; each leader's
reference path once (nav_msgs/Path, at t = 0, sampled as leader_node does) and the minimum
distance at t_N. Step N is the controllers' answer to the final state, which a lockstep run
records too (no metric uses it; the loop runs one step more and drops the state after it), so
every data topic has the lockstep bag's message count. /rosout and /parameter_events are
declared (a lockstep bag has them: the recorder takes every topic) but empty: nothing logs
offline.
"""

import datetime
import math
import sys
import time

from formation_control.analysis import runs as run_analysis
from formation_control.analysis import offline_bag
from formation_control.bag import BagWriter, cdr, qos_profile, qos_profiles_yaml
from formation_control.orchestration import run_setup, summary
from formation_control.orchestration.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from formation_control.core.closed_loop import build_leader, min_distance, simulate
from formation_control.core.interfaces import MIN_DISTANCE_TOPIC
from formation_control.core.interfaces import PATH_TYPE

MODE = 'offline'
ROSOUT = {'/rosout': 'rcl_interfaces/msg/Log',
          '/parameter_events': 'rcl_interfaces/msg/ParameterEvent'}
SATURATION = 'saturation'
MAX_PATH_POSES = 10000       # leader_node's bound on the published path


def bag_topics(scenario):
    """Return {topic: type} of the bag a lockstep run of ``scenario`` records.

    ``record.topics``, when given, restricts it as it restricts the recorder.
    """
    topics = dict(offline_bag.offline_topics(scenario))
    for name, spec in scenario.robots.items():
        if spec.leader is None:
            topics[f'/{name}/path'] = PATH_TYPE
        else:
            topics[f'/{name}/formation/{SATURATION}'] = run_analysis.VECTOR_TYPE
    topics.update(ROSOUT)
    if scenario.record_topics:
        topics = {t: kind for t, kind in topics.items() if t in scenario.record_topics}
    return dict(sorted(topics.items()))


def leader_path(scenario, name):
    """Return the (x, y, θ) samples leader_node publishes on ``/<name>/path``."""
    duration = float(scenario.duration)
    step = max(scenario.period_ns / 1e9, duration / MAX_PATH_POSES)
    return build_leader(scenario, name).trajectory.sample_path(duration, step)


def saturation_messages(scenario, run):
    """Yield (follower, step n, CDR bytes) of the formation/saturation messages of ``run``.

    The follower node publishes (a clipped?, β clipped?, clipped steps so far) on every step
    its controller clipped. Clipping puts the command exactly on a limit, so step n was
    clipped iff the follower did not brake and |a_n| = a_max or |β_n| = β_max.
    """
    for name in scenario.followers:
        a_max, b_max = scenario.robots[name].limits
        if math.isinf(a_max) and math.isinf(b_max):
            continue
        braking = run.followers[name]['braking']
        clipped = 0
        for n, (a, b) in enumerate(run.commands[name]):
            if braking[n] or not (abs(a) == a_max or abs(b) == b_max):
                continue
            clipped += 1
            yield name, n, cdr.cdr_vector(
                n * scenario.period_ns, '', float(not -a_max < a < a_max),
                float(not -b_max < b < b_max), float(clipped))


class _Truncated:
    """The states of a Run up to step N (what closed_loop.min_distance reads)."""

    def __init__(self, run, steps):
        self.states = {name: s[:steps + 1] for name, s in run.states.items()}


def simulate_with_final_answer(scenario):
    """Return the offline Run of ``scenario`` with one control step more (the answer at t_N)."""
    return simulate(scenario, steps=scenario.steps + 1)


def write_bag(bag_dir, scenario, run, compression='zstd'):
    """Write the lockstep-layout bag of ``run`` to ``bag_dir``; return the message count.

    ``run`` is ``simulate_with_final_answer(scenario)``: its steps 0..N go in the bag, the
    state after step N does not.
    """
    if len(run.t) != scenario.steps + 1:
        raise ValueError(f'the run has {len(run.t)} steps, expected {scenario.steps + 1} '
                         '(simulate_with_final_answer)')
    topics = bag_topics(scenario)
    qos = qos_profiles_yaml([qos_profile(history='keep_last', depth=1000,
                                         reliability='reliable', durability='volatile')])
    saturation = {}
    for name, n, data in saturation_messages(scenario, run):
        saturation.setdefault(n, []).append((f'/{name}/formation/{SATURATION}', data))
    period_ns = scenario.period_ns
    end_ns = scenario.steps * period_ns
    with BagWriter(bag_dir, compression=compression) as writer:
        for topic, type_name in topics.items():
            writer.add_topic(topic, type_name, qos)
        for name in scenario.leaders:
            topic = f'/{name}/path'
            if topic in topics:
                writer.write(topic, cdr.cdr_path(0, scenario.world_frame,
                                                 leader_path(scenario, name)), 0, 0)
        last_n = -1
        for topic, _, log_ns, data in offline_bag.offline_messages(scenario, run):
            n = log_ns // period_ns
            if n != last_n:
                for sat_topic, sat in saturation.get(last_n, ()):
                    if sat_topic in topics:
                        writer.write(sat_topic, sat, last_n * period_ns, last_n * period_ns)
                last_n = n
            if log_ns > end_ns or topic == MIN_DISTANCE_TOPIC:
                continue    # the state after step N, and the minimum distance including it
            if topic in topics:
                writer.write(topic, data, log_ns, log_ns)
        if MIN_DISTANCE_TOPIC in topics:
            writer.write(MIN_DISTANCE_TOPIC, cdr.cdr_float64(
                min_distance(_Truncated(run, scenario.steps))), end_ns, end_ns)
        return writer.message_count


def run_offline(args, scenario, data, overrides, out=sys.stdout, err=sys.stderr):
    """Run ``scenario`` offline into a new run directory; print the summary; return exit code.

    ``args`` is formation-run's parsed command line (``scenario``, ``out``, ``compression``,
    ``quiet``); ``data``/``overrides`` as returned by run_setup.effective_scenario.
    """
    run_dir = run_setup.make_run_dir(args.out, scenario.name, MODE, datetime.datetime.now())
    bag_dir = run_dir / 'bag'
    (run_dir / 'scenario.yaml').write_text(
        run_setup.scenario_file_text(args.scenario, data, overrides), encoding='utf-8')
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
                   'topics': loaded.topic_counts, 'problems': problems})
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
    return EXIT_FAILED if problems else EXIT_OK


class _Record:
    """What summary.write_metrics_json reads of a run: scenario, mode and paths."""

    def __init__(self, scenario, run_dir, bag_dir):
        self.scenario = scenario
        self.mode = MODE
        self.run_dir = run_dir
        self.bag_dir = bag_dir
