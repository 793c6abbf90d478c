"""The shapes a room is drawn with, numpy in and out: the room's edges, the floor grid, a
covariance's ellipsoid, and a robot's trail with interpolation between its samples.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


def covariance_ellipsoid(cov: np.ndarray, sigmas: float) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (3,) m and rotation quaternion (4,) xyzw of the ``sigmas``-σ ellipsoid."""
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] = -vectors[:, 0]
    return sigmas * np.sqrt(np.clip(values, 0.0, None)), _quaternion_xyzw(vectors)


def _quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix (3, 3) (Shepperd's method)."""
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    candidates = (trace, R[0, 0], R[1, 1], R[2, 2])
    k = int(np.argmax(candidates))
    if k == 0:
        w = math.sqrt(1.0 + trace) / 2
        q = (
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
            w,
        )
    else:
        i, j, m = (k - 1, k % 3, (k + 1) % 3)
        qi = math.sqrt(max(1.0 + 2 * R[i, i] - trace, 0.0)) / 2
        xyz = [0.0, 0.0, 0.0]
        xyz[i] = qi
        xyz[j] = (R[j, i] + R[i, j]) / (4 * qi)
        xyz[m] = (R[m, i] + R[i, m]) / (4 * qi)
        q = (*xyz, (R[m, j] - R[j, m]) / (4 * qi))
    return np.array(q)


def room_edges(size_m: tuple[float, float, float]) -> list[np.ndarray]:
    x, y, z = size_m
    floor = np.array([[0, 0, 0], [x, 0, 0], [x, y, 0], [0, y, 0], [0, 0, 0]], dtype=np.float64)
    up = np.array([0.0, 0.0, z])
    ceiling = floor + up
    posts = [np.array([c, c + up]) for c in floor[:4]]
    return [floor, ceiling, *posts]


def floor_grid(size_m: tuple[float, float, float], step_m: float = 1.0) -> list[np.ndarray]:
    x, y, _ = size_m
    lines = [np.array([[i, 0, 0], [i, y, 0]]) for i in np.arange(step_m, x, step_m)]
    lines += [np.array([[0, j, 0], [x, j, 0]]) for j in np.arange(step_m, y, step_m)]
    return lines


class History:
    """Timestamped 3D positions of one robot: a thinned trail and interpolation."""

    def __init__(self, keep_s: float, spacing_s: float, maxlen: int = 4096) -> None:
        self.keep_ns = round(keep_s * 1e9)
        self.spacing_ns = round(spacing_s * 1e9)
        self.items: deque[tuple[int, np.ndarray]] = deque(maxlen=maxlen)
        self.logged_ns = -(2**62)

    def add(self, t_ns: int, position_m: np.ndarray) -> None:
        """Add a sample; older than the newest is ignored. The newest sample is always kept;
        the ones before it are at least ``spacing_s`` apart."""
        items = self.items
        if items and t_ns < items[-1][0]:
            return
        if len(items) >= 2 and items[-1][0] - items[-2][0] < self.spacing_ns:
            items[-1] = (t_ns, position_m)
        else:
            items.append((t_ns, position_m))
        while self.items and self.items[0][0] < t_ns - self.keep_ns:
            self.items.popleft()

    def points(self) -> np.ndarray:
        return np.array([p for _, p in self.items])

    def at(self, t_ns: int, max_gap_ns: int) -> np.ndarray | None:
        """Linear interpolation at ``t_ns`` between samples at most ``max_gap_ns`` apart."""
        before = after = None
        for item in self.items:
            if item[0] <= t_ns:
                before = item
            elif after is None:
                after = item
                break
        if before is not None and before[0] == t_ns:
            return before[1]
        if before is None or after is None or after[0] - before[0] > max_gap_ns:
            return None
        w = (t_ns - before[0]) / (after[0] - before[0])
        return (1.0 - w) * before[1] + w * after[1]
