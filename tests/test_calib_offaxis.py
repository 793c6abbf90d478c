"""Off-axis radiometry fits (camera falloff, emitter pattern), emitter files, and the emitter
sweep procedure on rendered captures."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.emitter import (
    calibrated_emitter,
    datasheet_emitter,
    read_emitter,
    write_emitter,
)
from calibration.observe import observe_folder
from calibration.offaxis import (
    emitter_from_observations,
    fit_emitter_pattern,
    fit_falloff,
)
from calibration.sim_sessions import render_emitter_sweep
from space.calibfile import read_calibration
from space.errors import CalibrationError
from space.offaxis import EmitterPattern

THETA = np.radians(np.linspace(0.0, 45.0, 24))


@settings(max_examples=25, deadline=None)
@given(
    a1=st.floats(-1.5, 0.0), a2=st.floats(-0.5, 0.5), s0=st.floats(0.01, 100.0),
)  # fmt: skip
def test_falloff_fit_recovers_a_polynomial(a1, a2, s0):
    slope = s0 * (1 + a1 * THETA**2 + a2 * THETA**4)
    fit = fit_falloff(THETA, slope, order=2)
    assert fit.falloff.coefficients == pytest.approx([a1, a2], abs=1e-6)
    assert fit.rms_rel < 1e-9
    assert fit.falloff.max_theta_rad == pytest.approx(THETA.max())


def test_falloff_needs_spots_near_the_centre_and_far_out():
    with pytest.raises(CalibrationError, match="towards its corners"):
        fit_falloff(np.radians(np.linspace(0, 6, 12)), np.ones(12))
    with pytest.raises(CalibrationError, match="usable spots"):
        fit_falloff(THETA[:4], np.ones(4))


@settings(max_examples=25, deadline=None)
@given(m=st.floats(0.3, 6.0), s0=st.floats(0.01, 100.0))
def test_emitter_fit_recovers_cos_power(m, s0):
    theta = np.radians(np.arange(0, 75, 5.0))
    fit = fit_emitter_pattern(theta, s0 * np.cos(theta) ** m)
    assert fit.pattern.m == pytest.approx(m, rel=1e-6)
    assert fit.half_angle_deg == pytest.approx(math.degrees(math.acos(0.5 ** (1 / m))), rel=1e-6)


def test_emitter_fit_refuses_a_narrow_sweep():
    with pytest.raises(CalibrationError, match="20°"):
        fit_emitter_pattern(np.radians([0.0, 5.0, 10.0]), np.ones(3))


def test_emitter_file_round_trip_and_errors(tmp_path):
    theta = np.radians(np.arange(0, 75, 5.0))
    fit = fit_emitter_pattern(theta, 3.0 * np.cos(theta) ** 1.7)
    path = write_emitter(tmp_path / "e.toml", calibrated_emitter(fit, "SFH test"))
    back = read_emitter(path)
    assert back.pattern.m == pytest.approx(1.7) and back.source == "calibrated"
    assert back.name == "SFH test" and back.half_angle_deg == pytest.approx(fit.half_angle_deg)
    sheet = read_emitter(write_emitter(tmp_path / "d.toml", datasheet_emitter(60.0)))
    assert sheet.pattern.m == pytest.approx(EmitterPattern.from_half_angle(60.0).m)
    assert sheet.source == "datasheet"
    bad = tmp_path / "bad.toml"
    bad.write_text('schema = "space.emitter/1"\n[pattern]\nmodel = "gauss"\nm = 1\n')
    with pytest.raises(CalibrationError, match="model"):
        read_emitter(bad)
    with pytest.raises(CalibrationError, match="does not exist"):
        read_emitter(tmp_path / "none.toml")


def test_emitter_sweep_recovers_the_datasheet_lobe(room_calibration):
    """The simulated IRED is a ±60° cos^m lobe (m = 1); the sweep's captures find it."""
    response = read_calibration(room_calibration.cameras[0].calibration).response
    folder = render_emitter_sweep(None, seed=61, camera_id=room_calibration.cameras[0].id)
    observations, missing = observe_folder(folder, response, roi_px=32)
    assert not missing
    fit = emitter_from_observations(observations)
    assert fit.half_angle_deg == pytest.approx(60.0, abs=2.5)
    assert fit.rms_rel < 0.05
