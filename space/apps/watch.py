"""``space watch --config ROOM.toml [--robot ID]``: print robot positions as JSON lines.

Each line is one ``space.position/1`` message as the fusion node published it (see
``space/schemas/position.json``), so the output can be piped into other tools. ``--latest``
prints the latest position of every live robot (asked of the fusion node's queryable) and
exits; ``--count N`` exits after N positions. SIGINT and SIGTERM end it cleanly.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TextIO

from space.client import PositionStream, latest_positions, subscribe_positions
from space.messages import Position, to_json_object
from space.runtime import on_signals
from space.security import add_credentials_argument


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space watch``."""
    parser.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    parser.add_argument("--robot", default=None, help="only this robot id (or track-<n>)")
    parser.add_argument(
        "--latest", action="store_true", help="print the latest positions once and exit"
    )
    parser.add_argument("--count", type=int, default=None, help="exit after this many positions")
    parser.add_argument(
        "--timeout-s", type=float, default=1.0, help="--latest: how long to wait for answers"
    )
    parser.add_argument(
        "--client", default=None, metavar="NAME",
        help="a secure room: join as client:NAME (its key and certificate)",
    )  # fmt: skip
    add_credentials_argument(parser)


def position_line(pos: Position) -> str:
    """One position as a compact JSON line (no newline)."""
    return json.dumps(to_json_object(pos), separators=(",", ":"))


def watch(stream: PositionStream, out: TextIO, count: int | None = None) -> int:
    """Write the stream's positions to ``out`` as JSON lines until it is closed or ``count``
    were written; returns how many were written."""
    written = 0
    for pos in stream:
        out.write(position_line(pos) + "\n")
        out.flush()
        written += 1
        if count is not None and written >= count:
            break
    return written


def run(args: argparse.Namespace) -> int:
    """``space watch``: print positions until interrupted (or ``--count``, ``--latest``)."""
    try:
        if args.latest:
            latest = latest_positions(args.config, args.robot, timeout_s=args.timeout_s,
                                      client=args.client, credentials=args.credentials)  # fmt: skip
            for pos in latest.values():
                sys.stdout.write(position_line(pos) + "\n")
            sys.stdout.flush()
            return 0
        stream = subscribe_positions(
            args.config, args.robot, client=args.client, credentials=args.credentials
        )
        with stream, on_signals(stream.close):
            watch(stream, sys.stdout, args.count)
    except BrokenPipeError:  # the reader went away (e.g. `| head`): end quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
