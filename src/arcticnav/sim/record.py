"""Record a simulated traverse: drive the rover along a path, sample every sensor, write the bag.

Sensor timing follows the physics clock: every sensor fires on a whole number of physics steps
(camera 5 Hz, GPS 1 Hz, odometry 20 Hz, IMU 50 Hz by default). The accelerometer is averaged over its
sample period, as a real sensor's anti-alias filter would, so contact chatter does not alias into it.
Time 0 is the moment recording starts, after the rover has settled on the terrain.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from arcticnav.config import SimConfig, save_yaml, weather_preset
from arcticnav.geometry import path_distance, quat_to_euler
from arcticnav.io.bag import TraverseWriter
from arcticnav.io.geotiff import write_terrain_tif
from arcticnav.sim.paths import PATH_KINDS, PurePursuit, make_path
from arcticnav.sim.rover import ride_height_m
from arcticnav.sim.sensors import Accelerometer, GpsSimulator, OdometrySimulator
from arcticnav.sim.terrain import PRESETS, Site, generate, load_dem
from arcticnav.sim.truth import frame_truth, pixel_rays
from arcticnav.sim.world import Renderer, World
from arcticnav.types import VelocityCommand

#: Absolute time of t = 0 in recorded bags: 2009-05-15 18:00 UTC (the thesis's Mendenhall field trial).
START_NS = 1_242_410_400_000_000_000
CONTROL_RATE_HZ = 20.0


@dataclass(frozen=True)
class RecordSummary:
    """What a recording produced."""

    out_dir: Path
    frames: int
    gps_fixes: int
    duration_s: float
    distance_m: float
    path_xy_m: NDArray[np.float64]
    trajectory_xyz_m: NDArray[np.float64]  # (frames, 3) true base positions at the frame times


def load_site(
    world: str, *, seed: int, center_lat_deg: float | None = None, center_lon_deg: float | None = None
) -> Site:
    """A terrain preset by name, or a GeoTIFF DEM by path (centred on the given point, else its centre)."""
    if world in PRESETS:
        return generate(world, seed=seed)
    if world.lower().endswith((".tif", ".tiff")) or Path(world).exists():
        return load_dem(world, center_lat_deg=center_lat_deg, center_lon_deg=center_lon_deg)
    raise ValueError(f"unknown world {world!r}; expected a preset in {list(PRESETS)} or a GeoTIFF DEM path")


def _check_writable(out: Path) -> None:
    """Fail before any simulation work if ``out`` cannot be created or written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"cannot write to output directory {out}: {exc.strerror or exc}") from exc


def _steps(rate_hz: float, dt_s: float) -> int:
    return max(1, int(round(1.0 / (rate_hz * dt_s))))


def record_traverse(
    config: SimConfig,
    out_dir: str | Path,
    *,
    path: str = "switchback",
    overwrite: bool = False,
    progress: Callable[[float], None] | None = None,
    site: Site | None = None,
    shadows: bool = False,
) -> RecordSummary:
    """Simulate ``config.duration_s`` seconds of driving along ``path`` and record it to ``out_dir``.

    Writes ``out_dir/bag`` (ROS 2 bag, MCAP), ``terrain.tif``, ``traverse.yaml`` and ``config.yaml``.
    ``progress`` is called with the completed fraction. ``site`` overrides ``config.world``;
    ``shadows`` turns on cast shadows whatever the weather preset says.
    """
    if config.duration_s <= 0:
        raise ValueError(f"duration must be positive, got {config.duration_s} s")
    out = Path(out_dir)
    _check_writable(out)
    weather = weather_preset(config.weather, **({"shadows": True} if shadows else {}))
    site = site if site is not None else load_site(config.world, seed=config.seed)
    rng = np.random.default_rng(config.seed)
    heading = float(rng.uniform(-np.pi, np.pi))
    start = np.zeros(2)
    path_xy = make_path(path, config.cruise_speed_mps * config.duration_s * 1.1, start_xy_m=start, heading_rad=heading)
    if path not in PATH_KINDS:
        start = path_xy[0]
        heading = float(np.arctan2(*(path_xy[1] - path_xy[0])[::-1]))
    outside = ~site.drivable.contains(path_xy[:, 0], path_xy[:, 1], margin_m=5.0)
    if np.any(outside):
        raise ValueError(f"path leaves the drivable terrain at {path_xy[np.argmax(outside)].round(1).tolist()} m")

    world = World(
        site, weather=weather, camera=config.camera, rover=config.rover, textures_cfg=config.textures,
        start_xy_m=start, start_yaw_rad=heading, physics_dt_s=config.physics_dt_s,
    )
    world.settle(1.0)
    t0 = world.time_s
    renderer = Renderer(world)
    rays = pixel_rays(world.camera)
    follower = PurePursuit(path_xy, config.cruise_speed_mps, max_yaw_rate_radps=config.rover.max_yaw_rate_radps)
    gps = GpsSimulator(config.gps, site.drivable.origin, np.random.default_rng([config.seed, 1]))
    base0 = world.base_pose()
    odometry_config = config.odometry
    if odometry_config.effective_track_m is None:  # encoders and drive agree on the tread separation
        odometry_config = odometry_config.model_copy(update={"effective_track_m": world.drive.track_m})
    odometry = OdometrySimulator(
        odometry_config, np.random.default_rng([config.seed, 2]), start_position_m=base0.position_m,
        start_yaw_rad=float(quat_to_euler(base0.orientation_wxyz)[2]),
    )
    accel = Accelerometer(config.imu, np.random.default_rng([config.seed, 3]))

    dt = config.physics_dt_s
    n_total = int(round(config.duration_s / dt))
    every = {
        "camera": _steps(config.camera.rate_hz, dt), "gps": _steps(config.gps.rate_hz, dt),
        "odom": _steps(config.odometry.rate_hz, dt), "imu": _steps(config.imu.rate_hz, dt),
        "control": _steps(CONTROL_RATE_HZ, dt),
    }
    metadata = {
        "world": config.world,
        "site": site.name,
        "path": path,
        "weather": weather.model_dump(mode="json"),
        "config": config.model_dump(mode="json"),
        "base_link": "chassis centre; wheel axles at the chassis floor",
        "ride_height_m": ride_height_m(config.rover),
        "path_xy_m": path_xy.round(3).tolist(),
        "drivable_bounds_m": list(map(float, site.drivable.bounds)),
    }
    trajectory: list[NDArray[np.float64]] = []
    n_gps = 0
    accel_sum = np.zeros(3)
    accel_n = 0
    with TraverseWriter(
        out, origin=site.drivable.origin, camera=world.camera, camera_in_base=world.camera_in_base,
        gps_sigma_m=config.gps.sigma_m, start_ns=START_NS, metadata=metadata,
        jpeg_quality=config.camera.jpeg_quality, overwrite=overwrite,
    ) as writer:
        for k in range(n_total + 1):
            t = world.time_s - t0
            if k % every["control"] == 0:
                pose = world.base_pose()
                yaw = float(quat_to_euler(pose.orientation_wxyz)[2])
                v, omega = follower.command(pose.position_m[:2], yaw)
                world.command(v, omega)
                writer.write_command(VelocityCommand(t, v, omega))
            if k % every["odom"] == 0:
                writer.write_odometry(odometry.update(t, *world.track_speeds_mps()))
            if k % every["imu"] == 0 and accel_n:
                writer.write_imu(accel.sample(t, accel_sum / accel_n))
                accel_sum[:] = 0.0
                accel_n = 0
            if k % every["gps"] == 0:
                writer.write_gps(gps.fix(t, world.base_pose().position_m))
                n_gps += 1
            if k % every["camera"] == 0:
                rgb, depth = renderer.render()
                base = world.base_pose()
                truth = frame_truth(
                    t, depth, camera=world.camera, camera_pose=world.camera_pose(), base_pose=base,
                    drivable=site.drivable, rays=rays,
                )
                writer.write_image(t, rgb)
                writer.write_truth(truth)
                trajectory.append(base.position_m)
                if progress is not None:
                    progress(k / n_total)
            if k == n_total:
                break
            world.step()
            accel_sum += world.specific_force_body()
            accel_n += 1
    renderer.close()
    write_terrain_tif(site.drivable, out / "terrain.tif")
    save_yaml(config, out / "config.yaml")
    xyz = np.array(trajectory)
    return RecordSummary(
        out_dir=out, frames=len(trajectory), gps_fixes=n_gps, duration_s=config.duration_s,
        distance_m=float(path_distance(xyz[:, :2])[-1]),
        path_xy_m=path_xy, trajectory_xyz_m=xyz,
    )
