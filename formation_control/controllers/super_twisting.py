"""Super-twisting (second-order) sliding mode control: a continuous baseline.

Per channel, on the linear surface s = ė0 + c_s e0 (Levant's super-twisting algorithm):

    v = ÿ_d − F_ff − c_s ė0 − k1 |s|^{1/2} sign(s) + w,      ẇ = −k2 sign(s),     u = G⁻¹ v,

so ṡ = d − k1 |s|^{1/2} sign(s) + w: s and ṡ reach zero in finite time when the disturbance's
rate is bounded, |ḋ| < C, with k2 > C and k1 large enough (e.g. k1 = 1.5 √C, k2 = 1.1 C).
The integral w absorbs d, so the command is continuous (no switching in v); w is integrated
with forward Euler over the step's period (the measured one in realtime).
"""

import math

from formation_control.controllers.base import FormationController, sign


class SuperTwisting(FormationController):
    """Super-twisting SMC without an observer."""

    name = 'super_twisting'
    uses_observer = False
    spec = {
        'c_s': ('pair', (1.0, 1.0), 0.0),
        'k1': ('pair', (2.0, 10.0), 0.0),    # tuned (formation_control.bench.tuning)
        'k2': ('pair', (10.0, 50.0), 0.0),
        'feedforward': ('bool', False, None),
    }

    def _reset_state(self):
        self.w = (0.0, 0.0)

    def _applied(self, fs, a, b, saturated):
        # conditional integration: a clipped step does not integrate w (anti-wind-up)
        if not saturated:
            self.w = self._w_next

    def _virtual_input(self, fs, ref):
        p = self.params
        c1, c2 = p['c_s']
        e01, e02, de1, de2 = self.errors(fs, ref)
        s1 = de1 + c1 * e01
        s2 = de2 + c2 * e02
        if p['feedforward']:
            f1, f2 = fs.velocity_products()
        else:
            f1 = f2 = 0.0
        k11, k12 = p['k1']
        k21, k22 = p['k2']
        w1, w2 = self.w
        v1 = ref[4] - f1 - c1 * de1 - k11 * math.sqrt(abs(s1)) * sign(s1) + w1
        v2 = ref[5] - f2 - c2 * de2 - k12 * math.sqrt(abs(s2)) * sign(s2) + w2
        dt = self.dt
        self._w_next = (w1 - dt * k21 * sign(s1), w2 - dt * k22 * sign(s2))
        self.e = (e01, e02)
        self.s = (s1, s2)
        # −w estimates the lumped disturbance once s ≡ 0
        self.dhat = (-w1, -w2)
        return v1, v2
