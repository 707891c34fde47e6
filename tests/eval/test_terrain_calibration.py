"""The calibration oracle: right on a correctly specified model, and it sees a mis-scaled std."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.eval import terrain_calibration as tc
from arcticnav.mapping import SquaredExponential
from arcticnav.mapping.gp import AttitudeBias

BOUNDS = (0.0, 240.0, 0.0, 36.0)  # a strip: nearly 1-D, the map extrapolates along x


def _geometry(with_slopes: bool) -> tc.ObservationGeometry:
    rng = np.random.default_rng(3)
    x = np.linspace(10.0, 90.0, 9)
    xy = np.column_stack([x, 18.0 + rng.uniform(-6.0, 6.0, x.size)])
    var = np.full(x.size, 0.25)
    if not with_slopes:
        return tc.ObservationGeometry(xy, var)
    sxy = np.column_stack([np.arange(20.0, 80.0, 10.0), np.full(6, 18.0)])
    return tc.ObservationGeometry(xy, var, sxy, np.full((6, 2), 0.03**2))


MODEL = tc.MapModel(SquaredExponential(4.0, 20.0) + SquaredExponential(2.0, 60.0), elevation_noise_scale=1.0,
                    slope_noise_scale=1.0, mean_prior_std=(50.0, 0.02))


@pytest.fixture(scope="module")
def oracle_ls() -> tc.OracleResult:
    return tc.coverage_oracle(_geometry(True), MODEL, BOUNDS, np.random.default_rng(0), n_draws=150,
                              resolution_m=6.0, hull_resolution_m=3.0, n_checked=2)


def test_oracle_is_calibrated_on_its_own_model(oracle_ls):
    # mean z^2 ~ 1 and mean coverage ~ 0.954 when the std is the model's own
    assert 0.8 < float(np.mean(oracle_ls.z2_site)) < 1.25
    assert 0.92 < float(np.mean(oracle_ls.coverage_site)) < 0.985
    assert 0.75 < float(np.nanmean(oracle_ls.z2_hull)) < 1.3
    # the batched posterior means are the public TerrainGP's, and its std does not depend on the data
    assert oracle_ls.prior_check["batch_vs_terrain_gp_max_m"] < 1e-6
    assert oracle_ls.prior_check["std_change_between_draws"] < 1e-9
    assert oracle_ls.prior_check["effective_cells_std_vs_terrain_gp_max_rel"] < 1e-6
    # one map's coverage is a spread random variable even so: the error field is worth a few cells
    assert float(np.percentile(oracle_ls.coverage_site, 95) - np.percentile(oracle_ls.coverage_site, 5)) > 0.05
    assert 1.0 < oracle_ls.n_effective_site < 0.2 * oracle_ls.n_site_cells
    binomial = np.sqrt(0.954 * 0.046 / oracle_ls.n_effective_site)
    assert 0.5 < float(np.std(oracle_ls.coverage_site)) / binomial < 2.0


def test_oracle_sees_a_mis_scaled_std():
    geo = _geometry(False)
    half = tc.coverage_oracle(geo, MODEL, BOUNDS, np.random.default_rng(1), n_draws=100, resolution_m=6.0,
                              hull_resolution_m=3.0, std_scale=0.5)
    assert float(np.mean(half.coverage_site)) < 0.8  # +-2 x half the std = +-1 std: ~0.68
    assert float(np.mean(half.z2_site)) > 2.8  # ~4
    double = tc.coverage_oracle(geo, MODEL, BOUNDS, np.random.default_rng(1), n_draws=100, resolution_m=6.0,
                                hull_resolution_m=3.0, std_scale=2.0)
    assert float(np.mean(double.coverage_site)) > 0.995
    assert float(np.mean(double.z2_site)) < 0.35  # ~0.25


def test_prior_samples_have_the_kernel_variance():
    kernel = SquaredExponential(9.0, 15.0) + SquaredExponential(4.0, 50.0)
    g = np.arange(2.5, 100.0, 5.0)
    xx, yy = np.meshgrid(g, g)
    pts = np.column_stack([xx.ravel(), yy.ravel()])
    su = np.tile([[0.6, 0.8]], (30, 1))
    values, slopes, check = tc.sample_prior(kernel, pts, pts[:30], su, 400, np.random.default_rng(2),
                                            gradient_std=0.05, offset_std_m=0.0)
    assert values.shape == (400, pts.shape[0]) and slopes.shape == (400, 30)
    assert 0.85 < check["field_variance_ratio"] < 1.15
    assert 0.85 < check["slope_variance_ratio"] < 1.15
    assert 0.9 < check["tilt_std_ratio"] < 1.1
    # the value-slope cross-covariance: finite differences of the drawn values follow the drawn slopes
    a, b = np.array([[40.0, 40.0]]), np.array([[40.3, 40.4]])  # 0.5 m along (0.6, 0.8)
    v, s, _ = tc.sample_prior(kernel, np.concatenate([a, b]), np.array([[40.15, 40.2]]), np.array([[0.6, 0.8]]),
                              300, np.random.default_rng(4), gradient_std=0.0, offset_std_m=0.0)
    fd = (v[:, 1] - v[:, 0]) / 0.5
    assert np.corrcoef(fd, s[:, 0])[0, 1] > 0.99


def test_summaries():
    s = tc.summarise([0.85, 0.92, 0.95, 0.97, 1.0])
    assert s["n"] == 5 and s["q50"] == pytest.approx(0.95)
    assert s["p_in_band"] == pytest.approx(0.6) and s["p_below"] == pytest.approx(0.2)
    assert s["p_above"] == pytest.approx(0.2)
    rng = np.random.default_rng(0)
    assert tc.band_probability_of_group_mean([0.95] * 10, 8, rng) == 1.0
    assert tc.band_probability_of_group_mean([0.85, 1.0], 1, rng) == 0.0
    assert tc.band_probability_of_group_mean([0.85, 1.0], 64, rng) > 0.9  # the mean is 0.925


def test_bad_input_raises():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    with pytest.raises(ValueError):
        tc.ObservationGeometry(xy[:2], np.ones(2))  # no hull
    with pytest.raises(ValueError):
        tc.ObservationGeometry(xy, np.ones(2))  # mismatched
    with pytest.raises(ValueError):
        tc.ObservationGeometry(xy, np.array([1.0, 0.0, 1.0]))  # zero variance
    with pytest.raises(ValueError):
        tc.ObservationGeometry(xy, np.ones(3), slope_xy=xy)  # slopes without variances
    with pytest.raises(ValueError):
        tc.ObservationGeometry(np.where(np.eye(3, 2) > 0, np.nan, xy), np.ones(3))
    geo = tc.ObservationGeometry(xy, np.ones(3))
    with pytest.raises(ValueError):
        tc.coverage_oracle(geo, MODEL, BOUNDS, np.random.default_rng(0), n_draws=0)
    with pytest.raises(ValueError):
        tc.coverage_oracle(geo, MODEL, BOUNDS, np.random.default_rng(0), n_draws=2, std_scale=0.0)
    with pytest.raises(ValueError):
        tc.coverage_oracle(geo, MODEL, (10.0, 0.0, 0.0, 10.0), np.random.default_rng(0), n_draws=2)
    with pytest.raises(ValueError):
        tc.MapModel(SquaredExponential(1.0, 10.0), elevation_noise_scale=-1.0)
    with pytest.raises(ValueError):
        tc.MapModel(SquaredExponential(1.0, 10.0), mean_prior_std=(100.0, 0.0))
    with pytest.raises(ValueError):
        tc.summarise([np.nan])
    with pytest.raises(ValueError):
        tc.band_probability_of_group_mean([0.9], 0, np.random.default_rng(0))
    with pytest.raises(ValueError):
        tc.kernel_from_terms([])


def test_a_shared_slope_error_that_the_map_thinks_white_makes_it_tight():
    geo = _geometry(True)
    k = geo.n_slope_nodes
    bias = np.zeros((60, 2 * k))
    bias[:, :k] = 0.08  # every node's dz/dx off by 0.08 (the stated std is 0.03): a tilt read as terrain
    res = tc.coverage_oracle(geo, MODEL, BOUNDS, np.random.default_rng(5), n_draws=60, resolution_m=6.0,
                             hull_resolution_m=3.0, slope_noise=bias)
    assert float(np.nanmean(res.z2_hull)) > 1.8  # where the slopes are, the map is far too sure (~2.6)
    assert float(np.nanmean(res.coverage_hull)) < 0.85
    assert float(np.mean(res.coverage_site)) < 0.935  # and the whole strip is below 0.954
    with pytest.raises(ValueError):
        tc.coverage_oracle(geo, MODEL, BOUNDS, np.random.default_rng(5), n_draws=60, slope_noise=bias[:, :k])


def test_attitude_noise_is_shared_along_the_path():
    from arcticnav.eval.terrain import SlopeSynthesis, SyntheticObservations

    rng = np.random.default_rng(0)
    s = np.sort(rng.uniform(0.0, 100.0, 2000))
    obs = SyntheticObservations(
        landmark_mean_m=np.zeros((3, 3)), landmark_cov_m2=np.tile(np.eye(3), (3, 1, 1)),
        landmark_init_range_m=np.ones(3), landmark_path_frac=np.zeros(3),
        slope_xy_m=np.column_stack([s, rng.uniform(-1.0, 1.0, s.size)]), slope_dzdxy=np.zeros((s.size, 2)),
        slope_var=np.full((s.size, 2), 0.04**2), slope_path_frac=s / 100.0, slope_error_correlation=0.0)
    # a tilt of 1 deg that does not decorrelate over the 100 m path, no white part: every node has the same error
    steady = SlopeSynthesis(sigma_deg=0.0, attitude_sigma_deg=1.0, attitude_corr_m=1e9)
    err = tc.attitude_slope_noise(obs, 1.0, steady, 100.0, 50, np.random.default_rng(1))
    k = err.shape[1] // 2
    assert k >= 15
    assert np.allclose(err[:, :k], err[:, :1], atol=1e-4)  # shared along the path
    assert 0.6 * np.tan(np.radians(1.0)) < float(np.std(err[:, 0])) < 1.4 * np.tan(np.radians(1.0))
    white = SlopeSynthesis(sigma_deg=2.3, attitude_sigma_deg=0.0)
    err_w = tc.attitude_slope_noise(obs, 1.0, white, 100.0, 50, np.random.default_rng(1))
    c = np.corrcoef(err_w[:, 0], err_w[:, 1])[0, 1]
    assert abs(c) < 0.4  # independent between neighbouring nodes
    with pytest.raises(ValueError):
        tc.attitude_slope_noise(obs, 1.0, white, 0.0, 5, np.random.default_rng(1))


# --- round 7: the attitude-bias model (slopes carry u . b(s), b an OU process along the path) ------------------

BIAS = AttitudeBias(0.0175, 20.0)


def _path_geometry() -> tc.ObservationGeometry:
    """Landmarks of ``_geometry`` and 5 m slope nodes along y = 18 m, each the mean of 3 samples 2 m apart in
    path distance (s = x - 10 m), with their hat weights on 5 m knots (as ``grid_slopes(..., path_m=)``)."""
    base = _geometry(False)
    sx = np.arange(20.0, 80.0, 5.0)
    knots = np.arange(0.0, 85.0, 5.0)
    w = np.zeros((sx.size, knots.size))
    for i, s in enumerate(sx - 10.0):
        for t in (s - 2.0, s, s + 2.0):
            j = int(t // 5.0)
            f = t / 5.0 - j
            w[i, j] += (1.0 - f) / 3.0
            w[i, j + 1] += f / 3.0
    return tc.ObservationGeometry(base.elevation_xy, base.elevation_var, np.column_stack([sx, np.full(sx.size, 18.0)]),
                                  np.full((sx.size, 2), 0.01**2), knots, w)


MODEL_ATT = tc.MapModel(MODEL.kernel, mean_prior_std=MODEL.mean_prior_std, attitude_bias=BIAS)


def test_attitude_bias_draws_have_the_model_covariance():
    geo = _path_geometry()
    _, u = geo.slope_rows()
    w = geo.path_weight_rows()
    rows, check = tc.sample_attitude_bias(BIAS, geo.path_knots_m, w, u, 6000, np.random.default_rng(4))
    want = (u @ u.T) * (w @ BIAS.covariance(geo.path_knots_m) @ w.T)  # G (I_2 (x) Sigma_c) G^T
    got = rows.T @ rows / rows.shape[0]
    assert 0.95 < check["bias_knot_std_ratio"] < 1.05
    assert np.max(np.abs(got - want)) < 0.08 * BIAS.sigma**2
    k = geo.n_slope_nodes
    assert np.max(np.abs(got[:k, k:])) < 0.08 * BIAS.sigma**2  # no correlation across axes
    assert np.corrcoef(rows[:, 0], rows[:, 1])[0, 1] > 0.7  # neighbouring nodes (5 m) share the bias


def test_oracle_with_the_attitude_bias_is_calibrated_and_is_terrain_gp():
    geo = _path_geometry()
    res = tc.coverage_oracle(geo, MODEL_ATT, BOUNDS, np.random.default_rng(0), n_draws=150, resolution_m=6.0,
                             hull_resolution_m=3.0, n_checked=2)
    # the batched posterior (G Sigma_c G^T in the slope block) is TerrainGP(solver="exact", attitude_bias=...)
    assert res.prior_check["batch_vs_terrain_gp_max_m"] < 1e-6
    assert res.prior_check["effective_cells_std_vs_terrain_gp_max_rel"] < 1e-6
    assert 0.85 < res.prior_check["bias_knot_std_ratio"] < 1.15
    assert 0.8 < float(np.mean(res.z2_site)) < 1.25
    assert 0.75 < float(np.nanmean(res.z2_hull)) < 1.3
    assert 0.92 < float(np.mean(res.coverage_site)) < 0.985
    # the same biased slopes read by the white-noise map: tight within the hull (the bias is read as terrain)
    _, u = geo.slope_rows()
    rows, _ = tc.sample_attitude_bias(BIAS, geo.path_knots_m, geo.path_weight_rows(), u, 150, np.random.default_rng(5))
    var = np.concatenate([geo.slope_var[:, 0], geo.slope_var[:, 1]])
    noise = rows + np.random.default_rng(6).standard_normal(rows.shape) * np.sqrt(var)
    white = tc.MapModel(MODEL.kernel, mean_prior_std=MODEL.mean_prior_std)
    mis = tc.coverage_oracle(geo, white, BOUNDS, np.random.default_rng(0), n_draws=150, resolution_m=6.0,
                             hull_resolution_m=3.0, n_checked=1, slope_noise=noise)
    assert float(np.nanmean(mis.z2_hull)) > 1.6
    # and the bias model with the same slopes is not (its std is wider than the white map's in the hull)
    assert res.std_hull_median_m > 1.05 * mis.std_hull_median_m


def test_attitude_bias_bad_input_raises():
    geo = _path_geometry()
    with pytest.raises(ValueError, match="path design"):
        tc.coverage_oracle(_geometry(True), MODEL_ATT, BOUNDS, np.random.default_rng(0), n_draws=2)
    with pytest.raises(ValueError, match="path_weights must have shape"):
        tc.ObservationGeometry(geo.elevation_xy, geo.elevation_var, geo.slope_xy, geo.slope_var, geo.path_knots_m,
                               geo.path_weights[:, :-1])
    with pytest.raises(ValueError, match="both path_knots_m"):
        tc.ObservationGeometry(geo.elevation_xy, geo.elevation_var, geo.slope_xy, geo.slope_var, geo.path_knots_m)
    with pytest.raises(ValueError, match="strictly increasing"):
        tc.ObservationGeometry(geo.elevation_xy, geo.elevation_var, geo.slope_xy, geo.slope_var,
                               geo.path_knots_m[::-1], geo.path_weights)
    with pytest.raises(ValueError, match="attitude_bias must be"):
        tc.MapModel(MODEL.kernel, attitude_bias=(0.0175, 20.0))  # type: ignore[arg-type]
    # landmarks only: the bias model has nothing to act on
    res = tc.coverage_oracle(geo.without_slopes(), MODEL_ATT, BOUNDS, np.random.default_rng(0), n_draws=3,
                             resolution_m=12.0, hull_resolution_m=6.0)
    assert "bias_knot_std_ratio" not in res.prior_check
