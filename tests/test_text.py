"""New prompts on the robot: the ONNX text tower and tokenizer against open_clip, and the ad-hoc path."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import cli, cli_in_process, run_torch_free

from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.texttower import TextEncoder

SENTENCES = [
    "Boiling and bubbling water",
    "Not boiling liquid water",
    "Melted liquid butter",
    "Unmelted solid butter",
    "Cooked and whitened egg",
    "Uncooked and raw egg",
    "Sauteed and candied onions",
    "Still raw and white onions",
    "A pot of pasta water at a rolling boil, with steam rising from the surface and big bubbles everywhere "
    "breaking at the top, next to a wooden spoon and a box of salt on the counter by the stove",
    "crème brûlée at 100°C",
    "日本語のテキスト",
    "it's 3.5 kg &amp; done",
]


def open_clip_text(model_name, checkpoint, sentences):
    import open_clip
    import torch

    model = open_clip.create_model(model_name, pretrained=str(checkpoint)).eval()
    tokenizer = open_clip.get_tokenizer(model_name)
    with torch.no_grad():
        embeddings = model.encode_text(tokenizer(sentences))
        return (embeddings / embeddings.norm(dim=-1, keepdim=True)).numpy()


@pytest.mark.parametrize("which", ["vitb32", "tiny"])
def test_onnx_text_tower_matches_encode_text(which, request):
    folder = request.getfixturevalue(f"{which}_folder")
    checkpoint = request.getfixturevalue(f"{which}_checkpoint")
    manifest = json.loads((folder / "manifest.json").read_text())
    facts = manifest["text_encoder"]
    assert (facts["context_length"], facts["tokenizer"], facts["attention_mask"], facts["pooling"]) == (
        77,
        "clip-bpe",
        "causal",
        "argmax",
    )
    assert facts["eot_token_id"] == 49407 and facts["sot_token_id"] == 49406
    ours = TextEncoder(folder, manifest, threads=2)(SENTENCES)
    reference = open_clip_text(manifest["model"], checkpoint, SENTENCES)
    cosines = np.sum(ours * reference, axis=1)
    assert np.all(cosines >= 0.9999), cosines


def test_one_word_apart_gives_different_embeddings(vitb32_folder):
    manifest = json.loads((vitb32_folder / "manifest.json").read_text())
    encoder = TextEncoder(vitb32_folder, manifest, threads=2)
    positive, negative = encoder(["Melted liquid butter", "Unmelted liquid butter"])
    assert float(positive @ negative) < 0.999


def padding_sensitivity(onnx_path, tokenizer) -> float:
    """Max change of the embedding when the padding after the end-of-text token changes. With the causal
    mask the end-of-text position never sees what follows it, so this is ~0; without it, it is not."""
    from cookstate.runtime.towers.ortsession import make_session

    session = make_session(onnx_path, threads=2)
    tokens = tokenizer(["Melted liquid butter", "Boiling and bubbling water"])
    noisy = tokens.copy()
    for row in noisy:
        end = int(np.argmax(row == tokenizer.eot_token_id))
        row[end + 1 :] = np.random.default_rng(0).integers(1, 49000, size=row.size - end - 1)
    clean = session.run(None, {"tokens": tokens})[0]
    return float(np.max(np.abs(session.run(None, {"tokens": noisy})[0] - clean)))


@pytest.mark.parametrize("which", ["vitb32", "tiny"])
def test_exported_text_tower_keeps_the_causal_mask(which, request):
    from cookstate.runtime.towers.tokenizer import ClipTokenizer

    folder = request.getfixturevalue(f"{which}_folder")
    assert padding_sensitivity(folder / "text_encoder.onnx", ClipTokenizer()) < 1e-5


def test_the_mask_guard_catches_an_export_without_the_mask(tiny_config, tiny_checkpoint, tmp_path):
    """The known trap, made on purpose: the same tower exported with its mask dropped fails the guard."""
    import open_clip
    import torch

    from cookstate.export.onnxexport import export_onnx, normalized_towers
    from cookstate.runtime.towers.tokenizer import ClipTokenizer

    model = open_clip.create_model("cookstate-tiny", pretrained=str(tiny_checkpoint)).eval()
    model.attn_mask = None
    _, text_tower = normalized_towers(model)
    tokens = torch.from_numpy(ClipTokenizer()(["a", "b"]))
    export_onnx(text_tower, tokens, tmp_path / "unmasked.onnx", "tokens")
    assert padding_sensitivity(tmp_path / "unmasked.onnx", ClipTokenizer()) > 1e-3


def test_adhoc_sentences_equal_exported_prompt_sets(vitb32_folder, photos):
    """The Done-when of the issue: --positive/--negative gives the numbers of the exported set."""
    exported = cli("score", vitb32_folder, photos[1], "--prompt", "melting:b", "--json", torch_free=True)
    adhoc = cli(
        "score",
        vitb32_folder,
        photos[1],
        "--positive",
        "Melted liquid butter",
        "--negative",
        "Unmelted solid butter",
        "--json",
        torch_free=True,
    )
    assert exported.returncode == 0 and adhoc.returncode == 0, adhoc.stderr
    a, b = json.loads(exported.stdout), json.loads(adhoc.stdout)
    assert b["prompt"].startswith("adhoc:")
    for key in ("cos_pos", "cos_neg", "p_pos"):
        assert b[key] == pytest.approx(a[key], abs=2e-5), key


def test_adhoc_embeddings_are_cached_by_text(tiny_folder, monkeypatch, fresh_cache):
    from cookstate.runtime.towers import texttower as text

    batches = []
    embed = text.TextEncoder.encode
    monkeypatch.setattr(text.TextEncoder, "encode", lambda self, s: batches.append(list(s)) or embed(self, s))
    model = Model(tiny_folder)
    first = model.adhoc_pair("Boiling water", "Still water")
    assert model.adhoc_pair("Boiling water", "Still water") == first
    model.embed_sentences(["Boiling water", "Still water"])
    model.embed_sentences(["Something new", "Boiling water", "Something new"])
    assert batches == [["Boiling water", "Still water"], ["Something new"]]
    with pytest.raises(Exception, match="non-empty"):
        model.adhoc_pair("", "Still water")


def test_text_tower_is_released_after_embedding_and_reloaded_for_new_sentences(tiny_folder, monkeypatch, fresh_cache):
    import gc
    import weakref

    from cookstate.runtime.towers import texttower as text

    encoders = []
    embed = text.TextEncoder.encode
    monkeypatch.setattr(
        text.TextEncoder, "encode", lambda self, s: encoders.append(weakref.ref(self)) or embed(self, s)
    )
    model = Model(tiny_folder)
    model.embed_sentences(["Boiling water", "Still water"])
    gc.collect()
    assert len(encoders) == 1 and encoders[0]() is None  # nothing holds the tower once the sentences are in
    # a sentence that arrives later (the ROS node's case) loads the tower again and gets the same numbers
    late = model.embed_sentences(["Melted liquid butter"])
    gc.collect()
    assert len(encoders) == 2 and encoders[1]() is None
    fresh = TextEncoder(tiny_folder, model.manifest, threads=2)(["Melted liquid butter"])
    np.testing.assert_allclose(late, fresh, atol=1e-6)


RSS_PROBE = """
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.texttower import TextEncoder

def rss_mib():
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith("VmRSS")) / 1024

model = Model({folder!r}, precision="int8")
sentences = ["Boiling and bubbling water", "Not boiling liquid water"]
if {hold}:  # what a process that keeps the tower loaded holds: the same work, the encoder still alive
    encoder = TextEncoder({folder!r}, model.manifest, 2)
    encoder(sentences)
else:
    model.embed_sentences(sentences)
print(rss_mib())
"""


def test_rss_after_embedding_is_lower_than_with_the_tower_loaded(tiny_folder, fresh_cache):
    """Each state in a fresh process; the gap must be at least half the tower's file size."""

    def rss_after(hold: bool) -> float:
        result = run_torch_free(RSS_PROBE.format(folder=str(tiny_folder), hold=hold))
        assert result.returncode == 0, result.stderr
        return float(result.stdout.split()[-1])

    tower_mib = (tiny_folder / "text_encoder.onnx").stat().st_size / 2**20
    released, held = rss_after(False), rss_after(True)
    assert held - released > 0.5 * tower_mib, (released, held, tower_mib)


def test_a_sentence_cut_at_the_context_is_warned_about_once(tiny_folder, capsys):
    model = Model(tiny_folder)
    capsys.readouterr()
    fits, cut = "a " * 74 + "pot", "a " * 75 + "pot"  # 75 tokens + sot/eot = 77 fit; 76 do not
    long = "A pot of pasta water at a rolling boil, with steam rising from it, " * 6
    model.embed_sentences([fits, "Boiling water"])
    assert capsys.readouterr().err == ""
    model.embed_sentences([cut, long])
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and all("cut at the 77-token context" in line for line in lines), lines
    assert lines[0].startswith("cookstate: warning: ") and "is 78 tokens long" in lines[0]
    Model(tiny_folder).embed_sentences([long, "Still water"])  # another model, the same sentence: said once
    assert "cut at the" not in capsys.readouterr().err


def test_embed_adds_prompt_sets_atomically(tiny_folder, copy_folder, tmp_path):
    folder = copy_folder(tiny_folder)
    prompts = tmp_path / "mine.toml"
    prompts.write_text(
        '[pasta]\nb = { positive = "Al dente pasta", negative = "Raw dry pasta" }\n'
        '[melting]\nb = { positive = "Melted liquid butter", negative = "Unmelted solid butter" }\n'
    )
    before = json.loads((folder / "manifest.json").read_text())
    result = cli("embed", folder, "--prompts", prompts, torch_free=True)
    assert result.returncode == 0, result.stderr
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["prompt_sets"]["pasta"]["rows"] == [
        ["b", "positive", "Al dente pasta"],
        ["b", "negative", "Raw dry pasta"],
    ]
    import ftfy
    import regex

    from cookstate.runtime import __version__

    tokenizer = {"cookstate": __version__, "regex": regex.__version__, "ftfy": ftfy.__version__}
    assert manifest["prompt_sets"]["pasta"]["tokenizer"] == manifest["prompt_sets"]["melting"]["tokenizer"] == tokenizer
    # re-embedding melting:b with the ONNX text tower gives the exporter's (torch) embeddings, in b's place;
    # the set's other styles stay as they were (a file that defines only b used to drop them)
    assert manifest["prompt_sets"]["melting"]["rows"] == before["prompt_sets"]["melting"]["rows"]
    old = np.load(tiny_folder / before["prompt_sets"]["melting"]["file"])
    new = np.load(folder / manifest["prompt_sets"]["melting"]["file"])
    assert np.all(np.sum(old[2:4] * new[2:4], axis=1) >= 0.9999)
    assert np.array_equal(np.delete(old, [2, 3], axis=0).astype(np.float32), np.delete(new, [2, 3], axis=0))
    assert not (folder / before["prompt_sets"]["melting"]["file"]).exists()  # superseded file removed
    for name in manifest["files"]:
        assert (folder / name).is_file()
    model = Model(folder)
    assert "pasta:b" in model.prompt_names
    assert not [p for p in (folder / "prompts").iterdir() if p.name.startswith(".")]  # no temp files left


def test_embed_crash_leaves_a_manifest_naming_only_complete_files(tiny_folder, copy_folder, tmp_path, monkeypatch):
    from cookstate.runtime.towers import addprompts as embed

    folder = copy_folder(tiny_folder)
    prompts = tmp_path / "mine.toml"
    prompts.write_text(
        '[melting]\nb = { positive = "Melted", negative = "Solid" }\n'
        '[pasta]\nb = { positive = "Al dente pasta", negative = "Raw dry pasta" }\n'
    )
    calls = []

    def crash_on_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    original = embed.atomic_write_bytes
    monkeypatch.setattr(embed, "atomic_write_bytes", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        embed.embed_prompt_file(folder, prompts)
    Model(folder)  # every file the manifest names is present and matches its sha256
    manifest = json.loads((folder / "manifest.json").read_text())
    assert "pasta" not in manifest["prompt_sets"]


def test_adhoc_run_and_detect_without_torch(vitb32_folder, tmp_path):
    from conftest import make_video

    video = make_video(tmp_path / "v.avi", seconds=1.5)
    code = f"""
import json, sys
from cookstate.cli import main
rc = main(['run', {str(vitb32_folder)!r}, {str(video)!r}, '--positive', 'Boiling and bubbling water',
           '--negative', 'Not boiling liquid water', '--int8', '--out', {str(tmp_path / "run")!r}])
assert rc == 0, rc
rc = main(['calibrate', {str(tmp_path / "run")!r}, '--at', '0.5', '--region', 'full', '--out', {str(tmp_path / "r.json")!r}])
assert rc == 0, rc
heavy = [m for m in sys.modules if m.split('.')[0] in ('torch', 'open_clip')]
assert not heavy, heavy
"""
    result = run_torch_free(code)
    assert result.returncode == 0, result.stderr
    recognizer = json.loads((tmp_path / "r.json").read_text())
    assert recognizer["positive"] == "Boiling and bubbling water" and recognizer["prompt"].startswith("adhoc:")
    detect = cli("detect", tmp_path / "r.json", video, "--int8", "--json", torch_free=True)
    assert detect.returncode == 0, detect.stderr
    assert json.loads(detect.stdout)["detected"] is True


def test_model_without_text_tower_explains(tiny_config, tmp_path):
    out = tmp_path / "m"
    exported = cli_in_process(
        "export", "--model-config", tiny_config, "--pretrained", "none", "--out", out, "--no-text-encoder"
    )
    assert exported.returncode == 0, exported.stderr
    result = cli_in_process("score", out, "x.png", "--positive", "a", "--negative", "b")
    assert result.returncode == 2 and "no text encoder" in result.stderr


def test_recognizer_with_sentences_in_the_python_api(tiny_folder, photos):
    from cookstate.runtime.frames.sources import read_image
    from cookstate.runtime.method.recognizer import Recognizer, Watcher
    from cookstate.runtime.towers.preprocess import Region

    model = Model(tiny_folder)
    frame = read_image(photos[0])
    region = Region("pot", 0, 0, 300, 300)
    at_once = dict(threshold=0.0, full_window=False)  # fire on the first frame
    adhoc = Recognizer(**at_once, region="pot", positive="Melted liquid butter", negative="Unmelted solid butter")
    stored = Recognizer(**at_once, region="pot", prompt="melting:b")
    assert adhoc.prompt.startswith("adhoc:")
    watcher = Watcher(model, [adhoc, stored], [region])
    events = watcher.feed(0.0, frame)
    assert [e.prompt for e in events] == [adhoc.prompt, "melting:b"]
    p = watcher.last_scores.p_pos[0]
    assert p[0] == pytest.approx(p[1], abs=2e-5)  # same sentences, text tower vs exported embeddings
    with pytest.raises(Exception, match="both positive and negative"):
        Recognizer(threshold=0.5, positive="Melted liquid butter")


def test_detect_with_sentences_instead_of_the_recognizers_prompt(tiny_folder, tmp_path):
    from conftest import make_video

    video = make_video(tmp_path / "v.avi", seconds=1.0)
    recognizer = tmp_path / "r.json"
    recognizer.write_text(
        json.dumps(
            {
                "model": None,
                "region": "full",
                "prompt": "melting:b",
                "window": 10,
                "threshold": 0.0,
                "discrete": False,
                "full_window": False,
                "box": [0, 0, 320, 240],
            }
        )
    )
    result = cli(
        "detect",
        recognizer,
        video,
        "--model",
        tiny_folder,
        "--positive",
        "Boiling water",
        "--negative",
        "Still water",
        "--json",
        torch_free=True,
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["detected"] is True
    assert "calibrated for melting:b" in result.stderr


@pytest.mark.parametrize("which", ["tiny", "vitb32"])
def test_a_sentences_embedding_does_not_depend_on_the_sentences_embedded_beside_it(which, request):
    """What makes the text side's cache by sentence sound, and a rescored run equal a fresh one bit for bit:
    embedded alone, in a chunk, or in a chunk's remainder, a sentence gets the same embedding."""
    from cookstate.runtime.towers.texttower import TEXT_BATCH, TextEncoder

    folder = request.getfixturevalue(f"{which}_folder")
    manifest = json.loads((folder / "manifest.json").read_text())
    encoder = TextEncoder(folder, manifest, 2)
    sentences = [f"Water in a pot, try {i}" for i in range(TEXT_BATCH + 5)]
    together = encoder(sentences)
    alone = np.concatenate([encoder([s]) for s in sentences])
    assert np.array_equal(together, alone)


def test_embedding_many_sentences_keeps_memory_flat(vitb32_folder, fresh_cache):
    """One text-tower batch of every sentence took ~2.7 MB a sentence (600 pairs: 3.5 GB); in chunks, 100
    sentences add less than half of the 270 MB one batch of 100 would."""
    code = f"""
import resource
from cookstate.runtime.towers.scoring import TextSide
text = TextSide.open({str(vitb32_folder)!r})
text.embed_sentences(["warm up"])
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
text.embed_sentences([f"Water at state {{i}}" for i in range(100)])
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert float(result.stdout) < 120, f"peak RSS grew {result.stdout.strip()} MB"


def test_select_shows_sentences_given_directly_and_json_keeps_their_stable_names(tiny_folder, tmp_path):
    from conftest import make_video

    video = make_video(tmp_path / "v.avi", seconds=1.0)
    sentence = "A pot of water boiling hard, with big bubbles breaking the surface everywhere"
    out = tmp_path / "run"
    ran = cli(
        "run", tiny_folder, video, "--positive", sentence, "--negative", "Still water", "--out", out, torch_free=True
    )
    assert ran.returncode == 0, ran.stderr
    shown = cli("select", out, torch_free=True)
    assert shown.returncode == 0, shown.stderr
    assert "'A pot of water boiling hard, with big...'" in shown.stdout and "adhoc:" not in shown.stdout, shown.stdout
    as_json = cli("select", out, "--json", torch_free=True)
    assert json.loads(as_json.stdout)[0]["prompt"].startswith("adhoc:")
