"""The registry of key expressions and message types that every process speaks.

Keys (``<room>`` and ids come from the room config)::

    space/<room>/cameras/<camera>/observations   space.observation/1, one per exposure bracket
    space/<room>/cameras/<camera>/status         space.camera_status/1, about once a second
    space/<room>/cameras/<camera>/preview        low-rate preview image (PNG bytes, not JSON)
    space/<room>/robots/<robot>/position         space.position/1 (also answered by a queryable)
    space/<room>/fusion/status                   space.fusion_status/1
    space/<room>/sim/truth                       space.truth/1, simulated rooms only
    space-sim/<room>/clock/grant                 space.sim_grant/1, a simulated room's clock
    space-sim/<room>/clock/wait/<participant>    space.sim_wait/1, a simulated camera's request

The simulated clock's keys lie outside ``space/<room>/**`` on purpose: they coordinate the
processes of a simulated room and are not part of what it publishes (nor of its recordings).

Messages are frozen dataclasses, sent as UTF-8 JSON (``application/json``) with a ``schema``
field ``space.<type>/<version>``. SI units are in the field names, timestamps are integer
nanoseconds. Schemas only grow by adding optional fields, so a reader accepts any
``space.<type>/1`` or ``/1.<minor>`` and ignores fields it does not know. Constructing a message
validates and normalises it (numpy values become plain floats and tuples), so a message that
exists is a valid one; :func:`decode` raises :class:`MessageError` whose ``reason`` is one of
:data:`DECODE_REASONS`. JSON Schema files for other languages ship in ``space/schemas/``.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field, fields
from importlib import resources
from types import MappingProxyType
from typing import Any, ClassVar, NamedTuple, TypeVar

import orjson

from space.errors import SpaceError

ENCODING = "application/json"
DECODE_REASONS = (
    "malformed_json",
    "unknown_schema",
    "unsupported_version",
    "invalid_field",
    "non_finite",
)
CAMERA_STATES = ("ok", "retrying", "failed", "stopped")
SPOT_FLAGS = ("saturated", "clipped", "low_signal", "no_estimate", "merged", "background_changed")
TRACK_PREFIX = "track-"
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")
_FLAG = re.compile(r"[a-z][a-z0-9_]*")
_SCHEMA = re.compile(r"(space\.[a-z_]+)/(\d+)(?:\.(\d+))?")
_UNIT_TOLERANCE = 1e-6


class MessageError(SpaceError):
    """A message cannot be built, encoded or decoded. ``reason`` is one of DECODE_REASONS."""

    def __init__(self, reason: str, detail: str, field_path: str = "", context: str = "") -> None:
        self.reason = reason
        self.field = field_path
        self.detail = detail
        self.context = context
        where = "".join(f"{part}: " for part in (context, field_path) if part)
        super().__init__(f"{where}{detail} ({reason})")


# ----------------------------------------------------------------------------- keys


def _chunk(name: str, value: str) -> str:
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise MessageError("invalid_field", f"{value!r} is not a valid id for a key", name)
    return value


def observations_key(room: str, camera: str) -> str:
    """``space/<room>/cameras/<camera>/observations``."""
    return f"space/{_chunk('room', room)}/cameras/{_chunk('camera', camera)}/observations"


def camera_status_key(room: str, camera: str) -> str:
    """``space/<room>/cameras/<camera>/status``."""
    return f"space/{_chunk('room', room)}/cameras/{_chunk('camera', camera)}/status"


def preview_key(room: str, camera: str) -> str:
    """``space/<room>/cameras/<camera>/preview``: a low-rate PNG preview for viewers."""
    return f"space/{_chunk('room', room)}/cameras/{_chunk('camera', camera)}/preview"


def position_key(room: str, robot: str) -> str:
    """``space/<room>/robots/<robot>/position``; ``robot`` is an id or ``track-<n>``."""
    return f"space/{_chunk('room', room)}/robots/{_chunk('robot', robot)}/position"


def fusion_status_key(room: str) -> str:
    """``space/<room>/fusion/status``."""
    return f"space/{_chunk('room', room)}/fusion/status"


def all_observations_key(room: str) -> str:
    """Every camera's observations in a room: ``space/<room>/cameras/*/observations``."""
    return f"space/{_chunk('room', room)}/cameras/*/observations"


def all_camera_status_key(room: str) -> str:
    """Every camera's status in a room: ``space/<room>/cameras/*/status``."""
    return f"space/{_chunk('room', room)}/cameras/*/status"


def all_positions_key(room: str) -> str:
    """Every robot's position in a room: ``space/<room>/robots/*/position``."""
    return f"space/{_chunk('room', room)}/robots/*/position"


def room_key(room: str) -> str:
    """Everything published in a room: ``space/<room>/**``."""
    return f"space/{_chunk('room', room)}/**"


def truth_key(room: str) -> str:
    """``space/<room>/sim/truth``: a simulated room's true robot positions."""
    return f"space/{_chunk('room', room)}/sim/truth"


def clock_grant_key(room: str) -> str:
    """``space-sim/<room>/clock/grant``: the time a simulated room's clock has granted."""
    return f"space-sim/{_chunk('room', room)}/clock/grant"


def clock_wait_key(room: str, participant: str) -> str:
    """``space-sim/<room>/clock/wait/<participant>``: the time a participant waits for."""
    return f"space-sim/{_chunk('room', room)}/clock/wait/{_chunk('participant', participant)}"


def all_clock_waits_key(room: str) -> str:
    """Every participant's wait requests: ``space-sim/<room>/clock/wait/*``."""
    return f"space-sim/{_chunk('room', room)}/clock/wait/*"


class KeyInfo(NamedTuple):
    """What a concrete key names: ``kind`` (observations, camera_status, preview, position,
    fusion_status, truth, clock_grant, clock_wait), the room, and the camera, robot or clock
    participant id (None for fusion_status, truth and clock_grant)."""

    kind: str
    room: str
    id: str | None


_KEY_FORMS = {
    ("cameras", "observations"): "observations",
    ("cameras", "status"): "camera_status",
    ("cameras", "preview"): "preview",
    ("robots", "position"): "position",
}
_ROOM_KEY_FORMS = {  # keys naming a room only: (prefix, the parts after the room) -> kind
    ("space", "fusion/status"): "fusion_status",
    ("space", "sim/truth"): "truth",
    ("space-sim", "clock/grant"): "clock_grant",
}


def parse_key(key: str) -> KeyInfo:
    """Split a concrete key of this registry; MessageError(invalid_field) for any other key."""
    parts = key.split("/")
    if len(parts) >= 2 and _ID.fullmatch(parts[1]):
        kind = _ROOM_KEY_FORMS.get((parts[0], "/".join(parts[2:])))
        if kind is not None:
            return KeyInfo(kind, parts[1], None)
        if len(parts) == 5 and parts[0] == "space" and (parts[2], parts[4]) in _KEY_FORMS:
            if _ID.fullmatch(parts[3]):
                return KeyInfo(_KEY_FORMS[parts[2], parts[4]], parts[1], parts[3])
        if len(parts) == 5 and parts[0] == "space-sim" and parts[2:4] == ["clock", "wait"]:
            if _ID.fullmatch(parts[4]):
                return KeyInfo("clock_wait", parts[1], parts[4])
    raise MessageError("invalid_field", f"{key!r} is not a key of the space registry", "key")


# ----------------------------------------------------------------------------- value checks

_Check = Callable[[Any, str], Any]


def _bad(path: str, what: str, value: Any) -> MessageError:
    text = repr(value)
    shown = text if len(text) <= 40 else type(value).__name__
    return MessageError("invalid_field", f"expected {what}, got {shown}", path)


def _plain(value: Any) -> Any:
    """numpy arrays and scalars as Python lists and numbers (duck-typed: no numpy import)."""
    tolist = getattr(value, "tolist", None)
    return tolist() if tolist is not None and not isinstance(value, list | tuple) else value


def _float(value: Any, path: str) -> float:
    if type(value) is float and value - value == 0.0:  # finite (inf - inf and NaN are NaN)
        return value
    value = _plain(value)
    if type(value) is float:
        if math.isfinite(value):
            return value
        raise MessageError("non_finite", f"{value} is not a finite number", path)
    if type(value) is int:
        return float(value)
    raise _bad(path, "a number", value)


def _non_negative_float(value: Any, path: str) -> float:
    number = _float(value, path)
    if number < 0:
        raise _bad(path, "a number >= 0", value)
    return number


def _positive_float(value: Any, path: str) -> float:
    number = _float(value, path)
    if number <= 0:
        raise _bad(path, "a number > 0", value)
    return number


def _optional(check: _Check) -> _Check:
    def optional(value: Any, path: str) -> Any:
        return None if value is None else check(value, path)

    return optional


def _uint(value: Any, path: str) -> int:
    if type(value) is int and value >= 0:
        return value
    value = _plain(value)
    if type(value) is float and value.is_integer():
        value = int(value)
    if type(value) is not int or value < 0:
        raise _bad(path, "an integer >= 0", value)
    return value


def _bool(value: Any, path: str) -> bool:
    if value is True or value is False:
        return value
    value = _plain(value)
    if type(value) is not bool:
        raise _bad(path, "true or false", value)
    return value


def _str(value: Any, path: str) -> str:
    if type(value) is not str:
        raise _bad(path, "a string", value)
    return value


def _id(value: Any, path: str) -> str:
    if type(value) is str and value in _KNOWN_IDS:
        return value
    if type(value) is not str or not _ID.fullmatch(value):
        raise _bad(path, "an id (letters, digits, '_', '.', '-')", value)
    if len(_KNOWN_IDS) < _KNOWN_IDS_MAX:
        _KNOWN_IDS.add(value)
    return value


# A room has a few ids (room, cameras, robots, tracks) repeated in every message: each is
# matched against _ID once.
_KNOWN_IDS: set[str] = set()
_KNOWN_IDS_MAX = 4096


def _state(value: Any, path: str) -> str:
    if value not in CAMERA_STATES:
        raise _bad(path, f"one of {', '.join(CAMERA_STATES)}", value)
    return value


def _flag(value: Any, path: str) -> str:
    if type(value) is not str or not _FLAG.fullmatch(value):
        raise _bad(path, "a flag name (lower case, '_')", value)
    return value


def _list(item: _Check, length: int | None = None, what: str = "") -> _Check:
    def check(value: Any, path: str) -> tuple:
        value = _plain(value)
        if not isinstance(value, list | tuple) or (length is not None and len(value) != length):
            raise _bad(path, what or "an array", value)
        try:  # items' paths are only spelt out for the error
            return tuple([item(v, path) for v in value])
        except MessageError:
            return tuple(item(v, f"{path}[{i}]") for i, v in enumerate(value))

    return check


def _floats(length: int, what: str) -> _Check:
    """``length`` finite numbers; a fast path for a tuple or list of Python floats."""
    slow = _list(_float, length, what)

    def check(value: Any, path: str) -> tuple:
        if type(value) is not tuple and type(value) is not list:
            value = _plain(value)
        if (type(value) is tuple or type(value) is list) and len(value) == length:
            if length == 3:  # the common case, unrolled
                a, b, c = value
                if type(a) is float and type(b) is float and type(c) is float:
                    total = a + b + c  # finite unless an item is not (or it overflows)
                    if total - total == 0.0:
                        return (a, b, c)
            elif all(type(v) is float for v in value):
                total = sum(value)
                if total - total == 0.0:
                    return tuple(value)
        return slow(value, path)

    return check


def _mat3(value: Any, path: str) -> tuple:
    """3 rows of 3 finite numbers; numpy (3, 3) arrays come in as nested lists."""
    if type(value) is not tuple and type(value) is not list:
        value = _plain(value)
    if (type(value) is tuple or type(value) is list) and len(value) == 3:
        try:
            return (_vec3(value[0], path), _vec3(value[1], path), _vec3(value[2], path))
        except MessageError:
            pass
    return _mat3_slow(value, path)


_vec3 = _floats(3, "3 numbers")
_mat3_slow = _list(_vec3, 3, "3 rows of 3 numbers")


def _unit3(value: Any, path: str) -> tuple[float, ...]:
    vector = _vec3(value, path)
    a, b, c = vector
    norm = math.sqrt(a * a + b * b + c * c)
    if abs(norm - 1.0) > _UNIT_TOLERANCE:
        raise MessageError("invalid_field", f"expected a unit vector, its norm is {norm:.9g}", path)
    return vector


def _count_map(value: Any, path: str) -> Mapping[str, int]:
    if not isinstance(value, Mapping):
        raise _bad(path, "an object of counts", value)
    return MappingProxyType({_str(k, path): _uint(v, f"{path}.{k}") for k, v in value.items()})


def _exposures(value: Any, path: str) -> tuple[float, ...]:
    exposures = _list(_positive_float)(value, path)
    if not exposures:
        raise _bad(path, "at least one exposure", value)
    return exposures


class _Validated:
    """Base of the message dataclasses: ``_checks`` maps each field to its check, which
    validates and normalises the value (run on construction and so on decode)."""

    _checks: ClassVar[dict[str, _Check]]

    def __post_init__(self) -> None:
        values = self.__dict__  # frozen: only attribute assignment is refused
        for name, check in self._checks.items():
            values[name] = check(values[name], name)
        self._check_consistency()

    def _check_consistency(self) -> None:
        """Rules that tie several fields together (override where there are some)."""


def _prefixed(prefix: str, error: MessageError) -> MessageError:
    path = f"{prefix}.{error.field}" if error.field else prefix
    return MessageError(error.reason, error.detail, path)


# ----------------------------------------------------------------------------- message types


@dataclass(frozen=True)
class Spot(_Validated):
    """One IRED spot in one bracket: pixel position (distorted image, px) and its σ, unit ray
    in the room frame, off-axis angle θc, the ΔE_r/Δt slope (linear units per s) and its fit
    residual, the radiometric distance and σ (None: no estimate), the drive current assumed and
    flags (see SPOT_FLAGS; other lower-case names are allowed)."""

    u_px: float
    v_px: float
    sigma_px: float
    ray_world: tuple[float, float, float]
    theta_c_rad: float
    slope: float
    slope_residual: float
    distance_m: float | None
    sigma_m: float | None
    current_ma: float
    flags: tuple[str, ...] = ()

    _checks: ClassVar[dict[str, _Check]] = {
        "u_px": _float,
        "v_px": _float,
        "sigma_px": _non_negative_float,
        "ray_world": _unit3,
        "theta_c_rad": _non_negative_float,
        "slope": _float,
        "slope_residual": _non_negative_float,
        "distance_m": _optional(_positive_float),
        "sigma_m": _optional(_non_negative_float),
        "current_ma": _non_negative_float,
        "flags": _list(_flag),
    }

    def _check_consistency(self) -> None:
        if (self.distance_m is None) != (self.sigma_m is None):
            raise MessageError(
                "invalid_field", "is null exactly when distance_m is null", "sigma_m"
            )


def _objects(cls: type, what: str) -> _Check:
    """Check of an array of nested ``cls`` objects (given as such or as JSON objects)."""

    def check(value: Any, path: str) -> tuple:
        value = _plain(value)
        if not isinstance(value, list | tuple):
            raise _bad(path, what, value)
        out = []
        for index, item in enumerate(value):
            try:
                out.append(item if isinstance(item, cls) else _build(cls, item))
            except MessageError as error:
                raise _prefixed(f"{path}[{index}]", error) from None
        return tuple(out)

    return check


@dataclass(frozen=True)
class Observation(_Validated):
    """What one camera saw in one exposure bracket. ``timestamp_ns``: capture time at
    mid-bracket; ``exposures_s``: the t_n used (``adapted``: they were changed because spots
    saturated or were too dim)."""

    room: str
    camera: str
    sequence: int
    timestamp_ns: int
    reference_exposure_s: float
    exposures_s: tuple[float, ...]
    adapted: bool
    spots: tuple[Spot, ...]
    schema: str = field(default="space.observation/1", init=False)

    _checks: ClassVar[dict[str, _Check]] = {
        "room": _id,
        "camera": _id,
        "sequence": _uint,
        "timestamp_ns": _uint,
        "reference_exposure_s": _positive_float,
        "exposures_s": _exposures,
        "adapted": _bool,
        "spots": _objects(Spot, "an array of spots"),
    }


@dataclass(frozen=True)
class CameraStatus(_Validated):
    """Health of one camera node: ``state`` ok | retrying | failed | stopped, counters since
    start, the last error's one-line text (or None) and a description of the source."""

    room: str
    camera: str
    timestamp_ns: int
    state: str
    frames: int
    brackets: int
    errors: int
    last_error: str | None
    source: str
    schema: str = field(default="space.camera_status/1", init=False)

    _checks: ClassVar[dict[str, _Check]] = {
        "room": _id,
        "camera": _id,
        "timestamp_ns": _uint,
        "state": _state,
        "frames": _uint,
        "brackets": _uint,
        "errors": _uint,
        "last_error": _optional(_str),
        "source": _str,
    }


@dataclass(frozen=True)
class Position(_Validated):
    """A fused robot position. ``robot`` is the bound robot id, or ``track-<track>`` while the
    track's identity is not bound; ``covariance_m2`` is 3×3 in the room frame; ``cameras`` are
    the cameras whose observations went into it."""

    room: str
    robot: str
    track: int
    timestamp_ns: int
    position_m: tuple[float, float, float]
    covariance_m2: tuple[tuple[float, float, float], ...]
    velocity_m_s: tuple[float, float, float]
    cameras: tuple[str, ...]
    identity_bound: bool
    schema: str = field(default="space.position/1", init=False)

    _checks: ClassVar[dict[str, _Check]] = {
        "room": _id,
        "robot": _id,
        "track": _uint,
        "timestamp_ns": _uint,
        "position_m": _vec3,
        "covariance_m2": _mat3,
        "velocity_m_s": _vec3,
        "cameras": _list(_id),
        "identity_bound": _bool,
    }

    def _check_consistency(self) -> None:
        unbound_name = f"{TRACK_PREFIX}{self.track}"
        if not self.identity_bound and self.robot != unbound_name:
            raise MessageError(
                "invalid_field", f"an unbound track is named {unbound_name!r}", "robot"
            )
        if self.identity_bound and self.robot.startswith(TRACK_PREFIX):
            raise MessageError("invalid_field", "a bound robot has its own id", "robot")


@dataclass(frozen=True)
class FusionStatus(_Validated):
    """Health of the fusion node: rates over the last status period, live tracks, dropped
    messages by reason, each camera's last observation time and the cameras gone silent."""

    room: str
    timestamp_ns: int
    observations_per_s: float
    positions_per_s: float
    tracks: int
    dropped: Mapping[str, int]
    cameras: Mapping[str, int]
    missing_cameras: tuple[str, ...]
    schema: str = field(default="space.fusion_status/1", init=False)

    _checks: ClassVar[dict[str, _Check]] = {
        "room": _id,
        "timestamp_ns": _uint,
        "observations_per_s": _non_negative_float,
        "positions_per_s": _non_negative_float,
        "tracks": _uint,
        "dropped": _count_map,
        "cameras": _count_map,
        "missing_cameras": _list(_id),
    }


@dataclass(frozen=True)
class TruePosition(_Validated):
    """One simulated robot's true IRED position, room frame (m)."""

    robot: str
    position_m: tuple[float, float, float]

    _checks: ClassVar[dict[str, _Check]] = {"robot": _id, "position_m": _vec3}


@dataclass(frozen=True)
class Truth(_Validated):
    """A simulated room's ground truth at ``timestamp_ns`` (the room's clock): every robot's
    true IRED position. Only simulators publish it; viewers draw it beside the fused positions
    and score them against it, the estimator never reads it."""

    room: str
    timestamp_ns: int
    robots: tuple[TruePosition, ...]
    schema: str = field(default="space.truth/1", init=False)

    _checks: ClassVar[dict[str, _Check]] = {
        "room": _id,
        "timestamp_ns": _uint,
        "robots": _objects(TruePosition, "an array of robots"),
    }

    def _check_consistency(self) -> None:
        names = [r.robot for r in self.robots]
        if len(set(names)) != len(names):
            raise MessageError("invalid_field", "names each robot once", "robots")

    def positions_m(self) -> dict[str, tuple[float, float, float]]:
        """Robot id -> true position (m)."""
        return {r.robot: r.position_m for r in self.robots}


@dataclass(frozen=True)
class ClockGrant(_Validated):
    """A simulated room's clock: simulated time may run up to ``granted_ns``."""

    granted_ns: int
    schema: str = field(default="space.sim_grant/1", init=False)

    _checks: ClassVar[dict[str, _Check]] = {"granted_ns": _uint}


@dataclass(frozen=True)
class ClockWait(_Validated):
    """A participant of a simulated room's clock (a simulated camera) blocked until the clock
    grants ``waiting_ns``; None: it is leaving and no longer to be waited for."""

    participant: str
    waiting_ns: int | None
    schema: str = field(default="space.sim_wait/1", init=False)

    _checks: ClassVar[dict[str, _Check]] = {
        "participant": _id,
        "waiting_ns": _optional(_uint),
    }


Message = Observation | CameraStatus | Position | FusionStatus | Truth | ClockGrant | ClockWait
M = TypeVar("M", Observation, CameraStatus, Position, FusionStatus, Truth, ClockGrant, ClockWait)
MESSAGE_TYPES: dict[str, type] = {
    "space.observation": Observation,
    "space.camera_status": CameraStatus,
    "space.position": Position,
    "space.fusion_status": FusionStatus,
    "space.truth": Truth,
    "space.sim_grant": ClockGrant,
    "space.sim_wait": ClockWait,
}
SCHEMA_FILES = {
    "space.observation": "observation.json",
    "space.camera_status": "camera_status.json",
    "space.position": "position.json",
    "space.fusion_status": "fusion_status.json",
    "space.truth": "truth.json",
    "space.sim_grant": "sim_grant.json",
    "space.sim_wait": "sim_wait.json",
}
KEY_MESSAGE_TYPES: dict[str, type] = {  # what is published on each kind of key (parse_key)
    "observations": Observation,
    "camera_status": CameraStatus,
    "position": Position,
    "fusion_status": FusionStatus,
    "truth": Truth,
    "clock_grant": ClockGrant,
    "clock_wait": ClockWait,
}
SUPPORTED_MAJOR = 1


def _type_name(cls: type) -> str:
    return fields(cls)[-1].default.split("/")[0]  # the ``schema`` field is last


# ----------------------------------------------------------------------------- wire format


@functools.cache
def _init_fields(cls: type) -> tuple[tuple[str, Any], ...]:
    """(name, default or MISSING) of each constructor field of a message class."""
    return tuple((f.name, f.default) for f in fields(cls) if f.init)


@functools.cache
def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))


def _build(cls: type, data: Any) -> Any:
    """A ``cls`` from its JSON object: each field checked once, straight from ``data`` (the
    dataclass constructor would set every field and then ``__post_init__`` set it again)."""
    if not isinstance(data, dict):
        raise _bad("", "a JSON object", data)
    checks = cls._checks
    values = {}
    for name, default in _init_fields(cls):
        if name in data:
            value = data[name]
        elif default is not MISSING:  # an optional field added in a minor version
            value = default
        else:
            raise MessageError("invalid_field", "missing required field", name)
        check = checks.get(name)
        values[name] = value if check is None else check(value, name)
    msg = object.__new__(cls)
    msg.__dict__.update(values)
    msg.__dict__.update(_fixed_fields(cls))
    msg._check_consistency()
    return msg


@functools.cache
def _fixed_fields(cls: type) -> tuple[tuple[str, Any], ...]:
    """(name, value) of the fields a message sets itself (its ``schema``)."""
    return tuple((f.name, f.default) for f in fields(cls) if not f.init)


_SCALARS = (float, int, str, bool)


def _to_json(value: Any) -> Any:
    if isinstance(value, _Validated):
        return {name: _to_json(getattr(value, name)) for name in _field_names(type(value))}
    if isinstance(value, Mapping):
        return dict(value)
    if isinstance(value, tuple):
        if all(type(v) in _SCALARS for v in value):
            return list(value)
        return [_to_json(v) for v in value]
    return value


def to_json_object(msg: Message) -> dict[str, Any]:
    """The JSON object of ``msg`` (``schema`` first), as plain dicts, lists and numbers."""
    obj = _to_json(msg)
    return {"schema": obj.pop("schema"), **obj}


def _wire_object(msg: _Validated) -> dict[str, Any]:
    """``msg`` as orjson serialises it: ``schema`` first, mappings as dicts; tuples and nested
    messages (dataclasses of finite numbers, strings and tuples) are left to orjson."""
    obj = {"schema": msg.schema}
    for name in _wire_fields(type(msg)):
        value = getattr(msg, name)
        obj[name] = dict(value) if isinstance(value, Mapping) else value
    return obj


@functools.cache
def _wire_fields(cls: type) -> tuple[str, ...]:
    return tuple(name for name in _field_names(cls) if name != "schema")


def encode(msg: Message) -> bytes:
    """``msg`` as compact UTF-8 JSON; MessageError(non_finite) if a number is NaN or infinite.

    orjson takes a tenth of the standard library's time (which was most of the fusion node's
    cost per position) but writes NaN as null: output with a null is checked again by the
    standard library's encoder, which refuses NaN (validated messages never hold one)."""
    if not isinstance(msg, _Validated) or not hasattr(msg, "schema"):
        raise MessageError("unknown_schema", f"{type(msg).__name__} is not a message type")
    payload = orjson.dumps(_wire_object(msg))
    if b"null" in payload:
        try:
            _STRICT_ENCODER.encode(to_json_object(msg))
        except ValueError as exc:
            raise MessageError("non_finite", str(exc), context=msg.schema) from None
    return payload


def _refuse_constant(name: str) -> Any:
    raise MessageError("non_finite", f"{name} is not a finite number")


# The standard library's decoder reads what orjson refuses (NaN and Infinity, integers beyond
# 64 bits, lone surrogates), so that such input gets its exact reason.
_DECODER = json.JSONDecoder(parse_constant=_refuse_constant)
_STRICT_ENCODER = json.JSONEncoder(allow_nan=False)


def _parse(payload: bytes | bytearray | memoryview | str) -> Any:
    try:
        return orjson.loads(payload)
    except orjson.JSONDecodeError:
        pass
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        return _DECODER.decode(text)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise MessageError("malformed_json", f"not UTF-8 JSON: {exc}") from None


def decode(payload: bytes | bytearray | memoryview | str, expected: type[M] | None = None) -> Any:
    """Parse and validate one message; ``expected`` (a message class) rejects other types.

    Any ``space.<type>/1`` or ``/1.<minor>`` is read as version 1, ignoring unknown fields.
    Raises MessageError with ``reason`` malformed_json, unknown_schema, unsupported_version,
    invalid_field or non_finite.
    """
    data = _parse(payload)
    if not isinstance(data, dict):
        raise MessageError("malformed_json", f"expected a JSON object, got {type(data).__name__}")
    schema = data.get("schema")
    match = _SCHEMA.fullmatch(schema) if isinstance(schema, str) else None
    if match is None or match[1] not in MESSAGE_TYPES:
        raise MessageError("unknown_schema", f"unknown schema {schema!r}", "schema")
    cls = MESSAGE_TYPES[match[1]]
    if expected is not None and expected not in MESSAGE_TYPES.values():
        raise TypeError(f"expected must be a message class, not {expected!r}")
    if expected is not None and cls is not expected:
        wanted = _type_name(expected)
        raise MessageError("unknown_schema", f"expected {wanted}, got {schema!r}", "schema")
    if int(match[2]) != SUPPORTED_MAJOR:
        raise MessageError(
            "unsupported_version",
            f"{schema!r}: this reader understands version {SUPPORTED_MAJOR}",
            "schema",
        )
    try:
        return _build(cls, data)
    except MessageError as error:
        raise MessageError(error.reason, error.detail, error.field, context=schema) from None


# ----------------------------------------------------------------------------- JSON Schemas


def schema_document(msg_type: type | str) -> dict[str, Any]:
    """The shipped JSON Schema (draft 2020-12) of a message class or type name."""
    name = msg_type if isinstance(msg_type, str) else _type_name(msg_type)
    if name not in SCHEMA_FILES:
        raise MessageError("unknown_schema", f"no schema file for {name!r}")
    text = resources.files("space").joinpath("schemas", SCHEMA_FILES[name]).read_text("utf-8")
    return json.loads(text)
