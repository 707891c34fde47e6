"""SLAM speed and memory benchmark (issue 5 item 2): the particle filter's per-frame cost and memory.

Drives a synthetic rover (straight legs with gentle turns) over flat ground strewn with known points,
feeds the filter the projected points as features (no image processing, so this times Algorithm 1
alone), and reports ms per frame (process CPU time, which a loaded machine does not
inflate, and wall time) with ``--particles`` particles and up to ``--landmarks`` active landmarks per
particle, single-threaded, plus the process memory along a ``--distance-m`` traverse
(flat memory means culling works). The culled landmarks go to an ``archive_sink`` that counts them, as
a logger appending them to a file would (``--keep-archive``: in memory instead, growing by 112 bytes per
exported landmark). Prints and writes JSON.

    python benchmarks/slam_speed.py --out out/bench/slam_speed.json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # single-threaded, as the target asks

import argparse
import json
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from arcticnav.config import LocalizationConfig
from arcticnav.geometry import quat_from_euler, quat_to_matrix
from arcticnav.localization.particle_filter import ParticleFilter
from arcticnav.types import CameraModel, Frame, GpsFix, ImuSample, LandmarkMap, Odometry, Pose
from arcticnav.vision.features import Features

CAMERA = CameraModel.from_fovy(640, 480, 45.0)
CAMERA_IN_BASE = Pose(
    np.array([0.3, 0.0, 0.24]),
    np.array([0.4545194776720437, -0.541675220419702, 0.541675220419702, -0.4545194776720437]),
)
TILE_M = 10.0


class PointWorld:
    """Ground points in 10 m tiles made on demand (and forgotten behind), descriptors per point."""

    def __init__(self, rng: np.random.Generator, density_per_m2: float) -> None:
        self.rng = rng
        self.density = density_per_m2
        self.tiles: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def near(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix, iy = int(np.floor(xy[0] / TILE_M)), int(np.floor(xy[1] / TILE_M))
        keys = [(ix + a, iy + b) for a in range(-2, 3) for b in range(-2, 3)]
        for key in keys:
            if key not in self.tiles:
                count = self.rng.poisson(self.density * TILE_M**2)
                pts = np.column_stack([(key[0] + self.rng.random(count)) * TILE_M,
                                       (key[1] + self.rng.random(count)) * TILE_M, np.zeros(count)])
                d = self.rng.random((count, 128)).astype(np.float32)
                self.tiles[key] = (pts, (512.0 * d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32))
        for key in [k for k in self.tiles if abs(k[0] - ix) > 3 or abs(k[1] - iy) > 3]:
            del self.tiles[key]
        pts = np.vstack([self.tiles[k][0] for k in keys])
        desc = np.vstack([self.tiles[k][1] for k in keys])
        return pts, desc


def observe(points: np.ndarray, desc: np.ndarray, pose: Pose, rng: np.random.Generator, max_features: int,
            by_track: bool = False) -> tuple[Features, np.ndarray | None]:
    """The nearest visible points as features, and with ``by_track`` their track ids (a point's id: its
    coordinates' bits, unique in this world) with empty descriptors, as the feature tracker gives them."""
    r_wb = quat_to_matrix(pose.orientation_wxyz)
    r_wc = r_wb @ quat_to_matrix(CAMERA_IN_BASE.orientation_wxyz)
    cam = pose.position_m + r_wb @ CAMERA_IN_BASE.position_m
    pc = (points - cam) @ r_wc
    front = pc[:, 2] > 0.3
    z = np.where(front, pc[:, 2], 1.0)
    u = CAMERA.fx_px * pc[:, 0] / z + CAMERA.cx_px
    v = CAMERA.fy_px * pc[:, 1] / z + CAMERA.cy_px
    ok = np.flatnonzero(front & (u > 1) & (u < CAMERA.width_px - 2) & (v > 1) & (v < CAMERA.height_px - 2))
    ok = ok[np.argsort(pc[ok, 2])][:max_features]  # the nearest, as on snow
    uv = np.column_stack([u[ok], v[ok]]) + 0.7 * rng.standard_normal((len(ok), 2))
    if not by_track:
        return Features(uv, desc[ok], cv2.NORM_L2), None
    xy = np.ascontiguousarray(points[ok, :2])
    ids = xy[:, 0].copy().view(np.int64) ^ (xy[:, 1].copy().view(np.int64) * 31)
    return Features(uv, np.zeros((len(ok), 0), np.uint8), cv2.NORM_HAMMING), ids


def rss_mib() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--landmarks", type=int, default=500, help="active landmark slots per particle")
    parser.add_argument("--features", type=int, default=500, help="features per frame")
    parser.add_argument("--new-per-frame", type=int, default=120, help="max new landmarks per frame")
    parser.add_argument("--distance-m", type=float, default=2000.0)
    parser.add_argument("--speed-mps", type=float, default=0.6, help="rover speed; the camera runs at 5 Hz")
    parser.add_argument("--timed-frames", type=int, default=300, help="frames timed for the ms/frame figure")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep-archive", action="store_true", help="keep culled landmarks in memory")
    parser.add_argument("--association", choices=("descriptor", "track"), default="descriptor",
                        help="associate by descriptor (the thesis), or by track id (the feature tracker's)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    world = PointWorld(rng, density_per_m2=3.0)
    cfg = LocalizationConfig(particles=args.particles, max_landmarks=args.landmarks, association=args.association,
                             max_new_landmarks=args.new_per_frame)
    streamed = {"landmarks": 0, "bytes": 0}

    def sink(batch: LandmarkMap) -> None:  # stands in for appending to landmarks.csv
        streamed["landmarks"] += len(batch)
        streamed["bytes"] += batch.position_m.nbytes + batch.covariance_m2.nbytes + 16 * len(batch)

    pf = ParticleFilter(
        cfg, CAMERA, CAMERA_IN_BASE, rng=np.random.default_rng(args.seed + 1),
        archive_sink=None if args.keep_archive else sink,
        initial_position_m=np.array([0.0, 0.0, 0.16]), initial_position_cov_m2=np.eye(3) * 25.0,
        initial_orientation_wxyz=quat_from_euler(0, 0, 0), initial_attitude_sigma_rad=np.radians([1, 1, 3]),
    )
    dt, frame_dt = 0.05, 0.2
    x = y = yaw = 0.0
    t = 0.0
    travelled = 0.0
    k = 0
    times_ms: list[float] = []
    cpu_ms: list[float] = []
    active: list[float] = []
    memory: list[tuple[float, float, int, float]] = []
    odo = [Odometry(0.0, np.zeros(3), quat_from_euler(0, 0, 0), 0.0, 0.0)]
    gps: list[GpsFix] = []
    imu: list[ImuSample] = []
    index = 0
    start = time.perf_counter()
    while travelled < args.distance_m:
        k += 1
        t = k * dt
        yaw_rate = 0.15 * np.sin(2 * np.pi * travelled / 120.0)  # gentle switchbacks
        mid = yaw + 0.5 * yaw_rate * dt
        step = args.speed_mps * dt
        x, y, yaw = x + step * np.cos(mid), y + step * np.sin(mid), yaw + yaw_rate * dt
        travelled += step
        odo.append(Odometry(t, np.array([x, y, 0.0]), quat_from_euler(0, 0, yaw), args.speed_mps, yaw_rate))
        imu.append(ImuSample(t, np.array([0.0, 0.0, 9.80665]) + 0.05 * rng.standard_normal(3)))
        if k % 20 == 0:
            fix = np.array([x, y, 0.16]) + rng.normal(0, 10.0, 3)
            gps.append(GpsFix(t, 0, 0, 0, fix, np.eye(3) * 100.0, 1.0, 1.6))
        if k % round(frame_dt / dt) == 0:
            pose = Pose(np.array([x, y, 0.16]), quat_from_euler(0, 0, yaw))
            pts, desc = world.near(pose.position_m[:2])
            feats, track_ids = observe(pts, desc, pose, rng, args.features, args.association == "track")
            frame = Frame(index, t, np.zeros((1, 1, 3), np.uint8), CAMERA, CAMERA_IN_BASE, gps, odo, imu)
            t0, c0 = time.perf_counter(), time.process_time()
            estimate = pf.step(frame, feats, track_ids=track_ids)
            times_ms.append(1e3 * (time.perf_counter() - t0))
            cpu_ms.append(1e3 * (time.process_time() - c0))
            active.append(estimate.active_landmarks)
            if index % 250 == 0:
                memory.append((travelled, rss_mib(), pf.archived_count, estimate.active_landmarks))
            index += 1
            odo, gps, imu = [odo[-1]], [], []
            if index >= args.timed_frames + 20 and travelled < 5:  # pragma: no cover - tiny runs
                break
    wall = time.perf_counter() - start
    warm = np.asarray(times_ms[20 : 20 + args.timed_frames])
    warm_cpu = np.asarray(cpu_ms[20 : 20 + args.timed_frames])
    mem = np.array(memory)
    half = len(mem) // 2
    report = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "load_average_1min": os.getloadavg()[0],
        "threads": 1,
        "particles": args.particles,
        "landmark_slots": args.landmarks,
        "features_per_frame": args.features,
        "new_landmarks_per_frame_max": args.new_per_frame,
        "frames": len(times_ms),
        "distance_m": travelled,
        "cpu_ms_per_frame_median": float(np.median(warm_cpu)),
        "cpu_ms_per_frame_p95": float(np.percentile(warm_cpu, 95)),
        "cpu_ms_per_frame_all_median": float(np.median(cpu_ms[20:])),
        "wall_ms_per_frame_median": float(np.median(warm)),
        "wall_ms_per_frame_p95": float(np.percentile(warm, 95)),
        "goal_ms_per_frame": 50.0,
        "active_landmarks_median": float(np.median(active[20:])),
        "active_landmarks_max": float(np.max(active)),
        "rss_mib_first_half_max": float(mem[:half, 1].max()) if half else None,
        "rss_mib_second_half_max": float(mem[half:, 1].max()) if half else None,
        "rss_mib_by_distance": [[round(d, 1), round(r, 1)] for d, r, _, _ in memory],
        "archived_landmarks_end": pf.archived_count,
        "archive_in_memory": bool(args.keep_archive),
        "association": args.association,
        "archive_streamed_mib": streamed["bytes"] / 2**20,
        "archive_bytes_per_landmark": 8 * (1 + 3 + 9 + 1),
        "filter_state_mib": sum(v.nbytes for v in vars(pf).values() if isinstance(v, np.ndarray)) / 2**20,
        # fixed-size per-frame scratch arrays (association, Jacobians): allocated once, reused every frame
        "filter_scratch_mib": sum(v.nbytes for v in pf._buffers.values()) / 2**20,
        "wall_s": wall,
    }
    print(json.dumps(report, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
