"""Conventional sliding mode control on a linear surface, with and without the NDOB.

Baselines for the DIT-SMC (the paper compares with the SMC and SMC + NDOB of its ref. [18],
whose parameters it does not give; ours are tuned and reported in doc/controllers.md). Per channel:

    s = ė0 + c_s e0,     v = ÿ_d − F_ff − d̂ − c_s ė0 − K sign(s) − η s,     u = G⁻¹ v,

so that ṡ = (d − d̂) − K sign(s) − η s: s reaches zero in finite time when K > |d − d̂|, then
e0 decays as exp(−c_s t). ``smc`` uses d̂ = 0; ``smc_ndob`` the sampled NDOB.
"""

from formation_control.controllers.base import FormationController, sign
from formation_control.core.observer import SampledNDOB


class Smc(FormationController):
    """First-order SMC on s = ė0 + c_s e0 (no observer)."""

    name = 'smc'
    uses_observer = False
    spec = {
        'c_s': ('pair', (1.0, 1.0), 0.0),
        'K': ('pair', (2.0, 8.0), 0.0),      # tuned (formation_control.bench.tuning)
        'eta': ('pair', (0.2, 0.2), 0.0),
        'feedforward': ('bool', False, None),
    }

    def _disturbance_estimate(self, fs):
        return 0.0, 0.0

    def _virtual_input(self, fs, ref):
        p = self.params
        c1, c2 = p['c_s']
        e01, e02, de1, de2 = self.errors(fs, ref)
        s1 = de1 + c1 * e01
        s2 = de2 + c2 * e02
        d1, d2 = self._disturbance_estimate(fs)
        if p['feedforward']:
            f1, f2 = fs.velocity_products()
        else:
            f1 = f2 = 0.0
        self._ff = (f1, f2)
        k1, k2 = p['K']
        eta1, eta2 = p['eta']
        self.e = (e01, e02)
        self.s = (s1, s2)
        self.dhat = (d1, d2)
        return (ref[4] - f1 - d1 - c1 * de1 - k1 * sign(s1) - eta1 * s1,
                ref[5] - f2 - d2 - c2 * de2 - k2 * sign(s2) - eta2 * s2)


class SmcNdob(Smc):
    """First-order SMC with the sampled NDOB's estimate d̂."""

    name = 'smc_ndob'
    uses_observer = True
    spec = dict(Smc.spec, K=('pair', (0.5, 1.0), 0.0), c=('pair', (50.0, 50.0), 0.0))

    def _configure(self):
        observer = getattr(self, 'observer', None)
        if observer is None or observer.c != self.params['c']:
            self.observer = SampledNDOB(self.params['c'], self.period)

    def _reset_state(self):
        self.observer.reset()

    def _disturbance_estimate(self, fs):
        return self.observer.estimate(fs.l_dot, fs.psi_dot, self.dt)

    def _applied(self, fs, a, b, saturated):
        gu1, gu2 = fs.apply_decoupling(a, b)
        self.observer.update(gu1, gu2, *self._ff)
