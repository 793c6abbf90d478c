"""Surveyed-point extrinsics: PnP with refinement and uncertainty on exact and noisy
projections, degenerate surveys, and the survey file."""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from space.calibration.extrinsics import pose_from_points, read_survey
from space.calibration.room import pose_errors
from space.errors import CalibrationError
from space.geometry import CameraModel, Pose
from space.sim import SimCamera

K = SimCamera("room").true_intrinsics
GRID = np.array([(x, y, z) for x in (1.5, 3.0, 4.5) for y in (1.0, 2.5, 4.0) for z in (0.0, 1.0)])


def _camera(position, target=(3.0, 2.5, 0.0)) -> CameraModel:
    position, target = np.asarray(position), np.asarray(target)
    # a camera looking (nearly) straight down has its image "up" along the room's y
    steep = np.hypot(*(target - position)[:2]) < 1e-3 * abs(target[2] - position[2])
    up = (0.0, 1.0, 0.0) if steep else (0.0, 0.0, 1.0)
    return CameraModel("c", K, Pose.look_at(position, target, up))


@settings(max_examples=15, deadline=None)
@given(
    x=st.floats(0.1, 5.9), y=st.floats(0.1, 4.9), z=st.floats(2.2, 2.9),
    tx=st.floats(2.0, 4.0), ty=st.floats(1.5, 3.5),
)  # fmt: skip
@example(x=2.0, y=2.0, z=2.5, tx=2.0, ty=2.0)  # straight down, as a ceiling camera
def test_exact_projections_give_back_the_pose(x, y, z, tx, ty):
    cam = _camera((x, y, z), (tx, ty, 0.0))
    pixels, visible = cam.project(GRID)
    if visible.sum() < 8:
        return
    fit = pose_from_points(K, GRID[visible], pixels[visible])
    centre, angle = pose_errors(fit.pose, cam.pose)
    assert centre < 1e-5 and angle < 1e-4
    assert fit.rms_px < 1e-4


def test_noisy_centroids_give_a_pose_within_its_uncertainty():
    cam = _camera((0.2, 0.2, 2.8))
    pixels, visible = cam.project(GRID)
    rng = np.random.default_rng(3)
    noisy = pixels[visible] + rng.normal(0.0, 0.05, pixels[visible].shape)
    fit = pose_from_points(K, GRID[visible], noisy)
    centre, angle = pose_errors(fit.pose, cam.pose)
    assert 0.02 < fit.rms_px < 0.1
    assert centre < 5 * np.linalg.norm(fit.sigma_centre_m) + 1e-4
    assert angle < 5 * fit.sigma_rotation_deg + 1e-3
    assert centre < 0.005 and angle < 0.05


def test_points_on_one_line_say_what_to_survey():
    line = np.array([(1.0 + 0.5 * i, 2.5, 0.0) for i in range(8)])
    pixels, _ = _camera((0.2, 0.2, 2.8)).project(line)
    with pytest.raises(CalibrationError, match="one line"):
        pose_from_points(K, line, pixels)


def test_too_few_points_say_how_many():
    pixels, _ = _camera((0.2, 0.2, 2.8)).project(GRID[:4])
    with pytest.raises(CalibrationError, match="at least 6"):
        pose_from_points(K, GRID[:4], pixels)


def test_survey_file_is_read_and_checked(tmp_path):
    good = tmp_path / "survey.csv"
    good.write_text("point,x_m,y_m,z_m\np0,1,2,0\np1,3.5,2,0.8\n")
    survey = read_survey(good)
    assert survey["p1"] == pytest.approx([3.5, 2.0, 0.8])
    twice = tmp_path / "twice.csv"
    twice.write_text("point,x_m,y_m,z_m\np0,1,2,0\np0,3,2,0\n")
    with pytest.raises(CalibrationError, match="line 3: point 'p0' is listed twice"):
        read_survey(twice)
    missing = tmp_path / "missing.csv"
    missing.write_text("point,x_m,y_m\np0,1,2\n")
    with pytest.raises(CalibrationError, match="z_m"):
        read_survey(missing)
