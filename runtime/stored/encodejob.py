"""The unit of a corpus's work, the same for a local worker process and a Ray actor: encode one recording into a
stored run (`encode_recording`), with what that needs (the settings, the recording, the model), and what a lost
worker leaves (`lost_result`, `mark_unfinished`). `Pool` is what runs such jobs: corpus.LocalPool (worker
processes) and raycluster.RayPool (Ray actors) both are one.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, Sequence

from ..base.errors import CookstateError
from ..base.folderlock import hold_folder
from ..frames.framesource import FrameSource
from ..frames.ticks import DEFAULT_RATE_HZ
from ..method.timeseries import DEFAULT_WINDOW
from ..towers.ortsession import AUTO, usable_cores
from ..towers.preprocess import Region
from ..towers.prompts import PromptPair
from .runrecord import RUNNING, RunRecord

REPORT_EVERY_S = 0.25  # a worker reports its samples done at most this often


@dataclass(frozen=True)
class Recording:
    """One recording of a corpus: its stable name (the stored run's folder), absolute path, bag topic."""

    name: str
    path: Path
    topic: str | None = None


@dataclass(frozen=True)
class EncodeSettings:
    """What every recording is encoded with: the flags of `run` (plain data, sent to every worker)."""

    model_dir: str
    precision: str = "fp32"
    threads: int | str = AUTO
    regions: tuple[Region, ...] = ()
    prompts: tuple[str | PromptPair, ...] = ()
    rate_hz: float = DEFAULT_RATE_HZ
    window: int = DEFAULT_WINDOW
    require_int8: bool = False  # refuse, rather than run fp32, where int8 is not accurate on a worker's CPU

    @property
    def prompt_names(self) -> list[str]:
        return [p.name if isinstance(p, PromptPair) else p for p in self.prompts]


class Pool(Protocol):
    """What encodes a corpus's recordings: `run` brings every job to a result in `results` {name: result}, filled
    as they finish (a fault or Ctrl-C keeps the finished ones), counts each recording's `attempts`, tells
    `on_event` started/samples/finished/retry, and stops every worker it started before it returns or raises."""

    slots: int  # how many recordings it encodes at once

    def run(
        self,
        jobs: list[tuple[Recording, Path]],
        on_event: Callable[[str, dict], None],
        retries: int,
        results: dict,
        attempts: dict[str, int],
    ) -> None: ...


# -- the task -----------------------------------------------------------------------------------------------
class CountingSource(FrameSource):
    """A source that reports how many samples it has handed out (at most every REPORT_EVERY_S)."""

    def __init__(self, source: FrameSource, report: Callable[[int], None]):
        self._source, self._report, self.count = source, report, 0
        self.name, self.rate_hz, self.width, self.height = source.name, source.rate_hz, source.width, source.height
        self.paced, self.timeout_counts_from = source.paced, source.timeout_counts_from

    def frames(self, until=None):
        last = time.monotonic()
        for sample in self._source.frames(until):
            self.count += 1
            if time.monotonic() - last >= REPORT_EVERY_S:
                last = time.monotonic()
                self._report(self.count)
            yield sample
        self.ending = self._source.ending

    def describe(self) -> dict:
        return self._source.describe()

    def stats(self) -> dict:
        return self._source.stats()

    def expected_samples(self) -> int | None:
        return self._source.expected_samples()


def encode_recording(
    model,
    settings: EncodeSettings,
    recording: Recording,
    folder: str | Path,
    report: Callable[[str, dict], None] = lambda kind, facts: None,
) -> dict:
    """Encodes one recording into a stored run in `folder` (replacing what is there); the result as plain
    data: name, path, status ("complete", "error", "interrupted"), samples, seconds, error, pid. `report`
    hears ("started", {expected}) and ("samples", {samples}) on the way."""
    from ..frames.sources import open_source
    from .recording import record_series

    started = time.perf_counter()
    result = {
        "name": recording.name,
        "path": str(recording.path),
        "pid": os.getpid(),
        "encoder": model.encoder_record(),
    }
    try:
        with open_source(recording.path, settings.rate_hz, topic=recording.topic) as source:
            report("started", {"expected": source.expected_samples(), "pid": os.getpid()})
            counted = CountingSource(source, lambda n: report("samples", {"samples": n}))
            run = record_series(
                model, counted, settings.regions, settings.prompts, folder, settings.window, overwrite=True
            )
        result.update(status=run.status, samples=run.samples, error=run.error)
    except CookstateError as exc:  # cannot be opened or read at all: nothing encoded
        message = str(exc) if str(recording.path) in str(exc) else f"{recording.path}: {exc}"
        result.update(status="error", samples=0, error=message)
    result["seconds"] = round(time.perf_counter() - started, 3)
    report("samples", {"samples": result["samples"]})
    return result


def load_model(settings: EncodeSettings, folder: str | Path | None = None):
    from ..towers.framepath import Model

    return Model(
        folder or settings.model_dir,
        precision=settings.precision,
        threads=settings.threads,
        require_int8=settings.require_int8,
    )


def share_cores(threads: int | str) -> None:
    """In a worker: OpenCV's own thread pool (decoding, resizing) gets the worker's share of the cores too,
    so that N workers never run more threads than there are cores (its default is every core, per worker)."""
    import cv2

    cv2.setNumThreads(threads if isinstance(threads, int) else min(2, usable_cores()))


class Attempts:
    """Each recording's attempts (`counts`, by name), for both pools: one more each time it is sent to a worker.
    A worker that dies before it starts the recording it was sent (killed between two recordings, by the OOM
    killer say, which a Ray actor cannot be asked about before a call) costs that recording no attempt, once:
    a recording whose workers die at its every start still runs out of attempts."""

    def __init__(self, counts: dict[str, int]):
        self.counts = counts
        self._began: set[str] = set()  # sent, and its "started" came back since
        self._spared: set[str] = set()

    def sent(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1
        self._began.discard(name)

    def heard(self, kind: str, facts: dict) -> None:
        """A progress event from a worker."""
        if kind == "started":
            self._began.add(facts["name"])

    def worker_died(
        self,
        job: tuple[Recording, Path],
        why: str,
        retries: int,
        queue: list,
        results: dict,
        on_event: Callable[[str, dict], None],
    ) -> None:
        """The worker holding `job` died (`why`): the job goes back to the queue's front while it has attempts
        left (said as a "retry"), else its result is lost_result's."""
        recording, folder = job
        name = recording.name
        spared = name not in self._began and name not in self._spared
        if spared:
            self._spared.add(name)
            self.counts[name] -= 1
            why += " before it began it (no attempt counted)"
        if spared or self.counts[name] <= retries:
            on_event("retry", {"name": name, "error": why})
            queue.insert(0, job)
        else:
            results[name] = lost_result(recording, folder, why, self.counts[name])
            on_event("finished", results[name])


def lost_result(recording: Recording, folder: Path, why: str, attempts: int) -> dict:
    """The result of a recording whose worker was lost every time; its run.json, if the worker wrote one,
    says so instead of "running"."""
    error = f"{recording.path}: {why} on each of {attempts} attempts"
    mark_unfinished(folder, "error", error)
    return {
        "name": recording.name,
        "path": str(recording.path),
        "status": "error",
        "samples": 0,
        "seconds": 0.0,
        "error": error,
        "attempts": attempts,
    }


def mark_unfinished(folder: Path, status: str, error: str | None = None) -> RunRecord | None:
    """A run.json a lost worker left at "running" says how the run ended instead (the cache never reuses
    anything but "complete"; this says why to a reader); a run that ended keeps its ending. The record as
    it now is (None: no readable run there, or another process writes the folder now: its run.json is that
    writer's to end). Read and written under the folder's lock, as every writer of a stored run."""
    try:
        with hold_folder(folder, "the stored run", mkdir=False):
            record = RunRecord.read(folder)
            if record is not None and record.status == RUNNING:
                record = record.ended(status, error)
                record.write(folder)
            return record
    except CookstateError:
        return None


def expected_samples(to_encode: Sequence[tuple[Recording, Path]], settings: EncodeSettings) -> dict[str, int]:
    """Each recording's samples, from its container's frame count and rate (a bag's are not known ahead):
    the progress line's ETA from the start, not extrapolated from the first recordings (issue 29). A
    recording that cannot be opened here is left out; its encode says why."""
    from ..frames.sources import open_source

    counts: dict[str, int] = {}
    for recording, _ in to_encode:
        try:
            with open_source(recording.path, settings.rate_hz, topic=recording.topic) as source:
                count = source.expected_samples()
        except CookstateError:
            continue
        if count:
            counts[recording.name] = count
    return counts
