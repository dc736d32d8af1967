"""VelocityIntegrator: clamps without wind-up, re-synchronisation, braking ramps."""

import math

import pytest

from formation_control.core.velocity_command import VelocityIntegrator

T = 0.01


def test_integrates_from_the_measured_twist():
    vi = VelocityIntegrator(T)
    v, w = vi.step(1.0, -2.0, 0.3, 0.1, 0.0)
    # v_0 = v_meas + a T, ω_0 = ω_meas + β T
    assert (v, w) == pytest.approx((0.3 + 0.01, 0.1 - 0.02), abs=1e-15)
    # then from its own state, not from the measurement
    v, w = vi.step(1.0, -2.0, 5.0, 5.0, 0.01)
    assert (v, w) == pytest.approx((0.32, 0.06), abs=1e-15)


def test_acceleration_limits_clip_the_input():
    vi = VelocityIntegrator(T, a_max=0.5, beta_max=1.0)
    v, w = vi.step(100.0, -100.0, 0.0, 0.0, 0.0)
    assert (v, w) == pytest.approx((0.005, -0.01), abs=1e-15)
    assert vi.accel == (0.5, -1.0)


def test_velocity_limit_without_wind_up():
    vi = VelocityIntegrator(T, v_max=0.5, omega_max=1.0)
    for n in range(1000):       # 10 s of a = 1 m/s²: an unclamped state would reach 10 m/s
        v, w = vi.step(1.0, 1.0, 0.0, 0.0, n * T)
    assert (v, w) == (0.5, 1.0)
    # one decelerating step lowers v at once (a wound-up integrator would stay at v_max)
    v, w = vi.step(-1.0, -1.0, 0.0, 0.0, 1000 * T)
    assert v == pytest.approx(0.49, abs=1e-15)
    assert w == pytest.approx(0.99, abs=1e-15)


def test_measured_start_is_clamped():
    vi = VelocityIntegrator(T, v_max=0.5, omega_max=1.0)
    v, w = vi.step(0.0, 0.0, 2.0, -3.0, 0.0)
    assert (v, w) == (0.5, -1.0)


def test_resync_after_a_long_gap_only():
    vi = VelocityIntegrator(T, resync_gap=0.1)
    vi.step(0.0, 0.0, 1.0, 0.0, 0.0)
    v, _ = vi.step(0.0, 0.0, 7.0, 0.0, 0.05)      # gap 0.05 s: keeps its state
    assert v == 1.0
    v, _ = vi.step(0.0, 0.0, 7.0, 0.0, 0.2)       # gap 0.15 s > 0.1 s: the robot's speed
    assert v == 7.0
    assert vi.resyncs == 2
    v, _ = vi.step(0.0, 0.0, 3.0, 0.0, 0.1)       # time went backwards: resync too
    assert v == 3.0


def test_default_gap_is_ten_periods():
    vi = VelocityIntegrator(T)
    vi.step(0.0, 0.0, 1.0, 0.0, 0.0)
    assert vi.step(0.0, 0.0, 2.0, 0.0, 0.1)[0] == 1.0          # 10 T: still in sync
    assert vi.step(0.0, 0.0, 2.0, 0.0, 0.1 + 0.11)[0] == 2.0   # 11 T: resync


def test_brake_ramps_to_zero_in_one_over_k_seconds():
    vi = VelocityIntegrator(T)        # k = 2: from 0.5 m/s, r = 1 m/s², zero after 0.5 s
    vi.step(0.0, 0.0, 0.5, -1.0, 0.0)
    speeds = []
    for n in range(1, 80):
        speeds.append(vi.brake(0.5, -1.0, n * T))
    vs = [s[0] for s in speeds]
    ws = [s[1] for s in speeds]
    assert vs[0] == pytest.approx(0.5 - 1.0 * T)      # linear ramp, not exponential
    assert vs[24] == pytest.approx(0.25)
    assert vs[49] == 0.0 and vs[48] > 0.0            # zero after 50 steps = 0.5 s
    assert ws[0] == pytest.approx(-1.0 + 2.0 * T)
    assert ws[49] == 0.0
    assert all(v == 0.0 for v in vs[49:]) and all(w == 0.0 for w in ws[49:])
    assert all(b <= a for a, b in zip(vs, vs[1:]))


def test_brake_respects_the_acceleration_limit():
    vi = VelocityIntegrator(T, a_max=0.25, beta_max=0.5)
    vi.step(0.0, 0.0, 0.5, 1.0, 0.0)      # r_v = min(0.25, 2·0.5), r_ω = min(0.5, 2·1)
    for n in range(1, 400):
        v, w = vi.brake(0.0, 0.0, n * T)
        if n == 1:
            assert vi.accel == pytest.approx((-0.25, -0.5))
        if n == 199:
            assert v == pytest.approx(0.5 - 0.25 * 1.99) and v > 0.0
    assert (v, w) == (0.0, 0.0)


def test_resync_after_braking():
    vi = VelocityIntegrator(T)
    vi.step(0.0, 0.0, 0.5, 0.0, 0.0)
    vi.brake(0.5, 0.0, T)
    v, _ = vi.step(0.0, 0.0, 0.3, 0.0, 2 * T)   # after a brake: from the measured 0.3 m/s
    assert v == 0.3


def test_brake_from_an_unsynced_integrator_starts_at_the_measurement():
    vi = VelocityIntegrator(T)
    v, w = vi.brake(0.4, math.nan, 0.0)      # a non-finite measurement counts as zero
    assert v == pytest.approx(0.4 - 0.8 * T)
    assert w == 0.0


@pytest.mark.parametrize('kwargs', [{'period': 0.0}, {'period': math.nan},
                                    {'period': T, 'v_max': 0.0},
                                    {'period': T, 'beta_max': -1.0}])
def test_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        VelocityIntegrator(**kwargs)


def test_lagged_base_follows_the_first_order_response():
    from formation_control.plants.unicycle import UnicycleRobot
    tau, vc = 0.2, 0.5
    robot = UnicycleRobot(model='kinematic', velocity_lag=tau)
    for n in range(100):                  # 1 s in 10 ms steps of 10 RK4 substeps
        robot.step((vc, 0.0), n * T, T, 10)
    x, y, _, vx, _, _ = robot.state
    t = 1.0
    # v(t) = v_c (1 − e^{−t/τ}),  x(t) = v_c (t − τ (1 − e^{−t/τ}))
    assert vx == pytest.approx(vc * (1.0 - math.exp(-t / tau)), rel=1e-9)
    assert x == pytest.approx(vc * (t - tau * (1.0 - math.exp(-t / tau))), rel=1e-9)
    assert y == 0.0
    ideal = UnicycleRobot(model='kinematic')
    ideal.step((vc, 1.0), 0.0, 1.0, 1)    # exact arc: radius v/ω, quarter-ish turn
    assert ideal.state[0] == pytest.approx(vc * math.sin(1.0), rel=1e-12)
    assert ideal.state[1] == pytest.approx(vc * (1.0 - math.cos(1.0)), rel=1e-12)


def test_scenario_keys_are_checked(tmp_path):
    from formation_control.formation.scenario import load_scenario, ScenarioError
    text = ('robots:\n  robot1:\n    trajectory: {type: line, v: 0.5}\n'
            '    command_interface: {0}\n')
    path = tmp_path / 's.yaml'
    path.write_text(text.replace('{0}', 'twist_stamped') + '    limits: {v_max: 0.3}\n')
    spec = load_scenario(path).robots['robot1']
    assert (spec.command_interface, spec.velocity_limits) == ('twist_stamped', (0.3, math.inf))
    path.write_text(text.replace('{0}', 'velocity'))
    with pytest.raises(ScenarioError, match=r'robots\.robot1\.command_interface: must be one '
                                            r'of accel, twist_stamped, twist'):
        load_scenario(path)
    path.write_text(text.replace('{0}', 'twist') + '    limits: {v_max: -1}\n')
    with pytest.raises(ScenarioError, match=r'robots\.robot1\.limits\.v_max'):
        load_scenario(path)


def test_plant_mujoco_keys(tmp_path):
    from formation_control.formation.scenario import load_scenario, ScenarioError
    head = 'robots:\n  robot1:\n    trajectory: {type: line, v: 0.5}\n'
    path = tmp_path / 's.yaml'
    path.write_text('plant: mujoco\nbase: {wheel_radius: 0.05}\n' + head)
    sc = load_scenario(path)
    assert sc.robots['robot1'].command_interface == 'twist_stamped'   # the plant's default
    assert sc.base == {'wheel_radius': 0.05}
    for text, key in (('plant: gazebo\n', 'plant'), ('base: {wheel_radius: 0.05}\n', 'base'),
                      ('plant: mujoco\nbase: {wheels: 3}\n', 'base.wheels'),
                      ('plant: mujoco\n', 'robots.robot1.command_interface')):
        extra = '    command_interface: accel\n' if key.startswith('robots') else ''
        path.write_text(text + head + extra)
        with pytest.raises(ScenarioError, match=key.replace('.', r'\.')):
            load_scenario(path)
