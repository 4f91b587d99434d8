"""Cold start (process start to first score) and peak RSS (ru_maxrss), each in a fresh subprocess.

Peak RSS is the child's VmHWM (its own address space's high-water mark, in MiB): Linux carries the
parent's high-water mark into a forked child's ru_maxrss, and this parent holds torch (~2 GB), so
ru_maxrss is recorded but not used; VmHWM equals ru_maxrss of the child started from a shell.

The child is benchmarks/framepath.py run as a script: it imports what its engine needs, loads the
model, scores the first frame of the video, scores `--bench-rss-frames` frames in all, and reports
its time stamps, ru_maxrss and which of torch / torchvision / open_clip it imported. The torch-free
runtime child asserts that torch is not in sys.modules; this test checks it again.
The pytest-benchmark timing of these entries is spawn-to-exit; the summary uses spawn-to-first-score.
Each child starts with an empty cache folder, so an int8 child's start includes the int8 check on this CPU.
Random weights: the speed is real, recognition is not measured.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import pytest

from . import framepath

CONFIGS = [
    ("runtime", "int8", 2),
    ("runtime", "int8", 1),
    ("runtime", "fp32", 2),
    ("runtime", "fp32", 1),
    ("torch", "fp32", 2),
]
MARK = "COOKSTATE_BENCH "


def spawn(engine: str, precision: str, threads: int, folder, video, frames: int) -> dict:
    command = [
        sys.executable,
        framepath.__file__,
        "--engine",
        engine,
        "--precision",
        precision,
        "--threads",
        str(threads),
        "--model",
        str(folder),
        "--video",
        str(video),
        "--frames",
        str(frames),
    ]
    # an empty cache folder: each start is the first on this CPU, so an int8 start includes its check on this
    # CPU (imageencoder.py; later starts read the cached verdict and skip it)
    with tempfile.TemporaryDirectory(prefix="cookstate-bench-cache-") as cache:
        start = time.time()
        env = {**os.environ, "COOKSTATE_CACHE_DIR": cache}
        result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
    ended = time.time()
    assert result.returncode == 0, f"cold-start child failed ({result.returncode}):\n{result.stderr[-3000:]}"
    lines = [line for line in result.stdout.splitlines() if line.startswith(MARK)]
    assert lines, f"cold-start child printed no result:\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    report = json.loads(lines[-1][len(MARK) :])
    stamps = report["stamps"]
    return {
        "cold_start_s": stamps["first_score"] - start,
        "interpreter_s": stamps["main"] - start,
        "imports_s": stamps["imported"] - stamps["main"],
        "load_s": stamps["loaded"] - stamps["imported"],
        "first_frame_s": stamps["first_score"] - stamps["loaded"],
        "spawn_to_exit_s": ended - start,
        "peak_rss_mb": report["peak_rss_mb"],  # VmHWM: see framepath._vm_hwm_mb
        "ru_maxrss_mb": report["ru_maxrss_mb"],  # inflated by this (torch-holding) parent; not used
        "frames": report["frames"],
        "torch_modules_imported": report["torch_modules_imported"],
    }


@pytest.mark.benchmark(group="cold start: fresh process, spawn to exit (s)")
@pytest.mark.parametrize("engine,precision,threads", CONFIGS, ids=[f"{e}-{p}-{t}t" for e, p, t in CONFIGS])
def test_cold_start(benchmark, bench_model, bench_video, bench_settings, engine, precision, threads):
    runs = []

    def once():
        runs.append(spawn(engine, precision, threads, bench_model, bench_video, bench_settings["rss_frames"]))

    benchmark.pedantic(once, rounds=bench_settings["cold_runs"], iterations=1, warmup_rounds=0)
    if engine == "runtime":
        for run in runs:
            assert run["torch_modules_imported"] == [], (
                f"the torch-free runtime imported {run['torch_modules_imported']}"
            )
    else:
        assert "torch" in runs[0]["torch_modules_imported"]
    benchmark.extra_info.update(
        kind="cold_start",
        config=f"{engine}-{precision}-{threads}t",
        engine=engine,
        precision=precision,
        threads=threads,
        runs=[{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in runs],
        cold_start_s=statistics.median(r["cold_start_s"] for r in runs),
        peak_rss_mb=max(r["peak_rss_mb"] for r in runs),
        torch_free=all(not r["torch_modules_imported"] for r in runs),
        rss_frames=bench_settings["rss_frames"],
    )
