"""One IRED's 3D position from camera pixels and radiometric ranges: robust weighted least squares.

Residuals, each normalised by its standard deviation:
- reprojection, per observation: (project(X) − pixel) / σ_px, 2 values;
- range, where the camera gave one: (range_model(X) − range_m) / σ_range, with the emitter's
  radiation pattern P(θe) at the camera (see ``range_model``);
- an optional height prior: (z − h) / σ_h.

They are minimised with a robust loss (Huber by default) from a DLT start (two or more
cameras; the best of all camera pairs, so one wrong spot does not spoil it) or from bearing ×
range (one camera). Observations whose pixel χ² at the solution exceeds a gate are marked
outliers (unless that would leave a single camera of several: two rays that miss each other
do not say which is wrong), ranges whose χ² exceeds it are left out (a range can be off while
its pixel is right: a reflection, a partly hidden IRED), and the fit is repeated without
them. The
covariance is (JᵀJ)⁻¹ of the normalised residuals at the solution, with the Jacobian rows
scaled by the robust loss.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.special import chdtri  # χ² inverse survival (scipy.stats takes 0.3 s to import)

from space.fusion.dlt import triangulate_dlt, triangulate_normalised
from space.fusion.errors import FusionError
from space.fusion.range_model import (
    default_pattern,
    distance_from_range,
    pattern_terms,
    predict_range,
)
from space.geometry import CameraModel, project_cam_points

__all__ = [
    "PointObservation",
    "PointSolution",
    "PointSolutions",
    "solve_point",
    "solve_points",
    "stack_observations",
    "triangulate_dlt",
]

_LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")
# A start is judged with a gate this many times looser: the most cameras' pixels it explains
# roughly, then the fit and the strict gate decide.
_START_GATE_FACTOR = 9.0


@dataclass(frozen=True, eq=False)
class PointObservation:
    """One camera's view of one IRED.

    ``pixel_px`` (2,) distorted pixel of the spot centre, ``sigma_px`` its standard deviation
    (px, per axis); ``range_m`` the camera's on-axis-equivalent radiometric range with
    ``sigma_range_m`` (both or neither).
    """

    camera: CameraModel
    pixel_px: np.ndarray
    sigma_px: float
    range_m: float | None = None
    sigma_range_m: float | None = None

    def __post_init__(self) -> None:
        where = f"observation from camera {self.camera.id!r}"
        pixel = np.asarray(self.pixel_px, dtype=np.float64).reshape(-1)
        if pixel.shape != (2,) or not np.all(np.isfinite(pixel)):
            raise FusionError(f"{where}: pixel_px must be 2 finite numbers, got {self.pixel_px}")
        pixel.setflags(write=False)
        object.__setattr__(self, "pixel_px", pixel)
        if not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise FusionError(f"{where}: sigma_px must be > 0, got {self.sigma_px}")
        if (self.range_m is None) != (self.sigma_range_m is None):
            raise FusionError(f"{where}: range_m and sigma_range_m go together")
        if self.range_m is not None:
            if not (np.isfinite(self.range_m) and self.range_m > 0):
                raise FusionError(f"{where}: range_m must be > 0, got {self.range_m}")
            if not (np.isfinite(self.sigma_range_m) and self.sigma_range_m > 0):
                raise FusionError(f"{where}: sigma_range_m must be > 0, got {self.sigma_range_m}")


@dataclass(frozen=True, eq=False)
class PointSolution:
    """Result of ``solve_point``.

    ``position_m`` (3,); ``covariance_m2`` (3, 3); ``residuals`` (N, 3) normalised
    [u, v, range] per observation at the solution (range NaN where none was given);
    ``cameras`` the observations' camera ids, ``inliers`` (N,) bool which were used,
    ``ranges_used`` (N,) bool whose ranges were; ``cost``
    the final robust cost ½Σρ; ``ok`` whether the solution is trustworthy (converged,
    finite covariance, in front of every camera used), ``message`` why not.
    """

    position_m: np.ndarray
    covariance_m2: np.ndarray
    residuals: np.ndarray
    cameras: tuple[str, ...]
    inliers: np.ndarray
    cost: float
    ok: bool
    message: str = ""
    ranges_used: np.ndarray | None = None

    @property
    def cameras_used(self) -> tuple[str, ...]:
        """Ids of the inlier observations' cameras."""
        return tuple(c for c, used in zip(self.cameras, self.inliers, strict=True) if used)


class _Problem:
    """The observations stacked into arrays, and the residuals of any subset of them."""

    def __init__(
        self,
        observations: Sequence[PointObservation],
        emitter_axis: np.ndarray,
        emitter_pattern: Callable[[np.ndarray], np.ndarray] | None,
        height_prior_m: float | None,
        sigma_height_m: float,
    ) -> None:
        cams = [o.camera for o in observations]
        self.R = np.stack([c.pose.R_cam_from_world for c in cams])
        self.centre = np.stack([c.centre_m for c in cams])
        k = [c.intrinsics for c in cams]
        self.f = np.array([[i.fx, i.fy, i.cx, i.cy] for i in k])
        self.dist = np.stack([i.distortion for i in k])
        self.pixel = np.stack([o.pixel_px for o in observations])
        self.sigma = np.array([o.sigma_px for o in observations])
        self.has_range = np.array([o.range_m is not None for o in observations])
        self.range = np.array(
            [o.range_m if o.range_m is not None else np.nan for o in observations]
        )
        self.sigma_range = np.array(
            [o.sigma_range_m if o.sigma_range_m is not None else np.nan for o in observations]
        )
        self.use_range = self.has_range.copy()  # ranges not (yet) found to be outliers
        self.axis = emitter_axis
        self.pattern = emitter_pattern
        self.height = height_prior_m
        self.sigma_height = sigma_height_m

    def per_observation(self, point: np.ndarray, idx: np.ndarray, jacobian: bool):
        """Normalised residuals of observations ``idx`` at ``point``: pixel (n, 2), range (n,)
        (NaN where none) and, if asked, their gradients (n, 2, 3) and (n, 3)."""
        cam = np.einsum("nij,nj->ni", self.R[idx], point - self.centre[idx])
        f = self.f[idx]
        pixels, jac = project_cam_points(
            cam, f[:, 0], f[:, 1], f[:, 2], f[:, 3], self.dist[idx], jacobian=jacobian
        )
        sigma = self.sigma[idx]
        res_px = (pixels - self.pixel[idx]) / sigma[:, None]
        points = np.broadcast_to(point, (idx.size, 3))
        predicted, d_range = predict_range(points, self.centre[idx], self.axis, self.pattern)
        res_range = (predicted - self.range[idx]) / self.sigma_range[idx]
        if not jacobian:
            return res_px, res_range, None, None
        jac_px = (jac @ self.R[idx]) / sigma[:, None, None]
        jac_range = d_range / self.sigma_range[idx][:, None]
        return res_px, res_range, jac_px, jac_range

    def stacked(self, point: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All residuals of observations ``idx`` (plus the height prior) and their Jacobian."""
        res_px, res_range, jac_px, jac_range = self.per_observation(point, idx, jacobian=True)
        ranged = self.use_range[idx]
        parts = [res_px.reshape(-1), res_range[ranged]]
        jacs = [jac_px.reshape(-1, 3), jac_range[ranged]]
        if self.height is not None:
            parts.append(np.array([(point[2] - self.height) / self.sigma_height]))
            jacs.append(np.array([[0.0, 0.0, 1.0 / self.sigma_height]]))
        return np.concatenate(parts), np.concatenate(jacs)

    def chi2(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-observation χ² at ``point`` of the pixel (N,) (2 degrees of freedom) and of the
        range (N,) (1 degree of freedom; 0 where none was given)."""
        idx = np.arange(self.pixel.shape[0])
        res_px, res_range, _, _ = self.per_observation(point, idx, jacobian=False)
        return np.sum(res_px**2, axis=1), np.where(self.has_range, res_range**2, 0.0)

    def residual_table(self, point: np.ndarray) -> np.ndarray:
        idx = np.arange(self.pixel.shape[0])
        res_px, res_range, _, _ = self.per_observation(point, idx, jacobian=False)
        return np.column_stack([res_px, np.where(self.has_range, res_range, np.nan)])


def _cameras_in(cameras: Sequence[str], mask: np.ndarray) -> int:
    return len({c for c, used in zip(cameras, mask, strict=True) if used})


def _constrained(problem: _Problem, cameras: Sequence[str], mask: np.ndarray) -> bool:
    """Whether the observations in ``mask`` (with the height prior) fix a 3D point."""
    distinct = _cameras_in(cameras, mask)
    if distinct >= 2:
        return True
    if distinct == 1:
        return bool(np.any(problem.use_range[mask])) or problem.height is not None
    return False


def _single_camera_start(problem: _Problem, obs: Sequence[PointObservation], i: int) -> np.ndarray:
    """Bearing × range, else the ray meeting the height-prior plane."""
    camera = obs[i].camera
    ray = camera.rays_world(obs[i].pixel_px)
    if problem.has_range[i]:
        distance = distance_from_range(problem.range[i : i + 1], ray, problem.axis, problem.pattern)
        return camera.centre_m + ray[0] * distance[0]
    if problem.height is not None and abs(ray[0, 2]) > 1e-9:
        scale = (problem.height - camera.centre_m[2]) / ray[0, 2]
        if scale > 0:
            return camera.centre_m + ray[0] * scale
    raise FusionError(
        f"camera {camera.id!r}: one camera without range_m or a reachable height prior does "
        "not fix a 3D point"
    )


def _refine(problem: _Problem, point: np.ndarray, robust: bool = False) -> np.ndarray:
    """A few Gauss-Newton steps on every observation from ``point`` (with a Cauchy loss if
    ``robust``, so that outliers pull little)."""
    idx = np.arange(problem.pixel.shape[0])
    result = least_squares(
        lambda x: problem.stacked(x, idx)[0],
        point,
        jac=lambda x: problem.stacked(x, idx)[1],
        loss="cauchy" if robust else "linear",
        method="trf",
        max_nfev=10,
    )
    return result.x if np.all(np.isfinite(result.x)) else point


def _initial(
    problem: _Problem, obs: Sequence[PointObservation], limits: dict[int, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Starting point and inlier mask: DLT of all observations, refined, if every pixel
    agrees with it or there are only two cameras, else the best-supported (most cameras'
    pixels roughly explained, then most pixels and ranges inside their gates) of all
    pairwise DLT points and single-camera bearing × range points, each refined robustly on
    every observation."""
    n = len(obs)
    ids = [o.camera.id for o in obs]
    normalised = np.concatenate([o.camera.intrinsics.normalise(o.pixel_px) for o in obs])
    t = -np.einsum("nij,nj->ni", problem.R, problem.centre)
    if len(set(ids)) >= 2:
        try:
            point = triangulate_normalised(problem.R, t, normalised)
        except FusionError:
            point = None
        if point is not None:
            point = _refine(problem, point)  # DLT minimises an algebraic error, not pixels
            pixel_chi2, _ = problem.chi2(point)
            if np.all(pixel_chi2 < limits[2]) or len(set(ids)) == 2:
                # Two cameras' rays that miss each other do not say which one is wrong.
                return point, np.ones(n, dtype=bool)
    candidates = []
    for i, j in itertools.combinations(range(n), 2):
        if ids[i] != ids[j]:
            pair = np.array([i, j])
            try:
                candidates.append(
                    triangulate_normalised(problem.R[pair], t[pair], normalised[pair])
                )
            except FusionError:
                continue
    for i in range(n):
        if problem.has_range[i] or not candidates:
            try:
                candidates.append(_single_camera_start(problem, obs, i))
            except FusionError:
                continue
    if not candidates:
        raise FusionError("observations do not fix a 3D point (no usable pair or range)")
    best, best_key = None, None
    for start in candidates:
        point = _refine(problem, start, robust=True)
        pixel_chi2, range_chi2 = problem.chi2(point)
        inside = pixel_chi2 < limits[2] * _START_GATE_FACTOR
        ranges_inside = problem.has_range & (range_chi2 < limits[1])
        key = (
            _cameras_in(ids, inside),
            int(inside.sum() + ranges_inside.sum()),
            -float(
                np.minimum(pixel_chi2, limits[2]).sum() + np.minimum(range_chi2, limits[1]).sum()
            ),
        )
        if best_key is None or key > best_key:
            best, best_key = (point, inside), key
    point, inside = best
    if not _constrained(problem, ids, inside):
        inside = np.ones(n, dtype=bool)
    return point, inside


def solve_point(
    observations: Sequence[PointObservation],
    *,
    emitter_axis: Sequence[float] = (0.0, 0.0, 1.0),
    emitter_pattern: Callable[[np.ndarray], np.ndarray] | None = None,
    height_prior_m: float | None = None,
    sigma_height_m: float = 0.02,
    loss: str = "huber",
    loss_scale: float = 3.0,
    initial_m: Sequence[float] | None = None,
    gate_probability: float = 0.999,
) -> PointSolution:
    """Position of one IRED from one or more cameras' observations of it.

    ``observations``: pixels (and optionally radiometric ranges) of the same IRED, from one or
    more cameras. ``emitter_axis`` (3,): the IRED's axis in the room (up by default);
    ``emitter_pattern``: P(θe) callable, None for cos^m with a 60° half-angle, ``no_correction``
    to take ranges as distances. ``height_prior_m``/``sigma_height_m``: optional prior on the
    IRED's height z. ``loss``/``loss_scale``: scipy robust loss and its scale in standard
    deviations. ``initial_m`` (3,): a starting point instead of DLT / bearing × range.
    ``gate_probability``: χ² quantile above which an observation's pixel (and then the
    whole observation), or its range alone, is an outlier.

    One camera needs a range or a height prior. Raises FusionError on unusable input.
    """
    obs = list(observations)
    if not obs:
        raise FusionError("solve_point: no observations")
    if loss not in _LOSSES:
        raise FusionError(f"solve_point: loss {loss!r} is not one of {', '.join(_LOSSES)}")
    if not (np.isfinite(loss_scale) and loss_scale > 0):
        raise FusionError(f"solve_point: loss_scale must be > 0, got {loss_scale}")
    if height_prior_m is not None and not (
        np.isfinite(height_prior_m) and np.isfinite(sigma_height_m) and sigma_height_m > 0
    ):
        raise FusionError(
            f"solve_point: height prior {height_prior_m} m ± {sigma_height_m} m is not usable"
        )
    axis = np.asarray(emitter_axis, dtype=np.float64).reshape(-1)
    if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1e-9:
        raise FusionError(f"solve_point: emitter_axis must be a non-zero 3-vector, got {axis}")
    axis = axis / np.linalg.norm(axis)
    problem = _Problem(obs, axis, emitter_pattern, height_prior_m, sigma_height_m)
    ids = tuple(o.camera.id for o in obs)
    if not _constrained(problem, ids, np.ones(len(obs), dtype=bool)):
        raise FusionError(
            f"camera {ids[0]!r}: one camera without range_m or a height prior does not fix a "
            "3D point"
        )
    limits = {dof: float(chdtri(dof, 1.0 - gate_probability)) for dof in (1, 2)}

    if initial_m is not None:
        point = np.asarray(initial_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(point)):
            raise FusionError(f"solve_point: initial_m is not finite: {initial_m}")
        inliers = np.ones(len(obs), dtype=bool)
    else:
        point, inliers = _initial(problem, obs, limits)

    result = None
    for _ in range(4):
        idx = np.nonzero(inliers)[0]
        cache: dict[str, np.ndarray] = {}

        def fun(x: np.ndarray, idx: np.ndarray = idx, cache: dict = cache) -> np.ndarray:
            cache["x"] = x.copy()
            cache["res"], cache["jac"] = problem.stacked(x, idx)
            return cache["res"]

        def jac(x: np.ndarray, idx: np.ndarray = idx, cache: dict = cache) -> np.ndarray:
            if "x" not in cache or not np.array_equal(cache["x"], x):
                fun(x)
            return cache["jac"]

        result = least_squares(
            fun,
            point,
            jac=jac,
            loss=loss,
            f_scale=loss_scale,
            method="trf",
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
            max_nfev=200,
        )
        point = result.x
        pixel_chi2, range_chi2 = problem.chi2(point)
        updated = pixel_chi2 < limits[2]
        if _cameras_in(ids, updated) < 2 <= _cameras_in(ids, inliers):
            updated = inliers  # two rays that miss a little: neither is the outlier
        ranges = problem.use_range.copy()
        problem.use_range = problem.has_range & (range_chi2 < limits[1])
        if not _constrained(problem, ids, updated):
            problem.use_range = ranges
            break
        if np.array_equal(updated, inliers) and np.array_equal(ranges, problem.use_range):
            break
        inliers = updated
    return _solution(problem, obs, ids, point, inliers, result)


def _solution(
    problem: _Problem,
    obs: Sequence[PointObservation],
    ids: tuple[str, ...],
    point: np.ndarray,
    inliers: np.ndarray,
    result,
) -> PointSolution:
    jac = np.asarray(result.jac)
    information = jac.T @ jac
    messages = []
    if result.status <= 0:
        messages.append(f"least squares did not converge: {result.message}")
    if np.linalg.cond(information) > 1e14:
        messages.append("the observations leave the position unconstrained")
        covariance = np.full((3, 3), np.inf)
    else:
        covariance = np.linalg.inv(information)
        covariance = 0.5 * (covariance + covariance.T)
    behind = [
        o.camera.id
        for o, used in zip(obs, inliers, strict=True)
        if used and (o.camera.pose.to_cam(point)[0, 2] <= 0)
    ]
    if behind:
        messages.append(f"solution is behind camera(s) {', '.join(behind)}")
    return PointSolution(
        position_m=point,
        covariance_m2=covariance,
        residuals=problem.residual_table(point),
        cameras=ids,
        inliers=inliers,
        cost=float(result.cost),
        ok=not messages,
        message="; ".join(messages),
        ranges_used=problem.use_range & inliers,
    )


# ----------------------------------------------------------------------------- many points

_EPS = np.finfo(np.float64).eps


def _rho(loss: str, z: np.ndarray, derivatives: bool = True):
    """scipy's robust loss ρ(z), ρ'(z), ρ''(z) of squared scaled residuals ``z`` (any shape);
    ρ alone (and None, None) without ``derivatives``."""
    if loss == "linear":
        return (z, np.ones_like(z), np.zeros_like(z)) if derivatives else (z, None, None)
    if loss == "huber":
        inside = z <= 1.0
        root = np.sqrt(np.where(inside, 1.0, z))
        value = np.where(inside, z, 2.0 * root - 1.0)
        if not derivatives:
            return value, None, None
        return (
            value,
            np.where(inside, 1.0, 1.0 / root),
            np.where(inside, 0.0, -0.5 / (root * root * root)),
        )
    t = 1.0 + (z if loss != "arctan" else z * z)
    if loss == "soft_l1":
        value = 2.0 * (np.sqrt(t) - 1.0)
        return (value, t**-0.5, -0.5 * t**-1.5) if derivatives else (value, None, None)
    if loss == "cauchy":
        value = np.log1p(z)
        return (value, 1.0 / t, -1.0 / (t * t)) if derivatives else (value, None, None)
    value = np.arctan(z)  # arctan
    return (value, 1.0 / t, -2.0 * z / (t * t)) if derivatives else (value, None, None)


@dataclass(frozen=True, eq=False)
class PointSolutions:
    """Result of ``solve_points`` for P points seen through M observation slots.

    ``position_m`` (P, 3) and ``covariance_m2`` (P, 3, 3), NaN where a point was not solved;
    ``residuals`` (P, M, 3) normalised [u, v, range] (NaN where a slot has no observation or
    no range); ``inliers`` (P, M) and ``ranges_used`` (P, M) bool; ``cost`` (P,); ``ok`` (P,)
    whether each solution is trustworthy (as ``PointSolution.ok``), ``message`` (P,) why not;
    ``solved`` (P,) False where the observations do not fix a point (``message`` says why:
    what ``solve_point`` raises on them); ``cameras`` the slots' camera ids (M,);
    ``searched`` (P,) which points' start came from the search over camera pairs (the DLT
    of all their observations left a pixel outside its gate).
    """

    position_m: np.ndarray
    covariance_m2: np.ndarray
    residuals: np.ndarray
    inliers: np.ndarray
    ranges_used: np.ndarray
    cost: np.ndarray
    ok: np.ndarray
    solved: np.ndarray
    message: tuple[str, ...]
    cameras: tuple[str, ...]
    present: np.ndarray
    searched: np.ndarray | None = None

    def __len__(self) -> int:
        return self.position_m.shape[0]

    def solution(self, index: int) -> PointSolution:
        """Point ``index`` as ``solve_point`` gives it (its observations in slot order);
        raises FusionError where it was not solved."""
        if not self.solved[index]:
            raise FusionError(self.message[index])
        slots = np.nonzero(self.present[index])[0]
        return PointSolution(
            position_m=self.position_m[index],
            covariance_m2=self.covariance_m2[index],
            residuals=self.residuals[index, slots],
            cameras=tuple(self.cameras[m] for m in slots),
            inliers=self.inliers[index, slots],
            cost=float(self.cost[index]),
            ok=bool(self.ok[index]),
            message=self.message[index],
            ranges_used=self.ranges_used[index, slots],
        )


class _Batch:
    """P points' observations through M slots as arrays, and their residuals at P points."""

    def __init__(self, cameras, pixels, sigma, ranges, sigma_ranges, axis, pattern, height, sh):
        self.cams = list(cameras)
        self.R = np.stack([c.pose.R_cam_from_world for c in self.cams])  # (M, 3, 3)
        self.centre = np.stack([c.centre_m for c in self.cams])  # (M, 3)
        t = -(self.R @ self.centre[:, :, None])
        self.projection = np.concatenate([self.R, t], axis=2)  # (M, 3, 4) [R | t]
        k = [c.intrinsics for c in self.cams]
        self.f = np.array([[i.fx, i.fy, i.cx, i.cy] for i in k])
        self.dist = np.stack([i.distortion for i in k])
        self.present = np.all(np.isfinite(pixels), axis=2)  # (P, M)
        self.pixel = np.where(self.present[:, :, None], pixels, 0.0)
        self.sigma = np.where(self.present, sigma, 1.0)
        self.has_range = self.present & np.isfinite(ranges)
        self.range = np.where(self.has_range, ranges, 1.0)
        self.sigma_range = np.where(self.has_range, sigma_ranges, 1.0)
        self.use_range = self.has_range.copy()
        # _Gathered's planes: per slot R row by row, the centre, fx fy cx cy and the
        # distortion (21, M); per point and slot the pixel, σ_px, the range and its σ (5, P·M).
        self.slot_planes = np.concatenate(
            [self.R.reshape(-1, 9), self.centre, self.f, self.dist], axis=1
        ).T.copy()
        self.point_planes = np.stack(
            [*np.moveaxis(self.pixel, -1, 0), self.sigma, self.range, self.sigma_range]
        ).reshape(5, -1)
        self.axis = axis
        self.pattern = default_pattern() if pattern is None else pattern
        self.has_height = np.isfinite(height)  # (P,)
        self.height = np.where(self.has_height, height, 0.0)
        self.sigma_height = sh
        ids = [c.id for c in self.cams]
        distinct = sorted(set(ids))
        self.groups = np.zeros((len(ids), len(distinct)))  # slot -> camera one-hot (M, G)
        self.groups[np.arange(len(ids)), [distinct.index(i) for i in ids]] = 1.0

    def cameras_in(self, mask: np.ndarray) -> np.ndarray:
        """Distinct cameras among each point's slots in ``mask`` (P, M) -> (P,)."""
        return np.count_nonzero(mask.astype(np.float64) @ self.groups, axis=1)

    def constrained(self, rows: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Whether each point ``rows`` (n,) is fixed by its slots in ``mask`` (n, M) with its
        height prior (n,)."""
        distinct = self.cameras_in(mask)
        single = np.any(self.use_range[rows] & mask, axis=1) | self.has_height[rows]
        return (distinct >= 2) | ((distinct == 1) & single)

    def chi2(self, points: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel χ² (n, M) (inf where no observation) and range χ² (n, M) (0 where none)."""
        seen = _Gathered(self, rows, self.present[rows])
        res_px, res_range, _, _ = seen.residuals(points, jacobian=False)
        pixel = seen.scatter(np.sum(res_px**2, axis=0), np.inf)
        ranged = np.take_along_axis(self.has_range[rows], seen.slots, axis=1)
        return pixel, seen.scatter(np.where(ranged, res_range**2, 0.0), 0.0)

    def table(self, points: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Normalised residuals [u, v, range] (n, M, 3), NaN where a slot has no observation
        or no range."""
        seen = _Gathered(self, rows, self.present[rows])
        res_px, res_range, _, _ = seen.residuals(points, jacobian=False)
        ranged = np.take_along_axis(self.has_range[rows], seen.slots, axis=1)
        values = np.stack([*res_px, np.where(ranged, res_range, np.nan)], axis=2)
        return seen.scatter(values, np.nan)


def _range_planes(delta: np.ndarray, axis: np.ndarray, pattern, jacobian: bool):
    """``predict_range`` with each coordinate a plane: ``delta`` (3, ...) IRED − camera
    centre in m, ``axis`` (3,) the IRED's unit axis. Returns the range (...) and, if asked,
    its gradient in the IRED's position (3, ...) (else None)."""
    pattern = default_pattern() if pattern is None else pattern
    distance = np.maximum(np.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2), 1e-9)
    unit = -delta / distance  # towards the camera
    cos_raw = unit[0] * axis[0] + unit[1] * axis[1] + unit[2] * axis[2]
    cos_theta, clamped, intensity, slope, scale = pattern_terms(cos_raw, pattern)
    range_m = distance * scale
    if not jacobian:
        return range_m, None
    # d(cos θ)/d(C − X) = (axis − cos θ · unit) / d; zero where clamped.
    factor = np.where(clamped, 0.0, 0.5 * range_m * slope / intensity / distance)
    gradient = np.empty(delta.shape)
    for i in range(3):
        gradient[i] = factor * (axis[i] - cos_theta * unit[i]) - unit[i] * scale
    return range_m, gradient


class _Gathered:
    """The observations of n points in the slots of ``mask`` (n, M), packed to the left into
    (n, K) columns (K the most any of them has; ``valid`` (n, K) False in the padding), each
    quantity a contiguous (n, K) plane of ``data`` (C, n, K), so that the work grows with the
    observations there are, not with every slot of the room, and runs on whole planes."""

    # Planes of ``data``: R_cam_from_world row by row, the camera centre, fx fy cx cy, the
    # distortion, the pixel, σ_px, the range and its σ, and the masks as 0/1.
    _R, _CENTRE, _F, _DIST, _PIXEL, _SIGMA, _RANGE, _SIGMA_RANGE, _VALID, _RANGED = (
        slice(0, 9), slice(9, 12), slice(12, 16), slice(16, 21), slice(21, 23), 23, 24, 25, 26,
        27,
    )  # fmt: skip

    def __init__(self, batch: _Batch, rows: np.ndarray, mask: np.ndarray) -> None:
        self.batch = batch
        count = mask.sum(axis=1)
        width = max(int(count.max(initial=0)), 1)
        self.rows = rows
        point, slot = np.nonzero(mask)  # point by point, slots in order
        column = np.arange(point.size) - np.repeat(np.cumsum(count) - count, count)
        self.slots = np.zeros((rows.size, width), dtype=np.intp)  # (n, K); slot 0 in padding
        self.valid = np.zeros((rows.size, width), dtype=bool)
        self.slots[point, column] = slot
        self.valid[point, column] = True
        flat = (rows[:, None] * len(batch.cams) + self.slots).reshape(-1)
        self.data = np.empty((28, *self.slots.shape))
        planes = self.data.reshape(28, -1)
        np.take(batch.slot_planes, self.slots.reshape(-1), axis=1, out=planes[:21])
        np.take(batch.point_planes, flat, axis=1, out=planes[21:26])
        planes[26] = self.valid.reshape(-1)
        planes[27] = batch.use_range.reshape(-1)[flat] & self.valid.reshape(-1)
        self.has_height = batch.has_height[rows]
        self.height = batch.height[rows]

    def take(self, which: np.ndarray) -> _Gathered:
        """The points ``which`` (indices into these n) alone."""
        part = object.__new__(_Gathered)
        part.batch = self.batch
        for name in ("rows", "slots", "valid", "has_height", "height"):
            setattr(part, name, getattr(self, name)[which])
        part.data = np.take(self.data, which, axis=1)
        return part

    def scatter(self, values: np.ndarray, fill: float) -> np.ndarray:
        """(n, K, ...) values back into their slots: (n, M, ...), ``fill`` elsewhere."""
        n = self.rows.size
        out = np.full((n, len(self.batch.cams), *values.shape[2:]), fill)
        point = np.broadcast_to(np.arange(n)[:, None], self.slots.shape)
        out[point[self.valid], self.slots[self.valid]] = values[self.valid]
        return out

    def residuals(self, points: np.ndarray, jacobian: bool):
        """Normalised residuals at ``points`` (n, 3): pixel (2, n, K), range (n, K) and, if
        asked, their gradients (2, 3, n, K) and (3, n, K), each component a plane."""
        data = self.data
        n, width = self.valid.shape
        R = data[self._R]  # (9, n, K): R_cam_from_world row by row
        centre = data[self._CENTRE]
        delta = points.T[:, :, None] - centre
        cam = np.empty((3, n, width))
        for i in range(3):
            cam[i] = R[3 * i] * delta[0] + R[3 * i + 1] * delta[1] + R[3 * i + 2] * delta[2]
        f = data[self._F].reshape(4, -1)
        pixels, jac = project_cam_points(
            cam.reshape(3, -1).T, f[0], f[1], f[2], f[3], data[self._DIST].reshape(5, -1).T,
            jacobian=jacobian,
        )  # fmt: skip
        sigma = data[self._SIGMA]
        res_px = (pixels.T.reshape(2, n, width) - data[self._PIXEL]) / sigma
        predicted, d_range = _range_planes(delta, self.batch.axis, self.batch.pattern, jacobian)
        sigma_range = data[self._SIGMA_RANGE]
        res_range = (predicted - data[self._RANGE]) / sigma_range
        if not jacobian:
            return res_px, res_range, None, None
        jac_cam = np.ascontiguousarray(jac.reshape(-1, 6).T).reshape(6, n, width)
        jac_px = np.empty((2, 3, n, width))
        for a in range(2):
            row = jac_cam[3 * a : 3 * a + 3] / sigma
            for j in range(3):  # d(pixel)/d(world) = d(pixel)/d(cam) · R_cam_from_world
                jac_px[a, j] = row[0] * R[j] + row[1] * R[3 + j] + row[2] * R[6 + j]
        jac_range = d_range / sigma_range
        return res_px, res_range, jac_px, jac_range

    def stacked(self, points: np.ndarray, jacobian: bool = True):
        """Every point's residuals (n, 3K + 1) and, if asked, their gradients (3, n, 3K + 1)
        (else None), zero where a residual is not used (padding, an unused range, no height
        prior)."""
        res_px, res_range, jac_px, jac_range = self.residuals(points, jacobian)
        valid, ranged = self.data[self._VALID], self.data[self._RANGED]
        height = self.has_height / self.batch.sigma_height
        res = np.concatenate(
            [
                res_px[0] * valid,
                res_px[1] * valid,
                res_range * ranged,
                ((points[:, 2] - self.height) * height)[:, None],
            ],
            axis=1,
        )
        if not jacobian:
            return res, None
        height_jac = np.zeros((3, points.shape[0], 1))
        height_jac[2, :, 0] = height
        jac = np.concatenate(
            [jac_px[0] * valid, jac_px[1] * valid, jac_range * ranged, height_jac], axis=2
        )
        return res, jac


_CHUNK_POINTS = 2048


def _fit(batch, points, rows, inliers, loss, scale, *, tolerance=1e-12, max_iterations=100):
    """Robust least squares of each point ``rows`` from ``points`` (n, 3) on its ``inliers``
    (n, M): damped Gauss-Newton on the robust cost with scipy's loss scaling (the same
    stationary point ``least_squares`` finds). Returns the points, the information JᵀJ of
    the loss-scaled Jacobians (n, 3, 3), the costs (n,) and whether each converged (n,).

    The points go through in chunks of ``_CHUNK_POINTS``, those with as many observations
    together (a chunk's planes are as wide as its most-observed point): each point's fit is
    its own, and a chunk's arrays stay in the processor's cache where all n points' would
    not."""
    order = np.argsort(inliers.sum(axis=1), kind="stable")
    parts = [
        _fit_chunk(batch, points[chunk], rows[chunk], inliers[chunk], loss, scale, tolerance,
                   max_iterations)
        for chunk in np.array_split(order, -(-rows.size // _CHUNK_POINTS))
    ]  # fmt: skip
    if not parts:
        return points.copy(), np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0, dtype=bool)
    back = np.argsort(order)
    return tuple(np.concatenate(values)[back] for values in zip(*parts, strict=True))


def _fit_chunk(batch, points, rows, inliers, loss, scale, tolerance, max_iterations):
    """``_fit`` of a few points at once. Unless most of the last trial steps were taken, a
    trial's cost is evaluated alone and the gradient and the information only where the step
    is taken (most trials of a robust fit from a far start are not)."""
    gathered = _Gathered(batch, rows, inliers)
    at = np.arange(rows.size)  # the points in ``gathered``

    def robust(res: np.ndarray, derivatives: bool = True):
        z = (res / scale) ** 2
        with np.errstate(over="ignore"):  # far starts: ρ''(z) underflows to 0 as it should
            rho = _rho(loss, z, derivatives)
        return 0.5 * scale**2 * rho[0].sum(axis=1), z, rho

    def evaluate(part: _Gathered, trial: np.ndarray):
        res, jac = part.stacked(trial)
        cost, z, (_, rho1, rho2) = robust(res)
        grad = (jac * (rho1 * res)).sum(axis=2).T
        weight = np.maximum(rho1 + 2.0 * rho2 * z, _EPS) if loss != "linear" else rho1
        scaled = jac * np.sqrt(weight)
        information = np.empty((res.shape[0], 3, 3))
        for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
            information[:, i, j] = information[:, j, i] = (scaled[i] * scaled[j]).sum(axis=1)
        return cost, grad, information

    x = points.copy()
    n = x.shape[0]
    cost, grad, information = evaluate(gathered, x)
    damping = np.zeros(n)
    converged = np.zeros(n, dtype=bool)
    taken = 0.0  # the share of the last trial steps that were taken
    for _ in range(max_iterations):
        todo = np.nonzero(~converged)[0]
        if todo.size == 0:
            break
        if todo.size < at.size:
            gathered, at = gathered.take(np.searchsorted(at, todo)), todo
        step = _damped_step(information[todo], grad[todo], damping[todo])
        trial = x[todo] + step
        full = taken > 0.5  # most steps were taken last time: the Jacobian at every trial
        if full:
            t_cost, t_grad, t_information = evaluate(gathered, trial)
        else:
            t_cost = robust(gathered.stacked(trial, jacobian=False)[0], derivatives=False)[0]
        better = np.isfinite(t_cost) & (t_cost <= cost[todo])
        good = todo[better]
        taken = good.size / todo.size
        small = np.linalg.norm(step, axis=1) <= tolerance * (
            tolerance + np.linalg.norm(x[todo], axis=1)
        )
        flat = np.abs(cost[todo] - t_cost) <= tolerance * np.maximum(cost[todo], 1e-300)
        x[good] = trial[better]
        if full:
            cost[good], grad[good] = t_cost[better], t_grad[better]
            information[good] = t_information[better]
        elif good.size:
            part = gathered if good.size == todo.size else gathered.take(np.nonzero(better)[0])
            cost[good], grad[good], information[good] = evaluate(part, x[good])
        damping[good] = np.where(damping[good] > 0, damping[good] / 10.0, 0.0)
        bad = todo[~better]
        damping[bad] = np.where(damping[bad] > 0, damping[bad] * 10.0, 1e-6)
        converged[todo[(better & (small | flat)) | (~better & small)]] = True
        converged[todo[damping[todo] > 1e12]] = True
    return x, information, cost, converged


def _damped_step(hessian: np.ndarray, grad: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """Levenberg-Marquardt steps −(H + λ·diag(H))⁻¹ g of n points at once: ``hessian``
    (n, 3, 3), ``grad`` (n, 3), ``damping`` λ (n,). The 3 × 3 systems are solved by their
    adjugate, a plane per entry (far cheaper than a batched LAPACK solve of tiny matrices);
    a singular one gets the least-norm step."""
    lifted = hessian.copy()
    diagonal = np.einsum("nii->ni", lifted)
    diagonal += damping[:, None] * np.maximum(diagonal, 1e-12)
    (a, b, c), (d, e, f), (g, h, i) = np.moveaxis(lifted, 0, -1)
    cofactor = np.stack(
        [
            [e * i - f * h, c * h - b * i, b * f - c * e],
            [f * g - d * i, a * i - c * g, c * d - a * f],
            [d * h - e * g, b * g - a * h, a * e - b * d],
        ]
    )  # (3, 3, n): the adjugate
    determinant = a * cofactor[0, 0] + b * cofactor[1, 0] + c * cofactor[2, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        step = -np.einsum("ijn,nj->ni", cofactor, grad) / determinant[:, None]
    singular = ~np.all(np.isfinite(step), axis=1) | (determinant == 0.0)
    if np.any(singular):
        step[singular] = -(np.linalg.pinv(lifted[singular]) @ grad[singular][:, :, None])[:, :, 0]
    return step


def _as_per_point(value, shape: tuple[int, ...], what: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    try:
        return np.broadcast_to(array, shape).astype(np.float64)
    except ValueError:
        raise FusionError(f"solve_points: {what} has shape {array.shape}, not {shape}") from None


def _check_batch(pixels, sigma, ranges, sigma_ranges, present) -> None:
    """One line naming the first point and slot whose values are not usable."""
    checks = (
        (np.isnan(pixels[..., 0]) != np.isnan(pixels[..., 1]), "pixel_px has one NaN coordinate"),
        (~np.isnan(pixels).all(axis=2) & ~present, "pixel_px is not finite"),
        (present & ~(np.isfinite(sigma) & (sigma > 0)), "sigma_px must be > 0"),
        (np.isfinite(ranges) != np.isfinite(sigma_ranges), "range_m and sigma_range_m go together"),
        (np.isfinite(ranges) & ~(ranges > 0), "range_m must be > 0"),
        (np.isfinite(sigma_ranges) & ~(sigma_ranges > 0), "sigma_range_m must be > 0"),
        (~np.isnan(ranges) & ~np.isfinite(ranges), "range_m is not finite (NaN: no range)"),
    )
    for bad, what in checks:
        if np.any(bad):
            p, m = np.argwhere(bad)[0]
            raise FusionError(f"solve_points: point {p}, slot {m}: {what}")


def _normalised(batch: _Batch, rows: np.ndarray) -> np.ndarray:
    """Undistorted normalised coordinates (n, M, 2) of the points ``rows``' pixels (0 where
    a slot is empty)."""
    present = batch.present[rows]
    normalised = np.zeros((rows.size, len(batch.cams), 2))
    for j, camera in enumerate(batch.cams):
        seen = present[:, j]
        if np.any(seen):
            normalised[seen, j] = camera.intrinsics.normalise(batch.pixel[rows[seen], j])
    return normalised


def _dlt(batch: _Batch, mask: np.ndarray, normalised: np.ndarray) -> np.ndarray:
    """DLT of each point from its slots in ``mask`` (n, M) (``triangulate_normalised``);
    (n, 3), NaN where the rays are parallel."""
    projection = batch.projection
    x, y = normalised[:, :, 0:1], normalised[:, :, 1:2]
    weight = mask[:, :, None]
    system = np.concatenate(
        [(x * projection[:, 2] - projection[:, 0]) * weight,
         (y * projection[:, 2] - projection[:, 1]) * weight],
        axis=1,
    )  # fmt: skip
    return _null_point(system)


def _dlt_slots(batch: _Batch, slots: np.ndarray, normalised: np.ndarray) -> np.ndarray:
    """DLT of each point from the slots ``slots`` (n, k) alone, ``normalised`` (n, k, 2)
    their undistorted normalised coordinates; (n, 3), NaN where the rays are parallel."""
    projection = batch.projection[slots]  # (n, k, 3, 4)
    x, y = normalised[:, :, 0:1], normalised[:, :, 1:2]
    system = np.concatenate(
        [x * projection[:, :, 2] - projection[:, :, 0],
         y * projection[:, :, 2] - projection[:, :, 1]],
        axis=1,
    )  # fmt: skip
    return _null_point(system)


def _null_point(system: np.ndarray) -> np.ndarray:
    """The points (n, 3) whose homogeneous coordinates are the null vectors of ``system``
    (n, rows, 4) in least squares; NaN where that point is at infinity."""
    homogeneous = np.linalg.eigh(np.swapaxes(system, 1, 2) @ system)[1][:, :, 0]
    finite = np.abs(homogeneous[:, 3]) >= 1e-12 * np.linalg.norm(homogeneous[:, :3], axis=1)
    return (
        np.where(finite[:, None], homogeneous[:, :3], np.nan)
        / np.where(finite, homogeneous[:, 3], 1.0)[:, None]
    )


def _bearing(batch: _Batch, rows: np.ndarray, slot: np.ndarray, normalised: np.ndarray):
    """``_single_camera_start`` of each point ``rows`` from its slot ``slot`` (n,):
    bearing × range, else the ray meeting the height-prior plane; (n, 3), NaN where neither."""
    direction = np.concatenate([normalised, np.ones((slot.size, 1))], axis=1)
    ray = (np.swapaxes(batch.R[slot], 1, 2) @ direction[:, :, None])[:, :, 0]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    centre = batch.centre[slot]
    ranged = batch.has_range[rows, slot]
    distance = np.full(slot.size, np.nan)
    if np.any(ranged):
        distance[ranged] = distance_from_range(
            batch.range[rows[ranged], slot[ranged]], ray[ranged], batch.axis, batch.pattern
        )
    height = batch.has_height[rows] & ~ranged & (np.abs(ray[:, 2]) > 1e-9)
    to_plane = (batch.height[rows] - centre[:, 2]) / np.where(height, ray[:, 2], 1.0)
    height &= to_plane > 0
    distance[height] = to_plane[height]
    return centre + ray * distance[:, None]


def _starts(batch: _Batch, rows: np.ndarray, limits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``solve_point``'s starting point and inlier mask for each point ``rows``: the DLT of
    every observation refined, if every pixel agrees with it (or two cameras); one camera's
    only observation's bearing × range (or the ray meeting the height-prior plane); else the
    best-supported candidate of ``_search``. Returns the points (n, 3), the inliers (n, M),
    whether no start exists at all (n,) and which points went to the search (n,)."""
    n = rows.size
    present = batch.present[rows]
    distinct = batch.cameras_in(present)
    points = np.full((n, 3), np.nan)
    inliers = present.copy()
    found = np.zeros(n, dtype=bool)
    normalised = _normalised(batch, rows)
    multi = np.nonzero(distinct >= 2)[0]
    if multi.size:
        dlt = _dlt(batch, present[multi], normalised[multi])
        finite = np.all(np.isfinite(dlt), axis=1)
        use = multi[finite]
        if use.size:
            refined, _, _, _ = _fit(batch, dlt[finite], rows[use], present[use], "linear", 1.0)
            pixel_chi2, _ = batch.chi2(refined, rows[use])
            agree = np.all(pixel_chi2 < limits[2], axis=1, where=present[use])
            agree |= distinct[use] == 2
            points[use[agree]] = refined[agree]
            found[use[agree]] = True
    single = np.nonzero((distinct == 1) & (present.sum(axis=1) == 1))[0]
    none = np.zeros(n, dtype=bool)
    if single.size:
        slot = np.argmax(present[single], axis=1)
        start = _bearing(batch, rows[single], slot, normalised[single, slot])
        ok = np.all(np.isfinite(start), axis=1)
        points[single[ok]] = start[ok]
        found[single] = ok
        none[single[~ok]] = True
    searched = ~found & ~none
    rest = np.nonzero(searched)[0]
    if rest.size:
        points[rest], inliers[rest], none[rest] = _search(
            batch, rows[rest], normalised[rest], limits
        )
    return points, inliers, none, searched


def _search(batch: _Batch, rows: np.ndarray, normalised: np.ndarray, limits):
    """``solve_point``'s search for a start (an outlier among three or more cameras, or no
    DLT): every camera pair's DLT point and every ranged observation's bearing × range, each
    refined with a Cauchy loss on every observation; the best supported (most cameras' pixels
    roughly explained, then most pixels and ranges inside their gates, then the smallest
    capped χ²; the first on ties) wins. Returns points (n, 3), inliers (n, M), none (n,)."""
    n, m = rows.size, len(batch.cams)
    present = batch.present[rows]
    group = np.argmax(batch.groups, axis=1)
    pairs = np.array(
        [(i, j) for i, j in itertools.combinations(range(m), 2) if group[i] != group[j]],
        dtype=np.intp,
    ).reshape(-1, 2)
    # Every point's pairs of observations from two cameras, pair by pair (solve_point's order
    # for each point).
    pair, which = np.nonzero((present[:, pairs[:, 0]] & present[:, pairs[:, 1]]).T)
    slots = pairs[pair]
    point = _dlt_slots(batch, slots, normalised[which[:, None], slots])
    finite = np.all(np.isfinite(point), axis=1)
    owner, starts = [which[finite]], [point[finite]]
    has = np.zeros(n, dtype=bool)
    for k in owner:
        has[k] = True
    for i in range(m):
        which = np.nonzero(present[:, i] & (batch.has_range[rows, i] | ~has))[0]
        if which.size:
            slot = np.full(which.size, i)
            point = _bearing(batch, rows[which], slot, normalised[which, i])
            finite = np.all(np.isfinite(point), axis=1)
            owner.append(which[finite])
            starts.append(point[finite])
            has[which[finite]] = True
    points = np.full((n, 3), np.nan)
    inliers = present.copy()
    if not any(len(k) for k in owner):
        return points, inliers, ~has
    owner_all = np.concatenate(owner)
    # solve_point's least_squares stops at 10 evaluations of the residuals: the start's and
    # those of 9 trial steps.
    refined, _, _, _ = _fit(
        batch, np.concatenate(starts), rows[owner_all], present[owner_all], "cauchy", 1.0,
        max_iterations=9,
    )  # fmt: skip
    pixel_chi2, range_chi2 = batch.chi2(refined, rows[owner_all])
    inside = pixel_chi2 < limits[2] * _START_GATE_FACTOR
    ranges_inside = batch.has_range[rows[owner_all]] & (range_chi2 < limits[1])
    spread = np.where(present[owner_all], np.minimum(pixel_chi2, limits[2]), 0.0).sum(axis=1)
    spread += np.minimum(range_chi2, limits[1]).sum(axis=1)
    keys = (
        np.arange(owner_all.size),
        spread,
        -(inside.sum(axis=1) + ranges_inside.sum(axis=1)),
        -batch.cameras_in(inside),
        owner_all,
    )
    order = np.lexsort(keys)
    first = order[np.r_[True, owner_all[order][1:] != owner_all[order][:-1]]]
    best = owner_all[first]
    points[best] = refined[first]
    chosen = inside[first]
    chosen[~batch.constrained(rows[best], chosen)] = present[best][
        ~batch.constrained(rows[best], chosen)
    ]
    inliers[best] = chosen
    return points, inliers, ~has


def solve_points(
    cameras: Sequence[CameraModel],
    pixels_px: np.ndarray,
    sigma_px: np.ndarray | float,
    range_m: np.ndarray | None = None,
    sigma_range_m: np.ndarray | None = None,
    *,
    emitter_axis: Sequence[float] = (0.0, 0.0, 1.0),
    emitter_pattern: Callable[[np.ndarray], np.ndarray] | None = None,
    height_prior_m: np.ndarray | float | None = None,
    sigma_height_m: float = 0.02,
    loss: str = "huber",
    loss_scale: float = 3.0,
    initial_m: np.ndarray | None = None,
    gate_probability: float = 0.999,
) -> PointSolutions:
    """``solve_point`` for P points at once (many IREDs, or many instants), vectorised.

    ``cameras`` (M,): the observation slots' cameras (a camera may fill several slots);
    ``pixels_px`` (P, M, 2) distorted pixels, NaN where slot m has no observation of point p;
    ``sigma_px`` (P, M) or a scalar; ``range_m``/``sigma_range_m`` (P, M), NaN where a slot has
    no range (None: no ranges); ``height_prior_m`` (P,) or a scalar, NaN for none;
    ``initial_m`` (P, 3) starting points. The other arguments are ``solve_point``'s, shared
    by every point. Each point's solution is the one ``solve_point`` gives on its
    observations in slot order. A point the observations do not fix is not solved
    (``solved`` False, NaN position, ``message`` what ``solve_point`` raises); unusable
    arguments raise FusionError. Where the DLT of every observation does not explain every
    pixel (an outlier among three or more cameras), the start comes from ``solve_point``'s
    search over camera pairs; its candidates are refined here by damped Gauss-Newton for as
    many evaluations as ``solve_point``'s trust region takes at most (10), along another path,
    so with a loss that is not convex in the residual (arctan, and cauchy at times) such a
    point can end in another local minimum.
    """
    if loss not in _LOSSES:
        raise FusionError(f"solve_points: loss {loss!r} is not one of {', '.join(_LOSSES)}")
    if not (np.isfinite(loss_scale) and loss_scale > 0):
        raise FusionError(f"solve_points: loss_scale must be > 0, got {loss_scale}")
    if not (np.isfinite(sigma_height_m) and sigma_height_m > 0):
        raise FusionError(f"solve_points: sigma_height_m must be > 0, got {sigma_height_m}")
    axis = np.asarray(emitter_axis, dtype=np.float64).reshape(-1)
    if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1e-9:
        raise FusionError(f"solve_points: emitter_axis must be a non-zero 3-vector, got {axis}")
    axis = axis / np.linalg.norm(axis)
    cams = list(cameras)
    pixels = np.asarray(pixels_px, dtype=np.float64)
    if pixels.ndim != 3 or pixels.shape[1:] != (len(cams), 2):
        raise FusionError(
            f"solve_points: pixels_px has shape {pixels.shape}, not (P, {len(cams)}, 2)"
        )
    shape = pixels.shape[:2]
    sigma = _as_per_point(sigma_px, shape, "sigma_px")
    nan = np.full(shape, np.nan)
    ranges = nan if range_m is None else _as_per_point(range_m, shape, "range_m")
    sigma_ranges = (
        nan if sigma_range_m is None else _as_per_point(sigma_range_m, shape, "sigma_range_m")
    )
    height = _as_per_point(
        np.nan if height_prior_m is None else height_prior_m, shape[:1], "height_prior_m"
    )
    if np.any(np.isinf(height)):
        raise FusionError("solve_points: height_prior_m must be finite (NaN: none)")
    present = np.all(np.isfinite(pixels), axis=2)
    _check_batch(pixels, sigma, ranges, sigma_ranges, present)
    batch = _Batch(cams, pixels, sigma, ranges, sigma_ranges, axis, emitter_pattern, height,
                   sigma_height_m)  # fmt: skip
    p = shape[0]
    limits = {dof: float(chdtri(dof, 1.0 - gate_probability)) for dof in (1, 2)}
    messages = [""] * p
    solved = batch.constrained(np.arange(p), present)
    for i in np.nonzero(~solved)[0]:
        messages[i] = (
            "solve_point: no observations"
            if not present[i].any()
            else f"camera {cams[int(np.argmax(present[i]))].id!r}: one camera without range_m "
            "or a height prior does not fix a 3D point"
        )
    rows = np.nonzero(solved)[0]
    if initial_m is not None:
        start = _as_per_point(initial_m, (p, 3), "initial_m")[rows]
        if not np.all(np.isfinite(start)):
            raise FusionError("solve_points: initial_m is not finite")
        inliers, none = present[rows], np.zeros(rows.size, dtype=bool)
        searched = none
    else:
        start, inliers, none, searched = _starts(batch, rows, limits)
    for i in rows[none]:
        messages[i] = "observations do not fix a 3D point (no usable pair or range)"
        solved[i] = False
    out = _empty_solutions(p, len(cams))
    if np.any(~none):
        fit = ~none
        _solve_batch(batch, rows[fit], start[fit], inliers[fit], loss, loss_scale, limits, out,
                     messages)  # fmt: skip
    return PointSolutions(
        position_m=out["position"],
        covariance_m2=out["covariance"],
        residuals=out["residuals"],
        inliers=out["inliers"],
        ranges_used=out["ranges_used"],
        cost=out["cost"],
        ok=out["ok"],
        solved=solved,
        message=tuple(messages),
        cameras=tuple(c.id for c in cams),
        present=present,
        searched=np.isin(np.arange(p), rows[searched]),
    )


def _empty_solutions(p: int, m: int) -> dict[str, np.ndarray]:
    return {
        "position": np.full((p, 3), np.nan),
        "covariance": np.full((p, 3, 3), np.nan),
        "residuals": np.full((p, m, 3), np.nan),
        "inliers": np.zeros((p, m), dtype=bool),
        "ranges_used": np.zeros((p, m), dtype=bool),
        "cost": np.full(p, np.nan),
        "ok": np.zeros(p, dtype=bool),
    }


def _solve_batch(batch, rows, start, inliers, loss, scale, limits, out, messages) -> None:
    """``solve_point``'s fit, gate and refit rounds for the points ``rows`` at once."""
    n = rows.size
    point = start.copy()
    use_range = batch.has_range[rows].copy()
    information = np.zeros((n, 3, 3))
    cost = np.zeros(n)
    converged = np.zeros(n, dtype=bool)
    live = np.ones(n, dtype=bool)
    for _ in range(4):
        todo = np.nonzero(live)[0]
        if todo.size == 0:
            break
        batch.use_range[rows[todo]] = use_range[todo]
        x, s, c, conv = _fit(batch, point[todo], rows[todo], inliers[todo], loss, scale)
        point[todo], information[todo], cost[todo], converged[todo] = x, s, c, conv
        pixel_chi2, range_chi2 = batch.chi2(x, rows[todo])
        updated = pixel_chi2 < limits[2]
        keep = (batch.cameras_in(updated) < 2) & (batch.cameras_in(inliers[todo]) >= 2)
        updated[keep] = inliers[todo][keep]
        new_range = batch.has_range[rows[todo]] & (range_chi2 < limits[1])
        batch.use_range[rows[todo]] = new_range
        constrained = batch.constrained(rows[todo], updated)
        stop = ~constrained
        same = np.all(updated == inliers[todo], axis=1) & np.all(
            new_range == use_range[todo], axis=1
        )
        use_range[todo[constrained]] = new_range[constrained]
        stop |= same
        inliers[todo[~stop]] = updated[~stop]
        live[todo[stop]] = False
    batch.use_range[rows] = use_range
    _finish(batch, rows, point, information, cost, converged, inliers, use_range, out, messages)


def _finish(batch, rows, point, information, cost, converged, inliers, use_range, out, messages):
    """``solve_point``'s solution of each point ``rows``: covariance from the information of
    the loss-scaled Jacobian, the residual table and why a solution is not trustworthy."""
    unconstrained = np.linalg.cond(information) > 1e14
    covariance = np.full(information.shape, np.inf)
    if np.any(~unconstrained):
        inverse = np.linalg.inv(information[~unconstrained])
        covariance[~unconstrained] = 0.5 * (inverse + np.swapaxes(inverse, 1, 2))
    depth = np.einsum("mj,nmj->nm", batch.R[:, 2], point[:, None, :] - batch.centre[None])
    behind = inliers & (depth <= 0)
    table = batch.table(point, rows)
    out["position"][rows] = point
    out["covariance"][rows] = covariance
    out["residuals"][rows] = table
    out["inliers"][rows] = inliers
    out["ranges_used"][rows] = use_range & inliers
    out["cost"][rows] = cost
    out["ok"][rows] = converged & ~unconstrained & ~behind.any(axis=1)
    for k in np.nonzero(~out["ok"][rows])[0]:
        i = rows[k]
        why = []
        if not converged[k]:
            why.append("least squares did not converge: the iteration limit was reached")
        if unconstrained[k]:
            why.append("the observations leave the position unconstrained")
        if behind[k].any():
            names = ", ".join(batch.cams[m].id for m in np.nonzero(behind[k])[0])
            why.append(f"solution is behind camera(s) {names}")
        messages[i] = "; ".join(why)


def stack_observations(
    cameras: Sequence[CameraModel], points: Sequence[Sequence[PointObservation]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``solve_points``'s arrays from P lists of observations: each observation fills the
    first free slot of its camera (by id) in ``cameras`` (M,). Returns ``pixels_px``
    (P, M, 2), ``sigma_px``, ``range_m`` and ``sigma_range_m`` (P, M), NaN where empty."""
    slots: dict[str, list[int]] = {}
    for m, camera in enumerate(cameras):
        slots.setdefault(camera.id, []).append(m)
    p, m = len(points), len(cameras)
    pixels = np.full((p, m, 2), np.nan)
    sigma, ranges, sigma_ranges = (np.full((p, m), np.nan) for _ in range(3))
    for i, observations in enumerate(points):
        free = {k: list(v) for k, v in slots.items()}
        for o in observations:
            if not free.get(o.camera.id):
                raise FusionError(f"point {i}: no free slot for camera {o.camera.id!r}")
            j = free[o.camera.id].pop(0)
            pixels[i, j] = o.pixel_px
            sigma[i, j] = o.sigma_px
            if o.range_m is not None:
                ranges[i, j], sigma_ranges[i, j] = o.range_m, o.sigma_range_m
    return pixels, sigma, ranges, sigma_ranges
