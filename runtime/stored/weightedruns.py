"""A recogniser's own series on a stored run, a weighted ensemble's included, and `calibrate` on it.

A pair's series is in series.csv; an ensemble's is not (its value is a weighted sum of cosines, which series.csv
does not keep), so it is scored from the stored embeddings: the member pairs in one matrix product, then the
ensemble's weighting (method/ensemble.py), bit for bit what a Watcher fed the same frames gives.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..base.errors import CookstateError
from ..method.recognizer import Recognizer
from ..method.timeseries import Series, SeriesTable, sma
from ..towers.scoring import TextSide
from .embeddingfile import Embeddings
from .experiment import calibrate_table
from .rescore import run_scores, text_side_of
from .seriescsv import SERIES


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


def stored_series(run_dir: str | Path, recognizer: Recognizer, model_dir: str | Path | None = None) -> Series:
    """recognizer_series of the stored run in run_dir, scored with the text side of the model that encoded it."""
    run = Embeddings.load(run_dir)
    return recognizer_series(run, text_side_of([run], model_dir or recognizer.model_dir), recognizer)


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
    table = SeriesTable(path=run.folder / SERIES, meta=run.meta)
    table.series[(series.region, series.prompt)] = series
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
