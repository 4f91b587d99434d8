"""A stored run: the image embeddings `run` encoded, kept beside series.csv so that new sentences are scored
on a recording without its video or the image encoder (`cookstate rescore`, `select --prompts`, `evaluate`).

Format (run.json's "embeddings" says it too): OUT/embeddings.f32 holds raw little-endian float32, shape
[samples, regions, dim], sample-major, L2-normalised, regions in run.json's order. It is appended one whole
sample at a time, before that sample's rows of series.csv and under the same `uninterrupted()` block, so
after Ctrl-C, SIGTERM or an error the two files hold the same samples; after a SIGKILL or power loss the
embeddings may hold one sample (or part of one) more. A reader takes exactly the samples series.csv holds
and ignores anything after them, so nothing half-written is ever read as data. When the run ends, run.json's
"embeddings" records the file's "bytes" and "sha256" as written (EmbeddingsWriter hashes as it appends);
a reader refuses a file of another length or hash (another run's, appended to, edited), naming it, and
any row whose norm is not 1 (the only check left where a run killed outright recorded no hash):

    emb = Embeddings.load("runs/reference")     # memory-mapped, checked against run.json and series.csv
    emb.array.shape                             # (samples, regions, dim); emb.t, emb.regions

Source identity: run.json's "source_file" records the path, size, mtime and sha256 of the recording read
(a ROS 2 bag folder: of its files together), so a cache can tell a replaced recording from the same one.
"""

from __future__ import annotations

import hashlib
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..base.errors import CookstateError
from ..base.files import AppendOnly
from ..frames.ticks import DEFAULT_RATE_HZ
from .runrecord import EMBEDDINGS, RUN_META, RunRecord, Wanted, judge
from .seriescsv import SERIES, read_series


class EmbeddingsWriter:
    """Appends one sample's (regions, dim) embeddings per call, in one write (files.AppendOnly)."""

    def __init__(self, path: str | Path, regions: int, dim: int):
        self.path = Path(path)
        self.shape = (regions, dim)
        self._file = AppendOnly(self.path, "embeddings file")
        self._digest = hashlib.sha256()  # of the bytes written, kept as they are written: run.json records it
        self.bytes = 0

    def write(self, embeddings: np.ndarray) -> None:
        if embeddings.shape != self.shape:
            raise CookstateError(f"{self.path}: a sample of shape {embeddings.shape}, expected {self.shape}")
        data = np.ascontiguousarray(embeddings, dtype="<f4").tobytes()
        self._file.append(data)  # cut back to whole samples if it fails: then the digest does not count it
        self._digest.update(data)
        self.bytes += len(data)

    def written(self) -> dict:
        """What run.json records of the file so far: its length and sha256, checked where it is read."""
        return {"bytes": self.bytes, "sha256": self._digest.hexdigest()}

    def close(self) -> None:
        self._file.close()


UNIT_NORM_TOLERANCE = 1e-3  # float32 L2-normalised rows are within ~1e-6 of 1; an edited value is far off


def _check_written(path: Path, size: int, record: dict, meta_path: Path) -> None:
    """The file is the one its run wrote: the length and sha256 run.json recorded as it was written."""
    if size != record["bytes"]:
        raise CookstateError(
            f"{path} holds {size} bytes but {meta_path} recorded {record['bytes']} as written: it is not the "
            "embeddings file of this run (swapped, cut or appended to); run the recording again"
        )
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    if digest.hexdigest() != record["sha256"]:
        raise CookstateError(
            f"{path} does not match the sha256 {meta_path} recorded as it was written ({record['sha256'][:12]}…, "
            f"found {digest.hexdigest()[:12]}…): it is not this run's embeddings file (swapped or edited); "
            "run the recording again"
        )


def _check_unit_norm(path: Path, array: np.ndarray, chunk: int = 4096) -> None:
    """Every row L2-normalised, as the encoder writes them (a scaled or overflowing file is refused)."""
    for start in range(0, len(array), chunk):
        rows = np.asarray(array[start : start + chunk])
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is a bad row, reported below
            norms = np.sqrt(np.einsum("...i,...i->...", rows, rows))  # float32: its error is ~1e-6 here
        bad = np.argwhere(~(np.abs(norms - 1.0) <= UNIT_NORM_TOLERANCE))
        if bad.size:
            sample, region = (int(i) for i in bad[0])
            raise CookstateError(
                f"{path}: sample {start + sample}, region {region} has norm {float(norms[sample, region]):.6g}, not 1: "
                "the file is not embeddings an encoder wrote (edited or damaged); run the recording again"
            )


@dataclass
class Embeddings:
    """The image embeddings of a stored run: `array` [samples, regions, dim] (memory-mapped, read-only),
    the sample times `t` (seconds, as series.csv has them) and what made them."""

    folder: Path
    array: np.ndarray
    t: np.ndarray
    regions: tuple[str, ...]
    meta: dict

    @property
    def model_id(self) -> str:
        return self.meta["model"]

    @property
    def rate_hz(self) -> float:
        """The rate the run sampled its recording at (the tick rule's default where run.json names none, as
        `run` then sampled), which a bag's frames are sampled at again to show the run's own."""
        rate = self.meta.get("rate_hz")
        return DEFAULT_RATE_HZ if rate is None else float(rate)

    @property
    def precision(self) -> str:
        return self.meta["precision"]

    @classmethod
    def load(cls, run_dir: str | Path) -> "Embeddings":
        folder = Path(run_dir)
        if folder.name == SERIES:
            folder = folder.parent
        stored = RunRecord.read(folder)
        if stored is None:
            raise CookstateError(f"{folder} is not a stored run: it has no {RUN_META} (make one with `cookstate run`)")
        if stored.embeddings is None:
            raise CookstateError(
                f"{folder} holds no image embeddings (it was run with --no-embeddings, rescored from another "
                "run, or by an older cookstate); run it again to store them"
            )
        for key in ("model", "precision"):  # what its embeddings are scored by, and keyed by
            if getattr(stored, key) is None:
                raise CookstateError(f"{folder / RUN_META}: {key!r} is missing: it cannot say what encoded the run")
        record, meta = stored.embeddings, stored.to_meta()
        table = read_series(folder / SERIES)
        t = next(iter(table.series.values())).t  # read_series checked that every series has these times
        regions, dim = len(record["regions"]), record["dim"]
        path = folder / EMBEDDINGS
        sample_bytes = regions * dim * 4
        try:
            size = path.stat().st_size
        except OSError as exc:
            raise CookstateError(f"{path} cannot be read: {exc.strerror or exc}") from None
        stored = size // sample_bytes
        if stored < len(t):
            raise CookstateError(
                f"{path} holds {stored} whole samples but {folder / SERIES} has {len(t)}: the embeddings file is "
                "damaged or from another run; run the recording again"
            )
        if "sha256" in record:  # the run recorded the file as it wrote it: anything else is another file
            _check_written(path, size, record, folder / RUN_META)
        elif stored > len(t) or size % sample_bytes:
            print(
                f"cookstate: note: {path}: using the {len(t)} samples series.csv holds, ignoring "
                f"{size - len(t) * sample_bytes} bytes written after them (the run was cut off)",
                file=sys.stderr,
            )
        if len(t) == 0:
            array = np.zeros((0, regions, dim), np.float32)
        else:
            array = np.memmap(path, dtype="<f4", mode="r", shape=(len(t), regions, dim))
        if not np.isfinite(array).all():  # a NaN here would be a NaN score in every rescored series
            raise CookstateError(f"{path} holds NaN or infinite values; run the recording again")
        _check_unit_norm(path, array)
        return cls(folder, array, np.asarray(t), tuple(record["regions"]), meta)

    def check_model(self, model_id: str, where: str) -> None:
        if model_id != self.model_id:
            raise CookstateError(
                f"{self.folder} was encoded by model {self.model_id[:12]}… ({self.meta.get('model_name', '?')}, "
                f"{self.meta.get('model_dir', '?')}), but {where} is model {model_id[:12]}…; its embeddings "
                "cannot be scored with that model's sentences: give the model that encoded it (--model)"
            )


def judge_folder(folder: str | Path, wanted: Wanted) -> tuple[str, str, Embeddings | None]:
    """runrecord.judge of the run stored in `folder`, with what its verdict rests on checked first: a "rescore"
    its embeddings (the length and sha256 run.json recorded, every row a unit vector, the series beside them
    readable: they are returned, loaded), a "reuse" its series. A damaged run.json, or a file that fails its
    check (removed, cut, edited), is "encode", saying why."""
    try:
        record = RunRecord.read(folder)
    except CookstateError as exc:
        return "encode", f"its run.json is damaged ({exc})", None
    verdict, why = judge(record, wanted)
    try:
        if verdict == "rescore":
            return verdict, why, Embeddings.load(folder)
        if verdict == "reuse":
            read_series(Path(folder) / SERIES)
    except CookstateError as exc:
        return "encode", f"its stored files cannot be used ({exc})", None
    return verdict, why, None
