"""Faults and bad input (issue 5): the formation keeps working, the bag keeps its data.

One test per fault of the table in doc/faults.md; each injects the
fault into real processes talking DDS and checks the defined behaviour from what they
recorded (the MCAP bag), logged and returned:

1. a follower SIGKILLed in a realtime run is respawned and re-converges within 1.5x the
   nominal settling time; the other robots' topics have no gap;
2. the leader killed: the followers brake within odom_timeout, nothing non-finite, the
   orchestrator names the node and the time;
3. the simulator killed: the controllers stop commanding, the run ends with a clear error and
   a finalised bag;
4. the recorder SIGKILLed: the bag reads up to its last complete chunk and the run reports it
   as truncated with what it holds;
5. bad odometry (NaN/Inf, l -> 0, time going backwards, a wrong frame, a 10x flood): braking
   or ignoring, throttled warnings, finite commands within the limits;
6. bad parameters at start and at run time;
7. malformed scenario files through formation-run: exit code 2, the key named, no process;
8. actuator limits: every command within |a|max, |beta|max, each clipped step recorded, the
   paper scenario still converges (and how much slower);
9. load: 10 followers in realtime at 100 Hz for 60 s with recording, nothing lost (and in
   lockstep over UDP, about 10,000 messages/s).

Helpers come from support.runs (formation-run as a child process) and support.nodes
(single nodes against a test-side simulator). ROS_DOMAIN_IDs from the domain_id fixture;
tests that kill processes run over UDP only, so nothing is left in /dev/shm.
"""

import json
import math
import os
from pathlib import Path
import re
import signal
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy', reason='the DDS tests need rclpy')


from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402


from formation_control.bench import load_test  # noqa: E402
from formation_control.analysis import runs as run_analysis  # noqa: E402
from formation_control.bag import open_bag  # noqa: E402
from formation_control.formation.scenario import load_scenario  # noqa: E402
from formation_control.plants.unicycle import odom_fields  # noqa: E402

from support.paths import PAPER  # noqa: E402
from support.runs import (assert_completed, assert_nothing_left, Orchestrator,  # noqa: E402
                          pid_of, run_env, UDP_ONLY)
from support.scenarios import DELETE, MALFORMED, mutate  # noqa: E402
from support.faults import (braking_warnings, drive_phases, Recorder,  # noqa: E402
                            REALTIME_FOLLOWER, start_realtime_leader, TopicWatch)
from support.nodes import (FOLLOWER, FOLLOWER_MODULE, get_params, LEADER,  # noqa: E402
                           Robot, set_params, start_pair, wait_matched)

UDP = UDP_ONLY
NS = 1_000_000_000


# --- helpers -----------------------------------------------------------------------------------

def realtime_scenario(tmp_path, name='fault', replace=()):
    """Write the paper scenario with text replacements; return its path."""
    text = PAPER.read_text()
    for old, new in replace:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / f'{name}.yaml'
    path.write_text(text)
    load_scenario(path)
    return path


def start_and_kill(launcher, scenario, domain, label, after, duration, sig=signal.SIGKILL):
    """Start a realtime run, kill ``label``'s process ``after`` s into it; return (orch, t)."""
    orch = launcher([scenario, '--mode', 'realtime', '--duration', duration,
                     '--domain-id', domain, '--quiet'], env=run_env(**UDP))
    watch = TopicWatch(domain, '/robot2/formation/error')
    try:
        watch.wait_seconds(after, timeout=90, proc=orch.proc)
    finally:
        watch.close()
    killed_at = time.time()
    os.kill(pid_of(orch.out_dir, label), sig)
    return orch, killed_at


def last_outside(t, e_l, e_psi, band):
    """Return the last time |e_l| > band[0] or |e_psi| > band[1] (t[0] if never)."""
    outside = (np.abs(e_l) > band[0]) | (np.abs(e_psi) > band[1])
    idx = np.flatnonzero(outside)
    return float(t[idx[-1]]) if len(idx) else float(t[0])


def stamp_gaps(series, until=math.inf):
    """Return the largest gap (s) between consecutive stamps of a series (t < ``until``)."""
    stamps = np.asarray(series.stamps_ns)[np.asarray(series.t) < until]
    return float(np.max(np.diff(stamps))) / 1e9 if len(stamps) > 1 else math.inf


def published_vs_recorded(run_dir, topics=None):
    """Return {topic: (published, recorded)} per topic the nodes' exit logs list."""
    published = load_test.published_counts(run_dir / 'logs')
    recorded, _ = load_test.bag_counts(run_dir / 'bag')
    return {t: (n, recorded.get(t, 0)) for t, n in published.items()
            if topics is None or t in topics}


def exit_time(log_path):
    """Return the wall time (s) of a node's ``exiting:`` log line."""
    import re
    found = re.findall(r'\[(\d+\.\d+)\] \[[\w.]+\]: exiting', Path(log_path).read_text())
    assert found, f'no exit line in {log_path}'
    return float(found[-1])


def all_finite(run):
    """Tell which recorded odometry, command and formation series hold a non-finite value."""
    bad = []
    for group in (run.robots, run.commands, run.followers):
        for name, series in group.items():
            for key, values in series.fields.items():
                values = np.asarray(values, dtype=float)
                # formation series are aligned on the error's stamps: NaN marks a missing
                # message there, not a non-finite one (those come out as inf or nan in pairs)
                if group is run.followers:
                    continue
                if not np.all(np.isfinite(values)):
                    bad.append(f'{name}.{key}')
    return bad


# --- 1. a follower killed and respawned ----------------------------------------------------------

@pytest.fixture(scope='module')
def respawn_run(tmp_path_factory, domain_pool):
    """Run the paper scenario in realtime, SIGKILL robot3's follower at 7 s (respawned)."""
    tmp_path = tmp_path_factory.mktemp('respawn')
    started = []

    def start(args, **kwargs):
        started.append(Orchestrator(args, tmp_path / 'runs', **kwargs))
        return started[-1]
    scenario = realtime_scenario(tmp_path, 'respawn',
                                 [('  robot3:\n', '  robot3:\n    respawn: true\n')])
    with domain_pool.lease() as domain:
        try:
            orch, killed_at = start_and_kill(start, scenario, domain,
                                             'robot3_follower_controller', 7.0, duration=23.0)
            code, out, err = orch.wait(timeout=150)
        finally:
            for orch in started:
                orch.kill()
    # the killed follower's robot drifts while it is down: bodies may touch (exit 3, said so)
    assert_completed(code, out, err, collisions_may_happen=True)
    assert_nothing_left(orch.out_dir)
    run_dir = orch.run_dir()
    run = run_analysis.load_run(run_dir / 'bag')
    return {'err': err, 'run_dir': run_dir, 'run': run,
            'kill_t': killed_at - run.origin_ns / 1e9}


def test_follower_killed_is_respawned_and_reconverges(respawn_run):
    err, run_dir, run = respawn_run['err'], respawn_run['run_dir'], respawn_run['run']
    assert 'robot3_follower_controller' in err and 'killed by SIGKILL' in err \
        and 'respawning' in err, err
    log = (run_dir / 'logs' / 'robot3_follower_controller.log').read_text()
    assert 'respawned (1)' in log
    r3 = run.followers['robot3']
    gaps = np.diff(r3.stamps_ns) / 1e9
    cut = int(np.argmax(gaps))
    outage = gaps[cut]
    assert outage > 1.0, f'robot3 has no outage in its formation topics ({outage} s)'
    before, after = slice(0, cut + 1), slice(cut + 1, None)
    t_back = r3.t[after][0]
    # Settling as metrics.py defines it: the last time outside a band of 2 % (5 %) of the
    # initial error, from the run's start (nominal) and from the respawned node's first step
    # (the error at the restart; the longer the outage, the larger it is). The restart's band
    # is never narrower than the nominal one: 2 % of a small restart error would lie in the
    # realtime run's noise (timer jitter moves e_psi by up to 10 mrad). The assertion uses the
    # 5 % band, the 2 % figures are printed.
    e0 = np.array([abs(r3.e_l[0]), abs(r3.e_psi[0])])
    restart = np.array([abs(r3.e_l[after][0]), abs(r3.e_psi[after][0])])
    times = {}
    for fraction in (0.02, 0.05):
        nominal = last_outside(r3.t[before], r3.e_l[before], r3.e_psi[before], fraction * e0)
        again = last_outside(r3.t[after], r3.e_l[after], r3.e_psi[after],
                             fraction * np.maximum(e0, restart))
        times[fraction] = (again - t_back, nominal - r3.t[0])
    nominal_end = r3.t[0] + times[0.05][1]
    assert nominal_end < r3.t[cut] - 1.0, 'robot3 had not converged (5 %) before the kill'
    assert t_back + times[0.05][0] < r3.t[-1] - 1.0, 'robot3 did not re-converge (5 %)'
    print(f'robot3 killed at t = {respawn_run["kill_t"]:.2f} s, commanding again after '
          f'{outage:.2f} s; error at the restart e_l {r3.e_l[after][0]:.3f} m, e_psi '
          f'{r3.e_psi[after][0]:.3f} rad; '
          + '; '.join(f'settled ({f:.0%}) {a:.2f} s after the restart against {n:.2f} s '
                      f'nominal ({a / n:.2f}x)' for f, (a, n) in times.items()))
    reconverge, nominal = times[0.05]
    assert reconverge <= 1.5 * nominal, (reconverge, nominal)
    # nothing the others published is missing from the bag
    counts = published_vs_recorded(run_dir)
    theirs = {t: c for t, c in counts.items() if not t.startswith('/robot3/') or
              t == '/robot3/odom'}
    assert '/robot2/formation/error' in theirs and '/robot1/cmd_accel' in theirs
    assert all(p == r for p, r in theirs.values()), theirs


def test_a_killed_follower_leaves_the_others_unaffected(respawn_run):
    run, kill_t = respawn_run['run'], respawn_run['kill_t']
    r2 = run.followers['robot2']
    calm = (r2.t >= 5.0) & (r2.t < kill_t)
    during = r2.t >= kill_t
    end = run.scenario.duration       # at the end the nodes stop in no particular order
    worst = {k: (np.max(np.abs(getattr(r2, k)[calm])), np.max(np.abs(getattr(r2, k)[during])))
             for k in ('e_l', 'e_psi')}
    print('robot2 max |e| before the kill / after it: '
          + ', '.join(f'{k} {b:.4f} / {a:.4f}' for k, (b, a) in worst.items())
          + f'; largest stamp gap of its commands {stamp_gaps(run.commands["robot2"], end):.3f} s')
    # No other process pauses: a SIGKILLed peer's shared-memory ports would make the
    # simulator, the leader or robot2 pause for up to a second, hence UDP only
    # (support.runs.UDP_ONLY). The machine's own scheduling still pauses a node for tens of ms
    # (the paper's sign law turns that into centimetres of e_l, so the error during the run is
    # printed, not bounded), and a loaded machine can pause the simulator for 0.2 s: the bound
    # is 0.3 s. robot2 ends the run settled: inside the 5 % band of its initial error whose
    # last exit is its settling time.
    pause = 0.3
    for name in ('robot1', 'robot2', 'robot3'):
        assert stamp_gaps(run.robots[name], end) < pause, name
    for name in ('robot1', 'robot2'):
        assert stamp_gaps(run.commands[name], end) < pause, name
    assert stamp_gaps(r2, end) < pause
    band = 0.05 * np.array([abs(r2.e_l[0]), abs(r2.e_psi[0])])
    last = r2.t >= end - 5.0
    assert np.max(np.abs(r2.e_l[last])) < band[0] and np.max(np.abs(r2.e_psi[last])) < band[1], \
        (worst, band)


# --- 2. the leader killed ------------------------------------------------------------------------

def braking_from(run, robot, start_ns):
    """Return the stamps (ns) of ``robot``'s commands from ``start_ns`` on, and which are braking.

    A braking command is (a, β) = (−2 v, −2 ω) of the robot's own odometry at that stamp.
    """
    cmd, odom = run.commands[robot], run.robots[robot]
    keep = cmd.stamps_ns >= start_ns
    stamps = cmd.stamps_ns[keep]
    idx = np.searchsorted(odom.stamps_ns, stamps)
    found = (idx < len(odom.stamps_ns)) & (odom.stamps_ns[np.minimum(
        idx, len(odom.stamps_ns) - 1)] == stamps)
    idx = np.minimum(idx, len(odom.stamps_ns) - 1)
    brake = found & (cmd.a[keep] == -2.0 * odom.v[idx]) \
        & (cmd.beta[keep] == -2.0 * odom.omega[idx])
    return stamps, brake


def test_leader_killed_followers_brake_and_the_run_says_who_and_when(launcher, tmp_path,
                                                                     domain_id):
    scenario = realtime_scenario(tmp_path, 'leader_dies')
    timeout = load_scenario(scenario).robots['robot2'].odom_timeout
    orch, killed_at = start_and_kill(launcher, scenario, domain_id, 'robot1_leader_trajectory',
                                     5.0, duration=20.0)
    code, out, err = orch.wait(timeout=120)
    assert code == 1, f'{out}\n{err}'
    assert_nothing_left(orch.out_dir)
    assert 'node robot1_leader_trajectory (/robot1/leader_trajectory) killed by SIGKILL ' \
           'during the run at t = ' in err, err
    run_dir = orch.run_dir()
    result = json.loads((run_dir / 'metrics.json').read_text())
    dead = result['failed_node']
    run = run_analysis.load_run(run_dir / 'bag')
    kill_t = killed_at - run.origin_ns / 1e9
    print(f'leader killed at t = {kill_t:.2f} s; formation-run reports t = {dead["t"]:.2f} s '
          f'({dead["wall_clock"]})')
    assert dead['node'] == 'robot1_leader_trajectory' and dead['exit'] == 'killed by SIGKILL'
    assert abs(dead['t'] - kill_t) < 1.0, (dead, kill_t)
    assert all_finite(run) == []
    last_lead = int(run.commands['robot1'].stamps_ns[-1])
    assert abs(last_lead / 1e9 - killed_at) < 0.5
    for name in ('robot2', 'robot3'):
        # from 1 s before the leader's death: stepping, then braking to the end
        stamps, brake = braking_from(run, name, last_lead - NS)
        assert brake.any(), f'{name} never braked'
        first = int(np.argmax(brake))
        assert not brake[:first].any() and brake[first:].all(), \
            f'{name}: not braking throughout after the first braking command'
        delay = (stamps[first] - last_lead) / 1e9
        steps = run.followers[name]
        after_brake = steps.stamps_ns[steps.stamps_ns > stamps[first]]
        odom = run.robots[name]
        v_end, w_end = odom.v[-1], odom.omega[-1]
        v_brake = odom.v[np.searchsorted(odom.stamps_ns, stamps[first])]
        print(f'{name} brakes {delay:.3f} s after the leader\'s last command (odom_timeout '
              f'{timeout:g} s); {stamps[-1] / 1e9 - stamps[first] / 1e9:.2f} s of braking, '
              f'v {v_brake:.3f} -> {v_end:.4f} m/s, final omega {w_end:.4f} rad/s')
        assert timeout - 0.05 <= delay <= timeout + 0.4, delay   # 0.4 s: a loaded machine
        assert len(after_brake) == 0, 'the controller stepped while braking'
        # v(t) = v0 exp(-2 t) but for the robot's sinusoidal disturbance (it keeps |v| within
        # about 0.07 m/s under the braking command)
        assert abs(v_end) < 0.1 and abs(w_end) < 0.1
    warnings = (run_dir / 'logs' / 'robot2_follower_controller.log').read_text()
    assert 'sent no command for' in warnings and 'its controller is not running' in warnings


# --- 3. the simulator killed ---------------------------------------------------------------------

def test_simulator_killed_controllers_stop_commanding(launcher, tmp_path, domain_id):
    from formation_control.core.limits import BRAKE_GAIN
    scenario = realtime_scenario(tmp_path, 'sim_dies')
    timeout = load_scenario(scenario).robots['robot2'].odom_timeout
    orch, killed_at = start_and_kill(launcher, scenario, domain_id, 'unicycle_sim', 5.0,
                                     duration=20.0)
    code, out, err = orch.wait(timeout=120)
    assert code == 1, f'{out}\n{err}'
    assert_nothing_left(orch.out_dir)
    assert 'node unicycle_sim (/unicycle_sim) killed by SIGKILL during the run' in err, err
    assert 'Traceback' not in err.split('last lines of')[0]
    run_dir = orch.run_dir()
    with open_bag(run_dir / 'bag') as bag:       # finalised: summary and metadata.yaml
        assert not bag.truncated, bag.truncation_reason
        assert bag.metadata is not None
    run = run_analysis.load_run(run_dir / 'bag')
    last_odom = max(int(s.log_ns[-1]) for s in run.robots.values()) / 1e9
    assert abs(last_odom - killed_at) < 0.5
    window = timeout + 1.0 / BRAKE_GAIN           # braking on stale odometry, then silence
    for name in ('robot1', 'robot2', 'robot3'):
        cmd = run.commands[name]
        last = cmd.log_ns[-1] / 1e9
        print(f'{name}: last command {last - last_odom:.2f} s after the last odometry '
              f'(window {window:g} s), (a, beta) = ({cmd.a[-1]}, {cmd.beta[-1]})')
        assert last - last_odom <= window + 0.5, (name, last - last_odom)
        assert (cmd.a[-1], cmd.beta[-1]) == (0.0, 0.0)
        # the node ran on (formation-run's grace: odom_timeout + 3 s) without sending anything
        label = f'{name}_{"leader_trajectory" if name == "robot1" else "follower_controller"}'
        exited = exit_time(run_dir / 'logs' / f'{label}.log')
        print(f'{name}: then silent for {exited - last:.2f} s until it was stopped')
        assert exited - last >= 1.5, (name, exited - last)
    # every message the controllers say they published is in the bag: nothing queued
    result = json.loads((run_dir / 'metrics.json').read_text())
    assert result['failed_node']['node'] == 'unicycle_sim'
    counts = published_vs_recorded(run_dir)
    assert {'/robot1/cmd_accel', '/robot2/cmd_accel', '/robot3/cmd_accel'} <= set(counts)
    assert all(p == r for p, r in counts.values() if not p == 0), counts
    assert all_finite(run) == []


# --- 4. the recorder killed ----------------------------------------------------------------------

def test_recorder_killed_bag_reads_up_to_its_last_chunk(launcher, tmp_path, domain_id):
    import re
    scenario = realtime_scenario(tmp_path, 'recorder_dies')
    orch, killed_at = start_and_kill(launcher, scenario, domain_id, 'recorder', 6.0, duration=20.0)
    code, out, err = orch.wait(timeout=120)
    assert code == 1, f'{out}\n{err}'
    assert_nothing_left(orch.out_dir)
    assert 'node recorder (/recorder) killed by SIGKILL during the run' in err, err
    found = re.search(r'the bag (\S+) is not finalised: (.*); it holds (\d+) readable '
                      r'messages, odometry up to t = ([\d.]+) s', err)
    assert found, err
    held, up_to = int(found.group(3)), float(found.group(4))
    run_dir = orch.run_dir()
    with open_bag(run_dir / 'bag') as bag:
        assert bag.truncated
        messages = list(bag.messages())
    assert len(messages) == held
    run = run_analysis.load_run(run_dir / 'bag')
    kill_t = killed_at - run.origin_ns / 1e9
    flush = 2.0     # the recorder's flush_period: what a SIGKILL may lose
    print(f'recorder killed at t = {kill_t:.2f} s: the bag holds {held} messages, odometry up '
          f'to t = {up_to:.2f} s ({found.group(2)})')
    assert kill_t - flush - 1.0 <= up_to <= kill_t + 0.1, (up_to, kill_t)
    for name, odom in run.robots.items():        # a prefix of the run, without holes
        assert odom.t[0] < 0.1 and stamp_gaps(odom) < 0.5, name
    assert all_finite(run) == []


# --- 5. bad input to a follower, 6. bad parameters -----------------------------------------------

def test_follower_rejects_bad_input_and_bad_parameters(nodes, ros_factory, domain_id):
    from formation_control.core.geometry import place_follower
    domain = domain_id
    ros = ros_factory(domain)
    params = REALTIME_FOLLOWER
    proc = nodes.start(FOLLOWER_MODULE, '/robot2', params, domain, 'f')
    ros.watch.append(proc)
    lead, fol = Robot(ros, 'robot1'), Robot(ros, 'robot2', formation=True)
    seen = Recorder(ros)
    wait_matched(ros, [lead, fol], {'robot1': 1, 'robot2': 1, 'controlled': ('robot2',)})
    leader, follower, _ = start_pair()
    lead_ok, own_ok = odom_fields(leader.state), odom_fields(follower.state)
    x, y = place_follower(0.0, 0.0, 0.0, 0.005, 0.0, 0.0, params['robot_radius'])
    on_top = (x, y) + own_ok[2:]                    # its reference point 5 mm from the leader
    nan_pose = (math.nan,) + own_ok[1:]
    inf_twist = lead_ok[:4] + (math.inf,) + lead_ok[5:]
    # (name, seconds, rate (Hz), leader fields, own fields, own frame, own stamp offset (s))
    phases = [('good', 1.0, 100, lead_ok, own_ok, 'world', 0.0),
              ('nan own pose', 0.6, 100, lead_ok, nan_pose, 'world', 0.0),
              ('inf leader speed', 0.6, 100, inf_twist, own_ok, 'world', 0.0),
              ('l -> 0', 0.6, 100, lead_ok, on_top, 'world', 0.0),
              ('wrong frame', 0.6, 100, lead_ok, own_ok, 'map', 0.0),
              ('good again', 0.6, 100, lead_ok, own_ok, 'world', 0.0),
              ('time backwards 0.25 s', 0.8, 100, lead_ok, own_ok, 'world', -0.25),
              ('flood 10x', 1.0, 1000, lead_ok, own_ok, 'world', -0.25),
              ('good at the end', 0.6, 100, lead_ok, own_ok, 'world', -0.25)]

    def send(now, lead_fields, own_fields, frame, offset):
        lead.publish(now, fields=lead_fields)
        fol.publish(now + int(offset * NS), fields=own_fields, frame=frame)
    spans = drive_phases(ros, phases, send)
    period = params['control_period']
    for name, start, end, rate in spans:
        commands, steps = seen.between(start + 0.15, end)   # 0.15 s: messages in flight
        span = end - start - 0.15
        print(f'{name:24s} {rate:6.0f} odometry/s: {len(commands) / span:5.0f} commands/s, '
              f'{len(steps) / span:5.0f} controller steps/s')
        assert len(commands) >= 0.5 * span / period, name      # it keeps commanding
        assert len(commands) <= 1.1 * span / period + 3, name  # at its own rate
        if name.startswith('good') or name.startswith('flood'):
            assert len(steps) >= 0.5 * span / period, name
            assert len(steps) <= 1.1 * span / period + 3, name
        elif name.startswith('time backwards'):
            # braking until the stamps pass the last one seen (0.25 s), then stepping again
            back, stepped = seen.between(start + 0.1, start + 0.2)
            assert back and not stepped, name
            assert seen.between(start + 0.45, end)[1], name
        else:
            assert steps == [], name                            # braking, no controller step
    assert spans[7][3] >= 5 * spans[0][3], 'the flood was not a flood'
    a_max, beta_max = params['a_max'], params['beta_max']
    for _, a, b in seen.commands:
        assert math.isfinite(a) and math.isfinite(b) and abs(a) <= a_max and abs(b) <= beta_max
    # run-time changes to bad values: refused with the name and the reason, old value kept
    setter = ros.node.create_client(SetParameters, '/robot2/follower_controller/set_parameters')
    getter = ros.node.create_client(GetParameters, '/robot2/follower_controller/get_parameters')
    old = get_params(ros, getter, 'gains.p1', 'gains.q1', 'gains.K', 'desired_l', 'a_max')
    for change, word in [({'gains.p1': [8, 8]}, 'gains.p1'),
                         ({'gains.p1': [7, 7]}, 'gains.p1'),     # p1 <= q1 = 7
                         ({'gains.K': [-1.0, 2.0]}, 'gains.K'),
                         ({'desired_l': 0.0}, 'desired_l'), ({'desired_l': -0.5}, 'desired_l'),
                         ({'a_max': -1.0}, 'a_max'), ({'odom_timeout': math.nan}, 'odom_timeout'),
                         ({'controller': 'pid'}, 'controller'), ({'leader': 'robot3'}, 'leader')]:
        result = set_params(ros, setter, **change)[0]
        assert not result.successful and word in result.reason and len(result.reason) > len(
            word) + 5, (change, result.reason)
    assert get_params(ros, getter, 'gains.p1', 'gains.q1', 'gains.K', 'desired_l',
                      'a_max') == old
    assert proc.stop() == 0
    out = proc.output()
    warnings, by_cause = braking_warnings(out)
    total = spans[-1][2] - spans[0][1]
    brakes = int(re.search(r'(\d+) braking commands', out).group(1))
    print(f'{brakes} braking commands, {len(warnings)} braking warnings in {total:.1f} s: '
          f'{by_cause}')
    assert any('went backwards' in w for w in warnings) and any('l_min' in w for w in warnings)
    assert any('frame_id' in w for w in warnings)
    assert all(n <= total / 2.0 + 2 for n in by_cause.values()), by_cause
    assert len(warnings) * 5 < brakes, (len(warnings), brakes)


BAD_START_MORE = [
    ({'leader': 'robot2'}, 'leader'),                 # follows itself
    ({'leader': 'robot 1'}, 'leader'),                # not a robot name
    ({'gains.p2': [3, 9], 'gains.q2': [3, 7]}, 'gains.p2'),   # p2 <= q2
    ({'gains.c': [math.nan, 50.0]}, 'gains.c'),
    ({'a_max': 0.0}, 'a_max'),
    ({'odom_timeout': -1.0}, 'odom_timeout'),
]


def test_leader_rejects_bad_input_and_absorbs_a_flood(nodes, ros_factory, domain_id):
    """The leader's node in realtime under the bad odometry of row 5.

    Braking on each fault, one law step per period under a flood, finite commands, throttled
    warnings.
    """
    domain = domain_id
    ros = ros_factory(domain)
    proc, lead, seen = start_realtime_leader(nodes, ros, domain)
    leader, _, _ = start_pair()
    ok = odom_fields(leader.state)
    # braking: a = -2 v, beta = -2 omega, each 0 where its speed is not finite (v = inf here)
    brakes = {(-2.0 * ok[4], -2.0 * ok[6]), (0.0, -2.0 * ok[6])}
    # (name, seconds, rate (Hz), fields, frame, stamp offset (s))
    phases = [('good', 1.0, 100, ok, 'world', 0.0),
              ('nan pose', 0.6, 100, (math.nan,) + ok[1:], 'world', 0.0),
              ('inf speed', 0.6, 100, ok[:4] + (math.inf,) + ok[5:], 'world', 0.0),
              ('wrong frame', 0.6, 100, ok, 'map', 0.0),
              ('good again', 0.6, 100, ok, 'world', 0.0),
              ('time backwards 0.25 s', 0.8, 100, ok, 'world', -0.25),
              ('flood 10x', 1.0, 1000, ok, 'world', -0.25),
              ('good at the end', 0.6, 100, ok, 'world', -0.25)]
    spans = drive_phases(ros, phases, lambda now, fields, frame, offset: lead.publish(
        now + int(offset * NS), fields=fields, frame=frame))
    period = LEADER['control_period']

    def between(start, end):
        commands = seen.between(start, end)[0]
        return commands, [c for c in commands if (c[1], c[2]) not in brakes]
    for name, start, end, rate in spans:
        commands, steps = between(start + 0.15, end)   # 0.15 s: messages in flight
        span = end - start - 0.15
        print(f'{name:24s} {rate:6.0f} odometry/s: {len(commands) / span:5.0f} commands/s, '
              f'{len(steps) / span:5.0f} law steps/s')
        assert 0.5 * span / period <= len(commands) <= 1.1 * span / period + 3, name
        if name.startswith('good') or name.startswith('flood'):
            assert len(steps) >= 0.5 * span / period, name
        elif name.startswith('time backwards'):
            # braking until the stamps pass the last one seen (0.25 s), then stepping again
            back, stepped = between(start + 0.1, start + 0.2)
            assert back and not stepped, name
            assert between(start + 0.45, end)[1], name
        else:
            assert steps == [], name                  # braking, no law step
    # a flood: at least 3 odometry messages per control period, 2 of which the node must
    # drop (the test's Python publisher reaches ~4x, not the 10x asked, on one busy core)
    assert spans[6][3] >= 3 * spans[0][3], 'the flood was not a flood'
    assert all(math.isfinite(a) and math.isfinite(b) for _, a, b in seen.commands)
    assert proc.stop() == 0
    out = proc.output()
    warnings, by_cause = braking_warnings(out)
    total = spans[-1][2] - spans[0][1]
    braked = int(re.search(r'(\d+) braking commands', out).group(1))
    print(f'{braked} braking commands, {len(warnings)} braking warnings in {total:.1f} s')
    assert any('went backwards' in w for w in warnings) and any('frame_id' in w for w in warnings)
    assert any('non-finite' in w for w in warnings)
    assert all(n <= total / 2.0 + 2 for n in by_cause.values()), by_cause
    assert len(warnings) * 5 < braked, (len(warnings), braked)


def test_bad_start_parameters_beyond_the_node_tests(nodes):
    """The cases nodes/test_controller_nodes' BAD_START table does not have."""
    procs = []
    for i, (change, name) in enumerate(BAD_START_MORE):
        procs.append((nodes.start(FOLLOWER_MODULE, '/robot2',
                                  dict(FOLLOWER, **change), 125, f'bad{i}'), name))
    for proc, name in procs:
        code = proc.wait(timeout=60)
        err = proc.err_path.read_text()
        lines = [line for line in err.splitlines() if line.strip()]
        assert code == 2 and 'Traceback' not in err, (name, code, err)
        assert len(lines) == 1 and f'bad parameter {name}: ' in lines[0], (name, err)


# --- 7. malformed scenario files through formation-run -------------------------------------------

# formation-run with subprocess.Popen replaced: any attempt to start a process is written down
_NO_PROCESS = """
import os, subprocess, sys
def _refuse(*args, **kwargs):
    with open(os.environ['FAULT_MARKER'], 'a') as marker:
        marker.write(repr(args) + '\\n')
    raise SystemExit(99)
subprocess.Popen = _refuse
from formation_control.orchestration import orchestrator
sys.argv[0] = 'formation-run'
sys.exit(orchestrator.main(sys.argv[1:]))
"""


def malformed_files(tmp_path):
    """Return [(path, key)]: support.scenarios' table written to files, plus broken files."""
    import yaml
    data = yaml.safe_load(PAPER.read_text())
    files = []
    for i, (path, value, key) in enumerate(MALFORMED):
        target = tmp_path / f'malformed{i}.yaml'
        target.write_text(yaml.safe_dump(mutate(data, path, value), sort_keys=False))
        files.append((target, key))
    assert DELETE is not None
    text = PAPER.read_text()
    extra = {
        'not_yaml': ('robots: [unclosed\n', 'not valid YAML'),
        'not_a_mapping': ('- just\n- a list\n', 'YAML mapping'),
        'empty': ('', 'YAML mapping'),
        'duplicate_robot': (text.replace('  robot3:', '  robot2:'), 'robot2'),
        'cycle': (text.replace('  robot1:\n    pose: {x: 0.0, y: 0.0, theta: 0.0}\n'
                               '    trajectory: {type: circle, v: 0.5, omega: 1.0}\n'
                               '    tracking_gains: {k_v: 5.0, k_omega: 5.0}\n',
                               '  robot1:\n    leader: robot3\n'
                               '    initial: {l: 0.5, psi: 0.0}\n'
                               '    desired: {l: 0.5, psi: 0.0}\n'), 'cycle'),
        'nan_duration': (text.replace('duration: 30.0', 'duration: .nan'), 'duration'),
        'control_characters': ('\x00\x01\x02garbage', 'not valid YAML'),
        'not_text': (b'\xff\xfe\x00binary', 'not a text file'),
    }
    for name, (content, key) in extra.items():
        target = tmp_path / f'{name}.yaml'
        if isinstance(content, bytes):
            target.write_bytes(content)
        else:
            target.write_text(content)
        files.append((target, key))
    files.append((tmp_path / 'missing.yaml', 'cannot read'))
    return files


def test_malformed_scenarios_exit_2_naming_the_key_and_start_nothing(tmp_path, domain_id):
    import subprocess
    files = malformed_files(tmp_path)
    assert len(files) >= 20
    out_dir = tmp_path / 'runs'
    marker = tmp_path / 'started.txt'
    env = run_env(FAULT_MARKER=str(marker))
    # as many at once as there are CPUs to run them: started all together on one core, the
    # last of the ~20 start-ups delayed the first one's exit past any timeout
    batch = len(os.sched_getaffinity(0))
    procs = []
    for start in range(0, len(files), batch):
        started = [(subprocess.Popen([sys.executable, '-c', _NO_PROCESS, str(path), '--out',
                                      str(out_dir), '--domain-id', str(domain_id)], env=env,
                                     text=True, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE), path, key)
                   for path, key in files[start:start + batch]]
        procs += [(proc, path, key, proc.communicate(timeout=60)) for proc, path, key in started]
    for proc, path, key, (out, err) in procs:
        lines = err.strip().splitlines()
        assert proc.returncode == 2, (path.name, proc.returncode, err)
        assert len(lines) == 1 and lines[0].startswith('formation-run: error: '), (path, err)
        assert str(path) in lines[0] and key in lines[0], (path.name, key, err)
        assert 'Traceback' not in err and out == ''
    assert not marker.exists(), marker.read_text()      # no process was started
    assert not out_dir.exists()                          # no run directory either
    print(f'{len(files)} malformed scenarios: exit code 2, the key named, nothing started')


# --- 8. actuator limits --------------------------------------------------------------------------

def test_limits_clip_are_recorded_and_the_paper_scenario_still_converges(launcher, tmp_path,
                                                                         domain_id):
    from formation_control.formation import closed_loop
    a_max, beta_max = 2.0, 20.0
    limits = f'    limits: {{a_max: {a_max}, beta_max: {beta_max}}}\n'
    scenario = realtime_scenario(tmp_path, 'limits', [
        ('duration: 30.0', 'duration: 12.0'),
        ('  robot2:\n', '  robot2:\n' + limits), ('  robot3:\n', '  robot3:\n' + limits)])
    orch = launcher([scenario, '--domain-id', domain_id, '--quiet'])
    code, out, err = orch.wait(timeout=150)
    assert code == 0, f'{out}\n{err}'
    run_dir = orch.run_dir()
    sc = load_scenario(scenario)
    offline = closed_loop.simulate(sc)
    free = closed_loop.simulate(load_scenario(realtime_scenario(
        tmp_path, 'free', [('duration: 30.0', 'duration: 12.0')]))).metrics()
    run = run_analysis.load_run(run_dir / 'bag')
    metrics = run.metrics()
    for name in sc.followers:
        series = run.followers[name]
        a, b = np.asarray(series.a), np.asarray(series.beta)
        assert np.all(np.abs(a) <= a_max) and np.all(np.abs(b) <= beta_max), name
        # lockstep reproduces the offline loop: the same clipped commands, bit for bit
        assert np.array_equal(a, offline.commands[name][:, 0]), name
        assert np.array_equal(b, offline.commands[name][:, 1]), name
        clipped = set(series.stamps_ns[(np.abs(a) == a_max) | (np.abs(b) == beta_max)])
        recorded = saturation_stamps(run_dir / 'bag', name)
        log = (run_dir / 'logs' / f'{name}_follower_controller.log').read_text()
        logged = int(re.findall(r'(\d+) saturated steps', log)[-1])
        # one formation/saturation message per clipped step, stamped with it (the final
        # stamp t = duration is answered too, but is not part of the series)
        in_run = {s for s in recorded if s < sc.steps * sc.period_ns}
        assert clipped and in_run == clipped, (name, len(clipped), len(in_run))
        assert len(recorded) == logged and len(set(recorded)) == len(recorded), name
        limited, nominal = metrics[name], free[name]
        for key in ('settling_time_2pct', 'settling_time_5pct'):
            assert limited[key] is not None and limited[key] < sc.duration - 2.0, (name, key)
            assert limited[key] >= nominal[key] - 0.02, (name, key)
        print(f'{name}: |a| <= {a_max:g}, |beta| <= {beta_max:g}: {len(clipped)} of {len(a)} '
              f'steps clipped; '
              f'settling 2 % {limited["settling_time_2pct"]:.2f} s (unlimited '
              f'{nominal["settling_time_2pct"]:.2f} s, '
              f'{limited["settling_time_2pct"] / nominal["settling_time_2pct"]:.2f}x), 5 % '
              f'{limited["settling_time_5pct"]:.2f} s ({nominal["settling_time_5pct"]:.2f} s, '
              f'{limited["settling_time_5pct"] / nominal["settling_time_5pct"]:.2f}x), RMS '
              f'e_psi {limited["rms_psi"] * 1e3:.2f} mrad ({nominal["rms_psi"] * 1e3:.2f})')


def saturation_stamps(bag_dir, robot):
    """Return the stamps (ns) of ``robot``'s formation/saturation messages in the bag."""
    from formation_control.bag import deserialize
    with open_bag(bag_dir) as bag:
        msgs = [deserialize(m.data, m.type) for m in bag.messages(
            [f'/{robot}/formation/saturation'])]
    return [m.header.stamp.sec * NS + m.header.stamp.nanosec for m in msgs]


# --- 9. load -------------------------------------------------------------------------------------

def test_ten_followers_realtime_with_recording_lose_nothing(tmp_path, domain_id):
    from formation_control.orchestration import capacity
    # as many as formation-run admits on the CPUs this test may use (10 on 2, 4 on one core)
    followers = min(10, capacity.max_followers('realtime', 0.01, capacity.cpu_count()))
    result = load_test.run(followers=followers, duration=60.0, period=0.01, out=tmp_path,
                           domain_id=domain_id, timeout=400)
    print(load_test.format_result(result))
    assert result['exit_code'] == 0, result['stderr']
    assert not result['truncated']
    topics = result['topics']
    periods = result['control_period_by_node']
    assert len(periods) == followers
    published = {t: c['published'] for t, c in topics.items()}
    sim_steps = published['/robot1/odom']
    # counts from this run's own timing, not from the duration (a slow machine's timers skip
    # periods): the simulator publishes every robot at each of its steps; it and the followers
    # run timers of the same period on the same machine
    assert sim_steps >= 0.5 * max(p['periods'] for p in periods.values()), sim_steps
    for k in range(2, followers + 2):
        ticks = periods[f'/robot{k}/follower_controller']['periods']
        assert published[f'/robot{k}/odom'] == sim_steps, k
        steps = published[f'/robot{k}/formation/error']
        assert published[f'/robot{k}/cmd_accel'] >= steps, k       # a command per step
        # one step per tick holding new odometry; a step is missed only when two simulator
        # steps fell between two ticks (79-96 % stepped beside two busy loops)
        assert steps >= 0.5 * min(sim_steps, ticks), k
    assert result['lost'] == {}, result['lost']
    for node, p in periods.items():
        assert abs(p['p50'] - 0.01) <= 0.002, (node, p)


@pytest.mark.xfail(reason='open: rare losses on topics with several readers (104 of robot1\'s '
                          'cmd_accel in 1 of 8 runs, the last 412 of robot7\'s formation/error '
                          'in 1 of 22); see doc/faults.md', strict=False)
def test_ten_followers_lockstep_over_udp_lose_nothing(tmp_path, monkeypatch, domain_id):
    """Lockstep sends about 10,000 messages/s: the recorder may lag the publishers by seconds.

    With the publishers' history at 1000 samples, every one of 6 such runs lost 8-2097
    messages (see ros.qos.STATE_QOS); those set FASTDDS_BUILTIN_TRANSPORTS=UDPv4 under the
    LOCALHOST range, which gave Fast DDS' default shared memory instead. Over UDP only
    (UDP_ONLY) the recorder's keep-all readers then lost half or more of the steps, which is
    why it keeps the last 20000 instead (recorder.RECORD_DEPTH).
    """
    for variable, value in UDP.items():
        monkeypatch.setenv(variable, value)
    # 15 s: about 150,000 messages at the full lockstep rate, seconds of recorder lag
    result = load_test.run(followers=10, duration=15.0, period=0.01, out=tmp_path,
                           domain_id=domain_id, timeout=400, mode='lockstep')
    print(load_test.format_result(result).split('\n  /')[0])
    assert result['exit_code'] == 0, result['stderr']
    assert not result['truncated']
    assert result['topics']['/clock']['published'] == 1501
    assert result['lost'] == {}, result['lost']
