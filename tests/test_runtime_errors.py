"""Bad input fails with a message that names the file, region or argument, and loses nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import cli

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region


@pytest.mark.parametrize("victim", ["prompts/melting.npy", "image_encoder.onnx", "image_encoder.int8.onnx"])
def test_tampered_file_is_refused_naming_it(tiny_folder, copy_folder, victim):
    folder = copy_folder(tiny_folder)
    path = folder / victim
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CookstateError, match=victim.split("/")[-1].replace(".", r"\.")):
        Model(folder, precision="int8" if "int8" in victim else "fp32")
    result = cli("score", folder, "x.png", "--prompt", "melting:b", *(["--int8"] if "int8" in victim else []))
    assert result.returncode == 2 and victim.split("/")[-1] in result.stderr


def test_embeddings_of_another_model_are_refused(tiny_folder, vitb32_folder, copy_folder):
    folder = copy_folder(tiny_folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    other = json.loads((vitb32_folder / "manifest.json").read_text())
    manifest["prompt_sets"]["melting"]["model_id"] = other["model_id"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CookstateError, match="another model"):
        Model(folder)


def test_missing_file_and_not_a_model_folder(tiny_folder, copy_folder, tmp_path):
    folder = copy_folder(tiny_folder)
    (folder / "prompts" / "maillard.npy").unlink()
    with pytest.raises(CookstateError, match="maillard.npy is missing"):
        Model(folder)
    with pytest.raises(CookstateError, match="manifest.json is missing"):
        Model(tmp_path)


def test_region_outside_or_empty(tiny_folder, photos):
    model = Model(tiny_folder)
    frame = read_image(photos[2])  # 451 x 300
    with pytest.raises(
        CookstateError, match=r"region 'pot' \(400,10,100,100\) lies outside the frame, which is 451x300"
    ):
        model.score(frame, [Region("pot", 400, 10, 100, 100)], ["melting:b"])
    with pytest.raises(CookstateError, match="is empty"):
        model.score(frame, [Region("pot", 10, 10, 0, 100)], ["melting:b"])
    with pytest.raises(CookstateError, match="NAME=x,y,w,h"):
        Region.parse("pot=1,2,3")


def test_unknown_prompt_lists_what_exists(tiny_folder, photos):
    model = Model(tiny_folder)
    with pytest.raises(CookstateError, match="vaporization:z.*vaporization:b"):
        model.score(read_image(photos[0]), None, ["vaporization:z"])
    with pytest.raises(CookstateError, match="CHANGE:STYLE"):
        model.score(read_image(photos[0]), None, ["vaporization"])


def test_unreadable_image_is_reported_and_the_others_scored(tiny_folder, photos, tmp_path):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG not really")
    missing = tmp_path / "missing.jpg"
    result = cli("score", tiny_folder, photos[0], broken, missing, photos[1], "--prompt", "melting:b", "--json")
    assert result.returncode == 1
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["image"] for r in records] == [str(photos[0]), str(photos[1])]
    assert "broken.png" in result.stderr and "missing.jpg" in result.stderr


def test_score_json_keys_and_full_region(tiny_folder, photos):
    result = cli("score", tiny_folder, photos[3], "--prompt", "melting:b", "--prompt", "maillard:a", "--json")
    assert result.returncode == 0, result.stderr
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert [(r["region"], r["prompt"]) for r in records] == [("full", "melting:b"), ("full", "maillard:a")]
    for r in records:
        assert set(r) == {"image", "region", "prompt", "cos_pos", "cos_neg", "p_pos", "semantic", "encoder"}
        assert r["encoder"] == "fp32"  # no --int8
        scale = json.loads((tiny_folder / "manifest.json").read_text())["logit_scale"]
        logits = scale * np.array([r["cos_pos"], r["cos_neg"]], dtype=np.float64)
        expected = np.exp(logits[0]) / np.exp(logits).sum()  # softmax over (positive, negative)
        assert r["p_pos"] == pytest.approx(expected, abs=1e-6)


def test_frame_of_wrong_type(tiny_folder):
    model = Model(tiny_folder)
    with pytest.raises(CookstateError, match="BGR uint8"):
        model.score(np.zeros((10, 10), np.float32), None, ["melting:b"])
