"""Particle motion model (thesis 4.3.2, eqs 35-38).

A particle's state is a world-ENU position of ``base_link`` and its Hamilton orientation (w, x, y, z).
Each step moves the particle along its own body x axis by the measured distance and turns it about its
body z axis by the measured yaw change (eq 36), with noise on the control (sigma_v, sigma_w: the
``J_u diag(sigma_v^2, sigma_w^2) J_u^T`` term of eq 37) and a small diffusion of position and roll/pitch
(the thesis's Lambda). Sampling the controls and pushing them through eq 36 draws exactly from the
linearised Gaussian of eqs 35-38 to first order, without forming the Jacobian. Orientation noise is
applied as a small rotation about the body x and y axes rather than on the four quaternion components,
which keeps it a rotation; the quaternion is normalised after every update (4.3.2).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import quat_multiply, quat_to_euler, wrap_angle
from arcticnav.types import Odometry, VelocityCommand

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MotionIncrement:
    """A planar body-frame motion over ``dt_s``: forward distance [m] and yaw change [rad]."""

    distance_m: float
    yaw_change_rad: float
    dt_s: float


@dataclass(frozen=True)
class MotionNoise:
    """1-sigma noise of the motion model (eq 37); see ``LocalizationConfig`` for the meaning."""

    sigma_v_mps: float = 0.03
    sigma_v_frac: float = 0.03
    sigma_w_radps: float = 0.02
    sigma_position_m: float = 0.003
    sigma_attitude_rad: float = 0.003
    scale_walk_frac: float = 0.0
    sigma_w_frac: float = 0.0


def odometry_increment(previous: Odometry | None, odometry: Sequence[Odometry]) -> MotionIncrement | None:
    """Motion since ``previous`` from a time-ordered list of odometry messages.

    The odometry frame is planar; each consecutive pair contributes the displacement along the pair's
    mid heading (exact for constant-curvature arcs) and the wrapped yaw difference. Messages with
    non-finite values are skipped. Returns None when fewer than two usable messages (counting
    ``previous``) are available.
    """
    chain = ([previous] if previous is not None else []) + list(odometry)
    if len(chain) < 2:
        return None
    t = np.array([o.t_s for o in chain], dtype=np.float64)
    xy = np.array([o.position_m[:2] for o in chain], dtype=np.float64)
    quats = np.array([o.orientation_wxyz for o in chain], dtype=np.float64)
    good = np.isfinite(t) & np.all(np.isfinite(xy), axis=1) & np.all(np.isfinite(quats), axis=1)
    if good.sum() < 2:
        return None
    t, xy, quats = t[good], xy[good], quats[good]
    w, x, y, z = quats.T
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    dyaw = wrap_angle(np.diff(yaw))
    mid = yaw[:-1] + 0.5 * dyaw
    d = np.diff(xy, axis=0)
    distance = float(np.sum(d[:, 0] * np.cos(mid) + d[:, 1] * np.sin(mid)))
    return MotionIncrement(distance, float(np.sum(dyaw)), float(t[-1] - t[0]))


def command_increment(
    previous: VelocityCommand | None, commands: Sequence[VelocityCommand], t_end_s: float
) -> MotionIncrement | None:
    """Motion from commanded (v, w) held piecewise constant until ``t_end_s`` [s].

    ``previous`` is the last command before this interval (it holds from its own stamp). Returns None
    when no command is known.
    """
    chain = ([previous] if previous is not None else []) + [
        c for c in commands if np.isfinite(c.linear_mps) and np.isfinite(c.angular_radps)
    ]
    if not chain:
        return None
    t0 = chain[0].t_s if previous is None else previous.t_s
    stamps = [max(c.t_s, t0) for c in chain] + [t_end_s]
    distance = sum(c.linear_mps * max(t1 - t0_, 0.0) for c, t0_, t1 in zip(chain, stamps[:-1], stamps[1:]))
    dyaw = sum(c.angular_radps * max(t1 - t0_, 0.0) for c, t0_, t1 in zip(chain, stamps[:-1], stamps[1:]))
    return MotionIncrement(float(distance), float(dyaw), float(max(t_end_s - stamps[0], 0.0)))


def _axis_angle_quat(axis: int, angle_rad: FloatArray) -> FloatArray:
    """(N, 4) quaternions of rotations by ``angle_rad`` (N,) about the body axis ``axis`` (0, 1, 2)."""
    q = np.zeros((len(angle_rad), 4))
    q[:, 0] = np.cos(0.5 * angle_rad)
    q[:, 1 + axis] = np.sin(0.5 * angle_rad)
    return q


def sample_motion(
    positions_m: FloatArray,
    orientations_wxyz: FloatArray,
    increment: MotionIncrement,
    noise: MotionNoise,
    rng: np.random.Generator,
    *,
    odometry_scale: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Draw new particle poses from the proposal distribution (eqs 35-38).

    Parameters
    ----------
    positions_m : (N, 3) float64
        ``base_link`` positions in world ENU [m].
    orientations_wxyz : (N, 4) float64
        Hamilton orientations (body -> world).
    increment : MotionIncrement
        Measured (odometry) or commanded motion over ``dt_s``.
    noise : MotionNoise
        Control noise (per second) and per-step diffusion.
    rng : numpy.random.Generator
    odometry_scale : (N,) float64, optional
        Per-particle factor applied to the measured distance (1 = trust the odometry).

    Returns
    -------
    positions_m, orientations_wxyz : new (N, 3) and (N, 4) arrays (inputs are not modified).
    """
    p = np.asarray(positions_m, dtype=np.float64)
    q = np.asarray(orientations_wxyz, dtype=np.float64)
    n = p.shape[0]
    if p.shape != (n, 3) or q.shape != (n, 4):
        raise ValueError(f"expected (N, 3) positions and (N, 4) quaternions, got {p.shape} and {q.shape}")
    if not (np.isfinite(increment.distance_m) and np.isfinite(increment.yaw_change_rad)):
        raise ValueError(f"motion increment must be finite, got {increment}")
    dt = max(float(increment.dt_s), 0.0)
    scale = np.ones(n) if odometry_scale is None else np.asarray(odometry_scale, dtype=np.float64)
    sigma_d = np.hypot(noise.sigma_v_mps * dt, noise.sigma_v_frac * abs(increment.distance_m))
    sigma_yaw = np.hypot(noise.sigma_w_radps * dt, noise.sigma_w_frac * abs(increment.yaw_change_rad))
    distance = scale * increment.distance_m + sigma_d * rng.standard_normal(n)
    dyaw = increment.yaw_change_rad + sigma_yaw * rng.standard_normal(n)
    # eq 36: half the turn before the translation, half after (midpoint heading), then Lambda
    q_half = quat_multiply(q, _axis_angle_quat(2, 0.5 * dyaw))
    w, x, y, z = q_half.T
    forward = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=-1)
    p_new = p + distance[:, None] * forward + noise.sigma_position_m * rng.standard_normal((n, 3))
    q_new = quat_multiply(q_half, _axis_angle_quat(2, 0.5 * dyaw))
    if noise.sigma_attitude_rad > 0:
        q_new = quat_multiply(q_new, _axis_angle_quat(0, noise.sigma_attitude_rad * rng.standard_normal(n)))
        q_new = quat_multiply(q_new, _axis_angle_quat(1, noise.sigma_attitude_rad * rng.standard_normal(n)))
    q_new /= np.linalg.norm(q_new, axis=1, keepdims=True)
    return p_new, q_new


def gravity_log_likelihood(
    orientations_wxyz: FloatArray, specific_force_body_mps2: FloatArray, *, sigma_mps2: float,
    dof: float | None = 4.0,
) -> FloatArray:
    """Log-likelihood (N,) of an accelerometer reading given each particle's attitude (beyond the thesis).

    The accelerometer measures the specific force, ``+g`` along world up expressed in the body frame when
    the rover is not accelerating. Each particle predicts ``R^T (0, 0, |f|)``; the residual to the
    measured (3,) ``specific_force_body_mps2`` is scored as isotropic Gaussian with ``sigma_mps2``. Yaw
    does not enter (gravity carries no heading).
    """
    q = np.asarray(orientations_wxyz, dtype=np.float64)
    f = np.asarray(specific_force_body_mps2, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(f)):
        raise ValueError("specific force must be finite")
    w, x, y, z = q.T
    up_in_body = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)
    residual = f[None, :] - np.linalg.norm(f) * up_in_body
    r2 = np.sum(residual**2, axis=1) / sigma_mps2**2
    if dof is None:
        return -0.5 * r2
    return -0.5 * (dof + 3.0) * np.log1p(r2 / dof)


def attitude_from_gravity(specific_force_body_mps2: FloatArray) -> tuple[float, float]:
    """(roll, pitch) [rad] of a static accelerometer reading (REP 103 body frame)."""
    fx, fy, fz = np.asarray(specific_force_body_mps2, dtype=np.float64).reshape(3)
    return float(np.arctan2(fy, fz)), float(np.arctan2(-fx, np.hypot(fy, fz)))


def gravity_proposal(
    orientations_wxyz: FloatArray,
    specific_force_body_mps2: FloatArray,
    rng: np.random.Generator,
    *,
    sigma_prior_rad: float,
    sigma_mps2: float,
) -> tuple[FloatArray, FloatArray]:
    """Sample roll and pitch from their posterior given the accelerometer (beyond the thesis).

    Each particle's (roll, pitch) after the motion step is a prior with per-axis sigma
    ``sigma_prior_rad`` (the step's attitude diffusion); the accelerometer's gravity direction gives a
    measured (roll, pitch) with sigma ``sigma_mps2 / g``. Each particle draws from the Gaussian posterior
    of the two (yaw kept) and is weighted by the predictive likelihood of the measurement (the locally
    optimal proposal for this measurement, as in FastSLAM 2.0), so the attitude cannot drift from
    gravity however strongly the camera weights the particles.

    Returns new (N, 4) orientations and (N,) log weights.
    """
    q = np.asarray(orientations_wxyz, dtype=np.float64)
    f = np.asarray(specific_force_body_mps2, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(f)) or np.linalg.norm(f) <= 0:
        raise ValueError("specific force must be finite and non-zero")
    euler = quat_to_euler(q)
    measured = np.array(attitude_from_gravity(f))
    var_prior = max(sigma_prior_rad, 1e-9) ** 2
    var_meas = (sigma_mps2 / np.linalg.norm(f)) ** 2
    gain = var_prior / (var_prior + var_meas)
    innovation = measured[None, :] - euler[:, :2]
    innovation = wrap_angle(innovation)
    post_mean = euler[:, :2] + gain * innovation
    post_sigma = np.sqrt((1.0 - gain) * var_prior)
    rp = post_mean + post_sigma * rng.standard_normal(post_mean.shape)
    log_w = -0.5 * np.sum(innovation**2, axis=1) / (var_prior + var_meas)
    return quat_from_euler_batch(rp[:, 0], rp[:, 1], euler[:, 2]), log_w


def quat_from_euler_batch(roll_rad: FloatArray, pitch_rad: FloatArray, yaw_rad: FloatArray) -> FloatArray:
    """(N, 4) quaternions of (N,) roll, pitch, yaw (ROS RPY, intrinsic z-y'-x'')."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.stack(
        [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy],
        axis=-1,
    )
