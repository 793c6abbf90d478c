"""Wand-free extrinsics on a simulated session of the example room: the accuracy targets
(focal length within 0.5 %, camera centres within 5 mm, orientations within 0.05° of the
simulator's truth), the radiometric scale, and sessions that cannot work."""

import numpy as np
import pytest

from space.calibfile import read_calibration
from space.calibration.room import SIM_EMITTER, pose_errors
from space.calibration.sim_sessions import floor_marks, render_wand_session, true_pose, wand_path
from space.calibration.wand import WandCamera, calibrate_wand, observe_cameras
from space.errors import CalibrationError
from space.sim import SimCamera

pytestmark = pytest.mark.slow


def _cameras(room):
    cams = {}
    for cam in room.cameras:
        k = read_calibration(cam.calibration)
        cams[cam.id] = WandCamera.from_info(k.intrinsics, k.radiometric, k.falloff,
                                            k.intrinsics_info)  # fmt: skip
    return cams


def _observe(room, folder):
    calibrations = {c.id: read_calibration(c.calibration) for c in room.cameras}
    return observe_cameras(folder, calibrations)[0]


@pytest.fixture(scope="module")
def wand(room_calibration):
    room = room_calibration
    positions = wand_path(room, 60, np.random.default_rng(71))
    folder = render_wand_session(room, None, positions, marks=floor_marks(room), seed=72)
    observations = _observe(room, folder)
    result = calibrate_wand(observations, _cameras(room), floor_marks(room), emitter=SIM_EMITTER)
    return room, result


def test_poses_meet_the_targets(wand):
    room, result = wand
    for cam in room.cameras:
        fit = result.poses[cam.id]
        centre_m, angle_deg = pose_errors(fit.pose, true_pose(cam))
        assert centre_m < 0.005, cam.id
        assert angle_deg < 0.05, cam.id
        assert fit.rms_px < 0.1
        assert np.all(fit.sigma_centre_m > 0) and fit.sigma_rotation_deg > 0
        assert np.linalg.norm(fit.sigma_centre_m) < 0.02


def test_refined_focal_lengths_meet_the_target(wand):
    _, result = wand
    truth = SimCamera("room").true_intrinsics
    assert result.intrinsics, "nothing to check"
    for k in result.intrinsics.values():
        assert k.fx == pytest.approx(truth.fx, rel=0.005)
        assert k.fy == pytest.approx(truth.fy, rel=0.005)


def test_scale_comes_from_the_ranges_and_agrees_with_the_marks(wand):
    _, result = wand
    assert result.scale == "radiometric"
    assert result.scale_ratio == pytest.approx(1.0, abs=0.005)
    assert result.floor_rms_m < 0.005
    assert all(0 < r < 0.06 for r in result.range_rms_rel.values())


def test_a_camera_that_never_sees_the_ired_is_named(room_calibration):
    room = room_calibration
    seen = [c.id for c in room.cameras[:3]]
    positions = wand_path(room, 12, np.random.default_rng(73))
    folder = render_wand_session(room, None, positions, marks=floor_marks(room), seed=74,
                                 camera_ids=seen)  # fmt: skip
    with pytest.raises(CalibrationError, match=f"{room.cameras[3].id} never saw the IRED"):
        calibrate_wand(_observe(room, folder), _cameras(room), floor_marks(room),
                       emitter=SIM_EMITTER)  # fmt: skip


def test_positions_on_one_line_say_what_to_capture(room_calibration):
    room = room_calibration
    line = np.array([(1.5 + 3.0 * s, 2.5, 1.0) for s in np.linspace(0.0, 1.0, 16)])
    folder = render_wand_session(room, None, line, marks=floor_marks(room), seed=75)
    with pytest.raises(CalibrationError, match="one line"):
        calibrate_wand(_observe(room, folder), _cameras(room), floor_marks(room),
                       emitter=SIM_EMITTER)  # fmt: skip


def test_too_few_floor_marks_say_what_to_capture(room_calibration):
    room = room_calibration
    marks = dict(list(floor_marks(room).items())[:2])
    positions = wand_path(room, 12, np.random.default_rng(76))
    folder = render_wand_session(room, None, positions, marks=marks, seed=77)
    with pytest.raises(CalibrationError, match="floor mark"):
        calibrate_wand(_observe(room, folder), _cameras(room), marks, emitter=SIM_EMITTER)
