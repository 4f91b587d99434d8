"""CPU an unwatched region costs the ROS node, and what skipping it saves (Monitor.feed with skip_unwatched).

    python -m benchmarks.unwatched MODEL_DIR [--samples 40] [--int8]

Two regions of a 640x480 frame, one watched by a recogniser: each sample's process CPU time (user+sys) with
both encoded (the node while ~scores, ~sma or ~debug_image is subscribed) and with the unwatched one skipped
(the node otherwise), in turn; medians. One onnxruntime thread, so the count is CPU, not a wall time that
spare cores hide.
Weights may be random: this measures speed, not recognition.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from benchmarks.environment import machine_info
from cookstate.runtime.method.recognizer import Recognizer
from cookstate.runtime.robot.monitor import Monitor
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region

EPOCH_NS = 1_765_000_000 * 10**9


def cpu_per_sample(monitor: Monitor, frame: np.ndarray, samples: int) -> tuple[list[float], list[float]]:
    """CPU seconds of each sample, both regions encoded and the unwatched skipped, in turn (a busy machine's
    noise falls on both alike)."""
    both: list[float] = []
    skipped: list[float] = []
    for k in range(2 * samples):
        ticket = monitor.offer(EPOCH_NS + k * 10**8, 0)
        began = time.process_time()
        monitor.feed(ticket, frame, skip_unwatched=bool(k % 2))
        (skipped if k % 2 else both).append(time.process_time() - began)
    return both, skipped


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model_dir")
    parser.add_argument("--samples", type=int, default=40)
    parser.add_argument("--int8", action="store_true")
    args = parser.parse_args()
    model = Model(args.model_dir, precision="int8" if args.int8 else "fp32", threads=1)
    pot, lid = Region("pot", 40, 40, 320, 240), Region("lid", 300, 200, 300, 240)
    recognizer = Recognizer(threshold=2.0, region="pot", prompt="melting:b", box=pot.box)
    monitor = Monitor(model, [recognizer], [pot, lid], [], rate_hz=10)
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    cpu_per_sample(monitor, frame, 3)  # warm-up
    monitor.arm()
    both, skipped = cpu_per_sample(monitor, frame, args.samples)
    both_ms, skipped_ms = statistics.median(both) * 1e3, statistics.median(skipped) * 1e3
    print(json.dumps({
        "machine": machine_info(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "model": args.model_dir, "precision": model.precision, "samples": args.samples,
        "cpu_ms_per_sample_both_encoded": round(both_ms, 2),
        "cpu_ms_per_sample_unwatched_skipped": round(skipped_ms, 2),
        "saved_share": round(1 - skipped_ms / both_ms, 3),
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
