"""A run's inputs: the scenario with the command-line overrides, its copy, its directory."""

import copy
import datetime
import os
from pathlib import Path

import yaml

from formation_control.controllers import CONTROLLERS
from formation_control.core.scenario import load_scenario, parse_scenario, ScenarioError
from formation_control.orchestration.errors import RunError, UsageError


def effective_scenario(path, mode=None, duration=None, controller=None):
    """Load and validate ``path`` with the command-line overrides applied.

    Returns (scenario, data, overrides): the validated Scenario, the scenario data (the parsed
    YAML with the overrides written in) and {key: value} of the overrides. Raises UsageError
    with one line naming the file, the key and the reason.
    """
    try:
        scenario = load_scenario(path)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    if controller is not None and controller not in CONTROLLERS:
        raise UsageError(f'--controller: unknown controller {controller!r} (known: '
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
            raise UsageError(f'{path} (with {flags}): {exc}') from None
        scenario.source = str(path)
    return scenario, data, overrides


def scenario_file_text(source, data, overrides):
    """Return the run's scenario.yaml: the input, verbatim or with the overrides applied."""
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


def make_run_dir(out, name, mode, now=None):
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
