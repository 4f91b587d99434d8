"""What a long-running watcher keeps between frames: armed or paused, t since arming, SMAs, detections.

The ROS node is a thin adapter over this (no ROS here): it offers each message's stamp, feeds the frames
the tick rule keeps, and can be re-armed, paused, re-aimed and reconfigured between a robot's actions.

monitor = Monitor(model, recognizers, regions, prompts, rate_hz=10, window=10)
ticket = monitor.offer(stamp_ns, received_ns, decode)  # None: not a tick, paused, or it did not decode
if ticket is not None:
    sample = monitor.feed(ticket, ticket.image)  # None when re-armed or paused since the offer

Control calls (arm, pause, reaim, configure) come from other threads and never wait for an encode: the lock
is held for a few lines, never through the encode or a session build. Frames are fed from one thread. Every
tick is scored or counted as dropped, with why (`stats`).

Frames are offered here rather than asked for, so the Monitor is no FrameSource, but it samples as every
source does, through sampling.Sampler: the tick rule on header stamps (sampling.StampClock, as bags), then the
decode, and the tick is taken only by a frame that decoded (a bad frame leaves its tick to the next one, and
the bad-frame policy, sampling.UndecodableFrames, counts it). The kept frame then waits for the frame thread,
and a newer one may replace it (counted as dropped).

It also measures the pace (`pace`): the rate at which ticks were scored over the last PACE_PERIOD_S seconds
of stamps. The SMA stays the paper's "last `window` samples" whatever the rate; where the node scores
fewer ticks than the rate asks for, the window then spans more time and events come late, which `pace` says.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..base.errors import CookstateError
from ..frames.ticks import DEFAULT_RATE_HZ, PaceMeter, Sampler, StampClock, UndecodableFrames, check_rate
from ..method.recognizer import Event, Recognizer, Watcher
from ..method.timeseries import DEFAULT_WINDOW, check_window
from ..towers.framepath import FrameScores
from ..towers.preprocess import Region
from ..towers.prompts import PromptPair
from ..view.debugview import Drawing, DrawingHistory

RESTART_AFTER_S = 1.0  # stamps that jump back further than this restart t (a recording played again)


@dataclass(frozen=True, eq=False)
class Ticket:
    """A frame the tick rule kept: valid only within the arming (generation) it was offered in. `image`: the
    decoded frame, where the offer decoded it (offer's `decode`)."""

    generation: int
    t: float
    stamp_ns: int
    image: np.ndarray | None = None


@dataclass
class Sample:
    t: float
    stamp_ns: int
    scores: FrameScores
    sma: np.ndarray  # [region, prompt], trailing mean over `window` samples since arming
    drawing: Drawing  # what draw_overlay shows of it, taken when it was scored (a ~start may clear the SMAs since)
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
        undecodable: UndecodableFrames | None = None,
    ):
        self.model = model
        # the bad-frame policy for its frames: the node's names the topic and logs through rospy
        self._undecodable = undecodable or UndecodableFrames("offered frames")
        self.rate_hz = check_rate(rate_hz)
        self.window = check_window(window)
        self._lock = threading.Lock()  # frames arrive on one thread, control calls on others
        self._generation = 0
        self._frame_size: tuple[int, int] | None = None
        self._reset_due = False  # armed since the last frame: the frame thread clears the watcher first
        self._history = DrawingHistory(self.rate_hz)  # the debug view's curves; the frame thread's alone
        # every tick is scored or dropped, with why
        self._ticks = self._scored = 0
        self._dropped: dict[str, int] = {}
        self.regions_encoded: list[str] = []  # at the last frame scored (before any: all the regions)
        self._pace = PaceMeter(self.rate_hz, self.window)  # the ticks taken and scored since arming
        self.configure(recognizers, regions, prompts)

    # -- control -----------------------------------------------------------------------------------
    def configure(
        self, recognizers: Sequence[Recognizer], regions: Sequence[Region], prompts: Sequence[str | PromptPair] = ()
    ) -> None:
        """Replace what is watched, and arm; on any error the previous configuration stays. Boxes are checked
        for their shape here, and against each frame as it comes (regions for a camera that has not sent a
        frame yet can be set up ahead of it; a frame a box does not fit is not scored: RegionOutsideFrame)."""
        watcher = Watcher(self.model, recognizers, regions, prompts, self.window)  # checks names, prompts, models
        for region in watcher.regions:
            region.check_inside(region.x + region.w, region.y + region.h)  # shape only: the frames judge the rest
        self.model.pace(self.rate_hz, len(watcher.regions))  # frames come at most once a tick (may build a session)
        with self._lock:
            self.watcher = watcher
            self.regions_encoded = [r.name for r in watcher.regions]  # until a frame says otherwise
            self._arm()

    def arm(self) -> None:
        """Clear SMAs and detections; t starts again at the next frame."""
        with self._lock:
            self._arm()

    def pause(self) -> None:
        with self._lock:
            self.armed = False
            self._generation += 1  # a frame offered before the pause is not scored after it

    def reaim(self, name: str, box: Region) -> None:
        """Move region `name` to a new box (SMAs go on); a box outside the last frame is refused, the old kept."""
        with self._lock:
            watcher = self.watcher
            names = [r.name for r in watcher.regions]
            if name not in names:
                raise CookstateError(f"there is no region {name!r} to re-aim; regions: {', '.join(names)}")
            moved = Region(name, box.x, box.y, box.w, box.h)
            width, height = self._frame_size or (moved.x + moved.w, moved.y + moved.h)  # shape checks only
            moved.check_inside(width, height)
            regions = list(watcher.regions)
            regions[names.index(name)] = moved
            watcher.regions = regions  # a new list: an encode under way crops the boxes it started with
            for recognizer in watcher.recognizers:
                if recognizer.region == name:
                    recognizer.box = moved.box

    def _arm(self) -> None:
        self._reset_due = True  # not watcher.reset() here: the frame thread may be scoring with it
        self.clock = StampClock(self.rate_hz, restart_after_s=RESTART_AFTER_S)
        self._generation += 1
        self.armed = True
        self._pace.clear()

    def drop(self, why: str) -> None:
        """Counts a tick that was not scored (the node: overwritten by a newer frame, undecodable, failed)."""
        with self._lock:
            self._drop_unlocked(why)

    # -- frames ------------------------------------------------------------------------------------
    def offer(self, stamp_ns: int, received_ns: int, decode: Callable[[], np.ndarray] | None = None) -> Ticket | None:
        """A ticket when this frame is to be scored; else None. With `decode` (which raises UndecodableImage
        for a frame that is not an image), as sampling.Sampler does for every source: the tick rule on the
        stamp before any decode, then the decode, and only a frame that decoded takes the tick; its image
        rides on the ticket. Without it (a frame decoded already) the tick is taken at once. A decode that
        raises another CookstateError (an encoding it cannot read) propagates, its tick not taken."""
        with self._lock:
            if not self.armed:
                return None
            clock, generation = self.clock, self._generation
        # the clock is replaced, never changed, by control calls; only the frame-offering thread changes it,
        # so the decode runs with no lock held (a control call does not wait for it)
        t = clock.time_of(stamp_ns, received_ns)
        image = None
        if t is None:
            return None
        if decode is None:
            if not clock.due(t):
                return None
            clock.keep(t)
        else:
            image = Sampler(clock, self._undecodable).sample(
                t, f"stamped {(stamp_ns or received_ns) / 1e9:.3f}", decode
            )
            if image is None:
                return None
        t = round(t, 6)
        with self._lock:
            self._ticks += 1
            if generation == self._generation:
                self._pace.ticked(t)
        return Ticket(generation, t, stamp_ns or received_ns, image)

    def feed(self, ticket: Ticket, frame_bgr: np.ndarray, skip_unwatched: bool = False) -> Sample | None:
        """Scores the frame; None when the monitor was re-armed, reconfigured or paused since its offer (or
        while it was scored: a control call does not wait for the encode). `skip_unwatched`: regions that no
        recogniser watches are not encoded (their scores NaN: nobody reads them), as `regions_encoded` says."""
        with self._lock:
            if ticket.generation != self._generation or not self.armed:
                self._drop_unlocked("re-armed, paused or reloaded before it was scored")
                return None
            watcher = self.watcher
            if self._reset_due:
                watcher.reset()
                self._history.clear()
                self._reset_due = False
        skip = watcher.unwatched if skip_unwatched else []
        events = watcher.feed(ticket.t, frame_bgr, skip)  # the encode, with no lock held
        self.regions_encoded = [r.name for r in watcher.regions if r.name not in skip]
        drawing = self._history.add(ticket.t, watcher)
        with self._lock:
            if ticket.generation != self._generation:
                self._drop_unlocked("re-armed, paused or reloaded while it was scored")
                return None
            self._frame_size = (frame_bgr.shape[1], frame_bgr.shape[0])
            self._scored += 1
            self._pace.scored(ticket.t)
        return Sample(ticket.t, ticket.stamp_ns, drawing.scores, drawing.sma, drawing, events)

    def _drop_unlocked(self, why: str) -> None:
        self._dropped[why] = self._dropped.get(why, 0) + 1

    @property
    def stats(self) -> dict:
        """{"ticks", "scored", "dropped": {why: count}, "undecodable", "pace"}, a copy taken under the lock (a
        service thread reads it). `undecodable`: frames skipped because they did not decode, their ticks left
        to the next frame (so not among the ticks)."""
        with self._lock:
            counts = {"ticks": self._ticks, "scored": self._scored, "dropped": dict(self._dropped)}
        return counts | {"undecodable": self._undecodable.count, "pace": self.pace()}

    def pace(self) -> dict:
        """The scored rate over the last PACE_PERIOD_S seconds of stamps since arming, and what the SMA window
        then spans (sampling.PaceMeter.record), taken under the lock."""
        with self._lock:
            return self._pace.record()

    @property
    def regions(self) -> list[Region]:
        return list(self.watcher.regions)

    @property
    def recognizers(self) -> list[Recognizer]:
        return list(self.watcher.recognizers)
