"""Reference inverses for a stack: OpenCV's Debevec and Robertson calibrations, and a linear one.

The peers are what a user of OpenCV would get on the same stack; the project's own curve is
scored beside them. A linear inverse ``g(M) = (M - black) / (top - black)`` is the model of a
machine-vision camera with its gamma off; its black level is measured (a dark frame's median)
or, without a dark frame, chosen as the level that makes the stack most linear.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import minimize_scalar

from space.calibration._response_pairs import pair_scores
from space.calibration._response_stack import ExposureWindow, Stack
from space.errors import CalibrationError

# OpenCV's Debevec solves a dense system by SVD over its pixel locations; beyond a few hundred
# it gains nothing but time.
DEBEVEC_MAX_PIXELS = 400
PEERS = ("debevec", "robertson")


def _monotone_unit(raw: np.ndarray, name: str) -> np.ndarray:
    table = np.maximum.accumulate(np.asarray(raw, dtype=np.float64).ravel())
    if not (np.all(np.isfinite(table)) and table[-1] > 0):
        raise CalibrationError(f"response stack: OpenCV's {name} gave no usable response")
    return table / table[-1]


def opencv_table(stack: Stack, method: str, pixels: int = DEBEVEC_MAX_PIXELS) -> np.ndarray:
    """OpenCV's ``method`` ("debevec" or "robertson") inverse on the grey stack, (256,), top
    level 1.0, made non-decreasing (neither model ensures it). 8-bit stacks only."""
    if stack.bits != 8:
        raise CalibrationError(
            f"response stack: method {method!r} takes 8-bit images only, these are {stack.bits}-bit"
        )
    exposures = stack.exposures_s.astype(np.float32)
    if method == "debevec":
        frames = [np.ascontiguousarray(frame) for frame in stack.frames]
        raw = cv2.createCalibrateDebevec(samples=pixels).process(frames, exposures)
        return _monotone_unit(raw, "Debevec")
    if method == "robertson":
        # OpenCV's Robertson takes three-channel frames (one channel crashes it); the grey
        # stack is given as three equal channels and one channel's curve kept.
        frames = [cv2.merge((frame, frame, frame)) for frame in stack.frames]
        raw = cv2.createCalibrateRobertson().process(frames, exposures)
        return _monotone_unit(np.asarray(raw)[:, 0, 0], "Robertson")
    raise CalibrationError(f"response: unknown OpenCV method {method!r}")


def linear_table(bits: int, black_level: float, saturation_level: int) -> np.ndarray:
    """``(M - black) / (saturation - black)``, 0 below the black level, 1 from saturation."""
    levels = np.arange(2**bits, dtype=np.float64)
    top = max(float(saturation_level), black_level + 1.0)
    return np.clip((levels - black_level) / (top - black_level), 0.0, 1.0)


def dark_level(dark: np.ndarray) -> float:
    """Black level measured on a dark frame (any shape, integer): its median grey level."""
    return float(np.median(dark))


def fitted_black_level(
    stack: Stack,
    window: ExposureWindow,
    histograms: list[np.ndarray],
    levels: np.ndarray,
) -> float:
    """The black level that makes a linear inverse fit ``stack`` best (median pair error)."""
    saturation = window.clip_level if window.clipped else 2**stack.bits - 1
    upper = float(levels[0]) - 1.0

    def score(black: float) -> float:
        table = linear_table(stack.bits, black, saturation)
        return pair_scores(table, histograms, levels, stack.exposures_s).overall

    lower = min(0.0, upper - 1.0)
    best = minimize_scalar(score, bounds=(lower, upper), method="bounded")
    return float(best.x)
