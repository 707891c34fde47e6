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
