"""Reading and writing the small files cookstate keeps (JSON, TOML) with errors that name the file."""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import os
import sys
import tempfile
import unicodedata
from pathlib import Path
from typing import Any, Iterable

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


def atomic_write_bytes(path: str | Path, data: bytes, overwrite: bool = True) -> None:
    """Write via a temporary file in the same folder and rename, so a crash never leaves half a file.
    Without `overwrite` the whole file appears only where none is: a hard link, which fails where the name
    exists however many writers race for it (FileExistsError), then the temporary name is dropped."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # every writer creates its parents, as --out folders do
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes files private; model folders are shared with other users
        if overwrite:
            os.replace(tmp, path)
        else:
            _create_only(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _create_only(tmp: str, path: Path) -> None:
    """`tmp` at `path` where no file is there, else FileExistsError, atomically against other writers."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError:  # a filesystem without hard links (FAT, some network shares): claim the name, then fill it
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644))
        os.replace(tmp, path)


class AppendOnly:
    """A file written in whole records (a frame's rows, a sample's embeddings), one unbuffered write each.
    A write that fails (a full disk, a vanished device) is cut back to the records before it and raised as a
    CookstateError naming the file, so what is left is always whole records."""

    def __init__(self, path: str | Path, what: str):
        self.path = Path(path)
        self.what = what
        self.path.unlink(missing_ok=True)  # a new file: one linked elsewhere (a rescored run) keeps its data
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        self.size = 0  # bytes of whole records
        self.records = 0

    def append(self, data: bytes, record: bool = True) -> None:
        assert self._fd is not None, f"{self.path} is closed"
        view = memoryview(data)
        try:
            while view:  # os.write may write less than asked
                view = view[os.write(self._fd, view) :]
        except OSError as exc:
            try:
                os.ftruncate(self._fd, self.size)
            except OSError:
                pass
            raise CookstateError(
                f"cannot write {self.what} {self.path}: {exc.strerror or exc}; it keeps the {self.records} "
                "whole records written before"
            ) from None
        self.size += len(data)
        self.records += record

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)


def json_text(data: Any, what: str, indent: int | None = None) -> str:
    """The one place cookstate turns data into JSON: a NaN or infinity is refused, never written as invalid JSON."""
    try:
        return json.dumps(data, indent=indent, allow_nan=False)
    except ValueError as exc:
        raise CookstateError(f"cannot write {what} as JSON: {exc} (a value is NaN or infinite)") from None


def write_json(path: str | Path, data: Any, overwrite: bool = True) -> None:
    """`path` written atomically; without `overwrite`, FileExistsError where it exists (atomic_write_bytes)."""
    atomic_write_bytes(path, (json_text(data, str(path), indent=2) + "\n").encode("utf-8"), overwrite)


class _NonFinite:
    """Stands in for a NaN or infinite number while a file is parsed, so that the error can name its key."""

    def __init__(self, text: str):
        self.text = text


def _finite_float(text: str) -> float | _NonFinite:
    value = float(text)
    return value if math.isfinite(value) else _NonFinite(text)


def _non_finite_key(data: Any) -> tuple[str, str] | None:
    """(key path, literal) of the first NaN or infinity in parsed data, e.g. ('preprocess.std[1]', 'NaN').
    A loop, not a recursion: data nested as deep as the parser allows is walked without a RecursionError."""
    pending: list[tuple[Any, str]] = [(data, "")]
    while pending:
        value, key = pending.pop()
        if isinstance(value, _NonFinite):
            return key, value.text
        items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
        children = [(v, f"{key}[{n}]" if isinstance(n, int) else f"{key}.{n}" if key else n) for n, v in items]
        pending.extend(reversed(children))  # the first child on top: the first bad value in file order is named
    return None


def _parse_json(text: str) -> Any:
    # Python's json accepts NaN and Infinity, and 1e999 overflows to infinity: neither is a number a file may hold
    return json.loads(text, parse_constant=_NonFinite, parse_float=_finite_float)


def _parse_toml(text: str) -> dict:
    return tomllib.loads(text, parse_float=_finite_float)  # TOML has nan and inf literals


def _checked(text: str | bytes, what: str, parse) -> Any:
    """Parsed text, or a CookstateError naming `what`: malformed, nested too deep, or holding a NaN or infinity."""
    kind = "JSON" if parse is _parse_json else "TOML"
    try:
        data = parse(text)
    except (ValueError, RecursionError) as exc:  # the decoders' errors are ValueErrors; so is a 5000-digit number
        raise CookstateError(f"{what} is not valid {kind}: {exc}") from None
    found = _non_finite_key(data)
    if found:
        raise CookstateError(f"{what}: {found[0]!r} is {found[1]}; numbers must be finite")
    return data


def _read(path: Path, what: str, missing: str, parse) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CookstateError(f"{what} {path} {missing}") from None
    except IsADirectoryError:
        raise CookstateError(f"{what} {path} is a folder, not a file") from None
    except UnicodeDecodeError as exc:
        raise CookstateError(f"{what} {path} is not UTF-8 text: {exc}") from None
    except OSError as exc:  # a parent that is a file, no permission, an I/O error
        raise CookstateError(f"{what} {path} cannot be read: {exc.strerror or exc}") from None
    return _checked(text, f"{what} {path}", parse)


def parse_json(text: str | bytes, what: str) -> Any:
    """JSON that is not a file (a request body), by read_json's rules; `what` names it in the error."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CookstateError(f"{what} is not UTF-8 text: {exc}") from None
    return _checked(text, what, _parse_json)


def read_json(path: str | Path, what: str, missing: str = "does not exist") -> Any:
    return _read(Path(path), what, missing, _parse_json)


def read_toml(path: str | Path, what: str, missing: str = "does not exist") -> dict:
    return _read(Path(path), what, missing, _parse_toml)


# -- values read from those files: each check names the file and key (`what`) and returns the value -------------
def check_bool(value: Any, what: str) -> bool:
    if not isinstance(value, bool):
        raise CookstateError(f"{what} must be true or false, got {value!r}")
    return value


def check_int(value: Any, what: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or (minimum is not None and value < minimum):
        at_least = "" if minimum is None else f" ≥ {minimum}"
        raise CookstateError(f"{what} must be a whole number{at_least}, got {value!r}")
    return value


def check_number(value: Any, what: str, minimum: float | None = None, positive: bool = False) -> float:
    """A finite int or float (never a bool or a string), ≥ minimum, and > 0 where `positive`."""
    try:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    except OverflowError:  # an int of 400 digits (JSON and TOML read any length) is no float at all
        ok = False
    if not ok or (minimum is not None and value < minimum) or (positive and value <= 0):
        bound = " > 0" if positive else "" if minimum is None else f" ≥ {minimum:g}"
        raise CookstateError(f"{what} must be a finite number{bound}, got {value!r}")
    return float(value)


def check_str(value: Any, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise CookstateError(f"{what} must be a non-empty string, got {value!r}")
    return value


def check_dict(value: Any, what: str) -> dict:
    if not isinstance(value, dict):
        raise CookstateError(f"{what} must be a table of keys and values, got {value!r}")
    return value


def check_list(value: Any, what: str, length: int | None = None) -> list:
    if not isinstance(value, list) or (length is not None and len(value) != length):
        raise CookstateError(f"{what} must be a list{'' if length is None else f' of {length}'}, got {value!r}")
    return value


def check_known_keys(data: dict, what: str, known: Iterable[str]) -> None:
    """Refuse a key nobody reads (a typo would otherwise be ignored), suggesting the closest known one."""
    known = list(known)
    for key in data:
        if key not in known:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f"; known keys: {', '.join(known)}"
            raise CookstateError(f"{what}: unknown key {key!r}{hint}")


# Characters that no name or sentence may hold: they break lines (str.splitlines splits on all of them, csv
# quoting protects only \n and \r), are invisible controls, or are lone surrogates, which is what undecodable
# bytes of a command-line argument become and which cannot be written as UTF-8.
_REFUSED_CATEGORIES = {"Cc": "a control character", "Zl": "a line break", "Zp": "a line break", "Cs": None}
_CONTROL_NAMES = {
    "\t": "CHARACTER TABULATION",
    "\n": "LINE FEED",
    "\v": "LINE TABULATION",
    "\f": "FORM FEED",
    "\r": "CARRIAGE RETURN",
    "\x1c": "FILE SEPARATOR",
    "\x1d": "GROUP SEPARATOR",
    "\x1e": "RECORD SEPARATOR",
    "\x85": "NEXT LINE (NEL)",
}


def refused_character(text: str) -> str | None:
    """Why `text` cannot be a name or sentence in cookstate's files (the first bad character), or None."""
    for char in text:
        category = unicodedata.category(char)
        if category in _REFUSED_CATEGORIES:
            code = f"U+{ord(char):04X}"
            if category == "Cs":
                return f"{code}, a lone surrogate (bytes that are not valid UTF-8)"
            name = unicodedata.name(char, "") or _CONTROL_NAMES.get(char, _REFUSED_CATEGORIES[category])
            return f"{code} {name}"
    return None


def check_text(value: Any, what: str) -> str:
    """The one rule for names and sentences that files hold: non-blank text without line-breaking or control
    characters or lone surrogates. Quotes, commas, spaces and any other Unicode are kept as they are."""
    if not isinstance(value, str) or not value.strip():
        raise CookstateError(f"{what} must be non-empty text, got {value!r}")
    bad = refused_character(value)
    if bad:
        raise CookstateError(f"{what} {value!r} contains {bad}")
    return value


MIN_FREE_BYTES = 1 << 20  # an output needs at least this much room to start


def check_writable_output(path: str | Path, what: str, folder: bool = True) -> Path:
    """Refuses, before any work, an output that cannot be written: `path` is a file where a folder is meant
    (or a folder where a file is), lies under a file, or lies where nothing can be created. A missing parent
    is fine (it is created as the output is written). Writability is tried, not inferred from permission
    bits, which root ignores; the test file is removed again, and nothing else is created."""
    path = Path(path)
    if path.exists() and path.is_dir() != folder:
        kind, wanted = ("a file", "folder") if folder else ("a folder", "file")
        raise CookstateError(f"{what} {path} is {kind}; give a {wanted}")
    existing = path if path.is_dir() else path.parent
    while not existing.exists() and not existing.is_symlink() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise CookstateError(f"{what} {path} cannot be created: {existing} is not a folder")
    stat = os.statvfs(existing)
    free = (stat.f_bfree if os.geteuid() == 0 else stat.f_bavail) * stat.f_frsize
    if free < MIN_FREE_BYTES:  # an empty probe file can still be made on a full disk
        raise CookstateError(
            f"{what} {path} cannot be written: no space left on the device of {existing} ({free} bytes free)"
        )
    try:
        if path.is_file():  # to be replaced: opened for appending, which writes nothing
            open(path, "ab").close()
        else:
            fd, probe = tempfile.mkstemp(dir=existing, prefix=".cookstate-write-test-")
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        where = "" if path.is_file() else f": nothing can be created in {existing}"
        raise CookstateError(f"{what} {path} cannot be written{where} ({exc.strerror or exc})") from None
    return path
