"""Multi-IRED tracker: constant-velocity Kalman filters updated asynchronously by each camera.

State per track: [x y z vx vy vz] (m, m/s) in the room, with white-noise acceleration. Cameras
are not synchronised: each bracket (one camera, its own capture time) is applied on its own.
All tracks share one filter time, the latest capture time seen:
- a bracket newer than that predicts every track to its time, then updates;
- a bracket older by at most ``max_lag_s`` is applied as an out-of-sequence measurement by
  retrodiction: the measurement is modelled at the past position p − Δ·v with the process noise
  over Δ added to its covariance, and the tracks stay at the current time; older brackets are
  dropped and counted. Nothing waits in a buffer, so latency is the processing time alone.

Measurements per spot: the distorted pixel (2D, through the projection Jacobian) and, where
given, the on-axis-equivalent range (1D, through the emitter pattern P(θe)). Spots are
associated to tracks by a χ² gate on the Mahalanobis distance in innovation space and, where
gates overlap, optimal assignment (``scipy.optimize.linear_sum_assignment``) on d² + ln|S|.
Spots left over get a second chance without their range (a range outlier) and then against
confirmed tracks with a manoeuvre's process noise (hard braking). Two tracks whose IREDs this
camera is predicted to see closer than ``resolve_px`` are unresolved there, unless the bracket
holds two spots near them at least ``separated_px`` apart (the camera measured them apart):
their spots blend, so a spot they take updates them only loosely (pixel σ ``resolve_px``/2, no
range), says nothing about their identity codes and does not make the camera one of the
estimate's ``cameras`` (those whose resolved spots updated the track within
``camera_window_s``); the cameras that see them apart carry them through a crossing. Still
unassigned spots give births: from one camera's bearing × range, or, without range, from two
cameras' rays that meet.
Tracks are tentative until ``confirm_updates`` updates and die ``track_timeout_s`` after their
last; a tentative track indistinguishable from an older one is removed. A pixel says nothing
along its own ray: a rangeless spot of a track no other camera sees keeps the track's variance
along that camera's ray (its distance rests on radiometric ranges alone).

Current-level identity codes: a spot may carry its range at each of the room's drive-current
levels (``Spot.level_ranges``) instead of one. Before association each such spot is matched to
the track whose predicted pixel is nearest within the gate; the range it then offers is the
level the ``level_of`` hook gives for that track (a bound track: its code's level in this
slot), else the level whose range the track's predicted range picks out when the geometry
knows that range well enough (``level_sigmas``), else one wide range covering both levels. The
bracket's association reports, per track that took such a spot, the level the geometry
decided (or -1) and the spot's log range at the first level with the log of the two ranges'
ratio, from which the identity decoder reads brightness changes between code slots.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import chdtr, chdtri  # χ² CDF, inverse survival (not scipy.stats: slow)

from space.config import FusionParams
from space.fusion.births import Births
from space.fusion.errors import FusionError
from space.fusion.measurement import CameraView, measure_rows
from space.fusion.motion import ProcessNoise, TrackStates, process_noise, transition
from space.fusion.range_model import default_pattern
from space.geometry import CameraModel

_UNRANGED_VARIANCE = 1e12  # a range "measurement" this loose carries no information
_NO_ROWS = np.zeros(0, dtype=np.int64)
_EYE3 = np.eye(3)
_LOG_UNRANGED = math.log(_UNRANGED_VARIANCE)
_SCALAR_MAX_PAIRS = 48  # up to this many track-spot pairs, association runs in plain floats

# IRLS weights ρ'(z) of scipy's least_squares losses, z = (residual / scale)².
LOSSES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "linear": lambda z: np.ones_like(z),
    "huber": lambda z: np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0))),
    "soft_l1": lambda z: 1.0 / np.sqrt(1.0 + z),
    "cauchy": lambda z: 1.0 / (1.0 + z),
    "arctan": lambda z: 1.0 / (1.0 + z * z),
}


@dataclass(frozen=True, eq=False)
class Spot:
    """One IRED spot in one camera bracket.

    ``pixel_px`` (2,) distorted pixel, ``sigma_px`` its σ per axis; ``range_m`` the camera's
    on-axis-equivalent radiometric range and ``sigma_range_m`` its σ (both or neither);
    ``flags`` the camera's flags (e.g. "saturated"). ``level_ranges``: with current-level
    codes, (range m, σ m) at each of the room's levels in order (None: no estimate at that
    level); the tracker then chooses among them instead of ``range_m``.
    """

    pixel_px: np.ndarray
    sigma_px: float
    range_m: float | None = None
    sigma_range_m: float | None = None
    flags: tuple[str, ...] = ()
    level_ranges: tuple[tuple[float, float] | None, ...] = ()


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker parameters. Those the room's ``[fusion]`` section sets carry its key names,
    units and defaults (:class:`~space.config.FusionParams`, the one place that defines them).

    ``process_noise_m_s2``: σ of the white acceleration noise (its spectral density is the
    square, m²/s³), horizontally; ``vertical_process_noise_m_s2`` the same along z (None: as
    horizontally; small for robots on a floor, whose IREDs keep their height).
    ``gate_chi2``: the association gate on a spot's pixel innovation (χ², 2 dof); a pixel and
    range innovation (3 dof) is gated at the same probability.
    ``birth_velocity_sigma_m_s``: initial velocity σ; ``birth_inflation``: factor on the
    initial position σ. ``confirm_updates``: updates before a track is confirmed.
    ``manoeuvre_accel_m_s2``/``manoeuvre_window_s``: the process noise added when a confirmed
    track misses its gate, to try again before a spot gives a new track. ``track_timeout_s``:
    time without updates before a track dies (must outlast an identity code's off slots).
    ``max_lag_s``: oldest out-of-sequence bracket applied. ``range_ignored_flags``: spot flags
    that make its range unusable (saturated; crowded: its ROI was cut short at a neighbour's,
    and its light mixed with the neighbour's). ``camera_window_s``: a track's estimate names
    the cameras whose spots updated it, as resolved spots, this recently (about one and a
    half bracket periods at 10 brackets/s): a blended spot's loose update, or an update older
    than that, does not make a camera one of the estimate's. ``pair_window_s``/
    ``birth_gate_m``: rangeless births need two cameras' rays this close in time and space.
    ``duplicate_probability``: χ² quantile under which a tentative track coincides with an
    older one and is removed.
    ``emitter_axis`` and ``emitter_pattern``: the IREDs' axis and P(θe) (None: cos^m, 60°
    half-angle).
    ``resolve_px``: IREDs predicted closer than this in one camera's image are unresolved
    there, unless the bracket holds two spots near them at least ``separated_px`` apart: the
    camera then measured them apart (a crowded spot's range is still ignored). Closer than
    15 px the two centroid windows still share light: in the rendered room such centroids
    are pulled up to 1.8 px toward each other at 11-15 px, up to 5 px at 8-11 px, against
    0.03 px apart, so ``separated_px`` is ``resolve_px``.
    ``robust_loss``/``robust_loss_scale``: robust weighting of an update (one of
    :data:`LOSSES`): a spot whose innovation's Mahalanobis distance exceeds
    ``robust_loss_scale`` (σ) has its measurement variance inflated by the inverse of the
    loss's weight (iteratively reweighted least squares in one step), so one bad pixel or
    range moves a track less.
    ``height_prior_sigma_m``: with a ``height_prior`` hook, a track whose height σ grows past
    this is pulled back to its prior height within it. ``level_sigmas``: a track's predicted
    range decides a spot's current level when the two levels' ranges lie this many σ (the
    prediction's and the spot's together) apart.
    """

    process_noise_m_s2: float = FusionParams.process_noise_m_s2
    vertical_process_noise_m_s2: float | None = FusionParams.vertical_process_noise_m_s2
    gate_chi2: float = FusionParams.gate_chi2
    birth_velocity_sigma_m_s: float = 0.5
    birth_inflation: float = 2.0
    confirm_updates: int = FusionParams.confirm_updates
    manoeuvre_accel_m_s2: float = 3.0
    manoeuvre_window_s: float = 0.05
    track_timeout_s: float = FusionParams.track_timeout_s
    max_lag_s: float = 0.2
    range_ignored_flags: frozenset[str] = frozenset({"saturated", "crowded"})
    camera_window_s: float = 0.15
    pair_window_s: float = 0.08
    birth_gate_m: float = FusionParams.birth_gate_m
    duplicate_probability: float = 0.99
    emitter_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    emitter_pattern: Callable[[np.ndarray], np.ndarray] | None = None
    resolve_px: float = 15.0
    separated_px: float = 15.0
    robust_loss: str = FusionParams.robust_loss
    robust_loss_scale: float = FusionParams.robust_loss_scale
    height_prior_sigma_m: float = FusionParams.height_prior_sigma_m
    level_sigmas: float = 6.0

    def __post_init__(self) -> None:
        for name in (
            "process_noise_m_s2",
            "gate_chi2",
            "manoeuvre_accel_m_s2",
            "manoeuvre_window_s",
            "birth_velocity_sigma_m_s",
            "birth_inflation",
            "track_timeout_s",
            "pair_window_s",
            "birth_gate_m",
            "robust_loss_scale",
            "height_prior_sigma_m",
            "resolve_px",
            "separated_px",
            "camera_window_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise FusionError(f"tracker config: {name} must be > 0, got {value}")
        vertical = self.vertical_process_noise_m_s2
        if vertical is not None and not (math.isfinite(vertical) and vertical > 0):
            raise FusionError(
                f"tracker config: vertical_process_noise_m_s2 must be > 0, got {vertical}"
            )
        if not (math.isfinite(self.max_lag_s) and self.max_lag_s >= 0):
            raise FusionError(f"tracker config: max_lag_s must be >= 0, got {self.max_lag_s}")
        if not 0 < self.duplicate_probability < 1:
            raise FusionError("tracker config: duplicate_probability must be in (0, 1)")
        if self.robust_loss not in LOSSES:
            raise FusionError(
                f"tracker config: robust_loss must be one of {sorted(LOSSES)}, "
                f"got {self.robust_loss!r}"
            )
        object.__setattr__(self, "range_ignored_flags", frozenset(self.range_ignored_flags))
        if self.confirm_updates < 1:
            raise FusionError(
                f"tracker config: confirm_updates must be >= 1, got {self.confirm_updates}"
            )
        axis = np.asarray(self.emitter_axis, dtype=np.float64)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) == 0:
            raise FusionError(f"tracker config: emitter_axis {self.emitter_axis} is not usable")


class TrackEstimate(NamedTuple):
    """One track's state at ``timestamp_ns``: position (3,) m, velocity (3,) m/s, their
    covariances (3, 3) m² and m²/s², whether confirmed, updates so far, its last update time
    and the cameras whose resolved spots updated it within ``camera_window_s`` (none while it
    rests on predictions and blended spots)."""

    track_id: int
    timestamp_ns: int
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    covariance_m2: np.ndarray
    velocity_covariance_m2_s2: np.ndarray
    confirmed: bool
    hits: int
    last_update_ns: int
    cameras: tuple[str, ...]


class Association(NamedTuple):
    """What one bracket did: tracks it updated (``seen``), tracks it should have seen — in
    the camera's image and facing it — but did not (``expected``), tracks ``born`` and
    tracks that ``died`` (timed out or merged) while processing it. ``levels``: with
    current-level codes, per seen track whose spot carried level ranges, (track id, level
    index the geometry decided or -1, ln of the spot's range at the first level, ln of the
    ratio of its ranges at the first and second levels). ``ranges``: per seen track whose spot's
    radiometric range updated it (at a level the tracker chose, with level ranges), (track id,
    that range m)."""

    camera_id: str
    timestamp_ns: int
    seen: tuple[int, ...]
    expected: tuple[int, ...]
    born: tuple[int, ...]
    died: tuple[int, ...]
    levels: tuple[tuple[int, int, float, float], ...] = ()
    ranges: tuple[tuple[int, float], ...] = ()


@dataclass
class _Bracket:
    """One bracket being applied: its camera, capture time, how far it lags the tracker
    (s, for retrodiction), the spots as rows (u, v, range, their three variances, ranged)
    and which are still unassigned (``left`` of them); ``h``, ``J`` and ``HP`` the tracks'
    predicted measurements (rows (u, v, range)), their Jacobians w.r.t. position and the
    measurement Jacobian times the state covariance, in this camera; ``unresolved`` (T,)
    the tracks another track's IRED blends with in this camera. The few tracks and spots
    of a room go through plain Python lists; :meth:`arrays` and :meth:`h_array` give the
    same as arrays where many are handled at once."""

    camera: CameraView
    timestamp_ns: int
    retro_s: float
    spots: list[tuple[float, float, float, float, float, float, bool]]
    unassigned: list[bool] = field(init=False)
    left: int = field(init=False)
    h: list[tuple[float, float, float]] | None = None
    taken: dict[int, int] = field(default_factory=dict)
    level_spots: dict[int, tuple[int, int, float, float]] = field(default_factory=dict)
    J: np.ndarray | None = None
    HP: np.ndarray | None = None
    unresolved: list[bool] | None = None
    _arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __post_init__(self) -> None:
        self.left = len(self.spots)
        self.unassigned = [True] * self.left

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The spots' measurements z (S, 3) [u, v, range], variances (S, 3), ranged (S,)."""
        if self._arrays is None:
            table = np.array(self.spots, dtype=np.float64).reshape(-1, 7)
            self._arrays = table[:, :3], table[:, 3:6], table[:, 6] > 0
        return self._arrays

    def h_array(self) -> np.ndarray:
        """The tracks' predicted measurements (T, 3)."""
        return np.array(self.h, dtype=np.float64).reshape(-1, 3)


class Tracker:
    """Tracks IREDs from asynchronous camera brackets.

    ``cameras``: the room's calibrated cameras. ``known_off``: optional callable
    (track_ids (T,), timestamp_ns) -> (T,) bool, True where a track's IRED is known to be off
    then (from its identity code); such tracks are not associated and coast.
    ``height_prior``: optional callable track_ids (T,) -> (T,) prior IRED heights (m), NaN
    where none (a track bound to a robot gets that robot's IRED height). ``level_of``:
    optional callable (track_ids (T,), timestamp_ns) -> T level indices or None, the drive
    level a track's IRED has then by its code (current-level codes; see the module notes).
    """

    def __init__(
        self,
        cameras: Sequence[CameraModel] | Mapping[str, CameraModel],
        config: TrackerConfig = TrackerConfig(),
        *,
        known_off: Callable[[np.ndarray, int], np.ndarray] | None = None,
        height_prior: Callable[[np.ndarray], np.ndarray] | None = None,
        level_of: Callable[[np.ndarray, int], Sequence[int | None]] | None = None,
    ) -> None:
        models = list(cameras.values()) if isinstance(cameras, Mapping) else list(cameras)
        self._cameras = {c.id: CameraView.of(c) for c in models}
        if len(self._cameras) != len(models):
            raise FusionError("tracker: camera ids are not unique")
        self.config = config
        self._known_off = known_off
        self._height_prior = height_prior
        self._level_of = level_of
        self._weight = LOSSES[config.robust_loss] if config.robust_loss != "linear" else None
        self._loss_scale2 = config.robust_loss_scale**2
        self._axis = np.asarray(config.emitter_axis, dtype=np.float64)
        self._axis = self._axis / np.linalg.norm(self._axis)
        vertical = config.vertical_process_noise_m_s2
        vertical = config.process_noise_m_s2 if vertical is None else vertical
        self._q = ProcessNoise(np.array([config.process_noise_m_s2**2] * 2 + [vertical**2]))
        self._pattern = config.emitter_pattern or default_pattern()
        self._timeout_ns = int(config.track_timeout_s * 1e9)
        self._camera_window_ns = int(config.camera_window_s * 1e9)
        self._oldest_ns = 2**62  # at most the oldest last update of a live track
        self._all_confirmed = True  # every live track confirmed
        self._manoeuvre_noise = process_noise(
            config.manoeuvre_window_s, config.manoeuvre_accel_m_s2**2
        )
        outside = 1.0 - float(chdtr(2, config.gate_chi2))  # χ² quantiles, as chi2.ppf takes them
        self._gate = {2: float(chdtri(2, outside)), 3: float(chdtri(3, outside))}
        self._duplicate = float(chdtri(3, 1.0 - config.duplicate_probability))
        # |Δpixel|² beyond this times the pixel block's trace: outside every gate (_near_pairs)
        self._far = max(self._gate[2], self._gate[3]) * (1.0 + 1e-9)
        self._blend_px2 = (0.5 * config.resolve_px) ** 2  # a blended spot's loose σ², per axis
        self._tracks = TrackStates()
        self._track_cameras: dict[int, dict[str, int]] = {}
        self._birth = Births(
            self._cameras,
            self._axis,
            self._pattern,
            config.pair_window_s,
            config.birth_gate_m,
            config.robust_loss,
            config.robust_loss_scale,
        )
        self._next_id = 1
        self.time_ns: int | None = None
        self.dropped: dict[str, int] = {"late": 0}
        self.last_association: Association | None = None

    # -- public ----------------------------------------------------------------------------

    def update(
        self,
        camera_id: str,
        timestamp_ns: int,
        spots: Sequence[Spot],
        *,
        levels_clear: bool = True,
    ) -> list[TrackEstimate]:
        """Apply one camera bracket captured at ``timestamp_ns`` (mid-exposure, shared clock).

        Returns the confirmed tracks this bracket updated, at the tracker's time. Brackets
        older than ``max_lag_s`` behind the newest are dropped (counted in ``dropped``).
        ``levels_clear``: False when a drive-level switch may fall inside the bracket, whose
        spots' level ranges are then left out (the pixels still count).
        """
        camera = self._cameras.get(camera_id)
        if camera is None:
            raise FusionError(f"tracker: unknown camera {camera_id!r}")
        timestamp_ns = int(timestamp_ns)
        measured = self._measurements(camera_id, spots, levels_clear)
        if self.time_ns is None:
            self.time_ns = timestamp_ns
        lag_s = (self.time_ns - timestamp_ns) * 1e-9
        if lag_s > self.config.max_lag_s:
            self.dropped["late"] += 1
            self.last_association = Association(camera_id, timestamp_ns, (), (), (), ())
            return []
        died = self._expire(max(timestamp_ns, self.time_ns))
        retro_s = max(lag_s, 0.0)
        if lag_s < 0:
            self._tracks.predict(-lag_s, self._q)
            self.time_ns = timestamp_ns
        tracks = self._tracks
        bracket = _Bracket(camera, timestamp_ns, retro_s, measured)
        rows: list[int] = []
        expected: tuple[int, ...] = ()
        seen: list[int] = []
        n_tracks = tracks.ids.size
        if n_tracks:
            S, visible = self._predict_measurements(bracket)
            if measured and levels_clear and any(spot.level_ranges for spot in spots):
                self._pick_levels(bracket, spots, S, visible)
            if measured:
                rows = self._assign_all(bracket, S)
                if rows and self._height_prior is not None:
                    self._hold_height(rows)
            ids, unresolved = tracks.ids.tolist(), bracket.unresolved
            taken = set(rows)
            expected = tuple(
                ids[t]
                for t in range(n_tracks)
                if visible[t] and not unresolved[t] and t not in taken
            )
            seen = [ids[t] for t in rows if not unresolved[t]]
        all_confirmed = self._all_confirmed
        if all_confirmed and len(rows) == n_tracks:
            result = self._estimates(self.time_ns, slice(None))
        else:
            confirmed = tracks.confirmed.tolist()
            result = self._estimates(self.time_ns, [t for t in rows if confirmed[t]])
        # Rows are this association's: read before births and pruning renumber them.
        levels = ()
        if bracket.level_spots:
            unresolved = bracket.unresolved
            levels = tuple(
                entry
                for row, spot in bracket.taken.items()
                if not unresolved[row]
                and (entry := bracket.level_spots.get(spot)) is not None
                and entry[0] == int(tracks.ids[row])
            )
        ranges = tuple(
            (int(tracks.ids[row]), r)
            for row, k in bracket.taken.items()
            if not bracket.unresolved[row]
            and (r := _used_range(spots[k], bracket.spots[k])) is not None
        )
        born = self._births(bracket)
        if born or not all_confirmed:
            died += self._prune_duplicates()
        self.last_association = Association(
            camera_id, timestamp_ns, tuple(seen), expected, tuple(born), tuple(died), levels, ranges
        )
        return result

    def estimates(
        self, now_ns: int | None = None, *, include_tentative: bool = False
    ) -> list[TrackEstimate]:
        """Live tracks predicted to ``now_ns`` (default: the tracker's time), confirmed ones
        unless ``include_tentative``. Tracks past their timeout at ``now_ns`` are left out."""
        if self.time_ns is None:
            return []
        now_ns = self.time_ns if now_ns is None else int(now_ns)
        tracks = self._tracks
        alive = (now_ns - tracks.last_ns) * 1e-9 <= self.config.track_timeout_s
        if not include_tentative:
            alive &= tracks.confirmed
        return self._estimates(now_ns, np.nonzero(alive)[0].tolist())

    # -- steps -----------------------------------------------------------------------------

    def _measurements(
        self, camera_id: str, spots: Sequence[Spot], levels_clear: bool = True
    ) -> list[tuple[float, float, float, float, float, float, bool]]:
        """Spots -> rows (u px, v px, range m, the three variances, whether ranged). A spot
        with level ranges offers one range wide enough for every level (or none when a
        level switch may fall inside the bracket)."""
        ignored = self.config.range_ignored_flags
        rows = []
        isfinite = math.isfinite
        for spot in spots:
            u, v = spot.pixel_px.tolist()  # Python floats: numpy scalars are slow one by one
            sigma, r, sigma_r = float(spot.sigma_px), spot.range_m, spot.sigma_range_m
            if spot.level_ranges:
                r, sigma_r = _any_level(spot.level_ranges) if levels_clear else (None, None)
            ok = isfinite(u) and isfinite(v) and isfinite(sigma) and sigma > 0
            if r is None or sigma_r is None or (spot.flags and not ignored.isdisjoint(spot.flags)):
                rows.append((u, v, 0.0, sigma * sigma, sigma * sigma, _UNRANGED_VARIANCE, False))
            else:
                ok = ok and isfinite(r) and isfinite(sigma_r) and r > 0 and sigma_r > 0
                r, sigma_r = float(r), float(sigma_r)
                rows.append((u, v, r, sigma * sigma, sigma * sigma, sigma_r * sigma_r, True))
            if not ok:
                raise FusionError(
                    f"tracker: camera {camera_id!r} spot {len(rows) - 1} has a non-finite or "
                    "non-positive pixel, sigma or range"
                )
        return rows

    def _pick_levels(
        self, bracket: _Bracket, spots: Sequence[Spot], S: np.ndarray, visible: list[bool]
    ) -> None:
        """Choose the range each spot with level ranges offers (see the module notes) and
        note, per such spot, its nearest track and what the spot says of that track's level
        (``bracket.level_spots``)."""
        tracks, predicted, unresolved = self._tracks, bracket.h, bracket.unresolved
        candidates = [t for t in range(tracks.ids.size) if visible[t] and not unresolved[t]]
        if not candidates:
            return
        ids = tracks.ids.tolist()
        S_rows = S.reshape(-1, 9).tolist()
        known = (
            list(self._level_of(tracks.ids, bracket.timestamp_ns))
            if self._level_of is not None
            else [None] * len(ids)
        )
        gate2, sigmas2 = self._gate[2], self.config.level_sigmas**2
        ignored = self.config.range_ignored_flags
        for k, spot in enumerate(spots):
            levels = spot.level_ranges
            if len(levels) < 2 or (spot.flags and not ignored.isdisjoint(spot.flags)):
                continue
            zu, zv, _, ru, rv, _, _ = bracket.spots[k]
            best, best_d2 = -1, gate2
            for t in candidates:
                s00, s01, _, _, s11, _, _, _, _ = S_rows[t]
                a, b, d = s00 + ru, s01, s11 + rv
                det = a * d - b * b
                x, y = zu - predicted[t][0], zv - predicted[t][1]
                d2 = (d * x * x - 2.0 * b * x * y + a * y * y) / det if det > 0 else math.inf
                if d2 < best_d2:
                    best, best_d2 = t, d2
            if best < 0:
                continue
            level, decided = known[best], -1
            first, second = levels[0], levels[1]
            if level is None and first is not None and second is not None:
                hr, var_pred = predicted[best][2], S_rows[best][8]
                var = max(first[1], second[1]) ** 2 + var_pred
                if (first[0] - second[0]) ** 2 > sigmas2 * var:
                    decided = level = 0 if abs(first[0] - hr) <= abs(second[0] - hr) else 1
            chosen = levels[level] if level is not None and level < len(levels) else None
            if chosen is not None:
                r, sigma_r = chosen
                row = bracket.spots[k]
                bracket.spots[k] = (row[0], row[1], r, row[3], row[4], sigma_r * sigma_r, True)
            if first is not None and second is not None:
                bracket.level_spots[k] = (
                    ids[best],
                    decided,
                    math.log(first[0]),
                    math.log(first[0] / second[0]),
                )

    def _expire(self, now_ns: int) -> list[int]:
        tracks = self._tracks
        if now_ns - self._oldest_ns <= self._timeout_ns or not tracks.ids.size:
            return []
        self._oldest_ns = int(tracks.last_ns.min())  # last updates only grow: a lower bound
        if now_ns - self._oldest_ns <= self._timeout_ns:
            return []
        dead = now_ns - tracks.last_ns > self._timeout_ns
        return self._remove(dead)

    def _remove(self, gone: np.ndarray) -> list[int]:
        """Remove the tracks where ``gone`` (T,) is True; returns their ids."""
        tracks = self._tracks
        died = tracks.ids[gone].tolist()
        tracks.keep(~gone)
        self._all_confirmed = bool(tracks.confirmed.all())
        for track_id in died:
            self._track_cameras.pop(track_id, None)
        return died

    def _predict_measurements(self, bracket: _Bracket) -> tuple[np.ndarray, list[bool]]:
        """Fill the bracket's predictions (``h``, ``J``, ``HP``) for every track; returns
        the innovation covariances without measurement noise S (T, 3, 3) and visibility (T).

        A late bracket measures the retrodicted position p − Δ·v, so H = [J, −Δ·J], and the
        process noise over Δ adds to S."""
        tracks, retro_s = self._tracks, bracket.retro_s
        position = tracks.x[:, :3]
        if retro_s > 0:
            position = position - retro_s * tracks.x[:, 3:]
        bracket.h, J, visible = measure_rows(bracket.camera, position, self._axis, self._pattern)
        bracket.unresolved = _blended(
            bracket.h, visible, self.config.resolve_px, bracket.spots, self.config.separated_px
        )
        bracket.J = J
        bracket.HP = _times_covariance(J, tracks.P, retro_s)
        S = _innovation(bracket.HP, J, retro_s)
        if retro_s > 0:
            noise = self._q(retro_s)[None]
            S = S + _innovation(_times_covariance(J, noise, retro_s), J, retro_s)
        return S, visible

    def _assign_all(self, bracket: _Bracket, S: np.ndarray) -> list[int]:
        """Associate the bracket's spots and update the tracks that take one, in up to three
        passes; returns the updated rows. The later passes run only for spots left over:
        1. pixel and range together, every track;
        2. pixel alone, tracks not yet updated: a spot whose range alone is off (a
           reflection, a partly hidden IRED) still updates its track, without its range;
        3. pixel alone with the process noise of a manoeuvre (``manoeuvre_accel_m_s2`` over
           ``manoeuvre_window_s``) added, confirmed tracks not yet updated: a robot that
           brakes or turns hard keeps its track instead of spawning a new one.
        """
        tracks = self._tracks
        everyone = list(range(tracks.ids.size))
        updated = self._assign(bracket, everyone, S, with_range=True)
        if bracket.left:
            done = set(updated)
            rest = [t for t in everyone if t not in done]
            if rest:
                updated = updated + self._assign(bracket, rest, S[rest], with_range=False)
        if bracket.left:
            done = set(updated)
            confirmed = tracks.confirmed.tolist()
            rest = [t for t in everyone if confirmed[t] and t not in done]
            if rest:
                updated = updated + self._assign_manoeuvring(bracket, rest)
        return updated

    def _assign(
        self,
        bracket: _Bracket,
        rows: list[int],
        S: np.ndarray,
        with_range: bool,
        HP: np.ndarray | None = None,
    ) -> list[int]:
        """Associate the still unassigned spots to tracks ``rows`` (whose innovation
        covariances without measurement noise are ``S`` and, if not the bracket's, H·P
        ``HP``) and update the tracks that take one; marks those spots and returns the
        updated rows."""
        tracks = self._tracks
        n_tracks = tracks.ids.size
        first = with_range and len(rows) == n_tracks
        if first:  # every spot and every track
            cols = list(range(len(bracket.spots)))
        else:
            cols = [k for k, free in enumerate(bracket.unassigned) if free]
        near, pairs = None, len(rows) * len(cols)
        if pairs > _SCALAR_MAX_PAIRS:
            near, pairs = self._near_pairs(bracket, rows, S, cols)
        if pairs <= _SCALAR_MAX_PAIRS:
            picked_local, spots, S_inv, nu = self._associate_scalar(
                bracket, rows, S, cols, with_range, tracks.ids if first else tracks.ids[rows], near
            )
        else:
            picked_local, spots, S_inv, nu = self._associate_arrays(
                bracket, rows, S, cols, with_range
            )
        if not picked_local:
            return []
        picked = [rows[t] for t in picked_local]
        # Every track updated (the usual bracket): plain slicing instead of gathering.
        index = slice(None) if len(picked) == n_tracks else np.array(picked, dtype=np.int64)
        HP = bracket.HP[index] if HP is None else HP[picked_local]
        ranged = [
            with_range and bracket.spots[cols[k]][6] and not bracket.unresolved[t]
            for t, k in zip(picked, spots, strict=True)
        ]
        along = self._lone_bearings(bracket, picked, ranged)
        blended = [bracket.unresolved[t] for t in picked]
        if any(blended):
            S_inv = self._without_blends_known_better(S, picked_local, blended, S_inv)
        self._correct(
            index,
            HP,
            S_inv,
            nu,
            bracket.camera.model.id,
            bracket.timestamp_ns,
            blended,
        )
        if along:
            self._keep_along_rays(bracket, *along)
        for t, k in zip(picked, spots, strict=True):
            bracket.unassigned[cols[k]] = False
            bracket.taken[t] = cols[k]
        bracket.left -= len(spots)
        return picked

    def _without_blends_known_better(
        self, S: np.ndarray, picked_local: list[int], blended: list[bool], S_inv: np.ndarray
    ) -> np.ndarray:
        """``S_inv`` with the updates from a blended spot left out (zero gain) for tracks whose
        predicted pixel is already known to within the blend's loose σ (``resolve_px``/2): a
        blend's centroid lies somewhere between the IREDs that make it, so at frame rate its
        updates would pull both tracks toward their midpoint; the track then coasts, still
        seen, until the cameras part them or its own uncertainty outgrows the blend's."""
        loose = self._blend_px2
        skip = [
            k
            for k, (t, b) in enumerate(zip(picked_local, blended, strict=True))
            if b and max(S[t, 0, 0], S[t, 1, 1]) < loose
        ]
        if not skip:
            return S_inv
        S_inv = S_inv.copy()
        S_inv[skip] = 0.0
        return S_inv

    def _associate_arrays(self, bracket, rows, S, cols, with_range):
        """:meth:`_associate` on the bracket's spots ``cols`` and tracks ``rows`` (lists);
        returns the picked pairs' local track and spot indices as lists."""
        z, variance, ranged = bracket.arrays()
        ids, h = self._tracks.ids[rows], bracket.h_array()[rows]
        z, variance, ranged = z[cols], variance[cols], ranged[cols]
        if not with_range:
            variance = variance.copy()
            variance[:, 2] = _UNRANGED_VARIANCE
            ranged = np.zeros_like(ranged)
        unresolved = np.array(bracket.unresolved, dtype=bool)[rows]
        picked, spots, S_inv, nu = self._associate(
            ids, bracket.timestamp_ns, h, S, z, variance, ranged, unresolved
        )
        return picked.tolist(), spots.tolist(), S_inv, nu

    def _assign_manoeuvring(self, bracket: _Bracket, rows: list[int]) -> list[int]:
        """Pass 3 of ``_assign_all``: tracks that take a spot keep the inflated covariance."""
        tracks, retro_s = self._tracks, bracket.retro_s
        saved = tracks.P[rows].copy()
        P = saved + self._manoeuvre_noise
        J = bracket.J[rows]
        HP = _times_covariance(J, P, retro_s)
        S = _innovation(HP, J, retro_s)
        if retro_s > 0:
            noise = self._q(retro_s)[None]
            S = S + _innovation(_times_covariance(J, noise, retro_s), J, retro_s)
        tracks.P[rows] = P
        picked = self._assign(bracket, rows, S, with_range=False, HP=HP)
        taken = set(picked)
        untouched = [k for k, t in enumerate(rows) if t not in taken]
        if untouched:
            tracks.P[[rows[k] for k in untouched]] = saved[untouched]
        return picked

    def _associate(self, track_ids, timestamp_ns, h, S, z, variance, ranged, unresolved):
        """Gate and assign spots to tracks. Returns track rows, spot columns and, per pair,
        the inverse innovation covariance (k, 3, 3) and the innovation (k, 3). Pairs with an
        ``unresolved`` track (T,) take the blended spot's loose pixel and no range.

        Each pair's innovation covariance S + diag(R) is symmetric 3 × 3: its adjugate and
        determinant are formed entry by entry over all pairs at once (a stacked LAPACK
        inverse of these tiny matrices costs several times more), and the inverse is built
        only for the pairs picked. A room's few tracks and spots go through
        :meth:`_associate_scalar` instead, the same in plain floats (numpy's per-call cost
        dominates arrays this small)."""
        nu = z[None, :, :] - h[:, None, :]
        nu[..., 2] *= ranged
        n_tracks = h.shape[0]
        if unresolved.any():
            R = np.repeat(variance[None], n_tracks, axis=0)  # (T, S, 3)
            loose = self._blend_px2
            R[unresolved, :, :2] = np.maximum(R[unresolved, :, :2], loose)
            R[unresolved, :, 2] = _UNRANGED_VARIANCE
            nu[unresolved, :, 2] = 0.0
            pair_ranged = ranged[None, :] & ~unresolved[:, None]
        else:
            R = np.broadcast_to(variance[None], (n_tracks, *variance.shape))
            pair_ranged = ranged[None, :]
        flat = S.reshape(n_tracks, 9)
        a = flat[:, 0:1] + R[..., 0]
        d = flat[:, 4:5] + R[..., 1]
        f = flat[:, 8:9] + R[..., 2]
        b, c, e = flat[:, 1], flat[:, 2], flat[:, 5]  # (T,): the same for every spot
        i00, i01, i02, i11, i12, i22, det = _adjugate3(a, b[:, None], c[:, None], d, e[:, None], f)
        x, y, w = nu[..., 0], nu[..., 1], nu[..., 2]
        q = (
            i00 * x * x
            + i11 * y * y
            + i22 * w * w
            + 2.0 * (i01 * x * y + i02 * x * w + i12 * y * w)
        )
        d2 = q / np.where(det > 0, det, np.nan)  # NaN, outside every gate, where not definite
        allowed = d2 < np.where(pair_ranged, self._gate[3], self._gate[2])
        if self._known_off is not None:
            off = np.asarray(self._known_off(track_ids, timestamp_ns), dtype=bool)
            allowed &= ~off[:, None]
        if not allowed.any():
            return _NO_ROWS, _NO_ROWS, None, None
        rows, cols = np.nonzero(allowed)
        if len(set(rows.tolist())) == rows.size == len(set(cols.tolist())):
            pass  # disjoint gates: nothing to choose
        else:
            rows, cols = _best_pairs(det, d2, allowed, pair_ranged)
        S_inv = _from_adjugate(*(x[rows, cols] for x in (i00, i01, i02, i11, i12, i22, det)))
        if self._weight is not None and float(d2[rows, cols].max()) > self._loss_scale2:
            weight = self._weight(d2[rows, cols] / self._loss_scale2)
            loose = weight < 1.0
            if loose.any():
                k, s = rows[loose], cols[loose]
                grow = (1.0 / weight[loose] - 1.0)[:, None] * R[k, s]  # (n, 3)
                S_inv[loose] = _inverse3(
                    a[k, s] + grow[:, 0], b[k], c[k], d[k, s] + grow[:, 1], e[k],
                    f[k, s] + grow[:, 2],
                )  # fmt: skip
        return rows, cols, S_inv, nu[rows, cols]

    def _near_pairs(self, bracket, rows, S, cols) -> tuple[dict[int, list[int]], int]:
        """The pairs of tracks ``rows`` and spots ``cols`` (lists) that may lie inside a gate,
        as local track index -> local spot indices, and how many: the others are so far
        apart in pixels that they cannot. A pair's χ² (pixel and range) is at least its pixel
        part's, which is at least |Δpixel|² over the trace of the pixel block of S + R (the
        block's largest eigenvalue is at most its trace), so a pair with |Δpixel|² ≥ gate ·
        trace (the wider gate, an unresolved track's loose pixel variance on both axes, a
        margin for rounding) is outside every gate. In a hall most pairs are, and are never
        looked at again."""
        z, variance, _ = bracket.arrays()
        h = bracket.h_array()
        all_rows, all_cols = len(rows) == h.shape[0], len(cols) == z.shape[0]
        if not all_rows:
            h = h[rows]  # (S is already the rows')
        if not all_cols:
            z, variance = z[cols], variance[cols]
        du = z[None, :, 0] - h[:, 0, None]
        dv = z[None, :, 1] - h[:, 1, None]
        trace = (variance[:, 0] + variance[:, 1])[None, :] + (S[:, 0, 0] + S[:, 1, 1])[:, None]
        unresolved = np.array(bracket.unresolved, dtype=bool)
        if unresolved.any():
            loose = 2 * self._blend_px2
            trace = (
                trace + np.where(unresolved if all_rows else unresolved[rows], loose, 0.0)[:, None]
            )
        t, k = np.nonzero(du * du + dv * dv < self._far * trace)
        near: dict[int, list[int]] = {}
        for track, spot in zip(t.tolist(), k.tolist(), strict=True):
            near.setdefault(track, []).append(spot)
        return near, t.size

    def _associate_scalar(self, bracket, rows, S, cols, with_range, track_ids, near=None):
        """:meth:`_associate` for a few pairs, in plain floats: the bracket's spots ``cols``
        and tracks ``rows`` (lists, ``track_ids`` their ids), without the spots' ranges
        unless ``with_range``; ``near``: only these pairs, local track index -> local spot
        indices (None: every pair; see :meth:`_near_pairs`). The innovation covariance of
        each pair is S + diag(R), inverted in closed form (it is symmetric 3 × 3). Returns
        the picked pairs' local track and spot indices as lists."""
        n_tracks, n_spots = len(rows), len(cols)
        loose = self._blend_px2
        S_rows = S.reshape(n_tracks, 9).tolist()
        predicted, unresolved = bracket.h, bracket.unresolved
        spot_rows = [bracket.spots[k] for k in cols]
        off = (
            np.asarray(self._known_off(track_ids, bracket.timestamp_ns), dtype=bool).tolist()
            if self._known_off is not None
            else [False] * n_tracks
        )
        gate2, gate3 = self._gate[2], self._gate[3]
        far = self._far
        pairs = {}  # (t, s) -> (d2, inverse entries a..f, det, innovation, R, ranged)
        every_spot = range(n_spots)
        for t in range(n_tracks) if near is None else near:
            if off[t]:
                continue
            s00, s01, s02, _, s11, s12, _, _, s22 = S_rows[t]
            hu, hv, hr = predicted[rows[t]]
            blended = unresolved[rows[t]]
            for k in every_spot if near is None else near[t]:
                zu, zv, zr, ru, rv, rr, pair_ranged = spot_rows[k]
                if not with_range:
                    rr, pair_ranged = _UNRANGED_VARIANCE, False
                if blended:
                    ru, rv, rr, pair_ranged = (
                        max(ru, loose),
                        max(rv, loose),
                        _UNRANGED_VARIANCE,
                        False,
                    )
                x, y = zu - hu, zv - hv
                if x * x + y * y >= far * (s00 + ru + s11 + rv):
                    continue  # outside every gate (see _near_pairs)
                w = zr - hr if pair_ranged else 0.0
                ia, ib, ic, idd, ie, iff, det = _adjugate3(
                    s00 + ru, s01, s02, s11 + rv, s12, s22 + rr
                )
                if not det > 0:
                    continue
                q = ia * x * x + idd * y * y + iff * w * w
                q = (q + 2.0 * (ib * x * y + ic * x * w + ie * y * w)) / det
                if q < (gate3 if pair_ranged else gate2):
                    pairs[t, k] = (q, (ia, ib, ic, idd, ie, iff), det, (x, y, w), (ru, rv, rr),
                                   pair_ranged)  # fmt: skip
        if not pairs:
            return [], [], None, None
        keys = list(pairs)
        track_rows = [t for t, _ in keys]
        spot_cols = [k for _, k in keys]
        if len(set(track_rows)) != len(keys) or len(set(spot_cols)) != len(keys):
            cost = np.full((n_tracks, n_spots), 1e9)
            for (t, k), (q, _, det, _, _, pair_ranged) in pairs.items():
                cost[t, k] = q + math.log(det) - (0.0 if pair_ranged else _LOG_UNRANGED)
            picked_rows, picked_cols = linear_sum_assignment(cost)
            keys = [(t, k) for t, k in zip(picked_rows.tolist(), picked_cols.tolist(), strict=True)
                    if (t, k) in pairs]  # fmt: skip
        inverses, innovations = [], []
        for key in keys:
            q, (ia, ib, ic, idd, ie, iff), det, nu, R, _ = pairs[key]
            if self._weight is not None and q > self._loss_scale2:
                grow = 1.0 / float(self._weight(np.array(q / self._loss_scale2))) - 1.0
                t, k = key
                s00, s01, s02, _, s11, s12, _, _, s22 = S_rows[t]
                ia, ib, ic, idd, ie, iff, det = _adjugate3(
                    s00 + R[0] * (1 + grow), s01, s02, s11 + R[1] * (1 + grow), s12,
                    s22 + R[2] * (1 + grow),
                )  # fmt: skip
            ia, ib, ic, idd, ie, iff = ia / det, ib / det, ic / det, idd / det, ie / det, iff / det
            inverses.append((ia, ib, ic, ib, idd, ie, ic, ie, iff))
            innovations.append(nu)
        picked = [t for t, _ in keys]
        spots = [k for _, k in keys]
        return picked, spots, np.array(inverses).reshape(-1, 3, 3), np.array(innovations)

    def _correct(
        self, rows, HP, S_inv, nu, camera_id: str, timestamp_ns: int, blended: list[bool]
    ) -> None:
        """Kalman update of tracks ``rows`` (index array, or a slice of all in order) with
        innovations ``nu`` (k, 3) whose inverse covariances are ``S_inv`` (k, 3, 3); ``HP``
        (k, 3, 6) is the measurement Jacobian times the tracks' covariance. ``blended`` (k):
        the updates from a blended spot, which do not make the camera one of the track's."""
        tracks = self._tracks
        gain = HP.transpose(0, 2, 1) @ S_inv
        tracks.x[rows] += (gain @ nu[:, :, None])[:, :, 0]
        P = tracks.P[rows] - gain @ HP
        P += P.transpose(0, 2, 1)
        P *= 0.5
        tracks.P[rows] = P
        tracks.hits[rows] += 1
        if not self._all_confirmed:
            tracks.confirmed[rows] |= tracks.hits[rows] >= self.config.confirm_updates
            self._all_confirmed = bool(tracks.confirmed.all())
        if timestamp_ns >= self.time_ns:
            tracks.last_ns[rows] = timestamp_ns
        else:  # a late bracket: never move the last update back
            tracks.last_ns[rows] = np.maximum(tracks.last_ns[rows], timestamp_ns)
        track_cameras = self._track_cameras
        for track_id, loose in zip(tracks.ids[rows].tolist(), blended, strict=True):
            if loose:
                continue
            cameras = track_cameras[track_id]
            new = camera_id not in cameras
            cameras[camera_id] = max(timestamp_ns, cameras.get(camera_id, timestamp_ns))
            if new:  # kept in camera order, as estimates name them
                track_cameras[track_id] = dict(sorted(cameras.items()))

    def _lone_bearings(
        self, bracket: _Bracket, picked: list[int], ranged: list[bool]
    ) -> tuple[list[int], np.ndarray] | None:
        """The rows of ``picked`` about to take a pixel without a range from this camera while
        no other camera updated them within ``camera_window_s``, with their position
        variance along their ray from this camera before the update; None when there are
        none (see :meth:`_keep_along_rays`)."""
        camera_id, now_ns = bracket.camera.model.id, bracket.timestamp_ns
        horizon, track_cameras = self._camera_window_ns, self._track_cameras
        ids = self._tracks.ids
        lone = [
            t
            for t, with_range in zip(picked, ranged, strict=True)
            if not with_range
            and all(
                c == camera_id or now_ns - seen_ns > horizon
                for c, seen_ns in track_cameras[int(ids[t])].items()
            )
        ]
        if not lone:
            return None
        rays = self._rays_to(bracket, lone)
        P = self._tracks.P[lone, :3, :3]
        return lone, np.einsum("ki,kij,kj->k", rays, P, rays)

    def _rays_to(self, bracket: _Bracket, rows: list[int]) -> np.ndarray:
        """(k, 3) unit rays from the bracket's camera to tracks ``rows``."""
        offset = self._tracks.x[rows, :3] - bracket.camera.centre_m
        return offset / np.linalg.norm(offset, axis=1, keepdims=True)

    def _keep_along_rays(self, bracket: _Bracket, rows: list[int], before: np.ndarray) -> None:
        """A pixel says nothing along its own ray: after a rangeless update of tracks only
        this camera sees (:meth:`_lone_bearings`), their position variance along the ray is
        restored to ``before`` (k,) where the update shrank it. The filter's linearisation
        would otherwise read a distance from a track's own sideways motion between frames
        (a one-camera track's range σ fell from 1.1 m to 0.14 m in one rangeless frame), and
        such a track's distance must rest on its radiometric ranges alone."""
        rays = self._rays_to(bracket, rows)
        P = self._tracks.P[rows]
        after = np.einsum("ki,kij,kj->k", rays, P[:, :3, :3], rays)
        lost = np.clip(before - after, 0.0, None)
        if not lost.any():
            return
        P[:, :3, :3] += lost[:, None, None] * rays[:, :, None] * rays[:, None, :]
        self._tracks.P[rows] = P

    def _hold_height(self, rows: list[int]) -> None:
        """Pull tracks ``rows`` whose height σ exceeds ``height_prior_sigma_m`` back to their prior
        height: a scalar update on z whose variance leaves exactly that σ. The prior is not
        applied again and again as if new each bracket, so it never makes a track surer of its
        height than the prior itself is. Tracks already within that σ (most, most of the
        time) are passed over before their priors are looked up."""
        tracks = self._tracks
        sigma2 = self.config.height_prior_sigma_m**2
        limit = sigma2 * 1.0001
        Pzz = tracks.P[rows, 2, 2].tolist()
        loose = [t for t, pzz in zip(rows, Pzz, strict=True) if pzz > limit]
        if not loose:
            return
        rows = np.array(loose, dtype=np.int64)
        prior = np.asarray(self._height_prior(tracks.ids[rows]), dtype=np.float64)
        apply = np.isfinite(prior)
        if not apply.any():
            return
        rows, prior = rows[apply], prior[apply]
        Pzz = tracks.P[rows, 2, 2]
        r = Pzz * sigma2 / (Pzz - sigma2)
        column = tracks.P[rows, :, 2]  # (k, 6): P·Hᵀ for H = e_z
        gain = column / (Pzz + r)[:, None]
        tracks.x[rows] += gain * (prior - tracks.x[rows, 2])[:, None]
        P = tracks.P[rows] - gain[:, :, None] * column[:, None, :]
        tracks.P[rows] = 0.5 * (P + P.transpose(0, 2, 1))

    def _births(self, bracket: _Bracket) -> list[int]:
        """New tentative tracks from the unassigned spots; returns their ids."""
        if not bracket.left:
            return []
        idx = [k for k, free in enumerate(bracket.unassigned) if free]
        z, variance, ranged = bracket.arrays()
        starts = self._birth.from_spots(
            bracket.camera, bracket.timestamp_ns, z[idx], variance[idx], ranged[idx]
        )
        return [
            self._spawn(
                position, cov, bracket.camera.model.id, bracket.timestamp_ns, bracket.retro_s
            )
            for position, cov in starts
        ]

    def _spawn(self, position, cov, camera_id, timestamp_ns, retro_s) -> int:
        inflation = self.config.birth_inflation**2
        sigma_v2 = self.config.birth_velocity_sigma_m_s**2
        P = np.zeros((6, 6))
        P[:3, :3] = cov * inflation + np.eye(3) * sigma_v2 * retro_s**2
        P[3:, 3:] = np.eye(3) * sigma_v2
        x = np.concatenate([position, np.zeros(3)])
        track_id = self._next_id
        self._next_id += 1
        self._tracks.add(track_id, x, P, timestamp_ns, self.config.confirm_updates <= 1)
        self._oldest_ns = min(self._oldest_ns, timestamp_ns)
        self._all_confirmed = self._all_confirmed and self.config.confirm_updates <= 1
        self._track_cameras[track_id] = {camera_id: timestamp_ns}
        return track_id

    def _prune_duplicates(self) -> list[int]:
        """Remove tentative tracks statistically identical to an older track."""
        tracks = self._tracks
        tentative = np.nonzero(~tracks.confirmed)[0]
        if not tentative.size or tracks.ids.size < 2:
            return []
        drop = np.zeros(tracks.ids.size, dtype=bool)
        for i in tentative:
            older = np.nonzero((tracks.ids < tracks.ids[i]) & ~drop)[0]
            if not older.size:
                continue
            delta = tracks.x[older, :3] - tracks.x[i, :3]
            S = tracks.P[older, :3, :3] + tracks.P[i, :3, :3]
            d2 = (delta[:, None, :] @ np.linalg.solve(S, delta[:, :, None]))[:, 0, 0]
            drop[i] = bool(np.any(d2 < self._duplicate))
        if not np.any(drop):
            return []
        return self._remove(drop)

    def _estimates(self, now_ns: int, rows: list[int] | slice) -> list[TrackEstimate]:
        """Estimates of track ``rows`` (index list or slice) predicted to ``now_ns``."""
        tracks = self._tracks
        if not (tracks.ids.size if isinstance(rows, slice) else rows):
            return []
        dt_s = (now_ns - self.time_ns) * 1e-9
        x, P = tracks.x[rows], tracks.P[rows]
        if isinstance(rows, slice):  # views: the estimates must not change with the tracks
            x, P = x.copy(), P.copy()
        if dt_s != 0:
            F = transition(dt_s)
            x = x @ F.T
            P = F @ P @ F.T + (self._q(dt_s) if dt_s > 0 else 0.0)
        horizon = self._camera_window_ns
        out = []
        columns = zip(
            tracks.ids[rows].tolist(),
            tracks.confirmed[rows].tolist(),
            tracks.hits[rows].tolist(),
            tracks.last_ns[rows].tolist(),
            strict=True,
        )
        for k, (track_id, confirmed, hits, last_ns) in enumerate(columns):
            cams = self._track_cameras[track_id]  # in camera order
            if cams and now_ns - min(cams.values()) <= horizon:
                cameras = tuple(cams)
            else:
                cameras = tuple(c for c, t in cams.items() if now_ns - t <= horizon)
            out.append(
                TrackEstimate(
                    track_id,
                    now_ns,
                    x[k, :3],
                    x[k, 3:],
                    P[k, :3, :3],
                    P[k, 3:, 3:],
                    confirmed,
                    hits,
                    last_ns,
                    cameras,
                )
            )
        return out


def _used_range(spot: Spot, row: tuple) -> float | None:
    """The radiometric range (m) a measurement row offered, if it was the spot's own range or
    one level's (not the wide range covering every level, nor an ignored one)."""
    if not row[6]:
        return None
    if not spot.level_ranges:
        return row[2]
    valid = [lr[0] for lr in spot.level_ranges if lr is not None]
    return row[2] if len(valid) > 1 and row[2] in valid else None


def _any_level(
    levels: Sequence[tuple[float, float] | None],
) -> tuple[float, float] | tuple[None, None]:
    """One range (m) and σ covering every level's: the middle of their ranges, its σ the
    largest of theirs and half their spread together (None, None: no level has one)."""
    valid = [lr for lr in levels if lr is not None]
    if not valid:
        return None, None
    ranges = [r for r, _ in valid]
    half = 0.5 * (max(ranges) - min(ranges))
    sigma = max(s for _, s in valid)
    return 0.5 * (max(ranges) + min(ranges)), math.sqrt(sigma * sigma + half * half)


def _adjugate3(a: float, b: float, c: float, d: float, e: float, f: float) -> tuple:
    """The symmetric 3 × 3 matrix [[a, b, c], [b, d, e], [c, e, f]]'s adjugate, as its six
    distinct entries (rows 00, 01, 02, 11, 12, 22), and its determinant: the inverse is the
    adjugate over the determinant."""
    i00, i01, i02 = d * f - e * e, c * e - b * f, b * e - c * d
    return i00, i01, i02, a * f - c * c, b * c - a * e, a * d - b * b, a * i00 + b * i01 + c * i02


def _best_pairs(det, d2, allowed, ranged) -> tuple[np.ndarray, np.ndarray]:
    """Optimal one-to-one assignment within the gates, cost d² + ln|S| (``det`` (T, S) the
    pairs' |S|): the log-determinant penalises loose tracks (tentative, long coasting) against
    tight ones. Rangeless spots carry the loose range variance in S, whose logarithm is taken
    back out; ``ranged`` per pair, (T, S) or (1, S)."""
    logdet = np.log(np.where(allowed, det, 1.0)) - np.where(ranged, 0.0, _LOG_UNRANGED)
    cost = np.where(allowed, d2 + logdet, 1e9)
    if cost.shape[0] == 1 or cost.shape[1] == 1:
        flat = int(cost.argmin())
        rows, cols = np.array([flat // cost.shape[1]]), np.array([flat % cost.shape[1]])
    else:
        rows, cols = linear_sum_assignment(cost)
    keep = allowed[rows, cols]
    return rows[keep], cols[keep]


def _inverse3(a, b, c, d, e, f) -> np.ndarray:
    """(n, 3, 3) inverses of the symmetric matrices [[a, b, c], [b, d, e], [c, e, f]] (each
    entry (n,)), from their adjugates."""
    return _from_adjugate(*_adjugate3(a, b, c, d, e, f))


def _from_adjugate(i00, i01, i02, i11, i12, i22, det) -> np.ndarray:
    """(n, 3, 3) inverses of symmetric 3 × 3 matrices from their adjugates' six distinct
    entries and determinants (each (n,))."""
    adjugate = np.stack((i00, i01, i02, i01, i11, i12, i02, i12, i22), axis=-1)
    return (adjugate / det[:, None]).reshape(-1, 3, 3)


def _times_covariance(J: np.ndarray, P: np.ndarray, retro_s: float) -> np.ndarray:
    """H·P (k, 3, 6) for H = [J, −retro_s·J] (J (k, 3, 3) w.r.t. position), P (k, 6, 6)."""
    if retro_s > 0:
        return J @ (P[:, :3, :] - retro_s * P[:, 3:, :])
    return J @ P[:, :3, :]


def _innovation(HP: np.ndarray, J: np.ndarray, retro_s: float) -> np.ndarray:
    """H·P·Hᵀ (k, 3, 3) from H·P, for H = [J, −retro_s·J]."""
    JT = J.transpose(0, 2, 1)
    if retro_s > 0:
        return (HP[:, :, :3] - retro_s * HP[:, :, 3:]) @ JT
    return HP[:, :, :3] @ JT


def _blended(
    predicted: Sequence[Sequence[float]],
    visible: Sequence[bool],
    resolve_px: float,
    spots: Sequence[Sequence[float]] = (),
    separated_px: float = math.inf,
) -> list[bool]:
    """(T) bools: visible tracks whose predicted pixel (the first two of each of the T rows
    ``predicted``) lies within ``resolve_px`` of another visible track's, unless the camera
    saw the two apart: two of ``spots`` (rows starting u, v px) within ``resolve_px`` of either
    prediction and at least ``separated_px`` from each other."""
    n = len(predicted)
    out = [False] * n
    if n < 2:
        return out
    limit = resolve_px * resolve_px
    for i in range(n):  # a room's handful of tracks: plain floats beat array set-up
        if not visible[i]:
            continue
        ui, vi = predicted[i][0], predicted[i][1]
        for j in range(i + 1, n):
            if visible[j]:
                du, dv = predicted[j][0] - ui, predicted[j][1] - vi
                if du * du + dv * dv < limit and not _seen_apart(
                    (ui, vi), predicted[j], spots, limit, separated_px
                ):
                    out[i] = out[j] = True
    return out


def _seen_apart(
    a: Sequence[float],
    b: Sequence[float],
    spots: Sequence[Sequence[float]],
    limit_px2: float,
    separated_px: float,
) -> bool:
    """Whether two of ``spots`` lie within √``limit_px2`` of pixel ``a`` or ``b`` and at
    least ``separated_px`` from each other."""
    near = [
        (s[0], s[1])
        for s in spots
        if min((s[0] - a[0]) ** 2 + (s[1] - a[1]) ** 2, (s[0] - b[0]) ** 2 + (s[1] - b[1]) ** 2)
        < limit_px2
    ]
    apart2 = separated_px * separated_px
    return any(
        (near[k][0] - near[m][0]) ** 2 + (near[k][1] - near[m][1]) ** 2 >= apart2
        for k in range(len(near))
        for m in range(k + 1, len(near))
    )
