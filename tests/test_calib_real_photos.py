"""``space calibrate intrinsics`` on real photographs, against OpenCV's own calibration sample.

The photographs are OpenCV's ``samples/data/left*.jpg`` (13 views of a 9x6-inner-corner
chessboard with 25 mm squares, 640x480; see ``tests/data/opencv-left/README.md``). The
baseline is what a person gets from ``samples/cpp/calibration.cpp``: ``findChessboardCorners``
with adaptive threshold and image normalisation, ``cornerSubPix`` with an 11x11 half-window and
(EPS+COUNT, 30, 0.1), then ``calibrateCamera`` with default flags. Our command must find every
board, fit as well or better, and agree with the baseline's focal length and principal point.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

DATA = Path(__file__).resolve().parent / "data" / "opencv-left"
IMAGES = sorted(DATA.glob("left*.jpg"))
BOARD = (9, 6)
SQUARE_M = 0.025
SIZE = (640, 480)
PARAM_REL_TOL = 0.02  # fx, fy, cx, cy agree with OpenCV's sample within 2 %
_VIEW_LINE = re.compile(r"^  (left\d\d\.jpg): (\d+) corners, (?:([\d.]+) px|left out: (.+))$")


def _cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "space.apps.cli", "calibrate", "intrinsics", *argv],
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture(scope="module")
def opencv_sample() -> dict:
    """OpenCV's calibration sample procedure on the same photographs."""
    cols, rows = BOARD
    board_m = np.zeros((cols * rows, 3), np.float32)
    board_m[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * SQUARE_M
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)
    names, object_m, image_px, missing = [], [], [], []
    for path in IMAGES:
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        assert grey.shape[::-1] == SIZE, path.name
        found, corners = cv2.findChessboardCorners(grey, BOARD, flags=flags)
        if not found:
            missing.append(path.name)
            continue
        corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), criteria)
        names.append(path.name)
        object_m.append(board_m)
        image_px.append(corners)
    rms, K, dist, *_, per_view = cv2.calibrateCameraExtended(object_m, image_px, SIZE, None, None)
    return {
        "rms_px": float(rms),
        "K": K,
        "distortion": dist.reshape(-1),
        "per_view_px": dict(zip(names, per_view.reshape(-1).tolist(), strict=True)),
        "missing": missing,
    }


@pytest.fixture(scope="module")
def ours(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Our command on the photographs: its TOML and the per-image lines it printed."""
    out = tmp_path_factory.mktemp("real-photos") / "cam.toml"
    run = _cli("--images", str(DATA / "left*.jpg"), "--board", "9x6", "--square-m",
               str(SQUARE_M), "--out", str(out))  # fmt: skip
    assert run.returncode == 0, run.stderr
    views = {}
    for line in run.stdout.splitlines():
        match = _VIEW_LINE.match(line)
        if match:
            name, corners, rms, reason = match.groups()
            views[name] = (int(corners), float(rms) if rms else math.nan, reason)
    with out.open("rb") as f:
        toml = tomllib.load(f)
    return {"stdout": run.stdout, "toml": toml, "views": views}


def test_there_are_thirteen_photographs():
    assert [p.name for p in IMAGES] == [f"left{i:02d}.jpg" for i in range(1, 15) if i != 10]


@pytest.mark.slow
def test_every_board_is_found_and_reported(ours, opencv_sample):
    assert opencv_sample["missing"] == []
    assert sorted(ours["views"]) == [p.name for p in IMAGES]
    assert ours["views"], "nothing to check"
    for name, (corners, rms_px, reason) in ours["views"].items():
        assert corners == BOARD[0] * BOARD[1], f"{name}: board not found"
        assert reason or 0 < rms_px < 0.5, f"{name}: {rms_px} px"
    left_out = [f"{n}: {r}" for n, (_, _, r) in ours["views"].items() if r]
    assert left_out == ours["toml"]["intrinsics"]["views_left_out"]
    assert len(left_out) <= 1, left_out
    used = [rms for _, rms, reason in ours["views"].values() if not reason]
    assert ours["toml"]["intrinsics"]["views_used"] == len(used)
    # Every view has all 54 corners, so the overall RMS is the root mean square of the views'.
    overall = math.sqrt(np.mean(np.square(used)))
    assert overall == pytest.approx(ours["toml"]["intrinsics"]["rms_px"], abs=2e-3)


@pytest.mark.slow
def test_fit_as_good_as_opencv_sample_and_agrees_with_it(ours, opencv_sample):
    k = ours["toml"]["intrinsics"]
    K = opencv_sample["K"]
    theirs = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    print(f"\nRMS px: ours {k['rms_px']:.4f}, OpenCV sample {opencv_sample['rms_px']:.4f}")
    for p, v in theirs.items():
        print(f"{p}: ours {k[p]:.2f}, OpenCV sample {v:.2f} ({100 * (k[p] / v - 1):+.2f} %)")
    print("per image px (ours / OpenCV sample):")
    for name, (_, rms_px, reason) in ours["views"].items():
        print(f"  {name}: {rms_px:.3f} / {opencv_sample['per_view_px'][name]:.3f} {reason or ''}")
    assert k["rms_px"] <= 1.05 * opencv_sample["rms_px"]
    assert theirs, "nothing to check"
    for p, v in theirs.items():
        assert k[p] == pytest.approx(v, rel=PARAM_REL_TOL), p
    assert len(k["distortion"]) == 5
    assert np.all(np.isfinite(k["distortion"]))
    assert (k["width"], k["height"]) == SIZE
    # A wide-angle lens with barrel distortion: k1 clearly negative, as OpenCV finds too.
    assert k["distortion"][0] < -0.1 and opencv_sample["distortion"][0] < -0.1


@pytest.mark.slow
def test_wrong_board_size_is_one_clear_line(tmp_path):
    """10x7 inner corners cannot be found on a 9x6 board (no sub-board either)."""
    for path in IMAGES[:3]:
        shutil.copy(path, tmp_path / path.name)
    out = tmp_path / "cam.toml"
    run = _cli("--images", str(tmp_path / "left*.jpg"), "--board", "10x7", "--square-m",
               str(SQUARE_M), "--out", str(out))  # fmt: skip
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1, run.stderr
    assert "Traceback" not in run.stderr
    assert "10x7" in lines[0] and "not found in any of the 3 images" in lines[0]
    assert "check the board size" in lines[0] and "inner corners" in lines[0]
    assert not out.exists()
