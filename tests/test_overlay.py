"""`run --overlay`: the sampled frames with what the recogniser saw, the drawing the ROS node's ~debug_image uses."""

from __future__ import annotations

import json

import cv2
import numpy as np
from conftest import cli, make_video

from cookstate.runtime.preprocess import Region
from cookstate.runtime.recognizer import Recognizer


def _frames(path):
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            return frames
        frames.append(image)


def test_overlay_writes_every_sample_with_boxes_and_the_event(tiny_folder, tmp_path):
    video = make_video(tmp_path / "pot.avi", seconds=2.0, fps=30, seed=5)
    box = Region("entire", 20, 10, 280, 220)
    recognizer = tmp_path / "r.json"
    at_once = dict(threshold=0.0, full_window=False)  # fires at once, not only after a full window
    Recognizer(**at_once, region="entire", prompt="melting:b", box=box.box).save(recognizer)
    out = tmp_path / "drawn.avi"
    result = cli("run", tiny_folder, video, "--recognizer", recognizer, "--overlay", out, "--out", tmp_path / "r")
    assert result.returncode == 0, result.stderr
    samples = json.loads((tmp_path / "r" / "run.json").read_text())["samples"]
    drawn, original = _frames(out), _frames(video)[::3]
    assert len(drawn) == samples == 20
    assert drawn[0].shape == original[0].shape
    # the box of a region that fired is red (BGR 0,0,255) on its left edge, where the video has none
    edge = drawn[5][box.y + 20 : box.y + box.h - 20, box.x].astype(int)
    assert (edge[:, 2] > 150).all() and (edge[:, 0] < 100).all()
    assert (
        np.abs(drawn[5][100:200, 150:250].astype(int) - original[5][100:200, 150:250]).mean() < 12
    )  # inside: the frame


def test_an_overlay_under_a_file_is_refused_before_work(tiny_folder, tmp_path):
    video = make_video(tmp_path / "pot.avi", seconds=1.0, fps=30)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = cli(
        "run", tiny_folder, video, "--prompt", "melting:b", "--overlay", blocker / "o.avi", "--out", tmp_path / "r"
    )
    assert result.returncode == 2 and "--overlay" in result.stderr and not (tmp_path / "r").exists()
