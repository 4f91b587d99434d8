"""--threads auto (the default): a measured thread count, recorded, and for a paced source judged on its samples.

No timings of this machine are asserted: what "auto" picks depends on the machine at that moment. The paced
judge (threadjudge.PacedJudge) is driven with timings the tests choose, on a clock of their own. What is asserted:
it picks a count it may pick, records it and why, gives the scores a fixed count gives, switches sessions
without changing them, starts a paced source with the fewest threads that look able to hold the pace, keeps
them while samples are on time, tries another count one encode at a time in a tick's idle time with a session
built beside the stream (never a stall), logs and records each switch, and refuses a bad value with exit 2.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from conftest import cli, make_video
from hypothesis import given, settings
from hypothesis import strategies as st

import cookstate.runtime.towers.ortsession as session
import cookstate.runtime.towers.threadjudge as threadjudge
from benchmarks.mjpeg import MjpegServer, pot_frames
from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.ortsession import SLOWDOWN_TO_RETUNE, EncoderSession
from cookstate.runtime.towers.preprocess import Region
from cookstate.runtime.towers.threadjudge import RETUNE_COOLDOWN_S, WITHIN_FASTEST, Pace, Timing, pick_threads

REGIONS = [Region("entire", 10, 10, 200, 180), Region("contents", 60, 50, 120, 100)]


def _frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (240, 320, 3), dtype=np.uint8)


def test_auto_picks_a_count_it_measured_and_run_json_records_it(tiny_folder, tmp_path):
    model = Model(tiny_folder, threads="auto")
    assert model.thread_setting == "auto" and model.threads in (1, 2)
    timed = {t.threads for t in model._encoder.timings}
    assert model.threads in timed or timed == set()  # nothing timed only where one core is usable
    assert all(t.wall_ms > 0 and t.cpu_ms >= 0 for t in model._encoder.timings)

    video = make_video(tmp_path / "v.avi", seconds=1.0)
    for flag, setting in ((), "auto"), (("--threads", "1"), 1):  # the default is auto
        out = tmp_path / f"run-{setting}"
        result = cli("run", tiny_folder, video, "--prompt", "melting:b", "--out", out, *flag)
        assert result.returncode == 0, result.stderr
        meta = json.loads((out / "run.json").read_text())
        assert meta["thread_setting"] == setting and meta["status"] == "complete"
        assert meta["threads"] in ((1, 2) if setting == "auto" else (1,))
        assert meta["thread_switches"] == []  # a file is unpaced: measured once, at start-up
        expected = "unpaced: the fewest threads within 10 % of the fastest" if setting == "auto" else "fixed at 1"
        assert meta["threads_reason"].startswith(expected), meta["threads_reason"]

    with MjpegServer(pot_frames(320, 240, count=10), fps=30) as camera:  # a live source is paced: judged
        out = tmp_path / "live"
        result = cli("run", tiny_folder, camera.url, "--live", "--prompt", "melting:b", "--timeout", "2", "--out", out)
    assert result.returncode == 0, result.stderr
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "timeout" and meta["samples"] > 0 and meta["threads"] in (1, 2)
    assert meta["threads_reason"].startswith("paced at 10 Hz, 1 crop"), meta["threads_reason"]
    assert isinstance(meta["thread_switches"], list)


@pytest.mark.parametrize("int8", [False, True], ids=["fp32", "int8"])
def test_auto_and_one_thread_give_the_same_scores(tiny_folder, photos, int8):
    """onnxruntime's CPU results do not depend on the thread count here (measured: max |Δ| = 0 for the
    ViT-B-32 fp32 and int8 encoders at 1, 2 and 3 threads), so the scores must be equal, not close."""
    records = {}
    for threads in ("auto", "1"):
        args = ["score", tiny_folder, *photos[:2], "--prompt", "melting:b", "--json", "--threads", threads]
        result = cli(*args, *(["--int8"] if int8 else []))
        assert result.returncode == 0, result.stderr
        records[threads] = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(records["1"]) == 2 and records["auto"] == records["1"]


@pytest.mark.parametrize("value", ["0", "-1", "1.5", "two", "Auto", "", "nan"])
def test_a_bad_thread_value_is_exit_2_naming_the_flag(tiny_folder, value):
    result = cli("score", tiny_folder, "x.png", "--prompt", "melting:b", "--threads", value)
    assert result.returncode == 2
    assert "argument --threads: must be a whole number from 1 to 256 or 'auto'" in result.stderr
    assert repr(value) in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("value", [0, "2", True, 1.0, None])
def test_the_python_api_refuses_a_bad_thread_value_before_reading_the_folder(tmp_path, value):
    with pytest.raises(CookstateError, match="--threads must be a whole number from 1 to 256 or 'auto'"):
        Model(tmp_path / "no-such-folder", threads=value)


def test_retune_switches_sessions_without_changing_results(tiny_folder, monkeypatch):
    import cookstate.runtime.towers.ortsession as session_module

    model = Model(tiny_folder, threads="auto")
    fixed = Model(tiny_folder, threads=1)
    before = model.score(_frame(), REGIONS, ["melting:b"])
    for _ in range(2):  # 1 -> 2 -> 1 or 2 -> 1 -> 2: the rule is made to pick the count not in use
        in_use, session = model.threads, model._encoder.session
        monkeypatch.setattr(session_module, "pick_threads", lambda timings, pace=None, other=3 - in_use: other)
        assert model.retune() == 3 - in_use == model.threads
        assert model._encoder.session is not session and {t.threads for t in model._encoder.timings} == {1, 2}
        after = model.score(_frame(), REGIONS, ["melting:b"])
        np.testing.assert_array_equal(after.cos_pos, before.cos_pos)
        np.testing.assert_array_equal(after.p_pos, before.p_pos)
    assert model._encoder.retunes == 2
    np.testing.assert_array_equal(fixed.score(_frame(), REGIONS, ["melting:b"]).p_pos, before.p_pos)

    monkeypatch.undo()  # the real rule: whichever count it keeps, the scores stay the same
    assert model.retune() in (1, 2)
    np.testing.assert_array_equal(model.score(_frame(), REGIONS, ["melting:b"]).p_pos, before.p_pos)

    session = fixed._encoder.session
    assert fixed.retune() == 1 and fixed._encoder.session is session  # a fixed count is never re-measured


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _encoder_file(folder):
    return folder / json.loads((folder / "manifest.json").read_text())["image_encoder"]["fp32"]["file"]


def test_unpaced_encodes_that_slow_down_make_a_recheck_due(tiny_folder):
    """Unpaced (a file: no stream to stall), the median of the last 10 encodes over the median of the first 5 after a tune (fed the wall times
    the session's runs would have taken, so the test does not depend on this machine's speed)."""
    clock = FakeClock()
    model = Model(tiny_folder, threads=1)
    encoder_file = (
        tiny_folder / json.loads((tiny_folder / "manifest.json").read_text())["image_encoder"]["fp32"]["file"]
    )
    probe = np.zeros((1, 3, model.preprocess.size, model.preprocess.size), np.float32)
    sessions = EncoderSession(encoder_file, "auto", probe, clock=clock)
    clock.now += RETUNE_COOLDOWN_S + 1
    for wall_s in [0.02] * 5 + [0.02 * SLOWDOWN_TO_RETUNE * 0.9] * 10:  # slower, but not by the factor
        sessions._watch(wall_s)
    assert sessions.retunes == 0
    for _ in range(6):  # now the median of the last 10 is past the factor
        sessions._watch(0.02 * SLOWDOWN_TO_RETUNE * 1.1)
    assert sessions.retunes == 1
    for _ in range(20):  # a new baseline after the re-check, and the cooldown
        sessions._watch(0.5)
    assert sessions.retunes == 1


def test_a_reload_that_adds_regions_is_not_taken_for_a_slowdown(tiny_folder):
    """Unpaced, encodes of 4 crops take 4 times those of 1 (here an encoder that takes 10 ms a crop): per crop that
    is no slowdown, and re-tuning for it would stall the frame path for 0.3-2 s."""

    class TenMsACrop:  # in place of the onnxruntime session, so the times do not depend on this machine
        def __init__(self, real):
            self.get_inputs = real.get_inputs  # a re-check times it too

        def run(self, outputs, feeds):
            (batch,) = feeds.values()
            time.sleep(0.01 * len(batch))
            return [np.zeros((len(batch), 8), np.float32)]

    clock = FakeClock()
    model = Model(tiny_folder, threads=1)
    encoder_file = (
        tiny_folder / json.loads((tiny_folder / "manifest.json").read_text())["image_encoder"]["fp32"]["file"]
    )
    side = model.preprocess.size
    sessions = EncoderSession(encoder_file, "auto", np.zeros((1, 3, side, side), np.float32), clock=clock)
    clock.now += RETUNE_COOLDOWN_S + 1
    sessions.session = TenMsACrop(sessions.session)
    for crops in [1] * 5 + [4] * 10:  # a region, then ~reload with four
        sessions.run(np.zeros((crops, 3, side, side), np.float32))
    assert sessions.retunes == 0
    for _ in range(10):  # a crop that really takes longer does make a re-check due
        sessions.session.run = lambda outputs, feeds: time.sleep(0.1) or [np.zeros((4, 8), np.float32)]
        sessions.run(np.zeros((4, 3, side, side), np.float32))
        if sessions.retunes:
            break
    assert sessions.retunes == 1


timings_ms = st.floats(min_value=0.1, max_value=1e4, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(one=timings_ms, two=timings_ms)
def test_the_rule_takes_the_fewest_threads_within_ten_percent_of_the_fastest(one, two):
    chosen = pick_threads([Timing(1, one, one), Timing(2, two, 2 * two)])
    fastest = min(one, two)
    walls = {1: one, 2: two}
    assert walls[chosen] <= fastest * WITHIN_FASTEST  # never more than 10 % slower than the best
    assert chosen == (1 if one <= fastest * WITHIN_FASTEST else 2)  # the extra thread must buy > 10 %


@settings(max_examples=300, deadline=None)
@given(
    one=timings_ms,
    two=timings_ms,
    timed_crops=st.integers(1, 4),
    crops=st.integers(1, 8),
    rate_hz=st.floats(min_value=0.1, max_value=100, allow_nan=False),
)
def test_paced_the_rule_starts_with_the_fewest_threads_that_fit_the_budget(one, two, timed_crops, crops, rate_hz):
    timings = [Timing(1, one, one, timed_crops), Timing(2, two, 2 * two, timed_crops)]
    pace = Pace(rate_hz, crops)
    chosen = pick_threads(timings, pace)
    sample_ms = {1: one / timed_crops * crops, 2: two / timed_crops * crops}
    budget = threadjudge.HOLD_SHARE * 1000 / rate_hz
    fitting = [n for n in (1, 2) if sample_ms[n] <= budget]
    if fitting:
        assert chosen == min(fitting)  # fewer threads whenever they look able to keep up: a light guest
    else:  # none looks able: the count that scores the most samples, however little faster (issue 36)
        assert sample_ms[chosen] == min(sample_ms.values())
        assert chosen == 1 or sample_ms[2] < sample_ms[1]


def test_a_paced_start_takes_one_thread_where_start_up_made_it_look_slower_than_half_a_tick():
    """Issue 22, item 6: at start-up the camera and its grabber compete for the cores, so one thread timed
    31 ms a crop (62 ms for the two crops of a sample, more than half of a 100 ms tick) where it then kept
    every sample at 10 Hz. The old rule (half a tick) started with 2; the start now allows HOLD_SHARE of a
    tick, and the samples judge the rest."""
    timings = [Timing(1, 31.0, 31.0, 1), Timing(2, 19.0, 36.0, 1)]
    assert pick_threads(timings, Pace(10, 2)) == 1
    assert pick_threads(timings, Pace(10, 3)) == 2  # 93 ms: one thread cannot look able to hold a 100 ms tick
    assert pick_threads(timings) == 2  # unpaced: as before, 2 threads are > 10 % faster


def test_the_first_pace_starts_at_the_count_that_fits_and_a_repace_keeps_it_without_a_build(tiny_folder):
    """Fed timings of a machine where 1 thread encodes a crop in 30 ms and 2 threads in 18 ms: paced at
    10 Hz, one or two crops fit 1 thread (30, 60 <= 80 ms), three only 2 (90 ms); unpaced, 2 is > 10 % faster.
    The first pace picks between the sessions start-up kept (no build); a later pace (the node's ~reload)
    keeps the count and leaves it to the samples, so a running stream never waits for a session build."""
    before = Model(tiny_folder, threads=1).score(_frame(), REGIONS, ["melting:b"]).p_pos
    for crops, expected in ((1, 1), (2, 1), (3, 2)):
        model = Model(tiny_folder, threads="auto")
        encoder = model._encoder
        encoder.timings = (Timing(1, 30.0, 30.0, 1), Timing(2, 18.0, 36.0, 1))
        builds = []
        build = encoder._build
        encoder._build = lambda path, threads: builds.append(threads) or build(path, threads)
        assert model.pace(10, crops) == expected == model.threads and builds == []
        assert model.threads_reason.startswith(f"paced at 10 Hz, {crops} crop")
        assert "look able to hold it (1 thread 30, 2 threads 18 ms per sample" in model.threads_reason or crops > 1
        np.testing.assert_array_equal(model.score(_frame(), REGIONS, ["melting:b"]).p_pos, before)
        session_in_use = encoder.session
        for rate_hz, more_crops in ((10, 4), (5, 1), (30, 2)):  # re-paced: same count, same session, no build
            assert model.pace(rate_hz, more_crops) == expected and encoder.session is session_in_use
        assert builds == [] and encoder._judge.pace == Pace(30.0, 2)
        assert model.pace(None) == 2  # unpaced: the fastest within 10 %, built here (no stream to stall)
        assert builds == ([2] if expected == 1 else [])
        assert model.threads_reason.startswith("unpaced")
    fixed = Model(tiny_folder, threads=2)
    assert fixed.pace(10, 1) == 2 and fixed.threads_reason == "fixed at 2 (not measured)"


def test_a_live_run_and_the_monitor_tell_the_model_their_pace(tiny_folder, tmp_path):
    """What the pace does, not that it was asked: the encoder is paced at the source's rate and crops and
    starts at the count pick_threads keeps for that pace from its timings."""
    from cookstate.runtime.frames.sources import VideoSource
    from cookstate.runtime.robot.monitor import Monitor
    from cookstate.runtime.stored.recording import record_series

    model = Model(tiny_folder, threads="auto")
    encoder = model._encoder

    def paced_at(pace):
        assert encoder._pace == pace
        assert model.threads == encoder.threads == pick_threads(encoder.timings, pace)

    with MjpegServer(pot_frames(320, 240, count=10), fps=30) as camera:
        with VideoSource(camera.url, rate_hz=7, live=True) as source:
            record_series(model, source, REGIONS, ["melting:b"], tmp_path / "live", timeout_s=0.5)
    paced_at(Pace(7.0, 2))
    video = make_video(tmp_path / "clip.avi", seconds=0.5)
    with VideoSource(video, rate_hz=7) as source:  # a file is not paced: the live run's pace is cleared
        record_series(model, source, REGIONS[:1], ["melting:b"], tmp_path / "file")
    paced_at(None)
    monitor = Monitor(model, regions=REGIONS[:1], prompts=["melting:b"], rate_hz=4)
    paced_at(Pace(4.0, 1))
    in_use = model.threads
    monitor.configure([], REGIONS, ["melting:b"])  # the node's ~reload: judged afresh at the count in use
    assert encoder._pace == encoder._judge.pace == Pace(4.0, 2) and model.threads == in_use


@pytest.mark.parametrize("rate_hz,crops", [(0, 1), (float("nan"), 1), (-5, 2), (10, 0), (10, 1.5), (True, 1)])
def test_a_senseless_pace_is_refused_naming_it(tiny_folder, rate_hz, crops):
    model = Model(tiny_folder, threads="auto")
    with pytest.raises(CookstateError, match="pace's rate|crops"):
        model.pace(rate_hz, crops)


def test_a_live_run_reports_each_sample_and_its_seconds_to_the_model(tiny_folder, tmp_path):
    """Every sample (made to take 3 ms or more) is reported with the seconds it took; at 1000 Hz each is
    longer than its 1 ms tick, so the judge counts it late."""
    from cookstate.runtime.frames.sources import VideoSource
    from cookstate.runtime.stored.recording import record_series

    class CountingModel(Model):
        took: list[float] = []

        def sample_took(self, seconds, say=None):
            CountingModel.took.append(seconds)
            return super().sample_took(seconds, say)

        def encode(self, *args, **kwargs):  # what the run's Watcher calls for each frame
            time.sleep(0.003)  # the tiny model alone may score a frame within the tick
            return super().encode(*args, **kwargs)

    model = CountingModel(tiny_folder, threads="auto")
    builds = []
    build = model._encoder._build
    model._encoder._build = lambda path, threads: builds.append(threads) or build(path, threads)
    with MjpegServer(pot_frames(320, 240, count=10), fps=30) as camera:
        with VideoSource(camera.url, rate_hz=1000, live=True) as source:
            result = record_series(model, source, REGIONS, ["melting:b"], tmp_path / "run", timeout_s=1.5)
    assert result.status == "timeout" and result.samples >= 5
    assert len(CountingModel.took) >= result.samples - 1 and min(CountingModel.took) >= 0.003
    assert builds and set(builds) <= {1, 2}  # late samples piled up: a trial of the other count began
    assert json.loads((tmp_path / "run" / "run.json").read_text())["threads"] == model.threads


def test_one_model_scores_from_two_threads_without_mixing_their_frames(tiny_folder, photos):
    """Before the lock, 4 of 50 scores came back with the other thread's frame (one shared batch buffer)."""
    import threading

    from cookstate.runtime.frames.sources import read_image
    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import Region

    model = Model(tiny_folder, threads=1)
    frames = [read_image(path) for path in photos[:2]]
    region = [Region("crop", 40, 30, 200, 150)]
    expected = [model.score(frame, region, ["melting:b"]).p_pos.copy() for frame in frames]
    assert not np.array_equal(expected[0], expected[1])
    got: dict[int, list] = {0: [], 1: []}
    start = threading.Barrier(2)

    def score(which: int) -> None:
        start.wait()
        for _ in range(25):
            got[which].append(model.score(frames[which], region, ["melting:b"]).p_pos.copy())

    workers = [threading.Thread(target=score, args=(i,)) for i in (0, 1)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    for which in (0, 1):
        assert len(got[which]) == 25 and all(np.array_equal(p, expected[which]) for p in got[which])


# -- the paced judge, driven with timings of our own --------------------------------------------------------


class Stream:
    """A paced source driven by hand on a clock of our own: each tick the count in use (or the trial's, where
    the judge hands it the sample's own encode) encodes a sample in `speeds[threads]` seconds per crop, the
    sample takes `seconds` (a number: at the count in use; a sample another count encodes takes as much longer
    or shorter as its encode; a dict: each count's own samples, for a machine where the two disagree), and the
    judge's steps are done as EncoderSession does them (a trial's session is ready at once unless `builds` is
    False)."""

    def __init__(self, threads: int, speeds: dict[int, float], rate_hz: float = 10, crops: int = 2):
        self.now = 1000.0
        self.speeds = speeds
        self.judge = threadjudge.PacedJudge(Pace(rate_hz, crops), threads, (1, 2), self.now, "started")
        self.built: int | None = None
        self.builds = True
        self.trial_encodes: list[int] = []  # per tick: encodes of the trial's count beside the sample's own
        self.steps: list = []

    def tick(self, seconds: float | dict[int, float], count: int = 1) -> None:
        judge = self.judge
        for _ in range(count):
            self.now += 1.0 / judge.pace.rate_hz
            threads = in_use = judge.threads
            if judge.own_encode_next and judge.trial is not None and self.built == judge.trial.threads:
                threads, judge.own_encode_next = judge.trial.threads, False
            judge.encoded(threads, self.speeds[threads])
            ready = judge.trial is not None and self.built == judge.trial.threads
            crops = judge.pace.crops
            took = seconds[threads] if isinstance(seconds, dict) else (
                seconds + crops * (self.speeds[threads] - self.speeds[in_use])
            )  # fmt: skip
            step = judge.sampled(took, self.now, ready)
            extra = 0
            if step.build is not None and self.builds:
                self.built = step.build
            if step.trial_encode:
                judge.encoded(judge.trial.threads, self.speeds[judge.trial.threads])
                extra = 1
            if step.switch is not None or step.drop:
                self.built = None
            self.trial_encodes.append(extra)
            self.steps.append(step)


def test_a_count_that_holds_the_pace_is_kept_and_costs_no_trials():
    """Issue 22, item 6: one thread, 2 crops in 60 ms (a 65 ms sample) at 10 Hz holds the pace; 2 threads
    would be faster, but a paced source gains only latency from them, and pays CPU."""
    stream = Stream(1, {1: 0.030, 2: 0.018})
    stream.tick(0.065, count=600)  # a minute
    assert stream.judge.threads == 1 and stream.judge.switches == []
    assert all(step == threadjudge.Step() for step in stream.steps)  # no build, no trial encode
    assert stream.judge.reason == (
        "paced at 10 Hz, 2 crops: 1 thread held the pace over 30 samples (0 late; median 65 ms of a 100 ms tick)"
    )


def test_late_samples_try_more_threads_and_switch_only_when_they_are_faster():
    """Issue 22, item 5: samples that run late make a trial of 2 threads due; they encode every other sample
    (its own encode: no extra work, nothing stalls); a switch is said as `threads 1 -> 2: 90 vs 50 ms per
    sample`."""
    stream = Stream(1, {1: 0.045, 2: 0.025})
    stream.tick(0.060, count=20)
    stream.tick(0.120, count=2)  # late, but not yet piled up
    assert stream.judge.trial is None and stream.built is None
    stream.tick(0.120)  # the third within LATE_WINDOW_S
    assert stream.steps[-1] == threadjudge.Step(build=2)
    stream.tick(0.060, count=2 * threadjudge.TRIAL_ENCODES)  # 2 threads encode every other sample
    assert stream.judge.threads == 2 and sum(stream.trial_encodes) == 0  # the samples' own: no extra encode
    (switch,) = stream.judge.switches
    assert str(switch).startswith("threads 1 -> 2: 90 vs 50 ms per sample (3 samples late within 10 s;")
    assert switch.record() == {
        "t": round(switch.t, 2),
        "from": 1,
        "to": 2,
        "ms_per_sample": {"1": 90.0, "2": 50.0},
        "reason": "3 samples late within 10 s; 2 threads faster",
    }
    assert stream.judge.reason.startswith("paced at 10 Hz, 2 crops: switched 1 -> 2 at t=")


def test_a_few_late_samples_among_many_are_not_a_reason_to_try_more_threads():
    """Seen idle in the guest benchmark: 1 thread held the pace (0 ticks missed when fixed), but 3 samples of
    a hundred ran late (a pause of the camera server), a trial found 2 threads faster, and the run spent the
    rest at 2 threads for 50 % more CPU. Late samples make a trial due only where they are a tenth of the
    last LATE_WINDOW_S's samples."""
    stream = Stream(1, {1: 0.030, 2: 0.020})
    stream.tick(0.060, count=100)
    for _ in range(3):  # 3 late in 10 s of samples: 3 %
        stream.tick(0.060, count=30)
        stream.tick(0.120)
    assert stream.built is None and not any(step.build for step in stream.steps)
    for _ in range(10):  # now one in every five
        stream.tick(0.060, count=4)
        stream.tick(0.120)
    assert sum(step.build is not None for step in stream.steps) == 1


def test_a_switch_up_that_a_busy_core_misjudged_is_undone_in_seconds_and_more_threads_wait_longer():
    """Seen in the guest benchmark with one core busy: one trial's five encodes made 2 threads look faster,
    the switch went up, and its samples then ran late for 31 s (67 ticks missed) until the cooldown let a trial
    go back. Late samples right after a switch up now try the count before at once; a switch up that is
    undone doubles the wait before more threads are tried again."""
    stream = Stream(1, {1: 0.045, 2: 0.025})
    stream.tick(0.060, count=20)
    stream.tick(0.120, count=3)
    stream.tick(0.060, count=2 * threadjudge.TRIAL_ENCODES)
    (up,) = stream.judge.switches
    assert (up.before, up.after) == (1, 2)
    stream.speeds = {1: 0.035, 2: 0.070}  # the busy core: 2 threads are now the slower
    stream.tick(0.150, count=3 + 2 * threadjudge.TRIAL_ENCODES + 2)
    assert [(s.before, s.after) for s in stream.judge.switches] == [(1, 2), (2, 1)]
    back = stream.judge.switches[1]
    assert back.t - up.t < 3.0, back  # seconds, not RETUNE_COOLDOWN_S
    assert "after the switch to 2" in back.reason
    builds = sum(step.build is not None for step in stream.steps)
    stream.tick(0.130, count=int(2 * RETUNE_COOLDOWN_S * 10) - 30)  # late at 1 thread: within the doubled wait
    assert sum(step.build is not None for step in stream.steps) == builds
    stream.tick(0.130, count=40)
    assert sum(step.build is not None for step in stream.steps) == builds + 1


def test_more_threads_that_are_no_faster_are_not_kept_and_not_tried_again_before_the_cooldown():
    stream = Stream(1, {1: 0.030, 2: 0.029})  # late for another reason (a busy machine): 2 threads do not help
    stream.tick(0.130, count=3 + 2 * threadjudge.TRIAL_ENCODES + 2)
    assert stream.judge.threads == 1 and stream.judge.switches == [] and stream.steps[-1] == threadjudge.Step()
    assert stream.judge.reason == (
        "paced at 10 Hz, 2 crops: kept 1 thread: 3 samples late within 10 s, but 2 threads were no faster "
        "(58 vs 60 ms per sample)"
    )
    builds = sum(step.build is not None for step in stream.steps)
    # still late: more threads were no faster, so the wait before the next trial of them doubles
    stream.tick(0.130, count=int(2 * RETUNE_COOLDOWN_S * 10) - 20)
    assert sum(step.build is not None for step in stream.steps) == builds == 1
    stream.tick(0.130, count=30)
    assert sum(step.build is not None for step in stream.steps) == 2
    stream.tick(0.130, count=int(4 * RETUNE_COOLDOWN_S * 10) - 20)  # no faster again: twice as long again
    assert sum(step.build is not None for step in stream.steps) == 2


def test_late_samples_at_the_most_threads_try_fewer_which_a_busy_machine_can_make_faster():
    """Issue 22, item 5's line: on a busy machine a spinning second thread waits for the core another process
    holds, so 1 thread encodes faster; late samples at 2 threads try 1 on the samples' own encodes."""
    stream = Stream(2, {1: 0.014, 2: 0.0205})
    stream.tick(0.110, count=3 + 2 * threadjudge.TRIAL_ENCODES)
    (switch,) = stream.judge.switches
    assert str(switch) == "threads 2 -> 1: 41 vs 28 ms per sample (3 samples late within 10 s; 1 thread faster)"
    assert sum(stream.trial_encodes) == 0 and stream.judge.threads == 1


def test_behind_the_pace_auto_keeps_the_count_whose_samples_score_the_most_though_the_other_encodes_faster():
    """Issue 36, item 1, with the AVX2-only EPYC's figures: a live 640x480 camera, int8, 2 regions at 10 Hz scored 7.5
    samples/s at 2 threads (133 ms a sample) and 5.9 at 1 (170 ms); 'auto' went 2 -> 1 at 2.7 s and scored 5.2. There
    an encode timed alone looked faster at 1 thread (the grabber slows the 2 threads' samples). Neither count keeps
    the pace, so the count that scores the most samples stays, and threads_reason says why."""
    stream = Stream(2, {1: 0.060, 2: 0.062})
    stream.tick({2: 0.133, 1: 0.170}, count=3 + 2 * threadjudge.TRIAL_ENCODES + 2)
    assert stream.judge.threads == 2 and stream.judge.switches == []
    assert any(step.build == 1 for step in stream.steps)  # it did try 1 thread, on the samples' own encodes
    assert stream.judge.reason == (
        "paced at 10 Hz, 2 crops: kept 2 threads: 3 samples late within 10 s; 1 thread encoded faster (120 vs 124 ms "
        "per sample), but 2 threads score the most samples: no count keeps the pace (170 vs 133 ms a sample)"
    )


def test_behind_the_pace_with_a_core_kept_busy_auto_moves_to_the_count_that_scores_more():
    """Issue 36's other figure: with one core kept busy, 1 thread scored the most samples (211 against 146 in the
    same time); 'auto' must end there, whatever the encodes alone said."""
    stream = Stream(2, {1: 0.060, 2: 0.058})  # encodes alone: 2 threads no slower
    stream.tick({2: 0.205, 1: 0.142}, count=3 + 2 * threadjudge.TRIAL_ENCODES + 2)
    (switch,) = stream.judge.switches
    assert (switch.before, switch.after) == (2, 1)
    assert switch.reason == (
        "3 samples late within 10 s; 1 thread scores the most samples: no count keeps the pace (142 vs 205 ms a sample)"
    )


def test_the_samples_a_trials_build_slowed_down_are_not_held_against_the_count_in_use():
    """Seen on this repository's proxy of the AVX2-only CPU (fp32, 4 crops, 2 threads: 100 ms a sample, as int8 takes
    there): the 1-thread trial's session took ~1 s to build beside the stream, and the samples meanwhile (240 ms)
    were compared with 1 thread's (165 ms): auto went 2 -> 1 and scored 6 samples/s where 2 threads kept all 10.
    Samples and encodes count from the sample after the session is built."""
    stream = Stream(2, {1: 0.080, 2: 0.050})
    stream.builds = False
    stream.tick(0.105, count=3)  # a little late: a trial of 1 thread is due, its session is building
    assert stream.judge.trial is not None and stream.judge.trial.threads == 1
    stream.speeds = {1: 0.080, 2: 0.120}  # the build takes the CPU the 2 threads' encodes need
    stream.tick({2: 0.240, 1: 0.240}, count=10)
    stream.built, stream.speeds = 1, {1: 0.080, 2: 0.050}  # built
    stream.tick({2: 0.105, 1: 0.165}, count=2 + 2 * threadjudge.TRIAL_ENCODES + 2)
    assert stream.judge.threads == 2 and stream.judge.switches == [], stream.judge.switches
    assert stream.judge.trial is None and "kept 2 threads" in stream.judge.reason, stream.judge.reason


def test_behind_the_pace_fewer_threads_that_keep_it_are_taken():
    stream = Stream(2, {1: 0.040, 2: 0.035})
    stream.tick({2: 0.110, 1: 0.075}, count=3 + 2 * threadjudge.TRIAL_ENCODES + 2)  # 1 thread keeps the 80 ms budget
    (switch,) = stream.judge.switches
    assert (switch.before, switch.after) == (
        2,
        1,
    ) and "1 thread keeps the pace (75 vs 110 ms a sample)" in switch.reason


def test_fewer_threads_are_tried_once_the_pace_is_held_and_kept_when_they_hold_it():
    """Started at 2 threads (start-up made 1 look too slow), the first JUDGE_SAMPLES show the pace held, so
    1 thread is tried in the idle time; it holds the pace: `threads 2 -> 1: 20 vs 36 ms per sample`."""
    stream = Stream(2, {1: 0.018, 2: 0.010})
    stream.tick(0.030, count=threadjudge.JUDGE_SAMPLES - 1)
    assert stream.built is None
    stream.tick(0.030)
    assert stream.steps[-1] == threadjudge.Step(build=1)
    stream.tick(0.030, count=threadjudge.TRIAL_ENCODES + 1)
    (switch,) = stream.judge.switches
    assert str(switch) == "threads 2 -> 1: 20 vs 36 ms per sample (1 thread holds the pace: ~46 ms of a 100 ms tick)"
    assert stream.judge.threads == 1 and max(stream.trial_encodes) == 1 and sum(stream.trial_encodes) == 5
    stream.tick(0.046, count=600)  # at the fewest: nothing more to try while the pace is held
    assert stream.judge.switches == [switch] and stream.built is None
    assert stream.judge.reason == (  # the count's own judgement, and how it came to be used
        "paced at 10 Hz, 2 crops: 1 thread held the pace over 30 samples (0 late; median 46 ms of a 100 ms tick); "
        f"switched 2 -> 1 at t={switch.t:.1f} s: 1 thread holds the pace: ~46 ms of a 100 ms tick"
    )


def test_fewer_threads_that_would_not_hold_the_pace_are_not_kept_and_tried_again_only_later():
    """Samples of 44 ms, of which 2 threads' encodes take 5: 1 thread's 44 ms of encodes fit the idle time
    to be timed, but would make a sample ~83 ms of the 100 ms tick, past HOLD_SHARE."""
    stream = Stream(2, {1: 0.022, 2: 0.0025})
    stream.tick(0.044, count=threadjudge.JUDGE_SAMPLES)
    assert stream.steps[-1] == threadjudge.Step(build=1)
    stream.tick(0.044, count=threadjudge.TRIAL_ENCODES + 1)
    assert stream.judge.threads == 2 and stream.judge.switches == [] and stream.steps[-1].drop
    assert sum(stream.trial_encodes) == threadjudge.TRIAL_ENCODES and max(stream.trial_encodes) == 1
    assert stream.judge.reason == (
        "paced at 10 Hz, 2 crops: kept 2 threads: 1 thread would not hold the pace: ~83 ms of a 100 ms tick "
        "(44 vs 5 ms per sample)"
    )
    stream.tick(0.044, count=int(threadjudge.FEWER_RETRY_S * 10) - 10)
    assert sum(step.build is not None for step in stream.steps) == 1
    stream.tick(0.044, count=20)
    assert sum(step.build is not None for step in stream.steps) == 2


def test_a_trial_encode_runs_only_in_a_tick_with_room_for_it_and_waits_for_its_session():
    """Never more than one encode of the other count a tick, and only where TRIAL_ROOM times its expected
    length is left: samples of 85 ms in a 100 ms tick leave no room for 1 thread's ~40 ms (twice 2 threads'
    20), so the trial of fewer threads gives up after TRIAL_PATIENCE_S without a switch."""
    stream = Stream(2, {1: 0.020, 2: 0.010})
    stream.builds = False  # its session is still being built: nothing to time yet
    stream.tick(0.050, count=threadjudge.JUDGE_SAMPLES + 10)
    assert stream.judge.trial is not None and sum(stream.trial_encodes) == 0
    stream.builds = True
    stream.built = 1
    stream.tick(0.085, count=int(threadjudge.TRIAL_PATIENCE_S * 10) - 15)
    assert sum(stream.trial_encodes) == 0 and stream.judge.threads == 2
    stream.tick(0.085, count=10)
    assert stream.judge.trial is None and stream.judge.switches == []
    assert "1 thread found no idle time in the ticks to be timed" in stream.judge.reason


@settings(max_examples=150, deadline=None)
@given(
    seconds=st.lists(st.floats(min_value=0.001, max_value=0.3), min_size=50, max_size=400),
    speeds=st.tuples(st.floats(min_value=0.001, max_value=0.08), st.floats(min_value=0.001, max_value=0.08)),
    start=st.sampled_from([1, 2]),
)
def test_whatever_the_timings_a_trial_encode_only_runs_where_the_tick_has_room(seconds, speeds, start):
    stream = Stream(start, {1: speeds[0], 2: speeds[1]})
    for sample in seconds:
        trial = stream.judge.trial
        expected = None
        if trial is not None:
            timed, in_use = list(trial.timed), list(stream.judge._encodes)
            expected = (
                float(np.median(timed))
                if timed
                else float(np.median(in_use)) * max(1.0, stream.judge.threads / trial.threads)
            )
        stream.tick(sample)
        if stream.trial_encodes[-1]:
            assert sample + threadjudge.TRIAL_ROOM * expected * 2 <= 0.1 + 1e-12
    assert set(stream.trial_encodes) <= {0, 1}
    assert all(s.before != s.after and {s.before, s.after} == {1, 2} for s in stream.judge.switches)


# -- the encoder's side: sessions built beside the stream, one trial encode a tick ----------------------------


def test_a_trial_never_stalls_the_frame_path_its_session_is_built_beside_it(tiny_folder):
    """Issue 22, item 5: a re-check used to stall the frame path for 0.9-1.7 s (two session builds and
    eight encodes). Now the trial's session is built in a thread of its own while the frame path goes on:
    here its build is held until the test lets it go, and samples keep being encoded and judged meanwhile."""
    clock = FakeClock()
    model = Model(tiny_folder, threads=1)
    side = model.preprocess.size
    batch = np.zeros((2, 3, side, side), np.float32)
    paced, gate, builders = threading.Event(), threading.Event(), []

    def held_build(path, threads):  # start-up's builds go through; a trial's waits for the gate
        if paced.is_set():
            builders.append(threading.current_thread())
            assert gate.wait(timeout=60)
        return session.make_session(path, threads)

    encoder = EncoderSession(_encoder_file(tiny_folder), "auto", batch[:1], clock=clock, build=held_build)
    encoder.timings = (Timing(1, 90.0, 90.0, 1), Timing(2, 30.0, 60.0, 1))  # start-up made 1 look slow
    encoder.pace(Pace(10, 2))
    paced.set()
    assert encoder.threads == 2
    said: list[str] = []
    for _ in range(threadjudge.JUDGE_SAMPLES):  # the pace is held: fewer threads are tried
        clock.now += 0.1
        encoder.run(batch)
        assert encoder.sample_took(0.005, said.append) is None
    assert len(builders) == 1 and builders[0] is not threading.current_thread()
    for _ in range(20):  # the build is held: the stream goes on at 2 threads, nothing timed
        clock.now += 0.1
        encoder.run(batch)
        encoder.sample_took(0.005, said.append)
    assert encoder.threads == 2 and encoder.trial_encodes == 0 and said == []
    gate.set()
    deadline = time.monotonic() + 60
    while encoder._trial_session is None and time.monotonic() < deadline:
        time.sleep(0.01)
    per_tick = []
    for _ in range(threadjudge.TRIAL_ENCODES + 1):
        clock.now += 0.1
        encoder.run(batch)
        before = encoder.trial_encodes
        encoder.sample_took(0.005, said.append)
        per_tick.append(encoder.trial_encodes - before)
    assert per_tick == [1] * threadjudge.TRIAL_ENCODES + [0]  # one trial encode a tick, then the decision
    assert encoder.threads == 1 and len(said) == 1 and said[0].startswith("threads 2 -> 1: ")
    assert " ms per sample (1 thread holds the pace: ~" in said[0]
    assert [s.record()["to"] for s in encoder.switches] == [1] and encoder._trial_session is None
    encoder.pace(Pace(10, 2))  # the next run on this model: its run.json holds only its own switches
    assert encoder.switches == [] and encoder.threads == 1
    single = Model(tiny_folder, threads=1)
    np.testing.assert_array_equal(encoder.run(batch), single._encoder.run(batch))  # same results at 1 thread


def test_the_node_path_reaims_and_reloads_without_a_build_or_a_trial(tiny_folder):
    """Issue 22, item 5: samples were lost right after a ~region re-aim. What the node does (monitor.feed,
    then model.sample_took) through re-aims and a ~reload that adds a region: no session is built and
    nothing is timed on the frame path; the reload restarts the judging at the count in use."""
    from cookstate.runtime.robot.monitor import Monitor

    model = Model(tiny_folder, threads="auto")
    encoder = model._encoder
    builds = []
    build = encoder._build
    encoder._build = lambda path, threads: builds.append(threads) or build(path, threads)
    monitor = Monitor(model, regions=REGIONS[:1], prompts=["melting:b"], rate_hz=10)
    in_use = model.threads
    frame = _frame()
    stamp = 1_000_000_000
    for number in range(40):
        stamp += 100_000_000
        if number in (10, 11, 12):
            monitor.reaim("entire", Region("entire", 20 + number, 15, 180, 170))
        if number == 20:
            monitor.configure([], REGIONS, ["melting:b"])  # ~reload: two regions now
        ticket = monitor.offer(stamp, stamp)
        started = time.monotonic()
        assert monitor.feed(ticket, frame) is not None
        model.sample_took(min(time.monotonic() - started, 0.05))  # on time, as the node measures it
    assert builds == [] and encoder.trial_encodes == 0 and model.threads == in_use
    assert encoder._judge.pace == Pace(10.0, 2) and monitor.stats["scored"] == 40


def test_a_live_run_logs_and_records_each_switch_and_why_it_ends_at_its_count(
    tiny_folder, tmp_path, monkeypatch, capsys
):
    """`cookstate run --live` on a loopback MJPEG camera, with start-up timings (a function of our own)
    that make one thread look too slow, as a busy start-up does: it starts at 2 threads, its samples hold
    the pace, 1 thread is tried in idle time and kept; stderr says so and run.json records it."""
    from cookstate.cli import main

    monkeypatch.setattr(
        session, "_time_encodes", lambda sessions, batch: [Timing(1, 90.0, 90.0, 1), Timing(2, 30.0, 60.0, 1)]
    )
    out = tmp_path / "live"
    regions = [f"--region={r.name}={r.x},{r.y},{r.w},{r.h}" for r in REGIONS]
    with MjpegServer(pot_frames(320, 240, count=10), fps=30) as camera:
        args = ["run", str(tiny_folder), camera.url, "--live", *regions, "--prompt", "melting:b"]
        assert main([*args, "--timeout", "8", "--out", str(out)]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if "threads 2 -> 1" in line]
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "timeout" and meta["samples"] > threadjudge.JUDGE_SAMPLES + threadjudge.TRIAL_ENCODES
    (switch,) = meta["thread_switches"]
    assert switch["from"] == 2 and switch["to"] == 1 and set(switch["ms_per_sample"]) == {"1", "2"}
    # held (the judge's tests pin the wording); on a machine busy enough to make 3 samples late, 1 thread
    # may instead be tried on the samples' own encodes and kept for being faster
    assert switch["reason"].startswith(("1 thread holds the pace: ~", "3 samples late")) and 0 < switch["t"] < 8
    assert len(said) == 1 and said[0].startswith("cookstate: threads 2 -> 1: ")
    assert said[0].endswith(f"ms per sample ({switch['reason']})")
    assert meta["threads"] == 1 and meta["threads_reason"].startswith("paced at 10 Hz, 2 crops: ")
