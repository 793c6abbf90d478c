"""The tracker's measurement model: what one camera should report for each track.

For IRED positions X (T, 3) it predicts the distorted pixel and the on-axis-equivalent range,
their Jacobian d[u, v, range]/dX and whether the camera can see the IRED (in front, inside the
image, within the distortion model's valid radius, the IRED facing the camera).

Two paths compute the same thing: numpy over all tracks (``geometry.project_cam_points`` and
``range_model.predict_range``), and plain Python floats per track for the few tracks of a
room with the cos^m emitter pattern, where numpy's per-call overhead would dominate. Tests
hold the two together.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from space.fusion.range_model import default_pattern, predict_range
from space.geometry import CameraModel, project_cam_points
from space.messages import Observation
from space.offaxis import EmitterPattern

_SCALAR_MAX_TRACKS = 12
_MIN_COS = 0.02  # as range_model: θe beyond ≈ 88.9° is clamped


@dataclass(frozen=True, eq=False)
class CameraView:
    """A camera's parameters unpacked for fast per-bracket prediction."""

    model: CameraModel
    R_cam_from_world: np.ndarray
    centre_m: np.ndarray
    focal_px: float
    rows: tuple[tuple[float, float, float], ...]
    centre: tuple[float, float, float]
    lens: tuple[float, ...]

    @classmethod
    def of(cls, camera: CameraModel) -> CameraView:
        k = camera.intrinsics
        R = np.ascontiguousarray(camera.pose.R_cam_from_world)
        lens = (
            k.fx,
            k.fy,
            k.cx,
            k.cy,
            *k.distortion.tolist(),
            k.max_radius**2,
            k.width - 0.5,
            k.height - 0.5,
        )
        return cls(
            camera,
            R,
            camera.centre_m.copy(),
            math.sqrt(k.fx * k.fy),
            tuple(tuple(row) for row in R.tolist()),
            tuple(camera.centre_m.tolist()),
            lens,
        )


def light_share(obs: Observation) -> float | None:
    """A per-frame message's frame's share of its bracket's light: its exposure over the sum
    of the bracket's (t_r and every t_n); 1/frame_count where the exposure is not given. None
    for a bracket's message."""
    if obs.frame_index is None or not obs.frame_count:
        return None
    total = obs.reference_exposure_s + sum(obs.exposures_s)
    if obs.frame_exposure_s is None or len(obs.exposures_s) + 1 != obs.frame_count:
        return 1.0 / obs.frame_count
    return min(obs.frame_exposure_s / total, 1.0)


def frame_sigma_px(sigma_px: float, model_sigma_px: float | None, share: float | None) -> float:
    """A spot's pixel σ (px) for a filter that takes each message as independent.

    ``sigma_px`` holds the centroid's own noise σ_c and the camera model's error m
    (``model_sigma_px``; None: not given, σ as it is); ``share`` is the frame's share of its
    bracket's information on the pixel (the spot's ``information_share``, or where not given
    its share of the light, :func:`light_share`; None: a bracket's message, σ as it is). The model's
    error is common to a bracket's frames: counted in each frame as if independent, it would
    be counted once per frame. Each frame carries it instead in inverse proportion to its
    share of the light, σ² = σ_c² + m² / share. As a centroid's variance goes as 1/light
    (shot noise), the frames are then weighted by their light, as a fit of their common pixel
    would weight them, and a bracket's frames together give that fit's variance,
    m² + 1 / Σ 1/σ_c², the model's error once: a bracket message's."""
    if not model_sigma_px or share is None or not 0.0 < share < 1.0:
        return sigma_px
    m2 = model_sigma_px * model_sigma_px
    return math.sqrt(sigma_px * sigma_px + m2 * (1.0 / share - 1.0))


def measure(
    view: CameraView,
    positions_m: np.ndarray,
    emitter_axis: np.ndarray,
    pattern: Callable[[np.ndarray], np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted [u px, v px, range m] (T, 3), Jacobian (T, 3, 3) w.r.t. the IRED position
    and visibility (T,) bool for IREDs at ``positions_m`` (T, 3) with unit ``emitter_axis``."""
    pattern = default_pattern() if pattern is None else pattern
    if isinstance(pattern, EmitterPattern) and positions_m.shape[0] <= _SCALAR_MAX_TRACKS:
        return _measure_scalar(view, positions_m, emitter_axis, pattern.m)
    return _measure_vector(view, positions_m, emitter_axis, pattern)


def measure_rows(
    view: CameraView,
    positions_m: np.ndarray,
    emitter_axis: np.ndarray,
    pattern: Callable[[np.ndarray], np.ndarray] | None,
) -> tuple[list[tuple[float, float, float]], np.ndarray, list[bool]]:
    """:func:`measure` with the predictions and visibilities as Python lists (T rows of
    (u px, v px, range m), T bools) and the Jacobian (T, 3, 3) as an array, for callers
    that go on in plain floats."""
    pattern = default_pattern() if pattern is None else pattern
    if isinstance(pattern, EmitterPattern) and positions_m.shape[0] <= _SCALAR_MAX_TRACKS:
        h, J, visible = _measure_lists(view, positions_m, emitter_axis, pattern.m)
        return h, np.array(J).reshape(len(h), 3, 3), visible
    h, J, visible = _measure_vector(view, positions_m, emitter_axis, pattern)
    return [tuple(row) for row in h.tolist()], J, visible.tolist()


def _measure_vector(view, positions_m, emitter_axis, pattern):
    rel = positions_m - view.centre_m
    cam = rel @ view.R_cam_from_world.T
    fx, fy, cx, cy, k1, k2, p1, p2, k3, max_r2, u_max, v_max = view.lens
    pixels, jac = project_cam_points(
        cam, fx, fy, cx, cy, np.array([k1, k2, p1, p2, k3]), jacobian=True
    )
    ranges, d_range = predict_range(positions_m, view.centre_m, emitter_axis, pattern)
    n = positions_m.shape[0]
    h = np.empty((n, 3))
    h[:, :2] = pixels
    h[:, 2] = ranges
    J = np.empty((n, 3, 3))
    J[:, :2] = jac @ view.R_cam_from_world
    J[:, 2] = d_range
    depth = cam[:, 2]
    radius2 = (cam[:, 0] ** 2 + cam[:, 1] ** 2) / np.maximum(depth * depth, 1e-12)
    visible = (
        (depth > 0)
        & (radius2 <= max_r2)
        & (pixels[:, 0] >= -0.5)
        & (pixels[:, 0] < u_max)
        & (pixels[:, 1] >= -0.5)
        & (pixels[:, 1] < v_max)
        & (rel @ emitter_axis < 0)
    )
    return h, J, visible


def _measure_scalar(view, positions_m, emitter_axis, exponent):
    """The same model in Python floats, one track at a time (see module docstring)."""
    h, J, visible = _measure_lists(view, positions_m, emitter_axis, exponent)
    n = len(h)
    return np.array(h).reshape(n, 3), np.array(J).reshape(n, 3, 3), np.array(visible, dtype=bool)


def _measure_lists(view, positions_m, emitter_axis, exponent):
    """:func:`_measure_scalar` before its arrays: rows (u, v, range), the Jacobians' entries
    flat (9 per track) and visibilities."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = view.rows
    ox, oy, oz = view.centre
    ex, ey, ez = emitter_axis.tolist()
    fx, fy, cx, cy, k1, k2, p1, p2, k3, max_r2, u_max, v_max = view.lens
    # Products of constants, hoisted (as evaluated left to right: the same floats).
    p1_2, p2_2, p1_6, p2_6, k2_2, k3_3 = 2.0 * p1, 2.0 * p2, 6.0 * p1, 6.0 * p2, 2.0 * k2, 3.0 * k3
    power, half_m = -0.5 * exponent, 0.5 * exponent
    floor_factor = _MIN_COS**power
    h, J, visible = [], [], []
    for X, Y, Z in positions_m.tolist():
        rx, ry, rz = X - ox, Y - oy, Z - oz
        xc = a0 * rx + a1 * ry + a2 * rz
        yc = b0 * rx + b1 * ry + b2 * rz
        zc = c0 * rx + c1 * ry + c2 * rz
        iz = 1.0 / (1e-6 if 1e-6 > zc else zc)
        x, y = xc * iz, yc * iz
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        u = fx * (x * radial + p1_2 * xy + p2 * (r2 + 2.0 * xx)) + cx
        v = fy * (y * radial + p1 * (r2 + 2.0 * yy) + p2_2 * xy) + cy
        g2 = 2.0 * (k1 + r2 * (k2_2 + k3_3 * r2))
        cross = g2 * xy + p1_2 * x + p2_2 * y
        ja = fx * (radial + g2 * xx + p1_2 * y + p2_6 * x) * iz
        jb = fx * cross * iz
        jc = fy * cross * iz
        jd = fy * (radial + g2 * yy + p1_6 * y + p2_2 * x) * iz
        je, jf = -(ja * x + jb * y), -(jc * x + jd * y)
        # Range: d / sqrt(P), P = cos^m θe, cos θe = axis · (C − X) / d.
        d = math.sqrt(rx * rx + ry * ry + rz * rz)
        inv_d = 1.0 / (1e-9 if 1e-9 > d else d)
        cos = -(ex * rx + ey * ry + ez * rz) * inv_d
        factor = cos**power if cos >= _MIN_COS else floor_factor
        rng = d * factor
        # d(range)/dX = range · (r̂ / d − (m / 2) · d(cos θe)/dX / cos θe), r̂ = (X − C) / d.
        if cos >= _MIN_COS:
            rg, along = rng * (half_m / cos * inv_d), inv_d * rng
            gx = (rx * inv_d) * along + rg * (ex + cos * rx * inv_d)
            gy = (ry * inv_d) * along + rg * (ey + cos * ry * inv_d)
            gz = (rz * inv_d) * along + rg * (ez + cos * rz * inv_d)
        else:
            gx, gy, gz = rx * inv_d * factor, ry * inv_d * factor, rz * inv_d * factor
        h.append((u, v, rng))
        J += (
            ja * a0 + jb * b0 + je * c0,
            ja * a1 + jb * b1 + je * c1,
            ja * a2 + jb * b2 + je * c2,
            jc * a0 + jd * b0 + jf * c0,
            jc * a1 + jd * b1 + jf * c1,
            jc * a2 + jd * b2 + jf * c2,
            gx,
            gy,
            gz,
        )
        visible.append(
            zc > 1e-6 and r2 <= max_r2 and -0.5 <= u < u_max and -0.5 <= v < v_max and cos > 0.0
        )
    return h, J, visible
