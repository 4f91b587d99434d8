"""The ROS 2 node (`cookstate ros2`) in its own process against real rclpy middleware (the wheels, Fast DDS on
loopback): frames in, state/event/scores/diagnostics out, services, parameters, signals and failures."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bagmaker import EPOCH_NS, write_bag
from diagnostic_msgs.msg import DiagnosticArray
from procsignals import wait_until_it_catches
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from ros2world import REPO, Inbox, Node2, connected
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Float32MultiArray, String

from cookstate.runtime.frames.drawnpot import draw_pot_frame
from cookstate.runtime.frames.ticks import StampClock
from cookstate.runtime.towers.framepath import Model

PARAMS_YAML = REPO / "ros2" / "cookstate.yaml"
BEST_EFFORT = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
RELIABLE = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
FRAME = np.random.default_rng(3).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def cli(*args) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "cookstate.cli", *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=600)


def raw(image: np.ndarray, stamp_ns: int) -> Image:
    message = Image(height=image.shape[0], width=image.shape[1], encoding="bgr8", step=image.shape[1] * 3)
    message.data = image.tobytes()
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return message


def bag_messages(bag: Path) -> list:
    """The bag's CompressedImage messages as rclpy messages, with their receive times (ns)."""
    from rosbags.highlevel import AnyReader

    messages = []
    with AnyReader([bag]) as reader:
        for connection, received, data in reader.messages():
            stored = reader.deserialize(data, connection.msgtype)
            message = CompressedImage(format=stored.format, data=stored.data.tobytes())
            message.header.stamp.sec, message.header.stamp.nanosec = (
                stored.header.stamp.sec,
                stored.header.stamp.nanosec,
            )
            messages.append((received, message))
    return messages


def play(publisher, messages) -> None:
    """The bag's messages in real time (its receive times), as `ros2 bag play` sends them."""
    began, first = time.monotonic(), messages[0][0]
    for received, message in messages:
        time.sleep(max(0.0, began + (received - first) / 1e9 - time.monotonic()))
        publisher.publish(message)


@pytest.fixture(scope="module")
def pot_bag(tmp_path_factory) -> Path:
    """3 s of the drawn pot at 30 fps, boiling from 1.5 s, as a ROS 2 bag of JPEG frames."""
    rng = np.random.default_rng(11)
    frames = [
        (EPOCH_NS + k * 1_000_000_000 // 30, draw_pot_frame(k / 30, rng, 1.5)[::2, ::2].copy()) for k in range(90)
    ]
    folder = tmp_path_factory.mktemp("ros2bag")
    return write_bag(folder / "pot", frames, "ros2", topic="/camera/image_raw/compressed", compressed="jpeg")


def test_a_bags_frames_fire_state_at_the_sample_detect_finds_and_start_rearms(ros2, tiny_folder, pot_bag, tmp_path):
    scored = cli("run", tiny_folder, pot_bag, "--region", "pot=10,10,300,220", "--prompt", "vaporization:b", "--int8",
                 "--out", tmp_path / "s")  # fmt: skip
    assert scored.returncode == 0, scored.stderr
    recognizer = tmp_path / "boil.json"
    calibrated = cli("calibrate", tmp_path / "s" / "series.csv", "--at", "1.5", "--region", "pot", "--out", recognizer)
    assert calibrated.returncode == 0, calibrated.stderr
    offline = cli("detect", recognizer, pot_bag, "--int8", "--json")  # the node's precision
    expected = json.loads(offline.stdout)
    assert expected["detected"], offline.stderr

    node = Node2(ros2, tiny_folder, "--recognizer", recognizer, "--int8", "--transport", "compressed",
                 ros_args=["-r", "image:=/camera/image_raw", "-r", "state:=/lab/state"])  # fmt: skip
    state, event = Inbox(ros2, String, "/lab/state"), Inbox(ros2, String, "/cookstate/event")
    publisher = ros2.create_publisher(CompressedImage, "/camera/image_raw/compressed", RELIABLE)
    connected(publisher)
    messages = bag_messages(pot_bag)
    for replay in range(2):
        if replay:
            assert node.trigger("start").success
        play(publisher, messages)
        state.wait(replay + 1)
    code, output, _ = node.stop()
    assert code == 0, output
    positive = Model(tiny_folder).prompt_sentences("vaporization:b").positive
    assert [m.data for m in state.messages] == [positive, positive], output
    events = [json.loads(m.data) for m in event.messages]
    assert [e["t"] for e in events] == pytest.approx([expected["t"]] * 2, abs=1e-6), output
    assert {"stamp", "region", "prompt", "positive", "value", "threshold"} <= set(events[0])


def test_scores_follow_the_tick_rule_from_a_best_effort_camera(ros2, tiny_folder):
    """30 fps stamps at 10 Hz: the scored frames are those the tick rule keeps, every one (the frames are sent
    one by one, each once the node has had time for it, so a queue of one drops none)."""
    node = Node2(ros2, tiny_folder, "--prompt", "melting:b", "--region", "pot=0,0,64,48", name="ticks")
    scores = Inbox(ros2, Float32MultiArray, "/ticks/scores")
    publisher = ros2.create_publisher(Image, "/image", BEST_EFFORT)  # the camera's usual QoS
    connected(publisher)
    stamps = [EPOCH_NS + k * 33_333_333 for k in range(45)]
    clock = StampClock(10.0)
    ticks = [clock.offer(stamp, 0) is not None for stamp in stamps]
    for stamp, tick in zip(stamps, ticks):
        count = len(scores.messages)
        publisher.publish(raw(FRAME, stamp))
        scores.wait(count + 1, timeout=10.0 if tick else 0.1)
    scores.wait(sum(ticks), timeout=5.0)
    code, output, _ = node.stop()
    assert code == 0, output
    assert len(scores.messages) == sum(ticks) == 15, output
    layout = scores.messages[0].layout.dim
    assert json.loads(layout[0].label) == {"region": ["pot"]} and json.loads(layout[1].label)["prompt"] == ["melting:b"]


def _diagnostic(messages, name):
    for message in reversed(messages):
        for status in message.status:
            if status.name == f"{name}: pace and frames":
                return status
    return None


def _level(messages, name):
    status = _diagnostic(messages, name)
    return None if status is None else status.level


def _jpeg(stamp_ns: int) -> CompressedImage:
    """A 640x480 JPEG frame: cheap to publish, a few ms to decode, so 1000 of them a second outrun any node."""
    import cv2

    image = np.random.default_rng(5).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    message = CompressedImage(format="jpeg", data=cv2.imencode(".jpg", image)[1].tobytes())
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return message


def test_diagnostics_are_ok_at_pace_and_warn_when_the_pace_is_too_fast(ros2, tiny_folder):
    diagnostics = Inbox(ros2, DiagnosticArray, "/diagnostics")
    jpeg = _jpeg(EPOCH_NS)
    cases = (("paced", 10, 100_000_000, b"\x00", "raw"), ("hurried", 1000, 1_000_000, b"\x01", "compressed"))
    for name, rate, period_ns, expected, transport in cases:
        node = Node2(ros2, tiny_folder, "--prompt", "melting:b", "--region", "pot=0,0,64,48", "--rate", rate,
                     "--transport", transport, name=name, ros_args=["-r", f"image:=/{name}/image"])  # fmt: skip
        compressed = transport == "compressed"
        topic = f"/{name}/image" + ("/compressed" if compressed else "")
        publisher = ros2.create_publisher(CompressedImage if compressed else Image, topic, RELIABLE)
        connected(publisher)
        began, k, stamp = time.monotonic(), 0, EPOCH_NS
        while time.monotonic() - began < 20:
            if compressed:
                jpeg.header.stamp.sec, jpeg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            publisher.publish(jpeg if compressed else raw(FRAME, stamp))
            k, stamp = k + 1, stamp + period_ns
            time.sleep(max(0.0, began + k * period_ns / 1e9 - time.monotonic()))
            status = _diagnostic(diagnostics.messages, name)
            if status is not None and status.level == expected and status.message.startswith(("at pace", "falling")):
                break
        code, output, _ = node.stop()
        assert code == 0, output
        status = _diagnostic(diagnostics.messages, name)
        assert status is not None and status.level == expected, (status, output)
        values = {v.key: v.value for v in status.values}
        assert float(values["rate_hz"]) == rate and status.hardware_id == "none"
        if expected == b"\x00":
            assert status.message.startswith("at pace: scored") and float(values["scored_hz"]) >= 8.0
        else:
            assert "falling behind" in status.message and float(values["scored_hz"]) < 800.0, status.message


def _double(value: float) -> ParameterValue:
    return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)


def test_the_params_file_starts_the_node_and_a_bad_parameter_is_refused_with_its_reason(ros2, tiny_folder):
    node = Node2(ros2, tiny_folder, ros_args=["--params-file", PARAMS_YAML], name="cookstate")
    get = GetParameters.Request(names=["regions.pan", "regions.contents", "recognizers.boil.threshold"])
    before = node.call(GetParameters, "get_parameters", get).values
    assert list(before[0].integer_array_value) == [40, 20, 560, 440] and before[1].integer_array_value
    threshold = before[2].double_value
    assert 0.0 <= threshold <= 1.0

    refused = node.call(SetParameters, "set_parameters", SetParameters.Request(
        parameters=[Parameter(name="recognizers.boil.threshold", value=_double(1.5))])).results[0]  # fmt: skip
    assert not refused.successful, refused.reason
    assert "recognizers.boil.threshold out of range" in refused.reason and "1.0" in refused.reason, refused.reason
    box = ParameterValue(type=ParameterType.PARAMETER_INTEGER_ARRAY, integer_array_value=[1, 2, 3])
    prompt = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="no_such_change:b")
    together = node.call(SetParametersAtomically, "set_parameters_atomically", SetParametersAtomically.Request(
        parameters=[Parameter(name="recognizers.boil.threshold", value=_double(0.25)),
                    Parameter(name="regions.pan", value=box)])).result  # fmt: skip
    assert not together.successful and "regions.pan" in together.reason, together.reason
    unknown = node.call(SetParameters, "set_parameters", SetParameters.Request(
        parameters=[Parameter(name="recognizers.boil.prompt", value=prompt)])).results[0]  # fmt: skip
    assert not unknown.successful and "no_such_change" in unknown.reason, unknown.reason
    after = node.call(GetParameters, "get_parameters", get).values
    assert after[2].double_value == threshold and list(after[0].integer_array_value) == [40, 20, 560, 440]

    accepted = node.call(SetParameters, "set_parameters", SetParameters.Request(
        parameters=[Parameter(name="recognizers.boil.threshold", value=_double(0.25))])).results[0]  # fmt: skip
    assert accepted.successful, accepted.reason
    reloaded, paused, stats = node.trigger("reload"), node.trigger("stop"), node.trigger("stats")
    code, output, _ = node.stop()
    assert code == 0 and stats.success and json.loads(stats.message)["ticks"] == 0, output
    assert reloaded.success and reloaded.message == "reloaded 1 recognizers on 2 regions; armed", reloaded.message
    assert paused.success and paused.message.startswith("paused"), paused.message
    assert "configured from the parameters" in output and ">= 0.25" in output, output


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_ends_the_node_with_exit_0_within_3_s(ros2, tiny_folder, sig):
    node = Node2(ros2, tiny_folder, "--prompt", "melting:b", "--region", "pot=0,0,64,48", name=f"signalled{int(sig)}")
    environment = dict(
        v.split(b"=", 1) for v in Path(f"/proc/{node.process.pid}/environ").read_bytes().split(b"\0") if v
    )
    code, output, took = node.stop(sig)
    # the node runs with the tests' discovery settings (ros2world.py), which it inherits and never sets itself
    assert environment[b"ROS_AUTOMATIC_DISCOVERY_RANGE"] == b"LOCALHOST"
    assert environment[b"ROS_DOMAIN_ID"] == os.environ["ROS_DOMAIN_ID"].encode()
    assert code == 0 and took <= 3.0, (code, took, output)
    assert "Traceback" not in output, output


def test_a_sigterm_while_the_node_is_still_being_built_is_a_clean_end(ros2, tiny_folder):
    # CI once sent SIGTERM after ~/start answered but before the constructor had returned: exit 130, not 0.
    # Here the signal goes as soon as the command catches SIGTERM, before its arguments are parsed
    node = Node2(ros2, tiny_folder, "--prompt", "melting:b", "--region", "pot=0,0,64,48", name="early", wait=False)
    wait_until_it_catches(node.process, signal.SIGTERM)
    code, output, took = node.stop(signal.SIGTERM)
    assert code == 0 and took <= 3.0, (code, took, output)
    assert "Traceback" not in output, output


def _catches(pid: int, sig: signal.Signals) -> bool:
    caught = next(line for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith("SigCgt:"))
    return bool(int(caught.split()[1], 16) >> (sig - 1) & 1)


def test_30_undecodable_frames_in_a_row_end_the_node_with_exit_1(ros2, tiny_folder):
    node = Node2(ros2, tiny_folder, "--prompt", "melting:b", "--region", "pot=0,0,64,48", name="broken",
                 ros_args=["-r", "image:=/broken/image"])  # fmt: skip
    publisher = ros2.create_publisher(Image, "/broken/image", RELIABLE)
    connected(publisher)
    for k in range(40):
        message = raw(FRAME, EPOCH_NS + k * 100_000_000)
        message.data = message.data[: len(message.data) // 2]  # cut short: its rows cannot hold the image
        publisher.publish(message)
        time.sleep(0.05)
        if node.process.poll() is not None:
            break
    code, output, _ = node.stop(timeout=15)
    assert code == 1, output
    assert "30" in output and "Traceback" not in output, output


def test_with_sim_time_the_nodes_timers_follow_the_clock_topic(ros2, tiny_folder):
    """use_sim_time: /diagnostics comes once a second of /clock, not of the wall clock, and a frame that came
    is stale only after /clock says so."""
    clock = ros2.create_publisher(Clock, "/clock", RELIABLE)
    diagnostics = Inbox(ros2, DiagnosticArray, "/diagnostics")
    node = Node2(ros2, tiny_folder, "--prompt", "melting:b", "--region", "pot=0,0,64,48", name="simulated",
                 ros_args=["-p", "use_sim_time:=true", "-r", "image:=/simulated/image"])  # fmt: skip
    publisher = ros2.create_publisher(Image, "/simulated/image", RELIABLE)
    connected(publisher)
    connected(clock)

    def tick(seconds: float) -> None:
        message = Clock()
        message.clock.sec, message.clock.nanosec = int(seconds), int(seconds % 1 * 1e9)
        clock.publish(message)

    tick(100.0)
    time.sleep(0.5)
    publisher.publish(raw(FRAME, EPOCH_NS))
    time.sleep(3.0)  # 3 s of wall clock, none of sim time: no diagnostics round
    frozen = [m for m in diagnostics.messages if _diagnostic([m], "simulated") is not None]
    for second in range(1, 13):  # 12 s of sim time in about 1.2 s: stale (stall after 2 s) and said so
        tick(100.0 + second)
        time.sleep(0.1)
    diagnostics.wait(until=lambda ms: (_level(ms, "simulated") or b"\x00") == b"\x02", timeout=10)
    code, output, _ = node.stop()
    assert code == 0, output
    assert len(frozen) <= 1, frozen  # the timer's first round may fall at the first /clock message
    status = _diagnostic(diagnostics.messages, "simulated")
    assert status.level == b"\x02" and "no frame on /simulated/image for" in status.message, status.message


def test_a_params_file_value_out_of_its_range_is_a_clear_error_at_start(tiny_folder):
    """The params file with a threshold of 1.5 over it: exit 2 naming the parameter and its range, no
    traceback (the descriptor's refusal at declaration is the same refusal as a `ros2 param set`'s)."""
    command = [sys.executable, "-m", "cookstate.cli", "ros2", str(tiny_folder), "--ros-args", "--params-file"]
    command += [str(PARAMS_YAML), "-p", "recognizers.boil.threshold:=1.5", "-r", "__node:=cookstate"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "cookstate: error: parameter recognizers.boil.threshold" in result.stderr and "out of range" in result.stderr
    assert "Traceback" not in result.stderr, result.stderr


def test_the_debug_image_is_drawn_for_a_subscriber_with_the_input_frames_header(ros2, tiny_folder):
    """~/debug_image: the frame on a canvas at least 640 px wide with the panel under it, stamped with the input
    frame's header (stamp and frame_id), as image pipelines pair them."""
    node = Node2(ros2, tiny_folder, "--prompt", "melting:b", "--region", "pot=0,0,64,48", name="view",
                 ros_args=["-r", "image:=/view/image"])  # fmt: skip
    debug = Inbox(ros2, Image, "/view/debug_image")
    publisher = ros2.create_publisher(Image, "/view/image", RELIABLE)
    connected(publisher)
    deadline = time.monotonic() + 30
    while debug.subscription.get_publisher_count() == 0:  # matched: the node sees a subscriber, and draws
        assert time.monotonic() < deadline, "the node's ~/debug_image was not matched"
        time.sleep(0.05)
    time.sleep(0.3)
    stamps = [EPOCH_NS + k * 100_000_000 for k in range(3)]
    for stamp in stamps:
        message = raw(FRAME, stamp)
        message.header.frame_id = "head_camera"
        count = len(debug.messages)
        publisher.publish(message)
        debug.wait(count + 1, timeout=10.0)  # one at a time: the debug image's depth of 1 keeps only the newest
    stats = node.trigger("stats").message
    code, output, _ = node.stop()
    assert code == 0, output
    assert [m.header.frame_id for m in debug.messages] == ["head_camera"] * len(stamps), (stats, output)
    assert [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in debug.messages] == stamps
    last = debug.messages[-1]
    assert last.encoding == "bgr8" and last.width >= 640 and last.height > last.width * FRAME.shape[0] / FRAME.shape[1]


def test_an_ensemble_recogniser_fires_at_the_sample_detect_finds_and_is_a_parameter(
    ros2, tiny_folder, pot_bag, tmp_path
):
    """Issue 38 in the ROS 2 node: a weighted ensemble (tune's file format) given as --recognizer fires at the
    sample offline `detect` finds on the same bag's frames, and its weighted pairs are the parameter
    recognizers.NAME.ensemble (JSON text: a ROS 2 parameter holds no map). Random weights: machinery only."""
    model = Model(tiny_folder)
    members = []
    for name, (w_positive, w_negative) in {"vaporization:b": (0.7, 0.4), "melting:b": (0.3, 0.6)}.items():
        pair = model.prompt_sentences(name)
        members.append({"prompt": name, "positive": pair.positive, "negative": pair.negative,
                        "w_positive": w_positive, "w_negative": w_negative})  # fmt: skip
    scored = cli("run", tiny_folder, pot_bag, "--region", "pot=10,10,300,220", "--prompt", "vaporization:b", "--int8",
                 "--out", tmp_path / "s")  # fmt: skip
    assert scored.returncode == 0, scored.stderr
    start = tmp_path / "start.json"
    start.write_text(json.dumps({"threshold": 0.5, "region": "pot", "box": [10, 10, 300, 220], "ensemble": members,
                                 "model": None, "prompt": "", "window": 10, "discrete": False}))  # fmt: skip
    recognizer = tmp_path / "boil.json"
    calibrated = cli("calibrate", tmp_path / "s", "--recognizer", start, "--at", "1.5", "--out", recognizer)
    assert calibrated.returncode == 0, calibrated.stderr
    offline = cli("detect", recognizer, pot_bag, "--int8", "--json")
    expected = json.loads(offline.stdout)
    assert expected["detected"], offline.stderr

    node = Node2(ros2, tiny_folder, "--recognizer", recognizer, "--int8", "--transport", "compressed",
                 ros_args=["-r", "image:=/camera/image_raw"])  # fmt: skip
    event = Inbox(ros2, String, "/cookstate/event")
    publisher = ros2.create_publisher(CompressedImage, "/camera/image_raw/compressed", RELIABLE)
    connected(publisher)
    play(publisher, bag_messages(pot_bag))
    event.wait(1)
    answer = node.call(GetParameters, "get_parameters", GetParameters.Request(names=["recognizers.boil.ensemble"]))
    code, output, _ = node.stop()
    assert code == 0, output
    assert [json.loads(m.data)["t"] for m in event.messages] == pytest.approx([expected["t"]], abs=1e-6), output
    saved = json.loads(recognizer.read_text())["ensemble"]
    assert json.loads(answer.values[0].string_value) == saved
