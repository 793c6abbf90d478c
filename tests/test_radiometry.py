"""Equation identities and fits of the radiometric core."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.errors import CalibrationError
from space.radiometry import (
    DifferentialModel,
    accumulated_irradiance,
    combine_mean,
    design_matrix,
    expanded_coefficients,
    expanded_model,
    fit_differential,
    full_model,
    roi_box,
    roi_stack_irradiance,
    slope_shared_reference,
    slope_through_origin,
)

TRUE_K = np.array([2.0e3, 3.5e2, 4.0, 30.0])  # k1, k3, k5, k6


def test_eq3_is_eq2_expanded():
    rng = np.random.default_rng(1)
    for _ in range(20):
        tau, rho, delta = (tuple(rng.uniform(-2, 5, 2)) for _ in range(3))
        t = rng.uniform(1e-3, 2e-2, 50)
        pe = rng.uniform(1, 10, 50)
        d = rng.uniform(1, 7, 50)
        k = expanded_coefficients(tau, rho, delta)
        np.testing.assert_allclose(
            expanded_model(t, pe, d, k), full_model(t, pe, d, tau, rho, delta), rtol=1e-10
        )


def test_eq4_is_the_difference_of_eq3():
    rng = np.random.default_rng(2)
    k8 = rng.uniform(0.5, 3, 8)
    t_r, t_n = 0.002, rng.uniform(0.003, 0.012, 30)
    pe, d = rng.uniform(2, 8, 30), rng.uniform(2, 6, 30)
    diff = expanded_model(t_n, pe, d, k8) - expanded_model(t_r, pe, d, k8)
    model = DifferentialModel(
        k=k8[[0, 2, 4, 5]], covariance=np.zeros((4, 4)), reference_exposure_s=t_r
    )
    np.testing.assert_allclose(model.delta_e(t_n - t_r, pe, d), diff, rtol=1e-10)


@settings(max_examples=200, deadline=None)
@given(
    d=st.floats(0.5, 20.0),
    pe=st.floats(0.5, 20.0),
    dt=st.floats(1e-4, 0.05),
    gain=st.floats(0.05, 1.0),
)
def test_eq5_inverts_eq4(d, pe, dt, gain):
    model = DifferentialModel(k=TRUE_K, covariance=np.zeros((4, 4)), reference_exposure_s=0.002)
    de = model.delta_e(dt, pe, d, gain=gain)
    est = model.distance(de, dt, pe, gain=gain)
    assert bool(est.valid)
    assert float(est.distance_m) == pytest.approx(d, rel=1e-9)


def test_non_positive_denominator_is_no_estimate():
    model = DifferentialModel(k=TRUE_K, covariance=np.eye(4) * 1e-6, reference_exposure_s=0.002)
    dt = np.array([0.007, 0.008, 0.009])
    pe = 5.0
    background_only = dt * (TRUE_K[2] * pe + TRUE_K[3])  # no IRED signal at all
    at_or_below = np.array([background_only[0] * (1 - 1e-9), background_only[1] * 0.5, -1.0])
    est = model.distance(at_or_below, dt, pe)
    assert not est.valid.any()
    assert np.isnan(est.distance_m).all() and np.isnan(est.sigma_m).all()
    assert combine_mean(est)[2] is False


def _samples(rng, noise_rel=0.0):
    d = np.repeat([2.5, 3.0, 3.5, 4.0], 30)
    pe = np.tile(np.repeat([3.0, 5.0, 7.0], 10), 4)
    dt = np.tile(np.arange(1, 11) * 1e-3, 12)
    model = DifferentialModel(k=TRUE_K, covariance=np.zeros((4, 4)), reference_exposure_s=0.002)
    de = model.delta_e(dt, pe, d)
    return dt, pe, d, de * (1 + noise_rel * rng.standard_normal(de.shape))


def test_fit_recovers_known_k_exactly_without_noise():
    dt, pe, d, de = _samples(np.random.default_rng(0))
    fit = fit_differential(dt, pe, d, de, reference_exposure_s=0.002)
    np.testing.assert_allclose(fit.model.k, TRUE_K, rtol=1e-8)
    assert fit.model.rel_model_sigma < 1e-10


def test_fit_with_noise_is_consistent_with_its_covariance():
    rng = np.random.default_rng(3)
    errors = []
    for _ in range(200):
        fit = fit_differential(*_samples(rng, noise_rel=0.003), reference_exposure_s=0.002)
        errors.append((fit.model.k - TRUE_K) / np.sqrt(np.diag(fit.model.covariance)))
    z = np.array(errors)
    # normalised errors have unit spread per k when the covariance is right
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.2)
    fit = fit_differential(*_samples(rng, noise_rel=0.003), reference_exposure_s=0.002)
    assert fit.model.rel_model_sigma == pytest.approx(0.003, rel=0.25)


def test_distance_sigma_matches_scatter():
    rng = np.random.default_rng(4)
    model = DifferentialModel(k=TRUE_K, covariance=np.zeros((4, 4)), reference_exposure_s=0.002)
    d_true, pe, dt = 4.0, 5.0, 0.008
    de = model.delta_e(dt, pe, d_true)
    sigma_de = 0.01 * de
    est = model.distance(de + sigma_de * rng.standard_normal(5000), dt, pe, sigma_delta_e=sigma_de)
    assert np.std(est.distance_m) == pytest.approx(float(np.mean(est.sigma_m)), rel=0.05)


def test_fit_refuses_degenerate_samples():
    dt, pe, d, de = _samples(np.random.default_rng(0))
    one_current = pe == 5.0
    with pytest.raises(CalibrationError, match="two drive currents"):
        fit_differential(
            dt[one_current], pe[one_current], d[one_current], de[one_current],
            reference_exposure_s=0.002,
        )  # fmt: skip
    with pytest.raises(CalibrationError, match="at least 5"):
        fit_differential(dt[:3], pe[:3], d[:3], de[:3], reference_exposure_s=0.002)


def test_design_matrix_columns():
    a = design_matrix(np.array([0.01]), np.array([5.0]), np.array([2.0]))
    np.testing.assert_allclose(a, [[5 * 0.01 / 4, 0.01 / 4, 5 * 0.01, 0.01]])


def test_roi_eq1_and_background_and_saturation():
    img = np.full((200, 300), 0.1, dtype=np.float32)
    img[95:105, 145:155] += 1.0  # 100 px of signal 1.0
    sat = np.zeros(img.shape, bool)
    box, clipped = roi_box((150, 100), 100, img.shape)
    assert not clipped and box == (50, 150, 100, 200)
    with_bg = accumulated_irradiance(img, sat, box, subtract_background=False)
    assert with_bg.e_r == pytest.approx(0.1 + 100 / 10000, rel=1e-5)
    no_bg = accumulated_irradiance(img, sat, box)
    assert no_bg.e_r == pytest.approx(100 / 10000, rel=1e-4)
    assert no_bg.background == pytest.approx(0.1, rel=1e-5)
    sat[100, 150] = True
    assert accumulated_irradiance(img, sat, box).saturated == 1
    box, clipped = roi_box((10, 10), 100, img.shape)
    assert clipped and box == (0, 60, 0, 60)


def test_slope_through_origin():
    dt = np.array([0.007, 0.008, 0.009])
    slope, _sigma, rms = slope_through_origin(dt, 3.0 * dt)
    assert slope == pytest.approx(3.0) and rms == pytest.approx(0.0, abs=1e-15)


def test_noise_aware_fit_finds_no_model_scatter_when_noise_explains_residuals():
    rng = np.random.default_rng(5)
    dt, pe, d, de = _samples(rng)
    sigma = 0.002 * de.mean() * np.ones_like(de)  # constant noise, as from ROI pixel scatter
    fit = fit_differential(
        dt, pe, d, de + sigma * rng.standard_normal(de.shape),
        reference_exposure_s=0.002, variance=sigma**2,
    )  # fmt: skip
    assert fit.model.rel_model_sigma < 0.002
    z = (fit.model.k - TRUE_K) / np.sqrt(np.diag(fit.model.covariance))
    assert np.all(np.abs(z) < 4)


def test_gls_slope_accounts_for_the_shared_reference():
    dt = np.array([0.007, 0.008, 0.009])
    var_n, var_r = 1e-6, 4e-6
    cov = np.diag(np.full(3, var_n)) + var_r
    _, sigma_gls, _ = slope_through_origin(dt, 2.0 * dt, cov)
    _, sigma_diag, _ = slope_through_origin(dt, 2.0 * dt, np.full(3, var_n + var_r))
    rng = np.random.default_rng(6)
    noise = rng.multivariate_normal(np.zeros(3), cov, size=4000)
    slopes = [slope_through_origin(dt, 2.0 * dt + e, cov)[0] for e in noise]
    assert np.std(slopes) == pytest.approx(sigma_gls, rel=0.06)
    assert sigma_gls != pytest.approx(sigma_diag, rel=0.06)


@settings(max_examples=100, deadline=None)
@given(
    n=st.integers(1, 8),
    var_r=st.floats(1e-8, 1e-2),
    seed=st.integers(0, 2**31),
)
def test_shared_reference_slope_is_the_gls_slope(n, var_r, seed):
    rng = np.random.default_rng(seed)
    dt = np.sort(rng.uniform(1e-3, 1e-2, n))
    de = 3.0 * dt + rng.normal(0, 1e-3, n)
    var_n = rng.uniform(1e-7, 1e-3, n)
    fast = slope_shared_reference(dt, de, var_n, var_r)
    full = slope_through_origin(dt, de, np.diag(var_n) + var_r)
    np.testing.assert_allclose(fast, full, rtol=1e-7, atol=1e-12)


def test_roi_stack_matches_single_frames():
    rng = np.random.default_rng(8)
    frames = rng.normal(0.05, 0.01, (4, 60, 80)).astype(np.float32)
    frames[:, 28:33, 38:43] += np.arange(1, 5)[:, None, None] * 0.2
    sat = np.zeros(frames.shape, bool)
    sat[3, 30, 40] = True
    box = (5, 55, 15, 65)
    stack = roi_stack_irradiance(
        frames[:, 5:55, 15:65], sat[:, 5:55, 15:65], area_px=2500,
        centre_px=(40 - 15, 30 - 5), exclude_radius_px=12.5,
    )  # fmt: skip
    for m in range(4):
        one = accumulated_irradiance(
            frames[m], sat[m], box, area_px=2500, centre_px=(40, 30), exclude_radius_px=12.5
        )
        assert one.e_r == pytest.approx(stack.e_r[m], rel=1e-9)
        assert one.variance == pytest.approx(stack.variance[m], rel=1e-9)
        assert one.saturated == stack.saturated[m]
    assert stack.e_r[3] > stack.e_r[0]  # the spot's light counts, the background does not
    assert stack.background == pytest.approx(0.05, abs=0.002)


def test_annulus_variance_matches_scatter():
    """E_r's reported variance is the scatter of E_r over noise draws."""
    rng = np.random.default_rng(9)
    draws = rng.normal(0.0, 0.01, (3000, 40, 40))
    stack = roi_stack_irradiance(
        draws, np.zeros(draws.shape, bool), centre_px=(20, 20), exclude_radius_px=10
    )
    assert np.var(stack.e_r) == pytest.approx(np.mean(stack.variance), rel=0.08)
