"""Region-of-interest evaluation (thesis 3.1.5): Figure 24 boxplots, per-site medians, Table 2 timing.

Three parts, all written to ``out_dir/metrics.json`` (plus ``fig24_roi_boxplot.png``):

(a) simulated sites (terrain preset x weather): frames at poses uniformly spaced around a 40 m loop
    (every heading), rendered directly with exact ground truth; every method scored per frame by the
    percentage of misclassified pixels and the mean absolute horizon row error. GMM is trained on
    frames of the *other* sites (leave one site out).
(b) a folder of real labelled photos (``images`` + ``masks``: PNG with 255 = ground / not sky, or
    per-column row text files ``*_NNNN.txt`` with -1 = no boundary), same metrics.
(c) Table 2: each method ``repeats`` times on one 640x480 frame, single-threaded, median ms/frame.

Also :func:`run_horizon_cli`, the body of ``arcticnav horizon IMAGE... --mode --out``.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from arcticnav.io.images import read_image
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.horizon import extract_horizon, mask_from_rows, rows_from_mask
from arcticnav.vision.segment_baselines import GaussianMixtureSegmenter, Segmenter, make_segmenters

DEFAULT_SITES: tuple[tuple[str, str], ...] = (
    ("plateau", "whiteout"),
    ("hummocky", "flat_light"),
    ("undulating", "overcast"),
    ("lake_basin", "clear"),
    ("cirque", "overcast"),
    ("plateau", "flat_light"),
    ("hummocky", "whiteout"),
    ("lake_basin", "overcast"),
)
METHODS = ("AHT", "AHT-S", "RG", "SRM", "GMM", "HL")


# ------------------------------------------------------------------------------------------ metrics


def frame_errors(pred: NDArray[np.bool_], truth: NDArray[np.bool_],
                 truth_rows: NDArray[np.float64] | None = None) -> tuple[float, float]:
    """(percent of misclassified pixels, mean |row error| over columns with a boundary) of one frame."""
    pct = 100.0 * float(np.mean(pred != truth))
    t_rows = rows_from_mask(truth) if truth_rows is None else truth_rows
    p_rows = rows_from_mask(pred)
    ok = np.isfinite(t_rows)
    row = float(np.mean(np.abs(p_rows[ok] - t_rows[ok]))) if ok.any() else float("nan")
    return pct, row


# ------------------------------------------------------------------------------------ simulated data


def _pose_on_terrain(site, x: float, y: float, yaw: float) -> Pose:
    from arcticnav.geometry import matrix_to_quat

    d = site.drivable
    z = float(d.elevation(np.array(x), np.array(y)))
    n = np.asarray(d.normal(np.array(x), np.array(y)), dtype=np.float64).reshape(3)
    f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    f = f - n * (f @ n)
    f /= np.linalg.norm(f)
    return Pose(np.array([x, y, z]) + 0.16 * n, matrix_to_quat(np.column_stack([f, np.cross(n, f), n])))


def render_site_frames(preset: str, weather: str, *, seed: int, n_frames: int, radius_m: float = 40.0
                       ) -> list[tuple[NDArray[np.uint8], NDArray[np.bool_], CameraModel, Pose]]:
    """Render ``n_frames`` frames around a loop of ``radius_m`` on a generated site.

    Returns (image (H, W, 3) uint8, truth ground mask (H, W) bool, camera, camera_optical pose in ENU).
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    from arcticnav.config import CameraConfig, RoverConfig, TextureConfig, weather_preset
    from arcticnav.sim import terrain
    from arcticnav.sim.truth import frame_truth
    from arcticnav.sim.world import Renderer, World

    site = terrain.generate(preset, seed=seed)
    world = World(site, weather=weather_preset(weather), camera=CameraConfig(), rover=RoverConfig(),
                  textures_cfg=TextureConfig())
    renderer = Renderer(world)
    out = []
    try:
        for k in range(n_frames):
            a = 2.0 * np.pi * k / n_frames
            world.set_base_pose(_pose_on_terrain(site, radius_m * np.cos(a), radius_m * np.sin(a), a + np.pi / 2))
            rgb, depth = renderer.render()
            truth = frame_truth(0.0, depth, camera=world.camera, camera_pose=world.camera_pose(),
                                base_pose=world.base_pose(), drivable=site.drivable)
            out.append((rgb, truth.ground_mask, world.camera, world.camera_pose()))
    finally:
        renderer.close()
    return out


def _summary(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return {"median": float("nan"), "q1": float("nan"), "q3": float("nan"), "n": 0}
    return {"median": float(np.median(v)), "q1": float(np.percentile(v, 25)), "q3": float(np.percentile(v, 75)),
            "mean": float(v.mean()), "n": int(len(v))}


def evaluate_simulated(sites=DEFAULT_SITES, *, n_frames: int = 100, seed: int = 11, gmm_frames_per_site: int = 4,
                       progress=print) -> dict:
    """Part (a): every method on every site; GMM trained leave-one-site-out."""
    data = {}
    for preset, weather in sites:
        t0 = time.perf_counter()
        data[f"{preset}/{weather}"] = render_site_frames(preset, weather, seed=seed, n_frames=n_frames)
        progress(f"rendered {preset}/{weather}: {n_frames} frames in {time.perf_counter() - t0:.0f} s")
    rng = np.random.default_rng(seed)
    results: dict = {}
    for name, frames in data.items():
        segs: dict[str, Segmenter] = make_segmenters("ground")
        train = [f for other, fr in data.items() if other != name
                 for f in fr[:: max(1, len(fr) // gmm_frames_per_site)][:gmm_frames_per_site]]
        segs["GMM"] = GaussianMixtureSegmenter(mode="ground").fit([f[0] for f in train], [f[1] for f in train], rng=rng)
        per = {m: {"pct": [], "row": []} for m in METHODS}
        for image, truth, camera, pose in frames:
            for m in METHODS:
                pct, row = frame_errors(segs[m].segment(image, camera=camera, pose=pose), truth)
                per[m]["pct"].append(pct)
                per[m]["row"].append(row)
        results[name] = {m: {"pct_misclassified": _summary(v["pct"]), "row_error_px": _summary(v["row"]),
                             "per_frame_pct": v["pct"]} for m, v in per.items()}
        progress(name + " " + " ".join(f"{m}:{results[name][m]['pct_misclassified']['median']:.2f}" for m in METHODS))
    return results


# ---------------------------------------------------------------------------------------- real data


def _image_id(path: Path) -> str | None:
    nums = re.findall(r"\d+", path.stem)
    return nums[-1].lstrip("0") or "0" if nums else None


def load_labelled_folder(images_dir: str | Path, masks_dir: str | Path, *, mode: str
                         ) -> list[tuple[str, NDArray[np.uint8], NDArray[np.bool_], NDArray[np.float64]]]:
    """Pair photos with labels: ``<stem>.png`` / ``<stem>_mask.png`` masks (255 = ground / not sky) or
    ``*NNNN.txt`` per-column rows (-1 = none), matched by stem, else by the last number in the name.

    Returns (name, RGB image, truth mask (H, W) bool, truth rows (W,) float with NaN where none).
    """
    images_dir, masks_dir = Path(images_dir), Path(masks_dir)
    if not images_dir.is_dir() or not masks_dir.is_dir():
        raise ValueError(f"expected folders of images and masks, got {images_dir} and {masks_dir}")
    labels = {}
    for p in sorted(masks_dir.iterdir()):
        if p.suffix.lower() == ".txt":
            labels.setdefault(("id", _image_id(p)), p)
        elif p.suffix.lower() == ".png":
            labels.setdefault(("stem", p.stem.removesuffix("_mask")), p)
    out = []
    for p in sorted(images_dir.iterdir()):
        if p.suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
            continue
        label = labels.get(("stem", p.stem)) or labels.get(("id", _image_id(p)))
        if label is None:
            continue
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot read image {p}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        if label.suffix.lower() == ".txt":
            rows = np.loadtxt(label, dtype=np.float64).reshape(-1)
            if rows.shape != (w,):
                raise ValueError(f"{label}: expected {w} rows (one per image column), got {rows.shape}")
            rows[rows < 0] = np.nan
            # The labelled skyline pixel is the last sky row's boundary: ground starts one row below it.
            rows = rows + 1.0
            mask = mask_from_rows(np.where(np.isfinite(rows), rows, h), h)
        else:
            m = cv2.imread(str(label), cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != (h, w):
                raise ValueError(f"{label}: expected a {w}x{h} 8-bit mask")
            mask = m > 127
            rows = rows_from_mask(mask)
            rows[~mask.any(axis=0)] = np.nan
        out.append((p.name, rgb, mask, rows))
    if not out:
        raise ValueError(f"no image in {images_dir} has a label in {masks_dir}")
    return out


def evaluate_real(images_dir, masks_dir, *, mode: str = "sky", progress=print) -> dict:
    """Part (b): every method except GMM (no training set of the same kind) on labelled photos."""
    frames = load_labelled_folder(images_dir, masks_dir, mode=mode)
    segs = make_segmenters(mode)
    del segs["GMM"]
    per = {m: {"pct": [], "row": []} for m in segs}
    for _, image, truth, rows in frames:
        for m, s in segs.items():
            pct, row = frame_errors(s.segment(image), truth, rows)
            per[m]["pct"].append(pct)
            per[m]["row"].append(row)
    res = {m: {"pct_misclassified": _summary(v["pct"]), "row_error_px": _summary(v["row"]),
               "per_image_row_px": v["row"]} for m, v in per.items()}
    progress("real " + " ".join(f"{m}:{res[m]['row_error_px']['median']:.1f}px" for m in segs))
    return {"n_images": len(frames), "mode": mode, "methods": res}


# ------------------------------------------------------------------------------------------- timing


def time_methods(image: NDArray[np.uint8], *, repeats: int = 1000, gmm: GaussianMixtureSegmenter | None = None,
                 camera: CameraModel | None = None, pose: Pose | None = None,
                 slow_repeats: int | None = None) -> dict[str, float]:
    """Part (c), Table 2: median ms/frame of each method on ``image``, single-threaded OpenCV.

    ``slow_repeats`` (default ``repeats``) caps the repetitions of SRM and GMM, which take ~0.1 s each.
    """
    cv2.setNumThreads(1)
    segs = make_segmenters("ground")
    if gmm is not None:
        segs["GMM"] = gmm
    else:
        del segs["GMM"]
    out = {}
    for m, s in segs.items():
        n = repeats if m not in ("SRM", "GMM") or slow_repeats is None else slow_repeats
        s.segment(image, camera=camera, pose=pose)  # warm-up (numba compile, caches)
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            s.segment(image, camera=camera, pose=pose)
            ts.append(time.perf_counter() - t)
        out[m] = 1e3 * float(np.median(ts))
    return out


# ------------------------------------------------------------------------------------------ figures


def figure24(results: dict, path: Path) -> None:
    """Thesis Figure 24: per-site boxplots of percent misclassified pixels, one box per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sites = list(results)
    cols = 4
    rows = int(np.ceil(len(sites) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False)
    for ax, site in zip(axes.ravel(), sites):
        ax.boxplot([results[site][m]["per_frame_pct"] for m in METHODS], showfliers=False)
        ax.set_xticks(range(1, len(METHODS) + 1), METHODS, fontsize=8)
        ax.set_title(site, fontsize=9)
        ax.set_ylabel("% misclassified")
        ax.axhline(2.5, color="tab:red", lw=0.6, ls="--")
    for ax in axes.ravel()[len(sites):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def overlay(image: NDArray[np.uint8], rows: NDArray[np.float64], mask: NDArray[np.bool_]) -> NDArray[np.uint8]:
    """RGB overlay: ground tinted green, horizon drawn in red."""
    rgb = image if image.ndim == 3 else np.repeat(image[..., None], 3, axis=2)
    out = rgb.astype(np.float32)
    out[mask] = 0.7 * out[mask] + 0.3 * np.array([0, 200, 0], dtype=np.float32)
    out = out.astype(np.uint8)
    h = rgb.shape[0]
    pts = np.stack([np.arange(len(rows)), np.clip(rows - 0.5, 0, h - 1)], axis=1).round().astype(np.int32)
    cv2.polylines(out, [pts.reshape(-1, 1, 2)], False, (255, 0, 0), max(1, rgb.shape[1] // 400))
    return out


def whiteout_figure(image: NDArray[np.uint8], result, path: Path, truth_rows: NDArray | None = None) -> None:
    """Thesis Figure 22/23 style: candidates coloured by weight, seed segment, final horizon."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    c = result.candidates
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    axes[0].imshow(image)
    axes[0].set_title("white-out frame")
    axes[1].imshow(image, alpha=0.55)
    if len(c.segments):
        w = c.weights["total"] / max(c.weights["total"].max(), 1e-12)
        lc = LineCollection(c.segments.reshape(-1, 2, 2), array=w, cmap="viridis", linewidths=1.5)
        axes[1].add_collection(lc)
        fig.colorbar(lc, ax=axes[1], fraction=0.03, label="W (relative to seed)")
    if c.seed >= 0:
        s = c.segments[c.seed]
        axes[1].plot(s[[0, 2]], s[[1, 3]], color="yellow", lw=4, label="seed segment")
    for k, (p, inf) in enumerate(zip(c.path, c.path_inferred)):
        axes[1].plot(p[[0, 2]], p[[1, 3]], color="tab:blue" if inf else "tab:green", lw=1.8,
                     label=("inferred" if inf else "on candidate") if k < 2 else None)
    if truth_rows is not None:
        axes[1].plot(np.arange(len(truth_rows)), truth_rows - 0.5, "r--", lw=0.8, label="truth")
    axes[1].set_title("HL: candidates by weight, seed, horizon (green on segments, blue inferred)")
    axes[1].legend(loc="lower right", fontsize=7)
    for ax in axes:
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------------------- front ends


def run_horizon_cli(images: list[str | Path], mode: str, out_dir: str | Path) -> list[Path]:
    """``arcticnav horizon IMAGE... --mode ground|sky --out DIR``: ``<stem>_mask.png`` (255 = below the
    horizon) and ``<stem>_overlay.png`` per image, any size, RGB or grey. Returns the written paths.

    Raises ValueError naming an unreadable image (images already done stay written).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for p in map(Path, images):
        image = read_image(p)
        result = extract_horizon(image, mode=mode)
        m, o = out / f"{p.stem}_mask.png", out / f"{p.stem}_overlay.png"
        cv2.imwrite(str(m), result.mask.astype(np.uint8) * 255)
        cv2.imwrite(str(o), cv2.cvtColor(overlay(image, result.rows, result.mask), cv2.COLOR_RGB2BGR))
        written += [m, o]
    return written


def run_roi_eval(out_dir: str | Path, *, images: str | Path | None = None, masks: str | Path | None = None,
                 mode: str = "sky", sites=DEFAULT_SITES, n_frames: int = 100, seed: int = 11,
                 timing_repeats: int = 1000, slow_timing_repeats: int | None = 20, progress=print) -> dict:
    """``arcticnav eval roi``: parts (a) simulated (unless ``sites`` is empty), (b) real when ``images``
    and ``masks`` are given (``mode`` applies to them), (c) timing; writes ``metrics.json`` (after each
    part, so an interrupted run leaves what was done), ``fig24_roi_boxplot.png`` and
    ``roi_whiteout_hl.png``. Returns the metrics dict.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics: dict = {"config": {"sites": [list(s) for s in sites], "n_frames": n_frames, "seed": seed,
                                "timing_repeats": timing_repeats, "slow_timing_repeats": slow_timing_repeats,
                                "real_images": str(images) if images else None, "real_mode": mode}}

    def dump() -> None:
        tmp = out / "metrics.json.tmp"
        tmp.write_text(json.dumps(metrics, indent=1, default=float))
        tmp.replace(out / "metrics.json")

    if sites:
        sim = evaluate_simulated(sites, n_frames=n_frames, seed=seed, progress=progress)
        metrics["simulated"] = sim
        metrics["simulated_median_pct"] = {s: {m: v[m]["pct_misclassified"]["median"] for m in METHODS}
                                           for s, v in sim.items()}
        dump()
        figure24(sim, out / "fig24_roi_boxplot.png")
    if images is not None and masks is not None:
        metrics["real"] = evaluate_real(images, masks, mode=mode, progress=progress)
        dump()
    # Timing (Table 2) on one rendered 640x480 white-out frame, also used for the Figure 22 look-alike.
    frame = render_site_frames("plateau", "whiteout", seed=seed, n_frames=1)[0]
    image, truth, camera, pose = frame
    whiteout_figure(image, extract_horizon(image, camera=camera, pose=pose), out / "roi_whiteout_hl.png",
                    truth_rows=rows_from_mask(truth))
    metrics["timing_ms_per_frame"] = time_methods(image, repeats=timing_repeats, camera=camera, pose=pose,
                                                  slow_repeats=slow_timing_repeats)
    dump()
    return metrics
