"""The machine and the versions a benchmark ran on (read without importing torch)."""

from __future__ import annotations

import os
import platform
import sys
import time
from importlib import metadata

PACKAGES = (
    "cookstate",
    "numpy",
    "onnxruntime",
    "opencv-python-headless",
    "pillow",
    "torch",
    "torchvision",
    "open_clip_torch",
    "onnx",
    "scikit-image",
    "pytest",
    "pytest-benchmark",
)


def _memory_gb() -> float | None:
    try:
        with open("/proc/meminfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 1024 / 1024, 1)
    except OSError:
        pass
    return None


def machine_info() -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    from cookstate.runtime.towers.cpu import this_cpu

    from .cpuidmask import MASK_ENV, MASK_NOTE

    masked = os.environ.get(MASK_ENV)  # /proc/cpuinfo still names the features the mask hides from the kernels
    return {
        # the model, cores and vector features: beside every figure
        "cpu": this_cpu().describe() + (f" -- {MASK_NOTE}" if masked else ""),
        "cpuid_mask": masked,
        "cpu_model": this_cpu().model,
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "memory_gb": _memory_gb(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
    }


def versions() -> dict:
    found = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found


def cpu_sample() -> dict:
    """Machine-wide busy/total CPU ticks (/proc/stat), this process's CPU seconds and the wall clock."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_SELF)
    sample = {"self_cpu_s": usage.ru_utime + usage.ru_stime, "wall_s": time.perf_counter()}
    try:
        with open("/proc/stat", encoding="ascii") as handle:
            fields = [int(v) for v in handle.readline().split()[1:]]
        idle = fields[3] + fields[4]
        sample["busy_ticks"], sample["total_ticks"] = sum(fields[:8]) - idle, sum(fields[:8])
    except (OSError, ValueError, IndexError):
        pass
    return sample


def contention(before: dict, after: dict) -> dict:
    """How busy the machine was with other processes between two samples, and this process's CPU use."""
    wall = after["wall_s"] - before["wall_s"]
    own = after["self_cpu_s"] - before["self_cpu_s"]
    result = {"self_cpu_per_wall": round(own / wall, 2) if wall > 0 else None}
    if "total_ticks" in before and "total_ticks" in after:
        total = after["total_ticks"] - before["total_ticks"]
        busy = after["busy_ticks"] - before["busy_ticks"]
        hz = os.sysconf("SC_CLK_TCK")
        if total > 0:
            result["others_busy_pct"] = round(max(0.0, (busy - own * hz) / total) * 100, 1)
    return result


_MATMUL_PROBE = """
import sys, time
import numpy as np
size, seconds = 512, float(sys.argv[1])
a = np.random.default_rng(0).standard_normal((size, size)).astype(np.float32)
a @ a
runs, started = 0, time.perf_counter()
while time.perf_counter() - started < seconds:
    a @ a
    runs += 1
print(2 * size**3 * runs / (time.perf_counter() - started) / 1e9)
"""


def machine_speed(seconds: float = 0.3) -> float | None:
    """The machine's speed now: GFLOP/s of a one-thread float32 512x512 matmul in a fresh process. These
    shared machines swing by 2-3x within an hour, so each timing is reported beside this reading."""
    import subprocess

    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    try:
        done = subprocess.run(
            [sys.executable, "-c", _MATMUL_PROBE, str(seconds)], capture_output=True, text=True, env=env, timeout=60
        )
        return round(float(done.stdout.strip()), 1)
    except (subprocess.SubprocessError, ValueError):
        return None
