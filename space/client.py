"""Robot positions for programs: subscribe to one or all robots of a room, or ask for the latest.

The fusion node publishes ``space.position/1`` messages on ``space/<room>/robots/<robot>/position``
and answers queries on ``space/<room>/robots/*/position``. This module hides the keys and the
JSON: it gives typed :class:`~space.messages.Position` objects (``robot``, ``timestamp_ns``,
``position_m``, ``covariance_m2``, ``velocity_m_s``, ``cameras``, ``identity_bound``)::

    from space.client import latest_positions, subscribe_positions

    with subscribe_positions("deploy/room.toml", robot="alpha") as stream:
        for pos in stream:                       # blocks; ends when the stream is closed
            print(pos.robot, pos.position_m)

    stream = subscribe_positions("deploy/room.toml", callback=lambda pos: print(pos))
    ...
    stream.close()

    now = latest_positions("deploy/room.toml")   # {"alpha": Position, ...}

``room_or_config`` is a :class:`~space.config.RoomConfig`, the path of a room TOML (whose
``[zenoh]`` settings say how to join the network), or a bare room id (then ``zenoh`` settings,
by default a client of a router on ``tcp/127.0.0.1:7447``). Pass ``transport=`` to use a
session you already have (it is then not closed here); otherwise a Zenoh session is opened and
closed with the subscription. Messages that do not decode as ``space.position/1`` are skipped
and counted (``invalid``). Programs in other languages subscribe to the same key expression with
any Zenoh binding and validate the JSON with ``space/schemas/position.json``.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Self

from space.config import ID_PATTERN, RoomConfig, ZenohSettings, load_room
from space.credentials import identity
from space.errors import ConfigError
from space.messages import (
    FusionStatus,
    MessageError,
    Position,
    all_positions_key,
    decode,
    fusion_status_key,
    position_key,
)
from space.security import SessionSecurity, session_security
from space.transport import Transport, open_transport

DEFAULT_ZENOH = ZenohSettings(mode="client", connect=("tcp/127.0.0.1:7447",))
RoomOrConfig = RoomConfig | str | os.PathLike[str]
PositionCallback = Callable[[Position], None]

__all__ = [
    "DEFAULT_ZENOH",
    "Position",
    "PositionStream",
    "latest_positions",
    "next_fusion_status",
    "positions_key",
    "subscribe_positions",
]


def _room_and_settings(
    room_or_config: RoomOrConfig,
    zenoh: ZenohSettings | None,
    client: str | None = None,
    credentials: Path | None = None,
) -> tuple[str, ZenohSettings, SessionSecurity | None]:
    """The room id, how to join, and (a secure room) the checked credentials of
    ``client:<client>``."""
    if isinstance(room_or_config, RoomConfig):
        room = room_or_config
    else:
        text = os.fspath(room_or_config)
        if ID_PATTERN.fullmatch(text) and not text.endswith(".toml") and not Path(text).exists():
            return text, zenoh or DEFAULT_ZENOH, None
        if not Path(text).is_file():
            raise ConfigError(f"{text}: neither a room id nor a room configuration file")
        room = load_room(text)
    if room.security.enabled and not client:
        raise ConfigError(
            f"{room.path}: the room's security is on: name the client whose credentials to "
            "use (client=NAME, --client NAME)"
        )
    ident = identity("client", client) if room.security.enabled else ""
    return room.room, zenoh or room.zenoh, session_security(room, ident, credentials)


def positions_key(room: str, robot: str | None = None) -> str:
    """The key expression of one robot's positions, or of every robot's (``robot`` None)."""
    return all_positions_key(room) if robot is None else position_key(room, robot)


class PositionStream:
    """A live subscription to positions; iterate it (blocking) unless made with a callback.

    Iterating yields each :class:`Position` as it arrives and ends when the stream is closed
    (from another thread, a signal handler, or leaving the ``with`` block). Without a callback,
    arrivals wait in a queue of ``queue_size``; when the reader falls behind the oldest are
    dropped and counted in ``dropped``. ``received`` counts positions delivered, ``invalid``
    messages that were not valid positions.
    """

    def __init__(
        self,
        transport: Transport,
        key_expr: str,
        *,
        callback: PositionCallback | None = None,
        queue_size: int = 1024,
        owns_transport: bool = False,
    ) -> None:
        self.key_expr = key_expr
        self.received = 0
        self.dropped = 0
        self.invalid = 0
        self._callback = callback
        self._queue: queue.Queue[Position] = queue.Queue(maxsize=max(1, queue_size))
        self._closed = threading.Event()
        self._transport = transport if owns_transport else None
        self._handle = transport.subscribe(key_expr, self._on_sample)

    def _on_sample(self, key: str, payload: bytes) -> None:
        try:
            pos = decode(payload, Position)
        except MessageError:
            self.invalid += 1
            return
        self.received += 1
        if self._callback is not None:
            self._callback(pos)
            return
        while True:
            try:
                self._queue.put_nowait(pos)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def get(self, timeout_s: float | None = None) -> Position | None:
        """The next position, waiting up to ``timeout_s`` (None: until one comes or the stream
        is closed); None if none came."""
        if self._callback is not None:
            raise TypeError("this stream delivers to its callback; it cannot be read")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            try:
                return self._queue.get_nowait()
            except queue.Empty:
                pass
            if self._closed.is_set():
                return None
            wait_s = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
            if wait_s <= 0:
                return None
            try:
                return self._queue.get(timeout=wait_s)
            except queue.Empty:
                continue

    def __iter__(self) -> Iterator[Position]:
        while True:
            pos = self.get()
            if pos is None:
                return
            yield pos

    def close(self) -> None:
        """Stop receiving (idempotent); an iteration in progress ends after what is queued."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._handle.close()
        if self._transport is not None:
            self._transport.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def subscribe_positions(
    room_or_config: RoomOrConfig,
    robot: str | None = None,
    *,
    callback: PositionCallback | None = None,
    transport: Transport | None = None,
    zenoh: ZenohSettings | None = None,
    queue_size: int = 1024,
    client: str | None = None,
    credentials: Path | None = None,
) -> PositionStream:
    """Subscribe to the positions of ``robot`` (a robot id, or ``track-<n>``) or of every robot
    of the room (None). With ``callback``, each :class:`Position` is passed to it on the
    network's thread (keep it short); otherwise iterate the returned stream. Close the stream
    (or use it as a context manager) to stop. In a secure room, ``client`` names the
    ``client:<name>`` identity whose credentials the session uses (from ``credentials``, else
    the room's ``security.credentials``)."""
    room, settings, security = _room_and_settings(room_or_config, zenoh, client, credentials)
    key_expr = positions_key(room, robot)
    owns = transport is None
    transport = transport if transport is not None else open_transport(settings, security)
    try:
        return PositionStream(
            transport, key_expr, callback=callback, queue_size=queue_size, owns_transport=owns
        )
    except BaseException:
        if owns:
            transport.close()
        raise


def latest_positions(
    room_or_config: RoomOrConfig,
    robot: str | None = None,
    *,
    transport: Transport | None = None,
    zenoh: ZenohSettings | None = None,
    timeout_s: float = 1.0,
    client: str | None = None,
    credentials: Path | None = None,
) -> dict[str, Position]:
    """The latest position of ``robot`` or of every live robot and track, asked of the fusion
    node's queryable: robot (or track) name -> :class:`Position`, sorted by name; empty when
    no fusion node answers within ``timeout_s``. Replies that are not valid positions are
    left out; of several replies for one robot the newest is kept."""
    room, settings, security = _room_and_settings(room_or_config, zenoh, client, credentials)
    selector = positions_key(room, robot)
    if transport is None:
        with open_transport(settings, security) as session:
            replies = session.get(selector, timeout_s)
    else:
        replies = transport.get(selector, timeout_s)
    out: dict[str, Position] = {}
    for _, payload in replies:
        try:
            pos = decode(payload, Position)
        except MessageError:
            continue
        before = out.get(pos.robot)
        if before is None or pos.timestamp_ns > before.timestamp_ns:
            out[pos.robot] = pos
    return dict(sorted(out.items()))


def next_fusion_status(
    room_or_config: RoomOrConfig,
    *,
    transport: Transport | None = None,
    zenoh: ZenohSettings | None = None,
    timeout_s: float = 5.0,
    client: str | None = None,
    credentials: Path | None = None,
) -> FusionStatus | None:
    """The next status the room's fusion node publishes (``space.fusion_status/1``), or None
    when none arrives within ``timeout_s``. Messages that do not decode are skipped."""
    room, settings, security = _room_and_settings(room_or_config, zenoh, client, credentials)
    heard: queue.Queue[FusionStatus] = queue.Queue(maxsize=1)

    def on_sample(_key: str, payload: bytes) -> None:
        try:
            heard.put_nowait(decode(payload, FusionStatus))
        except (MessageError, queue.Full):
            pass

    session = transport if transport is not None else open_transport(settings, security)
    try:
        handle = session.subscribe(fusion_status_key(room), on_sample)
        try:
            return heard.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None
        finally:
            handle.close()
    finally:
        if transport is None:
            session.close()
