"""Every preprocessing mode open_clip's pretrained configs use, bit for bit against open_clip's own transform
on real photographs: shortest / longest (with its fill colour) / squash, bicubic / bilinear, and the
mean/std of the OpenAI, MobileCLIP and SigLIP tags."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.preprocess import Preprocessor, Region

OPENAI = ([0.48145466, 0.4578275, 0.40821073], [0.26862954, 0.26130258, 0.27577711])
MOBILECLIP = ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])  # datacompdr, dfndr2b
SIGLIP = ([0.5, 0.5, 0.5], [0.5, 0.5, 0.5])  # webli

CASES = [
    # resize_mode, interpolation, size, (mean, std), fill_color
    ("shortest", "bicubic", 224, OPENAI, 0),
    ("shortest", "bilinear", 256, MOBILECLIP, 0),
    ("shortest", "bilinear", 63, OPENAI, 0),  # odd size: the crop offsets round
    ("squash", "bicubic", 224, SIGLIP, 0),
    ("squash", "bilinear", 256, SIGLIP, 0),
    ("longest", "bicubic", 224, OPENAI, 0),
    ("longest", "bilinear", 256, MOBILECLIP, 128),
    ("longest", "bicubic", 63, SIGLIP, 255),
]

# full frame, wide, tall, odd sizes; all inside the smallest photo (451x300)
REGIONS = [None, Region("wide", 13, 40, 301, 117), Region("tall", 60, 7, 97, 283), Region("odd", 1, 2, 225, 223)]


@pytest.mark.parametrize("resize_mode,interpolation,size,norm,fill", CASES, ids=lambda v: str(v)[:12])
def test_preprocessing_is_open_clips_bit_for_bit(photos, resize_mode, interpolation, size, norm, fill):
    from open_clip.transform import PreprocessCfg, image_transform_v2

    mean, std = norm
    cfg = PreprocessCfg(
        size=size,
        mean=tuple(mean),
        std=tuple(std),
        interpolation=interpolation,
        resize_mode=resize_mode,
        fill_color=fill,
    )
    reference = image_transform_v2(cfg, is_train=False)  # what create_model_and_transforms returns for it
    ours = Preprocessor(
        {
            "size": [size, size],
            "resize_mode": resize_mode,
            "interpolation": interpolation,
            "mean": mean,
            "std": std,
            "fill_color": fill,
        }
    )
    for path in photos:
        frame = read_image(path)
        for region in REGIONS:
            region = region or Region("full", 0, 0, frame.shape[1], frame.shape[0])
            image = Image.open(path).convert("RGB")
            image = image.crop((region.x, region.y, region.x + region.w, region.y + region.h))
            expected = reference(image).numpy()
            got = ours(frame, [region])[0]
            assert got.shape == expected.shape == (3, size, size)
            assert np.array_equal(got, expected), f"{path.name} {region}: max diff {np.max(np.abs(got - expected))}"


def test_longest_pads_with_the_fill_colour_and_modes_differ(photos):
    """The modes are not interchangeable: the same wide region gives three different tensors, and
    'longest' shows the fill grey level above and below the resized image."""
    frame = read_image(photos[1])  # coffee, 600x400
    region = Region("wide", 0, 0, 600, 200)

    def run(mode, fill=0):
        return Preprocessor(
            {
                "size": 64,
                "resize_mode": mode,
                "interpolation": "bilinear",
                "mean": [0, 0, 0],
                "std": [1, 1, 1],
                "fill_color": fill,
            }
        )(frame, [region])[0].copy()

    longest = run("longest", fill=255)
    assert np.all(longest[:, :10, :] == 1.0) and np.all(longest[:, -10:, :] == 1.0)  # 64x21 image, padded
    assert not np.all(longest[:, 32, :] == 1.0)
    shortest, squash = run("shortest"), run("squash")
    assert not np.array_equal(shortest, squash) and not np.array_equal(run("longest"), longest)


def test_a_folder_exported_before_fill_color_still_loads(tiny_folder, copy_folder, photos):
    """Folders from before 'longest' have no preprocess.fill_color: they load and preprocess as before."""
    import json

    from cookstate.runtime.towers.framepath import Model

    folder = copy_folder(tiny_folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["preprocess"].pop("fill_color") == 0
    (folder / "manifest.json").write_text(json.dumps(manifest))
    frame = read_image(photos[0])
    region = [Region("full", 0, 0, frame.shape[1], frame.shape[0])]
    assert np.array_equal(Model(folder).preprocess(frame, region), Model(tiny_folder).preprocess(frame, region))
