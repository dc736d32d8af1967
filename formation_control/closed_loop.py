"""Offline closed loop: the core controllers and robot dynamics stepped in one Python loop.

This is the paper's reproduction and the reference that lockstep ROS runs are checked against.
Each control step n (t_n = n T, T the control period) does what the nodes do over DDS:

1. every robot's state is expressed as Odometry fields and read back (``odom_fields`` →
   ``RobotMeasurement.from_odom_fields``), so controllers see exactly what the nodes see
   (e.g. the heading after its quaternion round trip);
2. leaders compute their command from their trajectory, followers from their leader's and
   their own measurement;
3. every robot is integrated over [t_n, t_n + T] with RK4, its command held.

Times are computed from integer nanoseconds, t_n = n·T_ns / 1e9, as the nodes do from stamps.
"""

import math

import numpy as np

from formation_control.controllers import make_controller
from formation_control.follower import Follower
from formation_control.geometry import RobotMeasurement
from formation_control.metrics import follower_metrics
from formation_control.trajectories import LeaderController, TRAJECTORIES
from sim_nodes.unicycle import Disturbance, draw_fluctuation, odom_fields, UnicycleRobot


def build_robot(scenario, name):
    """Return the UnicycleRobot of ``name`` with its start state, Δ and π from the scenario."""
    spec = scenario.robots[name]
    fluct = spec.fluctuation
    if fluct is None:
        fluct = draw_fluctuation(scenario.seed, name, scenario.fluctuation_range)
    d = spec.disturbance
    x, y, th = spec.pose
    return UnicycleRobot(x, y, th, v=spec.velocity[0], omega=spec.velocity[1],
                         fluctuation=fluct,
                         disturbance=Disturbance(d['amplitude'], d['frequency'], d['phase'],
                                                 d['offset']),
                         slip=scenario.slip)


def build_trajectory(kind, params, pose):
    """Return the Trajectory ``kind`` with ``params``; circle and line start at ``pose``."""
    cls = TRAJECTORIES[kind]
    if kind in ('circle', 'line'):
        return cls(**params, x0=pose[0], y0=pose[1], theta0=pose[2])
    return cls(**params)


def build_leader(scenario, name):
    """Return the LeaderController of a leader robot."""
    spec = scenario.robots[name]
    kind, params = spec.trajectory
    return LeaderController(build_trajectory(kind, params, spec.pose), **spec.tracking_gains)


def build_follower(scenario, name):
    """Return the Follower (controller + reference + safety checks) of a follower robot."""
    spec = scenario.robots[name]
    ctrl = make_controller(spec.controller, scenario.period_ns / 1e9, scenario.robot_radius,
                           scenario.gains_for(name), a_max=spec.limits[0],
                           beta_max=spec.limits[1])
    return Follower(ctrl, spec.desired, transition_time=spec.transition_time,
                    schedule=spec.schedule)


def measure(state):
    """Return what a controller sees of ``state``: the Odometry round trip."""
    return RobotMeasurement.from_odom_fields(*odom_fields(state))


def lumped_disturbance(fs, u_k, u_i, robot_k, robot_i, t):
    """Return the true d_ℓ = ÿ − G u_k = G Δ_k u_k + L̃ ũ_i + F + P at time t (DERIVATION §7)."""
    y1, y2 = fs.output_acceleration(robot_k.effective_input(u_k), robot_i.effective_input(u_i),
                                    robot_i.disturbance(t), robot_k.disturbance(t))
    g1, g2 = fs.apply_decoupling(*u_k)
    return y1 - g1, y2 - g2


class Run:
    """Time series of one offline run (numpy arrays) and its metrics."""

    def __init__(self, scenario, t, states, commands, followers):
        self.scenario = scenario
        self.t = t                    # (N,) s
        self.states = states          # name -> (N+1, 6) true states x, y, θ, ẋ, ẏ, ω
        self.commands = commands      # name -> (N, 2) a, β
        self.followers = followers    # name -> dict of (N,) arrays

    def metrics(self):
        """Return {follower: metric dict} (formation_control.metrics)."""
        out = {}
        for name, f in self.followers.items():
            cmd = self.commands[name]
            has_obs = f['has_observer']
            out[name] = follower_metrics(self.t, f['e_l'], f['e_psi'], cmd[:, 0], cmd[:, 1],
                                         f['ed_l'] if has_obs else None,
                                         f['ed_psi'] if has_obs else None)
        return out


def simulate(scenario, steps=None):
    """Run ``scenario`` offline for ``steps`` control periods (default: its duration)."""
    steps = scenario.steps if steps is None else steps
    period_ns = scenario.period_ns
    period = period_ns / 1e9
    substeps = scenario.substeps
    names = list(scenario.robots)
    robots = {n: build_robot(scenario, n) for n in names}
    leaders = {n: build_leader(scenario, n) for n in scenario.leaders}
    followers = {n: build_follower(scenario, n) for n in scenario.followers}
    lead_of = {n: scenario.robots[n].leader for n in followers}
    states = {n: [robots[n].state] for n in names}
    commands = {n: [] for n in names}
    logs = {n: {k: [] for k in ('l', 'psi', 'e_l', 'e_psi', 's_l', 's_psi', 'dhat_l',
                                'dhat_psi', 'ed_l', 'ed_psi', 'braking')} for n in followers}
    t_log = []
    for n in range(steps):
        t = n * period_ns / 1e9
        meas = {name: measure(robots[name].state) for name in names}
        u = {}
        for name, law in leaders.items():
            u[name] = law.step(meas[name], t)
        for name, fol in followers.items():
            a, b, problem = fol.command(meas[lead_of[name]], meas[name], t)
            u[name] = (a, b)
            log = logs[name]
            ctrl = fol.controller
            log['braking'].append(problem is not None)
            log['l'].append(fol.state.l if fol.state is not None else math.nan)
            log['psi'].append(fol.state.psi if fol.state is not None else math.nan)
            log['e_l'].append(ctrl.e[0])
            log['e_psi'].append(ctrl.e[1])
            log['s_l'].append(ctrl.s[0])
            log['s_psi'].append(ctrl.s[1])
            log['dhat_l'].append(ctrl.dhat[0])
            log['dhat_psi'].append(ctrl.dhat[1])
        for name, fol in followers.items():
            if not fol.controller.uses_observer:
                continue
            lead = lead_of[name]
            d1, d2 = lumped_disturbance(fol.state, u[name], u[lead], robots[name],
                                        robots[lead], t)
            logs[name]['ed_l'].append(d1 - fol.controller.dhat[0])
            logs[name]['ed_psi'].append(d2 - fol.controller.dhat[1])
        for name in names:
            robots[name].step(u[name], t, period, substeps)
            states[name].append(robots[name].state)
            commands[name].append(u[name])
        t_log.append(t)
    fol_arrays = {}
    for name, log in logs.items():
        arr = {k: np.asarray(v, dtype=float) for k, v in log.items()}
        if not followers[name].controller.uses_observer:
            arr['ed_l'] = arr['ed_psi'] = np.full(len(t_log), np.nan)
        arr['has_observer'] = followers[name].controller.uses_observer
        arr['saturation_count'] = followers[name].controller.saturation_count
        fol_arrays[name] = arr
    return Run(scenario, np.asarray(t_log), {n: np.asarray(v) for n, v in states.items()},
               {n: np.asarray(v, dtype=float) for n, v in commands.items()}, fol_arrays)


def min_distance(run):
    """Return the minimum distance between robot centres over the run (m)."""
    names = list(run.states)
    best = math.inf
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            pa, pb = run.states[a][:, :2], run.states[b][:, :2]
            best = min(best, float(np.min(np.hypot(*(pa - pb).T))))
    return best


def main(argv=None):
    """Run one scenario offline; print each follower's metrics and the minimum distance."""
    import argparse
    import sys

    from formation_control.scenario import load_scenario, ScenarioError
    parser = argparse.ArgumentParser(prog='python -m formation_control.closed_loop',
                                     description='Run a scenario in the offline closed loop.')
    parser.add_argument('scenario')
    args = parser.parse_args(argv)
    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    run = simulate(sc)
    print(f'{sc.name}: {sc.duration:g} s, {len(sc.robots)} robots, minimum distance between '
          f'robot centres {min_distance(run):.3f} m')
    for name, m in run.metrics().items():
        f = run.followers[name]
        settle = m['settling_time_2pct']
        print(f'  {name}: settling 2 % {"never" if settle is None else f"{settle:.2f} s"}, '
              f'RMS l {m["rms_l"] * 1e3:.3f} mm, RMS psi {m["rms_psi"] * 1e3:.3f} mrad, '
              f'final |e| {abs(f["e_l"][-1]) * 1e3:.3f} mm / '
              f'{abs(f["e_psi"][-1]) * 1e3:.3f} mrad, '
              f'TV beta {m["tv_beta"]:.1f}, peak beta {m["peak_beta"]:.1f}, '
              f'clipped steps {f["saturation_count"]}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
