"""Wand-free extrinsics: one IRED carried through the room while every camera captures.

No wand of known length: the metric scale comes from the radiometric ranges each camera
measures to the IRED (eq. 5 with the off-axis gain V(θc)·P(θe)), and the room frame from a
few floor marks the IRED is set on during the session (brackets naming the mark in a
``point`` column).

1. **Pairwise start.** The pair of cameras sharing the most sightings gives a relative pose
   from the essential matrix (normalised coordinates, RANSAC, ``cv2.recoverPose``);
   triangulated sightings then register every other camera by PnP.
2. **Bundle adjustment, geometry.** ``scipy.optimize.least_squares`` over all camera poses and
   IRED positions, reprojection residuals in px (σ from each centroid), a sparse Jacobian
   (``jac_sparsity``) and a robust loss; the first camera and the first baseline's length
   hold the gauge.
3. **Room frame.** The floor marks' triangulated positions are matched to their surveyed
   coordinates (a similarity), which also gives the IRED's "up" in the solution's frame.
4. **Bundle adjustment, with ranges.** Each sighting's range, from its slope and the gain at
   its θc and θe, enters as a residual; the first camera holds the rotation and translation
   gauge, the ranges alone fix the scale. The gains are recomputed and the adjustment
   repeated once.
5. **Alignment.** A rigid fit of the floor marks places the solution in the room (its residual
   says how well the radiometric scale agrees with the surveyed marks); with
   ``scale="floor"`` a similarity fit lets the marks set the scale instead.

Per camera: reprojection RMS, range RMS and the pose uncertainty from the adjustment's
covariance. Bad sessions say what to capture next: a camera that never sees the IRED, too few
shared sightings, sightings all on one line, too few floor marks.

A range is only right when the spot's slope is measured as the camera's k's were fitted (the
ROI of eq. 1 sets E_r's scale, and a background left in is part of the k's):
:func:`observe_cameras` measures each camera's spots with its own calibration's response and
measurement settings (``settings.roi_px``, ``settings.subtract_background``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from space.calibfile import CameraCalibration, MeasureSettings
from space.calibration.extrinsics import LINE_TOLERANCE_M, PoseFit, centre_uncertainty
from space.calibration.observe import SpotObservation, observe_folder
from space.errors import CalibrationError
from space.frames import FrameFolder
from space.geometry import Intrinsics, Pose, project_cam_points
from space.offaxis import NO_FALLOFF, EmitterPattern, Falloff
from space.radiometry import DifferentialModel
from space.response import InverseResponse

MIN_SHARED = 12  # sightings a camera must share with the others
MIN_FLOOR_MARKS = 3
RANSAC_THRESHOLD_PX = 1.0
ROBUST_SCALE = 3.0  # Huber transition, in normalised residual units
# Each step of the sparse adjustments is solved by LSMR. At its default tolerances (1e-6) the
# steps of a wave's badly scaled system (pixels to a hundredth, marks to a millimetre) are so
# inexact that the adjustment crawls and stops at its evaluation limit far from the minimum:
# on a 720-position wave the files alone were 3x worse than the converged solution's. With
# the radiometric scale the default stays: converged, the ranges pull the scale away from the
# marks' (0.25 % on a 60-position session), and the unconverged run keeps the marks' start.
LSMR_OPTIONS = {"atol": 1e-12, "btol": 1e-12}
SCALES = ("radiometric", "floor", "distance")


INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
# Prior σ of intrinsics whose board calibration gave none (px for fx..cy, then distortion).
DEFAULT_INTRINSIC_SIGMA = (5.0, 5.0, 5.0, 5.0, 0.02, 0.02, 0.002, 0.002, 0.02)


@dataclass(frozen=True, eq=False)
class WandCamera:
    """What the wand procedure needs of one camera's calibration: intrinsics with their σ
    (9,) in the order of :data:`INTRINSIC_NAMES` (the board calibration's, as a prior), the
    radiometric model (None for detections without slopes, whose scale comes from floor marks
    or a known distance) and the falloff."""

    intrinsics: Intrinsics
    radiometric: DifferentialModel | None
    falloff: Falloff = NO_FALLOFF
    intrinsics_sigma: tuple[float, ...] = DEFAULT_INTRINSIC_SIGMA

    @classmethod
    def from_info(
        cls,
        intrinsics: Intrinsics,
        radiometric: DifferentialModel | None,
        falloff: Falloff | None,
        info: Mapping[str, object],
    ) -> WandCamera:
        """From calibration-file sections (``info``: the ``[intrinsics]`` extra keys, whose
        ``sigma`` table holds the board calibration's standard deviations)."""
        table = info.get("sigma", {}) if isinstance(info, Mapping) else {}
        sigma = tuple(
            float(table.get(n, d)) if isinstance(table, Mapping) else d
            for n, d in zip(INTRINSIC_NAMES, DEFAULT_INTRINSIC_SIGMA, strict=True)
        )
        return cls(intrinsics, radiometric, falloff or NO_FALLOFF, sigma)


def _cameras_only(folder: FrameFolder, cameras: Sequence[str]) -> FrameFolder:
    """``folder`` restricted to the frames of ``cameras`` (loading them as ``folder`` does)."""
    if all(r.camera in cameras for r in folder.records):
        return folder
    subset = FrameFolder(folder.path, tuple(r for r in folder.records if r.camera in cameras))
    subset.load = folder.load  # type: ignore[method-assign]
    return subset


def observe_cameras(
    folder: FrameFolder,
    calibrations: Mapping[str, CameraCalibration],
    *,
    progress: Callable[[], None] | None = None,
) -> tuple[list[SpotObservation], list[tuple[str, int]]]:
    """The spot in every bracket of ``folder`` of the cameras in ``calibrations``, each
    measured with its calibration's response and measurement settings (the ROI side and
    whether the background is removed), so that its slopes give the ranges its k's were
    fitted for; frames of other cameras are left out. Returns the observations and the
    ``(camera, bracket)`` pairs without a spot, as :func:`~calibration.observe.observe_folder`
    does (CalibrationError for a calibration without a response)."""
    by_settings: dict[MeasureSettings, dict[str, InverseResponse]] = {}
    for camera, calib in calibrations.items():
        by_settings.setdefault(calib.settings, {})[camera] = calib.require_response(camera)
    observations: list[SpotObservation] = []
    missing: list[tuple[str, int]] = []
    for settings, responses in by_settings.items():
        subset = _cameras_only(folder, list(responses))
        if not subset.records:
            continue
        seen, unseen = observe_folder(subset, responses, settings=settings, progress=progress)
        observations += seen
        missing += unseen
    return observations, missing


@dataclass(frozen=True, eq=False)
class WandResult:
    """Poses in the room; IRED ``points_m`` (N, 3) and their ``brackets`` (N,); per camera
    ``range_rms_rel``; ``scale_ratio``: floor marks' scale over the radiometric one (1 when
    they agree); ``floor_rms_m``: floor marks' residual after the final alignment;
    ``intrinsics``: each camera's intrinsics refined by the adjustment."""

    poses: dict[str, PoseFit]
    intrinsics: dict[str, Intrinsics]
    points_m: np.ndarray = field(repr=False)
    brackets: np.ndarray = field(repr=False)
    range_rms_rel: dict[str, float]
    scale_ratio: float
    floor_rms_m: float
    scale: str
    sightings: dict[str, int]


@dataclass
class _Problem:
    cameras: list[str]
    cam_index: np.ndarray  # (M,) camera of each sighting
    point_index: np.ndarray  # (M,) point of each sighting
    xy: np.ndarray  # (M, 2) normalised undistorted coordinates
    weight: np.ndarray  # (M,) 1/σ in normalised units
    brackets: np.ndarray  # (N,) bracket of each point
    focal: np.ndarray  # (C,) mean focal length px


def _rotations(rvecs: np.ndarray) -> np.ndarray:
    return np.stack([cv2.Rodrigues(r)[0] for r in rvecs])


def _project(params: np.ndarray, p: _Problem, n_cams: int):
    cams = params[: 6 * n_cams].reshape(n_cams, 6)
    points = params[6 * n_cams :].reshape(-1, 3)
    R = _rotations(cams[:, :3])
    X = np.einsum("mij,mj->mi", R[p.cam_index], points[p.point_index]) + cams[p.cam_index, 3:]
    return X, cams, points, R


def _residuals(
    free: np.ndarray,
    p: _Problem,
    fixed: np.ndarray,
    free_mask: np.ndarray,
    ranges: np.ndarray | None,
    range_weight: np.ndarray | None,
    baseline: tuple[int, float] | None,
) -> np.ndarray:
    params = fixed.copy()
    params[free_mask] = free
    n_cams = len(p.cameras)
    X, cams, points, R = _project(params, p, n_cams)
    z = np.maximum(X[:, 2], 1e-6)
    reproj = (X[:, :2] / z[:, None] - p.xy) * p.weight[:, None]
    out = [reproj.ravel()]
    if ranges is not None:
        centres = -np.einsum("mji,mj->mi", R[p.cam_index], cams[p.cam_index, 3:])
        d = np.linalg.norm(points[p.point_index] - centres, axis=1)
        ok = np.isfinite(ranges)
        out.append(np.where(ok, (d - np.where(ok, ranges, 0.0)) * range_weight, 0.0))
    if baseline is not None:
        cam, length = baseline
        centre = -R[cam].T @ cams[cam, 3:]
        centre0 = -R[0].T @ cams[0, 3:]
        out.append(np.array([(np.linalg.norm(centre - centre0) - length) * 1e3]))
    return np.concatenate(out)


def _sparsity(p: _Problem, n_cams: int, free_mask: np.ndarray, ranges: bool, baseline: bool):
    m = len(p.cam_index)
    n_params = free_mask.size
    rows = 2 * m + (m if ranges else 0) + (1 if baseline else 0)
    A = lil_matrix((rows, n_params), dtype=np.int8)
    for s in range(m):
        c, q = p.cam_index[s], p.point_index[s]
        cols = list(range(6 * c, 6 * c + 6)) + list(
            range(6 * n_cams + 3 * q, 6 * n_cams + 3 * q + 3)
        )
        for r in (2 * s, 2 * s + 1) + ((2 * m + s,) if ranges else ()):
            A[r, cols] = 1
    if baseline:
        A[rows - 1, : 6 * n_cams] = 1
    return A.tocsr()[:, free_mask]


def _adjust(
    params: np.ndarray,
    p: _Problem,
    *,
    ranges: np.ndarray | None = None,
    range_weight: np.ndarray | None = None,
    baseline: tuple[int, float] | None = None,
    tr_options: Mapping[str, float] | None = None,
):
    """Bundle adjustment holding camera 0 fixed; returns (params, least_squares result).
    ``tr_options``: the LSMR step solver's (:data:`LSMR_OPTIONS`), default scipy's."""
    n_cams = len(p.cameras)
    free_mask = np.ones(params.size, dtype=bool)
    free_mask[:6] = False
    args = (p, params, free_mask, ranges, range_weight, baseline)
    sparsity = _sparsity(p, n_cams, free_mask, ranges is not None, baseline is not None)
    result = least_squares(
        _residuals,
        params[free_mask],
        args=args,
        jac_sparsity=sparsity,
        loss="huber",
        f_scale=ROBUST_SCALE,
        x_scale="jac",
        method="trf",
        tr_options=dict(tr_options or {}),
        xtol=1e-10,
        ftol=1e-10,
        max_nfev=200,
    )
    out = params.copy()
    out[free_mask] = result.x
    return out, result, free_mask


def _triangulate(
    p: _Problem, cams: np.ndarray, registered: set[int]
) -> tuple[np.ndarray, np.ndarray]:
    """DLT triangulation of every point seen by ≥ 2 registered cameras: (N, 3), (N,) ok."""
    n = len(p.brackets)
    points = np.full((n, 3), np.nan)
    R = _rotations(cams[:, :3])
    for q in range(n):
        sel = np.nonzero((p.point_index == q) & np.isin(p.cam_index, list(registered)))[0]
        if len(sel) < 2:
            continue
        rows = []
        for s in sel:
            c = p.cam_index[s]
            P = np.hstack([R[c], cams[c, 3:, None]])
            x, y = p.xy[s]
            rows += [x * P[2] - P[0], y * P[2] - P[1]]
        _, _, vt = np.linalg.svd(np.array(rows))
        X = vt[-1]
        if abs(X[3]) > 1e-12:
            points[q] = X[:3] / X[3]
    return points, np.all(np.isfinite(points), axis=1)


def _check_line(points: np.ndarray, what: str) -> None:
    centred = points - points.mean(axis=0)
    vt = np.linalg.svd(centred, full_matrices=False)[2]
    off = np.linalg.norm(centred - np.outer(centred @ vt[0], vt[0]), axis=1)
    scale = max(float(np.linalg.norm(centred, axis=1).max()), 1e-12)
    if off.max() < 0.01 * scale:
        raise CalibrationError(
            f"{what}: the IRED's positions lie on one line; carry it through the room in "
            "all directions and at different heights"
        )


def _initialise(p: _Problem) -> np.ndarray:
    n_cams = len(p.cameras)
    shared = np.zeros((n_cams, n_cams), dtype=int)
    seen = [set(p.point_index[p.cam_index == c]) for c in range(n_cams)]
    for a in range(n_cams):
        for b in range(n_cams):
            if a != b:
                shared[a, b] = len(seen[a] & seen[b])
    if n_cams < 2:
        raise CalibrationError("wand: at least two cameras are needed")
    b = int(np.argmax(shared[0]))
    if shared[0, b] < MIN_SHARED:
        raise CalibrationError(
            f"wand: camera {p.cameras[0]} shares {shared[0, b]} sightings with any other "
            f"camera, at least {MIN_SHARED} are needed; carry the IRED where the cameras' "
            "views overlap"
        )
    common = sorted(seen[0] & seen[b])
    xa = np.array([p.xy[(p.cam_index == 0) & (p.point_index == q)][0] for q in common])
    xb = np.array([p.xy[(p.cam_index == b) & (p.point_index == q)][0] for q in common])
    threshold = RANSAC_THRESHOLD_PX / float(np.mean(p.focal))
    E, mask = cv2.findEssentialMat(
        xa, xb, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=threshold
    )
    if E is None or E.shape != (3, 3):
        raise CalibrationError(
            f"wand: no relative pose between {p.cameras[0]} and {p.cameras[b]} (degenerate "
            "sightings); carry the IRED through the whole shared view at several heights"
        )
    _, R, t, _ = cv2.recoverPose(E, xa, xb, np.eye(3), mask=mask)
    cams = np.zeros((n_cams, 6))
    cams[b, :3] = cv2.Rodrigues(R)[0].reshape(3)
    cams[b, 3:] = t.reshape(3)
    registered = {0, b}
    points, ok = _triangulate(p, cams, registered)
    while len(registered) < n_cams:
        best, best_count = -1, -1
        for c in range(n_cams):
            if c in registered:
                continue
            count = sum(1 for q in seen[c] if ok[q])
            if count > best_count:
                best, best_count = c, count
        if best_count < MIN_SHARED:
            raise CalibrationError(
                f"wand: camera {p.cameras[best]} shares {best_count} triangulated sightings "
                f"with the others, at least {MIN_SHARED} are needed; carry the IRED through "
                "its view where other cameras also see it"
            )
        sel = np.nonzero((p.cam_index == best) & ok[p.point_index])[0]
        obj = points[p.point_index[sel]]
        img = p.xy[sel]
        found, rvec, tvec, _ = cv2.solvePnPRansac(
            obj, img, np.eye(3), None, reprojectionError=threshold * 3, iterationsCount=200,
            flags=cv2.SOLVEPNP_SQPNP,
        )  # fmt: skip
        if not found:
            raise CalibrationError(f"wand: camera {p.cameras[best]} could not be placed (PnP)")
        cams[best] = np.concatenate([rvec.reshape(3), tvec.reshape(3)])
        registered.add(best)
        points, ok = _triangulate(p, cams, registered)
    if not ok.all():
        points[~ok] = np.nanmean(points[ok], axis=0)
    return np.concatenate([cams.ravel(), points.ravel()])


@dataclass
class _Full:
    """The full adjustment's fixed data: observed pixels, their weights, intrinsic priors."""

    pixels: np.ndarray  # (M, 2) observed px
    weight: np.ndarray  # (M,) 1/σ px
    prior: np.ndarray  # (C, 9) board intrinsics
    prior_weight: np.ndarray  # (C, 9) 1/σ
    frame: np.ndarray  # (F, 3N) linear functionals of the points that fix the room frame
    frame_target: np.ndarray  # (F,) their surveyed values (already divided by σ)
    distance: tuple[int, int, float, float] | None = None  # points a, b; known length, σ (m)


def frame_rows(
    mark_idx: Sequence[int], mark_xyz: np.ndarray, n_points: int, sigma_m: float, full: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``G`` (F, 3N) and targets (F,) with ``G @ points − target`` in units of σ.

    ``full``: every mark's x, y, z (the marks also set the scale). Otherwise only what fixes
    the frame and not the scale: every mark's height, the first mark's x and y, and the
    direction (not the distance) from it to the farthest mark.
    """
    rows, targets = [], []

    def row(entries: dict[tuple[int, int], float], target: float) -> None:
        g = np.zeros(3 * n_points)
        for (point, axis), c in entries.items():
            g[3 * point + axis] += c / sigma_m
        rows.append(g)
        targets.append(target / sigma_m)

    for q, xyz in zip(mark_idx, mark_xyz, strict=True):
        for axis in range(3) if full else (2,):
            row({(q, axis): 1.0}, float(xyz[axis]))
    if not full:
        a = 0
        b = int(np.argmax(np.linalg.norm(mark_xyz[:, :2] - mark_xyz[a, :2], axis=1)))
        row({(mark_idx[a], 0): 1.0}, float(mark_xyz[a, 0]))
        row({(mark_idx[a], 1): 1.0}, float(mark_xyz[a, 1]))
        d = mark_xyz[b, :2] - mark_xyz[a, :2]
        ux, uy = d / np.linalg.norm(d)
        # (B − A) × u = 0: B lies on the surveyed direction from A, at any distance.
        row({(mark_idx[b], 0): uy, (mark_idx[a], 0): -uy,
             (mark_idx[b], 1): -ux, (mark_idx[a], 1): ux}, 0.0)  # fmt: skip
    return np.array(rows), np.array(targets)


def _intrinsic_vector(k: Intrinsics) -> np.ndarray:
    return np.array([k.fx, k.fy, k.cx, k.cy, *k.distortion])


def _full_residuals(
    free: np.ndarray,
    p: _Problem,
    f: _Full,
    fixed: np.ndarray,
    free_mask: np.ndarray,
    ranges: np.ndarray,
    range_weight: np.ndarray,
) -> np.ndarray:
    params = fixed.copy()
    params[free_mask] = free
    n = len(p.cameras)
    cams = params[: 6 * n].reshape(n, 6)
    intr = params[6 * n : 15 * n].reshape(n, 9)
    points = params[15 * n :].reshape(-1, 3)
    R = _rotations(cams[:, :3])
    c = p.cam_index
    X = np.einsum("mij,mj->mi", R[c], points[p.point_index]) + cams[c, 3:]
    k = intr[c]
    pixels, _ = project_cam_points(X, k[:, 0], k[:, 1], k[:, 2], k[:, 3], k[:, 4:])
    reproj = (pixels - f.pixels) * f.weight[:, None]
    centres = -np.einsum("mji,mj->mi", R[c], cams[c, 3:])
    d = np.linalg.norm(points[p.point_index] - centres, axis=1)
    ok = np.isfinite(ranges)
    rng = np.where(ok, (d - np.where(ok, ranges, 0.0)) * range_weight, 0.0)
    prior = ((intr - f.prior) * f.prior_weight).ravel()
    frame = f.frame @ points.ravel() - f.frame_target
    out = [reproj.ravel(), rng, prior, frame]
    if f.distance is not None:
        a, b, length, sigma = f.distance
        out.append(np.array([(np.linalg.norm(points[a] - points[b]) - length) / sigma]))
    return np.concatenate(out)


def _full_sparsity(p: _Problem, f: _Full, free_mask: np.ndarray):
    n, m = len(p.cameras), len(p.cam_index)
    rows = 3 * m + 9 * n + len(f.frame) + (f.distance is not None)
    A = lil_matrix((rows, free_mask.size), dtype=np.int8)
    for s in range(m):
        c, q = p.cam_index[s], p.point_index[s]
        cam_cols = list(range(6 * c, 6 * c + 6))
        point_cols = list(range(15 * n + 3 * q, 15 * n + 3 * q + 3))
        intr_cols = list(range(6 * n + 9 * c, 6 * n + 9 * c + 9))
        A[2 * s, cam_cols + intr_cols + point_cols] = 1
        A[2 * s + 1, cam_cols + intr_cols + point_cols] = 1
        A[2 * m + s, cam_cols + point_cols] = 1
    for i in range(9 * n):
        A[3 * m + i, 6 * n + i] = 1
    for r, row in enumerate(f.frame):
        A[3 * m + 9 * n + r, 15 * n + np.nonzero(row)[0]] = 1
    if f.distance is not None:
        for q in f.distance[:2]:
            A[rows - 1, 15 * n + 3 * q : 15 * n + 3 * q + 3] = 1
    return A.tocsr()[:, free_mask]


def _adjust_full(
    params: np.ndarray,
    p: _Problem,
    f: _Full,
    ranges: np.ndarray,
    range_weight: np.ndarray,
    max_nfev: int = 100,
    tr_options: Mapping[str, float] | None = None,
):
    """Poses, intrinsics and points together; the floor-mark rows hold the room frame.
    ``tr_options`` as :func:`_adjust` takes them."""
    free_mask = np.ones(params.size, dtype=bool)
    result = least_squares(
        _full_residuals,
        params[free_mask],
        args=(p, f, params, free_mask, ranges, range_weight),
        jac_sparsity=_full_sparsity(p, f, free_mask),
        loss="huber",
        f_scale=ROBUST_SCALE,
        x_scale="jac",
        method="trf",
        tr_options=dict(tr_options or {}),
        xtol=1e-10,
        ftol=1e-10,
        max_nfev=max_nfev,
    )
    out = params.copy()
    out[free_mask] = result.x
    return out, result, free_mask


def _split(params: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Full vector -> (geometry-only vector [cams | points], intrinsics (n, 9))."""
    return np.concatenate([params[: 6 * n], params[15 * n :]]), params[6 * n : 15 * n].reshape(n, 9)


def _join(geometry: np.ndarray, intr: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([geometry[: 6 * n], intr.ravel(), geometry[6 * n :]])


def _similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool):
    """Umeyama: (s, R, t) with dst ≈ s R src + t; (N, 3) each."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.mean(np.sum(a * a, axis=1))) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def _transform(params: np.ndarray, n_cams: int, s: float, R: np.ndarray, t: np.ndarray):
    """Apply X' = s R X + t to the whole solution (camera poses and points)."""
    out = params.copy()
    cams = out[: 6 * n_cams].reshape(n_cams, 6)
    for c in range(n_cams):
        Rc = cv2.Rodrigues(cams[c, :3])[0]
        Rn = Rc @ R.T
        cams[c, :3] = cv2.Rodrigues(Rn)[0].reshape(3)
        cams[c, 3:] = s * cams[c, 3:] - Rn @ t
    points = out[6 * n_cams :].reshape(-1, 3)
    points[:] = s * points @ R.T + t
    return out


def _gains_and_ranges(
    p: _Problem,
    params: np.ndarray,
    observations: Sequence[SpotObservation],
    cameras: Mapping[str, WandCamera],
    emitter: EmitterPattern,
    up: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Radiometric range (M,) and 1/σ (M,) of each sighting at the current geometry."""
    n_cams = len(p.cameras)
    _, cams, points, R = _project(params, p, n_cams)
    centres = -np.einsum("mji,mj->mi", R[p.cam_index], cams[p.cam_index, 3:])
    to_cam = centres - points[p.point_index]
    to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
    theta_e = np.arccos(np.clip(to_cam @ up, -1.0, 1.0))
    theta_c = np.arctan(np.hypot(p.xy[:, 0], p.xy[:, 1]))
    ranges = np.full(len(observations), np.nan)
    weight = np.zeros(len(observations))
    for s, obs in enumerate(observations):
        cam = cameras[obs.camera]
        if not obs.has_slope:
            continue
        gain = float(cam.falloff(theta_c[s])) * float(emitter(theta_e[s]))
        model = replace(cam.radiometric, covariance=np.zeros((4, 4)))
        est = model.distance_from_slope(
            obs.slope, obs.current_ma, sigma_slope=obs.sigma_slope, gain=gain
        )
        if bool(est.valid) and gain > 0.05:
            ranges[s] = float(est.distance_m)
            weight[s] = 1.0 / max(float(est.sigma_m), 1e-4)
    return ranges, weight


def _problem(
    observations: Sequence[SpotObservation], cameras: Mapping[str, WandCamera]
) -> tuple[_Problem, list[SpotObservation]]:
    ids = list(cameras)
    counts = {c: 0 for c in ids}
    kept = [o for o in observations if o.camera in cameras and "border" not in o.flags]
    for o in kept:
        counts[o.camera] += 1
    never = [c for c, n in counts.items() if n == 0]
    if never:
        raise CalibrationError(
            f"wand: camera(s) {', '.join(never)} never saw the IRED; check they captured and "
            "carry the IRED through their view"
        )
    brackets = sorted({o.bracket for o in kept})
    seen_by = {b: 0 for b in brackets}
    for o in kept:
        seen_by[o.bracket] += 1
    kept = [o for o in kept if seen_by[o.bracket] >= 2]
    brackets = sorted({o.bracket for o in kept})
    index = {b: i for i, b in enumerate(brackets)}
    xy = np.empty((len(kept), 2))
    weight = np.empty(len(kept))
    for c in ids:
        sel = [i for i, o in enumerate(kept) if o.camera == c]
        if not sel:
            raise CalibrationError(
                f"wand: camera {c} never saw the IRED while another camera did; carry it "
                "where the views overlap"
            )
        k = cameras[c].intrinsics
        pix = np.array([[kept[i].u_px, kept[i].v_px] for i in sel])
        xy[sel] = k.normalise(pix)
        spread = np.linalg.svd(xy[sel] - xy[sel].mean(axis=0), compute_uv=False)
        if len(sel) < 3 or spread[-1] < 0.01 * max(spread[0], 1e-12):
            raise CalibrationError(
                f"wand: camera {c} saw the IRED only along one line in its image; carry it "
                "through the room in all directions and at different heights"
            )
        f = 0.5 * (k.fx + k.fy)
        sig = np.array([max(kept[i].sigma_px, 0.01) for i in sel])
        weight[sel] = f / sig
    cam_index = np.array([ids.index(o.camera) for o in kept])
    focal = np.array([0.5 * (cameras[c].intrinsics.fx + cameras[c].intrinsics.fy) for c in ids])
    problem = _Problem(
        cameras=ids,
        cam_index=cam_index,
        point_index=np.array([index[o.bracket] for o in kept]),
        xy=xy,
        weight=weight,
        brackets=np.array(brackets),
        focal=focal,
    )
    return problem, kept


def _floor_marks(
    observations: Sequence[SpotObservation],
    marks: Mapping[str, np.ndarray],
    column: str,
    others: Sequence[str] = (),
) -> dict[int, np.ndarray]:
    """{bracket: surveyed (3,) m} for the brackets that name a floor mark (names in
    ``others`` are named points that are not marks)."""
    found: dict[int, np.ndarray] = {}
    for o in observations:
        name = o.extra.get(column, "").strip()
        if name and name not in others:
            if name not in marks:
                raise CalibrationError(
                    f"wand: bracket {o.bracket} names mark {name!r}, which is not in the survey"
                )
            found[o.bracket] = np.asarray(marks[name], dtype=np.float64)
    return found


def _covariance(result, free_mask: np.ndarray) -> np.ndarray:
    J = result.jac
    JtJ = (J.T @ J).toarray() if hasattr(J, "toarray") else J.T @ J
    dof = max(result.fun.size - free_mask.sum(), 1)
    variance = 2.0 * float(result.cost) / dof
    cov_free = variance * np.linalg.pinv(JtJ)
    cov = np.zeros((free_mask.size, free_mask.size))
    idx = np.nonzero(free_mask)[0]
    cov[np.ix_(idx, idx)] = cov_free
    return cov


def calibrate_wand(
    observations: Sequence[SpotObservation],
    cameras: Mapping[str, WandCamera],
    floor_marks: Mapping[str, np.ndarray],
    *,
    emitter: EmitterPattern,
    ired_axis: Sequence[float] = (0.0, 0.0, 1.0),
    scale: str = "radiometric",
    point_column: str = "point",
    floor_sigma_m: float = 0.001,
    known_distance: tuple[str, str, float] | None = None,
    distance_sigma_m: float = 0.001,
    max_nfev: int = 100,
) -> WandResult:
    """Camera poses in the room from a wand-free session's spot observations (one IRED, one
    position per bracket, seen by several cameras), their calibrations and the surveyed floor
    marks ``{name: (3,) m}`` that some brackets name in ``point_column``. ``ired_axis``: the
    IRED's pointing direction in the room during the session (unit). ``floor_sigma_m``: the
    marks' survey accuracy. With ``scale="radiometric"`` the marks fix only the frame (their
    heights, one mark's position and the direction to another), the ranges the scale; with
    ``"floor"`` the marks' full coordinates enter and set the scale too; with ``"distance"``
    the marks fix the frame as for ``"radiometric"`` and ``known_distance`` (two names that
    brackets give in ``point_column``, their distance in m, known to ``distance_sigma_m``)
    sets the scale. Without radiometric ranges (detections made by another tool) the scale
    must be ``"floor"`` or ``"distance"``. ``max_nfev``: evaluations each full adjustment may
    take (a long session's adjustment needs more to converge)."""
    if scale not in SCALES:
        raise CalibrationError(f"wand: scale must be one of {', '.join(SCALES)}, got {scale!r}")
    if (scale == "distance") != (known_distance is not None):
        raise CalibrationError("wand: a known distance goes with scale 'distance', and back")
    p, kept = _problem(observations, cameras)
    n_cams = len(p.cameras)
    ends = known_distance[:2] if known_distance is not None else ()
    marks = _floor_marks(kept, floor_marks, point_column, ends)
    named = {o.extra.get(point_column, "").strip(): o.bracket for o in kept}
    for name in ends:
        if name not in named:
            raise CalibrationError(
                f"wand: no bracket seen by two or more cameras names {name!r}, an end of the "
                "known distance; set the IRED on both ends during the session"
            )
    if len(marks) < MIN_FLOOR_MARKS:
        raise CalibrationError(
            f"wand: {len(marks)} floor mark(s) seen by two or more cameras, at least "
            f"{MIN_FLOOR_MARKS} not on one line are needed to fix the room frame; set the IRED "
            "on more surveyed floor marks during the session"
        )
    mark_brackets = sorted(marks)
    mark_xyz = np.array([marks[b] for b in mark_brackets])
    spread = mark_xyz - mark_xyz.mean(axis=0)
    vt = np.linalg.svd(spread, full_matrices=False)[2]
    if np.linalg.norm(spread - np.outer(spread @ vt[0], vt[0]), axis=1).max() < LINE_TOLERANCE_M:
        raise CalibrationError("wand: the floor marks lie on one line; add a mark off that line")

    params = _initialise(p)
    carried = ~np.isin(p.brackets, mark_brackets)
    _check_line(params[6 * n_cams :].reshape(-1, 3)[carried], "wand")
    b = int(np.argmax([np.linalg.norm(params[6 * c + 3 : 6 * c + 6]) for c in range(n_cams)]))
    solver = LSMR_OPTIONS if scale != "radiometric" else None
    params, _, _ = _adjust(params, p, baseline=(b, 1.0), tr_options=solver)

    point_of = {int(br): i for i, br in enumerate(p.brackets)}
    mark_idx = [point_of[br] for br in mark_brackets]

    def align(prm: np.ndarray, with_scale: bool):
        pts = prm[6 * n_cams :].reshape(-1, 3)[mark_idx]
        return _similarity(pts, mark_xyz, with_scale)

    s, R, t = align(params, True)
    params = _transform(params, n_cams, s, R, t)
    up = np.asarray(ired_axis, dtype=np.float64)
    up = up / np.linalg.norm(up)
    frame, frame_target = frame_rows(
        mark_idx, mark_xyz, len(p.brackets), floor_sigma_m, full=scale == "floor"
    )
    distance = None
    if known_distance is not None:
        a, b_end = (point_of[int(named[name])] for name in ends)
        distance = (a, b_end, float(known_distance[2]), distance_sigma_m)
    full = _Full(
        pixels=np.array([[o.u_px, o.v_px] for o in kept]),
        weight=p.weight / p.focal[p.cam_index],
        prior=np.array([_intrinsic_vector(cameras[c].intrinsics) for c in p.cameras]),
        prior_weight=1.0
        / np.maximum(np.array([cameras[c].intrinsics_sigma for c in p.cameras]), 1e-9),
        frame=frame,
        frame_target=frame_target,
        distance=distance,
    )
    intr = full.prior.copy()
    for _ in range(2):
        ranges, range_weight = _gains_and_ranges(p, params, kept, cameras, emitter, up)
        if scale == "radiometric" and np.count_nonzero(np.isfinite(ranges)) < MIN_SHARED:
            raise CalibrationError(
                "wand: too few sightings with a radiometric range to set the scale; keep the "
                "IRED lit and unsaturated in the cameras' brackets"
            )
        refined, result, free_mask = _adjust_full(
            _join(params, intr, n_cams), p, full, ranges, range_weight, max_nfev, solver
        )
        params, intr = _split(refined, n_cams)
        p = _renormalise(p, kept, intr)
    s_floor, _, _ = align(params, True)
    # The frame rows weigh the survey's σ against pixels known to a hundredth of one, so the
    # adjustment leaves the seven freedoms of the frame barely converged: the marks' best fit
    # (a similarity when they set the scale, otherwise rigid) places the solution exactly.
    params = _transform(params, n_cams, *align(params, scale == "floor"))
    ranges, _ = _gains_and_ranges(p, params, kept, cameras, emitter, up)
    floor_pts = params[6 * n_cams :].reshape(-1, 3)[mark_idx]
    floor_rms = float(np.sqrt(np.mean(np.sum((floor_pts - mark_xyz) ** 2, axis=1))))
    cov = _covariance(result, free_mask)
    refined_k = {c: _as_intrinsics(intr[i], cameras[c].intrinsics) for i, c in enumerate(p.cameras)}
    return _result(p, params, cov, ranges, scale, s_floor, floor_rms, refined_k, full.pixels)


def _as_intrinsics(v: np.ndarray, like: Intrinsics) -> Intrinsics:
    return Intrinsics(
        fx=v[0], fy=v[1], cx=v[2], cy=v[3], distortion=v[4:], width=like.width, height=like.height
    )


def _renormalise(p: _Problem, kept: Sequence[SpotObservation], intr: np.ndarray) -> _Problem:
    """The problem's normalised coordinates recomputed with refined intrinsics."""
    xy = p.xy.copy()
    for c in range(len(p.cameras)):
        sel = p.cam_index == c
        k = intr[c]
        K = np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1.0]])
        pix = np.array([[o.u_px, o.v_px] for o, s in zip(kept, sel, strict=True) if s])
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy[sel] = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, k[4:], criteria=criteria).reshape(
            -1, 2
        )
    return replace(p, xy=xy, focal=0.5 * (intr[:, 0] + intr[:, 1]))


def _result(p, params, cov, ranges, scale, s_floor, floor_rms, intrinsics, pixels) -> WandResult:
    n_cams = len(p.cameras)
    X, cams, points, R = _project(params, p, n_cams)
    poses: dict[str, PoseFit] = {}
    range_rms: dict[str, float] = {}
    sightings: dict[str, int] = {}
    centres = -np.einsum("mji,mj->mi", R[p.cam_index], cams[p.cam_index, 3:])
    d = np.linalg.norm(points[p.point_index] - centres, axis=1)
    for c, cam_id in enumerate(p.cameras):
        sel = p.cam_index == c
        k = intrinsics[cam_id]
        observed = pixels[sel]
        residuals = k.project_normalised(X[sel, :2] / X[sel, 2:3]) - observed
        rvec, tvec = cams[c, :3], cams[c, 3:]
        block = cov[6 * c : 6 * c + 6, 6 * c : 6 * c + 6]
        sigma_c, sigma_r = centre_uncertainty(rvec, tvec, block)
        poses[cam_id] = PoseFit(
            pose=Pose.from_opencv(rvec, tvec),
            rms_px=float(np.sqrt(np.mean(np.sum(residuals**2, axis=1)))),
            residuals_px=residuals,
            points_px=observed,
            covariance=block,
            sigma_centre_m=sigma_c,
            sigma_rotation_deg=sigma_r,
            points=int(sel.sum()),
            method=f"wand ({scale} scale)",
        )
        ok = sel & np.isfinite(ranges)
        rel = (ranges[ok] - d[ok]) / d[ok]
        range_rms[cam_id] = float(np.sqrt(np.mean(rel**2))) if rel.size else math.nan
        sightings[cam_id] = int(sel.sum())
    return WandResult(
        poses=poses,
        intrinsics=dict(intrinsics),
        points_m=points,
        brackets=p.brackets,
        range_rms_rel=range_rms,
        scale_ratio=float(s_floor),
        floor_rms_m=floor_rms,
        scale=scale,
        sightings=sightings,
    )
