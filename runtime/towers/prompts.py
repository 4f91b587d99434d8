"""Prompt sets: a positive and a negative sentence per state change and style, named CHANGE:STYLE."""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..base.errors import CookstateError
from ..base.files import check_text, read_toml

ROLES = ("positive", "negative")


ADHOC = "adhoc:"


@dataclass(frozen=True)
class PromptPair:
    name: str  # "CHANGE:STYLE", or "adhoc:<hash>" for sentences given directly
    positive: str
    negative: str

    @classmethod
    def adhoc(cls, positive: str, negative: str) -> "PromptPair":
        """Sentences given at run time; the name is a hash of the text, so equal text gets one name."""
        for role, text in (("positive", positive), ("negative", negative)):
            check_text(text, f"the {role} sentence")
        digest = hashlib.sha256(f"{positive}\0{negative}".encode("utf-8")).hexdigest()[:8]
        return cls(f"{ADHOC}{digest}", positive, negative)

    @property
    def is_adhoc(self) -> bool:
        return is_adhoc(self.name)


def is_adhoc(label: str) -> bool:
    """Whether a prompt's label names sentences given directly (by their hash), not a prompt set."""
    return label.startswith(ADHOC)


def prompt_label(prompt: "str | PromptPair") -> str:
    return prompt if isinstance(prompt, str) else prompt.name


def unique_prompts(prompts: "Sequence[str | PromptPair]") -> "list[str | PromptPair]":
    """Each label once, where it first appears: a repeated prompt would score every row twice. A name and a
    PromptPair of that name are one prompt (the pair, which carries its sentences, is kept; the text side
    refuses a pair whose sentences differ from the folder's); two pairs of one name with other sentences
    are an error."""
    kept: dict[str, str | PromptPair] = {}
    for prompt in prompts:
        label = prompt_label(prompt)
        have = kept.get(label)
        if have is None or (isinstance(have, str) and isinstance(prompt, PromptPair)):
            kept[label] = prompt
        elif isinstance(have, PromptPair) and isinstance(prompt, PromptPair) and have != prompt:
            raise CookstateError(
                f"prompt {label} is given twice with other sentences: ({have.positive!r} / {have.negative!r}) "
                f"and ({prompt.positive!r} / {prompt.negative!r}); give one of them another name"
            )
    return list(kept.values())


SHOWN_SENTENCE_CHARS = 40  # an ad-hoc prompt's sentence is cut to this on pictures and in log lines


def shown_prompt(name: str, positive: str | None = None, limit: int = SHOWN_SENTENCE_CHARS) -> str:
    """What a person reads for a prompt: a set's CHANGE:STYLE, or, for sentences given directly, the positive
    sentence in quotes (cut to `limit` characters with "...": ASCII marks, which OpenCV's fonts draw too).
    Machine-readable labels keep the stable name (adhoc:<hash>)."""
    if not name.startswith(ADHOC) or not positive:
        return name
    text = " ".join(positive.split())
    if len(text) > limit:
        text = text[: max(1, limit - 3)].rstrip() + "..."
    return f"'{text}'"


def split_name(name: str) -> tuple[str, str]:
    change, sep, style = check_text(name, "prompt name").partition(":")
    if not sep or not change or not style:
        raise CookstateError(f"prompt {name!r} is not of the form CHANGE:STYLE, e.g. vaporization:b")
    return change, style


NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]+")  # change and style names become file names and CHANGE:STYLE


def manifest_rows(styles: dict[str, PromptPair]) -> list[list[str]]:
    """[style, role, sentence] rows in the fixed order of a prompt set's .npy: a+, a-, b+, b-, ..."""
    return [[style, role, getattr(pair, role)] for style, pair in styles.items() for role in ROLES]


def load_prompt_file(path: str | Path) -> dict[str, dict[str, PromptPair]]:
    """Read a TOML prompt file: {change: {style: PromptPair}}, in file order."""
    path = Path(path)
    data = read_toml(path, "prompt file")
    sets: dict[str, dict[str, PromptPair]] = {}
    for change, table in data.items():
        if not isinstance(table, dict) or not NAME_PATTERN.fullmatch(change):
            raise CookstateError(
                f"prompt file {path}: [{change}] must be a table of styles named with letters, digits, '_' or '-'"
            )
        styles = {}
        for style, pair in table.items():
            if style == "description":
                continue
            if not NAME_PATTERN.fullmatch(style):
                raise CookstateError(f"prompt file {path}: style {change}.{style} must be letters, digits, '_' or '-'")
            if not isinstance(pair, dict) or set(pair) != set(ROLES):
                raise CookstateError(
                    f"prompt file {path}: {change}.{style} needs exactly 'positive' and 'negative' sentences"
                )
            for role in ROLES:
                check_text(pair[role], f"prompt file {path}: {change}.{style}.{role}")
            styles[style] = PromptPair(f"{change}:{style}", pair["positive"], pair["negative"])
        if not styles:
            raise CookstateError(f"prompt file {path}: [{change}] has no styles")
        sets[change] = styles
    if not sets:
        raise CookstateError(f"prompt file {path} defines no prompt sets")
    return sets


def default_prompt_file() -> Path:
    from cookstate.embeddings import PAPER_PROMPTS

    return PAPER_PROMPTS
