"""The along-path attitude-error model of slope observations (issue 4, round 7: ``AttitudeBias``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arcticnav.mapping.gp import (
    AttitudeBias,
    ElevationObs,
    SlopeObs,
    SquaredExponential,
    TerrainGP,
    _bias_columns,
    _design,
    _exact_covariance,
    _fit_mean,
    _mean_design,
    _mean_prior,
    _residuals,
)
from arcticnav.mapping.hyperparameters import Hyperprior, LogNormal, fit_hyperparameters
from arcticnav.mapping.observations import grid_slopes

BIAS = AttitudeBias(math.tan(math.radians(1.0)), 20.0)


def _f(x, y):
    return 3.0 * np.sin(x / 15.0) + 2.0 * np.cos(y / 11.0)


def _grad(x, y):
    return np.column_stack([3.0 / 15.0 * np.cos(x / 15.0), -2.0 / 11.0 * np.sin(y / 11.0)])


def _straight_run(rng, length_m=100.0, n=1500, tilt=(0.0, 0.0), terrain=True):
    """Samples 1.5-10 m ahead of a rover driving along y = 40 from x = 0 to ``length_m``."""
    s = np.sort(rng.uniform(0.0, length_m, n))
    rover = np.column_stack([s, np.full(n, 40.0)])
    pxy = rover + np.column_stack([rng.uniform(1.5, 10.0, n), rng.uniform(-4.0, 4.0, n)])
    g = _grad(*pxy.T) if terrain else np.zeros((n, 2))
    noisy = g + np.asarray(tilt) + 0.04 * rng.normal(size=(n, 2))
    return pxy, noisy, s


def _small_problem(seed=1):
    rng = np.random.default_rng(seed)
    pxy, noisy, s = _straight_run(rng)
    slopes = grid_slopes(pxy, noisy, 0.04**2, path_m=s)
    xy_e = np.column_stack([rng.uniform(0.0, 110.0, 15), rng.uniform(30.0, 50.0, 15)])
    elev = ElevationObs(xy_e, _f(*xy_e.T) + 0.5 * rng.normal(size=15), 0.25)
    return elev, slopes


# ------------------------------------------------------------------------------------------ the model


def test_bias_covariance_is_the_ou_formula():
    knots = np.array([0.0, 5.0, 10.0, 30.0])
    c = BIAS.covariance(knots)
    s2 = BIAS.sigma**2
    assert c[0, 0] == pytest.approx(s2)
    assert c[0, 1] == pytest.approx(s2 * math.exp(-5.0 / 20.0))
    assert c[1, 3] == pytest.approx(s2 * math.exp(-25.0 / 20.0))
    assert np.allclose(c, c.T)
    # rows of samples taken exactly at the knots: the bias block of the covariance is the OU process per
    # axis (dz/dx rows see b_x, dz/dy rows b_y), independent across axes and absent from elevation rows
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 5.0]])
    path = np.array([0.0, 5.0, 10.0, 30.0])
    sl = grid_slopes(xy, np.zeros((4, 2)), 1e-4, path_m=path, spacing_m=5.0, radius_m=1.0)
    # multiples of 5 m next to the samples (15 and 20 carry no sample: round-7 review drops such knots)
    assert np.allclose(sl.path_knots_m, [0.0, 5.0, 10.0, 15.0, 25.0, 30.0])
    elev = ElevationObs(np.array([[50.0, 50.0]]), np.array([0.0]), 1.0)
    design = _design(elev, sl)
    cols = _bias_columns(design, BIAS)
    cov = cols @ cols.T
    n_e, n = design.n_e, sl.xy.shape[0]
    s_node = np.array([path[np.argmin(np.hypot(*(xy - p).T))] for p in sl.xy])  # grid_slopes sorts its nodes
    ou = s2 * np.exp(-np.abs(s_node[:, None] - s_node[None, :]) / 20.0)
    xx = cov[n_e:n_e + n, n_e:n_e + n]
    yy = cov[n_e + n:, n_e + n:]
    xy_block = cov[n_e:n_e + n, n_e + n:]
    assert np.allclose(xx, ou, rtol=1e-10, atol=1e-14)
    assert np.allclose(yy, ou, rtol=1e-10, atol=1e-14)
    assert np.allclose(xy_block, 0.0)
    assert np.allclose(cov[:n_e], 0.0)


def test_directional_rows_carry_u_dot_b():
    xy = np.array([[0.0, 0.0], [5.0, 0.0]])
    u = np.array([[0.6, 0.8], [1.0, 0.0]])
    w = np.array([[1.0, 0.0], [0.0, 1.0]])
    sl = SlopeObs(xy, var=1e-4, direction=u, value=np.zeros(2), path_knots_m=np.array([0.0, 5.0]),
                  path_weights=w)
    cols = _bias_columns(_design(None, sl), BIAS)
    cov = cols @ cols.T
    c01 = BIAS.sigma**2 * math.exp(-5.0 / 20.0)
    assert cov[0, 0] == pytest.approx(BIAS.sigma**2 * (0.36 + 0.64))
    assert cov[0, 1] == pytest.approx(0.6 * 1.0 * c01)


def test_grid_slopes_hat_weights_and_subset():
    rng = np.random.default_rng(0)
    pxy, noisy, s = _straight_run(rng, n=400)
    sl = grid_slopes(pxy, noisy, 0.04**2, path_m=s, knot_spacing_m=5.0)
    assert np.allclose(sl.path_weights.sum(1), 1.0)
    assert sl.path_knots_m[0] <= s.min() and sl.path_knots_m[-1] >= s.max()
    assert np.allclose(np.diff(sl.path_knots_m), 5.0)
    sub = sl.subset(np.arange(len(sl)) % 2 == 0)
    assert np.array_equal(sub.path_knots_m, sl.path_knots_m)
    assert np.array_equal(sub.path_weights, sl.path_weights[::2])
    # a node whose one sample lies on a knot has a one-hot row
    one = grid_slopes(np.array([[0.0, 0.0]]), np.zeros((1, 2)), 1e-4, path_m=np.array([10.0]))
    assert np.count_nonzero(one.path_weights) == 1 and one.path_weights.max() == pytest.approx(1.0)
    # without path_m nothing changes
    plain = grid_slopes(pxy, noisy, 0.04**2)
    assert plain.path_weights is None and np.array_equal(plain.dzdxy, sl.dzdxy)


# ------------------------------------------------------------------------------------------ solvers


def test_exact_and_scalable_agree_with_the_bias_model():
    elev, slopes = _small_problem()
    q = np.array([[20.0, 40.0], [60.0, 42.0], [90.0, 38.0], [50.0, 80.0], [10.0, 10.0]])
    out = {}
    for solver in ("exact", "scalable"):
        gp = TerrainGP(SquaredExponential(8.0, 14.0), solver=solver, domain=(-20, 130, 0, 90),
                       attitude_bias=BIAS).fit(elevations=elev, slopes=slopes)
        out[solver] = (*gp.predict(q), gp.log_marginal_likelihood(), gp.mean_surface[1])
    (me, se, le, ge), (ms, ss, ls, gs) = out["exact"], out["scalable"]
    assert np.max(np.abs(me - ms)) < 0.02
    assert np.max(np.abs(se - ss)) < 0.005
    assert abs(le - ls) < 0.5
    assert np.allclose(ge, gs, atol=1e-3)


def test_exact_lml_is_the_gaussian_density_with_the_bias_covariance():
    elev, slopes = _small_problem(seed=2)
    kernel = SquaredExponential(8.0, 14.0)
    gp = TerrainGP(kernel, solver="exact", attitude_bias=BIAS, jitter=0.0, slope_noise_scale=1.3)
    gp.fit(elevations=elev, slopes=slopes)
    design = _design(elev, slopes)
    mean = _fit_mean(design, "plane")
    prior = _mean_prior(mean, (100.0, 0.5))
    h = _mean_design(design, mean)
    k = _exact_covariance(design, kernel, 1.0, 1.3, 0.0, hb=(h, prior.var))
    k = np.tril(k) + np.tril(k, -1).T
    g = _bias_columns(design, BIAS)
    k += g @ g.T
    y = _residuals(design, mean)
    sign, logdet = np.linalg.slogdet(k)
    ref = -0.5 * y @ np.linalg.solve(k, y) - 0.5 * logdet - 0.5 * y.size * math.log(2 * math.pi)
    assert sign > 0
    assert gp.log_marginal_likelihood() == pytest.approx(ref, abs=1e-6)
    off = TerrainGP(kernel, solver="exact", jitter=0.0, slope_noise_scale=1.3).fit(elevations=elev, slopes=slopes)
    assert abs(off.log_marginal_likelihood() - ref) > 0.1  # the bias is in the likelihood


@pytest.mark.parametrize("solver", ["exact", "scalable"])
def test_constant_tilt_is_partly_absorbed_and_the_std_grows(solver):
    # flat terrain, a 300 m straight run, every slope carrying the same tilt of 0.02 in x (an attitude
    # error that persists over the whole run): without the model the map reads it as a 6 m rise
    rng = np.random.default_rng(4)
    pxy, noisy, s = _straight_run(rng, length_m=300.0, n=3000, tilt=(0.02, 0.0), terrain=False)
    slopes = grid_slopes(pxy, noisy, 0.04**2, path_m=s)
    elev = ElevationObs(np.array([[0.0, 30.0], [150.0, 52.0], [300.0, 30.0]]), np.zeros(3), 4.0)
    ends = np.array([[20.0, 40.0], [280.0, 40.0], [150.0, 40.0]])
    res = {}
    for name, bias in (("off", None), ("on", BIAS)):
        gp = TerrainGP(SquaredExponential(4.0, 40.0), solver=solver, domain=(-20, 330, 0, 80), mean="constant",
                       attitude_bias=bias).fit(elevations=elev, slopes=slopes)
        m, sd = gp.predict(ends)
        res[name] = ((m[1] - m[0]) / 260.0, sd)
    grad_off, sd_off = res["off"]
    grad_on, sd_on = res["on"]
    assert grad_off > 0.012  # most of the tilt becomes terrain without the model
    assert grad_on < 0.75 * grad_off  # the bias takes a share of it
    assert np.all(sd_on > sd_off * 1.05)


def test_fit_hyperparameters_with_the_bias_scores_the_map_model():
    elev, slopes = _small_problem(seed=3)
    kernel = SquaredExponential(8.0, 14.0)
    kw = {"kernel": kernel, "mean_prior_std": (100.0, 0.5), "max_iter": 15, "max_rounds": 2}
    res_on = fit_hyperparameters(elev, slopes, attitude_bias=BIAS, **kw)
    res_off = fit_hyperparameters(elev, slopes, **kw)
    assert np.isfinite(res_on.lml) and np.isfinite(res_off.lml)
    assert res_on.lml != pytest.approx(res_off.lml, abs=1e-3)
    gp = TerrainGP(res_on.kernel, solver="exact", elevation_noise_scale=res_on.elevation_noise_scale,
                   slope_noise_scale=res_on.slope_noise_scale, attitude_bias=BIAS).fit(elevations=elev, slopes=slopes)
    # the fit's reduced-rank (coarser basis) likelihood is the exact one of the map's model
    assert gp.log_marginal_likelihood() == pytest.approx(res_on.lml, abs=2.0)


# ------------------------------------------------------------------------------------------ bad input


def test_bad_input_raises():
    rng = np.random.default_rng(0)
    pxy, noisy, s = _straight_run(rng, n=50)
    with pytest.raises(ValueError, match="path_m"):
        grid_slopes(pxy, noisy, 1e-3, path_m=s[:-1])
    bad = s.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="path_m"):
        grid_slopes(pxy, noisy, 1e-3, path_m=bad)
    with pytest.raises(ValueError, match="knot_spacing_m"):
        grid_slopes(pxy, noisy, 1e-3, path_m=s, knot_spacing_m=0.0)
    for sigma, corr in ((-0.01, 20.0), (0.0, 20.0), (0.01, 0.0), (float("nan"), 20.0), (0.01, -5.0)):
        with pytest.raises(ValueError, match="AttitudeBias"):
            AttitudeBias(sigma, corr)
    xy = np.zeros((2, 2))
    with pytest.raises(ValueError, match="together"):
        SlopeObs(xy, np.zeros((2, 2)), 1e-3, path_knots_m=np.array([0.0, 5.0]))
    with pytest.raises(ValueError, match="path_weights"):
        SlopeObs(xy, np.zeros((2, 2)), 1e-3, path_knots_m=np.array([0.0, 5.0]), path_weights=np.ones((2, 3)))
    with pytest.raises(ValueError, match="increasing"):
        SlopeObs(xy, np.zeros((2, 2)), 1e-3, path_knots_m=np.array([5.0, 0.0]), path_weights=np.ones((2, 2)))
    with pytest.raises(ValueError, match="path_weights"):
        SlopeObs(xy, np.zeros((2, 2)), 1e-3, path_knots_m=np.array([0.0, 5.0]),
                 path_weights=np.array([[np.nan, 1.0], [0.5, 0.5]]))
    with pytest.raises(ValueError, match="path design"):
        TerrainGP(attitude_bias=BIAS).fit(slopes=grid_slopes(pxy, noisy, 1e-3))
    with pytest.raises(ValueError, match="attitude_bias"):
        TerrainGP(attitude_bias=(0.01, 20.0))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------ default


def _golden_problem():
    rng = np.random.default_rng(3)

    def f(x, y):
        return 3 * np.sin(x / 15.0) + 2 * np.cos(y / 11.0) + 0.05 * x

    def g(x, y):
        return np.column_stack([3 / 15.0 * np.cos(x / 15.0) + 0.05, -2 / 11.0 * np.sin(y / 11.0)])

    xy = rng.uniform(0, 80, (25, 2))
    elev = ElevationObs(xy, f(*xy.T) + 0.3 * rng.normal(size=25), 0.09)
    s = rng.uniform(0, 80, (600, 2))
    sl = grid_slopes(s, g(*s.T) + 0.03 * rng.normal(size=(600, 2)), 0.03**2, error_correlation=0.16)
    return elev, sl


#: computed before round 7 (``out/terrain_v7_diag/baseline.py``); with the model off the code reproduces them
#: bit for bit on the development machine (compared with ``np.array_equal``); the tolerance here only allows
#: for another BLAS
GOLDEN = {
    "exact_mean": [3.0194540977282514, 1.5217500336441143, 1.4275280228007956, 4.495383160212468,
                   -3.0989015111797373, 5.294135883336206],
    "exact_std": [0.11907841354745494, 0.08283353398901355, 0.10308893421783251, 4.6241265355094106,
                  3.631842804518999, 0.10174326118605832],
    "exact_lml": 844.396713896198,
    "scalable_mean": [3.0194435325162625, 1.5242575505156468, 1.426875085954804, 4.227401839396957,
                      -2.7949252896069874, 5.294453940293786],
    "scalable_std": [0.11924774348394908, 0.08288392390381831, 0.10320160726573326, 4.4805617707474825,
                     3.533468422522442, 0.10189654343545214],
    "scalable_lml": 844.3682578258007,
    "fit": [25.363622938423898, 31.792951156600736, 1.1893471250105596, 1.01144292641242, 945.8021330217093],
}


def test_default_is_unchanged():
    elev, sl = _golden_problem()
    q = np.array([[5.0, 5.0], [40.0, 40.0], [70.0, 12.0], [120.0, 60.0], [-30.0, 20.0], [33.3, 77.7]])
    k = SquaredExponential(8.0, 14.0) + SquaredExponential(30.0, 60.0)
    for solver in ("exact", "scalable"):
        gp = TerrainGP(k, solver=solver, domain=(-40, 130, -10, 90), mean_prior_std=(100.0, 0.5),
                       slope_noise_scale=0.7).fit(elevations=elev, slopes=sl)
        m, s = gp.predict(q)
        np.testing.assert_allclose(m, GOLDEN[f"{solver}_mean"], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(s, GOLDEN[f"{solver}_std"], rtol=1e-9, atol=1e-9)
        assert gp.log_marginal_likelihood() == pytest.approx(GOLDEN[f"{solver}_lml"], rel=1e-11)
    res = fit_hyperparameters(elev, sl, kernel=SquaredExponential(5.0, 20.0), mean_prior_std=(100.0, 0.5),
                              hyperprior=Hyperprior((LogNormal(10.0, 5.0),), (LogNormal(17.7, 3.0),),
                                                    LogNormal(1, 3), LogNormal(1, 3)))
    got = [res.kernel.variance, res.kernel.lengthscale, res.elevation_noise_scale, res.slope_noise_scale, res.lml]
    np.testing.assert_allclose(got, GOLDEN["fit"], rtol=1e-6)


def test_terrain_and_bias_drawn_from_the_model_are_covered_by_its_std():
    # self-consistency: draw the terrain from the GP prior and the attitude bias from its OU prior along a
    # switchback path, observe slopes with the bias and white noise; the map with the model has z^2 ~ 1,
    # the diagonal model (the same white variances) is over-confident
    from arcticnav.mapping.gp import covariance

    rng = np.random.default_rng(7)
    k = SquaredExponential(4.0, 25.0)
    s = np.linspace(0.0, 400.0, 3000)
    x = np.where(s < 200.0, s, 400.0 - s)
    y = np.where(s < 200.0, 40.0, 60.0)
    head = np.where(s < 200.0, 0.0, np.pi)
    r, a = rng.uniform(1.5, 10.0, s.size), head + rng.uniform(-0.5, 0.5, s.size)
    pxy = np.column_stack([x + r * np.cos(a), y + r * np.sin(a)])
    tmpl = grid_slopes(pxy, np.zeros_like(pxy), 0.04**2, path_m=s)
    nodes, n = tmpl.xy, len(tmpl)
    xy_e = np.array([[10.0, 45.0], [100.0, 50.0], [190.0, 55.0]])
    qx, qy = np.meshgrid(np.arange(0.0, 201.0, 20.0), np.arange(20.0, 81.0, 20.0))
    q = np.column_stack([qx.ravel(), qy.ravel()])
    pts = [(q, None), (xy_e, None), (nodes, np.tile([1.0, 0.0], (n, 1))), (nodes, np.tile([0.0, 1.0], (n, 1)))]
    c = np.block([[covariance(k, pa, pb, direction_a=ua, direction_b=ub) for pb, ub in pts] for pa, ua in pts])
    lc = np.linalg.cholesky(c + 1e-8 * np.eye(c.shape[0]))
    lb = np.linalg.cholesky(BIAS.covariance(tmpl.path_knots_m))
    z2: dict[str, list[float]] = {"on": [], "off": []}
    with _one_blas_thread():  # 60 small dense fits: threaded BLAS on a loaded 2-core machine is 100x slower
        _draws(rng, lc, lb, q, xy_e, tmpl, k, z2)
    assert 0.7 < np.mean(z2["on"]) < 1.4
    assert np.mean(z2["off"]) > 2.0


def _one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        from contextlib import nullcontext

        return nullcontext()
    return threadpool_limits(1)


def _draws(rng, lc, lb, q, xy_e, tmpl, k, z2):
    nodes, n = tmpl.xy, len(tmpl)
    for _ in range(30):
        fq, fe, gx, gy = np.split(lc @ rng.normal(size=lc.shape[0]), np.cumsum([q.shape[0], 3, n]))
        bx, by = lb @ rng.normal(size=lb.shape[0]), lb @ rng.normal(size=lb.shape[0])
        obs = np.column_stack([gx + tmpl.path_weights @ bx, gy + tmpl.path_weights @ by])
        obs += np.sqrt(tmpl.var) * rng.normal(size=obs.shape)
        sl = SlopeObs(nodes, obs, tmpl.var, path_knots_m=tmpl.path_knots_m, path_weights=tmpl.path_weights)
        el = ElevationObs(xy_e, fe + 0.5 * rng.normal(size=3), 0.25)
        for name, bias in (("on", BIAS), ("off", None)):
            gp = TerrainGP(k, solver="exact", mean="constant", attitude_bias=bias).fit(elevations=el, slopes=sl)
            m, sd = gp.predict(q)
            z2[name].append(float(np.mean(((m - fq) / sd) ** 2)))


# ------------------------------------------------------------------------------------------ review (round 7)


def test_knots_only_where_the_path_has_slopes():
    # two short runs 50 km apart in travelled distance (a long transit without slopes): the knots cover the
    # sampled stretches only, not the 10,000 knots of the gap (the OU prior on the kept knots is the exact
    # marginal, so the model is the same)
    rng = np.random.default_rng(4)
    pxy, noisy, s = _straight_run(rng, n=300)
    s2 = s.copy()
    s2[150:] += 50_000.0
    sl = grid_slopes(pxy, noisy, 0.04**2, path_m=s2)
    assert sl.path_knots_m.size < 60
    assert np.allclose(sl.path_weights.sum(1), 1.0)
    assert np.all(sl.path_weights.sum(0) > 0)  # every knot carries weight
    from arcticnav.mapping.observations import slope_path_design

    knots, w = slope_path_design(np.array([0.0, 2.5, 1e6, 1e6 + 7.5]))
    assert knots.size <= 6 and w.shape == (4, knots.size)
    np.testing.assert_allclose(w @ knots, [0.0, 2.5, 1e6, 1e6 + 7.5])  # hat weights reproduce s
    # the same fit as the full knot grid: dropping knots without weight is exact
    dense_knots = np.arange(0.0, 1e6 + 10.1, 5.0)
    idx = np.searchsorted(dense_knots, knots)
    assert np.allclose(dense_knots[idx], knots)


def test_dropping_unused_knots_leaves_the_fit_unchanged():
    elev, slopes = _small_problem(seed=5)
    k = slopes.path_knots_m.size
    # pad the design with knots that carry no weight (as the old full grid over a gap did)
    knots = np.concatenate([slopes.path_knots_m, slopes.path_knots_m[-1] + 5.0 * np.arange(1, 40)])
    w = np.zeros((len(slopes), knots.size))
    w[:, :k] = slopes.path_weights
    padded = SlopeObs(slopes.xy, slopes.dzdxy, slopes.var, path_knots_m=knots, path_weights=w)
    q = np.array([[20.0, 40.0], [60.0, 42.0]])
    out = []
    for sl in (slopes, padded):
        gp = TerrainGP(SquaredExponential(8.0, 14.0), solver="exact", attitude_bias=BIAS).fit(
            elevations=elev, slopes=sl)
        out.append((*gp.predict(q), gp.log_marginal_likelihood()))
    np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-8)
    np.testing.assert_allclose(out[0][1], out[1][1], atol=1e-8)
    assert out[0][2] == pytest.approx(out[1][2], abs=1e-6)


def _long_run_fit(solver, bias, length_m=1000.0):
    rng = np.random.default_rng(6)
    pxy, noisy, s = _straight_run(rng, length_m=length_m, n=int(2 * length_m))
    slopes = grid_slopes(pxy, noisy, 0.04**2, path_m=s)
    xy_e = np.column_stack([rng.uniform(0.0, length_m, 20), rng.uniform(30.0, 50.0, 20)])
    elev = ElevationObs(xy_e, _f(*xy_e.T), 0.25)
    return TerrainGP(SquaredExponential(8.0, 14.0), solver=solver, attitude_bias=bias).fit(
        elevations=elev, slopes=slopes)


@pytest.mark.parametrize("solver", ["scalable", "exact"])
def test_grid_prediction_memory_does_not_grow_with_cells_times_knots(solver):
    # 200 knots (405 marginalised columns) and 50,000 cells: a dense (cells, columns) basis would be 160 MB
    # per copy; the model's grid prediction must stay within a few tens of MB of the model-off one
    import tracemalloc

    peaks = {}
    for name, bias in (("off", None), ("on", BIAS)):
        gp = _long_run_fit(solver, bias)
        bounds = (0.0, 1000.0, -60.0, 140.0) if solver == "scalable" else (0.0, 1000.0, 0.0, 80.0)
        res = 4.0 if solver == "scalable" else 2.5
        tracemalloc.start()
        grid = gp.predict_grid(bounds, res)
        peaks[name] = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
        assert np.all(np.isfinite(grid.std)) and np.all(grid.std > 0)
        peaks[name + "_cells"] = grid.mean.size
    assert peaks["on"] < peaks["off"] + 30.0, peaks


@pytest.mark.parametrize("solver", ["scalable", "exact"])
def test_grid_and_point_predictions_agree_with_the_bias(solver):
    # the blocked grid path and the chunked point path (both skip the bias's zero query columns) give the
    # same mean and std, inside the basis box and outside it
    elev, slopes = _small_problem(seed=8)
    gp = TerrainGP(SquaredExponential(8.0, 14.0), solver=solver, domain=(-20, 130, 0, 90),
                   attitude_bias=BIAS).fit(elevations=elev, slopes=slopes)
    grid = gp.predict_grid((-200.0, 300.0, -100.0, 200.0), 10.0)
    xx, yy = np.meshgrid(grid.x, grid.y)
    m, s = gp.predict(np.column_stack([xx.ravel(), yy.ravel()]))
    np.testing.assert_allclose(grid.mean.ravel(), m, atol=1e-8)
    np.testing.assert_allclose(grid.std.ravel(), s, rtol=1e-8, atol=1e-10)
    assert np.all(np.isfinite(s)) and s.min() > 0 and s.max() > 10 * s.min()


def test_blocked_projection_equals_the_per_column_loop():
    from arcticnav.mapping.gp import HilbertBasis, _hilbert_project

    rng = np.random.default_rng(9)
    basis = HilbertBasis.for_region((0.0, 60.0, 0.0, 40.0), 10.0)
    nodes = np.array([[x, y] for x in np.arange(0.0, 61.0, 5.0) for y in np.arange(0.0, 41.0, 5.0)])
    u = rng.normal(size=(nodes.shape[0], 2))
    cols = rng.normal(size=(nodes.shape[0], 30))
    var = rng.uniform(0.5, 2.0, nodes.shape[0])
    for uu in (None, u):
        blocked = _hilbert_project(basis, nodes, uu, cols, var)
        loop = np.column_stack([_hilbert_project(basis, nodes, uu, cols[:, k:k + 1], var)[:, 0]
                                for k in range(30)])
        np.testing.assert_allclose(blocked, loop, rtol=1e-10, atol=1e-10 * np.abs(loop).max())
