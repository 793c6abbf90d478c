"""The recorder: a room's traffic logged to an .rrd file and read back; a recorder process
killed with SIGKILL; the web viewer it serves, bound to loopback."""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from space.apps.bench.recorder import publish_session, write_synthetic_room
from space.config import ZenohSettings, dump_room, load_room
from space.messages import CameraStatus, Position, decode, encode, position_key
from space.nodes.recorder import add_arguments
from space.nodes.recorder import main as recorder_main
from space.processes import free_port
from space.transport import LocalBus, open_transport
from space.viz import Recording, Scene, Sinks, finalise_rrd, read_points3d, read_raw, rerun_cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"
ENV = {**os.environ, "RERUN_TELEMETRY_ENABLED": "false"}


def wait_for(predicate: Callable[[], object], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def rrd_verify(path: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [*rerun_cli(), "rrd", "verify", *extra, str(path)]
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=60)


class Capture:
    """Everything published on a LocalBus, in order."""

    def __init__(self, bus: LocalBus, key_expr: str) -> None:
        self.items: list[tuple[str, bytes]] = []
        bus.subscribe(key_expr, lambda k, p: self.items.append((k, p)))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Six seconds of synthetic traffic on a LocalBus, recorded by the recorder's main."""
    folder = tmp_path_factory.mktemp("room")
    room = write_synthetic_room(load_room(EXAMPLE), folder)
    bus = LocalBus()
    heard = Capture(bus, f"space/{room.room}/**")
    rrd = folder / "session.rrd"
    stop = threading.Event()
    ready = threading.Event()
    result: dict = {}

    def run() -> None:
        result["stats"] = recorder_main(
            room, bus, Sinks(rrd=rrd, flush_s=0.2), stop_event=stop, on_ready=lambda r: ready.set()
        )

    thread = threading.Thread(target=run)
    thread.start()
    assert ready.wait(20)
    counts = publish_session(room, bus, duration_s=6.0, seed=5)
    status = CameraStatus(room.room, "cam0", 1, "ok", 10, 5, 0, None, "sim")
    bus.publish("space/demo/cameras/cam0/status", encode(status))
    bus.publish("space/demo/cameras/cam0/observations", b'{"schema": "space.observation/1"')
    stop.set()
    thread.join(60)
    return {"room": room, "rrd": rrd, "heard": heard.items, "counts": counts, **result}


@pytest.mark.slow
def test_recording_verifies_and_keeps_every_message_in_order(recorded: dict) -> None:
    done = rrd_verify(recorded["rrd"])
    assert done.returncode == 0, done.stderr
    raw = read_raw(recorded["rrd"])
    assert [(m.key, m.payload) for m in raw] == recorded["heard"]
    assert [m.sequence for m in raw] == list(range(1, len(raw) + 1))
    stats = recorded["stats"]
    assert stats.received == len(recorded["heard"]) and stats.dropped == 0
    assert stats.bad == 1 and stats.kinds["bad"] == 1
    assert stats.kinds["observations"] == recorded["counts"]["observations"] > 500
    assert stats.kinds["position"] == recorded["counts"]["positions"] > 500


def test_read_back_positions_are_the_published_ones(recorded: dict) -> None:
    published = [decode(p, Position) for k, p in recorded["heard"] if k.endswith("/position")]
    raw = [
        decode(m.payload, Position)
        for m in read_raw(recorded["rrd"])
        if m.key.endswith("/position")
    ]
    assert raw == published
    robots = {"alpha", "bravo", "charlie"}
    assert robots <= {p.robot for p in published}
    for robot in robots:
        mine = [p for p in published if p.robot == robot]
        drawn = read_points3d(recorded["rrd"], f"/world/robots/{robot}/position")
        assert len(drawn) == len(mine)
        assert [t for _, t, _ in drawn] == [p.timestamp_ns for p in mine]
        points = np.array([pts[0] for _, _, pts in drawn])
        np.testing.assert_allclose(points, [p.position_m for p in mine], atol=1e-9)


def test_capture_times_of_raw_messages_are_their_timestamps(recorded: dict) -> None:
    observations = [
        m
        for m in read_raw(recorded["rrd"])
        if m.key.endswith("/observations") and m.payload.endswith(b"}")
    ]
    assert observations, "the recording holds no observations"
    for m in observations:
        assert m.timestamp_ns == decode(m.payload).timestamp_ns


# ----------------------------------------------------------------------------- SIGKILL


@pytest.mark.slow
def test_a_recorder_killed_with_sigkill_leaves_a_valid_file_holding_all_it_had_flushed(
    tmp_path: Path,
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    room = dataclasses.replace(load_room(EXAMPLE), zenoh=ZenohSettings(listen=(endpoint,)))
    config = dump_room(room, tmp_path / "room.toml")
    rrd = tmp_path / "killed.rrd"
    cmd = [sys.executable, "-m", "space.nodes.recorder", "--config", str(config), "--rrd", str(rrd)]
    proc = subprocess.Popen(
        [*cmd, "--flush-s", "0.3"], stdout=subprocess.PIPE, text=True, env=ENV, cwd=ROOT
    )

    def position(i: int) -> bytes:
        msg = Position(
            "demo", "alpha", 1, 10**9 + i * 40_000_000, (1.0, 2.0, 0.3 + i * 1e-3),
            np.eye(3) * 1e-6, (0.0, 0.0, 0.0), ("cam0",), True,
        )  # fmt: skip
        return encode(msg)

    def recorded() -> list[float]:
        return [decode(m.payload, Position).position_m[2] for m in read_raw(rrd)]

    try:
        assert proc.stdout is not None and "recording room demo" in proc.stdout.readline()
        # Started, nothing heard yet: the file is already valid.
        started = rrd_verify(rrd)
        assert started.returncode == 0, started.stderr
        with open_transport(ZenohSettings(connect=(endpoint,))) as transport:
            key = position_key("demo", "alpha")
            publisher = transport.session.declare_publisher(key)
            assert wait_for(lambda: publisher.matching_status.matching)
            for i in range(200):
                publisher.put(position(i))
            # The recorder flushes while it runs: all 200 reach the file.
            assert wait_for(lambda: len(recorded()) == 200, 20)
            for i in range(200, 400):  # killed while these arrive and are being written
                publisher.put(position(i))
                if i == 300:
                    proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            publisher.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    done = rrd_verify(rrd)  # plain: stream and footer checks
    assert done.returncode == 0, done.stderr
    got = recorded()
    assert 200 <= len(got) <= 301
    np.testing.assert_allclose(got, 0.3 + np.arange(len(got)) * 1e-3)  # in order, none missing
    finalise_rrd(rrd)  # what a clean stop does: one stream, a footer indexing every chunk
    assert rrd_verify(rrd).returncode == 0
    assert recorded() == got


# ----------------------------------------------------------------------------- serving


def listening_addresses(port: int) -> set[str]:
    """Local addresses with a socket listening on ``port`` (from /proc/net/tcp{,6})."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table, encoding="ascii") as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                address, hex_port = local.split(":")
                if state == "0A" and int(hex_port, 16) == port:
                    found.add(address)
    return found


def test_serve_binds_the_viewer_and_grpc_server_to_loopback_by_default(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--config", "room.toml", "--serve"]).bind == "127.0.0.1"
    grpc_port, web_port = free_port(), free_port()
    sinks = Sinks(serve=True, grpc_port=grpc_port, web_port=web_port)
    assert sinks.bind == "127.0.0.1"
    recording = Recording(Scene("demo", (6.0, 5.0, 3.0), (), ()), sinks)
    try:
        loopback = "0100007F"  # 127.0.0.1 as /proc/net/tcp writes it
        assert listening_addresses(grpc_port) == {loopback}
        assert listening_addresses(web_port) == {loopback}
        assert recording.web_url is not None and f"127.0.0.1:{web_port}" in recording.web_url
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as reply:
            assert reply.status == 200 and b"<html" in reply.read(4096).lower()
    finally:
        recording.close()
    assert wait_for(lambda: not listening_addresses(web_port), 10)


def test_a_served_viewer_whose_port_is_taken_says_why_and_stops(tmp_path: Path) -> None:
    import socket

    from space.viz import VizError

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", free_port()))
        taken.listen()
        port = taken.getsockname()[1]
        sinks = Sinks(serve=True, grpc_port=port, web_port=free_port())
        with pytest.raises(
            VizError, match=rf"gRPC 127\.0\.0\.1:{port}, .*: [Aa]ddress already in use"
        ):
            Recording(Scene("demo", (6.0, 5.0, 3.0), (), ()), sinks)


def test_free_ports_are_below_the_ephemeral_range_and_differ() -> None:
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    ports = [free_port() for _ in range(50)]
    assert len(set(ports)) == 50
    assert all(1024 <= p < low for p in ports)
