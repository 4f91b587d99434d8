"""A light guest on a busy robot PC: CPU per sample and samples kept at 10 Hz, idle and with one core busy.

    python -m benchmarks.guest              # 30 s per configuration and load (~5 min)
    python -m benchmarks.guest --ci         # 5 s each (~1.5 min)
    python -m benchmarks.run [--ci]         # the same, as benchmarks/test_guest.py, into the suite's summary

The benchmark serves the drawn pot itself as a loopback MJPEG camera (benchmarks/mjpeg.py, 640x480 JPEG at
30 fps) and, for each configuration, runs a fresh child process paced at 10 Hz from it:

- runtime int8 at 1, 2 threads and auto: what `cookstate run URL --live --int8 --threads N` runs
  (VideoSource live + record_series: two regions, four state changes, series.csv written per sample);
- the torch + open_clip reference (benchmarks/framepath.ReferencePath, fp32, 2 threads) on the same live
  source (the same grabber thread and tick rule), so only the frame path differs;
- opt-in (`--config proxy-...`): runtime fp32 on four regions, a proxy of the AVX2-only CPU's int8 timing
  (PROXY_CONFIGS) where no such CPU is at hand.

Each configuration runs idle and again while a competing process keeps one core busy (a Python busy loop).
Per run: samples kept per second (10 is every tick), ticks missed, CPU per sample (the child's user+sys
CPU from its first sample to its end, divided by the samples; grabbing all 30 frames/s and decoding the kept
ones included, start-up not; and the whole child's CPU over the samples, start-up included), start-up
(model load, and for auto its measuring), the count auto ended at, its switches and why, and beside each
run the machine's speed at that moment (benchmarks.environment.machine_speed: one-core fp32 matmul GFLOP/s,
read just before the run) and the share of the machine other processes used during it.
Compare rows within one run: these shared machines swing by 2-3x within an hour. Weights are random: speed
is real, recognition is not measured.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "guest.json"
RATE_HZ = 10.0
CAMERA_FPS = 30.0
CONFIGS = {  # name: (engine, threads)
    "runtime-int8-1t": ("runtime", 1),
    "runtime-int8-2t": ("runtime", 2),
    "runtime-int8-auto": ("runtime", "auto"),
    "torch-fp32-2t": ("torch", 2),
}
# Opt-in (--config), for where no AVX2-only CPU is at hand: fp32 on four regions takes ~100 ms a sample at 2 threads
# on the AVX-512 VNNI EPYC, the regime int8 on two regions runs in on the AVX2-only EPYC (94 ms from a file), so
# what a live run does near its tick (late samples, auto's trials) shows here too. A proxy of the timing, not
# that CPU's figures.
PROXY_CONFIGS = {
    "proxy-fp32-4regions-2t": ("proxy", 2),
    "proxy-fp32-4regions-auto": ("proxy", "auto"),
}
ALL_CONFIGS = CONFIGS | PROXY_CONFIGS
LABELS = {
    "runtime-int8-1t": "runtime int8, 1 thread",
    "runtime-int8-2t": "runtime int8, 2 threads",
    "runtime-int8-auto": "runtime int8, auto (default)",
    "torch-fp32-2t": "torch + open_clip fp32, 2 threads",
    "proxy-fp32-4regions-2t": "proxy of AVX2 int8: runtime fp32, 4 regions, 2 threads",
    "proxy-fp32-4regions-auto": "proxy of AVX2 int8: runtime fp32, 4 regions, auto",
}
LOADS = ("idle", "one core busy")
GOALS = {"cpu_ms_per_sample_idle": 35.0, "kept_per_s_loaded": 10.0, "auto_within": 0.10}
BUSY_LOOP = "while True:\n    pass\n"


def _child(engine: str, threads: str, url: str, model_dir: str, seconds: float, report: str) -> int:
    """One paced run on the live camera; writes what it measured to `report` as JSON."""
    from cookstate.runtime.frames.sources import VideoSource

    from .framepath import PROMPTS, region_boxes
    from .soak import ticks_missed

    marks: dict[str, tuple[float, float]] = {}
    stamps: list[float] = []

    class MarkedSource(VideoSource):
        """The live source itself, noting the clocks at the first sample (start-up is over then)."""

        def frames(self, until=None):
            for sample in super().frames(until):
                marks.setdefault("first", (time.monotonic(), time.process_time()))
                stamps.append(sample.t)
                yield sample

    threads_arg = threads if threads == "auto" else int(threads)
    started = (time.monotonic(), time.process_time())
    extra: dict = {}
    if engine in ("runtime", "proxy"):
        from cookstate.runtime.stored.recording import record_series
        from cookstate.runtime.towers.framepath import Model
        from cookstate.runtime.towers.preprocess import Region

        proxy = engine == "proxy"
        model = Model(model_dir, precision="fp32" if proxy else "int8", threads=threads_arg)
        loaded = (time.monotonic(), time.process_time())
        regions = [
            Region(f"{name}{copy or ''}", *box) for copy in range(2 if proxy else 1) for name, box in region_boxes()
        ]
        with tempfile.TemporaryDirectory(prefix="cookstate-guest-") as scratch:
            with MarkedSource(url, rate_hz=RATE_HZ, live=True) as source:
                result = record_series(model, source, regions, list(PROMPTS), Path(scratch) / "run", timeout_s=seconds)
        samples = result.samples
        extra = {
            "threads_chosen": model.threads,
            "threads_reason": model.threads_reason,
            "thread_switches": model.thread_record()["thread_switches"],
            "trial_encodes": model._encoder.trial_encodes,
            "retunes": model._encoder.retunes,
            "auto_timings": [t.__dict__ for t in model._encoder.timings],
            "tune_s": round(model._encoder.tune_s, 3),
        }
    else:
        from .framepath import ReferencePath, folder_text_embeddings

        reference = ReferencePath(None, threads=threads_arg, text_embeddings=folder_text_embeddings(model_dir))
        loaded = (time.monotonic(), time.process_time())
        samples, deadline = 0, time.monotonic() + seconds
        with MarkedSource(url, rate_hz=RATE_HZ, live=True) as source:
            for sample in source.frames(until=deadline):
                reference.score(sample.image, sample.t)
                samples += 1
                if time.monotonic() >= deadline:
                    break
    ended = (time.monotonic(), time.process_time())
    first = marks.get("first", ended)
    window = ended[0] - first[0]
    Path(report).write_text(
        json.dumps(
            {
                "samples": samples,
                "window_s": round(window, 2),
                "kept_per_s": round(samples / window, 2) if window > 0 else None,
                "ticks_missed": ticks_missed(stamps, RATE_HZ, CAMERA_FPS),
                "cpu_ms_per_sample": round(1e3 * (ended[1] - first[1]) / samples, 1) if samples else None,
                "cpu_per_wall": round((ended[1] - first[1]) / window, 2) if window > 0 else None,
                "startup_s": round(loaded[0] - started[0], 2),
                "startup_cpu_s": round(loaded[1] - started[1], 2),
                **extra,
            }
        )
    )
    return 0


def _busy_ticks() -> tuple[int, int] | None:
    """Machine-wide (busy, total) CPU ticks from /proc/stat."""
    try:
        with open("/proc/stat", encoding="ascii") as handle:
            fields = [int(v) for v in handle.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + fields[4]
    return sum(fields) - idle, sum(fields)


def measure(name: str, url: str, model_dir: Path, seconds: float) -> dict:
    """One configuration in a fresh child; adds the share of the machine others used while it ran."""
    engine, threads = ALL_CONFIGS[name]
    with tempfile.TemporaryDirectory(prefix="cookstate-guest-") as scratch:
        report = Path(scratch) / "report.json"
        command = [sys.executable, "-m", "benchmarks.guest", "--child", engine, str(threads), url, str(model_dir)]
        before = _busy_ticks()
        child = subprocess.Popen([*command, str(seconds), str(report)], cwd=HERE.parent)
        _, status, usage = os.wait4(child.pid, 0)
        after = _busy_ticks()
        child.returncode = os.waitstatus_to_exitcode(status)
        if child.returncode != 0 or not report.is_file():
            raise RuntimeError(f"the guest run {name} ended with exit {child.returncode}; see its stderr above")
        row = json.loads(report.read_text())
    row["cpu_s_whole_process"] = round(usage.ru_utime + usage.ru_stime, 2)
    if row["samples"]:  # start-up included: interpreter, imports, model load and, for auto, its measuring
        row["cpu_ms_per_sample_with_startup"] = round(1e3 * (usage.ru_utime + usage.ru_stime) / row["samples"], 1)
    if before and after and after[1] > before[1]:
        hz = os.sysconf("SC_CLK_TCK")
        others = (after[0] - before[0]) - (usage.ru_utime + usage.ru_stime) * hz
        row["others_busy_pct"] = round(max(0.0, others / (after[1] - before[1])) * 100, 1)
    return row


def guest(
    seconds: float,
    model_dir: Path,
    configs=tuple(CONFIGS),
    log=lambda m: print(m, file=sys.stderr, flush=True),
    loads=LOADS,
    rounds: int = 1,
) -> dict:
    """Each configuration `rounds` times per load, in turns (the order rotated each round), so that the
    machine's drift (these shared hosts swing 2x within minutes) falls on every configuration alike; the
    verdicts compare medians over the rounds."""
    from .environment import machine_info, machine_speed
    from .mjpeg import MjpegServer, pot_frames

    rows = []
    load_start = os.getloadavg()
    with MjpegServer(pot_frames(640, 480), fps=CAMERA_FPS) as camera:
        for load in loads:
            hog = subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) if load != "idle" else None
            try:
                for number in range(rounds):
                    turn = configs[number % len(configs) :] + configs[: number % len(configs)]
                    for name in turn:
                        speed = machine_speed()
                        log(
                            f"cookstate-guest: {name}, {load}, round {number + 1}/{rounds}, {seconds:g} s "
                            f"(machine {speed} GFLOP/s one-core matmul)"
                        )
                        row = {"config": name, "label": LABELS[name], "load": load, "machine_gflops": speed}
                        row.update(measure(name, camera.url, model_dir, seconds), round=number + 1)
                        rows.append(row)
            finally:
                if hog is not None:
                    hog.kill()
                    hog.wait()
    return {
        "seconds_per_run": seconds,
        "rounds": rounds,
        "rate_hz": RATE_HZ,
        "camera": {"fps": CAMERA_FPS, "size": [640, 480], "transport": "MJPEG over loopback HTTP"},
        "work": "int8 (torch, proxy-*: fp32), 2 regions (proxy-*: 4), 4 state changes, series.csv per sample",
        "competitor": "one Python busy loop (keeps one core busy)",
        "machine": machine_info(),
        "load_average": {"start": [round(v, 2) for v in load_start], "end": [round(v, 2) for v in os.getloadavg()]},
        "rows": rows,
        "verdicts": verdicts(rows),
    }


def verdicts(rows: list[dict]) -> list[dict]:
    """The issue's goals, measured in this run (None where a row is missing)."""

    def get(name, load, key):
        """The median over the rounds (None where no round measured it)."""
        values = [r[key] for r in rows if r["config"] == name and r["load"] == load and r.get(key) is not None]
        return round(statistics.median(values), 2) if values else None

    out = []
    cpu = get("runtime-int8-auto", "idle", "cpu_ms_per_sample")
    out.append(
        {
            "goal": f"<= {GOALS['cpu_ms_per_sample_idle']:g} CPU-ms per sample, int8, idle (auto)",
            "measured": cpu,
            "met": None if cpu is None else cpu <= GOALS["cpu_ms_per_sample_idle"],
        }
    )
    kept = get("runtime-int8-auto", "one core busy", "kept_per_s")
    out.append(
        {
            "goal": "10 Hz held with one core busy (auto; >= 9.8 samples/s)",
            "measured": kept,
            "met": None if kept is None else kept >= 0.98 * GOALS["kept_per_s_loaded"],
        }
    )
    fixed_names = ("runtime-int8-1t", "runtime-int8-2t")
    for load in LOADS:
        fixed = [get(n, load, "kept_per_s") for n in fixed_names]
        auto = get("runtime-int8-auto", load, "kept_per_s")
        best = max((f for f in fixed if f is not None), default=None)
        ok = None if auto is None or best is None else auto >= (1 - GOALS["auto_within"]) * best
        out.append(
            {
                "goal": f"auto within 10 % of the best fixed count, samples kept per second ({load})",
                "measured": None if ok is None else f"{auto} vs {best}",
                "met": ok,
            }
        )
        # CPU: the best fixed count among those that kept the pace (within 2 % of the most samples kept)
        keeping = [n for n, k in zip(fixed_names, fixed) if k is not None and best and k >= 0.98 * best]
        for key, what in (("cpu_ms_per_sample", "excluded"), ("cpu_ms_per_sample_with_startup", "included")):
            cpus = [(get(n, load, key), n) for n in keeping if get(n, load, key) is not None]
            cpu_auto = get("runtime-int8-auto", load, key)
            if not cpus or cpu_auto is None:
                continue
            cheapest, name = min(cpus)
            out.append(
                {
                    "goal": f"auto within 10 % of the best fixed count, CPU-ms per sample, start-up {what} ({load})",
                    "measured": f"{cpu_auto} vs {cheapest} ({LABELS[name].split(', ')[1]})",
                    "met": cpu_auto <= (1 + GOALS["auto_within"]) * cheapest,
                }
            )
    return out


def _cell(value) -> str:
    return "–" if value is None else str(value)


def markdown(result: dict) -> str:
    machine = result["machine"]
    lines = [
        f"## A light guest: 10 Hz from a live camera, idle and with one core busy ({result['seconds_per_run']:g} s "
        f"per run, {result.get('rounds', 1)} round(s) in turns, random weights; goals on the medians)",
        "",
        f"- {machine.get('cpu')}, {machine.get('cores')} cores ({machine.get('cores_usable')} usable); load average "
        f"{result['load_average']['start'][0]} at start, {result['load_average']['end'][0]} at end",
        f"- source: the drawn pot, 640x480 MJPEG at {result['camera']['fps']:g} fps over loopback HTTP, sampled at "
        f"{result['rate_hz']:g} Hz; work: {result['work']}; competitor: {result['competitor']}",
        "- CPU per sample: the child's user+sys CPU from its first sample to its end over the samples (the "
        "grabber takes every camera frame and decodes the kept ones; start-up excluded); with start-up: the whole "
        "child process (interpreter, imports, model load, auto's measuring) over the samples. Machine: one-core fp32 "
        "matmul GFLOP/s just before the run. Others: share of all cores other processes used during the run "
        "(the competitor, the camera server, anything else).",
        "",
        "| configuration | load | samples/s | ticks missed | CPU-ms/sample | with start-up | threads | start-up s "
        "| machine GFLOP/s | others % |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in result["rows"]:
        threads = row.get("threads_chosen", ALL_CONFIGS[row["config"]][1])
        if row["config"].endswith("auto"):
            switches = " ".join(f"{s['from']}→{s['to']} at {s['t']} s" for s in row.get("thread_switches", []))
            threads = f"auto → {threads}" + (f" ({switches})" if switches else "")
        lines.append(
            f"| {row['label']} | {row['load']} | {_cell(row.get('kept_per_s'))} | {_cell(row.get('ticks_missed'))} "
            f"| {_cell(row.get('cpu_ms_per_sample'))} | {_cell(row.get('cpu_ms_per_sample_with_startup'))} "
            f"| {threads} | {_cell(row.get('startup_s'))} "
            f"| {_cell(row.get('machine_gflops'))} | {_cell(row.get('others_busy_pct'))} |"
        )
    for row in result["rows"]:
        if row.get("threads_reason") and row["config"].endswith("auto"):
            lines.append(f"\n- auto ({row['load']}): {row['threads_reason']}")
    lines += ["", "| goal | measured | met |", "|---|---|---|"]
    for row in result["verdicts"]:
        met = {True: "yes", False: "**no**", None: "–"}[row["met"]]
        lines.append(f"| {row['goal']} | {_cell(row['measured'])} | {met} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        engine, threads, url, model_dir, seconds, report = argv[1:7]
        return _child(engine, threads, url, model_dir, float(seconds), report)
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.guest", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--ci", action="store_true", help="short form: 5 s per run")
    parser.add_argument("--seconds", type=float, help="seconds per configuration and load (default 30; --ci 5)")
    parser.add_argument(
        "--config", action="append", choices=list(ALL_CONFIGS), help="only these (repeatable); proxy-*: opt-in"
    )
    parser.add_argument("--load", action="append", choices=list(LOADS), help="only these loads (repeatable)")
    parser.add_argument("--model", type=Path, help="a model folder (default: the benchmarks' cached ViT-B-32)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"result JSON (default {DEFAULT_OUT})")
    parser.add_argument("--rounds", type=int, default=1, help="runs of each configuration, in turns (medians)")
    args = parser.parse_args(argv)
    seconds = args.seconds or (5.0 if args.ci else 30.0)
    if not seconds > 0:
        parser.error("--seconds must be positive")
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    if args.model is None:
        from .assets import ensure_model

        args.model, _ = ensure_model()
    result = guest(
        seconds, args.model, tuple(args.config or CONFIGS), loads=tuple(args.load or LOADS), rounds=args.rounds
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
