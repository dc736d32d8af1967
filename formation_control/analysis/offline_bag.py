"""Bags of offline runs: the messages a lockstep run would record, written without DDS.

``write_offline_bag`` gives a formation-run directory (scenario.yaml + bag/) whose bag holds
the messages of closed_loop.simulate in the recorder's layout; the benchmark, the tests and the
examples analyse it like a recorded run.
"""

from pathlib import Path
from typing import Dict, Iterator, Optional, Tuple, Union

from formation_control.analysis.runs import (
    ACCEL_TYPE, CLOCK_TYPE, FLOAT64_TYPE, FORMATION_TOPICS, MIN_DISTANCE_TOPIC, ODOM_TYPE,
    VECTOR_TYPE)
from formation_control.bag.cdr import cdr_accel, cdr_clock, cdr_float64, cdr_odometry, \
    cdr_vector
from formation_control.core.scenario import Scenario

__all__ = ['offline_messages', 'offline_topics', 'write_offline_bag']


def offline_topics(scenario: Scenario) -> Dict[str, str]:
    """Return {topic: type} of the bag an orchestrated run of ``scenario`` records."""
    topics = {'/clock': CLOCK_TYPE,
              MIN_DISTANCE_TOPIC: FLOAT64_TYPE}
    for name, spec in scenario.robots.items():
        topics[f'/{name}/odom'] = ODOM_TYPE
        topics[f'/{name}/cmd_accel'] = ACCEL_TYPE
        if spec.leader is not None:
            for t in FORMATION_TOPICS:
                topics[f'/{name}/formation/{t}'] = VECTOR_TYPE
    return topics


def offline_messages(scenario: Scenario, run=None) -> Iterator[Tuple[str, str, int, bytes]]:
    """Yield (topic, type, log_time_ns, CDR bytes) of the offline run of ``scenario``.

    ``run`` is its closed_loop.Run when already simulated (default: simulate it here).

    The messages and their order are those of a lockstep run (closed_loop.simulate computes
    the same numbers bit for bit): per step n, /clock = t_n, every robot's odometry at t_n,
    the commands and the followers' formation topics, all logged at t_n; then the final
    /clock and odometry at t_N and the minimum distance.
    """
    from formation_control.core.closed_loop import min_distance, simulate
    from sim_nodes.unicycle import odom_fields
    if run is None:
        run = simulate(scenario)
    period_ns = scenario.period_ns
    names = list(scenario.robots)
    frame = scenario.world_frame
    odom_t, accel_t, vec_t = (ODOM_TYPE, ACCEL_TYPE,
                              VECTOR_TYPE)
    n_steps = len(run.t)
    for n in range(n_steps + 1):
        stamp = n * period_ns
        yield '/clock', CLOCK_TYPE, stamp, cdr_clock(stamp)
        for r in names:
            yield (f'/{r}/odom', odom_t, stamp,
                   cdr_odometry(stamp, frame, f'{r}/base_link',
                                odom_fields(tuple(run.states[r][n]))))
        if n == n_steps:
            break
        for r in names:
            a, beta = run.commands[r][n]
            yield (f'/{r}/cmd_accel', accel_t, stamp,
                   cdr_accel(stamp, f'{r}/base_link', float(a), float(beta)))
        for f, s in run.followers.items():
            values = {'measured': (s['l'][n], s['psi'][n]),
                      'desired': (s['l'][n] - s['e_l'][n], s['psi'][n] - s['e_psi'][n]),
                      'error': (s['e_l'][n], s['e_psi'][n]),
                      'sliding': (s['s_l'][n], s['s_psi'][n]),
                      'disturbance_estimate': (s['dhat_l'][n], s['dhat_psi'][n])}
            for topic in FORMATION_TOPICS:
                x, y = values[topic]
                yield (f'/{f}/formation/{topic}', vec_t, stamp,
                       cdr_vector(stamp, '', float(x), float(y)))
    yield (MIN_DISTANCE_TOPIC, FLOAT64_TYPE, n_steps * period_ns,
           cdr_float64(min_distance(run)))


def write_offline_bag(run_dir: Union[str, Path], scenario_path: Union[str, Path],
                      duration: Optional[float] = None, compression: str = 'zstd',
                      chunk_size: Optional[int] = None, controller: Optional[str] = None
                      ) -> Tuple[Scenario, Path, int]:
    """Write the offline run of a scenario file as a formation-run directory.

    ``run_dir`` gets ``scenario.yaml`` (the effective scenario, with ``duration`` and
    ``controller`` overrides if given, as formation-run writes it) and ``bag/`` (a
    rosbag2/MCAP bag of the messages of ``offline_messages``, in the recorder's layout).
    Returns (Scenario, bag path, message count).
    """
    from formation_control.bag import BagWriter, qos_profile, qos_profiles_yaml
    from formation_control.orchestration.run_setup import effective_scenario, scenario_file_text
    scenario, data, overrides = effective_scenario(scenario_path, duration=duration,
                                                   controller=controller)
    run_dir = Path(run_dir)
    bag = run_dir / 'bag'
    qos = qos_profiles_yaml([qos_profile(history='keep_last', depth=1000,
                                         reliability='reliable', durability='volatile')])
    count = 0
    options = {'chunk_size': chunk_size} if chunk_size else {}
    with BagWriter(bag, compression=compression, **options) as writer:
        for topic, type_name in offline_topics(scenario).items():
            writer.add_topic(topic, type_name, qos)
        for topic, _, log_ns, data_bytes in offline_messages(scenario):
            writer.write(topic, data_bytes, log_ns, log_ns)
            count += 1
    (run_dir / 'scenario.yaml').write_text(
        scenario_file_text(scenario_path, data, overrides), encoding='utf-8')
    return scenario, bag, count
