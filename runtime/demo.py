"""`cookstate demo`: the whole job end to end on a sample the project makes itself.

Export (pretrained weights where they can be had, else random weights with a loud warning), draw a
video of a pot coming to the boil, score a photo, run the video, select, calibrate, detect, plot.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from .errors import CookstateError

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
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480))
    if not writer.isOpened():
        raise CookstateError(f"OpenCV cannot write the sample video {path}")
    rng = np.random.default_rng(seed)
    for index in range(int(round(seconds * fps))):
        writer.write(draw_pot_frame(index / fps, rng, boil_at))
    writer.release()
    return path


def _export(folder: Path, log) -> None:
    try:
        from cookstate.export.exporter import export_model
    except ImportError:
        raise CookstateError(
            "the demo exports a model first, which needs torch and open_clip on this machine: "
            "pip install torch==2.14.1 torchvision==0.29.1 && pip install '.[export]'"
        ) from None
    try:
        export_model("ViT-B-32", folder, pretrained="openai", quantize="int8", overwrite=True, log=log)
    except CookstateError as exc:
        log(
            f"\n{'!' * 78}\n! no pretrained weights could be had ({str(exc)[:160]}...)\n"
            f"! FALLING BACK TO RANDOM WEIGHTS: every number below proves the machinery, NOT recognition.\n{'!' * 78}\n"
        )
        export_model("ViT-B-32", folder, pretrained=None, quantize="int8", overwrite=True, log=log)


def run_demo(out: str | Path, threads: int = 2, log=lambda m: print(m, file=sys.stderr)) -> dict:
    from .experiment import rank_prompts, recognizer_from_table
    from .model import Model
    from .preprocess import Region
    from .run import record_series
    from .seriesfile import read_series
    from .sources import VideoSource

    out = Path(out)
    folder = out / "model"
    _export(folder, log)
    video = make_sample_video(out / "boiling.avi")
    photo = out / "pot.png"
    cv2.imwrite(str(photo), draw_pot_frame(SAMPLE_SECONDS, np.random.default_rng(1)))

    model = Model(folder, precision="int8", threads=threads)
    regions = [Region("entire", *POT), Region("contents", *CONTENTS)]
    prompts = [f"vaporization:{style}" for style in "abcd"]
    print(f"# score {photo}")
    for record in model.score(cv2.imread(str(photo)), regions, prompts).records():
        print(f"  {record['region']:<9} {record['prompt']:<15} p_pos={record['p_pos']:.4f}")
    with VideoSource(video) as source:
        result = record_series(model, source, regions, prompts, out / "run")
    table = read_series(result.series_path)
    print(f"# run {video}: {result.samples} frames at 10 Hz -> {result.series_path}")
    print("# select (LA slope, best first)")
    for row in rank_prompts(table):
        print(f"  {row['region']:<9} {row['prompt']:<15} {row['slope']:+.6f}{'  <- best' if row['best'] else ''}")
    recognizer = recognizer_from_table(table, SAMPLE_BOIL_AT, "entire")
    recognizer.save(out / "recognizer.json")
    series = table.get(recognizer.region, recognizer.prompt)
    detected = recognizer.detect(series.t, series.p_pos)
    print(f"# calibrate at {SAMPLE_BOIL_AT} s: {recognizer.prompt} on entire, threshold {recognizer.threshold:.6f}")
    print(f"# detect on the same video: {detected}")
    try:
        from .plot import plot_series

        plot_series(result.series_path, out / "plot.png", recognizer=out / "recognizer.json")
        print(f"# plot -> {out / 'plot.png'}")
    except CookstateError as exc:
        print(f"# plot skipped: {exc}")
    if not model.semantic:
        print("# WARNING: random weights — the numbers above prove the machinery, not recognition.")
    return {"model": folder, "series": result.series_path, "detected": detected, "semantic": model.semantic}
