"""Rerun visualisation of a room: the one module that imports rerun.

What a recording holds (entity paths; ids escaped as Rerun path parts):

- ``world``: the room frame, metres, Z up (static): ``world/room`` box edges, ``world/floor``
  1 m grid, ``world/axes`` x/y/z arrows at the origin, ``world/camera_ids`` labels at the camera
  centres saying where each pose came from;
- ``world/cameras/<id>``: each camera's pose (``Transform3D``, camera -> room) and ``Pinhole``
  (OpenCV camera frame, x right, y down, z forward); beneath it, in the camera's pixels,
  ``image`` (the image's outline, static), ``spots`` (a square round each spot the camera
  saw, red if saturated; its radiometric distance is the label shown on hover), ``robots``
  (the robots' latest fused positions projected into the image, labelled) and ``preview``;
- ``world/robots/<name>``: ``position`` (labelled point), ``trail`` (recent positions),
  ``covariance`` (3σ ellipsoid), ``rays`` (from the cameras used to the fused point); cleared
  when the robot has not been updated for a while;
- ``world/truth/<robot>``: simulated ground truth, a magenta wire sphere round the true position,
  with its own trail;
- ``plots/cameras``, ``plots/residual_px``, ``plots/latency_ms``, ``plots/error_mm``: one series
  per robot; ``logs``: camera and fusion status changes;
- ``raw/<key>``: every JSON message as received (``key``, ``payload``, ``received_ns``), so a
  recording can be replayed (:func:`read_raw`); ``config``: the room configuration and the
  cameras' calibration files as text (static, :func:`read_config`).

Timelines: ``capture_time`` (the message's ``timestamp_ns``; a timestamp on an epoch clock, a
duration on a simulated clock that starts near zero) and ``sequence`` (order of arrival at the
recorder).

Files (:class:`RrdAppender`): a recording's file is valid whenever its writer dies, SIGKILL
included, and holds everything up to the last flush. It starts with a complete RRD stream, with
its footer: the blueprint and the static scene as logged before the first flush. The rest of
the recording continues it as a second stream of the same recording without a footer; each
flush appends the complete messages logged since the last one with one write and an fsync.
Memory stays flat (an RRD footer indexes every chunk, so a writer that kept one up to date would
grow with the recording). ``rerun rrd verify`` accepts such a file, readers take in both streams
(the viewer and ``rerun.chunk.RrdReader``, which reads a file without a footer at its end by a
scan), and a clean stop rewrites it as one stream with a footer indexing every chunk
(:func:`finalise_rrd`).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import struct
import subprocess
import tempfile
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple
from urllib.parse import quote

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import tomli_w
from rerun.chunk import RrdReader

from space.calibfile import read_calibration
from space.config import RoomConfig, SimSource, room_to_dict
from space.errors import CalibrationError, SpaceError
from space.geometry import CameraModel, Intrinsics, Pose
from space.messages import (
    KEY_MESSAGE_TYPES,
    CameraStatus,
    FusionStatus,
    MessageError,
    Observation,
    Position,
    Truth,
    decode,
    parse_key,
)
from space.runtime import sparse

log = logging.getLogger(__name__)

APPLICATION_ID = "space"
CAPTURE_TIMELINE = "capture_time"
SEQUENCE_TIMELINE = "sequence"
RAW_ROOT = "raw"
CONFIG_ROOT = "config"
CONFIG_ROOM_FILE = "room.toml"
POSE_FROM_CALIBRATION = "calibrated"
POSE_FROM_SIM = "simulator's true pose"

_EPOCH_CLOCK_NS = 10**18  # timestamps after 2001-09-09 are on an epoch clock
_MAX_LATENCY_NS = 60 * 10**9  # beyond this the recorder's and the cameras' clocks differ
_TRAIL_PERIOD_NS = 200_000_000  # trails are redrawn at most 5 times per (capture) second
_TRUTH_GAP_NS = 200_000_000  # truth is interpolated between samples at most this far apart
_PALETTE = (
    (230, 159, 0),
    (86, 180, 233),
    (0, 158, 115),
    (240, 228, 66),
    (204, 121, 167),
    (213, 94, 0),
    (0, 114, 178),
)
_TRACK_COLOUR = (150, 150, 150)
_TRUTH_COLOUR = (220, 0, 220)  # magenta: on light and dark backgrounds, unlike the robots
_CAMERA_COLOUR = (120, 170, 255)
_SPOT_COLOUR = (255, 190, 0)
_SPOT_HALF_SIZE_PX = 28.0  # spots are 2-3 px: a square round each shows where it is
_IMAGE_FRAME_COLOUR = (140, 140, 140)
_SATURATED_COLOUR = (255, 60, 60)


class VizError(SpaceError):
    """A recording cannot be opened, served, written or read."""


def _part(name: str) -> str:
    return rr.escape_entity_path_part(name)


def raw_entity(key: str) -> str:
    """Entity path of the raw messages received on ``key``."""
    return "/".join([RAW_ROOT, *(_part(p) for p in key.split("/"))])


# ----------------------------------------------------------------------------- the scene


@dataclass(frozen=True)
class SceneCamera:
    """A camera as drawn: its model and where its pose and intrinsics came from
    (``POSE_FROM_CALIBRATION`` or ``POSE_FROM_SIM``)."""

    model: CameraModel
    pose_source: str


@dataclass(frozen=True)
class Scene:
    """What is static in a room's recording: its id, size (m), cameras and configured robots
    (their order fixes their colours)."""

    room: str
    size_m: tuple[float, float, float]
    cameras: tuple[SceneCamera, ...]
    robots: tuple[str, ...]


def _sim_camera(camera_id: str, source: SimSource) -> CameraModel:
    from space.sim import optics
    from space.sim.profiles import get_profile

    profile = get_profile(source.profile)
    K = optics.camera_matrix(profile.lens, profile.sensor)
    intrinsics = Intrinsics(
        fx=K[0, 0],
        fy=K[1, 1],
        cx=K[0, 2],
        cy=K[1, 2],
        distortion=np.asarray(profile.lens.distortion, dtype=np.float64),
        width=profile.sensor.width_px,
        height=profile.sensor.height_px,
    )
    return CameraModel(camera_id, intrinsics, Pose.look_at(source.position_m, source.look_at_m))


def scene_from_room(room: RoomConfig) -> Scene:
    """Cameras from their calibration files (intrinsics and extrinsics) where these exist;
    otherwise, for simulated cameras, the simulated world's true pose and lens (labelled so:
    the viewer may show it, the estimator never uses it). Other cameras without a calibrated
    pose are left out of the 3D view, with a warning."""
    cameras = []
    for cam in room.cameras:
        try:
            calib = read_calibration(cam.calibration)
            model = calib.camera_model(cam.calibration, cam.id)
            cameras.append(SceneCamera(model, POSE_FROM_CALIBRATION))
            continue
        except CalibrationError as exc:
            reason = str(exc)
        if isinstance(cam.source, SimSource):
            cameras.append(SceneCamera(_sim_camera(cam.id, cam.source), POSE_FROM_SIM))
        else:
            log.warning("camera %s is not drawn: %s", cam.id, reason)
    return Scene(room.room, room.size_m, tuple(cameras), room.robot_ids)


# ----------------------------------------------------------------------------- blueprint


def blueprint(scene: Scene) -> rrb.Blueprint:
    """The default layout: the room in 3D with the status log below it, the camera views in
    a grid, and the four plots."""
    x, y, z = scene.size_m
    eye = rrb.archetypes.EyeControls3D(
        position=(x * 0.5, -0.8 * y, 2.1 * z),
        look_target=(x * 0.5, y * 0.5, 0.0),
        eye_up=(0.0, 0.0, 1.0),
    )
    room_view = rrb.Spatial3DView(
        origin="world", name=f"room {scene.room} (m, Z up)", eye_controls=eye
    )
    camera_views = [
        rrb.Spatial2DView(
            origin=f"world/cameras/{_part(c.model.id)}",
            name=f"{c.model.id} ({c.pose_source})",
            visual_bounds=rrb.VisualBounds2D(
                x_range=(0.0, float(c.model.intrinsics.width)),
                y_range=(0.0, float(c.model.intrinsics.height)),
            ),
        )
        for c in scene.cameras
    ]
    legend = rrb.PlotLegend(corner="LeftTop")
    cameras_axis = rrb.ScalarAxis(range=(0.0, len(scene.cameras) + 0.5))
    plots = [
        rrb.TimeSeriesView(
            origin="plots/cameras",
            name="cameras per robot",
            axis_y=cameras_axis,
            plot_legend=legend,
        ),
        rrb.TimeSeriesView(
            origin="plots/residual_px", name="reprojection residual (px)", plot_legend=legend
        ),
        rrb.TimeSeriesView(
            origin="plots/latency_ms", name="latency capture → position (ms)", plot_legend=legend
        ),
        rrb.TimeSeriesView(
            origin="plots/error_mm", name="error against truth (mm)", plot_legend=legend
        ),
    ]
    left = rrb.Vertical(
        room_view, rrb.TextLogView(origin="logs", name="status"), row_shares=[5.0, 1.0]
    )
    right = rrb.Vertical(
        rrb.Grid(*camera_views, grid_columns=2) if camera_views else rrb.TextLogView(),
        rrb.Grid(*plots, grid_columns=2),
        row_shares=[1.0, 1.0],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3.0, 2.0]),
        rrb.TimePanel(timeline=CAPTURE_TIMELINE),
        collapse_panels=True,
    )


# ----------------------------------------------------------------------------- sinks


@dataclass(frozen=True)
class Sinks:
    """Where a recording goes: an ``rrd`` file, a running viewer's gRPC ``connect`` URL
    (``rerun+http://HOST:PORT/proxy``), and/or ``serve``: a web viewer and gRPC server on
    ``bind`` (127.0.0.1: this machine only) at ``web_port`` and ``grpc_port``.
    ``flush_s``: how often logged data is written out."""

    rrd: Path | None = None
    connect: str | None = None
    serve: bool = False
    bind: str = "127.0.0.1"
    grpc_port: int = 9876
    web_port: int = 9090
    server_memory_limit: str = "1GiB"
    flush_s: float = 1.0

    def __post_init__(self) -> None:
        if self.rrd is None and self.connect is None and not self.serve:
            raise VizError("recording: give a file (--rrd), a viewer (--connect) or --serve")
        if not (math.isfinite(self.flush_s) and self.flush_s > 0):
            raise VizError(f"recording: flush period must be > 0 s, got {self.flush_s}")


def rerun_cli() -> list[str]:
    """The Rerun command-line program shipped with the SDK (``RERUN_CLI_PATH`` overrides)."""
    import rerun_cli as package

    path = os.environ.get("RERUN_CLI_PATH") or str(Path(package.__file__).parent / "rerun")
    if not Path(path).is_file():
        raise VizError(f"the rerun command-line program is missing at {path}")
    return [path]


def _quiet_env() -> dict[str, str]:
    return {**os.environ, "RERUN_TELEMETRY_ENABLED": "false"}


def _wait_for_port(host: str, port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    probe = "127.0.0.1" if host in ("0.0.0.0", "") else "::1" if host == "::" else host
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise VizError(f"the viewer server exited (code {proc.returncode}) on {host}:{port}")
        try:
            with socket.create_connection((probe, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise VizError(f"the viewer server did not listen on {host}:{port} within {timeout_s} s")


class Recording:
    """A Rerun recording stream with its sinks; ``close()`` flushes, stops a served viewer
    and finalises the file."""

    def __init__(self, scene: Scene, sinks: Sinks, recording_id: str | None = None) -> None:
        self.sinks = sinks
        self.server: subprocess.Popen | None = None
        self.web_url: str | None = None
        self.grpc_url: str | None = None
        self.stream = rr.RecordingStream(
            APPLICATION_ID,
            recording_id=recording_id,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=sinks.flush_s),
        )
        self.stream.set_log_time_enabled(False)
        self.stream.set_log_tick_enabled(False)
        targets: list[Any] = []
        self.file: RrdAppender | None = None
        self._file_stream: rr.BinaryStream | None = None
        self._sink_failures = 0
        if sinks.rrd is not None:
            self.file = RrdAppender(sinks.rrd)
            self._file_stream = rr.binary_stream(self.stream)
            targets.append(self._file_stream)
        if sinks.connect is not None:
            targets.append(rr.GrpcSink(sinks.connect))
        if sinks.serve:
            self._serve()
            targets.append(rr.GrpcSink(self.grpc_url))
        try:
            self.stream.set_sinks(*targets)
            # Active, not only default: a viewer that shows the recording before its blueprint
            # arrives makes up a layout of its own, which a default blueprint would not replace.
            rr.send_blueprint(blueprint(scene), make_active=True, recording=self.stream)
        except (ValueError, RuntimeError) as exc:
            self._stop_server()
            raise VizError(f"recording: {exc}") from None

    def _serve(self) -> None:
        s = self.sinks
        cmd = [
            *rerun_cli(),
            "--serve-web",
            "--bind",
            s.bind,
            "--port",
            str(s.grpc_port),
            "--web-viewer-port",
            str(s.web_port),
            "--server-memory-limit",
            s.server_memory_limit,
        ]
        self.server = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=_quiet_env(),
        )
        try:
            _wait_for_port(s.bind, s.grpc_port, self.server, 20.0)
            _wait_for_port(s.bind, s.web_port, self.server, 20.0)
        except VizError:
            self._stop_server()
            raise
        host = "127.0.0.1" if s.bind in ("0.0.0.0", "::", "") else s.bind
        self.grpc_url = f"rerun+http://{host}:{s.grpc_port}/proxy"
        self.web_url = f"http://{host}:{s.web_port}/?url={quote(self.grpc_url, safe='')}"

    def flush(self) -> None:
        """Send what was logged to every sink; the file gets it with one write and an fsync
        (the first flush creates the file)."""
        try:
            self.stream.flush(timeout_sec=max(self.sinks.flush_s, 1.0))
        except RuntimeError as exc:  # a viewer that went away must not stop the file
            self._sink_failures += 1
            if sparse(self._sink_failures):
                log.warning("recording: a viewer sink failed to flush: %s", exc)
        if self.file is not None and self._file_stream is not None:
            data = self._file_stream.read(flush=False)
            if data:
                self.file.write(data)

    def _stop_server(self) -> None:
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.server.kill()
                self.server.wait()

    def close(self, *, finalise: bool = True) -> None:
        """Flush and close every sink; ``finalise``: rewrite the file as one stream with an RRD
        footer indexing every chunk."""
        try:
            self.flush()
        finally:
            self.stream.disconnect()
            self._stop_server()
            if self.file is not None:
                self.file.close()
        if finalise and self.sinks.rrd is not None and Path(self.sinks.rrd).exists():
            finalise_rrd(self.sinks.rrd)


_RRD_MAGIC = b"RRF2"
_STREAM_HEADER_BYTES = 12
_MESSAGE_HEADER = struct.Struct("<QQ")  # kind, payload length
_END_MESSAGE = 0  # then the stream footer
_CONTINUED_MESSAGES = (1, 2, 3)  # store info, chunk, blueprint activation


def stream_messages(data: bytes) -> list[memoryview]:
    """The messages of one complete RRD stream (header, messages, end message and footer),
    each with its message header, without the stream's header, end and footer: what continues
    a stream already open in a file. VizError if ``data`` is not such a stream."""
    view = memoryview(data)
    if bytes(view[:4]) != _RRD_MAGIC:
        raise VizError("recording: the SDK's output is not an RRD stream")
    out = []
    pos = _STREAM_HEADER_BYTES
    while pos + _MESSAGE_HEADER.size <= len(view):
        kind, size = _MESSAGE_HEADER.unpack_from(view, pos)
        if kind == _END_MESSAGE:
            return out
        end = pos + _MESSAGE_HEADER.size + size
        if kind not in _CONTINUED_MESSAGES or end > len(view):
            raise VizError(f"recording: unexpected RRD message (kind {kind}, {size} bytes)")
        out.append(view[pos:end])
        pos = end
    raise VizError("recording: an RRD stream from the SDK has no end message")


class RrdAppender:
    """An .rrd file that is valid whenever its writer dies (see the module notes).

    ``write(stream)`` takes one complete RRD stream as the SDK encodes it (a
    :class:`rerun.BinaryStream` read). The first becomes the file's head, kept whole with its
    footer and put in place atomically (written beside it, then renamed); the stream header that
    follows it opens the continuation. Each later one adds only its messages, with one write and
    an fsync, so the file always ends with whole messages, or with part of the last one if the
    writer was killed inside a write, which readers and ``rerun rrd verify`` take as the end.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.bytes_written = 0
        self._fd: int | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise VizError(f"{self.path}: cannot create its folder: {exc.strerror}") from None

    def write(self, stream: bytes) -> None:
        if self._fd is None:
            self._start(stream)
            return
        data = b"".join(stream_messages(stream))
        if data:
            self._write_all(self._fd, data)
            os.fsync(self._fd)

    def _start(self, head: bytes) -> None:
        stream_messages(head)  # a whole stream, or refuse it
        tmp = self.path.with_name(f".{self.path.name}.part")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                self._write_all(fd, head + head[:_STREAM_HEADER_BYTES])
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        except OSError as exc:
            raise VizError(f"{self.path}: cannot write the recording: {exc.strerror}") from None

    def _write_all(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                done = os.write(fd, view)
            except OSError as exc:
                raise VizError(f"{self.path}: cannot write the recording: {exc.strerror}") from None
            view = view[done:]
            self.bytes_written += done

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def finalise_rrd(path: str | os.PathLike[str]) -> None:
    """Rewrite an .rrd file with compacted chunks and an RRD footer (what ``rerun rrd
    verify`` checks); also repairs a file whose writer was killed (its last partial message
    is dropped)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(suffix=".rrd", dir=path.parent, prefix=f".{path.stem}-")
    os.close(fd)
    cmd = [*rerun_cli(), "rrd", "optimize", str(path), "-o", tmp]
    done = subprocess.run(cmd, capture_output=True, text=True, env=_quiet_env())
    if done.returncode != 0:
        os.unlink(tmp)
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise VizError(f"{path}: cannot be finalised: {last}")
    os.chmod(tmp, path.stat().st_mode & 0o777)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- drawing


def _colour(scene: Scene, name: str) -> tuple[int, int, int]:
    if name in scene.robots:
        return _PALETTE[scene.robots.index(name) % len(_PALETTE)]
    return _TRACK_COLOUR


def _png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", data[16:24])


def _covariance_ellipsoid(cov: np.ndarray, sigmas: float) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (3,) m and rotation quaternion (4,) xyzw of the ``sigmas``-σ ellipsoid."""
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] = -vectors[:, 0]
    return sigmas * np.sqrt(np.clip(values, 0.0, None)), _quaternion_xyzw(vectors)


def _quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix (3, 3) (Shepperd's method)."""
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    candidates = (trace, R[0, 0], R[1, 1], R[2, 2])
    k = int(np.argmax(candidates))
    if k == 0:
        w = math.sqrt(1.0 + trace) / 2
        q = (
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
            w,
        )
    else:
        i, j, m = (k - 1, k % 3, (k + 1) % 3)
        qi = math.sqrt(max(1.0 + 2 * R[i, i] - trace, 0.0)) / 2
        xyz = [0.0, 0.0, 0.0]
        xyz[i] = qi
        xyz[j] = (R[j, i] + R[i, j]) / (4 * qi)
        xyz[m] = (R[m, i] + R[i, m]) / (4 * qi)
        q = (*xyz, (R[m, j] - R[j, m]) / (4 * qi))
    return np.array(q)


def _room_edges(size_m: tuple[float, float, float]) -> list[np.ndarray]:
    x, y, z = size_m
    floor = np.array([[0, 0, 0], [x, 0, 0], [x, y, 0], [0, y, 0], [0, 0, 0]], dtype=np.float64)
    up = np.array([0.0, 0.0, z])
    ceiling = floor + up
    posts = [np.array([c, c + up]) for c in floor[:4]]
    return [floor, ceiling, *posts]


def _floor_grid(size_m: tuple[float, float, float], step_m: float = 1.0) -> list[np.ndarray]:
    x, y, _ = size_m
    lines = [np.array([[i, 0, 0], [i, y, 0]]) for i in np.arange(step_m, x, step_m)]
    lines += [np.array([[0, j, 0], [x, j, 0]]) for j in np.arange(step_m, y, step_m)]
    return lines


class _History:
    """Timestamped 3D positions of one robot: a thinned trail and interpolation."""

    def __init__(self, keep_s: float, spacing_s: float, maxlen: int = 4096) -> None:
        self.keep_ns = round(keep_s * 1e9)
        self.spacing_ns = round(spacing_s * 1e9)
        self.items: deque[tuple[int, np.ndarray]] = deque(maxlen=maxlen)
        self.logged_ns = -(2**62)

    def add(self, t_ns: int, position_m: np.ndarray) -> None:
        """Add a sample; older than the newest is ignored. The newest sample is always kept;
        the ones before it are at least ``spacing_s`` apart."""
        items = self.items
        if items and t_ns < items[-1][0]:
            return
        if len(items) >= 2 and items[-1][0] - items[-2][0] < self.spacing_ns:
            items[-1] = (t_ns, position_m)
        else:
            items.append((t_ns, position_m))
        while self.items and self.items[0][0] < t_ns - self.keep_ns:
            self.items.popleft()

    def points(self) -> np.ndarray:
        return np.array([p for _, p in self.items])

    def at(self, t_ns: int, max_gap_ns: int) -> np.ndarray | None:
        """Linear interpolation at ``t_ns`` between samples at most ``max_gap_ns`` apart."""
        before = after = None
        for item in self.items:
            if item[0] <= t_ns:
                before = item
            elif after is None:
                after = item
                break
        if before is not None and before[0] == t_ns:
            return before[1]
        if before is None or after is None or after[0] - before[0] > max_gap_ns:
            return None
        w = (t_ns - before[0]) / (after[0] - before[0])
        return (1.0 - w) * before[1] + w * after[1]


@dataclass
class _Robot:
    name: str
    colour: tuple[int, int, int]
    history: _History
    last_ns: int = 0
    cleared: bool = False
    position_m: np.ndarray | None = None


class _Rows:
    """One entity's temporal rows of one archetype, waiting to be sent as columns."""

    def __init__(self, archetype: Any) -> None:
        self.archetype = archetype
        self.sequence: list[int] = []
        self.capture_ns: list[int] = []
        self.lengths: list[int] = []
        self.values: dict[str, list[Any]] = {}


class _Columns:
    """Rows sent in batches with ``send_columns`` (a log call per row costs ~20 times more).

    Each row has its arrival sequence, a capture time or none, and ``length`` instances of
    each component given. The capture timeline is a timestamp on an epoch clock and a duration
    on a simulated clock starting near zero, decided by the first capture time seen.
    """

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.buffers: dict[tuple[str, bool], _Rows] = {}
        self.rows = 0
        self.duration_clock: bool | None = None

    def capture_kind(self, t_ns: int) -> str:
        if self.duration_clock is None:
            self.duration_clock = t_ns < _EPOCH_CLOCK_NS
        return "duration" if self.duration_clock else "timestamp"

    def add(
        self,
        entity: str,
        archetype: Any,
        sequence: int,
        capture_ns: int | None,
        length: int = 1,
        **values: Sequence[Any],
    ) -> None:
        timed = capture_ns is not None
        rows = self.buffers.get((entity, timed))
        if rows is None:
            rows = self.buffers[entity, timed] = _Rows(archetype)
        rows.sequence.append(sequence)
        if timed:
            self.capture_kind(capture_ns)
            rows.capture_ns.append(capture_ns)
        rows.lengths.append(length)
        for name, items in values.items():
            rows.values.setdefault(name, []).extend(items)
        self.rows += 1

    def send(self) -> None:
        for (entity, timed), rows in self.buffers.items():
            indexes = [rr.TimeColumn(SEQUENCE_TIMELINE, sequence=rows.sequence)]
            if timed:
                unit = "timedelta64[ns]" if self.duration_clock else "datetime64[ns]"
                kind = "duration" if self.duration_clock else "timestamp"
                stamps = np.array(rows.capture_ns, dtype=np.int64).astype(unit)
                indexes.append(rr.TimeColumn(CAPTURE_TIMELINE, **{kind: stamps}))
            columns = rows.archetype.columns(**rows.values)
            if any(n != 1 for n in rows.lengths):
                columns = columns.partition(rows.lengths)
            self.rec.send_columns(entity, indexes=indexes, columns=columns)
        self.buffers.clear()
        self.rows = 0


class RoomLogger:
    """Draws a room's messages into a Rerun recording stream and keeps them raw.

    ``handle(key, payload, received_ns)`` takes any message heard in the room (JSON messages,
    PNG previews, truth) and returns its kind; a message it cannot read is kept raw, noted in
    the status log and counted in ``bad``. Rows are sent in batches: when ``batch_s`` (wall
    time) has passed since the last batch, when ``batch_rows`` are waiting, and on
    :meth:`flush` (call it before closing the recording). Not thread-safe: call it from one
    thread. ``trail_s``: length of the
    trails; ``stale_s``: a robot not updated for this long (capture time) is cleared.
    """

    def __init__(
        self,
        stream: rr.RecordingStream,
        scene: Scene,
        *,
        trail_s: float = 10.0,
        stale_s: float = 2.0,
        batch_s: float = 0.1,
        batch_rows: int = 4000,
    ) -> None:
        self.rec = stream
        self.scene = scene
        self.trail_s = trail_s
        self.stale_ns = round(stale_s * 1e9)
        self.batch_s = batch_s
        self.batch_rows = batch_rows
        self.cameras = {c.model.id: c for c in scene.cameras}
        self.robots: dict[str, _Robot] = {}
        self.truth: dict[str, _History] = {}
        self.recent: dict[str, deque[tuple[int, np.ndarray]]] = {}
        self.camera_time_ns: dict[str, int] = {}
        self.camera_state: dict[str, tuple[str, int]] = {}
        self.missing: tuple[str, ...] = ()
        self.styled: set[str] = set()
        self.counts: dict[str, int] = {}
        self.bad = 0
        self.sequence = 0
        self.latest_ns = 0
        self.columns = _Columns(stream)
        self._sent_at = time.monotonic()

    # --- time and batching

    def _set_time(self, t_ns: int | None) -> None:
        """Time of a direct (not batched) log call."""
        self.rec.set_time(SEQUENCE_TIMELINE, sequence=self.sequence)
        if t_ns is None:
            self.rec.disable_timeline(CAPTURE_TIMELINE)
        elif self.columns.capture_kind(t_ns) == "duration":
            self.rec.set_time(CAPTURE_TIMELINE, duration=np.timedelta64(t_ns, "ns"))
        else:
            self.rec.set_time(CAPTURE_TIMELINE, timestamp=np.datetime64(t_ns, "ns"))

    def _add(
        self, entity: str, archetype: Any, t_ns: int | None, length: int = 1, **values: Any
    ) -> None:
        self.columns.add(entity, archetype, self.sequence, t_ns, length, **values)

    def _style(self, entity: str, style: Callable[[], Any]) -> None:
        """Components that never change for ``entity`` (colours, radii, labels): ``style()``
        is logged static the first time."""
        if entity not in self.styled:
            self.styled.add(entity)
            self.rec.log(entity, style(), static=True)

    def flush(self) -> None:
        """Send every batched row to the recording stream."""
        self.columns.send()
        self._sent_at = time.monotonic()

    # --- static scene

    def log_scene(self) -> None:
        """The room, the floor grid, the axes and the cameras (static)."""
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(
            "world/room",
            rr.LineStrips3D(_room_edges(self.scene.size_m), colors=(170, 170, 170), radii=0.01),
            static=True,
        )
        rec.log(
            "world/floor",
            rr.LineStrips3D(_floor_grid(self.scene.size_m), colors=(90, 90, 90), radii=0.004),
            static=True,
        )
        rec.log(
            "world/axes",
            rr.Arrows3D(
                vectors=np.eye(3) * 0.5,
                colors=[(230, 60, 60), (60, 200, 60), (70, 110, 255)],
                labels=["x", "y", "z"],
                radii=0.015,
            ),
            static=True,
        )
        labels, centres = [], []
        for cam in self.scene.cameras:
            m = cam.model
            k = m.intrinsics
            K = k.K.copy()
            K[0, 2] += 0.5  # OpenCV puts pixel centres on integers, Rerun on half-integers
            K[1, 2] += 0.5
            path = f"world/cameras/{_part(m.id)}"
            rec.log(
                path,
                rr.Transform3D(translation=m.pose.t_world_from_cam, mat3x3=m.pose.R_world_from_cam),
                rr.Pinhole(
                    image_from_camera=K,
                    resolution=(k.width, k.height),
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.5,
                    color=_CAMERA_COLOUR,
                ),
                static=True,
            )
            rec.log(
                f"{path}/image",
                rr.Boxes2D(
                    mins=[(0.0, 0.0)],
                    sizes=[(float(k.width), float(k.height))],
                    colors=_IMAGE_FRAME_COLOUR,
                    radii=rr.Radius.ui_points(1.0),
                    draw_order=0.0,
                ),
                static=True,
            )
            labels.append(f"{m.id} ({cam.pose_source})")
            centres.append(m.centre_m)
        if centres:
            rec.log(
                "world/camera_ids",
                rr.Points3D(centres, labels=labels, colors=_CAMERA_COLOUR, radii=0.04),
                static=True,
            )

    def log_config(self, room: RoomConfig) -> None:
        """The room configuration and the cameras' calibration files as text (static, under
        ``config``), so a recording can be replayed without them (:func:`read_config`)."""
        document = room_to_dict(room, room.path)
        files = {}
        for cam, table in zip(room.cameras, document["cameras"], strict=True):
            name = f"calibration/{cam.id}.toml"
            table["calibration"] = name
            if Path(cam.calibration).is_file():
                files[name] = Path(cam.calibration).read_text(encoding="utf-8")
        files[CONFIG_ROOM_FILE] = tomli_w.dumps(document)
        for name, text in files.items():
            self.rec.log(
                f"{CONFIG_ROOT}/{_part(name)}", rr.AnyValues(file=name, text=text), static=True
            )

    # --- messages

    def handle(self, key: str, payload: bytes, received_ns: int) -> str:
        """Log one message heard on ``key`` at ``received_ns`` (recorder clock, ns)."""
        self.sequence += 1
        payload = bytes(payload)
        try:
            kind = self._dispatch(key, payload, received_ns)
        except MessageError as exc:
            self.bad += 1
            kind = "bad"
            self._raw(key, payload, received_ns, None)
            self._set_time(None)
            self.rec.log("logs/bad", rr.TextLog(f"{key}: {exc}", level="WARN"))
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self.columns.rows >= self.batch_rows or time.monotonic() - self._sent_at >= self.batch_s:
            self.flush()
        return kind

    def _dispatch(self, key: str, payload: bytes, received_ns: int) -> str:
        info = parse_key(key)
        if info.kind == "preview":
            self.log_preview(info.id or "", payload)
            return "preview"
        msg = decode(payload, KEY_MESSAGE_TYPES.get(info.kind))
        stamp = getattr(msg, "timestamp_ns", None)
        self._raw(key, payload, received_ns, stamp)
        if stamp is not None:
            self.latest_ns = max(self.latest_ns, stamp)
        if isinstance(msg, Observation):
            self.log_observation(msg)
        elif isinstance(msg, Position):
            self.log_position(msg, received_ns)
        elif isinstance(msg, CameraStatus):
            self.log_camera_status(msg)
        elif isinstance(msg, FusionStatus):
            self.log_fusion_status(msg)
        elif isinstance(msg, Truth):
            self.log_truth(msg.timestamp_ns, msg.positions_m())
        return info.kind

    def _raw(self, key: str, payload: bytes, received_ns: int, t_ns: int | None) -> None:
        text = payload.decode("utf-8", errors="replace")
        self._add(
            raw_entity(key),
            rr.AnyValues,
            t_ns,
            key=[key],
            payload=[text],
            received_ns=[received_ns],
        )

    def log_observation(self, obs: Observation) -> None:
        """The spots in the camera's image and the robots' latest positions projected there."""
        t = obs.timestamp_ns
        self.camera_time_ns[obs.camera] = t
        pixels = np.array([(s.u_px, s.v_px) for s in obs.spots], dtype=np.float64).reshape(-1, 2)
        self.recent.setdefault(obs.camera, deque(maxlen=16)).append((t, pixels))
        if obs.camera not in self.cameras:
            return
        base = f"world/cameras/{_part(obs.camera)}"
        self._style(
            f"{base}/spots",
            lambda: rr.Boxes2D.from_fields(
                radii=rr.Radius.ui_points(1.5), draw_order=20.0, show_labels=False
            ),
        )
        self._add(
            f"{base}/spots",
            rr.Boxes2D,
            t,
            len(obs.spots),
            half_sizes=np.full((len(obs.spots), 2), _SPOT_HALF_SIZE_PX),  # one per box drawn
            centers=pixels + 0.5,
            colors=[
                _SATURATED_COLOUR if "saturated" in s.flags else _SPOT_COLOUR for s in obs.spots
            ],
            labels=[
                "no range" if s.distance_m is None else f"{s.distance_m:.2f} m" for s in obs.spots
            ],
        )
        live = [r for r in self.robots.values() if r.position_m is not None and not r.cleared]
        if not live:
            return
        projected, visible = self.cameras[obs.camera].model.project(
            np.array([r.position_m for r in live])
        )
        shown = np.nonzero(visible)[0]
        self._style(
            f"{base}/robots",
            lambda: rr.Points2D.from_fields(
                radii=rr.Radius.ui_points(2.5), show_labels=True, draw_order=30.0
            ),
        )
        self._add(
            f"{base}/robots",
            rr.Points2D,
            t,
            len(shown),
            positions=projected[shown] + 0.5,
            colors=[live[i].colour for i in shown],
            labels=[live[i].name for i in shown],
        )

    def _robot(self, name: str) -> _Robot:
        robot = self.robots.get(name)
        if robot is None:
            colour = _colour(self.scene, name)
            robot = self.robots[name] = _Robot(name, colour, _History(self.trail_s, 0.1))
            base = f"world/robots/{_part(name)}"
            self._style(
                f"{base}/position",
                lambda: rr.Points3D.from_fields(
                    labels=[name], colors=colour, radii=0.05, show_labels=True
                ),
            )
            self._style(
                f"{base}/covariance",
                lambda: rr.Ellipsoids3D.from_fields(colors=colour, fill_mode="solid"),
            )
            self._style(
                f"{base}/rays",
                lambda: rr.LineStrips3D.from_fields(colors=(*colour, 110), radii=0.006),
            )
            self._style(
                f"{base}/trail", lambda: rr.LineStrips3D.from_fields(colors=colour, radii=0.01)
            )
        return robot

    def _plot(self, metric: str, name: str, t_ns: int, value: float) -> None:
        path = f"plots/{metric}/{_part(name)}"
        colour = _colour(self.scene, name)
        self._style(path, lambda: rr.SeriesLines(colors=colour, names=name, widths=1.5))
        self._add(path, rr.Scalars, t_ns, scalars=[value])

    def _clear_stale(self, now_ns: int) -> None:
        for robot in self.robots.values():
            if not robot.cleared and now_ns - robot.last_ns > self.stale_ns:
                robot.cleared = True
                self._set_time(robot.last_ns + self.stale_ns)
                self.rec.log(f"world/robots/{_part(robot.name)}", rr.Clear(recursive=True))

    def log_position(self, pos: Position, received_ns: int) -> None:
        """Point, trail, 3σ ellipsoid and rays of a fused position, and its plots."""
        t = pos.timestamp_ns
        self._clear_stale(t)
        robot = self._robot(pos.robot)
        robot.last_ns = max(robot.last_ns, t)
        robot.cleared = False
        p = np.asarray(pos.position_m)
        robot.position_m = p
        base = f"world/robots/{_part(pos.robot)}"
        self._add(f"{base}/position", rr.Points3D, t, positions=[p])
        half_sizes, quaternion = _covariance_ellipsoid(np.asarray(pos.covariance_m2), 3.0)
        self._add(
            f"{base}/covariance",
            rr.Ellipsoids3D,
            t,
            centers=[p],
            half_sizes=[half_sizes],
            quaternions=[quaternion],
        )
        centres = [self.cameras[c].model.centre_m for c in pos.cameras if c in self.cameras]
        self._add(
            f"{base}/rays", rr.LineStrips3D, t, len(centres), strips=[[c, p] for c in centres]
        )
        robot.history.add(t, p)
        if t - robot.history.logged_ns >= _TRAIL_PERIOD_NS:
            robot.history.logged_ns = t
            self._add(f"{base}/trail", rr.LineStrips3D, t, strips=[robot.history.points()])
        self._plot("cameras", pos.robot, t, float(len(pos.cameras)))
        residual = self._residual_px(pos, p)
        if residual is not None:
            self._plot("residual_px", pos.robot, t, residual)
        latency_ns = received_ns - t
        if abs(latency_ns) < _MAX_LATENCY_NS:
            self._plot("latency_ms", pos.robot, t, latency_ns / 1e6)
        truth = self.truth.get(pos.robot)
        true_p = None if truth is None else truth.at(t, _TRUTH_GAP_NS)
        if true_p is not None:
            self._plot("error_mm", pos.robot, t, 1e3 * float(np.linalg.norm(p - true_p)))

    def _residual_px(self, pos: Position, p: np.ndarray) -> float | None:
        """Pixel distance from the fused point, projected into the camera whose bracket made
        it (same capture time), to that bracket's nearest spot."""
        for camera in pos.cameras:
            if camera not in self.cameras:
                continue
            for stamp, pixels in reversed(self.recent.get(camera, ())):
                if stamp == pos.timestamp_ns and len(pixels):
                    projected, visible = self.cameras[camera].model.project(p[None, :])
                    if visible[0]:
                        return float(np.min(np.linalg.norm(pixels - projected[0], axis=1)))
        return None

    def log_truth(self, timestamp_ns: int, robots: Mapping[str, Sequence[float]]) -> None:
        """Simulated ground truth: a magenta wire sphere (8 cm) round each true position,
        so it shows beside the estimate's 5 cm ball, with a magenta trail."""
        t = timestamp_ns
        self.latest_ns = max(self.latest_ns, t)
        for name, position in robots.items():
            history = self.truth.get(name)
            base = f"world/truth/{_part(name)}"
            if history is None:
                history = self.truth[name] = _History(self.trail_s, 0.02)
                self._style(
                    f"{base}/position",
                    lambda label=f"{name} truth": rr.Ellipsoids3D.from_fields(
                        half_sizes=[(0.08, 0.08, 0.08)],
                        labels=[label],
                        show_labels=False,
                        colors=_TRUTH_COLOUR,
                        fill_mode="MajorWireframe",
                        line_radii=0.003,
                    ),
                )
                self._style(
                    f"{base}/trail",
                    lambda: rr.LineStrips3D.from_fields(colors=_TRUTH_COLOUR, radii=0.004),
                )
            history.add(t, np.asarray(position, dtype=np.float64))
            self._add(f"{base}/position", rr.Ellipsoids3D, t, centers=[position])
            if t - history.logged_ns >= _TRAIL_PERIOD_NS:
                history.logged_ns = t
                self._add(f"{base}/trail", rr.LineStrips3D, t, strips=[history.points()])

    def log_preview(self, camera: str, png: bytes) -> None:
        """A camera's preview image (PNG), at the camera's latest capture time, stretched to
        the camera's full image if it was sent smaller."""
        size = _png_size(png)
        if size is None:
            raise MessageError("invalid_field", f"preview of {camera} is not a PNG image")
        cam = self.cameras.get(camera)
        if cam is None:  # without its pinhole an image has no place in the room
            return
        self._set_time(self.camera_time_ns.get(camera, self.latest_ns or None))
        path = f"world/cameras/{_part(camera)}/preview"
        k = cam.model.intrinsics
        self.rec.log(path, rr.Transform3D(scale=(k.width / size[0], k.height / size[1], 1.0)))
        self.rec.log(path, rr.EncodedImage(contents=png, media_type="image/png", draw_order=-10))

    def log_camera_status(self, status: CameraStatus) -> None:
        """A status line when a camera's state changes or it reports new errors."""
        before = self.camera_state.get(status.camera)
        self.camera_state[status.camera] = (status.state, status.errors)
        if before == (status.state, status.errors):
            return
        self._set_time(status.timestamp_ns)
        level = "INFO" if status.state == "ok" and status.errors == 0 else "WARN"
        text = (
            f"{status.camera}: {status.state}, {status.brackets} brackets, {status.errors} errors"
        )
        if status.last_error:
            text += f" (last: {status.last_error})"
        self.rec.log(f"logs/cameras/{_part(status.camera)}", rr.TextLog(text, level=level))

    def log_fusion_status(self, status: FusionStatus) -> None:
        """A status line when the set of missing cameras changes."""
        if status.missing_cameras == self.missing:
            return
        self.missing = status.missing_cameras
        self._set_time(status.timestamp_ns)
        text = (
            "fusion: cameras missing: " + ", ".join(self.missing)
            if self.missing
            else f"fusion: all cameras reporting, {status.tracks} tracks"
        )
        self.rec.log("logs/fusion", rr.TextLog(text, level="WARN" if self.missing else "INFO"))


# ----------------------------------------------------------------------------- reading


class RawMessage(NamedTuple):
    """One message as the recorder received it: arrival ``sequence``, ``key``, ``payload``,
    ``received_ns`` (recorder clock) and ``timestamp_ns`` (capture time, None if unknown)."""

    sequence: int
    key: str
    payload: bytes
    received_ns: int
    timestamp_ns: int | None


def _chunks(path: Path, content: str) -> list[Any]:
    with warnings.catch_warnings():
        # Files without a footer (the recorder's while it runs) are read by a full scan.
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        return list(RrdReader(path).stream().filter(content=content))


def _read_chunks(path: str | os.PathLike[str], content: str) -> list[Any]:
    """Chunks under ``content``; a file whose writer was killed mid-message is read up to
    its last complete message (through a repaired copy)."""
    path = Path(path)
    if not path.is_file():
        raise VizError(f"{path}: recording does not exist")
    try:
        return _chunks(path, content)
    except (RuntimeError, ValueError, OSError) as first:
        log.warning("%s: %s; reading what is complete", path, first)
        with tempfile.TemporaryDirectory() as tmp:
            copy = Path(tmp) / path.name
            copy.write_bytes(path.read_bytes())
            try:
                finalise_rrd(copy)
                return _chunks(copy, content)
            except (RuntimeError, ValueError, OSError, VizError) as exc:
                raise VizError(f"{path}: not a readable recording: {exc}") from None


def _values(column: pa.Array) -> list[Any]:
    if pa.types.is_timestamp(column.type) or pa.types.is_duration(column.type):
        column = column.cast(pa.int64())
    return column.to_pylist()


def _rows(path: str | os.PathLike[str], content: str, fields: Sequence[str]) -> list[dict]:
    """Rows logged under ``content`` that have every one of ``fields``, with their
    timelines; a row's components may lie in several chunks (they are joined on its row id).
    Single-element component lists are unwrapped."""
    rows: dict[bytes, dict[str, Any]] = {}
    for chunk in _read_chunks(path, content):
        batch = chunk.to_record_batch()
        names = batch.schema.names
        ids = batch.column(names[0]).to_pylist()  # rerun.controls.RowId comes first
        for name in names[1:]:
            for row_id, value in zip(ids, _values(batch.column(name)), strict=True):
                if isinstance(value, list) and len(value) == 1:
                    value = value[0]
                if value is not None:
                    rows.setdefault(row_id, {})[name] = value
    return [row for row in rows.values() if all(f in row for f in fields)]


def read_raw(path: str | os.PathLike[str]) -> list[RawMessage]:
    """Every raw message of a recording, in the order the recorder received them."""
    fields = (SEQUENCE_TIMELINE, "key", "payload", "received_ns")
    out = [
        RawMessage(
            row[SEQUENCE_TIMELINE],
            row["key"],
            row["payload"].encode("utf-8"),
            row["received_ns"],
            row.get(CAPTURE_TIMELINE),
        )
        for row in _rows(path, f"/{RAW_ROOT}/**", fields)
    ]
    out.sort(key=lambda m: m.sequence)
    return out


def read_config(path: str | os.PathLike[str]) -> dict[str, str]:
    """The files a recording keeps (``room.toml``, ``calibration/<camera>.toml``) -> text."""
    return {row["file"]: row["text"] for row in _rows(path, f"/{CONFIG_ROOT}/**", ("file", "text"))}


def read_points3d(
    path: str | os.PathLike[str], entity: str
) -> list[tuple[int, int | None, np.ndarray]]:
    """What was drawn as ``Points3D`` at ``entity``: (sequence, capture time ns, (N, 3) m)."""
    key = "Points3D:positions"
    out = [
        (
            row[SEQUENCE_TIMELINE],
            row.get(CAPTURE_TIMELINE),
            np.asarray(row[key], dtype=np.float64).reshape(-1, 3),
        )
        for row in _rows(path, entity, (SEQUENCE_TIMELINE, key))
    ]
    out.sort(key=lambda item: item[0])
    return out


def iter_raw(messages: Sequence[RawMessage], kinds: Sequence[str]) -> Iterator[RawMessage]:
    """The messages whose key is of one of ``kinds`` (see ``space.messages.parse_key``)."""
    for msg in messages:
        try:
            if parse_key(msg.key).kind in kinds:
                yield msg
        except MessageError:
            continue
