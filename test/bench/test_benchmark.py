"""formation-bench runs end to end on a tiny configuration and writes well-formed rows.

Not a timing test: the figures depend on the machine; the test checks that every group runs
(the DDS rows through real formation-run processes), that each row carries its same-run
baseline and the ratio of the two, and that bad options get a clear message.
"""

import json
import math
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
KEYS = {'row', 'value', 'unit', 'baseline', 'baseline_value', 'ratio', 'target',
        'higher_is_better', 'detail'}


def bench(tmp_path, domain, *args, timeout=240):
    return subprocess.run([sys.executable, '-m', 'formation_control.bench.benchmark',
                           '--json', str(tmp_path / 'bench.json'), '--domain-id', str(domain),
                           *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_bench_tiny_run_emits_every_row_with_its_baseline(tmp_path, domain_id):
    proc = bench(tmp_path, domain_id, '--repeat', '1', '--number', '200', '--steps', '50',
                 '--analysis-steps', '100', '--followers', '2', '--one-process',
                 '--lockstep-duration', '1', '--realtime-duration', '2')
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads((tmp_path / 'bench.json').read_text())['rows']
    names = [r['row'] for r in rows]
    for part in ('controller step: dit_smc_ndob', 'offline closed loop', 'lockstep over DDS',
                 'realtime 100 Hz, control timer rate', 'period error p99', 'latency p99',
                 'recorder', 'analysis'):
        assert any(part in n for n in names), (part, names)
    for r in rows:
        assert set(r) == KEYS, r
        assert math.isfinite(r['value']) and r['value'] > 0.0, r
        assert math.isfinite(r['baseline_value']) and r['baseline_value'] > 0.0, r
        assert r['ratio'] == pytest.approx(r['value'] / r['baseline_value']), r
        assert r['row'] in proc.stdout            # the printed table has every row
    # 2 followers at 100 Hz: the command rate is a control rate, not a count of anything else
    rate = next(r for r in rows if 'control timer rate' in r['row'])
    assert 50.0 < rate['value'] < 110.0, rate
    # the recorder row of a run without loss says so; its rate is what 2 followers publish
    recorder = next(r for r in rows if r['row'].startswith('recorder'))
    assert 'no loss' in recorder['row'], recorder


def test_bench_bad_option_is_a_clear_error(tmp_path, domain_id):
    proc = bench(tmp_path, domain_id, '--rows', 'controller', '--repeat', '0', timeout=60)
    assert proc.returncode == 2
    assert '--repeat: must be >= 1' in proc.stderr
    assert 'Traceback' not in proc.stderr
