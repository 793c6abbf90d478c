"""``space ros2`` as a real ROS 2 node: a real rclpy subscriber in this process receives the
demo room's positions (those a run of ``space demo`` published) from the node, a process of
its own, over Fast DDS on loopback; and the node's bad inputs, one line each."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from demo_support import reference_run
from ros2_support import ROOT, loopback_room, start_node, stop, wait_for

from space.config import ZenohSettings
from space.messages import Position, decode
from space.rosmsg import UNKNOWN_VARIANCE, covariance_6x6, stamp_ns
from space.transport import open_transport

EXAMPLE = ROOT / "deploy" / "room.example.toml"


@pytest.fixture
def domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A ROS domain of this test's own, loopback-only discovery for this process."""
    from space.rosenv import use_discovery

    pytest.importorskip("rclpy")
    domain_id = random.randint(100, 199)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id))
    monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE", raising=False)
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE", raising=False)
    use_discovery("loopback")
    return domain_id


@pytest.mark.slow
def test_a_ros_subscriber_receives_every_bound_position_of_the_demo_room(
    tmp_path_factory: pytest.TempPathFactory, room_calibration, tmp_path: Path, domain: int
) -> None:
    run = reference_run(tmp_path_factory, room_calibration.path.parent / "calibration")
    lines = run.positions.read_text().splitlines()
    positions = [decode(line.encode(), Position) for line in lines]
    bound = [p for p in positions if p.identity_bound]
    assert bound and len(bound) < len(positions)  # the run's first positions are unbound tracks

    # A reliable writer that keeps the last 10 (ROS's usual depth) drops, by design, what a
    # reader falls behind by more than that: some 65 ms of this room's ~150 positions a second,
    # which a loaded machine's listener here can lag. Kept as deep as the listener's history.
    ros2 = 'frame_id = "room"\nodometry = true\ndepth = 1000\n'
    room = loopback_room(tmp_path, ros2=ros2)
    robots = sorted({p.robot for p in bound})
    topics = [f"/space/demo/{r}/{k}" for r in robots for k in ("pose", "odom")]
    router = open_transport(ZenohSettings(mode="router", listen=room.zenoh.connect))
    node = start_node(room.path, tmp_path / "node.log")
    from space.apps.bench.ros2 import RosListener

    listener = RosListener(topics)
    publisher = open_transport(room.zenoh)
    try:
        assert wait_for(listener.matched, 30), (tmp_path / "node.log").read_text()
        key = "space/demo/robots/alpha/position"
        assert publisher.wait_for_subscribers(key, 10)
        # at the pace the demo published them (their capture times' spacing)
        start_s, first_ns = time.monotonic(), positions[0].timestamp_ns
        for line, pos in zip(lines, positions, strict=True):
            time.sleep(max(0.0, start_s + (pos.timestamp_ns - first_ns) / 1e9 - time.monotonic()))
            publisher.publish(f"space/demo/robots/{pos.robot}/position", line.encode())
        assert wait_for(lambda: listener.count() >= 2 * len(bound), 20)
        time.sleep(0.3)  # nothing more arrives
        graph = listener.topic_names()
    finally:
        publisher.close()
        listener.close()
        assert stop(node) == 0, (tmp_path / "node.log").read_text()
        router.close()

    assert listener.count() == 2 * len(bound)
    assert not [t for t in graph if "track" in t]  # no topic for an unidentified track
    for robot in robots:
        expected = [p for p in bound if p.robot == robot]
        poses = [m for m, _ in listener.received[f"/space/demo/{robot}/pose"]]
        odoms = [m for m, _ in listener.received[f"/space/demo/{robot}/odom"]]
        assert len(poses) == len(odoms) == len(expected)
        for msg, odom, pos in zip(poses, odoms, expected, strict=True):
            assert stamp_ns(msg.header.stamp.sec, msg.header.stamp.nanosec) == pos.timestamp_ns
            assert msg.header.frame_id == "room"
            p = msg.pose.pose.position
            assert (p.x, p.y, p.z) == pos.position_m
            q = msg.pose.pose.orientation
            assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)
            np.testing.assert_array_equal(msg.pose.covariance, covariance_6x6(pos.covariance_m2))
            assert odom.header.stamp == msg.header.stamp and odom.child_frame_id == "room"
            v = odom.twist.twist.linear
            assert (v.x, v.y, v.z) == pos.velocity_m_s
            assert odom.twist.covariance[35] == UNKNOWN_VARIANCE


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_robot_ids_that_would_share_a_ros_name_are_one_line_naming_both(tmp_path: Path) -> None:
    text = EXAMPLE.read_text().replace('id = "bravo"', 'id = "robot-1"')
    text = text.replace('id = "charlie"', 'id = "robot_1"')
    config = tmp_path / "room.toml"
    config.write_text(text)
    proc = subprocess.run(
        [sys.executable, "-m", "space.apps.cli", "ros2", "--config", str(config)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    line = one_line_error(proc)
    assert "'robot-1'" in line and "'robot_1'" in line and line.startswith("space ros2: ")


def test_without_the_ros_wheels_the_node_says_which_extra_to_install() -> None:
    code = (
        "import sys; sys.modules['rclpy'] = None; from space.apps.cli import main; "
        f"sys.exit(main(['ros2', '--config', {str(EXAMPLE)!r}]))"
    )
    env = {k: v for k, v in os.environ.items() if k != "SPACE_ROS_ENVIRONMENT"}
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, env=env,
        timeout=60,
    )  # fmt: skip
    line = one_line_error(proc)
    assert "ros2 extra" in line and "pip install 'space[ros2]'" in line


def test_a_bad_option_is_one_line(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "space.apps.cli", "ros2", "--config", str(EXAMPLE),
         "--prefix", "a/2b"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert "prefix" in one_line_error(proc)


@pytest.mark.slow
def test_with_no_environment_set_the_node_starts_and_names_topic_frame_wire_and_qos(
    tmp_path: Path, domain: int
) -> None:
    room = loopback_room(tmp_path)
    router = open_transport(ZenohSettings(mode="router", listen=room.zenoh.connect))
    node = start_node(room.path, tmp_path / "node.log", "--reliability", "best_effort", bare=True)
    try:
        assert wait_for(lambda: "space ros2: room" in (tmp_path / "node.log").read_text(), 30)
    finally:
        assert stop(node) == 0
        router.close()
    line = next(
        ln for ln in (tmp_path / "node.log").read_text().splitlines() if "space ros2: room" in ln
    )
    assert "/space/demo/alpha/pose" in line and "frame map" in line and "wire dds" in line
    assert "best_effort" in line and "discovery loopback only" in line
