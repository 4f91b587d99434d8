"""Live streams that stall, end or outpace the scorer, served for real over loopback HTTP (MJPEG).

The camera is benchmarks/mjpeg.py (the soak benchmark serves the same one): multipart/x-mixed-replace JPEG
frames at 30 fps, each carrying its frame number, so a test knows which frame it got and when it was sent.
"""

from __future__ import annotations

import csv
import json
import math
import random
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from benchmarks.mjpeg import MjpegServer, pot_frames, read_frame_number
from cookstate.runtime.frames.framesource import TIMED_OUT
from cookstate.runtime.frames.sources import SILENCE_WARNING_S, VideoSource
from cookstate.runtime.method.recognizer import Recognizer

WIDTH, HEIGHT = 320, 240


@pytest.fixture(scope="module")
def frames():
    return pot_frames(WIDTH, HEIGHT, count=30)


@pytest.fixture
def never_fires(tiny_folder, tmp_path):
    """A recogniser on the whole 320x240 frame whose threshold random weights never reach (p_pos < 1)."""
    path = tmp_path / "never.json"
    Recognizer(
        threshold=1.0, region="entire", prompt="vaporization:b", box=[0, 0, WIDTH, HEIGHT], model_dir=str(tiny_folder)
    ).save(path)
    return path


def test_detect_live_times_out_on_time_when_the_stream_stalls_mid_read(frames, never_fires, capsys):
    from cookstate.cli import main

    timeout = 2.0
    with MjpegServer(frames, fps=30, stall_after=1.0) as camera:  # then silent, socket open: OpenCV blocks
        started = time.monotonic()
        code = main(["detect", str(never_fires), camera.url, "--live", "--timeout", str(timeout), "--json"])
        elapsed = time.monotonic() - started
    assert code == 3
    assert json.loads(capsys.readouterr().out)["detected"] is False
    assert timeout <= elapsed < timeout + 1.5  # not OpenCV's 30 s stream timeout


def test_run_live_waits_through_a_stall_warns_once_and_ends_as_timeout(tiny_folder, frames, tmp_path, capsys):
    from cookstate.cli import main

    out = tmp_path / "run"
    timeout = 1.0 + SILENCE_WARNING_S + 1.5  # a stall long enough for the warning, shorter than the timeout
    with MjpegServer(frames, fps=30, stall_after=1.0) as camera:
        code = main(
            [
                "run",
                str(tiny_folder),
                camera.url,
                "--live",
                "--prompt",
                "melting:b",
                "--out",
                str(out),
                "--timeout",
                str(timeout),
            ]
        )
    assert code == 0
    stderr = capsys.readouterr().err
    assert stderr.count("has sent no frame for") == 1 and camera.url in stderr
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "timeout" and meta["error"] is None
    rows = (out / "series.csv").read_text().splitlines()[1:]
    assert len(rows) == meta["samples"]
    assert 6 <= meta["samples"] <= 12  # about 1 s at 10 Hz, then nothing while it stalled


def test_a_stream_that_ends_is_an_error_with_its_samples_kept(tiny_folder, frames, tmp_path, capsys):
    from cookstate.cli import main

    out = tmp_path / "run"
    with MjpegServer(frames, fps=30, end_after=1.0) as camera:  # closes the connection: end of file
        code = main(
            [
                "run",
                str(tiny_folder),
                camera.url,
                "--live",
                "--prompt",
                "melting:b",
                "--out",
                str(out),
                "--timeout",
                "20",
            ]
        )
    assert code == 1
    assert "stopped delivering frames" in capsys.readouterr().err
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "error" and meta["samples"] >= 5


def test_a_slow_consumer_gets_the_newest_frame_stamped_when_it_was_grabbed(frames):
    """The scorer is slower than the camera: it must see the newest frame, not a queue that grows."""
    rng = random.Random(0)
    seen = []  # (frame number, sample t, sample index, seconds since the server sent that frame)
    with MjpegServer(frames, fps=30) as camera:
        with VideoSource(camera.url, rate_hz=10, live=True) as source:
            started = time.monotonic()
            for sample in source:
                number = read_frame_number(sample.image)
                seen.append((number, sample.t, sample.index, time.monotonic() - camera.sent_at[number]))
                if time.monotonic() - started > 4:
                    break
                time.sleep(rng.uniform(0.05, 0.3))  # an encoder slower than 10 Hz, and uneven
    assert len(seen) >= 12
    numbers = [n for n, *_ in seen]
    assert [index for _, _, index, _ in seen] == numbers  # the source counts every frame the camera sent
    assert min(b - a for a, b in zip(numbers, numbers[1:])) >= 2  # frames between samples were skipped
    # Statistics, not the worst case, on a shared machine: a moment's scheduling stall is not a queue.
    delays = sorted(delay for *_, delay in seen)
    assert delays[len(delays) // 2] < 0.1 and delays[-1] < 0.5, delays  # a queue would lag by seconds after 4 s
    # The stamp is the grab time: sample t and the server's send time differ by a constant (the transfer).
    offsets = sorted(camera.sent_at[n] - t for n, t, *_ in seen)
    median = offsets[len(offsets) // 2]
    assert sum(abs(o - median) < 0.04 for o in offsets) >= 0.8 * len(offsets), offsets


def test_closing_a_source_blocked_on_a_stalled_stream_returns_at_once(frames):
    with MjpegServer(frames, fps=30, stall_after=0.5) as camera:
        source = VideoSource(camera.url, rate_hz=10, live=True)
        samples = list(source.frames(until=time.monotonic() + 1.5))
        assert source.ending == TIMED_OUT and len(samples) >= 3
        started = time.monotonic()
        source.close()
        assert time.monotonic() - started < 0.5


class GarbledCamera(MjpegServer):
    """Every `every`-th frame after the first `good` is not a JPEG (a camera's glitch, a torn packet)."""

    def __init__(self, *args, every: int = 2, good: int = 10, **kwargs):
        super().__init__(*args, **kwargs)
        self.every, self.good = every, good

    def _jpeg(self, number: int) -> bytes:
        if number >= self.good and number % self.every == 0:
            return b"\xff\xd8 not a JPEG at all \xff\xd9"
        return super()._jpeg(number)


@pytest.mark.parametrize("busy_s", [0.0, 0.25])
def test_a_live_mjpeg_stream_decodes_only_the_frames_on_its_ticks_from_their_jpeg_bytes(frames, monkeypatch, busy_s):
    """FFmpeg hands over the JPEG packets undecoded; only a frame the tick rule keeps is decoded, by cv2.imdecode,
    so a sample equals the JPEG the camera sent decoded as a still (or a bag's CompressedImage) is. A consumer at
    pace decodes nothing it is not handed; one busier than a tick (0.25 s at 5 Hz) gets the frame of the tick it
    overran, decoded while it was busy, so at most one decode per tick and a frame at most a tick old."""
    import cv2
    import numpy as np

    decodes = []
    imdecode = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda data, flags: decodes.append(len(data)) or imdecode(data, flags))
    with MjpegServer(frames, fps=30) as camera:
        with VideoSource(camera.url, rate_hz=5, live=True) as source:
            assert source._jpeg_packets
            samples, delays = [], []
            for sample in source.frames(until=time.monotonic() + 8):
                delays.append(time.monotonic() - camera.sent_at[read_frame_number(sample.image)])
                samples.append(sample)
                if len(samples) == 8:
                    break
                time.sleep(busy_s)
            grabbed = source.frames_read
    assert len(samples) == 8
    for sample in samples:
        sent = np.frombuffer(camera._jpeg(read_frame_number(sample.image)), np.uint8)
        np.testing.assert_array_equal(sample.image, imdecode(sent, cv2.IMREAD_COLOR))
    assert grabbed >= 4 * (len(samples) - 1)  # 30 fps at 5 Hz or slower: most frames only grabbed
    delays.sort()
    if busy_s == 0:
        assert len(decodes) == len(samples)  # nothing decoded that was not handed over
        assert delays[len(delays) // 2] < 0.05 and delays[-2] < 0.15, delays  # sent about when it asked
    else:  # the ticks it overran were decoded while it was busy: one decode per tick at most
        ticks = math.floor(samples[-1].t * 5 + 1e-6) + 2  # up to the last sample's, and one due while it closed
        assert len(samples) < len(decodes) <= ticks, (len(decodes), ticks)
        assert delays[len(delays) // 2] < 0.2 + 0.05 and delays[-2] < 0.2 + 0.15, delays


def test_a_consumer_that_overruns_its_tick_a_little_loses_no_tick_to_waiting(frames):
    """An encode a few ms over the tick (0.105 s at 10 Hz): the frame of the tick it overran was decoded while it
    was busy, so it gets it at once (~9.5 samples/s). Waiting for the next frame instead costs ~33 ms a sample at
    30 fps (7.5 samples/s): what cost the AVX2-only robot CPU a quarter of its rate on a live camera."""
    with MjpegServer(frames, fps=30) as camera:
        with VideoSource(camera.url, rate_hz=10, live=True) as source:
            numbers, ts = [], []
            for sample in source.frames(until=time.monotonic() + 4):
                numbers.append(read_frame_number(sample.image))
                ts.append(sample.t)
                time.sleep(0.105)
    per_s = (len(ts) - 1) / (ts[-1] - ts[0])
    assert per_s >= 8.8, (per_s, numbers)  # 1 / 0.105 s = 9.5; waiting: <= 1 / 0.133 s = 7.5
    steps = [later - earlier for earlier, later in zip(numbers, numbers[1:])]
    assert steps.count(3) >= 0.6 * len(steps), steps  # mostly each tick's own frame (every 3rd at 30 fps)


@pytest.mark.parametrize("rate, step", [(15, 2), (10, 3)])
def test_a_live_camera_at_a_multiple_of_the_rate_gives_every_nth_frame(frames, rate, step):
    """30 fps sampled at 15 or 10 Hz: each tick lies on a frame's arrival (t = 0 is a frame), and the
    arrival's jitter must not decide between that frame and the next (steps of 1 to 3 frames at 15 Hz).
    Counted, not timed: a stall of the machine may still cost a step."""
    with MjpegServer(frames, fps=30) as camera:
        with VideoSource(camera.url, rate_hz=rate, live=True) as source:
            numbers = [read_frame_number(s.image) for s in source.frames(until=time.monotonic() + 3)]
    steps = [later - earlier for earlier, later in zip(numbers, numbers[1:])]
    assert len(steps) >= 2 * rate and steps.count(step) >= 0.9 * len(steps), steps


def test_undecodable_live_frames_are_skipped_counted_and_warned_about_once(tiny_folder, frames, tmp_path, capsys):
    from cookstate.cli import main

    out = tmp_path / "run"
    with GarbledCamera(frames, fps=30, every=2) as camera:
        code = main(
            [
                "run",
                str(tiny_folder),
                camera.url,
                "--live",
                "--timeout",
                "2.5",
                "--prompt",
                "melting:b",
                "--out",
                str(out),
            ]
        )
    assert code == 0  # a run that times out ends normally; the garbled frames did not end it
    err = capsys.readouterr().err
    assert err.count("cannot be decoded; skipped") == 1, err
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "timeout" and meta["undecodable"] >= 2
    # A garbled frame on a tick leaves the tick to the next good frame (a frame later), so no tick goes
    # without a sample. Counted, not timed (a stall of the machine is not a lost tick): every other frame is
    # garbled, so losing the tick of each garbled due frame would lose about half of the ticks.
    with open(out / "series.csv", newline="") as handle:
        times = sorted({float(row["t"]) for row in csv.DictReader(handle)})
    ticks = int(times[-1] * 10) + 1
    assert len(times) == meta["samples"] and len(times) >= 0.9 * ticks, (ticks, times)


@pytest.mark.parametrize("good", [0, 15])
def test_a_live_source_whose_frames_stop_decoding_is_an_error_not_a_silent_wait(frames, good):
    from cookstate.runtime.base.errors import CookstateError
    from cookstate.runtime.frames.sources import UNDECODABLE_IN_A_ROW

    with GarbledCamera(frames, fps=60, every=1, good=good) as camera:  # OpenCV opens it even with no JPEG at all
        with VideoSource(camera.url, rate_hz=100, live=True) as source:
            started, samples = time.monotonic(), []
            with pytest.raises(CookstateError, match=rf"live source .*: its last {UNDECODABLE_IN_A_ROW} frames"):
                for sample in source.frames(until=started + 10):
                    samples.append(sample)
            assert time.monotonic() - started < 5
            assert source.stats()["undecodable"] == UNDECODABLE_IN_A_ROW
    assert (len(samples) > 0) == (good > 0)  # the frames before it went bad were scored


def test_a_live_source_that_is_not_mjpeg_is_decoded_by_opencv(tmp_path):
    from conftest import make_video

    video = make_video(tmp_path / "v.mp4", seconds=1.0, fourcc="mp4v")
    with VideoSource(video, rate_hz=10, live=True) as source:
        assert not source._jpeg_packets
        sample = next(iter(source.frames(until=time.monotonic() + 3)))
    assert sample.image.shape == (240, 320, 3)


# -- extreme shapes: preprocessing is bounded by the crop, not by the aspect ratio ---------------------

OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)
PREPROCESS = {
    "size": 224,
    "resize_mode": "shortest",
    "interpolation": "bicubic",
    "mean": OPENAI_MEAN,
    "std": OPENAI_STD,
}


@pytest.mark.parametrize("w,h", [(300, 300), (37, 139), (480, 51), (20, 320), (320, 20), (13, 208), (641, 41)])
def test_thin_regions_within_the_bound_are_open_clips_tensor_bit_for_bit(w, h):
    import numpy as np
    import open_clip
    from PIL import Image

    from cookstate.runtime.towers.preprocess import Preprocessor, Region

    rng = np.random.default_rng(w * 1000 + h)
    frame = rng.integers(0, 256, (h + 10, w + 20, 3), dtype=np.uint8)  # BGR
    region = Region("thin", 7, 3, w, h)
    ours = Preprocessor(PREPROCESS)(frame, [region])[0]
    transform = open_clip.image_transform(224, is_train=False, mean=OPENAI_MEAN, std=OPENAI_STD)
    rgb = np.ascontiguousarray(frame[3 : 3 + h, 7 : 7 + w, ::-1])
    assert np.array_equal(ours, transform(Image.fromarray(rgb)).numpy())


def test_resizing_bgr_then_swapping_channels_equals_resizing_rgb():
    """Why the preprocessor resizes the BGR crop as it is: PIL filters every channel alone."""
    import numpy as np
    from hypothesis import given, settings
    from hypothesis import strategies as st
    from PIL import Image

    @settings(max_examples=40, deadline=None)
    @given(
        st.integers(1, 300), st.integers(1, 300), st.integers(1, 260), st.integers(1, 260), st.integers(0, 2**32 - 1)
    )
    def check(w, h, out_w, out_h, seed):
        bgr = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
        size = (out_w, out_h)
        via_bgr = np.asarray(Image.fromarray(bgr).resize(size, Image.Resampling.BICUBIC))[:, :, ::-1]
        via_rgb = np.asarray(
            Image.fromarray(np.ascontiguousarray(bgr[:, :, ::-1])).resize(size, Image.Resampling.BICUBIC)
        )
        assert np.array_equal(via_bgr, via_rgb)

    check()


def test_a_region_beyond_the_aspect_bound_is_refused_naming_it():
    import numpy as np

    from cookstate.runtime.base.errors import CookstateError
    from cookstate.runtime.towers.preprocess import MAX_ASPECT_RATIO, Preprocessor, Region, full_region

    preprocess = Preprocessor(PREPROCESS)
    Region("edge", 0, 0, MAX_ASPECT_RATIO * 10, 10).check_inside(640, 480)  # at the bound: fine
    with pytest.raises(CookstateError, match=r"region 'edge' \(0,0,171,10\).*at most 16 times"):
        Region("edge", 0, 0, 171, 10).check_inside(640, 480)
    strip = np.zeros((4000, 1, 3), np.uint8)  # a 1x4000 image: today 224x896000 pixels, ~0.8 GB
    started = time.monotonic()
    with pytest.raises(CookstateError, match="region 'full'.*1x4000"):
        preprocess(strip, [full_region(1, 4000)])
    assert time.monotonic() - started < 0.5  # refused before the seconds a 0.8 GB resize takes


def test_run_refuses_a_thin_region_before_any_work(tiny_folder, tmp_path):
    from conftest import cli, make_video

    video = make_video(tmp_path / "v.avi", seconds=1.0)
    out = tmp_path / "run"
    result = cli("run", tiny_folder, video, "--prompt", "melting:b", "--region", "rim=0,0,320,10", "--out", out)
    assert result.returncode == 2
    assert "region 'rim'" in result.stderr and "Traceback" not in result.stderr
    assert not (out / "series.csv").exists()


def test_peak_memory_of_thin_shapes_is_bounded_by_the_crop():
    """Peak RSS of a fresh torch-free process: a 16:1 region and a refused 1x4000 image cost little more than
    a square crop (the unbounded resize took ~1.6 GB for the strip)."""
    from conftest import run_torch_free

    code = f"""
import resource, numpy as np
from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.towers.preprocess import Preprocessor, Region, full_region
preprocess = Preprocessor({PREPROCESS!r})
frame = np.random.default_rng(0).integers(0, 256, (1100, 1100, 3), dtype=np.uint8)
def peak_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
for _ in range(3):
    preprocess(frame, [Region("square", 0, 0, 1024, 1024)])
square = peak_mb()
for _ in range(3):
    preprocess(frame, [Region("tall", 0, 0, 64, 1024), Region("wide", 0, 0, 1024, 64)])
thin = peak_mb()
try:
    preprocess(np.zeros((4000, 1, 3), np.uint8), [full_region(1, 4000)])
except CookstateError:
    pass
print(square, thin, peak_mb())
"""
    result = run_torch_free(code)
    assert result.returncode == 0, result.stderr
    square, thin, strip = map(float, result.stdout.split())
    assert thin - square < 20, (square, thin)
    assert strip - thin < 5, (thin, strip)


class SilentServer:
    """Accepts connections and never answers: a hung camera, or a proxy whose camera is gone. OpenCV's open
    of its URL blocks for FFmpeg's 30 s."""

    def __init__(self):
        self._socket = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self._socket.getsockname()[1]}/stream.mjpg"
        self.accepted = threading.Event()
        self._connections = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                connection, _ = self._socket.accept()
            except OSError:
                return
            self._connections.append(connection)
            self.accepted.set()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._socket.close()
        for connection in self._connections:
            connection.close()


def test_detect_live_on_a_server_that_never_answers_exits_3_at_its_timeout(never_fires, capsys):
    """The open counts against --timeout: 2 s later for a timeout 2 s longer, never OpenCV's 30 s."""
    from cookstate.cli import main

    elapsed = {}
    for timeout in (1.5, 3.5):
        with SilentServer() as camera:
            started = time.monotonic()
            code = main(["detect", str(never_fires), camera.url, "--live", "--timeout", str(timeout)])
            elapsed[timeout] = time.monotonic() - started
            assert camera.accepted.is_set()  # it did connect: the open, not the connection, hung
        assert code == 3, capsys.readouterr().err
        assert "did not open within" in capsys.readouterr().err
        assert timeout <= elapsed[timeout] < timeout + 1.5, elapsed
    assert 1.5 <= elapsed[3.5] - elapsed[1.5] <= 2.5, elapsed


def test_sigterm_while_a_stream_opens_exits_130_within_a_second(never_fires):
    code = "import sys\nfrom cookstate.cli import main\nsys.exit(main(sys.argv[1:]))"
    with SilentServer() as camera:
        process = subprocess.Popen(
            [sys.executable, "-c", code, "detect", str(never_fires), camera.url, "--live", "--timeout", "60"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        try:
            assert camera.accepted.wait(60), "the detect never connected"
            time.sleep(0.5)  # well inside OpenCV's open
            signalled = time.monotonic()
            process.send_signal(signal.SIGTERM)
            returncode = process.wait(10)
            took = time.monotonic() - signalled
        finally:
            process.kill()
            process.wait()
    assert returncode == 130, process.stderr.read().decode()
    assert took < 1.0, took


def test_a_live_series_starts_at_0_however_long_the_set_up_took(tiny_folder, frames, tmp_path):
    """A second between the open and the first sample (the watcher, the text tower, the output folder): t
    still starts at 0 on the first sample, so --ignore-first loses nothing to start-up, and run.json says
    when, on the wall clock, that sample was taken."""
    from datetime import datetime

    from cookstate.runtime.stored.recording import record_series
    from cookstate.runtime.towers.framepath import Model

    model = Model(tiny_folder)
    with MjpegServer(frames, fps=30) as camera:
        with VideoSource(camera.url, rate_hz=10, live=True) as source:
            time.sleep(1.0)  # the set-up
            before = time.time()
            result = record_series(model, source, [], ["melting:b"], tmp_path / "r", timeout_s=2.5)
    assert result.status == "timeout" and result.samples >= 5
    with open(tmp_path / "r" / "series.csv", newline="") as handle:
        times = sorted({float(row["t"]) for row in csv.DictReader(handle)})
    assert times[0] == 0.0 and 0.09 <= times[1] <= 0.2, times[:3]
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    first = datetime.fromisoformat(meta["first_sample_at"]).timestamp()
    assert before - 0.05 <= first <= before + 1.0, (before, first)
