"""The bearing error through ±π (doc/bearing_wrap.md).

A unit check that a 2π jump of the wrapped error leaves every law's sliding variable continuous,
and a coarse closed-loop sweep: every law reaches the paper's follower formation from initial
bearing errors over (−π, π], including starts within 1e-6 rad of ±π on either side.
"""

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from formation_control.formation.closed_loop import simulate
from formation_control.controllers import CONTROLLERS, make_controller
from formation_control.controllers.base import ContinuousAngle
from formation_control.core.geometry import FormationState, place_follower, RobotMeasurement, \
    wrap_angle
from formation_control.formation.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'
R = 0.05
PSI_D = math.pi / 2


def formation_state(psi, l=0.5, psi_dot=0.0):
    """Return the FormationState of a follower at (l, ψ) from a leader at the origin, heading 0.

    The follower moves sideways (v_lat) so that ψ̇ = ``psi_dot`` (rad/s): ψ̇ = ẇ·e⊥(α)/l.
    """
    leader = RobotMeasurement(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    x, y = place_follower(0.0, 0.0, 0.0, l, psi, 0.0, R)
    # world velocity l ψ̇ e⊥(ψ), in the follower's body frame (θ_k = 0): (v, v_lat)
    follower = RobotMeasurement(x, y, 0.0, -l * psi_dot * math.sin(psi),
                                l * psi_dot * math.cos(psi), 0.0)
    return FormationState(leader, follower, R)


def test_continuous_angle_counts_turns_and_is_exact_without_a_wrap():
    track = ContinuousAngle()
    assert track.update(0.3) == 0.3 and track.update(-0.2) == -0.2   # bit for bit, k = 0
    assert track.update(1.5) == 1.5 and track.update(math.pi - 0.1) == math.pi - 0.1
    assert track.update(-math.pi + 0.1) == pytest.approx(math.pi + 0.1, abs=1e-15)
    assert track.update(-math.pi + 0.5) == pytest.approx(math.pi + 0.5, abs=1e-15)
    assert track.update(math.pi - 0.1) == pytest.approx(math.pi - 0.1, abs=1e-15)
    assert track.turns == 0
    assert track.update(-math.pi + 0.1) == pytest.approx(math.pi + 0.1, abs=1e-15)
    assert track.update(math.pi - 0.2) == pytest.approx(math.pi - 0.2, abs=1e-15)
    assert track.update(-math.pi + 0.2) == pytest.approx(math.pi + 0.2, abs=1e-15)
    assert track.update(math.pi - 0.3) == pytest.approx(math.pi - 0.3, abs=1e-15)
    assert track.update(-math.pi + 0.3) == pytest.approx(math.pi + 0.3, abs=1e-15)
    # the other way round: two turns down
    track = ContinuousAngle()
    for k, e in enumerate(np.linspace(0.0, -4.5 * math.pi, 200)):
        assert track.update(wrap_angle(e)) == pytest.approx(e, abs=1e-12), k
    assert track.turns == -2


@pytest.mark.parametrize('kind', list(CONTROLLERS))
def test_a_crossing_of_pi_leaves_the_sliding_variable_continuous(kind):
    """ψ crosses ψ_d + π between two steps (2 µrad apart): s_ψ moves by O(µrad), not 2π c."""
    delta = 1e-6
    ctrl = make_controller(kind, 0.01, R)
    ref = (0.5, PSI_D, 0.0, 0.0, 0.0, 0.0)
    psi_dot = 2.0 * delta / 0.01      # the rate that makes the two samples consistent
    before = formation_state(PSI_D + math.pi - delta, psi_dot=psi_dot)
    after = formation_state(PSI_D + math.pi + delta, psi_dot=psi_dot)
    assert wrap_angle(after.psi - PSI_D) == pytest.approx(-math.pi + delta)   # wrapped: jumps
    ctrl.step(before, ref)
    s_before, e_before = ctrl.s[1], ctrl.e[1]
    ctrl.step(after, ref)
    assert ctrl.e[1] - e_before == pytest.approx(2.0 * delta, abs=1e-12)
    # the surfaces' ψ gains (γ, c_s ≈ 1..4) times the 2 µrad step, plus one step of e_I
    # (T λ |e1|^{a2} ≲ 0.01 · 4π) for the DIT surface: far below the 2π c jump of the old law
    assert abs(ctrl.s[1] - s_before) < 0.2, (kind, s_before, ctrl.s[1])


def test_the_dit_surface_after_a_crossing_equals_the_unwrapped_law():
    """s_ψ after the crossing is e1 + λ e_I computed with e0 = π + δ (the law in ℝ)."""
    delta = 1e-6
    ctrl = make_controller('dit_smc', 0.01, R)
    p = ctrl.params
    gamma, lam, a2 = p['gamma'][1], p['lam'][1], p['q2'][1] / p['p2'][1]
    ref = (0.5, PSI_D, 0.0, 0.0, 0.0, 0.0)
    ctrl.step(formation_state(PSI_D + math.pi - delta), ref)
    ctrl.step(formation_state(PSI_D + math.pi + delta), ref)
    e1_0 = gamma * (math.pi - delta)            # ė0 = 0 at both samples
    e_int = -e1_0 / lam + 0.01 * e1_0 ** a2     # e_I(0) = −e1(0)/λ, one Euler step
    e1_1 = gamma * (math.pi + delta)
    assert ctrl.s[1] == pytest.approx(e1_1 + lam * e_int, abs=1e-9)


def _follower_case(data, kind, l0, e0, duration):
    d = copy.deepcopy(data)
    d['duration'] = duration
    spec = d['robots']['robot2']
    spec['controller'] = kind
    spec['initial'] = {'l': l0, 'psi': PSI_D + e0, 'theta': 0.0}
    # the paper's model has no top speed: from behind at l0 = 1 m the laws ask for up to
    # 3.5 m/s; the default base (2 m/s, doc/realtime_safety.md) caps it, and super-twisting
    # then does not converge within 30 s (its integral winds up against a speed limit it does
    # not see: doc/bearing_wrap.md). This test is about the bearing, so the base is fast.
    spec['body'] = {'v_max': 10.0, 'omega_max': 200.0}
    return parse_scenario(d)


# initial bearing errors over (−π, π]: a coarse grid and the four starts at ±(π − 1e-6), π
BEARINGS = (-math.pi + 1e-6, -2.0, -1.0, 0.0, 1.0, 2.0, math.pi - 1e-6, math.pi)


@pytest.mark.parametrize('kind', list(CONTROLLERS))
def test_every_law_reaches_the_formation_from_every_initial_bearing(kind):
    """Paper's follower (robot2: l_d = 0.13 m, ψ_d = π/2), alone behind the circling leader.

    Converged: over the last 0.1 s of an 8 s run the geometric errors (recomputed from the
    robots' true states, not the controller's log) are within 1 cm and 0.02 rad, and the
    follower never braked. The laws settle to 2 % in 3.5–4 s from the paper's start
    (test_paper); 8 s leaves room for the longer transients of the worst bearings. Not the
    whole last second: the laws without an observer take occasional kicks of a few cm that
    decay in ~0.5 s, with or without a crossing (doc/bearing_wrap.md, "What is not fixed").
    """
    data = yaml.safe_load(PAPER.read_text(encoding='utf-8'))
    del data['robots']['robot3']
    failures = []
    for l0 in (0.2, 0.6, 1.0):
        for e0 in BEARINGS:
            sc = _follower_case(data, kind, l0, e0, 8.0)
            run = simulate(sc)
            fol = run.followers['robot2']
            tail = run.t >= run.t[-1] - 0.1
            worst_l = worst_psi = 0.0
            for n in np.flatnonzero(tail):
                lead, own = run.states['robot1'][n + 1], run.states['robot2'][n + 1]
                fs = FormationState(RobotMeasurement(*lead[:3], 0.0, 0.0, 0.0),
                                    RobotMeasurement(*own[:3], 0.0, 0.0, 0.0), sc.robot_radius)
                worst_l = max(worst_l, abs(fs.l - 0.13))
                worst_psi = max(worst_psi, abs(wrap_angle(fs.psi - PSI_D)))
            if fol['braking'].any() or worst_l > 0.01 or worst_psi > 0.02:
                failures.append((l0, e0, worst_l, worst_psi, bool(fol['braking'].any())))
    assert not failures, failures
