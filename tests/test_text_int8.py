"""The int8 text tower follows the image tower's rule (text.py, int8check.py): exported with check sentences and
their fp32 embeddings, kept only where it matches fp32 on them on the CPU that runs it, cached apart from fp32's
embeddings, and (on a real ViT-B-32 text tower, random weights) keeping fp32's top-10 candidates in order."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_in_process, make_video, record_file

from cookstate.runtime.stored.embeddingfile import Embeddings
from cookstate.runtime.stored.rescore import rank_candidates
from cookstate.runtime.towers.int8check import MIN_INT8_COSINE
from cookstate.runtime.towers.manifest import read_manifest, write_manifest
from cookstate.runtime.towers.scoring import TextSide
from cookstate.runtime.towers.texttower import TEXT_CHECK_EMBEDDINGS, TEXT_CHECK_TOKENS, TextEncoder, choose_text_tower

SENTENCES = [
    "Boiling water",
    "Still water in a pot",
    "Butter that has melted and turned to liquid",
    "golden brown onions",
    "raw egg white, clear and runny",
]


def _eight_bit_signed(folder: Path) -> None:
    """The text graph quantised as the image tower is but with 8-bit signed weights: accurate with VNNI, its
    16-bit pair sums saturate without (issue 26's fault)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(folder / "text_encoder.onnx"), str(folder / "text_encoder.int8.onnx"),
                     op_types_to_quantize=["MatMul", "Gemm"], weight_type=QuantType.QInt8, per_channel=True)  # fmt: skip
    record_file(folder, "text_encoder.int8.onnx")


def test_the_export_keeps_an_int8_text_tower_with_its_check_sentences(tiny_folder):
    facts = read_manifest(tiny_folder)["text_encoder"]
    entry = facts["int8"]
    assert entry["quantized"] is True and entry["min_cosine_vs_fp32"] >= MIN_INT8_COSINE
    tokens = np.load(tiny_folder / TEXT_CHECK_TOKENS)
    embeddings = np.load(tiny_folder / TEXT_CHECK_EMBEDDINGS)
    assert tokens.dtype == np.int64 and tokens.shape == (32, facts["context_length"])
    assert embeddings.dtype == np.float32 and embeddings.shape == (32, read_manifest(tiny_folder)["embed_dim"])
    assert len({row.tobytes() for row in tokens}) == 32  # 32 different sentences, one cut at the context
    assert (tokens[:, -1] != 0).sum() == 1
    # the stored fp32 embeddings are the fp32 graph's
    fp32 = TextEncoder(tiny_folder, read_manifest(tiny_folder), 1)
    got = np.concatenate([fp32._session.run(None, {fp32._input_name: tokens[i : i + 1]})[0] for i in range(32)])
    assert np.array_equal(got, embeddings)


def test_int8_text_is_checked_here_once_then_cached_and_embeds_apart_from_fp32(tiny_folder, fresh_cache):
    int8 = TextSide.open(tiny_folder, threads=1, text_precision="int8")
    vectors = int8.embed_sentences(SENTENCES)
    record = int8.text_encoder.record()
    assert record["precision"] == "int8" and record["checked"] == "here", record
    assert record["min_cosine_vs_fp32"] >= MIN_INT8_COSINE and record["file"] == "text_encoder.int8.onnx"
    assert int8.sentences_embedded == len(SENTENCES)
    again = TextSide.open(tiny_folder, threads=1, text_precision="int8")
    assert np.array_equal(again.embed_sentences(SENTENCES), vectors)
    assert again.sentences_from_cache == len(SENTENCES) and again.text_encoder.checked == "cached"
    # fp32 has its own cache entries: nothing int8 made is taken for fp32's
    fp32 = TextSide.open(tiny_folder, threads=1)
    exact = fp32.embed_sentences(SENTENCES)
    assert fp32.sentences_embedded == len(SENTENCES) and fp32.sentences_from_cache == 0
    assert fp32.text_encoder.precision == "fp32" and not np.array_equal(exact, vectors)
    assert np.min(np.sum(exact * vectors, axis=1)) > 0.99  # close, not the gate: these are not the check sentences


def test_an_int8_sentence_does_not_depend_on_the_sentences_beside_it(tiny_folder, fresh_cache):
    """Dynamic int8 takes one activation scale per run, so int8 embeds one sentence a run: the sentence cache
    by text holds, and a candidate scores the same whatever it was embedded with."""
    manifest = read_manifest(tiny_folder)
    encoder = TextEncoder(tiny_folder, manifest, 1, choose_text_tower(tiny_folder, manifest, "int8"))
    assert encoder.choice.precision == "int8"
    many = SENTENCES * 4 + [f"pot number {i}" for i in range(20)]
    together = encoder(many)
    alone = np.concatenate([encoder([s]) for s in many])
    assert np.array_equal(together, alone)


def test_an_int8_text_tower_inaccurate_here_warns_once_and_fp32_embeds(tiny_folder, copy_folder, tmp_path, fresh_cache):
    folder = copy_folder(tiny_folder)
    # the check's fp32 embeddings spoiled: any int8 graph now misses them, on any CPU
    rng = np.random.default_rng(0)
    spoiled = rng.normal(size=np.load(folder / TEXT_CHECK_EMBEDDINGS).shape).astype(np.float32)
    np.save(folder / TEXT_CHECK_EMBEDDINGS, spoiled)
    record_file(folder, TEXT_CHECK_EMBEDDINGS)
    code = (
        "import sys\nfrom cookstate.runtime.towers.scoring import TextSide\n"
        f"for _ in range(2):\n    t = TextSide.open({str(folder)!r}, threads=1, text_precision='int8')\n"
        f"    t.embed_sentences({SENTENCES!r})\n"
        "print(t.text_encoder.precision, t.text_encoder.min_cosine_vs_fp32)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    precision, cosine = result.stdout.split()
    assert precision == "fp32" and float(cosine) < MIN_INT8_COSINE
    warnings = [line for line in result.stderr.splitlines() if "fp32 text tower runs instead" in line]
    assert len(warnings) == 1 and "text tower" in warnings[0] and str(folder) in warnings[0], result.stderr
    # what ran is the fp32 graph, bit for bit
    exact = TextSide.open(tiny_folder, threads=1).embed_sentences(SENTENCES)
    fell_back = TextSide.open(folder, threads=1, text_precision="int8")
    assert np.array_equal(fell_back.embed_sentences(SENTENCES), exact)


def test_a_folder_without_an_int8_text_tower_runs_fp32_and_says_why(tiny_folder, copy_folder, fresh_cache, capsys):
    folder = copy_folder(tiny_folder)
    manifest = read_manifest(folder)
    del manifest["text_encoder"]["int8"]
    write_manifest(folder, manifest)
    choice = choose_text_tower(folder, read_manifest(folder), "int8")
    assert choice.precision == "fp32" and "no int8 text tower" in choice.reason and "--quantize int8" in choice.reason
    assert "fp32 text tower runs instead" in capsys.readouterr().err
    with pytest.raises(Exception, match="--require-int8 refuses"):
        choose_text_tower(folder, read_manifest(folder), "int8", require_int8=True)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda a: a.astype(np.int32), "must hold int64 token ids"),
        (lambda a: a[:, :10], "must hold int64 token ids"),
        (lambda a: a + 50000, "must hold int64 token ids"),
    ],
)
def test_damaged_check_sentences_are_refused_naming_the_file(tiny_folder, copy_folder, fresh_cache, damage, message):
    folder = copy_folder(tiny_folder)
    np.save(folder / TEXT_CHECK_TOKENS, damage(np.load(folder / TEXT_CHECK_TOKENS)))
    record_file(folder, TEXT_CHECK_TOKENS)
    with pytest.raises(Exception, match=message) as raised:
        choose_text_tower(folder, read_manifest(folder), "int8")
    assert str(folder / TEXT_CHECK_TOKENS) in str(raised.value)


def test_on_a_cpu_without_vnni_the_text_recipe_holds_and_8_bit_signed_weights_are_caught(
    tiny_folder, copy_folder, tmp_path
):
    """Why the text tower's weights are unsigned 8-bit: onnxruntime's u8 x u8 products never saturate, where u8 x
    s8 pair sums do without VNNI (QEMU's Haswell model: AVX2 and FMA, no AVX-512, no VNNI)."""
    qemu = shutil.which("qemu-x86_64")
    assert qemu, "qemu-x86_64 is needed to emulate a CPU without VNNI: apt-get install qemu-user (as .ci/run does)"
    signed = copy_folder(tiny_folder)
    _eight_bit_signed(signed)
    # one emulated process (its start-up is most of the cost), each folder's verdict in a cache folder of its own
    code = (
        "import json, os, sys\nfrom cookstate.runtime.towers.manifest import read_manifest\n"
        "from cookstate.runtime.towers.texttower import choose_text_tower\n"
        "for name, folder, cache in zip(sys.argv[1::3], sys.argv[2::3], sys.argv[3::3]):\n"
        "    os.environ['COOKSTATE_CACHE_DIR'] = cache\n"
        "    print(name, json.dumps(choose_text_tower(folder, read_manifest(folder), 'int8', 1).record()))\n"
    )
    folders = {"recipe": tiny_folder, "8-bit-signed": signed}
    argv = [str(part) for name, folder in folders.items() for part in (name, folder, tmp_path / f"cache-{name}")]
    result = subprocess.run([qemu, "-cpu", "Haswell", sys.executable, "-c", code, *argv],
                            capture_output=True, text=True, timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    lines = [line.split(" ", 1) for line in result.stdout.splitlines() if line.split(" ", 1)[0] in folders]
    verdicts = {name: json.loads(record) for name, record in lines}
    assert set(verdicts) == set(folders), result.stdout
    print({name: record["min_cosine_vs_fp32"] for name, record in verdicts.items()})
    assert verdicts["recipe"]["precision"] == "int8"
    assert verdicts["recipe"]["min_cosine_vs_fp32"] >= MIN_INT8_COSINE
    assert verdicts["8-bit-signed"]["precision"] == "fp32"
    assert verdicts["8-bit-signed"]["min_cosine_vs_fp32"] < MIN_INT8_COSINE


def _candidates(count: int) -> list[tuple[str, str]]:
    foods = ["water", "butter", "egg white", "onions", "milk", "sugar", "chocolate", "rice", "pasta", "sauce"]
    states = [
        ("boiling hard", "not boiling"),
        ("melted", "solid"),
        ("set and opaque", "runny and clear"),
        ("golden brown", "pale and raw"),
    ]
    pairs = [(f"{food} {on}", f"{food} {off}") for food in foods for on, off in states]
    return pairs[:count]


def _stored_runs(folder: Path, tmp_path: Path, *extra: str) -> list[Embeddings]:
    runs = []
    for seed in (11, 12):
        video = make_video(tmp_path / f"ref{seed}.avi", seconds=6.0, fps=10, seed=seed)
        out = tmp_path / f"run{seed}"
        result = cli_in_process("run", folder, video, "--region", "pot=40,30,240,180", "--region", "rim=0,0,320,60",
                     "--prompt", "vaporization:a", "--out", out, *extra)  # fmt: skip
        assert result.returncode == 0, result.stderr
        runs.append(Embeddings.load(out))
    return runs


def test_screening_with_int8_text_keeps_fp32s_top_10_in_order_on_vitb32(vitb32_folder, tmp_path, fresh_cache):
    """The issue's rank rule on ViT-B-32's real text tower (random weights: slopes prove the machinery, not which
    sentence recognises a change), 40 candidate pairs on two stored runs. int8 text embeddings alone move slopes
    enough to swap close candidates (printed); select --text-int8 ranks the best again with fp32, so its top 10
    per region is fp32's, in fp32's order."""
    from cookstate.runtime.stored.rescore import screen_then_rank
    from cookstate.runtime.towers.prompts import PromptPair

    runs = _stored_runs(vitb32_folder, tmp_path, "--int8")
    pairs = [PromptPair.adhoc(p, n) for p, n in _candidates(40)]
    exact = TextSide.open(vitb32_folder, threads=2)
    screen = TextSide.open(vitb32_folder, threads=2, text_precision="int8")
    fp32 = rank_candidates(runs, exact, pairs)
    int8 = rank_candidates(runs, screen, pairs)
    assert exact.text_encoder.precision == "fp32" and screen.text_encoder.precision == "int8"
    changes = [abs(a["slope"] - b["slope"]) / abs(b["slope"]) for a in int8 for b in fp32
               if (a["region"], a["prompt"]) == (b["region"], b["prompt"])]  # fmt: skip
    moved = sum(a["prompt"] != b["prompt"] for a, b in zip(int8[:10], fp32[:10]))
    print(f"int8 alone: median slope change {np.median(changes):.1%}, {moved} of fp32's top 10 rows moved")
    rows = screen_then_rank(runs, exact, screen, pairs, top=10)
    assert len(rows) == len(fp32) and sum(row["text"] == "int8 screen" for row in rows) > 0
    for region in ("pot", "rim"):
        want = [r for r in fp32 if r["region"] == region][:10]
        got = [r for r in rows if r["region"] == region][:10]
        assert [r["prompt"] for r in got] == [r["prompt"] for r in want], region
        assert all(r["text"] == "fp32" for r in got)
        # the same slopes: only the float rounding of a matrix product of another width differs
        assert np.allclose([r["slope"] for r in got], [r["slope"] for r in want], rtol=1e-6, atol=0)
        assert [r["best"] for r in got] == [r["best"] for r in want]


def test_select_text_int8_shows_fp32s_top_rows_and_marks_the_screened_ones(tiny_folder, tmp_path, fresh_cache):
    runs = _stored_runs(tiny_folder, tmp_path)
    candidates = tmp_path / "candidates.toml"
    lines = [f'[c{i}]\na = {{ positive = "{p}", negative = "{n}" }}' for i, (p, n) in enumerate(_candidates(24))]
    candidates.write_text("\n".join(lines) + "\n")
    args = ["select", *(run.folder for run in runs), "--prompts", candidates, "--json"]
    plain = cli_in_process(*args)
    screened = cli_in_process(*args, "--text-int8", "--top", "3")
    assert plain.returncode == 0 and screened.returncode == 0, plain.stderr + screened.stderr
    want, got = json.loads(plain.stdout), json.loads(screened.stdout)
    assert len(got) == 3 and all(row["text"] == "fp32" for row in got)
    pot = [r["prompt"] for r in want if r["region"] == "pot"][:3]
    assert [r["prompt"] for r in got if r["region"] == "pot"] == pot[: len([r for r in got if r["region"] == "pot"])]
    # the fp32 embeddings of the re-ranked candidates came from the plain select's cache entries
    assert "new sentences with the int8 text tower" in screened.stderr, screened.stderr
    assert "sentences from the sentence cache" in screened.stderr
    table = cli_in_process(*args[:-1], "--text-int8")
    assert table.returncode == 0, table.stderr
    assert "[int8 screen]" in table.stdout and "ranked by the int8 text tower only" in table.stdout
