"""A run's directory (the effective scenario is core.scenario_overrides)."""

import datetime
import os
from pathlib import Path
from typing import Optional, Union

from formation_control.orchestration.errors import RunError


def make_run_dir(out: Union[str, Path], name: str, mode: str, now: Optional[float] = None
                 ) -> Path:
    """Create and return ``out/<name>-<mode>-<YYYYmmdd-HHMMSS>`` (suffix -2, -3... if taken)."""
    now = now or datetime.datetime.now()
    base = Path(out) / f'{name}-{mode}-{now.strftime("%Y%m%d-%H%M%S")}'
    if base.parent != Path(out) or os.sep in name or name in ('.', '..'):
        raise RunError(f'the run name {name!r} is not one path component')
    Path(out).mkdir(parents=True, exist_ok=True)
    for i in range(1, 1000):
        candidate = base if i == 1 else Path(f'{base}-{i}')
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate.absolute()
    raise RunError(f'cannot create a run directory next to {base}')
