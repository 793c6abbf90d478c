"""Calibration files made from the simulator's truth: for benches only.

This module reads simulator internals (true lens, pose, output curve and falloff), which
the product never does. It exists so that a bench can run the same rendered frames through
the camera steps and the fusion once with calibrated files and once with these, and tell how
much of the error calibration leaves. Nothing outside benches and their tests may use it.

What each section of a truth file holds:

- ``[intrinsics]``: the lens's true pinhole parameters and distortion;
- ``[extrinsics]``: the camera's true pose in the room (its ``sim`` source);
- ``[response]``: the exact inverse of the camera's output curve as the lookup table;
- ``[falloff]``: the simulator's own transmission V(θc), sampled every ``FALLOFF_STEP_DEG``
  from the axis to past the image's corner, as a table (:class:`space.offaxis.Falloff`),
  with its polynomial fit for readers that know only polynomials;
- ``[radiometric]``: the paper's k1, k3, k5, k6 have no true value in a physical simulator
  (the differential model only approximates it). They are fitted with the true response and
  the node's measurement settings on the calibration's own on-axis bench (same distances,
  currents and exposures, its noise) captured ``BENCH_REPEATS`` times over: the best the
  model can take from truth. Not on noise-free captures: without read noise nothing dithers
  the 12-bit ADC and the 8-bit output, so a spot's faint tail rounds away and ΔE_r comes out
  low by up to 40 % at the shortest Δt. Not the calibrated k's either: they were fitted
  through the calibrated response, whose scale is its own.
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from space.calibfile import (
    CameraCalibration,
    MeasureSettings,
    read_calibration,
    write_calibration,
)
from space.calibration.offaxis import fit_falloff, image_max_theta_rad
from space.calibration.radiometric import calibrate_radiometric
from space.calibration.room import BENCH_CURRENTS_MA, BENCH_DISTANCES_M, BENCH_EXPOSURES_S
from space.calibration.sim_sessions import session_seed, sim_source, true_pose
from space.config import CameraConfig, RoomConfig, dump_room, load_room
from space.errors import ConfigError
from space.frames import read_frame_folder
from space.offaxis import Falloff
from space.radiometry import DifferentialModel
from space.sim.camera import SimCamera
from space.sim.scene import Emitter
from space.sim.sessions import render_distance_series

FALLOFF_STEP_DEG = 0.25
FALLOFF_MARGIN_DEG = 0.5  # the table goes this far past the image's largest θc
BENCH_REPEATS = 3
TRUTH_PROCEDURE = 90  # session_seed procedure number of the truth bench
SOURCE = "simulator truth (bench only)"


def true_falloff(
    cam: SimCamera, theta_rad: np.ndarray, current_ma: float = 5.0, distance_m: float = 3.0
) -> np.ndarray:
    """The simulated camera's true transmission V at ``theta_rad`` (N,) for an IRED driven
    at ``current_ma`` facing it from ``distance_m`` (the truth of frames with the IRED off:
    nothing is rendered but the background)."""
    values = []
    for a in np.asarray(theta_rad, dtype=np.float64).reshape(-1):
        position = distance_m * np.array([np.sin(a), 0.0, np.cos(a)])
        emitter = Emitter(position, -position, current_ma, on=False)
        values.append(cam.capture([emitter], 0.002, full_frame=False).truth[0].falloff)
    return np.array(values)


def true_falloff_table(
    cam: SimCamera, current_ma: float = 5.0, step_deg: float = FALLOFF_STEP_DEG
) -> Falloff:
    """The camera's true V(θc) as a table from 0 to past its image's largest θc, with the
    sixth-order polynomial fitted to it."""
    top = image_max_theta_rad(cam.true_intrinsics) + np.radians(FALLOFF_MARGIN_DEG)
    theta = np.radians(np.arange(0.0, np.degrees(top) + step_deg, step_deg))
    value = true_falloff(cam, theta, current_ma)
    value = value / value[0]
    polynomial = fit_falloff(theta, value, model="polynomial").falloff.coefficients
    return Falloff(polynomial, float(theta[-1]), theta, value)


def true_radiometric(
    cam: CameraConfig,
    index: int,
    work_dir: Path,
    *,
    seed: int = 7,
    settings: MeasureSettings | None = None,
    repeats: int = BENCH_REPEATS,
) -> DifferentialModel:
    """k1, k3, k5, k6 of camera ``cam`` (``index`` in its room) fitted with its true response
    on the calibration's on-axis bench, ``repeats`` brackets per distance and current,
    rendered into ``work_dir``."""
    src = sim_source(cam)
    if src.renderer != "main":
        raise ConfigError(
            f"camera {cam.id!r}: truth files are made for the main renderer, not {src.renderer!r}"
        )
    folder = render_distance_series(
        work_dir / f"{cam.id}-bench",
        src.profile,
        session_seed(seed, index, TRUTH_PROCEDURE),
        BENCH_DISTANCES_M,
        BENCH_CURRENTS_MA,
        BENCH_EXPOSURES_S,
        repeats,
        camera_id=cam.id,
    )
    response = SimCamera(src.profile, camera_id=cam.id).true_inverse_response()
    return calibrate_radiometric(read_frame_folder(folder), response, settings).model


def truth_calibration(
    cam: CameraConfig,
    index: int,
    work_dir: Path,
    *,
    current_ma: float = 5.0,
    seed: int = 7,
    settings: MeasureSettings | None = None,
    repeats: int = BENCH_REPEATS,
) -> CameraCalibration:
    """Every section of camera ``cam``'s calibration from the simulator's truth (see the
    module notes); ``current_ma``: the drive current the falloff's spectrum is taken at."""
    settings = settings or MeasureSettings()
    truth = SimCamera(sim_source(cam).profile, camera_id=cam.id)
    falloff = true_falloff_table(truth, current_ma)
    info = {"source": SOURCE}
    return CameraCalibration(
        camera=cam.id,
        response=truth.true_inverse_response(),
        response_info={**info, "method": "true output curve"},
        radiometric=true_radiometric(
            cam, index, work_dir, seed=seed, settings=settings, repeats=repeats
        ),
        radiometric_info={**info, "method": f"on-axis bench x{repeats}, true response"},
        settings=settings,
        falloff=falloff,
        falloff_info={**info, "step_deg": FALLOFF_STEP_DEG},
        intrinsics=truth.true_intrinsics,
        intrinsics_info=info,
        extrinsics=true_pose(cam),
        extrinsics_info=info,
    )


def truth_room(
    room: RoomConfig,
    folder: Path,
    *,
    seed: int = 7,
    repeats: int = BENCH_REPEATS,
    settings: Mapping[str, MeasureSettings] | None = None,
) -> RoomConfig:
    """``room`` copied to ``folder / "room.toml"`` with truth calibration files in
    ``folder / "calibration"``; ``repeats``: of the bench the k's are fitted on;
    ``settings``: camera id -> how E_r is measured (so that truth and calibrated files
    measure alike; default :class:`MeasureSettings`). Files already there with the same
    settings are reused."""
    folder.mkdir(parents=True, exist_ok=True)
    cameras = tuple(
        dataclasses.replace(c, calibration=folder / "calibration" / f"{c.id}.toml")
        for c in room.cameras
    )
    out = load_room(dump_room(dataclasses.replace(room, cameras=cameras), folder / "room.toml"))
    current_ma = float(np.median([r.current_ma for r in room.robots])) if room.robots else 5.0
    with tempfile.TemporaryDirectory(prefix="space-truth-") as tmp:
        for index, cam in enumerate(out.cameras):
            wanted = (settings or {}).get(cam.id, MeasureSettings())
            path = cam.calibration
            if path.is_file() and read_calibration(path).settings == wanted:
                continue
            calib = truth_calibration(
                cam, index, Path(tmp), current_ma=current_ma, seed=seed, settings=wanted,
                repeats=repeats,
            )  # fmt: skip
            write_calibration(path, calib)
    return out
