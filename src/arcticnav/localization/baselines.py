"""Localization baselines the SLAM filter is compared with (issue 5 item 3, thesis 4.4).

Three estimators with the calling convention of the SLAM filter (``localize``): an iterable of
:class:`~arcticnav.types.Frame` in, a :class:`~arcticnav.types.Trajectory` out, one row per camera frame
(``t`` = frame time), ``base_link`` in the world ENU frame of the traverse. None uses ground truth.

- :func:`gps_only`: the latest valid GPS fix (zero-order hold), its covariance; level attitude and the
  GPS course over ground as yaw.
- :func:`dead_reckoning`: wheel-odometry twist integrated from the initial pose.
- :func:`ekf`: an extended Kalman filter the way ROS ``robot_localization`` users set one up
  (``ekf_node`` + ``navsat_transform``): 12-state 3D omnidirectional constant-velocity model
  (x, y, z, roll, pitch, yaw in world ENU; vx, vy, vz, wx, wy, wz in the body frame), odometry twist
  (vx, vy = 0, vz = 0, wz), GPS position (the fix, already in ENU here), accelerometer specific force for
  roll and pitch, Mahalanobis gating of every measurement.

Initial pose (shared by all three, :func:`initial_pose`): position from the first valid GPS fix,
roll and pitch from the mean accelerometer reading of the first frames, yaw from the first metres of
travel: the 2D rotation that best maps the odometry track onto the GPS fixes (a Procrustes fit over
the fixes taken while odometry has covered ``init_distance_m``). A yaw needs motion, so this
initialisation looks ahead by ``init_distance_m`` of travel before the estimate starts at the first
frame (a rover running online would hold its output that long); the EKF starts with that yaw and the
variance of the fit. Without a compass nothing better is available: a large initial yaw variance alone
makes the EKF's linearisation diverge on GPS errors of 10 m.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import path_distance, quat_from_euler, quat_to_euler, wrap_angle
from arcticnav.localization.motion import attitude_from_gravity
from arcticnav.types import Frame, GpsFix, ImuSample, Odometry, Trajectory

FloatArray = NDArray[np.float64]

GRAVITY_MPS2 = 9.80665
DEFAULT_GPS_SIGMA_M = 10.0  # rated 1-sigma per horizontal axis at HDOP 1 [m]
CHI2_3DOF_999 = 16.266  # 99.9 % quantile of chi-square with 3 degrees of freedom
CHI2_2DOF_999 = 13.816
CHI2_4DOF_999 = 18.467

# EKF state indices
_P = slice(0, 3)  # position, world ENU [m]
_A = slice(3, 6)  # roll, pitch, yaw [rad] (ROS RPY: world = Rz(yaw) Ry(pitch) Rx(roll) body)
_V = slice(6, 9)  # body linear velocity [m/s]
_W = slice(9, 12)  # body angular velocity [rad/s]
_N = 12


# --------------------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class EkfOptions:
    """Noise settings of :func:`ekf` (robot_localization-like defaults, tuned for a 1 m/s rover).

    Process noise densities are per second (multiplied by the prediction interval), as
    robot_localization's ``process_noise_covariance``.
    """

    gps_sigma_m: float | None = None  # None: the fix's own covariance, else (sigma * DOP)^2
    position_noise_m2ps: float = 1e-4  # tuned on the 540 m white-GPS traverse (APE and RPE both lowest)
    attitude_noise_rad2ps: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    velocity_noise_m2ps3: tuple[float, float, float] = (0.25, 0.05, 0.05)
    angular_noise_rad2ps3: tuple[float, float, float] = (0.05, 0.05, 0.1)
    odom_speed_sigma_frac: float = 0.05  # encoder noise + scale error, fraction of speed
    odom_speed_sigma_mps: float = 0.02
    odom_lateral_sigma_mps: float = 0.05  # skid-steer side slip (vy = vz = 0 "measured")
    odom_yaw_rate_sigma_radps: float = 0.05
    accel_sigma_mps2: float = 0.3  # per-frame mean specific force: noise + vibration + unmodelled motion
    gate_gps: float = CHI2_3DOF_999
    gate_odom: float = CHI2_4DOF_999
    gate_accel: float = CHI2_3DOF_999
    init_distance_m: float = 50.0
    init_yaw_sigma_rad: float | None = None  # None: from the Procrustes fit


def _config_gps_sigma(config: object | None, default: float | None) -> float | None:
    """Rated GPS sigma [m] from a LocalizationConfig-like object (several field spellings), else default."""
    if config is None:
        return default
    for name in ("gps_sigma_m", "gps_sigma_rated_m", "gps_rated_sigma_m", "sigma_gps_m"):
        value = getattr(config, name, None)
        if value is not None:
            return float(value)
    gps = getattr(config, "gps", None)
    value = getattr(gps, "sigma_m", None) if gps is not None else None
    return float(value) if value is not None else default


# --------------------------------------------------------------------------------------- helpers


def _materialize(frames: Iterable[Frame]) -> list[Frame]:
    out = list(frames)
    if not out:
        raise ValueError("expected at least one camera frame, got an empty frame stream")
    return out


def gps_covariance(fix: GpsFix, sigma_m: float | None = None) -> FloatArray:
    """(3, 3) ENU covariance [m^2] of a fix: the fix's own, or diag((sigma*HDOP)^2, ., (sigma*VDOP)^2).

    Falls back to ``DEFAULT_GPS_SIGMA_M`` with HDOP 1 and VDOP 1.6 where the fix reports nothing usable.
    """
    if sigma_m is None:
        cov = np.asarray(fix.covariance_enu_m2, dtype=np.float64)
        if cov.shape == (3, 3) and np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0):
            return cov
        sigma_m = DEFAULT_GPS_SIGMA_M
    hdop = fix.hdop if np.isfinite(fix.hdop) and fix.hdop > 0 else 1.0
    vdop = fix.vdop if np.isfinite(fix.vdop) and fix.vdop > 0 else 1.6 * hdop
    return np.diag([(sigma_m * hdop) ** 2, (sigma_m * hdop) ** 2, (sigma_m * vdop) ** 2])


def _odometry_yaw(odom: Odometry) -> float:
    return float(quat_to_euler(odom.orientation_wxyz)[2])


@dataclass(frozen=True)
class InitialPose:
    """Initial state of the baselines: world ENU position, roll/pitch/yaw and their uncertainty."""

    position_m: FloatArray  # (3,)
    position_cov_m2: FloatArray  # (3, 3)
    rpy_rad: FloatArray  # (3,)
    yaw_sigma_rad: float
    yaw_offset_rad: float  # world yaw = odometry-frame yaw + offset


def procrustes_yaw(odom_xy_m: FloatArray, gps_xy_m: FloatArray) -> tuple[float, float]:
    """Rotation angle [rad] that best maps odometry positions onto GPS positions, and its 1-sigma [rad].

    Least-squares 2D rigid fit (rotation + translation) of paired (N, 2) point sets. The sigma is the
    angular spread of the residuals relative to the lever arm: ``sigma_r / sqrt(sum |odom - mean|^2)``;
    infinite when the odometry points do not spread (the rover has not moved).
    """
    a = np.asarray(odom_xy_m, dtype=np.float64)
    b = np.asarray(gps_xy_m, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"expected two (N, 2) point sets of equal shape, got {a.shape} and {b.shape}")
    if len(a) < 2:
        return 0.0, np.inf
    a0 = a - a.mean(axis=0)
    b0 = b - b.mean(axis=0)
    s = float(np.sum(a0[:, 0] * b0[:, 1] - a0[:, 1] * b0[:, 0]))
    c = float(np.sum(a0[:, 0] * b0[:, 0] + a0[:, 1] * b0[:, 1]))
    theta = float(np.arctan2(s, c))
    spread = float(np.sum(a0**2))
    if spread < 1e-6:
        return theta, np.inf
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    resid = b0 - a0 @ rot.T
    dof = max(2 * len(a) - 3, 1)
    sigma_r = float(np.sqrt(np.sum(resid**2) / dof))
    return theta, sigma_r / np.sqrt(spread)


def initial_pose(
    frames: Sequence[Frame],
    *,
    gps_sigma_m: float | None = None,
    init_distance_m: float = 50.0,
    init_tilt_s: float = 3.0,
) -> InitialPose:
    """Initial pose from the first metres of data (see the module docstring); no ground truth.

    Raises
    ------
    ValueError
        When the stream holds no valid GPS fix.
    """
    fixes = [fix for frame in frames for fix in frame.gps if fix.valid]
    if not fixes:
        raise ValueError("no valid GPS fix in the traverse: the baselines need one to place the rover")
    first = fixes[0]
    # roll, pitch: the median over the first frames of their mean accelerometer reading, less the
    # centripetal v*w the odometry reports, leaving gravity; the median skips the start-up transient
    # (the tracks reach speed at once, the body a moment later: odometry does not see that acceleration)
    t_start = frames[0].t_s
    early = [frame for frame in frames if frame.t_s <= t_start + init_tilt_s and frame.imu]
    roll, pitch = 0.0, 0.0
    if early:
        f_frames = np.array([np.mean([s.linear_acceleration_mps2 for s in fr.imu], axis=0) for fr in early])
        f_mean = np.median(f_frames, axis=0)
        odo = [o for fr in early for o in fr.odometry]
        if odo:
            centripetal = np.mean([o.linear_velocity_mps * o.angular_velocity_radps for o in odo])
            f_mean = f_mean - np.array([0.0, centripetal, 0.0])
        roll, pitch = attitude_from_gravity(f_mean)
    # yaw: odometry track vs GPS fixes over the first init_distance_m of travel
    odoms = [o for frame in frames for o in frame.odometry]
    yaw_offset, yaw_sigma = 0.0, np.inf
    if odoms:
        t_odom = np.array([o.t_s for o in odoms])
        xy_odom = np.array([o.position_m[:2] for o in odoms])
        travelled = path_distance(xy_odom)
        reach = min(init_distance_m, travelled[-1])
        t_end = float(t_odom[np.searchsorted(travelled, reach)])
        window = [f for f in fixes if t_odom[0] <= f.t_s <= t_end]
        if len(window) >= 3:
            t_fix = np.array([f.t_s for f in window])
            odom_at = np.stack([np.interp(t_fix, t_odom, xy_odom[:, i]) for i in (0, 1)], axis=-1)
            gps_at = np.array([f.position_enu_m[:2] for f in window])
            yaw_offset, yaw_sigma = procrustes_yaw(odom_at, gps_at)
        yaw0 = float(wrap_angle(_odometry_yaw(odoms[0]) + yaw_offset))
    else:
        yaw0 = 0.0
    if not np.isfinite(yaw_sigma):
        yaw_sigma = np.pi
    return InitialPose(
        position_m=np.asarray(first.position_enu_m, dtype=np.float64).copy(),
        position_cov_m2=gps_covariance(first, gps_sigma_m),
        rpy_rad=np.array([roll, pitch, yaw0]),
        yaw_sigma_rad=float(min(yaw_sigma, np.pi)),
        yaw_offset_rad=float(yaw_offset),
    )


# --------------------------------------------------------------------------------------- GPS only


def gps_only(
    frames: Iterable[Frame],
    config: object | None = None,
    *,
    gps_sigma_m: float | None = None,
    course_window_s: float = 20.0,
) -> Trajectory:
    """GPS alone: at each frame the latest valid fix (held through outages) and its covariance.

    Frames before the first valid fix get that first fix. Attitude: level (roll = pitch = 0) and the
    course over ground as yaw, from the displacement between the means of the fixes in the last
    ``course_window_s`` and in the window before it (0 until there are two windows); its attitude
    covariance is left out (None) since GPS observes no attitude.

    Parameters
    ----------
    frames : iterable of Frame
    config : LocalizationConfig or None
        Supplies the rated GPS sigma when given (else ``gps_sigma_m``, else the fix covariance).
    """
    frames = _materialize(frames)
    sigma = _config_gps_sigma(config, gps_sigma_m)
    n = len(frames)
    t = np.array([f.t_s for f in frames], dtype=np.float64)
    pos = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    yaw = np.zeros(n)
    history: list[GpsFix] = []
    last: GpsFix | None = None
    for i, frame in enumerate(frames):
        for fix in frame.gps:
            if fix.valid:
                last = fix
                history.append(fix)
        if last is None:
            continue
        pos[i] = last.position_enu_m
        cov[i] = gps_covariance(last, sigma)
        recent = [f.position_enu_m[:2] for f in history if f.t_s > frame.t_s - course_window_s]
        before = [
            f.position_enu_m[:2]
            for f in history
            if frame.t_s - 2 * course_window_s < f.t_s <= frame.t_s - course_window_s
        ]
        if recent and before:
            d = np.mean(recent, axis=0) - np.mean(before, axis=0)
            yaw[i] = np.arctan2(d[1], d[0])
        elif i > 0:
            yaw[i] = yaw[i - 1]
    valid = np.flatnonzero(np.isfinite(pos[:, 0]))
    if valid.size == 0:
        raise ValueError("no valid GPS fix in the traverse: gps_only has nothing to report")
    pos[: valid[0]] = pos[valid[0]]
    cov[: valid[0]] = cov[valid[0]]
    quats = np.stack([quat_from_euler(0.0, 0.0, y) for y in yaw])
    return Trajectory(t_s=t, position_m=pos, orientation_wxyz=quats, position_cov_m2=cov)


# --------------------------------------------------------------------------------------- dead reckoning


def dead_reckoning(
    frames: Iterable[Frame],
    config: object | None = None,
    *,
    gps_sigma_m: float | None = None,
    init_distance_m: float = 50.0,
    speed_sigma_frac: float = 0.05,
    yaw_rate_sigma_radps: float = 0.05,
) -> Trajectory:
    """Wheel odometry integrated from the initial pose (:func:`initial_pose`), planar (z held).

    The odometry's body twist (v, w) is integrated on exact arcs between its messages; at a frame the
    pose is extrapolated from the latest message. Roll and pitch stay at their initial values.
    The covariance grows from the initial one with the twist noise (first-order propagation of
    ``speed_sigma_frac * |v|`` and ``yaw_rate_sigma_radps``), so the 95 % region of dead reckoning is
    reported too.
    """
    frames = _materialize(frames)
    sigma = _config_gps_sigma(config, gps_sigma_m)
    init = initial_pose(frames, gps_sigma_m=sigma, init_distance_m=init_distance_m)
    x, y, z = (float(c) for c in init.position_m)
    roll, pitch, yaw = (float(a) for a in init.rpy_rad)
    # planar covariance of (x, y, yaw)
    p = np.zeros((3, 3))
    p[:2, :2] = init.position_cov_m2[:2, :2]
    p[2, 2] = init.yaw_sigma_rad**2
    var_z = float(init.position_cov_m2[2, 2])
    t_prev: float | None = None
    v, w = 0.0, 0.0
    n = len(frames)
    pos = np.zeros((n, 3))
    quats = np.zeros((n, 4))
    cov = np.zeros((n, 3, 3))
    att = np.zeros((n, 3, 3))

    def advance(dt: float) -> None:
        nonlocal x, y, yaw, p
        if dt <= 0:
            return
        half = 0.5 * w * dt
        chord = v * dt * np.sinc(half / np.pi)
        heading = yaw + half
        jac = np.array([[1.0, 0.0, -chord * np.sin(heading)], [0.0, 1.0, chord * np.cos(heading)], [0, 0, 1.0]])
        g = np.array([[dt * np.cos(heading), 0.0], [dt * np.sin(heading), 0.0], [0.0, dt]])
        q = np.diag([(speed_sigma_frac * abs(v) + 1e-3) ** 2 / dt, yaw_rate_sigma_radps**2 / dt])
        p = jac @ p @ jac.T + g @ q @ g.T
        x += chord * np.cos(heading)
        y += chord * np.sin(heading)
        yaw = float(wrap_angle(yaw + 2.0 * half))

    for i, frame in enumerate(frames):
        for odom in frame.odometry:
            if t_prev is not None:
                v, w = odom.linear_velocity_mps, odom.angular_velocity_radps  # mean over the interval
                advance(odom.t_s - t_prev)
            t_prev = odom.t_s
        # extrapolate to the frame time with the latest twist, without committing it
        sx, sy, syaw, sp = x, y, yaw, p
        if t_prev is not None:
            advance(frame.t_s - t_prev)
        pos[i] = (x, y, z)
        quats[i] = quat_from_euler(roll, pitch, yaw)
        cov[i, :2, :2] = p[:2, :2]
        cov[i, 2, 2] = var_z
        att[i] = np.diag([1e-4, 1e-4, p[2, 2]])
        x, y, yaw, p = sx, sy, syaw, sp
    t = np.array([f.t_s for f in frames], dtype=np.float64)
    return Trajectory(t_s=t, position_m=pos, orientation_wxyz=quats, position_cov_m2=cov, attitude_cov_rad2=att)


# --------------------------------------------------------------------------------------- EKF


def _rot(rpy: FloatArray) -> FloatArray:
    """World-from-body rotation of ROS RPY angles: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = np.cos(rpy[0]), np.sin(rpy[0])
    cp, sp = np.cos(rpy[1]), np.sin(rpy[1])
    cy, sy = np.cos(rpy[2]), np.sin(rpy[2])
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _euler_rates(rpy: FloatArray) -> FloatArray:
    """Matrix E with d(rpy)/dt = E @ body angular velocity (singular at pitch = +-90 deg)."""
    cr, sr = np.cos(rpy[0]), np.sin(rpy[0])
    cp = max(np.cos(rpy[1]), 1e-6)
    tp = np.tan(rpy[1])
    return np.array([[1.0, sr * tp, cr * tp], [0.0, cr, -sr], [0.0, sr / cp, cr / cp]])


def ekf_motion(state: FloatArray, dt_s: float) -> FloatArray:
    """3D omnidirectional constant-twist motion model (robot_localization's, without accelerations).

    ``p += R(rpy) v dt``, ``rpy += E(rpy) w dt``; body twist unchanged. (12,) state in, (12,) out.
    """
    x = np.array(state, dtype=np.float64)
    x[_P] = x[_P] + _rot(x[_A]) @ x[_V] * dt_s
    x[_A] = x[_A] + _euler_rates(x[_A]) @ x[_W] * dt_s
    x[_A] = wrap_angle(x[_A])
    return x


def _numeric_jacobian(fun, x: FloatArray, eps: float = 1e-6) -> FloatArray:
    f0 = fun(x)
    jac = np.zeros((len(f0), len(x)))
    for k in range(len(x)):
        dx = np.zeros_like(x)
        dx[k] = eps
        jac[:, k] = (fun(x + dx) - f0) / eps
    return jac


def accel_model(state: FloatArray, forward_accel_mps2: float = 0.0) -> FloatArray:
    """Expected mean specific force in the body frame [m/s^2].

    Gravity ``R^T (0, 0, g)`` plus the centripetal ``w x v`` plus the forward acceleration (an input:
    the rate of change of the odometry speed over the same interval).
    """
    g_body = _rot(state[_A]).T @ np.array([0.0, 0.0, GRAVITY_MPS2])
    return g_body + np.cross(state[_W], state[_V]) + np.array([forward_accel_mps2, 0.0, 0.0])


def _forward_accel(odometry: Sequence[Odometry], previous: Odometry | None) -> float:
    """Mean forward acceleration [m/s^2] over a frame from its odometry speeds (and the previous one)."""
    msgs = ([previous] if previous is not None else []) + list(odometry)
    if len(msgs) < 2 or msgs[-1].t_s <= msgs[0].t_s:
        return 0.0
    return (msgs[-1].linear_velocity_mps - msgs[0].linear_velocity_mps) / (msgs[-1].t_s - msgs[0].t_s)


class _Ekf:
    """The filter state and its predict/update steps (internal to :func:`ekf`)."""

    def __init__(self, x0: FloatArray, p0: FloatArray, t0: float, options: EkfOptions) -> None:
        self.x = x0.astype(np.float64)
        self.p = p0.astype(np.float64)
        self.t = float(t0)
        self.o = options
        self.rejected = {"gps": 0, "odom": 0, "accel": 0}
        self.q_density = np.diag(
            [options.position_noise_m2ps] * 3
            + list(options.attitude_noise_rad2ps)
            + list(options.velocity_noise_m2ps3)
            + list(options.angular_noise_rad2ps3)
        )

    def predict(self, t_s: float) -> None:
        dt = t_s - self.t
        if dt <= 0:
            return
        jac = _numeric_jacobian(lambda s: ekf_motion(s, dt), self.x)
        self.x = ekf_motion(self.x, dt)
        self.p = jac @ self.p @ jac.T + self.q_density * dt
        self.p = 0.5 * (self.p + self.p.T)
        self.t = t_s

    def update(self, z: FloatArray, h: FloatArray, hx: FloatArray, r: FloatArray, gate: float, kind: str,
               angle_rows: Sequence[int] = ()) -> bool:
        """Kalman update with innovation ``z - hx``, Jacobian ``h``; rejected when Mahalanobis^2 > gate."""
        innov = np.asarray(z, dtype=np.float64) - hx
        for k in angle_rows:
            innov[k] = wrap_angle(innov[k])
        s = h @ self.p @ h.T + r
        try:
            s_inv = np.linalg.inv(s)
        except np.linalg.LinAlgError:
            self.rejected[kind] += 1
            return False
        if float(innov @ s_inv @ innov) > gate:
            self.rejected[kind] += 1
            return False
        k_gain = self.p @ h.T @ s_inv
        self.x = self.x + k_gain @ innov
        self.x[_A] = wrap_angle(self.x[_A])
        i_kh = np.eye(_N) - k_gain @ h
        self.p = i_kh @ self.p @ i_kh.T + k_gain @ r @ k_gain.T  # Joseph form
        return True


def ekf(
    frames: Iterable[Frame],
    config: object | None = None,
    *,
    options: EkfOptions | None = None,
    gps_sigma_m: float | None = None,
) -> Trajectory:
    """robot_localization-like EKF over odometry twist, GPS position and accelerometer (module docstring).

    Messages are processed in time order within each frame (odometry at 20 Hz, GPS at 1 Hz); the
    accelerometer samples of a frame are averaged into one specific-force measurement at their mean
    time. Each frame's row is the state predicted to the frame time. ``attitude_cov_rad2`` is the
    covariance of (roll, pitch, yaw), which for small angles is that of the small rotation.

    Parameters
    ----------
    frames : iterable of Frame
    config : LocalizationConfig or None
        Supplies the rated GPS sigma when given.
    options : EkfOptions, optional
        Noise settings; ``gps_sigma_m`` (keyword) overrides ``options.gps_sigma_m``.
    """
    frames = _materialize(frames)
    o = options or EkfOptions()
    sigma = _config_gps_sigma(config, gps_sigma_m if gps_sigma_m is not None else o.gps_sigma_m)
    init = initial_pose(frames, gps_sigma_m=sigma, init_distance_m=o.init_distance_m)
    yaw_sigma = o.init_yaw_sigma_rad if o.init_yaw_sigma_rad is not None else init.yaw_sigma_rad
    x0 = np.zeros(_N)
    x0[_P] = init.position_m
    x0[_A] = init.rpy_rad
    p0 = np.zeros((_N, _N))
    p0[_P, _P] = init.position_cov_m2
    p0[3, 3] = p0[4, 4] = np.radians(3.0) ** 2
    p0[5, 5] = max(yaw_sigma, np.radians(1.0)) ** 2
    p0[6:9, 6:9] = np.diag([0.5, 0.1, 0.1]) ** 2
    p0[9:12, 9:12] = np.diag([0.1, 0.1, 0.3]) ** 2
    filt = _Ekf(x0, p0, frames[0].t_s, o)
    first_fix_used = False
    last_odom: Odometry | None = None

    h_odom = np.zeros((4, _N))
    h_odom[0, 6] = h_odom[1, 7] = h_odom[2, 8] = h_odom[3, 11] = 1.0
    h_gps = np.zeros((3, _N))
    h_gps[:, _P] = np.eye(3)

    n = len(frames)
    pos = np.zeros((n, 3))
    quats = np.zeros((n, 4))
    cov = np.zeros((n, 3, 3))
    att = np.zeros((n, 3, 3))
    for i, frame in enumerate(frames):
        events: list[tuple[float, int, object]] = [(m.t_s, 0, m) for m in frame.odometry]
        events += [(m.t_s, 1, m) for m in frame.gps if m.valid]
        if frame.imu:
            events.append((float(np.mean([s.t_s for s in frame.imu])), 2, list(frame.imu)))
        for t_ev, kind, msg in sorted(events, key=lambda e: (e[0], e[1])):
            filt.predict(max(t_ev, filt.t))
            if kind == 0:
                odom: Odometry = msg  # type: ignore[assignment]
                v = odom.linear_velocity_mps
                r = np.diag(
                    [
                        (o.odom_speed_sigma_frac * abs(v) + o.odom_speed_sigma_mps) ** 2,
                        o.odom_lateral_sigma_mps**2,
                        o.odom_lateral_sigma_mps**2,
                        o.odom_yaw_rate_sigma_radps**2,
                    ]
                )
                z = np.array([v, 0.0, 0.0, odom.angular_velocity_radps])
                filt.update(z, h_odom, h_odom @ filt.x, r, o.gate_odom, "odom")
            elif kind == 1:
                fix: GpsFix = msg  # type: ignore[assignment]
                if not first_fix_used and np.allclose(fix.position_enu_m, init.position_m):
                    first_fix_used = True  # the initial position already is this fix
                    continue
                r = gps_covariance(fix, sigma)
                filt.update(fix.position_enu_m, h_gps, filt.x[_P], r, o.gate_gps, "gps")
            else:
                samples: list[ImuSample] = msg  # type: ignore[assignment]
                f_mean = np.mean([s.linear_acceleration_mps2 for s in samples], axis=0)
                a_fwd = _forward_accel(frame.odometry, last_odom)
                h = _numeric_jacobian(lambda st, a=a_fwd: accel_model(st, a), filt.x)
                r = np.eye(3) * o.accel_sigma_mps2**2
                filt.update(f_mean, h, accel_model(filt.x, a_fwd), r, o.gate_accel, "accel")
        filt.predict(max(frame.t_s, filt.t))
        if frame.odometry:
            last_odom = frame.odometry[-1]
        pos[i] = filt.x[_P]
        quats[i] = quat_from_euler(*filt.x[_A])
        cov[i] = filt.p[_P, _P]
        att[i] = filt.p[_A, _A]
    t = np.array([f.t_s for f in frames], dtype=np.float64)
    return Trajectory(t_s=t, position_m=pos, orientation_wxyz=quats, position_cov_m2=cov, attitude_cov_rad2=att)


#: The baselines by name, as the evaluation runs them.
BASELINES = {"gps_only": gps_only, "dead_reckoning": dead_reckoning, "ekf": ekf}
