"""``space calibrate response``: an inverse response from an exposure stack, with its scores.

The stack is a frame folder (``--frames``, times in its ``frames.csv``) or a camera's own
files (``--images 'stack/*.jpg'``, times from each file's EXIF unless the folder has a
``frames.csv``). The command writes the calibration file's ``[response]`` with the linearity
scores of its inverse and of OpenCV's Debevec and Robertson on the same stack, per exposure
pair and overall, prints them, warns when its inverse is the worse one, and draws the report
PNG beside the file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

# The methods of :mod:`space.calibration.response`, named here so that building the parser
# imports nothing heavy (``space --help`` stays fast); a test holds the two equal.
METHODS = ("spline", "debevec", "robertson", "linear")


def add_response_arguments(p: argparse.ArgumentParser) -> None:
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--frames", type=Path, help="frame folder of one stack (frames.csv)")
    source.add_argument(
        "--images", help="glob of the stack's image files, times from EXIF ('stack/*.jpg')"
    )
    p.add_argument("--out", type=Path, required=True, help="calibration TOML to write")
    p.add_argument("--method", choices=METHODS, default="spline", help="inverse written")
    p.add_argument(
        "--linear",
        action="store_true",
        help="the camera is linear (gamma off): write a linear inverse",
    )
    p.add_argument("--dark", type=Path, default=None, help="dark frame for the black level")
    p.add_argument("--black-level", type=float, default=None, help="black level, grey levels")
    p.add_argument("--report", type=Path, default=None, help="report PNG (default: beside --out)")
    p.add_argument("--camera", default="", help="camera id recorded in the file")


def run_response(args: argparse.Namespace) -> int:
    from space.calibfile import CameraCalibration, write_calibration
    from space.calibration._response_images import read_image_stack
    from space.calibration._response_report import write_report
    from space.calibration.response import read_stack_folder
    from space.calibration.response_calibrate import calibrate_stack
    from space.errors import CalibrationError
    from space.frames import load_grey

    if args.frames is not None:
        images, exposures, names = read_stack_folder(args.frames)
        where, source = f"{args.frames}: ", "frames.csv"
    else:
        stack = read_image_stack(args.images)
        images, exposures, names = stack.images, stack.exposures_s, stack.names
        where, source = "", stack.source  # the errors name the files
    dark = load_grey(args.dark) if args.dark is not None else None
    try:
        calib = calibrate_stack(
            images,
            exposures,
            names,
            linear=args.linear or args.method == "linear",
            dark=dark,
            black_level=args.black_level,
            method=args.method,
        )
    except CalibrationError as exc:
        raise CalibrationError(f"{where}{exc}") from None
    info = {**calib.info(), "exposure_times_from": source}
    write_calibration(
        args.out,
        CameraCalibration(camera=args.camera, response=calib.fit.response, response_info=info),
    )
    report = write_report(args.report or args.out.with_suffix(".png"), calib)
    fit = calib.fit
    print(
        f"response ({fit.method}: {fit.model}, {fit.response.bits} bit) from "
        f"{len(calib.exposures_s)} exposures (times from {source}), linearity error "
        f"{fit.pairs.overall:.4f} -> {args.out}"
    )
    print("linearity error, median |log(g(M_long)/g(M_short)) - log(t_long/t_short)|:")
    for line in calib.lines():
        print(f"  {line}")
    print(f"report: {report}")
    return 0
