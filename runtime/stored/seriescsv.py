"""series.csv (t,region,prompt,p_pos,sma) and its run.json, written so that a crash leaves valid files.

Every row is one complete line, flushed as it is written; run.json is replaced atomically and says
whether the run completed, was interrupted, or failed, and why.
"""

from __future__ import annotations

import csv
import io
import math
import sys
from pathlib import Path

import numpy as np

from ..base.errors import CookstateError
from ..base.files import AppendOnly, check_text
from ..frames.identity import bag_folder_problem  # light: the series' readers need no OpenCV
from ..method.timeseries import Series, SeriesTable
from .runrecord import RunRecord

COLUMNS = ("t", "region", "prompt", "p_pos", "sma")
SERIES = "series.csv"


class SeriesWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = AppendOnly(self.path, "series file")
        self._file.append((",".join(COLUMNS) + "\n").encode("utf-8"), record=False)
        self._checked_names: set[tuple[str, str]] = set()

    def write_frame(self, rows: list[tuple[float, str, str, float, float]]) -> None:
        """All rows of one frame in one write, so an interrupt never leaves part of a frame. A row that
        read_series would refuse (a name with a line break, a NaN score) is refused here, before it is written."""
        for t, region, prompt, p_pos, sma in rows:
            if (region, prompt) not in self._checked_names:
                check_text(region, "region name")
                check_text(prompt, "prompt name")
                self._checked_names.add((region, prompt))
            if not all(math.isfinite(v) for v in (t, p_pos, sma)):
                raise CookstateError(
                    f"frame at t={t!r}: {region}/{prompt} scored p_pos={p_pos!r}, sma={sma!r}; scores must be finite"
                )
        buffer = io.StringIO()
        # repr of a float round-trips exactly, so numbers recomputed from the file match the run's.
        csv.writer(buffer, lineterminator="\n").writerows(
            (repr(float(t)), region, prompt, repr(float(p_pos)), repr(float(sma)))
            for t, region, prompt, p_pos, sma in rows
        )
        self._file.append(buffer.getvalue().encode("utf-8"))  # cut back to whole frames if it fails

    def write_series(self, t: np.ndarray, regions, prompts, p_pos: np.ndarray, sma: np.ndarray) -> None:
        """Many frames at once, `p_pos` and `sma` indexed [sample, region, prompt]: the bytes write_frame writes
        frame by frame, with the same checks, a thousand frames per write (a rescored run, 30x faster)."""
        frames, per_frame = len(t), len(regions) * len(prompts)
        if p_pos.shape != (frames, len(regions), len(prompts)) or sma.shape != p_pos.shape:
            raise CookstateError(f"{self.path}: scores of shape {p_pos.shape} do not fit {frames} samples")
        names = []
        for region in regions:
            for prompt in prompts:
                check_text(region, "region name")
                check_text(prompt, "prompt name")
                buffer = io.StringIO()
                csv.writer(buffer, lineterminator="\n").writerow([region, prompt])  # quoted as in write_frame
                names.append(buffer.getvalue()[:-1])
        for values in (t, p_pos, sma):
            bad = np.argwhere(~np.isfinite(np.asarray(values, dtype=np.float64)))
            if bad.size:
                raise CookstateError(f"{self.path}: a score at sample {int(bad[0][0])} is not finite")
        times = list(map(repr, np.asarray(t, dtype=np.float64).tolist()))
        scores = list(map(repr, np.asarray(p_pos, dtype=np.float64).reshape(-1).tolist()))
        means = list(map(repr, np.asarray(sma, dtype=np.float64).reshape(-1).tolist()))
        for start in range(0, frames, 1000):
            lines = [
                f"{times[i]},{names[c]},{scores[i * per_frame + c]},{means[i * per_frame + c]}\n"
                for i in range(start, min(frames, start + 1000))
                for c in range(per_frame)
            ]
            self._file.append("".join(lines).encode("utf-8"))

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "SeriesWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_series(path: str | Path) -> SeriesTable:
    path = Path(path)
    if path.is_dir():
        problem = bag_folder_problem(path)  # a bag folder that lost its metadata.yaml is no stored run either
        if problem is not None:
            raise CookstateError(problem)
        path = path / SERIES
    try:
        with open(path, encoding="utf-8", newline="") as handle:  # as written: no \r turned into \n
            text = handle.read()
    except FileNotFoundError:
        raise CookstateError(f"series file {path} does not exist") from None
    except UnicodeDecodeError:
        raise CookstateError(f"series file {path} is not a text CSV") from None
    except OSError as exc:
        raise CookstateError(f"series file {path} cannot be read: {exc.strerror}") from None
    if text and not text.endswith("\n"):
        print(f"cookstate: {path}: ignoring an incomplete last line (the run was cut off)", file=sys.stderr)
        text = text[: text.rfind("\n") + 1]
    # The csv module splits the rows (str.splitlines would also split at \v, \x85, U+2028 and the like, where
    # csv quoting protects only \n and \r); names never hold any of them (check_text, shared with the writer).
    reader = csv.reader(io.StringIO(text, newline=""))
    numbers: list[float] = []  # t, p_pos, sma of every row, flat: one numpy conversion for the whole file
    row_keys: list[int] = []  # each row's (region, prompt), as an index into `keys`
    row_lines: list[int] = []  # each row's line, for the checks below
    keys: dict[tuple[str, str], int] = {}
    try:
        header = next(reader, None)
        if header is None or tuple(header) != COLUMNS:
            raise CookstateError(f"{path} is not a cookstate series: its header must be {','.join(COLUMNS)}")
        for row in reader:  # the lightest loop that keeps every row's line: a stored hour is 100,000s of rows
            try:
                t, region, prompt, p_pos, sma_value = row
                numbers += (float(t), float(p_pos), float(sma_value))
            except ValueError:
                raise CookstateError(
                    f"{path}, line {reader.line_num}: expected {','.join(COLUMNS)}, got {row!r}"
                ) from None
            index = keys.get((region, prompt))
            if index is None:
                check_text(region, f"{path}, line {reader.line_num}: region name")
                check_text(prompt, f"{path}, line {reader.line_num}: prompt name")
                index = keys[(region, prompt)] = len(keys)
            row_keys.append(index)
            row_lines.append(reader.line_num)
    except csv.Error as exc:
        raise CookstateError(f"{path}, line {reader.line_num}: not a CSV row ({exc})") from None
    table_rows = np.array(numbers, dtype=np.float64).reshape(-1, 3)
    of_key, at_line = np.array(row_keys, dtype=np.int64), np.array(row_lines, dtype=np.int64)
    arrays, lines = {}, {}
    for key, index in keys.items():
        mine = of_key == index
        arrays[key], lines[key] = table_rows[mine], at_line[mine].tolist()
    _check_finite(path, arrays, lines)
    record = RunRecord.read(path.parent)  # a series made by hand may have none
    table = SeriesTable(path=path, meta=record.to_meta() if record is not None else {})
    for (region, prompt), array in arrays.items():
        table.series[(region, prompt)] = Series(region, prompt, array[:, 0], array[:, 1], array[:, 2])
    if not table.series:
        raise CookstateError(f"{path} holds no samples")
    _check_sample_times(path, table, lines)
    return table


def _check_finite(path: Path, arrays: dict[tuple[str, str], np.ndarray], lines: dict[tuple[str, str], list[int]]):
    """No NaN or infinity anywhere; the first one in the file is named by its line and column."""
    found = []
    for key, array in arrays.items():
        bad = np.argwhere(~np.isfinite(array))
        if bad.size:
            row, column = (int(i) for i in bad[0])
            found.append((lines[key][row], column, float(array[row, column])))
    if found:
        line, column, value = min(found)
        name = ("t", "p_pos", "sma")[column]
        raise CookstateError(f"{path}, line {line}: {name} is {value!r}; every number must be finite")


def _check_sample_times(path: Path, table: SeriesTable, lines: dict[tuple[str, str], list[int]]) -> None:
    """What every consumer assumes (searchsorted thresholds, stored embeddings by sample): each (region,
    prompt) has strictly increasing times, and every one has the same times. Names the line where not so."""
    _drop_incomplete_last_frame(path, table, lines)
    first_key, first = next(iter(table.series.items()))
    for key, series in table.series.items():
        where = f"{key[0]}/{key[1]}"
        steps = np.flatnonzero(np.diff(series.t) <= 0)
        if steps.size:
            i = int(steps[0]) + 1
            said = "repeats" if series.t[i] == series.t[i - 1] else "goes back from"
            raise CookstateError(
                f"{path}, line {lines[key][i]}: {where} t={float(series.t[i])!r} {said} t={float(series.t[i - 1])!r} "
                f"(line {lines[key][i - 1]}); a series' times must increase (sorted, no duplicate rows)"
            )
        if not np.array_equal(series.t, first.t):
            n = min(len(series.t), len(first.t))
            mismatch = np.flatnonzero(series.t[:n] != first.t[:n])
            if mismatch.size:
                i = int(mismatch[0])
                raise CookstateError(
                    f"{path}, line {lines[key][i]}: {where} has a sample at t={float(series.t[i])!r} where "
                    f"{first_key[0]}/{first_key[1]} has t={float(first.t[i])!r} (line {lines[first_key][i]}); every "
                    "region and prompt must be sampled at the same times"
                )
            raise CookstateError(
                f"{path}: {where} has {len(series.t)} samples and {first_key[0]}/{first_key[1]} has "
                f"{len(first.t)}; every region and prompt must be sampled at the same times"
            )


def _drop_incomplete_last_frame(path: Path, table: SeriesTable, lines: dict[tuple[str, str], list[int]]) -> None:
    """A frame's rows are one write, but a full disk or a kill can still cut it: where the file's last rows
    are one sample of only some (region, prompt)s, that sample is dropped, as a cut last line is."""
    counts = {key: len(series.t) for key, series in table.series.items()}
    fewest = min(counts.values())
    longer = [key for key, count in counts.items() if count == fewest + 1]
    if not longer or len(longer) + sum(c == fewest for c in counts.values()) != len(counts):
        return
    last_complete = max(lines[key][fewest - 1] for key in counts) if fewest else 0
    extra = {float(table.series[key].t[-1]) for key in longer}
    if len(extra) != 1 or min(lines[key][-1] for key in longer) < last_complete:
        return
    for key in longer:
        s = table.series[key]
        table.series[key] = Series(s.region, s.prompt, s.t[:-1], s.p_pos[:-1], s.sma[:-1])
        lines[key].pop()
    print(f"cookstate: {path}: ignoring an incomplete last frame (the run was cut off)", file=sys.stderr)
