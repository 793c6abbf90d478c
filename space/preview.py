"""Camera preview images: one frame shrunk for viewers and encoded as PNG (pure).

A camera node sends a low-rate preview so a person can see what the camera sees. It is the
frame reduced by whole blocks to at most ``max_width_px`` wide, each block kept as its
brightest pixel (:func:`space.spots.block_max`), so IRED spots of a few pixels stay visible at
a quarter of the width where averaging would fade them; deeper frames are scaled to 8 bits.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from space.errors import SpaceError
from space.spots import block_max

MAX_WIDTH_PX = 320


class PreviewError(SpaceError):
    """A frame that cannot be made into a preview (not a grey integer image)."""


def preview_image(image: np.ndarray, bits: int, max_width_px: int = MAX_WIDTH_PX) -> np.ndarray:
    """``image`` (H, W) uint8/uint16 grey levels of ``bits`` significant bits -> (h, w) uint8,
    reduced by the smallest whole factor f with ceil(W / f) <= ``max_width_px`` (then h =
    ceil(H / f)), each pixel the brightest of its f × f block."""
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.size == 0:
        shape = getattr(image, "shape", type(image).__name__)
        raise PreviewError(f"preview: expected a grey (H, W) image, got {shape}")
    if image.dtype not in (np.uint8, np.uint16):
        raise PreviewError(f"preview: image dtype {image.dtype}, expected uint8 or uint16")
    if not 1 <= bits <= 8 * image.itemsize:
        raise PreviewError(f"preview: {bits}-bit grey levels cannot be held in {image.dtype}")
    if max_width_px < 1:
        raise PreviewError(f"preview: width {max_width_px} px, at least 1 needed")
    small = block_max(image, max(1, math.ceil(image.shape[1] / max_width_px)))
    small = np.minimum(small, 2**bits - 1)
    if bits > 8:
        small = small >> (bits - 8)
    elif bits < 8:
        small = small << (8 - bits)
    return small.astype(np.uint8)


def preview_png(image: np.ndarray, bits: int, max_width_px: int = MAX_WIDTH_PX) -> bytes:
    """:func:`preview_image` encoded as PNG bytes (what ``preview_key`` carries)."""
    ok, encoded = cv2.imencode(".png", preview_image(image, bits, max_width_px))
    if not ok:
        raise PreviewError("preview: PNG encoding failed")
    return encoded.tobytes()
