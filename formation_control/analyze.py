"""formation-analyze: information, metrics, figures, CSV and HTML reports of recorded runs.

Sub-commands (each also a function of this module)::

    formation-analyze info BAG [--json FILE]
    formation-analyze metrics BAG [--scenario FILE] [--json FILE] [--require KEY<VALUE ...]
    formation-analyze plot BAG --out DIR            (and: plot --compare BAG BAG ... --out DIR)
    formation-analyze export BAG --csv DIR
    formation-analyze report BAG [BAG ...] --out FILE.html
    formation-analyze bench [--scenario FILE] [--durations S S ...]

A BAG is a rosbag2 directory (metadata.yaml + .mcap), a directory of .mcap files or one bare
.mcap file; the run's scenario.yaml next to the bag (a formation-run directory) is used when
found. ``info`` shows what ``ros2 bag info`` shows (files, size, storage, duration, start
and end, compression, per topic its type, count, rate and serialization format). ``metrics``
gives per follower the offline table (formation_control.metrics, through
formation_control.run_analysis), the loop timing (control period from the command stamps,
odometry-to-command latency from the recorder's log times, missed lockstep steps), the
minimum inter-robot distance and the saturation counts. ``--require KEY<VALUE`` (also
``<=``, ``>``, ``>=``, ``==``) checks a metric: KEY is ``<robot>.<metric>`` (e.g.
``robot2.settling_time_2pct``), ``run.<metric>`` (``run.min_distance``) or a dotted path of the
JSON. ``plot`` draws the paper's figures (formation_control.plotting) from the bag.

Exit codes: 0 success; 1 a ``--require`` threshold is not met (or an output cannot be
written); 2 bad usage (bad arguments, no bag there, an unknown metric key); 3 the bag is
damaged or holds messages that cannot be read: what could be read is analysed, what could
not is listed on stderr (never a traceback).
"""

import argparse
import base64
import csv
import html
import io
import json
import math
import operator
import os
from pathlib import Path
import re
import statistics
import struct
import sys
import tempfile
import time

import numpy as np
import yaml

from formation_control import run_analysis
from formation_control.bag import BagError, open_bag
from formation_control.metrics import format_metric, METRIC_KEYS

PROG = 'formation-analyze'
NS_PER_S = 1_000_000_000


class UsageError(Exception):
    """Bad command-line usage or input: one line on stderr, exit code 2."""


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------

def load(bag, scenario=None):
    """Return the ``run_analysis.RunData`` of ``bag`` (see run_analysis.load_run).

    Raises UsageError when there is no readable bag there or the scenario is invalid.
    """
    from formation_control.scenario import ScenarioError
    try:
        return run_analysis.load_run(bag, scenario)
    except BagError as exc:
        raise UsageError(str(exc)) from None
    except ScenarioError as exc:
        raise UsageError(f'scenario: {exc}') from None
    except OSError as exc:
        raise UsageError(f"cannot read '{bag}': {exc}") from None


def _as_run(bag_or_run, scenario=None):
    if isinstance(bag_or_run, run_analysis.RunData):
        return bag_or_run
    return load(bag_or_run, scenario)


# --------------------------------------------------------------------------------------------
# info
# --------------------------------------------------------------------------------------------

def _chunk_compressions(reader):
    """Return {compression: chunk count} of the bag's MCAP chunks ('' = none)."""
    found = {}
    for mcap in getattr(reader, '_files', []):
        for block in getattr(mcap, 'blocks', []):
            if block.messages or not block.length:
                continue
            try:
                head = mcap._read_at(block.offset + 9 + 28, 4)
                (size,) = struct.unpack('<I', head)
                name = mcap._read_at(block.offset + 9 + 32, size).decode('utf-8', 'replace')
            except (struct.error, OSError, ValueError):
                name = 'unknown'
            found[name] = found.get(name, 0) + 1
    return found


def info(bag):
    """Return what ``ros2 bag info`` shows about ``bag``, as a dict.

    Keys: path, files [{path, size}], size (bytes), storage, profile, ros_distro,
    start_ns, end_ns, duration_s, messages, compression {chunks: {name: count}, file_format,
    file_mode}, topics [{name, type, count, rate_hz, serialization_format, qos}], metadata
    (True when metadata.yaml was read), problems (what could not be read).
    """
    try:
        reader = open_bag(bag)
    except BagError as exc:
        raise UsageError(str(exc)) from None
    with reader:
        topics = reader.topics()
        meta = reader.metadata or {}
        files = [{'path': str(p), 'size': p.stat().st_size} for p in reader.files]
        size = sum(f['size'] for f in files)
        meta_path = reader.path / 'metadata.yaml'
        if reader.path.is_dir() and meta_path.is_file():
            size += meta_path.stat().st_size
        start, end = reader.start_time_ns, reader.end_time_ns
        duration = (end - start) / 1e9 if start is not None else 0.0
        entries = []
        for t in sorted(topics, key=lambda t: t.name):
            tm = reader.topic_metadata(t.name)
            entries.append({
                'name': t.name, 'type': t.type, 'count': t.count,
                'rate_hz': (t.count / duration) if duration > 0 else None,
                'serialization_format': tm['serialization_format'],
                'qos': tm['offered_qos_profiles']})
        out = {
            'path': str(reader.path), 'files': files, 'size': size, 'storage': 'mcap',
            'profile': reader.profile, 'ros_distro': meta.get('ros_distro'),
            'start_ns': start, 'end_ns': end, 'duration_s': duration,
            'messages': sum(t.count for t in topics),
            'compression': {'chunks': _chunk_compressions(reader),
                            'file_format': meta.get('compression_format') or '',
                            'file_mode': meta.get('compression_mode') or ''},
            'topics': entries, 'metadata': reader.metadata is not None,
            'problems': run_analysis.bag_problems(reader)}
    return out


def _size_text(size):
    for unit, scale in (('GiB', 1 << 30), ('MiB', 1 << 20), ('KiB', 1 << 10)):
        if size >= scale:
            return f'{size / scale:.1f} {unit}'
    return f'{size} B'


def _time_text(ns):
    if ns is None:
        return '—'
    if ns > 10 ** 17:      # an epoch time stamp (system time), not simulated time
        text = time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(ns // NS_PER_S))
        return f'{text}.{ns % NS_PER_S:09d} ({ns / 1e9:.9f})'
    return f'{ns / 1e9:.9f} s (simulated time)'


def format_info(data):
    """Return the info dict as text laid out like ``ros2 bag info``."""
    chunks = data['compression']['chunks']
    comp = ', '.join(f'{name or "none"} ({n} chunk{"s" if n != 1 else ""})'
                     for name, n in sorted(chunks.items())) or 'no chunks'
    lines = [
        f"Files:             {', '.join(Path(f['path']).name for f in data['files'])}",
        f"Bag size:          {_size_text(data['size'])}",
        f"Storage id:        {data['storage']} (profile '{data['profile']}')",
        f"ROS Distro:        {data['ros_distro'] or 'unknown (no metadata.yaml)'}",
        f"Duration:          {data['duration_s']:.9f}s",
        f"Start:             {_time_text(data['start_ns'])}",
        f"End:               {_time_text(data['end_ns'])}",
        f"Messages:          {data['messages']}",
        f"Compression:       chunks: {comp}; rosbag2 file compression: "
        f"{data['compression']['file_format'] or 'none'}",
    ]
    width = max([len(t['name']) for t in data['topics']] + [1])
    type_width = max([len(t['type']) for t in data['topics']] + [1])
    for i, t in enumerate(data['topics']):
        rate = f"{t['rate_hz']:8.2f} Hz" if t['rate_hz'] is not None else '       — Hz'
        head = 'Topic information: ' if i == 0 else ' ' * 19
        lines.append(f"{head}Topic: {t['name']:<{width}} | Type: {t['type']:<{type_width}} | "
                     f"Count: {t['count']:>7} | Rate: {rate} | "
                     f"Serialization Format: {t['serialization_format']}")
    return '\n'.join(lines)


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------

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


def compute_metrics(run):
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


def metrics(bag, scenario=None):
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
    """
    return compute_metrics(_as_run(bag, scenario))


def json_ready(value):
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


def _ms(value):
    return '—' if value is None else f'{value * 1e3:.2f} ms'


def format_metrics(data):
    """Return the metrics dict as text: the offline table, then timing, saturation, distance."""
    lines = [run_analysis.format_table(data['metrics'])] if data['metrics'] else \
        ['no follower data']
    for name, r in data['robots'].items():
        parts = [f"{name} ({r['role']})"]
        if r.get('commands'):
            parts.append(f"control period p50 {_ms(r['control_period_p50'])}, p99 "
                         f"{_ms(r['control_period_p99'])}, max {_ms(r['control_period_max'])}")
            if r.get('latency_p50') is not None:
                parts.append(f"odom→command latency p50 {_ms(r['latency_p50'])}, p99 "
                             f"{_ms(r['latency_p99'])}, max {_ms(r['latency_max'])}")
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


def parse_requirement(text):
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


def lookup(data, key):
    """Return the value of a metric key: a dotted JSON path, ``<robot>.<k>`` or ``run.<k>``.

    Raises KeyError (with the known keys) when the key names nothing.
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


def metric_keys(data):
    """Return the keys ``lookup`` accepts in short form (<robot>.<metric>, run.<metric>)."""
    keys = [f'{r}.{k}' for r, entry in data['robots'].items() for k, v in entry.items()
            if not isinstance(v, (dict, list, str))]
    keys += [f'run.{k}' for k, v in data['run'].items() if not isinstance(v, dict)]
    return keys


def check_requirements(data, requirements):
    """Return [(text, value, passed)] for ``requirements`` (texts or (key, op, value)).

    A value that is None (never settled, no data) or NaN fails. Raises UsageError for a
    malformed requirement or an unknown key.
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


# --------------------------------------------------------------------------------------------
# plot: the run in the shape of closed_loop.Run, for formation_control.plotting
# --------------------------------------------------------------------------------------------

class RunView:
    """A recorded run with the data shapes of ``closed_loop.Run`` (see plotting's docstring).

    ``t`` are the control stamps of the first follower (of the leader's commands when there is
    no follower); ``states`` hold N+1 rows (x, y, θ, ẋ, ẏ, ω in the world frame) from the
    odometry at t_n and one period after t_{N−1}; ``commands`` (a, β) and the followers'
    series are at the same stamps: exactly the recorded samples where the stamps match (always
    in lockstep), interpolated (odometry) or held (commands) elsewhere.
    """

    def __init__(self, run, label=None):
        self.run = run
        self.label = label
        self.scenario = run.scenario
        followers = [f for f, s in run.followers.items() if len(s) > 1]
        if followers:
            stamps = run.followers[followers[0]].stamps_ns
        else:
            leader_cmds = [c for c in run.commands.values() if len(c) > 1]
            if not leader_cmds:
                raise UsageError(f"'{run.bag_path}' holds no control stamps to plot")
            stamps = leader_cmds[0].stamps_ns
        period = int(np.median(np.diff(stamps)))
        grid = np.append(stamps, stamps[-1] + period)
        self.stamps_ns = stamps
        self.t = (stamps - run.origin_ns) / 1e9
        self.states = {}
        self.commands = {}
        for r, odom in run.robots.items():
            if len(odom) < 2:
                continue
            self.states[r] = self._states(odom, grid)
            cmd = run.commands.get(r)
            if cmd is not None and len(cmd):
                self.commands[r] = np.column_stack([_held(cmd.stamps_ns, cmd.fields[k], stamps)
                                                    for k in ('a', 'beta')])
        self.followers = {}
        for f in followers:
            s = run.followers[f]
            series = {k: _exact_or_interp(s.stamps_ns, v, stamps) for k, v in s.fields.items()}
            ed = run.disturbance_error.get(f)
            series['has_observer'] = ed is not None
            nan = np.full(len(stamps), np.nan)
            series['ed_l'] = _exact_or_interp(s.stamps_ns, ed[0], stamps) if ed else nan
            series['ed_psi'] = _exact_or_interp(s.stamps_ns, ed[1], stamps) if ed else nan
            self.followers[f] = series
            self.commands[f] = np.column_stack([series['a'], series['beta']])

    @staticmethod
    def _states(odom, grid):
        theta = np.unwrap(odom.theta)
        cols = {k: _exact_or_interp(odom.stamps_ns, v, grid)
                for k, v in (('x', odom.x), ('y', odom.y), ('theta', theta), ('v', odom.v),
                             ('v_lat', odom.v_lat), ('omega', odom.omega))}
        c, s = np.cos(cols['theta']), np.sin(cols['theta'])
        xdot = cols['v'] * c - cols['v_lat'] * s
        ydot = cols['v'] * s + cols['v_lat'] * c
        return np.column_stack([cols['x'], cols['y'], cols['theta'], xdot, ydot,
                                cols['omega']])


def _exact_or_interp(src_stamps, values, stamps):
    """Values at ``stamps``: exact where a sample has that stamp, linear in between."""
    values = np.asarray(values, dtype=float)
    if not len(src_stamps):
        return np.full(len(stamps), np.nan)
    idx = np.minimum(np.searchsorted(src_stamps, stamps), len(src_stamps) - 1)
    ok = src_stamps[idx] == stamps
    if ok.all():
        return values[idx].copy()
    out = np.interp(stamps.astype(float), src_stamps.astype(float), values)
    out[ok] = values[idx[ok]]
    return out


def _held(src_stamps, values, stamps):
    """Values at ``stamps``: the latest sample at or before each (zero-order hold)."""
    values = np.asarray(values, dtype=float)
    idx, ok = run_analysis.index_at(src_stamps, stamps, exact=False)
    out = np.full(len(stamps), np.nan)
    out[ok] = values[idx[ok]]
    return out


def _controller_of(run):
    sc = run.scenario
    if sc is None:
        return None
    kinds = {sc.robots[f].controller for f in sc.followers}
    return kinds.pop() if len(kinds) == 1 else None


def run_labels(runs, labels=None):
    """Return a unique label per run: the followers' controller, else the bag's name.

    Several runs of one controller are labelled with their run directory's name too
    (``<scenario>-<mode>-<date>-<time>``), not ``#2``.
    """
    if labels:
        if len(labels) != len(runs):
            raise UsageError(f'--labels: {len(labels)} labels for {len(runs)} bags')
        if len(set(labels)) != len(labels):
            raise UsageError('--labels must be different from each other')
        return list(labels)
    out = []
    ctrls = [_controller_of(run) for run in runs]
    for run, ctrl in zip(runs, ctrls):
        base = ctrl or _bag_name(run.bag_path)
        if ctrl and ctrls.count(ctrl) > 1:
            # runs of one law: tell them apart by their run (scenario-mode-date-time)
            base = f'{ctrl} · {_bag_name(run.bag_path)}'
        label, n = base, 2
        while label in out:
            label = f'{base} #{n}'
            n += 1
        out.append(label)
    return out


def _bag_name(path):
    path = Path(path)
    if path.name == 'bag' and path.parent.name:
        return path.parent.name
    return path.stem if path.suffix == '.mcap' else path.name


def _gain_levels(run, follower):
    sc = run.scenario
    if sc is None:
        return None
    from formation_control.controllers import CONTROLLERS
    try:
        spec = sc.robots[follower]
        return CONTROLLERS[spec.controller].validate(sc.gains_for(follower))['K']
    except (KeyError, ValueError, TypeError):
        return None


def figure_specs(view, label):
    """Return [(file name, function or plotting's function name, args, kwargs)] of a run."""
    name = _bag_name(view.run.bag_path)
    tag = f'{name}, {view.run.mode}'
    from formation_control.plotting import controller_label
    ctrl = controller_label(label)
    specs = [('fig3_trajectories.png', 'trajectory_figure', (view,),
              {'title': f'Trajectories ({tag}); triangles: poses every 2 s, circles: start'})]
    if not view.followers:
        return specs
    runs = {label: view}
    specs.append(('fig4_formation.png', 'formation_figure', (runs,),
                  {'title': f'Formation outputs l and ψ against desired ({ctrl}; {tag})'}))
    for i, f in enumerate(view.followers):
        prefix = f'fig{5 + i}' if i < 2 else 'fig_extra'
        specs.append((f'{prefix}_inputs_{f}.png', 'inputs_figure', (runs, f),
                      {'title': f'Inputs a and β of {f} ({ctrl}; {tag})'}))
    specs.append(('fig7_sliding.png', 'sliding_figure', (view,),
                  {'title': f'Sliding variables ({ctrl}; {tag})'}))
    observed = [f for f, s in view.followers.items() if s['has_observer']]
    if observed:
        gains = {f: g for f in observed if (g := _gain_levels(view.run, f)) is not None}
        specs.append(('fig8_ndob_error.png', 'ndob_error_figure', (view,),
                      {'gain_levels': gains or None,
                       'title': f'NDOB estimation error e_d = d − d̂ ({ctrl}; {tag})'}))
        specs.append(('fig9_disturbance.png', disturbance_figure, (view,),
                      {'title': f'Lumped disturbance d (grey) and its NDOB estimate d̂ (red) '
                                f'({ctrl}; {tag})'}))
    return specs


def disturbance_figure(view, title='', window=None):
    """Draw the lumped disturbance d = d̂ + e_d and its NDOB estimate d̂ of each follower.

    One row per follower, per channel (l: m/s², ψ: rad/s²) the whole run and a window
    (default 0.5 s at two thirds of the run): d drawn light, d̂ dark, so the panels show how
    closely the observer tracks the disturbance (e_d = d − d̂ is ``ndob_error_figure``).
    """
    from formation_control.plotting import finish, new_figure
    followers = [f for f, s in view.followers.items() if s['has_observer']]
    fig = new_figure(16.0, 2.6 * len(followers) + 0.8)
    t = np.asarray(view.t)
    if window is None:
        start = round(2.0 * float(t[-1]) / 3.0, 1)
        window = (start, start + min(0.5, float(t[-1]) / 10.0))
    win = (t >= window[0]) & (t <= window[1])
    units = {'l': 'm/s²', 'psi': 'rad/s²'}
    for r, f in enumerate(followers):
        ser = view.followers[f]
        for ch, (key, symbol) in enumerate((('l', 'l'), ('psi', 'ψ'))):
            dhat = np.asarray(ser[f'dhat_{key}'], dtype=float)
            d = dhat + np.asarray(ser[f'ed_{key}'], dtype=float)
            ax_full = fig.add_subplot(len(followers), 4, 4 * r + 2 * ch + 1)
            ax_win = fig.add_subplot(len(followers), 4, 4 * r + 2 * ch + 2)
            ax_full.plot(t, d, color='tab:gray', lw=0.4, alpha=0.6, label=f'd_{symbol}')
            ax_full.plot(t, dhat, color='tab:red', lw=0.8, label=f'd̂_{symbol}')
            ax_full.axvspan(window[0], window[1], color='0.85', zorder=0)
            ax_win.plot(t[win], d[win], color='tab:gray', lw=0.8, marker='.', ms=2.5,
                        label=f'd_{symbol}')
            ax_win.plot(t[win], dhat[win], color='tab:red', lw=1.0, marker='.', ms=2.5,
                        label=f'd̂_{symbol}')
            ax_win.set_xlim(*window)
            ax_full.set_title(f'{f}: {symbol} channel, whole run', fontsize=10)
            ax_win.set_title(f'{f}: {symbol} channel, {window[0]:g}–{window[1]:g} s',
                             fontsize=10)
            for ax in (ax_full, ax_win):
                ax.grid(True, alpha=0.3)
                ax.set_xlabel('t (s)')
                ax.set_ylabel(f'd_{symbol} ({units[key]})', fontsize=9)
                ax.legend(fontsize=8, loc='upper right')
    fig.suptitle(title or 'Lumped disturbance and its NDOB estimate')
    return finish(fig)


def compare_specs(views):
    """Return the figure specs overlaying several runs ({label: RunView}): Figs. 4–6."""
    followers = None
    for view in views.values():
        names = [f for f in view.followers]
        followers = names if followers is None else [f for f in followers if f in names]
    if not followers:
        raise UsageError('the bags compared have no follower in common')
    runs = {label: _Restricted(view, followers) for label, view in views.items()}
    what = ', '.join(views)
    specs = [('compare_formation.png', 'formation_figure', (runs,),
              {'title': f'Formation outputs l and ψ: {what}'})]
    for f in followers:
        specs.append((f'compare_inputs_{f}.png', 'inputs_figure', (runs, f),
                      {'title': f'Inputs a and β of {f}: {what}'}))
    return specs


class _Restricted:
    """A RunView showing only some of its followers (the ones every compared run has)."""

    def __init__(self, view, followers):
        self.t, self.states, self.commands = view.t, view.states, view.commands
        self.followers = {f: view.followers[f] for f in followers}


def render(specs, out_dir=None):
    """Draw the figure specs; write PNGs into ``out_dir`` or return {name: PNG bytes}."""
    from formation_control import plotting
    out = {}
    for name, func, args, kwargs in specs:
        fig = (func if callable(func) else getattr(plotting, func))(*args, **kwargs)
        if out_dir is not None:
            out[name] = plotting.save(fig, Path(out_dir) / name)
        else:
            buffer = io.BytesIO()
            fig.savefig(buffer, format='png')
            out[name] = buffer.getvalue()
    return out


def plot(bags, out_dir, compare=(), labels=None, scenario=None):
    """Write the figures of one bag, or the comparison of several, into ``out_dir``.

    ``bags``: one bag (path or RunData) or a list; with ``compare`` (more bags) or more than
    one bag, the comparison figures (l and ψ, inputs; one colour per run or controller) are
    written, else the single run's figures (trajectories, l/ψ against desired, inputs,
    sliding variables, NDOB error). Returns the written paths.
    """
    if isinstance(bags, (str, Path, run_analysis.RunData)):
        bags = [bags]
    bags = list(bags) + list(compare)
    if not bags:
        raise UsageError('no bag to plot')
    runs = [_as_run(b, scenario if len(bags) == 1 else None) for b in bags]
    names = run_labels(runs, labels)
    views = {name: RunView(run, name) for name, run in zip(names, runs)}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if len(views) == 1:
        name, view = next(iter(views.items()))
        specs = figure_specs(view, name)
    else:
        specs = compare_specs(views)
    return list(render(specs, out_dir).values())


# --------------------------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------------------------

ROBOT_COLUMNS = ('t', 'stamp_ns', 'log_ns', 'x', 'y', 'theta', 'qz', 'qw', 'v', 'v_lat',
                 'omega', 'a', 'beta')
FOLLOWER_COLUMNS = ('t', 'stamp_ns', 'log_ns', 'l', 'psi', 'l_d', 'psi_d', 'e_l', 'e_psi',
                    's_l', 's_psi', 'dhat_l', 'dhat_psi', 'ed_l', 'ed_psi', 'a', 'beta')


def _cell(value):
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return repr(float(value)) if math.isfinite(value) else 'nan'


def export_csv(bag, out_dir, scenario=None):
    """Write ``robot_<name>.csv`` and ``follower_<name>.csv`` into ``out_dir``; return paths.

    Robot files: one row per odometry stamp with the pose, twist and the robot's command at
    that stamp (NaN where it has none). Follower files: one row per control stamp with l, ψ,
    their desired values, errors, sliding variables, d̂, the NDOB error d − d̂ and the
    command. Floats are written with repr (they read back exactly).
    """
    run = _as_run(bag, scenario)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for r, odom in run.robots.items():
        cmd = run.commands.get(r)
        aligned = {}
        for k in ('a', 'beta'):
            src = cmd.fields[k] if cmd is not None else np.zeros(0)
            stamps = cmd.stamps_ns if cmd is not None else np.zeros(0, dtype=np.int64)
            aligned[k] = run_analysis.align(stamps, src.reshape(-1, 1), odom.stamps_ns)[:, 0]
        cols = [odom.t, odom.stamps_ns, odom.log_ns] + \
            [odom.fields[k] for k in ROBOT_COLUMNS[3:11]] + [aligned['a'], aligned['beta']]
        written.append(_write_csv(out_dir / f'robot_{r}.csv', ROBOT_COLUMNS, cols))
    for f, s in run.followers.items():
        ed = run.disturbance_error.get(f)
        nan = np.full(len(s), np.nan)
        fields = dict(s.fields, ed_l=ed[0] if ed else nan, ed_psi=ed[1] if ed else nan)
        cols = [s.t, s.stamps_ns, s.log_ns] + [fields[k] for k in FOLLOWER_COLUMNS[3:]]
        written.append(_write_csv(out_dir / f'follower_{f}.csv', FOLLOWER_COLUMNS, cols))
    return written


def _write_csv(path, header, columns):
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        writer = csv.writer(stream)
        writer.writerow(header)
        lists = [c.tolist() for c in columns]
        for row in zip(*lists):
            writer.writerow([_cell(v) for v in row])
    return path


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------

_CSS = """
body { font-family: sans-serif; margin: 2em; max-width: 1500px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #eee; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0 1.5em; }
.problem { color: #a00; }
"""


def _html_table(header, rows):
    out = ['<table>', '<tr>' + ''.join(f'<th>{html.escape(str(h))}</th>' for h in header)
           + '</tr>']
    for row in rows:
        out.append('<tr>' + ''.join(f'<td>{html.escape(str(c))}</td>' for c in row) + '</tr>')
    out.append('</table>')
    return '\n'.join(out)


def _metrics_rows(columns):
    """Rows of the offline table for [(column name, metrics dict or None)]."""
    rows = []
    for label, key, scale, none in run_analysis.COLUMNS:
        rows.append([label] + [format_metric(m[key], scale, none) if m else 'no data'
                               for _, m in columns])
    return rows


def _timing_rows(data):
    rows = []
    for name, r in data['robots'].items():
        sat = ('—' if r.get('saturated_steps') is None else
               f"{r['saturated_steps']} (a {r['saturated_a']}, β {r['saturated_beta']})")
        rows.append([name, r['role'], r.get('commands', 0), _ms(r.get('control_period_p50')),
                     _ms(r.get('control_period_p99')), _ms(r.get('control_period_max')),
                     _ms(r.get('latency_p50')), _ms(r.get('latency_p99')),
                     _ms(r.get('latency_max')), sat if r['role'] == 'follower' else ''])
    return rows


def _img(name, png):
    data = base64.b64encode(png).decode('ascii')
    return f'<img alt="{html.escape(name)}" src="data:image/png;base64,{data}">'


def report(bags, out_file, labels=None, scenario=None):
    """Write one self-contained HTML page (figures embedded as base64 PNG); return its path.

    Per bag: what it holds, the metrics table, loop timing and saturation, the minimum
    distance, any problem, and its figures; with several bags also a side-by-side table and
    the comparison figures.
    """
    if isinstance(bags, (str, Path, run_analysis.RunData)):
        bags = [bags]
    runs = [_as_run(b, scenario if len(bags) == 1 else None) for b in bags]
    names = run_labels(runs, labels)
    views = {name: RunView(run, name) for name, run in zip(names, runs)}
    data = {name: compute_metrics(run) for name, run in zip(names, runs)}
    parts = ['<!DOCTYPE html>', '<html><head><meta charset="utf-8">',
             f'<title>{PROG} report</title>', f'<style>{_CSS}</style></head><body>',
             f'<h1>Formation run report</h1><p>{len(runs)} run(s), written by {PROG} on '
             f'{html.escape(time.strftime("%Y-%m-%d %H:%M:%S"))}.</p>']
    if len(runs) > 1:
        columns = [(f'{name}: {f}', m) for name, d in data.items()
                   for f, m in d['metrics'].items()]
        parts.append('<h2>Comparison</h2>')
        parts.append(_html_table(['metric'] + [c for c, _ in columns], _metrics_rows(columns)))
        for fig_name, png in render(compare_specs(views)).items():
            parts.append(_img(fig_name, png))
    from formation_control.run_verdict import is_unsafe_line
    for name, run in zip(names, runs):
        d = data[name]
        parts.append(f'<h2>{html.escape(name)}</h2>')
        parts.append(f"<p>Bag <code>{html.escape(str(run.bag_path))}</code>; scenario "
                     f"{html.escape(str(d['scenario']))}; mode {html.escape(str(d['mode']))}; "
                     f"{d['messages']} messages; {d['duration'] or 0:.2f} s of control "
                     'samples.</p>')
        for problem in d['problems']:
            what = 'unsafe run' if is_unsafe_line(problem) else 'not analysed'
            parts.append(f'<p class="problem">{what}: {html.escape(problem)}</p>')
        parts.append(_html_table(['metric'] + list(d['metrics']),
                                 _metrics_rows(list(d['metrics'].items()))))
        parts.append(_html_table(
            ['robot', 'role', 'commands', 'period p50', 'period p99', 'period max',
             'latency p50', 'latency p99', 'latency max', 'saturated steps'],
            _timing_rows(d)))
        r = d['run']
        text = []
        if r['min_distance'] is not None:
            text.append(f"minimum inter-robot distance {r['min_distance']:.4f} m")
        if d['mode'] == 'lockstep':
            text.append(f"missed lockstep steps {r['missed_steps']}")
        parts.append(f"<p>{html.escape('; '.join(text))}</p>")
        for fig_name, png in render(figure_specs(views[name], name)).items():
            parts.append(_img(fig_name, png))
    parts.append('</body></html>')
    out_file = Path(out_file)
    if out_file.parent:
        out_file.parent.mkdir(parents=True, exist_ok=True)
    out_file.write_text('\n'.join(parts) + '\n', encoding='utf-8')
    return out_file


# --------------------------------------------------------------------------------------------
# Bags of offline runs (benchmark, tests, examples)
# --------------------------------------------------------------------------------------------

_ENCAPSULATION = b'\x00\x01\x00\x00'   # plain CDR, little endian


def _pad(buf, align):
    return buf + b'\0' * (-(len(buf) - 4) & (align - 1))


def _header(stamp_ns, frame):
    sec, nsec = divmod(stamp_ns, NS_PER_S)
    text = frame.encode('utf-8') + b'\0'
    return _ENCAPSULATION + struct.pack('<iII', sec, nsec, len(text)) + text


def cdr_odometry(stamp_ns, frame, child, fields):
    """Return the CDR bytes of a nav_msgs/Odometry with (x, y, q_z, q_w, v, v_lat, ω)."""
    x, y, qz, qw, v, v_lat, w = fields
    text = child.encode('utf-8') + b'\0'
    buf = _pad(_header(stamp_ns, frame), 4) + struct.pack('<I', len(text)) + text
    return _pad(buf, 8) + struct.pack('<3d4d36d3d3d36d', x, y, 0.0, 0.0, 0.0, qz, qw,
                                      *([0.0] * 36), v, v_lat, 0.0, 0.0, 0.0, w, *([0.0] * 36))


def cdr_accel(stamp_ns, frame, a, beta):
    """Return the CDR bytes of a geometry_msgs/AccelStamped (linear.x = a, angular.z = β)."""
    return _pad(_header(stamp_ns, frame), 8) + struct.pack('<6d', a, 0.0, 0.0, 0.0, 0.0, beta)


def cdr_vector(stamp_ns, frame, x, y, z=0.0):
    """Return the CDR bytes of a geometry_msgs/Vector3Stamped."""
    return _pad(_header(stamp_ns, frame), 8) + struct.pack('<3d', x, y, z)


def cdr_clock(stamp_ns):
    """Return the CDR bytes of a rosgraph_msgs/Clock."""
    return _ENCAPSULATION + struct.pack('<iI', *divmod(stamp_ns, NS_PER_S))


def cdr_float64(value):
    """Return the CDR bytes of a std_msgs/Float64."""
    return _ENCAPSULATION + struct.pack('<d', value)


def offline_topics(scenario):
    """Return {topic: type} of the bag an orchestrated run of ``scenario`` records."""
    topics = {'/clock': run_analysis.CLOCK_TYPE,
              run_analysis.MIN_DISTANCE_TOPIC: run_analysis.FLOAT64_TYPE}
    for name, spec in scenario.robots.items():
        topics[f'/{name}/odom'] = run_analysis.ODOM_TYPE
        topics[f'/{name}/cmd_accel'] = run_analysis.ACCEL_TYPE
        if spec.leader is not None:
            for t in run_analysis.FORMATION_TOPICS:
                topics[f'/{name}/formation/{t}'] = run_analysis.VECTOR_TYPE
    return topics


def offline_messages(scenario):
    """Yield (topic, type, log_time_ns, CDR bytes) of the offline run of ``scenario``.

    The messages and their order are those of a lockstep run (closed_loop.simulate computes
    the same numbers bit for bit): per step n, /clock = t_n, every robot's odometry at t_n,
    the commands and the followers' formation topics, all logged at t_n; then the final
    /clock and odometry at t_N and the minimum distance.
    """
    from formation_control.closed_loop import min_distance, simulate
    from sim_nodes.unicycle import odom_fields
    run = simulate(scenario)
    period_ns = scenario.period_ns
    names = list(scenario.robots)
    frame = scenario.world_frame
    odom_t, accel_t, vec_t = (run_analysis.ODOM_TYPE, run_analysis.ACCEL_TYPE,
                              run_analysis.VECTOR_TYPE)
    n_steps = len(run.t)
    for n in range(n_steps + 1):
        stamp = n * period_ns
        yield '/clock', run_analysis.CLOCK_TYPE, stamp, cdr_clock(stamp)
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
            for topic in run_analysis.FORMATION_TOPICS:
                x, y = values[topic]
                yield (f'/{f}/formation/{topic}', vec_t, stamp,
                       cdr_vector(stamp, '', float(x), float(y)))
    yield (run_analysis.MIN_DISTANCE_TOPIC, run_analysis.FLOAT64_TYPE, n_steps * period_ns,
           cdr_float64(min_distance(run)))


def write_offline_bag(run_dir, scenario_path, duration=None, compression='zstd',
                      chunk_size=None, controller=None):
    """Write the offline run of a scenario file as a formation-run directory.

    ``run_dir`` gets ``scenario.yaml`` (the effective scenario, with ``duration`` and
    ``controller`` overrides if given, as formation-run writes it) and ``bag/`` (a
    rosbag2/MCAP bag of the messages of ``offline_messages``, in the recorder's layout).
    Returns (Scenario, bag path, message count).
    """
    from formation_control.bag import BagWriter, qos_profile, qos_profiles_yaml
    from formation_control.orchestrator import effective_scenario, scenario_file_text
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


# --------------------------------------------------------------------------------------------
# Benchmark: throughput against rosbags' AnyReader, memory against the bag's length
# --------------------------------------------------------------------------------------------

def anyreader_pass(bag):
    """Read and deserialise every message of ``bag`` with rosbags' AnyReader; return count."""
    from rosbags.highlevel import AnyReader
    count = 0
    with AnyReader([Path(bag)]) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            count += 1
    return count


def _best_seconds(fn, repeat):
    """Return the median wall time of ``repeat`` calls of ``fn``."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def throughput(bag, count, repeat=3):
    """Return (messages/s of ``metrics``, messages/s of AnyReader) on the same bag.

    ``metrics`` reads the whole bag (decoding the topics the series use), builds the series,
    the NDOB error and every metric; AnyReader reads and deserialises every message. Both are
    warmed up once, then timed alternately (medians of ``repeat``).
    """
    metrics(bag)
    anyreader_pass(bag)
    ours, theirs = [], []
    for _ in range(repeat):
        ours.append(_best_seconds(lambda: metrics(bag), 1))
        theirs.append(_best_seconds(lambda: anyreader_pass(bag), 1))
    return count / statistics.median(ours), count / statistics.median(theirs)


def memory_of_load(bag):
    """Return (tracemalloc peak of ``load_run`` + metrics in bytes, bytes of its output arrays).

    The peak counts every Python allocation made while reading, decoding and computing; the
    output is ``RunData.nbytes()`` (every series array). Streaming means peak − output does
    not grow with the bag's length.
    """
    import tracemalloc
    metrics(bag)           # imports and caches outside the measurement
    tracemalloc.start()
    try:
        run = run_analysis.load_run(bag)
        compute_metrics(run)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak, run.nbytes()


_RSS_CHILD = """
import ctypes, gc, resource, sys
from formation_control import analyze, run_analysis


def rss():
    with open('/proc/self/status') as status:
        return next(int(line.split()[1]) for line in status if line.startswith('VmRSS'))


base = rss()
run = run_analysis.load_run(sys.argv[1])
analyze.compute_metrics(run)
gc.collect()
ctypes.CDLL(None).malloc_trim(0)   # return the allocator's free memory to the system
print(base, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, rss(), run.nbytes())
"""


def child_rss(bag):
    """Return the RSS of a fresh process analysing ``bag``, in bytes (Linux, glibc).

    (RSS after the imports, peak RSS, RSS once the analysis is done and the allocator's free
    memory is returned with malloc_trim, output bytes): live memory is the last RSS minus the
    first; the peak also holds what glibc keeps of freed blocks.
    """
    import subprocess
    out = subprocess.run([sys.executable, '-c', _RSS_CHILD, str(bag)], check=True,
                         capture_output=True, text=True, timeout=600).stdout
    base, peak, trimmed, output = (int(v) for v in out.split()[-4:])
    return base * 1024, peak * 1024, trimmed * 1024, output


def bench(scenario_path, durations=(30.0, 120.0), repeat=3):
    """Measure throughput and memory on offline bags of the scenario; return result dicts.

    One dict per duration: duration, messages, bag bytes, msg/s of ``metrics`` and of
    AnyReader, tracemalloc peak, output bytes and peak − output, and the RSS of a fresh
    process analysing the bag (see :func:`child_rss`).
    """
    results = []
    with tempfile.TemporaryDirectory(prefix='formation-analyze-bench-') as tmp:
        for duration in durations:
            _, bag, count = write_offline_bag(Path(tmp) / f'run{duration:g}', scenario_path,
                                              duration=duration)
            ours, theirs = throughput(bag, count, repeat)
            peak, output = memory_of_load(bag)
            results.append({
                'duration_s': duration, 'messages': count,
                'bag_bytes': sum(f.stat().st_size for f in bag.iterdir()),
                'metrics_msg_per_s': ours, 'anyreader_msg_per_s': theirs,
                'tracemalloc_peak': peak, 'output_bytes': output,
                'peak_minus_output': peak - output})
            base, rss_peak, rss_live, _ = child_rss(bag)
            results[-1].update(rss_after_imports=base, rss_peak=rss_peak,
                               rss_live_minus_imports=rss_live - base)
    return results


def format_bench(results):
    """Return the bench results as a plain text table (MiB = 2^20 bytes)."""
    mib = 1 << 20
    lines = ['bag (s)  messages  bag MiB  metrics msg/s  AnyReader msg/s  ratio  '
             'tracemalloc peak  output  peak-output  RSS peak  RSS live-imports']
    for r in results:
        lines.append(
            f"{r['duration_s']:>7g}  {r['messages']:>8}  {r['bag_bytes'] / mib:>7.2f}  "
            f"{r['metrics_msg_per_s']:>13,.0f}  {r['anyreader_msg_per_s']:>15,.0f}  "
            f"{r['metrics_msg_per_s'] / r['anyreader_msg_per_s']:>5.2f}  "
            f"{r['tracemalloc_peak'] / mib:>16.2f}  {r['output_bytes'] / mib:>6.2f}  "
            f"{r['peak_minus_output'] / mib:>11.2f}  {r['rss_peak'] / mib:>8.1f}  "
            f"{r['rss_live_minus_imports'] / mib:>16.1f}")
    return '\n'.join(lines)


def bench_rows(scenario_path, steps=None, repeat=3):
    """Return the formation-bench row: metrics throughput against AnyReader on one bag.

    The bag is the offline run of the scenario (``steps`` control periods, default its
    duration) in the recorder's layout, with its scenario.yaml beside it as in a run
    directory; see :func:`throughput`.
    """
    from formation_control.bench import row
    from formation_control.scenario import load_scenario
    duration = None if steps is None else steps * load_scenario(scenario_path).control_period
    with tempfile.TemporaryDirectory(prefix='formation-analyze-bench-') as tmp:
        scenario, bag, count = write_offline_bag(tmp, scenario_path, duration=duration)
        ours, theirs = throughput(bag, count, repeat)
    return [row(f'analysis: formation-analyze metrics, {scenario.name} bag ({count} messages)',
                ours, 'msg/s', 'rosbags AnyReader reading + deserialising the same bag',
                theirs, target='≥ 0.5× the baseline')]


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

def build_parser():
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
    from formation_control.run_verdict import is_unsafe_line
    for line in lines:
        # an unsafe run (run_verdict) is analysed; what it says is that the run was unsafe
        what = 'unsafe run' if is_unsafe_line(line) else 'not analysed'
        print(f'{PROG}: {what}: {line}', file=stream)


def _run_problems(runs):
    problems = []
    for run in runs:
        prefix = f'{_bag_name(run.bag_path)}: ' if len(runs) > 1 else ''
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
    from formation_control.bench import default_scenario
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


def main(argv=None):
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
