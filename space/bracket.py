"""Radiometric distance of one spot from one exposure bracket (pure).

A bracket is a reference exposure ``t_r`` and one or more longer ``t_n`` of an unchanged
scene. For a spot's ROI (the same ROI in every frame, as the paper does) this computes E_r per
exposure (eq. 1), ΔE_r against the reference, and the distance (eq. 5) with its standard
deviation, either as the paper's mean over the t_n or from the least-squares slope of ΔE_r
against Δt. Saturated frames are left out and flagged; a saturated reference gives no
estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from space.radiometry import (
    DifferentialModel,
    DistanceEstimate,
    accumulated_irradiance,
    combine_mean,
    roi_box,
    slope_through_origin,
)
from space.response import InverseResponse
from space.spots import brightest_spot, centroid

COMBINE_METHODS = ("mean", "slope")
LOW_SIGNAL_SNR = 5.0


@dataclass(frozen=True)
class SpotRadiometry:
    """Everything measured about one spot in one bracket.

    ``e_r``: (M,) E_r per exposure (in bracket order); ``used``: (M,) frames that entered the
    estimate; ``distances_m``: (M,) per-t_n eq. 5 estimates (NaN for the reference and for
    excluded frames). ``distance_m``/``sigma_m`` are NaN when there is no estimate.
    ``border_slope``/``sigma_border_slope``: the ROI border's per-pixel level against Δt.
    """

    e_r: np.ndarray
    used: np.ndarray
    distances_m: np.ndarray
    slope: float
    sigma_slope: float
    slope_residual: float
    distance_m: float
    sigma_m: float
    flags: tuple[str, ...]
    border_slope: float = float("nan")
    sigma_border_slope: float = float("nan")


AMBIENT_SIGMAS = 5.0


def reference_index(exposures_s: np.ndarray, reference_exposure_s: float) -> int:
    """Index of the frame closest to the reference exposure."""
    return int(np.argmin(np.abs(np.asarray(exposures_s) - reference_exposure_s)))


def spot_radiometry(
    linear: list[np.ndarray],
    saturated: list[np.ndarray],
    exposures_s: np.ndarray,
    box: tuple[int, int, int, int],
    current_ma: float,
    model: DifferentialModel,
    *,
    gain: float = 1.0,
    combine: str = "mean",
    subtract_background: bool = True,
    area_px: int | None = None,
    centre_px: tuple[float, float] | None = None,
) -> SpotRadiometry:
    """Distance of the spot inside ``box`` from a bracket.

    ``linear``: M linearised frames (H, W); ``saturated``: M bool masks; ``exposures_s``: (M,);
    ``gain``: relative off-axis transmission (1 on axis); ``area_px``: the nominal ROI area
    (A of eq. 1) when ``box`` is clipped or shrunk; ``centre_px``: the spot's centroid, whose
    surroundings beyond a quarter of the ROI side give the background.
    """
    if combine not in COMBINE_METHODS:
        raise ValueError(f"combine must be one of {COMBINE_METHODS}, got {combine!r}")
    t = np.asarray(exposures_s, dtype=np.float64)
    ref = reference_index(t, model.reference_exposure_s)
    side = float(np.sqrt(area_px)) if area_px else float(box[1] - box[0])
    rois = [
        accumulated_irradiance(
            lin,
            sat,
            box,
            subtract_background=subtract_background,
            area_px=area_px,
            centre_px=centre_px,
            exclude_radius_px=side / 4,
        )
        for lin, sat in zip(linear, saturated, strict=True)
    ]
    e_r = np.array([r.e_r for r in rois])
    var = np.array([r.variance for r in rois])
    border = np.array([r.border_level for r in rois])
    border_var = np.array([r.border_variance for r in rois])
    sat = np.array([r.saturated > 0 for r in rois])
    flags: list[str] = []
    if sat.any():
        flags.append("saturated")
    used = (~sat) & (t > t[ref])
    distances = np.full(t.shape, np.nan)
    nan = float("nan")
    if sat[ref] or not used.any():
        flags.append("no_estimate")
        return SpotRadiometry(e_r, used, distances, nan, nan, nan, nan, nan, tuple(flags))
    dt = t[used] - t[ref]
    de = e_r[used] - e_r[ref]
    # The t_n share the reference frame, so their ΔE_r noise is correlated through it.
    de_cov = np.diag(var[used]) + var[ref]
    per_tn: DistanceEstimate = model.distance(de, dt, current_ma, gain=gain)
    distances[used] = per_tn.distance_m
    slope, sigma_slope, residual = slope_through_origin(dt, de, de_cov)
    b_slope, b_sigma, _ = slope_through_origin(
        dt, border[used] - border[ref], np.diag(border_var[used]) + border_var[ref]
    )
    if not subtract_background and model.border_slope_sigma > 0:
        limit = AMBIENT_SIGMAS * np.hypot(b_sigma, model.border_slope_sigma)
        if abs(b_slope - model.border_slope_per_s) > limit:
            flags.append("background_changed")
    if combine == "mean":
        distance, sigma, valid = combine_mean(per_tn)
        if valid:
            ok = np.asarray(per_tn.valid)
            denominator = de[ok] - dt[ok] * model.background_slope(current_ma)
            grad = -per_tn.distance_m[ok] / (2.0 * denominator) / ok.sum()
            sigma = float(np.hypot(sigma, np.sqrt(grad @ de_cov[np.ix_(ok, ok)] @ grad)))
    else:
        est = model.distance_from_slope(slope, current_ma, sigma_slope=sigma_slope, gain=gain)
        distance, sigma, valid = float(est.distance_m), float(est.sigma_m), bool(est.valid)
    if slope <= 0 or slope < LOW_SIGNAL_SNR * sigma_slope:
        flags.append("low_signal")
    if not valid:
        flags.append("no_estimate")
        distance = sigma = nan
    return SpotRadiometry(
        e_r,
        used,
        distances,
        slope,
        sigma_slope,
        residual,
        distance,
        sigma,
        tuple(flags),
        b_slope,
        b_sigma,
    )


@dataclass(frozen=True)
class SingleSpotBracket:
    """A bracket with one spot, linearised and located: the input of :func:`spot_radiometry`."""

    linear: list[np.ndarray]
    saturated: list[np.ndarray]
    exposures_s: np.ndarray
    u_px: float
    v_px: float
    box: tuple[int, int, int, int]
    clipped: bool


def locate_single_spot(
    images: list[np.ndarray],
    exposures_s: np.ndarray,
    response: InverseResponse,
    roi_px: int,
    centroid_radius_px: int = 12,
) -> SingleSpotBracket:
    """Linearise a bracket's frames (M of (H, W)) and find its one spot and ROI.

    The spot is located on the longest unsaturated exposure (the best signal); its centroid is
    computed on linearised pixels above the ROI border's level.
    """
    t = np.asarray(exposures_s, dtype=np.float64)
    linear = [response.linearise(im) for im in images]
    saturated = [response.saturated(im) for im in images]
    order = np.argsort(t)[::-1]
    best = next((i for i in order if not saturated[i].any()), int(order[0]))
    u0, v0, _ = brightest_spot(images[best])
    box, clipped = roi_box((u0, v0), roi_px, images[best].shape)
    background = accumulated_irradiance(linear[best], saturated[best], box).background
    u, v = centroid(linear[best], (u0, v0), centroid_radius_px, background)
    box, clipped = roi_box((u, v), roi_px, images[best].shape)
    return SingleSpotBracket(linear, saturated, t, u, v, box, clipped)
