"""GPS fusion of the odometric trajectory: causal filter and fixed-interval (RTS) smoother.

Beyond the thesis. The particle filter's visual-odometric estimate is exact up to a slowly drifting
rigid motion of its frame (a shift and a heading offset, which no camera measurement sees) and the
GPS is exact up to its own error (white, or a Gauss-Markov drift). This module estimates that drift
from the fixes once the whole traverse is recorded: the same model as the in-loop
:class:`arcticnav.localization.gps.GpsOffsetFilter`, written as a state per frame

    x_k = (p_k [3], theta_k [, b_k [3]])

with ``p_k`` the world position of base_link, ``theta_k`` the heading of the odometric frame in the
world and ``b_k`` the GPS bias of the Gauss-Markov receiver, and the models

    p_{k+1} = p_k + (1 + s) Rz(theta_k) (v_{k+1} - v_k) + w_p,   w_p ~ N(0, s_d^2 diag(1, 1, 1/4)),
    theta_{k+1} = theta_k + kappa (psi_{k+1} - psi_k) + w_theta,   w_theta ~ N(0, sigma_yaw^2 d),
    b_{k+1} = a b_k + w_b,   a = exp(-dt / tau),             w_b ~ N(0, (1 - a^2) Sigma_b),
    g_j = p_k + Rz(theta_k) (v(t_j) - v_k) + b_k + n_j,      n_j ~ N(0, Sigma_GPS or Sigma_white)

where ``v`` and ``psi`` are the odometric position and heading, ``d`` the distance driven between the
frames, ``s_d = max(drift_frac sqrt(d), drift_min)`` (the config's drift parameters, the same as the
filter's), and ``s``, ``kappa`` (with ``calibrate_odometry``) the odometric distance-scale and yaw-rate
scale errors, random constants with a slow random walk: encoder calibration in soft snow and skid-steer
slip in turns make both a few per cent, which turns into metres of drift per switchback.
The heading enters nonlinearly; :func:`fuse_gps` runs an extended Kalman filter and, non-causally, the
Rauch-Tung-Striebel smoother, relinearised about the previous smoothed estimate (iterated extended
smoother, Gauss-Newton on the whole trajectory). The causal pass is what a rover has live; the smoothed
one is what a log gives afterwards: every fix informs every pose, so the GPS error averages over the
whole traverse instead of the past only.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from arcticnav.config import LocalizationConfig
from arcticnav.geometry import quat_multiply, quat_to_euler
from arcticnav.localization.gps import fix_covariance, usable
from arcticnav.types import GpsFix, Trajectory

FloatArray = NDArray[np.float64]

#: Prior sigma of the start position when nothing but the fixes place it [m] (diffuse).
DIFFUSE_POSITION_SIGMA_M = 1.0e3
#: DOP^2 weights of the vertical axis relative to the horizontal ones for the bias prior (VDOP ~ 1.6 HDOP).
_VERTICAL_DOP_RATIO = 1.6


@dataclass(frozen=True)
class GpsFusion:
    """Output of :func:`fuse_gps`.

    ``filtered``: causal estimate (each pose from the fixes up to its time: the first pass's extended
    filter, linearised about the odometry, never about a smoothed estimate); ``smoothed``: every fix
    informs every pose. Both in world ENU, with the fusion's covariance plus the odometric spread.
    ``log_likelihood``: sum of the log densities of the causal GPS innovations (the evidence for the
    drift parameters); ``fixes``: number of fixes used; ``scale_error``, ``yaw_scale_error``: the
    smoothed odometric distance and yaw-rate scale errors at the end (0 without calibration).
    """

    filtered: Trajectory
    smoothed: Trajectory
    log_likelihood: float
    fixes: int
    scale_error: float = 0.0
    yaw_scale_error: float = 0.0


def _rot(theta: float) -> FloatArray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _drot(theta: float) -> FloatArray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])


def _assign_fixes(t_s: FloatArray, v: FloatArray, fixes: Iterable[GpsFix]) -> list[list[tuple[GpsFix, FloatArray]]]:
    """Usable fixes per frame with their odometric lever arms: fix j goes to the first frame k at or after
    its time (the last frame gets the ones after it), so a causal pass at frame k has seen exactly the
    fixes up to ``t_k``; the lever is ``v(t_j) - v_k``, the odometric displacement back to the fix."""
    per_frame: list[list[tuple[GpsFix, FloatArray]]] = [[] for _ in range(len(t_s))]
    for fix in fixes:
        if usable(fix) and np.isfinite(fix.t_s):
            k = min(int(np.searchsorted(t_s, fix.t_s - 1e-9, side="left")), len(t_s) - 1)
            at_fix = np.array([np.interp(fix.t_s, t_s, v[:, i]) for i in range(3)])
            per_frame[k].append((fix, at_fix - v[k]))
    return per_frame


def fuse_gps(
    odometric: Trajectory, fixes: Iterable[GpsFix], config: LocalizationConfig, *, iterations: int = 3,
    initial_yaw_sigma_rad: float = 0.3, compass: NDArray[np.bool_] | None = None,
) -> GpsFusion:
    """Fuse an odometric trajectory with GPS fixes: causal EKF and iterated RTS smoother.

    Parameters
    ----------
    odometric : Trajectory, the filter's estimate before its GPS corrections
        (:attr:`arcticnav.localization.particle_filter.SlamResult.odometric`), or any odometry track in a
        frame close to the world's (its heading is refined, ``initial_yaw_sigma_rad`` is its prior)
    fixes : GPS fixes in the same world ENU frame; unusable ones (NaN, non-positive DOP) are skipped
    config : LocalizationConfig; uses ``drift_sigma_m_per_sqrt_m``, ``drift_sigma_min_m``,
        ``drift_yaw_sigma_rad_per_sqrt_m``, the ``calib_*`` fields (with ``calibrate_odometry``),
        ``gps_sigma_rated_m``, ``gps_error_model``, ``gps_markov_tau_s`` and ``gps_white_sigma_m``
    iterations : passes; the first is the extended filter and smoother, each further one relinearises
        about the previous smoothed estimate
    compass : (N,) bool, frames whose yaw change the visual compass measured
        (``SlamResult.diagnostics["compass"]``): the step into them drifts in heading by
        ``config.compass.yaw_drift_rad_per_sqrt_m`` instead of ``drift_yaw_sigma_rad_per_sqrt_m``
    """
    t = np.asarray(odometric.t_s, dtype=np.float64)
    v = np.asarray(odometric.position_m, dtype=np.float64)
    k_count = len(t)
    if k_count == 0:
        raise ValueError("fuse_gps: the odometric trajectory is empty")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))) or np.any(np.diff(t) < 0):
        raise ValueError("fuse_gps: odometric times must be finite and non-decreasing, positions finite")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    per_frame = _assign_fixes(t, v, fixes)
    yaw_drift = np.full(k_count, config.drift_yaw_sigma_rad_per_sqrt_m)
    if compass is not None:
        measured = np.asarray(compass, dtype=bool)
        if measured.shape != (k_count,):
            raise ValueError(f"fuse_gps: compass must be ({k_count},) bool, got {measured.shape}")
        yaw_drift[measured] = config.compass.yaw_drift_rad_per_sqrt_m
    layout = _Layout(config.calibrate_odometry, config.gps_error_model == "markov")
    yaw = np.unwrap(np.array([quat_to_euler(q)[2] for q in odometric.orientation_wxyz]))
    lin: FloatArray | None = None
    causal: tuple[FloatArray, FloatArray, float] | None = None
    for _ in range(iterations):
        passes = _forward(t, v, np.diff(yaw), yaw_drift, per_frame, config, layout, lin, initial_yaw_sigma_rad)
        means, covs, pred_means, pred_covs, jacobians, log_lik = passes
        if causal is None:  # later passes linearise about the smoothed estimate: they have seen the future
            causal = (means, covs, float(log_lik))
        smooth_m, smooth_p = _rts(means, covs, pred_means, pred_covs, jacobians)
        lin = smooth_m
    return GpsFusion(
        filtered=_trajectory(odometric, causal[0], causal[1]),
        smoothed=_trajectory(odometric, smooth_m, smooth_p),
        log_likelihood=causal[2],
        fixes=sum(len(f) for f in per_frame),
        scale_error=float(smooth_m[-1, layout.scale]) if layout.calibrate else 0.0,
        yaw_scale_error=float(smooth_m[-1, layout.yaw_scale]) if layout.calibrate else 0.0,
    )


@dataclass(frozen=True)
class _Layout:
    """Indices of the fusion state: p (0:3), theta (3)[, s, kappa][, b (3)]."""

    calibrate: bool
    biased: bool

    @property
    def dim(self) -> int:
        return 4 + 2 * self.calibrate + 3 * self.biased

    @property
    def scale(self) -> int:
        return 4

    @property
    def yaw_scale(self) -> int:
        return 5

    @property
    def bias(self) -> slice:
        return slice(self.dim - 3, self.dim)


def _forward(
    t: FloatArray, v: FloatArray, dyaw: FloatArray, yaw_drift: FloatArray,
    per_frame: list[list[tuple[GpsFix, FloatArray]]], config: LocalizationConfig, layout: _Layout,
    lin: FloatArray | None, yaw_sigma0: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, float]:
    """Extended Kalman filter over the frames, linearised at ``lin`` (None: at the running estimate);
    returns the filtered and predicted moments, the transition Jacobians and the innovation
    log-likelihood."""
    k_count, dim = len(t), layout.dim
    means = np.zeros((k_count, dim))
    covs = np.zeros((k_count, dim, dim))
    pred_means = np.zeros((k_count, dim))
    pred_covs = np.zeros((k_count, dim, dim))
    jacobians = np.zeros((k_count, dim, dim))
    sigma = config.gps_sigma_rated_m
    var_b = np.array([1.0, 1.0, _VERTICAL_DOP_RATIO**2]) * sigma**2
    m = np.zeros(dim)
    m[:3] = v[0]
    p = np.zeros((dim, dim))
    p[:3, :3] = np.eye(3) * DIFFUSE_POSITION_SIGMA_M**2
    p[3, 3] = yaw_sigma0**2
    if layout.calibrate:
        p[layout.scale, layout.scale] = config.calib_scale_sigma_frac**2
        p[layout.yaw_scale, layout.yaw_scale] = config.calib_yaw_scale_sigma_frac**2
    if layout.biased:
        p[layout.bias, layout.bias] = np.diag(var_b)
    log_lik = 0.0
    for k in range(k_count):
        if k > 0:
            x0 = m if lin is None else lin[k - 1]
            d = v[k] - v[k - 1]
            dist = float(np.hypot(d[0], d[1]))
            th = x0[3]
            s0 = x0[layout.scale] if layout.calibrate else 0.0
            f = np.eye(dim)
            q = np.zeros((dim, dim))
            pred = m.copy()
            f[:3, 3] = (1.0 + s0) * (_drot(th) @ d)
            pred[:3] = m[:3] + (1.0 + s0) * (_rot(th) @ d) + f[:3, 3] * (m[3] - th)
            s_t = max(config.drift_sigma_m_per_sqrt_m * np.sqrt(dist), config.drift_sigma_min_m)
            q[:3, :3] = np.diag([s_t**2, s_t**2, (0.5 * s_t) ** 2])
            q[3, 3] = yaw_drift[k] ** 2 * dist
            if layout.calibrate:
                f[:3, layout.scale] = _rot(th) @ d
                pred[:3] += f[:3, layout.scale] * (m[layout.scale] - s0)
                f[3, layout.yaw_scale] = dyaw[k - 1]
                pred[3] = m[3] + dyaw[k - 1] * m[layout.yaw_scale]
                walk = config.calib_walk_frac_per_sqrt_m**2 * dist
                q[layout.scale, layout.scale] = q[layout.yaw_scale, layout.yaw_scale] = walk
            if layout.biased:
                a = float(np.exp(-max(t[k] - t[k - 1], 0.0) / config.gps_markov_tau_s))
                f[layout.bias, layout.bias] *= a
                pred[layout.bias] = a * m[layout.bias]
                q[layout.bias, layout.bias] = np.diag(var_b * (1.0 - a * a))
            m, p = pred, f @ p @ f.T + q
            jacobians[k - 1] = f
        pred_means[k], pred_covs[k] = m, p
        for fix, lever in per_frame[k]:
            th = m[3] if lin is None else lin[k, 3]
            h = np.zeros((3, dim))
            h[:, :3] = np.eye(3)
            h[:, 3] = _drot(th) @ lever
            predicted = m[:3] + _rot(th) @ lever + h[:, 3] * (m[3] - th)
            var = np.diag(fix_covariance(fix, config.gps_sigma_rated_m))
            if layout.biased:
                h[:, layout.bias] = np.eye(3)
                predicted = predicted + m[layout.bias]
                var = config.gps_white_sigma_m**2 * np.maximum(var / var_b, 1e-6)  # white part, by DOP^2
            s = h @ p @ h.T + np.diag(var)
            innovation = np.asarray(fix.position_enu_m, dtype=np.float64) - predicted
            chol = np.linalg.cholesky(s)
            z = np.linalg.solve(chol, innovation)
            log_lik += -0.5 * float(z @ z) - float(np.sum(np.log(np.diag(chol)))) - 1.5 * np.log(2.0 * np.pi)
            gain = np.linalg.solve(s, h @ p).T
            m = m + gain @ innovation
            ikh = np.eye(dim) - gain @ h
            p = ikh @ p @ ikh.T + gain @ np.diag(var) @ gain.T
        means[k], covs[k] = m, p
    return means, covs, pred_means, pred_covs, jacobians, log_lik


def _rts(
    means: FloatArray, covs: FloatArray, pred_means: FloatArray, pred_covs: FloatArray, jacobians: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Rauch-Tung-Striebel backward pass; ``jacobians[k]`` maps frame k to k+1."""
    sm, sp = means.copy(), covs.copy()
    for k in range(len(means) - 2, -1, -1):
        gain = np.linalg.solve(pred_covs[k + 1], jacobians[k] @ covs[k]).T
        sm[k] = means[k] + gain @ (sm[k + 1] - pred_means[k + 1])
        sp[k] = covs[k] + gain @ (sp[k + 1] - pred_covs[k + 1]) @ gain.T
        sp[k] = 0.5 * (sp[k] + sp[k].T)
    return sm, sp


def _trajectory(odometric: Trajectory, means: FloatArray, covs: FloatArray) -> Trajectory:
    """World trajectory from the fused states: position, heading-corrected orientation, covariances."""
    theta = means[:, 3]
    half = 0.5 * theta
    qz = np.stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], axis=-1)
    q = quat_multiply(qz, odometric.orientation_wxyz)
    rot = np.array([_rot(th) for th in theta])
    pos_cov = covs[:, :3, :3].copy()
    att_cov = np.zeros((len(theta), 3, 3))
    att_cov[:, 2, 2] = covs[:, 3, 3]
    if odometric.position_cov_m2 is not None:
        pos_cov += rot @ odometric.position_cov_m2 @ np.transpose(rot, (0, 2, 1))
    if odometric.attitude_cov_rad2 is not None:
        att_cov += rot @ odometric.attitude_cov_rad2 @ np.transpose(rot, (0, 2, 1))
    return Trajectory(
        t_s=np.asarray(odometric.t_s, dtype=np.float64).copy(), position_m=means[:, :3].copy(),
        orientation_wxyz=q / np.linalg.norm(q, axis=1, keepdims=True), position_cov_m2=pos_cov,
        attitude_cov_rad2=att_cov,
    )
