"""Finding IRED spots and their sub-pixel centroids (pure).

Spots are found on raw grey levels (the response is monotone, so thresholds carry over) and
measured on linearised, background-subtracted pixels.
"""

from __future__ import annotations

import cv2
import numpy as np


def brightest_spot(image: np.ndarray, blur_px: int = 5) -> tuple[int, int, int]:
    """Column, row and blurred grey level of the brightest blob in a raw frame (H, W)."""
    blurred = cv2.blur(image, (blur_px, blur_px))
    _, peak, _, (u, v) = cv2.minMaxLoc(blurred)
    return int(u), int(v), int(peak)


def centroid(
    linear: np.ndarray, centre_px: tuple[int, int], radius_px: int, background: float
) -> tuple[float, float]:
    """Intensity-weighted centroid (u, v) in pixels of a window around ``centre_px``.

    ``linear``: (H, W) linearised frame; pixels below ``background`` weigh nothing. Pixel
    centres are at integer coordinates (OpenCV's convention).
    """
    u0, v0 = centre_px
    h, w = linear.shape
    r0, r1 = max(v0 - radius_px, 0), min(v0 + radius_px + 1, h)
    c0, c1 = max(u0 - radius_px, 0), min(u0 + radius_px + 1, w)
    window = np.clip(linear[r0:r1, c0:c1].astype(np.float64) - background, 0.0, None)
    total = float(window.sum())
    if total <= 0:
        return float(u0), float(v0)
    rows = np.arange(r0, r1, dtype=np.float64)
    cols = np.arange(c0, c1, dtype=np.float64)
    v = float(window.sum(axis=1) @ rows) / total
    u = float(window.sum(axis=0) @ cols) / total
    return u, v
