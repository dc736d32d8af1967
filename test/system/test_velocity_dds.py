"""Velocity commands through DDS in lockstep: the offline loop's run, within 1e-9.

TwistStamped on cmd_vel to unicycle_sim's kinematic bases (support.metrics' comparison of every
metric).
"""

import math
from pathlib import Path

import pytest
import yaml

from formation_control.formation.scenario import load_scenario

from support.runs import run_and_offline

pytest.importorskip('rclpy', reason='the DDS tests need rclpy')


PAPER = Path(__file__).resolve().parents[2] / 'config' / 'scenarios' / 'paper_circle.yaml'


def velocity_scenario(tmp_path, interface='twist_stamped', lag=0.05, limits=None):
    """Write the paper scenario with every robot on ``interface``; return its path."""
    data = yaml.safe_load(PAPER.read_text())
    data['velocity_lag'] = lag
    for robot in data['robots'].values():
        robot['command_interface'] = interface
        if limits is not None:
            robot['limits'] = dict(limits)
    path = tmp_path / 'paper_velocity.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def test_twist_stamped_lockstep_equals_offline(tmp_path, domain_id):
    # a lag and a v_max that binds (the followers start 0.5 m behind a 0.5 m/s leader) so
    # that the lagged model and the clamp are both on the compared path
    path = velocity_scenario(tmp_path, lag=0.05, limits={'v_max': 0.6, 'omega_max': 3.0})
    scenario = load_scenario(path)
    dds, offline = run_and_offline([path, '--domain-id', domain_id], scenario, 4.0,
                                   tmp_path / 'runs')
    assert set(dds) == {'robot2', 'robot3'}
    # the runs are the velocity runs: the commanded speed hit its limit
    v = [math.hypot(s[3], s[4]) for s in offline.states['robot3']]
    assert 0.59 < max(v) <= 0.6 + 1e-9


def test_plain_twist_lockstep_equals_offline(tmp_path, domain_id):
    # a Twist has no stamp: the simulator takes the first one after each step's odometry
    path = velocity_scenario(tmp_path, interface='twist', lag=0.0)
    dds, _ = run_and_offline([path, '--domain-id', domain_id], load_scenario(path), 3.0,
                             tmp_path / 'runs')
    assert set(dds) == {'robot2', 'robot3'}
