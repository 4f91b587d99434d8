"""How every source samples: the tick rule (keep a frame when its time reaches the next tick k / rate) and the
bad-frame policy (UndecodableFrames), applied in that order by a Sampler.

A 30 fps file at 10 Hz keeps every third frame; a variable-rate stream keeps the first frame at or after each
tick; a frame whose time lies before the next tick (a repeat, or a stamp that went backwards) is dropped.
Sources apply it to a frame's time before decoding it where they can, so unkept frames cost no decode.

A frame's time is only as exact as the clock that stamped it: Matroska and WebM keep milliseconds, so a
30 fps frame at 33.33 ms is stamped 33 ms, before the tick it belongs to; MPEG-TS counts 90 kHz; a ROS
stamp made from float epoch seconds is true to about a microsecond. So a frame within one unit of its
source's clock before a tick counts as on it (the tick rounded down to that clock), whatever the clock.
A live frame is stamped when it arrives, and a ROS frame by its camera's driver, give or take a millisecond of
scheduling (CameraTicks), so there the unit is a share of the camera's own frame interval.
"""

from __future__ import annotations

import math
import statistics
import sys
from collections import deque
from typing import TYPE_CHECKING, Callable, Protocol

from ..base.errors import CookstateError, UndecodableImage
from ..base.limits import MAX_RATE_HZ

if TYPE_CHECKING:
    import numpy as np

DEFAULT_RATE_HZ = 10.0
# Clocks of video containers, coarsest first: a file's resolution is the coarsest one that every frame time
# read so far lies on (Matroska/WebM/FLV milliseconds, MPEG-TS 90 kHz, then µs and ns).
CONTAINER_CLOCKS_S = (1e-3, 1 / 90_000, 1e-6, 1e-9)
# Header stamps are integer ns, but are often made from float epoch seconds (rospy.Time.from_sec,
# CAP_PROP_POS_MSEC), whose ulp at today's epoch is 0.24 µs: they are true to a microsecond.
ROS_STAMP_RESOLUTION_S = 1e-6
MONOTONIC_RESOLUTION_S = 1e-9  # live frames, stamped with time.monotonic() when grabbed
_ON_CLOCK = 1e-3  # a time within this fraction of a unit of a clock's tick lies on it (float seconds' rounding)
# A camera's frame up to this share of its frame interval before a tick is on it (CameraTicks): far from the
# offsets at which common rates put ticks between frames (halves: 25 fps at 10 Hz; fifths: 24 fps at 10 Hz),
# and 10 ms of jitter at 30 fps.
ON_TICK_SHARE_OF_FRAME = 0.3
MOMENTS_KEPT = 16  # the camera's frame interval: the median of the intervals between its last 16 frames


UNDECODABLE_IN_A_ROW = 30  # frames in a row that cannot be decoded end the source with an error (~1 s at 30 fps)


def _warn_on_stderr(message: str) -> None:
    print(f"cookstate: warning: {message}", file=sys.stderr, flush=True)


class UndecodableFrames:
    """The one policy for a frame that cannot be decoded (a corrupt JPEG, a short raw image, a message that
    does not deserialize), for every source: it is skipped, leaving its tick to the next frame; counted
    (`count`, run.json's `undecodable`); warned about once. UNDECODABLE_IN_A_ROW of them in a row (a topic
    or stream of garbage) end the source with an error naming it, rather than a silent wait."""

    def __init__(self, source: str, warn: Callable[[str], None] = _warn_on_stderr, problem: str = "be decoded"):
        self.source = source  # named in the warning and the error: "bag X, topic Y", "live source URL"
        self._warn = warn
        self.problem = problem  # what the skipped frames cannot: "be decoded", "be scored"
        self.count = 0
        self.in_a_row = 0

    def skip(self, frame: str, reason: str) -> None:
        """Counts frame `frame` (its number or stamp) as skipped; raises once too many came in a row."""
        self.count += 1
        self.in_a_row += 1
        if self.count == 1:
            self._warn(f"{self.source}: frame {frame} cannot {self.problem}; skipped, as such frames are ({reason})")
        if self.in_a_row >= UNDECODABLE_IN_A_ROW:
            raise CookstateError(
                f"{self.source}: its last {self.in_a_row} frames in a row could not {self.problem} (the last: {reason})"
            )

    def decoded(self) -> None:
        self.in_a_row = 0


def check_rate(rate_hz, what: str = "--rate") -> float:
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float)) or not 0 < rate_hz <= MAX_RATE_HZ:
        raise CookstateError(f"{what} must be a number of Hz > 0 and ≤ {MAX_RATE_HZ:g}, got {rate_hz!r}")
    return float(rate_hz)


class TickRule:
    """The tick rule for frame times from a clock of `resolution_s` seconds; None: the clock is learnt from
    the times themselves (a video file's container clock: CONTAINER_CLOCKS_S), from the first frames on."""

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ, resolution_s: float | None = None):
        self.rate_hz = check_rate(rate_hz)
        self._clocks = CONTAINER_CLOCKS_S if resolution_s is None else (resolution_s,)
        self.resolution_s = self._clocks[0]
        self._next_tick = 0

    def _learn_clock(self, t: float) -> None:
        """Moves to a finer clock where `t` is not on the present one (a file's time that says so)."""
        while self.resolution_s != self._clocks[-1]:
            units = t / self.resolution_s
            if abs(units - round(units)) <= _ON_CLOCK:
                return
            self.resolution_s = self._clocks[self._clocks.index(self.resolution_s) + 1]

    def _reach(self, t: float) -> float:
        """The latest instant a frame stamped `t` may have been taken at, in ticks (a hair over, so a stamp
        exactly one unit before a tick counts as on it despite float rounding)."""
        self._learn_clock(t)
        return (t + self.resolution_s * (1 + _ON_CLOCK)) * self.rate_hz

    def due(self, t: float) -> bool:
        """Whether keep(t) would keep a frame at `t`, without taking the tick (a frame may yet fail to decode)."""
        return self._reach(t) >= self._next_tick

    def keep(self, t: float) -> bool:
        """True when a frame at `t` seconds is to be scored (and then waits for the following tick)."""
        reach = self._reach(t)
        if reach < self._next_tick:
            return False
        self._next_tick = math.floor(reach) + 1  # every tick the frame may lie on or after is taken
        return True

    def reset(self) -> None:
        self._next_tick = 0


class CameraTicks(TickRule):
    """The tick rule for frames stamped by a camera or by the machine as they came (a live source's arrival on
    time.monotonic(), a ROS header stamp from a camera driver): true to `resolution_s`, but jittered by a
    millisecond or two of scheduling.

    t = 0 is a frame, so where the camera's rate is a multiple of the sampling rate (30 fps at 10 or 15 Hz)
    every tick falls on a frame, and the jitter would decide between that frame and the next: steps of 67,
    100 and 133 ms at 10 Hz. So a frame up to ON_TICK_SHARE_OF_FRAME of the camera's frame interval (learnt
    from the frames' moments: `saw`) before a tick counts as on it; never more than that share of a tick,
    for a camera slower than the rate.
    """

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ, resolution_s: float = MONOTONIC_RESOLUTION_S):
        super().__init__(rate_hz, resolution_s)
        self._finest = resolution_s
        self._moments: deque[float] = deque(maxlen=MOMENTS_KEPT)

    def saw(self, moment: float) -> None:
        """Every frame the source delivers, kept or not, at its moment (seconds on the frames' own clock)."""
        self._moments.append(moment)
        if len(self._moments) < 2:
            return
        moments = list(self._moments)
        interval = statistics.median(later - earlier for earlier, later in zip(moments, moments[1:]))
        self.resolution_s = max(self._finest, ON_TICK_SHARE_OF_FRAME * min(interval, 1 / self.rate_hz))

    def _learn_clock(self, t: float) -> None:
        """The unit comes from the frames' intervals (`saw`), not from their times."""

    def reset(self) -> None:
        """The clock starts again (a recording played again): so does what it learnt of the camera."""
        super().reset()
        self._moments.clear()
        self.resolution_s = self._finest


class StampClock:
    """Header stamps (integer ns) -> t in seconds since the first frame, sampled by the tick rule.

    The first frame picks the clock: its header stamp, or, where that is zero, the time the frame was received
    (recorded by the bag, or its arrival at the node). A later frame whose stamp is zero on a stamped topic is
    dropped and counted. A frame stamped before the last kept one is dropped by the tick rule; where
    `restart_after_s` is given, a jump back by more than that restarts the clock (a recording played again,
    sim time reset) instead of dropping every frame from then on. Integers are subtracted before anything
    becomes a float, so epoch-sized stamps lose nothing.
    """

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ, restart_after_s: float | None = None):
        self.rate_hz = check_rate(rate_hz)
        self.restart_after_ns = None if restart_after_s is None else int(restart_after_s * 1e9)
        self.first_ns: int | None = None
        self.clock: str | None = None  # "header.stamp" or "receive time"
        self.zero_stamps = 0  # dropped: zero stamps on a stamped topic
        self.backwards = 0  # dropped: stamped before the last kept frame
        self.restarts = 0
        self._ticks = CameraTicks(rate_hz, ROS_STAMP_RESOLUTION_S)
        self._last_kept_ns: int | None = None
        self._timed: int | None = None  # the moment (ns) of the frame timed last

    def time_of(self, stamp_ns: int, received_ns: int) -> float | None:
        """t of this frame in seconds since the first (not rounded), or None where it is dropped (and counted);
        `due` and `keep` then apply the tick rule to it."""
        if self.clock is None:
            self.clock = "header.stamp" if stamp_ns != 0 else "receive time"
        if self.clock == "receive time":
            moment = int(received_ns)
        elif stamp_ns == 0:
            self.zero_stamps += 1
            return None
        else:
            moment = int(stamp_ns)
        if self.first_ns is None:
            self.first_ns = moment
        elif self._last_kept_ns is not None and moment < self._last_kept_ns:
            if self.restart_after_ns is not None and self._last_kept_ns - moment > self.restart_after_ns:
                self.restarts += 1
                self.first_ns, self._last_kept_ns = moment, None
                self._ticks.reset()
            else:
                self.backwards += 1
                return None
        self._timed = moment
        t = (moment - self.first_ns) / 1e9
        self._ticks.saw(t)
        return t

    def due(self, t: float) -> bool:
        return self._ticks.due(t)

    def keep(self, t: float) -> None:
        """Takes the tick of the frame timed last (`time_of`): it is to be scored."""
        if self._timed is None:
            raise CookstateError("StampClock.keep() before a frame was timed")
        self._last_kept_ns = self._timed
        self._ticks.keep(t)

    def offer(self, stamp_ns: int, received_ns: int) -> float | None:
        """t (rounded to the microsecond) when this frame is to be scored, its tick taken at once (the
        Monitor's frames are decoded later, on another thread); else None."""
        t = self.time_of(stamp_ns, received_ns)
        if t is None or not self.due(t):
            return None
        self.keep(t)
        return round(t, 6)


PACE_PERIOD_S = 5.0  # the scored rate is measured over this many seconds of frame times
BEHIND_SHARE = 0.8  # scored below this share of the rate over a period: behind (jitter stays above it)


class PaceMeter:
    """The rate at which ticks were scored over the last PACE_PERIOD_S seconds of frame times, and what it
    means for an SMA of `window` samples: a slow PC scores fewer ticks than the rate asks for, so the window
    spans more time and events come late. The SMA stays "the last `window` samples"; this says what they span.
    Not thread-safe: its owner locks (the Monitor) or feeds it from one thread (a live run)."""

    def __init__(self, rate_hz: float, window: int):
        self.rate_hz, self.window = rate_hz, window
        self._ticks: deque[float] = deque()
        self._scored: deque[float] = deque()

    def clear(self) -> None:
        self._ticks.clear()
        self._scored.clear()

    def ticked(self, t: float) -> None:
        """A tick taken by a frame at t (scored or not). Ticks come in order of t, so a t before the last
        one is a clock that restarted (a bag played again, sim time reset): what came before is forgotten."""
        if self._ticks and t < self._ticks[-1]:
            self.clear()
        self._remember(self._ticks, t)

    def scored(self, t: float) -> None:
        """A tick at t scored; one taken before a restart (later than the last tick) is not counted."""
        if self._ticks and t > self._ticks[-1]:
            return
        self._remember(self._scored, t)

    @staticmethod
    def _remember(times: deque[float], t: float) -> None:
        times.append(t)
        while times and times[0] < t - 2 * PACE_PERIOD_S:
            times.popleft()

    def record(self) -> dict:
        """{"rate_hz", "scored_hz", "ticks_hz", "window", "window_spans_s", "behind"}; scored_hz is None until
        a full period of frame times has come."""
        ticks, scored = list(self._ticks), list(self._scored)
        record = {"rate_hz": self.rate_hz, "scored_hz": None, "ticks_hz": None, "window": self.window}
        record |= {"window_spans_s": float(f"{self.window / self.rate_hz:.4g}"), "behind": False}
        if not ticks or ticks[-1] < PACE_PERIOD_S - 0.5 / self.rate_hz:
            return record
        since = ticks[-1] - PACE_PERIOD_S
        scored_hz = sum(t > since for t in scored) / PACE_PERIOD_S
        record["scored_hz"] = round(scored_hz, 3)
        record["ticks_hz"] = round(sum(t > since for t in ticks) / PACE_PERIOD_S, 3)
        record["window_spans_s"] = float(f"{self.window / scored_hz:.4g}") if scored_hz > 0 else None
        record["behind"] = scored_hz < BEHIND_SHARE * self.rate_hz
        return record


def falling_behind(pace: dict, windows: str = "") -> str:
    """The falling-behind warning of a pace record that is behind (`windows`: what each recogniser's spans)."""
    rate, scored, window = pace["rate_hz"], pace["scored_hz"], pace["window"]
    spans = "for ever" if not scored else f"{window / scored:.3g} s"
    return (
        f"falling behind: scored {scored:.3g} Hz of {rate:g} Hz over the last {PACE_PERIOD_S:g} s of frames; the SMA "
        f"of {window} samples spans {spans}, not {window / rate:.3g} s{windows}: events come late"
    )


class Ticks(Protocol):
    """A tick rule: TickRule on a source's own times, StampClock on header stamps."""

    def due(self, t: float) -> bool: ...

    def keep(self, t: float) -> object: ...


class Sampler:
    """How every source picks and decodes its frames, in this order: the tick rule on a frame's time, before
    the frame is decoded (unkept frames cost no decode); then the bad-frame policy on the decode; the tick is
    taken only by a frame that decoded, so a bad frame leaves its tick to the next one."""

    def __init__(self, ticks: Ticks, undecodable: UndecodableFrames):
        self.ticks = ticks
        self.undecodable = undecodable

    def sample(self, t: float, frame: str, decode: Callable[[], np.ndarray]) -> np.ndarray | None:
        """The image of frame `frame` (its number, for messages) at `t` when it is on a tick and decodes;
        None otherwise. `decode` raises UndecodableImage for a frame that is not an image."""
        if not self.ticks.due(t):
            return None
        try:
            image = decode()
        except UndecodableImage as exc:
            self.undecodable.skip(frame, str(exc))
            return None
        self.undecodable.decoded()
        self.ticks.keep(t)
        return image
