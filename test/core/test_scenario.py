"""Scenario files: the paper scenario's values, and a table of malformed files.

Each malformed file is refused with an error that names the offending key.
"""

import copy
import math
import os

import pytest
import yaml

from formation_control.core.geometry import FormationState, RobotMeasurement
from formation_control.core.scenario import load_scenario, parse_scenario, ScenarioError

PAPER = os.path.join(os.path.dirname(__file__), '..', 'config', 'scenarios', 'paper_circle.yaml')


@pytest.fixture(scope='module')
def paper_data():
    with open(PAPER) as f:
        return yaml.safe_load(f)


def test_paper_scenario_values():
    sc = load_scenario(PAPER)
    assert sc.leaders == ['robot1'] and sc.followers == ['robot2', 'robot3']
    assert sc.period_ns == 10_000_000 and sc.substeps == 1 and sc.steps == 3000
    # the initial (l, ψ) of the paper's x⁰: [0.5, 3.2π/4] and [0.707, 3π/4], at rest
    lead = RobotMeasurement(*sc.robots['robot1'].pose, 0.0, 0.0, 0.0)
    for name, (l0, psi0) in (('robot2', (0.5, 3.2 * math.pi / 4)),
                             ('robot3', (0.707, 3 * math.pi / 4))):
        fs = FormationState(lead, RobotMeasurement(*sc.robots[name].pose, 0.0, 0.0, 0.0), 0.05)
        assert fs.l == pytest.approx(l0, abs=1e-12)
        assert fs.psi == pytest.approx(psi0, abs=1e-12)
    assert sc.robots['robot2'].desired == (0.13, pytest.approx(math.pi / 2))
    assert sc.gains_for('robot2')['K'] == [2, 2]


def mutate(data, path, value):
    """Return a deep copy of ``data`` with the dotted ``path`` set (or deleted for DELETE)."""
    out = copy.deepcopy(data)
    node = out
    keys = path.split('.')
    for k in keys[:-1]:
        node = node[k]
    if value is DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return out


DELETE = object()

MALFORMED = [
    ('duration', 'thirty', 'duration'),
    ('duration', -5.0, 'duration'),
    ('duration', float('nan'), 'duration'),
    ('control_period', 0, 'control_period'),
    ('integration_step', 0.003, 'integration_step'),      # 10 ms is not a multiple of 3 ms
    ('integration_step', 0.02, 'integration_step'),       # longer than the period
    ('time_mode', 'fast', 'time_mode'),
    ('seed', 1.5, 'seed'),
    ('slip', 'yes', 'slip'),
    ('robot_radius', -0.05, 'robot_radius'),
    ('fluctuation_range', 1.5, 'fluctuation_range'),
    ('robots', DELETE, 'robots'),
    ('robots', [], 'robots'),
    ('robots.robot2.leader', 'robot9', 'robots.robot2.leader'),        # unknown robot
    ('robots.robot2.leader', 'robot2', 'robots.robot2.leader'),        # follows itself
    ('robots.robot2.desired', DELETE, 'robots.robot2.desired'),
    ('robots.robot2.desired.l', 0.0, 'robots.robot2.desired.l'),
    ('robots.robot2.desired.l', -0.1, 'robots.robot2.desired.l'),
    ('robots.robot2.desired.psi', 'half pi', 'robots.robot2.desired.psi'),
    ('robots.robot2.controller', 'pid', 'robots.robot2.controller'),
    ('robots.robot2.gains', {'p1': [8, 8]}, 'robots.robot2.gains.p1'),
    ('robots.robot2.gains', {'K': [-2, 2]}, 'robots.robot2.gains.K'),
    ('robots.robot2.gains', {'p1': [7, 7]}, 'robots.robot2.gains.p1'),
    ('robots.robot2.initial.l', '0.5m', 'robots.robot2.initial.l'),
    ('robots.robot2.initial', DELETE, 'robots.robot2'),
    ('robots.robot2.colour', 'red', 'robots.robot2.colour'),
    ('robots.robot1.trajectory.type', 'spiral', 'robots.robot1.trajectory.type'),
    ('robots.robot1.trajectory.radius', 2.0, 'robots.robot1.trajectory.radius'),
    ('robots.robot1.disturbance.amplitude', [0.5, 0.5], 'robots.robot1.disturbance.amplitude'),
    ('robots.robot1.disturbance.frequency', -1.0, 'robots.robot1.disturbance.frequency'),
    ('robots.robot2.limits', {'a_max': 0}, 'robots.robot2.limits.a_max'),
    ('controllers', {'dit_smc_ndob': {'c': [0, 50]}}, 'controllers.dit_smc_ndob.c'),
    ('controllers', {'lqr': {}}, 'controllers.lqr'),
    ('record', {'topics': ['robot1/odom']}, 'record.topics'),
    ('speed', 3, 'speed'),
]


IDS = [m[0] + '=' + repr(m[1])[:20] for m in MALFORMED]


@pytest.mark.parametrize('path,value,key', MALFORMED, ids=IDS)
def test_malformed_scenarios_name_the_key(paper_data, path, value, key):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(mutate(paper_data, path, value))
    assert info.value.key == key, str(info.value)
    assert key in str(info.value)


def test_structural_errors(paper_data):
    # duplicate robot names cannot be told apart after YAML parsing: the loader rejects them
    cycle = mutate(paper_data, 'robots.robot1', {'leader': 'robot3',
                                                 'initial': {'l': 0.5, 'psi': 0.0},
                                                 'desired': {'l': 0.5, 'psi': 0.0}})
    with pytest.raises(ScenarioError, match='cycle'):
        parse_scenario(cycle)
    both = mutate(paper_data, 'robots.robot2.trajectory', {'type': 'line', 'v': 1.0})
    with pytest.raises(ScenarioError, match='exactly one of leader'):
        parse_scenario(both)
    with pytest.raises(ScenarioError, match='YAML mapping'):
        parse_scenario(['not', 'a', 'mapping'])


def test_files_that_are_not_scenarios(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('robots: [unclosed\n')
    with pytest.raises(ScenarioError, match='not valid YAML at line'):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match='cannot read'):
        load_scenario(tmp_path / 'missing.yaml')
    dup = tmp_path / 'dup.yaml'
    dup.write_text(open(PAPER).read().replace('  robot3:', '  robot2:'))
    with pytest.raises(ScenarioError, match='robot2'):
        load_scenario(dup)
