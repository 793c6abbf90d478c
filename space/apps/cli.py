"""The ``space`` command: one entry point with subcommands.

Each subcommand's handler imports what it needs when it runs, so ``space --help`` stays fast.
Errors a user can cause (``SpaceError``) print one line and exit 2; no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from space.runtime import run_guarded


def _calibrate_response(args: argparse.Namespace) -> int:
    from space.calibration.response_command import run_response

    return run_response(args)


def _calibrate_radiometric(args: argparse.Namespace) -> int:
    from space.calibfile import MeasureSettings, read_calibration, write_calibration
    from space.calibration.radiometric import calibrate_radiometric
    from space.frames import read_frame_folder

    base = read_calibration(args.response)
    response = base.require_response(args.response)
    settings = MeasureSettings(
        roi_px=args.roi_px, subtract_background=not args.keep_background, combine=args.combine
    )
    result = calibrate_radiometric(
        read_frame_folder(args.frames), response, settings, args.reference_exposure_s
    )
    calib = base.with_(
        camera=args.camera or base.camera,
        radiometric=result.model,
        radiometric_info={"samples": len(result.samples.dt_s)},
        settings=settings,
        created="",
    )
    write_calibration(args.out, calib)
    k1, k3, k5, k6 = result.model.k
    print(
        f"k1={k1:.6g} k3={k3:.6g} k5={k5:.6g} k6={k6:.6g} from {len(result.samples.dt_s)} "
        f"samples, relative rms residual {100 * result.model.rel_model_sigma:.3f} % -> {args.out}"
    )
    for line in result.samples.excluded:
        print(f"  left out: {line}")
    return 0


def _measure(args: argparse.Namespace) -> int:
    from space.calibfile import read_calibration
    from space.frames import read_frame_folder
    from space.measure import measure_folder

    calib = read_calibration(args.calibration)
    results = measure_folder(read_frame_folder(args.frames), calib, str(args.calibration))
    for r in results:
        if args.json:
            print(json.dumps(r.to_json()))
        else:
            d = "no estimate" if r.distance_m is None else f"{r.distance_m:.4f} ± {r.sigma_m:.4f} m"
            flags = f"  [{', '.join(r.flags)}]" if r.flags else ""
            print(f"{r.camera} bracket {r.bracket}: {d} at ({r.u_px:.2f}, {r.v_px:.2f}) px{flags}")
    return 0


def _bench_paper(args: argparse.Namespace) -> int:
    from space.apps.bench.paper import format_report, run_paper_bench
    from space.calibfile import MeasureSettings

    settings = MeasureSettings(
        roi_px=args.roi_px, combine=args.combine, subtract_background=not args.keep_background
    )
    bench = run_paper_bench(
        args.workdir,
        profile=args.profile,
        renderer=args.renderer,
        seed=args.seed,
        settings=settings,
        budget_repeats=args.budget,
    )
    print(json.dumps(bench.to_json()) if args.json else format_report(bench))
    return 0


# Subcommands whose module defines add_arguments(parser) and run(args); the module is imported
# only when its subcommand runs, so one command does not pay for the others' imports.
MODULE_COMMANDS = {
    "demo": ("space.apps.demo", "the simulated room end to end: every node as its own process"),
    "router": ("space.nodes.router", "a Zenoh router for a room"),
    "camera": ("space.nodes.camera", "run one camera node"),
    "fusion": ("space.nodes.fusion", "run the fusion node: observations in, robot positions out"),
    "watch": ("space.apps.watch", "print robot positions as JSON lines"),
    "record": ("space.nodes.recorder", "log the room to Rerun (file, viewer or web viewer)"),
    "replay": ("space.apps.replay", "re-run fusion from a recording, or publish it again"),
    "keys": ("space.apps.keys", "a secure room's credentials and the router's access control"),
    "ros2": ("space.nodes.ros2", "publish the room's robots to ROS 2 (poses, odometry)"),
    "export": ("space.apps.export", "write a recording's positions as MCAP (ROS 2) or CSV"),
}


def _add_module_commands(sub: argparse._SubParsersAction, argv: list[str]) -> None:
    import importlib

    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in MODULE_COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(run=module.run)


def _bench_camera(args: argparse.Namespace) -> int:
    from space.apps.bench.camera import format_camera_bench, run_camera_bench

    result = run_camera_bench(seed=args.seed, repeats=args.repeats)
    print(json.dumps(result) if args.json else format_camera_bench(result))
    return 0


ROOM_CALIBRATION_COMMANDS = {
    "intrinsics": "intrinsics from chessboard, ChArUco or circle-grid images (OpenCV calibration)",
    "extrinsics": "camera poses: surveyed IRED points, tags, detections, or a wand-free session",
    "falloff": "the camera's off-axis falloff V(θc) from IRED captures across the image",
    "emitter": "an IRED's radiation pattern P(θe) from captures at several angles",
    "check": "what is missing, stale or inconsistent in a room's calibration files (--live: "
    "which camera of the running room needs its radiometry refitted)",
    "room": "calibrate every camera of a room (with --sim, from simulated sessions)",
}


def _add_room_calibration_commands(cal: argparse._SubParsersAction, argv: list[str]) -> None:
    words = [a for a in argv if not a.startswith("-")]
    chosen = words[1] if len(words) > 1 and words[0] == "calibrate" else None
    for name, help_text in ROOM_CALIBRATION_COMMANDS.items():
        p = cal.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            from space.calibration import commands

            getattr(commands, f"add_{name}_arguments")(p)
            p.set_defaults(run=getattr(commands, f"run_{name}"))


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="space", description="Multi-camera IRED positioning: calibrate, measure, run."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_module_commands(sub, sys.argv[1:] if argv is None else argv)

    cal = sub.add_parser("calibrate", help="produce calibration files").add_subparsers(
        dest="what", required=True, metavar="WHAT"
    )
    from space.calibration.response_command import add_response_arguments

    p = cal.add_parser("response", help="inverse camera response from an exposure stack")
    add_response_arguments(p)
    p.set_defaults(run=_calibrate_response)

    p = cal.add_parser("radiometric", help="differential-model k's from space.calibration captures")
    p.add_argument("--frames", type=Path, required=True, help="frame folder with distance_m")
    p.add_argument("--response", type=Path, required=True, help="TOML with a [response]")
    p.add_argument("--out", type=Path, required=True, help="calibration TOML to write")
    p.add_argument("--roi-px", type=int, default=100, help="ROI side in pixels (paper: 100)")
    p.add_argument("--combine", choices=("mean", "slope"), default="mean")
    p.add_argument(
        "--keep-background",
        action="store_true",
        help="keep the ROI's background in E_r (the paper's way; k5, k6 absorb it)",
    )
    p.add_argument("--reference-exposure-s", type=float, default=None)
    p.add_argument("--camera", default="")
    p.set_defaults(run=_calibrate_radiometric)
    _add_room_calibration_commands(cal, sys.argv[1:] if argv is None else argv)

    p = sub.add_parser("measure", help="distance per bracket of a frame folder")
    p.add_argument("--frames", type=Path, required=True)
    p.add_argument("--calibration", type=Path, required=True)
    p.add_argument("--json", action="store_true", help="JSON lines")
    p.set_defaults(run=_measure)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(
        dest="what", required=True, metavar="WHAT"
    )
    p = bench.add_parser("paper", help="the paper's protocol end to end in simulation")
    p.add_argument("--json", action="store_true")
    p.add_argument("--profile", default="paper")
    p.add_argument("--renderer", choices=("main", "alt"), default="main")
    p.add_argument("--seed", type=int, default=2009)
    p.add_argument("--roi-px", type=int, default=100)
    p.add_argument("--combine", choices=("mean", "slope"), default="mean")
    p.add_argument("--keep-background", action="store_true")
    p.add_argument(
        "--budget", type=int, default=0, metavar="N", help="N repeated brackets per distance"
    )
    p.add_argument("--workdir", type=Path, default=None, help="keep frame folders here")
    p.set_defaults(run=_bench_paper)

    p = bench.add_parser("camera", help="one bracket of spot measurement against a baseline")
    p.add_argument("--json", action="store_true")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--repeats", type=int, default=300, help="timed rounds (medians reported)")
    p.set_defaults(run=_bench_camera)

    # Benches whose options live in their own modules: imported only when that bench runs.
    words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
    for name, summary in (
        ("fusion", "fusion accuracy, identity, throughput and latency"),
        ("security", "what a secure room's router refuses; TLS's latency"),
        ("faults", "faults injected into a room of real processes"),
        ("ros2", "Zenoh position -> ROS 2 subscriber latency and losses"),
        ("solver", "batch point solver against solve_point and a numpy DLT, us per point"),
        ("ranges", "the fusion's range check on a camera whose ranges are scaled"),
    ):
        p = bench.add_parser(name, help=summary)
        if words[:2] == ["bench", name]:
            module = importlib.import_module(f"space.apps.bench.{name}")
            module.add_arguments(p)
            p.set_defaults(run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    return run_guarded(f"space {args.command}", lambda: args.run(args))


if __name__ == "__main__":
    sys.exit(main())
