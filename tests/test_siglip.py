"""SigLIP-family towers: the image tower runs on the robot as any other; the text side needs a SentencePiece
tokenizer (from the Hugging Face hub, through transformers) that cannot be had here, so the prompt embeddings
are computed at export and the folder says so. The paper's two-way softmax makes SigLIP's bias cancel.

The tokenizer here is one the test builds (word ids by CRC32, end-of-text 1, padded with 1, as SigLIP's
SentencePiece pads): it proves the export machinery, not SigLIP's vocabulary.
"""

from __future__ import annotations

import json
import zlib

import numpy as np
import pytest
import torch
from conftest import cli
from PIL import Image

from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region

NAME = "cookstate-siglip-tiny"
SIGLIP_TINY = {  # open_clip's ViT-B-16-SigLIP config, shrunk: the same timm trunk, MAP pooling and text tower kind
    "embed_dim": 64,
    "init_logit_bias": -10,
    "custom_text": True,
    "vision_cfg": {
        "image_size": 64,
        "timm_model_name": "vit_base_patch16_siglip_224",
        "timm_model_pretrained": False,
        "timm_pool": "map",
        "timm_proj": "none",
        "timm_model_kwargs": {"depth": 2, "embed_dim": 64, "num_heads": 2, "img_size": 64},
    },
    "text_cfg": {
        "context_length": 16,
        "vocab_size": 1000,
        "hf_tokenizer_name": "timm/ViT-B-16-SigLIP",
        "tokenizer_kwargs": {"clean": "canonicalize"},
        "width": 64,
        "heads": 2,
        "layers": 2,
        "no_causal_mask": True,
        "proj_bias": True,
        "pool_type": "last",
        "norm_kwargs": {"eps": 1e-6},
    },
}
WEBLI = {"mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5], "interpolation": "bicubic", "resize_mode": "squash"}


class WordTokenizer:
    """Called as open_clip's tokenizers are: tokenizer(sentences) -> LongTensor (N, context_length)."""

    def __init__(self, context_length: int = 16, vocab_size: int = 1000):
        self.context_length, self.vocab_size = context_length, vocab_size

    def __call__(self, texts, context_length=None):
        context = context_length or self.context_length
        rows = []
        for text in [texts] if isinstance(texts, str) else texts:
            ids = [2 + zlib.crc32(word.lower().encode()) % (self.vocab_size - 2) for word in text.split()]
            ids = ids[: context - 1] + [1]
            rows.append(ids + [1] * (context - len(ids)))
        return torch.tensor(rows, dtype=torch.long)


@pytest.fixture(scope="module")
def siglip(tmp_path_factory):
    import open_clip

    work = tmp_path_factory.mktemp("siglip")
    config = work / f"{NAME}.json"
    config.write_text(json.dumps(SIGLIP_TINY))
    open_clip.add_model_config(config)
    (work / "webli.json").write_text(json.dumps(WEBLI))
    torch.manual_seed(5)
    model = open_clip.create_model(NAME, pretrained=None)
    with torch.no_grad():
        model.logit_scale.fill_(float(np.log(100.0)))  # looks trained, so its scores are taken as real
    checkpoint = work / "siglip.pt"
    torch.save(model.state_dict(), checkpoint)
    return work, config, checkpoint


def test_without_its_tokenizer_a_siglip_export_is_one_clear_error(siglip, tmp_path):
    work, config, _ = siglip
    result = cli("export", "--model-config", config, "--pretrained", "none", "--out", tmp_path / "m")
    assert result.returncode == 2, result.stderr
    assert "needs the Hugging Face tokenizer 'timm/ViT-B-16-SigLIP'" in result.stderr
    assert "computed with it at export" in result.stderr and "HF_HUB_OFFLINE=1" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "m").exists()


def test_a_siglip_tower_scores_with_prompt_embeddings_made_at_export(siglip, tmp_path, photos):
    import open_clip
    from open_clip.transform import PreprocessCfg, image_transform_v2

    from cookstate.export.exporter import export_model

    work, config, checkpoint = siglip
    tokenizer = WordTokenizer()
    lines: list[str] = []
    folder = export_model(
        NAME,
        tmp_path / "m",
        checkpoint=checkpoint,
        model_config=config,
        pretrained_config=work / "webli.json",
        quantize="int8",
        check_images=photos[:1],
        tokenizer=tokenizer,
        log=lines.append,
    )
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["text_encoder"] is None and not (folder / "text_encoder.onnx").exists()
    assert "no text tower on the robot" in manifest["text_note"] and "timm/ViT-B-16-SigLIP" in manifest["text_note"]
    assert any("no text tower on the robot" in line for line in lines)
    assert manifest["logit_bias"] == pytest.approx(-10.0)
    assert manifest["preprocess"]["resize_mode"] == "squash" and manifest["preprocess"]["mean"] == [0.5] * 3
    assert manifest["image_encoder"]["int8"]["quantized"] is True and manifest["semantic"] is True

    reference = open_clip.create_model(NAME, pretrained=str(checkpoint), force_preprocess_cfg=WEBLI).eval()
    transform = image_transform_v2(PreprocessCfg(**reference.visual.preprocess_cfg), is_train=False)
    # the stored prompt embeddings are the torch text tower's, on the given tokenizer's ids
    entry = manifest["prompt_sets"]["vaporization"]
    sentences = [row[2] for row in entry["rows"]]
    with torch.no_grad():
        text = torch.nn.functional.normalize(reference.encode_text(tokenizer(sentences)), dim=-1).numpy()
    assert np.max(np.abs(np.load(folder / entry["file"]) - text)) <= 1e-6

    model = Model(folder)
    style = entry["rows"][0][0]
    for path in photos:
        frame = read_image(path)
        region = Region("full", 0, 0, frame.shape[1], frame.shape[0])
        tensor = transform(Image.open(path).convert("RGB"))
        assert np.array_equal(model.preprocess(frame, [region])[0], tensor.numpy()), path.name
        with torch.no_grad():
            image = torch.nn.functional.normalize(reference.encode_image(tensor[None]), dim=-1)[0].numpy()
        assert np.max(np.abs(model.encode(frame, [region])[0] - image)) <= 1e-4, path.name
        # SigLIP's own logits (scale and bias) through the two-way softmax: the bias cancels
        logits = reference.logit_scale.exp().item() * text[:2] @ image + reference.logit_bias.item()
        expected = float(np.exp(logits[0]) / np.exp(logits).sum())
        got = model.score(frame, None, [f"vaporization:{style}"]).p_pos[0][0]
        assert abs(got - expected) <= 2e-3, (path.name, got, expected)

    prompts = tmp_path / "new.toml"
    prompts.write_text('[melting]\nb = { positive = "Melted butter", negative = "Solid butter" }\n')
    result = cli("embed", folder, "--prompts", prompts, torch_free=True)
    assert result.returncode == 2, result.stderr
    assert "cannot embed new sentences: no text tower on the robot" in result.stderr
