"""Sampled-data nonlinear disturbance observer (NDOB) of doc/derivation.md §7.

The formation output obeys ÿ = G u + d_ℓ, with d_ℓ = L̃ũ_i + F + P + GΔ_k u the lumped
disturbance (leader's unknown accelerations, velocity products, both robots' disturbances and
the follower's own parameter fluctuation). Chen's NDOB with p(x) = C ẏ, sampled exactly with
period T_c and per-channel gain c (rad/s):

    a = exp(−c T_c),  K_d = (1 − a) / T_c,
    d̂_n = z_n + K_d ẏ_n,
    z_{n+1} = a z_n + (1 − a)(−K_d ẏ_n − F_ff,n − G_n u_n),      z_0 = −K_d ẏ_0 (so d̂_0 = 0).

Equivalently d̂_{n+1} = a d̂_n + (1 − a)[(ẏ_{n+1} − ẏ_n)/T_c − F_ff,n − G_n u_n]: the
estimation error has its pole exactly at a for any c T_c (the naive discretisation with
K_d = c has pole 1 − c T_c and diverges for c T_c > 2). Under a constant disturbance the error
decays as exp(−c t).

When the actual period T_n between samples n and n+1 differs from T_c (realtime under load),
the same recursion is taken with a_n = exp(−c T_n): d̂_{n+1} = a_n d̂_n + (1 − a_n)
[(ẏ_{n+1} − ẏ_n)/T_n − F_ff,n − G_n u_n], so the pole stays exp(−c T_n) and the finite
difference divides by the time that really passed; z is then re-expressed with the nominal
K_d so the nominal recursion continues from there.
"""

import math


class SampledNDOB:
    """Two-channel sampled NDOB; ``c`` = (c_l, c_ψ) in rad/s, ``period`` = T_c in s."""

    __slots__ = ('c', 'period', '_a1', '_a2', '_kd1', '_kd2', '_z1', '_z2', '_yd1', '_yd2',
                 'dhat1', 'dhat2', '_input')

    def __init__(self, c, period):
        if period <= 0.0:
            raise ValueError(f'period must be > 0, got {period}')
        self.c = (float(c[0]), float(c[1]))
        self.period = float(period)
        self._a1 = math.exp(-self.c[0] * period)
        self._a2 = math.exp(-self.c[1] * period)
        self._kd1 = (1.0 - self._a1) / period
        self._kd2 = (1.0 - self._a2) / period
        self.reset()

    def reset(self):
        """Forget the estimate; the next ``estimate`` starts again from d̂ = 0."""
        self._z1 = None
        self._z2 = None
        self._yd1 = self._yd2 = 0.0
        self.dhat1 = self.dhat2 = 0.0
        self._input = None     # (F_ff,n + G_n u_n) per channel, of the last update

    def estimate(self, yd1, yd2, dt=None):
        """Return d̂_n = z_n + K_d ẏ_n for the measured ẏ_n = (l̇, ψ̇).

        ``dt`` (s): the time since the previous sample when it is not the nominal period.
        """
        if self._z1 is None:
            self._z1 = -self._kd1 * yd1
            self._z2 = -self._kd2 * yd2
        elif dt is not None and dt != self.period and dt > 0.0 and self._input is not None:
            u1, u2 = self._input
            a1, a2 = math.exp(-self.c[0] * dt), math.exp(-self.c[1] * dt)
            d1 = a1 * self.dhat1 + (1.0 - a1) * ((yd1 - self._yd1) / dt - u1)
            d2 = a2 * self.dhat2 + (1.0 - a2) * ((yd2 - self._yd2) / dt - u2)
            self._z1 = d1 - self._kd1 * yd1
            self._z2 = d2 - self._kd2 * yd2
        self._yd1, self._yd2 = yd1, yd2
        self.dhat1 = self._z1 + self._kd1 * yd1
        self.dhat2 = self._z2 + self._kd2 * yd2
        return self.dhat1, self.dhat2

    def update(self, gu1, gu2, ff1=0.0, ff2=0.0):
        """Advance z with the applied nominal G_n u_n and the fed-forward F_ff,n."""
        a1, a2 = self._a1, self._a2
        self._input = (ff1 + gu1, ff2 + gu2)
        self._z1 = a1 * self._z1 + (1.0 - a1) * (-self._kd1 * self._yd1 - ff1 - gu1)
        self._z2 = a2 * self._z2 + (1.0 - a2) * (-self._kd2 * self._yd2 - ff2 - gu2)
