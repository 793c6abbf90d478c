"""Simulated sessions written as frame folders and read back through space.frames."""

import numpy as np
import pytest

from space.errors import ConfigError
from space.frames import read_frame_folder
from space.sim.sessions import make_camera, render_distance_series, render_response_stack


def test_response_stack_reads_back_as_one_bracket(tmp_path):
    exposures = (0.0005, 0.002, 0.008)
    folder = read_frame_folder(
        render_response_stack(tmp_path / "stack", seed=3, exposures_s=exposures)
    )
    assert len(folder) == 3 and folder.cameras == ("cam0",)
    ((key, frames),) = folder.brackets().items()
    assert key == ("cam0", 0)
    assert [r.exposure_s for r in frames] == pytest.approx(exposures, abs=1e-12)
    assert all(r.current_ma == 0.0 and r.distance_m is None for r in frames)
    images = [folder.load(r) for r in frames]
    assert all(im.shape == (1024, 1280) and im.dtype == np.uint8 for im in images)
    means = [float(im.mean()) for im in images]
    assert means[0] < means[1] < means[2]
    # A wide spread of levels in every frame, and the unlit patch stays at the black level.
    assert all(np.ptp(np.percentile(im, [1, 99])) > 100 for im in images[1:])
    dark = [float(np.median(im[8:56, 8:56])) for im in images]
    assert max(dark) - min(dark) <= 1
    assert images[2].max() == 255  # the longest exposure saturates the brightest band


def test_distance_series_brackets_timestamps_and_determinism(tmp_path):
    args = {
        "distances_m": (2.5, 3.0),
        "currents_ma": (3.0, 7.0),
        "exposures_s": (0.002, 0.009),
        "repeats": 2,
    }
    path = render_distance_series(tmp_path / "a", seed=8, **args)
    folder = read_frame_folder(path)
    brackets = folder.brackets()
    assert len(brackets) == 2 * 2 * 2 and len(folder) == 16
    order = [(r.distance_m, r.current_ma) for r in folder.records[::2]]
    assert order == [(2.5, 3.0)] * 2 + [(2.5, 7.0)] * 2 + [(3.0, 3.0)] * 2 + [(3.0, 7.0)] * 2
    stamps = np.array([r.timestamp_ns for r in folder.records])
    assert np.all(np.diff(stamps) > 0)
    cam = make_camera("main", "paper", 0)
    first = brackets[("cam0", 0)]
    # Mid-exposure stamps of consecutive frames: half of each exposure plus the readout.
    gap_s = (first[1].timestamp_ns - first[0].timestamp_ns) * 1e-9
    expected = cam.frame_time_s(0.002) + (0.009 - 0.002) / 2
    assert gap_s == pytest.approx(expected, abs=1e-6)
    same = read_frame_folder(render_distance_series(tmp_path / "b", seed=8, **args))
    other = read_frame_folder(render_distance_series(tmp_path / "c", seed=9, **args))
    for a, b, c in zip(folder.records[:2], same.records[:2], other.records[:2], strict=True):
        assert np.array_equal(folder.load(a), same.load(b))
        assert not np.array_equal(folder.load(a), other.load(c))
    assert other.records[0].timestamp_ns != folder.records[0].timestamp_ns


def test_distance_series_spot_is_on_axis_and_brighter_when_closer(tmp_path):
    folder = read_frame_folder(
        render_distance_series(
            tmp_path / "s", seed=4, distances_m=(2.0, 6.0), currents_ma=(5.0,), exposures_s=(0.009,)
        )
    )
    near, far = (folder.load(r) for r in folder.records)
    cx, cy = make_camera("main", "paper", 0).true_intrinsics.K[:2, 2]
    for image in (near, far):
        v, u = np.unravel_index(np.argmax(image), image.shape)
        assert abs(u - cx) < 10 and abs(v - cy) < 10
    assert near.astype(float).sum() > far.astype(float).sum()


def test_alt_renderer_session_and_bad_arguments(tmp_path):
    args = {"distances_m": (3.0,), "currents_ma": (5.0,), "exposures_s": (0.002, 0.010)}
    main = read_frame_folder(render_distance_series(tmp_path / "m", seed=2, **args))
    alt = read_frame_folder(render_distance_series(tmp_path / "a", seed=2, renderer="alt", **args))
    assert len(alt) == 2
    assert not np.array_equal(main.load(main.records[1]), alt.load(alt.records[1]))
    with pytest.raises(ConfigError, match="renderer"):
        render_distance_series(tmp_path / "x", renderer="blender", **args)
    with pytest.raises(ConfigError, match="repeats"):
        render_distance_series(tmp_path / "y", repeats=0, **args)
