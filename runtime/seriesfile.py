"""series.csv (t,region,prompt,p_pos,sma) and its run.json, written so that a crash leaves valid files.

Every row is one complete line, flushed as it is written; run.json is replaced atomically and says
whether the run completed, was interrupted, or failed, and why.
"""

from __future__ import annotations

import csv
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CookstateError
from .files import write_json

COLUMNS = ("t", "region", "prompt", "p_pos", "sma")
SERIES = "series.csv"
RUN_META = "run.json"


class SeriesWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = open(self.path, "w", encoding="utf-8", newline="")
        self._handle.write(",".join(COLUMNS) + "\n")
        self._handle.flush()

    def write_frame(self, rows: list[tuple[float, str, str, float, float]]) -> None:
        """All rows of one frame in one write, so an interrupt never leaves part of a frame."""
        buffer = io.StringIO()
        # repr of a float round-trips exactly, so numbers recomputed from the file match the run's.
        csv.writer(buffer, lineterminator="\n").writerows(
            (repr(float(t)), region, prompt, repr(float(p_pos)), repr(float(sma)))
            for t, region, prompt, p_pos, sma in rows
        )
        self._handle.write(buffer.getvalue())
        self._handle.flush()

    def close(self) -> None:
        if not self._handle.closed:
            self._handle.close()

    def __enter__(self) -> "SeriesWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_run_meta(folder: str | Path, meta: dict) -> None:
    write_json(Path(folder) / RUN_META, meta)


def read_run_meta(series_path: str | Path) -> dict:
    path = Path(series_path).with_name(RUN_META)
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {}


@dataclass
class Series:
    """One (region, prompt) series: times in seconds, P(positive), and the SMA the run wrote."""

    region: str
    prompt: str
    t: np.ndarray
    p_pos: np.ndarray
    sma: np.ndarray


@dataclass
class SeriesTable:
    path: Path
    series: dict[tuple[str, str], Series] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def get(self, region: str, prompt: str) -> Series:
        try:
            return self.series[(region, prompt)]
        except KeyError:
            have = ", ".join(f"{r}/{p}" for r, p in self.series) or "nothing"
            raise CookstateError(
                f"{self.path} has no series for region {region!r} and prompt {prompt!r}; it has {have}"
            ) from None


def read_series(path: str | Path) -> SeriesTable:
    path = Path(path)
    if path.is_dir():
        path = path / SERIES
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CookstateError(f"series file {path} does not exist") from None
    except UnicodeDecodeError:
        raise CookstateError(f"series file {path} is not a text CSV") from None
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        print(f"cookstate: {path}: ignoring an incomplete last line (the run was cut off)", file=sys.stderr)
        lines = lines[:-1]
    reader = csv.reader(lines)
    header = next(reader, None)
    if header is None or tuple(header) != COLUMNS:
        raise CookstateError(f"{path} is not a cookstate series: its header must be {','.join(COLUMNS)}")
    columns: dict[tuple[str, str], list[list[float]]] = {}
    for number, row in enumerate(reader, start=2):
        try:
            t, region, prompt, p_pos, sma_value = row
            values = [float(t), float(p_pos), float(sma_value)]
        except ValueError:
            raise CookstateError(f"{path}, line {number}: expected {','.join(COLUMNS)}, got {row!r}") from None
        columns.setdefault((region, prompt), []).append(values)
    table = SeriesTable(path=path, meta=read_run_meta(path))
    for (region, prompt), rows in columns.items():
        array = np.array(rows, dtype=np.float64)
        table.series[(region, prompt)] = Series(region, prompt, array[:, 0], array[:, 1], array[:, 2])
    if not table.series:
        raise CookstateError(f"{path} holds no samples")
    return table
