"""The fusion node's identity snapshot: which robot each track was, kept across a restart.

A restarted fusion node would otherwise name its tracks ``track-<n>`` until it has read each
robot's identity code afresh (a whole code period). With ``space fusion --snapshot FILE`` the
node writes, once per status period, every bound robot's last position and capture time
(``space.fusion_snapshot/1``, JSON, written beside and renamed into place so a kill never leaves
half a file). On start it reads the file back and checks it: this room, known robots, finite
positions, written at most ``MAX_AGE_S`` before the node's clock (and not after it). A file
that fails is refused in one line naming it and why, and the node decodes identities as
usual. What it accepts is remembered for ``MAX_AGE_S``: a new confirmed track within reach of
a remembered robot's last position (``MARGIN_M`` plus ``MAX_SPEED_M_S`` times the time since)
is bound to it at once, the nearest first, each robot once, never one the decoder has bound.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

from space.config import RoomConfig
from space.errors import SpaceError
from space.fusion.engine import Fusion
from space.messages import Position

SCHEMA = "space.fusion_snapshot/1"
MAX_AGE_S = 10.0
MAX_SPEED_M_S = 2.0
MARGIN_M = 0.3


class SnapshotError(SpaceError):
    """An identity snapshot that cannot be used (one line: the file and why)."""


@dataclass(frozen=True)
class Remembered:
    """A robot's last fused position (m, room frame) and its capture time (ns, room clock)."""

    robot: str
    position_m: tuple[float, float, float]
    timestamp_ns: int


def write_snapshot(path: Path, room: str, now_ns: int, robots: list[Remembered]) -> None:
    """Write the snapshot atomically (a file beside, then renamed)."""
    data = {
        "schema": SCHEMA,
        "room": room,
        "written_ns": now_ns,
        "robots": {
            r.robot: {"position_m": list(r.position_m), "timestamp_ns": r.timestamp_ns}
            for r in robots
        },
    }
    tmp = path.with_name(f".{path.name}.part")
    tmp.write_text(json.dumps(data), encoding="utf-8")
    os.replace(tmp, path)


def read_snapshot(path: Path, room: RoomConfig, now_ns: int) -> dict[str, Remembered]:
    """The robots a snapshot remembers; SnapshotError (naming the file and why) if it is not
    this room's, is malformed, or is stale (see the module notes)."""
    try:
        data = json.loads(path.read_bytes())
    except OSError as exc:
        raise SnapshotError(f"{path}: cannot read: {exc.strerror}") from None
    except ValueError as exc:
        raise SnapshotError(f"{path}: not JSON: {exc}") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise SnapshotError(f"{path}: not a {SCHEMA} file")
    if data.get("room") != room.room:
        raise SnapshotError(f"{path}: of room {data.get('room')!r}, not {room.room!r}")
    written = data.get("written_ns")
    if type(written) is not int:
        raise SnapshotError(f"{path}: written_ns must be an integer")
    age_s = (now_ns - written) / 1e9
    if not (-1.0 <= age_s <= MAX_AGE_S):
        raise SnapshotError(
            f"{path}: stale, written {age_s:.1f} s from now (at most {MAX_AGE_S} s)"
        )
    robots = data.get("robots")
    if not isinstance(robots, dict):
        raise SnapshotError(f"{path}: robots must be an object")
    known = {r.id for r in room.robots}
    out = {}
    for robot, entry in robots.items():
        where = f"{path}: robots.{robot}"
        if robot not in known:
            raise SnapshotError(f"{where}: no such robot in the room")
        if not isinstance(entry, dict):
            raise SnapshotError(f"{where}: must be an object")
        position, stamp = entry.get("position_m"), entry.get("timestamp_ns")
        if not (
            isinstance(position, list)
            and len(position) == 3
            and all(type(v) in (int, float) and math.isfinite(v) for v in position)
        ):
            raise SnapshotError(f"{where}.position_m: must be 3 finite numbers")
        if type(stamp) is not int or stamp > written:
            raise SnapshotError(f"{where}.timestamp_ns: must be an integer, not after written_ns")
        out[robot] = Remembered(robot, tuple(float(v) for v in position), stamp)
    return out


class Restorer:
    """Binds new tracks to the robots a snapshot remembers (see the module notes)."""

    def __init__(self, remembered: Mapping[str, Remembered], now_ns: int) -> None:
        self.remembered = dict(remembered)
        self.until_ns = now_ns + round(MAX_AGE_S * 1e9)
        self.restored: list[str] = []

    @property
    def active(self) -> bool:
        return bool(self.remembered)

    def apply(self, engine: Fusion, positions: list[Position], now_ns: int) -> list[Position]:
        """Bind what can be bound among ``positions``' unbound tracks; the positions renamed."""
        if now_ns > self.until_ns:
            self.remembered.clear()
            return positions
        candidates = []
        for pos in positions:
            if pos.identity_bound:
                self.remembered.pop(pos.robot, None)  # the decoder found it itself
                continue
            for robot, r in self.remembered.items():
                reach_m = MARGIN_M + MAX_SPEED_M_S * max(
                    0.0, (pos.timestamp_ns - r.timestamp_ns) / 1e9
                )
                distance_m = math.dist(pos.position_m, r.position_m)
                if distance_m <= reach_m:
                    candidates.append((distance_m, pos.track, robot))
        bound: dict[int, str] = {}
        for _, track, robot in sorted(candidates):
            if track in bound or robot not in self.remembered:
                continue
            if engine.identity.bind(track, robot):
                bound[track] = robot
                del self.remembered[robot]
                self.restored.append(robot)
        if not bound:
            return positions
        return [
            replace(p, robot=bound[p.track], identity_bound=True) if p.track in bound else p
            for p in positions
        ]


def remembered_now(engine: Fusion, now_ns: int) -> list[Remembered]:
    """Every bound track's robot, last position and capture time."""
    return [
        Remembered(e.robot_id, tuple(float(v) for v in e.position_m), e.timestamp_ns)
        for e in engine.estimates(now_ns)
        if e.robot_id is not None
    ]
