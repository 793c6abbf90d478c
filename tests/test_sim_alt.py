"""The second renderer: independent of the main one, yet physically consistent."""

import ast
import inspect

import numpy as np
import pytest

import space.sim.alt as alt_module
from space.sim import SimCamera
from space.sim.alt import AltSimCamera
from space.sim.sessions import bench_emitter, bench_pose


@pytest.fixture(scope="module")
def alt():
    R, t = bench_pose()
    return AltSimCamera("paper", seed=31, R_world_from_cam=R, t_world_from_cam=t)


def roi_sum(cam, frame, half=50):
    u, v = np.round(frame.truth[0].pixel_px).astype(int)
    linear = cam.true_inverse_response().linearise(frame.image).astype(np.float64)
    return float(linear[v - half : v + half, u - half : u + half].sum())


def test_alt_shares_only_the_api_with_the_main_renderer():
    tree = ast.parse(inspect.getsource(alt_module))
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module)
        elif isinstance(node, ast.Import):
            imported.update(a.name for a in node.names)
    sim_modules = {m for m in imported if m.startswith("space.sim")}
    assert sim_modules == {"space.sim.scene", "space.sim.alt_profiles"}


def test_alt_differs_from_main(alt):
    R, t = bench_pose()
    main = SimCamera("paper", seed=31, R_world_from_cam=R, t_world_from_cam=t)
    emitter = [bench_emitter(3.0, 5.0)]
    a, m = alt.capture(emitter, 0.009), main.capture(emitter, 0.009)
    assert np.count_nonzero(a.image != m.image) > 0.1 * a.image.size
    assert abs(a.truth[0].electrons / m.truth[0].electrons - 1) > 0.05
    assert alt.full_well_e != main.full_well_e
    assert a.true_integration_s - 0.009 < 0 < m.true_integration_s - 0.009
    inv_a = alt.true_inverse_response().inverse
    inv_m = main.true_inverse_response().inverse
    assert np.max(np.abs(inv_a - inv_m)) > 0.01
    ia, im = alt.true_intrinsics, main.true_intrinsics
    assert (ia.fx, ia.cx, ia.cy) != pytest.approx((im.fx, im.cx, im.cy), rel=1e-3)


def test_alt_flux_follows_inverse_square_and_time(alt):
    distances = np.array([2.0, 3.5, 6.0])
    truths = [
        alt.capture([bench_emitter(d, 5.0)], 0.004, full_frame=False).truth[0] for d in distances
    ]
    scaled = np.array([t.electrons for t in truths]) * distances**2
    assert scaled == pytest.approx(scaled[0], rel=1e-9)
    long = alt.capture([bench_emitter(2.0, 5.0)], 0.012, full_frame=False)
    short = alt.capture([bench_emitter(2.0, 5.0)], 0.004, full_frame=False)
    ratio = long.truth[0].electrons / short.truth[0].electrons
    assert ratio == pytest.approx(long.true_integration_s / short.true_integration_s, rel=1e-9)


def test_alt_delta_er_follows_inverse_square_with_noise(alt):
    """Background-subtracted ΔE_r·d² stays constant within the measured noise."""
    values = {}
    for d in (2.0, 4.0, 6.0):
        samples = []
        for _ in range(3):
            frames = [
                alt.capture([bench_emitter(d, 5.0)], t, full_frame=False) for t in (0.002, 0.010)
            ]
            sums = [roi_sum(alt, f) for f in frames]
            bg = [roi_sum(alt, f, 55) - roi_sum(alt, f, 52) for f in frames]
            ring = (110**2 - 104**2) / 100**2
            samples.append(((sums[1] - bg[1] / ring) - (sums[0] - bg[0] / ring)) * d * d)
        values[d] = (np.mean(samples), np.std(samples, ddof=1) / np.sqrt(len(samples)))
    ref, ref_err = values[2.0]
    for d in (4.0, 6.0):
        mean, err = values[d]
        assert abs(mean - ref) < 4 * np.hypot(err, ref_err) + 0.005 * ref


def test_alt_noise_free_delta_er_follows_inverse_square():
    R, t = bench_pose()
    cam = AltSimCamera("noise_free", seed=1, R_world_from_cam=R, t_world_from_cam=t)
    distances = np.array([2.0, 3.0, 4.5, 6.0])
    delta = []
    for d in distances:
        frames = [cam.capture([bench_emitter(d, 5.0)], t, full_frame=False) for t in (0.002, 0.011)]
        delta.append(roi_sum(cam, frames[1]) - roi_sum(cam, frames[0]))
    design = np.c_[1 / distances**2, np.ones_like(distances)]
    coef, *_ = np.linalg.lstsq(design, np.array(delta), rcond=None)
    assert np.max(np.abs(design @ coef - delta) / np.array(delta)) < 1e-3


def test_alt_flat_field_is_poisson(alt):
    p = alt.profile
    means, variances = [], []
    for mean_e in (500.0, 3000.0, 9000.0):
        rate = np.full((p.rows, p.columns), mean_e / 0.005)
        a, b = (
            alt.capture_scene(rate, 0.005).raw_dn[200:700, 200:900].astype(float) for _ in range(2)
        )
        means.append((a.mean() + b.mean()) / 2)
        variances.append(np.var(a - b) / 2)
    gain, _ = np.polyfit(means, variances, 1)
    assert gain == pytest.approx(1 / p.electrons_per_dn, rel=0.03)


def test_alt_is_deterministic_per_seed():
    R, t = bench_pose()
    emitter = [bench_emitter(4.0, 5.0)]
    images = [
        AltSimCamera("paper", seed, R, t).capture(emitter, 0.009, full_frame=False).image
        for seed in (4, 4, 5)
    ]
    assert np.array_equal(images[0], images[1])
    assert not np.array_equal(images[0], images[2])
