"""Shared test set-up: headless MuJoCo rendering (EGL) must be chosen before mujoco is imported."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
