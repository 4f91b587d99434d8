"""The open_clip model an export starts from (dev machine, needs torch + open_clip): its architecture, its
weights (a pretrained tag, a checkpoint file or seeded random ones) and the preprocessing they were trained with,
its tokenizer, its family, and its inference form (re-parameterised blocks fused)."""

from __future__ import annotations

import difflib
import hashlib
import os
import socket
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import sha256_file
from cookstate.runtime.towers.manifest import RANDOM_WEIGHTS_WARNING


def import_torch():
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
    _, open_clip = import_torch()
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

    _, open_clip = import_torch()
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
    _, open_clip = import_torch()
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
    _, open_clip = import_torch()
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
    torch, open_clip = import_torch()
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


def weights_fingerprint(model) -> str:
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


def tokenizer_name(open_clip, model_name: str) -> str:
    """How open_clip tokenizes this model's text, in words."""
    text_cfg = (open_clip.get_model_config(model_name) or {}).get("text_cfg") or {}
    if text_cfg.get("hf_tokenizer_name"):
        return f"the Hugging Face tokenizer {text_cfg['hf_tokenizer_name']!r}"
    return "another tokenizer than CLIP's BPE"


def load_tokenizer(model_name: str):
    """open_clip's tokenizer for the model, or one clear error where it cannot be had here (SigLIP's
    SentencePiece tokenizer comes from the Hugging Face hub and needs transformers)."""
    _, open_clip = import_torch()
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


@dataclass
class ModelToExport:
    """The open_clip model an export writes, with what the manifest says of it."""

    name: str  # the architecture (a --model-config file's name)
    model: Any  # the open_clip model as open_clip builds it, in eval mode
    weights: dict  # where the weights came from (the manifest's "weights")
    semantic: bool  # False for random or untrained weights: scores prove the machinery only
    preprocess: dict  # the manifest's "preprocess" (preprocess_facts)
    tokenizer: Any  # called as open_clip's are: tokenizer(sentences) -> token ids
    model_id: str  # weights_fingerprint: ties the text embeddings to this image encoder


def model_to_export(
    model_name: str,
    pretrained: str | None,
    checkpoint: str | Path | None,
    pretrained_config: str | Path | None,
    model_config: str | Path | None,
    tokenizer,
    seed: int | None,
    log,
) -> ModelToExport:
    """export_model's model: its architecture registered and checked, its tokenizer (before the model is built, so
    a tokenizer that cannot be had fails at once), its weights judged (a warning for random or untrained ones), and
    its preprocessing checked against the tag's (--pretrained-config) or warned about (a --checkpoint without it)."""
    _, open_clip = import_torch()
    if model_config is not None:
        model_name = register_model_config(model_config)
    check_model_name(model_name)
    tag_config = read_pretrained_config(model_name, pretrained_config) if pretrained_config is not None else None
    if tokenizer is None:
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
    return ModelToExport(model_name, model, weights, semantic, facts, tokenizer, weights_fingerprint(model))
