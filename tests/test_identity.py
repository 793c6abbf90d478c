"""Identity: decoding IRED codes from association evidence, never swapping bound robots."""

import numpy as np
import pytest

from space.fusion.engine import Fusion
from space.fusion.errors import FusionError
from space.fusion.identity import IdentityConfig, IdentityDecoder, longest_off_s
from space.fusion.synthetic import NoiseModel, brackets, circle, line, room_cameras
from space.fusion.tracker import Association, TrackerConfig

CAMERAS = room_cameras()
CODES = {"r1": "11011101", "r2": "10111011", "r3": "11101110"}
CYCLE_NS = 200_000_000
START_S = 1000.0


def feed(
    decoder,
    code,
    slots,
    *,
    track_id=7,
    cameras=4,
    brackets_per_slot=5,
    miss=0.0,
    rng=None,
    first_slot=5000,
):
    """Evidence of one track whose IRED follows ``code`` for ``slots`` slots; returns the slot
    at which it got bound (None if never)."""
    rng = rng or np.random.default_rng(0)
    for n in range(first_slot, first_slot + slots):
        lit = code[n % len(code)] == "1"
        for k in range(brackets_per_slot * cameras):
            t = n * CYCLE_NS + int((k + 0.5) / (brackets_per_slot * cameras) * CYCLE_NS)
            seen = lit and rng.random() >= miss
            association = Association(
                "cam", t, (track_id,) if seen else (), () if seen else (track_id,), (), ()
            )
            if decoder.observe(association):
                return n
    return None


def test_clean_evidence_binds_after_one_code_period():
    decoder = IdentityDecoder(CODES)
    assert decoder.name(7) == "track-7"
    bound_at = feed(decoder, CODES["r2"], 30)
    assert bound_at is not None and bound_at - 5000 <= 9
    assert decoder.robot_of(7) == "r2"
    assert decoder.name(7) == "r2"


def test_missed_detections_are_tolerated():
    decoder = IdentityDecoder(CODES)
    assert feed(decoder, CODES["r3"], 40, miss=0.6, rng=np.random.default_rng(1)) is not None
    assert decoder.robot_of(7) == "r3"


def test_a_pattern_matching_no_code_is_not_bound():
    decoder = IdentityDecoder(CODES)
    assert feed(decoder, "10101010", 64) is None  # mismatches every code in several slots
    assert feed(decoder, "11111111", 64, track_id=8) is None  # clutter that never blinks
    assert decoder.bindings == {}


def test_a_robot_binds_to_one_track_only():
    decoder = IdentityDecoder(CODES)
    feed(decoder, CODES["r1"], 20, track_id=1)
    assert feed(decoder, CODES["r1"], 20, track_id=2, first_slot=5020) is None
    assert decoder.bindings == {1: "r1"}
    decoder.forget(1)  # the first track died: the robot can bind again
    assert feed(decoder, CODES["r1"], 20, track_id=2, first_slot=5040) is not None
    assert decoder.bindings == {2: "r1"}


def test_known_off_follows_the_bound_code_away_from_slot_edges():
    decoder = IdentityDecoder(CODES, IdentityConfig(guard_s=0.02))
    feed(decoder, CODES["r1"], 20, track_id=3)
    ids = np.array([3, 4])
    for n in range(16, 24):
        middle = n * CYCLE_NS + CYCLE_NS // 2
        off = CODES["r1"][n % 8] == "0"
        assert decoder.known_off(ids, middle).tolist() == [off, False]
        assert decoder.known_off(ids, n * CYCLE_NS + 5_000_000).tolist() == [False, False]


def test_codes_must_be_distinguishable():
    with pytest.raises(FusionError, match="differ in 1 slot"):
        IdentityDecoder({"a": "1101", "b": "1111"})
    with pytest.raises(FusionError, match="0s and 1s"):
        IdentityDecoder({"a": "11x1"})
    with pytest.raises(FusionError, match="at least one 1"):
        IdentityDecoder({"a": "0000"})
    assert longest_off_s("10011101", 0.2) == pytest.approx(0.4)
    assert longest_off_s("01111110", 0.2) == pytest.approx(0.4)  # wraps round
    with pytest.raises(FusionError, match="dark for"):
        Fusion(CAMERAS, {"a": "1000000001"}, tracker=TrackerConfig(track_timeout_s=1.0))


def crossing(seed):
    """r1 and r2 pass 8 cm apart at the same height; r3 circles round them."""
    trajectories = {
        "r1": line((1.5, 2.54, 0.3), (4.5, 2.54, 0.3), 5.0, depart_s=3.0),
        "r2": line((4.5, 2.46, 0.3), (1.5, 2.46, 0.3), 5.0, depart_s=3.0),
        "r3": circle((3.0, 2.5), 1.9, 25.0, 0.35),
    }
    # Spots only from two cameras, with pixel noise and missed detections.
    stream = brackets(
        CAMERAS[:2],
        trajectories,
        duration_s=10.0,
        rng=np.random.default_rng(seed),
        noise=NoiseModel(sigma_px=0.15, miss_probability=0.1),
        codes=CODES,
        start_s=START_S,
    )
    return trajectories, stream


@pytest.mark.parametrize("seed", [11, 12])
def test_crossing_robots_are_identified_and_never_swapped(seed):
    trajectories, stream = crossing(seed)
    fusion = Fusion(CAMERAS, CODES)
    names_of_robot, errors = {}, []
    closest_ns = None
    assert stream, "nothing to check"
    for bracket in stream:
        for estimate in fusion.update(bracket.camera_id, bracket.timestamp_ns, bracket.spots):
            if not estimate.bound:
                assert estimate.name == f"track-{estimate.track_id}"
                continue
            t = np.array([estimate.timestamp_ns * 1e-9 - START_S])
            truth = {name: path(t)[0] for name, path in trajectories.items()}
            error = np.linalg.norm(estimate.position_m - truth[estimate.robot_id])
            others = [
                np.linalg.norm(estimate.position_m - p)
                for name, p in truth.items()
                if name != estimate.robot_id
            ]
            errors.append(error)
            assert error < 0.06, (estimate.name, t, error)
            assert error < min(others)  # bound to the robot it is on, not its neighbour
            names_of_robot.setdefault(estimate.robot_id, set()).add(estimate.track_id)
            if np.linalg.norm(truth["r1"] - truth["r2"]) < 0.1:
                closest_ns = estimate.timestamp_ns
    assert closest_ns is not None  # the robots were published while within 10 cm
    assert sorted(names_of_robot) == ["r1", "r2", "r3"]
    assert all(len(tracks) == 1 for tracks in names_of_robot.values())
    assert np.sqrt(np.mean(np.square(errors))) < 0.01
    final = {e.name: e for e in fusion.estimates()}
    assert set(final) == {"r1", "r2", "r3"}


def test_tracks_coast_through_off_slots():
    """A robot seen by one camera only, IRED off for one slot in four: its track survives."""
    trajectories = {"r1": circle((3.0, 2.5), 1.0, 20.0, 0.3)}
    codes = {"r1": "1101"}
    stream = brackets(
        CAMERAS[:1],
        trajectories,
        duration_s=6.0,
        rng=np.random.default_rng(13),
        codes=codes,
        start_s=START_S,
    )
    fusion = Fusion(CAMERAS, codes, tracker=TrackerConfig(track_timeout_s=0.5))
    dark_brackets = 0
    assert stream, "nothing to check"
    for bracket in stream:
        fusion.update(bracket.camera_id, bracket.timestamp_ns, bracket.spots)
        dark_brackets += not bracket.spots
        if bracket.timestamp_ns * 1e-9 - START_S > 1.0:
            assert len(fusion.tracker.estimates()) == 1
    assert dark_brackets > 20
    assert fusion.identity.bindings == {1: "r1"}
