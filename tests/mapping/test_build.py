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


def test_attitude_model_needs_path_distances():
    elev = _elev()
    from arcticnav.mapping import SlopeObs

    bare = SlopeObs(np.array([[10.0, 10.0], [20.0, 10.0]]), np.zeros((2, 2)), 1e-4)
    cfg = MappingConfig(attitude_sigma=0.0175, resolution_m=10.0)
    for tiled in (False, True):
        with pytest.raises(ValueError, match="path_m"):
            build_map(elev, bare, BOUNDS, config=cfg.model_copy(update={"tiled": tiled}))
        with pytest.raises(ValueError, match="path_m"):
            build_map(elev, None, BOUNDS, config=cfg.model_copy(update={"tiled": tiled}))


def test_tiled_map_with_the_attitude_model_follows_the_single_map():
    distributed = pytest.importorskip("distributed")
    elev, slopes = _elev().subset(np.arange(20)), _path_slopes()
    cfg = MappingConfig(variance_m2=8.0, lengthscale_m=20.0, resolution_m=10.0, mean_prior_std=None,
                        attitude_sigma=0.0175, tile_m=1000.0)
    single, _ = build_map(elev, slopes, BOUNDS, config=cfg)
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        one, info = build_map(elev, slopes, BOUNDS, config=cfg.model_copy(update={"tiled": True}), client=c)
        plain, _ = build_map(elev, slopes, BOUNDS, client=c,
                             config=cfg.model_copy(update={"tiled": True, "attitude_sigma": None}))
    # one tile covering the map is the single GP up to float32 rounding of its grids
    assert info["tiled"] is True and info["n_tiles"] == 1 and info["tile_knots"] == [slopes.path_knots_m.size]
    np.testing.assert_allclose(one.mean, single.mean, rtol=0, atol=1e-5)
    np.testing.assert_allclose(one.std, single.std, rtol=0, atol=1e-5)
    row = 10  # y = 100-110 m: the cells along the path, where the marginalised tilt widens the std
    assert np.median(np.asarray(one.std)[row] / np.asarray(plain.std)[row]) > 1.2


def test_tiled_hyperparameter_fit_scores_the_attitude_model(monkeypatch):
    distributed = pytest.importorskip("distributed")
    from arcticnav.mapping import AttitudeBias, hyperparameters

    calls: list[dict] = []
    real = hyperparameters.fit_hyperparameters

    def spy(elevations, slopes, **kw):
        fit = real(elevations, slopes, **kw)
        calls.append({"slopes": slopes, "fit": fit, **kw})
        return fit

    monkeypatch.setattr(hyperparameters, "fit_hyperparameters", spy)
    elev, slopes = _elev().subset(np.arange(200)), _path_slopes()
    cfg = MappingConfig(variance_m2=8.0, lengthscale_m=20.0, resolution_m=10.0, mean_prior_std=None,
                        attitude_sigma=0.0175, attitude_corr_m=25.0, tiled=True, tile_m=60.0, optimize=True,
                        tile_overlap_m=10.0, tile_halo_m=10.0)
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        _, info = build_map(elev, slopes, BOUNDS, config=cfg, client=c)
    assert len(calls) == 1
    call = calls[0]
    assert call["attitude_bias"] == AttitudeBias(0.0175, 25.0)
    # the fit box (120 m) holds part of the path: only the knots its slopes weigh on are kept
    s = call["slopes"]
    assert 0 < s.path_knots_m.size < slopes.path_knots_m.size
    assert np.all(np.any(s.path_weights > 0, axis=0))
    assert info["kernel"][0]["lengthscale_m"] == call["fit"].kernel.parts[0].lengthscale
    assert info["slope_noise_scale"] == call["fit"].slope_noise_scale
