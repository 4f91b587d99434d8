"""Online recognisers: fed one score (or one frame) at a time, they report the state change once.

recognizer = Recognizer.load("boil.json")
watcher = Watcher(model, [recognizer])          # several recognisers share one encode per region
for t, frame in camera:
    for event in watcher.feed(t, frame):
        print(event.prompt, "changed at", event.t)
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Sequence

import numpy as np

from ..base.errors import CookstateError
from ..base.files import check_bool, check_known_keys, check_number, check_str, check_text, read_json, write_json
from ..frames.ticks import DEFAULT_RATE_HZ, check_rate
from ..towers.preprocess import Region
from ..towers.prompts import PromptPair, is_adhoc, prompt_label, unique_prompts
from ..towers.scoring import FrameScores
from .ensemble import Ensemble
from .timeseries import (
    DEFAULT_WINDOW,
    FloatSeries,
    RollingMean,
    Series,
    SeriesTable,
    check_window,
    first_crossing,
    first_full_sample,
    last_sample_at,
    smoothed,
    threshold_at,
)

RECOGNIZER_KEYS = ("model", "region", "prompt", "window", "threshold", "discrete")


@dataclass
class Event:
    t: float
    region: str
    prompt: str
    value: float  # the SMA (raw value in discrete mode) that reached the threshold
    threshold: float
    positive: str | None = None  # the positive sentence (a Watcher fills it in): the lab's state message


@dataclass
class Recognizer:
    """A calibrated threshold on the SMA of one (region, prompt) series."""

    threshold: float
    region: str = "full"
    prompt: str = ""
    window: int = DEFAULT_WINDOW
    discrete: bool = False
    model: str | None = None  # model_id of the model folder it was calibrated with
    ignore_first: float = 0.0
    full_window: bool = True  # a detection needs `window` samples (False: the mean of the first few may fire)
    box: list[int] | None = None  # x, y, w, h of the region, where known
    positive: str | None = None  # its sentences: run as given where the model folder does not hold the prompt
    negative: str | None = None
    model_dir: str | None = None
    rate_hz: float | None = None  # sampling rate of the reference: the window spans window / rate_hz seconds
    semantic: bool | None = None
    annotated: float | None = None
    ensemble: Ensemble | None = None  # weighted sentence pairs (ensemble.py) in place of one pair
    _mean: RollingMean = field(init=False, repr=False)
    detected_at: float | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        """Every field checked here, so a recognizer made in code and one loaded from a file obey one rule."""
        if (self.positive is None) != (self.negative is None):
            raise CookstateError("a recognizer with ad-hoc sentences needs both positive and negative")
        if self.ensemble is not None:
            self.ensemble = Ensemble.from_json(self.ensemble)
            if self.positive is not None:
                raise CookstateError("a recognizer runs an ensemble or positive/negative sentences, not both")
            self.prompt = self.prompt or self.ensemble.label
            if self.prompt in {m.prompt for m in self.ensemble.members}:  # its series would be read as the member's
                raise CookstateError(f"an ensemble cannot be named like its member {self.prompt!r}")
        if self.positive is not None and self.negative is not None and (not self.prompt or is_adhoc(self.prompt)):
            self.prompt = PromptPair.adhoc(self.positive, self.negative).name  # named by its text, as it was scored
        if self.prompt != "":  # "" where a recognizer is fed plain arrays in code and watches no prompt
            check_text(self.prompt, "'prompt' (CHANGE:STYLE, or positive and negative sentences)")
        check_text(self.region, "'region'")
        self.window = check_window(self.window, "'window'")
        self.threshold = check_number(self.threshold, "'threshold'")  # NaN would never fire, -inf at once
        self.ignore_first = check_number(self.ignore_first, "'ignore_first' (seconds)", minimum=0)
        check_bool(self.discrete, "'discrete'")
        check_bool(self.full_window, "'full_window'")
        if self.rate_hz is not None:
            self.rate_hz = check_rate(self.rate_hz, "'rate_hz'")
        if self.annotated is not None:
            self.annotated = check_number(self.annotated, "'annotated' (seconds)")
        if self.model is not None:
            check_str(self.model, "'model' (the model_id it was calibrated with)")
        if self.model_dir is not None:
            check_str(self.model_dir, "'model_dir'")
        if self.semantic is not None:
            check_bool(self.semantic, "'semantic'")
        if self.box is not None:
            self.box = Region.from_box(self.region, self.box, "'box'").box
        self._mean = RollingMean(1 if self.discrete else self.window)

    def check_model(self, model_id: str | None, where: str) -> None:
        """Refuse scores of another model than the one this threshold was calibrated with."""
        if self.model is not None and model_id is not None and model_id != self.model:
            raise CookstateError(
                f"recognizer for {self.prompt!r} was calibrated with model {self.model[:12]}…, but {where} is "
                f"model {model_id[:12]}…; its threshold does not hold there: calibrate it again with that model"
            )

    # -- online ------------------------------------------------------------------------------------
    def update(self, t: float, p_pos: float) -> tuple[float, Event | None]:
        """Add one sample; returns the current SMA and the event the first time it reaches the threshold."""
        value = self._mean.add(p_pos)
        may_fire = self._mean.full or not self.full_window  # discrete: a window of one, full at once
        if self.detected_at is None and may_fire and t >= self.ignore_first and value >= self.threshold:
            self.detected_at = float(t)
            return value, Event(float(t), self.region, self.prompt, value, self.threshold)
        return value, None

    def reset(self) -> None:
        self._mean.clear()
        self.detected_at = None

    # -- offline -----------------------------------------------------------------------------------
    def detect(self, t: FloatSeries, p_pos: FloatSeries) -> float | None:
        return first_crossing(
            t,
            smoothed(p_pos, self.window, self.discrete),
            self.threshold,
            self.ignore_first,
            first_full_sample(self.window, self.discrete, self.full_window),
        )

    @property
    def scored_prompts(self) -> list[str | PromptPair]:
        """What a Watcher or a stored run must score for it: its pair, or its ensemble's member pairs."""
        return list(self.ensemble.pairs) if self.ensemble is not None else [self.prompt_pair]

    @property
    def prompt_pair(self) -> str | PromptPair:
        if self.positive is not None and self.negative is not None:
            return PromptPair(self.prompt, self.positive, self.negative)
        return self.prompt

    @property
    def region_box(self) -> Region:
        if self.box is None:
            raise CookstateError(
                f"the recognizer does not know where region {self.region!r} is; pass --region {self.region}=x,y,w,h"
            )
        x, y, w, h = self.box
        return Region(self.region, x, y, w, h)

    def to_json(self) -> dict:
        data = {f.name: getattr(self, f.name) for f in fields(self) if f.init}
        if self.ensemble is not None:
            data["ensemble"] = self.ensemble.to_json()
        return {k: data[k] for k in RECOGNIZER_KEYS} | {
            k: v for k, v in data.items() if k not in RECOGNIZER_KEYS and v is not None
        }

    def save(self, path: str | Path, overwrite: bool = True) -> None:
        """model_dir is written relative to the file's folder (load resolves it there), so a folder holding
        the model and its recognizers can be moved or copied to the robot as a whole. Without `overwrite`,
        FileExistsError where the file exists, decided atomically (two savers of one name: one wins)."""
        data = self.to_json()
        if self.model_dir is not None:
            data["model_dir"] = Path(
                os.path.relpath(os.path.abspath(self.model_dir), os.path.abspath(Path(path).parent))
            ).as_posix()
        write_json(path, data, overwrite)

    @classmethod
    def load(cls, path: str | Path) -> "Recognizer":
        data = read_json(path, "recognizer", missing="does not exist (make one with `cookstate calibrate`)")
        if not isinstance(data, dict):
            raise CookstateError(f"recognizer {path} is not a JSON object")
        check_known_keys(data, f"recognizer {path}", [f.name for f in fields(cls) if f.init])
        missing = [k for k in RECOGNIZER_KEYS if k not in data]
        if missing:
            raise CookstateError(f"recognizer {path} lacks {', '.join(missing)}")
        if isinstance(data.get("model_dir"), str) and not Path(data["model_dir"]).is_absolute():
            data["model_dir"] = str(
                (Path(path).parent / data["model_dir"]).resolve()
            )  # relative to the file, not the cwd
        try:
            return cls(**data)
        except CookstateError as exc:
            raise CookstateError(f"recognizer {path}: {exc}") from None


def calibrate(
    series: Series,
    annotated: float,
    window: int = DEFAULT_WINDOW,
    discrete: bool = False,
    **recognizer_fields,
) -> Recognizer:
    """Threshold = the SMA (raw value if discrete) at the last sample at or before the annotated time."""
    threshold = threshold_at(series.t, smoothed(series.p_pos, window, discrete), annotated)
    return Recognizer(
        threshold=threshold,
        region=series.region,
        prompt=series.prompt,
        window=window,
        discrete=discrete,
        annotated=float(annotated),
        **recognizer_fields,
    )


def annotated_before_full_window(recognizer: Recognizer, t: FloatSeries) -> str | None:
    """A warning where the reference's annotated time falls before its first full window: the threshold
    is then the mean of fewer than `window` samples, which a detection (needing a full window) never sees."""
    first = first_full_sample(recognizer.window, recognizer.discrete, recognizer.full_window)
    if recognizer.annotated is None or first == 0 or len(t) == 0:
        return None
    index = last_sample_at(t, recognizer.annotated)
    if index >= first:
        return None
    full_at = f"t={float(t[first]):.2f} s" if first < len(t) else "a time the reference does not reach"
    return (
        f"the annotated time {recognizer.annotated:g} s falls before the reference's first full window of "
        f"{recognizer.window} samples ({full_at}): the threshold is the mean of only {index + 1} samples, and a "
        "detection needs a full window; annotate a later change, shorten --window, or pass --no-full-window"
    )


def rate_warning(recognizer: Recognizer, rate_hz: float, what: str) -> str | None:
    """A warning where `what` (a flag, a series) samples at another rate than the recogniser was calibrated
    at: its window of `window` samples then spans another time, which its threshold does not describe."""
    calibrated = recognizer.rate_hz
    if calibrated is None or math.isclose(calibrated, rate_hz, rel_tol=1e-9):
        return None
    samples = 1 if recognizer.discrete else recognizer.window
    return (
        f"the recognizer for {recognizer.prompt!r} on {recognizer.region} was calibrated at {calibrated:g} Hz, where "
        f"its window of {samples} samples spans {samples / calibrated:.3g} s; {what} samples at {rate_hz:g} Hz, "
        f"where it spans {samples / rate_hz:.3g} s: its threshold does not hold there and events move; sample at "
        f"{calibrated:g} Hz, or calibrate again at {rate_hz:g} Hz"
    )


def series_rate_warning(recognizer: Recognizer, table: SeriesTable) -> str | None:
    """rate_warning for a scored series (a file's, or rescore's in memory); none where it says no rate (one
    made by hand)."""
    rate = table.meta.get("rate_hz")
    return None if rate is None else rate_warning(recognizer, float(rate), f"the series {table.path}")


def recognizers_rate(
    recognizers: Sequence[Recognizer], given: float | None, what: str = "--rate"
) -> tuple[float, list[str]]:
    """The sampling rate to use with these recognisers, and the warnings to give: `given` where given (a
    warning for each recogniser calibrated at another), else the one rate they were calibrated at, else the
    default. Recognisers calibrated at different rates need a rate given."""
    rates = sorted({r.rate_hz for r in recognizers if r.rate_hz is not None})
    if given is None:
        if len(rates) > 1:
            raise CookstateError(
                f"the recognizers were calibrated at different rates ({', '.join(f'{r:g} Hz' for r in rates)}): "
                "pass --rate (each at another rate is warned about), or calibrate them at one"
            )
        return (rates[0] if rates else DEFAULT_RATE_HZ), []
    rate = check_rate(given, what)
    return rate, [w for r in recognizers if (w := rate_warning(r, rate, f"{what} {rate:g}")) is not None]


class Watcher:
    """Scores every frame once for all its regions and prompts, and feeds the recognisers from those scores.

    `prompts` may add prompts to score beside the recognisers' own (e.g. to record them in a series); every
    (region, prompt) also gets its trailing mean over `window` samples (`last_sma`), as series.csv records it.
    """

    def __init__(
        self,
        model,
        recognizers: Sequence[Recognizer] = (),
        regions: Sequence[Region] = (),
        prompts: Sequence[str | PromptPair] = (),
        window: int = DEFAULT_WINDOW,
    ):
        self.model = model
        self.window = check_window(window)
        self.recognizers = list(recognizers)
        names = [r.name for r in regions]
        if len(set(names)) != len(names):
            raise CookstateError(f"region names must be unique, got {names}")
        boxes = {r.name: r for r in regions}
        for recognizer in self.recognizers:
            recognizer.check_model(model.model_id, str(model.folder))
            if recognizer.region not in boxes:
                boxes[recognizer.region] = recognizer.region_box
        self.regions = list(boxes.values())
        self.prompts = unique_prompts([*prompts, *(p for r in self.recognizers for p in r.scored_prompts)])
        if not self.regions or not self.prompts:
            raise CookstateError("nothing to watch: give at least one region and one prompt or recognizer")
        model.prompt_matrix(self.prompts)  # unknown prompts fail now, not on the first frame
        labels = [prompt_label(p) for p in self.prompts]
        region_names = [b.name for b in self.regions]
        self._region_names = region_names
        # each recogniser's region and the columns of the scores it reads: its prompt's, or its members'
        self._index = [
            (region_names.index(r.region), [labels.index(prompt_label(p)) for p in r.scored_prompts])
            for r in self.recognizers
        ]
        self._positives = [
            r.ensemble.leading_positive
            if r.ensemble is not None
            else r.positive
            if r.positive is not None
            else model.prompt_sentences(r.prompt).positive
            for r in self.recognizers
        ]
        self.last_inputs: list[float] = []  # what each recogniser was fed at the last frame (its P(positive))
        self.last_scores: FrameScores | None = None
        self.last_embeddings: np.ndarray | None = None  # [region, dim] of the last frame
        self.last_values: list[float] = []  # each recogniser's own SMA (raw value if discrete) at the last frame
        self.reset()

    def reset(self) -> None:
        """Clear every SMA and detection: the next frame starts afresh."""
        for recognizer in self.recognizers:
            recognizer.reset()
        self._means = [[RollingMean(self.window) for _ in self.prompts] for _ in self.regions]
        self.last_sma: np.ndarray | None = None  # [region, prompt] at the last frame

    def last_frame(self) -> tuple[FrameScores, np.ndarray]:
        """The scores and the SMAs [region, prompt] of the last frame fed since the last reset."""
        if self.last_scores is None or self.last_sma is None:
            raise CookstateError("the watcher has scored no frame since it was armed")
        return self.last_scores, self.last_sma

    def last_frame_embeddings(self) -> np.ndarray:
        """The image embeddings [region, dim] of the last frame fed since the last reset."""
        if self.last_embeddings is None:
            raise CookstateError("the watcher has encoded no frame since it was armed")
        return self.last_embeddings

    @property
    def unwatched(self) -> list[str]:
        """Regions no recogniser watches (scored only for the prompts beside them); none without recognisers,
        whose every region is what the watcher is for."""
        if not self.recognizers:
            return []
        watched = {r.region for r in self.recognizers}
        return [r.name for r in self.regions if r.name not in watched]

    def feed(self, t: float, frame_bgr: np.ndarray, skip: Sequence[str] = ()) -> list[Event]:
        """Encodes and scores the frame; `skip`: unwatched regions not to encode this time (nobody reads their
        scores: the ROS node with no subscriber to ~scores, ~sma or ~debug_image). Their scores, embeddings
        and SMAs are NaN for this frame, and their SMAs start afresh when they are encoded again."""
        regions = self.regions  # one list for the frame: a re-aim replaces it
        skipped = set(skip)
        if skipped & {r.region for r in self.recognizers}:
            raise CookstateError(f"a recogniser watches a region asked to be skipped: {sorted(skipped)}")
        kept = [number for number, region in enumerate(regions) if region.name not in skipped]
        embeddings = self.model.encode(frame_bgr, [regions[number] for number in kept])
        if len(kept) == len(regions):
            self.last_embeddings = embeddings  # what a stored run keeps
            scores = self.model.score_embeddings(embeddings, self.prompts, self._region_names)
        else:
            some = self.model.score_embeddings(embeddings, self.prompts, [self._region_names[n] for n in kept])
            self.last_embeddings = np.full((len(regions), embeddings.shape[1]), np.nan, embeddings.dtype)
            self.last_embeddings[kept] = embeddings
            whole = []
            for part in (some.cos_pos, some.cos_neg, some.p_pos):
                array = np.full((len(regions), len(self.prompts)), np.nan, part.dtype)
                array[kept] = part
                whole.append(array)
            scores = FrameScores(tuple(self._region_names), some.prompts, *whole)
            for number in set(range(len(regions))) - set(kept):
                self._means[number] = [RollingMean(self.window) for _ in self.prompts]
        self.last_scores = scores
        self.last_sma = np.array(
            [
                [mean.add(float(v)) if r in kept else math.nan for mean, v in zip(row, values)]
                for r, (row, values) in enumerate(zip(self._means, scores.p_pos))
            ]
        )
        events, self.last_values, self.last_inputs = [], [], self.recognizer_inputs(scores)
        for recognizer, p_pos, positive in zip(self.recognizers, self.last_inputs, self._positives):
            value, event = recognizer.update(t, p_pos)
            self.last_values.append(value)
            if event is not None:
                event.positive = positive
                events.append(event)
        return events

    def recognizer_inputs(self, scores: FrameScores) -> list[float]:
        """What each recogniser reads of a frame's scores: its pair's P(positive), or its ensemble's degree of
        change, one weighted sum over the cosines already scored."""
        inputs = []
        for recognizer, (r, columns) in zip(self.recognizers, self._index):
            if recognizer.ensemble is None:
                inputs.append(float(scores.p_pos[r, columns[0]]))
            else:
                (degree,) = recognizer.ensemble.degrees(
                    scores.cos_pos[r, columns], scores.cos_neg[r, columns], self.model.logit_scale
                )
                inputs.append(degree)
        return inputs

    @property
    def done(self) -> bool:
        return bool(self.recognizers) and all(r.detected_at is not None for r in self.recognizers)
