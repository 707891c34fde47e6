"""Observation files for the terrain map (``arcticnav map``): CSV with a header row, or Parquet.

- elevations: ``x_m,y_m,z_m,var_m2`` (world ENU metres; variance in m^2);
- slopes: ``x_m,y_m,dzdx,dzdy,var`` (tan values; variance in (m/m)^2), optionally ``path_m`` (the
  rover's travelled distance when the slope was observed, for the along-path attitude-error model).

The format follows the suffix: ``.parquet``/``.pq`` are read (and written) with pyarrow (optional
dependency, the ``parquet`` extra: ``pip install "arcticnav[parquet]"``); anything else is CSV. Extra
columns are ignored; integer or float32 columns are read as float64.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from arcticnav.mapping.gp import ElevationObs, SlopeObs
from arcticnav.mapping.observations import slope_path_design

ELEVATION_COLUMNS = ("x_m", "y_m", "z_m", "var_m2")
SLOPE_COLUMNS = ("x_m", "y_m", "dzdx", "dzdy", "var")
SLOPE_PATH_COLUMN = "path_m"  # optional: travelled distance [m] at each slope (attitude-bias model)
PARQUET_SUFFIXES = (".parquet", ".pq")

__all__ = ["ELEVATION_COLUMNS", "SLOPE_COLUMNS", "read_columns", "read_elevations", "read_slopes",
           "write_columns"]


def _is_parquet(path: Path) -> bool:
    return path.suffix.lower() in PARQUET_SUFFIXES


def _pyarrow_parquet():
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ValueError("reading/writing Parquet needs pyarrow: pip install \"arcticnav[parquet]\"") from exc
    return pq


def _read_csv(path: Path, columns: tuple[str, ...], optional: tuple[str, ...] = ()
              ) -> dict[str, NDArray[np.float64]]:
    try:
        header = path.read_text().splitlines()[0].split(",")
    except (OSError, IndexError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read observations {path}: expected a CSV with columns {','.join(columns)}") from exc
    names = [h.strip() for h in header]
    columns = columns + tuple(c for c in optional if c in names)
    missing = [c for c in columns if c not in names]
    if missing:
        raise ValueError(f"{path}: missing column {missing[0]!r}; expected {','.join(columns)}")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, usecols=[names.index(c) for c in columns])
    except ValueError as exc:
        raise ValueError(f"{path}: non-numeric values ({str(exc).splitlines()[0]})") from exc
    return {c: data[:, k] for k, c in enumerate(columns)}


def _read_parquet(path: Path, columns: tuple[str, ...], optional: tuple[str, ...] = ()
                  ) -> dict[str, NDArray[np.float64]]:
    pq = _pyarrow_parquet()
    try:
        names = pq.read_schema(path).names
    except Exception as exc:  # pyarrow raises its own ArrowInvalid / OSError family
        raise ValueError(f"cannot read observations {path}: not a Parquet file ({exc})") from exc
    missing = [c for c in columns if c not in names]
    if missing:
        raise ValueError(f"{path}: missing column {missing[0]!r}; expected {','.join(columns)}")
    columns = columns + tuple(c for c in optional if c in names)
    table = pq.read_table(path, columns=list(columns))
    out = {}
    for c in columns:
        col = table.column(c)
        try:
            # nulls become NaN, which the observation types then reject with a clear message
            out[c] = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: column {c!r} is not numeric ({col.type})") from exc
    return out


def read_columns(path: str | Path, columns: tuple[str, ...], optional: tuple[str, ...] = ()
                 ) -> dict[str, NDArray[np.float64]]:
    """Named float64 columns of a CSV or Parquet file; the ``optional`` ones only where the file has them.

    Raises
    ------
    ValueError
        Naming the file: unreadable, a missing column, or non-numeric values.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"observation file not found: {p}")
    return _read_parquet(p, columns, optional) if _is_parquet(p) else _read_csv(p, columns, optional)


def read_elevations(path: str | Path) -> ElevationObs:
    """Elevation observations (``x_m,y_m,z_m,var_m2``) from a CSV or Parquet file."""
    c = read_columns(path, ELEVATION_COLUMNS)
    return ElevationObs(np.column_stack([c["x_m"], c["y_m"]]), c["z_m"], c["var_m2"])


def read_slopes(path: str | Path, *, knot_spacing_m: float = 5.0, path_design: bool = True) -> SlopeObs:
    """Slope observations (``x_m,y_m,dzdx,dzdy,var``) from a CSV or Parquet file.

    An optional ``path_m`` column (the rover's travelled odometry distance when each slope was observed)
    gives the observations the along-path attitude-bias design (knots every ``knot_spacing_m``;
    :func:`arcticnav.mapping.observations.slope_path_design`), which ``MappingConfig.attitude_sigma``
    uses. The design is dense, N rows x K knots x 8 bytes (100,000 rows over a 10 km path: 1.6 GB):
    ``path_design=False`` skips it (and the column) when the attitude model is off.
    """
    c = read_columns(path, SLOPE_COLUMNS, optional=(SLOPE_PATH_COLUMN,) if path_design else ())
    design = {}
    if path_design and SLOPE_PATH_COLUMN in c:
        knots, weights = slope_path_design(c[SLOPE_PATH_COLUMN], knot_spacing_m=knot_spacing_m)
        design = {"path_knots_m": knots, "path_weights": weights}
    return SlopeObs(np.column_stack([c["x_m"], c["y_m"]]), np.column_stack([c["dzdx"], c["dzdy"]]), c["var"],
                    **design)


def write_columns(path: str | Path, data: dict[str, NDArray[np.float64]]) -> Path:
    """Write equal-length float columns as CSV or Parquet (by suffix); returns the path."""
    p = Path(path)
    if not data:
        raise ValueError("write_columns needs at least one column")
    arrays = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in data.items()}
    n = {a.size for a in arrays.values()}
    if len(n) != 1:
        raise ValueError(f"columns must have equal lengths, got {sorted(n)}")
    p.parent.mkdir(parents=True, exist_ok=True)
    if _is_parquet(p):
        import pyarrow as pa

        _pyarrow_parquet().write_table(pa.table(arrays), p)
    else:
        np.savetxt(p, np.column_stack(list(arrays.values())), delimiter=",", header=",".join(arrays),
                   comments="", fmt="%.17g")
    return p
