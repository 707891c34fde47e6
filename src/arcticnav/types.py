"""Plain data types shared by every layer of arcticnav.

Frames and units follow DESIGN.md: world = local ENU (x east, y north, z up) in metres, anchored at a
:class:`GeodeticOrigin`; body = x forward, y left, z up (REP 103); camera = OpenCV optical frame (x right,
y down, z forward). Quaternions are Hamilton (w, x, y, z). Times are float seconds since the traverse
start.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GeodeticOrigin:
    """Geodetic anchor of a local ENU world frame (WGS84).

    ``alt_m`` is the ellipsoidal altitude of world z = 0, so ``altitude = alt_m + z``.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


#: Default origin: Mendenhall Glacier, Juneau Icefield, Alaska (thesis 2.2.2 / 2.2.4).
MENDENHALL = GeodeticOrigin(lat_deg=58.55, lon_deg=-134.45, alt_m=1100.0)


@dataclass(frozen=True)
class Pose:
    """A rigid pose: position in the parent frame and Hamilton orientation (w, x, y, z)."""

    position_m: FloatArray
    orientation_wxyz: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", np.asarray(self.position_m, dtype=np.float64).reshape(3))
        q = np.asarray(self.orientation_wxyz, dtype=np.float64).reshape(4)
        object.__setattr__(self, "orientation_wxyz", q / np.linalg.norm(q))


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics (pixels) and image size; no distortion (the simulator renders none)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @property
    def matrix(self) -> FloatArray:
        """3x3 intrinsic matrix K."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @classmethod
    def from_fovy(cls, width_px: int, height_px: int, fovy_deg: float) -> CameraModel:
        """Square pixels with the vertical field of view ``fovy_deg`` (MuJoCo's convention)."""
        f = 0.5 * height_px / np.tan(np.radians(fovy_deg) / 2.0)
        return cls(width_px, height_px, f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0)


@dataclass(frozen=True)
class GpsFix:
    """One GNSS fix. ``position_enu_m`` is the fix in the traverse's world frame (NaN when no fix).

    ``covariance_enu_m2`` is diag((sigma_rated*HDOP)^2, (sigma_rated*HDOP)^2, (sigma_rated*VDOP)^2).
    ``status`` follows sensor_msgs/NavSatStatus: -1 no fix, 0 fix.
    """

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    position_enu_m: FloatArray
    covariance_enu_m2: FloatArray
    hdop: float
    vdop: float
    status: int = 0

    @property
    def valid(self) -> bool:
        return self.status >= 0 and bool(np.all(np.isfinite(self.position_enu_m)))


@dataclass(frozen=True)
class Odometry:
    """Wheel odometry: dead-reckoned planar pose in the odom frame and body-frame twist."""

    t_s: float
    position_m: FloatArray  # (3,) odom frame
    orientation_wxyz: FloatArray  # (4,)
    linear_velocity_mps: float  # body x
    angular_velocity_radps: float  # body z


@dataclass(frozen=True)
class ImuSample:
    """Accelerometer specific force in the body frame (gravity included: +9.81 on z when level)."""

    t_s: float
    linear_acceleration_mps2: FloatArray  # (3,)


@dataclass(frozen=True)
class VelocityCommand:
    """Commanded body-frame forward speed and yaw rate."""

    t_s: float
    linear_mps: float
    angular_radps: float


@dataclass(frozen=True)
class Frame:
    """One camera frame with the sensor messages that arrived since the previous frame.

    ``image`` is (H, W, 3) uint8 RGB. The sensor lists are in time order and may be empty.
    """

    index: int
    t_s: float
    image: NDArray[np.uint8]
    camera: CameraModel
    camera_in_base: Pose  # base_link -> camera_optical mounting
    gps: list[GpsFix] = field(default_factory=list)
    odometry: list[Odometry] = field(default_factory=list)
    imu: list[ImuSample] = field(default_factory=list)
    commands: list[VelocityCommand] = field(default_factory=list)


@dataclass(frozen=True)
class FrameTruth:
    """Simulator ground truth for one camera frame (evaluation code only).

    Masks are (H, W) bool; ``slope_deg`` and ``depth_m`` are (H, W) float32, NaN where undefined.
    ``depth_m`` is z-depth along the optical axis. ``horizon_rows`` is (W,) float: for each column the
    index of the first ground row from the top (the ground boundary lies half a pixel above it), NaN
    where the column has no ground.
    """

    t_s: float
    base_pose: Pose  # base_link in world ENU
    ground_mask: NDArray[np.bool_]
    sky_mask: NDArray[np.bool_]
    depth_m: NDArray[np.float32]
    slope_deg: NDArray[np.float32]

    @property
    def horizon_rows(self) -> FloatArray:
        return horizon_rows_from_mask(self.ground_mask)


def horizon_rows_from_mask(mask: NDArray[np.bool_]) -> FloatArray:
    """First True row per column of a (H, W) mask; NaN for columns without any."""
    if mask.ndim != 2 or mask.dtype != np.bool_:
        raise ValueError(f"expected a (H, W) bool mask, got {mask.shape} {mask.dtype}")
    first = np.argmax(mask, axis=0).astype(np.float64)
    first[~mask.any(axis=0)] = np.nan
    return first


@dataclass(frozen=True)
class Trajectory:
    """An estimated (or true) body trajectory in world ENU, one row per time.

    ``position_cov_m2`` is (N, 3, 3) position covariance and ``attitude_cov_rad2`` (N, 3, 3) covariance of
    the small rotation (roll, pitch, yaw about the world axes); either is None when the estimator has none.
    """

    t_s: FloatArray  # (N,)
    position_m: FloatArray  # (N, 3)
    orientation_wxyz: FloatArray  # (N, 4)
    position_cov_m2: FloatArray | None = None
    attitude_cov_rad2: FloatArray | None = None

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if self.position_m.shape != (n, 3) or self.orientation_wxyz.shape != (n, 4):
            raise ValueError(
                f"trajectory shapes disagree: t {self.t_s.shape}, position {self.position_m.shape}, "
                f"orientation {self.orientation_wxyz.shape}"
            )
        for name in ("position_cov_m2", "attitude_cov_rad2"):
            cov = getattr(self, name)
            if cov is not None and cov.shape != (n, 3, 3):
                raise ValueError(f"{name} must be ({n}, 3, 3), got {cov.shape}")

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass(frozen=True)
class LandmarkMap:
    """Landmark estimates exported by SLAM for the terrain map: world ENU positions and covariances."""

    ids: NDArray[np.int64]  # (M,)
    position_m: FloatArray  # (M, 3)
    covariance_m2: FloatArray  # (M, 3, 3)
    initial_range_m: FloatArray  # (M,) range from the camera when the landmark was created

    def __post_init__(self) -> None:
        m = len(self.ids)
        if self.position_m.shape != (m, 3) or self.covariance_m2.shape != (m, 3, 3) or self.initial_range_m.shape != (m,):
            raise ValueError("landmark map arrays disagree in length or shape")

    def __len__(self) -> int:
        return len(self.ids)
