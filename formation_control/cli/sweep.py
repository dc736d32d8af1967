"""formation-sweep: a grid or Monte-Carlo study over any scenario key, run offline.

    formation-sweep SCENARIO --vary KEY=A:B:N | --vary KEY=V1,V2,...  [--vary ...]
                    [--seeds N] [--duration S] [--workers N | --scheduler tcp://HOST:PORT]
                    [--group-by KEY,...] [--tol-l M] [--tol-psi RAD] [--out DIR] [--quiet]

KEY is a dotted path into the scenario file (``robots.robot2.initial.psi``,
``controllers.dit_smc.K``, ``duration``, ``slip``...), or ``controller``: every follower on that
law with its type's gains (formation-run's ``--controller``). ``A:B:N`` is N evenly spaced
values from A to B inclusive (A, B may be expressions of pi); ``V1,V2`` a list (each read as a
YAML scalar: numbers, true/false, names, or pi expressions where the key takes angles). The
cases are the Cartesian product of the --vary values, each run for ``--seeds N`` seeds
(the scenario's seed + 0..N−1: the parameter fluctuations Δ are drawn from it). Every case is
validated before any runs: a bad key or value is one line naming it, exit code 2.

Each case is the offline closed loop (formation_control.formation.closed_loop, the numbers of
``formation-run --offline`` and of a lockstep run). Cases run on a local process pool
(``--workers``, default: every core) or on an existing Dask distributed cluster
(``--scheduler``); either way the sweep process writes each result as
``DIR/cases/<hash>.json``, the hash naming the base scenario, the case's parameters, seed and
tolerances. A re-run skips every case whose file exists (resumable after Ctrl-C or a kill), and
``results.csv``/``summary.json`` are assembled from the files in case order, so they are the
same byte for byte whichever way and in whatever order the cases ran.

Per follower a case records every metric (formation_control.core.metrics), whether it braked, and

    settling (s): the last time |e_l| > tol_l or |e_ψ| > tol_ψ (None if outside at the end),
    converged: settling is not None and the follower never braked

(absolute bands, default 1 cm and 0.02 rad: a 2 % band of a small initial error would call
the steady ripple "not converged").

Outputs in DIR: ``results.csv`` (one row per case: case hash, the varied keys, seed, then per
follower ``<f>.converged``, ``<f>.settling``, ``<f>.braked`` and ``<f>.<metric>``, and
``min_distance``), ``summary.json`` (per group of ``--group-by`` keys, default every varied
key, and follower: the fraction converged and median, 5 % and 95 % quantiles of every metric),
and figures: ``roa_<follower>.png`` (region of attraction over the first two varied keys of
that follower's initial state: converged cells coloured by settling time, others crossed; one
panel per value of the other varied keys) and ``distributions_<follower>.png`` (each metric's
distribution per controller).

Exit codes: 0 done; 1 a case failed or the cluster is unreachable; 2 bad command line or
scenario; 130 interrupted (finished cases are kept).
"""

import argparse
import concurrent.futures
import copy
import csv
import hashlib
import io
import itertools
import json
import math
import multiprocessing
import os
from pathlib import Path
import signal
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, TextIO, Tuple, Union

import numpy as np
import yaml

from formation_control.core.metrics import METRIC_KEYS
from formation_control.formation.scenario import number, parse_scenario, ScenarioError

PROG = 'formation-sweep'
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
DEFAULT_OUT = os.path.join('out', 'sweeps')
CONTROLLER_KEY = 'controller'
INITIAL_PARTS = ('initial', 'pose')     # robots.<name>.<part>.<coordinate>: an initial state
FORMAT = 1                              # bump when a case file's content changes meaning


class UsageError(Exception):
    """A bad command line or scenario: the message is the one line to print."""


# --- the cases --------------------------------------------------------------------------------

def parse_vary(text: str) -> Tuple[str, List[Any]]:
    """Return (key, values) of one ``--vary KEY=A:B:N`` or ``--vary KEY=V1,V2`` argument."""
    key, sep, spec = text.partition('=')
    key = key.strip()
    if not sep or not key or not spec.strip():
        raise UsageError(f'--vary {text!r}: expected KEY=A:B:N or KEY=V1,V2,...')
    if any(not part for part in key.split('.')):
        raise UsageError(f'--vary {key}: empty part in the key path')
    if ':' in spec and ',' not in spec:
        parts = spec.split(':')
        if len(parts) != 3:
            raise UsageError(f'--vary {key}={spec}: a range is A:B:N (N values from A to B)')
        try:
            lo = number(parts[0].strip(), key, expression=True)
            hi = number(parts[1].strip(), key, expression=True)
        except ScenarioError as exc:
            raise UsageError(f'--vary {key}={spec}: {exc.reason}') from None
        try:
            count = int(parts[2])
        except ValueError:
            count = 0
        if count < 1 or str(count) != parts[2].strip():
            raise UsageError(f'--vary {key}={spec}: N must be a positive integer, got '
                             f'{parts[2]!r}')
        if count == 1:
            return key, [lo]
        return key, [float(v) for v in np.linspace(lo, hi, count)]
    values = []
    for item in spec.split(','):
        item = item.strip()
        if not item:
            raise UsageError(f'--vary {key}={spec}: empty value in the list')
        try:
            value = yaml.safe_load(item)
        except yaml.YAMLError:
            value = item
        if isinstance(value, (dict, list)) or value is None:
            raise UsageError(f'--vary {key}={spec}: {item!r} is not a single value')
        values.append(value)
    return key, values


def set_key(data: Dict[str, Any], key: str, value: Any) -> None:
    """Set the dotted ``key`` of scenario ``data`` (in place); ``controller``: every follower."""
    if key == CONTROLLER_KEY:
        for robot in (data.get('robots') or {}).values():
            if isinstance(robot, dict) and 'leader' in robot:
                robot['controller'] = value
                robot.pop('gains', None)   # as formation-run --controller: the type's gains
        return
    parts = key.split('.')
    node = data
    for i, part in enumerate(parts[:-1]):
        where = '.'.join(parts[:i + 1])
        if isinstance(node, list):
            node = _list_item(node, part, where)
            continue
        if not isinstance(node, dict):
            raise UsageError(f'--vary {key}: {".".join(parts[:i]) or "the scenario"} is not a '
                             'mapping')
        if node.get(part) is None:
            node[part] = {}
        node = node[part]
    if isinstance(node, list):
        node[_list_index(node, parts[-1], key)] = value
    elif isinstance(node, dict):
        node[parts[-1]] = value
    else:
        raise UsageError(f'--vary {key}: {".".join(parts[:-1])} is not a mapping')


def _list_index(node, part, where):
    if not part.isdigit() or int(part) >= len(node):
        raise UsageError(f'--vary {where}: no item {part} in a list of {len(node)}')
    return int(part)


def _list_item(node, part, where):
    return node[_list_index(node, part, where)]


class Case:
    """One run of the sweep: its parameters (key → value, in --vary order) and seed."""

    def __init__(self, index: int, params: Dict[str, Any], seed: Optional[int],
                 data: Dict[str, Any], digest: str) -> None:
        self.index = index
        self.params = params
        self.seed = seed
        self.data = data          # the case's scenario data (plain YAML types)
        self.digest = digest

    def label(self) -> str:
        """Return the case's parameters and seed as ``key=value`` text."""
        return ' '.join(f'{k}={v}' for k, v in list(self.params.items()) + [('seed', self.seed)])


def _canonical(value):
    return json.dumps(value, sort_keys=True, separators=(',', ':'), default=str)


def build_cases(base: Dict[str, Any], varies: Sequence[Tuple[str, List[Any]]],
                seeds: Optional[int], tolerances: Tuple[float, float]) -> List['Case']:
    """Return the list of Cases; raise UsageError naming the --vary key of a bad case."""
    keys = [k for k, _ in varies]
    if len(set(keys)) != len(keys):
        raise UsageError(f'--vary {next(k for k in keys if keys.count(k) > 1)}: given twice')
    if seeds is not None and 'seed' in keys:
        raise UsageError('--vary seed and --seeds: give one of them')
    base_seed = int(base.get('seed', 0) or 0)
    seed_list = [base_seed + k for k in range(seeds)] if seeds else [None]
    base_digest = _canonical(base)
    cases = []
    checked = set()
    for combo in itertools.product(*[values for _, values in varies]):
        params = dict(zip(keys, combo))
        for seed in seed_list:
            data = copy.deepcopy(base)
            for key, value in params.items():
                set_key(data, key, value)
            if seed is not None:
                data['seed'] = seed
            _check_case(data, params, checked)
            digest = hashlib.sha256(_canonical(
                {'format': FORMAT, 'base': base_digest, 'params': sorted(params.items()),
                 'seed': seed, 'tolerances': tolerances}).encode('utf-8')).hexdigest()[:20]
            cases.append(Case(len(cases), params, data.get('seed', base_seed), data, digest))
    return cases


def _check_case(data, params, checked):
    """Validate one case's scenario once per distinct data; UsageError names the key."""
    text = _canonical({k: v for k, v in data.items() if k != 'seed'})
    if text in checked:
        return
    try:
        parse_scenario(copy.deepcopy(data))
    except ScenarioError as exc:
        blamed = [k for k in params if k == exc.key or k.startswith(f'{exc.key}.')
                  or (exc.key or '').startswith(f'{k}.') or exc.key == k]
        if not blamed and exc.key and exc.key.startswith('robots.') and \
                exc.key.endswith('.controller') and CONTROLLER_KEY in params:
            blamed = [CONTROLLER_KEY]
        where = ', '.join(f'--vary {k}={params[k]}' for k in blamed) or \
            'with ' + ', '.join(f'{k}={v}' for k, v in params.items())
        raise UsageError(f'{where}: {exc}') from None
    checked.add(text)


# --- one case (runs in a worker process or on a Dask worker) -----------------------------------

def last_outside(t: np.ndarray, e_l: np.ndarray, e_psi: np.ndarray, tol_l: float,
                 tol_psi: float) -> Optional[float]:
    """Return the last time either error is outside its band, None if outside at the end."""
    outside = (np.abs(e_l) > tol_l) | (np.abs(e_psi) > tol_psi) | ~np.isfinite(e_l) \
        | ~np.isfinite(e_psi)
    if outside[-1]:
        return None
    idx = np.flatnonzero(outside)
    return float(t[idx[-1]]) if len(idx) else float(t[0])


def run_case(data: Dict[str, Any], tolerances: Tuple[float, float]) -> Dict[str, Any]:
    """Run one case's scenario offline; return its result dict (plain JSON types)."""
    from formation_control.formation.closed_loop import min_distance, simulate
    scenario = parse_scenario(copy.deepcopy(data))
    start = time.perf_counter()
    run = simulate(scenario)
    wall = time.perf_counter() - start
    followers = {}
    metrics = run.metrics()
    for name, f in run.followers.items():
        braked = bool(np.any(f['braking']))
        settling = last_outside(run.t, f['e_l'], f['e_psi'], *tolerances)
        followers[name] = {'converged': settling is not None and not braked,
                           'settling': settling, 'braked': braked,
                           'saturation_count': int(f['saturation_count']),
                           'controller': scenario.robots[name].controller,
                           'metrics': metrics[name]}
    dist = min_distance(run)
    return {'followers': followers, 'min_distance': dist if math.isfinite(dist) else None,
            'wall_time': wall}


def _run_case_args(args):
    return run_case(*args)


# --- running ------------------------------------------------------------------------------------

class ProgressBar:
    """A one-line progress bar on stderr (a line per 10 % when stderr is not a terminal)."""

    def __init__(self, total: int, skipped: int, quiet: bool, stream: TextIO = sys.stderr
                 ) -> None:
        self.total, self.done, self.skipped = total, skipped, skipped
        self.quiet, self.stream = quiet, stream
        self.tty = stream.isatty()
        self.start = time.monotonic()
        self._last_decile = -1
        self.show()

    def step(self) -> None:
        """Count one more finished case and redraw."""
        self.done += 1
        self.show()

    def show(self) -> None:
        """Draw the bar."""
        if self.quiet or not self.total:
            return
        frac = self.done / self.total
        decile = int(frac * 10)
        if not self.tty and decile == self._last_decile and self.done != self.total:
            return
        self._last_decile = decile
        width = 30
        fill = int(round(frac * width))
        elapsed = time.monotonic() - self.start
        ran = self.done - self.skipped
        eta = ''
        if 0 < ran < self.total - self.skipped:
            eta = f', {elapsed / ran * (self.total - self.done):.0f} s left'
        line = (f'[{"#" * fill}{"." * (width - fill)}] {self.done}/{self.total} cases '
                f'({self.skipped} done before){eta}')
        self.stream.write(('\r' + line) if self.tty else line + '\n')
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if not self.quiet and self.tty and self.total:
            self.stream.write('\n')
            self.stream.flush()


def case_path(out: Path, case: 'Case') -> Path:
    """Return the result file of ``case`` under ``out``."""
    return Path(out) / 'cases' / f'{case.digest}.json'


def write_case(out: Path, case: 'Case', result: Dict[str, Any]) -> None:
    """Write a case's result file atomically (a killed sweep never leaves half a file)."""
    path = case_path(out, case)
    record = {'case': case.digest, 'params': case.params, 'seed': case.seed}
    record.update(result)
    tmp = path.with_suffix(f'.tmp{os.getpid()}')
    tmp.write_text(json.dumps(_json_safe(record), indent=1) + '\n', encoding='utf-8')
    os.replace(tmp, path)


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _ignore_sigint():
    """Leave Ctrl-C to the sweep process (a terminal signals the whole process group)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_local(todo: Sequence['Case'], out: Path, tolerances: Tuple[float, float],
              workers: int, bar: 'ProgressBar') -> None:
    """Run ``todo`` cases on a local process pool (in this process for one worker)."""
    if workers == 1:
        for case in todo:
            write_case(out, case, run_case(case.data, tolerances))
            bar.step()
        return
    context = multiprocessing.get_context('spawn')
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                                initializer=_ignore_sigint) as pool:
        futures = {pool.submit(run_case, case.data, tolerances): case for case in todo}
        try:
            for future in concurrent.futures.as_completed(futures):
                write_case(out, futures[future], future.result())
                bar.step()
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def run_dask(todo: Sequence['Case'], out: Path, tolerances: Tuple[float, float],
             address: str, bar: 'ProgressBar') -> None:
    """Run ``todo`` cases on the Dask distributed cluster at ``address``."""
    from dask.distributed import as_completed, Client
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError) as exc:
        raise RuntimeError(f'--scheduler {address}: cannot connect ({exc})') from None
    try:
        futures = client.map(run_case, [case.data for case in todo],
                             [tolerances] * len(todo), key=[f'case-{c.digest}' for c in todo],
                             pure=False)
        cases = {f.key: case for f, case in zip(futures, todo)}
        for future in as_completed(futures):
            write_case(out, cases[future.key], future.result())
            bar.step()
    finally:
        client.close()


# --- results ------------------------------------------------------------------------------------

def load_results(out: Path, cases: Sequence['Case']) -> List[Optional[Dict[str, Any]]]:
    """Return the result records of ``cases`` in case order (None where a file is missing)."""
    records = []
    for case in cases:
        path = case_path(out, case)
        records.append(json.loads(path.read_text(encoding='utf-8')) if path.exists() else None)
    return records


def _cell(value):
    if value is None:
        return ''
    if isinstance(value, float):
        return repr(value)
    return str(value)


def results_csv(cases: Sequence['Case'], records: Sequence[Optional[Dict[str, Any]]],
                keys: Sequence[str]) -> str:
    """Return results.csv's text: one row per case (see the module docstring)."""
    followers = list(records[0]['followers']) if records else []
    header = ['case'] + keys + ['seed']
    for f in followers:
        header += [f'{f}.converged', f'{f}.settling', f'{f}.braked', f'{f}.controller'] + \
            [f'{f}.{m}' for m in METRIC_KEYS]
    header.append('min_distance')
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator='\n')
    writer.writerow(header)
    for case, rec in zip(cases, records):
        row = [case.digest] + [_cell(case.params[k]) for k in keys] + [case.seed]
        for f in followers:
            fr = rec['followers'][f]
            row += [fr['converged'], _cell(fr['settling']), fr['braked'], fr['controller']]
            row += [_cell(fr['metrics'][m]) for m in METRIC_KEYS]
        row.append(_cell(rec['min_distance']))
        writer.writerow(row)
    return buf.getvalue()


def _stats(values):
    vals = [v for v in values if v is not None]
    if not vals:
        return {'n': 0, 'median': None, 'p5': None, 'p95': None}
    arr = np.asarray(vals, dtype=float)
    return {'n': len(vals), 'median': float(np.median(arr)),
            'p5': float(np.percentile(arr, 5)), 'p95': float(np.percentile(arr, 95))}


def summary(cases: Sequence['Case'], records: Sequence[Optional[Dict[str, Any]]],
            group_keys: Sequence[str]) -> Dict[str, Any]:
    """Return summary.json's content: per group and follower, fraction converged and stats."""
    groups = {}
    for case, rec in zip(cases, records):
        gid = tuple((k, case.params[k]) for k in group_keys)
        groups.setdefault(gid, []).append(rec)
    out = []
    for gid, recs in groups.items():
        entry = {'params': dict(gid), 'cases': len(recs), 'followers': {}}
        for f in recs[0]['followers']:
            frs = [r['followers'][f] for r in recs]
            stats = {m: _stats([fr['metrics'][m] for fr in frs]) for m in METRIC_KEYS}
            stats['settling'] = _stats([fr['settling'] for fr in frs])
            entry['followers'][f] = {
                'fraction_converged': sum(fr['converged'] for fr in frs) / len(frs),
                'metrics': stats}
        out.append(entry)
    return {'group_by': group_keys, 'groups': out}


def initial_keys(keys: Sequence[str], follower: str) -> List[str]:
    """Return the varied keys that set ``follower``'s initial state, in --vary order."""
    return [k for k in keys if k.split('.')[:2] == ['robots', follower]
            and len(k.split('.')) == 4 and k.split('.')[2] in INITIAL_PARTS]


def _numeric(values):
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def roa_figure(path: Path, cases: Sequence['Case'], records: Sequence[Optional[Dict[str, Any]]],
               keys: Sequence[str], follower: str) -> bool:
    """Write the region-of-attraction map of ``follower``; return False if not applicable."""
    ini = [k for k in initial_keys(keys, follower)
           if _numeric([c.params[k] for c in cases])]
    if len(ini) < 2:
        return False
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    kx, ky = ini[:2]
    others = [k for k in keys if k not in (kx, ky)]
    panels = {}
    for case, rec in zip(cases, records):
        pid = tuple((k, case.params[k]) for k in others)
        panels.setdefault(pid, []).append((case, rec['followers'][follower]))
    n = len(panels)
    cols = min(n, 3)
    rows = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows), squeeze=False,
                             layout='constrained')
    settle = [fr['settling'] for items in panels.values() for _, fr in items
              if fr['converged']]
    vmax = max(settle) if settle else 1.0
    for ax, (pid, items) in zip(axes.flat, panels.items()):
        cells = {}
        for case, fr in items:      # over seeds: converged if all converged, median settling
            cells.setdefault((case.params[kx], case.params[ky]), []).append(fr)
        xs, ys, cs, bx, by = [], [], [], [], []
        for (x, y), frs in cells.items():
            if all(fr['converged'] for fr in frs):
                xs.append(x)
                ys.append(y)
                cs.append(float(np.median([fr['settling'] for fr in frs])))
            else:
                bx.append(x)
                by.append(y)
        sc = ax.scatter(xs, ys, c=cs, cmap='viridis', vmin=0.0, vmax=vmax, marker='s', s=60)
        ax.scatter(bx, by, c='red', marker='x', s=40, label='not converged')
        ax.set_xlabel(kx.split('.', 2)[2])
        ax.set_ylabel(ky.split('.', 2)[2])
        ax.set_title(', '.join(f'{k}={v}' for k, v in pid) or follower, fontsize=9)
        if bx:
            ax.legend(loc='upper right', fontsize=7)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.colorbar(sc, ax=axes.ravel().tolist(), label='settling time (s)')
    fig.suptitle(f'{follower}: region of attraction')
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def distributions_figure(path: Path, records: Sequence[Optional[Dict[str, Any]]],
                         follower: str) -> None:
    """Write each metric's distribution per controller for ``follower``."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    by_ctrl = {}
    for rec in records:
        fr = rec['followers'][follower]
        by_ctrl.setdefault(fr['controller'], []).append(fr)
    names = ['settling'] + list(METRIC_KEYS)
    cols = 4
    rows = int(math.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    ctrls = list(by_ctrl)
    for ax, name in zip(axes.flat, names):
        data, labels = [], []
        for ctrl in ctrls:
            vals = [fr['settling'] if name == 'settling' else fr['metrics'][name]
                    for fr in by_ctrl[ctrl]]
            vals = [v for v in vals if v is not None and math.isfinite(v)]
            if vals:
                data.append(vals)
                labels.append(ctrl)
        if data:
            ax.boxplot(data, whis=(5, 95), showfliers=True)
            ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha='right',
                          fontsize=7)
        ax.set_title(name, fontsize=9)
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    fig.suptitle(f'{follower}: metric distributions per controller (whiskers 5-95 %)')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def assemble(out: Union[str, Path], cases: Sequence['Case'],
             records: Sequence[Optional[Dict[str, Any]]], keys: Sequence[str],
             group_keys: Sequence[str], figures: bool = True,
             study: Optional[Dict[str, Any]] = None) -> List[str]:
    """Write results.csv, summary.json and the figures from the case records.

    Args:
        out: the sweep's directory.
        cases, records: the cases and their result records (load_results), in case order.
        keys: the varied keys (the CSV's columns, the region-of-attraction axes).
        group_keys: the keys summary.json groups the cases by.
        figures: also write the PNG figures.
        study: what was swept (scenario, --vary values, seeds, tolerances); heads
            summary.json.

    Returns:
        The names of the figures written, relative to ``out``.
    """
    out = Path(out)
    (out / 'results.csv').write_text(results_csv(cases, records, keys), encoding='utf-8')
    content = dict(study or {})
    content.update(summary(cases, records, group_keys))
    (out / 'summary.json').write_text(json.dumps(_json_safe(content), indent=1) + '\n',
                                      encoding='utf-8')
    written = []
    if figures and records:
        for f in records[0]['followers']:
            if roa_figure(out / f'roa_{f}.png', cases, records, keys, f):
                written.append(f'roa_{f}.png')
            distributions_figure(out / f'distributions_{f}.png', records, f)
            written.append(f'distributions_{f}.png')
    return written


# --- command line ---------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of formation-sweep."""
    p = argparse.ArgumentParser(
        prog=PROG, description='Run a grid or Monte-Carlo sweep of a scenario offline, on '
        'local cores or a Dask cluster; write results.csv, summary.json and figures.')
    p.add_argument('scenario', help='scenario file (YAML)')
    p.add_argument('--vary', action='append', default=[], metavar='KEY=SPEC',
                   help='a scenario key and its values: A:B:N (N values from A to B) or '
                        'V1,V2,...; KEY "controller" puts every follower on that law')
    p.add_argument('--seeds', type=_positive_int, metavar='N',
                   help="N seeds per parameter combination (the scenario's seed + 0..N-1)")
    p.add_argument('--duration', type=_positive_float, metavar='S',
                   help="run length of every case (default: the scenario's)")
    p.add_argument('--workers', type=_positive_int, metavar='N',
                   help='local worker processes (default: every core)')
    p.add_argument('--scheduler', metavar='tcp://HOST:PORT',
                   help='run on this Dask distributed scheduler instead of local workers')
    p.add_argument('--group-by', metavar='KEY,...',
                   help='varied keys that make the groups of summary.json (default: all)')
    p.add_argument('--tol-l', type=_positive_float, default=0.01, metavar='M',
                   help='|e_l| band of "converged" (default 0.01 m)')
    p.add_argument('--tol-psi', type=_positive_float, default=0.02, metavar='RAD',
                   help='|e_psi| band of "converged" (default 0.02 rad)')
    p.add_argument('--out', metavar='DIR',
                   help=f'output directory (default: {DEFAULT_OUT}/<scenario name>)')
    p.add_argument('--no-figures', action='store_true', help='skip the PNG figures')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    return p


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be a positive integer, got {text!r}')
    return value


def _positive_float(text):
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'must be a positive number, got {text!r}')
    return value


def prepare(args: argparse.Namespace
            ) -> Tuple[Dict[str, Any], List[Tuple[str, List[Any]]], List['Case'], List[str]]:
    """Return (base data, varied (key, values), cases, group keys); UsageError if bad."""
    from formation_control.formation.scenario import load_scenario
    try:
        load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    with open(args.scenario, encoding='utf-8') as stream:
        base = yaml.safe_load(stream)
    if args.duration is not None:
        base['duration'] = args.duration
    if not args.vary and not args.seeds:
        raise UsageError('nothing to sweep: give --vary KEY=SPEC and/or --seeds N')
    if args.scheduler is not None and args.workers is not None:
        raise UsageError('--workers and --scheduler: give one of them')
    if args.scheduler is not None and not args.scheduler.startswith(('tcp://', 'tls://',
                                                                     'inproc://')):
        raise UsageError(f'--scheduler {args.scheduler!r}: expected tcp://HOST:PORT')
    varies = [parse_vary(text) for text in args.vary]
    keys = [k for k, _ in varies]
    group_keys = keys
    if args.group_by:
        group_keys = [k.strip() for k in args.group_by.split(',') if k.strip()]
        for k in group_keys:
            if k not in keys:
                raise UsageError(f'--group-by {k}: not a --vary key')
    cases = build_cases(base, varies, args.seeds, [args.tol_l, args.tol_psi])
    return base, varies, cases, group_keys


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of formation-sweep; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        base, varies, cases, group_keys = prepare(args)
    except UsageError as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    keys = [k for k, _ in varies]
    out = Path(args.out or os.path.join(DEFAULT_OUT, str(base.get('name', 'sweep'))))
    try:
        (out / 'cases').mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f'{PROG}: error: --out {out}: {exc.strerror}', file=sys.stderr)
        return EXIT_USAGE
    todo = [c for c in cases if not case_path(out, c).exists()]
    done_before = len(cases) - len(todo)
    where = (f'Dask scheduler {args.scheduler}' if args.scheduler else
             f'{args.workers or os.cpu_count() or 1} local workers')
    if not args.quiet:
        print(f'{PROG}: {len(cases)} cases, {done_before} done before, {len(todo)} to run '
              f'on {where}; results in {out}', file=sys.stderr)
    bar = ProgressBar(len(cases), done_before, args.quiet)
    tolerances = [args.tol_l, args.tol_psi]
    try:
        if todo:
            if args.scheduler:
                run_dask(todo, out, tolerances, args.scheduler, bar)
            else:
                run_local(todo, out, tolerances,
                          min(args.workers or os.cpu_count() or 1, len(todo)), bar)
    except KeyboardInterrupt:
        bar.close()
        left = sum(1 for c in cases if not case_path(out, c).exists())
        print(f'{PROG}: interrupted: {len(cases) - left} of {len(cases)} cases done; run '
              'again to finish the rest', file=sys.stderr)
        return EXIT_INTERRUPTED
    except RuntimeError as exc:
        bar.close()
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return EXIT_FAILED
    except Exception as exc:  # noqa: BLE001 - a case that raised: one line, not a traceback
        bar.close()
        print(f'{PROG}: error: a case failed: {type(exc).__name__}: {exc}', file=sys.stderr)
        return EXIT_FAILED
    bar.close()
    records = load_results(out, cases)
    study = {'scenario': str(args.scenario), 'duration': base.get('duration'),
             'vary': {k: v for k, v in varies}, 'seeds': args.seeds,
             'tolerances': {'l': args.tol_l, 'psi': args.tol_psi}, 'cases': len(cases)}
    figures = assemble(out, cases, records, keys, group_keys, not args.no_figures, study)
    if not args.quiet:
        print(f'{PROG}: wrote {out / "results.csv"}, {out / "summary.json"}'
              + (', ' + ', '.join(figures) if figures else ''), file=sys.stderr)
    return EXIT_OK


if __name__ == '__main__':
    sys.exit(main())
