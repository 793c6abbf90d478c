"""Camera poses in the room from surveyed points: an IRED set on points of known room
coordinates, seen by the cameras.

Per camera: the spot centroids of the points it saw, ``cv2.solvePnP`` (SQPnP, no initial
guess needed, planar or not) then Levenberg–Marquardt refinement (``cv2.solvePnPRefineLM``),
with the pose's covariance from the reprojection Jacobian scaled by the residuals' variance.
The survey is a CSV ``point, x_m, y_m, z_m``; the frame folder names the point of each
bracket in a ``point`` column.

Degenerate input says what to survey next: fewer than :data:`MIN_POINTS` points seen, or all
of them on one line.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from space.calibration.observe import SpotObservation
from space.errors import CalibrationError
from space.geometry import CameraModel, Intrinsics, Pose

MIN_POINTS = 6
LINE_TOLERANCE_M = 0.02  # points closer than this to one line count as collinear


@dataclass(frozen=True, eq=False)
class PoseFit:
    """A camera's pose with its quality.

    ``rms_px``: reprojection RMS; ``residuals_px`` (N, 2) and ``points_px`` (N, 2) per
    observation; ``covariance``: (6, 6) of (rvec, tvec) of cam_from_world (rad, m);
    ``sigma_centre_m``: (3,) standard deviation of the camera centre in the room;
    ``sigma_rotation_deg``: largest rotation standard deviation.
    """

    pose: Pose
    rms_px: float
    residuals_px: np.ndarray = field(repr=False)
    points_px: np.ndarray = field(repr=False)
    covariance: np.ndarray = field(repr=False)
    sigma_centre_m: np.ndarray
    sigma_rotation_deg: float
    points: int
    method: str = "survey"

    def info(self) -> dict[str, object]:
        """Keys for the calibration file's ``[extrinsics]`` section."""
        return {
            "method": self.method,
            "rms_px": self.rms_px,
            "points": self.points,
            "sigma_centre_m": [float(x) for x in self.sigma_centre_m],
            "sigma_rotation_deg": self.sigma_rotation_deg,
        }


def read_survey(path: str | Path) -> dict[str, np.ndarray]:
    """``point, x_m, y_m, z_m`` CSV -> {point name: (3,) m}; one-line errors naming the line.
    A tag object's survey may call the first column ``tag`` (the tag id). A row whose name
    starts with ``#`` is commented out: see :func:`commented_out`."""
    p = Path(path)
    try:
        handle = p.open(newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read the survey ({exc.strerror or exc})") from None
    points: dict[str, np.ndarray] = {}
    with handle:
        reader = csv.DictReader(handle)
        first = "tag" if "tag" in (reader.fieldnames or []) else "point"
        need = (first, "x_m", "y_m", "z_m")
        missing = [c for c in need if c not in (reader.fieldnames or [])]
        if missing:
            raise CalibrationError(f"{p}: survey lacks column(s) {', '.join(missing)}")
        for row in reader:
            where = f"{p} line {reader.line_num}"
            name = (row[first] or "").strip()
            if name.startswith("#"):
                continue
            if not name:
                raise CalibrationError(f"{where}: empty point name")
            if name in points:
                raise CalibrationError(f"{where}: point {name!r} is listed twice")
            try:
                xyz = np.array([float(row[c]) for c in need[1:]])
            except (TypeError, ValueError):
                raise CalibrationError(f"{where}: coordinates are not numbers") from None
            if not np.all(np.isfinite(xyz)):
                raise CalibrationError(f"{where}: coordinates are not finite")
            points[name] = xyz
    if not points:
        raise CalibrationError(f"{p}: the survey lists no points")
    return points


def commented_out(path: str | Path) -> set[str]:
    """Names of the survey's commented-out rows (``#name,…``): points known to exist (a tag
    on the object, say) but not to be used, whose detections are left out, not refused."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8-sig").splitlines()
    except OSError:
        return set()
    return {line[1:].split(",")[0].strip() for line in lines[1:] if line.startswith("#")}


def check_spread(points_m: np.ndarray, what: str) -> None:
    """Raise unless ``points_m`` (N, 3) has at least MIN_POINTS points not all on one line."""
    n = len(points_m)
    if n < MIN_POINTS:
        raise CalibrationError(
            f"{what}: {n} point(s) seen, at least {MIN_POINTS} are needed; set the IRED on more "
            "surveyed points spread over the camera's view"
        )
    centred = points_m - points_m.mean(axis=0)
    vt = np.linalg.svd(centred, full_matrices=False)[2]
    off_line = np.linalg.norm(centred - np.outer(centred @ vt[0], vt[0]), axis=1)
    if off_line.max() < LINE_TOLERANCE_M:
        raise CalibrationError(
            f"{what}: all {n} points lie on one line; survey points off that line (another row "
            "of floor marks or a tripod point)"
        )


def _covariance(
    object_m: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, k: Intrinsics, variance: float
) -> np.ndarray:
    _, jac = cv2.projectPoints(object_m, rvec, tvec, k.K, k.distortion)
    J = jac[:, :6]
    info = J.T @ J
    try:
        return variance * np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.inf)


def centre_uncertainty(rvec: np.ndarray, tvec: np.ndarray, covariance: np.ndarray):
    """(σ of the camera centre (3,) m, largest rotation σ in degrees) from the (rvec, tvec)
    covariance of a cam_from_world pose."""

    def centre(params: np.ndarray) -> np.ndarray:
        R = cv2.Rodrigues(params[:3])[0]
        return -R.T @ params[3:]

    x0 = np.concatenate([rvec, tvec])
    step = 1e-7
    J = np.empty((3, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = step
        J[:, i] = (centre(x0 + d) - centre(x0 - d)) / (2 * step)
    cov_c = J @ covariance @ J.T
    rot = np.linalg.eigvalsh(covariance[:3, :3])
    sigma_rot = float(np.degrees(np.sqrt(max(float(rot.max()), 0.0))))
    return np.sqrt(np.clip(np.diag(cov_c), 0.0, None)), sigma_rot


def pose_from_points(
    intrinsics: Intrinsics, points_m: np.ndarray, pixels_px: np.ndarray, what: str = "camera"
) -> PoseFit:
    """Pose of a camera from ``points_m`` (N, 3) room points and their ``pixels_px`` (N, 2)."""
    obj = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    img = np.asarray(pixels_px, dtype=np.float64).reshape(-1, 2)
    check_spread(obj, what)
    k = intrinsics
    ok, rvec, tvec = cv2.solvePnP(obj, img, k.K, k.distortion, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise CalibrationError(f"{what}: no pose fits the surveyed points (solvePnP failed)")
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, k.K, k.distortion, rvec, tvec, criteria=criteria)
    rvec, tvec = rvec.reshape(3), tvec.reshape(3)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, k.K, k.distortion)
    residuals = projected.reshape(-1, 2) - img
    dof = max(2 * len(obj) - 6, 1)
    variance = float(np.sum(residuals**2)) / dof
    cov = _covariance(obj, rvec, tvec, k, variance)
    sigma_c, sigma_r = centre_uncertainty(rvec, tvec, cov)
    pose = Pose.from_opencv(rvec, tvec)
    behind = CameraModel(what, k, pose).pose.to_cam(obj)[:, 2] <= 0
    if behind.any():
        raise CalibrationError(
            f"{what}: the fitted pose puts {int(behind.sum())} surveyed point(s) behind the "
            "camera; check the survey's coordinates and the points' names"
        )
    return PoseFit(
        pose=pose,
        rms_px=float(np.sqrt(np.mean(np.sum(residuals**2, axis=1)))),
        residuals_px=residuals,
        points_px=img,
        covariance=cov,
        sigma_centre_m=sigma_c,
        sigma_rotation_deg=sigma_r,
        points=len(obj),
    )


def calibrate_survey(
    observations: Sequence[SpotObservation],
    survey: Mapping[str, np.ndarray],
    intrinsics: Mapping[str, Intrinsics],
    *,
    point_column: str = "point",
) -> dict[str, PoseFit]:
    """One :class:`PoseFit` per camera of ``intrinsics`` from spot observations whose frames
    name their surveyed point in ``point_column``."""
    by_camera: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {c: [] for c in intrinsics}
    for obs in observations:
        name = obs.extra.get(point_column, "").strip()
        if not name:
            raise CalibrationError(
                f"camera {obs.camera} bracket {obs.bracket}: no {point_column!r} column value; "
                "every survey bracket names the surveyed point it shows"
            )
        if name not in survey:
            raise CalibrationError(
                f"camera {obs.camera} bracket {obs.bracket}: point {name!r} is not in the survey"
            )
        if obs.camera in by_camera and "border" not in obs.flags:
            by_camera[obs.camera].append((survey[name], np.array([obs.u_px, obs.v_px])))
    fits = {}
    for camera, pairs in by_camera.items():
        if not pairs:
            raise CalibrationError(
                f"camera {camera}: saw none of the surveyed points; check that it captured and "
                "that the IRED was in its view"
            )
        obj = np.array([p for p, _ in pairs])
        img = np.array([q for _, q in pairs])
        fits[camera] = pose_from_points(intrinsics[camera], obj, img, f"camera {camera}")
    return fits
