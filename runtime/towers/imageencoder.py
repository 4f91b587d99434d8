"""Which image encoder runs, and why: fp32, or int8 once it is checked on the CPU that runs it (int8check.py).

The exporter keeps check images and their fp32 embeddings in the model folder (`int8_check/`; this module owns
that format), and opening an int8 encoder encodes them with it here, one image a run as a frame's crops are
encoded. Below MIN_INT8_COSINE to fp32 it says so once on stderr and runs the fp32 graph, or refuses where asked
to; the verdict is cached per CPU kind (int8check.py), so a later start costs nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..base.errors import CookstateError
from .cpu import this_cpu
from .int8check import (
    CHECK_FOLDER,
    MIN_INT8_COSINE,
    EncoderChoice,
    below_gate,
    check_fp32_embeddings,
    cosines_to,
    int8_verdict,
    load_array,
    say_once,
)
from .int8check import check_files as _check_files
from .manifest import verify_files
from .ortsession import EncoderSession, make_session
from .preprocess import Preprocessor, full_region

CHECK_IMAGES = f"{CHECK_FOLDER}/images.npy"  # uint8 (N, size, size, 3) BGR: small, and preprocessed exactly here
CHECK_EMBEDDINGS = f"{CHECK_FOLDER}/fp32_embeddings.npy"  # float32 (N, embed_dim): the fp32 graph's, at export


def check_files(entry: dict) -> list[str]:
    """The check files an int8 entry of the manifest names (none for an fp32 graph or an older export)."""
    return _check_files(entry, ("images", "fp32_embeddings"))


def load_check(folder: Path, entry: dict, preprocess: Preprocessor, embed_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(preprocessed check images (N, 3, S, S), their fp32 embeddings (N, D)), each file checked for shape and
    type; an error names the file."""
    images_name, embeddings_name = check_files(entry)
    images = load_array(folder / images_name)
    embeddings = load_array(folder / embeddings_name)
    size = preprocess.size
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[1:] != (size, size, 3) or not len(images):
        raise CookstateError(
            f"{folder / images_name} must hold uint8 images of shape (N, {size}, {size}, 3), got "
            f"{images.dtype} {images.shape}"
        )
    check_fp32_embeddings(folder / embeddings_name, embeddings, len(images), embed_dim)
    return preprocess_check_images(images, preprocess), embeddings


def preprocess_check_images(images: np.ndarray, preprocess: Preprocessor) -> np.ndarray:
    """The check images as the encoder takes them, through the runtime's own preprocessing."""
    region = full_region(images.shape[2], images.shape[1])
    return np.concatenate([preprocess(np.ascontiguousarray(image), [region]).copy() for image in images])


def open_image_encoder(
    folder: Path,
    manifest: dict,
    precision: str,
    threads: int | str,
    probe: np.ndarray,
    preprocess: Preprocessor,
    require_int8: bool = False,
) -> tuple[EncoderSession, EncoderChoice]:
    """The encoder session `precision` asks for, and what it is (choose_image_encoder): the session that
    checked an int8 graph on this CPU is the one kept, so a first start builds it once."""
    measured: dict[str, EncoderSession] = {}

    def open_for_check(file: str):
        measured[file] = EncoderSession(folder / file, threads, probe)
        return measured[file].session

    choice = choose_image_encoder(folder, manifest, precision, preprocess, require_int8, open_for_check)
    session = measured.pop(choice.file, None)
    measured.clear()  # an int8 graph refused here: its session goes before the fp32 one is built
    return session or EncoderSession(folder / choice.file, threads, probe), choice


def choose_image_encoder(
    folder: Path,
    manifest: dict,
    precision: str,
    preprocess: Preprocessor,
    require_int8: bool = False,
    open_for_check: Callable[[str], Any] | None = None,
) -> EncoderChoice:
    """Which image encoder runs for `precision` on this CPU, and why: an int8 graph is checked here first (or its
    cached verdict read, at no cost) and replaced by the fp32 graph, with one warning, where it is not accurate
    here; `require_int8` makes that, and an int8 entry that is the fp32 graph by design, a refusal. A check
    runs its graph in a session from `open_for_check(file)` (default: a one-off session), so a driver that
    encodes nothing itself (encode, evaluate) knows what its workers will run, as a Model does."""
    encoders = manifest["image_encoder"]
    fp32_file = encoders["fp32"]["file"] if "fp32" in encoders else None

    def fp32(reason: str, cosine: float | None = None, checked: str | None = None) -> EncoderChoice:
        if fp32_file is None:
            raise CookstateError(f"{folder} has no fp32 image encoder to run instead: {reason}")
        verify_files(folder, manifest, [fp32_file])
        return EncoderChoice("fp32", precision, fp32_file, reason, cosine, checked)

    if precision == "fp32":
        return fp32("fp32 asked for")
    entry = encoders["int8"]
    if entry["file"] == fp32_file or entry.get("quantized") is False:
        reason = f"the folder's int8 encoder is the fp32 graph: {entry.get('reason', 'int8 not worth it')}"
        if require_int8:
            raise CookstateError(f"{folder}: --require-int8, but {reason}")
        return fp32(reason)
    checks = check_files(entry)
    verify_files(folder, manifest, [entry["file"], *checks])
    if not checks:
        say_once(
            f"{folder}:unchecked",
            f"cookstate: note: the int8 encoder of {folder} cannot be checked on this CPU ({this_cpu().describe()}): "
            "it was exported before cookstate kept check images; export it again to have it checked",
        )
        return EncoderChoice("int8", precision, entry["file"], "int8, not checked on this CPU (old export)")
    opened = open_for_check or (lambda file: make_session(folder / file))

    def measure() -> np.ndarray:
        inputs, expected = load_check(folder, entry, preprocess, int(manifest["embed_dim"]))
        return cosines_to(opened(entry["file"]), inputs, expected)

    verdict = int8_verdict(manifest, entry["file"], checks, measure)
    if verdict.holds:
        on_what = f"{verdict.inputs} check images on this CPU ({this_cpu().describe()})"
        reason = f"int8: cosine {verdict.min_cosine:.5f} to fp32 on {on_what}"
        return EncoderChoice("int8", precision, entry["file"], reason, verdict.min_cosine, verdict.checked)
    problem = below_gate("image encoder", folder, verdict, "images")
    if require_int8:
        raise CookstateError(f"{problem}. --require-int8 refuses to run it; without it the fp32 graph runs")
    say_once(
        f"{folder}:{verdict.min_cosine}:image",
        f"cookstate: WARNING: {problem}. Running the fp32 graph instead (2-4x the CPU per frame); "
        "--require-int8 refuses instead",
    )
    reason = f"int8 below the gate on this CPU: cosine {verdict.min_cosine:.5f} < {MIN_INT8_COSINE}"
    return fp32(reason, verdict.min_cosine, verdict.checked)
