"""``space demo``: a simulated room run end to end as separate processes over Zenoh, scored.

What runs (each its own process, all on loopback unless told otherwise): the room's Zenoh
router (``space router``), one camera node per camera, the fusion node and the recorder
(writing ``space-demo.rrd``). This process conducts the room's simulated clock, publishes the
simulated truth for the recording (``space/<room>/sim/truth``), listens to observations and
positions, shows progress, and at the end prints per robot the error of the fused positions
against the true trajectories and the observation -> position latency
(:mod:`space.apps.demo_summary`).

Time: four cameras rendering 25 brackets/s each cannot run in real time on a small machine, so
the room runs in *simulated time*, shared by every process (:mod:`space.simclock`): time moves
on when every camera has rendered its frame, never faster than real time. ``--seconds`` is
simulated time; the summary says how long it took. Latency is wall time: how long the fusion
node took to turn an observation into positions, as one subscriber hears both.

Scheduling: the cameras render on every core there is, and whatever else runs on the machine
runs too; the parts an observation passes through on its way to a position (the router, the
fusion node and this process's own Zenoh session, which hears both) run under Linux
``SCHED_FIFO`` at ``--realtime-priority`` (default 10; :mod:`space.realtime`) so they do not
wait behind the renderers. The cameras and the recorder stay at normal priority. Where
``SCHED_FIFO`` is not permitted (it needs root, ``CAP_SYS_NICE`` or an RTPRIO limit) the demo
says so in one line and runs everything at normal priority; ``--no-realtime`` does that on
purpose, to compare. The summary says each node's scheduling as the node reported it.

Calibration: the nodes only know what calibration files say. Unless ``--calibration-dir`` is
given, the room's cameras are calibrated from simulated captures with seeds of their own, once,
and cached (:mod:`space.apps.demo_room`; about a minute for four cameras here).

Stopping: Ctrl-C (or SIGTERM) ends the run early; the cameras stop at once (a bracket they were
taking is dropped, its observation never published), the fusion node and recorder drain, the
recording gets its footer and the summary is printed. A second Ctrl-C kills what is left. A
node that fails (its one-line error is shown) is left out and the others go on; if the router,
fusion node or recorder fails the run ends cleanly.

``--exec-prefix ROLE=COMMAND`` runs a node through a launcher (``ip netns exec NS``, ``ssh
HOST`` with the same installation there), ROLE being ``router``, ``fusion``, ``record`` or a
camera id; with ``--router-listen`` naming an address every host can reach, that spreads the
room over several hosts.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import re
import shlex
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from space.acl import room_identities
from space.apps.demo_room import (
    calibration_folder,
    default_cache_dir,
    demo_room,
    ensure_calibration,
    is_calibrated,
    write_room,
)
from space.apps.demo_summary import Summary, format_summary, summarise
from space.apps.keys import router_hosts
from space.config import EXAMPLE_ROOM, RoomConfig, SecuritySettings, load_room
from space.credentials import init_folder
from space.errors import SpaceError
from space.messages import (
    MessageError,
    Observation,
    Position,
    TruePosition,
    Truth,
    all_observations_key,
    all_positions_key,
    decode,
    encode,
    truth_key,
)
from space.processes import Child, Progress, free_port
from space.realtime import check_priority, current_scheduling, realtime_priority
from space.security import session_security
from space.simclock import ClockConductor
from space.transport import Transport, open_transport

STARTUP_S = 120.0  # a node has this long to say it is ready (imports, calibration files)
STOP_S = 15.0  # a node has this long to stop after SIGTERM before it is killed
NO_PROGRESS_S = 60.0  # the run ends when simulated time has not moved for this long
TRUTH_PERIOD_NS = 40_000_000  # simulated truth is published at most every 40 ms
# The room's simulated clock starts here (2027-01-15 08:00:00 UTC), whole periods of the example
# room's trajectories and identity codes after the epoch: every run replays the same stretch of
# the room's life, so runs with the same options see the same frames.
ROOM_START_NS = 1_800_000_000 * 10**9
ROUTER_READY = "router of room"
REALTIME_PRIORITY = 10  # SCHED_FIFO priority of the router, the fusion node and the listener
_SCHEDULING = re.compile(r"\b(SCHED_FIFO \d+|normal) scheduling$")


class DemoError(SpaceError):
    """The demo cannot start or run (bad options, a node that does not start)."""


@dataclass(frozen=True)
class DemoOptions:
    """What ``space demo`` runs (see :func:`add_arguments` for each option)."""

    seconds: float = 30.0
    cameras: int | None = None
    robots: int | None = None
    seed: int = 0
    rrd: Path = Path("space-demo.rrd")
    config: Path = EXAMPLE_ROOM
    calibration_dir: Path | None = None
    cache_dir: Path | None = None
    router_listen: str | None = None
    exec_prefix: dict[str, tuple[str, ...]] = field(default_factory=dict)
    positions_out: Path | None = None
    max_speed: float = 1.0
    log_dir: Path | None = None
    realtime_priority: int = REALTIME_PRIORITY
    secure: bool = False


def _node_argv(opts: DemoOptions, role: str, *args: str) -> list[str]:
    prefix = list(opts.exec_prefix.get(role, ()))
    return [*prefix, sys.executable, "-m", *args]


# ----------------------------------------------------------------------------- listening


class Listener:
    """What the demo hears: observations (count per camera, first arrival per timestamp) and
    positions (with their arrival times), all on the wall clock."""

    def __init__(self, room: RoomConfig, positions_out: TextIO | None) -> None:
        self.room = room
        self.lock = threading.Lock()
        self.observations = {c: 0 for c in room.camera_ids}
        self.observation_arrivals_ns: dict[int, int] = {}
        self.positions: list[tuple[int, Position]] = []
        self.bound: set[str] = set()
        self.bad = 0
        self.scheduling: str | None = None  # of the thread its position callback runs on
        self._out = positions_out

    def on_observation(self, key: str, payload: bytes) -> None:
        arrived = time.time_ns()
        try:
            obs = decode(payload, Observation)
        except MessageError:
            self.bad += 1
            return
        with self.lock:
            self.observations[obs.camera] = self.observations.get(obs.camera, 0) + 1
            self.observation_arrivals_ns.setdefault(obs.timestamp_ns, arrived)

    def on_position(self, key: str, payload: bytes) -> None:
        arrived = time.time_ns()
        try:
            pos = decode(payload, Position)
        except MessageError:
            self.bad += 1
            return
        if self.scheduling is None:
            self.scheduling = current_scheduling()
        with self.lock:
            self.positions.append((arrived, pos))
            if pos.identity_bound:
                self.bound.add(pos.robot)
            if self._out is not None:
                self._out.write(payload.decode() + "\n")

    def start(self, transport: Transport) -> list:
        return [
            transport.subscribe(all_observations_key(self.room.room), self.on_observation),
            transport.subscribe(all_positions_key(self.room.room), self.on_position),
        ]


def end_of_run_ns(room: RoomConfig, start_ns: int, seconds: float) -> int:
    """Where the room's clock stops: just before the first bracket start at or after
    ``seconds``, when every camera paces the same bracket rate (the cameras then end waiting
    for their next bracket, not inside one, and a run with the same options ends the same)."""
    rates = {cam.bracket.rate_hz for cam in room.cameras}
    if len(rates) != 1 or None in rates:
        return start_ns + round(seconds * 1e9)
    period_ns = round(1e9 / rates.pop())
    return start_ns + math.ceil(seconds * 1e9 / period_ns) * period_ns - 1


def truth_payload(room: RoomConfig, timestamp_ns: int) -> bytes:
    """A ``space.truth/1`` message: every robot's true IRED position at ``timestamp_ns``."""
    t_s = timestamp_ns * 1e-9
    robots = tuple(TruePosition(r.id, r.position_m(t_s)) for r in room.robots)
    return encode(Truth(room.room, timestamp_ns, robots))


# ----------------------------------------------------------------------------- the run


class _Interrupt:
    """SIGINT/SIGTERM: the first asks the run to end, a second kills the nodes."""

    def __init__(self, children: list[Child]) -> None:
        self.requested = threading.Event()
        self.children = children

    def handler(self, signum: int, frame: object) -> None:
        if self.requested.is_set():
            for child in self.children:
                child.stop(signal.SIGKILL)
            raise KeyboardInterrupt
        self.requested.set()

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {s: signal.signal(s, self.handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


class DemoRun:
    """One run of the demo (see the module notes); :func:`run_demo` drives it."""

    def __init__(self, opts: DemoOptions, progress: Progress, run_dir: Path) -> None:
        self.opts = opts
        self.progress = progress
        self.run_dir = run_dir
        self.log_dir = Path(opts.log_dir) if opts.log_dir else run_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []
        self.cameras: dict[str, Child] = {}
        self.notes: list[str] = []
        self.interrupt = _Interrupt(self.children)
        self.conductor: ClockConductor | None = None
        self._last_truth_ns = -(10**18)
        self._stopped = False
        self.ended_wall_s = time.monotonic()
        self.priority = 0  # what the router, the fusion node and the listener run at

    # --- scheduling ----------------------------------------------------------------------

    def choose_priority(self) -> int:
        """The option's real-time priority if this process may use it, else 0 (one line says
        so). The main thread stays at normal priority, so the processes it starts do too."""
        wanted = self.opts.realtime_priority
        with realtime_priority(wanted) as problem:
            if problem is None:
                return wanted
        self.progress.say(f"{problem}; the router, fusion node and listener run at normal "
                          "priority")  # fmt: skip
        return 0

    def listen(self, room: RoomConfig, listener: Listener) -> tuple[Transport, list]:
        """The listener's Zenoh session and subscriptions (their handles), with their threads
        (Zenoh's, and the one each subscription's callbacks run on) under ``SCHED_FIFO`` at
        ``self.priority``: they inherit it from this thread, which then goes back to normal."""
        with realtime_priority(self.priority):
            transport = open_transport(room.zenoh, session_security(room, "sim"))
            try:
                return transport, listener.start(transport)
            except BaseException:
                transport.close()
                raise

    def node_scheduling(self, listener: Listener) -> dict[str, str]:
        """Each node's scheduling as its log says (cameras as one entry when they agree) and
        the listener's."""
        found = {}
        for child in self.children:
            with contextlib.suppress(OSError):
                for line in (self.log_dir / f"{child.name}.log").read_text().splitlines():
                    if match := _SCHEDULING.search(line.strip()):
                        found[child.name] = match.group(1)
                        break
        if listener.scheduling is not None:
            found["listener"] = listener.scheduling
        cameras = {name: found.pop(name) for name in list(found) if name.startswith("camera ")}
        if len(set(cameras.values())) == 1:
            cameras = {"cameras": next(iter(cameras.values()))}
        order = ["router", "fusion node", "listener", *cameras, "recorder"]
        found.update(cameras)
        return {name: found[name] for name in order if name in found}

    # --- setup ---------------------------------------------------------------------------

    def prepare_room(self) -> RoomConfig:
        opts = self.opts
        base = load_room(opts.config)
        scheme = "tls" if opts.secure else "tcp"
        endpoint = opts.router_listen or f"{scheme}/127.0.0.1:{free_port()}"
        calibration = opts.calibration_dir
        if calibration is None:
            probe = demo_room(base, endpoint=endpoint, calibration_dir=self.run_dir,
                              cameras=opts.cameras, robots=opts.robots, seed=opts.seed)  # fmt: skip
            cache = opts.cache_dir or default_cache_dir()
            fresh = not is_calibrated(probe, calibration_folder(probe, cache))
            if fresh:
                self.progress.say(
                    f"calibrating the {len(probe.cameras)} simulated cameras from simulated "
                    f"captures (once; kept in {cache})"
                )
            started = time.monotonic()
            calibration = ensure_calibration(
                probe, cache, progress=lambda step: self.progress.status(f"calibrating: {step}")
            )
            if fresh:
                self.progress.say(f"calibrated in {time.monotonic() - started:.0f} s")
        room = demo_room(base, endpoint=endpoint, calibration_dir=Path(calibration),
                         cameras=opts.cameras, robots=opts.robots, seed=opts.seed,
                         realtime_priority=self.priority)  # fmt: skip
        for cam in room.cameras:
            if not cam.calibration.is_file():
                self.notes.append(f"{cam.id}: no calibration file {cam.calibration}")
        if opts.secure:
            room = self.secure(room)
        return write_room(room, self.run_dir / "room.toml")

    def secure(self, room: RoomConfig) -> RoomConfig:
        """``room`` with its security on: a CA and every node's key and certificate made in
        the run's temporary folder (gone with it), mutual TLS and the router's access
        control."""
        folder = self.run_dir / "keys"
        room = dataclasses.replace(room, security=SecuritySettings(True, folder))
        idents = room_identities(room)
        init_folder(folder, room.room, [(i, router_hosts(room) if i == "router" else ())
                                        for i in idents])  # fmt: skip
        self.notes.append(
            f"secure: mutual TLS only, the router's access control for {len(idents) - 1} "
            "identities (keys made for this run only)"
        )
        return room

    def spawn(self, name: str, role: str, args: list[str], ready_text: str = "ready") -> Child:
        child = Child(name, _node_argv(self.opts, role, *args), self.log_dir / f"{name}.log",
                      ready_text)  # fmt: skip
        self.children.append(child)
        return child

    def wait_ready(self, children: list[Child], what: str) -> None:
        deadline = time.monotonic() + STARTUP_S
        while not all(c.ready.is_set() for c in children):
            for c in children:
                if not c.running() and not c.ready.is_set():
                    raise DemoError(f"the {c.name} did not start: {c.error_line()}")
            if self.interrupt.requested.is_set():
                raise DemoError(f"interrupted while starting the {what}")
            if time.monotonic() > deadline:
                late = ", ".join(c.name for c in children if not c.ready.is_set())
                raise DemoError(f"{late} not ready after {STARTUP_S:.0f} s")
            time.sleep(0.05)

    def on_grant(self, room: RoomConfig, transport: Transport, granted_ns: int) -> None:
        if granted_ns - self._last_truth_ns < TRUTH_PERIOD_NS:
            return
        self._last_truth_ns = granted_ns
        with contextlib.suppress(Exception):
            transport.publish(truth_key(room.room), truth_payload(room, granted_ns))

    # --- the loop ------------------------------------------------------------------------

    def watch(self, listener: Listener, start_ns: int) -> None:
        conductor = self.conductor
        assert conductor is not None and conductor.limit_ns is not None
        end_ns = conductor.limit_ns
        last_grant, last_move = conductor.granted_ns, time.monotonic()
        essentials = [c for c in self.children if c.name in ("router", "fusion node", "recorder")]
        while not self.interrupt.requested.is_set():
            for cam_id, child in list(self.cameras.items()):
                if not child.running():
                    conductor.remove(cam_id)
                    del self.cameras[cam_id]
                    self.note(f"camera {cam_id} stopped: {child.error_line()}")
            for child in essentials:
                if not child.running():
                    self.note(f"the {child.name} stopped: {child.error_line()}; ending the run")
                    return
            if not self.cameras:
                self.note("no camera is running; ending the run")
                return
            granted = conductor.granted_ns
            now = time.monotonic()
            if granted != last_grant:
                last_grant, last_move = granted, now
            if granted >= end_ns:
                # Every camera has the time; the run ends once each has published its brackets
                # up to it and asks for more (it may still be rendering one or two).
                if conductor.done():
                    return
                if now - last_move > NO_PROGRESS_S:
                    self.note(f"a camera did not finish its last bracket in {NO_PROGRESS_S:.0f} s")
                    return
                time.sleep(0.05)
                continue
            if now - last_move > NO_PROGRESS_S:
                self.note(f"simulated time has not moved for {NO_PROGRESS_S:.0f} s; ending")
                return
            began = conductor.started_wall_s
            wall_s = 0.0 if began is None else now - began
            self.progress.status(self.status_line(listener, granted - start_ns, wall_s))
            time.sleep(0.2)
        self.note("interrupted: stopping every node")

    def status_line(self, listener: Listener, sim_ns: int, wall_s: float) -> str:
        sim_s = sim_ns / 1e9
        with listener.lock:
            heard = " ".join(f"{c} {n}" for c, n in listener.observations.items())
            positions = len(listener.positions)
            bound = ", ".join(sorted(listener.bound)) or "none yet"
        if wall_s > 1.0 and sim_s > 0:
            speed = sim_s / wall_s
            left_s = max(0.0, self.opts.seconds - sim_s) / speed
            pace = f"{speed:.2f}× real time, ~{left_s:.0f} s to go"
        else:
            pace = "starting"
        return (
            f"room time {sim_s:5.1f}/{self.opts.seconds:g} s ({pace}) | observations {heard} | "
            f"positions {positions} | identified: {bound}"
        )

    def note(self, text: str) -> None:
        self.notes.append(text)
        self.progress.say(text)

    # --- shutdown ------------------------------------------------------------------------

    def stop_all(self) -> None:
        """Cameras first (a bracket they were taking is dropped), then the clock, the fusion
        node, the recorder (it finalises the file) and the router."""
        if self._stopped:
            return
        self._stopped = True
        self.ended_wall_s = time.monotonic()
        for child in self.cameras.values():
            child.stop()
        for cam_id, child in list(self.cameras.items()):
            if child.wait(STOP_S) not in (0, -signal.SIGTERM):
                self.note(f"camera {cam_id} did not stop cleanly: {child.error_line()}")
        if self.conductor is not None:
            self.conductor.stop()
        time.sleep(0.3)  # the last observations reach the fusion node, its positions the recorder
        for name in ("fusion node", "recorder", "router"):
            for child in self.children:
                if child.name == name:
                    child.stop()
                    child.wait(STOP_S if name != "recorder" else 4 * STOP_S)
        for child in self.children:  # anything left (a failed start)
            if child.running():
                child.stop()
                child.wait(STOP_S)

    # --- everything ----------------------------------------------------------------------

    def run(self) -> Summary:
        opts = self.opts
        self.priority = self.choose_priority()
        room = self.prepare_room()  # Ctrl-C while calibrating simply ends the command
        with self.interrupt.installed():
            config = str(room.path)
            router = self.spawn(
                "router", "router",
                ["space.nodes.router", "--config", config,
                 "--realtime-priority", str(self.priority)],
                ROUTER_READY,
            )  # fmt: skip
            out = open(opts.positions_out, "w", encoding="utf-8") if opts.positions_out else None
            start_ns = ROOM_START_NS
            listener = Listener(room, out)
            try:
                self.wait_ready([router], "router")
                transport, handles = self.listen(room, listener)
                with transport:
                    self.conductor = ClockConductor(
                        transport, room.room, room.camera_ids, start_ns,
                        max_speed=opts.max_speed, startup_s=STARTUP_S,
                        limit_ns=end_of_run_ns(room, start_ns, opts.seconds),
                        on_grant=lambda g: self.on_grant(room, transport, g),
                    )  # fmt: skip
                    try:
                        self.run_nodes(room, config, start_ns, listener)
                    finally:
                        self.stop_all()
                        for handle in handles:
                            handle.close()
                        self.conductor.stop()
            finally:
                self.stop_all()
                if out is not None:
                    out.close()
        end_ns = self.conductor.granted_ns if self.conductor else start_ns
        began = self.conductor.started_wall_s if self.conductor else None
        room_wall_s = 0.0 if began is None else self.ended_wall_s - began
        if listener.bad:
            self.notes.append(f"{listener.bad} messages heard that did not decode")
        with listener.lock:
            positions = list(listener.positions)
            arrivals = dict(listener.observation_arrivals_ns)
            observations = dict(listener.observations)
        return summarise(
            room.robots, positions, arrivals, observations, start_ns, end_ns,
            wall_s=room_wall_s, rrd=str(opts.rrd), notes=self.notes,
            scheduling=self.node_scheduling(listener),
        )  # fmt: skip

    def run_nodes(self, room: RoomConfig, config: str, start_ns: int, listener: Listener) -> None:
        stamp = ["--start-ns", str(start_ns)]
        rrd = str(Path(self.opts.rrd).resolve())
        recorder = self.spawn(
            "recorder",
            "record",
            ["space.nodes.simtime", "record", "--config", config, "--rrd", rrd, *stamp],
        )
        fusion = self.spawn(
            "fusion node", "fusion", ["space.nodes.simtime", "fusion", "--config", config, *stamp]
        )
        self.progress.say(
            f"room {room.room}: {len(room.cameras)} cameras, {len(room.robots)} robots, router "
            f"on {room.router.listen[0]}; starting the nodes"
        )
        self.wait_ready([recorder, fusion], "recorder and fusion node")
        assert self.conductor is not None
        self.conductor.start()
        for cam in room.cameras:
            self.cameras[cam.id] = self.spawn(
                f"camera {cam.id}", cam.id,
                ["space.nodes.simtime", "camera", "--config", config, "--camera", cam.id, *stamp],
            )  # fmt: skip
        self.watch(listener, start_ns)
        self.progress.clear()


def run_demo(opts: DemoOptions, *, stream: TextIO | None = None, quiet: bool = False) -> Summary:
    """Run the demo; progress on ``stream`` (stderr by default); the summary it ends with."""
    if not (opts.seconds > 0 and math.isfinite(opts.seconds)):
        raise DemoError(f"--seconds must be a positive number, got {opts.seconds}")
    check_priority(opts.realtime_priority)
    progress = Progress(stream or sys.stderr, quiet)
    with tempfile.TemporaryDirectory(prefix="space-demo-") as tmp:
        return DemoRun(opts, progress, Path(tmp)).run()


# ----------------------------------------------------------------------------- command line


def _prefixes(items: list[str]) -> dict[str, tuple[str, ...]]:
    out = {}
    for item in items:
        role, sep, command = item.partition("=")
        if not sep or not role or not command.strip():
            raise DemoError(f"--exec-prefix {item!r}: expected ROLE=COMMAND")
        out[role] = tuple(shlex.split(command))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space demo``."""
    parser.add_argument("--seconds", type=float, default=30.0,
                        help="simulated time to run the room for (default 30)")  # fmt: skip
    parser.add_argument("--cameras", type=int, default=None, help="use the first N cameras")
    parser.add_argument("--robots", type=int, default=None, help="use the first M robots")
    parser.add_argument("--seed", type=int, default=0, help="moves the cameras' noise seeds")
    parser.add_argument("--rrd", type=Path, default=Path("space-demo.rrd"),
                        help="the recording to write (default space-demo.rrd)")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--config", type=Path, default=EXAMPLE_ROOM,
                        help="the simulated room (default deploy/room.example.toml)")  # fmt: skip
    parser.add_argument(
        "--calibration-dir",
        type=Path,
        default=None,
        help="use these calibration files (<camera>.toml) instead of calibrating",
    )
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="where calibrations are cached (default ~/.cache/space)",
    )
    parser.add_argument(
        "--router-listen",
        default=None,
        metavar="ENDPOINT",
        help="where the router listens (default a free port on 127.0.0.1)",
    )
    parser.add_argument("--exec-prefix", action="append", default=[], metavar="ROLE=COMMAND",
                        help="run a node (router, fusion, record or a camera id) through a "
                        "launcher, e.g. cam0='ip netns exec host0'")  # fmt: skip
    parser.add_argument(
        "--positions-out",
        type=Path,
        default=None,
        help="also write every position heard here (JSON lines)",
    )
    parser.add_argument(
        "--max-speed",
        type=float,
        default=1.0,
        help="simulated seconds per wall second at most (default 1: real time)",
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=REALTIME_PRIORITY,
        metavar="N",
        help="SCHED_FIFO priority 1-99 of the router, the fusion node and the listener "
        f"(default {REALTIME_PRIORITY})",
    )
    parser.add_argument(
        "--no-realtime",
        action="store_true",
        help="run every node at normal priority (as --realtime-priority 0)",
    )
    parser.add_argument(
        "--secure",
        action="store_true",
        help="mutual TLS and the router's access control, with keys made for this run",
    )
    parser.add_argument(
        "--log-dir",
        type=Path,
        default=None,
        help="keep each node's output here (default: discarded)",
    )


def options_from_args(args: argparse.Namespace) -> DemoOptions:
    return DemoOptions(
        seconds=args.seconds,
        cameras=args.cameras,
        robots=args.robots,
        seed=args.seed,
        rrd=args.rrd,
        config=args.config,
        calibration_dir=args.calibration_dir,
        cache_dir=args.cache_dir,
        router_listen=args.router_listen,
        exec_prefix=_prefixes(args.exec_prefix),
        positions_out=args.positions_out,
        max_speed=args.max_speed,
        log_dir=args.log_dir,
        realtime_priority=0 if args.no_realtime else args.realtime_priority,
        secure=args.secure,
    )


def run(args: argparse.Namespace) -> int:
    """``space demo``: run, then print the summary (a table, or JSON with ``--json``)."""
    opts = options_from_args(args)
    summary = run_demo(opts)
    if args.json:
        print(json.dumps(summary.to_json()))
    else:
        print(format_summary(summary))
    return 130 if any(n.startswith("interrupted") for n in summary.notes) else 0


def _cli(argv: list[str] | None = None) -> int:
    from space.runtime import run_module

    try:
        return run_module("space demo", __doc__.splitlines()[0], add_arguments, run, argv)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(_cli())
