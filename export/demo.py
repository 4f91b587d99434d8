"""`cookstate demo`: the whole job end to end on a sample the project makes itself.

Export (pretrained weights where they can be had, else random weights with a loud warning), draw a
video of a pot coming to the boil, score a photo, run the video, select, calibrate, detect, plot.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.frames.drawnpot import (
    CONTENTS,
    POT,
    SAMPLE_BOIL_AT,
    SAMPLE_SECONDS,
    draw_pot_frame,
    make_sample_video,
)

from .exporter import export_model


def _export(folder: Path, log) -> None:
    try:
        export_model("ViT-B-32", folder, pretrained="openai", quantize="int8", overwrite=True, log=log)
    except CookstateError as exc:
        log(
            f"\n{'!' * 78}\n! no pretrained weights could be had ({str(exc)[:160]}...)\n"
            f"! FALLING BACK TO RANDOM WEIGHTS: every number below proves the machinery, NOT recognition.\n{'!' * 78}\n"
        )
        export_model("ViT-B-32", folder, pretrained=None, quantize="int8", overwrite=True, log=log)


def run_demo(out: str | Path, threads: int = 2, log=lambda m: print(m, file=sys.stderr)) -> dict:
    from cookstate.runtime.frames.sources import VideoSource
    from cookstate.runtime.stored.experiment import rank_prompts, recognizer_from_table
    from cookstate.runtime.stored.recording import record_series
    from cookstate.runtime.stored.seriescsv import read_series
    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import Region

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
        result = record_series(model, source, regions, prompts, out / "run", overwrite=True)  # a demo run again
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
        from cookstate.plot import plot_series

        plot_series(result.series_path, out / "plot.png", recognizer=out / "recognizer.json")
        print(f"# plot -> {out / 'plot.png'}")
    except ImportError as exc:
        print(f"# plot skipped: {exc} (pip install 'cookstate[plot]')")
    if not model.semantic:
        print("# WARNING: random weights — the numbers above prove the machinery, not recognition.")
    return {"model": folder, "series": result.series_path, "detected": detected, "semantic": model.semantic}
