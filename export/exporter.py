"""Offline exporter (dev machine, needs torch + open_clip + onnx): open_clip model -> model folder.

The folder holds the image tower as ONNX (fp32, optionally int8), the text tower as ONNX, one .npy of
L2-normalised text embeddings per prompt set, and manifest.json with everything the torch-free
runtime needs to reproduce open_clip's preprocessing and scores exactly.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import logging
import os
import shutil
import socket
import sys
import tempfile
import urllib.parse
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import sha256_file
from cookstate.runtime.frames.sources import read_image
from cookstate.runtime.towers.cpu import this_cpu
from cookstate.runtime.towers.imageencoder import CHECK_EMBEDDINGS, CHECK_IMAGES, preprocess_check_images
from cookstate.runtime.towers.int8check import CHECK_FOLDER, MIN_INT8_COSINE, cosines_to, encode_one_by_one
from cookstate.runtime.towers.manifest import FORMAT, RANDOM_WEIGHTS_WARNING, write_manifest
from cookstate.runtime.towers.ortsession import make_session
from cookstate.runtime.towers.preprocess import Preprocessor, Region
from cookstate.runtime.towers.prompts import ROLES, default_prompt_file, load_prompt_file, manifest_rows
from cookstate.runtime.towers.texttower import TEXT_CHECK_EMBEDDINGS, TEXT_CHECK_TOKENS

OPSET = 17
PARITY_TOLERANCE = 1e-4  # max |ONNX - torch| of an L2-normalised embedding
IMAGE_FP32 = "image_encoder.onnx"
IMAGE_INT8 = "image_encoder.int8.onnx"
TEXT_FP32 = "text_encoder.onnx"
TEXT_INT8 = "text_encoder.int8.onnx"


def _torch():
    try:
        import open_clip
        import torch
    except ImportError as exc:
        raise CookstateError(
            f"exporting needs torch and open_clip ({exc}); on the dev machine run: "
            "pip install torch==2.14.1 torchvision==0.29.1 && pip install 'cookstate[export]'"
        ) from None
    return torch, open_clip


def register_model_config(path: str | Path) -> str:
    """Make an architecture described by an open_clip model-config JSON known to open_clip; returns its name."""
    _, open_clip = _torch()
    path = Path(path)
    if not path.is_file() or path.suffix != ".json":
        raise CookstateError(f"--model-config {path} is not an open_clip model config .json file")
    open_clip.add_model_config(path)
    return path.stem


# The keys of open_clip's PreprocessCfg that a pretrained config sets; "size" comes from the architecture.
PREPROCESS_KEYS = ("mean", "std", "interpolation", "resize_mode", "fill_color")


def _check_preprocess_values(values: dict, what: str) -> dict:
    """open_clip preprocess keys as a pretrained config or JSON file holds them, checked and normalised."""
    from cookstate.runtime.base.files import check_int, check_number
    from cookstate.runtime.towers.manifest import INTERPOLATIONS, RESIZE_MODES

    checked = {}
    for name in ("mean", "std"):
        if name in values:
            value = values[name]
            value = list(value) if isinstance(value, (list, tuple)) else [value] * 3  # open_clip: a scalar is 3
            if len(value) != 3:
                raise CookstateError(f"{what}: {name!r} must be one number or three, got {values[name]!r}")
            checked[name] = [check_number(v, f"{what}: {name!r}", positive=name == "std") for v in value]
    for name, known in (("interpolation", INTERPOLATIONS), ("resize_mode", RESIZE_MODES)):
        if name in values:
            if values[name] not in known:
                raise CookstateError(f"{what}: {name!r} must be one of {', '.join(known)}, got {values[name]!r}")
            checked[name] = values[name]
    if "fill_color" in values:
        fill = check_int(values["fill_color"], f"{what}: 'fill_color'", minimum=0)
        if fill > 255:
            raise CookstateError(f"{what}: 'fill_color' must be a grey level 0-255, got {fill!r}")
        checked["fill_color"] = fill
    return checked


def read_pretrained_config(model_name: str, spec: str | Path) -> dict:
    """--pretrained-config: the preprocessing and QuickGELU a tag was trained with, read from open_clip's own
    pretrained table (nothing is downloaded), or from a JSON file: open_clip's open_clip_config.json (its
    "preprocess_cfg"), or an object of open_clip preprocess keys (mean, std, interpolation, resize_mode,
    fill_color, optionally size, mode, quick_gelu). Returns {"source", "preprocess", "quick_gelu"}."""
    from cookstate.runtime.base.files import check_bool, check_dict, check_known_keys, read_json

    _, open_clip = _torch()
    spec = str(spec)
    if spec.endswith(".json") or Path(spec).is_file():
        path = Path(spec)
        what = f"--pretrained-config {path}"
        data = check_dict(read_json(path, "pretrained config", missing="does not exist"), what)
        if "preprocess_cfg" in data:  # open_clip_config.json, as the hub holds it beside the weights
            values = check_dict(data["preprocess_cfg"], f"{what}: 'preprocess_cfg'")
            quick_gelu = check_dict(data.get("model_cfg", {}), f"{what}: 'model_cfg'").get("quick_gelu", False)
            extra: tuple[str, ...] = ("size", "mode")
        else:
            values, quick_gelu = data, data.get("quick_gelu", False)
            extra = ("size", "mode", "quick_gelu")
        check_known_keys(values, what, (*PREPROCESS_KEYS, *extra))
        if values.get("mode", "RGB") != "RGB":
            raise CookstateError(f"{what}: 'mode' must be 'RGB' (open_clip's only mode), got {values['mode']!r}")
        result = {"source": f"file {path.name}", "preprocess": _check_preprocess_values(values, what)}
        result["quick_gelu"] = check_bool(quick_gelu, f"{what}: 'quick_gelu'")
        if "size" in values:
            result["size"] = values["size"]
        return result
    tags = open_clip.list_pretrained_tags_by_model(model_name)
    if spec not in tags:
        raise CookstateError(
            f"--pretrained-config {spec!r} is not a tag open_clip knows for {model_name} (known: "
            f"{', '.join(tags) or 'none'}); pass one of those, or a JSON file of open_clip preprocess keys "
            '(e.g. {"mean": [0, 0, 0], "std": [1, 1, 1], "interpolation": "bilinear", "resize_mode": "shortest"})'
        )
    cfg = open_clip.get_pretrained_cfg(model_name, spec)
    values = {name: cfg[name] for name in PREPROCESS_KEYS if name in cfg}
    return {
        "source": f"open_clip pretrained config {model_name}/{spec}",
        "tag": spec,
        "preprocess": _check_preprocess_values(values, f"open_clip's pretrained config {model_name}/{spec}"),
        "quick_gelu": bool(cfg.get("quick_gelu", False)),
        # what identifies the tag's weights, so a checkpoint can be traced to it
        **{name: cfg[name] for name in ("hf_hub", "url") if cfg.get(name)},
    }


def _differences(facts: dict, quick_gelu: bool, values: dict, tag_quick_gelu: bool) -> list[str]:
    """How a tag's preprocessing and QuickGELU differ from what an export would use, in words."""
    found = [
        f"{name} {values[name]}"
        for name in PREPROCESS_KEYS
        if name in values and values[name] != facts.get(name, 0 if name == "fill_color" else None)
    ]
    if tag_quick_gelu != quick_gelu:
        found.append(f"quick_gelu {tag_quick_gelu}")
    return found


def checkpoint_preprocessing_warning(model_name: str, facts: dict, quick_gelu: bool) -> str | None:
    """For a --checkpoint exported without --pretrained-config: the warning (or note) naming the pretrained
    tags of this architecture that preprocess differently from its defaults, which a checkpoint gets."""
    _, open_clip = _torch()
    differing = {}
    tags = open_clip.list_pretrained_tags_by_model(model_name)
    for tag in tags:
        cfg = open_clip.get_pretrained_cfg(model_name, tag)
        values = _check_preprocess_values({k: cfg[k] for k in PREPROCESS_KEYS if k in cfg}, f"{model_name}/{tag}")
        found = _differences(facts, quick_gelu, values, bool(cfg.get("quick_gelu", False)))
        if found:
            differing[tag] = found
    if not differing:
        return None
    listed = "; ".join(f"{tag}: {', '.join(found)}" for tag, found in differing.items())
    if len(differing) == len(tags):
        return (
            f"WARNING: every pretrained tag open_clip knows for {model_name} was trained with other preprocessing "
            f"than the architecture defaults this checkpoint gets ({listed}). Pass --pretrained-config TAG (or a "
            f"JSON file) for the tag the checkpoint is, or every score is quietly off"
        )
    return (
        f"note: some pretrained tags of {model_name} were trained with other preprocessing than the "
        f"architecture defaults used here ({listed}); if the checkpoint is one of them, pass --pretrained-config TAG"
    )


def _reachable(url: str, timeout_s: float = 3.0) -> bool:
    parts = urllib.parse.urlsplit(url)
    port = parts.port or (443 if parts.scheme == "https" else 80)
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


def check_model_name(model_name: str) -> None:
    """One error, with the likeliest names, for an architecture open_clip does not know."""
    _, open_clip = _torch()
    known = open_clip.list_models()
    if model_name in known:
        return
    close = [name for name in known if name.lower() == model_name.lower()] or difflib.get_close_matches(
        model_name, known, n=3
    )
    raise CookstateError(
        f"--model {model_name!r} is not an open_clip architecture"
        + (f" (did you mean {', '.join(close)}?)" if close else "")
        + "; see open_clip.list_models(), or describe a new one with --model-config FILE.json"
    )


def build_open_clip_model(
    model_name: str,
    pretrained: str | None = None,
    checkpoint: str | Path | None = None,
    pretrained_config: dict | None = None,
    seed: int | None = None,
):
    """(the open_clip model exactly as open_clip.create_model_and_transforms builds it, its weights' identity).

    `seed`: of random weights (default 0), so that one command exports one model (one model_id) every time.

    `pretrained_config` (read_pretrained_config's result) sets the preprocessing and QuickGELU of the tag a
    checkpoint was trained as, as open_clip does itself when it downloads that tag."""
    torch, open_clip = _torch()
    if pretrained is not None and checkpoint is not None:
        raise CookstateError("give either --pretrained TAG or --checkpoint FILE, not both")
    if pretrained is not None and pretrained_config is not None:
        raise CookstateError(
            f"--pretrained {pretrained} already brings its tag's preprocessing; --pretrained-config is for "
            "--checkpoint FILE (or --pretrained none)"
        )
    check_model_name(model_name)
    if seed is not None and (pretrained is not None or checkpoint is not None):
        raise CookstateError("--seed applies to random weights (--pretrained none), not to trained ones")
    force = {}
    if pretrained_config is not None:
        force["force_preprocess_cfg"] = pretrained_config["preprocess"]
        has_quick_gelu = bool(open_clip.get_model_config(model_name).get("quick_gelu", False))
        if pretrained_config["quick_gelu"] and not has_quick_gelu:
            force["force_quick_gelu"] = True  # the tag was trained with QuickGELU; a plain GELU would be wrong
        elif has_quick_gelu and not pretrained_config["quick_gelu"]:
            raise CookstateError(
                f"{pretrained_config['source']} was trained without QuickGELU, but --model {model_name} uses it; "
                f"pass the architecture without '-quickgelu'"
            )
    if checkpoint is not None:
        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise CookstateError(f"--checkpoint {checkpoint} does not exist")
        weights = {"source": "checkpoint", "checkpoint": checkpoint.name, "checkpoint_sha256": sha256_file(checkpoint)}
        source = str(checkpoint)
    elif pretrained is not None:
        tags = open_clip.list_pretrained_tags_by_model(model_name)
        if pretrained not in tags:
            raise CookstateError(
                f"--pretrained {pretrained!r} is not a tag open_clip knows for {model_name} "
                f"(known: {', '.join(tags) or 'none'}); to use weights you have as a file, pass "
                f"--checkpoint FILE, or --pretrained none for random weights"
            )
        weights = {"source": "pretrained", "pretrained": pretrained}
        source = pretrained
        # The hub client retries for about a minute where there is no route; a 3 s probe fails at once.
        offline = os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes")
        endpoint = os.environ.get("HF_ENDPOINT", "https://huggingface.co")
        if not offline and not _reachable(endpoint):
            raise CookstateError(
                f"cannot reach the model hub ({endpoint}) to download the {model_name}/{pretrained} weights. "
                f"Download the checkpoint on a machine that can and pass --checkpoint FILE (an open_clip state "
                f"dict: .pt, .bin or .safetensors), or, if the weights are in your Hugging Face cache, set "
                f"HF_HUB_OFFLINE=1"
            )
    else:
        weights = {"source": "random", "seed": 0 if seed is None else seed}
        source = None
        torch.manual_seed(weights["seed"])  # open_clip draws the initial weights from torch's generator
    try:
        # create_model_and_transforms calls this; it has no fill_color argument, so force_preprocess_cfg is used
        model = open_clip.create_model(model_name, pretrained=source, **force)
    except Exception as exc:  # torch.load and open_clip raise many types for a bad file or no network
        if checkpoint is not None:
            raise CookstateError(
                f"--checkpoint {checkpoint} does not load into {model_name}: {str(exc).splitlines()[0][:300]}. "
                f"Pass the --model the checkpoint was trained as (open_clip.list_models(); its tags: "
                f"open_clip.list_pretrained()), or --model-config FILE.json for an architecture open_clip lacks"
            ) from None
        if pretrained is not None:
            raise CookstateError(
                f"could not download the {model_name}/{pretrained} weights ({str(exc)[:300]}). On a machine "
                f"without a route to the model hub, download the checkpoint elsewhere and pass "
                f"--checkpoint FILE (an open_clip state dict: .pt, .bin or .safetensors)"
            ) from None
        raise
    model.eval()
    if pretrained_config is not None:
        weights["preprocessing"] = pretrained_config["source"]
        weights["pretrained_config"] = {k: v for k, v in pretrained_config.items() if k != "source"}
        if force.get("force_quick_gelu"):
            weights["quick_gelu"] = "forced: the pretrained config says the weights were trained with QuickGELU"
    elif checkpoint is not None:
        weights["preprocessing"] = "architecture defaults (no --pretrained-config)"
    return model, weights


UNTRAINED_NOTE = (
    "its logit scale is exactly open_clip's initial value ln(1/0.07), which training always moves, "
    "so these weights are treated as random"
)


def looks_untrained(model) -> bool:
    """Trained CLIPs end with logit_scale near ln(100); a freshly initialised one sits at ln(1/0.07)."""
    value = float(model.logit_scale.detach().reshape(-1)[0])
    return abs(value - float(np.log(1 / 0.07))) < 1e-6


def _weights_fingerprint(model) -> str:
    """sha256 over every tensor of the state dict: the identity that ties text embeddings to this encoder."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().contiguous().cpu().numpy().tobytes())
    return digest.hexdigest()


def preprocess_facts(model, model_name: str = "the model") -> dict:
    """The manifest's preprocess entry: open_clip's final preprocess config of this model, checked to be one
    the runtime reproduces (square, RGB, a known resize mode and filter)."""
    visual = getattr(model, "visual", None)
    if visual is None or not hasattr(visual, "preprocess_cfg"):
        raise CookstateError(f"{model_name} has no image tower (model.visual) that cookstate can export")
    cfg = dict(visual.preprocess_cfg)
    size = cfg["size"]
    size = [int(size), int(size)] if isinstance(size, int) else [int(s) for s in size]
    if size[0] != size[1]:
        raise CookstateError(f"{model_name} takes {size[0]}x{size[1]} images; cookstate exports square towers only")
    if cfg.get("mode", "RGB") != "RGB":
        raise CookstateError(f"{model_name} takes {cfg['mode']} images; cookstate exports RGB towers only")
    checked = _check_preprocess_values(
        {name: cfg[name] for name in PREPROCESS_KEYS if name in cfg}, f"{model_name}'s preprocess config"
    )
    return {
        "size": size,
        "resize_mode": checked.get("resize_mode", "shortest"),
        "interpolation": checked.get("interpolation", "bicubic"),
        "fill_color": checked.get("fill_color", 0),  # the padding grey level of resize_mode 'longest'
        "crop": "center",
        "mean": checked["mean"],
        "std": checked["std"],
        "color": "RGB",
        "scale": "1/255",
    }


def synthetic_check_images(count: int = 4, seed: int = 0) -> list[np.ndarray]:
    """Deterministic photo-like BGR frames (gradients, discs, texture) for the ONNX-vs-torch check."""
    rng = np.random.default_rng(seed)
    frames = []
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    for _ in range(count):
        base = np.stack(
            [xx / 640 * rng.uniform(80, 255), yy / 480 * rng.uniform(80, 255), np.full_like(xx, rng.uniform(0, 255))],
            axis=-1,
        )
        for _disc in range(6):
            cx, cy, radius = rng.uniform(0, 640), rng.uniform(0, 480), rng.uniform(20, 160)
            mask = (xx - cx) ** 2 + (yy - cy) ** 2 < radius**2
            base[mask] = rng.uniform(0, 255, size=3)
        base += rng.normal(0, 12, size=base.shape)
        frames.append(np.clip(base, 0, 255).astype(np.uint8))
    return frames


def _towers(model):
    """torch modules whose outputs are the L2-normalised embeddings the runtime uses: (image, text)."""
    torch, _ = _torch()
    module_base: Any = torch.nn.Module  # torch is a local here (imported late), so mypy cannot see its classes

    class NormalizedTower(module_base):
        def __init__(self, encode):
            super().__init__()
            self.model = model  # registered, so export sees the weights
            self.encode = encode

        def forward(self, x):
            return torch.nn.functional.normalize(self.encode(x), dim=-1)

    return NormalizedTower(model.encode_image).eval(), NormalizedTower(model.encode_text).eval()


def _export_onnx(module, example, path: Path, input_name: str) -> None:
    torch, _ = _torch()
    # The legacy exporter writes one self-contained file; it needs the MHA fast path off.
    torch.backends.mha.set_fastpath_enabled(False)
    # The legacy exporter warns about its own deprecation and internals; the parity check is what counts.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (example,),
            str(path),
            dynamo=False,
            opset_version=OPSET,
            do_constant_folding=True,
            input_names=[input_name],
            output_names=["embedding"],
            dynamic_axes={input_name: {0: "batch"}, "embedding": {0: "batch"}},
        )


def _export_tower(module, example: np.ndarray, path: Path, input_name: str, what: str) -> None:
    """_export_onnx, with a failure of the exporter as one error naming the tower instead of a traceback."""
    torch, _ = _torch()
    try:
        _export_onnx(module, torch.from_numpy(example), path, input_name)
    except Exception as exc:  # torch.onnx raises many types for an operator or control flow it cannot write
        raise CookstateError(
            f"{what} cannot be exported to ONNX (opset {OPSET}): {type(exc).__name__}: "
            f"{str(exc).splitlines()[0][:300] if str(exc) else ''}. Families exported and checked here: ViT, "
            "ModifiedResNet (RN50), ConvNeXt, FastViT/MobileCLIP; pick one of those with --model"
        ) from None


def _check_parity(what: str, path: Path, torch_fn, inputs: np.ndarray) -> float:
    """Fails loudly unless ONNX matches torch on every input, fed in batches of 1, 2 and 3
    (an export can silently fix the batch axis at the example's size)."""
    torch, _ = _torch()
    session = make_session(path, threads=2)
    name = session.get_inputs()[0].name
    worst, start, sizes = 0.0, 0, itertools.cycle((1, 2, 3))
    while start < len(inputs):
        chunk = np.ascontiguousarray(inputs[start : start + next(sizes)])
        start += len(chunk)
        with torch.no_grad():
            expected = torch_fn(torch.from_numpy(chunk)).numpy()
        got = session.run(None, {name: chunk})[0]
        if got.shape != expected.shape:
            raise CookstateError(f"{what}: ONNX gives shape {got.shape} at batch {len(chunk)}, torch {expected.shape}")
        worst = max(worst, float(np.max(np.abs(got - expected))))
    if worst > PARITY_TOLERANCE:
        raise CookstateError(
            f"{what}: ONNX differs from torch by {worst:.2e} (max abs) > {PARITY_TOLERANCE:g}; export refused"
        )
    return worst


# What the int8 encoder is; the manifest records it, so a cache made by another recipe can be told apart.
# 7-bit signed weights per output channel (reduce_range): without VNNI, onnxruntime sums pairs of u8 x s8
# products in 16 bits, and 8-bit weights saturate them (ViT-B-32 min cosine 0.93-0.95 to fp32 on an AVX2-only
# EPYC); 7 bits cannot. Measured in one run per CPU, random ViT-B-32, min cosine over check images / CPU-ms
# per 2 crops at 1 thread: AVX2-only EPYC 0.99973 / 120 (fp32 248; 8-bit weights 0.99195), AVX-512 VNNI EPYC
# 0.99973 / 71 (fp32 239; 8-bit weights 0.99985 / 69). NOTES.md has both tables.
INT8_RECIPE = "dynamic, QInt8 7-bit weights per channel (reduce_range), MatMul/Gemm, a ViT's patch embedding as MatMul"


def patch_embedding_as_matmul(model) -> bool:
    """Rewrites a ViT's patch embedding, a Conv on the image input whose stride equals its kernel, as the
    same product written as reshape/transpose + MatMul (+ Add for a bias), in place; False where the graph
    has no such Conv. Dynamic int8 then quantises it: onnxruntime's int8 convolution is 5-10x slower than
    fp32, its int8 MatMul is not (ViT-B-32, two crops, 1 thread, measured in one run: 29.2 -> 27.7 ms)."""
    from onnx import helper, numpy_helper

    graph = model.graph
    image = graph.input[0]
    dims = [d.dim_value for d in image.type.tensor_type.shape.dim[1:]]
    weights = {t.name: t for t in graph.initializer}
    for index, node in enumerate(graph.node):
        if node.op_type != "Conv" or node.input[0] != image.name or node.input[1] not in weights:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        weight = numpy_helper.to_array(weights[node.input[1]])  # (D, C, P, P)
        if weight.ndim != 4:
            return False
        out_dim, channels, patch, patch_w = weight.shape
        if (
            len(dims) != 3
            or dims[0] != channels
            or patch != patch_w
            or list(attrs.get("kernel_shape", [patch, patch])) != [patch, patch]
            or list(attrs.get("strides", [1, 1])) != [patch, patch]
            or any(attrs.get("pads", [0, 0, 0, 0]))
            or list(attrs.get("dilations", [1, 1])) != [1, 1]
            or attrs.get("group", 1) != 1
            or any(d <= 0 or d % patch for d in dims[1:])
        ):
            return False
        rows, cols = dims[1] // patch, dims[2] // patch
        name = f"{node.name or 'conv'}/as_matmul"
        taken = {t.name for t in graph.initializer} | {o for n in graph.node for o in n.output}
        if any(t.startswith(name + "/") for t in taken):
            return False  # the names this rewrite would add are in use
        constants = {
            f"{name}/patches_shape": np.array([-1, channels, rows, patch, cols, patch], np.int64),
            f"{name}/flat_shape": np.array([-1, rows * cols, channels * patch * patch], np.int64),
            f"{name}/weight": np.ascontiguousarray(weight.reshape(out_dim, -1).T),
            f"{name}/grid_shape": np.array([-1, out_dim, rows, cols], np.int64),
        }
        product = f"{name}/product"
        nodes = [
            helper.make_node("Reshape", [image.name, f"{name}/patches_shape"], [f"{name}/patches"]),
            helper.make_node("Transpose", [f"{name}/patches"], [f"{name}/patches_t"], perm=[0, 2, 4, 1, 3, 5]),
            helper.make_node("Reshape", [f"{name}/patches_t", f"{name}/flat_shape"], [f"{name}/flat"]),
            helper.make_node("MatMul", [f"{name}/flat", f"{name}/weight"], [product]),
        ]
        if len(node.input) > 2 and node.input[2]:
            nodes.append(helper.make_node("Add", [product, node.input[2]], [f"{name}/biased"]))
            product = f"{name}/biased"
        nodes += [
            helper.make_node("Transpose", [product], [f"{name}/channels_first"], perm=[0, 2, 1]),
            helper.make_node("Reshape", [f"{name}/channels_first", f"{name}/grid_shape"], [node.output[0]]),
        ]
        del graph.node[index]
        for offset, new_node in enumerate(nodes):
            graph.node.insert(index + offset, new_node)
        graph.initializer.extend(numpy_helper.from_array(value, key) for key, value in constants.items())
        still_read = any(node.input[1] in n.input for n in graph.node) or node.input[1] in {
            v.name for v in (*graph.input, *graph.output)
        }
        if not still_read:
            graph.initializer.remove(weights[node.input[1]])
        return True
    return False


def quantize_int8(fp32_path: Path, int8_path: Path) -> bool:
    """The int8 image encoder by INT8_RECIPE; True where the patch embedding was quantised too."""
    import onnx
    from onnxruntime.quantization import QuantType

    model = onnx.load(str(fp32_path))
    patched = patch_embedding_as_matmul(model)
    source = int8_path.with_name(int8_path.name + ".in.onnx")
    onnx.save(model, str(source))
    del model
    # MatMul/Gemm only, signed weights: int8 convolutions and unsigned weights are slower on CPUs here;
    # reduce_range per channel: accurate without VNNI too (INT8_RECIPE)
    try:
        _quantize_dynamic(source, int8_path, QuantType.QInt8, reduce_range=True)
    finally:
        source.unlink(missing_ok=True)
    return patched


# The text tower's int8 (TEXT_INT8_RECIPE): 8-bit unsigned weights per output channel. onnxruntime multiplies u8
# by u8 in 16-bit lanes summed into 32 bits on every x86 CPU, so no sum saturates without VNNI either. The
# image tower's 7-bit signed weights reach only cosine 0.9977 on a text tower (random ViT-B-32, 64 sentences,
# one a run; 8-bit signed 0.9991 but saturating without VNNI; u8 0.9992), and a text tower runs 12 layers on 77
# tokens where the image tower runs them on 50 patches. CPU-ms per sentence at 1 thread, same run, AVX-512 VNNI
# EPYC under load ~3: fp32 94, u8 55, 7-bit s8 28 (benchmarks/lab.py measures the sentences per second).
TEXT_INT8_RECIPE = "dynamic, QUInt8 8-bit weights per channel, MatMul/Gemm, one sentence a run"
# The sentences the runtime checks the text tower's int8 with on its own CPU, after the prompt file's first ones:
# a cut at the context, punctuation and digits, accents, a single word.
TEXT_CHECK_SENTENCES = (
    "a photo of water in a steel pot on a gas stove that is slowly coming to a rolling boil with large bubbles "
    "breaking at the surface and white steam rising from it while the glass lid rattles and the blue flame below "
    "is turned down to medium, seen from above by the robot's camera in a bright kitchen with tiled walls, a "
    "wooden spoon resting on the rim and a timer ringing on the counter beside a bowl of raw pasta",
    "Egg white: 100% set (not runny), 3 min at 180 °C!",
    "crème brûlée, golden-brown and caramelised",
    "onions",
)
TEXT_CHECK_FROM_PROMPTS = 28  # the prompt file's first sentences: 32 check sentences in all, ~2 s once per CPU


def quantize_text_int8(fp32_path: Path, int8_path: Path) -> None:
    """The int8 text encoder by TEXT_INT8_RECIPE."""
    from onnxruntime.quantization import QuantType

    _quantize_dynamic(fp32_path, int8_path, QuantType.QUInt8, reduce_range=False)


def _quantize_dynamic(source: Path, int8_path: Path, weight_type, reduce_range: bool) -> None:
    from onnxruntime.quantization import quantize_dynamic

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # it advises pre-processing on the root logger; measured unnecessary here
    try:
        quantize_dynamic(
            str(source),
            str(int8_path),
            op_types_to_quantize=["MatMul", "Gemm"],
            weight_type=weight_type,
            per_channel=True,
            reduce_range=reduce_range,
        )
    finally:
        root.setLevel(level)


def reparameterized(model):
    """(the model in its inference form, how many blocks were fused): a copy in which timm's
    reparameterize_model has fused the training-time branches of MobileOne, RepMixer, large-kernel and
    conditional-position blocks (FastViT, the MobileCLIP towers) into single convolutions, or the model
    itself and 0 where it has none. The fused form computes the same function with fewer operations
    (MobileCLIP2-S0, 2 crops, 1 thread: 130-143 -> 89 CPU-ms); the exporter checks it against the original."""
    hooks = ("fuse", "reparameterize", "switch_to_deploy")
    count = sum(1 for module in model.modules() if any(callable(getattr(module, h, None)) for h in hooks))
    if not count:
        return model, 0
    try:
        from timm.utils.model import reparameterize_model
    except ImportError as exc:
        raise CookstateError(
            f"this tower has {count} re-parameterisable blocks and re-parameterising them needs timm ({exc}): "
            "pip install 'cookstate[export]'"
        ) from None
    return reparameterize_model(model, inplace=False).eval(), count


def tower_family(model) -> str:
    """The image tower's family, which decides its int8 recipe: vit, modified-resnet, fastvit, convnext, or
    the tower's class name for one not measured here."""
    visual = model.visual
    name = type(visual).__name__
    if name == "TimmModel":
        name = type(visual.trunk).__name__
    return {
        "VisionTransformer": "vit",
        "ModifiedResNet": "modified-resnet",
        "FastVit": "fastvit",
        "ConvNeXt": "convnext",
    }.get(name, name)


# The int8 recipe per tower family: the fastest at cosine >= 0.999 to fp32 among fp32, dynamic int8 of
# MatMul/Gemm (INT8_RECIPE) and static QDQ per-channel int8 (calibrated on the check images, convolutions
# too), measured on this machine in one run per tower (CPU-ms per 2-crop encode, 1 / 2 threads, onnxruntime
# 1.32, random weights; benchmarks/towers.py measures again). Static QDQ was the slowest for every tower
# (MobileCLIP2-S0 240 / 312, RN50 190 / 286 against fp32 86 / 87 and 169 / 190), so no recipe quantises
# convolutions.
INT8_BY_FAMILY = {
    "vit": ("dynamic", "dynamic int8 of the matrix products is 3-4x faster than fp32 on ViT towers"),
    "convnext": ("dynamic", "dynamic int8 measured 72 / 83 against fp32 177 / 216 (convnext_tiny)"),
    "modified-resnet": ("dynamic", "dynamic int8 measured 144 / 188 against fp32 169 / 190 (RN50)"),
    "fastvit": (
        "fp32",
        "int8 measured no robust gain on this convolutional tower (MobileCLIP2-S0, re-parameterised, two runs): "
        "dynamic int8 80-81 / 88-99 against fp32 85-86 / 87-122, within this machine's noise and at cosine "
        "0.9999; static QDQ per-channel 240 / 312",
    ),
}


def tokenizer_name(open_clip, model_name: str) -> str:
    """How open_clip tokenizes this model's text, in words."""
    text_cfg = (open_clip.get_model_config(model_name) or {}).get("text_cfg") or {}
    if text_cfg.get("hf_tokenizer_name"):
        return f"the Hugging Face tokenizer {text_cfg['hf_tokenizer_name']!r}"
    return "another tokenizer than CLIP's BPE"


def load_tokenizer(model_name: str):
    """open_clip's tokenizer for the model, or one clear error where it cannot be had here (SigLIP's
    SentencePiece tokenizer comes from the Hugging Face hub and needs transformers)."""
    _, open_clip = _torch()
    try:
        return open_clip.get_tokenizer(model_name)
    except Exception as exc:  # ImportError without transformers, hub errors offline, OSError for a bad folder
        text_cfg = (open_clip.get_model_config(model_name) or {}).get("text_cfg") or {}
        name = text_cfg.get("hf_tokenizer_name")
        detail = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
        if not name:
            raise CookstateError(f"open_clip cannot make the tokenizer of {model_name} ({detail})") from None
        raise CookstateError(
            f"{model_name}'s text side needs the Hugging Face tokenizer {name!r} (SentencePiece for SigLIP), which "
            f"cannot be loaded here ({detail}). The prompt embeddings are computed with it at export (the robot "
            f"needs no text tower): on the dev machine pip install transformers sentencepiece and have the "
            f"tokenizer in the Hugging Face cache (fetch it once where the hub can be reached, then set "
            f"HF_HUB_OFFLINE=1), or name a local tokenizer folder as text_cfg.hf_tokenizer_name in a --model-config"
        ) from None


def _text_tower_facts(model, tokenizer) -> dict | None:
    """What the runtime's tokenizer must match; None where the model does not use CLIP's BPE."""
    from open_clip.tokenizer import SimpleTokenizer

    from cookstate.runtime.towers.tokenizer import vocab_sha256

    if type(tokenizer) is not SimpleTokenizer or getattr(tokenizer, "reduction_fn", None) is not None:
        return None
    if tokenizer.clean_fn.__name__ != "_clean_lower" or len(tokenizer.encoder) != 49408:
        return None
    text = getattr(model, "text", model)  # CustomTextCLIP (MobileCLIP, ...) keeps its text tower apart
    return {
        "file": TEXT_FP32,
        "input": "tokens",
        "context_length": int(tokenizer.context_length),
        "tokenizer": "clip-bpe",
        "vocab_sha256": vocab_sha256(),
        "sot_token_id": int(tokenizer.sot_token_id),
        "eot_token_id": int(tokenizer.eot_token_id),
        "pad_token_id": 0,
        "clean": "lower",
        "pooling": getattr(text, "text_pool_type", getattr(text, "pool_type", "argmax")),
        "attention_mask": "causal" if getattr(text, "attn_mask", None) is not None else "none",
    }


def _count_ops(path: Path, op_type: str) -> int:
    import onnx

    return sum(1 for node in onnx.load(str(path), load_external_data=False).graph.node if node.op_type == op_type)


def square_check_images(frames: Sequence[np.ndarray], size: int) -> np.ndarray:
    """The check images the model folder keeps for the runtime's int8 check: each frame's centre square at the
    model's input size, uint8 BGR (150 KB each at 224 px)."""
    squares = []
    for frame in frames:
        side = min(frame.shape[:2])
        top, left = (frame.shape[0] - side) // 2, (frame.shape[1] - side) // 2
        square = frame[top : top + side, left : left + side]
        squares.append(cv2.resize(square, (size, size), interpolation=cv2.INTER_AREA))
    return np.stack(squares)


def _int8_encoder(work: Path, images: np.ndarray, preprocessor, model_name: str, family: str, log) -> dict:
    """The manifest entry of the int8 image encoder, made by the family's recipe (INT8_BY_FAMILY), with the check
    images and their fp32 embeddings the runtime checks it with on its own CPU (imageencoder.py). Where int8 is
    not worth it (measured slower, or below MIN_INT8_COSINE on this CPU too) the entry names the fp32 graph and
    says why, so `--int8` on the robot is never slower than fp32; the log says so too."""
    recipe, measured = INT8_BY_FAMILY.get(
        family, ("dynamic", f"the {family} family was not measured here; dynamic int8 of MatMul/Gemm is kept")
    )

    def as_fp32(reason: str, cosine: float = 1.0) -> dict:
        log(
            f"cookstate: note: --quantize int8 leaves the {model_name} image tower ({family}) in fp32: {reason}; "
            "its int8 encoder is the fp32 graph"
        )
        return {
            "file": IMAGE_FP32,
            "input": "image",
            "quantized": False,
            "family": family,
            "recipe": "fp32 graph: int8 not worth it",
            "reason": reason,
            "min_cosine_vs_fp32": cosine,
        }

    if recipe == "fp32":
        return as_fp32(measured)
    log("quantising the image tower to int8 (dynamic, signed 7-bit weights per channel, MatMul/Gemm) ...")
    patched = quantize_int8(work / IMAGE_FP32, work / IMAGE_INT8)
    inputs = preprocess_check_images(images, preprocessor)
    expected = encode_one_by_one(make_session(work / IMAGE_FP32, threads=2), inputs)
    cosine = float(np.min(cosines_to(make_session(work / IMAGE_INT8, threads=2), inputs, expected)))
    cpu = this_cpu().describe()
    log(f"  int8 vs fp32 embedding cosine (min over {len(images)} check images, on {cpu}): {cosine:.5f}")
    if cosine < MIN_INT8_COSINE:
        (work / IMAGE_INT8).unlink()
        return as_fp32(
            f"dynamic int8 reached cosine {cosine:.5f} < {MIN_INT8_COSINE} to fp32 on the check images on {cpu} "
            f"({this_cpu().int8_note()})",
            cosine,
        )
    (work / CHECK_FOLDER).mkdir()
    np.save(work / CHECK_IMAGES, images)
    np.save(work / CHECK_EMBEDDINGS, expected.astype(np.float32))
    convolutions = _count_ops(work / IMAGE_INT8, "Conv")
    if convolutions:
        log(
            f"cookstate: note: --quantize int8 leaves {convolutions} convolutions of the {model_name} image tower "
            "in fp32: int8 convolutions measured slower here than fp32 (static QDQ per-channel 2-3x)"
        )
    return {
        "file": IMAGE_INT8,
        "input": "image",
        "quantized": True,
        "family": family,
        "min_cosine_vs_fp32": cosine,
        "checked_on_cpu": cpu,
        # the runtime checks the graph again on its own CPU with these (imageencoder.py)
        "check": {"images": CHECK_IMAGES, "fp32_embeddings": CHECK_EMBEDDINGS, "min_cosine": MIN_INT8_COSINE},
        "recipe": INT8_RECIPE,
        "patch_embedding_int8": patched,
        "fp32_convolutions": convolutions,
        "why": measured,
    }


def _text_int8_encoder(work: Path, tokens: np.ndarray, log) -> dict:
    """The text encoder's int8 entry (TEXT_INT8_RECIPE) with the check sentences' tokens and fp32 embeddings the
    runtime checks it with on its own CPU (text.py); where it is below MIN_INT8_COSINE on this CPU already, no
    int8 graph is kept and the entry says why."""
    log("quantising the text tower to int8 (dynamic, unsigned 8-bit weights per channel, MatMul/Gemm) ...")
    quantize_text_int8(work / TEXT_FP32, work / TEXT_INT8)
    expected = encode_one_by_one(make_session(work / TEXT_FP32, threads=2), tokens)
    cosine = float(np.min(cosines_to(make_session(work / TEXT_INT8, threads=2), tokens, expected)))
    cpu = this_cpu().describe()
    log(f"  int8 vs fp32 text embedding cosine (min over {len(tokens)} check sentences, on {cpu}): {cosine:.5f}")
    if cosine < MIN_INT8_COSINE:
        (work / TEXT_INT8).unlink()
        reason = f"int8 reached cosine {cosine:.5f} < {MIN_INT8_COSINE} to fp32 on the check sentences on {cpu}"
        log(f"cookstate: note: --quantize int8 leaves the text tower in fp32: {reason}")
        return {"quantized": False, "reason": reason, "min_cosine_vs_fp32": cosine}
    (work / CHECK_FOLDER).mkdir(exist_ok=True)
    np.save(work / TEXT_CHECK_TOKENS, tokens.astype(np.int64))
    np.save(work / TEXT_CHECK_EMBEDDINGS, expected.astype(np.float32))
    return {
        "file": TEXT_INT8,
        "quantized": True,
        "min_cosine_vs_fp32": cosine,
        "checked_on_cpu": cpu,
        "check": {"tokens": TEXT_CHECK_TOKENS, "fp32_embeddings": TEXT_CHECK_EMBEDDINGS, "min_cosine": MIN_INT8_COSINE},
        "recipe": TEXT_INT8_RECIPE,
    }


def export_model(
    model_name: str,
    out_dir: str | Path,
    pretrained: str | None = None,
    checkpoint: str | Path | None = None,
    pretrained_config: str | Path | None = None,
    prompts_file: str | Path | None = None,
    quantize: str | None = None,
    text_encoder: bool = True,
    overwrite: bool = False,
    model_config: str | Path | None = None,
    check_images: Sequence[str | Path] = (),
    log=print,
    tokenizer=None,
    seed: int | None = None,
) -> Path:
    """Export a model folder; returns its path. Nothing is left at out_dir unless every check passed.

    `tokenizer`: open_clip's tokenizer of the model (its default); a caller may pass one built elsewhere,
    e.g. a SentencePiece tokenizer loaded from a local file, called as open_clip's are: tokenizer(sentences)."""
    torch, open_clip = _torch()
    out_dir = Path(out_dir)
    if quantize not in (None, "int8"):
        raise CookstateError(f"--quantize {quantize!r}: only int8 is supported")
    if out_dir.exists() and not out_dir.is_dir():
        raise CookstateError(f"--out {out_dir} is a file, not a folder")
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise CookstateError(f"--out {out_dir} exists and is not empty; pass --overwrite to replace it")
    prompt_sets = load_prompt_file(prompts_file or default_prompt_file())
    if model_config is not None:
        model_name = register_model_config(model_config)
    check_model_name(model_name)
    tag_config = read_pretrained_config(model_name, pretrained_config) if pretrained_config is not None else None

    if tokenizer is None:  # before the model is built, so a tokenizer that cannot be had fails at once
        tokenizer = load_tokenizer(model_name)
    model, weights = build_open_clip_model(model_name, pretrained, checkpoint, tag_config, seed=seed)
    semantic = weights["source"] != "random"
    if semantic and looks_untrained(model):
        semantic = False
        weights["untrained"] = UNTRAINED_NOTE
        log(f"cookstate: WARNING: {weights.get('checkpoint', weights.get('pretrained'))}: {UNTRAINED_NOTE}")
    if not semantic:
        log(f"cookstate: WARNING: {model_name} with {RANDOM_WEIGHTS_WARNING}")
    facts = preprocess_facts(model, model_name)
    if tag_config is not None and "size" in tag_config:
        size = tag_config["size"]
        if (list(size) if isinstance(size, (list, tuple)) else [size, size]) != facts["size"]:
            raise CookstateError(
                f"--pretrained-config {pretrained_config}: size {size} is not {model_name}'s image size {facts['size']}"
            )
    if checkpoint is not None and tag_config is None:
        quick_gelu = bool(open_clip.get_model_config(model_name).get("quick_gelu", False))
        warning = checkpoint_preprocessing_warning(model_name, facts, quick_gelu)
        if warning:
            log(f"cookstate: {warning}")
    preprocessor = Preprocessor(facts)
    model_id = _weights_fingerprint(model)
    text_facts = _text_tower_facts(model, tokenizer) if text_encoder else None
    text_note = None
    if text_encoder and text_facts is None:
        text_note = (
            f"no text tower on the robot: {model_name} tokenizes with {tokenizer_name(open_clip, model_name)}, "
            "which the torch-free runtime does not have, so the prompt embeddings were computed at export; "
            "new prompts need the exporter (cookstate export --prompts FILE)"
        )
        log(f"cookstate: note: {text_note}")

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        image_tower, text_tower = _towers(model)
        inference_model, fused = reparameterized(model)
        export_tower = _towers(inference_model)[0] if fused else image_tower
        # your own photographs (--check-image), then synthetic ones, through the runtime's preprocessing
        frames = [read_image(path) for path in check_images] + synthetic_check_images()
        regions = [Region(f"r{i}", 0, 0, frame.shape[1], frame.shape[0]) for i, frame in enumerate(frames)]
        inputs = np.concatenate([preprocessor(frame, [region]).copy() for frame, region in zip(frames, regions)])

        family = tower_family(model)
        if fused:
            log(f"re-parameterised {fused} blocks of the {model_name} image tower ({family}) for inference")
        log(f"exporting the {model_name} image tower to ONNX (opset {OPSET}) ...")
        _export_tower(export_tower, inputs[:2], work / IMAGE_FP32, "image", f"the {model_name} image tower ({family})")
        # against the torch model as trained (not re-parameterised): the fusion is checked, not trusted
        image_diff = _check_parity("image encoder", work / IMAGE_FP32, image_tower, inputs)
        log(f"  ONNX vs torch image embeddings: max abs diff {image_diff:.2e}")
        image_encoders = {
            "fp32": {
                "file": IMAGE_FP32,
                "input": "image",
                "family": family,
                "reparameterized_blocks": fused,  # parity below is against the un-re-parameterised model
                "max_abs_diff_vs_torch": image_diff,
                "checked_on": [Path(p).name for p in check_images] + [f"{len(frames) - len(check_images)} synthetic"],
            }
        }

        if quantize == "int8":
            squares = square_check_images(frames, facts["size"][0])
            image_encoders["int8"] = _int8_encoder(work, squares, preprocessor, model_name, family, log)

        sentences = [
            getattr(pair, role) for styles in prompt_sets.values() for pair in styles.values() for role in ROLES
        ]
        tokens = tokenizer(sentences).numpy().astype(np.int64)
        with torch.no_grad():
            text_embeddings = text_tower(torch.from_numpy(tokens)).numpy().astype(np.float32)

        if text_facts is not None:
            log("exporting the text tower to ONNX ...")
            _export_tower(text_tower, tokens[:2], work / TEXT_FP32, "tokens", f"the {model_name} text tower")
            text_facts["max_abs_diff_vs_torch"] = _check_parity("text encoder", work / TEXT_FP32, text_tower, tokens)
            log(f"  ONNX vs torch text embeddings: max abs diff {text_facts['max_abs_diff_vs_torch']:.2e}")
            if quantize == "int8":
                checked = list(dict.fromkeys(sentences))[:TEXT_CHECK_FROM_PROMPTS] + list(TEXT_CHECK_SENTENCES)
                check_tokens = tokenizer(checked).numpy().astype(np.int64)
                text_facts["int8"] = _text_int8_encoder(work, check_tokens, log)

        (work / "prompts").mkdir()
        manifest_sets = {}
        row = 0
        for change, styles in prompt_sets.items():
            rows = manifest_rows(styles)
            name = f"prompts/{change}.npy"
            np.save(work / name, text_embeddings[row : row + len(rows)])
            row += len(rows)
            manifest_sets[change] = {"file": name, "model_id": model_id, "rows": rows}

        import onnx
        import onnxruntime

        from cookstate.runtime import __version__

        manifest = {
            "format": FORMAT,
            "model": model_name,
            "model_config": {
                **open_clip.get_model_config(model_name),
                **({"quick_gelu": True} if "quick_gelu" in weights else {}),
            },
            "weights": weights,
            "semantic": semantic,
            "model_id": model_id,
            "embed_dim": int(text_embeddings.shape[1]),
            "logit_scale": float(model.logit_scale.exp().item()),
            # SigLIP's sigmoid bias: a fact only, it cancels in the two-way softmax the runtime scores with
            **(
                {"logit_bias": float(model.logit_bias.item())} if getattr(model, "logit_bias", None) is not None else {}
            ),
            "preprocess": facts,
            "image_encoder": image_encoders,
            "text_encoder": text_facts,
            **({"text_note": text_note} if text_note else {}),
            "prompt_sets": manifest_sets,
            "opset": OPSET,
            "tools": {
                "torch": torch.__version__,
                "open_clip": open_clip.__version__,
                "onnx": onnx.__version__,
                "onnxruntime": onnxruntime.__version__,
                "cookstate": __version__,
                "python": sys.version.split()[0],
            },
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        if not semantic:
            manifest["warning"] = RANDOM_WEIGHTS_WARNING
        manifest["files"] = {
            path.relative_to(work).as_posix(): sha256_file(path) for path in sorted(work.rglob("*")) if path.is_file()
        }
        write_manifest(work, manifest)
        work.chmod(0o755)  # mkdtemp makes the folder private
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(work, out_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    log(f"wrote {out_dir}")
    return out_dir
