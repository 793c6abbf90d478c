"""Linear (DLT) triangulation: the textbook baseline the point solver is measured against.

Each camera's undistorted normalised coordinates (x, y) of a point X give two linear equations
in homogeneous X: x·P₃X − P₁X = 0 and y·P₃X − P₂X = 0, with
P = [R_cam_from_world | t_cam_from_world]; the point is the right singular vector of the
stacked system with the smallest singular value.
It ignores pixel noise levels, ranges and distortion-dependent weighting.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from space.fusion.errors import FusionError
from space.geometry import CameraModel, as_points


def triangulate_normalised(
    R_cam_from_world: np.ndarray, t_cam_from_world: np.ndarray, normalised: np.ndarray
) -> np.ndarray:
    """DLT from ``R_cam_from_world`` (N, 3, 3), ``t_cam_from_world`` (N, 3) m and undistorted
    normalised coordinates (N, 2) of the same point; N >= 2. Returns the point (3,) m."""
    if normalised.shape[0] < 2:
        raise FusionError(f"DLT triangulation needs two or more cameras, got {normalised.shape[0]}")
    projection = np.concatenate([R_cam_from_world, t_cam_from_world[:, :, None]], axis=2)
    rows = np.concatenate(
        [
            normalised[:, 0:1] * projection[:, 2] - projection[:, 0],
            normalised[:, 1:2] * projection[:, 2] - projection[:, 1],
        ]
    )
    _, _, vt = np.linalg.svd(rows)
    homogeneous = vt[-1]
    if abs(homogeneous[3]) < 1e-12 * np.linalg.norm(homogeneous[:3]):
        raise FusionError("DLT triangulation: the rays are parallel (point at infinity)")
    return homogeneous[:3] / homogeneous[3]


def triangulate_dlt(cameras: Sequence[CameraModel], pixels_px: np.ndarray) -> np.ndarray:
    """Linear triangulation of one point seen by ``cameras`` at ``pixels_px`` (N, 2) px.

    Pixels are undistorted to normalised coordinates first. Returns the point (3,) m in the room.
    """
    pixels = as_points(pixels_px, 2, "DLT pixels_px")
    if len(cameras) != pixels.shape[0]:
        raise FusionError(f"DLT: {len(cameras)} cameras but {pixels.shape[0]} pixels")
    normalised = np.concatenate(
        [camera.intrinsics.normalise(pixel) for camera, pixel in zip(cameras, pixels, strict=True)]
    )
    R = np.stack([camera.pose.R_cam_from_world for camera in cameras])
    t = np.stack([camera.pose.t_cam_from_world for camera in cameras])
    return triangulate_normalised(R, t, normalised)
