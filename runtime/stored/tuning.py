"""`cookstate tune`: the weights of a prompt ensemble tuned on stored runs by CMA-ES (after arXiv 2403.08239).

refs = [Reference.load("runs/a", 31.5, text, candidates, "entire"), ...]
result = tune(refs, text, candidates, seed=0)          # CMA-ES from `cmaes`; Ctrl-C keeps the best so far
result.recognizer.save("boil-ensemble.json")

The objective (docs/designing.md says the same, with the choices made where the paper leaves one open): for each
reference j, with annotated time T_j over a recording of duration D_j, the weighted similarity
x_j(t) = sum_k wpos_k cos(img_t, pos_k) - sum_k wneg_k cos(img_t, neg_k) (the paper's e = sum_i w_i a_i) is
fitted by least squares with f(t) = c + h * sigmoid((t - m) / tau). The loss is

    J_j = |m - T_j| / D_j  +  rmse_j / h  +  tau / D_j          (h > 0; a fit that does not rise: J_j = 10)

(midpoint against the annotation, residual against the step's height, steepness), and the tuner minimises the
mean of J_j over the references it is given (D_opt). The fit takes (m, tau) from a fixed grid (FIT_MIDPOINTS
midpoints over the recording x FIT_WIDTHS widths) and (c, h) in closed form for each, on the series averaged
into at most FIT_POINTS bins: no iterative solver, so the fit cannot stall in a local minimum and one seed
gives the same weights to the bit.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..base.errors import CookstateError
from ..base.limits import DEFAULT_TUNE_GENERATIONS
from ..base.signals import uninterrupted
from ..method.ensemble import Ensemble, WeightedPair
from ..method.recognizer import Recognizer
from ..method.timeseries import DEFAULT_WINDOW, la_slope
from ..towers.prompts import PromptPair, prompt_label, unique_prompts
from ..towers.scoring import TextSide
from .embeddingfile import Embeddings
from .experiment import detection_diff
from .rescore import run_scores
from .weightedruns import calibrate_recognizer, recognizer_series

FIT_POINTS = 600  # the series is averaged into this many bins at most before the fit (5 min at 10 Hz: 0.5 s)
FIT_MIDPOINTS = 61
FIT_WIDTHS = (0.005, 0.01, 0.02, 0.04, 0.08, 0.16)  # tau, as a fraction of the recording's duration
NO_RISE = 10.0  # J of a reference whose best fit falls or is flat
DEFAULT_GENERATIONS = DEFAULT_TUNE_GENERATIONS  # in base.limits: the command line's help reads it, lightly


@dataclass
class Reference:
    """A stored run with its annotated time, its member cosines for one region scored once."""

    run: Embeddings
    annotated: float
    cos_pos: np.ndarray  # [sample, member] float64
    cos_neg: np.ndarray
    # the fit's linear algebra, done once here since binning, centring and projecting are linear in the weights:
    # z = [w_pos, w_neg] and the centred binned cosines Z = [bins(cos_pos), -bins(cos_neg)] [bin, 2 x member]
    projected: np.ndarray = field(repr=False)  # [grid, 2 x member] basis @ Z: z @ projected.T is each covariance
    gram: np.ndarray = field(repr=False)  # [2 x member, 2 x member] Z.T @ Z: z @ gram @ z is the sum of squares
    basis_norm: np.ndarray = field(repr=False)  # [grid] sum of squares of each centred sigmoid
    grid: np.ndarray = field(repr=False)  # [grid, 2] midpoint (s), width (s)
    bin_count: int = field(repr=False)
    logit_scale: float = 100.0

    @property
    def name(self) -> str:
        return str(self.run.folder)

    @classmethod
    def load(cls, run: Embeddings, annotated: float, text: TextSide, pairs: Sequence[PromptPair], region: str):
        if region not in run.regions:
            raise CookstateError(f"{run.folder} has no region {region!r} (it has {', '.join(run.regions)})")
        t = np.asarray(run.t, dtype=np.float64)
        if len(t) < 2 * DEFAULT_WINDOW:
            raise CookstateError(f"{run.folder} holds {len(t)} samples: too few to fit a step")
        if not t[0] <= annotated <= t[-1]:
            raise CookstateError(f"--at {run.folder}={annotated:g}: the run spans {t[0]:g} to {t[-1]:g} s")
        scores = run_scores(run, text, pairs)
        bins = np.minimum((np.arange(len(t)) * min(FIT_POINTS, len(t))) // len(t), FIT_POINTS - 1)
        counts = np.bincount(bins)
        centres = np.bincount(bins, weights=t) / counts
        duration = float(t[-1] - t[0])
        midpoints = np.linspace(t[0], t[-1], FIT_MIDPOINTS)
        grid = np.array([(m, f * duration) for m in midpoints for f in FIT_WIDTHS])
        sig = 1.0 / (1.0 + np.exp(-(centres[None, :] - grid[:, :1]) / grid[:, 1:]))
        sig -= sig.mean(axis=1, keepdims=True)
        r = run.regions.index(region)
        cos_pos = scores.cos_pos[:, r, :].astype(np.float64)
        cos_neg = scores.cos_neg[:, r, :].astype(np.float64)
        columns = np.concatenate([cos_pos, -cos_neg], axis=1)
        binned = np.stack([np.bincount(bins, weights=c) / counts for c in columns.T], axis=1)  # [bin, 2 x member]
        binned -= binned.mean(axis=0, keepdims=True)
        return cls(
            run,
            float(annotated),
            cos_pos,
            cos_neg,
            sig @ binned,
            binned.T @ binned,
            (sig**2).sum(axis=1),
            grid,
            len(counts),
            text.logit_scale,
        )

    @property
    def duration(self) -> float:
        return float(self.run.t[-1] - self.run.t[0])

    def losses(self, w_pos: np.ndarray, w_neg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """J and the fitted midpoint of each weight vector [population, member]."""
        z = np.concatenate([w_pos, w_neg], axis=1)  # [population, 2 x member]
        cov = z @ self.projected.T  # [population, grid]: each binned, centred series against each sigmoid
        height = cov / self.basis_norm
        squares = ((z @ self.gram) * z).sum(axis=1, keepdims=True)  # each binned, centred series' sum of squares
        rss = np.maximum(squares - cov * height, 0.0)
        rss = np.where(height > 0, rss, np.inf)
        best = np.argmin(rss, axis=1)
        rows = np.arange(len(z))
        h, residual = height[rows, best], rss[rows, best]
        midpoint, width = self.grid[best, 0], self.grid[best, 1]
        rmse = np.sqrt(residual / self.bin_count)
        loss = np.abs(midpoint - self.annotated) / self.duration + rmse / np.where(h > 0, h, 1) + width / self.duration
        return np.where(np.isfinite(residual), loss, NO_RISE), midpoint


def _weights(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """softmax of each half of CMA-ES's unconstrained vector: weights >= 0 summing to 1 on each side."""
    half = z.shape[-1] // 2
    out = []
    for part in (z[..., :half], z[..., half:]):
        e = np.exp(part - part.max(axis=-1, keepdims=True))
        out.append(e / e.sum(axis=-1, keepdims=True))
    return out[0], out[1]


def mean_loss(references: Sequence[Reference], w_pos: np.ndarray, w_neg: np.ndarray) -> np.ndarray:
    return np.mean([ref.losses(w_pos, w_neg)[0] for ref in references], axis=0)


def optimise(
    references: Sequence[Reference],
    members: int,
    seed: int,
    generations: int,
    log: Callable[[str], None] = print,
    stop: threading.Event | None = None,
) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """CMA-ES (cmaes.CMA) over 2 x members softmax logits; the best weights seen, their loss, and whether a
    Ctrl-C (or SIGTERM), or `stop` set from another thread (the lab page's Stop), stopped it early (the best so
    far is kept: the caller writes it)."""
    from cmaes import CMA

    optimiser = CMA(mean=np.zeros(2 * members), sigma=1.0, seed=seed)
    log(f"cookstate: CMA-ES over {2 * members} weights on {len(references)} references (seed {seed})")
    best_z, best = np.zeros(2 * members), math.inf
    try:
        for generation in range(generations):
            if stop is not None and stop.is_set():  # checked between generations: as a Ctrl-C there
                raise KeyboardInterrupt
            population = np.array([optimiser.ask() for _ in range(optimiser.population_size)])
            losses = mean_loss(references, *_weights(population))
            optimiser.tell(list(zip(population, losses.tolist())))
            k = int(np.argmin(losses))
            if losses[k] < best:
                best_z, best = population[k].copy(), float(losses[k])
            if optimiser.should_stop():
                break
    except KeyboardInterrupt:
        log(f"cookstate: interrupted at generation {generation + 1}: keeping the best weights so far (J={best:.4f})")
        w_pos, w_neg = _weights(best_z)
        return w_pos, w_neg, best, True
    w_pos, w_neg = _weights(best_z)
    return w_pos, w_neg, best, False


def ensemble_of(pairs: Sequence[PromptPair], w_pos: np.ndarray, w_neg: np.ndarray) -> Ensemble:
    # renormalised with fsum so each side sums to 1 to the last bit that float allows
    sp, sn = math.fsum(w_pos.tolist()), math.fsum(w_neg.tolist())
    return Ensemble(
        tuple(
            WeightedPair(p.name, p.positive, p.negative, float(wp) / sp, float(wn) / sn)
            for p, wp, wn in zip(pairs, w_pos.tolist(), w_neg.tolist())
        )
    )


@dataclass
class Tuned:
    recognizer: Recognizer
    loss: float
    interrupted: bool
    rows: list[dict]  # per recording: objective under the final weights, held-apart detection errors
    warnings: list[str]


def best_pair(references: Sequence[Reference], pairs: Sequence[PromptPair]) -> int:
    """select's rule: the pair whose worst LA slope across the references is steepest."""
    slopes = [
        min(la_slope(ref.run.t, _pair_p(ref, k)) for ref in references) for k in range(len(pairs))
    ]  # fmt: skip
    return int(np.argmax(slopes))


def _pair_p(ref: Reference, k: int) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-ref.logit_scale * (ref.cos_pos[:, k] - ref.cos_neg[:, k])))  # the pair's P(positive)


def _detect_held(
    held: Reference, opt: Sequence[Reference], text: TextSide, recognizer: Recognizer, window: int
) -> float | None:
    calibrated, _ = calibrate_recognizer(opt[0].run, text, recognizer, opt[0].annotated, window)
    series = recognizer_series(held.run, text, calibrated)
    return detection_diff(calibrated.detect(series.t, series.p_pos), held.annotated)


def tune(
    references: Sequence[Reference],
    text: TextSide,
    pairs: Sequence[PromptPair],
    region: str,
    seed: int = 0,
    generations: int = DEFAULT_GENERATIONS,
    window: int = DEFAULT_WINDOW,
    log: Callable[[str], None] = print,
    stop: threading.Event | None = None,
) -> Tuned:
    """Weights tuned on every reference (the file), calibrated on the first; then, where there are two or more,
    each reference held apart in turn (leave-one-recording-out): tuned on the others, calibrated on the first
    of them, detected on it, beside the best single pair (select's rule on the same others)."""
    pairs = [p for p in unique_prompts(pairs) if isinstance(p, PromptPair)]  # the columns the references scored
    if len(pairs) < 2:
        raise CookstateError("tune weighs two or more candidate pairs; --prompts names fewer")
    w_pos, w_neg, loss, interrupted = optimise(references, len(pairs), seed, generations, log, stop)
    box = references[0].run.meta.get("regions", {}).get(region)
    try:
        # The tuned weights, calibrated whole: a Ctrl-C here (CI saw one land in calibration, right after a
        # CMA-ES that converged) is held until the recogniser exists, then ends the held-apart checks below.
        with uninterrupted():
            probe = Recognizer(threshold=0.0, region=region, ensemble=ensemble_of(pairs, w_pos, w_neg), box=box,
                               window=window)  # fmt: skip
            recognizer, warnings = calibrate_recognizer(references[0].run, text, probe, references[0].annotated, window)
            per_ref = [ref.losses(w_pos[None, :], w_neg[None, :]) for ref in references]
            rows = [
                {"recording": ref.name, "annotated": ref.annotated, "objective": float(j[0]), "midpoint": float(m[0])}
                for ref, (j, m) in zip(references, per_ref)
            ]
        if len(references) > 1 and not interrupted:
            for number, held in enumerate(references):
                others = [ref for ref in references if ref is not held]
                hp, hn, _, stopped = optimise(others, len(pairs), seed, generations, log, stop)
                if stopped:
                    interrupted = True
                    break
                mine = Recognizer(threshold=0.0, region=region, ensemble=ensemble_of(pairs, hp, hn), box=box)
                k = best_pair(others, pairs)
                single = Recognizer(threshold=0.0, region=region, box=box, positive=pairs[k].positive,
                                    negative=pairs[k].negative, prompt=pairs[k].name)  # fmt: skip
                rows[number] |= {
                    "held_apart_diff": _detect_held(held, others, text, mine, window),
                    "best_pair": pairs[k].name,
                    "best_pair_diff": _detect_held(held, others, text, single, window),
                }
    except KeyboardInterrupt:  # between the held-apart tunes (each CMA-ES keeps its own Ctrl-C)
        log(f"cookstate: interrupted while recordings were held apart: keeping the best weights so far (J={loss:.4f})")
        interrupted = True
    return Tuned(recognizer, loss, interrupted, rows, warnings)


def load_references(
    runs: Sequence[str | Path], at: dict[str, float], text: TextSide, pairs: Sequence[PromptPair], region: str | None
) -> tuple[list[Reference], str]:
    """The stored runs, each with its --at time, the region (given, else the first run's first) scored once."""
    loaded = [Embeddings.load(run) for run in runs]
    for run in loaded:
        run.check_model(text.model_id, str(text.folder))
    region = region or loaded[0].regions[0]
    missing = [str(run) for run in runs if str(run) not in at]
    extra = [name for name in at if name not in [str(run) for run in runs]]
    if missing or extra:
        raise CookstateError(
            "give each RUN_DIR its annotated time, --at RUN_DIR=SECONDS"
            + (f"; none for {', '.join(missing)}" if missing else "")
            + (f"; --at names {', '.join(extra)}, which is no RUN_DIR given" if extra else "")
        )
    labels = [prompt_label(p) for p in pairs]
    if len(set(labels)) != len(labels):
        raise CookstateError("the candidates name a pair twice")
    return [Reference.load(run, at[str(name)], text, pairs, region) for run, name in zip(loaded, runs)], region
