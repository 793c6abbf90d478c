"""The fusion node's per-observation step: observation messages in, position messages out.

:class:`FusionStep` wires the fusion engine (:class:`~space.fusion.engine.Fusion`) for one room:
the cameras' calibrated models (:func:`camera_models`, from their calibration files, never from
the simulator), the robots' identity codes and heights, and the tracker's and identity decoder's
settings from the room's ``[fusion]`` section (:func:`fusion_configs`). The fusion node, the
simulated-time runner, replay and the benches all run this one step.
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


def spots_of(obs: Observation) -> list[Spot]:
    """An observation's spots as the tracker takes them: distorted pixel and σ, and the
    on-axis-equivalent radiometric range and σ where the camera gave one."""
    return [
        Spot(np.array([s.u_px, s.v_px]), s.sigma_px, s.distance_m, s.sigma_m, s.flags)
        for s in obs.spots
    ]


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
        self.engine = Fusion(
            self.cameras,
            {r.id: r.identity_code for r in room.robots},
            tracker=tracker or default_tracker,
            identity=identity or default_identity,
            heights_m={r.id: r.ired_height_m for r in room.robots}
            if room.fusion.use_height_prior
            else None,
        )

    def __call__(self, obs: Observation) -> list[Position]:
        if obs.room != self.room:
            raise FusionError(f"fusion: observation from room {obs.room!r}, not {self.room!r}")
        if obs.camera not in self.cameras:
            raise FusionError(f"fusion: unknown camera {obs.camera!r}")
        estimates = self.engine.update(obs.camera, obs.timestamp_ns, spots_of(obs))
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
