"""A ROS node against real middleware: delay from a frame to its state message, over time; CPU per sample.

    python -m benchmarks.ros_latency            # full: 60 s of 640x480 JPEG, then 5 min of 1920x1080 JPEG, 30 Hz
    python -m benchmarks.ros_latency --ci       # short: 15 s and 10 s
    .venv-ros2/bin/python -m benchmarks.ros_latency --ros2 --ci    # the ROS 2 node, in the venv of ROS 2's wheels

The ROS 1 node runs against a private roscore. The ROS 2 node (`--ros2`) runs with discovery on localhost and a
ROS_DOMAIN_ID of the benchmark's own, set here for this process and the node (never by the node itself).
The node (`cookstate ros` or `cookstate ros2`, int8 random-weight ViT-B-32, one region, compressed transport) runs
in its own process. This process publishes JPEG frames at 30 Hz whose header stamp is the wall-clock time of
sending, and re-arms the node (~start) twice a second; a recogniser with threshold 0 fires on the first sample
after each arming, so every arming gives one state message. Delay = arrival of the ~event message (published right after
the state message, carrying the frame's stamp) minus the stamp: sending, transport, decode, encode and
publishing together. CPU per sample = the node's user+sys time over the phase / the ~scores messages in it.
Weights are random: this measures speed, not recognition. Writes benchmarks/results/ros_latency.json
(ros2_latency.json with --ros2).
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
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from .assets import ensure_model
from .roscore import private_roscore

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "ros_latency.json"
GOAL_MEDIAN_MS = 100.0
# --ci: seconds of the 640x480 phase (its median delay is the gate: over ~30 state messages, 2 a second) and of the
# 1080p one (informational there: that the node keeps up with 1080p frames; the minute-by-minute backlog needs the
# full form). 20 s and 30 s before: 25 s of CI time a node, fixed on every CPU.
CI_SECONDS = (15.0, 10.0)


def _jpegs(width: int, height: int, count: int = 30) -> list[bytes]:
    from cookstate.runtime.frames.drawnpot import draw_pot_frame

    rng = np.random.default_rng(0)
    frames = [cv2.resize(draw_pot_frame(8.0 + k / 30, rng), (width, height)) for k in range(count)]
    return [cv2.imencode(".jpg", frame)[1].tobytes() for frame in frames]


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Ros1Link:
    """The benchmark's ends of the ROS 1 node: rospy subscribers, a publisher, the ~start service."""

    def __init__(self):
        import rospy
        from sensor_msgs.msg import CompressedImage
        from std_srvs.srv import Trigger

        self.rospy, self.CompressedImage = rospy, CompressedImage
        self.trigger = Trigger
        self.ends: list = []

    command = "ros"

    @staticmethod
    def remap_image(topic: str) -> list[str]:
        return [f"image:={topic}"]

    def wait_for_node(self, timeout_s: float) -> bool:
        try:
            self.rospy.wait_for_service("/cookstate/start", timeout=timeout_s)
            return True
        except self.rospy.ROSException:
            return False

    def subscribe(self, topic: str, message_class, callback) -> None:
        self.ends.append(self.rospy.Subscriber(topic, message_class, callback, queue_size=100))

    def publisher(self, topic: str):
        self.ends.append(self.rospy.Publisher(topic, self.CompressedImage, queue_size=1))
        return self.ends[-1]

    def connected(self) -> bool:
        return all(end.get_num_connections() > 0 for end in self.ends)

    def rearmer(self):
        return self.rospy.ServiceProxy("/cookstate/start", self.trigger)

    def stamp(self, message, seconds: float) -> None:
        message.header.stamp = self.rospy.Time.from_sec(seconds)

    def close(self) -> None:
        for end in self.ends:
            end.unregister()
        self.ends = []


class Ros2Link:
    """The benchmark's ends of the ROS 2 node: an rclpy node of this process, spun in a thread of its own."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CompressedImage
        from std_srvs.srv import Trigger

        self.CompressedImage, self.trigger = CompressedImage, Trigger
        self.reliable = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
        self.camera = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.node = rclpy.create_node("cookstate_bench")
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()
        self.start = self.node.create_client(Trigger, "/cookstate/start")
        self.subscriptions: list = []
        self.publishers: list = []

    command = "ros2"

    @staticmethod
    def remap_image(topic: str) -> list[str]:
        return ["--ros-args", "-r", f"image:={topic}"]

    def wait_for_node(self, timeout_s: float) -> bool:
        return self.start.wait_for_service(timeout_sec=timeout_s)

    def subscribe(self, topic: str, message_class, callback) -> None:
        self.subscriptions.append(self.node.create_subscription(message_class, topic, callback, self.reliable))

    def publisher(self, topic: str):
        self.publishers.append(self.node.create_publisher(self.CompressedImage, topic, self.camera))
        return self.publishers[-1]

    def connected(self) -> bool:
        return all(p.get_subscription_count() > 0 for p in self.publishers) and all(
            self.node.count_publishers(s.topic_name) > 0 for s in self.subscriptions
        )

    def rearmer(self):
        return lambda: self.start.call_async(self.trigger.Request())  # its answer is the executor's to take

    def stamp(self, message, seconds: float) -> None:
        message.header.stamp.sec, message.header.stamp.nanosec = int(seconds), int(seconds % 1 * 1e9)

    def close(self) -> None:
        for subscription in self.subscriptions:
            self.node.destroy_subscription(subscription)
        for publisher in self.publishers:
            self.node.destroy_publisher(publisher)
        self.subscriptions, self.publishers = [], []


def _phase(link, node_pid: int, width: int, height: int, seconds: float, log) -> dict:
    from std_msgs.msg import Float32MultiArray, String

    delays: list[tuple[float, float]] = []  # (seconds into the phase, delay ms)
    scores = [0]
    started = time.time()

    def on_event(message) -> None:
        arrived = time.time()
        delays.append((arrived - started, (arrived - json.loads(message.data)["stamp"]) * 1000.0))

    def on_scores(_message) -> None:
        scores[0] += 1

    link.subscribe("/cookstate/event", String, on_event)
    link.subscribe("/cookstate/scores", Float32MultiArray, on_scores)
    publisher = link.publisher("/camera/rgb/image_rect_color/compressed")
    while not link.connected():
        time.sleep(0.05)
    time.sleep(0.3)
    rearm = link.rearmer()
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
        message = link.CompressedImage(format="jpeg", data=jpegs[sent % len(jpegs)])
        link.stamp(message, time.time())
        publisher.publish(message)
        sent += 1
        next_send += period
        time.sleep(max(0.0, next_send - time.monotonic()))
    done.set()
    time.sleep(0.5)
    cpu = _cpu_seconds(node_pid) - cpu_before
    link.close()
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


@contextmanager
def _middleware(ros2: bool, scratch: Path) -> Iterator[tuple[Any, dict]]:
    """(link, the node's environment): a private roscore for ROS 1; for ROS 2, discovery on localhost and a
    domain of the benchmark's own, in this process's environment (which the node inherits)."""
    if not ros2:
        import rospy

        with private_roscore(scratch) as env:
            rospy.init_node("cookstate_bench", anonymous=True, disable_signals=True)
            yield Ros1Link(), {**os.environ, **env}
        return
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_DOMAIN_ID"] = os.environ.get("COOKSTATE_BENCH_DOMAIN_ID", str(101 + os.getpid() % 100))
    import rclpy

    rclpy.init()
    link = Ros2Link()
    try:
        yield link, dict(os.environ)
    finally:
        link.executor.shutdown(timeout_sec=2)
        link.node.destroy_node()
        rclpy.shutdown()


def run(
    small_s: float, large_s: float, ros2: bool = False, log=lambda m: print(m, file=sys.stderr, flush=True)
) -> dict:
    # the model is exported with torch: in the venv of ROS 2's wheels, by the main venv's Python
    exporter = os.environ.get("COOKSTATE_EXPORT_PYTHON", str(HERE.parent / ".venv" / "bin" / "python"))
    model_dir, _ = ensure_model(log=log, python=exporter if ros2 else None)
    with tempfile.TemporaryDirectory(prefix="cookstate-ros-bench-") as scratch:
        from cookstate.runtime.method.recognizer import Recognizer

        recognizer = Path(scratch) / "fires.json"
        # fires on the first sample after each arming (full_window off: not only once a window is full)
        Recognizer(threshold=0.0, full_window=False, region="pot", prompt="vaporization:b").save(recognizer)
        with _middleware(ros2, Path(scratch)) as (link, env):
            results = {}
            for name, (width, height, seconds) in {
                "640x480": (640, 480, small_s),
                "1920x1080": (1920, 1080, large_s),
            }.items():
                x, y, w, h = width // 8, height // 8, width * 3 // 4, height * 3 // 4
                command = [sys.executable, "-m", "cookstate.cli", link.command, str(model_dir)]
                command += ["--recognizer", str(recognizer), "--region", f"pot={x},{y},{w},{h}", "--int8"]
                command += ["--transport", "compressed", *link.remap_image("/camera/rgb/image_rect_color")]
                node_log = Path(scratch) / f"node-{name}.log"
                with open(node_log, "w") as output:
                    node = subprocess.Popen(command, env=env, stdout=output, stderr=subprocess.STDOUT)
                try:
                    if not link.wait_for_node(120.0):
                        raise RuntimeError(f"the node did not come up:\n{node_log.read_text()}")
                    results[name] = _phase(link, node.pid, width, height, seconds, log)
                finally:
                    node.send_signal(signal.SIGTERM)
                    node.wait(timeout=30)
    node = "ROS 2 (rclpy wheels, Fast DDS on localhost)" if ros2 else "ROS 1 (roscore)"
    return {
        "weights": "random (speed only, not recognition)",
        "node": node,
        "goal_median_ms": GOAL_MEDIAN_MS,
        **results,
    }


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
    parser.add_argument("--ci", action="store_true", help="short form: 15 s and 10 s")
    parser.add_argument(
        "--ros2", action="store_true", help="the ROS 2 node (cookstate ros2), in the venv of ROS 2's wheels"
    )
    parser.add_argument("--out", type=Path, help="default benchmarks/results/ros_latency.json (ros2_latency.json)")
    args = parser.parse_args(argv)
    args.out = args.out or (DEFAULT_OUT.with_name("ros2_latency.json") if args.ros2 else DEFAULT_OUT)
    result = run(*CI_SECONDS, args.ros2) if args.ci else run(60.0, 300.0, args.ros2)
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
