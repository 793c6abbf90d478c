"""The issue's commands end to end on small simulated data, through frame folders."""

import json
import subprocess
import sys

import pytest

from space.calibfile import read_calibration
from space.sim.sessions import render_distance_series, render_response_stack


def _space(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "space.cli", *map(str, args)],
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
    return root


def test_calibration_file_holds_what_measure_needs(calibrated):
    calib = read_calibration(calibrated / "cam.toml")
    assert calib.response is not None and calib.response.bits == 8
    assert calib.radiometric is not None
    assert calib.radiometric.reference_exposure_s == pytest.approx(0.002, rel=0.02)
    k1 = calib.radiometric.k[0]
    assert k1 > 0  # more drive current, more light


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


def test_bad_input_is_one_line_error(calibrated, tmp_path):
    (tmp_path / "frames.csv").write_text("file,camera\n")
    proc = _space(
        "measure", "--frames", tmp_path, "--calibration", calibrated / "cam.toml", check=False
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "missing column(s)" in proc.stderr
    assert "Traceback" not in proc.stderr
