"""Helpers for the ROS 2 tests: a room written for a loopback router and the ``space ros2``
node as a process (the rclpy subscriber is the bench's,
:class:`space.apps.bench.ros2.RosListener`)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from space.config import RoomConfig, dump_room, load_room
from space.processes import free_port

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"


def wait_for(predicate: Callable[[], object], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def loopback_room(folder: Path, source: Path = EXAMPLE, ros2: str = "") -> RoomConfig:
    """``source`` with its router on a free loopback port, written into ``folder`` (plus a
    ``[ros2]`` section's text)."""
    import dataclasses

    room = load_room(source)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    room = dataclasses.replace(
        room,
        zenoh=dataclasses.replace(room.zenoh, mode="client", connect=(endpoint,)),
        router=dataclasses.replace(room.router, listen=(endpoint,)),
    )
    path = dump_room(room, folder / "room.toml")
    if ros2:
        path.write_text(path.read_text() + "\n[ros2]\n" + ros2)
    return load_room(path)


def start_node(config: Path, log: Path, *options: str, bare: bool = False) -> subprocess.Popen:
    """``space ros2 --config config`` as a process (this process's ROS domain, its own
    discovery set-up); output to ``log``. ``bare``: with no library path at all, and the ROS
    wheels' own start-up hook told it has run, so that only the node's own set-up remains."""
    out = open(log, "w")
    drop = ["FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_AUTOMATIC_DISCOVERY_RANGE"]
    if bare:
        drop += ["LD_LIBRARY_PATH", "RMW_IMPLEMENTATION", "SPACE_ROS_ENVIRONMENT"]
    env = {k: v for k, v in os.environ.items() if k not in drop}
    if bare:
        env["_ROS_WHEELS_BOOTSTRAP_COMPLETE"] = "1"
    return subprocess.Popen(
        [sys.executable, "-m", "space.nodes.ros2", "--config", str(config), *options],
        cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.terminate()
    try:
        return proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
