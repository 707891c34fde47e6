"""Table 2 timing (thesis 3.1.5): each ROI method N times on one 640x480 frame, single-threaded.

Prints median ms/frame per method and the SRM/HL ratio, and writes them as JSON.
Usage: .venv/bin/python benchmarks/roi_speed.py [--repeats 1000] [--slow-repeats 50] [--out roi_speed.json]
The frame is a rendered white-out frame (plateau, seed 11); set MUJOCO_GL=egl (default here).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=1000, help="runs of each fast method (thesis: 1000)")
    ap.add_argument("--slow-repeats", type=int, default=50, help="runs of SRM (about 0.1 s each)")
    ap.add_argument("--out", type=Path, default=Path("roi_speed.json"))
    args = ap.parse_args()

    from arcticnav.eval.roi import render_site_frames, time_methods

    image, _, camera, pose = render_site_frames("plateau", "whiteout", seed=11, n_frames=1)[0]
    ms = time_methods(image, repeats=args.repeats, camera=camera, pose=pose, slow_repeats=args.slow_repeats)
    result = {
        "ms_per_frame_median": ms,
        "srm_over_hl": ms["SRM"] / ms["HL"],
        "repeats": args.repeats,
        "slow_repeats": args.slow_repeats,
        "image": "640x480 plateau/whiteout render",
        "threads": 1,
        "machine": platform.processor() or platform.machine(),
        "load_avg_1min": os.getloadavg()[0],
    }
    for name, value in ms.items():
        print(f"{name:6s} {value:8.2f} ms/frame")
    print(f"SRM/HL {result['srm_over_hl']:.1f}x")
    args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
