"""Positions as ROS 2 message fields (space.rosmsg), the [ros2] room section and its
command-line overrides: names made legal, collisions named, stamps, covariance layout."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from space.config import Ros2Settings, load_room, ros2_overrides
from space.errors import ConfigError
from space.messages import Position
from space.rosmsg import (
    UNKNOWN_VARIANCE,
    RobotNamer,
    RosNameError,
    check_namespace,
    covariance_6x6,
    default_prefix,
    legal_token,
    robot_names,
    ros_pose,
    stamp,
    stamp_ns,
)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"
COV = ((4e-6, 1e-7, -2e-7), (1e-7, 9e-6, 3e-7), (-2e-7, 3e-7, 2.5e-5))


def position(robot: str = "alpha", timestamp_ns: int = 1_800_000_002_991_000_123) -> Position:
    bound = not robot.startswith("track-")
    return Position(
        room="demo", robot=robot, track=3 if bound else int(robot.split("-")[1]),
        timestamp_ns=timestamp_ns, position_m=(4.4726, 2.7851, 0.2998), covariance_m2=COV,
        velocity_m_s=(-0.087, 0.468, -0.002), cameras=("cam0", "cam1"), identity_bound=bound,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("robot_id", "name"),
    [
        ("alpha", "alpha"),
        ("robot-1", "robot_1"),
        ("r2.d2", "r2_d2"),
        ("a--b", "a_b"),
        ("a__b", "a_b"),
        ("7up", "r7up"),
        ("Bravo_", "Bravo_"),
    ],
)
def test_ids_become_legal_ros_name_tokens(robot_id: str, name: str) -> None:
    assert legal_token(robot_id) == name
    assert check_namespace(name) == f"/{name}"


def test_two_ids_that_would_share_a_name_are_one_error_naming_both() -> None:
    assert robot_names(["alpha", "bravo"]) == {"alpha": "alpha", "bravo": "bravo"}
    with pytest.raises(RosNameError) as err:
        robot_names(["alpha", "robot-1", "robot_1"])
    text = str(err.value)
    assert "'robot-1'" in text and "'robot_1'" in text and "'robot_1'" in text.split("name")[1]
    assert "\n" not in text


def test_namespaces_are_checked_and_the_default_prefix_holds_the_room() -> None:
    assert check_namespace("lab/room_2") == "/lab/room_2"
    assert check_namespace("/lab/") == "/lab"
    assert default_prefix("demo") == "/space/demo"
    assert default_prefix("hall-3") == "/space/hall_3"
    for bad in ("lab/2nd", "a b", "a__b", "a//b"):
        with pytest.raises(RosNameError, match="not a ROS name token"):
            check_namespace(bad)


def test_stamps_split_capture_time_exactly() -> None:
    ts = 1_800_000_002_991_000_123
    assert stamp(ts) == (1_800_000_002, 991_000_123)
    assert stamp_ns(*stamp(ts)) == ts
    assert stamp(5) == (0, 5)


def test_pose_covariance_holds_the_position_block_and_marks_orientation_unknown() -> None:
    cov = np.array(covariance_6x6(COV)).reshape(6, 6)
    np.testing.assert_array_equal(cov[:3, :3], np.array(COV))
    np.testing.assert_array_equal(cov[3:, 3:], np.eye(3) * UNKNOWN_VARIANCE)
    assert not cov[:3, 3:].any() and not cov[3:, :3].any()
    unknown = np.array(covariance_6x6(None)).reshape(6, 6)
    np.testing.assert_array_equal(unknown, np.eye(6) * UNKNOWN_VARIANCE)


def test_ros_pose_carries_stamp_frame_position_covariance_and_velocity() -> None:
    pos = position()
    fields = ros_pose(pos, "alpha", "odom")
    assert fields.stamp == (1_800_000_002, 991_000_123)
    assert fields.frame_id == "odom"
    assert fields.position_m == pos.position_m
    assert fields.velocity_m_s == pos.velocity_m_s
    assert fields.pose_covariance[0] == COV[0][0] and fields.pose_covariance[7] == COV[1][1]
    assert fields.pose_covariance[2] == COV[0][2] and fields.pose_covariance[14] == COV[2][2]
    assert fields.pose_covariance[21] == UNKNOWN_VARIANCE
    assert fields.twist_covariance[0] == UNKNOWN_VARIANCE  # the position carries none
    vcov = ((0.01, 0.0, 0.0), (0.0, 0.02, 0.0), (0.0, 0.0, 0.03))
    with_velocity = dataclasses.replace(pos, velocity_covariance_m2_s2=vcov)
    twist = np.array(ros_pose(with_velocity, "alpha").twist_covariance).reshape(6, 6)
    np.testing.assert_array_equal(twist[:3, :3], np.array(vcov))
    np.testing.assert_array_equal(twist[3:, 3:], np.eye(3) * UNKNOWN_VARIANCE)


def test_the_namer_skips_tracks_names_strangers_and_refuses_taken_names() -> None:
    namer = RobotNamer(["alpha", "robot_1"])
    assert namer.name(position("track-4")) is None
    assert namer.name(position("alpha")) == "alpha"
    assert namer.name(position("robot.1")) is None  # would be robot_1, a room robot's name
    assert namer.refused == {"robot.1"}
    assert namer.name(position("delta-9")) == "delta_9"


def write_room(tmp_path: Path, ros2: str) -> Path:
    text = EXAMPLE.read_text() + "\n[ros2]\n" + ros2
    path = tmp_path / "room.toml"
    path.write_text(text)
    return path


def test_the_ros2_section_is_read_with_defaults_and_overridden_by_options(tmp_path: Path) -> None:
    assert load_room(EXAMPLE).ros2 == Ros2Settings()
    room = load_room(
        write_room(
            tmp_path,
            'prefix = "lab/arena"\nframe_id = "odom"\nodometry = true\n'
            'reliability = "best_effort"\ndepth = 5\nwire = "rmw_zenoh"\ndomain_id = 7\n',
        )
    )
    s = room.ros2
    assert (s.prefix, s.frame_id, s.odometry, s.reliability, s.depth, s.wire, s.domain_id) == (
        "/lab/arena", "odom", True, "best_effort", 5, "rmw_zenoh", 7,
    )  # fmt: skip
    over = ros2_overrides(s, {"frame_id": "map", "depth": None, "wire": "dds"})
    assert (over.frame_id, over.depth, over.wire, over.prefix) == ("map", 5, "dds", "/lab/arena")


@pytest.mark.parametrize(
    ("ros2", "where"),
    [
        ('prefix = "lab/2nd"\n', "ros2.prefix"),
        ('reliability = "sometimes"\n', "ros2.reliability"),
        ("depth = 0\n", "ros2.depth"),
        ("domain_id = 300\n", "ros2.domain_id"),
        ("odometri = true\n", "ros2.odometri"),
    ],
)
def test_a_bad_ros2_key_is_one_line_naming_file_and_key(
    tmp_path: Path, ros2: str, where: str
) -> None:
    path = write_room(tmp_path, ros2)
    with pytest.raises(ConfigError) as err:
        load_room(path)
    assert str(err.value).startswith(f"{path.resolve()}: {where}")
    assert "\n" not in str(err.value)


def test_a_bad_option_names_the_command_line() -> None:
    with pytest.raises(ConfigError, match=r"^command line: depth"):
        ros2_overrides(Ros2Settings(), {"depth": -1})
    assert ros2_overrides(Ros2Settings(), {}) == Ros2Settings()
