"""The tick rule at every clock's resolution: the frame that belongs to a tick is kept, however coarsely
its time was stamped (Matroska's milliseconds, MPEG-TS's 90 kHz, µs, ns)."""

from __future__ import annotations

import math
from fractions import Fraction

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cookstate.runtime.base.errors import UndecodableImage
from cookstate.runtime.frames.sources import VideoSource
from cookstate.runtime.frames.ticks import CameraTicks, Sampler, StampClock, TickRule, UndecodableFrames

CLOCKS = [Fraction(1, 1000), Fraction(1, 90_000), Fraction(1, 1_000_000), Fraction(1, 1_000_000_000)]


def belonging_frames(true_times: list[Fraction], rate: Fraction) -> list[int]:
    """The oracle, on exact true times: for each tick k / rate up to the last frame, the first frame at or
    after it; each such frame once."""
    kept = []
    for k in range(int(true_times[-1] * rate) + 1):
        first = next((i for i, t in enumerate(true_times) if t >= k / rate), None)
        if first is not None and first not in kept:
            kept.append(first)
    return kept


@st.composite
def stamped_frames(draw):
    """True frame times, the stamps a clock of resolution `unit` gives them (rounded or truncated to it), the
    rate and the clock. No true time lies within two units before a tick: there no clock of that resolution
    can tell whether the frame came before the tick or on it, so neither answer is wrong."""
    unit = draw(st.sampled_from(CLOCKS))
    rate = Fraction(draw(st.sampled_from([1.0, 2.5, 7.0, 10.0, 15.0, 29.97, 30.0, 60.0])))
    gaps = draw(st.lists(st.integers(min_value=6, max_value=int(Fraction(1, 2) / unit)), min_size=1, max_size=50))
    true_times = []
    t = Fraction(0)
    for gap in gaps:
        t += gap * unit + draw(st.integers(0, 999)) * unit / 1000  # true times off the clock's grid
        tick = math.ceil(t * rate) / rate  # the next tick at or after t
        if tick - 2 * unit <= t < tick:
            t = tick  # a frame this close to a tick is taken as on it
        true_times.append(t)
    truncate = draw(st.booleans())
    stamps = [(math.floor(t / unit) if truncate else round(t / unit)) * unit for t in true_times]
    return [Fraction(0), *true_times], [0.0, *(float(s) for s in stamps)], rate, unit


@settings(max_examples=400, deadline=None)
@given(stamped_frames())
def test_the_tick_rule_keeps_the_frame_that_belongs_to_each_tick_at_any_clock_resolution(case):
    true_times, stamps, rate, unit = case
    rule = TickRule(float(rate), float(unit))
    assert [i for i, s in enumerate(stamps) if rule.keep(s)] == belonging_frames(true_times, rate)


@pytest.mark.parametrize("unit", [1e-3, 1 / 90_000, 1e-6])
def test_a_files_clock_is_learnt_from_its_frame_times(unit):
    """30 fps at 30 Hz: each frame stamped at its clock's resolution (rounded) is kept on its own tick."""
    stamps = [round(k / 30 / unit) * unit for k in range(90)]
    rule = TickRule(30.0)
    assert all(rule.keep(s) for s in stamps)
    assert rule.resolution_s == unit


@settings(max_examples=300, deadline=None)
@given(
    fps=st.sampled_from([5.0, 15.0, 25.0, 29.97, 30.0, 60.0]),
    frames_per_tick=st.integers(1, 6),
    jitter=st.lists(st.floats(-0.1, 0.1), min_size=2, max_size=80),
    stamped_by=st.sampled_from(["arrival", "ros header"]),
)
def test_a_cameras_jittered_frames_keep_every_nth_frame(fps, frames_per_tick, jitter, stamped_by):
    """A camera at a multiple of the rate: its frames come on the ticks, each a tenth of a frame early or late
    (the machine's scheduling, as a live frame's arrival or a driver's header stamp has it). The oracle: every
    n-th frame from the first, as the camera took them; a rule that let the jitter decide would take the next
    frame whenever the one on a tick came a hair early."""
    moments = [1000.0 + (number + shift) / fps for number, shift in enumerate(jitter)]
    rate, kept = fps / frames_per_tick, []
    if stamped_by == "arrival":  # a live source: t = 0 is the first sample
        rule = CameraTicks(rate)
        for number, moment in enumerate(moments):
            rule.saw(moment)
            if rule.keep(moment - moments[0]):
                kept.append(number)
    else:
        clock = StampClock(rate)
        stamps = [1_700_000_000_000_000_000 + round(moment * 1e9) for moment in moments]
        kept = [number for number, stamp in enumerate(stamps) if clock.offer(stamp, 0) is not None]
    assert kept == list(range(0, len(moments), frames_per_tick))


def write_video(path, frames=100, fps=30, fourcc="MJPG"):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (64, 48))
    assert writer.isOpened()
    for index in range(frames):
        writer.write(np.full((48, 64, 3), index * 2, np.uint8))
    writer.release()
    return path


@pytest.mark.parametrize("name, fourcc", [("clip.mkv", "MJPG"), ("clip.webm", "VP80")])
def test_a_container_with_millisecond_clocks_keeps_every_frame_its_ticks_own(tmp_path, name, fourcc):
    video = write_video(tmp_path / name, fourcc=fourcc)
    capture = cv2.VideoCapture(str(video))
    stamps = []
    while capture.grab():
        stamps.append(capture.get(cv2.CAP_PROP_POS_MSEC))
    capture.release()
    assert stamps[1:4] == [33.0, 67.0, 100.0]  # the container really keeps milliseconds
    for rate, spacing_ms in ((30, (33, 34)), (15, (66, 67)), (10, (100, 100))):
        with VideoSource(video, rate_hz=rate) as source:
            frames = list(source)
            assert len(frames) == source.expected_samples() == math.ceil(100 * rate / 30)
        gaps = np.round(np.diff([f.t for f in frames]) * 1000).astype(int)
        assert spacing_ms[0] <= gaps.min() and gaps.max() <= spacing_ms[1]
        assert [f.index for f in frames] == list(range(0, 100, 30 // rate))


def test_the_sampler_decodes_only_due_frames_and_a_bad_one_leaves_its_tick_to_the_next():
    """What every source does with its frames, in one place: the tick rule first (an unkept frame is never
    decoded), then the bad-frame policy (a due frame that does not decode is skipped, counted, warned about
    once, and the next frame takes its tick)."""
    decoded, warnings = [], []

    def decode(number: int):
        def run():
            decoded.append(number)
            if number in (3, 4):
                raise UndecodableImage("not a JPEG")
            return np.full((2, 2, 3), number, np.uint8)

        return run

    sampler = Sampler(TickRule(10.0), UndecodableFrames("test frames", warn=warnings.append))
    kept = {n: sampler.sample(n / 30, str(n), decode(n)) for n in range(10)}  # 30 fps at 10 Hz
    assert [n for n, image in kept.items() if image is not None] == [0, 5, 6, 9]
    assert decoded == [0, 3, 4, 5, 6, 9]  # frames 1, 2, 7 and 8 lie between ticks: not decoded
    assert kept[5][0, 0, 0] == 5 and sampler.undecodable.count == 2 and len(warnings) == 1
