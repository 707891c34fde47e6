"""``build_map``: the CLI's entry point follows its MappingConfig (single GP or tiled)."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.config import MappingConfig
from arcticnav.mapping import ElevationObs, SquaredExponential, TerrainGP
from arcticnav.mapping.build import build_map

BOUNDS = (0.0, 300.0, 0.0, 200.0)


def _elev() -> ElevationObs:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, (300, 200), (600, 2))
    z = 4 * np.sin(xy[:, 0] / 30) + 0.05 * xy[:, 1] + rng.normal(0, 0.2, 600)
    return ElevationObs(xy, z, 0.04)


def test_single_map_equals_terrain_gp_with_the_same_settings():
    elev = _elev()
    cfg = MappingConfig(variance_m2=8.0, lengthscale_m=20.0, resolution_m=5.0)
    grid, info = build_map(elev, None, BOUNDS, config=cfg)
    ref = TerrainGP(SquaredExponential(8.0, 20.0), solver="scalable", domain=BOUNDS).fit(elevations=elev)
    g = ref.predict_grid(BOUNDS, 5.0)
    np.testing.assert_allclose(grid.mean, g.mean, atol=1e-9)
    np.testing.assert_allclose(grid.std, g.std, atol=1e-9)
    assert grid.mean.shape == (40, 60) and info["tiled"] is False


def test_tiled_map_follows_the_config():
    distributed = pytest.importorskip("distributed")
    elev = _elev()
    cfg = MappingConfig(variance_m2=8.0, lengthscale_m=20.0, resolution_m=5.0, tiled=True, tile_m=150.0,
                        mean_prior_std=None)
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        grid, info = build_map(elev, None, BOUNDS, config=cfg, client=c)
    single, _ = build_map(elev, None, BOUNDS, config=cfg.model_copy(update={"tiled": False}))
    assert info["tiled"] is True and info["n_tiles"] == 4
    assert np.sqrt(np.mean((np.asarray(grid.mean) - single.mean) ** 2)) < 0.05


def test_bad_config_is_rejected():
    with pytest.raises(ValueError):
        MappingConfig(lengthscale_m=-1.0)
    with pytest.raises(ValueError, match="mean_prior_std"):
        TerrainGP.from_config(MappingConfig(mean_prior_std=(0.0, 0.5)))


def _path_slopes(tilt: float = 0.02):
    from arcticnav.mapping import SlopeObs
    from arcticnav.mapping.observations import slope_path_design

    s = np.arange(0.0, 280.0, 2.0)  # a straight run along x, slopes every 2 m, all with one attitude tilt
    knots, weights = slope_path_design(s, knot_spacing_m=5.0)
    dz = np.column_stack([0.05 + tilt + np.zeros_like(s), np.zeros_like(s)])
    return SlopeObs(np.column_stack([s + 10.0, np.full_like(s, 100.0)]), dz, 1e-4, path_knots_m=knots,
                    path_weights=weights)


def test_attitude_model_from_the_config_widens_the_map_std_along_the_path():
    elev, slopes = _elev(), _path_slopes()
    cfg = MappingConfig(variance_m2=8.0, lengthscale_m=20.0, resolution_m=10.0)
    plain, _ = build_map(elev.subset(np.arange(20)), slopes, BOUNDS, config=cfg)
    model, _ = build_map(elev.subset(np.arange(20)), slopes, BOUNDS,
                         config=cfg.model_copy(update={"attitude_sigma": 0.0175}))
    row = 10  # y = 100-110 m: the cells along the path
    assert np.all(model.std[row] >= plain.std[row] - 1e-9)
    assert np.median(model.std[row] / plain.std[row]) > 1.2


def test_attitude_model_needs_path_distances_and_a_single_map():
    elev = _elev()
    from arcticnav.mapping import SlopeObs

    bare = SlopeObs(np.array([[10.0, 10.0], [20.0, 10.0]]), np.zeros((2, 2)), 1e-4)
    cfg = MappingConfig(attitude_sigma=0.0175, resolution_m=10.0)
    with pytest.raises(ValueError, match="path_m"):
        build_map(elev, bare, BOUNDS, config=cfg)
    with pytest.raises(ValueError, match="tiled"):
        build_map(elev, _path_slopes(), BOUNDS, config=cfg.model_copy(update={"tiled": True}))
