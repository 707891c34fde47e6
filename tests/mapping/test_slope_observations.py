"""World-frame slope observations from image-plane slopes (thesis eqs 64-73) on known planes."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.eval.slope import render_textured_plane
from arcticnav.geometry import R_BODY_FROM_OPTICAL, matrix_to_quat, quat_from_euler, quat_to_matrix
from arcticnav.mapping.observations import (
    grid_slopes,
    image_slopes_to_world,
    project_pixels_to_ground,
    slope_samples_from_camera,
)
from arcticnav.sim.truth import image_plane_slope_deg
from arcticnav.types import CameraModel

CAM = CameraModel.from_fovy(640, 480, 45.0)
A, B = 0.12, -0.07  # z = A x + B y


def _camera(yaw: float, pitch_deg: float = 10.0, roll_deg: float = 0.0, xy=(0.0, 0.0)):
    q = matrix_to_quat(quat_to_matrix(quat_from_euler(np.radians(roll_deg), np.radians(pitch_deg), yaw))
                       @ R_BODY_FROM_OPTICAL)
    x, y = xy
    return np.array([x, y, A * x + B * y + 0.4]), q


def _pixels(step: int = 16):
    vv, uu = np.mgrid[260:480:step, 0:640:step]
    return uu.ravel().astype(float), vv.ravel().astype(float)


def _truth_slopes(u, v, q):
    x = (u - CAM.cx_px) / CAM.fx_px
    y = (v - CAM.cy_px) / CAM.fy_px
    rays = np.stack([x, y, np.ones_like(x)], -1) @ quat_to_matrix(q).T
    g = np.broadcast_to([A, B], (u.size, 2))
    return image_plane_slope_deg(g, rays)


def test_projection_lands_on_the_plane():
    pos, q = _camera(0.7, roll_deg=3.0)
    u, v = _pixels()
    n = np.array([-A, -B, 1.0])
    pts = project_pixels_to_ground(u, v, camera=CAM, camera_position_m=pos, camera_orientation_wxyz=q,
                                   ground_point_m=[0.0, 0.0, 0.0], ground_normal=n)
    ok = np.all(np.isfinite(pts), axis=1)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(pts[ok, 2], A * pts[ok, 0] + B * pts[ok, 1], atol=1e-9)
    # the point lies on the pixel's ray
    rel = pts[ok] - pos
    pix = (rel @ quat_to_matrix(q))  # optical frame
    np.testing.assert_allclose(CAM.fx_px * pix[:, 0] / pix[:, 2] + CAM.cx_px, u[ok], atol=1e-6)
    np.testing.assert_allclose(CAM.fy_px * pix[:, 1] / pix[:, 2] + CAM.cy_px, v[ok], atol=1e-6)


def test_projection_matches_the_rendered_plane():
    pr = render_textured_plane(0.0, gradient=(A, B), camera=CAM, n_waves=1)
    vv, uu = np.mgrid[250:480:20, 0:640:20]
    pts = project_pixels_to_ground(uu.ravel(), vv.ravel(), camera=CAM, camera_position_m=[0, 0, 0],
                                   camera_orientation_wxyz=pr.camera_orientation_wxyz,
                                   ground_point_m=[0, 0, -0.4], ground_normal=[-A, -B, 1])
    ref = pr.points_m[vv.ravel(), uu.ravel()]
    ok = np.isfinite(ref[:, 0])
    np.testing.assert_allclose(pts[ok], ref[ok], atol=1e-9)
    assert np.all(np.isnan(pts[~ok]))


def test_sky_pixels_are_nan():
    pos, q = _camera(0.0, pitch_deg=0.0)
    pts = project_pixels_to_ground(np.array([320.0]), np.array([10.0]), camera=CAM, camera_position_m=pos,
                                   camera_orientation_wxyz=q, ground_point_m=[0, 0, 0])
    assert np.all(np.isnan(pts))


def test_world_slopes_recover_the_plane_gradient():
    """Each pixel observes g.r along its slope axis; several headings give back (A, B)."""
    rows, rhs = [], []
    for yaw in np.radians([0.0, 60.0, 135.0, 250.0]):
        pos, q = _camera(yaw, roll_deg=2.0)
        u, v = _pixels()
        s_true = _truth_slopes(u, v, q)
        dzdxy, cov = image_slopes_to_world(s_true, u, v, camera=CAM, camera_orientation_wxyz=q,
                                           var_deg2=1.0)
        x = (u - CAM.cx_px) / CAM.fx_px
        y = (v - CAM.cy_px) / CAM.fy_px
        rays = np.stack([x, y, np.ones_like(x)], -1) @ quat_to_matrix(q).T
        r = np.stack([rays[:, 1], -rays[:, 0]], -1)
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        # exactly the gradient's component along the slope axis r
        np.testing.assert_allclose(dzdxy, (r @ [A, B])[:, None] * r, atol=1e-12)
        rows.append(r)
        rhs.append(np.sum(dzdxy * r, axis=1))
        # covariance: rank one along r when the along-ray prior is 0, variance sec^4 var_s
        t = np.tan(np.radians(s_true))
        np.testing.assert_allclose(np.einsum("ni,nij,nj->n", r, cov, r), (1 + t * t) ** 2 * np.radians(1) ** 2,
                                   rtol=1e-9)
    g, *_ = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)
    np.testing.assert_allclose(g, [A, B], atol=1e-9)


def test_jacobian_matches_finite_differences():
    pos, q = _camera(0.3)
    u, v = np.array([100.0, 500.0]), np.array([400.0, 300.0])
    s = np.array([5.0, -12.0])
    d0, cov = image_slopes_to_world(s, u, v, camera=CAM, camera_orientation_wxyz=q, var_deg2=4.0)
    h = 1e-5
    d1, _ = image_slopes_to_world(s + h, u, v, camera=CAM, camera_orientation_wxyz=q)
    jac = (d1 - d0) / np.radians(h)
    np.testing.assert_allclose(cov, 4.0 * np.radians(1) ** 2 * jac[:, :, None] * jac[:, None, :], rtol=1e-4)


def test_field_to_grid_observations():
    """A camera on z = A x + B y with the exact image slope field: grid means along r match."""
    pos, q = _camera(0.4)
    vv, uu = np.mgrid[0:480, 0:640]
    field = _truth_slopes(uu.ravel().astype(float), vv.ravel().astype(float), q).reshape(480, 640)
    pts = project_pixels_to_ground(uu.ravel(), vv.ravel(), camera=CAM, camera_position_m=pos,
                                   camera_orientation_wxyz=q, ground_point_m=[0, 0, 0],
                                   ground_normal=[-A, -B, 1])
    field[np.isnan(pts[:, 0]).reshape(480, 640)] = np.nan
    xy, dzdxy, var = slope_samples_from_camera(field, 2.0, camera=CAM, camera_position_m=pos,
                                               camera_orientation_wxyz=q, ground_point_m=[0, 0, 0],
                                               ground_normal=[-A, -B, 1])
    assert xy.shape[0] > 100 and dzdxy.shape == xy.shape == var.shape
    assert np.all(var > 0)
    d = np.linalg.norm(xy - pos[:2], axis=1)
    assert d.min() >= 1.0 and d.max() <= 15.0
    obs = grid_slopes(xy, dzdxy, var, spacing_m=5.0, radius_m=2.5)
    assert len(obs.xy) >= 1
    with pytest.raises(ValueError):
        slope_samples_from_camera(np.zeros(5), 1.0, camera=CAM, camera_position_m=pos,
                                  camera_orientation_wxyz=q, ground_point_m=[0, 0, 0])
