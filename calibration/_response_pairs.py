"""How linear an inverse response makes a stack, pair of exposures by pair of exposures.

For two consecutive exposures ``t_short < t_long`` of a static scene, a right inverse ``g``
gives ``g(M_long) / g(M_short) = t_long / t_short`` at every pixel. The score of a pair is the
median, over the pixels well exposed in both (grey 20..235 of 255, the same fraction of a
deeper container), of ``|log(g(M_long) / g(M_short)) - log(t_long / t_short)|``: a
dimensionless log error, 0 for a perfectly linearised stack, 0.01 for 1 % disagreement with
the exposure ratio. The overall score is the same median over every pair's pixels pooled.

The grey-level sums of equal levels are counted once per (short, long) level pair, so a whole
frame costs one 2-D histogram and any table is scored on every pixel of the stack.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

# Well exposed: grey 20..235 of 255 in both frames of a pair (scaled for deeper containers).
LOW_GREY_8 = 20
HIGH_GREY_8 = 235


@dataclass(frozen=True)
class PairScores:
    """``pairs``: (J-1,) median log error per consecutive pair (NaN where the pair has no
    well-exposed pixel); ``pixels``: (J-1,) pixels scored per pair; ``overall``: median over
    all pairs' pixels pooled."""

    pairs: tuple[float, ...]
    pixels: tuple[int, ...]
    overall: float

    def as_dict(self) -> dict[str, object]:
        return {
            "overall": self.overall,
            "pairs": [float(x) for x in self.pairs],
            "pixels": [int(n) for n in self.pixels],
        }


def grey_limits(bits: int) -> tuple[int, int]:
    """The well-exposed grey levels ``(low, high)``, inclusive, of a ``bits``-deep stack."""
    scale = (2**bits - 1) / 255.0
    return int(np.ceil(LOW_GREY_8 * scale)), int(np.floor(HIGH_GREY_8 * scale))


def pair_histograms(frames: np.ndarray, bits: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Counts of (short level, long level) over the well-exposed pixels of each consecutive
    pair of ``frames`` (J, H, W), sorted by exposure.

    Returns the (J-1) histograms, each (L, L) over the levels ``low..high`` of
    :func:`grey_limits`, and those (L,) levels. 16-bit stacks are binned to 1024 levels.
    """
    low, high = grey_limits(bits)
    step = max(1, int(np.ceil((high - low + 1) / 1024)))
    levels = np.arange(low, high + 1, step)
    size = levels.size
    histograms = []
    for short, long in itertools.pairwise(frames):
        a, b = short.ravel(), long.ravel()
        inside = (a >= low) & (a <= high) & (b >= low) & (b <= high)
        ia = np.minimum((a[inside].astype(np.int64) - low) // step, size - 1)
        ib = np.minimum((b[inside].astype(np.int64) - low) // step, size - 1)
        histograms.append(np.bincount(ia * size + ib, minlength=size * size).reshape(size, size))
    return histograms, levels


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    keep = weights > 0
    if not keep.any():
        return float("nan")
    values, weights = values[keep], weights[keep]
    order = np.argsort(values, kind="stable")
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def pair_scores(
    table: np.ndarray,
    histograms: list[np.ndarray],
    levels: np.ndarray,
    exposures_s: np.ndarray,
) -> PairScores:
    """Score an inverse ``table`` (2**bits,) on the pair histograms of one stack.

    Levels where the table is not positive cannot be linearised: their pixels count as an
    error of 10 (far beyond any real one), so a table that is 0 inside the window loses.
    """
    g = np.asarray(table, dtype=np.float64)[levels]
    with np.errstate(divide="ignore", invalid="ignore"):
        log_g = np.where(g > 0, np.log(np.where(g > 0, g, 1.0)), np.nan)
    pairs, pixels, pooled_values, pooled_weights = [], [], [], []
    for j, histogram in enumerate(histograms):
        ratio = float(np.log(exposures_s[j + 1] / exposures_s[j]))
        error = np.abs(log_g[None, :] - log_g[:, None] - ratio)
        error = np.where(np.isfinite(error), error, 10.0).ravel()
        weights = histogram.ravel().astype(np.float64)
        pairs.append(_weighted_median(error, weights))
        pixels.append(int(weights.sum()))
        pooled_values.append(error)
        pooled_weights.append(weights)
    overall = _weighted_median(np.concatenate(pooled_values), np.concatenate(pooled_weights))
    return PairScores(tuple(pairs), tuple(pixels), overall)
