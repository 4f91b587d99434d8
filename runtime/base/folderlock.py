"""One writer per folder: an exclusive lock held for a block, refused to a second process with the holder's pid.

Every writer of a stored run or a model folder takes it (record_series through claim_output, rescore, embed, the
corpus's unfinished marks, Ray's copy of a finished run), so two cookstate processes never interleave one folder.
"""

from __future__ import annotations

import fcntl
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .errors import CookstateError

LOCK_FILE = ".cookstate.lock"  # holds the writer's pid, for the message a second writer gets


@contextmanager
def hold_folder(folder: str | Path, what: str = "the output folder", mkdir: bool = True) -> Iterator[Path]:
    """An exclusive lock on `folder` for the block (created with its parents where `mkdir`): a second
    cookstate process is refused, naming the folder and the holder's pid. The lock is an flock, which the
    kernel drops when its process ends however it ends (crash, SIGKILL), so a killed writer leaves nothing
    stuck; the lock file itself stays, harmless, in the folder."""
    folder = Path(folder)
    try:
        if mkdir:
            folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise CookstateError(f"cannot write into {what} {folder}: {exc.strerror or exc}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            raise CookstateError(
                f"{folder} is being written by another cookstate process (pid {holder}); "
                "wait for it to end, or give another folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        yield folder
    finally:
        os.close(fd)  # releases the lock
