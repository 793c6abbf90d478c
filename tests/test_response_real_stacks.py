"""``space calibrate response`` on real cameras' exposure stacks, scored against OpenCV's.

The stacks (``tests/data/response-stacks``, each folder with its source and licence) are
JPEGs with their exposure times in the EXIF. On each, the inverse the command writes must
make the stack at least as linear as the better of OpenCV's Debevec and Robertson, by the
pair score (median over the well-exposed pixels of consecutive exposures of
``|log(g(M_long)/g(M_short)) - log(t_long/t_short)|``), and the file must hold that score per
pair and overall for all three.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from space.apps.cli import main
from space.calibfile import read_calibration
from space.calibration._response_images import EXPOSURE_TIME, read_image_stack
from space.calibration.response_calibrate import calibrate_stack
from space.errors import CalibrationError
from space.frames import FrameFolderWriter

STACKS = Path(__file__).parent / "data" / "response-stacks"
REAL = ("canon-room", "canon-people")


def _pattern(name: str) -> str:
    return str(STACKS / name / "*.[jJ][pP][gG]")


@pytest.fixture(scope="module", params=REAL)
def calibrated(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param) / "response.toml"
    code = main(["calibrate", "response", "--images", _pattern(request.param), "--out", str(out)])
    assert code == 0
    return request.param, out


def test_ours_is_at_least_as_linear_as_the_better_peer(calibrated):
    name, out = calibrated
    info = read_calibration(out).response_info
    peers = info["peers"]
    best = min(peers["debevec"]["linearity_error"], peers["robertson"]["linearity_error"])
    assert info["linearity_error"] <= best, name
    assert info["warnings"] == []
    assert info["exposure_times_from"] == "EXIF"
    assert info["linear_camera"] is False  # sRGB JPEGs are far from linear
    pairs = len(info["exposures_s"]) - 1
    assert len(info["linearity_error_pairs"]) == pairs
    for peer in ("debevec", "robertson", "linear"):
        assert len(peers[peer]["pairs"]) == pairs


def test_report_png_is_drawn(calibrated):
    _, out = calibrated
    image = cv2.imread(str(out.with_suffix(".png")))
    assert image is not None and image.shape[1] > 1000
    assert (image < 200).mean() > 0.02


def test_scores_are_printed_per_pair_and_overall(tmp_path, capsys):
    out = tmp_path / "room.toml"
    assert main(["calibrate", "response", "--images", _pattern("canon-room"), "--out", str(out),
                 "--method", "debevec"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "0.5 -> 2" in printed and "overall" in printed and "robertson" in printed
    # Debevec's is the worse peer here: written anyway, with a warning saying by how much.
    warnings = read_calibration(out).response_info["warnings"]
    assert any("% worse than OpenCV Robertson's" in w for w in warnings)
    assert "warning:" in printed


def _fails(capsys, *argv: str) -> str:
    assert main(["calibrate", "response", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def test_hand_held_stack_is_refused(tmp_path, capsys):
    err = _fails(capsys, "--images", _pattern("canon-handheld"), "--out", str(tmp_path / "x.toml"))
    assert "IMG_4210.jpg (0.003125 s) and " in err and "do not register" in err
    assert not (tmp_path / "x.toml").exists()


def _synthetic(seed=3, linear=False, top=255, dtype=np.uint8, shape=(60, 80)):
    """A small stack of a log-uniform scene; a gamma-like curve unless ``linear``."""
    rng = np.random.default_rng(seed)
    radiance = 10 ** rng.uniform(-2.5, 0.0, size=shape)
    exposures = [0.25, 0.5, 1.0, 2.0, 4.0]
    images = []
    for t in exposures:
        x = np.clip(radiance * t + rng.normal(0, 0.002, shape), 0, 1)
        y = 0.03 + 0.97 * (x if linear else x ** (1 / 2.2))
        images.append(np.round(top * np.clip(y, 0, 1)).astype(dtype))
    return images, exposures


def test_files_without_exposure_time_name_the_first(tmp_path, capsys):
    images, _ = _synthetic()
    for j, image in enumerate(images):
        cv2.imwrite(str(tmp_path / f"frame{j}.png"), image)
    err = _fails(capsys, "--images", str(tmp_path / "*.png"), "--out", str(tmp_path / "x.toml"))
    assert "frame0.png: no exposure time in its EXIF" in err
    err = _fails(capsys, "--images", str(tmp_path / "*.tif"), "--out", str(tmp_path / "x.toml"))
    assert "no image files match" in err


def _save_with_exposure(path: Path, image: np.ndarray, exposure_s: float) -> None:
    pil = Image.fromarray(image)
    if path.suffix == ".tif":
        pil.save(path, tiffinfo={EXPOSURE_TIME: exposure_s})
    else:
        exif = Image.Exif()
        exif[EXPOSURE_TIME] = exposure_s  # in IFD0, where some writers put it
        pil.save(path, exif=exif)


@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_16_bit_files_carry_their_exposure_time(tmp_path, suffix):
    images, exposures = _synthetic(top=65535, dtype=np.uint16)
    for j, (image, t) in enumerate(zip(images, exposures, strict=True)):
        _save_with_exposure(tmp_path / f"f{j}{suffix}", image, t)
    stack = read_image_stack(str(tmp_path / f"*{suffix}"))
    assert stack.exposures_s == pytest.approx(exposures)
    assert all(image.dtype == np.uint16 for image in stack.images)
    assert np.array_equal(stack.images[2], images[2])
    found = calibrate_stack(stack.images, stack.exposures_s, stack.names)
    assert found.fit.response.bits == 16 and found.peers == {}
    assert any("8-bit stacks only" in note for note in found.notes)


def test_a_folders_frames_csv_gives_the_times(tmp_path, capsys):
    images, exposures = _synthetic()
    with FrameFolderWriter(tmp_path) as writer:
        for j, (image, t) in enumerate(zip(images, exposures, strict=True)):
            writer.add(image, camera="c", bracket=0, timestamp_ns=j, exposure_s=t, current_ma=0)
    out = tmp_path / "out.toml"
    assert main(["calibrate", "response", "--images", str(tmp_path / "*.png"), "--out",
                 str(out)]) == 0  # fmt: skip
    info = read_calibration(out).response_info
    assert info["exposure_times_from"].endswith("frames.csv")
    assert info["exposures_s"] == pytest.approx(exposures)


def test_a_linear_camera_is_recognised_and_declared(tmp_path):
    images, exposures = _synthetic(linear=True)
    found = calibrate_stack(images, exposures)
    assert found.is_linear
    assert any("the camera is linear" in line for line in found.lines())
    dark = np.full((60, 80), round(0.03 * 255), np.uint8)
    declared = calibrate_stack(images, exposures, linear=True, dark=dark)
    assert declared.fit.model == "linear" and declared.fit.black_level == pytest.approx(8.0)
    assert declared.fit.pairs.overall < 0.02
    assert declared.fit.pairs.overall < 1.1 * declared.best_peer[1].pairs.overall
    assert not any("declared linear" in w for w in declared.warnings)
    curved = calibrate_stack(*_synthetic(linear=False))
    assert not curved.is_linear
    wrong = calibrate_stack(*_synthetic(linear=False), linear=True)
    assert any("declared linear, but a curve fits" in w for w in wrong.warnings)
    assert any(w.startswith("poor fit: ") for w in wrong.warnings)


def test_a_scene_that_moved_is_refused():
    images, exposures = _synthetic(shape=(120, 160))
    rng = np.random.default_rng(0)
    moved = images[2].copy()
    mask = rng.random(moved.shape) < 0.45
    moved[mask] = rng.integers(0, 256, size=int(mask.sum()))
    images[2] = moved
    names = [f"f{j}.png" for j in range(len(images))]
    with pytest.raises(CalibrationError, match=r"f1.png \(0.5 s\) and f2.png \(1 s\) disagree"):
        calibrate_stack(images, exposures, names)


def test_the_command_offers_every_method():
    from space.calibration import response, response_command

    assert response_command.METHODS == response.METHODS
