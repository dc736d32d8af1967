"""What the leader and follower nodes share: braking, warning throttling."""

import math
import re
import time

BRAKE_GAIN = 2.0


def brake(v, omega, gain=BRAKE_GAIN):
    """Return the braking command (a, β) = (−k v, −k ω); non-finite inputs give 0."""
    return (-gain * v if math.isfinite(v) else 0.0,
            -gain * omega if math.isfinite(omega) else 0.0)


_NUMBER = re.compile(r'[0-9][0-9.e+-]*')


def warning_key(reason):
    """Return the throttling key of a warning: its text without the numbers (one per cause)."""
    return _NUMBER.sub('#', reason)


class Throttle:
    """Let one message per key through every ``period`` wall seconds (warnings)."""

    def __init__(self, period=2.0):
        self.period = period
        self._last = {}

    def __call__(self, key):
        now = time.monotonic()
        last = self._last.get(key)
        if last is None or now - last >= self.period:
            self._last[key] = now
            return True
        return False
