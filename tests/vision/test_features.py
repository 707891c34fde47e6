"""Glacial feature front end (thesis 4.2): detectors, matching, essential-matrix consistency."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage

from arcticnav.config import FeatureConfig
from arcticnav.types import CameraModel
from arcticnav.vision.features import (
    DETECTORS,
    Features,
    bucket_quotas,
    descriptor_spec,
    detect_features,
    essential_inliers,
    match_features,
)

CAMERA = CameraModel.from_fovy(320, 240, 45.0)


def _texture(rng: np.random.Generator, shape=(240, 320), *, mean=200.0, std=25.0, blur_px=1.5) -> np.ndarray:
    """Blurred white noise: an isotropic grain with a given mean and contrast (uint8)."""
    noise = ndimage.gaussian_filter(rng.normal(size=shape), blur_px)
    noise = (noise - noise.mean()) / noise.std()
    return np.clip(mean + std * noise, 0, 255).astype(np.uint8)


def _plane_homography(camera: CameraModel, step_m: np.ndarray) -> np.ndarray:
    """Image homography of a ground plane 1 m below a camera looking down when the camera moves by ``step_m``.

    Camera frame: OpenCV (z forward = down onto the plane); plane ``n . X = d`` with n = (0, 0, 1), d = 1 m.
    A point X in camera 1 is ``X - t`` in camera 2 (no rotation), so ``x2 ~ K (I - t n^T / d) K^-1 x1``.
    """
    k = camera.matrix
    n = np.array([0.0, 0.0, 1.0])
    return k @ (np.eye(3) - np.outer(step_m, n) / 1.0) @ np.linalg.inv(k)


@pytest.fixture(scope="module")
def plane_pair():
    rng = np.random.default_rng(3)
    img1 = _texture(rng)
    step = np.array([0.05, 0.0, 0.03])  # 5 cm right, 3 cm towards the plane
    h = _plane_homography(CAMERA, step)
    img2 = cv2.warpPerspective(img1, h, (img1.shape[1], img1.shape[0]), flags=cv2.INTER_LINEAR, borderValue=200)
    return img1, img2, h


def _apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ h.T
    return p[:, :2] / p[:, 2:]


# ---------------------------------------------------------------------------------------------- contract
# (min matches, min fraction of matches that are correct, min fraction of inliers that are correct):
# the detectors with descriptors of their own and the ORB-described corners match almost perfectly; MSER
# finds few stable regions in a grain (thesis 4.2.2: "a poor fit for this domain").
_BANDS = {"sift": (150, 0.95, 0.98), "akaze": (150, 0.95, 0.98), "brisk": (150, 0.95, 0.98), "orb": (100, 0.9, 0.95),
          "gftt": (150, 0.9, 0.95), "harris": (150, 0.9, 0.95), "mser": (10, 0.6, 0.7)}


@pytest.mark.parametrize("detector", DETECTORS)
class TestDetectorContract:
    """Every detector behind :func:`detect_features` meets the same contract."""

    def test_plane_motion_gives_correct_matches_that_the_essential_matrix_keeps(self, detector, plane_pair):
        img1, img2, h = plane_pair
        cfg = FeatureConfig(detector=detector, max_features=500, clahe=False)
        a, b = detect_features(img1, cfg), detect_features(img2, cfg)
        min_matches, min_correct, min_correct_inliers = _BANDS[detector]
        pairs = match_features(a, b, ratio=0.8)
        assert len(pairs) >= min_matches, f"{detector}: only {len(pairs)} matches"
        pa, pb = a.points_px[pairs[:, 0]], b.points_px[pairs[:, 1]]
        correct = np.linalg.norm(_apply_h(h, pa) - pb, axis=1) < 2.0
        assert correct.mean() > min_correct, f"{detector}: {correct.mean():.2f} of matches agree with the homography"
        inliers = essential_inliers(pa, pb, CAMERA, threshold_px=1.0)
        assert inliers.shape == (len(pairs),) and inliers.dtype == bool
        assert inliers.mean() > 0.7  # the consistent matches dominate
        # the inliers are the correct matches, not an arbitrary majority
        assert correct[inliers].mean() > min_correct_inliers

    def test_blank_frames_give_empty_features_of_the_right_width(self, detector):
        norm, width, dtype = descriptor_spec(detector)
        for value in (0, 255):
            for clahe in (False, True):
                f = detect_features(np.full((120, 160, 3), value, np.uint8), FeatureConfig(detector=detector, clahe=clahe))
                assert len(f) == 0 and f.points_px.shape == (0, 2)
                assert f.descriptors.shape == (0, width) and f.descriptors.dtype == dtype and f.norm == norm

    def test_budget_mask_and_descriptor_spec(self, detector):
        img = _texture(np.random.default_rng(5))
        mask = np.zeros(img.shape, bool)
        mask[120:, :] = True  # ground: the lower half
        cfg = FeatureConfig(detector=detector, max_features=60, clahe=True)
        f = detect_features(img, cfg, mask)
        norm, width, dtype = descriptor_spec(detector)
        assert 0 < len(f) <= 60
        assert len(np.unique(f.points_px, axis=0)) == len(f), "two features at one location"
        assert f.descriptors.shape == (len(f), width) and f.descriptors.dtype == dtype and f.norm == norm
        assert np.all(f.points_px[:, 1] >= 119.5), "a feature lies above the ground mask"
        assert np.all((f.points_px >= 0) & (f.points_px < [img.shape[1], img.shape[0]]))


# ---------------------------------------------------------------------------------------------- detection
def test_ground_mask_excludes_a_textured_sky():
    """Mountains and clouds have the strongest texture; a ground mask must keep every feature off them."""
    rng = np.random.default_rng(7)
    img = _texture(rng, std=6.0)  # faint snow grain
    img[:100] = _texture(rng, (100, 320), mean=120.0, std=60.0)  # rough dark rock above the horizon
    mask = np.zeros(img.shape, bool)
    mask[100:] = True
    cfg = FeatureConfig(detector="sift", max_features=2000)
    unmasked = detect_features(img, cfg)
    masked = detect_features(img, cfg, mask)
    assert (unmasked.points_px[:, 1] < 100).sum() > 50  # there is something to exclude
    assert len(masked) > 0 and np.all(masked.points_px[:, 1] >= 99.5)
    assert detect_features(img, cfg, np.zeros(img.shape, bool)).points_px.shape == (0, 2)


def test_clahe_multiplies_the_features_of_faint_snow():
    """Thesis Table 4: on low-contrast snow the raw detector finds few features, CLAHE many times more."""
    img = _texture(np.random.default_rng(11), std=6.0, blur_px=1.5)  # grey std 6: overcast snow
    raw = detect_features(img, FeatureConfig(detector="sift", clahe=False, max_features=100000))
    enhanced = detect_features(img, FeatureConfig(detector="sift", clahe=True, max_features=100000))
    assert len(enhanced) >= 5 * max(len(raw), 1)


def test_rgb_and_gray_give_the_same_features_and_input_is_untouched():
    gray = _texture(np.random.default_rng(2))
    rgb = np.repeat(gray[..., None], 3, axis=2)
    before = rgb.copy()
    cfg = FeatureConfig(detector="orb", clahe=False)
    f_rgb, f_gray = detect_features(rgb, cfg), detect_features(gray, cfg)
    assert np.array_equal(rgb, before)
    assert np.allclose(f_rgb.points_px, f_gray.points_px)


@pytest.mark.parametrize(
    "image, mask",
    [
        (np.zeros((40, 40), np.float32), None),
        (np.zeros((40, 40, 2), np.uint8), None),
        (np.zeros((40, 40), np.uint8), np.ones((40, 41), bool)),
        (np.zeros((40, 40), np.uint8), np.ones((40, 40), np.uint8)),
    ],
)
def test_bad_input_raises(image, mask):
    with pytest.raises(ValueError):
        detect_features(image, FeatureConfig(), mask)


def test_features_validates_its_arrays():
    with pytest.raises(ValueError):
        Features(np.zeros((3, 2)), np.zeros((2, 32), np.uint8), cv2.NORM_HAMMING)
    with pytest.raises(ValueError):
        Features(np.zeros((3, 2)), np.zeros((3, 32), np.float32), cv2.NORM_HAMMING)
    with pytest.raises(ValueError):
        descriptor_spec("surf")  # patented, absent from the PyPI OpenCV
    with pytest.raises(ValueError):
        FeatureConfig(detector="surf")


# ---------------------------------------------------------------------------------------------- matching
def _random_features(rng: np.random.Generator, n: int, binary: bool) -> Features:
    pts = rng.uniform(0, 300, size=(n, 2))
    if binary:
        return Features(pts, rng.integers(0, 256, size=(n, 32), dtype=np.uint8), cv2.NORM_HAMMING)
    return Features(pts, rng.normal(size=(n, 128)).astype(np.float32), cv2.NORM_L2)


@pytest.mark.parametrize("binary", [True, False])
def test_matching_recovers_a_permutation_under_descriptor_noise(binary):
    rng = np.random.default_rng(4)
    a = _random_features(rng, 200, binary)
    perm = rng.permutation(200)
    desc = a.descriptors[perm].copy()
    if binary:
        flips = rng.random(desc.shape) < 0.05
        desc ^= (flips * rng.integers(1, 256, size=desc.shape)).astype(np.uint8)
    else:
        desc += 0.2 * rng.normal(size=desc.shape).astype(np.float32)
    b = Features(a.points_px[perm], desc, a.norm)
    pairs = match_features(a, b, ratio=0.8)
    assert pairs.dtype == np.intp and pairs.shape[1] == 2
    assert len(pairs) > 190
    assert np.array_equal(perm[pairs[:, 1]], pairs[:, 0])  # b[j] is a[perm[j]]
    mutual = match_features(a, b, ratio=0.8, mutual=True)
    assert set(map(tuple, mutual)) <= set(map(tuple, pairs))


def test_ratio_test_rejects_ambiguous_matches_and_mutual_prunes_many_to_one():
    rng = np.random.default_rng(8)
    base = rng.normal(size=(1, 128)).astype(np.float32)
    a = Features(np.zeros((3, 2)), np.repeat(base, 3, axis=0) + 0.01 * rng.normal(size=(3, 128)).astype(np.float32), cv2.NORM_L2)
    b = Features(np.zeros((2, 2)), np.repeat(base, 2, axis=0), cv2.NORM_L2)  # two identical candidates
    assert len(match_features(a, b, ratio=0.8)) == 0  # every match is ambiguous
    plain = match_features(a, b, ratio=1.0)
    assert len(plain) == 3  # least distance matching keeps all three, two land on the same b
    one = Features(np.zeros((1, 2)), base, cv2.NORM_L2)
    assert len(match_features(a, one, ratio=0.8)) == 3
    assert len(match_features(a, one, ratio=0.8, mutual=True)) == 1


def test_matching_edge_cases():
    rng = np.random.default_rng(9)
    a = _random_features(rng, 10, True)
    empty = Features(np.empty((0, 2)), np.empty((0, 32), np.uint8), cv2.NORM_HAMMING)
    assert match_features(a, empty).shape == (0, 2) and match_features(empty, a).shape == (0, 2)
    with pytest.raises(ValueError):
        match_features(a, _random_features(rng, 10, False))
    with pytest.raises(ValueError):
        match_features(a, a, ratio=0.0)


# ---------------------------------------------------------------------------------------------- essential
def _two_view(rng: np.random.Generator, n: int):
    """Points on rough ground seen from two camera poses: exact correspondences in pixels."""
    k = CAMERA.matrix
    pts = np.c_[rng.uniform(-3, 3, n), rng.uniform(0.2, 0.6, n), rng.uniform(2, 12, n)]  # camera 1 frame
    angle = np.radians(3.0)
    r = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([0.05, 0.0, -0.3])
    pts2 = pts @ r.T + t
    proj1 = pts @ k.T
    proj2 = pts2 @ k.T
    return proj1[:, :2] / proj1[:, 2:], proj2[:, :2] / proj2[:, 2:]


def test_essential_ransac_separates_outliers_from_a_rigid_motion():
    rng = np.random.default_rng(12)
    pa, pb = _two_view(rng, 150)
    pa += rng.normal(scale=0.2, size=pa.shape)
    pb += rng.normal(scale=0.2, size=pb.shape)
    n_out = 50
    wrong_a = rng.uniform([0, 0], [320, 240], size=(n_out, 2))
    wrong_b = rng.uniform([0, 0], [320, 240], size=(n_out, 2))
    truth = np.r_[np.ones(150, bool), np.zeros(n_out, bool)]
    inl = essential_inliers(np.r_[pa, wrong_a], np.r_[pb, wrong_b], CAMERA, threshold_px=1.0)
    assert inl[truth].mean() > 0.95  # recall
    assert inl[~truth].mean() < 0.15  # a random pair is near its epipolar line by chance only


def test_essential_inliers_edge_cases():
    rng = np.random.default_rng(13)
    pa, pb = _two_view(rng, 4)
    assert not essential_inliers(pa, pb, CAMERA).any()  # fewer than five points
    with pytest.raises(ValueError):
        essential_inliers(pa, pb[:3], CAMERA)
    with pytest.raises(ValueError):
        essential_inliers(pa, pb, CAMERA, threshold_px=0.0)
    with pytest.raises(ValueError):
        essential_inliers(np.full((6, 2), np.nan), np.zeros((6, 2)), CAMERA)


def test_essential_inliers_retries_after_a_degenerate_sample(monkeypatch):
    """OpenCV's five-point solver can assert on a degenerate sample; the call is retried on reordered
    points and the inlier flags come back in the caller's order."""
    rng = np.random.default_rng(14)
    pa, pb = _two_view(rng, 60)
    pb[-10:] = rng.uniform([0, 0], [320, 240], size=(10, 2))  # the last ten are wrong
    real = cv2.findEssentialMat
    calls = []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise cv2.error("solvePoly assertion (simulated)")
        return real(*args, **kwargs)

    monkeypatch.setattr(cv2, "findEssentialMat", flaky)
    inl = essential_inliers(pa, pb, CAMERA)
    assert len(calls) == 2
    assert inl[:50].mean() > 0.95 and inl[50:].mean() < 0.3


def test_default_config_meets_the_inlier_floor_on_enhanced_faint_snow():
    """The default front end (CLAHE + the chosen detector) keeps >= 100 consistent matches per pair on a
    faint grain (grey std 6) where raw SIFT finds almost nothing (issue 5 target, in miniature)."""
    rng = np.random.default_rng(3)
    faint = _texture(rng, std=6.0)
    h = _plane_homography(CAMERA, np.array([0.05, 0.0, 0.03]))
    faint2 = cv2.warpPerspective(faint, h, (320, 240), borderValue=200)
    cfg = FeatureConfig()
    a, b = detect_features(faint, cfg), detect_features(faint2, cfg)
    pairs = match_features(a, b, ratio=cfg.ratio, mutual=cfg.mutual)
    inl = essential_inliers(a.points_px[pairs[:, 0]], b.points_px[pairs[:, 1]], CAMERA,
                            threshold_px=cfg.ransac_threshold_px)
    assert inl.sum() >= 100


# ---------------------------------------------------------------------------------------------- grid bucketing
def _strong_bottom_weak_top(seed: int = 5) -> np.ndarray:
    """A strong grain below row 120 (near snow) and a fainter one above (far snow near the horizon)."""
    rng = np.random.default_rng(seed)
    img = _texture(rng, std=60.0)
    img[:120] = _texture(rng, (120, 320), std=25.0)
    return img


@pytest.mark.parametrize("detector", DETECTORS)
def test_grid_puts_features_in_the_weakly_textured_cells(detector):
    """Without a grid the strongest features all lie in the strong half; a grid gives the cells of the
    faint half a share (what the detector finds there), never more than the budget in all."""
    img = _strong_bottom_weak_top()
    budget = 120 if detector != "mser" else 40
    cfg = FeatureConfig(detector=detector, max_features=budget, clahe=False, min_response_frac=1e-3)
    plain = detect_features(img, cfg)
    grid = detect_features(img, cfg.model_copy(update={"grid": (4, 4)}))
    assert len(plain) <= budget and len(grid) <= budget
    top_plain = (plain.points_px[:, 1] < 120).sum()
    top_grid = (grid.points_px[:, 1] < 120).sum()
    assert top_plain <= 0.05 * budget, f"{detector}: {top_plain} strongest features in the faint half"
    assert len(grid) >= 0.95 * budget
    assert top_grid >= 0.15 * budget, f"{detector}: only {top_grid} of {len(grid)} grid features in the faint half"
    assert len(np.unique(grid.points_px, axis=0)) == len(grid)
    width, dtype = descriptor_spec(detector)[1:]
    assert grid.descriptors.shape == (len(grid), width) and grid.descriptors.dtype == dtype


def test_grid_cells_share_the_budget_evenly_when_all_are_textured():
    img = _texture(np.random.default_rng(9), std=30.0)
    f = detect_features(img, FeatureConfig(max_features=160, clahe=False, grid=(4, 2)))
    assert len(f) == 160
    cols = np.minimum((f.points_px[:, 0] * 4 / 320).astype(int), 3)
    rows = np.minimum((f.points_px[:, 1] * 2 / 240).astype(int), 1)
    per_cell = np.bincount(rows * 4 + cols, minlength=8)
    assert np.all(per_cell == 20), per_cell
    # round-robin order: every prefix of 8 k features holds k per cell (new landmarks take a prefix)
    for k in (1, 5):
        assert np.all(np.bincount((rows * 4 + cols)[: 8 * k], minlength=8) == k)


def test_empty_cells_donate_their_quota():
    """A textureless sky (top half) holds no feature; its cells' share goes to the ground cells."""
    rng = np.random.default_rng(4)
    img = _texture(rng, std=30.0)
    img[:120] = 200
    cfg = FeatureConfig(max_features=200, clahe=False)
    plain = detect_features(img, cfg)
    grid = detect_features(img, cfg.model_copy(update={"grid": (4, 4)}))
    assert len(plain) == 200 and len(grid) == 200
    assert np.all(grid.points_px[:, 1] >= 110)


def test_grid_of_one_cell_is_the_plain_budget():
    img = _strong_bottom_weak_top(6)
    for detector in ("harris", "sift"):
        cfg = FeatureConfig(detector=detector, max_features=100, clahe=False)
        a = detect_features(img, cfg)
        b = detect_features(img, cfg.model_copy(update={"grid": (1, 1)}))
        assert len(a) == len(b) == 100
        assert {tuple(p) for p in a.points_px} == {tuple(p) for p in b.points_px}


def test_min_response_frac_keeps_noise_out_of_faint_cells():
    img = _strong_bottom_weak_top(8)
    loose = detect_features(img, FeatureConfig(max_features=300, clahe=False, grid=(4, 4), min_response_frac=1e-3))
    strict = detect_features(img, FeatureConfig(max_features=300, clahe=False, grid=(4, 4), min_response_frac=0.05))
    assert (strict.points_px[:, 1] < 120).sum() < 0.5 * (loose.points_px[:, 1] < 120).sum()
    sift = FeatureConfig(detector="sift", max_features=300, clahe=False, grid=(4, 4))
    n_all = len(detect_features(img, sift))
    n_floor = len(detect_features(img, sift.model_copy(update={"min_response_frac": 0.5})))
    assert 0 < n_floor < n_all


def test_bucket_quotas_water_fill():
    assert bucket_quotas(np.array([0, 5, 100, 100]), 100).tolist() == [0, 5, 47, 47]
    assert bucket_quotas(np.array([3, 4]), 100).tolist() == [3, 4]
    assert bucket_quotas(np.array([10, 10, 10]), 0).tolist() == [0, 0, 0]
    q = bucket_quotas(np.array([7, 1, 30, 12, 0, 9]), 40)
    assert q.sum() <= 40 and np.all(q <= [7, 1, 30, 12, 0, 9])
    with pytest.raises(ValueError):
        bucket_quotas(np.array([1, -1]), 5)
    with pytest.raises(ValueError):
        bucket_quotas(np.array([1, 1]), -1)


def test_grid_config_is_validated():
    assert FeatureConfig().grid is None and FeatureConfig().min_response_frac is None
    assert FeatureConfig.model_validate({"grid": [8, 6]}).grid == (8, 6)
    for bad in ({"grid": (0, 4)}, {"grid": (3,)}, {"min_response_frac": 0.0}, {"min_response_frac": 1.0}):
        with pytest.raises(ValueError):
            FeatureConfig(**bad)
