"""Inverse camera response from an exposure stack, and how linear an inverse makes a stack.

Radiometry needs grey levels turned back into relative irradiance. Given one static scene at
several known exposure times, :func:`estimate_inverse_response` recovers the inverse response
``g`` as a :class:`space.response.InverseResponse` table (one value per grey level, pedestal
removed, top level 1.0), by one of two methods:

- ``"spline"``: a smooth monotone model (non-negative combination of integrated cubic
  B-splines) with a black-level pedestal, fitted to the well-exposed samples by least squares
  in grey levels (:mod:`space.calibration._response_fit`);
- ``"debevec"``: OpenCV's Debevec–Malik calibration (8-bit only), wrapped to the same output
  so the two can be compared on one stack.

:func:`linearity_error` scores any inverse on a stack: each well-exposed linearised sample is
compared with its pixel's irradiance times the exposure, the relative deviations are averaged
per grey level (so sensor noise cancels and the inverse's own error remains), and their RMS is
the score.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from space.calibration._response_fit import fit_monotone_spline
from space.calibration._response_stack import (
    DEFAULT_MAX_PIXELS,
    Samples,
    Stack,
    exposure_window,
    level_means,
    make_stack,
    relative_deviations,
    sample_stack,
)
from space.errors import CalibrationError
from space.frames import read_frame_folder
from space.response import InverseResponse

METHODS = ("spline", "debevec")
# OpenCV's Debevec solves a dense system by SVD over its pixel locations; beyond a few hundred
# it gains nothing but time.
DEBEVEC_MAX_PIXELS = 400
# Scoring leaves out samples whose linearised value is below this fraction of full scale: there
# quantisation and noise, not the inverse, decide the ratios.
SCORE_MIN_IRRADIANCE = 0.02


@dataclass(frozen=True, eq=False)
class ResponseFit:
    """An estimated inverse response and the figures that describe the fit.

    ``pedestal``: the black-level offset removed from the table, in the table's units (the
    table reads ``-pedestal`` at grey level 0; 0 for Debevec, whose model has none).
    ``black_level``: grey level where the table crosses 0 (None for Debevec).
    ``residual_rms``: RMS relative deviation of the linearised stack from proportional to
    exposure, sample by sample (sensor noise included), dimensionless.
    ``linearity``: the same deviations averaged per grey level before the RMS, i.e.
    :func:`linearity_error` on this stack: the inverse's own systematic error.
    ``scored``: samples those two figures pool. ``samples``/``pixels``: (pixel, exposure)
    samples and pixel locations the method fitted (Debevec: its grid, all exposures).
    ``exposure_offset_s``: actual minus commanded exposure time as the spline fit found it
    (0 for Debevec, which assumes none); the two scores use commanded time plus this offset.
    ``residual_levels``: the spline fit's RMS residual in grey levels (None for Debevec).
    ``low_level``/``high_level``: the exposure window, in grey levels; ``saturation_level``
    is in ``response``.
    """

    response: InverseResponse
    method: str
    pedestal: float
    residual_rms: float
    linearity: float
    scored: int
    samples: int
    pixels: int
    black_level: float | None
    exposure_offset_s: float
    residual_levels: float | None
    low_level: float
    high_level: float
    exposures_s: tuple[float, ...]

    def summary(self) -> dict[str, object]:
        """The scalar figures (no table), for reports and calibration files."""
        return {
            "method": self.method,
            "bits": self.response.bits,
            "saturation_level": self.response.saturation_level,
            "pedestal": self.pedestal,
            "black_level": self.black_level,
            "exposure_offset_s": self.exposure_offset_s,
            "residual_rms": self.residual_rms,
            "linearity": self.linearity,
            "residual_levels": self.residual_levels,
            "scored": self.scored,
            "samples": self.samples,
            "pixels": self.pixels,
            "low_level": self.low_level,
            "high_level": self.high_level,
            "exposures_s": list(self.exposures_s),
        }


def _debevec_table(stack: Stack, pixels: int) -> np.ndarray:
    """OpenCV Debevec inverse, top level 1.0, made non-decreasing (its model does not ensure it)."""
    if stack.bits != 8:
        raise CalibrationError(
            f"response stack: method 'debevec' takes 8-bit images only, these are {stack.bits}-bit"
        )
    calibrate = cv2.createCalibrateDebevec(samples=pixels)
    frames = [np.ascontiguousarray(frame) for frame in stack.frames]
    raw = calibrate.process(frames, stack.exposures_s.astype(np.float32)).astype(np.float64)
    table = np.maximum.accumulate(raw.ravel())
    if not (np.all(np.isfinite(table)) and table[-1] > 0):
        raise CalibrationError("response stack: OpenCV's Debevec gave no usable response")
    return table / table[-1]


def _scored_samples(
    response: InverseResponse, stack: Stack, offset_s: float, max_samples: int, seed: int
) -> Samples:
    if response.bits != stack.bits:
        raise CalibrationError(
            f"response: a {response.bits}-bit table cannot score a {stack.bits}-bit stack"
        )
    window = exposure_window(stack)
    if response.saturation_level < window.high_level:
        window = replace(window, high_level=float(response.saturation_level))
    samples = sample_stack(stack, window, max_samples, seed)
    return replace(samples, exposures_s=samples.exposures_s + offset_s)


def _scores(response: InverseResponse, samples: Samples) -> tuple[float, float, int]:
    """(residual RMS, linearity, samples scored) of ``response`` on ``samples``."""
    deviations, levels = relative_deviations(response.inverse, samples, SCORE_MIN_IRRADIANCE)
    if deviations.size == 0:
        raise CalibrationError(
            "response stack: no well-exposed samples above "
            f"{SCORE_MIN_IRRADIANCE:g} of full scale to score linearity on"
        )
    means = level_means(deviations, levels, samples.window)
    rms = float(np.sqrt(np.mean(deviations * deviations)))
    return rms, float(np.sqrt(np.mean(means * means))), int(deviations.size)


def estimate_inverse_response(
    images: Sequence[np.ndarray],
    exposures_s: Sequence[float],
    *,
    method: str = "spline",
    max_samples: int = DEFAULT_MAX_PIXELS,
    seed: int = 0,
) -> ResponseFit:
    """Estimate the inverse response from a stack of one static scene.

    ``images``: J >= 3 arrays, (H, W) grey or (H, W, 3|4) BGR(A), all uint8 or all uint16 and
    of one size; ``exposures_s``: (J,) distinct positive exposure times in seconds.
    ``max_samples``: pixel locations drawn (stratified by brightness, reproducible by
    ``seed``), each giving up to J samples; Debevec fits at most ``DEBEVEC_MAX_PIXELS``
    locations of its own grid. Raises :class:`CalibrationError` for bad input or a stack with
    no usable pixels.
    """
    if method not in METHODS:
        raise CalibrationError(f"response: unknown method {method!r} (choose {', '.join(METHODS)})")
    stack = make_stack(images, exposures_s)
    window = exposure_window(stack)
    samples = sample_stack(stack, window, max_samples, seed)
    saturation = window.clip_level if window.clipped else -1
    if method == "spline":
        fit = fit_monotone_spline(samples)
        response = InverseResponse(stack.bits, fit.table, saturation)
        pedestal, black, residual_levels = fit.pedestal, fit.black_level, fit.residual_levels
        fitted, pixels, offset = fit.samples, fit.pixels, fit.exposure_offset_s
    else:
        pixels = min(max_samples, DEBEVEC_MAX_PIXELS)
        response = InverseResponse(stack.bits, _debevec_table(stack, pixels), saturation)
        pedestal, black, residual_levels, offset = 0.0, None, None, 0.0
        fitted = pixels * len(stack.exposures_s)
    scoring = _scored_samples(response, stack, offset, max_samples, seed)
    rms, linearity, scored = _scores(response, scoring)
    return ResponseFit(
        response=response,
        method=method,
        pedestal=pedestal,
        residual_rms=rms,
        linearity=linearity,
        scored=scored,
        samples=fitted,
        pixels=pixels,
        black_level=black,
        exposure_offset_s=offset,
        residual_levels=residual_levels,
        low_level=window.low_level,
        high_level=window.high_level,
        exposures_s=tuple(float(t) for t in stack.exposures_s),
    )


def linearity_error(
    response: InverseResponse,
    images: Sequence[np.ndarray],
    exposures_s: Sequence[float],
    *,
    exposure_offset_s: float = 0.0,
    max_samples: int = DEFAULT_MAX_PIXELS,
    seed: int = 0,
) -> float:
    """How far ``response`` leaves a stack from proportional to exposure: an RMS relative
    deviation, dimensionless, 0 when perfectly linear.

    Pixel locations are sampled as by :func:`estimate_inverse_response`; of each, the
    well-exposed samples below the table's saturation level and at least
    ``SCORE_MIN_IRRADIANCE`` of full scale are scored. Each sample ``g(M_pj)`` is compared with
    ``E_p (t_j + exposure_offset_s)``, ``E_p`` the least-squares irradiance from the location's
    other samples; the relative deviations are averaged per grey level (which cancels sensor
    noise and keeps the inverse's error) and the RMS is taken over all scored samples.
    """
    stack = make_stack(images, exposures_s)
    if not np.isfinite(exposure_offset_s) or exposure_offset_s <= -stack.exposures_s[0]:
        raise CalibrationError(
            f"response: exposure offset {exposure_offset_s:g} s leaves the shortest exposure "
            f"({stack.exposures_s[0]:g} s) not positive"
        )
    scoring = _scored_samples(response, stack, exposure_offset_s, max_samples, seed)
    return _scores(response, scoring)[1]


def estimate_from_folder(
    path: str | Path,
    *,
    method: str = "spline",
    max_samples: int = DEFAULT_MAX_PIXELS,
    seed: int = 0,
) -> ResponseFit:
    """Estimate the inverse response from a frame folder holding one camera's exposure stack
    (every frame a different exposure of the same static scene)."""
    folder = read_frame_folder(path)
    if len(folder.cameras) != 1:
        raise CalibrationError(
            f"{folder.path}: frames of {len(folder.cameras)} cameras "
            f"({', '.join(folder.cameras)}); a response stack is one camera's"
        )
    records = sorted(folder.records, key=lambda r: r.exposure_s)
    images = [folder.load(r) for r in records]
    try:
        return estimate_inverse_response(
            images,
            [r.exposure_s for r in records],
            method=method,
            max_samples=max_samples,
            seed=seed,
        )
    except CalibrationError as exc:
        raise CalibrationError(f"{folder.path}: {exc}") from None
