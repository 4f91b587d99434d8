"""`cookstate embed`: add prompt sets to a model folder on the robot, with the ONNX text tower."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np

from .. import __version__
from ..base.files import atomic_write_bytes, sha256_file
from ..base.folderlock import hold_folder
from .manifest import read_manifest, verify_files, write_manifest
from .prompts import ROLES, load_prompt_file, manifest_rows
from .sentencecache import SentenceCache, TowerUse
from .texttower import embed_through_cache
from .tokenizer import library_versions


def _merged_set(
    folder: Path, entry: dict | None, styles: dict, vectors: dict[str, np.ndarray]
) -> tuple[list[list[str]], np.ndarray]:
    """The rows and embeddings of a set after embedding `styles` into it: the styles the file defines are
    embedded (replacing theirs, where they were); the set's other styles stay, with the embeddings they
    have (a file that defines vaporization.b only must not drop vaporization.a, c and d)."""
    new_rows = manifest_rows(styles)
    rows = {(style, role): (text, vectors[text]) for style, role, text in new_rows}
    order = [style for style, _, _ in new_rows]
    if entry is not None:
        old = np.load(folder / entry["file"], allow_pickle=False)  # verified against the manifest above
        for (style, role, text), vector in zip(entry["rows"], old.astype(np.float32)):
            rows.setdefault((style, role), (text, vector))
        order = [style for style, _, _ in entry["rows"]] + order  # the old order; new styles after
    merged = [[style, role, rows[(style, role)][0]] for style in dict.fromkeys(order) for role in ROLES]
    return merged, np.stack([rows[(style, role)][1] for style, role, _ in merged]).astype(np.float32)


def embed_prompt_file(folder: str | Path, prompts_file: str | Path, threads: int | str = 2) -> list[str]:
    """Writes a new prompts/CHANGE.<hash>.npy per set, then replaces the manifest atomically, then
    removes the files it superseded: a crash at any point leaves a manifest naming only complete files.
    """
    folder = Path(folder)
    read_manifest(folder)  # a folder that is no model folder is refused before a lock file is left in it
    with hold_folder(folder, "the model folder", mkdir=False):  # two embeds at once lost each other's files
        return _embed_prompt_file(folder, prompts_file, threads)


def _embed_prompt_file(folder: Path, prompts_file: str | Path, threads: int | str) -> list[str]:
    manifest = read_manifest(folder)  # read again under the lock: another embed may have changed it
    verify_files(folder, manifest)
    sets = load_prompt_file(prompts_file)
    # every sentence of the file through the sentence cache: one tower load for those not in it
    texts = [text for styles in sets.values() for _, _, text in manifest_rows(styles)]
    vectors: dict[str, np.ndarray] = {}
    embed_through_cache(
        folder, manifest, lambda: threads, texts, SentenceCache(dim=int(manifest["embed_dim"])), vectors, TowerUse()
    )
    (folder / "prompts").mkdir(exist_ok=True)
    written, superseded = [], []
    for change, styles in sets.items():
        rows, embeddings = _merged_set(folder, manifest["prompt_sets"].get(change), styles, vectors)
        buffer = io.BytesIO()
        np.save(buffer, embeddings)
        data = buffer.getvalue()
        name = f"prompts/{change}.{hashlib.sha256(data).hexdigest()[:12]}.npy"
        atomic_write_bytes(folder / name, data)
        old = manifest["prompt_sets"].get(change, {}).get("file")
        if old is not None and old != name:
            superseded.append(old)
            manifest["files"].pop(old, None)
        manifest["prompt_sets"][change] = {
            "file": name,
            "model_id": manifest["model_id"],
            "rows": rows,
            "embedded_by": "cookstate embed (ONNX text tower)",
            # the ids depend on these libraries' versions, so an embedding can be traced to what tokenised it
            "tokenizer": {"cookstate": __version__, **library_versions()},
        }
        manifest["files"][name] = sha256_file(folder / name)
        written.append(change)
    write_manifest(folder, manifest)
    for old in superseded:
        (folder / old).unlink(missing_ok=True)
    return written
