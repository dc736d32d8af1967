"""Scenario files: the paper scenario's values, and a table of malformed files.

Each malformed file is refused with an error that names the offending key.
"""

import math
import os

import pytest
import yaml

from formation_control.core.geometry import FormationState, RobotMeasurement
from formation_control.formation.scenario import load_scenario, parse_scenario, ScenarioError

from support.scenarios import MALFORMED, mutate

PAPER = os.path.join(os.path.dirname(__file__), '..', '..', 'config', 'scenarios',
                     'paper_circle.yaml')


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
