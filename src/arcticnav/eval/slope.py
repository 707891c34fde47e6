"""Accuracy study of the visual slope estimates on the simulator (thesis 3.2.2-3.2.3, issue 6 item 3),
and the ``arcticnav slope`` tool for users' images.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import quat_from_euler
from arcticnav.types import CameraModel, Pose


@dataclass(frozen=True)
class StudyFrame:
    """One simulated frame with the truth the study compares against."""

    rgb: NDArray[np.uint8]  # (H, W, 3)
    ground_mask: NDArray[np.bool_]  # (H, W) truth
    slope_deg: NDArray[np.float32]  # (H, W) image-plane slope truth, NaN off ground
    depth_m: NDArray[np.float32]  # (H, W) z-depth, NaN on sky
    camera: CameraModel
    camera_pose: Pose  # camera_optical in world ENU


def simulate_frames(
    preset: str,
    weather: str,
    n_frames: int,
    *,
    seed: int = 0,
    shadows: bool = False,
    margin_m: float = 80.0,
) -> Iterator[StudyFrame]:
    """Render ``n_frames`` at random positions and headings (thesis 3.2.3) with their ground truth.

    The rover base is placed at the terrain height plus its ride height and let settle for 0.5 s so
    that its roll and pitch follow the terrain.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    from arcticnav.config import CameraConfig, RoverConfig, TextureConfig, weather_preset
    from arcticnav.sim.rover import ride_height_m
    from arcticnav.sim.terrain import generate
    from arcticnav.sim.truth import frame_truth
    from arcticnav.sim.world import Renderer, World

    rng = np.random.default_rng(seed)
    site = generate(preset, seed=seed)
    rover = RoverConfig()
    cam_cfg = CameraConfig()
    wcfg = weather_preset(weather, shadows=True) if shadows else weather_preset(weather)
    xmin, xmax, ymin, ymax = site.drivable.bounds
    world = World(site, weather=wcfg, camera=cam_cfg, rover=rover, textures_cfg=TextureConfig(),
                  start_xy_m=(0.5 * (xmin + xmax), 0.5 * (ymin + ymax)))
    renderer = Renderer(world)
    try:
        for _ in range(n_frames):
            x = rng.uniform(xmin + margin_m, xmax - margin_m)
            y = rng.uniform(ymin + margin_m, ymax - margin_m)
            yaw = rng.uniform(-np.pi, np.pi)
            z = float(site.drivable.elevation(np.array(x), np.array(y))) + ride_height_m(rover) + 0.02
            world.set_base_pose(Pose(np.array([x, y, z]), quat_from_euler(0.0, 0.0, yaw)))
            world.settle(0.5)
            rgb, depth = renderer.render()
            truth = frame_truth(0.0, depth, camera=world.camera, camera_pose=world.camera_pose(),
                                base_pose=world.base_pose(), drivable=site.drivable)
            yield StudyFrame(rgb, truth.ground_mask, truth.slope_deg, truth.depth_m, world.camera,
                             world.camera_pose())
    finally:
        renderer.close()


# ----------------------------------------------------------------------------------------------------
# Analytic test scene: a textured plane rendered in numpy (no simulator)
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlaneRender:
    """A numpy-rendered textured plane and its exact truth."""

    image: NDArray[np.float32]  # (H, W) intensity 0-1
    mask: NDArray[np.bool_]  # (H, W) pixels that see the plane (within max_range_m)
    slope_deg: NDArray[np.float32]  # (H, W) image-plane slope truth, NaN off the plane
    range_m: NDArray[np.float32]  # (H, W) distance camera -> plane point, NaN off the plane
    camera: CameraModel
    camera_orientation_wxyz: NDArray[np.float64]  # optical frame in the world (z up)
    points_m: NDArray[np.float64]  # (H, W, 3) world points (NaN off the plane)


def render_textured_plane(
    roll_rad: float,
    *,
    gradient: tuple[float, float] | None = None,
    camera: CameraModel | None = None,
    camera_roll_rad: float = 0.0,
    camera_pitch_rad: float = np.radians(10.0),
    camera_yaw_rad: float = 0.0,
    height_m: float = 0.4,
    max_range_m: float = 40.0,
    n_waves: int = 400,
    wavelengths_m: tuple[float, float] = (0.01, 0.12),
    noise_std: float = 0.0,
    rng: np.random.Generator | None = None,
) -> PlaneRender:
    """Render an isotropically textured plane through the point ``height_m`` below the camera.

    The plane is the level ground rolled by ``roll_rad`` about the camera's horizontal forward axis
    (rising to the right for roll > 0), or, if ``gradient`` is given, ``z = a x + b y`` in world ENU
    (through the same point). The texture is a sum of ``n_waves`` cosines with isotropic random
    directions and wavelengths log-uniform in ``wavelengths_m``; each is attenuated analytically by a
    Gaussian pixel footprint (sigma 0.5 px) at its local image frequency, so the far field does not alias.
    """
    from arcticnav.geometry import R_BODY_FROM_OPTICAL, quat_to_matrix

    rng = np.random.default_rng(0) if rng is None else rng
    cam = camera or CameraModel.from_fovy(320, 240, 45.0)
    q = quat_from_euler(camera_roll_rad, camera_pitch_rad, camera_yaw_rad)
    r_wc = quat_to_matrix(q) @ R_BODY_FROM_OPTICAL  # world from optical
    from arcticnav.geometry import matrix_to_quat

    u = (np.arange(cam.width_px) - cam.cx_px) / cam.fx_px
    v = (np.arange(cam.height_px) - cam.cy_px) / cam.fy_px
    rays_c = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), axis=-1)
    rays_w = rays_c @ r_wc.T
    up = np.array([0.0, 0.0, 1.0])
    if gradient is None:
        fwd = r_wc[:, 2].copy()
        fwd[2] = 0.0
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, up)
        n = np.cos(roll_rad) * up - np.sin(roll_rad) * right
    else:
        n = np.array([-gradient[0], -gradient[1], 1.0])
        n /= np.linalg.norm(n)
    p0 = np.array([0.0, 0.0, -height_m])  # camera at the origin
    denom = rays_w @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (p0 @ n) / denom
    pts = t[..., None] * rays_w
    dist = t * np.linalg.norm(rays_w, axis=-1)
    mask = (t > 0) & (dist < max_range_m)
    pts[~mask] = np.nan
    # plane coordinates
    e1 = np.cross(n, [0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    s1 = np.nan_to_num((pts - p0) @ e1)
    s2 = np.nan_to_num((pts - p0) @ e2)
    ds1_du, ds1_dv = np.gradient(s1, axis=1), np.gradient(s1, axis=0)
    ds2_du, ds2_dv = np.gradient(s2, axis=1), np.gradient(s2, axis=0)
    lam = np.exp(rng.uniform(np.log(wavelengths_m[0]), np.log(wavelengths_m[1]), n_waves))
    ang = rng.uniform(0, np.pi, n_waves)
    ph = rng.uniform(0, 2 * np.pi, n_waves)
    kx, ky = 2 * np.pi / lam * np.cos(ang), 2 * np.pi / lam * np.sin(ang)
    img = np.zeros(s1.shape, np.float64)
    amp = np.sqrt(lam)  # slightly red spectrum
    a1, a2 = s1[mask], s2[mask]
    du1, dv1, du2, dv2 = ds1_du[mask], ds1_dv[mask], ds2_du[mask], ds2_dv[mask]
    acc = np.zeros(a1.shape, np.float64)
    for i in range(n_waves):
        fu = kx[i] * du1 + ky[i] * du2
        fv = kx[i] * dv1 + ky[i] * dv2
        acc += amp[i] * np.exp(-0.125 * (fu * fu + fv * fv)) * np.cos(kx[i] * a1 + ky[i] * a2 + ph[i])
    img[mask] = acc
    img *= 0.25 / np.sqrt(np.sum(amp**2) / 2)
    img = 0.7 + img
    if noise_std > 0:
        img += rng.normal(0.0, noise_std, img.shape)
    img = np.where(mask, img, 0.9)
    # truth: atan(grad z . r), r = normalize(ray x up)
    grad = -n[:2] / n[2]
    rr = np.stack([rays_w[..., 1], -rays_w[..., 0]], axis=-1)
    rr /= np.linalg.norm(rr, axis=-1, keepdims=True)
    slope = np.degrees(np.arctan(rr @ grad))
    slope[~mask] = np.nan
    dist[~mask] = np.nan
    return PlaneRender(np.clip(img, 0, 1).astype(np.float32), mask, slope.astype(np.float32),
                       dist.astype(np.float32), cam, matrix_to_quat(r_wc), pts)


# ----------------------------------------------------------------------------------------------------
# The accuracy study (thesis 3.2.3)
# ----------------------------------------------------------------------------------------------------

DISTANCE_BANDS_M: tuple[tuple[float, float], ...] = ((0.0, 1.5), (1.5, 5.0), (5.0, 15.0), (15.0, np.inf))

METHODS: tuple[str, ...] = ("dense", "dense_ungated", "dense_unnormalized", "dense_noclahe",
                             "dense_uncorrected", "sparse", "sparse_noclahe", "sparse_hough")


def estimate(method: str, rgb: NDArray, mask: NDArray, camera: CameraModel,
             orientation_wxyz: NDArray) -> NDArray[np.float32]:
    """(H, W) slope field [deg] of one study method (names in :data:`METHODS`).

    ``dense``: the defaults; ``dense_ungated``: without the coherence and plausibility gates;
    ``dense_unnormalized``: cells weighted by their gradient energy (the plain eqs 23-24);
    ``dense_noclahe`` / ``sparse_noclahe``: without CLAHE; ``dense_uncorrected``: the thesis's direct
    reading of the orientation; ``sparse``: per-block structure tensor; ``sparse_hough``: the thesis's
    per-block Hough vote (eqs 21-22)."""
    from arcticnav.vision.slope import dense_slopes, sparse_slopes

    kw = dict(camera=camera, camera_orientation_wxyz=orientation_wxyz)
    if method == "dense":
        return dense_slopes(rgb, mask, **kw).slope_deg
    if method == "dense_ungated":
        return dense_slopes(rgb, mask, min_coherence=0.0, max_slope_deg=np.inf, **kw).slope_deg
    if method == "dense_unnormalized":
        return dense_slopes(rgb, mask, normalize_cells=False, **kw).slope_deg
    if method == "dense_noclahe":
        return dense_slopes(rgb, mask, enhance=False, **kw).slope_deg
    if method == "dense_uncorrected":
        return dense_slopes(rgb, mask, correct=False, **kw).slope_deg
    if method == "sparse":
        return sparse_slopes(rgb, mask, **kw).field_deg
    if method == "sparse_noclahe":
        return sparse_slopes(rgb, mask, enhance=False, **kw).field_deg
    if method == "sparse_hough":
        return sparse_slopes(rgb, mask, method="hough", **kw).field_deg
    raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")


def fit_metrics(estimate_deg: NDArray, truth_deg: NDArray) -> dict[str, float]:
    """Correlation r, best-fit line ``est = a truth + b``, error mean/std, R^2 of that line, count, and
    ``coverage``: the fraction of the pixels with a truth that have an estimate (the metrics are over
    those)."""
    e = np.asarray(estimate_deg, np.float64)
    t = np.asarray(truth_deg, np.float64)
    has_truth = np.isfinite(t)
    ok = np.isfinite(e) & has_truth
    coverage = float(ok.sum() / max(int(has_truth.sum()), 1))
    e, t = e[ok], t[ok]
    if e.size < 10:
        return {"n": int(e.size), "coverage": coverage}
    a, b = np.polyfit(t, e, 1)
    r = float(np.corrcoef(t, e)[0, 1])
    err = e - t
    return {"n": int(e.size), "coverage": coverage, "r": r, "r2": r * r, "fit_slope": float(a),
            "fit_intercept_deg": float(b), "error_mean_deg": float(err.mean()),
            "error_std_deg": float(err.std()), "truth_std_deg": float(t.std())}


def _ray_distance(depth_m: NDArray, camera: CameraModel) -> NDArray[np.float32]:
    u = (np.arange(camera.width_px) - camera.cx_px) / camera.fx_px
    v = (np.arange(camera.height_px) - camera.cy_px) / camera.fy_px
    return (depth_m * np.sqrt(1 + u[None, :] ** 2 + v[:, None] ** 2)).astype(np.float32)


def collect(frames: Iterator[StudyFrame], *, methods: tuple[str, ...] = METHODS, stride: int = 4,
            keep_examples: int = 2) -> tuple[dict[str, NDArray], list[dict]]:
    """Run every method on every frame; return ground-pixel samples on a ``stride`` grid.

    Returns ``({"truth", "dist", "<method>"...: (N,) float32}, examples)`` where examples hold the first
    ``keep_examples`` frames' image, truth and fields for the figures.
    """
    cols: dict[str, list] = {k: [] for k in ("truth", "dist", "flat_range", "coherence", "dense_var")
                             + methods}
    examples: list[dict] = []
    from arcticnav.vision.slope import dense_slopes, flat_ground_range_m, up_in_optical

    for k, f in enumerate(frames):
        mask = f.ground_mask
        if not mask.any():
            continue
        sub = (slice(stride // 2, None, stride), slice(stride // 2, None, stride))
        keep = mask[sub] & np.isfinite(f.slope_deg[sub])
        cols["truth"].append(f.slope_deg[sub][keep])
        cols["dist"].append(_ray_distance(f.depth_m, f.camera)[sub][keep])
        fields = {}
        q = f.camera_pose.orientation_wxyz
        dense = dense_slopes(f.rgb, mask, camera=f.camera, camera_orientation_wxyz=q)
        for mth in methods:
            fld = dense.slope_deg if mth == "dense" else estimate(mth, f.rgb, mask, f.camera, q)
            fields[mth] = fld
            cols[mth].append(fld[sub][keep])
        cols["coherence"].append(dense.coherence[sub][keep])
        cols["dense_var"].append(dense.variance_deg2[sub][keep])
        cols["flat_range"].append(flat_ground_range_m(f.camera, up_in_optical(q))[sub][keep])
        if len(examples) < keep_examples:
            examples.append({"rgb": f.rgb, "truth": f.slope_deg, **fields})
    return {k: np.concatenate(v).astype(np.float32) if v else np.zeros(0, np.float32)
            for k, v in cols.items()}, examples


def band_metrics(samples: dict[str, NDArray], method: str) -> dict[str, object]:
    """Metrics over all ground pixels, the controller's 1.5-15 m range, and each distance band."""
    t, d, e = samples["truth"], samples["dist"], samples[method]
    out: dict[str, object] = {"all": fit_metrics(e, t)}
    ctl = (d >= 1.5) & (d < 15.0)
    out["1.5-15m"] = fit_metrics(e[ctl], t[ctl])
    for lo, hi in DISTANCE_BANDS_M:
        s = (d >= lo) & (d < hi)
        name = f"<{hi:g}m" if lo == 0 else (f">{lo:g}m" if not np.isfinite(hi) else f"{lo:g}-{hi:g}m")
        out[name] = fit_metrics(e[s], t[s])
    return out


def _scatter_figure(samples: dict[str, NDArray], methods: tuple[str, ...], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4.2), squeeze=False)
    t, d = samples["truth"], samples["dist"]
    ctl = (d >= 1.5) & (d < 15.0)
    for ax, mth in zip(axes[0], methods):
        e = samples[mth]
        ok = ctl & np.isfinite(e)
        ax.hexbin(t[ok], e[ok], gridsize=60, bins="log", extent=(-25, 25, -25, 25), cmap="viridis")
        m = fit_metrics(e[ok], t[ok])
        if "r" in m:
            xs = np.array([-25, 25])
            ax.plot(xs, m["fit_slope"] * xs + m["fit_intercept_deg"], "r-", lw=1.5,
                    label=f"fit {m['fit_slope']:.2f}x{m['fit_intercept_deg']:+.2f}")
            ax.plot(xs, xs, "w--", lw=1)
            ax.set_title(f"{mth}: r {m['r']:.3f}, err std {m['error_std_deg']:.2f} deg", fontsize=9)
            ax.legend(loc="upper left", fontsize=8)
        ax.set_xlabel("ground-truth image-plane slope [deg]")
        ax.set_ylabel("estimate [deg]")
        ax.set_xlim(-25, 25)
        ax.set_ylim(-25, 25)
    fig.suptitle(title + " (ground pixels 1.5-15 m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _field_figure(examples: list[tuple[str, dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = ("rgb", "truth", "dense", "sparse")
    fig, axes = plt.subplots(len(examples), len(cols), figsize=(3.6 * len(cols), 2.8 * len(examples)),
                             squeeze=False)
    for row, (name, ex) in zip(axes, examples):
        for ax, c in zip(row, cols):
            ax.imshow(ex["rgb"])
            if c != "rgb":
                im = ax.imshow(ex[c], cmap="coolwarm", vmin=-15, vmax=15, alpha=0.75)
            ax.set_title(f"{name}: {c}", fontsize=8)
            ax.axis("off")
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6, label="image-plane slope [deg]")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_slope_eval(
    out_dir: str | Path,
    *,
    presets: tuple[str, ...] = ("hummocky", "undulating", "cirque"),
    weathers: tuple[str, ...] = ("overcast", "flat_light"),
    n_frames: int = 100,
    shadow_weather: str | None = "clear",
    n_shadow_frames: int = 30,
    seed: int = 0,
    methods: tuple[str, ...] = METHODS,
) -> dict:
    """The accuracy study (issue 6 item 3): metrics.json + scatter and slope-field figures in ``out_dir``.

    ``n_frames`` random frames per preset and weather; plus ``n_shadow_frames`` in ``shadow_weather``
    with cast shadows per preset (no target; reported). Samples are cached per combination as
    ``samples_<preset>_<weather>.npz`` so that an interrupted run resumes.
    """
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    combos = [(p, w, n_frames, False) for p in presets for w in weathers]
    if shadow_weather:
        combos += [(p, shadow_weather + "_shadows", n_shadow_frames, True) for p in presets]
    metrics: dict = {"config": {"presets": presets, "weathers": weathers, "n_frames": n_frames,
                                "shadow_weather": shadow_weather, "n_shadow_frames": n_shadow_frames,
                                "seed": seed, "methods": methods, "pixel_stride": 4},
                     "sites": {}}
    pooled: dict[str, dict[str, list]] = {}
    examples: list[tuple[str, dict]] = []
    for i, (preset, wname, n, shadows) in enumerate(combos):
        cache = out / f"samples_{preset}_{wname}.npz"
        if cache.exists():
            samples = dict(np.load(cache))
        else:
            frames = simulate_frames(preset, wname.replace("_shadows", ""), n, seed=seed + 1000 * i,
                                     shadows=shadows)
            samples, ex = collect(frames, methods=methods, keep_examples=1)
            np.savez_compressed(cache, **samples)
            examples += [(f"{preset}/{wname}", e) for e in ex]
        key = f"{preset}/{wname}"
        metrics["sites"][key] = {m: band_metrics(samples, m) for m in methods}
        group = "shadows" if shadows else "overcast+flat_light"
        for k, v in samples.items():
            pooled.setdefault(group, {}).setdefault(k, []).append(v)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    metrics["pooled"] = {}
    for group, cols in pooled.items():
        samples = {k: np.concatenate(v) for k, v in cols.items()}
        metrics["pooled"][group] = {m: band_metrics(samples, m) for m in methods}
        tag = "shadows" if group == "shadows" else "main"
        _scatter_figure(samples, ("dense", "sparse", "sparse_hough", "dense_uncorrected"),
                        f"slope estimates, {group}",
                        out / f"slope_scatter_{tag}.png")
        if group != "shadows":
            metrics["variance_model"] = _variance_table(samples)
            if "flat_range" in samples:
                metrics["variance_fit"] = fit_variance_model(samples)
                if "sparse" in samples:
                    metrics["sparse_variance_fit"] = fit_range_variance(samples, "sparse")
    if examples:
        _field_figure(examples[:4], out / "slope_fields.png")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def _variance_table(samples: dict[str, NDArray]) -> dict:
    """Dense error std per distance band and coherence tercile (for the variance model)."""
    t, d, e, c = samples["truth"], samples["dist"], samples["dense"], samples["coherence"]
    ok = np.isfinite(e) & np.isfinite(c)
    qs = np.quantile(c[ok], [1 / 3, 2 / 3]).tolist()
    table = {"coherence_terciles": qs, "std_deg": {}}
    edges = [0.0] + qs + [1.0]
    for lo, hi in DISTANCE_BANDS_M:
        row = []
        for k in range(3):
            s = ok & (d >= lo) & (d < hi) & (c >= edges[k]) & (c <= edges[k + 1])
            row.append(float(np.std(e[s] - t[s])) if s.sum() > 50 else None)
        table["std_deg"][f"{lo:g}-{hi:g}m"] = row
    return table


RANGE_BINS_M: tuple[float, ...] = (0.0, 1.5, 3.0, 5.0, 8.0, 15.0, 30.0, 50.0)
COHERENCE_BINS: tuple[float, ...] = (0.4, 0.6, 0.7, 0.8, 0.85, 0.9, 1.0)


def fit_variance_model(samples: dict[str, NDArray], *, ref_coherence: float = 0.8,
                       min_count: int = 200) -> dict:
    """Fit :class:`SlopeVarianceModel` to the dense study errors binned by flat-ground range and coherence.

    Per bin (``RANGE_BINS_M`` x ``COHERENCE_BINS``, the estimator's own range and coherence, gated
    pixels) the error std; the model ``std = (base + per_m r) (ref / c) ** power`` is fitted to the log
    std by least squares weighted by the square root of the bin counts. Returns the fitted constants,
    the table (measured and predicted std per bin) and the z-score spread (error / predicted std) of the
    fitted and of the current default model.
    """
    from scipy.optimize import least_squares

    from arcticnav.vision.slope import DEFAULT_DENSE_VARIANCE, SlopeVarianceModel

    t, e, c = samples["truth"], samples["dense"], samples["coherence"]
    r = np.minimum(np.nan_to_num(samples["flat_range"], nan=50.0), 50.0)
    ok = np.isfinite(e) & np.isfinite(c) & np.isfinite(t)
    err = (e - t)[ok]
    r, c = r[ok], c[ok]
    rows = []
    for i in range(len(RANGE_BINS_M) - 1):
        for k in range(len(COHERENCE_BINS) - 1):
            s = (r >= RANGE_BINS_M[i]) & (r < RANGE_BINS_M[i + 1] + (i == len(RANGE_BINS_M) - 2)) \
                & (c >= COHERENCE_BINS[k]) & (c < COHERENCE_BINS[k + 1] + (k == len(COHERENCE_BINS) - 2))
            if s.sum() >= min_count:
                rows.append((float(np.median(r[s])), float(np.median(c[s])), float(np.std(err[s])),
                             int(s.sum()), RANGE_BINS_M[i], COHERENCE_BINS[k]))
    if len(rows) < 4:
        return {"n_bins": len(rows)}
    rr, cc, sd, nn = (np.array([row[k] for row in rows]) for k in range(4))

    def model(p: NDArray) -> NDArray:
        return (p[0] + p[1] * rr) * (ref_coherence / cc) ** p[2]

    fit = least_squares(lambda p: np.sqrt(nn) * (np.log(model(p)) - np.log(sd)), x0=[1.0, 0.05, 1.0],
                        bounds=([0.05, 0.0, 0.0], [20.0, 2.0, 6.0]))
    fitted = SlopeVarianceModel(base_deg=float(fit.x[0]), per_m_deg=float(fit.x[1]),
                                ref_coherence=ref_coherence, coherence_power=float(fit.x[2]))

    def z_spread(mdl: SlopeVarianceModel) -> dict[str, float]:
        z = err / np.sqrt(mdl.variance_deg2(r, c))
        return {"z_std": float(np.std(z)), "frac_abs_z_below_1": float(np.mean(np.abs(z) < 1)),
                "frac_abs_z_below_2": float(np.mean(np.abs(z) < 2))}

    pred = model(fit.x)
    return {"base_deg": fitted.base_deg, "per_m_deg": fitted.per_m_deg, "ref_coherence": ref_coherence,
            "coherence_power": fitted.coherence_power,
            "bins": [{"range_lo_m": row[4], "coherence_lo": row[5], "median_range_m": row[0],
                      "median_coherence": row[1], "std_deg": row[2], "n": row[3],
                      "model_std_deg": float(p)} for row, p in zip(rows, pred)],
            "fitted": z_spread(fitted), "default": z_spread(DEFAULT_DENSE_VARIANCE)}


def fit_range_variance(samples: dict[str, NDArray], method: str, *, min_count: int = 200) -> dict:
    """Fit ``std = base + per_m * range`` (no coherence term) to a method's errors binned by the
    flat-ground range (``RANGE_BINS_M``), least squares on the bin stds weighted by sqrt(count); for the
    sparse estimate's :class:`SlopeVarianceModel`."""
    t, e = samples["truth"], samples[method]
    r = np.minimum(np.nan_to_num(samples["flat_range"], nan=50.0), 50.0)
    ok = np.isfinite(e) & np.isfinite(t)
    err, r = (e - t)[ok], r[ok]
    rows = []
    for i in range(len(RANGE_BINS_M) - 1):
        s = (r >= RANGE_BINS_M[i]) & (r < RANGE_BINS_M[i + 1] + (i == len(RANGE_BINS_M) - 2))
        if s.sum() >= min_count:
            rows.append((float(np.median(r[s])), float(np.std(err[s])), int(s.sum()), RANGE_BINS_M[i]))
    if len(rows) < 2:
        return {"n_bins": len(rows)}
    rr, sd, nn = (np.array([row[k] for row in rows]) for k in range(3))
    w = np.sqrt(nn)
    a = np.stack([np.ones_like(rr), rr], axis=1) * w[:, None]
    base, per_m = np.linalg.lstsq(a, sd * w, rcond=None)[0]
    return {"base_deg": float(base), "per_m_deg": float(per_m),
            "bins": [{"range_lo_m": row[3], "median_range_m": row[0], "std_deg": row[1], "n": row[2],
                      "model_std_deg": float(base + per_m * row[0])} for row in rows]}


def run_slope_cli(
    images: list[str | Path],
    *,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    roll_deg: float = 0.0,
    pitch_deg: float = 0.0,
    out_dir: str | Path,
) -> list[Path]:
    """``arcticnav slope IMAGE... --fx --fy --cx --cy [--roll-deg --pitch-deg] --out DIR``.

    Per image: ``<stem>_slope.npy`` (float32 image-plane slope [deg], NaN off the ground) and
    ``<stem>_overlay.png``. The ground is the horizon extractor's mask (thesis 3.2.1) given the camera's
    roll and pitch relative to gravity (level by default). Returns the written paths.
    """
    import cv2

    from arcticnav.io.images import read_image
    from arcticnav.vision.horizon import extract_horizon
    from arcticnav.vision.slope import camera_orientation_from_roll_pitch, dense_slopes

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    orientation = camera_orientation_from_roll_pitch(np.radians(roll_deg), np.radians(pitch_deg))
    for path in map(Path, images):
        image = read_image(path)
        h, w = image.shape[:2]
        camera = CameraModel(w, h, fx, fy, cx, cy)
        ground = extract_horizon(image, mode="ground", camera=camera, pose=Pose(np.zeros(3), orientation)).mask
        slope = dense_slopes(image, ground, camera=camera, camera_orientation_wxyz=orientation).slope_deg
        npy, png = out / f"{path.stem}_slope.npy", out / f"{path.stem}_overlay.png"
        np.save(npy, slope.astype(np.float32))
        rgb = image if image.ndim == 3 else np.repeat(image[..., None], 3, axis=-1)
        colour = cv2.applyColorMap(np.clip((np.nan_to_num(slope) + 15.0) / 30.0 * 255.0, 0, 255).astype(np.uint8),
                                   cv2.COLORMAP_COOL)
        valid = np.isfinite(slope)[..., None]
        blend = np.where(valid, 0.45 * rgb[..., ::-1] + 0.55 * colour, rgb[..., ::-1]).astype(np.uint8)
        cv2.imwrite(str(png), blend)
        written += [npy, png]
    return written
