"""`cookstate plot`: the paper's figure for a series — P(positive) and its SMA over time, the threshold,
the annotated and detected times, and the video frames at those times."""

from __future__ import annotations

from pathlib import Path

import cv2
import matplotlib

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.frames.sources import frame_at
from cookstate.runtime.method.recognizer import Recognizer
from cookstate.runtime.method.timeseries import smoothed
from cookstate.runtime.stored.seriescsv import read_series
from cookstate.runtime.stored.weightedruns import with_recognizer_series
from cookstate.runtime.towers.manifest import RANDOM_WEIGHTS_WARNING
from cookstate.runtime.towers.prompts import shown_prompt
from cookstate.runtime.view.debugview import UNIT_RANGE, draw_overlay, drawing_of_series, series_colours

matplotlib.use("Agg")  # files only; a robot PC has no display
import matplotlib.pyplot as plt  # noqa: E402


def _shown(prompt: str, meta: dict) -> str:
    """The prompt as the debug view and the logs show it: CHANGE:STYLE, or an ad-hoc prompt's sentence."""
    return shown_prompt(prompt, meta.get("prompts", {}).get(prompt, {}).get("positive"))


def _candidates(table, region: str) -> list[dict]:
    """The prompts of one region, best first by LA slope (rank_prompts), `best` on the first."""
    from cookstate.runtime.stored.experiment import rank_prompts

    rows = [row for row in rank_prompts(table) if row["region"] == region]
    if not rows:
        have = sorted({r for r, _ in table.series})
        raise CookstateError(f"{table.path} has no series for region {region!r}; it has {', '.join(have)}")
    return rows


def plot_series(
    series_path,
    out,
    recognizer: str | Path | None = None,
    annotated: float | None = None,
    video: str | Path | None = None,
    region: str | None = None,
    top: int = 8,
    unit_range: bool = False,
) -> Path:
    """The paper's figure. With `region`: the `top` prompts by LA slope on that region, one curve each (their
    SMA), each in its own colour (the frame's too), the steepest drawn boldest and marked best, so a person
    sees why one sentence wins, and the frame panel's strip follows their values. `unit_range`: both y-axes
    from 0 to 1."""
    if top < 1:
        raise CookstateError(f"plot shows the top K prompts with K ≥ 1, got {top}")
    table = read_series(series_path)
    meta = table.meta
    rec = Recognizer.load(recognizer) if recognizer else None
    if rec is not None:  # an ensemble's series, scored from the stored embeddings, beside the pairs' in the table
        table = with_recognizer_series(table, rec)
    if annotated is None and rec is not None:
        annotated = rec.annotated
    detected = None
    if rec is not None:
        series = table.get(rec.region, rec.prompt)
        detected = rec.detect(series.t, series.p_pos)
    video = video or (meta.get("video") if not meta.get("live") else None)
    marks = [(label, t) for label, t in (("annotated", annotated), ("detected", detected)) if t is not None]
    frames = [(label, t, frame_at(video, t)) for label, t in marks] if video and Path(video).is_file() else []

    rows = min(len(table.series), top) if region is not None else 0  # at most every series, one legend row per two
    figure = plt.figure(figsize=(12 if frames else 9, 5 + 0.16 * (rows // 2 if rows > 4 else 0)))
    grid = figure.add_gridspec(len(frames) or 1, 3 if frames else 1)
    axis = figure.add_subplot(grid[:, :2] if frames else grid[:, 0])
    # with a recogniser, its own series (as in the paper's result figures); otherwise every series
    shown = {(rec.region, rec.prompt): table.get(rec.region, rec.prompt)} if rec is not None else table.series
    window = rec.window if rec is not None else int(meta.get("window", 10))
    discrete = rec.discrete if rec is not None else False
    ranked = _candidates(table, region) if region is not None and rec is None else None
    hidden = 0
    if ranked is not None:
        hidden = max(0, len(ranked) - top)
        ranked = ranked[:top]
        shown = {(region, row["prompt"]): table.get(region, row["prompt"]) for row in ranked}
    colours = [(r / 255, g / 255, b / 255) for b, g, r in series_colours(len(shown))]  # the frame panel's BGR
    for number, ((region_name, prompt), s) in enumerate(shown.items()):
        if ranked is not None:
            row = next(r for r in ranked if r["prompt"] == prompt)
            sentence = meta.get("prompts", {}).get(prompt, {}).get("positive", "")
            shown_text = sentence if len(sentence) <= 40 else sentence[:39] + "…"
            name = _shown(prompt, meta)  # an ad-hoc prompt's name is its sentence already
            sentence_shown = f" “{shown_text}”" if name == prompt and sentence else ""  # none: no empty quotes
            label = f"{'BEST ' if row['best'] else ''}{name}{sentence_shown} slope {row['slope']:+.3e}/s"
            curve = smoothed(s.p_pos, window, discrete)
            axis.plot(s.t, curve, lw=3 if row["best"] else 1.2, label=label, color=colours[number])
            continue
        (line,) = axis.plot(
            s.t, s.p_pos, lw=0.8, alpha=0.45, marker="o" if discrete else None, ms=3, color=colours[number]
        )
        if not discrete:
            axis.plot(
                s.t,
                smoothed(s.p_pos, window),
                lw=2,
                color=line.get_color(),
                label=f"{_shown(prompt, meta)} @ {region_name} (SMA {window})",
            )
        else:
            line.set_label(f"{_shown(prompt, meta)} @ {region_name} (raw)")
    if rec is not None:
        axis.axhline(rec.threshold, color="k", ls="--", lw=1, label=f"threshold {rec.threshold:.4f}")
    for label, t in marks:
        axis.axvline(t, color="tab:green" if label == "annotated" else "tab:red", lw=1.5, label=f"{label} {t:.1f} s")
    if unit_range:
        axis.set_ylim(*UNIT_RANGE)
    axis.set_xlabel("time (s)")
    axis.set_ylabel("P(positive) — degree of state change")
    if ranked is not None and len(ranked) > 4:  # many candidates: the legend goes under the curves
        axis.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    else:
        axis.legend(fontsize=7, loc="best")
    title = f"{Path(table.path).parent.name}: {meta.get('model_name', '')}"
    if ranked is not None:
        title += f" — top {len(ranked)} candidates on {region} (SMA {window}) by LA slope"
        if hidden:
            title += f", {hidden} more not drawn"
    if meta.get("semantic") is False:
        title += "\n" + RANDOM_WEIGHTS_WARNING.split(":")[0].upper() + ": not a semantic result"
    axis.set_title(title, fontsize=9, color="tab:red" if meta.get("semantic") is False else "black")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for row, (label, t, image) in enumerate(frames):
        ax = figure.add_subplot(grid[row, 2])
        ax.set_axis_off()
        ax.set_title(f"{label}: {t:.1f} s", fontsize=9)
        if image is not None:  # the debug view of that sample, as the run's overlay drew it; full size beside
            keys = list(shown) if ranked is not None else None  # the same top K as the curves, in their order
            # candidates: a strip that follows their values; otherwise the view exactly as the run's overlay drew it
            y_range = None if ranked is not None and not unit_range else UNIT_RANGE
            drawing = drawing_of_series(table, t, [rec] if rec else [], keys=keys, y_range=y_range)
            view = draw_overlay(image, drawing)
            full = out.with_name(f"{out.stem}-{label}.png")
            if not cv2.imwrite(str(full), view):
                raise CookstateError(f"cannot write {full}")
            ax.set_title(f"{label}: {t:.1f} s (full size: {full.name})", fontsize=9)
            ax.imshow(cv2.cvtColor(view, cv2.COLOR_BGR2RGB))
    figure.tight_layout()
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out
