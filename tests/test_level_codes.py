"""Current-level identity codes: the config, the calibration check, the messages, the simulated
IREDs, the decoder and the fusion on synthetic brackets (fast: no images)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from space.calibfile import CameraCalibration
from space.config import EXAMPLE_ROOM, load_room, room_from_dict
from space.errors import ConfigError
from space.fusion.engine import Fusion
from space.fusion.identity import IdentityConfig, IdentityDecoder
from space.fusion.synthetic import NoiseModel, brackets, circle, line, room_cameras
from space.fusion.tracker import Association, Spot, TrackerConfig
from space.levels import check_levels, room_levels_ma, smallest_ratio
from space.messages import LevelRange, Observation, decode, encode, schema_document
from space.messages import Spot as MessageSpot
from space.radiometry import DifferentialModel
from space.sources.sim import SimFrameSource

LEVELS = (5.0, 3.5)
CYCLE_NS = 200_000_000
START_S = 1000.0
CODES = {"r1": "11011101", "r2": "10111011", "r3": "11101110"}


# ----------------------------------------------------------------------------- config


def robot_table(robot_id: str, code: str, **extra) -> dict:
    return {
        "id": robot_id,
        "ired_height_m": 0.3,
        "identity_code": code,
        "identity_levels_ma": list(LEVELS),
        **extra,
    }


def room_dict(robots: list[dict]) -> dict:
    return {
        "room": {"id": "r", "size_m": [6.0, 5.0, 3.0]},
        "zenoh": {"mode": "client", "connect": ["tcp/127.0.0.1:7447"]},
        "cameras": [{"id": "cam0", "source": {"kind": "opencv"}}],
        "robots": robots,
    }


def load(robots: list[dict], tmp_path: Path):
    return room_from_dict(room_dict(robots), tmp_path / "room.toml")


def test_level_code_reads_and_drives_each_bit_at_its_level(tmp_path):
    room = load([robot_table("a", "10"), robot_table("b", "01")], tmp_path)
    a = room.robots[0]
    assert a.identity_levels_ma == LEVELS and a.current_ma == 5.0
    assert a.current_at_ma(0, CYCLE_NS) == 5.0
    assert a.current_at_ma(CYCLE_NS, CYCLE_NS) == 3.5
    assert a.ired_on(CYCLE_NS, CYCLE_NS)  # never dark
    assert room_levels_ma(room.robots) == LEVELS


def test_example_room_uses_level_codes():
    room = load_room(EXAMPLE_ROOM)
    assert {r.identity_levels_ma for r in room.robots} == {LEVELS}


def test_on_off_codes_stay_available(tmp_path):
    table = {"id": "a", "current_ma": 5.0, "ired_height_m": 0.3, "identity_code": "10"}
    robot = load([table], tmp_path).robots[0]
    assert robot.identity_levels_ma is None
    assert robot.current_at_ma(CYCLE_NS, CYCLE_NS) == 0.0
    assert not robot.ired_on(CYCLE_NS, CYCLE_NS)


@pytest.mark.parametrize(
    ("robots", "message"),
    [
        ([robot_table("a", "10", identity_levels_ma=[3.5, 5.0])], "must be above the second"),
        ([robot_table("a", "10", current_ma=4.0)], "differs from identity_levels_ma"),
        ([robot_table("a", "10", identity_levels_ma=[5.0])], "expected 2 values"),
        ([robot_table("a", "10"), robot_table("b", "10")], "robots 'a' and 'b' both have"),
        (
            [
                robot_table("a", "10"),
                {"id": "b", "current_ma": 5.0, "ired_height_m": 0.3, "identity_code": "01"},
            ],
            "share one identity scheme",
        ),
    ],
)
def test_bad_level_codes_are_one_line_naming_the_robots(tmp_path, robots, message):
    with pytest.raises(ConfigError) as error:
        load(robots, tmp_path)
    text = str(error.value)
    assert message in text and "\n" not in text and "robots[" in text


# ----------------------------------------------------------------------------- calibration


def calibration(currents_ma=(3.0, 5.0, 7.0), rel_model_sigma=0.0095) -> CameraCalibration:
    model = room_cameras()[0]
    radiometric = DifferentialModel(
        k=np.array([1.48, -0.70, 1e-4, -3e-3]),
        covariance=np.zeros((4, 4)),
        reference_exposure_s=0.002,
        rel_model_sigma=rel_model_sigma,
    )
    return CameraCalibration(
        camera="cam0",
        intrinsics=model.intrinsics,
        extrinsics=model.pose,
        radiometric=radiometric,
        radiometric_info={"currents_ma": list(currents_ma), "distances_m": [2.5, 6.0]},
    )


def test_levels_too_close_say_the_smallest_ratio_the_room_supports(tmp_path):
    room = load([robot_table("a", "10", identity_levels_ma=[5.0, 4.9]), robot_table("b", "01",
                 identity_levels_ma=[5.0, 4.9])], tmp_path)  # fmt: skip
    cal = calibration()
    with pytest.raises(ConfigError) as error:
        check_levels(room, [("cam0", "cam0.toml", cal)])
    text = str(error.value)
    assert "robots a, b" in text and "too close" in text and "cam0.toml" in text
    needed = float(text.split("supports ratios from ")[1].split(" ")[0])
    assert 1.05 < needed < 1.4
    assert needed == pytest.approx(smallest_ratio(cal, 5.0, 8.0), rel=0.05)
    room_ok = load([robot_table("a", "10"), robot_table("b", "01")], tmp_path)
    check_levels(room_ok, [("cam0", "cam0.toml", cal)])  # 5.0 / 3.5 = 1.43 passes


def test_a_level_outside_the_calibrated_currents_is_refused(tmp_path):
    room = load([robot_table("a", "10", identity_levels_ma=[5.0, 2.0])], tmp_path)
    with pytest.raises(ConfigError, match=r"2 mA is outside the currents cam0.toml was cali"):
        check_levels(room, [("cam0", "cam0.toml", calibration())])


# ----------------------------------------------------------------------------- messages


def level_spot(**extra) -> MessageSpot:
    return MessageSpot(
        u_px=10.0, v_px=20.0, sigma_px=0.1, ray_world=(0.0, 0.0, 1.0), theta_c_rad=0.1,
        slope=3.0, slope_residual=0.0, distance_m=4.0, sigma_m=0.01, current_ma=5.0, **extra,
    )  # fmt: skip


def observation(spots) -> Observation:
    return Observation(
        room="r",
        camera="cam0",
        sequence=0,
        timestamp_ns=10,
        reference_exposure_s=0.002,
        exposures_s=(0.01,),
        adapted=False,
        spots=tuple(spots),
        span_ns=70,
    )


def test_observations_carry_level_ranges_and_old_readers_still_match():
    levels = (LevelRange(5.0, 4.0, 0.01), LevelRange(3.5, 3.3, 0.01))
    obs = observation([level_spot(sigma_slope=0.02, levels=levels)])
    assert obs.schema == "space.observation/1.3"
    back = decode(encode(obs), Observation)
    assert back.spots[0].levels == levels and back.span_ns == 70
    jsonschema.validate(
        json.loads(encode(obs)),
        schema_document("space.observation"),
        cls=jsonschema.Draft202012Validator,
    )
    old = json.loads(encode(observation([level_spot()])))
    old["schema"] = "space.observation/1"
    for key in ("span_ns",):
        old.pop(key)
    for spot in old["spots"]:
        spot.pop("levels"), spot.pop("sigma_slope")
    plain = decode(json.dumps(old), Observation)
    assert plain.spots[0].levels == () and plain.span_ns is None


def test_a_level_range_with_half_a_value_is_refused():
    with pytest.raises(Exception, match="null exactly when"):
        LevelRange(3.5, 3.0, None)


# ----------------------------------------------------------------------------- simulator


def test_the_simulated_ireds_follow_their_level_codes():
    room = load_room(EXAMPLE_ROOM)
    source = SimFrameSource(room, "cam0")
    for slot in range(8):
        t_ns = slot * room.fusion.identity_cycle_ns + 10**8
        for emitter, robot in zip(source.emitters(t_ns), room.robots, strict=True):
            assert emitter.on
            bit = robot.identity_code[slot]
            assert emitter.current_ma == (5.0 if bit == "1" else 3.5)


# ----------------------------------------------------------------------------- decoder


def level_association(track_id, t_ns, decided, log_range, camera="cam0"):
    return Association(camera, t_ns, (track_id,), (), (), (),
                       ((track_id, decided, log_range, math.log(LEVELS_Q)),))  # fmt: skip


LEVELS_Q = math.sqrt(1.48 * 5.0 - 0.7) / math.sqrt(1.48 * 3.5 - 0.7)


def feed_levels(decoder, code, slots, *, geometry, track_id=3, first_slot=5000):
    """Level evidence of one track following ``code``: the geometry's decision per bracket,
    or (``geometry`` False) only the brightness, a slow drift on top. Returns the slot of
    binding (None: never)."""
    for n in range(first_slot, first_slot + slots):
        level = 0 if code[n % len(code)] == "1" else 1
        for k in range(5):
            t = n * CYCLE_NS + int((k + 0.5) / 5 * CYCLE_NS)
            log_range = math.log(4.0 + 0.002 * n) + (math.log(LEVELS_Q) if level else 0.0)
            if decoder.observe(level_association(track_id, t, level if geometry else -1,
                                                 log_range)):  # fmt: skip
                return n
    return None


@pytest.mark.parametrize("geometry", [True, False])
def test_level_codes_bind_within_a_period_plus_the_bind_cycles(geometry):
    decoder = IdentityDecoder(CODES, IdentityConfig(identity_bind_cycles=8), levels=True)
    bound = feed_levels(decoder, CODES["r3"], 40, geometry=geometry)
    assert bound is not None and bound - 5000 <= 8 + 8
    assert decoder.robot_of(3) == "r3"
    slot = 5000 + 20
    levels = decoder.level_of(np.array([3, 4]), slot * CYCLE_NS)
    assert levels == [0 if CODES["r3"][slot % 8] == "1" else 1, None]
    assert not decoder.known_off(np.array([3]), (5000 + 3) * CYCLE_NS).any()


def test_an_unchanging_brightness_never_binds():
    decoder = IdentityDecoder(CODES, levels=True)
    assert feed_levels(decoder, "11111111", 40, geometry=False) is None


# ----------------------------------------------------------------------------- fusion


NOISE = NoiseModel(range_sigma_fraction=0.003)


def level_stream(cameras, duration_s, seed, *, noise=NOISE):
    """Synthetic brackets of three robots (two crossing) with level ranges: the true level's
    range scaled by the levels' range factor for the other."""
    trajectories = {
        "r1": circle((3.0, 2.5), 1.5, 20.0, 0.3, phase_rad=-0.75),
        "r2": line((3.03, 0.3, 0.25), (3.03, 4.7, 0.25), 20.0),
        "r3": circle((3.0, 2.5), 0.8, 15.0, 0.45),
    }
    stream = brackets(cameras, trajectories, duration_s=duration_s, rng=np.random.default_rng(seed),
                      noise=noise, start_s=START_S)  # fmt: skip
    out = []
    for b in stream:
        spots = []
        for spot, robot in zip(b.spots, b.truth_robot, strict=True):
            bit = CODES[robot][(b.timestamp_ns // CYCLE_NS) % 8] == "1"
            r, s = spot.range_m, spot.sigma_range_m
            factor = LEVELS_Q if bit else 1 / LEVELS_Q  # the other level's range
            ranges = (
                ((r, s), (r / factor, s / factor)) if bit else ((r / factor, s / factor), (r, s))
            )
            spots.append(dataclasses.replace(spot, range_m=None, sigma_range_m=None,
                                             level_ranges=ranges))  # fmt: skip
        out.append((b, spots))
    return out, trajectories


def run_fusion(cameras, duration_s, seed=1):
    fusion = Fusion(cameras, CODES, tracker=TrackerConfig(), identity=IdentityConfig(),
                    levels=True)  # fmt: skip
    stream, trajectories = level_stream(cameras, duration_s, seed)
    errors, swaps, first = [], 0, {}
    for b, spots in stream:
        for e in fusion.update(b.camera_id, b.timestamp_ns, spots, 32_000_000):
            if e.robot_id is None:
                continue
            t = b.timestamp_ns / 1e9 - START_S
            truth = {r: f(np.array([t]))[0] for r, f in trajectories.items()}
            nearest = min(truth, key=lambda r: np.linalg.norm(truth[r] - e.position_m))
            swaps += nearest != e.robot_id
            first.setdefault(e.robot_id, t)
            errors.append(np.linalg.norm(truth[e.robot_id] - e.position_m))
    return np.array(errors), swaps, first


def test_level_codes_bind_every_robot_without_swaps_with_four_cameras():
    errors, swaps, first = run_fusion(room_cameras(), 6.0)
    assert swaps == 0 and set(first) == set(CODES)
    assert max(first.values()) <= (8 + 8) * 0.2 + 0.2
    assert np.sqrt(np.mean(errors**2)) < 0.002


def test_one_camera_binds_from_brightness_and_ranges_with_the_decoded_level():
    camera = room_cameras()[0]
    errors, swaps, first = run_fusion([camera], 8.0, seed=2)
    assert swaps == 0 and first
    distance = np.linalg.norm(camera.centre_m - np.array([3.0, 2.5, 0.3]))
    assert np.sqrt(np.mean(errors[len(errors) // 3 :] ** 2)) / distance < 0.01


def test_brackets_across_a_slot_boundary_are_not_clear():
    fusion = Fusion(room_cameras(), CODES, levels=True)
    assert fusion.levels_clear(100_000_000, 70_000_000)
    assert not fusion.levels_clear(190_000_000, 70_000_000)
    assert not fusion.levels_clear(205_000_000, None)  # assumed half span LEVEL_GUARD_S


def test_spots_without_levels_still_work_in_a_level_room():
    fusion = Fusion(room_cameras(), CODES, levels=True)
    fusion.update(room_cameras()[0].id, 10**12, [Spot(np.array([600.0, 500.0]), 0.2, 4.0, 0.02)])
