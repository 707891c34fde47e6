"""Data association: descriptor distances, candidates, the 3-sigma gate and conflict resolution."""

import cv2
import numpy as np
import pytest

from arcticnav.localization.association import (
    _nearest_candidates_numpy,
    associate,
    association_log_likelihood,
    descriptor_distances,
    nearest_candidates,
    resolve_conflicts,
)


def test_descriptor_distances_match_brute_force():
    rng = np.random.default_rng(0)
    a = rng.random((5, 16)).astype(np.float32)
    b = rng.random((7, 16)).astype(np.float32)
    d = descriptor_distances(a, b, cv2.NORM_L2)
    np.testing.assert_allclose(d, np.linalg.norm(a[:, None] - b[None], axis=2), rtol=1e-4, atol=1e-4)
    ha = rng.integers(0, 256, (4, 32), dtype=np.uint8)
    hb = rng.integers(0, 256, (6, 32), dtype=np.uint8)
    dh = descriptor_distances(ha, hb, cv2.NORM_HAMMING)
    brute = np.array([[cv2.norm(x, y, cv2.NORM_HAMMING) for y in hb] for x in ha])
    np.testing.assert_array_equal(dh, brute)
    with pytest.raises(ValueError):
        descriptor_distances(a, b[:, :8], cv2.NORM_L2)


def test_nearest_candidates_are_sorted_and_thresholded():
    d = np.array([[5.0, 1.0, 3.0, 9.0], [8.0, 7.0, 9.5, 9.9]])
    idx, dist = nearest_candidates(d, 3, max_distance=8.5)
    assert idx[0].tolist() == [1, 2, 0]
    assert idx[1].tolist() == [1, 0, -1]
    assert np.isinf(dist[1, 2])
    idx, _ = nearest_candidates(d[:, :2], 3, max_distance=100)
    assert idx.shape == (2, 3) and idx[0, 2] == -1
    # the compiled top-k agrees with the argpartition reference
    rng = np.random.default_rng(1)
    big = rng.random((40, 30))
    for k in (1, 4):
        fast = nearest_candidates(big, k, max_distance=0.5)
        ref = _nearest_candidates_numpy(big, k, max_distance=0.5)
        np.testing.assert_array_equal(fast[0], ref[0])
        np.testing.assert_allclose(fast[1], ref[1])


def _scene():
    """Two particles, three slots, features: one near slot 0's prediction, one far from everything."""
    predicted = np.array([[[100.0, 100.0], [300.0, 200.0], [50.0, 400.0]]] * 2)
    predicted[1] += 20.0  # particle 1 predicts everything 20 px off
    cov = np.broadcast_to(4.0 * np.eye(2), (2, 3, 2, 2)).copy()  # sigma 2 px
    features = np.array([[101.0, 99.0], [500.0, 50.0], [300.5, 200.5], [303.0, 202.0]])
    return predicted, cov, features


def test_gate_then_descriptor():
    predicted, cov, features = _scene()
    visible = np.ones((2, 3), bool)
    # slot 1: feature 3 is nearer in descriptor space but feature 2 is nearer in the image; both gated
    cand = np.array([[0, 1, -1], [3, 2, -1], [1, -1, -1]])
    cand_d = np.array([[10.0, 50.0, np.inf], [5.0, 20.0, np.inf], [30.0, np.inf, np.inf]])
    feat, d2 = associate(predicted, cov, visible, features, cand, cand_d, gate_sigma=3.0)
    assert feat[0].tolist() == [0, 3, -1]  # slot 1 takes the descriptor-nearest gated feature
    assert feat[1].tolist() == [-1, -1, -1]  # 20 px away is outside 3 sigma = 6 px
    assert d2[0, 0] == pytest.approx((1 + 1) / 4.0)
    visible[0, 0] = False
    feat, _ = associate(predicted, cov, visible, features, cand, cand_d, gate_sigma=3.0)
    assert feat[0, 0] == -1


def test_one_feature_goes_to_one_landmark():
    predicted = np.array([[[100.0, 100.0], [102.0, 100.0]]])
    cov = np.broadcast_to(16.0 * np.eye(2), (1, 2, 2, 2)).copy()
    features = np.array([[101.0, 100.0]])
    cand = np.array([[0], [0]])
    cand_d = np.array([[40.0], [20.0]])
    feat, _ = associate(predicted, cov, np.ones((1, 2), bool), features, cand, cand_d, gate_sigma=3.0)
    assert feat[0].tolist() == [-1, 0]  # the lower descriptor distance wins
    # the compiled resolver agrees
    feature = np.array([[0, 0]], dtype=np.intp)
    d2 = np.array([[0.1, 0.1]])
    resolve_conflicts(feature, d2, np.array([[40.0], [20.0]]), 1)
    assert feature[0].tolist() == [-1, 0] and np.isnan(d2[0, 0])


def test_association_likelihood_is_eq_47():
    z = np.array([[4.0, 1.0], [1.0, 9.0]])
    d2 = 2.5
    expected = -0.5 * d2 - 0.5 * np.log(np.linalg.det(2 * np.pi * z))
    assert association_log_likelihood(np.array(d2), z) == pytest.approx(expected)
