"""The ROS 2 tests' world (fixtures in conftest.py, helpers here): rclpy from the wheels in .venv-ros2 (test.sh runs them there; the main suite in .venv
does not collect this folder, see tests/conftest.py), discovery kept on this machine, a domain of their own.

Every ROS 2 process of these tests (this one, and each node it starts, which inherits os.environ) runs with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and its own ROS_DOMAIN_ID, set here and only here: by default Fast DDS
multicasts discovery onto the machine's network (NOTES.md), and the node itself never sets either.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# the model is exported with torch, which this venv lacks: by the main venv's Python (test.sh made it)
EXPORT_PYTHON = os.environ.get("COOKSTATE_EXPORT_PYTHON", str(REPO / ".venv" / "bin" / "python"))
# a ROS_DOMAIN_ID of this session's own, among 1..100 (Fast DDS's ports allow 0..232 on one machine)
DOMAIN_ID = os.environ.get("COOKSTATE_TEST_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_DOMAIN_ID"] = DOMAIN_ID
os.environ.pop("ROS_LOCALHOST_ONLY", None)  # the older switch: the range above says it

import rclpy  # noqa: E402  (after the environment above: the context reads it at init)
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

RELIABLE = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
EXPORT = """
import json, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
import open_clip
from conftest import TINY_CONFIG, _write_checkpoint
from cookstate.cli import main
out = Path({out!r})
config = out.parent / "cookstate-tiny.json"
config.write_text(json.dumps(TINY_CONFIG))
open_clip.add_model_config(config)
checkpoint = _write_checkpoint("cookstate-tiny", out.parent / "tiny.safetensors", seed=2, logit_scale=100.0)
sys.exit(main(["export", "--model-config", str(config), "--checkpoint", str(checkpoint), "--out", str(out),
               "--quantize", "int8"]))
"""


@pytest.fixture(scope="session")
def tiny_folder(tmp_path_factory) -> Path:
    """tests/conftest.py's tiny model (the same config, weights and export), made by the main venv's Python."""
    out = tmp_path_factory.mktemp("models") / "tiny"
    code = EXPORT.format(tests=str(REPO / "tests"), out=str(out))
    result = subprocess.run([EXPORT_PYTHON, "-c", code], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f"{EXPORT_PYTHON} could not export the tiny model:\n{result.stderr[-3000:]}"
    return out


@pytest.fixture(scope="session")
def ros2():
    """This process as a ROS 2 node that tests publish, subscribe and call services from (its callbacks spun in
    a thread of their own)."""
    rclpy.init()
    node = rclpy.create_node("cookstate_test")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield node
    finally:
        for started in Node2.started:  # a test that failed before its stop() leaves no node running
            if started.process.poll() is None:
                started.process.kill()
                started.process.communicate(timeout=30)
        executor.shutdown(timeout_sec=2)
        node.destroy_node()
        rclpy.shutdown()


class Node2:
    """`cookstate ros2 ...` in its own process, up once its ~/start service answers."""

    started: list["Node2"] = []

    def __init__(self, test_node, *args, name="cookstate", ros_args=(), wait=True):
        from std_srvs.srv import Trigger

        self.name, self.test_node = name, test_node
        command = [sys.executable, "-m", "cookstate.cli", "ros2", *map(str, args)]
        command += ["--ros-args", "-r", f"__node:={name}", *map(str, ros_args)]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        Node2.started.append(self)
        self.clients: dict[str, object] = {}
        if wait and not self.client(Trigger, "start").wait_for_service(timeout_sec=60):
            self.process.kill()
            raise AssertionError(f"the node did not come up:\n{self.process.communicate()[0]}")

    def client(self, service_class, service: str):
        if service not in self.clients:
            self.clients[service] = self.test_node.create_client(service_class, f"/{self.name}/{service}")
        return self.clients[service]

    def call(self, service_class, service: str, request=None, timeout=30.0):
        client = self.client(service_class, service)
        assert client.wait_for_service(timeout_sec=timeout), f"/{self.name}/{service} is not offered"
        future = client.call_async(request if request is not None else service_class.Request())
        deadline = time.monotonic() + timeout
        while not future.done():
            assert time.monotonic() < deadline, f"/{self.name}/{service} did not answer in {timeout} s"
            time.sleep(0.01)
        return future.result()

    def trigger(self, service: str):
        from std_srvs.srv import Trigger

        return self.call(Trigger, service)

    def stop(self, sig=signal.SIGTERM, timeout=30.0) -> tuple[int, str, float]:
        """(exit status, output, seconds from the signal to the exit)."""
        sent = time.monotonic()
        if self.process.poll() is None:
            self.process.send_signal(sig)
        output = self.process.communicate(timeout=timeout)[0]
        return self.process.returncode, output, time.monotonic() - sent


class Inbox:
    """Every message on a topic, reliably (what a robot program subscribes with)."""

    def __init__(self, node, message_class, topic: str, qos=RELIABLE):
        self.messages: list = []
        self.subscription = node.create_subscription(message_class, topic, self.messages.append, qos)

    def wait(self, count=1, timeout=30.0, until=None) -> list:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (until is None and len(self.messages) >= count) or (until is not None and until(self.messages)):
                break
            time.sleep(0.02)
        return self.messages


def connected(publisher, subscribers=1, timeout=30.0) -> None:
    """A publisher waits until the node subscribed to it: discovery takes a moment."""
    deadline = time.monotonic() + timeout
    while publisher.get_subscription_count() < subscribers:
        assert time.monotonic() < deadline, f"nobody subscribed to {publisher.topic_name}"
        time.sleep(0.05)
    time.sleep(0.3)
