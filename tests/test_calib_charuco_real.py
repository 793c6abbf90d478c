"""``space calibrate intrinsics --charuco`` on OpenCV's ChArUco calibration photographs.

``tests/data/opencv-charuco``: the four photographs (640x480, 5x7 squares of 40 mm, markers of
20 mm, DICT_6X6_250) from which OpenCV's tutorial obtained ``tutorial_camera_charuco.yml``
(published beside them: the camera matrix, distortion and an average reprojection error of
0.182 px). The baseline is OpenCV's own ChArUco calibration sample on the same images
(``CharucoDetector.detectBoard``, ``matchImagePoints``, ``calibrateCamera`` with default flags).
Four views leave the focal length uncertain by 3.3 %: the product says so by default, and
calibrates when told that much is acceptable.

Why the published error is lower: the tutorial's sample (opencv_contrib 4.x) first calibrated
from the marker corners, then placed each ChArUco corner where that camera projects it and ran
``cornerSubPix`` from there, which stops at the first step under 0.1 px. A corner so found
stays up to 0.1 px from where its search began, i.e. near the model's own prediction, and the
reprojection error drops without the corners being any better. Reproduced here with OpenCV
5.1 it gives the published figure; refined until the corners stop moving, both ways of starting
give the same corners and the product's error.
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

from space.calibration.intrinsics import CharucoSpec, detect_charuco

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


def _tutorial_pipeline(accuracy_px: float = 0.1) -> dict:
    """The tutorial sample's steps: markers -> marker calibration -> ChArUco corners placed by
    that camera, sub-pixel refined until a step is under ``accuracy_px`` -> calibration."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, dictionary)
    images = [cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) for path in IMAGES]
    markers = cv2.aruco.ArucoDetector(dictionary).detectMarkers
    ids_on_board = list(board.getIds().ravel())
    obj, img = [], []
    for image in images:
        corners, ids, _ = markers(image)
        obj.append(np.concatenate([board.getObjPoints()[ids_on_board.index(i)]
                                   for i in ids.ravel()]).astype(np.float32))  # fmt: skip
        img.append(np.concatenate([c.reshape(-1, 2) for c in corners]).astype(np.float32))
    _, K, dist, *_ = cv2.calibrateCamera(obj, img, (640, 480), None, None)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMinAccuracy = accuracy_px
    params.cornerRefinementMaxIterations = 30 if accuracy_px >= 0.1 else 60
    placed = cv2.aruco.CharucoParameters()
    placed.cameraMatrix, placed.distCoeffs = K, dist
    detector = cv2.aruco.CharucoDetector(board, placed, params)
    obj, img, found = [], [], []
    for image in images:
        corners, ids, _, _ = detector.detectBoard(image)
        o, i = board.matchImagePoints(corners, ids)
        obj.append(o)
        img.append(i)
        found.append(corners.reshape(-1, 2)[np.argsort(ids.ravel())])
    rms, K, *_ = cv2.calibrateCamera(obj, img, (640, 480), None, None)
    return {"rms_px": rms, "fx": K[0, 0], "corners": np.concatenate(found)}


def _product_corners() -> np.ndarray:
    """The product's ChArUco corners, in id order (= board point order), view after view."""
    spec = CharucoSpec(5, 7, 0.04, 0.02, "DICT_6X6_250")
    chessboard = spec.board().getChessboardCorners()
    found = []
    for path in IMAGES:
        image_px, object_m = detect_charuco(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), spec)
        ids = [int(np.argmin(np.linalg.norm(chessboard - o, axis=1))) for o in object_m]
        found.append(image_px[np.argsort(ids)])
    return np.concatenate(found)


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
    assert k["rms_px"] <= sample["rms_px"]
    assert k["rms_px"] == pytest.approx(published["rms_px"], rel=0.05)
    for p in ("fx", "fy", "cx", "cy"):
        assert abs(k[p] - sample[p]) < k["sigma"][p], p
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


def test_the_published_error_comes_from_corners_left_near_the_model_prediction(tmp_path):
    out = tmp_path / "c.toml"
    run = _cli("--images", str(DATA / "img_0*.jpg"), *ARGS, "--out", str(out),
               "--max-focal-sigma-rel", "0.05")  # fmt: skip
    assert run.returncode == 0, run.stderr
    with out.open("rb") as f:
        ours = tomllib.load(f)["intrinsics"]
    published, sample = _published(), _opencv_sample()
    tutorial, converged = _tutorial_pipeline(0.1), _tutorial_pipeline(1e-4)
    homography = _opencv_sample_corners()
    moved = np.linalg.norm(tutorial["corners"] - homography, axis=1)
    print(
        f"\nChArUco: the tutorial's pipeline {tutorial['rms_px']:.4f} px (published "
        f"{published['rms_px']:.4f}), fx {tutorial['fx']:.2f}; refined to 1e-4 px "
        f"{converged['rms_px']:.4f} px, fx {converged['fx']:.2f}; ours {ours['rms_px']:.4f}, "
        f"OpenCV sample {sample['rms_px']:.4f}; corners from the two starts at 0.1 px apart by "
        f"mean {moved.mean():.3f}, max {moved.max():.3f} px"
    )
    assert tutorial["rms_px"] == pytest.approx(published["rms_px"], rel=0.01)
    assert converged["rms_px"] == pytest.approx(ours["rms_px"], rel=0.001)
    assert converged["fx"] == pytest.approx(ours["fx"], rel=0.001)
    assert moved.max() > 0.05
    same = np.linalg.norm(converged["corners"] - _product_corners(), axis=1)
    print(f"  the product's corners and the tutorial's refined to 1e-4 px: max {same.max():.4f} px")
    assert same.max() < 0.005


def _opencv_sample_corners() -> np.ndarray:
    """The corners of OpenCV's default ChArUco detector (local homographies, 0.1 px stop), in
    id order, one view after another."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, dictionary)
    detector = cv2.aruco.CharucoDetector(board)
    found = []
    for path in IMAGES:
        corners, ids, _, _ = detector.detectBoard(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
        found.append(corners.reshape(-1, 2)[np.argsort(ids.ravel())])
    return np.concatenate(found)
