"""Landmark (eq 63) and slope-grid observation building."""

import numpy as np
import pytest

from arcticnav.mapping.observations import LandmarkSelection, grid_slopes, landmark_elevations, select_landmarks


def _cov(sx, sy, sz, rho_xz=0.0):
    c = np.diag([sx**2, sy**2, sz**2])
    c[0, 2] = c[2, 0] = rho_xz * sx * sz
    return c


def test_marginal_elevation_variance_is_sigma_z_squared():
    mean = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    cov = np.stack([_cov(1.0, 0.5, 0.7, 0.9), _cov(2.0, 2.0, 1.5)])
    obs = landmark_elevations(mean, cov, [30.0, 40.0])
    np.testing.assert_allclose(obs.xy, mean[:, :2])
    np.testing.assert_allclose(obs.z, mean[:, 2])
    np.testing.assert_allclose(obs.var, [0.49, 2.25])


def test_selection_drops_large_ellipsoids_and_near_initialisations():
    cov = np.stack([_cov(1, 1, 1), _cov(6, 1, 1), _cov(1, 1, 1), _cov(4.9, 4.9, 0.5)])
    keep = select_landmarks(cov, [30.0, 30.0, 10.0, 25.0])
    assert keep.tolist() == [True, False, False, True]
    # the ellipsoid test uses the largest semi-axis, also for rotated (correlated) ellipsoids
    rot = _cov(4.0, 1.0, 4.0, 0.99)
    assert not select_landmarks(rot[None])[0]
    loose = select_landmarks(cov, [30.0, 30.0, 10.0, 25.0], selection=LandmarkSelection(10.0, 5.0))
    assert loose.all()


def test_no_landmark_left_is_a_clear_error():
    with pytest.raises(ValueError, match="no landmark passes"):
        landmark_elevations(np.zeros((1, 3)), _cov(9, 9, 9)[None], [50.0])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        landmark_elevations(np.zeros((2, 2)), np.zeros((2, 3, 3)))


def test_slope_grid_averages_within_radius():
    xy = np.array([[0.1, 0.2], [-1.0, 1.0], [5.3, 0.0], [2.6, 2.6], [np.nan, 0.0]])
    dz = np.array([[0.1, 0.0], [0.3, 0.2], [0.5, 0.5], [9.0, 9.0], [1.0, 1.0]])
    obs = grid_slopes(xy, dz, 0.01)
    order = np.lexsort((obs.xy[:, 1], obs.xy[:, 0]))
    np.testing.assert_allclose(obs.xy[order], [[0.0, 0.0], [5.0, 0.0]])
    np.testing.assert_allclose(obs.dzdxy[order], [[0.2, 0.1], [0.5, 0.5]])  # (2.6, 2.6) is 3.7 m from any node
    np.testing.assert_allclose(obs.var[order][:, 0], [0.005, 0.01])
    correlated = grid_slopes(xy, dz, 0.01, error_correlation=1.0)
    np.testing.assert_allclose(correlated.var, 0.01)
