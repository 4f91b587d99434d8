"""Where frames come from: image files, video files sampled by timestamp, live cameras and streams."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .errors import CookstateError

DEFAULT_RATE_HZ = 10.0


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


@dataclass
class SampledFrame:
    t: float  # seconds since the start of the video (file) or of the capture (live)
    index: int  # frame number in the source
    image: np.ndarray


class VideoSource:
    """Frames of a video file or live source, sampled at `rate_hz` by timestamp (not by frame count).

    A frame is kept when its timestamp reaches the next sampling instant k / rate_hz, so a 30 fps file
    at 10 Hz keeps every third frame and a variable-rate stream keeps the frame nearest after each tick.
    """

    def __init__(self, source: str | int | Path, rate_hz: float = DEFAULT_RATE_HZ, live: bool = False):
        if rate_hz is None or not 0 < rate_hz < float("inf"):
            raise CookstateError(f"--rate must be a positive number of Hz, got {rate_hz!r}")
        self.source = source
        self.rate_hz = float(rate_hz)
        self.live = live
        if not live:
            if not Path(source).is_file():
                raise CookstateError(f"video {source} does not exist")
        target = int(source) if live and str(source).isdigit() else str(source)
        self._capture = cv2.VideoCapture(target)
        if not self._capture.isOpened():
            raise CookstateError(f"cannot open video {source}: OpenCV cannot read it")
        self.fps = float(self._capture.get(cv2.CAP_PROP_FPS) or 0.0)
        frames = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count = frames if frames > 0 and not live else None
        self.width = int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.frames_read = 0
        self.ended_early = False  # the decoder stopped before the container's frame count

    def expected_samples(self) -> int | None:
        if self.frame_count is None or self.fps <= 0:
            return None
        duration = self.frame_count / self.fps
        return int(np.floor(duration * self.rate_hz - 1e-9)) + 1

    def _timestamp(self, index: int, start: float) -> float:
        if self.live:
            return time.monotonic() - start
        seconds = self._capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0  # timestamp of the frame just read
        if seconds <= 0 and index > 0:  # backends without timestamps
            if self.fps <= 0:
                raise CookstateError(
                    f"video {self.source} has neither frame timestamps nor a frame rate, so it cannot be sampled "
                    "by time; re-encode it (e.g. ffmpeg -i IN -r 30 OUT.mp4)"
                )
            seconds = index / self.fps
        return seconds

    def _read(self) -> tuple[bool, np.ndarray | None]:
        return self._capture.read()

    def __iter__(self) -> Iterator[SampledFrame]:
        start = time.monotonic()
        next_tick = 0
        index = -1
        while True:
            ok, image = self._read()
            if not ok or image is None:
                break
            index += 1
            self.frames_read = index + 1
            t = self._timestamp(index, start)
            if t + 1e-9 < next_tick / self.rate_hz:
                continue
            next_tick = int(np.floor(t * self.rate_hz + 1e-9)) + 1
            yield SampledFrame(t=round(t, 6), index=index, image=image)
        if self.frame_count is not None and self.frames_read < self.frame_count - 1:
            self.ended_early = True

    def close(self) -> None:
        self._capture.release()

    def __enter__(self) -> "VideoSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
