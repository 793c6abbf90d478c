"""``space calibrate check``: is every camera of a room ready to run, and do the cameras agree?

For each camera of the room config: its calibration file exists and reads; every section the
nodes need is there (response, radiometric, falloff, intrinsics, extrinsics); it is not older
than the config (stale); and it is consistent with the config (camera id, image size, the
bracket's reference exposure, a pose inside the room, fit residuals in a sane range).

Then agreement: an IRED at a few points, each camera measuring its spot with its own files
(its response and its calibration's ROI); the rays are triangulated and each camera's ray
miss (mm), reprojection error (px) and radiometric range error (%) against the triangulated
point are reported, and for simulated points the 3D error against where the point really was.
Points come from the simulator (for ``sim`` cameras) or from a recorded frame folder with one
bracket per point for every camera.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from space.calibfile import CameraCalibration, read_calibration
from space.calibration.observe import SpotObservation
from space.calibration.sim_sessions import render_survey_session, session_seed
from space.calibration.wand import observe_cameras
from space.config import RoomConfig, SimSource
from space.errors import SpaceError
from space.frames import FrameFolder, same_exposure
from space.geometry import CameraModel
from space.offaxis import EmitterPattern

SECTIONS = ("response", "radiometric", "falloff", "intrinsics", "extrinsics")
HOW = {
    "response": "space calibrate response",
    "radiometric": "space calibrate radiometric",
    "falloff": "space calibrate falloff",
    "intrinsics": "space calibrate intrinsics",
    "extrinsics": "space calibrate extrinsics",
}
MAX_RMS_PX = 1.0
LEVELS = ("ok", "missing", "stale", "inconsistent", "error")


@dataclass(frozen=True)
class Finding:
    camera: str
    level: str
    message: str

    def __str__(self) -> str:
        return f"{self.camera}: {self.level}: {self.message}"


@dataclass(frozen=True)
class PointAgreement:
    """One point seen by several cameras: ``position_m`` triangulated, ``truth_m`` if known;
    per camera ``miss_mm`` (ray to point), ``reproj_px``, ``range_err_pct``."""

    name: str
    position_m: np.ndarray
    truth_m: np.ndarray | None
    miss_mm: dict[str, float]
    reproj_px: dict[str, float]
    range_err_pct: dict[str, float]

    @property
    def error_mm(self) -> float:
        if self.truth_m is None:
            return math.nan
        return float(np.linalg.norm(self.position_m - self.truth_m) * 1e3)


@dataclass(frozen=True)
class CheckReport:
    findings: tuple[Finding, ...]
    points: tuple[PointAgreement, ...] = ()
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        return all(f.level == "ok" for f in self.findings)

    def lines(self) -> list[str]:
        out = [str(f) for f in self.findings]
        out += list(self.notes)
        if self.points:
            out.append("agreement (per point: 3D error, then per camera ray miss / reproj / range)")
            for p in self.points:
                err = "" if p.truth_m is None else f" error {p.error_mm:.1f} mm"
                cams = ", ".join(
                    f"{c} {p.miss_mm[c]:.1f} mm/{p.reproj_px[c]:.2f} px/{p.range_err_pct[c]:+.1f} %"
                    for c in p.miss_mm
                )
                out.append(f"  {p.name} at {np.round(p.position_m, 3).tolist()}{err}: {cams}")
            summary = self.summary()
            out.append(
                "  rms: ray miss {miss_mm:.2f} mm, reprojection {reproj_px:.3f} px, range "
                "{range_pct:.2f} %, 3D error {error_mm:.2f} mm".format(**summary)
            )
        return out

    def summary(self) -> dict[str, float]:
        def rms(values: list[float]) -> float:
            v = np.array([x for x in values if math.isfinite(x)])
            return float(np.sqrt(np.mean(v * v))) if v.size else math.nan

        return {
            "miss_mm": rms([x for p in self.points for x in p.miss_mm.values()]),
            "reproj_px": rms([x for p in self.points for x in p.reproj_px.values()]),
            "range_pct": rms([x for p in self.points for x in p.range_err_pct.values()]),
            "error_mm": rms([p.error_mm for p in self.points]),
        }


def check_files(room: RoomConfig) -> tuple[list[Finding], dict[str, CameraCalibration]]:
    """Findings per camera, and the calibrations that could be read."""
    findings: list[Finding] = []
    calibs: dict[str, CameraCalibration] = {}
    config_mtime = room.path.stat().st_mtime if room.path.exists() else 0.0
    sx, sy, sz = room.size_m
    for cam in room.cameras:
        path = cam.calibration
        if not path.exists():
            findings.append(
                Finding(cam.id, "missing", f"{path} does not exist; calibrate this camera")
            )
            continue
        try:
            calib = read_calibration(path)
        except SpaceError as exc:
            findings.append(Finding(cam.id, "error", str(exc)))
            continue
        calibs[cam.id] = calib
        before = len(findings)
        for name in SECTIONS:
            if getattr(calib, name) is None:
                findings.append(
                    Finding(cam.id, "missing", f"{path}: no [{name}] section ({HOW[name]})")
                )
        if path.stat().st_mtime < config_mtime:
            findings.append(
                Finding(cam.id, "stale", f"{path} is older than {room.path}; recalibrate or check")
            )
        if calib.camera and calib.camera != cam.id:
            findings.append(
                Finding(cam.id, "inconsistent", f"{path} is for camera {calib.camera!r}")
            )
        k = calib.intrinsics
        if k is not None and (k.width, k.height) != tuple(cam.resolution_px):
            findings.append(
                Finding(
                    cam.id,
                    "inconsistent",
                    f"intrinsics are for {k.width}x{k.height} px, the camera runs at "
                    f"{cam.resolution_px[0]}x{cam.resolution_px[1]}",
                )
            )
        for name, info in (
            ("intrinsics", calib.intrinsics_info),
            ("extrinsics", calib.extrinsics_info),
        ):
            rms = info.get("rms_px")
            if isinstance(rms, (int, float)) and rms > MAX_RMS_PX:
                findings.append(
                    Finding(cam.id, "inconsistent", f"[{name}] rms_px {rms:.2f} > {MAX_RMS_PX}")
                )
        model = calib.radiometric
        ref = cam.bracket.reference_exposure_s
        if model is not None and not same_exposure(model.reference_exposure_s, ref):
            findings.append(
                Finding(
                    cam.id,
                    "inconsistent",
                    f"radiometric model was calibrated with t_r = {model.reference_exposure_s:g} s,"
                    f" the bracket uses {ref:g} s",
                )
            )
        if calib.extrinsics is not None:
            c = calib.extrinsics.t_world_from_cam
            margin = 0.5
            inside = (-margin <= c[0] <= sx + margin) and (-margin <= c[1] <= sy + margin)
            if not (inside and -margin <= c[2] <= sz + margin):
                findings.append(
                    Finding(
                        cam.id,
                        "inconsistent",
                        f"camera centre {np.round(c, 3).tolist()} m is outside the "
                        f"{sx:g} x {sy:g} x {sz:g} m room",
                    )
                )
        if calib.falloff is not None:
            theta = np.linspace(0.0, calib.falloff.max_theta_rad, 50)
            v = calib.falloff(theta)
            if np.any(v <= 0) or np.any(v > 1.5):
                findings.append(
                    Finding(cam.id, "inconsistent", "falloff V(θc) leaves (0, 1.5] in its range")
                )
        if len(findings) == before:
            findings.append(Finding(cam.id, "ok", f"{path}: complete"))
    return findings, calibs


def _triangulate(centres: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Least-squares point closest to rays (centres (N, 3), unit directions (N, 3))."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, r in zip(centres, rays, strict=True):
        P = np.eye(3) - np.outer(r, r)
        A += P
        b += P @ c
    return np.linalg.solve(A, b)


def agreement(
    observations: Sequence[SpotObservation],
    calibs: Mapping[str, CameraCalibration],
    *,
    emitter: EmitterPattern,
    ired_axis: Sequence[float] = (0.0, 0.0, 1.0),
    truth: Mapping[int, np.ndarray] | None = None,
    names: Mapping[int, str] | None = None,
) -> list[PointAgreement]:
    """Triangulate each bracket seen by ≥ 2 calibrated cameras and compare the cameras."""
    models = {
        c: CameraModel(c, k.intrinsics, k.extrinsics)
        for c, k in calibs.items()
        if k.intrinsics is not None and k.extrinsics is not None
    }
    axis = np.asarray(ired_axis, dtype=np.float64)
    by_bracket: dict[int, list[SpotObservation]] = {}
    for o in observations:
        if o.camera in models:
            by_bracket.setdefault(o.bracket, []).append(o)
    points = []
    for bracket, obs in sorted(by_bracket.items()):
        if len(obs) < 2:
            continue
        centres = np.array([models[o.camera].centre_m for o in obs])
        rays = np.concatenate(
            [models[o.camera].rays_world(np.array([[o.u_px, o.v_px]])) for o in obs]
        )
        X = _triangulate(centres, rays)
        miss, reproj, rng = {}, {}, {}
        for o, c, r in zip(obs, centres, rays, strict=True):
            v = X - c
            miss[o.camera] = float(np.linalg.norm(v - (v @ r) * r) * 1e3)
            px, _ = models[o.camera].project(X[None, :])
            reproj[o.camera] = float(np.linalg.norm(px[0] - [o.u_px, o.v_px]))
            calib = calibs[o.camera]
            distance = float(np.linalg.norm(v))
            rng[o.camera] = math.nan
            if calib.radiometric is not None and o.has_slope:
                theta_c = float(models[o.camera].off_axis_angle(np.array([[o.u_px, o.v_px]]))[0])
                theta_e = math.acos(float(np.clip(-(v / distance) @ axis, -1.0, 1.0)))
                v_c = float(calib.falloff(theta_c)) if calib.falloff is not None else 1.0
                gain = v_c * float(emitter(theta_e))
                est = calib.radiometric.distance_from_slope(o.slope, o.current_ma, gain=gain)
                if bool(est.valid):
                    rng[o.camera] = 100.0 * (float(est.distance_m) / distance - 1.0)
        name = (names or {}).get(bracket, f"bracket {bracket}")
        true = None if truth is None or bracket not in truth else np.asarray(truth[bracket])
        points.append(PointAgreement(name, X, true, miss, reproj, rng))
    return points


def sim_points(room: RoomConfig, height_m: float = 0.3) -> np.ndarray:
    """(5, 3) m check points at robot height: the floor's middle and four around it."""
    sx, sy, _ = room.size_m
    xy = ((0.5, 0.5), (0.3, 0.3), (0.7, 0.3), (0.7, 0.7), (0.3, 0.7))
    return np.array([(x * sx, y * sy, height_m) for x, y in xy])


def check_room(
    room: RoomConfig,
    *,
    frames: FrameFolder | None = None,
    simulate: bool | None = None,
    emitter: EmitterPattern | None = None,
    seed: int = 11,
) -> CheckReport:
    """Check the room's files, then agreement on recorded ``frames`` (one bracket per point,
    every camera) or, for a room of ``sim`` cameras (``simulate`` None: when all are), on a
    few simulated points."""
    findings, calibs = check_files(room)
    emitter = emitter or EmitterPattern.from_half_angle(60.0)
    usable = {
        c: k
        for c, k in calibs.items()
        if k.response is not None and k.intrinsics is not None and k.extrinsics is not None
    }
    notes: list[str] = []
    if simulate is None:
        simulate = frames is None and all(isinstance(c.source, SimSource) for c in room.cameras)
    truth = names = None
    if frames is None and simulate and len(usable) >= 2:
        points = sim_points(room)
        frames, survey = render_survey_session(
            room, None, points, seed=session_seed(seed, 0, 7), full_bracket=True
        )
        names = {i: n for i, n in enumerate(survey)}
        truth = {i: p for i, p in enumerate(survey.values())}
    if frames is None:
        notes.append("agreement: no points to compare (give recorded frames or use sim cameras)")
        return CheckReport(tuple(findings), (), tuple(notes))
    responses = {c: k.response for c, k in usable.items()}
    wanted = [r for r in frames.records if r.camera in responses]
    if not wanted:
        notes.append("agreement: the frames show none of the calibrated cameras")
        return CheckReport(tuple(findings), (), tuple(notes))
    observations, missing = observe_cameras(frames, usable)
    for camera, bracket in missing:
        notes.append(f"agreement: camera {camera} saw no spot in bracket {bracket}")
    points = agreement(observations, usable, emitter=emitter, truth=truth, names=names)
    return CheckReport(tuple(findings), tuple(points), tuple(notes))
