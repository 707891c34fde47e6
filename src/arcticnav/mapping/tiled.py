"""Tiled GP terrain map for areas and data sets past one machine (issue 4, item 7).

The map area is cut into square tiles; each tile is an independent reduced-rank GP
(:class:`arcticnav.mapping.gp.TerrainGP`, ``solver="scalable"``) fitted to the observations within the
tile, its overlap and a halo, and predicted over the tile plus the overlap. Neighbouring tiles are
blended across the overlap with linear cross-fade weights that sum to one (a partition of unity), so the
seams are continuous. One mean plane, fitted to all elevations, is shared by every tile (removed before
tiling, added back after), so tiles agree on the regional trend. The std is blended as
``sqrt(sum w sigma^2)`` (an approximation at the seams).

With ``attitude_bias=`` (:class:`arcticnav.mapping.gp.AttitudeBias`, round 7) each tile's GP marginalises
the rover's along-path attitude bias in its own slopes, as one GP does: a tile gets the slopes of its data
box with their path design restricted to those rows and cut to the knots the rows weigh on
(:meth:`SlopeObs.with_used_knots`, the exact OU marginal of those knots), so a tile's bias columns are
bounded by its own samples, not by the path's length. Tiles stay independent: the bias is correlated
across tiles in truth, but each tile integrates it out alone.

Tiles run in parallel on ``dask.distributed`` (optional dependency: ``pip install "dask[distributed]"``):
a ``LocalCluster`` by default, or any scheduler by address. Each task gets only its tile's observations
and returns its tile's float32 grids; the driver accumulates them into (optionally disk-backed) arrays,
so memory per worker is bounded by the tile size, and the driver's by the output grid.

Tile fitting (:func:`fit_tile`) is a pure function usable without dask.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import in_box
from arcticnav.mapping.gp import (
    AttitudeBias,
    ElevationObs,
    GridPrediction,
    Kernel,
    SlopeObs,
    TerrainGP,
    _design,
    _fit_mean,
    grid_axes,
)

FloatArray = NDArray[np.float64]

__all__ = ["Tile", "TileResult", "plan_tiles", "fit_tile", "tiled_map", "benchmark_problem", "run_tiled_benchmark"]


@dataclass(frozen=True)
class Tile:
    """One tile: grid window of its extended area and the bounds of its parts (xmin, xmax, ymin, ymax)."""

    index: tuple[int, int]
    core: tuple[float, float, float, float]
    extended: tuple[float, float, float, float]  # core + overlap, clipped to the map, on grid cell edges
    data: tuple[float, float, float, float]  # extended + halo: observations used
    cols: tuple[int, int]  # grid column range [c0, c1) of ``extended``
    rows: tuple[int, int]  # grid row range [r0, r1) of ``extended`` (row 0 = north)


@dataclass(frozen=True)
class TileResult:
    """A fitted tile's grids (float32, (rows, cols) of the tile window) and its cost."""

    tile: Tile
    mean: NDArray[np.float32]
    std: NDArray[np.float32] | None
    n_obs: int
    n_basis: int
    seconds: float
    n_knots: int = 0  # attitude-bias knots marginalised by the tile (0 without the model)


def plan_tiles(
    bounds: tuple[float, float, float, float],
    resolution_m: float,
    *,
    tile_m: float,
    overlap_m: float,
    halo_m: float,
) -> list[Tile]:
    """Cut the grid of ``bounds`` at ``resolution_m`` into tiles of ``tile_m`` with ``overlap_m`` each side.

    Tile cores partition the map; ``extended`` adds the overlap (where tiles blend); ``data`` adds the
    halo (observations that shape the tile without being blended).
    """
    if not (tile_m > 2 * overlap_m >= 0 and halo_m >= 0):
        raise ValueError(f"need tile_m > 2 * overlap_m >= 0 and halo_m >= 0, got {tile_m}, {overlap_m}, {halo_m}")
    xmin, xmax, ymin, ymax = (float(b) for b in bounds)
    x, y = grid_axes(bounds, resolution_m)
    nx_t = max(1, int(math.ceil((xmax - xmin) / tile_m - 1e-9)))
    ny_t = max(1, int(math.ceil((ymax - ymin) / tile_m - 1e-9)))
    tiles = []
    for j in range(ny_t):
        for i in range(nx_t):
            core = (xmin + i * tile_m, min(xmin + (i + 1) * tile_m, xmax),
                    ymin + j * tile_m, min(ymin + (j + 1) * tile_m, ymax))
            c0 = max(0, int(math.floor((core[0] - overlap_m - xmin) / resolution_m)))
            c1 = min(x.size, int(math.ceil((core[1] + overlap_m - xmin) / resolution_m)))
            r0 = max(0, int(math.floor((ymax - (core[3] + overlap_m)) / resolution_m)))
            r1 = min(y.size, int(math.ceil((ymax - (core[2] - overlap_m)) / resolution_m)))
            ext = (xmin + c0 * resolution_m, xmin + c1 * resolution_m, ymax - r1 * resolution_m,
                   ymax - r0 * resolution_m)
            data = (ext[0] - halo_m, ext[1] + halo_m, ext[2] - halo_m, ext[3] + halo_m)
            tiles.append(Tile((i, j), core, ext, data, (c0, c1), (r0, r1)))
    return tiles


def _blend_weights(tile: Tile, x: FloatArray, y: FloatArray, overlap_m: float) -> NDArray[np.float32]:
    """Linear cross-fade: 1 inside the core shrunk by the overlap, 1/2 on the core edge, 0 at ``extended``."""
    xmin, xmax, ymin, ymax = tile.core
    o = max(overlap_m, 1e-9)
    wx = np.clip((x - (xmin - o)) / (2 * o), 0, 1) * np.clip(((xmax + o) - x) / (2 * o), 0, 1)
    wy = np.clip((y - (ymin - o)) / (2 * o), 0, 1) * np.clip(((ymax + o) - y) / (2 * o), 0, 1)
    return np.outer(wy, wx).astype(np.float32)


def fit_tile(
    tile: Tile,
    elevations: ElevationObs | None,
    slopes: SlopeObs | None,
    *,
    kernel: Kernel,
    resolution_m: float,
    elevation_noise_scale: float = 1.0,
    slope_noise_scale: float = 1.0,
    basis_factor: float = 4.5,
    return_std: bool = True,
    blas_threads: int | None = 1,
    attitude_bias: AttitudeBias | None = None,
) -> TileResult:
    """Fit one tile's GP (zero mean: residuals about the shared plane) and predict its window.

    ``elevations``/``slopes`` are already restricted to the tile's data box (or None). With no
    observations the tile is the prior (0 mean, ``sqrt(variance)`` std). ``attitude_bias``: marginalise
    the attitude bias of the slopes (they need their path design, cut to the tile's knots, see
    :func:`tiled_map`).
    """
    t0 = time.perf_counter()
    ctx: Any
    try:
        from threadpoolctl import threadpool_limits

        ctx = threadpool_limits(blas_threads) if blas_threads else _Null()
    except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn
        ctx = _Null()
    with ctx:
        rows = tile.rows[1] - tile.rows[0]
        cols = tile.cols[1] - tile.cols[0]
        n_obs = (len(elevations) if elevations is not None else 0) + (2 * len(slopes) if slopes is not None else 0)
        if n_obs == 0:
            mean = np.zeros((rows, cols), np.float32)
            std = np.full((rows, cols), math.sqrt(kernel.variance), np.float32) if return_std else None
            return TileResult(tile, mean, std, 0, 0, time.perf_counter() - t0)
        gp = TerrainGP(kernel, mean="zero", solver="scalable", domain=tile.extended,
                       elevation_noise_scale=elevation_noise_scale, slope_noise_scale=slope_noise_scale,
                       basis_factor=basis_factor, attitude_bias=attitude_bias)
        gp.fit(elevations=elevations, slopes=slopes)
        grid = gp.predict_grid(tile.extended, resolution_m, return_std=return_std)
        std = None if grid.std is None else grid.std.astype(np.float32)
        n_knots = 0
        if attitude_bias is not None and slopes is not None and slopes.path_knots_m is not None:
            n_knots = int(slopes.path_knots_m.size)
        return TileResult(tile, grid.mean.astype(np.float32), std, n_obs, int(gp.n_basis or 0),
                          time.perf_counter() - t0, n_knots)


class _Null:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _tile_inputs(tile: Tile, elev: ElevationObs | None, slopes: SlopeObs | None, plane, *,
                 with_path: bool = False) -> tuple[ElevationObs | None, SlopeObs | None]:
    """A tile's observations (those in its data box) as residuals about the shared plane.

    ``with_path``: keep the slopes' attitude-bias design, restricted to the tile's rows and cut to the
    knots they weigh on (:meth:`SlopeObs.with_used_knots`); otherwise it is dropped (unused by the tile).
    """
    e = s = None
    if elev is not None:
        m = in_box(elev.xy, tile.data)
        if m.any():
            e = ElevationObs(elev.xy[m], elev.z[m] - plane(elev.xy[m]), elev.var[m])
    if slopes is not None:
        m = in_box(slopes.xy, tile.data)
        if m.any():
            sub = slopes.subset(m)
            path: dict = {}
            if with_path and sub.path_weights is not None:
                sub = sub.with_used_knots()
                path = {"path_knots_m": sub.path_knots_m, "path_weights": sub.path_weights}
            if sub.dzdxy is not None:
                s = SlopeObs(sub.xy, sub.dzdxy - plane.gradient, sub.var, **path)
            else:
                s = SlopeObs(sub.xy, var=sub.var, direction=sub.direction,
                             value=sub.value - sub.direction @ plane.gradient, **path)
    return e, s


def tiled_map(
    elevations: ElevationObs | None,
    slopes: SlopeObs | None,
    bounds: tuple[float, float, float, float],
    resolution_m: float,
    *,
    kernel: Kernel,
    tile_m: float = 400.0,
    overlap_m: float | None = None,
    halo_m: float | None = None,
    elevation_noise_scale: float = 1.0,
    slope_noise_scale: float = 1.0,
    mean: str = "plane",
    attitude_bias: AttitudeBias | None = None,
    return_std: bool = True,
    client: Any = None,
    scheduler: str | None = None,
    n_workers: int = 2,
    memory_limit: str = "4GiB",
    out_dir: str | Path | None = None,
    progress: Any = None,
) -> tuple[GridPrediction, dict]:
    """A GP terrain map of ``bounds`` from tiles fitted in parallel on dask.distributed.

    Parameters
    ----------
    elevations, slopes : observations over the whole map.
    bounds : (xmin, xmax, ymin, ymax) outer cell edges [m]; resolution_m : cell size [m].
    kernel : SquaredExponential or SumKernel (e.g. from a hyperparameter fit on a subset).
    tile_m : tile core side [m].
    overlap_m : blend zone on each side of a core [m]; default 3 x the longest length scale.
    halo_m : extra data margin [m]; default 3 x the longest length scale.
    mean : {"plane", "constant", "zero"} shared mean surface.
    attitude_bias : AttitudeBias, optional
        Marginalise the rover's along-path attitude bias in the slopes, each tile on its own stretch of
        path (needs ``slopes`` with a path design: ``SlopeObs.path_knots_m`` / ``path_weights``). The same
        sigma and correlation length in every tile; None (default): the diagonal noise model.
    client : a ``distributed.Client`` to use; else ``scheduler`` (address of a running scheduler);
        else a new ``LocalCluster`` of ``n_workers`` single-threaded processes with ``memory_limit``.
    out_dir : folder for disk-backed ``mean.npy``/``std.npy`` (float32 memmaps); None: in memory.
    progress : callable ``(done, total)`` called as tiles finish.

    Returns
    -------
    (GridPrediction, info)
        The blended map (float32 arrays, possibly memmaps) and ``info``: tile count, per-tile seconds,
        observations, basis sizes and attitude-bias knots, workers' peak RSS [MB], wall time.
    """
    if attitude_bias is not None:
        if not isinstance(attitude_bias, AttitudeBias):
            raise ValueError(f"attitude_bias must be an AttitudeBias or None, got {type(attitude_bias).__name__}")
        if slopes is not None and slopes.path_weights is None:
            raise ValueError("attitude_bias needs slope observations with a path design (SlopeObs.path_knots_m and "
                             "path_weights, e.g. from grid_slopes(..., path_m=...) or slope_path_design)")
    design = _design(elevations, slopes)
    plane = _fit_mean(design, mean)
    long_l = kernel.max_lengthscale
    overlap = 3.0 * long_l if overlap_m is None else float(overlap_m)
    halo = 3.0 * long_l if halo_m is None else float(halo_m)
    tiles = plan_tiles(bounds, resolution_m, tile_m=tile_m, overlap_m=overlap, halo_m=halo)
    x, y = grid_axes(bounds, resolution_m)
    shape = (y.size, x.size)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        acc_m = np.lib.format.open_memmap(out / "mean.npy", mode="w+", dtype=np.float32, shape=shape)
        acc_v = (np.lib.format.open_memmap(out / "std.npy", mode="w+", dtype=np.float32, shape=shape)
                 if return_std else None)
        acc_w = np.lib.format.open_memmap(out / "weight.npy", mode="w+", dtype=np.float32, shape=shape)
    else:
        acc_m = np.zeros(shape, np.float32)
        acc_v = np.zeros(shape, np.float32) if return_std else None
        acc_w = np.zeros(shape, np.float32)

    own_cluster = None
    if client is None:
        from distributed import Client, LocalCluster

        if scheduler:
            client = Client(scheduler)
        else:
            own_cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                       memory_limit=memory_limit, dashboard_address=None)
            client = Client(own_cluster)
    t0 = time.perf_counter()
    info: dict = {"n_tiles": len(tiles), "tile_m": tile_m, "overlap_m": overlap, "halo_m": halo,
                  "tile_index": [], "tile_seconds": [], "tile_obs": [], "tile_basis": [], "tile_knots": []}
    try:
        from distributed import as_completed

        futures = []
        for tile in tiles:
            e, s = _tile_inputs(tile, elevations, slopes, plane, with_path=attitude_bias is not None)
            futures.append(client.submit(fit_tile, tile, e, s, kernel=kernel, resolution_m=resolution_m,
                                         elevation_noise_scale=elevation_noise_scale,
                                         slope_noise_scale=slope_noise_scale, return_std=return_std,
                                         attitude_bias=attitude_bias, pure=False))
        for done, fut in enumerate(as_completed(futures), start=1):
            res: TileResult = fut.result()
            fut.release()
            t = res.tile
            r0, r1 = t.rows
            c0, c1 = t.cols
            w = _blend_weights(t, x[c0:c1], y[r0:r1], overlap)
            acc_m[r0:r1, c0:c1] += w * res.mean
            acc_w[r0:r1, c0:c1] += w
            if acc_v is not None and res.std is not None:
                acc_v[r0:r1, c0:c1] += w * res.std**2
            info["tile_index"].append(t.index)
            info["tile_seconds"].append(res.seconds)
            info["tile_obs"].append(res.n_obs)
            info["tile_basis"].append(res.n_basis)
            info["tile_knots"].append(res.n_knots)
            if progress is not None:
                progress(done, len(tiles))
        peaks = client.run(_peak_rss_mb)
        info["worker_peak_rss_mb"] = sorted(float(v) for v in peaks.values())
        info["n_workers"] = len(peaks)
    finally:
        if own_cluster is not None:
            client.close()
            own_cluster.close()
    info["wall_s"] = time.perf_counter() - t0
    # normalise the blend and add the shared plane back, row block by row block (bounded memory)
    for r0 in range(0, shape[0], 512):
        r1 = min(shape[0], r0 + 512)
        wgt = np.maximum(acc_w[r0:r1], 1e-12)
        xx, yy = np.meshgrid(x, y[r0:r1])
        pl = plane(np.column_stack([xx.ravel(), yy.ravel()])).reshape(r1 - r0, x.size)
        acc_m[r0:r1] = acc_m[r0:r1] / wgt + pl
        if acc_v is not None:
            acc_v[r0:r1] = np.sqrt(acc_v[r0:r1] / wgt)
    return GridPrediction(x, y, acc_m, acc_v, tuple(float(b) for b in bounds), float(resolution_m)), info


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ------------------------------------------------------------------------------------------ benchmark


@dataclass(frozen=True)
class AnalyticTerrain:
    """A smooth multi-scale test terrain with exact gradients: a sum of products of sines."""

    amplitudes_m: FloatArray
    kx: FloatArray
    ky: FloatArray
    phase_x: FloatArray
    phase_y: FloatArray

    @classmethod
    def random(cls, rng: np.random.Generator, *, wavelengths_m=(60.0, 150.0, 400.0, 1200.0, 4000.0),
               slope: float = 0.05) -> AnalyticTerrain:
        wl = np.repeat(np.asarray(wavelengths_m), 3)
        amp = slope * wl / (2 * np.pi) * rng.uniform(0.5, 1.0, wl.size)
        ang = rng.uniform(0, 2 * np.pi, wl.size)
        k = 2 * np.pi / wl
        return cls(amp, k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi, wl.size),
                   rng.uniform(0, 2 * np.pi, wl.size))

    def elevation(self, x, y) -> FloatArray:
        x = np.asarray(x, dtype=np.float64)[..., None]
        y = np.asarray(y, dtype=np.float64)[..., None]
        return np.sum(self.amplitudes_m * np.sin(self.kx * x + self.phase_x) * np.cos(self.ky * y + self.phase_y), -1)

    def gradient(self, x, y) -> FloatArray:
        x = np.asarray(x, dtype=np.float64)[..., None]
        y = np.asarray(y, dtype=np.float64)[..., None]
        sx, cx = np.sin(self.kx * x + self.phase_x), np.cos(self.kx * x + self.phase_x)
        sy, cy = np.sin(self.ky * y + self.phase_y), np.cos(self.ky * y + self.phase_y)
        gx = np.sum(self.amplitudes_m * self.kx * cx * cy, -1)
        gy = np.sum(-self.amplitudes_m * self.ky * sx * sy, -1)
        return np.stack([gx, gy], axis=-1)


def benchmark_problem(*, size_m: float = 10000.0, n_elevations: int = 600_000, n_slope_nodes: int = 200_000,
                      seed: int = 0) -> dict:
    """The issue's scale test: 1M observations (600k elevations + 2 x 200k slopes) over 10 km x 10 km.

    Elevations are scattered (1 m noise), slopes are nodes of a 5 m grid (2.3 deg noise).
    """
    rng = np.random.default_rng(seed)
    terrain = AnalyticTerrain.random(rng)
    half = size_m / 2
    xy = rng.uniform(-half, half, (n_elevations, 2))
    elev = ElevationObs(xy, terrain.elevation(xy[:, 0], xy[:, 1]) + rng.normal(0, 1.0, n_elevations), 1.0)
    n_side = int(size_m / 5.0)
    idx = rng.choice(n_side * n_side, n_slope_nodes, replace=False)
    nodes = np.column_stack([-half + 2.5 + 5.0 * (idx % n_side), -half + 2.5 + 5.0 * (idx // n_side)])
    grad = terrain.gradient(nodes[:, 0], nodes[:, 1])
    sig = math.radians(2.3) / np.cos(np.arctan(grad)) ** 2
    noisy = np.tan(np.arctan(grad) + math.radians(2.3) * rng.normal(size=grad.shape))
    slopes = SlopeObs(nodes, noisy, sig**2)
    return {"terrain": terrain, "elevations": elev, "slopes": slopes, "bounds": (-half, half, -half, half)}


def run_tiled_benchmark(problem: dict, *, n_workers: int = 2, resolution_m: float = 2.0, tile_m: float = 500.0,
                        out_dir: str | Path | None = None, kernel: Kernel | None = None) -> dict:
    """Time the tiled map of :func:`benchmark_problem` on a LocalCluster and score it on a sample."""
    from arcticnav.mapping.gp import SquaredExponential

    k = kernel or SquaredExponential(25.0, 17.7)
    grid, info = tiled_map(problem["elevations"], problem["slopes"], problem["bounds"], resolution_m, kernel=k,
                           tile_m=tile_m, n_workers=n_workers, out_dir=out_dir)
    rng = np.random.default_rng(1)
    r = rng.integers(0, grid.y.size, 20000)
    c = rng.integers(0, grid.x.size, 20000)
    truth = problem["terrain"].elevation(grid.x[c], grid.y[r])
    err = np.asarray(grid.mean[r, c], dtype=np.float64) - truth
    std = np.asarray(grid.std[r, c], dtype=np.float64) if grid.std is not None else None
    out = {
        "n_observations": len(problem["elevations"]) + 2 * len(problem["slopes"]),
        "grid_cells": int(grid.x.size * grid.y.size),
        "resolution_m": resolution_m,
        "n_tiles": info["n_tiles"],
        "wall_s": info["wall_s"],
        "tile_s_median": float(np.median(info["tile_seconds"])),
        "tile_basis_median": float(np.median(info["tile_basis"])),
        "tile_obs_median": float(np.median(info["tile_obs"])),
        "worker_peak_rss_mb": info["worker_peak_rss_mb"],
        "n_workers": info["n_workers"],
        "rms_vs_truth_m": float(np.sqrt(np.mean(err**2))),
    }
    if std is not None:
        out["coverage_2std"] = float(np.mean(np.abs(err) <= 2 * std))
    return out
