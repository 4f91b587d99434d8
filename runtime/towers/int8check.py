"""An int8 graph is kept only where it matches its fp32 graph on the CPU that runs it: the rule both towers follow.

An int8 graph that matches fp32 on the dev machine can be far off on the robot: without VNNI or AMX,
onnxruntime's u8 x s8 products are summed in pairs in 16 bits, which saturate (cpu.py). So the exporter keeps
check inputs and their fp32 embeddings in the model folder (`int8_check/`), and the tower that opens an int8
graph (imageencoder.py, text.py: each owns its check files' format) encodes them with it on this CPU. Below
MIN_INT8_COSINE to fp32 it says so once on stderr and runs the fp32 graph, or refuses where asked to. This
module holds what the two share: the cosine, the verdict and its cache (per int8 file, check files, CPU kind
and onnxruntime version, in the user's cache folder: usercache.py), so a later start costs nothing, and the
record of what runs.
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ..base.errors import CookstateError
from ..base.files import atomic_write_bytes
from ..base.usercache import cache_dir
from .cpu import this_cpu

if TYPE_CHECKING:
    import onnxruntime as ort  # imported where a graph runs: a text side whose sentences are cached needs none

MIN_INT8_COSINE = 0.999  # the exporter's gate and the runtime's: below it int8 is not the model it claims to be
CHECK_FOLDER = "int8_check"
VERDICT_FORMAT = 1
_said: set[str] = set()  # warnings already given in this process (one per folder and verdict)


def check_files(entry: dict, names: tuple[str, str]) -> list[str]:
    """The check files an int8 entry of the manifest names under `names` (inputs, fp32 embeddings): none for an
    fp32 graph or an export older than the check."""
    check = entry.get("check")
    return [check[name] for name in names] if isinstance(check, dict) else []


def load_array(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise CookstateError(f"cannot read {path}: {exc}") from None


def check_fp32_embeddings(path: Path, embeddings: np.ndarray, count: int, embed_dim: int) -> None:
    """The stored fp32 embeddings of `count` check inputs, as the exporter wrote them; an error names the file."""
    if embeddings.dtype != np.float32 or embeddings.shape != (count, embed_dim):
        raise CookstateError(
            f"{path} must hold float32 embeddings of shape ({count}, {embed_dim}), got "
            f"{embeddings.dtype} {embeddings.shape}"
        )
    if not np.all(np.isfinite(embeddings)):
        raise CookstateError(f"{path} holds values that are not finite")


def row_cosines(got: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """Each row's cosine to its expected row; a non-finite one counts as -1 (an int8 graph gone wrong)."""
    with np.errstate(all="ignore"):
        cosine = np.sum(got * expected, axis=1) / (np.linalg.norm(got, axis=1) * np.linalg.norm(expected, axis=1))
    return np.where(np.isfinite(cosine), cosine, -1.0)


def encode_one_by_one(session: "ort.InferenceSession", inputs: np.ndarray) -> np.ndarray:
    """Each input encoded in a run of its own. Dynamic int8 takes one activation scale a run, so an input's int8
    embedding depends on what shares its run: the towers encode one crop or sentence a run with int8, and the
    check and the exporter's fp32 embeddings are made the same way."""
    name = session.get_inputs()[0].name
    return np.concatenate([session.run(None, {name: inputs[i : i + 1]})[0] for i in range(len(inputs))])


def cosines_to(session: "ort.InferenceSession", inputs: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """Each input's embedding by `session`, one input a run, against its expected (fp32) one: how both towers and
    the exporter judge an int8 graph. A non-finite embedding counts as -1."""
    return row_cosines(encode_one_by_one(session, inputs), expected)


@dataclass(frozen=True)
class EncoderChoice:
    """The encoder a tower runs: its precision and file, what was asked for, and why."""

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
class Verdict:
    min_cosine: float
    inputs: int  # how many check inputs it was measured on
    checked: str  # "here" or "cached"

    @property
    def holds(self) -> bool:
        return self.min_cosine >= MIN_INT8_COSINE


def int8_verdict(manifest: dict, int8_file: str, checks: list[str], measure: Callable[[], np.ndarray]) -> Verdict:
    """The verdict on an int8 graph on this CPU: an earlier start's, where this CPU kind cached one, else
    `measure()`'s cosines (each check input's, int8 against its stored fp32 embedding), cached for the next."""
    path = _verdict_path(manifest, int8_file, checks)
    cached = _cached_verdict(path)
    if cached is not None:
        return cached
    cosines = measure()
    verdict = Verdict(float(np.min(cosines)), len(cosines), "here")
    _store_verdict(path, verdict)
    return verdict


def below_gate(what: str, folder: Path, verdict: Verdict, inputs: str) -> str:
    """Why an int8 graph is not used here: its cosine, this CPU and the feature it lacks."""
    return (
        f"the int8 {what} of {folder} reaches cosine {verdict.min_cosine:.5f} < {MIN_INT8_COSINE} to fp32 on "
        f"{verdict.inputs} check {inputs} on this CPU ({this_cpu().describe()}); "
        + (
            "this CPU has int8 dot products, so the graph itself is off"
            if this_cpu().has_int8_dot_product
            else this_cpu().int8_note()
        )
    )


def say_once(key: str, line: str) -> None:
    if key not in _said:
        _said.add(key)
        print(line, file=sys.stderr, flush=True)


def _verdict_path(manifest: dict, int8_file: str, checks: list[str]) -> Path:
    import onnxruntime as ort

    key = json.dumps(
        [
            VERDICT_FORMAT,
            manifest["files"].get(int8_file),
            [manifest["files"].get(name) for name in checks],
            this_cpu().fingerprint(),
            ort.__version__,
        ]
    )
    return cache_dir() / "int8-verdicts" / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.json"


def _cached_verdict(path: Path) -> Verdict | None:
    """An earlier start's verdict, or None where there is none or it cannot be read (then it is measured)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        verdict = Verdict(float(data["min_cosine"]), int(data["images"]), "cached")
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return verdict if np.isfinite(verdict.min_cosine) and verdict.inputs >= 1 else None


def _store_verdict(path: Path, verdict: Verdict) -> None:
    """Best effort: an unwritable cache folder (a read-only home) only means the check runs at each start."""
    # "images": the key's name since the first format (the image tower's); it counts check inputs of either tower
    data = {"min_cosine": verdict.min_cosine, "images": verdict.inputs, "cpu": this_cpu().describe()}
    try:
        atomic_write_bytes(path, json.dumps(data).encode())
    except OSError:
        pass
