"""Positions as ROS 2 messages: legal names, stamps and covariance layouts (pure, no ROS import).

What every ROS 2 output of a room (the ``space ros2`` node over DDS or rmw_zenoh, and MCAP
exports) shares, so they all put the same numbers in the same fields:

- **Names.** A ROS name token holds letters, digits and ``_``, does not start with a digit and
  has no ``__``; robot and room ids may also hold ``.`` and ``-``. :func:`legal_token` maps an
  id onto a token (``.`` and ``-`` become ``_``, runs of ``_`` one, a leading digit gets an
  ``r``); :func:`robot_names` does it for a room's robots and refuses two ids that would share
  a name. Topics: ``/<prefix>/<robot>/pose`` and ``/<prefix>/<robot>/odom``; the prefix is
  ``space/<room>`` unless configured.
- **Stamps.** ``header.stamp`` is the position's capture time (``timestamp_ns``), split into
  ``sec`` and ``nanosec``, never the time it arrived.
- **Covariance.** ``PoseWithCovariance.covariance`` is 6 × 6 row-major over
  (x, y, z, rotation about x, y, z): the position's 3 × 3 covariance in the top-left block,
  orientation unknown (identity quaternion, variance :data:`UNKNOWN_VARIANCE` on its diagonal,
  no correlation), as robot_localization expects when only x, y, z are fused. The twist's is
  laid out the same way: the velocity's covariance where the position carries one, the rest
  unknown.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from space.errors import SpaceError

if TYPE_CHECKING:  # the room config validates prefixes here, and messages import the config
    from space.messages import Position

UNKNOWN_VARIANCE = 1.0e6
"""Variance (rad², or m²/s² for an unknown velocity) marking a component as not measured."""

ORIENTATION_XYZW = (0.0, 0.0, 0.0, 1.0)
DEFAULT_FRAME_ID = "map"
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class RosNameError(SpaceError):
    """An id or prefix cannot be a ROS name, or two ids would share one."""


def legal_token(text: str) -> str:
    """``text`` (a room or robot id: letters, digits, ``_ . -``) as a ROS name token."""
    token = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", text))
    if not token or token[0].isdigit():
        token = "r" + token
    return token


def check_namespace(prefix: str, what: str = "prefix") -> str:
    """``prefix`` (``a/b``, with or without a leading ``/``) as ``/a/b``; RosNameError naming
    ``what`` if a token is not legal."""
    tokens = [t for t in prefix.strip("/").split("/")]
    for token in tokens:
        if not _TOKEN.fullmatch(token) or "__" in token:
            raise RosNameError(
                f"{what} {prefix!r}: {token!r} is not a ROS name token (letters, digits and "
                "'_', not starting with a digit, no '__')"
            )
    return "/" + "/".join(tokens)


def default_prefix(room: str) -> str:
    """The topic prefix of a room when none is configured: ``/space/<room>``."""
    return f"/space/{legal_token(room)}"


def robot_names(robot_ids: Iterable[str]) -> dict[str, str]:
    """Robot id -> its ROS name token; RosNameError naming both ids if two share a name."""
    names: dict[str, str] = {}
    owner: dict[str, str] = {}
    for robot in robot_ids:
        name = legal_token(robot)
        if name in owner and owner[name] != robot:
            raise RosNameError(
                f"robots {owner[name]!r} and {robot!r} would both be published as the ROS "
                f"name {name!r}; rename one of them"
            )
        owner[name] = robot
        names[robot] = name
    return names


def pose_topic(prefix: str, name: str) -> str:
    """``/<prefix>/<name>/pose`` (``prefix`` as from :func:`check_namespace`)."""
    return f"{prefix}/{name}/pose"


def odom_topic(prefix: str, name: str) -> str:
    """``/<prefix>/<name>/odom``."""
    return f"{prefix}/{name}/odom"


def stamp(timestamp_ns: int) -> tuple[int, int]:
    """``builtin_interfaces/Time`` (sec, nanosec) of a time in ns since the UNIX epoch."""
    sec, nanosec = divmod(int(timestamp_ns), 1_000_000_000)
    return sec, nanosec


def stamp_ns(sec: int, nanosec: int) -> int:
    """The inverse of :func:`stamp`."""
    return int(sec) * 1_000_000_000 + int(nanosec)


def covariance_6x6(
    linear_m2: np.ndarray | Sequence[Sequence[float]] | None,
    unknown: float = UNKNOWN_VARIANCE,
) -> tuple[float, ...]:
    """36 floats, row-major 6 × 6: ``linear_m2`` (3, 3) top-left (``unknown`` on the
    diagonal instead if None), ``unknown`` on the angular diagonal, zero elsewhere."""
    out = np.zeros((6, 6))
    if linear_m2 is None:
        out[:3, :3] = np.eye(3) * unknown
    else:
        out[:3, :3] = np.asarray(linear_m2, dtype=np.float64).reshape(3, 3)
    out[3:, 3:] = np.eye(3) * unknown
    return tuple(float(v) for v in out.ravel())


@dataclass(frozen=True)
class RosPose:
    """The fields of one position's ROS messages: ``geometry_msgs/PoseWithCovarianceStamped``
    (``stamp``, ``frame_id``, ``position_m``, ``pose_covariance``, orientation
    :data:`ORIENTATION_XYZW`) and ``nav_msgs/Odometry`` (the same pose, ``child_frame_id`` =
    ``frame_id``: the twist is the velocity in the room frame, ``twist_covariance``)."""

    robot: str
    name: str
    timestamp_ns: int
    frame_id: str
    position_m: tuple[float, float, float]
    pose_covariance: tuple[float, ...]
    velocity_m_s: tuple[float, float, float]
    twist_covariance: tuple[float, ...]

    @property
    def stamp(self) -> tuple[int, int]:
        return stamp(self.timestamp_ns)


def ros_pose(pos: Position, name: str, frame_id: str = DEFAULT_FRAME_ID) -> RosPose:
    """The ROS fields of ``pos`` (a bound robot's position) published as ``name``."""
    return RosPose(
        robot=pos.robot,
        name=name,
        timestamp_ns=pos.timestamp_ns,
        frame_id=frame_id,
        position_m=tuple(float(v) for v in pos.position_m),
        pose_covariance=covariance_6x6(pos.covariance_m2),
        velocity_m_s=tuple(float(v) for v in pos.velocity_m_s),
        twist_covariance=covariance_6x6(pos.velocity_covariance_m2_s2),
    )


class RobotNamer:
    """Names bound robots: the room's robots as :func:`robot_names` gives them (checked at
    start), any other bound id legalised on first sight unless its name is taken (then None:
    not published, reported once by the caller)."""

    def __init__(self, robot_ids: Iterable[str]) -> None:
        self.names = robot_names(robot_ids)
        self._taken = {name: robot for robot, name in self.names.items()}
        self.refused: set[str] = set()

    def name(self, pos: Position) -> str | None:
        """The ROS name for ``pos``; None for an unbound track or a refused id."""
        if not pos.identity_bound:
            return None
        name = self.names.get(pos.robot)
        if name is not None:
            return name
        if pos.robot in self.refused:
            return None
        candidate = legal_token(pos.robot)
        if candidate in self._taken:
            self.refused.add(pos.robot)
            return None
        self._taken[candidate] = pos.robot
        self.names[pos.robot] = candidate
        return candidate
