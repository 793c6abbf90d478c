"""A per-frame pixel σ that is faithful: the centroid's own noise follows the frame's light
(shot noise learned from the camera's own brackets), and the calibration's part, common to a
bracket's frames, is reported apart and counted once per bracket by the fusion."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from space.apps.bench.camera import SyntheticCamera, SyntheticSpot
from space.frame_noise import ShotNoise
from space.fusion.measurement import frame_sigma_px, light_share
from space.fusion.step import spots_of
from space.fusion.synthetic import room_cameras
from space.fusion.tracker import Tracker, TrackerConfig
from space.messages import Observation, Spot, decode, encode
from space.response import InverseResponse
from space.spots import measure_frame

CAMERA = SyntheticCamera(width_px=96, height_px=96, bits=12)
BRACKET_S = (0.002, 0.009, 0.010, 0.011)
FRAME_NS = 20_000_000  # exposure and readout of one frame


def true_response(camera: SyntheticCamera) -> InverseResponse:
    """The synthetic camera's own response, inverted: relative irradiance per grey level."""
    top = 2**camera.bits - 1
    y = np.arange(top + 1) / top
    x = -np.log1p(-y * (1 - math.exp(-camera.curve))) / camera.curve
    return InverseResponse(camera.bits, (x - camera.black_level) / (1 - camera.black_level))


def test_a_frame_sigma_follows_its_light():
    """A 2 ms frame has a fifth of a 10 ms frame's light: its shot-limited centroid σ is √5
    times larger, and each frame's reported σ, once the camera's shot noise is learned from
    its brackets' t_n frames, matches the scatter of its centroids about the truth."""
    rng = np.random.default_rng(5)
    response = true_response(CAMERA)
    sigma = 1.5
    flux = 0.6 * CAMERA.full_well_e / (0.011 * 0.9 / (2 * math.pi * sigma**2))
    noise = ShotNoise()
    errors = {0: [], 2: []}
    reported = {0: [], 2: []}
    shots = {0: [], 2: []}
    for _ in range(150):
        u, v = 48 + rng.uniform(-1, 1), 48 + rng.uniform(-1, 1)
        frames = CAMERA.bracket([SyntheticSpot(u, v, flux, sigma)], BRACKET_S, rng)
        found = [measure_frame(f, response) for f in frames]
        assert all(len(f) == 1 for f in found)
        for i in errors:
            c = found[i][0]
            errors[i] += [c.u_px - u, c.v_px - v]
            reported[i].append(noise.sigma_px(c))
            shots[i].append(c.shot_px2)
        noise.add_bracket(
            [(i * FRAME_NS, found[i]) for i in (1, 2, 3)],
            2**CAMERA.bits - 1,
            (BRACKET_S[0], found[0]),
            BRACKET_S[1:],
        )
    assert noise.samples == 150 and noise.variance_per_light > 0
    light_ratio = BRACKET_S[2] / BRACKET_S[0]
    shot_ratio = math.sqrt(np.median(shots[0]) / np.median(shots[2]))
    assert shot_ratio == pytest.approx(math.sqrt(light_ratio), rel=0.1)
    late = slice(50, None)  # once the shot noise is learned
    sigma_r, sigma_n = (float(np.median(reported[i][late])) for i in (0, 2))
    # About √5 (the fusion weighs a bracket's frames by their light, as 1/σ² weighs them).
    assert sigma_r / sigma_n == pytest.approx(math.sqrt(light_ratio), rel=0.2)
    for i, value in ((0, sigma_r), (2, sigma_n)):
        scatter = float(np.sqrt(np.mean(np.square(errors[i][100:]))))
        assert value == pytest.approx(scatter, rel=0.25), i
    # How the variance goes with the exposure (t^-p), as the centroids' scatter says, and each
    # frame's share of the bracket's information on the pixel with it.
    scatter_r, scatter_n = (float(np.sqrt(np.mean(np.square(errors[i][100:])))) for i in (0, 2))
    measured_p = 2 * math.log(scatter_r / scatter_n) / math.log(light_ratio)
    assert noise.exponent == pytest.approx(measured_p, abs=0.25)
    shares = [noise.information_share(t, BRACKET_S) for t in BRACKET_S]
    assert sum(shares) == pytest.approx(1.0)
    assert shares[0] / shares[2] == pytest.approx((scatter_n / scatter_r) ** 2, rel=0.35)
    # Before it is learned, a frame's σ is its border's alone, short of its scatter.
    assert np.median(reported[2][:10]) < 0.8 * sigma_n


def test_a_bracket_frames_count_the_model_part_once_and_weigh_by_their_light():
    """Frames whose centroid variance goes as 1/light, each carrying the model's variance over
    its share of the light: weighted by their light, and together the variance of one fit of
    their common pixel, the model's variance once."""
    model, centroid_10ms = 0.03, 0.01
    total_s = sum(BRACKET_S)
    centroid = [centroid_10ms * math.sqrt(0.010 / t) for t in BRACKET_S]
    sigmas = [
        frame_sigma_px(math.hypot(model, c), model, t / total_s)
        for c, t in zip(centroid, BRACKET_S, strict=True)
    ]
    info = [1 / s**2 for s in sigmas]
    assert [i / info[2] for i in info] == pytest.approx([t / 0.010 for t in BRACKET_S])
    fit = model**2 + 1 / sum(1 / c**2 for c in centroid)
    assert 1 / sum(info) == pytest.approx(fit)
    assert frame_sigma_px(0.05, model, None) == 0.05  # a bracket's message
    assert frame_sigma_px(0.05, None, 0.3) == 0.05  # a message without the field


CAMERAS = room_cameras()[:2]
IRED_M = np.array([3.0, 2.5, 0.3])
MODEL_PX, CENTROID_PX = 0.05, 0.01


def spot(pixel: np.ndarray, sigma_px: float, model_sigma_px: float | None) -> Spot:
    return Spot(
        u_px=float(pixel[0]), v_px=float(pixel[1]), sigma_px=sigma_px,
        ray_world=(0.0, 0.0, 1.0), theta_c_rad=0.0, slope=0.0, slope_residual=0.0,
        distance_m=None, sigma_m=None, current_ma=5.0, flags=("no_estimate",),
        model_sigma_px=model_sigma_px,
    )  # fmt: skip


def traffic(rng: np.random.Generator, brackets: int, per_frame: bool, model_field: bool = True):
    """Two cameras' messages on a still IRED: the camera model's pixel error drawn once per
    bracket (common to its frames), each frame's centroid noise as its light gives it."""
    centroid_px = CENTROID_PX * np.sqrt(BRACKET_S[2] / np.array(BRACKET_S))  # (4,)
    weights = 1.0 / centroid_px**2
    out = []
    for b in range(brackets):
        for k, camera in enumerate(CAMERAS):
            truth = camera.project(IRED_M[None])[0][0]
            bias = rng.normal(0.0, MODEL_PX, 2)
            start = b * 100_000_000 + k * 7_000_000
            noise = rng.normal(0.0, 1.0, (4, 2)) * centroid_px[:, None]
            common = dict(room="lab", camera=camera.id, sequence=b, reference_exposure_s=0.002,
                          exposures_s=BRACKET_S[1:], adapted=False)  # fmt: skip
            model = MODEL_PX if model_field else None
            if per_frame:
                for i in range(4):
                    s = spot(truth + bias + noise[i], math.hypot(MODEL_PX, centroid_px[i]), model)
                    out.append(Observation(**common, timestamp_ns=start + i * 20_000_000,
                                           spots=(s,), frame_index=i, frame_count=4,
                                           frame_exposure_s=BRACKET_S[i]))  # fmt: skip
            else:
                mean = weights @ noise / weights.sum()
                sigma = math.hypot(MODEL_PX, 1.0 / math.sqrt(weights.sum()))
                s = spot(truth + bias + mean, sigma, model)
                out.append(Observation(**common, timestamp_ns=start + 30_000_000, spots=(s,)))
    return out


# A still IRED, and a filter that knows it (little process noise): it averages many brackets,
# so how often the model's error is counted decides its covariance.
STILL = TrackerConfig(process_noise_m_s2=0.001, vertical_process_noise_m_s2=0.00025)


def fused(messages):
    tracker = Tracker(CAMERAS, STILL)
    for obs in messages:
        tracker.update(obs.camera, obs.timestamp_ns, spots_of(obs))
    (track,) = tracker.estimates()
    error = track.position_m - IRED_M
    return error, track.covariance_m2, float(error @ np.linalg.solve(track.covariance_m2, error))


def test_the_fused_track_counts_the_calibration_error_once_per_bracket():
    """On per-frame traffic whose camera-model error is common to a bracket's frames, the
    track's covariance is the bracket messages' (not four times smaller) and its errors lie
    within it as the bracket messages' do; counted per frame (messages without the field), the
    covariance claims about three times the information the frames hold, and the track is
    further off (the dim reference frame weighs as much as the others)."""
    rng = np.random.default_rng(11)
    runs = {"frame": [], "bracket": [], "per frame": []}
    for _ in range(40):
        seed = int(rng.integers(2**31))
        for key, per_frame, field in (
            ("frame", True, True), ("bracket", False, True), ("per frame", True, False)
        ):  # fmt: skip
            error, cov, d2 = fused(traffic(np.random.default_rng(seed), 12, per_frame, field))
            runs[key].append((error @ error, np.trace(cov), d2))
    squared, trace, nees = {}, {}, {}
    for key, values in runs.items():
        squared[key], trace[key], nees[key] = np.array(values).mean(axis=0)
    assert 0.8 < trace["frame"] / trace["bracket"] < 1.25
    assert trace["per frame"] < 0.5 * trace["bracket"]
    assert 1.8 < nees["frame"] < 4.0 and 1.8 < nees["bracket"] < 4.0  # 3 dof: 3 when honest
    assert nees["per frame"] > 2 * nees["frame"]
    assert squared["frame"] < squared["per frame"]


def test_messages_without_the_model_part_still_decode():
    """A 1.2 message (no ``model_sigma_px``) decodes as before and its σ is taken as it is;
    a 1.3 message carries the field through encode and decode."""
    (obs,) = traffic(np.random.default_rng(1), 1, True)[:1]
    assert obs.schema == "space.observation/1.3"
    assert decode(encode(obs), Observation) == obs
    old = json.loads(encode(obs))
    old["schema"] = "space.observation/1.2"
    for s in old["spots"]:
        del s["model_sigma_px"]
    read = decode(json.dumps(old).encode(), Observation)
    assert read.spots[0].model_sigma_px is None
    assert read == dataclasses.replace(
        obs, spots=tuple(dataclasses.replace(s, model_sigma_px=None) for s in obs.spots)
    )
    assert spots_of(read)[0].sigma_px == read.spots[0].sigma_px
    share = BRACKET_S[0] / sum(BRACKET_S)
    assert light_share(obs) == pytest.approx(share)
    wanted = frame_sigma_px(obs.spots[0].sigma_px, MODEL_PX, share)
    assert spots_of(obs)[0].sigma_px == pytest.approx(wanted)
