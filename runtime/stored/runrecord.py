"""The record of a stored run (its run.json), and the one rule for when a stored run may stand for a new one.

A stored run is what `run`, `encode`, `evaluate` and `rescore` leave in a folder: series.csv, run.json and
embeddings.f32 (storedrun.py). Its RunRecord says, frozen:
- what it was made from: the recording (identity from the resolved path and the content), bag topic, model
  id, the precision asked for and the encoder that actually ran, regions, rate, window;
- its prompts (a PromptSet: unique labels in order, each with its two sentences and, for a folder's
  prompt sets, the hash of the text embeddings they were scored with);
- how it ended (status, error, samples), changed only by the transitions below;
- its embeddings (layout, and once written the file's length and sha256).

    record = RunRecord.read(folder)                 # None: nothing stored there
    verdict, why = judge(record, wanted)            # "reuse" | "rescore" | "encode", and why

`encode` and `evaluate` (corpus.encode_corpus) decide with `judge` (through embeddingfile.judge_folder, which
checks the files a verdict rests on) whether a stored run is reused, rescored
or encoded again; `record_series`, `rescore`, `corpus` (mark_unfinished) and `raycluster` write run.json
through `to_meta`, `rescore` through the `rescored` transition (which keeps the source's status).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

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
    write_json,
)
from ..frames.identity import source_changed
from ..towers.manifest import RANDOM_WEIGHTS_WARNING
from ..towers.prompts import PromptPair, unique_prompts

if TYPE_CHECKING:
    from ..frames.framesource import FrameSource
    from ..towers.framepath import Model
    from ..towers.preprocess import Region
    from ..towers.scoring import TextSide

RUN_META = "run.json"
EMBEDDINGS = "embeddings.f32"
LAYOUT = "float32 little-endian, [samples, regions, dim], sample-major"
RUNNING, COMPLETE, INTERRUPTED, ERROR = "running", "complete", "interrupted", "error"
# the fields RunRecord owns; every other run.json key (thread choice, timings, events, warnings) is kept as it is
_OWNED = (
    "source_file", "topic", "model", "precision", "encoder", "regions", "rate_hz", "window", "prompts",
    "status", "error", "samples", "embeddings",
)  # fmt: skip


@dataclass(frozen=True)
class Prompt:
    """One prompt of a run: its label, its sentences and (a folder's prompt set) its text embeddings' hash."""

    label: str
    positive: str
    negative: str
    text_sha256: str | None = None

    def differs(self, other: "Prompt") -> str | None:
        if (self.positive, self.negative) != (other.positive, other.negative):
            return (
                f"prompt {self.label} is now {other.positive!r} / {other.negative!r} "
                f"(the run scored {self.positive!r} / {self.negative!r})"
            )
        if self.text_sha256 and other.text_sha256 and self.text_sha256 != other.text_sha256:
            return f"prompt {self.label}'s text embeddings changed (its set was embedded again)"
        return None


@dataclass(frozen=True)
class PromptSet:
    """A run's prompts: unique labels, in order."""

    prompts: tuple[Prompt, ...] = ()

    def __post_init__(self):
        labels = [p.label for p in self.prompts]
        if len(set(labels)) != len(labels):
            raise CookstateError(f"a prompt set names a prompt twice: {labels}")

    @property
    def labels(self) -> list[str]:
        return [p.label for p in self.prompts]

    @classmethod
    def resolve(cls, prompts: Sequence[str | PromptPair], text: "TextSide") -> "PromptSet":
        """The prompts as a run scores them: repeats merged (prompts.unique_prompts), names looked up in the
        model folder, with their text embeddings' hash (a sentence given directly is named by its hash)."""
        resolved = []
        for prompt in unique_prompts(prompts):
            pair = text.pair(prompt)
            digest = None if pair.is_adhoc else text.text_sha256(prompt)
            resolved.append(Prompt(pair.name, pair.positive, pair.negative, digest))
        return cls(tuple(resolved))

    def to_meta(self) -> dict:
        return {
            p.label: {
                "positive": p.positive,
                "negative": p.negative,
                **({"text_sha256": p.text_sha256} if p.text_sha256 else {}),
            }
            for p in self.prompts
        }

    def pairs(self) -> list[PromptPair]:
        return [PromptPair(p.label, p.positive, p.negative) for p in self.prompts]

    def differs(self, other: "PromptSet") -> str | None:
        """Why a run scored with `self` is not one scored with `other` (None: the same prompts)."""
        if self.labels != other.labels:
            return f"prompts {self.labels} -> {other.labels}"
        for mine, theirs in zip(self.prompts, other.prompts):
            why = mine.differs(theirs)
            if why:
                return why
        return None


@dataclass(frozen=True)
class Wanted:
    """What a caller needs a stored run to be: everything that changes an embedding, and the prompts."""

    model: str
    precision: str
    source: Path
    topic: str | None  # None: a bag's only image topic, which any stored run of it read
    regions: dict[str, list[int]]
    rate_hz: float
    window: int
    prompts: PromptSet
    # the encoder that will run (Model.encoder_record), where the caller has loaded it: a stored run whose
    # encoder ran at another precision (an int8 file refused on its CPU, say) is then encoded again
    encoder: dict | None = None

    @classmethod
    def of(cls, text: "TextSide", precision: str, source: str | Path, topic, regions, rate_hz, prompts, window,
           encoder: dict | None = None) -> "Wanted":  # fmt: skip
        return cls(
            text.model_id,
            precision,
            Path(source),
            topic,
            {r.name: list(r.box) for r in regions},
            rate_hz,
            window,
            PromptSet.resolve(prompts, text),
            encoder,
        )


@dataclass(frozen=True)
class RunRecord:
    """run.json of a stored run, checked once (parse_run_json) and frozen."""

    status: str
    samples: int = 0
    error: str | None = None
    source_file: dict | None = None  # storedrun.source_identity of the recording read
    topic: str | None = None
    model: str | None = None
    precision: str | None = None  # asked for
    encoder: dict | None = None  # the encoder that ran (Model.encoder_record), where run.json says it
    regions: dict[str, list[int]] = field(default_factory=dict)
    rate_hz: float | None = None
    window: int | None = None
    prompts: PromptSet = PromptSet()
    embeddings: dict | None = None  # storedrun.embeddings_record, with "bytes" and "sha256" once written
    facts: dict = field(default_factory=dict)  # every other key of run.json, kept as it is

    @classmethod
    def from_meta(cls, meta: dict, path: str | Path = RUN_META) -> "RunRecord":
        """The record of run.json's content, every key a reader looks at checked (parse_run_json)."""
        return parse_run_json(meta, path)

    def to_meta(self) -> dict:
        owned: dict[str, Any] = {
            "source_file": self.source_file,
            "topic": self.topic,
            "model": self.model,
            "precision": self.precision,
            "encoder": self.encoder,
            "regions": self.regions,
            "rate_hz": self.rate_hz,
            "window": self.window,
            "prompts": self.prompts.to_meta(),
            "embeddings": self.embeddings,
            "status": self.status,
            "samples": self.samples,
            "error": self.error,
        }
        optional = ("source_file", "topic", "encoder", "embeddings")  # absent where a run has none
        return {**self.facts, **{k: v for k, v in owned.items() if v is not None or k not in optional}}

    @classmethod
    def read(cls, folder: str | Path) -> "RunRecord | None":
        """The record of the run stored in `folder`; None where there is none (a series may be made by hand);
        a damaged one raises a CookstateError naming the file and the key."""
        path = Path(folder) / RUN_META
        if not path.exists():
            return None
        meta = read_json(path, "run record")
        if not isinstance(meta, dict):
            raise CookstateError(f"run record {path} is not a JSON object")
        return parse_run_json(meta, path)

    def write(self, folder: str | Path) -> None:
        write_json(Path(folder) / RUN_META, self.to_meta())

    # -- transitions -------------------------------------------------------------------------------
    @classmethod
    def begin(cls, model: "Model", source: "FrameSource", regions: Sequence["Region"],
              prompts: Sequence[str | PromptPair], window: int, store_embeddings: bool) -> "RunRecord":  # fmt: skip
        """The record of a run that starts (status "running"): what it is made from, as record_series writes it
        before the first frame. The source says what it is (a file's identity; a bag its topic and first stamp,
        the robot's time); the model which encoder runs and why, and the threads "auto" chose (updated at the
        end, where it switched)."""
        described = dict(source.describe())
        names = [r.name for r in regions]
        return cls(
            status=RUNNING,
            source_file=described.pop("source_file", None),
            topic=described.pop("topic", None),
            model=model.model_id,
            precision=model.precision,  # what was asked for: the key a stored run is reused by
            encoder=model.encoder_record(),  # what ran: int8 only where it was accurate on this CPU
            regions={r.name: list(r.box) for r in regions},
            rate_hz=source.rate_hz,
            window=window,
            prompts=PromptSet.resolve(prompts, model.text),  # sentences and text embeddings' hash
            embeddings=embeddings_record(names, model.manifest["embed_dim"]) if store_embeddings else None,
            facts={
                **described,
                "model_dir": str(model.folder.absolute()),  # calibrate may run from another directory
                "model_name": model.manifest["model"],
                **model.thread_record(),
                "thread_setting": model.thread_setting,
                "semantic": model.semantic,
                "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                **({} if model.semantic else {"warning": RANDOM_WEIGHTS_WARNING}),
            },
        )

    def with_facts(self, **facts) -> "RunRecord":
        return dataclasses.replace(self, facts={**self.facts, **facts})

    def ended(self, status: str, error: str | None, samples: int | None = None, **facts) -> "RunRecord":
        """How a run that was running ended; a run that has ended keeps its ending (a late "error" from a
        driver that lost its worker must not overwrite the "complete" the worker wrote)."""
        if self.status != RUNNING:
            return self
        samples = self.samples if samples is None else samples
        return dataclasses.replace(self, status=status, error=error, samples=samples).with_facts(**facts)

    def rescored(self, prompts: PromptSet, window: int, samples: int, **facts) -> "RunRecord":
        """The record of this run's embeddings scored with other prompts: it keeps the source's status (a
        rescore of an interrupted run is as interrupted as its source). A source still "running" (being
        written elsewhere, or its writer killed) is a part of a run: "interrupted", saying so."""
        status, error = self.status, self.error
        if status == RUNNING:
            status = INTERRUPTED
            error = f"rescored while its source run was still running (or its writer was killed): {samples} samples"
        return dataclasses.replace(
            self, prompts=prompts, window=window, samples=samples, status=status, error=error
        ).with_facts(**facts, events=[])


# -- run.json, parsed: the one place its keys are checked -------------------------------------------------
_FACT_CHECKS = {  # the keys besides RunRecord's own that readers look at (the lab, experiment, corpus, plot)
    "video": check_str,
    "model_dir": check_str,
    "model_name": check_str,
    "started": check_str,
    "finished": check_str,
    "rescored": check_str,
    "rescored_from": check_str,
    "live": check_bool,
    "semantic": check_bool,
}


def embeddings_record(region_names: list[str], dim: int) -> dict:
    """What run.json says about the embeddings file (embeddingfile.py)."""
    return {"file": EMBEDDINGS, "layout": LAYOUT, "regions": list(region_names), "dim": int(dim)}


def parse_run_json(meta: dict, path: str | Path) -> RunRecord:
    """run.json's content as a RunRecord: every key RunRecord owns and every fact a reader uses checked for its
    type, so that a damaged key is a CookstateError naming `path` and the key (which the cache answers with
    "encode again"), never a traceback further on. Keys nobody reads are kept as they are."""
    where = lambda key: f"{path}: {key!r}"  # noqa: E731

    def optional(key: str, check):
        return None if meta.get(key) is None else check(meta[key], where(key))

    for key, check in _FACT_CHECKS.items():
        optional(key, check)
    regions = {}
    for name, box in check_dict(meta.get("regions", {}), where("regions")).items():
        check_text(name, f"{where('regions')}: a region name")
        regions[name] = [check_int(v, where(f"regions.{name}")) for v in check_list(box, where(f"regions.{name}"), 4)]
    prompts = []
    for name, pair in check_dict(meta.get("prompts", {}), where("prompts")).items():
        check_text(name, f"{where('prompts')}: a prompt name")
        check_dict(pair, where(f"prompts.{name}"))
        positive, negative = (check_text(pair.get(r), where(f"prompts.{name}.{r}")) for r in ("positive", "negative"))
        digest = (
            None
            if pair.get("text_sha256") is None
            else check_str(pair["text_sha256"], where(f"prompts.{name}.text_sha256"))
        )
        prompts.append(Prompt(name, positive, negative, digest))
    return RunRecord(
        status=optional("status", check_str) or RUNNING,
        samples=optional("samples", lambda v, what: check_int(v, what, minimum=0)) or 0,
        error=optional("error", check_str),
        source_file=optional("source_file", _check_source_file),
        topic=optional("topic", check_str),
        model=optional("model", check_str),
        precision=optional("precision", check_str),
        encoder=optional("encoder", _check_encoder),
        regions=regions,
        rate_hz=optional("rate_hz", lambda v, what: check_number(v, what, positive=True)),
        window=optional("window", lambda v, what: check_int(v, what, minimum=1)),
        prompts=PromptSet(tuple(prompts)),
        embeddings=optional("embeddings", lambda v, what: _check_embeddings(v, what, list(regions))),
        facts={k: v for k, v in meta.items() if k not in _OWNED},
    )


def _check_source_file(value, what: str) -> dict:
    """frames.identity.source_identity as a run recorded it."""
    check_dict(value, what)
    check_str(value.get("path"), f"{what}.path")
    check_str(value.get("sha256"), f"{what}.sha256")
    for key in ("size", "mtime_ns"):
        check_int(value.get(key), f"{what}.{key}", minimum=0)
    return value


def _check_encoder(value, what: str) -> dict:
    """The encoder that ran (int8check.EncoderChoice.record): its precision decides, the rest is said."""
    check_dict(value, what)
    if value.get("precision") not in ("fp32", "int8"):
        raise CookstateError(f"{what}.precision must be 'fp32' or 'int8', got {value.get('precision')!r}")
    for key in ("reason", "cpu"):  # said by encode's summary table
        check_str(value.get(key), f"{what}.{key}")
    return value


def _check_embeddings(value, what: str, region_names: list[str]) -> dict:
    """embeddings_record, with "bytes" and "sha256" once the file is written (absent: a run still running,
    killed outright, or by an older cookstate)."""
    check_dict(value, what)
    if check_str(value.get("file"), f"{what}.file") != EMBEDDINGS:
        raise CookstateError(f"{what}.file must be {EMBEDDINGS!r}, got {value.get('file')!r}")
    if value.get("layout") != LAYOUT:
        raise CookstateError(f"{what}.layout is {value.get('layout')!r}; this cookstate reads {LAYOUT!r}")
    check_int(value.get("dim"), f"{what}.dim", minimum=1)
    if "sha256" in value or "bytes" in value:
        check_int(value.get("bytes"), f"{what}.bytes", minimum=0)
        check_str(value.get("sha256"), f"{what}.sha256")
    names = [
        check_text(n, f"{what}.regions: a region name") for n in check_list(value.get("regions"), f"{what}.regions")
    ]
    if not names or names != region_names:
        raise CookstateError(f"{what}.regions {names} are not the run's regions {region_names}")
    return value


def judge(record: RunRecord | None, wanted: Wanted) -> tuple[str, str]:
    """What can be taken from a stored run: ("reuse", why) its series as it is, ("rescore", why) its
    embeddings with other prompts, or ("encode", why not). The key is everything that changes an embedding:
    model, precision asked for (and the encoder that ran, where both say), regions, rate, topic and the
    recording's content (storedrun.source_changed); prompts are compared by label, sentences and text
    embeddings' hash. A run that did not end "complete" is never taken."""
    if record is None:
        return "encode", "nothing stored yet"
    if record.status != COMPLETE:
        return "encode", f"its run ended {record.status!r}, not complete"
    pairs = {
        "model": (record.model, wanted.model),
        "precision": (record.precision, wanted.precision),
        "rate": (record.rate_hz, wanted.rate_hz),
        "regions": (record.regions, wanted.regions),
    }
    if wanted.topic is not None:
        pairs["topic"] = (record.topic, wanted.topic)
    if wanted.encoder is not None and record.encoder is not None:
        pairs["encoder that ran"] = (record.encoder.get("precision"), wanted.encoder.get("precision"))
    changed = [f"{what} {had!r} -> {want!r}" for what, (had, want) in pairs.items() if had != want]
    if changed:
        return "encode", "changed: " + "; ".join(changed)
    moved = source_changed(record.source_file, wanted.source)
    if moved:
        return "encode", moved
    why = record.prompts.differs(wanted.prompts)
    if why is None and record.window == wanted.window:
        return "reuse", "same recording, model, regions, rate and prompts"
    if record.embeddings is not None:
        why = why or f"window {record.window} -> {wanted.window}"
        return "rescore", f"same recording, model, regions and rate; its stored embeddings scored again ({why})"
    return "encode", f"the prompts changed ({why or 'the window'}) and the run stored no embeddings"


def same_recording(record: RunRecord | None, source: str | Path) -> bool:
    """Whether a stored run is of this recording: the same resolved path, or the same content (a corpus
    moved with its recordings). Two files that share a name in two folders are two recordings."""
    if record is None or not record.source_file:
        return True  # nothing to tell them apart by: the folder is this recording's to use
    if record.source_file.get("path") == str(Path(source).resolve()):
        return True
    return source_changed(record.source_file, source) is None


__all__ = [
    "EMBEDDINGS", "LAYOUT", "RUN_META", "Prompt", "PromptSet", "RunRecord", "Wanted", "embeddings_record", "judge",
    "parse_run_json", "same_recording",
]  # fmt: skip
