"""Where frames come from: image files, video files sampled by timestamp, live cameras and streams; and
`open_source`, which opens whichever of those or a bag (bags.py) a VIDEO argument names."""

from __future__ import annotations

import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from ..base.errors import CookstateError, SourceTimedOut, UndecodableImage
from .bags import BAG_SUFFIXES, BagSource, is_bag
from .decode import decode_frame, decode_still
from .framesource import COMPLETE, TIMED_OUT, FrameSource, SampledFrame, failed
from .identity import recording_stat, source_identity
from .ticks import DEFAULT_RATE_HZ, UNDECODABLE_IN_A_ROW, CameraTicks, Sampler, TickRule, UndecodableFrames


def read_image(path: str | Path) -> np.ndarray:
    """BGR uint8 image, decoded as open_clip's users decode it (decode.decode_still); a clear error naming
    the file when it cannot be read."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CookstateError(f"cannot read image {path}: {exc.strerror or exc}") from None
    return decode_still(data, f"image {path}")


MAX_PLAUSIBLE_FPS = 1000.0  # a header above this (or ≤ 0) is not believed without frame timestamps


def _first_timestamps(path: str, count: int = 2) -> list[float]:
    """Timestamps (ms) of a video file's first frames, read by a capture of its own."""
    capture = cv2.VideoCapture(path)
    try:
        stamps: list[float] = []
        while len(stamps) < count and capture.grab():
            stamps.append(capture.get(cv2.CAP_PROP_POS_MSEC))
        return stamps
    finally:
        capture.release()


__all__ = ["BAG_SUFFIXES", "UNDECODABLE_IN_A_ROW", "VIDEO_SUFFIXES", "SampledFrame", "VideoSource", "is_recording",
           "open_source", "read_image"]  # fmt: skip
SILENCE_WARNING_S = 3.0  # a live source silent this long gets one warning per silent spell; it may resume
GRABBER_JOIN_S = 0.25  # close() waits this long for the grabber; a read blocked on a stalled stream ends alone


class _NewestFrame:
    """Reads a live source in its own thread and hands the consumer the newest frame, stamped when grabbed.

    Every frame is grabbed, so OpenCV's and the network's buffers never hold old frames (latency does not
    build up), but a frame is decoded (`retrieve`) only when the tick rule says it is due: the others cost a
    demux (MJPEG) or a decode without the colour conversion (other codecs). A due frame that comes while the
    consumer is still busy with the last one is decoded here and held (a newer due frame replaces it), so a
    consumer that overran its tick gets that tick's frame at once: it used to wait for the next frame and
    decode it itself (~20 ms at 30 fps), so an encode of 95 ms kept ~8 of 10 ticks where the same encode from
    a file keeps pace. The frame handed over is at most one tick older than the moment the consumer asked,
    and one frame is decoded per tick at most, whatever the consumer's speed.
    The source is opened in the thread too (`open`), so a consumer waiting for the open (`wait_opened`) stops
    at its deadline or at a signal even while OpenCV blocks in the open of a camera or server that accepts
    and never answers, as it can while OpenCV blocks in a read of a stalled stream (OpenCV's own stream
    timeout is 30 s for both). Frames are picked and decoded by the Sampler of every source.
    """

    def __init__(
        self,
        open: Callable[[], None],
        grab: Callable[[], bool],
        retrieve: Callable[[], np.ndarray],
        sampler: Sampler,
        arrived: Callable[[float], None],
        release: Callable[[], None],
        name: str,
    ):
        self._open, self._grab, self._retrieve, self._sampler, self._release = open, grab, retrieve, sampler, release
        self._arrived = arrived  # told of every frame grabbed: the tick rule learns the camera's interval
        self._name = name
        self.opened = False
        self._changed = threading.Condition()
        self._newest: tuple[int, float, np.ndarray] | None = None  # (frame number, t, image)
        self._waiting = False  # the consumer waits for a frame newer than the last one it got
        self._stopping = False
        self.ended = False
        self.error: CookstateError | None = None  # what ended the grabber, raised to the consumer
        self.started = time.monotonic()
        self.last_grab = self.started
        # t = 0 is the first frame handed over (the first sample), as for files and bags: the open, the
        # watcher, the text tower and the output folder take time that --ignore-first must not lose
        self._origin: float | None = None
        self.first_sample_wall: float | None = None  # time.time() of that frame's grab
        self._thread = threading.Thread(target=self._grab_forever, name=f"cookstate grabber {name}", daemon=True)
        self._thread.start()

    def _grab_forever(self) -> None:
        number = -1
        try:
            self._open()
            with self._changed:
                self.opened = True
                self._changed.notify_all()
            while not self._stopping:
                if not self._grab():
                    break
                grabbed = time.monotonic()
                number += 1
                self.last_grab = grabbed
                self._arrived(grabbed)
                if self._origin is None and not self._waiting:
                    continue  # t = 0 is the first frame handed over: nothing is held before the consumer asks
                t = 0.0 if self._origin is None else grabbed - self._origin
                image = self._sampler.sample(t, str(number), self._retrieve)
                if image is None:
                    continue
                if self._origin is None:
                    self._origin = grabbed
                    self.first_sample_wall = time.time() - (time.monotonic() - grabbed)
                with self._changed:
                    self._newest = (number, t, image)  # a frame held from an earlier tick, unconsumed, is dropped
                    self._waiting = False
                    self._changed.notify_all()
        except CookstateError as exc:  # handed to the consumer, which raises it as the run's error
            self.error = exc
        except Exception as exc:
            self.error = CookstateError(f"live source {self._name} failed: {type(exc).__name__}: {exc}")
        finally:
            self._release()  # in this thread: releasing a capture while another thread reads it crashes OpenCV
            with self._changed:
                self.ended = True
                self._changed.notify_all()

    def wait_opened(self, until: float | None) -> bool:
        """True once the source is open; False when it ended first (see `error`) or `until` passed. The
        waits are short, so a signal handler's KeyboardInterrupt reaches the waiting thread at once."""
        with self._changed:
            while not self.opened and not self.ended:
                now = time.monotonic()
                if until is not None and now >= until:
                    return False
                self._changed.wait(min(0.1, until - now) if until is not None else 0.1)
            return self.opened

    def newer_than(self, seen: int, until: float | None, on_silence: Callable[[float], None]):
        """The newest frame after frame number `seen`, or None when the source ended or `until` (a
        time.monotonic() deadline) passed first: a frame held for a consumer that overran its tick does not
        carry it past its deadline."""
        warned = False
        with self._changed:
            while True:
                if until is not None and time.monotonic() >= until:
                    self._waiting = False
                    return None
                if self._newest is not None and self._newest[0] > seen:
                    self._waiting = False
                    return self._newest
                if self.ended:
                    return None
                self._waiting = True
                now = time.monotonic()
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


class VideoSource(FrameSource):
    """Frames of a video file or live source, sampled at `rate_hz` by timestamp (not by frame count).

    A frame is kept when its timestamp reaches the next sampling instant k / rate_hz (sampling.TickRule), so
    a 30 fps file at 10 Hz keeps every third frame and a variable-rate stream keeps the frame nearest after
    each tick. A file's frames are all grabbed but only kept ones are converted to BGR. A live source is
    opened and read in a grabber thread; its frames are stamped when grabbed (t = 0 at the first sample),
    only kept ones are decoded, and the consumer always gets the newest one. A live MJPEG stream read by
    FFmpeg hands over its JPEG packets undecoded (OpenCV's raw mode), and kept ones are decoded by
    cv2.imdecode: the decoder that bags' CompressedImage and JPEG stills use. FFmpeg's own MJPEG decoding
    differs from it by up to ~20 grey levels at sharp colour edges (chroma upsampling; mean 0.7), so a video
    file read as a file (not live) keeps FFmpeg's decoding.
    """

    def __init__(
        self,
        source: str | int | Path,
        rate_hz: float = DEFAULT_RATE_HZ,
        live: bool = False,
        open_timeout_s: float | None = None,
    ):
        opening_began = time.monotonic()
        self.rate_hz = TickRule(rate_hz).rate_hz
        self.source = source
        self.name = str(source)
        self.paced = live  # a camera's frames come at its pace
        self.frames_read = 0
        self._closed = False
        self._capture: cv2.VideoCapture | None = None
        self._grabber: _NewestFrame | None = None
        if live:  # a live frame's time is its arrival
            camera_ticks = CameraTicks(self.rate_hz)
            self._sampler = Sampler(camera_ticks, UndecodableFrames(f"live source {source}"))
            self.timeout_counts_from = opening_began  # waiting for the open is waiting for frames
            self._open_live(opening_began, open_timeout_s, camera_ticks)
            return
        # a file's frame times are on its container's clock, learnt from them
        self._sampler = Sampler(TickRule(self.rate_hz), UndecodableFrames(f"video {source}"))
        if not Path(str(source)).is_file():  # a camera index without live=True is a missing file too
            raise CookstateError(f"video {source} does not exist")
        self._open_capture(str(source))
        self._refuse_unsampleable(str(source))
        frames = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count: int | None = frames if frames > 0 else None
        self._jpeg_packets = False

    def _open_capture(self, target: str | int) -> None:
        """Opens the capture and reads what the header says (on the grabber thread for a live source)."""
        capture = self._capture = cv2.VideoCapture(target)
        if not capture.isOpened():
            raise CookstateError(f"cannot open video {self.source}: OpenCV cannot read it")
        self.fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        self.width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._jpeg_packets = self.paced and self._hand_over_jpeg_packets()

    def _open_live(self, began: float, timeout_s: float | None, ticks: CameraTicks) -> None:
        """Opens a camera or stream in the grabber thread and waits for it: at most `timeout_s` (the run's
        --timeout), and no longer than a signal takes to come."""
        name = str(self.source)
        target: str | int = int(name) if name.isdigit() else name
        self.frame_count = None
        grabber = self._grabber = _NewestFrame(
            lambda: self._open_capture(target),
            self._grab,
            self._retrieve,
            self._sampler,
            ticks.saw,
            self._release_capture,
            str(self.source),
        )
        until = None if timeout_s is None else began + timeout_s
        try:
            opened = grabber.wait_opened(until)
        except BaseException:  # a signal while it opens: the grabber gives up once OpenCV returns
            self.close()
            raise
        if not opened:
            self.close()
            if grabber.error is not None:
                raise grabber.error
            raise SourceTimedOut(f"live source {self.source} did not open within the {timeout_s:g} s of --timeout")

    @property
    def capture(self) -> cv2.VideoCapture:
        """The open capture (set by _open_capture before any frame is read)."""
        if self._capture is None:
            raise CookstateError(f"video {self.source} is not open")
        return self._capture

    def _release_capture(self) -> None:
        if self._capture is not None:
            self._capture.release()

    def _hand_over_jpeg_packets(self) -> bool:
        """Asks FFmpeg for a live MJPEG stream's packets undecoded; True where it agreed."""
        fourcc = int(self.capture.get(cv2.CAP_PROP_FOURCC) or 0).to_bytes(4, "little")
        if self.capture.getBackendName() != "FFMPEG" or fourcc.upper() != b"MJPG":
            return False
        return bool(self.capture.set(cv2.CAP_PROP_FORMAT, -1)) and self.capture.get(cv2.CAP_PROP_FORMAT) == -1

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
            self.capture.release()
            raise CookstateError(problem)

    def describe(self) -> dict:
        facts = super().describe()
        if not self.paced:
            facts["source_file"] = source_identity(self.name)  # what a stored run's cache is keyed by
        return facts

    def stats(self) -> dict:
        facts: dict = {}
        if self._sampler.undecodable.count:
            facts["undecodable"] = self._sampler.undecodable.count
        if self._grabber is not None and self._grabber.first_sample_wall is not None:  # the wall time of t = 0
            moment = datetime.fromtimestamp(self._grabber.first_sample_wall, timezone.utc)
            facts["first_sample_at"] = moment.isoformat(timespec="milliseconds")
        return facts

    def expected_samples(self) -> int | None:
        if self.frame_count is None or self.fps <= 0:
            return None
        duration = self.frame_count / self.fps
        return int(np.floor(duration * self.rate_hz - 1e-9)) + 1

    def _file_timestamp(self, index: int) -> float:
        seconds = self.capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0  # timestamp of the frame just grabbed
        if seconds <= 0 and index > 0:  # backends without timestamps
            if self.fps <= 0:
                raise CookstateError(
                    f"video {self.source} has neither frame timestamps nor a frame rate, so it cannot be sampled "
                    "by time; re-encode it (e.g. ffmpeg -i IN -r 30 OUT.mp4)"
                )
            seconds = index / self.fps
        return seconds

    def _grab(self) -> bool:
        """The next frame of a live source, grabbed, not yet decoded (called in the grabber thread)."""
        return self.capture.grab()

    def _retrieve(self) -> np.ndarray:
        """The BGR image of the frame just grabbed (of a live source: called in the grabber thread)."""
        ok, retrieved = self.capture.retrieve()
        image: np.ndarray | None = retrieved if ok else None
        if image is not None and self._jpeg_packets:
            image = decode_frame(image.reshape(-1), f"live source {self.source}")
        if image is None:
            raise UndecodableImage("OpenCV cannot decode it")
        return image

    def _file_frames(self) -> Iterator[tuple[int, float]]:
        """(index, t) of each frame of a file, grabbed but not yet converted to BGR."""
        index = -1
        while self.capture.grab():
            index += 1
            self.frames_read = index + 1
            yield index, self._file_timestamp(index)

    def _live_frames(self, grabber: _NewestFrame, until: float | None) -> Iterator[tuple[int, float, np.ndarray]]:
        seen = -1
        while True:
            newest = grabber.newer_than(seen, until, self._warn_silence)
            if newest is None:
                if grabber.error is not None:
                    raise grabber.error
                # a camera or stream does not end by itself
                self.ending = (
                    failed(f"live source {self.source} stopped delivering frames") if grabber.ended else TIMED_OUT
                )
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
        """The sampled frames; a live source stops at `until` (ending TIMED_OUT); a file does not wait."""
        if self._grabber is not None:  # live: the grabber kept only frames on the ticks
            for index, t, image in self._live_frames(self._grabber, until):
                yield SampledFrame(t=round(t, 6), index=index, image=image)
            return
        for index, t in self._file_frames():
            kept = self._sampler.sample(t, str(index), self._retrieve)  # only kept frames pay for the conversion
            if kept is not None:
                yield SampledFrame(t=round(t, 6), index=index, image=kept)
        if self.frame_count is not None and self.frames_read < self.frame_count - 1:  # the decoder stopped early
            self.ending = failed(
                f"video {self.source} ended after {self.frames_read} of its {self.frame_count} frames: "
                "the file is truncated or damaged"
            )
        else:
            self.ending = COMPLETE

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._grabber is not None:
            self._grabber.stop()  # the grabber thread releases the capture when its open or read returns
        else:
            self._release_capture()


# The files a folder of recordings is scanned for (`encode FOLDER`): the containers OpenCV's FFmpeg reads
# (`run` opens any file; a folder needs a list), and the bags (bags.BAG_SUFFIXES, ROS 2 bag folders).
VIDEO_SUFFIXES = (
    ".avi", ".mp4", ".m4v", ".mkv", ".mov", ".webm", ".3gp", ".3g2", ".mpg", ".mpeg", ".ts", ".mts", ".m2ts",
    ".wmv", ".asf", ".flv", ".ogv", ".mjpg", ".mjpeg",
)  # fmt: skip


def is_recording(path: str | Path) -> bool:
    """A file or folder a source opens as one recording: a video file, a bag file, a ROS 2 bag folder."""
    path = Path(path)
    return is_bag(path) or (path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES)


def open_source(
    source: str | int | Path,
    rate_hz: float = DEFAULT_RATE_HZ,
    live: bool = False,
    topic: str | None = None,
    open_timeout_s: float | None = None,
) -> FrameSource:
    """The source for a VIDEO argument: a bag (ROS 1 .bag, ROS 2 folder, .mcap) or a video file or live stream;
    a live one that has not opened within `open_timeout_s` raises SourceTimedOut."""
    if not live and not isinstance(source, int) and is_bag(source):
        return BagSource(source, topic=topic, rate_hz=rate_hz)
    if topic is not None:
        raise CookstateError(f"--topic {topic} applies to bags; {source} is not a bag (.bag, .mcap or a ROS 2 folder)")
    return VideoSource(source, rate_hz=rate_hz, live=live, open_timeout_s=open_timeout_s)


class BagFrames:
    """A bag's sampled frames, for a page that scrubs it: one pass at the first request records which message
    each sample is (the tick rule and the bad-frame policy as the run applied them); each later request
    decodes that one message, found by its receive time, on the reader kept open. One request at a time."""

    def __init__(self, path: str | Path, topic: str | None, rate_hz: float):
        self._source = BagSource(path, topic=topic, rate_hz=rate_hz)
        try:
            self.samples = [(frame.index, frame.t, self._source.last_place) for frame in self._source.frames()]
        except BaseException:
            self._source.close()
            raise
        self.times = np.array([t for _, t, _ in self.samples], dtype=np.float64)
        self._lock = threading.Lock()

    def at(self, t: float) -> np.ndarray | None:
        """The frame of the last sample at or before t (None before the first)."""
        index = int(np.searchsorted(self.times, t + 1e-9, side="right")) - 1
        if index < 0:
            return None
        with self._lock:
            return self._source.image_of(*self.samples[index])

    def close(self) -> None:
        self._source.close()


OPEN_BAGS = 4  # bags whose index and reader frame_at keeps (a page shows a few recordings)
_bag_frames: dict[tuple, BagFrames] = {}
_bag_frames_lock = threading.Lock()


def _bag_frames_of(recording: str | Path, topic: str | None, rate_hz: float) -> BagFrames:
    """The kept index of a bag, made again where the bag's files changed (identity: sizes and mtimes)."""
    key = (str(Path(recording).absolute()), topic, float(rate_hz), recording_stat(recording))
    with _bag_frames_lock:
        found = _bag_frames.pop(key, None)
        if found is not None:
            _bag_frames[key] = found  # the most recent last
            return found
    made = BagFrames(recording, topic, rate_hz)  # outside the lock: a long first pass holds no other bag
    with _bag_frames_lock:
        _bag_frames[key] = made
        while len(_bag_frames) > OPEN_BAGS:
            _bag_frames.pop(next(iter(_bag_frames))).close()
    return made


def frame_at(recording: str | Path, t: float, topic: str | None = None, rate_hz: float = DEFAULT_RATE_HZ):
    """The BGR frame shown at time t (seconds) of a recording, or None where it cannot be read: a video file
    by seeking; a bag by its sample at or before t, sampled at `rate_hz` as the run did (BagFrames: one pass
    at the first request, one decode at each later one)."""
    if is_bag(recording):
        return _bag_frames_of(recording, topic, rate_hz).at(t)
    capture = cv2.VideoCapture(str(recording))
    try:
        capture.set(cv2.CAP_PROP_POS_MSEC, max(0.0, t) * 1000.0)
        ok, image = capture.read()
    finally:
        capture.release()
    return image if ok else None
