"""Online recognisers: fed one score (or one frame) at a time, they report the state change once.

recognizer = Recognizer.load("boil.json")
watcher = Watcher(model, [recognizer])          # several recognisers share one encode per region
for t, frame in camera:
    for event in watcher.feed(t, frame):
        print(event.prompt, "changed at", event.t)
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import CookstateError
from .files import read_json, write_json
from .preprocess import Region
from .prompts import PromptPair, prompt_label
from .series import DEFAULT_WINDOW, RollingMean, check_window, first_crossing, smoothed, threshold_at
from .seriesfile import Series

RECOGNIZER_KEYS = ("model", "region", "prompt", "window", "threshold", "discrete")


@dataclass
class Event:
    t: float
    region: str
    prompt: str
    value: float  # the SMA (raw value in discrete mode) that reached the threshold
    threshold: float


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
    box: list[int] | None = None  # x, y, w, h of the region, where known
    positive: str | None = None  # sentences of an ad-hoc prompt
    negative: str | None = None
    model_dir: str | None = None
    rate_hz: float | None = None  # sampling rate of the reference: the window spans window / rate_hz seconds
    semantic: bool | None = None
    annotated: float | None = None
    _mean: RollingMean = field(init=False, repr=False)
    detected_at: float | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if (self.positive is None) != (self.negative is None):
            raise CookstateError("a recognizer with ad-hoc sentences needs both positive and negative")
        if self.positive is not None:
            self.prompt = PromptPair.adhoc(self.positive, self.negative).name
        self.window = check_window(self.window)
        if isinstance(self.threshold, bool) or not isinstance(self.threshold, (int, float)):
            raise CookstateError(f"threshold must be a number, got {self.threshold!r}")
        self.threshold = float(self.threshold)
        if self.box is not None and (
            len(self.box) != 4 or not all(isinstance(v, int) and not isinstance(v, bool) for v in self.box)
        ):
            raise CookstateError(f"box must be [x, y, w, h] in whole pixels, got {self.box!r}")
        self._mean = RollingMean(1 if self.discrete else self.window)

    # -- online ------------------------------------------------------------------------------------
    def update(self, t: float, p_pos: float) -> tuple[float, Event | None]:
        """Add one sample; returns the current SMA and the event the first time it reaches the threshold."""
        value = self._mean.add(p_pos)
        if self.detected_at is None and t >= self.ignore_first and value >= self.threshold:
            self.detected_at = float(t)
            return value, Event(float(t), self.region, self.prompt, value, self.threshold)
        return value, None

    def reset(self) -> None:
        self._mean.clear()
        self.detected_at = None

    # -- offline -----------------------------------------------------------------------------------
    def detect(self, t: Sequence[float], p_pos: Sequence[float]) -> float | None:
        return first_crossing(t, smoothed(p_pos, self.window, self.discrete), self.threshold, self.ignore_first)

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
        return Region(self.region, *self.box)

    def to_json(self) -> dict:
        data = {f.name: getattr(self, f.name) for f in fields(self) if f.init}
        return {k: data[k] for k in RECOGNIZER_KEYS} | {
            k: v for k, v in data.items() if k not in RECOGNIZER_KEYS and v is not None
        }

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "Recognizer":
        data = read_json(path, "recognizer", missing="does not exist (make one with `cookstate calibrate`)")
        if not isinstance(data, dict):
            raise CookstateError(f"recognizer {path} is not a JSON object")
        missing = [k for k in RECOGNIZER_KEYS if k not in data]
        if missing:
            raise CookstateError(f"recognizer {path} lacks {', '.join(missing)}")
        known = {f.name for f in fields(cls) if f.init}
        try:
            return cls(**{k: v for k, v in data.items() if k in known})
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


class Watcher:
    """Scores every frame once for all its regions and prompts, and feeds the recognisers from those scores.

    `prompts` may add prompts to score beside the recognisers' own (e.g. to record them in a series).
    """

    def __init__(
        self,
        model,
        recognizers: Sequence[Recognizer] = (),
        regions: Sequence[Region] = (),
        prompts: Sequence[str | PromptPair] = (),
    ):
        self.model = model
        self.recognizers = list(recognizers)
        names = [r.name for r in regions]
        if len(set(names)) != len(names):
            raise CookstateError(f"region names must be unique, got {names}")
        boxes = {r.name: r for r in regions}
        for recognizer in self.recognizers:
            if recognizer.model is not None and recognizer.model != model.model_id:
                raise CookstateError(
                    f"recognizer for {recognizer.prompt!r} was calibrated with another model "
                    f"({recognizer.model[:12]}…) than {model.folder} ({model.model_id[:12]}…); calibrate it again"
                )
            if recognizer.region not in boxes:
                boxes[recognizer.region] = recognizer.region_box
        self.regions = list(boxes.values())
        self.prompts = list(dict.fromkeys([*prompts, *(r.prompt_pair for r in self.recognizers)]))
        if not self.regions or not self.prompts:
            raise CookstateError("nothing to watch: give at least one region and one prompt or recognizer")
        model.prompt_matrix(self.prompts)  # unknown prompts fail now, not on the first frame
        labels = [prompt_label(p) for p in self.prompts]
        region_names = [b.name for b in self.regions]
        self._index = [(region_names.index(r.region), labels.index(r.prompt)) for r in self.recognizers]
        self.last_scores = None

    def feed(self, t: float, frame_bgr: np.ndarray) -> list[Event]:
        scores = self.model.score(frame_bgr, self.regions, self.prompts)
        self.last_scores = scores
        events = []
        for recognizer, (r, p) in zip(self.recognizers, self._index):
            _, event = recognizer.update(t, float(scores.p_pos[r, p]))
            if event is not None:
                events.append(event)
        return events

    @property
    def done(self) -> bool:
        return bool(self.recognizers) and all(r.detected_at is not None for r in self.recognizers)
