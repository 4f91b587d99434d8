"""Many recordings: encode each into a stored run, in parallel processes or on a Ray cluster.

The unit of work is "encode one recording into a stored run" (`encode_recording`): plain data in (an
`EncodeSettings`, a `Recording`, a folder), a small result dict out. Everything after it (rescore, select,
calibrate, detect on the stored series) is cheap and stays with the caller:

    settings = EncodeSettings("models/vit-b-32", "int8", 1, regions, ["vaporization:b"], rate_hz=10.0)
    summary = encode_corpus(pairs_in("corpus", recordings_in(["bags/"])), settings, workers=2)
    summary.failed                              # the recordings that could not be encoded, with why

A recording already stored under its folder with the same key (model, precision, regions, rate, topic and
content: runrecord.judge) is reused as it is, or rescored here where only the prompts changed.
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

from ..base.errors import CookstateError
from ..frames.identity import bag_folder_problem  # light: the series' readers need no OpenCV
from ..frames.sources import BAG_SUFFIXES, VIDEO_SUFFIXES, is_recording
from ..towers.ortsession import AUTO, usable_cores
from .embeddingfile import judge_folder
from .encodejob import (
    Attempts,
    EncodeSettings,
    Pool,
    Recording,
    encode_recording,
    expected_samples,
    load_model,
    mark_unfinished,
    share_cores,
)
from .runrecord import COMPLETE, ERROR, INTERRUPTED, RunRecord, Wanted, same_recording

CORPUS_RECORD = "corpus.json"  # CORPUS/corpus.json: every recording of the last encode, how it ended
DEFAULT_RETRIES = 2  # a recording whose worker dies is encoded at most 1 + DEFAULT_RETRIES times
STOP_WAIT_S = 10.0  # after Ctrl-C, how long a worker may take to mark its run interrupted before it is killed


# -- which recordings ---------------------------------------------------------------------------------------
def recordings_in(arguments: Sequence[str | Path], topic: str | None = None) -> list[Recording]:
    """The recordings SOURCES names: files, ROS 2 bag folders, folders of recordings (not descending into
    them further), and glob patterns; each named after its file or folder (stem), with a short hash of its
    path where two would share a name. Every one must exist. A recording is known by its resolved path (`..`
    and symbolic links followed), so one file named three ways is one recording."""
    paths: list[Path] = []
    for argument in map(str, arguments):
        matches = [Path(m) for m in sorted(glob.glob(argument))] if glob.has_magic(argument) else [Path(argument)]
        if not matches:
            raise CookstateError(f"{argument} matches no recording")
        for path in matches:
            if not path.exists():
                raise CookstateError(f"{path} does not exist")
            if path.is_dir() and not is_recording(path):
                problem = bag_folder_problem(path)
                if problem is not None:
                    raise CookstateError(problem)
                inside = sorted(p for p in path.iterdir() if is_recording(p))
                if not inside:
                    raise CookstateError(
                        f"{path} holds no recordings (files ending {', '.join(VIDEO_SUFFIXES + BAG_SUFFIXES)}, "
                        "or ROS 2 bag folders)"
                    )
                paths += inside
            else:
                paths.append(path)
    paths = list(dict.fromkeys(p.resolve() for p in paths))
    stems = [p.stem if p.is_file() else p.name for p in paths]
    names = [stem if stems.count(stem) == 1 else _hashed_name(stem, p) for stem, p in zip(stems, paths)]
    return [Recording(name, path, topic) for name, path in zip(names, paths)]


def _hashed_name(stem: str, path: Path) -> str:
    return f"{stem}-{hashlib.sha1(str(path).encode()).hexdigest()[:8]}"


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
    from ..base.signals import interrupt_on_termination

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
                if result["status"] == "interrupted":  # a stop: the driver sends no more work
                    return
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
        self.slots = workers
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
        self,
        jobs: list[tuple[Recording, Path]],
        on_event: Callable[[str, dict], None],
        retries: int,
        results: dict,
        attempts: dict[str, int],
    ) -> None:
        """Encodes every job into `results` {name: result} (filled as they finish, so a fault or Ctrl-C keeps
        the finished ones), counting each recording's `attempts`; on_event hears started/samples/finished/retry."""
        queue = list(jobs)
        tries = Attempts(attempts)
        try:
            for _ in range(min(self.workers, len(queue))):
                self._start()
            while len(results) < len(jobs):
                for worker in self._pool:
                    if worker.ready and worker.job is None and queue:
                        try:
                            worker.connection.send(queue[0])
                        except OSError:  # it died after its last recording: its sentinel ends it, the job waits
                            continue
                        worker.job = queue.pop(0)
                        tries.sent(worker.job[0].name)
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
                            tries.heard(kind, facts)
                            on_event(kind, facts)
                    elif worker in self._pool:  # the process ended
                        worker.process.join()
                        self._pool.remove(worker)
                        worker.connection.close()
                        if worker.job is not None:
                            why = f"worker process {worker.process.pid} died (exit {worker.process.exitcode})"
                            tries.worker_died(worker.job, why, retries, queue, results, on_event)
                        if queue and len(self._pool) < self.workers:
                            self._start()
        finally:
            self.close()

    def close(self) -> None:
        """Stops every worker: SIGINT to the busy ones (their run ends "interrupted"), then None to all (a
        busy one reads it when its run has ended, and leaves instead of waiting for work), SIGKILL to any that
        has not ended within STOP_WAIT_S. Nothing outlives this."""
        for worker in self._pool:
            try:
                if worker.job is not None and worker.process.pid is not None:
                    os.kill(worker.process.pid, signal.SIGINT)
                worker.connection.send(None)  # a busy one reads it once its run has ended: it leaves at once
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
    began: str = field(default_factory=lambda: datetime.now(timezone.utc).isoformat(timespec="seconds"))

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
        ran = {(e["precision"], e["reason"], e["cpu"]): None for r in self.recordings if (e := r.get("encoder"))}
        lines += [f"encoder: {precision} on {cpu}: {reason}" for precision, reason, cpu in ran]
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
    """Each recording with its stored run's folder in a corpus: CORPUS/NAME, or CORPUS/NAME-<hash of its
    path> where CORPUS/NAME holds another recording's run (d1/x.mp4 encoded before, now d2/x.mp4: another
    path and other content), so that a later encode never replaces an earlier recording's run."""
    pairs = []
    for recording in recordings:
        folder = Path(corpus) / recording.name
        try:
            stored = RunRecord.read(folder)
        except CookstateError:
            stored = None  # damaged: encoded again in place
        if not same_recording(stored, recording.path):
            recording = Recording(_hashed_name(recording.name, recording.path), recording.path, recording.topic)
            folder = Path(corpus) / recording.name
        pairs.append((recording, folder))
    return pairs


class CorpusInterrupted(KeyboardInterrupt):
    """Ctrl-C during encode_corpus: every worker is stopped, corpus.json written; `summary` says how far
    each recording got (a KeyboardInterrupt, so a caller that does not look still stops)."""

    def __init__(self, summary: "CorpusSummary"):
        super().__init__("interrupted")
        self.summary = summary


NOT_STARTED = "not started"  # corpus.json's verdict of a recording a stop came before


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
    rescored here where only the prompts changed (runrecord.judge), encoded (in this process, `workers`
    processes, or on the Ray cluster at `ray`) otherwise. `record`: where corpus.json goes (written under a
    lock, merged with what other encodes of the corpus listed, each entry as its folder says). `model`: a
    Model already loaded, used where the encoding is done in this process. `on_event(kind, facts)` hears
    what the progress line hears: started (expected samples, the worker's pid), samples, retry, finished.
    A KeyboardInterrupt stops every worker first, and is raised as CorpusInterrupted with the summary."""
    from ..towers.scoring import TextSide
    from .rescore import rescore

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

    encoder = _encoder_that_will_run(model, settings, ray)

    def wanted(recording: Recording) -> Wanted:
        return Wanted.of(text, settings.precision, recording.path, recording.topic, settings.regions,
                         settings.rate_hz, settings.prompts, settings.window, encoder)  # fmt: skip

    for recording, folder in pairs:
        verdict, why, embeddings = judge_folder(folder, wanted(recording))
        said = {"reuse": "reused", "rescore": "rescored", "encode": "encoding"}[verdict]
        log(f"{folder.name} ({recording.path}): {said}: {why}")
        entry: dict[str, Any] = {"name": recording.name, "path": str(recording.path), "folder": str(folder)}
        entry["verdict"] = {"reuse": "reused", "rescore": "rescored", "encode": "encoded"}[verdict]
        entries[recording.name] = entry
        if verdict == "encode":
            to_encode.append((recording, folder))
            continue
        if embeddings is not None:  # "rescore": checked and loaded by judge_folder
            rescore(embeddings, text, list(settings.prompts), folder, window=settings.window)
        stored = RunRecord.read(folder)
        entry.update(status=COMPLETE, samples=stored.samples if stored else 0, seconds=0.0, attempts=0, error=None)
        if stored is not None and stored.encoder is not None:  # what encoded it when it was stored
            entry["encoder"] = stored.encoder
    counts = expected_samples(to_encode, settings) if progress else {}
    board = Progress(len(to_encode), progress, on_event, expected=counts)
    results: dict[str, dict] = {}
    attempts: dict[str, int] = {}  # the pools count them here, so a stop can say how many were made
    interrupted, lost = False, None
    try:
        if ray and to_encode:
            from .raycluster import RayPool

            ray_pool = RayPool(ray, settings, workers)
            summary.workers = ray_pool.slots
            try:
                pool: Pool = ray_pool
                pool.run(to_encode, board.event, retries, results, attempts)
            finally:
                summary.facts = {"connect_s": round(ray_pool.connect_s, 3), "shutdown_s": round(ray_pool.shutdown_s, 3)}
        elif (workers or 1) > 1 and len(to_encode) > 1:
            summary.workers = workers or 1
            local = EncodeSettings(**{**settings.__dict__, "threads": worker_threads(settings.threads, workers or 1)})
            pool = LocalPool(local, min(workers or 1, len(to_encode)))
            pool.run(to_encode, board.event, retries, results, attempts)
        elif to_encode:
            loaded = model if model is not None else load_model(settings)
            for recording, folder in to_encode:
                report = lambda kind, facts, name=recording.name: board.event(kind, {"name": name, **facts})  # noqa: E731
                attempts[recording.name] = 1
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
            _record_ending(entries[recording.name], recording, folder, results, attempts, lost, wanted, summary)
        summary.recordings = [entries[n] for n in names]
        summary.seconds = time.perf_counter() - started
        if record is not None:
            write_corpus_record(record, summary)
    if interrupted:
        raise CorpusInterrupted(summary)
    return summary


def _encoder_that_will_run(model, settings: EncodeSettings, ray: str | None) -> dict | None:
    """What a stored run's encoder is compared with: the loaded Model's, or, where the driver loads none (encode,
    evaluate), the one its local workers will run on this CPU (int8 only where it holds here). None on Ray, whose
    actors may run on other CPUs: each says what it ran."""
    if model is not None:
        return model.encoder_record()
    if ray:
        return None
    from ..towers.framepath import encoder_that_runs

    return encoder_that_runs(settings.model_dir, settings.precision, settings.require_int8)


def _record_ending(
    entry: dict,
    recording: Recording,
    folder: Path,
    results: dict,
    attempts: dict,
    lost: str | None,
    wanted: Callable[[Recording], Wanted],
    summary: CorpusSummary,
) -> None:
    """A recording this encode was to encode, in corpus.json: as its worker said it ended, or as its folder says."""
    ended: dict | None = results.get(recording.name)
    if ended is None and judge_folder(folder, wanted(recording))[0] == "reuse":
        # stored whole before the stop, though the stop came before we heard (a worker's message on
        # its way, a Ray result written but not yet counted): it was to be encoded, so it is this run's
        stored = RunRecord.read(folder)
        ended = {"status": COMPLETE, "samples": stored.samples if stored else 0, "seconds": None,
                 "attempts": None}  # fmt: skip
    if ended is None:  # never finished: stopped by Ctrl-C, or lost with its workers
        status = INTERRUPTED if lost is None else ERROR
        tried = attempts.get(recording.name, 0)
        left = mark_unfinished(folder, status, lost) if tried else None
        # what its run.json says it holds, where that run is this encode's (Ray writes nothing partial)
        began = str(left.facts.get("started", "")) if left is not None else ""
        ours = left is not None and left.status != COMPLETE and began >= summary.began
        ended = {"status": status, "seconds": None, "attempts": tried, "error": lost,
                 "samples": left.samples if left is not None and ours else 0}  # fmt: skip
        if not tried:
            entry["verdict"] = NOT_STARTED
    entry.update({k: ended.get(k) for k in ("status", "samples", "seconds", "attempts", "error")})
    if ended.get("encoder") is not None:
        entry["encoder"] = ended["encoder"]
    if "overhead_s" in ended:
        entry["overhead_s"] = ended["overhead_s"]


def write_corpus_record(path: str | Path, summary: CorpusSummary) -> None:
    """corpus.json, under a lock shared by every encode of the corpus: this encode's recordings replace
    their entries, the others' stay, and each entry's status is what its folder's run.json says now (a run
    another driver completed is never listed as this one's error)."""
    import fcntl

    from ..base.files import read_json, write_json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.with_name(f".{path.name}.lock"), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # held for a read and a write: milliseconds
        mine = {r["name"] for r in summary.recordings}
        try:
            before = read_json(path, "corpus record") if path.exists() else {}
        except CookstateError:
            before = {}  # damaged: rewritten whole
        kept = [r for r in (before.get("recordings") or []) if isinstance(r, dict) and r.get("name") not in mine]
        recordings = [*kept, *(_as_folder_says(entry, summary.began) for entry in summary.recordings)]
        write_json(path, {**summary.to_json(), "recordings": recordings})
    finally:
        os.close(fd)


def _as_folder_says(entry: dict, since: str) -> dict:
    """An entry this encode did not complete whose folder holds a complete run of it finished since this
    encode began (another driver on the corpus encoded it meanwhile) is listed as the folder says."""
    try:
        stored = RunRecord.read(entry.get("folder", ""))
    except CookstateError:
        return entry
    if stored is not None and stored.status == COMPLETE and entry.get("status") != COMPLETE:
        finished = str(stored.facts.get("finished") or stored.facts.get("rescored") or "")
        if finished >= since and same_recording(stored, entry.get("path", "")):
            return {**entry, "status": COMPLETE, "samples": stored.samples, "error": None,
                    "note": "completed by another encode of this corpus"}  # fmt: skip
    return entry


def corpus_record(corpus: str | Path) -> Path:
    return Path(corpus) / CORPUS_RECORD
