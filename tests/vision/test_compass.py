"""Visual compass (vision/compass.py): rotation between frames from the far field."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from arcticnav.config import CompassConfig
from arcticnav.geometry import quat_to_matrix
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.compass import body_yaw_change, far_field_rows, prepare, relative_rotation

CAMERA = CameraModel.from_fovy(640, 480, 45.0)
#: base_link -> camera_optical of the simulated rover: pitched 10 degrees down
MOUNT = Pose(
    np.array([0.3, 0.0, 0.24]),
    np.array([0.4545194776720437, -0.541675220419702, 0.541675220419702, -0.4545194776720437]),
)


def far_scene(rng: np.random.Generator) -> np.ndarray:
    """A 640x480 grey frame: blotchy mountains above the horizon, uniform snow below."""
    img = np.full((480, 640), 215, np.uint8)
    blobs = cv2.GaussianBlur((rng.random((160, 640)) * 255).astype(np.uint8), (0, 0), 2.5)
    img[:160] = cv2.normalize(blobs, None, 40, 200, cv2.NORM_MINMAX)
    return img


def camera_rotation_of_body_yaw(yaw_rad: float) -> np.ndarray:
    """Bearing rotation (earlier -> later camera frame) of a pure body yaw ``yaw_rad`` (left positive)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    body = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # later body axes in the earlier body frame
    r_bc = quat_to_matrix(MOUNT.orientation_wxyz)
    return r_bc.T @ body.T @ r_bc


@pytest.mark.parametrize("yaw_deg", [-3.0, 0.5, 2.0])
def test_pure_rotation_of_the_far_field_is_recovered(yaw_deg):
    rng = np.random.default_rng(0)
    earlier = far_scene(rng)
    r = camera_rotation_of_body_yaw(np.radians(yaw_deg))
    h = CAMERA.matrix @ r @ np.linalg.inv(CAMERA.matrix)
    later = cv2.warpPerspective(earlier, h, (640, 480), flags=cv2.INTER_LINEAR, borderValue=215)
    cfg = CompassConfig()
    rows = far_field_rows(CAMERA, MOUNT, cfg.margin_px)
    assert 130 < rows < 150  # 10 deg down: horizon at cy - fy tan(10 deg) = 137 px, plus the margin
    result = relative_rotation(prepare(earlier, cfg), prepare(later, cfg), CAMERA, rows, cfg)
    assert result.ok and result.inliers >= cfg.min_inliers
    assert np.degrees(body_yaw_change(result.rotation, MOUNT)) == pytest.approx(yaw_deg, abs=0.05)
    # the whole rotation, not only its yaw: angle of R_est^T R_true
    cos = (np.trace(result.rotation.T @ r) - 1.0) / 2.0
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.1


def test_a_minority_moving_on_its_own_is_rejected_by_ransac():
    """A quarter of the far field (a drifting cloud bank) moves 8 px on its own: RANSAC keeps the
    rotation of the rest, and the outliers are not among the inliers."""
    rng = np.random.default_rng(1)
    earlier = far_scene(rng)
    yaw_deg = 1.5
    r = camera_rotation_of_body_yaw(np.radians(yaw_deg))
    h = CAMERA.matrix @ r @ np.linalg.inv(CAMERA.matrix)
    later = cv2.warpPerspective(earlier, h, (640, 480), flags=cv2.INTER_LINEAR, borderValue=215)
    later[:160, 8:168] = earlier[:160, :160]  # the left quarter drifts right by 8 px, whatever the turn
    cfg = CompassConfig()
    rows = far_field_rows(CAMERA, MOUNT, cfg.margin_px)
    result = relative_rotation(prepare(earlier, cfg), prepare(later, cfg), CAMERA, rows, cfg,
                               rng=np.random.default_rng(0))
    assert result.ok
    assert np.degrees(body_yaw_change(result.rotation, MOUNT)) == pytest.approx(yaw_deg, abs=0.05)
    plain = relative_rotation(prepare(earlier, cfg), prepare(earlier, cfg), CAMERA, rows, cfg)
    assert result.inliers < 0.9 * plain.inliers  # the drifting quarter's corners were thrown out


def test_a_blank_far_field_gives_no_measurement():
    """White-out: nothing to track above the horizon, the caller must fall back to odometry."""
    blank = np.full((480, 640), 230, np.uint8)
    cfg = CompassConfig()
    result = relative_rotation(prepare(blank, cfg), prepare(blank, cfg), CAMERA, 142, cfg)
    assert not result.ok and np.array_equal(result.rotation, np.eye(3))


def test_bad_input_is_rejected():
    cfg = CompassConfig()
    with pytest.raises(ValueError, match="uint8"):
        prepare(np.zeros((480, 640), np.float32), cfg)
    with pytest.raises(ValueError, match="uint8"):
        prepare(np.zeros((4, 4), np.uint8), cfg)
    a = prepare(np.zeros((480, 640), np.uint8), cfg)
    b = prepare(np.zeros((240, 320), np.uint8), cfg)
    with pytest.raises(ValueError, match="differ"):
        relative_rotation(a, b, CAMERA, 142, cfg)


def test_the_odometry_gate_rejects_gross_disagreement_and_a_parked_rover():
    from arcticnav.vision.compass import agrees_with_odometry

    cfg = CompassConfig()
    assert agrees_with_odometry(0.012, 0.010, moving=True, config=cfg)
    assert not agrees_with_odometry(0.012, 0.0, moving=False, config=cfg)  # parked: clouds do not turn it
    big = 0.5  # a 29 deg turn: slip makes the odometry's turn tens of per cent off, still agreeing
    assert agrees_with_odometry(big, big * 1.2, moving=True, config=cfg)
    assert not agrees_with_odometry(-big, big, moving=True, config=cfg)  # the wrong sign of a turn
    gate = cfg.odometry_gate_rad
    assert agrees_with_odometry(gate * 0.99, 0.0, moving=True, config=cfg)
    assert not agrees_with_odometry(gate * 1.01, 0.0, moving=True, config=cfg)
