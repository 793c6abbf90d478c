"""Spot detection and measurement on rendered brackets with known truth.

Frames come from the bench's sensor model (PSF integrated over pixels, shot and read noise, a
nonlinear response, quantisation); the inverse response is estimated from a rendered exposure
stack with another seed, never taken from the renderer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.apps.bench.camera import (
    BRACKET_S,
    REFERENCE_S,
    SyntheticCamera,
    SyntheticSpot,
    centroid_errors,
    estimate_response,
)
from space.bracket import spot_radiometry
from space.errors import SpaceError
from space.radiometry import DifferentialModel
from space.spots import (
    BracketError,
    block_max,
    measure_bracket,
    measure_frame,
    separate_boxes,
    spot_distance,
)

# A noisier camera than the bench's: more ambient light and read noise.
CAMERA = SyntheticCamera(width_px=320, height_px=256, read_noise_e=20.0, background_e_per_s=3e4)
# The slope and flags do not depend on the k's; distances only need some valid model.
MODEL = DifferentialModel(np.array([1.0, 0.1, 0.0, 0.0]), np.zeros((4, 4)), REFERENCE_S)
QUIET = SyntheticCamera(width_px=320, height_px=256)
CAMERA16 = SyntheticCamera(width_px=320, height_px=256, bits=12, read_noise_e=20.0)


@pytest.fixture(scope="module")
def response():
    return estimate_response(CAMERA, seed=101, max_samples=2000)


@pytest.fixture(scope="module")
def quiet_response():
    return estimate_response(QUIET, seed=103, max_samples=2000)


@pytest.fixture(scope="module")
def response16():
    return estimate_response(CAMERA16, seed=102, max_samples=2000)


def flux_for(peak_fraction: float, sigma_px: float, exposure_s: float = 0.011) -> float:
    """Electrons per second that put the PSF core's peak at ``peak_fraction`` of full well."""
    core = 0.9 / (2 * math.pi * sigma_px**2)
    return peak_fraction * CAMERA.full_well_e / (exposure_s * core)


def measure(frames, response, **kwargs):
    return measure_bracket(frames, BRACKET_S, response, reference_exposure_s=REFERENCE_S, **kwargs)


def match(found, truth):
    """For each true spot, the found spot nearest to it and the distance (px)."""
    out = []
    for p in truth:
        d = [math.hypot(s.u_px - p.u_px, s.v_px - p.v_px) for s in found.spots]
        i = int(np.argmin(d))
        out.append((found.spots[i], d[i]))
    return out


def overlap(a, b) -> bool:
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def test_centroids_of_noisy_unsaturated_spots_within_005_px_rms(response):
    camera = SyntheticCamera(width_px=128, height_px=128, read_noise_e=20.0, background_e_per_s=3e4)
    errors, sigmas = centroid_errors(camera, response, np.random.default_rng(5), brackets=40)
    rms = math.sqrt(float(np.mean(errors**2)))
    assert rms <= 0.05
    # The reported sigma_px describes the actual scatter (normalised errors have RMS ~ 1).
    z = errors / sigmas[:, None]
    assert 0.5 <= math.sqrt(float(np.mean(z**2))) <= 2.0


def test_three_spots_found_with_distinct_rois(response):
    rng = np.random.default_rng(1)
    truth = [
        SyntheticSpot(60.3, 60.7, flux_for(0.5, 1.5), 1.5),
        SyntheticSpot(260.1, 70.2, flux_for(0.4, 2.5), 2.5),
        SyntheticSpot(160.8, 190.4, flux_for(0.6, 2.0), 2.0),
    ]
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng), response)
    assert len(found.spots) == 3
    for spot, d in match(found, truth):
        assert d < 0.1
        assert spot.flags == ()
        assert spot.slope > 0 and spot.sigma_slope > 0
        r0, r1, c0, c1 = spot.box
        assert (r1 - r0, c1 - c0) == (100, 100)
        assert r0 <= spot.v_px < r1 and c0 <= spot.u_px < c1
    boxes = [s.box for s in found.spots]
    assert not any(overlap(a, b) for i, a in enumerate(boxes) for b in boxes[i + 1 :])
    assert found.suggestion == "" and found.suggested_exposures_s == BRACKET_S


def test_close_spots_get_split_rois_flagged_crowded(response):
    rng = np.random.default_rng(2)
    truth = [
        SyntheticSpot(140.2, 120.6, flux_for(0.5, 1.5), 1.5),
        SyntheticSpot(172.7, 128.1, flux_for(0.4, 1.5), 1.5),
    ]
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng), response)
    assert len(found.spots) == 2
    (a, da), (b, db) = match(found, truth)
    assert da < 0.1 and db < 0.1
    assert "crowded" in a.flags and "crowded" in b.flags
    assert not overlap(a.box, b.box)
    # Split across columns at the midline between the two centroids.
    mid = 0.5 * (a.u_px + b.u_px)
    assert a.box[3] == b.box[2] and abs(a.box[3] - mid) <= 1


def test_a_crowded_roi_keeps_its_spots_light(quiet_response):
    truth = [
        SyntheticSpot(140.2, 120.6, flux_for(0.6, 2.5), 2.5),
        SyntheticSpot(172.7, 128.1, flux_for(0.5, 2.5), 2.5),
    ]
    both = measure(QUIET.bracket(truth, BRACKET_S, np.random.default_rng(3)), quiet_response)
    alone = measure(QUIET.bracket(truth[:1], BRACKET_S, np.random.default_rng(4)), quiet_response)
    (a, _), _ = match(both, truth)
    solo = alone.spots[0]
    assert "crowded" in a.flags and "crowded" not in solo.flags
    # Same E_r and slope as the spot imaged alone, within their noise (about 2 %).
    noise = np.sqrt(a.e_r_variance + solo.e_r_variance)
    assert np.all(np.abs(a.e_r - solo.e_r) <= 4 * noise)
    assert a.slope == pytest.approx(solo.slope, rel=0.06)


def test_spot_near_the_border_has_a_clipped_roi(response):
    rng = np.random.default_rng(4)
    truth = [SyntheticSpot(18.4, 200.3, flux_for(0.5, 1.5), 1.5)]
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng), response)
    ((spot, d),) = match(found, truth)
    assert d < 0.1
    assert "clipped" in spot.flags and "border" not in spot.flags
    assert spot.box[2] == 0 and spot.box[1] - spot.box[0] == 100
    assert spot.slope > 0


def test_spot_cut_by_the_image_edge_is_flagged_border(response):
    rng = np.random.default_rng(5)
    truth = [SyntheticSpot(0.6, 120.0, flux_for(0.5, 2.0), 2.0)]
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng), response)
    assert len(found.spots) == 1
    assert {"clipped", "border"} <= set(found.spots[0].flags)
    # Part of its light is outside the image: no distance from it.
    assert not bool(spot_distance(found.spots[0], MODEL, 5.0).valid)


def test_saturated_core_leaves_those_tn_out_and_suggests_shorter(response):
    rng = np.random.default_rng(6)
    # Saturates from about 10 ms on, not at 9 ms.
    truth = [SyntheticSpot(150.3, 110.8, flux_for(1.0, 1.5, exposure_s=0.0094), 1.5)]
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng), response)
    (spot,) = found.spots
    assert "saturated" in spot.flags and "no_estimate" not in spot.flags
    assert spot.used.tolist() == [False, True, False, False]
    assert spot.saturated_px[2] > 0 and spot.saturated_px[1] == 0
    assert spot.slope > 0
    assert found.suggestion == "shorter"
    assert found.suggested_exposures_s[0] == REFERENCE_S
    assert max(found.suggested_exposures_s) < 0.0094
    # The suggested bracket indeed keeps the spot unsaturated.
    again = measure_bracket(
        CAMERA.bracket(truth, found.suggested_exposures_s, rng),
        found.suggested_exposures_s,
        response,
        reference_exposure_s=REFERENCE_S,
    )
    assert "saturated" not in again.spots[0].flags


def test_saturated_reference_gives_no_estimate(response):
    rng = np.random.default_rng(7)
    truth = [SyntheticSpot(150.0, 110.0, flux_for(3.0, 1.5, exposure_s=0.002), 1.5)]
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng), response)
    (spot,) = found.spots
    assert {"saturated", "reference_saturated", "no_estimate"} <= set(spot.flags)
    assert math.isnan(spot.slope) and not spot.used.any()
    est = spot_distance(spot, MODEL, 5.0)
    assert not bool(est.valid) and math.isnan(float(est.distance_m))


def test_no_spot_gives_an_empty_result(response):
    frames = CAMERA.bracket([], BRACKET_S, np.random.default_rng(8))
    found = measure(frames, response)
    assert found.spots == ()
    assert found.suggested_exposures_s == BRACKET_S


def test_a_hot_pixel_is_not_a_spot(response):
    frames = CAMERA.bracket([], BRACKET_S, np.random.default_rng(9))
    for f in frames:
        f[100, 100] = 255
    assert measure(frames, response).spots == ()


def test_ired_switching_mid_bracket_is_inconsistent(response):
    rng = np.random.default_rng(10)
    truth = [SyntheticSpot(150.3, 110.8, flux_for(0.6, 1.5), 1.5)]
    lit = np.array([[True], [True], [False], [True]])  # off during the 10 ms frame
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng, lit=lit), response)
    (spot,) = found.spots
    assert "inconsistent" in spot.flags
    assert not bool(spot_distance(spot, MODEL, 5.0).valid)
    steady = measure(CAMERA.bracket(truth, BRACKET_S, rng), response)
    assert "inconsistent" not in steady.spots[0].flags
    estimate = spot_distance(steady.spots[0], MODEL, 5.0)
    expected = MODEL.distance_from_slope(
        steady.spots[0].slope, 5.0, sigma_slope=steady.spots[0].sigma_slope
    )
    assert bool(estimate.valid)
    assert float(estimate.distance_m) == pytest.approx(float(expected.distance_m))
    assert float(estimate.sigma_m) == pytest.approx(float(expected.sigma_m))


def test_ired_dark_in_the_longest_exposure_is_not_found(response):
    rng = np.random.default_rng(17)
    truth = [SyntheticSpot(150.3, 110.8, flux_for(0.6, 1.5), 1.5)]
    lit = np.array([[True], [True], [True], [False]])
    assert measure(CAMERA.bracket(truth, BRACKET_S, rng, lit=lit), response).spots == ()


def test_dim_spots_suggest_a_longer_bracket(response):
    rng = np.random.default_rng(11)
    truth = [SyntheticSpot(150.3, 110.8, flux_for(0.08, 2.0), 2.0)]
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng), response)
    assert len(found.spots) == 1
    assert found.suggestion == "longer"
    suggested = np.array(found.suggested_exposures_s)
    assert suggested[0] == REFERENCE_S
    assert np.all(suggested[1:] > np.array(BRACKET_S[1:]))
    assert suggested.max() <= 0.02


def test_max_spots_keeps_the_brightest(response):
    rng = np.random.default_rng(12)
    truth = [
        SyntheticSpot(40.0 + 60 * k, 60.0 + 30 * (k % 2), flux_for(0.2 + 0.1 * k, 1.5), 1.5)
        for k in range(5)
    ]
    found = measure(CAMERA.bracket(truth, BRACKET_S, rng), response, max_spots=3)
    assert len(found.spots) == 3
    us = sorted(round(s.u_px) for s in found.spots)
    assert us == [160, 220, 280]


def test_16_bit_frames(response16):
    rng = np.random.default_rng(13)
    truth = [
        SyntheticSpot(80.6, 70.2, flux_for(0.5, 2.5), 2.5),
        SyntheticSpot(230.1, 180.9, flux_for(0.4, 2.0), 2.0),
    ]
    frames = CAMERA16.bracket(truth, BRACKET_S, rng)
    assert frames[0].dtype == np.uint16 and int(frames[3].max()) > 255
    found = measure(frames, response16)
    assert len(found.spots) == 2
    for spot, d in match(found, truth):
        assert d < 0.05
        assert spot.flags == () and spot.slope > 0


@pytest.mark.parametrize("subtract", [True, False])
def test_slope_equals_the_reference_path_on_the_same_box(response, subtract):
    rng = np.random.default_rng(14)
    truth = [
        SyntheticSpot(100.3, 90.7, flux_for(0.5, 1.5), 1.5),
        SyntheticSpot(128.0, 150.0, flux_for(0.4, 2.0), 2.0),
    ]
    frames = CAMERA.bracket(truth, BRACKET_S, rng)
    found = measure(frames, response, subtract_background=subtract)
    linear = [response.linearise(f) for f in frames]
    saturated = [response.saturated(f) for f in frames]
    assert len(found.spots) == 2
    for spot in found.spots:
        ref = spot_radiometry(
            linear, saturated, np.array(BRACKET_S), spot.box, 5.0, MODEL,
            combine="slope", subtract_background=subtract, area_px=100 * 100,
            centre_px=(spot.u_px, spot.v_px),
        )  # fmt: skip
        assert spot.slope == pytest.approx(ref.slope, rel=1e-6)
        assert spot.sigma_slope == pytest.approx(ref.sigma_slope, rel=1e-6)
        assert np.allclose(spot.e_r, ref.e_r, rtol=1e-6)
        assert spot.border_slope == pytest.approx(ref.border_slope, rel=1e-6)
        assert spot.sigma_border_slope == pytest.approx(ref.sigma_border_slope, rel=1e-6)


def test_border_slope_follows_the_ambient_light(quiet_response):
    truth = [SyntheticSpot(150.3, 110.8, flux_for(0.5, 2.0), 2.0)]
    slopes = []
    for ambient in (2e4, 4e4):
        camera = SyntheticCamera(width_px=320, height_px=256, background_e_per_s=ambient)
        found = measure(camera.bracket(truth, BRACKET_S, np.random.default_rng(18)), quiet_response)
        (spot,) = found.spots
        assert spot.sigma_border_slope < 0.05 * spot.border_slope
        slopes.append(spot.border_slope)
    # The estimated inverse response is 0 at the black level and 1 at the top grey level
    # (full well), so a background of B electrons/s grows by B / full well per second.
    expected = 2e4 / QUIET.full_well_e
    assert slopes[0] == pytest.approx(expected, rel=0.1)
    assert slopes[1] / slopes[0] == pytest.approx(2.0, rel=0.05)


def test_noise_free_background_still_gives_a_slope_and_sigma(quiet_response):
    # No dark current, ambient or read noise: ROI borders hold one grey level.
    camera = SyntheticCamera(width_px=200, height_px=160, read_noise_e=0.0, background_e_per_s=0.0)
    rng = np.random.default_rng(16)
    truth = [SyntheticSpot(100.4, 80.6, flux_for(0.5, 2.0), 2.0)]
    found = measure(camera.bracket(truth, BRACKET_S, rng), quiet_response)
    (spot,) = found.spots
    assert np.all(spot.e_r_variance > 0)
    assert spot.slope > 0 and 0 < spot.sigma_slope < 0.1 * spot.slope
    assert math.isfinite(spot.sigma_px)


def test_grey_levels_beyond_the_table_are_an_error(response16):
    frames = [np.full((64, 64), 100, np.uint16) for _ in BRACKET_S]
    frames[3][10, 10] = 65535
    table = response16.inverse.size
    small = type(response16)(12, response16.inverse[: 2**12], 4000)
    assert table >= 2**12
    with pytest.raises(BracketError, match=r"grey level 65535 exceeds the response's 4096-level"):
        measure(frames, small)


def test_malformed_brackets_raise_clear_errors(response):
    frames = CAMERA.bracket([], BRACKET_S, np.random.default_rng(15))
    small = list(frames)
    small[2] = frames[2][:100]
    with pytest.raises(BracketError, match=r"bracket frame 2: 320x100 uint8, expected 320x256"):
        measure(small, response)
    typed = list(frames)
    typed[1] = frames[1].astype(np.float32)
    with pytest.raises(BracketError, match=r"bracket frame 1: dtype float32"):
        measure(typed, response)
    mixed = list(frames)
    mixed[3] = frames[3].astype(np.uint16)
    with pytest.raises(BracketError, match=r"bracket frame 3: .* uint16, expected .* uint8"):
        measure(mixed, response)
    with pytest.raises(BracketError, match=r"3 exposures for 4 frames"):
        measure_bracket(frames, BRACKET_S[:3], response, reference_exposure_s=REFERENCE_S)
    with pytest.raises(BracketError, match=r"no frame at the reference exposure 5 ms"):
        measure_bracket(frames, BRACKET_S, response, reference_exposure_s=0.005)
    assert issubclass(BracketError, SpaceError)


@settings(max_examples=60, deadline=None)
@given(
    h=st.integers(1, 40),
    w=st.integers(1, 40),
    factor=st.integers(1, 6),
    seed=st.integers(0, 2**16),
    wide=st.booleans(),
)
def test_block_max_is_the_maximum_of_each_block(h, w, factor, seed, wide):
    dtype = np.uint16 if wide else np.uint8
    image = np.random.default_rng(seed).integers(0, np.iinfo(dtype).max, (h, w), dtype=dtype)
    got = block_max(image, factor)
    assert got.shape == (-(-h // factor), -(-w // factor))
    for r in range(got.shape[0]):
        for c in range(got.shape[1]):
            block = image[r * factor : (r + 1) * factor, c * factor : (c + 1) * factor]
            assert got[r, c] == block.max()


@settings(max_examples=80, deadline=None)
@given(
    centres=st.lists(
        st.tuples(st.floats(0, 300), st.floats(0, 200)), min_size=1, max_size=6, unique=True
    ).filter(
        lambda cs: all(
            math.hypot(a[0] - b[0], a[1] - b[1]) >= 3 for i, a in enumerate(cs) for b in cs[i + 1 :]
        )
    ),
    roi_px=st.integers(10, 120),
)
def test_separated_boxes_never_overlap_and_keep_their_centres(centres, roi_px):
    from space.radiometry import roi_box

    placed = [roi_box(c, roi_px, (201, 301))[0] for c in centres]
    boxes, crowded = separate_boxes(centres, placed)
    for i, (box, orig, (u, v)) in enumerate(zip(boxes, placed, centres, strict=True)):
        assert orig[0] <= box[0] < box[1] <= orig[1] and orig[2] <= box[2] < box[3] <= orig[3]
        assert box[0] <= round(v) < box[1] and box[2] <= round(u) < box[3]
        assert crowded[i] or box == orig
        for j in range(i + 1, len(boxes)):
            assert not overlap(box, boxes[j])
    overlapping = {
        k for i, a in enumerate(placed) for j, b in enumerate(placed) if i != j and overlap(a, b)
        for k in (i, j)
    }  # fmt: skip
    assert {i for i, c in enumerate(crowded) if c} <= overlapping
    assert placed, "nothing to check"
    for i, a in enumerate(placed):
        for j in range(i + 1, len(placed)):
            if overlap(a, placed[j]):
                assert crowded[i] or crowded[j]


def test_camera_bench_reports_its_figures():
    from space.apps.bench.camera import format_camera_bench, run_camera_bench

    result = run_camera_bench(repeats=3, centroid_brackets=3, response_samples=2000)
    assert result["spots_found"] == result["spots_rendered"] == 3
    assert result["max_position_error_px"] < 0.05
    assert result["centroid_rms_px"] < 0.05
    for key in ("ms_per_bracket", "baseline_ms_per_bracket", "speedup", "read_frame_ms"):
        assert result[key] > 0
    assert result["speedup"] == pytest.approx(
        result["baseline_ms_per_bracket"] / result["ms_per_bracket"]
    )
    text = format_camera_bench(result)
    assert "measure_bracket" in text and "baseline" in text and "speedup" in text


def _moving_bracket(rng, peak_fraction: float, velocity_px_s: tuple[float, float]):
    """A spot moving at ``velocity_px_s``, each frame rendered where it is at that frame's
    mid-exposure (the paper's bracket with a 10 ms readout after each frame); returns the
    frames, their times relative to the bracket's mid-time and the spot at that mid-time."""
    starts, t = [], 0.0
    for exposure in BRACKET_S:
        starts.append(t)
        t += exposure + 0.010
    end = starts[-1] + BRACKET_S[-1]
    mid = 0.5 * end
    times = [s + 0.5 * e - mid for s, e in zip(starts, BRACKET_S, strict=True)]
    at = (150.3, 120.6)
    flux = flux_for(peak_fraction, 1.5)
    frames = [
        CAMERA.capture(
            [SyntheticSpot(at[0] + velocity_px_s[0] * dt, at[1] + velocity_px_s[1] * dt, flux)],
            exposure,
            rng,
        )
        for exposure, dt in zip(BRACKET_S, times, strict=True)
    ]
    return frames, times, at


@pytest.mark.parametrize("peak_fraction", [0.5, 3.0])  # unsaturated; t_n saturated
def test_a_moving_spot_is_measured_at_the_bracket_time(response, peak_fraction):
    rng = np.random.default_rng(21)
    velocity = (100.0, -60.0)  # px/s: ~6 px across the bracket
    frames, times, at = _moving_bracket(rng, peak_fraction, velocity)
    timed = measure(frames, response, frame_times_s=times).spots
    plain = measure(frames, response).spots
    assert len(timed) == 1 and len(plain) == 1
    error = math.hypot(timed[0].u_px - at[0], timed[0].v_px - at[1])
    late = math.hypot(plain[0].u_px - at[0], plain[0].v_px - at[1])
    assert error < 0.1
    assert late > 0.3  # without the frame times the centroid is the frames' weighted mean
    assert timed[0].sigma_px < 0.1  # the motion is not taken for noise


def test_frame_times_must_match_the_frames(response):
    frames, times, _ = _moving_bracket(np.random.default_rng(3), 0.5, (0.0, 0.0))
    with pytest.raises(BracketError, match="frame_times_s"):
        measure(frames, response, frame_times_s=times[:-1])
    with pytest.raises(BracketError, match="frame_times_s"):
        measure(frames, response, frame_times_s=[*times[:-1], math.nan])


@given(
    dt=st.lists(st.floats(1e-4, 0.02), min_size=1, max_size=6),
    slope=st.floats(-10.0, 1e3),
    noise=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
    var_n=st.lists(st.floats(1e-10, 1e-8), min_size=6, max_size=6),
    var_r=st.floats(0.0, 1e-8),
)
def test_the_brackets_slope_on_floats_is_the_radiometry_modules(dt, slope, noise, var_n, var_r):
    """The shared-reference GLS slope the hot path computes on plain floats equals the same
    in numpy (E_r variances of one bracket's frames lie within a few orders of magnitude of
    each other)."""
    from space.radiometry import _slope_shared_reference_arrays, slope_shared_reference

    n = len(dt)
    de = [slope * x + 1e-3 * e for x, e in zip(dt, noise[:n], strict=True)]
    got = slope_shared_reference(dt, de, var_n[:n], var_r)
    want = _slope_shared_reference_arrays(np.array(dt), np.array(de), np.array(var_n[:n]), var_r)
    assert got == pytest.approx(want, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("timed", [False, True])
def test_a_detection_frame_takes_its_centroids_from_the_brackets_windows(response, timed):
    """measure_frame of a bracket's detection frame, given that bracket, reads the centroids
    the bracket's windows measured of that frame on the way and gives exactly the spots of its
    own search; a spot whose centroid lands more than a pixel from its peak (a saturated
    plateau) is measured again there, as is every spot of a frame the bracket may leave out
    (saturated, without frame times)."""
    rng = np.random.default_rng(21)
    truth = [
        SyntheticSpot(150.3, 110.8, flux_for(20.0, 3.0), 3.0),  # a wide saturated plateau
        SyntheticSpot(60.6, 60.2, flux_for(0.3, 1.2), 1.2),
        SyntheticSpot(250.2, 180.7, flux_for(0.6, 1.6), 1.6),
    ]
    frames = CAMERA.bracket(truth, BRACKET_S, rng)
    times = [-0.015, -0.005, 0.005, 0.015] if timed else None
    bracket = measure(frames, response, frame_times_s=times)
    image = frames[bracket.detection_index]
    searched = measure_frame(image, response)
    assert len(searched) == 3
    assert measure_frame(image, response, detected=bracket) == searched
    known = dict(zip(bracket.peaks, bracket.alone, strict=True))
    plateau = min(known, key=lambda p: math.hypot(p[0] - 150.3, p[1] - 110.8))
    assert known.pop(plateau) is None
    assert all(alone is not None for alone in known.values())


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    spots=st.lists(
        st.tuples(st.floats(20.0, 300.0), st.floats(20.0, 236.0), st.floats(0.05, 3.0),
                  st.floats(0.8, 2.5)),
        min_size=1,
        max_size=5,
    ),
    timed=st.booleans(),
)  # fmt: skip
def test_centroids_read_from_the_brackets_windows_are_the_frames_own(response, seed, spots, timed):
    """Whatever the scene, a detection frame given its bracket gives the spots a search of
    that frame alone gives, float for float."""
    truth = [SyntheticSpot(u, v, flux_for(peak, sigma), sigma) for u, v, peak, sigma in spots]
    frames = CAMERA.bracket(truth, BRACKET_S, np.random.default_rng(seed))
    times = [-0.015, -0.005, 0.005, 0.015] if timed else None
    bracket = measure(frames, response, frame_times_s=times)
    image = frames[bracket.detection_index]
    assert measure_frame(image, response, detected=bracket) == measure_frame(image, response)
