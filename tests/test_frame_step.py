"""The per-frame step on simulated frames of the example room: one observation per frame as it
is read out, radiometry from the frames so far, and defined outcomes for frames that come
twice, out of order, or without their bracket's reference frame."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from space.camera_step import make_step
from space.frame_step import FrameStep
from space.messages import Observation, decode, encode, schema_document
from space.sources import SimulatedClock
from space.sources.sim import SimFrameSource

OLD_SCHEMA = "tests/data/schemas-v1/observation.json"


def brackets(room, camera_id: str, count: int, start_ns: int = 3 * 10**9):
    """``count`` brackets of captures of the room's robots, one frame after another."""
    source = SimFrameSource(room, camera_id, clock=SimulatedClock(start_ns))
    source.open()
    exposures = make_step(room, camera_id, adapt=False).exposures_s
    return [[source.capture(t) for t in exposures] for _ in range(count)]


def feed(frames: FrameStep, captures, skip=()):
    sequence, _ = frames.begin()
    return [
        frames.frame(sequence, i, c.image, c.exposure_s, c.timestamp_ns)
        for i, c in enumerate(captures)
        if i not in skip
    ]


@pytest.fixture(scope="module")
def captures(room_calibration):
    return brackets(room_calibration, "cam1", 3)


def test_every_frame_gives_an_observation_at_its_own_time(room_calibration, captures):
    """The reference frame: bearings only; each t_n before the last: a range from itself and
    the reference; the last: the bracket's full estimate, the same as the bracket step's. Each
    message's pixels are its frame's, at its mid-exposure time, within 0.3 px of the truth."""
    frames = FrameStep(make_step(room_calibration, "cam1", adapt=False))
    bracket_step = make_step(room_calibration, "cam1", adapt=False)
    for bracket in captures:
        outcomes = feed(frames, bracket)
        whole = bracket_step.process(
            [c.image for c in bracket], [c.exposure_s for c in bracket],
            [c.timestamp_ns for c in bracket],
        ).observation  # fmt: skip
        assert [o.bracket is not None for o in outcomes] == [False, False, False, True]
        for index, (outcome, capture) in enumerate(zip(outcomes, bracket, strict=True)):
            obs = outcome.observation
            assert obs.per_frame and obs.frame_index == index and obs.frame_count == 4
            assert obs.timestamp_ns == capture.timestamp_ns and obs.sequence == whole.sequence
            assert obs.frame_exposure_s == pytest.approx(capture.exposure_s)
            assert len(obs.spots) == 3
            truth = capture.truth.pixel_px
            for spot in obs.spots:
                miss = np.min(np.linalg.norm(truth - [spot.u_px, spot.v_px], axis=1))
                assert miss < 0.3
                wanted = () if index == 0 else ((0, index) if index < 3 else (0, 1, 2, 3))
                assert spot.range_frames == wanted
                assert spot.distance_m is None or index > 0
                assert spot.model_sigma_px == frames.step.model_sigma_px > 0
            assert index == 0 or any(s.distance_m is not None for s in obs.spots)
            start, end = obs.span_bounds_ns
            assert end == capture.timestamp_ns + round(capture.exposure_s * 5e8)
            first = bracket[0] if index else capture
            assert start == first.timestamp_ns - round(first.exposure_s * 5e8)
            payload = encode(obs)
            assert decode(payload, Observation) == obs
            jsonschema.validate(json.loads(payload), schema_document(Observation))
        assert outcomes[-1].bracket.observation == whole
        last = outcomes[-1].observation.spots
        assert len(last) == len(whole.spots)
        for a in last:  # the same spots; pixels differ by the motion over half a bracket
            b = min(whole.spots, key=lambda s: abs(s.u_px - a.u_px) + abs(s.v_px - a.v_px))
            assert (a.distance_m is None) == (b.distance_m is None) and a.flags == b.flags
            if a.distance_m is not None:
                assert a.distance_m == b.distance_m and a.levels == b.levels
    assert frames.counts == {}


def test_old_readers_accept_per_frame_messages(room_calibration, captures):
    """A per-frame message validates against the observation schema as first published, and
    a 1.1 message (no per-frame fields) still decodes as a bracket's."""
    frames = FrameStep(make_step(room_calibration, "cam1", adapt=False))
    obs = feed(frames, captures[0])[1].observation
    with open(OLD_SCHEMA, encoding="utf-8") as f:
        jsonschema.validate(json.loads(encode(obs)), json.load(f))
    old = json.loads(encode(obs))
    for name in ("frame_index", "frame_count", "frame_exposure_s", "span_start_ns"):
        del old[name]
    for spot in old["spots"]:
        del spot["range_frames"]
    old["schema"] = "space.observation/1.1"
    back = decode(json.dumps(old), Observation)
    assert not back.per_frame and back.spots[0].range_frames == ()


def test_frames_twice_or_out_of_order_are_dropped_and_counted(room_calibration, captures):
    frames = FrameStep(make_step(room_calibration, "cam1", adapt=False))
    sequence, _ = frames.begin()
    c0, c1, c2, _ = captures[0]
    assert frames.frame(sequence, 0, c0.image, c0.exposure_s, c0.timestamp_ns).observation
    assert frames.frame(sequence, 2, c2.image, c2.exposure_s, c2.timestamp_ns).observation
    again = frames.frame(sequence, 2, c2.image, c2.exposure_s, c2.timestamp_ns)
    late = frames.frame(sequence, 1, c1.image, c1.exposure_s, c1.timestamp_ns)
    old = frames.frame(sequence - 1, 3, c1.image, c1.exposure_s, c1.timestamp_ns)
    assert [o.observation for o in (again, late, old)] == [None, None, None]
    assert {o.dropped for o in (again, late, old)} == {"stale_frame"}
    assert frames.counts["stale_frame"] == 3
    # the bracket never got its last frame: abandoned, and the next one starts clean
    outcomes = feed(frames, captures[1])
    assert frames.counts["incomplete_bracket"] == 1
    assert outcomes[-1].bracket is not None and outcomes[-1].observation.sequence == sequence + 1


def test_a_bracket_that_lost_its_reference_gives_bearings_only(room_calibration, captures):
    """No distance against another bracket's reference: the t_n frames of a bracket whose
    reference frame never came carry pixels and rays only, and no full estimate is made."""
    frames = FrameStep(make_step(room_calibration, "cam1", adapt=False))
    feed(frames, captures[0])
    outcomes = feed(frames, captures[1], skip={0})
    assert [o.observation.frame_index for o in outcomes] == [1, 2, 3]
    assert all(o.bracket is None for o in outcomes)
    for outcome in outcomes:
        assert len(outcome.observation.spots) == 3
        assert all(s.distance_m is None and s.range_frames == () for s in outcome.observation.spots)
    assert frames.counts["no_reference"] == 3
    after = feed(frames, captures[2])
    assert after[-1].observation.sequence == outcomes[0].observation.sequence + 1
    assert any(s.distance_m is not None for s in after[1].observation.spots)


def test_a_frame_its_bracket_was_detected_on_is_not_searched_again(room_calibration, captures):
    """The bracket's detection frame (its longest exposure) gives the same spots from the
    bracket's peaks as from a search of its own."""
    from space.spots import measure_frame

    step = make_step(room_calibration, "cam1", adapt=False)
    bracket = captures[0]
    measured = step.measure(
        [c.image for c in bracket], [c.exposure_s for c in bracket],
        [c.timestamp_ns for c in bracket],
    ).bracket  # fmt: skip
    image = bracket[measured.detection_index].image
    options = dict(
        max_spots=step.settings.max_spots, min_signal=step.settings.min_signal,
        settings=step.settings.spots,
    )  # fmt: skip
    searched = measure_frame(image, step.response, **options)
    assert len(searched) == len(measured.peaks) >= 3
    assert measure_frame(image, step.response, detected=measured, **options) == searched
