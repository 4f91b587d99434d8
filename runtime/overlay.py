"""What the recogniser saw, drawn on the frame: region boxes, P(positive), SMA, threshold, the event mark.

One drawing for the ROS node's ~debug_image and `cookstate run --overlay out.mp4`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .errors import CookstateError
from .preprocess import Region
from .recognizer import Recognizer

_BOX, _FIRED, _TEXT = (255, 200, 0), (0, 0, 255), (255, 255, 255)


def draw_overlay(
    frame_bgr: np.ndarray,
    t: float,
    regions: Sequence[Region],
    recognizers: Sequence[Recognizer],
    p_pos: dict[tuple[str, str], float],
    sma: dict[tuple[str, str], float],
    semantic: bool = True,
) -> np.ndarray:
    """A copy of the frame with the drawing; `p_pos` and `sma` are keyed by (region, prompt)."""
    image = frame_bgr.copy()
    fired = {r.region for r in recognizers if r.detected_at is not None}
    for region in regions:
        colour = _FIRED if region.name in fired else _BOX
        cv2.rectangle(image, (region.x, region.y), (region.x + region.w - 1, region.y + region.h - 1), colour, 2)
        cv2.putText(image, region.name, (region.x + 4, region.y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
    lines = [f"t={t:.2f} s" + ("" if semantic else "  RANDOM WEIGHTS: not recognition")]
    for recognizer in recognizers:
        key = (recognizer.region, recognizer.prompt)
        line = (
            f"{recognizer.prompt}@{recognizer.region}: p={p_pos.get(key, float('nan')):.3f} "
            f"sma={sma.get(key, float('nan')):.3f} thr={recognizer.threshold:.3f}"
        )
        if recognizer.detected_at is not None:
            line += f"  CHANGED at {recognizer.detected_at:.2f} s"
        lines.append(line)
    if not recognizers:
        lines += [f"{p}@{r}: p={v:.3f} sma={sma.get((r, p), float('nan')):.3f}" for (r, p), v in p_pos.items()]
    for number, line in enumerate(lines):
        origin = (8, 20 + 18 * number)
        cv2.putText(image, line, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3)
        cv2.putText(image, line, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1)
    return image


class OverlayVideo:
    """Sampled frames with the drawing, written as an MJPG/mp4v video at the sampling rate."""

    def __init__(self, path: str | Path, rate_hz: float, width: int, height: int):
        self.path = Path(path)
        fourcc = "mp4v" if self.path.suffix.lower() in (".mp4", ".m4v", ".mov") else "MJPG"
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*fourcc), rate_hz, (width, height))
        if not self._writer.isOpened():
            raise CookstateError(f"--overlay {self.path}: OpenCV cannot write a video there (use .mp4 or .avi)")
        self.size = (width, height)

    def write(self, image: np.ndarray) -> None:
        if (image.shape[1], image.shape[0]) != self.size:  # a stream may change size: keep the file's
            image = cv2.resize(image, self.size)
        self._writer.write(image)

    def close(self) -> None:
        self._writer.release()
