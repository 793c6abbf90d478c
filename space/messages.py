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
:data:`DECODE_REASONS`. The field checks are the validator kit's (:mod:`space.validate`).

One source per concept: the key expressions are the table :data:`KEYS`, from which the key
functions and :func:`parse_key` are made; the JSON Schema files for other languages, shipped
in ``space/schemas/``, are generated from the message classes (their fields, checks and
``_docs``) by :func:`generate_schema` (``python -m space.messages --write-schemas DIR``).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field, fields
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, NamedTuple, TypeVar

import msgspec
import orjson

from space import validate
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
_ID = validate.ID_PATTERN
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

KEYS: Mapping[str, str] = MappingProxyType(
    {  # kind -> key expression; ``{name}`` is an id, ``*`` in its place names every one
        "observations": "space/{room}/cameras/{camera}/observations",
        "camera_status": "space/{room}/cameras/{camera}/status",
        "preview": "space/{room}/cameras/{camera}/preview",
        "position": "space/{room}/robots/{robot}/position",
        "fusion_status": "space/{room}/fusion/status",
        "truth": "space/{room}/sim/truth",
        "clock_grant": "space-sim/{room}/clock/grant",
        "clock_wait": "space-sim/{room}/clock/wait/{participant}",
    }
)
ROOM_KEY = "space/{room}/**"
"""Everything published in a room (the simulated clock's keys lie outside it)."""
BENCH_RELAY_KEY = "space/{room}/bench/relay"
"""Where the fusion bench's relay baseline republishes observations; not a key of the
registry (parse_key refuses it), nothing but the bench speaks it."""
_PART = re.compile(r"\{(\w+)\}")


def _chunk(name: str, value: str) -> str:
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise MessageError("invalid_field", f"{value!r} is not a valid id for a key", name)
    return value


def _key(expression: str, every: str | None = None, **ids: str) -> str:
    """``expression`` with its ids filled in (each checked); ``every``: the id that is ``*``."""
    values = {name: _chunk(name, value) for name, value in ids.items()}
    if every is not None:
        values[every] = "*"
    return expression.format(**values)


def key_pattern(kind: str) -> str:
    """The key of ``kind`` as documentation writes it: ``space/<room>/fusion/status``."""
    return _PART.sub(r"<\1>", KEYS[kind])


def observations_key(room: str, camera: str) -> str:
    """``space/<room>/cameras/<camera>/observations``."""
    return _key(KEYS["observations"], room=room, camera=camera)


def camera_status_key(room: str, camera: str) -> str:
    """``space/<room>/cameras/<camera>/status``."""
    return _key(KEYS["camera_status"], room=room, camera=camera)


def preview_key(room: str, camera: str) -> str:
    """``space/<room>/cameras/<camera>/preview``: a low-rate PNG preview for viewers."""
    return _key(KEYS["preview"], room=room, camera=camera)


def position_key(room: str, robot: str) -> str:
    """``space/<room>/robots/<robot>/position``; ``robot`` is an id or ``track-<n>``."""
    return _key(KEYS["position"], room=room, robot=robot)


def fusion_status_key(room: str) -> str:
    """``space/<room>/fusion/status``."""
    return _key(KEYS["fusion_status"], room=room)


def all_observations_key(room: str) -> str:
    """Every camera's observations in a room: ``space/<room>/cameras/*/observations``."""
    return _key(KEYS["observations"], "camera", room=room)


def all_camera_status_key(room: str) -> str:
    """Every camera's status in a room: ``space/<room>/cameras/*/status``."""
    return _key(KEYS["camera_status"], "camera", room=room)


def all_positions_key(room: str) -> str:
    """Every robot's position in a room: ``space/<room>/robots/*/position``."""
    return _key(KEYS["position"], "robot", room=room)


def room_key(room: str) -> str:
    """Everything published in a room: ``space/<room>/**``."""
    return _key(ROOM_KEY, room=room)


def bench_relay_key(room: str) -> str:
    """``space/<room>/bench/relay``: the fusion bench's relay baseline (see BENCH_RELAY_KEY)."""
    return _key(BENCH_RELAY_KEY, room=room)


def truth_key(room: str) -> str:
    """``space/<room>/sim/truth``: a simulated room's true robot positions."""
    return _key(KEYS["truth"], room=room)


def clock_grant_key(room: str) -> str:
    """``space-sim/<room>/clock/grant``: the time a simulated room's clock has granted."""
    return _key(KEYS["clock_grant"], room=room)


def clock_wait_key(room: str, participant: str) -> str:
    """``space-sim/<room>/clock/wait/<participant>``: the time a participant waits for."""
    return _key(KEYS["clock_wait"], room=room, participant=participant)


def all_clock_waits_key(room: str) -> str:
    """Every participant's wait requests: ``space-sim/<room>/clock/wait/*``."""
    return _key(KEYS["clock_wait"], "participant", room=room)


class KeyInfo(NamedTuple):
    """What a concrete key names: ``kind`` (observations, camera_status, preview, position,
    fusion_status, truth, clock_grant, clock_wait), the room, and the camera, robot or clock
    participant id (None for fusion_status, truth and clock_grant)."""

    kind: str
    room: str
    id: str | None


def _key_regex(expression: str) -> re.Pattern[str]:
    parts = _PART.split(expression)  # text, name, text, name, ..., text
    pieces = [re.escape(p) if i % 2 == 0 else f"({_ID.pattern})" for i, p in enumerate(parts)]
    return re.compile("".join(pieces))


_KEY_REGEXES = tuple((kind, _key_regex(expression)) for kind, expression in KEYS.items())


def parse_key(key: str) -> KeyInfo:
    """Split a concrete key of this registry; MessageError(invalid_field) for any other key."""
    if isinstance(key, str):
        for kind, regex in _KEY_REGEXES:
            match = regex.fullmatch(key)
            if match is not None:
                return KeyInfo(kind, match[1], match[2] if regex.groups > 1 else None)
    raise MessageError("invalid_field", f"{key!r} is not a key of the space registry", "key")


# ----------------------------------------------------------------------------- value checks

# The checks are the validator kit's (space.validate): each validates and normalises a value
# (numpy in, plain floats and tuples out), raising Invalid, and carries its JSON Schema.
_Check = validate.Check
_float = validate.number
_non_negative_float = validate.non_negative(validate.number)
_positive_float = validate.positive(validate.number)
_uint = validate.non_negative(validate.whole_number)
_bool = validate.boolean
_str = validate.string
_id = validate.identifier
_optional = validate.optional
_list = validate.array
_state = validate.one_of(CAMERA_STATES)
_flag = validate.matching(_FLAG, "a flag name (lower case, '_')")
_vec3 = validate.with_schema(
    validate.vector(3), {"$ref": "#/$defs/vec3"}, {"vec3": validate.json_schema(validate.vector(3))}
)
_mat3 = validate.with_schema(
    validate.matrix(3, 3),
    {"type": "array", "items": validate.json_schema(_vec3), "minItems": 3, "maxItems": 3},
    validate.json_defs(_vec3),
)
_count_map = validate.mapping(_uint, "an object of counts")
_exposures = validate.array(_positive_float, min_length=1, noun="exposures")


def _unit3(value: Any) -> tuple[float, ...]:
    vector = _vec3(value)
    a, b, c = vector
    norm = math.sqrt(a * a + b * b + c * c)
    if abs(norm - 1.0) > _UNIT_TOLERANCE:
        raise validate.Invalid(f"expected a unit vector, its norm is {norm:.9g}")
    return vector


validate.with_schema(_unit3, validate.json_schema(_vec3), validate.json_defs(_vec3))


def _message_error(bad: validate.Invalid, name: str) -> MessageError:
    reason = "non_finite" if bad.reason == "non_finite" else "invalid_field"
    return MessageError(reason, bad.what, f"{name}{bad.suffix}")


class _Validated:
    """Base of the message dataclasses: ``_checks`` maps each field to its check, which
    validates and normalises the value (run on construction and so on decode); ``_docs``
    describes fields in the JSON Schema, ``_description`` the message (``{kind}`` names a key
    of KEYS as documentation writes it)."""

    _checks: ClassVar[dict[str, _Check]]
    _docs: ClassVar[dict[str, str]] = {}
    _description: ClassVar[str] = ""

    def __post_init__(self) -> None:
        values = self.__dict__  # frozen: only attribute assignment is refused
        for name, check in self._checks.items():
            try:
                values[name] = check(values[name])
            except validate.Invalid as bad:
                raise _message_error(bad, name) from None
        self._check_consistency()

    def _check_consistency(self) -> None:
        """Rules that tie several fields together (override where there are some)."""


# ----------------------------------------------------------------------------- message types


def _def_name(cls: type) -> str:
    """A nested message's name in the schemas' ``$defs``: ``TruePosition`` -> ``true_position``."""
    return re.sub(r"(?<!^)([A-Z])", r"_\1", cls.__name__).lower()


def _objects(cls: type, what: str, fast: Callable[[Any], Any] | None = None) -> _Check:
    """Check of an array of nested ``cls`` objects (given as such or as JSON objects);
    ``fast``: a reader of a JSON object in the usual form that gives the same object, or None
    for any other (which the field-by-field checks then read)."""

    def check(value: Any) -> tuple:
        value = validate.plain(value)
        if not isinstance(value, list | tuple):
            raise validate.Invalid(f"expected {what}, got {validate.describe(value)}")
        if fast is not None:
            out = [fast(item) for item in value]
            if None not in out:
                return tuple(out)
        out = []
        for index, item in enumerate(value):
            try:
                out.append(item if isinstance(item, cls) else _build(cls, item))
            except MessageError as error:
                path = f"[{index}].{error.field}" if error.field else f"[{index}]"
                reason = "non_finite" if error.reason == "non_finite" else "invalid"
                raise validate.Invalid(error.detail, path, reason) from None
        return tuple(out)

    name = _def_name(cls)
    schema = {"type": "array", "items": {"$ref": f"#/$defs/{name}"}}
    return validate.with_schema(check, schema, {name: cls})


@dataclass(frozen=True)
class LevelRange(_Validated):
    """A spot's radiometric range had its IRED been driven at ``current_ma``: eq. 5 at that
    current (on-axis equivalent, m) and its σ, None where there is no estimate. Observations
    carry one per current level of a room whose robots use level codes (``Spot.levels``)."""

    current_ma: float
    distance_m: float | None
    sigma_m: float | None

    _docs: ClassVar[dict[str, str]] = {
        "current_ma": "Drive current this range assumes, mA.",
        "distance_m": (
            "Eq. 5 at that current: on-axis-equivalent camera-IRED range, m; null when there is "
            "no estimate."
        ),
        "sigma_m": "Standard deviation of distance_m, m; null exactly when distance_m is null.",
    }
    _checks: ClassVar[dict[str, _Check]] = {
        "current_ma": _positive_float,
        "distance_m": _optional(_positive_float),
        "sigma_m": _optional(_non_negative_float),
    }

    def _check_consistency(self) -> None:
        if (self.distance_m is None) != (self.sigma_m is None):
            raise MessageError(
                "invalid_field", "is null exactly when distance_m is null", "sigma_m"
            )


@dataclass(frozen=True)
class Spot(_Validated):
    """One IRED spot in one bracket: pixel position (distorted image, px) and its σ, unit ray
    in the room frame, off-axis angle θc, the ΔE_r/Δt slope (linear units per s) and its fit
    residual, the radiometric distance and σ (None: no estimate), the drive current assumed and
    flags (see SPOT_FLAGS; other lower-case names are allowed).

    Added in 1.1, optional: ``sigma_slope`` the slope's σ (None: not given), and ``levels``
    the range at each current level of the room's level codes (empty for on/off codes).
    Added in 1.2, optional: ``range_frames`` the frames of the bracket (indices in capture
    order) that the distance, slope and levels were formed from (empty: not given, or no
    radiometry in this message).
    Added in 1.3, optional: ``model_sigma_px`` the part of ``sigma_px`` that is the camera
    model's (the calibration's reprojection RMS): an error of the camera at that place, common
    to its frames and brackets there, not independent from message to message as the
    centroid's own noise is (None: not given); and, in a per-frame message,
    ``information_share`` this frame's share of what its bracket's frames together say of the
    spot's pixel (its centroid's 1/σ² over the sum of theirs; None: not given)."""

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
    sigma_slope: float | None = None
    levels: tuple[LevelRange, ...] = ()
    range_frames: tuple[int, ...] = ()
    model_sigma_px: float | None = None
    information_share: float | None = None

    _docs: ClassVar[dict[str, str]] = {
        "u_px": "Sub-pixel column of the spot centre in the (distorted) image, px.",
        "v_px": "Sub-pixel row of the spot centre, px.",
        "sigma_px": (
            "Standard deviation of the centre, px: the centroid's own noise and the camera "
            "model's error (model_sigma_px) together."
        ),
        "ray_world": "Unit direction from the camera centre towards the spot, room frame (Z up).",
        "theta_c_rad": "Angle between the ray and the optical axis, rad.",
        "slope": "Fitted slope of accumulated irradiance E_r against exposure, linear units per s.",
        "slope_residual": "RMS residual of that fit, linear units.",
        "distance_m": (
            "Radiometric camera-IRED distance, m (on-axis equivalent for the emitter); null when "
            "there is no estimate."
        ),
        "sigma_m": "Standard deviation of distance_m, m; null exactly when distance_m is null.",
        "current_ma": "IRED drive current assumed for the estimate, mA.",
        "flags": (
            "saturated, clipped, low_signal, no_estimate, merged, background_changed, or later "
            "additions."
        ),
        "sigma_slope": "Since 1.1, optional: standard deviation of slope, linear units per s.",
        "levels": (
            "Since 1.1, optional: for a room whose robots use current-level identity codes, the "
            "range had the IRED been driven at each of the room's levels (empty otherwise)."
        ),
        "range_frames": (
            "Since 1.2, optional: indices (capture order, from 0) of the bracket's frames the "
            "distance, slope and levels were formed from; empty when not given or when this "
            "message carries no radiometry (a per-frame message of the reference frame)."
        ),
        "model_sigma_px": (
            "Since 1.3, optional: the part of sigma_px that is the camera model's error (the "
            "calibration's reprojection RMS), px; sigma_px is its root sum of squares with the "
            "centroid's own noise. It is common to the camera's frames of one place, not "
            "independent from frame to frame; null: not given."
        ),
        "information_share": (
            "Since 1.3, optional, per-frame messages: this frame's share (0-1] of what its "
            "bracket's frames together say of the spot's pixel, its centroid's 1/sigma^2 over "
            "the sum of the bracket's frames' (as the camera's frames' noise goes with their "
            "exposure); a filter that takes each frame as independent counts model_sigma_px "
            "once per bracket by giving the frame model_sigma_px^2 / information_share. null: "
            "not given."
        ),
    }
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
        "sigma_slope": _optional(_non_negative_float),
        "levels": _objects(LevelRange, "an array of level ranges"),
        "range_frames": _list(_uint),
        "model_sigma_px": _optional(_non_negative_float),
        "information_share": _optional(_positive_float),
    }

    def _check_consistency(self) -> None:
        if (self.distance_m is None) != (self.sigma_m is None):
            raise MessageError(
                "invalid_field", "is null exactly when distance_m is null", "sigma_m"
            )


def _finite(value: Any) -> bool:
    return type(value) is float and value - value == 0.0  # inf - inf and NaN are NaN


def _range_pair(distance: Any, sigma: Any) -> bool:
    """A distance (> 0) and its σ (>= 0), finite floats, or both null."""
    if distance is None:
        return sigma is None
    return _finite(distance) and _finite(sigma) and distance > 0 and sigma >= 0


def _fast_level(data: Any) -> LevelRange | None:
    """A LevelRange from its JSON object in the form camera nodes write (finite floats or
    nulls), checked in one pass; None for anything else."""
    if type(data) is not dict:
        return None
    current = data.get("current_ma")
    distance, sigma = data.get("distance_m", MISSING), data.get("sigma_m", MISSING)
    if not (_finite(current) and current > 0 and _range_pair(distance, sigma)):
        return None
    msg = object.__new__(LevelRange)
    msg.__dict__.update(current_ma=current, distance_m=distance, sigma_m=sigma)
    return msg


def _fast_spot(data: Any) -> Spot | None:
    """A Spot from its JSON object in the form camera nodes write (floats where numbers are,
    a unit ray, no flags or valid ones, level ranges of that form, frame indices), checked in
    one pass, the same Spot the field-by-field checks make; None for anything else, which
    those checks then read (and say what is wrong). Decoding an observation's spots was most
    of the fusion node's decode time."""
    if type(data) is not dict:
        return None
    get = data.get
    u, v, slope = get("u_px"), get("v_px"), get("slope")
    sigma_px, theta, residual = get("sigma_px"), get("theta_c_rad"), get("slope_residual")
    current, ray = get("current_ma"), get("ray_world")
    if not (
        type(u) is float
        and type(v) is float
        and type(slope) is float
        and type(sigma_px) is float
        and type(theta) is float
        and type(residual) is float
        and type(current) is float
        and type(ray) is list
        and len(ray) == 3
    ):
        return None
    a, b, c = ray
    if not (type(a) is float and type(b) is float and type(c) is float):
        return None
    total = u + v + slope + sigma_px + theta + residual + current + a + b + c
    if not (
        total - total == 0.0  # all finite (a sum that overflows takes the long way)
        and sigma_px >= 0
        and theta >= 0
        and residual >= 0
        and current >= 0
        and abs(math.sqrt(a * a + b * b + c * c) - 1.0) <= _UNIT_TOLERANCE
    ):
        return None
    distance, sigma = get("distance_m", MISSING), get("sigma_m", MISSING)
    sigma_slope, model_sigma = get("sigma_slope"), get("model_sigma_px")
    share = get("information_share")
    if not _range_pair(distance, sigma) or not (
        (sigma_slope is None or (_finite(sigma_slope) and sigma_slope >= 0))
        and (model_sigma is None or (_finite(model_sigma) and model_sigma >= 0))
        and (share is None or (_finite(share) and share > 0))
    ):
        return None
    # Absent: the default (); given: a list, whose form is checked (null, "" or {} included).
    flags, levels, frames = get("flags", ()), get("levels", ()), get("range_frames", ())
    if type(flags) is not tuple:
        if type(flags) is not list or not all(type(f) is str and _FLAG.fullmatch(f) for f in flags):
            return None
        flags = tuple(flags)
    if type(levels) is not tuple:
        if type(levels) is not list:
            return None
        levels = tuple([_fast_level(item) for item in levels])
        if None in levels:
            return None
    if type(frames) is not tuple:
        if type(frames) is not list or not all(type(i) is int and i >= 0 for i in frames):
            return None
        frames = tuple(frames)
    msg = object.__new__(Spot)
    msg.__dict__.update(
        u_px=u,
        v_px=v,
        sigma_px=sigma_px,
        ray_world=(a, b, c),
        theta_c_rad=theta,
        slope=slope,
        slope_residual=residual,
        distance_m=distance,
        sigma_m=sigma,
        current_ma=current,
        flags=tuple(flags),
        sigma_slope=sigma_slope,
        levels=tuple(levels),
        range_frames=tuple(frames),
        model_sigma_px=model_sigma,
        information_share=share,
    )
    return msg


_WIRE_INT_END = 2**64  # the JSON parser of the checks reads larger integers as floats


def _read_levels(levels: list) -> tuple[LevelRange, ...] | None:
    out = []
    for level in levels:
        distance, sigma = level.distance_m, level.sigma_m
        if not (level.current_ma > 0 and _range_pair(distance, sigma)):
            return None
        msg = object.__new__(LevelRange)
        msg.__dict__.update(current_ma=level.current_ma, distance_m=distance, sigma_m=sigma)
        out.append(msg)
    return tuple(out)


def _read_spot(spot: Any) -> Spot | None:
    """The :class:`Spot` of ``spot`` if it passes every check of :class:`Spot`'s fields
    (finite numbers are given: JSON has no others, and an overflowing number is refused by
    the reader), else None."""
    a, b, c = spot.ray_world
    distance, sigma = spot.distance_m, spot.sigma_m
    sigma_slope, model, share = spot.sigma_slope, spot.model_sigma_px, spot.information_share
    flags, frames = spot.flags, spot.range_frames
    if not (
        spot.sigma_px >= 0
        and spot.theta_c_rad >= 0
        and spot.slope_residual >= 0
        and spot.current_ma >= 0
        and abs(math.sqrt(a * a + b * b + c * c) - 1.0) <= _UNIT_TOLERANCE
        and _range_pair(distance, sigma)
        and (sigma_slope is None or sigma_slope >= 0)
        and (model is None or model >= 0)
        and (share is None or share > 0)
        and (not frames or (min(frames) >= 0 and max(frames) < _WIRE_INT_END))
        and (not flags or all([_FLAG.fullmatch(f) for f in flags]))
    ):
        return None
    levels = _read_levels(spot.levels) if spot.levels else ()
    if levels is None:
        return None
    msg = object.__new__(Spot)
    msg.__dict__.update(
        u_px=spot.u_px,
        v_px=spot.v_px,
        sigma_px=spot.sigma_px,
        ray_world=(a, b, c),
        theta_c_rad=spot.theta_c_rad,
        slope=spot.slope,
        slope_residual=spot.slope_residual,
        distance_m=distance,
        sigma_m=sigma,
        current_ma=spot.current_ma,
        flags=tuple(flags),
        sigma_slope=sigma_slope,
        levels=levels,
        range_frames=tuple(frames),
        model_sigma_px=model,
        information_share=share,
    )
    return msg


def _uints(*values: int | None) -> bool:
    """Whether each of ``values`` is None or an integer the checks' parser reads as one."""
    for value in values:
        if value is not None and not 0 <= value < _WIRE_INT_END:
            return False
    return True


def _read_observation(payload: bytes | bytearray | memoryview | str) -> Observation | None:
    """An :class:`Observation` read straight from its JSON text by a typed reader (msgspec:
    parsing, types and required fields in one pass of compiled code) and checked field by
    field in plain floats: the same message, field for field and type for type, that
    :func:`decode` makes by its checks; None for anything those checks might refuse or read
    otherwise (another schema or version, a wrong type, a number out of range, a float where
    an integer is due, an id or flag of the wrong form), which :func:`decode` then reads the
    long way and, if it is wrong, says why. Half the time of the long way's parse and checks
    on the example room's and the hall's observations, after the node has been idle too."""
    try:
        wire = _WIRE_OBSERVATION.decode(payload)
    except (msgspec.MsgspecError, TypeError):
        return None
    match = _SCHEMA.fullmatch(wire.schema)
    if match is None or match[1] != _OBSERVATION_TYPE or int(match[2]) != SUPPORTED_MAJOR:
        return None
    exposures, frame_exposure = wire.exposures_s, wire.frame_exposure_s
    if not (
        wire.reference_exposure_s > 0
        and exposures
        and min(exposures) > 0
        and (frame_exposure is None or frame_exposure > 0)
        and _uints(wire.sequence, wire.timestamp_ns, wire.span_ns, wire.frame_index,
                   wire.frame_count, wire.span_start_ns)
        and validate.known_identifiers((wire.room, wire.camera))
    ):  # fmt: skip
        return None
    spots = tuple([_read_spot(spot) for spot in wire.spots])
    if None in spots:
        return None
    msg = object.__new__(Observation)
    msg.__dict__.update(
        room=wire.room,
        camera=wire.camera,
        sequence=wire.sequence,
        timestamp_ns=wire.timestamp_ns,
        reference_exposure_s=wire.reference_exposure_s,
        exposures_s=tuple(exposures),
        adapted=wire.adapted,
        spots=spots,
        span_ns=wire.span_ns,
        frame_index=wire.frame_index,
        frame_count=wire.frame_count,
        frame_exposure_s=wire.frame_exposure_s,
        span_start_ns=wire.span_start_ns,
        schema=_OBSERVATION_SCHEMA,
    )
    try:
        msg._check_consistency()
    except MessageError:
        return None
    return msg


@dataclass(frozen=True)
class Observation(_Validated):
    """What one camera saw in one exposure bracket. ``timestamp_ns``: capture time at
    mid-bracket; ``exposures_s``: the t_n used (``adapted``: they were changed because spots
    saturated or were too dim). Added in 1.1, optional: ``span_ns`` the bracket's length,
    from the start of its first exposure to the end of its last (``timestamp_ns`` is its
    middle; None: not given).

    Added in 1.2, optional: per-frame observations. ``frame_index`` (None: the message is a
    whole bracket's, as in 1.1) is this frame's place in its bracket ``sequence`` (capture
    order, from 0) of ``frame_count`` frames; ``timestamp_ns`` is then the frame's own
    mid-exposure time, the spots' pixels and rays are the frame's, and their radiometry (where
    there is some) is formed from the frames each spot's ``range_frames`` names.
    ``frame_exposure_s`` is the frame's exposure; ``span_start_ns`` the start of the first
    exposure the message's numbers used (``span_ns`` then runs from there to the end of this
    frame's exposure; None: the span is centred on ``timestamp_ns``, as for a bracket).

    Added in 1.3, optional: each spot's ``model_sigma_px``, the camera model's part of its
    ``sigma_px``, and in a per-frame message its ``information_share``."""

    room: str
    camera: str
    sequence: int
    timestamp_ns: int
    reference_exposure_s: float
    exposures_s: tuple[float, ...]
    adapted: bool
    spots: tuple[Spot, ...]
    span_ns: int | None = None
    frame_index: int | None = None
    frame_count: int | None = None
    frame_exposure_s: float | None = None
    span_start_ns: int | None = None
    schema: str = field(default="space.observation/1.3", init=False)

    _description: ClassVar[str] = (
        "What one camera saw in one exposure bracket. Published on {observations}. SI units; "
        "timestamps in integer nanoseconds. Readers ignore unknown fields (later minor versions "
        "only add optional fields)."
    )
    _docs: ClassVar[dict[str, str]] = {
        "sequence": "Bracket counter of this camera node, from 0.",
        "timestamp_ns": (
            "Capture time at mid-bracket, ns since the Unix epoch (or since the start of a "
            "simulation)."
        ),
        "reference_exposure_s": "Reference exposure t_r, s.",
        "exposures_s": "Exposures t_n compared with t_r in this bracket, s.",
        "adapted": "True when t_n were changed because spots saturated or were too dim.",
        "span_ns": (
            "Since 1.1, optional: the bracket's length, from the start of its first exposure to "
            "the end of its last, ns (timestamp_ns is its middle)."
        ),
        "frame_index": (
            "Since 1.2, optional: this message holds one frame, the frame_index-th (from 0, "
            "capture order) of bracket `sequence`; timestamp_ns is then that frame's "
            "mid-exposure time. null or absent: the message is a whole bracket's."
        ),
        "frame_count": "Since 1.2, optional: frames in the bracket of a per-frame message.",
        "frame_exposure_s": "Since 1.2, optional: the exposure of a per-frame message's frame, s.",
        "span_start_ns": (
            "Since 1.2, optional: start of the first exposure whose frame the message's numbers "
            "used, ns; span_ns runs from there. null: the span is centred on timestamp_ns."
        ),
    }
    _checks: ClassVar[dict[str, _Check]] = {
        "room": _id,
        "camera": _id,
        "sequence": _uint,
        "timestamp_ns": _uint,
        "reference_exposure_s": _positive_float,
        "exposures_s": _exposures,
        "adapted": _bool,
        "spots": _objects(Spot, "an array of spots", _fast_spot),
        "span_ns": _optional(_uint),
        "frame_index": _optional(_uint),
        "frame_count": _optional(_uint),
        "frame_exposure_s": _optional(_positive_float),
        "span_start_ns": _optional(_uint),
    }

    def _check_consistency(self) -> None:
        if self.frame_index is None:
            if self.frame_count is not None or self.frame_exposure_s is not None:
                raise MessageError("invalid_field", "is given only with frame_index", "frame_count")
            return
        if self.frame_count is None or self.frame_index >= self.frame_count:
            raise MessageError(
                "invalid_field",
                f"a per-frame message needs frame_count above frame_index {self.frame_index}",
                "frame_count",
            )

    @property
    def per_frame(self) -> bool:
        """Whether this message holds one frame (1.2) rather than a whole bracket."""
        return self.frame_index is not None

    @property
    def span_bounds_ns(self) -> tuple[int, int] | None:
        """(start, end) of the exposures the message's numbers used, ns; None: not given."""
        if self.span_ns is None:
            return None
        start = self.span_start_ns
        if start is None:
            start = self.timestamp_ns - self.span_ns // 2
        return start, start + self.span_ns


_OBSERVATION_SCHEMA = Observation.__dataclass_fields__["schema"].default
_OBSERVATION_TYPE = _OBSERVATION_SCHEMA.split("/")[0]

# The JSON type the typed reader (:func:`_read_observation`) takes for each field annotation of
# the messages it reads: an array where the message holds a tuple, a nested message's wire form.
_WIRE_TYPES: dict[str, Any] = {
    "str": str,
    "bool": bool,
    "int": int,
    "int | None": int | None,
    "float": float,
    "float | None": float | None,
    "tuple[float, float, float]": tuple[float, float, float],
    "tuple[float, ...]": list[float],
    "tuple[int, ...]": list[int],
    "tuple[str, ...]": list[str],
}


def _wire_struct(cls: type, *first: tuple[str, type]) -> type:
    """A msgspec Struct with the fields ``first`` and then ``cls``'s constructor fields, in
    JSON types: required where the message requires them, the message's default otherwise."""
    fields_: list[tuple] = list(first)
    for f in fields(cls):
        if f.init:
            kind = _WIRE_TYPES[f.type]
            fields_.append((f.name, kind) if f.default is MISSING else (f.name, kind, f.default))
    return msgspec.defstruct(f"_Wire{cls.__name__}", fields_)


_WireLevel = _wire_struct(LevelRange)
_WIRE_TYPES["tuple[LevelRange, ...]"] = list[_WireLevel]
_WireSpot = _wire_struct(Spot)
_WIRE_TYPES["tuple[Spot, ...]"] = list[_WireSpot]
_WIRE_OBSERVATION = msgspec.json.Decoder(_wire_struct(Observation, ("schema", str)))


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

    _description: ClassVar[str] = (
        "Health of one camera node, about once a second, on {camera_status}. Readers ignore "
        "unknown fields."
    )
    _docs: ClassVar[dict[str, str]] = {
        "frames": "Frames captured since the node started.",
        "brackets": "Brackets processed since the node started.",
        "errors": "Errors since the node started.",
        "last_error": "One-line text of the last error, or null.",
        "source": "Description of the frame source.",
    }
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
    the cameras whose observations went into it; ``velocity_covariance_m2_s2`` (optional,
    None where the publisher gives none) is the velocity's 3×3 covariance."""

    room: str
    robot: str
    track: int
    timestamp_ns: int
    position_m: tuple[float, float, float]
    covariance_m2: tuple[tuple[float, float, float], ...]
    velocity_m_s: tuple[float, float, float]
    cameras: tuple[str, ...]
    identity_bound: bool
    velocity_covariance_m2_s2: tuple[tuple[float, float, float], ...] | None = None
    schema: str = field(default="space.position/1", init=False)

    _description: ClassVar[str] = (
        "A fused robot IRED position on {position}, also answered by the fusion node's queryable "
        "on {all_positions}. Room frame: metres, Z up. Readers ignore unknown fields."
    )
    _docs: ClassVar[dict[str, str]] = {
        "robot": "Robot id from the room config once the identity is bound, track-<track> before.",
        "track": "Track number in the fusion node.",
        "timestamp_ns": "Time the estimate refers to, ns.",
        "covariance_m2": "3x3 covariance of position_m, m^2, rows.",
        "cameras": "Cameras whose observations went into this estimate.",
        "velocity_covariance_m2_s2": "Optional: 3x3 covariance of velocity_m_s, m^2/s^2, rows "
        "(null or absent where the publisher gives none).",
    }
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
        "velocity_covariance_m2_s2": _optional(_mat3),
    }

    def _check_consistency(self) -> None:
        unbound_name = f"{TRACK_PREFIX}{self.track}"
        if not self.identity_bound and self.robot != unbound_name:
            raise MessageError(
                "invalid_field", f"an unbound track is named {unbound_name!r}", "robot"
            )
        if self.identity_bound and self.robot.startswith(TRACK_PREFIX):
            raise MessageError("invalid_field", "a bound robot has its own id", "robot")


def fused_position(
    room: str,
    robot: str,
    track: int,
    timestamp_ns: int,
    position_m: list[float],
    covariance_m2: list[list[float]],
    velocity_m_s: list[float],
    cameras: tuple[str, ...],
    identity_bound: bool,
    velocity_covariance_m2_s2: list[list[float]] | None = None,
) -> Position:
    """A :class:`Position` from the fusion's own numbers (as numpy's ``tolist`` gives them:
    3 floats, 3 rows of 3), the same message the constructor makes, checked in one pass:
    known ids, non-negative integers, a name that agrees with the binding and finite floats of
    the right shapes. Anything else goes through the constructor, whose checks then say what
    is wrong. A fifth of the constructor's time: the fusion node makes hundreds a second."""
    rows = list(covariance_m2)
    if velocity_covariance_m2_s2 is not None:
        rows += velocity_covariance_m2_s2
    values = [*position_m, *velocity_m_s]
    for row in rows:
        values += row
    ok = (
        {*map(type, values)} == _FLOAT  # floats, and finite (as is their sum, or the long way)
        and (total := sum(values)) - total == 0.0
        and len(position_m) == len(velocity_m_s) == len(covariance_m2) == 3
        and {*map(len, rows)} == _THREE
        and len(rows) in (3, 6)
        and type(track) is int
        and type(timestamp_ns) is int
        and track >= 0
        and timestamp_ns >= 0
        and type(identity_bound) is bool
        and type(cameras) is tuple
        and type(robot) is str
        and (
            robot == f"{TRACK_PREFIX}{track}"
            if not identity_bound
            else not robot.startswith(TRACK_PREFIX)
        )
    )
    names = (room, robot, *cameras)
    if ok and not validate.known_identifiers(names):
        try:
            for name in names:
                _id(name)
        except validate.Invalid:
            ok = False
    if not ok:
        return Position(room=room, robot=robot, track=track, timestamp_ns=timestamp_ns,
                        position_m=position_m, covariance_m2=covariance_m2,
                        velocity_m_s=velocity_m_s, cameras=cameras, identity_bound=identity_bound,
                        velocity_covariance_m2_s2=velocity_covariance_m2_s2)  # fmt: skip
    msg = object.__new__(Position)
    msg.__dict__.update(
        room=room,
        robot=robot,
        track=track,
        timestamp_ns=timestamp_ns,
        position_m=tuple(position_m),
        covariance_m2=tuple(map(tuple, covariance_m2)),
        velocity_m_s=tuple(velocity_m_s),
        cameras=cameras,
        identity_bound=identity_bound,
        velocity_covariance_m2_s2=None
        if velocity_covariance_m2_s2 is None
        else tuple(map(tuple, velocity_covariance_m2_s2)),
        schema=_POSITION_SCHEMA,
    )
    return msg


_POSITION_SCHEMA = Position.__dataclass_fields__["schema"].default
_FLOAT, _THREE = {float}, {3}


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
    clock_offsets_s: Mapping[str, float] | None = None
    queued: int = 0
    range_ratios: Mapping[str, float] | None = None
    range_samples: Mapping[str, int] | None = None
    load: float | None = None
    schema: str = field(default="space.fusion_status/1", init=False)

    _description: ClassVar[str] = (
        "Health of the fusion node on {fusion_status}. Readers ignore unknown fields."
    )
    _docs: ClassVar[dict[str, str]] = {
        "observations_per_s": "Observations processed per second over the last status period.",
        "positions_per_s": "Positions published per second over the last status period.",
        "tracks": "Live tracks.",
        "dropped": (
            "Messages dropped since start, by reason (malformed_json, unknown_schema, "
            "unsupported_version, invalid_field, non_finite, unknown_camera, stale_timestamp, "
            "...)."
        ),
        "cameras": "Per camera id, timestamp_ns of its last observation.",
        "missing_cameras": "Configured cameras silent for longer than the camera timeout.",
        "clock_offsets_s": (
            "Per camera id, its clock's offset estimated from its observations against the "
            "others' (s, positive: ahead of the node's clock); observations of a camera ahead by "
            "more than the tracker's max_lag_s are dropped as clock_offset. Optional (null: "
            "not given)."
        ),
        "queued": "Observations waiting in the node's bounded input queue. Optional (0).",
        "range_ratios": (
            "Per camera id, the median over its last 200 samples of its radiometric range over "
            "the range the position two or more cameras solved predicts for it (1.0: "
            "consistent; 1.03: ranges 3 % long, its radiometry wants refitting). Optional "
            "(null: not given)."
        ),
        "range_samples": (
            "Per camera id, the samples range_ratios took since start. Optional (null)."
        ),
        "load": (
            "The share of the node's recent time spent fusing, 0 to 1 (each moment weighted by "
            "exp(-age / 50 ms); 0.2: busy a fifth of the time; near 1: observations come as "
            "fast as it fuses them or faster, and those that no longer fit its input queue "
            "are dropped as overload). Above 0.75 every observation goes through the input "
            "queue. Optional (null: not given)."
        ),
    }
    _checks: ClassVar[dict[str, _Check]] = {
        "room": _id,
        "timestamp_ns": _uint,
        "observations_per_s": _non_negative_float,
        "positions_per_s": _non_negative_float,
        "tracks": _uint,
        "dropped": _count_map,
        "cameras": _count_map,
        "missing_cameras": _list(_id),
        "clock_offsets_s": _optional(validate.mapping(_float, "an object of seconds")),
        "queued": _uint,
        "range_ratios": _optional(validate.mapping(_positive_float, "an object of ratios")),
        "range_samples": _optional(_count_map),
        "load": _optional(_non_negative_float),
    }


@dataclass(frozen=True)
class TruePosition(_Validated):
    """One simulated robot's true IRED position, room frame (m)."""

    robot: str
    position_m: tuple[float, float, float]

    _docs: ClassVar[dict[str, str]] = {
        "robot": "Robot id from the room config.",
        "position_m": "True IRED position, room frame, m.",
    }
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

    _description: ClassVar[str] = (
        "A simulated room's ground truth on {truth}: every robot's true IRED position at "
        "timestamp_ns, on the room's clock. Only simulators publish it (space demo); viewers draw "
        "it beside the fused positions, the estimator never reads it. Room frame: metres, Z up. "
        "Readers ignore unknown fields."
    )
    _docs: ClassVar[dict[str, str]] = {
        "timestamp_ns": "Time the positions hold at, ns on the room's clock.",
        "robots": "One entry per robot, each robot once.",
    }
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

    _description: ClassVar[str] = (
        "A simulated room's clock on {clock_grant}: the conductor lets simulated time run up to "
        "granted_ns once every simulated camera has asked for at least that much "
        "(space.sim_wait/1); repeated about twice a second. Outside {room}: it coordinates a "
        "simulated room's processes and is not recorded. Readers ignore unknown fields."
    )
    _docs: ClassVar[dict[str, str]] = {
        "granted_ns": "Simulated time granted so far, ns on the room's clock; it never goes back.",
    }
    _checks: ClassVar[dict[str, _Check]] = {"granted_ns": _uint}


@dataclass(frozen=True)
class ClockWait(_Validated):
    """A participant of a simulated room's clock (a simulated camera) blocked until the clock
    grants ``waiting_ns``; None: it is leaving and no longer to be waited for."""

    participant: str
    waiting_ns: int | None
    schema: str = field(default="space.sim_wait/1", init=False)

    _description: ClassVar[str] = (
        "A participant of a simulated room's clock (a simulated camera) on {clock_wait}: it is "
        "blocked until the clock grants waiting_ns (space.sim_grant/1); repeated while it waits. "
        "null: it is leaving and is no longer waited for. Readers ignore unknown fields."
    )
    _docs: ClassVar[dict[str, str]] = {
        "participant": "The participant's id (a camera id of the room).",
        "waiting_ns": "Simulated time it waits for, ns on the room's clock; null when leaving.",
    }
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
        raise MessageError(
            "invalid_field", f"expected a JSON object, got {validate.describe(data)}"
        )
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
        try:
            values[name] = value if check is None else check(value)
        except validate.Invalid as bad:
            raise _message_error(bad, name) from None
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
    values = msg.__dict__
    obj = {"schema": msg.schema}
    for name in _wire_fields(type(msg)):
        value = values[name]
        # A message's mappings are its checks' read-only views (validate.mapping).
        obj[name] = dict(value) if type(value) is MappingProxyType else value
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
    except (ValueError, RecursionError) as exc:  # bad UTF-8, bad JSON, a 5000-digit number
        raise MessageError("malformed_json", f"not UTF-8 JSON: {exc}") from None


def decode(payload: bytes | bytearray | memoryview | str, expected: type[M] | None = None) -> Any:
    """Parse and validate one message; ``expected`` (a message class) rejects other types.

    Any ``space.<type>/1`` or ``/1.<minor>`` is read as version 1, ignoring unknown fields.
    Raises MessageError with ``reason`` malformed_json, unknown_schema, unsupported_version,
    invalid_field or non_finite. An observation expected as such is first read by the typed
    reader (:func:`_read_observation`), which gives the same message or leaves it to the
    checks.
    """
    if expected is Observation and (fast := _read_observation(payload)) is not None:
        return fast
    return _decode_checked(payload, expected)


def _decode_checked(payload: bytes | bytearray | memoryview | str, expected: type | None) -> Any:
    """:func:`decode` the long way: parsed, then every field checked (and the reason given)."""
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

_DRAFT = "https://json-schema.org/draft/2020-12/schema"


def _documented_keys() -> dict[str, str]:
    """The keys a schema's description may name: each kind of KEYS, ``all_positions`` and
    ``room``, as documentation writes them."""
    keys = {kind: key_pattern(kind) for kind in KEYS}
    keys["all_positions"] = keys["position"].replace("<robot>", "*")
    keys["room"] = _PART.sub(r"<\1>", ROOM_KEY)
    return keys


def _object_schema(cls: type, defs: dict[str, Any]) -> dict[str, Any]:
    """The JSON Schema of a message class's object (its ``schema`` field aside); the
    ``$defs`` its fields refer to are added to ``defs``."""
    required = [name for name, default in _init_fields(cls) if default is MISSING]
    properties: dict[str, Any] = {}
    for name, check in cls._checks.items():
        properties[name] = validate.json_schema(check)
        if name in cls._docs:
            properties[name]["description"] = cls._docs[name]
        for def_name, definition in validate.json_defs(check).items():
            if def_name not in defs:
                defs[def_name] = None  # its place, before what it refers to
                is_class = isinstance(definition, type)
                defs[def_name] = _object_schema(definition, defs) if is_class else definition
    return {"type": "object", "required": required, "properties": properties}


def generate_schema(msg_type: type | str) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a message class or type name, made from its fields,
    their checks and their descriptions: what ships in ``space/schemas/``."""
    cls = MESSAGE_TYPES.get(msg_type, msg_type) if isinstance(msg_type, str) else msg_type
    if cls not in MESSAGE_TYPES.values():
        raise MessageError("unknown_schema", f"no schema for {msg_type!r}")
    name = _type_name(cls)
    short = name.split(".", 1)[1]
    defs: dict[str, Any] = {}
    body = _object_schema(cls, defs)
    pattern = f"^{re.escape(name)}/{SUPPORTED_MAJOR}(\\.[0-9]+)?$"
    doc = {
        "$schema": _DRAFT,
        "$id": f"urn:space:schema:{short}:{SUPPORTED_MAJOR}",
        "title": fields(cls)[-1].default,  # the version written, minor included
        "description": cls._description.format(**_documented_keys()),
        "type": "object",
        "required": ["schema", *body["required"]],
        "properties": {"schema": {"type": "string", "pattern": pattern}, **body["properties"]},
    }
    if defs:
        doc["$defs"] = defs
    return doc


def schema_text(msg_type: type | str) -> str:
    """:func:`generate_schema` as the text of its file."""
    return json.dumps(generate_schema(msg_type), indent=2, ensure_ascii=False) + "\n"


def write_schemas(folder: str | Path) -> list[Path]:
    """Write every message type's generated JSON Schema into ``folder``; returns the files."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, file_name in SCHEMA_FILES.items():
        path = out / file_name
        path.write_text(schema_text(name), encoding="utf-8")
        written.append(path)
    return written


def schema_document(msg_type: type | str) -> dict[str, Any]:
    """The shipped JSON Schema (draft 2020-12) of a message class or type name."""
    name = msg_type if isinstance(msg_type, str) else _type_name(msg_type)
    if name not in SCHEMA_FILES:
        raise MessageError("unknown_schema", f"no schema file for {name!r}")
    text = resources.files("space").joinpath("schemas", SCHEMA_FILES[name]).read_text("utf-8")
    return json.loads(text)


def main(argv: list[str] | None = None) -> int:
    """``python -m space.messages --write-schemas DIR``: write the generated JSON Schemas."""
    parser = argparse.ArgumentParser(
        prog="python -m space.messages", description="Write the messages' JSON Schema files."
    )
    parser.add_argument("--write-schemas", metavar="DIR", required=True, type=Path)
    args = parser.parse_args(argv)
    for path in write_schemas(args.write_schemas):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
