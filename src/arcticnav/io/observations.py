"""Observation files for the terrain map (``arcticnav map``): CSV with a header row.

- elevations: ``x_m,y_m,z_m,var_m2`` (world ENU metres; variance in m^2);
- slopes: ``x_m,y_m,dzdx,dzdy,var`` (tan values; variance in (m/m)^2).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ELEVATION_COLUMNS = ("x_m", "y_m", "z_m", "var_m2")
SLOPE_COLUMNS = ("x_m", "y_m", "dzdx", "dzdy", "var")


def read_columns(path: str | Path, columns: tuple[str, ...]) -> dict[str, NDArray[np.float64]]:
    """Named float columns of a CSV file; ValueError naming the file and the missing column."""
    path = Path(path)
    try:
        header = path.read_text().splitlines()[0].split(",")
    except (OSError, IndexError) as exc:
        raise ValueError(f"cannot read observations {path}: expected a CSV with columns {','.join(columns)}") from exc
    names = [h.strip() for h in header]
    missing = [c for c in columns if c not in names]
    if missing:
        raise ValueError(f"{path}: missing column {missing[0]!r}; expected {','.join(columns)}")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, usecols=[names.index(c) for c in columns])
    except ValueError as exc:
        raise ValueError(f"{path}: non-numeric values ({str(exc).splitlines()[0]})") from exc
    return {c: data[:, k] for k, c in enumerate(columns)}
