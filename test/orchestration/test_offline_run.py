"""``formation-run SCENARIO --offline`` against a lockstep run over DDS (same fixture).

* Its metrics.json metrics equal the lockstep run's (paper scenario, 12 s: test/conftest.py's
  ``lockstep_run``) within 1e-9, and so does the minimum distance.
* Its bag has the lockstep bag's topic/type set and message counts; ``formation-analyze
  metrics`` reads it with the numbers of metrics.json; formation-replay plays it into the
  recorder message for message.
* Without DDS: the run directory's layout, and the bag's saturation messages on a scenario
  with input limits against the controller's own count of clipped steps.

ROS_DOMAIN_IDs from the domain_id fixture (test/conftest.py).
"""

import json
from pathlib import Path
import subprocess
import sys

import pytest
import yaml

from formation_control.formation import closed_loop
from formation_control.analysis import offline_bag
from formation_control.bag import open_bag
from formation_control.orchestration.graph import recorder_topics
from formation_control.formation.scenario import load_scenario, parse_scenario

from support.metrics import assert_metrics_equal
from support.analyze import cli, LOCKSTEP_DURATION
from support.replay import messages, OWN_TOPICS, record_replay

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'


def run_offline(tmp_path, *args, scenario=PAPER):
    """Run ``formation-run SCENARIO --offline`` (a subprocess); return (code, run dir, stderr)."""
    out = tmp_path / 'runs'
    result = subprocess.run(
        [sys.executable, '-m', 'formation_control.cli.run', str(scenario), '--offline',
         '--quiet', '--out', str(out), *[str(a) for a in args]], cwd=ROOT, text=True,
        capture_output=True, timeout=300)
    dirs = [p for p in out.iterdir() if p.is_dir()] if out.exists() else []
    return result.returncode, (dirs[0] if len(dirs) == 1 else None), result.stderr


def bag_types(bag):
    with open_bag(bag) as reader:
        return {info.name: info.type for info in reader.topics()}


def test_offline_run_directory_without_dds(tmp_path):
    code, run_dir, err = run_offline(tmp_path, '--duration', 1.0)
    assert code == 0, err
    assert run_dir.name.startswith('paper_circle-offline-')
    assert {p.name for p in run_dir.iterdir()} == {'scenario.yaml', 'bag', 'metrics.json'}
    data = json.loads((run_dir / 'metrics.json').read_text())
    assert data['mode'] == 'offline' and data['completed'] and data['problems'] == []
    assert data['samples'] == {'robot2': 100, 'robot3': 100}
    sc = load_scenario(run_dir / 'scenario.yaml')
    assert sc.duration == 1.0
    want, _ = recorder_topics(sc, 'lockstep')
    assert set(bag_types(run_dir / 'bag')) == set(want) | set(offline_bag.ROSOUT)
    # metrics of the offline loop itself (the bag is a faithful record of it)
    sim = closed_loop.simulate(sc).metrics()
    for follower, metrics in sim.items():
        for key, value in metrics.items():
            got = data['metrics'][follower][key]
            assert (got is None) == (value is None) and (value is None or got == value), key


def test_saturation_messages_count_the_clipped_steps(tmp_path):
    data = yaml.safe_load(PAPER.read_text(encoding='utf-8'))
    data['duration'] = 2.0
    data['robots']['robot2']['limits'] = {'a_max': 3.0, 'beta_max': 40.0}
    sc = parse_scenario(data)
    run = offline_bag.simulate_with_final_answer(sc)
    clipped = run.followers['robot2']['saturation_count']
    assert clipped > 0
    bag = tmp_path / 'bag'
    offline_bag.write_bag(bag, sc, run)
    with open_bag(bag) as reader:
        counts = {info.name: info.count for info in reader.topics()}
    assert counts['/robot2/formation/saturation'] == clipped
    assert counts['/robot3/formation/saturation'] == 0


def test_bad_mode_with_offline_exits_2(tmp_path):
    code, run_dir, err = run_offline(tmp_path, '--mode', 'realtime')
    assert code == 2 and run_dir is None
    assert err.count('\n') == 1 and '--offline' in err and 'realtime' in err


# --- against a lockstep run over DDS ------------------------------------------------------------

# the helpers and the lockstep fixture of the bag-analysis and replay tests, not copies


@pytest.fixture(scope='module')
def offline_dir(tmp_path_factory):
    code, run_dir, err = run_offline(tmp_path_factory.mktemp('offline'), '--duration',
                                     LOCKSTEP_DURATION)
    assert code == 0, err
    return run_dir


def test_offline_metrics_equal_the_lockstep_run(lockstep_run, offline_dir):  # noqa: F811
    lockstep = json.loads((lockstep_run / 'metrics.json').read_text())
    offline = json.loads((offline_dir / 'metrics.json').read_text())
    assert offline['samples'] == lockstep['samples']
    worst = assert_metrics_equal(offline['metrics'], lockstep['metrics'], 1e-9)
    print(f'largest |offline − lockstep| over every metric: {worst!r}')
    assert offline['min_distance'] == pytest.approx(lockstep['min_distance'], abs=1e-12)


def bag_counts(bag):
    with open_bag(bag) as reader:
        return {info.name: info.count for info in reader.topics()}


def test_offline_bag_has_the_lockstep_topics_types_and_counts(
        lockstep_run, offline_dir):  # noqa: F811
    assert bag_types(offline_dir / 'bag') == bag_types(lockstep_run / 'bag')
    # every data topic message for message; not the nodes' logs nor the simulator's
    # minimum distance (published on a wall-clock timer in a lockstep run)
    skip = OWN_TOPICS | {'/unicycle_sim/min_distance'}
    offline, lockstep = bag_counts(offline_dir / 'bag'), bag_counts(lockstep_run / 'bag')
    assert {t: c for t, c in offline.items() if t not in skip} == \
        {t: c for t, c in lockstep.items() if t not in skip}


def test_formation_analyze_reads_the_offline_bag(offline_dir):
    code, stdout, stderr = cli('metrics', offline_dir / 'bag', '--json', '-')
    assert code == 0, stderr
    got = json.loads(stdout)['metrics']
    want = json.loads((offline_dir / 'metrics.json').read_text())['metrics']
    assert_metrics_equal(got, want, 0.0)


def test_formation_replay_plays_the_offline_bag(tmp_path, domain_id):
    code, run_dir, err = run_offline(tmp_path, '--duration', 1.0)
    assert code == 0, err
    source = [m for m in messages(run_dir / 'bag') if m[0] not in OWN_TOPICS]
    # the nodes' own /rosout and /parameter_events are not replayed (as for a lockstep bag)
    topics = sorted(set(bag_types(run_dir / 'bag')) - OWN_TOPICS)
    _, again = record_replay(run_dir / 'bag', tmp_path / 'again', domain_id, '--topics', *topics)
    assert sorted((t, d) for t, _, d in again) == sorted((t, d) for t, _, d in source)


def test_an_offline_run_whose_robots_collide_exits_3_naming_them(tmp_path):
    # robot3 told to hold robot2's place: both converge on one point, as formation-run's DDS
    # runs an offline run that ends with bodies touching is unsafe, exit 3 (doc/exit_codes.md)
    data = yaml.safe_load(PAPER.read_text())
    data['robots']['robot3']['desired'] = dict(data['robots']['robot2']['desired'])
    scenario = tmp_path / 'same_place.yaml'
    scenario.write_text(yaml.safe_dump(data))
    out = tmp_path / 'runs'
    result = subprocess.run(
        [sys.executable, '-m', 'formation_control.cli.run', str(scenario), '--offline',
         '--quiet', '--out', str(out), '--duration', '8'], cwd=ROOT, text=True,
        capture_output=True, timeout=300)
    assert result.returncode == 3, result.stderr
    unsafe = [line for line in result.stdout.splitlines() if line.startswith('UNSAFE: ')]
    assert len(unsafe) == 1 and 'robot2 and robot3 collided' in unsafe[0], result.stdout
    # the closest approach the verdict names is the offline loop's own, to the 4 printed digits
    sc = parse_scenario(dict(data, duration=8.0))
    closest = closed_loop.min_distance(closed_loop.simulate(sc))
    assert closest < 0.06 and f'{closest:.4f} m apart' in unsafe[0], (closest, unsafe)
    (run_dir,) = out.iterdir()
    assert json.loads((run_dir / 'metrics.json').read_text())['unsafe'] == [unsafe[0][8:]]
