"""How close the simulated room calibration comes to the simulator's truth.

``python -m space.apps.bench.calibration [--method survey|wand] [--json]`` calibrates the
example room from nothing (:func:`space.calibration.room.calibrate_room_sim`, captures rendered
with their own seeds), then compares every file with the truth that only this bench reads: focal
length and principal point, camera centres and orientations, the falloff V(θc) at several
angles, and the room check's agreement figures. CPU seconds are reported for the calibration.

``python -m space.apps.bench.calibration --in-place [--json]``: the room calibrated from one
wand wave beside the bench-and-sweep path, on the same rendered frames
(:mod:`space.apps.bench.calibration_inplace`).

``python -m space.apps.bench.calibration --fused [--real-s S] [--json]``: the fused 3D error of
the room with calibrated parameters against its error with the true ones. The same rendered
frames (every camera for ``real_s``, then each alone for ``single_s``) go through two camera
steps per camera, one with the calibrated files and one with truth files measuring E_r alike
(:mod:`space.calibration.truthfiles`), then through the fusion and the per-bracket solvers
(:func:`space.apps.bench.fusion.score_frames`). The calibrated step picks the exposures, as the
node would. Figures of both and their ratios: ``rmse_multi_m`` (the fusion's published
positions, two or more cameras), ``rmse_multi_snapshot_m`` (the point solver on each bracket's
spots grouped with the other cameras' nearest in time: no tracking), ``rmse_multi_dlt_m`` and
``rel_err_single_pct``. Then the same with the robots parked at a few places and the cameras
synchronised (``--stops``, ``--each-s``): a moving IRED's spot and unsynchronised cameras cost
the per-bracket solvers millimetres no calibration removes; parked, what remains is the
centroids' noise and the calibration.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from space.apps.bench.fusion import Frame, calibrated_room, score_rendered, single_windows
from space.calibfile import read_calibration
from space.calibration import truthfiles
from space.calibration.check import check_room
from space.calibration.offaxis import image_max_theta_rad
from space.calibration.room import calibrate_room_sim, pose_errors
from space.calibration.sim_sessions import true_pose
from space.config import EXAMPLE_ROOM, LineTrajectory, RoomConfig, dump_room, load_room
from space.sim import SimCamera

FALLOFF_ANGLES_DEG = (10.0, 20.0, 30.0, 40.0, 45.0, 47.0)
RATIO_KEYS = ("rmse_multi_m", "rmse_multi_snapshot_m", "rmse_multi_dlt_m", "rel_err_single_pct")
FUSED_START_NS = 2_000 * 10**9
CAMERA_PHASE_S = 0.0071  # cameras' brackets start this much apart
PARKED_PERIOD_S = 1.0
POOL_COUNTS = {
    "rmse_multi_m": "multi_positions",
    "rmse_multi_snapshot_m": "dlt_points",
    "rmse_multi_dlt_m": "dlt_points",
    "rel_err_single_pct": "single_positions",
}


def true_falloff(theta_rad: float) -> float:
    """The room profile's true off-axis transmission at ``theta_rad``."""
    return float(truthfiles.true_falloff(SimCamera("room", 5), np.array([theta_rad]))[0])


def _falloff_err_pct(falloff, theta_deg: float) -> float:
    theta = math.radians(theta_deg)
    return 100 * (float(falloff(theta)) / true_falloff(theta) - 1)


def falloff_errors(calib) -> dict[str, float]:
    """A calibration's falloff against the truth: % error at FALLOFF_ANGLES_DEG, at the
    last calibrated angle (``max``) and at the image's largest θc (``corner``, beyond the
    calibrated range: the model carried on), with the corner's angle and true V."""
    errors = {f"{a:g}": _falloff_err_pct(calib.falloff, a) for a in FALLOFF_ANGLES_DEG}
    last_deg = math.degrees(calib.falloff.max_theta_rad)
    corner_deg = math.degrees(image_max_theta_rad(calib.intrinsics))
    true_corner = true_falloff(math.radians(corner_deg))
    return {
        **errors,
        "max": _falloff_err_pct(calib.falloff, last_deg),
        "corner": _falloff_err_pct(calib.falloff, corner_deg),
        "max_deg": last_deg,
        "corner_deg": corner_deg,
        "corner_true": true_corner,
        "corner_abs": float(calib.falloff(math.radians(corner_deg))) - true_corner,
    }


def run_bench(method: str = "survey", seed: int = 7) -> dict:
    with tempfile.TemporaryDirectory(prefix="space-calib-bench-") as tmp:
        room = load_room(EXAMPLE_ROOM)
        config = dump_room(room, Path(tmp) / "room.toml")
        room = load_room(config)
        start = time.process_time()
        calibrate_room_sim(room, None, seed=seed, extrinsics=method)
        cpu_s = time.process_time() - start
        truth = SimCamera("room").true_intrinsics
        cameras = {}
        for cam in room.cameras:
            calib = read_calibration(cam.calibration)
            k = calib.intrinsics
            centre_m, angle_deg = pose_errors(calib.extrinsics, true_pose(cam))
            cameras[cam.id] = {
                "fx_err_pct": 100 * (k.fx / truth.fx - 1),
                "fy_err_pct": 100 * (k.fy / truth.fy - 1),
                "cx_err_px": k.cx - truth.cx,
                "cy_err_px": k.cy - truth.cy,
                "centre_err_mm": 1e3 * centre_m,
                "orientation_err_deg": angle_deg,
                "extrinsics_rms_px": calib.extrinsics_info.get("rms_px"),
                "falloff_model": calib.falloff_info.get("fit", "polynomial"),
                "falloff_err_pct": falloff_errors(calib),
            }  # fmt: skip
        report = check_room(room)
        return {
            "method": method,
            "cpu_s": cpu_s,
            "cameras": cameras,
            "check_ok": report.ok,
            "agreement": report.summary(),
        }


def format_bench(result: dict) -> str:
    lines = [f"room calibration ({result['method']}), {result['cpu_s']:.1f} s CPU"]
    for camera, r in result["cameras"].items():
        f = r["falloff_err_pct"]
        fall = " ".join(f"{a:g}°:{f[f'{a:g}']:+.2f}%" for a in FALLOFF_ANGLES_DEG)
        fall += (
            f" last spot {f['max_deg']:.1f}°:{f['max']:+.2f}% corner {f['corner_deg']:.1f}°: "
            f"{f['corner']:+.0f}% (V {f['corner_true']:.3f}{f['corner_abs']:+.3f})"
        )
        lines.append(
            f"  {camera}: fx {r['fx_err_pct']:+.3f} % fy {r['fy_err_pct']:+.3f} % "
            f"cx {r['cx_err_px']:+.2f} cy {r['cy_err_px']:+.2f} px | centre "
            f"{r['centre_err_mm']:.2f} mm, orientation {r['orientation_err_deg']:.4f}° | "
            f"falloff ({r['falloff_model']}) {fall}"
        )
    a = result["agreement"]
    lines.append(
        f"  check {'ok' if result['check_ok'] else 'NOT ok'}: ray miss {a['miss_mm']:.2f} mm, "
        f"reprojection {a['reproj_px']:.3f} px, range {a['range_pct']:.2f} % rms, 3D error "
        f"{a['error_mm']:.2f} mm"
    )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- fused


def render_two_ways(
    args: tuple[str, str, str, int, float, float, float],
) -> tuple[list[Frame], list[Frame]]:
    """Worker: one camera's rendered brackets, each through the camera step of the first
    room config (which picks the exposures) and through that of the second; ``args``:
    (config, other config, camera id, start_ns, real_s, single_s, phase_s). The camera
    renders only while live (:func:`space.apps.bench.fusion.single_windows`)."""
    from space.camera_step import make_step
    from space.sources.clock import SimulatedClock
    from space.sources.sim import SimFrameSource

    config, other_config, camera_id, start_ns, real_s, single_s, phase_s = args
    room, other = load_room(config), load_room(other_config)
    live = single_windows(room.camera_ids, real_s, single_s)
    clock = SimulatedClock(start_ns + round(phase_s * 1e9))
    source = SimFrameSource(room, camera_id, clock=clock)
    source.open()
    steps = (make_step(room, camera_id), make_step(other, camera_id))
    period_ns = round(1e9 / (room.camera(camera_id).bracket.rate_hz or 25.0))
    end_ns = start_ns + round((real_s + single_s) * 1e9)
    next_ns = clock.now_ns()
    out: tuple[list[Frame], list[Frame]] = ([], [])
    while next_ns < end_ns:
        clock.sleep_until(next_ns)
        next_ns += period_ns
        if not live(camera_id, (clock.now_ns() - start_ns) / 1e9):
            continue
        captures = source.capture_bracket(steps[0].exposures_s)
        next_ns = max(next_ns, clock.now_ns())
        images = [c.image for c in captures]
        exposures = [c.exposure_s for c in captures]
        stamps = [c.timestamp_ns for c in captures]
        for step, frames in zip(steps, out, strict=True):
            obs = step.process(images, exposures, stamps).observation
            middle = min(captures, key=lambda c: abs(c.timestamp_ns - obs.timestamp_ns)).truth
            truth_px = {
                r: (px if seen else np.full(2, np.nan))
                for r, px, seen in zip(
                    middle.robot_ids, middle.pixel_px, middle.in_image, strict=True
                )
            }
            frames.append(Frame(obs, truth_px))
    source.close()
    return out


def ratios(calibrated: dict[str, Any], truth: dict[str, Any]) -> dict[str, float | None]:
    """``calibrated[key] / truth[key]`` for each of RATIO_KEYS (None where either is missing
    or the truth's is 0)."""
    out: dict[str, float | None] = {}
    for key in RATIO_KEYS:
        c, t = calibrated.get(key), truth.get(key)
        out[key] = None if c is None or not t else float(c) / float(t)
    return out


def _render_all(
    calibrated: RoomConfig,
    truth: RoomConfig,
    *,
    real_s: float,
    single_s: float,
    synchronised: bool,
    workers: int,
    start_ns: int = FUSED_START_NS,
) -> tuple[list[Frame], list[Frame]]:
    phase_s = 0.0 if synchronised else CAMERA_PHASE_S
    jobs = [
        (str(calibrated.path), str(truth.path), c.id, start_ns, real_s, single_s, phase_s * i)
        for i, c in enumerate(calibrated.cameras)
    ]
    if workers <= 1:
        per_camera = [render_two_ways(job) for job in jobs]
    else:
        spawn = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=spawn) as pool:
            per_camera = list(pool.map(render_two_ways, jobs))
    return [f for c, _ in per_camera for f in c], [f for _, t in per_camera for f in t]


def run_fused(
    calibrated: RoomConfig,
    truth: RoomConfig,
    *,
    real_s: float,
    single_s: float = 0.0,
    synchronised: bool = False,
    workers: int = 1,
) -> dict[str, Any]:
    """Render ``real_s`` + ``single_s`` of the room once, run it through both rooms' camera
    steps and fusion (see the module notes); ``calibrated`` and ``truth``: the same room with
    calibrated and with truth files. ``synchronised``: every camera starts its brackets at
    the same instants (otherwise ``CAMERA_PHASE_S`` apart, as unsynchronised cameras do).
    Returns both scores, their ratios and the settings."""
    frames = _render_all(
        calibrated, truth, real_s=real_s, single_s=single_s, synchronised=synchronised,
        workers=workers,
    )  # fmt: skip
    duration_s = real_s + single_s
    scores = {
        "calibrated": score_rendered(calibrated, frames[0], duration_s),
        "truth": score_rendered(truth, frames[1], duration_s),
    }
    return {
        **scores,
        "ratio": ratios(scores["calibrated"], scores["truth"]),
        "settings": {
            "real_s": real_s,
            "single_s": single_s,
            "synchronised": synchronised,
            "cameras": len(calibrated.cameras),
        },
    }


def parked(room: RoomConfig, time_s: float, path: Path) -> RoomConfig:
    """``room`` with every robot standing still where its path has it at ``time_s``, written
    to ``path`` (its calibration files stay where they are)."""
    robots = []
    for robot in room.robots:
        xy = tuple(float(x) for x in robot.position_m(time_s)[:2])
        robots.append(
            dataclasses.replace(robot, trajectory=LineTrajectory(xy, xy, PARKED_PERIOD_S))
        )
    return load_room(dump_room(dataclasses.replace(room, robots=tuple(robots)), path))


def _pool(scores: list[dict[str, Any]]) -> dict[str, Any]:
    """RMS figures of several runs pooled by their counts."""
    out: dict[str, Any] = {}
    for key, count in POOL_COUNTS.items():
        n = sum(s[count] for s in scores if s[key] is not None)
        sq = sum(s[count] * s[key] ** 2 for s in scores if s[key] is not None)
        out[key] = math.sqrt(sq / n) if n else None
        out[count] = n
    flags = sum((Counter(s["spot_flags"]) for s in scores), Counter())
    out["spot_flags"] = dict(sorted(flags.items()))
    return out


def run_parked(
    calibrated: RoomConfig,
    truth: RoomConfig,
    *,
    stops: int = 5,
    each_s: float = 2.0,
    workers: int = 1,
) -> dict[str, Any]:
    """Calibration's own share of the error: the robots parked at ``stops`` places along
    their paths (evenly over the longest path's period), ``each_s`` of synchronised brackets
    at each, the same frames through both calibrations as in :func:`run_fused`. A moving
    IRED's spot is smeared over a bracket's frames, which costs millimetres that no
    calibration removes; parked, what remains is the centroids' noise and the calibration."""
    period_s = max((r.trajectory.period_s for r in calibrated.robots if r.trajectory), default=1)
    runs: dict[str, list[dict[str, Any]]] = {"calibrated": [], "truth": []}
    for k in range(stops):
        time_s = (k + 0.5) / stops * period_s
        with tempfile.TemporaryDirectory(prefix="space-parked-") as tmp:
            rooms = {
                name: parked(room, time_s, Path(tmp) / f"{name}.toml")
                for name, room in (("calibrated", calibrated), ("truth", truth))
            }
            frames = _render_all(
                rooms["calibrated"], rooms["truth"], real_s=each_s, single_s=0.0,
                synchronised=True, workers=workers,
            )  # fmt: skip
        for (name, room), got in zip(rooms.items(), frames, strict=True):
            runs[name].append(score_rendered(room, got, each_s))
    pooled = {name: _pool(scores) for name, scores in runs.items()}
    return {
        **pooled,
        "ratio": ratios(pooled["calibrated"], pooled["truth"]),
        "settings": {
            "stops": stops,
            "each_s": each_s,
            "cameras": len(calibrated.cameras),
            "bind_s": calibrated.fusion.identity_bind_cycles
            * calibrated.fusion.identity_cycle_ns
            / 1e9,
        },
    }


def run_fused_bench(
    config: str | Path = EXAMPLE_ROOM,
    *,
    real_s: float = 10.0,
    single_s: float = 0.0,
    synchronised: bool = False,
    stops: int = 5,
    each_s: float = 2.0,
    workers: int = 1,
    workdir: str | Path | None = None,
) -> dict[str, Any]:
    """:func:`run_fused` (``"moving"``) and :func:`run_parked` (``"parked"``, skipped when
    ``stops`` is 0) on the room of ``config``: calibrated files from simulated sessions
    (:func:`space.apps.bench.fusion.calibrated_room`, never the files beside ``config``, which
    may be older than the calibration code) and truth files measuring E_r as the calibrated
    ones do, both made in ``workdir`` (kept and reused there; a temporary folder if None)."""
    room = load_room(config)
    with tempfile.TemporaryDirectory(prefix="space-calib-fused-") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        folder = work / "calibrated"
        folder.mkdir(parents=True, exist_ok=True)
        fresh = tuple(
            dataclasses.replace(c, calibration=folder / "calibration" / f"{c.id}.toml")
            for c in room.cameras
        )
        redirected = dump_room(dataclasses.replace(room, cameras=fresh), folder / "room.toml")
        calibrated = calibrated_room(load_room(redirected), folder)
        settings = {c.id: read_calibration(c.calibration).settings for c in calibrated.cameras}
        truth = truthfiles.truth_room(room, work / "truth", settings=settings)
        moving = run_fused(
            calibrated, truth, real_s=real_s, single_s=single_s, synchronised=synchronised,
            workers=workers,
        )  # fmt: skip
        still = (
            run_parked(calibrated, truth, stops=stops, each_s=each_s, workers=workers)
            if stops > 0
            else None
        )
    return {"moving": moving, "parked": still}


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{1e3 * value:.2f} mm"


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f} %"


def _table(result: dict[str, Any]) -> list[str]:
    c, t, r = result["calibrated"], result["truth"], result["ratio"]
    lines = [f"  {'':34s} {'calibrated':>12s} {'true':>12s} {'ratio':>7s}"]
    rows = (
        ("rmse_multi_m", "fusion, >= 2 cameras", _mm),
        ("rmse_multi_snapshot_m", "point solver per bracket", _mm),
        ("rmse_multi_dlt_m", "DLT per bracket", _mm),
        ("rel_err_single_pct", "fusion, 1 camera (of range)", _pct),
    )
    for key, title, fmt in rows:
        ratio = "-" if r[key] is None else f"{r[key]:.2f}"
        lines.append(f"  {title:34s} {fmt(c[key]):>12s} {fmt(t[key]):>12s} {ratio:>7s}")
    lines.append(f"  spot flags: calibrated {c['spot_flags']}, true {t['spot_flags']}")
    return lines


def format_fused(result: dict[str, Any]) -> str:
    """A human-readable report of :func:`run_fused_bench`."""
    m = result["moving"]
    s = m["settings"]
    lines = [
        f"fused 3D error, calibrated vs true parameters, the same frames through both "
        f"({s['cameras']} cameras)",
        f"robots moving: {s['real_s']:g} s all cameras + {s['single_s']:g} s one at a time, "
        f"{'synchronised' if s['synchronised'] else 'unsynchronised'} cameras",
        *_table(m),
    ]
    p = result["parked"]
    if p is not None:
        ps = p["settings"]
        lines += [
            f"robots parked at {ps['stops']} place{'s' * (ps['stops'] != 1)}, "
            f"{ps['each_s']:g} s each, synchronised "
            "(calibration's own share):",
            *_table(p),
        ]
        if p["calibrated"]["rmse_multi_m"] is None:
            lines.append(
                f"  (the fusion names a robot after {ps['bind_s']:g} s of its code; park longer "
                "for a fused figure)"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", choices=("survey", "wand"), default="survey")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--fused", action="store_true", help="calibrated vs true, fused")
    parser.add_argument("--config", type=Path, default=EXAMPLE_ROOM, help="room TOML (--fused)")
    parser.add_argument("--real-s", type=float, default=10.0, help="all cameras (--fused)")
    parser.add_argument("--single-s", type=float, default=0.0, help="one at a time (--fused)")
    parser.add_argument(
        "--synchronised", action="store_true", help="cameras bracket at the same instants"
    )
    parser.add_argument("--stops", type=int, default=5, help="parked scenes; 0 skips (--fused)")
    parser.add_argument("--each-s", type=float, default=2.0, help="per parked scene (--fused)")
    parser.add_argument("--workers", type=int, default=1, help="rendering processes (--fused)")
    parser.add_argument("--workdir", type=Path, default=None, help="keep files here (--fused)")
    parser.add_argument(
        "--in-place", action="store_true", help="the room calibrated from one wave, beside"
    )
    parser.add_argument("--positions", type=int, default=None, help="wave positions (--in-place)")
    parser.add_argument("--places", type=int, default=8, help="field places per camera")
    args = parser.parse_args(argv)
    if args.in_place:
        from space.apps.bench.calibration_inplace import format_inplace, run_inplace_bench

        extra = {} if args.positions is None else {"positions": args.positions}
        result = run_inplace_bench(
            seed=args.seed, places=args.places, fused_s=args.real_s, workers=args.workers,
            workdir=args.workdir, falloff_errors=falloff_errors, run_fused=run_fused, **extra,
        )  # fmt: skip
        print(json.dumps(result, default=float) if args.json else format_inplace(result))
        return
    if args.fused:
        result = run_fused_bench(
            args.config, real_s=args.real_s, single_s=args.single_s,
            synchronised=args.synchronised, stops=args.stops, each_s=args.each_s,
            workers=args.workers, workdir=args.workdir,
        )  # fmt: skip
        print(json.dumps(result, default=float) if args.json else format_fused(result))
        return
    result = run_bench(args.method, args.seed)
    print(json.dumps(result, default=float) if args.json else format_bench(result))


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
