"""Fitting the inverse response to the exposure ratios of a stack, robustly, smoothness by CV.

A right inverse ``g`` makes ``log g(M_long) - log g(M_short) = log(t_long / t_short)`` at
every pixel of two exposures. This fit models ``h = log g`` as piecewise linear on knots
spread over the grey levels the stack exposes well, non-decreasing by construction
(``h_k = -sum_{i >= k} v_i`` with ``v >= 0``, ``h = 0`` at the top knot, so ``g(top) = 1``),
and minimises, over every pixel of every pair of exposures one and two steps apart, a robust
(L1-like: the error's median is what is asked of an inverse) loss of that log error plus a
curvature penalty ``lambda * sum (second difference of h)^2``.

Working on whole frames is cheap because equal (short, long) level pairs are pooled: each
pair of frames is one 2-D histogram of counts, and the residual of a cell is linear in ``v``,
so each reweighting step is one small non-negative least-squares problem. Pixels that moved or
blurred between exposures (traffic, people) land in cells far off the ridge and are
down-weighted by the robust loss instead of bending the curve.

The smoothness weight is chosen from the data: the pixels are split at random into folds, the
curve is fitted on all folds but one for each candidate weight, and the weight whose curves
give the smallest median log error on the held-out pixels is kept (a curve too stiff misses
the response's bends, one too loose follows JPEG's quantisation and noise).

Below the lowest knot ``g`` falls linearly to 0 at the black level; above the top knot (the
clip level) it stays 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.optimize import lsq_linear

from space.calibration._response_stack import ExposureWindow, Stack
from space.errors import CalibrationError

KNOTS = 64
SMOOTHING_GRID = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
FOLDS = 3
REWEIGHTS = 12
# The L1 loss is smoothed below this log error (a near-quadratic core for the solver).
L1_CORE = 0.005
# Frames this many steps apart (consecutive ones) are paired for the fit.
PAIR_STEPS = 1
# Pixel locations the fit uses at most (drawn at random from larger stacks).
RATIO_MAX_PIXELS = 250_000
# Levels binned for the fit's histograms (16-bit stacks are coarsened to this many).
MAX_BINS = 512


@dataclass(frozen=True, eq=False)
class RatioFit:
    """``table``: (2**bits,) inverse, non-decreasing, top level 1.0, 0 at and below
    ``black_level``; ``smoothing``: the curvature weight cross-validation chose;
    ``held_out``: the median held-out log error at that weight, per weight tried
    (``smoothing_scores``); ``knots``: grey levels of the knots; ``cells``/``pixels``:
    histogram cells and pixel pairs fitted."""

    table: np.ndarray
    black_level: float
    smoothing: float
    held_out: float
    smoothing_scores: tuple[tuple[float, float], ...]
    knots: np.ndarray
    cells: int
    pixels: int


@dataclass(frozen=True, eq=False)
class _Cells:
    """Pooled pixel pairs: (N,) log exposure ratio and count, and the sparse (N, K) rows
    giving each cell's ``h(long) - h(short)`` from the knot values ``h``."""

    design: sparse.csr_matrix
    log_ratio: np.ndarray
    count: np.ndarray


class _Model:
    """The knots, the hat basis on the level bins and the curvature penalty."""

    def __init__(self, window: ExposureWindow, bits: int) -> None:
        top = float(window.clip_level if window.clipped else 2**bits - 1)
        low = float(max(window.low_level, window.floor_level + 1.0))
        if not top - low >= 8:
            raise CalibrationError(
                f"response stack: well-exposed grey levels {low:.0f}..{top:.0f} are too few "
                "to fit a response"
            )
        self.bits, self.top, self.low = bits, top, low
        self.step = max(1, int(np.ceil((top - low + 1) / MAX_BINS)))
        self.bin_levels = np.arange(low, top + 1, self.step, dtype=np.float64)
        count = int(min(KNOTS, max(4, (top - low) // 4)))
        self.knots = np.linspace(low, top, count)
        self.hat = _hat(self.bin_levels, self.knots)  # (B, K)
        # h = -S v: knot k sums v over knots k..K-2 (v has K-1 entries, h at the top is 0).
        k = self.knots.size
        self.cumulative = -np.triu(np.ones((k, k - 1)), 0)
        second = np.diff(np.eye(k), n=2, axis=0)
        rough = second @ self.cumulative
        self.roughness = rough.T @ rough

    def bins(self, levels: np.ndarray) -> np.ndarray:
        return ((levels.astype(np.int64) - int(self.low)) // self.step).astype(np.int64)

    def table(self, v: np.ndarray, black_level: float) -> np.ndarray:
        levels = np.arange(2**self.bits, dtype=np.float64)
        h = self.cumulative @ v
        g = np.exp(np.interp(levels, self.knots, h))
        g[levels > self.top] = 1.0
        start = float(np.exp(h[0]))
        black = min(black_level, self.low - 1.0)
        below = levels < self.low
        g[below] = start * np.clip((levels[below] - black) / (self.low - black), 0.0, 1.0)
        return np.maximum.accumulate(g)


def _hat(levels: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """(N, K) linear-interpolation weights of ``levels`` on ``knots`` (clamped at the ends)."""
    x = np.clip(levels, knots[0], knots[-1])
    right = np.clip(np.searchsorted(knots, x, side="right"), 1, knots.size - 1)
    left = right - 1
    frac = (x - knots[left]) / (knots[right] - knots[left])
    weights = np.zeros((levels.size, knots.size))
    rows = np.arange(levels.size)
    weights[rows, left] = 1.0 - frac
    weights[rows, right] += frac
    return weights


def _cells(model: _Model, stack: Stack, window: ExposureWindow, mask: np.ndarray) -> _Cells:
    """Histogram cells of the pixels in ``mask`` (H*W,) over frame pairs up to PAIR_STEPS
    apart, both samples inside the model's levels and below the saturation window."""
    flat = stack.frames.reshape(stack.frames.shape[0], -1)[:, mask]
    size = model.bin_levels.size
    high = min(window.high_level, model.top + 0.5)
    usable = (flat >= model.low) & (flat < high)
    bins = np.minimum(model.bins(flat), size - 1)
    shorts, longs, ratios, counts = [], [], [], []
    count = flat.shape[0]
    for steps in range(1, PAIR_STEPS + 1):
        for j in range(count - steps):
            k = j + steps
            both = usable[j] & usable[k]
            if not both.any():
                continue
            hist = np.bincount(bins[j][both] * size + bins[k][both], minlength=size * size)
            cells = np.flatnonzero(hist)
            shorts.append(cells // size)
            longs.append(cells % size)
            ratios.append(np.full(cells.size, np.log(stack.exposures_s[k] / stack.exposures_s[j])))
            counts.append(hist[cells].astype(np.float64))
    if not shorts:
        raise CalibrationError(
            "response stack: no pixel is well exposed in two exposures; nothing to fit"
        )
    short, long = np.concatenate(shorts), np.concatenate(longs)
    design = sparse.csr_matrix(model.hat[long]) - sparse.csr_matrix(model.hat[short])
    return _Cells(design, np.concatenate(ratios), np.concatenate(counts))


def _fit(model: _Model, cells: _Cells, smoothing: float) -> np.ndarray:
    """The knot increments ``v`` (K-1,) minimising the robust loss on ``cells``."""
    design, cumulative = cells.design, model.cumulative
    total = float(cells.count.sum())
    penalty = smoothing * total * model.roughness / max(model.knots.size, 1)
    weights = cells.count.copy()
    v = np.zeros(cumulative.shape[1])
    for _ in range(REWEIGHTS):
        weighted = sparse.diags(weights) @ design
        normal = cumulative.T @ (design.T @ weighted).toarray() @ cumulative + penalty
        target = cumulative.T @ (weighted.T @ cells.log_ratio)
        v = _nonnegative(normal, target)
        residual = design @ (cumulative @ v) - cells.log_ratio
        weights = cells.count / np.maximum(np.abs(residual), L1_CORE)
    return v


def _nonnegative(normal: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Minimise ``v'Nv - 2 target'v`` over ``v >= 0``."""
    size = normal.shape[0]
    normal = normal + 1e-10 * np.trace(normal) / size * np.eye(size)
    factor = np.linalg.cholesky(normal)
    return lsq_linear(
        factor.T, np.linalg.solve(factor, target), bounds=(0.0, np.inf), method="bvls"
    ).x


def _median_error(model: _Model, cells: _Cells, v: np.ndarray) -> float:
    error = np.abs(cells.design @ (model.cumulative @ v) - cells.log_ratio)
    order = np.argsort(error, kind="stable")
    cumulative = np.cumsum(cells.count[order])
    return float(error[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def fit_ratio_response(stack: Stack, window: ExposureWindow, seed: int = 0) -> RatioFit:
    """Fit ``g`` to ``stack``'s exposure ratios; see the module docstring."""
    model = _Model(window, stack.bits)
    pixels = stack.frames[0].size
    fold = np.random.default_rng(seed).integers(0, FOLDS, size=pixels)
    held = [_cells(model, stack, window, fold == f) for f in range(FOLDS)]
    kept = [_cells(model, stack, window, fold != f) for f in range(FOLDS)]
    scores = []
    for smoothing in SMOOTHING_GRID:
        errors = [
            _median_error(model, held[f], _fit(model, kept[f], smoothing)) for f in range(FOLDS)
        ]
        scores.append((smoothing, float(np.mean(errors))))
    smoothing, held_out = min(scores, key=lambda item: item[1])
    everything = _cells(model, stack, window, np.ones(pixels, dtype=bool))
    v = _fit(model, everything, smoothing)
    return RatioFit(
        table=model.table(v, window.black_level),
        black_level=float(min(window.black_level, model.low - 1.0)),
        smoothing=smoothing,
        held_out=held_out,
        smoothing_scores=tuple(scores),
        knots=model.knots,
        cells=int(everything.count.size),
        pixels=int(everything.count.sum()),
    )
