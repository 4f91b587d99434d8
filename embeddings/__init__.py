"""Prompt sets shipped with cookstate (data only; the loader is cookstate.runtime.towers.prompts).

May import: the standard library only.
"""

from pathlib import Path

PAPER_PROMPTS = Path(__file__).with_name("paper.toml")
