"""A scenario file with command-line overrides: the effective scenario and its copy's text."""

import copy
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import yaml

from formation_control.controllers import CONTROLLERS
from formation_control.formation.scenario import load_scenario, parse_scenario, Scenario, \
    ScenarioError

__all__ = ['effective_scenario', 'scenario_file_text']

PathLike = Union[str, Path]


def effective_scenario(path: PathLike, mode: Optional[str] = None,
                       duration: Optional[float] = None, controller: Optional[str] = None
                       ) -> Tuple[Scenario, Dict[str, Any], Dict[str, Any]]:
    """Load and validate ``path`` with the command-line overrides applied.

    Args:
        path: the scenario YAML file.
        mode: ``time_mode`` override ('lockstep' or 'realtime'), or None.
        duration: ``duration`` override in s, or None.
        controller: controller type for every follower (its default gains apply), or None.

    Returns:
        (scenario, data, overrides): the validated Scenario, the scenario data (the parsed
        YAML with the overrides written in) and {key: value} of the overrides that differ
        from the file.

    Raises:
        ScenarioError: one line naming the file, the key (or flag) and the reason.
    """
    scenario = load_scenario(path)
    if controller is not None and controller not in CONTROLLERS:
        raise ScenarioError(None, f'--controller: unknown controller {controller!r} (known: '
                                  f'{", ".join(CONTROLLERS)})')
    with open(path, encoding='utf-8') as stream:
        data = yaml.safe_load(stream)
    overrides = {}
    if mode is not None and mode != scenario.time_mode:
        overrides['time_mode'] = mode
        data['time_mode'] = mode
    if duration is not None and duration != scenario.duration:
        overrides['duration'] = duration
        data['duration'] = duration
    if controller is not None:
        overrides['controller'] = controller
        for name in scenario.followers:
            robot = data['robots'][name]
            robot['controller'] = controller
            robot.pop('gains', None)   # as Scenario.with_controller: the type's gains apply
    if overrides:
        try:
            scenario = parse_scenario(copy.deepcopy(data))
        except ScenarioError as exc:
            flags = ', '.join(f'--{k.replace("time_mode", "mode")} {v}'
                              for k, v in overrides.items())
            raise ScenarioError(None, f'{path} (with {flags}): {exc}') from None
        scenario.source = str(path)
    return scenario, data, overrides


def scenario_file_text(source: PathLike, data: Dict[str, Any],
                       overrides: Dict[str, Any]) -> str:
    """Return a run's scenario.yaml: the input verbatim, or the effective scenario and the input.

    Args:
        source: the scenario file given on the command line.
        data, overrides: as returned by :func:`effective_scenario`.

    Returns:
        The file text: with no overrides a comment line and ``source`` verbatim; otherwise
        the effective scenario as YAML, followed by ``source`` quoted as comments.
    """
    original = Path(source).read_text(encoding='utf-8')
    if not overrides:
        return f'# formation-run: copy of {source} (no overrides)\n' + original
    listed = ', '.join(f'{k} = {v}' for k, v in overrides.items())
    body = yaml.safe_dump(data, sort_keys=False, allow_unicode=True, default_flow_style=None,
                          width=99)
    quoted = ''.join(f'# {line}'.rstrip() + '\n' for line in original.splitlines())
    return (f'# formation-run: effective scenario of this run: {source}\n'
            f'# with the overrides {listed}\n{body}'
            f'#\n# ---- {source}, as given ----\n{quoted}')
