"""Small geometry helpers shared across the stack."""

import numpy as np

from arcticnav.geometry import in_box, path_distance


def test_path_distance_is_the_cumulative_length_in_any_dimension():
    np.testing.assert_allclose(path_distance([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]]), [0.0, 5.0, 6.0])
    np.testing.assert_allclose(path_distance([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0]]), [0.0, 3.0])
    # a circle's polygon approaches its circumference
    a = np.linspace(0.0, 2.0 * np.pi, 10001)
    assert abs(path_distance(np.column_stack([np.cos(a), np.sin(a)]))[-1] - 2.0 * np.pi) < 1e-6
    # one point and none: length 0
    assert path_distance(np.zeros((1, 2))).tolist() == [0.0]
    assert path_distance(np.zeros((0, 2)))[-1] == 0.0


def test_in_box_includes_the_edges():
    xy = np.array([[0.0, 0.0], [1.0, 1.0], [1.0001, 0.5], [0.5, -0.1]])
    assert in_box(xy, (0.0, 1.0, 0.0, 1.0)).tolist() == [True, True, False, False]
