"""Beyond the paper, through DDS, in lockstep: each run must give the offline loop's metrics.

* The wedge5 scenario: a formation change (column to wedge at t = 10 s along minimum-jerk
  references) in a 5-robot leader tree (robot4 and robot5 follow followers), with the smooth
  DIT-SMC + NDOB.
* The paper scenario with every follower on ``smooth_dit_smc_ndob`` (``--controller``).
* The paper scenario with robot2 starting 1e-6 rad short of the ±π cut of its bearing error:
  its error crosses ±π at once and the follower node's law stays continuous through it
  (doc/bearing_wrap.md), as the offline loop's.
"""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from formation_control.formation.scenario import load_scenario

from support.runs import run_and_offline

pytest.importorskip('rclpy', reason='the DDS tests need rclpy')


SCENARIOS = Path(__file__).resolve().parents[2] / 'config' / 'scenarios'
WEDGE = SCENARIOS / 'wedge5.yaml'
PAPER = SCENARIOS / 'paper_circle.yaml'
DURATION = 14.0   # the change at 10 s and its 3 s transition


def test_wedge_formation_change_through_dds_equals_offline(tmp_path, domain_id):
    dds, offline = run_and_offline([WEDGE, '--domain-id', domain_id], load_scenario(WEDGE), 14.0,
                                   tmp_path / 'runs')   # 14 s: the change at 10 s, 3 s long
    assert set(dds) == {'robot2', 'robot3', 'robot4', 'robot5'}
    # the change really happened: robot3 ends at its wedge place, not its column place
    assert offline.followers['robot3']['l'][-1] == pytest.approx(0.5, abs=5e-3)


def test_smooth_controller_through_dds_equals_offline(tmp_path, domain_id):
    scenario = load_scenario(PAPER).with_controller('smooth_dit_smc_ndob')
    dds, _ = run_and_offline([PAPER, '--controller', 'smooth_dit_smc_ndob',
                              '--domain-id', domain_id],
                             scenario, 9.0, tmp_path / 'runs')
    for follower in ('robot2', 'robot3'):    # it settles (doc/derivation.md §5: about 3.5 s)
        assert 3.0 < dds[follower]['settling_time_2pct'] < 4.0, dds[follower]


def test_a_start_at_the_pi_cut_through_dds_equals_offline(tmp_path, domain_id):
    data = yaml.safe_load(PAPER.read_text(encoding='utf-8'))
    data['robots']['robot2']['initial'].update(l=1.0, psi=-math.pi / 2 + 1e-6)
    path = tmp_path / 'paper_at_the_cut.yaml'
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    dds, offline = run_and_offline([path, '--domain-id', domain_id], load_scenario(path), 6.0,
                                   tmp_path / 'runs')
    e_psi = offline.followers['robot2']['e_psi']
    assert np.min(e_psi) < -math.pi          # it crossed (the wrapped error would be > 0 there)
    assert not offline.followers['robot2']['braking'].any()
    assert dds['robot2']['settling_time_2pct'] is not None   # within 2 % at the end
