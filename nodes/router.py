"""The room's Zenoh router: ``space router --config ROOM.toml``.

Every node of a room (cameras, fusion, recorder, programs reading positions) joins the network
as a Zenoh *client* of one router per room (the room config's ``[zenoh]``: ``mode = "client"``,
``connect`` = the router's endpoints). Clients are chosen over peers because in Zenoh 1.10 a
router does not relay between two peers (peers would need gossip, and then open links to each
other, which crosses firewalls and NAT badly); a client needs one outgoing TCP link to the
router and nothing else, so a camera host needs no open port at all.

The router listens on ``[zenoh.router] listen`` (default: the nodes' connect endpoints) and may
``connect`` to other rooms' routers to federate them (their keys differ by room id, so a
program subscribed to ``space/*/robots/*/position`` hears every room). Multicast scouting stays
off, so the router only uses the links written in the config.

This is the Zenoh router of the Python binding, in this process. For production, the official
``zenohd`` router does the same job from a JSON5 configuration (``deploy/zenoh-router.json5``)
and adds its admin space, plugins and storage; nodes cannot tell the difference.

Every message between two nodes passes through the router, so on a host it shares with camera
nodes it adds their wait for a core to each hop. With ``--realtime-priority N`` (1-99) its
threads run under Linux ``SCHED_FIFO`` (:mod:`space.realtime`), asked for before its Zenoh
session opens so that the session's threads have it; where that is not permitted it says so in
one line and runs at normal priority. The line saying where it listens also says its
scheduling.
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import replace
from pathlib import Path

from space.config import load_room
from space.realtime import check_priority, current_scheduling, use_realtime_priority
from space.security import add_credentials_argument, check_tls_only, session_security


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space router``."""
    parser.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    parser.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="listen here instead of [zenoh.router] listen (repeatable), e.g. tcp/0.0.0.0:7447",
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        metavar="N",
        help="SCHED_FIFO priority 1-99 for the router's threads (default 0: normal scheduling)",
    )
    add_credentials_argument(parser)


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """``space router``: run the room's router until SIGINT/SIGTERM (or ``stop`` is set);
    SpaceError (one line) when it cannot start, e.g. its port is in use."""
    from space.runtime import stop_on_signals
    from space.transport import open_transport

    priority = check_priority(getattr(args, "realtime_priority", 0))
    room = load_room(args.config)
    security = session_security(room, "router", getattr(args, "credentials", None))
    settings = room.router
    if args.listen:
        settings = replace(settings, listen=tuple(args.listen))
        if security is not None:
            check_tls_only(settings.listen, "--listen")
    stop = stop or threading.Event()
    if priority > 0:
        problem = use_realtime_priority(priority)
        if problem is not None:
            print(f"router of room {room.room}: running at normal priority: {problem}",
                  file=sys.stderr, flush=True)  # fmt: skip
    with stop_on_signals(stop), open_transport(settings, security):
        links = ", ".join(settings.listen)
        peers = f"; federated with {', '.join(settings.connect)}" if settings.connect else ""
        secure = ""
        if security is not None and security.acl is not None:
            secure = (f"; mutual TLS only, access control for {len(security.acl['subjects'])} "
                      "identities (all else denied)")  # fmt: skip
        print(f"router of room {room.room} listening on {links}{peers}{secure}; "
              f"{current_scheduling()} scheduling", flush=True)  # fmt: skip
        while not stop.wait(0.5):
            pass
    print(f"router of room {room.room} stopped", flush=True)
    return 0


def _cli(argv: list[str] | None = None) -> int:
    from space.runtime import run_module

    return run_module("space router", __doc__.splitlines()[0], add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(_cli())
