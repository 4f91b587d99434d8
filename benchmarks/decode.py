"""What a sample costs before the encoder: decoding a video file, and preprocessing a region.

    python -m benchmarks.decode [--rounds 7] [--json FILE]

- decode: a 30 fps 640x480 MJPG file of the drawn pot (12 s, 360 frames) sampled at 10 Hz, read whole,
  (a) with capture.read() of every frame, the tick rule deciding afterwards (cookstate before the
  grab/retrieve split), and (b) with VideoSource, which grabs every frame and converts to BGR only the
  kept ones. Rounds alternate a/b so machine drift hits both; medians of wall ms and CPU ms per kept sample.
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

    from cookstate.runtime.sampling import TickRule
    from cookstate.runtime.sources import VideoSource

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


def preprocess_cost(rounds: int) -> dict:
    import numpy as np
    from PIL import Image

    from cookstate.runtime.preprocess import Preprocessor, Region, center_crop_offsets, resized_size
    from cookstate.runtime.sample import draw_pot_frame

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
    args = parser.parse_args(argv)

    from cookstate.runtime.sample import make_sample_video

    report = {"loadavg_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="cookstate-decode-") as scratch:
        video = Path(scratch) / "pot-640x480-30fps.avi"
        make_sample_video(video, seconds=12.0, fps=30)
        report["decode (30 fps MJPG file at 10 Hz)"] = decode_gain(video, args.rounds)
    report["preprocess per region"] = preprocess_cost(args.rounds * 30)
    report["loadavg_end"] = os.getloadavg()
    print(json.dumps(report, indent=2))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
