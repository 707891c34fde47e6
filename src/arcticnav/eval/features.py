"""Feature front-end evaluation (thesis 4.2): Table 4 (raw vs CLAHE), Table 5 (detectors), Figure 41.

For each simulated site (terrain preset x weather) a short straight traverse is recorded once and
cached (camera 5 Hz, 640x480). ``frames_per_site`` consecutive frame pairs from after the start-up
(the rover at cruise speed) are evaluated. Every frame is restricted to the ground below the horizon
found by the stack's own horizon extraction (``extract_horizon(image, mode="ground")``, thesis 3.1: the
background mountains are masked out as in 4.2.1); the truth ground mask is used only to report how
many features landed on the true ground.

* Table 4 -- SIFT at OpenCV's default thresholds, no feature budget, on the raw and on the CLAHE-enhanced
  image: mean features per frame, matches and essential-matrix inliers per frame pair.
* Table 5 -- every detector of :data:`arcticnav.vision.features.DETECTORS` on the enhanced image with a
  common feature budget (``max_features``), plus ms per frame (detection + description, CLAHE included,
  single-threaded OpenCV) and ms per pair (matching + RANSAC).
* The default detector is the one with the most inliers per millisecond, among those that give >= 100
  inliers per frame pair on every site (rates within 20 % of the best are a tie, settled by inliers).
* A Figure 41 look-alike: features of frame 1 ('x') and frame 2 ('o') on frame 1, consistent matches
  green, inconsistent red; raw beside enhanced, for SIFT on faint snow (Table 4) and for the chosen
  detector on the default snow.

Matching is nearest neighbour with Lowe's ratio test (``ratio``, default 0.8) for every configuration;
the essential matrix is estimated by RANSAC (``cv2.findEssentialMat``, 1 px threshold).
"""

from __future__ import annotations

import itertools
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from arcticnav.config import FeatureConfig, SimConfig, TextureConfig
from arcticnav.io.bag import is_complete
from arcticnav.types import CameraModel, FrameTruth
from arcticnav.vision.enhance import clahe, to_gray
from arcticnav.vision.features import DETECTORS, Features, detect_features, essential_inliers, match_features
from arcticnav.vision.horizon import extract_horizon

__all__ = [
    "DEFAULT_SITES",
    "SitePairs",
    "choose_detector",
    "evaluate_config",
    "figure41",
    "inlier_coverage",
    "load_site_pairs",
    "markdown_tables",
    "run_features_eval",
]

#: (terrain preset, weather) of each evaluated site.
DEFAULT_SITES: tuple[tuple[str, str], ...] = (
    ("plateau", "flat_light"),
    ("hummocky", "overcast"),
    ("undulating", "flat_light"),
    ("lake_basin", "overcast"),
    ("cirque", "overcast"),
)
TRAVERSE_DURATION_S = 30.0  #: length of each recorded traverse [s]
START_S = 5.0  #: pairs start after this time, when the rover drives at cruise speed [s]
UNCAPPED = 100_000  #: "no budget" for Table 4 (SIFT at its defaults)
MIN_INLIERS = 100  #: the chosen detector's target: essential-matrix inliers per frame pair on every site
TIE_FRACTION = 0.2  #: detectors within this fraction of the best inliers per ms are a tie (timing noise)
SNOW_SITE_MIN_FRACTION = 0.9  #: a site is "snow-covered" when this fraction of the viewed ground is snow
#: Snow grain contrast of the faint-snow variant: half the simulator default (``TextureConfig``), where
#: raw SIFT finds ~50-100 ground features per frame as on the Mendenhall images (thesis Table 4: 75-509).
FAINT_GRAIN_CONTRAST = 0.11

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class SitePairs:
    """Consecutive frames of one site with their masks.

    Attributes
    ----------
    name : site label ``preset/weather``.
    images : list of (H, W, 3) uint8 RGB, consecutive camera frames (pairs are ``(k, k + 1)``).
    masks : list of (H, W) bool, ground below the horizon found by ``extract_horizon``.
    truth_ground : list of (H, W) bool, simulator truth ground masks (evaluation only).
    camera : intrinsics.
    snow_fraction : fraction of the ground the camera views (1-20 m ahead) that is snow (not ice/water).
    """

    name: str
    images: list[NDArray[np.uint8]]
    masks: list[NDArray[np.bool_]]
    truth_ground: list[NDArray[np.bool_]]
    camera: CameraModel
    snow_fraction: float


# ------------------------------------------------------------------------------------------------ data


def ensure_traverse(world: str, weather: str, cache_dir: Path, *, seed: int,
                    duration_s: float = TRAVERSE_DURATION_S, grain_contrast: float | None = None) -> Path:
    """The cached straight traverse of ``world`` in ``weather``; recorded on first use.

    ``grain_contrast`` overrides the snow grain contrast of the simulator's texture (``TextureConfig``);
    None keeps the simulator default.
    """
    from arcticnav.sim.record import record_traverse

    textures = TextureConfig() if grain_contrast is None else TextureConfig(grain_contrast=grain_contrast)
    tag = "" if grain_contrast is None else f"_g{grain_contrast:.3f}"
    path = Path(cache_dir) / f"{world}_{weather}_s{seed}_{round(duration_s)}s{tag}"
    if not is_complete(path):
        config = SimConfig(world=world, weather=weather, seed=seed, duration_s=duration_s, textures=textures)
        record_traverse(config, path, path="straight", overwrite=True)
    return path


def _snow_fraction(world: str, seed: int, truths: Sequence[FrameTruth]) -> float:
    """Fraction of snow in the ground 1-20 m ahead of the rover, +-5 m to the sides, over ``truths``."""
    from arcticnav.geometry import quat_to_matrix
    from arcticnav.sim.record import load_site
    from arcticnav.sim.terrain import SURFACE_SNOW

    terrain = load_site(world, seed=seed).drivable
    ahead, side = np.meshgrid(np.linspace(1.0, 20.0, 20), np.linspace(-5.0, 5.0, 11))
    classes = []
    for truth in truths:
        r = quat_to_matrix(truth.base_pose.orientation_wxyz)
        fwd, left = r[:2, 0], r[:2, 1]
        xy = truth.base_pose.position_m[:2] + ahead[..., None] * fwd + side[..., None] * left
        classes.append(terrain.surface_at(xy[..., 0], xy[..., 1]).ravel())
    return float(np.mean(np.concatenate(classes) == SURFACE_SNOW))


def load_site_pairs(world: str, weather: str, *, n_pairs: int, cache_dir: Path, seed: int = 0,
                    grain_contrast: float | None = None) -> SitePairs:
    """Record (or reuse) a site's traverse and load ``n_pairs + 1`` consecutive frames from ``START_S``."""
    from arcticnav.io.bag import ground_truth, open_traverse

    path = ensure_traverse(world, weather, cache_dir, seed=seed, grain_contrast=grain_contrast)
    frames, truths = [], []
    for frame, truth in zip(open_traverse(path), ground_truth(path)):
        if abs(frame.t_s - truth.t_s) > 1e-6:
            raise ValueError(f"{path}: truth at t={truth.t_s} s does not match the frame at t={frame.t_s} s")
        if frame.t_s + 1e-9 < START_S:
            continue
        frames.append(frame)
        truths.append(truth)
        if len(frames) == n_pairs + 1:
            break
    if len(frames) < 2:
        raise ValueError(f"{path}: fewer than two frames after {START_S} s")
    images = [f.image for f in frames]
    return SitePairs(
        name=f"{world}/{weather}",
        images=images,
        masks=[extract_horizon(im, mode="ground").mask for im in images],
        truth_ground=[t.ground_mask for t in truths],
        camera=frames[0].camera,
        snow_fraction=_snow_fraction(world, seed, truths),
    )


# ------------------------------------------------------------------------------------------ experiment


def inlier_coverage(points_px: NDArray[np.float64], mask: NDArray[np.bool_], *, cell_px: int = 40) -> float:
    """Percentage of the ground's ``cell_px`` grid cells (at least half ground) holding an inlier.

    Thesis 4.2.1: the essential matrix degenerates when its points come from one image region, so the
    features should cover the visible ground, not only be many.
    """
    h, w = mask.shape
    ny, nx = h // cell_px, w // cell_px
    ground = mask[: ny * cell_px, : nx * cell_px].reshape(ny, cell_px, nx, cell_px).mean(axis=(1, 3)) >= 0.5
    if not ground.any():
        return float("nan")
    occupied = np.zeros((ny, nx), bool)
    if len(points_px):
        cols = np.clip((points_px[:, 0] // cell_px).astype(int), 0, nx - 1)
        rows = np.clip((points_px[:, 1] // cell_px).astype(int), 0, ny - 1)
        occupied[rows, cols] = True
    return 100.0 * float((occupied & ground).sum() / ground.sum())


def evaluate_config(site: SitePairs, config: FeatureConfig) -> dict:
    """Detect on every frame, match each consecutive pair, count essential-matrix inliers.

    Returns per-site means: ``features`` per frame, ``matches`` and ``inliers`` per pair,
    ``min_inliers`` over the pairs, ``detect_ms`` per frame, ``match_ms`` per pair (matching + RANSAC),
    ``inliers_per_ms`` (inliers per pair / (detect_ms + match_ms): one new frame per pair),
    ``detect_ms_best``, ``match_ms_best`` (the fastest frame and pair: on a shared machine the least
    disturbed estimate of the cost) and ``inliers_per_ms_best`` from them,
    ``on_truth_ground_pct`` (features that lie on the true ground), ``inlier_coverage_pct`` (see
    :func:`inlier_coverage`) and the per-pair lists.
    """
    feats: list[Features] = []
    detect_ms, on_ground = [], []
    for image, mask, truth in zip(site.images, site.masks, site.truth_ground):
        t0 = time.perf_counter()
        f = detect_features(image, config, mask)
        detect_ms.append(1e3 * (time.perf_counter() - t0))
        feats.append(f)
        if len(f):
            rc = np.clip(np.rint(f.points_px).astype(int), 0, [image.shape[1] - 1, image.shape[0] - 1])
            on_ground.append(truth[rc[:, 1], rc[:, 0]])
    matches, inliers, match_ms, coverage = [], [], [], []
    for k, (a, b) in enumerate(itertools.pairwise(feats)):
        t0 = time.perf_counter()
        pairs = match_features(a, b, ratio=config.ratio, mutual=config.mutual)
        inl = essential_inliers(a.points_px[pairs[:, 0]], b.points_px[pairs[:, 1]], site.camera,
                                threshold_px=config.ransac_threshold_px)
        match_ms.append(1e3 * (time.perf_counter() - t0))
        matches.append(len(pairs))
        inliers.append(int(inl.sum()))
        coverage.append(inlier_coverage(a.points_px[pairs[inl, 0]], site.masks[k]))
    det, mat = float(np.mean(detect_ms)), float(np.mean(match_ms))
    det_best, mat_best = float(np.min(detect_ms)), float(np.min(match_ms))
    ground = np.concatenate(on_ground) if on_ground else np.zeros(0, bool)
    return {
        "features": float(np.mean([len(f) for f in feats])),
        "matches": float(np.mean(matches)),
        "inliers": float(np.mean(inliers)),
        "min_inliers": int(np.min(inliers)),
        "detect_ms": det,
        "match_ms": mat,
        "inliers_per_ms": float(np.mean(inliers)) / (det + mat),
        "detect_ms_best": det_best,
        "match_ms_best": mat_best,
        "inliers_per_ms_best": float(np.mean(inliers)) / (det_best + mat_best),
        "on_truth_ground_pct": 100.0 * float(ground.mean()) if ground.size else float("nan"),
        "inlier_coverage_pct": float(np.mean(coverage)),
        "per_pair": {"matches": matches, "inliers": inliers},
    }


def choose_detector(table5: dict[str, dict[str, dict]], *, min_inliers: float = MIN_INLIERS,
                    rate_key: str = "inliers_per_ms_best", tie_fraction: float = TIE_FRACTION) -> dict:
    """The detector with the most inliers per ms among those that give ``min_inliers`` per pair on every site.

    Rates are means over the sites. Timings on a shared machine scatter by 10-20 % between runs, so
    the eligible detectors within ``tie_fraction`` of the best rate count as a tie, settled by the most
    inliers per pair (mean over the sites; counts are deterministic). Without an eligible detector the
    one with the most inliers on its worst site is returned.

    ``table5`` maps site -> detector -> :func:`evaluate_config` result; ``rate_key`` names the rate
    (default: from the fastest frame and pair, robust to a busy machine; ``"inliers_per_ms"``: means).
    """
    detectors = list(next(iter(table5.values())))
    worst = {d: min(table5[s][d]["inliers"] for s in table5) for d in detectors}
    mean = {d: float(np.mean([table5[s][d]["inliers"] for s in table5])) for d in detectors}
    rate = {d: float(np.mean([table5[s][d][rate_key] for s in table5])) for d in detectors}
    eligible = [d for d in detectors if worst[d] >= min_inliers]
    tied: list[str] = []
    if eligible:
        best = max(rate[d] for d in eligible)
        tied = [d for d in eligible if rate[d] >= (1.0 - tie_fraction) * best]
        chosen = max(tied, key=lambda d: mean[d])
        why = (f"most inliers per ms ({rate[chosen]:.2f}; within {tie_fraction:.0%} of the best: "
               f"{', '.join(tied)}, settled by inliers per pair) among detectors with >= {min_inliers} "
               "inliers on every site")
    else:
        chosen = max(detectors, key=lambda d: worst[d])
        why = f"no detector reaches {min_inliers} inliers on every site; most inliers on the worst site"
    return {"detector": chosen, "reason": why, "eligible": eligible, "tied": tied,
            "worst_site_inliers": worst, "mean_inliers": mean, "mean_inliers_per_ms": rate}


# ---------------------------------------------------------------------------------------------- figures


def _draw_matches(ax, image: NDArray[np.uint8], a: Features, b: Features, pairs: NDArray[np.intp],
                  inliers: NDArray[np.bool_], title: str, *, max_lines: int, rng: np.random.Generator) -> None:
    ax.imshow(image, cmap="gray", vmin=0, vmax=255)
    ax.plot(a.points_px[:, 0], a.points_px[:, 1], "x", color="tab:orange", ms=2.5, mew=0.6, alpha=0.7)
    ax.plot(b.points_px[:, 0], b.points_px[:, 1], "o", mfc="none", color="tab:cyan", ms=2.5, mew=0.5, alpha=0.7)
    shown = np.arange(len(pairs))
    if len(shown) > max_lines:
        shown = np.sort(rng.choice(shown, size=max_lines, replace=False))
    for k in shown:
        (u1, v1), (u2, v2) = a.points_px[pairs[k, 0]], b.points_px[pairs[k, 1]]
        ax.plot([u1, u2], [v1, v2], "-", color="lime" if inliers[k] else "red", lw=0.8)
    ax.set_title(title, fontsize=8)
    ax.set_axis_off()


def figure41(rows: Sequence[tuple[SitePairs, FeatureConfig]], path: Path, *, pair: int = 0,
             max_lines: int = 250) -> None:
    """Figure 41 look-alike: features of frame 1 (x) and frame 2 (o) on frame 1, matches green when
    consistent with the essential matrix and red otherwise (at most ``max_lines`` drawn).

    One figure row per ``(site, config)``: raw (left) beside CLAHE (right), the config's other settings
    kept; frame 1 is shown as the detector saw it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 4.8 * len(rows)), squeeze=False)
    for (site, config), row_axes in zip(rows, axes):
        img1, img2 = site.images[pair], site.images[pair + 1]
        m1, m2 = site.masks[pair], site.masks[pair + 1]
        for ax, enhance in zip(row_axes, (False, True)):
            cfg = config.model_copy(update={"clahe": enhance})
            a, b = detect_features(img1, cfg, m1), detect_features(img2, cfg, m2)
            pairs = match_features(a, b, ratio=cfg.ratio, mutual=cfg.mutual)
            inl = essential_inliers(a.points_px[pairs[:, 0]], b.points_px[pairs[:, 1]], site.camera,
                                    threshold_px=cfg.ransac_threshold_px)
            gray = to_gray(img1)
            shown = clahe(gray, clip_limit=cfg.clahe_clip_limit, tiles=(cfg.clahe_tiles,) * 2) if enhance else gray
            budget = "" if cfg.max_features >= UNCAPPED else f" (budget {cfg.max_features})"
            title = (f"{site.name}, {cfg.detector.upper()}{budget} {'CLAHE' if enhance else 'raw'}: "
                     f"{len(a)} / {len(b)} features, {len(pairs)} matches, {int(inl.sum())} consistent")
            _draw_matches(ax, shown, a, b, pairs, inl, title, max_lines=max_lines, rng=np.random.default_rng(0))
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _bar_figure(table4: dict, table5: dict, path: Path, *, faint: dict | None = None) -> None:
    """Left: Table 4 inliers raw vs CLAHE per site (and on faint snow); middle: Table 5 inliers per pair;
    right: inliers against ms per frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sites = list(table4)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    x = np.arange(len(sites))
    bars = [(table4, "raw", "raw"), (table4, "clahe", "CLAHE")]
    if faint:
        bars += [(faint, "raw", "raw, faint snow"), (faint, "clahe", "CLAHE, faint snow")]
    w = 0.8 / len(bars)
    for k, (table, key, label) in enumerate(bars):
        values = [table[s][key]["inliers"] if s in table else np.nan for s in sites]
        axes[0].bar(x + (k - len(bars) / 2 + 0.5) * w, np.maximum(values, 0.5), w, label=label)
    axes[0].set_yscale("log")
    axes[0].set_ylim(1, 2e4)
    axes[0].set_xticks(x, [s.replace("/", "\n") for s in sites], fontsize=8)
    axes[0].set_ylabel("essential-matrix inliers per pair")
    axes[0].set_title("Table 4: SIFT (default thresholds), raw vs CLAHE", fontsize=9)
    axes[0].legend(fontsize=7, ncol=2, loc="upper center")
    detectors = list(next(iter(table5.values())))
    width = 0.8 / len(detectors)
    for k, d in enumerate(detectors):
        axes[1].bar(x + (k - len(detectors) / 2 + 0.5) * width, [table5[s][d]["inliers"] for s in sites], width,
                    label=d)
    axes[1].axhline(MIN_INLIERS, color="k", lw=0.8, ls="--")
    axes[1].set_xticks(x, [s.replace("/", "\n") for s in sites], fontsize=8)
    axes[1].set_ylabel("inliers per pair (CLAHE)")
    axes[1].set_title("Table 5: detectors on the enhanced image", fontsize=9)
    axes[1].legend(fontsize=7, ncol=2)
    ms = [np.mean([table5[s][d]["detect_ms"] for s in sites]) for d in detectors]
    inl = [np.mean([table5[s][d]["inliers"] for s in sites]) for d in detectors]
    axes[2].scatter(ms, inl)
    for d, u, v in zip(detectors, ms, inl):
        axes[2].annotate(d, (u, v), fontsize=8, xytext=(3, 3), textcoords="offset points")
    axes[2].set_xlabel("detection + description [ms / frame, 1 thread]")
    axes[2].set_ylabel("mean inliers per pair")
    axes[2].set_title("inliers vs time", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------- tables


def markdown_tables(metrics: dict) -> str:
    """Tables 4 and 5 of a :func:`run_features_eval` result as Markdown (the docs page pastes them)."""
    lines = [("Table 4: SIFT at OpenCV's default thresholds, no budget, ground below the horizon; means per frame "
              "(features) and per consecutive-frame pair (matches, inliers)."), "",
             "| site | snow fraction | image | features | matches | inliers | ms/frame | inlier gain |",
             "|---|---|---|---|---|---|---|---|"]
    for title, key in (("default snow texture", "table4"), ("faint snow", "table4_faint_snow")):
        table = metrics.get(key) or {}
        if not table:
            continue
        lines.append(f"| *{title}* | | | | | | | |")
        for site, row in table.items():
            for image in ("raw", "clahe"):
                r = row[image]
                gain = f"{row['gain']['inliers']:.1f}x" if image == "clahe" else ""
                lines.append(f"| {site} | {metrics['snow_fraction'].get(site, float('nan')):.2f} | {image} | "
                             f"{r['features']:.0f} | {r['matches']:.0f} | {r['inliers']:.0f} | "
                             f"{r['detect_ms']:.0f} | {gain} |")
    lines += ["", (f"Table 5: detectors on the CLAHE image, budget {metrics['config']['max_features']} features; "
                   "ms/frame = detection + description (1 thread), ms/pair = matching + RANSAC: mean (fastest)."), "",
              ("| site | detector | features | matches | inliers | min inliers | coverage % | ms/frame (best) "
               "| ms/pair (best) | inliers/ms (best) |"), "|---|---|---|---|---|---|---|---|---|---|"]
    for site, row in metrics.get("table5", {}).items():
        for det, r in row.items():
            lines.append(f"| {site} | {det} | {r['features']:.0f} | {r['matches']:.0f} | {r['inliers']:.0f} | "
                         f"{r['min_inliers']} | {r['inlier_coverage_pct']:.0f} | {r['detect_ms']:.0f} "
                         f"({r['detect_ms_best']:.0f}) | {r['match_ms']:.0f} ({r['match_ms_best']:.0f}) | "
                         f"{r['inliers_per_ms']:.2f} ({r['inliers_per_ms_best']:.2f}) |")
    if "choice" in metrics:
        c = metrics["choice"]
        lines += ["", f"Chosen detector: **{c['detector']}** ({c['reason']}).", "",
                  "| detector | worst-site inliers | inliers/ms (from the fastest frame and pair, mean over sites) |",
                  "|---|---|---|"]
        for det in c["mean_inliers_per_ms"]:
            lines.append(f"| {det} | {c['worst_site_inliers'][det]:.0f} | {c['mean_inliers_per_ms'][det]:.2f} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------ entry


def _strip(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "per_pair"}


def _table4_row(site: SitePairs, configs: dict[str, FeatureConfig]) -> dict:
    """Table 4 entries (raw, clahe) of one site and the CLAHE gains (clahe / raw)."""
    row = {key: evaluate_config(site, cfg) for key, cfg in configs.items()}
    row["gain"] = {k: row["clahe"][k] / max(row["raw"][k], 1e-9) for k in ("features", "matches", "inliers")}
    return row


def _public(table: dict) -> dict:
    return {s: {k: v if k == "gain" else _strip(v) for k, v in t.items()} for s, t in table.items()}


def _gains(table4: dict, snow_sites: list[str]) -> dict[str, float]:
    return {s: table4[s]["gain"]["inliers"] for s in snow_sites if s in table4}


def run_features_eval(
    out_dir: Path,
    *,
    sites: Sequence[tuple[str, str]] = DEFAULT_SITES,
    frames_per_site: int = 15,
    seed: int = 0,
    on_progress: Progress | None = None,
    max_features: int = 1000,
    detectors: Sequence[str] = DETECTORS,
    base_config: FeatureConfig | None = None,
    cache_dir: Path | None = None,
    figure_site: int = 0,
    faint_grain_contrast: float | None = FAINT_GRAIN_CONTRAST,
) -> dict:
    """``arcticnav eval features``: Tables 4 and 5 and Figure 41 on simulated sites.

    Parameters
    ----------
    out_dir : receives ``metrics.json``, ``tables.md``, ``features_fig41.png`` and ``features_tables.png``.
    sites : (terrain preset, weather) pairs.
    frames_per_site : consecutive frame pairs evaluated per site (``frames_per_site + 1`` frames).
    seed : simulation seed of the recorded traverses.
    on_progress : called with (fraction done in [0, 1], message).
    max_features : Table 5 feature budget per frame (Table 4 has none).
    detectors : Table 5 detectors.
    base_config : matching / RANSAC / CLAHE settings (default ``FeatureConfig()``).
    cache_dir : where traverses are recorded once (default ``out/features_traverses``).
    figure_site : index into ``sites`` of the Figure 41 site.
    faint_grain_contrast : Table 4 is repeated on traverses re-rendered with this snow grain contrast
        (``TextureConfig.grain_contrast``; see :data:`FAINT_GRAIN_CONTRAST`); None skips it.

    Returns
    -------
    The metrics dict also written to ``metrics.json``.
    """
    if frames_per_site < 1:
        raise ValueError(f"frames_per_site must be >= 1, got {frames_per_site}")
    if not sites:
        raise ValueError("no sites to evaluate")
    unknown = [d for d in detectors if d not in DETECTORS]
    if unknown or not detectors:
        raise ValueError(f"unknown detectors {unknown}; expected some of {list(DETECTORS)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache_dir) if cache_dir is not None else Path("out") / "features_traverses"
    base = base_config if base_config is not None else FeatureConfig()
    report = on_progress or (lambda fraction, message: None)
    raw_cfg = base.model_copy(update={"detector": "sift", "clahe": False, "max_features": UNCAPPED})
    t4_cfgs = {"raw": raw_cfg, "clahe": raw_cfg.model_copy(update={"clahe": True})}
    t5_cfgs = {d: base.model_copy(update={"detector": d, "clahe": True, "max_features": max_features})
               for d in detectors}
    metrics: dict = {
        "config": {
            "sites": [list(s) for s in sites], "frames_per_site": frames_per_site, "seed": seed,
            "traverse_duration_s": TRAVERSE_DURATION_S, "start_s": START_S, "max_features": max_features,
            "faint_grain_contrast": faint_grain_contrast,
            "table4": {k: c.model_dump() for k, c in t4_cfgs.items()},
            "table5": {k: c.model_dump() for k, c in t5_cfgs.items()},
            "opencv": cv2.__version__, "opencv_threads": 1,
            "surf": "absent: patented, not in the PyPI OpenCV wheels",
            "descriptors": {"gftt": "ORB rBRIEF (upright)", "harris": "ORB rBRIEF (upright)",
                            "mser": "SIFT (upright, region diameter)"},
        },
        "load_average_start": list(os.getloadavg()),
    }

    def dump() -> None:
        tmp = out / "metrics.json.tmp"
        tmp.write_text(json.dumps(metrics, indent=1, default=float))
        tmp.replace(out / "metrics.json")

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        table4: dict[str, dict] = {}
        table4_faint: dict[str, dict] = {}
        table5: dict[str, dict] = {}
        snow: dict[str, float] = {}
        loaded: list[SitePairs] = []
        loaded_faint: list[SitePairs] = []
        steps = len(sites) * (1 + len(t5_cfgs) + (2 if faint_grain_contrast is not None else 1))
        done = 0
        for world, weather in sites:
            report(done / steps, f"{world}/{weather}: loading (recording on first use)")
            site = load_site_pairs(world, weather, n_pairs=frames_per_site, cache_dir=cache, seed=seed)
            loaded.append(site)
            snow[site.name] = site.snow_fraction
            done += 1
            report(done / steps, f"{site.name}: Table 4")
            table4[site.name] = _table4_row(site, t4_cfgs)
            done += 1
            table5[site.name] = {}
            for key, cfg in t5_cfgs.items():
                report(done / steps, f"{site.name}: Table 5 {key}")
                table5[site.name][key] = evaluate_config(site, cfg)
                done += 1
            if faint_grain_contrast is not None:
                report(done / steps, f"{site.name}: Table 4, faint snow (recording on first use)")
                faint = load_site_pairs(world, weather, n_pairs=frames_per_site, cache_dir=cache, seed=seed,
                                        grain_contrast=faint_grain_contrast)
                loaded_faint.append(faint)
                table4_faint[site.name] = _table4_row(faint, t4_cfgs)
                done += 1
            metrics["table4"] = _public(table4)
            metrics["table4_faint_snow"] = _public(table4_faint)
            metrics["table5"] = {s: {d: _strip(v) for d, v in t.items()} for s, t in table5.items()}
            metrics["per_pair"] = {
                s: {"table4": {k: table4[s][k]["per_pair"] for k in t4_cfgs},
                    "table5": {d: table5[s][d]["per_pair"] for d in t5_cfgs}} for s in table4
            }
            dump()
        snow_sites = [s for s, f in snow.items() if f >= SNOW_SITE_MIN_FRACTION]
        metrics["snow_fraction"] = snow
        metrics["snow_sites"] = snow_sites
        gains, faint_gains = _gains(table4, snow_sites), _gains(table4_faint, snow_sites)
        metrics["clahe_inlier_gain_snow_sites"] = gains
        metrics["clahe_inlier_gain_snow_sites_faint_snow"] = faint_gains
        metrics["choice"] = choose_detector(table5)
        chosen = metrics["choice"]["detector"]
        metrics["chosen_min_site_inliers"] = min(table5[s][chosen]["inliers"] for s in table5)
        metrics["chosen_min_pair_inliers"] = min(table5[s][chosen]["min_inliers"] for s in table5)
        metrics["targets"] = {
            "clahe_gain_ge_5x_on_snow_sites": bool(gains) and min(gains.values()) >= 5.0,
            "clahe_gain_ge_5x_on_snow_sites_faint_snow": bool(faint_gains) and min(faint_gains.values()) >= 5.0,
            "chosen_ge_100_inliers_every_site": metrics["chosen_min_site_inliers"] >= MIN_INLIERS,
        }
        metrics["load_average_end"] = list(os.getloadavg())
        dump()
        (out / "tables.md").write_text(markdown_tables(metrics))
        report(1.0, "figures")
        k = min(max(figure_site, 0), len(loaded) - 1)
        rows = [(loaded_faint[k], t4_cfgs["raw"])] if loaded_faint else []
        figure41(rows + [(loaded[k], t5_cfgs[chosen])], out / "features_fig41.png")
        _bar_figure(table4, table5, out / "features_tables.png", faint=table4_faint)
    finally:
        cv2.setNumThreads(threads)
    return metrics
