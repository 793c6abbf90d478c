"""``space calibrate intrinsics --charuco`` on OpenCV's ChArUco calibration photographs.

``tests/data/opencv-charuco``: the four photographs (640x480, 5x7 squares of 40 mm, markers of
20 mm, DICT_6X6_250) from which OpenCV's tutorial obtained ``tutorial_camera_charuco.yml``
(published beside them: the camera matrix, distortion and an average reprojection error of
0.182 px). The baseline is OpenCV's own ChArUco calibration sample on the same images
(``CharucoDetector.detectBoard``, ``matchImagePoints``, ``calibrateCamera`` with default flags).
Four views leave the focal length uncertain by 3.5 %: the product says so by default, and
calibrates when told that much is acceptable.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_support import run_space

DATA = Path(__file__).resolve().parent / "data" / "opencv-charuco"
IMAGES = sorted(DATA.glob("img_0*.jpg"))
ARGS = ("--board", "5x7", "--square-m", "0.04", "--charuco", "--marker-m", "0.02",
        "--dictionary", "DICT_6X6_250")  # fmt: skip


def _published() -> dict:
    storage = cv2.FileStorage(str(DATA / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    K = storage.getNode("camera_matrix").mat()
    return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
            "rms_px": storage.getNode("avg_reprojection_error").real()}  # fmt: skip


def _opencv_sample() -> dict:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, dictionary)
    detector = cv2.aruco.CharucoDetector(board)
    obj, img = [], []
    for path in IMAGES:
        corners, ids, _, _ = detector.detectBoard(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
        o, i = board.matchImagePoints(corners, ids)
        obj.append(o)
        img.append(i)
    rms, K, *_ = cv2.calibrateCamera(obj, img, (640, 480), None, None)
    return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "rms_px": rms}


def _cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "space.apps.cli", "calibrate", "intrinsics", *argv],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_four_views_are_flagged_as_too_few_by_default(tmp_path):
    run = run_space(
        "calibrate",
        "intrinsics",
        "--images",
        str(DATA / "img_0*.jpg"),
        *ARGS,
        "--out",
        str(tmp_path / "c.toml"),
    )
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in run.stderr
    match = re.search(r"fx = ([\d.]+) ± ([\d.]+) px from 4 views, more than 1 %", lines[0])
    assert match, lines[0]
    assert 0.02 < float(match[2]) / float(match[1]) < 0.05
    assert not (tmp_path / "c.toml").exists()


def test_against_the_published_calibration_and_opencv_sample(tmp_path):
    out = tmp_path / "c.toml"
    run = _cli("--images", str(DATA / "img_0*.jpg"), *ARGS, "--out", str(out),
               "--max-focal-sigma-rel", "0.05", "--report", str(tmp_path / "report"))  # fmt: skip
    assert run.returncode == 0, run.stderr
    with out.open("rb") as f:
        k = tomllib.load(f)["intrinsics"]
    published, sample = _published(), _opencv_sample()
    print(
        f"\nChArUco, 4 photographs: rms ours {k['rms_px']:.4f} px, OpenCV sample "
        f"{sample['rms_px']:.4f} px, published {published['rms_px']:.4f} px"
    )
    for p in ("fx", "fy", "cx", "cy"):
        print(
            f"  {p}: ours {k[p]:.2f} ± {k['sigma'][p]:.2f}, OpenCV sample {sample[p]:.2f}, "
            f"published {published[p]:.2f} ({100 * (k[p] / published[p] - 1):+.2f} %)"
        )
    print(f"  coverage {100 * k['coverage']:.0f} %; per view {k['view_rms_px']}")
    assert k["views_used"] == 4 and k["views_left_out"] == []
    assert k["rms_px"] <= 1.001 * sample["rms_px"]
    assert k["rms_px"] == pytest.approx(published["rms_px"], rel=0.05)
    for p in ("fx", "fy", "cx", "cy"):
        assert k[p] == pytest.approx(sample[p], rel=0.002), p
        assert abs(k[p] - published[p]) < 2 * k["sigma"][p] + 0.5, p
    assert set(k["view_rms_px"]) == {p.name for p in IMAGES}
    assert 0 < k["coverage"] <= 1
    for name in ("intrinsics_residuals.png", "intrinsics_coverage.png"):
        assert (tmp_path / "report" / name).stat().st_size > 0


def test_fixing_the_aspect_ratio_narrows_the_focal_length(tmp_path):
    out = tmp_path / "c.toml"
    run = run_space(
        "calibrate",
        "intrinsics",
        "--images",
        str(DATA / "img_0*.jpg"),
        *ARGS,
        "--out",
        str(out),
        "--fix-aspect-ratio",
        "--max-focal-sigma-rel",
        "0.05",
    )
    assert run.returncode == 0, run.stderr
    with out.open("rb") as f:
        k = tomllib.load(f)["intrinsics"]
    assert k["fx"] == pytest.approx(k["fy"], rel=1e-9)
    assert k["fixed"] == ["aspect_ratio"]
    assert np.isfinite(k["rms_px"]) and k["rms_px"] < 0.25
