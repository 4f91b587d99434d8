"""Every file cookstate reads is checked once, at load: a defect is one clear error naming the file and the key
(exit 2 from the CLI), never a traceback, a NaN that silently never fires, or a name that reads back changed."""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import unicodedata

import numpy as np
import pytest
from conftest import cli_in_process, make_video
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import json_text, read_json, write_json
from cookstate.runtime.method.recognizer import Recognizer
from cookstate.runtime.stored.experiment import EvaluationPlan
from cookstate.runtime.stored.runrecord import Prompt, RunRecord
from cookstate.runtime.stored.seriescsv import SeriesWriter, read_series
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.manifest import read_manifest
from cookstate.runtime.towers.preprocess import Region
from cookstate.runtime.towers.prompts import PromptPair


class _Delete:
    """The key is removed, not given a value. Named in test ids, which must not hold a memory address: pytest's
    --lf and -k, and pytest-xdist's workers, need the same ids in every process."""

    def __repr__(self) -> str:
        return "DELETE"


DELETE = _Delete()
NAN, INF = float("nan"), float("inf")


def set_key(data: dict, path: tuple, value) -> None:
    for part in path[:-1]:
        data = data[part]
    if value is DELETE:
        del data[path[-1]]
    else:
        data[path[-1]] = value


# -- manifest.json ---------------------------------------------------------------------------------------------
# (key path, bad value, what the error must name); every key the runtime reads, missing, mistyped, out of range
MANIFEST_FAULTS = [
    (("semantic",), "false", "'semantic' must be true or false, got 'false'"),
    (("semantic",), 1, "'semantic'"),
    (("semantic",), None, "'semantic'"),
    (("semantic",), DELETE, "'semantic' is missing"),
    (("logit_scale",), 0, "'logit_scale'"),
    (("logit_scale",), -100.0, "'logit_scale'"),
    (("logit_scale",), "100", "'logit_scale'"),
    (("logit_scale",), True, "'logit_scale'"),
    (("logit_scale",), NAN, "'logit_scale' is NaN"),
    (("logit_scale",), INF, "'logit_scale' is Infinity"),
    (("logit_scale",), DELETE, "'logit_scale' is missing"),
    (("embed_dim",), 0, "'embed_dim'"),
    (("embed_dim",), 64.0, "'embed_dim'"),
    (("embed_dim",), "64", "'embed_dim'"),
    (("embed_dim",), DELETE, "'embed_dim' is missing"),
    (("model_id",), 7, "'model_id'"),
    (("model_id",), "", "'model_id'"),
    (("model_id",), DELETE, "'model_id' is missing"),
    (("model",), None, "'model'"),
    (("preprocess",), [], "'preprocess'"),
    (("preprocess", "size"), [64, 32], "'preprocess.size'"),
    (("preprocess", "size"), [0, 0], "'preprocess.size'"),
    (("preprocess", "size"), 64.5, "'preprocess.size'"),
    (("preprocess", "size"), "64", "'preprocess.size'"),
    (("preprocess", "size"), DELETE, "'preprocess.size' is missing"),
    (("preprocess", "resize_mode"), "crop", "'preprocess.resize_mode'"),
    (("preprocess", "interpolation"), "lanczos", "'preprocess.interpolation'"),
    (("preprocess", "fill_color"), 256, "'preprocess.fill_color' must be a grey level 0-255"),
    (("preprocess", "fill_color"), -1, "'preprocess.fill_color'"),
    (("preprocess", "fill_color"), 0.5, "'preprocess.fill_color'"),
    (("preprocess", "mean"), [0.5, 0.5], "'preprocess.mean'"),
    (("preprocess", "mean"), [0.5, "0.5", 0.5], "'preprocess.mean'"),
    (("preprocess", "mean"), [0.5, NAN, 0.5], "'preprocess.mean[1]' is NaN"),
    (("preprocess", "std"), [0.26, 0.0, 0.27], "'preprocess.std'"),
    (("preprocess", "std"), [0.26, -0.2, 0.27], "'preprocess.std'"),
    (("preprocess", "std"), [0.26, 0.26, -INF], "'preprocess.std[2]' is -Infinity"),
    (("preprocess", "std"), DELETE, "'preprocess.std' is missing"),
    (("image_encoder",), {}, "'image_encoder' names no encoder"),
    (("image_encoder", "fp32", "file"), 5, "'image_encoder.fp32.file'"),
    (("image_encoder", "fp32", "file"), "../elsewhere.onnx", "'image_encoder.fp32.file'"),
    (("image_encoder", "fp32", "file"), "/etc/passwd", "'image_encoder.fp32.file'"),
    (("image_encoder", "fp32", "file"), DELETE, "'image_encoder.fp32.file' is missing"),
    (("text_encoder", "file"), DELETE, "'text_encoder.file' is missing"),
    (("text_encoder", "context_length"), "77", "'text_encoder.context_length'"),
    (("text_encoder", "vocab_sha256"), None, "'text_encoder.vocab_sha256'"),
    (("prompt_sets",), [], "'prompt_sets'"),
    (("prompt_sets", "melting", "file"), 5, "'prompt_sets.melting.file'"),
    (("prompt_sets", "melting", "model_id"), None, "'prompt_sets.melting.model_id'"),
    (("prompt_sets", "melting", "model_id"), DELETE, "'prompt_sets.melting.model_id' is missing"),
    (("prompt_sets", "melting", "rows"), "a,positive,x", "'prompt_sets.melting.rows'"),
    (("prompt_sets", "melting", "rows", 0), ["a", "positive"], "'prompt_sets.melting.rows[0]'"),
    (("prompt_sets", "melting", "rows", 0), ["a", "pos", "Melted"], "'prompt_sets.melting.rows[0]'"),
    (("prompt_sets", "melting", "rows", 0), ["a b", "positive", "Melted"], "'prompt_sets.melting.rows[0]'"),
    (("prompt_sets", "melting", "rows", 0), ["a", "positive", "Mel\u2028ted"], "U+2028 LINE SEPARATOR"),
    (("prompt_sets", "melting", "rows", 1), ["a", "positive", "Melted"], "one positive and one negative"),
    (("files",), [], "'files'"),
    (("files", "image_encoder.onnx"), 5, "'files.image_encoder.onnx'"),
]


@pytest.fixture
def broken_manifest(tiny_folder, tmp_path):
    """Writes a copy of the tiny model folder whose manifest has one key changed (JSON as Python writes it,
    so NaN and Infinity appear as the literals Python's json would read)."""
    copies = []

    def make(path: tuple, value):
        folder = tmp_path / f"model-{len(copies)}"
        copies.append(shutil.copytree(tiny_folder, folder))
        manifest = json.loads((folder / "manifest.json").read_text())
        set_key(manifest, path, value)
        (folder / "manifest.json").write_text(json.dumps(manifest))
        return folder

    return make


@pytest.mark.parametrize(("path", "value", "expected"), MANIFEST_FAULTS, ids=lambda v: repr(v)[:40])
def test_every_manifest_defect_is_refused_naming_the_file_and_key(broken_manifest, path, value, expected):
    folder = broken_manifest(path, value)
    with pytest.raises(CookstateError) as caught:
        Model(folder)
    message = str(caught.value)
    assert str(folder / "manifest.json") in message and expected in message, message


def test_a_manifest_with_a_renamed_prompt_set_is_refused(tiny_folder, copy_folder):
    folder = copy_folder(tiny_folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["prompt_sets"]["melt ing"] = manifest["prompt_sets"].pop("melting")
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CookstateError, match=r"manifest\.json: prompt set name 'melt ing'"):
        Model(folder)


def test_valid_variants_of_the_manifest_still_load(broken_manifest, tiny_folder):
    assert Model(tiny_folder).semantic is True  # the unmodified export
    assert Model(broken_manifest(("preprocess", "size"), 64)).preprocess.size == 64  # one size, not a pair
    assert Model(broken_manifest(("text_encoder",), None)).logit_scale > 0  # exported without a text tower
    assert Model(broken_manifest(("semantic",), False)).semantic is False


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [(("semantic",), "false", "'semantic'"), (("embed_dim",), DELETE, "'embed_dim'"), (("logit_scale",), NAN, "NaN")],
)
def test_cli_refuses_a_bad_manifest_with_exit_2_and_no_traceback(broken_manifest, photos, path, value, expected):
    folder = broken_manifest(path, value)
    result = cli_in_process("score", folder, photos[0], "--prompt", "melting:b", "--json")
    assert result.returncode == 2, result.stderr
    assert "manifest.json" in result.stderr and expected in result.stderr
    assert "Traceback" not in result.stderr and result.stdout == ""


def test_overflowing_number_in_a_manifest_is_infinity_and_refused(tiny_folder, copy_folder):
    folder = copy_folder(tiny_folder)
    text = (folder / "manifest.json").read_text()
    manifest = json.loads(text)
    text = text.replace(json.dumps(manifest["logit_scale"]), "1e999", 1)  # Python's json reads this as inf
    (folder / "manifest.json").write_text(text)
    with pytest.raises(CookstateError, match=r"'logit_scale' is 1e999; numbers must be finite"):
        read_manifest(folder)


# -- text embeddings -------------------------------------------------------------------------------------------
def rewrite_prompt_set(folder, change: str, table: np.ndarray) -> None:
    """Replace a prompt set's .npy and its sha256, so only what is in the file is tested, not the hash check."""
    manifest = json.loads((folder / "manifest.json").read_text())
    name = manifest["prompt_sets"][change]["file"]
    buffer = io.BytesIO()
    np.save(buffer, table)
    (folder / name).write_bytes(buffer.getvalue())
    manifest["files"][name] = hashlib.sha256(buffer.getvalue()).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("bad", [NAN, INF, -INF])
def test_non_finite_text_embeddings_are_refused_naming_the_file(tiny_folder, copy_folder, bad):
    folder = copy_folder(tiny_folder)
    table = np.load(folder / "prompts" / "melting.npy")
    rewrite_prompt_set(folder, "melting", table.copy())
    assert Model(folder).prompt_matrix(["melting:b"]).shape[1] == 2  # rewritten with its hash: still loads
    table[3, 5] = bad
    rewrite_prompt_set(folder, "melting", table)
    with pytest.raises(CookstateError, match=r"melting\.npy holds NaN or infinite values"):
        Model(folder)


def test_integer_text_embeddings_are_refused(tiny_folder, copy_folder):
    folder = copy_folder(tiny_folder)
    rewrite_prompt_set(folder, "melting", np.load(folder / "prompts" / "melting.npy").astype(np.int32))
    with pytest.raises(CookstateError, match=r"melting\.npy holds int32 values"):
        Model(folder)


# -- recogniser files ------------------------------------------------------------------------------------------
GOOD_RECOGNIZER = {
    "model": "0123456789abcdef",
    "region": "entire",
    "prompt": "melting:b",
    "window": 10,
    "threshold": 0.6,
    "discrete": False,
    "ignore_first": 1.5,
    "box": [0, 0, 100, 80],
    "rate_hz": 10.0,
    "semantic": True,
    "annotated": 12.0,
}
RECOGNIZER_FAULTS = [
    ("threshold", NAN, "'threshold' is NaN"),
    ("threshold", INF, "'threshold' is Infinity"),
    ("threshold", -INF, "'threshold' is -Infinity"),
    ("threshold", "0.6", "'threshold' must be a finite number"),
    ("threshold", True, "'threshold'"),
    ("threshold", None, "'threshold'"),
    ("window", 0, "window"),
    ("window", 2.5, "window"),
    ("window", "10", "window"),
    ("window", True, "window"),
    ("discrete", "false", "'discrete' must be true or false"),
    ("discrete", 0, "'discrete'"),
    ("ignore_first", -1, "'ignore_first'"),
    ("ignore_first", "1", "'ignore_first'"),
    ("ignore_first", INF, "'ignore_first' is Infinity"),
    ("rate_hz", 0, "'rate_hz'"),
    ("rate_hz", -10.0, "'rate_hz'"),
    ("rate_hz", "10", "'rate_hz'"),
    ("box", [0, 0, 100], "'box'"),
    ("box", [0, 0, 100, "80"], "'box'"),
    ("box", [0, 0, 100.0, 80], "'box'"),
    ("box", [0, -1, 100, 80], "'box'"),
    ("box", "0,0,100,80", "'box'"),
    ("semantic", "yes", "'semantic'"),
    ("region", "", "'region'"),
    ("region", 5, "'region'"),
    ("region", "en\u2028tire", "U+2028 LINE SEPARATOR"),
    ("prompt", 5, "'prompt'"),
    ("model", 5, "'model'"),
    ("model_dir", ["models"], "'model_dir'"),
    ("annotated", NAN, "'annotated' is NaN"),
    ("positive", "Melted butter", "needs both positive and negative"),
    ("treshold", 0.5, "unknown key 'treshold' (did you mean 'threshold'?)"),
    ("windw", 10, "did you mean 'window'?"),
    ("threshold", DELETE, "lacks threshold"),
]


@pytest.mark.parametrize(("key", "value", "expected"), RECOGNIZER_FAULTS, ids=lambda v: repr(v)[:30])
def test_every_recognizer_defect_is_refused_naming_the_file_and_key(tmp_path, key, value, expected):
    data = dict(GOOD_RECOGNIZER)
    set_key(data, (key,), value)
    path = tmp_path / "boil.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CookstateError) as caught:
        Recognizer.load(path)
    assert f"recognizer {path}" in str(caught.value) and expected in str(caught.value), str(caught.value)


def test_a_good_recognizer_file_loads_with_every_field(tmp_path):
    path = tmp_path / "boil.json"
    path.write_text(json.dumps(GOOD_RECOGNIZER))
    loaded = Recognizer.load(path)
    assert {k: getattr(loaded, k) for k in GOOD_RECOGNIZER} == GOOD_RECOGNIZER


@pytest.mark.parametrize(
    ("key", "value"), [("threshold", NAN), ("threshold", -INF), ("discrete", "false"), ("treshold", 0.1)]
)
def test_detect_refuses_a_bad_recognizer_with_exit_2(tmp_path, key, value):
    series = write_hand_made_series(tmp_path / "run", model="0123456789abcdef")
    data = dict(GOOD_RECOGNIZER, **{key: value})
    (tmp_path / "r.json").write_text(json.dumps(data))
    result = cli_in_process("detect", tmp_path / "r.json", series, "--json")
    assert result.returncode == 2 and "r.json" in result.stderr and key in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and result.stdout == ""


def write_hand_made_series(folder, model: str | None, region="entire", prompt="melting:b", values=None):
    values = values if values is not None else [0.1, 0.2, 0.7, 0.9, 0.95]
    folder.mkdir(parents=True, exist_ok=True)
    with SeriesWriter(folder / "series.csv") as writer:
        for i, value in enumerate(values):
            writer.write_frame([(i / 10, region, prompt, value, value)])
    write_json(folder / "run.json", {"model": model, "semantic": True, "status": "complete"})
    return folder / "series.csv"


def test_detect_on_a_series_of_another_model_is_refused_naming_both(tmp_path):
    recognizer = dict(GOOD_RECOGNIZER, window=1, ignore_first=0.0)
    (tmp_path / "r.json").write_text(json.dumps(recognizer))
    same = write_hand_made_series(tmp_path / "same", model=recognizer["model"])
    result = cli_in_process("detect", tmp_path / "r.json", same, "--json")
    assert result.returncode == 0 and json.loads(result.stdout) == {"detected": True, "t": 0.2, "semantic": True}
    other = write_hand_made_series(tmp_path / "other", model="fedcba9876543210")
    result = cli_in_process("detect", tmp_path / "r.json", other, "--json")
    assert result.returncode == 2 and result.stdout == ""
    assert "0123456789ab" in result.stderr and "fedcba987654" in result.stderr and str(other) in result.stderr


def test_relative_model_dir_is_resolved_against_the_recognizer_file(tmp_path, monkeypatch):
    (tmp_path / "robot" / "models" / "tiny").mkdir(parents=True)
    (tmp_path / "robot" / "recognizers").mkdir()
    path = tmp_path / "robot" / "recognizers" / "boil.json"
    path.write_text(json.dumps(dict(GOOD_RECOGNIZER, model_dir="../models/tiny")))
    monkeypatch.chdir(tmp_path)  # a cwd from which "../models/tiny" is somewhere else
    loaded = Recognizer.load(path)
    assert os.path.samefile(loaded.model_dir, tmp_path / "robot" / "models" / "tiny")
    loaded.save(tmp_path / "robot" / "copy.json")  # saved elsewhere: relative to its own folder again
    assert json.loads((tmp_path / "robot" / "copy.json").read_text())["model_dir"] == "models/tiny"


def test_calibrated_recognizer_finds_its_model_after_the_folder_moves(tiny_folder, tmp_path, monkeypatch):
    site = tmp_path / "site"
    shutil.copytree(tiny_folder, site / "model")
    video = make_video(site / "pot.avi", seconds=1.0)
    monkeypatch.chdir(site)  # relative paths on the command line, as a user types them
    assert cli_in_process("run", "model", "pot.avi", "--prompt", "melting:b", "--out", "run").returncode == 0
    result = cli_in_process("calibrate", "run", "--at", "0.5", "--region", "full", "--out", "r.json")
    assert result.returncode == 0, result.stderr
    assert json.loads((site / "r.json").read_text())["model_dir"] == "model"
    moved = shutil.move(site, tmp_path / "robot")
    monkeypatch.chdir(tmp_path)
    result = cli_in_process("detect", f"{moved}/r.json", f"{moved}/{video.name}", "--json")  # no --model: from the file
    assert result.returncode in (0, 1) and json.loads(result.stdout)["detected"] in (True, False), result.stderr


# -- series.csv and run.json -----------------------------------------------------------------------------------
@pytest.mark.parametrize("column", ["t", "p_pos", "sma"])
@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "NaN"])
def test_non_finite_numbers_in_a_series_are_refused_naming_the_line(tmp_path, column, bad):
    row = {"t": "0.2", "p_pos": "0.5", "sma": "0.5"} | {column: bad}
    path = tmp_path / "series.csv"
    path.write_text(
        f"t,region,prompt,p_pos,sma\n0.1,entire,melting:b,0.4,0.4\n{row['t']},entire,melting:b,{row['p_pos']},"
        f"{row['sma']}\n"
    )
    with pytest.raises(CookstateError, match=rf"series\.csv, line 3: {column} is "):
        read_series(path)
    if bad == "nan":
        result = cli_in_process("select", path, "--json")
        assert result.returncode == 2 and "line 3" in result.stderr and "Traceback" not in result.stderr


def test_the_writer_refuses_a_non_finite_score_before_writing_it(tmp_path):
    with SeriesWriter(tmp_path / "series.csv") as writer:
        writer.write_frame([(0.0, "entire", "melting:b", 0.5, 0.5)])
        with pytest.raises(CookstateError, match="scores must be finite"):
            writer.write_frame([(0.1, "entire", "melting:b", float("nan"), 0.5)])
    assert len(read_series(tmp_path / "series.csv").get("entire", "melting:b").t) == 1  # what was written stays


def test_a_damaged_run_json_beside_a_series_is_refused_naming_the_key(tmp_path):
    series = write_hand_made_series(tmp_path / "run", model="abc")
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    (tmp_path / "run" / "run.json").write_text(json.dumps(dict(meta, semantic="false")))
    with pytest.raises(CookstateError, match=r"run\.json: 'semantic' must be true or false"):
        read_series(series)
    (tmp_path / "run" / "run.json").write_text(json.dumps(dict(meta, rate_hz=NAN)))
    with pytest.raises(CookstateError, match=r"run\.json: 'rate_hz' is NaN"):
        read_series(series)


# -- any name, any sentence ------------------------------------------------------------------------------------
HEADER = "t,region,prompt,p_pos,sma\n"
LINE_BREAKS = "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"
AWKWARD = LINE_BREAKS + "\x00\t\x7f\udcff\ud800" + "\",' ;\\=:#\ufeff\u200d\u0301"
text_with_awkward_characters = st.text(st.one_of(st.characters(), st.sampled_from(AWKWARD)), min_size=0, max_size=12)


def should_be_refused(text: str) -> bool:
    """The documented rule, stated independently: blank, or a control, line-break or lone-surrogate character."""
    return not text.strip() or any(unicodedata.category(c) in ("Cc", "Cs", "Zl", "Zp") for c in text)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(regions=st.lists(text_with_awkward_characters, min_size=1, max_size=3), prompt=text_with_awkward_characters)
def test_names_are_refused_or_read_back_identically(tmp_path, regions, prompt):
    refused = [name for name in [*regions, prompt] if should_be_refused(name)]
    for name in regions:
        if should_be_refused(name):
            with pytest.raises(CookstateError, match="region name"):
                Region(name, 0, 0, 10, 10)
        else:
            assert Region(name, 0, 0, 10, 10).name == name
            assert name.splitlines() == [name]  # Python's own definition of a line break agrees with the rule
    path = tmp_path / "names" / "series.csv"
    frames = [[(t / 10, region, prompt, t / 7, t / 9) for region in dict.fromkeys(regions)] for t in range(3)]
    writer = SeriesWriter(path)
    try:
        if refused:  # the writer shares the rule: such a row is never written
            with pytest.raises(CookstateError, match="contains|non-empty"):
                for frame in frames:
                    writer.write_frame(frame)
            return
        for frame in frames:
            writer.write_frame(frame)
    finally:
        writer.close()
    table = read_series(path)
    assert set(table.series) == {(region, prompt) for region in regions}
    for region in regions:
        series = table.get(region, prompt)
        assert list(series.t) == [0.0, 0.1, 0.2] and list(series.p_pos) == [0 / 7, 1 / 7, 2 / 7]
        assert list(series.sma) == [0 / 9, 1 / 9, 2 / 9]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(positive=text_with_awkward_characters, negative=text_with_awkward_characters)
def test_sentences_are_refused_or_read_back_identically(tmp_path, positive, negative):
    if should_be_refused(positive) or should_be_refused(negative):
        with pytest.raises(CookstateError, match="sentence"):
            PromptPair.adhoc(positive, negative)
        return
    pair = PromptPair.adhoc(positive, negative)
    folder = tmp_path / "sentences"
    folder.mkdir(exist_ok=True)
    (folder / "series.csv").write_text("t,region,prompt,p_pos,sma\n")
    write_json(folder / "run.json", {"prompts": {pair.name: {"positive": positive, "negative": negative}}})
    assert RunRecord.read(folder).prompts.prompts == (Prompt(pair.name, positive, negative),)
    recognizer = Recognizer(threshold=0.5, region="pot", positive=positive, negative=negative)
    recognizer.save(folder / "r.json")
    loaded = Recognizer.load(folder / "r.json")
    assert (loaded.positive, loaded.negative, loaded.prompt) == (positive, negative, pair.name)


@pytest.mark.parametrize("char", LINE_BREAKS)
def test_a_hand_made_series_with_a_line_break_in_a_quoted_name_is_refused_naming_it(tmp_path, char):
    path = tmp_path / "series.csv"
    path.write_text(f'{HEADER}0.0,entire,melting:b,0.5,0.5\n0.1,"pot{char}lid",melting:b,0.5,0.5\n', newline="")
    code = re.escape(f"U+{ord(char):04X}")  # a quoted \n or \r spans two lines of the file
    with pytest.raises(CookstateError, match=rf"series\.csv, line [34]: region name 'pot.*lid' contains {code}"):
        read_series(path)


def test_run_refuses_a_line_separator_in_a_region_name_before_any_work(tiny_folder, tmp_path):
    video = make_video(tmp_path / "v.avi", seconds=0.5)
    out = tmp_path / "out"
    result = cli_in_process(
        "run", tiny_folder, video, "--region", "pot\u2028lid=0,0,50,50", "--prompt", "melting:b", "--out", out
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "region name 'pot\\u2028lid' contains U+2028 LINE SEPARATOR" in result.stderr
    assert not out.exists()


def test_run_refuses_an_argument_that_is_not_utf8_before_any_work(tiny_folder, tmp_path):
    video = make_video(tmp_path / "v.avi", seconds=0.5)
    out = tmp_path / "out"
    region = b"pot\xff=0,0,50,50"  # Python turns the undecodable byte of argv into the lone surrogate U+DCFF
    command = [sys.executable, "-m", "cookstate.cli", "run", str(tiny_folder), str(video), "--region", region]
    command += ["--prompt", "melting:b", "--out", str(out)]
    result = subprocess.run(command, capture_output=True, text=True, env=dict(os.environ, LC_ALL="C.UTF-8"))
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "U+DCFF" in result.stderr and "not valid UTF-8" in result.stderr
    assert not out.exists()


def test_adhoc_sentence_with_a_vertical_tab_is_refused_saying_which_character(tiny_folder, photos):
    result = cli_in_process(
        "score", tiny_folder, photos[0], "--positive", "Boiling\vwater", "--negative", "Still water"
    )
    assert result.returncode == 2 and "U+000B LINE TABULATION" in result.stderr and "positive" in result.stderr


# -- JSON in and out; evaluation plans -------------------------------------------------------------------------
def test_json_is_written_only_when_valid(tmp_path):
    with pytest.raises(CookstateError, match="NaN or infinite"):
        write_json(tmp_path / "x.json", {"threshold": float("nan")})
    assert not (tmp_path / "x.json").exists()
    with pytest.raises(CookstateError, match="the output"):
        json_text([1.0, float("-inf")], "the output")
    write_json(tmp_path / "y.json", {"nested": [{"t": 1.5}]})
    assert read_json(tmp_path / "y.json", "test file") == {"nested": [{"t": 1.5}]}


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400", "-2E+999"])
def test_json_reads_refuse_non_finite_numbers_naming_the_key(tmp_path, literal):
    path = tmp_path / "x.json"
    path.write_text(f'{{"a": {{"b": [1, {literal}]}}}}')
    with pytest.raises(CookstateError, match=rf"'a\.b\[1\]' is {literal.replace('+', '[+]')}; numbers must be finite"):
        read_json(path, "test file")


GOOD_PLAN = """
model = "models/tiny"
prompts = ["melting:a", "melting:b"]
{top}
[regions]
entire = [0, 0, 100, 80]
[reference]
video = "ref.avi"
annotated = {annotated}
[[unknown]]
video = "same.avi"
annotated = 3.0
"""
PLAN_FAULTS = [
    ("rate = nan", "'rate' is nan"),
    ("rate = inf", "'rate' is inf"),
    ("rate = 0", "'rate' must be a number of Hz > 0 and ≤ 1000"),
    ("rate = 1e307", "'rate' must be a number of Hz > 0 and ≤ 1000"),
    ("window = 10000000000000000000000", "'window' must be a whole number of samples from 1 to 1000000"),
    ('rate = "10"', "'rate'"),
    ("window = 0", "'window'"),
    ("window = 2.5", "'window'"),
    ('discrete = "false"', "'discrete' must be true or false"),
    ("ignore_first = -inf", "'ignore_first' is -inf"),
    ("ignore_first = -1", "'ignore_first'"),
    ("ignor_first = 2", "unknown key 'ignor_first' (did you mean 'ignore_first'?)"),
    ("topic = 5", "'topic'"),
]


@pytest.mark.parametrize(("top", "expected"), PLAN_FAULTS)
def test_every_plan_defect_is_refused_naming_the_file_and_key(tmp_path, top, expected):
    path = tmp_path / "plan.toml"
    path.write_text(GOOD_PLAN.format(top=top, annotated="2.0"))
    with pytest.raises(CookstateError) as caught:
        EvaluationPlan.load(path)
    assert str(path) in str(caught.value) and expected in str(caught.value), str(caught.value)


@pytest.mark.parametrize(("annotated", "expected"), [("nan", "'reference.annotated' is nan"), ("-1", "annotated")])
def test_a_plan_with_a_bad_annotated_time_is_refused(tmp_path, annotated, expected):
    path = tmp_path / "plan.toml"
    path.write_text(GOOD_PLAN.format(top="", annotated=annotated))
    with pytest.raises(CookstateError, match=expected):
        EvaluationPlan.load(path)


def test_a_plan_with_a_line_break_in_a_region_name_is_refused_naming_the_plan(tmp_path):
    path = tmp_path / "plan.toml"
    path.write_text(GOOD_PLAN.format(top="", annotated="2").replace("entire =", '"pot\\u2028lid" ='))
    with pytest.raises(CookstateError, match=r"plan\.toml: region name 'pot\\u2028lid' contains U\+2028"):
        EvaluationPlan.load(path)


def test_a_good_plan_loads(tmp_path):
    path = tmp_path / "plan.toml"
    path.write_text(GOOD_PLAN.format(top="rate = 5\nwindow = 3\ndiscrete = true\nignore_first = 1", annotated="2"))
    plan = EvaluationPlan.load(path)
    assert (plan.rate_hz, plan.window, plan.discrete, plan.ignore_first) == (5.0, 3, True, 1.0)
    assert plan.reference.annotated == 2.0 and [r.box for r in plan.regions] == [[0, 0, 100, 80]]
    assert plan.model_dir == tmp_path / "models" / "tiny" and plan.unknown[0].name == "same"


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--window", "10000000000000000000000"),
        ("--rate", "1e307"),
        ("--timeout", "1e300"),
        ("--threads", "100000"),
    ],
)
def test_absurd_numbers_are_refused_at_parsing_naming_the_flag(tmp_path, flag, value):
    """Each used to pass and fail later with a traceback (deque(maxlen=1e22) overflowed, a 1e307 Hz tick count
    overflowed after 18 s of video, a 1e300 s wait overflowed)."""
    result = cli_in_process(
        "run", tmp_path / "model", tmp_path / "v.avi", "--prompt", "melting:b", flag, value, "--out", tmp_path / "o"
    )
    assert result.returncode == 2 and flag in result.stderr and "Traceback" not in result.stderr, result.stderr


def test_a_recognizer_with_an_absurd_window_or_rate_is_refused_naming_the_key(tmp_path):
    from cookstate.runtime.method.recognizer import Recognizer

    for key, value in (("window", 10**22), ("rate_hz", 1e307)):
        path = tmp_path / f"{key}.json"
        path.write_text(
            json.dumps(
                {
                    "model": None,
                    "region": "a",
                    "prompt": "melting:b",
                    "window": 10,
                    "threshold": 0.5,
                    "discrete": False,
                    key: value,
                }
            )
        )
        with pytest.raises(CookstateError, match=f"{path}: '{key}'"):
            Recognizer.load(path)


def test_detect_on_a_hand_made_series_says_the_weights_are_unknown_not_semantic(tmp_path):
    series = tmp_path / "hand.csv"
    series.write_text(
        "t,region,prompt,p_pos,sma\n" + "".join(f"{i / 10},pot,melting:b,0.{i},0.{i}\n" for i in range(9))
    )
    recognizer = tmp_path / "r.json"
    recognizer.write_text(
        json.dumps(
            {"model": None, "region": "pot", "prompt": "melting:b", "window": 1, "threshold": 0.5, "discrete": False}
        )
    )
    result = cli_in_process("detect", recognizer, series, "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout) == {"detected": True, "t": 0.5, "semantic": None}  # unknown, not true
    assert "unknown" in result.stderr and "not a recognition result" in result.stderr


def test_every_writer_creates_its_missing_parent_folders(tmp_path):
    series = tmp_path / "s.csv"
    series.write_text(
        "t,region,prompt,p_pos,sma\n" + "".join(f"{i / 10},pot,melting:b,0.{i},0.{i}\n" for i in range(9))
    )
    out = tmp_path / "new" / "dir" / "r.json"
    result = cli_in_process("calibrate", series, "--at", "0.4", "--region", "pot", "--out", out)
    assert result.returncode == 0, result.stderr  # was exit 1 naming a temporary file
    assert json.loads(out.read_text())["threshold"] == pytest.approx(0.2)  # the SMA of 0.0 .. 0.4


def test_a_second_embed_into_one_model_folder_is_refused_while_the_first_writes(
    tiny_folder, copy_folder, tmp_path, fresh_cache
):
    import time

    folder = copy_folder(tiny_folder)
    many = tmp_path / "many.toml"
    many.write_text(
        "[lab]\n" + "".join(f'p{i} = {{ positive = "Water {i}", negative = "Ice {i}" }}\n' for i in range(400))
    )
    few = tmp_path / "few.toml"
    few.write_text('[other]\na = { positive = "Hot", negative = "Cold" }\n')
    code = f"import sys\nfrom cookstate.cli import main\nsys.exit(main(['embed', {str(folder)!r}, '--prompts', {str(many)!r}]))"
    first = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    lock = folder / ".cookstate.lock"
    deadline = time.monotonic() + 60
    while not (lock.exists() and lock.read_text().strip() == str(first.pid)):
        assert first.poll() is None and time.monotonic() < deadline, "the first embed never took the folder"
        time.sleep(0.01)
    second = cli_in_process("embed", folder, "--prompts", few)
    assert first.wait(timeout=300) == 0, first.stderr.read()
    assert second.returncode == 2 and f"being written by another cookstate process (pid {first.pid})" in second.stderr
    model = Model(folder)  # the folder the first embed finished is whole
    assert "lab:p399" in model.prompt_names and "other:a" not in model.prompt_names


def test_calibrate_on_random_weights_says_so_and_detect_names_the_override_for_a_moved_model(tmp_path):
    series = tmp_path / "run" / "series.csv"
    series.parent.mkdir()
    series.write_text(
        "t,region,prompt,p_pos,sma\n" + "".join(f"{i / 10},pot,melting:b,0.{i},0.{i}\n" for i in range(9))
    )
    (tmp_path / "run" / "run.json").write_text(json.dumps({"semantic": False, "status": "complete"}))
    out = tmp_path / "r.json"
    result = cli_in_process("calibrate", series, "--at", "0.4", "--region", "pot", "--out", out)
    assert result.returncode == 0 and "random weights" in result.stderr
    data = json.loads(out.read_text())
    data["model_dir"] = str(tmp_path / "gone" / "vit-b-32")  # as after copying the recognizer to another PC
    out.write_text(json.dumps(data))
    result = cli_in_process("detect", out, tmp_path / "video.mp4")
    assert result.returncode == 2 and "--model" in result.stderr and "gone" in result.stderr
