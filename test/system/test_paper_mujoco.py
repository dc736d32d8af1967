"""The paper's formation on MuJoCo bases through cmd_vel (paper_circle_mujoco.yaml).

* formation-run in lockstep exits 0 and gives the offline loop's metrics (within 1e-9: the same
  MuJoCo physics, stepped with the same commands);
* its bag holds every robot's cmd_vel as geometry_msgs/msg/TwistStamped beside the odometry,
  and formation-analyze reads it;
* over the scenario's 30 s (offline) both followers are inside 5 % of their initial
  formation error from t = 10 s on.
"""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from formation_control.formation import closed_loop
from formation_control.formation.scenario import load_scenario

from support.runs import run_and_offline

pytest.importorskip('mujoco')
pytest.importorskip('rclpy', reason='the DDS tests need rclpy')


SCENARIO = Path(__file__).resolve().parents[2] / 'config' / 'scenarios' / \
    'paper_circle_mujoco.yaml'


def test_followers_inside_5_percent_from_10_s_on():
    run = closed_loop.simulate(load_scenario(SCENARIO))
    assert run.t[-1] >= 29.9
    late = run.t >= 10.0
    for name, f in run.followers.items():
        for channel in ('e_l', 'e_psi'):
            e = np.abs(f[channel])
            assert e[late].max() <= 0.05 * e[0], (name, channel, e[late].max() / e[0])
        assert not f['braking'].any(), name


def test_formation_run_on_mujoco_bases(tmp_path, domain_id):
    scenario = load_scenario(SCENARIO)
    dds, _ = run_and_offline([SCENARIO, '--domain-id', domain_id], scenario, 12.0,
                             tmp_path / 'runs')
    for name in ('robot2', 'robot3'):
        assert dds[name]['settling_time_5pct'] < 10.0, dds[name]
    run_dir = next(p for p in (tmp_path / 'runs').iterdir() if p.is_dir())
    meta = yaml.safe_load((run_dir / 'bag' / 'metadata.yaml').read_text())
    topics = {t['topic_metadata']['name']: t for t in
              meta['rosbag2_bagfile_information']['topics_with_message_count']}
    for robot in ('robot1', 'robot2', 'robot3'):
        vel = topics[f'/{robot}/cmd_vel']
        assert vel['topic_metadata']['type'] == 'geometry_msgs/msg/TwistStamped'
        assert vel['message_count'] == 1201          # one per step, t = 0 .. 12 s
        assert topics[f'/{robot}/odom']['topic_metadata']['type'] == 'nav_msgs/msg/Odometry'
    result = subprocess.run([sys.executable, '-m', 'formation_control.cli.analyze', 'metrics',
                             str(run_dir / 'bag')], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'robot2' in result.stdout and 'robot3' in result.stdout, result.stdout
    csv_dir = tmp_path / 'csv'
    result = subprocess.run([sys.executable, '-m', 'formation_control.cli.analyze', 'export',
                             str(run_dir / 'bag'), '--csv', str(csv_dir)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    rows = list(csv.DictReader(open(csv_dir / 'robot_robot2.csv', encoding='utf-8')))
    v = np.array([float(r['v_cmd']) for r in rows])
    w = np.array([float(r['omega_cmd']) for r in rows])
    assert len(v) == 1201 and np.isfinite(v).all() and np.isfinite(w).all()
    # the scenario's limits, seen in the recorded commands: |v| <= 1.5 m/s, |Δv| <= a_max T,
    # |Δω| <= beta_max T (2 m/s² and 10 rad/s² at T = 10 ms); the base is driven from them
    assert np.abs(v).max() <= 1.5 and np.abs(np.diff(v)).max() <= 2.0 * 0.01 + 1e-12
    assert np.abs(np.diff(w)).max() <= 10.0 * 0.01 + 1e-12
    assert np.abs(np.diff(w)).max() > 0.09        # and they bind (the law asks for more)
