"""Circle-grid calibration targets: symmetric and asymmetric grids, dark-on-bright (printed)
or bright-on-dark (backlit or retro-reflective, what a camera behind an infrared-pass filter
sees best).

The blob detector's settings come from the board and the image, not from fixed constants:

- **size**: a circle's image diameter is ``diameter_m / spacing_m`` times the grid spacing in
  the image; the spacing lies between that of a board spanning a twelfth of the image's
  shorter side and one spanning the whole longer side. That range (40× in diameter) is
  searched in windows of :data:`SIZE_WINDOW` in diameter, the largest first, so the grid
  search sees the circles of one size and not the print, the texture and the noise of a real
  room at every other size (what it meets in one wide window);
- **separation**: blobs closer than a third of the window's spacing are one blob;
- **shape**: blobs must be convex and not too elongated (a circle tilted by 84° passes), and
  as round as a circle tilted by 65° (circularity 0.6), which drops letters and corners;
- **contrast**: the threshold sweep runs between the darkest and the brightest grey level of
  the image after a 5 × 5 median filter (which keeps circles and drops pixel noise), so a dim
  infrared image with grey levels 20–70 is swept over 20–70, not over 10–220;
- **clutter**: an image where the detector finds more than :data:`MAX_BLOBS_PER_CIRCLE` times
  as many blobs as the grid has circles is given up at once (OpenCV's grid search takes
  minutes on thousands of blobs).

Asymmetric grids follow OpenCV's layout: ``cols`` circles per row, ``rows`` rows, circle (i, j)
at ``((2 j + i mod 2) s, i s)`` with ``s`` half the distance between neighbours in a row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from space.errors import CalibrationError

POLARITIES = ("dark", "bright", "auto")
SMALLEST_BOARD_SHARE = 1.0 / 12.0  # the board spans at least this share of the shorter side
THRESHOLD_STEPS = 16
MAX_BLOBS_PER_CIRCLE = 6
SIZE_WINDOW = 3.0  # largest / smallest circle diameter one search accepts
MIN_CIRCULARITY = 0.6


@dataclass(frozen=True)
class CircleGrid:
    """A grid of ``cols`` × ``rows`` circles of ``diameter_m`` at ``spacing_m`` between centres
    (asymmetric: ``spacing_m`` is OpenCV's ``s``, half the distance between neighbours in a
    row). ``polarity``: ``dark`` circles on a bright sheet, ``bright`` on a dark ground, or
    ``auto`` (try both)."""

    cols: int
    rows: int
    spacing_m: float
    diameter_m: float
    asymmetric: bool = False
    polarity: str = "auto"

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise CalibrationError(
                f"circle grid {self.cols}x{self.rows}: needs at least 3x3 circles "
                "(count the circles per row and the rows)"
            )
        if not self.spacing_m > 0:
            raise CalibrationError(f"circle spacing must be > 0 m, got {self.spacing_m}")
        pitch = self.spacing_m * (math.sqrt(2.0) if self.asymmetric else 1.0)
        if not 0 < self.diameter_m < pitch:
            raise CalibrationError(
                f"circle diameter {self.diameter_m} m must be > 0 and smaller than the distance "
                f"between neighbouring centres ({pitch:.4g} m)"
            )
        if self.polarity not in POLARITIES:
            raise CalibrationError(
                f"circle polarity must be one of {', '.join(POLARITIES)}, got {self.polarity!r}"
            )

    @property
    def name(self) -> str:
        kind = "asymmetric" if self.asymmetric else "symmetric"
        return (
            f"{kind} circle grid {self.cols}x{self.rows}, spacing {self.spacing_m * 1e3:g} mm, "
            f"circles {self.diameter_m * 1e3:g} mm"
        )

    def object_points(self) -> np.ndarray:
        """(cols·rows, 3) circle centres in the board frame (m, z = 0), OpenCV's order."""
        i, j = np.mgrid[0 : self.rows, 0 : self.cols]
        i, j = i.ravel(), j.ravel()
        x = (2 * j + i % 2) if self.asymmetric else j
        return np.stack([x, i, np.zeros(i.size)], axis=1).astype(np.float64) * self.spacing_m

    def extent_units(self) -> tuple[float, float]:
        """Width and height of the grid of centres, in units of ``spacing_m``."""
        width = 2 * (self.cols - 1) + 1 if self.asymmetric else self.cols - 1
        return float(width), float(self.rows - 1)


def size_windows(image_shape: tuple[int, ...], grid: CircleGrid) -> list[tuple[float, float]]:
    """(smallest, largest) circle diameters (px) to search, largest first, each window
    :data:`SIZE_WINDOW` wide and overlapping the next by half, covering every board size from a
    twelfth of the image's shorter side up to all of its longer side (see module doc)."""
    h, w = image_shape[:2]
    width_u, height_u = grid.extent_units()
    ratio = grid.diameter_m / grid.spacing_m
    smallest = max(0.5 * ratio * SMALLEST_BOARD_SHARE * min(w, h) / max(width_u, height_u), 2.3)
    largest = 1.5 * ratio * max(w, h) / min(width_u, height_u)
    windows = []
    top = largest
    while True:
        bottom = max(top / SIZE_WINDOW, smallest)
        windows.append((bottom, top))
        if bottom <= smallest:
            return windows
        top = bottom * math.sqrt(SIZE_WINDOW)


def blob_parameters(
    image: np.ndarray,
    grid: CircleGrid,
    bright: bool,
    diameters_px: tuple[float, float] | None = None,
) -> cv2.SimpleBlobDetector_Params:
    """Blob detector settings for ``grid`` in the (H, W) uint8 ``image`` (see module doc), for
    circles of ``diameters_px`` (smallest, largest; default the whole range)."""
    windows = size_windows(image.shape, grid)
    lo_d, hi_d = diameters_px or (windows[-1][0], windows[0][1])
    pitch_ratio = (math.sqrt(2.0) if grid.asymmetric else 1.0) * grid.spacing_m / grid.diameter_m
    params = cv2.SimpleBlobDetector_Params()
    params.blobColor = 255 if bright else 0
    params.filterByColor = True
    params.filterByArea = True
    params.minArea = max(math.pi / 4 * lo_d**2, 4.0)
    params.maxArea = math.pi / 4 * hi_d**2
    params.minDistBetweenBlobs = max(pitch_ratio * lo_d / 3.0, 2.0)
    params.filterByCircularity = True
    params.minCircularity = MIN_CIRCULARITY
    params.filterByConvexity = True
    params.minConvexity = 0.8
    params.filterByInertia = True
    params.minInertiaRatio = 0.1  # a circle tilted by 84° still passes
    smooth = cv2.medianBlur(image, 5)
    lo, hi = float(smooth.min()), float(smooth.max())
    if hi - lo < 8.0:
        lo, hi = max(lo - 4.0, 0.0), min(hi + 4.0, 255.0)
    params.minThreshold = lo
    params.maxThreshold = hi
    params.thresholdStep = max((hi - lo) / THRESHOLD_STEPS, 1.0)
    params.minRepeatability = 2
    return params


def detect_circles(image: np.ndarray, grid: CircleGrid) -> np.ndarray | None:
    """(H, W) uint8 grey image -> (cols·rows, 2) circle centres (px) in the order of
    :meth:`CircleGrid.object_points`, or None when the whole grid is not found."""
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if grid.asymmetric else cv2.CALIB_CB_SYMMETRIC_GRID
    polarities = {"dark": (False,), "bright": (True,), "auto": (False, True)}[grid.polarity]
    circles = grid.cols * grid.rows
    for bright in polarities:
        for window in size_windows(image.shape, grid):
            params = blob_parameters(image, grid, bright, window)
            detector = cv2.SimpleBlobDetector_create(params)
            blobs = len(detector.detect(image))
            if blobs < circles or blobs > MAX_BLOBS_PER_CIRCLE * circles:
                continue
            found, centres = cv2.findCirclesGrid(
                image, (grid.cols, grid.rows), flags=flags, blobDetector=detector
            )
            if found and centres is not None:
                return centres.reshape(-1, 2).astype(np.float64)
    return None
