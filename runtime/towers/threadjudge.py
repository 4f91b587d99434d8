"""How many threads an image encoder runs, as decided from timings its caller measures: the start-up pick
(`pick_threads`) and, paced (a live camera, the ROS node), the judge of the real samples (`PacedJudge`). No
sessions and no clock of their own: ortsession.EncoderSession feeds them and does what they say, so every rule
here is tested by feeding it timings.
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

# The fewest threads whose encode is within this factor of the fastest: a second thread costs 20-55 % more
# CPU (per encode and per sample, measured here), so it must buy more than 10 % of speed (the bound).
WITHIN_FASTEST = 1.10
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


def per_sample_ms(timings: Sequence[Timing], crops: int) -> str:
    return ", ".join(f"{t.threads} {threads_word(t.threads)} {t.wall_ms / t.crops * crops:.0f}" for t in timings)


def threads_word(n: int) -> str:
    return "thread" if n == 1 else "threads"


def _no_faster(trial: "Trial", n: int, tried_ms: float, in_use_ms: float) -> str:
    were = "was" if n == 1 else "were"
    return f"{trial.why}, but {n} {threads_word(n)} {were} no faster ({tried_ms:.0f} vs {in_use_ms:.0f} ms per sample)"


def paced_words(pace: Pace) -> str:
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
    # The trial's session is built (and warmed up): the samples and encodes from the next sample on are compared.
    # Those while it was built shared the CPU with the build (~1 s of fp32 ViT-B-32 beside a 2-thread encode):
    # counted, they made the count in use look slower than it is (a 100 ms sample read 240 ms), and auto went
    # 2 -> 1 thread where 1 thread scored 6 samples/s and 2 threads all 10.
    compared: bool = False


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
        self.reason = f"{self._paced()}: kept {self.threads} {threads_word(self.threads)} when re-paced; judging"

    def _paced(self) -> str:
        return paced_words(self.pace)

    def encoded(self, threads: int, seconds_per_crop: float) -> None:
        """An encode the encoder ran (a sample's own, or a trial's), by the session at `threads`."""
        trial = self.trial
        self._sample_encoder = threads  # a sample's own encode comes before its report (a trial's idle one after)
        if trial is not None and threads == trial.threads:
            trial.timed.append(seconds_per_crop)
        elif threads == self.threads:
            self._encodes.append(seconds_per_crop)
            if trial is not None and trial.compared:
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
                f"{self._paced()}: {self.threads} {threads_word(self.threads)} "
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
        if trial.compared:
            trial.samples.append(seconds)
            if trial.in_turns:
                trial.samples_at.setdefault(self._sample_encoder, []).append(seconds)
        elif ready:  # built during this sample, which shared the CPU with the build: compared from the next one
            trial.compared = True
        if len(trial.timed) >= TRIAL_ENCODES:
            return self._decide(now)
        if now - trial.began > TRIAL_PATIENCE_S:
            tried = f"{trial.threads} {threads_word(trial.threads)}"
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
                    f"{n} {threads_word(n)} {holds} the pace: ~{predicted:.0f} ms of a {self.pace.tick_ms:.0f} ms tick"
                )
            elif tried_ms <= in_use_ms:
                verdict = f"{n} {threads_word(n)} no slower"
            else:
                return self._end(
                    now,
                    f"{n} {threads_word(n)} would not hold the pace: ~{predicted:.0f} ms of a "
                    f"{self.pace.tick_ms:.0f} ms tick ({tried_ms:.0f} vs {in_use_ms:.0f} ms per sample)",
                )
        elif len(trial.samples_at.get(n, ())) and len(trial.samples_at.get(old, ())):
            outcome = self._decide_on_samples(trial, n, old, tried_ms, in_use_ms)
            if isinstance(outcome, str):
                verdict = outcome
            else:
                return self._end(now, outcome[0])
        elif tried_ms * (1.0 if trial.fewer else WITHIN_FASTEST) < in_use_ms:
            verdict = f"{trial.why}; {n} {threads_word(n)} faster"
        else:
            return self._end(now, _no_faster(trial, n, tried_ms, in_use_ms))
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
                return f"{trial.why}; {n} {threads_word(n)} faster"
            return (_no_faster(trial, n, tried_ms, in_use_ms),)
        samples = f"{mine * 1e3:.0f} vs {theirs * 1e3:.0f} ms a sample"
        winner, holds = (n, keeps) if switch else (old, kept)
        verb = ("keeps" if winner == 1 else "keep") if holds else ("scores" if winner == 1 else "score")
        what = "the pace" if holds else "the most samples: no count keeps the pace"
        said = f"{winner} {threads_word(winner)} {verb} {what} ({samples})"
        if switch:
            return f"{trial.why}; {said}"
        encoded = f"{n} {threads_word(n)} encoded faster ({tried_ms:.0f} vs {in_use_ms:.0f} ms per sample)"
        return (f"{trial.why}; {encoded}, but {said}",)

    def _end(self, now: float, why: str) -> Step:
        """A trial that ends without a switch."""
        if self.trial is not None and not self.trial.fewer:  # more threads no faster: try them less often
            self._more_cooldown = min(2 * self._more_cooldown, MAX_MORE_COOLDOWN_S)
        self.trial, self.own_encode_next, self._last_trial = None, False, now
        self._late.clear()
        self._outcome = f"kept {self.threads} {threads_word(self.threads)}: {why}"
        self.reason = f"{self._paced()}: {self._outcome}"
        return Step(drop=True)
