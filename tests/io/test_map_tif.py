"""Terrain-map GeoTIFF (issue 4, item 6): mean and std bands round-trip with their CRS and transform."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from pyproj import CRS, Transformer

from arcticnav.geometry import local_crs
from arcticnav.io.geotiff import read_map_tif, write_map_tif
from arcticnav.mapping import ElevationObs, SquaredExponential, TerrainGP
from arcticnav.types import MENDENHALL


def test_gp_map_round_trips_with_crs_and_transform(tmp_path):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-50, 50, size=(200, 2))
    z = 0.05 * xy[:, 0] - 0.02 * xy[:, 1] + np.sin(xy[:, 0] / 15.0)
    gp = TerrainGP(kernel=SquaredExponential(1.0, 15.0), solver="exact").fit(
        elevations=ElevationObs(xy, z, np.full(200, 0.01))
    )
    bounds = (-40.0, 40.0, -30.0, 30.0)
    grid = gp.predict_grid(bounds, 2.0)
    path = tmp_path / "map.tif"
    write_map_tif(path, grid.mean, grid.std, bounds=bounds, resolution_m=2.0, origin=MENDENHALL)
    back = read_map_tif(path)
    assert back.bounds == pytest.approx(bounds)
    assert back.resolution_m == pytest.approx(2.0)
    assert CRS.from_wkt(back.crs_wkt).equals(local_crs(MENDENHALL))
    assert np.allclose(back.mean_m, grid.mean, atol=1e-4)
    assert np.allclose(back.std_m, grid.std, atol=1e-6)
    # A cell read through rasterio's own georeferencing lands where the GP predicted it.
    with rasterio.open(path) as ds:
        row, col = ds.index(10.0, -10.0)
        value = ds.read(1)[row, col]
    centre = np.array([[-40.0 + 2.0 * (col + 0.5), 30.0 - 2.0 * (row + 0.5)]])
    predicted = gp.predict(centre, return_std=False)
    predicted = predicted[0] if isinstance(predicted, tuple) else predicted
    assert value == pytest.approx(float(np.ravel(predicted)[0]), abs=1e-4)
    # The file's CRS is the traverse's: the geodetic origin maps to (0, 0) through it.
    to_map = Transformer.from_crs("EPSG:4326", CRS.from_wkt(back.crs_wkt), always_xy=True)
    assert np.allclose(to_map.transform(MENDENHALL.lon_deg, MENDENHALL.lat_deg), (0.0, 0.0), atol=1e-6)


def test_map_shape_mismatch_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="map grids must be"):
        write_map_tif(tmp_path / "m.tif", np.zeros((3, 3)), None, bounds=(0, 10, 0, 10), resolution_m=1.0,
                      origin=MENDENHALL)
