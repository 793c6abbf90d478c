"""Circle-grid views for tests: a drawn grid (dark on white, or bright on a dark ground at
infrared-like low contrast) seen by a pinhole camera through OpenCV's perspective warp, then
blurred and given sensor noise. Known intrinsics, so a calibration can be checked against them."""

from __future__ import annotations

import cv2
import numpy as np

from space.calibration.circlegrid import CircleGrid

K_TRUE = np.array([[820.0, 0.0, 508.0], [0.0, 820.0, 390.0], [0.0, 0.0, 1.0]])
SIZE = (1024, 768)
PX_PER_M = 4000.0


def _texture(grid: CircleGrid, bright: bool, levels: tuple[int, int]) -> tuple[np.ndarray, float]:
    width_u, height_u = grid.extent_units()
    margin = 2.0 * grid.spacing_m
    w = round((width_u * grid.spacing_m + 2 * margin) * PX_PER_M)
    h = round((height_u * grid.spacing_m + 2 * margin) * PX_PER_M)
    ground, circle = levels if bright else (levels[1], levels[0])
    tex = np.full((h, w), ground, np.uint8)
    radius = round(grid.diameter_m / 2 * PX_PER_M)
    for x, y, _ in grid.object_points():
        centre = (round((x + margin) * PX_PER_M), round((y + margin) * PX_PER_M))
        cv2.circle(tex, centre, radius, int(circle), -1, cv2.LINE_AA)
    return tex, margin


def render_views(grid: CircleGrid, views: int, *, bright: bool = False, levels=(20, 230),
                 seed: int = 0) -> list[tuple[str, np.ndarray]]:  # fmt: skip
    """``views`` (name, (H, W) uint8) images of ``grid`` tilted up to 35° at 0.5–0.9 m."""
    rng = np.random.default_rng(seed)
    tex, margin = _texture(grid, bright, levels)
    width_u, height_u = grid.extent_units()
    half = np.array([width_u, height_u, 0.0]) * grid.spacing_m / 2
    images = []
    for n in range(views):
        rvec = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3)])
        R = cv2.Rodrigues(rvec)[0]
        shift = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.08, 0.08), 0.0])
        t = np.array([0.0, 0.0, rng.uniform(0.5, 0.9)]) + shift - R @ half
        # texture px -> board m (offset by the margin) -> image
        S = np.array([[1 / PX_PER_M, 0, -margin], [0, 1 / PX_PER_M, -margin], [0, 0, 1]])
        H = K_TRUE @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
        fill = int(np.median(tex[:2]))
        image = cv2.warpPerspective(tex, H, SIZE, flags=cv2.INTER_AREA, borderValue=fill)
        image = cv2.GaussianBlur(image, (0, 0), 0.8).astype(np.float64)
        image += rng.normal(0.0, 1.5, image.shape)
        images.append((f"view_{n:02d}.png", np.clip(image, 0, 255).astype(np.uint8)))
    return images
