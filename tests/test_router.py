"""``space router``: client-mode nodes meet through it (publish, subscribe, query), rooms
federate through routers, and a user's mistakes get one line: a config typo, a port in use, a
router that is not up yet or never comes."""

from __future__ import annotations

import dataclasses
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from space.config import ZenohSettings, dump_room, load_room
from space.demo_room import EXAMPLE_ROOM
from space.transport import TransportError, open_transport

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def room_file(tmp_path: Path, endpoint: str, *, connect: tuple[str, ...] = (), name="room.toml"):
    room = load_room(EXAMPLE_ROOM)
    room = dataclasses.replace(
        room,
        zenoh=ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=10.0),
        router=ZenohSettings(mode="router", listen=(endpoint,), connect=connect),
    )
    return dump_room(room, tmp_path / name)


class Router:
    """``space router`` in its own process, up once it says where it listens."""

    def __init__(self, config: Path, *extra: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nodes.router", "--config", str(config), *extra],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.first_line = self.proc.stdout.readline()

    def stop(self) -> tuple[int, str, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=10)
        return self.proc.returncode, out, err


def client(endpoint: str, timeout_s: float | None = 10.0):
    return open_transport(
        ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=timeout_s)
    )


def wait_for(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_client_nodes_meet_through_the_router_for_messages_and_queries(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(room_file(tmp_path, endpoint))
    try:
        assert router.first_line.startswith(f"router of room demo listening on {endpoint}")
        heard: list[tuple[str, bytes]] = []
        with client(endpoint) as a, client(endpoint) as b:
            b.subscribe("space/demo/robots/*/position", lambda k, p: heard.append((k, p)))
            answer = [("space/demo/robots/alpha/position", b"{}")]
            b.declare_queryable("space/demo/robots/*/position", lambda selector: answer)
            assert wait_for(lambda: (a.publish("space/demo/robots/alpha/position", b"1"), heard)[1])
            assert heard[0] == ("space/demo/robots/alpha/position", b"1")
            assert a.get("space/demo/robots/*/position", 5.0) == [
                ("space/demo/robots/alpha/position", b"{}")
            ]
    finally:
        code, out, _ = router.stop()
    assert code == 0 and "stopped" in out


def test_rooms_federate_through_their_routers(tmp_path: Path) -> None:
    first, second = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    a = Router(room_file(tmp_path, first, name="a.toml"))
    b = Router(room_file(tmp_path, second, connect=(first,), name="b.toml"))
    try:
        assert "federated with" in b.first_line
        heard: list[str] = []
        with client(first) as in_a, client(second) as in_b:
            in_b.subscribe("space/*/robots/*/position", lambda k, p: heard.append(k))
            assert wait_for(
                lambda: (in_a.publish("space/other/robots/r1/position", b"{}"), heard)[1]
            )
        assert heard[0] == "space/other/robots/r1/position"
    finally:
        b.stop()
        a.stop()


def test_a_port_in_use_and_a_config_typo_are_one_line_each(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        code, out, err = Router(room_file(tmp_path, endpoint)).stop()
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "Address already in use" in err and endpoint in err
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE_ROOM.read_text().replace("multicast_scouting", "multicast_scoutin"))
    code, _, err = Router(bad).stop()
    assert code == 2 and err.count("\n") == 1
    assert "zenoh.multicast_scoutin: unknown key; did you mean 'multicast_scouting'?" in err


def test_a_node_started_before_its_router_joins_when_the_router_comes(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    opened: dict = {}

    def open_early() -> None:
        opened["session"] = client(endpoint, timeout_s=20.0)

    thread = threading.Thread(target=open_early, daemon=True)
    thread.start()
    time.sleep(1.0)
    assert thread.is_alive()  # still trying: no router yet
    router = Router(room_file(tmp_path, endpoint))
    try:
        thread.join(20)
        assert "session" in opened
        heard: list[str] = []
        with opened["session"] as early, client(endpoint) as late:
            early.subscribe("space/demo/**", lambda k, p: heard.append(k))
            assert wait_for(lambda: (late.publish("space/demo/fusion/status", b"{}"), heard)[1])
    finally:
        router.stop()


def test_a_router_that_never_comes_is_named_in_one_line() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(TransportError) as caught:
        client(endpoint, timeout_s=1.0)
    message = str(caught.value)
    assert "\n" not in message and f"connecting to {endpoint}" in message
