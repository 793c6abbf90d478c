"""What a camera's radiometric range measures, as a function of the IRED's position.

A camera node corrects its range for its own off-axis falloff V(θc) but cannot know the
emitter angle θe (between the IRED axis and the direction from the IRED to the camera), so it
reports the on-axis-equivalent range: the received irradiance scales as P(θe) / d², hence

    range_m = d / sqrt(P(θe)),    d = |X − C|,    cos θe = axis · (C − X) / d.

The fusion predicts that from a candidate position X and needs its gradient in X. Patterns are
callables θ (rad) -> relative intensity (P(0) = 1) taking numpy arrays.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from space.offaxis import EmitterPattern

# θe beyond acos(0.02) ≈ 88.9° is clamped: the pattern carries no usable light there.
_MIN_COS = 0.02
_DEFAULT_HALF_ANGLE_DEG = 60.0


def default_pattern() -> EmitterPattern:
    """cos^m θ with the intensity halved at 60° (m = 1)."""
    return EmitterPattern.from_half_angle(_DEFAULT_HALF_ANGLE_DEG)


def no_correction(theta_rad: np.ndarray) -> np.ndarray:
    """P(θ) = 1: ranges are taken as true distances."""
    return np.ones_like(np.asarray(theta_rad, dtype=np.float64))


def _pattern_of_cos(
    pattern: Callable[[np.ndarray], np.ndarray], cos_theta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """P and dP/d(cos θ) of any pattern callable; central differences where not analytic."""
    if isinstance(pattern, EmitterPattern):
        value = cos_theta**pattern.m
        return value, pattern.m * value / cos_theta
    step = 1e-6
    upper = np.minimum(cos_theta + step, 1.0)
    lower = cos_theta - step
    value = np.asarray(pattern(np.arccos(cos_theta)), dtype=np.float64)
    slope = (pattern(np.arccos(upper)) - pattern(np.arccos(lower))) / (upper - lower)
    return value, slope


def pattern_terms(cos_raw: np.ndarray, pattern: Callable[[np.ndarray], np.ndarray]):
    """The emitter pattern's terms of the range at cos θe ``cos_raw`` (any shape): cos θe
    clamped where the pattern carries no usable light, where it was clamped, P (floored),
    dP/d(cos θ) and the range's scale 1/sqrt(P)."""
    clamped = cos_raw < _MIN_COS
    cos_theta = np.where(clamped, _MIN_COS, cos_raw)
    intensity, slope = _pattern_of_cos(pattern, cos_theta)
    intensity = np.maximum(intensity, 1e-12)
    return cos_theta, clamped, intensity, slope, 1.0 / np.sqrt(intensity)


def predict_range(
    points_m: np.ndarray,
    centres_m: np.ndarray,
    emitter_axis: np.ndarray,
    pattern: Callable[[np.ndarray], np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """On-axis-equivalent range each camera would report for an IRED at each point.

    ``points_m``: (N, 3) IRED positions; ``centres_m``: (N, 3) or (3,) camera centres;
    ``emitter_axis``: (3,) unit IRED axis in the room; ``pattern``: P(θe), None for the default.
    Returns ``range_m`` (N,) and its gradient d(range)/d(point) (N, 3), dimensionless.
    """
    pattern = default_pattern() if pattern is None else pattern
    to_camera = centres_m - points_m
    distance = np.sqrt(np.einsum("ij,ij->i", to_camera, to_camera))
    distance = np.maximum(distance, 1e-9)
    unit = to_camera / distance[:, None]
    cos_theta, clamped, intensity, slope, scale = pattern_terms(unit @ emitter_axis, pattern)
    range_m = distance * scale
    # d(cos θ)/d(C − X) = (axis − cos θ · unit) / d; zero where clamped.
    dcos = (emitter_axis[None, :] - cos_theta[:, None] * unit) / distance[:, None]
    dcos[clamped] = 0.0
    d_range_d_vector = unit * scale[:, None] - (0.5 * range_m * slope / intensity)[:, None] * dcos
    return range_m, -d_range_d_vector


def predict_ranges(
    points_m: Sequence[Sequence[float]],
    centre_m: Sequence[float],
    emitter_axis: Sequence[float],
    pattern: Callable[[np.ndarray], np.ndarray] | None,
) -> list[float]:
    """The ranges of :func:`predict_range` (without their gradient) for a few points, all seen
    by one camera, given and returned as Python floats: ``points_m`` N rows (x, y, z) m,
    ``centre_m`` (3) the camera centre, ``emitter_axis`` (3) unit. With the cos^m pattern the
    same arithmetic runs in plain floats (numpy's per-call cost dominates a handful of
    points); other patterns go through :func:`predict_range`."""
    pattern = default_pattern() if pattern is None else pattern
    if not isinstance(pattern, EmitterPattern):
        points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        centre = np.asarray(centre_m, dtype=np.float64)
        return predict_range(points, centre, np.asarray(emitter_axis), pattern)[0].tolist()
    cx, cy, cz = centre_m
    ex, ey, ez = emitter_axis
    m = pattern.m
    out = []
    for x, y, z in points_m:
        dx, dy, dz = cx - x, cy - y, cz - z
        distance = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-9)
        cos_theta = max((dx * ex + dy * ey + dz * ez) / distance, _MIN_COS)
        out.append(distance / math.sqrt(max(cos_theta**m, 1e-12)))
    return out


def distance_from_range(
    range_m: np.ndarray,
    ray_world: np.ndarray,
    emitter_axis: np.ndarray,
    pattern: Callable[[np.ndarray], np.ndarray] | None,
) -> np.ndarray:
    """Inverse of ``predict_range`` along a known ray: true distance d for each reported range.

    ``ray_world``: (N, 3) unit rays from the camera towards the IRED. θe depends only on the
    ray's direction (the IRED looks back along −ray), so d = range · sqrt(P(θe)).
    """
    pattern = default_pattern() if pattern is None else pattern
    cos_theta = np.maximum(-(ray_world @ emitter_axis), _MIN_COS)
    intensity, _ = _pattern_of_cos(pattern, cos_theta)
    return np.asarray(range_m) * np.sqrt(np.maximum(intensity, 1e-12))
