"""``space bench fusion``: the fusion node in the simulated example room, against ground truth.

The room of ``deploy/room.example.toml`` (four corner cameras, three robots; alpha and bravo
cross twice per 20 s lap with their IREDs about 5 cm apart) is run two ways:

- **rendered** (the headline figures): simulated frames of the room's cameras (the physical
  simulator, every camera on its own clock phase, identity codes blinking) -> the camera step
  with the calibration files :func:`space.calibration.room.calibrate_room_sim` produced from other
  simulated sessions -> observations -> the fusion node's step; every camera for ``real_s``
  (60 s by default), then each alone in turn for ``real_single_s`` in all.
- **synthetic**: ``space.fusion.synthetic`` observations (projected IREDs with 0.1 px and 1 %
  range noise, identity codes blinking, unsynchronised cameras at 25 brackets/s) for
  ``duration_s`` with every camera, then ``single_s`` with one camera at a time; the fusion
  knows exactly the cameras the traffic is made with. It isolates the fusion from the camera
  chain, and its traffic feeds the throughput and latency parts.

Figures, each beside its baseline from the same run:

- ``rmse_multi_m``: 3D RMS error of the published (bound) positions of a robot that two or more
  cameras saw within the last ``seen_window_s`` (the truth says which spot is whose);
  ``rmse_multi_dlt_m``: linear (DLT) triangulation of the same observations: each
  bracket's spot of a robot with, from every other camera, that robot's spot nearest in time
  (within ``dlt_window_s``; the truth says which spot is whose, a favour to the baseline),
  scored at the bracket's time; ``rmse_multi_dlt_interpolated_m`` and ``rmse_multi_snapshot_m``:
  DLT and the point solver (pixels only: the weighted, robust triangulation) with every other
  camera's spot interpolated to the bracket's time
  from that camera's spots before and after it (stronger baselines than the observations as
  they are, since the cameras are not synchronised);
- ``rel_err_single_pct``: RMS of error / camera distance of the positions of a robot that only
  one camera saw in that window;
- ``identity_swaps``: times a bound name went to a position that is clearly another robot's;
- ``observations_per_s``: camera observations (one camera's spot of one IRED) per CPU second
  through the tracker's association and update, pinned to one core; beside it the whole node
  path (decode, fuse, name, encode) and JSON decode+encode alone;
- ``latency_p50_ms``/``latency_p99_ms``: over Zenoh on loopback (a router; the fusion node as a
  separate client process; this process a client publishing observations in real time and
  subscribing to positions): observation published -> position published, the latter the
  Zenoh timestamp the node's session gives the position's sample as it puts it (the same
  machine's clock as the observation's send time); ``latency_received_p50_ms``/``_p99_ms``:
  to the position's arrival at this process, one hop through the router further. Beside both
  a relay process that republishes each observation unchanged (the transport's floor).
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from space.apps.replay import code_period_ns
from space.config import EXAMPLE_ROOM, RoomConfig, ZenohSettings, dump_room, load_room
from space.errors import SpaceError
from space.fusion.dlt import triangulate_dlt
from space.fusion.errors import FusionError
from space.fusion.solver import PointObservation, solve_point
from space.fusion.step import FusionStep, camera_models, spots_of
from space.fusion.tracker import Tracker
from space.geometry import CameraModel
from space.messages import Observation, Position, decode, encode, fusion_status_key
from space.processes import free_port
from space.realtime import current_scheduling, realtime_priority, use_realtime_priority

SYNTHETIC_START_S = 1000.0
LABEL_PX = 3.0
UNAMBIGUOUS_RATIO = 2.0
SWAP_MIN_ERROR_M = 0.05
INTERPOLATION_SPAN_NS = 250_000_000  # the baselines interpolate a camera's spots this far apart
RELAY_HELLO = b"{}"
LATENCY_PRIORITY = 10  # SCHED_FIFO priority of the latency part's processes and sessions
TARGETS = {
    "rmse_multi_m": 0.005,
    "rel_err_single_pct": 1.5,
    "identity_swaps": 0,
    "observations_per_s": 20_000,
    "latency_p99_ms": 2.0,
}

TruthAt = Callable[[int], dict[str, np.ndarray]]
"""timestamp_ns -> robot id -> true IRED position (3,) m."""


@dataclass(frozen=True)
class Frame:
    """One observation with its truth: ``truth_px`` robot id -> true pixel (2,) of its IRED
    in this camera (NaN where not seen), used only to tell the baseline whose spot is whose."""

    obs: Observation
    truth_px: Mapping[str, np.ndarray]


# ----------------------------------------------------------------------------- scoring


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
    """Accumulated errors of one run (see the module notes for each figure)."""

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

    def to_json(self) -> dict[str, Any]:
        def rms(values: list[float]) -> float | None:
            return float(math.sqrt(np.mean(values))) if values else None

        single = (
            float(100 * math.sqrt(np.mean(np.square(self.single_rel)))) if self.single_rel else None
        )
        return {
            "rmse_multi_m": rms(self.multi_sq_m2),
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
        seen_window_s: float = 0.15,
    ) -> None:
        self.step = step
        self.cameras = dict(cameras)
        self.centres_m = {k: np.asarray(v, dtype=np.float64) for k, v in centres_m.items()}
        self.truth_at = truth_at
        self.window_ns = round(dlt_window_s * 1e9)
        self.seen_ns = round(seen_window_s * 1e9)
        self._last_seen: dict[str, dict[str, int]] = {}  # robot -> camera -> time
        self.score = Score()
        self._labelled: dict[tuple[str, str], list[_Labelled]] = {}
        self._state: dict[str, bool] = {}  # name -> last unambiguous position was mislabelled
        self._t0_ns: int | None = None

    def feed(self, frame: Frame) -> list[Position]:
        obs = frame.obs
        self._t0_ns = obs.timestamp_ns if self._t0_ns is None else self._t0_ns
        for robot, index in _label_spots(frame).items():
            s = obs.spots[index]
            self._last_seen.setdefault(robot, {})[obs.camera] = obs.timestamp_ns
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
        seeing = [
            camera
            for camera, t_ns in self._last_seen.get(pos.robot, {}).items()
            if pos.timestamp_ns - t_ns <= self.seen_ns
        ]
        if len(seeing) >= 2:
            score.multi_sq_m2.append(error * error)
        elif len(seeing) == 1:
            range_m = float(np.linalg.norm(truth[pos.robot] - self.centres_m[seeing[0]]))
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
            solution = solve_point(
                [PointObservation(self.cameras[c], s.pixel_px, max(s.sigma_px, 1e-3))
                 for c, s in group]
            )  # fmt: skip
        except FusionError:
            return
        self.score.dlt_interp_sq_m2.append(float(np.sum((dlt - truth) ** 2)))
        self.score.snapshot_sq_m2.append(float(np.sum((solution.position_m - truth) ** 2)))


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
) -> dict[str, Any]:
    """Score the room's fusion step (the node's) on ``frames`` in capture-time order."""
    scorer = Scorer(FusionStep(room, cameras), cameras, centres_m, truth_at)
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


# ----------------------------------------------------------------------------- synthetic


def synthetic_room(room: RoomConfig, folder: Path) -> RoomConfig:
    """``room`` with the synthetic cameras' calibration files (see space.apps.bench.recorder)."""
    from space.apps.bench.recorder import write_synthetic_room

    return write_synthetic_room(room, folder)


def synthetic_observations(
    room: RoomConfig, cameras: Mapping[str, CameraModel], duration_s: float, seed: int
) -> list[tuple[str, Observation]]:
    """(key, observation) of ``duration_s`` of synthetic traffic, in capture-time order."""
    from space.apps.bench.recorder import synthetic_traffic

    traffic = synthetic_traffic(
        room, dict(cameras), duration_s=duration_s, seed=seed, start_s=SYNTHETIC_START_S
    )
    return [(key, obs) for key, obs, _ in traffic]


def _robot_truth(room: RoomConfig, offset_s: float) -> TruthAt:
    robots = [r for r in room.robots if r.trajectory is not None]

    def truth_at(timestamp_ns: int) -> dict[str, np.ndarray]:
        t_s = timestamp_ns / 1e9 - offset_s
        return {r.id: r.position_m(t_s) for r in robots}

    return truth_at


def run_synthetic(
    room: RoomConfig, workdir: Path, *, duration_s: float, single_s: float, seed: int
) -> tuple[dict[str, Any], RoomConfig, list[tuple[str, Observation]]]:
    """Accuracy on synthetic traffic; returns the score, the synthetic room and its traffic."""
    synth = synthetic_room(room, workdir / "synthetic")
    cameras = camera_models(synth)
    traffic = synthetic_observations(synth, cameras, duration_s + single_s, seed)
    truth_at = _robot_truth(synth, SYNTHETIC_START_S)
    live = single_windows(synth.camera_ids, duration_s, single_s)
    start_ns = traffic[0][1].timestamp_ns
    frames = []
    for _, obs in traffic:
        if not live(obs.camera, (obs.timestamp_ns - start_ns) / 1e9):
            continue
        truth = truth_at(obs.timestamp_ns)
        camera = cameras[obs.camera]
        names = list(truth)
        pixels, visible = camera.project(np.array([truth[n] for n in names]))
        pixels[~visible] = np.nan
        frames.append(Frame(obs, dict(zip(names, pixels, strict=True))))
    centres = {c: m.centre_m for c, m in cameras.items()}
    return score_frames(synth, cameras, centres, truth_at, frames), synth, traffic


# ----------------------------------------------------------------------------- real chain


def calibrated_room(room: RoomConfig, folder: Path) -> RoomConfig:
    """``room`` itself when every camera has its calibration file; otherwise ``room`` copied
    to ``folder`` with calibration files from simulated sessions (reused when there)."""
    from space.calibration.room import calibrate_room_sim

    if all(c.calibration.is_file() for c in room.cameras):
        return room
    folder.mkdir(parents=True, exist_ok=True)
    config = folder / "room.toml"
    cameras = tuple(
        dataclasses.replace(c, calibration=folder / "calibration" / f"{c.id}.toml")
        for c in room.cameras
    )
    calibrated = load_room(dump_room(dataclasses.replace(room, cameras=cameras), config))
    if not all(c.calibration.is_file() for c in calibrated.cameras):
        calibrate_room_sim(calibrated, None)
    return calibrated


def _render_camera(args: tuple[str, str, int, float, float, float]) -> list[Frame]:
    """Worker: one camera's observations through its camera step, on a simulated clock from
    ``start_ns``, rendering only while the camera is live (see :func:`single_windows`)."""
    from space.camera_step import make_step
    from space.sources.clock import SimulatedClock
    from space.sources.sim import SimFrameSource

    config, camera_id, start_ns, real_s, single_s, phase_s = args
    room = load_room(config)
    live = single_windows(room.camera_ids, real_s, single_s)
    clock = SimulatedClock(start_ns + round(phase_s * 1e9))
    source = SimFrameSource(room, camera_id, clock=clock)
    source.open()
    step = make_step(room, camera_id, adapt=True)
    period_ns = round(1e9 / (room.camera(camera_id).bracket.rate_hz or 25.0))
    end_ns = start_ns + round((real_s + single_s) * 1e9)
    next_ns = clock.now_ns()
    frames = []
    while next_ns < end_ns:
        clock.sleep_until(next_ns)
        next_ns += period_ns
        if not live(camera_id, (clock.now_ns() - start_ns) / 1e9):
            continue
        captures = source.capture_bracket(step.exposures_s)
        next_ns = max(next_ns, clock.now_ns())
        result = step.process(
            [c.image for c in captures],
            [c.exposure_s for c in captures],
            [c.timestamp_ns for c in captures],
        )
        obs = result.observation
        middle = min(captures, key=lambda c: abs(c.timestamp_ns - obs.timestamp_ns)).truth
        truth_px = {
            r: (px if seen else np.full(2, np.nan))
            for r, px, seen in zip(middle.robot_ids, middle.pixel_px, middle.in_image, strict=True)
        }
        frames.append(Frame(obs, truth_px))
    source.close()
    return frames


def run_real_chain(
    room: RoomConfig, workdir: Path, *, real_s: float, single_s: float, workers: int = 2
) -> dict[str, Any]:
    """Accuracy of the whole chain: rendered frames -> camera steps -> fusion."""
    calibrated = calibrated_room(room, workdir / "real")
    start_ns = 2_000 * 10**9
    jobs = [
        (str(calibrated.path), c.id, start_ns, real_s, single_s, 0.0071 * i)
        for i, c in enumerate(calibrated.cameras)
    ]
    spawn = multiprocessing.get_context("spawn")  # no forking of a process with Zenoh threads
    with ProcessPoolExecutor(max(1, workers), mp_context=spawn) as pool:
        per_camera = list(pool.map(_render_camera, jobs))
    return score_rendered(calibrated, [f for fs in per_camera for f in fs], real_s + single_s)


def score_rendered(room: RoomConfig, frames: Iterable[Frame], duration_s: float) -> dict[str, Any]:
    """:func:`score_frames` of frames rendered in ``room`` (any order; its robots'
    trajectories are the truth, its cameras' sources the camera centres) over ``duration_s``,
    with the spot flags seen and the brackets per second."""
    frames = sorted(frames, key=lambda f: f.obs.timestamp_ns)
    centres = {c.id: np.asarray(c.source.position_m, dtype=np.float64) for c in room.cameras}
    result = score_frames(room, camera_models(room), centres, _robot_truth(room, 0.0), frames)
    flags = Counter(flag for f in frames for spot in f.obs.spots for flag in spot.flags)
    result["spot_flags"] = dict(sorted(flags.items()))
    result["brackets_per_s"] = len(frames) / duration_s
    return result


# ----------------------------------------------------------------------------- throughput


class _OneCore:
    """Pin this process to one CPU while inside (where the platform allows it)."""

    def __enter__(self) -> _OneCore:
        self.previous = None
        if hasattr(os, "sched_getaffinity"):
            self.previous = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {min(self.previous)})
        return self

    def __exit__(self, *exc: object) -> None:
        if self.previous is not None:
            os.sched_setaffinity(0, self.previous)


def _timed(work: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Best CPU (thread time) and best wall time of ``repeats`` runs of ``work`` (s)."""
    cpu, wall = math.inf, math.inf
    for _ in range(repeats):
        c0, w0 = time.thread_time(), time.perf_counter()
        work()
        cpu = min(cpu, time.thread_time() - c0)
        wall = min(wall, time.perf_counter() - w0)
    return cpu, wall


def run_throughput(
    room: RoomConfig, traffic: Sequence[tuple[str, Observation]], *, repeats: int = 3
) -> dict[str, Any]:
    """Spots per second, on one core, through the tracker (association + update), the whole
    node path (decode, fuse, name, encode) and JSON decode + encode alone."""
    cameras = camera_models(room)
    observations = [obs for _, obs in traffic]
    spots = [spots_of(obs) for obs in observations]
    payloads = [encode(obs) for obs in observations]
    count = sum(len(s) for s in spots)
    config = FusionStep(room, cameras).engine.tracker.config

    def tracker() -> None:
        t = Tracker(cameras, config)
        for obs, s in zip(observations, spots, strict=True):
            t.update(obs.camera, obs.timestamp_ns, s)

    def node_path() -> None:
        step = FusionStep(room, cameras)
        for payload in payloads:
            for pos in step(decode(payload, Observation)):
                encode(pos)

    def codec() -> None:
        for payload in payloads:
            encode(decode(payload, Observation))

    out: dict[str, Any] = {"spots": count, "brackets": len(observations)}
    with _OneCore():
        for name, work in (("tracker", tracker), ("node_path", node_path), ("codec", codec)):
            cpu, wall = _timed(work, repeats)
            out[f"{name}_per_cpu_s"] = count / cpu
            out[f"{name}_per_wall_s"] = count / wall
    return out


# ----------------------------------------------------------------------------- latency


def relay_key(room: str) -> str:
    """Where the relay baseline republishes observations."""
    return f"space/{room}/bench/relay"


def relay_main(endpoint: str, room: str, priority: int = 0) -> None:
    """The baseline process: republish every observation of ``room`` unchanged, until
    SIGTERM; under ``SCHED_FIFO`` at ``priority`` as the fusion node is (0: normal)."""
    from space.messages import all_observations_key
    from space.transport import open_transport

    if priority > 0:
        use_realtime_priority(priority)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as transport:
        out = relay_key(room)
        transport.publish(out, RELAY_HELLO)  # declare the publisher before the first observation
        transport.subscribe(all_observations_key(room), lambda k, p: transport.publish(out, p))
        print("ready", flush=True)
        stop.wait()


def _spawn(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip


def _end(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


def _percentiles_ms(samples_s: list[float]) -> dict[str, float | int | None]:
    if not samples_s:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None, "samples": 0}
    values = 1e3 * np.asarray(samples_s)
    return {
        "p50_ms": float(np.percentile(values, 50)),
        "p99_ms": float(np.percentile(values, 99)),
        "max_ms": float(values.max()),
        "samples": int(values.size),
    }


def _publish_paced(
    transport,
    traffic: Sequence[tuple[str, Observation]],
    period_ns: int,
    sent: dict[int, tuple[int, int]],
    *,
    lead_s: float = 0.005,
) -> None:
    """Publish observations restamped onto the wall clock (shifted by whole identity code
    periods), each ``lead_s`` after its capture time; ``sent``: timestamp_ns -> send time
    (perf_counter_ns, time_ns)."""
    first = traffic[0][1].timestamp_ns
    shift = math.ceil((time.time_ns() - first) / period_ns) * period_ns
    for key, obs in traffic:
        stamped = dataclasses.replace(obs, timestamp_ns=obs.timestamp_ns + shift)
        payload = encode(stamped)
        wait_s = (stamped.timestamp_ns - time.time_ns()) / 1e9 + lead_s
        if wait_s > 0:
            time.sleep(wait_s)
        sent[stamped.timestamp_ns] = (time.perf_counter_ns(), time.time_ns())
        transport.publish(key, payload)


@dataclass(frozen=True)
class _Leg:
    """One latency measurement: the process to run, the key its output comes on and the type
    of that output, and where it says it is ready (None: a "ready" line on its stdout)."""

    argv: tuple[str, ...]
    output_key: str
    output_type: type
    status_key: str | None


def _measure_leg(
    bus,
    leg: _Leg,
    traffic: Sequence[tuple[str, Observation]],
    period_ns: int,
    warm_ns: int,
) -> dict[str, Any]:
    sent: dict[int, tuple[int, int]] = {}
    got: list[tuple[bytes, int, int | None]] = []
    statuses: list[bytes] = []
    ready = threading.Event()

    def on_status(key: str, payload: bytes) -> None:
        statuses.append(payload)
        ready.set()

    def on_output(key: str, payload: bytes, published_ns: int | None) -> None:
        got.append((payload, time.perf_counter_ns(), published_ns))

    handles = [bus.subscribe_timed(leg.output_key, on_output)]
    if leg.status_key is not None:
        handles.append(bus.subscribe(leg.status_key, on_status))
    proc = _spawn(list(leg.argv))
    try:
        if leg.status_key is None and proc.stdout.readline().strip() == "ready":
            time.sleep(0.3)  # let the relay's subscription reach the router
            ready.set()
        if not ready.wait(30):
            detail = proc.stderr.read() if proc.poll() is not None else "no answer"
            raise SpaceError(f"bench fusion: {' '.join(leg.argv)} did not start: {detail}")
        _publish_paced(bus, traffic, period_ns, sent)
        time.sleep(0.2)
    finally:
        code = _end(proc)
        for handle in handles:
            handle.close()
    shift = next(iter(sent)) - traffic[0][1].timestamp_ns if sent else 0
    published, received, seen, unstamped = [], [], set(), 0
    for payload, t, published_ns in got:
        if payload == RELAY_HELLO:
            continue
        timestamp_ns = decode(payload, leg.output_type).timestamp_ns
        if timestamp_ns in sent and timestamp_ns not in seen:
            seen.add(timestamp_ns)
            if timestamp_ns - shift >= warm_ns:
                sent_perf_ns, sent_wall_ns = sent[timestamp_ns]
                received.append((t - sent_perf_ns) / 1e9)
                if published_ns is None:
                    unstamped += 1
                else:
                    published.append((published_ns - sent_wall_ns) / 1e9)
    out = {
        **_percentiles_ms(published),
        "received": _percentiles_ms(received),
        "unstamped": unstamped,
        "exit_code": code,
        "published": len(sent),
    }
    if statuses:
        out["dropped"] = dict(decode(statuses[-1]).dropped)
    return out


def run_latency(
    room: RoomConfig,
    workdir: Path,
    traffic: Sequence[tuple[str, Observation]],
    *,
    duration_s: float,
    warmup_s: float = 1.0,
    priority: int = LATENCY_PRIORITY,
) -> dict[str, Any]:
    """End-to-end latency over Zenoh on loopback with the fusion node in its own process, and
    the relay baseline the same way; ``traffic`` of the synthetic room, ``duration_s`` of it.

    Both processes, and this one's Zenoh sessions (the router, the publisher of observations
    and the subscriber), run under ``SCHED_FIFO`` at ``priority`` as a deployment would run
    its latency-critical nodes (0, or where that is not permitted: normal scheduling; the
    result says which). This thread, which publishes, keeps it too while the legs run: at
    normal priority it could be preempted holding the interpreter's lock, which the
    subscriber's callbacks wait for."""
    from space.transport import open_transport

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=10.0)
    with realtime_priority(priority) as problem:
        scheduling = current_scheduling() + ("" if problem is None else f" ({problem})")
        priority = priority if problem is None else 0
        fusion = dataclasses.replace(room.fusion, realtime_priority=priority)
        config = dump_room(
            dataclasses.replace(room, zenoh=client, fusion=fusion), workdir / "latency-room.toml"
        )
        first = traffic[0][1].timestamp_ns
        chosen = [(k, o) for k, o in traffic if o.timestamp_ns - first <= duration_s * 1e9]
        warm_ns = first + round(warmup_s * 1e9)
        legs = {
            "node": _Leg(
                ("-m", "space.nodes.fusion", "--config", str(config), "--log-level", "WARNING"),
                f"space/{room.room}/robots/*/position",
                Position,
                fusion_status_key(room.room),
            ),
            "relay": _Leg(
                ("-m", "space.apps.bench.fusion", "--relay", endpoint, room.room, str(priority)),
                relay_key(room.room),
                Observation,
                None,
            ),
        }
        out: dict[str, Any] = {
            "endpoint": "loopback tcp, router + clients, no multicast scouting",
            "scheduling": scheduling,
        }
        with (
            open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
            open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as bus,
        ):
            for name, leg in legs.items():
                out[name] = _measure_leg(bus, leg, chosen, code_period_ns(room), warm_ns)
    return out


# ----------------------------------------------------------------------------- the bench


def run_fusion_bench(
    config: str | Path = EXAMPLE_ROOM,
    *,
    duration_s: float = 60.0,
    single_s: float = 20.0,
    latency_s: float = 20.0,
    real_s: float = 60.0,
    real_single_s: float = 20.0,
    workers: int = 2,
    seed: int = 2024,
    repeats: int = 3,
    workdir: str | Path | None = None,
) -> dict[str, Any]:
    """Run every part of the bench (see the module notes); ``real_s`` 0 skips the real chain,
    ``latency_s`` 0 the Zenoh part. ``workdir`` keeps the calibration and configurations (and
    reuses a calibration already there). Returns the figures as a JSON-ready dict."""
    room = load_room(config)
    with tempfile.TemporaryDirectory(prefix="space-bench-fusion-") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        synthetic, synth_room, traffic = run_synthetic(
            room, work, duration_s=duration_s, single_s=single_s, seed=seed
        )
        first = traffic[0][1].timestamp_ns
        all_cameras = [t for t in traffic if t[1].timestamp_ns - first <= duration_s * 1e9]
        throughput = run_throughput(synth_room, all_cameras[: 25 * 4 * 20], repeats=repeats)
        latency = (
            run_latency(synth_room, work, all_cameras, duration_s=latency_s)
            if latency_s > 0
            else None
        )
        real = (
            run_real_chain(room, work, real_s=real_s, single_s=real_single_s, workers=workers)
            if real_s > 0
            else None
        )
    node = (latency or {}).get("node", {})
    headline = real if real is not None else synthetic
    return {
        "rmse_multi_m": headline["rmse_multi_m"],
        "rmse_multi_dlt_m": headline["rmse_multi_dlt_m"],
        "rel_err_single_pct": headline["rel_err_single_pct"],
        "identity_swaps": headline["identity_swaps"],
        "observations_per_s": throughput["tracker_per_cpu_s"],
        "latency_p50_ms": node.get("p50_ms"),
        "latency_p99_ms": node.get("p99_ms"),
        "latency_received_p50_ms": node.get("received", {}).get("p50_ms"),
        "latency_received_p99_ms": node.get("received", {}).get("p99_ms"),
        "accuracy_source": "rendered" if real is not None else "synthetic",
        "settings": {
            "duration_s": duration_s,
            "single_s": single_s,
            "latency_s": latency_s,
            "real_s": real_s,
            "real_single_s": real_single_s,
            "seed": seed,
        },
        "synthetic": synthetic,
        "real_chain": real,
        "throughput": throughput,
        "latency": latency,
        "targets": TARGETS,
    }


def _fmt(value: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if value is None else f"{value * scale:.{digits}f}"


def format_fusion_bench(result: dict[str, Any]) -> str:
    """A human-readable report of :func:`run_fusion_bench`."""
    s = result["settings"]
    lines = ["fusion bench, simulated example room (4 cameras, 3 robots)"]

    def accuracy(title: str, r: dict[str, Any]) -> None:
        lines.append(title)
        lines.append(
            f"  3D RMS, >= 2 cameras   {_fmt(r['rmse_multi_m'], 1e3)} mm"
            f"   (DLT of the same observations {_fmt(r['rmse_multi_dlt_m'], 1e3)} mm, "
            f"mean time gap {_fmt(r['dlt_mean_gap_ms'])} ms)   target <= 5 mm"
        )
        lines.append(
            "                         other cameras' spots interpolated to each spot's time: "
            f"DLT {_fmt(r['rmse_multi_dlt_interpolated_m'], 1e3)} mm, point solver "
            f"{_fmt(r['rmse_multi_snapshot_m'], 1e3)} mm"
        )
        lines.append(
            f"  3D RMS, every bound    {_fmt(r['rmse_all_bound_m'], 1e3)} mm   (p99 "
            f"{_fmt(r['p99_all_bound_m'], 1e3)} mm; with those one camera saw, e.g. first "
            "after an IRED's off slot)"
        )
        lines.append(
            f"  1 camera               {_fmt(r['rel_err_single_pct'])} % of the distance"
            f"   ({r['single_positions']} positions)   target <= 1.5 %"
        )
        lines.append(
            f"  identity swaps         {r['identity_swaps']}   (mislabelled positions "
            f"{r['mislabelled_positions']}; {r['bound_positions']}/{r['positions']} positions "
            f"bound; first bound at {r['first_bound_s']} s)   target 0"
        )

    if result["real_chain"] is not None:
        real = result["real_chain"]
        accuracy(
            f"rendered frames -> calibrated camera steps -> fusion (the headline figures; "
            f"{s['real_s']:g} s every camera + {s['real_single_s']:g} s one camera at a time, "
            f"{real['brackets_per_s']:.1f} brackets/s in all):",
            real,
        )
        lines.append(f"  spot flags             {real['spot_flags']}")
    accuracy(
        f"synthetic observations (projected IREDs with 0.1 px and 1 % range noise; "
        f"{s['duration_s']:g} s all cameras + {s['single_s']:g} s one camera at a time):",
        result["synthetic"],
    )
    t = result["throughput"]
    lines.append("throughput, one core (spots per CPU second; wall in brackets):")
    for name, title in (
        ("tracker", "association + update"),
        ("node_path", "decode, fuse, name, encode"),
        ("codec", "baseline: JSON decode + encode only"),
    ):
        lines.append(
            f"  {title:36s} {t[f'{name}_per_cpu_s']:9.0f}/s  ({t[f'{name}_per_wall_s']:.0f}/s)"
        )
    lines.append("    target: association + update >= 20000/s")
    latency = result["latency"]
    if latency is not None:
        lines.append(
            f"latency over Zenoh ({latency['endpoint']}; {latency['scheduling']} scheduling):"
        )
        for part, title in (
            (None, "observation published -> position published (Zenoh timestamp at the put)"),
            ("received", "observation published -> position received here (one hop further)"),
        ):
            lines.append(f"  {title}")
            for name, who in (("node", "through the fusion node"), ("relay", "baseline: relay")):
                r = latency[name] if part is None else latency[name][part]
                lines.append(
                    f"    {who:24s} p50 {_fmt(r['p50_ms'], digits=3)} ms  p99 "
                    f"{_fmt(r['p99_ms'], digits=3)} ms  max {_fmt(r['max_ms'], digits=3)} ms  "
                    f"({r['samples']} samples)"
                )
        if "dropped" in latency["node"]:
            lines.append(f"  node dropped           {latency['node']['dropped'] or 'nothing'}")
        lines.append("    target: observation published -> position published p99 <= 2 ms")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space bench fusion``."""
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--config", type=Path, default=EXAMPLE_ROOM, help="room TOML")
    parser.add_argument("--duration-s", type=float, default=60.0, help="synthetic, all cameras")
    parser.add_argument("--single-s", type=float, default=20.0, help="synthetic, one at a time")
    parser.add_argument("--latency-s", type=float, default=20.0, help="Zenoh part; 0 skips it")
    parser.add_argument(
        "--real-s", type=float, default=60.0, help="rendered frames, every camera; 0 skips them"
    )
    parser.add_argument(
        "--real-single-s", type=float, default=20.0, help="rendered, one camera at a time"
    )
    parser.add_argument("--workers", type=int, default=2, help="processes rendering frames")
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--workdir", type=Path, default=None, help="keep (and reuse) files here")


def run(args: argparse.Namespace) -> int:
    """``space bench fusion [--json]``."""
    result = run_fusion_bench(
        args.config,
        duration_s=args.duration_s,
        single_s=args.single_s,
        latency_s=args.latency_s,
        real_s=args.real_s,
        real_single_s=args.real_single_s,
        workers=args.workers,
        seed=args.seed,
        workdir=args.workdir,
    )
    print(json.dumps(result) if args.json else format_fusion_bench(result))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--relay":
        relay_main(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        sys.exit(0)
    from space.runtime import run_module

    sys.exit(run_module("space bench fusion", __doc__.splitlines()[0], add_arguments, run))
