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


def test_map_fit_without_information_returns_the_prior_centre():
    """Three landmarks with 1e8 m^2 noise say nothing about the kernel: the MAP fit is the prior's median.

    (The noise scale is held at 1: the data do inform it, their scatter is far below the stated noise.)"""
    from arcticnav.mapping.hyperparameters import Hyperprior, LogNormal

    xy = np.array([[0.0, 0.0], [40.0, 10.0], [15.0, 60.0]])
    elev = ElevationObs(xy, np.array([1.0, -2.0, 0.5]), 1e8)
    prior = Hyperprior((LogNormal(10.0, 5.0),), (LogNormal(17.7, 3.0),), LogNormal(1.0, 3.0))
    for solver in ("scalable", "exact"):
        fit = fit_hyperparameters(elev, kernel=SquaredExponential(300.0, 60.0), solver=solver, hyperprior=prior,
                                  fit_noise=False)
        assert fit.kernel.variance == pytest.approx(10.0, rel=0.02)
        assert fit.kernel.lengthscale == pytest.approx(17.7, rel=0.02)
        assert fit.log_prior == pytest.approx(-0.5 * np.sum(np.log(2 * np.pi * np.log([5.0, 3.0, 3.0]) ** 2)),
                                              abs=1e-2)
    # without the prior the start stays where it was (a flat likelihood), far from the prior's centre
    ml = fit_hyperparameters(elev, kernel=SquaredExponential(300.0, 60.0), fit_noise=False)
    assert ml.kernel.variance > 100.0
    assert ml.log_prior == 0.0


def test_map_fit_with_much_data_stays_at_the_likelihood_optimum(prior_draw):
    from arcticnav.mapping.hyperparameters import Hyperprior, LogNormal

    elev, slopes = prior_draw
    start = SquaredExponential(2.0, 40.0)
    ml = fit_hyperparameters(elev, slopes, kernel=start)
    # a prior centred off the truth (alpha 9 -> 3, l 20 -> 35 m), a factor 4 wide
    prior = Hyperprior((LogNormal(3.0, 4.0),), (LogNormal(35.0, 4.0),), LogNormal(1.0, 3.0), LogNormal(1.0, 3.0))
    mp = fit_hyperparameters(elev, slopes, kernel=start, hyperprior=prior)
    assert mp.kernel.lengthscale == pytest.approx(ml.kernel.lengthscale, rel=0.03)
    assert mp.kernel.variance == pytest.approx(ml.kernel.variance, rel=0.15)
    assert mp.slope_noise_scale == pytest.approx(ml.slope_noise_scale, rel=0.05)
    assert mp.lml <= ml.lml + 1e-6  # MAP trades a little likelihood for prior mass
    assert mp.lml + mp.log_prior >= ml.lml + fit_log_prior(prior, ml) - 1e-3


def fit_log_prior(prior, fit):
    from arcticnav.mapping.hyperparameters import _log_prior

    mu, prec = prior.vectors(1)
    x = np.log([fit.kernel.variance, fit.kernel.lengthscale, fit.elevation_noise_scale, fit.slope_noise_scale])
    return _log_prior(x, mu, prec)[0]


def test_map_prior_pulls_a_collapsing_variance_off_its_bound():
    """Ten landmarks exactly on a plane: ML puts the SE variance on its bound, a weak prior keeps it within
    the prior's range (the Table 7 collapse on 8-15 landmarks)."""
    from arcticnav.mapping.hyperparameters import Hyperprior, LogNormal

    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 100, (10, 2))
    elev = ElevationObs(xy, 0.05 * xy[:, 0] - 0.02 * xy[:, 1], 1.0)
    ml = fit_hyperparameters(elev, kernel=SquaredExponential(10.0, 20.0), fit_noise=False)
    prior = Hyperprior((LogNormal(10.0, 5.0),), (LogNormal(17.7, 3.0),))
    mp = fit_hyperparameters(elev, kernel=SquaredExponential(10.0, 20.0), fit_noise=False, hyperprior=prior)
    assert ml.kernel.variance < 1e-3
    assert 10.0 / 5.0**2 < mp.kernel.variance < 10.0


def test_hyperprior_validates_its_input():
    from arcticnav.mapping.hyperparameters import Hyperprior, LogNormal

    with pytest.raises(ValueError, match="factor"):
        LogNormal(1.0, 1.0)
    with pytest.raises(ValueError, match="median"):
        LogNormal(-1.0, 2.0)
    elev = ElevationObs(np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([0.0, 1.0]), 1.0)
    bad = Hyperprior((LogNormal(1.0, 2.0), LogNormal(1.0, 2.0)))
    with pytest.raises(ValueError, match="one entry per kernel term"):
        fit_hyperparameters(elev, kernel=SquaredExponential(1.0, 10.0), hyperprior=bad)


def test_fit_likelihood_with_the_marginalised_plane_is_the_maps(prior_draw):
    """``mean_prior_std``: the fit's reduced-rank likelihood (plane columns appended to the basis) equals
    the exact likelihood of the map with the marginalised plane, and its gradient finite differences."""
    from arcticnav.mapping.gp import _mean_design, _mean_prior
    from arcticnav.mapping.hyperparameters import _augmented_stats

    elev, slopes = prior_draw
    tilted_e = ElevationObs(elev.xy, elev.z + elev.xy @ np.array([0.08, -0.05]), elev.var)
    tilted_s = SlopeObs(slopes.xy, slopes.dzdxy + np.array([0.08, -0.05]), slopes.var)
    prior_std = (100.0, 0.1)
    design = _design(tilted_e, tilted_s)
    mean = _fit_mean(design, "plane", (0.0, 0.0))
    y = _residuals(design, mean)
    h = _mean_design(design, mean)
    basis = HilbertBasis.for_region(design.bounds(), 15.0, margin_m=60.0)
    ne = design.n_e
    se = _augmented_stats(_hilbert_stats(basis, design.xy_e, None, y[:ne], design.var_e), basis, design.xy_e,
                          None, y[:ne], design.var_e, h[:ne])
    sd = _augmented_stats(_hilbert_stats(basis, design.xy_d, design.u_d, y[ne:], design.var_d), basis,
                          design.xy_d, design.u_d, y[ne:], design.var_d, h[ne:])
    extra = _mean_prior(mean, prior_std).var
    x = np.log([9.0, 20.0, 1.0, 1.0])
    lml, grad = reduced_rank_lml(se, sd, basis, x, extra_var=extra)
    exact = TerrainGP(SquaredExponential(9.0, 20.0), mean_prior_std=prior_std, mean_prior_gradient=(0.0, 0.0)).fit(
        elevations=tilted_e, slopes=tilted_s).log_marginal_likelihood()
    assert lml == pytest.approx(exact, abs=1.0)
    step = 1e-5
    for i in range(4):
        e = np.zeros(4)
        e[i] = step
        fd = (reduced_rank_lml(se, sd, basis, x + e, gradient=False, extra_var=extra)[0]
              - reduced_rank_lml(se, sd, basis, x - e, gradient=False, extra_var=extra)[0]) / (2 * step)
        assert grad[i] == pytest.approx(fd, rel=1e-4, abs=1e-4)
    # a fixed plane at the prior's centre (0, 0) misses the 0.08 tilt: the marginalised one scores higher
    fixed = reduced_rank_lml(_hilbert_stats(basis, design.xy_e, None, y[:ne], design.var_e),
                             _hilbert_stats(basis, design.xy_d, design.u_d, y[ne:], design.var_d), basis, x,
                             gradient=False)[0]
    assert lml > fixed + 10.0


def test_laplace_std_shrinks_with_data_and_the_posterior_mean_exceeds_the_mode():
    from arcticnav.mapping.hyperparameters import Hyperprior, LogNormal

    rng = np.random.default_rng(7)
    prior = Hyperprior((LogNormal(10.0, 5.0),), (LogNormal(17.7, 3.0),), LogNormal(1.0, 3.0))
    stds = []
    for n in (12, 150):
        xy = rng.uniform(0, 150, (n, 2))
        k = covariance(SquaredExponential(9.0, 20.0), xy, xy)
        z = np.linalg.cholesky(k + 0.25 * np.eye(n)) @ rng.normal(size=n)
        fit = fit_hyperparameters(ElevationObs(xy, z, 0.25), kernel=SquaredExponential(5.0, 25.0),
                                  hyperprior=prior, laplace=True, max_iter=40)
        assert len(fit.log_std) == 4 and np.isnan(fit.log_std[3])  # no slopes: that scale is not free
        stds.append(fit.log_std[0])
        pm = fit.posterior_mean_kernel()
        assert pm.variance == pytest.approx(fit.kernel.variance * np.exp(0.5 * fit.log_std[0] ** 2))
        assert pm.lengthscale == fit.kernel.lengthscale
    # with few points the log variance is known to about the prior's width (log 5 = 1.6), with many far better
    assert 0.3 < stds[0] < np.log(5.0) + 0.1
    assert stds[1] < 0.7 * stds[0]
    with pytest.raises(ValueError, match="laplace"):
        fit_hyperparameters(ElevationObs(xy, z, 0.25), kernel=SquaredExponential(5.0, 25.0),
                            max_iter=5).posterior_mean_kernel()
