"""GeoTIFF input and output: arcticnav ``terrain.tif`` files, and DEMs in any CRS.

``terrain.tif`` (DESIGN.md) is a north-up GeoTIFF in the traverse's local transverse Mercator CRS
(:func:`arcticnav.geometry.local_crs`), so its x, y are world ENU x, y and its values world z [m]. Pixel
centres are the terrain nodes. Band 1: elevation; band 2 (when the terrain has one): surface class
(0 snow, 1 ice, 2 water). Tags ``ARCTICNAV_*`` hold the geodetic origin, the name and the exact grid
origin and spacing, so :func:`read_terrain_tif` restores the :class:`~arcticnav.sim.terrain.Terrain`.
GeoTIFF rows run north to south; terrain rows south to north: both functions flip them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from affine import Affine
from numpy.typing import NDArray
from pyproj import CRS

from arcticnav.geometry import local_crs
from arcticnav.types import GeodeticOrigin

if TYPE_CHECKING:
    from arcticnav.sim.terrain import Terrain

_TAGS = ("ORIGIN_LAT_DEG", "ORIGIN_LON_DEG", "ORIGIN_ALT_M", "X0_M", "Y0_M", "CELL_M")


class DemNotFoundError(FileNotFoundError, ValueError):
    """A DEM or terrain file that does not exist (also a ValueError, like every bad-input error here)."""


@dataclass(frozen=True, eq=False)
class DemRaster:
    """A DEM as stored: ``values_m`` (rows, cols) float64 [m], rows north -> south, NaN = nodata.

    ``transform`` maps (col, row) pixel-corner coordinates to ``crs`` coordinates (GDAL convention).
    """

    values_m: NDArray[np.float64]
    transform: Affine
    crs: CRS
    path: Path


def _open(path: str | Path):  # -> rasterio.DatasetReader
    import rasterio
    from rasterio.errors import RasterioIOError

    path = Path(path)
    if not path.is_file():
        raise DemNotFoundError(f"DEM file not found: {path}")
    try:
        return rasterio.open(path)
    except RasterioIOError as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"cannot read {path}: not a GeoTIFF or other GDAL raster ({reason})") from exc


def read_dem(path: str | Path) -> DemRaster:
    """Read band 1 of a georeferenced raster (GeoTIFF) as a :class:`DemRaster`.

    Nodata (the file's nodata value, non-finite values and SRTM voids <= -32767) becomes NaN.

    Raises
    ------
    DemNotFoundError (a FileNotFoundError and ValueError) if the file is missing; ValueError if it is not a
    readable raster or has no CRS.
    """
    path = Path(path)
    with _open(path) as ds:
        if ds.crs is None:
            raise ValueError(f"DEM {path} has no CRS; expected a georeferenced GeoTIFF")
        values = ds.read(1, masked=True).astype(np.float64).filled(np.nan)
        transform, crs = ds.transform, CRS.from_wkt(ds.crs.to_wkt())
    values[~np.isfinite(values) | (values <= -32767.0)] = np.nan
    return DemRaster(values_m=values, transform=transform, crs=crs, path=path)


def write_terrain_tif(
    terrain: Terrain, path: str | Path, *, dtype: Literal["float32", "float64"] = "float32"
) -> None:
    """Write ``terrain`` as a GeoTIFF in ``local_crs(terrain.origin)`` (atomically: temp file, then rename).

    Parameters
    ----------
    terrain : the terrain; its surface grid, if any, becomes band 2.
    path : output file.
    dtype : sample type; float32 (DESIGN.md) rounds elevations to ~1e-7 relative, float64 is lossless.

    Raises
    ------
    ValueError (one line naming the file) if it cannot be written.
    """
    import rasterio
    from rasterio.crs import CRS as RioCRS

    path = Path(path)
    ny, nx = terrain.shape
    _, _, _, ymax = terrain.bounds
    c = terrain.cell_m
    bands = [terrain.elevation_m]
    if terrain.surface is not None:
        bands.append(terrain.surface.astype(np.float64))
    profile = {
        "driver": "GTiff", "width": nx, "height": ny, "count": len(bands), "dtype": dtype,
        "crs": RioCRS.from_wkt(local_crs(terrain.origin).to_wkt()),
        "transform": Affine(c, 0.0, terrain.x0_m - 0.5 * c, 0.0, -c, ymax + 0.5 * c),
        "compress": "deflate", "predictor": 3, "nodata": None,
    }
    o = terrain.origin
    tags = dict(zip(_TAGS, map(repr, (o.lat_deg, o.lon_deg, o.alt_m, terrain.x0_m, terrain.y0_m, c))))
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with rasterio.open(tmp, "w", **profile) as ds:
            for k, band in enumerate(bands, start=1):
                ds.write(band[::-1].astype(dtype), k)  # GeoTIFF rows run north -> south
            ds.set_band_description(1, "elevation_m")
            if len(bands) == 2:
                ds.set_band_description(2, "surface (0 snow, 1 ice, 2 water)")
            ds.update_tags(ARCTICNAV_NAME=terrain.name, **{f"ARCTICNAV_{k}": v for k, v in tags.items()})
        os.replace(tmp, path)
    except OSError as exc:  # rasterio's errors are OSErrors too
        tmp.unlink(missing_ok=True)
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"cannot write {path}: {reason}") from exc


def read_terrain_tif(path: str | Path) -> Terrain:
    """Read a file written by :func:`write_terrain_tif` back into a Terrain (same grid, origin, name).

    Raises
    ------
    DemNotFoundError if missing; ValueError if unreadable or not an arcticnav terrain file (for other
    DEMs use :func:`arcticnav.sim.terrain.load_dem`).
    """
    from arcticnav.sim.terrain import Terrain  # sim imports io lazily; keep io importable on its own

    path = Path(path)
    with _open(path) as ds:
        tags = ds.tags()
        missing = [k for k in _TAGS if f"ARCTICNAV_{k}" not in tags]
        if missing:
            raise ValueError(
                f"{path} is not an arcticnav terrain.tif (no ARCTICNAV_{missing[0]} tag); use load_dem"
            )
        z = ds.read(1).astype(np.float64)[::-1]
        surface = ds.read(2)[::-1].astype(np.uint8) if ds.count >= 2 else None
    lat, lon, alt, x0, y0, cell = (float(tags[f"ARCTICNAV_{k}"]) for k in _TAGS)
    name = tags.get("ARCTICNAV_NAME", path.stem)
    return Terrain(z, x0, y0, cell, GeodeticOrigin(lat, lon, alt), name=name, surface=surface)


@dataclass(frozen=True, eq=False)
class MapRaster:
    """A terrain map read back from :func:`write_map_tif`: north-up (row 0 = northern edge)."""

    mean_m: NDArray[np.float64]  # (ny, nx)
    std_m: NDArray[np.float64] | None  # (ny, nx)
    bounds: tuple[float, float, float, float]  # (xmin, xmax, ymin, ymax) outer cell edges [m]
    resolution_m: float
    crs_wkt: str


def write_map_tif(
    path: str | Path,
    mean_m: NDArray[np.float64],
    std_m: NDArray[np.float64] | None,
    *,
    bounds: tuple[float, float, float, float],
    resolution_m: float,
    origin: GeodeticOrigin,
) -> None:
    """Write a terrain map (band 1 mean, band 2 std, metres) in the traverse's CRS ``local_crs(origin)``.

    ``mean_m``/``std_m`` are north-up (ny, nx) grids of cell centres covering ``bounds`` (xmin, xmax,
    ymin, ymax: the outer cell edges) at ``resolution_m``, as ``TerrainGP.predict_grid`` returns them.
    Written atomically. Raises ValueError (one line) on mismatched shapes or an unwritable path.
    """
    import rasterio
    from rasterio.crs import CRS as RioCRS

    path = Path(path)
    mean = np.asarray(mean_m, dtype=np.float64)
    xmin, xmax, ymin, ymax = (float(b) for b in bounds)
    shape = (int(round((ymax - ymin) / resolution_m)), int(round((xmax - xmin) / resolution_m)))
    if mean.shape != shape or (std_m is not None and np.shape(std_m) != shape):
        raise ValueError(f"map grids must be {shape} for bounds {bounds} at {resolution_m} m, got {mean.shape}")
    bands = [mean] if std_m is None else [mean, np.asarray(std_m, dtype=np.float64)]
    profile = {
        "driver": "GTiff", "width": shape[1], "height": shape[0], "count": len(bands), "dtype": "float32",
        "crs": RioCRS.from_wkt(local_crs(origin).to_wkt()),
        "transform": Affine(resolution_m, 0.0, xmin, 0.0, -resolution_m, ymax),
        "compress": "deflate", "predictor": 3, "nodata": np.nan,
    }
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with rasterio.open(tmp, "w", **profile) as ds:
            for k, band in enumerate(bands, start=1):
                ds.write(band.astype(np.float32), k)
            ds.set_band_description(1, "elevation_mean_m")
            if len(bands) == 2:
                ds.set_band_description(2, "elevation_std_m")
            ds.update_tags(ARCTICNAV_ORIGIN=repr((origin.lat_deg, origin.lon_deg, origin.alt_m)))
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"cannot write {path}: {reason}") from exc


def read_map_tif(path: str | Path) -> MapRaster:
    """Read a map written by :func:`write_map_tif` (mean, std, bounds, resolution, CRS)."""
    path = Path(path)
    with _open(path) as ds:
        mean = ds.read(1).astype(np.float64)
        std = ds.read(2).astype(np.float64) if ds.count >= 2 else None
        b = ds.bounds
        return MapRaster(mean, std, (b.left, b.right, b.bottom, b.top), float(ds.transform.a), ds.crs.to_wkt())
