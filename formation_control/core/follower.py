"""A follower's control step with its safety checks (pure core; the node wraps it).

``Follower.command`` turns the two robots' measurements into the follower's acceleration
command through its formation controller, and brakes instead when the input cannot be
trusted: a non-finite measurement, or l below ``l_min`` (G⁻¹ scales with l; F₂, P₂ with 1/l),
or when the law overflows on a diverged state (|ė0|^{a1} beyond the float range), or when its
command or an internal value (e, s, d̂) is non-finite or beyond ``limits.INTERNAL_BOUND``
(the law is then reset, so it restarts from the next trusted measurement).
Braking: a = −k v, β = −k ω, clipped to the controller's limits (it opposes the velocity, so
it never speeds the robot up).

Formation changes: a new target (l_d, ψ_d) — from ``set_desired`` or a time ``schedule`` — is
reached along a minimum-jerk reference over ``transition_time`` T (s) from the reference's
value y0 at the switch time t0, with τ = (t − t0)/T and Δ = target − y0 (ψ by the short way):

    y_d = y0 + Δ (10τ³ − 15τ⁴ + 6τ⁵),  ẏ_d = Δ/T (30τ² − 60τ³ + 30τ⁴),
    ÿ_d = Δ/T² (60τ − 180τ² + 120τ³),

fed forward to the controller (ẏ_d and ÿ_d enter its errors and v), so the surface never
sees a step.
"""

import math

from formation_control.core.geometry import FormationState, wrap_angle
from formation_control.core.limits import BRAKE_GAIN, brake_command, internals_problem


class Follower:
    """Controller + reference + safety checks for one follower."""

    def __init__(self, controller, desired, l_min=0.02, brake_gain=BRAKE_GAIN, transition_time=3.0,
                 schedule=()):
        self.controller = controller
        self.desired = (float(desired[0]), float(desired[1]))
        self.l_min = float(l_min)
        self.brake_gain = float(brake_gain)
        if not transition_time > 0.0:
            raise ValueError(f'transition_time must be > 0, got {transition_time}')
        self.transition_time = float(transition_time)
        self.schedule = sorted((float(t), float(l_d), float(p)) for t, l_d, p in schedule)
        # the reference is a transition (t0, y0_l, y0_psi, Δ_l, Δ_psi); a constant one is done
        self._transition = (-math.inf, self.desired[0], self.desired[1], 0.0, 0.0)
        self._pending = False
        # (t, reference) once the transition is over at t: the reference is constant from then
        self._reached = None
        self.state = None   # the last FormationState

    def reference(self, t):
        """Return (l_d, ψ_d, l̇_d, ψ̇_d, l̈_d, ψ̈_d) at time t."""
        while self.schedule and self.schedule[0][0] <= t:
            _, l_d, psi_d = self.schedule.pop(0)
            self.set_desired(l_d, psi_d)
        if self._pending:
            start = self._current(t)
            self._transition = (t, start[0], start[1], self.desired[0] - start[0],
                                wrap_angle(self.desired[1] - start[1]))
            self._pending = False
            self._reached = None
        elif self._reached is not None and t >= self._reached[0]:
            return self._reached[1]
        return self._current(t)

    def _current(self, t):
        t0, y0_l, y0_p, d_l, d_p = self._transition
        big_t = self.transition_time
        tau = (t - t0) / big_t
        if tau >= 1.0:
            ref = (y0_l + d_l, wrap_angle(y0_p + d_p), 0.0, 0.0, 0.0, 0.0)
            self._reached = (t, ref)
            return ref
        tau = max(tau, 0.0)
        shape = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        rate = tau * tau * (30.0 - 60.0 * tau + 30.0 * tau * tau) / big_t
        curv = tau * (60.0 - 180.0 * tau + 120.0 * tau * tau) / (big_t * big_t)
        return (y0_l + d_l * shape, wrap_angle(y0_p + d_p * shape), d_l * rate, d_p * rate,
                d_l * curv, d_p * curv)

    def set_desired(self, l_d, psi_d):
        """Move the formation target; the reference moves there along a minimum-jerk path.

        The transition starts at the next control step, from the reference's value then.
        """
        self.desired = (float(l_d), float(psi_d))
        self._pending = True

    def brake(self, follower):
        """Return the braking command for the follower's measurement."""
        c = self.controller
        return brake_command(follower.v, follower.omega, self.brake_gain, c.a_max, c.beta_max)

    def command(self, leader, follower, t, dt=None):
        """Return (a, β, problem): problem is None, or why the follower brakes instead.

        ``dt`` (s): the time since the previous step's measurement (None: the nominal period).
        """
        if not (leader.is_finite() and follower.is_finite()):
            return (*self.brake(follower), 'non-finite odometry')
        fs = FormationState(leader, follower, self.controller.r)
        if not fs.l >= self.l_min:
            return (*self.brake(follower), f'l = {fs.l:.4f} m is below l_min = {self.l_min} m')
        self.state = fs
        try:
            a, b = self.controller.step(fs, self.reference(t), dt)
        except OverflowError:   # |ė0|^a1 of a diverged state: brake rather than crash
            self.controller.reset()
            return (*self.brake(follower), f'controller overflow at l = {fs.l:.4g} m, '
                                           f'l_dot = {fs.l_dot:.4g} m/s')
        c = self.controller
        problem = internals_problem((a, b) + c.e + c.s + c.dhat)
        if problem is not None:
            c.reset()
            return (*self.brake(follower), f'controller {problem} at l = {fs.l:.4g} m: reset')
        return a, b, None
