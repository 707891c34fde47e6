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


# --------------------------------------------------------------------------------------------------
# speed work (issue 3): the fast replacements are bit-exact, and HL's rows did not move


@pytest.mark.parametrize("shape", [(180, 240), (120, 160), (37, 50), (8, 8), (5, 40), (100, 3)])
@pytest.mark.parametrize("sigmas", [(4.0, 1.5), (2.0, 1.0), (3.0, 3.0), (1.2, 0.8)])
def test_gaussian_blur_u8_is_opencv_bit_for_bit(shape, sigmas):
    import cv2

    from arcticnav.vision.horizon import gaussian_blur_u8

    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    for img in (rng.integers(0, 256, shape).astype(np.uint8), np.full(shape, 255, np.uint8),
                np.clip(rng.normal(200, 20, shape), 0, 255).astype(np.uint8)):
        expected = cv2.GaussianBlur(img, (0, 0), sigmaX=sigmas[0], sigmaY=sigmas[1])
        assert np.array_equal(gaussian_blur_u8(img, *sigmas), expected)


def test_gaussian_blur_u8_rejects_bad_input():
    from arcticnav.vision.horizon import gaussian_blur_u8

    with pytest.raises(ValueError):
        gaussian_blur_u8(np.zeros((5, 5), np.float32), 1.0, 1.0)
    with pytest.raises(ValueError):
        gaussian_blur_u8(np.zeros((5, 5), np.uint8), 0.0, 1.0)



@pytest.mark.parametrize("sizes", [(480, 640, 180, 240), (240, 320, 90, 120), (960, 1280, 180, 240),
                                   (480, 640, 120, 160), (480, 640, 240, 320), (100, 150, 37, 55),
                                   (24, 40, 9, 15), (8, 8, 3, 5), (480, 640, 480, 640), (16, 16, 1, 1)])
def test_resize_area_u8_is_opencv_bit_for_bit(sizes):
    import cv2

    from arcticnav.vision.horizon import resize_area_u8

    h0, w0, h, w = sizes
    rng = np.random.default_rng(h0 + w)
    for img in (rng.integers(0, 256, (h0, w0)).astype(np.uint8), np.full((h0, w0), 255, np.uint8),
                np.clip(rng.normal(210, 6, (h0, w0)), 0, 255).astype(np.uint8)):
        expected = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        assert np.array_equal(resize_area_u8(img, w, h), expected)


def test_resize_area_u8_rejects_bad_input():
    from arcticnav.vision.horizon import resize_area_u8

    with pytest.raises(ValueError):
        resize_area_u8(np.zeros((8, 8, 3), np.uint8), 3, 3)
    with pytest.raises(ValueError):
        resize_area_u8(np.zeros((8, 8), np.uint8), 0, 3)

def test_percentiles_match_numpy_to_the_last_bit():
    from arcticnav.vision.horizon import percentile_float, percentile_int

    rng = np.random.default_rng(7)
    for i in range(300):
        n = int(rng.integers(1, 5000))
        ints = rng.integers(0, [2, 9, 256, 3000][i % 4], n)
        floats = (rng.random(n) * 30.0).astype(np.float32 if i % 2 else np.float64)
        floats = np.maximum(floats - 10.0 * (i % 3 == 0), 0.0).astype(floats.dtype)
        qs = [0.0, 1.0, 50.0, 92.0, 95.0, 99.0, 99.9, 100.0]
        assert percentile_int(ints, qs) == [float(np.percentile(ints, q)) for q in qs]
        for q in (95, 92.0, 99.9, 1.0):
            expected = np.percentile(floats, q)
            got = percentile_float(floats, q)
            assert got == expected and got.dtype == expected.dtype
    with pytest.raises(ValueError):
        percentile_int(np.zeros(0, np.int64), 50.0)
    with pytest.raises(ValueError):
        percentile_float(np.zeros(0), 50.0)


def test_mask_from_rows_matches_the_plain_comparison():
    rng = np.random.default_rng(8)
    rows = rng.uniform(-3.0, H + 3.0, W)
    expected = np.arange(H)[:, None] >= np.clip(np.ceil(rows - 0.5), 0, H)[None, :]
    assert np.array_equal(mask_from_rows(rows, H), expected)


def _mountain_scene(seed: int):
    """A textured synthetic scene: sky gradient, a rocky ridge with a random-walk skyline, snow ground
    with grain and a faint far ground edge. Exercises candidates, weights, the greedy join and the
    refinement on more than a two-tone image."""
    rng = np.random.default_rng(seed)
    yy = np.arange(H, dtype=np.float64)[:, None]
    sky = 235.0 - 0.05 * yy + np.zeros((1, W))
    skyline = 150.0 + np.cumsum(rng.normal(0.0, 1.5, W))
    edge = 230.0 + 0.04 * (np.arange(W) - W / 2) + np.cumsum(rng.normal(0.0, 0.3, W))
    img = np.where(yy >= skyline[None, :], 110.0 + rng.normal(0.0, 14.0, (H, W)), sky)
    img = np.where(yy >= np.ceil(edge)[None, :], 205.0 + rng.normal(0.0, 8.0, (H, W)), img)
    return np.clip(img, 0, 255).astype(np.uint8)


def _golden_inputs():
    """(name, image, kwargs) of the regression set; golden rows below come from the implementation
    before the speed work (out/hl_perf/horizon_orig.py at the time)."""
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _camera_pose(8.0)
    out = []
    for name, rows in CASES.items():
        for pol in [(220, 170), (170, 220)]:
            out.append((f"{name}-{pol[0]}", two_tone(np.ceil(rows), *pol), {}))
    for seed in (0, 1, 2):
        img = _mountain_scene(seed)
        out.append((f"mountain{seed}-ground", np.repeat(img[..., None], 3, axis=2), {"camera": cam, "pose": pose}))
        out.append((f"mountain{seed}-sky", img, {"mode": "sky", "sky_cues": False}))
    return out


GOLDEN_ROWS = {  # zlib + base64 of int16 rows, from the implementation before the speed work
    "flat-220": (
        "eNo7wXBiFI44eGw0DEbhKARCADxI9A4="
    ),
    "flat-170": (
        "eNo7wXBiFI7CUTgKRyQEAEJc9BA="
    ),
    "tilted-220": (
        "eNplxoVWA0EMQNHF3eXXi7u7OxQoFHd39+LuzE7T151D7nlJXJYLWcjWcgy5hjwlHwWGQhQpxYYSlCplhnJDBSpFFapRg1rU"
        "oR4NaEQTmkULWtGm+Hc7OtCJLnSLHvSiD/0YgBuDOtuQGIZHBD+PNYJReDGGcc1rTWASU5jGDGbFnMM8FsQilrCMFaxiDevY"
        "wKbYwjZ2sOuwh31xgENxhGOd7QSnONPZzg0X2iWuhE/xb591/c+NuMWdwz0exCOe8IwXvOIN7/gQn/jCN37wCyskIDihCBPh"
        "iEAkohyiRQxiEYd4kYBEnS0JyQ4pIhVp3IB0ZCBT+QPCNaZh"
    ),
    "tilted-170": (
        "eNptwQc3FWAAANBnJqNQ+uvPquyKZCQrIiFbRkZmWRmhzArVcT5Xxb3RSPR8tjnmmme+933gQwssvLLIYksstcxHPvaJ5Vb4"
        "NKz0mVVWW2Otz63zhfU22Bg22exLW2z1lW22+9oO34SddtntW3vstc9+Bxx0KBz2nSOOOua4751w0imnww/XnHHWOeddcNGP"
        "fnLJ5XDFVdf87LobbrrlF7fdCXf96jf33PfAQ4889rs/wp+eeOqZv4zEXLwUa5zxJoSJ3jDJmyabYqpp3vK26Wb8M/PPO/+9"
        "G2b99V74G5H5pWI="
    ),
    "broken-220": (
        "eNqF01cSwjAMBFDufwp674ROKKHXBE5Exkk8u5EC80b+8octaZ2cExoLE8VUmCnmwkKxFFYK1xRaC5sftoqdygtFZ2Kf6aA4"
        "CifFWbgIV8VNcRcewtMUeyl8UyjI9FZ8/uDbQXxGfFMIX4Yvx5/hv7kv3DnsLPad54Jzw6ny3L2UZHd4v7J2MdpWV4Ebz5nA"
        "xGCiOHGYSMwrJ9oBIzAkA9AHPdIlHatNWhmaoEHqsZpQBRWrnFKyioqClbe+eKPa8w=="
    ),
    "broken-170": (
        "eNqF01duAlEQRFH2vwoMNjkzJAM2OecVYckSukU1QufnfYxm3nRXJankT8d0TS/QNwPzHRiakRkHfswvTq9MAlMzM/PAwizN"
        "KrA2G7M1u8DeHHByx8ApcA5czDV0e0Of1jfye3oj3ph/pH/P2ej0OFtOXjfDvXGL/9uNMqApYYaYMM0gM6uZZubZCG0MG6WN"
        "Yx/ZV+1zAm1oiSY0RB1qUH2pIspQgqIoQF7k4As+RfYh8/Ah0k/up/fa+w=="
    ),
    "mountain0-ground": (
        "eNqt0kkOgCAMBVDuf0NxQBBFbyGJQ6p8bEXzNgQKLRStdFRBOqMWak50/EYrQLM8VXHEd4CJup8ZqGR/ryzDEXwEjnRCtlAP"
        "fH2j+1/g1nP9f9dDI7wHvg+qhXY5ffEh8tG48xfb3FQokHH+pJCYE8vFzAgC3F6c+V5D7tQtZgX9EDG9"
    ),
    "mountain0-sky": (
        "eNpNU4l2gkAMzH9rRURUFA9KvaDWilc/s5NJdvXNyyabzebYgb3sZC8HyJ5WsGugko2siQqo5ROoqSvCTjeA2RXv1LJlpp0c"
        "pQXO8gM5y++bPgGt6xMjwlknF4pandyBG9Bhr/6bXOl7And5YP2jdXX/lbEaqbnODrXUd+WdC/Bg3o4IfV28wsXjHqzyxP7G"
        "ujfXnXejWVv55oyNT9Jyml/vXruyXs6c9cfXE24ZGq6t52koR3JwpOgrHmg1Map1O+iQV88O8DVYd8AXOFlFdmqH+rdkaMuo"
        "nVsm26i/eLJnfE3eKzD8SVSylBJYSCEzygTQdUrk3BWwxrBzrAEZxXyZjCCKNFrZmyfIkDIAUmLg9kgSiJ5lzDVitcy7mHi9"
        "Uaw5dtHTGbvUE8uQMKdqsxLkT7BPKYnroXdgtQfyAfQheqvP+CG7TX1NvbpV1jfK2V2Bt1viNVfA6w+yP8oY079J37dkzJJY"
        "sGu9rS+eOybc2TzjWCX3ilmcUXvQnjJnIo+MhLeZ8NWmvG+8TZl5jsoK66IkrzOioH9OLDhT6TEluy28t5nHhKlt5rXPunbf"
        "ymFZLHMRq00jV4H912yGlPwpAz1wYlwkzmmfPPUA1QP/cnT+f3+NZc0="
    ),
    "mountain1-ground": (
        "eNqt0dsSgBAQBmDv/3wlnXQ+PEZNKjaWVc13wfAP1hasAPIHccuiCJTOcJYGcQf7No6iJ5WUzMwmkeJrdtWj/vPqFOyf2UnY"
        "4fJHlYGae68GJFAHfTv57Stx0uLbbYD2oSPrPajJIVpPcGVHxERan3bzYTlHNddWYAP7DiWk"
    ),
    "mountain1-sky": (
        "eNpNk4tWwjAMhvOgCsgYFy/IxcEYqIDTI6DgDRGf1j9/0s3znSRtkqZd2h3kR45yoFY5yq8TxupXDhh9yxf5BGr3EFulsQPY"
        "0//xD8svRbX6P+VddvIGUb0Fb5ypfmdsB5/qV9nIC7SxLVYFzwaskWE5umrDeiE/jEONlWdr1TVYuazlGTyBR3mAlKgvh83h"
        "X8qCein3YA7MLkDODCPHXLPmzNf5klWfWPGBNayOVlowew6PxXPm2465Zy98rzti9hZMQSYToHokY5DAJjKUG0qfti8DF6VH"
        "fe10wZVcgA45h7QhMUct+pqwbdCiKE1pgIi6SWJK26M2a3GFVbW6beZGiMVcXwdnUgUVyBmpUdd9VsW8IqeMV31UkRPYU85r"
        "jFSYVyW6tkZd5w6RzyP3xH46sy2KnTR4GxDLbnBFw/06tjPZ+eoFEQkd0bodfm/om31t7P1Q3zm63vXuX5IubqOP2xryJu02"
        "R8Ss3mdCRq7HkuLep3gJ9iJm4K54JVPOM8oEuRNmZyDlytRrpx7NoDOvonrCfRNm6X4polOP3RZ7lnuXJ7E3qv/Gku87UM70"
        "3wh/z/yfZ+YvOeEb7oFrf63anQEYeg+GGN+wW312bVD0J+X3Wde0mp1txrPbH6P6DwOvLlo="
    ),
    "mountain2-ground": (
        "eNq10UkOgCAMBVDuf0RUFHFC5Q4mxChDCxRj3gYa+qnCGXc0WW2gC3YxUSB9tkeJQm7PAJIPdx3ye3KZcbafItmIUCCsrtiE"
        "mK3FEVfg+nrbKmnEXuiwzl8cJG+fyfoylSGr+WLsLspU2J+ivS0VlKSLpGa5AG2hQBY="
    ),
    "mountain2-sky": (
        "eNpdUQlT4mAMzS91FaigsCjDeCu3RXQcpfSk6v7VfXlJCzhvcnw5XpI2k1QSiSSGTSUDTGd8p26TvajqBNigx+K5I3PkrFNd"
        "0BbMboFSvuQf8EP5of1GVCsL2JI1JTvMqyLarTVbSvVSZNxvgxtso7yutN7cq3Y8O+bC78s4UaXkjmU9ya7Z+rs4uDL3S1N+"
        "v43PTw60RtfMqI3oWy7yrog19o1jz5nEqF4zu2FtTL6EtXZV6vvFfkOB3b8pW78u2fuPxhdx4lo+5UPeoc1T/13egBWwlBcg"
        "JBbyDISQJWOqFzKXGaTCFJgfYIr8jNGQ/XNyhOy3yDOzM6+bysRFXyNgTDwBaq3C/Ak7jWNJWckrobu/OFaU8GDHakubqaJs"
        "c9yz4J2hM9j9FbtdveQVirHvqhhj04lvO8J+D3JP3HHzJ3kERtx7SrEeu+wR1XdyS9zItVzJUAZyIZeA6kEtA8ZVD1F1/Qs3"
        "YLGZxmNcxjckQx/dffkrPeoL59dYz+Nd6D79LtCTc+ourKEtZ9BW3a93NFbNn0mHCOjrS6Utp4g05ARoAg1IC7E20EFlAHS8"
        "7pQvs83aa9V9Jg2+lSUgWoi0qHVGQ47lD+QY/pFPDcje4cxgr6vJnv+8/Emc"
    ),
}


def _decode_rows(blob: str) -> np.ndarray:
    import base64
    import zlib

    return np.frombuffer(zlib.decompress(base64.b64decode(blob)), dtype=np.int16).astype(np.float64)


@pytest.mark.parametrize("name", list(GOLDEN_ROWS))
def test_rows_unchanged_by_the_speed_work(name):
    # issue 3: faster HL must keep its results: identical, or within 1 px on >= 99 % of the columns
    image, kwargs = {n: (img, kw) for n, img, kw in _golden_inputs()}[name]
    # the golden rows predate the one-row snap and the foot skip of the later round (both ground mode;
    # tests/vision/test_horizon_regions.py checks them): compare with them off
    res = extract_horizon(image, **kwargs, snap_px=0, foot_depth_px=0)
    golden = _decode_rows(GOLDEN_ROWS[name])
    assert not res.degraded
    assert np.mean(np.abs(res.rows - golden) <= 1.0) >= 0.99
    assert np.mean(res.rows == golden) >= 0.95


RENDERED_GOLDEN_ROWS = {  # plateau/whiteout seed 11 frame 0 (the benchmark frame), before the speed work
    "ground": (
        "eNprZWjFC9uGDGwfBrBthMNWGsKhGSLtIwYOTPgCADEoT6k="
    ),
    "sky": (
        "eNr7wPBhFI7CUTgKRyQEALUCWB8="
    ),
}


@pytest.mark.slow
def test_rendered_rows_unchanged_by_the_speed_work():
    from arcticnav.eval.roi import render_site_frames

    image, truth, camera, pose = render_site_frames("plateau", "whiteout", seed=11, n_frames=1)[0]
    for mode, kwargs in (("ground", {"camera": camera, "pose": pose}), ("sky", {"sky_cues": False})):
        res = extract_horizon(image, mode=mode, **kwargs, snap_px=0, foot_depth_px=0)
        golden = _decode_rows(RENDERED_GOLDEN_ROWS[mode])
        assert np.mean(np.abs(res.rows - golden) <= 1.0) >= 0.99
    assert 100 * np.mean(extract_horizon(image, camera=camera, pose=pose).mask != truth) <= 0.1  # 0.03 % before
