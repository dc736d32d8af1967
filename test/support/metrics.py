"""Comparison of run metrics with the offline loop's."""

from formation_control.core.metrics import METRIC_KEYS


def assert_metrics_equal(got, want, tol=1e-9):
    """Every metric of every follower within ``tol`` (None only where the offline is None)."""
    worst = 0.0
    assert set(got) == set(want)
    for f, ref in want.items():
        for key in METRIC_KEYS:
            a, b = got[f][key], ref[key]
            if b is None:
                assert a is None, (f, key, a)
                continue
            assert a is not None, (f, key)
            worst = max(worst, abs(a - b))
            assert abs(a - b) <= tol, f'{f}.{key}: {a!r} vs offline {b!r}'
    return worst
