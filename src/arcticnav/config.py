"""Configuration models (pydantic) for every stage; YAML load/save.

Every field carries its unit in its name or its description; degrees appear only in fields named
``*_deg``. A run saves its resolved configuration beside its results (``save_yaml``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class GpsConfig(_Model):
    """Consumer GPS receiver (thesis 4.3.7: 1 Hz fixes, 10 m rated accuracy, HDOP/VDOP reported)."""

    rate_hz: float = Field(1.0, gt=0)
    model: Literal["white", "markov"] = "markov"
    sigma_m: float = Field(10.0, ge=0, description="rated 1-sigma error per horizontal axis at HDOP 1 [m]")
    markov_tau_s: float = Field(
        120.0, gt=0, description="correlation time of the Gauss-Markov drift (markov model) [s]"
    )
    markov_white_sigma_m: float = Field(
        0.5, ge=0, description="white receiver jitter added on top of the drift (markov model) [m]"
    )
    hdop_mean: float = Field(1.0, gt=0)
    hdop_std: float = Field(0.15, ge=0, description="std of the slowly varying HDOP")
    hdop_tau_s: float = Field(300.0, gt=0, description="correlation time of the HDOP variation [s]")
    hdop_min: float = Field(
        0.6, gt=0, description="lower clip of the varying HDOP (never above hdop_mean in effect)"
    )
    vdop_per_hdop: float = Field(1.6, gt=0, description="VDOP / HDOP ratio")
    outage_rate_per_h: float = Field(2.0, ge=0, description="mean number of outages per hour")
    outage_mean_s: float = Field(8.0, gt=0, description="mean outage length [s]")


class OdometryConfig(_Model):
    """Wheel odometry from track encoders; slip comes from the physics plus these errors."""

    rate_hz: float = Field(20.0, gt=0)
    encoder_noise_frac: float = Field(0.02, ge=0, description="white noise on each track speed, fraction")
    scale_error_std_frac: float = Field(
        0.03, ge=0, description="std of a per-traverse constant track-speed scale error (soft snow)"
    )
    effective_track_m: float | None = Field(
        None, gt=0,
        description="track separation used by the odometry to turn speeds into yaw rate [m]; "
        "None: the simulated rover's tread separation",
    )


class ImuConfig(_Model):
    """3-axis accelerometer (thesis Table 1: +-0.01 g)."""

    rate_hz: float = Field(50.0, gt=0)
    noise_std_mps2: float = Field(0.05, ge=0, description="white noise per axis [m/s^2]")
    bias_std_mps2: float = Field(0.05, ge=0, description="std of a constant per-axis bias [m/s^2]")


class CameraConfig(_Model):
    """Forward camera (the SnoMote's Axis camera: 640x480)."""

    width_px: int = Field(640, ge=16)
    height_px: int = Field(480, ge=16)
    fovy_deg: float = Field(45.0, gt=1, lt=170)
    rate_hz: float = Field(5.0, gt=0)
    height_m: float = Field(0.4, gt=0, description="optical centre above the ground when level [m]")
    pitch_down_deg: float = Field(10.0, ge=-45, le=80)
    forward_m: float = Field(0.3, description="optical centre ahead of the body centre [m]")
    jpeg_quality: int | None = Field(None, ge=1, le=100, description="None: PNG (lossless) in the bag")


class RoverConfig(_Model):
    """SnoMote Mk2-like skid-steered dual-tread rover."""

    length_m: float = 0.7
    width_m: float = 0.45
    body_height_m: float = 0.18
    mass_kg: float = 9.0
    wheel_radius_m: float = 0.07
    wheels_per_side: int = Field(4, ge=2)
    wheelbase_m: float = Field(0.5, gt=0, description="first to last road wheel of a tread [m]")
    friction: float = Field(0.9, gt=0, description="tread-snow traction coefficient (limits the drive force)")
    lateral_friction: float = Field(
        0.4, gt=0, description="road wheel-snow friction: lateral grip, and the resistance to turning"
    )
    max_yaw_rate_radps: float = 0.8


class WeatherConfig(_Model):
    """Sky, light and atmosphere of the scene."""

    name: str = "overcast"
    sun_elevation_deg: float = Field(30.0, ge=-10, le=90)
    sun_azimuth_deg: float = Field(135.0, description="compass azimuth, clockwise from north")
    sun_strength: float = Field(0.3, ge=0, le=1.5)
    ambient: float = Field(0.55, ge=0, le=1.5, description="ambient light (the headlight's ambient term)")
    sky_light: float = Field(0.25, ge=0, le=1.5, description="diffuse light from the zenith (overcast sky)")
    shadows: bool = Field(
        False,
        description="cast shadows: 3x render time, and MuJoCo's shadow map speckles the terrain beyond "
        "the shadow box; off in every preset, on with shadows=true",
    )
    sky_zenith_rgb: tuple[float, float, float] = (0.62, 0.66, 0.72)
    sky_horizon_rgb: tuple[float, float, float] = (0.85, 0.86, 0.88)
    cloud_cover: float = Field(1.0, ge=0, le=1, description="fraction of the sky under cloud")
    cloud_rgb: tuple[float, float, float] = (0.80, 0.81, 0.83)
    fog_start_m: float | None = Field(None, gt=0, description="None: no fog")
    fog_end_m: float | None = Field(None, gt=0)
    fog_rgb: tuple[float, float, float] = (0.9, 0.9, 0.92)
    snow_tint_rgb: tuple[float, float, float] = (0.96, 0.97, 1.0)


WEATHER_PRESETS: dict[str, WeatherConfig] = {
    "clear": WeatherConfig(
        name="clear", sun_elevation_deg=35.0, sun_strength=0.75, ambient=0.35, sky_light=0.15,
        sky_zenith_rgb=(0.28, 0.48, 0.80), sky_horizon_rgb=(0.78, 0.85, 0.93), cloud_cover=0.3,
        cloud_rgb=(0.97, 0.97, 0.98),
    ),
    "overcast": WeatherConfig(name="overcast"),
    "flat_light": WeatherConfig(
        name="flat_light", sun_strength=0.05, ambient=0.85, sky_light=0.08, sky_zenith_rgb=(0.80, 0.81, 0.83),
        sky_horizon_rgb=(0.88, 0.88, 0.89), cloud_rgb=(0.86, 0.86, 0.87), fog_start_m=600.0, fog_end_m=6000.0,
        fog_rgb=(0.86, 0.86, 0.87),
    ),
    "whiteout": WeatherConfig(
        name="whiteout", sun_strength=0.0, ambient=0.9, sky_light=0.05, sky_zenith_rgb=(0.9, 0.9, 0.91),
        sky_horizon_rgb=(0.91, 0.91, 0.92), cloud_rgb=(0.91, 0.91, 0.92), fog_start_m=40.0, fog_end_m=400.0,
        fog_rgb=(0.91, 0.91, 0.92),
        snow_tint_rgb=(0.97, 0.97, 0.98),
    ),
}


class TextureConfig(_Model):
    """Ground textures; see sim/textures.py for why these values (issue 2, item 3)."""

    size_px: int = Field(4096, ge=256, description="side of the square snow/ice detail texture")
    texel_m: float = Field(0.005, gt=0, description="ground size of one texel [m]")
    grain_contrast: float = Field(0.22, ge=0, le=1)
    streak_strength: float = Field(0.015, ge=0, le=1, description="faint wind streaks (strong ones bias slope)")
    seed: int = 7


class SimConfig(_Model):
    """Everything `arcticnav sim record` needs besides the path."""

    world: str = Field("hummocky", description="terrain preset name or a GeoTIFF path")
    weather: str = "overcast"
    seed: int = 0
    duration_s: float = Field(60.0, gt=0)
    physics_dt_s: float = Field(0.002, gt=0, le=0.01)
    cruise_speed_mps: float = Field(0.6, gt=0)
    gps: GpsConfig = GpsConfig()
    odometry: OdometryConfig = OdometryConfig()
    imu: ImuConfig = ImuConfig()
    camera: CameraConfig = CameraConfig()
    rover: RoverConfig = RoverConfig()
    textures: TextureConfig = TextureConfig()


def weather_preset(name: str, **overrides: object) -> WeatherConfig:
    """A named weather preset with optional field overrides (e.g. ``sun_elevation_deg=10``)."""
    if name not in WEATHER_PRESETS:
        raise ValueError(f"unknown weather preset {name!r}; expected one of {sorted(WEATHER_PRESETS)}")
    return WEATHER_PRESETS[name].model_copy(update=overrides)


def load_yaml(path: str | Path, model: type[_Model] = SimConfig) -> _Model:
    """Load a YAML file into ``model`` (unknown keys are an error)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"cannot read config {path}: {exc}") from exc
    return model.model_validate(data)


def save_yaml(config: BaseModel, path: str | Path) -> None:
    """Write the resolved configuration (all defaults spelled out) as YAML."""
    Path(path).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
