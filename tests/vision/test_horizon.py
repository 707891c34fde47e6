"""Horizon-line extraction (thesis 3.1.4): analytic images, hand-computed weights, bad input."""

import numpy as np
import pytest

from arcticnav.geometry import matrix_to_quat
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.horizon import (
    candidate_weights,
    extract_horizon,
    mask_from_rows,
    predicted_horizon_rows,
    seed_region_mask,
    seed_statistics,
)

H, W = 480, 640


def two_tone(rows, top=220, bottom=170, noise=6.0, seed=0):
    rng = np.random.default_rng(seed)
    img = np.where(np.arange(H)[:, None] >= np.ceil(rows)[None, :], float(bottom), float(top))
    img = img + rng.normal(0.0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


COLS = np.arange(W, dtype=np.float64)
CASES = {
    "flat": np.full(W, 200.0),
    "tilted": 150.0 + 0.2 * COLS,
    "broken": np.where(COLS < 300, 180.0 + 0.1 * COLS, 210.0 - 0.15 * (COLS - 300)),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("polarity", [(220, 170), (170, 220)])
def test_known_horizon_within_2px(name, polarity):
    rows = np.ceil(CASES[name])
    img = two_tone(rows, *polarity)
    res = extract_horizon(np.repeat(img[..., None], 3, axis=2))
    assert not res.degraded
    err = np.abs(res.rows - rows)
    assert np.median(err) <= 2.0 and np.mean(err) <= 2.0
    assert np.percentile(err, 95) <= 3.0
    assert res.mask.shape == (H, W) and res.mask.dtype == bool
    assert np.mean(res.mask != mask_from_rows(rows, H)) < 0.005


@pytest.mark.parametrize("name", ["flat", "broken"])
def test_sky_mode_finds_the_same_line(name):
    rows = np.ceil(CASES[name])
    res = extract_horizon(two_tone(rows), mode="sky")
    assert np.median(np.abs(res.rows - rows)) <= 2.0


def test_native_resolution_small_image():
    rows = np.full(160, 50.0)
    rng = np.random.default_rng(3)
    img = np.where(np.arange(120)[:, None] >= rows[None, :], 120.0, 200.0) + rng.normal(0, 4, (120, 160))
    res = extract_horizon(np.clip(img, 0, 255).astype(np.uint8))
    assert np.median(np.abs(res.rows - rows)) <= 1.0


def test_weights_match_hand_computation():
    # 40 x 40 image: sky 200 above row 20, ground 100 below; one segment on the boundary line y=19,
    # one inside the ground at y=30. Seed statistics: all ground -> Q_S = (100, 100, 100).
    img = np.full((40, 40), 200, np.uint8)
    img[20:] = 100
    seed = seed_region_mask(40, 40)
    stats = seed_statistics(img, seed)
    assert (stats["q1"], stats["median"], stats["q3"]) == (100.0, 100.0, 100.0)
    segs = np.array([[5.0, 19.0, 35.0, 19.0], [10.0, 30.0, 30.0, 30.0]])
    pred = np.full(40, 20.0)  # predicted line at y = 19.5
    alpha = 1.0 / (np.sqrt(3.0) * 100.0)
    w = candidate_weights(img, segs, seed_stats=stats, predicted_rows=pred, sigma_dist_px=5.0, band_px=3, alpha=alpha)
    np.testing.assert_allclose(w["len"], [30 / 40, 20 / 40])  # eq 11
    np.testing.assert_allclose(w["below"], [1.0, 1.0])  # eq 12: B is ground for both
    # eq 13: U of the boundary segment is sky: ||(200,200,200) - (100,100,100)|| * alpha = 1; inside ground 0
    np.testing.assert_allclose(w["above"], [1.0, 0.0], atol=1e-12)
    # eqs 14-15: A requires Q1 < I < Q3 strictly, and Q1 == Q3 here, so no pixel is "white": W_column 0
    np.testing.assert_allclose(w["column"], [0.0, 0.0])
    # eq 16: G(19.5 - 19) = exp(-0.5 (0.5/5)^2), G(19.5 - 30)
    np.testing.assert_allclose(w["dist"], [np.exp(-0.5 * 0.01), np.exp(-0.5 * (10.5 / 5) ** 2)])
    np.testing.assert_allclose(w["total"], w["len"] * w["below"] * w["above"] * w["column"] * w["dist"])


def test_column_weight_counts_seed_coloured_pixels_below():
    # ground alternates 90/100/110 -> Q_S = (90, 100, 110), A true only at 100: a third of the pixels.
    img = np.full((60, 30), 230, np.uint8)
    img[30:] = np.array([90, 100, 110], np.uint8)[np.arange(30) % 3][None, :]
    stats = seed_statistics(img, seed_region_mask(60, 30))
    assert (stats["q1"], stats["median"], stats["q3"]) == (90.0, 100.0, 110.0)
    w = candidate_weights(img, np.array([[0.0, 29.0, 29.0, 29.0]]), seed_stats=stats,
                          predicted_rows=np.full(30, 30.0), sigma_dist_px=5.0, band_px=3, alpha=0.01)
    # samples at 16 columns; count of A over rows >= 29 (30 ground rows) divided by 31 rows
    cols = np.round(np.linspace(0, 29, 16)).astype(int)
    expected = sum(30 if c % 3 == 1 else 0 for c in cols) / (16 * 31)
    np.testing.assert_allclose(w["column"], [expected])


def _camera_pose(pitch_down_deg):
    p = np.radians(pitch_down_deg)
    right = np.array([0.0, -1.0, 0.0])
    forward = np.array([np.cos(p), 0.0, -np.sin(p)])
    return Pose(np.zeros(3), matrix_to_quat(np.column_stack([right, np.cross(forward, right), forward])))


def test_predicted_horizon_of_a_pitched_camera():
    cam = CameraModel.from_fovy(W, H, 45.0)
    rows = predicted_horizon_rows(cam, _camera_pose(10.0))
    expected = cam.cy_px - cam.fy_px * np.tan(np.radians(10.0)) + 0.5
    np.testing.assert_allclose(rows, expected, atol=1e-6)
    assert predicted_horizon_rows(cam, _camera_pose(90.0)) is None  # looking straight down


@pytest.mark.parametrize("bad", [np.zeros((0, 5), np.uint8), np.zeros((10, 10), np.float64), np.zeros((5, 5, 4), np.uint8)])
def test_bad_input_raises(bad):
    with pytest.raises(ValueError):
        extract_horizon(bad)


def test_unknown_mode_raises():
    with pytest.raises(ValueError, match="mode"):
        extract_horizon(np.zeros((10, 10), np.uint8), mode="clouds")


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (7, 1), (3, 3, 3)])
def test_tiny_images_degrade_but_stay_valid(shape):
    res = extract_horizon(np.full(shape, 128, np.uint8))
    assert res.rows.shape == (shape[1],) and res.mask.shape == shape[:2]
    assert res.mask.any()


def test_all_white_frame_degrades_to_prediction():
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _camera_pose(10.0)
    img = np.full((H, W, 3), 255, np.uint8)
    res = extract_horizon(img, camera=cam, pose=pose)
    assert res.degraded and "predicted" in res.reason
    np.testing.assert_allclose(res.rows, predicted_horizon_rows(cam, pose))
    assert res.mask.any() and not res.mask.all()
    prev = np.full(W, 300.0)
    res2 = extract_horizon(img, previous_rows=prev)
    assert res2.degraded and "previous" in res2.reason
    np.testing.assert_allclose(res2.rows, prev)


def test_input_not_mutated():
    img = two_tone(np.full(W, 200.0))
    before = img.copy()
    extract_horizon(img, mode="sky")
    assert np.array_equal(img, before)


@pytest.mark.slow
def test_rendered_whiteout_frame():
    from arcticnav.eval.roi import render_site_frames

    image, truth, camera, pose = render_site_frames("plateau", "whiteout", seed=11, n_frames=1)[0]
    res = extract_horizon(image, camera=camera, pose=pose)
    assert 100 * np.mean(res.mask != truth) <= 2.5


def test_refine_rows_snaps_a_coarse_line_to_the_edge():
    from arcticnav.vision.horizon import refine_rows

    truth = np.ceil(CASES["broken"])
    img = two_tone(truth)
    coarse = truth + np.where(COLS < 320, 4.0, -5.0)  # off by several pixels, both ways
    refined = refine_rows(img, coarse, radius_px=7)
    assert np.median(np.abs(refined - truth)) <= 0.5
    assert np.mean(np.abs(refined - truth)) <= 1.0


def test_refine_rows_keeps_the_line_without_an_edge():
    from arcticnav.vision.horizon import refine_rows

    rng = np.random.default_rng(5)
    img = np.clip(200 + rng.normal(0, 1.0, (H, W)), 0, 255).astype(np.uint8)
    coarse = np.full(W, 240.0)
    refined = refine_rows(img, coarse, radius_px=7)
    assert refined.shape == (W,) and np.all(np.abs(refined - coarse) <= 7)


def _fog_ramp_image(first_ground_row: int, ramp: tuple[int, ...], *, sky: int, ground: int, grain: float):
    rng = np.random.default_rng(3)
    img = np.full((H, W), float(sky))
    img[first_ground_row:] = ground + rng.normal(0.0, grain, (H - first_ground_row, W))
    for j, level in enumerate(ramp):  # far ground fading into the fog: a ramp of a few rows
        img[first_ground_row + j] = level
    return np.clip(img, 0, 255).astype(np.uint8)


def test_refine_rows_starts_the_ground_at_the_top_of_a_fog_ramp():
    from arcticnav.vision.horizon import refine_rows

    # white-out: sky 233 over snow 214 through two faint rows (226, 223), as rendered on the plateau
    img = _fog_ramp_image(200, (226, 223), sky=233, ground=214, grain=1.0)
    refined = refine_rows(img, np.full(W, 203.0), radius_px=7)
    assert np.median(refined) == 200.0
    assert np.mean(refined == 200.0) >= 0.9


def test_refine_rows_ignores_a_ramp_under_a_dark_textured_background():
    from arcticnav.vision.horizon import refine_rows

    # a dark mountain face brightening towards its foot is not a fog ramp: keep the steepest step
    rng = np.random.default_rng(4)
    img = np.full((H, W), 214.0) + rng.normal(0.0, 1.0, (H, W))
    img[:200] = 100.0 + rng.normal(0.0, 12.0, (200, W))
    img[196:200] += np.array([10.0, 20.0, 30.0, 40.0])[:, None]
    refined = refine_rows(np.clip(img, 0, 255).astype(np.uint8), np.full(W, 203.0), radius_px=7)
    assert np.median(refined) == 200.0


def test_full_resolution_refinement_beats_the_work_copy():
    rows = np.ceil(CASES["tilted"])
    img = two_tone(rows)
    coarse = extract_horizon(img, refine_px=0)
    fine = extract_horizon(img)
    assert np.mean(np.abs(fine.rows - rows)) <= np.mean(np.abs(coarse.rows - rows))
    assert np.mean(np.abs(fine.rows - rows)) <= 1.0


def test_dist_weight_tail_hand_computed():
    img = np.full((40, 40), 200, np.uint8)
    img[20:] = 100
    stats = seed_statistics(img, seed_region_mask(40, 40))
    segs = np.array([[5.0, 19.0, 35.0, 19.0], [10.0, 4.0, 30.0, 4.0]])
    pred = np.full(40, 20.0)  # line at 19.5
    w = candidate_weights(img, segs, seed_stats=stats, predicted_rows=pred, sigma_dist_px=2.0, band_px=3,
                          alpha=0.01, dist_tail=0.2, sigma_tail_px=10.0)
    near = np.exp(-0.5 * (0.5 / 2.0) ** 2)
    far = max(np.exp(-0.5 * (15.5 / 2.0) ** 2), 0.2 * np.exp(-0.5 * (15.5 / 10.0) ** 2))
    np.testing.assert_allclose(w["dist"], [near, far])


def test_pose_prediction_prefers_the_faint_ground_edge_over_a_ridge():
    # A faint ground edge at the predicted horizon, a strong dark ridge 30 px above it.
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _camera_pose(10.0)
    pred = predicted_horizon_rows(cam, pose)
    edge = int(round(pred[0]))
    rng = np.random.default_rng(2)
    img = np.full((H, W), 228.0)
    img[edge:] = 214.0  # ground, faint step to the fog above it
    img[edge - 60:edge - 30] = 120.0  # rock band of a distant ridge
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    res = extract_horizon(img, camera=cam, pose=pose)
    assert np.median(np.abs(res.rows - edge)) <= 2.0
