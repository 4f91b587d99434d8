"""A command's warning as the page says it (lab.labstate's moment and lab.labtune's tune both say them)."""

from __future__ import annotations

# the commands' flags in a warning, said as the page's controls that do the same
PAGE_TERMS = (
    ("shorten --window, or pass --no-full-window", "shorten the SMA window, or untick 'full window'"),
    ("--window", "the SMA window"),
    ("--no-full-window", "unticking 'full window'"),
)


def in_page_terms(warning: str) -> str:
    """A command's warning as the page says it: its controls named for the flags that do the same."""
    for flag, control in PAGE_TERMS:
        warning = warning.replace(flag, control)
    return warning
