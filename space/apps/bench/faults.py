"""``space bench faults``: what a real room does to its nodes, injected on purpose, with figures.

A room is started as it runs for real, every node its own process talking over Zenoh on
loopback (a free port, multicast scouting off): the router, camera nodes rendering the
simulated room in wall time, the fusion node, the recorder, and this process's own session as
a subscriber of observations, positions and the fusion status. Then each scenario injects one
fault, undoes it, and measures, all in wall time (``time.monotonic``):

A restarted node is *back* when it is up, that is when it reports itself: the router its
ready line, a camera node its first status message (sent once its Zenoh session is connected,
a subscriber of its observations known and its frame source open, before its first bracket),
the fusion node its first status (sent once it is subscribed and its queryable declared).
Recovery is reported from then (``recover_s``) and from the moment the process was spawned
(``recover_from_spawn_s``: the interpreter's start and imports, the configuration and
calibration files, the session, as well); ``startup_s`` has the moments in between, from the
spawn.

- ``camera_killed``: a camera node SIGKILLed and, ``down_s`` later, started again. Recovery:
  from the restarted node's up to the first position fused with its observations (its first
  bracket captured, processed, published and fused). Also when the fusion status named it
  missing (from the kill), and the positions the other cameras kept giving meanwhile.
- ``router_killed``: the router SIGKILLed and started again on the same port ``down_s``
  later. Recovery: from the new router's ready line to the first position heard (every node
  is a Zenoh client and reconnects by itself, with the [zenoh] ``reconnect_*`` backoff). The
  recording is read back afterwards: positions before and after are in it, and its largest
  gap between observations is the outage.
- ``fusion_killed``: the fusion node SIGKILLed and started again ``down_s`` later.
  Recovery: from the new node's up to its first position (a new track needs the tracker's
  ``confirm_updates`` updates; its identity comes back at once from the node's snapshot);
  also when the positions queryable answered again and when an identity was bound again.
- ``garbage``: ``count`` malformed messages on every key the fusion node and the recorder
  subscribe to (random bytes, truncated JSON, wrong types, NaN and infinities, huge arrays,
  deep nesting, a few payloads of several MB). Both must live on; the fusion node's dropped
  counters (by reason, from its status) must account for every one it received, and the
  resident memory growth of both is reported. Recovery: after the flood, the time to the next
  position.

Per scenario: ``survived`` (no process exited that the scenario did not kill), ``recover_s``,
``lost``/``sent`` (observations the cameras published, by their sequence numbers, that no
running fusion node could have had: not heard on the router, or heard while the fusion node was
down), and the RMS error (mm) of the positions against the simulated truth ``during`` the fault
and in the ``after_s`` seconds after recovery. The figures are wall-clock ones from this
machine, printed by the bench, never asserted by a timed test.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import random
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from space.apps.bench.faults_base import (
    FaultBenchError,
    FaultRoom,
    Restart,
    ScenarioResult,
    rss_mb,
    wait_until,
)
from space.config import EXAMPLE_ROOM, RoomConfig, load_room
from space.errors import SpaceError
from space.messages import (
    MessageError,
    Position,
    fusion_status_key,
    observations_key,
    parse_key,
    position_key,
    truth_key,
)

ROOM_SCENARIOS = ("camera_killed", "router_killed", "fusion_killed", "garbage")
SYNTHETIC_SCENARIOS = (
    "overload",
    "clock_offset",
    "recorder_disk_full",
)  # space.apps.bench.faults_load
SCENARIOS = (*ROOM_SCENARIOS, *SYNTHETIC_SCENARIOS, "link_degraded")  # the last: faults_link


def position_error_m(room: RoomConfig, pos: Position) -> float:
    """Distance (m) from a position to its robot's true IRED position at its capture time (the
    nearest robot's for a track not yet bound)."""
    t_s = pos.timestamp_ns * 1e-9
    robots = {r.id: r for r in room.robots}
    if pos.identity_bound and pos.robot in robots:
        return math.dist(pos.position_m, robots[pos.robot].position_m(t_s))
    return min(math.dist(pos.position_m, r.position_m(t_s)) for r in room.robots)


def rms_mm(room: RoomConfig, positions: list[Position]) -> float | None:
    if not positions:
        return None
    errors = [position_error_m(room, p) for p in positions]
    return 1e3 * math.sqrt(sum(e * e for e in errors) / len(errors))


def median_mm(room: RoomConfig, positions: list[Position]) -> float | None:
    """The median error (mm): the RMS of a few brackets a second is a few wild births'."""
    if not positions:
        return None
    return 1e3 * statistics.median(position_error_m(room, p) for p in positions)


def sent_and_heard(
    observations: list[tuple[float, str, int, int, int]], start: float, end: float
) -> tuple[int, list[tuple[float, str, int, int, int]]]:
    """Observations published in [start, end), and those of them heard. Each item is
    ``(arrival, camera, sequence, frame_index, frame_count)`` (a bracket message: frame 0 of 1).
    A camera's messages are numbered ``sequence * frame_count + frame_index`` (a per-frame
    camera publishes every frame of every bracket); a number not above the one before starts
    a new run (a restarted node counts from 0 again), and a gap within a run was lost."""
    sent = 0
    heard = []
    by_camera: dict[str, list[tuple[float, str, int, int, int]]] = {}
    for item in observations:
        by_camera.setdefault(item[1], []).append(item)

    def number(item: tuple[float, str, int, int, int]) -> int:
        return item[2] * item[4] + item[3]

    for items in by_camera.values():
        runs: list[list[tuple[float, str, int, int, int]]] = []
        for item in items:
            if not runs or number(item) <= number(runs[-1][-1]):
                runs.append([])
            runs[-1].append(item)
        for run in runs:
            inside = [i for i in run if start <= i[0] < end]
            if not inside:
                continue
            # the first of a run inside the window may follow others published before it
            before = [i for i in run if i[0] < start]
            first = number(before[-1]) + 1 if before else number(inside[0])
            sent += number(inside[-1]) - first + 1
            heard.extend(inside)
    return sent, heard


# ----------------------------------------------------------------------------- the room


# ----------------------------------------------------------------------------- scenarios


@dataclass(frozen=True)
class FaultOptions:
    """Timings of the scenarios (s, wall time) and the garbage scenario's count per key."""

    before_s: float = 2.0
    down_s: float = 3.0
    after_s: float = 3.0
    garbage_per_key: int = 100_000
    scenarios: tuple[str, ...] = SCENARIOS
    load: Any = None  # space.apps.bench.faults_load.LoadOptions (its defaults if None)


def _result(
    fr: FaultRoom,
    name: str,
    window: tuple[float, float, float],
    recovered: float | None,
    back: float | Restart,
    lost_while: tuple[float, float] | None = None,
    **details: Any,
) -> ScenarioResult:
    """The common figures: ``window`` = (fault, back, end of the after window); ``back``: when
    the fault was undone, or the restarted node (recovery from its up, and from its spawn)."""
    restart = back if isinstance(back, Restart) else None
    back = back.up if isinstance(back, Restart) else back
    fault, _, end = window
    with fr.heard.lock:
        observations = list(fr.heard.observations)
    sent, heard = sent_and_heard(observations, fault, end)
    unseen = 0
    if lost_while is not None:
        unseen = sum(1 for t, *_ in heard if lost_while[0] <= t < lost_while[1])
    split = recovered if recovered is not None else end
    during = fr.heard.positions_between(fault, split)
    after = fr.heard.positions_between(split, end)
    alive = fr.survivors()
    return ScenarioResult(
        name=name,
        survived=all(alive.values()),
        recover_s=None if recovered is None else round(recovered - back, 3),
        recover_from_spawn_s=None if recovered is None or restart is None
        else round(recovered - restart.spawned, 3),
        lost=sent - len(heard) + unseen,
        sent=sent,
        error_during_mm=rms_mm(fr.room, during),
        error_after_mm=rms_mm(fr.room, after),
        error_during_p50_mm=median_mm(fr.room, during),
        error_after_p50_mm=median_mm(fr.room, after),
        details={"processes_alive": alive, **details},
    )  # fmt: skip


def camera_killed(fr: FaultRoom, opts: FaultOptions) -> ScenarioResult:
    camera, other = fr.camera_ids[0], fr.camera_ids[-1]
    time.sleep(opts.before_s)
    fault = fr.kill(camera)

    def named_missing() -> float | None:
        with fr.heard.lock:
            return next((t for t, s in fr.heard.statuses
                         if t >= fault and camera in s.missing_cameras), None)  # fmt: skip

    missing_at = wait_until(named_missing, opts.down_s + 10.0)
    time.sleep(max(0.0, opts.down_s - (time.monotonic() - fault)))
    during = fr.heard.positions_between(fault, time.monotonic())
    back = fr.start_camera(camera)
    observed = fr.first_observation(camera, back.spawned)
    recovered = wait_until(
        lambda: fr.heard.first_position_after(back.up, lambda p: camera in p.cameras), 10.0
    )
    end = (recovered or back.up) + opts.after_s
    time.sleep(max(0.0, end - time.monotonic()))
    return _result(
        fr, "camera_killed", (fault, back.up, end), recovered, back,
        camera=camera,
        startup_s=_since(back.spawned, up=back.up, first_observation=observed,
                         first_position=recovered),
        missing_in_status_after_s=None if missing_at is None else round(missing_at - fault, 3),
        camera_timeout_s=fr.room.fusion.camera_timeout_s,
        positions_while_down=len(during),
        positions_while_down_from_other=sum(1 for p in during if p.cameras == (other,)),
        bound_while_down=sorted({p.robot for p in during if p.identity_bound}),
    )  # fmt: skip


def router_killed(fr: FaultRoom, opts: FaultOptions) -> ScenarioResult:
    time.sleep(opts.before_s)
    fault = fr.kill("router")
    time.sleep(opts.down_s)
    back = fr.start_router()
    recovered = wait_until(lambda: fr.heard.first_position_after(back.up), 20.0)
    end = (recovered or back.up) + opts.after_s
    time.sleep(max(0.0, end - time.monotonic()))
    return _result(
        fr, "router_killed", (fault, back.up, end), recovered, back,
        down_s=round(back.up - fault, 3),
        startup_s=_since(back.spawned, up=back.up, first_position=recovered),
    )  # fmt: skip


def fusion_killed(fr: FaultRoom, opts: FaultOptions) -> ScenarioResult:
    from space.client import latest_positions

    time.sleep(opts.before_s)
    fault = fr.kill("fusion")
    time.sleep(opts.down_s)
    restart = fr.start_fusion()
    back = restart.up
    recovered = wait_until(lambda: fr.heard.first_position_after(back), 20.0)
    answered = None
    while answered is None and time.monotonic() < back + 20.0:
        with contextlib.suppress(SpaceError):
            if latest_positions(fr.room, transport=fr.transport, timeout_s=0.5):
                answered = time.monotonic()
    bound = wait_until(
        lambda: fr.heard.first_position_after(back, lambda p: p.identity_bound), 20.0
    )
    end = max(recovered or back, answered or back) + opts.after_s
    time.sleep(max(0.0, end - time.monotonic()))
    return _result(
        fr, "fusion_killed", (fault, back, end), recovered, restart, lost_while=(fault, back),
        query_answered_after_s=None if answered is None else round(answered - back, 3),
        identity_bound_after_s=None if bound is None else round(bound - back, 3),
        startup_s=_since(restart.spawned, up=back, first_position=recovered,
                         identity_bound=bound, query_answered=answered),
    )  # fmt: skip


def _since(start: float, **moments: float | None) -> dict[str, float | None]:
    """Each moment (``time.monotonic``) as seconds after ``start``."""
    return {k: None if t is None else round(t - start, 3) for k, t in moments.items()}


# --- garbage


def garbage_payloads(rng: random.Random) -> Iterator[tuple[str, bytes]]:
    """Endless malformed payloads, each with its kind, in turn: random bytes, truncated JSON,
    wrong types, NaN and infinities; one in 100 a huge array (300 kB), one in 100 nested 100 000
    deep, one in 2000 of 4 MB."""
    valid = {
        "schema": "space.observation/1", "room": "demo", "camera": "cam0", "sequence": 1,
        "timestamp_ns": time.time_ns(), "reference_exposure_s": 0.002, "exposures_s": [0.009],
        "adapted": False, "spots": [],
    }  # fmt: skip
    text = json.dumps(valid)
    huge = json.dumps({**valid, "spots": [0] * 100_000}).encode()
    deep = ("[" * 100_000 + "]" * 100_000).encode()
    several_mb = b'{"schema": "space.observation/1", "x": "' + b"a" * 4_000_000 + b'"}'
    wrong = [
        {**valid, "sequence": "one"}, {**valid, "spots": {"a": 1}}, {**valid, "room": 7},
        {**valid, "exposures_s": "0.009"}, [valid], "observation", 12, None,
        {**valid, "schema": 5}, {**valid, "schema": "space.observation/9"},
    ]  # fmt: skip
    n = 0
    while True:
        n += 1
        kind = n % 4
        if n % 2000 == 0:
            yield "several_mb", several_mb
        elif n % 100 == 0:
            yield "huge_array", huge
        elif n % 100 == 50:
            yield "deep_nesting", deep
        elif kind == 0:
            yield "random_bytes", rng.randbytes(rng.randrange(1, 300))
        elif kind == 1:
            yield "truncated_json", text[: rng.randrange(1, len(text))].encode()
        elif kind == 2:
            yield "wrong_types", json.dumps(rng.choice(wrong)).encode()
        else:
            value = rng.choice(["NaN", "Infinity", "-Infinity", "1e400"])
            field_text = f'"reference_exposure_s": {value}'
            yield "non_finite", text.replace('"reference_exposure_s": 0.002', field_text).encode()


def garbage_keys(room: RoomConfig) -> list[str]:
    """Every key the fusion node (observations) and the recorder (the whole room) hear."""
    keys = [observations_key(room.room, c.id) for c in room.cameras]
    keys += [position_key(room.room, r.id) for r in room.robots]
    keys += [fusion_status_key(room.room), truth_key(room.room)]
    return keys


def garbage(fr: FaultRoom, opts: FaultOptions) -> ScenarioResult:
    """The flood: see the module notes."""
    assert fr.transport is not None
    time.sleep(opts.before_s)
    pids = {name: fr.children[name].proc.pid for name in ("fusion", "recorder")}
    rss_before = {name: rss_mb(pid) for name, pid in pids.items()}
    dropped_before = _last_dropped(fr)
    rng = random.Random(15)
    payloads = garbage_payloads(rng)
    keys = garbage_keys(fr.room)
    fault = time.monotonic()
    kinds: dict[str, int] = {}
    sent_to_fusion = 0
    for _ in range(opts.garbage_per_key):
        for key in keys:
            kind, payload = next(payloads)
            kinds[kind] = kinds.get(kind, 0) + 1
            fr.transport.publish(key, payload)
            sent_to_fusion += "/observations" in key
    back = time.monotonic()
    recovered = wait_until(lambda: fr.heard.first_position_after(back), 20.0)
    # the fusion node's status (once a second) shows what it dropped by then
    time.sleep(2.0 * fr.room.fusion.status_period_s + 0.5)
    dropped_after = _last_dropped(fr)
    dropped = {k: v - dropped_before.get(k, 0) for k, v in dropped_after.items()}
    dropped = {k: v for k, v in dropped.items() if v}
    rss_after = {name: rss_mb(pid) for name, pid in pids.items()}
    end = (recovered or back) + opts.after_s
    time.sleep(max(0.0, end - time.monotonic()))
    return _result(
        fr, "garbage", (fault, back, end), recovered, back,
        garbage_sent=sum(kinds.values()), garbage_kinds=kinds, keys=len(keys),
        garbage_to_fusion=sent_to_fusion, fusion_dropped=dropped,
        fusion_dropped_total=sum(dropped.values()),
        flood_s=round(back - fault, 3),
        rss_growth_mb={n: round(rss_after[n] - rss_before[n], 1) for n in pids},
    )  # fmt: skip


def _last_dropped(fr: FaultRoom) -> dict[str, int]:
    with fr.heard.lock:
        return dict(fr.heard.statuses[-1][1].dropped) if fr.heard.statuses else {}


RUNNERS: dict[str, Callable[[FaultRoom, FaultOptions], ScenarioResult]] = {
    "camera_killed": camera_killed,
    "router_killed": router_killed,
    "fusion_killed": fusion_killed,
    "garbage": garbage,
}


# ----------------------------------------------------------------------------- the bench


def run_faults(
    room: RoomConfig,
    opts: FaultOptions = FaultOptions(),
    *,
    workdir: Path | None = None,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Start the room, run the chosen scenarios in turn, stop the room; the report."""
    unknown = [s for s in opts.scenarios if s not in SCENARIOS]
    if unknown:
        raise FaultBenchError(
            f"unknown scenario {unknown[0]!r}; choose from {', '.join(SCENARIOS)}"
        )
    in_room = [s for s in opts.scenarios if s in ROOM_SCENARIOS]
    synthetic = tuple(s for s in opts.scenarios if s in SYNTHETIC_SCENARIOS)
    results: list[ScenarioResult] = []
    report: dict[str, Any] = {"cameras": [], "recording": {"valid": False}, "last_lines": {}}
    with contextlib.ExitStack() as stack:
        if workdir is None:
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="faults-")))
        if in_room:
            fr = FaultRoom(room, workdir)
            progress(
                f"starting the room: router, recorder, fusion node, {', '.join(fr.camera_ids)}"
            )
            try:
                fr.start()
                for name in in_room:
                    progress(f"scenario {name}")
                    results.append(RUNNERS[name](fr, opts))
            finally:
                report["last_lines"] = fr.close()
            report["cameras"] = list(fr.camera_ids)
            report["recording"] = recording_summary(fr.rrd)
        if synthetic:
            from space.apps.bench.faults_load import LoadOptions, run_load

            load = opts.load or LoadOptions()
            results += run_load(synthetic, load, workdir / "synthetic-room", progress)
        if "link_degraded" in opts.scenarios:
            from space.apps.bench.faults_link import link_degraded

            progress("scenario link_degraded (network namespaces)")
            results.append(link_degraded(workdir / "link"))
    return {
        **report,
        "reconnect_s": [room.zenoh.reconnect_initial_s, room.zenoh.reconnect_max_s],
        "scenarios": [r.to_json() for r in results],
    }


def recording_summary(rrd: Path) -> dict[str, Any]:
    """What the recorder's file holds after the run: messages by kind, and its largest gap
    between two observations (s, receive time)."""
    from space.viz import iter_raw, read_raw

    if not rrd.is_file():
        return {"valid": False}
    try:
        messages = read_raw(rrd)
    except SpaceError as exc:
        return {"valid": False, "error": str(exc)}
    kinds: dict[str, int] = {}
    for m in messages:
        with contextlib.suppress(MessageError):
            kind = parse_key(m.key).kind
            kinds[kind] = kinds.get(kind, 0) + 1
    stamps = sorted(m.received_ns for m in iter_raw(messages, ("observations",)))
    gap = max((b - a for a, b in itertools.pairwise(stamps)), default=0) / 1e9
    return {"valid": True, "messages": kinds, "largest_observation_gap_s": round(gap, 3)}


def _fmt(value: float | None, scale: str = "{:.2f}") -> str:
    return "—" if value is None else scale.format(value)


def format_report(report: dict[str, Any]) -> str:
    """The table the bench prints (errors: median / RMS, mm)."""
    lines = [
        f"{'scenario':<15} {'survived':>8} {'recover s':>9} {'from spawn':>10} {'lost/sent':>11} "
        f"{'error during mm':>17} {'error after mm':>17}",
        "-" * 93,
    ]
    for s in report["scenarios"]:
        lost = f"{s['lost']}/{s['sent']}"
        during = (
            f"{_fmt(s['error_during_p50_mm'], '{:.1f}')} / {_fmt(s['error_during_mm'], '{:.0f}')}"
        )
        after = f"{_fmt(s['error_after_p50_mm'], '{:.1f}')} / {_fmt(s['error_after_mm'], '{:.0f}')}"
        lines.append(
            f"{s['name']:<15} {'yes' if s['survived'] else 'NO':>8} {_fmt(s['recover_s']):>9} "
            f"{_fmt(s.get('recover_from_spawn_s')):>10} {lost:>11} {during:>17} {after:>17}"
        )
    lines.append(
        "(recovery from the node's up, and from its spawn; errors against the "
        "simulated truth: median / RMS)"
    )
    for s in report["scenarios"]:
        d = {k: v for k, v in s["details"].items() if k != "processes_alive"}
        lines.append(f"{s['name']}: " + ", ".join(f"{k} {v}" for k, v in d.items()))
    if report.get("cameras"):
        lines.append(f"recording: {report['recording']}")
    return "\n".join(lines)


def bench_room(calibration_dir: Path | None = None) -> RoomConfig:
    """The example room with calibrated simulated cameras: the files in ``calibration_dir``, or
    the demo's (calibrated once and cached)."""
    from space.apps.demo_room import default_cache_dir, demo_room, ensure_calibration

    base = load_room(EXAMPLE_ROOM)
    endpoint = "tcp/127.0.0.1:7447"  # replaced by a free port when the room starts
    if calibration_dir is None:
        probe = demo_room(base, endpoint=endpoint, calibration_dir=Path("."))
        calibration_dir = Path(ensure_calibration(probe, default_cache_dir()))
    return demo_room(base, endpoint=endpoint, calibration_dir=calibration_dir)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space bench faults``."""
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--scenario", action="append", choices=SCENARIOS, default=None,
                        help="run this scenario (repeatable; default all)")  # fmt: skip
    parser.add_argument("--garbage", type=int, default=100_000, metavar="N",
                        help="malformed messages per key in the garbage scenario")  # fmt: skip
    parser.add_argument("--down-s", type=float, default=3.0, help="how long a node stays down")
    parser.add_argument("--overload-s", type=float, default=30.0,
                        help="how long the overload scenario lasts (s)")  # fmt: skip
    parser.add_argument("--factor", type=int, default=10,
                        help="overload: this many times the room's rate")  # fmt: skip
    parser.add_argument("--keep", type=Path, default=None, help="keep logs and recording here")
    parser.add_argument("--calibration-dir", type=Path, default=None,
                        help="the cameras' calibration files (default: the demo's)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """``space bench faults [--json]``."""
    from space.apps.bench.faults_load import LoadOptions

    if args.garbage < 1 or not (0 < args.down_s < 60):
        raise FaultBenchError("--garbage must be >= 1 and --down-s between 0 and 60")
    if args.factor < 1 or not (0 < args.overload_s <= 3600):
        raise FaultBenchError("--factor must be >= 1 and --overload-s between 0 and 3600")
    opts = FaultOptions(
        down_s=args.down_s,
        garbage_per_key=args.garbage,
        scenarios=tuple(args.scenario or SCENARIOS),
        load=LoadOptions(overload_s=args.overload_s, factor=args.factor),
    )
    in_room = any(s in ROOM_SCENARIOS for s in opts.scenarios)
    if args.keep is not None:
        shutil.rmtree(args.keep, ignore_errors=True)
        os.makedirs(args.keep)
    report = run_faults(
        bench_room(args.calibration_dir) if in_room else load_room(EXAMPLE_ROOM),
        opts,
        workdir=args.keep,
        progress=lambda s: print(s, file=sys.stderr),
    )
    print(json.dumps(report) if args.json else format_report(report))
    return 0
