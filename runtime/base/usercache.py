"""The user's cache folder, for what cookstate computes once and reuses: sentence embeddings per text tower
(sentencecache.py) and int8 verdicts per model and CPU (imageencoder.py).

$COOKSTATE_CACHE_DIR where set, else $XDG_CACHE_HOME/cookstate (an absolute XDG_CACHE_HOME only, as the XDG
spec says), else ~/.cache/cookstate: not the model folder, which may be read-only on a robot. Deleting the
folder is always safe: what was in it is computed again.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_DIR = "COOKSTATE_CACHE_DIR"


def cache_dir() -> Path:
    moved = os.environ.get(ENV_DIR)
    if moved:
        return Path(moved).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "cookstate"
