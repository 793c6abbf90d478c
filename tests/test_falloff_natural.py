"""The natural falloff model (cos θc · pupil growth · stop) on synthetic transmissions: it
follows the room lens past the stop's bend, says how far its σ lets it be trusted, and
stops short (saying so in one line) when too few sightings reach the image's corners."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from space.calibration.inplace import lens_groups
from space.calibration.offaxis import (
    MAX_SIGMA_FALLOFF,
    fit_falloff,
    fit_natural_falloffs,
    natural_falloff,
)
from space.sim import SimCamera

LENS = np.array([0.25, 5.714, 4.762])  # the room lens: pupil growth, stop radius and distance


def _transmissions(rng, centre: int, corner: int, corner_sigma: float):
    """``centre`` samples within 44.5° (σ 2 %) and ``corner`` at 44.5–48.5° (σ given)."""
    theta = np.radians(np.r_[rng.uniform(0.0, 44.5, centre), rng.uniform(44.5, 48.5, corner)])
    sigma_rel = np.r_[np.full(centre, 0.02), np.full(corner, corner_sigma)]
    value = natural_falloff(LENS, theta)
    sigma = sigma_rel * value
    return theta, 7.0 * (value + sigma * rng.standard_normal(theta.size)), 7.0 * sigma


def _error(fit, angle_deg: float) -> float:
    theta = math.radians(angle_deg)
    return float(fit.falloff(theta)) / float(natural_falloff(LENS, np.array(theta))) - 1


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bright_corner_sightings_calibrate_it_past_the_bend(seed):
    theta, slope, sigma = _transmissions(np.random.default_rng(seed), 500, 60, 0.01)
    fit = fit_falloff(theta, slope, sigma, model="natural", table_to_rad=math.radians(50))
    assert fit.model == "natural" and not fit.note
    assert math.degrees(fit.falloff.max_theta_rad) > 48.0
    assert fit.stop["pupil_growth"] == pytest.approx(0.25, abs=0.03)
    for angle in (10.0, 30.0, 40.0, 45.0, 47.0):
        assert abs(_error(fit, angle)) < 0.01, angle
    assert 0 < fit.sigma_at(math.radians(45.0)) < MAX_SIGMA_FALLOFF
    info = fit.info()
    assert info["calibrated_to_deg"] > 48.0 and info["sigma_45deg_pct"] < 100 * MAX_SIGMA_FALLOFF


def test_a_few_dim_corner_sightings_stop_it_short_and_say_so():
    theta, slope, sigma = _transmissions(np.random.default_rng(4), 400, 6, 0.08)
    fit = fit_falloff(theta, slope, sigma, model="natural", table_to_rad=math.radians(50))
    calibrated = math.degrees(fit.falloff.max_theta_rad)
    assert calibrated < math.degrees(theta.max())
    assert fit.sigma_at(fit.falloff.max_theta_rad + math.radians(1.0)) > MAX_SIGMA_FALLOFF
    assert calibrated < 45.0 and "bring the IRED into the image's corners" in fit.note
    assert f"{calibrated:.1f}°" in fit.note and "\n" not in fit.note
    assert fit.info()["note"] == fit.note
    for angle in (10.0, 30.0, 40.0):  # what it is calibrated for still holds
        assert abs(_error(fit, angle)) < 0.01, angle


def test_a_lens_that_never_clips_in_view_is_cos_times_the_pupil():
    rng = np.random.default_rng(5)
    theta = np.radians(rng.uniform(0.0, 40.0, 300))
    value = np.cos(theta) * (1 + 0.3 * np.sin(theta) ** 2)
    sigma = 0.01 * value
    fit = fit_falloff(theta, value + sigma * rng.standard_normal(theta.size), sigma,
                      model="natural")  # fmt: skip
    assert fit.stop["onset_deg"] > 39.0
    assert fit.stop["pupil_growth"] == pytest.approx(0.3, abs=0.03)
    at = math.radians(35.0)
    assert float(fit.falloff(at)) == pytest.approx(math.cos(at) * (1 + 0.3 * math.sin(at) ** 2),
                                                   rel=0.005)  # fmt: skip


def test_the_sweep_keeps_its_own_models():
    theta, slope, sigma = _transmissions(np.random.default_rng(6), 200, 40, 0.01)
    fit = fit_falloff(theta, slope, sigma)  # auto: the pan-tilt sweep's choice
    assert fit.model in ("stop", "polynomial") and fit.sigma_rel is None
    assert np.isnan(fit.sigma_at(0.5)) and "calibrated_to_deg" not in fit.info()


def test_cameras_with_one_lens_pool_their_corner_sightings():
    rng = np.random.default_rng(7)
    alone = []
    samples = [_transmissions(rng, 400, 12, 0.06) for _ in range(4)]
    for theta, slope, sigma in samples:
        alone.append(fit_falloff(theta, slope, sigma, model="natural"))
    shared = fit_natural_falloffs(samples)
    assert all(f.stop["cameras_sharing"] == 4 for f in shared)
    assert len({f.stop["onset_deg"] for f in shared}) == 1  # one stop
    at = math.radians(45.0)
    for a, s in zip(alone, shared, strict=True):
        assert s.sigma_at(at) < a.sigma_at(at)
        assert s.falloff.max_theta_rad >= a.falloff.max_theta_rad
        assert abs(_error(s, 45.0)) < 0.01


def test_lens_groups_by_image_size_focal_length_and_distortion():
    base = SimCamera("room").true_intrinsics
    other = dataclasses.replace(base, fx=base.fx * 1.005, fy=base.fy * 1.004)
    wide = dataclasses.replace(base, fx=base.fx * 0.8, fy=base.fy * 0.8)
    bent = dataclasses.replace(base, distortion=base.distortion + np.array([0.1, 0, 0, 0, 0]))
    small = dataclasses.replace(base, width=640, height=480)
    assert lens_groups([base, other, wide, bent, other, small]) == [[0, 1, 4], [2], [3], [5]]
