"""cookstate against open_clip itself, on real photographs: preprocessing, embeddings, p_pos."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Preprocessor, Region

PROMPTS = ["vaporization:b", "melting:b", "denaturation:a", "maillard:d"]
CROP = Region("contents", 60, 40, 200, 150)  # inside every test photo (smallest is 451x300)


def open_clip_reference(model_name, checkpoint, photos, region=None):
    """Embeddings and p_pos exactly as a user of open_clip computes them."""
    import open_clip
    import torch

    model, _, preprocess = open_clip.create_model_and_transforms(model_name, pretrained=str(checkpoint))
    model.eval()
    tokenizer = open_clip.get_tokenizer(model_name)
    from cookstate.runtime.towers.prompts import default_prompt_file, load_prompt_file

    sets = load_prompt_file(default_prompt_file())
    pairs = [sets[p.split(":")[0]][p.split(":")[1]] for p in PROMPTS]
    images = []
    for path in photos:
        image = Image.open(path)
        if region is not None:
            image = image.crop((region.x, region.y, region.x + region.w, region.y + region.h))
        images.append(preprocess(image))
    with torch.no_grad():
        image_emb = model.encode_image(torch.stack(images))
        image_emb = image_emb / image_emb.norm(dim=-1, keepdim=True)
        sentences = [s for pair in pairs for s in (pair.positive, pair.negative)]
        text_emb = model.encode_text(tokenizer(sentences))
        text_emb = text_emb / text_emb.norm(dim=-1, keepdim=True)
        logits = model.logit_scale.exp() * image_emb @ text_emb.T  # (images, 2P)
        logits = logits.reshape(len(photos), len(PROMPTS), 2)
        p_pos = logits.softmax(dim=-1)[..., 0]
    return torch.stack(images).numpy(), image_emb.numpy(), p_pos.numpy()


@pytest.mark.parametrize("which", ["vitb32", "tiny"])
@pytest.mark.parametrize("cropped", [False, True])
def test_runtime_matches_open_clip(which, cropped, request, photos):
    folder = request.getfixturevalue(f"{which}_folder")
    checkpoint = request.getfixturevalue(f"{which}_checkpoint")
    manifest = json.loads((folder / "manifest.json").read_text())
    region = CROP if cropped else None
    tensors, ref_emb, ref_p = open_clip_reference(manifest["model"], checkpoint, photos, region)

    model = Model(folder, precision="fp32")
    for i, path in enumerate(photos):
        frame = read_image(path)
        regions = [region] if region else None
        # the preprocessed tensor itself is bit for bit open_clip's
        batch = model.preprocess(frame, regions or [Region("full", 0, 0, frame.shape[1], frame.shape[0])])
        assert np.array_equal(batch[0], tensors[i]), f"{path.name}: preprocessing differs from open_clip"
        embedding = model.encode(frame, regions or [Region("full", 0, 0, frame.shape[1], frame.shape[0])])[0]
        cosine = float(embedding @ ref_emb[i] / np.linalg.norm(embedding) / np.linalg.norm(ref_emb[i]))
        assert cosine >= 0.9999, f"{path.name}: embedding cosine {cosine}"
        scores = model.score(frame, regions, PROMPTS)
        assert np.max(np.abs(scores.p_pos[0] - ref_p[i])) <= 0.002, (path.name, scores.p_pos[0], ref_p[i])


def test_cv2_bicubic_is_not_open_clips_resize(photos):
    """Why the runtime resamples with PIL: cv2's bicubic moves pixels far from open_clip's tensor."""
    import cv2

    frame = read_image(photos[0])  # 512x512
    exact = Preprocessor(
        {"size": 224, "resize_mode": "shortest", "interpolation": "bicubic", "mean": [0, 0, 0], "std": [1 / 255] * 3}
    )(frame, [Region("full", 0, 0, 512, 512)])[0]
    rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    with_cv2 = cv2.resize(rgb, (224, 224), interpolation=cv2.INTER_CUBIC).transpose(2, 0, 1).astype(np.float32)
    assert np.max(np.abs(with_cv2 - exact)) > 20  # grey levels


def test_manifest_records_what_the_runtime_needs(vitb32_folder, vitb32_checkpoint, tiny_folder):
    import hashlib

    manifest = json.loads((vitb32_folder / "manifest.json").read_text())
    assert manifest["model"] == "ViT-B-32"
    assert manifest["weights"]["source"] == "checkpoint"
    assert manifest["weights"]["checkpoint_sha256"] == hashlib.sha256(vitb32_checkpoint.read_bytes()).hexdigest()
    # random weights saved as a checkpoint still have open_clip's initial logit scale: flagged as random
    assert manifest["semantic"] is False and "initial value" in manifest["weights"]["untrained"]
    assert "random weights" in manifest["warning"]
    assert manifest["embed_dim"] == 512
    assert manifest["preprocess"] == {
        "size": [224, 224],
        "resize_mode": "shortest",
        "interpolation": "bicubic",
        "fill_color": 0,
        "crop": "center",
        "mean": pytest.approx([0.48145466, 0.4578275, 0.40821073]),
        "std": pytest.approx([0.26862954, 0.26130258, 0.27577711]),
        "color": "RGB",
        "scale": "1/255",
    }
    assert manifest["logit_scale"] == pytest.approx(1 / 0.07, rel=1e-5)  # open_clip's init: exp(log(1/0.07))
    tiny = json.loads((tiny_folder / "manifest.json").read_text())
    assert tiny["semantic"] is True and tiny["logit_scale"] == pytest.approx(100.0, rel=1e-5)
    assert "warning" not in tiny and "untrained" not in tiny["weights"]
    assert manifest["image_encoder"]["fp32"]["max_abs_diff_vs_torch"] <= 1e-4
    assert manifest["image_encoder"]["int8"]["min_cosine_vs_fp32"] >= 0.999
    assert set(manifest["tools"]) >= {"torch", "open_clip", "onnx"}
    assert manifest["opset"] >= 17
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((vitb32_folder / name).read_bytes()).hexdigest() == digest
    assert manifest["prompt_sets"]["vaporization"]["rows"][2] == ["b", "positive", "Boiling and bubbling water"]
    assert manifest["prompt_sets"]["vaporization"]["rows"][3] == ["b", "negative", "Not boiling liquid water"]


@pytest.mark.parametrize("precision", ["fp32", "int8"])
@pytest.mark.parametrize("batch", [1, 2, 3, 5])
def test_onnx_batch_axis_is_dynamic(vitb32_folder, photos, batch, precision):
    model = Model(vitb32_folder, precision=precision)
    frame = read_image(photos[1])
    regions = [Region(f"r{i}", 10 * i, 5 * i, 200, 150) for i in range(batch)]
    batched = model.encode(frame, regions)
    assert batched.shape == (batch, 512)
    single = model.encode(frame, regions[-1:])[0]
    if precision == "fp32":
        assert np.allclose(batched[-1], single, atol=1e-5)
    else:
        # dynamic int8 takes one activation scale per call, so a region's embedding moves slightly
        # with the other regions of the batch (the README says so); it must stay this close
        assert float(batched[-1] @ single) >= 0.999
