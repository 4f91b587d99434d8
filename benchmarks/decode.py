"""What a sample costs before the encoder: decoding a video file, and preprocessing a region.

    python -m benchmarks.decode [--rounds 7] [--json FILE]

- decode: a 30 fps 640x480 MJPG file of the drawn pot (12 s, 360 frames) sampled at 10 Hz, read whole,
  (a) with capture.read() of every frame, the tick rule deciding afterwards (cookstate before the
  grab/retrieve split), and (b) with VideoSource, which grabs every frame and converts to BGR only the
  kept ones. Rounds alternate a/b so machine drift hits both; medians of wall ms and CPU ms per kept sample.
- live decode: the drawn pot served as a 640x480 MJPEG camera at 30 fps (benchmarks/mjpeg.py, in this
  process) and read for a few seconds at 10 Hz by a child process, (a) with capture.read() of every frame,
  the tick rule deciding afterwards (cookstate's grabber before it applied the tick rule), and (b) with a live
  VideoSource, whose grabber decodes only kept frames (JPEG packets from FFmpeg's raw mode, cv2.imdecode).
  CPU ms of the child per kept sample, from its first frame on; rounds alternate.
- preprocess: the two regions of the benchmark frame (entire pot 480x360, contents 340x220), per region:
  the Preprocessor (open_clip's tensor bit for bit), and PIL's bicubic resize alone, which is the floor for
  an exact result (the rest is crop, channel split and the normalisation table).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _cpu_s() -> float:
    times = os.times()
    return times.user + times.system


def _timed(work, rounds: int) -> list[tuple[float, float]]:
    out = []
    for _ in range(rounds):
        wall, cpu = time.perf_counter(), _cpu_s()
        work()
        out.append((time.perf_counter() - wall, _cpu_s() - cpu))
    return out


def decode_gain(video: Path, rounds: int, rate_hz: float = 10.0) -> dict:
    import cv2

    from cookstate.runtime.frames.sources import VideoSource
    from cookstate.runtime.frames.ticks import TickRule

    kept = {}

    def read_every_frame():
        capture, ticks, count = cv2.VideoCapture(str(video)), TickRule(rate_hz), 0
        while True:
            ok, image = capture.read()
            if not ok:
                break
            if ticks.keep(capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0):
                count += 1
        capture.release()
        kept["read"] = count

    def grab_retrieve():
        with VideoSource(video, rate_hz=rate_hz) as source:
            kept["grab"] = sum(1 for _ in source)

    results = {"read": [], "grab": []}
    for _ in range(rounds):  # alternated, so load changes touch both alike
        results["read"] += _timed(read_every_frame, 1)
        results["grab"] += _timed(grab_retrieve, 1)
    assert kept["read"] == kept["grab"], kept
    summary = {"samples_per_pass": kept["grab"]}
    for name, label in (("read", "read() every frame"), ("grab", "VideoSource grab/retrieve")):
        summary[label] = {
            "wall_ms_per_sample": round(1000 * statistics.median(w for w, _ in results[name]) / kept[name], 3),
            "cpu_ms_per_sample": round(1000 * statistics.median(c for _, c in results[name]) / kept[name], 3),
        }
    before, after = summary["read() every frame"], summary["VideoSource grab/retrieve"]
    summary["cpu_saved_percent"] = round(100 * (1 - after["cpu_ms_per_sample"] / before["cpu_ms_per_sample"]), 1)
    return summary


LIVE_MODES = {"read": "read() every frame", "grabber": "VideoSource live (decodes kept frames only)"}


def _live_child(url: str, mode: str, seconds: float) -> int:
    """Reads the camera at 10 Hz for `seconds` and prints {samples, cpu_ms_per_sample} as JSON."""
    import cv2

    from cookstate.runtime.frames.sources import VideoSource
    from cookstate.runtime.frames.ticks import TickRule

    samples, first, started = 0, None, time.monotonic()
    if mode == "read":
        capture, ticks = cv2.VideoCapture(url), TickRule(10.0)
        while time.monotonic() - started < seconds:
            ok, image = capture.read()
            if not ok:
                break
            if ticks.keep(time.monotonic() - started):
                samples += 1
                first = first if first is not None else (_cpu_s(), samples)
        capture.release()
    else:
        with VideoSource(url, rate_hz=10.0, live=True) as source:
            for _ in source.frames(until=started + seconds):
                samples += 1
                first = first if first is not None else (_cpu_s(), samples)
    cpu_ms = 1000 * (_cpu_s() - first[0]) / (samples - first[1]) if first and samples > first[1] else None
    print(json.dumps({"samples": samples, "cpu_ms_per_sample": cpu_ms}))
    return 0


def live_decode_gain(rounds: int, seconds: float = 4.0) -> dict:
    import subprocess

    from .mjpeg import MjpegServer, pot_frames

    results: dict[str, list[float]] = {mode: [] for mode in LIVE_MODES}
    with MjpegServer(pot_frames(640, 480), fps=30) as camera:
        for _ in range(rounds):  # alternated, so load changes touch both alike
            for mode in LIVE_MODES:
                out = subprocess.run(
                    [sys.executable, "-m", "benchmarks.decode", "--live-child", camera.url, mode, str(seconds)],
                    capture_output=True,
                    text=True,
                    check=True,
                    cwd=Path(__file__).resolve().parent.parent,
                    # numpy's OpenBLAS workers spin for a while after import (measured up to ~1 ms per frame
                    # in such a short child), which would count as decoding in both modes
                    env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
                ).stdout
                cpu_ms = json.loads(out.strip().splitlines()[-1])["cpu_ms_per_sample"]
                if cpu_ms is None:
                    raise RuntimeError(f"the {mode} child got fewer than two samples from {camera.url}")
                results[mode].append(cpu_ms)
    summary = {
        label: {"cpu_ms_per_sample": round(statistics.median(results[mode]), 3)} for mode, label in LIVE_MODES.items()
    }
    before, after = (summary[label]["cpu_ms_per_sample"] for label in LIVE_MODES.values())
    summary["cpu_saved_ms_per_sample"] = round(before - after, 3)
    summary["cpu_saved_percent"] = round(100 * (1 - after / before), 1)
    return summary


def preprocess_cost(rounds: int) -> dict:
    import numpy as np
    from PIL import Image

    from cookstate.runtime.frames.drawnpot import draw_pot_frame
    from cookstate.runtime.towers.preprocess import Preprocessor, Region, center_crop_offsets, resized_size

    from .framepath import region_boxes

    frame = draw_pot_frame(8.0, np.random.default_rng(0))
    preprocess = Preprocessor(
        {
            "size": 224,
            "resize_mode": "shortest",
            "interpolation": "bicubic",
            "mean": [0.48145466, 0.4578275, 0.40821073],
            "std": [0.26862954, 0.26130258, 0.27577711],
        }
    )
    summary = {}
    for name, (x, y, w, h) in region_boxes():
        region = Region(name, x, y, w, h)
        image = Image.fromarray(np.ascontiguousarray(frame[y : y + h, x : x + w]))
        target = resized_size(w, h, 224)
        whole = _timed(lambda: preprocess(frame, [region]), rounds)
        resize = _timed(lambda: image.resize(target, Image.Resampling.BICUBIC), rounds)
        summary[f"{name} {w}x{h} -> {target[0]}x{target[1]}, crop at {center_crop_offsets(*target, 224)}"] = {
            "preprocessor_ms": round(1000 * statistics.median(t for t, _ in whole), 3),
            "pil_resize_alone_ms": round(1000 * statistics.median(t for t, _ in resize), 3),
        }
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.decode", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=7, help="passes over the file per variant (default 7)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--live-child", nargs=3, metavar=("URL", "MODE", "SECONDS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.live_child:
        url, mode, seconds = args.live_child
        return _live_child(url, mode, float(seconds))

    from cookstate.runtime.frames.drawnpot import make_sample_video

    report = {"loadavg_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="cookstate-decode-") as scratch:
        video = Path(scratch) / "pot-640x480-30fps.avi"
        make_sample_video(video, seconds=12.0, fps=30)
        report["decode (30 fps MJPG file at 10 Hz)"] = decode_gain(video, args.rounds)
    report["decode (30 fps MJPEG camera over HTTP at 10 Hz)"] = live_decode_gain(max(3, args.rounds // 2))
    report["preprocess per region"] = preprocess_cost(args.rounds * 30)
    report["loadavg_end"] = os.getloadavg()
    print(json.dumps(report, indent=2))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
