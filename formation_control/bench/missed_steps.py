"""Missed steps, offline: what a realtime watchdog should send when a control step is missed.

    python -m formation_control.bench.missed_steps [SCENARIO] [--duration 120]
                                                   [--seeds 2 3 4 5] [--policies resend coast]

The offline closed loop (formation.closed_loop's robots, laws and bases) with the timing
faults of a loaded machine injected from a seeded random stream:

* a stall of the whole run, ``--stall`` s every 8-18 s: no node steps and the simulator
  catches up (``BaseGuard.catch_up``: each command held for 3 T after it arrived, then
  coasting until ``cmd_timeout``, as the simulator node does);
* a stale pair, ``--p-stale`` of the follower steps: the step takes its leader's sample of
  the step before (the leader's odometry was late);
* a follower gap, ``--p-gap`` of the follower steps start one: the follower makes no step
  for 3-7 periods. Its watchdog's policy: ``resend`` the last command (each re-send renews
  the base's hold, so the base applies it throughout) or ``coast`` (a = β = 0 from the
  second missed period on, the watchdog firing 1.5 T after the last step).

After a stall or gap the follower steps with the measured dt (``Follower.command``). For each
policy and seed it prints the largest |e_l| after 5 s over the followers and the closest
approach of two robot centres. Without faults (``--stall 0 --p-stale 0 --p-gap 0``) the loop
is ``closed_loop.simulate`` step for step (test/bench/test_missed_steps.py).
"""

import argparse
import math
import random
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from formation_control import SOURCE_ROOT
from formation_control.formation.closed_loop import (build_follower, build_integrator,
                                                     build_leader, build_robot, measure)
from formation_control.formation.scenario import load_scenario, ScenarioError
from formation_control.plants.base_guard import BaseGuard

POLICIES = ('resend', 'coast')
CMD_TIMEOUT = 0.5       # s, the simulator's default: coasting ends, braking starts
SETTLED_AFTER = 5.0     # s: errors are compared after the initial convergence


def run(scenario, policy: str, seed: int, stall: float = 0.1, p_stale: float = 0.05,
        p_gap: float = 0.02, duration: Optional[float] = None) -> Dict[str, object]:
    """Run ``scenario`` offline with injected faults; return its errors and closest approach.

    Args:
        scenario: a loaded scenario (every robot on the acceleration interface).
        policy: 'resend' or 'coast' (what the base gets during a follower's gap).
        seed: of the fault stream.
        stall: length of the whole-run stalls (s; 0: none).
        p_stale: probability that a follower step takes the leader's previous sample.
        p_gap: probability per follower step that a gap of 3-7 missed steps starts.
        duration: s (default: the scenario's).

    Returns:
        {'max_e_l': {follower: m after SETTLED_AFTER}, 'min_distance': m, 'e_l': {follower:
        [e_l per step it took]}}.
    """
    if policy not in POLICIES:
        raise ValueError(f'policy must be one of {", ".join(POLICIES)}, got {policy!r}')
    names = list(scenario.robots)
    if any(build_integrator(scenario, n) is not None for n in names):
        raise ValueError('missed_steps models acceleration commands only; a robot of this '
                         'scenario has a velocity command_interface')
    rng = random.Random(seed)
    period = scenario.period_ns / 1e9
    duration = scenario.duration if duration is None else float(duration)
    steps = int(round(duration / period))
    substeps = scenario.substeps
    robots = {n: build_robot(scenario, n) for n in names}
    leaders = {n: build_leader(scenario, n) for n in scenario.leaders}
    followers = {n: build_follower(scenario, n) for n in scenario.followers}
    lead_of = {n: scenario.robots[n].leader for n in followers}
    guards = {n: BaseGuard(robots[n], getattr(scenario.robots[n], 'body', None)) for n in names}
    stall_steps = int(round(stall / period))
    stall_at = set()
    t_stall = SETTLED_AFTER
    while stall_steps and t_stall < duration - 1.0:
        t_stall += rng.uniform(8.0, 18.0)
        stall_at.add(int(t_stall / period))
    u = {n: (0.0, 0.0) for n in names}
    dt = {n: None for n in followers}        # measured period of the next step (None: T)
    gap = {n: 0 for n in followers}          # missed steps left
    missed = {n: 0 for n in followers}       # missed steps so far in this gap
    e_l = {n: [] for n in followers}
    max_e = {n: 0.0 for n in followers}
    closest = math.inf
    previous = None
    n = 0
    while n < steps:
        t = n * scenario.period_ns / 1e9      # as closed_loop.simulate (bit for bit)
        meas = {k: measure(robots[k].state) for k in names}
        for k, law in leaders.items():
            u[k] = law.step(meas[k], t)
        for k, fol in followers.items():
            if p_gap and gap[k] == 0 and t > SETTLED_AFTER and rng.random() < p_gap:
                gap[k] = rng.randint(3, 7)
            if gap[k]:
                gap[k] -= 1
                missed[k] += 1
                if policy == 'coast' and missed[k] > 1:
                    u[k] = (0.0, 0.0)
                continue
            if missed[k]:
                dt[k] = (missed[k] + 1) * period
                missed[k] = 0
            lead = meas[lead_of[k]]
            if p_stale and previous is not None and rng.random() < p_stale:
                lead = previous[lead_of[k]]
            a, b, _ = fol.command(lead, meas[k], t, dt[k])
            u[k] = (a, b)
            dt[k] = None
            e = fol.controller.e[0]
            e_l[k].append(e)
            if t > SETTLED_AFTER:
                max_e[k] = max(max_e[k], abs(e))
        previous = meas
        if n in stall_at:
            span = (stall_steps + 1) * period
            for k in names:
                guards[k].catch_up(guards[k].command(*u[k]), t, span, 3.0 * period,
                                   scenario.integration_step, CMD_TIMEOUT)
            for k in followers:
                dt[k] = span
            n += stall_steps + 1
        else:
            for k in names:
                guards[k].step(guards[k].command(*u[k]), t, period, substeps)
            n += 1
        states = [robots[k].state for k in names]
        for i in range(len(states)):
            for j in range(i + 1, len(states)):
                d = math.hypot(states[i][0] - states[j][0], states[i][1] - states[j][1])
                closest = min(closest, d)
    return {'max_e_l': max_e, 'min_distance': closest, 'e_l': e_l}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point: print one line per policy and seed; exit 2 on a bad scenario."""
    parser = argparse.ArgumentParser(prog='python -m formation_control.bench.missed_steps',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('scenario', nargs='?', type=Path,
                        default=SOURCE_ROOT / 'config' / 'scenarios' / 'column10.yaml')
    parser.add_argument('--duration', type=float, default=120.0, help='s')
    parser.add_argument('--seeds', type=int, nargs='+', default=[2, 3, 4, 5])
    parser.add_argument('--policies', nargs='+', choices=POLICIES, default=list(POLICIES))
    parser.add_argument('--stall', type=float, default=0.1, help='s')
    parser.add_argument('--p-stale', type=float, default=0.05)
    parser.add_argument('--p-gap', type=float, default=0.02)
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        results: List[str] = []
        for policy in args.policies:
            for seed in args.seeds:
                r = run(scenario, policy, seed, args.stall, args.p_stale, args.p_gap,
                        args.duration)
                worst = max(r['max_e_l'], key=r['max_e_l'].get)
                results.append(f'{policy:6s} seed {seed}: max |e_l| after {SETTLED_AFTER:g} s '
                               f'{r["max_e_l"][worst] * 1e3:6.1f} mm ({worst}), closest '
                               f'approach {r["min_distance"]:.4f} m')
                print(results[-1], flush=True)
    except (OSError, ScenarioError, ValueError) as exc:
        print(f'missed_steps: {args.scenario}: {exc}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
