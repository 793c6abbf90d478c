"""Camera geometry: OpenCV pinhole + distortion cameras placed in the room.

The camera frame is OpenCV's (x right, y down, z forward); the room ("world") frame has Z up,
in metres. Poses are named by direction: ``R_world_from_cam`` maps camera-frame vectors into
the room and ``t_world_from_cam`` is the camera centre in the room, so
``X_world = R_world_from_cam @ X_cam + t_world_from_cam``.

Projection with the 5-coefficient OpenCV distortion model (k1, k2, p1, p2, k3) is written out
in numpy, with its analytic Jacobian, because the solver and the tracker need both for many
points at a time; tests hold it to ``cv2.projectPoints``. Undistortion (pixel -> ray) uses
``cv2.undistortPoints`` iterated to convergence.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from space.errors import CalibrationError, SpaceError

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
_MIN_DEPTH_M = 1e-6


class GeometryError(SpaceError):
    """Points, pixels or a pose request that geometry cannot work with."""


def as_points(values: np.ndarray, dim: int, what: str) -> np.ndarray:
    """``values``: (N, dim) or (dim,) finite numbers -> float64 (N, dim); else GeometryError."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim == 1 and array.shape[0] == dim:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != dim:
        raise GeometryError(f"{what}: expected shape (N, {dim}), got {np.shape(values)}")
    if not np.all(np.isfinite(array)):
        raise GeometryError(f"{what}: values are not all finite")
    return array


def project_cam_points(
    points_cam: np.ndarray,
    fx: np.ndarray | float,
    fy: np.ndarray | float,
    cx: np.ndarray | float,
    cy: np.ndarray | float,
    distortion: np.ndarray,
    *,
    jacobian: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Camera-frame points -> distorted pixels, optionally with d(pixel)/d(point_cam).

    ``points_cam``: (N, 3) metres in the OpenCV camera frame; ``fx, fy, cx, cy``: px, scalars
    or (N,); ``distortion``: (5,) or (N, 5) OpenCV k1, k2, p1, p2, k3. Depth is clamped to a
    tiny positive value so points behind the camera give large but finite pixels (callers mask
    them). Returns pixels (N, 2) and, if asked, the Jacobian (N, 2, 3) in px/m.
    """
    dist = np.asarray(distortion, dtype=np.float64)
    if dist.ndim == 1:
        k1, k2, p1, p2, k3 = dist.tolist()
    else:
        k1, k2, p1, p2, k3 = (dist[:, i] for i in range(5))
    z = np.maximum(points_cam[:, 2], _MIN_DEPTH_M)
    inv_z = 1.0 / z
    x = points_cam[:, 0] * inv_z
    y = points_cam[:, 1] * inv_z
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    pixels = np.empty((points_cam.shape[0], 2))
    pixels[:, 0] = fx * xd + cx
    pixels[:, 1] = fy * yd + cy
    if not jacobian:
        return pixels, None
    g2 = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))
    cross = g2 * xy + 2.0 * p1 * x + 2.0 * p2 * y
    dxd_dx = radial + g2 * xx + 2.0 * p1 * y + 6.0 * p2 * x
    dyd_dy = radial + g2 * yy + 6.0 * p1 * y + 2.0 * p2 * x
    # Chain: pixel <- distorted <- normalised (x = X/Z, y = Y/Z) <- camera point.
    a, b = fx * dxd_dx, fx * cross
    c, d = fy * cross, fy * dyd_dy
    jac = np.empty((points_cam.shape[0], 2, 3))
    jac[:, 0, 0] = a * inv_z
    jac[:, 0, 1] = b * inv_z
    jac[:, 0, 2] = -(a * x + b * y) * inv_z
    jac[:, 1, 0] = c * inv_z
    jac[:, 1, 1] = d * inv_z
    jac[:, 1, 2] = -(c * x + d * y) * inv_z
    return pixels, jac


def _monotonic_radius(distortion: np.ndarray, corner_radius: float) -> float:
    """Largest undistorted normalised radius up to which radial distortion does not fold back."""
    k1, k2, _, _, k3 = distortion
    r = np.linspace(0.0, max(3.0, 2.0 * corner_radius), 3001)
    r2 = r * r
    slope = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2 + 7.0 * k3 * r2 * r2 * r2
    folds = np.nonzero(slope <= 0.0)[0]
    fold_radius = float(r[folds[0]]) if folds.size else np.inf
    return min(fold_radius, 1.5 * corner_radius)


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """Pinhole intrinsics in px and OpenCV distortion (k1, k2, p1, p2, k3); image size in px."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: np.ndarray
    width: int
    height: int
    max_radius: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise CalibrationError(f"intrinsics: {name} is not finite ({value})")
            object.__setattr__(self, name, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise CalibrationError(f"intrinsics: fx, fy must be > 0, got {self.fx}, {self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CalibrationError(f"intrinsics: image size {self.width}x{self.height} is empty")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        dist = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        if dist.shape != (5,) or not np.all(np.isfinite(dist)):
            raise CalibrationError(
                f"intrinsics: distortion must be 5 finite numbers (k1, k2, p1, p2, k3), "
                f"got {np.shape(self.distortion)}"
            )
        dist.setflags(write=False)
        object.__setattr__(self, "distortion", dist)
        corners = np.array(
            [
                [-0.5, -0.5],
                [self.width - 0.5, -0.5],
                [-0.5, self.height - 0.5],
                [self.width - 0.5, self.height - 0.5],
            ]
        )
        corner_radius = float(np.max(np.linalg.norm(self.normalise(corners), axis=1)))
        object.__setattr__(self, "max_radius", _monotonic_radius(dist, corner_radius))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def normalise(self, points_px: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels -> (N, 2) undistorted normalised coordinates (x/z, y/z)."""
        pixels = as_points(points_px, 2, "pixels")
        if pixels.shape[0] == 0:
            return np.zeros((0, 2))
        out = cv2.undistortPoints(
            pixels.reshape(-1, 1, 2), self.K, self.distortion, criteria=_UNDISTORT_CRITERIA
        )
        return out.reshape(-1, 2)

    def project_normalised(self, normalised: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted normalised coordinates -> (N, 2) distorted pixels."""
        xy = as_points(normalised, 2, "normalised points")
        points = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return project_cam_points(points, self.fx, self.fy, self.cx, self.cy, self.distortion)[0]

    def inside(self, points_px: np.ndarray) -> np.ndarray:
        """(N, 2) px -> (N,) bool, inside the image (pixel centres at integers)."""
        u, v = points_px[:, 0], points_px[:, 1]
        return (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)


def _as_rotation(matrix: np.ndarray, what: str) -> np.ndarray:
    R = np.asarray(matrix, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise CalibrationError(f"pose: {what} must be a finite (3, 3) matrix, got {np.shape(R)}")
    error = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if error > 1e-6 or np.linalg.det(R) <= 0:
        raise CalibrationError(
            f"pose: {what} is not a rotation "
            f"(|RᵀR − I| = {error:.2g}, det = {np.linalg.det(R):.3g})"
        )
    return R


@dataclass(frozen=True, eq=False)
class Pose:
    """Rigid transform camera -> room: ``X_world = R_world_from_cam @ X_cam + t_world_from_cam``.

    ``t_world_from_cam`` (3,) m is the camera centre in the room. ``inverse()`` returns the
    transform the other way round (its fields then read cam_from_world).
    """

    R_world_from_cam: np.ndarray
    t_world_from_cam: np.ndarray

    def __post_init__(self) -> None:
        R = _as_rotation(self.R_world_from_cam, "R_world_from_cam")
        t = np.asarray(self.t_world_from_cam, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise CalibrationError(f"pose: t_world_from_cam must be 3 finite numbers, got {t}")
        for array in (R, t):
            array.setflags(write=False)
        object.__setattr__(self, "R_world_from_cam", R)
        object.__setattr__(self, "t_world_from_cam", t)

    @property
    def R_cam_from_world(self) -> np.ndarray:
        """(3, 3) rotation room -> camera."""
        return self.R_world_from_cam.T

    @property
    def t_cam_from_world(self) -> np.ndarray:
        """(3,) m: the room origin in the camera frame."""
        return -self.R_world_from_cam.T @ self.t_world_from_cam

    def inverse(self) -> Pose:
        """The transform in the opposite direction (cam_from_world stored in the same fields)."""
        return Pose(self.R_cam_from_world, self.t_cam_from_world)

    def to_world(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 3) room points, m."""
        return as_points(points_cam, 3, "points_cam") @ self.R_world_from_cam.T + (
            self.t_world_from_cam
        )

    def to_cam(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) room points -> (N, 3) camera-frame points, m."""
        points = as_points(points_world, 3, "points_world")
        return (points - self.t_world_from_cam) @ self.R_world_from_cam

    @classmethod
    def look_at(
        cls,
        position_m: np.ndarray,
        target_m: np.ndarray,
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ) -> Pose:
        """A camera at ``position_m`` looking at ``target_m``, image "up" towards ``up``."""
        position = as_points(position_m, 3, "look_at position_m")[0]
        forward = as_points(target_m, 3, "look_at target_m")[0] - position
        up_vector = as_points(up, 3, "look_at up")[0]
        norm = np.linalg.norm(forward)
        if norm < 1e-9:
            raise GeometryError("look_at: position and target coincide")
        z = forward / norm
        x = np.cross(z, up_vector)
        if np.linalg.norm(x) < 1e-6 * max(np.linalg.norm(up_vector), 1e-300):
            raise GeometryError(
                f"look_at: viewing direction {z.round(3)} is parallel to up {up_vector}; "
                "give another up vector"
            )
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return cls(np.column_stack([x, y, z]), position)

    @classmethod
    def from_opencv(cls, rvec: np.ndarray, tvec: np.ndarray) -> Pose:
        """From OpenCV's world->camera ``rvec, tvec`` (as solvePnP/calibrateCamera return)."""
        R_cam_from_world, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))
        t = np.asarray(tvec, dtype=np.float64).reshape(3)
        return cls(R_cam_from_world.T, -R_cam_from_world.T @ t)

    def to_opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's world->camera ``(rvec (3,), tvec (3,))``."""
        rvec, _ = cv2.Rodrigues(self.R_cam_from_world)
        return rvec.reshape(3), self.t_cam_from_world.copy()


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One calibrated camera in the room: id, intrinsics and pose."""

    id: str
    intrinsics: Intrinsics
    pose: Pose

    @property
    def centre_m(self) -> np.ndarray:
        """(3,) m camera centre in the room."""
        return self.pose.t_world_from_cam

    @property
    def optical_axis_world(self) -> np.ndarray:
        """(3,) unit optical axis (camera +z) in the room."""
        return self.pose.R_world_from_cam[:, 2]

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) room points, m -> ((N, 2) px, (N,) bool visible).

        Visible means in front of the camera, inside the image and within the radius where the
        distortion model is valid (so points far outside the field of view cannot fold back in).
        """
        pixels, _, visible = self._project(points_world, jacobian=False)
        return pixels, visible

    def project_jacobian(
        self, points_world: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) room points -> ((N, 2) px, (N, 2, 3) d(px)/d(point_world) px/m, (N,) visible)."""
        return self._project(points_world, jacobian=True)

    def _project(
        self, points_world: np.ndarray, jacobian: bool
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        cam = self.pose.to_cam(points_world)
        k = self.intrinsics
        pixels, jac = project_cam_points(
            cam, k.fx, k.fy, k.cx, k.cy, k.distortion, jacobian=jacobian
        )
        if jac is not None:
            jac = jac @ self.pose.R_cam_from_world
        z = cam[:, 2]
        in_front = z > _MIN_DEPTH_M
        radius2 = (cam[:, 0] ** 2 + cam[:, 1] ** 2) / np.where(in_front, z * z, 1.0)
        visible = in_front & (radius2 <= k.max_radius**2) & k.inside(pixels)
        return pixels, jac, visible

    def rays_cam(self, points_px: np.ndarray) -> np.ndarray:
        """(N, 2) px -> (N, 3) unit rays in the camera frame (undistorted)."""
        xy = self.intrinsics.normalise(points_px)
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def rays_world(self, points_px: np.ndarray) -> np.ndarray:
        """(N, 2) px -> (N, 3) unit rays in the room frame, from the camera centre."""
        return self.rays_cam(points_px) @ self.pose.R_world_from_cam.T

    def off_axis_angle(self, points_px: np.ndarray) -> np.ndarray:
        """(N, 2) px -> (N,) θc rad, the angle between each pixel's ray and the optical axis."""
        return np.arccos(np.clip(self.rays_cam(points_px)[:, 2], -1.0, 1.0))

    def rays_and_off_axis(self, points_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) px -> ((N, 3) unit rays in the room frame, (N,) θc rad): :meth:`rays_world`
        and :meth:`off_axis_angle` from one undistortion of the pixels."""
        rays = self.rays_cam(points_px)
        theta = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
        return rays @ self.pose.R_world_from_cam.T, theta
