"""The MuJoCo glacier world: terrain heightfields, materials, sky, light and weather, the rover, and
an offscreen camera renderer that returns colour and metric depth from one render pass.

Geometry (see DESIGN.md): the drivable terrain is one heightfield (cells <= 1.2 m) whose geom sits at
world x, y; the distant mountains are a second, coarse heightfield that lies below the drivable one
inside its bounds. Exposed ice and melt water are visual-only heightfields 2-3 cm above the snow
(sunk below it elsewhere), in tiles only where they occur; their outlines follow the interpolated
terrain rather than the grid.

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
            f'pos="{cx} {cy} {self.terrain_z.min()}"{contact}/>'
        )

    def normalised(self) -> NDArray[np.float32]:
        z = self.terrain_z - self.terrain_z.min()
        return (z / max(float(z.max()), 1e-3)).astype(np.float32).ravel()


def _overlays(terrain: Terrain, surface_class: int, name: str, *, block: int = 40) -> list[_Hfield]:
    """Visual-only heightfields just above the snow where ``terrain.surface == surface_class``.

    The grid is cut into ``block`` x ``block`` cell tiles and only tiles holding the class get a
    heightfield, so the renderer draws few triangles where the class is absent.
    """
    if terrain.surface is None:
        return []
    present = terrain.surface == surface_class
    ny, nx = present.shape
    out = []
    for r0 in range(0, ny - 1, block):
        for c0 in range(0, nx - 1, block):
            r1, c1 = min(r0 + block + 1, ny), min(c0 + block + 1, nx)
            tile = present[r0:r1, c0:c1]
            if not tile.any():
                continue
            lift = np.where(tile, OVERLAY_LIFT_M[surface_class], -OVERLAY_SINK_M)
            out.append(
                _Hfield(
                    f"{name}_{r0}_{c0}", terrain.elevation_m[r0:r1, c0:c1] + lift,
                    terrain.x0_m + c0 * terrain.cell_m, terrain.y0_m + r0 * terrain.cell_m, terrain.cell_m,
                    name, collides=False,
                )
            )
    return out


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
    <texture name="sky" type="skybox" builtin="gradient" rgb1="{_rgb(weather.sky_zenith_rgb)}"
             rgb2="{_rgb(weather.sky_horizon_rgb)}" width="64" height="384"/>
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
            _Hfield("drivable", d.elevation_m, d.x0_m, d.y0_m, d.cell_m, "drivable", collides=True),
        ]
        for cls, name in ((SURFACE_ICE, "ice"), (SURFACE_WATER, "water")):
            hfields += _overlays(d, cls, name)
        b = site.background.bounds
        if np.hypot(max(abs(b[0]), abs(b[1])), max(abs(b[2]), abs(b[3]))) > SKY_DEPTH_M / 2:
            raise ValueError(f"background terrain reaches beyond {SKY_DEPTH_M / 2:.0f} m from the origin")
        xml = _world_xml(site, hfields, weather, camera, rover, textures_cfg, start, start_yaw_rad, physics_dt_s)
        self.model = mujoco.MjModel.from_xml_string(xml)
        for h in hfields:
            hid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_HFIELD, h.name)
            adr, size = self.model.hfield_adr[hid], self.model.hfield_nrow[hid] * self.model.hfield_ncol[hid]
            self.model.hfield_data[adr : adr + size] = h.normalised()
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
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.camera = CameraModel.from_fovy(camera.width_px, camera.height_px, camera.fovy_deg)
        self.camera_in_base = camera_in_base(camera, rover)
        self.drive = track_drive(rover, gravity_mps2=float(-self.model.opt.gravity[2]))
        self._command = (0.0, 0.0)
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
        for _ in range(n):
            v, omega = self.body_velocity()
            self.data.ctrl[self._treads] = self.drive.traction(*self._command, v, omega)
            mujoco.mj_step(self.model, self.data)

    def settle(self, duration_s: float = 1.0) -> None:
        """Let the rover come to rest on the terrain with the tracks stopped."""
        self.command(0.0, 0.0)
        self.step(max(1, int(round(duration_s / self.model.opt.timestep))))

    def set_base_pose(self, pose: Pose) -> None:
        """Place the rover kinematically (at rest) at ``pose`` of ``base_link`` in world ENU.

        For renders at chosen poses (thesis 3.2.3: frames at random positions and headings); physics
        resumes from there on the next :meth:`step`.
        """
        self.data.qpos[self._root_qpos : self._root_qpos + 3] = pose.position_m
        self.data.qpos[self._root_qpos + 3 : self._root_qpos + 7] = pose.orientation_wxyz
        self.data.qvel[:] = 0.0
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
        self._option.geomgroup[ROVER_GEOM_GROUP] = 0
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
