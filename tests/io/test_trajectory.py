"""TUM and landmark CSV round trips."""

import numpy as np
import pytest

from arcticnav.io.trajectory import read_landmarks_csv, read_tum, write_landmarks_csv, write_tum
from arcticnav.types import LandmarkMap, Trajectory


def test_tum_round_trip_keeps_w_last_order(tmp_path):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    traj = Trajectory(t_s=np.arange(5) * 0.2, position_m=rng.normal(size=(5, 3)) * 100, orientation_wxyz=q)
    path = write_tum(tmp_path / "t.tum", traj)
    first = [float(v) for v in path.read_text().splitlines()[1].split()]
    assert first[7] == pytest.approx(q[0, 0], abs=1e-6)  # qw is the last column
    back = read_tum(path)
    np.testing.assert_allclose(back.position_m, traj.position_m, atol=1e-6)
    np.testing.assert_allclose(back.orientation_wxyz, q, atol=1e-6)


def test_landmark_csv_round_trip_keeps_symmetric_covariance(tmp_path):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(4, 3, 3))
    cov = a @ a.transpose(0, 2, 1)
    lm = LandmarkMap(ids=np.arange(4), position_m=rng.normal(size=(4, 3)), covariance_m2=cov, initial_range_m=np.full(4, 7.5))
    back = read_landmarks_csv(write_landmarks_csv(tmp_path / "l.csv", lm))
    np.testing.assert_allclose(back.covariance_m2, cov, rtol=1e-6)
    np.testing.assert_array_equal(back.ids, lm.ids)


def test_bad_files_raise_value_error(tmp_path):
    bad = tmp_path / "bad.tum"
    bad.write_text("0 1 2 3\n")
    with pytest.raises(ValueError, match="8 columns"):
        read_tum(bad)
    with pytest.raises(ValueError):
        Trajectory(t_s=np.zeros(2), position_m=np.zeros((3, 3)), orientation_wxyz=np.zeros((2, 4)))
