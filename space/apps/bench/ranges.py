"""``space bench ranges``: how well the fusion's range check finds a camera whose ranges are off.

The example room with synthetic calibrated cameras and its synthetic traffic (pixel noise
0.1 px, range noise 1 %) is fused twice per seed: as recorded (the baseline: every camera's
ratio should be 1) and with one camera's ranges scaled (its ratio should be the scale). Prints
each camera's median ratio and samples (:class:`~space.fusion.range_check.RangeCheck`) and
the worst error of each run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

from space.apps.bench.recorder import synthetic_traffic, write_synthetic_room
from space.config import load_room
from space.fusion.step import FusionStep, camera_models
from space.messages import Observation

EXAMPLE = Path(__file__).resolve().parents[3] / "deploy" / "room.example.toml"


def scaled(obs: Observation, factor: float) -> Observation:
    """``obs`` with every range (its own and each level's) times ``factor``."""

    def times(value: float | None) -> float | None:
        return None if value is None else value * factor

    spots = tuple(
        dataclasses.replace(
            s,
            distance_m=times(s.distance_m),
            levels=tuple(
                dataclasses.replace(lr, distance_m=times(lr.distance_m)) for lr in s.levels
            ),
        )
        for s in obs.spots
    )
    return dataclasses.replace(obs, spots=spots)


def run_ranges(
    *, seeds: tuple[int, ...], duration_s: float, camera: str, scale: float
) -> list[dict]:
    """Per seed and scale (1 and ``scale``): each camera's ratio and samples, and the worst
    |ratio − expected|."""
    with tempfile.TemporaryDirectory() as work:
        room = write_synthetic_room(load_room(EXAMPLE), Path(work))
        cameras = camera_models(room)
        out = []
        for seed in seeds:
            traffic = list(synthetic_traffic(room, cameras, duration_s=duration_s, seed=seed))
            for factor in (1.0, scale):
                step = FusionStep(room, cameras)
                for _, obs, _ in traffic:
                    step(scaled(obs, factor) if obs.camera == camera else obs)
                ratios, samples = step.range_check.ratios(), step.range_check.samples()
                worst = max(abs(r - (factor if c == camera else 1.0)) for c, r in ratios.items())
                out.append({
                    "seed": seed, "scale": factor, "worst_error": worst,
                    "ratios": dict(sorted(ratios.items())),
                    "samples": dict(sorted(samples.items())),
                })  # fmt: skip
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--seconds", type=float, default=12.0, help="traffic per seed (s)")
    p.add_argument("--camera", default="cam1", help="the camera whose ranges are scaled")
    p.add_argument("--scale", type=float, default=1.04)
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    rows = run_ranges(
        seeds=tuple(args.seeds), duration_s=args.seconds, camera=args.camera, scale=args.scale
    )
    for row in rows:
        if args.json:
            print(json.dumps(row))
            continue
        cams = "  ".join(f"{c} {r:.4f} ({row['samples'][c]})" for c, r in row["ratios"].items())
        label = "baseline" if row["scale"] == 1.0 else f"{args.camera} x{row['scale']:g}"
        print(f"seed {row['seed']} {label:>10}: {cams}  worst error {row['worst_error']:.4f}")
    return 0
