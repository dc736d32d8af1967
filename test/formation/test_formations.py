"""Larger and deeper formations offline.

The 5-robot wedge (a leader tree of depth 2 with a formation change) and the 10-robot column;
and why a deep chain is not used for the column.
"""

import copy
import math
import os

import numpy as np
import pytest

from formation_control.formation.closed_loop import min_distance, simulate
from formation_control.formation.scenario import load_scenario

SCENARIOS = os.path.join(os.path.dirname(__file__), '..', '..', 'config', 'scenarios')
DIAMETER = 0.1


@pytest.mark.parametrize('name', ['wedge5', 'column10'])
def test_formation_converges_without_collisions(name):
    sc = load_scenario(os.path.join(SCENARIOS, f'{name}.yaml'))
    run = simulate(sc)
    assert min_distance(run) > DIAMETER
    for follower in sc.followers:
        f = run.followers[follower]
        spec = sc.robots[follower]
        target = spec.schedule[-1][1:] if spec.schedule else spec.desired
        assert f['l'][-1] == pytest.approx(target[0], abs=5e-3), follower
        assert abs(math.remainder(f['psi'][-1] - target[1], 2 * math.pi)) < 5e-3, follower
        tail = run.t > sc.duration * 2 / 3
        assert np.max(np.abs(f['e_l'][tail])) < 0.01 and not f['braking'].any()


def test_a_deep_chain_amplifies_yaw_motion():
    """Show that a follower directly behind turns at about (l/r)× its leader's yaw rate.

    In a chain (robot k follows robot k−1) the yaw chatter's total variation grows several
    times per level: the reason column10 has every follower follow the leader.
    """
    sc = copy.deepcopy(load_scenario(os.path.join(SCENARIOS, 'column10.yaml')))
    names = list(sc.robots)[:5]
    sc.robots = {n: sc.robots[n] for n in names}
    for k, n in enumerate(names[1:], start=1):
        sc.robots[n].leader = names[k - 1]
        sc.robots[n].desired = (0.4, math.pi)
    sc.robots['robot1'].trajectory = ('line', {'v': 0.3})
    sc.duration = 10.0
    metrics = simulate(sc).metrics()
    tv = [metrics[n]['tv_beta'] for n in names[1:]]
    assert all(b > 3 * a for a, b in zip(tv, tv[1:])), tv
