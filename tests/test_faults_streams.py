"""Live streams that stall, end or outpace the scorer, served for real over loopback HTTP (MJPEG).

The camera is benchmarks/mjpeg.py (the soak benchmark serves the same one): multipart/x-mixed-replace JPEG
frames at 30 fps, each carrying its frame number, so a test knows which frame it got and when it was sent.
"""

from __future__ import annotations

import json
import random
import time

import pytest

from benchmarks.mjpeg import MjpegServer, pot_frames, read_frame_number
from cookstate.runtime.recognizer import Recognizer
from cookstate.runtime.sources import SILENCE_WARNING_S, VideoSource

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
    from cookstate.runtime.cli import main

    timeout = 2.0
    with MjpegServer(frames, fps=30, stall_after=1.0) as camera:  # then silent, socket open: OpenCV blocks
        started = time.monotonic()
        code = main(["detect", str(never_fires), camera.url, "--live", "--timeout", str(timeout), "--json"])
        elapsed = time.monotonic() - started
    assert code == 3
    assert json.loads(capsys.readouterr().out)["detected"] is False
    assert timeout <= elapsed < timeout + 1.5  # not OpenCV's 30 s stream timeout


def test_run_live_waits_through_a_stall_warns_once_and_ends_as_timeout(tiny_folder, frames, tmp_path, capsys):
    from cookstate.runtime.cli import main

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
    from cookstate.runtime.cli import main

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
    delays = [delay for *_, delay in seen]
    assert max(delays) < 0.15, delays  # newest frame: a queue would lag by seconds after 4 s
    # The stamp is the grab time: sample t and the server's send time differ by a constant (the transfer).
    offsets = [camera.sent_at[n] - t for n, t, *_ in seen]
    assert max(offsets) - min(offsets) < 0.08, offsets


def test_closing_a_source_blocked_on_a_stalled_stream_returns_at_once(frames):
    with MjpegServer(frames, fps=30, stall_after=0.5) as camera:
        source = VideoSource(camera.url, rate_hz=10, live=True)
        samples = list(source.frames(until=time.monotonic() + 1.5))
        assert source.timed_out and len(samples) >= 3
        started = time.monotonic()
        source.close()
        assert time.monotonic() - started < 0.5
