"""How close the simulated room calibration comes to the simulator's truth.

``python -m calibration.bench [--method survey|wand] [--json]`` calibrates the example room
from nothing (:func:`calibration.room.calibrate_room_sim`, captures rendered with their own
seeds), then compares every file with the truth that only this bench reads: focal length and
principal point, camera centres and orientations, the falloff V(θc) at several angles, and
the room check's agreement figures. CPU seconds are reported for the calibration.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from calibration.check import check_room
from calibration.room import calibrate_room_sim, pose_errors
from calibration.sim_sessions import true_pose
from space.calibfile import read_calibration
from space.config import dump_room, load_room
from space.sim import Emitter, SimCamera

EXAMPLE_ROOM = Path(__file__).resolve().parents[1] / "deploy" / "room.example.toml"
FALLOFF_ANGLES_DEG = (10.0, 20.0, 30.0, 40.0, 45.0)


def true_falloff(theta_rad: float) -> float:
    """The room profile's true off-axis transmission at ``theta_rad``."""
    a = theta_rad
    emitter = Emitter((3 * math.sin(a), 0.0, 3 * math.cos(a)), (-math.sin(a), 0.0, -math.cos(a)))
    return SimCamera("room", 5).capture([emitter], 0.002, full_frame=False).truth[0].falloff


def _falloff_err_pct(falloff, theta_deg: float) -> float:
    theta = math.radians(theta_deg)
    return 100 * (float(falloff(theta)) / true_falloff(theta) - 1)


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
                "falloff_err_pct": {f"{a:g}": _falloff_err_pct(calib.falloff, a)
                                    for a in FALLOFF_ANGLES_DEG},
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
        fall = " ".join(f"{a}°:{v:+.2f}%" for a, v in r["falloff_err_pct"].items())
        lines.append(
            f"  {camera}: fx {r['fx_err_pct']:+.3f} % fy {r['fy_err_pct']:+.3f} % "
            f"cx {r['cx_err_px']:+.2f} cy {r['cy_err_px']:+.2f} px | centre "
            f"{r['centre_err_mm']:.2f} mm, orientation {r['orientation_err_deg']:.4f}° | "
            f"falloff {fall}"
        )
    a = result["agreement"]
    lines.append(
        f"  check {'ok' if result['check_ok'] else 'NOT ok'}: ray miss {a['miss_mm']:.2f} mm, "
        f"reprojection {a['reproj_px']:.3f} px, range {a['range_pct']:.2f} % rms, 3D error "
        f"{a['error_mm']:.2f} mm"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", choices=("survey", "wand"), default="survey")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    result = run_bench(args.method, args.seed)
    print(json.dumps(result, default=float) if args.json else format_bench(result))


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
