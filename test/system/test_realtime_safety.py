"""Realtime safety (issue 11, deliverables 0, 1, 2, 5): each attack injected into a real run.

* a realtime paper run with both cores saturated by busy processes stays bounded and converged
  (25 s here; 120 s and 10 followers with FORMATION_SOAK=1, marker ``soak``);
* a forged odometry stamp 10^6 s ahead, finite but absurd odometry (x = 1e300) and absurd
  run-time parameters (desired_l = 1000, odom_timeout = 1e300, use_sim_time) against a live
  realtime follower: refused, the follower recovers by itself and its braking never
  accelerates the robot;
* a robot whose state is absurd is stopped by the simulator at its first step, and both
  formation-run and formation-analyze exit 3 naming it;
* the base's catch-up after a stall, the variable-period NDOB and the scenario ranges (pure).

Numbers: doc/realtime_safety.md.
"""

import json
import math
import os
import random
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from formation_control.core import limits
from formation_control.core.observer import SampledNDOB
from formation_control.formation.scenario import parse_scenario, ScenarioError
from formation_control.plants.base_guard import BaseGuard
from formation_control.plants.unicycle import odom_fields, UnicycleRobot

SOAK = pytest.mark.skipif(not os.environ.get('FORMATION_SOAK'),
                          reason='long soak: set FORMATION_SOAK=1')
NS = 1_000_000_000


# --- pure: the base's catch-up, the observer, the ranges -------------------------------------

def test_catch_up_after_a_stall_holds_the_command_until_its_timeout_then_brakes():
    robot = UnicycleRobot(v=1.0)
    guard = BaseGuard(robot)
    cmd = guard.command(1e6, 0.0)              # an absurd command clips to a_max
    assert cmd == (limits.DEFAULT_A_MAX, 0.0) and guard.clipped_commands == 1
    # a 1 s stall, the command arrived 0.5 s before its timeout: 0.5 s held, 0.5 s braking
    assert guard.catch_up(cmd, 0.0, 1.0, 0.5, 0.01) is None
    # held: v reaches v_max = 2 m/s (1 + 20 * 0.5 = 11 without the motors' top speed), then
    # 50 braking steps of v <- v (1 - k h), k = 2, h = 0.01 (the brake held over each RK4 step)
    want = limits.DEFAULT_V_MAX * (1.0 - 2.0 * 0.01) ** 50
    assert math.hypot(robot.state[3], robot.state[4]) == pytest.approx(want, rel=1e-9)
    assert guard.speed_clips > 0 and guard.fault is None


def test_an_absurd_state_is_a_fault_the_robot_stops_where_it_was_sane():
    robot = UnicycleRobot(x=1.0, y=2.0, v=1.0)
    guard = BaseGuard(robot)
    robot.state = (math.nan,) + robot.state[1:]      # what an overflowed integration leaves
    problem = guard.step((0.0, 0.0), 0.0, 0.01, 1)
    assert problem and 'non-finite' in problem and guard.fault == problem
    assert robot.state[:2] == (1.0, 2.0) and robot.state[3:] == (0.0, 0.0, 0.0)
    assert guard.step((5.0, 5.0), 0.01, 0.01, 1) is None and robot.state[3:] == (0.0,) * 3


def test_ndob_uses_the_actual_period():
    # ẏ = G u + d integrated exactly over random periods: d̂ converges to the constant d
    # (with the nominal period in the finite difference it is off by the period ratio)
    rng = random.Random(3)
    obs = SampledNDOB((50.0, 50.0), 0.01)
    d, u, yd = (1.5, -0.7), (0.3, 0.1), [0.0, 0.0]
    dt = None
    for _ in range(600):
        obs.estimate(yd[0], yd[1], dt)
        obs.update(*u)
        dt = rng.choice([0.005, 0.01, 0.012, 0.03, 0.1])
        yd = [yd[0] + dt * (u[0] + d[0]), yd[1] + dt * (u[1] + d[1])]
    got = obs.estimate(yd[0], yd[1], dt)
    assert got == pytest.approx(d, abs=1e-9)
    # at the nominal period it is the z recursion bit for bit: d̂_{n+1} = a d̂_n + (1 − a)
    # ((ẏ_{n+1} − ẏ_n)/T − G u) written out independently
    obs, a = SampledNDOB((50.0, 50.0), 0.01), math.exp(-0.5)
    ref, prev = 0.0, 0.0
    for n in range(50):
        y = math.sin(0.1 * n)
        got = obs.estimate(y, 0.0, 0.01 if n else None)[0]
        if n:
            ref = a * ref + (1.0 - a) * ((y - prev) / 0.01 - 0.3)
        assert got == pytest.approx(ref, abs=1e-12)
        obs.update(0.3, 0.0)
        prev = y


def _paper_data():
    import yaml
    from support.paths import PAPER
    return yaml.safe_load(PAPER.read_text())


@pytest.mark.parametrize('path, value, key', [
    (('integration_step',), 1e-9, 'integration_step'),
    (('control_period',), 5.0, 'control_period'),
    (('duration',), 1e300, 'duration'),
    (('seed',), 2 ** 70, 'seed'),
    (('robots', 'robot2', 'desired', 'l'), 1000.0, 'robots.robot2.desired.l'),
    (('robots', 'robot2', 'odom_timeout'), 1e300, 'robots.robot2.odom_timeout'),
    (('robots', 'robot2', 'transition_time'), 1e9, 'robots.robot2.transition_time'),
    (('robots', 'robot2', 'body'), {'v_max': 1e6}, 'robots.robot2.body.v_max'),
    (('body',), {'radius': -1.0}, 'body.radius'),
])
def test_scenario_keys_have_physical_ranges(path, value, key):
    data = _paper_data()
    parse_scenario(data)
    node = data
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert err.value.key == key and err.value.reason


def test_default_limits_follow_from_the_robot_and_the_paper_peaks_fit():
    sc = parse_scenario(_paper_data())
    for name in sc.robots:
        spec = sc.robots[name]
        # a_max = v_max / accel_time, beta_max = a_max / r, omega_max = v_max / r (limits.py)
        assert spec.body.a_max == 2.0 / 0.1 and spec.body.beta_max == 20.0 / 0.05
        assert spec.body.omega_max == 2.0 / 0.05
    # the paper's lockstep peaks (closed_loop; all laws) stay inside the defaults
    from formation_control.formation.closed_loop import simulate
    from formation_control.controllers import CONTROLLERS
    for kind in CONTROLLERS:
        run = simulate(sc.with_controller(kind), steps=1000)
        for name, u in run.commands.items():
            assert np.abs(u[:, 0]).max() < limits.DEFAULT_A_MAX, (kind, name)
            assert np.abs(u[:, 1]).max() < limits.DEFAULT_BETA_MAX, (kind, name)
            st = run.states[name]
            assert np.hypot(st[:, 3], st[:, 4]).max() < limits.DEFAULT_V_MAX, (kind, name)
            assert np.abs(st[:, 5]).max() < limits.DEFAULT_OMEGA_MAX, (kind, name)


def test_lateral_friction_damps_the_slip_at_the_rate_slip_damping():
    # no command, no disturbance: eq. (2) keeps v⊥ for ever, the friction decays it as
    # v⊥(t) = v⊥(0) exp(−c t); a constant sideways push π⊥ settles it at v⊥ = π⊥ / c
    from formation_control.plants.unicycle import Disturbance
    c, t_end = 2.0, 1.0
    free = UnicycleRobot(0.0, 0.0, 0.3, v=0.2, v_lat=0.1)
    damped = UnicycleRobot(0.0, 0.0, 0.3, v=0.2, v_lat=0.1, slip_damping=c)
    for robot in (free, damped):
        robot.step((0.0, 0.0), 0.0, t_end, 100)
    states = (free.state, damped.state)
    lateral = [-s[3] * math.sin(s[2]) + s[4] * math.cos(s[2]) for s in states]
    assert lateral[0] == pytest.approx(0.1, rel=1e-12)
    assert lateral[1] == pytest.approx(0.1 * math.exp(-c * t_end), rel=1e-8)
    forward = damped.state[3] * math.cos(0.3) + damped.state[4] * math.sin(0.3)
    assert forward == pytest.approx(0.2, rel=1e-12)      # the friction is lateral only
    push = UnicycleRobot(0.0, 0.0, 0.0, slip_damping=c,
                         disturbance=Disturbance(offset=(0.0, 0.2, 0.0)))
    push.step((0.0, 0.0), 0.0, 20 / c, 1000)
    assert push.state[4] == pytest.approx(0.2 / c, rel=1e-6)


@pytest.mark.parametrize('damping', [0.0, 2.0])
def test_paper_followers_beyond_30_s_turn_round_without_lateral_friction(damping):
    # The followers' heading is the formation's internal dynamics; it has an equilibrium only
    # while the slip speed stays inside ±(speed of the reference point) (doc/derivation.md
    # §4: robot3 −0.29 to +0.19 m/s). Eq. (2) (slip_damping 0, the default) has no lateral
    # friction: v⊥ integrates the paper's sideways disturbance, the followers turn round
    # and robot2's and robot3's bodies touch, offline, so with no load at all. With
    # c = 2 /s the slip is bounded by max|π⊥| / c = 0.14 m/s and neither happens.
    from formation_control.formation.closed_loop import simulate
    data = dict(_paper_data(), duration=60.0)
    if damping:
        data['slip_damping'] = damping
    sc = parse_scenario(data)
    assert sc.slip_damping == damping
    run = simulate(sc)
    t = np.arange(sc.steps + 1) * sc.control_period
    leader_heading = run.states['robot1'][:, 2]
    bodies = 2 * limits.DEFAULT_BODY_RADIUS
    turned = {}
    for name in sc.followers:
        st = run.states[name]
        slip = np.abs(-st[:, 3] * np.sin(st[:, 2]) + st[:, 4] * np.cos(st[:, 2]))
        amplitude = np.hypot(*sc.robots[name].disturbance['amplitude'][:2])
        if damping:
            assert slip.max() <= amplitude / damping, name     # |v⊥| ≤ max|π⊥| / c
        heading = np.abs(np.angle(np.exp(1j * (st[:, 2] - leader_heading))))[t > 5.0]
        turned[name] = heading.max() > math.pi / 2
    gaps = [np.hypot(*(run.states[a][:, :2] - run.states[b][:, :2]).T).min()
            for i, a in enumerate(sc.robots) for b in list(sc.robots)[i + 1:]]
    if damping:
        assert not any(turned.values()), turned
        assert min(gaps) > bodies, gaps
    else:
        assert all(turned.values()), turned
        assert min(gaps) < bodies, gaps


def _late_slow_loop(sc, period, latency, seconds):
    """Step sc's robots offline as a loaded machine does; return {follower: Follower}.

    The laws keep their nominal period (the scenario's) but step every ``period`` s, told
    dt = ``period``, and each command reaches the base ``latency`` s late (the previous one
    is applied until then), as in a realtime run whose follower steps every other tick.
    """
    from formation_control.formation import closed_loop as cl
    names = list(sc.robots)
    robots = {n: cl.build_robot(sc, n) for n in names}
    guards = {n: BaseGuard(robots[n], sc.robots[n].body) for n in names}
    leaders = {n: cl.build_leader(sc, n) for n in sc.leaders}
    followers = {n: cl.build_follower(sc, n) for n in sc.followers}
    worst = {n: 0.0 for n in followers}
    previous = None
    for k in range(int(round(seconds / period))):
        t = k * period
        meas = {n: cl.measure(robots[n].state) for n in names}
        u = {n: law.step(meas[n], t) for n, law in leaders.items()}
        for n, fol in followers.items():
            a, b, _ = fol.command(meas[sc.robots[n].leader], meas[n], t, period)
            u[n] = (a, b)
            if t > 5.0:                       # after the initial convergence
                worst[n] = max(worst[n], abs(fol.controller.e[0]))
        previous = previous or u
        for n in names:
            guards[n].step(guards[n].command(*previous[n]), t, latency, 1)
            guards[n].step(guards[n].command(*u[n]), t + latency, period - latency, 1)
        previous = u
    return worst


def test_smooth_law_layer_follows_the_measured_period():
    # Steps 20 ms apart with 10 ms of latency (a loaded machine: column10's followers stepped
    # at 80 Hz with a 20 ms p99 latency). With the boundary layer at its nominal width
    # Φ = layer_rate · 10 ms, the layer's sampled loop gain doubles and robot3 diverged
    # (|e_l| 1.7 m, 108 clipped steps); with Φ = layer_rate · dt it holds (7.7 mm measured).
    sc = parse_scenario(dict(_paper_data(), duration=10.0)).with_controller(
        'smooth_dit_smc_ndob')
    worst = _late_slow_loop(sc, 0.02, 0.01, 10.0)
    for name, e_l in worst.items():
        # a settled formation's scale at this sampling (mm), far from a lost one (metres)
        assert e_l < 0.02, (name, e_l)
    # the nominal period is the old width bit for bit (lockstep, offline)
    from formation_control.controllers import make_controller
    law = make_controller('smooth_dit_smc_ndob', 0.01, 0.05)
    law.dt = 0.01
    assert law._switching(0.03, -0.5)[0] == 0.03 / (5.0 * 0.01)
    law.dt = 0.02
    assert law._switching(0.03, -0.5)[0] == 0.03 / (5.0 * 0.02)


# --- DDS: a live follower under attack ----------------------------------------------------------

rclpy = pytest.importorskip('rclpy', reason='the DDS tests need rclpy')
from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402

from support.faults import drive_phases, Recorder, REALTIME_FOLLOWER  # noqa: E402
from support.nodes import (FOLLOWER, FOLLOWER_MODULE, get_params, LEADER,  # noqa: E402
                           LEADER_MODULE, Robot, set_params, start_pair, wait_matched)
from support.paths import PAPER  # noqa: E402
from support.runs import run_env  # noqa: E402


def test_forged_stamps_absurd_odometry_and_absurd_parameters_are_refused(
        nodes, ros_factory, domain_id):
    domain = domain_id
    ros = ros_factory(domain)
    params = REALTIME_FOLLOWER
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', params, domain, 'f')
    ros.watch.append(proc)
    lead, fol = Robot(ros, 'robot1'), Robot(ros, 'robot2', formation=True)
    seen = Recorder(ros)
    wait_matched(ros, [lead, fol], {'robot1': 1, 'robot2': 1, 'controlled': ('robot2',)})
    leader, follower, _ = start_pair()
    lead_ok = odom_fields(leader.state)
    own_ok = odom_fields(follower.state)[:4] + (0.4, 0.0, 0.0)   # driving forward at 0.4 m/s
    # absurd: x = 1e300 and a backward speed (plausible on its own): braking on it would push
    # the robot forward; the brake must come from the trusted 0.4 m/s, i.e. a < 0
    absurd = (1e300,) + own_ok[1:4] + (-1.0, 0.0, 0.0)
    forged = own_ok[:4] + (-1.5, 0.0, 0.0)
    sent = []

    def send(now, kind):
        lead.publish(now, fields=lead_ok)
        fol.publish(now, fields=absurd if kind == 'absurd' else own_ok)
        if kind == 'forged once' and len(sent) < 5:
            # after the good one, so that it is the newest message at a control step (the
            # realtime follower reads only the newest): 5 in a row, 50 ms of the phase
            sent.append(now)
            fol.publish(now + 10 ** 6 * NS, fields=forged)     # 10^6 s in the future
    phases = [('good', 1.0, 100, 'good'), ('forged once', 1.0, 100, 'forged once'),
              ('absurd', 0.8, 100, 'absurd'), ('good again', 1.0, 100, 'good')]
    spans = drive_phases(ros, phases, send)
    period = params['control_period']
    for name, start, end, _ in spans:
        commands, steps = seen.between(start + 0.15, end)    # 0.15 s: messages in flight
        span = end - start - 0.15
        print(f'{name:12s}: {len(commands) / span:5.0f} commands/s, {len(steps) / span:5.0f} '
              f'controller steps/s')
        assert len(commands) >= 0.5 * span / period, name    # it keeps commanding
        if name == 'absurd':
            assert steps == [], name                         # braking, no controller step
            # braking from the trusted +0.4 m/s: a = -k v < 0, never speeding the robot up
            assert all(a < 0.0 for _, a, _ in commands), name
        else:
            # the forged stamp never became "the last stamp": the steps go on
            assert len(steps) >= 0.5 * span / period, name
    for _, a, b in seen.commands:
        assert abs(a) <= params['a_max'] and abs(b) <= params['beta_max']
    setter = ros.node.create_client(SetParameters, '/robot2/follower_controller/set_parameters')
    for change, word in [({'desired_l': 1000.0}, 'desired_l'),
                         ({'odom_timeout': 1e300}, 'odom_timeout'),
                         ({'transition_time': 1e9}, 'transition_time'),
                         ({'use_sim_time': True}, 'use_sim_time')]:
        result = set_params(ros, setter, **change)[0]
        assert not result.successful and word in result.reason, (change, result.reason)
        assert '\n' not in result.reason
    assert proc.alive()
    assert proc.stop() == 0
    out = proc.output()
    assert 'ahead of this node' in out and 'implausible odometry' in out
    assert 'Traceback' not in out


def test_a_follower_started_by_hand_has_finite_input_limits(nodes, ros_factory, domain_id):
    # issue 11: nodes started by hand (`ros2 run`, no a_max/beta_max) had a = beta = inf, and a
    # valid static pose already gave a = 209 m/s^2. Now 4x the default body's: 4 x v_max /
    # accel_time = 4 x 2 / 0.1 m/s^2, and beta 4 x that / robot_radius (0.05 m)
    params = {k: v for k, v in FOLLOWER.items() if k not in ('a_max', 'beta_max')}
    ros = ros_factory(domain_id)
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', params, domain_id, 'f')
    ros.watch.append(proc)
    getter = ros.node.create_client(GetParameters, '/robot2/follower_controller/get_parameters')
    a_max, beta_max = get_params(ros, getter, 'a_max', 'beta_max')
    assert a_max == pytest.approx(4 * 2.0 / 0.1)
    assert beta_max == pytest.approx(4 * 2.0 / 0.1 / params['robot_radius'])
    assert proc.stop() == 0


@pytest.mark.parametrize('role', ['leader', 'simulator'])
def test_use_sim_time_cannot_change_on_a_running_leader_or_simulator(
        role, nodes, ros_factory, domain_id):
    # issue 11: use_sim_time = true set on the realtime leader silenced it for good (it
    # waited for a /clock nobody publishes); the follower's case is the test above
    ros = ros_factory(domain_id)
    if role == 'leader':
        params = dict(LEADER, use_sim_time=False, mode='realtime', odom_timeout=0.3)
        proc = nodes.start(LEADER_MODULE, '/robot1', params, domain_id, 'l')
        service = '/robot1/leader_trajectory/set_parameters'
    else:
        params = {'robots': ['robot1'], 'mode': 'realtime', 'robot1.pose': [0.0, 0.0, 0.0]}
        proc = nodes.start('sim_nodes.simulator_node', None, {'/**': params}, domain_id, 'sim')
        service = '/unicycle_sim/set_parameters'
    ros.watch.append(proc)
    setter = ros.node.create_client(SetParameters, service)
    result = set_params(ros, setter, use_sim_time=True)[0]
    assert not result.successful, role
    assert 'use_sim_time' in result.reason and '\n' not in result.reason, result.reason
    assert proc.alive(), role
    assert proc.stop() == 0, proc.output()
    assert 'Traceback' not in proc.output()


# --- formation-run: a diverged robot, a loaded machine -----------------------------------------

def _scenario(tmp_path, replace=()):
    text = PAPER.read_text()
    for old, new in replace:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / 'scenario.yaml'
    path.write_text(text)
    return path


def test_a_diverged_robot_is_stopped_and_the_run_and_analysis_name_it(
        launcher, tmp_path, domain_id):
    # robot3 placed 20 km away: an absurd state from the first step (what a diverged
    # integration gives); the simulator stops it and the run fails naming it
    path = _scenario(tmp_path, [('    initial: {l: 0.707, psi: 3*pi/4, theta: 0.0}',
                                 '    pose: {x: 20000.0, y: 0.0, theta: 0.0}')])
    orch = launcher([path, '--duration', '2', '--domain-id', domain_id, '--quiet'])
    code, out, err = orch.wait(180)
    assert code == 3, (out, err)
    assert 'robot3' in err and 'robot fault' in err and 'Traceback' not in err, err
    run_dir = orch.run_dir()
    sim_log = (run_dir / 'logs' / 'unicycle_sim.log').read_text()
    assert 'robot fault: robot3 at t = 0.010 s' in sim_log, sim_log    # within one step
    metrics = json.loads((run_dir / 'metrics.json').read_text())
    assert any('robot3' in line for line in metrics['unsafe'])
    ana = subprocess.run([sys.executable, '-m', 'formation_control.cli.analyze', 'metrics',
                          str(run_dir / 'bag')], capture_output=True, text=True, timeout=120,
                         env=run_env())
    assert ana.returncode == 3 and 'robot3' in ana.stderr, (ana.stdout, ana.stderr)


def _busy_cores(n=2):
    """Start n busy processes (one per core); return them (the caller kills them)."""
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(n)]


def _offline_contact(scenario, duration):
    """Return the offline loop's closest approach of robot centres and the bodies' sum (m)."""
    from formation_control.formation.closed_loop import min_distance, simulate
    from formation_control.formation.scenario import load_scenario
    sc = load_scenario(scenario)
    sc.duration = float(duration)
    return min_distance(simulate(sc)), 2 * limits.DEFAULT_BODY_RADIUS


def _loaded_realtime_run(launcher, tmp_path, duration, domain, scenario=PAPER,
                         model_contact=False):
    """Run ``scenario`` in realtime beside two busy loops; assert it stays bounded and converged.

    With ``model_contact`` the run may exit 3 for touching bodies, and only if the offline loop
    of the same scenario and duration (no load, no timing at all) has them touch too: then the
    contact is the model's own (eq. (2)'s lateral slip, doc/realtime_safety.md), not real time's.
    """
    busy = _busy_cores()
    try:
        orch = launcher([scenario, '--mode', 'realtime', '--duration', duration,
                         '--domain-id', domain, '--quiet'])
        code, out, err = orch.wait(duration * 3 + 120)
    finally:
        for p in busy:
            p.kill()
            p.wait()
    unsafe = [line for line in out.splitlines() if line.startswith('UNSAFE: ')]
    from formation_control.analysis import runs as run_analysis
    run = run_analysis.load_run(orch.run_dir() / 'bag')
    if model_contact and code == 3:
        assert unsafe and all('closer than their bodies allow' in u for u in unsafe), (out, err)
        offline, bodies = _offline_contact(scenario, duration)
        print(f'contact in realtime ({unsafe}); offline closest approach {offline:.4f} m')
        assert offline < bodies, (offline, unsafe)
    else:
        assert code == 0 and not unsafe, (code, out, err)
        assert not run.unsafe, run.unsafe
    sim_log = (orch.run_dir() / 'logs' / 'unicycle_sim.log').read_text()
    assert '0 robot faults' in sim_log
    stalls = re.search(r'(\d+) stalls', sim_log)
    for name, s in run.followers.items():
        e_l, e_psi = np.asarray(s.e_l), np.asarray(s.e_psi)
        assert np.all(np.isfinite(e_l)) and np.all(np.isfinite(e_psi)), name
        # converged: over the last 5 s the median error is that of a settled formation
        # (the paper's law settles to < 1 mm, < 5 mrad; a load kick decays within ~1 s)
        t = np.asarray(s.t)
        tail = t > t[-1] - 5.0
        late = t > 5.0                      # after the initial convergence (3.5 s)
        med_l, med_psi = np.median(np.abs(e_l[tail])), np.median(np.abs(e_psi[tail]))
        print(f'{name}: median |e_l| {med_l * 1e3:.2f} mm, |e_psi| {med_psi * 1e3:.2f} mrad '
              f'over the last 5 s; max |e_l| {np.abs(e_l[late]).max() * 1e3:.1f} mm, '
              f'|e_psi| {np.abs(e_psi[late]).max() * 1e3:.1f} mrad after 5 s; '
              f'{stalls.group(1) if stalls else "?"} stalls; min distance '
              f'{run.min_distance():.4f} m')
        assert med_l < 5e-3 and med_psi < 0.05, name
        # bounded: a kick never takes a follower across its leader (|e_l| < l_d)
        desired_l = run.scenario.robots[name].desired[0]
        assert np.abs(e_l[late]).max() < desired_l, name
    return run


def test_realtime_run_survives_repeated_stalls_of_the_simulator_and_a_follower(
        launcher, domain_id):
    # every 1 s the run's own simulator and robot2's follower are stopped for 0.15 s (16
    # times, from 3 s on): the catch-up, the coast after cmd_hold and the measured period
    # keep it bounded
    import signal
    from support.faults import TopicWatch
    from support.runs import UDP_ONLY as UDP
    from support.runs import pid_of as _pid_of
    orch = launcher([PAPER, '--mode', 'realtime', '--duration', 25, '--domain-id', domain_id,
                     '--quiet'], env=run_env(**UDP))
    watch = TopicWatch(domain_id, '/robot2/formation/error')
    try:
        watch.wait_seconds(3.0, timeout=90, proc=orch.proc)
    finally:
        watch.close()
    pids = [_pid_of(orch.out_dir, 'unicycle_sim'),
            _pid_of(orch.out_dir, 'robot2_follower_controller')]
    for _ in range(16):
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
        time.sleep(0.15)
        for pid in pids:
            os.kill(pid, signal.SIGCONT)
        time.sleep(0.85)
    code, out, err = orch.wait(180)
    # bounded, never diverged: no robot fault, nothing non-finite. Bodies may touch (centres
    # closer than 0.06 m: with l_d = 0.13 m between reference points a 15 % frozen simulator
    # does that, measured 0.02-0.04 m), and the run then says so and exits 3
    unsafe = [line for line in out.splitlines() if line.startswith('UNSAFE: ')]
    assert code in (0, 3) and (code == 3) == bool(unsafe), (code, out, err)
    assert all('closer than their bodies allow' in line for line in unsafe), unsafe
    run_dir = orch.run_dir()
    sim_log = (run_dir / 'logs' / 'unicycle_sim.log').read_text()
    assert '0 robot faults' in sim_log
    stalls = int(re.search(r'(\d+) stalls', sim_log).group(1))
    assert stalls >= 8, sim_log          # the stalls happened (some may merge with load)
    from formation_control.analysis import runs as run_analysis
    run = run_analysis.load_run(run_dir / 'bag')
    for name, series in run.followers.items():
        t = np.asarray(series.t)
        e_l, e_psi = np.abs(np.asarray(series.e_l)), np.abs(np.asarray(series.e_psi))
        late = t > 5.0                       # after the initial convergence (3.5 s)
        print(f'{name}: {stalls} stalls, max |e_l| {e_l[late].max() * 1e3:.1f} mm, '
              f'max |e_psi| {e_psi[late].max() * 1e3:.1f} mrad after 5 s; {unsafe}')
        assert np.all(np.isfinite(e_l)) and np.all(np.isfinite(e_psi)), name
        # the formation never inverts (|e_l| below robot2's l_d = 0.13 m, |e_psi| below
        # 1 rad; measured 28-53 mm, 0.12-0.15 rad; with the law's limits at the base's, 1.35 m
        # and 2.7 rad) and it re-converges once the stalls stop (at about 20 s)
        assert e_l[late].max() < 0.13 and e_psi[late].max() < 1.0, name
        end = t > t[-1] - 3.0
        assert e_l[end].max() < 5e-3 and e_psi[end].max() < 0.05, name


def test_realtime_paper_run_with_both_cores_loaded_stays_bounded(launcher, tmp_path, domain_id):
    _loaded_realtime_run(launcher, tmp_path, 25, domain_id)


@SOAK
def test_soak_realtime_paper_run_120_s_with_both_cores_loaded(launcher, tmp_path, domain_id):
    # eq. (2) literally (the default): beyond ~45 s the followers may turn round and touch, as
    # they do offline; real time must add no divergence and no contact of its own
    _loaded_realtime_run(launcher, tmp_path, 120, domain_id, model_contact=True)


@SOAK
def test_soak_realtime_paper_run_120_s_with_tyre_friction_never_touches(launcher, tmp_path,
                                                                        domain_id):
    # with the tyres' lateral friction (slip_damping 2 /s) the slip stays below 0.14 m/s,
    # the followers keep their heading and the run exits 0
    scenario = tmp_path / 'paper_friction.yaml'
    scenario.write_text(PAPER.read_text() + '\nslip_damping: 2.0\n')
    _loaded_realtime_run(launcher, tmp_path, 120, domain_id, scenario=scenario)


@SOAK
def test_soak_realtime_ten_followers_120_s_with_both_cores_loaded(launcher, tmp_path, domain_id):
    from support.paths import ROOT
    column = ROOT / 'config' / 'scenarios' / 'column10.yaml'
    _loaded_realtime_run(launcher, tmp_path, 120, domain_id, scenario=column)
