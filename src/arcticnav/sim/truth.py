"""Per-frame ground truth from the known geometry: masks, depth and image-plane slope.

A ray cast per pixel (``mj_multiRay``) took 133 s per frame in the prototype; instead each pixel's 3-D
point comes from the rendered depth buffer, and the terrain's analytic gradient is evaluated there.
Ray casts are used only in the tests, to check.

Definitions (DESIGN.md):

- ground mask: pixels whose ray meets the drivable terrain (snow, ice or water overlays included). The
  mountains' heightfield lies below the drivable one inside its bounds, so a pixel is ground exactly
  when its 3-D point lies inside the drivable bounds.
- sky mask: pixels whose ray meets no geometry (depth at the far plane).
- image-plane slope: the terrain's angle along the horizontal direction perpendicular to the pixel's
  ray, in degrees, positive where the ground rises to the right; NaN off the ground.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import quat_to_matrix
from arcticnav.sim.terrain import Terrain
from arcticnav.types import CameraModel, FrameTruth, Pose


def pixel_rays(camera: CameraModel) -> NDArray[np.float64]:
    """(H, W, 3) optical-frame ray directions with unit z (so ``point = depth * ray``)."""
    u = np.arange(camera.width_px, dtype=np.float64)
    v = np.arange(camera.height_px, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    return np.stack(
        [(uu - camera.cx_px) / camera.fx_px, (vv - camera.cy_px) / camera.fy_px, np.ones_like(uu)], axis=-1
    )


def image_plane_slope_deg(
    gradient: NDArray[np.float64], ray_world: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Image-plane slope [deg] of terrain with ``gradient`` (..., 2) seen along ``ray_world`` (..., 3).

    The slope is taken along the horizontal unit vector ``normalize(ray x up)``, which points to the
    right of the ray; NaN where the ray is vertical.
    """
    right = np.stack([ray_world[..., 1], -ray_world[..., 0]], axis=-1)  # (ray x z_up) horizontal part
    norm = np.linalg.norm(right, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.sum(gradient * right, axis=-1) / norm
    return np.degrees(np.arctan(rate))


def frame_truth(
    t_s: float,
    depth_m: NDArray[np.float32],
    *,
    camera: CameraModel,
    camera_pose: Pose,
    base_pose: Pose,
    drivable: Terrain,
    rays: NDArray[np.float64] | None = None,
) -> FrameTruth:
    """Ground truth of one frame from its metric z-depth image.

    Parameters
    ----------
    depth_m : (H, W) float32 z-depth along the optical axis [m], ``inf`` where only sky is seen.
    camera_pose : ``camera_optical`` in world ENU.
    base_pose : ``base_link`` in world ENU (stored in the truth).
    drivable : the drivable terrain (analytic gradient source).
    rays : optional cached :func:`pixel_rays` of ``camera``.
    """
    if depth_m.shape != (camera.height_px, camera.width_px):
        raise ValueError(f"depth must be {(camera.height_px, camera.width_px)}, got {depth_m.shape}")
    rays = pixel_rays(camera) if rays is None else rays
    sky = ~np.isfinite(depth_m)
    r = quat_to_matrix(camera_pose.orientation_wxyz)
    rays_world = rays @ r.T
    depth = np.where(sky, 0.0, depth_m).astype(np.float64)
    points = camera_pose.position_m + depth[..., None] * rays_world
    ground = ~sky & drivable.contains(points[..., 0], points[..., 1])
    slope = np.full(depth_m.shape, np.nan, dtype=np.float32)
    g = drivable.gradient(points[ground, 0], points[ground, 1])
    slope[ground] = image_plane_slope_deg(g, rays_world[ground])
    depth_out = np.where(sky, np.nan, depth_m).astype(np.float32)
    return FrameTruth(
        t_s=t_s, base_pose=base_pose, ground_mask=ground, sky_mask=sky, depth_m=depth_out, slope_deg=slope
    )
