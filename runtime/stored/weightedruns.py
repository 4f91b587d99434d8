"""A recogniser's own series on a stored run, a weighted ensemble's included, and `calibrate` on it.

A pair's series is in series.csv; an ensemble's is not (its value is a weighted sum of cosines, which series.csv
does not keep), so it is scored from the stored embeddings: the member pairs in one matrix product, then the
ensemble's weighting (method/ensemble.py), bit for bit what a Watcher fed the same frames gives.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..base.errors import CookstateError
from ..method.recognizer import Recognizer
from ..method.timeseries import Series, SeriesTable, la_slope, sma
from ..towers.scoring import TextSide
from .embeddingfile import Embeddings
from .experiment import EvaluationPlan, calibrate_table, result_row
from .rescore import run_scores, text_side_of
from .seriescsv import SERIES, read_series


def recognizer_series(run: Embeddings, text: TextSide, recognizer: Recognizer) -> Series:
    """The series `recognizer` reads on a stored run: P(positive) of its pair, or its ensemble's degree of change,
    with the SMA over the recogniser's window."""
    if recognizer.region not in run.regions:
        raise CookstateError(
            f"{run.folder} has no region {recognizer.region!r} (it has {', '.join(run.regions)}); pass --region"
        )
    recognizer.check_model(run.model_id, str(run.folder))
    scores = run_scores(run, text, recognizer.scored_prompts)
    r = run.regions.index(recognizer.region)
    if recognizer.ensemble is None:
        p_pos = scores.p_pos[:, r, 0].astype(np.float64)
    else:
        p_pos = np.array(
            recognizer.ensemble.degrees(scores.cos_pos[:, r, :], scores.cos_neg[:, r, :], text.logit_scale)
        )
    t = np.asarray(run.t, dtype=np.float64)
    return Series(recognizer.region, recognizer.prompt, t, p_pos, sma(p_pos, recognizer.window))


def with_recognizer_series(table: SeriesTable, recognizer: Recognizer, text: TextSide | None = None) -> SeriesTable:
    """The series a recogniser reads, ready in `table` under (its region, its prompt): where series.csv holds it
    (a pair it scored with the recogniser's own sentences), as it is; otherwise (an ensemble's, a pair it did not
    score, or scored with other sentences: a page's recogniser) scored from the stored embeddings beside series.csv
    and put in, so every consumer of a table (detect, plot, the drawn view, evaluate) reads an ensemble's series as
    it reads a pair's. `text`: the model's text side, where one is open."""
    recorded = table.meta.get("prompts", {}).get(recognizer.prompt) or {}
    same_sentences = recognizer.positive is None or (  # a page's recogniser may reuse a name with its own sentences
        recorded.get("positive") == recognizer.positive and recorded.get("negative") == recognizer.negative
    )
    if (recognizer.region, recognizer.prompt) in table.series and (same_sentences or recognizer.ensemble is not None):
        return table
    regions = sorted({region for region, _ in table.series})
    if recognizer.region not in regions:  # said before any embeddings are loaded
        raise CookstateError(f"{table.path} has no region {recognizer.region!r} (it has {', '.join(regions)})")
    run = Embeddings.load(Path(table.path).parent)
    series = recognizer_series(run, text or text_side_of([run], recognizer.model_dir), recognizer)
    return SeriesTable(table.path, {**table.series, (series.region, series.prompt): series}, table.meta)


CALIBRATION_FIELDS = ("model", "model_dir", "rate_hz", "semantic", "annotated", "box")  # what calibrate records


def to_calibrate(recognizer: Recognizer, **flags) -> Recognizer:
    """The recogniser as `calibrate` takes it anew: its pair or ensemble (weights kept), without what its last
    calibration recorded (model, box, rate...: the run it is calibrated on gives those), with `flags` (window,
    discrete, ignore_first, full_window, region) set."""
    return Recognizer(**recognizer.to_json() | dict.fromkeys(CALIBRATION_FIELDS) | flags)


def calibrate_recognizer(
    run: Embeddings,
    text: TextSide,
    recognizer: Recognizer,
    annotated: float,
    window: int | None = None,
) -> tuple[Recognizer, list[str]]:
    """`calibrate` on the recogniser's own series (an ensemble's too): the threshold is its SMA at the annotated
    time, with what the run recorded beside it (model, box, rate); its pair or ensemble is kept as it was."""
    recognizer = Recognizer(**{**recognizer.to_json(), **({"window": window} if window is not None else {})})
    series = recognizer_series(run, text, recognizer)
    return calibrate_in_table(SeriesTable(run.folder / SERIES, {(series.region, series.prompt): series}, run.meta),
                              recognizer, annotated)  # fmt: skip


def calibrate_in_table(table: SeriesTable, recognizer: Recognizer, annotated: float) -> tuple[Recognizer, list[str]]:
    """calibrate_table on the recogniser's series in `table` (with_recognizer_series puts an ensemble's there),
    with its window and flags; its pair's sentences or its ensemble kept as they were."""
    calibrated, warnings = calibrate_table(
        table,
        annotated,
        recognizer.region,
        recognizer.prompt,
        recognizer.window,
        recognizer.discrete,
        recognizer.ignore_first,
        recognizer.full_window,
    )
    data = calibrated.to_json() | {"ensemble": recognizer.ensemble}
    if recognizer.positive is not None:
        data |= {"positive": recognizer.positive, "negative": recognizer.negative}
    return Recognizer(**data), warnings


def evaluate_recognizers(
    plan: EvaluationPlan, out_dir: str | Path, recognizers: Sequence[Recognizer], text: TextSide
) -> list[dict]:
    """`evaluate --recognizer`: each recogniser (a tuned ensemble, a pair) as one more condition of the plan's
    table, on the runs `evaluate` stored under out_dir: calibrated on the plan's reference at its annotated time
    with the plan's window and flags, as every condition is, then detected on every unknown recording."""
    out_dir = Path(out_dir)
    flags: dict[str, object] = {"window": plan.window, "discrete": plan.discrete}
    flags |= {"ignore_first": plan.ignore_first, "full_window": plan.full_window}
    reference = read_series(out_dir / "reference")
    rows = []
    for given in recognizers:
        probe = to_calibrate(given, **flags)
        table = with_recognizer_series(reference, probe, text)
        recognizer, _ = calibrate_in_table(table, probe, plan.reference.annotated)
        on_reference = table.get(recognizer.region, recognizer.prompt)
        slope = la_slope(on_reference.t, on_reference.p_pos)
        for number, video in enumerate(plan.unknown, start=1):
            unknown = with_recognizer_series(read_series(out_dir / f"unknown-{number}"), recognizer, text)
            series = unknown.get(recognizer.region, recognizer.prompt)
            rows.append(result_row(recognizer, video, recognizer.detect(series.t, series.p_pos), text.semantic, slope))
    return rows
