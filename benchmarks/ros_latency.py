"""The ROS node against a real roscore: delay from a frame to its state message, over time; CPU per sample.

    python -m benchmarks.ros_latency            # full: 60 s of 640x480 JPEG, then 5 min of 1920x1080 JPEG, 30 Hz
    python -m benchmarks.ros_latency --ci       # short: 20 s and 30 s

The node (`cookstate ros`, int8 random-weight ViT-B-32, one region, compressed transport) runs in its own
process. This process publishes JPEG frames at 30 Hz whose header stamp is the wall-clock time of sending, and
re-arms the node (~start) twice a second; a recogniser with threshold 0 fires on the first sample after each
arming, so every arming gives one state message. Delay = arrival of the ~event message (published right after
the state message, carrying the frame's stamp) minus the stamp: sending, transport, decode, encode and
publishing together. CPU per sample = the node's user+sys time over the phase / the ~scores messages in it.
Weights are random: this measures speed, not recognition. Writes benchmarks/results/ros_latency.json.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from .assets import ensure_model
from .roscore import private_roscore

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "ros_latency.json"
GOAL_MEDIAN_MS = 100.0


def _jpegs(width: int, height: int, count: int = 30) -> list[bytes]:
    from cookstate.runtime.frames.drawnpot import draw_pot_frame

    rng = np.random.default_rng(0)
    frames = [cv2.resize(draw_pot_frame(8.0 + k / 30, rng), (width, height)) for k in range(count)]
    return [cv2.imencode(".jpg", frame)[1].tobytes() for frame in frames]


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _phase(node_pid: int, width: int, height: int, seconds: float, log) -> dict:
    import rospy
    from sensor_msgs.msg import CompressedImage
    from std_msgs.msg import Float32MultiArray, String
    from std_srvs.srv import Trigger

    delays: list[tuple[float, float]] = []  # (seconds into the phase, delay ms)
    scores = [0]
    started = time.time()

    def on_event(message) -> None:
        arrived = time.time()
        delays.append((arrived - started, (arrived - json.loads(message.data)["stamp"]) * 1000.0))

    def on_scores(_message) -> None:
        scores[0] += 1

    subscribers = [
        rospy.Subscriber("/cookstate/event", String, on_event, queue_size=100),
        rospy.Subscriber("/cookstate/scores", Float32MultiArray, on_scores, queue_size=100),
    ]
    publisher = rospy.Publisher("/camera/rgb/image_rect_color/compressed", CompressedImage, queue_size=1)
    while publisher.get_num_connections() == 0 or any(s.get_num_connections() == 0 for s in subscribers):
        time.sleep(0.05)
    rearm = rospy.ServiceProxy("/cookstate/start", Trigger)
    jpegs = _jpegs(width, height)
    done = threading.Event()

    def rearm_loop() -> None:
        while not done.wait(0.5):
            rearm()

    threading.Thread(target=rearm_loop, daemon=True).start()
    cpu_before, scores[0] = _cpu_seconds(node_pid), 0
    sent, period, next_send = 0, 1 / 30, time.monotonic()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        message = CompressedImage(format="jpeg", data=jpegs[sent % len(jpegs)])
        message.header.stamp = rospy.Time.from_sec(time.time())
        publisher.publish(message)
        sent += 1
        next_send += period
        time.sleep(max(0.0, next_send - time.monotonic()))
    done.set()
    time.sleep(0.5)
    cpu = _cpu_seconds(node_pid) - cpu_before
    for subscriber in subscribers:
        subscriber.unregister()
    values = [d for _, d in delays]
    minutes = {}
    for at, delay in delays:
        minutes.setdefault(int(at // 60), []).append(delay)
    result = {
        "frame": f"{width}x{height} JPEG",
        "seconds": seconds,
        "frames_sent": sent,
        "samples_scored": scores[0],
        "state_messages": len(values),
        "delay_ms_median": statistics.median(values) if values else None,
        "delay_ms_p90": float(np.percentile(values, 90)) if values else None,
        "delay_ms_max": max(values) if values else None,
        "delay_ms_median_by_minute": {m: statistics.median(v) for m, v in sorted(minutes.items())},
        "cpu_ms_per_sample": 1000.0 * cpu / scores[0] if scores[0] else None,
    }
    log(
        f"{result['frame']}: {len(values)} state messages, delay median {result['delay_ms_median']:.1f} ms, "
        f"p90 {result['delay_ms_p90']:.1f} ms; {scores[0]} samples, CPU {result['cpu_ms_per_sample']:.1f} ms/sample"
    )
    return result


def run(small_s: float, large_s: float, log=lambda m: print(m, file=sys.stderr, flush=True)) -> dict:
    import rospy

    model_dir, _ = ensure_model(log=log)
    with tempfile.TemporaryDirectory(prefix="cookstate-ros-bench-") as scratch:
        from cookstate.runtime.method.recognizer import Recognizer

        recognizer = Path(scratch) / "fires.json"
        # fires on the first sample after each arming (full_window off: not only once a window is full)
        Recognizer(threshold=0.0, full_window=False, region="pot", prompt="vaporization:b").save(recognizer)
        with private_roscore(Path(scratch)) as env:
            rospy.init_node("cookstate_bench", anonymous=True, disable_signals=True)
            results = {}
            for name, (width, height, seconds) in {
                "640x480": (640, 480, small_s),
                "1920x1080": (1920, 1080, large_s),
            }.items():
                x, y, w, h = width // 8, height // 8, width * 3 // 4, height * 3 // 4
                command = [sys.executable, "-m", "cookstate.cli", "ros", str(model_dir)]
                command += ["--recognizer", str(recognizer), "--region", f"pot={x},{y},{w},{h}", "--int8"]
                command += ["--transport", "compressed", "image:=/camera/rgb/image_rect_color"]
                node_log = Path(scratch) / f"node-{name}.log"
                with open(node_log, "w") as output:
                    node = subprocess.Popen(command, env=env, stdout=output, stderr=subprocess.STDOUT)
                try:
                    try:
                        rospy.wait_for_service("/cookstate/start", timeout=120)
                    except rospy.ROSException:
                        raise RuntimeError(f"the node did not come up:\n{node_log.read_text()}") from None
                    results[name] = _phase(node.pid, width, height, seconds, log)
                finally:
                    node.send_signal(signal.SIGTERM)
                    node.wait(timeout=30)
    return {"weights": "random (speed only, not recognition)", "goal_median_ms": GOAL_MEDIAN_MS, **results}


def markdown(result: dict) -> str:
    lines = [
        "| frames in (30 Hz) | seconds | state messages | delay median ms | p90 ms | max ms | CPU ms/sample |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name in ("640x480", "1920x1080"):
        r = result[name]
        lines.append(
            f"| {r['frame']} | {r['seconds']:.0f} | {r['state_messages']} | {r['delay_ms_median']:.1f} | "
            f"{r['delay_ms_p90']:.1f} | {r['delay_ms_max']:.1f} | {r['cpu_ms_per_sample']:.1f} |"
        )
    by_minute = result["1920x1080"]["delay_ms_median_by_minute"]
    lines.append("")
    lines.append(
        "1920x1080 delay median by minute (flat = no backlog): " + ", ".join(f"{v:.1f}" for v in by_minute.values())
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.ros_latency", description=__doc__.split("\n")[0])
    parser.add_argument("--ci", action="store_true", help="short form: 20 s and 30 s")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    result = run(20.0, 30.0) if args.ci else run(60.0, 300.0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))
    median = result["640x480"]["delay_ms_median"]
    if median is None or median > GOAL_MEDIAN_MS:
        print(f"FAILED: median delay {median} ms for 640x480 > {GOAL_MEDIAN_MS} ms", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
