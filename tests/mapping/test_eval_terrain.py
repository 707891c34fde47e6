"""The Table 7 experiment's pieces: path, synthetic observations, shapefile reader, end-to-end run."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from arcticnav.eval.terrain import (
    LandmarkSynthesis,
    read_point_shapefile,
    s_path,
    synthesise_observations,
)

BOUNDS = (-300.0, 300.0, -300.0, 300.0)


class _Plane:
    def elevation(self, x, y):
        return 0.1 * np.asarray(x) - 0.05 * np.asarray(y)

    def gradient(self, x, y):
        x = np.asarray(x)
        return np.stack([np.full(x.shape, 0.1), np.full(x.shape, -0.05)], axis=-1)


def test_s_path_has_the_requested_length_and_two_bends():
    path = s_path(BOUNDS, length_m=540.0)
    length = np.sum(np.hypot(*np.diff(path, axis=0).T))
    assert length == pytest.approx(540.0, abs=1.5)
    assert np.all(np.abs(path) < 300)
    dx = np.diff(path[:, 0])
    assert np.sum(np.diff(np.sign(dx[np.abs(dx) > 1e-3])) != 0) == 2  # east, west, east


def test_synthetic_landmarks_get_worse_with_range_and_slopes_have_2p3_deg_noise():
    rng = np.random.default_rng(0)
    obs = synthesise_observations(_Plane(), s_path(BOUNDS), BOUNDS, rng,
                                  landmarks=LandmarkSynthesis(n_candidates=6000))
    true_z = _Plane().elevation(obs.landmark_mean_m[:, 0], obs.landmark_mean_m[:, 1])
    # z error against the terrain under the estimated xy (the xy error adds slope * |dxy|)
    err = obs.landmark_mean_m[:, 2] - true_z
    r = obs.landmark_init_range_m
    near, far = err[r < 30], err[r > 70]
    assert np.std(far) > 2 * np.std(near)
    assert np.all(np.diff(obs.landmark_path_frac) >= 0)
    elev = obs.elevations(0.5)
    assert len(elev) < len(obs.elevations(1.0))
    slope_err = np.degrees(np.arctan(obs.slope_dzdxy[:, 0]) - np.arctan(0.1))
    assert np.std(slope_err) == pytest.approx(2.3, rel=0.05)
    grid = obs.slopes(1.0)
    np.testing.assert_allclose(np.round(grid.xy / 5.0) * 5.0, grid.xy, atol=1e-9)


def _write_point_shapefile(stem, xy, values):
    n = len(xy)
    recs = b"".join(struct.pack(">ii", i + 1, 10) + struct.pack("<i2d", 1, *p) for i, p in enumerate(xy))
    header = struct.pack(">i", 9994) + b"\0" * 20 + struct.pack(">i", (100 + len(recs)) // 2)
    header += struct.pack("<ii4d4d", 1000, 1, 0, 0, 0, 0, 0, 0, 0, 0)
    stem.with_suffix(".shp").write_bytes(header + recs)
    field = b"z_dem".ljust(11, b"\0") + b"N" + b"\0" * 4 + bytes([12, 3]) + b"\0" * 14
    hl = 32 + 32 + 1
    dbf = struct.pack("<BBBBIHH", 3, 0, 1, 1, n, hl, 13) + b"\0" * 20 + field + b"\r"
    dbf += b"".join(b" " + f"{v:12.3f}".encode() for v in values) + b"\x1a"
    stem.with_suffix(".dbf").write_bytes(dbf)


def test_point_shapefile_round_trip(tmp_path):
    xy = np.array([[-139.1, 60.8], [-139.2, 60.81]])
    _write_point_shapefile(tmp_path / "pts", xy, [2643.93, 2700.5])
    got, fields = read_point_shapefile(tmp_path / "pts.shp")
    np.testing.assert_allclose(got, xy)
    np.testing.assert_allclose(fields["z_dem"], [2643.93, 2700.5])
    with pytest.raises(ValueError, match="not found"):
        read_point_shapefile(tmp_path / "missing.shp")


@pytest.mark.slow
def test_terrain_eval_end_to_end(tmp_path):
    pytest.importorskip("arcticnav.sim.terrain")
    from arcticnav.eval.terrain import run_terrain_eval

    m = run_terrain_eval(tmp_path, fractions=(0.25, 1.0), resolution_m=10.0, sweep=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["checks"] == json.loads(json.dumps(m["checks"]))
    assert m["checks"]["pass_gp_hull_le_1p1_trimesh"]
    assert m["table7"][-1]["gp_landmarks_slopes"]["rms_site_m"] < m["table7"][0]["gp_landmarks_slopes"]["rms_site_m"]
    assert (tmp_path / "table7_025.png").is_file() and (tmp_path / "truth.png").is_file()
