"""Monitor (what the ROS node adapts) and StampClock, without ROS: arming, pausing, re-aiming, stamps."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cookstate.runtime.errors import CookstateError
from cookstate.runtime.model import Model
from cookstate.runtime.monitor import Monitor
from cookstate.runtime.overlay import draw_overlay
from cookstate.runtime.preprocess import Region
from cookstate.runtime.recognizer import Recognizer
from cookstate.runtime.sampling import ON_TICK_SHARE_OF_FRAME, UNDECODABLE_IN_A_ROW, StampClock, UndecodableFrames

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


def test_frames_that_do_not_decode_meet_the_bad_frame_policy_of_every_source(model):
    """The node's policy, handed to its Monitor: each undecodable kept frame is a dropped tick, warned about
    once; a good frame breaks the run of bad ones; UNDECODABLE_IN_A_ROW in a row end it, naming the topic."""
    warnings = []
    policy = UndecodableFrames("topic /camera/image", warn=warnings.append)
    recognizer = Recognizer(threshold=2.0, region="pot", prompt="melting:b", box=[10, 10, 200, 150])
    monitor = Monitor(model, [recognizer], [], [], rate_hz=10, window=10, undecodable=policy)
    stamp = EPOCH
    for _ in range(UNDECODABLE_IN_A_ROW - 1):
        monitor.offer(stamp, 0)
        monitor.skip_undecodable(f"stamped {stamp / 1e9:.3f}", "not a JPEG")
        stamp += 10**8
    monitor.decoded()  # a frame that decoded: the bad ones in a row start again from none
    for _ in range(UNDECODABLE_IN_A_ROW - 1):
        monitor.skip_undecodable("x", "not a JPEG")
    with pytest.raises(CookstateError, match=rf"topic /camera/image: its last {UNDECODABLE_IN_A_ROW} frames in a row"):
        monitor.skip_undecodable("x", "not a JPEG")
    assert policy.count == 2 * UNDECODABLE_IN_A_ROW - 1 == monitor.stats["dropped"]["undecodable"]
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
