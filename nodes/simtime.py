"""Run a node of a simulated room on the room's shared simulated clock.

``python -m nodes.simtime camera --config ROOM.toml --camera ID --start-ns T``
``python -m nodes.simtime fusion --config ROOM.toml --start-ns T``
``python -m nodes.simtime record --config ROOM.toml --rrd FILE --start-ns T``

The same nodes as ``space camera``, ``space fusion`` and ``space record``, with one difference:
their clock is a :class:`~space.simclock.SharedClock` granted by the room's
:class:`~space.simclock.ClockConductor` (``space demo`` runs one), so separate processes that
cannot render in real time still share one room time. A camera is a participant (simulated
time waits for its frames); the fusion node and the recorder follow the granted time (the
recorder's receive times, and so its latency plot and replay timing, are in room time). The
clock speaks the registry's ``space.sim_grant/1`` and ``space.sim_wait/1`` messages
(:mod:`space.messages`) on ``space-sim/<room>/clock/...``.

Each prints its scheduling first (``fusion of room demo: SCHED_FIFO 10 scheduling``: the fusion
node honours the room's ``fusion.realtime_priority``, the others run at normal priority), then
``ready`` on stdout once it is subscribed and publishing; SIGINT and SIGTERM stop it. A user's
mistake (a config typo, an unknown camera, no router) prints one line, exit 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path

from space.config import RoomConfig, load_room
from space.credentials import identity
from space.errors import SpaceError
from space.realtime import current_scheduling
from space.runtime import setup_logging
from space.security import add_credentials_argument, session_security
from space.simclock import SharedClock
from space.transport import Transport, open_transport

log = logging.getLogger("space.simtime")


def _camera(args: argparse.Namespace, room: RoomConfig, transport: Transport, stop) -> None:
    from space.camera_step import make_step
    from space.nodes.camera import main
    from space.sources import make_source

    clock = SharedClock(transport, room.room, args.start_ns, args.camera, stop=stop)
    try:
        source = make_source(room, args.camera, clock=clock, stop=stop)
        step = make_step(room, args.camera, adapt=source.controls_exposure)
        print("ready", flush=True)
        stats = main(room, args.camera, source=source, transport=transport, clock=clock,
                     stop_event=stop, step=step)  # fmt: skip
    finally:
        clock.close()
    log.info("camera %s stopped: %d brackets, %d errors", args.camera, stats.brackets, stats.errors)


def _fusion(args: argparse.Namespace, room: RoomConfig, transport: Transport, stop) -> None:
    from space.fusion.step import camera_models
    from space.nodes.fusion import main

    cameras = camera_models(room)
    clock = SharedClock(transport, room.room, args.start_ns)
    try:
        stats = main(room, transport=transport, cameras=cameras, stop_event=stop, clock=clock,
                     on_ready=lambda _: print("ready", flush=True))  # fmt: skip
    finally:
        clock.close()
    log.info("fusion stopped: %d observations, %d positions", stats.observations, stats.positions)


def _record(args: argparse.Namespace, room: RoomConfig, transport: Transport, stop) -> None:
    from space.nodes.recorder import Recorder
    from space.viz import Recording, Sinks, scene_from_room

    sinks = Sinks(rrd=args.rrd, flush_s=args.flush_s)
    clock = SharedClock(transport, room.room, args.start_ns)
    recording = Recording(scene_from_room(room), sinks)
    recorder = Recorder(room, recording, clock_ns=clock.now_ns)
    try:
        recorder.start(transport)
        print("ready", flush=True)
        while not stop.wait(sinks.flush_s):
            recording.flush()
    finally:
        stats = recorder.stop()
        recording.close(finalise=True)
        clock.close()
    print(f"recorded {stats.received} messages; dropped {stats.dropped}", flush=True)


ROLES = {"camera": _camera, "fusion": _fusion, "record": _record}
IDENTITIES = {"fusion": "fusion", "record": "recorder"}  # in a secure room (space.credentials)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m nodes.simtime", description=__doc__.splitlines()[0]
    )
    parser.add_argument("role", choices=sorted(ROLES))
    parser.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    parser.add_argument("--start-ns", type=int, required=True, help="the room clock's start")
    parser.add_argument("--camera", default=None, help="camera: its id in the room")
    parser.add_argument("--rrd", type=Path, default=None, help="record: the file to write")
    parser.add_argument("--flush-s", type=float, default=1.0, help="record: flush period (s)")
    parser.add_argument("--log-level", default="WARNING", help="DEBUG, INFO, WARNING, ERROR")
    add_credentials_argument(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    from space.runtime import stop_on_signals

    setup_logging(str(args.log_level), default=logging.WARNING)
    room = load_room(args.config)
    if args.role == "camera":
        if not args.camera:
            raise SpaceError("camera: --camera ID is needed")
        room.camera(args.camera)
    if args.role == "record" and args.rrd is None:
        raise SpaceError("record: --rrd FILE is needed")
    if args.role == "fusion":
        from space.nodes.fusion import use_priority

        use_priority(room.fusion.realtime_priority)
    ident = identity("camera", args.camera) if args.role == "camera" else IDENTITIES[args.role]
    security = session_security(room, ident, args.credentials)
    node = args.role + (f" {args.camera}" if args.camera else "")
    print(f"{node} of room {room.room}: {current_scheduling()} scheduling", flush=True)
    stop = threading.Event()
    with stop_on_signals(stop), open_transport(room.zenoh, security) as transport:
        ROLES[args.role](args, room, transport, stop)
    return 0


def _cli(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    name = f"space {args.role}" + (f" {args.camera}" if args.camera else "")
    try:
        return run(args)
    except SpaceError as exc:
        print(f"{name}: {exc}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(_cli())
