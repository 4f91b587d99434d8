"""What a long-running watcher keeps between frames: armed or paused, t since arming, SMAs, detections.

The ROS node is a thin adapter over this (no ROS here): it offers each message's stamp, feeds the frames
the tick rule keeps, and can be re-armed, paused and reconfigured between a robot's actions.

monitor = Monitor(model, recognizers, regions, prompts, rate_hz=10, window=10)
t = monitor.offer(stamp_ns)                  # None: not a tick, or paused
if t is not None:
    sample = monitor.feed(t, frame_bgr)      # sample.scores, sample.sma [region, prompt], sample.events
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .errors import CookstateError
from .model import FrameScores
from .preprocess import Region
from .prompts import PromptPair, prompt_label
from .recognizer import Event, Recognizer, Watcher
from .sampling import DEFAULT_RATE_HZ, TickRule
from .series import DEFAULT_WINDOW, RollingMean, check_window


@dataclass
class Sample:
    t: float
    stamp_ns: int
    scores: FrameScores
    sma: np.ndarray  # [region, prompt], trailing mean over `window` samples since arming
    events: list[Event] = field(default_factory=list)


class Monitor:
    def __init__(
        self,
        model,
        recognizers: Sequence[Recognizer] = (),
        regions: Sequence[Region] = (),
        prompts: Sequence[str | PromptPair] = (),
        rate_hz: float = DEFAULT_RATE_HZ,
        window: int = DEFAULT_WINDOW,
    ):
        self.model = model
        self.rate_hz = TickRule(rate_hz).rate_hz
        self.window = check_window(window)
        self._lock = threading.RLock()  # frames arrive on one thread, control calls on others
        self.armed = True
        self.configure(recognizers, regions, prompts)

    # -- control -----------------------------------------------------------------------------------
    def configure(
        self, recognizers: Sequence[Recognizer], regions: Sequence[Region], prompts: Sequence[str | PromptPair] = ()
    ) -> None:
        """Replace what is watched (and re-arm); on any error the previous configuration stays."""
        watcher = Watcher(self.model, recognizers, regions, prompts)  # validates names, prompts, models
        for recognizer in watcher.recognizers:
            recognizer.reset()
        with self._lock:
            self.watcher = watcher
            self._restart()

    def arm(self) -> None:
        """Clear SMAs and detections; t starts again at the next frame."""
        with self._lock:
            for recognizer in self.watcher.recognizers:
                recognizer.reset()
            self._restart()
            self.armed = True

    def pause(self) -> None:
        with self._lock:
            self.armed = False

    def reaim(self, name: str, box: Region) -> None:
        """Move region `name` (same name, new box); SMAs go on, as the lab's node does when it re-crops."""
        with self._lock:
            names = [r.name for r in self.watcher.regions]
            if name not in names:
                raise CookstateError(f"there is no region {name!r} to re-aim; regions: {', '.join(names)}")
            self.watcher.regions[names.index(name)] = Region(name, box.x, box.y, box.w, box.h)
            for recognizer in self.watcher.recognizers:
                if recognizer.region == name:
                    recognizer.box = box.box

    def _restart(self) -> None:
        self._ticks = TickRule(self.rate_hz)
        self._first_stamp_ns: int | None = None
        labels = [prompt_label(p) for p in self.watcher.prompts]
        self._means = [[RollingMean(self.window) for _ in labels] for _ in self.watcher.regions]

    # -- frames ------------------------------------------------------------------------------------
    def offer(self, stamp_ns: int) -> float | None:
        """t in seconds since the first frame after arming, when this stamp is to be scored; else None."""
        with self._lock:
            if not self.armed:
                return None
            if self._first_stamp_ns is None:
                self._first_stamp_ns = int(stamp_ns)
            t = (int(stamp_ns) - self._first_stamp_ns) / 1e9
            return round(t, 6) if self._ticks.keep(t) else None

    def feed(self, t: float, frame_bgr: np.ndarray, stamp_ns: int = 0) -> Sample:
        with self._lock:
            watcher = self.watcher
            events = watcher.feed(t, frame_bgr)
            scores = watcher.last_scores
            sma = np.array(
                [[mean.add(float(v)) for mean, v in zip(row, values)] for row, values in zip(self._means, scores.p_pos)]
            )
            return Sample(t=t, stamp_ns=stamp_ns, scores=scores, sma=sma, events=events)

    @property
    def regions(self) -> list[Region]:
        return list(self.watcher.regions)

    @property
    def recognizers(self) -> list[Recognizer]:
        return list(self.watcher.recognizers)
