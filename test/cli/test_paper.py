"""formation-paper (cli.paper) and its figures (analysis.plotting).

The study runs once per module on a 6-second copy of paper_circle.yaml at 10 and 20 ms (every
controller), which takes a few seconds; the checks then read what it wrote.
"""

import json
import math
import os
from pathlib import Path
import struct
import subprocess
import sys

import numpy as np
import pytest
import yaml

from formation_control.cli import paper
from formation_control.analysis import plotting
from formation_control.formation.closed_loop import simulate
from formation_control.controllers import CONTROLLERS
from formation_control.core.metrics import METRIC_KEYS
from formation_control.formation.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
SOURCE_SCENARIO = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'
FOLLOWERS = ('robot2', 'robot3')
PERIODS = ('10', '20')
FIGURES = ('fig3_trajectories.png', 'fig4_formation.png', 'fig5_inputs_robot2.png',
           'fig6_inputs_robot3.png', 'fig7_sliding.png', 'fig8_ndob_error.png',
           'fig9_periods.png')
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def short_scenario(tmp_path_factory):
    data = yaml.safe_load(SOURCE_SCENARIO.read_text(encoding='utf-8'))
    data['duration'] = 6.0
    path = tmp_path_factory.mktemp('scenario') / 'paper_short.yaml'
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    return path


@pytest.fixture(scope='module')
def study(short_scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp('paper')
    code = paper.main([str(short_scenario), '--out', str(out), '--periods', *PERIODS,
                       '--jobs', '2'])
    return code, out


def table_rows(text):
    """Return the data rows of the Markdown table in ``text`` as lists of cells."""
    lines = [ln for ln in text.splitlines() if ln.startswith('|')]
    assert len(lines) >= 2 and set(lines[1].replace('|', '').replace(':', '')) == {'-'}, \
        'no Markdown table header/separator found'
    return [[c.strip() for c in ln.strip('|').split('|')] for ln in lines[2:]]


def png_size(path):
    """Return (width, height) from a PNG's IHDR chunk; fail if it is not a PNG."""
    data = Path(path).read_bytes()
    assert data[:8] == PNG_SIGNATURE, f'{path} is not a PNG'
    assert data[12:16] == b'IHDR'
    return struct.unpack('>II', data[16:24])


def test_exit_code_zero(study):
    code, _ = study
    assert code == 0


def test_json_has_exact_shape_and_keys(study):
    _, out = study
    data = json.loads((out / 'metrics.json').read_text(encoding='utf-8'))
    assert list(data) == list(PERIODS)
    for period, per_ctrl in data.items():
        assert list(per_ctrl) == list(CONTROLLERS), period
        for ctrl, per_f in per_ctrl.items():
            assert list(per_f) == list(FOLLOWERS), (period, ctrl)
            for follower, m in per_f.items():
                assert list(m) == list(METRIC_KEYS), (period, ctrl, follower)
                for key, value in m.items():
                    assert value is None or (isinstance(value, float) and math.isfinite(value)), \
                        (period, ctrl, follower, key, value)
                for key in ('rms_l', 'rms_psi', 'max_l', 'max_psi', 'tv_a', 'tv_beta',
                            'peak_a', 'peak_beta'):
                    assert m[key] is not None and m[key] >= 0.0, (ctrl, follower, key)
                has_obs = CONTROLLERS[ctrl].uses_observer
                assert (m['ndob_error_0'] is not None) == has_obs, (ctrl, follower)
                assert (m['ndob_error_rms'] is not None) == has_obs, (ctrl, follower)


def test_json_values_are_run_metrics(study, short_scenario):
    """The JSON holds Run.metrics() of the run with that controller and period, in SI units."""
    _, out = study
    data = json.loads((out / 'metrics.json').read_text(encoding='utf-8'))
    scenario = load_scenario(short_scenario)
    expected = simulate(scenario.with_controller('smc_ndob', 0.02)).metrics()
    for follower in FOLLOWERS:
        for key in METRIC_KEYS:
            want = expected[follower][key]
            got = data['20']['smc_ndob'][follower][key]
            assert got == pytest.approx(want, rel=1e-12, abs=0.0), (follower, key)


def test_dit_smc_ndob_settles_for_both_followers(study):
    _, out = study
    data = json.loads((out / 'metrics.json').read_text(encoding='utf-8'))
    for period in PERIODS:
        for follower in FOLLOWERS:
            m = data[period]['dit_smc_ndob'][follower]
            assert m['settling_time_2pct'] is not None, (period, follower)
            # doc/derivation.md §5, §9: ≈3.5 s, fixed by the surface, nearly independent of T_c
            assert 2.5 < m['settling_time_2pct'] < 5.0, (period, follower, m)


def test_figures_are_written_non_empty_pngs(study):
    _, out = study
    written = sorted(p.name for p in out.glob('*.png'))
    assert written == sorted(FIGURES)
    for name in FIGURES:
        path = out / name
        width, height = png_size(path)
        assert width >= 600 and height >= 400, (name, width, height)
        assert path.stat().st_size > 20_000, name
        pixels = plotting_image(path)
        # something is drawn: many distinct colours, not a blank canvas
        assert pixels.std() > 0.05, name
        assert len(np.unique(pixels.reshape(-1, pixels.shape[-1])[::97], axis=0)) > 20, name


def plotting_image(path):
    """Return the RGB(A) pixels of a PNG as floats in [0, 1]."""
    import matplotlib.image
    return matplotlib.image.imread(str(path))


def test_markdown_has_one_row_per_period_controller_follower(study):
    _, out = study
    rows = table_rows((out / 'metrics.md').read_text(encoding='utf-8'))
    keys = [tuple(r[:3]) for r in rows]
    expected = [(p, c, f) for p in PERIODS for c in CONTROLLERS for f in FOLLOWERS]
    assert sorted(keys) == sorted(expected)
    assert len(keys) == len(set(keys))
    width = len(rows[0])
    assert width == 3 + len(paper.MD_COLUMNS) and all(len(r) == width for r in rows)


def test_markdown_units_are_readable(study):
    """RMS values are shown in mm / mrad: the table cell is 1000 × the SI value in the JSON."""
    _, out = study
    data = json.loads((out / 'metrics.json').read_text(encoding='utf-8'))
    rows = table_rows((out / 'metrics.md').read_text(encoding='utf-8'))
    headers = ['period (ms)', 'controller', 'follower'] + [c[0] for c in paper.MD_COLUMNS]
    col_l, col_psi = headers.index('RMS l (mm)'), headers.index('RMS ψ (mrad)')
    col_settle = headers.index('settling 2 % (s)')
    for row in rows:
        m = data[row[0]][row[1]][row[2]]
        assert float(row[col_l]) == pytest.approx(1e3 * m['rms_l'], rel=0.01)
        assert float(row[col_psi]) == pytest.approx(1e3 * m['rms_psi'], rel=0.01)
        if m['settling_time_2pct'] is None:
            assert row[col_settle] == 'not settled'
        else:
            assert float(row[col_settle]) == pytest.approx(m['settling_time_2pct'], rel=0.01)


def test_markdown_is_printed_and_no_figures_option(short_scenario, tmp_path, capsys):
    md = tmp_path / 'table.md'
    js = tmp_path / 'm.json'
    code = paper.main([str(short_scenario), '--out', str(tmp_path / 'out'), '--periods', '20',
                       '--controllers', 'dit_smc_ndob', 'super_twisting', '--no-figures',
                       '--markdown', str(md), '--json', str(js), '--jobs', '1'])
    assert code == 0
    printed = capsys.readouterr().out
    assert table_rows(printed) == table_rows(md.read_text(encoding='utf-8'))
    assert len(table_rows(printed)) == 2 * len(FOLLOWERS)
    ctrls = list(json.loads(js.read_text(encoding='utf-8'))['20'])
    assert ctrls == ['dit_smc_ndob', 'super_twisting']
    assert not list(tmp_path.rglob('*.png'))


def test_bad_scenario_path_is_one_error_line_and_exit_2(tmp_path, capsys):
    missing = tmp_path / 'no_such_scenario.yaml'
    code = paper.main([str(missing), '--out', str(tmp_path / 'out')])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('formation-paper: error:'), err
    assert 'no_such_scenario.yaml' in err[0]
    assert not (tmp_path / 'out').exists()


def test_invalid_scenario_and_period_exit_2(tmp_path, short_scenario, capsys):
    bad = tmp_path / 'bad.yaml'
    data = yaml.safe_load(short_scenario.read_text(encoding='utf-8'))
    data['duration'] = -1.0
    bad.write_text(yaml.safe_dump(data), encoding='utf-8')
    assert paper.main([str(bad), '--out', str(tmp_path / 'o')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'duration' in err[0], err
    # 15 ms is not a whole number of 10 ms integration steps
    assert paper.main([str(short_scenario), '--periods', '15', '--out', str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and '15' in err[0], err


def test_console_entry_exit_code_for_bad_path(tmp_path):
    result = subprocess.run([sys.executable, '-m', 'formation_control.cli.paper',
                             str(tmp_path / 'missing.yaml'), '--out', str(tmp_path)],
                            capture_output=True, text=True, timeout=120, cwd=ROOT,
                            env={**os.environ, 'PYTHONPATH': str(ROOT)})
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().count('\n') == 0 and 'missing.yaml' in result.stderr


def test_default_scenario_prefers_installed_share(tmp_path, monkeypatch):
    installed = tmp_path / 'share' / 'formation_control' / 'config' / 'scenarios'
    installed.mkdir(parents=True)
    (installed / 'paper_circle.yaml').write_text(SOURCE_SCENARIO.read_text(encoding='utf-8'))
    monkeypatch.setattr(sys, 'prefix', str(tmp_path))
    assert paper.default_scenario() == installed / 'paper_circle.yaml'


def test_default_scenario_falls_back_to_source_tree(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, 'prefix', str(tmp_path))
    path = paper.default_scenario()
    assert path.is_file() and path.name == 'paper_circle.yaml'
    assert tmp_path not in path.parents
    assert load_scenario(path).name == 'paper_circle'


def test_period_keys():
    keys = [paper.period_key(p) for p in (1, 10, 20, 10.0, 2.5)]
    assert keys == ['1', '10', '20', '10', '2.5']


def test_moving_average_and_desired_helpers():
    x = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 6.0])
    assert np.allclose(plotting.moving_average(x, 3), [0.0, 1.0, 1.0, 1.0, 2.0, 3.0])
    assert np.allclose(plotting.moving_average(np.full(7, 2.5), 4), 2.5)
    assert np.allclose(plotting.running_rms(np.array([3.0, -3.0, 3.0, -3.0]), 2), 3.0)
    psi = np.array([3.1, -3.1, 3.0])       # ψ wraps across ±π
    e_psi = np.array([0.05, 0.05 + 0.0, -0.1])
    series = {'l': np.array([0.5, 0.4, 0.3]), 'e_l': np.array([0.37, 0.27, 0.17]),
              'psi': psi, 'e_psi': e_psi}
    l_d, psi_d = plotting.desired(series)
    assert np.allclose(l_d, 0.13)
    assert np.allclose(psi_d, [3.05, 2 * math.pi - 3.15, 3.1])


def test_period_figure_survives_missing_values(tmp_path):
    """A period comparison where nothing settled and every value is None is still drawn."""
    empty = dict.fromkeys(METRIC_KEYS)
    metrics = {p: {'smc': {'robot2': dict(empty)}} for p in ('10', '20')}
    path = plotting.save(plotting.period_comparison_figure(metrics), tmp_path / 'p.png')
    assert png_size(path)[0] > 0
