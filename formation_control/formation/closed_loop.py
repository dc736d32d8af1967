"""Offline closed loop: the core controllers and robot dynamics stepped in one Python loop.

This is the paper's reproduction and the reference that lockstep ROS runs are checked against.
Each control step n (t_n = n T, T the control period) does what the nodes do over DDS:

1. every robot's state is expressed as Odometry fields and read back (``odom_fields`` →
   ``RobotMeasurement.from_odom_fields``), so controllers see exactly what the nodes see
   (e.g. the heading after its quaternion round trip);
2. leaders compute their command from their trajectory, followers from their leader's and
   their own measurement;
3. every robot is integrated over [t_n, t_n + T] with RK4, its command held, through its
   base (``formation_control.plants.base_guard``: the command clipped to the body's limits,
   the top speeds),
   as the simulator node does.

A robot with a velocity ``command_interface`` (twist_stamped, twist) is a kinematic base
(``UnicycleRobot(model='kinematic')`` with the scenario's ``velocity_lag``): its (a, β) go
through a ``VelocityIntegrator`` fed with its measurement, as its node does, and the base
gets the integrated (v, ω). ``commands`` then logs the integrated acceleration (what the node
publishes on cmd_accel).

Times are computed from integer nanoseconds, t_n = n·T_ns / 1e9, as the nodes do from stamps.
"""

import math
from math import atan2, cos, sin
from typing import Dict, Optional, Sequence, Tuple, TYPE_CHECKING

import numpy as np

from formation_control.controllers import make_controller
from formation_control.core.follower import Follower
from formation_control.core.geometry import RobotMeasurement
from formation_control.core.metrics import follower_metrics
from formation_control.core.trajectories import LeaderController, TRAJECTORIES
from formation_control.core.velocity_command import VELOCITY_INTERFACES, VelocityIntegrator
from formation_control.plants.base_guard import BaseGuard
from formation_control.plants.unicycle import Disturbance, draw_fluctuation, UnicycleRobot

if TYPE_CHECKING:     # core.scenario imports this module's builders lazily: no import cycle
    from formation_control.formation.scenario import Scenario


def build_robot(scenario: 'Scenario', name: str):
    """Return the robot of ``name`` with its start state, Δ and π from the scenario.

    A UnicycleRobot, or a ``mujoco_base.MujocoBase`` for ``plant: mujoco`` (as mujoco_sim
    builds it, so the offline loop and a lockstep mujoco_sim run step the same physics).
    """
    spec = scenario.robots[name]
    fluct = spec.fluctuation
    if fluct is None:
        fluct = draw_fluctuation(scenario.seed, name, scenario.fluctuation_range)
    d = spec.disturbance
    x, y, th = spec.pose
    if getattr(scenario, 'plant', 'unicycle') == 'mujoco':
        from formation_control.plants.mujoco_base import MujocoBase
        return MujocoBase(x, y, th, v=spec.velocity[0], omega=spec.velocity[1],
                          geometry=scenario.base,
                          disturbance=Disturbance(d['amplitude'], d['frequency'], d['phase'],
                                                  d['offset']),
                          timestep=scenario.physics_step)
    kinematic = getattr(spec, 'command_interface', 'accel') in VELOCITY_INTERFACES
    return UnicycleRobot(x, y, th, v=spec.velocity[0], omega=spec.velocity[1],
                         fluctuation=fluct,
                         disturbance=Disturbance(d['amplitude'], d['frequency'], d['phase'],
                                                 d['offset']),
                         slip=scenario.slip, model='kinematic' if kinematic else 'dynamic',
                         velocity_lag=getattr(scenario, 'velocity_lag', 0.0),
                         slip_damping=getattr(scenario, 'slip_damping', 0.0))


def build_integrator(scenario: 'Scenario', name: str) -> Optional[VelocityIntegrator]:
    """Return the VelocityIntegrator of a velocity-commanded robot, or None (accel)."""
    spec = scenario.robots[name]
    if getattr(spec, 'command_interface', 'accel') not in VELOCITY_INTERFACES:
        return None
    v_max, omega_max = getattr(spec, 'velocity_limits', (math.inf, math.inf))
    return VelocityIntegrator(scenario.period_ns / 1e9, v_max, omega_max, spec.limits[0],
                              spec.limits[1])


def build_trajectory(kind: str, params: Dict[str, float],
                     pose: Sequence[float]):
    """Return the Trajectory ``kind`` with ``params``; circle and line start at ``pose``."""
    cls = TRAJECTORIES[kind]
    if kind in ('circle', 'line'):
        return cls(**params, x0=pose[0], y0=pose[1], theta0=pose[2])
    return cls(**params)


def build_leader(scenario: 'Scenario', name: str) -> LeaderController:
    """Return the LeaderController of a leader robot."""
    spec = scenario.robots[name]
    kind, params = spec.trajectory
    return LeaderController(build_trajectory(kind, params, spec.pose), **spec.tracking_gains)


def build_follower(scenario: 'Scenario', name: str) -> Follower:
    """Return the Follower (controller + reference + safety checks) of a follower robot."""
    spec = scenario.robots[name]
    ctrl = make_controller(spec.controller, scenario.period_ns / 1e9, scenario.robot_radius,
                           scenario.gains_for(name), a_max=spec.limits[0],
                           beta_max=spec.limits[1])
    return Follower(ctrl, spec.desired, transition_time=spec.transition_time,
                    schedule=spec.schedule)


def measure(state: Sequence[float]) -> RobotMeasurement:
    """Return what a controller sees of ``state``: the Odometry round trip.

    ``RobotMeasurement.from_odom_fields(*odom_fields(state))`` with the same operations in
    the same order (so bit-identical), without the intermediate tuple and calls.
    """
    x, y, th, vx, vy, w = state
    c, s = cos(th), sin(th)
    qz, qw = sin(0.5 * th), cos(0.5 * th)
    return RobotMeasurement(x, y, atan2(2.0 * qw * qz, 1.0 - 2.0 * qz * qz),
                            vx * c + vy * s, -vx * s + vy * c, w)


def _lateral_friction(robot, meas):
    """Return the lateral friction −c v⊥ e⊥(θ) (m/s², world frame) of ``robot`` at ``meas``.

    ``meas`` is its RobotMeasurement (θ, v⊥); (0, 0) for a robot without it (no slip,
    kinematic, MuJoCo or c = 0).
    """
    c = getattr(robot, 'slip_friction', 0.0)
    if not c or not robot.slip or robot.model != 'dynamic':
        return 0.0, 0.0
    f = c * meas.v_lat
    return f * sin(meas.theta), -f * cos(meas.theta)


def lumped_disturbance(fs, u_k: Tuple[float, float], u_i: Tuple[float, float], robot_k,
                       robot_i, t: float) -> Tuple[float, float]:
    """Return the true d_ℓ = ÿ − G u_k = G Δ_k u_k + L̃ ũ_i + F + P at t (doc/derivation.md §7).

    ``fs.output_acceleration(ũ_k, ũ_i, π_i(t), π_k(t)) − fs.apply_decoupling(*u_k)``, inlined
    with the same operations in the same order (bit-identical; the offline loop's hot path).

    Args:
        fs: the follower's FormationState at t (geometry.FormationState).
        u_k, u_i: commands (a m/s², β rad/s²) of the follower k and its leader i.
        robot_k, robot_i: their robots (fluctuation Δ, disturbance π(t)).
        t: time (s).

    Returns:
        (d_ℓ in m/s², d_ψ in rad/s²).
    """
    ek, fk = robot_k.fluctuation
    ei = robot_i.fluctuation[0]
    uk1 = (1.0 + ek) * u_k[0]
    uk2 = (1.0 + fk) * u_k[1]
    ui1 = (1.0 + ei) * u_i[0]
    ui2 = (1.0 + robot_i.fluctuation[1]) * u_i[1]
    pi_x, pi_y, pi_t = robot_i.disturbance(t)
    pk_x, pk_y, pk_t = robot_k.disturbance(t)
    if getattr(robot_i, 'slip_friction', 0.0) or getattr(robot_k, 'slip_friction', 0.0):
        # the lateral friction −c v⊥ e⊥(θ) is a planar force like π_xy (unicycle.py)
        fx, fy = _lateral_friction(robot_i, fs.leader)
        pi_x, pi_y = pi_x + fx, pi_y + fy
        fx, fy = _lateral_friction(robot_k, fs.follower)
        pk_x, pk_y = pk_x + fx, pk_y + fy
    cg, sg, r, length = fs.cos_gamma, fs.sin_gamma, fs.r, fs.l
    ca, sa = fs.cos_alpha, fs.sin_alpha
    # G ũ_k
    g1 = cg * uk1 + r * sg * uk2
    g2 = (-sg * uk1 + r * cg * uk2) / length
    # L̃ = ((−cos ψ, 0), (sin ψ / l, −1))
    psi = fs.psi
    l11 = -cos(psi)
    l21 = sin(psi) / length
    # F (velocity products)
    lead, fol = fs.leader, fs.follower
    dcx = -fol.omega * fol.vy + lead.omega * lead.vy
    dcy = fol.omega * fol.vx - lead.omega * lead.vx
    wk2 = fol.omega * fol.omega
    ad = fs.alpha_dot
    f1 = length * ad * ad + dcx * ca + dcy * sa - r * wk2 * cg
    f2 = (-dcx * sa + dcy * ca + r * wk2 * sg - 2.0 * fs.l_dot * ad) / length
    # P (disturbances)
    dx = pk_x - pi_x
    dy = pk_y - pi_y
    p1 = dx * ca + dy * sa + r * pk_t * sg
    p2 = (-dx * sa + dy * ca + r * pk_t * cg) / length - pi_t
    y1 = g1 + l11 * ui1 + f1 + p1
    y2 = g2 + l21 * ui1 + -1.0 * ui2 + f2 + p2
    # G u_k
    a, b = u_k
    return y1 - (cg * a + r * sg * b), y2 - (-sg * a + r * cg * b) / length


class Run:
    """Time series of one offline run (numpy arrays) and its metrics."""

    def __init__(self, scenario, t, states, commands, followers):
        self.scenario = scenario
        self.t = t                    # (N,) s
        self.states = states          # name -> (N+1, 6) true states x, y, θ, ẋ, ẏ, ω
        self.commands = commands      # name -> (N, 2) a, β
        self.followers = followers    # name -> dict of (N,) arrays

    def metrics(self):
        """Return {follower: metric dict} (formation_control.core.metrics)."""
        out = {}
        for name, f in self.followers.items():
            cmd = self.commands[name]
            has_obs = f['has_observer']
            out[name] = follower_metrics(self.t, f['e_l'], f['e_psi'], cmd[:, 0], cmd[:, 1],
                                         f['ed_l'] if has_obs else None,
                                         f['ed_psi'] if has_obs else None)
        return out


def simulate(scenario: 'Scenario', steps: Optional[int] = None) -> 'Run':
    """Run ``scenario`` offline for ``steps`` control periods (default: its duration).

    Args:
        scenario: the validated scenario.
        steps: number N of control periods T (default duration / T).

    Returns:
        The Run: t_n = n T for n < N, the states at t_0..t_N, the commands and the followers'
        series at t_0..t_(N-1).
    """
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
    # the loop works on lists and bound methods (no dict look-ups per step)
    robot_list = [robots[name] for name in names]
    index = {name: k for k, name in enumerate(names)}
    leader_list = [(index[name], law.step) for name, law in leaders.items()]
    follower_list = []
    for name, fol in followers.items():
        log = logs[name]
        keys = ('braking', 'l', 'psi', 'e_l', 'e_psi', 's_l', 's_psi', 'dhat_l', 'dhat_psi')
        appends = tuple(log[k].append for k in keys)
        observed = (log['ed_l'].append, log['ed_psi'].append) \
            if fol.controller.uses_observer else None
        follower_list.append((index[name], index[lead_of[name]], fol, fol.controller, appends,
                              observed))
    # each robot's base, as the simulator node has it (limits.py; the paper's runs never
    # reach its limits, so there it changes nothing)
    steppers = [(BaseGuard(robot, getattr(scenario.robots[name], 'body', None)),
                 states[name].append, commands[name].append)
                for robot, name in zip(robot_list, names)]
    integrators = [(k, vi) for k, vi in enumerate(build_integrator(scenario, name)
                                                  for name in names) if vi is not None]
    braking = [False] * len(robot_list)
    nan = math.nan
    for n in range(steps):
        t = n * period_ns / 1e9
        meas = [measure(robot.state) for robot in robot_list]
        u = [None] * len(robot_list)
        for k, law_step in leader_list:
            u[k] = law_step(meas[k], t)
        for k, lead, fol, ctrl, appends, _ in follower_list:
            a, b, problem = fol.command(meas[lead], meas[k], t)
            u[k] = (a, b)
            braking[k] = problem is not None
            fs = fol.state
            appends[0](problem is not None)
            appends[1](fs.l if fs is not None else nan)
            appends[2](fs.psi if fs is not None else nan)
            e, sv, dhat = ctrl.e, ctrl.s, ctrl.dhat
            appends[3](e[0])
            appends[4](e[1])
            appends[5](sv[0])
            appends[6](sv[1])
            appends[7](dhat[0])
            appends[8](dhat[1])
        plant = list(u)
        for k, vi in integrators:      # velocity bases: integrate (a, β) as the node does
            m = meas[k]
            plant[k] = vi.brake(m.v, m.omega, t) if braking[k] else \
                vi.step(u[k][0], u[k][1], m.v, m.omega, t)
            u[k] = vi.accel
        for k, lead, fol, ctrl, _, observed in follower_list:
            if observed is None:
                continue
            d1, d2 = lumped_disturbance(fol.state, u[k], u[lead], robot_list[k],
                                        robot_list[lead], t)
            observed[0](d1 - ctrl.dhat[0])
            observed[1](d2 - ctrl.dhat[1])
        for (guard, add_state, add_command), command, drive in zip(steppers, u, plant):
            guard.step(guard.command(*drive), t, period, substeps)
            add_state(guard.robot.state)
            add_command(command)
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


def min_distance(run: 'Run') -> float:
    """Return the minimum distance between robot centres over the run's states (m)."""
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

    from formation_control.formation.scenario import load_scenario, ScenarioError
    parser = argparse.ArgumentParser(prog='python -m formation_control.formation.closed_loop',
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
