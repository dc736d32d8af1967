"""DIT-SMC + NDOB written with small numpy arrays: an independent reference implementation.

The same law as ``dit_smc.DitSmcNdob`` (doc/derivation.md §5–7), written the way the equations
read, with 2-vectors and 2×2 matrices:

    e1 = sig^{a1}(ė0) + Γ e0,  s = e1 + Λ e_I,  φ = Γ ė0 + Λ sig^{a2}(e1),  A = max(J, ε),
    v = ÿ_d − d̂ − K sign(s) − η s − k_e ‖φ‖₂ D⁻¹ A⁻¹ s / ‖s‖₁,   u = G⁻¹ v,
    d̂ = z + K_d ẏ,  z ← a z + (1 − a)(−K_d ẏ − G u).

The tests check the float implementation against it, and ``formation-bench`` times both: the
numpy version pays for array creation on every 2-element operation.
"""

import numpy as np
from typing import Any, Dict, Sequence, Tuple, TYPE_CHECKING

if TYPE_CHECKING:
    from formation_control.core.geometry import FormationState


class NumpyDitSmcNdob:
    """Reference DIT-SMC + NDOB; ``params`` as validated by DitSmcNdob.validate."""

    def __init__(self, period: float, params: Dict[str, Any]) -> None:
        p = params
        self.period = period
        self.gamma = np.array(p['gamma'])
        self.lam = np.array(p['lam'])
        self.a1 = np.array(p['p1']) / np.array(p['q1'])
        self.a2 = np.array(p['q2']) / np.array(p['p2'])
        self.k = np.array(p['K'])
        self.eta = np.array(p['eta'])
        self.epsilon = p['epsilon']
        self.k_e = p['k_e']
        self.a_obs = np.exp(-np.array(p['c']) * period)
        self.k_d = (1.0 - self.a_obs) / period
        self.e_integral = None
        self.e_psi = None
        self.z = None
        self.s = np.zeros(2)
        self.dhat = np.zeros(2)

    def step(self, fs: 'FormationState', ref: Sequence[float]) -> Tuple[float, float]:
        """Return u = (a, β) for formation state ``fs`` and reference ``ref`` (6 values)."""
        ref = np.asarray(ref, dtype=float)
        e0 = np.array([fs.l, fs.psi]) - ref[:2]
        e0[1] = (e0[1] + np.pi) % (2.0 * np.pi) - np.pi
        if self.e_psi is not None:   # unwrapped: the nearest 2π branch to the last error
            e0[1] = self.e_psi + (e0[1] - self.e_psi + np.pi) % (2.0 * np.pi) - np.pi
        self.e_psi = e0[1]
        y_dot = np.array([fs.l_dot, fs.psi_dot])
        de0 = y_dot - ref[2:4]
        e1 = np.sign(de0) * np.abs(de0) ** self.a1 + self.gamma * e0
        if self.e_integral is None:
            self.e_integral = -e1 / self.lam
        s = e1 + self.lam * self.e_integral
        sig2 = np.sign(e1) * np.abs(e1) ** self.a2
        self.e_integral = self.e_integral + self.period * sig2
        phi = self.gamma * de0 + self.lam * sig2
        big_a = np.maximum(np.abs(de0) ** (self.a1 - 1.0), self.epsilon)
        norm1 = np.sum(np.abs(s))
        direction = s / norm1 if norm1 > 0.0 else np.zeros(2)
        if self.z is None:
            self.z = -self.k_d * y_dot
        dhat = self.z + self.k_d * y_dot
        v = (ref[4:] - dhat - self.k * np.sign(s) - self.eta * s
             - self.k_e * np.linalg.norm(phi) * direction / (self.a1 * big_a))
        g = np.array(fs.decoupling())
        u = np.linalg.solve(g, v)
        self.z = self.a_obs * self.z + (1.0 - self.a_obs) * (-self.k_d * y_dot - g @ u)
        self.s, self.dhat = s, dhat
        return float(u[0]), float(u[1])
