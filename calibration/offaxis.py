"""Off-axis radiometry from captures: the camera's falloff V(θc) and an emitter's P(θe).

- **Camera falloff.** The camera turns on a pan-tilt head about its own centre while one IRED,
  pointing at it, stays put: distance and emitter angle are constant, so the spot's ΔE_r slope
  changes only with the off-axis angle θc of its pixel (from the calibrated intrinsics).
  ``slope = s0 · V(θc)`` with ``V = 1 + Σ a_i θ^(2i)`` is linear in (s0, s0·a_i): weighted
  least squares, s0 eliminated, so no distance or k's are needed.
- **Emitter pattern.** The IRED turns about itself on the camera's optical axis:
  ``slope = s0 · cos^m θe``, fitted as a line in log space. The datasheet half-angle gives
  the same pattern when no captures exist (:meth:`EmitterPattern.from_half_angle`).

Spots cut by the image border or without a slope are left out, with the reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from calibration.observe import SpotObservation
from space.errors import CalibrationError
from space.geometry import Intrinsics
from space.offaxis import EmitterPattern, Falloff

FALLOFF_ORDER = 6
MIN_FALLOFF_SPOTS = 8
UNUSABLE_FLAGS = ("border", "clipped", "no_estimate", "inconsistent", "low_signal", "saturated")


@dataclass(frozen=True, eq=False)
class FalloffFit:
    """``falloff`` V(θc) fitted to ``theta_rad`` (N,) and the relative transmissions
    ``relative`` (N,) = slope / s0; ``rms_rel``: RMS relative residual; ``left_out``: why
    brackets were not used."""

    falloff: Falloff
    theta_rad: np.ndarray = field(repr=False)
    relative: np.ndarray = field(repr=False)
    sigma_relative: np.ndarray = field(repr=False)
    rms_rel: float
    left_out: tuple[str, ...] = ()

    def info(self) -> dict[str, object]:
        return {
            "method": "pan-tilt sweep",
            "spots": int(self.theta_rad.size),
            "rms_rel": self.rms_rel,
            "theta_max_deg": float(np.degrees(self.theta_rad.max())),
        }


def fit_falloff(
    theta_rad: np.ndarray,
    slope: np.ndarray,
    sigma_slope: np.ndarray | None = None,
    *,
    order: int = FALLOFF_ORDER,
) -> FalloffFit:
    """V(θ) from slopes (N,) measured at off-axis angles ``theta_rad`` (N,) of one IRED at a
    fixed distance and emitter angle."""
    theta = np.asarray(theta_rad, dtype=np.float64).reshape(-1)
    y = np.asarray(slope, dtype=np.float64).reshape(-1)
    if theta.size != y.size:
        raise CalibrationError(f"falloff: {theta.size} angles but {y.size} slopes")
    if theta.size < max(MIN_FALLOFF_SPOTS, order + 2):
        raise CalibrationError(
            f"falloff: {theta.size} usable spots, at least {max(MIN_FALLOFF_SPOTS, order + 2)} "
            "are needed; turn the camera so the IRED's spot visits the whole image"
        )
    if np.degrees(theta.max()) < 10.0 or np.degrees(theta.min()) > 5.0:
        raise CalibrationError(
            f"falloff: spots span θc {np.degrees(theta.min()):.1f}°–"
            f"{np.degrees(theta.max()):.1f}°; capture the spot both near the image centre and "
            "out towards its corners"
        )
    sigma = np.ones_like(y) if sigma_slope is None else np.asarray(sigma_slope, dtype=float)
    sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, np.nanmax(np.abs(y)) * 1e-3)
    # Relative errors dominate (drift, ROI); weight by the larger of both.
    weight = 1.0 / np.maximum(sigma, 1e-3 * np.abs(y))
    A = np.column_stack([theta ** (2 * i) for i in range(order + 1)])
    coef, *_ = np.linalg.lstsq(A * weight[:, None], y * weight, rcond=None)
    s0 = float(coef[0])
    if not s0 > 0:
        raise CalibrationError("falloff: the on-axis slope came out non-positive")
    relative = y / s0
    falloff = Falloff(coef[1:] / s0, float(theta.max()))
    rms = float(np.sqrt(np.mean((relative - falloff(theta)) ** 2)))
    return FalloffFit(falloff, theta, relative, sigma / s0, rms)


def falloff_from_observations(
    observations: Sequence[SpotObservation], intrinsics: Intrinsics
) -> FalloffFit:
    """Fit V(θc) to a pan-tilt sweep's observations (θc from ``intrinsics``)."""
    used: list[SpotObservation] = []
    left_out: list[str] = []
    for obs in observations:
        bad = [f for f in obs.flags if f in UNUSABLE_FLAGS and f != "saturated"]
        if bad or not obs.has_slope:
            left_out.append(f"bracket {obs.bracket}: {', '.join(bad) or 'no slope'}")
        else:
            used.append(obs)
    if not used:
        raise CalibrationError("falloff: no usable spot in the sweep")
    pixels = np.array([[o.u_px, o.v_px] for o in used])
    xy = intrinsics.normalise(pixels)
    theta = np.arctan(np.hypot(xy[:, 0], xy[:, 1]))
    fit = fit_falloff(
        theta, np.array([o.slope for o in used]), np.array([o.sigma_slope for o in used])
    )
    return FalloffFit(
        fit.falloff, fit.theta_rad, fit.relative, fit.sigma_relative, fit.rms_rel,
        tuple(left_out),
    )  # fmt: skip


@dataclass(frozen=True, eq=False)
class EmitterFit:
    """``pattern`` cos^m θe fitted to ``theta_rad`` (N,) and ``relative`` (N,) intensities;
    ``half_angle_deg`` where it halves; ``rms_rel`` RMS relative residual."""

    pattern: EmitterPattern
    half_angle_deg: float
    theta_rad: np.ndarray = field(repr=False)
    relative: np.ndarray = field(repr=False)
    rms_rel: float
    sigma_m: float

    def info(self) -> dict[str, object]:
        return {
            "model": "cos^m",
            "m": self.pattern.m,
            "sigma_m": self.sigma_m,
            "half_angle_deg": self.half_angle_deg,
            "angles": int(self.theta_rad.size),
            "rms_rel": self.rms_rel,
        }


def fit_emitter_pattern(theta_rad: np.ndarray, slope: np.ndarray) -> EmitterFit:
    """cos^m from slopes (N,) at emitter angles ``theta_rad`` (N,), camera on axis and the
    distance fixed: ``log slope = log s0 + m log cos θ`` by least squares."""
    theta = np.asarray(theta_rad, dtype=np.float64).reshape(-1)
    y = np.asarray(slope, dtype=np.float64).reshape(-1)
    keep = (y > 0) & (theta < math.radians(85))
    if keep.sum() < 3 or np.degrees(theta[keep].max()) < 20:
        raise CalibrationError(
            "emitter pattern: needs at least 3 angles with a spot, up to 20° or more off the "
            "IRED's axis; or use the datasheet half-angle"
        )
    theta, y = theta[keep], y[keep]
    A = np.column_stack([np.ones_like(theta), np.log(np.cos(theta))])
    coef, *_ = np.linalg.lstsq(A, np.log(y), rcond=None)
    residual = np.log(y) - A @ coef
    dof = max(len(y) - 2, 1)
    cov = float(residual @ residual) / dof * np.linalg.inv(A.T @ A)
    m = float(coef[1])
    if m <= 0:
        raise CalibrationError(f"emitter pattern: fitted exponent m = {m:.3g} is not positive")
    pattern = EmitterPattern(m)
    half = math.degrees(math.acos(0.5 ** (1.0 / m)))
    relative = y / math.exp(coef[0])
    rms = float(np.sqrt(np.mean((relative - pattern(theta)) ** 2)))
    return EmitterFit(pattern, half, theta, relative, rms, float(np.sqrt(cov[1, 1])))


def emitter_from_observations(
    observations: Sequence[SpotObservation], angle_column: str = "emitter_angle_deg"
) -> EmitterFit:
    """Fit cos^m to an emitter sweep whose frames give the IRED's angle in ``angle_column``."""
    angles, slopes = [], []
    for obs in observations:
        if not obs.has_slope or any(f in obs.flags for f in ("border", "inconsistent")):
            continue
        text = obs.extra.get(angle_column, "")
        try:
            angles.append(math.radians(float(text)))
        except ValueError:
            raise CalibrationError(
                f"bracket {obs.bracket}: column {angle_column!r} is {text!r}, not an angle"
            ) from None
        slopes.append(obs.slope)
    return fit_emitter_pattern(np.array(angles), np.array(slopes))
