"""Offline exporter (dev machine, needs torch + open_clip + onnx): open_clip model -> model folder.

The folder holds the image tower as ONNX (fp32, optionally int8), the text tower as ONNX, one .npy of
L2-normalised text embeddings per prompt set, and manifest.json with everything the torch-free
runtime needs to reproduce open_clip's preprocessing and scores exactly.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.towers.preprocess import Preprocessor
from cookstate.runtime.towers.prompts import ROLES, default_prompt_file, load_prompt_file

from .modelfolder import write_model_manifest, write_prompt_sets
from .onnxexport import export_image_tower, export_text_tower, normalized_towers, text_tower_facts
from .openclipmodel import ModelToExport, import_torch, model_to_export, tokenizer_name
from .quantize import int8_image_encoder, int8_text_encoder, square_check_images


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
    import_torch()
    out_dir = Path(out_dir)
    if quantize not in (None, "int8"):
        raise CookstateError(f"--quantize {quantize!r}: only int8 is supported")
    if out_dir.exists() and not out_dir.is_dir():
        raise CookstateError(f"--out {out_dir} is a file, not a folder")
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise CookstateError(f"--out {out_dir} exists and is not empty; pass --overwrite to replace it")
    prompt_sets = load_prompt_file(prompts_file or default_prompt_file())
    exported = model_to_export(
        model_name, pretrained, checkpoint, pretrained_config, model_config, tokenizer, seed, log
    )
    preprocessor = Preprocessor(exported.preprocess)
    text_facts, text_note = _text_tower_plan(exported, text_encoder, log)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        image_tower, text_tower = normalized_towers(exported.model)
        fp32, frames, family = export_image_tower(
            work, exported.model, exported.name, image_tower, preprocessor, check_images, log
        )
        image_encoders = {"fp32": fp32}
        if quantize == "int8":
            squares = square_check_images(frames, exported.preprocess["size"][0])
            image_encoders["int8"] = int8_image_encoder(work, squares, preprocessor, exported.name, family, log)
        text_embeddings = _text_side(work, exported, text_tower, prompt_sets, text_facts, quantize, log)
        manifest_sets = write_prompt_sets(work, prompt_sets, text_embeddings, exported.model_id)
        embed_dim = int(text_embeddings.shape[1])
        write_model_manifest(work, exported, embed_dim, image_encoders, text_facts, text_note, manifest_sets)
        work.chmod(0o755)  # mkdtemp makes the folder private
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(work, out_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    log(f"wrote {out_dir}")
    return out_dir


def _text_tower_plan(exported: ModelToExport, text_encoder: bool, log) -> tuple[dict | None, str | None]:
    """(the text encoder's manifest entry, or None where none is exported; the note saying why the robot has no
    text tower, where the model's tokenizer is not one the torch-free runtime has)."""
    text_facts = text_tower_facts(exported.model, exported.tokenizer) if text_encoder else None
    text_note = None
    if text_encoder and text_facts is None:
        _, open_clip = import_torch()
        text_note = (
            f"no text tower on the robot: {exported.name} tokenizes with {tokenizer_name(open_clip, exported.name)}, "
            "which the torch-free runtime does not have, so the prompt embeddings were computed at export; "
            "new prompts need the exporter (cookstate export --prompts FILE)"
        )
        log(f"cookstate: note: {text_note}")
    return text_facts, text_note


def _text_side(
    work: Path, exported: ModelToExport, text_tower, prompt_sets: dict, text_facts: dict | None, quantize, log
) -> np.ndarray:
    """Every prompt sentence's embedding, by torch (rows in the prompt file's order); the text tower as ONNX
    (and int8) where `text_facts` says the runtime can tokenize for it."""
    torch, _ = import_torch()
    sentences = [getattr(pair, role) for styles in prompt_sets.values() for pair in styles.values() for role in ROLES]
    tokens = exported.tokenizer(sentences).numpy().astype(np.int64)
    with torch.no_grad():
        text_embeddings = text_tower(torch.from_numpy(tokens)).numpy().astype(np.float32)
    if text_facts is not None:
        export_text_tower(work, text_tower, tokens, exported.name, text_facts, log)
        if quantize == "int8":
            text_facts["int8"] = int8_text_encoder(work, exported.tokenizer, sentences, log)
    return text_embeddings
