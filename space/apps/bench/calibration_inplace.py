"""The room calibrated in place (one wand wave) beside the bench-and-sweep path, on the same
rendered frames.

``python -m space.apps.bench.calibration --in-place [--json]`` calibrates the example room
both ways from simulated captures (the response stacks and board views are the same sessions
for both; the bench path adds the radiometric bench, the pan-tilt sweep and the surveyed
points, the in-place path one wave with two current levels), then:

- **single camera across the field**: IREDs facing each camera at random places of its
  calibrated field, 2–6 m away (seeds of their own), every bracket rendered once and measured
  by both calibrations' camera steps; the RMS of distance error / distance per bracket;
- **falloff**: V(θc) of both against the lens's (the truth only this bench reads);
- **fused**: the example room's robots, the same rendered frames through both rooms' camera
  steps and fusion (:func:`space.apps.bench.calibration.run_fused`);
- **geometry**: the files' own share of the fused error, without noise: the robots' IREDs
  along their paths projected through the true cameras and triangulated with each room's
  files, and what of that error the best rigid or similarity transform explains (a room
  frame placed or scaled wrongly) and what remains (the cameras' shape);
- the wave a person performs (positions, minutes, current levels), the emitter's fitted
  exponent and CPU seconds of each path.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from space.calibfile import CameraCalibration, read_calibration
from space.calibration.inplace_room import WAVE_POSITIONS, WAVE_S
from space.calibration.room import pose_errors
from space.calibration.sim_sessions import true_pose
from space.calibration.wand import _similarity
from space.camera_step import CameraStep
from space.config import EXAMPLE_ROOM, RoomConfig, load_room
from space.fusion.dlt import triangulate_normalised
from space.geometry import Pose
from space.sim import Emitter, SimCamera

FIELD_SEED = 20_261
FIELD_CAMERA_SEED = 6100  # the field's sim cameras' noise: no calibration session uses it


def _sim_camera(room: RoomConfig, camera_id: str, seed: int) -> SimCamera:
    source = room.camera(camera_id).source
    pose = Pose.look_at(np.asarray(source.position_m), np.asarray(source.look_at_m))
    return SimCamera(source.profile, seed, pose.R_world_from_cam, pose.t_world_from_cam, camera_id)


def field_errors(
    rooms: dict[str, RoomConfig], *, places: int = 8, repeats: int = 3, seed: int = FIELD_SEED
) -> dict[str, dict[str, float]]:
    """Per room (same cameras, other calibration files): the relative distance error of
    every bracket of IREDs facing each camera at ``places`` random places of its field (the
    pixel uniform over the image within the falloffs' calibrated θc, the distance uniform
    over 2–6 m, 5 mA), ``repeats`` brackets each after the first room's step has adapted its
    exposures; the same frames for every room. RMS, mean, largest, count."""
    names = list(rooms)
    first = rooms[names[0]]
    rng = np.random.default_rng(seed)
    errors: dict[str, list[float]] = {n: [] for n in names}
    for index, cam in enumerate(first.cameras):
        sim = _sim_camera(first, cam.id, FIELD_CAMERA_SEED + index)
        calibs = {n: read_calibration(r.camera(cam.id).calibration) for n, r in rooms.items()}
        max_theta = min(c.falloff.max_theta_rad for c in calibs.values()) - 0.01
        placed, t_ns = 0, 10**12
        while placed < places:
            u, v = rng.uniform(50, 1230), rng.uniform(50, 974)
            distance = rng.uniform(2.0, 6.0)
            xy = sim.true_intrinsics.normalise(np.array([[u, v]]))[0]
            if math.atan(math.hypot(*xy)) > max_theta:
                continue
            ray = sim.R_world_from_cam @ np.array([xy[0], xy[1], 1.0])
            ray /= np.linalg.norm(ray)
            emitter = Emitter(sim.t_world_from_cam + distance * ray, axis=-ray, current_ma=5.0)
            steps = {n: CameraStep(cam.id, first.room, calibs[n], cam.bracket, 5.0) for n in names}
            got = 0
            for _ in range(3 * repeats):
                frames = sim.capture_bracket(
                    [emitter], steps[names[0]].exposures_s, t_ns, full_frame=False
                )
                t_ns += 10**8
                truth = frames[0].truth[0]
                images = [f.image for f in frames]
                exposures = [f.exposure_s for f in frames]
                stamps = [f.timestamp_ns for f in frames]
                spots = {
                    n: step.process(images, exposures, stamps).observation.spots
                    for n, step in steps.items()
                }
                ok = all(len(s) == 1 and s[0].distance_m is not None for s in spots.values())
                if not ok:
                    continue
                for n in names:
                    errors[n].append(spots[n][0].distance_m / truth.distance_m - 1.0)
                got += 1
                if got == repeats:
                    break
            placed += 1
    out = {}
    for n, e in errors.items():
        a = np.array(e)
        out[n] = {
            "rms_pct": 100 * float(np.sqrt(np.mean(a**2))),
            "mean_pct": 100 * float(a.mean()),
            "max_pct": 100 * float(np.abs(a).max()),
            "brackets": int(a.size),
        }
    return out


def geometry_errors(
    rooms: dict[str, RoomConfig], *, samples: int = 200
) -> dict[str, dict[str, float]]:
    """Per room: the 3D error (mm) of its files alone where the robots go, without noise. Each
    robot's IRED at ``samples`` times over its path's period is projected through every true
    camera and lens and triangulated (DLT) with the room's files; the RMS, what is left after
    the best rigid and the best similarity transform onto the truth, and the largest camera
    centre (mm) and orientation (mdeg) errors."""
    first = next(iter(rooms.values()))
    points = []
    for robot in first.robots:
        period_s = robot.trajectory.period_s if robot.trajectory else 1.0
        points.append(robot.position_m(np.linspace(0.0, period_s, samples, endpoint=False)))
    truth = np.concatenate(points)
    seen = {}
    for index, cam in enumerate(first.cameras):
        x = true_pose(cam).to_cam(truth)
        seen[cam.id] = _sim_camera(first, cam.id, index).true_intrinsics.project_normalised(
            x[:, :2] / x[:, 2:3]
        )
    out = {}
    for name, room in rooms.items():
        calibs = {c.id: read_calibration(c.calibration) for c in room.cameras}
        R = np.stack([calibs[c].extrinsics.R_cam_from_world for c in seen])
        t = np.stack([calibs[c].extrinsics.t_cam_from_world for c in seen])
        solved = np.array([
            triangulate_normalised(R, t, np.concatenate(
                [calibs[c].intrinsics.normalise(seen[c][i : i + 1]) for c in seen]
            ))
            for i in range(len(truth))
        ])  # fmt: skip
        rms = {}
        for key, scaled in (("rigid", False), ("similarity", True)):
            s, Rs, ts = _similarity(solved, truth, scaled)
            rms[key] = 1e3 * float(
                np.sqrt(np.mean(np.sum((s * solved @ Rs.T + ts - truth) ** 2, 1)))
            )
        poses = [pose_errors(calibs[c.id].extrinsics, true_pose(c)) for c in room.cameras]
        out[name] = {
            "rms_mm": 1e3 * float(np.sqrt(np.mean(np.sum((solved - truth) ** 2, axis=1)))),
            "after_rigid_mm": rms["rigid"],
            "after_similarity_mm": rms["similarity"],
            "centre_max_mm": 1e3 * max(p[0] for p in poses),
            "rotation_max_mdeg": 1e3 * max(p[1] for p in poses),
        }
    return out


def _copy_room(source: Path, folder: Path) -> RoomConfig:
    folder.mkdir(parents=True, exist_ok=True)
    config = folder / "room.toml"
    shutil.copyfile(source, config)
    return load_room(config)


def basics_of(room: RoomConfig) -> dict[str, CameraCalibration]:
    """Each camera's response and intrinsics from ``room``'s files (the same sessions the
    in-place path renders: the bench path's stacks and board views)."""
    out = {}
    for cam in room.cameras:
        c = read_calibration(cam.calibration)
        out[cam.id] = CameraCalibration(
            camera=cam.id, response=c.response, response_info=c.response_info,
            settings=c.settings, intrinsics=c.intrinsics, intrinsics_info=c.intrinsics_info,
        )  # fmt: skip
    return out


def run_inplace_bench(
    *,
    seed: int = 7,
    positions: int = WAVE_POSITIONS,
    levels_ma: tuple[float, ...] = (5.0, 3.0),
    places: int = 8,
    repeats: int = 3,
    fused_s: float = 10.0,
    workers: int = 1,
    workdir: Path | None = None,
    falloff_errors: Callable[[CameraCalibration], dict[str, float]],
    run_fused: Callable[..., dict[str, Any]],
) -> dict[str, Any]:
    """Both paths on the example room; the figures of the module notes. ``falloff_errors``
    and ``run_fused``: the calibration bench's own (:mod:`space.apps.bench.calibration`)."""
    from space.calibration.inplace_room import calibrate_room_in_place_sim
    from space.calibration.room import calibrate_room_sim

    with tempfile.TemporaryDirectory(prefix="space-inplace-bench-") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        bench = _copy_room(EXAMPLE_ROOM, work / "bench")
        inplace = _copy_room(EXAMPLE_ROOM, work / "inplace")
        bench_cpu_s = None  # files already in the work folder: reused
        if not all(c.calibration.is_file() for c in bench.cameras):
            start = time.process_time()
            calibrate_room_sim(bench, None, seed=seed)
            bench_cpu_s = time.process_time() - start
        start = time.process_time()
        run = calibrate_room_in_place_sim(
            inplace, None, seed=seed, positions=positions, levels_ma=levels_ma,
            basics=basics_of(bench), report_dir=work / "report",
        )  # fmt: skip
        inplace_cpu_s = time.process_time() - start
        rooms = {"bench": bench, "inplace": inplace}
        falloff = {
            name: {c.id: falloff_errors(read_calibration(c.calibration)) for c in r.cameras}
            for name, r in rooms.items()
        }
        field = field_errors(rooms, places=places, repeats=repeats)
        geometry = geometry_errors(rooms)
        fused = None
        if fused_s > 0:
            fused = run_fused(bench, inplace, real_s=fused_s, workers=workers)
            fused = {
                "bench": fused["calibrated"],
                "inplace": fused["truth"],
                "ratio": {
                    k: (None if v in (None, 0) else 1.0 / v) for k, v in fused["ratio"].items()
                },
            }
        r = run.result
        return {
            "wave": {
                "positions": positions,
                "minutes": WAVE_S / 60,
                "levels_ma": list(levels_ma),
                "sightings": run.sightings,
            },
            "emitter_m": r.emitter.m,
            "emitter_sigma_m": r.sigma_m,
            "cpu_s": {
                "bench_path": bench_cpu_s,
                "inplace_wave_and_fit": inplace_cpu_s,
                "inplace_fit": run.fit_cpu_s,
            },
            "field": field,
            "ratio_field": field["inplace"]["rms_pct"] / field["bench"]["rms_pct"],
            "falloff_err_pct": falloff,
            "fused": fused,
            "geometry": geometry,
            "falloff_fit": {
                c: {
                    "sigma_45_pct": x.falloff.info().get("sigma_45deg_pct", math.nan),
                    "onset_deg": x.falloff.stop.get("onset_deg", math.nan),
                    "cameras_sharing": x.falloff.stop.get("cameras_sharing", 1),
                    "note": x.falloff.note,
                }
                for c, x in r.cameras.items()
            },
            "ranges_rms_pct": {
                c: 100 * float(np.sqrt(np.mean(x.range_residual_rel**2)))
                for c, x in r.cameras.items()
            },
        }


def _seconds(value: float | None) -> str:
    return "reused from the work folder" if value is None else f"{value:.0f} s"


def format_inplace(result: dict[str, Any]) -> str:
    w = result["wave"]
    f = result["field"]
    lines = [
        f"room calibrated in place: one wave of {w['positions']} positions "
        f"({w['minutes']:.1f} min) at {'/'.join(f'{x:g}' for x in w['levels_ma'])} mA, "
        f"{w['sightings']} sightings; emitter m = {result['emitter_m']:.3f} ± "
        f"{result['emitter_sigma_m']:.3f} (the lens's IRED: 1.000)",
        f"CPU: bench path {_seconds(result['cpu_s']['bench_path'])} (stack, bench, boards, "
        f"sweep, survey), in place {result['cpu_s']['inplace_wave_and_fit']:.0f} s (wave "
        f"rendered, measured and fitted; stacks and boards shared), of which the fit "
        f"{result['cpu_s']['inplace_fit']:.0f} s",
        "single camera across the field (IRED facing the camera, 2-6 m, same frames):",
    ]
    for name in ("bench", "inplace"):
        x = f[name]
        lines.append(
            f"  {name:8s} RMS {x['rms_pct']:.2f} %  mean {x['mean_pct']:+.2f} %  max "
            f"{x['max_pct']:.2f} %  ({x['brackets']} brackets)"
        )
    lines.append(f"  ratio in place / bench: {result['ratio_field']:.2f}")
    lines.append(
        "falloff against the lens's (%) at 10/20/30/40/45°, per camera: the bench's sweep | "
        "in place"
    )
    errors = result["falloff_err_pct"]
    for cam in errors["bench"]:
        cells = []
        for name in ("bench", "inplace"):
            e = errors[name][cam]
            values = " ".join(f"{e[a]:+.2f}" for a in ("10", "20", "30", "40", "45"))
            cells.append(f"{values} (to {e['max_deg']:.1f}°)")
        fit = result["falloff_fit"][cam]
        lines.append(
            f"  {cam}: {cells[0]} | {cells[1]}, σ at 45° {fit['sigma_45_pct']:.2f} %, stop "
            f"onset {fit['onset_deg']:.2f}° (shared by {fit['cameras_sharing']})"
        )
    fused = result["fused"]
    if fused is not None:
        lines.append("fused, the same frames (bench files | in-place files | ratio):")
        for key, title in (
            ("rmse_multi_m", "fusion, >= 2 cameras (mm)"),
            ("rmse_multi_snapshot_m", "point solver per bracket (mm)"),
            ("rel_err_single_pct", "fusion, 1 camera (% of range)"),
        ):
            b, i, r = fused["bench"].get(key), fused["inplace"].get(key), fused["ratio"].get(key)
            scale = 1e3 if key.endswith("_m") else 1.0
            b_text, i_text = ("-" if v is None else f"{scale * v:.3f}" for v in (b, i))
            ratio = "-" if r is None else f"{r:.2f}"
            lines.append(f"  {title:32s} {b_text:>8s} {i_text:>8s} {ratio:>6s}")
    lines.append("the files alone where the robots go, no noise (mm; camera errors: largest):")
    for name, g in result["geometry"].items():
        lines.append(
            f"  {name:8s} {g['rms_mm']:.3f} mm, after the best rigid transform "
            f"{g['after_rigid_mm']:.3f}, after the best similarity {g['after_similarity_mm']:.3f}"
            f"; centres {g['centre_max_mm']:.2f} mm, orientations {g['rotation_max_mdeg']:.0f} mdeg"
        )
    return "\n".join(lines)
