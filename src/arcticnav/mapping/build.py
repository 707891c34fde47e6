"""One entry point that builds a terrain map from observations and a :class:`MappingConfig` (for the CLI).

``build_map`` picks the single-GP map (``TerrainGP``, exact or scalable solver) or the tiled map on
dask.distributed (:func:`arcticnav.mapping.tiled.tiled_map`) from the configuration, so that
``arcticnav map`` stays a thin front end: ``--tiled`` sets ``tiled=True``, ``--scheduler ADDRESS``
sets ``scheduler`` (a running dask scheduler; default a LocalCluster of ``n_workers`` processes).
The attitude-bias model (``attitude_sigma``, ``attitude_corr_m``) works with both: the tiled map
marginalises it per tile, and its hyperparameter fit (on one tile-sized box) includes it, as the single
GP's fit does.

Core code: no file I/O (the tiled map may memory-map its output under ``out_dir``), no plotting.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from arcticnav.config import MappingConfig
from arcticnav.geometry import in_box
from arcticnav.mapping.gp import ElevationObs, GridPrediction, SlopeObs, TerrainGP

__all__ = ["build_map", "fit_subset_bounds"]


def fit_subset_bounds(elevations: ElevationObs, side_m: float) -> tuple[float, float, float, float]:
    """A square of side ``side_m`` centred on the median elevation observation (hyperparameter fit subset)."""
    c = np.median(elevations.xy, axis=0)
    h = 0.5 * side_m
    return float(c[0] - h), float(c[0] + h), float(c[1] - h), float(c[1] + h)


def build_map(
    elevations: ElevationObs | None,
    slopes: SlopeObs | None,
    bounds: tuple[float, float, float, float],
    *,
    config: MappingConfig | None = None,
    resolution_m: float | None = None,
    return_std: bool = True,
    client: Any = None,
    out_dir: str | None = None,
    progress: Any = None,
) -> tuple[GridPrediction, dict]:
    """Terrain map of ``bounds`` (xmin, xmax, ymin, ymax) [m] from elevation and slope observations.

    Parameters
    ----------
    elevations, slopes : ElevationObs, SlopeObs (at least one)
    bounds : outer cell edges of the map [m]
    config : MappingConfig, optional
        Kernel, mean, solver, basis rule and tiling (default ``MappingConfig()``).
    resolution_m : float, optional
        Overrides ``config.resolution_m``.
    client : a ``distributed.Client`` for the tiled map (else ``config.scheduler`` or a LocalCluster).
    out_dir : disk-backed output grids of the tiled map (None: in memory).
    progress : callable ``(done, total)`` for the tiled map.

    Returns
    -------
    (GridPrediction, info)
        ``info``: the kernel and noise scales used, seconds, and the tiled map's tile/worker figures.
    """
    cfg = config or MappingConfig()
    res = float(resolution_m if resolution_m is not None else cfg.resolution_m)
    t0 = time.perf_counter()
    gp = TerrainGP.from_config(cfg)
    if cfg.attitude_sigma is not None and (slopes is None or slopes.path_weights is None):
        raise ValueError("attitude_sigma needs slope observations with their travelled distance (a path_m column)")
    if not cfg.tiled:
        gp.domain = tuple(float(b) for b in bounds)  # type: ignore[assignment]
        gp.fit(elevations=elevations, slopes=slopes, optimize=cfg.optimize)
        grid = gp.predict_grid(bounds, res, return_std=return_std)
        return grid, {"kernel": _kernel_info(gp.kernel_), "elevation_noise_scale": gp.elevation_noise_scale_,
                      "slope_noise_scale": gp.slope_noise_scale_, "seconds": time.perf_counter() - t0,
                      "tiled": False}
    from arcticnav.mapping.tiled import tiled_map

    kernel, se, sd = gp.kernel, cfg.elevation_noise_scale, cfg.slope_noise_scale
    if cfg.optimize:
        # the hyperparameters of a map past one machine are fitted on the data of one tile-sized box
        from arcticnav.mapping.hyperparameters import fit_hyperparameters

        if elevations is None:
            raise ValueError("the tiled map's hyperparameter fit needs elevation observations")
        box = fit_subset_bounds(elevations, 2.0 * cfg.tile_m)
        e_sub = elevations.subset(in_box(elevations.xy, box))
        s_sub = None if slopes is None else _subset_or_none(slopes, box)
        if s_sub is not None and gp.attitude_bias is not None:
            s_sub = s_sub.with_used_knots()  # the box's stretch of path only (the exact OU marginal)
        # the fit scores the map's model: with the attitude bias, as the single GP's fit does
        fit = fit_hyperparameters(e_sub, s_sub, kernel=kernel, mean=cfg.mean, elevation_noise_scale=se,
                                  slope_noise_scale=sd, attitude_bias=gp.attitude_bias)
        kernel, se, sd = fit.kernel, fit.elevation_noise_scale, fit.slope_noise_scale
    grid, info = tiled_map(elevations, slopes, bounds, res, kernel=kernel, tile_m=cfg.tile_m,
                           overlap_m=cfg.tile_overlap_m, halo_m=cfg.tile_halo_m, elevation_noise_scale=se,
                           slope_noise_scale=sd, mean=cfg.mean, attitude_bias=gp.attitude_bias,
                           return_std=return_std, client=client,
                           scheduler=cfg.scheduler, n_workers=cfg.n_workers,
                           memory_limit=cfg.worker_memory_limit, out_dir=out_dir, progress=progress)
    info.update({"kernel": _kernel_info(kernel), "elevation_noise_scale": se, "slope_noise_scale": sd,
                 "seconds": time.perf_counter() - t0, "tiled": True})
    return grid, info


def _subset_or_none(slopes: SlopeObs, box: tuple[float, float, float, float]) -> SlopeObs | None:
    m = in_box(slopes.xy, box)
    return slopes.subset(m) if m.any() else None


def _kernel_info(kernel: Any) -> list[dict]:
    return [{"variance_m2": p.variance, "lengthscale_m": p.lengthscale} for p in kernel.parts]
