"""Exposure stacks for response estimation: checks, grey conversion, exposure window, sampling.

A stack is one static scene captured at several known exposure times. Estimating a response
and measuring how linear an inverse makes a stack both work on the same sample: a set of
pixel locations, each giving one grey level per exposure, kept only where that exposure left
the pixel clear of the black level and of saturation. Sharing the sample lets different
inverses be compared on equal terms.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from space.errors import CalibrationError

# Exposure window, as fractions of the span from the black level to the clip level: samples
# this close to either end are under- or over-exposed (noise is censored there, and the
# response's toe and shoulder carry little information).
UNDER_FRACTION = 0.01
OVER_FRACTION = 0.01
# The black level is this percentile of the shortest exposure (dark pixels sit on it).
BLACK_PERCENTILE = 0.1
# The brightest level counts as a clip when at least this fraction of the longest exposure's
# pixels sit on it.
CLIP_PIXEL_FRACTION = 1e-3
# Pixel locations are drawn evenly from this many brightness strata, so dark and bright parts of
# the scene are represented whatever its histogram.
STRATA = 64
DEFAULT_MAX_PIXELS = 20_000


@dataclass(frozen=True, eq=False)
class Stack:
    """A validated stack, sorted by exposure.

    ``frames``: (J, H, W) uint8 or uint16 grey levels; ``exposures_s``: (J,) seconds, increasing;
    ``bits``: 8 or 16, the container's depth.
    """

    frames: np.ndarray
    exposures_s: np.ndarray
    bits: int


@dataclass(frozen=True)
class ExposureWindow:
    """Grey levels bounding the well-exposed samples of a stack.

    ``black_level``: estimated level of zero light; ``floor_level``, ``clip_level``: darkest
    and brightest levels seen; ``clipped``: whether the brightest is a saturation pile-up. A
    sample is usable when ``low_level < level < high_level``.
    """

    black_level: float
    floor_level: int
    clip_level: int
    clipped: bool
    low_level: float
    high_level: float

    def usable(self, levels: np.ndarray) -> np.ndarray:
        """Boolean mask, same shape as ``levels``, of well-exposed samples."""
        return (levels > self.low_level) & (levels < self.high_level)

    def unclipped(self, levels: np.ndarray) -> np.ndarray:
        """Boolean mask of samples off the darkest level and below a saturation clip."""
        inside = levels > self.floor_level
        return inside & (levels < self.clip_level) if self.clipped else inside


@dataclass(frozen=True, eq=False)
class Samples:
    """Sampled pixel locations of a stack.

    ``levels``: (P, J) int64 grey levels of P locations at the J exposures; ``usable``: (P, J)
    bool, each row holding at least two usable samples; ``exposures_s``: (J,) seconds.
    """

    levels: np.ndarray
    usable: np.ndarray
    exposures_s: np.ndarray
    bits: int
    window: ExposureWindow


def _grey(image: object, index: int) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise CalibrationError(f"response stack: image {index} is not an array")
    if image.dtype not in (np.uint8, np.uint16):
        raise CalibrationError(
            f"response stack: image {index} has pixel type {image.dtype}, not uint8 or uint16"
        )
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    elif image.ndim != 2:
        raise CalibrationError(
            f"response stack: image {index} has shape {image.shape}, not grey or BGR(A)"
        )
    return image


def make_stack(images: Sequence[np.ndarray], exposures_s: Sequence[float]) -> Stack:
    """Check a stack and convert it to grey; raise :class:`CalibrationError` naming the fault."""
    exposures = np.asarray(exposures_s, dtype=np.float64).ravel()
    if len(images) != exposures.size:
        raise CalibrationError(
            f"response stack: {len(images)} images but {exposures.size} exposure times"
        )
    if exposures.size < 3:
        raise CalibrationError(
            f"response stack: {exposures.size} exposure(s), at least 3 distinct ones needed"
        )
    for j, t in enumerate(exposures):
        if not np.isfinite(t) or t <= 0:
            raise CalibrationError(f"response stack: exposure {j} is {t:g} s, not positive")
    order = np.argsort(exposures, kind="stable")
    sorted_t = exposures[order]
    same = np.flatnonzero(np.diff(sorted_t) <= 1e-9 * sorted_t[1:])
    if same.size:
        a, b = sorted(order[same[0] : same[0] + 2])
        raise CalibrationError(
            f"response stack: exposures {a} and {b} are both {sorted_t[same[0]]:g} s; "
            "each image needs its own exposure time"
        )
    greys = [_grey(image, j) for j, image in enumerate(images)]
    first = greys[0]
    for j, grey in enumerate(greys[1:], start=1):
        if grey.shape != first.shape or grey.dtype != first.dtype:
            raise CalibrationError(
                f"response stack: image {j} is {grey.shape[1]}x{grey.shape[0]} {grey.dtype}, "
                f"image 0 is {first.shape[1]}x{first.shape[0]} {first.dtype}"
            )
    frames = np.stack([greys[j] for j in order])
    return Stack(frames=frames, exposures_s=sorted_t, bits=8 * first.dtype.itemsize)


def exposure_window(stack: Stack) -> ExposureWindow:
    """Black level, clip level and the usable grey-level window, from the stack's own data."""
    black = float(np.percentile(stack.frames[0], BLACK_PERCENTILE))
    floor, clip = int(stack.frames.min()), int(stack.frames.max())
    longest = stack.frames[-1]
    # The container's top level is the converter's limit, a clip however few pixels reach it.
    clipped = clip == 2**stack.bits - 1 or bool(
        np.count_nonzero(longest == clip) >= CLIP_PIXEL_FRACTION * longest.size
    )
    span = max(clip - black, 0.0)
    low = black + UNDER_FRACTION * span
    high = clip - OVER_FRACTION * span if clipped else clip + 0.5
    return ExposureWindow(black, floor, clip, clipped, low, high)


def _quotas(counts: np.ndarray, total: int) -> np.ndarray:
    """Split ``total`` over strata as evenly as their ``counts`` allow (water filling)."""
    quotas = np.zeros_like(counts)
    left = total
    order = np.argsort(counts, kind="stable")
    for i, stratum in enumerate(order):
        quotas[stratum] = min(counts[stratum], left // (order.size - i))
        left -= quotas[stratum]
    return quotas


def sample_stack(
    stack: Stack,
    window: ExposureWindow,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    seed: int = 0,
) -> Samples:
    """Draw up to ``max_pixels`` locations with at least two usable samples, stratified by
    brightness (the sum of a location's grey levels over the stack)."""
    if max_pixels < 1:
        raise CalibrationError(f"response stack: max_samples is {max_pixels}, must be >= 1")
    flat = stack.frames.reshape(stack.frames.shape[0], -1)
    usable = window.usable(flat)
    eligible = np.flatnonzero(usable.sum(axis=0) >= 2)
    if eligible.size == 0:
        raise CalibrationError(
            f"response stack: no pixel is well exposed (grey level in "
            f"{window.low_level:.1f}..{window.high_level:.1f}) in two or more exposures"
        )
    key = flat[:, eligible].sum(axis=0, dtype=np.float64)
    span = max(float(key.max() - key.min()), 1e-9)
    stratum = np.minimum(((key - key.min()) / span * STRATA).astype(np.int64), STRATA - 1)
    rng = np.random.default_rng(seed)
    order = np.lexsort((rng.random(eligible.size), stratum))
    counts = np.bincount(stratum, minlength=STRATA)
    quotas = _quotas(counts, min(max_pixels, eligible.size))
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    rank = np.arange(eligible.size) - np.repeat(starts, counts)
    chosen = eligible[order[rank < np.repeat(quotas, counts)]]
    levels = flat[:, chosen].T.astype(np.int64)
    return Samples(
        levels=levels,
        usable=usable[:, chosen].T,
        exposures_s=stack.exposures_s,
        bits=stack.bits,
        window=window,
    )


def relative_deviations(
    table: np.ndarray, samples: Samples, min_value: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """How far a linearised stack is from proportional to exposure, sample by sample.

    ``table``: (2**bits,) inverse response, top level 1.0. Each usable sample ``g(M_pj)`` is
    compared with ``E t_j``, where ``E`` is the least-squares irradiance of location p from its
    *other* usable samples (so a sample's own noise neither pulls nor selects its reference).
    Samples whose own value ``g(M_pj)`` is below ``min_value`` (in the table's units; a cut on
    the observed level, which leaves the expected irradiance at each kept level unbiased) or
    whose reference is not positive are left out. Returns (N,) relative deviations
    ``g(M_pj) / (E t_j) - 1`` and their (N,) grey levels.
    """
    t = samples.exposures_s
    g = np.where(samples.usable, table[samples.levels], 0.0)
    tt = np.where(samples.usable, t * t, 0.0)
    s_tg = (g * t).sum(axis=1, keepdims=True) - g * t
    s_tt = tt.sum(axis=1, keepdims=True) - tt
    reference = np.where(s_tt > 0, s_tg / np.where(s_tt > 0, s_tt, 1.0), 0.0) * t
    scored = samples.usable & (g >= min_value) & (reference > 0)
    return g[scored] / reference[scored] - 1.0, samples.levels[scored]


def level_means(values: np.ndarray, levels: np.ndarray, window: ExposureWindow) -> np.ndarray:
    """Each of the (N,) ``values`` replaced by their mean over its grey-level bin.

    Bins are one level wide up to 256 bins over the usable window, wider beyond; averaging
    removes the noise and keeps what an inverse gets wrong at that level.
    """
    width = max(1.0, (window.high_level - window.low_level) / 256.0)
    bins = np.floor((levels - window.low_level) / width).astype(np.int64)
    bins -= bins.min(initial=0)
    count = np.bincount(bins)
    total = np.bincount(bins, weights=values)
    return (total / np.maximum(count, 1))[bins]
