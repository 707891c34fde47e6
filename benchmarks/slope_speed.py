"""Speed of the slope estimators on one 640x480 frame, single-threaded (issue 6: dense incl. CLAHE <= 5 ms,
sparse <= 10 ms, medians; wall and thread CPU time). ``sparse`` is the default per-block structure
tensor, ``sparse_hough`` the thesis's per-block Hough vote; ``dense_stride1`` evaluates every pixel
(without cell normalisation, which needs cells).

    .venv/bin/python benchmarks/slope_speed.py [--repeat 50] [--out slope_speed.json]

The frame is an analytically rendered textured plane (numpy, no simulator) rolled by 10 deg; the
lower ~55 % of the image is ground. Prints and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from arcticnav.eval.slope import render_textured_plane  # noqa: E402
from arcticnav.types import CameraModel  # noqa: E402
from arcticnav.vision.enhance import clahe, to_gray  # noqa: E402
from arcticnav.vision.slope import dense_slopes, sparse_slopes  # noqa: E402


def _median_ms(fn, repeat: int) -> dict[str, float]:
    """Median and minimum wall time and the median CPU time of this thread [ms].

    On a shared machine (load above the core count) the wall time includes waiting for a core; the
    thread's CPU time does not, and is the better single-threaded figure there.
    """
    fn()  # warm-up (numba compile / cache load)
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
    return {"median_ms": 1000.0 * float(np.median(wall)), "min_ms": 1000.0 * float(np.min(wall)),
            "cpu_median_ms": 1000.0 * float(np.median(cpu))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--out", default="slope_speed.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    cam = CameraModel.from_fovy(640, 480, 45.0)
    pr = render_textured_plane(np.radians(10.0), camera=cam, n_waves=200, wavelengths_m=(0.01, 0.25))
    rgb = np.repeat(np.clip(pr.image * 255, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    kw = dict(camera=cam, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    gray = to_gray(rgb)
    res = {
        "frame": "640x480 RGB, textured plane, %.0f %% ground" % (100 * pr.mask.mean()),
        "threads": 1,
        "cpu_count": os.cpu_count(),
        "load_avg_1min_before": os.getloadavg()[0],
        "clahe": _median_ms(lambda: clahe(gray), args.repeat),
        "dense": _median_ms(lambda: dense_slopes(rgb, pr.mask, **kw), args.repeat),
        "dense_stride1": _median_ms(lambda: dense_slopes(rgb, pr.mask, stride=1, normalize_cells=False, **kw),
                                    max(5, args.repeat // 5)),
        "sparse": _median_ms(lambda: sparse_slopes(rgb, pr.mask, **kw), args.repeat),
        "sparse_hough": _median_ms(lambda: sparse_slopes(rgb, pr.mask, method="hough", **kw), args.repeat),
        "targets_ms": {"dense": 5.0, "sparse": 10.0},
    }
    res["load_avg_1min_after"] = os.getloadavg()[0]
    print(json.dumps(res, indent=1))
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
