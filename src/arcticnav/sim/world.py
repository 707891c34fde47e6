"""The MuJoCo glacier world: terrain heightfields, materials, sky, light and weather, the rover, and
an offscreen camera renderer that returns colour and metric depth from one render pass.

Geometry (see DESIGN.md): the drivable terrain is one heightfield (cells <= 1.2 m) at world x, y that
the rover's contacts use; it is drawn as tiles at two levels of detail (full resolution within 60 m of
the camera, every 4th node further out), which cuts the software renderer's triangle load about
tenfold. The distant mountains are a second, coarse heightfield that lies below the drivable one
inside its bounds. Exposed ice and melt water are visual-only tiles 2-3 cm above the snow (sunk below
it elsewhere), only where they occur; their outlines follow the interpolated terrain, not the grid.

MuJoCo's ``<visual><map>`` znear/zfar/fog values are fractions of ``<statistic extent>``; the world fixes
``extent = EXTENT_M`` so that those fractions are simple metre conversions.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from arcticnav.config import CameraConfig, RoverConfig, TextureConfig, WeatherConfig
from arcticnav.geometry import quat_multiply, quat_to_matrix
from arcticnav.sim import textures
from arcticnav.sim.rover import (
    ROVER_GEOM_GROUP,
    camera_in_base,
    ride_height_m,
    rover_mjcf,
    track_drive,
)
from arcticnav.sim.terrain import SURFACE_ICE, SURFACE_WATER, Site, Terrain
from arcticnav.types import CameraModel, Pose

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402  (MUJOCO_GL must be set before the import)

EXTENT_M = 1000.0  # [m] <statistic extent>: the unit of MuJoCo's fractional clip and fog distances
ZNEAR_M = 0.05  # [m]
ZFAR_M = 40000.0  # [m] far clip plane; MuJoCo draws the skybox just inside it
SKY_DEPTH_M = 20000.0  # [m] depths beyond this are sky: twice the farthest terrain a world may hold
OVERLAY_LIFT_M = {SURFACE_ICE: 0.02, SURFACE_WATER: 0.03}  # [m] above the snow surface
OVERLAY_SINK_M = 0.25  # [m] below the snow surface where the overlay is absent
PHYSICS_GROUP = 4  # the drivable heightfield that the rover touches; never drawn (its tiles are)
LOD_HIDDEN_GROUP = 5  # tiles switched off for the current frame
LOD_BLOCK_CELLS = 48  # tile side in grid cells
LOD_STRIDE = 4  # coarse tiles keep every 4th node
LOD_FINE_RADIUS_M = 60.0  # tiles closer than this to the camera are drawn at full resolution
SKY_FACE_PX = 256  # skybox face size [texels]
LOD_COARSE_DROP_M = 0.005  # [m] breaks the depth tie in the overlap strips in favour of fine tiles


def _rgb(values: tuple[float, ...] | NDArray) -> str:
    return " ".join(f"{v:.4f}" for v in values)


@dataclass(frozen=True)
class _Hfield:
    name: str
    terrain_z: NDArray[np.float64]  # (ny, nx) heights to show
    x0_m: float
    y0_m: float
    cell_m: float
    material: str
    collides: bool
    group: int = 0
    lower_m: float = 0.0  # drawn this much below the given heights

    def asset(self) -> str:
        ny, nx = self.terrain_z.shape
        rx, ry = 0.5 * (nx - 1) * self.cell_m, 0.5 * (ny - 1) * self.cell_m
        zrange = max(float(np.ptp(self.terrain_z)), 1e-3)
        return f'<hfield name="{self.name}" nrow="{ny}" ncol="{nx}" size="{rx} {ry} {zrange} 1"/>'

    def geom(self) -> str:
        ny, nx = self.terrain_z.shape
        cx = self.x0_m + 0.5 * (nx - 1) * self.cell_m
        cy = self.y0_m + 0.5 * (ny - 1) * self.cell_m
        contact = "" if self.collides else ' contype="0" conaffinity="0"'
        return (
            f'<geom name="{self.name}" type="hfield" hfield="{self.name}" material="{self.material}" '
            f'pos="{cx} {cy} {self.terrain_z.min() - self.lower_m}" group="{self.group}"{contact}/>'
        )

    def normalised(self) -> NDArray[np.float32]:
        z = self.terrain_z - self.terrain_z.min()
        return (z / max(float(z.max()), 1e-3)).astype(np.float32).ravel()


@dataclass(frozen=True)
class _Tile:
    """One square block of a visual surface at two levels of detail, and its footprint."""

    fine: _Hfield
    coarse: _Hfield
    bounds_m: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax


def _lod_tiles(
    z: NDArray[np.float64],
    terrain: Terrain,
    name: str,
    material: str,
    *,
    keep: NDArray[np.bool_] | None = None,
) -> list[_Tile]:
    """Cut a node grid on ``terrain``'s lattice into tiles with a fine and a coarse heightfield.

    The renderer shows a tile's fine version near the camera and its coarse one (every
    ``LOD_STRIDE``-th node) further out; coarse tiles reach one coarse cell into their neighbours and
    sit ``LOD_COARSE_DROP_M`` lower, so a fine tile always covers the seam and no crack opens.
    ``keep`` (node mask) drops tiles holding no True node (overlays where their class is absent).
    """
    ny, nx = z.shape
    cell, step, block = terrain.cell_m, LOD_STRIDE, LOD_BLOCK_CELLS
    tiles = []
    for r0 in range(0, ny - 1, block):
        for c0 in range(0, nx - 1, block):
            r1, c1 = min(r0 + block, ny - 1), min(c0 + block, nx - 1)
            if keep is not None and not keep[r0 : r1 + 1, c0 : c1 + 1].any():
                continue
            x0, y0 = terrain.x0_m + c0 * cell, terrain.y0_m + r0 * cell
            fine = _Hfield(f"{name}_f{r0}_{c0}", z[r0 : r1 + 1, c0 : c1 + 1], x0, y0, cell, material, False, 0)
            # Coarse nodes on the same lattice, one coarse cell beyond the block where the grid allows.
            cr0, cc0 = max(r0 - step, 0), max(c0 - step, 0)
            cr1, cc1 = min(r1 + step, ny - 1), min(c1 + step, nx - 1)
            rows = np.arange(cr0, cr1 + 1, step)
            cols = np.arange(cc0, cc1 + 1, step)
            coarse = _Hfield(
                f"{name}_c{r0}_{c0}", z[np.ix_(rows, cols)], terrain.x0_m + cc0 * cell, terrain.y0_m + cr0 * cell,
                cell * step, material, False, LOD_HIDDEN_GROUP, LOD_COARSE_DROP_M,
            )
            tiles.append(_Tile(fine, coarse, (x0, x0 + (c1 - c0) * cell, y0, y0 + (r1 - r0) * cell)))
    return tiles


def _surface_tiles(terrain: Terrain) -> list[_Tile]:
    """Snow everywhere, plus ice and melt-water overlays 2-3 cm above it where the surface says so."""
    tiles = _lod_tiles(terrain.elevation_m, terrain, "snow", "drivable")
    if terrain.surface is None:
        return tiles
    for cls, name in ((SURFACE_ICE, "ice"), (SURFACE_WATER, "water")):
        present = terrain.surface == cls
        if present.any():
            lift = np.where(present, OVERLAY_LIFT_M[cls], -OVERLAY_SINK_M)
            tiles += _lod_tiles(terrain.elevation_m + lift, terrain, name, name, keep=present)
    return tiles


def sun_direction(weather: WeatherConfig) -> NDArray[np.float64]:
    """Unit vector from the ground towards the sun in world ENU (azimuth clockwise from north)."""
    el, az = np.radians(weather.sun_elevation_deg), np.radians(weather.sun_azimuth_deg)
    return np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])


def _world_xml(
    site: Site,
    hfields: list[_Hfield],
    weather: WeatherConfig,
    camera: CameraConfig,
    rover: RoverConfig,
    textures_cfg: TextureConfig,
    start_pos_m: NDArray,
    start_yaw_rad: float,
    physics_dt_s: float,
) -> str:
    body, actuators, sensors = rover_mjcf(rover, camera, pos_m=start_pos_m, yaw_rad=start_yaw_rad)
    sun = sun_direction(weather)
    fog = ""
    if weather.fog_start_m is not None and weather.fog_end_m is not None:
        fog = f' fogstart="{weather.fog_start_m / EXTENT_M}" fogend="{weather.fog_end_m / EXTENT_M}"'
    n = textures_cfg.size_px
    repeat = 2.0 / (n * textures_cfg.texel_m)  # texuniform repeats texrepeat/2 per metre
    b = site.background
    background_size = max(b.bounds[1] - b.bounds[0], b.bounds[3] - b.bounds[2])
    shadow_box_m = 60.0
    return f"""
<mujoco model="arcticnav-{site.name}">
  <compiler angle="radian"/>
  <option timestep="{physics_dt_s}" integrator="implicitfast" cone="elliptic"/>
  <statistic extent="{EXTENT_M}" center="{start_pos_m[0]} {start_pos_m[1]} {start_pos_m[2]}"/>
  <visual>
    <global offwidth="{camera.width_px}" offheight="{camera.height_px}"/>
    <quality shadowsize="{4096 if weather.shadows else 0}" offsamples="0"/>
    <map znear="{ZNEAR_M / EXTENT_M}" zfar="{ZFAR_M / EXTENT_M}" shadowclip="{shadow_box_m / EXTENT_M}"
         haze="0"{fog}/>
    <headlight ambient="{_rgb([weather.ambient] * 3)}" diffuse="0 0 0" specular="0 0 0"/>
    <rgba fog="{_rgb(weather.fog_rgb)} 1" haze="{_rgb(weather.fog_rgb)} 1"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1="1 1 1" width="{SKY_FACE_PX}" height="{SKY_FACE_PX}"/>
    <texture name="snow" type="2d" builtin="flat" width="{n}" height="{n}" rgb1="1 1 1"/>
    <texture name="ice" type="2d" builtin="flat" width="{n}" height="{n}" rgb1="1 1 1"/>
    <texture name="water" type="2d" builtin="flat" width="256" height="256" rgb1="1 1 1"/>
    <texture name="mountains" type="2d" builtin="flat" width="2048" height="2048" rgb1="1 1 1"/>
    <material name="drivable" texture="snow" texuniform="true" texrepeat="{repeat} {repeat}"
              specular="0.05" shininess="0.05"/>
    <material name="ice" texture="ice" texuniform="true" texrepeat="{repeat} {repeat}"
              specular="0.35" shininess="0.5"/>
    <material name="water" texture="water" texuniform="true" texrepeat="0.2 0.2"
              specular="0.6" shininess="0.8"/>
    <material name="background" texture="mountains" specular="0.02"/>
    {"".join(h.asset() for h in hfields)}
  </asset>
  <worldbody>
    <light name="sun" directional="true" castshadow="{str(weather.shadows).lower()}"
           pos="{start_pos_m[0] + 20 * sun[0]} {start_pos_m[1] + 20 * sun[1]} {start_pos_m[2] + 20 * sun[2]}"
           dir="{_rgb(-sun)}" diffuse="{_rgb(np.array([1.0, 0.98, 0.94]) * weather.sun_strength)}"
           specular="{_rgb([0.3 * weather.sun_strength] * 3)}" ambient="0 0 0"/>
    <light name="sky" directional="true" castshadow="false" pos="0 0 {background_size}" dir="0 0 -1"
           diffuse="{_rgb([weather.sky_light] * 3)}" specular="0 0 0"/>
    {"".join(h.geom() for h in hfields)}
    {body}
  </worldbody>
  <actuator>{actuators}</actuator>
  <sensor>{sensors}</sensor>
</mujoco>
"""


def _set_texture(model: mujoco.MjModel, name: str, rgb: NDArray[np.uint8]) -> None:
    tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, name)
    h, w = model.tex_height[tid], model.tex_width[tid]
    if rgb.shape != (h, w, 3):
        raise ValueError(f"texture {name}: expected {(h, w, 3)}, got {rgb.shape}")
    adr = model.tex_adr[tid]
    model.tex_data[adr : adr + rgb.size] = rgb.ravel()


class World:
    """A compiled MuJoCo glacier world with the rover placed on the terrain.

    Parameters
    ----------
    site : drivable and background terrain (sim.terrain).
    weather, camera, rover, textures_cfg : configuration.
    start_xy_m : (2,) start position in world ENU; the rover is dropped onto the terrain there.
    start_yaw_rad : heading, counter-clockwise from east.
    physics_dt_s : physics time step.
    """

    def __init__(
        self,
        site: Site,
        *,
        weather: WeatherConfig,
        camera: CameraConfig,
        rover: RoverConfig,
        textures_cfg: TextureConfig,
        start_xy_m: NDArray | tuple[float, float] = (0.0, 0.0),
        start_yaw_rad: float = 0.0,
        physics_dt_s: float = 0.002,
    ) -> None:
        self.site = site
        self.weather = weather
        self.camera_config = camera
        self.rover_config = rover
        x, y = float(start_xy_m[0]), float(start_xy_m[1])
        if not site.drivable.contains(np.array(x), np.array(y), margin_m=2.0):
            raise ValueError(f"start position ({x:.1f}, {y:.1f}) m is outside the drivable terrain")
        start = np.array([x, y, float(site.drivable.elevation(np.array(x), np.array(y))) + ride_height_m(rover) + 0.05])
        d = site.drivable
        hfields = [
            _Hfield("background", site.background.elevation_m, site.background.x0_m, site.background.y0_m,
                    site.background.cell_m, "background", collides=False),
            _Hfield("drivable", d.elevation_m, d.x0_m, d.y0_m, d.cell_m, "drivable", True, PHYSICS_GROUP),
        ]
        self.tiles = _surface_tiles(d)
        hfields += [h for tile in self.tiles for h in (tile.fine, tile.coarse)]
        b = site.background.bounds
        if np.hypot(max(abs(b[0]), abs(b[1])), max(abs(b[2]), abs(b[3]))) > SKY_DEPTH_M / 2:
            raise ValueError(f"background terrain reaches beyond {SKY_DEPTH_M / 2:.0f} m from the origin")
        xml = _world_xml(site, hfields, weather, camera, rover, textures_cfg, start, start_yaw_rad, physics_dt_s)
        self.model = mujoco.MjModel.from_xml_string(xml)
        for h in hfields:
            hid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_HFIELD, h.name)
            adr, size = self.model.hfield_adr[hid], self.model.hfield_nrow[hid] * self.model.hfield_ncol[hid]
            self.model.hfield_data[adr : adr + size] = h.normalised()
        _set_texture(
            self.model, "sky",
            textures.sky_texture(
                zenith_rgb=weather.sky_zenith_rgb, horizon_rgb=weather.sky_horizon_rgb,
                cloud_cover=weather.cloud_cover, cloud_rgb=weather.cloud_rgb, face_px=SKY_FACE_PX,
                seed=textures_cfg.seed,
            ),
        )
        snow = textures.snow_texture(textures_cfg, weather.snow_tint_rgb)
        _set_texture(self.model, "snow", snow)
        _set_texture(self.model, "ice", textures.ice_texture(textures_cfg))
        _set_texture(self.model, "water", textures.water_texture(256, textures_cfg.seed))
        b = site.background
        bx, by = np.meshgrid(b.xs, b.ys)
        snow_mean = tuple(snow.reshape(-1, 3).mean(axis=0) / 255.0)
        _set_texture(
            self.model, "mountains",
            textures.mountain_texture(b.elevation_m, b.slope_deg(bx, by), snow_rgb=snow_mean, seed=textures_cfg.seed),
        )
        self._tile_geoms = np.array(
            [[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, h.name) for h in (t.fine, t.coarse)]
             for t in self.tiles], dtype=np.int64,
        ).reshape(-1, 2)
        self._tile_bounds = np.array([t.bounds_m for t in self.tiles]).reshape(-1, 4)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.camera = CameraModel.from_fovy(camera.width_px, camera.height_px, camera.fovy_deg)
        self.camera_in_base = camera_in_base(camera, rover)
        self.drive = track_drive(rover, gravity_mps2=float(-self.model.opt.gravity[2]))
        self._command = (0.0, 0.0)
        self._servo_integral = (0.0, 0.0)  # PI state of the tread servo: (speed, yaw-rate) error integrals
        self._body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "rover")
        self._treads = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"tread_{s}") for s in "lr"]
        self._velocity = np.zeros(6)
        root = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "rover_root")
        self._root_qpos = int(self.model.jnt_qposadr[root])
        accel = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SENSOR, "accel")
        self._accel_adr = self.model.sensor_adr[accel]

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def command(self, v_mps: float, omega_radps: float) -> None:
        """Set the commanded body speed [m/s] and yaw rate [rad/s] (held until the next command)."""
        self._command = (float(v_mps), float(omega_radps))

    def body_velocity(self) -> tuple[float, float]:
        """Forward speed [m/s] and yaw rate [rad/s] of the body in its own frame."""
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, self._body, self._velocity, 1)
        return float(self._velocity[3]), float(self._velocity[2])

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps, updating the tread traction servo before each."""
        dt = self.model.opt.timestep
        v_cmd, w_cmd = self._command
        for _ in range(n):
            v, omega = self.body_velocity()
            left, right, saturated = self.drive.traction(v_cmd, w_cmd, v, omega, self._servo_integral)
            self.data.ctrl[self._treads] = (left, right)
            if not saturated:
                i_v, i_w = self._servo_integral
                self._servo_integral = (i_v + (v_cmd - v) * dt, i_w + (w_cmd - omega) * dt)
            mujoco.mj_step(self.model, self.data)

    def settle(self, duration_s: float = 1.0) -> None:
        """Let the rover come to rest on the terrain with the tracks stopped."""
        self.command(0.0, 0.0)
        self.step(max(1, int(round(duration_s / self.model.opt.timestep))))

    def select_detail(self, viewpoint_xy_m: NDArray) -> None:
        """Show fine tiles within ``LOD_FINE_RADIUS_M`` of the viewpoint and coarse ones elsewhere."""
        b = self._tile_bounds
        dx = np.maximum(np.maximum(b[:, 0] - viewpoint_xy_m[0], viewpoint_xy_m[0] - b[:, 1]), 0.0)
        dy = np.maximum(np.maximum(b[:, 2] - viewpoint_xy_m[1], viewpoint_xy_m[1] - b[:, 3]), 0.0)
        near = np.hypot(dx, dy) < LOD_FINE_RADIUS_M
        self.model.geom_group[self._tile_geoms[:, 0]] = np.where(near, 0, LOD_HIDDEN_GROUP)
        self.model.geom_group[self._tile_geoms[:, 1]] = np.where(near, LOD_HIDDEN_GROUP, 0)

    def set_base_pose(self, pose: Pose) -> None:
        """Place the rover kinematically (at rest) at ``pose`` of ``base_link`` in world ENU.

        For renders at chosen poses (thesis 3.2.3: frames at random positions and headings); physics
        resumes from there on the next :meth:`step`.
        """
        self.data.qpos[self._root_qpos : self._root_qpos + 3] = pose.position_m
        self.data.qpos[self._root_qpos + 3 : self._root_qpos + 7] = pose.orientation_wxyz
        self.data.qvel[:] = 0.0
        self._servo_integral = (0.0, 0.0)
        mujoco.mj_forward(self.model, self.data)

    def base_pose(self) -> Pose:
        """``base_link`` in world ENU."""
        return Pose(self.data.xpos[self._body].copy(), self.data.xquat[self._body].copy())

    def camera_pose(self) -> Pose:
        """``camera_optical`` in world ENU."""
        base = self.base_pose()
        r = quat_to_matrix(base.orientation_wxyz)
        position = base.position_m + r @ self.camera_in_base.position_m
        return Pose(position, quat_multiply(base.orientation_wxyz, self.camera_in_base.orientation_wxyz))

    def track_speeds_mps(self) -> tuple[float, float]:
        """Left and right track speeds [m/s] the motors hold (what the encoders measure)."""
        return self.drive.track_speeds(*self._command)

    def specific_force_body(self) -> NDArray[np.float64]:
        """Accelerometer reading (specific force, gravity included) in the body frame [m/s^2]."""
        return self.data.sensordata[self._accel_adr : self._accel_adr + 3].copy()


class Renderer:
    """Offscreen renderer for the rover's forward camera: RGB and metric z-depth from one pass.

    Rover geoms (group 3) are hidden. Depth is z-depth along the optical axis in metres; pixels that
    see only sky (the skybox, drawn near the far plane) get ``inf``.
    """

    def __init__(self, world: World) -> None:
        model = world.model
        cam = world.camera_config
        self._world = world
        self.width, self.height = cam.width_px, cam.height_px
        self._gl = mujoco.GLContext(self.width, self.height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=model.ngeom + 100)
        self._option = mujoco.MjvOption()
        for group in (ROVER_GEOM_GROUP, PHYSICS_GROUP, LOD_HIDDEN_GROUP):
            self._option.geomgroup[group] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "front")
        self._perturb = mujoco.MjvPerturb()
        self._viewport = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._depth = np.empty((self.height, self.width), dtype=np.float32)
        w = world.weather
        self._fog = w.fog_start_m is not None and w.fog_end_m is not None
        self._shadows = w.shadows
        self._near = model.vis.map.znear * model.stat.extent
        self._far = model.vis.map.zfar * model.stat.extent

    def render(self) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """Return ``(rgb (H, W, 3) uint8, depth_m (H, W) float32)`` for the current state."""
        self._gl.make_current()
        self._world.select_detail(self._world.camera_pose().position_m[:2])
        mujoco.mjv_updateScene(
            self._world.model, self._world.data, self._option, self._perturb, self._camera,
            mujoco.mjtCatBit.mjCAT_ALL, self._scene,
        )
        self._scene.flags[mujoco.mjtRndFlag.mjRND_FOG] = self._fog
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self._shadows
        mujoco.mjr_render(self._viewport, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._viewport, self._context)
        rgb = np.flipud(self._rgb).copy()
        buffer = np.flipud(self._depth)
        # OpenGL's non-linear depth buffer to metric z-depth; the far plane (sky) becomes inf.
        depth = (self._near / (1.0 - buffer * (1.0 - self._near / self._far))).astype(np.float32)
        depth[depth > SKY_DEPTH_M] = np.inf
        return rgb, depth

    def close(self) -> None:
        self._context.free()
        self._gl.free()
