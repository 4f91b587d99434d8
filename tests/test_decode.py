"""Encoded images: stills decoded as open_clip's users decode them, and decompression bombs refused from the
header, for stills, bags' compressed frames and stream packets alike."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import cli
from PIL import Image

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.frames.decode import DEFAULT_MAX_PIXELS, decode_frame, set_max_pixels
from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.preprocess import Preprocessor, Region


def bomb_png(path: Path, side: int = 20000) -> Path:
    """A PNG that declares side x side grey pixels in a few hundred bytes (its data says less than that)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    rows = zlib.compress(b"\0" * (side + 1) * 4)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", rows) + chunk(b"IEND", b""))
    return path


@pytest.fixture
def rotated_and_deep(tmp_path, photos):
    """A JPEG whose EXIF says 'rotate 90' (as phone photos are) and a 16-bit PNG, both from real photographs."""
    rgb = np.asarray(Image.open(photos[1]).convert("RGB"))
    jpeg = tmp_path / "phone.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6  # orientation: rotate 90 CW to display
    Image.fromarray(rgb).save(jpeg, exif=exif, quality=92)
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), (rgb[:, :, ::-1].astype(np.uint16) * 257 + 128))  # 16-bit, as a raw camera writes
    return [jpeg, deep]


def test_stills_are_decoded_as_open_clip_users_decode_them(rotated_and_deep):
    """open_clip's users call preprocess(Image.open(path)); cookstate's tensor of the same file is identical.
    (cv2.imread turned the JPEG upright, 451x300 for PIL's 300x451, and scaled 16-bit PNGs otherwise.)"""
    import open_clip

    _, _, preprocess = open_clip.create_model_and_transforms("ViT-B-32", pretrained=None)
    ours = Preprocessor(
        {
            "size": 224,
            "resize_mode": "shortest",
            "interpolation": "bicubic",
            "mean": list(open_clip.OPENAI_DATASET_MEAN),
            "std": list(open_clip.OPENAI_DATASET_STD),
        }
    )
    for path in rotated_and_deep:
        frame = read_image(path)
        width, height = Image.open(path).size
        assert frame.shape[:2] == (height, width), path.name  # the stored grid, not EXIF-rotated
        tensor = ours(frame, [Region("full", 0, 0, width, height)])[0]
        assert np.array_equal(tensor, preprocess(Image.open(path)).numpy()), path.name
    upright = cv2.imread(str(rotated_and_deep[0]))
    assert upright.shape[:2] != read_image(rotated_and_deep[0]).shape[:2]  # what OpenCV would have done


def test_a_bomb_still_is_refused_from_its_header(tmp_path, tiny_folder):
    bomb = bomb_png(tmp_path / "bomb.png")
    assert bomb.stat().st_size < 2000
    with pytest.raises(CookstateError, match=r"bomb.png is 20000x20000 = 400 megapixels.*--max-pixels"):
        read_image(bomb)
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.full((64, 64, 3), 128, np.uint8))
    result = cli("score", tiny_folder, bomb, good, "--prompt", "melting:b", "--json")
    assert result.returncode == 1 and "400 megapixels" in result.stderr  # reported; the good one is scored
    assert '"image": "' + str(good) in result.stdout


def test_the_limit_is_one_for_every_encoded_frame_and_can_be_raised(tmp_path):
    ok, data = cv2.imencode(".png", np.zeros((3000, 3000), np.uint8))  # 9 megapixels in a few kB
    assert ok and data.size < 100_000
    data = data.ravel()
    try:
        set_max_pixels(8_000_000)
        with pytest.raises(CookstateError, match="topic /cam: a 'png' message is 3000x3000"):
            decode_frame(data, "topic /cam: a 'png' message")
        set_max_pixels(10_000_000)
        assert decode_frame(data, "topic /cam").shape == (3000, 3000, 3)
    finally:
        set_max_pixels(DEFAULT_MAX_PIXELS)
    with pytest.raises(CookstateError, match="--max-pixels"):
        set_max_pixels(0)


def test_a_bomb_in_a_bag_is_refused_before_it_is_decoded(tmp_path, tiny_folder):
    from bagmaker import EPOCH_NS, _typestore, image_message
    from rosbags.rosbag1 import Writer

    typestore = _typestore("ros1")
    msgtype = "sensor_msgs/msg/CompressedImage"
    bomb = np.frombuffer(bomb_png(tmp_path / "bomb.png").read_bytes(), np.uint8)
    path = tmp_path / "bomb.bag"
    with Writer(path) as writer:
        connection = writer.add_connection("/cam/compressed", msgtype, typestore=typestore)
        for number in range(3):
            stamp = EPOCH_NS + number * 100_000_000
            message = image_message(typestore, "ros1", stamp, np.full((48, 64, 3), 100, np.uint8), compressed="png")
            if number == 1:
                message.data = bomb  # a few hundred bytes that declare 400 megapixels
            writer.write(connection, stamp, typestore.serialize_ros1(message, msgtype))
    result = cli("run", tiny_folder, path, "--prompt", "melting:b", "--region", "a=0,0,64,48", "--out", tmp_path / "r")
    assert "400 megapixels" in result.stderr and "--max-pixels" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
