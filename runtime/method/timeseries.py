"""The paper's time-series method on plain arrays: SMA, LA slope, threshold, first crossing.

Definitions (the README states the same):
- SMA: trailing mean of the last `window` samples; before `window` samples exist, of those so far.
- LA slope: least-squares slope of P(positive) against time in seconds, over the whole series.
- Threshold: the smoothed value at the last sample whose time is <= the annotated change time.
- Detection: the time of the first sample (at or after `ignore_first` seconds, and, by default, from the
  `window`-th sample on: a full window, so the mean of a series' first few samples cannot fire) whose
  smoothed value is >= the threshold; None when there is none.
- Discrete mode (snapshot data): no smoothing, raw values are compared with the threshold.
Window means use math.fsum, which is exactly rounded, so a batch computation, the online recognizer
and an independent check agree to the last bit and ties at the threshold are decided the same way.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..base.errors import CookstateError
from ..base.limits import MAX_WINDOW

DEFAULT_WINDOW = 10

FloatSeries = Sequence[float] | np.ndarray  # a list of floats or a 1-D float array


def check_window(window: int, what: str = "window") -> int:
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or not 1 <= window <= MAX_WINDOW:
        raise CookstateError(f"{what} must be a whole number of samples from 1 to {MAX_WINDOW}, got {window!r}")
    return int(window)


def window_mean(values: Sequence[float]) -> float:
    return math.fsum(values) / len(values)


class RollingMean:
    """The online form of `sma`: one sample in, the current trailing mean out (bit-identical to sma)."""

    def __init__(self, window: int = DEFAULT_WINDOW):
        self._recent: deque[float] = deque(maxlen=check_window(window))

    def add(self, value: float) -> float:
        self._recent.append(float(value))
        return window_mean(self._recent)

    @property
    def full(self) -> bool:
        """A whole window of samples is in (the mean is no longer of fewer)."""
        return len(self._recent) == self._recent.maxlen

    def clear(self) -> None:
        self._recent.clear()


def _lowest_bit(values: np.ndarray) -> np.ndarray:
    """The value of each float's lowest set bit (inf for 0): every value is a whole multiple of it."""
    mantissa, exponent = np.frexp(np.abs(values))  # |v| = m * 2**e, m in [0.5, 1): m * 2**53 is a whole number
    whole = (mantissa * 2.0**53).astype(np.int64)
    lowest = np.ldexp((whole & -whole).astype(np.float64), exponent - 53)
    lowest[values == 0] = np.inf
    return lowest


def sma(values: FloatSeries, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """Every sample's window mean, bit for bit the fsum of RollingMean, computed in bulk: a window whose
    values are whole multiples of a quantum q with sum(|v|) < 2**52 q has every partial sum exactly
    representable, so numpy's sum is the exact sum, which fsum rounds to itself (P(positive) of float32
    scores is such a window unless a value is below ~1e-8). Any other window is summed by fsum."""
    window = check_window(window)
    floats = np.asarray([float(v) for v in values], dtype=np.float64)
    if floats.size == 0:
        return np.empty(0)
    padded = np.concatenate([np.zeros(min(window, floats.size) - 1), floats])  # zeros: the windows not yet full
    span = min(window, floats.size)
    with np.errstate(over="ignore", invalid="ignore"):  # such windows fail `exact` and go to fsum below
        sums = np.lib.stride_tricks.sliding_window_view(padded, span).sum(axis=-1)
        magnitude = np.lib.stride_tricks.sliding_window_view(np.abs(padded), span).sum(axis=-1)
        quantum = np.lib.stride_tricks.sliding_window_view(_lowest_bit(padded), span).min(axis=-1)
    counts = np.minimum(np.arange(1, floats.size + 1), window).astype(np.float64)
    means = sums / counts
    # inside the exact range, with a factor 2 to spare for magnitude's own rounding (NaN and inf fail it)
    exact = magnitude < quantum * 2.0**52
    for i in np.flatnonzero(~exact):
        means[i] = window_mean(floats[max(0, i - window + 1) : i + 1].tolist())
    return means


def smoothed(values: FloatSeries, window: int = DEFAULT_WINDOW, discrete: bool = False) -> np.ndarray:
    """What the threshold is compared with: the SMA, or the raw values in discrete mode."""
    return np.asarray(values, dtype=np.float64) if discrete else sma(values, window)


def la_slope(t: FloatSeries, values: FloatSeries) -> float:
    times = np.asarray(t, dtype=np.float64)
    p_pos = np.asarray(values, dtype=np.float64)
    if times.shape != p_pos.shape or times.ndim != 1:
        raise CookstateError("LA slope needs one time per value")
    if times.size < 2 or np.ptp(times) == 0:
        raise CookstateError("LA slope needs at least two samples at different times")
    dt = times - times.mean()
    return float(np.dot(dt, p_pos - p_pos.mean()) / np.dot(dt, dt))


def last_sample_at(t: FloatSeries, time_s: float) -> int:
    """Index of the last sample at or before time_s (-1 where every sample is later): the sample the threshold
    is read at, and the one a view of time_s shows."""
    return int(np.searchsorted(np.asarray(t, dtype=np.float64), time_s, side="right")) - 1


def threshold_at(t: FloatSeries, smoothed_values: FloatSeries, annotated: float) -> float:
    times = np.asarray(t, dtype=np.float64)
    if times.size == 0:
        raise CookstateError("cannot calibrate on an empty series")
    index = last_sample_at(times, annotated)
    if index < 0:
        raise CookstateError(
            f"annotated time {annotated} s lies before the first sample of the reference ({times[0]} s)"
        )
    # the last sample stands for one sample interval after it; a time past that is no moment of this recording
    # (it would take the last sample's value silently)
    interval = float(np.median(np.diff(times))) if times.size > 1 else 0.0
    if annotated > times[-1] + interval:
        raise CookstateError(
            f"annotated time {annotated} s lies after the end of the reference (its last sample is at {times[-1]} s)"
        )
    return float(smoothed_values[index])


def first_full_sample(window: int, discrete: bool = False, full_window: bool = True) -> int:
    """Index of the first sample that may fire: the `window`-th where a detection needs a full window."""
    return check_window(window) - 1 if full_window and not discrete else 0


def first_crossing(
    t: FloatSeries, smoothed_values: FloatSeries, threshold: float, ignore_first: float = 0.0, from_sample: int = 0
) -> float | None:
    for index, (time_s, value) in enumerate(zip(t, smoothed_values)):
        if index >= from_sample and time_s >= ignore_first and value >= threshold:
            return float(time_s)
    return None


@dataclass
class Series:
    """One (region, prompt) series: times in seconds, P(positive), and the SMA the run wrote."""

    region: str
    prompt: str
    t: np.ndarray
    p_pos: np.ndarray
    sma: np.ndarray


@dataclass
class SeriesTable:
    path: Path
    series: dict[tuple[str, str], Series] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def get(self, region: str, prompt: str) -> Series:
        try:
            return self.series[(region, prompt)]
        except KeyError:
            have = ", ".join(f"{r}/{p}" for r, p in self.series) or "nothing"
            raise CookstateError(
                f"{self.path} has no series for region {region!r} and prompt {prompt!r}; it has {have}"
            ) from None
