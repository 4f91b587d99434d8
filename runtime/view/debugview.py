"""What the recogniser saw: the frame with its region boxes, and under it a panel that reads like the paper's
figure, live — each series' P(positive), SMA, threshold and event, as numbers and as curves over the last
seconds, each in the colour of its box.

One drawing for the ROS node's ~debug_image, `cookstate run --overlay out.mp4` and `cookstate plot`'s frames
(drawing_of_series: the same view made afterwards from a run's series.csv and run.json):

history = DrawingHistory(rate_hz)          # on the frame thread; cleared when the watcher is re-armed
drawing = history.add(t, watcher)          # after watcher.feed: an immutable snapshot of that sample
image = draw_overlay(frame_bgr, drawing)   # a new canvas: picture on top, text and curves below it

Text is never drawn over the picture: the canvas is at least MIN_CANVAS wide (a smaller frame is scaled up
with its pixels kept square and sharp), and everything is laid out in units of a 640 px canvas, scaled with
the canvas, so the view reads alike at 176x144 and at 1920x1080.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..base.errors import CookstateError
from ..method.recognizer import Recognizer, Watcher
from ..method.timeseries import SeriesTable, last_sample_at, smoothed
from ..towers.framepath import FrameScores
from ..towers.preprocess import Region
from ..towers.prompts import PromptPair, shown_prompt

HISTORY_S = 30.0  # seconds of curve in the strip
MIN_CANVAS = (640, 480)  # a smaller frame is scaled up to fit this; text needs ~640 px of width
UNIT = 640.0  # the layout is designed for a canvas this wide and scaled with it
RANDOM_WEIGHTS_LABEL = "RANDOM WEIGHTS: not recognition"

FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_SCALE = 0.55  # at UNIT: drawn capitals 12 px high
LINE = 24  # text row height, in units
MARGIN = 8
STRIP = 150  # height of the curve plot, in units
PANEL, TEXT, MUTED, GRID, WARNING = (32, 32, 32), (235, 235, 235), (150, 150, 150), (72, 72, 72), (80, 80, 255)
OTHER_REGION = (150, 150, 150)  # boxes no drawn series watches
# BGR, bright enough on the dark panel and visible on white (plot's curves share them), distinct from one
# another; series past these get hues a golden angle apart (series_colours)
PALETTE = (
    (0, 200, 255),
    (255, 160, 0),
    (60, 220, 60),
    (230, 110, 230),
    (0, 110, 255),
    (230, 230, 0),
    (140, 140, 255),
    (120, 60, 200),
)
UNIT_RANGE = (0.0, 1.0)


def series_colours(count: int) -> tuple[tuple[int, int, int], ...]:
    """BGR colours of `count` series, no two alike: PALETTE, then hues 137.5° apart (never a repeat every 8)."""
    import colorsys

    extra = []
    for i in range(max(0, count - len(PALETTE))):
        r, g, b = colorsys.hsv_to_rgb((0.07 + i * 0.381966) % 1.0, 0.65 + 0.3 * (i % 2), 0.95 - 0.2 * (i % 3 == 2))
        extra.append((int(round(b * 255)), int(round(g * 255)), int(round(r * 255))))
    return (PALETTE + tuple(extra))[:count]


def data_range(series: Sequence["SeriesView"]) -> tuple[float, float]:
    """A strip's y-range that follows the values drawn (P, SMA, thresholds) with a margin, so 0.47-0.52 is not
    a flat band; at least 0.01 high, within 0-1."""
    values = [v for item in series for v in item.history[:, 1:].ravel().tolist()]
    values += [item.threshold for item in series if item.threshold is not None]
    values = [v for v in values if math.isfinite(v)]
    if not values:
        return UNIT_RANGE
    lo, hi = min(values), max(values)
    pad = max(0.05 * (hi - lo), 0.005)
    lo, hi = max(0.0, lo - pad), min(1.0, hi + pad)
    return (lo, hi) if hi > lo else UNIT_RANGE


@dataclass(frozen=True)
class SeriesView:
    """One drawn series: a recogniser, or (without recognisers) one region x prompt of the watcher."""

    region: str
    shown: str  # what a person reads for the prompt: CHANGE:STYLE, or an ad-hoc prompt's (shortened) sentence
    p_pos: float
    value: float  # its SMA at the frame (the raw P(positive) where discrete)
    window: int
    discrete: bool
    threshold: float | None  # None: not a recogniser
    detected_at: float | None
    history: np.ndarray = field(repr=False)  # [n, 3] t, p_pos, value over the last span_s seconds, oldest first


@dataclass(frozen=True)
class Drawing:
    """What draw_overlay draws, taken on the frame thread right after one sample: a control thread that re-arms,
    re-aims or reconfigures the watcher afterwards (the ROS node's ~start, ~region, ~reload) changes nothing in it.
    """

    t: float
    regions: tuple[Region, ...]
    scores: FrameScores
    sma: np.ndarray  # [region, prompt], as series.csv has it
    series: tuple[SeriesView, ...]
    semantic: bool
    span_s: float
    y_range: tuple[float, float] = UNIT_RANGE  # of the strip; the live view keeps 0-1, plot follows the data


_NO_HISTORY = np.empty((0, 3))
_NO_HISTORY.flags.writeable = False


def _series_of(watcher: Watcher, scores: FrameScores, sma: np.ndarray) -> list[tuple[tuple, SeriesView]]:
    """(key, view without history) of each series to draw: each recogniser's own, or, without recognisers,
    every region x prompt with the watcher's SMA. Equal keys from sample to sample: the same curve goes on."""
    found: list[tuple[tuple, SeriesView]] = []
    if watcher.recognizers:
        for number, (recognizer, value, p_pos) in enumerate(
            zip(watcher.recognizers, watcher.last_values, watcher.last_inputs)
        ):
            view = SeriesView(
                region=recognizer.region,
                shown=shown_prompt(recognizer.prompt, recognizer.positive),
                p_pos=float(p_pos),
                value=float(value),
                window=1 if recognizer.discrete else recognizer.window,
                discrete=recognizer.discrete,
                threshold=recognizer.threshold,
                detected_at=recognizer.detected_at,
                history=_NO_HISTORY,
            )
            found.append((("recognizer", number, recognizer.region, recognizer.prompt, view.window), view))
        return found
    shown = {
        prompt.name: shown_prompt(prompt.name, prompt.positive) for prompt in watcher.prompts
        if isinstance(prompt, PromptPair)
    }  # fmt: skip
    for r, region in enumerate(scores.regions):
        for p, prompt in enumerate(scores.prompts):
            view = SeriesView(
                region=region,
                shown=shown.get(prompt, shown_prompt(prompt)),
                p_pos=float(scores.p_pos[r, p]),
                value=float(sma[r, p]),
                window=watcher.window,
                discrete=False,
                threshold=None,
                detected_at=None,
                history=_NO_HISTORY,
            )
            found.append((("series", region, prompt), view))
    return found


class DrawingHistory:
    """The last `span_s` seconds of every drawn series, fed once per sample on the frame thread. Its memory is
    bounded: the tick rule keeps at most `rate_hz` samples a second, so it holds span_s * rate_hz + 1 rows, on a
    week-long run as on a minute's. Cleared when the watcher is re-armed (the caller), when t goes back (a
    replay restarts t) and when the series drawn change (a reload)."""

    def __init__(self, rate_hz: float, span_s: float = HISTORY_S):
        self.span_s = float(span_s)
        self.capacity = int(math.ceil(self.span_s * rate_hz)) + 1
        self.clear()

    def clear(self) -> None:
        self._keys: tuple = ()
        self._rows = np.empty((self.capacity, 0, 3))  # ring buffer: [sample, series, (t, p_pos, value)]
        self._count = 0  # rows held
        self._next = 0  # where the next row goes
        self._last_t = -math.inf

    def add(self, t: float, watcher: Watcher) -> Drawing:
        """Records the watcher's last sample (at t) and returns the drawing of it."""
        scores, sma = watcher.last_frame()  # refuses a watcher that has scored nothing since it was armed
        series = _series_of(watcher, scores, sma)
        keys = tuple(key for key, _ in series)
        if keys != self._keys or t < self._last_t:
            self.clear()
            self._keys = keys
            self._rows = np.empty((self.capacity, len(series), 3))
        self._rows[self._next] = [(t, view.p_pos, view.value) for _, view in series]
        self._next = (self._next + 1) % self.capacity
        self._count = min(self._count + 1, self.capacity)
        self._last_t = t
        held = np.roll(self._rows, -self._next, axis=0)[self.capacity - self._count :]  # oldest first, a copy
        held = held[held[:, 0, 0] >= t - self.span_s - 1e-6] if series else held  # 1e-6: t = 0.1 * n is inexact
        views = []
        for number, (_, view) in enumerate(series):
            history = np.ascontiguousarray(held[:, number, :])
            history.flags.writeable = False  # a Drawing is a snapshot
            views.append(replace(view, history=history))
        return Drawing(float(t), tuple(watcher.regions), scores, sma, tuple(views), watcher.model.semantic, self.span_s)


def drawing_of_series(
    table: SeriesTable,
    t: float,
    recognizers: Sequence[Recognizer] = (),
    span_s: float = HISTORY_S,
    keys: Sequence[tuple[str, str]] | None = None,
    y_range: tuple[float, float] | None = UNIT_RANGE,
) -> Drawing:
    """The drawing of a recorded run at its last sample at or before t, from series.csv and run.json alone:
    what the run's own overlay drew there (each recogniser's series, or every region x prompt with the SMA
    series.csv holds, or the (region, prompt) `keys` in their order), so `plot` shows its frames as the debug
    view does. `y_range`: the strip's, None to follow the values drawn (data_range). Unknown weights (no
    run.json) carry the random-weights warning: nothing here claims recognition it cannot vouch for."""
    meta = table.meta
    times = next(iter(table.series.values())).t  # every series has the same sample times (read_series checks)
    index = last_sample_at(times, t)
    if index < 0:
        raise CookstateError(f"{table.path} has no sample at or before t={t:g} s")
    at = float(times[index])
    recent = (times >= at - span_s - 1e-6) & (times <= at)
    sentences = {name: pair.get("positive") for name, pair in meta.get("prompts", {}).items()}
    views = []
    watched: list[tuple[Recognizer | None, tuple[str, str]]] = [(r, (r.region, r.prompt)) for r in recognizers]
    watched = watched or [(None, key) for key in (table.series if keys is None else keys)]
    for recognizer, (region, prompt) in watched:
        series = table.get(region, prompt)
        if recognizer is not None:
            values = smoothed(series.p_pos, recognizer.window, recognizer.discrete)
            detected = recognizer.detect(series.t, series.p_pos)
            window, discrete, threshold = recognizer.window, recognizer.discrete, recognizer.threshold
        else:
            values, detected = series.sma, None
            window, discrete, threshold = int(meta.get("window", 10)), False, None
        history = np.column_stack([series.t, series.p_pos, values])[recent]
        history.flags.writeable = False
        views.append(
            SeriesView(
                region=region,
                shown=shown_prompt(prompt, sentences.get(prompt) or (recognizer.positive if recognizer else None)),
                p_pos=float(series.p_pos[index]),
                value=float(values[index]),
                window=1 if discrete else window,
                discrete=discrete,
                threshold=threshold,
                detected_at=detected if detected is not None and detected <= at else None,
                history=history,
            )
        )
    region_names = tuple(dict.fromkeys(region for region, _ in table.series))
    prompt_names = tuple(dict.fromkeys(prompt for _, prompt in table.series))
    p_pos, sma = (np.full((len(region_names), len(prompt_names)), np.nan) for _ in range(2))
    for (region, prompt), series in table.series.items():
        r, p = region_names.index(region), prompt_names.index(prompt)
        p_pos[r, p], sma[r, p] = series.p_pos[index], series.sma[index]
    scores = FrameScores(region_names, prompt_names, np.full_like(p_pos, np.nan), np.full_like(p_pos, np.nan), p_pos)
    regions = tuple(
        Region.from_box(name, box, f"{table.path}: run.json regions.{name}")
        for name, box in meta.get("regions", {}).items()
    )
    shown = tuple(views)
    strip = data_range(shown) if y_range is None else y_range
    return Drawing(at, regions, scores, sma, shown, meta.get("semantic") is True, float(span_s), strip)


# -- layout ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Text:
    text: str
    origin: tuple[int, int]  # cv2.putText's: left end of the baseline
    colour: tuple[int, int, int]
    box: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive) of the ink, from cv2.getTextSize


@dataclass(frozen=True)
class Layout:
    """Where everything goes on the canvas (x0, y0, x1, y1 boxes, x1/y1 exclusive); tests read it."""

    size: tuple[int, int]  # canvas width, height
    picture: tuple[int, int, int, int]
    frame_scale: float  # picture pixels per frame pixel
    unit: float  # canvas pixels per layout unit
    font_scale: float
    thickness: int
    texts: tuple[Text, ...]
    swatches: tuple[tuple[tuple[int, int, int, int], tuple[int, int, int]], ...]  # (box, colour) legend keys
    plot: tuple[int, int, int, int]  # the curve area: y0 is the top of y_range, y1 - 1 its bottom
    t_range: tuple[float, float]
    colours: tuple[tuple[int, int, int], ...]  # of each series, in the drawing's order
    y_range: tuple[float, float] = UNIT_RANGE

    def y_of(self, value: float) -> int:
        x0, y0, x1, y1 = self.plot
        lo, hi = self.y_range
        share = (min(hi, max(lo, value)) - lo) / (hi - lo)
        return int(round(y0 + (1.0 - share) * (y1 - 1 - y0)))

    def x_of(self, t: float) -> int:
        x0, _, x1, _ = self.plot
        lo, hi = self.t_range
        return int(round(x0 + (t - lo) / (hi - lo) * (x1 - 1 - x0)))


def picture_scale(width: int, height: int) -> float:
    """Frame pixels grow to fill MIN_CANVAS (never shrink): a 176x144 frame is drawn 3.33 times larger."""
    return max(1.0, min(MIN_CANVAS[0] / width, MIN_CANVAS[1] / height))


def _text_size(text: str, scale: float, thickness: int) -> tuple[int, int, int]:
    (w, h), baseline = cv2.getTextSize(text, FONT, scale, thickness)
    return w, h, baseline


def _fit(text: str, width: int, scale: float, thickness: int) -> str:
    """The text, cut with "..." until it is at most `width` pixels wide."""
    if _text_size(text, scale, thickness)[0] <= width:
        return text
    for keep in range(len(text) - 1, 0, -1):
        cut = text[:keep].rstrip() + "..."
        if _text_size(cut, scale, thickness)[0] <= width:
            return cut
    return "..."


def _time_step(span: float, label_width: float, plot_width: float) -> float:
    """The smallest round tick step whose labels do not touch."""
    for step in (0.5, 1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 1800, 3600):
        if plot_width * step / span >= label_width * 1.5:
            return float(step)
    return span


def _columns(series: Sequence[SeriesView]) -> list[tuple[str, list[str]]]:
    """The table's number columns (header, one cell per series); a column every cell of which is blank is left out."""
    windows = {s.window for s in series if not s.discrete}
    sma_header = f"SMA{windows.pop()}" if len(windows) == 1 else "SMA"
    columns = [
        ("P(pos)", [f"{s.p_pos:.3f}" for s in series]),
        (
            sma_header,
            [
                "raw" if s.discrete else f"{s.value:.3f}" + ("" if sma_header != "SMA" else f" w{s.window}")
                for s in series
            ],
        ),
        ("thr", [f"{s.threshold:.3f}" if s.threshold is not None else "" for s in series]),
        ("changed", [f"{s.detected_at:.2f} s" if s.detected_at is not None else "-" for s in series]),
    ]
    if all(s.threshold is None for s in series):
        columns = columns[:2]
    return columns


def layout(frame_width: int, frame_height: int, drawing: Drawing) -> Layout:
    scale = picture_scale(frame_width, frame_height)
    pw, ph = int(round(frame_width * scale)), int(round(frame_height * scale))
    width = max(pw, MIN_CANVAS[0])
    unit = width / UNIT
    font_scale = FONT_SCALE * unit
    thickness = max(1, int(round(0.8 * unit)))
    line, margin = LINE * unit, MARGIN * unit
    series = drawing.series
    colours = series_colours(len(series))
    texts: list[Text] = []

    def put(text: str, x: float, row_top: float, colour=TEXT, align="left") -> Text:
        w, h, baseline = _text_size(text, font_scale, thickness)
        x = x - w if align == "right" else x
        y = int(round(row_top + (line + h) / 2 - baseline / 2))
        item = Text(text, (int(round(x)), y), colour, (int(round(x)), y - h, int(round(x)) + w, y + baseline))
        texts.append(item)
        return item

    top = ph + margin * 0.5
    # header: the time, and what the numbers are not where the weights are random
    header = put(f"t={drawing.t:.2f} s", margin, top)
    if not drawing.semantic:
        put(RANDOM_WEIGHTS_LABEL, header.box[2] + 2 * margin, top, WARNING)
    others = [r.name for r in drawing.regions if r.name not in {s.region for s in series}]
    if others:
        top += line
        put(_fit(f"grey boxes: {', '.join(others)}", int(width - 2 * margin), font_scale, thickness), margin, top,
            MUTED)  # fmt: skip
    # the table: a colour key (the box's colour), the name, then the numbers, right-aligned in columns
    top += line
    columns = _columns(series)
    gap = 2.5 * margin
    right = width - margin
    starts = []
    for header_text, cells in reversed(columns):
        column_width = max(_text_size(t, font_scale, thickness)[0] for t in [header_text, *cells])
        starts.append((right, header_text, cells))
        right -= column_width + gap
    swatch = int(round(line * 0.6))
    name_x = margin + swatch + margin
    name_width = int(right - name_x)
    shared_box = len({s.region for s in series}) < len(series)  # a box drawn once, in its first series' colour
    put("series (colour of its curve)" if shared_box else "series (colour of its box)", name_x, top, MUTED)
    for column_right, header_text, _ in starts:
        put(header_text, column_right, top, MUTED, align="right")
    swatches = []
    for number, item in enumerate(series):
        top += line
        y0 = int(round(top + (line - swatch) / 2))
        x0 = int(round(margin))
        swatches.append(((x0, y0, x0 + swatch, y0 + swatch), colours[number]))
        where = f"@{item.region}"  # the sentence gives way, the region stays
        room = name_width - _text_size(where, font_scale, thickness)[0]
        name = (
            _fit(item.shown, room, font_scale, thickness) + where
            if room > 0
            else _fit(item.shown + where, name_width, font_scale, thickness)
        )
        put(name, name_x, top)
        for column_right, _, cells in starts:
            put(cells[number], column_right, top, align="right")
    # the strip: P(positive) thin, SMA thick, the threshold dashed, the event a vertical bar, over span_s seconds
    top += line
    put("thin: P(positive)   thick: SMA   dashed: threshold   bar: event", margin, top, MUTED)
    top += line + margin
    axis_width = max(_text_size(label, font_scale, thickness)[0] for _, label in _y_ticks(drawing.y_range))
    _, cap, _ = _text_size("0", font_scale, thickness)
    plot = (int(round(margin * 2 + axis_width)), int(round(top + cap / 2)), int(round(width - margin * 2)), 0)
    plot = (plot[0], plot[1], plot[2], int(round(plot[1] + STRIP * unit)))
    for share, label in _y_ticks(drawing.y_range):
        y = plot[1] + (1.0 - share) * (plot[3] - 1 - plot[1])
        put(label, plot[0] - margin, y - line / 2, MUTED, align="right")
    hi = max(drawing.t, drawing.span_s)
    lo = hi - drawing.span_s
    label_width = _text_size(f"{hi:.1f} s", font_scale, thickness)[0]  # the widest a tick label gets
    step = _time_step(drawing.span_s, label_width, plot[2] - plot[0])
    tick = math.ceil(lo / step) * step
    time_row = plot[3] + margin * 0.25
    while tick <= hi + 1e-9:
        x = plot[0] + (tick - lo) / (hi - lo) * (plot[2] - 1 - plot[0])
        text = f"{tick:.0f} s" if step >= 1 else f"{tick:.1f} s"  # never 1e+06: a week is 604800 s
        w = _text_size(text, font_scale, thickness)[0]
        left = min(max(x - w / 2, plot[0]), plot[2] - w)
        put(text, left, time_row, MUTED)
        tick += step
    height = int(math.ceil(time_row + line + margin * 0.5))
    return Layout(
        size=(width, height),
        picture=((width - pw) // 2, 0, (width - pw) // 2 + pw, ph),
        frame_scale=scale,
        unit=unit,
        font_scale=font_scale,
        thickness=thickness,
        texts=tuple(texts),
        swatches=tuple(swatches),
        plot=plot,
        t_range=(lo, hi),
        colours=colours,
        y_range=drawing.y_range,
    )


def _y_ticks(y_range: tuple[float, float]) -> list[tuple[float, str]]:
    """(share of the strip's height, label) at its bottom, middle and top: 0, 0.5, 1 on the 0-1 axis."""
    lo, hi = y_range
    if (lo, hi) == UNIT_RANGE:
        return [(1.0, "1"), (0.5, "0.5"), (0.0, "0")]
    digits = max(2, 1 - math.floor(math.log10(max(hi - lo, 1e-9))) + 1)  # labels that differ from one another
    return [(share, f"{lo + share * (hi - lo):.{digits}f}") for share in (1.0, 0.5, 0.0)]


# -- drawing ---------------------------------------------------------------------------------------


def _outline(image: np.ndarray, box: tuple[int, int, int, int], inset: int, thickness: int, colour) -> None:
    """A rectangle outline drawn inside the box (never outside it: a full-frame box stays on the picture)."""
    x0, y0, x1, y1 = box[0] + inset, box[1] + inset, box[2] - inset, box[3] - inset
    if x1 - x0 <= 2 * thickness or y1 - y0 <= 2 * thickness:
        return
    image[y0 : y0 + thickness, x0:x1] = colour
    image[y1 - thickness : y1, x0:x1] = colour
    image[y0:y1, x0 : x0 + thickness] = colour
    image[y0:y1, x1 - thickness : x1] = colour


def draw_overlay(frame_bgr: np.ndarray, drawing: Drawing) -> np.ndarray:
    """A new canvas: the frame (scaled up where small) with each region's box in the colours of its series,
    and under it the time, the random-weights warning, the table of numbers and the curves."""
    height, width = frame_bgr.shape[:2]
    plan = layout(width, height, drawing)
    canvas = np.empty((plan.size[1], plan.size[0], 3), np.uint8)
    cv2.rectangle(canvas, (0, 0), plan.size, PANEL, -1)  # 6x faster than numpy's fill with a colour at 1080p
    x0, y0, x1, y1 = plan.picture
    picture = canvas[y0:y1, x0:x1]
    if plan.frame_scale == 1.0:
        picture[:] = frame_bgr
    else:  # square, sharp pixels: a debug view shows what the camera gave
        picture[:] = cv2.resize(frame_bgr, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
    stripe = max(2, int(round(2 * plan.unit)))
    for region in drawing.regions:
        s = plan.frame_scale
        box = (
            int(round(region.x * s)),
            int(round(region.y * s)),
            int(round((region.x + region.w) * s)),
            int(round((region.y + region.h) * s)),
        )
        own = [n for n, item in enumerate(drawing.series) if item.region == region.name]
        # once per box, in the colour of its first series (44 candidates on one box drew 44 nested outlines);
        # doubled where one of its series fired
        colour = plan.colours[own[0]] if own else OTHER_REGION
        fired = any(drawing.series[n].detected_at is not None for n in own)
        _outline(picture, box, 0, stripe * (2 if fired else 1), colour)
    for box, colour in plan.swatches:
        cv2.rectangle(canvas, box[:2], (box[2] - 1, box[3] - 1), colour, -1)
    for text in plan.texts:  # on the solid panel: no outline needed, nothing to smear
        cv2.putText(canvas, text.text, text.origin, FONT, plan.font_scale, text.colour, plan.thickness, cv2.LINE_AA)
    _draw_curves(canvas, plan, drawing)
    return canvas


def _draw_curves(canvas: np.ndarray, plan: Layout, drawing: Drawing) -> None:
    px0, py0, px1, py1 = plan.plot
    lo, hi = plan.y_range
    for share in (0.0, 0.5, 1.0):
        y = plan.y_of(lo + share * (hi - lo))
        cv2.line(canvas, (px0, y), (px1 - 1, y), GRID, 1)
    cv2.line(canvas, (px0, py0), (px0, py1 - 1), GRID, 1)
    thin, thick = max(1, int(round(plan.unit))), max(2, int(round(2.5 * plan.unit)))
    dash, space = int(round(10 * plan.unit)), int(round(6 * plan.unit))
    lo, hi = plan.t_range
    for item, colour in zip(drawing.series, plan.colours):
        if item.threshold is not None:
            y = plan.y_of(item.threshold)
            for x in range(px0, px1, dash + space):
                cv2.line(canvas, (x, y), (min(x + dash, px1 - 1), y), colour, thin)
        if item.detected_at is not None and lo <= item.detected_at <= hi:
            x = plan.x_of(item.detected_at)
            cv2.line(canvas, (x, py0), (x, py1 - 1), colour, thick)
        history = item.history
        if len(history) == 0:
            continue
        points_p = np.array([[plan.x_of(t), plan.y_of(p)] for t, p, _ in history], np.int32)
        if item.discrete:  # no SMA: each raw value a dot (snapshot data is not a curve)
            for x, y in points_p:
                cv2.circle(canvas, (int(x), int(y)), thick, colour, -1, cv2.LINE_AA)
            continue
        points_v = np.array([[plan.x_of(t), plan.y_of(v)] for t, _, v in history], np.int32)
        cv2.polylines(canvas, [points_p], False, colour, thin, cv2.LINE_AA)
        cv2.polylines(canvas, [points_v], False, colour, thick, cv2.LINE_AA)


# -- run --overlay -----------------------------------------------------------------------------------

FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "MJPG"}


def check_overlay_path(path: str | Path, overwrite: bool) -> None:
    """Before any work: a container OpenCV writes, and no earlier video replaced unless asked."""
    path = Path(path)
    if path.suffix.lower() not in FOURCC:
        raise CookstateError(f"--overlay {path}: name a video file ending in {', '.join(FOURCC)}")
    if path.exists() and not overwrite:
        raise CookstateError(f"--overlay {path} exists already; pass --overwrite to replace it")
    if path.parent.is_dir():  # the video opens at the first frame (its size is the first canvas's): try it now
        probe = path.with_name(f".{path.stem}.cookstate-probe{path.suffix}")
        writer = cv2.VideoWriter(str(probe), cv2.VideoWriter.fourcc(*FOURCC[path.suffix.lower()]), 10.0, (64, 64))
        opened = writer.isOpened()
        writer.release()
        probe.unlink(missing_ok=True)
        if not opened:
            raise CookstateError(f"--overlay {path}: OpenCV cannot write a video there (use .mp4 or .avi)")


class OverlayVideo:
    """The drawn canvases, written as a video at the sampling rate. Its size is the first canvas's (the frame's
    with the panel under it, larger where the frame is small); a later canvas of another size (a stream whose
    frames change size) is resized to it."""

    def __init__(self, path: str | Path, rate_hz: float):
        self.path = Path(path)
        self.rate_hz = rate_hz
        self._writer: cv2.VideoWriter | None = None
        self.size: tuple[int, int] | None = None

    def write(self, image: np.ndarray) -> None:
        if self._writer is None:
            self.size = (image.shape[1], image.shape[0])
            fourcc = cv2.VideoWriter.fourcc(*FOURCC.get(self.path.suffix.lower(), "MJPG"))
            self._writer = cv2.VideoWriter(str(self.path), fourcc, self.rate_hz, self.size)
            if not self._writer.isOpened():
                raise CookstateError(f"--overlay {self.path}: OpenCV cannot write a video there (use .mp4 or .avi)")
        elif (image.shape[1], image.shape[0]) != self.size:
            image = cv2.resize(image, self.size)
        self._writer.write(image)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
