"""One self-contained HTML page of one or more recorded runs (formation-analyze report)."""

import base64
import html
from pathlib import Path
import time
from typing import Optional, Sequence, Union

from formation_control.analysis.figures import compare_specs, figure_specs, render, \
    run_labels, RunView
from formation_control.analysis.loading import as_run, BagLike, ScenarioLike
from formation_control.analysis.run_metrics import compute_metrics, ms_text
from formation_control.analysis.runs import COLUMNS, RunData
from formation_control.core.metrics import format_metric

__all__ = ['report']

PROG = 'formation-analyze'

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
    for label, key, scale, none in COLUMNS:
        rows.append([label] + [format_metric(m[key], scale, none) if m else 'no data'
                               for _, m in columns])
    return rows


def _timing_rows(data):
    rows = []
    for name, r in data['robots'].items():
        sat = ('—' if r.get('saturated_steps') is None else
               f"{r['saturated_steps']} (a {r['saturated_a']}, β {r['saturated_beta']})")
        rows.append([name, r['role'], r.get('commands', 0), ms_text(r.get('control_period_p50')),
                     ms_text(r.get('control_period_p99')), ms_text(r.get('control_period_max')),
                     ms_text(r.get('latency_p50')), ms_text(r.get('latency_p99')),
                     ms_text(r.get('latency_max')), sat if r['role'] == 'follower' else ''])
    return rows


def _img(name, png):
    data = base64.b64encode(png).decode('ascii')
    return f'<img alt="{html.escape(name)}" src="data:image/png;base64,{data}">'


def report(bags: Union[BagLike, Sequence[BagLike]], out_file: Union[str, Path],
           labels: Optional[Sequence[str]] = None, scenario: Optional[ScenarioLike] = None
           ) -> Path:
    """Write one self-contained HTML page (figures embedded as base64 PNG); return its path.

    Per bag: what it holds, the metrics table, loop timing and saturation, the minimum
    distance, any problem, and its figures; with several bags also a side-by-side table and
    the comparison figures.

    Args:
        bags: one bag (path or RunData) or a list.
        out_file: the HTML file to write.
        labels: one label per bag (default: figures.run_labels).
        scenario: the scenario of a single bag, or None (its scenario.yaml if found).

    Returns:
        ``out_file`` as a Path.
    """
    if isinstance(bags, (str, Path, RunData)):
        bags = [bags]
    runs = [as_run(b, scenario if len(bags) == 1 else None) for b in bags]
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
    from formation_control.analysis.verdict import is_unsafe_line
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
