"""Tiled solver: blend weights form a partition of unity; the tiled map matches one GP, with and without
the along-path attitude-bias model (round 7), whose tiles keep only their own knots."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.mapping import AttitudeBias, ElevationObs, SlopeObs, SquaredExponential, TerrainGP
from arcticnav.mapping.gp import _design, _fit_mean, grid_axes
from arcticnav.mapping.observations import slope_path_design
from arcticnav.mapping.tiled import _blend_weights, _tile_inputs, fit_tile, plan_tiles, tiled_map

BOUNDS = (0.0, 400.0, 0.0, 300.0)
KERNEL = SquaredExponential(9.0, 15.0)
BIAS = AttitudeBias(0.0175, 20.0)  # 1 deg per axis, 20 m along the path: the stack's attitude statistics


def _problem():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, (400, 300), (1500, 2))
    f = lambda p: 3 * np.sin(p[:, 0] / 25) * np.cos(p[:, 1] / 35) + 0.05 * p[:, 0]
    elev = ElevationObs(xy, f(xy) + rng.normal(0, 0.2, 1500), 0.04)
    g = np.arange(2.5, 400, 10.0)
    gx, gy = np.meshgrid(g, np.arange(2.5, 300, 10.0))
    sxy = np.column_stack([gx.ravel(), gy.ravel()])
    h = 1e-4
    dz = np.column_stack([(f(sxy + [h, 0]) - f(sxy - [h, 0])) / (2 * h), (f(sxy + [0, h]) - f(sxy - [0, h])) / (2 * h)])
    slopes = SlopeObs(sxy, dz + rng.normal(0, 0.01, dz.shape), 1e-4)
    return elev, slopes


# -- the attitude-bias problem: a lawnmower path whose slopes carry a drawn OU attitude bias ----------------

PATH_BOUNDS = (0.0, 300.0, 0.0, 200.0)


def _terrain(p: np.ndarray) -> np.ndarray:
    return 3 * np.sin(p[:, 0] / 25) * np.cos(p[:, 1] / 35) + 0.05 * p[:, 0]


def _terrain_gradient(p: np.ndarray) -> np.ndarray:
    h = 1e-4
    return np.column_stack([(_terrain(p + [h, 0]) - _terrain(p - [h, 0])) / (2 * h),
                            (_terrain(p + [0, h]) - _terrain(p - [0, h])) / (2 * h)])


def _ou_draw(s: np.ndarray, bias: AttitudeBias, rng: np.random.Generator) -> np.ndarray:
    """An exact draw of the 2-D OU bias at increasing path distances s: (N, 2) [m/m]."""
    a = np.exp(-np.diff(s) / bias.corr_m)
    b = np.zeros((s.size, 2))
    b[0] = rng.normal(0, bias.sigma, 2)
    for i in range(1, s.size):
        b[i] = a[i - 1] * b[i - 1] + np.sqrt(1 - a[i - 1] ** 2) * rng.normal(0, bias.sigma, 2)
    return b


def _path_problem(seed: int = 0, *, bounds=PATH_BOUNDS, leg_spacing_m: float = 50.0, step_m: float = 3.0,
                  n_elevations: int = 100, tilted: bool = True):
    """Sparse elevations plus slopes every ``step_m`` along east-west legs, with the drawn bias (or none)."""
    rng = np.random.default_rng(seed)
    w = bounds[1] - bounds[0]
    xy = rng.uniform((bounds[0], bounds[2]), (bounds[1], bounds[3]), (n_elevations, 2))
    elev = ElevationObs(xy, _terrain(xy) + rng.normal(0, 0.2, n_elevations), 0.04)
    legs = []
    for i, y in enumerate(np.arange(bounds[2] + leg_spacing_m / 2, bounds[3], leg_spacing_m)):
        x = np.arange(bounds[0] + 10.0, bounds[0] + w - 10.0, step_m)
        legs.append(np.column_stack([x if i % 2 == 0 else x[::-1], np.full_like(x, y)]))
    pxy = np.concatenate(legs)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pxy, axis=0).T))])
    bias = _ou_draw(s, BIAS, rng) if tilted else 0.0
    white = 0.005
    knots, weights = slope_path_design(s)
    slopes = SlopeObs(pxy, _terrain_gradient(pxy) + bias + rng.normal(0, white, pxy.shape), white**2,
                      path_knots_m=knots, path_weights=weights)
    return elev, slopes


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("distributed")
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None) as c:
        yield c


def _single_gp(elev, slopes, bounds, resolution_m, bias):
    # the tiles share one fixed least-squares plane: compare with a single GP whose plane is fixed too
    gp = TerrainGP(KERNEL, solver="scalable", domain=bounds, mean_prior_std=None, attitude_bias=bias)
    return gp.fit(elevations=elev, slopes=slopes).predict_grid(bounds, resolution_m)


# -- tests -------------------------------------------------------------------------------------------------


def test_blend_weights_are_a_partition_of_unity():
    tiles = plan_tiles(BOUNDS, 2.0, tile_m=100.0, overlap_m=20.0, halo_m=30.0)
    assert len(tiles) == 12
    x, y = grid_axes(BOUNDS, 2.0)
    total = np.zeros((y.size, x.size))
    for t in tiles:
        total[t.rows[0]:t.rows[1], t.cols[0]:t.cols[1]] += _blend_weights(t, x[t.cols[0]:t.cols[1]],
                                                                          y[t.rows[0]:t.rows[1]], 20.0)
    interior = total[12:-12, 12:-12]
    np.testing.assert_allclose(interior, 1.0, atol=1e-6)
    assert total.min() > 0.2


def test_tile_without_data_is_the_prior():
    tile = plan_tiles(BOUNDS, 5.0, tile_m=100.0, overlap_m=10.0, halo_m=10.0)[0]
    res = fit_tile(tile, None, None, kernel=KERNEL, resolution_m=5.0)
    assert np.all(res.mean == 0) and np.allclose(res.std, 3.0)


def test_tiled_map_matches_a_single_gp(client):
    elev, slopes = _problem()
    ref = _single_gp(elev, slopes, BOUNDS, 4.0, None)
    grid, info = tiled_map(elev, slopes, BOUNDS, 4.0, kernel=KERNEL, tile_m=150.0, client=client)
    assert info["n_tiles"] == 6
    d = np.asarray(grid.mean) - ref.mean
    assert np.sqrt(np.mean(d**2)) < 0.02
    assert np.abs(d).max() < 0.15
    assert np.abs(np.asarray(grid.std) - ref.std).max() < 0.05


def test_used_knots_are_the_exact_marginal_of_all_knots():
    elev, slopes = _path_problem()
    box = (0.0, 120.0, 0.0, 90.0)  # part of two legs: a short stretch of the path's knots
    m = (slopes.xy[:, 0] <= box[1]) & (slopes.xy[:, 1] <= box[3])
    sub = slopes.subset(m)
    cut = sub.with_used_knots()
    assert cut.path_knots_m.size < 0.4 * sub.path_knots_m.size
    assert set(cut.path_knots_m) == set(sub.path_knots_m[np.any(sub.path_weights > 0, axis=0)])
    np.testing.assert_array_equal(cut.path_weights.sum(axis=1), sub.path_weights.sum(axis=1))  # no weight lost
    e = elev.subset((elev.xy[:, 0] <= box[1]) & (elev.xy[:, 1] <= box[3]))
    fits = [TerrainGP(KERNEL, solver="scalable", domain=box, mean_prior_std=None, attitude_bias=BIAS).fit(
        elevations=e, slopes=s) for s in (sub, cut)]
    q = np.column_stack([np.linspace(5, 115, 40), np.linspace(5, 85, 40)])
    (m0, s0), (m1, s1) = (gp.predict(q) for gp in fits)
    np.testing.assert_allclose(m1, m0, atol=1e-8)
    np.testing.assert_allclose(s1, s0, atol=1e-8)
    assert abs(fits[0].log_marginal_likelihood() - fits[1].log_marginal_likelihood()) < 1e-6
    # one sample right on a knot weighs on one knot only; SlopeObs keeps two (the other a zero column)
    knots, w = slope_path_design([0.0, 10.0, 12.0])
    one = SlopeObs(np.zeros((3, 2)), np.zeros((3, 2)), 1e-4, path_knots_m=knots, path_weights=w).subset([1])
    assert one.with_used_knots().path_knots_m.tolist() == [5.0, 10.0] or \
        one.with_used_knots().path_knots_m.tolist() == [10.0, 15.0]
    bare = SlopeObs(np.zeros((2, 2)), np.zeros((2, 2)), 1e-4)
    assert bare.with_used_knots() is bare


def test_one_tile_with_the_bias_equals_the_single_gp(client):
    elev, slopes = _path_problem()
    ref = _single_gp(elev, slopes, PATH_BOUNDS, 5.0, BIAS)
    grid, info = tiled_map(elev, slopes, PATH_BOUNDS, 5.0, kernel=KERNEL, tile_m=1000.0, attitude_bias=BIAS,
                           client=client)
    assert info["n_tiles"] == 1 and info["tile_knots"] == [slopes.path_knots_m.size]
    # One tile: its blend weight w > 0 everywhere and the map is (w m) / w in float32, plus the plane in
    # float64. The tile is the same GP as the single one (same data, basis box, bias columns), so the only
    # difference is float32 rounding: a few ulps (6e-8 relative) of |mean| < 25 m and of std < 3 m.
    tol_m = 8 * np.finfo(np.float32).eps * np.abs(ref.mean).max()
    np.testing.assert_allclose(grid.mean, ref.mean, rtol=0, atol=tol_m)
    np.testing.assert_allclose(grid.std, ref.std, rtol=0, atol=8 * np.finfo(np.float32).eps * ref.std.max())
    # and the model matters on this problem: without it the one tile is a different map
    plain, _ = tiled_map(elev, slopes, PATH_BOUNDS, 5.0, kernel=KERNEL, tile_m=1000.0, client=client)
    assert np.sqrt(np.mean((np.asarray(plain.mean) - ref.mean) ** 2)) > 0.2


def test_tiles_with_the_bias_match_the_single_gp_in_their_interiors(client):
    elev, slopes = _path_problem()
    ref = _single_gp(elev, slopes, PATH_BOUNDS, 5.0, BIAS)
    maps = {}
    for name, bias in (("bias", BIAS), ("plain", None)):
        grid, info = tiled_map(elev, slopes, PATH_BOUNDS, 5.0, kernel=KERNEL, tile_m=150.0, attitude_bias=bias,
                               client=client)
        maps[name] = grid
        assert info["n_tiles"] == 4
    assert max(info["tile_knots"]) == 0  # the plain map carries no path design to its tiles
    xx, yy = np.meshgrid(ref.x, ref.y)
    overlap = 3 * KERNEL.lengthscale  # the default blend zone on each side of a seam
    interior = (np.abs(xx - 150.0) > overlap) & (np.abs(yy - 150.0) > overlap)
    assert interior.mean() > 0.3
    rms = {k: float(np.sqrt(np.mean((np.asarray(g.mean) - ref.mean)[interior] ** 2))) for k, g in maps.items()}
    # measured 0.0026 m (bias) against 0.39 m (plain, the drawn bias read as terrain)
    assert rms["bias"] < 0.01
    assert rms["bias"] < 0.05 * rms["plain"]
    d_std = np.abs(np.asarray(maps["bias"].std) - ref.std)[interior]
    assert d_std.max() < 0.005


def test_model_off_tiled_map_is_unchanged():
    """Golden numbers of the tiled map before the bias model (same problem, seed and settings)."""
    distributed = pytest.importorskip("distributed")
    elev, slopes = _path_problem()
    bare = SlopeObs(slopes.xy, slopes.dzdxy, slopes.var)
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        grid, _ = tiled_map(elev, slopes, PATH_BOUNDS, 5.0, kernel=KERNEL, tile_m=150.0, client=c)
        no_path, _ = tiled_map(elev, bare, PATH_BOUNDS, 5.0, kernel=KERNEL, tile_m=150.0, client=c)
    # the path design is ignored with the model off: bit for bit the map of the same slopes without one
    np.testing.assert_array_equal(grid.mean, no_path.mean)
    np.testing.assert_array_equal(grid.std, no_path.std)
    mean, std = np.asarray(grid.mean, np.float64), np.asarray(grid.std, np.float64)
    golden = GOLDEN_MODEL_OFF
    assert mean.shape == golden["shape"]
    np.testing.assert_allclose(mean.sum(), golden["mean_sum"], rtol=1e-6)
    np.testing.assert_allclose(std.sum(), golden["std_sum"], rtol=1e-6)
    for (r, c), v in golden["mean_cells"].items():
        assert abs(mean[r, c] - v) < 1e-4
    for (r, c), v in golden["std_cells"].items():
        assert abs(std[r, c] - v) < 1e-5


def test_knots_per_tile_are_bounded_by_its_samples():
    # a long path (4 x 1.1 km) through 48 tiles: no tile may carry all of its ~900 knots
    bounds = (0.0, 1200.0, 0.0, 400.0)
    elev, slopes = _path_problem(bounds=bounds, leg_spacing_m=100.0, step_m=4.0, n_elevations=50)
    k_all = slopes.path_knots_m.size
    plane = _fit_mean(_design(elev, slopes), "plane")
    tiles = plan_tiles(bounds, 5.0, tile_m=100.0, overlap_m=45.0, halo_m=45.0)
    assert len(tiles) == 48
    sizes = []
    for tile in tiles:
        _, s = _tile_inputs(tile, elev, slopes, plane, with_path=True)
        if s is None:
            continue
        k = s.path_knots_m.size
        sizes.append(k)
        assert k <= 2 * len(s) + 1  # each slope sample weighs on <= 2 knots
        assert np.all(np.any(s.path_weights > 0, axis=0))  # no idle knot columns
        assert s.path_weights.shape == (len(s), k)
        # the design is the full one restricted to the tile's rows and their knots, values untouched
        m = (slopes.xy[:, 0] >= tile.data[0]) & (slopes.xy[:, 0] <= tile.data[1]) & \
            (slopes.xy[:, 1] >= tile.data[2]) & (slopes.xy[:, 1] <= tile.data[3])
        cols = np.searchsorted(slopes.path_knots_m, s.path_knots_m)
        np.testing.assert_array_equal(s.path_weights, slopes.path_weights[m][:, cols])
    # a tile's data box is 280 m wide: one pass of it touches ~57 knots, and a box sees <= 3 legs
    assert max(sizes) < 0.25 * k_all
    _, s_off = _tile_inputs(tiles[5], elev, slopes, plane, with_path=False)
    assert s_off.path_weights is None  # the model off sends no design to the workers


def test_bad_input_with_the_model_on_is_rejected(client):
    elev, slopes = _path_problem()
    bare = SlopeObs(slopes.xy, slopes.dzdxy, slopes.var)
    with pytest.raises(ValueError, match="path design"):
        tiled_map(elev, bare, PATH_BOUNDS, 5.0, kernel=KERNEL, tile_m=150.0, attitude_bias=BIAS, client=client)
    with pytest.raises(ValueError, match="AttitudeBias"):
        tiled_map(elev, slopes, PATH_BOUNDS, 5.0, kernel=KERNEL, attitude_bias=(0.0175, 20.0), client=client)
    tile = plan_tiles(PATH_BOUNDS, 5.0, tile_m=150.0, overlap_m=45.0, halo_m=45.0)[0]
    with pytest.raises(ValueError, match="path design"):
        fit_tile(tile, None, bare, kernel=KERNEL, resolution_m=5.0, attitude_bias=BIAS)


#: ``tiled_map`` of ``_path_problem()`` at 5 m, tiles of 150 m, model off, from the code before the bias
#: model (``out/tbias/golden.py`` on the pre-change ``tiled.py``; the current code gave bit-equal grids)
GOLDEN_MODEL_OFF: dict = {
    "shape": (40, 60), "mean_sum": 18011.80005004257, "std_sum": 1405.2197735533118,
    "mean_cells": {(0, 0): 0.93766, (10, 20): 5.575874, (20, 30): 7.287904, (25, 5): 0.817834,
                   (39, 59): 13.443661, (5, 50): 10.993917},
    "std_cells": {(0, 0): 2.2493548, (10, 20): 1.4979737, (20, 30): 0.9962827, (25, 5): 0.1414565,
                  (39, 59): 2.1672647, (5, 50): 0.1321813},
}
