"""``arcticnav localize``: the feature front end and the particle filter on one recorded traverse.

Reads only the sensors (never ``/truth``): writes ``trajectory.tum`` (timestamp tx ty tz qx qy qz qw, world
ENU of the traverse; the causal filter, as the rover had it live), ``trajectory_smoothed.tum`` (the
filter's odometric trajectory fused with every fix by :func:`arcticnav.localization.smoother.fuse_gps`:
the better estimate of a recorded log), ``landmarks.csv`` (:mod:`arcticnav.io.trajectory`), ``map.png`` (estimate with 95 %
ellipses, GPS fixes, landmarks coloured by height) and ``summary.json``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from arcticnav.io.bag import open_traverse
from arcticnav.io.trajectory import write_landmarks_csv, write_tum
from arcticnav.localization.traverse import localization_config, localize_frames
from arcticnav.types import LandmarkMap, Trajectory

__all__ = ["localization_config", "map_figure", "run_localize_cli"]  # localization_config: re-exported


def map_figure(path: Path, trajectory: Trajectory, gps_xy_m: np.ndarray, landmarks: LandmarkMap, *,
               ellipse_every: int = 50, title: str = "", smoothed: Trajectory | None = None) -> Path:
    """Top-down map: the estimate with horizontal 95 % ellipses, the GPS fixes, landmarks by height, and
    the smoothed (whole-log) estimate when given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arcticnav.eval.localization import draw_ellipses_95, finish_enu_map

    fig, ax = plt.subplots(figsize=(8, 8))
    if len(landmarks):
        z = landmarks.position_m[:, 2]
        vmin, vmax = np.percentile(z, [2, 98])  # a few badly ranged far landmarks would flatten the scale
        sc = ax.scatter(landmarks.position_m[:, 0], landmarks.position_m[:, 1], c=z, vmin=vmin, vmax=vmax,
                        s=2, cmap="viridis", alpha=0.6, label=f"landmarks ({len(landmarks)})")
        fig.colorbar(sc, ax=ax, shrink=0.7, label="landmark height z [m]")
    if len(gps_xy_m):
        ax.plot(gps_xy_m[:, 0], gps_xy_m[:, 1], ".", color="0.55", ms=3, label="GPS fixes")
    ax.plot(trajectory.position_m[:, 0], trajectory.position_m[:, 1], "-", color="tab:red", lw=1.4,
            label="estimate")
    draw_ellipses_95(ax, trajectory, every=ellipse_every, colour="tab:red")
    if smoothed is not None:
        ax.plot(smoothed.position_m[:, 0], smoothed.position_m[:, 1], "-", color="tab:purple", lw=1.2,
                label="smoothed (whole log)")
    # frame the path and the fixes: far landmarks (hundreds of metres, poorly ranged) would shrink it away
    xy = np.vstack([trajectory.position_m[:, :2], gps_xy_m.reshape(-1, 2)])
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = max(20.0, 0.25 * float(np.max(hi - lo)))
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    return finish_enu_map(fig, ax, path, title or "arcticnav localize: estimate, 95 % ellipses, GPS, landmarks")


def run_localize_cli(traverse_path: Path, out_dir: Path, *, particles: int | None = None,
                     gps_sigma_m: float | None = None, config_file: Path | None = None, seed: int = 0,
                     on_progress: Callable[[float], None] | None = None) -> dict:
    """Localize one traverse and write the outputs; returns the summary written to ``summary.json``.

    The estimation is :func:`arcticnav.localization.traverse.localize_frames` (sensors only); this
    function resolves the configuration and writes the files.
    """
    traverse = open_traverse(traverse_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = localization_config(config_file, particles=particles, gps_sigma_m=gps_sigma_m,
                                 traverse_gps_sigma_m=traverse.gps_sigma_rated_m)
    loc = localize_frames(traverse, config, rng=np.random.default_rng(seed), n_frames=len(traverse),
                          on_progress=on_progress)
    result, smoothed = loc.slam, loc.fusion
    write_tum(out / "trajectory.tum", result.trajectory)
    write_tum(out / "trajectory_smoothed.tum", smoothed.smoothed)
    write_landmarks_csv(out / "landmarks.csv", result.landmarks)
    map_figure(out / "map.png", result.trajectory, loc.gps_xy_m, result.landmarks,
               title=f"{Path(traverse_path).name}: {config.particles} particles", smoothed=smoothed.smoothed)
    ms = np.asarray(result.diagnostics.get("ms_per_frame", []), dtype=float)
    summary = {
        "traverse": str(traverse_path),
        "frames": len(result.trajectory),
        "skipped_frames": traverse.skipped_frames,
        "landmarks": len(result.landmarks),
        "particles": config.particles,
        "gps_sigma_rated_m": config.gps_sigma_rated_m,
        "filter_ms_per_frame_median": float(np.median(ms)) if ms.size else None,
        "compass_frames_fraction": float(np.mean(result.diagnostics["compass"])) if len(result.trajectory) else 0.0,
        "compass_rejected_frames": int(result.diagnostics.get("compass_rejected", 0)),
        "initial_yaw_deg": float(np.degrees(result.diagnostics.get("initial_yaw_rad", float("nan")))),
        "odometry_scale_error_frac": smoothed.scale_error,
        "odometry_yaw_scale_error_frac": smoothed.yaw_scale_error,
        "outputs": ["trajectory.tum", "trajectory_smoothed.tum", "landmarks.csv", "map.png", "summary.json"],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
