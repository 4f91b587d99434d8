"""A sample the project draws itself: a pot of water coming to the boil, as frames or a video file.

Used by `cookstate demo` and the benchmarks; it is OpenCV drawing, not a recording of real cooking.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..base.errors import CookstateError

SAMPLE_FPS = 30
SAMPLE_SECONDS = 12.0
SAMPLE_BOIL_AT = 6.0  # bubbles start here in the drawn sample
POT = (80, 60, 480, 360)  # x, y, w, h of the whole pot in the 640x480 sample
CONTENTS = (150, 130, 340, 220)


def draw_pot_frame(t: float, rng: np.random.Generator, boil_at: float = SAMPLE_BOIL_AT) -> np.ndarray:
    """A 640x480 BGR frame: a steel pot of water on a stove, bubbling harder after `boil_at` seconds."""
    frame = np.full((480, 640, 3), (60, 70, 80), np.uint8)
    cv2.rectangle(frame, (0, 400), (640, 480), (30, 30, 30), -1)
    cv2.ellipse(frame, (320, 240), (240, 180), 0, 0, 360, (170, 170, 175), -1)
    cv2.ellipse(frame, (320, 240), (200, 140), 0, 0, 360, (150, 120, 90), -1)
    vigour = max(0.0, t - boil_at)
    for _ in range(int(60 * min(vigour, 4.0))):
        cx, cy = int(rng.uniform(150, 490)), int(rng.uniform(130, 350))
        if ((cx - 320) / 200) ** 2 + ((cy - 240) / 140) ** 2 < 1:
            cv2.circle(frame, (cx, cy), int(rng.uniform(3, 9)), (235, 235, 235), 1 + int(rng.uniform(0, 2)))
    noise = rng.normal(0, 3, frame.shape)
    return np.clip(frame + noise, 0, 255).astype(np.uint8)


def make_sample_video(
    path: str | Path,
    seconds: float = SAMPLE_SECONDS,
    fps: int = SAMPLE_FPS,
    boil_at: float = SAMPLE_BOIL_AT,
    seed: int = 0,
) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (640, 480))
    if not writer.isOpened():
        raise CookstateError(f"OpenCV cannot write the sample video {path}")
    rng = np.random.default_rng(seed)
    for index in range(int(round(seconds * fps))):
        writer.write(draw_pot_frame(index / fps, rng, boil_at))
    writer.release()
    return path
