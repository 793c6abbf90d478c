"""``space export FILE.rrd --mcap OUT.mcap --csv OUT.csv``: a recording's positions for other
tools.

``--mcap``: every identified robot's position as the ROS 2 messages ``space ros2`` publishes
(``geometry_msgs/msg/PoseWithCovarianceStamped`` on ``/<prefix>/<robot>/pose``, with
``--odometry`` also ``nav_msgs/msg/Odometry`` on ``/<prefix>/<robot>/odom``; the same stamps,
frame id and covariance, from :mod:`space.rosmsg`), CDR-encoded by ``rosbags``, in an MCAP
file written with the ``mcap`` package under rosbag2's profile (``ros2``, schemas as
``ros2msg`` text, channels carrying the type hash), which ``ros2 bag``, Foxglove and Rerun
open. Each message's log and publish time is its capture time, so the file plays in capture
order. The prefix and frame id are the recording's room's ``[ros2]`` settings unless given.

``--csv``: one row per recorded position, identified or not, in capture order:
``timestamp_ns,robot,track,identity_bound,x_m,y_m,z_m``, the covariance's six distinct
entries (``cov_xx_m2`` … ``cov_zz_m2``), the velocity and the cameras (``;``-separated).

A recording without positions is one line, exit status 2; so is a missing ``rosbags`` or
``mcap`` (the ``ros2`` extra) when ``--mcap`` is asked for.
"""

from __future__ import annotations

import argparse
import csv
import tomllib
from collections.abc import Sequence
from pathlib import Path

from space.config import Ros2Settings, ros2_overrides, ros2_settings
from space.errors import ConfigError, SpaceError
from space.messages import MessageError, Position, decode
from space.nodes.ros2 import add_topic_arguments
from space.rosmsg import RobotNamer, default_prefix, odom_topic, pose_topic
from space.rosmsg import ros_pose as to_ros_pose

CSV_FIELDS = (
    "timestamp_ns", "robot", "track", "identity_bound", "x_m", "y_m", "z_m",
    "cov_xx_m2", "cov_xy_m2", "cov_xz_m2", "cov_yy_m2", "cov_yz_m2", "cov_zz_m2",
    "vx_m_s", "vy_m_s", "vz_m_s", "cameras",
)  # fmt: skip
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class ExportError(SpaceError):
    """A recording cannot be exported as asked."""


def recorded_positions(path: str | Path) -> list[Position]:
    """Every position a recording holds that decodes, in capture order (then robot);
    ExportError if there is none."""
    from space.viz import iter_raw, read_raw

    out = []
    for msg in iter_raw(read_raw(path), ("position",)):
        try:
            out.append(decode(msg.payload, Position))
        except MessageError:
            continue
    if not out:
        raise ExportError(f"{path}: the recording holds no robot positions")
    out.sort(key=lambda p: (p.timestamp_ns, p.robot))
    return out


def recorded_room(path: str | Path) -> tuple[tuple[str, ...], Ros2Settings]:
    """The robot ids and ``[ros2]`` settings of the room config a recording keeps (none and
    the defaults if it keeps none)."""
    from space.viz import read_config

    text = read_config(path).get("room.toml")
    if text is None:
        return (), Ros2Settings()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: its room.toml: {exc}") from None
    robots = tuple(str(r.get("id")) for r in data.get("robots", []) if isinstance(r, dict))
    return robots, ros2_settings(data.get("ros2", {}), f"{path} (room.toml)")


def write_csv(positions: Sequence[Position], out: str | Path) -> int:
    """One row per position (:data:`CSV_FIELDS`); returns the rows written."""
    with open(out, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(CSV_FIELDS)
        for p in positions:
            cov = p.covariance_m2
            writer.writerow([
                p.timestamp_ns, p.robot, p.track, int(p.identity_bound),
                *(repr(float(v)) for v in p.position_m),
                *(repr(float(cov[i][j])) for i, j in _UPPER),
                *(repr(float(v)) for v in p.velocity_m_s),
                ";".join(p.cameras),
            ])  # fmt: skip
    return len(positions)


def write_mcap(
    positions: Sequence[Position],
    out: str | Path,
    settings: Ros2Settings,
    robot_ids: Sequence[str] = (),
) -> dict[str, int]:
    """The identified robots' positions as ROS 2 messages in an MCAP file; returns the
    messages written per topic. ExportError if no position is of an identified robot."""
    from space import roswire
    from space.rosenv import RosUnavailable, require_rosbags

    require_rosbags()
    try:
        from mcap.writer import Writer
    except ImportError as exc:
        raise RosUnavailable(f"mcap is not installed ({exc}); pip install 'space[ros2]'") from None
    bound = [p for p in positions if p.identity_bound]
    if not bound:
        raise ExportError(
            f"{out}: none of the {len(positions)} positions is of an identified robot"
        )
    namer = RobotNamer(
        [*robot_ids, *dict.fromkeys(p.robot for p in bound if p.robot not in robot_ids)]
    )
    prefix = settings.prefix or default_prefix(bound[0].room)
    kinds = [(roswire.POSE_TYPE, pose_topic, roswire.pose_cdr)]
    if settings.odometry:
        kinds.append((roswire.ODOM_TYPE, odom_topic, roswire.odom_cdr))
    counts: dict[str, int] = {}
    with open(out, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="space")
        schemas = {}
        for ros_type, _, _ in kinds:
            text, _ = roswire.typestore().generate_msgdef(ros_type, ros_version=2)
            schemas[ros_type] = writer.register_schema(ros_type, "ros2msg", text.encode())
        channels: dict[str, int] = {}
        for p in bound:
            name = namer.name(p)
            if name is None:
                continue
            fields = to_ros_pose(p, name, settings.frame_id)
            for ros_type, topic_of, encode in kinds:
                topic = topic_of(prefix, name)
                if topic not in channels:
                    channels[topic] = writer.register_channel(
                        topic, "cdr", schemas[ros_type],
                        {"topic_type_hash": roswire.type_hash(ros_type)},
                    )  # fmt: skip
                counts[topic] = counts.get(topic, 0) + 1
                writer.add_message(
                    channels[topic], log_time=p.timestamp_ns, data=encode(fields),
                    publish_time=p.timestamp_ns, sequence=counts[topic],
                )  # fmt: skip
        writer.finish()
    return counts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space export``."""
    parser.add_argument("recording", type=Path, help="a recording (.rrd) of the room")
    parser.add_argument("--mcap", type=Path, default=None, help="MCAP file to write (ROS 2)")
    parser.add_argument("--csv", type=Path, default=None, help="CSV file to write")
    add_topic_arguments(parser, "write")


def run(args: argparse.Namespace) -> int:
    """``space export``: write what was asked; one line per file written."""
    if args.mcap is None and args.csv is None:
        raise ExportError("nothing to write: give --mcap OUT.mcap and/or --csv OUT.csv")
    positions = recorded_positions(args.recording)
    if args.csv is not None:
        rows = write_csv(positions, args.csv)
        print(f"{args.csv}: {rows} positions")
    if args.mcap is not None:
        robot_ids, settings = recorded_room(args.recording)
        keys = ("prefix", "frame_id", "odometry")
        settings = ros2_overrides(settings, {k: getattr(args, k) for k in keys})
        counts = write_mcap(positions, args.mcap, settings, robot_ids)
        topics = ", ".join(f"{t} {n}" for t, n in sorted(counts.items()))
        print(f"{args.mcap}: {sum(counts.values())} messages ({topics})")
    return 0
