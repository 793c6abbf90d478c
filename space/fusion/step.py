"""The fusion node's per-observation step: observation messages in, position messages out.

:class:`FusionStep` wires the fusion engine (:class:`~space.fusion.engine.Fusion`) for one room:
the cameras' calibrated models (:func:`camera_models`, from their calibration files, never from
the simulator), the robots' identity codes and heights, and the tracker's and identity decoder's
settings from the room's ``[fusion]`` section (:func:`fusion_configs`). The fusion node, the
simulated-time runner, replay and the benches all run this one step.

In a room whose robots use current-level identity codes the step checks, when it is made, that
the cameras' calibrations can tell the levels apart (:func:`space.levels.check_levels`), and
hands the tracker each spot's range at every level and each bracket's span.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import fields

import numpy as np

from space.calibfile import read_calibration
from space.config import FusionParams, RobotConfig, RoomConfig
from space.fusion.engine import Fusion
from space.fusion.errors import FusionError
from space.fusion.identity import IdentityConfig
from space.fusion.tracker import Spot, TrackerConfig
from space.geometry import CameraModel
from space.levels import CURRENT_TOLERANCE_MA, check_levels, room_levels_ma
from space.messages import Observation, Position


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
    at that level; a spot without levels keeps its one range)."""
    return [
        Spot(
            np.array([s.u_px, s.v_px]),
            s.sigma_px,
            s.distance_m,
            s.sigma_m,
            s.flags,
            _level_ranges(s.levels, levels_ma) if levels_ma and s.levels else (),
        )
        for s in obs.spots
    ]


def _level_ranges(levels, levels_ma: Sequence[float]) -> tuple[tuple[float, float] | None, ...]:
    by_current = [(lr.current_ma, lr) for lr in levels]
    out: list[tuple[float, float] | None] = []
    for level in levels_ma:
        match = next((lr for c, lr in by_current if abs(c - level) <= CURRENT_TOLERANCE_MA), None)
        ok = match is not None and match.distance_m is not None and match.sigma_m is not None
        out.append((match.distance_m, max(match.sigma_m, 1e-9)) if ok else None)
    return tuple(out)


class FusionStep:
    """Observation messages in, position messages out: the fusion engine for one room.

    ``cameras``: camera id -> calibrated model (see :func:`camera_models`). Observations from
    other cameras or rooms are refused with a FusionError naming them.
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

    def __call__(self, obs: Observation) -> list[Position]:
        if obs.room != self.room:
            raise FusionError(f"fusion: observation from room {obs.room!r}, not {self.room!r}")
        if obs.camera not in self.cameras:
            raise FusionError(f"fusion: unknown camera {obs.camera!r}")
        estimates = self.engine.update(
            obs.camera, obs.timestamp_ns, spots_of(obs, self.levels_ma), obs.span_ns
        )
        return [
            Position(
                room=self.room,
                robot=e.name,
                track=e.track_id,
                timestamp_ns=e.timestamp_ns,
                position_m=e.position_m,
                covariance_m2=e.covariance_m2,
                velocity_m_s=e.velocity_m_s,
                cameras=e.cameras,
                identity_bound=e.bound,
                velocity_covariance_m2_s2=e.velocity_covariance_m2_s2,
            )
            for e in estimates
        ]
