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
from scipy.stats import chi2

from space.fusion.dlt import triangulate_dlt, triangulate_normalised
from space.fusion.errors import FusionError
from space.fusion.range_model import distance_from_range, predict_range
from space.geometry import CameraModel, project_cam_points

__all__ = ["PointObservation", "PointSolution", "solve_point", "triangulate_dlt"]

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
    limits = {dof: chi2.ppf(gate_probability, dof) for dof in (1, 2)}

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
