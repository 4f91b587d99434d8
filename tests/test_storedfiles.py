"""Issue 35: one owner for every stored-run file. run.json is parsed in one place (a damaged key is "encode
again", never a traceback), a "rescore" verdict rests on embeddings that were checked, and every writer of a
stored run's folder holds its lock."""

from __future__ import annotations

import copy
import json
import subprocess
from pathlib import Path

import pytest
from conftest import cli_in_process, make_video
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import write_json
from cookstate.runtime.frames.identity import source_identity
from cookstate.runtime.stored.corpus import same_recording
from cookstate.runtime.stored.embeddingfile import EMBEDDINGS
from cookstate.runtime.stored.runrecord import (
    Prompt,
    PromptSet,
    RunRecord,
    Wanted,
    embeddings_record,
    judge,
)

REGIONS = ["--region", "entire=20,10,280,220", "--region", "contents=100,70,120,100"]
PROMPTS = ["--prompt", "vaporization:b", "--prompt", "melting:a"]
FLAGS = [*REGIONS, *PROMPTS, "--threads", "1"]


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("storedfiles")
    return {name: make_video(folder / f"{name}.avi", seconds=2.0, fps=30, seed=seed) for name, seed in
            (("a", 31), ("b", 32), ("c", 33))}  # fmt: skip


def ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, result.stderr
    return result


def meta_of(folder: Path) -> dict:
    return json.loads((folder / "run.json").read_text())


# -- run.json: one typed parser ----------------------------------------------------------------------------
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)
# every key a reader of run.json looks at, top-level and inside its tables
KEYS = [
    ("source_file",), ("source_file", "path"), ("source_file", "size"), ("source_file", "mtime_ns"),
    ("source_file", "sha256"), ("topic",), ("model",), ("precision",), ("encoder",), ("encoder", "precision"),
    ("encoder", "reason"), ("encoder", "cpu"), ("regions",), ("regions", "entire"), ("rate_hz",), ("window",),
    ("prompts",), ("prompts", "boil:a"), ("prompts", "boil:a", "positive"), ("prompts", "boil:a", "text_sha256"),
    ("status",), ("error",), ("samples",), ("embeddings",), ("embeddings", "dim"), ("embeddings", "regions"),
    ("embeddings", "bytes"), ("embeddings", "sha256"), ("embeddings", "layout"), ("video",), ("model_dir",),
    ("model_name",), ("started",), ("finished",), ("live",), ("semantic",),
]  # fmt: skip


@pytest.fixture(scope="module")
def valid_run(tmp_path_factory):
    """A valid run.json's content (as record_series writes it) of a file on disk, and what a caller wants of it."""
    folder = tmp_path_factory.mktemp("valid")
    video = folder / "v.avi"
    video.write_bytes(b"content all the same")
    prompts = PromptSet((Prompt("boil:a", "Boiling water", "Still water", "h1"),))
    record = RunRecord(status="complete", samples=5, source_file=source_identity(video), model="m", precision="int8",
                       encoder={"precision": "int8", "reason": "int8: cosine 0.999", "cpu": "x86_64 avx2"},
                       regions={"entire": [0, 0, 4, 4]}, rate_hz=10.0, window=10, prompts=prompts,
                       embeddings={**embeddings_record(["entire"], 4), "bytes": 80, "sha256": "ab" * 32},
                       facts={"video": str(video), "model_dir": "/m", "model_name": "tiny", "live": False,
                              "semantic": False, "started": "2024", "finished": "2024"})  # fmt: skip
    wanted = Wanted("m", "int8", video, None, {"entire": [0, 0, 4, 4]}, 10.0, 10, prompts)
    return record.to_meta(), wanted


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(KEYS), value=json_values)
def test_any_value_under_a_known_key_is_a_record_or_an_error_naming_the_file_and_key(valid_run, tmp_path, key, value):
    meta, wanted = valid_run
    damaged = copy.deepcopy(meta)
    table = damaged
    for part in key[:-1]:
        table = table[part]
    table[key[-1]] = value
    write_json(tmp_path / "run.json", damaged)
    try:
        record = RunRecord.read(tmp_path)
    except CookstateError as exc:
        assert str(tmp_path / "run.json") in str(exc) and key[0] in str(exc), (key, value, str(exc))
        return
    assert record is not None
    # what every reader then does with it works: the verdict, the recording's identity, a round trip
    verdict, why = judge(record, wanted)
    assert verdict in ("reuse", "rescore", "encode") and why
    same_recording(record, wanted.source)
    assert RunRecord.from_meta(record.to_meta()) == record


def test_a_damaged_run_json_is_encoded_again_and_the_corpus_completes(tiny_folder, videos, tmp_path):
    corpus = tmp_path / "c"
    ok(cli_in_process("encode", videos["a"], videos["b"], "--model", tiny_folder, *FLAGS, "--out", corpus))
    for name, damage in (("a", {"source_file": "x"}), ("b", {"encoder": ["int8"]})):
        write_json(corpus / name / "run.json", {**meta_of(corpus / name), **damage})
    (corpus / "corpus.json").unlink()
    again = cli_in_process("encode", videos["a"], videos["b"], "--model", tiny_folder, *FLAGS, "--out", corpus)
    assert again.returncode == 0 and "Traceback" not in again.stderr, again.stderr
    for name, key in (("a", "source_file"), ("b", "encoder")):
        assert f"encoding: its run.json is damaged ({corpus / name / 'run.json'}: {key!r}" in again.stderr
        assert meta_of(corpus / name)["status"] == "complete"
    listed = json.loads((corpus / "corpus.json").read_text())["recordings"]
    assert [(r["name"], r["status"], r["verdict"]) for r in listed] == [("a", "complete", "encoded"),
                                                                        ("b", "complete", "encoded")]  # fmt: skip


# -- a "rescore" rests on embeddings that were checked -----------------------------------------------------
def test_embeddings_removed_cut_or_changed_are_encoded_again_and_the_corpus_completes(tiny_folder, videos, tmp_path):
    corpus = tmp_path / "c"
    recordings = [videos[name] for name in ("a", "b", "c")]
    ok(cli_in_process("encode", *recordings, "--model", tiny_folder, *FLAGS, "--out", corpus))
    (corpus / "a" / EMBEDDINGS).unlink()
    data = (corpus / "b" / EMBEDDINGS).read_bytes()
    (corpus / "b" / EMBEDDINGS).write_bytes(data[: len(data) - 4])  # cut inside its last sample
    changed = bytearray((corpus / "c" / EMBEDDINGS).read_bytes())
    changed[100] ^= 0x01  # one bit of one value: its norm stays ~1, only the sha256 tells
    (corpus / "c" / EMBEDDINGS).write_bytes(bytes(changed))
    (corpus / "corpus.json").unlink()
    again = cli_in_process("encode", *recordings, "--model", tiny_folder, *FLAGS, "--prompt", "melting:b",
                           "--out", corpus)  # fmt: skip
    assert again.returncode == 0 and "Traceback" not in again.stderr, again.stderr
    for name, why in (("a", "cannot be read"), ("b", "holds 19 whole samples"), ("c", "sha256")):
        said = next(line for line in again.stderr.splitlines() if line.startswith(f"{name} ("))
        assert "encoding: its stored files cannot be used" in said and str(corpus / name / EMBEDDINGS) in said, said
        assert why in said, said
        assert meta_of(corpus / name)["status"] == "complete" and "melting:b" in meta_of(corpus / name)["prompts"]
    listed = json.loads((corpus / "corpus.json").read_text())["recordings"]
    assert [(r["status"], r["verdict"]) for r in listed] == [("complete", "encoded")] * 3
    # the embeddings encoded again are whole: a further prompt is a rescore of each
    rescored = ok(cli_in_process("encode", *recordings, "--model", tiny_folder, *FLAGS, "--prompt", "melting:c",
                                 "--out", corpus))  # fmt: skip
    assert rescored.stderr.count("rescored: same recording") == 3, rescored.stderr


# -- every writer of a stored run holds its lock -----------------------------------------------------------
HOLDER = """
import sys
from cookstate.runtime.base.folderlock import hold_folder
with hold_folder(sys.argv[1]):
    print("held", flush=True)
    sys.stdin.read()  # until the test closes it
"""


def test_ray_copy_and_unfinished_mark_are_refused_while_another_process_writes_the_folder(tiny_folder, videos,
                                                                                           tmp_path):  # fmt: skip
    import sys

    from cookstate.runtime.stored.encodejob import mark_unfinished
    from cookstate.runtime.stored.raycluster import write_stored_run

    folder = tmp_path / "c" / "a"
    ok(cli_in_process("run", tiny_folder, videos["a"], *FLAGS, "--out", folder))
    write_json(folder / "run.json", {**meta_of(folder), "status": "running"})  # as a writer leaves it mid-run
    files = lambda: {p.name: p.read_bytes() for p in folder.iterdir() if p.name != ".cookstate.lock"}  # noqa: E731
    before = files()
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout.readline() == "held\n"
        shipped = {name: before[name] for name in ("series.csv", "run.json", EMBEDDINGS)}
        with pytest.raises(CookstateError, match=rf"{folder} is being written by another cookstate process \(pid"):
            write_stored_run(folder, shipped, str(tiny_folder))
        assert mark_unfinished(folder, "error", "its worker was lost") is None
        assert files() == before  # nothing deleted, nothing rewritten
        assert not [p for p in folder.parent.iterdir() if p.name != "a"]  # no scratch or old folder left
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    # the writer gone, both write
    assert mark_unfinished(folder, "error", "its worker was lost").status == "error"
    write_stored_run(folder, shipped, str(tiny_folder))
    assert meta_of(folder)["status"] == "running" and meta_of(folder)["model_dir"] == str(tiny_folder.absolute())


def test_the_encoder_that_ran_is_compared_from_the_command_line(tiny_folder, tmp_path, fresh_cache):
    """Issue 35, defect 3: encode (and evaluate) load no Model in the driver, and judge compared the encoder only
    where one was given, so a run asked as int8 that ran fp32 (int8 refused on this CPU) was reused as int8 once the
    int8 graph held here. The driver now learns which encoder its workers will run, as a Model says it."""
    import shutil

    from conftest import record_file
    from test_int8check import _wrong_scales

    model = tmp_path / "model"
    shutil.copytree(tiny_folder, model)
    good = (model / "image_encoder.int8.onnx").read_bytes()
    video = make_video(tmp_path / "v.avi", seconds=1.0)
    corpus = tmp_path / "corpus"
    encode = ("encode", video, "--model", model, *FLAGS, "--int8", "--out", corpus)

    def encoder_that_ran() -> str:
        return json.loads((corpus / "v" / "run.json").read_text())["encoder"]["precision"]

    _wrong_scales(model)  # int8 below the gate here: the fp32 graph runs instead
    record_file(model, "image_encoder.int8.onnx")
    first = cli_in_process(*encode)
    assert first.returncode == 0, first.stderr
    assert encoder_that_ran() == "fp32"
    record_file(model, "image_encoder.int8.onnx", good)  # int8 holds here now
    again = cli_in_process(*encode)
    assert again.returncode == 0, again.stderr
    assert "encoder that ran" in again.stderr and "encoding" in again.stderr, again.stderr
    assert encoder_that_ran() == "int8"
    same = cli_in_process(*encode)  # and a run whose encoder is the one that runs is reused
    assert same.returncode == 0 and "reused" in same.stderr, same.stderr
