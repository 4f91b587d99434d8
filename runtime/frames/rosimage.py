"""ROS image messages -> BGR frames, for bags (rosbags' classes) and the live node (rospy's) alike.

Only attributes are read (`encoding`, `height`, `width`, `step`, `data`; `format`, `data`), so nothing here
imports ROS. Header stamps become integer nanoseconds, so robot time loses nothing to float rounding.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..base.errors import CookstateError, UndecodableImage
from .decode import decode_frame

RAW_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (RAW_TYPE, COMPRESSED_TYPE)

# encoding -> (channels, OpenCV conversion to BGR or None)
RAW_ENCODINGS = {
    "bgr8": (3, None),
    "rgb8": (3, cv2.COLOR_RGB2BGR),
    "bgra8": (4, cv2.COLOR_BGRA2BGR),
    "rgba8": (4, cv2.COLOR_RGBA2BGR),
    "mono8": (1, cv2.COLOR_GRAY2BGR),
}
COMPRESSIONS = ("jpeg", "png")


def normalise_type(msgtype: str) -> str:
    """'sensor_msgs/Image' (ROS 1, rospy) and 'sensor_msgs/msg/Image' (ROS 2, rosbags) name one type."""
    package, _, name = msgtype.rpartition("/")
    package = package.removesuffix("/msg")
    return f"{package}/msg/{name}"


def stamp_ns(header) -> int:
    """header.stamp as integer nanoseconds (ROS 1 secs/nsecs or ROS 2 sec/nanosec)."""
    stamp = header.stamp
    seconds = getattr(stamp, "sec", None)
    if seconds is None:
        seconds = stamp.secs
    nanoseconds = getattr(stamp, "nanosec", None)
    if nanoseconds is None:
        nanoseconds = stamp.nsecs
    return int(seconds) * 1_000_000_000 + int(nanoseconds)


def check_supported(msgtype: str, message, topic: str) -> None:
    """Refuse, naming topic and encoding, what `to_bgr` cannot turn into a frame."""
    msgtype = normalise_type(msgtype)
    if msgtype == RAW_TYPE:
        if message.encoding not in RAW_ENCODINGS:
            raise CookstateError(
                f"topic {topic}: image encoding {message.encoding!r} is not supported "
                f"(supported: {', '.join(RAW_ENCODINGS)})"
            )
    elif msgtype == COMPRESSED_TYPE:
        _compression(message.format, topic)
    else:
        raise CookstateError(f"topic {topic} carries {msgtype}, not an image ({' or '.join(IMAGE_TYPES)})")


def _compression(fmt: str, topic: str) -> str:
    """'jpeg', 'png', or image_transport's 'bgr8; jpeg compressed bgr8' -> 'jpeg' / 'png'."""
    raw, sep, rest = fmt.partition(";")
    words = (rest if sep else raw).replace("compressed", " ").split()
    codec = next((w.lower() for w in words if w.lower() in (*COMPRESSIONS, "jpg")), None)
    if codec is None or (sep and raw.strip() not in RAW_ENCODINGS):
        raise CookstateError(
            f"topic {topic}: compressed format {fmt!r} is not supported (JPEG or PNG of an 8-bit image, "
            "e.g. 'jpeg' or 'bgr8; jpeg compressed bgr8')"
        )
    return "jpeg" if codec == "jpg" else codec


def to_bgr(msgtype: str, message, topic: str) -> np.ndarray:
    """A BGR uint8 (H, W, 3) frame of a sensor_msgs/Image or CompressedImage message."""
    msgtype = normalise_type(msgtype)
    check_supported(msgtype, message, topic)
    data = np.frombuffer(message.data, dtype=np.uint8)
    if msgtype == COMPRESSED_TYPE:
        image = decode_frame(data, f"topic {topic}: a {message.format!r} message")
        if image is None:
            raise UndecodableImage(f"topic {topic}: a {message.format!r} message does not decode as an image")
        return image
    channels, conversion = RAW_ENCODINGS[message.encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    if height <= 0 or width <= 0 or step < width * channels or data.size < height * step:
        raise UndecodableImage(
            f"topic {topic}: a {message.encoding} image of {width}x{height} with step {step} "
            f"cannot hold its {data.size} bytes of data"
        )
    # rows may be padded beyond width * channels: honour step, then drop the padding
    pixels = data[: height * step].reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if conversion is None:
        return np.ascontiguousarray(pixels)
    return cv2.cvtColor(pixels, conversion)
