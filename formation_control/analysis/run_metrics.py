"""A recorded run's metrics (formation-analyze metrics) and the ``--require`` checks on them.

Per follower the offline table (formation_control.core.metrics, through
formation_control.analysis.runs), the loop timing (control period from the command stamps,
odometry-to-command latency from the recorder's log times, missed lockstep steps), the minimum
inter-robot distance and the saturation counts. ``--require KEY<VALUE`` (also ``<=``, ``>``,
``>=``, ``==``) checks a metric: KEY is ``<robot>.<metric>`` (e.g.
``robot2.settling_time_2pct``), ``run.<metric>`` (``run.min_distance``) or a dotted path of the
JSON.
"""

import json
import math
import operator
import re
from typing import Any, Dict, Iterable, List, Optional, Tuple

import numpy as np
import yaml

from formation_control.analysis.loading import as_run, BagLike, ScenarioLike, UsageError
from formation_control.analysis.runs import format_table, RunData
from formation_control.core.metrics import format_metric, METRIC_KEYS

__all__ = ['check_requirements', 'compute_metrics', 'format_metrics', 'json_ready', 'lookup',
           'metric_keys', 'metrics', 'ms_text', 'parse_requirement']


def _percentiles(values):
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if not len(values):
        return None, None, None
    p50, p99 = np.percentile(values, [50, 99])
    return float(p50), float(p99), float(np.max(values))


def _limits(run, follower):
    """Return (a_max, beta_max, source) of a follower: scenario, else its params file."""
    sc = run.scenario
    if sc is not None and follower in sc.robots:
        return (*sc.robots[follower].limits, 'scenario')
    params = run.bag_path.parent / 'params' / f'{follower}_follower_controller.yaml'
    if params.is_file():
        try:
            data = yaml.safe_load(params.read_text(encoding='utf-8'))
            values = next(iter(data.values()))['ros__parameters']
            return (float(values.get('a_max', math.inf)),
                    float(values.get('beta_max', math.inf)), str(params))
        except (yaml.YAMLError, AttributeError, KeyError, StopIteration, TypeError,
                ValueError):
            pass
    return None, None, None


def _logged_missed_steps(run):
    """Return missed_steps of the run's metrics.json (the simulator's log), or None."""
    path = run.bag_path.parent / 'metrics.json'
    if not path.is_file():
        return None
    try:
        value = json.loads(path.read_text(encoding='utf-8')).get('missed_steps')
    except (ValueError, OSError, AttributeError):
        return None
    return value if isinstance(value, int) else None


def _timing(run, robot):
    """Control period (s, from unique command stamps) and latency (s, log time − stamp)."""
    cmd = run.commands.get(robot)
    out = {'commands': len(cmd) if cmd is not None else 0}
    periods = np.diff(cmd.stamps_ns) / 1e9 if cmd is not None and len(cmd) > 1 else []
    out['control_period_p50'], out['control_period_p99'], out['control_period_max'] = \
        _percentiles(periods)
    if run.mode == 'realtime' and cmd is not None and len(cmd):
        latency = (cmd.log_ns - cmd.stamps_ns) / 1e9
    else:
        latency = []     # lockstep: log times are simulated time, not receipt times
    out['latency_p50'], out['latency_p99'], out['latency_max'] = _percentiles(latency)
    return out


def _saturation(run, follower):
    s = run.followers[follower]
    a_max, beta_max, source = _limits(run, follower)
    out = {'a_max': a_max, 'beta_max': beta_max, 'limits_from': source,
           'saturated_a': None, 'saturated_beta': None, 'saturated_steps': None}
    if a_max is None:
        return out
    with np.errstate(invalid='ignore'):
        at_a = np.abs(s.a) >= a_max
        at_b = np.abs(s.beta) >= beta_max
    out.update(saturated_a=int(np.sum(at_a)), saturated_beta=int(np.sum(at_b)),
               saturated_steps=int(np.sum(at_a | at_b)))
    return out


def _lockstep_steps(run):
    """Return (missed steps, missing steps) of a lockstep run, or (None, None).

    A missed step (a step timeout of the simulator) re-publishes every robot's odometry of
    that step: the bag holds its stamp twice. A missing step has no odometry in the bag.
    """
    if run.mode != 'lockstep':
        return None, None
    missed = max([run.duplicates.get(f'/{r}/odom', 0) for r in run.robots] + [0])
    missing = None
    sc = run.scenario
    if sc is not None and run.robots:
        missing = max(0, max(sc.steps + 1 - len(s) for s in run.robots.values()))
    return missed, missing


def compute_metrics(run: RunData) -> Dict[str, Any]:
    """Return the metrics dict of a loaded run (see :func:`metrics`)."""
    table = run.metrics()
    robots = {}
    for r in run.robots:
        entry = {'role': 'follower' if r in run.followers else 'leader'}
        if r in run.followers:
            entry['leader'] = run.leaders_of.get(r)
            entry['samples'] = len(run.followers[r])
            entry.update(table.get(r) or {k: None for k in METRIC_KEYS})
            entry.update(_saturation(run, r))
            entry['saturation_messages'] = run.topic_counts.get(f'/{r}/formation/saturation')
        entry.update(_timing(run, r))
        robots[r] = entry
    for f in run.followers:           # followers without odometry in the bag
        if f not in robots:
            robots[f] = {'role': 'follower', 'samples': len(run.followers[f]),
                         **(table.get(f) or {k: None for k in METRIC_KEYS})}
    missed, missing = _lockstep_steps(run)
    followers = [robots[f] for f in run.followers if f in robots]

    def worst(key):
        values = [e.get(key) for e in followers if e.get(key) is not None]
        return max(values) if values else None

    times = [s.t[-1] for s in run.followers.values() if len(s)]
    run_entry = {
        'min_distance': run.min_distance(), 'min_distance_sim': run.min_distance_sim,
        'missed_steps': missed, 'missing_steps': missing,
        'missed_steps_logged': _logged_missed_steps(run),
        'duplicates': dict(run.duplicates),
        'control_period_p99': worst('control_period_p99'),
        'control_period_max': worst('control_period_max'),
        'latency_p99': worst('latency_p99'), 'latency_max': worst('latency_max'),
        'saturated_steps': worst('saturated_steps'),
    }
    return {
        'bag': str(run.bag_path), 'scenario': run.scenario.name if run.scenario else None,
        'mode': run.mode, 'duration': float(max(times)) if times else None,
        'messages': sum(run.topic_counts.values()),
        'metrics': table, 'robots': robots, 'run': run_entry,
        'problems': list(run.problems)}


def metrics(bag: BagLike, scenario: Optional[ScenarioLike] = None) -> Dict[str, Any]:
    """Return the metrics of ``bag`` (a path or a loaded RunData) as a JSON-ready dict.

    ``metrics``: {follower: offline metric dict}; ``robots``: per robot its role, for
    followers the metrics, ``samples``, saturation counts (``saturated_a``,
    ``saturated_beta``, ``saturated_steps``: commands at the configured ``a_max`` /
    ``beta_max``, from the scenario or the run's params file; None when unknown) and for every
    robot with commands ``control_period_p50/p99/max`` (s, between unique command stamps) and
    ``latency_p50/p99/max`` (s, recorder log time − command stamp = odometry stamp; realtime
    only); ``run``: ``min_distance`` (m, recorded odometry), ``min_distance_sim``,
    ``missed_steps`` (re-published odometry in a lockstep bag), ``missing_steps`` (steps
    without odometry), ``missed_steps_logged`` (the run's metrics.json) and the worst timing
    over the followers; ``problems`` (what could not be read).

    Args:
        bag: the bag or the loaded run.
        scenario: the run's scenario, or None (the run's scenario.yaml if found).
    """
    return compute_metrics(as_run(bag, scenario))


def json_ready(value: Any) -> Any:
    """Return ``value`` with non-finite floats replaced by None (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def ms_text(value: Optional[float]) -> str:
    """Return seconds as milliseconds text ('—' for None)."""
    return '—' if value is None else f'{value * 1e3:.2f} ms'


def format_metrics(data: Dict[str, Any]) -> str:
    """Return the metrics dict as text: the offline table, then timing, saturation, distance."""
    lines = [format_table(data['metrics'])] if data['metrics'] else \
        ['no follower data']
    for name, r in data['robots'].items():
        parts = [f"{name} ({r['role']})"]
        if r.get('commands'):
            parts.append(f"control period p50 {ms_text(r['control_period_p50'])}, p99 "
                         f"{ms_text(r['control_period_p99'])}, "
                         f"max {ms_text(r['control_period_max'])}")
            if r.get('latency_p50') is not None:
                parts.append(f"odom→command latency p50 {ms_text(r['latency_p50'])}, p99 "
                             f"{ms_text(r['latency_p99'])}, max {ms_text(r['latency_max'])}")
        if r['role'] == 'follower':
            if r.get('saturated_steps') is None:
                parts.append('saturation: limits unknown')
            else:
                lim = ', '.join(f'{k} {format_metric(r[k]) if math.isfinite(r[k]) else "inf"}'
                                for k in ('a_max', 'beta_max'))
                parts.append(f"saturated steps {r['saturated_steps']} (a {r['saturated_a']}, "
                             f"β {r['saturated_beta']}; {lim})")
        lines.append('; '.join(parts))
    run = data['run']
    if run['min_distance'] is not None:
        extra = (f" (simulator: {run['min_distance_sim']:.4f} m)"
                 if run['min_distance_sim'] is not None else '')
        lines.append(f"minimum inter-robot distance: {run['min_distance']:.4f} m{extra}")
    if data['mode'] == 'lockstep':
        logged = (f", simulator log: {run['missed_steps_logged']}"
                  if run['missed_steps_logged'] is not None else '')
        lines.append(f"missed lockstep steps: {run['missed_steps']} (re-sent odometry in the "
                     f"bag{logged}); steps without odometry: {run['missing_steps']}")
    return '\n'.join(lines)


_REQUIREMENT = re.compile(r'^\s*([A-Za-z0-9_./\-]+)\s*(<=|>=|==|<|>)\s*(\S+)\s*$')
_OPERATORS = {'<': operator.lt, '<=': operator.le, '>': operator.gt, '>=': operator.ge,
              '==': operator.eq}


def parse_requirement(text: str) -> Tuple[str, str, float]:
    """Parse ``KEY<VALUE`` (or <=, >, >=, ==) into (key, op, value); UsageError if malformed."""
    match = _REQUIREMENT.match(text)
    if not match:
        raise UsageError(f"--require '{text}': expected KEY<VALUE, KEY<=VALUE, KEY>VALUE, "
                         'KEY>=VALUE or KEY==VALUE')
    key, op, value = match.groups()
    try:
        number = float(value)
    except ValueError:
        raise UsageError(f"--require '{text}': '{value}' is not a number") from None
    return key, op, number


def lookup(data: Dict[str, Any], key: str) -> Any:
    """Return the value of a metric key: a dotted JSON path, ``<robot>.<k>`` or ``run.<k>``.

    Args:
        data: the metrics dict (:func:`metrics`).
        key: e.g. ``robot2.settling_time_2pct``, ``run.min_distance``.

    Raises:
        KeyError: the key names nothing (the message lists the known keys).
    """
    for path in (key, f'robots.{key}', f'run.{key}'):
        node = data
        for part in path.split('.'):
            if isinstance(node, dict) and part in node:
                node = node[part]
            else:
                break
        else:
            if isinstance(node, (dict, list)):
                continue
            return node
    raise KeyError(key)


def metric_keys(data: Dict[str, Any]) -> List[str]:
    """Return the keys ``lookup`` accepts in short form (<robot>.<metric>, run.<metric>)."""
    keys = [f'{r}.{k}' for r, entry in data['robots'].items() for k, v in entry.items()
            if not isinstance(v, (dict, list, str))]
    keys += [f'run.{k}' for k, v in data['run'].items() if not isinstance(v, dict)]
    return keys


def check_requirements(data: Dict[str, Any], requirements: Iterable
                       ) -> List[Tuple[str, Any, bool]]:
    """Return [(text, value, passed)] for ``requirements`` (texts or (key, op, value)).

    A value that is None (never settled, no data) or NaN fails.

    Args:
        data: the metrics dict (:func:`metrics`).
        requirements: ``KEY<OP>VALUE`` texts (``--require``) or (key, op, value) triples.

    Raises:
        UsageError: a malformed requirement or an unknown key.
    """
    results = []
    for req in requirements:
        key, op, limit = parse_requirement(req) if isinstance(req, str) else req
        text = req if isinstance(req, str) else f'{key}{op}{limit:g}'
        try:
            value = lookup(data, key)
        except KeyError:
            raise UsageError(f"--require '{text}': unknown key '{key}' (known: "
                             f"{', '.join(metric_keys(data))})") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            ok = False if value is None else None
            if ok is None:
                raise UsageError(f"--require '{text}': '{key}' is not a number")
        else:
            ok = math.isfinite(value) and _OPERATORS[op](value, limit)
        results.append((text, value, bool(ok)))
    return results
