"""Radiometric distance from grey levels (Lázaro et al. 2009), pure numpy.

Notation as in the paper: ``E_r`` accumulated image irradiance over a region of interest
(eq. 1), ``t`` exposure time, ``Pe`` emitter drive level (the drive current in mA unless a
calibration says otherwise), ``d`` camera–IRED distance. SI units: seconds and metres.

- eq. 2: ``E_r = (τ1 t + τ2)(ρ1 Pe + ρ2)(δ1/d² + δ2)``; eq. 3 is its expansion with k1..k8.
- eq. 4 (differential model): ``E_r(t_n) − E_r(t_r) = Δt (k1 Pe/d² + k3/d² + k5 Pe + k6)``,
  linear in (k1, k3, k5, k6) and fitted by least squares from space.calibration captures.
- eq. 5: ``d² = gain·Δt (k1 Pe + k3) / (ΔE − Δt (k5 Pe + k6))``; ``gain`` is the relative
  transmission of an off-axis geometry (camera falloff × emitter pattern, 1 on axis). A
  non-positive denominator is "no estimate" (NaN with ``valid = False``), never a number.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from space.errors import CalibrationError

K_NAMES = ("k1", "k3", "k5", "k6")


# --- eq. 1 -------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoiMeasurement:
    """E_r of one image over one ROI.

    ``e_r``: mean linear irradiance per ROI pixel, background removed when requested.
    ``background``: per-pixel background level that was removed (0 when none).
    ``border_level``, ``border_variance``: the ROI border ring's mean per-pixel level and the
    variance of that mean, measured whether or not it is removed (ambient monitoring).
    ``variance``: estimated variance of ``e_r`` from the ROI border's pixel scatter.
    ``saturated``: how many ROI pixels are saturated (then ``e_r`` carries no information).
    """

    e_r: float
    background: float
    border_level: float
    border_variance: float
    variance: float
    pixels: int
    saturated: int


def roi_box(
    centre_px: tuple[float, float], roi_px: int, shape: tuple[int, int]
) -> tuple[tuple[int, int, int, int], bool]:
    """ROI of ``roi_px`` × ``roi_px`` centred on ``centre_px = (u, v)``, clipped to ``shape``.

    Returns ``(row0, row1, col0, col1)`` and whether clipping happened.
    """
    u, v = centre_px
    half = roi_px // 2
    c0, r0 = round(u) - half, round(v) - half
    c1, r1 = c0 + roi_px, r0 + roi_px
    h, w = shape
    box = (max(r0, 0), min(r1, h), max(c0, 0), min(c1, w))
    clipped = box != (r0, r1, c0, c1)
    if box[1] <= box[0] or box[3] <= box[2]:
        raise ValueError(f"ROI centred at ({u:.1f}, {v:.1f}) lies outside a {w}x{h} image")
    return box, clipped


def accumulated_irradiance(
    linear: np.ndarray,
    saturated: np.ndarray,
    box: tuple[int, int, int, int],
    *,
    subtract_background: bool = True,
    border_px: int = 2,
    area_px: int | None = None,
    centre_px: tuple[float, float] | None = None,
    exclude_radius_px: float | None = None,
) -> RoiMeasurement:
    """Eq. 1 over ``box`` of a linearised image.

    ``linear``: (H, W) relative irradiance (``InverseResponse.linearise``);
    ``saturated``: (H, W) bool mask of saturated pixels; ``centre_px`` in frame pixels. See
    :func:`roi_stack_irradiance` for the background and the other arguments.
    """
    r0, r1, c0, c1 = box
    centre = None if centre_px is None else (centre_px[0] - c0, centre_px[1] - r0)
    stack = roi_stack_irradiance(
        linear[None, r0:r1, c0:c1],
        saturated[None, r0:r1, c0:c1],
        subtract_background=subtract_background,
        border_px=border_px,
        area_px=area_px,
        centre_px=centre,
        exclude_radius_px=exclude_radius_px,
    )
    return RoiMeasurement(
        e_r=float(stack.e_r[0]),
        background=float(stack.background[0]),
        border_level=float(stack.border_level[0]),
        border_variance=float(stack.border_variance[0]),
        variance=float(stack.variance[0]),
        pixels=stack.pixels,
        saturated=int(stack.saturated[0]),
    )


@dataclass(frozen=True, eq=False)
class RoiStack:
    """E_r of the M frames of a bracket over one ROI; every field but ``pixels`` is (M,).

    The fields mean what :class:`RoiMeasurement`'s do, per frame.
    """

    e_r: np.ndarray
    background: np.ndarray
    border_level: np.ndarray
    border_variance: np.ndarray
    variance: np.ndarray
    pixels: int
    saturated: np.ndarray


def background_mask(
    shape: tuple[int, int],
    *,
    centre_px: tuple[float, float] | None = None,
    exclude_radius_px: float | None = None,
    border_px: int = 2,
) -> np.ndarray:
    """(h, w) bool: the ROI pixels that estimate its background.

    Those farther than ``exclude_radius_px`` from the spot at ``centre_px = (u, v)`` (ROI
    coordinates), or, without a centre, the outer ``border_px`` ring.
    """
    h, w = shape
    if centre_px is not None and exclude_radius_px is not None:
        rows = np.arange(h, dtype=np.float64)[:, None] - centre_px[1]
        cols = np.arange(w, dtype=np.float64)[None, :] - centre_px[0]
        return rows**2 + cols**2 > exclude_radius_px**2
    mask = np.ones(shape, dtype=bool)
    b = min(border_px, h // 4, w // 4)
    if b > 0:
        mask[b:-b, b:-b] = False
    return mask


@functools.lru_cache(maxsize=4096)
def _excluded_part(
    shape: tuple[int, int],
    centre_px: tuple[float, float] | None,
    exclude_radius_px: float | None,
    border_px: int,
) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """Bounding box and (bh, bw) mask of the ROI pixels that are not background, or None."""
    mask = background_mask(
        shape, centre_px=centre_px, exclude_radius_px=exclude_radius_px, border_px=border_px
    )
    rows, cols = np.nonzero(~mask)
    if not rows.size:
        return None
    r0, r1, c0, c1 = int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1
    keep = ~mask[r0:r1, c0:c1]
    keep.setflags(write=False)
    return (r0, r1, c0, c1), keep


def roi_stack_irradiance(
    linear: np.ndarray,
    saturated: np.ndarray,
    *,
    subtract_background: bool = True,
    border_px: int = 2,
    area_px: int | None = None,
    centre_px: tuple[float, float] | None = None,
    exclude_radius_px: float | None = None,
) -> RoiStack:
    """Eq. 1 over the same ROI of M frames: ``linear`` (M, h, w), ``saturated`` (M, h, w) bool.

    With ``subtract_background`` a per-pixel background is removed from every frame, which
    keeps E_r independent of ambient IR and dark current that changed since calibration. The
    background comes from the pixels of :func:`background_mask`: with ``centre_px`` (ROI
    coordinates) those beyond ``exclude_radius_px`` of the spot (an aperture with a local sky
    annulus, as in astronomical photometry: most ROI pixels then estimate the background, so
    removing it adds little noise), else the outer ``border_px`` ring. ``area_px`` is the A of
    eq. 1 (default: the ROI's area); with the background removed, an ROI clipped at the image
    border or shrunk beside another spot keeps the nominal A, so E_r stays comparable with
    calibration as long as the spot's light is inside it.
    """
    m, h, w = linear.shape
    n = h * w
    flat = linear.reshape(m, n).astype(np.float64)
    total = flat.sum(axis=1)
    total_sq = np.einsum("ij,ij->i", flat, flat)
    # Sums over the ROI minus sums over the (small) excluded part: no gather of the ring.
    centre = None if centre_px is None else (float(centre_px[0]), float(centre_px[1]))
    excluded = _excluded_part((h, w), centre, exclude_radius_px, border_px)
    if excluded is not None:
        (r0, r1, c0, c1), keep = excluded
        part = linear[:, r0:r1, c0:c1].astype(np.float64) * keep
        inside_sum = part.sum(axis=(1, 2))
        inside_sq = np.einsum("ijk,ijk->i", part, part)
        inside = int(np.count_nonzero(keep))
    else:
        inside_sum = inside_sq = np.zeros(m)
        inside = 0
    n_ring = n - inside
    if n_ring:
        level = (total - inside_sum) / n_ring
        spread = np.maximum((total_sq - inside_sq) / n_ring - level**2, 0.0)
    else:
        level = spread = np.zeros(m)
    area = n if area_px is None else area_px
    background = level if subtract_background else np.zeros(m)
    e_r = (total - n * background) / area
    if subtract_background and n_ring:
        # A·e_r = Σ_inside − (n_inside / n_ring) Σ_ring once the ring's mean is removed.
        variance = spread * (inside + inside**2 / n_ring) / area**2
    else:
        variance = spread * n / area**2
    return RoiStack(
        e_r=e_r,
        background=background,
        border_level=level,
        border_variance=spread / max(n_ring, 1),
        variance=variance,
        pixels=n,
        saturated=saturated.reshape(m, n).sum(axis=1),
    )


# --- eq. 2 and eq. 3 ----------------------------------------------------------------------


def full_model(
    exposure_s: np.ndarray,
    pe: np.ndarray,
    distance_m: np.ndarray,
    tau: tuple[float, float],
    rho: tuple[float, float],
    delta: tuple[float, float],
) -> np.ndarray:
    """Eq. 2: ``E_r = (τ1 t + τ2)(ρ1 Pe + ρ2)(δ1/d² + δ2)``, broadcasting over the inputs."""
    t, p, d = np.asarray(exposure_s), np.asarray(pe), np.asarray(distance_m)
    return (tau[0] * t + tau[1]) * (rho[0] * p + rho[1]) * (delta[0] / d**2 + delta[1])


def expanded_coefficients(
    tau: tuple[float, float], rho: tuple[float, float], delta: tuple[float, float]
) -> np.ndarray:
    """k1..k8 of eq. 3 from the factors of eq. 2; returns (8,)."""
    t1, t2 = tau
    r1, r2 = rho
    d1, d2 = delta
    return np.array(
        [
            t1 * r1 * d1,  # k1: Pe t / d²
            t2 * r1 * d1,  # k2: Pe / d²
            t1 * r2 * d1,  # k3: t / d²
            t2 * r2 * d1,  # k4: 1 / d²
            t1 * r1 * d2,  # k5: Pe t
            t1 * r2 * d2,  # k6: t
            t2 * r1 * d2,  # k7: Pe
            t2 * r2 * d2,  # k8: 1
        ]
    )


def expanded_model(
    exposure_s: np.ndarray, pe: np.ndarray, distance_m: np.ndarray, k: np.ndarray
) -> np.ndarray:
    """Eq. 3 with ``k``: (8,) = k1..k8."""
    t, p, d = np.asarray(exposure_s), np.asarray(pe), np.asarray(distance_m)
    inv_d2 = 1.0 / d**2
    k1, k2, k3, k4, k5, k6, k7, k8 = np.asarray(k, dtype=np.float64)
    return (
        k1 * p * t * inv_d2
        + k2 * p * inv_d2
        + k3 * t * inv_d2
        + k4 * inv_d2
        + k5 * p * t
        + k6 * t
        + k7 * p
        + k8
    )


# --- eq. 4: the differential model and its fit ---------------------------------------------


def design_matrix(dt_s: np.ndarray, pe: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """Columns of eq. 4 for (k1, k3, k5, k6): (N, 4)."""
    dt, p, d = np.broadcast_arrays(
        np.asarray(dt_s, dtype=np.float64),
        np.asarray(pe, dtype=np.float64),
        np.asarray(distance_m, dtype=np.float64),
    )
    inv_d2 = 1.0 / d**2
    return np.stack([p * dt * inv_d2, dt * inv_d2, p * dt, dt], axis=-1)


@dataclass(frozen=True)
class DistanceEstimate:
    """Distances (m) with standard deviations; NaN where ``valid`` is False (no estimate)."""

    distance_m: np.ndarray
    sigma_m: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True, eq=False)
class DifferentialModel:
    """Calibrated eq. 4: ``k = (k1, k3, k5, k6)`` with their covariance (4, 4).

    ``rel_model_sigma`` is the relative scatter of calibration ΔE_r around the model that the
    fit leaves; it is added to every distance's uncertainty. ``border_slope_per_s`` and
    ``border_slope_sigma`` describe the ROI border's per-pixel level against exposure time
    at calibration (dark current and ambient IR then): a bracket whose border slope departs
    from it says the room's background has changed since calibration.
    """

    k: np.ndarray
    covariance: np.ndarray
    reference_exposure_s: float
    rms_residual: float = 0.0
    rel_model_sigma: float = 0.0
    border_slope_per_s: float = 0.0
    border_slope_sigma: float = 0.0

    def __post_init__(self) -> None:
        k = np.asarray(self.k, dtype=np.float64).reshape(4)
        cov = np.asarray(self.covariance, dtype=np.float64).reshape(4, 4)
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(cov))):
            raise CalibrationError("radiometric: k or covariance not finite")
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "covariance", cov)

    def delta_e(self, dt_s, pe, distance_m, gain=1.0) -> np.ndarray:
        """Predicted ΔE_r (eq. 4) for broadcastable inputs; ``gain`` scales the 1/d² terms."""
        a = design_matrix(dt_s, pe, distance_m)
        k1, k3, k5, k6 = self.k
        signal = a[..., 0] * k1 + a[..., 1] * k3
        return np.asarray(gain) * signal + a[..., 2] * k5 + a[..., 3] * k6

    def background_slope(self, pe) -> np.ndarray:
        """``k5 Pe + k6``: the part of ΔE_r/Δt that does not come from the IRED's 1/d² light."""
        return self.k[2] * np.asarray(pe, dtype=np.float64) + self.k[3]

    def distance_from_slope(self, slope, pe, *, sigma_slope=0.0, gain=1.0) -> DistanceEstimate:
        """Eq. 5 written for the slope ``S = ΔE_r/Δt`` (per second).

        ``d² = gain (k1 Pe + k3) / (S − (k5 Pe + k6))``. ``sigma_slope`` is the slope's standard
        deviation; the k covariance and the relative model scatter are added.
        """
        s = np.asarray(slope, dtype=np.float64)
        p = np.asarray(pe, dtype=np.float64)
        k1, k3, k5, k6 = self.k
        num = k1 * p + k3
        den = s - (k5 * p + k6)
        valid = (den > 0) & (num * np.asarray(gain) > 0) & np.isfinite(den)
        safe_den = np.where(valid, den, 1.0)
        d2 = np.where(valid, np.asarray(gain) * num / safe_den, np.nan)
        d = np.sqrt(d2)
        # ln d = ½ (ln gain + ln num − ln den): partial derivatives of ln d.
        safe_num = np.where(valid, num, 1.0)
        grad = 0.5 * np.stack(
            np.broadcast_arrays(p / safe_num, 1.0 / safe_num, p / safe_den, 1.0 / safe_den),
            axis=-1,
        )
        var_k = np.einsum("...i,ij,...j->...", grad, self.covariance, grad)
        var_s = (0.5 * np.asarray(sigma_slope) / safe_den) ** 2
        var_model = (0.5 * self.rel_model_sigma * s / safe_den) ** 2
        sigma = np.where(valid, d * np.sqrt(var_k + var_s + var_model), np.nan)
        return DistanceEstimate(distance_m=d, sigma_m=sigma, valid=np.asarray(valid))

    def distance(self, delta_e, dt_s, pe, *, sigma_delta_e=0.0, gain=1.0) -> DistanceEstimate:
        """Eq. 5 for one pair (t_n, t_r): ``ΔE_r`` observed over ``Δt = t_n − t_r``."""
        dt = np.asarray(dt_s, dtype=np.float64)
        if np.any(dt <= 0):
            raise ValueError("Δt must be positive (t_n > t_r)")
        return self.distance_from_slope(
            np.asarray(delta_e) / dt, pe, sigma_slope=np.asarray(sigma_delta_e) / dt, gain=gain
        )


@dataclass(frozen=True, eq=False)
class DifferentialFit:
    """Result of fitting eq. 4: the model, per-sample residuals (ΔE units) and relative ones."""

    model: DifferentialModel
    residuals: np.ndarray
    relative_residuals: np.ndarray


def fit_differential(
    dt_s: np.ndarray,
    pe: np.ndarray,
    distance_m: np.ndarray,
    delta_e: np.ndarray,
    *,
    reference_exposure_s: float,
    variance: np.ndarray | None = None,
    iterations: int = 6,
) -> DifferentialFit:
    """Weighted least-squares fit of (k1, k3, k5, k6) to calibration samples (all (N,)).

    Each sample's variance is its measurement noise ``variance`` (ΔE² units, e.g. from the ROI
    pixel scatter) plus ``(s·ΔE)²``, a relative model scatter ``s`` found so that the reduced
    χ² is one (``s = 0`` where the noise explains the residuals). Without ``variance`` every
    sample is weighted by its relative error alone. Relative weighting is what distance
    accuracy asks for: ``d ∝ ΔE^-½``, so near and far samples count by their relative error.
    The covariance is the inverse of the weighted normal matrix.
    """
    y = np.asarray(delta_e, dtype=np.float64)
    a = design_matrix(dt_s, pe, distance_m)
    if a.ndim != 2 or a.shape[0] != y.shape[0]:
        raise CalibrationError("radiometric: samples of unequal length")
    n = y.shape[0]
    if n < 5:
        raise CalibrationError(f"radiometric: {n} samples, at least 5 are needed to fit 4 k's")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(y))):
        raise CalibrationError("radiometric: samples hold values that are not finite")
    if np.any(y <= 0):
        raise CalibrationError("radiometric: a calibration ΔE_r is not positive")
    noise = np.zeros(n) if variance is None else np.asarray(variance, dtype=np.float64)
    dof = max(n - 4, 1)
    rel = 0.01
    for _ in range(iterations):
        sigma2 = noise + (rel * y) ** 2
        w = 1.0 / np.sqrt(sigma2)
        aw = a * w[:, None]
        scale = np.linalg.norm(aw, axis=0)
        if np.any(scale == 0):
            raise CalibrationError("radiometric: a model term never varies in the samples")
        an = aw / scale
        if np.linalg.matrix_rank(an, tol=1e-10) < 4:
            raise CalibrationError(
                "radiometric: samples do not constrain all four k's; capture at least two "
                "distances and two drive currents"
            )
        sol, *_ = np.linalg.lstsq(an, y * w, rcond=None)
        k = sol / scale
        residuals = y - a @ k
        rel = _relative_scatter(residuals, y, noise, dof)
    sigma2 = noise + (rel * y) ** 2
    aw = a / np.sqrt(sigma2)[:, None]
    covariance = np.linalg.pinv(aw.T @ aw)
    model = DifferentialModel(
        k=k,
        covariance=covariance,
        reference_exposure_s=reference_exposure_s,
        rms_residual=float(np.sqrt(np.mean(residuals**2))),
        rel_model_sigma=rel,
    )
    return DifferentialFit(model=model, residuals=residuals, relative_residuals=residuals / y)


def _relative_scatter(residuals: np.ndarray, y: np.ndarray, noise: np.ndarray, dof: int) -> float:
    """The ``s ≥ 0`` with ``Σ r² / (noise + s² y²) = dof`` (χ² per degree of freedom of one)."""

    def chi2(s: float) -> float:
        return float(np.sum(residuals**2 / np.maximum(noise + (s * y) ** 2, 1e-300)))

    if np.all(noise > 0) and chi2(0.0) <= dof:
        return 0.0
    lo, hi = 0.0, 1.0
    while chi2(hi) > dof and hi < 1e6:
        lo, hi = hi, hi * 10
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2(mid) > dof else (lo, mid)
    return hi


# --- combining several t_n against t_r -----------------------------------------------------


def combine_mean(estimates: DistanceEstimate) -> tuple[float, float, bool]:
    """The paper's combination: the mean of the valid per-t_n distances (last axis).

    Returns (distance_m, sigma_m, valid). The estimates share the reference frame, so their
    errors are correlated: the standard deviation is taken as the mean of theirs, not reduced.
    """
    ok = np.asarray(estimates.valid, dtype=bool)
    if not ok.any():
        return float("nan"), float("nan"), False
    d = np.asarray(estimates.distance_m)[ok]
    s = np.asarray(estimates.sigma_m)[ok]
    return float(np.mean(d)), float(np.mean(s)), True


def slope_through_origin(
    dt_s: np.ndarray, delta_e: np.ndarray, covariance: np.ndarray | None = None
) -> tuple[float, float, float]:
    """Generalised least-squares slope of ΔE_r against Δt through the origin.

    ``dt_s``, ``delta_e``: (N,) with N ≥ 1; ``covariance``: (N,) variances or (N, N) (the
    t_n of a bracket share its reference frame: :func:`slope_shared_reference` is the fast
    form of that case). Returns (slope, sigma_slope, rms_residual); without a covariance the
    sigma comes from the residual scatter.
    """
    dt = np.asarray(dt_s, dtype=np.float64)
    y = np.asarray(delta_e, dtype=np.float64)
    if covariance is None:
        cinv = np.eye(dt.size)
    else:
        c = np.asarray(covariance, dtype=np.float64)
        cinv = np.linalg.pinv(np.diag(c) if c.ndim == 1 else c)
    sxx = float(dt @ cinv @ dt)
    slope = float(dt @ cinv @ y) / sxx
    res = y - slope * dt
    rms = float(np.sqrt(np.mean(res**2)))
    sigma = float(np.sqrt(1.0 / sxx)) if covariance is not None else rms / np.sqrt(sxx)
    return slope, sigma, rms


def slope_shared_reference(
    dt_s: Sequence[float] | np.ndarray,
    delta_e: Sequence[float] | np.ndarray,
    var_n: Sequence[float] | np.ndarray,
    var_r: float,
) -> tuple[float, float, float]:
    """:func:`slope_through_origin` for ``covariance = diag(var_n) + var_r`` (every ΔE_r
    shares the reference frame's noise ``var_r``), in closed form by Sherman–Morrison.

    ``var_n``: (N,) positive variances of the t_n frames' E_r. A bracket has a handful of
    t_n, where numpy's cost per call would be most of the work, so the sums are taken on
    plain floats (:func:`_slope_shared_reference_arrays` where a variance is not positive).
    """
    dt = dt_s.tolist() if isinstance(dt_s, np.ndarray) else list(dt_s)
    de = delta_e.tolist() if isinstance(delta_e, np.ndarray) else list(delta_e)
    var = var_n.tolist() if isinstance(var_n, np.ndarray) else list(var_n)
    if not all(v > 0 for v in var):
        return _slope_shared_reference_arrays(dt, de, var, var_r)
    var_r = float(var_r)
    w = [1.0 / v for v in var]
    sx = sum(a * x for a, x in zip(w, dt, strict=True))
    sy = sum(a * y for a, y in zip(w, de, strict=True))
    shrink = var_r / (1.0 + var_r * sum(w))
    sxx = sum(a * x * x for a, x in zip(w, dt, strict=True)) - shrink * sx * sx
    sxy = sum(a * x * y for a, x, y in zip(w, dt, de, strict=True)) - shrink * sx * sy
    slope = sxy / sxx
    rms = math.sqrt(sum((y - slope * x) ** 2 for x, y in zip(dt, de, strict=True)) / len(dt))
    return slope, math.sqrt(1.0 / sxx), rms


def _slope_shared_reference_arrays(
    dt_s: Sequence[float], delta_e: Sequence[float], var_n: Sequence[float], var_r: float
) -> tuple[float, float, float]:
    """:func:`slope_shared_reference` in numpy (any variances: a zero one gives an infinite
    weight, as numpy makes it)."""
    dt = np.asarray(dt_s, dtype=np.float64)
    y = np.asarray(delta_e, dtype=np.float64)
    w = 1.0 / np.asarray(var_n, dtype=np.float64)
    wx, wy = w * dt, w * y
    sx, sy, s1 = float(wx.sum()), float(wy.sum()), float(w.sum())
    shrink = var_r / (1.0 + var_r * s1)
    sxx = float(wx @ dt) - shrink * sx * sx
    sxy = float(wx @ y) - shrink * sx * sy
    slope = sxy / sxx
    res = y - slope * dt
    return slope, float(np.sqrt(1.0 / sxx)), float(np.sqrt(np.mean(res**2)))
