"""Command-line front ends of the calibration procedures (``space calibrate …``).

Each command is an ``add_*_arguments(parser)`` and a ``run_*(args) -> int`` pair; ``COMMANDS``
lists them by subcommand name for the ``space`` entry point. Every command reads and writes
the files a person keeps (images, frame folders, a survey CSV, calibration TOML files), adds
its section to an existing calibration file rather than replacing the file, prints what it
found and left out, and with ``--report DIR`` writes PNG reports. ``--sim`` first renders the
procedure's captures for the example room's simulated cameras into the input paths.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from space.calibfile import CameraCalibration, read_calibration, write_calibration
from space.calibration.inplace_command import add_inplace_arguments, run_inplace
from space.calibration.inplace_command import known_distance as _known_distance
from space.calibration.progress import bar
from space.errors import CalibrationError

BoardArg = tuple[int, int]


def _board_size(text: str) -> BoardArg:
    try:
        cols, rows = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not COLSxROWS, like 9x6") from None
    return cols, rows


def _load_or_new(path: Path, camera: str = "") -> CameraCalibration:
    return read_calibration(path) if path.exists() else CameraCalibration(camera=camera)


def _say(*lines: str) -> None:
    for line in lines:
        print(line)


def _progress(message: str) -> None:
    print(f"  … {message}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ intrinsics


def add_intrinsics_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--images", help="glob of the board images, e.g. 'boards/*.png'")
    p.add_argument(
        "--board",
        type=_board_size,
        required=True,
        help="chessboard inner corners COLSxROWS (ChArUco: squares; circle grid: circles per "
        "row x rows)",
    )
    p.add_argument(
        "--square-m",
        type=float,
        required=True,
        help="square side in metres (circle grid: spacing between centres; asymmetric: half "
        "the distance between neighbours in a row, as OpenCV)",
    )
    p.add_argument(
        "--out", type=Path, required=True, help="calibration TOML to add [intrinsics] to"
    )
    p.add_argument("--charuco", action="store_true", help="the board is a ChArUco board")
    p.add_argument("--marker-m", type=float, default=None, help="ChArUco marker side (m)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco ArUco dictionary")
    p.add_argument("--circles", action="store_true", help="the board is a circle grid")
    p.add_argument("--asymmetric", action="store_true", help="circle grid: asymmetric layout")
    p.add_argument("--diameter-m", type=float, default=None,
                   help="circle diameter (m); default half the spacing")  # fmt: skip
    p.add_argument(
        "--polarity",
        choices=("dark", "bright", "auto"),
        default="auto",
        help="circle grid: dark circles on a bright sheet, bright (backlit, retro-reflective) "
        "on a dark ground, or try both",
    )
    p.add_argument("--fix-k3", action="store_true", help="keep k3 at 0 (few or narrow views)")
    p.add_argument(
        "--fix-principal-point",
        action="store_true",
        help="hold the principal point at the image centre (narrow view sets)",
    )
    p.add_argument(
        "--fix-aspect-ratio",
        action="store_true",
        help="hold fx = fy (square pixels; narrow view sets)",
    )
    p.add_argument("--max-focal-sigma-rel", type=float, default=0.01,
                   help="refuse a fit whose focal length σ exceeds this share of it")  # fmt: skip
    p.add_argument("--camera", default="", help="camera id recorded in a new file")
    p.add_argument("--report", type=Path, default=None, help="folder for PNG reports")
    p.add_argument(
        "--sim",
        type=Path,
        default=None,
        metavar="DIR",
        help="first render simulated board views into DIR (and use them)",
    )
    p.add_argument("--profile", default="room", help="simulator profile for --sim")
    p.add_argument("--seed", type=int, default=1, help="simulator seed for --sim")
    p.add_argument("--views", type=int, default=14, help="views to render with --sim")  # fmt: skip


def run_intrinsics(args: argparse.Namespace) -> int:
    from space.calibration.circlegrid import CircleGrid
    from space.calibration.intrinsics import CharucoSpec, Chessboard, calibrate_intrinsics
    from space.calibration.report import coverage_png, reprojection_png
    from space.frames import load_grey

    cols, rows = args.board
    if args.circles:
        if args.charuco:
            raise CalibrationError("intrinsics: a board is ChArUco or a circle grid, not both")
        board = CircleGrid(cols, rows, args.square_m, args.diameter_m or 0.5 * args.square_m,
                           asymmetric=args.asymmetric, polarity=args.polarity)  # fmt: skip
    elif args.charuco:
        board = CharucoSpec(cols, rows, args.square_m, args.marker_m or 0.7 * args.square_m,
                            args.dictionary)  # fmt: skip
    else:
        board = Chessboard(cols, rows, args.square_m)
    pattern = args.images
    if args.sim is not None:
        from space.calibration.sim_sessions import render_board_views, render_charuco_views

        render = render_charuco_views if args.charuco else render_board_views
        render(args.sim, board, profile=args.profile, seed=args.seed, views=args.views,
               camera_id=args.camera or "cam0")  # fmt: skip
        pattern = str(args.sim / "board_*.png")
    if not pattern:
        raise CalibrationError("intrinsics: give --images GLOB (or --sim DIR)")
    files = sorted(glob.glob(pattern))
    if not files:
        raise CalibrationError(f"intrinsics: no files match {pattern!r}")
    images = [(Path(f).name, load_grey(Path(f))) for f in files]
    result = calibrate_intrinsics(images, board, fix_k3=args.fix_k3,
                                  fix_principal_point=args.fix_principal_point,
                                  fix_aspect_ratio=args.fix_aspect_ratio,
                                  max_focal_sigma_rel=args.max_focal_sigma_rel)  # fmt: skip
    calib = _load_or_new(args.out, args.camera)
    calib = calib.with_(intrinsics=result.intrinsics, intrinsics_info=result.info(), created="")
    write_calibration(args.out, calib)
    k = result.intrinsics
    _say(
        f"intrinsics from {len(result.used)} of {len(images)} images of the {board.name}:",
        f"  fx {k.fx:.2f} ± {result.sigma.get('fx', 0):.2f}, fy {k.fy:.2f}, "
        f"cx {k.cx:.2f} ± {result.sigma.get('cx', 0):.2f}, cy {k.cy:.2f} px; "
        f"distortion {np.round(k.distortion, 5).tolist()}",
        f"  rms_px {result.rms_px:.4f}, image coverage {100 * result.coverage:.0f} %"
        f"{', fixed: ' + ', '.join(result.fixed) if result.fixed else ''} -> {args.out}",
    )
    for v in result.views:
        state = f"{v.rms_px:.3f} px" if v.used else f"left out: {v.reason}"
        _say(f"  {v.name}: {v.corners} corners, {state}")
    if args.report:
        path = reprojection_png(args.report / "intrinsics_residuals.png", result.points_px,
                                result.residuals_px, k.width, k.height)  # fmt: skip
        cover = coverage_png(args.report / "intrinsics_coverage.png", result)
        _say(f"  report: {path}, {cover}")
    return 0


# ------------------------------------------------------------------------------ extrinsics


def add_extrinsics_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="room TOML (cameras' files)")
    p.add_argument("--frames", type=Path, default=None, help="frame folder of the session")
    p.add_argument("--method", choices=("survey", "wand"), default="survey")
    p.add_argument(
        "--tags",
        type=Path,
        default=None,
        metavar="SURVEY.csv",
        help="a surveyed tag object: CSV tag,x_m,y_m,z_m of each tag's centre; its images come "
        "from --images CAMERA=GLOB (or its detections from --detections)",
    )
    p.add_argument(
        "--images",
        action="append",
        default=[],
        metavar="CAMERA=GLOB",
        help="--tags: one camera's images of the tag object (repeat per camera)",
    )
    p.add_argument(
        "--dictionary",
        default="DICT_APRILTAG_36h11",
        help="--tags: OpenCV tag dictionary (AprilTag families included)",
    )
    p.add_argument(
        "--detections",
        action="append",
        default=[],
        type=Path,
        metavar="PATH",
        help="pixels another tool found instead of frames: a CSV camera,point,u_px,v_px "
        "[,frame,timestamp_ns], a braid-april-cal AprilTag CSV, or an MCSC folder "
        "(points.dat, IdMat.dat, Res.dat, camera_order.txt); repeatable",
    )
    p.add_argument(
        "--survey",
        type=Path,
        default=None,
        help="CSV point,x_m,y_m,z_m: surveyed points (survey) or floor marks (wand); "
        "default: survey.csv beside the frames",
    )
    p.add_argument(
        "--scale",
        choices=("radiometric", "floor", "distance"),
        default="radiometric",
        help="wand: metric scale from the IRED's ranges, from the floor marks, or from "
        "--known-distance (detections have no ranges: floor or distance)",
    )
    p.add_argument(
        "--known-distance",
        nargs=3,
        metavar=("A", "B", "METRES"),
        default=None,
        help="wand: two named IRED positions (or marks) and their distance",
    )
    p.add_argument("--detection-sigma-px", type=float, default=0.5,
                   help="wand with --detections: the detections' pixel σ")  # fmt: skip
    p.add_argument("--emitter", type=Path, default=None, help="emitter TOML (P(θe)) for ranges")
    p.add_argument(
        "--half-angle-deg",
        type=float,
        default=60.0,
        help="datasheet half-angle when no --emitter file is given",
    )
    p.add_argument("--report", type=Path, default=None, help="folder for PNG reports")
    p.add_argument("--sim", action="store_true", help="first render the session into --frames")
    p.add_argument("--seed", type=int, default=3, help="simulator seed for --sim")
    p.add_argument("--positions", type=int, default=160, help="wand positions (--sim)")  # fmt: skip


def _emitter_pattern(args: argparse.Namespace):
    from space.calibration.emitter import read_emitter
    from space.offaxis import EmitterPattern

    if args.emitter is not None:
        return read_emitter(args.emitter).pattern
    return EmitterPattern.from_half_angle(args.half_angle_deg)


def _read_detection_inputs(paths: list[Path]):
    """Detections and image sizes from every ``--detections`` path, whatever its format."""
    from space.calibration.detections import read_braid_apriltags, read_detections, read_mcsc

    detections, sizes = [], {}
    for path in paths:
        if path.is_dir():
            folder = read_mcsc(path)
            detections += folder.detections
            sizes.update(folder.resolution_px)
        elif path.is_file() and path.read_text(encoding="utf-8-sig")[:1] == "#":
            camera, size, found = read_braid_apriltags(path)
            detections += found
            sizes[camera] = size
        else:
            detections += read_detections(path)
    return detections, sizes


def _tag_views(specs: list[str], room) -> dict[str, list[tuple[str, np.ndarray]]]:
    from space.frames import load_grey

    views: dict[str, list[tuple[str, np.ndarray]]] = {}
    for spec in specs:
        camera, sep, pattern = spec.partition("=")
        if not sep or not camera or not pattern:
            raise CalibrationError(f"--images {spec!r}: give CAMERA=GLOB, like cam0='tags/*.png'")
        room.camera(camera)
        files = sorted(glob.glob(pattern))
        if not files:
            raise CalibrationError(f"--images {spec}: no files match {pattern!r}")
        views.setdefault(camera, []).extend((Path(f).name, load_grey(Path(f))) for f in files)
    return views


def run_tag_extrinsics(args: argparse.Namespace, room) -> int:
    """``--tags`` or ``--detections`` with the survey method: per camera, its pose from the
    surveyed points it sees (with its intrinsics, or fitting them when it has none)."""
    from space.calibration.extrinsics import commented_out, read_survey
    from space.calibration.report import camera_residuals_png, reprojection_png
    from space.calibration.tags import calibrate_tags, detect_tag_views

    survey_path = args.tags or args.survey
    if survey_path is None:
        raise CalibrationError("extrinsics: --detections needs --survey SURVEY.csv (or --tags)")
    survey = read_survey(survey_path)
    detections, sizes = _read_detection_inputs(args.detections)
    if args.images:
        if args.tags is None:
            raise CalibrationError("extrinsics: --images CAMERA=GLOB goes with --tags")
        views = _tag_views(args.images, room)
        found, empty = detect_tag_views(views, args.dictionary)
        detections += found
        for camera, images in views.items():
            sizes[camera] = (images[0][1].shape[1], images[0][1].shape[0])
        for line in empty:
            _say(f"  left out: {line}")
    if not detections:
        raise CalibrationError("extrinsics: --tags needs --images CAMERA=GLOB or --detections")
    seen = {d.camera for d in detections}
    calibs, intrinsics = {}, {}
    for cam in room.cameras:
        if cam.id not in seen:
            continue
        calibs[cam.id] = _load_or_new(cam.calibration, cam.id)
        intrinsics[cam.id] = calibs[cam.id].intrinsics
        sizes.setdefault(cam.id, cam.resolution_px)
    excluded = commented_out(survey_path)
    for name in sorted(excluded & {d.point for d in detections}):
        count = sum(d.point == name for d in detections)
        _say(f"  left out: {name}: commented out in the survey ({count} detections)")
    fits = calibrate_tags(detections, survey, intrinsics, sizes, excluded)
    for cam_id, fit in fits.items():
        path = room.camera(cam_id).calibration
        calib = calibs[cam_id].with_(extrinsics=fit.pose.pose, extrinsics_info=fit.pose.info(),
                                     created="")  # fmt: skip
        if fit.fitted_intrinsics:
            info = {"method": fit.pose.method, "rms_px": fit.pose.rms_px,
                    "points": fit.pose.points}  # fmt: skip
            calib = calib.with_(intrinsics=fit.intrinsics, intrinsics_info=info)
        write_calibration(path, calib)
        k = fit.intrinsics
        c = fit.pose.pose.t_world_from_cam
        _say(
            f"{cam_id}: {fit.pose.method}, {fit.pose.points} surveyed points, rms "
            f"{fit.pose.rms_px:.3f} px; centre {np.round(c, 4).tolist()} ± "
            f"{np.round(fit.pose.sigma_centre_m, 4).tolist()}; fx {k.fx:.1f} fy {k.fy:.1f} "
            f"cx {k.cx:.1f} cy {k.cy:.1f} px -> {path}"
        )
    if args.report:
        path = camera_residuals_png(args.report / "extrinsics_residuals.png",
                                    {c: f.pose.residuals_px for c, f in fits.items()})  # fmt: skip
        _say(f"  report: {path}")
        for cam_id, fit in fits.items():
            k = fit.intrinsics
            arrows = reprojection_png(args.report / f"extrinsics_{cam_id}.png",
                                      fit.pose.points_px, fit.pose.residuals_px, k.width,
                                      k.height, title=f"{cam_id} tags")  # fmt: skip
            _say(f"  report: {arrows}")
    return 0


def run_wand_detections(args: argparse.Namespace, room) -> int:
    """``--method wand --detections``: the wand-free method on detections another tool made
    (an MCSC folder, a CSV), scale from the floor marks or a known distance."""
    from space.calibration.detections import as_observations
    from space.calibration.extrinsics import read_survey
    from space.calibration.report import camera_residuals_png
    from space.calibration.wand import WandCamera, calibrate_wand

    if args.scale == "radiometric":
        raise CalibrationError(
            "extrinsics: detections carry no radiometric ranges; give --scale floor (the "
            "surveyed floor marks) or --scale distance with --known-distance A B METRES"
        )
    if args.survey is None:
        raise CalibrationError("extrinsics: the wand-free method needs --survey (floor marks)")
    marks = read_survey(args.survey)
    known = _known_distance(args)
    detections, _ = _read_detection_inputs(args.detections)
    for d in detections:
        if d.camera not in room.camera_ids:
            raise CalibrationError(
                f"{d.where}: camera {d.camera!r} is not in the room (cameras: "
                f"{', '.join(room.camera_ids)})"
            )
    named = [*marks, *(known[:2] if known else ())]
    observations = as_observations(detections, named, sigma_px=args.detection_sigma_px)
    calibs = {c.id: _load_or_new(c.calibration, c.id) for c in room.cameras}
    cams = {}
    for c, k in calibs.items():
        if k.intrinsics is None:
            raise CalibrationError(
                f"{room.camera(c).calibration}: no [intrinsics] section; the wand-free method "
                "refines the board calibration's intrinsics (run space calibrate intrinsics)"
            )
        cams[c] = WandCamera.from_info(k.intrinsics, k.radiometric, k.falloff, k.intrinsics_info)
    _progress(f"bundle adjustment over {len(observations)} detections")
    result = calibrate_wand(observations, cams, marks, emitter=_emitter_pattern(args),
                            scale=args.scale, known_distance=known)  # fmt: skip
    _say(
        f"wand ({args.scale} scale) from detections: {len(result.points_m)} IRED positions; "
        f"floor marks' scale / solution's = {result.scale_ratio:.5f}, floor marks rms "
        f"{1e3 * result.floor_rms_m:.1f} mm"
    )
    for cam in room.cameras:
        fit = result.poses[cam.id]
        info = {**calibs[cam.id].intrinsics_info, "refined_by": "wand bundle adjustment"}
        calib = calibs[cam.id].with_(extrinsics=fit.pose, extrinsics_info=fit.info(),
                                     intrinsics=result.intrinsics[cam.id],
                                     intrinsics_info=info, created="")  # fmt: skip
        write_calibration(cam.calibration, calib)
        _say(
            f"{cam.id}: centre {np.round(fit.pose.t_world_from_cam, 4).tolist()} m ± "
            f"{np.round(1e3 * fit.sigma_centre_m, 2).tolist()} mm, {fit.points} sightings, rms "
            f"{fit.rms_px:.3f} px -> {cam.calibration}"
        )
    if args.report:
        path = camera_residuals_png(
            args.report / "extrinsics_residuals.png",
            {c: f.residuals_px for c, f in result.poses.items()},
        )
        _say(f"  report: {path}")  # fmt: skip
    return 0


def run_extrinsics(args: argparse.Namespace) -> int:
    from space.calibration.extrinsics import calibrate_survey, read_survey
    from space.calibration.report import camera_residuals_png
    from space.calibration.sim_sessions import (
        SURVEY_CSV,
        floor_marks,
        render_survey_session,
        render_wand_session,
        survey_points,
        wand_path,
        write_survey,
    )  # fmt: skip
    from space.calibration.wand import WandCamera, calibrate_wand, observe_cameras
    from space.config import load_room
    from space.frames import read_frame_folder

    room = load_room(args.config)
    if args.tags is not None or args.detections:
        if args.sim:
            raise CalibrationError("extrinsics: --sim renders frames; not with --tags/--detections")
        if args.method == "wand":
            return run_wand_detections(args, room)
        return run_tag_extrinsics(args, room)
    if args.frames is None:
        raise CalibrationError("extrinsics: give --frames DIR (or --tags / --detections)")
    survey_path = args.survey or args.frames / SURVEY_CSV
    if args.sim:
        if args.method == "survey":
            render_survey_session(room, args.frames, survey_points(room), seed=args.seed)
        else:
            marks = floor_marks(room)
            rng = np.random.default_rng(args.seed)
            render_wand_session(room, args.frames, wand_path(room, args.positions, rng),
                                marks=marks, seed=args.seed)  # fmt: skip
            write_survey(survey_path, np.array(list(marks.values())), list(marks))
    calibs = {c.id: read_calibration(c.calibration) for c in room.cameras}
    for c, k in calibs.items():
        k.require_response(room.camera(c).calibration)
        if k.intrinsics is None:
            raise CalibrationError(
                f"{room.camera(c).calibration}: no [intrinsics] section; run space calibrate "
                "intrinsics for this camera first"
            )
    survey = read_survey(survey_path)
    folder = read_frame_folder(args.frames)
    meter = bar(len(folder.brackets()), "measuring spots")
    observations, missing = observe_cameras(folder, calibs, progress=meter.update)
    meter.close()
    if args.method == "survey":
        fits = calibrate_survey(observations, survey, {c: k.intrinsics for c, k in calibs.items()})
        refined, range_rms = {}, {}
    else:
        cams = {
            c: WandCamera.from_info(k.intrinsics, k.require_radiometric(c), k.falloff,
                                    k.intrinsics_info)
            for c, k in calibs.items()
        }  # fmt: skip
        _progress(f"bundle adjustment over {len(observations)} sightings")
        result = calibrate_wand(observations, cams, survey, emitter=_emitter_pattern(args),
                                scale=args.scale)  # fmt: skip
        fits, refined, range_rms = result.poses, result.intrinsics, result.range_rms_rel
        _say(
            f"wand: {len(result.points_m)} IRED positions; floor marks' scale / radiometric "
            f"scale = {result.scale_ratio:.5f}, floor marks rms {1e3 * result.floor_rms_m:.1f} mm"
        )
    for cam in room.cameras:
        fit = fits[cam.id]
        calib = calibs[cam.id].with_(extrinsics=fit.pose, extrinsics_info=fit.info(), created="")
        if cam.id in refined:
            info = {**calib.intrinsics_info, "refined_by": "wand bundle adjustment"}
            calib = calib.with_(intrinsics=refined[cam.id], intrinsics_info=info)
        write_calibration(cam.calibration, calib)
        c = fit.pose.t_world_from_cam
        ranges = f", range rms {100 * range_rms[cam.id]:.2f} %" if cam.id in range_rms else ""
        _say(
            f"{cam.id}: centre {np.round(c, 4).tolist()} m ± "
            f"{np.round(1e3 * fit.sigma_centre_m, 2).tolist()} mm, rotation ± "
            f"{fit.sigma_rotation_deg:.4f}°, {fit.points} sightings, rms {fit.rms_px:.3f} px"
            f"{ranges} -> {cam.calibration}"
        )
    if missing:
        _say(f"  {len(missing)} camera-brackets without a spot (IRED out of view)")
    if args.report:
        path = camera_residuals_png(args.report / "extrinsics_residuals.png",
                                    {c: f.residuals_px for c, f in fits.items()})  # fmt: skip
        _say(f"  report: {path}")
    return 0


# ------------------------------------------------------------------------------ falloff


def add_falloff_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=Path, required=True, help="frame folder of a pan-tilt sweep")
    p.add_argument(
        "--calibration",
        type=Path,
        required=True,
        help="the camera's TOML (needs [response] and [intrinsics]); [falloff] is added",
    )
    p.add_argument("--roi-px", type=int, default=32, help="ROI side for the sweep's spots")
    p.add_argument("--report", type=Path, default=None)
    p.add_argument("--sim", action="store_true", help="first render a sweep into --frames")
    p.add_argument("--profile", default="room")
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--camera", default="cam0")
    p.add_argument("--grid", type=_board_size, default=(7, 5),
                   help="--sim: spot positions COLSxROWS across the image")  # fmt: skip


def run_falloff(args: argparse.Namespace) -> int:
    from space.calibration.observe import observe_folder
    from space.calibration.offaxis import falloff_from_observations
    from space.calibration.report import falloff_png
    from space.calibration.sim_sessions import render_falloff_sweep
    from space.frames import read_frame_folder

    if args.sim:
        render_falloff_sweep(args.frames, profile=args.profile, seed=args.seed,
                             camera_id=args.camera, grid=args.grid)  # fmt: skip
    calib = read_calibration(args.calibration)
    response = calib.require_response(args.calibration)
    if calib.intrinsics is None:
        raise CalibrationError(f"{args.calibration}: no [intrinsics]; they give θc of each spot")
    observations, missing = observe_folder(
        read_frame_folder(args.frames), response, roi_px=args.roi_px
    )
    fit = falloff_from_observations(observations, calib.intrinsics)
    write_calibration(
        args.calibration, calib.with_(falloff=fit.falloff, falloff_info=fit.info(), created="")
    )
    _say(
        f"falloff from {fit.theta_rad.size} spots up to {np.degrees(fit.theta_rad.max()):.1f}°: "
        f"coefficients {np.round(fit.falloff.coefficients, 5).tolist()}, rms "
        f"{100 * fit.rms_rel:.2f} % -> {args.calibration}"
    )
    for line in fit.left_out:
        _say(f"  left out: {line}")
    for camera, bracket in missing:
        _say(f"  left out: bracket {bracket} of {camera}: no spot")
    if args.report:
        _say(f"  report: {falloff_png(args.report / 'falloff.png', fit)}")
    return 0


# ------------------------------------------------------------------------------ emitter


def add_emitter_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="emitter TOML to write")
    p.add_argument(
        "--frames",
        type=Path,
        default=None,
        help="frame folder of an emitter sweep (column emitter_angle_deg)",
    )
    p.add_argument("--calibration", type=Path, default=None, help="camera TOML with [response]")
    p.add_argument(
        "--half-angle-deg",
        type=float,
        default=None,
        help="no captures: write the datasheet's half-angle pattern",
    )
    p.add_argument("--name", default="", help="the IRED model")
    p.add_argument("--sim", action="store_true", help="first render a sweep into --frames")
    p.add_argument("--seed", type=int, default=6)  # fmt: skip


def run_emitter(args: argparse.Namespace) -> int:
    from space.calibration.emitter import calibrated_emitter, datasheet_emitter, write_emitter
    from space.calibration.observe import observe_folder
    from space.calibration.offaxis import emitter_from_observations
    from space.calibration.sim_sessions import render_emitter_sweep
    from space.frames import read_frame_folder

    if args.frames is None:
        if args.half_angle_deg is None:
            raise CalibrationError("emitter: give --frames and --calibration, or --half-angle-deg")
        emitter = datasheet_emitter(args.half_angle_deg, args.name)
    else:
        if args.calibration is None:
            raise CalibrationError("emitter: --frames needs --calibration (the camera's response)")
        if args.sim:
            render_emitter_sweep(args.frames, seed=args.seed)
        response = read_calibration(args.calibration).require_response(args.calibration)
        observations, _ = observe_folder(read_frame_folder(args.frames), response, roi_px=32)
        emitter = calibrated_emitter(emitter_from_observations(observations), args.name)
    write_emitter(args.out, emitter)
    _say(
        f"emitter pattern cos^{emitter.pattern.m:.3f} (half-angle {emitter.half_angle_deg:.1f}°, "
        f"{emitter.source}) -> {args.out}"
    )
    return 0


# ------------------------------------------------------------------------------ check


def add_check_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="room TOML")
    p.add_argument(
        "--frames",
        type=Path,
        default=None,
        help="recorded frame folder, one bracket per point, to compare the cameras on",
    )
    p.add_argument("--no-sim", action="store_true", help="no simulated points")
    p.add_argument("--emitter", type=Path, default=None, help="emitter TOML for ranges")
    p.add_argument("--half-angle-deg", type=float, default=60.0)
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--live",
        action="store_true",
        help="instead: read the running room's fusion status and say which camera's "
        "radiometry wants refitting",
    )
    p.add_argument("--timeout-s", type=float, default=5.0, help="--live: wait this long")
    p.add_argument(
        "--tolerance", type=float, default=0.02, help="--live: |range ratio - 1| a camera may show"
    )
    p.add_argument("--client", default=None, help="--live, secure room: client identity")


def run_live_check(args: argparse.Namespace) -> int:
    from space.calibration.live_check import verdicts
    from space.client import next_fusion_status
    from space.config import load_room

    if not args.tolerance > 0 or not args.timeout_s > 0:
        raise CalibrationError("check --live: --tolerance and --timeout-s must be positive")
    room = load_room(args.config)
    status = next_fusion_status(room, timeout_s=args.timeout_s, client=args.client)
    if status is None:
        raise CalibrationError(
            f"check --live: no fusion status of room {room.room!r} heard in {args.timeout_s} s "
            "(is its fusion node running?)"
        )
    found = verdicts(status, [c.id for c in room.cameras], tolerance=args.tolerance)
    _say(*(v.line() for v in found))
    return 0 if all(v.state == "ok" for v in found) else 1


def run_check(args: argparse.Namespace) -> int:
    from space.calibration.check import check_room
    from space.config import load_room
    from space.frames import read_frame_folder

    if args.live:
        return run_live_check(args)
    room = load_room(args.config)
    frames = read_frame_folder(args.frames) if args.frames else None
    report = check_room(
        room, frames=frames, simulate=False if args.no_sim else None, emitter=_emitter_pattern(args)
    )
    if args.json:
        print(json.dumps({
            "ok": report.ok,
            "findings": [{"camera": f.camera, "level": f.level, "message": f.message}
                         for f in report.findings],
            "agreement": report.summary() if report.points else None,
        }))  # fmt: skip
    else:
        _say(*report.lines())
    return 0 if report.ok else 1


# ------------------------------------------------------------------------------ room


def add_room_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="room TOML with sim cameras")
    p.add_argument(
        "--sim",
        action="store_true",
        help="render every procedure's captures (without --in-place: the only mode)",
    )
    p.add_argument("--method", choices=("survey", "wand"), default="survey")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--work", type=Path, default=None, help="keep the rendered captures here")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for the files (default: the paths the config names)",
    )
    p.add_argument("--report", type=Path, default=None, help="folder for PNG reports")  # fmt: skip
    add_inplace_arguments(p)


def run_room(args: argparse.Namespace) -> int:
    from space.calibration.room import calibrate_room_sim
    from space.config import load_room

    if args.in_place:
        return run_inplace(args)
    if not args.sim:
        raise CalibrationError("room: give --sim (a simulated room) or --in-place (a wave)")
    room = load_room(args.config)
    written = calibrate_room_sim(room, args.out, seed=args.seed, work_dir=args.work,
                                 extrinsics=args.method, report_dir=args.report,
                                 progress=_progress)  # fmt: skip
    for camera, path in written.items():
        _say(f"{camera}: {path}")
    return 0


COMMANDS: dict[str, tuple[str, Callable, Callable]] = {
    "intrinsics": ("camera intrinsics from board images", add_intrinsics_arguments, run_intrinsics),
    "extrinsics": ("camera poses: surveyed points or a wand-free session",
                   add_extrinsics_arguments, run_extrinsics),
    "falloff": ("camera off-axis falloff V(θc) from a pan-tilt sweep",
                add_falloff_arguments, run_falloff),
    "emitter": ("an IRED's radiation pattern P(θe)", add_emitter_arguments, run_emitter),
    "check": ("check a room's calibration files and how well its cameras agree",
              add_check_arguments, run_check),
    "room": ("calibrate a simulated room from nothing", add_room_arguments, run_room),
}  # fmt: skip
