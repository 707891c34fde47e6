"""Ground truth from the rendered depth buffer against analytic geometry and MuJoCo ray casts."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from arcticnav.config import CameraConfig, RoverConfig, TextureConfig, weather_preset
from arcticnav.geometry import quat_from_euler, quat_multiply, quat_to_matrix
from arcticnav.sim.terrain import Site, Terrain
from arcticnav.sim.truth import frame_truth, image_plane_slope_deg
from arcticnav.sim.world import LOD_FINE_RADIUS_M, PHYSICS_GROUP, Renderer, World
from arcticnav.types import MENDENHALL, Pose

CAMERA = CameraConfig(width_px=320, height_px=240)
TEXTURES = TextureConfig(size_px=512)
HALF_M = 150.0


def _site(dzdx: float, dzdy: float) -> Site:
    drivable = Terrain.plane(dzdx=dzdx, dzdy=dzdy, size_m=2 * HALF_M, cell_m=1.0, origin=MENDENHALL)
    # A low, flat background far below: everything seen outside the drivable square is background.
    xs = np.arange(-3000.0, 3000.1, 100.0)
    background = Terrain(np.full((xs.size, xs.size), -200.0), xs[0], xs[0], 100.0, MENDENHALL, "low")
    return Site(drivable=drivable, background=background, name="plane")


def _render_level(site: Site, *, yaw_rad: float = 0.0):
    """Render from a level rover at the origin (placed kinematically), return world, truth."""
    world = World(
        site, weather=weather_preset("overcast"), camera=CAMERA, rover=RoverConfig(), textures_cfg=TEXTURES
    )
    z = float(site.drivable.elevation(np.array(0.0), np.array(0.0)))
    world.set_base_pose(Pose([0.0, 0.0, z + 0.16], quat_from_euler(0.0, 0.0, yaw_rad)))
    renderer = Renderer(world)
    rgb, depth = renderer.render()
    renderer.close()
    truth = frame_truth(
        0.0, depth, camera=world.camera, camera_pose=world.camera_pose(), base_pose=world.base_pose(),
        drivable=site.drivable,
    )
    return world, rgb, truth


def _project(world: World, points_world: np.ndarray) -> np.ndarray:
    cam = world.camera_pose()
    r = quat_to_matrix(cam.orientation_wxyz)
    p = (points_world - cam.position_m) @ r  # world -> optical
    k = world.camera
    return np.stack([k.fx_px * p[:, 0] / p[:, 2] + k.cx_px, k.fy_px * p[:, 1] / p[:, 2] + k.cy_px], axis=-1)


def test_flat_plane_horizon_matches_analytic_and_slope_is_zero():
    site = _site(0.0, 0.0)
    world, _, truth = _render_level(site)
    # The ground ends at the square's far edge x = HALF_M: project that edge into the image.
    ys = np.linspace(-HALF_M, HALF_M, 20001)
    edge = np.stack([np.full_like(ys, HALF_M), ys, np.zeros_like(ys)], axis=-1)
    uv = _project(world, edge)
    cols = np.arange(CAMERA.width_px)
    order = np.argsort(uv[:, 0])
    analytic_boundary = np.interp(cols, uv[order, 0], uv[order, 1])
    measured_boundary = truth.horizon_rows - 0.5  # first ground row; the boundary is half a pixel up
    assert np.all(np.isfinite(measured_boundary))
    assert np.max(np.abs(measured_boundary - analytic_boundary)) <= 1.0
    assert np.nanmax(np.abs(truth.slope_deg)) < 1e-6
    # The low background is hidden below the plane's edge: every pixel is either ground or sky.
    assert not np.any(truth.sky_mask & truth.ground_mask)
    assert np.all(truth.sky_mask | truth.ground_mask)
    assert np.all(np.isnan(truth.slope_deg[~truth.ground_mask]))


@pytest.mark.parametrize("roll_deg", [-12.0, 7.0])
def test_rolled_plane_slope_centre_column_and_elsewhere(roll_deg):
    # Camera looks east (+x); its right is south (-y). A plane rising to the right by phi: z = -tan(phi) y.
    phi = np.radians(roll_deg)
    site = _site(0.0, -np.tan(phi))
    world, _, truth = _render_level(site)
    centre = CAMERA.width_px // 2
    cx = world.camera.cx_px
    col = truth.slope_deg[:, centre][truth.ground_mask[:, centre]]
    assert col.size > 50
    # Column centre is cx = (W-1)/2, half a pixel left of this column: the azimuth is tiny but not 0.
    alpha = np.arctan((centre - cx) / world.camera.fx_px)
    assert np.max(np.abs(col - np.degrees(np.arctan(np.tan(phi) * np.cos(alpha))))) < 0.01
    assert np.max(np.abs(col - roll_deg)) < 0.5
    # Elsewhere: a ray with horizontal azimuth a sees atan(tan(phi) cos a) for a level camera.
    v, u = np.nonzero(truth.ground_mask)
    rays = np.stack([(u - cx) / world.camera.fx_px, (v - world.camera.cy_px) / world.camera.fy_px, np.ones(u.size)], -1)
    rays_world = rays @ quat_to_matrix(world.camera_pose().orientation_wxyz).T
    azimuth = np.arctan2(rays_world[:, 1], rays_world[:, 0])
    expected = np.degrees(np.arctan(np.tan(phi) * np.cos(azimuth)))
    assert np.max(np.abs(truth.slope_deg[v, u] - expected)) < 0.05


def test_depth_points_agree_with_ray_casts():
    site = _site(0.03, -0.05)
    world, _, truth = _render_level(site, yaw_rad=0.7)
    cam = world.camera_pose()
    r = quat_to_matrix(cam.orientation_wxyz)
    rng = np.random.default_rng(0)
    v, u = np.nonzero(truth.ground_mask)
    pick = rng.choice(u.size, 300, replace=False)
    k = world.camera
    drivable_id = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_GEOM, "drivable")
    physics_only = np.zeros(6, dtype=np.uint8)
    physics_only[PHYSICS_GROUP] = 1  # the collision heightfield, not the drawn tiles
    geomid = np.zeros(1, dtype=np.int32)
    near = 0
    for i in pick:
        ray = r @ np.array([(u[i] - k.cx_px) / k.fx_px, (v[i] - k.cy_px) / k.fy_px, 1.0])
        dist = mujoco.mj_ray(
            world.model, world.data, cam.position_m, ray / np.linalg.norm(ray), physics_only, 1, -1, geomid
        )
        assert geomid[0] == drivable_id
        z_depth = dist / np.linalg.norm(ray)  # ray has unit optical z before normalising
        if z_depth < 0.8 * LOD_FINE_RADIUS_M:  # drawn at full resolution: the same surface
            near += 1
            assert abs(z_depth - truth.depth_m[v[i], u[i]]) < 0.01 + 2e-4 * z_depth**2
        else:  # coarse tiles, drawn 5 mm low: a few per cent at grazing angles
            assert abs(z_depth - truth.depth_m[v[i], u[i]]) < 0.05 * z_depth
    assert near > 100


def test_image_plane_slope_sign_convention():
    # Looking north (+y), right is east (+x): terrain rising to the east is positive.
    assert image_plane_slope_deg(np.array([0.1, 0.0]), np.array([0.0, 1.0, -0.2])) == pytest.approx(
        np.degrees(np.arctan(0.1))
    )
    assert image_plane_slope_deg(np.array([0.1, 0.0]), np.array([0.0, -1.0, -0.2])) == pytest.approx(
        -np.degrees(np.arctan(0.1))
    )


def test_camera_pose_composes_mounting():
    site = _site(0.0, 0.0)
    world = World(site, weather=weather_preset("overcast"), camera=CAMERA, rover=RoverConfig(), textures_cfg=TEXTURES)
    world.set_base_pose(Pose([1.0, 2.0, 0.16], quat_from_euler(0.0, 0.0, np.pi / 2)))
    cam = world.camera_pose()
    # Facing north: the optical axis points north and down by the configured pitch.
    forward = quat_to_matrix(cam.orientation_wxyz)[:, 2]
    p = np.radians(CAMERA.pitch_down_deg)
    assert np.allclose(forward, [0.0, np.cos(p), -np.sin(p)], atol=1e-9)
    assert np.allclose(cam.position_m, [1.0, 2.0 + CAMERA.forward_m, CAMERA.height_m], atol=1e-9)
    expected = quat_multiply(quat_from_euler(0.0, 0.0, np.pi / 2), world.camera_in_base.orientation_wxyz)
    assert np.allclose(np.abs(np.dot(cam.orientation_wxyz, expected)), 1.0)
