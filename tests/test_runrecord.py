"""One record of a stored run (runrecord.py): how it ended, which prompts and sentences it holds, which
recording and which embeddings file it is, and when `encode`, `evaluate` and `rescore` may take it as it is.
Each test is a case that was silently wrong before the record existed."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_in_process, make_video
from hypothesis import given, settings
from hypothesis import strategies as st

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.stored.embeddingfile import EMBEDDINGS, Embeddings
from cookstate.runtime.stored.runrecord import Prompt, PromptSet, RunRecord, Wanted, embeddings_record, judge
from cookstate.runtime.stored.seriescsv import read_series
from cookstate.runtime.towers.prompts import PromptPair, unique_prompts
from cookstate.runtime.towers.scoring import TextSide

REGIONS = ["--region", "entire=20,10,280,220", "--region", "contents=100,70,120,100"]
PROMPTS = ["--prompt", "vaporization:b", "--prompt", "melting:a"]
FLAGS = [*REGIONS, *PROMPTS, "--threads", "1"]


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recordvideos")
    return {
        "a": make_video(folder / "a.avi", seconds=2.0, fps=30, seed=21),
        "b": make_video(folder / "b.avi", seconds=2.0, fps=30, seed=22),
        "long": make_video(folder / "long.avi", seconds=3.0, fps=30, seed=23),
        # long enough that a tiny model on a quiet machine is still at it after --timeout 1 (~1 ms a sample)
        "slow": make_video(folder / "slow.avi", seconds=300.0, fps=10, seed=24, noise_fields=30),
    }


def ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, result.stderr
    return result


def meta_of(folder: Path) -> dict:
    return json.loads((folder / "run.json").read_text())


# -- status: a rescore keeps its source's -----------------------------------------------------------------
def test_a_rescored_interrupted_run_is_encoded_again_not_reused(tiny_folder, videos, tmp_path):
    corpus = tmp_path / "c"
    # a run cut short (here by --timeout) into the folder encode would use, then rescored into itself
    ok(cli_in_process("run", tiny_folder, videos["slow"], *FLAGS, "--out", corpus / "slow", "--timeout", "1"))
    cut = meta_of(corpus / "slow")
    assert cut["status"] == "timeout" and 0 < cut["samples"] < 3000
    ok(cli_in_process("rescore", corpus / "slow", *PROMPTS, "--out", corpus / "slow"))
    rescored = meta_of(corpus / "slow")
    assert rescored["status"] == "timeout" and rescored["samples"] == cut["samples"]  # not "complete"
    encoded = ok(cli_in_process("encode", videos["slow"], "--model", tiny_folder, *FLAGS, "--out", corpus))
    assert "encoding: its run ended 'timeout', not complete" in encoded.stderr
    assert meta_of(corpus / "slow")["status"] == "complete" and meta_of(corpus / "slow")["samples"] == 3000


def test_a_rescore_of_a_run_still_being_written_is_no_complete_run(tiny_folder, videos, tmp_path):
    args = ["run", str(tiny_folder), str(videos["slow"]), *FLAGS, "--out", str(tmp_path / "r")]
    code = f"import sys\nfrom cookstate.cli import main\nsys.exit(main({args!r}))"
    writer = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    try:
        series = tmp_path / "r" / "series.csv"
        while writer.poll() is None and not (series.exists() and series.read_text().count("\n") > 20):
            time.sleep(0.05)
        ok(cli_in_process("rescore", tmp_path / "r", *PROMPTS, "--out", tmp_path / "copy"))
    finally:
        writer.kill()
        writer.communicate()
    copy = meta_of(tmp_path / "copy")
    assert copy["status"] == "interrupted" and "still running" in copy["error"] and 0 < copy["samples"] < 3000


@settings(max_examples=60, deadline=None)
@given(status=st.sampled_from(["running", "complete", "interrupted", "stopped", "timeout", "error"]))
def test_a_rescore_keeps_the_status_and_only_a_complete_run_is_taken(status):
    record = RunRecord.from_meta({"status": status, "samples": 13, "error": None if status == "complete" else "cut"})
    again = record.rescored(PromptSet((Prompt("x:a", "p", "n"),)), 10, 13)
    assert again.status == ("interrupted" if status == "running" else status)  # "running" nobody writes: cut
    assert again.samples == 13 and again.status != "complete" or status == "complete"
    assert record.ended("complete", None).status == ("complete" if status == "running" else status)  # ended stays
    wanted = Wanted("m", "fp32", Path("/nowhere"), None, {}, 10.0, 10, PromptSet())
    verdict, why = judge(again, wanted)
    if status != "complete":
        assert verdict == "encode" and "not complete" in why


def test_judge_keys_on_sentences_embeddings_and_the_encoder_that_ran(tmp_path):
    from cookstate.runtime.frames.identity import source_identity

    video = tmp_path / "v.avi"
    video.write_bytes(b"not really a video, but content all the same")
    prompts = PromptSet((Prompt("boil:a", "Boiling water", "Still water", "h1"),))
    stored = RunRecord(status="complete", samples=5, source_file=source_identity(video), model="m",
                       precision="int8", encoder={"precision": "int8", "reason": "int8 held", "cpu": "x86_64"},
                       regions={"entire": [0, 0, 4, 4]},
                       rate_hz=10.0, window=10, prompts=prompts, embeddings=embeddings_record(["entire"], 4))  # fmt: skip
    wanted = Wanted("m", "int8", video, None, {"entire": [0, 0, 4, 4]}, 10.0, 10, prompts)
    assert judge(stored, wanted)[0] == "reuse"
    assert judge(RunRecord.from_meta(stored.to_meta()), wanted)[0] == "reuse"  # to_meta/from_meta round trip
    cat = PromptSet((Prompt("boil:a", "A photo of a cat", "Still water", "h2"),))
    verdict, why = judge(stored, Wanted(**{**wanted.__dict__, "prompts": cat}))
    assert verdict == "rescore" and "A photo of a cat" in why
    reembedded = PromptSet((Prompt("boil:a", "Boiling water", "Still water", "h3"),))
    verdict, why = judge(stored, Wanted(**{**wanted.__dict__, "prompts": reembedded}))
    assert verdict == "rescore" and "embedded again" in why
    import dataclasses

    verdict, why = judge(dataclasses.replace(stored, embeddings=None), Wanted(**{**wanted.__dict__, "prompts": cat}))
    assert verdict == "encode" and "no embeddings" in why
    verdict, why = judge(stored, Wanted(**{**wanted.__dict__, "encoder": {"precision": "fp32"}}))
    assert verdict == "encode" and "encoder that ran" in why
    with pytest.raises(CookstateError, match="names a prompt twice"):
        PromptSet((Prompt("boil:a", "x", "y"), Prompt("boil:a", "x", "y")))


# -- prompts: keyed by sentence, each once ---------------------------------------------------------------
def test_a_redefined_sentence_is_rescored_equal_to_a_fresh_run(tiny_folder, copy_folder, videos, tmp_path):
    model = copy_folder(tiny_folder)
    corpus = tmp_path / "c"
    ok(cli_in_process("encode", videos["a"], "--model", model, *FLAGS, "--out", corpus))
    redefined = tmp_path / "cat.toml"
    redefined.write_text('[vaporization]\nb = { positive = "A photo of a cat", negative = "A photo of a dog" }\n')
    ok(cli_in_process("embed", model, "--prompts", redefined))
    again = ok(cli_in_process("encode", videos["a"], "--model", model, *FLAGS, "--out", corpus))
    assert "rescored" in again.stderr and "A photo of a cat" in again.stderr, again.stderr
    assert meta_of(corpus / "a")["prompts"]["vaporization:b"]["positive"] == "A photo of a cat"
    fresh = ok(cli_in_process("run", model, videos["a"], *FLAGS, "--out", tmp_path / "fresh"))
    assert fresh.returncode == 0
    assert (corpus / "a" / "series.csv").read_bytes() == (tmp_path / "fresh" / "series.csv").read_bytes()
    third = ok(cli_in_process("encode", videos["a"], "--model", model, *FLAGS, "--out", corpus))
    assert "reused" in third.stderr


def test_embed_of_one_style_keeps_the_sets_other_styles(tiny_folder, copy_folder, tmp_path):
    model = copy_folder(tiny_folder)
    before = TextSide.open(model)
    styles = [name for name in before.prompt_names if name.startswith("vaporization:")]
    assert len(styles) > 1
    kept = {name: before.prompt_matrix([name]).copy() for name in styles}
    one = tmp_path / "one.toml"
    one.write_text('[vaporization]\nb = { positive = "A photo of a cat", negative = "A photo of a dog" }\n')
    ok(cli_in_process("embed", model, "--prompts", one))
    after = TextSide.open(model)  # verifies every prompt file against the manifest
    assert [n for n in after.prompt_names if n.startswith("vaporization:")] == styles
    assert after.prompt_sentences("vaporization:b").positive == "A photo of a cat"
    for name in styles:
        same = np.array_equal(after.prompt_matrix([name]), kept[name])
        assert same == (name != "vaporization:b"), name
    assert len(list((model / "prompts").glob("vaporization.*.npy"))) == 1  # the old file removed


def test_repeated_prompts_are_one_prompt_everywhere_and_leave_readable_runs(tiny_folder, videos, tmp_path):
    run_dir = tmp_path / "r"
    ok(cli_in_process("run", tiny_folder, videos["a"], *FLAGS, "--out", run_dir))
    twice = ["--prompt", "vaporization:b", "--prompt", "vaporization:b"]
    ok(cli_in_process("rescore", run_dir, *twice, "--out", tmp_path / "b"))
    table = read_series(tmp_path / "b")
    assert sorted(table.series) == [("contents", "vaporization:b"), ("entire", "vaporization:b")]
    assert list(meta_of(tmp_path / "b")["prompts"]) == ["vaporization:b"]
    ok(cli_in_process("select", tmp_path / "b"))
    ok(
        cli_in_process(
            "calibrate", tmp_path / "b" / "series.csv", "--at", "1", "--region", "entire", "--out", tmp_path / "r.json"
        )
    )
    ok(cli_in_process("select", run_dir, *twice))
    # a name and a pair of that name are one prompt; two pairs of one name with other sentences are refused
    text = TextSide.open(tiny_folder)
    pair = text.prompt_sentences("vaporization:b")
    scores = text.score_embeddings(Embeddings.load(run_dir).array, ["entire", "contents"], ["vaporization:b", pair])
    assert scores.prompts == ("vaporization:b",) and scores.p_pos.shape[-1] == 1
    assert unique_prompts(["x:a", PromptPair("x:a", "p", "n"), "y:b", "x:a"]) == [PromptPair("x:a", "p", "n"), "y:b"]
    with pytest.raises(CookstateError, match="x:a is given twice with other sentences"):
        unique_prompts([PromptPair("x:a", "p", "n"), PromptPair("x:a", "p", "other")])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["a:x", "a:y", "b:x"]), st.booleans()), max_size=8))
def test_unique_prompts_keeps_each_label_once_where_it_first_appears(given_prompts):
    prompts = [PromptPair(name, f"{name} yes", f"{name} no") if pair else name for name, pair in given_prompts]
    kept = unique_prompts(prompts)
    labels = [p if isinstance(p, str) else p.name for p in kept]
    assert labels == list(dict.fromkeys(name for name, _ in given_prompts))
    for prompt in kept:  # the pair, where one was given for that label
        name = prompt if isinstance(prompt, str) else prompt.name
        assert isinstance(prompt, PromptPair) == any(n == name and pair for n, pair in given_prompts)


def test_an_evaluate_plan_that_repeats_a_prompt_runs_again_and_again(tiny_folder, videos, tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(f"""
model = "{tiny_folder}"
prompts = ["vaporization:b", "melting:a", "vaporization:b"]
[regions]
entire = [20, 10, 280, 220]
[reference]
video = "{videos["a"]}"
annotated = 1.0
[[unknown]]
video = "{videos["b"]}"
annotated = 1.0
""")
    first = ok(cli_in_process("evaluate", plan, "--out", tmp_path / "e", "--json"))
    for _ in range(2):
        again = ok(cli_in_process("evaluate", plan, "--out", tmp_path / "e", "--json"))
        assert again.stderr.count("reused") == 2 and json.loads(again.stdout) == json.loads(first.stdout)
    assert list(meta_of(tmp_path / "e" / "reference")["prompts"]) == ["vaporization:b", "melting:a"]


# -- the embeddings file: the one its run wrote ----------------------------------------------------------
def test_a_swapped_or_edited_embeddings_file_is_refused_naming_it(tiny_folder, videos, tmp_path):
    runs = {name: tmp_path / name for name in ("a", "b", "long")}
    for name, folder in runs.items():
        ok(cli_in_process("run", tiny_folder, videos[name], *FLAGS, "--out", folder))
    path = runs["a"] / EMBEDDINGS
    own = path.read_bytes()
    values = np.frombuffer(own, "<f4")
    edits = {
        "b's file": (runs["b"] / EMBEDDINGS).read_bytes(),  # same size, another recording
        "a longer run's file": (runs["long"] / EMBEDDINGS).read_bytes(),
        "rolled": np.roll(values.reshape(20, -1), 1, axis=0).tobytes(),
        "negated": (-values).tobytes(),
        "scaled": (values * 1.5).astype("<f4").tobytes(),
        "huge": np.where(np.arange(values.size) == 7, np.float32(1e30), values).astype("<f4").tobytes(),
    }
    assert Embeddings.load(runs["a"]).array.shape == (20, 2, 64)
    for what, data in edits.items():
        path.write_bytes(data)
        refused = cli_in_process("rescore", runs["a"], *PROMPTS, "--out", tmp_path / f"x-{what}")
        assert refused.returncode == 2, (what, refused.stderr)
        assert str(path) in refused.stderr and "Traceback" not in refused.stderr, (what, refused.stderr)
        assert not (tmp_path / f"x-{what}" / "series.csv").exists()
    # a run killed outright records no hash: the rows' norms still refuse an edited file
    meta = meta_of(runs["a"])
    for key in ("bytes", "sha256"):
        meta["embeddings"].pop(key)
    (runs["a"] / "run.json").write_text(json.dumps(meta))
    path.write_bytes(edits["scaled"])
    with pytest.raises(CookstateError, match=rf"{path}: sample 0, region 0 has norm 1.5"):
        Embeddings.load(runs["a"])
    path.write_bytes(own)
    assert np.array_equal(Embeddings.load(runs["a"]).array, values.reshape(20, 2, 64))


# -- recordings: known by resolved path and content ------------------------------------------------------
def test_two_recordings_of_one_file_name_both_survive_and_one_file_named_three_ways_is_one(
    tiny_folder, videos, tmp_path
):
    for folder, video in (("d1", "a"), ("d2", "b")):
        (tmp_path / folder).mkdir()
        shutil.copy(videos[video], tmp_path / folder / "x.avi")
    corpus = tmp_path / "c"
    ok(cli_in_process("encode", tmp_path / "d1" / "x.avi", "--model", tiny_folder, *FLAGS, "--out", corpus))
    second = ok(cli_in_process("encode", tmp_path / "d2" / "x.avi", "--model", tiny_folder, *FLAGS, "--out", corpus))
    assert "changed" not in second.stderr, second.stderr
    sources = {meta_of(f)["source_file"]["path"] for f in corpus.iterdir() if (f / "run.json").is_file()}
    assert sources == {str(tmp_path / "d1" / "x.avi"), str(tmp_path / "d2" / "x.avi")}
    again = ok(cli_in_process("encode", tmp_path / "d1" / "x.avi", "--model", tiny_folder, *FLAGS, "--out", corpus))
    assert "reused" in again.stderr and "encoding" not in again.stderr
    # vids/t.avi, vids/../vids/t.avi and a link to it: one recording, encoded once
    vids = tmp_path / "vids"
    vids.mkdir()
    shutil.copy(videos["a"], vids / "t.avi")
    os.symlink(vids / "t.avi", tmp_path / "link.avi")
    names = [vids / "t.avi", tmp_path / "vids" / ".." / "vids" / "t.avi", tmp_path / "link.avi"]
    once = ok(cli_in_process("encode", *names, "--model", tiny_folder, *FLAGS, "--out", tmp_path / "one"))
    assert once.stderr.count("encoding") == 1, once.stderr
    assert [p.name for p in (tmp_path / "one").iterdir() if p.is_dir()] == ["t"]


def test_a_folder_of_3gp_files_is_encoded(tiny_folder, videos, tmp_path):
    folder = tmp_path / "phone"
    folder.mkdir()
    for name in ("a", "b"):
        shutil.copy(videos[name], folder / f"{name}.3gp")  # the container is probed, not the name
    result = ok(cli_in_process("encode", folder, "--model", tiny_folder, *FLAGS, "--out", tmp_path / "c"))
    assert result.stderr.count("encoding") == 2
    assert {p.name for p in (tmp_path / "c").iterdir() if (p / "run.json").is_file()} == {"a", "b"}
    assert all(meta_of(tmp_path / "c" / n)["status"] == "complete" for n in ("a", "b"))


# -- corpus.json: what the folders say, whoever writes it ------------------------------------------------
WRITER = """
import sys
from cookstate.runtime.stored.corpus import CorpusSummary, write_corpus_record
path, name = sys.argv[1], sys.argv[2]
for number in range(40):
    entry = {"name": name, "path": "/x/" + name, "folder": "/nowhere/" + name, "status": "complete",
             "samples": number, "verdict": "encoded"}
    write_corpus_record(path, CorpusSummary(recordings=[entry]))
"""


def test_two_encodes_of_one_corpus_keep_each_others_entries_and_the_folders_word(tiny_folder, videos, tmp_path):
    from cookstate.runtime.stored.corpus import CorpusSummary, write_corpus_record

    record = tmp_path / "corpus.json"
    writers = [subprocess.Popen([sys.executable, "-c", WRITER, str(record), name]) for name in ("p", "q")]
    assert [w.wait(timeout=120) for w in writers] == [0, 0]
    entries = {r["name"]: r for r in json.loads(record.read_text())["recordings"]}
    assert set(entries) == {"p", "q"} and entries["p"]["samples"] == entries["q"]["samples"] == 39
    # a driver that lost a recording another driver completed meanwhile lists it as its folder says
    summary = CorpusSummary()
    ok(cli_in_process("run", tiny_folder, videos["a"], *FLAGS, "--out", tmp_path / "a"))
    lost = {"name": "a", "path": str(videos["a"]), "folder": str(tmp_path / "a"), "status": "error",
            "samples": 0, "error": "worker process died", "verdict": "encoded"}  # fmt: skip
    write_corpus_record(record, CorpusSummary(recordings=[lost], began=summary.began))
    entries = {r["name"]: r for r in json.loads(record.read_text())["recordings"]}
    assert entries["a"]["status"] == "complete" and entries["a"]["samples"] == 20 and entries["a"]["error"] is None
    assert set(entries) == {"p", "q", "a"}
    stale = CorpusSummary(recordings=[lost], began="2999-01-01T00:00:00+00:00")  # that run is older: not ours
    write_corpus_record(record, stale)
    assert {r["name"]: r for r in json.loads(record.read_text())["recordings"]}["a"]["status"] == "error"


# -- flags that did nothing ------------------------------------------------------------------------------
def test_rescore_and_select_on_stored_runs_refuse_the_image_encoders_flags(tiny_folder, videos, tmp_path):
    run_dir = tmp_path / "r"
    ok(cli_in_process("run", tiny_folder, videos["a"], *FLAGS, "--out", run_dir))
    for flag in (["--int8"], ["--max-pixels", "1000"]):
        refused = cli_in_process("rescore", run_dir, *PROMPTS, "--out", tmp_path / "x", *flag)
        assert refused.returncode == 2 and f"unrecognized arguments: {flag[0]}" in refused.stderr
        refused = cli_in_process("select", run_dir, *PROMPTS, *flag)
        assert refused.returncode == 2 and flag[0] in refused.stderr and "select MODEL_DIR VIDEO" in refused.stderr
    ok(cli_in_process("rescore", run_dir, *PROMPTS, "--out", tmp_path / "y", "--threads", "1"))  # the text tower's


def test_export_of_random_weights_is_seeded(tiny_config, tmp_path):
    """In one process, torch's generator goes on between the exports: one that did not seed would give two ids
    for seed 3 (fresh processes would each start it at torch's fixed default and hide that)."""

    def model_id(seed: str | None) -> str:
        out = tmp_path / f"m-{seed}-{len(list(tmp_path.iterdir()))}"
        extra = ["--seed", seed] if seed is not None else []
        ok(
            cli_in_process(
                "export",
                "--model-config",
                tiny_config,
                "--pretrained",
                "none",
                "--out",
                out,
                "--no-text-encoder",
                *extra,
            )
        )
        return json.loads((out / "manifest.json").read_text())["model_id"]

    assert model_id("3") == model_id("3") != model_id("4")
    assert model_id(None) == model_id("0")
    refused = cli_in_process("export", "--model-config", tiny_config, "--checkpoint", tmp_path / "no.pt", "--seed", "1",
                  "--out", tmp_path / "z")  # fmt: skip
    assert refused.returncode == 2 and "--seed applies to random weights" in refused.stderr


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-x", "-q"]))
