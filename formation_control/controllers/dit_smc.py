"""Derivative-and-integral terminal sliding mode control (DIT-SMC), with and without the NDOB.

The corrected law of doc/derivation.md §5–6 (the paper's (25)/(31) have the sign of K sign(s) + η s
reversed, which diverges). Per channel K ∈ {l, ψ}, a1 = p1/q1 ∈ (1, 2), a2 = q2/p2 ∈ (0, 1):

    e0 = y − y_d (ψ continuous through ±π),   e1 = sig^{a1}(ė0) + Γ e0,
    ė_I = sig^{a2}(e1),  e_I(0) = −Λ⁻¹ e1(0),   s = e1 + Λ e_I      (so s(0) = 0),
    φ = Γ ė0 + Λ sig^{a2}(e1),  A_K = max(|ė0_K|^{a1−1}, ε),
    v = ÿ_d − F_ff − d̂ − K sign(s) − η s − k_e ‖φ‖₂ D⁻¹ A⁻¹ s / ‖s‖₁,    u = G(l, γ)⁻¹ v,

D = diag(a1). e_I is integrated with forward Euler over the step's period (the measured one
in realtime). On s ≡ 0 the error reaches zero in finite time: stage 1 (e1 → 0) lasts
t1 = |e1(0)|^{1−a2} / (λ(1 − a2)), stage 2 |e0(t1)|^{1−1/a1} / (γ^{1/a1}(1 − 1/a1))
(corrected eq. (18)).

``dit_smc_ndob`` takes d̂ from the sampled NDOB (formation_control.core.observer); ``dit_smc`` uses
d̂ = 0 and needs K above the disturbance bound.
"""

import math

from formation_control.controllers.base import FormationController, ParameterError
from formation_control.core.observer import SampledNDOB


def settling_estimate(e0: float, gamma: float, lam: float, a2: float,
                      level: float = 0.02) -> float:
    """Return the time for |e0| to reach ``level``·|e0(0)| from rest on the DIT surface.

    During stage 1, e1 follows ė1 = −λ^{a2} sig^{a2}(e1) down to zero and e0 tracks e1/γ, so
    the error reaches the level near t1 (1 − level^{1−a2}), with
    t1 = |e1(0)|^{1−a2} / (λ (1 − a2)) and e1(0) = γ e0(0) (doc/derivation.md §5; ė0(0) = 0).

    Args:
        e0: initial error e0(0) of the channel (m or rad).
        gamma: the channel's entry γ of Γ.
        lam: the channel's entry λ of Λ.
        a2: the channel's exponent a2 = q2/p2, in (0, 1).
        level: the fraction of |e0(0)| to reach.

    Returns:
        The estimated settling time (s).
    """
    e1 = abs(gamma * e0)
    t1 = e1 ** (1.0 - a2) / (lam * (1.0 - a2))
    return t1 * (1.0 - level ** (1.0 - a2))


class DitSmc(FormationController):
    """DIT-SMC without an observer (d̂ = 0); see the module docstring for the law."""

    name = 'dit_smc'
    uses_observer = False
    # name: (kind, default, minimum); defaults are the paper's §4 values.
    spec = {
        'gamma': ('pair', (4.0, 4.0), 0.0),
        'lam': ('pair', (1.0, 1.0), 0.0),
        'p1': ('odd_pair', (9, 9), None),
        'q1': ('odd_pair', (7, 7), None),
        'p2': ('odd_pair', (5, 9), None),
        'q2': ('odd_pair', (3, 7), None),
        'k_e': ('float', 20.0, 0.0),
        'epsilon': ('float', 4.0, 0.0),
        'K': ('pair', (2.0, 10.0), 0.0),    # tuned (formation_control.bench.tuning)
        'eta': ('pair', (0.2, 0.2), 0.0),
        'feedforward': ('bool', False, None),
    }

    @classmethod
    def _check_relations(cls, p):
        for ch in (0, 1):
            if not p['p1'][ch] > p['q1'][ch]:
                raise ParameterError('p1', f'must be > q1 (a1 = p1/q1 > 1), got p1={p["p1"]} '
                                           f'q1={p["q1"]}')
            if not p['p1'][ch] < 2 * p['q1'][ch]:
                raise ParameterError('p1', f'must be < 2 q1 (a1 = p1/q1 < 2), got '
                                           f'p1={p["p1"]} q1={p["q1"]}')
            if not p['p2'][ch] > p['q2'][ch]:
                raise ParameterError('p2', f'must be > q2 (a2 = q2/p2 < 1), got p2={p["p2"]} '
                                           f'q2={p["q2"]}')

    def _configure(self):
        p = self.params
        a1 = (p['p1'][0] / p['q1'][0], p['p1'][1] / p['q1'][1])
        a2 = (p['q2'][0] / p['p2'][0], p['q2'][1] / p['p2'][1])
        # the constants of one step, unpacked once (the step runs in plain floats)
        self._k = (p['gamma'] + p['lam'] + a1 + a2 + p['K'] + p['eta']
                   + (p['epsilon'], p['k_e'], p['feedforward']))

    def _reset_state(self):
        self.e_integral = None   # e_I, initialised at the first step so that s(0) = 0
        self.phi = (0.0, 0.0)
        self._ff = (0.0, 0.0)

    def restart_surface(self):
        """Re-initialise e_I at the next step (s = 0 again), e.g. after a reference change."""
        self.e_integral = None

    def _disturbance_estimate(self, fs):
        return 0.0, 0.0

    def _applied(self, fs, a, b, saturated):
        # Anti-wind-up: a clipped step restarts the surface through the current state
        # (e_I = −e1/λ at the next step, so s = 0 there, as at t = 0). Freezing e_I instead
        # (conditional integration) leaves s away from 0 after a long saturation and was
        # measured to diverge; plain integration winds up (doc/controllers.md, "Input limits").
        if saturated:
            self.e_integral = None
        else:
            self.e_integral = self._e_integral_next

    @staticmethod
    def _switching(s1, s2):
        """Return sign(s) and s / ‖s‖₁ (both 0 at s = 0), the law's discontinuous terms."""
        norm = abs(s1) + abs(s2)
        if norm == 0.0:
            return 0.0, 0.0, 0.0, 0.0
        # sign(s1), sign(s2) written out (base.sign; a call less each)
        return (s1 > 0.0) - (s1 < 0.0), (s2 > 0.0) - (s2 < 0.0), s1 / norm, s2 / norm

    def _virtual_input(self, fs, ref):
        (g1, g2, lam1, lam2, a11, a12, a21, a22, k1, k2, eta1, eta2, eps, k_e,
         feedforward) = self._k
        copysign = math.copysign
        e01 = fs.l - ref[0]
        e02 = self.bearing_error(fs.psi, ref[1])
        de1 = fs.l_dot - ref[2]
        de2 = fs.psi_dot - ref[3]
        # e1 = sig^{a1}(ė0) + Γ e0
        e11 = copysign(abs(de1) ** a11, de1) + g1 * e01
        e12 = copysign(abs(de2) ** a12, de2) + g2 * e02
        if self.e_integral is None:
            self.e_integral = (-e11 / lam1, -e12 / lam2)
        ei1, ei2 = self.e_integral
        s1 = e11 + lam1 * ei1
        s2 = e12 + lam2 * ei2
        sg1 = copysign(abs(e11) ** a21, e11)
        sg2 = copysign(abs(e12) ** a22, e12)
        # ė_I = sig^{a2}(e1), forward Euler over the step's period; committed in _applied
        dt = self.dt
        self._e_integral_next = (ei1 + dt * sg1, ei2 + dt * sg2)
        phi1 = g1 * de1 + lam1 * sg1
        phi2 = g2 * de2 + lam2 * sg2
        # A_K = max(|ė0_K|^{a1−1}, ε) (paper (26))
        big_a1 = max(abs(de1) ** (a11 - 1.0), eps)
        big_a2 = max(abs(de2) ** (a12 - 1.0), eps)
        sw1, sw2, n1, n2 = self._switching(s1, s2)
        comp = k_e * math.hypot(phi1, phi2)
        d1, d2 = self._disturbance_estimate(fs)
        if feedforward:
            f1, f2 = self._ff = fs.velocity_products()
        else:
            f1 = f2 = 0.0
        v1 = ref[4] - f1 - d1 - k1 * sw1 - eta1 * s1 - comp * n1 / (a11 * big_a1)
        v2 = ref[5] - f2 - d2 - k2 * sw2 - eta2 * s2 - comp * n2 / (a12 * big_a2)
        self.e = (e01, e02)
        self.s = (s1, s2)
        self.dhat = (d1, d2)
        self.phi = (phi1, phi2)
        return v1, v2


class DitSmcNdob(DitSmc):
    """DIT-SMC with the sampled NDOB (the seed paper's controller, corrected)."""

    name = 'dit_smc_ndob'
    uses_observer = True
    # the paper's K = 2 on both channels; NDOB gain c = 50 rad/s (doc/derivation.md §7)
    spec = dict(DitSmc.spec, K=('pair', (2.0, 2.0), 0.0), c=('pair', (50.0, 50.0), 0.0))

    def _configure(self):
        super()._configure()
        observer = getattr(self, 'observer', None)
        if observer is None or observer.c != self.params['c']:
            self.observer = SampledNDOB(self.params['c'], self.period)

    def _reset_state(self):
        super()._reset_state()
        self.observer.reset()

    def _disturbance_estimate(self, fs):
        return self.observer.estimate(fs.l_dot, fs.psi_dot, self.dt)

    def _applied(self, fs, a, b, saturated):
        DitSmc._applied(self, fs, a, b, saturated)
        # G u (fs.apply_decoupling written out: the hot path)
        cg, sg, r = fs.cos_gamma, fs.sin_gamma, fs.r
        ff1, ff2 = self._ff
        self.observer.update(cg * a + r * sg * b, (-sg * a + r * cg * b) / fs.l, ff1, ff2)


class SmoothDitSmcNdob(DitSmcNdob):
    """DIT-SMC + NDOB with its discontinuities replaced by a boundary layer of width Φ.

    Same surface, observer and terms as ``dit_smc_ndob``, but sign(s_K) → sat(s_K / Φ_K) and
    s / ‖s‖₁ → s / max(‖s‖₁, Φ₁ + Φ₂): inside the layer the law is linear in s with gain K/Φ
    (plus η), outside it is the paper's law. The command is then continuous in the state, so
    G⁻¹ no longer maps a ±K switching into ±K sin γ / r yaw accelerations (doc/derivation.md §6).
    The width is proportional to the step's period, Φ_K = layer_rate_K · T (T the nominal
    control period, or in realtime the measured time between the step's measurements), so the
    sampled loop gain T K/Φ = K/layer_rate is the same at every period (a fixed Φ tuned at
    10 ms chatters again at 20 ms, measured).

    Why a boundary layer and not super-twisting on the DIT surface: s enters ṡ through
    D J(ė0) with J = |ė0|^{a1−1}, which vanishes at ė0 = 0, so a second-order sliding law on s
    loses its input gain exactly where the error settles; the boundary layer keeps the
    surface, the finite-time reaching phase and the observer as they are. The defaults
    (layer_rate = (5, 8) s⁻¹, K = (2, 12), c = 100 rad/s) were chosen on the paper scenario
    at 10 ms: the ψ channel's layer gain K/Φ = 150 s⁻¹ keeps its steady error within 2× of
    ``dit_smc_ndob``, and a faster observer (c T_c = 1, stable with the exact sampled NDOB)
    lowers the ripple it leaves. doc/controllers.md has the measured figures.
    """

    name = 'smooth_dit_smc_ndob'
    spec = dict(DitSmcNdob.spec, K=('pair', (2.0, 12.0), 0.0), c=('pair', (100.0, 100.0), 0.0),
                layer_rate=('pair', (5.0, 8.0), 0.0))

    def _configure(self):
        super()._configure()
        self._rate = self.params['layer_rate']

    def _switching(self, s1, s2):
        # Φ_K = layer_rate_K · T with T the step's period (the measured one in realtime): at
        # the nominal width, steps 20 ms apart with 10 ms of latency (a loaded machine) make
        # the layer's sampled loop unstable (column10: |e_l| 1.6 m, offline)
        r1, r2 = self._rate
        dt = self.dt
        w1, w2 = r1 * dt, r2 * dt
        sw1 = max(-1.0, min(1.0, s1 / w1))
        sw2 = max(-1.0, min(1.0, s2 / w2))
        norm = max(abs(s1) + abs(s2), w1 + w2)
        return sw1, sw2, s1 / norm, s2 / norm
