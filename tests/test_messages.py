"""Message registry: keys, round trips, validation, decode failure reasons, JSON Schema files."""

from __future__ import annotations

import dataclasses
import json
import math
from importlib import resources

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.messages import (
    DECODE_REASONS,
    KEY_MESSAGE_TYPES,
    KEYS,
    SCHEMA_FILES,
    CameraStatus,
    ClockGrant,
    ClockWait,
    FusionStatus,
    MessageError,
    Observation,
    Position,
    Spot,
    TruePosition,
    Truth,
    all_camera_status_key,
    all_clock_waits_key,
    all_observations_key,
    all_positions_key,
    bench_relay_key,
    camera_status_key,
    clock_grant_key,
    clock_wait_key,
    decode,
    encode,
    fusion_status_key,
    generate_schema,
    key_pattern,
    main,
    observations_key,
    parse_key,
    position_key,
    preview_key,
    room_key,
    schema_document,
    schema_text,
    to_json_object,
    truth_key,
)

# ----------------------------------------------------------------------------- builders

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
non_negative = st.floats(min_value=0.0, max_value=1e12, allow_nan=False)
positive = st.floats(min_value=1e-9, max_value=1e6, allow_nan=False)
ids = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,15}", fullmatch=True)
uints = st.integers(min_value=0, max_value=2**63 - 1)
flags = st.lists(st.from_regex(r"[a-z][a-z0-9_]{0,11}", fullmatch=True), max_size=4)


@st.composite
def unit_vectors(draw: st.DrawFn) -> tuple[float, float, float]:
    v = draw(
        st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: math.hypot(*v) > 0.1)
    )
    n = math.hypot(*v)
    return (v[0] / n, v[1] / n, v[2] / n)


@st.composite
def spots(draw: st.DrawFn) -> Spot:
    has_distance = draw(st.booleans())
    return Spot(
        u_px=draw(finite),
        v_px=draw(finite),
        sigma_px=draw(non_negative),
        ray_world=draw(unit_vectors()),
        theta_c_rad=draw(st.floats(0, math.pi, allow_nan=False)),
        slope=draw(finite),
        slope_residual=draw(non_negative),
        distance_m=draw(positive) if has_distance else None,
        sigma_m=draw(non_negative) if has_distance else None,
        current_ma=draw(non_negative),
        flags=tuple(draw(flags)),
    )


observations = st.builds(
    Observation,
    room=ids,
    camera=ids,
    sequence=uints,
    timestamp_ns=uints,
    reference_exposure_s=positive,
    exposures_s=st.lists(positive, min_size=1, max_size=5).map(tuple),
    adapted=st.booleans(),
    spots=st.lists(spots(), max_size=4).map(tuple),
)
camera_statuses = st.builds(
    CameraStatus,
    room=ids,
    camera=ids,
    timestamp_ns=uints,
    state=st.sampled_from(["ok", "retrying", "failed", "stopped"]),
    frames=uints,
    brackets=uints,
    errors=uints,
    last_error=st.none() | st.text(max_size=60),
    source=st.text(max_size=30),
)
vec3 = st.tuples(finite, finite, finite)


@st.composite
def positions(draw: st.DrawFn) -> Position:
    track = draw(st.integers(0, 10_000))
    bound = draw(st.booleans())
    return Position(
        room=draw(ids),
        robot=draw(ids.filter(lambda s: not s.startswith("track-"))) if bound else f"track-{track}",
        track=track,
        timestamp_ns=draw(uints),
        position_m=draw(vec3),
        covariance_m2=draw(st.tuples(vec3, vec3, vec3)),
        velocity_m_s=draw(vec3),
        cameras=tuple(draw(st.lists(ids, max_size=4))),
        identity_bound=bound,
    )


fusion_statuses = st.builds(
    FusionStatus,
    room=ids,
    timestamp_ns=uints,
    observations_per_s=non_negative,
    positions_per_s=non_negative,
    tracks=st.integers(0, 100),
    dropped=st.dictionaries(st.sampled_from((*DECODE_REASONS, "unknown_camera")), uints),
    cameras=st.dictionaries(ids, uints, max_size=4),
    missing_cameras=st.lists(ids, max_size=3).map(tuple),
)
truths = st.builds(
    Truth,
    room=ids,
    timestamp_ns=uints,
    robots=st.lists(st.builds(TruePosition, robot=ids, position_m=vec3), max_size=4)
    .filter(lambda robots: len({r.robot for r in robots}) == len(robots))
    .map(tuple),
)
clock_grants = st.builds(ClockGrant, granted_ns=uints)
clock_waits = st.builds(ClockWait, participant=ids, waiting_ns=st.none() | uints)
any_message = (
    observations
    | camera_statuses
    | positions()
    | fusion_statuses
    | truths
    | clock_grants
    | clock_waits
)


def spot(**changes: object) -> Spot:
    base = dict(
        u_px=640.25,
        v_px=512.5,
        sigma_px=0.02,
        ray_world=(0.0, 0.6, -0.8),
        theta_c_rad=0.31,
        slope=1234.5,
        slope_residual=0.8,
        distance_m=3.2,
        sigma_m=0.01,
        current_ma=5.0,
        flags=("saturated",),
    )
    return Spot(**{**base, **changes})


def observation(**changes: object) -> Observation:
    base = dict(
        room="demo",
        camera="cam0",
        sequence=7,
        timestamp_ns=1_700_000_000_123_456_789,
        reference_exposure_s=0.002,
        exposures_s=(0.009, 0.010, 0.011),
        adapted=False,
        spots=(spot(), spot(u_px=10.0, distance_m=None, sigma_m=None, flags=("no_estimate",))),
    )
    return Observation(**{**base, **changes})


def position(**changes: object) -> Position:
    base = dict(
        room="demo",
        robot="alpha",
        track=3,
        timestamp_ns=5,
        position_m=(1.0, 2.0, 0.3),
        covariance_m2=((1e-6, 0, 0), (0, 1e-6, 0), (0, 0, 4e-6)),
        velocity_m_s=(0.1, 0.0, 0.0),
        cameras=("cam0", "cam2"),
        identity_bound=True,
    )
    return Position(**{**base, **changes})


def wire(msg: object) -> dict:
    return json.loads(encode(msg))


def reason_of(payload: bytes | str, expected: type | None = None) -> str:
    with pytest.raises(MessageError) as info:
        decode(payload.encode() if isinstance(payload, str) else payload, expected)
    assert "\n" not in str(info.value)
    return info.value.reason


# ----------------------------------------------------------------------------- keys


def test_keys_follow_the_registry() -> None:
    assert observations_key("demo", "cam0") == "space/demo/cameras/cam0/observations"
    assert camera_status_key("demo", "cam0") == "space/demo/cameras/cam0/status"
    assert preview_key("demo", "cam0") == "space/demo/cameras/cam0/preview"
    assert position_key("demo", "track-4") == "space/demo/robots/track-4/position"
    assert fusion_status_key("demo") == "space/demo/fusion/status"
    assert all_observations_key("demo") == "space/demo/cameras/*/observations"
    assert all_camera_status_key("demo") == "space/demo/cameras/*/status"
    assert all_positions_key("demo") == "space/demo/robots/*/position"
    assert room_key("demo") == "space/demo/**"
    assert truth_key("demo") == "space/demo/sim/truth"
    assert clock_grant_key("demo") == "space-sim/demo/clock/grant"
    assert clock_wait_key("demo", "cam0") == "space-sim/demo/clock/wait/cam0"
    assert all_clock_waits_key("demo") == "space-sim/demo/clock/wait/*"


def test_keys_refuse_ids_that_would_break_the_key() -> None:
    for bad in ("", "a/b", "*", "cam?", "x#"):
        with pytest.raises(MessageError, match="not a valid id"):
            observations_key("demo", bad)


def test_every_key_of_the_table_parses_back_to_its_kind() -> None:
    for kind, expression in KEYS.items():
        ids = {name: f"x{i}" for i, name in enumerate(("room", "camera", "robot", "participant"))}
        key = expression.format(**ids)
        info = parse_key(key)
        assert info.kind == kind and info.room == "x0"
        assert (info.id is None) == (expression.count("{") == 1)
    assert key_pattern("clock_wait") == "space-sim/<room>/clock/wait/<participant>"
    assert bench_relay_key("demo") == "space/demo/bench/relay"
    with pytest.raises(MessageError, match="not a key of the space registry"):
        parse_key(bench_relay_key("demo"))


def test_parse_key_inverts_the_key_functions() -> None:
    assert parse_key(observations_key("demo", "cam1")) == ("observations", "demo", "cam1")
    assert parse_key(camera_status_key("r", "c")).kind == "camera_status"
    assert parse_key(preview_key("r", "c")).kind == "preview"
    assert parse_key(position_key("r", "bravo")) == ("position", "r", "bravo")
    assert parse_key(fusion_status_key("r")) == ("fusion_status", "r", None)
    assert parse_key(truth_key("r")) == ("truth", "r", None)
    assert parse_key(clock_grant_key("r")) == ("clock_grant", "r", None)
    assert parse_key(clock_wait_key("r", "cam3")) == ("clock_wait", "r", "cam3")
    for bad in (
        "space/demo/cameras/cam0",
        "space/demo/robots/*/position",
        "other/demo/fusion/status",
        "space-sim/demo/sim/truth",
        "space/demo/clock/grant",
        "space-sim/demo/clock/wait/*",
    ):
        with pytest.raises(MessageError):
            parse_key(bad)


# ----------------------------------------------------------------------------- round trips


@settings(max_examples=150, deadline=None)
@given(any_message)
def test_round_trip(msg: object) -> None:
    payload = encode(msg)
    assert isinstance(payload, bytes)
    assert decode(payload) == msg
    assert decode(payload, type(msg)) == msg


@settings(max_examples=60, deadline=None)
@given(any_message)
def test_encoded_messages_validate_against_the_shipped_schema(msg: object) -> None:
    schema = schema_document(type(msg))
    jsonschema.validate(wire(msg), schema, cls=jsonschema.Draft202012Validator)


def test_wire_format_is_plain_json_with_schema_first() -> None:
    obj = wire(observation())
    assert next(iter(obj)) == "schema" and obj["schema"] == "space.observation/1.3"
    assert obj["timestamp_ns"] == 1_700_000_000_123_456_789
    assert obj["spots"][1]["distance_m"] is None
    assert obj["spots"][0]["ray_world"] == [0.0, 0.6, -0.8]
    assert to_json_object(observation()) == obj


def test_numpy_values_are_normalised() -> None:
    msg = position(
        position_m=np.array([1.0, 2.0, 0.3]),
        covariance_m2=np.eye(3) * 1e-6,
        track=np.int64(3),
        timestamp_ns=np.uint64(5),
        identity_bound=np.bool_(True),
        velocity_m_s=np.array([0.1, 0.0, 0.0], dtype=np.float32),
    )
    assert type(msg.position_m[0]) is float and type(msg.track) is int
    assert msg.covariance_m2[2] == (0.0, 0.0, 1e-6)
    assert decode(encode(msg)) == msg


def test_newer_minor_version_with_extra_fields_is_read() -> None:
    obj = wire(position())
    obj["schema"] = "space.position/1.3"
    obj["acceleration_m_s2"] = [0.0, 0.0, 0.0]
    assert decode(json.dumps(obj).encode()) == position()


# ----------------------------------------------------------------------------- refusals


def test_nan_and_inf_are_refused_when_building_and_encoding() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(MessageError) as info:
            position(position_m=(1.0, bad, 0.0))
        assert info.value.reason == "non_finite" and info.value.field == "position_m[1]"
    msg = position()
    object.__setattr__(msg, "velocity_m_s", (math.nan, 0.0, 0.0))  # bypassing validation
    with pytest.raises(MessageError) as info:
        encode(msg)
    assert info.value.reason == "non_finite"


def test_decode_reasons() -> None:
    good = wire(observation())

    def mutated(**changes: object) -> str:
        return json.dumps({**good, **changes})

    assert reason_of(b"{not json") == "malformed_json"
    assert reason_of(b"\xff\xfe") == "malformed_json"
    assert reason_of(b"[1, 2]") == "malformed_json"
    assert reason_of(mutated(schema="space.teleport/1")) == "unknown_schema"
    assert (
        reason_of(json.dumps({k: v for k, v in good.items() if k != "schema"})) == "unknown_schema"
    )
    assert reason_of(encode(observation()), expected=Position) == "unknown_schema"
    assert reason_of(mutated(schema="space.observation/2")) == "unsupported_version"
    assert reason_of(mutated(sequence="7")) == "invalid_field"
    assert reason_of(mutated(sequence=-1)) == "invalid_field"
    assert reason_of(mutated(adapted=1)) == "invalid_field"
    assert reason_of(mutated(exposures_s=[])) == "invalid_field"
    assert (
        reason_of(encode(observation()).replace(b'"slope":1234.5', b'"slope":NaN')) == "non_finite"
    )
    assert (
        reason_of(encode(observation()).replace(b'"slope":1234.5', b'"slope":1e999'))
        == "non_finite"
    )
    assert (
        reason_of(encode(observation()).replace(b'"slope":1234.5', b'"slope":-Infinity'))
        == "non_finite"
    )


def test_what_the_fast_parser_refuses_is_read_as_the_standard_library_reads_it() -> None:
    good = wire(observation())
    huge = decode(json.dumps({**good, "sequence": 2**70}))  # beyond 64-bit integers
    assert huge.sequence == 2**70 and huge == dataclasses.replace(observation(), sequence=2**70)
    assert reason_of(json.dumps({**good, "camera": "cam\ud800"})) == "invalid_field"
    assert decode(json.dumps(good, indent=2)) == observation()  # spaces and newlines


def test_nested_messages_are_written_with_exactly_their_fields() -> None:
    obj = json.loads(encode(observation()))
    assert obj == to_json_object(observation())
    assert list(obj["spots"][0]) == [f.name for f in dataclasses.fields(Spot)]


def test_invalid_fields_are_named_with_their_path() -> None:
    obj = wire(observation())
    obj["spots"][1]["ray_world"] = [0.0, 1.0]
    with pytest.raises(
        MessageError, match=r"space\.observation/1\.3: spots\[1\]\.ray_world: expected 3 numbers"
    ):
        decode(json.dumps(obj).encode())
    obj["spots"][1]["ray_world"] = [0.0, 2.0, 0.0]
    with pytest.raises(MessageError, match=r"spots\[1\]\.ray_world: expected a unit vector"):
        decode(json.dumps(obj).encode())
    del obj["spots"][0]["u_px"]
    with pytest.raises(MessageError, match=r"spots\[0\]\.u_px: missing required field"):
        decode(json.dumps(obj).encode())


def test_shapes_and_consistency_rules() -> None:
    obj = wire(position())
    obj["covariance_m2"] = [[1, 0, 0], [0, 1, 0]]
    assert reason_of(json.dumps(obj)) == "invalid_field"
    obj["covariance_m2"] = [[1, 0, 0], [0, 1, 0], [0, 1]]
    assert reason_of(json.dumps(obj)) == "invalid_field"
    with pytest.raises(MessageError, match="an unbound track is named 'track-3'"):
        position(robot="alpha", identity_bound=False)
    with pytest.raises(MessageError, match="a bound robot has its own id"):
        position(robot="track-3", identity_bound=True)
    with pytest.raises(MessageError, match="sigma_m"):
        spot(distance_m=None)
    with pytest.raises(MessageError, match="state"):
        CameraStatus("demo", "cam0", 1, "sleeping", 0, 0, 0, None, "sim")
    with pytest.raises(MessageError, match=r"dropped\.x"):
        FusionStatus("demo", 1, 0.0, 0.0, 0, {"x": -1}, {}, ())


def test_optional_flags_default_to_none_set() -> None:
    obj = wire(observation())
    del obj["spots"][0]["flags"]
    assert decode(json.dumps(obj).encode()).spots[0].flags == ()


# ----------------------------------------------------------------------------- schema files


@pytest.mark.parametrize("cls", sorted(set(KEY_MESSAGE_TYPES.values()), key=lambda c: c.__name__))
def test_schema_files_and_dataclasses_agree_on_fields(cls: type) -> None:
    schema = schema_document(cls)
    jsonschema.Draft202012Validator.check_schema(schema)
    names = {f.name for f in dataclasses.fields(cls)}
    assert set(schema["properties"]) == names
    required = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING}
    assert set(schema["required"]) == required | {"schema"}
    assert schema["title"] == dataclasses.fields(cls)[-1].default
    nested = {Observation: ("spot", Spot), Truth: ("true_position", TruePosition)}
    if cls in nested:
        name, item = nested[cls]
        item_schema = schema["$defs"][name]
        item_fields = dataclasses.fields(item)
        assert set(item_schema["properties"]) == {f.name for f in item_fields}
        assert set(item_schema["required"]) == {
            f.name for f in item_fields if f.default is dataclasses.MISSING
        }


@pytest.mark.parametrize("name", sorted(SCHEMA_FILES))
def test_shipped_schema_files_are_the_generated_ones(name: str) -> None:
    """Regenerate with ``python -m space.messages --write-schemas space/schemas``."""
    shipped = resources.files("space").joinpath("schemas", SCHEMA_FILES[name]).read_text("utf-8")
    assert shipped == schema_text(name)
    assert schema_document(name) == generate_schema(name)


def test_write_schemas_command_writes_every_file(tmp_path, capsys) -> None:
    assert main(["--write-schemas", str(tmp_path / "out")]) == 0
    written = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert written == sorted(SCHEMA_FILES.values())
    assert len(capsys.readouterr().out.splitlines()) == len(SCHEMA_FILES)
    with pytest.raises(MessageError, match="no schema"):
        generate_schema("space.teleport")


def test_schema_files_reject_what_decode_rejects() -> None:
    schema = schema_document("space.position")
    obj = wire(position())
    for field_name, bad in (("position_m", [1, 2]), ("track", -1), ("identity_bound", "yes")):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**obj, field_name: bad}, schema)
        assert reason_of(json.dumps({**obj, field_name: bad})) == "invalid_field"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**obj, "schema": "space.position/2"}, schema)


# ----------------------------------------------------------------------------- simulated rooms


def test_truth_and_clock_messages_read_as_the_demo_has_always_written_them() -> None:
    truth = decode(
        b'{"schema": "space.truth/1", "room": "demo", "timestamp_ns": 123, "robots": '
        b'[{"robot": "alpha", "position_m": [1.0, 2.0, 0.3]}]}'
    )
    assert truth == Truth("demo", 123, (TruePosition("alpha", (1.0, 2.0, 0.3)),))
    assert truth.positions_m() == {"alpha": (1.0, 2.0, 0.3)}
    assert wire(ClockGrant(42)) == {"schema": "space.sim_grant/1", "granted_ns": 42}
    leaving = {"schema": "space.sim_wait/1", "participant": "cam0", "waiting_ns": None}
    assert wire(ClockWait("cam0", None)) == leaving


def test_malformed_truth_and_clock_messages_are_refused_in_one_line() -> None:
    good = wire(Truth("demo", 1, (TruePosition("a", (1.0, 2.0, 0.3)),)))
    twice = {**good, "robots": good["robots"] * 2}
    short = {**good, "robots": [{"robot": "a", "position_m": [1, 2]}]}
    nameless = {**good, "robots": [{"position_m": [1, 2, 3]}]}
    for obj, where in (
        ({**good, "timestamp_ns": -1}, "timestamp_ns"),
        (twice, "robots"),
        (short, r"robots\[0\]\.position_m"),
        (nameless, r"robots\[0\]\.robot"),
        ({"schema": "space.sim_grant/1", "granted_ns": 1.5}, "granted_ns"),
        ({"schema": "space.sim_wait/1", "participant": "", "waiting_ns": 1}, "participant"),
        ({"schema": "space.sim_wait/1", "participant": "cam0"}, "waiting_ns"),
    ):
        with pytest.raises(MessageError, match=where) as info:
            decode(json.dumps(obj).encode())
        assert "\n" not in str(info.value) and info.value.reason == "invalid_field"
        if obj is not twice:  # "each robot once" is beyond what a JSON Schema says
            with pytest.raises(jsonschema.ValidationError):
                jsonschema.validate(obj, schema_document(obj["schema"].split("/")[0]))
    assert reason_of(encode(ClockGrant(1)), expected=Truth) == "unknown_schema"
