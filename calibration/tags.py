"""Camera poses from a surveyed tag object: AprilTag or ArUco tags (OpenCV's dictionaries,
AprilTag families included) whose centres were surveyed, or any surveyed points whose pixels
another tool already found (:mod:`calibration.detections`).

Per camera, from its (surveyed point, pixel) pairs:

- **intrinsics known** (the camera's calibration file has them): the pose by SQPnP then
  Levenberg–Marquardt (:func:`calibration.extrinsics.pose_from_points`), planar or not;
- **no intrinsics, object not planar**: the projection matrix by the normalised DLT, split
  into K, R, t (``cv2.decomposeProjectionMatrix``), then intrinsics, radial distortion (k1,
  k2) and pose refined together by ``cv2.calibrateCamera`` from that start (tangential
  distortion stays 0: from one view it trades against the principal point, which then runs
  off the image);
- **no intrinsics, object planar**: refused — a plane seen once cannot give both; the message
  says to calibrate the intrinsics first or survey points off the plane.

A tag's image centre is where its diagonals cross (the projection of the square's centre under
perspective). A tag whose id the survey lacks, a camera that sees too few surveyed points, or
points all on a line stop the procedure with one line naming it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence, Set
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from space.calibration.detections import Detection
from space.calibration.extrinsics import MIN_POINTS, PoseFit, check_spread, pose_from_points
from space.errors import CalibrationError
from space.geometry import Intrinsics

PLANE_TOLERANCE = 0.02  # thickness / extent below this: the points count as one plane
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


def _dictionary(name: str):
    if Path(name).is_file():  # OpenCV's dictionary YAML (nmarkers, markersize, marker_N)
        dictionary = cv2.aruco.Dictionary()
        storage = cv2.FileStorage(name, cv2.FILE_STORAGE_READ)
        if not storage.isOpened() or not dictionary.readDictionary(storage.root()):
            raise CalibrationError(f"{name}: not an OpenCV tag dictionary file")
        return dictionary
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        known = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_APRILTAG"))
        raise CalibrationError(
            f"unknown tag dictionary {name!r}: a dictionary file, or OpenCV's, e.g. "
            f"DICT_6X6_250 or one of {known}"
        )
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def tag_centres(image: np.ndarray, dictionary: str) -> dict[str, np.ndarray]:
    """(H, W) uint8 grey image -> {tag id as text: (2,) centre px} of every tag found."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(_dictionary(dictionary), params)
    corners, ids, _ = detector.detectMarkers(image)
    out: dict[str, np.ndarray] = {}
    if ids is None:
        return out
    for quad, tag in zip(corners, ids.reshape(-1), strict=True):
        a, b, c, d = quad.reshape(4, 2).astype(np.float64)
        # Diagonals a-c and b-d: solve a + s (c - a) = b + r (d - b).
        A = np.column_stack([c - a, b - d])
        s, _ = np.linalg.solve(A, b - a)
        out[str(int(tag))] = a + s * (c - a)
    return out


def detect_tag_views(
    images: Mapping[str, Sequence[tuple[str, np.ndarray]]], dictionary: str
) -> tuple[list[Detection], list[str]]:
    """``{camera: [(view name, image), …]}`` -> (detections with point = tag id, one line per
    view in which no tag was found)."""
    found: list[Detection] = []
    empty: list[str] = []
    for camera, views in images.items():
        for name, image in views:
            centres = tag_centres(image, dictionary)
            if not centres:
                empty.append(f"camera {camera} view {name}: no {dictionary} tag found")
            for tag, (u, v) in sorted(centres.items(), key=lambda kv: int(kv[0])):
                found.append(Detection(camera, tag, float(u), float(v), where=f"view {name}"))
    return found, empty


@dataclass(frozen=True, eq=False)
class TagFit:
    """One camera's result: its ``pose`` fit and the ``intrinsics`` (the ones given, or
    those fitted with the pose when ``fitted_intrinsics``)."""

    pose: PoseFit
    intrinsics: Intrinsics
    fitted_intrinsics: bool


def _is_planar(points_m: np.ndarray) -> bool:
    centred = points_m - points_m.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return bool(s[2] < PLANE_TOLERANCE * max(s[0], 1e-12))


def _normalise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = x.mean(axis=0)
    scale = np.sqrt(x.shape[1]) / max(float(np.mean(np.linalg.norm(x - mean, axis=1))), 1e-12)
    T = np.eye(x.shape[1] + 1)
    T[:-1, :-1] *= scale
    T[:-1, -1] = -scale * mean
    return (np.column_stack([x, np.ones(len(x))]) @ T.T), T


def dlt(points_m: np.ndarray, pixels_px: np.ndarray) -> np.ndarray:
    """(3, 4) projection matrix from ≥ 6 non-coplanar (N, 3) points and (N, 2) pixels by the
    normalised direct linear transform (Hartley & Zisserman, alg. 7.1)."""
    X, TX = _normalise(points_m)
    x, Tx = _normalise(pixels_px)
    rows = []
    for Xi, xi in zip(X, x, strict=True):
        u, v, w = xi
        rows.append(np.concatenate([np.zeros(4), -w * Xi, v * Xi]))
        rows.append(np.concatenate([w * Xi, np.zeros(4), -u * Xi]))
    P = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 4)
    return np.linalg.inv(Tx) @ P @ TX


def _dlt_start(points_m: np.ndarray, pixels_px: np.ndarray) -> np.ndarray:
    P = dlt(points_m, pixels_px)
    K = cv2.decomposeProjectionMatrix(P)[0]
    K = K / K[2, 2]
    K[0, 1] = 0.0
    if K[0, 0] < 0:  # a P whose sign put the points behind the camera
        K[:, 0] *= -1
    if K[1, 1] < 0:
        K[:, 1] *= -1
    return K


def fit_camera(
    camera: str,
    points_m: np.ndarray,
    pixels_px: np.ndarray,
    intrinsics: Intrinsics | None,
    size_px: tuple[int, int],
) -> TagFit:
    """One camera's pose (and intrinsics when none are given) from (N, 3) surveyed points and
    their (N, 2) pixels; ``size_px``: (width, height) of its images."""
    what = f"camera {camera}"
    obj = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    img = np.asarray(pixels_px, dtype=np.float64).reshape(-1, 2)
    check_spread(obj, what)
    if intrinsics is not None:
        pose = replace(pose_from_points(intrinsics, obj, img, what), method="tags (pose)")
        return TagFit(pose, intrinsics, False)
    if _is_planar(obj):
        raise CalibrationError(
            f"{what}: no intrinsics and all {len(obj)} surveyed points it sees lie on one "
            "plane, which cannot give both; run space calibrate intrinsics for it first, or "
            "survey points off that plane (a non-planar tag object)"
        )
    if len(obj) < 2 * MIN_POINTS:
        raise CalibrationError(
            f"{what}: no intrinsics and {len(obj)} surveyed points; fitting intrinsics, "
            f"distortion and pose needs at least {2 * MIN_POINTS}"
        )
    K = _dlt_start(obj, img)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    try:
        _, K, dist, _, _ = cv2.calibrateCamera(
            [obj.astype(np.float32)], [img.astype(np.float32).reshape(-1, 1, 2)], size_px,
            K, np.zeros(5), flags=flags, criteria=_CRITERIA,
        )  # fmt: skip
    except cv2.error as exc:
        raise CalibrationError(f"{what}: the DLT start did not refine ({exc.err})") from None
    dist5 = np.zeros(5)
    dist5[: min(5, dist.size)] = dist.reshape(-1)[:5]
    k = Intrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                   distortion=dist5, width=size_px[0], height=size_px[1])  # fmt: skip
    pose = pose_from_points(k, obj, img, what)
    pose = replace(pose, method="tags (DLT, then intrinsics refined)")
    return TagFit(pose, k, True)


def correspondences(
    detections: Sequence[Detection],
    survey: Mapping[str, np.ndarray],
    cameras: Sequence[str],
    excluded: Set[str] = frozenset(),
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{camera: ((N, 3) surveyed points, (N, 2) pixels)} from detections naming survey
    points; a camera or point the room or survey lacks stops with the row that names it;
    detections of ``excluded`` points (commented out in the survey) are skipped."""
    known = set(cameras)
    pairs: dict[str, list[tuple[str, np.ndarray]]] = {c: [] for c in cameras}
    for d in detections:
        if d.point in excluded:
            continue
        if d.camera not in known:
            raise CalibrationError(
                f"{d.where}: camera {d.camera!r} is not in the room (cameras: {', '.join(cameras)})"
            )
        if d.point not in survey:
            raise CalibrationError(
                f"{d.where}: camera {d.camera} sees {d.point!r}, which the survey lacks; add "
                "its surveyed position or remove it from the detections"
            )
        pairs[d.camera].append((d.point, np.array([d.u_px, d.v_px])))
    out = {}
    for camera, rows in pairs.items():
        # A point seen in several frames: its mean pixel (the object stood still).
        seen: dict[str, list[np.ndarray]] = {}
        for point, pixel in rows:
            seen.setdefault(point, []).append(pixel)
        rows = [(survey[p], np.mean(px, axis=0)) for p, px in seen.items()]
        if not rows:
            raise CalibrationError(
                f"camera {camera}: no detection of any surveyed point; it needs at least "
                f"{MIN_POINTS}"
            )
        out[camera] = (np.array([p for p, _ in rows]), np.array([q for _, q in rows]))
    return out


def calibrate_tags(
    detections: Sequence[Detection],
    survey: Mapping[str, np.ndarray],
    intrinsics: Mapping[str, Intrinsics | None],
    sizes_px: Mapping[str, tuple[int, int]],
    excluded: Set[str] = frozenset(),
) -> dict[str, TagFit]:
    """:func:`fit_camera` for every camera of ``intrinsics`` (None: fit them too)."""
    pairs = correspondences(detections, survey, list(intrinsics), excluded)
    return {c: fit_camera(c, *pairs[c], intrinsics[c], sizes_px[c]) for c in intrinsics}
