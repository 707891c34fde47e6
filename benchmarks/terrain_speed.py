"""Terrain-map speed benchmark (issue 4, "Must show"): the full thesis-sized problem on this machine.

Problem: 5,000 landmark elevations (synthesised along a 540 m S-shaped traverse, eq 63 variances) and
2 x 14,600 slope observations on a 5 m grid (2.3 deg noise) over a 600 m x 600 m procedural site; the
map is the 360,000-cell 1 m grid, mean and std, length scale 17.7 m.

Measured, each job in a fresh process (peak memory = that process's peak RSS, imports included):

* ``scalable``: fit + grid mean + grid std with the reduced-rank solver, median of ``--repeats``;
* ``exact``: the blocked-Cholesky reference, run once and cached (``--reference``, default
  ``out/terrain_speed/exact_reference_<problem hash>.npz``): grid mean, plus the exact std on a random
  sample of cells; the scalable map is scored against it;
* ``hyperfit``: maximum-likelihood fit of variance, length scale and noise scales on the full data;
* ``tiled`` (``--tiled``): the 1M-observation 10 km x 10 km map on a dask LocalCluster.

Usage::

    .venv/bin/python benchmarks/terrain_speed.py [--out out/terrain_speed] [--repeats 3] [--tiled]

Prints the figures and writes ``results.json`` in ``--out``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

LENGTHSCALE_M = 17.7
VARIANCE_M2 = 50.0
BOUNDS = (-300.0, 300.0, -300.0, 300.0)
RESOLUTION_M = 1.0
N_ELEVATIONS = 5000
N_SLOPE_NODES = 14600
N_STD_CELLS = 400


#: Mean coefficients' prior (TerrainGP.mean_prior_std). The benchmark keeps the fixed least-squares plane
#: (None) so that the cached exact reference (~330 s, 10.5 GB to rebuild) stays valid; the marginalised
#: plane (TerrainGP's default) adds three right-hand sides and a 3 x 3 solve, O(M) per cell.
MEAN_PRIOR_STD: tuple[float, float] | None = None


def build_problem(seed: int = 0):
    """The full problem: (ElevationObs, SlopeObs, SquaredExponential, true terrain)."""
    from arcticnav.eval.terrain import LandmarkSynthesis, s_path, synthesise_observations
    from arcticnav.mapping import SlopeObs, SquaredExponential
    from arcticnav.sim.terrain import generate

    terrain = generate("undulating", seed=seed).drivable
    rng = np.random.default_rng(seed)
    path = s_path(BOUNDS, length_m=540.0)
    obs = synthesise_observations(terrain, path, BOUNDS, rng,
                                  landmarks=LandmarkSynthesis.thesis_density(n_candidates=12000))
    elev = obs.elevations(1.0)
    if len(elev) < N_ELEVATIONS:
        raise RuntimeError(f"only {len(elev)} landmarks pass the selection; raise n_candidates")
    elev = elev.subset(np.sort(rng.choice(len(elev), N_ELEVATIONS, replace=False)))
    g = np.arange(-300.0, 300.0 + 1e-9, 5.0)
    gx, gy = np.meshgrid(g, g)
    nodes = np.column_stack([gx.ravel(), gy.ravel()])[:N_SLOPE_NODES]
    grad = terrain.gradient(nodes[:, 0], nodes[:, 1])
    sigma = np.radians(2.3) / np.cos(np.arctan(grad)) ** 2
    slopes = SlopeObs(nodes, np.tan(np.arctan(grad) + np.radians(2.3) * rng.normal(size=grad.shape)), sigma**2)
    return elev, slopes, SquaredExponential(VARIANCE_M2, LENGTHSCALE_M), terrain


def problem_hash(elev, slopes, kernel) -> str:
    h = hashlib.sha1()
    for a in (elev.xy, elev.z, elev.var, slopes.xy, slopes.dzdxy, slopes.var):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(f"{kernel.variance:.12g},{kernel.lengthscale:.12g},gp-v1".encode())
    return h.hexdigest()[:12]


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


# ------------------------------------------------------------------------------------------------ jobs


def job_scalable(repeats: int, save: str | None) -> dict:
    from arcticnav.mapping import TerrainGP

    elev, slopes, kernel, _ = build_problem()
    times, fit_t = [], []
    grid = None
    gp = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        gp = TerrainGP(kernel, solver="scalable", domain=BOUNDS, mean_prior_std=MEAN_PRIOR_STD).fit(
            elevations=elev, slopes=slopes)
        t1 = time.perf_counter()
        grid = gp.predict_grid(BOUNDS, RESOLUTION_M, return_std=True)
        t2 = time.perf_counter()
        times.append(t2 - t0)
        fit_t.append(t1 - t0)
    if save:
        np.savez(save, mean=grid.mean, std=grid.std)
    return {
        "median_s": statistics.median(times),
        "times_s": times,
        "median_fit_s": statistics.median(fit_t),
        "n_basis": gp.n_basis,
        "basis_per_axis": list(gp._post.basis.n_basis),
        "lml": gp.log_marginal_likelihood(),
        "peak_rss_mb": _peak_rss_mb(),
    }


def job_exact(save: str) -> dict:
    from arcticnav.mapping import TerrainGP
    from arcticnav.mapping.gp import grid_axes

    elev, slopes, kernel, _ = build_problem()
    t0 = time.perf_counter()
    gp = TerrainGP(kernel, solver="exact", mean_prior_std=MEAN_PRIOR_STD).fit(elevations=elev, slopes=slopes)
    t1 = time.perf_counter()
    grid = gp.predict_grid(BOUNDS, RESOLUTION_M, return_std=False)
    t2 = time.perf_counter()
    rng = np.random.default_rng(1)
    x, y = grid_axes(BOUNDS, RESOLUTION_M)
    cells = rng.choice(x.size * y.size, N_STD_CELLS, replace=False)
    ii, jj = np.unravel_index(cells, (y.size, x.size))
    _, std = gp.predict(np.column_stack([x[jj], y[ii]]), return_std=True)
    t3 = time.perf_counter()
    np.savez(save, mean=grid.mean, std_cells=cells, std=std, lml=gp.log_marginal_likelihood(),
             fit_s=t1 - t0, mean_grid_s=t2 - t1, std_cells_s=t3 - t2, peak_rss_mb=_peak_rss_mb())
    return {"fit_s": t1 - t0, "mean_grid_s": t2 - t1, "std_cells_s": t3 - t2, "peak_rss_mb": _peak_rss_mb(),
            "lml": gp.log_marginal_likelihood(), "n_rows": len(elev) + 2 * len(slopes)}


def job_hyperfit(repeats: int) -> dict:
    from arcticnav.mapping.hyperparameters import fit_hyperparameters

    elev, slopes, kernel, _ = build_problem()
    times, res = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fit_hyperparameters(elev, slopes, kernel=_start_kernel(kernel), solver="scalable")
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "times_s": times, "variance_m2": res.kernel.variance,
            "lengthscale_m": res.kernel.lengthscale, "elevation_noise_scale": res.elevation_noise_scale,
            "slope_noise_scale": res.slope_noise_scale, "lml": res.lml, "n_evaluations": res.n_evaluations,
            "peak_rss_mb": _peak_rss_mb()}


def _start_kernel(kernel):
    """Start the fit away from the benchmark kernel: 0.3 x its variance, 1.6 x its length scale."""
    from arcticnav.mapping import SquaredExponential

    return SquaredExponential(kernel.variance * 0.3, kernel.lengthscale * 1.6)


def job_tiled(workers: int, out_dir: str) -> dict:
    from arcticnav.mapping.tiled import benchmark_problem, run_tiled_benchmark

    t0 = time.perf_counter()
    problem = benchmark_problem()
    setup_s = time.perf_counter() - t0
    res = run_tiled_benchmark(problem, n_workers=workers, out_dir=out_dir)
    res["setup_s"] = setup_s
    res["driver_peak_rss_mb"] = _peak_rss_mb()
    return res


def _child(name: str, kwargs: dict, queue) -> None:
    try:
        queue.put(("ok", globals()[f"job_{name}"](**kwargs)))
    except Exception as exc:  # reported, not raised: the other jobs still run
        queue.put(("error", f"{type(exc).__name__}: {exc}"))


def run_job(name: str, **kwargs) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(name, kwargs, queue))
    proc.start()
    status, payload = queue.get()
    proc.join()
    if status != "ok":
        return {"error": payload}
    return payload


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/terrain_speed", help="folder for results.json and the cache")
    ap.add_argument("--reference", default=None, help="exact reference .npz (default: in --out, by problem hash)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-hyperfit", action="store_true")
    ap.add_argument("--skip-scalable", action="store_true", help="only the other jobs (e.g. --tiled)")
    ap.add_argument("--tiled", action="store_true", help="also run the 1M-observation 10 km tiled map")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    elev, slopes, kernel, terrain = build_problem()
    key = problem_hash(elev, slopes, kernel)
    ref_path = Path(args.reference) if args.reference else out / f"exact_reference_{key}.npz"
    results: dict = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0],
                    "numpy": np.__version__, "load_average_start": os.getloadavg()},
        "problem": {"n_elevations": len(elev), "n_slope_nodes": len(slopes), "n_rows": len(elev) + 2 * len(slopes),
                    "grid_cells": 600 * 600, "lengthscale_m": LENGTHSCALE_M, "variance_m2": VARIANCE_M2,
                    "hash": key},
    }
    print(f"problem {key}: {len(elev)} elevations + 2 x {len(slopes)} slopes, 360,000 cells, l = {LENGTHSCALE_M} m")

    if not ref_path.exists():
        print(f"exact reference (once, cached to {ref_path}) ...", flush=True)
        results["exact"] = run_job("exact", save=str(ref_path))
        print(f"  exact: {results['exact']}", flush=True)
    ref = np.load(ref_path)
    results["exact_reference"] = {"path": str(ref_path), "fit_s": float(ref["fit_s"]),
                                  "mean_grid_s": float(ref["mean_grid_s"]),
                                  "std_cells_s": float(ref["std_cells_s"]), "peak_rss_mb": float(ref["peak_rss_mb"]),
                                  "lml": float(ref["lml"])}

    scal_path = out / "scalable_map.npz"
    results["scalable"] = (run_job("scalable", repeats=args.repeats, save=str(scal_path)) if not args.skip_scalable
                           else {"error": "skipped"})
    if "error" not in results["scalable"]:
        sm = np.load(scal_path)
        d = sm["mean"] - ref["mean"]
        std_s = sm["std"].ravel()[ref["std_cells"]]
        results["scalable"].update({
            "mean_rms_vs_exact_m": float(np.sqrt(np.mean(d**2))),
            "mean_max_abs_vs_exact_m": float(np.abs(d).max()),
            "std_rms_vs_exact_m": float(np.sqrt(np.mean((std_s - ref["std"]) ** 2))),
            "std_max_abs_vs_exact_m": float(np.abs(std_s - ref["std"]).max()),
            "lml_exact": float(ref["lml"]),
        })
        x = np.arange(-299.5, 300.0, 1.0)
        xx, yy = np.meshgrid(x, x[::-1])
        truth = terrain.elevation(xx, yy)
        results["scalable"]["rms_vs_truth_m"] = float(np.sqrt(np.mean((sm["mean"] - truth) ** 2)))
    print(f"  scalable: {results['scalable']}", flush=True)

    if not args.skip_hyperfit:
        results["hyperfit"] = run_job("hyperfit", repeats=max(1, min(args.repeats, 3)))
        print(f"  hyperfit: {results['hyperfit']}", flush=True)
    if args.tiled:
        results["tiled"] = run_job("tiled", workers=args.workers, out_dir=str(out / "tiled_map"))
        print(f"  tiled: {results['tiled']}", flush=True)

    (out / "results.json").write_text(json.dumps(results, indent=2))
    results["load_average_end"] = os.getloadavg()
    print(f"wrote {out / 'results.json'}")
    s = results["scalable"]
    if "error" not in s:
        print(f"SUMMARY scalable full map {s['median_s']:.2f} s (median of {args.repeats}), peak "
              f"{s['peak_rss_mb']:.0f} MB, mean RMS vs exact {100 * s['mean_rms_vs_exact_m']:.2f} cm, "
              f"M = {s['n_basis']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
