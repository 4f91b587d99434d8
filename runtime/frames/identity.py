"""What a recording is, whatever reads it: its files, their size, mtime and sha256.

run.json's "source_file" records this identity of the recording a run read (a ROS 2 bag folder: of its files
together), so a stored run can tell a replaced recording from the same one, moved or not.
"""

from __future__ import annotations

import hashlib
from pathlib import Path


def _recording_files(path: Path) -> list[Path]:
    """The files a recording is made of: the file itself, or every file of a ROS 2 bag folder, in order."""
    return sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]


def recording_stat(path: str | Path) -> tuple[tuple[str, int, int], ...]:
    """(file, size, mtime_ns) of each of a recording's files, at no cost: what tells a kept reader of it stale."""
    return tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in _recording_files(Path(path)))


def source_identity(path: str | Path) -> dict:
    """Path, size, mtime and sha256 of a recording: a file, or a ROS 2 bag folder's files together."""
    path = Path(path)
    files = _recording_files(path)
    digest = hashlib.sha256()
    size = mtime_ns = 0
    for file in files:
        stat = file.stat()
        size += stat.st_size
        mtime_ns = max(mtime_ns, stat.st_mtime_ns)
        if path.is_dir():
            digest.update(str(file.relative_to(path)).encode("utf-8", "surrogateescape") + b"\0")
        with open(file, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    return {"path": str(path.resolve()), "size": size, "mtime_ns": mtime_ns, "sha256": digest.hexdigest()}


def source_changed(recorded: dict | None, path: str | Path) -> str | None:
    """Why a recording is not the one a run recorded (None: it is the same). Content decides, not the path
    (a moved corpus is still reused): size and mtime at no cost; where only the mtime moved (a `touch`, a
    copy), the sha256."""
    if not recorded:
        return "the run recorded no source identity (made by an older cookstate)"
    path = Path(path)
    if not path.exists():
        return f"{path} does not exist"
    files = _recording_files(path)
    size = sum(f.stat().st_size for f in files)
    if size != recorded.get("size"):
        return f"{path} changed size ({recorded.get('size')} -> {size} bytes)"
    if max((f.stat().st_mtime_ns for f in files), default=0) == recorded.get("mtime_ns"):
        return None
    if source_identity(path)["sha256"] != recorded.get("sha256"):
        return f"{path} changed content (sha256 differs)"
    return None


def bag_folder_problem(path: str | Path) -> str | None:
    """Why a folder that holds ROS 2 bag files (.db3, .mcap) is no bag a reader opens (None: it is one, or it
    holds none): without metadata.yaml it would be taken for something else (a stored run, a folder of videos)."""
    path = Path(path)
    if not path.is_dir() or (path / "metadata.yaml").is_file():
        return None
    parts = sorted(p.name for p in path.iterdir() if p.suffix.lower() in (".db3", ".mcap"))
    if not parts:
        return None
    return (
        f"{path} holds ROS 2 bag files ({', '.join(parts[:3])}{', ...' if len(parts) > 3 else ''}) but no "
        f"metadata.yaml, which a ROS 2 bag folder needs: restore it, or rebuild it with `ros2 bag reindex {path}`"
    )
