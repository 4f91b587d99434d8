"""The paper's experiment: rank prompts by LA slope, calibrate on a reference, detect on unknown videos."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..base.errors import CookstateError
from ..base.files import (
    check_bool,
    check_dict,
    check_known_keys,
    check_list,
    check_number,
    check_str,
    check_text,
    read_toml,
)
from ..base.limits import DEFAULT_THREADS
from ..frames.sources import DEFAULT_RATE_HZ
from ..frames.ticks import check_rate
from ..method.recognizer import Recognizer, annotated_before_full_window, calibrate
from ..method.timeseries import DEFAULT_WINDOW, SeriesTable, check_window, la_slope
from ..towers.preprocess import Region
from .corpus import CORPUS_RECORD, encode_corpus
from .encodejob import EncodeSettings, Recording


def rank_prompts(table: SeriesTable) -> list[dict]:
    """LA slope of every (region, prompt), best first; `best` marks the steepest prompt per region."""
    rows: list[dict] = [
        {"region": s.region, "prompt": s.prompt, "slope": la_slope(s.t, s.p_pos)} for s in table.series.values()
    ]
    rows.sort(key=lambda row: (-row["slope"], row["region"], row["prompt"]))
    seen = set()
    for row in rows:
        row["best"] = row["region"] not in seen
        seen.add(row["region"])
    return rows


def best_prompt(table: SeriesTable, region: str) -> str:
    for row in rank_prompts(table):
        if row["region"] == region:
            return row["prompt"]
    raise CookstateError(f"{table.path} has no series for region {region!r}")


def recognizer_from_table(
    table: SeriesTable,
    annotated: float,
    region: str,
    prompt: str | None = None,
    window: int = DEFAULT_WINDOW,
    discrete: bool = False,
) -> Recognizer:
    """calibrate() with what the run recorded beside the series: model, region box, sentences."""
    prompt = prompt or best_prompt(table, region)
    series = table.get(region, prompt)
    meta = table.meta
    # its sentences, always: a candidate rescored from a file is no prompt set of the model folder, so detect and the
    # nodes run them as given (a prompt the folder holds with these sentences still scores the folder's rows)
    sentences = meta.get("prompts", {}).get(prompt, {})
    return calibrate(
        series,
        annotated,
        window=window,
        discrete=discrete,
        model=meta.get("model"),
        model_dir=meta.get("model_dir"),
        rate_hz=meta.get("rate_hz"),
        semantic=meta.get("semantic"),
        box=meta.get("regions", {}).get(region),
        positive=sentences.get("positive"),
        negative=sentences.get("negative"),
    )


CALIBRATED_ON_RANDOM_WEIGHTS = (
    "the series was scored with random weights: this threshold proves the machinery, not recognition"
)


def calibrate_table(
    table: SeriesTable,
    annotated: float,
    region: str,
    prompt: str | None = None,
    window: int = DEFAULT_WINDOW,
    discrete: bool = False,
    ignore_first: float = 0.0,
    full_window: bool = True,
) -> tuple[Recognizer, list[str]]:
    """What `calibrate` saves for a series (a file's, or rescore's in memory), and the warnings it prints:
    an annotated time before the first full window, random weights."""
    recognizer = recognizer_from_table(table, annotated, region, prompt, window, discrete)
    recognizer.ignore_first = check_number(ignore_first, "ignore_first (seconds)", minimum=0)
    recognizer.full_window = check_bool(full_window, "full_window")
    warnings = []
    early = annotated_before_full_window(recognizer, table.get(recognizer.region, recognizer.prompt).t)
    if early:
        warnings.append(early)
    if recognizer.semantic is False:
        warnings.append(CALIBRATED_ON_RANDOM_WEIGHTS)
    return recognizer, warnings


def detection_diff(detected: float | None, annotated: float) -> float | None:
    """The paper's Diff: |detected - annotated| seconds, None where nothing was detected."""
    return None if detected is None else abs(detected - annotated)


@dataclass
class Video:
    name: str
    path: Path
    annotated: float
    topic: str | None = None  # image topic where the video is a bag


PLAN_KEYS = (
    "model",
    "prompts",
    "rate",
    "window",
    "discrete",
    "ignore_first",
    "full_window",
    "topic",
    "regions",
    "reference",
    "unknown",
)
VIDEO_KEYS = ("name", "video", "annotated", "topic")


@dataclass
class EvaluationPlan:
    """An evaluation file (TOML): regions, prompts, one reference and the unknown videos, all annotated."""

    path: Path
    regions: list[Region]
    prompts: list[str]
    reference: Video
    unknown: list[Video]
    rate_hz: float = DEFAULT_RATE_HZ
    window: int = DEFAULT_WINDOW
    discrete: bool = False
    model_dir: Path | None = None
    ignore_first: float = 0.0
    full_window: bool = True  # a detection needs a full window of samples (series.first_full_sample)

    @classmethod
    def load(cls, path: str | Path) -> "EvaluationPlan":
        """Every key checked here, once: type, finite, in range; an unknown key (a typo) is refused."""
        path = Path(path)
        data = read_toml(path, "evaluation file")
        base = path.parent

        def key(name: str) -> str:
            return f"{path}: {name!r}"

        check_known_keys(data, str(path), PLAN_KEYS)
        for name in ("regions", "prompts", "reference", "unknown"):
            if name not in data:
                raise CookstateError(
                    f'{path}: needs [regions] NAME = [x, y, w, h], prompts = ["CHANGE:STYLE", ...], [reference] '
                    f"and [[unknown]] tables; {name!r} is missing"
                )
        topic = check_str(data["topic"], key("topic")) if "topic" in data else None  # default for every bag

        def video(entry: dict, where: str) -> Video:
            check_dict(entry, key(where))
            check_known_keys(entry, f"{path}: {where}", VIDEO_KEYS)
            if "video" not in entry or "annotated" not in entry:
                raise CookstateError(f'{path}: {where} needs video = "FILE" and annotated = SECONDS')
            file = check_str(entry["video"], key(f"{where}.video"))
            return Video(
                check_text(entry["name"], key(f"{where}.name")) if "name" in entry else Path(file).stem,
                base / file,
                check_number(entry["annotated"], key(f"{where}.annotated"), minimum=0),
                check_str(entry["topic"], key(f"{where}.topic")) if "topic" in entry else topic,
            )

        regions = []
        for name, box in check_dict(data["regions"], key("regions")).items():
            check_text(name, f"{path}: region name")  # as Region checks it, but naming the plan
            regions.append(Region.from_box(name, box, key(f"regions.{name}")))
        prompts = [check_text(p, f"{path}: prompt name") for p in check_list(data["prompts"], key("prompts"))]
        prompts = list(dict.fromkeys(prompts))  # a prompt named twice is one prompt (its series once)
        if not regions or not prompts:
            raise CookstateError(f"{path}: name at least one region and one prompt")
        reference = video(data["reference"], "reference")
        unknown = [video(e, f"unknown[{i}]") for i, e in enumerate(check_list(data["unknown"], key("unknown")))]
        if not unknown:
            raise CookstateError(f"{path}: list the unknown videos as [[unknown]] tables")
        names = [v.name for v in unknown]
        if len(set(names)) != len(names):
            raise CookstateError(f"{path}: the unknown videos need distinct names (name = ...), got {names}")
        return cls(
            path=path,
            regions=regions,
            prompts=prompts,
            reference=reference,
            unknown=unknown,
            rate_hz=check_rate(data.get("rate", DEFAULT_RATE_HZ), key("rate")),
            window=check_window(data.get("window", DEFAULT_WINDOW), key("window")),
            discrete=check_bool(data.get("discrete", False), key("discrete")),
            ignore_first=check_number(data.get("ignore_first", 0.0), key("ignore_first"), minimum=0),
            full_window=check_bool(data.get("full_window", True), key("full_window")),
            model_dir=base / check_str(data["model"], key("model")) if "model" in data else None,
        )

    def check_recordings(self) -> None:
        """Every recording is there and readable, before any work."""
        for video in [self.reference, *self.unknown]:
            where = f"{self.path}: recording {video.name!r}"
            if not video.path.exists():
                raise CookstateError(f"{where}: {video.path} does not exist")
            if not os.access(video.path, os.R_OK):
                raise CookstateError(f"{where}: {video.path} cannot be read")


def format_results_table(rows: list[dict], videos: list[str]) -> str:
    """The paper's result table: Diff (s) = |detected - annotated| per condition and video, NA if none."""
    header = ["condition", *[f"{v} Diff (s)" for v in videos]]
    lines = []
    for condition in dict.fromkeys(row["condition"] for row in rows):
        cells = [condition]
        for v in videos:
            row = next(r for r in rows if r["condition"] == condition and r["video"] == v)
            cells.append("NA" if row["diff"] is None else f"{row['diff']:.1f}")
        lines.append(cells)
    widths = [max(len(str(c)) for c in column) for column in zip(header, *lines)]
    render = lambda cells: "  ".join(str(c).ljust(w) for c, w in zip(cells, widths))  # noqa: E731
    return "\n".join([render(header), render(["-" * w for w in widths]), *map(render, lines)])


RESULT_COLUMNS = ("condition", "video", "annotated", "detected", "diff")


def format_recording_table(rows: list[dict]) -> str:
    """Per condition, every recording's detected and annotated times and Diff, then mean and median |Diff|
    over the detected ones and the misses (not detected): how a recogniser holds across a corpus."""
    import statistics

    lines = []
    for condition in dict.fromkeys(row["condition"] for row in rows):
        mine = [r for r in rows if r["condition"] == condition]
        width = max(len("recording"), *(len(r["video"]) for r in mine))
        lines += [
            f"# {condition}",
            f"{'recording':<{width}}  {'detected (s)':>12}  {'annotated (s)':>13}  {'Diff (s)':>8}",
        ]
        for r in mine:
            detected = "NA" if r["detected"] is None else f"{r['detected']:.1f}"
            diff = "NA" if r["diff"] is None else f"{r['diff']:.1f}"
            lines.append(f"{r['video']:<{width}}  {detected:>12}  {r['annotated']:>13.1f}  {diff:>8}")
        diffs = [r["diff"] for r in mine if r["diff"] is not None]
        mean = f"{statistics.fmean(diffs):.2f}" if diffs else "NA"
        median = f"{statistics.median(diffs):.2f}" if diffs else "NA"
        lines += [f"mean |Diff| {mean} s, median |Diff| {median} s, misses {len(mine) - len(diffs)} of {len(mine)}", ""]
    return "\n".join(lines).rstrip("\n")


def write_results_csv(rows: list[dict], path: str | Path) -> Path:
    """The rows of evaluate as CSV (RESULT_COLUMNS; an empty cell where nothing was detected)."""
    import csv
    import io

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(RESULT_COLUMNS)
    for r in rows:
        writer.writerow(
            ["" if r[c] is None else (repr(r[c]) if isinstance(r[c], float) else r[c]) for c in RESULT_COLUMNS]
        )
    from ..base.files import atomic_write_bytes

    atomic_write_bytes(path, buffer.getvalue().encode("utf-8"))
    return Path(path)


def plan_recordings(plan: EvaluationPlan, out_dir: str | Path) -> list:
    """A plan's recordings with their stored runs' folders: OUT/reference, OUT/unknown-1, ... (a folder of
    its own per recording: one that is not reusable is encoded again, by design)."""
    videos = [("reference", plan.reference)] + [(f"unknown-{n}", v) for n, v in enumerate(plan.unknown, 1)]
    return [(Recording(name, video.path, video.topic), Path(out_dir) / name) for name, video in videos]


def encode_settings(
    plan: EvaluationPlan, model_dir: str | Path, precision: str, threads: int | str, require_int8: bool = False
):
    """What a plan's recordings are encoded with."""
    return EncodeSettings(
        str(model_dir),
        precision,
        threads,
        tuple(plan.regions),
        tuple(plan.prompts),
        plan.rate_hz,
        plan.window,
        require_int8,
    )


def evaluate(
    plan: EvaluationPlan,
    model,
    out_dir: str | Path,
    precision: str = "fp32",
    threads: int | str = DEFAULT_THREADS,
    progress: bool = False,
    log=print,
    workers: int | None = None,
    ray: str | None = None,
    require_int8: bool = False,
) -> list[dict]:
    """Select the best prompt per region on the reference, calibrate, detect on every unknown video.

    `model`: a Model, or a model folder, whose image encoder (at `precision`, `threads`) is loaded only if
    a recording must be encoded: a recording stored under out_dir with the same key is reused or rescored
    (runrecord.judge), and `log` says which, and why. The ones to encode are encoded by corpus.encode_corpus:
    here, in `workers` processes, or on the Ray cluster at `ray`; the rest is done here."""
    from ..towers.framepath import Model
    from ..towers.scoring import TextSide
    from .seriescsv import read_series

    out_dir = Path(out_dir)
    plan.check_recordings()  # a missing recording fails now, not after the ones before it were encoded
    loaded = model if isinstance(model, Model) else None
    text = loaded.text if loaded is not None else TextSide.open(model, threads)
    precision = loaded.precision if loaded is not None else precision
    settings = encode_settings(plan, text.folder, precision, threads, require_int8)
    summary = encode_corpus(
        plan_recordings(plan, out_dir),
        settings,
        workers,
        ray,
        progress=progress,
        log=log,
        record=out_dir / CORPUS_RECORD,
        model=loaded,
    )
    if summary.failed:
        raise CookstateError(
            "cannot evaluate: "
            + "; ".join(f"{r['name']} ({r['path']}) {r['status']}: {r.get('error')}" for r in summary.failed)
            + f"; the others are stored under {out_dir} and reused next time"
        )

    reference = read_series(out_dir / "reference")
    ranking = rank_prompts(reference)
    recognizers = [
        recognizer_from_table(reference, plan.reference.annotated, region.name, None, plan.window, plan.discrete)
        for region in plan.regions
    ]
    rows = []
    for number, video in enumerate(plan.unknown, start=1):
        table = read_series(out_dir / f"unknown-{number}")
        for recognizer in recognizers:
            recognizer.ignore_first = plan.ignore_first
            recognizer.full_window = plan.full_window
            series = table.get(recognizer.region, recognizer.prompt)
            slope = next(
                r["slope"] for r in ranking if (r["region"], r["prompt"]) == (recognizer.region, recognizer.prompt)
            )
            rows.append(result_row(recognizer, video, recognizer.detect(series.t, series.p_pos), text.semantic, slope))
    return rows


def result_row(recognizer: Recognizer, video: "Video", detected: float | None, semantic, slope: float) -> dict:
    """One row of the paper's result table: a condition (a recogniser) on one unknown recording."""
    return {
        "condition": f"{recognizer.prompt}@{recognizer.region}",
        "region": recognizer.region,
        "prompt": recognizer.prompt,
        "video": video.name,
        "annotated": video.annotated,
        "detected": detected,
        "diff": detection_diff(detected, video.annotated),
        "threshold": recognizer.threshold,
        "semantic": semantic,
        "slope": slope,
    }
