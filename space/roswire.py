"""ROS 2 messages as bytes: CDR through ``rosbags``, and rmw_zenoh's key expressions,
liveliness tokens and attachments (pure: bytes and strings in and out, no network).

CDR: ``geometry_msgs/msg/PoseWithCovarianceStamped`` and ``nav_msgs/msg/Odometry`` of a
:class:`~space.rosmsg.RosPose`, serialised by ``rosbags`` with the ROS 2 Jazzy type store
(little-endian CDR with its 4-byte encapsulation header, what every RMW puts on the wire and
``ros2 bag`` stores); ``rosbags`` also gives each type's REP-2016 hash (``RIHS01_…``).

rmw_zenoh (its ``docs/design.md``, the zenoh-cpp based version of the Jazzy release):

- a topic's key expression is ``<domain_id>/<fully qualified name without its leading
  '/'>/<DDS type name>/<type hash>``, e.g.
  ``0/space/demo/alpha/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_…``;
- every node and publisher holds a liveliness token,
  ``@ros2_lv/<domain_id>/<session id>/<node id>/<node id>/NN/<enclave>/<namespace>/<node name>``
  and ``@ros2_lv/<domain_id>/<session id>/<node id>/<entity id>/MP/<enclave>/<namespace>/
  <node name>/<topic>/<type>/<type hash>/<qos>``, names mangled (each ``/`` -> ``%``, an
  empty one ``%``), the QoS in rmw_zenoh's compact form (a field left empty where it is
  rmw_zenoh's default: reliable, volatile, keep last, depth 42, no deadline, lifespan or lease);
- each ``put`` carries an attachment: the sequence number (int64, little-endian), the source
  timestamp (int64 ns since the UNIX epoch, little-endian), one byte holding the publisher
  GID's length (16) and the 16 GID bytes.
"""

from __future__ import annotations

import functools
import hashlib
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from space.rosmsg import ORIENTATION_XYZW, RosPose, stamp_ns

POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOM_TYPE = "nav_msgs/msg/Odometry"
ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
_ATTACHMENT = struct.Struct("<qqB")
_DEFAULT_DEPTH = 42


@functools.cache
def typestore() -> Any:
    """The ``rosbags`` type store of ROS 2 Jazzy (ImportError if rosbags is missing)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def type_hash(ros_type: str) -> str:
    """REP-2016 hash of a type (``RIHS01_<sha256 hex>``), as ROS 2 computes it."""
    return typestore().hash_rihs01(ros_type)


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the type name on the wire)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


# ----------------------------------------------------------------------------- messages


def _header(fields: RosPose) -> Any:
    t = typestore().types
    sec, nanosec = fields.stamp
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
        frame_id=fields.frame_id,
    )


def _pose_with_covariance(fields: RosPose) -> Any:
    t = typestore().types
    x, y, z = fields.position_m
    qx, qy, qz, qw = ORIENTATION_XYZW
    return t["geometry_msgs/msg/PoseWithCovariance"](
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
        covariance=np.array(fields.pose_covariance, dtype=np.float64),
    )


def pose_message(fields: RosPose) -> Any:
    """A rosbags ``PoseWithCovarianceStamped``."""
    t = typestore().types
    return t[POSE_TYPE](header=_header(fields), pose=_pose_with_covariance(fields))


def odom_message(fields: RosPose) -> Any:
    """A rosbags ``Odometry`` (child frame = header frame: the twist is in the room frame)."""
    t = typestore().types
    vector = t["geometry_msgs/msg/Vector3"]
    vx, vy, vz = fields.velocity_m_s
    twist = t["geometry_msgs/msg/TwistWithCovariance"](
        twist=t["geometry_msgs/msg/Twist"](
            linear=vector(x=vx, y=vy, z=vz), angular=vector(x=0.0, y=0.0, z=0.0)
        ),
        covariance=np.array(fields.twist_covariance, dtype=np.float64),
    )
    return t[ODOM_TYPE](
        header=_header(fields),
        child_frame_id=fields.frame_id,
        pose=_pose_with_covariance(fields),
        twist=twist,
    )


def pose_cdr(fields: RosPose) -> bytes:
    """``PoseWithCovarianceStamped`` of ``fields`` as CDR bytes."""
    return bytes(typestore().serialize_cdr(pose_message(fields), POSE_TYPE))


def odom_cdr(fields: RosPose) -> bytes:
    """``Odometry`` of ``fields`` as CDR bytes."""
    return bytes(typestore().serialize_cdr(odom_message(fields), ODOM_TYPE))


def decode_cdr(data: bytes, ros_type: str) -> Any:
    """A CDR message back as a rosbags object."""
    return typestore().deserialize_cdr(data, ros_type)


def pose_of(message: Any) -> tuple[int, str, tuple[float, float, float], tuple[float, ...]]:
    """(stamp ns, frame id, position m, 36 covariance values) of a decoded pose message
    (rosbags or rclpy ``PoseWithCovarianceStamped``)."""
    header, pose = message.header, message.pose
    p = pose.pose.position
    return (
        stamp_ns(header.stamp.sec, header.stamp.nanosec),
        header.frame_id,
        (p.x, p.y, p.z),
        tuple(float(v) for v in pose.covariance),
    )


# ----------------------------------------------------------------------------- rmw_zenoh


def mangle(name: str) -> str:
    """A ROS name with each ``/`` replaced by ``%`` (``%`` for an empty one)."""
    return name.replace("/", "%") if name else "%"


def topic_key(domain_id: int, topic: str, ros_type: str) -> str:
    """The key expression rmw_zenoh publishes ``topic`` (fully qualified) of ``ros_type`` on."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def qos_keyexpr(reliability: str, durability: str, depth: int) -> str:
    """rmw_zenoh's compact QoS string (``<reliability>:<durability>:<history>,<depth>:
    <deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``, empty where default);
    rmw's enum values: best effort 2, transient local 1."""
    rel = "" if reliability == "reliable" else "2"
    dur = "" if durability == "volatile" else "1"
    depth_text = "" if depth == _DEFAULT_DEPTH else str(depth)
    return f"{rel}:{dur}:,{depth_text}:,:,:,,"


@dataclass(frozen=True)
class ZenohNode:
    """A ROS node as rmw_zenoh announces it: the Zenoh session id, the node's id within the
    session, its namespace (``/`` for none), name and domain."""

    session_id: str
    node_id: int
    name: str
    namespace: str = "/"
    domain_id: int = 0
    enclave: str = ""

    def _head(self, entity_id: int, kind: str) -> str:
        ns = "" if self.namespace == "/" else self.namespace
        return (
            f"{ADMIN_SPACE}/{self.domain_id}/{self.session_id}/{self.node_id}/{entity_id}/"
            f"{kind}/{mangle(self.enclave)}/{mangle(ns)}/{self.name}"
        )

    def token(self) -> str:
        """The node's liveliness token key."""
        return self._head(self.node_id, "NN")

    def publisher_token(self, entity_id: int, topic: str, ros_type: str, qos: str) -> str:
        """A publisher's liveliness token key (``topic`` fully qualified)."""
        return (
            f"{self._head(entity_id, 'MP')}/{mangle(topic)}/{dds_type_name(ros_type)}/"
            f"{type_hash(ros_type)}/{qos}"
        )


def gid(token: str) -> bytes:
    """A publisher's 16-byte GID: the first bytes of the SHA-256 of its liveliness token
    (unique per session, node and entity, since the token names them)."""
    return hashlib.sha256(token.encode("utf-8")).digest()[:GID_SIZE]


def attachment(sequence: int, source_timestamp_ns: int, publisher_gid: bytes) -> bytes:
    """rmw_zenoh's attachment of one ``put``."""
    if len(publisher_gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(publisher_gid)}")
    return _ATTACHMENT.pack(sequence, source_timestamp_ns, GID_SIZE) + publisher_gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an rmw_zenoh attachment; ValueError if
    it is not one."""
    if len(data) < _ATTACHMENT.size:
        raise ValueError(f"an rmw_zenoh attachment has at least {_ATTACHMENT.size} bytes")
    sequence, source_ns, size = _ATTACHMENT.unpack_from(data)
    gid_bytes = bytes(data[_ATTACHMENT.size :])
    if len(gid_bytes) != size:
        raise ValueError(f"GID length byte says {size}, {len(gid_bytes)} bytes follow")
    return sequence, source_ns, gid_bytes
