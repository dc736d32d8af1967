"""A follower's control step with its safety checks (pure core; the node wraps it).

``Follower.command`` turns the two robots' measurements into the follower's acceleration
command through its formation controller, and brakes instead when the input cannot be
trusted: a non-finite measurement, or l below ``l_min`` (G⁻¹ scales with l; F₂, P₂ with 1/l).
Braking: a = −k v, β = −k ω, clipped to the controller's limits.
"""

import math

from formation_control.geometry import FormationState


class Follower:
    """Controller + reference + safety checks for one follower."""

    def __init__(self, controller, desired, l_min=0.02, brake_gain=2.0):
        self.controller = controller
        self.desired = (float(desired[0]), float(desired[1]))
        self.l_min = float(l_min)
        self.brake_gain = float(brake_gain)
        self.state = None   # the last FormationState

    def reference(self, t):
        """Return (l_d, ψ_d, l̇_d, ψ̇_d, l̈_d, ψ̈_d) at time t (a constant formation)."""
        return (self.desired[0], self.desired[1], 0.0, 0.0, 0.0, 0.0)

    def set_desired(self, l_d, psi_d):
        """Move the formation target; the DIT surface restarts from s = 0."""
        self.desired = (float(l_d), float(psi_d))
        restart = getattr(self.controller, 'restart_surface', None)
        if restart is not None:
            restart()

    def brake(self, follower):
        """Return the braking command for the follower's measurement."""
        c = self.controller
        a = -self.brake_gain * follower.v if math.isfinite(follower.v) else 0.0
        b = -self.brake_gain * follower.omega if math.isfinite(follower.omega) else 0.0
        return (max(-c.a_max, min(c.a_max, a)), max(-c.beta_max, min(c.beta_max, b)))

    def command(self, leader, follower, t):
        """Return (a, β, problem): problem is None, or why the follower brakes instead."""
        if not (leader.is_finite() and follower.is_finite()):
            return (*self.brake(follower), 'non-finite odometry')
        fs = FormationState(leader, follower, self.controller.r)
        if not fs.l >= self.l_min:
            return (*self.brake(follower), f'l = {fs.l:.4f} m is below l_min = {self.l_min} m')
        self.state = fs
        a, b = self.controller.step(fs, self.reference(t))
        return a, b, None
