"""Tests of the GP terrain map (thesis eqs 51-62, 75): kernel blocks, solvers, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arcticnav.mapping import ElevationObs, SlopeObs, SquaredExponential, TerrainGP
from arcticnav.mapping.gp import (
    HilbertBasis,
    _hilbert_stats,
    blocked_cholesky,
    covariance,
    grid_axes,
)

KERNEL = SquaredExponential(variance=20.0, lengthscale=25.0)


def _terrain(xy: np.ndarray) -> np.ndarray:
    return 5 * np.sin(xy[:, 0] / 40) + 3 * np.cos(xy[:, 1] / 30) + 0.02 * xy[:, 0]


def _terrain_grad(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([5 / 40 * np.cos(xy[:, 0] / 40) + 0.02, -3 / 30 * np.sin(xy[:, 1] / 30)])


@pytest.fixture(scope="module")
def small_problem():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 200, (300, 2))
    elev = ElevationObs(xy, _terrain(xy) + rng.normal(0, 0.3, 300), 0.09)
    gx, gy = np.meshgrid(np.arange(0, 201, 10.0), np.arange(0, 201, 10.0))
    sxy = np.column_stack([gx.ravel(), gy.ravel()])
    slopes = SlopeObs(sxy, _terrain_grad(sxy) + rng.normal(0, 0.01, sxy.shape), 0.01**2)
    query = rng.uniform(-50, 250, (400, 2))
    return elev, slopes, query


# -- kernel derivative blocks (eqs 57-61) against finite differences of eq 51 ---------------------------


def test_kernel_value_block_is_eq51():
    xa = np.array([[0.0, 0.0], [3.0, 4.0]])
    xb = np.array([[0.0, 0.0]])
    k = covariance(KERNEL, xa, xb)
    assert k[0, 0] == pytest.approx(20.0)
    assert k[1, 0] == pytest.approx(20.0 * math.exp(-25.0 / (2 * 25.0**2)))


def test_kernel_derivative_blocks_equal_finite_differences():
    rng = np.random.default_rng(1)
    xa = rng.uniform(-30, 30, (7, 2))
    xb = rng.uniform(-30, 30, (5, 2))
    ang_a, ang_b = rng.uniform(0, 2 * np.pi, 7), rng.uniform(0, 2 * np.pi, 5)
    ua = np.column_stack([np.cos(ang_a), np.sin(ang_a)])
    ub = np.column_stack([np.cos(ang_b), np.sin(ang_b)])
    h = 1e-3

    def k(a, b):
        return np.diag(covariance(KERNEL, a, b)) if a.shape == b.shape else covariance(KERNEL, a, b)

    # cov(u.grad f(a), f(b)) = d/dh k(a + h u, b)        (eq 59)
    fd_db = (covariance(KERNEL, xa + h * ua, xb) - covariance(KERNEL, xa - h * ua, xb)) / (2 * h)
    np.testing.assert_allclose(covariance(KERNEL, xa, xb, direction_a=ua), fd_db, rtol=1e-5, atol=1e-9)
    # cov(f(a), v.grad f(b)) = d/dh k(a, b + h v)        (eq 60)
    kp = np.stack([covariance(KERNEL, xa, xb[j:j + 1] + h * ub[j]) for j in range(5)], axis=1)[..., 0]
    km = np.stack([covariance(KERNEL, xa, xb[j:j + 1] - h * ub[j]) for j in range(5)], axis=1)[..., 0]
    np.testing.assert_allclose(covariance(KERNEL, xa, xb, direction_b=ub), (kp - km) / (2 * h),
                               rtol=1e-5, atol=1e-9)
    # cov(u.grad f(a), v.grad f(b)): mixed second difference (eq 61), including a = b (Kronecker term)
    xb2 = np.concatenate([xb, xa[:2]])
    ub2 = np.concatenate([ub, ua[:2]])
    dd = covariance(KERNEL, xa, xb2, direction_a=ua, direction_b=ub2)
    fd = np.empty_like(dd)
    for j in range(xb2.shape[0]):
        def c(sa, sb, j=j):
            return covariance(KERNEL, xa + sa * h * ua, xb2[j:j + 1] + sb * h * ub2[j])[:, 0]
        fd[:, j] = (c(1, 1) - c(1, -1) - c(-1, 1) + c(-1, -1)) / (4 * h * h)
    np.testing.assert_allclose(dd, fd, rtol=1e-4, atol=1e-7)
    # the a = b diagonal is alpha / l^2 (u . u)
    assert dd[0, 5] == pytest.approx(KERNEL.slope_variance * float(ua[0] @ ua[0]), rel=1e-12)
    del k


def test_thesis_gamma_reading():
    k = SquaredExponential.from_thesis(10.0, 315.0)
    assert k.lengthscale == pytest.approx(math.sqrt(315.0))
    assert SquaredExponential().lengthscale == pytest.approx(17.748, abs=1e-3)


def test_far_kernel_values_are_clamped_to_zero():
    k = covariance(KERNEL, np.zeros((1, 2)), np.array([[30 * 25.0, 0.0]]), direction_a=np.array([[1.0, 0]]))
    assert k[0, 0] == 0.0
    near = covariance(KERNEL, np.zeros((1, 2)), np.array([[8.0 * 25.0, 0.0]]))
    assert 0 < near[0, 0] < 1e-12


# -- blocked Cholesky -----------------------------------------------------------------------------------


def test_blocked_cholesky_matches_lapack():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(300, 300))
    spd = a @ a.T + 300 * np.eye(300)
    l = np.tril(blocked_cholesky(spd.copy(), block=64))
    np.testing.assert_allclose(l, np.linalg.cholesky(spd), rtol=1e-10, atol=1e-10)


# -- solver contract: every solver must pass these -------------------------------------------------------


class SolverContract:
    solver = "exact"

    def gp(self, **kw) -> TerrainGP:
        kw.setdefault("kernel", KERNEL)
        return TerrainGP(solver=self.solver, **kw)

    def test_plane_from_slopes_only_recovers_gradient(self):
        g = np.array([0.1, -0.05])
        gx, gy = np.meshgrid(np.arange(0, 101, 5.0), np.arange(0, 101, 5.0))
        sxy = np.column_stack([gx.ravel(), gy.ravel()])
        slopes = SlopeObs(sxy, np.tile(g, (sxy.shape[0], 1)), 1e-4)
        for mean in ("zero", "plane"):
            gp = self.gp(mean=mean, domain=(0, 100, 0, 100)).fit(slopes=slopes)
            p = np.array([[30.0, 40.0], [60.0, 70.0], [50.0, 50.0]])
            h = 1.0
            mx = gp.predict(p + [h, 0], return_std=False)[0] - gp.predict(p - [h, 0], return_std=False)[0]
            my = gp.predict(p + [0, h], return_std=False)[0] - gp.predict(p - [0, h], return_std=False)[0]
            np.testing.assert_allclose(mx / (2 * h), g[0], atol=2e-3)
            np.testing.assert_allclose(my / (2 * h), g[1], atol=2e-3)

    def test_noise_free_elevations_are_interpolated_with_small_std(self):
        rng = np.random.default_rng(3)
        xy = rng.uniform(0, 100, (60, 2))
        z = _terrain(xy)
        gp = self.gp(domain=(0, 100, 0, 100)).fit(elevations=ElevationObs(xy, z, 1e-4))
        m, s = gp.predict(xy)
        np.testing.assert_allclose(m, z, atol=0.02)
        assert np.all(s < 0.05)
        far_m, far_s = gp.predict(np.array([[5000.0, 5000.0]]))
        off, grad, ref = gp.mean_surface
        assert far_m[0] == pytest.approx(off + (np.array([5000.0, 5000.0]) - ref) @ grad, abs=1e-6)
        # far out the std is the prior's plus the extrapolated plane's, growing with distance
        mid_s = gp.predict(np.array([[1000.0, 1000.0]]))[1]
        assert math.sqrt(KERNEL.variance) < mid_s[0] < far_s[0]
        fixed = self.gp(domain=(0, 100, 0, 100), mean_prior_std=None).fit(elevations=ElevationObs(xy, z, 1e-4))
        assert fixed.predict(np.array([[5000.0, 5000.0]]))[1][0] == pytest.approx(math.sqrt(KERNEL.variance),
                                                                                 rel=1e-3)

    def test_marginalised_plane_matches_generalised_least_squares(self):
        """A noisy plane and a negligible GP term: the map is the Bayesian linear regression of the plane."""
        rng = np.random.default_rng(5)
        xy = rng.uniform(0, 100, (80, 2))
        sigma = 0.5
        z = 3.0 + 0.2 * xy[:, 0] - 0.1 * xy[:, 1] + rng.normal(0, sigma, 80)
        prior = (10.0, 0.3)
        gp = TerrainGP(SquaredExponential(1e-6, 25.0), solver=self.solver, domain=(0, 100, 0, 100),
                       mean_prior_std=prior).fit(elevations=ElevationObs(xy, z, sigma**2))
        off, grad, ref = gp.mean_surface
        h = np.column_stack([np.ones(80), xy - ref])
        b_inv = np.diag(1.0 / np.array([prior[0], prior[1], prior[1]]) ** 2)
        cov = np.linalg.inv(b_inv + h.T @ h / sigma**2)
        wls = np.linalg.lstsq(h, z, rcond=None)[0]  # the prior's centre
        coef = wls + cov @ (h.T @ (z - h @ wls) / sigma**2)
        np.testing.assert_allclose([off, *grad], coef, rtol=1e-4, atol=1e-6)
        q = np.array([[50.0, 50.0], [400.0, -300.0], [2000.0, 1500.0]])
        hq = np.column_stack([np.ones(3), q - ref])
        expect = np.sqrt(np.einsum("ij,jk,ik->i", hq, cov, hq) + 1e-6)
        np.testing.assert_allclose(gp.predict(q)[1], expect, rtol=2e-3)

    def test_plane_prior_centred_on_a_given_gradient_is_bayesian_linear_regression(self):
        """An informative gradient prior N(g0, s^2): the posterior plane shrinks to g0 as R&W eq 2.42 says."""
        rng = np.random.default_rng(6)
        xy = rng.uniform(0, 60, (12, 2))
        sigma = 2.0
        z = 3.0 + 0.2 * xy[:, 0] - 0.1 * xy[:, 1] + rng.normal(0, sigma, 12)
        prior, g0 = (50.0, 0.03), (0.0, 0.0)
        gp = TerrainGP(SquaredExponential(1e-6, 25.0), solver=self.solver, domain=(0, 60, 0, 60),
                       mean_prior_std=prior, mean_prior_gradient=g0).fit(elevations=ElevationObs(xy, z, sigma**2))
        off, grad, ref = gp.mean_surface
        h = np.column_stack([np.ones(12), xy - ref])
        b_inv = np.diag(1.0 / np.array([prior[0], prior[1], prior[1]]) ** 2)
        centre = np.array([np.mean(z - (xy - ref) @ np.array(g0)), *g0])  # offset fitted, gradient given
        cov = np.linalg.inv(b_inv + h.T @ h / sigma**2)
        coef = cov @ (b_inv @ centre + h.T @ z / sigma**2)
        np.testing.assert_allclose([off, *grad], coef, rtol=1e-4, atol=1e-6)
        assert np.all(np.abs(grad) < np.abs([0.2, -0.1]))  # pulled towards the prior's 0
        vague = TerrainGP(SquaredExponential(1e-6, 25.0), solver=self.solver, domain=(0, 60, 0, 60),
                          mean_prior_std=(50.0, 0.5)).fit(elevations=ElevationObs(xy, z, sigma**2))
        far = np.array([[600.0, 600.0]])
        assert gp.predict(far)[1][0] < vague.predict(far)[1][0]
        with pytest.raises(ValueError, match="mean_prior_gradient"):
            TerrainGP(mean_prior_gradient=(0.1,))

    def test_directional_slopes_equal_partial_derivatives(self, small_problem):
        elev, slopes, query = small_problem
        n = len(slopes)
        u = np.concatenate([np.tile([1.0, 0.0], (n, 1)), np.tile([0.0, 1.0], (n, 1))])
        directional = SlopeObs(np.concatenate([slopes.xy, slopes.xy]), var=1e-4, direction=u,
                               value=np.concatenate([slopes.dzdxy[:, 0], slopes.dzdxy[:, 1]]))
        a = self.gp(domain=(0, 200, 0, 200)).fit(elevations=elev, slopes=slopes).predict(query)
        b = self.gp(domain=(0, 200, 0, 200)).fit(elevations=elev, slopes=directional).predict(query)
        np.testing.assert_allclose(a[0], b[0], atol=1e-6)
        np.testing.assert_allclose(a[1], b[1], atol=1e-6)

    def test_slopes_improve_the_map_and_inputs_are_not_modified(self, small_problem):
        elev, slopes, query = small_problem
        xy_before = elev.xy.copy()
        truth = _terrain(query)
        only = self.gp(domain=(-50, 250, -50, 250)).fit(elevations=elev).predict(query, return_std=False)[0]
        both = self.gp(domain=(-50, 250, -50, 250)).fit(elevations=elev, slopes=slopes).predict(
            query, return_std=False)[0]
        assert np.sqrt(np.mean((both - truth) ** 2)) < np.sqrt(np.mean((only - truth) ** 2))
        np.testing.assert_array_equal(elev.xy, xy_before)

    def test_predict_grid_is_north_up_and_matches_predict(self, small_problem):
        elev, slopes, _ = small_problem
        gp = self.gp(domain=(0, 200, 0, 200)).fit(elevations=elev, slopes=slopes)
        grid = gp.predict_grid((0, 200, 0, 100), 10.0)
        assert grid.mean.shape == (10, 20) and grid.std.shape == (10, 20)
        assert grid.y[0] > grid.y[-1] and grid.x[0] < grid.x[-1]
        xx, yy = np.meshgrid(grid.x, grid.y)
        m, s = gp.predict(np.column_stack([xx.ravel(), yy.ravel()]))
        np.testing.assert_allclose(grid.mean.ravel(), m, atol=1e-8)
        np.testing.assert_allclose(grid.std.ravel(), s, atol=1e-6)

    def test_log_marginal_likelihood_prefers_the_true_lengthscale(self):
        rng = np.random.default_rng(4)
        xy = rng.uniform(0, 150, (250, 2))
        # a draw from the prior with l = 20 m
        k = covariance(SquaredExponential(4.0, 20.0), xy, xy) + 1e-2 * np.eye(250)
        z = np.linalg.cholesky(k) @ rng.normal(size=250)
        obs = ElevationObs(xy, z, 1e-2)
        lml = {ls: self.gp(kernel=SquaredExponential(4.0, ls), mean="zero").fit(elevations=obs)
               .log_marginal_likelihood() for ls in (8.0, 20.0, 50.0)}
        assert lml[20.0] > lml[8.0] and lml[20.0] > lml[50.0]


class TestExactSolver(SolverContract):
    solver = "exact"

    def test_lml_equals_dense_formula(self):
        rng = np.random.default_rng(5)
        xy = rng.uniform(0, 50, (40, 2))
        z = rng.normal(size=40)
        gp = TerrainGP(KERNEL, mean="zero", jitter=0.0).fit(elevations=ElevationObs(xy, z, 0.5))
        k = covariance(KERNEL, xy, xy) + 0.5 * np.eye(40)
        sign, logdet = np.linalg.slogdet(k)
        ref = -0.5 * z @ np.linalg.solve(k, z) - 0.5 * logdet - 20 * math.log(2 * math.pi)
        assert gp.log_marginal_likelihood() == pytest.approx(ref, rel=1e-10)


class TestScalableSolver(SolverContract):
    solver = "scalable"

    def test_agrees_with_exact_solver(self, small_problem):
        elev, slopes, query = small_problem
        ex = TerrainGP(KERNEL, solver="exact").fit(elevations=elev, slopes=slopes)
        m1, s1 = ex.predict(query)
        # slopes here are 4x more precise than the thesis's (0.01 vs 0.04): the posterior resolves finer
        # detail and the basis must reach higher; the error falls fast with basis_factor
        errors = []
        for factor in (4.0, 5.5):
            sc = TerrainGP(KERNEL, solver="scalable", domain=(-50, 250, -50, 250), basis_factor=factor)
            m2, s2 = sc.fit(elevations=elev, slopes=slopes).predict(query)
            errors.append(np.sqrt(np.mean((m1 - m2) ** 2)))
        assert errors[1] < 0.01 < errors[0]
        assert np.max(np.abs(s1 - s2)) < 0.01
        assert sc.log_marginal_likelihood() == pytest.approx(ex.log_marginal_likelihood(), abs=0.5)

    def test_grid_and_scattered_builds_agree(self, small_problem):
        _, slopes, _ = small_problem
        basis = HilbertBasis.for_region((0, 200, 0, 200), 25.0)
        xy, u, v, var = slopes.rows()
        grid = _hilbert_stats(basis, xy, u, v, var)
        scattered = _hilbert_stats(basis, xy, u, v, var, chunk=97)
        # force the scattered path by jittering one coordinate negligibly per row
        xy_s = xy + np.arange(xy.shape[0])[:, None] * 1e-12
        scattered = _hilbert_stats(basis, xy_s, u, v, var)
        np.testing.assert_allclose(grid.gram, scattered.gram, rtol=1e-6, atol=1e-6 * np.abs(grid.gram).max())
        np.testing.assert_allclose(grid.rhs, scattered.rhs, rtol=1e-6, atol=1e-6 * np.abs(grid.rhs).max())

    def test_basis_follows_lengthscale(self):
        a = HilbertBasis.for_region((0, 600, 0, 600), 17.7)
        b = HilbertBasis.for_region((0, 600, 0, 600), 35.4)
        assert a.n_basis[0] > 1.6 * b.n_basis[0]  # the margin also scales with l
        half = a.half_width_m[0]
        assert a.n_basis[0] >= 8 * half / (math.pi * 17.7)
        with pytest.raises(ValueError, match="tiled solver"):
            HilbertBasis.for_region((0, 10000, 0, 10000), 17.7)


# -- bad input ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ElevationObs([[0, 0], [np.nan, 1]], [1, 2], 1.0), "NaN"),
        (lambda: ElevationObs([[0, 0], [1, 1]], [1, np.nan], 1.0), "NaN"),
        (lambda: ElevationObs([[0, 0], [1, 1]], [1, 2], 0.0), "> 0"),
        (lambda: ElevationObs([[0, 0], [1, 1]], [1, 2], [1.0, -1.0]), "> 0"),
        (lambda: ElevationObs(np.zeros((0, 2)), np.zeros(0), 1.0), "empty"),
        (lambda: ElevationObs([[0, 0], [1, 1]], [1, 2, 3], 1.0), "shape"),
        (lambda: ElevationObs([[0, 0, 0]], [1], 1.0), r"\(N, 2\)"),
        (lambda: ElevationObs([[0, 0], [1, 1]], [1, 2], [1.0, 1.0, 1.0]), "shape"),
        (lambda: SlopeObs([[0, 0]], [[0.1, np.nan]], 1e-3), "NaN"),
        (lambda: SlopeObs([[0, 0]], [[0.1, 0.2]], 0.0), "> 0"),
        (lambda: SlopeObs([[0, 0]], [[0.1, 0.2, 0.3]], 1e-3), "shape"),
        (lambda: SlopeObs([[0, 0]], var=1e-3, direction=[[1.0, 1.0]], value=[0.1]), "unit"),
        (lambda: SlopeObs([[0, 0]], var=1e-3, direction=[[1.0, 0.0]]), "value"),
        (lambda: SlopeObs([[0, 0]], [[0.1, 0.2]], 1e-3, direction=[[1.0, 0.0]], value=[0.1]), "either"),
        (lambda: TerrainGP().fit(), "no observations"),
        (lambda: TerrainGP(solver="magic"), "solver"),
        (lambda: TerrainGP(mean="cubic"), "mean"),
        (lambda: SquaredExponential(-1.0, 10.0), "variance"),
        (lambda: SquaredExponential(1.0, 0.0), "lengthscale"),
        (lambda: TerrainGP().predict([[0.0, 0.0]]), "not fitted"),
        (lambda: TerrainGP().fit(elevations=ElevationObs([[0, 0]], [1], 1.0)).predict([[0, 0, 0]]), "shape"),
        (lambda: TerrainGP().fit(elevations=([[0, 0]], [1], 1.0)), "ElevationObs"),
        (lambda: grid_axes((0, -1, 0, 1), 1.0), "bounds"),
    ],
)
def test_bad_input_gives_one_line_value_error(make, match):
    with pytest.raises(ValueError, match=match) as info:
        make()
    assert "\n" not in str(info.value)


def test_from_config_builds_the_same_model():
    gp = TerrainGP.from_config({"kernel_terms": [(4.0, 20.0), (50.0, 200.0)], "solver": "scalable",
                                "domain_m": (0, 100, 0, 100)})
    assert gp.solver == "scalable" and len(gp.kernel.parts) == 2
    gp1 = TerrainGP.from_config({"variance_m2": 3.0, "lengthscale_m": 12.0})
    assert gp1.kernel == SquaredExponential(3.0, 12.0)
