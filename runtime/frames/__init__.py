"""Frames in: every source of `(t seconds, frame)` samples (image files, videos, live cameras and streams, ROS 1 and
ROS 2 bags, ROS image messages), the one tick rule that samples them (`ticks`), decoding, the pace meter, and what a
recording is (`identity`).

May import: `cookstate.runtime.base`, OpenCV, numpy, rosbags (bags only; no ROS middleware).
"""
