"""Drawing a room's messages into a Rerun recording stream (the scene, the cameras' spots,
the robots' positions, trails, ellipsoids and rays, the truth, previews, plots and status
lines), keeping every message raw so a recording can be replayed.
"""

from __future__ import annotations

import struct
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import tomli_w

from space.config import RoomConfig, room_to_dict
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
from space.viz.columns import Columns
from space.viz.drawing import History, covariance_ellipsoid, floor_grid, room_edges
from space.viz.names import (
    CAPTURE_TIMELINE,
    CONFIG_ROOM_FILE,
    CONFIG_ROOT,
    SEQUENCE_TIMELINE,
    path_part,
    raw_entity,
)
from space.viz.scene import Scene

BAD_KEEP_BYTES = 4096  # of a message that cannot be read, this much is kept raw
BAD_SAMPLE_BURST = 20  # messages that cannot be read: at most this many kept at once,
BAD_SAMPLE_PER_S = 2.0  # and this many a second after that; the rest only counted
BAD_SUMMARY_S = 1.0  # how often a line says how many were counted and not kept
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


def _colour(scene: Scene, name: str) -> tuple[int, int, int]:
    if name in scene.robots:
        return _PALETTE[scene.robots.index(name) % len(_PALETTE)]
    return _TRACK_COLOUR


def _png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", data[16:24])


class BadSample:
    """Which unreadable messages are kept: a token bucket of ``burst`` refilled at ``per_s``
    (wall time), so a flood keeps a bounded sample and the rest is counted by reason."""

    def __init__(self, burst: int = BAD_SAMPLE_BURST, per_s: float = BAD_SAMPLE_PER_S) -> None:
        self.burst = burst
        self.per_s = per_s
        self.tokens = float(burst)
        self.at = time.monotonic()

    def take(self, now: float) -> bool:
        """Whether a message seen at ``now`` (``time.monotonic``) is kept."""
        self.tokens = min(float(self.burst), self.tokens + (now - self.at) * self.per_s)
        self.at = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


@dataclass
class _Robot:
    name: str
    colour: tuple[int, int, int]
    history: History
    last_ns: int = 0
    cleared: bool = False
    position_m: np.ndarray | None = None


class RoomLogger:
    """Draws a room's messages into a Rerun recording stream and keeps them raw.

    ``handle(key, payload, received_ns)`` takes any message heard in the room (JSON messages,
    PNG previews, truth) and returns its kind. A message it cannot read is counted in ``bad``
    and by its reason in ``bad_reasons``; a bounded sample of them (:class:`BadSample`: the
    first ``BAD_SAMPLE_BURST``, then ``BAD_SAMPLE_PER_S`` a second) is kept raw, up to its
    first ``BAD_KEEP_BYTES``, with a line in the status log giving its full length and why
    (``bad_kept``), and once a second a line says how many were counted and not kept, by
    reason: a flood of garbage must fill neither the disk nor memory. Rows are sent in
    batches: when ``batch_s`` (wall time) has passed since the last batch, when ``batch_rows``
    are waiting, and on :meth:`flush` (call it before closing the recording). Not thread-safe:
    call it from one thread. ``trail_s``: length of the trails; ``stale_s``: a robot not
    updated for this long (capture time) is cleared.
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
        self.truth: dict[str, History] = {}
        self.recent: dict[str, deque[tuple[int, np.ndarray]]] = {}
        self.camera_time_ns: dict[str, int] = {}
        self.camera_state: dict[str, tuple[str, int]] = {}
        self.missing: tuple[str, ...] = ()
        self.styled: set[str] = set()
        self.counts: dict[str, int] = {}
        self.bad = 0
        self.bad_kept = 0
        self.bad_reasons: dict[str, int] = {}
        self.bad_sample = BadSample()
        self._unkept: dict[str, int] = {}  # not kept since the last summary line, by reason
        self._summary_at = time.monotonic()
        self.sequence = 0
        self.latest_ns = 0
        self.columns = Columns(stream)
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

    def flush(self, *, final: bool = False) -> None:
        """Send every batched row to the recording stream (and, once a second or when
        ``final``, the line on unreadable messages counted and not kept)."""
        if self._unkept and (final or time.monotonic() - self._summary_at >= BAD_SUMMARY_S):
            self._summarise_unkept()
        self.columns.send()
        self._sent_at = time.monotonic()

    # --- static scene

    def log_scene(self) -> None:
        """The room, the floor grid, the axes and the cameras (static)."""
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(
            "world/room",
            rr.LineStrips3D(room_edges(self.scene.size_m), colors=(170, 170, 170), radii=0.01),
            static=True,
        )
        rec.log(
            "world/floor",
            rr.LineStrips3D(floor_grid(self.scene.size_m), colors=(90, 90, 90), radii=0.004),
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
            path = f"world/cameras/{path_part(m.id)}"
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
                f"{CONFIG_ROOT}/{path_part(name)}", rr.AnyValues(file=name, text=text), static=True
            )

    # --- messages

    def handle(self, key: str, payload: bytes, received_ns: int, length: int | None = None) -> str:
        """Log one message heard on ``key`` at ``received_ns`` (recorder clock, ns).
        ``length``: the message's length where ``payload`` is only its head (one too large to
        take whole, counted unreadable as ``too_large``)."""
        self.sequence += 1
        payload = bytes(payload)
        try:
            if length is not None and length > len(payload):
                raise MessageError("too_large", f"{length} bytes, too large to record")
            kind = self._dispatch(key, payload, received_ns)
        except MessageError as exc:
            kind = "bad"
            self._bad(key, payload, received_ns, exc, length)
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self.columns.rows >= self.batch_rows or time.monotonic() - self._sent_at >= self.batch_s:
            self.flush()
        return kind

    def _bad(
        self, key: str, head: bytes, received_ns: int, exc: MessageError, size: int | None = None
    ) -> None:
        """Count an unreadable message (``head``: it or its first bytes, ``size``: its length if
        longer) by reason; keep it raw with a status line if the sample has room."""
        self.bad += 1
        reason = exc.reason
        self.bad_reasons[reason] = self.bad_reasons.get(reason, 0) + 1
        now = time.monotonic()
        if not self.bad_sample.take(now):
            self._unkept[reason] = self._unkept.get(reason, 0) + 1
            if now - self._summary_at >= BAD_SUMMARY_S:
                self._summarise_unkept()
            return
        self.bad_kept += 1
        self._raw(key, head[:BAD_KEEP_BYTES], received_ns, None)
        self._set_time(None)
        length = len(head) if size is None else size
        note = f" ({length} bytes)" if length > BAD_KEEP_BYTES else ""
        detail = str(exc)[:300]
        self.rec.log("logs/bad", rr.TextLog(f"{key}{note}: {detail}", level="WARN"))

    def _summarise_unkept(self) -> None:
        unkept, self._unkept = self._unkept, {}
        self._summary_at = time.monotonic()
        reasons = ", ".join(f"{r} {n}" for r, n in sorted(unkept.items()))
        self._set_time(None)
        text = (f"{sum(unkept.values())} more unreadable messages counted, not kept ({reasons}); "
                f"{self.bad_kept} of {self.bad} kept so far")  # fmt: skip
        self.rec.log("logs/bad", rr.TextLog(text, level="WARN"))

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
        base = f"world/cameras/{path_part(obs.camera)}"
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
            robot = self.robots[name] = _Robot(name, colour, History(self.trail_s, 0.1))
            base = f"world/robots/{path_part(name)}"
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
        path = f"plots/{metric}/{path_part(name)}"
        colour = _colour(self.scene, name)
        self._style(path, lambda: rr.SeriesLines(colors=colour, names=name, widths=1.5))
        self._add(path, rr.Scalars, t_ns, scalars=[value])

    def _clear_stale(self, now_ns: int) -> None:
        for robot in self.robots.values():
            if not robot.cleared and now_ns - robot.last_ns > self.stale_ns:
                robot.cleared = True
                self._set_time(robot.last_ns + self.stale_ns)
                self.rec.log(f"world/robots/{path_part(robot.name)}", rr.Clear(recursive=True))

    def log_position(self, pos: Position, received_ns: int) -> None:
        """Point, trail, 3σ ellipsoid and rays of a fused position, and its plots."""
        t = pos.timestamp_ns
        self._clear_stale(t)
        robot = self._robot(pos.robot)
        robot.last_ns = max(robot.last_ns, t)
        robot.cleared = False
        p = np.asarray(pos.position_m)
        robot.position_m = p
        base = f"world/robots/{path_part(pos.robot)}"
        self._add(f"{base}/position", rr.Points3D, t, positions=[p])
        half_sizes, quaternion = covariance_ellipsoid(np.asarray(pos.covariance_m2), 3.0)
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
            base = f"world/truth/{path_part(name)}"
            if history is None:
                history = self.truth[name] = History(self.trail_s, 0.02)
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
        path = f"world/cameras/{path_part(camera)}/preview"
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
        self.rec.log(f"logs/cameras/{path_part(status.camera)}", rr.TextLog(text, level=level))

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
