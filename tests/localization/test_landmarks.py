"""Inverse-depth landmarks: measurement function, Jacobian, initialisation, convergence, culling."""

import numpy as np
import pytest

from arcticnav.geometry import quat_from_euler, quat_to_matrix
from arcticnav.localization.association import ekf_update, predict_and_gate
from arcticnav.localization.landmarks import (
    behind_camera,
    behind_camera_active,
    initialize,
    project,
    ray_direction,
    to_euclidean,
)
from arcticnav.types import CameraModel

CAMERA = CameraModel.from_fovy(640, 480, 45.0)
R_BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _camera(yaw: float = 0.0, pitch_down: float = 0.17) -> np.ndarray:
    """camera -> world rotation of a forward camera on a base with ``yaw``, pitched down."""
    return quat_to_matrix(quat_from_euler(0.0, pitch_down, yaw)) @ R_BODY_FROM_OPTICAL


def _landmark_of(point, origin):
    d = np.asarray(point) - np.asarray(origin)
    r = np.linalg.norm(d)
    return np.array([np.arcsin(d[2] / r), np.arctan2(d[1], d[0]), 1.0 / r])


def test_projection_matches_the_pinhole_model():
    rot = _camera(0.3)
    cam = np.array([1.0, 2.0, 0.4])
    point = np.array([6.0, 4.5, 0.0])
    lm = _landmark_of(point, [0.0, 0.0, 0.5])
    uv, _, front = project(lm, np.array([0.0, 0.0, 0.5]), cam, rot, CAMERA)
    pc = rot.T @ (point - cam)
    expected = [CAMERA.fx_px * pc[0] / pc[2] + CAMERA.cx_px, CAMERA.fy_px * pc[1] / pc[2] + CAMERA.cy_px]
    np.testing.assert_allclose(uv, expected, atol=1e-9)
    assert front


def test_jacobian_agrees_with_finite_differences():
    rng = np.random.default_rng(3)
    rot = _camera(0.2)
    cam = np.array([0.5, 0.1, 0.4])
    for _ in range(20):
        origin = rng.normal(0, 1, 3)
        lm = np.array([rng.uniform(-0.3, 0.1), rng.uniform(-0.4, 0.6), rng.choice([0.0, rng.uniform(0.05, 1.0)])])
        _, jac, front = project(lm, origin, cam, rot, CAMERA)
        if not front:
            continue
        numeric = np.zeros((2, 3))
        for k in range(3):
            step = np.zeros(3)
            step[k] = 1e-6
            up, _, _ = project(lm + step, origin, cam, rot, CAMERA)
            down, _, _ = project(lm - step, origin, cam, rot, CAMERA)
            numeric[:, k] = (up - down) / 2e-6
        np.testing.assert_allclose(jac, numeric, rtol=1e-5, atol=1e-4)


def test_compiled_prediction_matches_numpy():
    rng = np.random.default_rng(5)
    n, s = 3, 50
    rot = np.stack([_camera(y) for y in (0.0, 0.05, -0.05)])
    cam = rng.normal(0, 0.1, (n, 3)) + [0, 0, 0.4]
    lm = np.column_stack([rng.uniform(-0.4, 0.0, s), rng.uniform(-0.4, 0.4, s), rng.uniform(0.0, 0.5, s)])
    lm = np.broadcast_to(lm, (n, s, 3)).copy()
    origin = rng.normal(0, 0.2, (n, s, 3))
    cov = np.broadcast_to(np.diag([1e-4, 1e-4, 1e-2]), (n, s, 3, 3)).copy()
    uv_np, jac_np, front = project(lm, origin, cam[:, None], rot[:, None], CAMERA)
    out = {"feature": np.zeros((n, s), np.intp), "d2": np.zeros((n, s)), "visible": np.zeros((n, s), bool),
           "uv": np.zeros((n, s, 2)), "jac": np.zeros((n, s, 2, 3)), "zinv": np.zeros((n, s, 2, 2)),
           "logdet": np.zeros((n, s))}
    predict_and_gate(lm, cov, origin, np.ones((n, s), bool), cam, rot,
                     np.array([CAMERA.fx_px, CAMERA.fy_px, CAMERA.cx_px, CAMERA.cy_px]), np.array([640.0, 480.0]),
                     1.0, np.zeros((1, 2)), np.full((s, 1), -1, np.intp), 9.0, *out.values())
    inside = front & (uv_np[..., 0] > 0) & (uv_np[..., 0] < 639) & (uv_np[..., 1] > 0) & (uv_np[..., 1] < 479)
    assert inside.sum() > 20
    np.testing.assert_array_equal(out["visible"][inside], True)
    np.testing.assert_allclose(out["uv"][inside], uv_np[inside], atol=1e-9)
    np.testing.assert_allclose(out["jac"][inside], jac_np[inside], atol=1e-9)
    z = jac_np @ cov @ np.swapaxes(jac_np, -1, -2) + np.eye(2)
    np.testing.assert_allclose(out["zinv"][inside], np.linalg.inv(z[inside]), rtol=1e-9)


def test_initialisation_intersects_the_ground_plane_and_flags_the_sky():
    rot = _camera(0.0)
    cam = np.array([0.0, 0.0, 0.4])
    up = np.array([0.0, 0.0, 1.0])
    point = np.array([3.0, 0.5, 0.0])
    pc = rot.T @ (point - cam)
    pix = np.array([[CAMERA.fx_px * pc[0] / pc[2] + CAMERA.cx_px, CAMERA.fy_px * pc[1] / pc[2] + CAMERA.cy_px],
                    [320.0, 5.0]])  # second pixel: above the horizon
    lm, cov, r0 = initialize(pix, cam, rot, up, np.zeros(3), CAMERA, pixel_sigma_px=1.0, rho_sigma_frac=0.5,
                             rho_far_sigma_per_m=0.02, max_range_m=100.0)
    assert r0[0] == pytest.approx(np.linalg.norm(point - cam), rel=1e-9)
    pos, _ = to_euclidean(lm[:1], cov[:1], cam[None])
    np.testing.assert_allclose(pos[0], point, atol=1e-9)
    assert lm[1, 2] == 0.0 and np.isinf(r0[1])
    assert cov[1, 2, 2] == pytest.approx(0.02**2)
    assert cov[0, 2, 2] == pytest.approx((0.5 * lm[0, 2]) ** 2)
    # the angular covariance maps back to the pixel noise
    _, jac, _ = project(lm, cam, cam, rot, CAMERA)
    np.testing.assert_allclose(jac[0] @ cov[0] @ jac[0].T, np.eye(2), atol=1e-6)


def test_landmark_seen_from_two_known_poses_converges():
    """Start with a 50 % wrong depth; a few views from two poses 0.5 m apart fix it."""
    point = np.array([4.0, 0.8, 0.0])
    rot = _camera(0.0)
    cams = [np.array([0.0, 0.0, 0.4]), np.array([0.5, 0.3, 0.4])]
    pc = rot.T @ (point - cams[0])
    pix = np.array([CAMERA.fx_px * pc[0] / pc[2] + CAMERA.cx_px, CAMERA.fy_px * pc[1] / pc[2] + CAMERA.cy_px])
    # a wrong ground plane (0.2 m too low) gives a depth too far
    lm, cov, _ = initialize(pix, cams[0], rot, np.array([0, 0, 1.0]), np.array([0, 0, -0.2]), CAMERA,
                            pixel_sigma_px=0.5, rho_sigma_frac=0.5, rho_far_sigma_per_m=0.02, max_range_m=100)
    lm, cov = lm[None, None].copy(), cov[None, None].copy()
    origin = cams[0][None, None].copy()
    start_error = np.linalg.norm(to_euclidean(lm[0], cov[0], origin[0])[0] - point)
    assert start_error > 0.5
    buffers = [np.zeros((1, 1), np.intp), np.zeros((1, 1)), np.zeros((1, 1), bool), np.zeros((1, 1, 2)),
               np.zeros((1, 1, 2, 3)), np.zeros((1, 1, 2, 2)), np.zeros((1, 1))]
    for k in range(6):
        cam = cams[k % 2]
        pc = rot.T @ (point - cam)
        z = np.array([[CAMERA.fx_px * pc[0] / pc[2] + CAMERA.cx_px, CAMERA.fy_px * pc[1] / pc[2] + CAMERA.cy_px]])
        predict_and_gate(lm, cov, origin, np.ones((1, 1), bool), cam[None], rot[None],
                         np.array([CAMERA.fx_px, CAMERA.fy_px, CAMERA.cx_px, CAMERA.cy_px]), np.array([640.0, 480.0]),
                         0.25, z, np.zeros((1, 1), np.intp), 1e9, *buffers)
        assert buffers[0][0, 0] == 0
        ekf_update(lm, cov, np.array([0]), np.array([0]), np.array([0]), buffers[3], buffers[4], buffers[5], z, 0.25)
    pos, pcov = to_euclidean(lm[0], cov[0], origin[0])
    assert np.linalg.norm(pos[0] - point) < 0.05
    assert np.trace(pcov[0]) < 0.05**2 * 3 * 4
    assert np.all(np.linalg.eigvalsh(cov[0, 0]) > 0)


def test_culling_behind_the_offset_camera():
    rot = _camera(0.0, 0.0)
    cam = np.array([10.0, 0.0, 0.4])
    view = rot[:, 2]
    origin = np.zeros(3)
    points = {"ahead": [15.0, 1.0, 0.0], "just behind": [9.0, 0.0, 0.0], "far behind": [5.0, 0.0, 0.0]}
    lms = np.array([_landmark_of(p, origin) for p in points.values()])
    flags = behind_camera(lms, origin, cam, view, offset_m=3.0)
    assert flags.tolist() == [False, False, True]
    at_infinity = np.array([[0.0, np.pi, 0.0], [0.0, 0.0, 0.0]])  # pointing back / forward
    assert behind_camera(at_infinity, origin, cam, view, offset_m=3.0).tolist() == [True, False]
    out = np.zeros((1, 3), bool)
    behind_camera_active(lms[None], np.zeros((1, 3, 3)), np.ones((1, 3), bool), cam[None], view[None], 3.0, out)
    assert out[0].tolist() == [False, False, True]


def test_to_euclidean_rejects_infinite_landmarks_and_propagates_covariance():
    lm = np.array([[0.1, 0.2, 0.25]])
    cov = np.diag([1e-6, 1e-6, 1e-4])[None]
    pos, pcov = to_euclidean(lm, cov, np.zeros((1, 3)))
    np.testing.assert_allclose(pos[0], 4.0 * ray_direction(0.1, 0.2))
    # depth variance (d r / d rho)^2 sigma_rho^2 = (1 / rho^2)^2 * 1e-4 along the ray
    ray = ray_direction(0.1, 0.2)
    assert ray @ pcov[0] @ ray == pytest.approx(16.0**2 * 1e-4, rel=1e-6)
    with pytest.raises(ValueError):
        to_euclidean(np.array([[0.0, 0.0, 0.0]]), cov, np.zeros((1, 3)))


def _ground_pixels(rot: np.ndarray, cam: np.ndarray, points: np.ndarray) -> np.ndarray:
    pc = (points - cam) @ rot  # rows: R^T (p - c)
    return np.stack([CAMERA.fx_px * pc[:, 0] / pc[:, 2] + CAMERA.cx_px,
                     CAMERA.fy_px * pc[:, 1] / pc[:, 2] + CAMERA.cy_px], axis=-1)


def test_ground_tilt_sigma_adds_the_propagated_rho_variance():
    """The added inverse-depth variance is (d rho / d pitch)^2 sp^2 + (d rho / d roll)^2 sr^2, the
    derivatives taken by tilting the ground plane about its point below the camera (finite differences
    of eq 44 itself); relative to rho it grows with the range, (0, 0) is the thesis's prior."""
    yaw = 0.4
    rot = _camera(yaw, pitch_down=0.17)
    cam = np.array([2.0, -1.0, 0.4])
    up = np.array([0.0, 0.0, 1.0])
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    left = np.cross(up, fwd)
    ground = cam - 0.4 * up
    points = ground + np.array([r * fwd + s * left for r, s in [(3.0, 0.0), (8.0, 1.5), (20.0, -3.0), (40.0, 6.0)]])
    pix = _ground_pixels(rot, cam, points)
    opts = {"pixel_sigma_px": 1.0, "rho_sigma_frac": 0.5, "rho_far_sigma_per_m": 0.02, "max_range_m": 100.0}
    sp, sr = np.radians(0.6), np.radians(0.3)
    lm0, cov0, _ = initialize(pix, cam, rot, up, ground, CAMERA, **opts)
    lm, cov, _ = initialize(pix, cam, rot, up, ground, CAMERA, tilt_sigma_rad=(sp, sr), forward_axes=fwd, **opts)
    np.testing.assert_allclose(lm, lm0)  # the state is unchanged, only its variance
    np.testing.assert_allclose(cov0[:, 2, 2], (0.5 * lm0[:, 2]) ** 2)
    eps = 1e-6
    deriv = []
    for axis in (left, -fwd):  # pitch: the normal tips towards forward; roll: towards the side
        tilted = up * np.cos(eps) + np.cross(axis, up) * np.sin(eps)
        lm_t, _, _ = initialize(pix, cam, rot, tilted, ground, CAMERA, **opts)
        deriv.append((lm_t[:, 2] - lm0[:, 2]) / eps)
    expected = cov0[:, 2, 2] + deriv[0] ** 2 * sp**2 + deriv[1] ** 2 * sr**2
    np.testing.assert_allclose(cov[:, 2, 2], expected, rtol=1e-4)
    # straight ahead d rho / d pitch ~ cos(depression) / H
    assert abs(deriv[0][0]) == pytest.approx(np.cos(np.arctan2(0.4, 3.0)) / 0.4, rel=1e-4)
    rel_sigma = np.sqrt(cov[:, 2, 2]) / lm[:, 2]
    assert np.all(np.diff(rel_sigma) > 0) and rel_sigma[0] < 0.52 and rel_sigma[-1] > 1.0
    # the angular block is untouched
    np.testing.assert_allclose(cov[:, :2, :2], cov0[:, :2, :2])


def test_isotropic_ground_tilt_needs_no_forward_axis():
    rot = _camera(0.0)
    cam = np.array([0.0, 0.0, 0.4])
    up = np.array([0.0, 0.0, 1.0])
    pix = _ground_pixels(rot, cam, np.array([[5.0, 1.0, 0.0], [12.0, -2.0, 0.0]]))
    opts = {"pixel_sigma_px": 1.0, "rho_sigma_frac": 0.5, "rho_far_sigma_per_m": 0.02, "max_range_m": 100.0}
    s = np.radians(0.5)
    _, a, _ = initialize(pix, cam, rot, up, np.zeros(3), CAMERA, tilt_sigma_rad=(s, s), **opts)
    _, b, _ = initialize(pix, cam, rot, up, np.zeros(3), CAMERA, tilt_sigma_rad=(s, s),
                         forward_axes=np.array([1.0, 0.0, 0.0]), **opts)
    np.testing.assert_allclose(a, b)
    with pytest.raises(ValueError, match="forward_axes"):
        initialize(pix, cam, rot, up, np.zeros(3), CAMERA, tilt_sigma_rad=(s, 0.0), **opts)
    with pytest.raises(ValueError, match="tilt_sigma_rad"):
        initialize(pix, cam, rot, up, np.zeros(3), CAMERA, tilt_sigma_rad=(-s, -s), **opts)
