"""The main renderer's physics, asserted as figures with tolerances."""

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.errors import ConfigError
from space.sim import Emitter, SimCamera, get_profile
from space.sim.sessions import bench_emitter, bench_pose
from space.sim.tone import ToneCurve

ROI_HALF = 50


@pytest.fixture(scope="module")
def paper():
    R, t = bench_pose()
    return SimCamera("paper", seed=21, R_world_from_cam=R, t_world_from_cam=t)


@pytest.fixture(scope="module")
def noise_free():
    R, t = bench_pose()
    return SimCamera("noise_free", seed=22, R_world_from_cam=R, t_world_from_cam=t)


def roi_sum(cam, frame, half=ROI_HALF):
    """Sum of linearised (true inverse) grey levels over a square ROI around the spot."""
    u, v = np.round(frame.truth[0].pixel_px).astype(int)
    linear = cam.true_inverse_response().linearise(frame.image).astype(np.float64)
    return float(linear[v - half : v + half, u - half : u + half].sum())


def test_flux_and_electrons_follow_inverse_square_on_axis(paper):
    distances = np.array([2.0, 3.0, 4.5, 6.0])
    truths = [
        paper.capture([bench_emitter(d, 5.0)], 0.005, full_frame=False).truth[0] for d in distances
    ]
    for name in ("flux_w", "electrons"):
        scaled = np.array([getattr(t, name) for t in truths]) * distances**2
        assert scaled == pytest.approx(scaled[0], rel=1e-9)
    assert [t.distance_m for t in truths] == pytest.approx(distances, rel=1e-12)
    assert all(t.theta_c_rad < 1e-6 and t.theta_e_rad < 1e-6 for t in truths)


def test_noise_free_delta_er_follows_inverse_square_within_0p05_percent(noise_free):
    distances = np.array([2.0, 3.0, 4.0, 5.0, 6.0])
    delta = []
    for d in distances:
        frames = [
            noise_free.capture([bench_emitter(d, 5.0)], t, full_frame=False) for t in (0.002, 0.011)
        ]
        delta.append(roi_sum(noise_free, frames[1]) - roi_sum(noise_free, frames[0]))
    delta = np.array(delta)
    design = np.c_[1 / distances**2, np.ones_like(distances)]
    coef, *_ = np.linalg.lstsq(design, delta, rcond=None)
    assert coef[0] > 0 and coef[1] > 0  # the IRED's 1/d² term and the background's
    assert np.max(np.abs(design @ coef - delta) / delta) < 5e-4


def test_roi_sum_is_linear_in_exposure_within_noise(paper):
    """Straight ROI sums of linearised grey levels over t = 2..12 ms lie on a line."""
    exposures = np.arange(2, 13) * 1e-3
    pairs = np.array(
        [
            [
                roi_sum(paper, paper.capture([bench_emitter(3.0, 5.0)], t, full_frame=False))
                for _ in range(2)
            ]
            for t in exposures
        ]
    )
    noise_var = np.mean((pairs[:, 0] - pairs[:, 1]) ** 2) / 2
    mean = pairs.mean(axis=1)
    design = np.c_[exposures, np.ones_like(exposures)]
    coef, *_ = np.linalg.lstsq(design, mean, rcond=None)
    chi2 = np.sum((mean - design @ coef) ** 2) / (noise_var / 2)
    assert chi2 / (len(exposures) - 2) < 3.0
    assert coef[0] > 0


def test_electrons_scale_with_integration_time_and_exposure_is_reported(paper):
    frames = [paper.capture([bench_emitter(3.0, 5.0)], t, full_frame=False) for t in (0.002, 0.009)]
    offset = paper.profile.sensor.exposure_offset_s
    assert frames, "nothing to check"
    for frame, t in zip(frames, (0.002, 0.009), strict=True):
        assert frame.exposure_s == pytest.approx(t, abs=1e-12)
        assert frame.true_integration_s == pytest.approx(t + offset, rel=1e-12)
    ratio = frames[1].truth[0].electrons / frames[0].truth[0].electrons
    assert ratio == pytest.approx((0.009 + offset) / (0.002 + offset), rel=1e-9)
    assert paper.applied_exposure_s(0.0031234) == pytest.approx(0.003123, abs=1e-12)


def _electrons_vs_current(cam, currents):
    return np.array(
        [
            cam.capture([bench_emitter(3.0, i)], 0.005, full_frame=False).truth[0].electrons
            for i in currents
        ]
    )


def test_light_is_near_linear_in_current_with_a_visible_offset(paper, noise_free):
    currents = np.array([3.0, 4.0, 5.0, 6.0, 7.0])
    for cam, lo, hi in ((paper, 1e-4, 1e-2), (noise_free, 0.0, 1e-9)):
        electrons = _electrons_vs_current(cam, currents)
        slope, intercept = np.polyfit(currents, electrons, 1)
        residual = np.max(np.abs(np.polyval([slope, intercept], currents) - electrons) / electrons)
        assert lo <= residual < hi
        threshold_ma = -intercept / slope
        assert 0.3 < threshold_ma < 1.0  # the IRED's threshold shows as an offset
    nf = _electrons_vs_current(noise_free, currents)
    assert -np.polyfit(currents, nf, 1)[1] / np.polyfit(currents, nf, 1)[0] == pytest.approx(0.6)


def _flat_pair(cam, mean_e, exposure):
    s = cam.profile.sensor
    rate = np.full((s.height_px, s.width_px), mean_e / exposure)
    frames = [cam.capture_scene(rate, exposure) for _ in range(2)]
    a, b = (f.raw_dn[256:768, 256:1024].astype(np.float64) for f in frames)
    return (a.mean() + b.mean()) / 2, np.var(a - b) / 2, frames[0].background_e


def test_flat_field_is_poisson_in_electrons_and_gain_in_dn(paper):
    """Photon transfer: the variance of a frame difference grows with the mean at the gain."""
    s = paper.profile.sensor
    means, variances = [], []
    for mean_e in (300.0, 1500.0, 4000.0, 8000.0):
        mean, var, _ = _flat_pair(paper, mean_e, 0.005)
        means.append(mean - s.black_level_dn)
        variances.append(var)
    gain, _ = np.polyfit(means, variances, 1)
    assert gain == pytest.approx(s.adc_gain_dn_per_e, rel=0.02)
    # In the dark: read noise plus the shot noise of dark current and ambient light.
    mean, var, background_e = _flat_pair(paper, 0.0, 0.005)
    g = s.adc_gain_dn_per_e
    assert mean == pytest.approx(s.black_level_dn + g * background_e, abs=0.05)
    assert var == pytest.approx(g**2 * (s.read_noise_e**2 + background_e) + 1 / 12, rel=0.04)


def test_saturation_at_full_well(paper):
    s = paper.profile.sensor
    exposure = 0.004
    over = paper.capture_scene(
        np.full((s.height_px, s.width_px), 2 * s.full_well_e / exposure), exposure
    )
    assert np.all(over.raw_dn == s.adc_max) and np.all(over.image == 255)
    under = paper.capture_scene(
        np.full((s.height_px, s.width_px), 0.85 * s.full_well_e / exposure), exposure
    )
    assert under.raw_dn.max() < s.adc_max and under.image.max() < 255


def test_determinism_per_seed_and_difference_across_seeds():
    R, t = bench_pose()
    emitters = [bench_emitter(3.0, 5.0)]

    def frames(seed, camera_id="cam0"):
        cam = SimCamera("paper", seed, R, t, camera_id)
        return [
            cam.capture(emitters, 0.009).image,
            cam.capture(emitters, 0.002, full_frame=False).image,
        ]

    first, again, other = frames(5), frames(5), frames(6)
    assert first, "nothing to check"
    for a, b, c in zip(first, again, other, strict=True):
        assert np.array_equal(a, b)
        assert np.count_nonzero(a != c) > 0.1 * a.size
    # Another unit (camera_id) has another fixed pattern even with the same noise seed.
    assert not np.array_equal(first[0], frames(5, "cam9")[0])


def test_spots_grow_as_distance_falls(noise_free):
    radii = []
    for d in (2.0, 3.0, 4.0, 6.0):
        frame = noise_free.capture([bench_emitter(d, 5.0)], 0.005, full_frame=False)
        u, v = frame.truth[0].pixel_px
        linear = noise_free.true_inverse_response().linearise(frame.image).astype(np.float64)
        cu, cv = round(u), round(v)
        window = linear[cv - 20 : cv + 21, cu - 20 : cu + 21]
        window = window - np.median(linear[cv + 60 : cv + 70, cu - 5 : cu + 5])
        yy, xx = np.mgrid[cv - 20 : cv + 21, cu - 20 : cu + 21]
        r2 = (xx - u) ** 2 + (yy - v) ** 2
        radii.append(math.sqrt(float((window * r2).sum() / window.sum())))
    assert np.all(np.diff(radii) < 0)
    assert radii[0] / radii[-1] > 2.0


def test_response_is_monotone_and_not_a_gamma():
    profile = get_profile("paper")
    curve = ToneCurve(profile.response, profile.sensor.adc_bits)
    assert np.all(np.diff(curve.lut.astype(int)) >= 0)
    x = np.linspace(0.0, 1.0, 20001)
    y = curve.forward(x)
    assert np.all(np.diff(y) > 0) and y[0] == 0 and y[-1] == pytest.approx(1.0)
    # The best pure gamma misses the curve by far more than a grey level somewhere.
    mask = x > 1e-3
    gamma = np.sum(np.log(x[mask]) * np.log(y[mask])) / np.sum(np.log(x[mask]) ** 2)
    assert np.max(np.abs(x[mask] ** gamma - y[mask])) > 0.02
    assert 1.0 < curve.forward(1e-4) / 1e-4 < 10.0  # a linear toe: finite slope at black


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 1.0))
def test_response_inverse_undoes_forward(x):
    profile = get_profile("room")
    curve = ToneCurve(profile.response, profile.sensor.adc_bits)
    assert curve.inverse(curve.forward(x)) == pytest.approx(x, abs=1e-9)


def test_off_axis_projection_and_falloff_room():
    cam = SimCamera("room", seed=3)
    intr = cam.true_intrinsics
    angles = np.radians([0.0, 10.0, 20.0, 30.0, 40.0])
    points = np.c_[4 * np.sin(angles), np.zeros_like(angles), 4 * np.cos(angles)]
    emitters = [Emitter(p, -p / np.linalg.norm(p), 5.0) for p in points]
    truths = [cam.capture([e], 0.005, full_frame=False).truth[0] for e in emitters]
    expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), intr.K, intr.distortion)
    pixels = np.array([t.pixel_px for t in truths])
    assert pixels == pytest.approx(expected.reshape(-1, 2), abs=1e-9)
    falloff = np.array([t.falloff for t in truths])
    electrons = np.array([t.electrons for t in truths])
    assert falloff[0] == pytest.approx(1.0) and np.all(np.diff(falloff) < 0)
    assert electrons / electrons[0] == pytest.approx(falloff, rel=1e-9)
    assert np.max(np.abs(falloff - np.cos(angles) ** 4)) > 0.05  # not a plain cos⁴
    assert [t.theta_c_rad for t in truths] == pytest.approx(angles, abs=1e-12)
    behind = cam.capture([Emitter((0, 0, -2.0), (0, 0, 1), 5.0)], 0.005).truth[0]
    assert not behind.in_image and behind.electrons == 0


def test_emitter_pattern_halves_at_the_datasheet_half_angle(paper):
    half = paper.profile.emitter.half_angle_rad
    on_axis = bench_emitter(3.0, 5.0)
    tilted = Emitter(on_axis.position_m, (-math.cos(half), math.sin(half), 0.0), 5.0)
    a, b = (paper.capture([e], 0.005, full_frame=False).truth[0] for e in (on_axis, tilted))
    assert b.theta_e_rad == pytest.approx(half)
    assert b.electrons / a.electrons == pytest.approx(0.5, rel=1e-9)


def test_thermal_drift_is_small_deterministic_and_shared_by_cameras(paper, noise_free):
    emitter = bench_emitter(3.0, 5.0)
    other = SimCamera("paper", seed=99, R_world_from_cam=paper.R_world_from_cam)
    temps, intensities = [], []
    for t_s in (0.0, 150.0, 300.0, 600.0):
        truth = paper.capture([emitter], 0.005, int(t_s * 1e9), full_frame=False).truth[0]
        temps.append(truth.junction_temp_c)
        intensities.append(truth.intensity_w_sr)
        assert (
            other.capture([emitter], 0.005, int(t_s * 1e9)).truth[0].junction_temp_c
            == truth.junction_temp_c
        )
    assert 0.05 < np.ptp(temps) < 1.0
    assert 1e-4 < np.ptp(intensities) / np.mean(intensities) < 5e-3
    flat = [
        noise_free.capture([emitter], 0.005, int(t * 1e9), full_frame=False).truth[0].intensity_w_sr
        for t in (0, 300)
    ]
    assert flat[0] == flat[1]


def test_fast_path_matches_full_frame_statistics(paper):
    emitter = [bench_emitter(3.5, 5.0)]
    full = [paper.capture(emitter, 0.010) for _ in range(3)]
    fast = [paper.capture(emitter, 0.010, full_frame=False) for _ in range(3)]
    background = (slice(0, 300), slice(0, 400))
    assert full, "nothing to check"
    for a, b in zip(full, fast, strict=True):
        ga, gb = a.image[background].astype(float), b.image[background].astype(float)
        assert gb.mean() == pytest.approx(ga.mean(), rel=0.02)
        assert gb.std() == pytest.approx(ga.std(), rel=0.05)
    sums_full = np.array([roi_sum(paper, f) for f in full])
    sums_fast = np.array([roi_sum(paper, f) for f in fast])
    spread = np.std(np.r_[sums_full - sums_full.mean(), sums_fast - sums_fast.mean()])
    assert abs(sums_full.mean() - sums_fast.mean()) < 4 * spread + 1e-3 * sums_full.mean()


def test_bad_input_raises_config_error(paper):
    with pytest.raises(ConfigError, match="unknown"):
        get_profile("webcam")
    with pytest.raises(ConfigError, match="exposure_s"):
        paper.capture([bench_emitter(3.0, 5.0)], -0.001)
    with pytest.raises(ConfigError, match="axis"):
        Emitter((1, 2, 3), (0, 0, 0))
    with pytest.raises(ConfigError, match="emitter 0"):
        paper.capture([(3.0, 0.0, 1.0)], 0.002)
    with pytest.raises(ConfigError, match="signal"):
        paper.capture_scene(np.zeros((10, 10)), 0.002)
    with pytest.raises(ConfigError, match="rotation"):
        SimCamera("paper", R_world_from_cam=np.ones((3, 3)))
