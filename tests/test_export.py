"""The exporter's choices of weights, and its failures, as a user meets them on the command line."""

from __future__ import annotations

import json
import time

from conftest import cli


def test_random_weights_say_so_everywhere(tiny_config, tmp_path, photos):
    out = tmp_path / "random"
    result = cli("export", "--model-config", tiny_config, "--pretrained", "none", "--out", out, "--no-text-encoder")
    assert result.returncode == 0, result.stderr
    assert "random weights" in result.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["semantic"] is False and manifest["weights"] == {"source": "random"}
    assert "random weights" in manifest["warning"]
    assert manifest["text_encoder"] is None and not (out / "text_encoder.onnx").exists()
    scored = cli("score", out, photos[0], "--prompt", "vaporization:b", "--json")
    assert scored.returncode == 0
    assert json.loads(scored.stdout)["semantic"] is False
    assert scored.stderr.count("random weights") == 1  # warned once


def test_unknown_tag_fails_fast_and_points_to_checkpoint(tmp_path):
    started = time.monotonic()
    result = cli("export", "--model", "ViT-B-32", "--pretrained", "no-such-tag", "--out", tmp_path / "m")
    assert result.returncode == 2
    assert "no-such-tag" in result.stderr and "--checkpoint FILE" in result.stderr and "openai" in result.stderr
    assert time.monotonic() - started < 60
    assert not (tmp_path / "m").exists()


def test_no_network_fails_in_seconds_and_points_to_checkpoint(tmp_path, monkeypatch):
    # a hub endpoint nothing listens on (loopback, discard port) and an empty cache: no route, no weights
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    started = time.monotonic()
    result = cli("export", "--model", "ViT-B-32", "--pretrained", "openai", "--out", tmp_path / "m")
    elapsed = time.monotonic() - started
    assert result.returncode == 2
    assert "cannot reach the model hub (http://127.0.0.1:9)" in result.stderr and "--checkpoint FILE" in result.stderr
    assert elapsed < 20, f"took {elapsed:.0f} s"
    assert not (tmp_path / "m").exists()


def test_bad_checkpoint_and_existing_output(tiny_config, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    result = cli("export", "--model-config", tiny_config, "--checkpoint", bad, "--out", tmp_path / "m")
    assert result.returncode == 2 and "bad.pt" in result.stderr and "Traceback" not in result.stderr
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    result = cli("export", "--model-config", tiny_config, "--pretrained", "none", "--out", tmp_path / "full")
    assert result.returncode == 2 and "--overwrite" in result.stderr
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


def test_prompt_names_cannot_escape_the_model_folder(tiny_config, tmp_path):
    prompts = tmp_path / "evil.toml"
    prompts.write_text('["../../outside"]\nb = { positive = "x", negative = "y" }\n')
    result = cli(
        "export", "--model-config", tiny_config, "--pretrained", "none", "--prompts", prompts, "--out", tmp_path / "m"
    )
    assert result.returncode == 2 and "evil.toml" in result.stderr and "letters, digits" in result.stderr
    assert not (tmp_path / "m").exists() and not (tmp_path.parent / "outside.npy").exists()
    (tmp_path / "file").write_text("x")
    result = cli("export", "--model-config", tiny_config, "--pretrained", "none", "--out", tmp_path / "file")
    assert result.returncode == 2 and "is a file" in result.stderr
