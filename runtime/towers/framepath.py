"""The frame path: crop -> open_clip preprocessing -> one batched ONNX encode -> cosine -> softmax.

model = Model("models/vit-b-32", precision="int8")  # threads="auto": measured at start-up, judged when paced
scores = model.score(frame_bgr, regions=[Region("entire", 80, 40, 400, 360)], prompts=["vaporization:b"])
scores.p_pos[region_index, prompt_index]
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..base.errors import CookstateError
from ..base.files import check_int
from ..frames.ticks import check_rate
from .imageencoder import choose_image_encoder, open_image_encoder
from .manifest import read_manifest, verify_files
from .ortsession import DEFAULT_THREADS, check_threads
from .preprocess import Preprocessor, Region, full_region
from .prompts import PromptPair
from .scoring import FrameScores, TextSide, degree_of_change  # noqa: F401 (degree_of_change: public here too)
from .threadjudge import Pace, ThreadSwitch

PRECISIONS = ("fp32", "int8")


def _check_precision(folder: Path, manifest: dict, precision: str) -> None:
    if precision not in PRECISIONS:
        raise CookstateError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision not in manifest["image_encoder"]:
        raise CookstateError(f"{folder} has no {precision} image encoder; export with --quantize int8 to add one")


def encoder_that_runs(folder: str | Path, precision: str = "fp32", require_int8: bool = False) -> dict:
    """The image encoder a Model of `folder` at `precision` runs on this CPU (its encoder_record()), known without
    loading one: the int8 verdict is this CPU kind's cached one, or measured once. A driver that encodes nothing
    itself (encode, evaluate) compares it with a stored run's, as a Model's caller does."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    _check_precision(folder, manifest, precision)
    preprocess = Preprocessor(manifest["preprocess"])
    return choose_image_encoder(folder, manifest, precision, preprocess, require_int8).record()


class Model:
    """An exported model folder, verified and ready to score frames; load once, call per frame."""

    def __init__(
        self,
        folder: str | Path,
        precision: str = "fp32",
        threads: int | str = DEFAULT_THREADS,
        require_int8: bool = False,
    ):
        """`precision` is what is asked for (the key stored runs are reused by); `encoder_record()` says what
        runs. An int8 encoder is checked on this CPU first (imageencoder.py): where it is not accurate here,
        the fp32 graph runs, with one warning, or `require_int8` refuses."""
        check_threads(threads)  # before the files are hashed, so a bad value costs nothing
        self.folder = Path(folder)
        self.manifest = read_manifest(self.folder)
        _check_precision(self.folder, self.manifest, precision)
        self.precision = precision
        verify_files(self.folder, self.manifest, [entry["file"] for entry in self.manifest["prompt_sets"].values()])
        self.text = TextSide(self.folder, self.manifest, lambda: self.threads)
        self.model_id = self.text.model_id
        self.logit_scale = self.text.logit_scale
        self.semantic = self.text.semantic
        self.preprocess = Preprocessor(self.manifest["preprocess"])
        side = self.preprocess.size  # "auto" times this probe, one crop's shape, at start-up
        probe = np.random.default_rng(0).standard_normal((1, 3, side, side)).astype(np.float32)
        self._encoder, self.encoder = open_image_encoder(
            self.folder, self.manifest, precision, threads, probe, self.preprocess, require_int8
        )
        self._encoding = threading.Lock()  # see encode()

    def encoder_record(self) -> dict:
        """The image encoder that runs (precision, file), what was asked for, and why: run.json's "encoder"."""
        return self.encoder.record()

    # -- threads ---------------------------------------------------------------------------------
    @property
    def threads(self) -> int:
        """onnxruntime threads of the image encoder now (what "auto" chose, or the fixed count)."""
        return self._encoder.threads

    @property
    def thread_setting(self) -> int | str:
        return self._encoder.setting

    @property
    def threads_reason(self) -> str:
        """Why the image encoder runs at its count now (run.json's threads_reason)."""
        return self._encoder.reason

    def thread_record(self) -> dict:
        """threads, threads_reason and thread_switches, as run.json holds them."""
        return {
            "threads": self.threads,
            "threads_reason": self.threads_reason,
            "thread_switches": [switch.record() for switch in self._encoder.switches],
        }

    def retune(self) -> int:
        """With threads="auto": measures 1 and 2 threads again on the last frame's batch and keeps the
        faster by session.pick_threads (blocking, 0.3-2 s); the count in use. Fixed counts: nothing changes."""
        return self._encoder.retune()

    def pace(self, rate_hz: float | None, crops: int = 1) -> int:
        """For a live loop: samples come `rate_hz` times a second (None: as fast as they can), each scoring
        `crops` regions. With "auto", it starts with the fewest threads whose start-up timings look able to
        hold the pace, and `sample_took` judges them on the real samples (session.PacedJudge); the count in
        use. Fixed counts: nothing changes."""
        if rate_hz is None:
            return self._encoder.pace(None)
        return self._encoder.pace(Pace(check_rate(rate_hz, "the pace's rate"), check_int(crops, "crops", minimum=1)))

    def sample_took(self, seconds: float, say: Callable[[str], None] | None = None) -> ThreadSwitch | None:
        """For a paced loop, after each sample: its work (frame in, results out) took `seconds`; longer than a
        tick is late. With "auto" this judges the thread count, may time the other count once in what is left
        of the tick, and says a switch through `say` (default: stderr). The switch made, if any."""
        with self._encoding:  # a trial encode reads the batch the last encode left in the preprocessor
            return self._encoder.sample_took(seconds, say)

    @property
    def _session(self):  # the benchmarks' stage breakdown times the raw session
        return self._encoder.session

    @property
    def _input_name(self) -> str:
        return self._encoder.input_name

    # -- prompts: the text side (textside.py), which a stored run is rescored with alone -----------
    @property
    def prompt_names(self) -> list[str]:
        return self.text.prompt_names

    def prompt_sentences(self, name: str) -> PromptPair:
        return self.text.prompt_sentences(name)

    def adhoc_pair(self, positive: str, negative: str) -> PromptPair:
        """A prompt made of sentences given at run time, embedded by the ONNX text tower."""
        return self.text.adhoc_pair(positive, negative)

    def embed_sentences(self, sentences: Sequence[str]) -> np.ndarray:
        return self.text.embed_sentences(sentences)

    def prompt_matrix(self, prompts: Sequence[str | PromptPair]) -> np.ndarray:
        return self.text.prompt_matrix(prompts)

    # -- the frame path --------------------------------------------------------------------------
    def encode(self, frame_bgr: np.ndarray, regions: Sequence[Region]) -> np.ndarray:
        """L2-normalised image embeddings (N_regions, D), one batched ONNX call. Safe to call from several
        threads: one encode at a time (the preprocessor fills one batch buffer, and a second concurrent call
        would only wait for the cores the first one uses)."""
        with self._encoding:
            return self._encoder.run(self.preprocess(frame_bgr, list(regions)))

    def score(
        self,
        frame_bgr: np.ndarray,
        regions: Sequence[Region] | None = None,
        prompts: Sequence[str | PromptPair] = (),
    ) -> FrameScores:
        self.prompt_matrix(prompts)  # before the encode, so a wrong prompt costs nothing
        if regions is None:
            regions = [full_region(frame_bgr.shape[1], frame_bgr.shape[0])]
        return self.text.score_embeddings(self.encode(frame_bgr, regions), [r.name for r in regions], prompts)

    def score_embeddings(self, embeddings, prompts: Sequence[str | PromptPair], region_names=None) -> FrameScores:
        """Scores of image embeddings already computed: a stored run's (`Embeddings`: [sample, region,
        prompt], bit-identical to what `run` wrote), or an array from `encode` with its region names."""
        if region_names is None:
            embeddings.check_model(self.model_id, str(self.folder))
            embeddings, region_names = embeddings.array, embeddings.regions
        return self.text.score_embeddings(embeddings, region_names, prompts)
