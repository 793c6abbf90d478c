"""The fusion node's per-observation step: observation messages in, position messages out.

:class:`FusionStep` wires the fusion engine (:class:`~space.fusion.engine.Fusion`) for one room:
the cameras' calibrated models (:func:`camera_models`, from their calibration files, never from
the simulator), the robots' identity codes and heights, and the tracker's and identity decoder's
settings from the room's ``[fusion]`` section (:func:`fusion_configs`). The fusion node, the
simulated-time runner, replay and the benches all run this one step.

In a room whose robots use current-level identity codes the step checks, when it is made, that
the cameras' calibrations can tell the levels apart (:func:`space.levels.check_levels`), and
hands the tracker each spot's range at every level and each bracket's span.

Cameras publish per-frame observations (``space.observation/1.2``) or one per bracket; the step
takes both, each at its own capture time (a per-frame message of a reference frame gives
bearings only), and refuses, counted, any message covering frames already applied
(:class:`CameraOrder`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import fields

import numpy as np

from space.calibfile import read_calibration
from space.config import FusionParams, RobotConfig, RoomConfig
from space.fusion.engine import Fusion
from space.fusion.errors import FusionError
from space.fusion.identity import IdentityConfig
from space.fusion.measurement import frame_sigma_px, light_share
from space.fusion.range_check import RangeCheck
from space.fusion.range_model import predict_ranges
from space.fusion.tracker import Spot, TrackerConfig
from space.geometry import CameraModel
from space.levels import CURRENT_TOLERANCE_MA, check_levels, room_levels_ma
from space.messages import Observation, Position, fused_position


def camera_models(room: RoomConfig) -> dict[str, CameraModel]:
    """Each camera's model from its calibration file's intrinsics and extrinsics (never
    from the simulator); CalibrationError naming the file and the missing section."""
    models = {}
    for cam in room.cameras:
        models[cam.id] = read_calibration(cam.calibration).camera_model(cam.calibration, cam.id)
    return models


def _shared(engine: type) -> tuple[str, ...]:
    """The fields of an engine config that are also ``[fusion]`` keys."""
    keys = {f.name for f in fields(FusionParams)}
    return tuple(f.name for f in fields(engine) if f.name in keys)


TRACKER_KEYS = _shared(TrackerConfig)
IDENTITY_KEYS = _shared(IdentityConfig)


def fusion_configs(
    params: FusionParams, robots: Sequence[RobotConfig]
) -> tuple[TrackerConfig, IdentityConfig]:
    """The engine's tracker and identity-decoder settings from the room's fusion parameters:
    each ``[fusion]`` key the tracker (:data:`TRACKER_KEYS`) or the identity decoder
    (:data:`IDENTITY_KEYS`) has is passed on under its own name, unchanged; the tracker also
    gets the IREDs' common axis."""
    axes = {tuple(r.ired_axis) for r in robots}
    if len(axes) > 1:
        raise FusionError(f"fusion: the robots' IREDs point different ways {sorted(axes)}")
    tracker = TrackerConfig(
        emitter_axis=axes.pop() if axes else (0.0, 0.0, 1.0),
        **{key: getattr(params, key) for key in TRACKER_KEYS},
    )
    identity = IdentityConfig(**{key: getattr(params, key) for key in IDENTITY_KEYS})
    return tracker, identity


def spots_of(obs: Observation, levels_ma: Sequence[float] = ()) -> list[Spot]:
    """An observation's spots as the tracker takes them: distorted pixel and σ, and the
    on-axis-equivalent radiometric range and σ where the camera gave one; with the room's
    current levels ``levels_ma``, the range and σ at each level (None where the spot has none
    at that level; a spot without levels keeps its one range).

    A per-frame observation's range is taken only where it is its bracket's full estimate (its
    ``range_frames`` every frame of the bracket); a t_n frame's range against the reference
    shares its light with the full estimate that follows, so fusing both would count the same
    frames twice (the rendered chain's single-camera error: 0.51 % with them, 0.34 % without,
    the bracket pipeline's 0.44 % on the same frames). Those spots are bearings here. A
    per-frame spot's pixel σ counts the camera model's error once per bracket, each frame's
    part in inverse proportion to its share of the bracket's information on the pixel (the
    spot's ``information_share``; where not given, its share of the bracket's light:
    :func:`~space.fusion.measurement.frame_sigma_px`)."""
    count, share = obs.frame_count, light_share(obs)
    out = []
    for s in obs.spots:
        own = s.information_share
        sigma = frame_sigma_px(s.sigma_px, s.model_sigma_px, share if own is None else own)
        if count is not None and len(s.range_frames) < count:  # a partial range: a bearing
            out.append(Spot(np.array([s.u_px, s.v_px]), sigma, None, None, s.flags))
            continue
        levels = _level_ranges(s.levels, levels_ma) if levels_ma and s.levels else ()
        out.append(
            Spot(np.array([s.u_px, s.v_px]), sigma, s.distance_m, s.sigma_m, s.flags, levels)
        )
    return out


def _level_ranges(levels, levels_ma: Sequence[float]) -> tuple[tuple[float, float] | None, ...]:
    """Per room level, the (range, σ) of the first of ``levels`` at that current (None: none
    there, or no estimate at it)."""
    out: list[tuple[float, float] | None] = []
    for level in levels_ma:
        range_at = None
        for lr in levels:
            if abs(lr.current_ma - level) <= CURRENT_TOLERANCE_MA:
                if lr.distance_m is not None and lr.sigma_m is not None:
                    range_at = (lr.distance_m, max(lr.sigma_m, 1e-9))
                break
        out.append(range_at)
    return tuple(out)


ORDER_REASONS = ("repeated_frame", "out_of_order", "mixed_cycle")


class CameraOrder:
    """Which observations of each camera may still be applied: never one whose frames were
    already applied, in another message or another form.

    Each camera's messages cover frames: a per-frame message (``frame_index`` set) its own
    frame at ``timestamp_ns``; a bracket message every frame of its span. A message is
    admitted only if all it covers lies after what that camera's admitted messages covered:
    a per-frame message after the last one admitted, a bracket message whose span starts
    after it. Otherwise it is refused: ``repeated_frame`` (the same frame again),
    ``out_of_order`` (an earlier frame of the same form) or ``mixed_cycle`` (a bracket
    message over frames already applied one by one, or a frame of a bracket already applied
    whole: a camera that switched between per-frame and bracket messages). Nothing of a
    refused message reaches the tracker, so no position mixes a bracket with its own frames.
    """

    def __init__(self) -> None:
        self._last: dict[str, tuple[int, int, bool]] = {}  # camera -> (time, end, per frame)

    def admit(self, obs: Observation) -> str | None:
        """None when ``obs`` may be applied (and it is then taken as applied), else why not."""
        per_frame = obs.per_frame
        bounds = obs.span_bounds_ns
        start = obs.timestamp_ns if per_frame or bounds is None else bounds[0]
        end = obs.timestamp_ns if per_frame or bounds is None else max(bounds[1], start)
        last = self._last.get(obs.camera)
        if last is not None:
            last_time, last_end, last_per_frame = last
            if start <= last_end:
                if per_frame != last_per_frame:
                    return "mixed_cycle"
                return "repeated_frame" if obs.timestamp_ns == last_time else "out_of_order"
        self._last[obs.camera] = (obs.timestamp_ns, end, per_frame)
        return None


class FusionStep:
    """Observation messages in, position messages out: the fusion engine for one room.

    ``cameras``: camera id -> calibrated model (see :func:`camera_models`). Observations from
    other cameras or rooms are refused with a FusionError naming them. :attr:`range_check`
    compares each camera's ranges with the positions other cameras' bearings fix (see
    :meth:`_check_ranges`).
    """

    def __init__(
        self,
        room: RoomConfig,
        cameras: Mapping[str, CameraModel],
        *,
        tracker: TrackerConfig | None = None,
        identity: IdentityConfig | None = None,
    ) -> None:
        default_tracker, default_identity = fusion_configs(room.fusion, room.robots)
        self.room = room.room
        self.cameras = dict(cameras)
        self.levels_ma = room_levels_ma(room.robots) or ()
        if self.levels_ma:
            check_levels(
                room,
                [
                    (c.id, str(c.calibration), read_calibration(c.calibration))
                    for c in room.cameras
                    if c.id in self.cameras
                ],
            )
        self.engine = Fusion(
            self.cameras,
            {r.id: r.identity_code for r in room.robots},
            tracker=tracker or default_tracker,
            identity=identity or default_identity,
            heights_m={r.id: r.ired_height_m for r in room.robots}
            if room.fusion.use_height_prior
            else None,
            levels=bool(self.levels_ma),
        )
        self.order = CameraOrder()
        self.refused: Counter[str] = Counter()
        self.range_check = RangeCheck()
        axis = np.asarray(self.engine.tracker.config.emitter_axis, dtype=np.float64)
        self._axis = tuple((axis / np.linalg.norm(axis)).tolist())
        self._centres = {c: tuple(m.centre_m.tolist()) for c, m in self.cameras.items()}

    def __call__(
        self, obs: Observation, publish: Callable[[Position], None] | None = None
    ) -> list[Position]:
        """The positions ``obs`` updates; [] for an observation refused by the order rules
        (counted in :attr:`refused`, see :class:`CameraOrder`) or too late for the tracker
        (which counts it). ``publish``: called with each position as soon as it is made,
        before the next is made and before the range check, so that a node puts the first
        on the network without waiting for the rest of the step."""
        if obs.room != self.room:
            raise FusionError(f"fusion: observation from room {obs.room!r}, not {self.room!r}")
        if obs.camera not in self.cameras:
            raise FusionError(f"fusion: unknown camera {obs.camera!r}")
        tracker = self.engine.tracker
        late = tracker.time_ns is not None and (
            (tracker.time_ns - obs.timestamp_ns) * 1e-9 > tracker.config.max_lag_s
        )  # the tracker drops it, counted as late
        refusal = None if late else self.order.admit(obs)
        if refusal is not None:
            self.refused[refusal] += 1
            return []
        bounds = obs.span_bounds_ns
        estimates = self.engine.update(
            obs.camera,
            obs.timestamp_ns,
            spots_of(obs, self.levels_ma),
            obs.span_ns,
            span_start_ns=None if bounds is None else bounds[0],
        )
        positions = []
        for e in estimates:
            position = fused_position(
                self.room,
                e.name,
                e.track_id,
                e.timestamp_ns,
                e.position_m.tolist(),
                e.covariance_m2.tolist(),
                e.velocity_m_s.tolist(),
                e.cameras,
                e.bound,
                None
                if e.velocity_covariance_m2_s2 is None
                else e.velocity_covariance_m2_s2.tolist(),
            )
            positions.append(position)
            if publish is not None:
                publish(position)
        self._check_ranges(obs, positions)
        return positions

    def _check_ranges(self, obs: Observation, positions: Sequence[Position]) -> None:
        """A range-check sample per updated track whose position two or more cameras solved
        and that this camera's range updated: that range against the range the position,
        taken back to the capture time, predicts for the camera."""
        association = self.engine.tracker.last_association
        if association is None or not association.ranges or not positions:
            return
        ranges = dict(association.ranges)
        camera = obs.camera
        used, points = [], []
        for p in positions:
            range_m = ranges.get(p.track)
            if range_m is None or not any(c != camera for c in p.cameras):
                continue
            back_s = (p.timestamp_ns - obs.timestamp_ns) * 1e-9
            (x, y, z), (vx, vy, vz) = p.position_m, p.velocity_m_s
            used.append(range_m)
            points.append((x - vx * back_s, y - vy * back_s, z - vz * back_s))
        if not used:
            return
        config = self.engine.tracker.config
        centre = self._centres[camera]
        geometric = predict_ranges(points, centre, self._axis, config.emitter_pattern)
        for range_m, predicted in zip(used, geometric, strict=True):
            self.range_check.add(camera, range_m, predicted)
