"""The ROS params files derived from a scenario carry the scenario's exact values (pure, fast).

Every file is keyed ``/**:`` (so it applies whatever the namespace) and every float is written
so that it reads back as the very same double: the lockstep run can only reproduce the offline
loop if the nodes get bit-identical initial poses, gains and periods.
"""

import math
from pathlib import Path
import random

import pytest
import yaml

from formation_control.formation import node_params
from formation_control.controllers import CONTROLLERS
from formation_control.formation.scenario import load_scenario, parse_scenario
from formation_control.core.trajectories import LeaderController

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'


@pytest.fixture(scope='module')
def scenario():
    return load_scenario(PAPER)


def _files(scenario, mode='lockstep', bag='/tmp/run/bag'):
    """Return {label: (spec, parsed params file)} of a run's plan."""
    out = {}
    for spec in node_params.node_plan(scenario, mode, bag):
        data = yaml.safe_load(node_params.params_file_text(spec.params, comment='a\nb'))
        assert list(data) == ['/**'], data.keys()
        assert list(data['/**']) == ['ros__parameters']
        out[spec.label] = (spec, data['/**']['ros__parameters'])
    return out


def _same(a, b):
    """Exact equality of numbers and lists, types included (1 is not 1.0)."""
    if isinstance(a, (list, tuple)):
        return isinstance(b, list) and len(a) == len(b) and all(
            _same(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return isinstance(b, float) and (a == b or (math.isnan(a) and math.isnan(b)))
    return type(a) is type(b) and a == b


def test_plan_lists_every_node(scenario):
    files = _files(scenario)
    assert list(files) == ['unicycle_sim', 'robot1_leader_trajectory',
                           'robot2_follower_controller', 'robot3_follower_controller',
                           'recorder']
    specs = {label: spec for label, (spec, _) in files.items()}
    assert specs['unicycle_sim'].namespace == '' and specs['recorder'].namespace == ''
    assert specs['robot2_follower_controller'].fqn == '/robot2/follower_controller'
    assert specs['robot1_leader_trajectory'].module == 'formation_control.nodes.leader_trajectory'
    assert specs['unicycle_sim'].module == 'sim_nodes.simulator_node'


def test_simulator_gets_the_exact_initial_states(scenario):
    _, p = _files(scenario)['unicycle_sim']
    assert p['robots'] == list(scenario.robots)
    assert p['autostart'] is False and p['use_sim_time'] is True and p['mode'] == 'lockstep'
    for key in ('control_period', 'integration_step', 'duration', 'fluctuation_range'):
        assert _same(getattr(scenario, key), p[key]), key
    assert _same(scenario.seed, p['seed']) and p['slip'] is scenario.slip
    for name, spec in scenario.robots.items():
        # the followers' poses are computed (place_follower): long decimals, exact here
        assert _same(list(spec.pose), p[f'{name}.pose']), name
        assert _same(list(spec.velocity), p[f'{name}.velocity'])
        d = spec.disturbance
        assert _same(list(d['amplitude']), p[f'{name}.disturbance_amplitude'])
        assert _same(d['frequency'], p[f'{name}.disturbance_frequency'])
        assert _same(d['phase'], p[f'{name}.disturbance_phase'])
        assert _same(list(d['offset']), p[f'{name}.disturbance_offset'])
        # no explicit fluctuation: the simulator draws it from (seed, name) as the loop does
        assert (f'{name}.fluctuation' in p) == (spec.fluctuation is not None)
    assert any(repr(v) != f'{v:.6g}' for v in scenario.robots['robot2'].pose)


def test_followers_get_the_exact_gains_and_period(scenario):
    files = _files(scenario)
    for name in scenario.followers:
        spec = scenario.robots[name]
        _, p = files[f'{name}_follower_controller']
        assert p['leader'] == spec.leader and p['controller'] == spec.controller
        assert _same(spec.desired[0], p['desired_l']) and _same(spec.desired[1], p['desired_psi'])
        assert p['desired_psi'] == math.pi / 2
        assert _same(scenario.control_period, p['control_period'])
        assert _same(scenario.robot_radius, p['robot_radius'])
        # finite defaults: 4 x the base's a_max = v_max / accel_time = 2 / 0.1 and
        # beta_max = a_max / r
        assert p['a_max'] == 4 * 20.0 and p['beta_max'] == 4 * 20.0 / scenario.robot_radius
        cls = CONTROLLERS[spec.controller]
        gains = cls.validate(scenario.gains_for(name))
        assert {k for k in p if k.startswith('gains.')} == {f'gains.{k}' for k in cls.spec}
        for key, (kind, _, _) in cls.spec.items():
            value = gains[key]
            expected = {'pair': lambda v: [float(x) for x in v],
                        'odd_pair': lambda v: [int(x) for x in v],
                        'float': float, 'bool': bool}[kind](value)
            assert _same(expected, p[f'gains.{key}']), (key, expected, p[f'gains.{key}'])


def test_leader_gets_its_trajectory(scenario):
    _, p = _files(scenario)['robot1_leader_trajectory']
    spec = scenario.robots['robot1']
    kind, params = spec.trajectory
    assert p['trajectory.type'] == kind == 'circle'
    assert _same(params['v'], p['trajectory.v']) and _same(params['omega'],
                                                           p['trajectory.omega'])
    assert _same(list(spec.pose), p['trajectory.start_pose'])
    defaults = {'k_x': 1.0, 'k_y': 4.0, 'k_theta': 2.0}
    for key in ('k_v', 'k_omega', 'k_x', 'k_y', 'k_theta'):
        want = spec.tracking_gains.get(key, defaults.get(key))
        assert _same(float(want), p[f'tracking_gains.{key}']), key
    assert LeaderController(None).k_y == p['tracking_gains.k_y']
    assert _same(scenario.control_period, p['control_period'])


def test_recorder_and_realtime(scenario, tmp_path):
    files = _files(scenario, 'realtime', tmp_path / 'bag')
    _, rec = files['recorder']
    assert rec['output'] == str(tmp_path / 'bag') and 'topics' not in rec  # all topics
    for _, p in files.values():
        assert p['use_sim_time'] is False
    assert files['unicycle_sim'][1]['mode'] == 'realtime'
    listed = load_scenario(PAPER)
    listed.record_topics = ['/clock', '/robot2/odom']
    rec = dict(node_params.recorder_params(listed, 'lockstep', 'bag', 'lz4'))
    assert rec['topics'] == ['/clock', '/robot2/odom'] and rec['compression'] == 'lz4'


@pytest.mark.parametrize('value', [0.1, 1e-05, 3.2 * math.pi / 4, -0.454508497187474, 1e300,
                                   5e-324, 2.5e-7, 123456789.123, -0.0, 1.0, math.inf,
                                   -math.inf])
def test_floats_round_trip(value):
    text = node_params.format_float(value)
    back = yaml.safe_load(f'v: {text}')['v']
    assert isinstance(back, float), (value, text)
    assert back == value and math.copysign(1.0, back) == math.copysign(1.0, value), text


def test_random_floats_round_trip():
    rng = random.Random(7)
    values = [rng.uniform(-1, 1) * 10.0 ** rng.randint(-30, 30) for _ in range(2000)]
    text = node_params.params_file_text({'x': values})
    assert yaml.safe_load(text)['/**']['ros__parameters']['x'] == values
    nan = yaml.safe_load('v: ' + node_params.format_float(math.nan))['v']
    assert math.isnan(nan)


def test_values_and_empty_lists():
    text = node_params.params_file_text({'s': 'robot "1"', 'b': True, 'i': 3, 'l': [],
                                         'names': ['a', 'b'], 'ints': [1, 3]})
    p = yaml.safe_load(text)['/**']['ros__parameters']
    assert p == {'s': 'robot "1"', 'b': True, 'i': 3, 'names': ['a', 'b'], 'ints': [1, 3]}
    with pytest.raises(TypeError):
        node_params.format_value({'a': 1})


def test_schedule_is_passed_on(tmp_path):
    text = PAPER.read_text().replace(
        '    desired: {l: 0.13, psi: pi/2}',
        '    desired: {l: 0.13, psi: pi/2}\n    schedule: [{t: 15.0, l: 0.2, psi: 2*pi/3}]\n'
        '    transition_time: 2.5', 1)
    path = tmp_path / 'sched.yaml'
    path.write_text(text)
    sc = load_scenario(path)
    p = node_params.follower_params(sc, 'robot2', 'lockstep')
    assert p['schedule.t'] == [15.0] and p['schedule.l'] == [0.2]
    assert p['schedule.psi'] == [2 * math.pi / 3] and p['transition_time'] == 2.5
    assert 'schedule.t' not in node_params.follower_params(sc, 'robot3', 'lockstep')


def test_the_simulator_waits_for_every_reader_of_its_first_messages(scenario):
    """The paper's circle: the leader and both followers read robot1, each robot its own."""
    files = _files(scenario, 'lockstep')
    _, sim = files['unicycle_sim']
    # robot1/odom: its leader node, robot2's and robot3's controllers, the recorder.
    assert [sim[f'{r}.odom_subscribers'] for r in ('robot1', 'robot2', 'robot3')] == [4, 2, 2]
    # /clock: the recorder's recording and its time source, the orchestrator's monitor.
    assert sim['clock_subscribers'] == 3
    assert 'clock_subscribers' not in _files(scenario, 'realtime')['unicycle_sim'][1]


def test_start_subscribers_match_the_expected_graph():
    """A chain (robot3 follows robot2) with a topic list: the counts the graph implies."""
    from formation_control.orchestration import graph
    data = yaml.safe_load(PAPER.read_text(encoding='utf-8'))
    data['robots']['robot3']['leader'] = 'robot2'
    data['record'] = {'topics': ['/robot2/odom', '/robot3/cmd_accel']}
    chain = parse_scenario(data)
    plan = node_params.node_plan(chain, 'realtime', '/tmp/bag')
    edges = graph.expected_graph(chain, plan, 'realtime')
    counts = node_params.start_subscribers(chain, 'realtime')
    for name in chain.robots:
        topic = f'/{name}/odom'
        readers = sum(1 for t, kind, _ in edges if t == topic and kind == 'sub')
        assert counts[topic] == readers + (topic in chain.record_topics), topic
    assert counts == {'/robot1/odom': 2, '/robot2/odom': 3, '/robot3/odom': 1}
