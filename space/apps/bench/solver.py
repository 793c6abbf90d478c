"""``space bench solver``: the batch point solver against the one-point solver and a DLT.

Random IRED positions in the room (the example room's by default; ``--config`` another's),
each seen by every camera of the room's synthetic set (``space.apps.bench.fusion_synthetic``)
that has it in view, with 0.1 px pixel noise and 1 % range noise; every fifth point seen by one
camera only (bearing x range), every seventh with one camera's pixel 25 px off (an outlier).
Timed in the same run, each the median over ``repeats`` rounds (in each round every solver
runs once, in turn), in µs per point:

- ``solve_point`` one point at a time (on ``reference_points`` of them: it is slow);
- ``solve_points`` on all the points at once;
- the baseline: ``triangulate_dlt`` (plain numpy linear triangulation, pixels undistorted
  with OpenCV) one point at a time, and the same DLT as one batched numpy SVD.

It also prints the largest difference between the two solvers' positions on the reference
points, and how many points ``solve_points`` handed to ``solve_point``'s pair search.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from space.apps.bench.fusion_synthetic import room_path, synthetic_cameras
from space.apps.bench.recorder import synthetic_room_cameras
from space.config import EXAMPLE_ROOM, load_room
from space.fusion.dlt import triangulate_dlt
from space.fusion.errors import FusionError
from space.fusion.solver import PointObservation, solve_point, solve_points, stack_observations
from space.fusion.synthetic import observe_point


def _points(cameras: list, size_m, count: int, seed: int) -> list[list[PointObservation]]:
    rng = np.random.default_rng(seed)
    low = np.array([0.1 * size_m[0], 0.1 * size_m[1], 0.1])
    high = np.array([0.9 * size_m[0], 0.9 * size_m[1], 1.0])
    out: list[list[PointObservation]] = []
    while len(out) < count:
        obs = observe_point(cameras, rng.uniform(low, high), rng)
        if len(obs) < 2:
            continue
        k = len(out)
        if k % 5 == 1:
            obs = obs[:1]
        elif k % 7 == 2 and len(obs) >= 3:
            o = obs[0]
            obs[0] = PointObservation(o.camera, o.pixel_px + 25.0, o.sigma_px, o.range_m,
                                      o.sigma_range_m)  # fmt: skip
        out.append(obs)
    return out


def _dlt_batch(cameras: list, pixels: np.ndarray) -> np.ndarray:
    """Linear triangulation of every point with two or more slots (P, M, 2) as one batched
    SVD (the textbook DLT, vectorised)."""
    present = np.all(np.isfinite(pixels), axis=2)
    normalised = np.zeros(pixels.shape)
    for j, camera in enumerate(cameras):
        normalised[present[:, j], j] = camera.intrinsics.normalise(pixels[present[:, j], j])
    projection = np.stack(
        [np.column_stack([c.pose.R_cam_from_world, c.pose.t_cam_from_world]) for c in cameras]
    )
    weight = present[:, :, None]
    rows = np.concatenate(
        [
            (normalised[:, :, 0:1] * projection[:, 2] - projection[:, 0]) * weight,
            (normalised[:, :, 1:2] * projection[:, 2] - projection[:, 1]) * weight,
        ],
        axis=1,
    )
    homogeneous = np.linalg.svd(rows[present.sum(axis=1) >= 2])[2][:, -1]
    return homogeneous[:, :3] / homogeneous[:, 3:]


def _median_us(runs: dict[str, tuple[Callable[[], None], int]], repeats: int) -> dict[str, float]:
    """Median µs per point of each run (its function, its point count) over ``repeats``
    rounds, the runs taking turns within each round: a machine whose load changes during
    the bench slows them alike, so their ratios hold where their absolute times do not."""
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, (run, count) in runs.items():
            start = time.perf_counter()
            run()
            times[name].append((time.perf_counter() - start) / count)
    return {name: 1e6 * float(np.median(values)) for name, values in times.items()}


def run_solver_bench(
    config: str | Path = EXAMPLE_ROOM,
    *,
    points: int = 2000,
    reference_points: int = 100,
    repeats: int = 5,
    seed: int = 19,
) -> dict[str, Any]:
    """Time the solvers on the same points (see the module notes); the figures as a dict."""
    room = load_room(room_path(config))
    models = synthetic_cameras(room) or synthetic_room_cameras(room)
    cameras = list(models.values())
    lists = _points(cameras, room.size_m, points, seed)
    pixels, sigma, ranges, sigma_ranges = stack_observations(cameras, lists)
    reference = lists[:reference_points]
    multi = [o for o in lists if len({x.camera.id for x in o}) >= 2]

    def one_by_one() -> None:
        for obs in reference:
            solve_point(obs)

    def batch() -> None:
        solve_points(cameras, pixels, sigma, ranges, sigma_ranges)

    def dlt_one_by_one() -> None:
        for obs in multi:
            triangulate_dlt([o.camera for o in obs], np.array([o.pixel_px for o in obs]))

    result = solve_points(cameras, pixels, sigma, ranges, sigma_ranges)
    worst = 0.0
    for i, obs in enumerate(reference):
        try:
            expected = solve_point(obs).position_m
        except FusionError:
            continue
        worst = max(worst, float(np.max(np.abs(expected - result.position_m[i]))))
    figures = _median_us(
        {
            "solve_point_us": (one_by_one, len(reference)),
            "solve_points_us": (batch, len(lists)),
            "dlt_us": (dlt_one_by_one, len(multi)),
            "dlt_batched_us": (lambda: _dlt_batch(cameras, pixels), len(multi)),
        },
        repeats,
    )
    return {
        "room": room.room,
        "cameras": len(cameras),
        "points": len(lists),
        "reference_points": len(reference),
        "dlt_points": len(multi),
        "single_camera_points": sum(len(o) == 1 for o in lists),
        "mean_cameras_per_point": float(np.mean([len(o) for o in lists])),
        "max_difference_m": worst,
        "not_solved": int(np.sum(~result.solved)),
        "searched_points": int(np.sum(result.searched)),
        **figures,
        "speedup_over_solve_point": figures["solve_point_us"] / figures["solve_points_us"],
        "dlt_over_solve_points": figures["dlt_us"] / figures["solve_points_us"],
        "dlt_batched_over_solve_points": figures["dlt_batched_us"] / figures["solve_points_us"],
        "repeats": repeats,
    }


def format_solver_bench(r: dict[str, Any]) -> str:
    """A human-readable report of :func:`run_solver_bench`."""
    return "\n".join(
        [
            f"point solvers, room {r['room']} ({r['cameras']} cameras): {r['points']} points, "
            f"{r['mean_cameras_per_point']:.1f} cameras a point on average, "
            f"{r['single_camera_points']} seen by one camera; median of {r['repeats']} rounds",
            f"  solve_point, one at a time     {r['solve_point_us']:10.1f} us/point   "
            f"({r['reference_points']} points)",
            f"  solve_points, all at once      {r['solve_points_us']:10.1f} us/point   "
            f"{r['speedup_over_solve_point']:.0f}x faster than solve_point",
            f"  baseline: DLT one at a time    {r['dlt_us']:10.1f} us/point   "
            f"{r['dlt_over_solve_points']:.2f}x solve_points' time   ({r['dlt_points']} points)",
            f"  baseline: DLT batched (numpy)  {r['dlt_batched_us']:10.1f} us/point   "
            f"{r['dlt_batched_over_solve_points']:.2f}x solve_points' time",
            f"  largest difference solve_points - solve_point: {r['max_difference_m']:.2e} m; "
            f"points not solved: {r['not_solved']}; points whose start came from the search "
            f"over camera pairs: {r['searched_points']}",
        ]
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space bench solver``."""
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument(
        "--config", default=str(EXAMPLE_ROOM), help="room TOML, or a shipped room: example, hall"
    )
    parser.add_argument("--points", type=int, default=2000, help="points solved at once")
    parser.add_argument("--reference-points", type=int, default=100, help="for solve_point")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds (median)")
    parser.add_argument("--seed", type=int, default=19)


def run(args: argparse.Namespace) -> int:
    """``space bench solver [--json]``."""
    result = run_solver_bench(
        args.config,
        points=args.points,
        reference_points=args.reference_points,
        repeats=args.repeats,
        seed=args.seed,
    )
    print(json.dumps(result) if args.json else format_solver_bench(result))
    return 0


if __name__ == "__main__":
    from space.runtime import run_module

    sys.exit(run_module("space bench solver", __doc__.splitlines()[0], add_arguments, run))
