"""Visual-compass speed (vision/compass.py): ms per 640x480 frame, single-threaded.

One frame's work in the filter's driver: grey + downscale of the new frame (``prepare``), then the
far-field corners, the Lucas-Kanade tracks and the RANSAC rotation against the previous frame
(``relative_rotation``). The frames are a synthetic far field (blurred noise above the horizon of the
simulated mount, uniform snow below) turned by a known 2 deg yaw; the rotation error is reported with
the time. Medians over ``--repeats`` of wall time and of this thread's CPU time (which a loaded
machine inflates less). Prints and writes JSON.

    python benchmarks/compass_speed.py --repeats 300 --out out/bench/compass_speed.json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from arcticnav.config import CompassConfig
from arcticnav.geometry import quat_to_matrix
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.compass import body_yaw_change, far_field_rows, prepare, relative_rotation

CAMERA = CameraModel.from_fovy(640, 480, 45.0)
MOUNT = Pose(
    np.array([0.3, 0.0, 0.24]),
    np.array([0.4545194776720437, -0.541675220419702, 0.541675220419702, -0.4545194776720437]),
)


def frames(yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    img = np.full((480, 640, 3), 215, np.uint8)
    blobs = cv2.GaussianBlur((rng.random((160, 640)) * 255).astype(np.uint8), (0, 0), 2.5)
    img[:160] = cv2.normalize(blobs, None, 40, 200, cv2.NORM_MINMAX)[:, :, None]
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    r_bc = quat_to_matrix(MOUNT.orientation_wxyz)
    r = r_bc.T @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T @ r_bc
    h = CAMERA.matrix @ r @ np.linalg.inv(CAMERA.matrix)
    return img, cv2.warpPerspective(img, h, (640, 480), borderValue=(215, 215, 215))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    cfg = CompassConfig()
    earlier, later = frames(np.radians(2.0))
    rows = far_field_rows(CAMERA, MOUNT, cfg.margin_px)
    previous = prepare(earlier, cfg)
    wall, cpu, yaw = [], [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        result = relative_rotation(previous, prepare(later, cfg), CAMERA, rows, cfg)
        cpu.append(1e3 * (time.thread_time() - c0))
        wall.append(1e3 * (time.perf_counter() - t0))
        yaw.append(np.degrees(body_yaw_change(result.rotation, MOUNT)))
    report = {
        "benchmark": "compass_speed", "repeats": args.repeats, "config": cfg.model_dump(),
        "wall_ms_median": float(np.median(wall)), "cpu_ms_median": float(np.median(cpu)),
        "yaw_error_deg": float(np.median(np.abs(np.array(yaw) - 2.0))), "inliers": result.inliers,
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
                    "load_average": os.getloadavg()},
    }
    print(json.dumps(report, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
