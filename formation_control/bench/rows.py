"""The formation-bench table's row, and the scenario every benchmark defaults to.

Every group of rows (benchmark, bench_dds, bench.analysis) builds its rows here, so none of
them imports another to get the format.
"""

import os
import sys
from typing import Any, Dict, Optional, Sequence

__all__ = ['default_scenario', 'fmt', 'format_table', 'row']


def default_scenario() -> str:
    """Return the paper scenario's path (installed share/ first, then the source tree)."""
    source_tree = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', '..')
    for base in (os.path.join(sys.prefix, 'share', 'formation_control'), source_tree):
        path = os.path.join(base, 'config', 'scenarios', 'paper_circle.yaml')
        if os.path.exists(path):
            return path
    raise FileNotFoundError('config/scenarios/paper_circle.yaml not found')


def row(name: str, value: Optional[float], unit: str, baseline_name: str,
        baseline: Optional[float], target: Optional[str] = None, higher_is_better: bool = True,
        detail: Optional[str] = None) -> Dict[str, object]:
    """Return one table row; ratio = value / baseline; ``detail``: what else was measured."""
    ratio = value / baseline if value is not None and baseline else None
    return {'row': name, 'value': value, 'unit': unit, 'baseline': baseline_name,
            'baseline_value': baseline, 'ratio': ratio, 'target': target,
            'higher_is_better': higher_is_better, 'detail': detail}


def fmt(value: Any) -> str:
    """Return a table cell for ``value`` (– when missing; 3 significant digits or whole)."""
    if value is None or value != value:
        return '–'
    magnitude = abs(value)
    return f'{value:,.0f}' if magnitude >= 100 else f'{value:.1f}' if magnitude >= 10 else \
        f'{value:.3g}'


def format_table(rows: Sequence[Dict[str, Any]]) -> str:
    """Return the rows as the Markdown table (formation-bench prints it, doc/performance.md)."""
    lines = ['| row | value | baseline (same run) | baseline value | ratio | target | also '
             'measured |', '|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f'| {r["row"]} | {fmt(r["value"])} {r["unit"]} | {r["baseline"]} | '
                     f'{fmt(r["baseline_value"])} {r["unit"]} | {fmt(r["ratio"])} | '
                     f'{r["target"] or ""} | {r.get("detail") or ""} |')
    return '\n'.join(lines)
