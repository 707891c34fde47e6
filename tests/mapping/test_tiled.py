"""Tiled solver: blend weights form a partition of unity; the tiled map matches one GP."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.mapping import ElevationObs, SlopeObs, SquaredExponential, TerrainGP
from arcticnav.mapping.gp import grid_axes
from arcticnav.mapping.tiled import _blend_weights, fit_tile, plan_tiles, tiled_map

BOUNDS = (0.0, 400.0, 0.0, 300.0)
KERNEL = SquaredExponential(9.0, 15.0)


def _problem():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, (400, 300), (1500, 2))
    f = lambda p: 3 * np.sin(p[:, 0] / 25) * np.cos(p[:, 1] / 35) + 0.05 * p[:, 0]  # noqa: E731
    elev = ElevationObs(xy, f(xy) + rng.normal(0, 0.2, 1500), 0.04)
    g = np.arange(2.5, 400, 10.0)
    gx, gy = np.meshgrid(g, np.arange(2.5, 300, 10.0))
    sxy = np.column_stack([gx.ravel(), gy.ravel()])
    h = 1e-4
    dz = np.column_stack([(f(sxy + [h, 0]) - f(sxy - [h, 0])) / (2 * h), (f(sxy + [0, h]) - f(sxy - [0, h])) / (2 * h)])
    slopes = SlopeObs(sxy, dz + rng.normal(0, 0.01, dz.shape), 1e-4)
    return elev, slopes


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


def test_tiled_map_matches_a_single_gp():
    distributed = pytest.importorskip("distributed")
    elev, slopes = _problem()
    # the tiles share one fixed least-squares plane: compare with a single GP whose plane is fixed too
    whole = TerrainGP(KERNEL, solver="scalable", domain=BOUNDS, mean_prior_std=None).fit(elevations=elev,
                                                                                       slopes=slopes)
    ref = whole.predict_grid(BOUNDS, 4.0)
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None) as client:
        grid, info = tiled_map(elev, slopes, BOUNDS, 4.0, kernel=KERNEL, tile_m=150.0, client=client)
    assert info["n_tiles"] == 6
    d = np.asarray(grid.mean) - ref.mean
    assert np.sqrt(np.mean(d**2)) < 0.02
    assert np.abs(d).max() < 0.15
    assert np.abs(np.asarray(grid.std) - ref.std).max() < 0.05
