"""The prompt lab's Tune: a weighted ensemble over the candidate pairs the page holds, tuned by the function
`cookstate tune` calls (stored.tuning.load_references and tune, never a second tuner), on the runs whose
annotated time the page holds, with the page's reference first (it is the one the tuner calibrates on), so

    cookstate tune REFERENCE OTHER... --prompts CANDIDATES.toml --at REFERENCE=AT --at OTHER=T ...
                   --region R --seed S --generations G --window W --out FILE

writes, byte for byte, what the page's Save writes for the same inputs. It runs in a worker thread (the
server's), one at a time; Stop sets an event the tuner reads between CMA-ES generations, as a Ctrl-C on the
command line: the best weights so far are kept.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.method.recognizer import Recognizer
from cookstate.runtime.stored.tuning import Tuned, best_pair, load_references, tune
from cookstate.runtime.stored.weightedruns import recognizer_series
from cookstate.runtime.towers.prompts import PromptPair

from .pageterms import in_page_terms

if TYPE_CHECKING:
    from .labstate import Lab


@dataclass(frozen=True)
class TuneRequest:
    """/api/tune: what `cookstate tune` is given, in the page's terms (runs by index)."""

    region: str
    at: float  # the reference's annotated time
    reference: int
    annotated: dict[int, float]  # the other runs' annotated times: each one more reference
    seed: int
    generations: int
    window: int | None  # None: the lab's


@dataclass
class Tuning:
    """The last tune's result, kept for Save (by its number: a Save names the result the page shows)."""

    number: int
    tuned: Tuned
    pairs: list[PromptPair]
    best: PromptPair  # select's rule over the same references: the pair shown beside the ensemble


class LabTuner:
    def __init__(self, lab: "Lab"):
        self.lab = lab
        self.stop_event = threading.Event()
        self._running = threading.Lock()  # one tune at a time; Stop does not wait for it
        self.last: Tuning | None = None
        self._count = 0

    def candidates(self) -> list[PromptPair]:
        """The pairs a tune weighs: the --prompts files' (their order), then the pairs added on the page (theirs)."""
        pairs = [p for p in self.lab.candidates if isinstance(p, PromptPair)]
        pairs += [p for label in self.lab.added for p in [self.lab.pairs[label]] if isinstance(p, PromptPair)]
        return pairs

    def stop(self) -> bool:
        """Stops the running tune at its next generation; False where none runs."""
        if not self._running.locked():
            return False
        self.stop_event.set()
        return True

    def tune(self, request: TuneRequest) -> dict:
        lab = self.lab
        reference = lab.run_index(request.reference)
        for index in request.annotated:
            lab.run_index(index)
        if request.region not in lab.common_regions:
            raise CookstateError(
                f"no region {request.region!r} in every run; they have {', '.join(lab.common_regions)}"
            )
        pairs = self.candidates()
        if len(pairs) < 2:
            raise CookstateError("Tune weighs two or more candidate pairs: add pairs, or give --prompts FILE.toml")
        window = lab.window if request.window is None else request.window
        times = {reference: request.at} | {i: t for i, t in request.annotated.items() if i != reference}
        order = [reference] + sorted(i for i in times if i != reference)  # the tuner calibrates on the first
        folders = [str(lab.runs[i].folder) for i in order]
        if not self._running.acquire(blocking=False):
            raise CookstateError("a tune is running: stop it, or wait for it")
        try:
            self.stop_event.clear()
            log: list[str] = []
            with lab._lock:  # the runs' stored embeddings, read as the lab's other requests read them
                references, region = load_references(
                    folders, dict(zip(folders, (times[i] for i in order))), lab.text, pairs, request.region
                )
            # CMA-ES on the references loaded above, outside the lab's lock: the page's other
            # requests (curves, moments, frames) are answered meanwhile. The text side locks its own embedding.
            tuned = tune(references, lab.text, pairs, region, request.seed, request.generations, window,
                         log.append, self.stop_event)  # fmt: skip
            best = pairs[best_pair(references, pairs)]
            with lab._lock:
                self._count += 1
                self.last = Tuning(self._count, tuned, pairs, best)
                return self._answer(self.last, reference, request, window, log)
        finally:
            self._running.release()

    def _answer(self, tuning: Tuning, reference: int, request: TuneRequest, window: int, log: list[str]) -> dict:
        """What the page draws: the weights, and per run the ensemble's series beside the best pair's (the page's
        own curves of it), each with what it detects (the pair calibrated on the reference as the moment is)."""
        lab, recognizer = self.lab, tuning.tuned.recognizer
        pair_moment = lab.moment(tuning.best.name, recognizer.region, request.at, reference, request.annotated, window)
        pair_tables = lab.curves(tuning.best.name, window)
        runs = []
        for index, run in enumerate(lab.runs):
            series = recognizer_series(run, lab.text, recognizer)
            pair = pair_tables[index].get(recognizer.region, tuning.best.name)
            runs.append(
                {
                    "run": index,
                    "ensemble": {"p_pos": series.p_pos, "sma": series.sma},
                    "ensemble_detected": recognizer.detect(series.t, series.p_pos),
                    "pair": {"p_pos": pair.p_pos, "sma": pair.sma},
                    "pair_detected": pair_moment.detections[index]["detected"],
                }
            )
        members = recognizer.ensemble.members if recognizer.ensemble is not None else ()
        return {
            "number": tuning.number,
            "weights": [
                {
                    "prompt": m.prompt,
                    "shown": lab.shown(m.prompt),
                    "positive": m.positive,
                    "negative": m.negative,
                    "w_positive": m.w_positive,
                    "w_negative": m.w_negative,
                }  # fmt: skip
                for m in members
            ],
            "threshold": recognizer.threshold,
            "pair_threshold": pair_moment.recognizer.threshold,
            "best": tuning.best.name,
            "best_shown": lab.shown(tuning.best.name),
            "loss": tuning.tuned.loss,
            "interrupted": tuning.tuned.interrupted,
            "rows": tuning.tuned.rows,
            "warnings": list(dict.fromkeys([in_page_terms(w) for w in tuning.tuned.warnings] + pair_moment.warnings)),
            "log": log,
            "runs": runs,
        }

    def recognizer(self, number: int) -> Recognizer:
        """The recogniser of tune `number`, the one the page shows; refused where a later tune replaced it."""
        if self.last is None or self.last.number != number:
            raise CookstateError(f"tune {number} is not the last one this lab holds: tune again, then save")
        return self.last.tuned.recognizer
