"""The user's cache folder, for what cookstate measures once and reuses (int8 verdicts per model and CPU).

$COOKSTATE_CACHE_DIR where set, else $XDG_CACHE_HOME/cookstate, else ~/.cache/cookstate: not the model
folder, which may be read-only on a robot. Deleting the folder is always safe: what is in it is measured again.
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    explicit = os.environ.get("COOKSTATE_CACHE_DIR")
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "cookstate"
