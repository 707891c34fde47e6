"""Glacier terrain: a regular metric elevation grid with a smooth interpolant, procedural sites, DEM sites.

A :class:`Terrain` is a grid of world z (metres above the geodetic origin's altitude) on world ENU x, y
(the local transverse Mercator frame of :func:`arcticnav.geometry.local_crs`). Row ``j`` is
``y = y0_m + j * cell_m`` (south to north), column ``i`` is ``x = x0_m + i * cell_m``. Between the nodes
the terrain is the C2 bicubic spline that interpolates them; :meth:`Terrain.gradient` is that spline's
exact derivative, so slopes and normals agree with elevations to round-off (thesis 2.3 needs exact ground
truth).

A :class:`Site` pairs the ~600 m drivable terrain with a large, coarse background of mountains that is only
rendered. Inside the drivable area the background lies at least 2 m under the drivable terrain (hidden),
for its spline and for the triangles a renderer draws between its nodes; beyond the edge it carries the
drivable terrain on, 3-5 m lower for the first ~50 m, ~1 m lower from ~100 m, and rises into valley
walls and peaks.

Procedural presets (:data:`PRESETS`, thesis 2.2): ``plateau`` (Mendenhall site D), ``hummocky`` (site C:
1-2 m hummocks, blue ice, crevasses, melt ponds), ``undulating`` (site E), ``lake_basin`` (Lemon Creek
site B), ``cirque`` (Arikaree). They use band-limited spectral noise and analytic bumps, nothing finer than
a few cells, so that the spline does not ring (crevasses, 1-2 m deep over 3-4 nodes, are the exception:
there it overshoots the nodes by up to ~0.2 m).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numba
import numpy as np
from affine import Affine
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer
from scipy import ndimage

from arcticnav.geometry import local_crs
from arcticnav.types import MENDENHALL, GeodeticOrigin

if TYPE_CHECKING:
    from arcticnav.io.geotiff import DemRaster

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

SURFACE_SNOW = 0  #: surface class: snow
SURFACE_ICE = 1  #: surface class: exposed (blue) ice
SURFACE_WATER = 2  #: surface class: melt water / lake

PRESETS: tuple[str, ...] = ("plateau", "hummocky", "undulating", "lake_basin", "cirque")

_PAD = 24  # spline coefficient padding [cells]: boundary effects decay as 0.268**_PAD < 1e-13
_BACKGROUND_SIZE_M = 14000.0  # procedural background side [m]
_BACKGROUND_CELL_M = 40.0  # background cell [m]
_HIDE_M = 2.5  # background depth under the drivable terrain inside its bounds [m] (2 m guaranteed)
_EDGE_DROP_M = 1.0  # background below the continued drivable edge further out [m]
_MAX_PAD_PX = 4000  # most source pixels a DEM is continued by mirroring; beyond: nearest value


# --------------------------------------------------------------------------------------------- Terrain


@dataclass(frozen=True, eq=False)
class Terrain:
    """Elevation grid on world ENU x, y with a C2 bicubic spline interpolant.

    Attributes
    ----------
    elevation_m : (ny, nx) float64 world z [m] (altitude minus ``origin.alt_m``); row j <-> y, column i <-> x.
    x0_m, y0_m : world x, y of node (0, 0) (the south-west node) [m].
    cell_m : node spacing [m].
    origin : geodetic origin of the world frame.
    name : label.
    surface : (ny, nx) uint8 surface class per node (SURFACE_SNOW/ICE/WATER) or None (all snow).

    Notes
    -----
    The interpolant is the uniform cubic B-spline that passes through every node, with the grid extended
    by point reflection (``2 z_0 - z_k``) beyond its edges, so planes are reproduced exactly. Inside the
    grid it agrees with scipy's ``RectBivariateSpline(kx=3, ky=3, s=0)`` to round-off except within a few
    cells of the edges (different end conditions); it is evaluated in vectorised numpy, ~3-5x faster.
    Queries outside the grid are clamped to its edge: elevation is the edge value and the gradient
    component across the edge is 0 (the derivative of the clamped function). NaN queries give NaN.
    """

    elevation_m: FloatArray
    x0_m: float
    y0_m: float
    cell_m: float
    origin: GeodeticOrigin = MENDENHALL
    name: str = "terrain"
    surface: NDArray[np.uint8] | None = None

    def __post_init__(self) -> None:
        z = np.array(self.elevation_m, dtype=np.float64)  # a private copy: never alias the caller's array
        if z.ndim != 2 or min(z.shape) < 4:
            raise ValueError(f"terrain {self.name!r}: expected a (ny, nx) grid, ny, nx >= 4; got {z.shape}")
        if not np.all(np.isfinite(z)):
            raise ValueError(f"terrain {self.name!r}: elevation grid has NaN/inf values; fill them first")
        if not self.cell_m > 0:
            raise ValueError(f"terrain {self.name!r}: cell_m must be > 0, got {self.cell_m}")
        z.flags.writeable = False
        object.__setattr__(self, "elevation_m", z)
        for key in ("x0_m", "y0_m", "cell_m"):
            object.__setattr__(self, key, float(getattr(self, key)))
        if self.surface is not None:
            s = np.array(self.surface, dtype=np.uint8)
            if s.shape != z.shape or s.max(initial=0) > SURFACE_WATER:
                raise ValueError(
                    f"terrain {self.name!r}: surface must be a {z.shape} uint8 grid of 0 snow/1 ice/2 water"
                )
            s.flags.writeable = False
            object.__setattr__(self, "surface", s)

    # ---- grid geometry
    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) nodes."""
        return self.elevation_m.shape  # type: ignore[return-value]

    @property
    def xs(self) -> FloatArray:
        """(nx,) world x of the node columns [m]."""
        return self.x0_m + self.cell_m * np.arange(self.shape[1])

    @property
    def ys(self) -> FloatArray:
        """(ny,) world y of the node rows [m], south to north."""
        return self.y0_m + self.cell_m * np.arange(self.shape[0])

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the outer nodes [m]."""
        ny, nx = self.shape
        return (self.x0_m, self.x0_m + (nx - 1) * self.cell_m, self.y0_m, self.y0_m + (ny - 1) * self.cell_m)

    def contains(self, x: ArrayLike, y: ArrayLike, margin_m: float = 0.0) -> NDArray[np.bool_]:
        """True where (x, y) [m] lies inside the bounds shrunk by ``margin_m`` (broadcast shape)."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        xmin, xmax, ymin, ymax = self.bounds
        inside_x = (x >= xmin + margin_m) & (x <= xmax - margin_m)
        return inside_x & (y >= ymin + margin_m) & (y <= ymax - margin_m)

    # ---- interpolant
    @cached_property
    def _coefficients(self) -> FloatArray:
        """B-spline coefficients of the point-reflection-padded grid, (ny + 2 _PAD, nx + 2 _PAD)."""
        padded = np.pad(self.elevation_m, _PAD, mode="reflect", reflect_type="odd")
        return ndimage.spline_filter(padded, order=3, mode="mirror", output=np.float64)

    def _grid_coordinates(
        self, x: ArrayLike, y: ArrayLike
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray, BoolArray, tuple[int, ...]]:
        """Flattened, clamped fractional (column, row) indices; clamp flags; NaN flags; broadcast shape."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        shape = x.shape
        u = ((x - self.x0_m) / self.cell_m).ravel()
        v = ((y - self.y0_m) / self.cell_m).ravel()
        bad = ~(np.isfinite(u) & np.isfinite(v))
        u = np.where(bad, 0.0, u)
        v = np.where(bad, 0.0, v)
        ny, nx = self.shape
        uc = np.clip(u, 0.0, nx - 1.0)
        vc = np.clip(v, 0.0, ny - 1.0)
        return uc, vc, uc != u, vc != v, bad, shape

    def elevation(self, x: ArrayLike, y: ArrayLike) -> FloatArray:
        """World z [m] of the spline at world (x, y) [m]; any broadcastable shapes, returns that shape."""
        u, v, _, _, bad, shape = self._grid_coordinates(x, y)
        z = ndimage.map_coordinates(self._coefficients, [v + _PAD, u + _PAD], order=3, prefilter=False)
        z[bad] = np.nan
        return z.reshape(shape)

    def elevation_and_gradient(self, x: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Elevation [m] (shape S) and gradient (S + (2,)) (dz/dx, dz/dy) of the spline, in one pass."""
        u, v, clamped_u, clamped_v, bad, shape = self._grid_coordinates(x, y)
        z, zu, zv = _bspline_value_and_derivatives(self._coefficients, u, v, _PAD, self.shape[1], self.shape[0])
        grad = np.stack([zu, zv], axis=-1) / self.cell_m
        grad[clamped_u, 0] = 0.0
        grad[clamped_v, 1] = 0.0
        z[bad] = np.nan
        grad[bad] = np.nan
        return z.reshape(shape), grad.reshape(shape + (2,))

    def gradient(self, x: ArrayLike, y: ArrayLike) -> FloatArray:
        """(..., 2) analytic (dz/dx, dz/dy) [m/m] of the spline at world (x, y) [m]."""
        return self.elevation_and_gradient(x, y)[1]

    def slope_deg(self, x: ArrayLike, y: ArrayLike) -> FloatArray:
        """Terrain inclination [deg] (angle of the normal from vertical) at world (x, y) [m]."""
        g = self.gradient(x, y)
        return np.degrees(np.arctan(np.hypot(g[..., 0], g[..., 1])))

    def normal(self, x: ArrayLike, y: ArrayLike) -> FloatArray:
        """(..., 3) unit upward surface normal in world ENU at world (x, y) [m]."""
        g = self.gradient(x, y)
        n = np.concatenate([-g, np.ones(g.shape[:-1] + (1,))], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def surface_at(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.uint8]:
        """Surface class of the nearest node at world (x, y) [m] (clamped to the grid); snow if unknown."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        if self.surface is None:
            return np.full(x.shape, SURFACE_SNOW, dtype=np.uint8)
        ny, nx = self.shape
        i = np.clip(np.rint((x - self.x0_m) / self.cell_m), 0, nx - 1).astype(np.intp)
        j = np.clip(np.rint((y - self.y0_m) / self.cell_m), 0, ny - 1).astype(np.intp)
        return self.surface[j, i]

    @classmethod
    def plane(
        cls,
        *,
        dzdx: float,
        dzdy: float,
        size_m: float,
        cell_m: float,
        origin: GeodeticOrigin = MENDENHALL,
        z0_m: float = 0.0,
    ) -> Terrain:
        """The plane z = z0_m + dzdx x + dzdy y [m] on a square grid of side size_m centred on (0, 0)."""
        x0, n = _centred_grid(size_m, cell_m)
        xs = x0 + cell_m * np.arange(n)
        z = z0_m + dzdx * xs[None, :] + dzdy * xs[:, None]
        return cls(z, x0, x0, cell_m, origin, name="plane")


@numba.njit(cache=True, nogil=True)
def _bspline_value_and_derivatives(
    coef: FloatArray, u: FloatArray, v: FloatArray, pad: int, nx: int, ny: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Uniform bicubic B-spline value and d/du, d/dv at fractional grid indices (u column, v row).

    ``coef`` holds the spline coefficients of the grid padded by ``pad`` nodes on each side. A plain
    loop (numba): the 4 x 4 tap sum costs ~2 ms for a 640 x 480 frame of points, against ~60 ms for
    the same arithmetic as whole-array NumPy operations.
    """
    n = u.size
    z = np.empty(n)
    zu = np.empty(n)
    zv = np.empty(n)
    wu = np.empty(4)
    du = np.empty(4)
    wv = np.empty(4)
    dv = np.empty(4)
    for k in range(n):
        iu = min(int(np.floor(u[k])), nx - 2)
        iv = min(int(np.floor(v[k])), ny - 2)
        _cubic_weights(u[k] - iu, wu, du)
        _cubic_weights(v[k] - iv, wv, dv)
        value = 0.0
        d_u = 0.0
        d_v = 0.0
        for a in range(4):
            row = 0.0
            row_du = 0.0
            for b in range(4):
                c = coef[iv + pad - 1 + a, iu + pad - 1 + b]
                row += c * wu[b]
                row_du += c * du[b]
            value += row * wv[a]
            d_v += row * dv[a]
            d_u += row_du * wv[a]
        z[k] = value
        zu[k] = d_u
        zv[k] = d_v
    return z, zu, zv


@numba.njit(cache=True, inline="always")
def _cubic_weights(t: float, w: FloatArray, d: FloatArray) -> None:
    """Uniform cubic B-spline weights of the 4 nodes around fraction ``t`` in [0, 1], and their d/dt."""
    s = 1.0 - t
    t2 = t * t
    w[0] = s * s * s / 6.0
    w[1] = (3.0 * t2 * t - 6.0 * t2 + 4.0) / 6.0
    w[2] = (-3.0 * t2 * t + 3.0 * t2 + 3.0 * t + 1.0) / 6.0
    w[3] = t2 * t / 6.0
    d[0] = -0.5 * s * s
    d[1] = 1.5 * t2 - 2.0 * t
    d[2] = -1.5 * t2 + t + 0.5
    d[3] = 0.5 * t2


def _centred_grid(size_m: float, cell_m: float) -> tuple[float, int]:
    """(x0, n): n nodes spaced cell_m covering about size_m, symmetric about 0."""
    if not (cell_m > 0 and size_m >= 3 * cell_m):
        raise ValueError(f"expected cell_m > 0 and size_m >= 3 cell_m, got size_m={size_m}, cell_m={cell_m}")
    n = int(round(size_m / cell_m)) + 1
    return -0.5 * (n - 1) * cell_m, n


# ------------------------------------------------------------------------------------------------ Site


@dataclass(frozen=True, eq=False)
class Site:
    """A world to drive in: the drivable terrain and the (render-only) background around it."""

    drivable: Terrain
    background: Terrain
    name: str


def generate(
    preset: str,
    *,
    seed: int,
    size_m: float = 600.0,
    cell_m: float = 1.0,
    origin: GeodeticOrigin = MENDENHALL,
) -> Site:
    """A procedural glacier site named after a thesis field site (thesis 2.2).

    Parameters
    ----------
    preset : one of :data:`PRESETS`.
    seed : seed of ``np.random.default_rng``; the same seed gives the same site.
    size_m, cell_m : side and node spacing of the square drivable grid centred on world (0, 0) [m].
    origin : geodetic origin of the world frame.

    Returns
    -------
    Site with a (n, n) drivable grid, n = size_m / cell_m + 1, world z = 0 at (0, 0), and a 14 km
    background at 40 m cells.
    """
    if preset not in PRESETS:
        expected = ", ".join(PRESETS)
        raise ValueError(f"unknown terrain preset {preset!r}; expected one of {expected} or a GeoTIFF path")
    rng = np.random.default_rng(seed)
    x0, n = _centred_grid(size_m, cell_m)
    xb0, nb = _centred_grid(max(_BACKGROUND_SIZE_M, 4.0 * size_m), _BACKGROUND_CELL_M)
    fine = Terrain(np.zeros((n, n)), x0, x0, cell_m, origin)
    coarse = Terrain(np.zeros((nb, nb)), xb0, xb0, _BACKGROUND_CELL_M, origin)
    far, z, surface = _BUILDERS[preset](rng, fine, coarse)
    z0 = _like(fine, z).elevation(0.0, 0.0)
    drivable = Terrain(z - z0, x0, x0, cell_m, origin, name=preset, surface=surface)
    background = _compose_background(drivable, _like(coarse, far - z0), name=f"{preset}_background")
    return Site(drivable=drivable, background=background, name=preset)


def load_dem(
    path: str | Path,
    *,
    center_lat_deg: float | None = None,
    center_lon_deg: float | None = None,
    size_m: float = 600.0,
    cell_m: float = 1.0,
    background_size_m: float = 12000.0,
    background_cell_m: float = _BACKGROUND_CELL_M,
) -> Site:
    """A site from a GeoTIFF DEM in any CRS (reads the file, then :func:`site_from_dem`).

    Raises
    ------
    FileNotFoundError (also a ValueError) for a missing file; ValueError, with one line naming the file
    and what was expected, for an unreadable file, a DEM without valid data, or a centre outside it.
    """
    from arcticnav.io.geotiff import read_dem  # io imports this module: import lazily

    return site_from_dem(
        read_dem(path),
        center_lat_deg=center_lat_deg,
        center_lon_deg=center_lon_deg,
        size_m=size_m,
        cell_m=cell_m,
        background_size_m=background_size_m,
        background_cell_m=background_cell_m,
    )


def site_from_dem(
    dem: DemRaster,
    *,
    center_lat_deg: float | None = None,
    center_lon_deg: float | None = None,
    size_m: float = 600.0,
    cell_m: float = 1.0,
    background_size_m: float = 12000.0,
    background_cell_m: float = _BACKGROUND_CELL_M,
) -> Site:
    """Reproject a DEM into the local transverse Mercator frame centred on a point, crop and resample it.

    Parameters
    ----------
    dem : source raster (values in metres, NaN = nodata) with its CRS and affine transform.
    center_lat_deg, center_lon_deg : WGS84 centre of the site; both None: the centre of the DEM.
    size_m, cell_m : side and node spacing of the drivable grid [m].
    background_size_m, background_cell_m : side and node spacing of the background grid [m].

    Returns
    -------
    Site whose origin is the centre, with ``alt_m`` = the DEM elevation there rounded to 1 m (DEM heights
    are taken as altitudes: no geoid correction), so world z stays near 0. The drivable grid is resampled
    with cubic convolution (GDAL) from the DEM, after filling nodata holes smoothly; the background likewise.
    Where either reaches past the DEM, the DEM is continued by mirroring it at its edges (continuous, with
    relief), and the background is lowered under the drivable area.

    Raises
    ------
    ValueError naming the DEM if it has no valid data, the centre lies outside it or on nodata, or the
    drivable crop is mostly nodata.
    """
    valid = np.isfinite(dem.values_m)
    if not valid.any():
        raise ValueError(f"DEM {dem.path}: no valid elevations (all nodata/NaN); expected a DEM with data")
    lat, lon = _dem_centre(dem, valid, center_lat_deg, center_lon_deg)
    origin = GeodeticOrigin(lat_deg=lat, lon_deg=lon, alt_m=0.0)  # alt_m: set once resampled
    coarse_cell = max(cell_m, size_m / 200.0)
    coverage, _ = _resample(dem, valid.astype(np.float64), origin, size_m, coarse_cell, cubic=False)
    if not np.mean(np.nan_to_num(coverage, nan=0.0)) > 0.5:
        raise ValueError(f"DEM {dem.path}: the {size_m:.0f} m crop around the centre is mostly nodata")
    source = _mirror_pad(dem, _fill_nodata(dem.values_m, valid), origin, max(background_size_m, size_m))
    z, x0 = _resample(source, source.values_m, origin, size_m, cell_m)
    centre = 0.5 * (z.shape[0] - 1)
    alt0 = float(np.round(ndimage.map_coordinates(z, [[centre], [centre]], order=1)[0]))
    origin = GeodeticOrigin(lat_deg=lat, lon_deg=lon, alt_m=alt0)
    drivable = Terrain(z - alt0, x0, x0, cell_m, origin, name=dem.path.stem)
    zb, xb0 = _resample(source, source.values_m, origin, background_size_m, background_cell_m)
    far = Terrain(zb - alt0, xb0, xb0, background_cell_m, origin)
    background = _compose_background(drivable, far, name=f"{drivable.name}_background")
    return Site(drivable=drivable, background=background, name=drivable.name)


def _dem_centre(
    dem: DemRaster, valid: NDArray[np.bool_], lat_deg: float | None, lon_deg: float | None
) -> tuple[float, float]:
    """(lat, lon) [deg] of the site centre: the given point (checked to lie on data), or the DEM's centre."""
    rows, cols = dem.values_m.shape
    if (lat_deg is None) != (lon_deg is None):
        raise ValueError(f"DEM {dem.path}: give both center_lat_deg and center_lon_deg, or neither")
    if lat_deg is None or lon_deg is None:
        cx, cy = dem.transform @ (cols / 2.0, rows / 2.0)
        lon, lat = Transformer.from_crs(dem.crs, CRS.from_epsg(4326), always_xy=True).transform(cx, cy)
        return float(lat), float(lon)
    cx, cy = Transformer.from_crs(CRS.from_epsg(4326), dem.crs, always_xy=True).transform(lon_deg, lat_deg)
    col, row = ~dem.transform @ (cx, cy)
    where = f"centre ({lat_deg:.5f} N, {lon_deg:.5f} E)"
    if not (np.isfinite(col) and np.isfinite(row) and 0 <= col <= cols and 0 <= row <= rows):
        raise ValueError(f"DEM {dem.path}: {where} lies outside the DEM; expected a point inside it")
    if not valid[min(int(row), rows - 1), min(int(col), cols - 1)]:
        raise ValueError(f"DEM {dem.path}: {where} is on nodata; expected a point with data")
    return float(lat_deg), float(lon_deg)


def _mirror_pad(dem: DemRaster, values: FloatArray, origin: GeodeticOrigin, size_m: float) -> DemRaster:
    """The DEM continued past its edges by mirroring, far enough to cover a size_m square at origin."""
    from arcticnav.io.geotiff import DemRaster

    rows, cols = values.shape
    half = 0.5 * size_m + 100.0
    side = np.linspace(-half, half, 9)
    x = np.concatenate([side, side, np.full(9, -half), np.full(9, half)])
    y = np.concatenate([np.full(9, -half), np.full(9, half), side, side])
    to_source = Transformer.from_crs(local_crs(origin), dem.crs, always_xy=True)
    col, row = ~dem.transform @ to_source.transform(x, y)
    before = np.clip(np.ceil([-row.min(), -col.min()]) + 4, 0, _MAX_PAD_PX).astype(int)
    after = np.clip(np.ceil([row.max() - rows, col.max() - cols]) + 4, 0, _MAX_PAD_PX).astype(int)
    padded = np.pad(values, [(before[0], after[0]), (before[1], after[1])], mode="symmetric")
    return DemRaster(padded, dem.transform @ Affine.translation(-before[1], -before[0]), dem.crs, dem.path)


def _resample(
    dem: DemRaster,
    values: FloatArray,
    origin: GeodeticOrigin,
    size_m: float,
    cell_m: float,
    *,
    cubic: bool = True,
) -> tuple[FloatArray, float]:
    """``values`` on ``dem``'s grid resampled onto a centred local grid: ((n, n) rows south -> north, x0)."""
    from rasterio.crs import CRS as RioCRS
    from rasterio.warp import Resampling, reproject

    x0, n = _centred_grid(size_m, cell_m)
    out = np.full((n, n), np.nan)
    reproject(
        values,
        out,
        src_transform=dem.transform,
        src_crs=RioCRS.from_wkt(dem.crs.to_wkt()),
        src_nodata=np.nan,
        dst_transform=_north_up_transform(x0, x0 + (n - 1) * cell_m, cell_m),
        dst_crs=RioCRS.from_wkt(local_crs(origin).to_wkt()),
        dst_nodata=np.nan,
        resampling=Resampling.cubic if cubic else Resampling.nearest,
    )
    out = out[::-1]  # GeoTIFF rows run north -> south, terrain rows south -> north
    return (_extend_edges(out) if cubic else out), x0


def _north_up_transform(x0: float, top: float, cell: float) -> Affine:
    """Affine transform of a north-up raster whose pixel centres are the nodes x0 + i cell, top - r cell."""
    return Affine(cell, 0.0, x0 - 0.5 * cell, 0.0, -cell, top + 0.5 * cell)


def _fill_nodata(values: FloatArray, valid: NDArray[np.bool_], iterations: int = 200) -> FloatArray:
    """Fill NaN holes: nearest valid value, then relaxed towards a harmonic (smooth) fill inside holes."""
    if valid.all():
        return values.copy()
    index = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    out = values[tuple(index)]
    holes = ~valid
    for _ in range(iterations):
        p = np.pad(out, 1, mode="edge")
        out[holes] = 0.25 * (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:])[holes]
    return out


def _extend_edges(z: FloatArray) -> FloatArray:
    """Fill NaN (past even the mirrored source) with the nearest valid value."""
    missing = ~np.isfinite(z)
    if not missing.any():
        return z
    index = ndimage.distance_transform_edt(missing, return_distances=False, return_indices=True)
    return z[tuple(index)]


# ------------------------------------------------------------------------------------------ background


def _base(coarse: Terrain, far: FloatArray, fine: Terrain) -> FloatArray:
    """The background-grid field ``far`` interpolated (spline) at the nodes of ``fine``."""
    return _like(coarse, far).elevation(*np.meshgrid(fine.xs, fine.ys))


def _like(grid: Terrain, z: FloatArray, name: str = "terrain") -> Terrain:
    return Terrain(z, grid.x0_m, grid.y0_m, grid.cell_m, grid.origin, name=name)


def _outside_distance(terrain: Terrain, x: FloatArray, y: FloatArray) -> FloatArray:
    """Distance [m] from (x, y) to the rectangle of ``terrain.bounds``; 0 inside."""
    xmin, xmax, ymin, ymax = terrain.bounds
    dx = np.maximum(np.maximum(xmin - x, x - xmax), 0.0)
    dy = np.maximum(np.maximum(ymin - y, y - ymax), 0.0)
    return np.hypot(dx, dy)


def _sample_grid(terrain: Terrain, field: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    """Bilinear sample of a field on ``terrain``'s nodes at (x, y), edge-extended outside."""
    u = (x - terrain.x0_m) / terrain.cell_m
    v = (y - terrain.y0_m) / terrain.cell_m
    return ndimage.map_coordinates(field, [v, u], order=1, mode="nearest")


def _compose_background(drivable: Terrain, far: Terrain, *, name: str) -> Terrain:
    """The render-only background: ``far`` made to continue ``drivable`` and hidden under it.

    1. The drivable terrain's deviation from ``far``, smoothed to the background scale, is added to
       ``far`` and carried past the drivable edge by edge extension, fading out over 500 m.
    2. Inside the drivable bounds and one background cell beyond, the result is lowered by _HIDE_M plus
       the deepest local dip of the drivable terrain below it (crevasses, hollows), so both the spline
       and the triangles that a renderer draws between background nodes stay >= 2 m under the drivable
       terrain; further out the drop eases to _EDGE_DROP_M.
    """
    xb, yb = np.meshgrid(far.xs, far.ys)
    xf, yf = np.meshgrid(drivable.xs, drivable.ys)
    cb, cf = far.cell_m, drivable.cell_m
    d = _outside_distance(drivable, xb, yb)
    residual = drivable.elevation_m - far.elevation(xf, yf)
    residual = ndimage.gaussian_filter(residual, sigma=0.5 * cb / cf, mode="nearest")
    continued = far.elevation_m + (1.0 - _smootherstep(d / 500.0)) * _sample_grid(drivable, residual, xb, yb)
    # the deficit against both the spline and the bilinear interpolant a renderer draws between nodes
    shown = np.maximum(_like(far, continued).elevation(xf, yf), _sample_grid(far, continued, xf, yf))
    r2 = drivable.elevation_m - shown
    half = int(np.ceil(1.5 * cb / cf))
    dip = np.maximum(-ndimage.minimum_filter(r2, size=2 * half + 1, mode="nearest"), 0.0)
    margin = cb
    hide = 1.0 - _smootherstep((d - margin) / (2.0 * cb))
    drop = _EDGE_DROP_M + (_HIDE_M - _EDGE_DROP_M) * hide
    lowered = continued - drop - hide * _sample_grid(drivable, dip, xb, yb)
    return Terrain(lowered, far.x0_m, far.y0_m, cb, far.origin, name=name)


# ----------------------------------------------------------------------------------------- procedural


def spectral_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cell_m: float,
    *,
    wavelength_min_m: float,
    wavelength_max_m: float,
    exponent: float = 2.0,
) -> FloatArray:
    """Zero-mean, unit-std Gaussian random field, band-limited by FFT filtering of white noise.

    The amplitude spectrum is ``f**(-exponent/2)`` between ``1/wavelength_max_m`` (Gaussian high-pass
    below it) and ``1/wavelength_min_m`` (Gaussian roll-off above it), so the field has no features much
    finer than ``wavelength_min_m``. Periodic over the grid. Shape ``shape``, spacing ``cell_m`` [m].
    """
    fy = np.fft.fftfreq(shape[0], d=cell_m)[:, None]
    fx = np.fft.rfftfreq(shape[1], d=cell_m)[None, :]
    f = np.hypot(fx, fy)
    f_lo, f_hi = 1.0 / wavelength_max_m, 1.0 / wavelength_min_m
    with np.errstate(divide="ignore"):
        amp = np.where(f > 0, f, np.inf) ** (-0.5 * exponent)
    amp *= (1.0 - np.exp(-((f / f_lo) ** 2))) * np.exp(-((f / f_hi) ** 2))
    field = np.fft.irfft2(np.fft.rfft2(rng.standard_normal(shape)) * amp, s=shape)
    field -= field.mean()
    return field / field.std()


def _smootherstep(t: ArrayLike) -> FloatArray:
    """C2 step from 0 (t <= 0) to 1 (t >= 1): 6t^5 - 15t^4 + 10t^3."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    return t * t * t * (t * (6.0 * t - 15.0) + 10.0)


def _ridged(noise: FloatArray) -> FloatArray:
    """Ridged transform of unit-std noise, in [0, 1]: sharp crests where the noise crosses zero."""
    return (1.0 - np.minimum(np.abs(noise), 2.0) / 2.0) ** 2


def _massif(rng: np.random.Generator, shape: tuple[int, int], cell_m: float) -> FloatArray:
    """Mountain relief in about [0, 1]: ridges 2-6 km apart carrying smaller spurs and peaks."""
    kw = {"exponent": 3.0}
    big = _ridged(spectral_noise(rng, shape, cell_m, wavelength_min_m=1500.0, wavelength_max_m=8000.0, **kw))
    spurs = _ridged(spectral_noise(rng, shape, cell_m, wavelength_min_m=400.0, wavelength_max_m=2000.0, **kw))
    rough = spectral_noise(rng, shape, cell_m, wavelength_min_m=200.0, wavelength_max_m=800.0)
    return 0.7 * big + 0.3 * big * spurs + 0.03 * rough


def _scale_to_slope(z: FloatArray, cell_m: float, slope_deg: float, percentile: float = 99.0) -> FloatArray:
    """Scale a field so that the given percentile of its slope is ``slope_deg``."""
    gy, gx = np.gradient(z, cell_m)
    return z * (np.tan(np.radians(slope_deg)) / np.percentile(np.hypot(gx, gy), percentile))


def _smooth_max(z: FloatArray, level: float | FloatArray, k_m: float) -> FloatArray:
    """Smooth max(z, level) with a transition of about ``k_m`` [m] (a flat floor at ``level``)."""
    return k_m * np.logaddexp(z / k_m, np.asarray(level) / k_m)


_Built = tuple[FloatArray, FloatArray, NDArray[np.uint8]]  # (background-grid z, drivable z, drivable surface)


@dataclass(frozen=True)
class _Valley:
    """Glacier valley around the site: floor half-width, wall rise, ridge height, bend, glacier tilt."""

    half_width_m: float
    wall_m: float
    ridge_m: float
    tilt_deg: float
    offset_m: float = 0.0
    bend_per_m: float = 0.0
    nunataks: int = 0


def _valley_far(rng: np.random.Generator, coarse: Terrain, valley: _Valley, swell_m: float) -> FloatArray:
    """Background-grid z [m]: a tilted glacier floor with broad swells between ridged valley walls."""
    x, y = np.meshgrid(coarse.xs, coarse.ys)
    axis = rng.uniform(0.0, 2.0 * np.pi)
    u = x * np.cos(axis) + y * np.sin(axis)  # down-valley
    side = rng.choice([-1.0, 1.0])
    v = -x * np.sin(axis) + y * np.cos(axis) - side * valley.offset_m - valley.bend_per_m * u**2
    shape, cb = x.shape, coarse.cell_m
    wall = _smootherstep((np.abs(v) - valley.half_width_m) / valley.wall_m)
    relief = _massif(rng, shape, cb)
    mountains = valley.ridge_m * wall * (0.35 + 0.9 * relief)
    for _ in range(valley.nunataks):  # rock islands in the ice, 3-6 km out
        r, a = rng.uniform(3000.0, 6000.0), rng.uniform(0.0, 2.0 * np.pi)
        h, w = rng.uniform(250.0, 700.0), rng.uniform(400.0, 700.0)
        dome = np.exp(-(((x - r * np.cos(a)) ** 2 + (y - r * np.sin(a)) ** 2) / (2.0 * w * w)))
        mountains += h * dome * (0.3 + 1.2 * relief)
    swell = swell_m * spectral_noise(rng, shape, cb, wavelength_min_m=300.0, wavelength_max_m=1500.0)
    return -np.tan(np.radians(valley.tilt_deg)) * u + swell + mountains


def _plateau(rng: np.random.Generator, fine: Terrain, coarse: Terrain) -> _Built:
    """Mendenhall site D: flat soft snow for kilometres, gentle undulation, distant peaks."""
    far = _valley_far(rng, coarse, _Valley(3200.0, 1500.0, 900.0, 0.5, nunataks=3), swell_m=1.5)
    shape, c = fine.shape, fine.cell_m
    gentle = spectral_noise(rng, shape, c, wavelength_min_m=60.0, wavelength_max_m=400.0)
    drifts = spectral_noise(rng, shape, c, wavelength_min_m=8.0, wavelength_max_m=30.0)
    detail = _scale_to_slope(gentle, c, 2.0) + _scale_to_slope(drifts, c, 1.5)
    return far, _base(coarse, far, fine) + detail, np.zeros(shape, np.uint8)


def _undulating(rng: np.random.Generator, fine: Terrain, coarse: Terrain) -> _Built:
    """Mendenhall site E: snow, large undulations near a bend of the glacier, mountains close."""
    far = _valley_far(rng, coarse, _Valley(1100.0, 1200.0, 1400.0, 2.5, 350.0, 8e-5), swell_m=3.0)
    shape, c = fine.shape, fine.cell_m
    swells = spectral_noise(rng, shape, c, wavelength_min_m=90.0, wavelength_max_m=400.0)
    drifts = spectral_noise(rng, shape, c, wavelength_min_m=10.0, wavelength_max_m=40.0)
    detail = _scale_to_slope(swells, c, 11.0, percentile=98.0) + _scale_to_slope(drifts, c, 1.5)
    return far, _base(coarse, far, fine) + detail, np.zeros(shape, np.uint8)


def _crevasses(
    rng: np.random.Generator, x: FloatArray, y: FloatArray, count: int, keep_out_m: float
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """A field of roughly parallel lens-shaped trenches: (depth (<= 0) [m], mask of their surroundings)."""
    half_size = 0.5 * min(np.ptp(x), np.ptp(y))
    z = np.zeros_like(x)
    near = np.zeros(x.shape, dtype=bool)
    r = rng.uniform(min(keep_out_m + 60.0, half_size - 60.0), max(half_size - 60.0, 1.0))
    a = rng.uniform(0.0, 2.0 * np.pi)
    centre = np.array([r * np.cos(a), r * np.sin(a)])
    heading, spacing = rng.uniform(0.0, np.pi), rng.uniform(10.0, 18.0)
    for k in range(count):
        phi = heading + rng.normal(0.0, 0.04)  # nearly parallel: neighbours never touch
        t = np.array([np.cos(phi), np.sin(phi)])
        n = np.array([-t[1], t[0]])
        c = centre + n * (k - 0.5 * (count - 1)) * spacing + t * rng.uniform(-15.0, 15.0)
        if np.hypot(*c) < keep_out_m:
            continue
        length, half_width, depth = rng.uniform(20.0, 60.0), rng.uniform(1.6, 2.0), rng.uniform(1.0, 2.0)
        along = (x - c[0]) * t[0] + (y - c[1]) * t[1]
        across = (x - c[0]) * n[0] + (y - c[1]) * n[1]
        taper = np.clip(1.0 - (2.0 * along / length) ** 2, 0.0, None)
        width = half_width * (0.6 + 0.4 * np.sqrt(taper))  # >= 2 cells wide: no ringing at the ends
        inside = np.abs(across) < width
        profile = np.where(inside, np.cos(0.5 * np.pi * across / np.where(inside, width, 1.0)) ** 2, 0.0)
        z -= depth * taper * profile
        near |= (np.abs(across) < width + 3.0) & (taper > 0)
    return z, near


def _fill_ponds(
    rng: np.random.Generator, z: FloatArray, cell_m: float, count: int, allowed: NDArray[np.bool_]
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Flood closed hollows of ``z`` to a flat level (melt ponds): (new z, water mask)."""
    win = max(int(round(12.0 / cell_m)), 2)
    minima = (ndimage.minimum_filter(z, size=2 * win + 1) == z) & allowed
    minima[: 2 * win] = minima[-2 * win :] = False
    minima[:, : 2 * win] = minima[:, -2 * win :] = False
    candidates = np.argwhere(minima)
    candidates = candidates[rng.permutation(len(candidates))]
    out, water = z.copy(), np.zeros(z.shape, dtype=bool)
    for j, i in candidates:
        if count == 0:
            break
        sl = (slice(j - 2 * win, j + 2 * win + 1), slice(i - 2 * win, i + 2 * win + 1))
        for fill_m in (0.5, 0.3, 0.15):
            labels, _ = ndimage.label(z[sl] < z[j, i] + fill_m)
            pond = labels == labels[2 * win, 2 * win]
            if not (pond[0].any() or pond[-1].any() or pond[:, 0].any() or pond[:, -1].any()):
                break
        else:
            continue
        if water[sl][pond].any() or not allowed[sl][pond].all():
            continue
        level = z[j, i] + fill_m
        around = ndimage.binary_dilation(pond, iterations=3).astype(np.float64)
        weight = np.clip(2.0 * ndimage.gaussian_filter(around, 1.0), 0.0, 1.0)
        out[sl] += weight * (_smooth_max(z[sl], level, 0.1) - z[sl])
        water[sl] |= pond
        count -= 1
    return out, water


def _hummocky(rng: np.random.Generator, fine: Terrain, coarse: Terrain) -> _Built:
    """Mendenhall site C: 1-2 m hummocks on exposed blue ice, a crevasse field, melt ponds in hollows."""
    far = _valley_far(rng, coarse, _Valley(1800.0, 1500.0, 1100.0, 1.5, 200.0), swell_m=2.0)
    shape, c = fine.shape, fine.cell_m
    x, y = np.meshgrid(fine.xs, fine.ys)
    rolling = spectral_noise(rng, shape, c, wavelength_min_m=100.0, wavelength_max_m=500.0)
    hummocks = spectral_noise(rng, shape, c, wavelength_min_m=14.0, wavelength_max_m=50.0)
    z = _base(coarse, far, fine) + 1.0 * rolling + _scale_to_slope(hummocks, c, 12.0)
    ice = spectral_noise(rng, shape, c, wavelength_min_m=25.0, wavelength_max_m=150.0) > 0.55
    crevasse_z, near_crevasse = _crevasses(rng, x, y, int(rng.integers(4, 8)), keep_out_m=40.0)
    allowed = ~ndimage.binary_dilation(near_crevasse, iterations=int(np.ceil(8.0 / c)))
    allowed &= np.hypot(x, y) > 15.0  # keep the rover's start dry
    z, water = _fill_ponds(rng, z, c, int(rng.integers(6, 11)), allowed)
    z = z + crevasse_z
    surface = np.where(ice | near_crevasse, SURFACE_ICE, SURFACE_SNOW).astype(np.uint8)
    surface[water] = SURFACE_WATER
    return far, z, surface


def _lake_basin(rng: np.random.Generator, fine: Terrain, coarse: Terrain) -> _Built:
    """Lemon Creek site B: a forming lake, a basin tens of metres across with a flat water floor."""
    far = _valley_far(rng, coarse, _Valley(1400.0, 1000.0, 900.0, 1.0, 250.0), swell_m=2.0)
    shape, c = fine.shape, fine.cell_m
    x, y = np.meshgrid(fine.xs, fine.ys)
    gentle = spectral_noise(rng, shape, c, wavelength_min_m=50.0, wavelength_max_m=300.0)
    drifts = spectral_noise(rng, shape, c, wavelength_min_m=8.0, wavelength_max_m=30.0)
    z = _base(coarse, far, fine) + _scale_to_slope(gentle, c, 3.0) + _scale_to_slope(drifts, c, 1.5)
    r, a, phi = rng.uniform(130.0, 170.0), rng.uniform(0.0, 2.0 * np.pi), rng.uniform(0.0, np.pi)
    radius, aspect, depth = rng.uniform(70.0, 95.0), rng.uniform(0.7, 0.9), rng.uniform(5.0, 8.0)
    r = min(r, max(0.5 * np.ptp(x) - 0.6 * radius, 0.0))  # keep the lake on small grids
    dx, dy = x - r * np.cos(a), y - r * np.sin(a)
    along, across = dx * np.cos(phi) + dy * np.sin(phi), -dx * np.sin(phi) + dy * np.cos(phi)
    rho = np.hypot(along / radius, across / (aspect * radius))  # 1 on the basin's rim
    basin = z - depth * (1.0 - _smootherstep(rho))
    core = rho < 0.3
    level = float(np.min(basin[core])) + 0.45 * depth if core.any() else -np.inf
    rim = (rho > 0.9) & (rho < 1.0)
    if rim.any():
        level = min(level, float(np.min(basin[rim])) - 0.5)  # the lake must not spill over its rim
    in_basin = rho < 1.0
    k_m = 0.1  # shore rounding [m]; water is marked where the floor is flat
    lake = in_basin & (basin < level - k_m)
    z = np.where(in_basin, _smooth_max(basin, level, k_m), basin)
    surface = np.where(in_basin & (basin < level + 0.5), SURFACE_ICE, SURFACE_SNOW).astype(np.uint8)
    surface[lake] = SURFACE_WATER
    return far, z, surface


def _cirque_profile(r: FloatArray) -> FloatArray:
    """Cirque wall height [m] at radius r [m]: flat floor, margins to ~25 deg in the site, 35 deg beyond."""
    knots_r = np.array([0.0, 110.0, 260.0, 430.0, 700.0, 1150.0, 1500.0, 1e6])
    knots_deg = np.array([0.0, 0.0, 22.0, 25.0, 35.0, 35.0, 0.0, 0.0])
    table_r = np.arange(0.0, 1600.0, 1.0)
    s = np.tan(np.radians(np.interp(table_r, knots_r, knots_deg)))
    s = ndimage.gaussian_filter1d(s, 25.0, mode="nearest")
    height = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]))])
    return np.interp(r, table_r, height)


def _cirque(rng: np.random.Generator, fine: Terrain, coarse: Terrain) -> _Built:
    """Arikaree: a small cirque basin, flat floor, hard-packed snow margins up to 20-25 deg, peaks close."""
    x, y = np.meshgrid(coarse.xs, coarse.ys)
    cx, cy = rng.normal(0.0, 15.0, 2)
    opening = rng.uniform(0.0, 2.0 * np.pi)
    theta = np.arctan2(y - cy, x - cx)
    walls = 1.0 - 0.8 * ((1.0 + np.cos(theta - opening)) / 2.0) ** 4
    r = np.hypot(x - cx, y - cy)
    shape, cb = x.shape, coarse.cell_m
    peaks = _smootherstep((r - 900.0) / 800.0) * 700.0 * _massif(rng, shape, cb)
    along = (x - cx) * np.cos(opening) + (y - cy) * np.sin(opening)
    outlet = np.tan(np.radians(3.0)) * 100.0 * np.logaddexp(0.0, (along - 600.0) / 100.0)  # valley falls away
    far = walls * (_cirque_profile(r) + peaks) - (1.0 - walls) / 0.8 * outlet
    shape, c = fine.shape, fine.cell_m
    swells = spectral_noise(rng, shape, c, wavelength_min_m=80.0, wavelength_max_m=300.0)
    drifts = spectral_noise(rng, shape, c, wavelength_min_m=10.0, wavelength_max_m=40.0)
    detail = _scale_to_slope(swells, c, 4.0) + _scale_to_slope(drifts, c, 1.5)
    return far, _base(coarse, far, fine) + detail, np.zeros(shape, np.uint8)


_BUILDERS = {
    "plateau": _plateau,
    "hummocky": _hummocky,
    "undulating": _undulating,
    "lake_basin": _lake_basin,
    "cirque": _cirque,
}
