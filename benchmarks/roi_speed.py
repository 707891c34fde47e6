"""Table 2 timing (thesis 3.1.5): each ROI method N times on one 640x480 frame, single-threaded.

Prints, per method, the median wall-clock ms/frame and the median thread-CPU ms/frame
(``time.thread_time()``: CPU time of the calling thread, which is robust against other jobs on a
loaded machine, as long as the method runs on that thread -- OpenCV is set to one thread), and the
SRM/HL ratio of both, all measured in the same run; writes them as JSON.
Usage: .venv/bin/python benchmarks/roi_speed.py [--repeats 1000] [--slow-repeats 50] [--out roi_speed.json]
       [--frame-cache out/roi_speed_frame.pkl]
The frame is a rendered white-out frame (plateau, seed 11); set MUJOCO_GL=egl (default here).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def time_both(segment, repeats: int) -> tuple[float, float]:
    """Median (wall ms, thread-CPU ms) of ``segment()`` over ``repeats`` calls, after one warm-up."""
    import numpy as np

    segment()  # warm-up (numba compile, caches)
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        segment()
        c1, t1 = time.thread_time(), time.perf_counter()
        wall.append(t1 - t0)
        cpu.append(c1 - c0)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=1000, help="runs of each fast method (thesis: 1000)")
    ap.add_argument("--slow-repeats", type=int, default=50, help="runs of SRM (about 0.05 s each)")
    ap.add_argument("--out", type=Path, default=Path("roi_speed.json"))
    ap.add_argument("--frame-cache", type=Path, default=None,
                    help="pickle of the rendered frame: read if it exists, else written after rendering")
    args = ap.parse_args()
    if args.repeats < 1 or args.slow_repeats < 1:
        raise ValueError("--repeats and --slow-repeats must be >= 1")

    import cv2

    from arcticnav.vision.segment_baselines import make_segmenters

    if args.frame_cache is not None and args.frame_cache.exists():
        image, _, camera, pose = pickle.loads(args.frame_cache.read_bytes())[0]
    else:
        from arcticnav.eval.roi import render_site_frames

        frames = render_site_frames("plateau", "whiteout", seed=11, n_frames=1)
        if args.frame_cache is not None:
            args.frame_cache.parent.mkdir(parents=True, exist_ok=True)
            args.frame_cache.write_bytes(pickle.dumps(frames))
        image, _, camera, pose = frames[0]

    cv2.setNumThreads(1)
    segmenters = make_segmenters("ground")
    segmenters.pop("GMM", None)  # needs training data; timed by run_roi_eval
    wall, cpu = {}, {}
    for name, seg in segmenters.items():
        n = args.slow_repeats if name == "SRM" else args.repeats
        wall[name], cpu[name] = time_both(lambda s=seg: s.segment(image, camera=camera, pose=pose), n)
    result = {
        "ms_per_frame_median": wall,
        "thread_cpu_ms_per_frame_median": cpu,
        "srm_over_hl": wall["SRM"] / wall["HL"],
        "srm_over_hl_thread_cpu": cpu["SRM"] / cpu["HL"],
        "repeats": args.repeats,
        "slow_repeats": args.slow_repeats,
        "image": "640x480 plateau/whiteout render",
        "threads": 1,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
    }
    print(f"{'method':6s} {'wall':>8s} {'thread':>8s}  ms/frame (medians)")
    for name, ms in wall.items():
        print(f"{name:6s} {ms:8.2f} {cpu[name]:8.2f}")
    print(f"SRM/HL {result['srm_over_hl']:.1f}x wall, {result['srm_over_hl_thread_cpu']:.1f}x thread CPU "
          f"(load {result['load_avg_1min']:.1f})")
    args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
