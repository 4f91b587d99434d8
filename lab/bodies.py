"""The page's POST bodies, parsed and checked here, once, by the runtime's rules for JSON and numbers
(base.files): each body becomes one of these, or a CookstateError naming the field, which the server answers
with 400. No route reads a body's keys itself, so no malformed body reaches a Lab call (none answers 500).

What a field means beyond its type (a prompt the lab holds, a region the runs share, a run's index, a file
name under the output folder) is the Lab's to check, as the commands check it.
"""

from __future__ import annotations

from dataclasses import dataclass

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import (
    check_bool,
    check_dict,
    check_int,
    check_known_keys,
    check_number,
    check_str,
    check_text,
    parse_json,
)
from cookstate.runtime.base.limits import DEFAULT_TUNE_GENERATIONS
from cookstate.runtime.method.timeseries import check_window

from .labtune import TuneRequest

MOMENT_KEYS = ("prompt", "region", "at", "reference", "annotated", "window", "full_window")
SAVE_KEYS = (*MOMENT_KEYS, "name", "overwrite")
TUNE_KEYS = ("region", "at", "reference", "annotated", "seed", "generations", "window")
TUNE_SAVE_KEYS = ("number", "name", "overwrite")
MAX_RUN_INDEX_DIGITS = 6  # an 'annotated' key is a run's index: no lab holds a million runs


@dataclass(frozen=True)
class NewPair:
    """/api/curves with two new sentences."""

    positive: str
    negative: str
    window: int | None = None


@dataclass(frozen=True)
class KnownPrompt:
    """/api/curves with a prompt the lab holds (a candidate's row, a pair added before)."""

    prompt: str
    window: int | None = None


@dataclass(frozen=True)
class MomentBody:
    """/api/moment: `calibrate --at AT --region REGION --prompt PROMPT` on run `reference`, and the Diff of every
    run whose annotated time is given."""

    prompt: str
    region: str
    at: float
    reference: int
    annotated: dict[int, float]
    window: int | None  # the SMA's, in samples: None for the lab's (calibrate's default)
    full_window: bool


@dataclass(frozen=True)
class SaveBody(MomentBody):
    """/api/save: the moment's recogniser, written at `name` under the output folder."""

    name: str
    overwrite: bool


def _json_object(raw: bytes, known: tuple[str, ...]) -> dict:
    body = parse_json(raw, "the request body")
    if not isinstance(body, dict):
        raise CookstateError(f"the request body must be a JSON object, got {type(body).__name__}")
    check_known_keys(body, "the request body", known)
    return body


def curves_body(raw: bytes) -> NewPair | KnownPrompt:
    body = _json_object(raw, ("prompt", "positive", "negative", "window"))
    window = _window(body)
    if "prompt" in body:
        if "positive" in body or "negative" in body:
            raise CookstateError("give either 'prompt' or 'positive' and 'negative', not both")
        return KnownPrompt(check_text(body["prompt"], "'prompt'"), window)
    if "positive" not in body or "negative" not in body:
        raise CookstateError("give 'positive' and 'negative' sentences, or the 'prompt' of a pair added before")
    return NewPair(check_str(body["positive"], "the positive sentence"),
                   check_str(body["negative"], "the negative sentence"), window)  # fmt: skip


def _window(body: dict) -> int | None:
    """'window': the SMA's, in samples, as calibrate's --window (the lab's where absent or null)."""
    window = body.get("window")
    return None if window is None else check_window(window, "'window' (the SMA window, samples)")


def _annotated(value: object) -> dict[int, float]:
    """{"RUN_INDEX": SECONDS or null}: the annotated times typed beside the runs (JSON keys are strings)."""
    given = {}
    for key, seconds in check_dict(value, "'annotated' (run indices to seconds)").items():
        if not (key.isascii() and key.isdigit() and len(key) <= MAX_RUN_INDEX_DIGITS):
            raise CookstateError(f"'annotated' maps run indices to seconds; {key!r} is no run index")
        if seconds is not None:
            given[int(key)] = check_number(seconds, f"the annotated time of run {key}")
    return given


def _moment_fields(body: dict) -> dict:
    for key in ("prompt", "region", "at"):
        if key not in body:
            raise CookstateError(f"the request body needs {key!r}")
    return {
        "prompt": check_text(body["prompt"], "'prompt'"),
        "region": check_text(body["region"], "'region'"),
        "at": check_number(body["at"], "'at' (the annotated time, seconds)"),  # as calibrate's --at
        "reference": check_int(body.get("reference", 0), "'reference' (a run's index)", minimum=0),
        "annotated": _annotated(body.get("annotated") or {}),
        "window": _window(body),
        "full_window": check_bool(body.get("full_window", True), "'full_window'"),
    }


def moment_body(raw: bytes) -> MomentBody:
    return MomentBody(**_moment_fields(_json_object(raw, MOMENT_KEYS)))


def save_body(raw: bytes) -> SaveBody:
    body = _json_object(raw, SAVE_KEYS)
    if "name" not in body:
        raise CookstateError("the request body needs 'name', the recogniser's file name")
    return SaveBody(
        **_moment_fields(body),
        name=check_str(body["name"], "'name' (the recogniser's file name)"),
        overwrite=check_bool(body.get("overwrite", False), "'overwrite'"),
    )


def tune_body(raw: bytes) -> TuneRequest:
    """/api/tune: `cookstate tune`'s --region, --at of each run (the reference's 'at', the others' 'annotated'),
    --seed, --generations and --window, checked as the command line checks them."""
    body = _json_object(raw, TUNE_KEYS)
    for key in ("region", "at"):
        if key not in body:
            raise CookstateError(f"the request body needs {key!r}")
    return TuneRequest(
        region=check_text(body["region"], "'region'"),
        at=check_number(body["at"], "'at' (the reference's annotated time, seconds)", minimum=0),
        reference=check_int(body.get("reference", 0), "'reference' (a run's index)", minimum=0),
        annotated=_annotated(body.get("annotated") or {}),
        seed=check_int(body.get("seed", 0), "'seed' (CMA-ES's, a whole number >= 0)", minimum=0),
        generations=check_int(
            body.get("generations", DEFAULT_TUNE_GENERATIONS), "'generations' (CMA-ES's, at most)", minimum=1
        ),
        window=_window(body),
    )


@dataclass(frozen=True)
class TuneSaveBody:
    """/api/tune/save: the ensemble of tune `number` (the one the page shows), written at `name`."""

    number: int
    name: str
    overwrite: bool


def tune_save_body(raw: bytes) -> TuneSaveBody:
    body = _json_object(raw, TUNE_SAVE_KEYS)
    for key in ("number", "name"):
        if key not in body:
            raise CookstateError(f"the request body needs {key!r}")
    return TuneSaveBody(
        number=check_int(body["number"], "'number' (the tune's, as /api/tune answered)", minimum=1),
        name=check_str(body["name"], "'name' (the recogniser's file name)"),
        overwrite=check_bool(body.get("overwrite", False), "'overwrite'"),
    )
