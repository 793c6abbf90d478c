"""``space calibrate room --in-place``: one wand wave calibrates the room's radiometry,
falloff, emitter pattern and poses (:mod:`space.calibration.inplace_room`).

For a real room: each camera's calibration file (named by the room config) holds its
``[response]`` and ``[intrinsics]``; ``--frames`` is the wave's frame folder (every camera, one
bracket number per IRED position, ``current_ma`` per bracket, a ``point`` column naming the
floor marks) and ``--survey`` the marks' coordinates. With ``--sim`` the example room's
simulated cameras render their response stacks, board views and the wave first.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from space.calibfile import MeasureSettings, read_calibration
from space.errors import CalibrationError


def add_inplace_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--in-place",
        action="store_true",
        help="radiometry, falloff, emitter and poses from one wand wave",
    )
    p.add_argument("--frames", type=Path, default=None, help="the wave's frame folder (--in-place)")
    p.add_argument(
        "--survey",
        type=Path,
        default=None,
        help="floor marks CSV (default: survey.csv in --frames)",
    )
    p.add_argument(
        "--scale",
        choices=("floor", "distance"),
        default="floor",
        help="metric scale from the floor marks or a known distance (--in-place)",
    )
    p.add_argument("--known-distance", nargs=3, metavar=("A", "B", "METRES"), default=None)
    p.add_argument("--roi-px", type=int, default=40, help="ROI side the nodes will measure with")
    p.add_argument(
        "--half-angle-deg",
        type=float,
        default=60.0,
        help="the IRED datasheet's half-angle: the emitter fit's start",
    )
    p.add_argument(
        "--emitter-out",
        type=Path,
        default=None,
        help="emitter TOML to write (default emitter.toml beside the files)",
    )
    p.add_argument("--positions", type=int, default=1500, help="wave positions (--in-place --sim)")
    p.add_argument("--levels-ma", type=float, nargs="+", default=[5.0, 3.0],
                   help="drive currents switched during the wave (--in-place --sim)")  # fmt: skip


def known_distance(args: argparse.Namespace) -> tuple[str, str, float] | None:
    """``--known-distance A B METRES`` as (A, B, metres), or None."""
    if args.known_distance is None:
        return None
    a, b, metres = args.known_distance
    try:
        length = float(metres)
    except ValueError:
        raise CalibrationError(f"--known-distance {a} {b} {metres}: not metres") from None
    if not length > 0:
        raise CalibrationError(f"--known-distance {a} {b} {metres}: the distance must be > 0")
    return a, b, length


def _say(*lines: str) -> None:
    for line in lines:
        print(line)


def _progress(message: str) -> None:
    print(f"  … {message}", file=sys.stderr, flush=True)


def run_inplace(args: argparse.Namespace) -> int:
    from space.calibration.extrinsics import read_survey
    from space.calibration.inplace_room import calibrate_room_in_place_sim, fit_room_in_place
    from space.calibration.sim_sessions import floor_marks, write_survey
    from space.config import load_room
    from space.frames import read_frame_folder
    from space.offaxis import EmitterPattern

    room = load_room(args.config)
    start = time.process_time()
    if args.sim:
        if args.frames is not None:
            from space.calibration.inplace_room import render_wave

            render_wave(room, args.frames, seed=args.seed, positions=args.positions,
                        levels_ma=args.levels_ma)  # fmt: skip
            marks = floor_marks(room)
            write_survey(args.frames / "survey.csv", np.array(list(marks.values())), list(marks))
        else:
            run = calibrate_room_in_place_sim(room, args.out, seed=args.seed,
                                              work_dir=args.work, positions=args.positions,
                                              levels_ma=args.levels_ma, report_dir=args.report,
                                              progress=_progress)  # fmt: skip
            return _summary(run, time.process_time() - start, _say)
    if args.frames is None:
        raise CalibrationError("in-place: give --frames DIR, the wave's frame folder (or --sim)")
    settings = MeasureSettings(roi_px=args.roi_px)
    calibs = {}
    for cam in room.cameras:
        calib = read_calibration(cam.calibration)
        if calib.radiometric is None:
            calib = calib.with_(settings=settings)
        calibs[cam.id] = calib
    marks = read_survey(args.survey or args.frames / "survey.csv")
    folder = read_frame_folder(args.frames)
    _progress(f"measuring {len(folder.brackets())} camera-brackets, then fitting in place")
    run = fit_room_in_place(
        room, folder, calibs, marks, out_dir=args.out, emitter_path=args.emitter_out,
        emitter=EmitterPattern.from_half_angle(args.half_angle_deg), scale=args.scale,
        known_distance=known_distance(args), report_dir=args.report,
    )  # fmt: skip
    return _summary(run, time.process_time() - start, _say)


def _summary(run, cpu_s: float, say) -> int:
    r = run.result
    say(f"in place: {run.sightings} sightings; emitter cos^m, m = {r.emitter.m:.3f} ± "
        f"{r.sigma_m:.3f} (half-angle {r.half_angle_deg:.1f}°) -> {run.emitter_path}")  # fmt: skip
    for camera, path in run.written.items():
        c = r.cameras[camera]
        k = c.fit.model
        info = c.radiometric_info()
        say(f"{camera}: k1 {k.k[0]:.5g} k3 {k.k[1]:.5g} k5 {k.k[2]:.4g} k6 {k.k[3]:.4g}, "
            f"scatter {100 * k.rel_model_sigma:.2f} %, ranges {100 * info['range_rms_rel']:.2f} "
            f"% rms over {c.distances_m[0]:.1f}-{c.distances_m[1]:.1f} m at "
            f"{'/'.join(f'{x:g}' for x in c.currents_ma)} mA; falloff ({c.falloff.model}) to "
            f"{np.degrees(c.falloff.falloff.max_theta_rad):.0f}° -> {path}")  # fmt: skip
        if c.falloff.note:
            say(f"  {camera}: {c.falloff.note}")
    for report in run.reports:
        say(f"  report: {report}")
    say(f"  {cpu_s:.0f} s CPU in all, the fit {run.fit_cpu_s:.0f} s")
    return 0
