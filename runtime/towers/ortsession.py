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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import onnxruntime as ort

from ..base.errors import CookstateError
from ..base.limits import AUTO, DEFAULT_THREADS, MAX_THREADS  # noqa: F401 (AUTO, DEFAULT_THREADS: also read here)

AUTO_CANDIDATES = (1, 2)
UNMEASURED_AUTO_THREADS = 2
# The fewest threads whose encode is within this factor of the fastest: a second thread costs 20-55 % more
# CPU (per encode and per sample, measured here), so it must buy more than 10 % of speed (the bound).
WITHIN_FASTEST = 1.10
TIMED_RUNS = 3  # per candidate at start-up, after one warm-up run (the first run of a session allocates)
# Unpaced: encodes this much slower (median of the last ones over the first ones after a tune, per crop)
# make a re-measurement due, at most every RETUNE_COOLDOWN_S
SLOWDOWN_TO_RETUNE = 1.5
RETUNE_COOLDOWN_S = 30.0  # also the least time between two paced trials of more threads, at first
MAX_MORE_COOLDOWN_S = 600.0  # each trial of more threads that fails (or is undone) doubles that, up to this
# Paced: a count holds the pace when a sample's work takes at most this share of a tick; the rest absorbs
# jitter. At start-up a camera and its grabber compete for the cores, so its timings only pick where to
# start (half a tick, the old bound, made 2 threads look needed where 1 kept every sample: issue 22).
HOLD_SHARE = 0.8
JUDGE_SAMPLES = 30  # the first samples at a count (3 s at 10 Hz) judge it: did it hold the pace?
LATE_SAMPLES_TO_RETUNE = 3  # samples longer than a tick that make a count's first samples a failure to hold the pace
# ... and, later, that many within LATE_WINDOW_S, if they are also LATE_SHARE_TO_RETUNE of its samples, make a
# trial of another count due: a few late samples in many (a pause of the camera server, a collection) miss
# no tick, and on an idle machine once moved a count that held the pace up to 2 threads at 50 % more CPU
LATE_SHARE_TO_RETUNE = 0.1
LATE_WINDOW_S = 10.0
FEWER_RETRY_S = 60.0  # a trial of fewer threads at most this often (the first one: after the first samples)
TRIAL_ENCODES = 5  # timed encodes of the other count that decide a trial (after one warm-up encode)
TRIAL_ROOM = 1.25  # a trial encode runs in a tick only where this many times its expected length is left of it
TRIAL_PATIENCE_S = 10.0  # a trial that found no room (or no built session) this long ends without a switch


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


@dataclass(frozen=True)
class Timing:
    """One candidate's encodes as measured: median wall and process CPU milliseconds."""

    threads: int
    wall_ms: float
    cpu_ms: float
    crops: int = 1  # the batch timed


@dataclass(frozen=True)
class Pace:
    """How a paced source samples: `rate_hz` samples a second, each encoding `crops` crops in one batch."""

    rate_hz: float
    crops: int

    @property
    def tick_ms(self) -> float:
        return 1e3 / self.rate_hz

    def budget_ms(self) -> float:
        """What a sample's work may take for a count to hold the pace."""
        return HOLD_SHARE * self.tick_ms


def pick_threads(timings: Sequence[Timing], pace: Pace | None = None) -> int:
    """Paced: the fewest threads whose encodes of one sample fit the pace's budget (a crop's time in the
    timed batch, times the sample's crops), where a paced source starts; where none fits, the fastest: behind
    the pace, the count that scores the most samples (issue 36). Unpaced: the fewest threads whose encode is
    within WITHIN_FASTEST of the fastest measured."""
    if pace is not None:
        fitting = [t.threads for t in timings if t.wall_ms / t.crops * pace.crops <= pace.budget_ms()]
        if fitting:
            return min(fitting)
        return min(timings, key=lambda t: (t.wall_ms / t.crops, t.threads)).threads
    fastest = min(t.wall_ms for t in timings)
    return min(t.threads for t in timings if t.wall_ms <= fastest * WITHIN_FASTEST)


def _per_sample(timings: Sequence[Timing], crops: int) -> str:
    return ", ".join(f"{t.threads} {_threads(t.threads)} {t.wall_ms / t.crops * crops:.0f}" for t in timings)


def _threads(n: int) -> str:
    return "thread" if n == 1 else "threads"


def _paced(pace: Pace) -> str:
    return f"paced at {pace.rate_hz:g} Hz, {pace.crops} crop{'s' if pace.crops != 1 else ''}"


@dataclass(frozen=True)
class ThreadSwitch:
    """A paced "auto" changing its count: when (seconds since the source was last paced: a run's start),
    from, to, each count's encode of one sample as the trial timed them (milliseconds), and why."""

    t: float
    before: int
    after: int
    ms_per_sample: dict[int, float]
    reason: str

    def __str__(self) -> str:
        ms = self.ms_per_sample
        return (
            f"threads {self.before} -> {self.after}: {ms[self.before]:.0f} vs {ms[self.after]:.0f} ms per sample"
            f" ({self.reason})"
        )

    def record(self) -> dict:
        """As run.json's thread_switches hold it."""
        return {
            "t": round(self.t, 2),
            "from": self.before,
            "to": self.after,
            "ms_per_sample": {str(n): round(ms, 1) for n, ms in self.ms_per_sample.items()},
            "reason": self.reason,
        }


@dataclass
class Trial:
    """The other count being tried: its encodes (seconds per crop), the count in use's over the same ticks,
    and the samples' own seconds meanwhile."""

    threads: int
    fewer: bool  # fewer threads than in use
    in_turns: bool  # samples ran late: the trial takes the samples' own encodes in turns, not idle time
    why: str
    began: float
    timed: list[float] = field(default_factory=list)
    in_use: list[float] = field(default_factory=list)
    samples: list[float] = field(default_factory=list)
    samples_at: dict[int, list[float]] = field(default_factory=dict)  # in turns: each sample's seconds by its count


@dataclass(frozen=True)
class Step:
    """What the encoder does after a sample, as the judge says: start building the session for a trial
    (beside the stream), time one encode of the trial's session now (this tick's idle time), or end the trial
    (switching to it, or dropping its session)."""

    build: int | None = None
    trial_encode: bool = False
    switch: ThreadSwitch | None = None
    drop: bool = False


class PacedJudge:
    """Decides a paced source's thread count from its real samples. No sessions and no clock of its own:
    the encoder feeds it the seconds each sample and each encode took, and the time, and does its Steps.

    A trial of another count is due when:
    - samples run late (LATE_SAMPLES_TO_RETUNE within LATE_WINDOW_S took longer than a tick, and they are
      LATE_SHARE_TO_RETUNE of its samples or more): more threads, or,
      at the most, fewer (on a busy machine a spinning second thread can be the slower); at most every
      RETUNE_COOLDOWN_S, a wait that doubles (to MAX_MORE_COOLDOWN_S) each time more threads were no faster
      or were undone; but at once where the count just moved up and its first samples run late: a switch up
      that one trial's few encodes misjudged (a busy core) is undone in seconds, not after a cooldown;
    - the pace is held at more than the fewest threads: after the first JUDGE_SAMPLES at a count, then at
      most every FEWER_RETRY_S while no sample is late: fewer threads.
    A trial times TRIAL_ENCODES encodes of the other count, one a tick at most, and never stalls a sample:
    - tried because samples run late (so ticks have little idle time, and the other count is hoped faster),
      it takes the samples' own encodes, in turns with the count in use: the same results, no extra work; it
      decides on the samples themselves (their whole work, which the grabber and the other threads of the
      process slow down too: an encode timed alone can look faster at a count whose samples are slower, issue 36):
      more threads where their samples are more than WITHIN_FASTEST shorter, or keep the pace where the count in
      use does not; fewer threads only where their samples keep the pace, or are shorter (no count keeps it:
      the count that scores the most samples);
    - tried because the pace is held (fewer threads: slower, cheaper), it gets an encode of its own in a
      tick's idle time, only where TRIAL_ROOM times its expected length is left of the tick; it switches when
      the sample would still fit the pace's budget, or fewer threads are no slower.
    Otherwise it keeps the count. `reason` says why the count in use is what it is.
    """

    def __init__(self, pace: Pace, threads: int, candidates: Sequence[int], now: float, reason: str):
        self.pace = pace
        self.threads = threads
        self.candidates = tuple(sorted(candidates))
        self.reason = reason
        self.began = now
        self.switches: list[ThreadSwitch] = []
        self.trial: Trial | None = None
        self.own_encode_next = False  # the next sample's own encode is the trial's (more threads)
        self._late: deque[float] = deque()  # when samples ran late, over the last LATE_WINDOW_S
        self._recent: deque[float] = deque()  # when samples came, over the last LATE_WINDOW_S
        self._encodes: deque[float] = deque(maxlen=JUDGE_SAMPLES)  # seconds per crop at the count in use
        self._last_trial = -float("inf")
        self._more_cooldown = RETUNE_COOLDOWN_S  # the least time before a trial of more threads
        self._went_up = False  # the last switch was to more threads, and its first samples are being judged
        self._outcome = ""  # how the last trial at this count ended, kept in `reason` by later judgements
        self._sample_encoder = threads  # the count whose session encoded the sample being reported
        self._restart()

    def _restart(self) -> None:
        """A new count, or a new pace: its first samples judge it again."""
        self._window: list[float] = []
        self._window_late = 0
        self._judged = False

    def repace(self, pace: Pace, now: float) -> None:
        """The source's pace or crops changed (the node's ~reload): the count stays, the samples judge it."""
        self.pace, self.trial, self.own_encode_next, self.began = pace, None, False, now
        self._outcome, self._went_up = "", False
        self._late.clear()
        self._restart()
        self.reason = f"{self._paced()}: kept {self.threads} {_threads(self.threads)} when re-paced; judging"

    def _paced(self) -> str:
        return _paced(self.pace)

    def encoded(self, threads: int, seconds_per_crop: float) -> None:
        """An encode the encoder ran (a sample's own, or a trial's), by the session at `threads`."""
        trial = self.trial
        self._sample_encoder = threads  # a sample's own encode comes before its report (a trial's idle one after)
        if trial is not None and threads == trial.threads:
            trial.timed.append(seconds_per_crop)
        elif threads == self.threads:
            self._encodes.append(seconds_per_crop)
            if trial is not None:
                trial.in_use.append(seconds_per_crop)

    def sampled(self, seconds: float, now: float, ready: bool) -> Step:
        """A sample's work took `seconds`; `ready`: the trial's session is built. What to do next."""
        tick_s = 1.0 / self.pace.rate_hz
        late = seconds > tick_s
        if late:
            self._late.append(now)
        self._recent.append(now)
        for times in (self._late, self._recent):
            while times and times[0] < now - LATE_WINDOW_S:
                times.popleft()
        if not self._judged:
            self._window.append(seconds)
            self._window_late += late
        if self.trial is not None:
            return self._trying(seconds, now, ready)
        more = [n for n in self.candidates if n > self.threads]
        fewer = [n for n in self.candidates if n < self.threads]
        undo = self._went_up and not self._judged and fewer  # late right after a switch up: go back at once
        cooldown = self._more_cooldown if more else RETUNE_COOLDOWN_S
        late_enough = len(self._late) >= LATE_SAMPLES_TO_RETUNE and (
            undo or len(self._late) >= LATE_SHARE_TO_RETUNE * len(self._recent)
        )
        if late_enough and (undo or now - self._last_trial >= cooldown):
            other = max(fewer) if undo else min(more) if more else max(fewer) if fewer else None
            if other is not None:
                why = f"{len(self._late)} samples late within {LATE_WINDOW_S:g} s"
                return self._begin(other, why + (f" after the switch to {self.threads}" if undo else ""), now, True)
        if not self._judged and len(self._window) >= JUDGE_SAMPLES:
            self._judged = True
            self._went_up = False
            held = self._window_late < LATE_SAMPLES_TO_RETUNE
            self.reason = (
                f"{self._paced()}: {self.threads} {_threads(self.threads)} "
                f"{'held' if held else 'did not hold'} the pace over {len(self._window)} samples "
                f"({self._window_late} late; median {statistics.median(self._window) * 1e3:.0f} ms of a "
                f"{self.pace.tick_ms:.0f} ms tick)" + (f"; {self._outcome}" if self._outcome else "")
            )
        if self._judged and fewer and not self._late and now - self._last_trial >= FEWER_RETRY_S:
            return self._begin(max(fewer), "the pace was held", now, False)
        return Step()

    def _begin(self, threads: int, why: str, now: float, in_turns: bool) -> Step:
        self.trial = Trial(threads, threads < self.threads, in_turns, why, now)
        return Step(build=threads)

    def _trying(self, seconds: float, now: float, ready: bool) -> Step:
        trial = self.trial
        assert trial is not None
        trial.samples.append(seconds)
        if trial.in_turns:
            trial.samples_at.setdefault(self._sample_encoder, []).append(seconds)
        if len(trial.timed) >= TRIAL_ENCODES:
            return self._decide(now)
        if now - trial.began > TRIAL_PATIENCE_S:
            tried = f"{trial.threads} {_threads(trial.threads)}"
            if not ready:
                return self._end(now, f"a session at {tried} was not built within {TRIAL_PATIENCE_S:g} s")
            return self._end(now, f"{tried} found no idle time in the ticks to be timed")
        if not ready:
            return Step()
        if trial.in_turns:  # the samples' own encodes, in turns with the count in use: no extra work
            self.own_encode_next = len(trial.timed) <= len(trial.in_use)
            return Step()
        if trial.timed:
            expected = statistics.median(trial.timed)
        elif self._encodes:  # before its first timing: the count in use's, scaled to fewer threads
            expected = statistics.median(self._encodes) * self.threads / trial.threads
        else:
            expected = 1.0 / self.pace.rate_hz  # nothing to go by yet: no room
        if seconds + TRIAL_ROOM * expected * self.pace.crops <= 1.0 / self.pace.rate_hz:
            return Step(trial_encode=True)
        return Step()

    def _decide(self, now: float) -> Step:
        trial = self.trial
        assert trial is not None
        crops = self.pace.crops
        tried_ms = statistics.median(trial.timed) * crops * 1e3
        in_use = trial.in_use or list(self._encodes)  # none when every sample was the trial's own encode
        in_use_ms = statistics.median(in_use) * crops * 1e3 if in_use else float("inf")
        n, old = trial.threads, self.threads
        if trial.fewer and not trial.in_turns:
            predicted = statistics.median(trial.samples) * 1e3 - in_use_ms + tried_ms
            if predicted <= self.pace.budget_ms():
                holds = "holds" if n == 1 else "hold"
                verdict = (
                    f"{n} {_threads(n)} {holds} the pace: ~{predicted:.0f} ms of a {self.pace.tick_ms:.0f} ms tick"
                )
            elif tried_ms <= in_use_ms:
                verdict = f"{n} {_threads(n)} no slower"
            else:
                return self._end(
                    now,
                    f"{n} {_threads(n)} would not hold the pace: ~{predicted:.0f} ms of a "
                    f"{self.pace.tick_ms:.0f} ms tick ({tried_ms:.0f} vs {in_use_ms:.0f} ms per sample)",
                )
        elif len(trial.samples_at.get(n, ())) and len(trial.samples_at.get(old, ())):
            outcome = self._decide_on_samples(trial, n, old, tried_ms, in_use_ms)
            if isinstance(outcome, str):
                verdict = outcome
            else:
                return self._end(now, outcome[0])
        elif tried_ms * (1.0 if trial.fewer else WITHIN_FASTEST) < in_use_ms:
            verdict = f"{trial.why}; {n} {_threads(n)} faster"
        else:
            return self._end(
                now,
                f"{trial.why}, but {n} {_threads(n)} were no faster ({tried_ms:.0f} vs {in_use_ms:.0f} ms per sample)",
            )
        switch = ThreadSwitch(now - self.began, old, n, {old: in_use_ms, n: tried_ms}, verdict)
        if self._went_up and n < old:  # the switch up is undone: more threads wait longer to be tried again
            self._more_cooldown = min(2 * self._more_cooldown, MAX_MORE_COOLDOWN_S)
        self._went_up = n > old
        self.switches.append(switch)
        self.trial, self.threads, self.own_encode_next, self._last_trial = None, n, False, now
        self._late.clear()
        self._encodes.clear()
        self._restart()
        self._outcome = f"switched {old} -> {n} at t={switch.t:.1f} s: {verdict}"
        self.reason = f"{self._paced()}: {self._outcome}"
        return Step(switch=switch)

    def _decide_on_samples(self, trial: Trial, n: int, old: int, tried_ms: float, in_use_ms: float) -> str | tuple[str]:
        """An in-turns trial's verdict from the samples each count scored: the switch's reason (a str), or why
        the count stays (a 1-tuple). Behind the pace, more samples scored is what counts (issue 36, item 1)."""
        budget = self.pace.budget_ms() / 1e3
        mine, theirs = statistics.median(trial.samples_at[n]), statistics.median(trial.samples_at[old])
        keeps, kept = mine <= budget, theirs <= budget
        switch = (keeps or mine < theirs) if trial.fewer else (mine * WITHIN_FASTEST < theirs or (keeps and not kept))
        if switch == (tried_ms * (1.0 if trial.fewer else WITHIN_FASTEST) < in_use_ms):  # the encodes say the same
            if switch:
                return f"{trial.why}; {n} {_threads(n)} faster"
            return (
                f"{trial.why}, but {n} {_threads(n)} were no faster ({tried_ms:.0f} vs {in_use_ms:.0f} ms per sample)",
            )
        samples = f"{mine * 1e3:.0f} vs {theirs * 1e3:.0f} ms a sample"
        winner, holds = (n, keeps) if switch else (old, kept)
        verb = ("keeps" if winner == 1 else "keep") if holds else ("scores" if winner == 1 else "score")
        what = "the pace" if holds else "the most samples: no count keeps the pace"
        said = f"{winner} {_threads(winner)} {verb} {what} ({samples})"
        if switch:
            return f"{trial.why}; {said}"
        encoded = f"{n} {_threads(n)} encoded faster ({tried_ms:.0f} vs {in_use_ms:.0f} ms per sample)"
        return (f"{trial.why}; {encoded}, but {said}",)

    def _end(self, now: float, why: str) -> Step:
        """A trial that ends without a switch."""
        if self.trial is not None and not self.trial.fewer:  # more threads no faster: try them less often
            self._more_cooldown = min(2 * self._more_cooldown, MAX_MORE_COOLDOWN_S)
        self.trial, self.own_encode_next, self._last_trial = None, False, now
        self._late.clear()
        self._outcome = f"kept {self.threads} {_threads(self.threads)}: {why}"
        self.reason = f"{self._paced()}: {self._outcome}"
        return Step(drop=True)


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
        timed = f" ({_per_sample(self.timings, pace.crops)} ms per sample; budget {pace.budget_ms():.0f} ms)"
        candidates = [n for n in AUTO_CANDIDATES if n <= usable_cores()] or [1]
        reason = f"{_paced(pace)}: {how}" + (timed if self.timings else "")
        self._judge = PacedJudge(pace, self.threads, candidates, self._clock(), reason)
        self._judge.switches = self.switches  # the judge appends, the run reads

    def _unpaced_reason(self) -> str:
        if not self.timings:
            return "one usable core"
        timed = ", ".join(f"{t.threads} {_threads(t.threads)} {t.wall_ms / t.crops:.1f}" for t in self.timings)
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
