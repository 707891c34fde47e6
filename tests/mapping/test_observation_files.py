"""Observation files for ``arcticnav map``: CSV and Parquet round trips and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.io.observations import (
    ELEVATION_COLUMNS,
    SLOPE_COLUMNS,
    read_columns,
    read_elevations,
    read_slopes,
    write_columns,
)

pytest.importorskip("pyarrow")


def _elevation_columns(rng: np.random.Generator, n: int = 50) -> dict:
    return {"x_m": rng.uniform(-100, 100, n), "y_m": rng.uniform(-100, 100, n), "z_m": rng.normal(0, 5, n),
            "var_m2": rng.uniform(0.1, 1.0, n)}


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_elevations_round_trip(tmp_path, suffix):
    cols = _elevation_columns(np.random.default_rng(0))
    path = write_columns(tmp_path / f"elev{suffix}", cols)
    obs = read_elevations(path)
    np.testing.assert_array_equal(obs.xy[:, 0], cols["x_m"])
    np.testing.assert_array_equal(obs.z, cols["z_m"])
    np.testing.assert_array_equal(obs.var, cols["var_m2"])


@pytest.mark.parametrize("suffix", [".csv", ".pq"])
def test_slopes_round_trip(tmp_path, suffix):
    rng = np.random.default_rng(1)
    cols = {"x_m": rng.uniform(0, 10, 20), "y_m": rng.uniform(0, 10, 20), "dzdx": rng.normal(0, 0.1, 20),
            "dzdy": rng.normal(0, 0.1, 20), "var": np.full(20, 1e-3), "extra": np.arange(20.0)}
    obs = read_slopes(write_columns(tmp_path / f"s{suffix}", cols))
    np.testing.assert_array_equal(obs.dzdxy, np.column_stack([cols["dzdx"], cols["dzdy"]]))


def test_parquet_with_integer_columns_reads_as_float(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"x_m": [1, 2, 3], "y_m": [0, 0, 1], "z_m": [5, 6, 7], "var_m2": [1, 1, 1]}),
                   tmp_path / "i.parquet")
    c = read_columns(tmp_path / "i.parquet", ELEVATION_COLUMNS)
    assert c["z_m"].dtype == np.float64 and list(c["z_m"]) == [5.0, 6.0, 7.0]


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_missing_column_is_named(tmp_path, suffix):
    cols = _elevation_columns(np.random.default_rng(2))
    del cols["var_m2"]
    path = write_columns(tmp_path / f"e{suffix}", cols)
    with pytest.raises(ValueError, match="var_m2"):
        read_columns(path, ELEVATION_COLUMNS)


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        read_columns(tmp_path / "none.parquet", SLOPE_COLUMNS)
    (tmp_path / "junk.parquet").write_text("not parquet")
    with pytest.raises(ValueError, match="Parquet"):
        read_columns(tmp_path / "junk.parquet", SLOPE_COLUMNS)
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"x_m": [0.0], "y_m": [0.0], "z_m": [None], "var_m2": [1.0]}), tmp_path / "n.parquet")
    with pytest.raises(ValueError, match="NaN"):
        read_elevations(tmp_path / "n.parquet")
    pq.write_table(pa.table({"x_m": ["a"], "y_m": [0.0], "z_m": [1.0], "var_m2": [1.0]}), tmp_path / "s.parquet")
    with pytest.raises(ValueError, match="not numeric"):
        read_columns(tmp_path / "s.parquet", ELEVATION_COLUMNS)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_slopes_with_path_column_carry_the_attitude_bias_design(tmp_path, suffix):
    rng = np.random.default_rng(3)
    s = np.sort(rng.uniform(0, 40, 30))
    cols = {"x_m": s, "y_m": np.zeros(30), "dzdx": rng.normal(0, 0.1, 30), "dzdy": rng.normal(0, 0.1, 30),
            "var": np.full(30, 1e-3), "path_m": s}
    obs = read_slopes(write_columns(tmp_path / f"p{suffix}", cols), knot_spacing_m=5.0)
    assert obs.path_knots_m[0] <= s.min() and obs.path_knots_m[-1] >= s.max()
    np.testing.assert_allclose(np.diff(obs.path_knots_m), 5.0)
    np.testing.assert_allclose(obs.path_weights.sum(axis=1), 1.0)
    # the hat weights interpolate the path distance itself
    np.testing.assert_allclose(obs.path_weights @ obs.path_knots_m, s, atol=1e-9)
    del cols["path_m"]
    assert read_slopes(write_columns(tmp_path / f"q{suffix}", cols)).path_weights is None


def test_non_finite_path_distance_is_rejected(tmp_path):
    cols = {"x_m": [0.0, 1.0], "y_m": [0.0, 0.0], "dzdx": [0.0, 0.0], "dzdy": [0.0, 0.0], "var": [1e-3, 1e-3],
            "path_m": [0.0, np.nan]}
    with pytest.raises(ValueError, match="path_m"):
        read_slopes(write_columns(tmp_path / "n.csv", cols))


def test_path_design_can_be_skipped(tmp_path):
    # the dense (N, K) design costs N x K x 8 bytes (1M rows over a 10 km path: 16 GB); a caller without
    # the attitude model can read a file that has a path_m column without building it
    s = np.linspace(0.0, 500.0, 40)
    cols = {"x_m": s, "y_m": np.zeros(40), "dzdx": np.zeros(40), "dzdy": np.zeros(40),
            "var": np.full(40, 1e-3), "path_m": s}
    path = write_columns(tmp_path / "p.csv", cols)
    plain = read_slopes(path, path_design=False)
    assert plain.path_weights is None and plain.path_knots_m is None
    np.testing.assert_array_equal(plain.dzdxy, read_slopes(path).dzdxy)
    assert read_slopes(path).path_weights.shape == (40, 80)  # 12.8 m apart: two knots of their own each
