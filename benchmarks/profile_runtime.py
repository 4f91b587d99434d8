"""Where the runtime's frame time and memory go, and what some changes would buy (measurements only).

    python -m benchmarks.profile_runtime [--rounds 40] [--json FILE]

Uses the benchmark's cached random-weight ViT-B-32 folder and video (run the benchmark once first,
or it exports them). Variants are timed interleaved (A B A B ...) so drift on a shared machine hits
them alike; medians in ms. The ONNX variants build their own onnxruntime sessions with the options of
cookstate.runtime.towers.ortsession.make_session plus one change each; nothing in the runtime is modified.
Random weights: speed and memory are real, recognition is not measured.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from .assets import cache_dir, ensure_model, ensure_video
from .framepath import __file__ as FRAMEPATH
from .framepath import region_boxes


def interleaved(variants: dict, rounds: int, warmup: int = 3) -> dict[str, float]:
    """Median ms of each callable, run in turn round after round."""
    times = {name: [] for name in variants}
    for round_ in range(warmup + rounds):
        for name, fn in variants.items():
            start = time.perf_counter()
            fn()
            elapsed = (time.perf_counter() - start) * 1e3
            if round_ >= warmup:
                times[name].append(elapsed)
    return {name: round(statistics.median(values), 3) for name, values in times.items()}


def session(path: Path, threads: int, spinning: bool = False):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def preprocess_parts(folder: Path, frame, rounds: int) -> dict:
    import cv2
    import numpy as np
    from PIL import Image

    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import Region

    model = Model(folder, precision="int8", threads=2)
    pre = model.preprocess
    regions = [Region(n, *box) for n, box in region_boxes()]
    out = np.empty((3, pre.size, pre.size), np.float32)
    variants = {"preprocess(2 regions)": lambda: pre(frame, regions)}
    for region in regions:
        crop = frame[region.y : region.y + region.h, region.x : region.x + region.w]
        rgb = cv2.cvtColor(crop, cv2.COLOR_BGR2RGB)
        resized = pre._resize_rgb(rgb)
        image = Image.fromarray(rgb)

        def lut(resized=resized):
            for channel in range(3):
                np.take(pre._lut[channel], resized[:, :, channel], out=out[channel])

        variants[f"{region.name}: crop + cvtColor"] = lambda crop=crop: cv2.cvtColor(crop, cv2.COLOR_BGR2RGB)
        variants[f"{region.name}: PIL fromarray + bicubic resize + crop"] = lambda rgb=rgb: pre._resize_rgb(rgb)
        variants[f"{region.name}: PIL bicubic resize alone {image.size}"] = lambda image=image: image.resize(
            _target(image.size, pre.size), pre.resample
        )
        variants[f"{region.name}: LUT normalise (3 x np.take)"] = lut
    return interleaved(variants, rounds)


def _target(size, short):
    width, height = size
    return (short, int(short * height / width)) if width <= height else (int(short * width / height), short)


def encode_variants(folder: Path, frame, rounds: int, precision: str) -> dict:
    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import Region

    model = Model(folder, precision=precision, threads=2)
    regions = [Region(n, *box) for n, box in region_boxes()]
    batch = model.preprocess(frame, regions).copy()
    one, two = batch[:1].copy(), batch[1:].copy()
    path = folder / model.manifest["image_encoder"][precision]["file"]
    off2, on2, off1 = session(path, 2, False), session(path, 2, True), session(path, 1, False)
    name = off2.get_inputs()[0].name
    return interleaved(
        {
            f"{precision} batch 2, 2 threads, spinning off (runtime)": lambda: off2.run(None, {name: batch}),
            f"{precision} batch 2, 2 threads, spinning on": lambda: on2.run(None, {name: batch}),
            f"{precision} batch 2, 1 thread": lambda: off1.run(None, {name: batch}),
            f"{precision} 2 x batch 1, 2 threads, spinning off": lambda: (
                off2.run(None, {name: one}),
                off2.run(None, {name: two}),
            ),
        },
        rounds,
    )


def decode_variants(video: Path, rounds: int) -> dict:
    import cv2

    a, b = cv2.VideoCapture(str(video)), cv2.VideoCapture(str(video))
    ok, buffer = b.read()

    def fresh():
        ok, image = a.read()
        if not ok:
            a.set(cv2.CAP_PROP_POS_FRAMES, 0)

    def reused():
        ok, _ = b.read(buffer)
        if not ok:
            b.set(cv2.CAP_PROP_POS_FRAMES, 0)

    return interleaved(
        {"capture.read() (new array per frame)": fresh, "capture.read(buffer) (reused array)": reused}, rounds
    )


def child_memory(folder: Path, video: Path, frames: int, runs: int) -> dict:
    """Peak RSS (VmHWM), minor page faults and ms per frame of a fresh runtime process (2 threads), with
    glibc's defaults, with the mmap threshold fixed at 128 KiB for the whole run, and with it fixed at
    128 KiB only while the model loads (then 64 MiB; trim threshold 128 MiB) -- see framepath --malloc-tuning."""
    results = {}
    for precision in ("int8", "fp32"):
        for tuning in ("none", "fixed128k", "load128k"):
            peaks, per_frame, faults = [], [], []
            for _ in range(runs):
                command = [sys.executable, FRAMEPATH, "--engine", "runtime", "--precision", precision]
                command += ["--threads", "2", "--model", str(folder), "--video", str(video)]
                command += ["--frames", str(frames), "--malloc-tuning", tuning]
                out = subprocess.run(command, capture_output=True, text=True, timeout=600)
                line = [x for x in out.stdout.splitlines() if x.startswith("COOKSTATE_BENCH ")][-1]
                report = json.loads(line.split(" ", 1)[1])
                stamps = report["stamps"]
                peaks.append(round(report["peak_rss_mb"], 1))
                faults.append(round(report["minor_faults_per_frame"]))
                per_frame.append(round((stamps["last_score"] - stamps["first_score"]) / max(1, frames - 1) * 1e3, 2))
            results[f"{precision}, malloc {tuning}"] = {
                "peak_rss_mb": peaks,
                "minor_faults_per_frame": faults,
                "ms_per_frame": per_frame,
            }
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.profile_runtime",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--child-runs", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    import cv2

    folder, _ = ensure_model(cache_dir())
    video = ensure_video(60, cache_dir())
    capture = cv2.VideoCapture(str(video))
    for _ in range(30):
        ok, frame = capture.read()
    capture.release()
    report = {"weights": "random (speed only; recognition not measured)", "loadavg_start": os.getloadavg()}
    report["decode_ms"] = decode_variants(video, args.rounds * 5)
    report["preprocess_ms"] = preprocess_parts(folder, frame, args.rounds * 5)
    report["encode_int8_ms"] = encode_variants(folder, frame, args.rounds, "int8")
    report["encode_fp32_ms"] = encode_variants(folder, frame, max(5, args.rounds // 4), "fp32")
    report["child_memory"] = child_memory(folder, video, 40, args.child_runs)
    report["loadavg_end"] = os.getloadavg()
    for section, values in report.items():
        if isinstance(values, dict):
            print(f"\n## {section}")
            for key, value in values.items():
                print(f"  {key:<62} {value}")
        else:
            print(f"{section}: {values}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
