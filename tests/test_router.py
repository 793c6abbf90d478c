"""``space router``: client-mode nodes meet through it (publish, subscribe, query), rooms
federate through routers, and a user's mistakes get one line: a config typo, a port in use, a
router that is not up yet or never comes."""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from space.config import EXAMPLE_ROOM, ZenohSettings, dump_room, load_room
from space.processes import free_port
from space.transport import TransportError, open_transport

ROOT = Path(__file__).resolve().parents[1]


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

    def __init__(self, config: Path, *extra: str, prefix: tuple[str, ...] = ()) -> None:
        self.proc = subprocess.Popen(
            [*prefix, sys.executable, "-m", "space.nodes.router", "--config", str(config), *extra],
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_the_router_runs_under_sched_fifo_when_asked_and_at_normal_priority_where_it_may_not(
    tmp_path: Path,
) -> None:
    from demo_support import realtime_permitted, thread_scheduling, without_realtime

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = room_file(tmp_path, endpoint)
    if realtime_permitted():
        router = Router(config, "--realtime-priority", "10")
        try:
            assert router.first_line.rstrip().endswith(f"{endpoint}; SCHED_FIFO 10 scheduling")
            with client(endpoint):  # the router's session threads: all under SCHED_FIFO 10
                zenoh = [t for t in thread_scheduling(router.proc.pid).values()
                         if t[0].split("-")[0] in ("app", "net", "acc", "rx", "tx")]  # fmt: skip
            assert len(zenoh) >= 4 and {t[1:] for t in zenoh} == {(os.SCHED_FIFO, 10)}, zenoh
        finally:
            code, _, err = router.stop()
        assert code == 0 and err == ""
    launcher = without_realtime()
    if launcher is not None:
        router = Router(config, "--realtime-priority", "10", prefix=launcher)
        try:
            assert router.first_line.rstrip().endswith("; normal scheduling")
            heard: list[str] = []
            with client(endpoint) as a, client(endpoint) as b:
                b.subscribe("space/demo/**", lambda k, p: heard.append(k))
                assert wait_for(lambda: (a.publish("space/demo/fusion/status", b"{}"), heard)[1])
        finally:
            code, _, err = router.stop()
        assert code == 0 and err.count("\n") == 1, err
        assert err.startswith("router of room demo: running at normal priority: cannot use ")
    code, out, err = Router(config, "--realtime-priority", "100").stop()
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "--realtime-priority must be 0 to 99, got 100" in err


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_program_without_space_reads_positions_with_the_plain_zenoh_api(tmp_path: Path) -> None:
    """The README's "from anything else" recipe: zenoh alone, client of the room's router."""
    import json

    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(room_file(tmp_path, endpoint))
    position = {"schema": "space.position/1", "robot": "alpha", "position_m": [1.0, 2.0, 0.3]}
    payload = json.dumps(position).encode()
    heard: list[dict] = []
    try:
        with client(endpoint) as fusion:
            answer = [("space/demo/robots/alpha/position", payload)]
            fusion.declare_queryable("space/demo/robots/*/position", lambda selector: answer)
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
            conf.insert_json5("scouting/multicast/enabled", "false")
            with zenoh.open(conf) as session:
                session.declare_subscriber(
                    "space/demo/robots/*/position",
                    lambda sample: heard.append(json.loads(sample.payload.to_bytes())),
                )
                latest = [
                    json.loads(reply.ok.payload.to_bytes())["robot"]
                    for reply in session.get("space/demo/robots/*/position")
                    if reply.ok is not None
                ]
                assert wait_for(
                    lambda: (fusion.publish("space/demo/robots/alpha/position", payload), heard)[1]
                )
    finally:
        router.stop()
    assert latest == ["alpha"] and heard[0]["position_m"] == [1.0, 2.0, 0.3]


DEPLOY = ROOT / "deploy"


def test_the_router_config_for_zenohd_loads_and_keeps_scouting_off() -> None:
    import json

    import zenoh

    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    # space router can start from it too; the room config's endpoints win.
    from space.transport import zenoh_config

    settings = ZenohSettings(mode="router", listen=("tcp/127.0.0.1:7999",),
                             config_file=DEPLOY / "zenoh-router.json5")  # fmt: skip
    assert json.loads(zenoh_config(settings).get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]


@pytest.mark.parametrize(
    "unit", sorted((DEPLOY / "systemd").glob("*.service")), ids=lambda p: p.name
)
def test_each_unit_runs_a_space_command_with_options_it_has(unit: Path) -> None:
    import shlex

    from space.apps.cli import build_parser

    exec_start = next(
        line.split("=", 1)[1] for line in unit.read_text().splitlines()
        if line.startswith("ExecStart=")
    )  # fmt: skip
    command = exec_start[exec_start.index("/bin/space ") + len("/bin/space ") :].rstrip("'")
    argv = [("x.rrd" if "$" in a else a.replace("%i", "cam0")) for a in shlex.split(command)]
    args = build_parser(argv).parse_args(argv)
    assert args.command == unit.stem.split("@")[0].removeprefix("space-").replace(
        "recorder", "record"
    )
    assert str(args.config) == "/etc/space/room.toml"
    assert "After=network-online.target" in unit.read_text()
    if args.command in ("camera", "fusion"):  # they stamp and compare capture times
        assert "time-sync.target" in unit.read_text()


@pytest.mark.slow
def test_clients_carry_on_when_their_router_restarts(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = room_file(tmp_path, endpoint)
    router = Router(config)
    heard: list[bytes] = []
    try:
        with client(endpoint) as camera, client(endpoint) as fusion:
            fusion.subscribe("space/demo/cameras/*/observations", lambda k, p: heard.append(p))
            key = "space/demo/cameras/cam0/observations"
            assert wait_for(lambda: (camera.publish(key, b"before"), heard)[1])
            router.proc.kill()
            router.proc.wait(5)
            router = Router(config)
            assert wait_for(lambda: (camera.publish(key, b"after"), b"after" in heard)[1], 20)
    finally:
        router.stop()
