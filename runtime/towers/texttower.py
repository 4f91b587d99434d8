"""The torch-free text tower: CLIP's BPE tokenizer + the exported ONNX text encoder, fp32 or int8.

int8 (`precision="int8"`; export with --quantize int8) follows the image tower's rule (int8check.py): the folder
keeps check sentences' tokens and their fp32 embeddings (this module owns that format), and the int8 graph runs
only where it matches fp32 on them on this CPU; elsewhere the fp32 graph runs, and that is said once.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..base.errors import CookstateError
from ..base.files import check_text
from .cpu import this_cpu
from .int8check import (
    CHECK_FOLDER,
    EncoderChoice,
    below_gate,
    check_files,
    check_fp32_embeddings,
    cosines_to,
    int8_verdict,
    load_array,
    say_once,
)
from .manifest import verify_files
from .sentencecache import SentenceCache, TowerUse
from .tokenizer import DEFAULT_CONTEXT_LENGTH, VOCAB_SIZE, ClipTokenizer, library_versions, vocab_sha256

TEXT_BATCH = 16  # sentences per fp32 text-tower call (see encode); int8 takes one a run
TEXT_CHECK_TOKENS = f"{CHECK_FOLDER}/text_tokens.npy"  # int64 (N, context): the check sentences, tokenized
TEXT_CHECK_EMBEDDINGS = f"{CHECK_FOLDER}/text_fp32_embeddings.npy"  # float32 (N, embed_dim): the fp32 graph's
PRECISIONS = ("fp32", "int8")
_warned_cut: set[str] = set()  # sentences already warned about, so a process says it once per sentence


def _facts(folder: str | Path, manifest: dict) -> dict:
    """The manifest's text encoder entry, or why there is none (an error)."""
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
    return facts


def load_text_check(folder: Path, entry: dict, context_length: int, embed_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(check sentences' tokens (N, context) int64, their fp32 embeddings (N, D)), each file checked for shape,
    type and token range; an error names the file."""
    tokens_name, embeddings_name = check_files(entry, ("tokens", "fp32_embeddings"))
    tokens = load_array(folder / tokens_name)
    if (
        tokens.dtype != np.int64
        or tokens.shape[1:] != (context_length,)
        or not len(tokens)
        or tokens.min() < 0
        or tokens.max() >= VOCAB_SIZE
    ):
        raise CookstateError(
            f"{folder / tokens_name} must hold int64 token ids 0-{VOCAB_SIZE - 1} of shape "
            f"(N, {context_length}), got {tokens.dtype} {tokens.shape}"
        )
    embeddings = load_array(folder / embeddings_name)
    check_fp32_embeddings(folder / embeddings_name, embeddings, len(tokens), embed_dim)
    return tokens, embeddings


def choose_text_tower(
    folder: str | Path, manifest: dict, precision: str, threads: int | str = 1, require_int8: bool = False
) -> EncoderChoice:
    """The text graph that runs for `precision`, and why: int8 only where the folder has a checked int8 graph and
    it matches fp32 on this CPU (its verdict cached per CPU kind, int8check.py), else fp32, said once."""
    folder = Path(folder)
    facts = _facts(folder, manifest)
    if precision not in PRECISIONS:
        raise CookstateError(f"text tower precision {precision!r}: give one of {', '.join(PRECISIONS)}")

    def fp32(reason: str, cosine: float | None = None, checked: str | None = None) -> EncoderChoice:
        if precision == "int8":
            if require_int8:
                raise CookstateError(f"{reason}. --require-int8 refuses to run the fp32 text tower instead")
            say_once(f"{folder}:text:{reason}", f"cookstate: WARNING: {reason}; the fp32 text tower runs instead")
        return EncoderChoice("fp32", precision, facts["file"], reason, cosine, checked)

    if precision == "fp32":
        return fp32("fp32 asked for")
    entry = facts.get("int8")
    if not isinstance(entry, dict) or not entry.get("quantized"):
        why = entry.get("reason", "int8 not worth it") if isinstance(entry, dict) else "export with --quantize int8"
        return fp32(f"{folder} has no int8 text tower ({why})")
    checks = check_files(entry, ("tokens", "fp32_embeddings"))
    verify_files(folder, manifest, [entry["file"], *checks])

    def measure() -> np.ndarray:
        tokens, expected = load_text_check(folder, entry, int(facts["context_length"]), int(manifest["embed_dim"]))
        from .ortsession import make_session

        return cosines_to(make_session(folder / entry["file"], threads), tokens, expected)

    verdict = int8_verdict(manifest, entry["file"], checks, measure)
    if not verdict.holds:
        return fp32(below_gate("text tower", folder, verdict, "sentences"), verdict.min_cosine, verdict.checked)
    on_what = f"{verdict.inputs} check sentences on this CPU ({this_cpu().describe()})"
    reason = f"int8: cosine {verdict.min_cosine:.5f} to fp32 on {on_what}"
    return EncoderChoice("int8", precision, entry["file"], reason, verdict.min_cosine, verdict.checked)


class TextEncoder:
    """Holds the ONNX text session (more memory than the int8 image tower): build it, embed, drop it."""

    def __init__(self, folder: str | Path, manifest: dict, threads: int | str, choice: EncoderChoice | None = None):
        facts = _facts(folder, manifest)
        self.choice = choice or choose_text_tower(folder, manifest, "fp32")
        verify_files(folder, manifest, [self.choice.file])
        self.tokenizer = ClipTokenizer(context_length=int(facts["context_length"]))
        from .ortsession import make_session, unmeasured_threads

        count = unmeasured_threads(threads)
        # int8 runs one sentence at a time, which one thread does well and a second barely speeds up: instead,
        # `count` sentences run at once, each on one thread (onnxruntime runs them concurrently, GIL released)
        self._parallel = count if self.choice.precision == "int8" else 1
        self._session = make_session(Path(folder) / self.choice.file, 1 if self._parallel > 1 else count)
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
        # A sentence's embedding must not depend on the sentences beside it (tests/test_text.py checks it bit
        # for bit), so the cache by text holds and a rescored run equals a fresh one. fp32 gives the same
        # bits in chunks, which keep memory flat in the number of sentences (one batch of a 600-pair prompt file
        # took 3.5 GB, ~2.7 MB a sentence for ViT-B-32) and cost a third of one sentence per call here (34 vs
        # 107 ms a sentence). Dynamic int8 takes one activation scale per run: one sentence a run.
        step = TEXT_BATCH if self.choice.precision == "fp32" else 1

        def run(start: int) -> np.ndarray:
            return self._session.run(None, {self._input_name: tokens[start : start + step]})[0]

        starts = range(0, len(tokens), step)
        if self._parallel > 1 and len(starts) > 1:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(self._parallel, thread_name_prefix="cookstate-text") as pool:
                chunks = list(pool.map(run, starts))
        else:
            chunks = [run(start) for start in starts]
        embeddings = np.concatenate(chunks).astype(np.float32) if chunks else np.zeros((0, 0), np.float32)
        return embeddings, lengths


def tower_key(manifest: dict, file: str | None = None) -> str | None:
    """What a sentence's embedding depends on besides its cleaned text: the text graph's bytes (the sha256 the
    manifest records for `file`, default the fp32 graph; TextEncoder refuses a file that differs), its context
    length (where a long sentence is cut) and the pre-tokenizer's library. None where the folder has no usable
    text tower."""
    facts = manifest.get("text_encoder") or {}
    sha = manifest.get("files", {}).get(file or facts.get("file"))
    if not sha or facts.get("tokenizer") != "clip-bpe" or facts.get("vocab_sha256") != vocab_sha256():
        return None
    return f"{sha}:ctx{int(facts['context_length'])}:regex-{library_versions()['regex']}"


def cut_warning(sentence: str, length: int, context: int) -> str | None:
    """What to say of a sentence `length` tokens long at a `context`-token text tower (None: it fits)."""
    if length <= context:
        return None
    shown = sentence if len(sentence) <= 60 else sentence[:59] + "…"
    return (
        f"sentence {shown!r} is {length} tokens long and is cut at the {context}-token context; the text tower "
        f"sees only its first {context - 2} tokens"
    )


@functools.lru_cache(maxsize=4)
def _tokenizer(context: int) -> ClipTokenizer:
    return ClipTokenizer(context_length=context)  # its vocabulary read once, not for every pair a page adds


def sentence_cut_warnings(manifest: dict, sentences: Sequence[str]) -> list[str]:
    """cut_warning of each sentence that a model folder's text tower (its context length) cuts."""
    context = int((manifest.get("text_encoder") or {}).get("context_length", DEFAULT_CONTEXT_LENGTH))
    _, lengths = _tokenizer(context).tokenize(list(sentences))
    return [w for s, n in zip(sentences, lengths) if (w := cut_warning(s, n, context)) is not None]


def warn_if_cut(sentence: str, length: int, context: int) -> None:
    """Says once per process and sentence that it is longer than the context, whether it was embedded now
    or found in the sentence cache."""
    warning = cut_warning(sentence, length, context)
    if warning is not None and sentence not in _warned_cut:
        _warned_cut.add(sentence)
        print(f"cookstate: warning: {warning}", file=sys.stderr)


def embed_through_cache(
    folder: str | Path,
    manifest: dict,
    threads: Callable[[], int | str],
    sentences: Sequence[str],
    cache: SentenceCache,
    into: dict[str, np.ndarray],
    use: TowerUse,
    precision: str = "fp32",
) -> EncoderChoice:
    """Puts each sentence's embedding into `into`: from the sentence cache (sentencecache.py) where it is
    there, else from the text tower, loaded only then (`threads()` read then) and dropped after. The tower's
    batches go into the cache as each is done, so an interrupt keeps every batch before it. The graph that
    embeds them is `precision`'s where it holds on this CPU (choose_text_tower); each graph has its own cache
    entries. Returns that choice."""
    from .tokenizer import clean_text  # ftfy and regex: only where a sentence is new to this process

    choice = choose_text_tower(folder, manifest, precision, threads())
    tower = tower_key(manifest, choice.file)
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
        return choice
    started, before = time.perf_counter(), use.tower_s
    encoder = TextEncoder(folder, manifest, threads(), choice)
    with _progress(len(todo) if len(todo) > TEXT_BATCH else 0) as bar:
        for first in range(0, len(todo), TEXT_BATCH):
            batch = todo[first : first + TEXT_BATCH]
            vectors, lengths = encoder.encode(batch)
            into.update(zip(batch, vectors))
            cache.store(tower, [(cleaned[s], n, v) for s, n, v in zip(batch, lengths, vectors)])
            use.embedded += len(batch)
            use.tower_s = before + time.perf_counter() - started
            bar.update(len(batch))
    return choice


def _progress(total: int):
    """A bar with an ETA on a terminal (tqdm leaves itself out where stderr is no TTY); none for one batch."""
    from tqdm import tqdm

    return tqdm(
        total=total, desc="cookstate: text tower", unit=" sentences", disable=None if total else True, file=sys.stderr
    )
