"""In-place radiometry: the differential model, the falloff V(θc) and the emitter's P(θe)
fitted from one wand wave, with no bench and no pan-tilt head.

In a session where two or more cameras see one IRED, the geometry (the wand-free bundle
adjustment, scaled by floor marks or a known length) knows every sighting's distance ``d`` to
a fraction of a millimetre, its off-axis angle θc (from the pixel and the intrinsics) and its
emitter angle θe (from the direction to the camera and the IRED's axis). Each sighting's ΔE_r
slope is then a radiometric calibration sample at a known distance and angles:

    slope = V_c(θc) · P(θe) · (k1 Pe + k3) / d² + k5 Pe + k6

with ``V_c`` per camera (1 on axis), ``P(θe) = cos^m θe`` shared by every camera (1 on the
IRED's axis) and the k's per camera. The drive current ``Pe`` must take two or more levels
during the session, or k1 and k3 (and k5 and k6) cannot be told apart.

1. **Geometry.** :func:`space.calibration.wand.calibrate_wand` without ranges: poses, IRED
   positions and refined intrinsics, the scale from the floor marks or a known length, the
   solution then placed on the marks by their best similarity (rigid with a known length).
2. **Joint fit.** Every camera's k's and falloff polynomial (θ², θ⁴, θ⁶) and the shared ``m``
   by nonlinear least squares over all sightings' slopes (relative weights, a robust loss).
3. **Per camera, as the bench and sweep give them.** The falloff refitted to the sightings'
   implied transmissions by :func:`space.calibration.offaxis.fit_natural_falloffs`: the
   natural model (``cos θc``, a pupil growing off axis, a stop clipping the beam), the stop
   shared by the cameras that carry the same lens (:func:`lens_groups`: a stop sits where
   the lens's barrel holds it, and each camera alone sees too few sightings past its bend),
   calibrated as far as its σ allows. Then the k's, their covariance and residual scatter
   by :func:`space.radiometry.fit_differential` on each sighting's on-axis-equivalent
   distance ``d / sqrt(V P)``. The k's and ``m`` use sightings up to θe 80°; the falloff also
   those up to 86°: the image's corners beyond 45°, where the lens's stop starts to clip,
   see only the upper walls beside each camera, where the upward IRED is seen at θe 80–86°
   (dim, so each weighs little; ``P`` there is the fitted ``cos^m``, whose relative error is
   ``σ_m · |ln cos θe|``, 0.3 % at 86° for σ_m 0.001, and which all cameras share).
4. **Jointly with the poses.** The bundle adjustment is run again with the fitted ranges as
   residuals, and steps 2–3 on its geometry.

Sessions that cannot work say what is missing and how to record it: no bracket seen by two
cameras at once, one drive current only, too narrow a spread of distances, θc or θe.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from space.calibration.observe import SpotObservation
from space.calibration.offaxis import (
    UNUSABLE_FLAGS,
    FalloffFit,
    fit_natural_falloffs,
    image_max_theta_rad,
)
from space.calibration.wand import WandCamera, WandResult, calibrate_wand
from space.errors import CalibrationError
from space.geometry import Intrinsics
from space.offaxis import EmitterPattern
from space.radiometry import DifferentialFit, fit_differential

POLY_ORDER = 3  # θ², θ⁴, θ⁶ in the joint fit and the final polynomial
SAME_LENS_FOCAL_REL = 0.02  # cameras within this of each other's fx, fy share a lens
SAME_LENS_K1 = 0.03  # and within this of each other's radial distortion k1
MAX_SIGMA_REL = 0.25  # only broken slopes are cut: the fits weight the others by their σ
BA_MAX_NFEV = 300  # a wave's full adjustment is far from converged at the default 100
MAX_THETA_E_DEG = 80.0  # the k's and m: P(θe) is steep and dim beyond
FALLOFF_MAX_THETA_E_DEG = 86.0  # V(θc): the image corners past 45° see only the upper walls
MIN_SHARED_BRACKETS = 12
MIN_SAMPLES = 40  # usable sightings per camera
MIN_DISTANCE_RATIO = 1.6  # farthest over nearest sighting, per camera
MIN_THETA_C_DEG = 30.0  # the farthest θc per camera the falloff needs
MIN_THETA_E_SPREAD_DEG = 20.0
ROBUST_SCALE = 3.0
DATASHEET_EMITTER = EmitterPattern.from_half_angle(60.0)  # the start for m


@dataclass(frozen=True, eq=False)
class Sightings:
    """Every usable sighting, (M,) each: camera index, slope (linear units/s) and its σ, drive
    current (mA), triangulated distance (m), θc and θe (rad), bracket."""

    cameras: tuple[str, ...]
    camera: np.ndarray
    slope: np.ndarray
    sigma_slope: np.ndarray
    current_ma: np.ndarray
    distance_m: np.ndarray
    theta_c_rad: np.ndarray
    theta_e_rad: np.ndarray
    bracket: np.ndarray

    def of(self, index: int) -> np.ndarray:
        return self.camera == index


@dataclass(frozen=True, eq=False)
class CameraRadiometry:
    """One camera's in-place result: the bench-style fit (model, covariance, residuals), the
    falloff fit, and per sighting the radiometric range against the triangulated one."""

    camera: str
    fit: DifferentialFit
    falloff: FalloffFit
    currents_ma: tuple[float, ...]
    distances_m: tuple[float, float]
    theta_c_max_rad: float
    range_residual_rel: np.ndarray = field(repr=False)

    def radiometric_info(self) -> dict[str, object]:
        rel = self.range_residual_rel
        return {
            "method": "in place (wand session)",
            "samples": int(self.fit.residuals.size),
            "distances_m": [float(d) for d in self.distances_m],
            "currents_ma": [float(c) for c in self.currents_ma],
            "range_rms_rel": float(np.sqrt(np.mean(rel**2))) if rel.size else math.nan,
        }

    def falloff_info(self) -> dict[str, object]:
        return {**self.falloff.info(), "method": "in place (wand session)"}


@dataclass(frozen=True, eq=False)
class InPlaceResult:
    """Per camera radiometry; the shared emitter exponent ``m`` and its σ; the geometry (the
    last bundle adjustment); the sightings used; the joint fit's relative RMS."""

    cameras: dict[str, CameraRadiometry]
    emitter: EmitterPattern
    sigma_m: float
    geometry: WandResult
    sightings: Sightings
    joint_rms_rel: float

    @property
    def half_angle_deg(self) -> float:
        m = self.emitter.m
        return math.degrees(math.acos(0.5 ** (1.0 / m))) if m > 0 else 90.0

    def emitter_info(self) -> dict[str, object]:
        return {
            "method": "in place (wand session)",
            "sigma_m": self.sigma_m,
            "sightings": int(self.sightings.slope.size),
            "theta_e_deg": [
                float(np.degrees(self.sightings.theta_e_rad.min())),
                float(np.degrees(self.sightings.theta_e_rad.max())),
            ],
        }


# ------------------------------------------------------------------------------ checks


def check_session(observations: Sequence[SpotObservation], cameras: Sequence[str]) -> None:
    """What a session needs before any fit: brackets seen by two cameras at once and two or
    more drive currents. One-line CalibrationErrors say what is missing and how to record it."""
    seen: dict[int, set[str]] = {}
    for o in observations:
        if o.camera in cameras:
            seen.setdefault(o.bracket, set()).add(o.camera)
    shared = [b for b, c in seen.items() if len(c) >= 2]
    if len(shared) < MIN_SHARED_BRACKETS:
        raise CalibrationError(
            f"in-place: {len(shared)} bracket(s) show the IRED to two cameras at once, at least "
            f"{MIN_SHARED_BRACKETS} are needed; carry it where two or more cameras' views overlap"
        )
    currents = sorted({round(o.current_ma, 3) for o in observations if o.bracket in shared})
    if len(currents) < 2:
        raise CalibrationError(
            f"in-place: the session holds one drive current ({currents[0]:g} mA), so k1 and k3 "
            "(and k5 and k6) cannot be separated; switch the IRED between two or three "
            "currents (e.g. 3 and 5 mA) during the wave"
        )


def _check_spread(s: Sightings) -> None:
    for c, name in enumerate(s.cameras):
        sel = s.of(c)
        n = int(sel.sum())
        if n < MIN_SAMPLES:
            raise CalibrationError(
                f"in-place: camera {name} has {n} usable sightings seen by another camera too, "
                f"at least {MIN_SAMPLES} are needed; carry the IRED longer through its view"
            )
        d = s.distance_m[sel]
        if d.max() < MIN_DISTANCE_RATIO * d.min():
            raise CalibrationError(
                f"in-place: camera {name} saw the IRED only between {d.min():.2f} and "
                f"{d.max():.2f} m; carry it nearer to and farther from the camera (farthest "
                f"at least {MIN_DISTANCE_RATIO:g}x the nearest)"
            )
        currents = np.unique(np.round(s.current_ma[sel], 3))
        if currents.size < 2:
            raise CalibrationError(
                f"in-place: camera {name} saw the IRED at one drive current only "
                f"({currents[0]:g} mA), so its k1 and k3 cannot be separated; switch the "
                "current while the IRED is in its view"
            )
        tc = np.degrees(s.theta_c_rad[sel])
        if tc.max() < MIN_THETA_C_DEG or tc.min() > 5.0:
            raise CalibrationError(
                f"in-place: camera {name} saw the IRED at θc {tc.min():.0f}°–{tc.max():.0f}° "
                f"only; its falloff needs sightings near the image centre and beyond "
                f"{MIN_THETA_C_DEG:g}° (carry the IRED along the walls and through the middle)"
            )
    te = np.degrees(s.theta_e_rad)
    if te.max() - te.min() < MIN_THETA_E_SPREAD_DEG:
        raise CalibrationError(
            f"in-place: the IRED was seen at emitter angles θe {te.min():.0f}°–{te.max():.0f}° "
            f"only; P(θe) needs a spread of at least {MIN_THETA_E_SPREAD_DEG:g}° (carry it both "
            "near and far from the cameras, low and high)"
        )


# ------------------------------------------------------------------------------ sightings


def _geometric(observations: Sequence[SpotObservation]) -> list[SpotObservation]:
    """The observations without their slopes: the geometry's pass uses pixels alone."""
    return [dataclasses.replace(o, slope=math.nan) for o in observations]


def sightings_from(
    observations: Sequence[SpotObservation],
    geometry: WandResult,
    intrinsics: Mapping[str, Intrinsics],
    ired_axis: Sequence[float],
) -> Sightings:
    """Each usable sighting's slope with its triangulated distance and angles (the IRED's
    position from ``geometry``, θc from ``intrinsics``, θe from ``ired_axis``)."""
    cameras = tuple(geometry.poses)
    point_of = {int(b): i for i, b in enumerate(geometry.brackets)}
    up = np.asarray(ired_axis, dtype=np.float64)
    up = up / np.linalg.norm(up)
    rows: list[tuple[float, ...]] = []
    for o in observations:
        if o.camera not in geometry.poses or o.bracket not in point_of or not o.has_slope:
            continue
        if any(f in UNUSABLE_FLAGS and f != "saturated" for f in o.flags):
            continue
        if not (np.isfinite(o.sigma_slope) and o.slope > 0):
            continue
        X = geometry.points_m[point_of[o.bracket]]
        centre = geometry.poses[o.camera].pose.t_world_from_cam
        to_cam = centre - X
        d = float(np.linalg.norm(to_cam))
        theta_e = math.acos(float(np.clip(to_cam @ up / d, -1.0, 1.0)))
        xy = intrinsics[o.camera].normalise(np.array([[o.u_px, o.v_px]]))[0]
        theta_c = math.atan(math.hypot(float(xy[0]), float(xy[1])))
        rows.append((cameras.index(o.camera), o.slope, o.sigma_slope, o.current_ma, d,
                     theta_c, theta_e, o.bracket))  # fmt: skip
    if not rows:
        raise CalibrationError("in-place: no usable sighting with a slope and a position")
    a = np.array(rows, dtype=np.float64)
    return Sightings(
        cameras=cameras,
        camera=a[:, 0].astype(int),
        slope=a[:, 1],
        sigma_slope=a[:, 2],
        current_ma=a[:, 3],
        distance_m=a[:, 4],
        theta_c_rad=a[:, 5],
        theta_e_rad=a[:, 6],
        bracket=a[:, 7].astype(int),
    )


# ------------------------------------------------------------------------------ joint fit


def _polynomial(a: np.ndarray, theta: np.ndarray) -> np.ndarray:
    t2 = theta**2
    return 1.0 + sum(a[..., i] * t2 ** (i + 1) for i in range(a.shape[-1]))


def _predict(params: np.ndarray, s: Sightings) -> np.ndarray:
    n = len(s.cameras)
    k = params[: 4 * n].reshape(n, 4)[s.camera]
    a = params[4 * n : 4 * n + POLY_ORDER * n].reshape(n, POLY_ORDER)[s.camera]
    m = params[-1]
    gain = _polynomial(a, s.theta_c_rad) * np.cos(s.theta_e_rad) ** m
    p = s.current_ma
    return gain * (k[:, 0] * p + k[:, 1]) / s.distance_m**2 + k[:, 2] * p + k[:, 3]


def _start(s: Sightings, m: float) -> np.ndarray:
    """Per camera k's from the on-axis fit with V = 1 and P = cos^m; a's 0; then m."""
    n = len(s.cameras)
    k = np.zeros((n, 4))
    for c in range(n):
        sel = s.of(c)
        d_eff = s.distance_m[sel] / np.sqrt(np.cos(s.theta_e_rad[sel]) ** m)
        k[c] = _fit_k(s, sel, d_eff).model.k
    return np.concatenate([k.ravel(), np.zeros(POLY_ORDER * n), [m]])


def _fit_k(s: Sightings, sel: np.ndarray, d_eff: np.ndarray, t_r: float = 0.0) -> DifferentialFit:
    """Eq. 4 written for slopes (Δt = 1 s): the bench's fit, on-axis-equivalent distances."""
    return fit_differential(
        np.ones(int(sel.sum())), s.current_ma[sel], d_eff, s.slope[sel],
        reference_exposure_s=t_r, variance=s.sigma_slope[sel] ** 2,
    )  # fmt: skip


def joint_fit(s: Sightings, m0: float) -> tuple[np.ndarray, float, float]:
    """Every camera's (k1, k3, k5, k6) and falloff polynomial and the shared ``m``: the
    parameter vector, σ of ``m`` and the relative RMS of the slopes' residuals."""
    params = _start(s, m0)
    rel = 0.005
    for _ in range(3):
        sigma = np.sqrt(s.sigma_slope**2 + (rel * s.slope) ** 2)
        result = least_squares(
            lambda p, sigma=sigma: (_predict(p, s) - s.slope) / sigma,
            params, loss="soft_l1", f_scale=ROBUST_SCALE, x_scale="jac", method="trf",
            xtol=1e-12, ftol=1e-12, max_nfev=400,
        )  # fmt: skip
        params = result.x
        r = (_predict(params, s) - s.slope) / s.slope
        noise = np.mean((s.sigma_slope / s.slope) ** 2)
        rel = max(math.sqrt(max(float(np.mean(r**2)) - noise, 0.0)), 1e-4)
    J = result.jac
    dof = max(s.slope.size - params.size, 1)
    variance = float(np.sum(result.fun**2)) / dof
    cov = variance * np.linalg.pinv(J.T @ J)
    return params, float(math.sqrt(max(cov[-1, -1], 0.0))), float(np.sqrt(np.mean(r**2)))


# ------------------------------------------------------------------------------ per camera


def _implied(wide: Sightings, c: int, params: np.ndarray) -> tuple[np.ndarray, ...]:
    """Camera ``c``'s sightings in ``wide`` (to θe 86°) as the falloff fit takes them: θc,
    each one's implied transmission V(θc) and its σ, from the joint fit's k's and m."""
    n = len(wide.cameras)
    k = params[: 4 * n].reshape(n, 4)[c]
    m = params[-1]
    on = wide.of(c)
    p, d = wide.current_ma[on], wide.distance_m[on]
    pattern = np.cos(wide.theta_e_rad[on]) ** m
    signal = wide.slope[on] - (k[2] * p + k[3])
    scale = d**2 / ((k[0] * p + k[1]) * pattern)
    return wide.theta_c_rad[on], signal * scale, wide.sigma_slope[on] * scale


def lens_groups(intrinsics: Sequence[Intrinsics]) -> list[list[int]]:
    """Cameras that carry the same lens, by index: the same image size, focal lengths
    within ``SAME_LENS_FOCAL_REL`` and radial distortion k1 within ``SAME_LENS_K1`` of the
    group's first camera. Their falloffs share the stop."""
    groups: list[list[int]] = []
    for i, k in enumerate(intrinsics):
        for g in groups:
            first = intrinsics[g[0]]
            if (
                (k.width, k.height) == (first.width, first.height)
                and abs(k.fx / first.fx - 1) <= SAME_LENS_FOCAL_REL
                and abs(k.fy / first.fy - 1) <= SAME_LENS_FOCAL_REL
                and abs(k.distortion[0] - first.distortion[0]) <= SAME_LENS_K1
            ):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def _falloffs(
    wide: Sightings, params: np.ndarray, intrinsics: Mapping[str, Intrinsics]
) -> list[FalloffFit]:
    """Every camera's natural falloff, the stop shared within each lens group."""
    names = wide.cameras
    samples = [_implied(wide, c, params) for c in range(len(names))]
    out: list[FalloffFit | None] = [None] * len(names)
    for group in lens_groups([intrinsics[n] for n in names]):
        fits = fit_natural_falloffs(
            [samples[c] for c in group], order=POLY_ORDER,
            table_to_rad=[image_max_theta_rad(intrinsics[names[c]]) for c in group],
        )  # fmt: skip
        for c, fit in zip(group, fits, strict=True):
            out[c] = fit
    return out


def _camera_result(
    s: Sightings, c: int, params: np.ndarray, falloff: FalloffFit, t_r: float
) -> CameraRadiometry:
    """One camera's k's from ``s`` (to θe 80°) with its fitted ``falloff``."""
    m = params[-1]
    sel = s.of(c)
    p, d = s.current_ma[sel], s.distance_m[sel]
    gain = falloff.falloff(s.theta_c_rad[sel]) * np.cos(s.theta_e_rad[sel]) ** m
    fit = _fit_k(s, sel, d / np.sqrt(gain), t_r)
    est = dataclasses.replace(fit.model, covariance=np.zeros((4, 4))).distance_from_slope(
        s.slope[sel], p, gain=gain
    )
    residual = np.where(est.valid, est.distance_m / d - 1.0, np.nan)
    return CameraRadiometry(
        camera=s.cameras[c],
        fit=fit,
        falloff=falloff,
        currents_ma=tuple(float(x) for x in np.unique(np.round(p, 3))),
        distances_m=(float(d.min()), float(d.max())),
        theta_c_max_rad=float(falloff.theta_rad.max()),
        range_residual_rel=residual[np.isfinite(residual)],
    )


def _wand_cameras(
    cameras: Mapping[str, WandCamera], result: InPlaceResult | None
) -> dict[str, WandCamera]:
    """The cameras for a bundle adjustment: without radiometry, or with the fitted one."""
    out = {}
    for c, cam in cameras.items():
        if result is None:
            out[c] = dataclasses.replace(cam, radiometric=None)
        else:
            r = result.cameras[c]
            out[c] = dataclasses.replace(cam, radiometric=r.fit.model, falloff=r.falloff.falloff)
    return out


def _subset(s: Sightings, keep: np.ndarray) -> Sightings:
    return dataclasses.replace(s, **{
        f.name: getattr(s, f.name)[keep] for f in dataclasses.fields(s) if f.name != "cameras"
    })  # fmt: skip


def fit_sightings(
    every: Sightings, intrinsics: Mapping[str, Intrinsics], m0: float, reference_exposure_s: float
) -> tuple[dict[str, CameraRadiometry], float, float, Sightings, float]:
    """Steps 2–3 on ``every`` sighting: per camera radiometry, ``m`` and its σ, the sightings
    the k's and ``m`` used (θe ≤ 80°; the falloff also those to 86°), the joint fit's RMS."""
    usable = every.sigma_slope <= MAX_SIGMA_REL * every.slope
    wide = _subset(every, usable & (every.theta_e_rad <= math.radians(FALLOFF_MAX_THETA_E_DEG)))
    s = _subset(every, usable & (every.theta_e_rad <= math.radians(MAX_THETA_E_DEG)))
    _check_spread(s)
    params, sigma_m, rms = joint_fit(s, m0)
    m = float(params[-1])
    if not m > 0:
        raise CalibrationError(f"in-place: the emitter's exponent m came out {m:.3g}, not > 0")
    falloffs = _falloffs(wide, params, intrinsics)
    per_camera = {
        name: _camera_result(s, c, params, falloffs[c], reference_exposure_s)
        for c, name in enumerate(s.cameras)
    }
    return per_camera, m, sigma_m, s, rms


def _radiometry(
    observations: Sequence[SpotObservation],
    geometry: WandResult,
    ired_axis: Sequence[float],
    m0: float,
    reference_exposure_s: float,
) -> InPlaceResult:
    every = sightings_from(observations, geometry, geometry.intrinsics, ired_axis)
    per_camera, m, sigma_m, s, rms = fit_sightings(
        every, geometry.intrinsics, m0, reference_exposure_s
    )
    return InPlaceResult(per_camera, EmitterPattern(m), sigma_m, geometry, s, rms)


def calibrate_in_place(
    observations: Sequence[SpotObservation],
    cameras: Mapping[str, WandCamera],
    floor_marks: Mapping[str, np.ndarray],
    *,
    reference_exposure_s: float,
    emitter: EmitterPattern = DATASHEET_EMITTER,
    ired_axis: Sequence[float] = (0.0, 0.0, 1.0),
    scale: str = "floor",
    known_distance: tuple[str, str, float] | None = None,
    rounds: int = 1,
) -> InPlaceResult:
    """Radiometry, falloff and emitter pattern fitted in place from a wand session's
    observations (slopes measured with each camera's response and measurement settings),
    with the poses. ``cameras``: intrinsics (the radiometric model is not needed);
    ``floor_marks``: surveyed marks the session's brackets name; ``scale``: ``"floor"`` or
    ``"distance"`` (``known_distance``: two named positions and their distance, m);
    ``emitter``: the datasheet pattern, the start for ``m``; ``rounds``: bundle adjustments
    with the fitted ranges after the first geometric one."""
    if scale not in ("floor", "distance"):
        raise CalibrationError(
            f"in-place: the scale comes from the floor marks or a known distance, not {scale!r}"
        )
    check_session(observations, list(cameras))
    geometry = calibrate_wand(
        _geometric(observations), _wand_cameras(cameras, None), floor_marks,
        emitter=emitter, ired_axis=ired_axis, scale=scale, known_distance=known_distance,
        max_nfev=BA_MAX_NFEV,
    )  # fmt: skip
    result = _radiometry(observations, geometry, ired_axis, emitter.m, reference_exposure_s)
    for _ in range(rounds):
        geometry = calibrate_wand(
            observations, _wand_cameras(cameras, result), floor_marks,
            emitter=result.emitter, ired_axis=ired_axis, scale=scale,
            known_distance=known_distance, max_nfev=BA_MAX_NFEV,
        )  # fmt: skip
        result = _radiometry(
            observations, geometry, ired_axis, result.emitter.m, reference_exposure_s
        )
    return result
