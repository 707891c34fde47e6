"""Simulator speed: camera frames per second (RGB 640x480 + ground truth) and the physics real-time factor.

Goal (issue 2): >= 8 frames/s with ground truth on the 2-core development machine. Reports medians over
repeats; writes JSON. Usage::

    .venv/bin/python benchmarks/sim_speed.py [--world hummocky] [--weather overcast] [--frames 60] [--out out/bench]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from arcticnav.config import SimConfig, weather_preset
from arcticnav.sim.record import load_site
from arcticnav.sim.truth import frame_truth, pixel_rays
from arcticnav.sim.world import Renderer, World


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="hummocky")
    parser.add_argument("--weather", default="overcast")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--physics-seconds", type=float, default=20.0)
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    args = parser.parse_args()
    cfg = SimConfig(world=args.world, weather=args.weather)

    t = time.perf_counter()
    site = load_site(cfg.world, seed=cfg.seed)
    t_site = time.perf_counter() - t
    t = time.perf_counter()
    world = World(
        site, weather=weather_preset(cfg.weather), camera=cfg.camera, rover=cfg.rover,
        textures_cfg=cfg.textures, physics_dt_s=cfg.physics_dt_s,
    )
    world.settle(1.0)
    renderer = Renderer(world)
    t_world = time.perf_counter() - t
    rays = pixel_rays(world.camera)

    # Physics alone: the rover driving a gentle turn.
    world.command(0.6, 0.2)
    steps = int(args.physics_seconds / cfg.physics_dt_s)
    chunk = 500
    rtf = []
    for _ in range(max(1, steps // chunk)):
        t = time.perf_counter()
        world.step(chunk)
        rtf.append(chunk * cfg.physics_dt_s / (time.perf_counter() - t))

    # One camera frame: advance 1/rate s of physics, render RGB + depth, compute the ground truth.
    per_frame = int(round(1.0 / (cfg.camera.rate_hz * cfg.physics_dt_s)))
    render_s, truth_s, total_s = [], [], []
    for _ in range(args.frames):
        world.step(per_frame)
        t1 = time.perf_counter()
        rgb, depth = renderer.render()
        t2 = time.perf_counter()
        frame_truth(
            world.time_s, depth, camera=world.camera, camera_pose=world.camera_pose(),
            base_pose=world.base_pose(), drivable=site.drivable, rays=rays,
        )
        t3 = time.perf_counter()
        render_s.append(t2 - t1)
        truth_s.append(t3 - t2)
        total_s.append(t3 - t1)
    renderer.close()

    result = {
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}",
        "world": cfg.world,
        "weather": cfg.weather,
        "image": [cfg.camera.width_px, cfg.camera.height_px],
        "site_build_s": t_site,
        "world_build_s": t_world,
        "render_ms_median": 1e3 * float(np.median(render_s)),
        "truth_ms_median": 1e3 * float(np.median(truth_s)),
        "frame_ms_median": 1e3 * float(np.median(total_s)),
        "frames_per_s_with_truth": 1.0 / float(np.median(total_s)),
        "physics_real_time_factor_median": float(np.median(rtf)),
        "goal_frames_per_s": 8.0,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sim_speed.json").write_text(json.dumps(result, indent=2))
    for k, v in result.items():
        print(f"{k:34s} {v:.3f}" if isinstance(v, float) else f"{k:34s} {v}")


if __name__ == "__main__":
    main()
