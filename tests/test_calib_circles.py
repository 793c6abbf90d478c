"""Circle-grid intrinsics: symmetric and asymmetric grids, dark on white and bright on a dark
ground at infrared-like contrast, detector settings from the board and the image.

The views here are drawn (``tests/circle_support.py``: OpenCV's perspective warp of a drawn
grid, blur, sensor noise) with known intrinsics, for the infrared-like contrasts no public
photographs show; ``tests/test_calib_circles_real.py`` calibrates on OpenCV's photographs.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib

import cv2
import numpy as np
import pytest
from circle_support import K_TRUE, render_views

from space.calibration.circlegrid import CircleGrid, blob_parameters, detect_circles
from space.calibration.intrinsics import calibrate_intrinsics
from space.errors import CalibrationError

ASYM = CircleGrid(4, 11, 0.02, 0.02, asymmetric=True)
SYM = CircleGrid(7, 6, 0.03, 0.015)


@pytest.mark.parametrize(
    ("grid", "bright", "levels"),
    [(ASYM, False, (20, 230)), (SYM, True, (18, 64)), (ASYM, True, (25, 60))],
    ids=["asymmetric-printed", "symmetric-backlit-dim", "asymmetric-backlit-dim"],
)
def test_calibrates_to_the_true_intrinsics(grid, bright, levels):
    images = render_views(grid, 7, bright=bright, levels=levels, seed=3)
    result = calibrate_intrinsics(images, grid, max_focal_sigma_rel=0.02)
    k = result.intrinsics
    assert len(result.used) >= 6, [v.reason for v in result.left_out]
    assert result.rms_px < 0.2
    assert k.fx == pytest.approx(K_TRUE[0, 0], rel=0.01)
    assert k.fy == pytest.approx(K_TRUE[1, 1], rel=0.01)
    assert k.cx == pytest.approx(K_TRUE[0, 2], abs=6.0)
    assert k.cy == pytest.approx(K_TRUE[1, 2], abs=6.0)
    assert 0 < result.coverage <= 1


def test_detector_settings_follow_the_image_contrast():
    dim = render_views(ASYM, 1, bright=True, levels=(25, 60), seed=1)[0][1]
    printed = render_views(ASYM, 1, bright=False, levels=(20, 230), seed=1)[0][1]
    p_dim, p_printed = blob_parameters(dim, ASYM, True), blob_parameters(printed, ASYM, False)
    assert 20 <= p_dim.minThreshold < p_dim.maxThreshold <= 66
    assert p_printed.maxThreshold - p_printed.minThreshold > 150
    assert p_dim.blobColor == 255 and p_printed.blobColor == 0
    assert 0 < p_dim.minArea < p_dim.maxArea


def test_wrong_polarity_finds_nothing_and_auto_finds_both():
    image = render_views(ASYM, 1, bright=True, levels=(25, 60), seed=2)[0][1]
    dark_only = CircleGrid(4, 11, 0.02, 0.02, asymmetric=True, polarity="dark")
    assert detect_circles(image, dark_only) is None
    centres = detect_circles(image, ASYM)
    assert centres is not None and centres.shape == (44, 2)


def test_views_without_the_board_are_listed_not_dropped():
    images = render_views(ASYM, 6, seed=4)
    images.append(("blank.png", np.full((768, 1024), 200, np.uint8)))
    result = calibrate_intrinsics(images, ASYM, max_focal_sigma_rel=0.02)
    assert [(v.name, v.reason) for v in result.left_out] == [("blank.png", "no board found")]


def test_fixed_principal_point_and_aspect_ratio():
    images = render_views(SYM, 6, seed=5)
    result = calibrate_intrinsics(images, SYM, fix_principal_point=True, fix_aspect_ratio=True,
                                  max_focal_sigma_rel=0.02)  # fmt: skip
    k = result.intrinsics
    assert (k.cx, k.cy) == ((1024 - 1) / 2, (768 - 1) / 2)
    assert k.fx == k.fy
    assert result.fixed == ("principal_point", "aspect_ratio")
    assert result.info()["fixed"] == ["principal_point", "aspect_ratio"]


def test_bad_grids_are_refused():
    with pytest.raises(CalibrationError, match="at least 3x3 circles"):
        CircleGrid(2, 5, 0.02, 0.01)
    with pytest.raises(CalibrationError, match="smaller than the distance"):
        CircleGrid(4, 5, 0.02, 0.03)
    with pytest.raises(CalibrationError, match="polarity"):
        CircleGrid(4, 5, 0.02, 0.01, polarity="grey")


def test_command_with_reports_and_one_line_errors(tmp_path):
    for name, image in render_views(ASYM, 6, bright=True, levels=(25, 60), seed=6):
        cv2.imwrite(str(tmp_path / name), image)
    out = tmp_path / "cam.toml"
    base = [sys.executable, "-m", "space.apps.cli", "calibrate", "intrinsics", "--images",
            str(tmp_path / "view_*.png"), "--circles", "--asymmetric", "--square-m", "0.02",
            "--diameter-m", "0.02", "--polarity", "bright", "--out", str(out)]  # fmt: skip
    run = subprocess.run([*base, "--board", "4x11", "--report", str(tmp_path / "report"),
                          "--max-focal-sigma-rel", "0.02"],
                         capture_output=True, text=True, timeout=180)  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "image coverage" in run.stdout
    with out.open("rb") as f:
        k = tomllib.load(f)["intrinsics"]
    assert k["board"].startswith("asymmetric circle grid 4x11")
    assert len(k["view_rms_px"]) == k["views_used"] == 6
    assert (tmp_path / "report" / "intrinsics_coverage.png").stat().st_size > 0
    out.unlink()
    run = subprocess.run([*base, "--board", "5x9"], capture_output=True, text=True, timeout=180)
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "not found in any of the 6 images" in lines[0], run.stderr
    assert "circles per row and rows" in lines[0]
    assert not out.exists()
