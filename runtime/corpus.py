"""Many recordings: encode each into a stored run, in parallel processes or on a Ray cluster.

The unit of work is "encode one recording into a stored run" (`encode_recording`): plain data in (an
`EncodeSettings`, a `Recording`, a folder), a small result dict out. Everything after it (rescore, select,
calibrate, detect on the stored series) is cheap and stays with the caller:

    settings = EncodeSettings("models/vit-b-32", "int8", 1, regions, ["vaporization:b"], rate_hz=10.0)
    summary = encode_corpus(pairs_in("corpus", recordings_in(["bags/"])), settings, workers=2)
    summary.failed                              # the recordings that could not be encoded, with why

A recording already stored under its folder with the same key (model, precision, regions, rate, topic and
content: experiment.run_verdict) is reused as it is, or rescored here where only the prompts changed.
`workers=1` encodes in this process, as `run` does; `workers=N` in N processes started fresh (spawn), each
loading the model once; `ray="HOST:PORT"` on a Ray cluster (raycluster.py, imported only then). The three
write the same bytes (series.csv, embeddings.f32) for the same thread count.

Faults: a worker process that dies mid-recording (SIGKILL, out of memory, a lost node) costs that
recording an attempt; it is encoded again from the start, up to `retries` more times. A recording whose
encoding fails (a corrupt bag: a CookstateError) is not retried: it fails the same way each time. Either way
it is listed in the summary and in CORPUS/corpus.json with its error; the others finish. Ctrl-C stops every
worker; finished stored runs stay, partial ones say "interrupted" in their run.json (never "complete").
"""

from __future__ import annotations

import ctypes
import glob
import hashlib
import multiprocessing
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Callable, Sequence

from .errors import CookstateError
from .framesource import FrameSource
from .preprocess import Region
from .prompts import PromptPair
from .series import DEFAULT_WINDOW
from .seriesfile import read_run_meta, write_run_meta
from .session import AUTO, usable_cores
from .sources import DEFAULT_RATE_HZ

CORPUS_RECORD = "corpus.json"  # CORPUS/corpus.json: every recording of the last encode, how it ended
DEFAULT_RETRIES = 2  # a recording whose worker dies is encoded at most 1 + DEFAULT_RETRIES times
VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov", ".webm", ".m4v", ".mjpg", ".mjpeg", ".bag", ".mcap")
REPORT_EVERY_S = 0.25  # a worker reports its samples done at most this often
STOP_WAIT_S = 10.0  # after Ctrl-C, how long a worker may take to mark its run interrupted before it is killed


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

    @property
    def prompt_names(self) -> list[str]:
        return [p.name if isinstance(p, PromptPair) else p for p in self.prompts]


# -- which recordings ---------------------------------------------------------------------------------------
def _is_recording(path: Path) -> bool:
    from .bags import is_bag

    return is_bag(path) or (path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES)


def recordings_in(arguments: Sequence[str | Path], topic: str | None = None) -> list[Recording]:
    """The recordings SOURCES names: files, ROS 2 bag folders, folders of recordings (not descending into
    them further), and glob patterns; each named after its file or folder (stem), with a short hash of its
    path where two would share a name. Every one must exist."""
    paths: list[Path] = []
    for argument in map(str, arguments):
        matches = [Path(m) for m in sorted(glob.glob(argument))] if glob.has_magic(argument) else [Path(argument)]
        if not matches:
            raise CookstateError(f"{argument} matches no recording")
        for path in matches:
            if not path.exists():
                raise CookstateError(f"{path} does not exist")
            if path.is_dir() and not _is_recording(path):
                inside = sorted(p for p in path.iterdir() if _is_recording(p))
                if not inside:
                    raise CookstateError(f"{path} holds no recordings (videos, .bag, .mcap or ROS 2 bag folders)")
                paths += inside
            else:
                paths.append(path)
    paths = list(dict.fromkeys(p.absolute() for p in paths))
    stems = [p.stem if p.is_file() else p.name for p in paths]
    names = [
        stem if stems.count(stem) == 1 else f"{stem}-{hashlib.sha1(str(p).encode()).hexdigest()[:8]}"
        for stem, p in zip(stems, paths)
    ]
    return [Recording(name, path, topic) for name, path in zip(names, paths)]


# -- the task -----------------------------------------------------------------------------------------------
class _CountingSource(FrameSource):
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
    from .run import record_series
    from .sources import open_source

    started = time.perf_counter()
    result = {"name": recording.name, "path": str(recording.path), "pid": os.getpid()}
    try:
        with open_source(recording.path, settings.rate_hz, topic=recording.topic) as source:
            report("started", {"expected": source.expected_samples(), "pid": os.getpid()})
            counted = _CountingSource(source, lambda n: report("samples", {"samples": n}))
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
    from .model import Model

    return Model(folder or settings.model_dir, precision=settings.precision, threads=settings.threads)


def share_cores(threads: int | str) -> None:
    """In a worker: OpenCV's own thread pool (decoding, resizing) gets the worker's share of the cores too,
    so that N workers never run more threads than there are cores (its default is every core, per worker)."""
    import cv2

    cv2.setNumThreads(threads if isinstance(threads, int) else min(2, usable_cores()))


# -- local worker processes ---------------------------------------------------------------------------------
def _die_with_parent() -> None:
    """Linux: this process gets SIGKILL when the driver that started it dies, however it dies."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _worker_main(connection, settings: EncodeSettings) -> None:
    """A local worker: loads the model once, then encodes the recordings the driver sends until None."""
    from .signals import interrupt_on_termination

    _die_with_parent()
    try:
        with interrupt_on_termination():  # SIGINT/SIGTERM: the recording in hand ends "interrupted"
            share_cores(settings.threads)
            try:
                model = load_model(settings)
            except CookstateError as exc:
                connection.send(("fatal", str(exc)))
                return
            connection.send(("ready", {"pid": os.getpid(), "threads": model.threads}))
            while True:
                job = connection.recv()
                if job is None:
                    return
                recording, folder = job
                report = lambda kind, facts: connection.send((kind, {"name": recording.name, **facts}))  # noqa: E731
                try:
                    result = encode_recording(model, settings, recording, folder, report)
                except Exception as exc:  # a fault of ours, not of the process: reported, not retried
                    result = {
                        "name": recording.name,
                        "path": str(recording.path),
                        "status": "error",
                        "samples": 0,
                        "seconds": 0.0,
                        "error": f"{recording.path}: {type(exc).__name__}: {exc}",
                    }
                connection.send(("finished", result))
    except (KeyboardInterrupt, EOFError, BrokenPipeError):  # stopped, or the driver is gone
        pass


@dataclass
class _Worker:
    process: multiprocessing.process.BaseProcess
    connection: Any  # the driver's end of its Pipe
    job: tuple | None = None
    ready: bool = False


def worker_threads(threads: int | str, workers: int) -> int | str:
    """The onnxruntime threads per worker: a number as given; "auto" shares the cores, so that workers x
    threads never exceeds them (1 thread each where fewer than 2 cores per worker are usable)."""
    if threads != AUTO or workers <= 1:
        return threads
    return AUTO if usable_cores() // workers >= 2 else 1


class LocalPool:
    """N worker processes (spawn: a fresh interpreter, no state inherited from the driver), each loading
    the model once. Not concurrent.futures: a worker that dies there breaks the whole pool and fails every
    task in flight, so the recording whose worker was killed could not be told from its neighbours."""

    def __init__(self, settings: EncodeSettings, workers: int):
        self.settings, self.workers = settings, workers
        self._context = multiprocessing.get_context("spawn")
        self._pool: list[_Worker] = []

    def _start(self) -> _Worker:
        driver_end, worker_end = self._context.Pipe()
        process = self._context.Process(target=_worker_main, args=(worker_end, self.settings), daemon=True)
        process.start()
        worker_end.close()
        worker = _Worker(process, driver_end)
        self._pool.append(worker)
        return worker

    def run(
        self, jobs: list[tuple[Recording, Path]], on_event: Callable[[str, dict], None], retries: int, results: dict
    ) -> None:
        """Encodes every job into `results` {name: result} (filled as they finish, so a fault or Ctrl-C keeps
        the finished ones); on_event hears started/samples/finished/retry."""
        queue = list(jobs)
        attempts: dict[str, int] = {}
        try:
            for _ in range(min(self.workers, len(queue))):
                self._start()
            while len(results) < len(jobs):
                for worker in self._pool:
                    if worker.ready and worker.job is None and queue:
                        worker.job = queue.pop(0)
                        attempts[worker.job[0].name] = attempts.get(worker.job[0].name, 0) + 1
                        worker.connection.send(worker.job)
                waiting: dict[Any, _Worker] = {w.connection: w for w in self._pool} | {
                    w.process.sentinel: w for w in self._pool
                }
                for ready in wait(list(waiting)):
                    worker = waiting[ready]
                    if not isinstance(ready, int):  # a message (a process sentinel is an int)
                        kind: str
                        facts: dict
                        try:
                            kind, facts = worker.connection.recv()  # the worker's messages: (str, dict)
                        except (EOFError, OSError):
                            continue  # it died: its sentinel says so
                        if kind == "ready":
                            worker.ready = True
                        elif kind == "fatal":
                            raise CookstateError(f"a worker cannot load the model: {facts}")
                        elif kind == "finished":
                            facts["attempts"] = attempts[facts["name"]]
                            results[facts["name"]] = facts
                            worker.job = None
                            on_event("finished", facts)
                        else:
                            on_event(kind, facts)
                    elif worker in self._pool:  # the process ended
                        worker.process.join()
                        self._pool.remove(worker)
                        worker.connection.close()
                        if worker.job is not None:
                            recording, folder = worker.job
                            why = f"worker process {worker.process.pid} died (exit {worker.process.exitcode})"
                            if attempts[recording.name] <= retries:
                                on_event("retry", {"name": recording.name, "error": why})
                                queue.insert(0, worker.job)
                            else:
                                failed = lost_result(recording, folder, why, attempts[recording.name])
                                results[recording.name] = failed
                                on_event("finished", failed)
                        if queue and len(self._pool) < self.workers:
                            self._start()
        finally:
            self.close()

    def close(self) -> None:
        """Stops every worker: None to the idle ones, SIGINT to the busy ones (their run ends "interrupted"),
        SIGKILL to any that has not ended within STOP_WAIT_S. Nothing outlives this."""
        for worker in self._pool:
            try:
                if worker.job is None:
                    worker.connection.send(None)
                elif worker.process.pid is not None:
                    os.kill(worker.process.pid, signal.SIGINT)
            except (OSError, ValueError):
                pass
        deadline = time.monotonic() + STOP_WAIT_S
        for worker in self._pool:
            worker.process.join(max(0.0, deadline - time.monotonic()))
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()
            worker.connection.close()
        self._pool.clear()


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


def mark_unfinished(folder: Path, status: str, error: str | None = None) -> None:
    """A run.json a lost worker left at "running" says how the run ended instead (the cache never reuses
    anything but "complete"; this says why to a reader)."""
    try:
        meta = read_run_meta(Path(folder) / "series.csv")
    except CookstateError:
        return
    if meta.get("status") == "running":
        meta.update(status=status, error=error)
        write_run_meta(folder, meta)


# -- the driver ---------------------------------------------------------------------------------------------
class Progress:
    """One status line on a terminal: recordings and samples done, samples/s, ETA. Silent elsewhere.

    The ETA is the samples left over the rate since the first recording started: `expected` gives the
    recordings' sample counts known from their frame counts before any is encoded (a recording without one
    counts as the mean of those known), and the model loads before the first start are not in the rate."""

    def __init__(
        self,
        total: int,
        enabled: bool,
        also: Callable[[str, dict], None] | None = None,
        stream=sys.stderr,
        expected: dict[str, int] | None = None,
    ):
        self.total, self.enabled, self.also, self.stream = total, enabled, also, stream
        self.started: float | None = None  # the first recording's start
        self.done = 0
        self.samples: dict[str, int] = {}
        self.expected: dict[str, int] = dict(expected or {})
        self._drawn = 0.0

    def event(self, kind: str, facts: dict) -> None:
        if self.also is not None:
            self.also(kind, facts)
        name = facts.get("name", "")
        if kind == "started":
            self.started = time.monotonic() if self.started is None else self.started
            if facts.get("expected"):
                self.expected[name] = facts["expected"]
        elif kind == "samples":
            self.samples[name] = facts["samples"]
        elif kind == "retry":
            self.samples[name] = 0
            self.line(f"{name}: {facts['error']}; encoding it again", force=True)
        elif kind == "finished":
            self.done += 1
            self.samples[name] = facts.get("samples", 0)
            self.expected[name] = facts.get("samples", 0)
        self.draw()

    def eta_s(self, now: float) -> float | None:
        """Seconds left at the rate so far, or None before there is a rate or a known count."""
        samples = sum(self.samples.values())
        known = list(self.expected.values())
        if self.started is None or samples <= 0 or not known:
            return None
        rate = samples / max(now - self.started, 1e-9)
        total = sum(known) + (self.total - len(known)) * sum(known) / len(known)
        return max(0.0, total - samples) / rate

    def line(self, text: str, force: bool = False) -> None:
        if self.enabled or force:
            self.stream.write(("\r\033[K" if self.enabled else "") + text + "\n")
            self.stream.flush()

    def draw(self) -> None:
        now = time.monotonic()
        if not self.enabled or now - self._drawn < 0.2:
            return
        self._drawn = now
        samples = sum(self.samples.values())
        rate = samples / max(now - self.started, 1e-9) if self.started is not None else 0.0
        eta = self.eta_s(now)
        filled = int(30 * self.done / max(self.total, 1))
        self.stream.write(
            f"\r\033[K[{'#' * filled}{'.' * (30 - filled)}] {self.done}/{self.total} recordings, "
            f"{samples} samples, {rate:.1f} samples/s, ETA {'?' if eta is None else f'{eta:.0f} s'}"
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\r\033[K")
            self.stream.flush()


@dataclass
class CorpusSummary:
    """How an encode went: one entry per recording (name, path, folder, status, samples, seconds,
    attempts, error, verdict: reused / rescored / encoded). seconds and attempts are None for a run stored
    whole whose result the driver had not heard when it was stopped."""

    recordings: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    backend: str = "local"
    workers: int = 1
    facts: dict = field(default_factory=dict)  # Ray: seconds to connect (and ship the model), to leave

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.recordings if r["status"] != "complete"]

    @property
    def samples(self) -> int:
        return sum(r.get("samples") or 0 for r in self.recordings if r["verdict"] == "encoded")

    def table(self) -> str:
        reused = sum(r["verdict"] in ("reused", "rescored") for r in self.recordings)
        header = ("recordings", "samples", "seconds", "samples/s", "failures", "reused")
        rate = self.samples / self.seconds if self.seconds > 0 else 0.0
        row = (len(self.recordings), self.samples, f"{self.seconds:.1f}", f"{rate:.1f}", len(self.failed), reused)
        widths = [max(len(str(h)), len(str(c))) for h, c in zip(header, row)]
        lines = ["  ".join(str(c).ljust(w) for c, w in zip(cells, widths)) for cells in (header, row)]
        lines += [f"failed: {r['name']} ({r['path']}): {r['status']}: {r.get('error')}" for r in self.failed]
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {
            "backend": self.backend,
            "workers": self.workers,
            "seconds": round(self.seconds, 3),
            **self.facts,
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "recordings": self.recordings,
        }


def pairs_in(corpus: str | Path, recordings: Sequence[Recording]) -> list[tuple[Recording, Path]]:
    """Each recording with its stored run's folder in a corpus: CORPUS/NAME."""
    return [(r, Path(corpus) / r.name) for r in recordings]


def encode_corpus(
    pairs: Sequence[tuple[Recording, Path]],
    settings: EncodeSettings,
    workers: int | None = None,
    ray: str | None = None,
    retries: int = DEFAULT_RETRIES,
    progress: bool = False,
    log: Callable[[str], None] = lambda message: None,
    record: Path | None = None,
    model=None,
    on_event: Callable[[str, dict], None] | None = None,
) -> CorpusSummary:
    """Brings every (recording, folder) to a complete stored run of `settings`: reused where it is one,
        rescored here where only the prompts changed, encoded (in this process, `workers` processes, or on the
        Ray cluster at `ray`) otherwise. `record`: where corpus.json goes. `model`: a Model already loaded,
        used where the encoding is done in this process. `on_event(kind, facts)` hears what the progress line
    hears: started (expected samples, the worker's pid), samples, retry, finished. A KeyboardInterrupt stops
    every worker first."""
    from .experiment import run_verdict
    from .rescore import rescore
    from .storedrun import Embeddings
    from .textside import TextSide

    started = time.perf_counter()
    text = model.text if model is not None else TextSide.open(settings.model_dir, settings.threads)
    names = [r.name for r, _ in pairs]
    if len(set(names)) != len(names):
        raise CookstateError(
            f"two recordings share a stored run's name: {sorted(n for n in names if names.count(n) > 1)}"
        )
    summary = CorpusSummary(backend="ray" if ray else "local")
    entries: dict[str, dict[str, Any]] = {}
    to_encode: list[tuple[Recording, Path]] = []

    def verdict_on(recording: Recording, folder: Path) -> tuple[str, str]:
        return run_verdict(
            folder, text.model_id, settings.precision, recording.path, recording.topic,
            settings.regions, settings.rate_hz, settings.prompt_names, settings.window,
        )  # fmt: skip

    for recording, folder in pairs:
        verdict, why = verdict_on(recording, folder)
        said = {"reuse": "reused", "rescore": "rescored", "encode": "encoding"}[verdict]
        log(f"{folder.name} ({recording.path}): {said}: {why}")
        entry: dict[str, Any] = {"name": recording.name, "path": str(recording.path), "folder": str(folder)}
        entry["verdict"] = {"reuse": "reused", "rescore": "rescored", "encode": "encoded"}[verdict]
        entries[recording.name] = entry
        if verdict == "encode":
            to_encode.append((recording, folder))
            continue
        if verdict == "rescore":
            rescore(Embeddings.load(folder), text, list(settings.prompts), folder, window=settings.window)
        meta = read_run_meta(folder / "series.csv")
        entry.update(status="complete", samples=meta.get("samples", 0), seconds=0.0, attempts=0, error=None)
    counts = expected_samples(to_encode, settings) if progress else {}
    board = Progress(len(to_encode), progress, on_event, expected=counts)
    results: dict[str, dict] = {}
    interrupted, lost = False, None
    try:
        if ray and to_encode:
            from .raycluster import RayPool

            pool = RayPool(ray, settings, workers)
            summary.workers = pool.slots
            try:
                pool.run(to_encode, board.event, retries, results)
            finally:
                summary.facts = {"connect_s": round(pool.connect_s, 3), "shutdown_s": round(pool.shutdown_s, 3)}
        elif (workers or 1) > 1 and len(to_encode) > 1:
            summary.workers = workers or 1
            local = EncodeSettings(**{**settings.__dict__, "threads": worker_threads(settings.threads, workers or 1)})
            LocalPool(local, min(workers or 1, len(to_encode))).run(to_encode, board.event, retries, results)
        elif to_encode:
            loaded = model if model is not None else load_model(settings)
            for recording, folder in to_encode:
                report = lambda kind, facts, name=recording.name: board.event(kind, {"name": name, **facts})  # noqa: E731
                result = encode_recording(loaded, settings, recording, folder, report)
                result["attempts"] = 1
                results[recording.name] = result
                board.event("finished", result)
                if result["status"] == "interrupted":
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        interrupted = True
    except CookstateError as exc:  # the workers or the cluster were lost: what finished is stored
        lost = str(exc)
        raise
    finally:
        board.close()
        for recording, folder in to_encode:
            entry = entries[recording.name]
            ended: dict | None = results.get(recording.name)
            if ended is None and verdict_on(recording, folder)[0] == "reuse":
                # stored whole before the stop, though the stop came before we heard (a worker's message on
                # its way, a Ray result written but not yet counted): it was to be encoded, so it is this run's
                meta = read_run_meta(folder / "series.csv")
                ended = {"status": "complete", "samples": meta.get("samples", 0), "seconds": None, "attempts": None}
            if ended is None:  # never finished: stopped by Ctrl-C, or lost with its workers
                mark_unfinished(folder, "interrupted" if lost is None else "error", lost)
                status = "interrupted" if lost is None else "error"
                ended = {"status": status, "samples": 0, "seconds": 0.0, "attempts": 0, "error": lost}
            entry.update({k: ended.get(k) for k in ("status", "samples", "seconds", "attempts", "error")})
            if "overhead_s" in ended:
                entry["overhead_s"] = ended["overhead_s"]
        summary.recordings = [entries[n] for n in names]
        summary.seconds = time.perf_counter() - started
        if record is not None:
            from .files import write_json

            Path(record).parent.mkdir(parents=True, exist_ok=True)
            write_json(record, summary.to_json())
    if interrupted:
        raise KeyboardInterrupt
    return summary


def expected_samples(to_encode: Sequence[tuple[Recording, Path]], settings: EncodeSettings) -> dict[str, int]:
    """Each recording's samples, from its container's frame count and rate (a bag's are not known ahead):
    the progress line's ETA from the start, not extrapolated from the first recordings (issue 29). A
    recording that cannot be opened here is left out; its encode says why."""
    from .sources import open_source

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


def corpus_record(corpus: str | Path) -> Path:
    return Path(corpus) / CORPUS_RECORD
