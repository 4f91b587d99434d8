"""Monitor (what the ROS node adapts) and StampClock, without ROS: arming, pausing, re-aiming, stamps."""

from __future__ import annotations

import math
import threading
import time
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cookstate.runtime.base.errors import CookstateError, UndecodableImage
from cookstate.runtime.frames.ticks import (
    ON_TICK_SHARE_OF_FRAME,
    UNDECODABLE_IN_A_ROW,
    Sampler,
    StampClock,
    UndecodableFrames,
)
from cookstate.runtime.method.recognizer import Recognizer
from cookstate.runtime.robot.monitor import Monitor
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region
from cookstate.runtime.view.debugview import draw_overlay

EPOCH = 1_765_000_000 * 10**9
FRAME = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def model(tiny_folder):
    return Model(tiny_folder)


def monitor_with(model, threshold=0.0, ignore_first=0.0):
    """full_window off: a threshold of 0 fires on the first sample, which these tests of arming rely on."""
    recognizer = Recognizer(
        threshold=threshold,
        region="pot",
        prompt="melting:b",
        box=[10, 10, 200, 150],
        ignore_first=ignore_first,
        full_window=False,
    )
    return Monitor(model, [recognizer], [], ["vaporization:b"], rate_hz=10, window=10)


def test_events_carry_the_positive_sentence(model):
    monitor = monitor_with(model)
    sample = monitor.feed(monitor.offer(EPOCH, 0), FRAME)
    assert [e.positive for e in sample.events] == [model.prompt_sentences("melting:b").positive]
    assert sample.scores.prompts == ("vaporization:b", "melting:b") and sample.sma.shape == (1, 2)


def test_a_frame_offered_before_start_stop_or_reload_is_not_scored_after_it(model):
    monitor = monitor_with(model, ignore_first=3.0)
    for control in (monitor.arm, monitor.pause, lambda: monitor.configure(monitor.recognizers, [], [])):
        monitor.arm()
        monitor.offer(EPOCH, 0)
        late = monitor.offer(EPOCH + 5 * 10**9, 0)  # t = 5 s of the old arming
        control()
        assert monitor.feed(late, FRAME) is None
    monitor.arm()
    first = monitor.feed(monitor.offer(EPOCH + 9 * 10**9, 0), FRAME)
    assert first.t == 0.0 and first.events == []  # t restarted: ignore_first holds again


def belonging_good_frames(times: list[Fraction], rate: Fraction, bad: set[int]) -> list[int]:
    """The oracle of every source (test_sampling.belonging_frames) with bad frames: for each tick k / rate up
    to the last frame, the first frame at or after it that decodes; each such frame once."""
    kept: list[int] = []
    for k in range(int(times[-1] * rate) + 1):
        first = next((i for i, t in enumerate(times) if t >= k / rate and i not in bad), None)
        if first is not None and first not in kept:
            kept.append(first)
    return kept


def _decoder(number: int, bad: set[int], decoded: list[int]):
    def decode():
        decoded.append(number)
        if number in bad:
            raise UndecodableImage("not a JPEG")
        return np.full((4, 4, 3), number % 256, np.uint8)

    return decode


@settings(max_examples=200, deadline=None)
@given(
    camera=st.sampled_from([(30, 10), (30, 15), (25, 10), (15, 10), (30, 4)]),
    frames=st.integers(2, 90),
    bad=st.sets(st.integers(0, 89), max_size=20),
)
def test_the_monitor_keeps_the_frames_every_source_keeps_when_some_do_not_decode(model, camera, frames, bad):
    """The node's rule is the Sampler's (the one of bags, files, live sources): a frame on a tick that does not
    decode leaves the tick to the next frame. Checked against the oracle on exact times and against a bag's
    own Sampler on the same stamps; each kept frame's image rides on its ticket."""
    fps, rate = camera
    times = [Fraction(k, fps) for k in range(frames)]
    stamps = [EPOCH + round(t * 10**9) for t in times]
    monitor = Monitor(model, [], [Region("pot", 0, 0, 4, 4)], ["melting:b"], rate_hz=rate)
    monitor._undecodable = UndecodableFrames("topic /t", warn=lambda _: None)  # as the node hands it over
    decoded: list[int] = []
    node = []
    for number, stamp in enumerate(stamps):
        ticket = monitor.offer(stamp, 0, _decoder(number, bad, decoded))
        if ticket is not None:
            assert ticket.image[0, 0, 0] == number % 256 and ticket.t == pytest.approx(float(times[number]), abs=1e-6)
            node.append(number)
    bag = Sampler(StampClock(rate), UndecodableFrames("bag", warn=lambda _: None))
    offline = [
        n for n, s in enumerate(stamps) if bag.sample(bag.ticks.time_of(s, 0), str(n), _decoder(n, bad, [])) is not None
    ]
    assert node == offline == belonging_good_frames(times, Fraction(rate), bad)
    assert monitor.stats["ticks"] == len(node) and monitor.stats["undecodable"] == len(bad & set(decoded))


def test_the_issues_stream_a_bad_frame_at_0_1_s_leaves_its_tick_to_the_next_frame(model):
    """30 fps at 10 Hz, the frame at 0.1 s bad: ticks on frames 0, 4, 6, 9, 12 (the node used to take 0, 6, 9,
    12: the bad frame took its tick at the offer and dropped it when the decode failed)."""
    monitor = Monitor(model, [], [Region("pot", 0, 0, 4, 4)], ["melting:b"], rate_hz=10)
    kept = [n for n in range(13) if monitor.offer(EPOCH + round(n * 10**9 / 30), 0, _decoder(n, {3}, [])) is not None]
    assert kept == [0, 4, 6, 9, 12]


def test_frames_that_do_not_decode_meet_the_bad_frame_policy_of_every_source(model):
    """The node's policy, handed to its Monitor: an undecodable frame on a tick is skipped (not a tick), warned
    about once; a frame that decodes breaks the run of bad ones; UNDECODABLE_IN_A_ROW in a row end it, naming
    the topic."""
    warnings = []
    policy = UndecodableFrames("topic /camera/image", warn=warnings.append)
    recognizer = Recognizer(threshold=2.0, region="pot", prompt="melting:b", box=[10, 10, 200, 150])
    monitor = Monitor(model, [recognizer], [], [], rate_hz=10, window=10, undecodable=policy)
    stamps = iter(range(EPOCH, EPOCH + 10**12, 10**8))
    bad, good = _decoder(1, {1}, []), _decoder(2, {1}, [])
    for _ in range(UNDECODABLE_IN_A_ROW - 1):
        assert monitor.offer(next(stamps), 0, bad) is None
    assert monitor.offer(next(stamps), 0, good) is not None  # decoded: the bad ones in a row start again
    for _ in range(UNDECODABLE_IN_A_ROW - 1):
        monitor.offer(next(stamps), 0, bad)
    with pytest.raises(CookstateError, match=rf"topic /camera/image: its last {UNDECODABLE_IN_A_ROW} frames in a row"):
        monitor.offer(next(stamps), 0, bad)
    assert policy.count == 2 * UNDECODABLE_IN_A_ROW - 1 == monitor.stats["undecodable"]
    assert monitor.stats["ticks"] == 1 and monitor.stats["dropped"] == {}  # a bad frame is no tick
    assert len(warnings) == 1 and warnings[0].startswith("topic /camera/image: frame stamped")


def test_stamps_that_jump_back_restart_t_and_small_jitter_is_dropped(model):
    monitor = monitor_with(model, threshold=2.0)
    kept = [monitor.offer(EPOCH + k * 10**8, 0) for k in range(5)]
    assert [k.t for k in kept] == pytest.approx([0, 0.1, 0.2, 0.3, 0.4])
    assert monitor.offer(EPOCH + 3 * 10**8, 0) is None and monitor.clock.backwards == 1  # jitter: dropped
    replay = monitor.offer(EPOCH - 10 * 10**9, 0)  # the recording played again, without ~start
    assert replay is not None and replay.t == 0.0 and monitor.clock.restarts == 1
    assert monitor.offer(EPOCH - 10 * 10**9 + 10**8, 0).t == pytest.approx(0.1)


def test_zero_stamps_use_arrival_time_and_are_dropped_on_a_stamped_topic(model):
    monitor = monitor_with(model)
    assert monitor.offer(0, 7 * 10**9).t == 0.0 and monitor.clock.clock == "receive time"
    assert monitor.offer(0, 7 * 10**9 + 10**8).t == pytest.approx(0.1)
    monitor.arm()  # the clock is chosen again per arming
    assert monitor.offer(EPOCH, 1).t == 0.0 and monitor.clock.clock == "header.stamp"
    assert monitor.offer(0, EPOCH) is None and monitor.clock.zero_stamps == 1


def test_a_region_reaimed_outside_the_frame_is_refused_and_the_old_box_kept(model):
    monitor = monitor_with(model)
    monitor.feed(monitor.offer(EPOCH, 0), FRAME)
    with pytest.raises(CookstateError, match="outside"):
        monitor.reaim("pot", Region("pot", 200, 100, 300, 300))
    with pytest.raises(CookstateError):
        monitor.reaim("pot", Region("pot", 0, 0, 200, 2))  # thinner than the aspect bound
    with pytest.raises(CookstateError, match="no region 'lid'"):
        monitor.reaim("lid", Region("lid", 0, 0, 50, 50))
    assert monitor.regions[0].box == [10, 10, 200, 150]
    monitor.reaim("pot", Region("pot", 100, 70, 120, 100))
    assert monitor.regions[0].box == [100, 70, 120, 100] and monitor.recognizers[0].box == [100, 70, 120, 100]
    sample = monitor.feed(monitor.offer(EPOCH + 10**8, 0), FRAME)
    expected = model.score(FRAME, [Region("pot", 100, 70, 120, 100)], ["vaporization:b", "melting:b"]).p_pos
    assert np.array_equal(sample.scores.p_pos, expected)


def test_a_bad_configuration_keeps_the_working_one(model):
    monitor = monitor_with(model)
    before = monitor.watcher
    with pytest.raises(CookstateError):
        monitor.configure([Recognizer(threshold=0.5, region="pot", prompt="nope:x", box=[0, 0, 10, 10])], [])
    assert monitor.watcher is before


def test_a_sample_keeps_what_it_was_scored_with_when_start_comes_before_it_is_drawn(model):
    """The node's interleaving: a frame scored, then ~start (and the next frame, which clears the SMAs),
    then the first frame's ~debug_image drawn. It is drawn as it was scored (it used to raise TypeError:
    the watcher's SMAs were None by then)."""

    for recognizers in ([], [Recognizer(threshold=0.0, region="pot", prompt="melting:b", box=[10, 10, 200, 150])]):
        monitor = Monitor(model, recognizers, [Region("pot", 10, 10, 200, 150)], ["vaporization:b"], rate_hz=10)
        sample = monitor.feed(monitor.offer(EPOCH, 0), FRAME)
        drawn, sma = draw_overlay(FRAME, sample.drawing), sample.sma.copy()
        monitor.arm()
        monitor.feed(monitor.offer(EPOCH + 10**8, 0), FRAME[::-1].copy())
        assert np.array_equal(draw_overlay(FRAME, sample.drawing), drawn)
        assert np.array_equal(sample.sma, sma)


class SlowModel(Model):
    """An encoder that takes 0.5 s (a big model on a busy robot PC) and a pace that builds a session for 0.5 s."""

    def encode(self, *args, **kwargs):  # what a Watcher calls for each frame
        time.sleep(0.5)
        return super().encode(*args, **kwargs)

    def pace(self, rate_hz, crops=1):
        if getattr(self, "slow_pace", False):
            time.sleep(0.5)
        return super().pace(rate_hz, crops)


def test_control_calls_do_not_wait_for_an_encode_or_a_session_build(tiny_folder):
    slow = SlowModel(tiny_folder)
    monitor = Monitor(slow, [], [Region("pot", 10, 10, 200, 150)], ["melting:b"], rate_hz=10)
    ticket = monitor.offer(EPOCH, 0)
    scoring = threading.Thread(target=lambda: results.append(monitor.feed(ticket, FRAME)))
    results, offered = [], []
    scoring.start()
    time.sleep(0.1)  # inside the encode
    for control in (
        monitor.arm,
        lambda: monitor.reaim("pot", Region("pot", 20, 20, 100, 100)),
        lambda: offered.append(monitor.offer(EPOCH + 10**8, 0)),
        monitor.pause,
        monitor.arm,
    ):
        began = time.perf_counter()
        control()
        assert time.perf_counter() - began < 0.05
    scoring.join()
    assert results == [None]  # re-armed while it was scored: not published as the new arming's
    assert monitor.feed(offered[0], FRAME) is None  # offered before the pause
    assert monitor.stats["dropped"] == {
        "re-armed, paused or reloaded while it was scored": 1,
        "re-armed, paused or reloaded before it was scored": 1,
    }

    slow.slow_pace = True
    reload = threading.Thread(target=lambda: monitor.configure([], [Region("pot", 10, 10, 200, 150)], ["melting:b"]))
    reload.start()
    time.sleep(0.1)  # inside the session build
    began = time.perf_counter()
    monitor.arm()
    ticket = monitor.offer(EPOCH + 5 * 10**8, 0)
    assert time.perf_counter() - began < 0.05
    reload.join()
    assert monitor.feed(ticket, FRAME) is None  # offered before the reload took effect
    assert monitor.stats["ticks"] == monitor.stats["scored"] + sum(monitor.stats["dropped"].values())


@settings(max_examples=300, deadline=None)
@given(
    steps=st.lists(st.integers(min_value=-300_000_000, max_value=300_000_000), min_size=1, max_size=80),
    rate=st.sampled_from([2.0, 10.0, 30.0]),
)
def test_the_clock_keeps_one_frame_per_tick_whatever_the_stamps_do(steps, rate):
    """Stamps that wander back and forth (jitter, no restarts): kept frames take strictly increasing ticks, and
    a dropped frame is either behind the last kept one or in an interval already served. A frame takes the tick
    its stamp lies in, or the next where it lies up to ON_TICK_SHARE_OF_FRAME of a tick before it."""
    clock = StampClock(rate)
    stamps = EPOCH + np.cumsum(steps)
    last_kept, last_lowest, last_highest = None, -1, -1  # the ticks the last kept frame may have taken
    for stamp in stamps:
        t = clock.offer(int(stamp), 0)
        moment = (int(stamp) - int(stamps[0])) / 1e9
        lowest = math.floor((moment + 1e-6) * rate)
        highest = math.floor((moment + 1e-6) * rate + ON_TICK_SHARE_OF_FRAME)
        if t is not None:
            assert highest > last_lowest and t == pytest.approx(moment, abs=1e-6)
            last_kept, last_lowest, last_highest = int(stamp), lowest, highest
        else:
            assert int(stamp) < last_kept or lowest <= last_highest


def test_the_pace_says_the_scored_rate_and_the_time_the_window_spans(model):
    """Ticks at 10 Hz, every fifth scored (the others overwritten, as on a slow PC): after a period of stamps
    the pace reads 2 Hz and a 10-sample SMA spanning 5 s, behind; scoring every tick again reads 10 Hz and 1 s;
    ~start forgets what was measured."""
    monitor = Monitor(model, [], [Region("pot", 0, 0, 64, 64)], ["melting:b"], rate_hz=10, window=10)
    image = FRAME[:64, :64].copy()
    assert monitor.pace()["scored_hz"] is None and not monitor.pace()["behind"]
    k = 0
    for _ in range(60):  # 6 s of ticks
        ticket = monitor.offer(EPOCH + k * 10**8, 0)
        if k % 5 == 0:
            monitor.feed(ticket, image)
        else:
            monitor.drop("overwritten by a newer frame before it was scored")
        k += 1
    pace = monitor.pace()
    assert pace["scored_hz"] == 2.0 and pace["ticks_hz"] == 10.0 and pace["window_spans_s"] == 5.0
    assert pace["behind"] and monitor.stats["pace"] == pace
    for _ in range(50):  # 5 s at pace
        monitor.feed(monitor.offer(EPOCH + k * 10**8, 0), image)
        k += 1
    pace = monitor.pace()
    assert pace["scored_hz"] == 10.0 and pace["window_spans_s"] == 1.0 and not pace["behind"]
    monitor.arm()
    assert monitor.pace()["scored_hz"] is None


def test_the_pace_forgets_the_stamps_of_before_a_clock_restart(model):
    """60 s at pace, then the stamps restart (a bag played again, sim time reset) and only 2 Hz come and are
    scored: the pace reads 2 Hz and behind, not the ticks of the run before the restart (it read 22.2 Hz)."""
    monitor = Monitor(model, [], [Region("pot", 0, 0, 64, 64)], ["melting:b"], rate_hz=10, window=10)
    image = FRAME[:64, :64].copy()
    for k in range(600):  # 60 s at pace
        monitor.feed(monitor.offer(EPOCH + k * 10**8, 0), image)
    assert monitor.pace()["scored_hz"] == 10.0
    late = monitor.offer(EPOCH + 600 * 10**8, 0)  # taken before the restart, scored after its first tick
    for k in range(13):  # the clock restarts: 6 s of frames at 2 Hz, each scored
        monitor.feed(monitor.offer(EPOCH + k * 5 * 10**8, 0), image)
        if k == 0:
            monitor.feed(late, image)
    assert monitor.clock.restarts == 1
    pace = monitor.pace()
    assert pace["ticks_hz"] == 2.0 and pace["scored_hz"] == 2.0 and pace["behind"], pace


def test_an_unwatched_region_is_not_encoded_when_asked_and_its_sma_starts_afresh(model):
    """skip_unwatched: the region no recogniser watches is not encoded (the encoder sees one crop), its scores
    are NaN, the watched region's are what a full encode gives; encoded again, its SMA restarts from that
    sample rather than averaging in samples from before the gap."""
    pot, lid = Region("pot", 10, 10, 200, 150), Region("lid", 100, 60, 120, 100)
    recognizer = Recognizer(threshold=2.0, region="pot", prompt="melting:b", box=pot.box)
    monitor = Monitor(model, [recognizer], [pot, lid], [], rate_hz=10)
    crops = []
    encode = model.encode
    model.encode = lambda frame, regions: crops.append([r.name for r in regions]) or encode(frame, regions)
    try:
        first = monitor.feed(monitor.offer(EPOCH, 0), FRAME)
        skipped = monitor.feed(monitor.offer(EPOCH + 10**8, 0), FRAME[::-1].copy(), skip_unwatched=True)
        assert monitor.regions_encoded == ["pot"]
        again = monitor.feed(monitor.offer(EPOCH + 2 * 10**8, 0), FRAME)
    finally:
        del model.encode
    assert crops == [["pot", "lid"], ["pot"], ["pot", "lid"]] and monitor.regions_encoded == ["pot", "lid"]
    full = model.score(FRAME[::-1].copy(), [pot, lid], ["melting:b"]).p_pos
    assert skipped.scores.p_pos[0, 0] == full[0, 0] and math.isnan(skipped.scores.p_pos[1, 0])
    assert math.isnan(skipped.sma[1, 0]) and skipped.sma[0, 0] == pytest.approx(
        (first.scores.p_pos[0, 0] + full[0, 0]) / 2
    )
    assert again.sma[1, 0] == again.scores.p_pos[1, 0]  # a fresh mean: the sample before the gap is forgotten
