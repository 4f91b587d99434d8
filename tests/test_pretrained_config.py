"""Weights that come as a file get their tag's preprocessing: --pretrained-config TAG|FILE.json, the warning
without it, and the clear errors of `cookstate export` for what it cannot use."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import _write_checkpoint, cli_in_process
from PIL import Image

from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region

OPENAI_MEAN = [0.48145466, 0.4578275, 0.40821073]


@pytest.fixture(scope="module")
def mobileclip2_checkpoint(tmp_path_factory):
    """MobileCLIP2-S0 random weights saved as a file, as Apple's weights reach an offline dev machine."""
    return _write_checkpoint("MobileCLIP2-S0", tmp_path_factory.mktemp("ckpt") / "mobileclip2_s0.pt", seed=3)


def test_a_checkpoint_gets_its_tags_preprocessing_and_is_warned_without_it(mobileclip2_checkpoint, tmp_path, photos):
    from open_clip import get_pretrained_cfg
    from open_clip.transform import PreprocessCfg, image_transform_v2

    common = ("export", "--model", "MobileCLIP2-S0", "--checkpoint", mobileclip2_checkpoint, "--no-text-encoder")
    plain = cli_in_process(*common, "--out", tmp_path / "plain")
    assert plain.returncode == 0, plain.stderr
    assert "WARNING: every pretrained tag open_clip knows for MobileCLIP2-S0" in plain.stderr
    assert "dfndr2b" in plain.stderr and "--pretrained-config TAG" in plain.stderr
    manifest = json.loads((tmp_path / "plain" / "manifest.json").read_text())
    assert manifest["preprocess"]["mean"] == pytest.approx(OPENAI_MEAN)  # what the warning is about
    assert manifest["weights"]["preprocessing"].startswith("architecture defaults")

    tagged = cli_in_process(*common, "--pretrained-config", "dfndr2b", "--out", tmp_path / "tagged")
    assert tagged.returncode == 0, tagged.stderr
    assert "every pretrained tag" not in tagged.stderr
    manifest = json.loads((tmp_path / "tagged" / "manifest.json").read_text())
    assert manifest["preprocess"]["mean"] == [0.0, 0.0, 0.0] and manifest["preprocess"]["std"] == [1.0, 1.0, 1.0]
    assert manifest["preprocess"]["interpolation"] == "bilinear" and manifest["preprocess"]["size"] == [256, 256]
    assert manifest["weights"]["preprocessing"] == "open_clip pretrained config MobileCLIP2-S0/dfndr2b"
    assert manifest["weights"]["pretrained_config"]["tag"] == "dfndr2b"
    # the runtime's tensor is the one open_clip builds for the tag (its config merged over the defaults)
    tag = get_pretrained_cfg("MobileCLIP2-S0", "dfndr2b")
    keys = ("mean", "std", "interpolation", "resize_mode")
    transform = image_transform_v2(PreprocessCfg(size=256, **{k: tag[k] for k in keys}), is_train=False)
    model = Model(tmp_path / "tagged")
    for path in photos[:2]:
        frame = read_image(path)
        batch = model.preprocess(frame, [Region("full", 0, 0, frame.shape[1], frame.shape[0])])
        assert np.array_equal(batch[0], transform(Image.open(path).convert("RGB")).numpy()), path.name


@pytest.mark.parametrize("wrapped", [False, True], ids=["flat", "open_clip_config"])
def test_a_json_pretrained_config_sets_every_mode_and_quick_gelu(tiny_config, tmp_path, photos, wrapped):
    """A JSON file (flat, or open_clip_config.json as the hub holds it) sets resize mode, fill colour, filter,
    mean/std and QuickGELU; the export then equals open_clip built with the same settings."""
    import open_clip
    from open_clip.transform import PreprocessCfg, image_transform_v2

    preprocess = {
        "mean": [0.5, 0.4, 0.3],
        "std": [0.2, 0.25, 0.3],
        "interpolation": "bilinear",
        "resize_mode": "longest",
        "fill_color": 114,
    }
    data = (
        {"preprocess_cfg": preprocess, "model_cfg": {"quick_gelu": True}}
        if wrapped
        else {**preprocess, "quick_gelu": True}
    )
    config = tmp_path / "open_clip_config.json"
    config.write_text(json.dumps(data))
    checkpoint = _write_checkpoint("cookstate-tiny", tmp_path / "tiny.pt", seed=4)
    out = tmp_path / "m"
    result = cli_in_process(
        "export",
        "--model-config",
        tiny_config,
        "--checkpoint",
        checkpoint,
        "--pretrained-config",
        config,
        "--out",
        out,
        "--no-text-encoder",
    )
    assert result.returncode == 0, result.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    for key, value in preprocess.items():
        assert manifest["preprocess"][key] == value, key
    assert manifest["model_config"]["quick_gelu"] is True
    assert manifest["weights"]["preprocessing"] == "file open_clip_config.json"

    # create_model_and_transforms has no fill_color argument: its two steps, as it takes them
    reference = open_clip.create_model(
        "cookstate-tiny", pretrained=str(checkpoint), force_preprocess_cfg=preprocess, force_quick_gelu=True
    ).eval()
    transform = image_transform_v2(PreprocessCfg(**reference.visual.preprocess_cfg), is_train=False)
    model = Model(out)
    for path in photos:
        frame = read_image(path)
        region = Region("wide", 10, 20, 300, 120)  # 'longest' pads it with the fill colour
        image = Image.open(path).convert("RGB").crop((10, 20, 310, 140))
        tensor = transform(image)
        assert np.array_equal(model.preprocess(frame, [region])[0], tensor.numpy()), path.name
        with torch.no_grad():
            expected = torch.nn.functional.normalize(reference.encode_image(tensor[None]), dim=-1)[0].numpy()
        assert np.max(np.abs(model.encode(frame, [region])[0] - expected)) <= 1e-4, path.name


@pytest.mark.parametrize(
    "args,expected",
    [
        (
            ("--model", "MobileCLIP2-S0", "--pretrained", "none", "--pretrained-config", "webli"),
            ["'webli' is not a tag open_clip knows for MobileCLIP2-S0", "dfndr2b", "JSON file"],
        ),
        (
            ("--model", "MobileCLIP2-S0", "--pretrained", "dfndr2b", "--pretrained-config", "dfndr2b"),
            ["--pretrained dfndr2b already brings its tag's preprocessing"],
        ),
        (
            ("--model", "mobileclip2-s0", "--pretrained", "none"),
            ["'mobileclip2-s0' is not an open_clip architecture (did you mean MobileCLIP2-S0?)", "--model-config"],
        ),
    ],
    ids=["unknown-tag", "tag-twice", "unknown-model"],
)
def test_what_export_cannot_use_is_one_clear_error(tmp_path, args, expected):
    result = cli_in_process("export", *args, "--out", tmp_path / "m")
    assert result.returncode == 2, result.stderr
    for text in expected:
        assert text in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "m").exists()


@pytest.mark.parametrize(
    "content,expected",
    [
        ({"mean": [0, 0, 0], "interpolaton": "bilinear"}, "unknown key 'interpolaton' (did you mean 'interpolation'?)"),
        ({"resize_mode": "crop"}, "'resize_mode' must be one of shortest, longest, squash"),
        ({"std": [1, 0, 1]}, "'std'"),
        ({"mean": [0, 0]}, "'mean' must be one number or three"),
        ({"fill_color": 300}, "'fill_color' must be a grey level 0-255"),
        ({"quick_gelu": "yes"}, "'quick_gelu' must be true or false"),
        ({"mode": "L"}, "'mode' must be 'RGB'"),
        ([1, 2], "must be a table"),
    ],
)
def test_a_bad_pretrained_config_file_is_refused_naming_it(tmp_path, content, expected):
    from cookstate.export.openclipmodel import read_pretrained_config
    from cookstate.runtime.base.errors import CookstateError

    config = tmp_path / "mine.json"
    config.write_text(json.dumps(content))
    with pytest.raises(CookstateError) as caught:
        read_pretrained_config("ViT-B-32", config)
    assert "mine.json" in str(caught.value) and expected in str(caught.value), str(caught.value)


def test_a_pretrained_config_of_another_image_size_is_refused(tiny_config, tmp_path):
    config = tmp_path / "mine.json"
    config.write_text(json.dumps({"size": 224}))
    result = cli_in_process(
        "export",
        "--model-config",
        tiny_config,
        "--pretrained",
        "none",
        "--pretrained-config",
        config,
        "--out",
        tmp_path / "m",
        "--no-text-encoder",
    )
    assert result.returncode == 2 and "mine.json: size 224 is not cookstate-tiny's image size [64, 64]" in (
        result.stderr
    ), result.stderr
    assert not (tmp_path / "m").exists()


def test_a_checkpoint_of_another_architecture_names_what_to_pass(tiny_checkpoint, tmp_path):
    result = cli_in_process("export", "--model", "ViT-B-16", "--checkpoint", tiny_checkpoint, "--out", tmp_path / "m")
    assert result.returncode == 2
    assert "does not load into ViT-B-16" in result.stderr and "Pass the --model the checkpoint was trained as" in (
        result.stderr
    )
    assert "Traceback" not in result.stderr and not (tmp_path / "m").exists()


def test_the_checkpoint_warning_names_the_tags_that_preprocess_differently():
    from cookstate.export.openclipmodel import checkpoint_preprocessing_warning

    openai = {"mean": OPENAI_MEAN, "std": [0.26862954, 0.26130258, 0.27577711], "interpolation": "bicubic",
              "resize_mode": "shortest", "fill_color": 0}  # fmt: skip
    every = checkpoint_preprocessing_warning("MobileCLIP-S1", {**openai, "size": [256, 256]}, quick_gelu=False)
    assert every.startswith("WARNING: every pretrained tag") and "datacompdr: mean [0.0, 0.0, 0.0]" in every
    assert "interpolation bilinear" in every
    some = checkpoint_preprocessing_warning("ViT-B-32", openai, quick_gelu=False)
    assert some.startswith("note: some pretrained tags") and "openai: quick_gelu True" in some
    assert "laion2b_s34b_b79k" not in some  # trained as the defaults: not named
    assert checkpoint_preprocessing_warning("cookstate-no-tags", openai, quick_gelu=False) is None


def test_a_non_square_tower_is_one_clear_error(tmp_path):
    from cookstate.export.exporter import export_model
    from cookstate.runtime.base.errors import CookstateError

    config = tmp_path / "cookstate-wide.json"
    text = {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2}
    vision = {"image_size": [64, 96], "layers": 1, "width": 64, "head_width": 32, "patch_size": 16}
    config.write_text(json.dumps({"embed_dim": 64, "vision_cfg": vision, "text_cfg": text}))
    with pytest.raises(CookstateError, match="takes 64x96 images; cookstate exports square towers only"):
        export_model("cookstate-wide", tmp_path / "m", model_config=config, log=lambda _: None)
    assert not (tmp_path / "m").exists()
