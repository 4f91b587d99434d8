"""One writer per output folder, and no finished run replaced unless the caller says so.

Two runs writing one series.csv interleave rows and truncate each other's file; a run that replaces
another's results without being asked loses them. Every writer of a run folder (record_series, and
through it `run`, `detect --out`, `select`, `evaluate`) claims it here first.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ..base.errors import CookstateError
from ..base.folderlock import hold_folder
from .runrecord import RUN_META, RunRecord
from .seriescsv import SERIES


@contextmanager
def claim_output(folder: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Creates `folder` (and its parents) and holds it (hold_folder) for the block; unless `overwrite`, a
    folder that already holds a run (series.csv or run.json) is refused."""
    with hold_folder(folder, "the output folder"):
        folder = Path(folder)
        if not overwrite and any((folder / name).exists() for name in (SERIES, RUN_META)):
            try:
                stored = RunRecord.read(folder)
                status = "no run.json" if stored is None else stored.status
            except CookstateError:
                status = "its run.json damaged"
            held = "a run killed before it finished" if status == "running" else f"a run ({status})"
            raise CookstateError(
                f"{folder} already holds {held}; pass --overwrite to replace it, or give another --out"
            )
        yield folder
