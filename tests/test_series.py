"""SMA, LA slope, threshold and first crossing against independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.method.recognizer import Recognizer, calibrate
from cookstate.runtime.method.timeseries import Series, first_crossing, la_slope, sma, smoothed, threshold_at


def loop_sma(values, window):
    out = []
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1) : i + 1]
        total = 0.0
        for v in chunk:
            total += v
        out.append(total / len(chunk))
    return out


@pytest.mark.parametrize("window", [1, 3, 10, 50])
def test_sma_matches_a_plain_loop(window):
    values = np.random.default_rng(window).uniform(0, 1, 137)
    assert np.allclose(sma(values, window), loop_sma(list(values), window), rtol=0, atol=1e-12)


@settings(max_examples=400, deadline=None)
@given(
    values=st.lists(
        st.one_of(
            st.floats(0, 1, width=32),  # what P(positive) of float32 scores is
            st.floats(-1e300, 1e300, allow_nan=False),
            st.sampled_from([0.0, -0.0, 5e-324, 1e-310, 2.0**-30, 1.0]),
        ),
        max_size=40,
    ),
    window=st.integers(1, 14),
)
def test_the_bulk_sma_is_the_fsum_of_each_window_bit_for_bit(values, window):
    """sma() sums windows in bulk where that is exact and with fsum elsewhere; either way, each mean is
    the exactly rounded one RollingMean gives, to the last bit and sign (the CSV's repr shows both)."""
    expected = [math.fsum(values[max(0, i - window + 1) : i + 1]) / min(i + 1, window) for i in range(len(values))]
    assert [v.hex() for v in sma(values, window).tolist()] == [v.hex() for v in expected]


def test_sma_before_the_window_is_full_averages_what_there_is():
    assert list(sma([1.0, 3.0, 5.0, 7.0], 3)) == [1.0, 2.0, 3.0, 5.0]


def test_la_slope_equals_polyfit_on_uneven_times():
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.05, 0.2, 300))
    values = 0.3 + 0.002 * t + rng.normal(0, 0.05, t.size)
    assert la_slope(t, values) == pytest.approx(np.polyfit(t, values, 1)[0], rel=1e-9)
    assert la_slope([0.0, 1.0, 2.0], [0.5, 0.5, 0.5]) == 0.0
    with pytest.raises(CookstateError):
        la_slope([1.0, 1.0], [0.2, 0.3])


def test_threshold_is_the_sma_at_the_last_sample_not_after_the_annotation():
    t = [0.0, 0.1, 0.2, 0.3, 0.4]
    values = [0.1, 0.2, 0.3, 0.4, 0.5]
    smoothed_values = sma(values, 2)  # 0.1, 0.15, 0.25, 0.35, 0.45
    assert threshold_at(t, smoothed_values, 0.25) == pytest.approx(0.25)  # sample at 0.2
    assert threshold_at(t, smoothed_values, 0.3) == pytest.approx(0.35)  # exactly at a sample
    assert threshold_at(t, smoothed_values, 0.45) == pytest.approx(0.45)  # within the last sample's interval
    with pytest.raises(CookstateError, match="after the end of the reference"):  # issue 39: not the last, silently
        threshold_at(t, smoothed_values, 9.0)
    with pytest.raises(CookstateError, match="before the first sample"):
        threshold_at(t, smoothed_values, -0.1)


def test_first_crossing_ties_never_reached_first_sample_and_ignore_first():
    t = [0.0, 1.0, 2.0, 3.0]
    assert first_crossing(t, [0.2, 0.5, 0.5, 0.9], 0.5) == 1.0  # equality counts (>=)
    assert first_crossing(t, [0.2, 0.3, 0.4, 0.45], 0.5) is None
    assert first_crossing(t, [0.7, 0.1, 0.1, 0.1], 0.5) == 0.0  # change at the first sample
    assert first_crossing(t, [0.7, 0.1, 0.6, 0.1], 0.5, ignore_first=1.5) == 2.0


def test_calibrating_and_detecting_on_the_reference_gives_back_the_annotation_or_earlier():
    rng = np.random.default_rng(9)
    t = np.arange(0, 30, 0.1)
    values = np.clip(0.3 + 0.02 * t + rng.normal(0, 0.02, t.size), 0, 1)
    series = Series("entire", "vaporization:b", t, values, sma(values, 10))
    recognizer = calibrate(series, annotated=20.0)
    index = int(np.searchsorted(t, 20.0, side="right")) - 1
    assert recognizer.threshold == sma(values, 10)[index]
    detected = recognizer.detect(t, values)
    # plain recomputation: first sample whose loop SMA is >= threshold
    plain = next(tt for tt, s in zip(t, loop_sma(list(values), 10)) if s >= recognizer.threshold)
    assert detected == pytest.approx(plain) and detected <= t[index]


def test_discrete_mode_uses_raw_values():
    t = [0.0, 170.0, 339.0, 510.0, 681.0, 852.0]
    values = [0.2, 0.3, 0.9, 0.35, 0.5, 0.8]
    series = Series("entire", "maillard:b", np.array(t), np.array(values), np.zeros(6))
    recognizer = calibrate(series, annotated=852.0, discrete=True)
    assert recognizer.threshold == 0.8
    assert recognizer.detect(t, values) == 339.0  # the raw spike, which an SMA would smooth away
    assert list(smoothed(values, discrete=True)) == values


def test_online_recognizer_equals_the_batch_computation_bit_for_bit():
    rng = np.random.default_rng(3)
    t = np.arange(0, 20, 0.1)
    values = np.clip(rng.uniform(0, 0.6, t.size) + 0.4 * t / t[-1], 0, 1)  # noisy, rising through 0.58
    recognizer = Recognizer(threshold=0.58, window=10)
    online, events = [], []
    for tt, v in zip(t, values):
        value, event = recognizer.update(tt, v)
        online.append(value)
        if event:
            events.append(event)
    assert online == list(sma(values, 10))
    assert len(events) == 1 and 0 < events[0].t < t[-1]  # it fired, once, part-way through
    assert events[0].t == recognizer.detect(t, values)


def test_a_series_that_starts_high_fires_only_once_a_full_window_is_in():
    """Random weights (or any series that starts high) used to fire at t = 0 on the mean of one sample."""
    t = np.round(np.arange(0, 3, 0.1), 6)
    values = np.r_[[0.9] * 3, [0.2] * 27]  # high for three samples, then low: the SMA falls below 0.5 at 0.5 s
    full, early = Recognizer(threshold=0.5, window=10), Recognizer(threshold=0.5, window=10, full_window=False)
    assert early.detect(t, values) == 0.0  # the old behaviour, one option away
    assert full.detect(t, values) is None  # the first full window's mean (0.41) never reaches 0.5
    rising = np.r_[[0.9] * 30]
    assert full.detect(t, rising) == t[9]  # the 10th sample: the first whose SMA is of 10 samples
    assert Recognizer(threshold=0.5, window=10, discrete=True).detect(t, values) == 0.0  # snapshots: no window


@settings(max_examples=300, deadline=None)
@given(
    values=st.lists(st.floats(0, 1, allow_nan=False), min_size=1, max_size=40),
    window=st.integers(1, 12),
    threshold=st.floats(0, 1, allow_nan=False),
    full_window=st.booleans(),
    discrete=st.booleans(),
)
def test_online_and_offline_detection_agree_with_a_plain_oracle(values, window, threshold, full_window, discrete):
    t = [i / 10 for i in range(len(values))]
    recognizer = Recognizer(threshold=threshold, window=window, full_window=full_window, discrete=discrete)
    online = next((e.t for tt, v in zip(t, values) if (e := recognizer.update(tt, v)[1])), None)
    # oracle: a plain loop that slices each window itself (exactly rounded means, as the definition says)
    span = 1 if discrete else window
    oracle = None
    for i, tt in enumerate(t):
        chunk = values[max(0, i - span + 1) : i + 1]
        if (len(chunk) == span or not full_window) and math.fsum(chunk) / len(chunk) >= threshold:
            oracle = tt
            break
    assert online == recognizer.detect(t, values) == oracle


def test_recognizer_json_round_trip(tmp_path):
    recognizer = Recognizer(
        threshold=0.61, region="entire", prompt="melting:b", window=7, discrete=False, model="abc", box=[1, 2, 3, 4]
    )
    recognizer.save(tmp_path / "r.json")
    import json

    data = json.loads((tmp_path / "r.json").read_text())
    assert {"model", "region", "prompt", "window", "threshold", "discrete"} <= set(data)
    loaded = Recognizer.load(tmp_path / "r.json")
    assert (loaded.threshold, loaded.region, loaded.prompt, loaded.window, loaded.box) == (
        0.61,
        "entire",
        "melting:b",
        7,
        [1, 2, 3, 4],
    )
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(CookstateError, match="lacks"):
        Recognizer.load(tmp_path / "bad.json")


# -- series files: one reader checks the order every consumer assumes ----------------------------------
def _series_file(path, times, pairs=(("a", "p"), ("b", "p"))):
    lines = ["t,region,prompt,p_pos,sma"]
    for i, t in enumerate(times):
        for region, prompt in pairs:
            lines.append(f"{t!r},{region},{prompt},{0.1 + 0.01 * i!r},{0.1 + 0.01 * i!r}")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    ("times", "said"),
    [
        ([0.4, 0.3, 0.2, 0.1, 0.0], r"line 4: a/p t=0.3 goes back from t=0.4 \(line 2\)"),  # reversed
        ([0.0, 0.1, 0.1, 0.2], r"line 6: a/p t=0.1 repeats t=0.1 \(line 4\)"),  # a duplicated frame
        ([0.0, 0.1, 0.2, 0.0], r"line 8: a/p t=0.0 goes back from t=0.2"),  # a stray t=0 at the end
    ],
)
def test_a_series_out_of_order_is_refused_naming_the_line(tmp_path, times, said):
    from cookstate.runtime.stored.seriescsv import read_series

    with pytest.raises(CookstateError, match=said):
        read_series(_series_file(tmp_path / "series.csv", times))


def test_a_series_whose_pairs_are_sampled_at_other_times_is_refused(tmp_path):
    from cookstate.runtime.stored.seriescsv import read_series

    path = _series_file(tmp_path / "series.csv", [0.0, 0.1, 0.2])
    path.write_text(path.read_text().replace("0.1,b,p", "0.15,b,p"))
    with pytest.raises(CookstateError, match=r"line 5: b/p has a sample at t=0.15 where a/p has t=0.1 \(line 4\)"):
        read_series(path)


def test_a_reversed_series_no_longer_calibrates_to_a_wrong_threshold(tmp_path):
    """Before the check, a reversed file calibrated at 0.2 s to the last row's SMA; now it is refused, and
    the same rows in order give the SMA at 0.2 s."""
    from cookstate.runtime.stored.experiment import recognizer_from_table
    from cookstate.runtime.stored.seriescsv import read_series

    good = read_series(_series_file(tmp_path / "good.csv", [0.0, 0.1, 0.2, 0.3, 0.4]))
    assert recognizer_from_table(good, 0.2, "a", "p", window=1).threshold == pytest.approx(0.12)
    with pytest.raises(CookstateError, match="must increase"):
        read_series(_series_file(tmp_path / "bad.csv", [0.4, 0.3, 0.2, 0.1, 0.0]))


def test_a_last_frame_cut_short_is_dropped_like_a_cut_last_line(tmp_path, capsys):
    from cookstate.runtime.stored.seriescsv import read_series

    path = _series_file(tmp_path / "series.csv", [0.0, 0.1, 0.2])
    path.write_text(path.read_text() + "0.3,a,p,0.5,0.5\n")  # one of the frame's two rows, then the disk was full
    table = read_series(path)
    assert [len(s.t) for s in table.series.values()] == [3, 3]
    assert "incomplete last frame" in capsys.readouterr().err


def test_calibrate_warns_when_the_annotation_falls_before_a_full_window_and_detect_can_undo_it(tmp_path):
    from conftest import cli_in_process

    series = _series_file(tmp_path / "series.csv", [round(0.1 * i, 6) for i in range(40)], pairs=(("pot", "p"),))
    early = cli_in_process("calibrate", series, "--at", "0.4", "--region", "pot", "--out", tmp_path / "early.json")
    assert early.returncode == 0, early.stderr
    assert "falls before the reference's first full window of 10 samples (t=0.90 s)" in early.stderr
    assert "only 5 samples" in early.stderr
    late = cli_in_process("calibrate", series, "--at", "2.0", "--region", "pot", "--out", tmp_path / "late.json")
    assert late.returncode == 0 and "full window" not in late.stderr
    # the series rises from the first sample, so the early threshold (mean of 5) is reached only at the 10th
    # sample with a full window, and at the 5th without
    full = cli_in_process("detect", tmp_path / "early.json", series, "--json")
    partial = cli_in_process("detect", tmp_path / "early.json", series, "--json", "--no-full-window")
    assert full.returncode == 0 and partial.returncode == 0, full.stderr + partial.stderr
    import json

    assert json.loads(full.stdout)["t"] == 0.9
    assert json.loads(partial.stdout)["t"] == 0.4
