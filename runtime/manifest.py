"""manifest.json of an exported model folder: what the runtime needs to reproduce open_clip exactly.

The exporter writes it, `cookstate embed` extends it, the runtime verifies every file against it.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from .errors import CookstateError

MANIFEST = "manifest.json"
FORMAT = "cookstate-model/1"
RANDOM_WEIGHTS_WARNING = (
    "random weights: this model was exported without pretrained weights, so its scores prove the "
    "machinery and the speed, not recognition; do not read them as a semantic result"
)


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write via a temporary file in the same folder and rename, so a crash never leaves half a file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes files private; model folders are shared with other users
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_manifest(folder: str | Path, manifest: dict[str, Any]) -> None:
    atomic_write_bytes(Path(folder) / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode("utf-8"))


def read_manifest(folder: str | Path) -> dict[str, Any]:
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise CookstateError(f"model folder {folder} does not exist (make one with `cookstate export`)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CookstateError(f"{path} is missing: {folder} is not a cookstate model folder") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CookstateError(f"{path} is not valid JSON: {exc}") from None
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
