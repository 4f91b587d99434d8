"""One tower of every open_clip image-tower family, exported and checked against open_clip itself: image and
text tower, fp32 and the family's int8 recipe, re-parameterised where the family has it.

The towers are small random-weight configs written here (the full models take minutes to export on two
cores; benchmarks/towers.py exports those): the same code paths (open_clip's VisionTransformer,
ModifiedResNet, timm ConvNeXt and FastViT MCi trunks, CLIP's text transformer) at a fraction of the size.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region
from cookstate.runtime.towers.texttower import TextEncoder

TEXT = {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2}
MOBILECLIP_TEXT = {**TEXT, "no_causal_mask": True}  # as open_clip's MobileCLIP configs


def _timm(name: str, pool: str, proj: str | None) -> dict:
    return {
        "timm_model_name": name,
        "timm_model_pretrained": False,
        "timm_pool": pool,
        "timm_proj": proj,
        "timm_drop": 0.0,
        "timm_drop_path": 0.0,
        "image_size": 64,
    }


# name -> (open_clip config, family the exporter must see); each mirrors the open_clip model named after it
TOWERS = {
    "tiny-ViT-B-16": (
        {
            "embed_dim": 64,
            "vision_cfg": {"image_size": 64, "layers": 2, "width": 64, "head_width": 32, "patch_size": 16},
            "text_cfg": TEXT,
        },
        "vit",
    ),
    "tiny-ViT-S-32": (
        {
            "embed_dim": 64,
            "vision_cfg": {"image_size": 64, "layers": 2, "width": 64, "head_width": 32, "patch_size": 32},
            "text_cfg": TEXT,
        },
        "vit",
    ),
    "tiny-RN50": (
        {
            "embed_dim": 64,
            "vision_cfg": {"image_size": 64, "layers": [1, 1, 1, 1], "width": 16, "patch_size": None},
            "text_cfg": TEXT,
        },
        "modified-resnet",
    ),
    "tiny-convnext": (
        {"embed_dim": 64, "vision_cfg": _timm("convnext_atto", "", "linear"), "text_cfg": TEXT},
        "convnext",
    ),
    # the real MobileCLIP2-S0 (MCi0) and MobileCLIP-S1 (MCi1) trunks at 64 px, with a small text tower
    "tiny-MobileCLIP2-S0": (
        {
            "embed_dim": 64,
            "vision_cfg": _timm("fastvit_mci0", "avg", None),
            "text_cfg": MOBILECLIP_TEXT,
            "custom_text": True,
        },
        "fastvit",
    ),
    "tiny-MobileCLIP-S1": (
        {
            "embed_dim": 64,
            "vision_cfg": _timm("fastvit_mci1", "avg", None),
            "text_cfg": MOBILECLIP_TEXT,
            "custom_text": True,
        },
        "fastvit",
    ),
}
SENTENCES = ["Boiling and bubbling water", "Not boiling liquid water", "a photo of melted butter"]


def _checkpoint(name: str, config: dict, folder: Path) -> Path:
    import open_clip
    import torch

    path = folder / f"{name}.json"
    path.write_text(json.dumps(config))
    open_clip.add_model_config(path)
    torch.manual_seed(7)
    model = open_clip.create_model(name, pretrained=None)
    checkpoint = folder / f"{name}.pt"
    torch.save(model.state_dict(), checkpoint)
    return checkpoint


@pytest.fixture(scope="module", params=list(TOWERS))
def exported(request, tmp_path_factory, photos):
    """(name, family, checkpoint, folder, export log) of one tower exported with --quantize int8."""
    from cookstate.export.exporter import export_model

    name = request.param
    config, family = TOWERS[name]
    work = tmp_path_factory.mktemp(name)
    checkpoint = _checkpoint(name, config, work)
    lines: list[str] = []
    folder = export_model(
        name,
        work / "model",
        checkpoint=checkpoint,
        model_config=work / f"{name}.json",
        quantize="int8",
        check_images=photos[:2],
        log=lines.append,
    )
    return name, family, checkpoint, folder, "\n".join(lines)


def test_every_family_matches_open_clip_in_fp32_and_int8(exported, photos):
    import open_clip
    import torch

    name, family, checkpoint, folder, log = exported
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["image_encoder"]["fp32"]["family"] == family
    # the reference is open_clip's own model as trained, never re-parameterised, and its own transform
    reference, _, transform = open_clip.create_model_and_transforms(name, pretrained=str(checkpoint))
    reference.eval()
    fp32, int8 = Model(folder, precision="fp32"), Model(folder, precision="int8")
    for path in photos:
        frame = read_image(path)
        region = Region("full", 0, 0, frame.shape[1], frame.shape[0])
        tensor = transform(Image.open(path).convert("RGB"))
        assert np.array_equal(fp32.preprocess(frame, [region])[0], tensor.numpy()), path.name
        with torch.no_grad():
            expected = torch.nn.functional.normalize(reference.encode_image(tensor[None]), dim=-1)[0].numpy()
        got = fp32.encode(frame, [region])[0]
        assert np.max(np.abs(got - expected)) <= 1e-4, (name, path.name)
        assert float(int8.encode(frame, [region])[0] @ got) >= 0.999, (name, path.name)

    tokens = open_clip.get_tokenizer(name)(SENTENCES)
    with torch.no_grad():
        expected = torch.nn.functional.normalize(reference.encode_text(tokens), dim=-1).numpy()
    got = TextEncoder(folder, manifest, threads=1)(SENTENCES)
    assert np.max(np.abs(got - expected)) <= 1e-4, name


def test_the_int8_recipe_is_the_familys_and_says_what_it_left_in_fp32(exported):
    import onnx

    from cookstate.export.quantize import INT8_BY_FAMILY, INT8_RECIPE

    name, family, _, folder, log = exported
    entry = json.loads((folder / "manifest.json").read_text())["image_encoder"]["int8"]
    recipe, why = INT8_BY_FAMILY[family]
    if recipe == "fp32":  # int8 measured no faster: --int8 runs the fp32 graph, and the export said why
        assert entry["file"] == "image_encoder.onnx" and entry["quantized"] is False and entry["reason"] == why
        assert "leaves the" in log and "in fp32" in log and why in log
        assert not (folder / "image_encoder.int8.onnx").exists()
    else:
        assert entry["quantized"] is True and entry["recipe"] == INT8_RECIPE and entry["why"] == why
        ops = [node.op_type for node in onnx.load(str(folder / entry["file"])).graph.node]
        assert "MatMulInteger" in ops or "DynamicQuantizeMatMul" in ops
        assert entry["fp32_convolutions"] == ops.count("Conv")
        if ops.count("Conv"):
            assert f"leaves {ops.count('Conv')} convolutions" in log


def test_fastvit_towers_are_exported_re_parameterised(exported, tmp_path):
    """The exported graph is the fused inference form: fewer convolutions than the same tower exported as
    trained (parity above was measured against that un-fused torch model)."""
    import onnx
    import open_clip
    import torch

    from cookstate.export.onnxexport import export_onnx, normalized_towers

    def count(path):
        nodes = onnx.load(str(path)).graph.node
        return sum(1 for n in nodes if n.op_type == "Conv"), len(nodes)

    name, family, checkpoint, folder, log = exported
    entry = json.loads((folder / "manifest.json").read_text())["image_encoder"]["fp32"]
    if family != "fastvit":
        assert entry["reparameterized_blocks"] == 0 and "re-parameterised" not in log
        return
    assert entry["reparameterized_blocks"] > 0 and "re-parameterised" in log
    trained = open_clip.create_model(name, pretrained=str(checkpoint)).eval()
    export_onnx(normalized_towers(trained)[0], torch.zeros(2, 3, 64, 64), tmp_path / "trained.onnx", "image")
    (fused, fused_nodes), (unfused, unfused_nodes) = count(folder / entry["file"]), count(tmp_path / "trained.onnx")
    assert fused < unfused and fused_nodes < unfused_nodes, (fused, unfused, fused_nodes, unfused_nodes)
