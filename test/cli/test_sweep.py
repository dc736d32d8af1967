"""formation-sweep: the same results on local workers and on a Dask cluster, resumable, checked.

* A 24-case sweep (3 bearings × 2 distances × 2 laws × 2 seeds, 1 s each) on 2 local worker
  processes and on a Dask ``LocalCluster(n_workers=2, processes=True)`` started here gives
  byte-identical results.csv and summary.json; a case's row equals the offline loop run on a
  scenario written by hand; summary.json's statistics equal numpy's on the CSV's column.
* A sweep killed (SIGKILL, and SIGINT) after a few cases and run again runs only the missing
  cases: the finished files are untouched and the rerun says how many it skipped.
* Bad --vary keys or values: one line naming them, exit code 2.
"""

import copy
import csv
import io
import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from formation_control.cli import sweep
from formation_control.formation.closed_loop import simulate
from formation_control.formation.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'
DURATION = '1.0'
VARY = ['--vary', 'robots.robot2.initial.psi=-3.1:3.1:3', '--vary',
        'robots.robot2.initial.l=0.3,0.9', '--vary', 'controller=dit_smc_ndob,super_twisting']
CASES = 3 * 2 * 2 * 2
SEEDS = ['--seeds', '2']


def sweep_args(out, *extra, quiet=True):
    return [str(PAPER), *VARY, *SEEDS, '--duration', DURATION, '--out', str(out), *extra] + (
        ['--quiet'] if quiet else [])


def rows(path):
    return list(csv.DictReader(io.StringIO(Path(path).read_text(encoding='utf-8'))))


@pytest.fixture(scope='module')
def local_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp('local') / 'sweep'
    assert sweep.main(sweep_args(out, '--workers', '2')) == 0
    return out


def test_results_have_one_row_per_case_with_every_metric(local_sweep):
    table = rows(local_sweep / 'results.csv')
    assert len(table) == CASES
    assert len({r['case'] for r in table}) == len(table)
    assert {r['seed'] for r in table} == {'2018', '2019'}
    assert {r['controller'] for r in table} == {'dit_smc_ndob', 'super_twisting'}
    for key in ('robot2.converged', 'robot2.settling_time_2pct', 'robot3.ndob_error_rms',
                'robot3.tv_beta', 'min_distance'):
        assert key in table[0]
    assert len(list((local_sweep / 'cases').glob('*.json'))) == len(table)
    for name in ('roa_robot2.png', 'distributions_robot2.png', 'distributions_robot3.png'):
        assert (local_sweep / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n', name


def test_a_row_equals_the_offline_loop_on_a_hand_written_scenario(local_sweep):
    row = next(r for r in rows(local_sweep / 'results.csv')
               if r['controller'] == 'super_twisting' and r['seed'] == '2019'
               and float(r['robots.robot2.initial.psi']) == -3.1
               and float(r['robots.robot2.initial.l']) == 0.9)
    data = yaml.safe_load(PAPER.read_text(encoding='utf-8'))
    data.update(duration=float(DURATION), seed=2019)
    for name in ('robot2', 'robot3'):
        data['robots'][name]['controller'] = 'super_twisting'
    data['robots']['robot2']['initial'].update(psi=-3.1, l=0.9)
    metrics = simulate(parse_scenario(copy.deepcopy(data))).metrics()
    for f, m in metrics.items():
        for key, value in m.items():
            cell = row[f'{f}.{key}']
            assert (cell == '') if value is None else (float(cell) == value), (f, key)


def test_summary_statistics_are_numpys_on_the_csv(local_sweep):
    table = rows(local_sweep / 'results.csv')
    data = json.loads((local_sweep / 'summary.json').read_text())
    keys = ['robots.robot2.initial.psi', 'robots.robot2.initial.l', 'controller']
    assert data['group_by'] == keys
    assert data['cases'] == CASES and data['seeds'] == 2
    assert data['vary']['robots.robot2.initial.l'] == [0.3, 0.9]
    assert len(data['groups']) == CASES // 2 and all(g['cases'] == 2 for g in data['groups'])
    group = data['groups'][5]
    members = [r for r in table if all(str(group['params'][k]) == r[k] for k in keys)]
    assert len(members) == 2
    values = np.array([float(r['robot2.rms_l']) for r in members])
    stats = group['followers']['robot2']['metrics']['rms_l']
    assert stats['median'] == pytest.approx(np.median(values), rel=1e-12)
    assert stats['p5'] == pytest.approx(np.percentile(values, 5), rel=1e-12)
    assert stats['p95'] == pytest.approx(np.percentile(values, 95), rel=1e-12)
    converged = [r['robot2.converged'] == 'True' for r in members]
    assert group['followers']['robot2']['fraction_converged'] == sum(converged) / 2


def test_dask_cluster_gives_identical_files(local_sweep, tmp_path):
    distributed = pytest.importorskip('dask.distributed')
    out = tmp_path / 'dask'
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        assert sweep.main(sweep_args(out, '--scheduler', cluster.scheduler_address)) == 0
    for name in ('results.csv', 'summary.json'):
        assert (out / name).read_bytes() == (local_sweep / name).read_bytes(), name


def _start(out, *extra):
    return subprocess.Popen(
        [sys.executable, '-m', 'formation_control.cli.sweep',
         *sweep_args(out, *extra, quiet=False)],
        cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        start_new_session=True)


def _wait_for_cases(out, count, proc, timeout=120):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        done = list((out / 'cases').glob('*.json')) if (out / 'cases').exists() else []
        if len(done) >= count:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    pytest.fail(f'fewer than {count} cases finished in {timeout} s')


def _snapshot(out):
    """Return {file: (mtime, bytes)} of the finished cases; each must be complete JSON."""
    files = {p.name: (p.stat().st_mtime_ns, p.read_bytes())
             for p in (out / 'cases').glob('*.json')}
    for name, (_, data) in files.items():
        json.loads(data)   # a kill never leaves half a result file (written, then renamed)
    return files


@pytest.mark.parametrize('sig, workers', [(signal.SIGKILL, '1'), (signal.SIGINT, '2')])
def test_a_killed_sweep_reruns_only_the_missing_cases(tmp_path, sig, workers, local_sweep):
    out = tmp_path / 'sweep'
    proc = _start(out, '--workers', workers)
    try:
        _wait_for_cases(out, 3, proc)
        os.killpg(proc.pid, sig)     # the whole group, as a terminal's Ctrl-C does
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    if sig == signal.SIGINT:
        assert proc.returncode == 130, err
        assert 'interrupted' in err and 'run again' in err
    before = _snapshot(out)
    finished = len(before)
    assert 3 <= finished < CASES, finished
    result = subprocess.run(
        [sys.executable, '-m', 'formation_control.cli.sweep',
         *sweep_args(out, '--workers', '2', '--no-figures', quiet=False)],
        cwd=ROOT, text=True, capture_output=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert f'{CASES} cases, {finished} done before, {CASES - finished} to run' in \
        result.stderr
    after = _snapshot(out)
    assert len(after) == CASES
    assert all(after[name] == before[name] for name in before)   # not run again
    assert (out / 'results.csv').read_bytes() == (local_sweep / 'results.csv').read_bytes()


@pytest.mark.parametrize('vary, words', [
    ('robots.robot2.initial.psx=1,2', ['robots.robot2.initial.psx', 'unknown key']),
    ('robots.robot2.initial.l=a:1:3', ['robots.robot2.initial.l', "'a'"]),
    ('robots.robot2.initial.l=0.1:0.5:0', ['robots.robot2.initial.l', 'N must be']),
    ('robots.robot2.initial.l=0.5,-1', ['robots.robot2.initial.l=-1', 'must be > 0']),
    ('controller=dit_smc,nope', ['controller=nope', "unknown controller 'nope'"]),
    ('bogus=1', ['bogus', 'unknown key']),
    ('duration', ['duration', 'KEY=A:B:N']),
])
def test_bad_vary_is_one_line_and_exit_2(tmp_path, vary, words):
    result = subprocess.run(
        [sys.executable, '-m', 'formation_control.cli.sweep', str(PAPER), '--vary', vary,
         '--out', str(tmp_path / 'x')], cwd=ROOT, text=True, capture_output=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.count('\n') == 1 and 'Traceback' not in result.stderr, result.stderr
    for word in words:
        assert word in result.stderr, result.stderr
    assert not (tmp_path / 'x').exists()   # nothing ran


def test_vary_ranges_include_both_ends():
    key, values = sweep.parse_vary('robots.robot2.initial.psi=-pi:pi:5')
    assert key == 'robots.robot2.initial.psi'
    assert values == pytest.approx([-math.pi, -math.pi / 2, 0.0, math.pi / 2, math.pi])
    assert sweep.parse_vary('slip=true,false') == ('slip', [True, False])
