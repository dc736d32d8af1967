"""Whether a run was safe: what its bag and its nodes' exit reports say (pure, no rclpy).

A run is unsafe (``formation-run`` and ``formation-analyze`` exit 3, doc/exit_codes.md) when

* a robot's recorded state is non-finite or absurd (limits.RobotLimits.state_problem on the
  odometry: position beyond ±WORLD_BOUND, speed beyond SPEED_FACTOR × v_max), or the simulator
  reported a robot fault (it stopped that robot);
* two robots came closer than their bodies allow: centre distance < r_i + r_j, the scenario's
  ``body.radius`` (not ``robot_radius``, the reference-point offset);
* a follower braked for more than BRAKE_SHARE of its commands while it was controlling: the
  braking while it waits for its first odometry pair (the robot at rest) and the braking
  after its own odometry stopped for good (the end of the run) do not count, or a short run
  would be unsafe for waiting.

``lost_messages`` compares what the nodes say they published with what the bag holds:
messages are lost only when published > recorded.
"""

import math
from typing import Any, Dict, Iterable, List, Optional, Tuple

import numpy as np

from formation_control.core import limits

BRAKE_SHARE = 0.2    # a follower braking for more than this share of its commands failed


def _body(scenario, name):
    spec = scenario.robots.get(name) if scenario is not None else None
    return getattr(spec, 'body', None) or limits.RobotLimits()


def bag_problems(run: Any) -> List[str]:
    """Return the lines saying why a loaded run (run_analysis.RunData) was unsafe, or []."""
    problems = []
    scenario = run.scenario
    for name, series in run.robots.items():
        if not len(series.t):
            continue
        body = _body(scenario, name)
        x, y = np.asarray(series.x, float), np.asarray(series.y, float)
        speed = np.hypot(np.asarray(series.v, float), np.asarray(series.v_lat, float))
        omega = np.asarray(series.omega, float)
        bad = ~(np.isfinite(x) & np.isfinite(y) & np.isfinite(speed) & np.isfinite(omega))
        bad |= (np.abs(x) > limits.WORLD_BOUND) | (np.abs(y) > limits.WORLD_BOUND)
        bad |= speed > limits.SPEED_FACTOR * body.v_max
        bad |= np.abs(omega) > limits.SPEED_FACTOR * body.omega_max
        if bad.any():
            k = int(np.argmax(bad))
            problems.append(f'{name}: state went non-finite or absurd at t = {series.t[k]:.3f} s '
                            f'({int(bad.sum())} of {len(bad)} odometry samples; x = '
                            f'{x[k]:.4g} m, speed = {speed[k]:.4g} m/s, omega = '
                            f'{omega[k]:.4g} rad/s)')
    names = list(run.robots)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ra, rb = run.robots[a], run.robots[b]
            common, ia, ib = np.intersect1d(ra.stamps_ns, rb.stamps_ns, assume_unique=True,
                                            return_indices=True)
            if not len(common):
                continue
            d = np.hypot(np.asarray(ra.x)[ia] - np.asarray(rb.x)[ib],
                         np.asarray(ra.y)[ia] - np.asarray(rb.y)[ib])
            allowed = _body(scenario, a).body_radius + _body(scenario, b).body_radius
            finite = np.isfinite(d)
            if finite.any() and float(np.min(d[finite])) < allowed:
                k = int(np.argmin(np.where(finite, d, np.inf)))
                problems.append(f'{a} and {b} collided: {float(d[k]):.4f} m apart at t = '
                                f'{ra.t[ia[k]]:.3f} s, closer than their bodies allow '
                                f'({allowed:.4f} m)')
    return problems


def is_unsafe_line(line: str) -> bool:
    """Return True if ``line`` (of run.problems) says the run was unsafe (this module's)."""
    return any(mark in line for mark in _MARKS)


_MARKS = ('state went non-finite or absurd', 'closer than their bodies allow', 'robot fault',
          'the follower braked for')


def lost_messages(published: Dict[str, int], recorded: Dict[str, int]
                  ) -> Dict[str, Tuple[int, int]]:
    """Return {topic: (published, recorded)} for the topics with fewer messages in the bag."""
    return {t: (n, recorded.get(t, 0)) for t, n in published.items() if n > recorded.get(t, 0)}


def report_problems(reports: Iterable[Dict[str, Any]]) -> List[str]:
    """Return unsafe-run lines from the nodes' exit reports (formation_control.ros.exit_report).

    A robot fault the simulator reported (it stopped that robot), a follower that braked for
    more than BRAKE_SHARE of its commands while controlling (over all of its processes, when
    it was respawned; each process's ``braking_before_first_step`` and
    ``braking_after_odometry_ended`` are left out).

    Args:
        reports: the run's exit reports (exit_report.read).
    """
    problems = []
    for sim in (r for r in reports if r.get('role') == 'simulator'):
        for fault in sim.get('robot_faults') or ():
            problems.append(f"{fault['robot']}: robot fault at t = {float(fault['t']):.3f} s: "
                            f"{fault['reason']} (the simulator stopped it)")
    totals = {}
    for r in reports:
        if r.get('role') == 'follower':
            name = r['node'].strip('/').split('/')[0]
            steps, brakes = totals.get(name, (0, 0))
            totals[name] = (steps + int(r.get('steps', 0)),
                            brakes + int(r.get('braking_commands', 0))
                            - int(r.get('braking_before_first_step', 0))
                            - int(r.get('braking_after_odometry_ended', 0)))
    for name, (steps, brakes) in totals.items():
        total = steps + brakes
        if total and brakes > BRAKE_SHARE * total:
            problems.append(f'{name}: the follower braked for {brakes} of its {total} commands '
                            f'while controlling ({100.0 * brakes / total:.0f} % > '
                            f'{100 * BRAKE_SHARE:.0f} %)')
    return problems


def finite_or_none(value: Any) -> Optional[float]:
    """Return value if it is a finite number, else None (a report cell, not 170 digits)."""
    return value if isinstance(value, (int, float)) and math.isfinite(value) else None
