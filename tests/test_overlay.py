"""The debug view (`run --overlay`, the ROS node's ~debug_image): the frame, and under it the numbers and the
curves of each series, laid out for any frame size. The docs' three pictures are made here, from bags, and written
into docs/debug-view/ only when asked (`COOKSTATE_DOCS_PICTURES=1 bash test.sh tests/test_overlay.py`): a test run
leaves the checkout as it found it."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage.data
from bagmaker import EPOCH_NS, write_bag
from conftest import _write_checkpoint, cli_in_process, make_video

from cookstate.runtime.frames.sources import open_source
from cookstate.runtime.method.recognizer import Recognizer, Watcher, calibrate
from cookstate.runtime.method.timeseries import smoothed
from cookstate.runtime.robot.monitor import Monitor
from cookstate.runtime.stored import recording as run_module
from cookstate.runtime.stored.recording import record_series
from cookstate.runtime.stored.seriescsv import read_series
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region
from cookstate.runtime.towers.prompts import PromptPair
from cookstate.runtime.view.debugview import (
    PANEL,
    RANDOM_WEIGHTS_LABEL,
    WARNING,
    Drawing,
    DrawingHistory,
    draw_overlay,
    layout,
    picture_scale,
)

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs" / "debug-view"
DOCS_AS_FOUND = {path.name: path.stat().st_mtime_ns for path in DOCS.glob("*.png")}  # before any test draws
SIZES = ((176, 144), (640, 480), (1920, 1080))
RATE_HZ, SECONDS = 10.0, 32.0  # longer than the strip's 30 s: the view has scrolled
BUTTER = PromptPair.adhoc("Melted liquid butter", "Unmelted solid butter")


def _frames(path) -> tuple[int, np.ndarray, np.ndarray]:
    """A video's frame count, its first and its last frame, every frame decoded (a 1080p view's 320 frames
    kept whole would be ~3 GB)."""
    capture = cv2.VideoCapture(str(path))
    count, first, last = 0, None, None
    while True:
        ok, image = capture.read()
        if not ok:
            capture.release()
            return count, first, last
        count += 1
        first = image if first is None else first
        last = image


def _photo(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """A photograph cropped to the aspect of width x height about its centre, then resized: BGR."""
    h, w = rgb.shape[:2]
    if w / h > width / height:
        keep = int(round(h * width / height))
        rgb = rgb[:, (w - keep) // 2 : (w - keep) // 2 + keep]
    else:
        keep = int(round(w * height / width))
        rgb = rgb[(h - keep) // 2 : (h - keep) // 2 + keep]
    return cv2.cvtColor(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2BGR)


def _bag(path: Path, width: int, height: int, still: bool = False) -> Path:
    """A ROS 1 bag of JPEG frames at 10 Hz for SECONDS: the coffee photograph as the light comes up, from dark
    to over-exposed (the random model's scores move with it), or, `still`, one exposure throughout (flat)."""
    coffee = _photo(skimage.data.coffee(), width, height)
    count = int(SECONDS * RATE_HZ)
    frames = []
    for number in range(count):
        gain = 0.75 if still else 0.3 + 0.9 * number / (count - 1)
        frames.append((EPOCH_NS + number * 100_000_000, cv2.convertScaleAbs(coffee, alpha=gain)))
    return write_bag(path, frames, compressed="jpeg")


def _pot(width: int, height: int) -> Region:
    return Region("pot", int(width * 0.2), int(height * 0.1), int(width * 0.55), int(height * 0.75))


@pytest.fixture(scope="module")
def random_folder(tmp_path_factory, tiny_config):
    """The tiny model with untrained weights (CLIP's initial logit scale): the exporter marks it not semantic,
    so every view made with it carries the random-weights warning, and its scores are not saturated."""
    folder = tmp_path_factory.mktemp("random")
    checkpoint = _write_checkpoint("cookstate-tiny", folder / "untrained.safetensors", seed=4)
    out = folder / "model"
    result = cli_in_process("export", "--model-config", tiny_config, "--checkpoint", checkpoint, "--out", out)
    assert result.returncode == 0, result.stderr
    return out


class _Drawn:
    """Every draw_overlay call record_series makes, keeping the last (frame, drawing, canvas)."""

    def __init__(self):
        self.count = 0
        self.last: tuple[np.ndarray, Drawing, np.ndarray] | None = None

    def __call__(self, frame, drawing):
        canvas = draw_overlay(frame, drawing)
        self.count += 1
        self.last = (frame, drawing, canvas)
        return canvas


def _record_view(model: Model, bag: Path, out: Path, recognizers, regions) -> tuple[_Drawn, Path, dict]:
    drawn = _Drawn()
    with pytest.MonkeyPatch.context() as patch, open_source(bag, rate_hz=RATE_HZ) as source:
        patch.setattr(run_module, "draw_overlay", drawn)
        result = record_series(
            model, source, regions, [], out, recognizers=recognizers, overlay=out.parent / f"{out.name}.avi"
        )
    assert result.status == "complete", result.error
    return drawn, out.parent / f"{out.name}.avi", json.loads((out / "run.json").read_text())


@pytest.fixture(scope="module")
def views(random_folder, tmp_path_factory):
    """For each size: the debug view of a recorded bag, as `run --overlay` draws it, with two recognisers — the
    ad-hoc sentence on the pot, calibrated at 20 s (so it fires), and the full frame's vaporization:b with a
    threshold over its highest SMA (so it does not). The docs' pictures are the last frames: written into docs/ only
    where COOKSTATE_DOCS_PICTURES=1, beside the run's files otherwise."""
    model = Model(random_folder)
    folder = tmp_path_factory.mktemp("views")
    made = {}
    for width, height in SIZES:
        bag = _bag(folder / f"{width}x{height}.bag", width, height)
        pot, full = _pot(width, height), Region("full", 0, 0, width, height)
        with open_source(bag, rate_hz=RATE_HZ) as source:
            record_series(model, source, [pot, full], [BUTTER, "vaporization:b"], folder / f"first-{width}")
        table = read_series(folder / f"first-{width}")
        boiling = calibrate(
            table.get("pot", BUTTER.name), 20.0, box=pot.box, positive=BUTTER.positive, negative=BUTTER.negative
        )
        highest = float(smoothed(table.get("full", "vaporization:b").p_pos, 10).max())
        never = Recognizer(threshold=highest + 0.05, region="full", prompt="vaporization:b", box=full.box)
        drawn, video, meta = _record_view(model, bag, folder / f"view-{width}", [boiling, never], [pot, full])
        frame, drawing, canvas = drawn.last
        pictures = DOCS if os.environ.get("COOKSTATE_DOCS_PICTURES") == "1" else folder
        pictures.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(pictures / f"{width}x{height}.png"), canvas, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        made[(width, height)] = {
            "drawn": drawn, "video": video, "meta": meta, "boiling": boiling, "never": never,
            "run": folder / f"view-{width}",
        }  # fmt: skip
    return made


def _boxes_overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _assert_laid_out(plan) -> None:
    """Every text inside the canvas, over neither the picture, the curves nor another text; keys likewise."""
    width, height = plan.size
    texts = plan.texts
    for number, text in enumerate(texts):
        x0, y0, x1, y1 = text.box
        assert 0 <= x0 and 0 <= y0 and x1 <= width and y1 <= height, text
        assert not _boxes_overlap(text.box, plan.picture), text
        assert not _boxes_overlap(text.box, plan.plot), text
        for other in texts[number + 1 :]:
            assert not _boxes_overlap(text.box, other.box), (text, other)
    for box, _ in plan.swatches:
        assert not _boxes_overlap(box, plan.picture) and all(not _boxes_overlap(box, t.box) for t in texts)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_every_text_fits_the_canvas_and_covers_neither_other_text_nor_the_picture_nor_the_curves(views, size):
    frame, drawing, canvas = views[size]["drawn"].last
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    assert canvas.shape[:2] == (plan.size[1], plan.size[0]) and plan.size[0] >= 640
    _assert_laid_out(plan)


@pytest.mark.parametrize("size", [(176, 144), (1920, 1080)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_many_series_long_sentences_and_an_unwatched_region_still_fit(random_folder, size):
    """Without recognisers every region x prompt is a row: 3 regions x 3 prompts, one a 150-character sentence
    (shortened, its region kept); and with a recogniser, a region it does not watch is listed as a grey box."""
    width, height = size
    model = Model(random_folder)
    frame = _photo(skimage.data.coffee(), width, height)
    regions = [_pot(width, height), Region("full", 0, 0, width, height), Region("lid", 0, 0, width // 2, height // 2)]
    long = PromptPair.adhoc("Boiling and bubbling water with large bubbles breaking the surface " * 2, "Still water")
    watcher = Watcher(model, regions=regions, prompts=[long, "vaporization:b", "melting:b"])
    watcher.feed(3.0, frame)
    drawing = DrawingHistory(10.0).add(3.0, watcher)
    plan = layout(width, height, drawing)
    _assert_laid_out(plan)
    names = [t.text for t in plan.texts if t.text.startswith("'Boiling")]
    assert len(names) == 3 and all("...'" in name for name in names)
    assert [name.rpartition("@")[2] for name in names] == ["pot", "full", "lid"]
    assert len(drawing.series) == 9 and "thr" not in {t.text for t in plan.texts}  # no recognisers: no thresholds
    watched = Recognizer(threshold=0.5, region="pot", prompt="melting:b", box=regions[0].box)
    watcher = Watcher(model, [watched], regions=regions)
    watcher.feed(3.0, frame)
    plan = layout(width, height, DrawingHistory(10.0).add(3.0, watcher))
    _assert_laid_out(plan)
    assert "grey boxes: full, lid" in {t.text for t in plan.texts}


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_capitals_are_drawn_at_least_10_pixels_high_per_640_pixels_of_canvas(views, size):
    """Measured in ink, not from getTextSize: a capital H drawn with the view's font, scale and thickness."""
    frame, drawing, _ = views[size]["drawn"].last
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    ink = np.zeros((400, 400), np.uint8)
    cv2.putText(ink, "H", (10, 300), cv2.FONT_HERSHEY_SIMPLEX, plan.font_scale, 255, plan.thickness)
    rows = np.flatnonzero(ink.max(axis=1) > 128)
    assert rows[-1] - rows[0] + 1 >= 10 * plan.size[0] / 640  # 11 px at 640, 34 at 1920 wide


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_the_picture_is_the_frame_wherever_no_box_is_drawn(views, size):
    """Nothing is written over the frame: outside the box outlines, the picture is the frame (scaled up)."""
    frame, drawing, canvas = views[size]["drawn"].last
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    x0, y0, x1, y1 = plan.picture
    expected = cv2.resize(frame, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
    picture = canvas[y0:y1, x0:x1]
    outlines = np.zeros(picture.shape[:2], bool)
    band = int(np.ceil(2 * plan.unit)) * 4 + 2  # nested outlines of every series of a box, fired ones doubled
    for region in drawing.regions:
        s = plan.frame_scale
        bx0, by0 = int(round(region.x * s)), int(round(region.y * s))
        bx1, by1 = int(round((region.x + region.w) * s)), int(round((region.y + region.h) * s))
        this = np.zeros_like(outlines)
        this[by0:by1, bx0:bx1] = True
        this[by0 + band : by1 - band, bx0 + band : bx1 - band] = False
        outlines |= this
    assert outlines.mean() < 0.25
    assert np.array_equal(picture[~outlines], expected[~outlines])
    assert not np.array_equal(picture[outlines], expected[outlines])  # the boxes are drawn


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_each_legend_key_has_the_colour_of_its_box_outline(views, size):
    frame, drawing, canvas = views[size]["drawn"].last
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    assert len(set(plan.colours)) == len(drawing.series) == 2
    for item, (box, colour) in zip(drawing.series, plan.swatches):
        key = canvas[(box[1] + box[3]) // 2, (box[0] + box[2]) // 2]
        region = next(r for r in drawing.regions if r.name == item.region)
        s = plan.frame_scale
        x0, y0 = plan.picture[:2]
        left = canvas[
            y0 + int(round((region.y + region.h / 2) * s)), x0 + int(round(region.x * s))
        ]  # outline's left edge
        assert tuple(key) == tuple(left) == colour


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_random_weights_are_said_on_the_view(views, size):
    frame, drawing, canvas = views[size]["drawn"].last
    assert drawing.semantic is False
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    (warning,) = [t for t in plan.texts if t.text == RANDOM_WEIGHTS_LABEL]
    x0, y0, x1, y1 = warning.box
    inked = canvas[y0:y1, x0:x1].reshape(-1, 3)
    assert (inked == WARNING).all(axis=1).sum() > 20 * plan.unit  # drawn, in the warning's colour
    assert (inked == PANEL).all(axis=1).mean() > 0.4  # on the solid panel, no outline around it


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_the_sentence_is_shown_not_its_hash(views, size):
    frame, drawing, _ = views[size]["drawn"].last
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    shown = [t.text for t in plan.texts]
    assert not any("adhoc:" in text for text in shown)
    assert any(text.startswith("'Melted liquid") and text.endswith("@pot") for text in shown), shown
    assert "vaporization:b@full" in shown


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_every_number_is_in_the_table(views, size):
    frame, drawing, _ = views[size]["drawn"].last
    boiling, never = views[size]["boiling"], views[size]["never"]
    shown = {t.text for t in layout(frame.shape[1], frame.shape[0], drawing).texts}
    assert f"t={drawing.t:.2f} s" in shown and drawing.t == pytest.approx(SECONDS - 0.1)
    for item in drawing.series:
        assert {f"{item.p_pos:.3f}", f"{item.value:.3f}", f"{item.threshold:.3f}"} <= shown
    assert boiling.detected_at is not None and f"{boiling.detected_at:.2f} s" in shown
    assert never.detected_at is None and "-" in shown


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_the_curves_threshold_and_event_are_where_their_values_map(views, size):
    frame, drawing, canvas = views[size]["drawn"].last
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    x0, _, x1, _ = plan.plot
    boiling, never = drawing.series
    fired_colour, top_colour = plan.colours
    # the strip holds the last 30 s: the recording's first 2 s have scrolled out
    assert len(never.history) == 301 and never.history[0, 0] == pytest.approx(drawing.t - 30.0)
    assert plan.t_range == pytest.approx((drawing.t - 30.0, drawing.t))
    # the last series is drawn on top: its thick SMA line passes through every sample's point
    for t, _, value in never.history:
        pixel = canvas[plan.y_of(value), plan.x_of(t)].astype(int)
        assert np.abs(pixel - top_colour).max() <= 40, (t, value, pixel)
    # a threshold is a dashed line at its y, in its series' colour
    row = canvas[plan.y_of(never.threshold), x0:x1]
    assert 0.4 < (row == top_colour).all(axis=1).mean() < 0.9
    # the event: a bar at its time, over the strip's height
    assert boiling.detected_at is not None
    column = canvas[plan.plot[1] : plan.plot[3], plan.x_of(boiling.detected_at)]
    assert (column == fired_colour).all(axis=1).mean() > 0.8


def test_the_strip_draws_what_cookstate_plot_draws(views):
    """One set of definitions: the strip's P(positive) and SMA are series.csv's P(positive) and its SMA as
    plot/figure.py computes it (series.smoothed over the recogniser's window), and its event is the one
    Recognizer.detect (plot's "detected") finds in series.csv."""
    view = views[(640, 480)]
    boiling, (drawn_boiling, _) = view["boiling"], view["drawn"].last[1].series
    series = read_series(view["run"]).get("pot", BUTTER.name)
    t, p_pos = np.asarray(series.t), np.asarray(series.p_pos)
    shown = t >= drawn_boiling.history[0, 0] - 1e-6
    assert shown.sum() == len(drawn_boiling.history) == 301
    assert np.array_equal(drawn_boiling.history[:, 0], t[shown])
    assert np.allclose(drawn_boiling.history[:, 1], p_pos[shown], rtol=0, atol=1e-7)
    assert np.allclose(drawn_boiling.history[:, 2], smoothed(p_pos, boiling.window)[shown], rtol=0, atol=1e-7)
    assert boiling.detect(t, p_pos) == drawn_boiling.detected_at == boiling.detected_at


def test_plot_names_an_adhoc_prompt_by_its_sentence_as_the_view_does(views, tmp_path, monkeypatch):
    from cookstate.plot import figure

    legends: list[str] = []
    close = figure.plt.close

    def keep_legend(drawn):
        legends.extend(text.get_text() for text in drawn.axes[0].get_legend().get_texts())
        close(drawn)

    monkeypatch.setattr(figure.plt, "close", keep_legend)
    figure.plot_series(views[(640, 480)]["run"] / "series.csv", tmp_path / "all.png")
    figure.plot_series(views[(640, 480)]["run"] / "series.csv", tmp_path / "pot.png", region="pot")
    assert not any("adhoc:" in label for label in legends), legends
    assert "'Melted liquid butter' @ pot (SMA 10)" in legends
    slope = r"[+-][0-9]\.[0-9]{3}e[+-][0-9]{2}/s"  # four significant digits at any scale
    assert any(re.fullmatch(rf"(BEST )?'Melted liquid butter' slope {slope}", label) for label in legends), legends
    assert "vaporization:b @ full (SMA 10)" in legends


def test_the_strip_follows_the_scores_flat_for_a_still_pot_moving_for_a_changing_one(views, random_folder, tmp_path):
    model = Model(random_folder)
    pot = _pot(176, 144)
    still = _bag(tmp_path / "still.bag", 176, 144, still=True)
    recognizer = Recognizer(
        threshold=0.5, region="pot", box=pot.box, positive=BUTTER.positive, negative=BUTTER.negative
    )
    drawn, _, _ = _record_view(model, still, tmp_path / "still", [recognizer], [pot])
    frame, drawing, canvas = drawn.last
    plan = layout(frame.shape[1], frame.shape[0], drawing)
    (series,) = drawing.series
    assert np.ptp(series.history[:, 2]) < 1e-6  # the same frame throughout: one SMA
    flat_rows = {plan.y_of(v) for v in series.history[:, 2]}
    moving = views[(176, 144)]["drawn"].last[1].series[0]
    moving_rows = {plan.y_of(v) for v in moving.history[:, 2]}
    assert len(flat_rows) == 1 and len(moving_rows) >= 5
    strip = canvas[plan.plot[1] : plan.plot[3], plan.plot[0] : plan.plot[2]]
    painted_rows = np.flatnonzero((strip == plan.colours[0]).all(axis=2).sum(axis=1) > 0.3 * len(series.history))
    assert set(painted_rows + plan.plot[1]) & flat_rows  # the flat SMA is one horizontal line


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_the_overlay_video_has_the_canvas_size_and_every_sample(views, size):
    drawn, video, meta = views[size]["drawn"], views[size]["video"], views[size]["meta"]
    count, _, last = _frames(video)
    canvas = drawn.last[2]
    assert count == drawn.count == meta["samples"] == SECONDS * RATE_HZ
    assert last.shape == canvas.shape
    assert np.abs(last.astype(int) - canvas).mean() < 6  # the drawn canvas, through the codec


def test_a_small_frame_is_drawn_larger_and_the_video_of_run_overlay_is_the_canvas(random_folder, tmp_path):
    """Through the CLI, from a 176x144 bag: a 640-wide view whose picture is the frame scaled 3.33 times."""
    bag = _bag(tmp_path / "small.bag", 176, 144)
    out = tmp_path / "drawn.avi"
    result = cli_in_process(
        "run", random_folder, bag, "--prompt", "melting:b", "--region", "pot=35,14,96,108", "--overlay", out,
        "--out", tmp_path / "r",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    count, first, _ = _frames(out)
    assert count == json.loads((tmp_path / "r" / "run.json").read_text())["samples"] == SECONDS * RATE_HZ
    scale = picture_scale(176, 144)
    assert scale == pytest.approx(480 / 144)
    assert first.shape[1] == 640 and first.shape[0] > round(144 * scale)  # the panel under the picture
    # the picture: the frame's pixels, grown; under it the solid panel
    below = first[int(round(144 * scale)) + 4 :, :, :].reshape(-1, 3).astype(int)
    assert (np.abs(below - PANEL).max(axis=1) < 12).mean() > 0.6


def test_the_history_is_bounded_cleared_on_t_going_back_and_a_snapshot(random_folder):
    model = Model(random_folder)
    frame = _photo(skimage.data.coffee(), 176, 144)
    watcher = Watcher(model, regions=[Region("full", 0, 0, 176, 144)], prompts=["melting:b"])
    history = DrawingHistory(rate_hz=10.0, span_s=2.0)
    drawings = []
    for number in range(50):  # 5 s at 10 Hz into a 2 s history
        watcher.feed(number / 10, frame)
        drawings.append(history.add(number / 10, watcher))
    assert history.capacity == 21
    held = drawings[-1].series[0].history
    assert len(held) == 21 and held[0, 0] == pytest.approx(2.9) and held[-1, 0] == pytest.approx(4.9)
    assert len(drawings[5].series[0].history) == 6  # an earlier snapshot keeps what it held
    with pytest.raises(ValueError):
        held[0, 0] = 0.0  # read-only
    watcher.feed(0.0, frame)  # a replay: t starts again
    assert len(history.add(0.0, watcher).series[0].history) == 1


def test_start_clears_the_curve_and_a_drawing_taken_before_it_keeps_its_own(random_folder):
    """The node's ~start (Monitor.arm, from a service thread) between frames: the next sample's strip starts
    afresh, and the drawing of the sample before, still to be published, is unchanged."""
    model = Model(random_folder)
    frame = _photo(skimage.data.coffee(), 320, 240)
    monitor = Monitor(model, regions=[Region("full", 0, 0, 320, 240)], prompts=["melting:b"], rate_hz=10)
    samples = [monitor.feed(monitor.offer(EPOCH_NS + k * 100_000_000, 0), frame) for k in range(5)]
    before = samples[-1].drawing
    drawn = draw_overlay(frame, before)
    assert len(before.series[0].history) == 5
    monitor.arm()
    after = monitor.feed(monitor.offer(EPOCH_NS + 10 * 100_000_000, 0), frame)
    assert len(after.drawing.series[0].history) == 1 and after.t == 0.0
    assert len(before.series[0].history) == 5 and np.array_equal(draw_overlay(frame, before), drawn)


def test_the_docs_show_the_views_the_suite_draws(views):
    page = (REPO / "docs" / "robot.md").read_text()  # On the robot > The debug view; the README shows 640x480
    for width, height in SIZES:
        path = DOCS / f"{width}x{height}.png"
        assert f"]({path.relative_to(REPO / 'docs').as_posix()})" in page
        assert cv2.imread(str(path)).shape[1] == max(640, width)
    assert "](docs/debug-view/640x480.png)" in (REPO / "README.md").read_text()


def test_a_test_run_leaves_the_docs_pictures_as_it_found_them(views):
    if os.environ.get("COOKSTATE_DOCS_PICTURES") == "1":  # asked to remake them: they are new by design
        return
    assert {path.name: path.stat().st_mtime_ns for path in DOCS.glob("*.png")} == DOCS_AS_FOUND


def test_an_overlay_under_a_file_is_refused_before_work(tiny_folder, tmp_path):
    video = make_video(tmp_path / "pot.avi", seconds=1.0, fps=30)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = cli_in_process(
        "run", tiny_folder, video, "--prompt", "melting:b", "--overlay", blocker / "o.avi", "--out", tmp_path / "r"
    )
    assert result.returncode == 2 and "--overlay" in result.stderr and not (tmp_path / "r").exists()


def test_an_overlay_opencv_cannot_write_is_refused_before_work(tiny_folder, tmp_path):
    """The video opens at the first frame (its size is the first canvas's), so record_series tries the writer
    up front: a place OpenCV cannot write (/proc, even for root) costs no work and leaves no run folder."""
    from cookstate.runtime.base.errors import CookstateError
    from cookstate.runtime.frames.sources import open_source
    from cookstate.runtime.stored.recording import record_series
    from cookstate.runtime.towers.framepath import Model

    video = make_video(tmp_path / "pot.avi", seconds=1.0, fps=30)
    with open_source(video) as source, pytest.raises(CookstateError, match="OpenCV cannot write a video there"):
        record_series(Model(tiny_folder), source, [], ["melting:b"], tmp_path / "r", overlay="/proc/o.avi")
    assert not (tmp_path / "r").exists()
    fine = tmp_path / "o.avi"
    with open_source(video) as source:
        record_series(Model(tiny_folder), source, [], ["melting:b"], tmp_path / "r2", overlay=fine)
    assert fine.is_file() and [p.name for p in tmp_path.glob(".*")] == []  # the probe leaves nothing behind


def test_a_drawing_made_afterwards_from_the_files_is_the_one_the_run_drew(views):
    """plot's frames: drawing_of_series rebuilds the last sample's view from series.csv and run.json, and
    draws the very canvas the run's overlay drew, pixel for pixel (same rows, numbers, curves and event)."""
    from cookstate.runtime.view.debugview import drawing_of_series

    view = views[(640, 480)]
    frame, drawing, canvas = view["drawn"].last
    made = drawing_of_series(read_series(view["run"]), drawing.t + 0.04, [view["boiling"], view["never"]])
    assert (
        made.t == drawing.t
        and made.semantic is False
        and [r.box for r in made.regions] == [r.box for r in drawing.regions]
    )
    for rebuilt, drawn in zip(made.series, drawing.series, strict=True):
        assert (rebuilt.shown, rebuilt.p_pos, rebuilt.value, rebuilt.detected_at) == (
            drawn.shown,
            drawn.p_pos,
            drawn.value,
            drawn.detected_at,
        )
        assert np.array_equal(rebuilt.history, drawn.history)
    assert np.array_equal(draw_overlay(frame, made), canvas)


def test_plot_writes_each_marked_frame_as_the_debug_view_beside_the_figure(random_folder, tmp_path):
    from cookstate.plot.figure import frame_at
    from cookstate.runtime.view.debugview import drawing_of_series

    video = make_video(tmp_path / "pot.avi", seconds=3.0, fps=30, seed=3)
    run = tmp_path / "run"
    assert cli_in_process("run", random_folder, video, "--prompt", "melting:b", "--out", run).returncode == 0
    recognizer = tmp_path / "r.json"
    calibrated = cli_in_process("calibrate", run, "--at", "2.0", "--region", "full", "--out", recognizer)
    assert calibrated.returncode == 0, calibrated.stderr
    drawn = cli_in_process("plot", run / "series.csv", "--recognizer", recognizer, "--out", tmp_path / "fig.png")
    assert drawn.returncode == 0, drawn.stderr
    annotated = cv2.imread(str(tmp_path / "fig-annotated.png"))
    rec = Recognizer.load(recognizer)
    expected = draw_overlay(frame_at(video, 2.0), drawing_of_series(read_series(run), 2.0, [rec]))
    assert annotated is not None and annotated.shape == expected.shape and annotated.shape[1] >= 640
    assert np.array_equal(annotated, expected)  # PNG: lossless
    detected = rec.detect(read_series(run).get("full", rec.prompt).t, read_series(run).get("full", rec.prompt).p_pos)
    assert (tmp_path / "fig-detected.png").is_file() == (detected is not None)
