"""The ROS 1 node against a real roscore (Debian's ROS 1), with Debian's own rosparam/rosservice/rosbag tools."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from bagmaker import video_frames, write_bag
from conftest import cli, make_video
from procsignals import wait_until_it_catches

from benchmarks.roscore import private_roscore
from cookstate.runtime.method.recognizer import Recognizer
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region

REPO = Path(__file__).resolve().parents[1]

try:
    import rospy
    from sensor_msgs.msg import Image, RegionOfInterest
    from std_msgs.msg import Float32MultiArray, String
    from std_srvs.srv import Trigger
except ImportError:  # only CI must have it: there a missing ROS fails the module
    if os.environ.get("CI") == "true":
        raise
    pytest.skip("Debian's ROS 1 (python3-rospy, ...) is not installed here", allow_module_level=True)

ENTIRE = "entire=20,10,280,220"


@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    """A private roscore on a free port; this test process joins it as a node."""
    with private_roscore(tmp_path_factory.mktemp("ros_home")) as env:
        rospy.init_node("cookstate_test", anonymous=True, disable_signals=True)
        try:
            yield env
        finally:  # a test that failed before its node.stop() leaves no node running after the module
            for node in Node.started:
                if node.process.poll() is None:
                    node.process.kill()
                    node.process.communicate(timeout=30)


class Node:
    """`cookstate ros ...` in its own process; stopped with SIGTERM, as roslaunch does."""

    started: list["Node"] = []

    def __init__(self, env, *args, name="cookstate"):
        self.name = name
        self.process = subprocess.Popen(
            [sys.executable, "-m", "cookstate.cli", "ros", *map(str, args), f"__name:={name}"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        Node.started.append(self)
        try:
            rospy.wait_for_service(f"/{name}/start", timeout=60)
        except rospy.ROSException:
            self.process.kill()
            raise AssertionError(f"the node did not come up:\n{self.process.communicate()[0]}") from None

    def stop(self) -> tuple[int, str]:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        output = self.process.communicate(timeout=30)[0]
        return self.process.returncode, output


class Inbox:
    def __init__(self, topic, message_class):
        self.messages = []
        self.subscriber = rospy.Subscriber(topic, message_class, self.messages.append, queue_size=1000)

    def wait(self, count=1, timeout=30.0):
        deadline = time.monotonic() + timeout
        while len(self.messages) < count and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.messages

    def close(self):
        self.subscriber.unregister()


def _connected(*ends, timeout=20.0):
    """Publishers and subscribers (Inbox) wait until the other side is connected: ROS connects lazily."""
    deadline = time.monotonic() + timeout
    for end in ends:
        end = getattr(end, "subscriber", end)
        while end.get_num_connections() == 0:
            assert time.monotonic() < deadline, f"{end.resolved_name}: nothing connected"
            time.sleep(0.05)
    time.sleep(0.2)


def _raw(image, stamp_s, encoding="bgr8"):
    message = Image(height=image.shape[0], width=image.shape[1], encoding=encoding, step=image.shape[1] * 3)
    message.data = image.tobytes()
    message.header.stamp = rospy.Time.from_sec(stamp_s)
    return message


def _publish(publisher, images, start=1000.0, period=0.1, answered=None):
    """Frames stamped `period` apart, sent at that pace; with `answered` (the node's ~scores Inbox), each
    only once the one before it was scored: the node's queue of one then drops nothing however slow this
    machine is at the moment, and a frame the node loses shows as a missing score."""
    for number, image in enumerate(images):
        scored = len(answered.messages) if answered is not None else 0
        publisher.publish(_raw(image, start + number * period))
        time.sleep(period)
        if answered is not None:
            answered.wait(scored + 1, timeout=10.0)


def _rostool(env, *args):
    result = subprocess.run(list(args), env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


@pytest.fixture(scope="module")
def pot_video(tmp_path_factory):
    return make_video(tmp_path_factory.mktemp("rosvideo") / "pot.avi", seconds=3.0, fps=30, seed=11)


@pytest.fixture(scope="module")
def images(pot_video):
    return [image for _, image in video_frames(pot_video)][::3]  # 10 Hz worth of frames


def test_frames_give_scores_sma_and_the_labs_state_message(ros, tiny_folder, images, tmp_path):
    model = Model(tiny_folder)
    region = Region.parse(ENTIRE)
    offline = [float(model.score(image, [region], ["melting:b"]).p_pos[0, 0]) for image in images]
    sma = [np.mean(offline[max(0, k - 9) : k + 1]) for k in range(len(offline))]
    threshold = float(sorted(sma)[len(sma) // 2])  # fires part-way through
    expected_t = next(k for k, v in enumerate(sma) if k >= 9 and v >= threshold) / 10  # a full window of 10
    recognizer = tmp_path / "melt.json"
    Recognizer(threshold=threshold, region="entire", prompt="melting:b", box=region.box).save(recognizer)

    node = Node(
        ros, tiny_folder, "--recognizer", recognizer, "image:=/pot/image", "state:=/inference_probability_sma/state"
    )
    state, event = Inbox("/inference_probability_sma/state", String), Inbox("/cookstate/event", String)
    scores, smas = Inbox("/cookstate/scores", Float32MultiArray), Inbox("/cookstate/sma", Float32MultiArray)
    publisher = rospy.Publisher("/pot/image", Image, queue_size=100)
    _connected(publisher, state, event, scores, smas)
    _publish(publisher, images, answered=scores)
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output

    assert [m.data for m in state.messages] == [model.prompt_sentences("melting:b").positive]  # once per arming
    record = json.loads(event.messages[0].data)
    assert record["t"] == pytest.approx(expected_t) and record["threshold"] == threshold
    assert record["stamp"] == pytest.approx(1000.0 + expected_t) and record["region"] == "entire"
    assert record["prompt"] == "melting:b" and record["positive"] == state.messages[0].data
    assert len(scores.messages) == len(images)
    assert [m.data[0] for m in scores.messages] == pytest.approx(offline, abs=1e-6)
    assert [m.data[0] for m in smas.messages] == pytest.approx(sma, abs=1e-6)
    layout = scores.messages[0].layout.dim
    assert json.loads(layout[0].label) == {"region": ["entire"]} and layout[0].size == 1
    positive = model.prompt_sentences("melting:b").positive  # the sentence beside the stable label, for people
    assert json.loads(layout[1].label) == {"prompt": ["melting:b"], "positive": [positive]} and layout[1].size == 1
    for inbox in (state, event, scores, smas):
        inbox.close()


def test_params_and_services_from_debians_tools_rearm_and_change_sentences(ros, tiny_folder, images):
    node = Node(ros, tiny_folder, "--prompt", "melting:b", "--region", ENTIRE, "image:=/pot2/image", name="chef")
    state, scores = Inbox("/state", String), Inbox("/chef/scores", Float32MultiArray)
    publisher = rospy.Publisher("/pot2/image", Image, queue_size=100)
    _connected(publisher, state, scores)
    _publish(publisher, images[:3], answered=scores)
    assert len(scores.messages) == 3 and state.messages == []  # prompts without recognisers only score

    sentences = {"positive": "Melted liquid butter", "negative": "Unmelted solid butter"}
    # full_window false: threshold 0 fires on the first sample (by default it waits for a window of 10)
    param = json.dumps([{**sentences, "threshold": 0.0, "region": "pot", "full_window": False}])
    _rostool(ros, "rosparam", "set", "/chef/regions", json.dumps({"pot": [30, 20, 200, 150]}))
    _rostool(ros, "rosparam", "set", "/chef/recognizers", param)
    reply = _rostool(ros, "rosservice", "call", "/chef/reload")
    assert "success: True" in reply, reply
    _publish(publisher, images[:3], start=2000.0)
    assert [m.data for m in state.wait(1)] == ["Melted liquid butter"]  # threshold 0 fires on the first sample
    time.sleep(0.3)
    assert len(state.messages) == 1  # once per arming

    assert "success: True" in _rostool(ros, "rosservice", "call", "/chef/start")
    _publish(publisher, images[:2], start=3000.0)
    assert [m.data for m in state.wait(2)] == ["Melted liquid butter"] * 2  # re-armed: fires again

    for bad, words in (
        ([{"threshold": "high", "region": "pot", **sentences}], "threshold"),
        ([{"threshold": 0.5, "region": "nowhere", **sentences}], "nowhere"),
        ([{"treshold": 0.5, "region": "pot", **sentences}], "did you mean 'threshold'"),
    ):
        _rostool(ros, "rosparam", "set", "/chef/recognizers", json.dumps(bad))
        reply = _rostool(ros, "rosservice", "call", "/chef/reload")
        assert "success: False" in reply and words in reply, reply
    # a refused reload leaves the server showing what runs, not the values it refused
    assert rospy.get_param("/chef/regions") == [{"name": "pot", "box": [30, 20, 200, 150]}]
    (running,) = rospy.get_param("/chef/recognizers")
    assert (running["positive"], running["threshold"], running["region"], running["full_window"]) == (
        "Melted liquid butter",
        0.0,
        "pot",
        False,
    )
    assert "success: True" in _rostool(ros, "rosservice", "call", "/chef/start")  # armed: would fire at once
    assert "success: True" in _rostool(ros, "rosservice", "call", "/chef/stop")
    scored = len(scores.messages)
    _publish(publisher, images[:3], start=4000.0)
    time.sleep(0.5)
    assert len(state.messages) == 2 and len(scores.messages) == scored  # paused: nothing scored
    assert "success: True" in _rostool(ros, "rosservice", "call", "/chef/start")
    _publish(publisher, images[:1], start=5000.0)
    assert [m.data for m in state.wait(3)] == ["Melted liquid butter"] * 3  # the failed reloads changed nothing
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    state.close()
    scores.close()


def test_a_region_reaimed_on_its_topic_changes_the_crop_and_bad_frames_are_skipped(ros, tiny_folder, images):
    model = Model(tiny_folder)
    node = Node(ros, tiny_folder, "--prompt", "melting:b", "--region", ENTIRE, "image:=/pot3/image", name="aim")
    scores = Inbox("/aim/scores", Float32MultiArray)
    debug = Inbox("/aim/debug_image", Image)
    publisher = rospy.Publisher("/pot3/image", Image, queue_size=100)
    aim = rospy.Publisher("/aim/region/entire", RegionOfInterest, queue_size=1, latch=True)
    _connected(publisher, aim, scores, debug)
    frame = images[5]
    _publish(publisher, [frame], start=10.0)
    scores.wait(1)
    aim.publish(RegionOfInterest(x_offset=100, y_offset=70, width=120, height=100))
    time.sleep(0.5)
    assert rospy.get_param("/aim/regions") == [{"name": "entire", "box": [20, 10, 280, 220]}]  # not the ROI
    aim.publish(RegionOfInterest(x_offset=300, y_offset=200, width=120, height=100))  # outside 320x240: refused
    time.sleep(0.5)
    bad = _raw(frame, 10.2, encoding="bayer_rggb8")
    publisher.publish(bad)
    time.sleep(0.3)  # the node keeps only the newest frame: give it time to try this one
    short = _raw(frame, 10.3)
    short.data = short.data[:100]
    publisher.publish(short)
    time.sleep(0.3)
    _publish(publisher, [frame], start=10.4)
    scores.wait(2)
    time.sleep(3.0)  # the camera stops: one warning
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    before = float(model.score(frame, [Region.parse(ENTIRE)], ["melting:b"]).p_pos[0, 0])
    after = float(model.score(frame, [Region("entire", 100, 70, 120, 100)], ["melting:b"]).p_pos[0, 0])
    assert abs(before - after) > 1e-4
    assert [m.data[0] for m in scores.messages] == pytest.approx([before, after], abs=1e-6)
    assert "bayer_rggb8" in output and "cannot hold" in output  # logged and skipped, the node lives on
    assert "lies outside" in output
    after_last_frames = output.rsplit("re-aimed", 1)[1]
    assert after_last_frames.count("frames on /pot3/image stopped") == 1
    assert debug.messages and debug.messages[0].encoding == "bgr8"
    assert debug.messages[0].width == 640  # the 320x240 frame, drawn twice as large (test_overlay.py)
    scores.close()
    debug.close()


def test_the_debug_image_carries_the_input_header_and_shows_the_frame_on_a_larger_canvas(ros, tiny_folder, images):
    """Image pipelines pair an output image with its camera frame by header: stamp and frame_id as the input had
    them (frame_id used to be empty). A 320x240 frame is drawn twice as large, the panel under it."""
    camera = "head_mount_kinect_rgb_optical_frame"
    node = Node(ros, tiny_folder, "--prompt", "melting:b", "--region", ENTIRE, "image:=/kinect/image", name="view")
    scores, debug = Inbox("/view/scores", Float32MultiArray), Inbox("/view/debug_image", Image)
    publisher = rospy.Publisher("/kinect/image", Image, queue_size=100)
    _connected(publisher, scores, debug)
    sent = []
    for number, image in enumerate(images[:5]):
        message = _raw(image, 500.0 + number * 0.1)
        message.header.frame_id = camera
        sent.append(message.header.stamp)
        scored = len(scores.messages)
        publisher.publish(message)
        time.sleep(0.1)
        scores.wait(scored + 1, timeout=10.0)
    debug.wait(len(sent))
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    assert [m.header.frame_id for m in debug.messages] == [camera] * len(sent)
    assert [m.header.stamp for m in debug.messages] == sent
    last = debug.messages[-1]
    assert last.encoding == "bgr8" and last.width == 640 and last.height > 480
    canvas = np.frombuffer(last.data, np.uint8).reshape(last.height, last.width, 3)
    inside_the_box = images[4][100:140, 140:180]
    assert np.array_equal(canvas[200:280, 280:360], inside_the_box.repeat(2, axis=0).repeat(2, axis=1))
    scores.close()
    debug.close()


def test_control_calls_during_a_stream_answer_at_once_and_leave_the_robot_programs_parameters(ros, tiny_folder, images):
    """100 ~start/~reload calls while frames come at 30 Hz, a tracker streams ~region ROIs at 30 Hz and
    ~debug_image is watched: each answers in < 50 ms, nothing fails, the parameters end as the robot
    program last set them, and every tick is scored or counted as dropped. The proxies are persistent, as a
    program that calls often keeps them: the time is the node's answer, not the master lookup and the new
    connection that rospy makes for every call of a non-persistent proxy (roscore's, on a shared machine)."""
    node = Node(ros, tiny_folder, "--prompt", "melting:b", "--region", ENTIRE, "image:=/pot4/image", name="busy")
    debug = Inbox("/busy/debug_image", Image)
    publisher = rospy.Publisher("/pot4/image", Image, queue_size=10)
    aim = rospy.Publisher("/busy/region/entire", RegionOfInterest, queue_size=10)
    _connected(publisher, aim, debug)
    streaming = threading.Event()
    streaming.set()

    def camera_and_tracker():
        k = 0
        while streaming.is_set():
            publisher.publish(_raw(images[k % len(images)], 100.0 + k / 30))
            aim.publish(RegionOfInterest(x_offset=20 + k % 10, y_offset=10, width=200, height=150))
            k += 1
            time.sleep(1 / 30)

    stream = threading.Thread(target=camera_and_tracker, daemon=True)
    stream.start()
    start = rospy.ServiceProxy("/busy/start", Trigger, persistent=True)
    reload = rospy.ServiceProxy("/busy/reload", Trigger, persistent=True)
    took = []
    try:
        time.sleep(1.0)  # frames flowing, the debug image drawn
        assert start().success and reload().success  # each proxy's connection made, untimed
        for call in range(100):
            service = start
            if call % 2:
                regions = {"entire": [20 + call % 7, 10, 260, 200]}
                recognizers = [{"prompt": "melting:b", "threshold": 2.0, "region": "entire", "window": 1 + call % 5}]
                rospy.set_param("/busy/regions", regions)  # what a robot program does before ~reload
                rospy.set_param("/busy/recognizers", recognizers)
                service = reload
            began = time.perf_counter()
            reply = service()
            took.append(time.perf_counter() - began)
            assert reply.success, reply.message
            time.sleep(0.02)
    finally:
        streaming.clear()
        stream.join()
        start.close()
        reload.close()
    time.sleep(0.5)  # the last frame scored
    stats = json.loads(rospy.ServiceProxy("/busy/stats", Trigger)().message)
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    assert "[ERROR]" not in output and "skipped the frame" not in output, output
    assert rospy.get_param("/busy/regions") == regions and rospy.get_param("/busy/recognizers") == recognizers
    assert max(took) < 0.05, sorted(took)[-5:]
    assert stats["scored"] >= 30 and debug.messages, stats
    assert stats["ticks"] == stats["scored"] + sum(stats["dropped"].values()), stats
    debug.close()


def test_a_node_on_stale_parameters_says_where_its_configuration_came_from_and_the_documented_set_replaces_it(
    ros, tiny_folder, images
):
    """A node started without flags takes ~regions/~recognizers from roscore (here: an earlier run's, for a
    bigger camera). It says so at start, waits for the first frame without calling it a stall, skips frames
    the box does not fit with one throttled warning (counted in ~stats), and the README's list form of
    `rosparam set` replaces the regions, where a dict would have been merged into them."""
    sentences = {"positive": "Melted liquid butter in the pan", "negative": "Unmelted solid butter"}
    _rostool(ros, "rosparam", "set", "/stale/regions", json.dumps({"pan": [120, 80, 400, 300], "lid": [0, 0, 50, 50]}))
    _rostool(
        ros, "rosparam", "set", "/stale/recognizers", json.dumps([{**sentences, "threshold": 2.0, "region": "pan"}])
    )
    node = Node(ros, tiny_folder, "image:=/stale/image", name="stale")
    scores = Inbox("/stale/scores", Float32MultiArray)
    publisher = rospy.Publisher("/stale/image", Image, queue_size=100)
    _connected(publisher, scores)
    time.sleep(3.0)  # longer than the stall warning's 2 s at 10 Hz, before any frame
    stats = rospy.ServiceProxy("/stale/stats", Trigger)
    _publish(publisher, images[:12], start=700.0)
    deadline = time.monotonic() + 30
    while json.loads(stats().message)["dropped"].get("a region lies outside the frame", 0) < 12:
        assert time.monotonic() < deadline, stats().message
        time.sleep(0.1)
    assert scores.messages == []  # nothing scored on a frame the box does not fit

    # the README's way: a list replaces every region (a dict would merge: "lid" would stay)
    _rostool(ros, "rosparam", "set", "/stale/regions", json.dumps([{"name": "pan", "box": [20, 10, 280, 220]}]))
    assert "success: True" in _rostool(ros, "rosservice", "call", "/stale/reload")
    _publish(publisher, images[:3], start=800.0, answered=scores)
    assert len(scores.wait(3)) == 3
    final = json.loads(stats().message)
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    assert rospy.get_param("/stale/regions") == [{"name": "pan", "box": [20, 10, 280, 220]}]
    assert final["scored"] == 3 and final["dropped"]["a region lies outside the frame"] == 12, final

    lines = output.splitlines()
    (started,) = [line for line in lines if "configured from the parameter server" in line]
    assert "'Melted liquid butter in the pan'@pan >= 2" in started and "pan [120, 80, 400, 300]" in started
    assert "lid [0, 0, 50, 50]" in started and "adhoc:" not in started  # the sentence, not its hash
    assert sum("waiting for the first frame on /stale/image" in line for line in lines) == 1
    first = next(i for i, line in enumerate(lines) if "first frame on /stale/image" in line and "waiting" not in line)
    assert not any("stopped" in line for line in lines[:first]), output  # no stall before any frame came
    outside = [line for line in lines if "lies outside" in line]
    assert len(outside) == 1 and "'pan' (120,80,400,300)" in outside[0] and "320x240" in outside[0], output
    (reloaded,) = [line for line in lines if "reloaded from the parameter server" in line]
    assert "pan [20, 10, 280, 220]" in reloaded and "lid" not in reloaded
    assert json.loads(scores.messages[0].layout.dim[1].label)["positive"] == [sentences["positive"]]
    scores.close()


def test_the_shipped_node_script_says_how_to_point_it_at_cookstate(tmp_path):
    script = REPO / "ros" / "cookstate_ros" / "scripts" / "cookstate_node"
    bare = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}  # a shell where the venv is not active
    missing = subprocess.run([str(script), "--help"], env=bare, capture_output=True, text=True, timeout=60)
    assert missing.returncode == 127 and "COOKSTATE=" in missing.stderr, missing.stderr
    assert "activate" in missing.stderr
    pointed = subprocess.run(
        [str(script), "--help"],
        env={**bare, "COOKSTATE": str(Path(sys.executable).parent / "cookstate"), **_python_path()},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert pointed.returncode == 0 and "usage: cookstate ros" in pointed.stdout, pointed.stderr


def _python_path() -> dict:
    return {"PYTHONPATH": os.environ["PYTHONPATH"]} if "PYTHONPATH" in os.environ else {}


@pytest.mark.parametrize("fault", ["frames that do not decode", "frames in an encoding it cannot read"])
def test_a_failure_that_persists_is_logged_once_and_ends_the_node_for_respawn(ros, tiny_folder, images, fault):
    name = "failing" + str(len(fault))
    node = Node(ros, tiny_folder, "--prompt", "melting:b", "--region", ENTIRE, f"image:=/{name}/image", name=name)
    publisher = rospy.Publisher(f"/{name}/image", Image, queue_size=100)
    _connected(publisher)
    for k in range(120):  # 10 Hz of stamps, sent at 20 Hz: the node keeps up, each frame a tick
        undecodable = fault.startswith("frames that")
        message = _raw(images[0], 50.0 + k / 10, encoding="bgr8" if undecodable else "bayer_rggb8")
        if undecodable:
            message.data = message.data[:100]
        publisher.publish(message)
        time.sleep(0.05)
        if node.process.poll() is not None:
            break
    code, output = node.stop()
    assert code == 1 and "Traceback" not in output, output
    assert f"/{name}/image" in output and "in a row" in output, output
    said = "cannot be decoded" if fault.startswith("frames that") else "skipped the frame"
    logged = [line for line in output.splitlines() if said in line and ("[WARN]" in line or "[ERROR]" in line)]
    assert len(logged) == 1, output  # not once a frame


def test_failures_spread_over_frames_that_did_not_fail_do_not_end_the_node(ros, tiny_folder, images):
    """ "In a row" means in a row: 40 frames in an encoding it cannot read, each followed by a frame that decodes
    but that the box does not fit (skipped for the box, the frame's fault, not a failure). The node used to
    reset its count only on a scored frame, so these 40 failures ended it; now it lives, and counts them."""
    name = "spread"
    node = Node(
        ros, tiny_folder, "--prompt", "melting:b", "--region", "big=0,0,600,400", f"image:=/{name}/image", name=name
    )
    publisher = rospy.Publisher(f"/{name}/image", Image, queue_size=100)
    _connected(publisher)
    for k in range(80):
        publisher.publish(_raw(images[0], 60.0 + k / 10, encoding="bayer_rggb8" if k % 2 == 0 else "bgr8"))
        time.sleep(0.05)
    time.sleep(0.5)
    stats = json.loads(rospy.ServiceProxy(f"/{name}/stats", Trigger)().message)
    alive = node.process.poll() is None
    code, output = node.stop()
    assert alive and code == 0 and "Traceback" not in output, output
    assert stats["unreadable"] == 40 and stats["dropped"] == {"a region lies outside the frame": 40}, stats


def test_a_sigterm_at_the_commands_first_moment_ends_the_node_with_exit_0(ros, tiny_folder):
    # a signal is how roslaunch ends a node, whenever it comes: before rospy's handlers too (exit 0, never 130)
    process = subprocess.Popen(
        [sys.executable, "-m", "cookstate.cli", "ros", str(tiny_folder), "--prompt", "melting:b", "__name:=early"],
        env=ros, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    Node.started.append(SimpleNamespace(process=process))
    wait_until_it_catches(process, signal.SIGTERM)
    process.send_signal(signal.SIGTERM)
    output = process.communicate(timeout=30)[0]
    assert process.returncode == 0 and "Traceback" not in output, (process.returncode, output)


def test_rosbag_play_fires_at_the_sample_detect_finds_offline_and_start_rearms(ros, tiny_folder, pot_video, tmp_path):
    compressed = "/camera/rgb/image_rect_color/compressed"
    bag = write_bag(tmp_path / "recording.bag", video_frames(pot_video), "ros1", topic=compressed, compressed="jpeg")
    scored = cli(
        "run", tiny_folder, bag, "--region", ENTIRE, "--prompt", "melting:b", "--int8", "--out", tmp_path / "s"
    )
    assert scored.returncode == 0, scored.stderr
    recognizer = tmp_path / "melt.json"
    calibrated = cli(
        "calibrate", tmp_path / "s" / "series.csv", "--at", "1.5", "--region", "entire", "--out", recognizer
    )
    assert calibrated.returncode == 0, calibrated.stderr
    offline = cli("detect", recognizer, bag, "--topic", compressed, "--int8", "--json")  # the node's precision
    expected = json.loads(offline.stdout)
    assert expected["detected"], offline.stderr

    node = Node(
        ros,
        tiny_folder,
        "--recognizer",
        recognizer,
        "--int8",
        "--transport",
        "compressed",
        "image:=/camera/rgb/image_rect_color",
        "state:=/inference_probability_sma/state",
    )
    state, event = Inbox("/inference_probability_sma/state", String), Inbox("/cookstate/event", String)
    _connected(state, event)
    for play in range(2):
        if play:
            assert "success: True" in _rostool(ros, "rosservice", "call", "/cookstate/start")
        _rostool(ros, "rosbag", "play", "-q", "-d", "1", str(bag))
        state.wait(play + 1)
    code, output = node.stop()
    assert code == 0, output
    assert len(state.messages) == 2 and len(event.messages) == 2, output
    positive = Model(tiny_folder).prompt_sentences(json.loads(recognizer.read_text())["prompt"]).positive
    assert [m.data for m in state.messages] == [positive, positive]
    assert [json.loads(m.data)["t"] for m in event.messages] == pytest.approx([expected["t"]] * 2, abs=1e-6)
    state.close()
    event.close()


def test_roslaunch_starts_the_node_from_the_shipped_package(ros, tiny_folder, tmp_path):
    env = {
        **ros,
        "ROS_PACKAGE_PATH": f"{REPO / 'ros'}:{ros.get('ROS_PACKAGE_PATH', '')}".rstrip(":"),
        "PATH": f"{Path(sys.executable).parent}:{ros['PATH']}",
    }
    launch = subprocess.Popen(
        [
            "roslaunch",
            "cookstate_ros",
            "cookstate.launch",
            f"model:={tiny_folder}",
            f"args:=--prompt melting:b --region {ENTIRE}",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        rospy.wait_for_service("/cookstate/start", timeout=60)
        topics = dict(rospy.get_published_topics())
        assert topics.get("/inference_probability_sma/state") == "std_msgs/String"
    finally:
        os.killpg(launch.pid, signal.SIGINT)
        output = launch.communicate(timeout=60)[0]
    assert "Traceback" not in output, output


def test_without_rospy_the_command_names_the_debian_packages(tiny_folder):
    block = textwrap.dedent(
        """
        import sys
        class _Block:
            def find_spec(self, name, path=None, target=None):
                if name.split('.')[0] in ('rospy', 'sensor_msgs', 'std_msgs', 'std_srvs'):
                    raise ImportError(f'{name} is not installed (blocked by the test)')
        sys.meta_path.insert(0, _Block())
        from cookstate.cli import main
        sys.exit(main(sys.argv[1:]))
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", block, "ros", str(tiny_folder), "--prompt", "melting:b"], capture_output=True, text=True
    )
    assert result.returncode == 2 and "apt-get install python3-rospy" in result.stderr
    assert "Traceback" not in result.stderr


def _echo(env, topic, wanted, timeout=30.0):
    """`rostopic echo TOPIC` (Debian's tool) until a message satisfies `wanted` (its YAML, as a dict); that
    message, and the seconds it took. rostopic prints '---' after each message."""
    import yaml

    echo = subprocess.Popen(
        ["rostopic", "echo", topic], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    began, text = time.monotonic(), ""
    reader = threading.Timer(timeout, echo.kill)  # a silent topic: readline would wait for ever
    reader.start()
    try:
        for line in echo.stdout:
            if line.strip() != "---":
                text += line
                continue
            message, text = yaml.safe_load(text), ""
            if isinstance(message, dict) and wanted(message):
                return message, time.monotonic() - began
        raise AssertionError(f"no message on {topic} as wanted within {timeout:g} s")
    finally:
        reader.cancel()
        echo.kill()
        echo.communicate()


def _status(message, name):
    """The node's DiagnosticStatus in a /diagnostics message (as rostopic echo prints it), or None."""
    return next((s for s in message.get("status", []) if s["name"] == f"{name}: pace and frames"), None)


def _values(status) -> dict:
    return {pair["key"]: pair["value"] for pair in status["values"]}


def test_a_node_slower_than_its_pace_warns_in_its_log_stats_and_diagnostics(ros, tiny_folder):
    """A pace the node cannot keep (1000 Hz of stamps, sent as fast as this process can): within 15 s it logs
    the throttled falling-behind warning with the scored rate and the time its SMA window then spans,
    `rostopic echo /diagnostics` shows WARN with the rate, and ~stats says the same."""
    node = Node(
        ros,
        tiny_folder,
        "--prompt",
        "melting:b",
        "--region",
        "pot=0,0,64,48",
        "--rate",
        "1000",
        "image:=/fast/image",
        name="fast",
    )
    publisher = rospy.Publisher("/fast/image", Image, queue_size=10)
    _connected(publisher)
    frame = np.random.default_rng(3).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    streaming = threading.Event()
    streaming.set()

    def camera():
        k = 0
        while streaming.is_set():
            publisher.publish(_raw(frame, 100.0 + k / 1000))  # stamps 1 ms apart
            k += 1
            time.sleep(0.0005)

    began, wall_began = time.monotonic(), time.time()
    stream = threading.Thread(target=camera, daemon=True)
    stream.start()
    try:
        message, _ = _echo(ros, "/diagnostics", lambda m: (_status(m, "fast") or {}).get("level") == 1, timeout=30.0)
        warned_after = time.monotonic() - began
        stats = json.loads(rospy.ServiceProxy("/fast/stats", Trigger)().message)
    finally:
        streaming.clear()
        stream.join()
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    status = _status(message, "fast")
    values = _values(status)
    assert warned_after < 15.0 and "falling behind" in status["message"] and "of 1000 Hz" in status["message"]
    assert float(values["rate_hz"]) == 1000.0 and 0 < float(values["scored_hz"]) < 800.0, values
    assert "events come late" in status["message"]
    pace = stats["pace"]
    assert pace["behind"] and pace["rate_hz"] == 1000.0 and pace["scored_hz"] < 800.0, pace
    assert pace["window_spans_s"] == pytest.approx(10 / pace["scored_hz"], rel=1e-2)
    warnings = [line for line in output.splitlines() if "[WARN]" in line and "falling behind" in line]
    assert warnings, output
    logged_at = float(warnings[0].split("[", 2)[2].split("]")[0])  # rospy: [WARN] [epoch seconds]: ...
    assert logged_at - wall_began < 15.0, warnings[0]
    spans = re.search(r"the SMA of 10 samples spans ([0-9.e+-]+) s", status["message"])
    # the message's rate is the unrounded one, the key-value's is rounded to 3 digits
    assert spans and float(spans[1]) == pytest.approx(10 / float(values["scored_hz"]), rel=2e-2), status["message"]
    assert "the SMA of 10 samples spans" in warnings[0] and "not 0.01 s" in warnings[0], warnings[0]
    assert len(warnings) <= 1 + (time.monotonic() - began) / 10  # throttled: once per 10 s at most


def test_stats_and_diagnostics_show_threads_encoder_rate_and_regions(ros, tiny_folder, images):
    """At pace: ~stats carries the thread count and why, the encoder that ran, the scored rate (10 Hz of 10)
    and the regions encoded, as the start-up log says them; /diagnostics says OK at pace, then ERROR once the
    frames stop."""
    node = Node(
        ros, tiny_folder, "--prompt", "melting:b", "--region", ENTIRE, "--int8", "image:=/paced/image", name="paced"
    )
    scores = Inbox("/paced/scores", Float32MultiArray)
    publisher = rospy.Publisher("/paced/image", Image, queue_size=100)
    _connected(publisher, scores)
    _publish(publisher, (images * 3)[:60], start=300.0, answered=scores)  # 6 s of stamps, each frame scored
    stats = json.loads(rospy.ServiceProxy("/paced/stats", Trigger)().message)
    at_pace, _ = _echo(ros, "/diagnostics", lambda m: _status(m, "paced") is not None, timeout=10.0)
    stopped, _ = _echo(ros, "/diagnostics", lambda m: (_status(m, "paced") or {}).get("level") == 2, timeout=15.0)
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    assert isinstance(stats["threads"], int) and stats["threads"] >= 1 and stats["threads_reason"], stats
    assert stats["encoder"]["precision"] == "int8" and stats["regions_encoded"] == ["entire"], stats
    assert stats["pace"]["scored_hz"] == 10.0 and not stats["pace"]["behind"], stats
    assert stats["pace"]["window_spans_s"] == 1.0 and stats["scored"] == 60, stats
    ok = _status(at_pace, "paced")
    assert ok["level"] == 0 and "at pace" in ok["message"], ok
    assert _values(ok)["threads"] == str(stats["threads"]) and _values(ok)["encoder"] == "int8"
    assert "no frame on /paced/image" in _status(stopped, "paced")["message"]
    (started,) = [line for line in output.splitlines() if "image encoder" in line]
    # with threads auto the count and its reason may have changed since the start: the line says its own
    said = re.search(r"image encoder (\w+) \((.+)\), (\d+) threads? \((.+)\); regions encoded: (.+)$", started)
    assert said and said[1] == "int8" and int(said[3]) >= 1 and said[5] == "entire", started
    assert "cosine" in said[2] and "to fp32 on 4 check images on this CPU" in said[2], started  # checked here
    assert said[4].startswith("paced at 10 Hz, 1 crop"), started
    scores.close()


def _own_roscore(port: int, home: Path) -> tuple[subprocess.Popen, dict]:
    """A roscore of this test's own on `port` (the module's master stays up): the process and the environment
    that points at it."""
    import rosgraph

    env = {**os.environ, "ROS_MASTER_URI": f"http://127.0.0.1:{port}", "ROS_HOSTNAME": "127.0.0.1"}
    env["ROS_HOME"] = str(home)
    core = subprocess.Popen(
        ["roscore", "-p", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 60
    while not rosgraph.is_master_online(master_uri=env["ROS_MASTER_URI"]):
        assert core.poll() is None and time.monotonic() < deadline, f"roscore on port {port} did not come up"
        time.sleep(0.2)
    return core, env


def _kill(core: subprocess.Popen, env: dict) -> None:
    """roscore killed outright, as a crash or `kill -9` leaves it: roscore, its master and its rosout (each in a
    process group of its own, so found by asking the master and rosout for their pids)."""
    try:
        pids = _master_pids(env)
    except Exception:  # already gone: nothing more to kill
        pids = []
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    if core.poll() is None:
        os.killpg(core.pid, signal.SIGKILL)
        core.wait(timeout=20)


def _stats_answer(env, service="/cookstate/stats", timeout=60.0) -> dict:
    """~stats called with Debian's rosservice until it answers; its JSON."""
    deadline = time.monotonic() + timeout
    while True:
        result = subprocess.run(["rosservice", "call", service], env=env, capture_output=True, text=True, timeout=30)
        if result.returncode == 0 and "success: True" in result.stdout:
            import yaml

            return json.loads(yaml.safe_load(result.stdout)["message"])
        assert time.monotonic() < deadline, f"{service} did not answer: {result.stdout}{result.stderr}"
        time.sleep(0.5)


def _master_pids(env) -> list[int]:
    """The pids of a roscore's master and rosout (each in a process group of its own), asked of them."""
    import xmlrpc.client

    import rosgraph

    master = rosgraph.Master("/cookstate_test_killer", master_uri=env["ROS_MASTER_URI"])
    rosout = xmlrpc.client.ServerProxy(master.lookupNode("/rosout")).getPid("/cookstate_test_killer")[2]
    return [master.getPid(), rosout]


def _own_node(tiny_folder, env, *ros_args) -> subprocess.Popen:
    command = [sys.executable, "-m", "cookstate.cli", "ros", str(tiny_folder), "--prompt", "melting:b"]
    command += ["--region", ENTIRE, *ros_args]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.parametrize("restarted", [False, True])
def test_a_node_whose_roscore_is_gone_ends_non_zero_within_5_s(tiny_folder, tmp_path, restarted):
    """roscore killed (and, in the second case, started again on the same port, where the node used to go on
    orphaned: no topics, no services, no parameters; the node is paused meanwhile, so that it meets a master
    that answers but does not know it): the node logs why and exits 1 within 5 s; for a master that does not
    answer, after its ~master_timeout (2 s here)."""
    from benchmarks.roscore import free_port

    port = free_port()
    core, env = _own_roscore(port, tmp_path)
    node = _own_node(tiny_folder, env, "_master_timeout:=2")
    try:
        _stats_answer(env)
        if restarted:  # paused meanwhile, so it first sees a master that answers but no longer knows it
            node.send_signal(signal.SIGSTOP)
        _kill(core, env)
        if restarted:
            core, env = _own_roscore(port, tmp_path)
            node.send_signal(signal.SIGCONT)
        killed = time.monotonic()
        try:
            node.wait(timeout=30)
        except subprocess.TimeoutExpired:
            node.kill()
        took = time.monotonic() - killed
        output = node.communicate(timeout=30)[0]
    finally:
        if node.poll() is None:
            node.kill()
            node.communicate()
        _kill(core, env)
    assert node.returncode == 1 and took < 5.0, (node.returncode, took, output)
    said = "no longer knows this node" if restarted else "does not answer"
    assert f"the master at http://127.0.0.1:{port}" in output and said in output, output
    assert "Traceback" not in output, output


def test_a_master_that_does_not_answer_for_3_s_costs_the_node_nothing(tiny_folder, tmp_path):
    """A busy or remote master (its processes stopped for 3 s, so calls to it time out): the node goes on, not
    reloaded nor re-armed (it used to end after 1.5 s), and ~stats answers once the master is back."""
    from benchmarks.roscore import free_port

    core, env = _own_roscore(free_port(), tmp_path)
    node = _own_node(tiny_folder, env)
    try:
        _stats_answer(env)
        pids = _master_pids(env)
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
        time.sleep(3.0)
        for pid in pids:
            os.kill(pid, signal.SIGCONT)
        time.sleep(2.0)  # the watch's next polls find the master again
        still_running = node.poll() is None
        stats = _stats_answer(env, timeout=20.0) if still_running else None
        node.send_signal(signal.SIGTERM)
        output = node.communicate(timeout=30)[0]
    finally:
        if node.poll() is None:
            node.kill()
            node.communicate()
        _kill(core, env)
    assert still_running and node.returncode == 0, (node.returncode, output)
    assert stats is not None and "the master at" not in output and output.count("configured from") == 1, output


def test_under_the_readmes_launch_file_the_node_comes_back_after_roscore_returns(tiny_folder, tmp_path):
    """The shipped launch file (respawn): roscore killed and started again on its port; the node ends, roslaunch
    starts it again, it configures itself from its arguments (not from the lost parameter server) and answers
    ~stats; `rosparam get` shows its regions again."""
    from benchmarks.roscore import free_port

    port = free_port()
    core, env = _own_roscore(port, tmp_path)
    env["ROS_PACKAGE_PATH"] = f"{REPO / 'ros'}:{env.get('ROS_PACKAGE_PATH', '')}".rstrip(":")
    env["PATH"] = f"{Path(sys.executable).parent}:{env['PATH']}"
    launch = subprocess.Popen(
        [
            "roslaunch",
            "cookstate_ros",
            "cookstate.launch",
            f"model:={tiny_folder}",
            f"args:=--prompt melting:b --region {ENTIRE}",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        first = _stats_answer(env, timeout=90)
        _kill(core, env)
        core, env2 = _own_roscore(port, tmp_path)
        again = _stats_answer(env, timeout=90)
        regions = subprocess.run(["rosparam", "get", "/cookstate/regions"], env=env, capture_output=True, text=True)
    finally:
        os.killpg(launch.pid, signal.SIGINT)
        try:
            output = launch.communicate(timeout=60)[0]
        except subprocess.TimeoutExpired:
            os.killpg(launch.pid, signal.SIGKILL)
            output = launch.communicate()[0]
        _kill(core, env)
    assert first["regions_encoded"] == again["regions_encoded"] == ["entire"], (first, again)
    assert "exit code 1" in output and "[cookstate-1] restarting process" in output, output[-4000:]
    assert "no longer knows this node" in output or "does not answer" in output, output
    import yaml

    assert yaml.safe_load(regions.stdout) == [{"name": "entire", "box": [20, 10, 280, 220]}], regions.stdout


def test_the_node_and_run_score_the_same_ticks_on_a_bag_with_a_bad_frame(ros, tiny_folder, pot_video, tmp_path):
    """30 fps at 10 Hz, the JPEG at 0.1 s garbled: offline (`run` on the bag, the Sampler of every source) and
    the node under `rosbag play` score the same frames (0, 4, 6, 9, 12, ...): the bad frame leaves its tick to
    the next one. The node used to take the tick when the frame came and drop it when the decode failed."""
    import csv

    compressed = "/bad/image/compressed"
    bag = write_bag(
        tmp_path / "bad.bag", video_frames(pot_video), "ros1", topic=compressed, compressed="jpeg", garbled=[3]
    )
    scored = cli("run", tiny_folder, bag, "--region", ENTIRE, "--prompt", "melting:b", "--out", tmp_path / "s")
    assert scored.returncode == 0, scored.stderr
    with open(tmp_path / "s" / "series.csv") as file:
        rows = list(csv.DictReader(file))
    offline_t = [float(row["t"]) for row in rows]
    assert offline_t[:5] == pytest.approx([0.0, 4 / 30, 0.2, 0.3, 0.4], abs=1e-3)  # frame 4 took tick 1

    node = Node(
        ros,
        tiny_folder,
        "--prompt",
        "melting:b",
        "--region",
        ENTIRE,
        "--transport",
        "compressed",
        "image:=/bad/image",
        name="badbag",
    )
    scores = Inbox("/badbag/scores", Float32MultiArray)
    _connected(scores)
    _rostool(ros, "rosbag", "play", "-q", "-d", "1", "-r", "0.5", str(bag))  # half speed: every tick is scored
    scores.wait(len(rows), timeout=30)
    stats = json.loads(rospy.ServiceProxy("/badbag/stats", Trigger)().message)
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    assert stats["dropped"] == {} and stats["undecodable"] == 1, stats  # a drop here: this machine was too busy
    assert stats["ticks"] == stats["scored"] == len(rows), (stats, len(rows))
    offline = [float(row["p_pos"]) for row in rows]
    assert [m.data[0] for m in scores.messages] == pytest.approx(offline, abs=1e-5)
    assert "cannot be decoded" in output
    scores.close()


def test_a_region_no_recogniser_watches_is_encoded_only_while_its_scores_are_read(ros, tiny_folder, images, tmp_path):
    """A recogniser on `pot`, and `lid` beside it: with nobody on ~scores, ~sma or ~debug_image, only `pot` is
    encoded (~stats, and the start-up line says so); once ~scores has a subscriber, `lid` is encoded too and
    its scores are the offline ones."""
    model = Model(tiny_folder)
    pot, lid = Region.parse("pot=20,10,200,150"), Region.parse("lid=120,80,160,120")
    recognizer = tmp_path / "pot.json"
    Recognizer(threshold=2.0, region="pot", prompt="melting:b", box=pot.box).save(recognizer)
    node = Node(
        ros,
        tiny_folder,
        "--recognizer",
        recognizer,
        "--region",
        "lid=120,80,160,120",
        "image:=/lidded/image",
        name="lidded",
    )
    publisher = rospy.Publisher("/lidded/image", Image, queue_size=100)
    stats = rospy.ServiceProxy("/lidded/stats", Trigger)
    _connected(publisher)

    def scored(count):
        deadline = time.monotonic() + 30
        while (answer := json.loads(stats().message))["scored"] < count:
            assert time.monotonic() < deadline, answer
            time.sleep(0.05)
        return answer

    for number, image in enumerate(images[:5]):
        publisher.publish(_raw(image, 900.0 + number / 10))
        scored(number + 1)  # each frame scored before the next: none overwritten
    unread = scored(5)
    scores = Inbox("/lidded/scores", Float32MultiArray)
    _connected(scores)
    _publish(publisher, images[5:8], start=901.0, answered=scores)
    read = scored(8)
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    assert unread["regions_encoded"] == ["pot"] and unread["regions_skipped"] == ["lid"], unread
    assert read["regions_encoded"] == ["lid", "pot"] and read["regions_skipped"] == [], read  # the flags' first
    offline = [model.score(image, [lid, pot], ["melting:b"]).p_pos[:, 0] for image in images[5:8]]
    assert [list(m.data) for m in scores.messages] == [pytest.approx(list(o), abs=1e-6) for o in offline]
    assert "regions encoded: pot; lid only while ~scores, ~sma or ~debug_image is subscribed" in output, output
    scores.close()


def test_the_node_takes_its_recognizers_rate_and_warns_at_another(ros, tiny_folder, tmp_path):
    """A recogniser calibrated at 0.5 Hz: the node samples at 0.5 Hz unless told otherwise, and `~recognizers`
    carries the rate; at --rate 1 it warns that the window then spans another time."""
    recognizer = tmp_path / "slow.json"
    Recognizer(threshold=2.0, region="entire", prompt="melting:b", box=[20, 10, 280, 220], rate_hz=0.5).save(recognizer)
    default = Node(ros, tiny_folder, "--recognizer", recognizer, "image:=/slow/image", name="slow")
    (carried,) = rospy.get_param("/slow/recognizers")
    pace = json.loads(rospy.ServiceProxy("/slow/stats", Trigger)().message)["pace"]
    code, output = default.stop()
    assert code == 0 and pace["rate_hz"] == 0.5 and carried["rate_hz"] == 0.5, (pace, carried)
    assert "/slow/image at 0.5 Hz" in output and "calibrated at" not in output, output
    other = Node(ros, tiny_folder, "--recognizer", recognizer, "--rate", "1", "image:=/slow/image", name="quick")
    code, output = other.stop()
    assert code == 0, output
    warned = [line for line in output.splitlines() if "[WARN]" in line and "calibrated at 0.5 Hz" in line]
    assert len(warned) == 1 and "--rate 1 samples at 1 Hz, where it spans 10 s" in warned[0], output


def test_an_ensemble_recogniser_fires_in_the_node_at_the_sample_detect_finds(ros, untrained_tiny_folder, pot_video,
                                                                            images, tmp_path):  # fmt: skip
    """A weighted ensemble (the tuner's file format) in `--recognizer` and in `~recognizers`: the node's event
    time equals `detect` on the same video (random weights: machinery, not recognition)."""
    from test_ensemble import _ensemble

    from cookstate.runtime.stored.embeddingfile import Embeddings
    from cookstate.runtime.stored.weightedruns import calibrate_recognizer
    from cookstate.runtime.towers.scoring import TextSide

    ran = cli(
        "run", untrained_tiny_folder, pot_video, "--region", ENTIRE, "--prompt", "maillard:a", "--out", tmp_path / "s"
    )
    assert ran.returncode == 0, ran.stderr
    probe = Recognizer(
        threshold=0.0, region="entire", ensemble=_ensemble(untrained_tiny_folder), box=[20, 10, 280, 220]
    )
    recognizer, _ = calibrate_recognizer(
        Embeddings.load(tmp_path / "s"), TextSide.open(untrained_tiny_folder), probe, 1.5
    )
    path = tmp_path / "ensemble.json"
    recognizer.save(path)
    offline = cli("detect", path, pot_video, "--json")
    expected = json.loads(offline.stdout)
    assert expected["detected"], offline.stderr

    node = Node(ros, untrained_tiny_folder, "--recognizer", path, "image:=/pot/image")
    event, scores = Inbox("/cookstate/event", String), Inbox("/cookstate/scores", Float32MultiArray)
    publisher = rospy.Publisher("/pot/image", Image, queue_size=100)
    _connected(publisher, event, scores)
    _publish(publisher, images, answered=scores)
    params = rospy.get_param("/cookstate/recognizers")
    code, output = node.stop()
    assert code == 0 and "Traceback" not in output, output
    assert [json.loads(m.data)["t"] for m in event.messages] == [expected["t"]], output
    assert json.loads(event.messages[0].data)["prompt"] == recognizer.prompt
    assert params[0]["ensemble"] == recognizer.ensemble.to_json()  # ~recognizers carries the weights
    event.close()
    scores.close()
