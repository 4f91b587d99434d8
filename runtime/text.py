"""The torch-free text tower: CLIP's BPE tokenizer + the exported ONNX text encoder."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .errors import CookstateError
from .files import check_text
from .manifest import verify_files
from .sentencecache import SentenceCache, TowerUse
from .tokenizer import ClipTokenizer, library_versions, vocab_sha256

TEXT_BATCH = 16  # sentences per text-tower call (see __call__)
_warned_cut: set[str] = set()  # sentences already warned about, so a process says it once per sentence


class TextEncoder:
    """Holds the ONNX text session (more memory than the int8 image tower): build it, embed, drop it."""

    def __init__(self, folder: str | Path, manifest: dict, threads: int | str):
        facts = manifest.get("text_encoder")
        if not facts:
            if manifest.get("text_note"):  # the exporter says why (e.g. SigLIP: a tokenizer the runtime lacks)
                raise CookstateError(f"{folder} cannot embed new sentences: {manifest['text_note']}")
            raise CookstateError(
                f"{folder} has no text encoder, so it cannot embed new sentences; export it again with "
                "--text-encoder, or add the sentences to a prompt file and pass --prompts at export"
            )
        if facts.get("tokenizer") != "clip-bpe" or facts.get("vocab_sha256") != vocab_sha256():
            raise CookstateError(f"{folder}: its text encoder expects another tokenizer than cookstate's CLIP BPE")
        verify_files(folder, manifest, [facts["file"]])
        self.tokenizer = ClipTokenizer(context_length=int(facts["context_length"]))
        from .session import make_session  # onnxruntime: only where a sentence is new to every cache

        self._session = make_session(Path(folder) / facts["file"], threads)
        self._input_name = self._session.get_inputs()[0].name

    def __call__(self, sentences: Sequence[str]) -> np.ndarray:
        """L2-normalised embeddings (N, D) of the sentences, as open_clip's encode_text gives them."""
        return self.encode(sentences)[0]

    def encode(self, sentences: Sequence[str]) -> tuple[np.ndarray, list[int]]:
        """The embeddings (N, D) and each sentence's length in tokens before the cut at the context."""
        for sentence in sentences:
            check_text(sentence, "a prompt sentence")
        tokens, lengths = self.tokenizer.tokenize(list(sentences))
        for sentence, length in zip(sentences, lengths):
            warn_if_cut(sentence, length, self.tokenizer.context_length)
        # In chunks: memory stays flat in the number of sentences (one batch of a 600-pair prompt file took
        # 3.5 GB, ~2.7 MB a sentence for ViT-B-32), and a sentence's embedding does not depend on the sentences
        # beside it (tests/test_text.py checks it bit for bit), so the cache by text holds and a rescored run
        # equals a fresh one. Chunks of 16 cost a third of one sentence per call here (34 vs 107 ms a sentence).
        chunks = [
            self._session.run(None, {self._input_name: tokens[start : start + TEXT_BATCH]})[0]
            for start in range(0, len(tokens), TEXT_BATCH)
        ]
        embeddings = np.concatenate(chunks).astype(np.float32) if chunks else np.zeros((0, 0), np.float32)
        return embeddings, lengths


def tower_key(manifest: dict) -> str | None:
    """What a sentence's embedding depends on besides its cleaned text: the text tower's bytes (the sha256 the
    manifest records; TextEncoder refuses a file that differs), its context length (where a long sentence is
    cut) and the pre-tokenizer's library. None where the folder has no usable text tower."""
    facts = manifest.get("text_encoder") or {}
    sha = manifest.get("files", {}).get(facts.get("file"))
    if not sha or facts.get("tokenizer") != "clip-bpe" or facts.get("vocab_sha256") != vocab_sha256():
        return None
    return f"{sha}:ctx{int(facts['context_length'])}:regex-{library_versions()['regex']}"


def warn_if_cut(sentence: str, length: int, context: int) -> None:
    """Says once per process and sentence that it is longer than the context, whether it was embedded now
    or found in the sentence cache."""
    if length > context and sentence not in _warned_cut:
        _warned_cut.add(sentence)
        shown = sentence if len(sentence) <= 60 else sentence[:59] + "…"
        print(
            f"cookstate: warning: sentence {shown!r} is {length} tokens long and is cut at the "
            f"{context}-token context; the text tower sees only its first {context - 2} tokens",
            file=sys.stderr,
        )


def embed_through_cache(
    folder: str | Path,
    manifest: dict,
    threads: Callable[[], int | str],
    sentences: Sequence[str],
    cache: SentenceCache,
    into: dict[str, np.ndarray],
    use: TowerUse,
) -> None:
    """Puts each sentence's embedding into `into`: from the sentence cache (sentencecache.py) where it is
    there, else from the text tower, loaded only then (`threads()` read then) and dropped after. The tower's
    batches go into the cache as each is done, so an interrupt keeps every batch before it."""
    from .tokenizer import clean_text  # ftfy and regex: only where a sentence is new to this process

    tower = tower_key(manifest)
    if tower is None:  # no usable text tower: TextEncoder says why
        TextEncoder(folder, manifest, threads())
        raise CookstateError(f"{folder} cannot embed new sentences")  # not reached: it raised
    context = int(manifest["text_encoder"]["context_length"])
    cleaned = {s: clean_text(s) for s in dict.fromkeys(sentences)}
    found = cache.lookup(tower, cleaned.values())
    todo = []
    for sentence, key in cleaned.items():
        hit = found.get(key)
        if hit is None:
            todo.append(sentence)
            continue
        warn_if_cut(sentence, hit[0], context)
        into[sentence] = hit[1]
        use.from_cache += 1
    if not todo:
        return
    started, before = time.perf_counter(), use.tower_s
    encoder = TextEncoder(folder, manifest, threads())
    with _progress(len(todo) if len(todo) > TEXT_BATCH else 0) as bar:
        for first in range(0, len(todo), TEXT_BATCH):
            batch = todo[first : first + TEXT_BATCH]
            vectors, lengths = encoder.encode(batch)
            into.update(zip(batch, vectors))
            cache.store(tower, [(cleaned[s], n, v) for s, n, v in zip(batch, lengths, vectors)])
            use.embedded += len(batch)
            use.tower_s = before + time.perf_counter() - started
            bar.update(len(batch))


def _progress(total: int):
    """A bar with an ETA on a terminal (tqdm leaves itself out where stderr is no TTY); none for one batch."""
    from tqdm import tqdm

    return tqdm(
        total=total, desc="cookstate: text tower", unit=" sentences", disable=None if total else True, file=sys.stderr
    )
