"""The robot model and the input–output model ÿ = G ũ_k + L̃ ũ_i + F + P (doc/derivation.md §1–4).

Second derivatives of l and ψ are taken by finite differences of positions along simulated
trajectories and compared with the closed forms; the Jacobians of ÿ with respect to the inputs
are measured by perturbing the simulated inputs, independently of the closed-form matrices.
"""

import math

import numpy as np
import pytest

from formation_control.core.geometry import FormationState, RobotMeasurement, wrap_angle
from formation_control.plants.unicycle import Disturbance, odom_fields, UnicycleRobot

R = 0.05


def truth(state):
    """Return the RobotMeasurement of a true state without the Odometry round trip."""
    x, y, th, vx, vy, w = state
    c, s = math.cos(th), math.sin(th)
    return RobotMeasurement(x, y, th, vx * c + vy * s, -vx * s + vy * c, w)


def output(leader_state, follower_state):
    fs = FormationState(truth(leader_state), truth(follower_state), R)
    return fs.l, fs.psi


def pair(slip, dist_l=(0.3, -0.2, 0.4), dist_f=(-0.25, 0.15, 0.35)):
    leader = UnicycleRobot(0.0, 0.0, 0.3, v=0.4, omega=0.6, fluctuation=(0.1, -0.12),
                           disturbance=Disturbance(dist_l, 0.7, 0.2, (0.05, 0.02, -0.03)),
                           slip=slip)
    follower = UnicycleRobot(-0.3, 0.35, -0.2, v=0.3, omega=-0.4, v_lat=0.05 if slip else 0.0,
                             fluctuation=(-0.08, 0.11),
                             disturbance=Disturbance(dist_f, 0.4, 1.1, (0.0, 0.04, 0.01)),
                             slip=slip)
    return leader, follower


def planar(robot, t):
    """Return the disturbance the model actually feels: projected on the heading without slip."""
    px, py, pt = robot.disturbance(t)
    if robot.slip:
        return px, py, pt
    c, s = math.cos(robot.state[2]), math.sin(robot.state[2])
    along = px * c + py * s
    return along * c, along * s, pt


def second_differences(leader, follower, u_l, u_f, t, h):
    """Step both robots twice by h from t; return ÿ by central differences and the mid states."""
    samples = [output(leader.state, follower.state)]
    mid = None
    for k in range(2):
        leader.step(u_l, t + k * h, h, 1)
        follower.step(u_f, t + k * h, h, 1)
        samples.append(output(leader.state, follower.state))
        if k == 0:
            mid = (leader.state, follower.state)
    (l0, p0), (l1, p1), (l2, p2) = samples
    return ((l2 - 2 * l1 + l0) / h ** 2,
            (wrap_angle(p2 - p1) - wrap_angle(p1 - p0)) / h ** 2), mid


def closed_form(leader, follower, mid, u_l, u_f, t, eff=True):
    """ÿ = G ũ_k + L̃ ũ_i + F + P at the mid states, time t."""
    saved = leader.state, follower.state
    leader.state, follower.state = mid
    fs = FormationState(truth(mid[0]), truth(mid[1]), R)
    uf = follower.effective_input(u_f) if eff else u_f
    ul = leader.effective_input(u_l) if eff else u_l
    out = fs.output_acceleration(uf, ul, planar(leader, t), planar(follower, t))
    leader.state, follower.state = saved
    return out, fs


@pytest.mark.parametrize('slip', [True, False])
def test_closed_form_matches_finite_differences(slip):
    leader, follower = pair(slip)
    rng = np.random.default_rng(3)
    h = 1e-4
    t = 0.0
    worst = 0.0
    for _ in range(40):
        u_l = tuple(rng.uniform(-2, 2, 2))
        u_f = tuple(rng.uniform(-2, 2, 2))
        for _ in range(20):          # a random stretch of smooth motion with these inputs
            leader.step(u_l, t, 1e-3, 4)
            follower.step(u_f, t, 1e-3, 4)
            t += 1e-3
        fd, mid = second_differences(leader, follower, u_l, u_f, t, h)
        closed, _ = closed_form(leader, follower, mid, u_l, u_f, t + h)
        worst = max(worst, abs(fd[0] - closed[0]), abs(fd[1] - closed[1]))
        t += 2 * h
    assert worst < 1e-4, f'closed form and finite differences differ by {worst}'


def test_jacobians_are_g_and_l_tilde():
    """Perturb each simulated input: the change of ÿ per unit input is a column of G or L̃."""
    base_l, base_f = pair(True)
    for _ in range(30):
        base_l.step((0.3, 0.2), 0.0, 0.01, 10)
        base_f.step((-0.2, 0.5), 0.0, 0.01, 10)
    start = (base_l.state, base_f.state)
    h = 2e-5   # the inputs also move the mid state by O(h): keep h small

    def yddot(u_l, u_f):
        base_l.state, base_f.state = start
        fd, mid = second_differences(base_l, base_f, u_l, u_f, 0.3, h)
        return np.array(fd), mid

    u_l, u_f = (0.3, 0.2), (-0.2, 0.5)
    y0, mid = yddot(u_l, u_f)
    fs = FormationState(truth(mid[0]), truth(mid[1]), R)
    g = np.array(fs.decoupling())
    lt = np.array(fs.leader_matrix())
    for j in range(2):
        du = [0.0, 0.0]
        du[j] = 1.0
        uf = (u_f[0] + du[0], u_f[1] + du[1])
        ul = (u_l[0] + du[0], u_l[1] + du[1])
        # the robots apply ũ = (I + Δ)u: scale back to a unit change of ũ
        col_g = (yddot(u_l, uf)[0] - y0) / (1.0 + base_f.fluctuation[j])
        col_l = (yddot(ul, u_f)[0] - y0) / (1.0 + base_l.fluctuation[j])
        np.testing.assert_allclose(col_g, g[:, j], atol=1e-4)
        np.testing.assert_allclose(col_l, lt[:, j], atol=1e-4)
    assert abs(np.linalg.det(g) - R / fs.l) < 1e-12


def test_inverse_decoupling_is_the_inverse():
    leader, follower = pair(True)
    fs = FormationState(truth(leader.state), truth(follower.state), R)
    v = (0.7, -1.3)
    u = fs.apply_inverse(*v)
    np.testing.assert_allclose(fs.apply_decoupling(*u), v, rtol=1e-12)
    np.testing.assert_allclose(np.array(fs.decoupling()) @ np.array(u), v, rtol=1e-12)


def test_no_slip_kinematics_reduce_to_desai():
    """Without slip, l̇ and ψ̇ equal Desai et al.'s separation–bearing kinematics."""
    leader, follower = pair(False)
    for _ in range(50):
        leader.step((0.1, 0.3), 0.0, 0.01, 5)
        follower.step((0.2, -0.1), 0.0, 0.01, 5)
    li, fk = truth(leader.state), truth(follower.state)
    fs = FormationState(li, fk, R)
    g, p = fs.gamma, fs.psi
    l_dot = fk.v * math.cos(g) + R * fk.omega * math.sin(g) - li.v * math.cos(p)
    psi_dot = (li.v * math.sin(p) - fk.v * math.sin(g) + R * fk.omega * math.cos(g)) / fs.l \
        - li.omega
    assert abs(fk.v_lat) < 1e-12
    assert fs.l_dot == pytest.approx(l_dot, abs=1e-12)
    assert fs.psi_dot == pytest.approx(psi_dot, abs=1e-12)


def test_psi_matches_the_paper_convention():
    """ψ = π + ζ − θ_i with the four-quadrant ζ = atan2(y_i − ȳ_k, x_i − x̄_k) (eq. (5))."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        li = RobotMeasurement(*rng.uniform(-2, 2, 2), rng.uniform(-4, 4), 0.0, 0.0, 0.0)
        fk = RobotMeasurement(*rng.uniform(-2, 2, 2), rng.uniform(-4, 4), 0.0, 0.0, 0.0)
        fs = FormationState(li, fk, R)
        xb, yb = fk.x + R * math.cos(fk.theta), fk.y + R * math.sin(fk.theta)
        zeta = math.atan2(li.y - yb, li.x - xb)
        assert wrap_angle(fs.psi - (math.pi + zeta - li.theta)) == pytest.approx(0.0, abs=1e-12)
        assert fs.l == pytest.approx(math.hypot(li.x - xb, li.y - yb), rel=1e-14)


def test_rk4_is_exact_on_a_circle_and_fourth_order():
    """With a = 0, β = 0 from v, ω the robot drives the circle of radius v/ω (no disturbance)."""
    v, w = 0.5, 1.0
    for slip in (True, False):
        robot = UnicycleRobot(0.0, 0.0, 0.0, v=v, omega=w, slip=slip)
        robot.step((0.0, 0.0), 0.0, 2.0, 200)
        x, y, th = robot.state[:3]
        assert x == pytest.approx(v / w * math.sin(2.0), abs=1e-9)
        assert y == pytest.approx(v / w * (1 - math.cos(2.0)), abs=1e-9)
        assert th == pytest.approx(2.0, abs=1e-12)
    errors = []
    for n in (20, 40):
        robot = UnicycleRobot(0.0, 0.0, 0.0, v=v, omega=w)
        robot.step((0.0, 0.0), 0.0, 2.0, n)
        errors.append(abs(robot.state[0] - v / w * math.sin(2.0)))
    assert 12 < errors[0] / errors[1] < 20     # halving h divides the error by ≈ 2⁴


def test_lateral_disturbance_makes_the_literal_model_slip():
    slip = UnicycleRobot(disturbance=Disturbance(offset=(0.0, 0.3, 0.0)), slip=True)
    noslip = UnicycleRobot(disturbance=Disturbance(offset=(0.0, 0.3, 0.0)), slip=False)
    for robot in (slip, noslip):
        robot.step((0.0, 0.0), 0.0, 1.0, 100)
    assert slip.state[4] == pytest.approx(0.3, rel=1e-9)   # v̇_⊥ = π·e⊥(θ)
    assert noslip.state[4] == 0.0 and noslip.state[1] == 0.0


def test_odometry_round_trip_keeps_the_state():
    robot = UnicycleRobot(1.0, -2.0, 7.5, v=0.4, omega=0.9, v_lat=0.1)
    meas = RobotMeasurement.from_odom_fields(*odom_fields(robot.state))
    assert wrap_angle(meas.theta - 7.5) == pytest.approx(0.0, abs=1e-12)
    assert (meas.vx, meas.vy) == pytest.approx(robot.state[3:5], abs=1e-12)
    assert (meas.v, meas.v_lat, meas.omega) == pytest.approx((0.4, 0.1, 0.9), abs=1e-12)
