"""Inverse response estimation on synthetic exposure stacks with a known response.

The stacks come from a small camera model written here (independent of the product's
simulator): log-uniform scene irradiance with a dark band, an optional exposure offset,
Poisson shot noise and Gaussian read noise in electrons, a black-level pedestal, full-well
clipping, a toe-and-shoulder response (not a gamma) and quantisation.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.calibration._response_spline import MonotoneBasis, level_of
from space.calibration.response import (
    estimate_from_folder,
    estimate_inverse_response,
    linearity_error,
)
from space.errors import CalibrationError
from space.frames import FrameFolderWriter
from space.response import InverseResponse

TOE, SHOULDER = 1.3, 0.5
EXPOSURES_S = 1e-3 * 2 ** np.arange(0.0, 5.01, 0.5)  # 1 .. 32 ms, 11 exposures
FULL_WELL_E = 20_000.0
READ_NOISE_E = 8.0


def response(x: np.ndarray) -> np.ndarray:
    """Normalised sensor signal (1 = full well) -> normalised output; toe and shoulder."""
    xp = np.clip(x, 0.0, 1.0) ** TOE
    return (1.0 + SHOULDER) * xp / (xp + SHOULDER)


def inverse(m: np.ndarray) -> np.ndarray:
    return (SHOULDER * m / (1.0 + SHOULDER - m)) ** (1.0 / TOE)


def true_table(top: int, pedestal: float) -> np.ndarray:
    """The inverse with the pedestal removed, top level 1.0, for output levels 0..top."""
    return (inverse(np.arange(top + 1) / top) - pedestal) / (1.0 - pedestal)


def make_stack(
    seed: int,
    *,
    top: int = 255,
    dtype: type = np.uint8,
    pedestal: float = 0.04,
    colour: bool = False,
    shape: tuple[int, int] = (96, 128),
    exposures_s: np.ndarray = EXPOSURES_S,
    exposure_offset_s: float = 0.0,
) -> tuple[list[np.ndarray], list[float]]:
    """A stack at ``exposures_s`` (commanded) of a camera integrating ``exposure_offset_s``
    longer than commanded."""
    rng = np.random.default_rng(seed)
    brightest = 0.8 / exposures_s[0]  # full well at 80 % of the shortest exposure
    irradiance = 10 ** rng.uniform(np.log10(brightest / 2700), np.log10(brightest), size=shape)
    irradiance[: shape[0] // 16] = 0.0
    images = []
    for t in exposures_s:
        channels = []
        for _ in range(3 if colour else 1):
            actual = t + exposure_offset_s
            electrons = rng.poisson(irradiance * actual * FULL_WELL_E) + rng.normal(
                0.0, READ_NOISE_E, shape
            )
            signal = electrons / FULL_WELL_E + pedestal
            channels.append(np.round(top * response(signal)).astype(dtype))
        images.append(np.dstack(channels) if colour else channels[0])
    return images, [float(t) for t in exposures_s]


def errors_in_range(fit, top: int, pedestal: float) -> tuple[float, float, float]:
    """Max absolute and relative error of the table against the truth over the levels the
    fit could see (inside its exposure window, at least 2 % of full scale), and the max
    relative error of its shape (the table scaled to the truth: the top level, which fixes
    the scale, is the least well seen)."""
    truth = true_table(top, pedestal)
    table = fit.response.inverse[: top + 1]
    levels = np.arange(top + 1)
    useful = (levels > fit.low_level) & (levels < fit.high_level) & (truth >= 0.02)
    assert useful.sum() > 0.8 * top
    error = np.abs(table - truth)[useful]
    ratio = table[useful] / truth[useful]
    shape = np.abs(ratio / np.median(ratio) - 1.0)
    return float(error.max()), float((error / truth[useful]).max()), float(shape.max())


@pytest.fixture(scope="module")
def stack8():
    return make_stack(1)


@pytest.fixture(scope="module")
def fit8(stack8):
    return estimate_inverse_response(*stack8)


def test_recovers_toe_and_shoulder_curve_8_bit(fit8):
    absolute, relative, shape = errors_in_range(fit8, 255, 0.04)
    assert absolute < 0.01
    assert relative < 0.015
    assert shape < 0.005
    table = fit8.response.inverse
    assert table[-1] == pytest.approx(1.0)
    assert np.all(np.diff(table) >= 0)
    assert fit8.method == "spline"
    assert fit8.response.saturation_level == 255
    assert fit8.samples > 50_000 and fit8.pixels > 10_000
    # Noise alone leaves ~3 % per sample; averaged per level it is a small fraction of that.
    assert 0.01 < fit8.residual_rms < 0.06
    assert fit8.linearity < 0.004


def test_recovers_curve_16_bit():
    fit = estimate_inverse_response(*make_stack(2, top=65535, dtype=np.uint16))
    assert fit.response.bits == 16
    absolute, relative, shape = errors_in_range(fit, 65535, 0.04)
    assert absolute < 0.01
    assert relative < 0.015
    assert shape < 0.005
    assert fit.black_level == pytest.approx(65535 * response(0.04), abs=60)


def test_recovers_curve_of_12_bit_data_in_16_bit_images():
    fit = estimate_inverse_response(*make_stack(3, top=4095, dtype=np.uint16))
    assert fit.response.bits == 16
    assert fit.response.saturation_level == 4095
    absolute, relative, shape = errors_in_range(fit, 4095, 0.04)
    assert absolute < 0.01
    assert relative < 0.015
    assert shape < 0.005
    assert np.all(fit.response.inverse[4095:] == pytest.approx(1.0))


def test_recovers_curve_from_colour_stack():
    # A neutral scene (as behind an infrared filter) with independent noise per channel.
    images, exposures = make_stack(4, colour=True)
    assert images[0].shape == (96, 128, 3)
    fit = estimate_inverse_response(images, exposures)
    absolute, relative, shape = errors_in_range(fit, 255, 0.04)
    assert absolute < 0.01
    assert relative < 0.015
    assert shape < 0.005
    grey = [cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) for image in images]
    as_grey = estimate_inverse_response(grey, exposures)
    np.testing.assert_array_equal(fit.response.inverse, as_grey.response.inverse)


def test_pedestal_is_found_and_removed(fit8):
    true_black = 255 * response(0.04)  # grey level of zero light, ~11.3
    assert fit8.black_level == pytest.approx(true_black, abs=0.5)
    table = fit8.response.inverse
    at_black = np.interp(true_black, np.arange(256), table)
    assert abs(at_black) < 0.003
    assert table[0] < 0  # below the black level the table is slightly negative
    assert 0.025 < fit8.pedestal < 0.06  # truth 0.04 / 0.96; below black it is extrapolated

    none = estimate_inverse_response(*make_stack(5, pedestal=0.0))
    assert abs(none.pedestal) < 0.01
    assert none.black_level < 1.0
    # Without a pedestal the toe's inverse (~ M^0.77) is steepest right at black, the hardest
    # part of the curve for a smooth model: ~0.9 % at the darkest levels scored.
    assert errors_in_range(none, 255, 0.0)[2] < 0.015


def test_exposure_offset_is_found():
    # Real sensors integrate a little longer than commanded; at 0.25 ms, 14 us is 5.6 %.
    exposures = 0.25e-3 * 2 ** (np.arange(15) / 2)
    fit = estimate_inverse_response(*make_stack(6, exposures_s=exposures, exposure_offset_s=14e-6))
    assert fit.exposure_offset_s == pytest.approx(14e-6, abs=1e-6)
    assert errors_in_range(fit, 255, 0.04)[2] < 0.005
    other = make_stack(7, exposures_s=exposures, exposure_offset_s=14e-6)
    offset = fit.exposure_offset_s
    assert linearity_error(fit.response, *other, exposure_offset_s=offset) < 0.003
    assert linearity_error(fit.response, *other) > 0.006  # the offset is real
    assert (
        abs(estimate_inverse_response(*make_stack(8, exposures_s=exposures)).exposure_offset_s)
        < 1e-6
    )


def test_beats_debevec_on_linearity(stack8, fit8):
    debevec = estimate_inverse_response(*stack8, method="debevec")
    assert debevec.method == "debevec"
    assert debevec.pedestal == 0.0 and debevec.black_level is None
    assert debevec.exposure_offset_s == 0.0
    assert debevec.response.inverse[-1] == pytest.approx(1.0)
    # Scored on a larger stack of the same camera, which neither fit has seen; the true
    # inverse scores ~0.0012 there (what is left is noise and quantisation).
    other = make_stack(11, shape=(384, 512))
    truth = InverseResponse(8, np.maximum.accumulate(true_table(255, 0.04)))
    ours = linearity_error(fit8.response, *other)
    theirs = linearity_error(debevec.response, *other)
    assert ours < 0.5 * theirs
    assert ours < 1.3 * linearity_error(truth, *other)
    assert errors_in_range(fit8, 255, 0.04)[2] < 0.5 * errors_in_range(debevec, 255, 0.04)[2]


def test_linearity_error_tells_right_from_wrong_inverse(stack8):
    truth = InverseResponse(8, np.maximum.accumulate(true_table(255, 0.04)))
    assert linearity_error(truth, *stack8) < 0.004
    assert linearity_error(InverseResponse.identity(8), *stack8) > 0.05


def test_folder_and_any_frame_order_give_the_same_table(tmp_path, stack8, fit8):
    images, exposures = stack8
    with FrameFolderWriter(tmp_path / "stack") as writer:
        for bracket, (image, t) in enumerate(zip(images, exposures, strict=True)):
            writer.add(
                image,
                camera="cam0",
                bracket=bracket,
                timestamp_ns=bracket * 40_000_000,
                exposure_s=t,
                current_ma=0.0,
            )
    from_folder = estimate_from_folder(tmp_path / "stack")
    np.testing.assert_array_equal(from_folder.response.inverse, fit8.response.inverse)
    assert from_folder.exposures_s == pytest.approx(tuple(exposures))
    order = np.random.default_rng(0).permutation(len(images))
    shuffled = estimate_inverse_response([images[j] for j in order], [exposures[j] for j in order])
    np.testing.assert_array_equal(shuffled.response.inverse, fit8.response.inverse)


def test_folder_of_two_cameras_is_refused(tmp_path, stack8):
    images, exposures = stack8
    with FrameFolderWriter(tmp_path / "mixed") as writer:
        for j, (image, t) in enumerate(zip(images, exposures, strict=True)):
            writer.add(
                image,
                camera=f"cam{j % 2}",
                bracket=0,
                timestamp_ns=j,
                exposure_s=t,
                current_ma=0.0,
            )
    with pytest.raises(CalibrationError, match=r"mixed: frames of 2 cameras \(cam0, cam1\)"):
        estimate_from_folder(tmp_path / "mixed")


def test_folder_error_names_the_folder(tmp_path, stack8):
    images, _ = stack8
    with FrameFolderWriter(tmp_path / "same") as writer:
        for j in range(3):
            writer.add(
                images[j], camera="c", bracket=0, timestamp_ns=j, exposure_s=0.002, current_ma=0
            )
    with pytest.raises(CalibrationError, match=r"same: response stack: exposures 0 and 1"):
        estimate_from_folder(tmp_path / "same")


def _flat(value: int, shape=(8, 8), dtype=np.uint8) -> np.ndarray:
    return np.full(shape, value, dtype=dtype)


@pytest.mark.parametrize(
    ("images", "exposures", "message"),
    [
        ([_flat(10), _flat(20)], [0.001, 0.002], "2 exposure"),
        ([_flat(10)] * 3, [0.001, 0.002], "3 images but 2 exposure times"),
        ([_flat(10), _flat(20), _flat(30, (8, 9))], [1e-3, 2e-3, 3e-3], "image 2 is 9x8"),
        (
            [_flat(10), _flat(20), _flat(30, dtype=np.uint16)],
            [1e-3, 2e-3, 3e-3],
            "image 2 is 8x8 uint16",
        ),
        ([_flat(10), _flat(20), _flat(30)], [1e-3, 0.0, 3e-3], "exposure 1 is 0 s, not positive"),
        ([_flat(10), _flat(20), _flat(30)], [1e-3, -2e-3, 3e-3], "exposure 1 is -0.002 s"),
        ([_flat(10), _flat(20), _flat(30)], [1e-3, float("nan"), 3e-3], "exposure 1 is nan"),
        ([_flat(10), _flat(20), _flat(30)], [3e-3, 1e-3, 3e-3], "exposures 0 and 2 are both"),
        ([_flat(10), _flat(10), _flat(10)], [1e-3, 2e-3, 3e-3], r"frame 0 \(0.001 s\) is all dark"),
        ([_flat(255)] * 3, [1e-3, 2e-3, 3e-3], r"frame 0 \(0.001 s\) is all saturated"),
        ([_flat(10), _flat(20), _flat(30)], [1e-3, 1.2e-3, 1.5e-3], "span only 1.50x"),
        (
            [np.zeros((8, 8), np.float32)] * 3,
            [1e-3, 2e-3, 3e-3],
            "image 0 has pixel type float32",
        ),
        ([np.zeros((8, 8, 2), np.uint8)] * 3, [1e-3, 2e-3, 3e-3], "not grey or BGR"),
    ],
)
def test_bad_stacks_are_refused(images, exposures, message):
    with pytest.raises(CalibrationError, match=message):
        estimate_inverse_response(images, exposures)


def test_bad_method_and_bit_depth_are_refused(stack8):
    with pytest.raises(CalibrationError, match="unknown method 'mitsunaga'"):
        estimate_inverse_response(*stack8, method="mitsunaga")
    sixteen = [image.astype(np.uint16) * 257 for image in stack8[0]]
    with pytest.raises(CalibrationError, match="'debevec' takes 8-bit images only"):
        estimate_inverse_response(sixteen, stack8[1], method="debevec")
    with pytest.raises(CalibrationError, match="8-bit table cannot score a 16-bit stack"):
        linearity_error(InverseResponse.identity(8), sixteen, stack8[1])


@settings(max_examples=60, deadline=None)
@given(
    weights=st.lists(
        st.one_of(st.just(0.0), st.floats(1e-6, 10.0)), min_size=5, max_size=16
    ).filter(lambda w: sum(w) > 1e-3),
    top=st.sampled_from([255, 1023, 4095]),
    fractions=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=20),
)
def test_monotone_model_is_monotone_and_inverts(weights, top, fractions):
    basis = MonotoneBasis(len(weights), float(top))
    w = np.asarray(weights)
    levels = np.arange(top + 1, dtype=np.float64)
    curve = basis.values(levels) @ w
    rise = w.sum()
    assert curve[0] == pytest.approx(0.0, abs=1e-12)
    assert curve[-1] == pytest.approx(rise)
    assert np.all(np.diff(curve) >= -1e-12 * rise)
    # level_of is the curve's inverse: any value in range maps to a level whose curve value
    # (linear between levels) is that value ...
    values = curve[0] + np.asarray(fractions) * (curve[-1] - curve[0])
    back = np.interp(level_of(curve, values), levels, curve)
    np.testing.assert_allclose(back, values, rtol=0, atol=1e-9 * rise)
    # ... and where the curve rises on both sides of a level, it gives that level back.
    step = np.diff(curve)
    inside = np.flatnonzero((step[:-1] > 1e-6 * rise) & (step[1:] > 1e-6 * rise)) + 1
    np.testing.assert_allclose(level_of(curve, curve[inside]), levels[inside], atol=1e-6)
