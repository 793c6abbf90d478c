"""The names a recording is written and read by: the application id, the timelines, the
entity roots of the raw messages and the configuration, entity path parts; and the error of
the visualisation package.
"""

from __future__ import annotations

import rerun as rr

from space.errors import SpaceError

APPLICATION_ID = "space"
CAPTURE_TIMELINE = "capture_time"
SEQUENCE_TIMELINE = "sequence"
RAW_ROOT = "raw"
CONFIG_ROOT = "config"
CONFIG_ROOM_FILE = "room.toml"


class VizError(SpaceError):
    """A recording cannot be opened, served, written or read."""


def path_part(name: str) -> str:
    """``name`` escaped as one part of an entity path."""
    return rr.escape_entity_path_part(name)


def raw_entity(key: str) -> str:
    """Entity path of the raw messages received on ``key``."""
    return "/".join([RAW_ROOT, *(path_part(p) for p in key.split("/"))])
