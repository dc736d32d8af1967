"""The formation-bench table's row, and the scenario every benchmark defaults to.

Every group of rows (benchmark, bench_dds, bench.analysis) builds its rows here, so none of
them imports another to get the format.
"""

import os
import sys
from typing import Dict, Optional

__all__ = ['default_scenario', 'row']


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
