"""The ROS 2 node: ``space ros2 --config ROOM.toml`` publishes the room's robots to ROS 2.

It subscribes to the room's positions (``space/<room>/robots/*/position``) and publishes, for
each identified robot, ``geometry_msgs/PoseWithCovarianceStamped`` on
``/<prefix>/<robot>/pose`` and, with ``odometry``, ``nav_msgs/Odometry`` on
``/<prefix>/<robot>/odom`` (fields as :mod:`space.rosmsg` lays them out: stamp = capture time,
the configured frame id, position covariance with orientation unknown). Tracks not yet
identified are not published. Publishers of the room's robots are made at start, so a
subscriber can match them before the first position.

Two wires:

- ``dds`` (default): a real rclpy node over the installed RMW (Fast DDS from the ``ros2``
  extra); the process puts the wheels' libraries on its own ``LD_LIBRARY_PATH`` first
  (:mod:`space.rosenv`), so it needs no environment set by hand.
- ``rmw_zenoh``: no ROS libraries at all; the node publishes on the room's own Zenoh session in
  rmw_zenoh's format (:mod:`space.roswire`: key expressions, liveliness tokens for the node
  and each publisher, attachments, CDR payloads), so robots running rmw_zenoh whose router
  connects to the room's receive the poses without a bridge.

Bad input never ends it: a position that does not decode is counted and skipped; a bound
robot id outside the room config whose ROS name is taken is not published (one warning). The
room's own robot ids are checked at start: two that would share a ROS name are one line
naming both, exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from space.config import (
    ROS2_DISCOVERY,
    ROS2_DURABILITY,
    ROS2_RELIABILITY,
    ROS2_WIRES,
    RoomConfig,
    Ros2Settings,
    ros2_overrides,
)
from space.messages import MessageError, Position, all_positions_key, decode
from space.rosmsg import (
    RobotNamer,
    RosPose,
    default_prefix,
    legal_token,
    odom_topic,
    pose_topic,
    ros_pose,
)
from space.runtime import sparse
from space.transport import Closeable, Transport

log = logging.getLogger("space.ros2")


class Sink(Protocol):
    """Where the ROS messages go: one publisher set per robot name."""

    def add_robot(self, name: str) -> None: ...

    def publish(self, fields: RosPose) -> None: ...

    def close(self) -> None: ...


@dataclass
class Ros2Stats:
    """Positions heard, published (as poses), skipped as unidentified tracks, refused ids
    and undecodable messages."""

    received: int = 0
    published: int = 0
    unidentified: int = 0
    refused: int = 0
    bad: int = 0


def node_name(settings: Ros2Settings, room: str) -> str:
    """The ROS node's name: configured, or ``space_<room>``."""
    return settings.node_name or f"space_{legal_token(room)}"


def topics(settings: Ros2Settings, room: str, name: str) -> tuple[str, str | None]:
    """(pose topic, odometry topic or None) of robot ``name``."""
    prefix = settings.prefix or default_prefix(room)
    return pose_topic(prefix, name), odom_topic(prefix, name) if settings.odometry else None


class Bridge:
    """Positions (``space.position/1`` payloads) in, ROS messages out through a :class:`Sink`.
    ``on_published(fields)`` is called after each pose is handed over."""

    def __init__(
        self,
        room: RoomConfig,
        sink: Sink,
        settings: Ros2Settings | None = None,
        on_published: Callable[[RosPose], None] | None = None,
    ) -> None:
        self.room = room
        self.settings = settings or room.ros2
        self.namer = RobotNamer(room.robot_ids)
        self.sink = sink
        self.stats = Ros2Stats()
        self._on_published = on_published
        self._lock = threading.Lock()
        for name in self.namer.names.values():
            sink.add_robot(name)

    def on_position(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.stats.received += 1
            try:
                pos = decode(payload, Position)
            except MessageError as exc:
                self.stats.bad += 1
                if sparse(self.stats.bad):
                    log.warning("%s: %s (%d so far)", key, exc, self.stats.bad)
                return
            if not pos.identity_bound:
                self.stats.unidentified += 1
                return
            known = pos.robot in self.namer.names
            name = self.namer.name(pos)
            if name is None:
                self.stats.refused += 1
                if self.stats.refused == 1:
                    log.warning("robot %r: its ROS name is taken; not published", pos.robot)
                return
            if not known:
                self.sink.add_robot(name)
            fields = ros_pose(pos, name, self.settings.frame_id)
            self.sink.publish(fields)
            self.stats.published += 1
        if self._on_published is not None:
            self._on_published(fields)


# ----------------------------------------------------------------------------- rclpy (DDS)


def _qos(rclpy_qos: Any, settings: Ros2Settings) -> Any:
    reliability = {
        "reliable": rclpy_qos.ReliabilityPolicy.RELIABLE,
        "best_effort": rclpy_qos.ReliabilityPolicy.BEST_EFFORT,
    }[settings.reliability]
    durability = {
        "volatile": rclpy_qos.DurabilityPolicy.VOLATILE,
        "transient_local": rclpy_qos.DurabilityPolicy.TRANSIENT_LOCAL,
    }[settings.durability]
    return rclpy_qos.QoSProfile(
        history=rclpy_qos.HistoryPolicy.KEEP_LAST,
        depth=settings.depth,
        reliability=reliability,
        durability=durability,
    )


def fill_pose(msg: Any, fields: RosPose) -> Any:
    """Fill an rclpy ``PoseWithCovarianceStamped`` (or Odometry's header and pose)."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = fields.stamp
    msg.header.frame_id = fields.frame_id
    pose = msg.pose
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = fields.position_m
    o = pose.pose.orientation
    o.x, o.y, o.z, o.w = 0.0, 0.0, 0.0, 1.0
    pose.covariance = fields.pose_covariance
    return msg


class RclpySink:
    """An rclpy node with a pose (and odometry) publisher per robot."""

    def __init__(self, room: RoomConfig, settings: Ros2Settings) -> None:
        from space.rosenv import import_rclpy

        rclpy = import_rclpy()
        import rclpy.qos as rclpy_qos
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from rclpy.signals import SignalHandlerOptions

        self._rclpy = rclpy
        self._pose_type, self._odom_type = PoseWithCovarianceStamped, Odometry
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        name = node_name(settings, room.room)
        self.node = rclpy.create_node(name, context=self.context)
        self.settings = settings
        self.room = room.room
        self.qos = _qos(rclpy_qos, settings)
        self._publishers: dict[str, tuple[Any, Any | None]] = {}

    def add_robot(self, name: str) -> None:
        pose_t, odom_t = topics(self.settings, self.room, name)
        pose_pub = self.node.create_publisher(self._pose_type, pose_t, self.qos)
        odom_pub = None
        if odom_t is not None:
            odom_pub = self.node.create_publisher(self._odom_type, odom_t, self.qos)
        self._publishers[name] = (pose_pub, odom_pub)

    def publish(self, fields: RosPose) -> None:
        pose_pub, odom_pub = self._publishers[fields.name]
        pose_pub.publish(fill_pose(self._pose_type(), fields))
        if odom_pub is not None:
            odom = fill_pose(self._odom_type(), fields)
            odom.child_frame_id = fields.frame_id
            odom.twist.twist.linear.x, odom.twist.twist.linear.y, odom.twist.twist.linear.z = (
                fields.velocity_m_s
            )
            odom.twist.covariance = fields.twist_covariance
            odom_pub.publish(odom)

    def close(self) -> None:
        self.node.destroy_node()
        self._rclpy.shutdown(context=self.context)


# ----------------------------------------------------------------------------- rmw_zenoh


class RmwZenohSink:
    """Publishes on a Zenoh session in rmw_zenoh's format: a liveliness token for the node and
    for each publisher, every message a ``put`` of its CDR with rmw_zenoh's attachment."""

    def __init__(self, room: RoomConfig, settings: Ros2Settings, transport: Transport) -> None:
        import os

        from space import roswire
        from space.rosenv import require_rosbags
        from space.transport import AttachedPublisher, declare_token, session_id

        require_rosbags()
        self._wire = roswire
        self._publisher_type = AttachedPublisher
        self._declare_token = declare_token
        self.transport = transport
        self.settings = settings
        self.room = room.room
        domain = settings.domain_id
        if domain is None:
            domain = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
        self.domain_id = domain
        name = node_name(settings, room.room)
        self.node = roswire.ZenohNode(session_id(transport), 0, name, domain_id=domain)
        self.qos = roswire.qos_keyexpr(settings.reliability, settings.durability, settings.depth)
        self._tokens: list[Closeable] = [declare_token(transport, self.node.token())]
        self._publishers: dict[str, list[tuple[Any, bytes, str, list[int]]]] = {}
        self._next_entity = 1

    def _publisher(self, topic: str, ros_type: str) -> tuple[Any, bytes, str, list[int]]:
        token = self.node.publisher_token(self._next_entity, topic, ros_type, self.qos)
        self._next_entity += 1
        self._tokens.append(self._declare_token(self.transport, token))
        key = self._wire.topic_key(self.domain_id, topic, ros_type)
        return self._publisher_type(self.transport, key), self._wire.gid(token), ros_type, [0]

    def add_robot(self, name: str) -> None:
        pose_t, odom_t = topics(self.settings, self.room, name)
        pubs = [self._publisher(pose_t, self._wire.POSE_TYPE)]
        if odom_t is not None:
            pubs.append(self._publisher(odom_t, self._wire.ODOM_TYPE))
        self._publishers[name] = pubs

    def publish(self, fields: RosPose) -> None:
        for publisher, gid, ros_type, counter in self._publishers[fields.name]:
            cdr = (
                self._wire.pose_cdr(fields)
                if ros_type == self._wire.POSE_TYPE
                else self._wire.odom_cdr(fields)
            )
            counter[0] += 1
            publisher.put(cdr, self._wire.attachment(counter[0], time.time_ns(), gid))

    def close(self) -> None:
        for pubs in self._publishers.values():
            for publisher, *_ in pubs:
                publisher.close()
        for token in self._tokens:
            token.close()


# ----------------------------------------------------------------------------- node


def make_sink(room: RoomConfig, settings: Ros2Settings, transport: Transport) -> Sink:
    """The sink of ``settings.wire``."""
    if settings.wire == "rmw_zenoh":
        return RmwZenohSink(room, settings, transport)
    return RclpySink(room, settings)


def main(
    room: RoomConfig,
    *,
    transport: Transport,
    settings: Ros2Settings | None = None,
    sink: Sink | None = None,
    stop_event: threading.Event | None = None,
    count: int | None = None,
    on_ready: Callable[[Bridge], None] | None = None,
) -> Ros2Stats:
    """Run the ROS 2 node of ``room`` on ``transport`` until ``stop_event`` is set (or ``count``
    poses were published); returns its counters."""
    settings = settings or room.ros2
    stop = stop_event or threading.Event()
    sink = sink or make_sink(room, settings, transport)

    def published(_fields: RosPose) -> None:
        if count is not None and bridge.stats.published >= count:
            stop.set()

    try:
        bridge = Bridge(room, sink, settings, on_published=published)
        handle = transport.subscribe(all_positions_key(room.room), bridge.on_position)
        try:
            if on_ready is not None:
                on_ready(bridge)
            while not stop.wait(0.2):
                pass
        finally:
            handle.close()
    finally:
        sink.close()
    return bridge.stats


# ----------------------------------------------------------------------------- command line


def add_topic_arguments(parser: argparse.ArgumentParser, verb: str) -> None:
    """``--prefix``, ``--frame-id``, ``--odometry``: how positions become ROS 2 topics (shared
    by ``space ros2`` and ``space export --mcap``; ``verb``: what is done with Odometry)."""
    parser.add_argument("--prefix", default=None, help="topic namespace (default /space/<room>)")
    parser.add_argument("--frame-id", default=None, help="header frame id (default map)")
    parser.add_argument(
        "--odometry",
        action=argparse.BooleanOptionalAction,
        default=None,
        help=f"also {verb} nav_msgs/Odometry on /<prefix>/<robot>/odom",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space ros2`` (each overrides the room's ``[ros2]`` section)."""
    parser.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    add_topic_arguments(parser, "publish")
    parser.add_argument("--reliability", choices=ROS2_RELIABILITY, default=None)
    parser.add_argument("--durability", choices=ROS2_DURABILITY, default=None)
    parser.add_argument("--depth", type=int, default=None, help="QoS history depth (keep last)")
    parser.add_argument("--wire", choices=ROS2_WIRES, default=None, help="dds or rmw_zenoh")
    parser.add_argument("--domain-id", type=int, default=None, help="rmw_zenoh's domain id")
    parser.add_argument("--node-name", default=None, help="ROS node name (default space_<room>)")
    parser.add_argument(
        "--discovery", choices=ROS2_DISCOVERY, default=None, help="DDS: loopback or network"
    )
    parser.add_argument("--count", type=int, default=None, help="exit after this many poses")
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")


def settings_from_args(room: RoomConfig, args: argparse.Namespace) -> Ros2Settings:
    """The room's ``[ros2]`` settings with the command line's options over them."""
    keys = ("prefix", "frame_id", "odometry", "reliability", "durability", "depth", "wire",
            "domain_id", "node_name", "discovery")  # fmt: skip
    return ros2_overrides(room.ros2, {k: getattr(args, k) for k in keys})


def run(args: argparse.Namespace) -> int:
    """``space ros2``: publish the room's robots to ROS 2 until SIGINT/SIGTERM."""
    from space.config import load_room
    from space.rosenv import ensure_ros_environment, import_rclpy, use_discovery
    from space.runtime import setup_logging, stop_on_signals
    from space.transport import open_transport

    setup_logging(args.log_level)
    room = load_room(args.config)
    settings = settings_from_args(room, args)
    RobotNamer(room.robot_ids)  # colliding names: one line before anything starts
    discovery = "Zenoh"
    if settings.wire == "dds":
        ensure_ros_environment()
        import_rclpy()
        discovery = use_discovery(settings.discovery)
    stop = threading.Event()

    def ready(bridge: Bridge) -> None:
        first = next(iter(bridge.namer.names.values()), "<robot>")
        pose_t, odom_t = topics(settings, room.room, first)
        also = f" and {odom_t}" if odom_t else ""
        print(
            f"space ros2: room {room.room}: publishing {pose_t}{also} (and the other robots'), "
            f"frame {settings.frame_id}, wire {settings.wire}, {settings.reliability}, "
            f"depth {settings.depth}, discovery {discovery}",
            flush=True,
        )

    with stop_on_signals(stop), open_transport(room.zenoh) as transport:
        stats = main(
            room, transport=transport, settings=settings, stop_event=stop, count=args.count,
            on_ready=ready,
        )  # fmt: skip
    log.info(
        "ros2 stopped: %d positions, %d published, %d unidentified, %d refused, %d bad",
        stats.received,
        stats.published,
        stats.unidentified,
        stats.refused,
        stats.bad,
    )
    return 0


def _cli(argv: list[str] | None = None) -> int:
    from space.runtime import run_module

    return run_module("space ros2", "Publish the room's robots to ROS 2.", add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(_cli())
