"""Bags of offline runs: what a lockstep run records, computed without DDS.

The scenario runs in the offline loop (formation_control.formation.closed_loop, the same numbers
as a lockstep run bit for bit) and its messages are written in the recorder's layout. Per
control step n = 0..N (log time t_n = n T, N = duration / T): /clock, every robot's odometry,
every command, the followers' formation topics (measured, desired, error, sliding,
disturbance_estimate) and, on a clipped step, formation/saturation as the follower node
publishes it; each leader's reference path once (nav_msgs/Path, at t = 0, sampled as
leader_node does) and the minimum distance at t_N. Step N is the controllers' answer to the
final state, which a lockstep run records too (no metric uses it; the loop runs one step
more and drops the state after it), so every data topic has the lockstep bag's message
count. /rosout and /parameter_events are declared (a lockstep bag has them: the recorder
takes every topic) but empty: nothing logs offline.

``write_bag`` writes the bag; ``write_offline_bag`` a formation-run directory (scenario.yaml
+ bag/) from a scenario file, which formation-analyze and formation-replay read unchanged.
"""

import math
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Tuple, Union

from formation_control.analysis.runs import (
    ACCEL_TYPE, CLOCK_TYPE, FLOAT64_TYPE, FORMATION_TOPICS, MIN_DISTANCE_TOPIC, ODOM_TYPE,
    VECTOR_TYPE)
from formation_control.bag import BagWriter, qos_profile, qos_profiles_yaml
from formation_control.bag.cdr import cdr_accel, cdr_clock, cdr_float64, cdr_odometry, \
    cdr_path, cdr_vector
from formation_control.formation.closed_loop import build_leader, min_distance, Run, simulate
from formation_control.core.interfaces import PATH_TYPE
from formation_control.formation.scenario import Scenario
from formation_control.formation.scenario_overrides import effective_scenario, scenario_file_text

__all__ = ['offline_messages', 'offline_topics', 'simulate_with_final_answer', 'write_bag',
           'write_offline_bag', 'ROSOUT']

ROSOUT = {'/rosout': 'rcl_interfaces/msg/Log',
          '/parameter_events': 'rcl_interfaces/msg/ParameterEvent'}
SATURATION = 'saturation'
MAX_PATH_POSES = 10000       # leader_node's bound on the published path
Message = Tuple[str, str, int, bytes]


def offline_topics(scenario: Scenario) -> Dict[str, str]:
    """Return {topic: type} of the bag a lockstep run of ``scenario`` records, sorted.

    ``record.topics``, when given, restricts it as it restricts the recorder.
    """
    topics = {'/clock': CLOCK_TYPE, MIN_DISTANCE_TOPIC: FLOAT64_TYPE}
    for name, spec in scenario.robots.items():
        topics[f'/{name}/odom'] = ODOM_TYPE
        topics[f'/{name}/cmd_accel'] = ACCEL_TYPE
        if spec.leader is None:
            topics[f'/{name}/path'] = PATH_TYPE
        else:
            for t in FORMATION_TOPICS:
                topics[f'/{name}/formation/{t}'] = VECTOR_TYPE
            topics[f'/{name}/formation/{SATURATION}'] = VECTOR_TYPE
    topics.update(ROSOUT)
    if scenario.record_topics:
        topics = {t: kind for t, kind in topics.items() if t in scenario.record_topics}
    return dict(sorted(topics.items()))


def leader_path(scenario: Scenario, name: str) -> List[Tuple[float, float, float]]:
    """Return the (x m, y m, θ rad) samples leader_node publishes on ``/<name>/path``."""
    duration = float(scenario.duration)
    step = max(scenario.period_ns / 1e9, duration / MAX_PATH_POSES)
    return build_leader(scenario, name).trajectory.sample_path(duration, step)


def saturation_messages(scenario: Scenario, run: Run) -> Iterator[Tuple[str, int, bytes]]:
    """Yield (follower, step n, CDR bytes) of the formation/saturation messages of ``run``.

    The follower node publishes (a clipped?, β clipped?, clipped steps so far) on every step
    its controller clipped. Clipping puts the command exactly on a limit, so step n was
    clipped iff the follower did not brake and |a_n| = a_max or |β_n| = β_max.

    Args:
        scenario: the scenario (its followers' limits in m/s² and rad/s²).
        run: its offline run.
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
            yield name, n, cdr_vector(
                n * scenario.period_ns, '', float(not -a_max < a < a_max),
                float(not -b_max < b < b_max), float(clipped))


def simulate_with_final_answer(scenario: Scenario) -> Run:
    """Return the offline Run of ``scenario`` with one control step more (the answer at t_N)."""
    return simulate(scenario, steps=scenario.steps + 1)


class _Truncated:
    """The states of a Run up to step N (what closed_loop.min_distance reads)."""

    def __init__(self, run, steps):
        self.states = {name: s[:steps + 1] for name, s in run.states.items()}


def _all_messages(scenario: Scenario, run: Run) -> Iterator[Message]:
    """Yield every message of the lockstep layout, before ``record.topics`` applies."""
    from formation_control.plants.unicycle import odom_fields
    period_ns = scenario.period_ns
    names = list(scenario.robots)
    frame = scenario.world_frame
    for name in scenario.leaders:
        yield (f'/{name}/path', PATH_TYPE, 0,
               cdr_path(0, frame, leader_path(scenario, name)))
    saturation = {}
    for name, n, data in saturation_messages(scenario, run):
        saturation.setdefault(n, []).append((f'/{name}/formation/{SATURATION}', data))
    for n in range(scenario.steps + 1):
        stamp = n * period_ns
        yield '/clock', CLOCK_TYPE, stamp, cdr_clock(stamp)
        for r in names:
            yield (f'/{r}/odom', ODOM_TYPE, stamp,
                   cdr_odometry(stamp, frame, f'{r}/base_link',
                                odom_fields(tuple(run.states[r][n]))))
        for r in names:
            a, beta = run.commands[r][n]
            yield (f'/{r}/cmd_accel', ACCEL_TYPE, stamp,
                   cdr_accel(stamp, f'{r}/base_link', float(a), float(beta)))
        for f, s in run.followers.items():
            values = {'measured': (s['l'][n], s['psi'][n]),
                      'desired': (s['l'][n] - s['e_l'][n], s['psi'][n] - s['e_psi'][n]),
                      'error': (s['e_l'][n], s['e_psi'][n]),
                      'sliding': (s['s_l'][n], s['s_psi'][n]),
                      'disturbance_estimate': (s['dhat_l'][n], s['dhat_psi'][n])}
            for topic in FORMATION_TOPICS:
                x, y = values[topic]
                yield (f'/{f}/formation/{topic}', VECTOR_TYPE, stamp,
                       cdr_vector(stamp, '', float(x), float(y)))
        for topic, data in saturation.get(n, ()):
            yield topic, VECTOR_TYPE, stamp, data
    # the state after step N is not recorded: neither is it in the minimum distance
    yield (MIN_DISTANCE_TOPIC, FLOAT64_TYPE, scenario.steps * period_ns,
           cdr_float64(min_distance(_Truncated(run, scenario.steps))))


def offline_messages(scenario: Scenario, run: Optional[Run] = None) -> Iterator[Message]:
    """Yield (topic, type, log_time_ns, CDR bytes) of the offline run of ``scenario``.

    The messages and their order are those a lockstep run records (module docstring), on
    the topics of :func:`offline_topics`.

    Args:
        scenario: the scenario (its duration gives N).
        run: ``simulate_with_final_answer(scenario)`` when already simulated (default:
            simulate it here); its steps 0..N are recorded, the state after step N is not.
    """
    if run is None:
        run = simulate_with_final_answer(scenario)
    if len(run.t) != scenario.steps + 1:    # checked here, not once the bag is open
        raise ValueError(f'the run has {len(run.t)} steps, expected {scenario.steps + 1} '
                         '(simulate_with_final_answer)')
    topics = offline_topics(scenario)
    return (message for message in _all_messages(scenario, run) if message[0] in topics)


def write_bag(bag_dir: Union[str, Path], scenario: Scenario, run: Optional[Run] = None,
              compression: str = 'zstd', chunk_size: Optional[int] = None) -> int:
    """Write the lockstep-layout bag of the offline run of ``scenario``; return its message count.

    Args:
        bag_dir: the bag directory to create (metadata.yaml + bag_0.mcap).
        scenario: the scenario.
        run: as for :func:`offline_messages`.
        compression: MCAP chunk compression ('zstd', 'lz4' or 'none').
        chunk_size: uncompressed chunk size in bytes (default: BagWriter's).
    """
    qos = qos_profiles_yaml([qos_profile(history='keep_last', depth=1000,
                                         reliability='reliable', durability='volatile')])
    options = {'chunk_size': chunk_size} if chunk_size else {}
    messages = offline_messages(scenario, run)
    with BagWriter(bag_dir, compression=compression, **options) as writer:
        for topic, type_name in offline_topics(scenario).items():
            writer.add_topic(topic, type_name, qos)
        for topic, _, log_ns, data in messages:
            writer.write(topic, data, log_ns, log_ns)
        return writer.message_count


def write_offline_bag(run_dir: Union[str, Path], scenario_path: Union[str, Path],
                      duration: Optional[float] = None, compression: str = 'zstd',
                      chunk_size: Optional[int] = None, controller: Optional[str] = None
                      ) -> Tuple[Scenario, Path, int]:
    """Write the offline run of a scenario file as a formation-run directory.

    Args:
        run_dir: the directory to fill: ``scenario.yaml`` (the effective scenario, as
            formation-run writes it) and ``bag/`` (:func:`write_bag`).
        scenario_path: the scenario YAML file.
        duration: override of its duration in s, or None.
        compression, chunk_size: as for :func:`write_bag`.
        controller: override of the followers' controller type, or None.

    Returns:
        (Scenario, bag path, message count).
    """
    scenario, data, overrides = effective_scenario(scenario_path, duration=duration,
                                                   controller=controller)
    run_dir = Path(run_dir)
    bag = run_dir / 'bag'
    count = write_bag(bag, scenario, compression=compression, chunk_size=chunk_size)
    (run_dir / 'scenario.yaml').write_text(
        scenario_file_text(scenario_path, data, overrides), encoding='utf-8')
    return scenario, bag, count
