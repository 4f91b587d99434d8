"""manifest.json of an exported model folder: what the runtime needs to reproduce open_clip exactly.

The exporter writes it, `cookstate embed` extends it, the runtime verifies every file against it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .errors import CookstateError
from .files import read_json, sha256_file, write_json

MANIFEST = "manifest.json"
FORMAT = "cookstate-model/1"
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
    if manifest.get("format") != FORMAT:
        raise CookstateError(f"{path}: format {manifest.get('format')!r} is not {FORMAT!r}")
    return manifest


def verify_files(folder: str | Path, manifest: dict[str, Any], names: list[str] | None = None) -> None:
    """Refuse any file whose sha256 differs from the manifest (tampered, truncated or swapped)."""
    folder = Path(folder)
    files = manifest.get("files", {})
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
