"""terrain.tif: round trip, georeferencing (raster x, y = world x, y; values = world z), bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
from pyproj import CRS, Transformer

from arcticnav.geometry import enu_to_geodetic, local_crs
from arcticnav.io.geotiff import DemNotFoundError, read_dem, read_terrain_tif, write_terrain_tif
from arcticnav.sim.terrain import Terrain, generate
from arcticnav.types import GeodeticOrigin

CROP = Path(__file__).resolve().parents[1] / "data" / "dem_SouthGlacier_crop.tif"


@pytest.fixture(scope="module")
def terrain() -> Terrain:
    """A non-square grid with a non-integer origin and spacing, and ice/water surface classes."""
    rng = np.random.default_rng(0)
    z = 50.0 + np.cumsum(rng.normal(0.0, 0.3, (37, 53)), axis=1)
    surface = rng.integers(0, 3, z.shape).astype(np.uint8)
    origin = GeodeticOrigin(lat_deg=46.7951234567, lon_deg=10.7649876543, alt_m=2881.25)
    return Terrain(z, x0_m=-31.7, y0_m=-20.3, cell_m=1.1, origin=origin, name="hef test", surface=surface)


def test_round_trip_float64_is_exact(terrain: Terrain, tmp_path: Path) -> None:
    path = tmp_path / "terrain.tif"
    write_terrain_tif(terrain, path, dtype="float64")
    back = read_terrain_tif(path)
    np.testing.assert_array_equal(back.elevation_m, terrain.elevation_m)
    np.testing.assert_array_equal(back.surface, terrain.surface)
    assert (back.x0_m, back.y0_m, back.cell_m) == (terrain.x0_m, terrain.y0_m, terrain.cell_m)
    assert back.origin == terrain.origin and back.name == terrain.name
    x, y = np.array([-10.3, 4.2, 20.0]), np.array([-3.3, 7.7, 15.0])
    np.testing.assert_array_equal(back.gradient(x, y), terrain.gradient(x, y))
    assert not list(tmp_path.glob(".*tmp"))  # written atomically, no temp file left


def test_round_trip_float32_rounds_only_the_values(terrain: Terrain, tmp_path: Path) -> None:
    path = tmp_path / "terrain.tif"
    write_terrain_tif(terrain, path)
    back = read_terrain_tif(path)
    np.testing.assert_array_equal(back.elevation_m, terrain.elevation_m.astype(np.float32).astype(np.float64))
    assert back.bounds == terrain.bounds and back.origin == terrain.origin
    with rasterio.open(path) as ds:
        assert ds.dtypes == ("float32", "float32") and ds.count == 2


def test_raster_is_north_up_in_the_local_frame(terrain: Terrain, tmp_path: Path) -> None:
    path = tmp_path / "terrain.tif"
    write_terrain_tif(terrain, path, dtype="float64")
    with rasterio.open(path) as ds:
        assert CRS.from_wkt(ds.crs.to_wkt()).equals(local_crs(terrain.origin))
        raster = ds.read(1)
        xmin, xmax, ymin, ymax = terrain.bounds
        # the first raster row is the northmost terrain row; pixel centres are the terrain nodes
        np.testing.assert_array_equal(raster[0], terrain.elevation_m[-1])
        assert ds.xy(0, 0) == pytest.approx((xmin, ymax), abs=1e-9)
        assert ds.xy(ds.height - 1, ds.width - 1) == pytest.approx((xmax, ymin), abs=1e-9)
        # a GIS places the node at its geodetic position (raster CRS -> WGS84 = world ENU -> geodetic)
        x, y = ds.xy(5, 7)
        lon, lat = Transformer.from_crs(ds.crs.to_wkt(), "EPSG:4326", always_xy=True).transform(x, y)
        geo = enu_to_geodetic(np.array([terrain.xs[7], terrain.ys[-1 - 5], 0.0]), terrain.origin)
        assert (lat, lon) == (pytest.approx(geo[0], abs=1e-9), pytest.approx(geo[1], abs=1e-9))


def test_generated_site_round_trips(tmp_path: Path) -> None:
    site = generate("lake_basin", seed=2, size_m=120.0, cell_m=1.0)
    path = tmp_path / "terrain.tif"
    write_terrain_tif(site.drivable, path)
    back = read_terrain_tif(path)
    assert np.abs(back.elevation_m - site.drivable.elevation_m).max() < 1e-5
    np.testing.assert_array_equal(back.surface, site.drivable.surface)


def test_terrain_without_surface_writes_one_band(tmp_path: Path) -> None:
    plane = Terrain.plane(dzdx=0.1, dzdy=0.0, size_m=10.0, cell_m=1.0)
    write_terrain_tif(plane, tmp_path / "plane.tif")
    back = read_terrain_tif(tmp_path / "plane.tif")
    assert back.surface is None and back.name == "plane"
    np.testing.assert_allclose(back.gradient(0.0, 0.0), [0.1, 0.0], atol=1e-6)


def test_bad_inputs_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(DemNotFoundError, match="missing.tif") as exc:
        read_terrain_tif(tmp_path / "missing.tif")
    assert isinstance(exc.value, FileNotFoundError) and isinstance(exc.value, ValueError)
    junk = tmp_path / "junk.tif"
    junk.write_text("not a tiff")
    with pytest.raises(ValueError, match="junk.tif"):
        read_terrain_tif(junk)
    with pytest.raises(ValueError, match="junk.tif"):
        read_dem(junk)
    with pytest.raises(ValueError, match="not an arcticnav terrain.tif") as exc:
        read_terrain_tif(CROP)  # a plain DEM: load it with load_dem instead
    assert "\n" not in str(exc.value)


def test_unwritable_output_is_one_clear_line(tmp_path: Path) -> None:
    target = tmp_path / "no_such_dir" / "terrain.tif"
    with pytest.raises(ValueError, match="cannot write") as exc:
        write_terrain_tif(Terrain.plane(dzdx=0.0, dzdy=0.0, size_m=10.0, cell_m=1.0), target)
    assert "terrain.tif" in str(exc.value) and "\n" not in str(exc.value)


def test_read_dem_keeps_georeferencing_and_masks_nodata(tmp_path: Path) -> None:
    dem = read_dem(CROP)
    assert dem.values_m.shape == (64, 64) and np.isfinite(dem.values_m).all()
    assert dem.crs.to_epsg() == 32607 and dem.transform.a == 20.0
    with rasterio.open(CROP) as src:
        profile = src.profile | {"dtype": "int16", "nodata": -9999}
        values = np.round(src.read(1)).astype(np.int16)
    values[3, 4], values[5, 6] = -9999, -32768  # file nodata and an SRTM void
    with rasterio.open(tmp_path / "voids.tif", "w", **profile) as dst:
        dst.write(values, 1)
    dem = read_dem(tmp_path / "voids.tif")
    assert np.isnan(dem.values_m[3, 4]) and np.isnan(dem.values_m[5, 6])
    assert np.isfinite(dem.values_m).sum() == 64 * 64 - 2
