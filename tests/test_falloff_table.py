"""The falloff as a table (monotone cubic through V at angles): its curve, its extrapolation,
and its place in calibration files beside the polynomial older readers know."""

import tomllib

import numpy as np
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from space.calibfile import CameraCalibration, read_calibration, write_calibration
from space.errors import CalibrationError
from space.offaxis import POLYNOMIAL_MODEL, TABLE_MODEL, Falloff

steps = st.lists(st.floats(0.0, 0.2), min_size=2, max_size=12)
gaps = st.lists(st.floats(0.01, 0.2), min_size=12, max_size=12)


def _table(drops, spacing):
    theta = np.r_[0.0, np.cumsum(spacing[: len(drops)])]
    value = np.maximum(1.0 - np.r_[0.0, np.cumsum(drops)], 0.0)
    return theta, value


@settings(max_examples=40, deadline=None)
@given(drops=steps, spacing=gaps)
def test_table_curve_passes_its_points_and_keeps_their_order(drops, spacing):
    theta, value = _table(drops, spacing)
    falloff = Falloff(np.zeros(0), float(theta[-1]), theta, value)
    np.testing.assert_allclose(falloff(theta), value, atol=1e-12)
    grid = np.linspace(0.0, theta[-1] * 1.5, 400)
    v = falloff(grid)
    assert np.all(np.diff(v) <= 1e-12)  # non-increasing table -> non-increasing curve
    assert np.all((v >= 0) & (v <= 1))
    np.testing.assert_allclose(falloff(-grid), v)  # even in θ
    assert (1.0 - float(falloff(1e-7))) / 1e-7 < 1e-3  # flat on axis


def test_beyond_the_table_v_goes_on_straight_and_stops_at_zero():
    theta = np.radians([0.0, 10.0, 20.0, 30.0, 40.0])
    value = np.array([1.0, 0.98, 0.9, 0.7, 0.4])
    falloff = Falloff(np.zeros(0), theta[-1], theta, value)
    slope = (float(falloff(theta[-1])) - float(falloff(theta[-1] - 1e-6))) / 1e-6
    step = np.radians(2.0)
    assert float(falloff(theta[-1] + step)) == pytest.approx(0.4 + slope * step, rel=1e-4)
    assert slope < 0 and float(falloff(np.radians(80.0))) == 0.0


def test_bad_tables_are_refused():
    with pytest.raises(CalibrationError, match="start at 0"):
        Falloff(np.zeros(0), 1.0, np.array([0.1, 0.2]), np.array([1.0, 0.9]))
    with pytest.raises(CalibrationError, match="1 on axis"):
        Falloff(np.zeros(0), 1.0, np.array([0.0, 0.2]), np.array([0.9, 0.8]))
    with pytest.raises(CalibrationError, match="both"):
        Falloff(np.zeros(0), 1.0, np.array([0.0, 0.2]), None)


def test_table_in_a_calibration_file_beside_the_polynomial(tmp_path):
    theta = np.radians(np.arange(0.0, 50.0, 5.0))
    value = np.cos(theta) ** 1.5
    falloff = Falloff(np.array([-0.7, 0.1]), theta[-1], theta, value)
    path = write_calibration(tmp_path / "c.toml", CameraCalibration("cam0", falloff=falloff))
    section = tomllib.loads(path.read_text())["falloff"]
    assert section["model"] == TABLE_MODEL and section["coefficients"] == [-0.7, 0.1]
    back = read_calibration(path).falloff
    assert back.has_table
    grid = np.linspace(0.0, theta[-1], 50)
    np.testing.assert_allclose(back(grid), falloff(grid))
    np.testing.assert_allclose(back.polynomial(grid), Falloff(np.array([-0.7, 0.1]))(grid))
    # A file without the table (as written before tables) reads as the polynomial.
    doc = tomllib.loads(path.read_text())
    doc["falloff"] = {k: section[k] for k in ("coefficients", "max_theta_rad")}
    doc["falloff"]["model"] = POLYNOMIAL_MODEL
    (tmp_path / "poly.toml").write_text(tomli_w.dumps(doc))
    poly = read_calibration(tmp_path / "poly.toml").falloff
    assert not poly.has_table
    np.testing.assert_allclose(poly(grid), 1 - 0.7 * grid**2 + 0.1 * grid**4)


def test_bad_table_in_a_file_names_the_section(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(
        'schema = "space.calibration/1"\ncamera = "cam0"\n[falloff]\ncoefficients = []\n'
        "table_theta_rad = [0.0, 0.1]\ntable_value = [1.0]\n"
    )
    with pytest.raises(CalibrationError, match=r"\[falloff\].*2 angles and 1 values"):
        read_calibration(path)
