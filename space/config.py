"""Room configuration: one TOML file describing a room, its cameras, its robots and its network.

``load_room(path)`` reads the file (stdlib ``tomllib``) into frozen dataclasses and validates it.
Every mistake raises :class:`ConfigError` with one line naming the file, the field as a dotted
path (``cameras[2].bracket.exposures_s``) and what is wrong; a misspelt key suggests the closest
known key. Paths inside the file (calibration files, frame folders, a Zenoh config file) are
resolved relative to the file's own folder.

The room frame has its origin on the floor in one corner, x along the first dimension of
``size_m``, y along the second, z up; metres. ``dump_room`` writes a configuration back to TOML
(so a program can derive a smaller room and hand it to other processes).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import tomli_w

from space.errors import ConfigError
from space.rosmsg import RosNameError, check_namespace
from space.validate import ID_PATTERN as ID_PATTERN  # the room's ids (re-exported)
from space.validate import (
    Invalid,
    Table,
    array,
    boolean,
    identifier,
    in_range,
    integer,
    non_negative,
    number,
    one_of,
    positive,
    string,
    vector,
)

EXAMPLE_ROOM = Path(str(resources.files("space").joinpath("rooms", "example.toml")))
"""The example room (6 x 5 x 3 m, four cameras, three robots), shipped with the package; the
repository shows it as ``deploy/room.example.toml``."""

TRACK_PREFIX = "track-"
ZENOH_MODES = ("peer", "client", "router")
ROBUST_LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")
_ENDPOINT = re.compile(
    r"(?P<proto>tcp|udp|tls|quic|ws)/(?P<host>\[[0-9A-Fa-f:.]+\]|[^:/\[\]]+):(?P<port>\d+)"
)
_ENDPOINT_SUFFIX = re.compile(r"[?#].*")


# ----------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class ZenohSettings:
    """How a process joins the Zenoh network.

    ``mode``: peer | client | router. Endpoints are Zenoh locators such as
    ``tcp/127.0.0.1:7447``. Multicast scouting is off unless asked for, so a session only uses the
    configured links. ``gossip`` lets peers that meet through a router discover each other.
    ``connect_timeout_s``: how long a session keeps trying its connect endpoints before failing
    (None: Zenoh's default, which for a client is to fail at once). ``reconnect_initial_s``,
    ``reconnect_max_s``: how soon a session tries its connect endpoints again once a link is
    lost (a restarted router), the wait doubling from the first to the largest (None: Zenoh's
    1 s and 4 s, which leave a client up to 4 s without its router after the router is back).
    ``config_file``: an optional Zenoh JSON5 file loaded first; the fields here override it.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False
    connect_timeout_s: float | None = None
    config_file: Path | None = None
    reconnect_initial_s: float | None = None
    reconnect_max_s: float | None = None


ROS2_WIRES = ("dds", "rmw_zenoh")
ROS2_RELIABILITY = ("reliable", "best_effort")
ROS2_DURABILITY = ("volatile", "transient_local")
ROS2_DISCOVERY = ("loopback", "network")


@dataclass(frozen=True)
class Ros2Settings:
    """The ``[ros2]`` section: how ``space ros2`` publishes the room's robots to ROS 2.

    ``prefix``: topic namespace (None: ``/space/<room>``); ``frame_id`` of every header;
    ``odometry``: also publish ``nav_msgs/Odometry``; QoS ``reliability``, ``durability`` and
    ``depth`` (keep last); ``wire``: ``dds`` (rclpy over the installed RMW) or ``rmw_zenoh``
    (rmw_zenoh's own format on the room's Zenoh network); ``domain_id`` for rmw_zenoh's keys
    (None: ``ROS_DOMAIN_ID``, else 0); ``node_name`` (None: ``space_<room>``); ``discovery``
    (DDS): ``loopback`` keeps every DDS socket on 127.0.0.1 (nothing leaves the host),
    ``network`` is Fast DDS's own default (multicast discovery on every interface).
    """

    prefix: str | None = None
    frame_id: str = "map"
    odometry: bool = False
    reliability: str = "reliable"
    durability: str = "volatile"
    depth: int = 10
    wire: str = "dds"
    domain_id: int | None = None
    node_name: str | None = None
    discovery: str = "loopback"


@dataclass(frozen=True)
class FusionParams:
    """Parameters of the fusion node (solver, tracker, identity decoder, health reporting).

    ``gate_chi2``: Mahalanobis gate on a spot's pixel innovation (χ², 2 degrees of freedom).
    ``process_noise_m_s2``/``vertical_process_noise_m_s2``: σ of the constant-velocity filter's
    white acceleration, horizontally and vertically (m/s²).
    ``robust_loss``/``robust_loss_scale``: the loss that weights down measurements beyond
    ``robust_loss_scale`` normalised residuals (the filter's update and the births' solver).
    ``use_height_prior``/``height_prior_sigma_m``: a track bound to a robot is held near that
    robot's ``ired_height_m`` within this σ. ``identity_cycle_ns``: duration of one bit of the
    robots' identity codes; bit k of a code of length L is active during [k·T, (k+1)·T) modulo
    L·T on the room's clock.
    ``identity_bind_cycles``: bits of evidence needed before a track is bound to a robot (at
    least one period of the codes is always needed).
    ``max_timestamp_skew_s``: observations further than this from the node's clock are dropped.
    ``camera_timeout_s``: a camera silent for longer is reported missing.
    ``realtime_priority``: the node's threads run under Linux ``SCHED_FIFO`` at this priority
    (1-99), ahead of every normal process on the machine; 0: normal scheduling.
    """

    gate_chi2: float = 16.0
    track_timeout_s: float = 1.0
    confirm_updates: int = 3
    birth_gate_m: float = 0.1
    process_noise_m_s2: float = 0.2
    vertical_process_noise_m_s2: float = 0.05
    robust_loss: str = "huber"
    robust_loss_scale: float = 2.5
    use_height_prior: bool = True
    height_prior_sigma_m: float = 0.01
    identity_cycle_ns: int = 200_000_000
    identity_bind_cycles: int = 8
    max_timestamp_skew_s: float = 2.0
    camera_timeout_s: float = 2.0
    status_period_s: float = 1.0
    realtime_priority: int = 0


@dataclass(frozen=True)
class SimSource:
    """The simulator renders this camera's view. ``position_m``/``look_at_m`` are the simulated
    world's true camera pose (what the simulator uses), never the calibration's estimate."""

    kind: ClassVar[str] = "sim"
    seed: int
    position_m: tuple[float, float, float]
    look_at_m: tuple[float, float, float]
    profile: str = "room"
    renderer: str = "main"


@dataclass(frozen=True)
class FolderSource:
    """A frame folder (``frames.csv`` plus grey PNGs) replayed as captures."""

    kind: ClassVar[str] = "folder"
    path: Path
    loop: bool = False


@dataclass(frozen=True)
class OpenCVSource:
    """A ``cv2.VideoCapture`` device (V4L2 index) with manual exposure."""

    kind: ClassVar[str] = "opencv"
    device: int = 0


@dataclass(frozen=True)
class PylonSource:
    """A Basler camera through pypylon; ``emulation`` uses pylon's camera emulation."""

    kind: ClassVar[str] = "pylon"
    serial: str | None = None
    emulation: bool = False


Source = SimSource | FolderSource | OpenCVSource | PylonSource


@dataclass(frozen=True)
class BracketConfig:
    """One exposure bracket: the reference exposure t_r and the exposures t_n compared with it
    (the paper's cycle by default); ``rate_hz``: brackets per second, None: as fast as it can."""

    reference_exposure_s: float = 0.002
    exposures_s: tuple[float, ...] = (0.009, 0.010, 0.011)
    rate_hz: float | None = None


OBSERVATION_MODES = ("frame", "bracket")


@dataclass(frozen=True)
class CameraConfig:
    """A camera of the room: its frame source, calibration file, bracket and image size, and
    what its node publishes: ``observations = "frame"`` one observation per frame as it is
    read out (``space.observation/1.2``), ``"bracket"`` one per bracket (the default)."""

    id: str
    source: Source
    calibration: Path
    bracket: BracketConfig = BracketConfig()
    resolution_px: tuple[int, int] = (1280, 1024)
    observations: str = "bracket"


def _as_time(time_s: float | np.ndarray) -> np.ndarray:
    return np.asarray(time_s, dtype=np.float64)


def _stack(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([x, y], axis=-1)


@dataclass(frozen=True)
class CircleTrajectory:
    """Circle about ``centre_m`` of ``radius_m``, one lap per ``period_s``, counter-clockwise seen
    from above unless ``clockwise``; at t = 0 the robot is at angle ``phase_rad`` from +x."""

    kind: ClassVar[str] = "circle"
    centre_m: tuple[float, float]
    radius_m: float
    period_s: float
    phase_rad: float = 0.0
    clockwise: bool = False

    def xy_m(self, time_s: float | np.ndarray) -> np.ndarray:
        """Floor position at ``time_s`` (s, scalar or (N,)) -> (2,) or (N, 2) metres."""
        sign = -1.0 if self.clockwise else 1.0
        phi = self.phase_rad + sign * 2.0 * math.pi * _as_time(time_s) / self.period_s
        cx, cy = self.centre_m
        return _stack(cx + self.radius_m * np.cos(phi), cy + self.radius_m * np.sin(phi))


@dataclass(frozen=True)
class LineTrajectory:
    """Back and forth between ``start_m`` and ``end_m``, one round trip per ``period_s``, with a
    smooth (cosine) speed profile: s = (1 − cos φ)/2 along the segment, φ = phase_rad + 2πt/T."""

    kind: ClassVar[str] = "line"
    start_m: tuple[float, float]
    end_m: tuple[float, float]
    period_s: float
    phase_rad: float = 0.0

    def xy_m(self, time_s: float | np.ndarray) -> np.ndarray:
        """Floor position at ``time_s`` (s, scalar or (N,)) -> (2,) or (N, 2) metres."""
        phi = self.phase_rad + 2.0 * math.pi * _as_time(time_s) / self.period_s
        s = 0.5 * (1.0 - np.cos(phi))
        (x0, y0), (x1, y1) = self.start_m, self.end_m
        return _stack(x0 + s * (x1 - x0), y0 + s * (y1 - y0))


@dataclass(frozen=True)
class Figure8Trajectory:
    """Figure eight about ``centre_m``: x = cx + ax·sin φ, y = cy + ay·sin 2φ with
    (ax, ay) = ``half_size_m`` and φ = phase_rad + 2πt/T; it crosses its centre twice per lap."""

    kind: ClassVar[str] = "figure8"
    centre_m: tuple[float, float]
    half_size_m: tuple[float, float]
    period_s: float
    phase_rad: float = 0.0

    def xy_m(self, time_s: float | np.ndarray) -> np.ndarray:
        """Floor position at ``time_s`` (s, scalar or (N,)) -> (2,) or (N, 2) metres."""
        phi = self.phase_rad + 2.0 * math.pi * _as_time(time_s) / self.period_s
        (cx, cy), (ax, ay) = self.centre_m, self.half_size_m
        return _stack(cx + ax * np.sin(phi), cy + ay * np.sin(2.0 * phi))


@dataclass(frozen=True)
class WaypointsTrajectory:
    """Straight legs through ``points_m`` at constant ``speed_m_s``, starting at the first point;
    ``closed``: back to the first point and round again, otherwise back and forth."""

    kind: ClassVar[str] = "waypoints"
    points_m: tuple[tuple[float, float], ...]
    speed_m_s: float
    closed: bool = True

    @property
    def period_s(self) -> float:
        """Duration of one lap (closed) or one round trip (open), s."""
        return self._arc_lengths()[-1] / self.speed_m_s * (1.0 if self.closed else 2.0)

    def _polyline(self) -> np.ndarray:
        pts = np.asarray(self.points_m, dtype=np.float64)
        return np.vstack([pts, pts[:1]]) if self.closed else pts

    def _arc_lengths(self) -> np.ndarray:
        steps = np.linalg.norm(np.diff(self._polyline(), axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def xy_m(self, time_s: float | np.ndarray) -> np.ndarray:
        """Floor position at ``time_s`` (s, scalar or (N,)) -> (2,) or (N, 2) metres."""
        arc = self._arc_lengths()
        length = arc[-1]
        s = self.speed_m_s * _as_time(time_s)
        s = np.mod(s, length) if self.closed else length - np.abs(np.mod(s, 2 * length) - length)
        poly = self._polyline()
        return _stack(np.interp(s, arc, poly[:, 0]), np.interp(s, arc, poly[:, 1]))


Trajectory = CircleTrajectory | LineTrajectory | Figure8Trajectory | WaypointsTrajectory


@dataclass(frozen=True)
class RobotConfig:
    """A robot carrying one IRED: drive current, IRED height above the floor and pointing axis
    (unit, room frame), identity code, optional simulated trajectory.

    The code has one bit per identity cycle. Without ``identity_levels_ma`` it switches the
    IRED on ("1", at ``current_ma``) and off ("0"). With ``identity_levels_ma = (high, low)``
    the IRED is never dark: a "1" drives it at ``high`` mA, a "0" at ``low`` mA
    (``current_ma`` is then ``high``), and the fusion reads the bits from the brightness."""

    id: str
    current_ma: float
    ired_height_m: float
    identity_code: str
    ired_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    trajectory: Trajectory | None = None
    identity_levels_ma: tuple[float, float] | None = None

    def position_m(self, time_s: float | np.ndarray) -> np.ndarray:
        """IRED position on the simulated trajectory at ``time_s`` (s, scalar or (N,)) ->
        (3,) or (N, 3) metres in the room frame."""
        if self.trajectory is None:
            raise ConfigError(f"robot {self.id!r} has no trajectory")
        xy = self.trajectory.xy_m(time_s)
        z = np.full((*xy.shape[:-1], 1), self.ired_height_m)
        return np.concatenate([xy, z], axis=-1)

    def bit(self, timestamp_ns: int, identity_cycle_ns: int) -> bool:
        """The identity code's bit at ``timestamp_ns`` on the room's clock (True: "1")."""
        index = (timestamp_ns // identity_cycle_ns) % len(self.identity_code)
        return self.identity_code[index] == "1"

    def ired_on(self, timestamp_ns: int, identity_cycle_ns: int) -> bool:
        """Whether the IRED emits at ``timestamp_ns`` (always, with level codes)."""
        return self.identity_levels_ma is not None or self.bit(timestamp_ns, identity_cycle_ns)

    def current_at_ma(self, timestamp_ns: int, identity_cycle_ns: int) -> float:
        """The IRED's drive current (mA) at ``timestamp_ns`` by its code (0 while dark)."""
        one = self.bit(timestamp_ns, identity_cycle_ns)
        if self.identity_levels_ma is not None:
            return self.identity_levels_ma[0 if one else 1]
        return self.current_ma if one else 0.0


@dataclass(frozen=True)
class SecuritySettings:
    """``[security]``: mutual TLS for every link and access control on the router (off by
    default). ``enabled``: every node and the router use ``tls/`` endpoints only, each with its
    own key and certificate signed by the room's CA, and the router lets each identity do only
    its job (:mod:`space.acl`). ``credentials``: the folder holding ``ca.pem`` and each node's
    ``<identity>.key``/``.pem`` (:mod:`space.credentials`; default ``keys`` beside the room
    file; a node's ``--credentials DIR`` overrides it). ``clients``: names of the programs
    allowed to subscribe and query as ``client:<name>`` (never to publish).
    ``federated_rooms``: ids of the rooms whose routers may link to this one (each publishes
    its own room's keys only).
    """

    enabled: bool = False
    credentials: Path | None = None
    clients: tuple[str, ...] = ()
    federated_rooms: tuple[str, ...] = ()


@dataclass(frozen=True)
class RoomConfig:
    """A whole room configuration, as loaded from ``path``."""

    path: Path
    room: str
    size_m: tuple[float, float, float]
    zenoh: ZenohSettings
    router: ZenohSettings
    fusion: FusionParams
    cameras: tuple[CameraConfig, ...]
    robots: tuple[RobotConfig, ...]
    security: SecuritySettings = SecuritySettings()
    ros2: Ros2Settings = Ros2Settings()

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(c.id for c in self.cameras)

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots)

    def camera(self, camera_id: str) -> CameraConfig:
        """The camera called ``camera_id``; ConfigError naming the known ids otherwise."""
        for cam in self.cameras:
            if cam.id == camera_id:
                return cam
        raise ConfigError(
            f"{self.path}: no camera {camera_id!r} (known: {', '.join(self.camera_ids) or 'none'})"
        )

    def robot(self, robot_id: str) -> RobotConfig:
        """The robot called ``robot_id``; ConfigError naming the known ids otherwise."""
        for robot in self.robots:
            if robot.id == robot_id:
                return robot
        raise ConfigError(
            f"{self.path}: no robot {robot_id!r} (known: {', '.join(self.robot_ids) or 'none'})"
        )


# ----------------------------------------------------------------------------- field readers


_priority = in_range(integer, 0, 99, "must be 0 (normal scheduling) to 99")


def _endpoint(listen: bool) -> Callable[[Any], str]:
    """A Zenoh locator (``tcp/127.0.0.1:7447``); port 0 only where it listens."""

    def check(value: Any) -> str:
        text = string(value)
        core = _ENDPOINT_SUFFIX.sub("", text)
        if core.startswith("unixsock-stream/") and len(core) > len("unixsock-stream/"):
            return text
        match = _ENDPOINT.fullmatch(core)
        if match is None:
            raise Invalid(
                f"{text!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447' "
                "(protocol/host:port; protocols tcp, udp, tls, quic, ws, unixsock-stream)"
            )
        port = int(match["port"])
        if port > 65535 or (port == 0 and not listen):
            raise Invalid(f"{text!r} has port {port}, outside 1..65535")
        return text

    return check


_VEC2 = vector(2)
_VEC3 = vector(3)


class _Table(Table):
    """A table of the room file: errors are ConfigErrors."""

    error = ConfigError


# ----------------------------------------------------------------------------- sections


def _resolve(base: Path, value: Any) -> Path:
    text = string(value)
    if not text:
        raise Invalid("empty path")
    return (base / Path(text).expanduser()).resolve()


def _read_zenoh(t: _Table, base: Path, mode: str | None = None) -> ZenohSettings:
    mode = mode or t.get("mode", one_of(ZENOH_MODES), "peer")
    timeout = t.get("connect_timeout_s", non_negative(number), None)
    settings = ZenohSettings(
        mode=mode,
        listen=t.get("listen", array(_endpoint(listen=True)), ()),
        connect=t.get("connect", array(_endpoint(listen=False)), ()),
        multicast_scouting=t.get("multicast_scouting", boolean, False),
        gossip=t.get("gossip", boolean, False),
        connect_timeout_s=timeout,
        config_file=t.get("config_file", lambda v: _resolve(base, v), None),
        reconnect_initial_s=t.get("reconnect_initial_s", positive(number), None),
        reconnect_max_s=t.get("reconnect_max_s", positive(number), None),
    )
    if (settings.reconnect_initial_s or 0.0) > (settings.reconnect_max_s or math.inf):
        t.fail("reconnect_max_s", "must be at least reconnect_initial_s")
    alone = not (settings.multicast_scouting or settings.config_file)
    if mode == "client" and not settings.connect and alone:
        t.fail(
            "connect", "a client needs at least one connect endpoint (multicast scouting is off)"
        )
    if mode == "router" and not settings.listen and not settings.config_file:
        t.fail("listen", "a router needs at least one listen endpoint")
    if mode == "peer" and not (settings.listen or settings.connect) and alone:
        t.fail(
            "listen", "a peer without listen or connect endpoints (and no scouting) meets no one"
        )
    return settings


def _read_fusion(t: _Table) -> FusionParams:
    d = FusionParams()
    pos_f, pos_i = positive(number), positive(integer)
    params = FusionParams(
        gate_chi2=t.get("gate_chi2", pos_f, d.gate_chi2),
        track_timeout_s=t.get("track_timeout_s", pos_f, d.track_timeout_s),
        confirm_updates=t.get("confirm_updates", pos_i, d.confirm_updates),
        birth_gate_m=t.get("birth_gate_m", pos_f, d.birth_gate_m),
        process_noise_m_s2=t.get("process_noise_m_s2", pos_f, d.process_noise_m_s2),
        vertical_process_noise_m_s2=t.get(
            "vertical_process_noise_m_s2", pos_f, d.vertical_process_noise_m_s2
        ),
        robust_loss=t.get("robust_loss", one_of(ROBUST_LOSSES), d.robust_loss),
        robust_loss_scale=t.get("robust_loss_scale", pos_f, d.robust_loss_scale),
        use_height_prior=t.get("use_height_prior", boolean, d.use_height_prior),
        height_prior_sigma_m=t.get("height_prior_sigma_m", pos_f, d.height_prior_sigma_m),
        identity_cycle_ns=t.get("identity_cycle_ns", pos_i, d.identity_cycle_ns),
        identity_bind_cycles=t.get("identity_bind_cycles", pos_i, d.identity_bind_cycles),
        max_timestamp_skew_s=t.get("max_timestamp_skew_s", pos_f, d.max_timestamp_skew_s),
        camera_timeout_s=t.get("camera_timeout_s", pos_f, d.camera_timeout_s),
        status_period_s=t.get("status_period_s", pos_f, d.status_period_s),
        realtime_priority=t.get("realtime_priority", _priority, d.realtime_priority),
    )
    t.done()
    return params


def _ros_namespace(value: Any) -> str:
    try:
        return check_namespace(string(value), "ROS name")
    except RosNameError as exc:
        raise Invalid(str(exc)) from None


def _ros_name(value: Any) -> str:
    return _ros_namespace(value).lstrip("/")


def _read_ros2(t: _Table) -> Ros2Settings:
    d = Ros2Settings()
    settings = Ros2Settings(
        prefix=t.get("prefix", _ros_namespace, d.prefix),
        frame_id=t.get("frame_id", _ros_name, d.frame_id),
        odometry=t.get("odometry", boolean, d.odometry),
        reliability=t.get("reliability", one_of(ROS2_RELIABILITY), d.reliability),
        durability=t.get("durability", one_of(ROS2_DURABILITY), d.durability),
        depth=t.get("depth", positive(integer), d.depth),
        wire=t.get("wire", one_of(ROS2_WIRES), d.wire),
        domain_id=t.get(
            "domain_id", in_range(integer, 0, 232, "is not a ROS domain id (0..232)"), d.domain_id
        ),
        node_name=t.get("node_name", _ros_name, d.node_name),
        discovery=t.get("discovery", one_of(ROS2_DISCOVERY), d.discovery),
    )
    t.done()
    return settings


def ros2_settings(values: dict[str, Any], where: str) -> Ros2Settings:
    """``[ros2]`` keys read elsewhere (a recording's room file) validated as in a room file;
    ConfigError naming ``where`` and the key."""
    return _read_ros2(_Table(Path(where), "", values))


def ros2_overrides(base: Ros2Settings, values: dict[str, Any]) -> Ros2Settings:
    """``base`` with the ``values`` that are not None (command-line options, named by their
    ``[ros2]`` keys) over it, validated as in a room file."""
    given = {k: v for k, v in values.items() if v is not None}
    if not given:
        return base
    checked = ros2_settings(given, "command line")
    return dataclasses.replace(base, **{k: getattr(checked, k) for k in given})


def _inside(t: _Table, key: str, point: Sequence[float], size_m: Sequence[float]) -> None:
    for axis, (value, size) in enumerate(zip(point, size_m, strict=False)):
        if not -1e-9 <= value <= size + 1e-9:
            t.fail(
                key, f"{'xyz'[axis]} = {value:g} m is outside the room (0..{size:g} m on that axis)"
            )


def _read_source(t: _Table, base: Path, size_m: tuple[float, float, float]) -> Source:
    kind = t.get("kind", one_of(("sim", "folder", "opencv", "pylon")))
    source: Source
    if kind == "sim":
        source = SimSource(
            seed=t.get("seed", non_negative(integer)),
            position_m=t.get("position_m", _VEC3),
            look_at_m=t.get("look_at_m", _VEC3),
            profile=t.get("profile", string, "room"),
            renderer=t.get("renderer", one_of(("main", "alt")), "main"),
        )
        _inside(t, "position_m", source.position_m, size_m)
        if math.dist(source.position_m, source.look_at_m) < 1e-6:
            t.fail("look_at_m", "is the camera's own position")
    elif kind == "folder":
        source = FolderSource(
            path=t.get("path", lambda v: _resolve(base, v)), loop=t.get("loop", boolean, False)
        )
    elif kind == "opencv":
        source = OpenCVSource(device=t.get("device", non_negative(integer), 0))
    else:
        serial = t.get("serial", string, None)
        source = PylonSource(serial=serial or None, emulation=t.get("emulation", boolean, False))
    t.done()
    return source


def _readout_s(source: object) -> float:
    """Time each frame of ``source`` takes beyond its exposure, where the config knows it: a
    simulated camera's sensor readout (its profile's); 0 for real cameras and recordings."""
    if not isinstance(source, SimSource):
        return 0.0
    from space.sim.alt_profiles import get_alt_profile
    from space.sim.profiles import get_profile

    try:
        if source.renderer == "alt":
            return get_alt_profile(source.profile).frame_overhead_s
        return get_profile(source.profile).sensor.readout_s
    except ConfigError:  # an unknown profile is the source's error, named when it opens
        return 0.0


def _read_bracket(t: _Table, readout_s: float = 0.0) -> BracketConfig:
    """The bracket table; ``readout_s``: each frame's time beyond its exposure, which a
    ``rate_hz`` must leave room for."""
    d = BracketConfig()
    ref = t.get("reference_exposure_s", positive(number), d.reference_exposure_s)
    exposures = t.get("exposures_s", array(positive(number), min_length=1), d.exposures_s)
    rate = t.get("rate_hz", positive(number), None)
    t.done()
    for index, exposure in enumerate(exposures):
        if exposure <= ref:
            t.fail(
                f"exposures_s[{index}]",
                f"{exposure:g} s must be longer than reference_exposure_s ({ref:g} s)",
            )
    frames = 1 + len(exposures)
    bracket_s = ref + sum(exposures) + frames * readout_s
    if rate is not None and bracket_s > 1.0 / rate:
        takes = f"its exposures take {1e3 * (ref + sum(exposures)):.1f} ms"
        if readout_s > 0:
            takes = (
                f"its {frames} frames take {1e3 * bracket_s:.1f} ms (exposures "
                f"{1e3 * (ref + sum(exposures)):.1f} ms + {frames} readouts of "
                f"{1e3 * readout_s:.1f} ms)"
            )
        t.fail(
            "rate_hz",
            f"{rate:g} Hz leaves {1e3 / rate:.1f} ms per bracket but {takes}; at most "
            f"{math.floor(10 / bracket_s) / 10:g} Hz",
        )
    return BracketConfig(reference_exposure_s=ref, exposures_s=exposures, rate_hz=rate)


def _read_camera(t: _Table, base: Path, size_m: tuple[float, float, float]) -> CameraConfig:
    camera_id = t.get("id", identifier)
    source = _read_source(t.table("source"), base, size_m)
    calibration = t.get(
        "calibration", lambda v: _resolve(base, v), (base / "calibration" / f"{camera_id}.toml")
    )
    bracket = _read_bracket(t.table("bracket"), _readout_s(source))
    resolution = t.get("resolution_px", array(positive(integer), 2), (1280, 1024))
    observations = t.get("observations", one_of(OBSERVATION_MODES), "bracket")
    t.done()
    return CameraConfig(camera_id, source, Path(calibration), bracket, resolution, observations)


def _read_trajectory(t: _Table) -> Trajectory:
    kind = t.get("kind", one_of(("circle", "line", "figure8", "waypoints")))
    pos = positive(number)
    trajectory: Trajectory
    if kind == "circle":
        trajectory = CircleTrajectory(
            centre_m=t.get("centre_m", _VEC2),
            radius_m=t.get("radius_m", pos),
            period_s=t.get("period_s", pos),
            phase_rad=t.get("phase_rad", number, 0.0),
            clockwise=t.get("clockwise", boolean, False),
        )
    elif kind == "line":
        trajectory = LineTrajectory(
            start_m=t.get("start_m", _VEC2),
            end_m=t.get("end_m", _VEC2),
            period_s=t.get("period_s", pos),
            phase_rad=t.get("phase_rad", number, 0.0),
        )
    elif kind == "figure8":
        trajectory = Figure8Trajectory(
            centre_m=t.get("centre_m", _VEC2),
            half_size_m=t.get("half_size_m", array(pos, 2)),
            period_s=t.get("period_s", pos),
            phase_rad=t.get("phase_rad", number, 0.0),
        )
    else:
        points = t.get("points_m", array(_VEC2, min_length=2))
        trajectory = WaypointsTrajectory(
            points_m=points,
            speed_m_s=t.get("speed_m_s", pos),
            closed=t.get("closed", boolean, True),
        )
        if trajectory._arc_lengths()[-1] <= 0:
            t.fail("points_m", "all waypoints are the same point")
    t.done()
    return trajectory


def _read_robot(t: _Table, size_m: tuple[float, float, float]) -> RobotConfig:
    robot_id = t.get("id", identifier)
    if robot_id.startswith(TRACK_PREFIX):
        t.fail("id", f"{robot_id!r}: ids starting with {TRACK_PREFIX!r} name unbound tracks")
    levels = t.get("identity_levels_ma", array(positive(number), 2), None)
    if levels is not None and not levels[0] > levels[1]:
        t.fail(
            "identity_levels_ma",
            f"{list(levels)}: the first level (a 1 bit) must be above the second (a 0 bit)",
        )
    current = t.get("current_ma", positive(number), None if levels is None else levels[0])
    if current is None:
        t.fail("current_ma", "missing required field")
    if levels is not None and current != levels[0]:
        t.fail(
            "current_ma",
            f"{current:g} mA differs from identity_levels_ma's first level {levels[0]:g} mA",
        )
    height = t.get("ired_height_m", non_negative(number))
    if height > size_m[2]:
        t.fail("ired_height_m", f"{height:g} m is above the ceiling ({size_m[2]:g} m)")
    axis = t.get("ired_axis", _VEC3, (0.0, 0.0, 1.0))
    norm = math.hypot(*axis)
    if norm < 1e-9:
        t.fail("ired_axis", "must not be the zero vector")
    code = t.get("identity_code", string)
    if not code or set(code) - {"0", "1"}:
        t.fail("identity_code", f"{code!r} must be a string of 0s and 1s, like '11011101'")
    if "1" not in code and levels is None:
        t.fail("identity_code", f"{code!r} never switches the IRED on")
    if levels is not None and len(set(code)) < 2:
        t.fail(
            "identity_code",
            f"{code!r} never changes the IRED's level; a level code needs both 0s and 1s "
            "(one camera reads it from the changes)",
        )
    trajectory = _read_trajectory(t.table("trajectory")) if t.has("trajectory") else None
    t.done()
    robot = RobotConfig(
        id=robot_id,
        current_ma=current,
        ired_height_m=height,
        identity_code=code,
        ired_axis=tuple(a / norm for a in axis),
        trajectory=trajectory,
        identity_levels_ma=None if levels is None else (float(levels[0]), float(levels[1])),
    )
    if trajectory is not None:
        _check_on_floor(t, robot, size_m)
    return robot


def _check_on_floor(t: _Table, robot: RobotConfig, size_m: tuple[float, float, float]) -> None:
    assert robot.trajectory is not None
    times_s = np.linspace(0.0, robot.trajectory.period_s, 721)
    xy = robot.trajectory.xy_m(times_s)
    outside = (xy < -1e-9) | (xy > np.asarray(size_m[:2]) + 1e-9)
    if outside.any():
        row, axis = np.argwhere(outside)[0]
        t.fail(
            "trajectory",
            f"leaves the floor: {'xy'[axis]} = {xy[row, axis]:.3f} m at t = {times_s[row]:.2f} s "
            f"(floor 0..{size_m[0]:g} × 0..{size_m[1]:g} m)",
        )


def _unique(tables: list[_Table], ids: list[str], what: str) -> None:
    seen: dict[str, int] = {}
    for table, item_id in zip(tables, ids, strict=True):
        if item_id in seen:
            table.fail("id", f"duplicate {what} id {item_id!r} (also {what}s[{seen[item_id]}])")
        seen[item_id] = len(seen)


def _scheme(robot: RobotConfig) -> str:
    levels = robot.identity_levels_ma
    return "on/off" if levels is None else f"levels {levels[0]:g}/{levels[1]:g} mA"


def room_from_dict(data: dict[str, Any], path: Path) -> RoomConfig:
    """Validate a parsed TOML document as a room configuration read from ``path`` (used to
    name the file in errors and to resolve relative paths)."""
    path = Path(os.path.abspath(path))  # a symlinked config's relative paths start beside it
    base = path.parent
    top = _Table(path, "", data)
    room_t = top.table("room")
    room_id = room_t.get("id", identifier)
    size_m = room_t.get("size_m", array(positive(number), 3))
    room_t.done()

    zenoh_t = top.table("zenoh")
    zenoh = _read_zenoh(zenoh_t, base)
    router_t = zenoh_t.table("router")
    if not router_t.has("listen"):
        router_t.data = {**router_t.data, "listen": list(zenoh.connect or ["tcp/127.0.0.1:7447"])}
    router = _read_zenoh(router_t, base, mode="router")
    router_t.done()
    zenoh_t.done()

    fusion = _read_fusion(top.table("fusion"))
    ros2 = _read_ros2(top.table("ros2"))

    camera_tables = top.tables("cameras")
    if not camera_tables:
        top.fail("cameras", "at least one [[cameras]] table is needed")
    cameras = [_read_camera(t, base, size_m) for t in camera_tables]
    _unique(camera_tables, [c.id for c in cameras], "camera")
    seeds: dict[int, str] = {}
    for table, cam in zip(camera_tables, cameras, strict=True):
        if isinstance(cam.source, SimSource):
            if cam.source.seed in seeds:
                table.fail(
                    "source.seed",
                    f"seed {cam.source.seed} is already used by camera {seeds[cam.source.seed]!r}",
                )
            seeds[cam.source.seed] = cam.id

    robot_tables = top.tables("robots")
    robots = [_read_robot(t, size_m) for t in robot_tables]
    _unique(robot_tables, [r.id for r in robots], "robot")
    for index, (table, robot) in enumerate(zip(robot_tables, robots, strict=True)):
        code, first = robot.identity_code, robots[0]
        if len(code) != len(first.identity_code):
            table.fail(
                "identity_code",
                f"{code!r} has {len(code)} bits but robot {first.id!r} has "
                f"{len(first.identity_code)}; all codes must be the same length",
            )
        if robot.identity_levels_ma != first.identity_levels_ma:
            table.fail(
                "identity_levels_ma",
                f"robot {robot.id!r} codes with {_scheme(robot)} but robot {first.id!r} with "
                f"{_scheme(first)}; a room's robots share one identity scheme",
            )
        for other in robots[:index]:
            if other.identity_code == code:
                table.fail(
                    "identity_code",
                    f"robots {other.id!r} and {robot.id!r} both have the code {code!r}",
                )
    security = _read_security(top.table("security"), base)
    if security.enabled:
        _check_tls_only(zenoh_t, router_t, zenoh, router)
    top.done()
    return RoomConfig(
        path=path,
        room=room_id,
        size_m=size_m,
        zenoh=zenoh,
        router=router,
        fusion=fusion,
        cameras=tuple(cameras),
        robots=tuple(robots),
        security=security,
        ros2=ros2,
    )


def _read_security(t: Table, base: Path) -> SecuritySettings:
    settings = SecuritySettings(
        enabled=t.get("enabled", boolean, False),
        credentials=t.get("credentials", lambda v: _resolve(base, v), None),
        clients=t.get("clients", array(identifier), ()),
        federated_rooms=t.get("federated_rooms", array(identifier), ()),
    )
    t.done()
    for index, name in enumerate(settings.clients):
        if name in settings.clients[:index]:
            t.fail(f"clients[{index}]", f"duplicate client {name!r}")
    return settings


def _check_tls_only(zenoh_t: Table, router_t: Table, *settings: ZenohSettings) -> None:
    """With security on, every endpoint is ``tls/``: the router listens on TLS only."""
    for table, each in zip((zenoh_t, router_t), settings, strict=True):
        for field in ("listen", "connect"):
            for index, endpoint in enumerate(getattr(each, field)):
                if not endpoint.startswith("tls/"):
                    table.fail(
                        f"{field}[{index}]",
                        f"{endpoint!r} is not a tls/ endpoint (security.enabled is true)",
                    )


def load_room(path: str | os.PathLike[str]) -> RoomConfig:
    """Read and validate the room configuration at ``path`` (TOML)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return room_from_dict(data, path)


# ----------------------------------------------------------------------------- writing


def _rel(path: Path, base: Path) -> str:
    """``path`` relative to ``base`` when it lies inside it, absolute otherwise."""
    return str(path.relative_to(base)) if path.is_relative_to(base) else str(path)


def _plain(obj: Any, base: Path) -> Any:
    """Dataclass values as TOML-ready values: tuples to lists, paths relative to ``base``."""
    if isinstance(obj, Path):
        return _rel(obj, base)
    if isinstance(obj, tuple):
        return [_plain(v, base) for v in obj]
    if hasattr(obj, "__dataclass_fields__"):
        out: dict[str, Any] = {}
        if hasattr(type(obj), "kind"):
            out["kind"] = type(obj).kind
        for name in obj.__dataclass_fields__:
            value = getattr(obj, name)
            if value is not None:
                out[name] = _plain(value, base)
        return out
    return obj


def room_to_dict(room: RoomConfig, path: Path) -> dict[str, Any]:
    """The TOML document (as a dict) that ``load_room`` would read back as ``room`` if written
    at ``path`` (relative paths are made relative to ``path``'s folder)."""
    base = Path(os.path.abspath(path)).parent
    zenoh = _plain(room.zenoh, base)
    router = _plain(room.router, base)
    router.pop("mode")
    zenoh["router"] = router
    return {
        "room": {"id": room.room, "size_m": list(room.size_m)},
        "zenoh": zenoh,
        "fusion": _plain(room.fusion, base),
        "cameras": [_plain(c, base) for c in room.cameras],
        "robots": [_plain(r, base) for r in room.robots],
        **(
            {"security": _plain(room.security, base)} if room.security != SecuritySettings() else {}
        ),
        **({"ros2": _plain(room.ros2, base)} if room.ros2 != Ros2Settings() else {}),
    }


def dump_room(room: RoomConfig, path: str | os.PathLike[str]) -> Path:
    """Write ``room`` as TOML at ``path``; returns the path written."""
    path = Path(path)
    path.write_text(tomli_w.dumps(room_to_dict(room, path)), encoding="utf-8")
    return path
