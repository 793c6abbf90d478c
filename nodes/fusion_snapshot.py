"""The fusion node's identity snapshot: which robot each track was, kept across a restart.

A restarted fusion node would otherwise name its tracks ``track-<n>`` until it has read each
robot's identity code afresh (a whole code period). With ``space fusion --snapshot FILE`` the
node writes, once per status period, every bound robot's last position, velocity and capture
time (``space.fusion_snapshot/1``, JSON, written beside and renamed into place so a kill never
leaves half a file; a file without velocities, as first written, is read with none). On start
it reads the file back and checks it: this room, known robots, finite numbers, written at most
``MAX_AGE_S`` before the node's clock (and not after it). A file that fails is refused in one
line naming it and why, and the node decodes identities as usual.

What it accepts is remembered for ``MAX_AGE_S``. A robot is predicted from its last position
and velocity to a new track's capture time, within a reach of ``MARGIN_M`` plus
½ ``MAX_ACCELERATION_M_S2`` t², t the time since (how far a robot that accelerates no harder
can have strayed from that straight line). A new confirmed track is bound to a remembered
robot at once only when the pairing is unambiguous: the track is within that robot's reach and
no other remembered robot's, and no other live unbound track is within that robot's reach.
Anything else (robots that were close, or a gap long enough that the reaches overlap) is left
to the identity codes, so a snapshot never swaps two robots; robots the decoder has bound are
never rebound.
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
MAX_ACCELERATION_M_S2 = 2.0
MARGIN_M = 0.1


class SnapshotError(SpaceError):
    """An identity snapshot that cannot be used (one line: the file and why)."""


@dataclass(frozen=True)
class Remembered:
    """A robot's last fused position (m, room frame), its capture time (ns, room clock) and
    its velocity (m/s, room frame; zero where the file had none)."""

    robot: str
    position_m: tuple[float, float, float]
    timestamp_ns: int
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def predicted_m(self, timestamp_ns: int) -> tuple[float, float, float]:
        """Where the robot is at ``timestamp_ns`` had it kept its velocity (m)."""
        dt_s = max(0.0, (timestamp_ns - self.timestamp_ns) / 1e9)
        return tuple(p + v * dt_s for p, v in zip(self.position_m, self.velocity_m_s, strict=True))

    def reach_m(self, timestamp_ns: int) -> float:
        """How far from :meth:`predicted_m` the robot can be at ``timestamp_ns`` (m)."""
        dt_s = max(0.0, (timestamp_ns - self.timestamp_ns) / 1e9)
        return MARGIN_M + 0.5 * MAX_ACCELERATION_M_S2 * dt_s * dt_s


def write_snapshot(path: Path, room: str, now_ns: int, robots: list[Remembered]) -> None:
    """Write the snapshot atomically (a file beside, then renamed)."""
    data = {
        "schema": SCHEMA,
        "room": room,
        "written_ns": now_ns,
        "robots": {
            r.robot: {
                "position_m": list(r.position_m),
                "velocity_m_s": list(r.velocity_m_s),
                "timestamp_ns": r.timestamp_ns,
            }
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
        velocity = entry.get("velocity_m_s", [0.0, 0.0, 0.0])
        for name, value in (("position_m", position), ("velocity_m_s", velocity)):
            if not (
                isinstance(value, list)
                and len(value) == 3
                and all(type(v) in (int, float) and math.isfinite(v) for v in value)
            ):
                raise SnapshotError(f"{where}.{name}: must be 3 finite numbers")
        if type(stamp) is not int or stamp > written:
            raise SnapshotError(f"{where}.timestamp_ns: must be an integer, not after written_ns")
        out[robot] = Remembered(
            robot, tuple(float(v) for v in position), stamp, tuple(float(v) for v in velocity)
        )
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
        for pos in positions:
            if pos.identity_bound:
                self.remembered.pop(pos.robot, None)  # the decoder found it itself
        if not self.remembered or all(p.identity_bound for p in positions):
            return positions
        near = {  # (track, robot): every live unbound track within a remembered robot's reach
            (e.track_id, robot)
            for e in engine.estimates(now_ns)
            if e.robot_id is None
            for robot, r in self.remembered.items()
            if math.dist(e.position_m, r.predicted_m(e.timestamp_ns)) <= r.reach_m(e.timestamp_ns)
        }
        bound: dict[int, str] = {}
        for track, robot in sorted(near):
            alone = all(t == track for t, r in near if r == robot) and all(
                r == robot for t, r in near if t == track
            )
            if alone and engine.identity.bind(track, robot):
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
        Remembered(
            e.robot_id,
            tuple(float(v) for v in e.position_m),
            e.timestamp_ns,
            tuple(float(v) for v in e.velocity_m_s),
        )
        for e in engine.estimates(now_ns)
        if e.robot_id is not None
    ]
