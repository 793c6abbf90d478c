"""The main renderer: a physically based IRED–camera simulator (design §3).

Per frame and emitter: the IRED's radiant intensity at its drive current and junction
temperature, its radiation pattern towards the camera, the flux entering the aperture
(``I(θe)·A·cos θc / d²``), the lens's off-axis falloff, the filter and the sensor's quantum
efficiency over the IRED's spectrum, the effective integration time; then a spot shaped by
defocus, aberrations, diffraction and flare, integrated over pixel areas; then shot noise,
full well, read noise, ADC, and the camera's nonlinear output curve.

Two ways to render a frame:

- ``full_frame=True`` (default): every pixel goes through the whole noise model (a 1280×1024
  frame costs a few tens of ms). Used for exposure stacks, flat fields and tests.
- ``full_frame=False``: only windows around the spots (at least ``FAST_WINDOW_HALF_PX`` each
  side, and the whole PSF) get the full model; the rest of the frame is a column-shifted copy
  of a background frame rendered once per exposure with the same model (same mean, noise and
  quantisation, no fixed pattern). A few ms per frame; used by the frame-folder sessions and
  for live multi-camera simulation.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from space.geometry import Intrinsics
from space.response import InverseResponse
from space.sim import ired, optics
from space.sim.profiles import SimProfile, get_profile
from space.sim.scene import (
    Emitter,
    EmitterTruth,
    SimFrame,
    check_ambient,
    check_emitters,
    check_exposure,
    check_pose,
    check_scene,
)
from space.sim.sensor import ambient_rows, electrons_to_dn, prnu_map
from space.sim.tone import ToneCurve

FAST_WINDOW_HALF_PX = 72  # fast path: full model at least this far around each spot centre
TILE_MARGIN_PX = 96  # fast path: background tiles are this much wider on each side
TILE_CACHE = 8  # fast path: background tiles kept (one per exposure and ambient level)


@dataclass(frozen=True)
class _Spot:
    u_px: float
    v_px: float
    electrons: float
    blur_px: float
    sigma_px: float


class SimCamera:
    """One simulated camera of a profile, at a pose, with its own noise stream.

    ``profile``: a :class:`SimProfile` or its name. ``seed``: noise and fast-path background
    realisation (deterministic per seed and call order). ``R_world_from_cam`` (3, 3) and
    ``t_world_from_cam`` (3,) m: the camera's true pose (OpenCV camera frame: x right, y down,
    z forward). ``camera_id``: the physical unit (its fixed-pattern noise).
    """

    def __init__(
        self,
        profile: SimProfile | str,
        seed: int = 0,
        R_world_from_cam: np.ndarray | None = None,
        t_world_from_cam: np.ndarray | None = None,
        camera_id: str = "cam0",
    ) -> None:
        self.profile = get_profile(profile) if isinstance(profile, str) else profile
        self.R_world_from_cam, self.t_world_from_cam = check_pose(
            np.eye(3) if R_world_from_cam is None else R_world_from_cam,
            np.zeros(3) if t_world_from_cam is None else t_world_from_cam,
        )
        self.camera_id = str(camera_id)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        sensor, lens = self.profile.sensor, self.profile.lens
        self._K = optics.camera_matrix(lens, sensor)
        self._valid_radius = optics.valid_radius(lens)
        self._corner_px = math.hypot(sensor.width_px / 2, sensor.height_px / 2)
        self._tone = ToneCurve(self.profile.response, sensor.adc_bits)
        self._prnu = prnu_map(sensor, self.camera_id)
        self._ambient = ambient_rows(sensor, np.arange(sensor.height_px))
        self._tiles: OrderedDict[tuple[float, float], np.ndarray] = OrderedDict()

    # --- properties ------------------------------------------------------------------------

    @property
    def true_intrinsics(self) -> Intrinsics:
        """The lens's true pinhole intrinsics and distortion (tests, "true params" mode)."""
        s = self.profile.sensor
        K = self._K
        return Intrinsics(
            fx=float(K[0, 0]),
            fy=float(K[1, 1]),
            cx=float(K[0, 2]),
            cy=float(K[1, 2]),
            distortion=np.array(self.profile.lens.distortion, dtype=np.float64),
            width=s.width_px,
            height=s.height_px,
        )

    @property
    def full_well_e(self) -> float:
        """Full-well capacity (e-), a datasheet figure sessions use to light a target."""
        return self.profile.sensor.full_well_e

    def true_inverse_response(self) -> InverseResponse:
        """The output curve's exact inverse (tests only): grey level -> ADC code / ADC max."""
        return self._tone.inverse_response()

    def applied_exposure_s(self, exposure_s: float) -> float:
        """The exposure the camera applies and reports for a command of ``exposure_s``."""
        step = self.profile.sensor.exposure_step_s
        return max(round(check_exposure(exposure_s) / step), 1) * step

    def _integration_s(self, applied_s: float) -> float:
        """The time the sensor integrates for an applied exposure (s)."""
        return max(applied_s + self.profile.sensor.exposure_offset_s, 0.0)

    def frame_time_s(self, exposure_s: float) -> float:
        """Time from one frame's start to the next's at this exposure (s)."""
        return self.applied_exposure_s(exposure_s) + self.profile.sensor.readout_s

    def prepare(self, exposures_s: Sequence[float], *, ambient_scale: float = 1.0) -> None:
        """Render the fast path's background tile of each exposure now (some 0.2 s each, once),
        so that the first frames at them come at the camera's frame rate."""
        scale = check_ambient(ambient_scale)
        for exposure in exposures_s:
            self._tile(self._integration_s(self.applied_exposure_s(exposure)), scale)

    # --- capture ---------------------------------------------------------------------------
    def capture_bracket(
        self,
        emitters: Sequence[Emitter],
        exposures_s: Sequence[float],
        start_ns: int,
        *,
        full_frame: bool = True,
    ) -> list[SimFrame]:
        """One frame per exposure, one after another from ``start_ns``, each stamped at its
        mid-exposure."""
        frames, t_ns = [], start_ns
        for exposure in exposures_s:
            mid_ns = t_ns + round(self.applied_exposure_s(exposure) * 5e8)
            frames.append(self.capture(emitters, exposure, mid_ns, full_frame=full_frame))
            t_ns += round(self.frame_time_s(exposure) * 1e9)
        return frames

    def capture(
        self,
        emitters: Sequence[Emitter],
        exposure_s: float,
        timestamp_ns: int = 0,
        *,
        full_frame: bool = True,
        ambient_scale: float = 1.0,
    ) -> SimFrame:
        """One frame of ``emitters`` at ``exposure_s``; ``ambient_scale`` scales ambient light."""
        applied = self.applied_exposure_s(exposure_s)
        integration = self._integration_s(applied)
        scale = check_ambient(ambient_scale)
        truths, spots = [], []
        for emitter in check_emitters(emitters):
            truth, spot = self._emitter(emitter, integration, timestamp_ns * 1e-9)
            truths.append(truth)
            if spot is not None:
                spots.append(spot)
        rendered = [self._render(s) for s in spots]
        raw = None
        if full_frame:
            mean = self._background_mean(integration, scale, 0, self.profile.sensor.height_px)
            for r0, c0, w in rendered:
                self._add(mean, 0, 0, r0, c0, w)
            raw = electrons_to_dn(mean, self.profile.sensor, self._rng)
            image = self._tone.lut[raw]
        else:
            image = self._fast_frame(integration, scale, rendered)
        return SimFrame(
            image=image,
            exposure_s=applied,
            timestamp_ns=int(timestamp_ns),
            camera_id=self.camera_id,
            truth=tuple(truths),
            true_integration_s=integration,
            background_e=self._background_e(integration, scale),
            raw_dn=raw,
        )

    def capture_scene(
        self,
        signal_e_per_s: np.ndarray,
        exposure_s: float,
        timestamp_ns: int = 0,
        *,
        ambient_scale: float = 1.0,
    ) -> SimFrame:
        """A full frame of an extended scene: ``signal_e_per_s`` (H, W) photo-electron rate
        per pixel delivered by the optics (before pixel gain variation)."""
        s = self.profile.sensor
        signal = check_scene(signal_e_per_s, (s.height_px, s.width_px)).astype(np.float32)
        scale = check_ambient(ambient_scale)
        applied = self.applied_exposure_s(exposure_s)
        integration = self._integration_s(applied)
        light = signal if self._prnu is None else signal * self._prnu
        mean = self._background_mean(integration, scale, 0, s.height_px)
        mean += np.float32(integration) * light
        raw = electrons_to_dn(mean, s, self._rng)
        return SimFrame(
            image=self._tone.lut[raw],
            exposure_s=applied,
            timestamp_ns=int(timestamp_ns),
            camera_id=self.camera_id,
            truth=(),
            true_integration_s=integration,
            background_e=self._background_e(integration, scale),
            raw_dn=raw,
        )

    # --- physics per emitter ---------------------------------------------------------------

    def _emitter(
        self, emitter: Emitter, integration_s: float, time_s: float
    ) -> tuple[EmitterTruth, _Spot | None]:
        p = self.profile
        point = self.R_world_from_cam.T @ (emitter.position_m - self.t_world_from_cam)
        distance = float(np.linalg.norm(point))
        depth = float(point[2])
        current = emitter.current_ma * 1e-3
        junction = ired.junction_temp_c(p.emitter, current, time_s, emitter.drift_seed)
        intensity = ired.intensity_w_sr(p.emitter, current, junction)
        to_camera = -(self.R_world_from_cam @ point) / max(distance, 1e-12)
        theta_e = math.acos(float(np.clip(emitter.axis @ to_camera, -1.0, 1.0)))
        theta_c = math.acos(float(np.clip(depth / max(distance, 1e-12), -1.0, 1.0)))
        nan = float("nan")
        pixel = np.full(2, nan)
        in_field = depth > p.lens.focal_length_m and (
            math.hypot(point[0], point[1]) / depth < self._valid_radius
        )
        flux = falloff = electrons = blur = sigma = 0.0
        if in_field:
            pixel = optics.project(point[None, :], self._K, p.lens)[0]
            area = math.pi * (p.lens.aperture_diameter_m / 2) ** 2
            towards = intensity * ired.pattern(p.emitter, theta_e) if emitter.on else 0.0
            flux = towards * area * math.cos(theta_c) / distance**2
            geometric = optics.geometric_falloff(p.lens, theta_c)
            per_j = ired.electrons_per_joule(p.emitter, p.filter, p.sensor, junction, theta_c)
            per_j_axis = ired.electrons_per_joule(p.emitter, p.filter, p.sensor, junction, 0.0)
            falloff = geometric * per_j / per_j_axis
            transmitted = flux / math.cos(theta_c) * geometric * p.lens.transmission
            electrons = transmitted * per_j * integration_s
            blur = optics.blur_diameter_px(p.lens, p.sensor, depth)
            field = math.hypot(pixel[0] - self._K[0, 2], pixel[1] - self._K[1, 2]) / self._corner_px
            sigma = optics.spot_sigma_px(
                p.lens, p.sensor, depth, field, p.emitter.wavelength_m, p.emitter.source_size_m
            )
        s = p.sensor
        in_image = bool(
            in_field
            and -0.5 <= pixel[0] < s.width_px - 0.5
            and -0.5 <= pixel[1] < s.height_px - 0.5
        )
        truth = EmitterTruth(
            pixel_px=pixel,
            in_image=in_image,
            on=emitter.on,
            distance_m=distance,
            depth_m=depth,
            theta_c_rad=theta_c,
            theta_e_rad=theta_e,
            junction_temp_c=junction,
            intensity_w_sr=intensity,
            flux_w=flux,
            falloff=falloff,
            electrons=electrons,
            blur_diameter_px=blur,
            sigma_px=sigma,
        )
        spot = None
        if electrons > 0 and self._near_image(pixel, blur):
            spot = _Spot(float(pixel[0]), float(pixel[1]), electrons, blur, sigma)
        return truth, spot

    def _near_image(self, pixel: np.ndarray, blur_px: float) -> bool:
        s, lens = self.profile.sensor, self.profile.lens
        reach = blur_px / 2 + optics.HALO_SIGMAS * lens.halo_sigma_px + 10
        u, v = pixel
        return -reach < u < s.width_px + reach and -reach < v < s.height_px + reach

    # --- image assembly --------------------------------------------------------------------

    def _render(self, spot: _Spot) -> tuple[int, int, np.ndarray]:
        lens = self.profile.lens
        r0, c0, w = optics.render_spot(
            spot.u_px,
            spot.v_px,
            spot.blur_px,
            spot.sigma_px,
            lens.halo_fraction,
            lens.halo_sigma_px,
            FAST_WINDOW_HALF_PX,
        )
        return r0, c0, (spot.electrons * w).astype(np.float32)

    def _add(
        self, target: np.ndarray, t_r0: int, t_c0: int, r0: int, c0: int, electrons: np.ndarray
    ) -> None:
        """Add a spot's electrons (placed at r0, c0) into ``target`` (placed at t_r0, t_c0)."""
        th, tw = target.shape
        h, w = electrons.shape
        a0, a1 = max(r0, t_r0), min(r0 + h, t_r0 + th)
        b0, b1 = max(c0, t_c0), min(c0 + w, t_c0 + tw)
        if a0 >= a1 or b0 >= b1:
            return
        part = electrons[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]
        if self._prnu is not None:
            part = part * self._prnu[a0:a1, b0:b1]
        target[a0 - t_r0 : a1 - t_r0, b0 - t_c0 : b1 - t_c0] += part

    def _background_e(self, integration_s: float, scale: float) -> float:
        s = self.profile.sensor
        return integration_s * (s.dark_current_e_per_s + scale * s.ambient_e_per_s)

    def _background_mean(
        self,
        integration_s: float,
        scale: float,
        row0: int,
        row1: int,
        col0: int = 0,
        col1: int | None = None,
    ) -> np.ndarray:
        """Expected dark + ambient electrons over rows [row0, row1) × cols [col0, col1)."""
        s = self.profile.sensor
        col1 = s.width_px if col1 is None else col1
        ambient = np.broadcast_to(self._ambient[row0:row1], (row1 - row0, col1 - col0))
        if self._prnu is not None:
            ambient = ambient * self._prnu[row0:row1, col0:col1]
        mean = np.float32(integration_s * scale) * ambient
        mean += np.float32(integration_s * s.dark_current_e_per_s)
        return mean

    def _fast_frame(
        self, integration_s: float, scale: float, rendered: list[tuple[int, int, np.ndarray]]
    ) -> np.ndarray:
        s = self.profile.sensor
        tile = self._tile(integration_s, scale)
        shift = int(self._rng.integers(0, 2 * TILE_MARGIN_PX + 1))
        image = tile[:, shift : shift + s.width_px].copy()
        for r0, c0, w in rendered:
            a0, a1 = max(r0, 0), min(r0 + w.shape[0], s.height_px)
            b0, b1 = max(c0, 0), min(c0 + w.shape[1], s.width_px)
            if a0 >= a1 or b0 >= b1:
                continue
            mean = self._background_mean(integration_s, scale, a0, a1, b0, b1)
            for other in rendered:
                self._add(mean, a0, b0, *other)
            image[a0:a1, b0:b1] = self._tone.lut[electrons_to_dn(mean, s, self._rng)]
        return image

    def _tile(self, integration_s: float, scale: float) -> np.ndarray:
        key = (integration_s, scale)
        if key in self._tiles:
            self._tiles.move_to_end(key)
            return self._tiles[key]
        s = self.profile.sensor
        width = s.width_px + 2 * TILE_MARGIN_PX
        ambient = np.broadcast_to(self._ambient, (s.height_px, width))
        mean = np.float32(integration_s * scale) * ambient
        mean += np.float32(integration_s * s.dark_current_e_per_s)
        tile = self._tone.lut[electrons_to_dn(mean, s, self._rng)]
        self._tiles[key] = tile
        if len(self._tiles) > TILE_CACHE:
            self._tiles.popitem(last=False)
        return tile
