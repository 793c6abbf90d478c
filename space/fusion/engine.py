"""The fusion core in one object: tracker plus identity decoder, camera brackets in, named
robot estimates out.

It wires the decoder's ``known_off`` (on/off codes) or ``level_of`` (current-level codes) into
the tracker's association, feeds each bracket's association to the decoder, and names tracks:
a bound track by its robot id, others ``track-<n>``. With level codes it tells the tracker
which brackets may hold a level switch (their span, or ``LEVEL_GUARD_S`` round their time
when not given, crossing a slot boundary). No I/O: the fusion node drives it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from space.fusion.errors import FusionError
from space.fusion.identity import IdentityConfig, IdentityDecoder, longest_off_s
from space.fusion.tracker import Spot, Tracker, TrackerConfig, TrackEstimate
from space.geometry import CameraModel

LEVEL_GUARD_S = 0.06  # half a bracket's span, when an observation does not give it
CLOCK_MARGIN_S = 0.002  # the cameras' and the room's clocks may differ this much


class RobotEstimate(NamedTuple):
    """A published position: ``name`` (robot id, or ``track-<n>`` while unbound), the bound
    ``robot_id`` or None, the ``track_id``, and the track's state at ``timestamp_ns``:
    ``position_m`` (3,), ``velocity_m_s`` (3,), ``covariance_m2`` (3, 3), ``cameras`` used,
    ``velocity_covariance_m2_s2`` (3, 3)."""

    name: str
    robot_id: str | None
    track_id: int
    timestamp_ns: int
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    covariance_m2: np.ndarray
    cameras: tuple[str, ...]
    velocity_covariance_m2_s2: np.ndarray | None = None

    @property
    def bound(self) -> bool:
        return self.robot_id is not None


class Fusion:
    """Tracks and identifies robots from asynchronous camera brackets.

    ``codes``: robot id -> identity code. The tracker's timeout must outlast every code's
    longest off stretch, or tracks would die while their IRED is dark. ``heights_m``: robot
    id -> IRED height (m), held as a prior on the tracks bound to those robots (see
    ``TrackerConfig.height_prior_sigma_m``); None: no height prior. ``levels``: the codes
    are current-level codes (the IREDs never go dark).
    """

    def __init__(
        self,
        cameras: Sequence[CameraModel] | Mapping[str, CameraModel],
        codes: Mapping[str, str],
        *,
        tracker: TrackerConfig | None = None,
        identity: IdentityConfig | None = None,
        heights_m: Mapping[str, float] | None = None,
        levels: bool = False,
    ) -> None:
        tracker = tracker or TrackerConfig()
        identity = identity or IdentityConfig()
        self.levels = levels
        self._cycle_ns = identity.cycle_s * 1e9
        for robot, code in codes.items() if not levels else ():
            dark_s = longest_off_s(code, identity.cycle_s)
            if dark_s + identity.cycle_s > tracker.track_timeout_s:
                raise FusionError(
                    f"fusion: robot {robot!r} code {code!r} is dark for {dark_s:.2f} s; the "
                    f"track timeout {tracker.track_timeout_s} s must exceed that plus one cycle"
                )
        self.identity = IdentityDecoder(codes, identity, levels=levels)
        self._heights = dict(heights_m or {})
        self.tracker = Tracker(
            cameras,
            tracker,
            known_off=None if levels else self.identity.known_off,
            height_prior=self._height_prior if self._heights else None,
            level_of=self.identity.level_of if levels else None,
        )

    def update(
        self,
        camera_id: str,
        timestamp_ns: int,
        spots: Sequence[Spot],
        span_ns: int | None = None,
        *,
        span_start_ns: int | None = None,
    ) -> list[RobotEstimate]:
        """Apply one bracket or frame (``span_ns``: the length of the exposures its numbers
        used, if known, starting at ``span_start_ns``, None: centred on ``timestamp_ns``);
        returns the confirmed tracks it updated, named."""
        centre_ns = timestamp_ns
        if span_ns is not None and span_start_ns is not None:
            centre_ns = span_start_ns + span_ns // 2
        clear = self.levels_clear(centre_ns, span_ns) if self.levels else True
        estimates = self.tracker.update(camera_id, timestamp_ns, spots, levels_clear=clear)
        self.identity.observe(self.tracker.last_association)
        return [self._named(e) for e in estimates]

    def levels_clear(self, timestamp_ns: int, span_ns: int | None) -> bool:
        """Whether a bracket centred on ``timestamp_ns`` lies inside one code slot."""
        half_s = LEVEL_GUARD_S if span_ns is None else 0.5 * span_ns * 1e-9
        half_ns = (half_s + CLOCK_MARGIN_S) * 1e9
        cycle = self._cycle_ns
        return math.floor((timestamp_ns - half_ns) / cycle) == math.floor(
            (timestamp_ns + half_ns) / cycle
        )

    def estimates(self, now_ns: int | None = None) -> list[RobotEstimate]:
        """Every live confirmed track predicted to ``now_ns``, named."""
        return [self._named(e) for e in self.tracker.estimates(now_ns)]

    def _height_prior(self, track_ids: np.ndarray) -> np.ndarray:
        """(T,) the IRED height of each track's bound robot, NaN where unbound."""
        robot_of = self.identity.robot_of
        heights = self._heights
        return np.array(
            [heights.get(robot_of(t), math.nan) for t in track_ids.tolist()], dtype=np.float64
        )

    def _named(self, estimate: TrackEstimate) -> RobotEstimate:
        robot = self.identity.robot_of(estimate.track_id)
        return RobotEstimate(
            robot or f"track-{estimate.track_id}",
            robot,
            estimate.track_id,
            estimate.timestamp_ns,
            estimate.position_m,
            estimate.velocity_m_s,
            estimate.covariance_m2,
            estimate.cameras,
            estimate.velocity_covariance_m2_s2,
        )
