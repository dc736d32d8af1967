"""Formation geometry and input–output model of a leader–follower pair (doc/derivation.md §2–4).

Pure Python floats (no numpy, no rclpy): one pair's geometry costs a few microseconds.

Follower k keeps its reference point p̄_k = p_k + r e(θ_k) (front castor, offset r) at
distance l and bearing ψ from leader i:

    w = p̄_k − p_i,  l = ‖w‖,  α = atan2(w_y, w_x),  ψ = wrap(α − θ_i),  γ = α − θ_k.

With y = [l, ψ]ᵀ the output obeys  ÿ = G(l, γ) ũ_k + L̃(l, ψ) ũ_i + F + P  where

    G = [[cos γ, r sin γ], [−sin γ / l, r cos γ / l]],        det G = r / l,
    G⁻¹ = [[cos γ, −l sin γ], [sin γ / r, l cos γ / r]],
    L̃ = [[−cos ψ, 0], [sin ψ / l, −1]],

F is the velocity-product term (computable from both robots' velocities) and P the
disturbance term. Units: m, rad, s.
"""

import math
from typing import Tuple

PI = math.pi
TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """Wrap an angle to (−π, π].

    Args:
        a: angle (rad), finite.

    Returns:
        a + 2πk (rad) in (−π, π], k an integer.
    """
    a = math.fmod(a + PI, TWO_PI)
    if a <= 0.0:
        a += TWO_PI
    return a - PI


class RobotMeasurement:
    """A robot's state as a controller sees it, built from the Odometry fields.

    Fields: x, y (m), theta (rad, in (−π, π] after the quaternion round trip), v, v_lat (m/s,
    body frame), omega (rad/s), and the world-frame velocity vx, vy (m/s).
    """

    __slots__ = ('x', 'y', 'theta', 'v', 'v_lat', 'omega', 'vx', 'vy')

    def __init__(self, x, y, theta, v, v_lat, omega):
        self.x = x
        self.y = y
        self.theta = theta
        self.v = v
        self.v_lat = v_lat
        self.omega = omega
        c, s = math.cos(theta), math.sin(theta)
        self.vx = v * c - v_lat * s
        self.vy = v * s + v_lat * c

    @classmethod
    def from_odom_fields(cls, x, y, qz, qw, v, v_lat, omega):
        """Build from Odometry pose (yaw-only quaternion q_z, q_w) and body-frame twist."""
        # yaw of a quaternion with q_x = q_y = 0: atan2(2 q_w q_z, 1 − 2 q_z²)
        theta = math.atan2(2.0 * qw * qz, 1.0 - 2.0 * qz * qz)
        return cls(x, y, theta, v, v_lat, omega)

    def is_finite(self):
        """Return True when every field is a finite number."""
        isfinite = math.isfinite
        return (isfinite(self.x) and isfinite(self.y) and isfinite(self.theta)
                and isfinite(self.v) and isfinite(self.v_lat) and isfinite(self.omega))


class FormationState:
    """Measured formation variables of one pair (doc/derivation.md §2–3).

    l (m), psi (rad, wrapped), gamma (rad), l_dot (m/s), psi_dot (rad/s), alpha (rad, world
    bearing of p̄_k from p_i) and alpha_dot (rad/s).
    """

    __slots__ = ('l', 'psi', 'gamma', 'l_dot', 'psi_dot', 'alpha', 'alpha_dot',
                 'cos_alpha', 'sin_alpha', 'cos_gamma', 'sin_gamma', 'leader', 'follower', 'r')

    def __init__(self, leader, follower, r):
        ck, sk = math.cos(follower.theta), math.sin(follower.theta)
        wx = follower.x + r * ck - leader.x
        wy = follower.y + r * sk - leader.y
        length = math.hypot(wx, wy)
        alpha = math.atan2(wy, wx)
        # e(α) = w / l; cos γ, sin γ of γ = α − θ_k by the angle-difference identities
        ca, sa = (wx / length, wy / length) if length > 0.0 else (1.0, 0.0)
        # ẇ = ṗ_k + r ω_k e⊥(θ_k) − ṗ_i ;  l̇ = ẇ·e(α) ;  α̇ = ẇ·e⊥(α) / l
        wdx = follower.vx - r * follower.omega * sk - leader.vx
        wdy = follower.vy + r * follower.omega * ck - leader.vy
        self.l = length
        self.alpha = alpha
        self.cos_alpha, self.sin_alpha = ca, sa
        self.psi = wrap_angle(alpha - leader.theta)
        self.gamma = alpha - follower.theta
        self.cos_gamma = ca * ck + sa * sk
        self.sin_gamma = sa * ck - ca * sk
        self.l_dot = wdx * ca + wdy * sa
        self.alpha_dot = (-wdx * sa + wdy * ca) / length if length > 0.0 else 0.0
        self.psi_dot = self.alpha_dot - leader.omega
        self.leader = leader
        self.follower = follower
        self.r = r

    def decoupling(self):
        """Return G as ((g11, g12), (g21, g22))."""
        cg, sg = self.cos_gamma, self.sin_gamma
        r, length = self.r, self.l
        return ((cg, r * sg), (-sg / length, r * cg / length))

    def apply_inverse(self, v1, v2):
        """Return u = G⁻¹ v for the virtual input v = (v1, v2) (the ÿ command)."""
        cg, sg, length = self.cos_gamma, self.sin_gamma, self.l
        return (cg * v1 - length * sg * v2, (sg * v1 + length * cg * v2) / self.r)

    def apply_decoupling(self, u1, u2):
        """Return G u, the part of ÿ the follower's nominal input produces."""
        cg, sg, r = self.cos_gamma, self.sin_gamma, self.r
        return (cg * u1 + r * sg * u2, (-sg * u1 + r * cg * u2) / self.l)

    def leader_matrix(self):
        """Return L̃ as ((−cos ψ, 0), (sin ψ / l, −1))."""
        return ((-math.cos(self.psi), 0.0), (math.sin(self.psi) / self.l, -1.0))

    def velocity_products(self):
        """Return F = (F1, F2), the velocity-product term of ÿ (with slip, doc/derivation.md §4).

        With c_n = ω_n J ṗ_n and δc = c_k − c_i:
        F1 = l α̇² + δc·e(α) − r ω_k² cos γ,
        F2 = (δc·e⊥(α) + r ω_k² sin γ − 2 l̇ α̇) / l.
        """
        lead, fol, r = self.leader, self.follower, self.r
        dcx = -fol.omega * fol.vy + lead.omega * lead.vy
        dcy = fol.omega * fol.vx - lead.omega * lead.vx
        ca, sa = self.cos_alpha, self.sin_alpha
        wk2 = fol.omega * fol.omega
        ad = self.alpha_dot
        f1 = self.l * ad * ad + dcx * ca + dcy * sa - r * wk2 * self.cos_gamma
        f2 = (-dcx * sa + dcy * ca + r * wk2 * self.sin_gamma
              - 2.0 * self.l_dot * ad) / self.l
        return f1, f2

    def disturbance_term(self, pi_leader, pi_follower):
        """Return P = (P1, P2) for the disturbances π = (π_x, π_y, π_θ) (doc/derivation.md §4).

        P1 = (π_k,xy − π_i,xy)·e(α) + r π_kθ sin γ,
        P2 = ((π_k,xy − π_i,xy)·e⊥(α) + r π_kθ cos γ) / l − π_iθ.
        """
        dx = pi_follower[0] - pi_leader[0]
        dy = pi_follower[1] - pi_leader[1]
        ca, sa = self.cos_alpha, self.sin_alpha
        r = self.r
        p1 = dx * ca + dy * sa + r * pi_follower[2] * self.sin_gamma
        p2 = (-dx * sa + dy * ca + r * pi_follower[2] * self.cos_gamma) / self.l \
            - pi_leader[2]
        return p1, p2

    def output_acceleration(self, u_follower, u_leader, pi_leader, pi_follower):
        """Return ÿ = G ũ_k + L̃ ũ_i + F + P for effective inputs ũ (the model's closed form)."""
        g1, g2 = self.apply_decoupling(*u_follower)
        (l11, _), (l21, l22) = self.leader_matrix()
        f1, f2 = self.velocity_products()
        p1, p2 = self.disturbance_term(pi_leader, pi_follower)
        return (g1 + l11 * u_leader[0] + f1 + p1,
                g2 + l21 * u_leader[0] + l22 * u_leader[1] + f2 + p2)


def place_follower(leader_x: float, leader_y: float, leader_theta: float, l: float,
                   psi: float, theta: float, r: float) -> Tuple[float, float]:
    """Return the follower centre (x, y) that puts its reference point at (l, ψ) from the leader.

    p̄_k = p_i + l e(ψ + θ_i),  p_k = p̄_k − r e(θ_k), with e(a) = (cos a, sin a)
    (doc/derivation.md §2).

    Args:
        leader_x, leader_y: leader centre p_i (m).
        leader_theta: leader heading θ_i (rad).
        l: formation distance ℓ (m).
        psi: formation bearing ψ (rad), from the leader's heading.
        theta: follower heading θ_k (rad).
        r: reference-point offset r (m).

    Returns:
        The follower centre p_k = (x, y) (m).
    """
    a = psi + leader_theta
    return (leader_x + l * math.cos(a) - r * math.cos(theta),
            leader_y + l * math.sin(a) - r * math.sin(theta))
