"""A room calibrated in place: per camera the response stack and the board views, then one wand
wave for the radiometry, the falloff, the emitter's pattern and the poses.

:func:`fit_room_in_place` takes a wave's frame folder (a real room's or a simulated one) and
each camera's calibration holding its response and intrinsics, and writes complete calibration
files (``[radiometric]``, ``[falloff]``, refined ``[intrinsics]``, ``[extrinsics]``) and the
emitter file. :func:`calibrate_room_in_place_sim` renders those captures for a simulated room
first (seeds of their own, the simulator only behind the images): no radiometric bench, no
pan-tilt sweep.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from space.calibfile import CameraCalibration, MeasureSettings, write_calibration
from space.calibration.emitter import EmitterFile, write_emitter
from space.calibration.inplace import InPlaceResult, calibrate_in_place
from space.calibration.inplace_report import inplace_png
from space.calibration.intrinsics import calibrate_intrinsics
from space.calibration.observe import SpotObservation
from space.calibration.response import estimate_from_folder
from space.calibration.room import (
    BOARD,
    ROOM_SETTINGS,
    SIM_EMITTER,
    STACK_EXPOSURES_S,
    STACK_SAMPLES,
    Progress,
    _out_paths,
    _quiet,
)
from space.calibration.sim_sessions import (
    current_levels,
    floor_marks,
    profile_of,
    render_board_views,
    render_wand_chunks,
    render_wand_session,
    session_seed,
    wave_path,
)
from space.calibration.wand import WandCamera, observe_cameras
from space.config import RoomConfig
from space.errors import CalibrationError
from space.frames import FrameFolder
from space.offaxis import EmitterPattern
from space.sim.sessions import render_response_stack

WAVE_POSITIONS = 1800  # every bracket of 10 brackets/s: a 3 minute wave
WAVE_S = 180.0  # how long the person waves (walls, walls held high, lanes)
WAVE_LEVELS_MA = (5.0, 3.0)
WAVE_SEED_OFFSET = 900  # the wave's noise differs from every other session of the same seed
EMITTER_FILE = "emitter.toml"


@dataclass(frozen=True)
class InPlaceRun:
    """Files written, the fit, and the wave's size (positions, seconds a person takes)."""

    written: dict[str, Path]
    emitter_path: Path
    result: InPlaceResult
    sightings: int
    reports: tuple[Path, ...] = ()
    fit_cpu_s: float = 0.0  # CPU seconds of the fit (bundle adjustments and radiometry)


def _reference_exposure_s(folder: FrameFolder) -> float:
    return float(min(r.exposure_s for r in folder.records))


def _check_basics(room: RoomConfig, calibs: Mapping[str, CameraCalibration]) -> None:
    for c in room.camera_ids:
        if c not in calibs:
            raise CalibrationError(f"in-place: no calibration for camera {c}")
        calibs[c].require_response(room.camera(c).calibration)
        if calibs[c].intrinsics is None:
            raise CalibrationError(
                f"{room.camera(c).calibration}: no [intrinsics] section; run space calibrate "
                "intrinsics for this camera first"
            )


def fit_room_in_place(
    room: RoomConfig,
    folder: FrameFolder,
    calibs: Mapping[str, CameraCalibration],
    marks: Mapping[str, np.ndarray],
    **kwargs,
) -> InPlaceRun:
    """Fit a wave ``folder`` in place (:func:`fit_observations`, whose keywords it takes):
    its spots measured with each camera's response and measurement settings."""
    _check_basics(room, calibs)
    observations, _ = observe_cameras(folder, calibs)
    t_r = _reference_exposure_s(folder)
    return fit_observations(room, observations, calibs, marks, reference_exposure_s=t_r, **kwargs)


def fit_observations(
    room: RoomConfig,
    observations: Sequence[SpotObservation],
    calibs: Mapping[str, CameraCalibration],
    marks: Mapping[str, np.ndarray],
    *,
    reference_exposure_s: float,
    out_dir: Path | None = None,
    emitter_path: Path | None = None,
    emitter: EmitterPattern = SIM_EMITTER,
    scale: str = "floor",
    known_distance: tuple[str, str, float] | None = None,
    ired_axis: Sequence[float] = (0.0, 0.0, 1.0),
    report_dir: Path | None = None,
    emitter_name: str = "",
) -> InPlaceRun:
    """Fit a wave's observations in place and write each camera's complete file (to
    ``out_dir`` or the config's paths) and the emitter file (``emitter_path``, default beside
    the first file). ``calibs``: every camera's calibration with ``[response]`` and
    ``[intrinsics]`` (its measurement settings are those the slopes were measured with)."""
    _check_basics(room, calibs)
    cameras = {
        c: WandCamera.from_info(k.intrinsics, None, None, k.intrinsics_info)
        for c, k in calibs.items()
    }
    start = time.process_time()
    result = calibrate_in_place(
        observations, cameras, marks, reference_exposure_s=reference_exposure_s,
        emitter=emitter, scale=scale, known_distance=known_distance, ired_axis=ired_axis,
    )  # fmt: skip
    fit_cpu_s = time.process_time() - start
    paths = _out_paths(room, out_dir)
    written = {}
    for cam in room.cameras:
        r = result.cameras[cam.id]
        fit = result.geometry.poses[cam.id]
        base = calibs[cam.id]
        radiometric_info = {**r.radiometric_info(), "emitter_m": result.emitter.m}
        calib = base.with_(
            radiometric=r.fit.model,
            radiometric_info=radiometric_info,
            falloff=r.falloff.falloff,
            falloff_info=r.falloff_info(),
            intrinsics=result.geometry.intrinsics[cam.id],
            intrinsics_info={**base.intrinsics_info, "refined_by": "wand bundle adjustment"},
            extrinsics=fit.pose,
            extrinsics_info=fit.info(),
        )
        written[cam.id] = write_calibration(paths[cam.id], calib)
    epath = emitter_path or next(iter(written.values())).parent / EMITTER_FILE
    write_emitter(epath, EmitterFile(result.emitter, result.half_angle_deg, "calibrated",
                                     emitter_name, result.emitter_info()))  # fmt: skip
    reports: tuple[Path, ...] = ()
    if report_dir is not None:
        reports = (inplace_png(Path(report_dir) / "inplace_residuals.png", result),)
    sightings = int(result.sightings.slope.size)
    return InPlaceRun(written, Path(epath), result, sightings, reports, fit_cpu_s)


def sim_camera_basics(
    room: RoomConfig,
    work: Path,
    *,
    seed: int,
    settings: MeasureSettings = ROOM_SETTINGS,
    board_views: int = 14,
    keep: bool = False,
    progress: Progress = _quiet,
) -> dict[str, CameraCalibration]:
    """Per simulated camera what the wave does not give: the response from an exposure stack
    and the intrinsics from board views (the same sessions as the bench path's)."""
    calibs = {}
    for index, cam in enumerate(room.cameras):
        profile = profile_of(cam)
        progress(f"{cam.id}: response stack")
        stack = render_response_stack(work / cam.id / "stack", profile,
                                      session_seed(seed, index, 0), STACK_EXPOSURES_S,
                                      camera_id=cam.id)  # fmt: skip
        response = estimate_from_folder(stack, max_samples=STACK_SAMPLES)
        progress(f"{cam.id}: chessboard views")
        images = render_board_views(work / cam.id / "boards" if keep else None, BOARD,
                                    profile=profile, seed=session_seed(seed, index, 2),
                                    camera_id=cam.id, views=board_views)  # fmt: skip
        intrinsics = calibrate_intrinsics(images, BOARD)
        calibs[cam.id] = CameraCalibration(
            camera=cam.id,
            response=response.response,
            response_info={"method": response.method, "residual_rms": response.residual_rms,
                           "linearity": response.linearity, "samples": response.samples},
            settings=settings,
            intrinsics=intrinsics.intrinsics,
            intrinsics_info=intrinsics.info(),
        )  # fmt: skip
    return calibs


def render_wave(
    room: RoomConfig,
    out_dir: Path | None,
    *,
    seed: int,
    positions: int = WAVE_POSITIONS,
    levels_ma: Sequence[float] = WAVE_LEVELS_MA,
    stop_s: float | None = None,
) -> FrameFolder:
    """A simulated wave: :func:`~space.calibration.sim_sessions.wave_path`, one position per
    ``stop_s`` (default: the positions spread over :data:`WAVE_S`), the current switched
    through ``levels_ma`` every 5 s, then the floor marks."""
    return render_wand_session(room, out_dir, **_wave_arguments(room, seed, positions, levels_ma,
                                                                stop_s))  # fmt: skip


def _wave_arguments(room, seed, positions, levels_ma, stop_s) -> dict:
    stop_s = WAVE_S / positions if stop_s is None else stop_s
    rng = np.random.default_rng([seed, 0xA7E])
    return {
        "positions_m": wave_path(room, positions, rng),
        "marks": floor_marks(room),
        "seed": seed + WAVE_SEED_OFFSET,
        "stop_s": stop_s,
        "currents_ma": current_levels(positions, levels_ma, every=max(round(5.0 / stop_s), 1)),
    }


def calibrate_room_in_place_sim(
    room: RoomConfig,
    out_dir: Path | None,
    *,
    seed: int = 7,
    work_dir: Path | None = None,
    positions: int = WAVE_POSITIONS,
    levels_ma: Sequence[float] = WAVE_LEVELS_MA,
    report_dir: Path | None = None,
    basics: Mapping[str, CameraCalibration] | None = None,
    progress: Progress = _quiet,
) -> InPlaceRun:
    """Calibrate every ``sim`` camera of ``room`` in place: response stacks and board views
    per camera (or ``basics``, calibrations holding them), then one rendered wave. Files as
    :func:`fit_room_in_place` writes them."""
    keep = work_dir is not None
    with tempfile.TemporaryDirectory(prefix="space-inplace-") as tmp:
        work = Path(work_dir) if keep else Path(tmp)
        calibs = (
            dict(basics)
            if basics is not None
            else sim_camera_basics(room, work, seed=seed, keep=keep, progress=progress)
        )
        progress(f"room: a wave of {positions} positions")
        if keep:
            folder = render_wave(room, work / "wave", seed=seed, positions=positions,
                                 levels_ma=levels_ma)  # fmt: skip
            progress("room: fitting in place")
            return fit_room_in_place(room, folder, calibs, floor_marks(room), out_dir=out_dir,
                                     report_dir=report_dir)  # fmt: skip
        observations, reference_s = observe_wave_sim(
            room, calibs, seed=seed, positions=positions, levels_ma=levels_ma
        )
        progress("room: fitting in place")
        return fit_observations(room, observations, calibs, floor_marks(room),
                                reference_exposure_s=reference_s, out_dir=out_dir,
                                report_dir=report_dir)  # fmt: skip


def observe_wave_sim(
    room: RoomConfig,
    calibs: Mapping[str, CameraCalibration],
    *,
    seed: int,
    positions: int = WAVE_POSITIONS,
    levels_ma: Sequence[float] = WAVE_LEVELS_MA,
    stop_s: float | None = None,
) -> tuple[list[SpotObservation], float]:
    """The spots of a simulated wave (as :func:`render_wave` renders it), rendered and
    measured a chunk at a time so its frames are never all in memory; and t_r."""
    _check_basics(room, calibs)
    observations: list[SpotObservation] = []
    reference_s = math.inf
    for folder in render_wand_chunks(room, **_wave_arguments(room, seed, positions, levels_ma,
                                                             stop_s)):  # fmt: skip
        observations += observe_cameras(folder, calibs)[0]
        reference_s = min(reference_s, _reference_exposure_s(folder))
    return observations, reference_s
