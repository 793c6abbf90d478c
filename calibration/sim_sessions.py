"""Simulated calibration sessions: the captures a person would make, rendered by the simulator.

This is the simulator's side of calibration, the only place in ``calibration/`` that knows
the simulated cameras' true lenses and poses. It writes what a real session would leave on
disk (images, frame folders, the positions a person surveys or sets up) and nothing else;
the procedures read only that.

- :func:`render_board_views`: a chessboard held in front of one camera at varied poses, lit
  unevenly by an IR lamp (full frames; the board filtered over each pixel's footprint, then
  blurred by the lens).
- :func:`render_falloff_sweep`: the camera turned on a pan-tilt head about its own centre so
  the spot of a fixed IRED (pointing at it) sweeps the image: constant distance and emitter
  angle, only the off-axis angle changes.
- :func:`render_emitter_sweep`: the IRED turned about itself in front of a fixed camera, on
  its optical axis: only the emitter angle changes.
- :func:`render_survey_session`: an IRED set on surveyed room points, one bracket per point,
  captured by every camera of a room.
- :func:`render_wand_session`: one IRED carried through the room (and set on a few floor
  marks), every camera capturing the same brackets.

Cameras of a ``sim`` source sit at ``Pose.look_at(position_m, look_at_m)``.
"""

from __future__ import annotations

import csv
import functools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from space.calibration.intrinsics import Board, CharucoSpec, Chessboard
from space.calibration.memframes import MemoryFolderWriter
from space.config import CameraConfig, RoomConfig, SimSource
from space.errors import ConfigError
from space.frames import FrameFolder, FrameFolderWriter, read_frame_folder
from space.geometry import Pose
from space.sim import optics
from space.sim.camera import SimCamera
from space.sim.profiles import get_profile
from space.sim.scene import Emitter
from space.sim.sessions import _start_ns

SURVEY_CSV = "survey.csv"
BOARD_EXPOSURE_S = 0.008
WHITE_FILL = 0.65  # white squares reach this fraction of the full well at the board exposure
BLACK_REFLECTANCE = 0.05
WALL_REFLECTANCE = 0.18


# ------------------------------------------------------------------------------ cameras


def sim_source(cam: CameraConfig) -> SimSource:
    if not isinstance(cam.source, SimSource):
        raise ConfigError(
            f"camera {cam.id!r}: source is {type(cam.source).kind!r}; simulated sessions need "
            "a 'sim' source"
        )
    return cam.source


def true_pose(cam: CameraConfig) -> Pose:
    """The simulated camera's true pose in the room (truth: tests and rendering only)."""
    src = sim_source(cam)
    return Pose.look_at(np.asarray(src.position_m), np.asarray(src.look_at_m))


def room_camera(cam: CameraConfig, seed: int) -> SimCamera:
    """The simulated unit of ``cam`` at its true pose, noise stream ``seed``."""
    pose = true_pose(cam)
    return SimCamera(
        sim_source(cam).profile, seed, pose.R_world_from_cam, pose.t_world_from_cam, cam.id
    )


def session_seed(seed: int, camera_index: int, procedure: int) -> int:
    """Seeds of one calibration run: distinct per camera and procedure, far from the rooms'
    source seeds and tests' small seeds."""
    return 1_000_000 + 10_000 * seed + 100 * camera_index + procedure


# ------------------------------------------------------------------------------ boards


@functools.lru_cache(maxsize=4)
def _pixel_rays(profile: str) -> np.ndarray:
    """(H, W, 2) undistorted normalised coordinates of every pixel centre of a profile's lens."""
    k = SimCamera(profile).true_intrinsics
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    out = cv2.undistortPoints(pts, k.K, k.distortion, criteria=criteria)
    rays = out.reshape(k.height, k.width, 2)
    rays.setflags(write=False)
    return rays


@functools.lru_cache(maxsize=4)
def _lens_falloff_map(profile: str) -> np.ndarray:
    """(H, W) float32 relative light collected per pixel (cos θc, pupil growth, stop)."""
    rays = _pixel_rays(profile)
    theta = np.arctan(np.hypot(rays[..., 0], rays[..., 1]))
    table_theta = np.linspace(0.0, float(theta.max()) + 1e-6, 256)
    lens = get_profile(profile).lens
    table = [optics.geometric_falloff(lens, float(a)) for a in table_theta]
    falloff = np.interp(theta, table_theta, table).astype(np.float32)
    falloff.setflags(write=False)
    return falloff


def _triangle(u: np.ndarray) -> np.ndarray:
    """Antiderivative of the ±1 square wave of period 2 (+1 on [0, 1))."""
    w = u - 2.0 * np.floor(0.5 * u)
    return 1.0 - np.abs(w - 1.0)


def _box_square_wave(u: np.ndarray, half: np.ndarray) -> np.ndarray:
    """The square wave averaged over [u − half, u + half] (exact box filter)."""
    return (_triangle(u + half) - _triangle(u - half)) / (2.0 * half)


def _ramp(distance: np.ndarray, half: np.ndarray) -> np.ndarray:
    """0 → 1 across an edge at distance 0 filtered over a footprint of half-width ``half``."""
    return np.clip(distance / (2.0 * half) + 0.5, 0.0, 1.0)


def _footprint(u: np.ndarray) -> np.ndarray:
    """Half-width of one pixel's footprint in ``u`` (board units per pixel)."""
    du_rows, du_cols = np.gradient(u)
    return np.clip(0.5 * (np.abs(du_rows) + np.abs(du_cols)), 1e-4, 0.5)


def board_reflectance(
    cam: SimCamera, board: Chessboard, R_cam_from_board: np.ndarray, t_cam_from_board: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What each pixel sees of the board (squares, a one-square white margin) filtered over
    the pixel's footprint, with a wall behind it.

    Returns ``(reflectance, u, v)``, each (H, W): reflectance (float32) and the board
    coordinates in squares (inner corners at integers, NaN off the board's window)."""
    rays = _pixel_rays(cam.profile.name)
    h, w = rays.shape[:2]
    reflectance = np.full((h, w), WALL_REFLECTANCE, dtype=np.float32)
    u_full = np.full((h, w), np.nan)
    v_full = np.full((h, w), np.nan)
    window = _board_window(cam, board, R_cam_from_board, t_cam_from_board)
    if window is None:
        return reflectance, u_full, v_full
    r0, r1, c0, c1 = window
    X, Y, ahead = _board_coords(rays[r0:r1, c0:c1], R_cam_from_board, t_cam_from_board)
    u, v = X / board.square_m, Y / board.square_m
    hu, hv = _footprint(u), _footprint(v)
    # Squares span [-1, cols] × [-1, rows] in square units; a black square at (-1, -1).
    checker = _box_square_wave(u + 1.0, hu) * _box_square_wave(v + 1.0, hv)
    squares = 1.0 - (1.0 - BLACK_REFLECTANCE) * 0.5 * (1.0 + checker)
    inner = np.minimum(
        _ramp(np.minimum(u + 1.0, board.cols - u), hu),
        _ramp(np.minimum(v + 1.0, board.rows - v), hv),
    )
    face = 1.0 - inner * (1.0 - squares)
    on_board = np.minimum(
        _ramp(np.minimum(u + 2.0, board.cols + 1.0 - u), hu),
        _ramp(np.minimum(v + 2.0, board.rows + 1.0 - v), hv),
    )
    on_board = np.where(ahead, on_board, 0.0)
    reflectance[r0:r1, c0:c1] = on_board * face + (1.0 - on_board) * WALL_REFLECTANCE
    u_full[r0:r1, c0:c1] = u
    v_full[r0:r1, c0:c1] = v
    return reflectance, u_full, v_full


CHARUCO_TEXELS_PER_SQUARE = 160


@functools.lru_cache(maxsize=4)
def _charuco_texture(spec: CharucoSpec) -> np.ndarray:
    """(H, W) float32 reflectance of the printed ChArUco board, slightly pre-filtered."""
    n = CHARUCO_TEXELS_PER_SQUARE
    image = spec.board().generateImage((spec.cols * n, spec.rows * n), marginSize=0)
    texture = BLACK_REFLECTANCE + (1.0 - BLACK_REFLECTANCE) * image.astype(np.float32) / 255.0
    texture = cv2.GaussianBlur(texture, (0, 0), 0.8)
    texture.setflags(write=False)
    return texture


def charuco_reflectance(
    cam: SimCamera, spec: CharucoSpec, R_cam_from_board: np.ndarray, t_cam_from_board: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As :func:`board_reflectance` for a ChArUco board (texture sampled per pixel, with a
    4×4 supersample so fine markers do not alias); ``u, v`` in squares."""
    rays = _pixel_rays(cam.profile.name)
    h, w = rays.shape[:2]
    reflectance = np.full((h, w), WALL_REFLECTANCE, dtype=np.float32)
    u_full = np.full((h, w), np.nan)
    v_full = np.full((h, w), np.nan)
    window = _board_window(cam, spec, R_cam_from_board, t_cam_from_board)
    if window is None:
        return reflectance, u_full, v_full
    r0, r1, c0, c1 = window
    texture = _charuco_texture(spec)
    n = CHARUCO_TEXELS_PER_SQUARE
    sheet = np.pad(texture, n // 2, constant_values=1.0)  # the white margin
    patch = rays[r0:r1, c0:c1]
    acc = np.zeros(patch.shape[:2], dtype=np.float32)
    # Neighbouring rays approximate the sub-pixel ray offsets (the map is smooth).
    dx = np.gradient(patch, axis=1)
    dy = np.gradient(patch, axis=0)
    offsets = (np.arange(4) + 0.5) / 4 - 0.5
    for oy in offsets:
        for ox in offsets:
            sub = patch + ox * dx + oy * dy
            X, Y, ahead = _board_coords(sub, R_cam_from_board, t_cam_from_board)
            map_x = (X / spec.square_m * n + n // 2 - 0.5).astype(np.float32)
            map_y = (Y / spec.square_m * n + n // 2 - 0.5).astype(np.float32)
            sample = cv2.remap(
                sheet, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                borderValue=WALL_REFLECTANCE,
            )  # fmt: skip
            acc += np.where(ahead, sample, WALL_REFLECTANCE)
    reflectance[r0:r1, c0:c1] = acc / offsets.size**2
    X, Y, _ = _board_coords(patch, R_cam_from_board, t_cam_from_board)
    u_full[r0:r1, c0:c1] = X / spec.square_m
    v_full[r0:r1, c0:c1] = Y / spec.square_m
    return reflectance, u_full, v_full


def _sheet(board: Board) -> tuple[float, float, float, float]:
    """The printed sheet ``(x0, x1, y0, y1)`` in squares of the board frame: a chessboard's
    squares span [-1, cols] × [-1, rows] plus a one-square margin, a ChArUco board's
    [0, cols] × [0, rows] plus half a square."""
    if isinstance(board, Chessboard):
        return -2.0, board.cols + 1.0, -2.0, board.rows + 1.0
    return -0.5, board.cols + 0.5, -0.5, board.rows + 0.5


def _board_outline_m(board: Board, steps: int = 8) -> np.ndarray:
    """(M, 3) points along the sheet's edge (board frame, m)."""
    x0, x1, y0, y1 = _sheet(board)
    a, b = np.linspace(x0, x1, steps), np.linspace(y0, y1, steps)
    edge = [(x, y0) for x in a] + [(x, y1) for x in a] + [(x0, y) for y in b] + [(x1, y) for y in b]
    return np.array([(x, y, 0.0) for x, y in edge]) * board.square_m


def _board_coords(rays_xy: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Board-frame (X, Y) m where each pixel's ray meets the board plane, and whether it
    meets it in front of the camera; ``rays_xy`` (h, w, 2) normalised coordinates."""
    x, y = rays_xy[..., 0], rays_xy[..., 1]
    n = R[:, 2]
    denominator = n[0] * x + n[1] * y + n[2]
    scale = float(n @ t) / np.where(np.abs(denominator) < 1e-12, 1e-12, denominator)
    e1, e2 = R[:, 0], R[:, 1]
    X = scale * (e1[0] * x + e1[1] * y + e1[2]) - float(e1 @ t)
    Y = scale * (e2[0] * x + e2[1] * y + e2[2]) - float(e2 @ t)
    return X, Y, scale > 0


def _board_window(cam: SimCamera, board: Board, R: np.ndarray, t: np.ndarray):
    """Pixel window ``(row0, row1, col0, col1)`` holding the board's image, or None."""
    k = cam.true_intrinsics
    points = _board_outline_m(board) @ R.T + t
    if np.any(points[:, 2] <= 0.05):
        return None
    px, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), k.K, k.distortion)
    px = px.reshape(-1, 2)
    c0, r0 = np.floor(px.min(axis=0)).astype(int) - 8
    c1, r1 = np.ceil(px.max(axis=0)).astype(int) + 9
    r0, r1, c0, c1 = max(r0, 0), min(r1, k.height), max(c0, 0), min(c1, k.width)
    return (r0, r1, c0, c1) if r1 > r0 and c1 > c0 else None


def render_board_image(
    cam: SimCamera,
    board: Board,
    R_cam_from_board: np.ndarray,
    t_cam_from_board: np.ndarray,
    *,
    exposure_s: float = BOARD_EXPOSURE_S,
    light_gradient: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """One full-frame capture of the board at a pose (board frame -> camera frame).

    ``light_gradient``: relative change of the lamp's light across the board along its x and
    y (uneven lighting)."""
    shade = board_reflectance if isinstance(board, Chessboard) else charuco_reflectance
    reflectance, u, v = shade(cam, board, R_cam_from_board, t_cam_from_board)
    gx, gy = light_gradient
    x0, x1, y0, y1 = _sheet(board)
    with np.errstate(invalid="ignore"):
        on_sheet = (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)
    light = 1.0 + gx * ((u - x0) / (x1 - x0) - 0.5) + gy * ((v - y0) / (y1 - y0) - 0.5)
    light = np.where(on_sheet, np.clip(light, 0.2, None), 1.0).astype(np.float32)
    peak = np.float32(WHITE_FILL * cam.full_well_e / exposure_s)
    signal = peak * reflectance * light * _lens_falloff_map(cam.profile.name)
    p = cam.profile
    blur = optics.blur_diameter_px(p.lens, p.sensor, float(t_cam_from_board[2]))
    sigma = math.hypot(p.lens.aberration_sigma_px, blur / 4.0)
    signal = cv2.GaussianBlur(signal, (0, 0), sigma)
    return cam.capture_scene(np.clip(signal, 0.0, None), exposure_s).image


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, 0.0, 0.0]))[0] @ (
        cv2.Rodrigues(np.array([0.0, ry, 0.0]))[0] @ cv2.Rodrigues(np.array([0.0, 0.0, rz]))[0]
    )


def board_poses(
    cam: SimCamera, board: Board, views: int, rng: np.random.Generator, *, partial: bool = False
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``views`` board poses (R_cam_from_board, t_cam_from_board) that show the whole sheet
    (or, with ``partial``, its centre), spread over the image (a grid of target cells) at
    0.55–1.3 m, tilted up to ±40°."""
    k = cam.true_intrinsics
    ncols = 4 if views >= 8 else 2
    cells = [(i, j) for j in range(3) for i in range(ncols)]
    rays = _pixel_rays(cam.profile.name)
    x0, x1, y0, y1 = _sheet(board)
    half = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0]) * board.square_m
    outline = np.array([[x0, y0, 0], [x1, y0, 0], [x0, y1, 0], [x1, y1, 0]]) * board.square_m
    gx, gy = np.meshgrid(np.linspace(x0, x1, 7), np.linspace(y0, y1, 7))
    grid = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) * board.square_m
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    attempts = 0
    while len(poses) < views:
        attempts += 1
        if attempts > 400 * views:
            raise ConfigError("board_poses: the board does not fit the image; use a smaller one")
        ci, cj = cells[len(poses) % len(cells)]
        depth = rng.uniform(0.55, 1.3)
        hx = 0.8 * (x1 - x0) / 2 * board.square_m * k.fx / depth
        hy = 0.8 * (y1 - y0) / 2 * board.square_m * k.fy / depth
        if partial:
            hx, hy = 0.3 * hx, 0.3 * hy
        if 2 * hx >= k.width or 2 * hy >= k.height:
            continue
        col = hx + (ci + rng.uniform(0.1, 0.9)) / ncols * (k.width - 2 * hx)
        row = hy + (cj + rng.uniform(0.1, 0.9)) / 3 * (k.height - 2 * hy)
        xn, yn = rays[int(row), int(col)]
        centre = np.array([xn, yn, 1.0]) * depth
        tilt = np.radians(40.0)
        R = _rotation(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-0.5, 0.5))
        t = centre - R @ half
        corners_cam = outline @ R.T + t
        if np.any(corners_cam[:, 2] < 0.2):
            continue
        normal_towards = float(R[:, 2] @ (-t)) / np.linalg.norm(t)
        if abs(normal_towards) < math.cos(math.radians(65)):
            continue
        px, _ = cv2.projectPoints(corners_cam, np.zeros(3), np.zeros(3), k.K, k.distortion)
        px = px.reshape(-1, 2)
        radius = np.hypot(corners_cam[:, 0], corners_cam[:, 1]) / corners_cam[:, 2]
        if not partial and np.any(radius > 0.9 * k.max_radius):
            continue
        margin = 8
        inside = (px > margin) & (px < np.array([k.width, k.height]) - margin)
        if np.all(inside) or (partial and _visible_share(k, grid @ R.T + t) >= 0.5):
            poses.append((R, t))
    return poses


def _visible_share(k, points_cam: np.ndarray) -> float:
    """Share of ``points_cam`` (N, 3) inside the image and the lens's valid field."""
    z = points_cam[:, 2]
    radius = np.hypot(points_cam[:, 0], points_cam[:, 1]) / np.maximum(z, 1e-9)
    ok = (z > 0.2) & (radius < 0.9 * k.max_radius)
    px, _ = cv2.projectPoints(points_cam, np.zeros(3), np.zeros(3), k.K, k.distortion)
    px = px.reshape(-1, 2)
    ok &= (px[:, 0] > 8) & (px[:, 0] < k.width - 8) & (px[:, 1] > 8) & (px[:, 1] < k.height - 8)
    return float(ok.mean())


def render_board_views(
    out_dir: str | Path | None,
    board: Board,
    *,
    profile: str = "room",
    seed: int = 0,
    camera_id: str = "cam0",
    views: int = 12,
    partial: bool = False,
) -> list[tuple[str, np.ndarray]]:
    """``views`` captures of ``board`` (chessboard or ChArUco) held before one camera, as
    ``(name, image)`` pairs; also written as ``board_NNN.png`` into ``out_dir`` unless it is
    None. ``partial``: the board may be partly out of view (for ChArUco)."""
    cam = SimCamera(profile, seed, camera_id=camera_id)
    rng = np.random.default_rng([seed, 0xB0A])
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    images = []
    for index, (R, t) in enumerate(board_poses(cam, board, views, rng, partial=partial)):
        gradient = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5))
        image = render_board_image(cam, board, R, t, light_gradient=gradient)
        name = f"board_{index:03d}.png"
        if out is not None:
            cv2.imwrite(str(out / name), image)
        images.append((name, image))
    return images


def render_charuco_views(out_dir: str | Path | None, board: CharucoSpec, **kwargs):
    """:func:`render_board_views` for a ChArUco board, some views partly out of the image."""
    kwargs.setdefault("partial", True)
    return render_board_views(out_dir, board, **kwargs)


# ------------------------------------------------------------------------------ IRED sessions


def _aim(direction_cam: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """R_world_from_cam of a camera at the origin whose ray ``direction_cam`` (camera frame,
    unit) points along world +X (the bench IRED), with world +Z roughly "up" in the image."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # axis along +X
    d = direction_cam / np.linalg.norm(direction_cam)
    axis = np.cross(d, [0.0, 0.0, 1.0])
    angle = math.acos(float(np.clip(d[2], -1.0, 1.0)))
    if np.linalg.norm(axis) < 1e-12:
        R_turn = np.eye(3)
    else:
        R_turn = cv2.Rodrigues(axis / np.linalg.norm(axis) * angle)[0]  # maps d onto +z
    R_roll = cv2.Rodrigues(np.array([0.0, 0.0, roll]))[0]
    return base @ R_roll @ R_turn


@dataclass(frozen=True)
class SweepSettings:
    """A sweep: IRED ``distance_m`` from the camera at ``current_ma``; one bracket per
    position at ``exposures_s`` (the first is t_r)."""

    distance_m: float = 2.5
    current_ma: float = 2.5
    exposures_s: tuple[float, ...] = (0.001, 0.004, 0.007)


class _Output:
    """Where a session's frames go: a frame folder on disk, or memory when ``out_dir`` is
    None; ``folder()`` gives them back as a :class:`FrameFolder` either way."""

    def __init__(self, out_dir: str | Path | None, name: str, extra: tuple[str, ...] = ()):
        self.path = None if out_dir is None else Path(out_dir)
        self.writer: FrameFolderWriter | MemoryFolderWriter = (
            MemoryFolderWriter(name, extra)
            if self.path is None
            else FrameFolderWriter(self.path, extra)
        )

    def __enter__(self) -> FrameFolderWriter | MemoryFolderWriter:
        return self.writer

    def __exit__(self, *exc) -> None:
        if isinstance(self.writer, FrameFolderWriter):
            self.writer.close()

    def folder(self) -> FrameFolder:
        if isinstance(self.writer, MemoryFolderWriter):
            return self.writer.folder()
        return read_frame_folder(self.path)


def _write_bracket(
    writer: FrameFolderWriter | MemoryFolderWriter,
    cam: SimCamera,
    emitters: Sequence[Emitter],
    exposures_s: Sequence[float],
    bracket: int,
    t_ns: int,
    current_ma: float,
    distance_m: float | None = None,
    camera_id: str | None = None,
    **extra: object,
) -> int:
    for exposure in exposures_s:
        applied = cam.applied_exposure_s(exposure)
        frame = cam.capture(emitters, exposure, t_ns + int(applied * 5e8), full_frame=False)
        writer.add(
            frame.image,
            camera=camera_id or cam.camera_id,
            bracket=bracket,
            timestamp_ns=frame.timestamp_ns,
            exposure_s=frame.exposure_s,
            current_ma=current_ma,
            distance_m=distance_m,
            **extra,
        )
        t_ns += int(cam.frame_time_s(exposure) * 1e9)
    return t_ns


def render_falloff_sweep(
    out_dir: str | Path | None,
    *,
    profile: str = "room",
    seed: int = 0,
    camera_id: str = "cam0",
    grid: tuple[int, int] = (7, 5),
    settings: SweepSettings = SweepSettings(),
) -> FrameFolder:
    """Frame folder (``out_dir``, or memory if None): the camera on a pan-tilt head turned
    so the IRED's spot lands on a grid of ``grid`` (columns, rows) image positions, along the
    diagonals towards the corners and on the centre (three times), one bracket each; the
    IRED stays at ``distance_m`` pointing at the camera (``distance_m`` column)."""
    probe = SimCamera(profile, seed, camera_id=camera_id)
    k = probe.true_intrinsics
    rays = _pixel_rays(profile)
    cols = np.linspace(0.06, 0.94, grid[0]) * (k.width - 1)
    rows = np.linspace(0.06, 0.94, grid[1]) * (k.height - 1)
    targets = [(k.cx, k.cy)] + [(c, r) for r in rows for c in cols]
    # Along the diagonals towards the corners, where the falloff bends fastest.
    for cu, cv in (
        (0.0, 0.0),
        (k.width - 1.0, 0.0),
        (0.0, k.height - 1.0),
        (k.width - 1.0, k.height - 1.0),
    ):
        for f in (0.75, 0.85):
            targets.append((k.cx + f * (cu - k.cx), k.cy + f * (cv - k.cy)))
    targets.insert(len(targets) // 2, (k.cx, k.cy))
    targets.append((k.cx, k.cy))
    emitter = Emitter((settings.distance_m, 0.0, 0.0), (-1.0, 0.0, 0.0), settings.current_ma)
    t_ns = _start_ns(seed, None)
    cam = SimCamera(profile, seed, camera_id=camera_id)
    output = _Output(out_dir, "falloff sweep")
    with output as writer:
        for bracket, (col, row) in enumerate(targets):
            xn, yn = rays[round(row), round(col)]
            cam.R_world_from_cam = _aim(np.array([xn, yn, 1.0]))
            t_ns = _write_bracket(
                writer,
                cam,
                [emitter],
                settings.exposures_s,
                bracket,
                t_ns,
                settings.current_ma,
                settings.distance_m,
            )
            t_ns += int(2e9)  # turning the head
    return output.folder()


def render_emitter_sweep(
    out_dir: str | Path | None,
    *,
    profile: str = "room",
    seed: int = 0,
    camera_id: str = "cam0",
    angles_deg: Sequence[float] = (0, 10, 20, 30, 40, 50, 60, 70, 0),
    settings: SweepSettings = SweepSettings(),
) -> FrameFolder:
    """Frame folder (``out_dir``, or memory if None): the IRED on the camera's optical axis
    at ``distance_m``, turned about itself by ``angles_deg`` (column ``emitter_angle_deg``),
    one bracket per angle."""
    R = _aim(np.array([0.0, 0.0, 1.0]))
    cam = SimCamera(profile, seed, R, np.zeros(3), camera_id)
    t_ns = _start_ns(seed, None)
    output = _Output(out_dir, "emitter sweep", ("emitter_angle_deg",))
    with output as writer:
        for bracket, angle in enumerate(angles_deg):
            a = math.radians(float(angle))
            axis = (-math.cos(a), 0.0, math.sin(a))
            emitter = Emitter((settings.distance_m, 0.0, 0.0), axis, settings.current_ma)
            t_ns = _write_bracket(
                writer,
                cam,
                [emitter],
                settings.exposures_s,
                bracket,
                t_ns,
                settings.current_ma,
                settings.distance_m,
                emitter_angle_deg=float(angle),
            )
            t_ns += int(3e9)
    return output.folder()


def survey_points(room: RoomConfig, *, floor: int = 3, heights_m: Sequence[float] = (0.8, 1.4)):
    """(N, 3) m surveyed positions: a ``floor`` × ``floor`` grid of floor marks over the
    middle of the room and tripod points at ``heights_m`` on a smaller grid."""
    sx, sy, _ = room.size_m
    xs = np.linspace(0.2 * sx, 0.8 * sx, floor)
    ys = np.linspace(0.2 * sy, 0.8 * sy, floor)
    points = [(x, y, 0.0) for y in ys for x in xs]
    for i, h in enumerate(heights_m):
        for x, y in ((0.35, 0.35), (0.65, 0.35), (0.65, 0.65), (0.35, 0.65)):
            dx = 0.05 * (i % 2)
            points.append(((x + dx) * sx, (y - dx) * sy, h))
    return np.array(points, dtype=np.float64)


def write_survey(path: Path, points_m: np.ndarray, names: Sequence[str] | None = None) -> Path:
    """``survey.csv``: ``point, x_m, y_m, z_m`` per surveyed position (room frame)."""
    names = list(names) if names is not None else [f"p{i:02d}" for i in range(len(points_m))]
    with path.open("w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["point", "x_m", "y_m", "z_m"])
        for name, p in zip(names, points_m, strict=True):
            w.writerow([name, *(repr(float(c)) for c in p)])
    return path


def render_survey_session(
    room: RoomConfig,
    out_dir: str | Path | None,
    points_m: np.ndarray,
    *,
    seed: int = 0,
    current_ma: float = 5.0,
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
    full_bracket: bool = False,
) -> tuple[FrameFolder, dict[str, np.ndarray]]:
    """Frame folder (``out_dir``, or memory if None) of every camera of ``room``, and the
    survey ``{point name: (3,) m}``: the IRED (pointing along ``axis``) on each
    surveyed point in turn, one bracket per point (bracket number = point index, column
    ``point``) of each camera's reference and first t_n (centroids need no more), or its
    whole bracket with ``full_bracket``; ``survey.csv`` beside the frames."""
    names = [f"p{i:02d}" for i in range(len(points_m))]
    cams = [room_camera(c, session_seed(seed, i, 3)) for i, c in enumerate(room.cameras)]
    t_ns = _start_ns(seed, None)
    output = _Output(out_dir, "survey", ("point",))
    with output as writer:
        for index, (name, p) in enumerate(zip(names, points_m, strict=True)):
            emitter = Emitter(p, axis, current_ma, drift_seed=seed)
            for cam, cfg in zip(cams, room.cameras, strict=True):
                b = cfg.bracket
                exposures = (b.reference_exposure_s, *b.exposures_s[: None if full_bracket else 1])
                _write_bracket(writer, cam, [emitter], exposures, index, t_ns, current_ma,
                               point=name)  # fmt: skip
            t_ns += int(30e9)
    if output.path is not None:
        write_survey(output.path / SURVEY_CSV, points_m, names)
    survey = {n: np.array(p, dtype=np.float64) for n, p in zip(names, points_m, strict=True)}
    return output.folder(), survey


def wand_path(room: RoomConfig, samples: int, rng: np.random.Generator) -> np.ndarray:
    """(samples, 3) m IRED positions of a person walking the room with the IRED on a pole:
    a loop over the floor at heights between 0.2 and 1.8 m."""
    sx, sy, _ = room.size_m
    s = np.linspace(0.0, 1.0, samples, endpoint=False)
    x = sx * (0.5 + 0.32 * np.sin(2 * np.pi * s) + 0.04 * rng.standard_normal(samples))
    y = sy * (0.5 + 0.30 * np.sin(4 * np.pi * s + 0.6) + 0.04 * rng.standard_normal(samples))
    z = 1.0 + 0.75 * np.sin(6 * np.pi * s + 0.3) + 0.05 * rng.standard_normal(samples)
    return np.stack([x, y, z], axis=1)


def wave_path(
    room: RoomConfig,
    samples: int,
    rng: np.random.Generator,
    margin_m: float = 0.3,
    high_share: float = 0.3,
):
    """(samples, 3) m IRED positions of one wave through the whole room: a person walks once
    round along the walls (``margin_m`` from them) waving the IRED on a pole between 0.15 and
    2.25 m, walks round once more holding it up high (2.2–2.6 m, ``high_share`` of the
    positions), then back and forth across the middle in four lanes, waving it again. The
    walls bring the spot to the image's edges, where the falloff bends; held high along the
    walls, the IRED reaches the image corners beyond 45°, which see only the upper walls
    beside each camera."""
    sx, sy, _ = room.size_m
    m = margin_m
    corners = np.array([[m, m], [sx - m, m], [sx - m, sy - m], [m, sy - m], [m, m]])
    along = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(corners, axis=0), axis=1))]
    high = round(high_share * samples)
    first = (samples - high) * 4 // 7
    s = np.r_[
        np.linspace(0.0, along[-1], first, endpoint=False),
        np.linspace(0.0, along[-1], high, endpoint=False),
    ]
    walls = np.column_stack(
        [np.interp(s, along, corners[:, 0]), np.interp(s, along, corners[:, 1])]
    )
    lanes = 4
    u = np.linspace(0.0, lanes, samples - first - high, endpoint=False)
    lane, f = np.floor(u), u - np.floor(u)
    x = m + (sx - 2 * m) * np.where(lane % 2 == 0, f, 1.0 - f)
    y = m + (sy - 2 * m) * (lane + 0.5) / lanes
    xy = np.vstack([walls, np.column_stack([x, y])]) + 0.05 * rng.standard_normal((samples, 2))
    i = np.arange(samples)
    z = 1.2 + 1.05 * np.sin(2 * np.pi * i / 9.0)
    held = (i >= first) & (i < first + high)
    z[held] = 2.4 + 0.2 * np.sin(2 * np.pi * i[held] / 7.0)
    return np.column_stack([xy, z + 0.03 * rng.standard_normal(samples)])


def current_levels(stops: int, levels_ma: Sequence[float], every: int = 10) -> np.ndarray:
    """(stops,) drive currents switched through ``levels_ma`` every ``every`` stops, as a
    person presses the wand's button now and then."""
    levels = np.asarray(levels_ma, dtype=np.float64)
    return levels[(np.arange(stops) // every) % levels.size]


def floor_marks(room: RoomConfig) -> dict[str, np.ndarray]:
    """Surveyed floor marks for a wand session: four marks near the floor's corners and one
    in the middle, ``{name: (3,) m}``."""
    sx, sy, _ = room.size_m
    xy = ((0.25, 0.25), (0.75, 0.25), (0.75, 0.75), (0.25, 0.75), (0.5, 0.5))
    return {f"floor{i}": np.array([x * sx, y * sy, 0.0]) for i, (x, y) in enumerate(xy)}


def render_wand_session(
    room: RoomConfig,
    out_dir: str | Path | None,
    positions_m: np.ndarray,
    *,
    marks: dict[str, np.ndarray] | None = None,
    seed: int = 0,
    current_ma: float = 5.0,
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
    camera_ids: Sequence[str] | None = None,
    currents_ma: Sequence[float] | None = None,
    stop_s: float = 0.5,
) -> FrameFolder:
    """Frame folder (``out_dir``, or memory if None): the IRED at each of ``positions_m`` in
    turn, then on each floor mark of ``marks`` (column ``point`` names it), one bracket per
    position, captured by every camera (or those of ``camera_ids``) with its configured
    bracket. The carried positions are not written: a wand-free session knows only the
    images and the marks. ``currents_ma``: the drive current at each carried position (the
    marks at ``current_ma``); default ``current_ma`` throughout. ``stop_s``: time from one
    position to the next."""
    output = _Output(out_dir, "wand session", ("point",))
    with output as writer:
        for _ in _wand_stops(room, positions_m, lambda: writer, marks=marks, seed=seed,
                             current_ma=current_ma, axis=axis, camera_ids=camera_ids,
                             currents_ma=currents_ma, stop_s=stop_s):  # fmt: skip
            pass
    return output.folder()


def render_wand_chunks(
    room: RoomConfig, positions_m: np.ndarray, *, chunk: int = 50, **kwargs
) -> Iterator[FrameFolder]:
    """:func:`render_wand_session` in memory, ``chunk`` positions at a time (the same session:
    one noise stream per camera, one clock, brackets numbered through): a long wave's frames
    never all in memory at once. Keyword arguments as :func:`render_wand_session`'s."""
    writers: list[MemoryFolderWriter] = []

    def fresh() -> MemoryFolderWriter:
        writers.append(MemoryFolderWriter("wand session", ("point",)))
        return writers[-1]

    fresh()
    pending = 0
    for _ in _wand_stops(room, positions_m, lambda: writers[-1], **kwargs):
        pending += 1
        if pending == chunk:
            yield writers[-1].folder()
            writers[:] = []
            fresh()
            pending = 0
    if pending:
        yield writers[-1].folder()


def _wand_stops(
    room: RoomConfig,
    positions_m: np.ndarray,
    writer_of,
    *,
    marks: dict[str, np.ndarray] | None = None,
    seed: int = 0,
    current_ma: float = 5.0,
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
    camera_ids: Sequence[str] | None = None,
    currents_ma: Sequence[float] | None = None,
    stop_s: float = 0.5,
) -> Iterator[int]:
    """Render a wand session stop by stop into ``writer_of()`` (asked at every stop),
    yielding each stop's index once it is written."""
    chosen = [c for c in room.cameras if camera_ids is None or c.id in camera_ids]
    cams = [room_camera(c, session_seed(seed, i, 4)) for i, c in enumerate(chosen)]
    t_ns = _start_ns(seed, None)
    stops = [("", p) for p in np.asarray(positions_m, dtype=np.float64)]
    stops += [(name, np.asarray(p, dtype=np.float64)) for name, p in (marks or {}).items()]
    currents = [float(c) for c in currents_ma] if currents_ma is not None else []
    currents += [current_ma] * (len(stops) - len(currents))
    for index, ((name, p), current) in enumerate(zip(stops, currents, strict=True)):
        emitter = Emitter(p, axis, current, drift_seed=seed)
        writer = writer_of()
        for cam, cfg in zip(cams, chosen, strict=True):
            b = cfg.bracket
            exposures = (b.reference_exposure_s, *b.exposures_s)
            _write_bracket(writer, cam, [emitter], exposures, index, t_ns, current, point=name)
        t_ns += int(stop_s * 1e9)
        yield index


def profile_of(cam: CameraConfig) -> str:
    """The simulator profile name of a ``sim`` camera (checked to exist)."""
    name = sim_source(cam).profile
    get_profile(name)
    return name
