"""A weighted prompt ensemble: many sentence pairs, one degree of change (after arXiv 2403.08239 / 2410.22707).

Each member k is a pair of sentences with a weight on its positive and on its negative sentence. The weights
of the positives sum to 1, as do the negatives' (all >= 0), and a sample's degree of change is

    P = sigmoid(logit_scale * (sum_k wpos_k * cos(img, pos_k)  -  sum_k wneg_k * cos(img, neg_k)))

which is the paper's e = sum_i w_i a_i (a_i the cosine to sentence i) with signed weights w_i = +wpos_k for a
positive sentence and -wneg_k for a negative one, put through the sigmoid a pair's softmax is: a single pair
with weight 1 on each of its sentences is its own P(positive). So its SMA, threshold, `calibrate` and detection
are a pair's, unchanged.

The cosines are the ones a Watcher (or `rescore`) scores already, one matrix product for every member pair; the
weighting then multiplies each cosine by its signed weight (element-wise in float64: each product correctly
rounded, whatever the shape of the array) and adds a sample's 2 x members products with math.fsum, whose sum
is correctly rounded too, so it does not depend on the order of the terms. A frame (one region's row) and a
stored run (every sample's row at once) therefore give the same value to the last bit, which a BLAS dot product
would not promise (it may sum in another order for another shape of array). One frame's weighting costs one
multiply and one fsum (a few microseconds), not a numpy operation per member.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass

import numpy as np

from ..base.errors import CookstateError
from ..base.files import check_known_keys, check_list, check_number, check_text
from ..towers.prompts import PromptPair

MEMBER_KEYS = ("prompt", "positive", "negative", "w_positive", "w_negative")
WEIGHT_SUM_TOLERANCE = 1e-9  # the weights of each side sum to 1 (written with repr: they read back exactly)


@dataclass(frozen=True)
class WeightedPair:
    prompt: str  # the candidate's name (CHANGE:STYLE), as `select` and `rescore` label it
    positive: str
    negative: str
    w_positive: float
    w_negative: float

    @property
    def pair(self) -> PromptPair:
        return PromptPair(self.prompt, self.positive, self.negative)


@dataclass(frozen=True)
class Ensemble:
    """The members of a weighted ensemble, checked once here: where a recogniser file holds one (its
    `ensemble` key), the ROS node's `~recognizers`, and what the tuner writes all come through from_json."""

    members: tuple[WeightedPair, ...]

    def __post_init__(self) -> None:
        if not self.members:
            raise CookstateError("an ensemble needs at least one member pair")
        names = [m.prompt for m in self.members]
        if len(set(names)) != len(names):
            raise CookstateError(f"an ensemble names each member once, got {names}")
        for side in ("w_positive", "w_negative"):
            weights = [getattr(m, side) for m in self.members]
            if any(w < 0 for w in weights) or not math.isclose(math.fsum(weights), 1.0, abs_tol=WEIGHT_SUM_TOLERANCE):
                raise CookstateError(
                    f"an ensemble's {side} weights must be >= 0 and sum to 1, got {weights} "
                    f"(sum {math.fsum(weights)!r})"
                )

    @classmethod
    def from_json(cls, value, where: str = "'ensemble'") -> "Ensemble":
        if isinstance(value, Ensemble):
            return value
        members = []
        for number, item in enumerate(check_list(value, f"{where} (a list of weighted pairs)")):
            at = f"{where}[{number}]"
            if not isinstance(item, dict):
                raise CookstateError(f"{at} must be an object with keys {', '.join(MEMBER_KEYS)}, got {item!r}")
            check_known_keys(item, at, MEMBER_KEYS)
            missing = [k for k in MEMBER_KEYS if k not in item]
            if missing:
                raise CookstateError(f"{at} lacks {', '.join(missing)}")
            members.append(
                WeightedPair(
                    check_text(item["prompt"], f"{at}.prompt"),
                    check_text(item["positive"], f"{at}.positive"),
                    check_text(item["negative"], f"{at}.negative"),
                    check_number(item["w_positive"], f"{at}.w_positive", minimum=0),
                    check_number(item["w_negative"], f"{at}.w_negative", minimum=0),
                )
            )
        try:
            return cls(tuple(members))
        except CookstateError as exc:
            raise CookstateError(f"{where}: {exc}") from None

    def to_json(self) -> list[dict]:
        return [{k: getattr(m, k) for k in MEMBER_KEYS} for m in self.members]

    @property
    def label(self) -> str:
        """Its name where no other is given: of its sentences and weights, so another ensemble has another."""
        digest = hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode("utf-8")).hexdigest()
        return f"ensemble:{digest[:12]}"

    @property
    def pairs(self) -> list[PromptPair]:
        """The member pairs to score (a Watcher scores them with its other prompts, in one matrix product)."""
        return [m.pair for m in self.members]

    @property
    def leading_positive(self) -> str:
        """The positive sentence with the largest weight: what an event says the state now is."""
        return max(self.members, key=lambda m: m.w_positive).positive

    @functools.cached_property
    def _signed_weights(self) -> np.ndarray:
        """[2 x members] float64: +w_positive of each member, then -w_negative of each (the paper's signed w_i)."""
        return np.array([m.w_positive for m in self.members] + [-m.w_negative for m in self.members], np.float64)

    def margins(self, cos_pos: np.ndarray, cos_neg: np.ndarray) -> list[float]:
        """sum_k wpos_k cos_pos[..., k] - sum_k wneg_k cos_neg[..., k] of each sample, flattened over the leading
        axes: float64 products, summed by math.fsum (see the module's docstring for why not a dot product). The
        last axis is the members, in `members` order."""
        both = np.concatenate([np.asarray(cos_pos, np.float64), np.asarray(cos_neg, np.float64)], axis=-1)
        products = both.reshape(-1, both.shape[-1]) * self._signed_weights
        return [math.fsum(row) for row in products.tolist()]

    def degrees(self, cos_pos: np.ndarray, cos_neg: np.ndarray, logit_scale: float) -> list[float]:
        """Each sample's degree of change (the sigmoid by math.exp, sample by sample: libm's, one rule for a frame
        and a run alike), for cosines [..., members] flattened over the leading axes."""
        scale = float(logit_scale)
        return [1.0 / (1.0 + math.exp(-scale * m)) for m in self.margins(cos_pos, cos_neg)]
