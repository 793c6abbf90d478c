"""Circle-grid intrinsics on OpenCV's own circle-grid photographs (``tests/data/opencv-circles``).

- ``circles{6,8,9,10,11}.png``: five views of a symmetric 7 × 7 grid of dark circles taken
  by one wide-angle camera (640 × 480). No calibration was published with them; the baseline
  is OpenCV's sample pipeline on the same images (``findCirclesGrid`` with its default blob
  detector, then ``calibrateCamera`` with default flags), as ``samples/python/calibrate.py``
  does. The product calibrates through ``space calibrate intrinsics --circles``.
- ``acircles1..9.png``: nine views by one webcam of asymmetric grids of 7 × 13, 5 × 5 and
  3 × 9 circles, with the centres OpenCV's detector test takes as its reference
  (``acircles_corners*.dat``). A calibration takes one board at a time, so the nine views are
  fitted together through the library (a view's own pose absorbs each print's scale: the
  focal length in pixels does not depend on it).

The sheets' sizes were not published: the spacing is one unit and the diameter the share of it
measured in the images, which the blob detector needs (focal lengths in pixels, the principal
point, distortion and reprojection errors do not depend on the unit).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_support import run_space

from space.calibration.circlegrid import CircleGrid, detect_circles
from space.calibration.intrinsics import BoardView, calibrate_views

DATA = Path(__file__).resolve().parent / "data" / "opencv-circles"
SIZE = (640, 480)
SYMMETRIC = [DATA / f"circles{i}.png" for i in (6, 8, 9, 10, 11)]
SYM_GRID = CircleGrid(7, 7, 0.02, 0.01, polarity="dark")


def _reference_centres(i: int) -> tuple[np.ndarray, tuple[int, int]]:
    storage = cv2.FileStorage(str(DATA / f"acircles_corners{i}.dat"), cv2.FILE_STORAGE_READ)
    corners = storage.getNode("corners").mat()
    return corners.reshape(-1, 2).astype(np.float64), (corners.shape[1], corners.shape[0])


def _opencv_sample(paths, size, flags, object_points):
    found = []
    for path in paths:
        ok, centres = cv2.findCirclesGrid(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), size,
                                          flags=flags)  # fmt: skip
        if ok:
            found.append(centres)
    rms, K, *_ = cv2.calibrateCamera([object_points] * len(found), found, SIZE, None, None)
    return {"views": len(found), "rms_px": rms, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2],
            "cy": K[1, 2]}  # fmt: skip


def test_symmetric_grid_photographs_against_opencv_sample(tmp_path):
    out = tmp_path / "cam.toml"
    args = ("--circles", "--board", "7x7", "--square-m", "0.02", "--diameter-m", "0.01",
            "--polarity", "dark", "--out", str(out), "--report", str(tmp_path / "r"))  # fmt: skip
    run = run_space("calibrate", "intrinsics", "--images", str(DATA / "circles*.png"), *args)
    assert run.returncode == 0, run.stderr
    with out.open("rb") as f:
        k = tomllib.load(f)["intrinsics"]
    obj = SYM_GRID.object_points().astype(np.float32)
    sample = _opencv_sample(SYMMETRIC, (7, 7), cv2.CALIB_CB_SYMMETRIC_GRID, obj)
    print(f"\nsymmetric 7x7, {k['views_used']} photographs: rms ours {k['rms_px']:.4f} px, "
          f"OpenCV sample {sample['rms_px']:.4f} px ({sample['views']} views)")  # fmt: skip
    for p in ("fx", "fy", "cx", "cy"):
        print(f"  {p}: ours {k[p]:.2f} ± {k['sigma'][p]:.2f}, OpenCV sample {sample[p]:.2f}")
    assert k["views_used"] == sample["views"] == 5 and k["views_left_out"] == []
    assert k["rms_px"] <= sample["rms_px"]
    for p in ("fx", "fy"):
        assert k[p] == pytest.approx(sample[p], rel=0.002), p
    for p in ("cx", "cy"):
        assert k[p] == pytest.approx(sample[p], abs=k["sigma"][p]), p
    assert (tmp_path / "r" / "intrinsics_coverage.png").stat().st_size > 0


def test_symmetric_centres_agree_with_opencv_detector():
    for path in SYMMETRIC:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        ours = detect_circles(image, SYM_GRID)
        found, theirs = cv2.findCirclesGrid(image, (7, 7), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
        assert ours is not None and found, path.name
        assert np.abs(ours - theirs.reshape(-1, 2)).max() < 0.2, path.name


def test_asymmetric_photographs_against_reference_centres_and_opencv_sample():
    views, errors = [], []
    sample_points, sample_centres = [], []
    for i in range(1, 10):
        reference, size = _reference_centres(i)
        grid = CircleGrid(*size, 1.0, 0.7, asymmetric=True, polarity="dark")
        image = cv2.imread(str(DATA / f"acircles{i}.png"), cv2.IMREAD_GRAYSCALE)
        centres = detect_circles(image, grid)
        assert centres is not None, f"acircles{i}.png"
        errors.append(np.linalg.norm(centres - reference, axis=1))
        views.append(BoardView(f"acircles{i}.png", centres, grid.object_points()))
        found, theirs = cv2.findCirclesGrid(image, size, flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
        assert found
        sample_points.append(grid.object_points().astype(np.float32))
        sample_centres.append(theirs)
    result = calibrate_views(views, SIZE, "asymmetric circle grids")
    k = result.intrinsics
    rms, K, *_ = cv2.calibrateCamera(sample_points, sample_centres, SIZE, None, None)
    every = np.concatenate(errors)
    print(
        f"\nasymmetric, 9 photographs: centres vs OpenCV's reference: mean {every.mean():.3f} px,"
        f" worst view mean {max(e.mean() for e in errors):.3f} px, max {every.max():.3f} px"
    )
    print(
        f"  rms ours {result.rms_px:.4f} px, OpenCV sample {rms:.4f} px; fx ours {k.fx:.2f} ± "
        f"{result.sigma['fx']:.2f} vs {K[0, 0]:.2f}, fy {k.fy:.2f} vs {K[1, 1]:.2f}, "
        f"cx {k.cx:.2f} vs {K[0, 2]:.2f}, cy {k.cy:.2f} vs {K[1, 2]:.2f}"
    )
    assert len(result.used) == 9
    assert every.mean() < 0.05 and every.max() < 0.25
    assert result.rms_px < 1.02 * rms
    assert k.fx == pytest.approx(K[0, 0], rel=0.002)
    assert k.fy == pytest.approx(K[1, 1], rel=0.002)
    assert abs(k.cx - K[0, 2]) < 1.0 and abs(k.cy - K[1, 2]) < 1.0
