"""Figures of the fusion core on the synthetic four-camera room: point-solver accuracy against
linear triangulation, and tracker throughput. Pure computation, no I/O; the ``space bench``
command prints them."""

from __future__ import annotations

import time

import numpy as np

from space.fusion.dlt import triangulate_dlt
from space.fusion.solver import PointObservation, solve_point
from space.fusion.synthetic import NoiseModel, brackets, circle, observe_point, room_cameras
from space.fusion.tracker import Tracker


def bench_solver(count: int = 300, *, seed: int = 0, sigma_px: float = 0.2) -> dict[str, float]:
    """Solve ``count`` random IRED positions in the room, from noisy pixels and 1 % ranges.

    Returns ``rmse_multi_m`` (solver, two or more cameras), ``rmse_multi_dlt_m`` (DLT on the
    same pixels) and ``rel_err_single_pct`` (RMS error / camera distance, one camera with its
    range, in %).
    """
    cameras = room_cameras()
    rng = np.random.default_rng(seed)
    noise = NoiseModel(sigma_px=sigma_px)
    solver_sq, dlt_sq, single = [], [], []
    while len(solver_sq) < count or len(single) < count:
        truth = rng.uniform([0.5, 0.5, 0.1], [5.5, 4.5, 1.0])
        observations = observe_point(cameras, truth, rng, noise)
        if len(observations) >= 2 and len(solver_sq) < count:
            solution = solve_point(observations)
            dlt = triangulate_dlt(
                [o.camera for o in observations], np.array([o.pixel_px for o in observations])
            )
            solver_sq.append(np.sum((solution.position_m - truth) ** 2))
            dlt_sq.append(np.sum((dlt - truth) ** 2))
        if observations and len(single) < count:
            one: PointObservation = observations[int(rng.integers(len(observations)))]
            solution = solve_point([one])
            distance = np.linalg.norm(truth - one.camera.centre_m)
            single.append(np.linalg.norm(solution.position_m - truth) / distance)
    return {
        "rmse_multi_m": float(np.sqrt(np.mean(solver_sq))),
        "rmse_multi_dlt_m": float(np.sqrt(np.mean(dlt_sq))),
        "rel_err_single_pct": float(100 * np.sqrt(np.mean(np.square(single)))),
    }


def bench_throughput(
    duration_s: float = 20.0, *, seed: int = 0, repeats: int = 3, cpu_time: bool = True
) -> float:
    """Camera observations (one camera's spot of one IRED) per second through the tracker's
    association and update, on one core: four unsynchronised cameras at 25 brackets/s, three
    robots, each bracket carrying every visible spot. Best of ``repeats`` runs over the same
    pre-generated brackets (generation is not timed). ``cpu_time``: per second of this
    process's CPU time (other work on a shared machine does not count against it), else per
    second of wall time."""
    cameras = room_cameras()
    trajectories = {
        "r1": circle((3.0, 2.5), 1.5, 20.0, 0.30),
        "r2": circle((3.0, 2.5), 0.9, -14.0, 0.25, phase_rad=1.0),
        "r3": circle((2.2, 2.0), 0.6, 11.0, 0.35, phase_rad=2.0),
    }
    stream = brackets(cameras, trajectories, duration_s=duration_s, rng=np.random.default_rng(seed))
    spots = sum(len(b.spots) for b in stream)
    best = np.inf
    for _ in range(repeats):
        tracker = Tracker(cameras)
        clock = time.process_time if cpu_time else time.perf_counter
        start = clock()
        for bracket in stream:
            tracker.update(bracket.camera_id, bracket.timestamp_ns, bracket.spots)
        best = min(best, clock() - start)
    return spots / best
