"""Many recordings: samples/s of `cookstate encode` in one process, in 2 worker processes and on a Ray
cluster of 2 slots on this machine, and what Ray adds per recording.

    python -m benchmarks.scaleout [--seconds 60] [--recordings 8]   # standalone; the suite runs it too

8 recordings (copies of the benchmark's 640x480 MJPG pot video, 10 fps) of `--seconds` each, 2 regions,
int8, `--threads 1`, encoded into a fresh corpus by `encode_corpus` with workers=1, workers=2 and
ray="local" (a one-machine Ray cluster started for it with 2 CPUs, `ray.init(num_cpus=2)`). samples/s is the
corpus's samples over the whole call (model loading, worker start-up and Ray's connection included); the
three corpora must hold the same series.csv and embeddings.f32 bytes. Ray's overhead per recording: the
driver's time from submitting a recording to having its stored run written, minus the encode as timed in
the actor. Goals: workers 2 ≥ 1.7x workers 1, Ray 2 slots ≥ 1.6x, overhead ≤ 1 s. Random weights: speed only.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

REGIONS = {"entire": (80, 60, 480, 360), "contents": (150, 130, 340, 220)}
PROMPTS = ("vaporization:b", "melting:b", "denaturation:b", "maillard:b")
MODES = {"workers 1": {"workers": 1}, "workers 2": {"workers": 2}, "ray 2 slots": {"ray": "local", "workers": 2}}


def _stored_bytes(corpus: Path) -> dict:
    return {
        p.name: ((p / "series.csv").read_bytes(), (p / "embeddings.f32").read_bytes())
        for p in sorted(corpus.iterdir())
        if p.is_dir()
    }


def scaleout(model_folder: Path, video: Path, recordings: int = 8) -> dict:
    from cookstate.runtime.stored.corpus import encode_corpus, pairs_in, recordings_in
    from cookstate.runtime.stored.encodejob import EncodeSettings
    from cookstate.runtime.towers.preprocess import Region

    settings = EncodeSettings(
        str(model_folder), "int8", 1, tuple(Region(n, *b) for n, b in REGIONS.items()), PROMPTS, 10.0
    )
    result: dict = {"recordings": recordings, "video": str(video), "cores": len(os.sched_getaffinity(0))}
    with tempfile.TemporaryDirectory(prefix="cookstate-scaleout-") as tmp:
        folder = Path(tmp)
        sources = folder / "recordings"
        sources.mkdir()
        for number in range(recordings):
            shutil.copy(video, sources / f"pot{number}.avi")
        stored = {}
        result["loadavg_start"] = list(os.getloadavg())
        for mode, options in MODES.items():
            out = folder / mode.replace(" ", "-")
            summary = encode_corpus(pairs_in(out, recordings_in([sources])), settings, **options)
            assert not summary.failed, summary.failed
            stored[mode] = _stored_bytes(out)
            row = {
                "samples": summary.samples,
                "seconds": round(summary.seconds, 2),
                "samples_per_s": round(summary.samples / summary.seconds, 2),
                "slots": summary.workers,
                **summary.facts,
            }
            overheads = [r["overhead_s"] for r in summary.recordings if "overhead_s" in r]
            if overheads:
                row["overhead_per_recording_s"] = {"median": statistics.median(overheads), "max": max(overheads)}
            result[mode] = row
        result["loadavg_end"] = list(os.getloadavg())
        result["identical"] = all(stored[m] == stored["workers 1"] for m in MODES)
    one = result["workers 1"]["samples_per_s"]
    result["speedup_workers_2"] = round(result["workers 2"]["samples_per_s"] / one, 2)
    result["speedup_ray_2"] = round(result["ray 2 slots"]["samples_per_s"] / one, 2)
    return result


def markdown(result: dict) -> str:
    ray = result["ray 2 slots"]
    overhead = ray.get("overhead_per_recording_s", {})
    rows = [
        f"| {mode} | {result[mode]['samples']} | {result[mode]['seconds']} | {result[mode]['samples_per_s']} | "
        f"{speed} | {goal} |"
        for mode, speed, goal in (
            ("workers 1", "1.00x", ""),
            ("workers 2", f"{result['speedup_workers_2']:.2f}x", "≥ 1.7x"),
            ("ray 2 slots", f"{result['speedup_ray_2']:.2f}x", "≥ 1.6x"),
        )
    ]
    return "\n".join(
        [
            f"## Many recordings: {result['recordings']} recordings, 2 regions, int8, 1 thread per worker "
            "(random weights: speed only)",
            "",
            "| mode | samples | seconds | samples/s | vs workers 1 | goal |",
            "|---|---:|---:|---:|---:|---|",
            *rows,
            "",
            f"Ray: overhead per recording {overhead.get('median')} s median, {overhead.get('max')} s max (goal ≤ 1 s); "
            f"connecting and shipping the model {ray.get('connect_s')} s, leaving {ray.get('shutdown_s')} s. "
            f"Stored runs identical in the three modes: {result['identical']}. Load average "
            f"{result['loadavg_start'][0]:.2f} at start, {result['loadavg_end'][0]:.2f} at the end, "
            f"{result['cores']} cores.",
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    from .assets import cache_dir, ensure_model, ensure_video

    parser = argparse.ArgumentParser(prog="python -m benchmarks.scaleout", description=__doc__)
    parser.add_argument("--seconds", type=int, default=60, help="seconds per recording (10 fps; default 60)")
    parser.add_argument("--recordings", type=int, default=8)
    args = parser.parse_args(argv)
    folder, _ = ensure_model(cache_dir())
    result = scaleout(folder, ensure_video(args.seconds * 10, cache_dir()), args.recordings)
    print(json.dumps(result, indent=2))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
