"""Figures of a recorded simulated traverse: a contact sheet with the true horizon, a top-down map,
and a ground-truth panel (mask, slope, depth) for one frame. Reads the traverse from disk only.
"""

from __future__ import annotations

from itertools import islice
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from arcticnav.geometry import hillshade  # noqa: E402
from arcticnav.io import ground_truth, open_traverse  # noqa: E402
from arcticnav.io.geotiff import read_terrain_tif  # noqa: E402


def _pick(n_total: int, n: int) -> set[int]:
    return set(np.linspace(0, n_total - 1, min(n, n_total)).round().astype(int).tolist())


def contact_sheet(traverse_dir: str | Path, out_png: str | Path, *, n: int = 12, cols: int = 4) -> Path:
    """Grid of ``n`` evenly spaced camera frames with the ground-truth horizon drawn in red."""
    traverse = open_traverse(traverse_dir)
    wanted = _pick(len(traverse), n)
    shots = [
        (frame, truth)
        for frame, truth in zip(traverse, ground_truth(traverse_dir), strict=False)
        if frame.index in wanted
    ]
    rows = int(np.ceil(len(shots) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.1 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (frame, truth) in zip(axes.ravel(), shots, strict=False):
        ax.imshow(frame.image)
        rows_px = truth.horizon_rows - 0.5
        ax.plot(np.arange(rows_px.size), rows_px, color="red", lw=1.0)
        ax.set_title(f"t = {frame.t_s:5.1f} s", fontsize=9)
    fig.suptitle(f"{Path(traverse_dir).name}: camera frames, true horizon (red)", fontsize=11)
    fig.tight_layout()
    out = Path(out_png)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def traverse_map(traverse_dir: str | Path, out_png: str | Path, *, margin_m: float = 40.0) -> Path:
    """Top-down map: hillshaded true terrain, true path, GPS fixes with their 1-sigma circles."""
    traverse_dir = Path(traverse_dir)
    terrain = read_terrain_tif(traverse_dir / "terrain.tif")
    truth_xy = np.array([t.base_pose.position_m[:2] for t in ground_truth(traverse_dir)])
    fixes = [f for f in open_traverse(traverse_dir).gps_fixes() if f.valid]
    gps_xy = np.array([f.position_enu_m[:2] for f in fixes]).reshape(-1, 2)
    seen = np.vstack([truth_xy, gps_xy])
    lo, hi = seen.min(axis=0) - margin_m, seen.max(axis=0) + margin_m
    xmin, xmax, ymin, ymax = terrain.bounds
    lo, hi = np.maximum(lo, [xmin, ymin]), np.minimum(hi, [xmax, ymax])
    i0, i1 = np.searchsorted(terrain.xs, [lo[0], hi[0]])
    j0, j1 = np.searchsorted(terrain.ys, [lo[1], hi[1]])
    z = terrain.elevation_m[j0:j1, i0:i1]
    extent = (terrain.xs[i0], terrain.xs[i1 - 1], terrain.ys[j0], terrain.ys[j1 - 1])
    fig, ax = plt.subplots(figsize=(8, 7))
    ax.imshow(hillshade(z, terrain.cell_m), origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1.2)
    contours = ax.contour(
        terrain.xs[i0:i1], terrain.ys[j0:j1], z, levels=12, colors="steelblue", linewidths=0.5, alpha=0.7
    )
    ax.clabel(contours, fontsize=6, fmt="%.1f")
    if len(gps_xy):
        ax.scatter(gps_xy[:, 0], gps_xy[:, 1], s=10, color="orange", label=f"GPS fixes ({len(gps_xy)})", zorder=3)
        sigma = np.sqrt(fixes[0].covariance_enu_m2[0, 0])
        for x, y in gps_xy[:: max(1, len(gps_xy) // 10)]:
            ax.add_patch(plt.Circle((x, y), sigma, fill=False, color="orange", lw=0.5, alpha=0.5))
    ax.plot(truth_xy[:, 0], truth_xy[:, 1], color="crimson", lw=2, label="true path")
    ax.plot(*truth_xy[0], "o", color="crimson")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{traverse_dir.name}: terrain (contours in m), true path and GPS")
    fig.tight_layout()
    out = Path(out_png)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def truth_panel(traverse_dir: str | Path, out_png: str | Path, *, index: int = 0) -> Path:
    """One frame beside its ground truth: ground/sky mask, image-plane slope, depth."""
    traverse = open_traverse(traverse_dir)
    frame = next(islice(iter(traverse), index, None))
    truth = next(islice(ground_truth(traverse_dir), index, None))
    fig, axes = plt.subplots(2, 2, figsize=(11, 8.4))
    axes[0, 0].imshow(frame.image)
    axes[0, 0].set_title("camera")
    classes = np.where(truth.ground_mask, 2, np.where(truth.sky_mask, 0, 1))
    axes[0, 1].imshow(classes, cmap="viridis", vmin=0, vmax=2)
    axes[0, 1].set_title("ground (yellow) / background (teal) / sky (purple)")
    lim = float(np.nanpercentile(np.abs(truth.slope_deg), 99)) if np.any(truth.ground_mask) else 1.0
    im = axes[1, 0].imshow(truth.slope_deg, cmap="RdBu_r", vmin=-lim, vmax=lim)
    fig.colorbar(im, ax=axes[1, 0], label="image-plane slope [deg]")
    axes[1, 0].set_title("slope (+ rises to the right)")
    im = axes[1, 1].imshow(np.log10(truth.depth_m), cmap="magma_r")
    fig.colorbar(im, ax=axes[1, 1], label="log10 depth [m]")
    axes[1, 1].set_title("z-depth")
    for ax in axes.ravel():
        ax.axis("off")
    fig.tight_layout()
    out = Path(out_png)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
