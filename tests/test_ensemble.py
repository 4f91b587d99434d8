"""A weighted prompt ensemble runs wherever a recogniser runs: detect on a video and on a stored run, `run
--recognizer`, the ROS 1 node (against a real roscore), and calibrate on its series. Random weights: these
tests prove the machinery (same events everywhere), never recognition."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import cli, cli_in_process, make_video

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.method.ensemble import Ensemble
from cookstate.runtime.method.recognizer import Recognizer
from cookstate.runtime.stored.embeddingfile import Embeddings
from cookstate.runtime.stored.weightedruns import calibrate_recognizer, recognizer_series
from cookstate.runtime.towers.scoring import TextSide

ENTIRE = "entire=20,10,280,220"
MEMBERS = {"melting:b": (0.5, 0.2), "vaporization:b": (0.3, 0.5), "denaturation:a": (0.2, 0.3)}


def _ensemble(folder) -> Ensemble:
    text = TextSide.open(folder)
    return Ensemble.from_json(
        [
            {"prompt": name, "positive": text.prompt_sentences(name).positive}
            | {"negative": text.prompt_sentences(name).negative, "w_positive": w_pos, "w_negative": w_neg}
            for name, (w_pos, w_neg) in MEMBERS.items()
        ]
    )


@pytest.fixture(scope="module")
def stored(tmp_path_factory, untrained_tiny_folder):
    """A 3 s video, its stored run (one pair scored beside: the members are not), and an ensemble recogniser
    whose threshold fires part-way, at the median of its SMA."""
    folder = tmp_path_factory.mktemp("ensemble")
    video = make_video(folder / "pot.avi", seconds=3.0, fps=30, seed=11)
    result = cli_in_process(
        "run", untrained_tiny_folder, video, "--region", ENTIRE, "--prompt", "maillard:a", "--out", folder / "run"
    )
    assert result.returncode == 0, result.stderr
    run = Embeddings.load(folder / "run")
    probe = Recognizer(
        threshold=0.0, region="entire", ensemble=_ensemble(untrained_tiny_folder), box=[20, 10, 280, 220]
    )
    series = recognizer_series(run, TextSide.open(untrained_tiny_folder), probe)
    assert np.ptp(series.sma[9:]) > 0, "the ensemble's SMA must move for a threshold to fire part-way"
    threshold = float(np.median(series.sma[9:]))
    path = folder / "ensemble.json"
    Recognizer(**{**probe.to_json(), "threshold": threshold, "model_dir": str(untrained_tiny_folder)}).save(path)
    return {"video": video, "run": folder / "run", "recognizer": path, "series": series, "threshold": threshold}


def test_an_ensemble_file_round_trips_and_bad_weights_are_refused_naming_the_file(stored, tmp_path):
    recognizer = Recognizer.load(stored["recognizer"])
    assert recognizer.ensemble is not None and recognizer.prompt == recognizer.ensemble.label
    assert [m.prompt for m in recognizer.ensemble.members] == list(MEMBERS)
    data = json.loads(stored["recognizer"].read_text())
    data["ensemble"][0]["w_positive"] = 0.9  # the positives now sum to 1.4
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(CookstateError, match=rf"recognizer {bad}: .*w_positive weights must be >= 0 and sum to 1"):
        Recognizer.load(bad)
    data["ensemble"][0] |= {"w_positive": 0.5, "colour": "red"}
    bad.write_text(json.dumps(data))
    result = cli_in_process("detect", bad, stored["run"])
    assert result.returncode == 2 and "colour" in result.stderr and "Traceback" not in result.stderr


def test_a_single_member_of_weight_one_is_its_pairs_own_series(stored, untrained_tiny_folder):
    """The form generalises a pair: one member, weights 1, gives that pair's P(positive) to float32 precision
    (the pair's is computed in float32, the ensemble's in float64)."""
    run = Embeddings.load(stored["run"])
    text = TextSide.open(untrained_tiny_folder)
    pair = text.prompt_sentences("maillard:a")
    one = Ensemble.from_json([{"prompt": "maillard:a", "positive": pair.positive, "negative": pair.negative,
                               "w_positive": 1.0, "w_negative": 1.0}])  # fmt: skip
    series = recognizer_series(run, text, Recognizer(threshold=0.0, region="entire", ensemble=one))
    from cookstate.runtime.stored.seriescsv import read_series

    recorded = read_series(stored["run"]).get("entire", "maillard:a")
    assert series.p_pos == pytest.approx(recorded.p_pos, rel=1e-5)


def test_detect_on_video_and_stored_run_and_run_recognizer_give_the_same_event(stored, untrained_tiny_folder, tmp_path):
    on_video = cli("detect", stored["recognizer"], stored["video"], "--json")
    on_run = cli("detect", stored["recognizer"], stored["run"], "--json")
    assert on_video.returncode == 0, on_video.stderr
    assert on_run.returncode == 0, on_run.stderr
    video_t, run_t = json.loads(on_video.stdout)["t"], json.loads(on_run.stdout)["t"]
    expected = next(
        t
        for k, (t, v) in enumerate(zip(stored["series"].t, stored["series"].sma))
        if k >= 9 and v >= stored["threshold"]
    )
    assert video_t == run_t == expected
    assert 0.9 < expected < 2.9  # part-way: a threshold that fired at the first full window would prove less
    ran = cli(
        "run", untrained_tiny_folder, stored["video"], "--recognizer", stored["recognizer"], "--out", tmp_path / "r"
    )
    assert ran.returncode == 0, ran.stderr
    events = json.loads((tmp_path / "r" / "run.json").read_text())["events"]
    assert [e["t"] for e in events] == [expected] and events[0]["prompt"] == Recognizer.load(
        stored["recognizer"]
    ).prompt
    assert "random weights" in on_run.stderr  # said on every output made with random weights


def test_calibrate_on_an_ensemble_series_is_calibrate_on_a_pair(stored, untrained_tiny_folder):
    """The threshold is the ensemble SMA at the annotated time, as a pair's is, and the weights stay."""
    run = Embeddings.load(stored["run"])
    text = TextSide.open(untrained_tiny_folder)
    recognizer, warnings = calibrate_recognizer(run, text, Recognizer.load(stored["recognizer"]), annotated=1.5)
    series = stored["series"]
    at = int(np.searchsorted(series.t, 1.5, side="right")) - 1
    assert recognizer.threshold == series.sma[at] and recognizer.annotated == 1.5
    assert recognizer.ensemble == Recognizer.load(stored["recognizer"]).ensemble
    assert recognizer.detect(series.t, series.p_pos) <= 1.5  # the reference's own SMA reaches it by then
    assert any("random weights" in w for w in warnings)


def test_a_frames_weighting_and_a_runs_are_equal_to_the_bit():
    """A frame weighs one region's row, a stored run every sample's at once: the same degrees, bit for bit
    (fsum of correctly rounded products does not depend on the array's shape, as a dot product may)."""
    rng = np.random.default_rng(5)
    members = 20
    weights = rng.random((2, members))
    weights /= weights.sum(axis=1, keepdims=True)
    ensemble = Ensemble.from_json(
        [
            {"prompt": f"c:{k}", "positive": f"p {k}", "negative": f"n {k}"}
            | {"w_positive": float(weights[0, k]), "w_negative": float(weights[1, k])}
            for k in range(members)
        ]
    )
    cos_pos = rng.uniform(-0.3, 0.3, (500, 2, members)).astype(np.float32)
    cos_neg = rng.uniform(-0.3, 0.3, (500, 2, members)).astype(np.float32)
    whole = ensemble.degrees(cos_pos[:, 1, :], cos_neg[:, 1, :], 100.0)
    rows = [ensemble.degrees(cos_pos[s, 1], cos_neg[s, 1], 100.0)[0] for s in range(500)]
    assert whole == rows
    assert len(set(whole)) == 500  # the degrees differ: equality is not of a constant


def test_calibrate_recognizer_from_the_command_line_keeps_the_weights_and_detect_runs_it(stored, tmp_path):
    """`calibrate RUN --recognizer ENSEMBLE.json --at T`: the threshold is the ensemble's SMA at T (as on a pair),
    its weights as they were, and detect on the run fires by T with it."""
    out = tmp_path / "again.json"
    result = cli_in_process("calibrate", stored["run"], "--recognizer", stored["recognizer"], "--at", "1.5",
                            "--out", out)  # fmt: skip
    assert result.returncode == 0, result.stderr
    calibrated, given = Recognizer.load(out), Recognizer.load(stored["recognizer"])
    series = stored["series"]
    at = int(np.searchsorted(series.t, 1.5, side="right")) - 1
    assert calibrated.threshold == series.sma[at] != given.threshold
    assert calibrated.ensemble == given.ensemble and calibrated.annotated == 1.5
    detected = cli_in_process("detect", out, stored["run"], "--json")
    assert detected.returncode == 0 and json.loads(detected.stdout)["t"] <= 1.5, detected.stderr
    both = cli_in_process("calibrate", stored["run"], "--recognizer", stored["recognizer"], "--prompt", "melting:b",
                          "--at", "1.5", "--out", out)  # fmt: skip
    assert both.returncode == 2 and "not both" in both.stderr and "Traceback" not in both.stderr
    neither = cli_in_process("calibrate", stored["run"], "--at", "1.5", "--out", out)
    assert neither.returncode == 2 and "--region" in neither.stderr and "Traceback" not in neither.stderr


def test_plot_draws_an_ensembles_own_series(stored, tmp_path):
    """plot --recognizer with an ensemble: its series is scored from the stored embeddings (series.csv holds only
    the pair it recorded), with the frames at the annotated and detected times beside it."""
    out = tmp_path / "figure.png"
    result = cli_in_process("plot", stored["run"], "--recognizer", stored["recognizer"], "--annotated", "1.5",
                            "--video", stored["video"], "--out", out)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 0 and (tmp_path / "figure-detected.png").stat().st_size > 0


def test_evaluate_runs_an_ensemble_as_one_more_condition(stored, untrained_tiny_folder, tmp_path):
    """evaluate --recognizer: the ensemble is calibrated on the plan's reference and detected on each unknown
    recording; its row equals what calibrate --recognizer and detect give on the same stored runs."""
    unknown = make_video(tmp_path / "unknown.avi", seconds=3.0, fps=30, seed=12)
    plan = tmp_path / "plan.toml"
    plan.write_text(
        f'model = "{untrained_tiny_folder}"\nprompts = ["maillard:a"]\n[regions]\nentire = [20, 10, 280, 220]\n'
        f'[reference]\nvideo = "{stored["video"]}"\nannotated = 1.5\n[[unknown]]\nvideo = "{unknown}"\n'
        "annotated = 2.0\n"
    )
    out = tmp_path / "eval"
    result = cli_in_process("evaluate", plan, "--out", out, "--recognizer", stored["recognizer"], "--json")
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)
    label = Recognizer.load(stored["recognizer"]).prompt
    (mine,) = [row for row in rows if row["prompt"] == label]
    assert mine["condition"] == f"{label}@entire" and len(rows) == 2  # beside the plan's own pair
    calibrated = tmp_path / "calibrated.json"
    done = cli_in_process("calibrate", out / "reference", "--recognizer", stored["recognizer"], "--at", "1.5",
                          "--out", calibrated)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert mine["threshold"] == Recognizer.load(calibrated).threshold
    detected = cli_in_process("detect", calibrated, out / "unknown-1", "--json")
    assert mine["detected"] == json.loads(detected.stdout)["t"] is not None  # a detection, not two misses
    other = tmp_path / "elsewhere.json"
    other.write_text(stored["recognizer"].read_text().replace('"region": "entire"', '"region": "lid"'))
    refused = cli_in_process("evaluate", plan, "--out", out, "--recognizer", other)
    assert refused.returncode == 2 and "'lid'" in refused.stderr and "Traceback" not in refused.stderr
