"""The one interface of every frame source: a video file, a camera or stream, a bag, or a robot program's own frames.

    with open_source("pot.mp4") as source:             # sources.open_source, or any FrameSource
        for sample in source.frames(until=deadline):   # SampledFrame(t, index, image), one per tick
            ...
        source.ending                                  # how the frames ended: COMPLETE, TIMED_OUT or failed(why)
        source.stats()                                 # what run.json counts: undecodable, dropped, first_sample_at

The run loop (run.record_series, and so `detect`) reads a source through this interface only. cookstate's
sources pick and decode their frames with a sampling.Sampler (the tick rule, then the bad-frame policy); the
ROS node, which is offered frames rather than asking for them, applies the same rule and policy through its
Monitor. bags.py needs only this module, not sources.py; sources.py (VideoSource, and open_source, which
picks a VideoSource or a BagSource) imports both.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Iterator, TypeVar

import numpy as np

Source = TypeVar("Source", bound="FrameSource")


@dataclass
class SampledFrame:
    t: float  # seconds since the start of the video (file), the first message (bag) or the first sample (live)
    index: int  # frame number in the source
    image: np.ndarray  # BGR uint8, height x width x 3


@dataclass(frozen=True)
class Ending:
    """How a source's frames ended, once `frames()` has run out: the run's status, and for "error" why."""

    status: str  # "complete", "timeout" or "error"
    error: str | None = None  # the run adds where the samples read so far are kept


COMPLETE = Ending("complete")  # every frame there was (a file's, a bag's, a list's)
TIMED_OUT = Ending("timeout")  # a source that waits for frames was still waiting at the deadline


def failed(why: str) -> Ending:
    """The frames stopped before their end without an exception: a truncated file, a stream that closed."""
    return Ending("error", why)


class FrameSource(ABC):
    """Frames sampled at `rate_hz`, one per tick, each at its time t in seconds. A subclass sets `name`,
    `rate_hz`, `width` and `height` and implements `frames`; the rest has defaults that suit a finite
    sequence of frames made by the program itself (not paced, complete once run out, nothing to count)."""

    name: str  # what messages and run.json call it: a path, a URL, a camera
    rate_hz: float
    width: int
    height: int
    # Frames come at the source's own pace (a camera): the model is paced to the ticks and a sample that
    # takes longer than a tick is reported to it; a paced source waits for frames up to `until`.
    paced: bool = False
    # time.monotonic() from which a run's --timeout counts, where the open was part of waiting for frames
    # (a live source); None: from the start of the run
    timeout_counts_from: float | None = None
    ending: Ending = COMPLETE  # read once frames() has run out

    @abstractmethod
    def frames(self, until: float | None = None) -> Iterator[SampledFrame]:
        """The sampled frames, in order of t. A source that waits for frames stops waiting at `until` (a
        time.monotonic() deadline) with `ending` TIMED_OUT; one that never waits may ignore it."""

    def __iter__(self) -> Iterator[SampledFrame]:
        return self.frames()

    def describe(self) -> dict:
        """What run.json records about the source before its first frame."""
        return {"video": self.name, "live": self.paced}

    def stats(self) -> dict:
        """What run.json records about the frames read, once read: counts of frames skipped, and why."""
        return {}

    def expected_samples(self) -> int | None:
        """How many samples frames() will give, where known beforehand (a progress bar's total)."""
        return None

    def close(self) -> None:
        """Releases what the source holds; safe to call twice."""

    def __enter__(self: Source) -> Source:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
