"""Terrain: spline interpolant and its analytic gradient, procedural presets, background, DEM loader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from pyproj import Transformer
from scipy import ndimage
from scipy.interpolate import RectBivariateSpline

from arcticnav.geometry import enu_to_geodetic, geodetic_to_enu
from arcticnav.sim.terrain import (
    PRESETS,
    SURFACE_ICE,
    SURFACE_WATER,
    Site,
    Terrain,
    generate,
    load_dem,
)

DATA = Path(__file__).resolve().parents[1] / "data"
CROP = DATA / "dem_SouthGlacier_crop.tif"  # 64x64 px of OGGM's South Glacier DEM, 20 m, EPSG:32607
REAL = Path("/work/shared/data/real/dem/oggm")
REAL_DEMS = [
    REAL / "benchmarks/south_glacier/dem_SouthGlacier.tif",
    REAL / "test-files/hef_srtm.tif",
    REAL / "test-workflow/srtm_oetztal.tif",
]


@pytest.fixture(scope="module")
def sites() -> dict[str, Site]:
    return {p: generate(p, seed=0) for p in PRESETS}


def _random_points(terrain: Terrain, n: int, margin_m: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    xmin, xmax, ymin, ymax = terrain.bounds
    rng = np.random.default_rng(seed)
    return rng.uniform(xmin + margin_m, xmax - margin_m, n), rng.uniform(ymin + margin_m, ymax - margin_m, n)


def _node_grid(terrain: Terrain) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(terrain.xs, terrain.ys)


def _bilinear(terrain: Terrain, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """What a renderer draws between the nodes (piecewise bilinear)."""
    u, v = (x - terrain.x0_m) / terrain.cell_m, (y - terrain.y0_m) / terrain.cell_m
    return ndimage.map_coordinates(terrain.elevation_m, [v, u], order=1)


# ------------------------------------------------------------------------------------ the interpolant


def test_plane_has_its_exact_gradient_everywhere() -> None:
    t = Terrain.plane(dzdx=0.12, dzdy=-0.31, size_m=60.0, cell_m=1.2, z0_m=3.0)
    x, y = _random_points(t, 500, margin_m=0.0)
    x[:4], y[:4] = [t.bounds[0], t.bounds[1], 0.0, 0.0], [0.0, 0.0, t.bounds[2], t.bounds[3]]  # edges too
    np.testing.assert_allclose(t.elevation(x, y), 3.0 + 0.12 * x - 0.31 * y, atol=1e-9)
    np.testing.assert_allclose(t.gradient(x, y), np.broadcast_to([0.12, -0.31], (500, 2)), atol=1e-10)
    np.testing.assert_allclose(t.slope_deg(x, y), np.degrees(np.arctan(np.hypot(0.12, 0.31))), atol=1e-8)
    n = np.array([-0.12, 0.31, 1.0]) / np.linalg.norm([-0.12, 0.31, 1.0])
    np.testing.assert_allclose(t.normal(x, y), np.broadcast_to(n, (500, 3)), atol=1e-10)
    assert t.shape == (51, 51) and t.bounds == (-30.0, 30.0, -30.0, 30.0)


@pytest.mark.parametrize("preset", PRESETS)
def test_gradient_equals_central_differences(sites: dict[str, Site], preset: str) -> None:
    for terrain in (sites[preset].drivable, sites[preset].background):
        x, y = _random_points(terrain, 3000, margin_m=2 * terrain.cell_m, seed=1)
        h = 1e-4 * terrain.cell_m
        fd = np.stack(
            [
                (terrain.elevation(x + h, y) - terrain.elevation(x - h, y)) / (2 * h),
                (terrain.elevation(x, y + h) - terrain.elevation(x, y - h)) / (2 * h),
            ],
            axis=-1,
        )
        z, g = terrain.elevation_and_gradient(x, y)
        np.testing.assert_allclose(g, fd, atol=2e-6, rtol=1e-6)
        np.testing.assert_allclose(z, terrain.elevation(x, y), atol=1e-9)


def test_spline_interpolates_nodes_and_matches_scipy_bicubic_spline() -> None:
    rng = np.random.default_rng(3)
    z = ndimage.gaussian_filter(rng.normal(0.0, 5.0, (60, 80)), 2.0)
    t = Terrain(z, x0_m=-40.0, y0_m=10.0, cell_m=0.5)
    xg, yg = _node_grid(t)
    np.testing.assert_allclose(t.elevation(xg, yg), z, atol=1e-10)
    reference = RectBivariateSpline(t.ys, t.xs, z, kx=3, ky=3, s=0)
    x, y = _random_points(t, 2000, margin_m=12 * t.cell_m, seed=4)  # away from the (different) end conditions
    np.testing.assert_allclose(t.elevation(x, y), reference.ev(y, x), atol=1e-8)
    g = t.gradient(x, y)
    np.testing.assert_allclose(g[:, 0], reference.ev(y, x, dy=1), atol=1e-7)
    np.testing.assert_allclose(g[:, 1], reference.ev(y, x, dx=1), atol=1e-7)


def test_queries_keep_their_shape_and_clamp_outside() -> None:
    t = Terrain.plane(dzdx=0.1, dzdy=0.2, size_m=20.0, cell_m=1.0)
    assert t.elevation(np.zeros((3, 4)), 1.0).shape == (3, 4)
    assert t.gradient(np.zeros((3, 4)), 1.0).shape == (3, 4, 2)
    assert t.normal(0.0, 0.0).shape == (3,)
    assert float(t.elevation(np.array(2.0), np.array(1.0))) == pytest.approx(0.4)
    # outside: the edge value, no slope across the edge
    assert t.elevation(25.0, 3.0) == pytest.approx(t.elevation(10.0, 3.0))
    np.testing.assert_allclose(t.gradient(25.0, 3.0), [0.0, 0.2], atol=1e-12)
    assert np.isnan(t.elevation(np.nan, 0.0)) and np.all(np.isnan(t.gradient(0.0, np.nan)))
    assert t.contains([0.0, 10.0, 10.1], [0.0, 0.0, 0.0]).tolist() == [True, True, False]
    assert t.contains(9.5, 0.0, margin_m=1.0) == np.False_


def test_terrain_copies_and_freezes_its_grid() -> None:
    z = np.zeros((5, 6))
    t = Terrain(z, 0.0, 0.0, 1.0)
    z[0, 0] = 99.0
    assert t.elevation_m[0, 0] == 0.0
    with pytest.raises(ValueError):
        t.elevation_m[0, 0] = 1.0
    with pytest.raises(ValueError, match="NaN"):
        Terrain(np.full((5, 5), np.nan), 0.0, 0.0, 1.0)


# ------------------------------------------------------------------------------------------- presets


def test_presets_are_deterministic_per_seed_and_differ_between_seeds() -> None:
    for preset in PRESETS:
        a, b, c = (generate(preset, seed=s, size_m=240.0, cell_m=2.0) for s in (5, 5, 6))
        np.testing.assert_array_equal(a.drivable.elevation_m, b.drivable.elevation_m)
        np.testing.assert_array_equal(a.background.elevation_m, b.background.elevation_m)
        np.testing.assert_array_equal(a.drivable.surface, b.drivable.surface)
        assert np.abs(a.drivable.elevation_m - c.drivable.elevation_m).max() > 0.5
        assert np.abs(a.background.elevation_m - c.background.elevation_m).max() > 50.0
        assert a.drivable.shape == (121, 121) and a.drivable.bounds == (-120.0, 120.0, -120.0, 120.0)
        assert a.drivable.elevation(0.0, 0.0) == pytest.approx(0.0, abs=1e-9)


def test_unknown_preset_is_one_clear_line() -> None:
    with pytest.raises(ValueError, match="glacier_x") as exc:
        generate("glacier_x", seed=0)
    assert "\n" not in str(exc.value) and "hummocky" in str(exc.value)


@pytest.mark.parametrize("preset", PRESETS)
def test_preset_is_smooth_and_drivable_in_the_centre(sites: dict[str, Site], preset: str) -> None:
    d = sites[preset].drivable
    assert d.shape == (601, 601) and d.cell_m == 1.0 and d.bounds == (-300.0, 300.0, -300.0, 300.0)
    # no ringing: at cell centres the spline stays within the 4 surrounding nodes (but for a few cells
    # inside crevasses, 1-2 m deep over 2-3 nodes, where it overshoots by up to ~0.2 m)
    z = d.elevation_m
    xc, yc = np.meshgrid(d.xs[:-1] + 0.5, d.ys[:-1] + 0.5)
    zc = d.elevation(xc, yc)
    corners = np.stack([z[:-1, :-1], z[1:, :-1], z[:-1, 1:], z[1:, 1:]])
    overshoot = np.maximum(zc - corners.max(axis=0), corners.min(axis=0) - zc)
    assert overshoot.max() < 0.3 and np.percentile(overshoot, 99.9) < 0.01
    assert np.sum(overshoot > 0.05) < 200
    xg, yg = _node_grid(d)
    slope = d.slope_deg(xg, yg)
    central = (np.abs(xg) <= 100) & (np.abs(yg) <= 100)
    assert np.mean(slope[central] < 15.0) > 0.98
    assert slope[np.hypot(xg, yg) < 10.0].max() < 15.0  # the rover's start


def test_presets_have_their_field_site_character(sites: dict[str, Site]) -> None:
    def slopes(preset: str) -> tuple[np.ndarray, Terrain]:
        d = sites[preset].drivable
        return d.slope_deg(*_node_grid(d)), d

    s, _ = slopes("plateau")
    assert np.percentile(s, 99) < 5.0
    s, _ = slopes("undulating")
    assert 8.0 < np.percentile(s, 99) < 16.0 and s.max() < 22.0
    s, d = slopes("cirque")
    r = np.hypot(*_node_grid(d))
    assert np.percentile(s[r < 100], 95) < 8.0 and 18.0 < np.percentile(s, 99) < 28.0
    assert d.elevation_m.max() - d.elevation_m.min() > 50.0

    s, d = slopes("hummocky")
    surface = d.surface
    assert 0.1 < np.mean(surface == SURFACE_ICE) < 0.5 and np.sum(surface == SURFACE_WATER) > 50
    relief = d.elevation_m - ndimage.gaussian_filter(d.elevation_m, 40.0)
    assert 0.3 < np.std(relief) < 1.0  # 1-2 m hummocks
    assert np.sum(s > 35.0) > 50  # crevasse walls: trenches 1-2 m deep, ~3 m wide
    trench = d.elevation_m - ndimage.maximum_filter(d.elevation_m, size=9)
    assert trench.min() < -1.0
    water = ndimage.binary_erosion(surface == SURFACE_WATER, iterations=2)
    assert water.sum() > 10 and np.percentile(s[water], 90) < 2.0  # ponds are flat

    s, d = slopes("lake_basin")
    water = d.surface == SURFACE_WATER
    assert 1000.0 < water.sum() * d.cell_m**2 < 20000.0  # tens of metres across
    assert np.percentile(s[water], 95) < 1.0
    shore = ndimage.binary_dilation(water, iterations=30) & ~ndimage.binary_dilation(water, iterations=10)
    assert d.elevation_m[shore].mean() - d.elevation_m[water].mean() > 1.5  # a basin, 10-30 m from the water


@pytest.mark.parametrize("preset", PRESETS)
def test_background_hidden_under_drivable_and_continues_its_edge(sites: dict[str, Site], preset: str) -> None:
    d, b = sites[preset].drivable, sites[preset].background
    xg, yg = _node_grid(d)
    xc, yc = xg[:-1, :-1] + 0.5, yg[:-1, :-1] + 0.5
    for x, y in ((xg, yg), (xc, yc)):
        assert np.max(b.elevation(x, y) - d.elevation(x, y)) < -2.0  # the spline
        assert np.max(_bilinear(b, x, y) - d.elevation(x, y)) < -2.0  # the renderer's triangles
    # just outside: the drivable edge (extrapolated from its last 60 m) continued a little lower, no cliff
    t = np.linspace(-280.0, 280.0, 57)
    xmin, xmax, ymin, ymax = d.bounds
    distances = (20.0, 50.0, 100.0)
    errors: dict[float, list[np.ndarray]] = {dist: [] for dist in distances}
    for ex, ey, nx, ny in (
        (np.full_like(t, xmax), t, 1, 0), (np.full_like(t, xmin), t, -1, 0),
        (t, np.full_like(t, ymax), 0, 1), (t, np.full_like(t, ymin), 0, -1),
    ):
        back = np.linspace(0.0, 60.0, 7)
        profile = np.array([d.elevation(ex - nx * k, ey - ny * k) for k in back])
        slope_out = -np.polyfit(back, profile, 1)[0]
        for dist in distances:
            errors[dist].append(b.elevation(ex + nx * dist, ey + ny * dist) - (profile[0] + slope_out * dist))
    # 20 m, 50 m: hidden a few metres low; 100 m: back near the continued edge (cirque walls steepen)
    for dist, low, high, spread in ((20.0, -5.5, -1.5, 7.0), (50.0, -5.5, 1.0, 8.0), (100.0, -3.5, 5.0, 10.0)):
        e = np.concatenate(errors[dist])
        assert low < np.median(e) < high and np.percentile(np.abs(e), 75) < spread, (dist, np.median(e))
    # mountains around: peaks several hundred m to ~2 km above the glacier, 1.5-6 km away
    r = np.hypot(*_node_grid(b))
    assert 300.0 < b.elevation_m[(r > 1500.0) & (r < 6000.0)].max() < 2500.0


# ---------------------------------------------------------------------------------------------- DEMs


def _crop_source() -> tuple[np.ndarray, Affine, str]:
    with rasterio.open(CROP) as ds:
        return ds.read(1), ds.transform, ds.crs.to_wkt()


def test_dem_loader_reproduces_source_elevations_on_a_real_dem() -> None:
    site = load_dem(CROP, size_m=600.0, cell_m=1.0, background_size_m=3000.0)
    src, transform, crs = _crop_source()
    d = site.drivable
    o = d.origin
    # origin: the crop's centre, its altitude the DEM value there rounded to 1 m
    to_ll = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    lon, lat = to_ll.transform(*(transform @ (32.0, 32.0)))
    assert (o.lat_deg, o.lon_deg) == pytest.approx((lat, lon), abs=1e-9)
    assert abs(o.alt_m - src[31:33, 31:33].mean()) <= 1.0 and abs(d.elevation(0.0, 0.0)) <= 0.5
    # at every source pixel centre inside: the source value (resampling error only)
    r, c = np.mgrid[0:64, 0:64]
    lon, lat = to_ll.transform(*(transform @ (c + 0.5, r + 0.5)))
    w = geodetic_to_enu(lat, lon, np.zeros_like(lat), o)
    inside = d.contains(w[..., 0], w[..., 1], margin_m=10.0)
    assert inside.sum() > 700
    error = d.elevation(w[..., 0], w[..., 1]) + o.alt_m - src
    assert np.abs(error[inside]).max() < 0.05
    # between pixel centres: an independent bicubic spline of the source, within interpolation error
    x, y = _random_points(d, 3000, margin_m=10.0, seed=2)
    geo = enu_to_geodetic(np.stack([x, y, np.zeros_like(x)], axis=-1), o)
    ux, uy = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(geo[:, 1], geo[:, 0])
    col, row = ~transform @ (ux, uy)
    reference = ndimage.map_coordinates(src, [row - 0.5, col - 0.5], order=3)
    gy, gx = np.gradient(src, 20.0)
    source_slope = ndimage.map_coordinates(np.hypot(gx, gy), [row - 0.5, col - 0.5], order=1)
    gentle = source_slope < np.tan(np.radians(10.0))
    error = d.elevation(x, y) + o.alt_m - reference
    assert np.sqrt(np.mean(error**2)) < 0.15 and np.abs(error).max() < 1.5
    assert gentle.sum() > 500 and np.abs(error[gentle]).max() < 0.5
    assert np.max(site.background.elevation(x, y) - d.elevation(x, y)) < -2.0


def test_dem_loader_on_steep_margins_and_a_chosen_centre() -> None:
    src, transform, crs = _crop_source()
    lon, lat = Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(*(transform @ (28.0, 34.0)))
    site = load_dem(
        CROP, center_lat_deg=lat, center_lon_deg=lon, size_m=1000.0, cell_m=2.0, background_size_m=3000.0
    )
    d = site.drivable
    assert (d.origin.lat_deg, d.origin.lon_deg) == (pytest.approx(lat), pytest.approx(lon))
    assert d.elevation(0.0, 0.0) + d.origin.alt_m == pytest.approx(src[33:35, 27:29].mean(), abs=1.0)
    x, y = _random_points(d, 3000, margin_m=10.0, seed=5)
    geo = enu_to_geodetic(np.stack([x, y, np.zeros_like(x)], axis=-1), d.origin)
    ux, uy = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(geo[:, 1], geo[:, 0])
    col, row = ~transform @ (ux, uy)
    reference = ndimage.map_coordinates(src, [row - 0.5, col - 0.5], order=3)
    assert d.slope_deg(x, y).max() > 35.0  # the margins are in
    error = d.elevation(x, y) + d.origin.alt_m - reference
    assert np.sqrt(np.mean(error**2)) < 0.3 and np.abs(error).max() < 3.0


def _write_geographic_dem(path: Path, values: np.ndarray, lon0: float, lat_top: float, step: float) -> None:
    """An SRTM-like int16-style GeoTIFF in EPSG:4326 (voids written as -32768)."""
    profile = {
        "driver": "GTiff", "width": values.shape[1], "height": values.shape[0], "count": 1,
        "dtype": "float32", "crs": "EPSG:4326", "transform": Affine(step, 0.0, lon0, 0.0, -step, lat_top),
        "nodata": -32768.0,
    }
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(np.where(np.isfinite(values), values, -32768.0).astype(np.float32), 1)


def _analytic(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Smooth synthetic relief [m]: ~2.3 km x 2.8 km bumps of +-150 m on a tilt (slopes up to ~25 deg)."""
    bumps = np.sin(2 * np.pi * (lon - 10.7) / 0.03) * np.cos(2 * np.pi * (lat - 46.78) / 0.025)
    return 2500.0 + 150.0 * bumps + 800.0 * (lat - 46.8)


def _geographic_grid(step: float = 1.0 / 1200.0) -> tuple[np.ndarray, float, float, float]:
    lon0, lat_top = 10.70, 46.82
    r, c = np.mgrid[0:48, 0:72]
    return _analytic(lon0 + (c + 0.5) * step, lat_top - (r + 0.5) * step), lon0, lat_top, step


def test_dem_loader_on_a_geographic_epsg4326_dem(tmp_path: Path) -> None:
    values, lon0, lat_top, step = _geographic_grid()  # SRTM-like 3" pixels, ~64 m x 93 m here
    path = tmp_path / "srtm_like.tif"
    _write_geographic_dem(path, values, lon0, lat_top, step)
    site = load_dem(path, center_lat_deg=46.80, center_lon_deg=10.73, size_m=600.0, background_size_m=4000.0)
    d = site.drivable
    assert abs(d.origin.alt_m - _analytic(10.73, 46.80)) <= 0.6
    x, y = _random_points(d, 3000, margin_m=5.0, seed=6)
    geo = enu_to_geodetic(np.stack([x, y, np.zeros_like(x)], axis=-1), d.origin)
    error = d.elevation(x, y) + d.origin.alt_m - _analytic(geo[:, 1], geo[:, 0])
    assert np.abs(error).max() < 1.0
    assert site.name == "srtm_like"


def test_dem_loader_fills_small_nodata_holes(tmp_path: Path) -> None:
    values, lon0, lat_top, step = _geographic_grid()
    values[20:23, 38:41] = np.nan  # a 3x3 px void next to the centre
    path = tmp_path / "void.tif"
    _write_geographic_dem(path, values, lon0, lat_top, step)
    d = load_dem(path, center_lat_deg=46.80, center_lon_deg=10.73, size_m=600.0, cell_m=2.0).drivable
    assert np.all(np.isfinite(d.elevation_m))
    x, y = _random_points(d, 2000, margin_m=5.0, seed=7)
    geo = enu_to_geodetic(np.stack([x, y, np.zeros_like(x)], axis=-1), d.origin)
    error = d.elevation(x, y) + d.origin.alt_m - _analytic(geo[:, 1], geo[:, 0])
    assert np.abs(error).max() < 15.0 and np.sqrt(np.mean(error**2)) < 3.0


def _assert_one_line(exc: pytest.ExceptionInfo, *needles: str) -> None:
    message = str(exc.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message


def test_dem_loader_bad_inputs_raise_one_clear_line(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError) as exc:
        load_dem(tmp_path / "nope.tif")
    assert isinstance(exc.value, ValueError)
    _assert_one_line(exc, "nope.tif")

    corrupt = tmp_path / "corrupt.tif"
    corrupt.write_bytes(b"this is not a GeoTIFF\n" * 20)
    with pytest.raises(ValueError) as exc:
        load_dem(corrupt)
    _assert_one_line(exc, "corrupt.tif", "GeoTIFF")

    values, lon0, lat_top, step = _geographic_grid()
    all_nan = tmp_path / "all_nan.tif"
    _write_geographic_dem(all_nan, np.full_like(values, np.nan), lon0, lat_top, step)
    with pytest.raises(ValueError) as exc:
        load_dem(all_nan)
    _assert_one_line(exc, "all_nan.tif", "no valid")

    good = tmp_path / "good.tif"
    _write_geographic_dem(good, values, lon0, lat_top, step)
    with pytest.raises(ValueError) as exc:
        load_dem(good, center_lat_deg=47.5, center_lon_deg=10.73)
    _assert_one_line(exc, "good.tif", "outside")
    with pytest.raises(ValueError) as exc:  # corner of the DEM: most of a 3 km crop is off it
        load_dem(good, center_lat_deg=46.8199, center_lon_deg=10.7001, size_m=3000.0, cell_m=10.0)
    _assert_one_line(exc, "good.tif", "mostly nodata")


@pytest.mark.parametrize("path", REAL_DEMS, ids=lambda p: p.name)
def test_dem_loader_on_the_shared_real_dems(path: Path) -> None:
    if not path.exists():
        pytest.skip(f"{path} not available (shared data is not part of a fresh clone)")
    site = load_dem(path, cell_m=2.0)
    d, b = site.drivable, site.background
    with rasterio.open(path) as ds:
        src = ds.read(1, masked=True)
    assert d.shape == (301, 301) and b.shape == (301, 301)
    altitude = d.origin.alt_m + d.elevation_m
    assert src.min() <= altitude.min() and altitude.max() <= src.max()
    assert abs(d.elevation(0.0, 0.0)) <= 0.5
    xg, yg = _node_grid(d)
    assert np.max(b.elevation(xg, yg) - d.elevation_m) < -2.0
