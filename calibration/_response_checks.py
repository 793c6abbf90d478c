"""Stacks a response cannot be estimated from, each found before fitting and named.

- exposures too close together: the stack's longest exposure must be at least
  ``MIN_SPAN`` times its shortest, or no grey level is seen at two well-separated exposures;
- a frame all saturated or all dark: fewer than ``MIN_USABLE_FRACTION`` of its pixels
  between the darkest and the clipped level;
- frames that do not register (a hand-held camera, or a scene that moved as a whole): two
  consecutive frames shifted by more than ``MAX_SHIFT_PX`` against each other, measured by
  phase correlation of their log-gradient images (which do not change with exposure), where
  the correlation has a clear peak;
- a moving scene: after the fit, more than ``MAX_OUTLIER_FRACTION`` of a pair's well-exposed
  pixels are further than ``OUTLIER_LOG_ERROR`` from the pair's median log ratio.

Each raises :class:`CalibrationError` with one line naming the frames and why.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import cv2
import numpy as np

from space.calibration._response_stack import ExposureWindow, Stack
from space.errors import CalibrationError

MIN_SPAN = 2.0
MIN_USABLE_FRACTION = 0.005
MAX_SHIFT_PX = 2.0
# A phase-correlation peak below this height is no measurement: a scene without edges (a smooth
# gradient) or a small noisy frame gives peaks up to 0.35 at random shifts, while the pairs of
# a real stack give 0.4-0.9, moved or not (a hand-held stack's shifted pairs 0.79 and 0.89).
# Such a pair is not judged.
MIN_PEAK = 0.5
REGISTER_SIDE_PX = 720
MAX_OUTLIER_FRACTION = 0.25
OUTLIER_LOG_ERROR = 0.3


def _name(names: Sequence[str], j: int, stack: Stack) -> str:
    label = names[j] if j < len(names) else f"frame {j}"
    return f"{label} ({stack.exposures_s[j]:g} s)"


def check_span(stack: Stack, names: Sequence[str]) -> None:
    span = float(stack.exposures_s[-1] / stack.exposures_s[0])
    if span < MIN_SPAN:
        raise CalibrationError(
            f"response stack: exposures {_name(names, 0, stack)} to "
            f"{_name(names, len(stack.exposures_s) - 1, stack)} span only {span:.2f}x; "
            f"at least {MIN_SPAN:g}x is needed to see the response's range"
        )


def check_exposed(stack: Stack, window: ExposureWindow, names: Sequence[str]) -> None:
    for j, frame in enumerate(stack.frames):
        inside = window.unclipped(frame) & (frame > window.floor_level)
        if np.count_nonzero(inside) < MIN_USABLE_FRACTION * frame.size:
            bright = float(np.median(frame)) > 0.5 * (2**stack.bits - 1)
            state = "saturated" if bright else "dark"
            raise CalibrationError(
                f"response stack: {_name(names, j, stack)} is all {state} (fewer than "
                f"{100 * MIN_USABLE_FRACTION:g} % of its pixels between grey "
                f"{window.floor_level} and {window.clip_level})"
            )


def _edges(frame: np.ndarray) -> np.ndarray:
    log = np.log1p(frame.astype(np.float32))
    gx = cv2.Sobel(log, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(log, cv2.CV_32F, 0, 1)
    magnitude = np.sqrt(gx * gx + gy * gy)
    return magnitude / max(float(magnitude.mean()), 1e-9)


def frame_shifts(stack: Stack) -> list[tuple[float, float, float]]:
    """(dx, dy, peak): shift in pixels of each frame against the one before it and the
    height of the correlation peak (0..1), (J-1) pairs. Large frames are correlated halved
    (to at most ``REGISTER_SIDE_PX`` a side), the shifts given in full-size pixels."""
    frames, scale = list(stack.frames), 1
    while max(frames[0].shape) > REGISTER_SIDE_PX:
        frames, scale = [cv2.pyrDown(frame) for frame in frames], 2 * scale
    window = cv2.createHanningWindow(frames[0].shape[::-1], cv2.CV_32F)
    edges = [_edges(frame) for frame in frames]
    shifts = []
    for a, b in itertools.pairwise(edges):
        (dx, dy), peak = cv2.phaseCorrelate(a, b, window)
        shifts.append((scale * float(dx), scale * float(dy), float(peak)))
    return shifts


def check_registered(stack: Stack, names: Sequence[str]) -> None:
    for j, (dx, dy, peak) in enumerate(frame_shifts(stack)):
        if peak >= MIN_PEAK and np.hypot(dx, dy) > MAX_SHIFT_PX:
            raise CalibrationError(
                f"response stack: {_name(names, j, stack)} and {_name(names, j + 1, stack)} "
                f"do not register (shifted by {dx:+.1f}, {dy:+.1f} px); a stack needs a fixed "
                "camera and a still scene"
            )


def check_still(table: np.ndarray, stack: Stack, low: int, high: int, names: Sequence[str]) -> None:
    """Raise when the fitted ``table`` leaves too many pixels of a pair off the ratio."""
    with np.errstate(divide="ignore"):
        log_g = np.log(np.maximum(np.asarray(table, dtype=np.float64), 1e-300))
    for j in range(len(stack.exposures_s) - 1):
        a, b = stack.frames[j], stack.frames[j + 1]
        both = (a >= low) & (a <= high) & (b >= low) & (b <= high)
        count = np.count_nonzero(both)
        if count == 0:
            continue
        ratio = np.log(stack.exposures_s[j + 1] / stack.exposures_s[j])
        error = log_g[b[both]] - log_g[a[both]] - ratio
        # Off the pair's own median: an exposure time a little off (a fast shutter) shifts
        # every pixel alike; what moved scatters.
        error = np.abs(error - np.median(error))
        share = np.count_nonzero(error > OUTLIER_LOG_ERROR) / count
        if share > MAX_OUTLIER_FRACTION:
            raise CalibrationError(
                f"response stack: {_name(names, j, stack)} and {_name(names, j + 1, stack)} "
                f"disagree at {100 * share:.0f} % of their well-exposed pixels (the scene "
                "moved between them, or the camera did)"
            )
