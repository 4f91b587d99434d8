"""Sentences embedded once per text tower, ever: a persistent cache of text embeddings.

Where: ``$COOKSTATE_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/cookstate``, else ``~/.cache/cookstate``, one
SQLite file ``sentences.sqlite3`` (the model folder may be read-only on a robot, so it is never written there).
Clear it by deleting that folder (or the file and its ``-wal``/``-shm`` companions); nothing else refers to it.

Keyed by the text tower (the sha256 its manifest records, which `TextEncoder` verifies before any encode,
with the context length and the tokenizer's libraries) and the cleaned sentence (``tokenizer.clean_text``:
sentences that clean alike have the same ids, so the same embedding).

SQLite's WAL mode lets two processes share the file: readers never wait, writers take turns (``timeout``).
Each batch is committed as soon as the text tower returns it, so Ctrl-C or a kill keeps every batch before
it, and a crash mid-commit leaves the last committed state (SQLite's journal). A cache that cannot be used
(an unwritable folder or a full disk, a file that is no SQLite database) is said once, as a warning, and
the embeddings are then kept in memory only: the cache speeds the work up, it never stops it. WAL needs its
processes on one machine: the cache folder belongs on a local disk, not a network filesystem.
"""

from __future__ import annotations

import os
import sqlite3
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..base.usercache import ENV_DIR, cache_dir

CACHE_FILE = "sentences.sqlite3"
BUSY_TIMEOUT_S = 30.0  # another process's commit is milliseconds; a longer wait is a stuck one, then warned
_SCHEMA = """
CREATE TABLE IF NOT EXISTS sentences (
    tower TEXT NOT NULL,
    sentence TEXT NOT NULL,
    tokens INTEGER NOT NULL,
    vector BLOB NOT NULL,
    PRIMARY KEY (tower, sentence)
) WITHOUT ROWID
"""
_LOOKUP_CHUNK = 500  # keys per SELECT, below SQLite's limit on bound parameters (999 in old builds)
_warned: set[str] = set()  # cache folders already warned about, so a process says it once


@dataclass
class TowerUse:
    """What embed_through_cache did: sentences through the text tower (and its seconds, loading included),
    and sentences found in the sentence cache."""

    embedded: int = 0
    from_cache: int = 0
    tower_s: float = 0.0


class SentenceCache:
    """``lookup(tower, sentences)`` -> {sentence: (tokens, vector)}; ``store(tower, rows)`` commits a batch."""

    def __init__(self, folder: str | Path | None = None, dim: int | None = None):
        self.folder = Path(folder) if folder is not None else cache_dir()
        self.path = self.folder / CACHE_FILE
        self.dim = dim  # a stored vector of another length is ignored (and re-embedded), never returned
        self._db: sqlite3.Connection | None = None
        self._pid = os.getpid()
        self._broken = False

    @property
    def usable(self) -> bool:
        """False once the cache was found unusable (and warned about): embeddings are then kept in memory."""
        return not self._broken

    def _connect(self) -> sqlite3.Connection | None:
        if self._pid != os.getpid():  # a forked child never uses its parent's connection (SQLite forbids it)
            self._db, self._pid = None, os.getpid()
        if self._db is not None or self._broken:
            return self._db
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: a power cut loses at most the last commits
            db.execute(_SCHEMA)
        except (OSError, sqlite3.Error) as exc:
            self._give_up(exc)
            return None
        self._db = db
        return db

    def _give_up(self, exc: BaseException) -> None:
        self._broken = True
        if self._db is not None:
            try:
                self._db.close()
            except sqlite3.Error:
                pass
            self._db = None
        if str(self.path) not in _warned:
            _warned.add(str(self.path))
            print(
                f"cookstate: WARNING: the sentence cache {self.path} cannot be used ({exc}); new sentences are "
                f"embedded again in each process. Move it with {ENV_DIR}=DIR, or delete {self.folder} to start "
                "it afresh",
                file=sys.stderr,
            )

    def lookup(self, tower: str, sentences: Iterable[str]) -> dict[str, tuple[int, np.ndarray]]:
        wanted = list(dict.fromkeys(sentences))
        db = self._connect()
        found: dict[str, tuple[int, np.ndarray]] = {}
        if db is None or not wanted:
            return found
        try:
            for start in range(0, len(wanted), _LOOKUP_CHUNK):
                chunk = wanted[start : start + _LOOKUP_CHUNK]
                marks = ",".join("?" * len(chunk))
                query = f"SELECT sentence, tokens, vector FROM sentences WHERE tower = ? AND sentence IN ({marks})"
                for sentence, tokens, blob in db.execute(query, [tower, *chunk]):
                    vector = _vector(blob, self.dim)
                    if vector is not None:
                        found[sentence] = (int(tokens), vector)
        except sqlite3.Error as exc:
            self._give_up(exc)
        return found

    def store(self, tower: str, rows: Sequence[tuple[str, int, np.ndarray]]) -> None:
        """One transaction: the batch is kept whole or not at all."""
        db = self._connect()
        if db is None or not rows:
            return
        try:
            with db:  # BEGIN ... COMMIT, or ROLLBACK on an exception (KeyboardInterrupt included)
                db.execute("BEGIN IMMEDIATE")
                db.executemany(
                    "INSERT OR REPLACE INTO sentences VALUES (?, ?, ?, ?)",
                    [(tower, s, int(n), np.asarray(v, dtype="<f4").tobytes()) for s, n, v in rows],
                )
        except sqlite3.Error as exc:
            self._give_up(exc)

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None


def _vector(blob, dim: int | None) -> np.ndarray | None:
    """A stored row's vector, or None where it is not a finite float32 vector of the tower's width (a file
    written by something else, or damaged): such a row is embedded again and replaced."""
    if not isinstance(blob, bytes) or len(blob) % 4 or not blob or (dim is not None and len(blob) != 4 * dim):
        return None
    vector = np.frombuffer(blob, dtype="<f4").astype(np.float32)
    return vector if np.isfinite(vector).all() else None
