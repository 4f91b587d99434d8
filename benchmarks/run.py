"""One command for the whole benchmark: pytest-benchmark run + JSON summary + markdown table.

    python -m benchmarks.run                 # full: 200 frames per configuration, 3 cold starts each,
                                             # 30 s per live 10 Hz guest run (benchmarks/guest.py)
    python -m benchmarks.run --ci            # CI: 20 frames, 1 cold start, 5 s guest runs; fails under 10 fps
                                             # (int8, 2t)
    python -m benchmarks.run --frames 100 --out /tmp/bench.json [-- -k int8]

Run from the repository root. Writes SUMMARY.json, SUMMARY.md and the raw pytest-benchmark JSON
(SUMMARY.raw.json); prints the markdown to stdout. Exit status: 1 when the gate fails, else pytest's.
The random-weight ViT-B-32 model folder is cached in $COOKSTATE_BENCH_CACHE (default
~/.cache/cookstate-bench). Weights are random: speed is real, recognition is not measured.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import summarize

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "summary.json"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.run", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--ci",
        action="store_true",
        help="short form: 20 frames, 1 cold start, 5 breakdown frames, 5 s guest runs, 10 new sentence pairs",
    )
    parser.add_argument("--frames", type=int, help="timed frames per configuration (default 200; --ci 20)")
    parser.add_argument(
        "--cold-runs", type=int, help="fresh processes per cold-start configuration (default 3; --ci 1)"
    )
    parser.add_argument(
        "--gate-fps",
        type=float,
        default=10.0,
        help="fail when runtime int8, 2 regions, 2 threads is under this many frames/s (default 10)",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"summary JSON (default {DEFAULT_OUT})")
    parser.add_argument("pytest_args", nargs=argparse.REMAINDER, help="after --: extra pytest arguments")
    args = parser.parse_args(argv)

    # --ci: the gate is a median, of 20 frames after 5 warm-up ones (last CI run, 30 frames: int8 2t median
    # 62.5 ms against the gate's 100 ms); each fp32 or torch frame costs ~0.25 s, 10 fewer save ~10 s.
    frames = args.frames or (20 if args.ci else 200)
    cold_runs = args.cold_runs or (1 if args.ci else 3)
    breakdown = 5 if args.ci else 30
    guest_seconds = 5 if args.ci else 30  # benchmarks.guest: per configuration and load
    lab_pairs = 10 if args.ci else 200  # benchmarks.lab: new sentence pairs through the text tower (5x for RSS)
    corpus_seconds = 5 if args.ci else 60  # benchmarks.scaleout: seconds of each of its 8 recordings
    raw = args.out.with_suffix(".raw.json")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if raw.exists():
        raw.unlink()
    extra = [a for a in args.pytest_args if a != "--"]

    import pytest

    rc = pytest.main(
        [
            str(HERE),
            "-p",
            "no:cacheprovider",
            f"--benchmark-json={raw}",
            f"--bench-frames={frames}",
            f"--bench-cold-runs={cold_runs}",
            f"--bench-breakdown-frames={breakdown}",
            f"--bench-gate-fps={args.gate_fps}",
            f"--bench-guest-seconds={guest_seconds}",
            f"--bench-lab-pairs={lab_pairs}",
            f"--bench-corpus-seconds={corpus_seconds}",
            "--benchmark-columns=min,median,mean,max,rounds",
            "--benchmark-sort=fullname",
            *extra,
        ]
    )
    if not raw.exists():
        print(f"benchmarks: pytest wrote no {raw} (exit {rc})", file=sys.stderr)
        return int(rc) or 1
    summary = summarize.summarize(json.loads(raw.read_text(encoding="utf-8")))
    summarize.write(summary, args.out)
    print()
    print(summarize.markdown(summary))
    print(f"summary: {args.out} ({args.out.with_suffix('.md').name}); raw pytest-benchmark JSON: {raw}")
    if summary["gate"]["passed"] is False:
        return 1
    return int(rc)


if __name__ == "__main__":
    sys.exit(main())
