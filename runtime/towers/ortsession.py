"""The one place that builds onnxruntime sessions and decides their thread count, for a small robot PC.

A thread count is a whole number ≥ 1 or "auto" (the default). `EncoderSession` measures "auto" at start-up;
sessions that are not measured (the text tower, run once per new sentence) take `UNMEASURED_AUTO_THREADS`.

Unpaced (a file or bag, as fast as it goes), "auto" keeps the fewest threads within WITHIN_FASTEST of the
fastest at start-up, and measures again (stalling the run for 0.3-2 s) when encodes slow down.

Paced (a live camera, the ROS node: `pace`), "auto" starts with the fewest threads whose start-up timings
look able to hold the pace, then `PacedJudge` decides on the real samples (`sample_took`): it moves up only
when samples run late, tries fewer threads while the pace is held, and times the other count one encode at a
time in the idle part of a tick, with a session built beside the stream: nothing stalls the frame path.
"""

from __future__ import annotations

import ctypes
import os
import statistics
import sys
import threading
import time
from collections import deque
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import onnxruntime as ort

from ..base.errors import CookstateError
from ..base.limits import AUTO, DEFAULT_THREADS, MAX_THREADS  # noqa: F401 (AUTO, DEFAULT_THREADS: also read here)
from .threadjudge import (
    RETUNE_COOLDOWN_S,
    Pace,
    PacedJudge,
    ThreadSwitch,
    Timing,
    paced_words,
    per_sample_ms,
    pick_threads,
    threads_word,
)

AUTO_CANDIDATES = (1, 2)
UNMEASURED_AUTO_THREADS = 2
TIMED_RUNS = 3  # per candidate at start-up, after one warm-up run (the first run of a session allocates)
# Unpaced: encodes this much slower (median of the last ones over the first ones after a tune, per crop)
# make a re-measurement due, at most every RETUNE_COOLDOWN_S
SLOWDOWN_TO_RETUNE = 1.5


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters


@contextmanager
def _load_buffers_returned_to_the_os():
    """glibc keeps the big temporary buffers of model loading in the heap, so peak RSS lands at random
    between 267 and 320 MB for the int8 ViT-B-32 (measured here). Serving allocations of 128 KiB and more
    with mmap while the session is built returns them on free (228 MB, no slower per frame); afterwards
    the thresholds go to glibc's own upper bounds. Elsewhere than glibc this does nothing."""
    try:
        libc = ctypes.CDLL("libc.so.6") if sys.platform.startswith("linux") else None
        mallopt = libc.mallopt if libc is not None else None
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is not None:
        mallopt(_M_MMAP_THRESHOLD, 128 * 1024)
    try:
        yield
    finally:
        if mallopt is not None:
            mallopt(_M_MMAP_THRESHOLD, 32 * 1024 * 1024)
            mallopt(_M_TRIM_THRESHOLD, 128 * 1024 * 1024)


def check_threads(threads) -> int | str:
    """A thread count as cookstate takes it: a whole number ≥ 1 or "auto"."""
    if threads == AUTO or (isinstance(threads, int) and not isinstance(threads, bool) and 1 <= threads <= MAX_THREADS):
        return threads
    raise CookstateError(f"--threads must be a whole number from 1 to {MAX_THREADS} or 'auto', got {threads!r}")


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def unmeasured_threads(threads: int | str) -> int:
    """The count a session that is not measured runs at: "auto" is UNMEASURED_AUTO_THREADS where that many
    cores are usable."""
    threads = check_threads(threads)
    return min(UNMEASURED_AUTO_THREADS, usable_cores()) if threads == AUTO else int(threads)


def make_session(path: str | Path, threads: int | str = DEFAULT_THREADS) -> ort.InferenceSession:
    """A session at a fixed thread count (unmeasured_threads: "auto" here is a one-off session's count)."""
    threads = unmeasured_threads(threads)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Spin between the operators of one run (measured here: int8, two crops, 35 -> 27 ms), but stop the
    # moment the run returns, so at 10 Hz the idle pool takes no CPU from planning and control (CPU per
    # frame stayed at ~52 ms; spinning without the stop costs ~76 ms). While another process keeps a core
    # busy, the spinning worker takes CPU from it during each run (int8, batch 2: ~35 CPU-ms per encode with
    # 1 thread, 50-65 with 2 spinning, and slower); "auto" then measures 1 thread faster, and 1 thread has no
    # worker to spin. Spinning off was no better than 1 thread under load and 35 % slower idle (22 -> 30 ms).
    options.add_session_config_entry("session.intra_op.allow_spinning", "1")
    options.add_session_config_entry("session.force_spinning_stop", "1")
    options.log_severity_level = 3
    try:
        with _load_buffers_returned_to_the_os():
            return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for corrupt files
        raise CookstateError(f"onnxruntime cannot load {path}: {exc}") from None


def _say_on_stderr(line: str) -> None:
    print(f"cookstate: {line}", file=sys.stderr, flush=True)


class EncoderSession:
    """An image encoder's session at a fixed thread count, or at the count "auto" measures and judges.

    "auto" times a few encodes at 1 and at 2 threads at start-up, in turns, and keeps pick_threads' choice;
    both sessions stay alive until the first `pace` or encode, so the pace picks between them without a build.
    Unpaced, it measures again (`retune`, blocking) when encodes slow down SLOWDOWN_TO_RETUNE times per crop,
    at most every RETUNE_COOLDOWN_S. Paced, a PacedJudge decides on the samples the loop reports
    (`sample_took`), and a trial's session is built in a thread of its own beside the stream and dropped when
    the trial ends (two sessions alive only while a trial runs). A fixed count is never measured.
    """

    session: ort.InferenceSession  # made in __init__: at the fixed count, or at the count "auto" keeps

    def __init__(
        self,
        path: str | Path,
        threads: int | str,
        probe: np.ndarray,
        clock: Callable[[], float] = time.monotonic,
        build: Callable[[Path, int], ort.InferenceSession] = make_session,
    ):
        self.path = Path(path)
        self.setting = check_threads(threads)
        self.auto = self.setting == AUTO
        self.timings: tuple[Timing, ...] = ()  # of the last tune
        self.tune_s = 0.0  # wall seconds spent measuring at start-up and in unpaced re-measurements
        self.retunes = 0
        self.trial_encodes = 0  # encodes by a paced trial's session (a sample's own, or one in a tick's idle time)
        self.switches: list[ThreadSwitch] = []  # paced switches since the last pace() (a run's start)
        self._clock = clock
        self._build = build
        self._recent: deque[float] = deque(maxlen=10)
        self._baseline: float | None = None
        self._last_batch = probe
        self._tuned_at = -float("inf")
        self._pace: Pace | None = None
        self._judge: PacedJudge | None = None
        self._spare: dict[int, ort.InferenceSession] = {}  # start-up's other candidates, until the first pace
        self._trial_session: ort.InferenceSession | None = None
        self._trial_generation = 0  # a trial's build that finishes after its trial ended is dropped
        self._reason = ""
        # pace() comes from a control thread (the node's ~reload), samples from the frame thread and trial
        # builds from their own: each holds this only for bookkeeping, never through a build or an encode
        # (retune aside: it blocks by design, for unpaced runs and callers that ask for it)
        self._switching = threading.RLock()
        self.threads = 0  # none yet: the first _tune has no session to keep
        if isinstance(self.setting, int):
            self.threads = self.setting
            self.session = make_session(self.path, self.threads)
            self._reason = f"fixed at {self.threads} (not measured)"
        else:
            self._tune(probe)
        self.input_name = self.session.get_inputs()[0].name

    @property
    def reason(self) -> str:
        """Why the count in use is what it is (run.json's threads_reason)."""
        judge = self._judge
        return judge.reason if judge is not None else self._reason

    def run(self, batch: np.ndarray) -> np.ndarray:
        with self._switching:
            judge = self._judge
            session, threads = self.session, self.threads
            trial = judge.trial if judge is not None else None
            if judge is not None and trial is not None and judge.own_encode_next and self._trial_session is not None:
                session, threads = self._trial_session, trial.threads  # the same results at any count
                judge.own_encode_next = False
                self.trial_encodes += 1
        started = time.perf_counter()
        (outputs,) = session.run(None, {self.input_name: batch})
        if self.auto:
            self._last_batch = batch
            # per crop: a ~reload that adds regions makes each encode longer, not the machine slower
            seconds_per_crop = (time.perf_counter() - started) / max(1, len(batch))
            if self._spare and self._pace is None:
                self._spare = {}  # scored without a pace: the start-up pick stands
            if judge is not None:
                with self._switching:
                    judge.encoded(threads, seconds_per_crop)
            else:
                self._watch(seconds_per_crop)
        return outputs

    def retune(self) -> int:
        """Measures the candidates again on the last batch encoded and keeps the choice (blocking: 0.3-2 s);
        paced, the samples that follow judge it. The count in use."""
        if self.auto:
            with self._switching:
                self.retunes += 1
                self._end_trial()
                self._tune(self._last_batch)
                if self._pace is not None:
                    self._judge_from(self._pace, "re-measured")
        return self.threads

    def pace(self, pace: Pace | None) -> int:
        """Samples now come at this pace (None: unpaced). With "auto": unpaced, pick_threads' count from the
        last timings (building its session where none is alive); paced for the first time, the count it
        starts with (a session start-up kept, or a build); paced again (a ~reload), the same count, judged
        afresh on the samples that follow: a running stream never waits for a build here. The count in use."""
        with self._switching:
            self._pace = pace
            if not self.auto:
                return self.threads
            self._end_trial()
            self.switches = []  # a run's run.json holds its own
            judge = self._judge
            if pace is not None and judge is not None:
                judge.repace(pace, self._clock())
                judge.switches = self.switches
                self._spare = {}
                return self.threads
            self._judge = None
            chosen = pick_threads(self.timings, pace) if self.timings else self.threads
            session = self.session if chosen == self.threads else self._spare.get(chosen)
            self._spare = {}
        if session is None:  # no lock held through the build
            session = self._build(self.path, chosen)
            session.run(None, {self.input_name: self._last_batch})  # a session's first run allocates
        with self._switching:
            if session is not self.session:
                self.session, self.threads = session, chosen
                self._recent.clear()
                self._baseline = None
            if pace is None:
                self._reason = self._unpaced_reason()
            else:
                self._judge_from(pace, "started with the fewest threads whose start-up timings look able to hold it")
            return self.threads

    def _judge_from(self, pace: Pace, how: str) -> None:
        timed = f" ({per_sample_ms(self.timings, pace.crops)} ms per sample; budget {pace.budget_ms():.0f} ms)"
        candidates = [n for n in AUTO_CANDIDATES if n <= usable_cores()] or [1]
        reason = f"{paced_words(pace)}: {how}" + (timed if self.timings else "")
        self._judge = PacedJudge(pace, self.threads, candidates, self._clock(), reason)
        self._judge.switches = self.switches  # the judge appends, the run reads

    def _unpaced_reason(self) -> str:
        if not self.timings:
            return "one usable core"
        timed = ", ".join(f"{t.threads} {threads_word(t.threads)} {t.wall_ms / t.crops:.1f}" for t in self.timings)
        return f"unpaced: the fewest threads within 10 % of the fastest as measured ({timed} ms per crop)"

    def sample_took(self, seconds: float, say: Callable[[str], None] | None = None) -> ThreadSwitch | None:
        """A paced loop's report after each sample: its work took `seconds`. With "auto", the judge's next
        step: at most one trial encode of the other count (in what is left of the tick), the start of a
        trial's build (in its own thread), or a switch (said through `say`, default stderr). The switch made."""
        with self._switching:
            judge = self._judge
            if judge is None:
                return None
            step = judge.sampled(seconds, self._clock(), ready=self._trial_session is not None)
            if step.build is not None:
                self._build_beside(step.build)
            if step.drop:
                self._end_trial()
            if step.switch is not None:  # decided on encodes of the trial's session: it is built
                assert self._trial_session is not None
                self.session, self.threads = self._trial_session, step.switch.after
                self._end_trial()  # the session that was in use goes with it
            trial = judge.trial
            session = self._trial_session if step.trial_encode and trial is not None else None
        if step.switch is not None:
            (say or _say_on_stderr)(str(step.switch))
            return step.switch
        if session is not None and trial is not None:
            self.trial_encodes += 1
            started = time.perf_counter()
            session.run(None, {self.input_name: self._last_batch})
            with self._switching:
                judge.encoded(trial.threads, (time.perf_counter() - started) / max(1, len(self._last_batch)))
        return None

    def _build_beside(self, threads: int) -> None:
        """Builds a session for a trial in a thread of its own (0.3 s int8, 1 s fp32 for ViT-B-32), so the
        frame path goes on with the session in use."""
        self._trial_generation += 1
        generation = self._trial_generation
        batch = self._last_batch.copy()  # the preprocessor refills its buffer for the next sample

        def build() -> None:
            try:
                session = self._build(self.path, threads)
                session.run(None, {self.input_name: batch})  # a session's first run allocates: not timed
            except Exception:  # CookstateError, or onnxruntime's own (out of memory): never the frame path's
                return  # the trial times out (TRIAL_PATIENCE_S) and keeps the count in use
            with self._switching:
                if generation == self._trial_generation:
                    self._trial_session = session

        threading.Thread(target=build, name=f"cookstate-threads-{threads}", daemon=True).start()

    def _end_trial(self) -> None:
        self._trial_generation += 1
        self._trial_session = None
        if self._judge is not None:
            self._judge.trial, self._judge.own_encode_next = None, False

    def _watch(self, wall_s: float) -> None:
        """Unpaced: one encode's wall seconds per crop, against the baseline of the first ones after a tune."""
        self._recent.append(wall_s)
        if self._baseline is None:
            if len(self._recent) == 5:
                self._baseline = statistics.median(self._recent)
        elif len(self._recent) == self._recent.maxlen:
            if statistics.median(self._recent) > SLOWDOWN_TO_RETUNE * self._baseline:
                if self._clock() - self._tuned_at >= RETUNE_COOLDOWN_S:
                    self.retune()

    def _tune(self, batch: np.ndarray) -> None:
        started = time.perf_counter()
        candidates = [n for n in AUTO_CANDIDATES if n <= usable_cores()] or [1]
        # Every candidate alive while they are timed (memory peaks at two sessions for about a second):
        # rebuilding the winner afterwards would add a build (0.3 s int8, 1 s fp32) to start-up.
        sessions = {self.threads: self.session} if self.threads else {}
        for threads in candidates:
            if threads not in sessions:
                sessions[threads] = self._build(self.path, threads)
        timings = _time_encodes(sessions, batch) if len(candidates) > 1 else []
        self.threads = pick_threads(timings, self._pace) if timings else candidates[0]
        self.session, self.timings = sessions.pop(self.threads), tuple(timings)
        # the others stay until the first pace or encode: a paced source may start with one of them
        self._spare = sessions if self._judge is None and self.retunes == 0 else {}
        self.tune_s += time.perf_counter() - started
        self._tuned_at = self._clock()
        self._reason = self._unpaced_reason()
        self._recent.clear()
        self._baseline = None


def _time_encodes(sessions: dict[int, ort.InferenceSession], batch: np.ndarray) -> list[Timing]:
    """Median wall and process CPU per encode of each session, timed in turns so drift hits all alike."""
    feeds = {n: {session.get_inputs()[0].name: batch} for n, session in sessions.items()}
    crops = int(batch.shape[0])
    for n, session in sessions.items():
        session.run(None, feeds[n])  # warm-up: a session's first run allocates
    walls: dict[int, list[float]] = {n: [] for n in sessions}
    cpus: dict[int, list[float]] = {n: [] for n in sessions}
    for _ in range(TIMED_RUNS):
        for n, session in sessions.items():
            cpu, wall = time.process_time(), time.perf_counter()
            session.run(None, feeds[n])
            walls[n].append(time.perf_counter() - wall)
            cpus[n].append(time.process_time() - cpu)
    return [
        Timing(n, round(statistics.median(walls[n]) * 1e3, 2), round(statistics.median(cpus[n]) * 1e3, 2), crops)
        for n in sorted(sessions)
    ]
