"""Lucas-Kanade feature tracks (vision/tracks.py) on a synthetic textured ground plane."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from arcticnav.config import TrackerConfig
from arcticnav.geometry import quat_from_euler, quat_to_matrix
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.tracks import (
    FeatureTracker,
    flat_horizon_row,
    ground_homography,
    ground_range_row,
    predict_flat_ground,
)

CAMERA = CameraModel.from_fovy(640, 480, 45.0)
#: the simulator's mount: 0.3 m ahead, 0.24 m up, pitched 10 degrees down
CAMERA_IN_BASE = Pose(
    np.array([0.3, 0.0, 0.24]),
    np.array([0.4545194776720437, -0.541675220419702, 0.541675220419702, -0.4545194776720437]),
)
BASE_HEIGHT_M = 0.16
TEXEL_M = 0.02
EXTENT_M = (-5.0, 25.0)  # the texture covers x, y in this range


def _texture(seed: int = 0) -> np.ndarray:
    """Blurred random blobs (a few cm across) on the ground, float32 in [0, 255]."""
    rng = np.random.default_rng(seed)
    n = round((EXTENT_M[1] - EXTENT_M[0]) / TEXEL_M)
    tex = cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), 2.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return (40.0 + 200.0 * tex).astype(np.float32)


def _camera(x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    r_wb = quat_to_matrix(quat_from_euler(0.0, 0.0, yaw))
    cam = np.array([x, y, BASE_HEIGHT_M]) + r_wb @ CAMERA_IN_BASE.position_m
    return cam, r_wb @ quat_to_matrix(CAMERA_IN_BASE.orientation_wxyz)


def _render(texture: np.ndarray, x: float, y: float, yaw: float, supersample: int = 2) -> np.ndarray:
    """The ground plane z = 0 seen from base_link at (x, y, 0.16), heading ``yaw``; grey sky above."""
    cam, r_wc = _camera(x, y, yaw)
    s = supersample
    u, v = np.meshgrid((np.arange(CAMERA.width_px * s) + 0.5) / s - 0.5, (np.arange(CAMERA.height_px * s) + 0.5) / s - 0.5)
    rays = np.stack([(u - CAMERA.cx_px) / CAMERA.fx_px, (v - CAMERA.cy_px) / CAMERA.fy_px, np.ones_like(u)], -1) @ r_wc.T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(rays[..., 2] < -1e-6, -cam[2] / rays[..., 2], -1.0)
    gx = cam[0] + lam * rays[..., 0]
    gy = cam[1] + lam * rays[..., 1]
    map_x = ((gx - EXTENT_M[0]) / TEXEL_M - 0.5).astype(np.float32)
    map_y = ((gy - EXTENT_M[0]) / TEXEL_M - 0.5).astype(np.float32)
    img = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=200.0)
    img[lam <= 0] = 200.0
    img = cv2.resize(img, (CAMERA.width_px, CAMERA.height_px), interpolation=cv2.INTER_AREA)
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _true_pixels(points_px: np.ndarray, first: tuple[float, float, float], second: tuple[float, float, float]) -> np.ndarray:
    """Where ground pixels of the first view appear in the second (exact geometry)."""
    c0, r0 = _camera(*first)
    c1, r1 = _camera(*second)
    rays = np.column_stack([points_px, np.ones(len(points_px))]) @ np.linalg.inv(CAMERA.matrix).T @ r0.T
    ground = c0 + (-c0[2] / rays[:, 2])[:, None] * rays
    pc = (ground - c1) @ r1
    return pc[:, :2] / pc[:, 2:3] * [CAMERA.fx_px, CAMERA.fy_px] + [CAMERA.cx_px, CAMERA.cy_px]


#: corners where the synthetic ground is sharp (nearer than ~7 m: the plain texture aliases farther away)
CONFIG = TrackerConfig(horizon_margin_px=40.0, min_corner_range_m=1.5)


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    return _texture()


def test_tracks_follow_a_textured_plane_within_half_a_pixel(texture):
    first, second = (0.0, 0.0, 0.0), (0.5, 0.0, np.radians(1.5))  # 0.5 m and 1.5 deg: one 2 Hz frame at 1 m/s
    tracker = FeatureTracker(CONFIG)
    a = tracker.track(_render(texture, *first), CAMERA, CAMERA_IN_BASE)
    assert len(a) >= 150 and np.all(a.ages == 0)
    assert len(np.unique(a.track_ids)) == len(a)
    b = tracker.track(_render(texture, *second), CAMERA, CAMERA_IN_BASE, motion=(0.5, np.radians(1.5)))
    followed = b.ages == 1
    # the followed tracks keep their ids and come first; the rest are new
    assert np.all(followed[: followed.sum()]) and np.all(b.ages[followed.sum():] == 0)
    assert set(b.track_ids[followed]) <= set(a.track_ids)
    assert not set(b.track_ids[~followed]) & set(a.track_ids)
    where = {t: i for i, t in enumerate(a.track_ids)}
    p0 = a.features.points_px[[where[t] for t in b.track_ids[followed]]]
    truth = _true_pixels(p0, first, second)
    inside = np.all((truth > 10) & (truth < [CAMERA.width_px - 10, CAMERA.height_px - 10]), axis=1)
    err = np.linalg.norm(b.features.points_px[followed] - truth, axis=1)
    # most corners that stay in view are followed (the ground moves 10-80 px per frame here) ...
    survivors = np.isin(a.track_ids, b.track_ids)
    stay = np.all((_true_pixels(a.features.points_px, first, second) > 10)
                  & (_true_pixels(a.features.points_px, first, second) < [630, 470]), axis=1)
    assert survivors[stay].mean() > 0.8
    # ... and within half a pixel of the true image motion
    assert np.median(err) < 0.2
    assert np.percentile(err[inside], 95) < 0.5


def test_without_the_ground_warp_plain_lucas_kanade_loses_most_near_tracks(texture):
    first, second = (0.0, 0.0, 0.0), (0.5, 0.0, 0.0)
    plain = FeatureTracker(CONFIG.model_copy(update={"flow_prior": False, "pyramid_levels": 3}))
    a = plain.track(_render(texture, *first), CAMERA, CAMERA_IN_BASE)
    b = plain.track(_render(texture, *second), CAMERA, CAMERA_IN_BASE, motion=(0.5, 0.0))
    followed = b.ages == 1
    where = {t: i for i, t in enumerate(a.track_ids)}
    p0 = a.features.points_px[[where[t] for t in b.track_ids[followed]]]
    err = np.linalg.norm(b.features.points_px[followed] - _true_pixels(p0, first, second), axis=1)
    good = np.sum(err < 0.5)
    warped = FeatureTracker(CONFIG)
    warped.track(_render(texture, *first), CAMERA, CAMERA_IN_BASE)
    c = warped.track(_render(texture, *second), CAMERA, CAMERA_IN_BASE, motion=(0.5, 0.0))
    assert (c.ages == 1).sum() > 1.5 * good


def test_black_frames_give_no_tracks_and_end_them(texture):
    tracker = FeatureTracker(CONFIG)
    black = np.zeros((CAMERA.height_px, CAMERA.width_px, 3), np.uint8)
    out = tracker.track(black, CAMERA, CAMERA_IN_BASE)
    assert len(out) == 0 and out.features.points_px.shape == (0, 2)
    out = tracker.track(black, CAMERA, CAMERA_IN_BASE, motion=(0.5, 0.0))
    assert len(out) == 0
    seen = tracker.track(_render(texture, 0.0, 0.0, 0.0), CAMERA, CAMERA_IN_BASE, motion=(0.5, 0.0))
    assert len(seen) > 100 and np.all(seen.ages == 0)
    gone = tracker.track(black, CAMERA, CAMERA_IN_BASE, motion=(0.0, 0.0))
    assert len(gone) == 0  # nothing to follow on a black frame
    again = tracker.track(_render(texture, 0.0, 0.0, 0.0), CAMERA, CAMERA_IN_BASE, motion=(0.0, 0.0))
    assert np.all(again.ages == 0) and again.track_ids.min() > seen.track_ids.max()  # ids are never re-used


def test_bad_input_is_a_value_error():
    tracker = FeatureTracker(CONFIG)
    with pytest.raises(ValueError):
        tracker.track(np.zeros((480, 640, 3), np.float32), CAMERA, CAMERA_IN_BASE)
    with pytest.raises(ValueError):
        tracker.track(np.zeros((240, 320, 3), np.uint8), CAMERA, CAMERA_IN_BASE)
    with pytest.raises(ValueError):
        ground_homography(CAMERA, CAMERA_IN_BASE, np.nan, 0.0, base_above_ground_m=BASE_HEIGHT_M)
    with pytest.raises(ValueError):
        ground_range_row(CAMERA, CAMERA_IN_BASE, 0.0, BASE_HEIGHT_M)


def test_ground_geometry_agrees_with_itself_and_the_mount():
    # the homography and the ray-plane prediction are two derivations of one map
    pts = np.array([[u, v] for v in (180.0, 250.0, 400.0) for u in (50.0, 320.0, 600.0)])
    hom = ground_homography(CAMERA, CAMERA_IN_BASE, 0.5, 0.03, base_above_ground_m=BASE_HEIGHT_M)
    mapped = np.column_stack([pts, np.ones(len(pts))]) @ hom.T
    pred = predict_flat_ground(pts, CAMERA, CAMERA_IN_BASE, 0.5, 0.03, base_above_ground_m=BASE_HEIGHT_M,
                               max_range_m=1e3)
    np.testing.assert_allclose(mapped[:, :2] / mapped[:, 2:], pred, atol=1e-6)
    np.testing.assert_allclose(pred, _true_pixels(pts, (0, 0, 0), (0.5 * np.cos(0.015), 0.5 * np.sin(0.015), 0.03)),
                               atol=1e-6)
    # horizon of a 10-degree-down camera: 579 px * tan(10 deg) above the centre; 3 m of ground below it
    assert flat_horizon_row(CAMERA, CAMERA_IN_BASE) == pytest.approx(CAMERA.cy_px - CAMERA.fy_px * np.tan(np.radians(10)))
    row = ground_range_row(CAMERA, CAMERA_IN_BASE, 3.0, BASE_HEIGHT_M)
    assert row == pytest.approx(CAMERA.cy_px + CAMERA.fy_px * np.tan(np.arctan2(0.4, 3.0) - np.radians(10)))
    # with no motion nothing moves; points above the horizon only turn
    np.testing.assert_allclose(predict_flat_ground(pts, CAMERA, CAMERA_IN_BASE, 0.0, 0.0, base_above_ground_m=BASE_HEIGHT_M,
                                                   max_range_m=60.0), pts, atol=1e-9)
    sky = predict_flat_ground(np.array([[320.0, 50.0]]), CAMERA, CAMERA_IN_BASE, 5.0, 0.0,
                              base_above_ground_m=BASE_HEIGHT_M, max_range_m=60.0)
    np.testing.assert_allclose(sky, [[320.0, 50.0]], atol=1e-9)


def test_localize_tracks_the_rendered_plane_and_associates_by_track_id(texture):
    """End to end: images -> FeatureTracker (ground warp from odometry) -> association by track id."""
    from arcticnav.config import LocalizationConfig
    from arcticnav.localization import localize
    from arcticnav.types import Frame, Odometry

    frames, odo = [], []
    for k in range(8 * 10 + 1):  # 1 m/s, odometry at 20 Hz, camera at 2 Hz
        t = 0.05 * k
        odo.append(Odometry(t, np.array([t, 0.0, 0.0]), quat_from_euler(0, 0, 0), 1.0, 0.0))
        if k % 10 == 0:
            frames.append(Frame(len(frames), t, _render(texture, t, 0.0, 0.0), CAMERA, CAMERA_IN_BASE, [], odo, []))
            odo = []
    cfg = LocalizationConfig(particles=10, initial_yaw_deg=0.0, initial_yaw_sigma_deg=0.1,
                             initial_position_enu_m=(0.0, 0.0, BASE_HEIGHT_M), initial_position_sigma_m=0.01,
                             compass={"enabled": False}, tracker=CONFIG)
    result = localize(frames, cfg, rng=np.random.default_rng(0))
    d = result.diagnostics
    assert len(d["tracker_ms_per_frame"]) == len(frames)
    assert d["associated"][0] == 0 and np.median(d["associated"][2:]) > 25  # (max_new_landmarks 40 per frame)
    assert np.all(np.isfinite(result.trajectory.position_m))
    truth = np.column_stack([[f.t_s for f in frames], np.zeros(len(frames))])
    assert np.max(np.linalg.norm(result.trajectory.position_m[:, :2] - truth, axis=1)) < 0.2
