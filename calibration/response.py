"""Inverse camera response from an exposure stack, and how linear an inverse makes a stack.

Radiometry needs grey levels turned back into relative irradiance. Given one static scene at
several known exposure times, :func:`estimate_inverse_response` recovers the inverse response
``g`` as a :class:`space.response.InverseResponse` table (one value per grey level, pedestal
removed, top level 1.0), by one of these methods:

- ``"spline"``, the project's own: two monotone models are fitted and the one that makes the
  whole stack more linear is kept. One is a smooth non-negative combination of integrated
  cubic B-splines with a black-level pedestal and an exposure offset, fitted to sampled pixels
  by least squares in grey levels (:mod:`space.calibration._response_fit`; right for sensors whose
  noise it models). The other is ``log g`` piecewise linear, fitted to every pixel's exposure
  ratios with a robust loss and its smoothness chosen by cross-validation
  (:mod:`space.calibration._response_ratio`; right for real cameras' processed output, moving
  pixels and all). The first is kept unless the second is clearly better
  (``RATIO_PREFERENCE``).
- ``"debevec"``, ``"robertson"``: OpenCV's calibrations (8-bit only), wrapped to the same
  output so they can be compared on one stack (:mod:`space.calibration._response_peers`).
- ``"linear"``: a camera declared linear, ``(M - black) / (saturation - black)``, its black
  level from a dark frame or from the stack.

Two scores describe an inverse on a stack. :func:`linearity_error` (``ResponseFit.linearity``)
compares each well-exposed linearised sample with its pixel's irradiance times the exposure,
averaged per grey level, as an RMS. The pair score (``ResponseFit.pairs``,
:mod:`space.calibration._response_pairs`) is the median over the well-exposed pixels of consecutive
exposures of ``|log(g(M_long)/g(M_short)) - log(t_long/t_short)|``, per pair and overall.
:func:`calibrate_stack` scores the project's curve beside OpenCV's on the same stack, tests
whether a linear inverse fits as well as any curve, and says when the project's is worse.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from space.calibration._response_checks import check_exposed, check_registered, check_span
from space.calibration._response_fit import fit_monotone_spline
from space.calibration._response_pairs import PairScores, pair_histograms, pair_scores
from space.calibration._response_peers import (
    DEBEVEC_MAX_PIXELS,
    PEERS,
    dark_level,
    fitted_black_level,
    linear_table,
    opencv_table,
)
from space.calibration._response_ratio import RATIO_MAX_PIXELS, fit_ratio_response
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

METHODS = ("spline", *PEERS, "linear")
# Scoring leaves out samples whose linearised value is below this fraction of full scale: there
# quantisation and noise, not the inverse, decide the ratios.
SCORE_MIN_IRRADIANCE = 0.02
# The exposure-ratio model replaces the grey-level one only when its pair score is below this
# fraction of the other's: on stacks whose noise the grey-level model describes the two tie.
RATIO_PREFERENCE = 0.9


@dataclass(frozen=True, eq=False)
class ResponseFit:
    """An estimated inverse response and the figures that describe the fit.

    ``model``: for ``"spline"``, which of its models was kept (``"grey-level"`` or
    ``"exposure-ratio"``); otherwise the method's name.
    ``pedestal``: the black-level offset removed from the table, in the table's units (the
    table reads ``-pedestal`` at grey level 0; 0 for the others).
    ``black_level``: grey level where the table reaches 0 (None for OpenCV's).
    ``residual_rms``: RMS relative deviation of the linearised stack from proportional to
    exposure, sample by sample (sensor noise included), dimensionless.
    ``linearity``: the same deviations averaged per grey level before the RMS, i.e.
    :func:`linearity_error` on this stack: the inverse's own systematic error.
    ``pairs``: the pair score (median log error per consecutive pair and overall) on every
    pixel of the stack, with the commanded exposure times.
    ``scored``: samples ``residual_rms``/``linearity`` pool. ``samples``/``pixels``: (pixel,
    exposure) samples and pixel locations the method fitted.
    ``exposure_offset_s``: actual minus commanded exposure time as the grey-level fit found
    it (0 for the others, which assume none); ``residual_rms``/``linearity`` use commanded
    time plus this offset.
    ``residual_levels``: the grey-level fit's RMS residual in grey levels (else None).
    ``smoothing``: the curvature weight cross-validation chose (exposure-ratio model only).
    ``low_level``/``high_level``: the exposure window, in grey levels; ``saturation_level``
    is in ``response``.
    """

    response: InverseResponse
    method: str
    model: str
    pedestal: float
    residual_rms: float
    linearity: float
    pairs: PairScores
    scored: int
    samples: int
    pixels: int
    black_level: float | None
    exposure_offset_s: float
    residual_levels: float | None
    smoothing: float | None
    low_level: float
    high_level: float
    exposures_s: tuple[float, ...]

    def summary(self) -> dict[str, object]:
        """The scalar figures (no table), for reports and calibration files."""
        return {
            "method": self.method,
            "model": self.model,
            "bits": self.response.bits,
            "saturation_level": self.response.saturation_level,
            "pedestal": self.pedestal,
            "black_level": self.black_level,
            "exposure_offset_s": self.exposure_offset_s,
            "residual_rms": self.residual_rms,
            "linearity": self.linearity,
            "linearity_error": self.pairs.overall,
            "linearity_error_pairs": list(self.pairs.pairs),
            "residual_levels": self.residual_levels,
            "smoothing": self.smoothing,
            "scored": self.scored,
            "samples": self.samples,
            "pixels": self.pixels,
            "low_level": self.low_level,
            "high_level": self.high_level,
            "exposures_s": list(self.exposures_s),
        }


@dataclass(frozen=True)
class _Table:
    """One method's inverse before scoring."""

    table: np.ndarray
    model: str
    pedestal: float = 0.0
    black_level: float | None = None
    offset_s: float = 0.0
    residual_levels: float | None = None
    smoothing: float | None = None
    samples: int = 0
    pixels: int = 0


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


def _thinned(stack: Stack, max_pixels: int, seed: int) -> Stack:
    """At most ``max_pixels`` pixel locations of ``stack``, drawn at random (as one row)."""
    flat = stack.frames.reshape(stack.frames.shape[0], -1)
    if flat.shape[1] <= max_pixels:
        return stack
    chosen = np.sort(np.random.default_rng(seed).choice(flat.shape[1], max_pixels, replace=False))
    return replace(stack, frames=np.ascontiguousarray(flat[:, chosen])[:, None, :])


def _spline(stack: Stack, scores, max_samples: int, seed: int) -> _Table:
    window = exposure_window(stack)
    fit = fit_monotone_spline(sample_stack(stack, window, max_samples, seed))
    grey = _Table(
        fit.table,
        "grey-level",
        fit.pedestal,
        fit.black_level,
        fit.exposure_offset_s,
        fit.residual_levels,
        None,
        fit.samples,
        fit.pixels,
    )
    ratio_fit = fit_ratio_response(_thinned(stack, RATIO_MAX_PIXELS, seed), window, seed)
    ratio = _Table(
        ratio_fit.table,
        "exposure-ratio",
        black_level=ratio_fit.black_level,
        smoothing=ratio_fit.smoothing,
        samples=ratio_fit.pixels,
        pixels=min(stack.frames[0].size, RATIO_MAX_PIXELS),
    )
    if scores(ratio.table).overall < RATIO_PREFERENCE * scores(grey.table).overall:
        return ratio
    return grey


def _linear(stack: Stack, histograms, levels, black_level: float | None) -> _Table:
    window = exposure_window(stack)
    saturation = window.clip_level if window.clipped else 2**stack.bits - 1
    if black_level is None:
        black_level = fitted_black_level(stack, window, histograms, levels)
    table = linear_table(stack.bits, black_level, saturation)
    return _Table(table, "linear", black_level=float(black_level))


def prepare_stack(
    images: Sequence[np.ndarray], exposures_s: Sequence[float], names: Sequence[str] = ()
) -> Stack:
    """Check a stack for what no method can fit (see :mod:`space.calibration._response_checks`)
    and return it sorted by exposure; ``names`` label the images in the errors."""
    stack = make_stack(images, exposures_s)
    order = np.argsort(np.asarray(exposures_s, dtype=np.float64), kind="stable")
    labels = [names[j] for j in order] if len(names) == len(order) else []
    check_span(stack, labels)
    check_exposed(stack, exposure_window(stack), labels)
    check_registered(stack, labels)
    return stack


def fit_stack(
    stack: Stack,
    *,
    method: str = "spline",
    max_samples: int = DEFAULT_MAX_PIXELS,
    seed: int = 0,
    black_level: float | None = None,
) -> ResponseFit:
    """Estimate the inverse response of a stack :func:`prepare_stack` returned."""
    if method not in METHODS:
        raise CalibrationError(f"response: unknown method {method!r} (choose {', '.join(METHODS)})")
    window = exposure_window(stack)
    histograms, levels = pair_histograms(stack.frames, stack.bits)

    def scores(table: np.ndarray) -> PairScores:
        return pair_scores(table, histograms, levels, stack.exposures_s)

    if method == "spline":
        found = _spline(stack, scores, max_samples, seed)
    elif method == "linear":
        found = _linear(stack, histograms, levels, black_level)
    else:
        pixels = min(max_samples, DEBEVEC_MAX_PIXELS)
        found = _Table(opencv_table(stack, method, pixels), method, pixels=pixels)
        found = replace(found, samples=pixels * len(stack.exposures_s))
    saturation = window.clip_level if window.clipped else -1
    response = InverseResponse(stack.bits, found.table, saturation)
    scoring = _scored_samples(response, stack, found.offset_s, max_samples, seed)
    rms, linearity, scored = _scores(response, scoring)
    return ResponseFit(
        response=response,
        method=method,
        model=found.model,
        pedestal=found.pedestal,
        residual_rms=rms,
        linearity=linearity,
        pairs=scores(response.inverse),
        scored=scored,
        samples=found.samples,
        pixels=found.pixels,
        black_level=found.black_level,
        exposure_offset_s=found.offset_s,
        residual_levels=found.residual_levels,
        smoothing=found.smoothing,
        low_level=window.low_level,
        high_level=window.high_level,
        exposures_s=tuple(float(t) for t in stack.exposures_s),
    )


def estimate_inverse_response(
    images: Sequence[np.ndarray],
    exposures_s: Sequence[float],
    *,
    method: str = "spline",
    max_samples: int = DEFAULT_MAX_PIXELS,
    seed: int = 0,
    black_level: float | None = None,
    dark: np.ndarray | None = None,
) -> ResponseFit:
    """Estimate the inverse response from a stack of one static scene.

    ``images``: J >= 3 arrays, (H, W) grey or (H, W, 3|4) BGR(A), all uint8 or all uint16 and
    of one size; ``exposures_s``: (J,) distinct positive exposure times in seconds.
    ``max_samples``: pixel locations the grey-level model draws (stratified by brightness,
    reproducible by ``seed``), each giving up to J samples; Debevec fits at most
    ``DEBEVEC_MAX_PIXELS`` locations of its own grid. ``black_level`` (grey levels) or a
    ``dark`` frame fixes the linear method's black level; without either it is fitted.
    Raises :class:`CalibrationError` for bad input or a stack with no usable pixels.
    """
    if method not in METHODS:
        raise CalibrationError(f"response: unknown method {method!r} (choose {', '.join(METHODS)})")
    if dark is not None and black_level is None:
        black_level = dark_level(dark)
    return fit_stack(
        prepare_stack(images, exposures_s),
        method=method,
        max_samples=max_samples,
        seed=seed,
        black_level=black_level,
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


def read_stack_folder(path: str | Path) -> tuple[list[np.ndarray], list[float], list[str]]:
    """A frame folder holding one camera's exposure stack: its images, exposure times and
    file names, sorted by exposure."""
    folder = read_frame_folder(path)
    if len(folder.cameras) != 1:
        raise CalibrationError(
            f"{folder.path}: frames of {len(folder.cameras)} cameras "
            f"({', '.join(folder.cameras)}); a response stack is one camera's"
        )
    records = sorted(folder.records, key=lambda r: r.exposure_s)
    images = [folder.load(r) for r in records]
    return images, [r.exposure_s for r in records], [r.file for r in records]


def estimate_from_folder(
    path: str | Path,
    *,
    method: str = "spline",
    max_samples: int = DEFAULT_MAX_PIXELS,
    seed: int = 0,
) -> ResponseFit:
    """Estimate the inverse response from a frame folder holding one camera's exposure stack
    (every frame a different exposure of the same static scene)."""
    images, exposures, names = read_stack_folder(path)
    try:
        stack = prepare_stack(images, exposures, names)
        return fit_stack(stack, method=method, max_samples=max_samples, seed=seed)
    except CalibrationError as exc:
        raise CalibrationError(f"{Path(path)}: {exc}") from None
