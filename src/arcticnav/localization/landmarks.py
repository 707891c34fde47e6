"""Inverse-depth landmarks (thesis 4.3.3-4.3.5, eqs 40-46, Algorithm 2).

A landmark is ``(theta, phi, rho)`` -- elevation, azimuth (world ENU) and inverse depth [1/m] of the ray
from the camera position ``(x, y, z)`` where it was first seen; that origin is a fixed parameter, not an
EKF state (4.3.3). Its world position is ``origin + m(theta, phi) / rho`` with
``m = (cos theta cos phi, cos theta sin phi, sin theta)`` (eq 41).

All functions broadcast over leading axes (particles, landmarks), so one call serves a whole filter.
The measurement is evaluated in the rho-scaled form ``R_cw (rho (origin - x_C) + m)``, which projects
to the same pixel as eq 41 and stays finite at rho = 0 (landmarks at infinity, 4.3.4).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from arcticnav.types import CameraModel

FloatArray = NDArray[np.float64]

#: Smallest camera-frame depth of the rho-scaled ray treated as "in front of the camera".
MIN_DEPTH = 1e-6


def ray_direction(theta_rad: FloatArray, phi_rad: FloatArray) -> FloatArray:
    """Unit world direction m(theta, phi) (..., 3) of elevation/azimuth angles (eq 41)."""
    ct = np.cos(theta_rad)
    return np.stack([ct * np.cos(phi_rad), ct * np.sin(phi_rad), np.sin(theta_rad)], axis=-1)


def project(
    landmarks: FloatArray,
    origins_m: FloatArray,
    camera_positions_m: FloatArray,
    camera_rotations: FloatArray,
    camera: CameraModel,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Measurement function h (eqs 40-41) and its Jacobian with respect to the landmark.

    Parameters
    ----------
    landmarks : (..., 3) float64
        (theta [rad], phi [rad], rho [1/m]).
    origins_m : (..., 3) float64
        World ENU camera position where each landmark was initialised.
    camera_positions_m : (..., 3) float64
        Current camera optical centre, world ENU (broadcasts against ``landmarks``).
    camera_rotations : (..., 3, 3) float64
        Rotation camera_optical -> world (columns are the optical axes in ENU).
    camera : CameraModel
        Pinhole intrinsics.

    Returns
    -------
    pixels : (..., 2) float64
        Predicted (u, v) [px]; meaningless where ``in_front`` is False.
    jacobian : (..., 2, 3) float64
        d(u, v) / d(theta, phi, rho) (``H_m`` of Algorithm 1).
    in_front : (..., ) bool
        The landmark lies in front of the camera.
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    theta, phi, rho = lm[..., 0], lm[..., 1], lm[..., 2]
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    m = np.stack([ct * cp, ct * sp, st], axis=-1)
    dm_dtheta = np.stack([-st * cp, -st * sp, ct], axis=-1)
    dm_dphi = np.stack([-ct * sp, ct * cp, np.zeros_like(ct)], axis=-1)
    baseline = np.asarray(origins_m, dtype=np.float64) - np.asarray(camera_positions_m, dtype=np.float64)
    rot = np.asarray(camera_rotations, dtype=np.float64)
    world = rho[..., None] * baseline + m
    # rotate world vectors into the camera frame: R^T v
    d_world = np.stack([world, dm_dtheta, dm_dphi, np.broadcast_to(baseline, world.shape)], axis=-2)
    d_cam = d_world @ rot  # rows: R^T v for each of the four vectors
    h = d_cam[..., 0, :]
    in_front = h[..., 2] > MIN_DEPTH
    z = np.where(in_front, h[..., 2], 1.0)
    u = camera.fx_px * h[..., 0] / z + camera.cx_px
    v = camera.fy_px * h[..., 1] / z + camera.cy_px
    # d(u, v)/d(h): (..., 2, 3)
    inv_z = 1.0 / z
    zero = np.zeros_like(z)
    dproj = np.stack(
        [
            np.stack([camera.fx_px * inv_z, zero, -camera.fx_px * h[..., 0] * inv_z**2], axis=-1),
            np.stack([zero, camera.fy_px * inv_z, -camera.fy_px * h[..., 1] * inv_z**2], axis=-1),
        ],
        axis=-2,
    )
    # columns: d h / d theta, d phi, d rho
    dh_dlm = np.swapaxes(d_cam[..., 1:, :], -1, -2)
    jacobian = dproj @ dh_dlm
    return np.stack([u, v], axis=-1), jacobian, in_front


def initialize(
    pixels: FloatArray,
    camera_positions_m: FloatArray,
    camera_rotations: FloatArray,
    ground_normals: FloatArray,
    ground_points_m: FloatArray,
    camera: CameraModel,
    *,
    pixel_sigma_px: float,
    rho_sigma_frac: float,
    rho_far_sigma_per_m: float,
    max_range_m: float,
    tilt_sigma_rad: tuple[float, float] = (0.0, 0.0),
    forward_axes: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """New landmarks from pixels, depth from the local ground plane (eqs 42-46).

    The ray through each pixel (eq 43/45) gives (theta, phi) (eq 42); its intersection with the plane
    through ``ground_points_m`` with normal ``ground_normals`` (the rover's up axis, eq 46) gives rho
    (eq 44). Rays that miss the plane in front of the camera, or hit it beyond ``max_range_m``, start at
    infinity (rho = 0, above the horizon). The covariance is ``(H^T R^-1 H + P)^-1`` (Algorithm 1) with
    ``P = diag(0, 0, 1 / sigma_rho^2)`` the depth prior the bearing alone cannot give.

    ``sigma_rho = rho_sigma_frac * rho`` is the thesis's prior. Beyond the thesis, ``tilt_sigma_rad``
    (pitch, roll) adds the uncertainty of the ground plane's tilt about its point below the camera (the
    true ground ahead against the rover's up axis: relief, the rover rocking on its tracks). With the
    plane through ``g`` = camera - H n, a tilt ``dn`` (orthogonal to n) changes eq 44 by
    ``d rho = -(dn . r) / H`` (the height does not change to first order), so

        sigma_rho^2 = (rho_sigma_frac rho)^2 + ((f . r)^2 sigma_pitch^2 + (l . r)^2 sigma_roll^2) / H^2

    with r the unit ray, f the forward axis (``forward_axes``) and l = n x f. Relative to rho the tilt
    term grows with the range (``sigma_pitch * range / H`` straight ahead): far landmarks no longer
    carry a depth -- and with it a distance scale -- that the ground plane cannot know. With equal
    sigmas ``forward_axes`` is not needed (``|r - (n . r) n|^2`` sigma^2 / H^2). (0, 0): the thesis.

    Parameters
    ----------
    pixels : (..., 2) float64 (u, v) [px]
    camera_positions_m, ground_normals, ground_points_m : (..., 3) float64 world ENU
    camera_rotations : (..., 3, 3) camera_optical -> world
    camera : CameraModel
    tilt_sigma_rad : (pitch, roll) 1-sigma of the ground plane's tilt [rad], >= 0; (0, 0): the thesis
    forward_axes : (..., 3) world ENU unit forward axis in the plane (the rover's x); needed when the two
        tilt sigmas differ

    Returns
    -------
    landmarks : (..., 3) (theta, phi, rho)
    covariances : (..., 3, 3)
    initial_range_m : (...,) distance along the ray to the ground (inf at rho = 0)
    """
    uv = np.asarray(pixels, dtype=np.float64)
    rot = np.asarray(camera_rotations, dtype=np.float64)
    ray_cam = np.stack(
        [(uv[..., 0] - camera.cx_px) / camera.fx_px, (uv[..., 1] - camera.cy_px) / camera.fy_px,
         np.ones(uv.shape[:-1])], axis=-1,
    )
    r = (rot @ ray_cam[..., None])[..., 0]
    r_norm = np.linalg.norm(r, axis=-1)
    theta = np.arcsin(np.clip(r[..., 2] / r_norm, -1.0, 1.0))
    phi = np.arctan2(r[..., 1], r[..., 0])
    n = np.asarray(ground_normals, dtype=np.float64)
    cam = np.asarray(camera_positions_m, dtype=np.float64)
    height = np.sum(n * (cam - np.asarray(ground_points_m, dtype=np.float64)), axis=-1)
    n_dot_r = np.sum(n * r, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = n_dot_r / (-r_norm * height)  # eq 44
    hits = np.isfinite(rho) & (rho > 1.0 / max_range_m) & (height > 0)
    rho = np.where(hits, rho, 0.0)
    var_rho = (rho_sigma_frac * rho) ** 2
    sigma_pitch, sigma_roll = (float(x) for x in tilt_sigma_rad)
    if sigma_pitch < 0 or sigma_roll < 0:
        raise ValueError(f"tilt_sigma_rad must be >= 0, got {tilt_sigma_rad}")
    if sigma_pitch > 0 or sigma_roll > 0:
        r_hat = r / r_norm[..., None]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_h2 = np.where(hits, 1.0 / np.where(hits, height, 1.0) ** 2, 0.0)
        if forward_axes is None:
            if sigma_pitch != sigma_roll:
                raise ValueError("forward_axes are needed when the pitch and roll sigmas differ")
            tangential2 = np.maximum(1.0 - (n_dot_r / r_norm) ** 2, 0.0)  # |r - (n . r) n|^2 for unit n
            var_rho = var_rho + sigma_pitch**2 * tangential2 * inv_h2
        else:
            f = np.asarray(forward_axes, dtype=np.float64)
            side = np.cross(n, f)
            var_rho = var_rho + (np.sum(f * r_hat, axis=-1) ** 2 * sigma_pitch**2
                                 + np.sum(side * r_hat, axis=-1) ** 2 * sigma_roll**2) * inv_h2
    sigma_rho = np.where(hits, np.sqrt(var_rho), rho_far_sigma_per_m)
    landmarks = np.stack([theta, phi, rho], axis=-1)
    _, jac, _ = project(landmarks, cam, cam, rot, camera)
    # at creation the origin is the camera, so d h / d rho = 0 and the information is block diagonal:
    # (theta, phi) from the pixel noise, rho from the ground-plane prior alone
    a = np.einsum("...ki,...kj->...ij", jac[..., :2], jac[..., :2]) / pixel_sigma_px**2
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    covariances = np.zeros(det.shape + (3, 3))
    covariances[..., 0, 0] = a[..., 1, 1] / det
    covariances[..., 1, 1] = a[..., 0, 0] / det
    covariances[..., 0, 1] = covariances[..., 1, 0] = -a[..., 0, 1] / det
    covariances[..., 2, 2] = sigma_rho**2
    with np.errstate(divide="ignore"):
        initial_range = np.where(hits, 1.0 / np.where(hits, rho, 1.0), np.inf)
    return landmarks, covariances, initial_range


def to_euclidean(
    landmarks: FloatArray, covariances: FloatArray, origins_m: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """World ENU positions (..., 3) and covariances (..., 3, 3) of inverse-depth landmarks (eq 41).

    First-order propagation through ``origin + m(theta, phi) / rho``; only meaningful for rho > 0.
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    theta, phi, rho = lm[..., 0], lm[..., 1], lm[..., 2]
    if np.any(rho <= 0):
        raise ValueError("to_euclidean needs rho > 0 (landmarks at infinity have no position)")
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    m = np.stack([ct * cp, ct * sp, st], axis=-1)
    jac = np.stack(
        [
            np.stack([-st * cp, -st * sp, ct], axis=-1) / rho[..., None],
            np.stack([-ct * sp, ct * cp, np.zeros_like(ct)], axis=-1) / rho[..., None],
            -m / rho[..., None] ** 2,
        ],
        axis=-1,
    )
    position = np.asarray(origins_m, dtype=np.float64) + m / rho[..., None]
    return position, jac @ covariances @ np.swapaxes(jac, -1, -2)


def behind_camera(
    landmarks: FloatArray,
    origins_m: FloatArray,
    camera_positions_m: FloatArray,
    view_directions: FloatArray,
    *,
    offset_m: float,
) -> NDArray[np.bool_]:
    """Algorithm 2: is each landmark behind a plane ``offset_m`` behind the camera?

    The plane passes through ``p'_C = p_C - offset * v_C`` with normal ``v_C`` (the camera's unit view
    direction). A landmark at ``p_L`` is culled when ``(p_L - p'_C) . v_C < 0`` (the pseudo-code's
    ``p_L . p'_C`` is a typo; the intent is the direction of the landmark from the offset camera against
    the view direction). Evaluated as ``rho (origin - p'_C) . v_C + m . v_C`` (the same sign for
    rho >= 0), so landmarks at infinity are culled when their direction points backwards.
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    v = np.asarray(view_directions, dtype=np.float64)
    back = np.asarray(camera_positions_m, dtype=np.float64) - offset_m * v
    m = ray_direction(lm[..., 0], lm[..., 1])
    d = lm[..., 2] * np.sum((np.asarray(origins_m, dtype=np.float64) - back) * v, axis=-1) + np.sum(m * v, axis=-1)
    return d < 0


@numba.njit(cache=True)
def behind_camera_active(lm, origin, active, cam_pos, view_dir, offset_m, out):  # pragma: no cover - compiled
    """Compiled :func:`behind_camera` for a filter's (N, S) landmark arrays; only ``active`` entries.

    Shapes: lm, origin (N, S, 3); active, out (N, S) bool; cam_pos, view_dir (N, 3).
    """
    n_particles, n_slots = active.shape
    for n in range(n_particles):
        vx, vy, vz = view_dir[n, 0], view_dir[n, 1], view_dir[n, 2]
        bx = cam_pos[n, 0] - offset_m * vx
        by = cam_pos[n, 1] - offset_m * vy
        bz = cam_pos[n, 2] - offset_m * vz
        for s in range(n_slots):
            out[n, s] = False
            if not active[n, s]:
                continue
            th, ph, rho = lm[n, s, 0], lm[n, s, 1], lm[n, s, 2]
            ct = np.cos(th)
            md = ct * np.cos(ph) * vx + ct * np.sin(ph) * vy + np.sin(th) * vz
            od = (origin[n, s, 0] - bx) * vx + (origin[n, s, 1] - by) * vy + (origin[n, s, 2] - bz) * vz
            out[n, s] = rho * od + md < 0.0
