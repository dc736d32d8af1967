"""Controllers and the NDOB against doc/derivation.md §5–7.

Closed forms, an independent numpy implementation of the law, the paper's sign error, and
parameter validation.
"""

import math

import numpy as np
import pytest

from formation_control.formation.closed_loop import simulate
from formation_control.controllers import CONTROLLERS, make_controller, ParameterError
from formation_control.controllers.base import sig
from formation_control.controllers.dit_smc import DitSmcNdob, settling_estimate
from formation_control.bench.numpy_reference import NumpyDitSmcNdob
from formation_control.core.geometry import FormationState, RobotMeasurement
from formation_control.core.observer import SampledNDOB
from formation_control.formation.scenario import load_scenario

PAPER = 'config/scenarios/paper_circle.yaml'


@pytest.fixture(scope='module')
def paper():
    import os
    return load_scenario(os.path.join(os.path.dirname(__file__), '..', '..', PAPER))


def test_signed_powers_of_negative_numbers():
    assert sig(-8.0, 1.0 / 3.0) == pytest.approx(-2.0)          # real odd root
    assert sig(-2.0, 9.0 / 7.0) == pytest.approx(-(2.0 ** (9.0 / 7.0)))
    assert sig(2.0, 9.0 / 7.0) == pytest.approx(2.0 ** (9.0 / 7.0))
    assert sig(0.0, 3.0 / 5.0) == 0.0
    assert not isinstance(sig(-0.5, 3.0 / 5.0), complex)
    assert sig(-0.5, 3.0 / 5.0) == pytest.approx(-(0.5 ** 0.6))


def measurement_pair(rng):
    leader = RobotMeasurement(0.0, 0.0, rng.uniform(-3, 3), rng.uniform(0, 1),
                              rng.uniform(-0.1, 0.1), rng.uniform(-1, 1))
    follower = RobotMeasurement(rng.uniform(-1, -0.2), rng.uniform(-0.5, 0.5),
                                rng.uniform(-3, 3), rng.uniform(0, 1), rng.uniform(-0.1, 0.1),
                                rng.uniform(-1, 1))
    return FormationState(leader, follower, 0.05)


def test_dit_smc_ndob_matches_the_numpy_reference_along_a_run(paper):
    """Step the float law and the numpy reference on the same states of a closed-loop run."""
    from formation_control.formation.closed_loop import (build_follower, build_leader,
                                                         build_robot, measure)
    fol = build_follower(paper, 'robot2')
    ref_ctrl = NumpyDitSmcNdob(fol.controller.period, fol.controller.params)
    leader_law = build_leader(paper, 'robot1')
    robots = {n: build_robot(paper, n) for n in ('robot1', 'robot2')}
    period = paper.control_period
    worst = 0.0
    for n in range(400):
        t = n * paper.period_ns / 1e9
        m1, m2 = measure(robots['robot1'].state), measure(robots['robot2'].state)
        fs = FormationState(m1, m2, paper.robot_radius)
        expected = ref_ctrl.step(fs, fol.reference(t))
        a, b, problem = fol.command(m1, m2, t)
        assert problem is None
        if n == 0:
            assert fol.controller.s == (0.0, 0.0)   # DIT starts on the surface: s(0) = 0
        worst = max(worst, abs(a - expected[0]) / (1 + abs(a)),
                    abs(b - expected[1]) / (1 + abs(b)))
        np.testing.assert_allclose(fol.controller.dhat, ref_ctrl.dhat, rtol=1e-9, atol=1e-9)
        robots['robot1'].step(leader_law.step(m1, t), t, period, paper.substeps)
        robots['robot2'].step((a, b), t, period, paper.substeps)
    assert worst < 1e-9


def test_dit_smc_step_matches_the_numpy_reference_on_random_states():
    rng = np.random.default_rng(11)
    ctrl = make_controller('dit_smc_ndob', 0.01, 0.05)
    ref_ctrl = NumpyDitSmcNdob(0.01, ctrl.params)
    ref = (0.13, math.pi / 2, 0.0, 0.0, 0.1, -0.2)
    for _ in range(50):
        fs = measurement_pair(rng)
        np.testing.assert_allclose(ctrl.step(fs, ref), ref_ctrl.step(fs, ref), rtol=1e-9,
                                   atol=1e-12)
        np.testing.assert_allclose(ctrl.s, ref_ctrl.s, rtol=1e-9, atol=1e-12)


def test_integrals_use_the_measured_period():
    # issue 11: in realtime the step's period is the measured one (dt), not the nominal T.
    # Super-twisting: w_1 = w_0 - dt k2 sign(s), w_0 = 0 (independent of the code's form).
    # DIT-SMC: e_I,1 = e_I,0 + dt sig^{a2}(e1), so e_I is affine in dt: the increment at
    # 3T is three times the one at T. dt=None is the nominal period bit for bit.
    rng = np.random.default_rng(5)
    ref = (0.13, math.pi / 2, 0.0, 0.0, 0.1, -0.2)
    period = 0.01
    for _ in range(10):
        fs = measurement_pair(rng)
        for dt in (0.005, 0.03):
            st = make_controller('super_twisting', period, 0.05)
            st.step(fs, ref, dt=dt)
            k2 = st.params['k2']
            assert st.w == pytest.approx(
                tuple(-dt * k * math.copysign(1.0, s) for k, s in zip(k2, st.s)), abs=1e-15)
        integral = {}
        for dt in (None, period, 3 * period):
            dit = make_controller('dit_smc', period, 0.05)
            dit.step(fs, ref, dt=dt)
            integral[dt] = np.array(dit.e_integral)
        start = make_controller('dit_smc', period, 0.05)
        start.step(fs, ref, dt=0.0)                     # e_I,0: the initial value alone
        e0 = np.array(start.e_integral)
        assert tuple(integral[None]) == tuple(integral[period])
        assert np.all(integral[period] != e0)
        np.testing.assert_allclose(integral[3 * period] - e0, 3 * (integral[period] - e0),
                                   rtol=1e-12)


def test_sliding_variable_starts_at_zero_in_the_paper_scenario(paper):
    run = simulate(paper, steps=2)
    for name in paper.followers:
        assert run.followers[name]['s_l'][0] == 0.0
        assert run.followers[name]['s_psi'][0] == 0.0
        assert run.followers[name]['s_l'][1] != 0.0 or run.followers[name]['s_psi'][1] != 0.0


class PrintedSignDitSmcNdob(DitSmcNdob):
    """Apply the paper's (31) as printed: −H⁻¹(d̂ − k sign(s) − η s) puts +K sign(s) + η s in v."""

    name = 'printed_sign'

    def _virtual_input(self, fs, ref):
        v1, v2 = super()._virtual_input(fs, ref)
        k1, k2 = self.params['K']
        e1, e2 = self.params['eta']
        s1, s2 = self.s
        sg = (lambda x: (x > 0) - (x < 0))
        return v1 + 2 * (k1 * sg(s1) + e1 * s1), v2 + 2 * (k2 * sg(s2) + e2 * s2)


def test_printed_sign_diverges_where_the_corrected_law_converges(paper, monkeypatch):
    corrected = simulate(paper)
    monkeypatch.setitem(CONTROLLERS, 'printed_sign', PrintedSignDitSmcNdob)
    printed = simulate(paper.with_controller('printed_sign'))
    for name in paper.followers:
        desired_l = paper.robots[name].desired[0]
        good = corrected.followers[name]
        bad = printed.followers[name]
        assert abs(good['e_l'][-1]) < 2e-3
        assert abs(good['e_psi'][-1]) < 5e-3
        # as printed, the follower leaves the formation (doc/derivation.md §6: l ≈ 2.2–2.4 m)
        assert np.nanmax(np.abs(bad['e_l'])) > 5 * desired_l


def test_settling_time_matches_the_analytic_estimate(paper):
    """2 % settling of dit_smc_ndob within 10 % of t1 (1 − 0.02^{1−a2}) (doc/derivation.md §5)."""
    run = simulate(paper)
    metrics = run.metrics()
    ctrl = CONTROLLERS['dit_smc_ndob']
    p = ctrl.validate(paper.gains_for('robot2'))
    for name in paper.followers:
        f = run.followers[name]
        estimate = max(
            settling_estimate(f['e_l'][0], p['gamma'][0], p['lam'][0], p['q2'][0] / p['p2'][0]),
            settling_estimate(f['e_psi'][0], p['gamma'][1], p['lam'][1],
                              p['q2'][1] / p['p2'][1]))
        measured = metrics[name]['settling_time_2pct']
        assert measured is not None
        assert abs(measured - estimate) <= 0.1 * estimate, (name, measured, estimate)
    # the paper scenario's own numbers (doc/derivation.md §5): 3.51 s (f2) and 3.37 s (f3)
    assert settling_estimate(0.3 * math.pi, 4.0, 1.0, 7 / 9) == pytest.approx(3.51, abs=0.01)


def test_ndob_error_decays_with_time_constant_one_over_c():
    """Plant ÿ = G u + d with constant d: e_d(t) = e_d(0) exp(−c t) exactly at the samples."""
    c, period = 20.0, 0.005
    obs = SampledNDOB((c, 2 * c), period)
    d = (1.5, -0.7)
    yd = [0.3, -0.1]
    rng = np.random.default_rng(5)
    errors = []
    for n in range(200):
        dhat = obs.estimate(*yd)
        errors.append((d[0] - dhat[0], d[1] - dhat[1]))
        gu = tuple(rng.uniform(-1, 1, 2))
        obs.update(*gu)
        yd = [yd[k] + period * (gu[k] + d[k]) for k in range(2)]   # exact for constant input
    errors = np.array(errors)
    t = np.arange(200) * period
    np.testing.assert_allclose(errors[:, 0], d[0] * np.exp(-c * t), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(errors[:, 1], d[1] * np.exp(-2 * c * t), rtol=1e-9, atol=1e-12)


def test_ndob_closed_loop_error_starts_at_the_disturbance_and_decays(paper):
    run = simulate(paper)
    metrics = run.metrics()
    for name in paper.followers:
        f = run.followers[name]
        # d̂(0) = 0, so e_d(0) = d(0)
        assert f['dhat_l'][0] == 0.0 and f['dhat_psi'][0] == 0.0
        assert metrics[name]['ndob_error_0'] > 1.0
        # after 5/c = 0.1 s the initial error has decayed into the ripple floor
        assert metrics[name]['ndob_error_rms'] < metrics[name]['ndob_error_0']


@pytest.mark.parametrize('kind,params,name', [
    ('dit_smc', {'p1': [8, 9]}, 'p1'),            # even
    ('dit_smc', {'p1': [7, 9], 'q1': [7, 7]}, 'p1'),   # p1 == q1: a1 = 1
    ('dit_smc', {'p2': [3, 9], 'q2': [5, 7]}, 'p2'),   # p2 < q2
    ('dit_smc', {'p1': [15, 9], 'q1': [7, 7]}, 'p1'),  # a1 > 2
    ('dit_smc', {'K': [-1, 2]}, 'K'),
    ('dit_smc', {'gamma': 0}, 'gamma'),
    ('dit_smc', {'k_e': float('nan')}, 'k_e'),
    ('dit_smc_ndob', {'c': [50, -1]}, 'c'),
    ('smc', {'typo': 1}, 'typo'),
    ('super_twisting', {'k1': 'big'}, 'k1'),
    ('nonsense', {}, 'controller'),
])
def test_bad_parameters_are_refused_with_their_name(kind, params, name):
    with pytest.raises(ParameterError) as info:
        make_controller(kind, 0.01, 0.05, params)
    assert info.value.name == name
    assert name in str(info.value)


def test_runtime_parameter_change_is_all_or_nothing():
    ctrl = make_controller('dit_smc_ndob', 0.01, 0.05)
    with pytest.raises(ParameterError):
        ctrl.set_params({'K': [3.0, 3.0], 'p1': [8, 8]})
    assert ctrl.params['K'] == (2.0, 2.0)
    ctrl.set_params({'K': [3.0, 3.0]})
    assert ctrl.params['K'] == (3.0, 3.0)
    for bad in ({'a_max': 0.0}, {'beta_max': -1.0}):
        with pytest.raises(ParameterError):
            make_controller('smc', 0.01, 0.05, **bad)


def test_saturation_clips_and_counts():
    rng = np.random.default_rng(2)
    ctrl = make_controller('dit_smc', 0.01, 0.05, a_max=0.5, beta_max=3.0)
    for _ in range(20):
        a, b = ctrl.step(measurement_pair(rng), (0.13, 1.57, 0, 0, 0, 0))
        assert abs(a) <= 0.5 and abs(b) <= 3.0
    assert ctrl.saturation_count > 0


def test_smooth_dit_smc_meets_its_target(paper):
    """Meet issue 8's target at 10 ms.

    β's total variation ≥ 100× lower than dit_smc_ndob's, settling within 10 %, steady errors
    no worse than 2×.
    """
    base = simulate(paper.with_controller('dit_smc_ndob')).metrics()
    smooth = simulate(paper.with_controller('smooth_dit_smc_ndob')).metrics()
    for name in paper.followers:
        b, s = base[name], smooth[name]
        assert s['tv_beta'] * 100 <= b['tv_beta'], (name, s['tv_beta'], b['tv_beta'])
        assert abs(s['settling_time_2pct'] - b['settling_time_2pct']) <= \
            0.1 * b['settling_time_2pct']
        assert s['rms_l'] <= 2 * b['rms_l'] and s['rms_psi'] <= 2 * b['rms_psi']


def test_formation_change_follows_a_minimum_jerk_reference():
    from formation_control.core.follower import Follower
    fol = Follower(make_controller('dit_smc_ndob', 0.01, 0.05), (0.2, 0.0),
                   transition_time=2.0, schedule=[(1.0, 0.4, math.pi)])
    assert fol.reference(0.5) == (0.2, 0.0, 0.0, 0.0, 0.0, 0.0)
    ts = np.arange(100, 320) * 0.01
    refs = np.array([fol.reference(t) for t in ts])
    l, psi, l_dot, psi_dot, l_dd = refs[:, 0], refs[:, 1], refs[:, 2], refs[:, 3], refs[:, 4]
    assert l[0] == pytest.approx(0.2) and l[-1] == pytest.approx(0.4)
    assert abs(psi[-1]) == pytest.approx(math.pi)
    # midway: half the change, peak rate 15/8 Δ/T, zero curvature (minimum-jerk closed form)
    mid = np.argmin(np.abs(ts - 2.0))
    assert l[mid] == pytest.approx(0.3, abs=1e-9)
    assert l_dot[mid] == pytest.approx(15 / 8 * 0.2 / 2.0, rel=1e-9)
    assert l_dd[mid] == pytest.approx(0.0, abs=1e-9)
    # the derivatives fed forward are the derivatives of the reference (finite differences)
    np.testing.assert_allclose(np.gradient(l, ts)[5:-5], l_dot[5:-5], atol=2e-4)
    # (the jerk jumps at the ends: central differences err by h·jump/4 ≈ 4e-3 there)
    np.testing.assert_allclose(np.gradient(l_dot, ts)[5:-5], l_dd[5:-5], atol=5e-3)
    assert np.all(np.abs(psi_dot) <= 15 / 8 * math.pi / 2.0 + 1e-9)


def test_formation_change_in_closed_loop(paper):
    """Line → wedge mid-run: the follower tracks the moving reference and settles on it."""
    import copy
    sc = copy.deepcopy(paper)
    sc.duration = 20.0
    sc.robots['robot2'].schedule = [(8.0, 0.3, 2.0)]
    run = simulate(sc)
    f = run.followers['robot2']
    t = run.t
    during = (t > 8.0) & (t < 11.0)
    assert np.max(np.abs(f['e_l'][during])) < 0.01      # tracks while the reference moves
    assert np.max(np.abs(f['e_psi'][during])) < 0.03
    assert f['l'][-1] == pytest.approx(0.3, abs=2e-3)
    assert f['psi'][-1] == pytest.approx(2.0, abs=5e-3)


def large_error_with_limits(paper, controller, limits):
    import copy
    from formation_control.core.geometry import place_follower
    sc = copy.deepcopy(paper.with_controller(controller))
    for name, l0 in (('robot2', 2.0), ('robot3', 2.5)):
        spec = sc.robots[name]
        spec.limits = limits
        spec.pose = (*place_follower(0.0, 0.0, 0.0, l0, 3.2 * math.pi / 4, 0.0, 0.05), 0.0)
    return sc


class WindingUpSmoothDitSmc(CONTROLLERS['smooth_dit_smc_ndob']):
    """The smooth law without its anti-wind-up: e_I integrates through saturation."""

    name = 'winding_up'

    def _applied(self, fs, a, b, saturated):
        super()._applied(fs, a, b, False)


def test_anti_windup_keeps_the_surface_under_long_saturation(paper, monkeypatch):
    """Start 2 m away with |a| ≤ 1 m/s², |β| ≤ 10 rad/s²: long saturation, still converges."""
    sc = large_error_with_limits(paper, 'smooth_dit_smc_ndob', (1.0, 10.0))
    run = simulate(sc)
    monkeypatch.setitem(CONTROLLERS, 'winding_up', WindingUpSmoothDitSmc)
    wound = large_error_with_limits(paper, 'winding_up', (1.0, 10.0))
    wound.controllers['winding_up'] = sc.controllers['smooth_dit_smc_ndob']
    wound_run = simulate(wound)
    for name in sc.followers:
        f = run.followers[name]
        assert f['saturation_count'] > 100            # the limits really bind
        assert np.all(np.abs(run.commands[name][:, 0]) <= 1.0)
        assert np.all(np.abs(run.commands[name][:, 1]) <= 10.0)
        assert run.metrics()[name]['settling_time_2pct'] is not None
        assert abs(f['e_l'][-1]) < 2e-3 and abs(f['e_psi'][-1]) < 5e-3
    # without the protection the same run winds up and never settles
    wound_metrics = wound_run.metrics()
    assert all(wound_metrics[name]['settling_time_2pct'] is None for name in sc.followers)
    assert max(np.max(np.abs(wound_run.followers[n]['e_l'][-500:])) for n in sc.followers) > 0.05


def test_a_diverged_state_brakes_instead_of_raising():
    # |ė0|^(9/7) overflows a float for |ė0| > ~1e239: seen in a realtime run whose follower
    # diverged on a saturated machine (the node died with OverflowError).
    from formation_control.core.follower import Follower
    fol = Follower(make_controller('dit_smc_ndob', 0.01, 0.05, a_max=2.0, beta_max=20.0),
                   (0.5, 2.3))
    leader = RobotMeasurement(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    follower = RobotMeasurement(1.0, 1.0, 0.3, 1e300, 0.0, 0.5)
    a, b, problem = fol.command(leader, follower, 0.0)
    assert problem is not None and problem.startswith('controller overflow')
    assert (a, b) == (-2.0, -1.0)      # braking: −k v, −k ω (k = 2) clipped to the limits
