"""Trajectory and landmark files: TUM trajectories (``evo_ape`` reads them) and landmark CSV.

TUM format: one line per pose, ``timestamp tx ty tz qx qy qz qw`` (seconds, metres, Hamilton quaternion
with w last), world ENU frame of the traverse. The landmark CSV has the header
``id,x_m,y_m,z_m,c_xx,c_xy,c_xz,c_yy,c_yz,c_zz,initial_range_m`` (covariance in m^2, upper triangle).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from arcticnav.types import LandmarkMap, Trajectory

LANDMARK_COLUMNS = ("id", "x_m", "y_m", "z_m", "c_xx", "c_xy", "c_xz", "c_yy", "c_yz", "c_zz", "initial_range_m")
_UPPER = np.triu_indices(3)


def write_tum(path: str | Path, trajectory: Trajectory) -> Path:
    """Write ``trajectory`` as a TUM file; returns the path."""
    path = Path(path)
    q = trajectory.orientation_wxyz
    rows = np.column_stack([trajectory.t_s, trajectory.position_m, q[:, 1:4], q[:, 0]])
    np.savetxt(path, rows, fmt="%.6f", header="timestamp tx ty tz qx qy qz qw", comments="# ")
    return path


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM file (comment lines start with '#'); ValueError on a malformed file."""
    path = Path(path)
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read TUM trajectory {path}: {exc}") from exc
    if rows.shape[1] != 8:
        raise ValueError(f"{path}: a TUM line has 8 columns (timestamp tx ty tz qx qy qz qw), found {rows.shape[1]}")
    orientation = np.column_stack([rows[:, 7], rows[:, 4:7]])
    return Trajectory(t_s=rows[:, 0], position_m=rows[:, 1:4], orientation_wxyz=orientation)


def write_landmarks_csv(path: str | Path, landmarks: LandmarkMap) -> Path:
    """Write ``landmarks`` as CSV (see the module docstring for the columns); returns the path."""
    path = Path(path)
    upper = landmarks.covariance_m2[:, _UPPER[0], _UPPER[1]]
    rows = np.column_stack([landmarks.ids, landmarks.position_m, upper, landmarks.initial_range_m])
    fmt = ["%d"] + ["%.6f"] * 3 + ["%.6e"] * 6 + ["%.3f"]
    np.savetxt(path, rows, fmt=fmt, delimiter=",", header=",".join(LANDMARK_COLUMNS), comments="")
    return path


def read_landmarks_csv(path: str | Path) -> LandmarkMap:
    """Read a landmark CSV written by :func:`write_landmarks_csv`."""
    path = Path(path)
    try:
        header = path.read_text().splitlines()[0].strip().split(",")
        rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, IndexError, ValueError) as exc:
        raise ValueError(f"cannot read landmarks {path}: {exc}") from exc
    if tuple(header) != LANDMARK_COLUMNS:
        raise ValueError(f"{path}: expected columns {','.join(LANDMARK_COLUMNS)}")
    if rows.size == 0:
        rows = np.zeros((0, len(LANDMARK_COLUMNS)))
    cov = np.zeros((len(rows), 3, 3))
    cov[:, _UPPER[0], _UPPER[1]] = rows[:, 4:10]
    cov[:, _UPPER[1], _UPPER[0]] = rows[:, 4:10]
    return LandmarkMap(
        ids=rows[:, 0].astype(np.int64),
        position_m=rows[:, 1:4],
        covariance_m2=cov,
        initial_range_m=rows[:, 10],
    )
