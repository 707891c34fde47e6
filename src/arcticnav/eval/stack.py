"""Score what the stack (:func:`arcticnav.pipeline.run_stack`) produced on a simulated traverse against its truth.

The only place of the end-to-end run that reads ground truth: ``/truth/pose``, ``/truth/ground_mask`` and
the traverse's ``terrain.tif``. :func:`score_stack` writes ``report.json``; :func:`report_table` gives the
short table ``arcticnav demo`` prints.

Metrics
-------
- trajectory: horizontal position RMS [m] of the live filter, the smoothed estimate and GPS alone (the
  latest fix, :func:`arcticnav.localization.baselines.gps_only`), no alignment (GPS fixes the frame);
- horizon: per-frame % of misclassified pixels of the ROI against the true ground mask (median, mean,
  95th percentile) and the share of degraded frames;
- map: RMS of mean - truth and the share of cells with |mean - truth| <= 2 std, within the sensed corridor
  (cells within ``corridor_m`` of the true path) and over the whole map (cells inside the true DEM); also
  the corridor RMS after removing the mean offset (the map's relief; its datum is the GPS-fused height).
  The true path is the part driven up to the stack's last frame (``summary.json`` ``t_end_s``: a run with
  ``until_s`` is scored on what it saw). :func:`score_map` adds, for the thesis's Table 7, the cells inside
  the convex hull of that path and the whole simulated site (``site_m`` square centred on the world origin,
  scored only where the map covers it, with its covered share).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import path_distance

FloatArray = NDArray[np.float64]

__all__ = ["horizon_masks_from_rows", "map_errors", "report_table", "score_map", "score_stack"]


def horizon_masks_from_rows(rows: FloatArray, height_px: int) -> NDArray[np.bool_]:
    """(H, W) ground mask of one frame's stored horizon rows, as HL built it
    (:func:`arcticnav.vision.horizon.mask_from_rows`); a NaN row (no horizon stored) is no ground."""
    from arcticnav.vision.horizon import mask_from_rows

    r = np.asarray(rows, np.float64)
    return mask_from_rows(np.where(np.isfinite(r), r, height_px), height_px)


def map_errors(mean_m: FloatArray, std_m: FloatArray, truth_m: FloatArray, where: NDArray[np.bool_], *,
               datum_sigma_m: float = 0.0) -> dict[str, Any]:
    """Errors of a map over the cells ``where``.

    ``rms_m`` and ``coverage_2std`` (share of cells with |mean - truth| <= 2 std) are absolute: the map's
    ``std_m`` includes the datum's ``datum_sigma_m``. ``relief_rms_m`` and ``relief_coverage_2std`` remove
    the mean error over ``where`` (the datum offset) and use the relief std ``sqrt(std^2 - datum^2)``.
    """
    ok = where & np.isfinite(mean_m) & np.isfinite(std_m) & np.isfinite(truth_m)
    if not ok.any():
        return {"cells": 0, "rms_m": None, "coverage_2std": None, "bias_m": None, "relief_rms_m": None,
                "relief_coverage_2std": None, "std_median_m": None, "relief_std_median_m": None}
    err = mean_m[ok] - truth_m[ok]
    relief_std = np.sqrt(np.maximum(std_m[ok] ** 2 - datum_sigma_m**2, 0.0))
    relief_err = err - np.mean(err)
    return {
        "cells": int(ok.sum()),
        "rms_m": float(np.sqrt(np.mean(err**2))),
        "coverage_2std": float(np.mean(np.abs(err) <= 2.0 * std_m[ok])),
        "bias_m": float(np.mean(err)),
        "relief_rms_m": float(np.std(err)),
        "relief_coverage_2std": float(np.mean(np.abs(relief_err) <= 2.0 * relief_std)),
        "std_median_m": float(np.median(std_m[ok])),
        "relief_std_median_m": float(np.median(relief_std)),
    }


def _trajectory_scores(traverse_dir: Path, stack_dir: Path) -> dict[str, Any]:
    from arcticnav.eval.localization import ape, load_sensor_frames, load_truth
    from arcticnav.io.trajectory import read_tum
    from arcticnav.localization.baselines import gps_only

    truth = load_truth(traverse_dir)
    estimates = {"live": read_tum(stack_dir / "trajectory.tum"),
                 "smoothed": read_tum(stack_dir / "trajectory_smoothed.tum"),
                 "gps_only": gps_only(load_sensor_frames(traverse_dir))}
    out: dict[str, Any] = {}
    for name, est in estimates.items():
        stats = ape(est, truth, horizontal=True)
        out[name] = {"rms_xy_m": stats["rmse"], "median_xy_m": stats["median"], "max_xy_m": stats["max"],
                     "frames": stats["n"]}
    return out


def _horizon_scores(traverse_dir: Path, stack_dir: Path) -> dict[str, Any]:
    from arcticnav.eval.roi import frame_errors
    from arcticnav.io.bag import ground_truth

    data = np.load(stack_dir / "horizon_rows.npz")
    t_s, rows, height = data["t_s"], data["rows"], int(data["height_px"])
    pct, row_err = [], []
    j = 0
    for truth in ground_truth(traverse_dir):
        while j < len(t_s) and t_s[j] < truth.t_s - 1e-6:
            j += 1
        if j >= len(t_s):
            break
        if abs(t_s[j] - truth.t_s) > 1e-6:
            continue
        p, r = frame_errors(horizon_masks_from_rows(rows[j], height), truth.ground_mask, truth.horizon_rows)
        pct.append(p)
        row_err.append(r)
        j += 1
    v = np.asarray(pct)
    return {
        "frames": int(v.size),
        "misclassified_pct_median": float(np.median(v)) if v.size else None,
        "misclassified_pct_mean": float(np.mean(v)) if v.size else None,
        "misclassified_pct_p95": float(np.percentile(v, 95)) if v.size else None,
        "row_error_px_median": float(np.nanmedian(row_err)) if v.size else None,
        "degraded_fraction": float(np.mean(data["degraded"])) if len(data["degraded"]) else None,
    }


def _map_scores(traverse_dir: Path, stack_dir: Path, *, corridor_m: float, datum_sigma_m: float,
                t_end_s: float | None = None, site_m: float | None = None) -> dict[str, Any]:
    from scipy.spatial import cKDTree

    from arcticnav.eval.localization import load_truth
    from arcticnav.io.geotiff import read_map_tif, read_terrain_tif

    tif = stack_dir / "map.tif"
    if not tif.exists():
        return {"written": False}
    m = read_map_tif(tif)
    terrain = read_terrain_tif(traverse_dir / "terrain.tif")
    xmin, _xmax, _ymin, ymax = m.bounds
    ny, nx = m.mean_m.shape
    xs = xmin + m.resolution_m * (0.5 + np.arange(nx))
    ys = ymax - m.resolution_m * (0.5 + np.arange(ny))
    gx, gy = np.meshgrid(xs, ys)
    inside = terrain.contains(gx.ravel(), gy.ravel()).reshape(gx.shape)
    truth = np.full(gx.shape, np.nan)
    truth[inside] = terrain.elevation(gx[inside], gy[inside])
    true = load_truth(traverse_dir)
    seen = true.t_s <= t_end_s + 1e-6 if t_end_s is not None else np.ones(len(true.t_s), dtype=bool)
    path = true.position_m[seen if seen.any() else slice(None), :2]
    cells = np.column_stack([gx.ravel(), gy.ravel()])
    dist = cKDTree(path).query(cells)[0].reshape(gx.shape)
    std = m.std_m if m.std_m is not None else np.full(gx.shape, np.nan)
    d = datum_sigma_m
    scores: dict[str, Any] = {
        "written": True, "corridor_m": corridor_m, "datum_sigma_m": d,
        "path_length_m": float(path_distance(path)[-1]),
        "map_size_m": [float(m.bounds[1] - m.bounds[0]), float(m.bounds[3] - m.bounds[2])],
        "corridor": map_errors(m.mean_m, std, truth, dist <= corridor_m, datum_sigma_m=d),
        "whole_map": map_errors(m.mean_m, std, truth, np.ones_like(inside), datum_sigma_m=d),
        "beyond_corridor": map_errors(m.mean_m, std, truth, dist > corridor_m, datum_sigma_m=d)}
    if site_m is not None:
        in_site = (np.abs(gx) <= site_m / 2) & (np.abs(gy) <= site_m / 2)
        scores["hull"] = map_errors(m.mean_m, std, truth, _in_hull(path, cells, gx.shape), datum_sigma_m=d)
        if (stack_dir / "elevations.csv").exists():  # the thesis's hull: of the map's elevation inputs
            from arcticnav.io.observations import read_elevations

            exy = read_elevations(stack_dir / "elevations.csv").xy
            scores["input_hull"] = map_errors(m.mean_m, std, truth, _in_hull(exy, cells, gx.shape),
                                              datum_sigma_m=d)
        scores["site"] = map_errors(m.mean_m, std, truth, in_site, datum_sigma_m=d)
        scores["site"]["covered_fraction"] = float(in_site.sum() * m.resolution_m**2 / site_m**2)
        scores["site_m"] = site_m
    return scores


def _in_hull(points: FloatArray, cells: FloatArray, shape: tuple[int, ...]) -> NDArray[np.bool_]:
    """Cells inside the convex hull of ``points`` (none when they span no area)."""
    from scipy.spatial import Delaunay, QhullError

    try:
        return (Delaunay(points).find_simplex(cells) >= 0).reshape(shape)
    except (QhullError, ValueError):
        return np.zeros(shape, dtype=bool)


def _run_summary(stack_dir: Path) -> tuple[dict[str, Any], float, float | None]:
    """A stack run's ``summary.json``, its map's datum std [m] and its last frame's time [s] (None: whole log)."""
    summary_path = stack_dir / "summary.json"
    if not summary_path.exists():
        raise ValueError(f"{stack_dir} holds no summary.json: run the stack first (arcticnav run)")
    summary = json.loads(summary_path.read_text())
    t_end = summary.get("localization", {}).get("t_end_s")
    return summary, float(summary.get("map", {}).get("datum_sigma_m") or 0.0), None if t_end is None else float(t_end)


def score_map(traverse_dir: str | Path, stack_dir: str | Path, *, corridor_m: float = 15.0,
              site_m: float | None = 600.0) -> dict[str, Any]:
    """The map alone (no trajectory or horizon scores, so quick): :func:`score_stack`'s ``map`` part.

    Regions: ``corridor`` (within ``corridor_m`` of the true path driven up to the run's last frame),
    ``hull`` (inside that path's convex hull), ``whole_map`` (every cell), ``beyond_corridor`` and ``site``
    (the ``site_m`` x ``site_m`` square about the world origin, where the map covers it;
    ``site.covered_fraction``). Each as :func:`map_errors`; also ``path_length_m``, ``map_size_m``, and
    ``summary`` (the run's ``summary.json``); ``input_hull``: inside the convex hull of the map's elevation
    observations (``elevations.csv``: the thesis's Table 7 "convex hull").
    """
    traverse_dir, stack_dir = Path(traverse_dir), Path(stack_dir)
    summary, datum, t_end = _run_summary(stack_dir)
    scores = _map_scores(traverse_dir, stack_dir, corridor_m=corridor_m, datum_sigma_m=datum,
                         t_end_s=t_end, site_m=site_m)
    scores["summary"] = summary
    return scores


def score_stack(traverse_dir: str | Path, stack_dir: str | Path, *, out_path: str | Path | None = None,
                corridor_m: float = 15.0) -> dict[str, Any]:
    """Score the stack's outputs in ``stack_dir`` against the truth of ``traverse_dir``; writes ``report.json``.

    Returns the report: ``trajectory`` (live, smoothed, gps_only), ``horizon``, ``map`` and the stack's own
    ``summary`` (counts and timings).
    """
    traverse_dir, stack_dir = Path(traverse_dir), Path(stack_dir)
    summary, datum, t_end = _run_summary(stack_dir)
    report = {
        "traverse": str(traverse_dir),
        "stack_out": str(stack_dir),
        "trajectory": _trajectory_scores(traverse_dir, stack_dir),
        "horizon": _horizon_scores(traverse_dir, stack_dir),
        "map": _map_scores(traverse_dir, stack_dir, corridor_m=corridor_m, datum_sigma_m=datum,
                           t_end_s=t_end),
        "summary": summary,
    }
    path = Path(out_path) if out_path is not None else stack_dir / "report.json"
    path.write_text(json.dumps(report, indent=2))
    return report


def _fmt(value: Any, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def report_table(report: dict[str, Any]) -> str:
    """A short plain-text table of the report (what ``arcticnav demo`` prints)."""
    tr, hz, mp = report["trajectory"], report["horizon"], report["map"]
    lines = ["trajectory, horizontal RMS vs truth [m]:"]
    lines += [f"  {name:<10} {_fmt(tr[name]['rms_xy_m'])}" for name in ("live", "smoothed", "gps_only")]
    lines.append(f"horizon: median {_fmt(hz['misclassified_pct_median'])} % misclassified pixels "
                 f"(p95 {_fmt(hz['misclassified_pct_p95'])} %, {hz['frames']} frames)")
    if mp.get("written"):
        lines.append(f"map vs truth [m]  {'RMS':>6} {'+-2std':>6} | {'relief':>6} {'+-2std':>6} {'std':>6} "
                     f"| {'cells':>6}   (datum std {mp['datum_sigma_m']:.1f} m, offset {_fmt(mp['corridor']['bias_m'])} m)")
        for key, label in (("corridor", f"within {mp['corridor_m']:g} m"), ("whole_map", "whole map")):
            e = mp[key]
            lines.append(f"  {label:<15} {_fmt(e['rms_m']):>6} {_fmt(e['coverage_2std'], '.0%'):>6} | "
                         f"{_fmt(e['relief_rms_m']):>6} {_fmt(e['relief_coverage_2std'], '.0%'):>6} "
                         f"{_fmt(e['relief_std_median_m']):>6} | {e['cells']:>6}")
    else:
        lines.append("map: not written (" + str(report["summary"].get("skipped", {}).get("map", "?")) + ")")
    t = report["summary"].get("timings_s", {})
    lines.append("stack timings [s]: " + ", ".join(f"{k.removesuffix('_s')} {v:.1f}" for k, v in t.items()))
    return "\n".join(lines)
