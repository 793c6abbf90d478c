"""Intrinsics from board images: rendered chessboard and ChArUco views of the room camera's
lens, outlier views, bad input, and the command end to end."""

import argparse

import cv2
import numpy as np
import pytest

from space.calibfile import read_calibration
from space.calibration.commands import add_intrinsics_arguments, run_intrinsics
from space.calibration.intrinsics import (
    BoardView,
    CharucoSpec,
    Chessboard,
    calibrate_intrinsics,
    calibrate_views,
)
from space.calibration.sim_sessions import render_board_views, render_charuco_views
from space.errors import CalibrationError
from space.sim import SimCamera

BOARD = Chessboard(9, 6, 0.05)
TRUTH = SimCamera("room").true_intrinsics


@pytest.fixture(scope="module")
def board_images():
    return render_board_views(None, BOARD, seed=41, views=10, camera_id="unit41")


def test_chessboard_views_recover_the_lens(board_images):
    result = calibrate_intrinsics(board_images, BOARD)
    k = result.intrinsics
    assert k.fx == pytest.approx(TRUTH.fx, rel=0.005)
    assert k.fy == pytest.approx(TRUTH.fy, rel=0.005)
    assert abs(k.cx - TRUTH.cx) < 1.5 and abs(k.cy - TRUTH.cy) < 1.5
    assert k.distortion[0] == pytest.approx(TRUTH.distortion[0], abs=0.01)
    assert result.rms_px < 0.1  # sub-pixel corners on a sharp render
    assert len(result.used) == 10 and all(v.rms_px < 0.2 for v in result.used)
    info = result.info()
    assert info["rms_px"] == result.rms_px and info["views_used"] == 10
    assert result.sigma["fx"] > 0 and result.residuals_px.shape == result.points_px.shape


def test_an_outlying_view_is_left_out_with_the_reason(board_images):
    from space.calibration.intrinsics import find_views

    views, _, size = find_views(board_images, BOARD)
    rng = np.random.default_rng(0)
    bad = BoardView("bumped.png", views[3].image_px + rng.normal(0, 1.5, views[3].image_px.shape),
                    views[3].object_m)  # fmt: skip
    result = calibrate_views([*views[:3], bad, *views[4:]], size, BOARD.name)
    left = {v.name: v for v in result.left_out}
    assert "bumped.png" in left and "reprojection RMS" in left["bumped.png"].reason
    assert result.intrinsics.fx == pytest.approx(TRUTH.fx, rel=0.005)


def test_images_without_a_board_are_listed(board_images):
    blank = np.full_like(board_images[0][1], 40)
    result = calibrate_intrinsics([*board_images[:6], ("blank.png", blank)], BOARD)
    (left,) = result.left_out
    assert left.name == "blank.png" and left.reason == "no board found"


def test_images_of_different_sizes_are_refused(board_images):
    small = cv2.resize(board_images[0][1], (640, 512))
    with pytest.raises(CalibrationError, match="different sizes"):
        calibrate_intrinsics([*board_images[:4], ("small.png", small)], BOARD)


def test_a_board_never_found_says_what_to_check(board_images):
    with pytest.raises(CalibrationError, match="not found in any of the 2 images"):
        calibrate_intrinsics(board_images[:2], Chessboard(7, 5, 0.05))


def test_too_few_views_say_what_to_capture(board_images):
    with pytest.raises(CalibrationError, match="capture at least 3"):
        calibrate_intrinsics(board_images[:2], BOARD)


def test_views_all_facing_the_camera_do_not_fix_the_focal_length():
    """Fronto-parallel views at one distance: f and distance trade off; the fit must say so."""
    obj = BOARD.object_points()
    views = []
    for i, (dx, dy) in enumerate(((-0.15, -0.1), (0.1, -0.05), (0.0, 0.1), (0.12, 0.08))):
        tvec = np.array([dx - 0.2, dy - 0.125, 0.9])
        px, _ = cv2.projectPoints(obj, np.zeros(3), tvec, TRUTH.K, TRUTH.distortion)
        views.append(BoardView(f"flat{i}.png", px.reshape(-1, 2), obj))
    with pytest.raises(CalibrationError, match="tilted"):
        calibrate_views(views, (TRUTH.width, TRUTH.height), BOARD.name)


def test_charuco_views_partly_out_of_the_image():
    spec = CharucoSpec(11, 8, 0.04, 0.03)
    images = render_charuco_views(None, spec, seed=42, views=10, camera_id="unit42")
    result = calibrate_intrinsics(images, spec)
    assert result.intrinsics.fx == pytest.approx(TRUTH.fx, rel=0.005)
    full = (spec.cols - 1) * (spec.rows - 1)
    assert any(v.corners < full for v in result.used)  # partial boards were used
    assert result.rms_px < 0.2


def test_command_writes_the_section_and_a_report(tmp_path, board_images):
    folder = tmp_path / "boards"
    folder.mkdir()
    for name, image in board_images[:8]:
        cv2.imwrite(str(folder / name), image)
    out = tmp_path / "cam.toml"
    parser = argparse.ArgumentParser()
    add_intrinsics_arguments(parser)
    args = parser.parse_args([
        "--images", str(folder / "*.png"), "--board", "9x6", "--square-m", "0.05",
        "--out", str(out), "--camera", "cam9", "--report", str(tmp_path / "report"),
    ])  # fmt: skip
    assert run_intrinsics(args) == 0
    calib = read_calibration(out)
    assert calib.camera == "cam9"
    assert calib.intrinsics.fx == pytest.approx(TRUTH.fx, rel=0.005)
    assert calib.intrinsics_info["rms_px"] < 0.1 and calib.intrinsics_info["views_used"] == 8
    report = cv2.imread(str(tmp_path / "report" / "intrinsics_residuals.png"))
    assert report is not None and (report < 250).any()
