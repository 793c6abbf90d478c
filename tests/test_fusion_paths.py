"""The fusion node's fast paths give exactly what the general ones give: positions built from
the fusion's own numbers (:func:`space.messages.fused_position`) and ranges predicted in plain
floats (:func:`space.fusion.range_model.predict_ranges`)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from space.fusion.range_model import predict_range, predict_ranges
from space.messages import MessageError, Observation, Position, decode, encode, fused_position
from space.offaxis import EmitterPattern

COV = [[1e-6, 2e-7, 0.0], [2e-7, 2e-6, 1e-8], [0.0, 1e-8, 3e-6]]
ARGS = dict(
    room="hall",
    robot="alpha",
    track=7,
    timestamp_ns=1_700_000_000_000_000_000,
    position_m=[1.5, 2.25, 0.3],
    covariance_m2=COV,
    velocity_m_s=[0.1, -0.2, 0.0],
    cameras=("cam00", "cam03"),
    identity_bound=True,
    velocity_covariance_m2_s2=[[1e-3, 0.0, 0.0], [0.0, 1e-3, 0.0], [0.0, 0.0, 1e-4]],
)


@pytest.mark.parametrize(
    "changes",
    [{}, {"velocity_covariance_m2_s2": None}, {"robot": "track-7", "identity_bound": False}],
)
def test_a_fused_position_is_the_message_the_constructor_makes(changes):
    args = {**ARGS, **changes}
    fast, slow = fused_position(**args), Position(**args)
    assert fast == slow
    assert encode(fast) == encode(slow)
    assert decode(encode(fast), Position) == slow
    assert type(fast.position_m) is tuple and type(fast.covariance_m2[0]) is tuple


@pytest.mark.parametrize(
    "changes",
    [
        {"position_m": [1.0, math.nan, 0.3]},
        {"covariance_m2": [[math.inf, 0, 0], [0, 1, 0], [0, 0, 1]]},
        {"velocity_m_s": [0.1, 0.2]},
        {"robot": "track-7"},  # bound, yet named as a track
        {"identity_bound": False},  # unbound, yet named as a robot
        {"track": -1},
        {"cameras": ("cam 0",)},
        {"room": ""},
    ],
)
def test_a_fused_position_refuses_what_the_constructor_refuses_the_same_way(changes):
    args = {**ARGS, **changes}
    with pytest.raises(MessageError) as slow:
        Position(**args)
    with pytest.raises(MessageError) as fast:
        fused_position(**args)
    assert (fast.value.reason, fast.value.field, str(fast.value)) == (
        slow.value.reason,
        slow.value.field,
        str(slow.value),
    )


@pytest.mark.parametrize("pattern", [EmitterPattern(1.0), EmitterPattern(2.7), None])
def test_ranges_in_plain_floats_are_the_arrays_ones(pattern):
    rng = np.random.default_rng(3)
    points = rng.uniform([0, 0, 0], [20, 15, 4], (40, 3))
    points[0] = [5.0, 5.0, 4.5]  # above the IRED's horizon: the clamped angle
    centre, axis = np.array([10.0, 0.2, 3.8]), np.array([0.0, 0.0, 1.0])
    expected, _ = predict_range(points, centre, axis, pattern)
    got = predict_ranges(points.tolist(), centre.tolist(), axis.tolist(), pattern)
    np.testing.assert_allclose(got, expected, rtol=1e-13)


def test_ranges_of_another_pattern_go_through_the_arrays():
    def pattern(theta):
        return np.cos(theta) ** 3

    points = np.array([[1.0, 2.0, 0.3], [4.0, 1.0, 0.2]])
    centre, axis = np.array([0.0, 0.0, 3.0]), np.array([0.0, 0.0, 1.0])
    expected, _ = predict_range(points, centre, axis, pattern)
    got = predict_ranges(points.tolist(), centre.tolist(), axis.tolist(), pattern)
    assert got == expected.tolist()


SPOT = {
    "u_px": 631.59,
    "v_px": 243.34,
    "sigma_px": 0.1,
    "ray_world": [-0.6, 0.0, -0.8],
    "theta_c_rad": 0.28,
    "slope": 120.5,
    "slope_residual": 0.25,
    "distance_m": 3.9,
    "sigma_m": 0.039,
    "current_ma": 5.0,
    "flags": [],
    "sigma_slope": None,
    "levels": [
        {"current_ma": 5.0, "distance_m": 4.66, "sigma_m": 0.0466},
        {"current_ma": 3.5, "distance_m": None, "sigma_m": None},
    ],
    "range_frames": [0, 1, 2, 3],
}


def _observation(**spot_changes) -> dict:
    spot = {k: v for k, v in {**SPOT, **spot_changes}.items() if v is not _ABSENT}
    return {
        "schema": "space.observation/1.2",
        "room": "hall",
        "camera": "cam14",
        "sequence": 6,
        "timestamp_ns": 1000249080524,
        "reference_exposure_s": 0.002,
        "exposures_s": [0.009, 0.01, 0.011],
        "adapted": False,
        "spots": [spot, dict(SPOT, u_px=12.5)],
    }


_ABSENT = object()


def _both_ways(obj: dict):
    """decode's answer for ``obj`` with the one-pass spot reader and without it."""
    import space.messages as messages

    payload = json.dumps(obj).encode()
    answers = []
    for reader in (messages._fast_spot, lambda data: None):
        check = messages._objects(messages.Spot, "an array of spots", reader)
        checks = {**messages.Observation._checks, "spots": check}
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(messages.Observation, "_checks", checks)
            try:
                answers.append(messages._decode_checked(payload, messages.Observation))
            except MessageError as error:
                answers.append((error.reason, error.field, str(error)))
    return answers


SPOT_CHANGES = [
    {},
    {"flags": ["saturated", "crowded"]},
    {"sigma_slope": 3.5, "levels": [], "range_frames": []},
    {"distance_m": None, "sigma_m": None},
    {"flags": _ABSENT, "levels": _ABSENT, "range_frames": _ABSENT, "sigma_slope": _ABSENT},
    {"slope": 0, "current_ma": 5},  # integers: the long way, to the same floats
    {"range_frames": [0.0, 1.0]},
    {"extra_field_of_a_later_version": [1, 2]},
    # refused, with the same error either way
    {"u_px": float("nan")},
    {"ray_world": [1.0, 0.0, 0.1]},
    {"ray_world": [1.0, 0.0]},
    {"sigma_px": -0.1},
    {"distance_m": 0.0},
    {"distance_m": 3.0, "sigma_m": None},
    {"flags": ["Bad flag"]},
    {"levels": [{"current_ma": 0.0, "distance_m": 1.0, "sigma_m": 0.1}]},
    {"levels": [{"current_ma": 5.0, "distance_m": 1.0}]},
    {"range_frames": [-1]},
    {"range_frames": [True]},
    {"theta_c_rad": "0.3"},
    {"current_ma": _ABSENT},
    {"flags": None},  # null, "" or {} where a list is due: refused, not read as empty
    {"levels": None},
    {"range_frames": None},
    {"flags": ""},
    {"levels": {}},
]


@pytest.mark.parametrize("changes", SPOT_CHANGES)
def test_spots_read_in_one_pass_are_those_the_field_checks_read(changes):
    fast, slow = _both_ways(_observation(**changes))
    assert fast == slow


def _typed_and_checked(payload: bytes):
    """The typed reader's observation (None: it left it to the checks) and the checks' answer
    (the observation, or the error's reason, field and text)."""
    import space.messages as messages

    try:
        checked = messages._decode_checked(payload, messages.Observation)
    except MessageError as error:
        checked = (error.reason, error.field, str(error))
    return messages._read_observation(payload), checked


def _same_message(typed, checked) -> None:
    """The typed reader gave nothing, or exactly what the checks gave, type for type."""
    if typed is None:
        return
    assert isinstance(checked, Observation), f"the checks refused what was read: {checked}"
    assert typed == checked and encode(typed) == encode(checked)
    assert [type(v) for v in typed.__dict__.values()] == [
        type(checked.__dict__[k]) for k in typed.__dict__
    ]


TOP_CHANGES = [
    {},
    {"schema": "space.observation/1"},
    {"schema": "space.observation/1.9", "a_field_of_a_later_version": {"x": [1, None]}},
    {"span_ns": 40_000_000, "frame_index": 1, "frame_count": 4, "frame_exposure_s": 0.009},
    {"span_start_ns": 1000249000000, "span_ns": 20_000_000},
    {"reference_exposure_s": 2},  # an integer: the same float
    {"exposures_s": [9, 10, 11]},
    # refused by the checks; the typed reader leaves them to them
    {"schema": "space.observation/2"},
    {"schema": "space.position/1"},
    {"schema": 7},
    {"room": "bad room"},
    {"camera": ""},
    {"sequence": -1},
    {"sequence": 6.0},  # a float with an integral value: the checks take it, the long way
    {"sequence": True},
    {"timestamp_ns": 2**70},
    {"reference_exposure_s": 0.0},
    {"exposures_s": []},
    {"exposures_s": [0.009, -0.01]},
    {"adapted": 1},
    {"frame_index": 4, "frame_count": 4},
    {"frame_count": 4},
    {"span_ns": None, "frame_exposure_s": -0.1, "frame_index": 0, "frame_count": 2},
    {"spots": "none"},
    {"spots": [None]},
]


# Read by the checks alone: an integral float for an integer, an integer beyond 64 bits (which
# the checks' parser reads as a float).
LONG_WAY = [{"sequence": 6.0}, {"timestamp_ns": 2**70}]


@pytest.mark.parametrize("changes", TOP_CHANGES)
def test_the_typed_reader_reads_observations_as_the_checks_do(changes):
    obj = {k: v for k, v in {**_observation(), **changes}.items() if v is not _ABSENT}
    typed, checked = _typed_and_checked(json.dumps(obj).encode())
    _same_message(typed, checked)
    if isinstance(checked, Observation) and changes not in LONG_WAY:
        assert typed is not None  # the usual forms go the typed way


@pytest.mark.parametrize("changes", SPOT_CHANGES)
def test_the_typed_reader_reads_spots_as_the_checks_do(changes):
    obj = _observation(**changes)
    text = json.dumps(obj)  # NaN written as the standard library writes it
    typed, checked = _typed_and_checked(text.encode())
    _same_message(typed, checked)


def test_the_typed_reader_takes_what_json_text_can_hold_as_the_checks_do():
    base = json.dumps(_observation())
    for text in (
        base.replace('"u_px": 631.59', '"u_px": 1e999'),  # out of range: the checks say why
        base.replace('"u_px": 631.59', '"u_px": 631.59, "u_px": 7.25'),  # the last one counts
        base.replace('"sequence": 6', '"sequence": 123456789012345678901234567890'),
        base + " ",
        base + " x",
        base.replace('"room": "hall"', '"room": "h\u0061ll"'),
    ):
        typed, checked = _typed_and_checked(text.encode())
        _same_message(typed, checked)
    with pytest.raises(MessageError, match="non_finite"):
        decode(base.replace('"u_px": 631.59', '"u_px": 1e999'), Observation)


def test_the_usual_spot_is_read_in_one_pass():
    import space.messages as messages

    for spot in (SPOT, dict(SPOT, flags=["saturated"], distance_m=None, sigma_m=None)):
        fast = messages._fast_spot(json.loads(json.dumps(spot)))
        assert fast is not None
        assert fast == messages._build(messages.Spot, spot)
    assert messages._fast_spot(dict(SPOT, slope=0)) is None  # an integer: the field checks


def test_a_fused_position_with_an_unhashable_camera_is_refused_in_one_line():
    with pytest.raises(MessageError, match="cameras"):
        fused_position(**{**ARGS, "cameras": (["cam0"],)})
