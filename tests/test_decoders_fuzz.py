"""Every decoder a user's input reaches (messages, room configurations, calibration files, frame
folders, recordings), fed what hypothesis makes up: only the typed, one-line error escapes."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from space.calibfile import read_calibration, write_calibration
from space.config import EXAMPLE_ROOM, load_room
from space.errors import CalibrationError, ConfigError, FrameFolderError, SpaceError
from space.frames import read_frame_folder
from space.messages import MESSAGE_TYPES, MessageError, decode

FUZZ = settings(deadline=None, max_examples=150, suppress_health_check=list(HealthCheck))
SLOWER = settings(deadline=None, max_examples=25, suppress_health_check=list(HealthCheck))

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=20,
)
toml_values = st.recursive(
    st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=10,
)


def one_line(error: BaseException) -> None:
    assert "\n" not in str(error) and str(error)


def mutate(data: Any, path: list[int], value: Any) -> Any:
    """``data`` with the element ``path`` leads to (indices taken modulo each level's size)
    replaced by ``value``."""
    if not path or not isinstance(data, dict | list) or not data:
        return value
    if isinstance(data, dict):
        key = sorted(data)[path[0] % len(data)]
        return {**data, key: mutate(data[key], path[1:], value)}
    i = path[0] % len(data)
    return [*data[:i], mutate(data[i], path[1:], value), *data[i + 1 :]]


# ----------------------------------------------------------------------------- messages


def _valid_messages() -> list[dict]:
    from space.messages import Observation, Position, encode
    from space.messages import Spot as MessageSpot

    spot = MessageSpot(640.0, 512.0, 0.1, (0.0, 0.0, 1.0), 0.1, 1.0, 0.0, 3.0, 0.01, 5.0)
    obs = Observation("demo", "cam0", 3, 10**18, 0.002, (0.009,), False, (spot,))
    pos = Position(
        "demo", "alpha", 1, 10**18, (1.0, 2.0, 0.3), ((1e-6, 0, 0), (0, 1e-6, 0), (0, 0, 1e-6)),
        (0.0, 0.0, 0.0), ("cam0",), True,
    )  # fmt: skip
    return [json.loads(encode(m)) for m in (obs, pos)]


VALID = _valid_messages()


@FUZZ
@given(payload=st.binary(max_size=400))
def test_any_bytes_decode_or_raise_a_message_error(payload: bytes) -> None:
    try:
        decode(payload)
    except MessageError as exc:
        one_line(exc)


@FUZZ
@given(
    which=st.integers(0, len(VALID) - 1),
    path=st.lists(st.integers(0, 50), max_size=4),
    value=json_values,
    expected=st.sampled_from([None, *MESSAGE_TYPES.values()]),
)
def test_a_valid_message_with_any_part_replaced_decodes_or_raises_a_message_error(
    which: int, path: list[int], value: Any, expected: type | None
) -> None:
    payload = json.dumps(mutate(VALID[which], path, value), allow_nan=True)
    try:
        decode(payload.encode(), expected)
    except MessageError as exc:
        one_line(exc)


def _levelled_observation() -> dict:
    """An observation as camera nodes write them, with level ranges and frame indices."""
    from space.messages import LevelRange, Observation, encode
    from space.messages import Spot as MessageSpot

    levels = (LevelRange(5.0, 3.1, 0.03), LevelRange(3.5, None, None))
    spot = MessageSpot(
        631.5, 243.25, 0.1, (-0.6, 0.0, -0.8), 0.28, 120.5, 0.25, 3.9, 0.039, 5.0,
        ("saturated",), 2.0, levels, (0, 1, 2), 0.05, 0.3,
    )  # fmt: skip
    obs = Observation(
        "hall", "cam03", 6, 1000249080524, 0.002, (0.009, 0.01), True, (spot, spot),
        40_000_000, 1, 4, 0.009, 1000249000000,
    )  # fmt: skip
    return json.loads(encode(obs))


LEVELLED = _levelled_observation()


@FUZZ
@given(path=st.lists(st.integers(0, 50), max_size=5), value=json_values, drop=st.booleans())
def test_the_typed_observation_reader_gives_what_the_checks_give_or_leaves_it_to_them(
    path: list[int], value: Any, drop: bool
) -> None:
    """Any part of an observation replaced (or, with ``drop``, a field left out): the typed
    reader gives nothing, or the message the field-by-field checks give, type for type; what
    the checks refuse it never gives."""
    from space import messages

    data = mutate(LEVELLED, path, value)
    if drop and isinstance(data, dict) and data:
        data = {
            k: v for k, v in data.items() if k != sorted(data)[path[0] % len(data) if path else 0]
        }
    payload = json.dumps(data, allow_nan=True).encode()
    try:
        checked = messages._decode_checked(payload, messages.Observation)
    except MessageError:
        checked = None
    typed = messages._read_observation(payload)
    if typed is not None:
        assert checked is not None
        assert typed == checked and messages.encode(typed) == messages.encode(checked)
        assert [type(v) for v in typed.__dict__.values()] == [
            type(checked.__dict__[k]) for k in typed.__dict__
        ]


def test_the_typed_observation_reader_reads_the_usual_form() -> None:
    from space import messages

    payload = json.dumps(LEVELLED).encode()
    checked = messages._decode_checked(payload, messages.Observation)  # the ids become known
    assert messages._read_observation(payload) == checked


@pytest.mark.parametrize(
    "payload",
    [b"[" * 100_000, b'{"a": ' + b"1" * 5000 + b"}", b'{"a": 1e999999}', b"\xef\xbb\xbf{}"],
)
def test_deep_nesting_and_huge_numbers_are_malformed_json(payload: bytes) -> None:
    with pytest.raises(MessageError):
        decode(payload)


# ----------------------------------------------------------------------------- room configs

EXAMPLE_DATA = tomllib.loads(EXAMPLE_ROOM.read_text(encoding="utf-8"))


def _load_text(folder: Path, text: str | bytes) -> None:
    path = folder / "room.toml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "replace"))
    try:
        load_room(path)
    except ConfigError as exc:
        one_line(exc)


@FUZZ
@given(text=st.binary(max_size=300) | st.text(max_size=300))
def test_any_room_file_loads_or_raises_a_config_error(tmp_path: Path, text: str | bytes) -> None:
    _load_text(tmp_path, text)


@FUZZ
@given(path=st.lists(st.integers(0, 60), min_size=1, max_size=4), value=toml_values)
def test_the_example_room_with_any_part_replaced_loads_or_raises_a_config_error(
    tmp_path: Path, path: list[int], value: Any
) -> None:
    data = mutate(EXAMPLE_DATA, path, value)
    if not isinstance(data, dict):
        return
    try:
        text = tomli_w.dumps(data)
    except (TypeError, ValueError):
        return  # not TOML (a NaN is, a list of mixed tables and values may not be)
    _load_text(tmp_path, text)


# ----------------------------------------------------------------------------- calibration


@pytest.fixture(scope="module")
def calibration_text(tmp_path_factory: pytest.TempPathFactory) -> str:
    from test_calibfile import _calib

    path = write_calibration(tmp_path_factory.mktemp("calib") / "cam0.toml", _calib())
    return path.read_text(encoding="utf-8")


@FUZZ
@given(path=st.lists(st.integers(0, 60), min_size=1, max_size=4), value=toml_values)
def test_a_calibration_file_with_any_part_replaced_reads_or_raises_a_calibration_error(
    tmp_path: Path, calibration_text: str, path: list[int], value: Any
) -> None:
    data = mutate(tomllib.loads(calibration_text), path, value)
    try:
        text = tomli_w.dumps(data) if isinstance(data, dict) else str(data)
    except (TypeError, ValueError):
        return
    target = tmp_path / "cam0.toml"
    target.write_text(text, encoding="utf-8")
    try:
        read_calibration(target)
    except CalibrationError as exc:
        one_line(exc)


@FUZZ
@given(text=st.binary(max_size=300))
def test_any_calibration_bytes_read_or_raise_a_calibration_error(
    tmp_path: Path, text: bytes
) -> None:
    target = tmp_path / "cam0.toml"
    target.write_bytes(text)
    try:
        read_calibration(target)
    except CalibrationError as exc:
        one_line(exc)


# ----------------------------------------------------------------------------- frame folders

HEADER = "file,camera,bracket,timestamp_ns,exposure_s,current_ma,distance_m\n"


@FUZZ
@given(
    rows=st.lists(
        st.lists(st.text(max_size=8) | st.sampled_from(["a.png", "nan", "-1", "1e9"]), max_size=9),
        max_size=4,
    ),
    raw=st.binary(max_size=120),
)
def test_any_frames_csv_reads_or_raises_a_frame_folder_error(
    tmp_path: Path, rows: list[list[str]], raw: bytes
) -> None:
    (tmp_path / "a.png").write_bytes(b"")
    body = "".join(",".join(r) + "\n" for r in rows)
    for content in ((HEADER + body).encode("utf-8", "replace"), raw, HEADER.encode() + raw):
        (tmp_path / "frames.csv").write_bytes(content)
        try:
            read_frame_folder(tmp_path)
        except FrameFolderError as exc:
            one_line(exc)


# ----------------------------------------------------------------------------- recordings


@pytest.fixture(scope="module")
def recording_bytes(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    from space.viz import Recording, RoomLogger, Sinks, scene_from_room

    room = load_room(EXAMPLE_ROOM)
    rrd = tmp_path_factory.mktemp("rrd") / "small.rrd"
    recording = Recording(scene_from_room(room), Sinks(rrd=rrd))
    logger = RoomLogger(recording.stream, scene_from_room(room))
    logger.handle("space/demo/robots/alpha/position", b"{}", 1)
    logger.flush()
    recording.close()
    return rrd.read_bytes()


@SLOWER
@given(cut=st.integers(0, 10**6), flips=st.lists(st.integers(0, 10**6), max_size=3))
def test_a_truncated_or_damaged_recording_reads_or_raises_a_space_error(
    tmp_path: Path, recording_bytes: bytes, cut: int, flips: list[int]
) -> None:
    from space.viz import read_raw

    data = bytearray(recording_bytes[: cut % (len(recording_bytes) + 1)])
    for at in flips:
        if data:
            data[at % len(data)] ^= 0xFF
    target = tmp_path / "damaged.rrd"
    target.write_bytes(bytes(data))
    try:
        read_raw(target)
    except SpaceError as exc:
        one_line(exc)
