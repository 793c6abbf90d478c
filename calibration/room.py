"""A whole room calibrated from nothing: every procedure on simulated captures, one complete
calibration file per camera.

Per camera, as a person would do it with each unit:

1. response: an exposure stack of a static IR-lit target -> inverse response;
2. radiometric: the paper's on-axis bench (IRED facing the camera at known distances and
   currents) -> k1, k3, k5, k6;
3. intrinsics: chessboard views -> fx, fy, cx, cy, distortion;
4. falloff: a pan-tilt sweep of one IRED across the image -> V(θc);

then for the room: an IRED set on surveyed points, seen by all cameras -> each camera's pose
(and, with ``extrinsics="wand"``, refined by a wand-free session's bundle adjustment).

The simulator renders the captures into frame folders and image files
(:mod:`space.calibration.sim_sessions`, seeds of their own); the procedures read only those files
and the positions a person knows (board geometry, surveyed points, bench distances).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from space.calibfile import CameraCalibration, MeasureSettings, write_calibration
from space.calibration.extrinsics import PoseFit, calibrate_survey, read_survey
from space.calibration.intrinsics import Chessboard, IntrinsicsResult, calibrate_intrinsics
from space.calibration.observe import observe_folder
from space.calibration.offaxis import FalloffFit, falloff_from_observations
from space.calibration.radiometric import RadiometricCalibration, calibrate_radiometric
from space.calibration.report import (
    camera_residuals_png,
    falloff_png,
    figure2_png,
    reprojection_png,
)
from space.calibration.response import ResponseFit, estimate_from_folder
from space.calibration.sim_sessions import (
    SURVEY_CSV,
    floor_marks,
    profile_of,
    render_board_views,
    render_falloff_sweep,
    render_survey_session,
    render_wand_session,
    session_seed,
    survey_points,
    wand_path,
)
from space.calibration.wand import WandCamera, WandResult, calibrate_wand, observe_cameras
from space.config import CameraConfig, RoomConfig
from space.errors import CalibrationError
from space.frames import read_frame_folder
from space.offaxis import EmitterPattern
from space.sim.sessions import render_distance_series, render_response_stack

BOARD = Chessboard(12, 8, 0.04)
STACK_EXPOSURES_S = tuple(0.25e-3 * 2 ** (k / 2) for k in range(0, 15, 2))
STACK_SAMPLES = 6000
BENCH_DISTANCES_M = (2.5, 3.5, 4.5, 6.0)
BENCH_CURRENTS_MA = (3.0, 5.0, 7.0)
BENCH_EXPOSURES_S = (0.002, 0.004, 0.006, 0.009, 0.011)
# The sweep's spot is small: a smaller ROI than the node's keeps the same share of its light
# everywhere in the image and less background noise (the ratio V(θc) does not depend on it).
SWEEP_ROI_PX = 32

EXTRINSICS_METHODS = ("survey", "wand")
# The simulated IRED's datasheet half-angle (±60°), what a person would read off the datasheet.
SIM_EMITTER = EmitterPattern.from_half_angle(60.0)

Progress = Callable[[str], None]


@dataclass(frozen=True, eq=False)
class CameraResults:
    """What each per-camera procedure produced (for reports)."""

    camera: str
    response: ResponseFit
    radiometric: RadiometricCalibration
    intrinsics: IntrinsicsResult
    falloff: FalloffFit


def _quiet(_: str) -> None:
    return None


def calibrate_camera_sim(
    cam: CameraConfig,
    index: int,
    work_dir: Path,
    *,
    seed: int = 7,
    board: Chessboard = BOARD,
    board_views: int = 14,
    settings: MeasureSettings | None = None,
    keep: bool = True,
    progress: Progress = _quiet,
) -> CameraResults:
    """The per-camera procedures of one simulated camera: response, radiometric bench,
    intrinsics, falloff sweep. Captures are rendered into ``work_dir`` (the board views and
    the sweep only if ``keep``; otherwise they stay in memory)."""
    settings = settings or MeasureSettings()
    profile = profile_of(cam)
    work = work_dir / cam.id
    progress(f"{cam.id}: response stack")
    stack = render_response_stack(
        work / "stack",
        profile,
        session_seed(seed, index, 0),
        STACK_EXPOSURES_S,
        camera_id=cam.id,
    )
    response = estimate_from_folder(stack, max_samples=STACK_SAMPLES)
    progress(f"{cam.id}: radiometric bench")
    bench = render_distance_series(
        work / "bench",
        profile,
        session_seed(seed, index, 1),
        BENCH_DISTANCES_M,
        BENCH_CURRENTS_MA,
        BENCH_EXPOSURES_S,
        camera_id=cam.id,
    )
    radiometric = calibrate_radiometric(read_frame_folder(bench), response.response, settings)
    progress(f"{cam.id}: chessboard views")
    images = render_board_views(
        work / "boards" if keep else None,
        board,
        profile=profile,
        seed=session_seed(seed, index, 2),
        camera_id=cam.id,
        views=board_views,
    )
    intrinsics = calibrate_intrinsics(images, board)
    progress(f"{cam.id}: falloff sweep")
    sweep = render_falloff_sweep(
        work / "falloff" if keep else None,
        profile=profile,
        seed=session_seed(seed, index, 5),
        camera_id=cam.id,
    )
    observations, _ = observe_folder(sweep, response.response, roi_px=SWEEP_ROI_PX)
    falloff = falloff_from_observations(observations, intrinsics.intrinsics)
    return CameraResults(cam.id, response, radiometric, intrinsics, falloff)


def camera_calibration(results: CameraResults, settings: MeasureSettings) -> CameraCalibration:
    """A calibration file's content from the per-camera procedures (no extrinsics yet)."""
    r, rad = results.response, results.radiometric
    return CameraCalibration(
        camera=results.camera,
        response=r.response,
        response_info={
            "method": r.method,
            "residual_rms": r.residual_rms,
            "linearity": r.linearity,
            "samples": r.samples,
        },
        radiometric=rad.model,
        radiometric_info={
            "samples": len(rad.samples.dt_s),
            "distances_m": sorted({float(d) for d in rad.samples.distance_m}),
            "currents_ma": sorted({float(c) for c in rad.samples.current_ma}),
        },
        settings=settings,
        falloff=results.falloff.falloff,
        falloff_info=results.falloff.info(),
        intrinsics=results.intrinsics.intrinsics,
        intrinsics_info=results.intrinsics.info(),
    )


def _out_paths(room: RoomConfig, out_dir: Path | None) -> dict[str, Path]:
    paths = {
        c.id: (c.calibration if out_dir is None else Path(out_dir) / c.calibration.name)
        for c in room.cameras
    }
    if len(set(paths.values())) != len(paths):
        raise CalibrationError(
            f"{room.path}: cameras share a calibration file name; give each its own"
        )
    return paths


# Room cameras see IRED spots 2–3 px across: a 40 px ROI holds their light with a wide margin
# and, with the background annulus beyond 10 px, carries far less background noise than the
# paper's 100 px (example room, 2–6 m, per bracket: distance RMS 0.40 % against 0.54 %, max
# 1.09 % against 1.19 %). Every file records it; the nodes and the check measure with it.
ROOM_SETTINGS = MeasureSettings(roi_px=40)


def calibrate_room_sim(
    room: RoomConfig,
    out_dir: Path | None,
    *,
    seed: int = 7,
    work_dir: Path | None = None,
    board_views: int = 14,
    extrinsics: str = "survey",
    wand_positions: int = 160,
    report_dir: Path | None = None,
    progress: Progress = _quiet,
) -> dict[str, Path]:
    """Calibrate every camera of ``room`` (all ``sim`` sources) from simulated captures and
    write one complete calibration file per camera (response, radiometric, falloff,
    intrinsics, extrinsics).

    ``extrinsics``: ``"survey"`` (an IRED on surveyed points, PnP per camera) or ``"wand"``
    (a wand-free session of ``wand_positions`` IRED positions and the floor marks,
    bundle-adjusted; it also refines the intrinsics).

    Files go to ``out_dir / <name of each camera's calibration file>`` (``out_dir`` None: the
    paths the room config names). Captures are rendered into ``work_dir`` (kept) or kept in
    memory. ``report_dir``: PNG reports of every procedure go there. Returns
    ``{camera id: file written}``. E_r is measured as :data:`ROOM_SETTINGS` say.
    """
    if extrinsics not in EXTRINSICS_METHODS:
        raise CalibrationError(
            f"extrinsics must be one of {', '.join(EXTRINSICS_METHODS)}, got {extrinsics!r}"
        )
    paths = _out_paths(room, out_dir)
    settings = ROOM_SETTINGS
    keep = work_dir is not None
    with tempfile.TemporaryDirectory(prefix="space-calib-") as tmp:
        work = Path(work_dir) if keep else Path(tmp)
        results = {
            cam.id: calibrate_camera_sim(
                cam, i, work, seed=seed, board_views=board_views, settings=settings,
                keep=keep, progress=progress,
            )
            for i, cam in enumerate(room.cameras)
        }  # fmt: skip
        calibs = {c: camera_calibration(r, settings) for c, r in results.items()}
        if extrinsics == "survey":
            progress("room: surveyed points")
            poses = survey_extrinsics(
                room, work if keep else None, results, seed=seed, settings=settings
            )
        else:
            progress("room: wand-free session")
            wand = wand_extrinsics(
                room, work if keep else None, calibs, seed=seed, positions=wand_positions
            )
            poses = wand.poses
            for c, k in wand.intrinsics.items():
                info = {**calibs[c].intrinsics_info, "refined_by": "wand bundle adjustment"}
                calibs[c] = calibs[c].with_(intrinsics=k, intrinsics_info=info)
    written = {}
    for cam in room.cameras:
        fit = poses[cam.id]
        calib = calibs[cam.id].with_(extrinsics=fit.pose, extrinsics_info=fit.info())
        written[cam.id] = write_calibration(paths[cam.id], calib)
    if report_dir is not None:
        write_reports(Path(report_dir), results, poses)
    return written


def write_reports(
    report_dir: Path, results: dict[str, CameraResults], poses: dict[str, PoseFit]
) -> list[Path]:
    """PNG reports: per camera Figure 2 at the bench's second distance, board residuals
    across the image and the falloff fit; the extrinsics' residuals of all cameras."""
    written = []
    for camera, r in results.items():
        k = r.intrinsics.intrinsics
        written += [
            figure2_png(report_dir / f"{camera}_figure2.png", r.radiometric, BENCH_DISTANCES_M[1]),
            reprojection_png(report_dir / f"{camera}_intrinsics.png", r.intrinsics.points_px,
                             r.intrinsics.residuals_px, k.width, k.height,
                             f"{camera} board residuals"),
            falloff_png(report_dir / f"{camera}_falloff.png", r.falloff),
        ]  # fmt: skip
    residuals = {c: f.residuals_px for c, f in poses.items()}
    written.append(camera_residuals_png(report_dir / "extrinsics.png", residuals))
    return written


def wand_extrinsics(
    room: RoomConfig,
    work: Path | None,
    calibs: dict[str, CameraCalibration],
    *,
    seed: int,
    positions: int,
    scale: str = "radiometric",
) -> WandResult:
    """Render a wand-free session (into ``work``, or memory if None) and bundle-adjust it."""
    rng = np.random.default_rng([seed, 0x3A4D])
    marks = floor_marks(room)
    folder = render_wand_session(
        room, None if work is None else work / "wand", wand_path(room, positions, rng),
        marks=marks, seed=seed,
    )  # fmt: skip
    observations, _ = observe_cameras(folder, calibs)
    cameras = {
        c: WandCamera.from_info(
            k.intrinsics, k.require_radiometric(c), k.falloff, k.intrinsics_info
        )
        for c, k in calibs.items()
    }
    return calibrate_wand(observations, cameras, marks, emitter=SIM_EMITTER, scale=scale)


def survey_extrinsics(
    room: RoomConfig,
    work: Path | None,
    results: dict[str, CameraResults],
    *,
    seed: int,
    settings: MeasureSettings,
) -> dict[str, PoseFit]:
    """Render the surveyed-points session (into ``work``, or memory if None) and fit every
    camera's pose to it."""
    out = None if work is None else work / "survey"
    folder, survey = render_survey_session(room, out, survey_points(room), seed=seed)
    if out is not None:
        survey = read_survey(out / SURVEY_CSV)
    responses = {c: r.response.response for c, r in results.items()}
    observations, _ = observe_folder(folder, responses, settings=settings)
    intrinsics = {c: r.intrinsics.intrinsics for c, r in results.items()}
    return calibrate_survey(observations, survey, intrinsics)


def pose_errors(fit_pose, true_pose) -> tuple[float, float]:
    """(camera-centre error m, orientation error deg) between two poses."""
    dc = float(np.linalg.norm(fit_pose.t_world_from_cam - true_pose.t_world_from_cam))
    R = fit_pose.R_world_from_cam.T @ true_pose.R_world_from_cam
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    return dc, angle
