"""`plot --region` with many candidates: the top K by slope in distinct colours, the strip's y-range following
the data (0-1 on request), each region's box drawn once. A synthetic run, no model: what is drawn is known."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_video

from cookstate.runtime.base.files import write_json
from cookstate.runtime.stored.seriescsv import SeriesWriter
from cookstate.runtime.view.debugview import layout

CANDIDATES = 44
POT = (60, 40, 200, 160)  # x, y, w, h in a 320x240 video


@pytest.fixture
def many_candidates(tmp_path):
    """44 prompts on one region, every value between 0.47 and 0.52, prompt k rising with slope k * 1e-4 / s."""
    video = make_video(tmp_path / "v.avi", seconds=4.0, fps=10)
    t = np.round(np.arange(40) / 10.0, 6)
    prompts = [f"lab:p{k:02d}" for k in range(CANDIDATES)]
    slopes = np.arange(CANDIDATES) * 1e-4
    p_pos = (0.47 + 0.0005 * np.arange(CANDIDATES)[None, :] + slopes[None, :] * t[:, None])[:, None, :]
    folder = tmp_path / "run"
    with SeriesWriter(folder / "series.csv") as writer:
        writer.write_series(t, ["pot"], prompts, p_pos, p_pos)
    write_json(
        folder / "run.json", {"video": str(video), "regions": {"pot": list(POT)}, "window": 10, "semantic": False}
    )
    return folder / "series.csv", video, prompts


def _plot(monkeypatch, tmp_path, series, **options):
    """The figure's legend texts and line colours, and the frame panel's drawing and canvas."""
    from cookstate.plot import figure

    seen: dict = {}
    draw = figure.draw_overlay

    def keep_drawing(image, drawing):
        canvas = draw(image, drawing)
        seen.update(drawing=drawing, canvas=canvas, frame=image)
        return canvas

    def keep_figure(drawn):
        axis = drawn.axes[0]
        seen["labels"] = [text.get_text() for text in axis.get_legend().get_texts()]
        seen["colours"] = {line.get_label(): line.get_color() for line in axis.get_lines()}
        seen["ylim"] = axis.get_ylim()
        close(drawn)

    close = figure.plt.close
    monkeypatch.setattr(figure, "draw_overlay", keep_drawing)
    monkeypatch.setattr(figure.plt, "close", keep_figure)
    figure.plot_series(series, tmp_path / "lab.png", region="pot", annotated=3.0, **options)
    return seen


def test_the_top_eight_by_slope_in_distinct_colours_on_the_curves_and_the_frame(many_candidates, tmp_path, monkeypatch):
    series, _, prompts = many_candidates
    seen = _plot(monkeypatch, tmp_path, series)
    curves = [label for label in seen["labels"] if label.startswith(("BEST ", "lab:"))]
    expected = list(reversed(prompts))[:8]  # the steepest first
    assert [c.removeprefix("BEST ").split(" ")[0] for c in curves] == expected
    assert curves[0] == "BEST lab:p43 slope +4.300e-03/s"  # no sentence in run.json: no empty quotes
    assert len({seen["colours"][label] for label in curves}) == 8
    drawing = seen["drawing"]
    assert [s.shown for s in drawing.series] == expected
    plan = layout(seen["frame"].shape[1], seen["frame"].shape[0], drawing)
    assert len(set(plan.colours)) == 8


def test_the_strip_follows_the_data_and_takes_the_unit_range_on_request(many_candidates, tmp_path, monkeypatch):
    series, _, _ = many_candidates
    seen = _plot(monkeypatch, tmp_path, series)
    lo, hi = seen["drawing"].y_range
    drawn = np.concatenate([s.history[:, 1:] for s in seen["drawing"].series])
    assert 0.47 < drawn.min() and drawn.max() < 0.52  # what is drawn: the top 8, up to the frame's time
    assert lo < drawn.min() and drawn.max() < hi and hi - lo < 1.2 * np.ptp(drawn) + 0.011  # not a band of 0-1
    plan = layout(seen["frame"].shape[1], seen["frame"].shape[0], seen["drawing"])
    best = seen["drawing"].series[0]
    rows = {plan.y_of(v) for v in best.history[:, 2]}
    assert max(rows) - min(rows) > 0.4 * (plan.plot[3] - plan.plot[1])  # on 0-1: 2 pixels of the strip
    labels = {t.text for t in plan.texts}
    assert f"{hi:.4f}" in labels and f"{lo:.4f}" in labels  # the axis says its range
    unit = _plot(monkeypatch, tmp_path, series, unit_range=True)
    assert unit["drawing"].y_range == (0.0, 1.0) and unit["ylim"] == (0.0, 1.0)


def test_each_region_box_is_drawn_once(many_candidates, tmp_path, monkeypatch):
    series, _, _ = many_candidates
    seen = _plot(monkeypatch, tmp_path, series)
    canvas, frame, drawing = seen["canvas"], seen["frame"], seen["drawing"]
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    x0, y0, x1, y1 = plan.picture
    picture = canvas[y0:y1, x0:x1]
    expected = cv2_resize(frame, (x1 - x0, y1 - y0))
    stripe = max(2, int(round(2 * plan.unit)))
    s = plan.frame_scale
    bx0, by0 = int(round(POT[0] * s)), int(round(POT[1] * s))
    bx1 = int(round((POT[0] + POT[2]) * s))
    middle = int(round((POT[1] + POT[3] / 2) * s))
    assert tuple(picture[middle, bx0]) == plan.colours[0]  # the box, in the best's colour
    inside = picture[by0 + stripe : by0 + 8 * stripe, bx0 + stripe : bx1 - stripe]
    assert np.array_equal(inside, expected[by0 + stripe : by0 + 8 * stripe, bx0 + stripe : bx1 - stripe])


def cv2_resize(frame, size):
    import cv2

    return cv2.resize(frame, size, interpolation=cv2.INTER_NEAREST)
