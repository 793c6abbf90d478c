"""Off-axis radiometry from captures: the camera's falloff V(θc) and an emitter's P(θe).

- **Camera falloff.** The camera turns on a pan-tilt head about its own centre while one IRED,
  pointing at it, stays put: distance and emitter angle are constant, so the spot's ΔE_r slope
  changes only with the off-axis angle θc of its pixel (from the calibrated intrinsics):
  ``slope = s0 · V(θc)``, s0 eliminated, so no distance or k's are needed. Two models:

  - an even polynomial ``V = 1 + Σ a_i θ^(2i)``, linear in (s0, s0·a_i): weighted least
    squares. It follows natural vignetting (cos θc, a pupil growing off axis, the filter) but
    not the sharp bend where a stop in front of the pupil starts to clip the beam;
  - **stop clipping** (mechanical vignetting): the share of the pupil (radius 1) that a stop
    of radius ρ at a distance δ in front of it lets through, the overlap of two circles
    ``C(δ tan θ; ρ)``, times ``1 + a1 θ² + a2 θ⁴``; nonlinear least squares from several
    starts.

  - **natural** (for sightings gathered in place, sparse and dim where the stop clips): the
    point source's natural vignetting ``cos θc`` times a pupil growing off axis,
    ``1 + b sin² θc``, times the stop's ``C(δ tan θ; ρ)``: three shape numbers, so the few
    sightings past the bend set only where and how steeply the stop clips, and the smooth
    part cannot bend to meet them. Cameras that carry the same lens may share the stop in
    one fit (:func:`fit_natural_falloffs`), each keeping its own pupil growth. Parameter
    sets drawn from its covariance give σ of V at every angle; the falloff is calibrated
    (``max_theta_rad``) only as far as that σ stays within ``MAX_SIGMA_FALLOFF``, and the
    fit says so in a note when it stops short of the last sighting.

  With ``auto``, the stop model is kept when its BIC is lower and at least
  ``MIN_CLIPPED_SPOTS`` spots lie past the angle where it starts to clip; otherwise the
  polynomial. A stop fit is stored as
  a table of V every ``TABLE_STEP_DEG`` (:class:`space.offaxis.Falloff`), from the axis to
  the image's corner when the intrinsics are known (the stop's shape carried on past the
  last spot, for reports: distances are given only up to the last spot's θc,
  ``max_theta_rad``), with the polynomial beside it for readers that know only polynomials.
- **Emitter pattern.** The IRED turns about itself on the camera's optical axis:
  ``slope = s0 · cos^m θe``, fitted as a line in log space. The datasheet half-angle gives
  the same pattern when no captures exist (:meth:`EmitterPattern.from_half_angle`).

Spots cut by the image border or without a slope are left out, with the reason.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from space.calibration.observe import SpotObservation
from space.errors import CalibrationError
from space.geometry import Intrinsics
from space.offaxis import EmitterPattern, Falloff

FALLOFF_ORDER = 6
FALLOFF_MODELS = ("auto", "polynomial", "stop", "natural")
MIN_FALLOFF_SPOTS = 8
MIN_CLIPPED_SPOTS = 3  # a stop fit is kept only if this many spots lie past its onset
TABLE_STEP_DEG = 0.25
STOP_ONSETS_DEG = (30.0, 40.0, 46.0, 52.0)  # starts of the stop fit
STOP_RADII = (2.0, 6.0)
SIGMA_REPORT_DEG = (30.0, 40.0, 45.0)
MAX_SIGMA_FALLOFF = 0.005  # the natural fit is calibrated while σ of V stays within this
SIGMA_DRAWS = 400  # parameter sets drawn for σ of a natural V
SIGMA_SEED = 20_262  # their fixed stream: the same fit, the same σ
WANTED_THETA_DEG = 45.0  # a natural fit calibrated less far says how to record more
UNUSABLE_FLAGS = ("border", "clipped", "no_estimate", "inconsistent", "low_signal", "saturated")


@dataclass(frozen=True, eq=False)
class FalloffFit:
    """``falloff`` V(θc) fitted to ``theta_rad`` (N,) and the relative transmissions
    ``relative`` (N,) = slope / s0; ``rms_rel``: RMS relative residual; ``left_out``: why
    brackets were not used; ``model``: ``"polynomial"`` or ``"stop"``; ``stop``: the stop's
    ``radius`` ρ and ``distance`` δ (pupil radii) and where it starts to clip, ``onset_deg``;
    ``sigma_rel`` (K,): a natural fit's relative σ of V at its table's angles; ``note``: why
    it is calibrated less far than its sightings reach (empty when it is not)."""

    falloff: Falloff
    theta_rad: np.ndarray = field(repr=False)
    relative: np.ndarray = field(repr=False)
    sigma_relative: np.ndarray = field(repr=False)
    rms_rel: float
    left_out: tuple[str, ...] = ()
    model: str = "polynomial"
    stop: dict[str, float] = field(default_factory=dict)
    sigma_rel: np.ndarray | None = field(default=None, repr=False)
    note: str = ""

    def sigma_at(self, theta_rad: np.ndarray | float) -> np.ndarray:
        """Relative σ of V at ``theta_rad`` (a natural fit's; NaN for the other models)."""
        if self.sigma_rel is None:
            return np.full(np.shape(theta_rad), math.nan)
        return np.interp(np.abs(theta_rad), self.falloff.table_theta_rad, self.sigma_rel)

    def info(self) -> dict[str, object]:
        out: dict[str, object] = {
            "method": "pan-tilt sweep",
            "fit": self.model,
            "spots": int(self.theta_rad.size),
            "rms_rel": self.rms_rel,
            "theta_max_deg": float(np.degrees(self.theta_rad.max())),
            **{f"stop_{k}": v for k, v in self.stop.items()},
        }
        if self.sigma_rel is not None:
            out["calibrated_to_deg"] = math.degrees(self.falloff.max_theta_rad)
            for a in SIGMA_REPORT_DEG:
                out[f"sigma_{a:g}deg_pct"] = 100 * float(self.sigma_at(math.radians(a)))
        if self.note:
            out["note"] = self.note
        return out


def circle_overlap(radius: float, offset: np.ndarray) -> np.ndarray:
    """Share of a unit circle inside a circle of ``radius`` ≥ 1 whose centre is ``offset``
    (any shape, same unit) away: 1 while it lies inside, 0 once they part."""
    o = np.abs(np.asarray(offset, dtype=np.float64))
    r = float(radius)
    out = np.where(o >= 1.0 + r, 0.0, 1.0)
    part = (o > r - 1.0) & (o < 1.0 + r)
    if np.any(part):
        x = o[part]
        a = np.arccos(np.clip((x * x + 1.0 - r * r) / (2.0 * x), -1.0, 1.0))
        b = np.arccos(np.clip((x * x + r * r - 1.0) / (2.0 * x * r), -1.0, 1.0))
        kite = np.sqrt(np.maximum((-x + 1 + r) * (x + 1 - r) * (x - 1 + r) * (x + 1 + r), 0.0))
        out[part] = (a + r * r * b - 0.5 * kite) / math.pi
    return out


def stop_falloff(params: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """The stop model's V at ``theta_rad`` (any shape); ``params`` (a1, a2, ρ, δ)."""
    a1, a2, radius, distance = params
    t2 = np.square(theta_rad)
    return (1.0 + a1 * t2 + a2 * t2 * t2) * circle_overlap(radius, distance * np.tan(theta_rad))


def natural_falloff(params: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """The natural model's V at ``theta_rad`` (any shape); ``params`` (b, ρ, δ): natural
    vignetting ``cos θ``, the pupil's growth ``1 + b sin² θ`` and the stop's share."""
    b, radius, distance = params
    theta = np.asarray(theta_rad, dtype=np.float64)
    smooth = np.cos(theta) * (1.0 + b * np.sin(theta) ** 2)
    return smooth * circle_overlap(radius, distance * np.tan(theta))


def _starts(s0: float, smooth: Sequence[float]):
    """Starting points of the stop fits: every onset and radius."""
    for onset in np.radians(STOP_ONSETS_DEG):
        for radius in STOP_RADII:
            yield [s0, *smooth, radius, (radius - 1.0) / math.tan(onset)]


def _onset_rad(radius: float, distance: float) -> float:
    """Where a stop of ``radius`` at ``distance`` (pupil radii) starts to clip the beam."""
    return math.atan((radius - 1.0) / distance)


def _table_grid(top_rad: float, table_to_rad: float | None) -> np.ndarray:
    """The angles (rad) of a fitted V's table: every ``TABLE_STEP_DEG`` from the axis to
    ``table_to_rad`` (not short of ``top_rad``, the last spot's), with both ends."""
    end = max(top_rad, table_to_rad or top_rad)
    grid = np.radians(np.arange(0.0, np.degrees(end), TABLE_STEP_DEG))
    return np.unique(np.r_[grid, top_rad, end])


def _fit_natural(thetas: Sequence[np.ndarray], ys: Sequence[np.ndarray],
                 weights: Sequence[np.ndarray]):  # fmt: skip
    """One natural fit over cameras that share a lens: each camera its own s0 and pupil
    growth b, the stop's (ρ, δ) shared. Parameters (s0_0, b_0, …, s0_n, b_n, ρ, δ); the
    best start's ``least_squares`` result."""
    n = len(thetas)

    def residuals(p: np.ndarray) -> np.ndarray:
        return np.concatenate([
            (p[2 * c] * natural_falloff([p[2 * c + 1], *p[-2:]], thetas[c]) - ys[c]) * weights[c]
            for c in range(n)
        ])  # fmt: skip

    lower = [0.0, -10.0] * n + [1.0 + 1e-6, 1e-3]
    upper = [np.inf, 10.0] * n + [1e3, 1e3]
    s0b = np.ravel([[float(np.max(y)), 0.0] for y in ys])  # each camera's s0 and b
    best = None
    for start in _starts(0.0, []):
        fit = least_squares(residuals, np.r_[s0b, start[1:]], bounds=(lower, upper),
                            x_scale="jac")  # fmt: skip
        if best is None or fit.cost < best.cost:
            best = fit
    return best


def _natural_sigma(fit, camera: int, grid: np.ndarray) -> np.ndarray:
    """Relative σ (K,) of ``camera``'s natural V at ``grid``: half the 16–84 % spread of V
    over ``SIGMA_DRAWS`` parameter sets drawn from the fit's covariance (scaled by its
    reduced χ² when over 1). Drawn, not linearised: near the stop's onset V depends on it
    as a 3/2 power, so a linear σ just before the fitted onset would say nothing of it."""
    J = fit.jac
    dof = max(J.shape[0] - J.shape[1], 1)
    cov = max(2.0 * float(fit.cost) / dof, 1.0) * np.linalg.pinv(J.T @ J)
    index = [2 * camera + 1, fit.x.size - 2, fit.x.size - 1]
    p = fit.x[index]
    draws = np.random.default_rng(SIGMA_SEED).multivariate_normal(
        p, cov[np.ix_(index, index)], SIGMA_DRAWS, method="eigh"
    )
    draws[:, 1] = np.maximum(draws[:, 1], 1.0 + 1e-6)  # a stop wider than the pupil
    draws[:, 2] = np.maximum(draws[:, 2], 1e-3)
    value = natural_falloff(p, grid)
    drawn = np.stack([natural_falloff(d, grid) for d in draws])
    low, high = np.percentile(drawn, [15.87, 84.13], axis=0)
    return 0.5 * (high - low) / np.maximum(value, 1e-12)


def _fit_stop(theta: np.ndarray, y: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, float]:
    """(s0, a1, a2, ρ, δ) and the weighted residual sum of squares of the best start."""
    best = None
    for start in _starts(float(np.max(y)), [-0.3, 0.0]):
        fit = least_squares(
            lambda p: (p[0] * stop_falloff(p[1:], theta) - y) * weight,
            start,
            bounds=([0.0, -10.0, -10.0, 1.0 + 1e-6, 1e-3], [np.inf, 10.0, 10.0, 1e3, 1e3]),
            x_scale="jac",
        )
        if best is None or fit.cost < best.cost:
            best = fit
    return best.x, 2.0 * float(best.cost)


def _bic(rss: float, n: int, parameters: int) -> float:
    return n * math.log(max(rss, 1e-300) / n) + parameters * math.log(n)


def fit_falloff(
    theta_rad: np.ndarray,
    slope: np.ndarray,
    sigma_slope: np.ndarray | None = None,
    *,
    order: int = FALLOFF_ORDER,
    model: str = "auto",
    table_to_rad: float | None = None,
) -> FalloffFit:
    """V(θ) from slopes (N,) measured at off-axis angles ``theta_rad`` (N,) of one IRED at a
    fixed distance and emitter angle. ``model``: ``"polynomial"`` (of ``order`` in θ²),
    ``"stop"``, ``"auto"`` (the lower BIC) or ``"natural"`` (calibrated as far as its σ
    allows); ``table_to_rad``: a stop or natural fit's table reaches this far (the image's
    largest θc; default the last spot's)."""
    if model not in FALLOFF_MODELS:
        raise CalibrationError(f"falloff: model must be one of {FALLOFF_MODELS}, got {model!r}")
    if model == "natural":
        return fit_natural_falloffs([(theta_rad, slope, sigma_slope)], order=order,
                                    table_to_rad=[table_to_rad])[0]  # fmt: skip
    theta, y, sigma, weight, polynomial, A, coef = _prepared(theta_rad, slope, sigma_slope, order)
    s0 = float(coef[0])
    top = float(theta.max())
    chosen, stop = polynomial, {}
    if model != "polynomial":
        params, rss_stop = _fit_stop(theta, y, weight)
        rss_poly = float(np.sum(((A @ coef - y) * weight) ** 2))
        n = theta.size
        radius, distance = float(params[3]), float(params[4])
        onset = _onset_rad(radius, distance)
        clipped = int(np.sum(theta > onset))  # spots that see the stop
        better = rss_stop < rss_poly and _bic(rss_stop, n, 5) < _bic(rss_poly, n, order + 1)
        if model == "stop" or (better and clipped >= MIN_CLIPPED_SPOTS):
            s0 = float(params[0])
            grid = _table_grid(top, table_to_rad)
            value = np.maximum(stop_falloff(params[1:], grid), 0.0)
            chosen = Falloff(polynomial.coefficients, top, grid, value / value[0])
            stop = {"radius": radius, "distance": distance, "onset_deg": math.degrees(onset)}
    relative = y / s0
    rms = float(np.sqrt(np.mean((relative - chosen(theta)) ** 2)))
    name = "stop" if stop else "polynomial"
    return FalloffFit(chosen, theta, relative, sigma / s0, rms, model=name, stop=stop)


def _prepared(theta_rad, slope, sigma_slope, order: int):
    """The checked angles, slopes, σ and weights (N,) each, and the polynomial fit: the
    falloff, its design matrix and coefficients (s0, s0·a_i)."""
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
    polynomial = Falloff(coef[1:] / s0, float(theta.max()))
    return theta, y, sigma, weight, polynomial, A, coef


def fit_natural_falloffs(
    samples: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    *,
    order: int = FALLOFF_ORDER,
    table_to_rad: Sequence[float | None] | None = None,
) -> list[FalloffFit]:
    """The natural model fitted to several cameras that share a lens, ``samples`` (angles,
    slopes, σ) per camera as :func:`fit_falloff` takes them: each its own on-axis slope and
    pupil growth, the stop shared (a lens's stop is where its barrel holds it, so the
    cameras' sightings past the bend pool). Each fit is calibrated up to the last angle
    where its σ of V is within ``MAX_SIGMA_FALLOFF`` (never past its last spot), its table
    reaching ``table_to_rad`` (per camera; default its last spot's)."""
    prepared = [_prepared(t, y, s, order) for t, y, s in samples]
    ends = list(table_to_rad) if table_to_rad is not None else [None] * len(prepared)
    fit = _fit_natural([p[0] for p in prepared], [p[1] for p in prepared],
                       [p[3] for p in prepared])  # fmt: skip
    radius, distance = (float(x) for x in fit.x[-2:])
    shared = {
        "radius": radius,
        "distance": distance,
        "onset_deg": math.degrees(_onset_rad(radius, distance)),
        "cameras_sharing": len(prepared),
    }
    out = []
    for c, (theta, y, sigma, _, polynomial, _, _) in enumerate(prepared):
        s0, b = float(fit.x[2 * c]), float(fit.x[2 * c + 1])
        top = float(theta.max())
        grid = _table_grid(top, ends[c])
        value = np.maximum(natural_falloff([b, radius, distance], grid), 0.0)
        sigma_rel = _natural_sigma(fit, c, grid)
        over = np.nonzero((grid <= top) & (sigma_rel > MAX_SIGMA_FALLOFF))[0]
        calibrated = top if over.size == 0 else float(grid[max(over[0] - 1, 0)])
        note = ""
        if calibrated < top:
            note = (
                f"falloff calibrated to {math.degrees(calibrated):.1f}°, where σ of V reaches "
                f"{100 * MAX_SIGMA_FALLOFF:g} % ({int(np.sum(theta > calibrated))} sightings "
                f"beyond, out to {math.degrees(top):.1f}°)"
            )
            if calibrated < math.radians(WANTED_THETA_DEG):
                note += (
                    f": short of {WANTED_THETA_DEG:g}°, spots past it get no distance; bring "
                    "the IRED into the image's corners (along the walls, held high)"
                )
        chosen = Falloff(polynomial.coefficients, calibrated, grid, value / value[0])
        relative = y / s0
        rms = float(np.sqrt(np.mean((relative - chosen(theta)) ** 2)))
        out.append(FalloffFit(
            chosen, theta, relative, sigma / s0, rms, model="natural",
            stop={"pupil_growth": b, **shared}, sigma_rel=sigma_rel, note=note,
        ))  # fmt: skip
    return out


def image_max_theta_rad(intrinsics: Intrinsics) -> float:
    """The largest off-axis angle θc (rad) of any pixel on the image's border."""
    w, h = intrinsics.width, intrinsics.height
    u = np.arange(w, dtype=np.float64)
    v = np.arange(h, dtype=np.float64)
    border = np.concatenate([
        np.column_stack([u, np.zeros(w)]), np.column_stack([u, np.full(w, h - 1.0)]),
        np.column_stack([np.zeros(h), v]), np.column_stack([np.full(h, w - 1.0), v]),
    ])  # fmt: skip
    xy = intrinsics.normalise(border)
    return float(np.arctan(np.hypot(xy[:, 0], xy[:, 1])).max())


def falloff_from_observations(
    observations: Sequence[SpotObservation], intrinsics: Intrinsics, *, model: str = "auto"
) -> FalloffFit:
    """Fit V(θc) to a pan-tilt sweep's observations (θc from ``intrinsics``; ``model`` as in
    :func:`fit_falloff`, a stop fit's table out to the image's corner)."""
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
        theta,
        np.array([o.slope for o in used]),
        np.array([o.sigma_slope for o in used]),
        model=model,
        table_to_rad=image_max_theta_rad(intrinsics),
    )
    return dataclasses.replace(fit, left_out=tuple(left_out))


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
