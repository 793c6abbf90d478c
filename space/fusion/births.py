"""Where new tracks start: initial positions and covariances from spots no track took.

A spot with a range gives a point by itself: bearing × range, the range corrected for the
emitter pattern along that bearing. A rangeless spot (no range, or one flagged unusable)
waits up to ``pair_window_s`` for another camera's rangeless ray that passes within
``birth_gate_m`` of it; the two are then triangulated with the point solver.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from space.fusion.measurement import CameraView
from space.fusion.range_model import distance_from_range
from space.fusion.solver import PointObservation, solve_point


@dataclass(eq=False)  # removed from a list by identity: its arrays do not compare
class _Pending:
    """An unassigned rangeless spot waiting for a second camera's ray to meet."""

    camera_id: str
    timestamp_ns: int
    pixel_px: np.ndarray
    sigma_px: float
    centre_m: np.ndarray
    ray: np.ndarray


class Births:
    """Initial states for new tracks; keeps the rangeless rays waiting for a partner."""

    def __init__(
        self,
        cameras: Mapping[str, CameraView],
        emitter_axis: np.ndarray,
        pattern: Callable[[np.ndarray], np.ndarray],
        pair_window_s: float,
        birth_gate_m: float,
        robust_loss: str,
        robust_loss_scale: float,
    ) -> None:
        self._cameras = cameras
        self._axis = emitter_axis
        self._pattern = pattern
        self._window_ns = int(pair_window_s * 1e9)
        self._gap_m = birth_gate_m
        self._pending: list[_Pending] = []
        self._loss, self._loss_scale = robust_loss, robust_loss_scale

    def from_spots(
        self,
        camera: CameraView,
        timestamp_ns: int,
        z: np.ndarray,
        variance: np.ndarray,
        ranged: np.ndarray,
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Spots (``z`` (S, 3) [u px, v px, range m], ``variance`` (S, 3), ``ranged`` (S,))
        -> (position (3,) m, covariance (3, 3) m²) for each new track they start."""
        if not z.shape[0]:
            return []
        rays = camera.model.rays_world(z[:, :2])
        cutoff = timestamp_ns - self._window_ns
        self._pending = [p for p in self._pending if p.timestamp_ns >= cutoff]
        starts = []
        for i, ray in enumerate(rays):
            if ranged[i]:
                starts.append(self._from_range(camera, z[i], variance[i], ray))
                continue
            pending = _Pending(
                camera.model.id,
                timestamp_ns,
                z[i, :2].copy(),
                math.sqrt(variance[i, 0]),
                camera.centre_m,
                ray,
            )
            start = self._from_rays(pending)
            if start is not None:
                starts.append(start)
        return starts

    def _from_range(self, camera: CameraView, z, variance, ray):
        """Bearing × range; σ across the ray from the pixel σ, along it from the range σ
        (both scaled to the true distance)."""
        distance = distance_from_range(z[2:3], ray[None], self._axis, self._pattern)[0]
        lateral = math.sqrt(variance[0]) / camera.focal_px * distance
        radial = math.sqrt(variance[2]) * distance / z[2]
        along = np.outer(ray, ray)
        cov = lateral**2 * (np.eye(3) - along) + radial**2 * along
        return camera.centre_m + ray * distance, cov

    def _from_rays(self, pending: _Pending):
        """Where this ray meets another camera's recent one; else it waits for a partner."""
        partner, best_gap = None, self._gap_m
        for other in self._pending:
            if other.camera_id != pending.camera_id:
                approach = _closest_approach(other, pending)
                if approach is not None and approach[1] < best_gap:
                    partner, best_gap = other, approach[1]
        if partner is None:
            self._pending.append(pending)
            return None
        self._pending.remove(partner)
        solution = solve_point(
            [
                PointObservation(self._cameras[p.camera_id].model, p.pixel_px, p.sigma_px)
                for p in (partner, pending)
            ],
            emitter_axis=self._axis,
            emitter_pattern=self._pattern,
            initial_m=_closest_approach(partner, pending)[0],
            loss=self._loss,
            loss_scale=self._loss_scale,
        )
        return (solution.position_m, solution.covariance_m2) if solution.ok else None


def _closest_approach(a: _Pending, b: _Pending) -> tuple[np.ndarray, float] | None:
    """Midpoint of two rays' closest approach and the gap there (m); None if the rays are
    parallel or meet behind either camera."""
    w = a.centre_m - b.centre_m
    ab = float(a.ray @ b.ray)
    denominator = 1.0 - ab * ab
    if denominator < 1e-9:
        return None
    aw, bw = float(a.ray @ w), float(b.ray @ w)
    sa = (ab * bw - aw) / denominator
    sb = (bw - ab * aw) / denominator
    if sa <= 0 or sb <= 0:
        return None
    on_a, on_b = a.centre_m + sa * a.ray, b.centre_m + sb * b.ray
    return 0.5 * (on_a + on_b), float(np.linalg.norm(on_a - on_b))
