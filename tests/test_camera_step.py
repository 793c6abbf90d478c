"""The per-bracket step on simulated brackets of the example room with known truth.

The simulator is the world (cameras at their true poses from the room config, IREDs placed
by the test); the step only knows the calibration files that ``room_calibration`` produced
from other simulated captures.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from space.calibfile import MeasureSettings, read_calibration
from space.camera_step import (
    BACKGROUND_CHANGED,
    NO_ESTIMATE,
    OUTSIDE_FALLOFF,
    CameraStep,
    StepSettings,
    assumed_current_ma,
)
from space.config import BracketConfig, RobotConfig, RoomConfig
from space.errors import CalibrationError
from space.fusion.range_model import default_pattern, distance_from_range
from space.geometry import Pose
from space.messages import Observation, decode, encode, schema_document
from space.offaxis import Falloff
from space.sim import Emitter, SimCamera
from space.spots import BracketError

BRACKET_S = (0.002, 0.009, 0.010, 0.011)


def calibrated(room: RoomConfig) -> tuple[RoomConfig, dict[str, Path]]:
    """The calibrated room and each camera's calibration file."""
    return room, {c.id: c.calibration for c in room.cameras}


def world_camera(room, camera_id: str, seed: int) -> SimCamera:
    """The simulated camera at its true pose in the room (the world, not the calibration)."""
    source = room.camera(camera_id).source
    pose = Pose.look_at(np.asarray(source.position_m), np.asarray(source.look_at_m))
    return SimCamera(source.profile, seed, pose.R_world_from_cam, pose.t_world_from_cam, camera_id)


def render(sim: SimCamera, emitters, exposures_s=BRACKET_S, start_ns: int = 10**12):
    """One bracket of frames, one after another from ``start_ns``."""
    return sim.capture_bracket(emitters, exposures_s, start_ns, full_frame=False)


def process(step: CameraStep, frames):
    return step.process(
        [f.image for f in frames], [f.exposure_s for f in frames], [f.timestamp_ns for f in frames]
    )


def make_step(room, paths, camera_id: str, **kwargs) -> CameraStep:
    camera = room.camera(camera_id)
    return CameraStep(
        camera_id,
        room.room,
        read_calibration(paths[camera_id]),
        camera.bracket,
        5.0,
        calibration_path=str(paths[camera_id]),
        **kwargs,
    )


def facing_emitter(sim: SimCamera, u_px: float, v_px: float, distance_m: float) -> Emitter:
    """An IRED at ``distance_m`` along the true ray of pixel (u, v), pointing at the camera."""
    xy = sim.true_intrinsics.normalise(np.array([[u_px, v_px]]))[0]
    ray = sim.R_world_from_cam @ np.array([xy[0], xy[1], 1.0])
    ray /= np.linalg.norm(ray)
    return Emitter(sim.t_world_from_cam + distance_m * ray, axis=-ray, current_ma=5.0)


# ----------------------------------------------------------------------------- accuracy


def measure_field(room, paths, per_camera: int = 6, repeats: int = 4):
    """IREDs facing the camera at random places in its calibrated field, 2–6 m away; each
    measured by ``repeats`` brackets (after the bracket has adapted to the spot). Returns per
    bracket (relative error, σ / d, centroid error (2,) px, θc) and per place the mean error."""
    rng = np.random.default_rng(20260)
    brackets, means = [], []
    for camera_id, seed in (("cam0", 5101), ("cam2", 5103)):
        sim = world_camera(room, camera_id, seed)
        calibration = read_calibration(paths[camera_id])
        bracket = room.camera(camera_id).bracket
        placed = 0
        while placed < per_camera:
            step = CameraStep(camera_id, room.room, calibration, bracket, 5.0)
            u, v = rng.uniform(50, 1230), rng.uniform(50, 974)
            emitter = facing_emitter(sim, u, v, rng.uniform(2.0, 6.0))
            if render(sim, [emitter], (0.002,))[0].truth[0].theta_c_rad > (
                step.falloff.max_theta_rad - 0.01
            ):
                continue
            errors = []
            for repeat in range(2 * repeats):
                frames = render(sim, [emitter], step.exposures_s, 10**12 + repeat * 10**8)
                truth = frames[0].truth[0]
                (spot,) = process(step, frames).observation.spots
                if spot.distance_m is None:  # saturated: flagged, the next bracket is shorter
                    assert NO_ESTIMATE in spot.flags and "saturated" in spot.flags
                    continue
                error = (spot.distance_m - truth.distance_m) / truth.distance_m
                errors.append(error)
                brackets.append(
                    (
                        error,
                        spot.sigma_m / truth.distance_m,
                        np.subtract((spot.u_px, spot.v_px), truth.pixel_px),
                        truth.theta_c_rad,
                    )
                )
                if len(errors) == repeats:
                    break
            assert len(errors) == repeats
            means.append(float(np.mean(errors)))
            placed += 1
    return brackets, np.array(means)


@pytest.fixture(scope="module")
def field(room_calibration):
    return measure_field(*calibrated(room_calibration))


@pytest.mark.slow
def test_off_axis_corrected_distances_across_the_field_are_unbiased_and_honest(field):
    """After the off-axis correction the errors across the field average out (no bias left),
    each bracket's error is consistent with its σ, and centroids are within 0.05 px RMS."""
    brackets, means = field
    errors = np.array([b[0] for b in brackets])
    z = errors / np.array([b[1] for b in brackets])
    centroid_rms = float(np.sqrt(np.mean([np.sum(np.square(b[2])) for b in brackets])))
    theta = np.array([b[3] for b in brackets])
    print(
        f"{len(means)} places, θc up to {math.degrees(theta.max()):.0f}°: per bracket error "
        f"mean {100 * errors.mean():+.2f} %, RMS {100 * np.sqrt(np.mean(errors**2)):.2f} %, "
        f"σ median {100 * np.median([b[1] for b in brackets]):.2f} %, z RMS "
        f"{np.sqrt(np.mean(z**2)):.2f}; {len(brackets) // len(means)}-bracket means: max "
        f"{100 * np.abs(means).max():.2f} %; centroid RMS {centroid_rms:.4f} px"
    )
    assert theta.max() > math.radians(35)
    assert abs(errors.mean()) <= 0.015
    assert np.sqrt(np.mean(z**2)) < 1.6  # σ is not too small (see the next test for too large)
    assert centroid_rms <= 0.05
    # the off-axis correction leaves no trend with θc
    slope_per_rad = np.polyfit(theta, errors, 1)[0]
    assert abs(slope_per_rad) * (theta.max() - theta.min()) < 0.03


@pytest.mark.slow
def test_distance_error_target_across_the_field(field):
    """The field target: every place's distance within 1.5 % (mean of its brackets), and
    every single bracket within 3 %."""
    brackets, means = field
    assert np.abs(means).max() <= 0.015
    assert max(abs(b[0]) for b in brackets) <= 0.03


@pytest.mark.slow
def test_reported_sigma_matches_the_scatter(field):
    """Distance σ neither too small nor too large: z = error / σ has an RMS near 1."""
    brackets, _ = field
    z = np.array([b[0] / b[1] for b in brackets])
    assert 0.6 < np.sqrt(np.mean(z**2)) < 1.6


@pytest.mark.slow
def test_rays_and_ranges_of_the_robots_ireds(room_calibration):
    """Three IREDs pointing up, as on the robots, measured with the bracket adapted to them:
    each spot's ray passes within 5 mm of its IRED, and its range is the on-axis-equivalent
    one the fusion's range model expects (d / sqrt(P(θe)), datasheet pattern) within 4 σ."""
    room, paths = calibrated(room_calibration)
    sim = world_camera(room, "cam1", 5201)
    step = make_step(room, paths, "cam1")
    emitters = [Emitter(r.position_m(3.0), axis=r.ired_axis, current_ma=5.0) for r in room.robots]
    first = process(step, render(sim, emitters))
    assert first.bracket.suggestion == "shorter"  # one spot saturates at the paper's bracket
    obs = process(step, render(sim, emitters, step.exposures_s)).observation
    assert obs.adapted and len(obs.spots) == len(emitters)
    centre = step.camera.centre_m
    matched = set()
    assert obs.spots, "nothing to check"
    for spot in obs.spots:
        ray = np.asarray(spot.ray_world)
        assert np.linalg.norm(ray) == pytest.approx(1.0, abs=1e-9)
        to_ireds = np.array([e.position_m for e in emitters]) - centre
        misses = np.linalg.norm(to_ireds - np.outer(to_ireds @ ray, ray), axis=1)
        k = int(np.argmin(misses))
        matched.add(k)
        assert misses[k] < 0.005
        assert spot.current_ma == 5.0
        assert spot.distance_m is not None, spot.flags
        distance = distance_from_range(
            np.array([spot.distance_m]), ray[None, :], emitters[k].axis, default_pattern()
        )[0]
        sigma = spot.sigma_m * distance / spot.distance_m
        assert abs(distance - np.linalg.norm(to_ireds[k])) < 4 * sigma
    assert matched == {0, 1, 2}


# ----------------------------------------------------------------------------- messages


@pytest.mark.slow
def test_observations_are_schema_valid_json_with_mid_bracket_time(room_calibration):
    room, paths = calibrated(room_calibration)
    sim = world_camera(room, "cam0", 5301)
    step = make_step(room, paths, "cam0")
    emitters = [Emitter(r.position_m(7.0), current_ma=5.0) for r in room.robots]
    frames = render(sim, emitters, start_ns=5 * 10**9)
    obs = process(step, frames).observation
    payload = encode(obs)
    jsonschema.validate(json.loads(payload), schema_document(Observation))
    assert decode(payload, Observation) == obs
    first = frames[0].timestamp_ns - round(frames[0].exposure_s * 5e8)
    last = frames[-1].timestamp_ns + round(frames[-1].exposure_s * 5e8)
    assert obs.timestamp_ns == (first + last) // 2
    assert obs.sequence == 0 and process(step, frames).observation.sequence == 1
    assert obs.reference_exposure_s == pytest.approx(0.002)
    assert obs.exposures_s == pytest.approx((0.009, 0.010, 0.011))
    assert not obs.adapted


@pytest.mark.slow
def test_no_spot_gives_an_empty_observation(room_calibration):
    room, paths = calibrated(room_calibration)
    sim = world_camera(room, "cam3", 5401)
    step = make_step(room, paths, "cam3")
    off = [Emitter(r.position_m(1.0), on=False) for r in room.robots]
    obs = process(step, render(sim, off)).observation
    assert obs.spots == ()
    jsonschema.validate(json.loads(encode(obs)), schema_document(Observation))


@pytest.mark.slow
def test_saturating_spot_shortens_the_next_brackets_and_the_observation_says_so(
    room_calibration,
):
    room, paths = calibrated(room_calibration)
    sim = world_camera(room, "cam0", 5501)
    step = make_step(room, paths, "cam0")
    near = facing_emitter(sim, 640.0, 512.0, 2.0)
    bright = Emitter(near.position_m, axis=near.axis, current_ma=20.0)
    first = process(step, render(sim, [bright]))
    assert "saturated" in first.observation.spots[0].flags
    assert first.bracket.suggestion == "shorter"
    assert max(first.next_exposures_s[1:]) < 0.011
    assert first.next_exposures_s[0] == 0.002
    second = process(step, render(sim, [bright], first.next_exposures_s))
    assert second.observation.adapted
    assert second.observation.exposures_s == pytest.approx(first.next_exposures_s[1:], rel=1e-3)
    # once no spot is seen, the configured bracket comes back
    gone = process(step, render(sim, [], first.next_exposures_s))
    assert gone.observation.spots == ()
    assert gone.next_exposures_s == (0.002, 0.009, 0.010, 0.011)


@pytest.mark.slow
def test_saturated_reference_is_null_never_nan(room_calibration):
    room, paths = calibrated(room_calibration)
    sim = world_camera(room, "cam0", 5601)
    step = make_step(room, paths, "cam0", settings=StepSettings(adapt=False))
    blinding = facing_emitter(sim, 600.0, 500.0, 0.8)
    blinding = Emitter(blinding.position_m, axis=blinding.axis, current_ma=50.0)
    obs = process(step, render(sim, [blinding])).observation
    spot = obs.spots[0]
    assert spot.distance_m is None and spot.sigma_m is None
    assert {"reference_saturated", NO_ESTIMATE} <= set(spot.flags)
    assert "NaN" not in encode(obs).decode()
    assert not step.adapted


@pytest.mark.slow
def test_spot_beyond_the_calibrated_falloff_has_no_distance(room_calibration):
    room, paths = calibrated(room_calibration)
    sim = world_camera(room, "cam0", 5701)
    calibration = read_calibration(paths["cam0"])
    narrow = calibration.with_(falloff=Falloff(calibration.falloff.coefficients, 0.2))
    step = CameraStep("cam0", room.room, narrow, room.camera("cam0").bracket, 5.0)
    frames = render(sim, [facing_emitter(sim, 1100.0, 850.0, 3.5)])
    spot = process(step, frames).observation.spots[0]
    assert spot.theta_c_rad > 0.2
    assert spot.distance_m is None and {OUTSIDE_FALLOFF, NO_ESTIMATE} <= set(spot.flags)


@pytest.mark.slow
def test_ambient_change_is_removed_or_flagged(room_calibration):
    """Three times the calibration's ambient IR: with the background removed (as calibrated)
    the distance holds; with a calibration that kept the background, the spot is flagged."""
    room, paths = calibrated(room_calibration)
    sim = world_camera(room, "cam0", 5801)
    emitter = facing_emitter(sim, 640.0, 512.0, 4.0)
    calibration = read_calibration(paths["cam0"])
    assert calibration.settings.subtract_background
    kept = calibration.with_(
        settings=MeasureSettings(roi_px=calibration.settings.roi_px, subtract_background=False)
    )
    bracket = room.camera("cam0").bracket
    for scale in (1.0, 3.0):
        frames = [
            sim.capture([emitter], t, 10**12 + k * 10**7, full_frame=False, ambient_scale=scale)
            for k, t in enumerate(BRACKET_S)
        ]
        removed = process(CameraStep("cam0", room.room, calibration, bracket, 5.0), frames)
        spot = removed.observation.spots[0]
        assert BACKGROUND_CHANGED not in spot.flags
        assert spot.distance_m == pytest.approx(frames[0].truth[0].distance_m, rel=0.02)
        flags = process(CameraStep("cam0", room.room, kept, bracket, 5.0), frames)
        assert (BACKGROUND_CHANGED in flags.observation.spots[0].flags) == (scale > 1)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.slow
def test_frames_of_the_wrong_size_are_named(room_calibration):
    room, paths = calibrated(room_calibration)
    step = make_step(room, paths, "cam0")
    small = [np.zeros((480, 640), np.uint8)] * 4
    with pytest.raises(BracketError, match=r"frame 0 is 640x480 px.*1280x1024"):
        step.process(small, BRACKET_S, [0, 1, 2, 3])
    with pytest.raises(BracketError, match="frame 2"):
        good = np.zeros((1024, 1280), np.uint8)
        step.process([good, good, np.zeros((1024, 1280, 3), np.uint8), good], BRACKET_S, [0] * 4)
    with pytest.raises(BracketError, match="dtype float32"):
        step.process([np.zeros((1024, 1280), np.float32)] * 4, BRACKET_S, [0] * 4)


@pytest.mark.slow
def test_calibration_problems_name_the_file_and_section(room_calibration, tmp_path):
    room, paths = calibrated(room_calibration)
    calibration = read_calibration(paths["cam0"])
    bracket = room.camera("cam0").bracket
    for section in ("falloff", "intrinsics", "radiometric"):
        with pytest.raises(CalibrationError, match=rf"cam0\.toml: no \[{section}\]"):
            CameraStep(
                "cam0", room.room, calibration.with_(**{section: None}), bracket, 5.0,
                calibration_path="cam0.toml",
            )  # fmt: skip
    other_reference = BracketConfig(reference_exposure_s=0.004, exposures_s=(0.009,))
    with pytest.raises(CalibrationError, match="t_r = 2 ms, the bracket uses 4 ms"):
        CameraStep("cam0", room.room, calibration, other_reference, 5.0)


def test_assumed_current():
    def robot(name: str, current_ma: float) -> RobotConfig:
        return RobotConfig(name, current_ma, 0.3, "1010")

    assert assumed_current_ma([robot("a", 5.0), robot("b", 5.0)]) == (5.0, "")
    current, note = assumed_current_ma([robot("a", 5.0), robot("b", 7.0), robot("c", 5.0)])
    assert current == 5.0 and "b (7 mA)" in note and "a (" not in note
    current, note = assumed_current_ma([robot("a", 7.0), robot("b", 3.0)])
    assert current == 3.0 and "a (7 mA)" in note
    assert assumed_current_ma([])[0] == 5.0


@pytest.mark.slow
def test_each_spot_carries_its_range_at_every_current_level(room_calibration):
    """An IRED driven at the lower of two levels: the range at that level is its distance
    (the emitter's real response to the current, within the calibration's range of currents),
    the range at the higher level is off by the levels' factor; the bracket says its span."""
    room, paths = calibrated(room_calibration)
    sim = world_camera(room, "cam1", 5102)
    step = make_step(room, paths, "cam1", levels_ma=(5.0, 3.5))
    emitter = dataclasses.replace(facing_emitter(sim, 600.0, 500.0, 3.5), current_ma=3.5)
    errors = []
    for repeat in range(4):
        frames = render(sim, [emitter], step.exposures_s, 10**12 + repeat * 10**8)
        observation = process(step, frames).observation
        (spot,) = observation.spots
        high, low = spot.levels
        assert (high.current_ma, low.current_ma) == (5.0, 3.5)
        assert spot.distance_m == high.distance_m and spot.sigma_slope > 0
        truth = frames[0].truth[0].distance_m
        errors.append((low.distance_m - truth) / truth)
        assert high.distance_m / low.distance_m > 1.15
        first, last = frames[0], frames[-1]
        span = last.timestamp_ns - first.timestamp_ns
        assert span < observation.span_ns < span + 0.012e9
    assert abs(float(np.mean(errors))) < 0.01
    assert decode(encode(observation), Observation) == observation
