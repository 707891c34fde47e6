"""Tests of the eq-75 hyperparameter fit and the Figure-52 sweep."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.mapping import ElevationObs, SlopeObs, SquaredExponential, TerrainGP
from arcticnav.mapping.gp import HilbertBasis, _design, _fit_mean, _hilbert_stats, _residuals, covariance
from arcticnav.mapping.hyperparameters import (
    fit_hyperparameters,
    reduced_rank_lml,
    sweep_hyperparameters,
)


@pytest.fixture(scope="module")
def prior_draw():
    """Elevations and slopes of one draw from an SE prior with alpha = 9 m^2, l = 20 m."""
    rng = np.random.default_rng(11)
    truth = SquaredExponential(9.0, 20.0)
    xy = rng.uniform(0, 160, (220, 2))
    g = np.arange(0.0, 161.0, 10.0)
    gx, gy = np.meshgrid(g, g)
    sxy = np.column_stack([gx.ravel(), gy.ravel()])
    ns = sxy.shape[0]
    dirs = np.concatenate([np.tile([1.0, 0.0], (ns, 1)), np.tile([0.0, 1.0], (ns, 1))])
    pts = np.concatenate([sxy, sxy])
    k = np.block([
        [covariance(truth, xy, xy), covariance(truth, xy, pts, direction_b=dirs)],
        [covariance(truth, pts, xy, direction_a=dirs), covariance(truth, pts, pts, direction_a=dirs,
                                                                 direction_b=dirs)],
    ])
    f = np.linalg.cholesky(k + 1e-9 * np.eye(k.shape[0])) @ rng.normal(size=k.shape[0])
    z = f[:220] + rng.normal(0, 0.2, 220)
    d = f[220:] + rng.normal(0, 0.02, 2 * ns)
    elev = ElevationObs(xy, z, 0.04)
    slopes = SlopeObs(sxy, np.column_stack([d[:ns], d[ns:]]), 0.02**2)
    return elev, slopes


def test_reduced_rank_gradient_equals_finite_differences(prior_draw):
    elev, slopes = prior_draw
    design = _design(elev, slopes)
    y = _residuals(design, _fit_mean(design, "plane"))
    basis = HilbertBasis.for_region(design.bounds(), 15.0)
    se = _hilbert_stats(basis, design.xy_e, None, y[: design.n_e], design.var_e)
    sd = _hilbert_stats(basis, design.xy_d, design.u_d, y[design.n_e:], design.var_d)
    x = np.log([7.0, 22.0, 1.3, 0.8])
    _, grad = reduced_rank_lml(se, sd, basis, x)
    h = 1e-5
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        fd = (reduced_rank_lml(se, sd, basis, x + e, gradient=False)[0]
              - reduced_rank_lml(se, sd, basis, x - e, gradient=False)[0]) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-4, abs=1e-4)


def test_reduced_rank_lml_matches_model_lml(prior_draw):
    elev, slopes = prior_draw
    k = SquaredExponential(9.0, 20.0)
    exact = TerrainGP(k).fit(elevations=elev, slopes=slopes).log_marginal_likelihood()
    scal = TerrainGP(k, solver="scalable").fit(elevations=elev, slopes=slopes).log_marginal_likelihood()
    assert scal == pytest.approx(exact, abs=1.0)


def test_fit_recovers_the_generating_hyperparameters(prior_draw):
    elev, slopes = prior_draw
    start = SquaredExponential(2.0, 40.0)
    fit = fit_hyperparameters(elev, slopes, kernel=start, solver="scalable")
    assert fit.kernel.lengthscale == pytest.approx(20.0, rel=0.2)
    assert fit.kernel.variance == pytest.approx(9.0, rel=0.6)
    assert fit.elevation_noise_scale == pytest.approx(1.0, rel=0.4)
    assert fit.slope_noise_scale == pytest.approx(1.0, rel=0.3)
    # the fitted likelihood beats the start's and the thesis's l = 315 m reading
    for k in (start, SquaredExponential(9.0, 315.0)):
        lml = TerrainGP(k, solver="scalable").fit(elevations=elev, slopes=slopes).log_marginal_likelihood()
        assert fit.lml > lml


def test_exact_and_scalable_fits_agree():
    rng = np.random.default_rng(12)
    xy = rng.uniform(0, 120, (150, 2))
    k = covariance(SquaredExponential(4.0, 15.0), xy, xy)
    z = np.linalg.cholesky(k + 0.05 * np.eye(150)) @ rng.normal(size=150)
    elev = ElevationObs(xy, z, 0.05)
    a = fit_hyperparameters(elev, kernel=SquaredExponential(1.0, 25.0), solver="exact")
    b = fit_hyperparameters(elev, kernel=SquaredExponential(1.0, 25.0), solver="scalable", basis_factor=5.0)
    assert b.kernel.lengthscale == pytest.approx(a.kernel.lengthscale, rel=0.05)
    assert b.kernel.variance == pytest.approx(a.kernel.variance, rel=0.1)
    assert b.lml == pytest.approx(a.lml, abs=1.0)


def test_terrain_gp_optimize_uses_the_fit(prior_draw):
    elev, slopes = prior_draw
    gp = TerrainGP(SquaredExponential(2.0, 40.0), solver="scalable").fit(elevations=elev, slopes=slopes,
                                                                        optimize=True)
    assert gp.kernel_.lengthscale == pytest.approx(20.0, rel=0.2)
    assert gp.kernel.lengthscale == 40.0  # the initial kernel is kept


def test_sweep_error_is_smallest_near_the_truth(prior_draw):
    elev, _ = prior_draw
    sub = elev.subset(np.arange(0, 220, 2))
    held = elev.subset(np.arange(1, 220, 2))
    sweep = sweep_hyperparameters(sub, None, [1.0, 9.0, 50.0], [5.0, 20.0, 80.0],
                                  truth_xy=held.xy, truth_z=held.z)
    assert sweep.lml.shape == (3, 3) and sweep.rms_m.shape == (3, 3)
    i, j = np.unravel_index(np.argmin(sweep.rms_m), sweep.rms_m.shape)
    assert sweep.lengthscales_m[j] == 20.0
    i, j = np.unravel_index(np.argmax(sweep.lml), sweep.lml.shape)
    assert sweep.lengthscales_m[j] == 20.0


def test_sum_kernel_gradient_equals_finite_differences(prior_draw):
    elev, slopes = prior_draw
    design = _design(elev, slopes)
    y = _residuals(design, _fit_mean(design, "plane"))
    basis = HilbertBasis.for_region(design.bounds(), 16.0, margin_m=100.0)
    se = _hilbert_stats(basis, design.xy_e, None, y[: design.n_e], design.var_e)
    sd = _hilbert_stats(basis, design.xy_d, design.u_d, y[design.n_e:], design.var_d)
    x = np.log([5.0, 18.0, 20.0, 90.0, 1.3, 0.8])
    _, grad = reduced_rank_lml(se, sd, basis, x)
    h = 1e-5
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        fd = (reduced_rank_lml(se, sd, basis, x + e, gradient=False)[0]
              - reduced_rank_lml(se, sd, basis, x - e, gradient=False)[0]) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-4, abs=1e-4)


def test_sum_kernel_solvers_agree(prior_draw):
    elev, slopes = prior_draw
    k = SquaredExponential(6.0, 20.0) + SquaredExponential(30.0, 120.0)
    ex = TerrainGP(k).fit(elevations=elev, slopes=slopes)
    sc = TerrainGP(k, solver="scalable", domain=(0, 160, 0, 160)).fit(elevations=elev, slopes=slopes)
    q = np.random.default_rng(3).uniform(0, 160, (200, 2))
    m1, s1 = ex.predict(q)
    m2, s2 = sc.predict(q)
    assert np.sqrt(np.mean((m1 - m2) ** 2)) < 0.02
    assert np.max(np.abs(s1 - s2)) < 0.02
    assert sc.log_marginal_likelihood() == pytest.approx(ex.log_marginal_likelihood(), abs=1.0)


def test_fit_about_a_given_plane_gradient_equals_fitting_the_detrended_data(prior_draw):
    """``mean_gradient`` holds the plane's tilt: the same fit as a constant mean on data minus that tilt."""
    elev, slopes = prior_draw
    g = np.array([0.07, -0.04])
    tilted_e = ElevationObs(elev.xy, elev.z + elev.xy @ g, elev.var)
    tilted_s = SlopeObs(slopes.xy, slopes.dzdxy + g, slopes.var)
    start = SquaredExponential(2.0, 40.0)
    a = fit_hyperparameters(tilted_e, tilted_s, kernel=start, mean="plane", mean_gradient=g, max_iter=30)
    b = fit_hyperparameters(elev, slopes, kernel=start, mean="constant", max_iter=30)
    assert a.kernel.lengthscale == pytest.approx(b.kernel.lengthscale, rel=1e-4)
    assert a.kernel.variance == pytest.approx(b.kernel.variance, rel=1e-4)
    assert a.lml == pytest.approx(b.lml, abs=1e-3)
