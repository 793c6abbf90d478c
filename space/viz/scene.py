"""What is static in a room's recording: its size, its cameras (with where each pose came
from) and its configured robots, built from the room configuration and calibration files.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from space.calibfile import read_calibration
from space.config import RoomConfig, SimSource
from space.errors import CalibrationError
from space.geometry import CameraModel, Intrinsics, Pose

log = logging.getLogger(__name__)

POSE_FROM_CALIBRATION = "calibrated"
POSE_FROM_SIM = "simulator's true pose"


@dataclass(frozen=True)
class SceneCamera:
    """A camera as drawn: its model and where its pose and intrinsics came from
    (``POSE_FROM_CALIBRATION`` or ``POSE_FROM_SIM``)."""

    model: CameraModel
    pose_source: str


@dataclass(frozen=True)
class Scene:
    """What is static in a room's recording: its id, size (m), cameras and configured robots
    (their order fixes their colours)."""

    room: str
    size_m: tuple[float, float, float]
    cameras: tuple[SceneCamera, ...]
    robots: tuple[str, ...]


def _sim_camera(camera_id: str, source: SimSource) -> CameraModel:
    from space.sim import optics
    from space.sim.profiles import get_profile

    profile = get_profile(source.profile)
    K = optics.camera_matrix(profile.lens, profile.sensor)
    intrinsics = Intrinsics(
        fx=K[0, 0],
        fy=K[1, 1],
        cx=K[0, 2],
        cy=K[1, 2],
        distortion=np.asarray(profile.lens.distortion, dtype=np.float64),
        width=profile.sensor.width_px,
        height=profile.sensor.height_px,
    )
    return CameraModel(camera_id, intrinsics, Pose.look_at(source.position_m, source.look_at_m))


def scene_from_room(room: RoomConfig) -> Scene:
    """Cameras from their calibration files (intrinsics and extrinsics) where these exist;
    otherwise, for simulated cameras, the simulated world's true pose and lens (labelled so:
    the viewer may show it, the estimator never uses it). Other cameras without a calibrated
    pose are left out of the 3D view, with a warning."""
    cameras = []
    for cam in room.cameras:
        try:
            calib = read_calibration(cam.calibration)
            model = calib.camera_model(cam.calibration, cam.id)
            cameras.append(SceneCamera(model, POSE_FROM_CALIBRATION))
            continue
        except CalibrationError as exc:
            reason = str(exc)
        if isinstance(cam.source, SimSource):
            cameras.append(SceneCamera(_sim_camera(cam.id, cam.source), POSE_FROM_SIM))
        else:
            log.warning("camera %s is not drawn: %s", cam.id, reason)
    return Scene(room.room, room.size_m, tuple(cameras), room.robot_ids)
