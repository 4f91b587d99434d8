"""The torch-free text tower: CLIP's BPE tokenizer + the exported ONNX text encoder."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import CookstateError
from .manifest import verify_files
from .session import make_session


class TextEncoder:
    def __init__(self, folder: str | Path, manifest: dict, threads: int):
        from .tokenizer import ClipTokenizer, vocab_sha256

        facts = manifest.get("text_encoder")
        if not facts:
            raise CookstateError(
                f"{folder} has no text encoder, so it cannot embed new sentences; export it again with "
                "--text-encoder, or add the sentences to a prompt file and pass --prompts at export"
            )
        if facts.get("tokenizer") != "clip-bpe" or facts.get("vocab_sha256") != vocab_sha256():
            raise CookstateError(f"{folder}: its text encoder expects another tokenizer than cookstate's CLIP BPE")
        verify_files(folder, manifest, [facts["file"]])
        self.tokenizer = ClipTokenizer(context_length=int(facts["context_length"]))
        self._session = make_session(Path(folder) / facts["file"], threads)
        self._input_name = self._session.get_inputs()[0].name

    def __call__(self, sentences: Sequence[str]) -> np.ndarray:
        """L2-normalised embeddings (N, D) of the sentences, as open_clip's encode_text gives them."""
        for sentence in sentences:
            if not isinstance(sentence, str) or not sentence.strip():
                raise CookstateError(f"a prompt sentence must be non-empty text, got {sentence!r}")
        tokens = self.tokenizer(list(sentences)).astype(np.int64)
        return self._session.run(None, {self._input_name: tokens})[0].astype(np.float32)
