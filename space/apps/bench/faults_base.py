"""What the fault bench's rooms share: the processes of a room on loopback and what this
process hears from it, and one scenario's figures (see :mod:`space.apps.bench.faults`)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from space.config import RoomConfig, ZenohSettings, dump_room, load_room
from space.errors import SpaceError
from space.messages import (
    CameraStatus,
    FusionStatus,
    MessageError,
    Observation,
    Position,
    all_camera_status_key,
    all_observations_key,
    all_positions_key,
    decode,
    fusion_status_key,
)
from space.processes import Child, free_port
from space.transport import Transport, open_transport

CAMERAS = ("cam0", "cam2")  # opposite corners: each sees every robot
STARTUP_S = 120.0


class FaultBenchError(SpaceError):
    """The room of the fault bench did not start or did not come back."""


# ----------------------------------------------------------------------------- what is heard


@dataclass
class Heard:
    """Everything this process's subscriber heard, with its arrival (``time.monotonic``)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    observations: list[tuple[float, str, int, int, int]] = field(default_factory=list)
    positions: list[tuple[float, Position]] = field(default_factory=list)
    statuses: list[tuple[float, FusionStatus]] = field(default_factory=list)
    camera_statuses: list[tuple[float, str]] = field(default_factory=list)

    def _keep(self, payload: bytes, kind: type, into: list, item: Callable[[Any], Any]) -> None:
        """Append ``(arrival, item(message))`` to ``into`` if ``payload`` decodes as ``kind``
        (the garbage scenario's own messages do not)."""
        now = time.monotonic()
        try:
            message = decode(payload, kind)
        except MessageError:
            return
        with self.lock:
            into.append((now, *item(message)))

    def on_observation(self, key: str, payload: bytes) -> None:
        self._keep(payload, Observation, self.observations,
                   lambda o: (o.camera, o.sequence, o.frame_index or 0,
                              o.frame_count or 1))  # fmt: skip

    def on_position(self, key: str, payload: bytes) -> None:
        self._keep(payload, Position, self.positions, lambda p: (p,))

    def on_status(self, key: str, payload: bytes) -> None:
        self._keep(payload, FusionStatus, self.statuses, lambda s: (s,))

    def on_camera_status(self, key: str, payload: bytes) -> None:
        self._keep(payload, CameraStatus, self.camera_statuses, lambda s: (s.camera,))

    def positions_between(self, start: float, end: float) -> list[Position]:
        with self.lock:
            return [p for t, p in self.positions if start <= t < end]

    def first_position_after(self, start: float, where: Callable[[Position], bool] = bool):
        with self.lock:
            return next((t for t, p in self.positions if t >= start and where(p)), None)


def wait_until(predicate: Callable[[], Any], timeout_s: float, step_s: float = 0.02) -> Any:
    """``predicate()``'s first truthy value within ``timeout_s`` (None at the timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value or None
        time.sleep(step_s)


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MB, from /proc)."""
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return math.nan


class FaultRoom:
    """A room of real processes on loopback (see the module notes); a context manager."""

    def __init__(self, room: RoomConfig, workdir: Path, cameras: tuple[str, ...] = CAMERAS):
        self.workdir = Path(workdir)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        base = room.zenoh
        client = ZenohSettings(
            mode="client",
            connect=(self.endpoint,),
            connect_timeout_s=10.0,
            reconnect_initial_s=base.reconnect_initial_s,
            reconnect_max_s=base.reconnect_max_s,
        )
        chosen = tuple(c for c in room.cameras if c.id in cameras)
        self.room = dataclasses.replace(
            room,
            zenoh=client,
            router=ZenohSettings(mode="router", listen=(self.endpoint,)),
            cameras=chosen,
        )
        self.config = dump_room(self.room, self.workdir / "room.toml")
        self.room = load_room(self.config)
        self.camera_ids = tuple(c.id for c in chosen)
        self.rrd = self.workdir / "faults.rrd"
        self.heard = Heard()
        self.children: dict[str, Child] = {}
        self.killed: list[Child] = []  # ended on purpose
        self.transport: Transport | None = None
        self._handles: list[Any] = []

    # --- processes ---------------------------------------------------------------------

    def spawn(self, name: str, module: str, *args: str, ready_text: str = "\0") -> Child:
        argv = [sys.executable, "-m", module, "--config", str(self.config), *args]
        child = Child(name, argv, self.workdir / f"{name}.{len(self.killed)}.log", ready_text)
        self.children[name] = child
        return child

    def start_router(self) -> Restart:
        """Start the router; up when it said it listens."""
        spawned = time.monotonic()
        router = self.spawn("router", "space.nodes.router", ready_text="router of room")
        if not router.ready.wait(STARTUP_S):
            raise FaultBenchError(f"the router did not start: {router.error_line()}")
        return Restart(spawned, time.monotonic())

    def start_fusion(self) -> Restart:
        """Start the fusion node; up when its first status was heard."""
        spawned = time.monotonic()
        self.spawn("fusion", "space.nodes.fusion", "--log-level", "WARNING",
                   "--snapshot", str(self.workdir / "fusion-snapshot.json"))  # fmt: skip
        ready = wait_until(lambda: self._status_after(spawned), STARTUP_S)
        if ready is None:
            raise FaultBenchError(f"the fusion node did not start: {self.error_of('fusion')}")
        return Restart(spawned, ready)

    def _status_after(self, start: float) -> float | None:
        with self.heard.lock:
            return next((t for t, _ in self.heard.statuses if t >= start), None)

    def start_recorder(self) -> None:
        recorder = self.spawn("recorder", "space.nodes.recorder", "--rrd", str(self.rrd),
                              "--flush-s", "0.5", ready_text="recording room")  # fmt: skip
        if not recorder.ready.wait(STARTUP_S):
            raise FaultBenchError(f"the recorder did not start: {recorder.error_line()}")

    def start_camera(self, camera: str) -> Restart:
        """Start a camera node; up when its first status was heard (returned once its first
        observation was heard too)."""
        spawned = time.monotonic()
        self.spawn(camera, "space.nodes.camera", "--camera", camera, "--log-level", "WARNING")
        heard = wait_until(lambda: self.first_observation(camera, spawned), STARTUP_S)
        if heard is None:
            raise FaultBenchError(f"camera {camera} did not start: {self.error_of(camera)}")
        with self.heard.lock:
            up = next((t for t, c in self.heard.camera_statuses
                       if c == camera and t >= spawned), heard)  # fmt: skip
        return Restart(spawned, min(up, heard))

    def first_observation(self, camera: str, start: float) -> float | None:
        with self.heard.lock:
            return next((t for t, c, *_ in self.heard.observations
                         if c == camera and t >= start), None)  # fmt: skip

    def kill(self, name: str) -> float:
        """SIGKILL a node; the moment it was dead."""
        child = self.children[name]
        child.stop(signal.SIGKILL)
        child.wait(10)
        self.killed.append(child)
        return time.monotonic()

    def error_of(self, name: str) -> str:
        child = self.children.get(name)
        return "never started" if child is None else child.error_line()

    def survivors(self) -> dict[str, bool]:
        """Every node started: alive, or ended on purpose."""
        return {name: c.running() for name, c in self.children.items()}

    # --- the subscriber ----------------------------------------------------------------

    def listen(self, observations: bool = True) -> None:
        """Subscribe to positions, the fusion status and (``observations``) observations."""
        transport = self.transport = open_transport(self.room.zenoh)
        room = self.room.room
        self._handles = [
            transport.subscribe(all_positions_key(room), self.heard.on_position),
            transport.subscribe(fusion_status_key(room), self.heard.on_status),
            transport.subscribe(all_camera_status_key(room), self.heard.on_camera_status),
        ]
        if observations:
            self._handles.append(
                transport.subscribe(all_observations_key(room), self.heard.on_observation)
            )

    def start(self) -> None:
        """Router, subscriber, recorder, fusion node, cameras; then until positions flow."""
        self.start_router()
        self.listen()
        self.start_recorder()
        self.start_fusion()
        for camera in self.camera_ids:
            self.start_camera(camera)
        bound = wait_until(
            lambda: self.heard.first_position_after(0.0, lambda p: p.identity_bound), STARTUP_S
        )
        if bound is None:
            raise FaultBenchError("no identified position came from the room")

    def close(self) -> dict[str, str]:
        """Stop every node (cameras first, recorder last but the router); their last lines."""
        for handle in self._handles:
            with contextlib.suppress(Exception):
                handle.close()
        last = {}
        order = [*self.camera_ids, "fusion", "recorder", "router"]
        for name in order:
            child = self.children.get(name)
            if child is None:
                continue
            child.stop()
            child.wait(30)
            last[name] = child.error_line()
        if self.transport is not None:
            with contextlib.suppress(Exception):
                self.transport.close()
        return last

    def __enter__(self) -> FaultRoom:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Restart:
    """A node started (again): when it was spawned and when it was up, i.e. reported itself
    (``time.monotonic``): the router its ready line, a camera its first status (its session
    connected, a subscriber of its observations known, its source open), the fusion node its
    first status (subscribed, its queryable declared)."""

    spawned: float
    up: float


@dataclass
class ScenarioResult:
    """One scenario's figures (see the module notes); ``details`` are its own."""

    name: str
    survived: bool
    recover_s: float | None
    lost: int
    sent: int
    error_during_mm: float | None
    error_after_mm: float | None
    error_during_p50_mm: float | None
    error_after_p50_mm: float | None
    details: dict[str, Any] = field(default_factory=dict)
    recover_from_spawn_s: float | None = None  # a node restarted: from its spawn, not its up

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
