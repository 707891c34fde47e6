"""Shared test set-up, applied before numpy, OpenCV or mujoco are imported.

- Headless MuJoCo rendering (EGL) must be chosen before mujoco is imported.
- One BLAS/OpenMP thread: the tests factorise many small dense matrices, and on a 2-core machine that other
  processes share, multi-threaded BLAS makes those up to 100x slower (docs/terrain.md, "Speed"); single-threaded
  they take the same time loaded or quiet. Speed is measured by benchmarks/, not by the tests.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
