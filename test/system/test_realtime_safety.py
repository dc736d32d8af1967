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
from formation_control.core.scenario import parse_scenario, ScenarioError
from sim_nodes.base_guard import BaseGuard
from sim_nodes.unicycle import odom_fields, UnicycleRobot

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
    from formation_control.core.closed_loop import simulate
    from formation_control.controllers import CONTROLLERS
    for kind in CONTROLLERS:
        run = simulate(sc.with_controller(kind), steps=1000)
        for name, u in run.commands.items():
            assert np.abs(u[:, 0]).max() < limits.DEFAULT_A_MAX, (kind, name)
            assert np.abs(u[:, 1]).max() < limits.DEFAULT_BETA_MAX, (kind, name)
            st = run.states[name]
            assert np.hypot(st[:, 3], st[:, 4]).max() < limits.DEFAULT_V_MAX, (kind, name)
            assert np.abs(st[:, 5]).max() < limits.DEFAULT_OMEGA_MAX, (kind, name)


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


def _loaded_realtime_run(launcher, tmp_path, duration, domain, scenario=PAPER):
    busy = _busy_cores()
    try:
        orch = launcher([scenario, '--mode', 'realtime', '--duration', duration,
                         '--domain-id', domain, '--quiet'])
        code, out, err = orch.wait(duration * 3 + 120)
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert code == 0 and 'UNSAFE' not in out, (code, out, err)
    from formation_control.analysis import runs as run_analysis
    run = run_analysis.load_run(orch.run_dir() / 'bag')
    assert not run.unsafe, run.unsafe
    sim_log = (orch.run_dir() / 'logs' / 'unicycle_sim.log').read_text()
    assert '0 robot faults' in sim_log
    for name, s in run.followers.items():
        e_l, e_psi = np.asarray(s.e_l), np.asarray(s.e_psi)
        assert np.all(np.isfinite(e_l)) and np.all(np.isfinite(e_psi)), name
        # converged: over the last 5 s the median error is that of a settled formation
        # (the paper's law settles to < 1 mm, < 5 mrad; a load kick decays within ~1 s)
        tail = np.asarray(s.t) > s.t[-1] - 5.0
        med_l, med_psi = np.median(np.abs(e_l[tail])), np.median(np.abs(e_psi[tail]))
        print(f'{name}: median |e_l| {med_l * 1e3:.2f} mm, |e_psi| {med_psi * 1e3:.2f} mrad, '
              f'max |e_l| {np.abs(e_l).max() * 1e3:.1f} mm over the run')
        assert med_l < 5e-3 and med_psi < 0.05, name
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
    _loaded_realtime_run(launcher, tmp_path, 120, domain_id)


@SOAK
def test_soak_realtime_ten_followers_120_s_with_both_cores_loaded(launcher, tmp_path, domain_id):
    from support.paths import ROOT
    column = ROOT / 'config' / 'scenarios' / 'column10.yaml'
    _loaded_realtime_run(launcher, tmp_path, 120, domain_id, scenario=column)
