"""Where frames come from: image files, video files sampled by timestamp, live cameras and streams."""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from .errors import CookstateError
from .sampling import DEFAULT_RATE_HZ, TickRule


def read_image(path: str | Path) -> np.ndarray:
    """BGR uint8 image; a clear error naming the file when it cannot be read."""
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise CookstateError(f"cannot read image {path}: {exc.strerror or exc}") from None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise CookstateError(f"cannot read image {path}: not an image format OpenCV can decode")
    return image


MAX_PLAUSIBLE_FPS = 1000.0  # a header above this (or ≤ 0) is not believed without frame timestamps


def _first_timestamps(path: str, count: int = 2) -> list[float]:
    """Timestamps (ms) of a video file's first frames, read by a capture of its own."""
    capture = cv2.VideoCapture(path)
    try:
        stamps = []
        while len(stamps) < count and capture.grab():
            stamps.append(capture.get(cv2.CAP_PROP_POS_MSEC))
        return stamps
    finally:
        capture.release()


@dataclass
class SampledFrame:
    t: float  # seconds since the start of the video (file) or since the source was opened (live)
    index: int  # frame number in the source
    image: np.ndarray


SILENCE_WARNING_S = 3.0  # a live source silent this long gets one warning per silent spell; it may resume
GRABBER_JOIN_S = 0.25  # close() waits this long for the grabber; a read blocked on a stalled stream ends alone


class _NewestFrame:
    """Reads a live source in its own thread and keeps only the newest frame, stamped when it was grabbed.

    A slow consumer so always gets the freshest frame rather than the oldest one in OpenCV's and the network's
    buffers (latency does not build up), and it can stop waiting at a deadline even while OpenCV blocks in a
    read of a stalled stream (OpenCV's own stream timeout is 30 s).
    """

    def __init__(self, read: Callable[[], tuple[bool, np.ndarray | None]], release: Callable[[], None], name: str):
        self._read = read
        self._release = release
        self._changed = threading.Condition()
        self._newest: tuple[int, float, np.ndarray] | None = None  # (frame number, t, image)
        self._stopping = False
        self.ended = False
        self.error: str | None = None
        self.started = time.monotonic()
        self.last_grab = self.started
        self._thread = threading.Thread(target=self._grab_forever, name=f"cookstate grabber {name}", daemon=True)
        self._thread.start()

    def _grab_forever(self) -> None:
        number = 0
        try:
            while not self._stopping:
                ok, image = self._read()
                grabbed = time.monotonic()
                if not ok or image is None:
                    break
                with self._changed:
                    self._newest = (number, grabbed - self.started, image)
                    self.last_grab = grabbed
                    self._changed.notify_all()
                number += 1
        except Exception as exc:  # handed to the consumer, which raises it as the run's error
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._release()  # in this thread: releasing a capture while another thread reads it crashes OpenCV
            with self._changed:
                self.ended = True
                self._changed.notify_all()

    def newer_than(self, seen: int, until: float | None, on_silence: Callable[[float], None]):
        """The newest frame after frame number `seen`, or None when the source ended or `until` (a
        time.monotonic() deadline) passed first."""
        warned = False
        with self._changed:
            while True:
                if self._newest is not None and self._newest[0] > seen:
                    return self._newest
                if self.ended:
                    return None
                now = time.monotonic()
                if until is not None and now >= until:
                    return None
                silent = now - self.last_grab
                if not warned and silent >= SILENCE_WARNING_S:
                    on_silence(silent)
                    warned = True
                waits = [1.0]  # the loop re-checks its conditions at least once a second
                if until is not None:
                    waits.append(until - now)
                if not warned:
                    waits.append(SILENCE_WARNING_S - silent)
                self._changed.wait(min(waits))

    def stop(self) -> None:
        self._stopping = True
        self._thread.join(GRABBER_JOIN_S)


class VideoSource:
    """Frames of a video file or live source, sampled at `rate_hz` by timestamp (not by frame count).

    A frame is kept when its timestamp reaches the next sampling instant k / rate_hz (sampling.TickRule), so
    a 30 fps file at 10 Hz keeps every third frame and a variable-rate stream keeps the frame nearest after
    each tick. A file's frames are all grabbed but only kept ones are converted to BGR. A live source is read
    in a grabber thread from the moment it is opened; its frames are stamped when grabbed, and the consumer
    always gets the newest one.
    """

    def __init__(self, source: str | int | Path, rate_hz: float = DEFAULT_RATE_HZ, live: bool = False):
        self.rate_hz = TickRule(rate_hz).rate_hz
        self.source = source
        self.live = live
        if not live:
            if not Path(source).is_file():
                raise CookstateError(f"video {source} does not exist")
        target = int(source) if live and str(source).isdigit() else str(source)
        self._capture = cv2.VideoCapture(target)
        if not self._capture.isOpened():
            raise CookstateError(f"cannot open video {source}: OpenCV cannot read it")
        self.fps = float(self._capture.get(cv2.CAP_PROP_FPS) or 0.0)
        if not live:
            self._refuse_unsampleable(str(source))
        frames = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count = frames if frames > 0 and not live else None
        self.width = int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.frames_read = 0
        self.ended_early = False  # the decoder stopped before the container's frame count
        self.timed_out = False  # a live source was still waiting for a frame at the deadline
        self._closed = False
        self._grabber = _NewestFrame(self._read, self._capture.release, str(source)) if live else None

    def _refuse_unsampleable(self, path: str) -> None:
        """A still image, or a file whose frames cannot be placed in time, is refused before any work."""
        still = cv2.haveImageReader(path)
        plausible_fps = 0 < self.fps <= MAX_PLAUSIBLE_FPS
        if not still and plausible_fps:
            return
        stamps = _first_timestamps(path)
        problem = None
        if still and len(stamps) < 2:
            problem = f"{path} is a still image, not a video; use `cookstate score`"
        elif not plausible_fps and (len(stamps) < 2 or stamps[1] - stamps[0] < 1000 / MAX_PLAUSIBLE_FPS):
            problem = (
                f"video {path} has no usable frame timestamps and its header's frame rate ({self.fps:g} fps) is "
                "implausible, so it cannot be sampled by time; re-encode it (e.g. ffmpeg -i IN -r 30 OUT.mp4)"
            )
        if problem:
            self._capture.release()
            raise CookstateError(problem)

    def describe(self) -> dict:
        """What run.json records about the source."""
        return {"video": str(self.source), "live": self.live}

    def expected_samples(self) -> int | None:
        if self.frame_count is None or self.fps <= 0:
            return None
        duration = self.frame_count / self.fps
        return int(np.floor(duration * self.rate_hz - 1e-9)) + 1

    def _file_timestamp(self, index: int) -> float:
        seconds = self._capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0  # timestamp of the frame just grabbed
        if seconds <= 0 and index > 0:  # backends without timestamps
            if self.fps <= 0:
                raise CookstateError(
                    f"video {self.source} has neither frame timestamps nor a frame rate, so it cannot be sampled "
                    "by time; re-encode it (e.g. ffmpeg -i IN -r 30 OUT.mp4)"
                )
            seconds = index / self.fps
        return seconds

    def _read(self) -> tuple[bool, np.ndarray | None]:
        """One decoded BGR frame of a live source (called in the grabber thread)."""
        return self._capture.read()

    def _file_frames(self) -> Iterator[tuple[int, float, None]]:
        index = -1
        while self._capture.grab():
            index += 1
            self.frames_read = index + 1
            yield index, self._file_timestamp(index), None

    def _live_frames(self, until: float | None) -> Iterator[tuple[int, float, np.ndarray]]:
        seen = -1
        while True:
            newest = self._grabber.newer_than(seen, until, self._warn_silence)
            if newest is None:
                if self._grabber.error is not None:
                    raise CookstateError(f"live source {self.source} failed: {self._grabber.error}")
                self.timed_out = not self._grabber.ended
                return
            seen, t, image = newest
            self.frames_read = seen + 1
            yield newest

    def _warn_silence(self, silent_s: float) -> None:
        print(
            f"cookstate: warning: live source {self.source} has sent no frame for {silent_s:.0f} s; still waiting",
            file=sys.stderr,
            flush=True,
        )

    def frames(self, until: float | None = None) -> Iterator[SampledFrame]:
        """The sampled frames; a live source waiting for a frame stops at `until` (a time.monotonic()
        deadline) and sets `timed_out`."""
        ticks = TickRule(self.rate_hz)
        for index, t, image in self._live_frames(until) if self.live else self._file_frames():
            if not ticks.keep(t):
                continue
            if image is None:  # a file frame grabbed but not yet converted: only kept ones pay for it
                ok, image = self._capture.retrieve()
                if not ok or image is None:
                    break
            yield SampledFrame(t=round(t, 6), index=index, image=image)
        if self.frame_count is not None and self.frames_read < self.frame_count - 1:
            self.ended_early = True

    def __iter__(self) -> Iterator[SampledFrame]:
        return self.frames()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._grabber is not None:
            self._grabber.stop()  # the grabber thread releases the capture when its read returns
        else:
            self._capture.release()

    def __enter__(self) -> "VideoSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_source(source: str | int | Path, rate_hz: float = DEFAULT_RATE_HZ, live: bool = False, topic=None):
    """The source for a VIDEO argument: a bag (ROS 1 .bag, ROS 2 folder, .mcap) or a video file or live stream."""
    from .bags import BagSource, is_bag

    if not live and is_bag(source):
        return BagSource(source, topic=topic, rate_hz=rate_hz)
    if topic is not None:
        raise CookstateError(f"--topic {topic} applies to bags; {source} is not a bag (.bag, .mcap or a ROS 2 folder)")
    return VideoSource(source, rate_hz=rate_hz, live=live)
