"""The whole example room calibrated from simulated captures: every file complete, every
figure close to the simulator's truth (which only this test reads)."""

import math

import numpy as np
import pytest

from space.calibfile import read_calibration
from space.calibration.room import pose_errors
from space.calibration.sim_sessions import true_pose
from space.sim import Emitter, SimCamera

pytestmark = pytest.mark.slow


def _calibrations(room):
    return {cam.id: read_calibration(cam.calibration) for cam in room.cameras}


def test_every_camera_has_a_complete_file(room_calibration):
    for cam_id, calib in _calibrations(room_calibration).items():
        assert calib.camera == cam_id
        assert calib.response is not None and calib.response.bits == 8
        assert calib.radiometric is not None and calib.radiometric.k[0] > 0
        assert calib.falloff is not None and calib.falloff.coefficients.size == 6
        assert calib.intrinsics is not None and calib.extrinsics is not None
        assert calib.intrinsics_info["rms_px"] < 0.2
        assert calib.extrinsics_info["rms_px"] < 0.3


def test_intrinsics_close_to_the_lens(room_calibration):
    truth = SimCamera("room").true_intrinsics
    for calib in _calibrations(room_calibration).values():
        k = calib.intrinsics
        assert k.fx == pytest.approx(truth.fx, rel=0.005)
        assert k.fy == pytest.approx(truth.fy, rel=0.005)
        assert abs(k.cx - truth.cx) < 0.5 and abs(k.cy - truth.cy) < 0.5
        # The distortion as it acts on the image, where the room's IREDs appear (θc ≤ 40°):
        # the true lens's rays land within 1 px of where the calibration puts them.
        grid = np.stack(np.meshgrid(np.linspace(0, 1279, 17), np.linspace(0, 1023, 13)), -1)
        rays = truth.normalise(grid.reshape(-1, 2))
        rays = rays[np.hypot(rays[:, 0], rays[:, 1]) <= math.tan(math.radians(40))]
        error_px = np.abs(k.project_normalised(rays) - truth.project_normalised(rays))
        assert error_px.max() < 1.0


def test_survey_poses_close_to_truth(room_calibration):
    for cam in room_calibration.cameras:
        calib = read_calibration(cam.calibration)
        centre_m, angle_deg = pose_errors(calib.extrinsics, true_pose(cam))
        assert centre_m < 0.003, cam.id
        assert angle_deg < 0.03, cam.id


def test_falloff_matches_the_simulated_lens(room_calibration):
    sim = SimCamera("room", 5)
    for calib in _calibrations(room_calibration).values():
        for theta_deg in (10.0, 20.0, 30.0, 40.0, 45.0):
            a = math.radians(theta_deg)
            emitter = Emitter(
                (3 * math.sin(a), 0.0, 3 * math.cos(a)), (-math.sin(a), 0, -math.cos(a))
            )
            true_v = sim.capture([emitter], 0.002, full_frame=False).truth[0].falloff
            assert float(calib.falloff(a)) == pytest.approx(true_v, rel=0.03), theta_deg
