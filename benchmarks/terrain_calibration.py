"""Calibration oracle for the terrain maps of ``arcticnav eval terrain`` (issue 4, std coverage target).

For each map of the round-5 Table 7 runs (``out/terrain_v5_{sim,hef,sg}``) and of the 7 further simulated
terrain seeds (``out/terrain_v5_diag/sim_seed<k>``), it rebuilds the map's observation geometry (the eval's
own synthesis, same config and seed; the landmark and slope-node counts are checked against
``metrics.json``), takes the hyperparameters the map was fitted with (``metrics.json``: kernel terms, noise
scales; the plane prior ``(100 m, gradient_rms)`` centred on a zero tilt) and runs
:func:`arcticnav.eval.terrain_calibration.coverage_oracle`: terrain drawn exactly from that model's prior,
observations with the model's noise, the map refitted with the hyperparameters held, coverage and z^2
scored as the eval does (12 m site grid; within the hull a 6 m grid, finer for small hulls: at least 300 cells).

No command line: edit the constants below. Run with ``nice .venv/bin/python benchmarks/terrain_calibration.py``.
Prints tables and writes ``out/terrain_calibration/results.json`` (per-site results are cached in
``out/terrain_calibration/cache/``; delete them to recompute).

Round 7 (the eval's along-path attitude-bias model on, ``out/terrain_v7_*``):
``nice .venv/bin/python benchmarks/terrain_calibration.py v7`` (the 3 reported runs; ``v7 seeds`` adds the simulated
seeds 1-7 of ``out/terrain_v7_diag/sim_att_seed<k>``). The oracle's model then carries the map's ``attitude_bias``
(``MapModel.attitude_bias``) and the geometry the slopes' path design; ``V7_N_DRAWS`` draws per map. Writes
``out/terrain_calibration_v7/results.json`` (caches in ``out/terrain_calibration_v7/cache/``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import resource
import time
from pathlib import Path

import numpy as np

from arcticnav.eval import terrain_calibration as tc
from arcticnav.eval.terrain import LandmarkSynthesis, SlopeSynthesis, TerrainEvalConfig
from arcticnav.mapping.gp import AttitudeBias
from arcticnav.mapping.observations import LandmarkSelection

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "terrain_calibration"
#: (label, eval output directory)
SITES: tuple[tuple[str, str], ...] = (
    ("sim", "out/terrain_v5_sim"),
    ("hef", "out/terrain_v5_hef"),
    ("sg", "out/terrain_v5_sg"),
    *((f"sim_seed{k}", f"out/terrain_v5_diag/sim_seed{k}") for k in range(1, 8)),
)
N_DRAWS = 200
RESOLUTION_M = 12.0
HULL_RESOLUTION_M = 6.0
#: the sites whose first draw is also mapped with the eval's scalable solver (std ratio, mean difference)
CHECK_SCALABLE = ("sim", "hef", "sg")
VARIANTS = (("L", "gp_landmarks"), ("LS", "gp_landmarks_slopes"))
#: oracle kinds in the tables: the two maps under their own model, and the map with slopes under the eval's
#: correlated attitude error (the real map's counterpart is LS in both cases)
KINDS = (*VARIANTS, ("LS_att", "gp_landmarks_slopes"))
#: grid sensitivity: (site, fraction, variant, resolution_m, hull_resolution_m)
GRID_CHECK = ("sim", 0.25, "L", 8.0, 4.0)
#: the hull grid is refined for small hulls so that they have at least this many cells (the 25 % hull is 0.2 % of
#: the site: 16 cells at 6 m, whose coverage can only be 1, 15/16 or below 0.9)
MIN_HULL_CELLS = 300
SEEDS = 8  # the simulated preset's terrain seeds of docs/terrain.md (0-7)
#: round 7: the runs with the attitude-bias model, their draws per map, output folder
V7_SITES: tuple[tuple[str, str], ...] = (("sim", "out/terrain_v7_sim"), ("hef", "out/terrain_v7_hef"),
                                         ("sg", "out/terrain_v7_sg"))
V7_SEED_SITES: tuple[tuple[str, str], ...] = tuple((f"sim_seed{k}", f"out/terrain_v7_diag/sim_att_seed{k}")
                                                   for k in range(1, 8))
V7_N_DRAWS = 100
V7_OUT = ROOT / "out" / "terrain_calibration_v7"


def _tuples(x):
    return tuple(_tuples(v) for v in x) if isinstance(x, list) else x


def load_config(path: Path) -> TerrainEvalConfig:
    """The eval's config.json back into a :class:`TerrainEvalConfig` (fields it no longer has are dropped)."""
    raw = json.loads(path.read_text())
    nested = {"landmarks": LandmarkSynthesis, "slopes": SlopeSynthesis, "selection": LandmarkSelection}
    kw = {}
    names = {f.name for f in dataclasses.fields(TerrainEvalConfig)}
    for key, value in raw.items():
        if key not in names:
            continue
        if key in nested:
            sub = {f.name for f in dataclasses.fields(nested[key])}
            value = nested[key](**{k: _tuples(v) for k, v in value.items() if k in sub})
        else:
            value = _tuples(value)
        kw[key] = value
    return TerrainEvalConfig(**kw)


def load_terrain(cfg: TerrainEvalConfig):
    """The mapped site's true terrain (the eval's ``_load_site``, through the public sim API)."""
    if cfg.dem_path:
        from arcticnav.sim.terrain import load_dem

        return load_dem(cfg.dem_path, center_lat_deg=cfg.dem_center_lat_deg, center_lon_deg=cfg.dem_center_lon_deg,
                        size_m=cfg.site_size_m, cell_m=1.0).drivable
    from arcticnav.sim.terrain import generate

    return generate(cfg.preset, seed=cfg.seed, size_m=cfg.site_size_m, cell_m=1.0).drivable


def hull_resolution_m(hull_area_frac: float, bounds) -> float:
    """HULL_RESOLUTION_M, or finer for a small hull (at least MIN_HULL_CELLS cells, not below 1 m)."""
    area = hull_area_frac * (bounds[1] - bounds[0]) * (bounds[3] - bounds[2])
    return float(min(HULL_RESOLUTION_M, max(1.0, np.sqrt(area / MIN_HULL_CELLS))))


def model_for(row: dict, regional: dict, cfg: TerrainEvalConfig) -> tc.MapModel:
    """The model one map used: its fitted kernel and noise scales, the eval's plane prior."""
    if cfg.mean != "plane" or not cfg.regional_gradient_prior or cfg.mean_prior_std is None:
        raise ValueError("the oracle models the eval's default: a plane with the regional gradient prior")
    kernel = tc.kernel_from_terms([(p["variance_m2"], p["lengthscale_m"]) for p in row["kernel"]])
    grad_std = float(regional.get("gradient_std", regional["gradient_rms"]))
    ab = row.get("attitude_bias")  # round 7: the map's along-path attitude-bias model (None: white slope noise)
    bias = None if ab is None else AttitudeBias(float(ab["sigma"]), float(ab["corr_m"]))
    return tc.MapModel(kernel, float(row["elevation_noise_scale"]), float(row["slope_noise_scale"]),
                       (float(cfg.mean_prior_std[0]), grad_std), attitude_bias=bias)


def _result_dict(res: tc.OracleResult, real: dict, rng: np.random.Generator) -> dict:
    out = {
        "coverage_site": tc.summarise(res.coverage_site),
        "coverage_hull": tc.summarise(res.coverage_hull),
        "coverage_outside": tc.summarise(res.coverage_outside),
        "z2_site_mean": float(np.mean(res.z2_site)),
        "z2_hull_mean": float(np.nanmean(res.z2_hull)),
        "z2_site_q05_q50_q95": [float(v) for v in np.percentile(res.z2_site, [5, 50, 95])],
        "p_mean_of_8_in_band": tc.band_probability_of_group_mean(res.coverage_site, SEEDS, rng),
        "n_site_cells": res.n_site_cells, "n_hull_cells": res.n_hull_cells,
        "n_effective_site": res.n_effective_site,
        "std_site_median_m": res.std_site_median_m, "std_hull_median_m": res.std_hull_median_m,
        "prior_check": res.prior_check,
        "draws_coverage_site": [round(float(v), 5) for v in res.coverage_site],
        "draws_coverage_hull": [round(float(v), 5) for v in res.coverage_hull],
        "draws_z2_site": [round(float(v), 5) for v in res.z2_site],
        "draws_z2_hull": [round(float(v), 5) for v in res.z2_hull],
        "z2_hull_q05_q50_q95": [float(v) for v in np.nanpercentile(res.z2_hull, [5, 50, 95])],
        "real": {"coverage_site": real["coverage_2std"], "coverage_hull": real["coverage_2std_hull"],
                 "coverage_outside": real["coverage_2std_outside_hull"], "z2_site": real["z2_mean"],
                 "z2_hull": real.get("z2_mean_hull"), "median_std_outside_hull_m": real.get("median_std_outside_hull_m")},
    }
    # where the real map falls in the oracle's distribution (mid-rank: ties count half)
    for key, draws in (("coverage_site", res.coverage_site), ("coverage_hull", res.coverage_hull),
                       ("z2_site", res.z2_site), ("z2_hull", res.z2_hull)):
        v = out["real"][key]
        d = np.asarray(draws)[np.isfinite(draws)]
        if v is None:
            out["real"][f"{key}_oracle_rank"] = None
            continue
        out["real"][f"{key}_oracle_rank"] = float(np.mean(d < v) + 0.5 * np.mean(d == v)) if d.size else None
    return out


def run_site(label: str, run_dir: str, *, n_draws: int = N_DRAWS, out: Path = OUT,
             check_scalable: bool | None = None) -> dict:
    """Oracle results of one eval run, cached by its metrics, config and the oracle settings."""
    d = ROOT / run_dir
    metrics_text = (d / "metrics.json").read_text()
    config_text = (d / "config.json").read_text()
    scal = label in CHECK_SCALABLE if check_scalable is None else check_scalable
    key = hashlib.sha1((metrics_text + config_text + f"{n_draws} {RESOLUTION_M} {HULL_RESOLUTION_M} "
                        f"{scal} hull>={MIN_HULL_CELLS}").encode()).hexdigest()[:12]
    cache = out / "cache" / f"{label}_{key}.json"
    if cache.exists():
        return json.loads(cache.read_text())
    metrics, cfg = json.loads(metrics_text), load_config(d / "config.json")
    t0 = time.perf_counter()
    terrain = load_terrain(cfg)
    bounds = tuple(float(v) for v in terrain.bounds)
    geoms = tc.eval_geometries(terrain, cfg)
    regional = metrics["regional_prior"]
    rows = []
    for i, row in enumerate(metrics["table7"]):
        frac = float(row["fraction"])
        geo = geoms[frac]
        counts = {"n_landmarks": [row["n_landmarks"], len(geo.elevation_xy)],
                  "n_slope_nodes": [row["n_slope_nodes"], geo.n_slope_nodes]}
        if any(a != b for a, b in counts.values()):
            raise ValueError(f"{label} {frac}: the resynthesis does not reproduce the eval's observations: {counts}")
        entry = {"fraction": frac, "n_landmarks": len(geo.elevation_xy), "n_slope_nodes": geo.n_slope_nodes,
                 "hull_area_frac": row["hull_area_frac"],
                 "hull_resolution_m": hull_resolution_m(row["hull_area_frac"], bounds)}
        for j, (short, name) in enumerate(VARIANTS):
            model = model_for(row[name], regional, cfg)
            g = geo if short == "LS" else geo.without_slopes()
            seed = [int(hashlib.sha1(label.encode()).hexdigest()[:8], 16), i, j]
            t1 = time.perf_counter()
            res = tc.coverage_oracle(g, model, bounds, np.random.default_rng(seed), n_draws=n_draws,
                                     resolution_m=RESOLUTION_M,
                                     hull_resolution_m=hull_resolution_m(row["hull_area_frac"], bounds),
                                     check_scalable=scal)
            entry[short] = {**_result_dict(res, row[name], np.random.default_rng(seed + [99])),
                            "kernel": row[name]["kernel"], "elevation_noise_scale": model.elevation_noise_scale,
                            "slope_noise_scale": model.slope_noise_scale, "mean_prior_std": model.mean_prior_std,
                            "attitude_bias": None if model.attitude_bias is None or g.n_slope_nodes == 0 else
                            dataclasses.asdict(model.attitude_bias),
                            "seconds": time.perf_counter() - t1}
            print(f"  {label} {int(100 * frac)} % {short}: coverage mean {entry[short]['coverage_site']['mean']:.3f}, "
                  f"P(in band) {entry[short]['coverage_site']['p_in_band']:.2f}, z2 {entry[short]['z2_site_mean']:.2f} "
                  f"({entry[short]['seconds']:.0f} s)", flush=True)
        rows.append(entry)
    result = {"label": label, "run_dir": run_dir, "site": metrics["site"], "bounds_m": list(bounds),
              "regional_prior": {k: regional[k] for k in ("variance_m2", "lengthscale_m", "gradient_rms")},
              "rows": rows, "seconds": time.perf_counter() - t0}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(result, indent=1))
    return result


def run_site_attitude(label: str, run_dir: str, *, n_draws: int = N_DRAWS, out: Path = OUT) -> dict:
    """The maps with slopes again, with the slope errors drawn from the eval's own noise process (the rover's
    correlated attitude tilt plus white sample noise, :func:`tc.attitude_slope_noise`) while the map keeps its
    white-noise model: does the correlated attitude error explain the tight maps with slopes? Cached."""
    d = ROOT / run_dir
    metrics_text, config_text = (d / "metrics.json").read_text(), (d / "config.json").read_text()
    key = hashlib.sha1((metrics_text + config_text + f"att {n_draws} {RESOLUTION_M} {HULL_RESOLUTION_M} hull>={MIN_HULL_CELLS}").encode()
                       ).hexdigest()[:12]
    cache = out / "cache" / f"{label}_{key}_attitude.json"
    if cache.exists():
        return json.loads(cache.read_text())
    metrics, cfg = json.loads(metrics_text), load_config(d / "config.json")
    terrain = load_terrain(cfg)
    bounds = tuple(float(v) for v in terrain.bounds)
    obs, length = tc.eval_observations(terrain, cfg)
    grad = np.asarray(terrain.gradient(obs.slope_xy_m[:, 0], obs.slope_xy_m[:, 1]))
    geoms = tc.eval_geometries(terrain, cfg)
    found = {}
    for i, row in enumerate(metrics["table7"]):
        frac = float(row["fraction"])
        model = model_for(row["gp_landmarks_slopes"], metrics["regional_prior"], cfg)
        seed = [int(hashlib.sha1(label.encode()).hexdigest()[:8], 16), i, 7]
        t1 = time.perf_counter()
        noise = tc.attitude_slope_noise(obs, frac, cfg.slopes, length, n_draws, np.random.default_rng(seed + [1]),
                                        sample_gradient=grad)
        res = tc.coverage_oracle(geoms[frac], model, bounds, np.random.default_rng(seed), n_draws=n_draws,
                                 resolution_m=RESOLUTION_M,
                                 hull_resolution_m=hull_resolution_m(row["hull_area_frac"], bounds), slope_noise=noise)
        e = {**_result_dict(res, row["gp_landmarks_slopes"], np.random.default_rng(seed + [99])),
             "seconds": time.perf_counter() - t1}
        print(f"  {label} {int(100 * frac)} % LS_att: coverage mean {e['coverage_site']['mean']:.3f}, hull "
              f"{e['coverage_hull']['mean']:.3f}, z2 {e['z2_site_mean']:.2f} / hull {e['z2_hull_mean']:.2f} "
              f"({e['seconds']:.0f} s)", flush=True)
        found[str(frac)] = e
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(found, indent=1))
    return found


def grid_check() -> dict:
    """The same oracle on a finer grid for one map: the coverage distribution must not depend on the grid."""
    label, frac, short, res_m, hull_m = GRID_CHECK
    run_dir = dict(SITES)[label]
    d = ROOT / run_dir
    metrics, cfg = json.loads((d / "metrics.json").read_text()), load_config(d / "config.json")
    terrain = load_terrain(cfg)
    geo = tc.eval_geometries(terrain, cfg)[frac]
    row = next(r for r in metrics["table7"] if r["fraction"] == frac)
    model = model_for(row[dict(VARIANTS)[short]], metrics["regional_prior"], cfg)
    g = geo if short == "LS" else geo.without_slopes()
    out = {"site": label, "fraction": frac, "variant": short}
    for r, h in ((RESOLUTION_M, HULL_RESOLUTION_M), (res_m, hull_m)):
        res = tc.coverage_oracle(g, model, tuple(float(v) for v in terrain.bounds), np.random.default_rng(7),
                                 n_draws=N_DRAWS, resolution_m=r, hull_resolution_m=h)
        out[f"{r:g}m"] = {"coverage_site": tc.summarise(res.coverage_site), "z2_site_mean": float(res.z2_site.mean()),
                          "coverage_hull": tc.summarise(res.coverage_hull)}
    return out


def _fmt_cov(s: dict) -> str:
    return f"{s['mean']:.3f} | {s['q05']:.3f} / {s['q25']:.3f} / {s['q50']:.3f} / {s['q75']:.3f} / {s['q95']:.3f} | {s['p_in_band']:.2f}"


def print_tables(results: list[dict]) -> list[str]:
    lines = [("| site | path | map | oracle coverage: mean | q05 / q25 / q50 / q75 / q95 | P(0.9-0.99) | P(mean of 8 in band) "
              "| oracle z2 | n_eff | real coverage (oracle rank) | real z2 | oracle hull coverage: mean, P(in band) | real hull |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for res in results:
        for row in res["rows"]:
            for short, _ in KINDS:
                e = row[short]
                c, h, r = e["coverage_site"], e["coverage_hull"], e["real"]
                lines.append(
                    f"| {res['label']} | {int(100 * row['fraction'])} % | {short} | {_fmt_cov(c)} | "
                    f"{e['p_mean_of_8_in_band']:.2f} | {e['z2_site_mean']:.2f} | {e['n_effective_site']:.0f} | {r['coverage_site']:.3f} "
                    f"({r['coverage_site_oracle_rank']:.2f}) | {r['z2_site']:.2f} | {h['mean']:.3f}, {h['p_in_band']:.2f} | "
                    f"{r['coverage_hull']:.3f} |")
    return lines


def aggregate(results: list[dict], labels: list[str], rng: np.random.Generator, kinds: tuple = KINDS) -> dict:
    """Pooled over maps: the oracle's expected share of maps in the band vs the real maps' share."""
    p, real_in, z2_oracle, z2_real, cov_means, draws = [], [], [], [], [], []
    p_hull, real_hull_in = [], []
    ranks: dict[str, list[float]] = {"z2_site": [], "z2_hull": [], "coverage_site": []}
    for res in results:
        if res["label"] not in labels:
            continue
        for row in res["rows"]:
            for short, _ in VARIANTS:
                e = row[short]
                p.append(e["coverage_site"]["p_in_band"])
                real_in.append(0.9 <= e["real"]["coverage_site"] <= 0.99)
                p_hull.append(e["coverage_hull"]["p_in_band"])
                real_hull_in.append(0.9 <= e["real"]["coverage_hull"] <= 0.99)
                z2_oracle.append(e["z2_site_mean"])
                z2_real.append(e["real"]["z2_site"])
                cov_means.append(e["coverage_site"]["mean"])
                for key, kept in ranks.items():
                    r = e["real"].get(f"{key}_oracle_rank")
                    if r is not None:
                        kept.append(r)
                draws.append(np.asarray(e["draws_coverage_site"]))
    if not p:
        return {}
    # the eval's check (every map of one run in the band), per run, if its maps were independent oracle draws
    per_run = {}
    for res in results:
        if res["label"] in labels:
            ps = [row[short]["coverage_site"]["p_in_band"] for row in res["rows"] for short, _ in VARIANTS]
            per_run[res["label"]] = {"product": float(np.prod(ps)), "min": float(np.min(ps))}
    # the count of in-band maps if every map were one independent oracle draw of its own model
    d = np.stack(draws)  # (maps, draws)
    pick = d[np.arange(d.shape[0])[None, :], rng.integers(0, d.shape[1], (20000, d.shape[0]))]
    counts = ((pick >= 0.9) & (pick <= 0.99)).sum(axis=1)
    n_real = int(np.sum(real_in))
    return {"labels": labels, "n_maps": len(p), "oracle_expected_share_in_band": float(np.mean(p)),
            "oracle_share_in_band_q05_q95": [float(v) for v in np.percentile(counts / len(p), [5, 95])],
            "p_oracle_count_le_real": float(np.mean(counts <= n_real)),
            "real_share_in_band": n_real / len(p), "real_count_in_band": n_real,
            "oracle_expected_hull_share_in_band": float(np.mean(p_hull)),
            "real_hull_share_in_band": float(np.mean(real_hull_in)),
            "oracle_mean_z2": float(np.mean(z2_oracle)), "real_mean_z2": float(np.mean(z2_real)),
            "oracle_mean_coverage": float(np.mean(cov_means)),
            "p_all_maps_of_a_run_in_band": per_run,
            "oracle_pooled_coverage_mean_in_band": bool(0.9 <= float(np.mean(cov_means)) <= 0.99),
            # where the real maps fall in their own oracle's distribution: below its 5 % / within / above 95 %
            "real_rank_counts_below5_within_above95": {
                k: [int(np.sum(np.asarray(v) < 0.05)), int(np.sum((np.asarray(v) >= 0.05) & (np.asarray(v) <= 0.95))),
                    int(np.sum(np.asarray(v) > 0.95))] for k, v in ranks.items()}}


def by_variant(results: list[dict], labels: list[str], kinds: tuple = KINDS) -> dict:
    """Per map kind (L, LS) and region (site, hull): the real maps' mean z^2 against their oracles' and how
    many real maps fall outside their own oracle's 5-95 % range (expected: 5 % each side)."""
    out: dict = {}
    for short, _ in kinds:
        entries = [row[short] for res in results if res["label"] in labels for row in res["rows"]]
        if not entries:
            continue
        item = {"n_maps": len(entries)}
        for region in ("site", "hull"):
            real = np.array([e["real"][f"z2_{region}"] for e in entries], dtype=float)
            draws = [np.asarray(e[f"draws_z2_{region}"], dtype=float) for e in entries]
            draws = [d[np.isfinite(d)] for d in draws]
            o_mean = np.array([d.mean() for d in draws])
            o_var = np.array([d.var() for d in draws])
            # the mean of n independent maps' z^2 under their oracles: its mean and std
            se = float(np.sqrt(o_var.sum()) / len(entries))
            cov_real = np.array([e["real"][f"coverage_{region}"] for e in entries], dtype=float)
            # the mean coverage and z^2 over these maps if each were one draw of its own oracle
            rs = np.random.default_rng(5)
            cdraws = [np.asarray(e[f"draws_coverage_{region}"], dtype=float) for e in entries]
            cdraws = [c[np.isfinite(c)] for c in cdraws]
            pick_c = np.stack([c[rs.integers(0, c.size, 20000)] for c in cdraws]).mean(axis=0)
            pick_z = np.stack([z[rs.integers(0, z.size, 20000)] for z in draws]).mean(axis=0)
            cov_rank = np.array([e["real"][f"coverage_{region}_oracle_rank"] for e in entries], dtype=float)
            z2_rank = np.array([e["real"][f"z2_{region}_oracle_rank"] for e in entries], dtype=float)
            item[region] = {
                "real_mean_z2": float(real.mean()), "oracle_mean_z2": float(o_mean.mean()),
                "oracle_mean_z2_std_of_mean": se, "z_score": float((real.mean() - o_mean.mean()) / se),
                "real_mean_coverage": float(cov_real.mean()),
                "oracle_mean_coverage_q05_q95": [float(v) for v in np.percentile(pick_c, [5, 95])],
                "oracle_mean_z2_q05_q95": [float(v) for v in np.percentile(pick_z, [5, 95])],
                "real_share_in_band": float(np.mean((cov_real >= 0.9) & (cov_real <= 0.99))),
                "oracle_share_in_band": float(np.mean([e[f"coverage_{region}"]["p_in_band"] for e in entries])),
                "coverage_rank_below5_within_above95": [int(np.sum(cov_rank < 0.05)),
                                                        int(np.sum((cov_rank >= 0.05) & (cov_rank <= 0.95))),
                                                        int(np.sum(cov_rank > 0.95))],
                "z2_rank_below5_within_above95": [int(np.sum(z2_rank < 0.05)),
                                                  int(np.sum((z2_rank >= 0.05) & (z2_rank <= 0.95))),
                                                  int(np.sum(z2_rank > 0.95))],
            }
        out[short] = item
    return out


def seed_means(results: list[dict], labels: list[str], kinds: tuple = KINDS) -> dict:
    """The target read as "coverage averaged over the seeds": per path fraction and map kind, the real maps'
    mean over the runs in ``labels`` and the oracle's P(that mean in the band) (independent draws per run)."""
    runs = [r for r in results if r["label"] in labels]
    if not runs:
        return {}
    rng = np.random.default_rng(11)
    out = {}
    for i, row0 in enumerate(runs[0]["rows"]):
        for short, _ in kinds:
            real = [r["rows"][i][short]["real"]["coverage_site"] for r in runs]
            draws = np.stack([np.asarray(r["rows"][i][short]["draws_coverage_site"]) for r in runs])  # (runs, D)
            pick = draws[np.arange(len(runs))[None, :], rng.integers(0, draws.shape[1], (20000, len(runs)))]
            m = pick.mean(axis=1)
            out[f"{int(100 * row0['fraction'])}%_{short}"] = {
                "real_mean": float(np.mean(real)), "real_in_band": bool(0.9 <= np.mean(real) <= 0.99),
                "oracle_mean": float(m.mean()), "oracle_q05_q95": [float(v) for v in np.percentile(m, [5, 95])],
                "oracle_p_in_band": float(np.mean((m >= 0.9) & (m <= 0.99)))}
    return out


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    results = []
    for label, run_dir in SITES:
        if not (ROOT / run_dir / "metrics.json").exists():
            print(f"skip {label}: no {run_dir}/metrics.json")
            continue
        print(f"{label} ({run_dir})", flush=True)
        res = run_site(label, run_dir)
        att = run_site_attitude(label, run_dir)
        for row in res["rows"]:
            row["LS_att"] = att[str(float(row["fraction"]))]
        results.append(res)
    rng = np.random.default_rng(2026)
    sim_labels = ["sim"] + [f"sim_seed{k}" for k in range(1, 8)]
    agg = {"sim_8_seeds": aggregate(results, sim_labels, rng),
           "hef": aggregate(results, ["hef"], rng), "sg": aggregate(results, ["sg"], rng),
           "three_sites": aggregate(results, ["sim", "hef", "sg"], rng)}
    agg["by_variant"] = {"sim_8_seeds": by_variant(results, sim_labels), "hef": by_variant(results, ["hef"]),
                         "sg": by_variant(results, ["sg"])}
    agg["sim_8_seed_means"] = seed_means(results, sim_labels)
    grid = grid_check()
    table = print_tables(results)
    print("\n".join(table))
    print(json.dumps(agg, indent=1))
    print(json.dumps(grid, indent=1))
    summary = {"n_draws": N_DRAWS, "resolution_m": RESOLUTION_M, "hull_resolution_m": HULL_RESOLUTION_M,
               "aggregate": agg, "grid_check": grid, "table_markdown": table, "sites": results,
               "wall_s": time.perf_counter() - t0, "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    (OUT / "results.json").write_text(json.dumps(summary, indent=1))
    print(f"wall {summary['wall_s']:.0f} s, load {load0} -> {summary['loadavg_end']}, peak RSS {summary['peak_rss_mb']:.0f} MB")


def v7_tables(results: list[dict]) -> list[str]:
    """Markdown: per map the oracle's site coverage (mean, quantiles, P(in band)), z^2, n_eff, the real figures
    with their oracle ranks; then within the hull."""
    lines = [("| site | path | map | oracle coverage mean | q05 / q50 / q95 | P(0.9-0.99) | P(mean of 8 in band) | "
              "oracle z² | n_eff | real coverage (rank) | real z² (rank) |"), "|---|---|---|---|---|---|---|---|---|---|---|"]
    hull = [("| site | path | map | oracle hull coverage mean | P(0.9-0.99) | oracle hull z² | real hull coverage (rank) | "
             "real hull z² (rank) |"), "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for row in r["rows"]:
            for short, _ in KINDS:
                e = row[short]
                c, re = e["coverage_site"], e["real"]
                lines.append(f"| {r['label']} | {int(100 * row['fraction'])} % | {short} | {c['mean']:.3f} | {c['q05']:.3f} / "
                             f"{c['q50']:.3f} / {c['q95']:.3f} | {c['p_in_band']:.2f} | {e['p_mean_of_8_in_band']:.2f} | "
                             f"{e['z2_site_mean']:.2f} | {e['n_effective_site']:.0f} | {re['coverage_site']:.3f} "
                             f"({re['coverage_site_oracle_rank']:.2f}) | {re['z2_site']:.2f} ({re['z2_site_oracle_rank']:.2f}) |")
                h = e["coverage_hull"]
                hull.append(f"| {r['label']} | {int(100 * row['fraction'])} % ({row['hull_resolution_m']:.1f} m, "
                            f"{e['n_hull_cells']}) | {short} | {h['mean']:.3f} | {h['p_in_band']:.2f} | {e['z2_hull_mean']:.2f} | "
                            f"{re['coverage_hull']:.3f} ({re['coverage_hull_oracle_rank']:.2f}) | {re['z2_hull']:.2f} "
                            f"({re['z2_hull_oracle_rank']:.2f}) |")
    return lines + [""] + hull


def main_v7(with_seeds: bool) -> None:
    """The oracle for the round-7 maps (attitude-bias model on): the 3 reported runs, optionally the 7 other
    simulated seeds; then the per-kind aggregates and the 8-seed means as for round 5."""
    V7_OUT.mkdir(parents=True, exist_ok=True)
    t0, load0 = time.perf_counter(), os.getloadavg()
    sites = V7_SITES + (V7_SEED_SITES if with_seeds else ())
    results = []
    for label, run_dir in sites:
        if not (ROOT / run_dir / "metrics.json").exists():
            print(f"skip {label}: no {run_dir}/metrics.json")
            continue
        print(f"{label} ({run_dir})", flush=True)
        res = run_site(label, run_dir, n_draws=V7_N_DRAWS, out=V7_OUT, check_scalable=False)
        # the maps with slopes (attitude-bias model on) under the eval's own slope-error process: the
        # synthesis's tilt (Gauss-Markov in angle, 1 m knots) plus 2.3 deg per sample, in tan at the true slopes
        att = run_site_attitude(label, run_dir, n_draws=V7_N_DRAWS, out=V7_OUT)
        for row in res["rows"]:
            row["LS_att"] = att[str(float(row["fraction"]))]
        results.append(res)
    kinds = KINDS
    rng = np.random.default_rng(2026)
    agg = {"hef": aggregate(results, ["hef"], rng, kinds), "sg": aggregate(results, ["sg"], rng, kinds),
           "three_sites": aggregate(results, ["sim", "hef", "sg"], rng, kinds),
           "by_variant": {"hef": by_variant(results, ["hef"], kinds), "sg": by_variant(results, ["sg"], kinds),
                          "sim": by_variant(results, ["sim"], kinds)}}
    sim_labels = ["sim"] + [label for label, _ in V7_SEED_SITES]
    if with_seeds:
        agg["sim_8_seeds"] = aggregate(results, sim_labels, rng, kinds)
        agg["by_variant"]["sim_8_seeds"] = by_variant(results, sim_labels, kinds)
        agg["sim_8_seed_means"] = seed_means(results, sim_labels, kinds)
    table = v7_tables(results)
    print("\n".join(table))
    print(json.dumps(agg, indent=1))
    summary = {"n_draws": V7_N_DRAWS, "resolution_m": RESOLUTION_M, "hull_resolution_m": HULL_RESOLUTION_M,
               "aggregate": agg, "table_markdown": table, "sites": results,
               "wall_s": time.perf_counter() - t0, "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    (V7_OUT / "results.json").write_text(json.dumps(summary, indent=1))
    print(f"wall {summary['wall_s']:.0f} s, load {load0} -> {summary['loadavg_end']}, peak RSS {summary['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    import sys

    if len(sys.argv) > 1 and sys.argv[1] == "v7":
        main_v7(with_seeds="seeds" in sys.argv[2:])
    else:
        main()
