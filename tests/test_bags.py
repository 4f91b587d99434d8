"""Bags as sources: ROS 1 and ROS 2 bags written with rosbags' own writers (and one by Debian's rosbag)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
from bagmaker import EPOCH_NS, image_message, video_frames, write_bag
from conftest import cli_in_process, make_video

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.frames.rosimage import to_bgr
from cookstate.runtime.stored.seriescsv import read_series

TOPIC = "/camera/rgb/image_rect_color"
PROMPTS = ["--prompt", "vaporization:b", "--prompt", "melting:b"]
REGIONS = ["--region", "entire=20,10,280,220", "--region", "contents=100,70,120,100"]
DEBIAN_PYTHON = "/usr/bin/python3"


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    return make_video(tmp_path_factory.mktemp("bagvideo") / "pot.avi", seconds=3.0, fps=30, seed=7)


@pytest.fixture(scope="module")
def frames(video):
    return video_frames(video)


@pytest.fixture(scope="module")
def bags(tmp_path_factory, frames) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bags")
    return {
        "ros1": write_bag(folder / "raw.bag", frames, "ros1"),
        "db3": write_bag(folder / "raw_db3", frames, "db3"),
        "mcap": write_bag(folder / "raw_mcap", frames, "mcap"),
        "mcap-file": write_bag(folder / "raw.mcap", frames, "mcap-file"),
        "ros1-jpeg": write_bag(folder / "jpeg.bag", frames, "ros1", topic=TOPIC + "/compressed", compressed="jpeg"),
        "db3-jpeg": write_bag(folder / "jpeg_db3", frames, "db3", topic=TOPIC + "/compressed", compressed="jpeg"),
    }


def run(model, source, out, *extra):
    result = cli_in_process("run", model, source, *REGIONS, *PROMPTS, "--out", out, *extra)
    assert result.returncode == 0, result.stderr
    return (out / "series.csv").read_bytes()


def test_a_raw_bag_of_a_videos_frames_gives_exactly_the_videos_series(tiny_folder, video, bags, tmp_path):
    from_video = run(tiny_folder, video, tmp_path / "video")
    from_bag = run(tiny_folder, bags["ros1"], tmp_path / "bag")
    assert from_bag == from_video  # same samples, t and p_pos, to the last bit
    assert len(read_series(tmp_path / "bag").get("entire", "melting:b").t) == 30


@pytest.mark.parametrize("kind", ["db3", "mcap", "mcap-file"])
def test_ros2_bags_give_the_ros1_bags_series(tiny_folder, bags, tmp_path, kind):
    assert run(tiny_folder, bags[kind], tmp_path / kind) == run(tiny_folder, bags["ros1"], tmp_path / "ros1")


# (storage, metadata version, definitions stored): every ROS 2 format rosbags reads. A .db3 before Iron's
# version 8 has no definitions table; MCAP bags store them from Humble on, but may lack them.
ROS2_FORMATS = [
    *[("db3", version, False) for version in (4, 5, 6, 7, 8, 9)],
    *[("db3", version, True) for version in (8, 9)],
    *[("mcap", version, stored) for version in (4, 5, 6, 7, 8, 9) for stored in (True, False)],
]


def _frames_of(bag, **options):
    from cookstate.runtime.frames.bags import BagSource

    with BagSource(bag, **options) as source:
        return [(f.t, f.index, f.image) for f in source]


@pytest.mark.parametrize("storage, version, stored", ROS2_FORMATS)
def test_ros2_bags_of_every_distro_read_as_the_ros1_bag(frames, bags, tmp_path, storage, version, stored):
    bag = write_bag(tmp_path / "b", frames[:12], storage, version=version, definitions=stored, compressed="jpeg")
    expected = _frames_of(bags["ros1-jpeg"])[:4]  # 12 frames at 30 fps, 10 Hz: 4 samples
    got = _frames_of(bag)
    assert [(t, i) for t, i, _ in got] == [(t, i) for t, i, _ in expected]
    assert all(np.array_equal(a, b) for (_, _, a), (_, _, b) in zip(got, expected))


def test_a_ros2_bag_with_definitions_of_other_types_only_reads_its_images_by_the_standard_types(frames, tmp_path):
    import sqlite3

    bag = write_bag(tmp_path / "mixed", frames[:6], "db3", version=9)
    database = next(bag.glob("*.db3"))
    with sqlite3.connect(database) as connection:
        connection.execute("DELETE FROM message_definitions")
        connection.execute(
            "INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition, "
            "type_description_hash) VALUES ('std_msgs/msg/String', 'ros2msg', 'string data', '')"
        )
    assert len(_frames_of(bag)) == 2


def test_a_humble_bag_runs_as_the_ros1_bag_does(tiny_folder, frames, bags, tmp_path):
    humble = write_bag(tmp_path / "humble", frames, "db3", version=5, definitions=False)
    assert run(tiny_folder, humble, tmp_path / "h") == run(tiny_folder, bags["ros1"], tmp_path / "ros1")


def test_compressed_ros1_and_ros2_bags_agree(tiny_folder, bags, tmp_path):
    ros1 = run(tiny_folder, bags["ros1-jpeg"], tmp_path / "a")
    assert run(tiny_folder, bags["db3-jpeg"], tmp_path / "b") == ros1


def test_run_json_maps_events_back_to_robot_time(tiny_folder, bags, frames, tmp_path):
    run(tiny_folder, bags["ros1-jpeg"], tmp_path / "r", "--topic", TOPIC + "/compressed")
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert meta["bag"] == str(bags["ros1-jpeg"]) and meta["topic"] == TOPIC + "/compressed"
    assert meta["message_type"] == "sensor_msgs/msg/CompressedImage" and meta["clock"] == "header.stamp"
    assert meta["first_stamp_ns"] == frames[0][0] and isinstance(meta["first_stamp_ns"], int)
    assert meta["status"] == "complete" and meta["samples"] == 30


def test_compressed_photographs_score_as_the_same_jpeg_files_do(tiny_folder, photos, tmp_path):
    """Real photographs as a JPEG camera topic: each sample scores exactly as `score` does on that JPEG."""
    images = [cv2.resize(cv2.imread(str(p)), (640, 480), interpolation=cv2.INTER_AREA) for p in photos]
    jpegs = []
    for number, image in enumerate(images):
        path = tmp_path / f"photo{number}.jpg"
        path.write_bytes(cv2.imencode(".jpg", image)[1].tobytes())
        jpegs.append(path)
    stamps = [EPOCH_NS + k * 100_000_000 for k in range(8)]  # 10 Hz, each photo twice
    frames = [(stamp, images[k // 2]) for k, stamp in enumerate(stamps)]
    bag = write_bag(
        tmp_path / "photos.bag", frames, "ros1", topic="/k4a/rgb/image_rect_color/compressed", compressed="jpeg"
    )
    result = cli_in_process("run", tiny_folder, bag, "--prompt", "melting:b", "--out", tmp_path / "r")
    assert result.returncode == 0, result.stderr
    scored = cli_in_process("score", tiny_folder, *jpegs, "--prompt", "melting:b", "--json")
    expected = [json.loads(line)["p_pos"] for line in scored.stdout.splitlines()]
    series = read_series(tmp_path / "r").get("full", "melting:b")
    assert series.t.tolist() == pytest.approx([k / 10 for k in range(8)])
    assert series.p_pos.tolist() == [expected[k // 2] for k in range(8)]


@pytest.mark.parametrize("encoding", ["bgr8", "rgb8", "bgra8", "rgba8", "mono8"])
@pytest.mark.parametrize("pad", [0, 3])
def test_raw_encodings_and_padded_rows_decode_to_the_same_frame(encoding, pad):
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS1_NOETIC)
    image = np.random.default_rng(3).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    message = image_message(typestore, "ros1", EPOCH_NS, image, encoding=encoding, pad=pad)
    raw = typestore.deserialize_ros1(
        typestore.serialize_ros1(message, "sensor_msgs/msg/Image"), "sensor_msgs/msg/Image"
    )
    expected = (
        cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR) if encoding == "mono8" else image
    )
    assert np.array_equal(to_bgr("sensor_msgs/Image", raw, "/cam"), expected)


@pytest.mark.parametrize("fmt", ["png", "bgr8; png compressed bgr8", "rgb8; png compressed bgr8"])
def test_png_formats_decode_losslessly(fmt):
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    image = np.random.default_rng(4).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    message = image_message(typestore, "db3", EPOCH_NS, image, compressed=fmt)
    assert np.array_equal(to_bgr("sensor_msgs/msg/CompressedImage", message, "/cam/compressed"), image)


def test_a_raw_image_whose_data_is_short_is_refused_naming_the_topic():
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS1_NOETIC)
    message = image_message(typestore, "ros1", EPOCH_NS, np.zeros((10, 10, 3), np.uint8))
    message.height = 11
    with pytest.raises(CookstateError, match="/cam.*cannot hold"):
        to_bgr("sensor_msgs/msg/Image", message, "/cam")


def test_several_image_topics_need_topic_and_an_unknown_topic_lists_them(tiny_folder, frames, tmp_path):
    bag = write_bag(tmp_path / "two.bag", frames[:6], "ros1", extra_topics=[("/head/compressed", "jpeg")])
    for extra, words in (([], "needs --topic"), (["--topic", "/nope"], "no image topic /nope")):
        result = cli_in_process("run", tiny_folder, bag, *PROMPTS, "--out", tmp_path / "o", *extra)
        assert result.returncode == 2, result.stderr
        assert words in result.stderr
        assert f"{TOPIC} (sensor_msgs/msg/Image, 6 messages)" in result.stderr
        assert "/head/compressed (sensor_msgs/msg/CompressedImage, 6 messages)" in result.stderr
        assert "Traceback" not in result.stderr and not (tmp_path / "o").exists()
    result = cli_in_process("run", tiny_folder, bag, *PROMPTS, "--topic", "/head/compressed", "--out", tmp_path / "ok")
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize(
    "options, named",
    [({"encoding": "bayer_rggb8"}, "'bayer_rggb8'"), ({"compressed": "16UC1; compressedDepth png"}, "compressedDepth")],
)
def test_an_unsupported_encoding_is_refused_before_work(tiny_folder, frames, tmp_path, options, named):
    bag = write_bag(tmp_path / "odd.bag", frames[:3], "ros1", **options)
    result = cli_in_process("run", tiny_folder, bag, *PROMPTS, "--out", tmp_path / "o")
    assert result.returncode == 2 and TOPIC in result.stderr and named in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "o").exists()


def test_a_bag_damaged_in_the_middle_keeps_the_frames_read(tiny_folder, bags, tmp_path):
    data = bytearray(bags["ros1-jpeg"].read_bytes())
    records = [i for i in range(len(data)) if data[i : i + 4] == b"op=\x02"]
    start = records[len(records) // 2] - 20
    data[start : start + 200] = bytes(200)
    damaged = tmp_path / "damaged.bag"
    damaged.write_bytes(bytes(data))
    result = cli_in_process("run", tiny_folder, damaged, *PROMPTS, "--out", tmp_path / "d")
    assert result.returncode == 1, result.stderr
    assert "damaged.bag is damaged" in result.stderr and "Traceback" not in result.stderr
    meta = json.loads((tmp_path / "d" / "run.json").read_text())
    kept = read_series(tmp_path / "d").get("full", "melting:b").t
    assert meta["status"] == "error" and "damaged" in meta["error"]
    assert meta["samples"] == len(kept) and 5 <= len(kept) < 30
    assert len((tmp_path / "d" / "series.csv").read_text().splitlines()) == 1 + 2 * len(kept)  # whole frames


@pytest.mark.parametrize("compressed", ["jpeg", None])
def test_undecodable_messages_first_and_mid_bag_are_skipped_counted_and_warned_about_once(
    tiny_folder, frames, tmp_path, compressed
):
    """As live frames are: each bad frame leaves its tick to the next frame; the run completes."""
    bag = write_bag(tmp_path / "bad.bag", frames, "ros1", compressed=compressed, garbled={0, 3, 4})
    result = cli_in_process("run", tiny_folder, bag, *PROMPTS, "--out", tmp_path / "r")
    assert result.returncode == 0, result.stderr
    assert result.stderr.count("cannot be decoded; skipped") == 1 and TOPIC in result.stderr
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert meta["status"] == "complete" and meta["undecodable"] == 3
    t = read_series(tmp_path / "r").get("full", "melting:b").t
    assert len(t) == meta["samples"] == 30  # no tick lost: frames 1 and 5 took the ticks of 0 and 3
    assert t[:3].tolist() == pytest.approx([1 / 30, 5 / 30, 0.2], abs=1e-6)


def test_a_topic_that_turns_to_garbage_ends_the_run_naming_it_and_one_of_garbage_is_refused(
    tiny_folder, frames, tmp_path
):
    from cookstate.runtime.frames.ticks import UNDECODABLE_IN_A_ROW

    bag = write_bag(tmp_path / "turns.bag", frames, "ros1", compressed="jpeg", garbled=range(30, 90))
    result = cli_in_process("run", tiny_folder, bag, *PROMPTS, "--out", tmp_path / "r")
    assert result.returncode == 1, result.stderr
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert meta["status"] == "error" and TOPIC in meta["error"]
    assert f"its last {UNDECODABLE_IN_A_ROW} frames in a row could not be decoded" in meta["error"]
    assert meta["samples"] == 10 and meta["undecodable"] == UNDECODABLE_IN_A_ROW
    garbage = write_bag(tmp_path / "garbage.bag", frames, "ros1", compressed="jpeg", garbled=range(90))
    result = cli_in_process("run", tiny_folder, garbage, *PROMPTS, "--out", tmp_path / "g")
    assert result.returncode == 2 and TOPIC in result.stderr and "cannot be decoded" in result.stderr
    assert not (tmp_path / "g").exists()


def test_a_bag_that_cannot_be_opened_fails_before_work(tiny_folder, bags, tmp_path):
    data = bags["ros1"].read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    for bag in (cut, garbage):
        result = cli_in_process("run", tiny_folder, bag, *PROMPTS, "--out", tmp_path / bag.stem)
        assert result.returncode == 2 and f"cannot open bag {bag}" in result.stderr
        assert "Traceback" not in result.stderr and not (tmp_path / bag.stem).exists()
    assert "rosbag reindex" in cli_in_process("run", tiny_folder, cut, *PROMPTS, "--out", tmp_path / "x").stderr


def test_zero_stamps_fall_back_to_receive_time_with_one_warning(tiny_folder, frames, tmp_path):
    bag = write_bag(tmp_path / "zero.bag", frames, "ros1", zero_stamps=True)
    result = cli_in_process("run", tiny_folder, bag, *PROMPTS, "--out", tmp_path / "z")
    assert result.returncode == 0, result.stderr
    assert result.stderr.count("header stamps are zero") == 1
    meta = json.loads((tmp_path / "z" / "run.json").read_text())
    assert meta["clock"] == "receive time" and meta["first_stamp_ns"] == frames[0][0] + 5_000_000
    assert read_series(tmp_path / "z").get("full", "melting:b").t.size == 30


def test_zero_and_backward_stamps_mid_bag_are_dropped_counted_and_said(tiny_folder, frames, tmp_path):
    odd = {9: 0, 21: frames[5][0]}  # on ticks 0.3 s and 0.7 s: a zero stamp, and one from before the frame kept last
    bag = write_bag(tmp_path / "odd.bag", frames, "ros1", header_stamps=odd)
    result = cli_in_process("run", tiny_folder, bag, *PROMPTS, "--out", tmp_path / "o")
    assert result.returncode == 0, result.stderr
    assert "dropped messages: 1 with a zero header stamp, 1 stamped before the frame kept last" in result.stderr
    meta = json.loads((tmp_path / "o" / "run.json").read_text())
    assert meta["dropped"] == {"zero_stamps": 1, "backwards": 1}
    times = read_series(tmp_path / "o").get("full", "melting:b").t.tolist()
    assert len(times) == 30 and times == sorted(times)
    assert 0.3 not in times and 0.333333 in times and 0.7 not in times and 0.733333 in times  # the next frames serve


def test_a_topic_given_for_a_video_is_refused(tiny_folder, video, tmp_path):
    result = cli_in_process("run", tiny_folder, video, *PROMPTS, "--topic", TOPIC, "--out", tmp_path / "o")
    assert result.returncode == 2 and "--topic" in result.stderr and "not a bag" in result.stderr


def test_without_the_ros_extra_a_bag_names_the_pip_command(tiny_folder, bags, tmp_path):
    block = textwrap.dedent(
        """
        import sys
        class _Block:
            def find_spec(self, name, path=None, target=None):
                if name.split('.')[0] == 'rosbags':
                    raise ImportError('rosbags is not installed (blocked by the test)')
        sys.meta_path.insert(0, _Block())
        from cookstate.cli import main
        sys.exit(main(sys.argv[1:]))
        """
    )
    args = ["run", tiny_folder, bags["ros1"], *PROMPTS, "--out", tmp_path / "o"]
    result = subprocess.run([sys.executable, "-c", block, *map(str, args)], capture_output=True, text=True)
    assert result.returncode == 2 and 'pip install "cookstate[ros]"' in result.stderr
    assert "Traceback" not in result.stderr


def test_select_calibrate_detect_on_a_bag_as_on_a_video(tiny_folder, bags, tmp_path):
    compressed = TOPIC + "/compressed"
    result = cli_in_process(
        "select", tiny_folder, bags["ros1-jpeg"], "--topic", compressed, *REGIONS, "--out", tmp_path / "s"
    )
    assert result.returncode == 0, result.stderr
    assert "<- best" in result.stdout
    series = read_series(tmp_path / "s")
    prompt = "melting:b"
    recognizer = tmp_path / "r.json"
    result = cli_in_process(
        "calibrate",
        tmp_path / "s" / "series.csv",
        "--at",
        "1.5",
        "--region",
        "entire",
        "--prompt",
        prompt,
        "--out",
        recognizer,
    )
    assert result.returncode == 0, result.stderr
    offline = cli_in_process("detect", recognizer, tmp_path / "s" / "series.csv", "--json")
    on_bag = cli_in_process("detect", recognizer, bags["ros1-jpeg"], "--topic", compressed, "--json")
    on_ros2 = cli_in_process("detect", recognizer, bags["db3-jpeg"], "--json")
    assert on_bag.returncode == offline.returncode == on_ros2.returncode, on_bag.stderr
    assert json.loads(on_bag.stdout) == json.loads(offline.stdout) == json.loads(on_ros2.stdout)
    expected = next(
        t
        for t, v in zip(series.get("entire", prompt).t, series.get("entire", prompt).sma)
        if v >= json.loads(recognizer.read_text())["threshold"]
    )
    assert json.loads(on_bag.stdout)["t"] == expected


def test_evaluate_plans_take_bags_with_a_topic_key(tiny_folder, bags, tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(
        textwrap.dedent(
            f"""
            model = "{tiny_folder}"
            prompts = ["vaporization:b", "melting:b"]
            topic = "{TOPIC}/compressed"
            [regions]
            entire = [20, 10, 280, 220]
            [reference]
            video = "{bags["ros1-jpeg"]}"
            annotated = 1.5
            [[unknown]]
            name = "ros2"
            video = "{bags["db3-jpeg"]}"
            annotated = 1.0
            [[unknown]]
            name = "raw"
            video = "{bags["ros1"]}"
            topic = "{TOPIC}"
            annotated = 1.0
            """
        )
    )
    result = cli_in_process("evaluate", plan, "--out", tmp_path / "e", "--json")
    assert result.returncode == 0, result.stderr
    assert result.stderr.count(": encoding: ") == 3
    again = cli_in_process("evaluate", plan, "--out", tmp_path / "e", "--json")
    assert again.returncode == 0 and "encoding" not in again.stderr  # every bag's series is reused
    assert again.stderr.count(": reused: ") == 3
    assert json.loads(again.stdout) == json.loads(result.stdout)
    rows = json.loads(result.stdout)
    assert {r["video"] for r in rows} == {"ros2", "raw"}
    meta = json.loads((tmp_path / "e" / "unknown-2" / "run.json").read_text())
    assert meta["topic"] == TOPIC and meta["message_type"] == "sensor_msgs/msg/Image"


DEBIAN_WRITER = """
import pickle, sys
import rosbag, rospy
from sensor_msgs.msg import CompressedImage, Image
frames, out = pickle.load(open(sys.argv[1], "rb")), sys.argv[2]
with rosbag.Bag(out, "w") as bag:
    for stamp_ns, height, width, pixels, jpeg in frames:
        stamp = rospy.Time(stamp_ns // 10**9, stamp_ns % 10**9)
        raw = Image(height=height, width=width, encoding="bgr8", step=width * 3, data=pixels)
        raw.header.stamp = stamp
        bag.write("/camera/rgb/image_rect_color", raw, stamp)
        compressed = CompressedImage(format="jpeg", data=jpeg)
        compressed.header.stamp = stamp
        bag.write("/camera/rgb/image_rect_color/compressed", compressed, stamp)
"""


def _debian_rosbag_available() -> bool:
    if not Path(DEBIAN_PYTHON).exists():
        return False
    check = subprocess.run([DEBIAN_PYTHON, "-c", "import rosbag, rospy, sensor_msgs.msg"], capture_output=True)
    return check.returncode == 0


def test_a_bag_written_by_debians_rosbag_reads_as_ours(tiny_folder, frames, bags, tmp_path):
    if not _debian_rosbag_available():
        if os.environ.get("CI") == "true":
            pytest.fail(
                "CI must have Debian's rosbag: apt-get install -y python3-rosbag python3-sensor-msgs python3-opencv"
            )
        pytest.skip("Debian's rosbag (python3-rosbag) is not installed here")
    import pickle

    bag, frames_file = tmp_path / "debian.bag", tmp_path / "frames.pickle"
    with open(frames_file, "wb") as handle:  # plain ints and bytes: Debian's python3 needs no numpy or OpenCV
        pickle.dump([(s, *f.shape[:2], f.tobytes(), cv2.imencode(".jpg", f)[1].tobytes()) for s, f in frames], handle)
    written = subprocess.run([DEBIAN_PYTHON, "-c", DEBIAN_WRITER, frames_file, bag], capture_output=True, text=True)
    assert written.returncode == 0, written.stderr
    raw = run(tiny_folder, bag, tmp_path / "raw", "--topic", TOPIC)
    assert raw == run(tiny_folder, bags["ros1"], tmp_path / "ours")
    compressed = run(tiny_folder, bag, tmp_path / "jpeg", "--topic", TOPIC + "/compressed")
    assert compressed == run(tiny_folder, bags["ros1-jpeg"], tmp_path / "ours-jpeg")


def test_a_bag_whose_frame_size_changes_is_scored_on_each_whole_frame(tiny_folder, tmp_path):
    """`full` is the whole of each message: it was fixed from the first (64x48), so a 640x480 frame was scored
    on its top-left corner and a 32x24 one ended the run. An explicit box that a frame is too small for skips
    that frame, counted and warned about once; the run goes on."""
    from cookstate.runtime.towers.framepath import Model

    rng = np.random.default_rng(4)
    sizes = [(48, 64), (480, 640), (24, 32), (480, 640)]
    images = [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for h, w in sizes]
    frames = [(EPOCH_NS + i * 100_000_000, image) for i, image in enumerate(images)]
    bag = write_bag(tmp_path / "sizes.bag", frames, "ros1")
    result = cli_in_process("run", tiny_folder, bag, "--prompt", "melting:b", "--out", tmp_path / "full")
    assert result.returncode == 0, result.stderr
    series = read_series(tmp_path / "full").get("full", "melting:b")
    model = Model(tiny_folder)
    expected = [float(model.score(image, None, ["melting:b"]).p_pos[0, 0]) for image in images]
    assert list(series.p_pos) == expected  # every frame whole, at its own size
    boxed = cli_in_process(
        "run", tiny_folder, bag, "--prompt", "melting:b", "--region", "pot=0,0,60,40", "--out", tmp_path / "box"
    )
    assert boxed.returncode == 0, boxed.stderr
    meta = json.loads((tmp_path / "box" / "run.json").read_text())
    assert meta["status"] == "complete" and meta["samples"] == 3 and meta["outside_regions"] == 1
    assert boxed.stderr.count("cannot be scored; skipped") == 1 and "32x24" in boxed.stderr


def test_a_ros2_bag_folder_without_metadata_yaml_is_named_as_such(tiny_folder, frames, tmp_path):
    bag = write_bag(tmp_path / "lost_db3", frames, "db3")
    (bag / "metadata.yaml").unlink()
    recognizer = tmp_path / "r.json"
    recognizer.write_text(json.dumps({"model": "m", "region": "pot", "prompt": "vaporization:b", "window": 10,
                                      "threshold": 0.5, "discrete": False, "ignore_first": 0.0,
                                      "box": [0, 0, 100, 80], "rate_hz": 10.0, "semantic": False}))  # fmt: skip
    said = []
    for command in (["detect", recognizer, bag], ["encode", bag, "--model", tiny_folder, *REGIONS, *PROMPTS,
                                                 "--out", tmp_path / "c"]):  # fmt: skip
        result = cli_in_process(*command)
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
        said.append(result.stderr)
    for stderr in said:
        assert f"{bag} holds ROS 2 bag files" in stderr and "no metadata.yaml" in stderr, stderr
        assert "series.csv does not exist" not in stderr and "holds no recordings" not in stderr


@pytest.mark.parametrize("kind", ["ros1", "db3-jpeg", "mcap"])
def test_scrubbing_a_bag_gives_the_runs_sample_and_costs_one_decode_a_request(bags, kind, monkeypatch):
    """frame_at (the page's scrubber) on a bag: the frame of the last sample at or before t, as the run
    sampled it; the first request indexes the bag, each later one decodes one message (not every sample
    from the start, as before issue 39)."""
    from cookstate.runtime.frames import bags as bag_module
    from cookstate.runtime.frames.bags import BagSource
    from cookstate.runtime.frames.sources import frame_at

    with BagSource(bags[kind], rate_hz=10.0) as source:
        sampled = [(frame.t, frame.image) for frame in source.frames()]
    frame_at(bags[kind], 0.0, rate_hz=10.0)  # the first request: the index
    decodes = []

    def counted(*args, **kwargs):
        decodes.append(1)
        return to_bgr(*args, **kwargs)

    monkeypatch.setattr(bag_module, "to_bgr", counted)
    times = [t for t, _ in sampled]
    for t in (times[-1], times[len(times) // 2] + 0.05, 0.0, times[3], times[-1] + 5.0):
        decodes.clear()
        expected = next(image for sample_t, image in reversed(sampled) if sample_t <= t + 1e-9)
        assert np.array_equal(frame_at(bags[kind], t, rate_hz=10.0), expected), t
        assert len(decodes) == 1, (t, len(decodes))
    assert frame_at(bags[kind], -1.0, rate_hz=10.0) is None  # before the first sample
