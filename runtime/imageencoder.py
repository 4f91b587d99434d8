"""Which image encoder runs, and why: fp32, or int8 once it is checked on the CPU that runs it.

An int8 graph that matches fp32 on the dev machine can be far off on the robot: without VNNI or AMX,
onnxruntime's int8 products are summed in pairs in 16 bits, which saturate (cpu.py). So the exporter keeps
check images and their fp32 embeddings in the model folder (`int8_check/`, this module owns that format), and
opening an int8 encoder encodes them with it here, one image a run as a frame's crops are encoded. Below
MIN_INT8_COSINE to fp32 it says so once on stderr and runs the fp32 graph, or refuses where asked to. The
verdict is cached per int8 file, check files, CPU kind and onnxruntime version in the user's cache folder
(usercache.py), so a later start costs nothing.
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from .cpu import this_cpu
from .errors import CookstateError
from .files import atomic_write_bytes
from .manifest import verify_files
from .preprocess import Preprocessor, full_region
from .session import EncoderSession
from .usercache import cache_dir

MIN_INT8_COSINE = 0.999  # the exporter's gate and the runtime's: below it int8 is not the model it claims to be
CHECK_FOLDER = "int8_check"
CHECK_IMAGES = f"{CHECK_FOLDER}/images.npy"  # uint8 (N, size, size, 3) BGR: small, and preprocessed exactly here
CHECK_EMBEDDINGS = f"{CHECK_FOLDER}/fp32_embeddings.npy"  # float32 (N, embed_dim): the fp32 graph's, at export
VERDICT_FORMAT = 1
_said: set[str] = set()  # warnings already given in this process (one per folder and verdict)


def check_files(entry: dict) -> list[str]:
    """The check files an int8 entry of the manifest names (none for an fp32 graph or an older export)."""
    check = entry.get("check")
    return [check["images"], check["fp32_embeddings"]] if isinstance(check, dict) else []


def load_check(folder: Path, entry: dict, preprocess: Preprocessor, embed_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(preprocessed check images (N, 3, S, S), their fp32 embeddings (N, D)), each file checked for shape and
    type; an error names the file."""
    images_name, embeddings_name = check_files(entry)
    images = _load_array(folder / images_name)
    embeddings = _load_array(folder / embeddings_name)
    size = preprocess.size
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[1:] != (size, size, 3) or not len(images):
        raise CookstateError(
            f"{folder / images_name} must hold uint8 images of shape (N, {size}, {size}, 3), got "
            f"{images.dtype} {images.shape}"
        )
    if embeddings.dtype != np.float32 or embeddings.shape != (len(images), embed_dim):
        raise CookstateError(
            f"{folder / embeddings_name} must hold float32 embeddings of shape ({len(images)}, {embed_dim}), got "
            f"{embeddings.dtype} {embeddings.shape}"
        )
    if not np.all(np.isfinite(embeddings)):
        raise CookstateError(f"{folder / embeddings_name} holds values that are not finite")
    return preprocess_check_images(images, preprocess), embeddings


def _load_array(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise CookstateError(f"cannot read {path}: {exc}") from None


def preprocess_check_images(images: np.ndarray, preprocess: Preprocessor) -> np.ndarray:
    """The check images as the encoder takes them, through the runtime's own preprocessing."""
    region = full_region(images.shape[2], images.shape[1])
    return np.concatenate([preprocess(np.ascontiguousarray(image), [region]).copy() for image in images])


def encode_one_by_one(session: ort.InferenceSession, inputs: np.ndarray) -> np.ndarray:
    """Each input encoded in a run of its own, as a frame's crop is: the exporter's fp32 embeddings of the check
    images and the runtime's int8 check are made the same way."""
    name = session.get_inputs()[0].name
    return np.concatenate([session.run(None, {name: inputs[i : i + 1]})[0] for i in range(len(inputs))])


def cosines_to(session: ort.InferenceSession, inputs: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """Each input's embedding by `session` against its expected one, one input a run (dynamic int8 takes one
    activation scale a run, so a batch of check images would judge another encoding than a frame's). A
    non-finite embedding counts as -1."""
    got = encode_one_by_one(session, inputs)
    with np.errstate(all="ignore"):
        cosine = np.sum(got * expected, axis=1) / (np.linalg.norm(got, axis=1) * np.linalg.norm(expected, axis=1))
    return np.where(np.isfinite(cosine), cosine, -1.0)


@dataclass(frozen=True)
class EncoderChoice:
    """The image encoder that runs: its precision and file, what was asked for, and why."""

    precision: str  # what runs: "fp32" or "int8"
    requested: str
    file: str
    reason: str
    min_cosine_vs_fp32: float | None = None  # on this CPU, where an int8 graph was checked
    checked: str | None = None  # "here" (this start) or "cached" (an earlier start on this CPU kind)

    def record(self) -> dict[str, Any]:
        """As run.json, the node's ~stats and the benchmarks hold it."""
        return {
            "precision": self.precision,
            "requested": self.requested,
            "file": self.file,
            "reason": self.reason,
            "min_cosine_vs_fp32": self.min_cosine_vs_fp32,
            "checked": self.checked,
            "cpu": this_cpu().describe(),
        }


@dataclass(frozen=True)
class _Verdict:
    min_cosine: float
    images: int


def _verdict_path(manifest: dict, entry: dict) -> Path:
    key = json.dumps(
        [
            VERDICT_FORMAT,
            manifest["files"].get(entry["file"]),
            [manifest["files"].get(name) for name in check_files(entry)],
            this_cpu().fingerprint(),
            ort.__version__,
        ]
    )
    return cache_dir() / "int8-verdicts" / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.json"


def _cached_verdict(path: Path) -> _Verdict | None:
    """An earlier start's verdict, or None where there is none or it cannot be read (then it is measured)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        verdict = _Verdict(float(data["min_cosine"]), int(data["images"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return verdict if np.isfinite(verdict.min_cosine) and verdict.images >= 1 else None


def _store_verdict(path: Path, verdict: _Verdict) -> None:
    """Best effort: an unwritable cache folder (a read-only home) only means the check runs at each start."""
    data = {"min_cosine": verdict.min_cosine, "images": verdict.images, "cpu": this_cpu().describe()}
    try:
        atomic_write_bytes(path, json.dumps(data).encode())
    except OSError:
        pass


def _say_once(key: str, line: str) -> None:
    if key not in _said:
        _said.add(key)
        print(line, file=sys.stderr, flush=True)


def open_image_encoder(
    folder: Path,
    manifest: dict,
    precision: str,
    threads: int | str,
    probe: np.ndarray,
    preprocess: Preprocessor,
    require_int8: bool = False,
) -> tuple[EncoderSession, EncoderChoice]:
    """The encoder session `precision` asks for, and what it is: an int8 graph is checked on this CPU first
    (or its cached verdict read) and replaced by the fp32 graph, with one warning, where it is not accurate
    here; `require_int8` makes that, and an int8 entry that is the fp32 graph by design, a refusal."""
    encoders = manifest["image_encoder"]
    fp32_file = encoders["fp32"]["file"] if "fp32" in encoders else None

    def fp32(reason: str, cosine: float | None = None, checked: str | None = None):
        if fp32_file is None:
            raise CookstateError(f"{folder} has no fp32 image encoder to run instead: {reason}")
        verify_files(folder, manifest, [fp32_file])
        choice = EncoderChoice("fp32", precision, fp32_file, reason, cosine, checked)
        return EncoderSession(folder / fp32_file, threads, probe), choice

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
        _say_once(
            f"{folder}:unchecked",
            f"cookstate: note: the int8 encoder of {folder} cannot be checked on this CPU ({this_cpu().describe()}): "
            "it was exported before cookstate kept check images; export it again to have it checked",
        )
        unchecked = EncoderChoice("int8", precision, entry["file"], "int8, not checked on this CPU (old export)")
        return EncoderSession(folder / entry["file"], threads, probe), unchecked

    path = _verdict_path(manifest, entry)
    verdict, checked = _cached_verdict(path), "cached"
    session: EncoderSession | None = None
    if verdict is None:
        inputs, expected = load_check(folder, entry, preprocess, int(manifest["embed_dim"]))
        session = EncoderSession(folder / entry["file"], threads, probe)
        verdict = _Verdict(float(np.min(cosines_to(session.session, inputs, expected))), len(inputs))
        checked = "here"
        _store_verdict(path, verdict)
    on_what = f"{verdict.images} check images on this CPU ({this_cpu().describe()})"
    if verdict.min_cosine >= MIN_INT8_COSINE:
        if session is None:
            session = EncoderSession(folder / entry["file"], threads, probe)
        reason = f"int8: cosine {verdict.min_cosine:.5f} to fp32 on {on_what}"
        return session, EncoderChoice("int8", precision, entry["file"], reason, verdict.min_cosine, checked)
    del session
    problem = (
        f"the int8 image encoder of {folder} reaches cosine {verdict.min_cosine:.5f} < {MIN_INT8_COSINE} to fp32 "
        f"on {on_what}; "
        + (
            "this CPU has int8 dot products, so the graph itself is off"
            if this_cpu().has_int8_dot_product
            else this_cpu().int8_note()
        )
    )
    if require_int8:
        raise CookstateError(f"{problem}. --require-int8 refuses to run it; without it the fp32 graph runs")
    _say_once(
        f"{path}",
        f"cookstate: WARNING: {problem}. Running the fp32 graph instead (2-4x the CPU per frame); "
        "--require-int8 refuses instead",
    )
    reason = f"int8 below the gate on this CPU: cosine {verdict.min_cosine:.5f} < {MIN_INT8_COSINE}"
    return fp32(reason, verdict.min_cosine, checked)
