"""Configuration models (pydantic) for every stage; YAML load/save.

Every field carries its unit in its name or its description; degrees appear only in fields named
``*_deg``. A run saves its resolved configuration beside its results (``save_yaml``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, ValidationError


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
    """Load a YAML file into ``model`` (unknown keys are an error).

    Raises ValueError with one line naming the file, the first bad field and why (pydantic's own report
    spans several lines, and the command line shows only the first).
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"cannot read config {path}: {exc}") from exc
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "(top level)"
        raise ValueError(f"{path}: {where}: {first['msg']} ({model.__name__})") from None


def save_yaml(config: BaseModel, path: str | Path) -> None:
    """Write the resolved configuration (all defaults spelled out) as YAML."""
    Path(path).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))


class FeatureConfig(_Model):
    """Glacial feature front end (thesis 4.2): enhancement, detector, matching, essential-matrix RANSAC.

    SURF (the thesis's detector) is patented and absent from the PyPI OpenCV wheels; the closest
    free equivalents are SIFT and AKAZE. The corner detectors ``gftt`` (Shi-Tomasi) and ``harris``
    have no descriptor of their own and are described by upright ORB (rBRIEF) descriptors; ``mser``
    regions by upright SIFT descriptors (see ``vision/features.py``).

    Default detector ``harris``: the most essential-matrix inliers per millisecond among the detectors
    that give >= 100 inliers per frame pair on every simulated site (``arcticnav eval features``,
    docs/features.md; ``gftt`` is a tie within timing noise, ``sift`` gives twice the inliers at ~10x
    the time and is the scale-invariant choice for long landmark tracks).
    """

    detector: Literal["gftt", "harris", "sift", "orb", "akaze", "brisk", "mser"] = "harris"
    max_features: int = Field(1000, ge=1, description="keep at most this many strongest features per frame")
    clahe: bool = Field(True, description="contrast-limited adaptive histogram equalisation first (4.2.1)")
    clahe_clip_limit: float = Field(2.0, gt=0, description="CLAHE clip limit (OpenCV units)")
    clahe_tiles: int = Field(8, ge=1, description="CLAHE tiles per image side")
    ratio: float = Field(0.8, gt=0, le=1, description="Lowe ratio test threshold (best / second best)")
    mutual: bool = Field(False, description="also require mutual nearest neighbours")
    ransac_threshold_px: float = Field(1.0, gt=0, description="essential-matrix RANSAC threshold [px]")
    grid: tuple[int, int] | None = Field(
        None,
        description="spread the budget over (cells across, cells down) of the image: each cell keeps its "
        "strongest features up to an equal share of max_features, the unused share of sparse cells (sky) "
        "going to the others; None keeps the strongest features of the whole image",
    )
    min_response_frac: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="drop features weaker than this fraction of the frame's strongest response (the corner "
        "detectors' quality level; None: 0.01 for gftt/harris, no floor for the others)",
    )

    def model_post_init(self, context: object, /) -> None:
        """Reject a grid with fewer than one cell across or down."""
        if self.grid is not None and (self.grid[0] < 1 or self.grid[1] < 1):
            raise ValueError(f"FeatureConfig.grid: cells must be >= 1 each, got {self.grid}")


class CompassConfig(_Model):
    """Visual compass: camera rotation between frames from far-field tracks (vision/compass.py)."""

    enabled: bool = Field(True, description="replace the odometry's yaw change by the compass's where it works")
    scale: float = Field(0.5, gt=0, le=1, description="track in the image downscaled by this factor")
    margin_px: float = Field(5.0, description="far field: rows above the mount's flat-ground horizon + this [px]")
    max_corners: int = Field(100, ge=2, description="corners tracked per frame at most")
    quality: float = Field(0.01, gt=0, lt=1, description="goodFeaturesToTrack quality level")
    min_distance_px: float = Field(7.0, gt=0, description="corner spacing at full resolution [px]")
    window_px: int = Field(15, ge=5, description="Lucas-Kanade window [px, tracking frame]")
    pyramid_levels: int = Field(3, ge=0, description="Lucas-Kanade pyramid levels")
    threshold_px: float = Field(1.0, gt=0, description="RANSAC inlier threshold [px, full resolution]")
    ransac_iterations: int = Field(60, ge=1, description="two-point RANSAC samples")
    min_inliers: int = Field(12, ge=2, description="fewer inliers: no measurement (odometry yaw is used)")
    sigma_rad: float = Field(0.0005, gt=0, description="yaw-change noise of one compass measurement [rad]")
    odometry_gate_rad: float = Field(
        0.05, ge=0, description="a compass yaw change further than this (+ odometry_gate_frac of the turn) "
        "from the odometry's is rejected: a guard against gross failures only, the odometry's own yaw "
        "change errs by 0.4-0.5 deg per frame (median) and up to 2.3 deg in turns [rad per frame]",
    )
    odometry_gate_frac: float = Field(0.2, ge=0, description="part of the gate proportional to the odometry's turn")
    yaw_drift_rad_per_sqrt_m: float = Field(
        0.002, ge=0, description="heading drift of the odometric frame while the compass works (replaces "
        "drift_yaw_sigma_rad_per_sqrt_m in the shared drift filter and the smoother) [rad/sqrt(m)]",
    )


class TrackerConfig(_Model):
    """Feature tracking front end: ground corners followed by pyramidal Lucas-Kanade (vision/tracks.py).

    A corner keeps its track id while it is tracked, so the SLAM filter can associate it with its
    landmark by id (``LocalizationConfig.association = "track"``) instead of re-detecting and matching
    descriptors in every frame.
    """

    max_tracks: int = Field(300, ge=1, description="tracks kept at most; new corners fill up to this")
    quality: float = Field(0.01, gt=0, lt=1, description="goodFeaturesToTrack quality level")
    min_distance_px: float = Field(8.0, gt=0, description="new corners at least this far from any track [px]")
    block_size_px: int = Field(3, ge=3, description="goodFeaturesToTrack block size [px]")
    detect_clahe: bool = Field(
        True, description="find new corners in the CLAHE-enhanced grey image: the quality level is relative to "
        "the strongest corner, so one strong corner in the plain image (a rock) would hide the snow grain",
    )
    track_clahe: bool = Field(
        False, description="track in the CLAHE-enhanced grey image (else the plain grey): CLAHE's tiles stay "
        "in the image while the ground moves, which breaks the flow's brightness constancy",
    )
    clahe_clip_limit: float = Field(2.0, gt=0, description="CLAHE clip limit (OpenCV units)")
    clahe_tiles: int = Field(8, ge=1, description="CLAHE tiles per image side")
    window_px: int = Field(21, ge=5, description="Lucas-Kanade window side [px]")
    pyramid_levels: int = Field(2, ge=0, description="Lucas-Kanade pyramid levels above the full image")
    min_eig_threshold: float = Field(
        1e-5, gt=0, description="Lucas-Kanade drops a point whose window's gradient matrix has a smaller "
        "minimum eigenvalue (per pixel, OpenCV units: intensities / 255 squared)",
    )
    fb_threshold_px: float = Field(
        1.0, gt=0, description="forward-backward check: drop a track that does not return within this [px]"
    )
    horizon_margin_px: float = Field(
        10.0, description="corners only below the camera mount's flat-ground horizon row + this [px]"
    )
    min_corner_range_m: float | None = Field(
        3.0, gt=0, description="new corners only where the flat ground lies at least this far ahead (nearer "
        "ground leaves the image within a few frames); None: down to the bottom [m]",
    )
    border_px: int = Field(8, ge=0, description="drop tracks and skip corners this close to the border [px]")
    flow_prior: bool = Field(
        True, description="with a body motion: warp the previous image by the flat-ground homography of "
        "that motion and track from the warped image, starting at each point's predicted position; else "
        "plain pyramidal Lucas-Kanade from the old positions",
    )
    base_above_ground_m: float = Field(
        0.16, ge=0, description="height of base_link above the ground for the flow prior [m]"
    )
    prior_max_range_m: float = Field(
        60.0, gt=0, description="flow prior: ground rays farther than this are treated as at infinity [m]"
    )


class LocalizationConfig(_Model):
    """GPS-fused FastSLAM particle filter with inverse-depth landmarks (thesis 4.3, Algorithms 1-2).

    Noise terms are 1-sigma. Motion noise follows eqs 35-38: white noise on the odometry (or commanded)
    speed and yaw rate, plus a small per-step diffusion of position and attitude (the thesis's Lambda).
    """

    particles: int = Field(100, ge=1, description="number of pose particles N")
    motion_source: Literal["odometry", "commands"] = Field(
        "odometry", description="wheel odometry increments, or commanded (v, w) when no odometry arrives"
    )
    sigma_v_mps: float = Field(0.03, ge=0, description="speed noise sigma_v (eq 37) [m/s]")
    sigma_v_frac: float = Field(0.03, ge=0, description="speed noise proportional to the speed [fraction]")
    sigma_w_radps: float = Field(0.02, ge=0, description="yaw-rate noise sigma_w (eq 37) [rad/s]")
    sigma_position_m: float = Field(0.003, ge=0, description="per-step position diffusion (Lambda) [m]")
    sigma_attitude_rad: float = Field(
        0.008, ge=0, description="per-step roll/pitch diffusion about the body x, y axes (Lambda) [rad]"
    )
    odometry_scale_sigma_frac: float = Field(
        0.03, ge=0, description="prior spread of a per-particle odometry scale factor (beyond the thesis)"
    )
    odometry_scale_walk_frac: float = Field(
        0.0005, ge=0, description="per-step random walk of the odometry scale factor [fraction]"
    )
    drift_sigma_m_per_sqrt_m: float = Field(
        0.05, ge=0, description="random-walk drift of the frame that vision cannot see (translation of the "
        "particles with their maps): sigma after d metres driven is this * sqrt(d) [m/sqrt(m)]",
    )
    drift_sigma_min_m: float = Field(0.0005, ge=0, description="translation drift per frame at least [m]")
    drift_yaw_sigma_rad_per_sqrt_m: float = Field(
        0.02, ge=0, description="random-walk heading drift of that frame: sigma after d metres is this * "
        "sqrt(d) [rad/sqrt(m)]",
    )
    sigma_w_frac: float = Field(
        0.1, ge=0, description="yaw-rate noise proportional to the yaw rate (skid-steer slip) [fraction]"
    )
    calibrate_odometry: bool = Field(
        True, description="estimate the odometric distance scale and yaw-rate scale errors from GPS in the "
        "smoother (localization/smoother.py; beyond the thesis: encoder scale and skid-steer slip)",
    )
    calib_scale_sigma_frac: float = Field(
        0.05, gt=0, description="prior sigma of the odometric distance scale error [fraction]"
    )
    calib_yaw_scale_sigma_frac: float = Field(
        0.05, gt=0, description="prior sigma of the odometric yaw-rate scale error [fraction]"
    )
    calib_walk_frac_per_sqrt_m: float = Field(
        0.0005, ge=0, description="random walk of both scale errors: sigma after d metres is this * sqrt(d)"
    )
    pixel_sigma_px: float = Field(1.5, gt=0, description="feature measurement noise R (eq 47) [px]")
    vision_weight_exponent: float = Field(
        1.0, ge=0, le=1, description="tempering of the visual association likelihoods (1: thesis)"
    )
    vision_min_ess_frac: float | None = Field(
        0.8, gt=0, le=1, description="temper the visual weights so they lower the ESS by this factor at most "
        "(None: no tempering)"
    )
    base_above_ground_m: float = Field(
        0.16, ge=0, description="height of base_link above the local ground plane (eq 44) [m]"
    )
    rho_sigma_frac: float = Field(0.5, gt=0, description="initial inverse-depth sigma / rho (eq 44 prior)")
    rho_far_sigma_per_m: float = Field(
        0.02, gt=0, description="initial inverse-depth sigma of landmarks at infinity (rho = 0) [1/m]"
    )
    rho_tilt_sigma_deg: tuple[NonNegativeFloat, NonNegativeFloat] = Field(
        (0.0, 0.0), description="(pitch, roll) 1-sigma of the ground ahead against the rover's up axis, "
        "propagated into the initial inverse-depth variance (landmarks.initialize; beyond the thesis; "
        "(0, 0): the thesis's rho_sigma_frac prior alone) [deg]"
    )
    max_init_range_m: float = Field(
        60.0, gt=0, description="ground-plane intersections farther than this start at rho = 0 [m]"
    )
    gate_sigma: float = Field(3.0, gt=0, description="association gate on the predicted measurement [sigma]")
    gate_candidates: int = Field(4, ge=1, description="descriptor-nearest features tried per landmark")
    max_descriptor_distance: float | None = Field(
        None, gt=0, description="reject matches farther than this in descriptor space; None: 0.6 of "
        "the descriptor scale (L2 of unit SIFT: 300; Hamming: 80)",
    )
    p_new: float = Field(0.05, gt=0, le=1, description="association probability of a new landmark")
    p_missing: float = Field(0.05, gt=0, le=1, description="probability of a landmark not observed")
    ess_threshold_frac: float = Field(0.5, gt=0, le=1, description="resample when ESS < this * N")
    cull_distance_m: float = Field(3.0, ge=0, description="culling plane behind the camera, alpha [m]")
    max_landmarks: int = Field(500, ge=1, description="active landmark slots per particle")
    max_new_landmarks: int = Field(40, ge=0, description="new landmarks per frame at most")
    miss_limit: int = Field(4, ge=1, description="drop a landmark after this many misses in view in a row")
    min_observations_export: int = Field(2, ge=1, description="observations a landmark needs to be exported")
    gps_sigma_rated_m: float = Field(10.0, gt=0, description="rated GPS accuracy sigma_GPS (eq 50) [m]")
    gps_fusion: Literal["eskf", "weight"] = Field(
        "eskf", description="weight: thesis eqs 48-50 on every particle; eskf: an error-state Kalman filter "
        "of the frame drift shared by all particles (beyond the thesis, see localization/gps.py)",
    )
    gps_error_model: Literal["white", "markov"] = Field(
        "white", description="receiver error model of the eskf: white, or a Gauss-Markov bias state"
    )
    gps_markov_tau_s: float = Field(120.0, gt=0, description="Gauss-Markov correlation time (markov) [s]")
    gps_white_sigma_m: float = Field(0.5, gt=0, description="white part of the receiver error (markov) [m]")
    gps_weight_exponent: float = Field(
        1.0, ge=0, le=1, description="tempering of the GPS weight (< 1 for time-correlated GPS errors)"
    )
    initial_yaw_deg: float | None = Field(
        None, description="prior heading (ENU, counter-clockwise from east) [deg]; None: from GPS vs odometry"
    )
    initial_yaw_sigma_deg: float = Field(5.0, gt=0, description="sigma of a given heading prior [deg]")
    initial_roll_pitch_sigma_deg: float = Field(
        1.0, ge=0, description="spread of the initial roll and pitch around the accelerometer's [deg]"
    )
    init_yaw_max_sigma_deg: float = Field(
        4.0, gt=0, description="start once the GPS-vs-odometry heading fit is this certain [deg]"
    )
    init_max_frames: int = Field(1500, ge=1, description="start with the best heading fit after this many frames")
    initial_position_enu_m: tuple[float, float, float] | None = Field(
        None, description="prior start position of base_link, world ENU [m]; None: from the GPS fit"
    )
    initial_position_sigma_m: float | None = Field(
        None, gt=0, description="initial position spread [m]; None: from the GPS fit's covariance"
    )
    accelerometer: bool = Field(True, description="weight roll and pitch by the gravity direction")
    accel_sigma_mps2: float = Field(
        0.1, gt=0, description="scale of the accelerometer residual in the gravity weighting [m/s^2]"
    )
    accelerometer_proposal: bool = Field(
        True, description="sample roll/pitch from their posterior given the accelerometer (else only weight)"
    )
    accel_dof: float | None = Field(
        4.0, gt=0, description="Student-t degrees of freedom of the gravity weighting (None: Gaussian)"
    )
    accel_reject_mps2: float = Field(
        1.5, gt=0, description="skip the gravity weighting when | |f| - g | exceeds this [m/s^2]"
    )
    features: FeatureConfig = FeatureConfig(max_features=300)
    compass: CompassConfig = CompassConfig()
    association: Literal["descriptor", "track"] = Field(
        "track", description="descriptor: detect features in every frame and associate by the gate then "
        "the descriptor distance (thesis 4.3.6); track: follow corners with the feature tracker and "
        "associate a feature with the landmark of its track id (still gated, eq 47)",
    )
    tracker: TrackerConfig = TrackerConfig()


class MappingConfig(_Model):
    """Gaussian-process terrain map (thesis chapter 5; ``arcticnav.mapping``, docs/terrain.md).

    Kernel: one SE term (eq 51: ``variance_m2``, ``lengthscale_m`` = sqrt(gamma)), or a sum given as
    ``kernel_terms`` [(variance_m2, lengthscale_m), ...]. The mean (a plane by default) is marginalised
    with the prior std ``mean_prior_std`` = (offset [m], gradient [m/m]) about its least-squares fit.
    ``TerrainGP.from_config`` and ``arcticnav.mapping.build.build_map`` read this model.
    """

    variance_m2: float = Field(10.0, gt=0, description="SE signal variance alpha (eq 51) [m^2]")
    lengthscale_m: float = Field(17.75, gt=0, description="SE length scale l = sqrt(gamma) (eq 51) [m]")
    kernel_terms: list[tuple[float, float]] | None = Field(
        None, description="sum kernel: (variance_m2, lengthscale_m) per SE term; overrides the two above"
    )
    optimize: bool = Field(False, description="fit variances, length scales, noise scales by eq 75 first")
    mean: Literal["plane", "constant", "zero"] = Field("plane", description="mean surface")
    mean_prior_std: tuple[float, float] | None = Field(
        (100.0, 0.5), description="prior std of the mean's (offset [m], gradient [m/m]); None: fixed mean"
    )
    solver: Literal["exact", "scalable"] = Field("scalable", description="dense Cholesky or reduced-rank")
    elevation_noise_scale: float = Field(1.0, gt=0, description="multiplier of the elevation variances")
    slope_noise_scale: float = Field(1.0, gt=0, description="multiplier of the slope variances")
    jitter: float = Field(1e-8, ge=0, description="relative diagonal jitter (exact solver)")
    basis_factor: float = Field(
        4.5, gt=0, description="reduced-rank basis size rule: M per axis >= basis_factor * 2 L / (pi l)"
    )
    margin_lengthscales: float = Field(2.5, ge=0, description="basis box margin beyond the map [length scales]")
    max_basis: int = Field(6400, ge=16, description="largest basis (M_x * M_y) before the tiled solver is needed")
    resolution_m: float = Field(1.0, gt=0, description="map cell size [m]")
    landmark_max_sigma_m: float = Field(5.0, gt=0, description="keep landmarks with 1-sigma ellipsoid within [m]")
    landmark_min_init_range_m: float = Field(
        20.0, ge=0, description="keep landmarks initialised farther than this from the rover [m]"
    )
    slope_grid_spacing_m: float = Field(5.0, gt=0, description="slope observations averaged on this grid [m]")
    slope_grid_radius_m: float = Field(2.5, gt=0, description="averaging radius around each grid node [m]")
    slope_error_correlation: float = Field(
        0.0, ge=0, le=1, description="correlation of slope-sample errors at one node (0: independent)"
    )
    attitude_sigma: float | None = Field(
        None, gt=0, description="per-axis std of the rover's attitude error in the slopes [tan; 0.0175 = 1 deg]; "
        "None: off. Needs slopes with path_m (docs/terrain.md round 7)"
    )
    attitude_corr_m: float = Field(20.0, gt=0, description="correlation length of the attitude error along the path [m]")
    tiled: bool = Field(False, description="tiled solver on dask.distributed (maps past one machine)")
    tile_m: float = Field(500.0, gt=0, description="tile core side [m]")
    tile_overlap_m: float | None = Field(None, ge=0, description="blend zone per side [m]; None: 3 x longest l")
    tile_halo_m: float | None = Field(None, ge=0, description="extra data margin [m]; None: 3 x longest l")
    scheduler: str | None = Field(None, description="dask scheduler address; None: a LocalCluster")
    n_workers: int = Field(2, ge=1, description="LocalCluster worker processes (one thread each)")
    worker_memory_limit: str = Field("4GiB", description="LocalCluster memory limit per worker")


class StackConfig(_Model):
    """The whole stack on one recorded traverse (``arcticnav run``, :func:`arcticnav.pipeline.run_stack`).

    Localization (particle filter + GPS smoother), then per camera frame the region of interest (ground-mode
    horizon, thesis 3.1) and the dense slope field inside it (3.2) projected to world slope samples
    (eqs 64-73), then the terrain map (chapter 5) from the SLAM landmarks (eq 63; the selection rules are
    ``mapping.landmark_*``) and the gridded slopes (``mapping.slope_grid_*``) with the along-path
    attitude-error model (``mapping.attitude_sigma``, ``attitude_corr_m``). docs/pipeline.md.
    """

    seed: int = Field(0, description="random seed of the particle filter")
    localization: LocalizationConfig = Field(
        LocalizationConfig(), description="the filter; its rated GPS sigma is the traverse's own unless set here"
    )
    pose_source: Literal["smoothed", "live"] = Field(
        "smoothed", description="pose of each frame for the ROI and the slopes: the whole-log smoothed "
        "estimate (every fix informs every pose) or the causal filter's",
    )
    frame_stride: int = Field(1, ge=1, description="run the ROI and the slopes on every k-th camera frame")
    slope_stride_px: int = Field(8, ge=1, description="slope field sampled every this many pixels [px]")
    slope_min_range_m: float = Field(1.5, ge=0, description="slope samples nearer than this are dropped [m]")
    slope_max_range_m: float = Field(
        15.0, gt=0, description="slope samples farther than this are dropped (flat-ground projection error) [m]"
    )
    slope_along_ray_std: float = Field(
        0.1, ge=0, description="prior std of the unobserved slope along the ray (eqs 64-66) [m/m]"
    )
    slope_sigma_floor_deg: float = Field(
        1.0, ge=0, description="lower bound of a slope sample's std, added in quadrature to the model's [deg]"
    )
    slope_knot_spacing_m: float = Field(5.0, gt=0, description="knots of the attitude bias along the path [m]")
    min_landmarks: int = Field(
        3, ge=1, description="fewer selected landmarks: the map's elevations fall back to `elevation_fallback`"
    )
    min_slope_nodes: int = Field(3, ge=1, description="fewer gridded slope nodes: the map uses no slopes")
    elevation_fallback: Literal["path", "skip"] = Field(
        "path", description="with too few landmarks: 'path' anchors the map on the ground under the "
        "estimated path (GPS-fused height, its variance), 'skip' writes no map",
    )
    path_elevation_spacing_m: float = Field(
        5.0, gt=0, description="spacing of the path's ground-height observations (fallback) [m]"
    )
    map_margin_m: float = Field(100.0, ge=0, description="map extent beyond the path's bounding box [m]")
    mapping: MappingConfig = Field(
        MappingConfig(resolution_m=2.0, attitude_sigma=0.0175, attitude_corr_m=20.0, slope_error_correlation=0.5),
        description="the GP map (cell size, kernel, solver, landmark and slope-grid rules, attitude model); "
        "slope_error_correlation: the error share common to a node's samples (one frame's samples overlap in "
        "their texture windows and share its pose)",
    )
    gps_height_correlation_s: float = Field(
        300.0, gt=0, description="time over which the receiver's error stays correlated [s]: the map's datum "
        "(height) and placement std are the fixes' std / sqrt(max(1, duration / this)), added to band 2",
    )
    contact_sheet_frames: int = Field(8, ge=0, description="ROI overlays on the contact sheet (0: none)")
    until_s: float | None = Field(
        None, gt=0, description="use only the log's first this many seconds (frames stamped <= until_s, and "
        "the GPS, odometry and IMU they carry): the map as early in the traverse as this [s]; None: the whole log",
    )
    use_slopes: bool = Field(
        True, description="map from the slope samples too (False: the landmark elevations alone, no attitude model)"
    )
    placement_term: Literal["gradient", "window"] = Field(
        "window", description="band 2's horizontal placement term: 'gradient' sigma_h^2 |grad mean|^2; "
        "'window' the mean's variance under the Gaussian shift itself (no linearisation)",
    )
    landmark_alignment: Literal["mean", "by_time"] = Field(
        "by_time", description="with pose_source 'smoothed', how the landmarks (estimated in the live filter's "
        "frame) move to the smoothed one: 'mean' one horizontal shift; 'by_time' the smoothed - live pose "
        "difference (x, y, z) at each landmark's creation time (from its id: ids are issued in order)",
    )
    placement_sigma: Literal["averaged", "per_fix"] = Field(
        "per_fix", description="sigma_h of the placement term: 'averaged' the fixes' horizontal std / "
        "sqrt(max(1, duration / gps_height_correlation_s)) (as the datum); 'per_fix' the fixes' own",
    )
    attitude_sigma_source: Literal["config", "filter"] = Field(
        "config", description="the attitude model's sigma: 'config' uses mapping.attitude_sigma; 'filter' the "
        "particle cloud's own roll/pitch std (RMS over the frames, floored at mapping.attitude_sigma)",
    )
