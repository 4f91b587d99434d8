"""CLIP's byte-level BPE tokenizer without torch: the ids of ``open_clip.get_tokenizer("ViT-B-32")``.

That is open_clip's ``SimpleTokenizer`` with its default ``clean="lower"``, step for step, on the same
libraries open_clip uses, so with the same ftfy and regex versions the ids are equal on every input,
mojibake included:

1. clean: ``ftfy.fix_text`` (defaults), ``html.unescape`` twice, strip, whitespace runs to one space,
   lower-case;
2. pre-tokens: the ``regex`` pattern open_clip compiles (``_PRE_TOKEN``), case-insensitive;
3. byte-level BPE of each pre-token with the first 49152-256-2 merges of OpenAI's vocabulary file
   (``data/bpe_simple_vocab_16e6.txt.gz``, MIT licence, see ``data/LICENSE-clip-vocab.txt``);
   ``<start_of_text>`` / ``<end_of_text>`` written in the text become the special ids, as in open_clip;
4. ``[sot] + ids + [eot]``, cut to ``context_length`` with the last token forced to ``eot``, zero padded.

ftfy and regex decide the result, so their versions (``library_versions()``) are recorded with every
embedding the runtime makes.
"""

from __future__ import annotations

import gzip
import html
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import ftfy
import numpy as np
import regex

from ..base.files import sha256_file

DEFAULT_CONTEXT_LENGTH = 77
_N_MERGES = 49152 - 256 - 2  # merges CLIP uses: lines 1 .. 48894 of the vocabulary file
VOCAB_SIZE = 2 * 256 + _N_MERGES + 2  # bytes, bytes ending a word, the merges, <start_of_text> and <end_of_text>
_SOT = "<start_of_text>"
_EOT = "<end_of_text>"
_WORD_END = "</w>"
_CACHE_LIMIT = 200_000  # pre-tokens kept in the BPE cache before it is emptied, so memory stays bounded
_PRE_TOKEN = regex.compile(
    regex.escape(_SOT) + "|" + regex.escape(_EOT) + r"""|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""",
    regex.IGNORECASE,
)


def default_vocab_path() -> Path:
    """The vocabulary shipped with cookstate (``cookstate/runtime/data``)."""
    return Path(__file__).resolve().parents[1] / "data" / "bpe_simple_vocab_16e6.txt.gz"


def vocab_sha256(path: str | os.PathLike | None = None) -> str:
    """SHA-256 (hex) of the vocabulary file's bytes, the shipped one by default."""
    return sha256_file(default_vocab_path() if path is None else Path(path))


def library_versions() -> dict[str, str]:
    """Versions of the libraries whose behaviour the ids depend on."""
    return {"regex": regex.__version__, "ftfy": ftfy.__version__}


def clean_text(text: str) -> str:
    """open_clip's ``clean="lower"``, in its order."""
    text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
    return " ".join(text.split()).lower()


def _byte_alphabet() -> list[tuple[int, str]]:
    """GPT-2/CLIP's reversible map byte -> printable character, in vocabulary order.

    Printable Latin-1 bytes stand for themselves and come first; the 68 others (controls, space, NBSP,
    soft hyphen, ...) get U+0100, U+0101, ... in byte order and come after them.
    """
    printable = [*range(0x21, 0x7F), *range(0xA1, 0xAD), *range(0xAE, 0x100)]
    others = sorted(set(range(256)) - set(printable))
    return [(b, chr(b)) for b in printable] + [(b, chr(0x100 + i)) for i, b in enumerate(others)]


class ClipTokenizer:
    """``tokenizer(texts)`` -> ``int64`` ids of shape ``(N, context_length)``, as open_clip's tokenizer."""

    def __init__(self, vocab_path: str | os.PathLike | None = None, context_length: int = DEFAULT_CONTEXT_LENGTH):
        self.context_length = _check_context_length(context_length)
        self.vocab_path = default_vocab_path() if vocab_path is None else Path(vocab_path)
        with gzip.open(self.vocab_path, "rb") as fh:
            lines = fh.read().decode("utf-8").split("\n", _N_MERGES + 1)  # not the 200k lines CLIP leaves unused
        merges = [tuple(line.split()) for line in lines[1 : _N_MERGES + 1]]
        if len(merges) != _N_MERGES or any(len(m) != 2 for m in merges):
            raise ValueError(
                f"{self.vocab_path}: not a CLIP BPE merges file (expected {_N_MERGES} merge lines after the header)"
            )
        alphabet = _byte_alphabet()
        chars = [char for _, char in alphabet]
        self._byte_chars = [char for _, char in sorted(alphabet)]
        tokens = chars + [c + _WORD_END for c in chars] + ["".join(m) for m in merges] + [_SOT, _EOT]
        self._encoder = {token: index for index, token in enumerate(tokens)}  # a later duplicate wins, as there
        self._ranks = {pair: rank for rank, pair in enumerate(merges)}
        self.vocab_size = len(self._encoder)
        self.sot_token_id = self._encoder[_SOT]
        self.eot_token_id = self._encoder[_EOT]
        self._cache: dict[str, tuple[int, ...]] = {}
        self._reset_cache()

    def _reset_cache(self) -> None:
        self._cache.clear()
        self._cache[_SOT] = (self.sot_token_id,)
        self._cache[_EOT] = (self.eot_token_id,)

    def _bpe_ids(self, piece: str) -> tuple[int, ...]:
        symbols = [self._byte_chars[b] for b in piece.encode("utf-8")]
        symbols[-1] += _WORD_END
        ranks = self._ranks
        while len(symbols) > 1:
            best = min(zip(symbols, symbols[1:]), key=lambda pair: ranks.get(pair, _N_MERGES))
            if best not in ranks:
                break
            first, second = best
            merged, i = [], 0
            while i < len(symbols):
                if i + 1 < len(symbols) and symbols[i] == first and symbols[i + 1] == second:
                    merged.append(first + second)
                    i += 2
                else:
                    merged.append(symbols[i])
                    i += 1
            symbols = merged
        return tuple(self._encoder[s] for s in symbols)

    def encode(self, text: str) -> list[int]:
        """BPE ids of ``text`` (cleaned as open_clip does), without start/end tokens."""
        if not isinstance(text, str):
            raise TypeError(f"ClipTokenizer.encode expects a str, got {type(text).__name__}")
        ids: list[int] = []
        for piece in _PRE_TOKEN.findall(clean_text(text)):
            piece_ids = self._cache.get(piece)
            if piece_ids is None:
                piece_ids = self._bpe_ids(piece)
                if len(self._cache) >= _CACHE_LIMIT:
                    self._reset_cache()
                self._cache[piece] = piece_ids
            ids.extend(piece_ids)
        return ids

    def tokenize(self, texts: str | Sequence[str], context_length: int | None = None) -> tuple[np.ndarray, list[int]]:
        """The ids, and each text's length in tokens before the cut (start and end tokens included)."""
        length = self.context_length if context_length is None else _check_context_length(context_length)
        batch = _as_text_list(texts)
        ids = np.zeros((len(batch), length), dtype=np.int64)
        lengths = []
        for row, text in enumerate(batch):
            tokens = [self.sot_token_id, *self.encode(text), self.eot_token_id]
            lengths.append(len(tokens))
            if len(tokens) > length:
                tokens = tokens[:length]
                tokens[-1] = self.eot_token_id
            ids[row, : len(tokens)] = tokens
        return ids, lengths

    def __call__(self, texts: str | Sequence[str], context_length: int | None = None) -> np.ndarray:
        return self.tokenize(texts, context_length)[0]

    def __repr__(self) -> str:
        return f"ClipTokenizer(vocab_path={str(self.vocab_path)!r}, context_length={self.context_length})"


def _check_context_length(value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"context_length must be an int, got {type(value).__name__}")
    if value < 1:
        raise ValueError(f"context_length must be at least 1, got {value}")
    return int(value)


def _as_text_list(texts) -> list[str]:
    if isinstance(texts, str):
        return [texts]
    if isinstance(texts, (bytes, bytearray, memoryview)) or not isinstance(texts, Iterable):
        raise TypeError(f"texts must be str or a sequence of str, got {type(texts).__name__}")
    batch = list(texts)
    for index, text in enumerate(batch):
        if not isinstance(text, str):
            raise TypeError(f"texts[{index}] must be str, got {type(text).__name__}")
    return batch
