"""formation_control.bench.page: the performance page's table is a formation-bench result."""

import json
import pathlib

from formation_control.bench import page as bench_page
from formation_control.bench.rows import fmt

ROOT = pathlib.Path(__file__).resolve().parents[2]

ROWS = [
    {'row': 'controller step: dit_smc_ndob', 'value': 2.47, 'unit': 'µs',
     'baseline': 'dit_smc_ndob in numpy arrays', 'baseline_value': 28.9, 'ratio': 0.0855,
     'target': '≤ 5 µs', 'detail': None},
    {'row': 'offline closed loop', 'value': 32143.0, 'unit': 'steps/s',
     'baseline': 'its parts alone', 'baseline_value': 57439.0, 'ratio': 0.56,
     'target': None, 'detail': 'note'},
]
RESULT = {'rows': ROWS, 'failed': [], 'python': '3.11.7', 'cpus': 2, 'seconds': 229.4,
          'load_average': [4.7, 4.0, 3.0],
          'command': ['/venv/bin/formation-bench', '--json', 'out/b.json', '--quick']}
PAGE = ('# Performance\n\nintro text\n\n<!-- bench-table:begin -->\nold line\n\n| old | table |\n'
        '<!-- bench-table:end -->\n\n## After\n\ntext that stays\n')


def test_the_table_between_the_markers_is_replaced_and_nothing_else(tmp_path):
    result, page = tmp_path / 'bench.json', tmp_path / 'performance.md'
    result.write_text(json.dumps(RESULT))
    page.write_text(PAGE)
    assert bench_page.main([str(result), str(page)]) == 0
    text = page.read_text()
    head, rest = text.split('<!-- bench-table:begin -->\n')
    block, tail = rest.split('<!-- bench-table:end -->')
    assert head == '# Performance\n\nintro text\n\n'
    assert tail == '\n\n## After\n\ntext that stays\n'
    # written out by hand: the figures as formation-bench prints them (3 digits, thousands)
    assert block.split('\n') == [
        '`formation-bench --quick`: 229 s, load average 4.7 at the end on 2 CPUs, Python 3.11.7.',
        '',
        '| row | value | baseline (same run) | baseline value | ratio | target | also measured |',
        '|---|---|---|---|---|---|---|',
        '| controller step: dit_smc_ndob | 2.47 µs | dit_smc_ndob in numpy arrays | 28.9 µs | '
        '0.0855 | ≤ 5 µs |  |',
        '| offline closed loop | 32,143 steps/s | its parts alone | 57,439 steps/s | 0.56 |  | '
        'note |',
        '']
    # a second run with the same result leaves the page as it is
    assert bench_page.main([str(result), str(page)]) == 0
    assert page.read_text() == text


def test_bad_files_exit_2_naming_the_file(tmp_path, capsys):
    page = tmp_path / 'performance.md'
    page.write_text(PAGE)
    not_bench = tmp_path / 'other.json'
    not_bench.write_text('{"rows": 3}')
    no_markers = tmp_path / 'plain.md'
    no_markers.write_text('# no table here\n')
    good = tmp_path / 'bench.json'
    good.write_text(json.dumps(RESULT))
    for argv, named in (([str(tmp_path / 'missing.json'), str(page)], 'missing.json'),
                        ([str(not_bench), str(page)], 'other.json'),
                        ([str(good), str(no_markers)], 'plain.md')):
        assert bench_page.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith('bench_page: error: ') and named in err and err.count('\n') == 1
    assert page.read_text() == PAGE


def test_the_performance_page_has_one_generated_table():
    text = (ROOT / 'doc' / 'performance.md').read_text()
    assert text.count(bench_page.BEGIN) == 1 and text.count(bench_page.END) == 1
    block = text.split(bench_page.BEGIN)[1].split(bench_page.END)[0]
    assert block.lstrip('\n').startswith('`formation-bench')
    assert '| row | value | baseline (same run) |' in block


def test_formation_bench_page_writes_its_own_run_into_the_page(tmp_path, capsys):
    from formation_control.bench import benchmark
    page = tmp_path / 'performance.md'
    page.write_text(PAGE)
    result = tmp_path / 'bench.json'
    code = benchmark.main(['--rows', 'controller', '--repeat', '1', '--number', '200',
                           '--json', str(result), '--page', str(page)])
    assert code == 0
    rows = json.loads(result.read_text())['rows']
    text = page.read_text()
    assert '| old | table |' not in text and text.endswith('## After\n\ntext that stays\n')
    for r in rows:      # the page holds this run's rows, as formation-bench printed them
        assert f"| {r['row']} | {fmt(r['value'])} {r['unit']} |" in text
