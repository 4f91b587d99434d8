"""What an export writes beside the ONNX graphs: one .npy of text embeddings per prompt set, and manifest.json,
which names every file with its sha256 and says everything the torch-free runtime needs."""

from __future__ import annotations

import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from cookstate.runtime.base.files import sha256_file
from cookstate.runtime.towers.manifest import FORMAT, RANDOM_WEIGHTS_WARNING, write_manifest
from cookstate.runtime.towers.prompts import manifest_rows

from .onnxexport import OPSET
from .openclipmodel import ModelToExport, import_torch


def write_prompt_sets(work: Path, prompt_sets: dict, text_embeddings: np.ndarray, model_id: str) -> dict:
    """work/prompts/CHANGE.npy for each prompt set, its rows of `text_embeddings` (which hold every set's rows in
    the prompt file's order); returns the manifest's "prompt_sets"."""
    (work / "prompts").mkdir()
    manifest_sets = {}
    row = 0
    for change, styles in prompt_sets.items():
        rows = manifest_rows(styles)
        name = f"prompts/{change}.npy"
        np.save(work / name, text_embeddings[row : row + len(rows)])
        row += len(rows)
        manifest_sets[change] = {"file": name, "model_id": model_id, "rows": rows}
    return manifest_sets


def write_model_manifest(
    work: Path,
    exported: ModelToExport,
    embed_dim: int,
    image_encoders: dict,
    text_facts: dict | None,
    text_note: str | None,
    prompt_sets: dict,
) -> None:
    """work/manifest.json, with the sha256 of every file work holds (so it is written last)."""
    import onnx
    import onnxruntime

    from cookstate.runtime import __version__

    torch, open_clip = import_torch()
    model, weights = exported.model, exported.weights
    manifest = {
        "format": FORMAT,
        "model": exported.name,
        "model_config": {
            **open_clip.get_model_config(exported.name),
            **({"quick_gelu": True} if "quick_gelu" in weights else {}),
        },
        "weights": weights,
        "semantic": exported.semantic,
        "model_id": exported.model_id,
        "embed_dim": embed_dim,
        "logit_scale": float(model.logit_scale.exp().item()),
        # SigLIP's sigmoid bias: a fact only, it cancels in the two-way softmax the runtime scores with
        **({"logit_bias": float(model.logit_bias.item())} if getattr(model, "logit_bias", None) is not None else {}),
        "preprocess": exported.preprocess,
        "image_encoder": image_encoders,
        "text_encoder": text_facts,
        **({"text_note": text_note} if text_note else {}),
        "prompt_sets": prompt_sets,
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
    if not exported.semantic:
        manifest["warning"] = RANDOM_WEIGHTS_WARNING
    manifest["files"] = {
        path.relative_to(work).as_posix(): sha256_file(path) for path in sorted(work.rglob("*")) if path.is_file()
    }
    write_manifest(work, manifest)
