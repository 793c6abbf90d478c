"""The subscriber API: positions as an iterator and through a callback, one robot or all, the
latest through a queryable, bad messages skipped, a slow reader losing the oldest; how a room is
named; ``space watch`` printing JSON lines."""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path

import jsonschema
import pytest

from space.apps.watch import position_line, watch
from space.client import (
    DEFAULT_ZENOH,
    PositionStream,
    latest_positions,
    positions_key,
    subscribe_positions,
)
from space.config import ZenohSettings, load_room
from space.errors import ConfigError
from space.messages import MessageError, Position, encode, position_key, schema_document
from space.processes import free_port
from space.transport import LocalBus, open_transport

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"


def position(robot: str, timestamp_ns: int, x: float = 1.0, track: int = 1) -> Position:
    bound = not robot.startswith("track-")
    return Position(
        room="demo",
        robot=robot if bound else f"track-{track}",
        track=track,
        timestamp_ns=timestamp_ns,
        position_m=(x, 2.0, 0.3),
        covariance_m2=((1e-6, 0, 0), (0, 1e-6, 0), (0, 0, 1e-6)),
        velocity_m_s=(0.1, 0.0, 0.0),
        cameras=("cam0", "cam1"),
        identity_bound=bound,
    )


def publish(bus: LocalBus, pos: Position) -> None:
    bus.publish(position_key(pos.room, pos.robot), encode(pos))


def test_the_iterator_yields_typed_positions_in_order_and_ends_when_closed() -> None:
    bus = LocalBus()
    with subscribe_positions("demo", transport=bus) as stream:
        sent = [position("alpha", 10 + i, x=i) for i in range(5)]
        for pos in sent:
            publish(bus, pos)
        got = [stream.get(timeout_s=1.0) for _ in sent]
        assert got == sent and all(isinstance(p, Position) for p in got)
        assert stream.get(timeout_s=0.05) is None

        def close_later() -> None:
            time.sleep(0.1)
            publish(bus, position("bravo", 99))
            stream.close()

        threading.Thread(target=close_later).start()
        rest = list(stream)  # blocks until closed, then ends
    assert [p.robot for p in rest] == ["bravo"]
    assert stream.closed and stream.received == 6
    publish(bus, position("alpha", 100))
    assert stream.received == 6


def test_one_robot_only_and_callbacks() -> None:
    bus = LocalBus()
    seen: list[Position] = []
    with subscribe_positions("demo", "bravo", transport=bus, callback=seen.append) as stream:
        for robot in ("alpha", "bravo", "charlie", "bravo"):
            publish(bus, position(robot, 5))
        with pytest.raises(TypeError):
            stream.get(timeout_s=0.01)
    assert [p.robot for p in seen] == ["bravo", "bravo"]
    assert stream.key_expr == "space/demo/robots/bravo/position"
    publish(bus, position("bravo", 6))
    assert len(seen) == 2


def test_invalid_messages_are_skipped_and_counted() -> None:
    bus = LocalBus()
    with subscribe_positions("demo", transport=bus) as stream:
        key = position_key("demo", "alpha")
        bus.publish(key, b"not json")
        bus.publish(key, json.dumps({"schema": "space.position/2"}).encode())
        bus.publish(key, b'{"schema": "space.position/1", "room": "demo"}')
        publish(bus, position("alpha", 1))
        assert stream.get(timeout_s=1.0).robot == "alpha"
    assert (stream.invalid, stream.received) == (3, 1)


def test_a_slow_reader_loses_the_oldest_positions_not_the_newest() -> None:
    bus = LocalBus()
    with subscribe_positions("demo", transport=bus, queue_size=3) as stream:
        for i in range(10):
            publish(bus, position("alpha", i))
        got = [stream.get(timeout_s=0.1) for _ in range(3)]
    assert [p.timestamp_ns for p in got] == [7, 8, 9]
    assert stream.dropped == 7


def test_latest_asks_the_queryable_and_keeps_the_newest_per_robot() -> None:
    bus = LocalBus()
    answers = {
        "alpha": [position("alpha", 5), position("alpha", 9, x=3.0)],
        "track-4": [position("track-4", 7, track=4)],
    }

    def handler(selector: str) -> list[tuple[str, bytes]]:
        replies = [(position_key("demo", n), encode(p)) for n, ps in answers.items() for p in ps]
        return [*replies, (position_key("demo", "bravo"), b"broken")]

    bus.declare_queryable("space/demo/robots/*/position", handler)
    latest = latest_positions("demo", transport=bus)
    assert list(latest) == ["alpha", "track-4"]
    assert latest["alpha"].timestamp_ns == 9 and latest["alpha"].position_m[0] == 3.0
    assert list(latest_positions("demo", "track-4", transport=bus)) == ["track-4"]
    assert latest_positions("other", transport=bus) == {}


def test_a_room_is_named_by_config_path_or_id() -> None:
    room = load_room(EXAMPLE)
    assert positions_key(room.room) == "space/demo/robots/*/position"
    bus = LocalBus()
    for name in (room, EXAMPLE, str(EXAMPLE), "demo"):
        with subscribe_positions(name, "alpha", transport=bus) as stream:
            assert stream.key_expr == "space/demo/robots/alpha/position"
    with pytest.raises(ConfigError, match="neither a room id nor a room configuration"):
        subscribe_positions("no/such/room.toml", transport=bus)
    with pytest.raises(MessageError, match="not a valid id"):
        subscribe_positions("demo", "no robot", transport=bus)
    assert DEFAULT_ZENOH.mode == "client" and DEFAULT_ZENOH.connect == ("tcp/127.0.0.1:7447",)


def test_watch_writes_schema_valid_json_lines() -> None:
    bus = LocalBus()
    schema = schema_document(Position)
    stream = subscribe_positions("demo", transport=bus)
    for i in range(4):
        publish(bus, position("alpha" if i % 2 else "track-2", i, track=2))
    out = io.StringIO()
    assert watch(stream, out, count=3) == 3
    lines = out.getvalue().splitlines()
    assert len(lines) == 3
    for line in lines:
        jsonschema.validate(json.loads(line), schema)
    assert json.loads(lines[0])["robot"] == "track-2" and json.loads(lines[1])["robot"] == "alpha"
    assert position_line(position("track-2", 2, track=2)) == lines[2]
    stream.close()


def test_over_zenoh_the_client_opens_and_closes_its_own_session() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ZenohSettings(mode="client", connect=(endpoint,))
    with (
        open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
        open_transport(settings) as publisher,
    ):
        publisher.declare_queryable(
            "space/demo/robots/*/position",
            lambda selector: [(position_key("demo", "alpha"), encode(position("alpha", 42)))],
        )
        stream = subscribe_positions("demo", zenoh=settings)
        assert isinstance(stream, PositionStream)
        with stream:
            deadline = time.monotonic() + 5
            got = None
            while got is None and time.monotonic() < deadline:
                publisher.publish(position_key("demo", "alpha"), encode(position("alpha", 7)))
                got = stream.get(timeout_s=0.1)
            assert got == position("alpha", 7)
        received = stream.received
        publisher.publish(position_key("demo", "alpha"), encode(position("alpha", 8)))
        time.sleep(0.2)
        assert stream.closed and stream.received == received
        latest = latest_positions("demo", zenoh=settings, timeout_s=2.0)
        assert latest == {"alpha": position("alpha", 42)}
