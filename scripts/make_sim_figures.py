"""Regenerate the simulator figures in docs/: a gallery of weather and terrain presets plus a real DEM,
and a ground-truth panel (mask, slope, depth) for one recorded frame.

    .venv/bin/python scripts/make_sim_figures.py [--dem PATH] [--out docs]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from arcticnav.config import SimConfig, weather_preset  # noqa: E402
from arcticnav.eval.sim_figures import truth_panel  # noqa: E402
from arcticnav.sim.record import load_site, record_traverse  # noqa: E402
from arcticnav.sim.terrain import PRESETS  # noqa: E402
from arcticnav.sim.world import Renderer, World  # noqa: E402

DEFAULT_DEM = Path(__file__).resolve().parents[2] / "shared/data/real/dem/oggm/test-files/hef_srtm.tif"


def render_view(world_name: str, weather: str, *, yaw_rad: float, seed: int = 0) -> np.ndarray:
    cfg = SimConfig()
    world = World(
        load_site(world_name, seed=seed), weather=weather_preset(weather), camera=cfg.camera, rover=cfg.rover,
        textures_cfg=cfg.textures, start_yaw_rad=yaw_rad,
    )
    world.settle(0.5)
    renderer = Renderer(world)
    rgb, _ = renderer.render()
    renderer.close()
    return rgb


def gallery(out_png: Path, dem: Path | None) -> Path:
    views = [(p, "overcast", 0.6) for p in PRESETS]
    views += [("lake_basin", w, 0.6) for w in ("clear", "flat_light", "whiteout")]
    if dem is not None and dem.exists():
        views.append((str(dem), "clear", 1.0))
    cols = 3
    rows = int(np.ceil(len(views) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.1 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (world_name, weather, yaw) in zip(axes.ravel(), views, strict=False):
        ax.imshow(render_view(world_name, weather, yaw_rad=yaw))
        label = Path(world_name).name if world_name.endswith(".tif") else world_name
        ax.set_title(f"{label} / {weather}", fontsize=11)
    fig.tight_layout()
    fig.savefig(out_png, dpi=70)
    plt.close(fig)
    return out_png


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dem", type=Path, default=DEFAULT_DEM)
    parser.add_argument("--out", type=Path, default=Path("docs"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    print(gallery(args.out / "sim_gallery.png", args.dem))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = SimConfig(world="hummocky", weather="overcast", seed=2, duration_s=4.0)
        record_traverse(cfg, Path(tmp) / "t", path="straight")
        print(truth_panel(Path(tmp) / "t", args.out / "sim_truth.png", index=10))


if __name__ == "__main__":
    main()
