"""Camera intrinsics from views of a planar board: chessboard, ChArUco or circle grid (symmetric
or asymmetric, dark circles on a bright sheet or bright ones on a dark ground — the backlit or
retro-reflective targets that cameras behind infrared-pass filters see best), OpenCV underneath.

Each image is searched for the board; chessboard corners are refined to sub-pixel precision
(``cv2.cornerSubPix``, window sized from the board's spacing in the image), ChArUco corners
come from OpenCV's detector, refined until a step is under 1e-4 px (OpenCV's default stops at
the first step under 0.1 px, which leaves a corner up to 0.1 px from where the search began
rather than where the corner is), and may be partial, circle centres come from a blob
detector whose size, spacing and threshold range follow from the board's geometry, the image
size and the image's own grey levels (:mod:`calibration.circlegrid`).
``cv2.calibrateCameraExtended`` then fits ``fx, fy, cx, cy`` and the 5-coefficient distortion
(k1, k2, p1, p2, k3); for narrow view sets the principal point can be held at the image centre
and fx/fy at 1. Views whose
reprojection error stands out from the others are left out one at a time, with the reason,
and the fit repeated. Everything a person needs to judge the result is in
:class:`IntrinsicsResult`: the overall RMS (px), each view's RMS, the left-out views and why,
and the standard deviations OpenCV estimates for the parameters, and the share of the image the
used views' points cover.

Bad input (images of different sizes, a board never found, too few views, views that do not
determine the focal length) raises :class:`CalibrationError` saying what to capture next.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from space.calibration.circlegrid import CircleGrid, detect_circles
from space.errors import CalibrationError
from space.geometry import Intrinsics

MIN_VIEWS = 3  # OpenCV's minimum for a full model; 10+ views give a sound calibration
MIN_CHARUCO_CORNERS = 6
OUTLIER_FACTOR = 3.0  # a view is an outlier above this many times the median view RMS ...
OUTLIER_FLOOR_PX = 0.3  # ... and above this absolute RMS
MAX_FOCAL_REL_SIGMA = 0.01  # focal length standard deviation above this: views too similar
MIN_TILT_DEG = 10.0  # some view must be tilted at least this much for the focal length
DETECT_MAX_SIDE_PX = 800
COVERAGE_CELLS = (8, 6)  # the image is cut into this many cells (across, down) for coverage
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-4)


@dataclass(frozen=True)
class Chessboard:
    """A chessboard of ``cols`` × ``rows`` inner corners, squares of ``square_m`` metres."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise CalibrationError(
                f"board {self.cols}x{self.rows}: needs at least 3x3 inner corners "
                "(count the inner corners, not the squares)"
            )
        if not self.square_m > 0:
            raise CalibrationError(f"board square size must be > 0 m, got {self.square_m}")

    @property
    def name(self) -> str:
        return f"chessboard {self.cols}x{self.rows} inner corners, {self.square_m * 1e3:g} mm"

    def object_points(self) -> np.ndarray:
        """(cols·rows, 3) inner corners in the board frame (m, z = 0), OpenCV's row-major order."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_m


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board of ``cols`` × ``rows`` squares (not corners) of ``square_m``, ArUco
    markers of ``marker_m`` from the named OpenCV dictionary."""

    cols: int
    rows: int
    square_m: float
    marker_m: float
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise CalibrationError(f"ChArUco board {self.cols}x{self.rows}: needs 3x3 squares")
        if not 0 < self.marker_m < self.square_m:
            raise CalibrationError(
                f"ChArUco markers ({self.marker_m} m) must be smaller than squares "
                f"({self.square_m} m)"
            )
        if not hasattr(cv2.aruco, self.dictionary):
            raise CalibrationError(f"unknown ArUco dictionary {self.dictionary!r}")

    @property
    def name(self) -> str:
        return (
            f"ChArUco {self.cols}x{self.rows} squares, {self.square_m * 1e3:g} mm, markers "
            f"{self.marker_m * 1e3:g} mm {self.dictionary}"
        )

    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.cols, self.rows), self.square_m, self.marker_m, dictionary
        )


Board = Chessboard | CharucoSpec | CircleGrid


@dataclass(frozen=True, eq=False)
class BoardView:
    """A board found in one image: ``image_px`` (N, 2) corners, ``object_m`` (N, 3) the same
    corners on the board (m)."""

    name: str
    image_px: np.ndarray
    object_m: np.ndarray


@dataclass(frozen=True)
class ViewReport:
    """One image's outcome: ``rms_px`` (NaN when not fitted), ``used``, ``reason`` if not."""

    name: str
    corners: int
    rms_px: float
    used: bool
    reason: str = ""


@dataclass(frozen=True, eq=False)
class IntrinsicsResult:
    """The calibration: ``intrinsics``, overall ``rms_px``, per-image ``views``; ``sigma``:
    standard deviations of fx, fy, cx, cy (px) and k1, k2, p1, p2, k3; ``residuals_px``:
    (N, 2) reprojection residuals and ``points_px`` (N, 2) the corners they belong to, over
    the used views (for reports)."""

    intrinsics: Intrinsics
    rms_px: float
    views: tuple[ViewReport, ...]
    sigma: dict[str, float]
    board: str
    points_px: np.ndarray = field(repr=False)
    residuals_px: np.ndarray = field(repr=False)
    coverage: float = math.nan
    fixed: tuple[str, ...] = ()

    @property
    def used(self) -> tuple[ViewReport, ...]:
        return tuple(v for v in self.views if v.used)

    @property
    def left_out(self) -> tuple[ViewReport, ...]:
        return tuple(v for v in self.views if not v.used)

    def info(self) -> dict[str, object]:
        """Keys for the calibration file's ``[intrinsics]`` section (beyond the parameters)."""
        return {
            "rms_px": self.rms_px,
            "board": self.board,
            "views_used": len(self.used),
            "views_left_out": [f"{v.name}: {v.reason}" for v in self.left_out],
            "view_rms_px": {v.name: v.rms_px for v in self.used},
            "coverage": self.coverage,
            "fixed": list(self.fixed),
            "sigma": dict(self.sigma),
        }


def image_coverage(points_px: np.ndarray, width: int, height: int) -> float:
    """Share (0–1) of the image's :data:`COVERAGE_CELLS` cells that hold at least one of
    ``points_px`` (N, 2): 1 when the views reach every part of the image, corners included."""
    nx, ny = COVERAGE_CELLS
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < width) & (pts[:, 1] >= 0) & (pts[:, 1] < height)
    pts = pts[inside]
    if not len(pts):
        return 0.0
    cx = np.minimum((pts[:, 0] / width * nx).astype(int), nx - 1)
    cy = np.minimum((pts[:, 1] / height * ny).astype(int), ny - 1)
    return len(set(zip(cx.tolist(), cy.tolist(), strict=True))) / (nx * ny)


def _subpix_window(corners: np.ndarray, board: Chessboard) -> int:
    grid = corners.reshape(board.rows, board.cols, 2)
    spacing = min(
        float(np.min(np.linalg.norm(np.diff(grid, axis=1), axis=2))),
        float(np.min(np.linalg.norm(np.diff(grid, axis=0), axis=2))),
    )
    return int(np.clip(0.4 * spacing, 2, 11))


def detect_chessboard(image: np.ndarray, board: Chessboard) -> np.ndarray | None:
    """(H, W) uint8 grey image -> (cols·rows, 2) sub-pixel corners in OpenCV order, or None.

    The board is searched on a copy at most ``DETECT_MAX_SIDE_PX`` wide (OpenCV's detector
    takes seconds to give up on a large image), then its corners are refined on the full
    image; the sector-based detector is the fallback for blur and strong distortion."""
    size = (board.cols, board.rows)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    scale = min(1.0, DETECT_MAX_SIDE_PX / max(image.shape))
    small = (
        image
        if scale == 1.0
        else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    )
    found, corners = cv2.findChessboardCorners(small, size, flags=flags)
    if found:
        corners = ((corners + 0.5) / scale - 0.5).astype(np.float32)
        window = _subpix_window(corners.reshape(-1, 2), board)
        corners = cv2.cornerSubPix(image, corners, (window, window), (-1, -1), _SUBPIX_CRITERIA)
        return corners.reshape(-1, 2).astype(np.float64)
    found, corners = cv2.findChessboardCornersSB(image, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    return corners.reshape(-1, 2).astype(np.float64) if found else None


def detect_charuco(image: np.ndarray, spec: CharucoSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """(H, W) uint8 grey -> ((N, 2) corners px, (N, 3) board points m), or None if fewer than
    ``MIN_CHARUCO_CORNERS`` corners are found (a partly visible board is fine)."""
    board = spec.board()
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMaxIterations = _SUBPIX_CRITERIA[1]
    params.cornerRefinementMinAccuracy = _SUBPIX_CRITERIA[2]
    detector = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), params)
    corners, ids, _, _ = detector.detectBoard(image)
    if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
        return None
    obj, img = board.matchImagePoints(corners, ids)
    return img.reshape(-1, 2).astype(np.float64), obj.reshape(-1, 3).astype(np.float64)


def _as_grey8(image: np.ndarray, name: str) -> np.ndarray:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise CalibrationError(f"{name}: not a grey or colour image (shape {image.shape})")
    if image.dtype == np.uint16:
        image = cv2.convertScaleAbs(image, alpha=255.0 / max(int(image.max()), 1))
    elif image.dtype != np.uint8:
        raise CalibrationError(f"{name}: pixel type {image.dtype} is not 8 or 16 bit")
    return image


def find_views(
    images: Sequence[tuple[str, np.ndarray]], board: Board
) -> tuple[list[BoardView], list[ViewReport], tuple[int, int]]:
    """Detect the board in each ``(name, image)``; returns the views found, the reports of
    images without a board, and the common image size ``(width, height)``."""
    if not images:
        raise CalibrationError("intrinsics: no images given")
    sizes: dict[tuple[int, int], list[str]] = {}
    for name, image in images:
        sizes.setdefault((image.shape[1], image.shape[0]), []).append(name)
    if len(sizes) > 1:
        listing = "; ".join(
            f"{w}x{h}: {', '.join(names[:3])}{' …' if len(names) > 3 else ''}"
            for (w, h), names in sizes.items()
        )
        raise CalibrationError(
            f"intrinsics: images of different sizes ({listing}); calibrate one camera at one "
            "resolution per run"
        )
    views: list[BoardView] = []
    missing: list[ViewReport] = []
    for name, image in images:
        grey = _as_grey8(image, name)
        if isinstance(board, Chessboard):
            corners = detect_chessboard(grey, board)
            found = None if corners is None else (corners, board.object_points())
        elif isinstance(board, CircleGrid):
            centres = detect_circles(grey, board)
            found = None if centres is None else (centres, board.object_points())
        else:
            found = detect_charuco(grey, board)
        if found is None:
            missing.append(ViewReport(name, 0, float("nan"), False, "no board found"))
        else:
            views.append(BoardView(name, found[0], found[1]))
    return views, missing, next(iter(sizes))


def _fit(views: list[BoardView], size: tuple[int, int], flags: int):
    obj = [v.object_m.astype(np.float32) for v in views]
    img = [v.image_px.astype(np.float32).reshape(-1, 1, 2) for v in views]
    # Only read for the fixed parts: fx/fy = 1 and the principal point at the image centre.
    start = np.array([[1.0, 0.0, (size[0] - 1) / 2], [0.0, 1.0, (size[1] - 1) / 2], [0, 0, 1]])
    return cv2.calibrateCameraExtended(obj, img, size, start, None, flags=flags, criteria=_CRITERIA)


def _flags(fix_k3: bool, fix_principal_point: bool, fix_aspect_ratio: bool):
    chosen = {
        "k3": (fix_k3, cv2.CALIB_FIX_K3),
        "principal_point": (fix_principal_point, cv2.CALIB_FIX_PRINCIPAL_POINT),
        "aspect_ratio": (fix_aspect_ratio, cv2.CALIB_FIX_ASPECT_RATIO),
    }
    flags = 0
    for on, flag in chosen.values():
        flags |= flag if on else 0
    return flags, tuple(name for name, (on, _) in chosen.items() if on)


def _view_residuals(view: BoardView, K, dist, rvec, tvec) -> np.ndarray:
    projected, _ = cv2.projectPoints(view.object_m, rvec, tvec, K, dist)
    return projected.reshape(-1, 2) - view.image_px


def calibrate_views(
    views: list[BoardView],
    size: tuple[int, int],
    board_name: str,
    *,
    reports: Sequence[ViewReport] = (),
    fix_k3: bool = False,
    fix_principal_point: bool = False,
    fix_aspect_ratio: bool = False,
    outlier_factor: float = OUTLIER_FACTOR,
    max_focal_sigma_rel: float = MAX_FOCAL_REL_SIGMA,
) -> IntrinsicsResult:
    """Fit intrinsics to board views of one camera at image ``size`` (width, height).
    ``fix_principal_point``: hold (cx, cy) at the image centre; ``fix_aspect_ratio``: hold
    fx = fy (both for narrow view sets that cannot separate them)."""
    reports = list(reports)
    flags, fixed = _flags(fix_k3, fix_principal_point, fix_aspect_ratio)
    active = list(views)
    while True:
        if len(active) < MIN_VIEWS:
            raise CalibrationError(
                f"intrinsics: only {len(active)} usable view(s) of the {board_name} "
                f"({len(reports)} image(s) without a usable board); capture at least "
                f"{MIN_VIEWS} (10 or more recommended), the whole board sharp, tilted 20-45° "
                "and spread over the image including its corners"
            )
        rms, K, dist, rvecs, tvecs, std_int, _, per_view = _fit(active, size, flags)
        per_view = per_view.reshape(-1)
        median = float(np.median(per_view))
        worst = int(np.argmax(per_view))
        limit = max(outlier_factor * median, OUTLIER_FLOOR_PX)
        if per_view[worst] <= limit or len(active) <= MIN_VIEWS:
            break
        view = active.pop(worst)
        reports.append(
            ViewReport(
                view.name,
                len(view.image_px),
                float(per_view[worst]),
                False,
                f"reprojection RMS {per_view[worst]:.3f} px is over {outlier_factor:g}× the "
                f"median ({median:.3f} px)",
            )
        )
    std = std_int.reshape(-1)
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    sigma = {n: float(s) for n, s in zip(names, std[: len(names)], strict=False)}
    fx = float(K[0, 0])
    tilts = [math.degrees(math.acos(min(abs(cv2.Rodrigues(r)[0][2, 2]), 1.0))) for r in rvecs]
    sigma_f = max(sigma.get("fx", 0.0), sigma.get("fy", 0.0))  # fx is fy's with a fixed ratio
    if sigma_f > max_focal_sigma_rel * fx or max(tilts) < MIN_TILT_DEG:
        raise CalibrationError(
            f"intrinsics: focal length poorly determined (fx = {fx:.1f} ± {sigma_f:.1f} px "
            f"from {len(active)} views, more than {100 * max_focal_sigma_rel:g} %); capture "
            "more views with the board tilted 20-45° in different directions, not only facing "
            "the camera"
        )
    dist5 = np.zeros(5)
    dist5[: min(5, dist.size)] = dist.reshape(-1)[:5]
    intrinsics = Intrinsics(
        fx=fx,
        fy=float(K[1, 1]),
        cx=float(K[0, 2]),
        cy=float(K[1, 2]),
        distortion=dist5,
        width=size[0],
        height=size[1],
    )
    residuals = [
        _view_residuals(v, K, dist, r, t) for v, r, t in zip(active, rvecs, tvecs, strict=True)
    ]
    used = [
        ViewReport(v.name, len(v.image_px), float(e), True)
        for v, e in zip(active, per_view, strict=True)
    ]
    order = {name: i for i, name in enumerate(v.name for v in views)}
    all_reports = sorted([*used, *reports], key=lambda r: (order.get(r.name, len(order)), r.name))
    points = np.concatenate([v.image_px for v in active])
    return IntrinsicsResult(
        intrinsics=intrinsics,
        rms_px=float(rms),
        views=tuple(all_reports),
        sigma=sigma,
        board=board_name,
        points_px=points,
        residuals_px=np.concatenate(residuals),
        coverage=image_coverage(points, size[0], size[1]),
        fixed=fixed,
    )


def calibrate_intrinsics(
    images: Sequence[tuple[str, np.ndarray]],
    board: Board,
    *,
    fix_k3: bool = False,
    fix_principal_point: bool = False,
    fix_aspect_ratio: bool = False,
    outlier_factor: float = OUTLIER_FACTOR,
    max_focal_sigma_rel: float = MAX_FOCAL_REL_SIGMA,
) -> IntrinsicsResult:
    """Intrinsics from ``images`` (``(name, (H, W) grey or BGR image)`` pairs) of ``board``."""
    views, missing, size = find_views(images, board)
    if not views:
        raise CalibrationError(
            f"intrinsics: the {board.name} was not found in any of the {len(images)} images; "
            "check the board size (inner corners for a chessboard, squares for ChArUco, "
            "circles per row and rows for a circle grid) and capture the whole board, sharp "
            "and evenly lit, with a margin around it"
        )
    return calibrate_views(
        views, size, board.name, reports=missing, fix_k3=fix_k3,
        fix_principal_point=fix_principal_point, fix_aspect_ratio=fix_aspect_ratio,
        outlier_factor=outlier_factor, max_focal_sigma_rel=max_focal_sigma_rel,
    )  # fmt: skip
