"""Reading and writing the small files cookstate keeps (JSON, TOML) with errors that name the file."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised only on Python 3.10
    import tomli as tomllib

from .errors import CookstateError


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write via a temporary file in the same folder and rename, so a crash never leaves half a file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes files private; model folders are shared with other users
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, data: Any) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode("utf-8"))


def _read(path: Path, what: str, missing: str, parse, errors) -> Any:
    try:
        return parse(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CookstateError(f"{what} {path} {missing}") from None
    except UnicodeDecodeError as exc:
        raise CookstateError(f"{what} {path} is not UTF-8 text: {exc}") from None
    except errors as exc:
        raise CookstateError(f"{what} {path} is not valid {'JSON' if parse is json.loads else 'TOML'}: {exc}") from None


def read_json(path: str | Path, what: str, missing: str = "does not exist") -> Any:
    return _read(Path(path), what, missing, json.loads, json.JSONDecodeError)


def read_toml(path: str | Path, what: str, missing: str = "does not exist") -> dict:
    return _read(Path(path), what, missing, tomllib.loads, tomllib.TOMLDecodeError)
