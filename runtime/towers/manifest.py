"""manifest.json of an exported model folder: what the runtime needs to reproduce open_clip exactly.

The exporter writes it, `cookstate embed` extends it, the runtime verifies every file against it.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath
from typing import Any

from ..base.errors import CookstateError
from ..base.files import (
    check_bool,
    check_dict,
    check_int,
    check_list,
    check_number,
    check_str,
    check_text,
    read_json,
    sha256_file,
    write_json,
)
from .prompts import NAME_PATTERN, ROLES

MANIFEST = "manifest.json"
FORMAT = "cookstate-model/1"
# open_clip's preprocessing modes the runtime reproduces (preprocess.py), as the manifest names them
RESIZE_MODES = ("shortest", "longest", "squash")
INTERPOLATIONS = ("bicubic", "bilinear")
RANDOM_WEIGHTS_WARNING = (
    "random weights: this model has no trained weights, so its scores prove the machinery and the "
    "speed, not recognition; do not read them as a semantic result"
)


def write_manifest(folder: str | Path, manifest: dict[str, Any]) -> None:
    write_json(Path(folder) / MANIFEST, manifest)


def read_manifest(folder: str | Path) -> dict[str, Any]:
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise CookstateError(f"model folder {folder} does not exist (make one with `cookstate export`)")
    manifest = read_json(path, "manifest", missing=f"is missing: {folder} is not a cookstate model folder")
    if not isinstance(manifest, dict):
        raise CookstateError(f"{path} is not a JSON object")
    if manifest.get("format") != FORMAT:
        raise CookstateError(f"{path}: format {manifest.get('format')!r} is not {FORMAT!r}")
    check_manifest(path, manifest)
    return manifest


def check_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Every key the runtime reads, checked once here, so that its readers may index the manifest safely.

    Other keys (tools, weights, created, parity figures) are facts for people and are not read.
    """

    def key(where: str) -> str:
        return f"{path}: {where!r}"

    def read(table: dict, where: str, check, **limits) -> Any:
        """table[last part of `where`], present and passing `check`; `where` is the key's dotted path."""
        name = where.rsplit(".", 1)[-1]
        if name not in table:
            raise CookstateError(f"{key(where)} is missing")
        return check(table[name], key(where), **limits)

    def file_name(value: Any, what: str) -> str:
        name = check_str(value, what)
        if PurePosixPath(name).is_absolute() or ".." in PurePosixPath(name).parts or "\\" in name:
            raise CookstateError(f"{what} must be a path inside the model folder, got {name!r}")
        return name

    def one_of(known: tuple[str, ...]):
        def check(value: Any, what: str) -> str:
            if value not in known:
                raise CookstateError(f"{what} must be one of {', '.join(known)}, got {value!r}")
            return value

        return check

    def square_size(value: Any, what: str) -> int:
        if isinstance(value, list):  # the exporter writes [size, size]
            if len(value) != 2 or value[0] != value[1]:
                raise CookstateError(f"{what} must be one size or a square [size, size], got {value!r}")
            value = value[0]
        return check_int(value, what, minimum=1)

    read(manifest, "model", check_str)
    read(manifest, "model_id", check_str)
    read(manifest, "semantic", check_bool)
    read(manifest, "embed_dim", check_int, minimum=1)
    read(manifest, "logit_scale", check_number, positive=True)

    preprocess = read(manifest, "preprocess", check_dict)
    read(preprocess, "preprocess.size", square_size)
    read(preprocess, "preprocess.resize_mode", one_of(RESIZE_MODES))
    read(preprocess, "preprocess.interpolation", one_of(INTERPOLATIONS))
    for name in ("mean", "std"):
        for value in read(preprocess, f"preprocess.{name}", check_list, length=3):
            check_number(value, key(f"preprocess.{name}"), positive=name == "std")
    if "fill_color" in preprocess:  # absent in folders exported before 'longest' was supported: 0
        fill = read(preprocess, "preprocess.fill_color", check_int, minimum=0)
        if fill > 255:
            raise CookstateError(f"{key('preprocess.fill_color')} must be a grey level 0-255, got {fill!r}")

    encoders = read(manifest, "image_encoder", check_dict)
    if not encoders:
        raise CookstateError(f"{key('image_encoder')} names no encoder")
    for precision in encoders:
        entry = read(encoders, f"image_encoder.{precision}", check_dict)
        read(entry, f"image_encoder.{precision}.file", file_name)
        if "check" in entry:  # an int8 graph's check images and their fp32 embeddings (imageencoder.py)
            check = read(entry, f"image_encoder.{precision}.check", check_dict)
            for name in ("images", "fp32_embeddings"):
                read(check, f"image_encoder.{precision}.check.{name}", file_name)

    if "text_note" in manifest:  # why there is no text tower (SigLIP: a tokenizer the runtime lacks); embed shows it
        read(manifest, "text_note", check_str)
    if "logit_bias" in manifest:  # SigLIP's; it cancels in the two-way softmax, so it is a fact only
        read(manifest, "logit_bias", check_number)
    if manifest.get("text_encoder") is not None:  # null or absent: exported with --no-text-encoder
        text = read(manifest, "text_encoder", check_dict)
        read(text, "text_encoder.file", file_name)
        read(text, "text_encoder.context_length", check_int, minimum=2)
        read(text, "text_encoder.tokenizer", check_str)
        read(text, "text_encoder.vocab_sha256", check_str)
        for name in ("sot_token_id", "eot_token_id", "pad_token_id"):
            if name in text:
                read(text, f"text_encoder.{name}", check_int, minimum=0)
        if "int8" in text:  # --quantize int8: the int8 text graph and its check sentences (text.py)
            entry = read(text, "text_encoder.int8", check_dict)
            if read(entry, "text_encoder.int8.quantized", check_bool):
                read(entry, "text_encoder.int8.file", file_name)
                check = read(entry, "text_encoder.int8.check", check_dict)
                for name in ("tokens", "fp32_embeddings"):
                    read(check, f"text_encoder.int8.check.{name}", file_name)

    for change, entry in read(manifest, "prompt_sets", check_dict).items():
        where = f"prompt_sets.{change}"
        if not NAME_PATTERN.fullmatch(change):
            raise CookstateError(f"{path}: prompt set name {change!r} must be letters, digits, '_' or '-'")
        entry = read(manifest["prompt_sets"], where, check_dict)
        read(entry, f"{where}.file", file_name)
        read(entry, f"{where}.model_id", check_str)
        roles: dict[str, list[str]] = {}
        for number, row in enumerate(read(entry, f"{where}.rows", check_list)):
            what = key(f"{where}.rows[{number}]")
            if not isinstance(row, list) or len(row) != 3 or not isinstance(row[0], str) or row[1] not in ROLES:
                raise CookstateError(f'{what} must be [style, "positive" or "negative", sentence], got {row!r}')
            style, role, sentence = row
            if not NAME_PATTERN.fullmatch(style):
                raise CookstateError(f"{what}: style {style!r} must be letters, digits, '_' or '-'")
            check_text(sentence, f"{what}: the sentence")
            roles.setdefault(style, []).append(role)
        for style, found in roles.items():
            if sorted(found) != sorted(ROLES):
                raise CookstateError(f"{key(where + '.rows')}: style {style!r} needs one positive and one negative row")

    for name, digest in read(manifest, "files", check_dict).items():
        file_name(name, key(f"files.{name}"))
        check_str(digest, key(f"files.{name}"))


def verify_files(folder: str | Path, manifest: dict[str, Any], names: list[str] | None = None) -> None:
    """Refuse any file whose sha256 differs from the manifest (tampered, truncated or swapped)."""
    folder = Path(folder)
    files = manifest["files"]
    for name in names if names is not None else list(files):
        if name not in files:
            raise CookstateError(f"{folder / MANIFEST} lists no sha256 for {name}")
        path = folder / name
        if not path.is_file():
            raise CookstateError(f"{path} is missing from the model folder")
        actual = sha256_file(path)
        if actual != files[name]:
            raise CookstateError(
                f"{path} does not match its sha256 in the manifest (expected {files[name][:12]}…, "
                f"found {actual[:12]}…): the file was changed after export; export the model again"
            )
