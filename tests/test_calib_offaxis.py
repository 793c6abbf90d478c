"""Off-axis radiometry fits (camera falloff, emitter pattern), emitter files, and the falloff
and emitter sweep procedures on rendered captures."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.calibfile import read_calibration
from space.calibration.emitter import (
    calibrated_emitter,
    datasheet_emitter,
    read_emitter,
    write_emitter,
)
from space.calibration.observe import observe_folder
from space.calibration.offaxis import (
    circle_overlap,
    emitter_from_observations,
    falloff_from_observations,
    fit_emitter_pattern,
    fit_falloff,
    image_max_theta_rad,
)
from space.calibration.sim_sessions import render_emitter_sweep, render_falloff_sweep
from space.calibration.truthfiles import true_falloff
from space.errors import CalibrationError
from space.offaxis import EmitterPattern
from space.sim import SimCamera

THETA = np.radians(np.linspace(0.0, 45.0, 24))


@settings(max_examples=25, deadline=None)
@pytest.mark.slow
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


@pytest.mark.slow
def test_emitter_sweep_recovers_the_datasheet_lobe(room_calibration):
    """The simulated IRED is a ±60° cos^m lobe (m = 1); the sweep's captures find it."""
    response = read_calibration(room_calibration.cameras[0].calibration).response
    folder = render_emitter_sweep(None, seed=61, camera_id=room_calibration.cameras[0].id)
    observations, missing = observe_folder(folder, response, roi_px=32)
    assert not missing
    fit = emitter_from_observations(observations)
    assert fit.half_angle_deg == pytest.approx(60.0, abs=2.5)
    assert fit.rms_rel < 0.05


def _overlap_by_counting(radius, offset, n=1201):
    """Share of the unit disc inside a disc of ``radius`` at ``offset``, by counting grid
    points (independent of the closed form)."""
    u = np.linspace(-1, 1, n)
    x, y = np.meshgrid(u, u)
    disc = x**2 + y**2 <= 1
    return float(np.mean(((x - offset) ** 2 + y**2 <= radius**2)[disc]))


@settings(max_examples=20, deadline=None)
@given(radius=st.floats(1.05, 8.0), offset=st.floats(0.0, 10.0))
def test_circle_overlap_is_the_shared_area(radius, offset):
    assert float(circle_overlap(radius, np.array(offset))) == pytest.approx(
        _overlap_by_counting(radius, offset), abs=4e-3
    )


def _clipped_lens(theta):
    """A lens whose stop (radius 4 pupils, 3.5 pupils ahead) clips from 40.6°, beside cos θ and
    a pupil growing off axis; the clipping by counting grid points."""
    clip = [_overlap_by_counting(4.0, 3.5 * np.tan(t), 601) for t in theta]
    return np.cos(theta) * (1 + 0.2 * np.sin(theta) ** 2) * np.array(clip)


def test_stop_fit_follows_a_clipped_lens_the_polynomial_cannot():
    theta = np.radians(np.linspace(0.0, 50.0, 41))
    rng = np.random.default_rng(3)
    slope = 2.5 * _clipped_lens(theta) * (1 + 0.003 * rng.standard_normal(theta.size))
    fit = fit_falloff(theta, slope, 0.003 * slope, table_to_rad=np.radians(53.0))
    assert fit.model == "stop" and fit.stop["onset_deg"] == pytest.approx(40.6, abs=1.0)
    grid = np.radians(np.linspace(0.0, 50.0, 101))
    truth = _clipped_lens(grid)
    assert np.max(np.abs(fit.falloff(grid) / truth - 1)) < 0.01
    polynomial = fit_falloff(theta, slope, 0.003 * slope, model="polynomial").falloff
    assert np.max(np.abs(polynomial(grid) / truth - 1)) > 0.02
    # Stored as a table out to where it was asked, the polynomial beside it.
    assert fit.falloff.has_table and fit.falloff.table_theta_rad[-1] == pytest.approx(
        np.radians(53.0)
    )
    np.testing.assert_array_equal(fit.falloff.coefficients, polynomial.coefficients)
    assert fit.falloff.max_theta_rad == pytest.approx(theta.max())


@pytest.mark.slow
def test_falloff_sweep_follows_the_lens_out_to_the_corner(room_calibration):
    """The room lens's stop starts clipping at 44.6°; the sweep reaches 48°, the image's
    corner is at 54° (where the lens passes 2 % of the light)."""
    cam = room_calibration.cameras[0]
    calib = read_calibration(cam.calibration)
    folder = render_falloff_sweep(None, seed=71, camera_id=cam.id)
    observations, _ = observe_folder(folder, calib.response, roi_px=32)
    fit = falloff_from_observations(observations, calib.intrinsics)
    assert fit.model == "stop"
    corner = image_max_theta_rad(calib.intrinsics)
    angles = np.array([np.radians(30.0), np.radians(45.0), fit.falloff.max_theta_rad, corner])
    truth = true_falloff(SimCamera("room", camera_id=cam.id), angles)
    error = fit.falloff(angles) / truth - 1
    assert abs(error[0]) < 0.01 and abs(error[1]) < 0.012 and abs(error[2]) < 0.025
    assert abs(float(fit.falloff(corner)) - truth[3]) < 0.03
