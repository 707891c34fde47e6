"""HL in ground mode on rising terrain: the wall climb (docs/roi.md "Cirque walls"). Synthetic scenes:
a flat textured snow floor that meets a smooth, rising snow wall at the flat-ground horizon (a shading
crease), with the wall's far edge against the sky or a mountain face above it."""

import numpy as np
import pytest

from arcticnav.geometry import matrix_to_quat
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.horizon import extract_horizon

H, W = 480, 640
CREASE = 240  # first floor row: the crease lies at the flat-ground horizon of the level camera


def _level_pose() -> Pose:
    right, forward = np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    return Pose(np.zeros(3), matrix_to_quat(np.column_stack([right, np.cross(forward, right), forward])))


def _wall_top(seed: int) -> np.ndarray:
    """First wall row per column: a bowl rim, rising towards the sides (rows ~100-140)."""
    rng = np.random.default_rng(seed)
    x = (np.arange(W) - W / 2.0) / (W / 2.0)
    return np.round(140.0 - 40.0 * x * x + rng.uniform(-8.0, 8.0) * x).astype(np.int64)


def _wall_scene(seed: int, *, above: str = "sky", patches: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """RGB image and the first ground row per column (the wall's far edge).

    Floor: snow at 200 levels with grain (sd 12 near the rover, fading towards the crease: texture
    foreshortened by distance). Wall: neutral snow at 222 levels, brightening by 6 levels towards its
    top, grain 0.8, plus ``patches`` x blocky 8 x 8 px patches (rock and snow of a mountain face). Above it a pale neutral sky at 240 (``"sky"``) or a textured rock face
    (``"rock"``: dark, strong texture).
    """
    rng = np.random.default_rng(seed)
    yy = np.arange(H, dtype=np.float64)[:, None] + np.zeros((1, W))
    top = _wall_top(seed)
    floor_sd = 1.0 + 11.0 * np.clip((yy - CREASE) / (H - CREASE), 0.0, 1.0)
    img = 200.0 + 0.04 * (yy - CREASE) + floor_sd * rng.normal(0.0, 1.0, (H, W))
    wall = 228.0 - 6.0 * (yy - top[None, :]) / np.maximum(CREASE - top[None, :], 1) + 0.8 * rng.normal(0.0, 1.0, (H, W))
    wall += patches * np.kron(rng.normal(0.0, 1.0, (H // 8, W // 8)), np.ones((8, 8)))
    img = np.where(yy < CREASE, wall, img)
    if above == "sky":
        back = 240.0 + 0.8 * rng.normal(0.0, 1.0, (H, W))
    else:
        back = 90.0 + 25.0 * rng.normal(0.0, 1.0, (H, W))
    img = np.where(yy < top[None, :], back, img)
    grey = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2), top.astype(np.float64)


def _share_within(rows: np.ndarray, truth: np.ndarray, tol: float = 3.0) -> float:
    return float(np.mean(np.abs(rows - truth) <= tol))


@pytest.mark.parametrize("seed", range(3))
def test_wall_climb_reaches_the_far_edge_of_a_rising_wall(seed):
    # without the stage HL stops at the crease (the strongest edge at the flat-ground horizon); with
    # it, the far edge of the wall on most columns
    cam = CameraModel.from_fovy(W, H, 45.0)
    img, top = _wall_scene(seed)
    off = extract_horizon(img, camera=cam, pose=_level_pose(), wall_climb=False)
    on = extract_horizon(img, camera=cam, pose=_level_pose())
    assert _share_within(off.rows, CREASE, 3.0) >= 0.8  # the failure the stage fixes
    assert _share_within(on.rows, top, 3.0) >= 0.8
    assert on.extras["wall"]["taken"] and on.extras["wall"]["support"] >= 0.45


def test_wall_climb_keeps_the_far_edge_below_a_textured_mountain_face():
    # the same edge under a mountain face of rock and snow patches: no smooth snow above the line,
    # the line stays
    cam = CameraModel.from_fovy(W, H, 45.0)
    for seed in range(3):
        img, _ = _wall_scene(seed, above="rock", patches=20.0)
        on = extract_horizon(img, camera=cam, pose=_level_pose())
        off = extract_horizon(img, camera=cam, pose=_level_pose(), wall_climb=False)
        np.testing.assert_array_equal(on.rows, off.rows)


def test_wall_climb_ignores_a_blue_sky_band():
    # a smooth band above the line that is blue (clear sky between clouds and the far edge) is no snow
    cam = CameraModel.from_fovy(W, H, 45.0)
    img, _ = _wall_scene(0)
    band = np.arange(H)[:, None] < CREASE
    img = img.astype(np.int16)
    img[..., 0] -= np.where(band, 20, 0)
    img[..., 2] += np.where(band, 15, 0)
    img = np.clip(img, 0, 255).astype(np.uint8)
    on = extract_horizon(img, camera=cam, pose=_level_pose())
    off = extract_horizon(img, camera=cam, pose=_level_pose(), wall_climb=False)
    np.testing.assert_array_equal(on.rows, off.rows)


def test_wall_climb_is_off_without_a_pose_and_in_sky_mode():
    img, _ = _wall_scene(1)
    cam = CameraModel.from_fovy(W, H, 45.0)
    for kw in ({}, {"mode": "sky", "camera": cam, "pose": _level_pose()}):
        on = extract_horizon(img, **kw)
        off = extract_horizon(img, wall_climb=False, **kw)
        np.testing.assert_array_equal(on.rows, off.rows)
        assert "wall" not in on.extras
