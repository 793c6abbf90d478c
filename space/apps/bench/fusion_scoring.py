"""The fusion bench's scoring: frames with their truth fed through a fusion step, its positions
scored against the truth (errors with two or more cameras and with one, identity swaps) beside
the DLT and point-solver baselines on the same spots; the truth from the robots' trajectories,
and which cameras are live when. The figures are described in :mod:`space.apps.bench.fusion`.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from space.config import RoomConfig
from space.fusion.dlt import triangulate_dlt
from space.fusion.errors import FusionError
from space.fusion.solver import PointObservation, solve_points, stack_observations
from space.fusion.step import FusionStep
from space.geometry import CameraModel
from space.messages import Observation, Position

LABEL_PX = 3.0
BLEND_PX = 15.0  # two IREDs this close in an image make one blob (the tracker's resolve_px)
UNAMBIGUOUS_RATIO = 2.0
SWAP_MIN_ERROR_M = 0.05
INTERPOLATION_SPAN_NS = 250_000_000  # the baselines interpolate a camera's spots this far apart

TruthAt = Callable[[int], dict[str, np.ndarray]]
"""timestamp_ns -> robot id -> true IRED position (3,) m."""


@dataclass(frozen=True)
class Frame:
    """One observation with its truth: ``truth_px`` robot id -> true pixel (2,) of its IRED
    in this camera (NaN where not seen), used only to tell the baseline whose spot is whose."""

    obs: Observation
    truth_px: Mapping[str, np.ndarray]


@dataclass
class _Labelled:
    """A spot whose robot the truth names (for the DLT baseline)."""

    timestamp_ns: int
    pixel_px: np.ndarray
    sigma_px: float
    range_m: float | None
    sigma_range_m: float | None


@dataclass
class Score:
    """Accumulated errors of one run (see :mod:`space.apps.bench.fusion` for each figure)."""

    multi_sq_m2: list[float] = field(default_factory=list)
    all_sq_m2: list[float] = field(default_factory=list)
    single_rel: list[float] = field(default_factory=list)
    dlt_sq_m2: list[float] = field(default_factory=list)
    snapshot_sq_m2: list[float] = field(default_factory=list)
    dlt_interp_sq_m2: list[float] = field(default_factory=list)
    dlt_gap_s: list[float] = field(default_factory=list)
    positions: int = 0
    bound: int = 0
    swaps: int = 0
    mislabelled: int = 0
    observations: int = 0
    first_bound_s: dict[str, float] = field(default_factory=dict)
    in_view: Counter = field(default_factory=Counter)
    seen: Counter = field(default_factory=Counter)

    def to_json(self) -> dict[str, Any]:
        def rms(values: list[float]) -> float | None:
            return float(math.sqrt(np.mean(values))) if values else None

        single = (
            float(100 * math.sqrt(np.mean(np.square(self.single_rel)))) if self.single_rel else None
        )
        return {
            "rmse_multi_m": rms(self.multi_sq_m2),
            "max_multi_m": float(math.sqrt(max(self.multi_sq_m2))) if self.multi_sq_m2 else None,
            "seen_share": {r: self.seen[r] / n for r, n in sorted(self.in_view.items()) if n},
            "rmse_multi_dlt_m": rms(self.dlt_sq_m2),
            "rmse_multi_snapshot_m": rms(self.snapshot_sq_m2),
            "rmse_multi_dlt_interpolated_m": rms(self.dlt_interp_sq_m2),
            "rmse_all_bound_m": rms(self.all_sq_m2),
            "p99_all_bound_m": float(np.sqrt(np.percentile(self.all_sq_m2, 99)))
            if self.all_sq_m2
            else None,
            "rel_err_single_pct": single,
            "identity_swaps": self.swaps,
            "mislabelled_positions": self.mislabelled,
            "observations": self.observations,
            "positions": self.positions,
            "bound_positions": self.bound,
            "multi_positions": len(self.multi_sq_m2),
            "single_positions": len(self.single_rel),
            "dlt_points": len(self.dlt_sq_m2),
            "dlt_mean_gap_ms": float(1e3 * np.mean(self.dlt_gap_s)) if self.dlt_gap_s else None,
            "first_bound_s": dict(sorted(self.first_bound_s.items())),
        }


def _label_spots(frame: Frame) -> dict[str, int]:
    """Robot id -> index of its spot in the observation, where exactly one spot lies within
    LABEL_PX of the robot's true pixel."""
    out = {}
    pixels = np.array([[s.u_px, s.v_px] for s in frame.obs.spots]).reshape(-1, 2)
    for robot, true_px in frame.truth_px.items():
        if not pixels.size or not np.all(np.isfinite(true_px)):
            continue
        near = np.nonzero(np.linalg.norm(pixels - true_px, axis=1) < LABEL_PX)[0]
        if near.size == 1:
            out[robot] = int(near[0])
    return out


def _seen(frame: Frame) -> set[str]:
    """The robots whose IRED this camera imaged: a spot within LABEL_PX of its true pixel,
    or of the middle of it and another robot's within BLEND_PX (one blob of both IREDs)."""
    pixels = np.array([[s.u_px, s.v_px] for s in frame.obs.spots]).reshape(-1, 2)
    truth = {r: p for r, p in frame.truth_px.items() if np.all(np.isfinite(p))}
    seen = set()
    for robot, true_px in truth.items():
        places = [true_px] + [
            0.5 * (true_px + other)
            for name, other in truth.items()
            if name != robot and np.linalg.norm(other - true_px) < BLEND_PX
        ]
        if pixels.size and any(
            np.min(np.linalg.norm(pixels - p, axis=1)) < LABEL_PX for p in places
        ):
            seen.add(robot)
    return seen


class Scorer:
    """Feeds frames through a fusion step and scores its positions against the truth.

    ``cameras``: the estimator's camera models (DLT and solver use them too);
    ``centres_m``: each camera's true centre (for the single-camera relative error).
    """

    def __init__(
        self,
        step: Callable[[Observation], list[Position]],
        cameras: Mapping[str, CameraModel],
        centres_m: Mapping[str, np.ndarray],
        truth_at: TruthAt,
        *,
        dlt_window_s: float = 0.02,
    ) -> None:
        self.step = step
        self.cameras = dict(cameras)
        self.centres_m = {k: np.asarray(v, dtype=np.float64) for k, v in centres_m.items()}
        self.truth_at = truth_at
        self.window_ns = round(dlt_window_s * 1e9)
        self.score = Score()
        self._labelled: dict[tuple[str, str], list[_Labelled]] = {}
        self._state: dict[str, bool] = {}  # name -> last unambiguous position was mislabelled
        self._t0_ns: int | None = None

    def feed(self, frame: Frame) -> list[Position]:
        obs = frame.obs
        self._t0_ns = obs.timestamp_ns if self._t0_ns is None else self._t0_ns
        labelled, seen = _label_spots(frame), _seen(frame)
        for robot, true_px in frame.truth_px.items():
            if np.all(np.isfinite(true_px)):
                self.score.in_view[robot] += 1
                self.score.seen[robot] += robot in seen
        for robot, index in labelled.items():
            s = obs.spots[index]
            self._labelled.setdefault((robot, obs.camera), []).append(
                _Labelled(obs.timestamp_ns, np.array([s.u_px, s.v_px]), s.sigma_px,
                          s.distance_m, s.sigma_m)
            )  # fmt: skip
        positions = self.step(obs)
        self.score.observations += 1
        for pos in positions:
            self._score_position(pos)
        return positions

    def _score_position(self, pos: Position) -> None:
        score = self.score
        score.positions += 1
        if not pos.identity_bound:
            return
        score.bound += 1
        if pos.robot not in score.first_bound_s:
            score.first_bound_s[pos.robot] = (pos.timestamp_ns - self._t0_ns) / 1e9
        truth = self.truth_at(pos.timestamp_ns)
        estimate = np.asarray(pos.position_m)
        distances = {r: float(np.linalg.norm(estimate - p)) for r, p in truth.items()}
        error = distances[pos.robot]
        score.all_sq_m2.append(error * error)
        if len(pos.cameras) >= 2:  # the cameras the position says it was fused from
            score.multi_sq_m2.append(error * error)
        elif len(pos.cameras) == 1:
            range_m = float(np.linalg.norm(truth[pos.robot] - self.centres_m[pos.cameras[0]]))
            score.single_rel.append(error / range_m)
        nearest = sorted(distances, key=distances.get)
        wrong = nearest[0] != pos.robot and error > SWAP_MIN_ERROR_M
        clear = (
            len(nearest) < 2 or distances[nearest[1]] >= UNAMBIGUOUS_RATIO * distances[nearest[0]]
        )
        if wrong:
            score.mislabelled += 1
        if clear:
            if wrong and not self._state.get(pos.robot, False):
                score.swaps += 1
            self._state[pos.robot] = wrong

    def baseline(self) -> None:
        """DLT and the point solver on every labelled spot grouped with other cameras' spots
        of the same robot: DLT with each other camera's spot nearest in time (the
        observations as they are); DLT and the point solver again with each other camera's
        pixel and range interpolated to the spot's time between that camera's spots before
        and after it (the cameras are not synchronised, and a robot moves ~4 mm in 9 ms)."""
        by_robot: dict[str, dict[str, list[_Labelled]]] = {}
        self._pending: list[tuple[np.ndarray, np.ndarray, list]] = []
        for (robot, camera), spots in self._labelled.items():
            by_robot.setdefault(robot, {})[camera] = spots
        for robot, per_camera in by_robot.items():
            times = {c: [s.timestamp_ns for s in spots] for c, spots in per_camera.items()}
            for camera, spots in per_camera.items():
                for ref in spots:
                    group, gaps, paired = [(camera, ref)], [], [(camera, ref)]
                    for other, other_spots in per_camera.items():
                        if other == camera:
                            continue
                        match = _nearest(times[other], ref.timestamp_ns)
                        if match is not None:
                            gap = abs(times[other][match] - ref.timestamp_ns)
                            if gap <= self.window_ns:
                                group.append((other, other_spots[match]))
                                gaps.append(gap / 1e9)
                        between = _interpolated(times[other], other_spots, ref.timestamp_ns)
                        if between is not None:
                            paired.append((other, between))
                    if len(group) >= 2:
                        self._baseline_point(robot, ref.timestamp_ns, group, gaps)
                    if len(paired) >= 2:
                        self._interpolated_point(robot, ref.timestamp_ns, paired)
        self._solve_interpolated()

    def _baseline_point(self, robot: str, timestamp_ns: int, group, gaps) -> None:
        truth = self.truth_at(timestamp_ns)[robot]
        models = [self.cameras[c] for c, _ in group]
        try:
            dlt = triangulate_dlt(models, np.array([s.pixel_px for _, s in group]))
        except FusionError:
            return
        self.score.dlt_sq_m2.append(float(np.sum((dlt - truth) ** 2)))
        self.score.dlt_gap_s.extend(gaps)

    def _interpolated_point(self, robot: str, timestamp_ns: int, group) -> None:
        truth = self.truth_at(timestamp_ns)[robot]
        models = [self.cameras[c] for c, _ in group]
        try:
            dlt = triangulate_dlt(models, np.array([s.pixel_px for _, s in group]))
        except FusionError:
            return
        observations = [
            PointObservation(self.cameras[c], s.pixel_px, max(s.sigma_px, 1e-3)) for c, s in group
        ]
        self._pending.append((truth, dlt, observations))

    def _solve_interpolated(self) -> None:
        """The point solver on every interpolated group at once (``solve_points``: the
        solutions ``solve_point`` gives one by one); a group it cannot solve is left out of
        both baselines."""
        pending, self._pending = self._pending, []
        if not pending:
            return
        cameras = list(self.cameras.values())
        arrays = stack_observations(cameras, [observations for _, _, observations in pending])
        solutions = solve_points(cameras, arrays[0], arrays[1])
        for (truth, dlt, _), position, solved in zip(
            pending, solutions.position_m, solutions.solved, strict=True
        ):
            if solved:
                self.score.dlt_interp_sq_m2.append(float(np.sum((dlt - truth) ** 2)))
                self.score.snapshot_sq_m2.append(float(np.sum((position - truth) ** 2)))


def _interpolated(times: list[int], spots: list[_Labelled], t: int) -> _Labelled | None:
    """The spot at ``t`` interpolated linearly between the labelled spots just before and
    after it, if both exist within ``INTERPOLATION_SPAN_NS`` of each other."""
    i = bisect.bisect_left(times, t)
    if i < len(times) and times[i] == t:
        return spots[i]
    if i == 0 or i == len(times) or times[i] - times[i - 1] > INTERPOLATION_SPAN_NS:
        return None
    a, b = spots[i - 1], spots[i]
    f = (t - times[i - 1]) / (times[i] - times[i - 1])
    ranged = a.range_m is not None and b.range_m is not None
    return _Labelled(
        t,
        a.pixel_px + f * (b.pixel_px - a.pixel_px),
        max(a.sigma_px, b.sigma_px),
        a.range_m + f * (b.range_m - a.range_m) if ranged else None,
        max(a.sigma_range_m, b.sigma_range_m) if ranged else None,
    )


def _nearest(times: list[int], t: int) -> int | None:
    i = bisect.bisect_left(times, t)
    candidates = [j for j in (i - 1, i) if 0 <= j < len(times)]
    return min(candidates, key=lambda j: abs(times[j] - t)) if candidates else None


def score_frames(
    room: RoomConfig,
    cameras: Mapping[str, CameraModel],
    centres_m: Mapping[str, np.ndarray],
    truth_at: TruthAt,
    frames: Iterable[Frame],
    *,
    step: Callable[[Observation], list[Position]] | None = None,
) -> dict[str, Any]:
    """Score the room's fusion step (the node's; or ``step``) on ``frames`` in their order."""
    scorer = Scorer(step or FusionStep(room, cameras), cameras, centres_m, truth_at)
    for frame in frames:
        scorer.feed(frame)
    scorer.baseline()
    return scorer.score.to_json()


def single_windows(
    camera_ids: Sequence[str], start_s: float, single_s: float
) -> Callable[[str, float], bool]:
    """Which camera is live at time t (s, from the run's start): all before ``start_s``, then
    each camera alone for ``single_s / len(camera_ids)`` in turn."""
    each_s = single_s / len(camera_ids)

    def live(camera_id: str, t_s: float) -> bool:
        if t_s < start_s or each_s <= 0:
            return True
        k = min(int((t_s - start_s) / each_s), len(camera_ids) - 1)
        return camera_ids[k] == camera_id

    return live


def robot_truth(room: RoomConfig, offset_s: float) -> TruthAt:
    """The truth of ``room``'s robots with trajectories, at capture time minus ``offset_s``."""
    robots = [r for r in room.robots if r.trajectory is not None]

    def truth_at(timestamp_ns: int) -> dict[str, np.ndarray]:
        t_s = timestamp_ns / 1e9 - offset_s
        return {r.id: r.position_m(t_s) for r in robots}

    return truth_at
