"""The tick rule that every source samples by: keep a frame when its time reaches the next tick k / rate.

A 30 fps file at 10 Hz keeps every third frame; a variable-rate stream keeps the first frame at or after each
tick; a frame whose time lies before the next tick (a repeat, or a stamp that went backwards) is dropped.
Sources apply it to a frame's time before decoding it where they can, so unkept frames cost no decode.
"""

from __future__ import annotations

import math

from .errors import CookstateError

DEFAULT_RATE_HZ = 10.0
# A frame within a microsecond before a tick counts as on it: stamps made with float seconds (rospy.Time.from_sec,
# CAP_PROP_POS_MSEC) land a nanosecond or so either side of the tick they mean; real frames are ms apart.
_EPS = 1e-6


def check_rate(rate_hz, what: str = "--rate") -> float:
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float)) or not 0 < rate_hz < math.inf:
        raise CookstateError(f"{what} must be a positive, finite number of Hz, got {rate_hz!r}")
    return float(rate_hz)


class TickRule:
    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ):
        self.rate_hz = check_rate(rate_hz)
        self._next_tick = 0

    def keep(self, t: float) -> bool:
        """True when a frame at `t` seconds is to be scored (and then waits for the following tick)."""
        if t + _EPS < self._next_tick / self.rate_hz:
            return False
        self._next_tick = math.floor((t + _EPS) * self.rate_hz) + 1  # the same tolerance as the test above
        return True

    def reset(self) -> None:
        self._next_tick = 0
