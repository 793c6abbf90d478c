"""The room's ``[fusion]`` keys reach the fusion engine under their own names and defaults."""

from __future__ import annotations

import dataclasses

import pytest

from space.config import EXAMPLE_ROOM, FusionParams, load_room
from space.fusion.errors import FusionError
from space.fusion.identity import IdentityConfig
from space.fusion.step import IDENTITY_KEYS, TRACKER_KEYS, fusion_configs
from space.fusion.tracker import TrackerConfig

# [fusion] keys the fusion node or step uses itself, not the tracker or identity decoder.
NODE_KEYS = {
    "use_height_prior",  # FusionStep gives the engine the robots' heights or none
    "max_timestamp_skew_s",
    "camera_timeout_s",
    "status_period_s",
    "realtime_priority",
}


def _changed(value: object) -> object:
    """A valid value other than ``value`` (the default) for a [fusion] key."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, str):
        return "cauchy" if value != "cauchy" else "huber"
    if isinstance(value, int):
        return value * 3 + 1
    return value * 1.5


def test_every_key_has_one_destination():
    keys = {f.name for f in dataclasses.fields(FusionParams)}
    assert set(TRACKER_KEYS) | set(IDENTITY_KEYS) | NODE_KEYS == keys
    assert not set(TRACKER_KEYS) & set(IDENTITY_KEYS)
    assert not (set(TRACKER_KEYS) | set(IDENTITY_KEYS)) & NODE_KEYS


def test_defaults_agree():
    params, tracker, identity = FusionParams(), TrackerConfig(), IdentityConfig()
    assert TRACKER_KEYS, "nothing to check"
    for key in TRACKER_KEYS:
        assert getattr(tracker, key) == getattr(params, key), key
    assert IDENTITY_KEYS, "nothing to check"
    for key in IDENTITY_KEYS:
        assert getattr(identity, key) == getattr(params, key), key
    assert fusion_configs(params, []) == (tracker, identity)


def test_every_key_reaches_the_engine_unchanged():
    defaults = FusionParams()
    changed = {key: _changed(getattr(defaults, key)) for key in (*TRACKER_KEYS, *IDENTITY_KEYS)}
    params = dataclasses.replace(defaults, **changed)
    tracker, identity = fusion_configs(params, [])
    assert TRACKER_KEYS, "nothing to check"
    for key in TRACKER_KEYS:
        assert getattr(tracker, key) == changed[key] != getattr(defaults, key), key
    assert IDENTITY_KEYS, "nothing to check"
    for key in IDENTITY_KEYS:
        assert getattr(identity, key) == changed[key] != getattr(defaults, key), key


def test_the_example_room_and_the_ireds_axis():
    room = load_room(EXAMPLE_ROOM)
    tracker, identity = fusion_configs(room.fusion, room.robots)
    assert tracker.gate_chi2 == room.fusion.gate_chi2
    assert identity.cycle_s == room.fusion.identity_cycle_ns / 1e9
    assert tracker.emitter_axis == tuple(room.robots[0].ired_axis)


def test_robots_pointing_different_ways_are_refused():
    room = load_room(EXAMPLE_ROOM)
    tilted = dataclasses.replace(room.robots[0], ired_axis=(0.0, 1.0, 0.0))
    with pytest.raises(FusionError, match="point different ways"):
        fusion_configs(room.fusion, [room.robots[0], tilted])
