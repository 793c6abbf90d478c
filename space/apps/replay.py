"""Replaying recordings: fusion re-run offline from the recorded observations, or the
observations put back on the network with their original timing.

A recording (written by the recorder, read through ``space.viz.read_raw``) keeps every message
as it arrived. :func:`replay_offline` feeds its observations, in arrival order (what the live
fusion node saw) or in capture-time order, through :class:`FusionStep` — the fusion engine
(``space.fusion.engine.Fusion``) with parameters from a room configuration, which may differ
from the recorded run's — and compares the positions it computes with the positions recorded.
:func:`publish_recording` puts the observations back on a transport at their recorded arrival
times (scaled by ``speed``), restamped onto the current clock by a whole number of identity
code periods so that a fusion node accepts them and still decodes identities.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from space.config import RoomConfig, load_room
from space.errors import SpaceError
from space.fusion.errors import FusionError
from space.fusion.step import FusionStep, camera_models
from space.messages import MessageError, Observation, Position, decode, encode
from space.transport import Transport
from space.viz import CONFIG_ROOM_FILE, RawMessage, iter_raw, read_config, read_raw

ORDERS = ("arrival", "timestamp")


class ReplayError(SpaceError):
    """A recording cannot be replayed (nothing to replay, cameras without calibration...)."""


# ----------------------------------------------------------------------------- offline


@dataclass
class RobotReplay:
    """One robot's (or unbound track's) positions in a replay: how many were computed, the
    last one, and against the recorded positions of the same name and capture time: how many
    matched and the largest and RMS 3D difference (m); ``recorded`` positions in all."""

    name: str
    positions: int = 0
    last_timestamp_ns: int = 0
    last_position_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    recorded: int = 0
    matched: int = 0
    max_diff_m: float = 0.0
    sum_sq_m2: float = 0.0

    @property
    def rms_diff_m(self) -> float:
        return math.sqrt(self.sum_sq_m2 / self.matched) if self.matched else math.nan

    def to_json(self) -> dict[str, Any]:
        return {
            "robot": self.name,
            "positions": self.positions,
            "last_timestamp_ns": self.last_timestamp_ns,
            "last_position_m": list(self.last_position_m),
            "recorded": self.recorded,
            "matched": self.matched,
            "max_diff_m": self.max_diff_m if self.matched else None,
            "rms_diff_m": self.rms_diff_m if self.matched else None,
        }


@dataclass
class ReplayResult:
    """What an offline replay did: observations fed and refused (by reason), every computed
    position, and per-robot summaries (see :class:`RobotReplay`)."""

    observations: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    positions: list[Position] = field(default_factory=list)
    robots: dict[str, RobotReplay] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "observations": self.observations,
            "refused": dict(self.refused),
            "robots": [r.to_json() for r in sorted(self.robots.values(), key=lambda r: r.name)],
        }


def _recorded_positions(messages: Iterable[RawMessage]) -> dict[tuple[str, int], np.ndarray]:
    out = {}
    for msg in iter_raw(list(messages), ("position",)):
        try:
            pos = decode(msg.payload, Position)
        except MessageError:
            continue
        out[pos.robot, pos.timestamp_ns] = np.asarray(pos.position_m)
    return out


def observations_of(
    messages: Sequence[RawMessage], order: str = "arrival"
) -> tuple[list[Observation], dict[str, int]]:
    """The recorded observations that decode, in ``order`` (arrival | timestamp), and the
    count of those that did not, by reason."""
    if order not in ORDERS:
        raise ReplayError(f"replay: order must be one of {', '.join(ORDERS)}, got {order!r}")
    out, refused = [], {}
    for msg in iter_raw(messages, ("observations",)):
        try:
            out.append(decode(msg.payload, Observation))
        except MessageError as exc:
            refused[exc.reason] = refused.get(exc.reason, 0) + 1
    if order == "timestamp":
        out.sort(key=lambda o: o.timestamp_ns)
    return out, refused


def replay_offline(
    messages: Sequence[RawMessage],
    step: Callable[[Observation], list[Position]],
    *,
    order: str = "arrival",
) -> ReplayResult:
    """Feed the recorded observations through ``step`` and compare with the recorded
    positions (matched by robot name and capture time)."""
    observations, refused = observations_of(messages, order)
    if not observations:
        raise ReplayError("replay: the recording holds no observations")
    recorded = _recorded_positions(messages)
    result = ReplayResult(refused=refused)
    for name, _ in recorded:
        result.robots.setdefault(name, RobotReplay(name)).recorded += 1
    for obs in observations:
        try:
            positions = step(obs)
        except FusionError as exc:
            reason = "unknown_camera" if "unknown camera" in str(exc) else "refused"
            result.refused[reason] = result.refused.get(reason, 0) + 1
            continue
        result.observations += 1
        for pos in positions:
            result.positions.append(pos)
            robot = result.robots.setdefault(pos.robot, RobotReplay(pos.robot))
            robot.positions += 1
            robot.last_timestamp_ns = pos.timestamp_ns
            robot.last_position_m = pos.position_m
            before = recorded.get((pos.robot, pos.timestamp_ns))
            if before is not None:
                diff = float(np.linalg.norm(np.asarray(pos.position_m) - before))
                robot.matched += 1
                robot.max_diff_m = max(robot.max_diff_m, diff)
                robot.sum_sq_m2 += diff * diff
    return result


def format_result(result: ReplayResult) -> str:
    """A human-readable table of an offline replay."""
    lines = [f"{result.observations} observations replayed"]
    if result.refused:
        lines[0] += " (refused: " + ", ".join(f"{k} {v}" for k, v in result.refused.items()) + ")"
    for r in sorted(result.robots.values(), key=lambda r: r.name):
        x, y, z = r.last_position_m
        line = f"  {r.name}: {r.positions} positions, last ({x:.3f}, {y:.3f}, {z:.3f}) m"
        if r.recorded:
            line += f"; {r.matched}/{r.recorded} recorded positions matched"
            if r.matched:
                line += f", max diff {1e3 * r.max_diff_m:.3f} mm"
        lines.append(line)
    return "\n".join(lines)


# ----------------------------------------------------------------------------- onto the network


def code_period_ns(room: RoomConfig) -> int:
    """Duration of one full cycle of every robot's identity code (ns); shifting timestamps by
    a multiple of it keeps which IREDs were on."""
    lengths = [len(r.identity_code) for r in room.robots] or [1]
    return math.lcm(*lengths) * room.fusion.identity_cycle_ns


def restamp_shift_ns(first_ns: int, now_ns: int, period_ns: int) -> int:
    """The whole number of ``period_ns`` (ns, > 0) that brings ``first_ns`` nearest to
    ``now_ns`` (both ns on the room's clock): positive for a recording from the past, negative
    for one that lies ahead of the clock (the simulated room's clock starts in 2027), so that
    the first timestamp lands within half a period of ``now_ns`` either way. Integer
    arithmetic throughout: a span of years in ns is beyond a float's exact integers."""
    if period_ns <= 0:
        raise ReplayError(f"replay: the restamping period must be > 0 ns, got {period_ns}")
    periods, rest = divmod(now_ns - first_ns, period_ns)
    if 2 * rest >= period_ns:
        periods += 1
    return periods * period_ns


@dataclass
class PublishResult:
    """Messages published, the wall time it took (s), the recorded span it covered (s) and
    the shift applied to their timestamps (ns)."""

    published: int
    wall_s: float
    recorded_s: float
    shift_ns: int


def publish_recording(
    messages: Sequence[RawMessage],
    transport: Transport,
    *,
    speed: float = 1.0,
    restamp_period_ns: int | None = None,
    kinds: Sequence[str] = ("observations",),
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    now_ns: Callable[[], int] = time.time_ns,
    stop: Callable[[], bool] = lambda: False,
) -> PublishResult:
    """Publish the recorded messages of ``kinds`` on their keys, spaced as they arrived at the
    recorder divided by ``speed``. ``restamp_period_ns``: shift their ``timestamp_ns`` onto
    the current clock (``now_ns``) by a whole number of this period, forwards or backwards
    (see :func:`restamp_shift_ns`, :func:`code_period_ns`); None keeps them as recorded."""
    if not (math.isfinite(speed) and speed > 0):
        raise ReplayError(f"replay: speed must be > 0, got {speed}")
    chosen = list(iter_raw(messages, kinds))
    if not chosen:
        raise ReplayError(f"replay: the recording holds no {' or '.join(kinds)}")
    shift_ns = 0
    if restamp_period_ns:
        first = min((m.timestamp_ns for m in chosen if m.timestamp_ns is not None), default=None)
        if first is not None:
            shift_ns = restamp_shift_ns(first, now_ns(), restamp_period_ns)
    base_rx = chosen[0].received_ns
    start = clock()
    published = 0
    for msg in chosen:
        due = start + (msg.received_ns - base_rx) / 1e9 / speed
        wait = due - clock()
        if wait > 0:
            sleep(wait)
        if stop():
            break
        transport.publish(msg.key, _restamped(msg.payload, shift_ns))
        published += 1
    span_s = (chosen[published - 1].received_ns - base_rx) / 1e9 if published else 0.0
    return PublishResult(published, clock() - start, span_s, shift_ns)


def _restamped(payload: bytes, shift_ns: int) -> bytes:
    if not shift_ns:
        return payload
    try:
        msg = decode(payload)
    except MessageError:
        return payload
    if not hasattr(msg, "timestamp_ns"):
        return payload
    moved = {"timestamp_ns": msg.timestamp_ns + shift_ns}
    if getattr(msg, "span_start_ns", None) is not None:  # a per-frame observation's span
        moved["span_start_ns"] = msg.span_start_ns + shift_ns
    return encode(dataclasses.replace(msg, **moved))


# ----------------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``space replay``."""
    parser.add_argument("rrd", type=Path, help="recording made by `space record`")
    parser.add_argument(
        "--config", type=Path, help="room TOML (default: the one the recording keeps)"
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument(
        "--order", choices=ORDERS, default="arrival", help="order observations are fused in"
    )
    parser.add_argument(
        "--publish", action="store_true", help="put the observations back on Zenoh instead"
    )
    parser.add_argument("--speed", type=float, default=1.0, help="replay speed factor")
    parser.add_argument(
        "--keep-timestamps",
        action="store_true",
        help="publish the recorded timestamps (default: shifted onto the current clock)",
    )


def room_from_recording(path: str | Path, workdir: str | Path) -> RoomConfig:
    """The room configuration a recording keeps, with its cameras' calibration files,
    written out under ``workdir`` and loaded from there."""
    files = read_config(path)
    if CONFIG_ROOM_FILE not in files:
        raise ReplayError(f"{path}: the recording keeps no room configuration; give --config")
    for name, text in files.items():
        target = Path(workdir) / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text, encoding="utf-8")
    room = load_room(Path(workdir) / CONFIG_ROOM_FILE)
    missing = [cam.id for cam in room.cameras if not cam.calibration.is_file()]
    if missing:
        raise ReplayError(
            f"{path}: recorded without calibration files for {', '.join(missing)}; "
            "give --config with the room's calibrated cameras"
        )
    return room


def _publish(args: argparse.Namespace, messages: list[RawMessage]) -> int:
    from space.transport import open_transport

    if args.config is None:
        raise ReplayError("replay --publish: give --config ROOM.toml (where to publish)")
    room = load_room(args.config)
    with open_transport(room.zenoh) as transport:
        done = publish_recording(
            messages,
            transport,
            speed=args.speed,
            restamp_period_ns=None if args.keep_timestamps else code_period_ns(room),
        )
    line = (
        f"published {done.published} observations of {done.recorded_s:.1f} s in "
        f"{done.wall_s:.1f} s (timestamps shifted by {done.shift_ns / 1e9:.1f} s)"
    )
    print(json.dumps(dataclasses.asdict(done)) if args.json else line)
    return 0


def run(args: argparse.Namespace) -> int:
    """``space replay FILE.rrd [--json] [--config ROOM.toml]`` re-runs fusion (with the
    recording's own configuration unless one is given); ``--publish --config ROOM.toml
    [--speed X]`` puts the observations back on Zenoh."""
    messages = read_raw(args.rrd)
    if args.publish:
        return _publish(args, messages)
    with tempfile.TemporaryDirectory() as workdir:
        room = (
            load_room(args.config)
            if args.config is not None
            else room_from_recording(args.rrd, workdir)
        )
        step = FusionStep(room, camera_models(room))
    result = replay_offline(messages, step, order=args.order)
    print(json.dumps(result.to_json()) if args.json else format_result(result))
    return 0


if __name__ == "__main__":
    import sys

    from space.runtime import run_module

    sys.exit(run_module("space replay", __doc__.splitlines()[0], add_arguments, run))
