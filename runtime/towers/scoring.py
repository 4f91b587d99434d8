"""The text side of a model folder: its prompt sets, new sentences through the text tower, and the scores.

Scoring needs only the image embeddings and this side, so a stored run is rescored with new sentences
without the image encoder (`cookstate rescore`): TextSide.open(folder) reads no image tower at all.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from ..base.errors import CookstateError
from ..base.files import check_text
from ..base.limits import DEFAULT_THREADS
from .manifest import RANDOM_WEIGHTS_WARNING, read_manifest, verify_files
from .prompts import PromptPair, prompt_label, split_name, unique_prompts
from .sentencecache import SentenceCache, TowerUse

if TYPE_CHECKING:
    from .int8check import EncoderChoice

_warned_random: set[str] = set()


def degree_of_change(cos_pos: np.ndarray, cos_neg: np.ndarray, logit_scale: float) -> np.ndarray:
    """P(positive) = softmax over (positive, negative) of logit_scale * cosine."""
    return 1.0 / (1.0 + np.exp(-logit_scale * (cos_pos - cos_neg)))


@dataclass
class FrameScores:
    """Scores indexed [region, prompt] for one frame, or [sample, region, prompt] for a stored run."""

    regions: tuple[str, ...]
    prompts: tuple[str, ...]
    cos_pos: np.ndarray
    cos_neg: np.ndarray
    p_pos: np.ndarray

    def records(self):
        """One dict per (region, prompt) of a frame's scores."""
        if self.p_pos.ndim != 2:
            raise CookstateError("records() lists one frame's scores; index a run's scores by sample first")
        for r, region in enumerate(self.regions):
            for p, prompt in enumerate(self.prompts):
                yield {
                    "region": region,
                    "prompt": prompt,
                    "cos_pos": float(self.cos_pos[r, p]),
                    "cos_neg": float(self.cos_neg[r, p]),
                    "p_pos": float(self.p_pos[r, p]),
                }


class TextSide:
    """Prompt sets of a verified model folder and the sentences embedded since, cached by text."""

    def __init__(self, folder: Path, manifest: dict, threads: Callable[[], int | str], text_precision: str = "fp32"):
        self.folder = folder
        self.text_precision = text_precision  # "int8": the int8 text graph where it holds on this CPU (text.py)
        self.text_encoder: "EncoderChoice | None" = None  # the text graph that embedded this process's sentences
        self.manifest = manifest
        self.model_id: str = manifest["model_id"]  # every key read here was checked by read_manifest
        self.logit_scale = float(manifest["logit_scale"])
        self.semantic: bool = manifest["semantic"]
        self._threads = threads  # the text tower runs with the image encoder's count, read when it is built
        self._rows = self._load_prompt_sets()
        self._sentences: dict[str, np.ndarray] = {}
        self.use = TowerUse()
        self.cache = SentenceCache(dim=int(manifest["embed_dim"]))
        self._matrices: dict[tuple, np.ndarray] = {}
        self._embedding = threading.RLock()
        if not self.semantic and str(folder) not in _warned_random:  # once per folder and process
            _warned_random.add(str(folder))
            print(f"cookstate: WARNING: {folder}: {RANDOM_WEIGHTS_WARNING}", file=sys.stderr)

    @classmethod
    def open(cls, folder: str | Path, threads: int | str = DEFAULT_THREADS, text_precision: str = "fp32") -> "TextSide":
        """The text side alone: the manifest and prompt files verified, no image encoder loaded or hashed.
        `text_precision="int8"`: new sentences through the int8 text graph where it holds on this CPU."""
        folder = Path(folder)
        manifest = read_manifest(folder)
        verify_files(folder, manifest, [entry["file"] for entry in manifest["prompt_sets"].values()])
        return cls(folder, manifest, lambda: threads, text_precision)

    def _load_prompt_sets(self) -> dict[str, np.ndarray]:
        dim = self.manifest["embed_dim"]
        rows: dict[str, np.ndarray] = {}
        for change, entry in self.manifest["prompt_sets"].items():
            path = self.folder / entry["file"]
            if entry["model_id"] != self.model_id:
                raise CookstateError(
                    f"{path} holds text embeddings of another model ({entry['model_id'][:12]}…) "
                    f"than this image encoder ({self.model_id[:12]}…); re-embed it with `cookstate embed`"
                )
            try:
                table = np.load(path, allow_pickle=False)
            except ValueError as exc:
                raise CookstateError(f"{path} is not a readable .npy file: {exc}") from None
            if table.shape != (len(entry["rows"]), dim):
                raise CookstateError(f"{path} has shape {table.shape}, the manifest says ({len(entry['rows'])}, {dim})")
            if not np.issubdtype(table.dtype, np.floating):
                raise CookstateError(f"{path} holds {table.dtype} values, not float text embeddings")
            if not np.isfinite(table).all():  # a NaN row would make every score of its prompt NaN
                raise CookstateError(f"{path} holds NaN or infinite values; export the model or embed the set again")
            for (style, role, _text), vector in zip(entry["rows"], table.astype(np.float32)):
                rows[f"{change}:{style}:{role}"] = vector
        return rows

    # -- prompts ---------------------------------------------------------------------------------
    @property
    def prompt_names(self) -> list[str]:
        return sorted({key.rsplit(":", 1)[0] for key in self._rows})

    def prompt_sentences(self, name: str) -> PromptPair:
        change, style = split_name(name)
        entry = self.manifest["prompt_sets"].get(change, {"rows": []})
        found = {role: text for s, role, text in entry["rows"] if s == style}
        if set(found) != {"positive", "negative"}:
            raise CookstateError(self._unknown_prompt_message(name))
        return PromptPair(name, found["positive"], found["negative"])

    def pair(self, prompt: str | PromptPair) -> PromptPair:
        """The sentences of a prompt, named or given."""
        return prompt if isinstance(prompt, PromptPair) else self.prompt_sentences(prompt)

    def _stored(self, pair: PromptPair) -> bool:
        """Whether a named pair (e.g. from a candidates file) is one of the folder's prompt sets, whose stored
        rows a run with that name scores. A name the folder holds with other sentences is refused: a series
        and a recogniser labelled with it would silently mean the folder's sentences later."""
        if pair.is_adhoc or f"{pair.name}:positive" not in self._rows:
            return False
        mine = self.prompt_sentences(pair.name)
        if (mine.positive, mine.negative) != (pair.positive, pair.negative):
            raise CookstateError(
                f"prompt {pair.name!r} names other sentences ({pair.positive!r} / {pair.negative!r}) than "
                f"{self.folder}'s {pair.name} ({mine.positive!r} / {mine.negative!r}); give it another name"
            )
        return True

    def _unknown_prompt_message(self, name: str) -> str:
        return (
            f"prompt {name!r} is not in {self.folder}; it has {', '.join(self.prompt_names)} "
            f"(add sets with `cookstate embed`, or pass --positive/--negative sentences)"
        )

    def adhoc_pair(self, positive: str, negative: str) -> PromptPair:
        """A prompt made of sentences given at run time, embedded by the ONNX text tower."""
        pair = PromptPair.adhoc(positive, negative)
        self.embed_sentences([positive, negative])
        return pair

    def embed_sentences(self, sentences: Sequence[str]) -> np.ndarray:
        with self._embedding:  # two threads with one new sentence load the text tower once
            return self._embed_sentences(sentences)

    def _embed_sentences(self, sentences: Sequence[str]) -> np.ndarray:
        """L2-normalised text embeddings (N, D): from this process's memory, else the sentence cache shared by
        every process of this user (sentencecache.py), else the text tower, whose batches go into that cache
        as each is done, so an interrupted encode keeps every batch before it.

        The text tower is loaded for the sentences not yet cached and dropped when they are embedded:
        held, it would more than double the RSS of a process that scores frames for hours. A new sentence
        later (e.g. sent to the ROS node) loads it again: 0.3 s (tiny) to 2 s (ViT-B-32) measured here.
        """
        missing = [s for s in dict.fromkeys(sentences) if s not in self._sentences]
        for sentence in missing:  # here, not only in the tower: a cached sentence is checked alike
            check_text(sentence, "a prompt sentence")
        if missing:
            self._embed_missing(missing)
        return np.stack([self._sentences[s] for s in sentences])

    def _embed_missing(self, missing: list[str]) -> None:
        from .texttower import embed_through_cache

        self.text_encoder = embed_through_cache(
            self.folder,
            self.manifest,
            self._threads,
            missing,
            self.cache,
            self._sentences,
            self.use,
            self.text_precision,
        )

    @property
    def sentences_embedded(self) -> int:
        """By the text tower in this process (`text_tower_s`: the seconds it took, its loading included)."""
        return self.use.embedded

    @property
    def sentences_from_cache(self) -> int:
        """Found in the persistent sentence cache instead."""
        return self.use.from_cache

    @property
    def text_tower_s(self) -> float:
        return self.use.tower_s

    def prompt_matrix(self, prompts: Sequence[str | PromptPair]) -> np.ndarray:
        """(D, 2P) text embeddings, columns pos_0, neg_0, pos_1, ...; raises for an unknown prompt."""
        key = tuple(prompts)
        cached = self._matrices.get(key)
        if cached is not None:
            return cached
        if not prompts:
            raise CookstateError("score needs at least one prompt (CHANGE:STYLE or a positive/negative pair)")
        given = [p for p in prompts if isinstance(p, PromptPair) and not self._stored(p)]
        if given:  # one text-tower load for all of them
            self.embed_sentences([s for p in given for s in (p.positive, p.negative)])
        columns = []
        for prompt in prompts:
            if isinstance(prompt, PromptPair) and not self._stored(prompt):
                columns += [self._sentences[prompt.positive], self._sentences[prompt.negative]]
                continue
            name = prompt_label(prompt)
            split_name(name)
            try:
                columns += [self._rows[f"{name}:positive"], self._rows[f"{name}:negative"]]
            except KeyError:
                raise CookstateError(self._unknown_prompt_message(name)) from None
        matrix = np.ascontiguousarray(np.stack(columns, axis=1), dtype=np.float32)
        self._matrices[key] = matrix
        return matrix

    def text_sha256(self, prompt: str | PromptPair) -> str:
        """sha256 of the two text embeddings (float32, positive then negative) a prompt is scored with: what
        a stored run's scores depend on besides its image embeddings (a re-embedded set changes it)."""
        import hashlib

        return hashlib.sha256(np.ascontiguousarray(self.prompt_matrix([prompt]).T, dtype="<f4").tobytes()).hexdigest()

    # -- scores ----------------------------------------------------------------------------------
    def score_embeddings(
        self, embeddings: np.ndarray, region_names: Sequence[str], prompts: Sequence[str | PromptPair]
    ) -> FrameScores:
        """Scores of L2-normalised image embeddings, (regions, D) for a frame or (samples, regions, D) for a
        run. A run's scores equal its frames' scores bit for bit: numpy's matmul takes one (regions, D) slice
        at a time either way, and the softmax is element-wise."""
        if embeddings.ndim not in (2, 3) or embeddings.shape[-2] != len(region_names):
            raise CookstateError(f"image embeddings of shape {embeddings.shape} do not fit {len(region_names)} regions")
        prompts = unique_prompts(prompts)  # a repeated prompt scores once: its rows would repeat in series.csv
        cosines = embeddings @ self.prompt_matrix(prompts)  # (..., regions, 2P)
        cos_pos, cos_neg = cosines[..., 0::2], cosines[..., 1::2]
        return FrameScores(
            tuple(region_names),
            tuple(prompt_label(p) for p in prompts),
            cos_pos,
            cos_neg,
            degree_of_change(cos_pos, cos_neg, self.logit_scale),
        )
