"""Loading a bag for analysis, and the one error every analysis command turns into exit code 2."""

from pathlib import Path
from typing import Optional, TYPE_CHECKING, Union

from formation_control.analysis.runs import load_run, RunData
from formation_control.bag import BagError

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario

__all__ = ['as_run', 'bag_name', 'BagLike', 'load', 'ScenarioLike', 'UsageError']

BagLike = Union[str, Path, RunData]          # a bag (directory or .mcap file) or a loaded run
ScenarioLike = Union[str, Path, 'Scenario']  # a Scenario or a scenario file


class UsageError(Exception):
    """Bad command-line usage or input: one line on stderr, exit code 2."""


def load(bag: Union[str, Path], scenario: Optional[ScenarioLike] = None) -> RunData:
    """Return the ``RunData`` of ``bag`` (see analysis.runs.load_run).

    Args:
        bag: a rosbag2 directory or an .mcap file.
        scenario: the run's scenario, or None (the run's scenario.yaml if found).

    Raises:
        UsageError: there is no readable bag there, or the scenario is invalid.
    """
    from formation_control.formation.scenario import ScenarioError
    try:
        return load_run(bag, scenario)
    except BagError as exc:
        raise UsageError(str(exc)) from None
    except ScenarioError as exc:
        raise UsageError(f'scenario: {exc}') from None
    except OSError as exc:
        raise UsageError(f"cannot read '{bag}': {exc}") from None


def as_run(bag_or_run: BagLike, scenario: Optional[ScenarioLike] = None) -> RunData:
    """Return ``bag_or_run`` if it is a loaded RunData, else :func:`load` it."""
    if isinstance(bag_or_run, RunData):
        return bag_or_run
    return load(bag_or_run, scenario)


def bag_name(path: Union[str, Path]) -> str:
    """Return a bag's short name: its run directory's for ``<run>/bag``, else its own."""
    path = Path(path)
    if path.name == 'bag' and path.parent.name:
        return path.parent.name
    return path.stem if path.suffix == '.mcap' else path.name
