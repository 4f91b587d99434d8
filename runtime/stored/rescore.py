"""The prompt lab: new sentences scored on stored runs, without the video or the image encoder.

text = TextSide.open("models/vit-b-32")                  # no image encoder loaded
runs = [Embeddings.load("runs/reference")]
for row in rank_candidates(runs, text, candidates):    # LA slope of every (region, prompt), best first
    print(row["region"], row["prompt"], row["slope"])
rescore(runs[0], text, ["vaporization:b"], "runs/reference-b")   # series.csv as `run` writes it
"""

from __future__ import annotations

import os
import shutil
import tempfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..base.errors import CookstateError
from ..base.limits import DEFAULT_THREADS
from ..base.signals import uninterrupted
from ..method.recognizer import Recognizer
from ..method.timeseries import DEFAULT_WINDOW, Series, SeriesTable, check_window, la_slope, sma
from ..towers.prompts import PromptPair, load_prompt_file, prompt_label, unique_prompts
from ..towers.scoring import TextSide
from .embeddingfile import EMBEDDINGS, Embeddings
from .outfolder import claim_output
from .runrecord import PromptSet, RunRecord
from .seriescsv import SERIES, SeriesWriter, read_series, write_run_meta


def candidates_from_files(paths: Sequence[str | Path]) -> list[PromptPair]:
    """Every (change, style) pair of TOML prompt files (the shape of embeddings/paper.toml), in file order."""
    pairs: dict[str, PromptPair] = {}
    for path in paths:
        for styles in load_prompt_file(path).values():
            for pair in styles.values():
                if pair.name in pairs and pairs[pair.name] != pair:
                    raise CookstateError(f"prompt {pair.name} is defined twice, with other sentences in {path}")
                pairs[pair.name] = pair
    return list(pairs.values())


def text_side_of(runs: Sequence[Embeddings], model_dir: str | Path | None = None, threads=DEFAULT_THREADS) -> TextSide:
    """The text side of the model that encoded stored runs: model_dir, else the folder the first run names."""
    folder = model_dir or runs[0].meta.get("model_dir")
    if folder is None:
        raise CookstateError(f"{runs[0].folder} names no model folder; pass --model MODEL_DIR")
    return TextSide.open(folder, threads=threads)


def run_scores(embeddings: Embeddings, text: TextSide, prompts: Sequence[str | PromptPair]):
    """Scores [sample, region, prompt] of a stored run, bit-identical to the frames' scores in its run."""
    embeddings.check_model(text.model_id, str(text.folder))
    return text.score_embeddings(embeddings.array, embeddings.regions, prompts)


def _rescored(embeddings: Embeddings, text: TextSide, prompts: Sequence[str | PromptPair], window: int | None):
    """What `run` would have recorded with these prompts: run.json's content, and the scores and SMAs
    [sample, region, prompt] (the SMA as the run's RollingMeans gave it)."""
    window = check_window(window if window is not None else embeddings.meta.get("window", DEFAULT_WINDOW))
    prompts = unique_prompts(prompts)  # a repeated prompt is one prompt: its rows would repeat in series.csv
    scores = run_scores(embeddings, text, prompts)
    p_pos = scores.p_pos
    smas = np.empty(p_pos.shape, dtype=np.float64)
    for r in range(len(scores.regions)):
        for k in range(len(scores.prompts)):
            smas[:, r, k] = sma(p_pos[:, r, k].astype(np.float64).tolist(), window)
    # the source's status and error kept: a rescore of an interrupted run is no complete one
    meta = (
        RunRecord.from_meta(embeddings.meta)
        .rescored(
            PromptSet.resolve(prompts, text),
            window,
            len(embeddings.t),
            rescored_from=str(embeddings.folder.absolute()),
            rescored=datetime.now(timezone.utc).isoformat(timespec="seconds"),
            # the text graph that embedded sentences given directly (int8 only where it held on this CPU)
            **({"text_encoder": text.text_encoder.record()} if text.text_encoder is not None else {}),
        )
        .to_meta()
    )
    return meta, scores, smas


def rescored_table(
    embeddings: Embeddings, text: TextSide, prompts: Sequence[str | PromptPair], window: int | None = None
) -> SeriesTable:
    """The series and run.json `rescore` writes, in memory: equal to read_series of its output (series.csv
    holds each number's repr, which reads back exactly), so `calibrate` on either gives the same recogniser."""
    meta, scores, smas = _rescored(embeddings, text, prompts, window)
    table = SeriesTable(path=embeddings.folder / SERIES, meta=meta)
    t = np.asarray(embeddings.t, dtype=np.float64)
    for r, region in enumerate(scores.regions):
        for k, prompt in enumerate(scores.prompts):
            p_pos = scores.p_pos[:, r, k].astype(np.float64)
            table.series[(region, prompt)] = Series(region, prompt, t, p_pos, smas[:, r, k])
    return table


def recognizer_series(
    recognizer: Recognizer, path: str | Path, model_dir: str | Path | None = None, threads=DEFAULT_THREADS
) -> tuple[SeriesTable, Series]:
    """The series a recogniser watches on a stored run (its folder or its series.csv): the one recorded where
    the run scored the recogniser's prompt with the recogniser's sentences; else those sentences scored from the
    run's stored embeddings, as `rescore` would write them (a recogniser saved from the page, adhoc:<hash>).
    model_dir: the text side's folder, default the one the run names."""
    table = read_series(path)
    recorded = table.meta.get("prompts", {}).get(recognizer.prompt) or {}
    same_sentences = recognizer.positive is None or (
        recorded.get("positive") == recognizer.positive and recorded.get("negative") == recognizer.negative
    )
    if (recognizer.region, recognizer.prompt) in table.series and same_sentences:
        return table, table.get(recognizer.region, recognizer.prompt)
    embeddings = Embeddings.load(path)  # refuses, by name, a run that kept no embeddings to score from
    scored = rescored_table(embeddings, text_side_of([embeddings], model_dir, threads), [recognizer.prompt_pair])
    return scored, scored.get(recognizer.region, recognizer.prompt)


def rescore(
    embeddings: Embeddings,
    text: TextSide,
    prompts: Sequence[str | PromptPair],
    out_dir: str | Path,
    window: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes out_dir/series.csv and run.json as `run` would have written them with these prompts on the
    same recording (same bytes in series.csv), and keeps the embeddings there too (a hard link where the
    filesystem allows), so the result is a stored run itself. out_dir may be the stored run's own folder.
    The series is written to a temporary file and renamed, so an interrupted rescore leaves the old one."""
    out_dir = Path(out_dir)
    meta, scores, smas = _rescored(embeddings, text, prompts, window)
    same_folder = out_dir.absolute() == embeddings.folder.absolute()
    with claim_output(out_dir, overwrite or same_folder):
        if not same_folder:
            _keep_embeddings(embeddings.folder / EMBEDDINGS, out_dir / EMBEDDINGS)
        fd, scratch = tempfile.mkstemp(dir=out_dir, prefix=f".{SERIES}.", suffix=".tmp")
        os.close(fd)
        try:
            with SeriesWriter(scratch) as writer:
                writer.write_series(embeddings.t, scores.regions, scores.prompts, scores.p_pos, smas)
            os.chmod(scratch, 0o644)
            with uninterrupted():  # the series and the run.json that describes it, or neither
                os.replace(scratch, out_dir / SERIES)
                write_run_meta(out_dir, meta)
        finally:
            if os.path.exists(scratch):
                os.unlink(scratch)
    return out_dir / SERIES


def _keep_embeddings(source: Path, target: Path) -> None:
    """A hard link (no copy of hours of embeddings), or a copy across filesystems; a run never rewrites an
    embeddings file in place (storedrun.EmbeddingsWriter makes a new one), so the link stays true."""
    target.unlink(missing_ok=True)
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def check_distinct_runs(runs: Sequence[Embeddings]) -> None:
    """Refuses a stored run given twice (by its real path: a link or `a/../a` is the same run); it would count
    as two references that agree. Two runs of one folder name in different places are two runs."""
    names = [str(run.folder) for run in runs]
    real = [os.path.realpath(name) for name in names]
    twice = [name for name, path in zip(names, real) if real.count(path) > 1]
    if twice:
        raise CookstateError(f"the stored run {twice[0]} is given twice (as {' and '.join(twice)})")


def common_regions(runs: Sequence[Embeddings]) -> list[str]:
    """The regions every run has, in the first run's order (calibration reads the reference's); refused where
    there is none, since nothing could be compared across the runs."""
    regions = [r for r in runs[0].regions if all(r in run.regions for run in runs[1:])]
    if not regions:
        raise CookstateError(
            "the runs have no region in common: " + "; ".join(f"{run.folder}: {list(run.regions)}" for run in runs)
        )
    return regions


def run_labels(folders: Sequence[str]) -> dict[str, str]:
    """Each run as a table or a page shows it: its folder's name, or the whole path where names repeat."""
    names = [Path(f).name or f for f in folders]
    return {f: (n if names.count(n) == 1 else f) for f, n in zip(folders, names)}


def rank_candidates(runs: Sequence[Embeddings], text: TextSide, prompts: Sequence[str | PromptPair]) -> list[dict]:
    """LA slope of every (region, prompt) on every run, ranked by the worst run (a prompt must rise on
    every reference, not on one), best first; `mean_slope` beside it, `slopes` by reference (its folder as
    given), `worst` the reference that gave `slope`, `best` marks the best per region.
    With one run, `slope` is that run's slope, as rank_prompts gives it on the series."""
    if not runs:
        raise CookstateError("rank needs at least one stored run")
    check_distinct_runs(runs)
    names = [str(run.folder) for run in runs]
    regions = common_regions(runs)
    slopes: dict[tuple[str, str], dict[str, float]] = {}
    for run, name in zip(runs, names):
        scores = run_scores(run, text, prompts)
        for region in regions:
            # float64 as a float() per value gave it (exact), 3000 x 2 x 200 values: 2 s -> 0.05 s
            values = np.ascontiguousarray(scores.p_pos[:, run.regions.index(region), :].T, dtype=np.float64)
            for k, label in enumerate(scores.prompts):
                slopes.setdefault((region, label), {})[name] = la_slope(run.t, values[k])
    rows: list[dict[str, Any]] = []
    for (region, prompt), by_reference in slopes.items():
        worst = min(by_reference, key=lambda name: by_reference[name])  # the first of equal ones, in given order
        rows.append(
            {
                "region": region,
                "prompt": prompt,
                "slope": by_reference[worst],
                "mean_slope": float(np.mean(list(by_reference.values()))),
                "slopes": by_reference,
                "worst": worst,
            }
        )
    rows.sort(key=lambda row: (-row["slope"], -row["mean_slope"], row["region"], row["prompt"]))
    seen = set()
    for row in rows:
        row["best"] = row["region"] not in seen
        seen.add(row["region"])
    return rows


SCREEN_MARGIN = 2.0  # how many times the largest int8-vs-fp32 slope change seen may hide a row below the line


def screen_then_rank(
    runs: Sequence[Embeddings],
    exact: TextSide,
    screen: TextSide,
    prompts: Sequence[str | PromptPair],
    top: int = 10,
) -> list[dict]:
    """rank_candidates with the int8 text tower as a screen: every candidate is ranked with `screen`'s
    embeddings, then the best are ranked again with `exact`'s (fp32). int8 text embeddings move a slope by a
    few percent, enough to swap close candidates (ViT-B-32, random weights: 7-15 %), so the rows a person
    reads come from fp32: per region, the top `top` by int8 are re-ranked, then every row whose int8 slope
    could still reach that region's top `top` (within SCREEN_MARGIN times the largest change seen among the
    re-ranked rows), until none is left. Rows ranked by the screen only follow, each with `"text": "int8
    screen"`; the others have `"text": "fp32"`."""
    screened = rank_candidates(runs, screen, prompts)
    by_label = {prompt_label(p): p for p in unique_prompts(prompts)}
    regions = list(dict.fromkeys(row["region"] for row in screened))
    confirmed: list[str] = []
    exact_rows: list[dict] = []
    wanted = [row["prompt"] for region in regions for row in [r for r in screened if r["region"] == region][:top]]
    while wanted:
        confirmed += [p for p in dict.fromkeys(wanted) if p not in confirmed]
        exact_rows = rank_candidates(runs, exact, [by_label[p] for p in confirmed])
        exact_slope = {(r["region"], r["prompt"]): r["slope"] for r in exact_rows}
        change = max(abs(r["slope"] - exact_slope[(r["region"], r["prompt"])]) for r in screened
                     if r["prompt"] in confirmed)  # fmt: skip
        wanted = []
        for region in regions:
            mine = [r["slope"] for r in exact_rows if r["region"] == region]
            line = mine[min(top, len(mine)) - 1]
            wanted += [r["prompt"] for r in screened if r["region"] == region and r["prompt"] not in confirmed
                       and r["slope"] + SCREEN_MARGIN * change >= line]  # fmt: skip
    for row in exact_rows:
        row["text"] = "fp32"
    rest = [dict(row, best=False, text="int8 screen") for row in screened if row["prompt"] not in confirmed]
    return exact_rows + rest
