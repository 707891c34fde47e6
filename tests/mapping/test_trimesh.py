"""The Delaunay baseline reproduces planes inside the hull and is undefined outside it."""

import numpy as np
import pytest

from arcticnav.mapping import ElevationObs
from arcticnav.mapping.trimesh import TriMesh


def test_plane_is_reproduced_inside_and_nan_outside():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (80, 2))
    z = 2.0 + 0.3 * xy[:, 0] - 0.1 * xy[:, 1]
    mesh = TriMesh.from_observations(ElevationObs(xy, z, 1.0))
    q = np.array([[50.0, 50.0], [500.0, 50.0]])
    out = mesh.predict(q)
    assert out[0] == pytest.approx(2.0 + 15.0 - 5.0)
    assert np.isnan(out[1])
    assert mesh.contains(q).tolist() == [True, False]
    hull = mesh.hull()
    assert hull.shape[1] == 2 and len(hull) >= 3


def test_grid_is_north_up_and_interpolates_nodes():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    z = xy[:, 1].copy()  # rises to the north
    grid = TriMesh.from_observations(ElevationObs(xy, z, 1.0)).predict_grid((0, 10, 0, 10), 1.0)
    assert grid[0, 5] > grid[-1, 5]
    np.testing.assert_allclose(grid[:, 3], np.arange(9.5, 0, -1.0))


def test_collinear_points_are_rejected():
    xy = np.column_stack([np.arange(5.0), np.arange(5.0)])
    with pytest.raises(ValueError, match="triangulate"):
        TriMesh.from_observations(ElevationObs(xy, np.zeros(5), 1.0))
