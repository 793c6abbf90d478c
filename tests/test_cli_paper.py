"""The calibrate and measure commands end to end on small simulated data, through frame folders."""

import json
import subprocess
import sys

import pytest

from space.calibfile import read_calibration
from space.frames import FrameFolderWriter, read_frame_folder
from space.measure import measure_folder
from space.sim.sessions import (
    bench_emitter,
    bench_pose,
    make_camera,
    render_distance_series,
    render_response_stack,
)


def _space(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "space.apps.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"space {' '.join(map(str, args))} failed:\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    root = tmp_path_factory.mktemp("paper")
    stack = render_response_stack(root / "stack", profile="paper", seed=11)
    _space("calibrate", "response", "--frames", stack, "--out", root / "response.toml")
    calib_frames = render_distance_series(
        root / "calib",
        profile="paper",
        seed=12,
        distances_m=(2.5, 3.25, 4.0),
        currents_ma=(3.0, 7.0),
        exposures_s=(0.002, 0.006, 0.009, 0.012),
    )
    _space(
        "calibrate", "radiometric", "--frames", calib_frames,
        "--response", root / "response.toml", "--out", root / "cam.toml",
    )  # fmt: skip
    _space(
        "calibrate", "radiometric", "--frames", calib_frames, "--keep-background",
        "--response", root / "response.toml", "--out", root / "cam_kept.toml",
    )  # fmt: skip
    return root


@pytest.mark.slow
def test_calibration_file_holds_what_measure_needs(calibrated):
    calib = read_calibration(calibrated / "cam.toml")
    assert calib.response is not None and calib.response.bits == 8
    assert calib.radiometric is not None
    assert calib.radiometric.reference_exposure_s == pytest.approx(0.002, rel=0.02)
    k1 = calib.radiometric.k[0]
    assert k1 > 0  # more drive current, more light


@pytest.mark.slow
def test_measure_json_lines_recover_distance(calibrated):
    test_frames = render_distance_series(
        calibrated / "test",
        profile="paper",
        seed=13,
        distances_m=(2.2, 3.0, 3.7),
        currents_ma=(5.0,),
        exposures_s=(0.002, 0.009, 0.010, 0.011),
    )
    proc = _space(
        "measure", "--frames", test_frames, "--calibration", calibrated / "cam.toml", "--json"
    )
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(rows) == 3
    for row, truth in zip(rows, (2.2, 3.0, 3.7), strict=True):
        assert {"bracket", "distance_m", "sigma_m", "u_px", "v_px", "flags"} <= row.keys()
        assert row["distance_m"] == pytest.approx(truth, rel=0.02)
        assert 0 < row["sigma_m"] < 0.05 * truth
        assert abs(row["u_px"] - 640) < 40 and abs(row["v_px"] - 512) < 40


@pytest.mark.slow
def test_bad_input_is_one_line_error(calibrated, tmp_path):
    (tmp_path / "frames.csv").write_text("file,camera\n")
    proc = _space(
        "measure", "--frames", tmp_path, "--calibration", calibrated / "cam.toml", check=False
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "missing column(s)" in proc.stderr
    assert "Traceback" not in proc.stderr


def _ambient_folder(path, ambient_scale, distances_m=(2.6, 3.4)):
    """On-axis brackets with the room's ambient IR scaled since calibration."""
    R, t = bench_pose()
    cam = make_camera("main", "paper", 14, R, t, "cam0")
    t_ns = 0
    with FrameFolderWriter(path) as writer:
        for bracket, distance in enumerate(distances_m):
            for exposure in (0.002, 0.009, 0.010, 0.011):
                frame = cam.capture(
                    [bench_emitter(distance, 5.0)], exposure, t_ns, ambient_scale=ambient_scale
                )
                writer.add(
                    frame.image, camera="cam0", bracket=bracket, timestamp_ns=t_ns,
                    exposure_s=frame.exposure_s, current_ma=5.0, distance_m=distance,
                )  # fmt: skip
                t_ns += 20_000_000
    return read_frame_folder(path)


@pytest.mark.slow
def test_ambient_change_is_removed_or_flagged(calibrated, tmp_path):
    calib = read_calibration(calibrated / "cam.toml")
    folder = _ambient_folder(tmp_path / "bright", ambient_scale=20.0)
    # Default: the ROI's annulus gives each frame's background, so the distance holds.
    results = measure_folder(folder, calib)
    assert results, "no bracket measured"
    for r in results:
        assert r.distance_m == pytest.approx(r.true_distance_m, rel=0.02)
        assert "background_changed" not in r.flags
    # The paper's way (background kept, absorbed by k5, k6 at calibration) is biased by the
    # change; the border's level against exposure time shows it and the result says so.
    kept = read_calibration(calibrated / "cam_kept.toml")
    assert kept.settings.subtract_background is False
    same = measure_folder(_ambient_folder(tmp_path / "same", ambient_scale=1.0), kept)
    assert same, "no bracket measured"
    for r in same:
        assert r.distance_m == pytest.approx(r.true_distance_m, rel=0.02)
        assert "background_changed" not in r.flags
    changed = measure_folder(folder, kept)
    assert changed, "no bracket measured"
    for r in changed:
        assert "background_changed" in r.flags
        assert r.distance_m is None or abs(r.distance_m / r.true_distance_m - 1) > 0.02
