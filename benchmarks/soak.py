"""Soak: `run --live` on a loopback MJPEG camera for a long time; memory drift, grab-to-score delay, missed ticks.

    python -m benchmarks.soak                  # 30 minutes (the issue's soak)
    python -m benchmarks.soak --minutes 2      # the short form for CI

The benchmark serves the drawn pot itself (benchmarks/mjpeg.py, 640x480 JPEG at 30 fps over HTTP on
127.0.0.1) and runs the runtime's `run` (record_series: VideoSource live, Watcher, series.csv) in a fresh
torch-free child process on it: the random-weight ViT-B-32, int8, two regions (entire pot, contents),
four state changes, 10 Hz, `--timeout` = the soak's length. It reports:

- RSS drift: the child's VmRSS, sampled every second by this process; median of the last 10 % of the run
  minus the median of the first 10 % after warm-up (the first 25 % of the run, at most 60 s). Goal <= 5 MB.
- grab-to-score delay: per sample, from the moment the grabber thread had the frame to the moment its
  scores were written to series.csv (measured in the child around the real source); p50, p99, max.
- ticks missed: ticks k / rate between the first and the last sample that got no frame.

Writes benchmarks/results/soak.json (or --out) and prints a markdown summary; exit 1 when the RSS
drift goal is missed. Weights are random: speed and memory are real, recognition is not measured.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "soak.json"
RATE_HZ = 10.0
CAMERA_FPS = 30.0
RSS_DRIFT_GOAL_MB = 5.0


def _child(url: str, model_dir: str, out_dir: str, seconds: float, delays_path: str) -> int:
    """The run, as `cookstate run MODEL URL --live --int8 --timeout S` does it, timing each sample."""
    import resource

    from cookstate.runtime.frames.sources import VideoSource
    from cookstate.runtime.stored.recording import record_series
    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import Region

    from .framepath import PROMPTS, region_boxes

    delays: list[float] = []

    class TimedSource(VideoSource):
        """The live source itself; on resuming after a sample, the sample has been scored and written."""

        def frames(self, until=None):
            for sample in super().frames(until):
                yield sample
                delays.append(time.monotonic() - (self._grabber.started + sample.t))

    model = Model(model_dir, precision="int8", threads=2)
    regions = [Region(name, *box) for name, box in region_boxes()]
    with TimedSource(url, rate_hz=RATE_HZ, live=True) as source:
        result = record_series(model, source, regions, list(PROMPTS), out_dir, timeout_s=seconds)
    usage = resource.getrusage(resource.RUSAGE_SELF)  # the whole process: decode, grabber, encode, writes
    cpu_s = usage.ru_utime + usage.ru_stime
    report = {"status": result.status, "samples": result.samples, "delays": delays, "cpu_s": cpu_s}
    Path(delays_path).write_text(json.dumps(report))
    return 0 if result.status == "timeout" else 1


def _vm_rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100 * len(ordered)) - 1))]


def answered_ticks(times: list[float], rate_hz: float, camera_fps: float) -> list[int]:
    """The tick each live sample answers: its frame may arrive up to ON_TICK_SHARE_OF_FRAME of the camera's
    frame interval before it."""
    from cookstate.runtime.frames.ticks import ON_TICK_SHARE_OF_FRAME

    early = ON_TICK_SHARE_OF_FRAME * min(1 / camera_fps, 1 / rate_hz)
    return [math.floor((t + early) * rate_hz + 1e-9) for t in times]


def ticks_missed(times: list[float], rate_hz: float, camera_fps: float) -> int:
    """Ticks between the first and the last sample that no sample answered (each sample answers its own)."""
    ticks = answered_ticks(times, rate_hz, camera_fps)
    return sum(max(0, b - a - 1) for a, b in zip(ticks, ticks[1:]))


def rss_drift(samples: list[tuple[float, float]], seconds: float) -> dict:
    """samples: (seconds since start, MB). Drift = median of the last 10 % minus the first 10 % after warm-up."""
    warmup = min(60.0, 0.25 * seconds)
    settled = [(t, mb) for t, mb in samples if t >= warmup]
    if len(settled) < 4:
        return {"warmup_s": warmup, "drift_mb": None}
    span = max(1, len(settled) // 10)
    first = statistics.median(mb for _, mb in settled[:span])
    last = statistics.median(mb for _, mb in settled[-span:])
    return {
        "warmup_s": warmup,
        "after_warmup_mb": round(first, 1),
        "end_mb": round(last, 1),
        "drift_mb": round(last - first, 2),
        "max_mb": round(max(mb for _, mb in samples), 1),
    }


def soak(minutes: float, model_dir: Path, log=lambda m: print(m, file=sys.stderr, flush=True)) -> dict:
    from cookstate.runtime.stored.seriescsv import read_series

    from .environment import machine_info
    from .mjpeg import MjpegServer, pot_frames

    seconds = minutes * 60.0
    with (
        tempfile.TemporaryDirectory(prefix="cookstate-soak-") as scratch,
        MjpegServer(pot_frames(640, 480), fps=CAMERA_FPS) as camera,
    ):
        out_dir, delays_path = Path(scratch) / "run", Path(scratch) / "delays.json"
        command = [sys.executable, "-m", "benchmarks.soak", "--child", camera.url, str(model_dir), str(out_dir)]
        command += [str(seconds), str(delays_path)]
        log(f"cookstate-soak: {minutes:g} min of run --live on {camera.url} (int8, 2 regions, 4 changes, 10 Hz)")
        load_before = os.getloadavg()
        started = time.monotonic()
        child = subprocess.Popen(command, cwd=HERE.parent)
        rss: list[tuple[float, float]] = []
        while child.poll() is None:
            mb = _vm_rss_mb(child.pid)
            if mb is not None:
                rss.append((time.monotonic() - started, mb))
            time.sleep(1.0)
        wall = time.monotonic() - started
        if child.returncode != 0 or not delays_path.is_file():
            raise RuntimeError(f"the soak's run ended with exit {child.returncode}; see its stderr above")
        child_result = json.loads(delays_path.read_text())
        table = read_series(out_dir / "series.csv")
        times = [float(t) for t in next(iter(table.series.values())).t]
        sent = len(camera.sent_at)
    delays_ms = [d * 1000 for d in child_result["delays"]]
    drift = rss_drift(rss, seconds)
    ticks = answered_ticks(times, RATE_HZ, CAMERA_FPS)
    expected_ticks = ticks[-1] - ticks[0] + 1 if ticks else 0
    return {
        "minutes": minutes,
        "wall_s": round(wall, 1),
        "machine": machine_info(),
        "load_average": {"start": [round(v, 2) for v in load_before], "end": [round(v, 2) for v in os.getloadavg()]},
        "camera": {"fps": CAMERA_FPS, "size": [640, 480], "frames_sent": sent},
        "run": {
            "status": child_result["status"],
            "samples": child_result["samples"],
            "rate_hz": RATE_HZ,
            "cpu_ms_per_sample": round(1000 * child_result["cpu_s"] / max(1, child_result["samples"]), 1),
        },
        "rss": drift,
        "rss_goal_mb": RSS_DRIFT_GOAL_MB,
        "rss_goal_met": drift["drift_mb"] is not None and drift["drift_mb"] <= RSS_DRIFT_GOAL_MB,
        "delay_ms": {
            "p50": round(statistics.median(delays_ms), 1),
            "p99": round(_percentile(delays_ms, 99), 1),
            "max": round(max(delays_ms), 1),
            "first_minute_p50": round(statistics.median(delays_ms[: int(60 * RATE_HZ)]), 1),
            "last_minute_p50": round(statistics.median(delays_ms[-int(60 * RATE_HZ) :]), 1),
        },
        "ticks": {"expected": expected_ticks, "scored": len(times), "missed": ticks_missed(times, RATE_HZ, CAMERA_FPS)},
    }


def markdown(result: dict) -> str:
    rss, delay, ticks = result["rss"], result["delay_ms"], result["ticks"]
    verdict = "met" if result["rss_goal_met"] else "NOT met"
    return "\n".join(
        [
            f"## Soak: {result['minutes']:g} min of `run --live` on a loopback MJPEG camera (random weights)",
            "",
            "| measure | value |",
            "|---|---:|",
            f"| RSS after warm-up ({rss['warmup_s']:.0f} s) / at the end, MB | {rss.get('after_warmup_mb')} / "
            f"{rss.get('end_mb')} |",
            f"| RSS drift after warm-up, MB (goal <= {result['rss_goal_mb']:g}: {verdict}) | {rss['drift_mb']} |",
            f"| peak RSS, MB | {rss.get('max_mb')} |",
            f"| grab-to-score delay p50 / p99 / max, ms | {delay['p50']} / {delay['p99']} / {delay['max']} |",
            f"| delay p50, first / last minute, ms | {delay['first_minute_p50']} / {delay['last_minute_p50']} |",
            f"| ticks scored / expected / missed | {ticks['scored']} / {ticks['expected']} / {ticks['missed']} |",
            f"| CPU per sample (whole process, incl. start-up), ms | {result['run']['cpu_ms_per_sample']} |",
            f"| camera frames sent | {result['camera']['frames_sent']} |",
            f"| load average at start / end (1 min) | {result['load_average']['start'][0]} / "
            f"{result['load_average']['end'][0]} |",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        url, model_dir, out_dir, seconds, delays_path = argv[1:6]
        return _child(url, model_dir, out_dir, float(seconds), delays_path)
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.soak", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--minutes", type=float, default=30.0, help="length of the soak (default 30; CI: 2)")
    parser.add_argument("--model", type=Path, help="a model folder (default: the benchmarks' cached ViT-B-32)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"result JSON (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    if not args.minutes > 0:
        parser.error("--minutes must be positive")
    if args.model is None:
        from .assets import ensure_model

        args.model, _ = ensure_model()
    result = soak(args.minutes, args.model)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))
    return 0 if result["rss_goal_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
