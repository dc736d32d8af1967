"""Formation metrics: one definition for the offline loop, the DDS runs and the bag analysis.

For one follower with errors e_l(t), e_ψ(t) (m, rad), inputs a(t), β(t) and, when it has an
observer, the estimation error e_d(t) = d_ℓ − d̂ (two channels):

* settling_time_2pct / _5pct: the last sample time at which |e_l| or |e_ψ| is outside 2 % (5 %)
  of its initial magnitude (a channel that starts at zero error is ignored); None when the
  error is outside at the end of the run (it never settles);
* rms_l, rms_psi, max_l, max_psi: RMS and max |error| over the last third of the run;
* tv_a, tv_beta: total variation Σ|u_{n+1} − u_n| per second of run (chattering);
* peak_a, peak_beta: max |input|;
* ndob_error_0: max_K |e_dK(0)|; ndob_error_rms: √mean(e_dl² + e_dψ²) over the last third
  (None without an observer).
"""

import math
from typing import Dict, Optional

import numpy as np
from numpy.typing import ArrayLike

METRIC_KEYS = ('settling_time_2pct', 'settling_time_5pct', 'rms_l', 'rms_psi', 'max_l',
               'max_psi', 'tv_a', 'tv_beta', 'peak_a', 'peak_beta', 'ndob_error_0',
               'ndob_error_rms')


def settling_time(t: ArrayLike, e_l: ArrayLike, e_psi: ArrayLike,
                  fraction: float) -> Optional[float]:
    """Return the last time |e| is outside ``fraction``·|e(0)| on either channel, or None.

    Args:
        t: sample times (s), increasing.
        e_l: distance error e_ℓ per sample (m).
        e_psi: bearing error e_ψ per sample (rad).
        fraction: band as a fraction of each channel's initial |error| (0.02 for 2 %).

    Returns:
        The time (s) of the last sample outside the band (t[0] if none is), or None when
        the last sample is outside (not settled within the run).
    """
    outside = np.zeros(len(t), dtype=bool)
    for e in (e_l, e_psi):
        band = fraction * abs(e[0])
        if band > 0.0:
            outside |= np.abs(e) > band
    if outside[-1]:
        return None
    idx = np.flatnonzero(outside)
    return float(t[idx[-1]]) if len(idx) else float(t[0])


def follower_metrics(t: ArrayLike, e_l: ArrayLike, e_psi: ArrayLike, a: ArrayLike,
                     beta: ArrayLike, ed_l: Optional[ArrayLike] = None,
                     ed_psi: Optional[ArrayLike] = None) -> Dict[str, Optional[float]]:
    """Return the metric dict (METRIC_KEYS) of one follower's time series.

    RMS and max errors are over the last third of the run; total variation TV(u) =
    Σ|u_{n+1} − u_n| / (t_end − t_0).

    Args:
        t: sample times (s).
        e_l, e_psi: formation errors e_ℓ (m) and e_ψ (rad) per sample.
        a, beta: commands a (m/s²) and β (rad/s²) per sample.
        ed_l, ed_psi: NDOB estimation error d_ℓ − d̂ per channel, or None without observer.

    Returns:
        {key: value}: settling times (s), rms/max of e_ℓ (m) and e_ψ (rad), tv_a (m/s³),
        tv_beta (rad/s³), peak_a (m/s²), peak_beta (rad/s²), NDOB error at t_0 and its rms
        (None without observer).
    """
    t = np.asarray(t, dtype=float)
    e_l, e_psi = np.asarray(e_l, dtype=float), np.asarray(e_psi, dtype=float)
    a, beta = np.asarray(a, dtype=float), np.asarray(beta, dtype=float)
    span = float(t[-1] - t[0])
    tail = t >= t[0] + 2.0 * span / 3.0
    out = {
        'settling_time_2pct': settling_time(t, e_l, e_psi, 0.02),
        'settling_time_5pct': settling_time(t, e_l, e_psi, 0.05),
        'rms_l': float(np.sqrt(np.mean(e_l[tail] ** 2))),
        'rms_psi': float(np.sqrt(np.mean(e_psi[tail] ** 2))),
        'max_l': float(np.max(np.abs(e_l[tail]))),
        'max_psi': float(np.max(np.abs(e_psi[tail]))),
        'tv_a': float(np.sum(np.abs(np.diff(a))) / span) if span > 0 else 0.0,
        'tv_beta': float(np.sum(np.abs(np.diff(beta))) / span) if span > 0 else 0.0,
        'peak_a': float(np.max(np.abs(a))),
        'peak_beta': float(np.max(np.abs(beta))),
        'ndob_error_0': None,
        'ndob_error_rms': None,
    }
    if ed_l is not None:
        ed_l, ed_psi = np.asarray(ed_l, dtype=float), np.asarray(ed_psi, dtype=float)
        out['ndob_error_0'] = float(max(abs(ed_l[0]), abs(ed_psi[0])))
        out['ndob_error_rms'] = float(np.sqrt(np.mean(ed_l[tail] ** 2 + ed_psi[tail] ** 2)))
    return out


def format_metric(value: Optional[float], scale: float = 1.0, none: str = '—') -> str:
    """Format a metric for a table: 3 significant digits in plain notation, ``none`` for None.

    Beyond 10⁶ (a diverged run) it is written as 1.23e+256, not in 257 digits.

    Args:
        value: the metric, or None.
        scale: factor applied first (e.g. 1000 for m -> mm).
        none: the text for None.
    """
    if value is None:
        return none
    v = value * scale
    if math.isnan(v):
        return 'nan'
    if v == 0:
        return '0'
    if math.isinf(v):
        return 'inf' if v > 0 else '-inf'
    if abs(v) >= 1e6:       # a diverged run: not a 170-digit cell
        return f'{v:.2e}'
    if abs(v) >= 1000:
        return f'{v:.0f}'
    if abs(v) < 1e-3:
        return f'{v:.2e}'
    digits = max(0, 2 - int(math.floor(math.log10(abs(v)))))
    return f'{v:.{digits}f}'
