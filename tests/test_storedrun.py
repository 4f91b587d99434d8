"""The prompt lab: runs keep their image embeddings; rescore, select and evaluate score new sentences on them
without the video or the image encoder, and agree with a fresh run bit for bit."""

from __future__ import annotations

import json
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bagmaker import video_frames, write_bag
from conftest import cli_in_process, make_video

from benchmarks.mjpeg import MjpegServer, pot_frames
from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.stored.embeddingfile import EMBEDDINGS, Embeddings
from cookstate.runtime.stored.rescore import rank_candidates, rescore
from cookstate.runtime.stored.seriescsv import read_series
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.scoring import TextSide

PROMPTS = ["--prompt", "vaporization:b", "--prompt", "melting:a"]
REGIONS = ["--region", "entire=20,10,280,220", "--region", "contents=100,70,120,100"]
CANDIDATES = """
[boil]
plain = { positive = "Boiling water", negative = "Still water" }
rolling = { positive = "Water at a rolling boil", negative = "Calm water in a pot" }
[butter]
b = { positive = "Melted liquid butter", negative = "Unmelted solid butter" }
"""


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("labvideos")
    return {
        "ref": make_video(folder / "ref.avi", seconds=3.0, fps=30, seed=3),
        "other": make_video(folder / "other.avi", seconds=2.0, fps=30, seed=4),
        "long": make_video(folder / "long.avi", seconds=60.0, fps=10, size=(320, 240), seed=5, noise_fields=30),
    }


def run(model, source, out, *extra):
    result = cli_in_process("run", model, source, *REGIONS, *PROMPTS, "--out", out, *extra)
    assert result.returncode == 0, result.stderr
    return out


def rescored(run_dir, out, *prompts):
    result = cli_in_process("rescore", run_dir, *(prompts or PROMPTS), "--out", out)
    assert result.returncode == 0, result.stderr
    return out


@pytest.mark.parametrize("precision", ["fp32", "int8"])
def test_rescore_gives_a_fresh_runs_series_bit_for_bit(untrained_tiny_folder, videos, tmp_path, precision):
    """Rescoring is machinery (stored embeddings, the text side): the untrained tiny model's mid-range scores
    show any difference in their bits; ViT-B-32 itself is proven in test_parity.py."""
    extra = ["--int8"] if precision == "int8" else []
    fresh = run(untrained_tiny_folder, videos["ref"], tmp_path / "fresh", *extra)
    again = rescored(fresh, tmp_path / "again", *PROMPTS)
    assert (again / "series.csv").read_bytes() == (fresh / "series.csv").read_bytes()
    # another prompt set on the stored run equals a fresh run with that set
    other = ["--prompt", "maillard:b", "--positive", "Boiling water", "--negative", "Still water"]
    direct = cli_in_process(
        "run", untrained_tiny_folder, videos["ref"], *REGIONS, *other, "--out", tmp_path / "direct", *extra
    )
    assert direct.returncode == 0, direct.stderr
    new = rescored(fresh, tmp_path / "new", *other)
    assert (new / "series.csv").read_bytes() == (tmp_path / "direct" / "series.csv").read_bytes()
    meta = json.loads((new / "run.json").read_text())
    assert meta["precision"] == precision and meta["rescored_from"] == str(fresh.absolute())
    assert meta["status"] == "complete" and meta["samples"] == 30
    assert meta["prompts"][next(p for p in meta["prompts"] if p.startswith("adhoc:"))] == {
        "positive": "Boiling water",
        "negative": "Still water",
    }


def test_stored_embeddings_are_the_encoders_and_score_as_the_frames(tiny_folder, videos, tmp_path):
    import cv2

    fresh = run(tiny_folder, videos["ref"], tmp_path / "r")
    stored = Embeddings.load(fresh)
    assert stored.array.shape == (30, 2, 64) and stored.array.dtype == np.float32
    assert np.allclose(np.linalg.norm(stored.array, axis=-1), 1.0, atol=1e-5)
    model = Model(tiny_folder)
    capture = cv2.VideoCapture(str(videos["ref"]))
    frames = []
    while len(frames) < 4:
        ok, frame = capture.read()
        assert ok
        frames.append(frame)
    from cookstate.runtime.towers.preprocess import Region

    regions = [Region("entire", 20, 10, 280, 220), Region("contents", 100, 70, 120, 100)]
    assert np.array_equal(stored.array[0], model.encode(frames[0], regions))  # 10 Hz of 30 fps: frames 0, 3, ...
    assert np.array_equal(stored.array[1], model.encode(frames[3], regions))
    scores = model.score_embeddings(stored, ["vaporization:b", "melting:a"])
    series = read_series(fresh)
    assert scores.p_pos.shape == (30, 2, 2)
    for r, region in enumerate(scores.regions):
        for k, prompt in enumerate(scores.prompts):
            assert [float(v) for v in scores.p_pos[:, r, k]] == list(series.get(region, prompt).p_pos)
    assert np.array_equal(stored.t, series.get("entire", "melting:a").t)


def test_bags_and_live_streams_store_runs_that_rescore_to_their_series(tiny_folder, videos, tmp_path):
    bag = write_bag(tmp_path / "ref_db3", video_frames(videos["ref"]), "db3")
    from_bag = run(tiny_folder, bag, tmp_path / "bag")
    meta = json.loads((from_bag / "run.json").read_text())
    assert meta["topic"] and meta["source_file"]["size"] > 0 and len(meta["source_file"]["sha256"]) == 64
    assert (rescored(from_bag, tmp_path / "bag2") / "series.csv").read_bytes() == (from_bag / "series.csv").read_bytes()
    with MjpegServer(pot_frames(320, 240, count=30), fps=30) as camera:
        live = cli_in_process(
            "run", tiny_folder, camera.url, "--live", *REGIONS, *PROMPTS, "--timeout", "3", "--out", tmp_path / "live"
        )
    assert live.returncode == 0, live.stderr
    samples = json.loads((tmp_path / "live" / "run.json").read_text())["samples"]
    assert samples > 5 and Embeddings.load(tmp_path / "live").array.shape[0] == samples
    again = rescored(tmp_path / "live", tmp_path / "live2")
    assert (again / "series.csv").read_bytes() == (tmp_path / "live" / "series.csv").read_bytes()


def test_rescore_refuses_another_models_embeddings_naming_both(tiny_folder, vitb32_folder, videos, tmp_path):
    fresh = run(tiny_folder, videos["other"], tmp_path / "r")
    result = cli_in_process("rescore", fresh, "--model", vitb32_folder, *PROMPTS, "--out", tmp_path / "x")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert str(fresh) in result.stderr and str(vitb32_folder) in result.stderr and "--model" in result.stderr
    assert not (tmp_path / "x" / "series.csv").exists()


def test_no_embeddings_stores_none_and_rescore_says_why(tiny_folder, videos, tmp_path):
    fresh = run(tiny_folder, videos["other"], tmp_path / "r", "--no-embeddings")
    assert not (fresh / EMBEDDINGS).exists() and "embeddings" not in json.loads((fresh / "run.json").read_text())
    result = cli_in_process("rescore", fresh, *PROMPTS, "--out", tmp_path / "x")
    assert result.returncode == 2 and "--no-embeddings" in result.stderr and str(fresh) in result.stderr


def test_a_damaged_embeddings_file_is_refused_and_extra_bytes_are_ignored(tiny_folder, videos, tmp_path):
    fresh = run(tiny_folder, videos["other"], tmp_path / "r")
    path = fresh / EMBEDDINGS
    data = path.read_bytes()
    path.write_bytes(data + data[:100])  # bytes after the ones the run recorded writing: not this run's file
    with pytest.raises(CookstateError, match=rf"{path} holds {len(data) + 100} bytes but .*recorded {len(data)}"):
        Embeddings.load(fresh)
    meta = json.loads((fresh / "run.json").read_text())
    for key in ("bytes", "sha256"):  # as a run killed outright leaves it: then a sample and a bit are ignored
        meta["embeddings"].pop(key)
    (fresh / "run.json").write_text(json.dumps(meta))
    assert Embeddings.load(fresh).array.shape[0] == 20
    path.write_bytes(data[: len(data) - 10])  # fewer whole samples than series.csv: damaged
    with pytest.raises(CookstateError, match=r"holds 19 whole samples but .*series.csv has 20"):
        Embeddings.load(fresh)
    nan = np.frombuffer(data, "<f4").copy()
    nan[5] = np.nan
    path.write_bytes(nan.tobytes())
    with pytest.raises(CookstateError, match="NaN"):
        Embeddings.load(fresh)


def test_select_ranks_candidates_by_the_worst_reference(tiny_folder, videos, tmp_path, fresh_cache):
    candidates = tmp_path / "candidates.toml"
    candidates.write_text(CANDIDATES)
    refs = [run(tiny_folder, videos[name], tmp_path / name) for name in ("ref", "other")]
    result = cli_in_process("select", *refs, "--prompts", candidates, "--prompt", "vaporization:a", "--json")
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)
    assert len(rows) == 2 * 4 and all(row["semantic"] is True for row in rows)
    assert "new sentences with the fp32 text tower" in result.stderr and "ms per sentence" in result.stderr
    # an independent check: rescore each reference with every candidate and fit the slopes with numpy
    names = ["boil:plain", "boil:rolling", "butter:b", "vaporization:a"]
    for ref in refs:
        assert (
            cli_in_process(
                "rescore", ref, "--prompts", candidates, "--prompt", "vaporization:a", "--out", ref / "all"
            ).returncode
            == 0
        )
    fitted = {}
    for ref in refs:
        table = read_series(ref / "all")
        for (region, prompt), s in table.series.items():
            fitted.setdefault((region, prompt), []).append(np.polyfit(s.t, s.p_pos, 1)[0])
    assert {(r["region"], r["prompt"]) for r in rows} == {(r, p) for r in ("entire", "contents") for p in names}
    for row in rows:
        slopes = fitted[(row["region"], row["prompt"])]
        assert row["slope"] == pytest.approx(min(slopes), rel=1e-9, abs=1e-12)
        assert row["mean_slope"] == pytest.approx(np.mean(slopes), rel=1e-9, abs=1e-12)
        assert list(row["slopes"]) == [str(ref) for ref in refs]  # labelled by reference, in the order given
        for ref, slope in zip(refs, slopes):
            assert row["slopes"][str(ref)] == pytest.approx(slope, rel=1e-9, abs=1e-12)
        assert row["worst"] == str(refs[int(np.argmin(slopes))])
    assert [r["slope"] for r in rows] == sorted((r["slope"] for r in rows), reverse=True)
    text = cli_in_process("select", *refs, "--prompts", candidates, "--prompt", "vaporization:a")
    assert text.returncode == 0 and "worst slope" in text.stdout and text.stdout.count("<- best") == 2
    table = [line for line in text.stdout.splitlines() if line.startswith(("entire", "contents"))]
    assert len(table) == 8
    for line, row in zip(table, rows):  # four significant digits at any scale, and the worst reference named
        cells = line.split()
        assert float(cells[2]) == pytest.approx(row["slope"], rel=1e-3) and re.fullmatch(
            r"[+-]\d\.\d{3}e[+-]\d\d", cells[2]
        )
        assert cells[4] == Path(row["worst"]).name
    top = cli_in_process("select", *refs, "--prompts", candidates, "--prompt", "vaporization:a", "--json", "--top", "3")
    assert top.returncode == 0 and json.loads(top.stdout) == rows[:3]
    shown = cli_in_process("select", *refs, "--prompts", candidates, "--prompt", "vaporization:a", "--top", "3")
    assert shown.stdout.count("\nentire") + shown.stdout.count("\ncontents") == 3 and "5 more rows" in shown.stdout
    twice = cli_in_process("select", refs[0], refs[0] / "series.csv", "--prompts", candidates)
    assert twice.returncode == 2 and "given twice" in twice.stderr


def test_a_recogniser_calibrated_on_a_rescored_candidate_detects_without_embedding_it(tiny_folder, videos, tmp_path):
    """calibrate on a candidate from a file keeps its sentences, so detect on new recordings (and the nodes) run
    them as given, with no `embed` into the model folder first; a folder's prompt keeps scoring the folder's rows."""
    candidates = tmp_path / "candidates.toml"
    candidates.write_text(CANDIDATES)
    ref = run(tiny_folder, videos["ref"], tmp_path / "ref")
    rescored(ref, tmp_path / "cands", "--prompts", str(candidates), "--prompt", "vaporization:b")
    for prompt in ("boil:rolling", "vaporization:b"):
        saved = tmp_path / f"{prompt.replace(':', '-')}.json"
        made = cli_in_process("calibrate", tmp_path / "cands", "--at", "1.5", "--region", "entire", "--prompt", prompt,
                              "--out", saved)  # fmt: skip
        assert made.returncode == 0, made.stderr
        recognizer = json.loads(saved.read_text())
        assert recognizer["prompt"] == prompt and recognizer["positive"] and recognizer["negative"]
        on_video = cli_in_process("detect", saved, videos["ref"], "--model", tiny_folder, "--json")
        on_series = cli_in_process("detect", saved, tmp_path / "cands", "--json")
        assert on_video.returncode in (0, 1) and on_series.returncode == on_video.returncode, on_video.stderr
        assert json.loads(on_video.stdout)["detected"] == json.loads(on_series.stdout)["detected"]


def test_a_candidate_that_reuses_a_folders_name_with_other_sentences_is_refused(tiny_folder, videos, tmp_path):
    candidates = tmp_path / "c.toml"
    candidates.write_text('[vaporization]\nb = { positive = "Hot soup", negative = "Cold soup" }\n')
    ref = run(tiny_folder, videos["other"], tmp_path / "r")
    result = cli_in_process("select", ref, "--prompts", candidates)
    assert result.returncode == 2 and "vaporization:b" in result.stderr and "another name" in result.stderr


def test_evaluate_encodes_each_recording_once_across_prompt_sets(tiny_folder, videos, tmp_path):
    plan = tmp_path / "plan.toml"
    body = f"""
model = "{tiny_folder}"
prompts = PROMPTS
[regions]
entire = [20, 10, 280, 220]
[reference]
video = "{videos["ref"]}"
annotated = 2.0
[[unknown]]
name = "other"
video = "{tmp_path / "unknown.avi"}"
annotated = 1.0
"""
    (tmp_path / "unknown.avi").write_bytes(videos["other"].read_bytes())
    plan.write_text(body.replace("PROMPTS", '["vaporization:a", "vaporization:b"]'))
    first = cli_in_process("evaluate", plan, "--out", tmp_path / "e", "--json")
    assert first.returncode == 0, first.stderr
    assert first.stderr.count("encoding") == 2
    plan.write_text(body.replace("PROMPTS", '["melting:a", "melting:b", "maillard:b"]'))
    second = cli_in_process("evaluate", plan, "--out", tmp_path / "e", "--json")
    assert second.returncode == 0, second.stderr
    assert "encoding" not in second.stderr and second.stderr.count("rescored") == 2
    fresh = cli_in_process("evaluate", plan, "--out", tmp_path / "fresh", "--json")  # everything encoded anew
    assert json.loads(second.stdout) == json.loads(fresh.stdout)
    for folder in ("reference", "unknown-1"):
        assert (tmp_path / "e" / folder / "series.csv").read_bytes() == (
            tmp_path / "fresh" / folder / "series.csv"
        ).read_bytes()
    # a recording replaced by another one of the same name is encoded again, and the log says why
    (tmp_path / "unknown.avi").write_bytes(videos["ref"].read_bytes())
    third = cli_in_process("evaluate", plan, "--out", tmp_path / "e", "--json")
    assert third.returncode == 0, third.stderr
    assert "unknown-1" in third.stderr and "changed size" in third.stderr and third.stderr.count("encoding") == 1
    reference = read_series(tmp_path / "e" / "reference")
    replaced = read_series(tmp_path / "e" / "unknown-1")
    assert np.array_equal(reference.get("entire", "melting:b").p_pos, replaced.get("entire", "melting:b").p_pos)


def test_evaluate_checks_every_recording_before_any_work(tiny_folder, videos, tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(f"""
model = "{tiny_folder}"
prompts = ["melting:b"]
[regions]
entire = [20, 10, 280, 220]
[reference]
video = "{videos["ref"]}"
annotated = 2.0
[[unknown]]
video = "{tmp_path / "missing.avi"}"
annotated = 1.0
""")
    result = cli_in_process("evaluate", plan, "--out", tmp_path / "e")
    assert result.returncode == 2 and "missing.avi does not exist" in result.stderr
    assert not (tmp_path / "e" / "reference" / "series.csv").exists()


def test_python_api_loop_load_once_try_sentences(tiny_folder, videos, tmp_path):
    fresh = run(tiny_folder, videos["ref"], tmp_path / "r")
    text = TextSide.open(tiny_folder)
    stored = [Embeddings.load(fresh)]
    tries = [[text.adhoc_pair(f"Water, try {i}", "Still water")] for i in range(3)]
    slopes = [rank_candidates(stored, text, prompts)[0]["slope"] for prompts in tries]
    assert len(set(slopes)) == 3  # different sentences, different curves
    out = rescore(stored[0], text, ["vaporization:b"], tmp_path / "b")
    assert (
        read_series(out).get("entire", "vaporization:b").p_pos.tolist()
        == read_series(fresh).get("entire", "vaporization:b").p_pos.tolist()
    )


def test_rescoring_in_place_keeps_the_embeddings_and_a_relinked_run_survives_an_overwrite(
    tiny_folder, videos, tmp_path
):
    fresh = run(tiny_folder, videos["ref"], tmp_path / "r")
    linked = rescored(fresh, tmp_path / "linked")
    before = (linked / EMBEDDINGS).read_bytes()
    run(tiny_folder, videos["other"], fresh, "--overwrite")  # the stored run is replaced by another recording
    assert (linked / EMBEDDINGS).read_bytes() == before  # the rescored run still holds its own embeddings
    assert Embeddings.load(linked).array.shape[0] == 30 and Embeddings.load(fresh).array.shape[0] == 20


# -- interrupted runs ------------------------------------------------------------------------------------
def _start_run(model, video, out) -> subprocess.Popen:
    args = ["run", str(model), str(video), *REGIONS[:2], *PROMPTS, "--out", str(out), "--threads", "1"]
    code = f"import sys\nfrom cookstate.cli import main\nsys.exit(main({args!r}))"
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_signals_at_random_moments_never_leave_embeddings_that_disagree_with_the_series(tiny_folder, videos, tmp_path):
    process = _start_run(tiny_folder, videos["long"], tmp_path / "whole")  # undisturbed
    assert process.wait(timeout=120) == 0
    whole = Embeddings.load(tmp_path / "whole").array
    rng = random.Random(18)
    kinds = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGKILL] * 2
    for attempt, kind in enumerate(kinds):
        out = tmp_path / f"cut-{attempt}"
        process = _start_run(tiny_folder, videos["long"], out)
        # a random moment of the run, counted in rows written (a pause in seconds let a quiet machine finish all
        # 600 samples of the tiny model before the signal came)
        rows_before_the_signal = rng.randint(10, 800)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and process.poll() is None:
            if (out / "series.csv").exists() and (out / "series.csv").read_text().count("\n") > rows_before_the_signal:
                break
            time.sleep(0.002)
        assert process.poll() is None, "the run ended before the signal: its video is too short for this machine"
        process.send_signal(kind)
        process.communicate(timeout=60)
        series = read_series(out)
        samples = len(next(iter(series.series.values())).t)
        meta = json.loads((out / "run.json").read_text())
        if kind != signal.SIGKILL:
            assert meta["samples"] == samples and meta["status"] == "interrupted", meta["status"]
            assert process.returncode == 130, (kind, process.returncode)
            assert (out / EMBEDDINGS).stat().st_size == samples * whole[0].nbytes  # exactly the same samples
        stored = Embeddings.load(out)
        assert stored.array.shape[0] == samples
        assert np.array_equal(stored.array, whole[:samples])  # what was kept is what an undisturbed run encoded
        again = rescored(out, tmp_path / f"again-{attempt}")
        kept = (out / "series.csv").read_text()
        kept = kept[: kept.rfind("\n") + 1]  # a SIGKILL can cut the last line; the reader drops it too
        rows = 1 + samples * 2  # header + one region x two prompts per sample
        assert (again / "series.csv").read_text().splitlines() == kept.splitlines()[:rows]


def test_plot_compares_the_candidates_of_one_region(tiny_folder, videos, tmp_path):
    fresh = run(tiny_folder, videos["ref"], tmp_path / "r")
    every = rescored(fresh, tmp_path / "all", "--prompts", str(Path(__file__).parents[1] / "embeddings" / "paper.toml"))
    result = cli_in_process("plot", every, "--region", "contents", "--annotated", "2", "--out", tmp_path / "c.png")
    assert result.returncode == 0, result.stderr
    import cv2

    assert cv2.imread(str(tmp_path / "c.png")) is not None
    wrong = cli_in_process("plot", every, "--region", "lid", "--out", tmp_path / "d.png")
    assert wrong.returncode == 2 and "'lid'" in wrong.stderr and "contents" in wrong.stderr
