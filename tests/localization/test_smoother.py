"""GPS fusion of an odometric trajectory: causal filter and RTS smoother (localization/smoother.py)."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.config import LocalizationConfig
from arcticnav.geometry import quat_from_euler
from arcticnav.localization.smoother import fuse_gps
from arcticnav.types import GpsFix, Trajectory

SIGMA_M = 5.0


def integrate(step_m: np.ndarray, dyaw: np.ndarray, yaw0: float, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xy, yaw) from per-step distances and yaw changes, each step along the mid heading."""
    heading = yaw0 + np.concatenate([[0.0], np.cumsum(dyaw)])
    mid = heading[:-1] + 0.5 * dyaw
    steps = np.column_stack([step_m * np.cos(mid), step_m * np.sin(mid)])
    return np.vstack([start, start + np.cumsum(steps, axis=0)]), heading


def switchback(n_legs: int = 4, leg_m: float = 60.0, gap_m: float = 15.0, rate_hz: float = 2.0,
               speed_mps: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, xy, yaw) of a boustrophedon path with half-circle turns, sampled at ``rate_hz``."""
    step = speed_mps / rate_hz
    dyaw: list[float] = []
    for leg in range(n_legs):
        dyaw += [0.0] * int(leg_m / step)
        n_turn = int(np.pi * gap_m / 2 / step)
        dyaw += [(np.pi if leg % 2 == 0 else -np.pi) / n_turn] * n_turn
    dy = np.array(dyaw)
    xy, yaw = integrate(np.full(len(dy), step), dy, 0.0, np.zeros(2))
    return np.arange(len(xy)) / rate_hz, xy, yaw


def as_trajectory(t: np.ndarray, xy: np.ndarray, yaw: np.ndarray, z: float = 0.0) -> Trajectory:
    pos = np.column_stack([xy, np.full(len(t), z)])
    q = np.array([quat_from_euler(0.0, 0.0, a) for a in yaw])
    return Trajectory(t, pos, q)


def odometric_from(t, xy, yaw, *, yaw0_rad=0.0, shift=(0.0, 0.0), scale=1.0, yaw_scale=1.0):
    """The same integration with a heading offset, a distance scale and a yaw-rate scale error."""
    dist = np.linalg.norm(np.diff(xy, axis=0), axis=1) * scale
    out, heading = integrate(dist, np.diff(yaw) * yaw_scale, yaw[0] + yaw0_rad, xy[0] + np.asarray(shift))
    return as_trajectory(t, out, heading)


def white_fixes(t, xy, rng, *, sigma=SIGMA_M, every=2):
    return [GpsFix(float(t[k]), 0.0, 0.0, 0.0, np.array([*xy[k], 0.0]) + sigma * rng.standard_normal(3) * [1, 1, 1.6],
                   np.eye(3), 1.0, 1.6)
            for k in range(0, len(t), every)]


def config(**kw) -> LocalizationConfig:
    base = {"gps_sigma_rated_m": SIGMA_M, "drift_sigma_m_per_sqrt_m": 0.005, "drift_yaw_sigma_rad_per_sqrt_m": 0.001}
    return LocalizationConfig(**{**base, **kw})


def test_without_drift_the_smoother_is_the_batch_fit_of_an_offset_and_a_heading():
    """Zero drift: every pose shares one offset and heading, and the iterated smoother must equal their
    nonlinear least-squares fit to all fixes (Gauss-Newton on the whole trajectory)."""
    from scipy.optimize import least_squares

    t, xy, yaw = switchback()
    rng = np.random.default_rng(0)
    fixes = white_fixes(t, xy, rng)
    odo = odometric_from(t, xy, yaw, yaw0_rad=np.radians(4.0), shift=(6.0, -3.0))
    cfg = config(calibrate_odometry=False, drift_sigma_m_per_sqrt_m=0.0, drift_sigma_min_m=1e-7,
                 drift_yaw_sigma_rad_per_sqrt_m=0.0)
    fused = fuse_gps(odo, fixes, cfg)
    v = odo.position_m[::2, :2] - odo.position_m[0, :2]
    g = np.array([f.position_enu_m[:2] for f in fixes])

    def residual(x):
        c, s = np.cos(x[2]), np.sin(x[2])
        return (v @ np.array([[c, -s], [s, c]]).T + x[:2] - g).ravel()

    x = least_squares(residual, np.zeros(3)).x
    c, s = np.cos(x[2]), np.sin(x[2])
    batch = (odo.position_m[:, :2] - odo.position_m[0, :2]) @ np.array([[c, -s], [s, c]]).T + x[:2]
    np.testing.assert_allclose(fused.smoothed.position_m[:, :2], batch, atol=0.02)
    assert fused.fixes == len(fixes)
    # and that fit is what one expects from n fixes of sigma: well under a metre here, 10x under a fix
    assert np.mean(np.linalg.norm(batch - xy, axis=1)) < SIGMA_M / 5


def test_smoother_beats_the_causal_filter_on_average():
    t, xy, yaw = switchback()
    errs_s, errs_f, yaw_err = [], [], []
    from arcticnav.geometry import quat_to_euler

    for seed in range(6):
        rng = np.random.default_rng(seed)
        odo = odometric_from(t, xy, yaw, yaw0_rad=np.radians(rng.uniform(-5, 5)), shift=rng.uniform(-8, 8, 2))
        fused = fuse_gps(odo, white_fixes(t, xy, rng), config(calibrate_odometry=False))
        errs_s.append(np.mean(np.linalg.norm(fused.smoothed.position_m[:, :2] - xy, axis=1)))
        errs_f.append(np.mean(np.linalg.norm(fused.filtered.position_m[:, :2] - xy, axis=1)))
        yaw_s = np.array([quat_to_euler(q)[2] for q in fused.smoothed.orientation_wxyz])
        yaw_err.append(np.degrees(np.mean(np.abs(np.angle(np.exp(1j * (yaw_s - yaw)))))))
    assert np.mean(errs_s) < 0.8 * np.mean(errs_f)  # every fix informs every pose
    assert np.mean(errs_s) < SIGMA_M / 5
    assert np.median(yaw_err) < 1.0  # the heading offset of the odometric frame is found


def test_the_filtered_estimate_is_causal():
    """Dropping every fix after a time leaves the filtered poses before it unchanged (the relinearised
    passes see the future; the causal output must not), while the smoothed ones move."""
    t, xy, yaw = switchback()
    rng = np.random.default_rng(3)
    odo = odometric_from(t, xy, yaw, yaw0_rad=np.radians(3.0), shift=(4.0, -3.0), scale=1.03, yaw_scale=0.98)
    fixes = white_fixes(t, xy, rng)
    cut = t[len(t) // 3]
    for cfg in (config(), config(calibrate_odometry=False)):
        full = fuse_gps(odo, fixes, cfg, iterations=3)
        early = fuse_gps(odo, [f for f in fixes if f.t_s <= cut], cfg, iterations=3)
        before = t <= cut
        np.testing.assert_allclose(early.filtered.position_m[before], full.filtered.position_m[before], atol=1e-9)
        assert np.max(np.abs(early.smoothed.position_m[before] - full.smoothed.position_m[before])) > 0.05


def test_calibration_recovers_distance_and_yaw_rate_scale_errors():
    t, xy, yaw = switchback(n_legs=6)
    rng = np.random.default_rng(1)
    fixes = white_fixes(t, xy, rng)
    odo = odometric_from(t, xy, yaw, scale=1.04, yaw_scale=0.97)
    with_cal = fuse_gps(odo, fixes, config())
    without = fuse_gps(odo, fixes, config(calibrate_odometry=False, drift_yaw_sigma_rad_per_sqrt_m=0.003))
    # p = (1 + s) * odometric step: s = 1 / 1.04 - 1; kappa corrects the odometric yaw increments
    assert with_cal.scale_error == pytest.approx(1 / 1.04 - 1, abs=0.006)
    assert with_cal.yaw_scale_error == pytest.approx(1 / 0.97 - 1, abs=0.006)
    e_cal = np.mean(np.linalg.norm(with_cal.smoothed.position_m[:, :2] - xy, axis=1))
    e_raw = np.mean(np.linalg.norm(without.smoothed.position_m[:, :2] - xy, axis=1))
    assert e_cal < 0.6 * e_raw
    assert with_cal.log_likelihood > without.log_likelihood  # the evidence prefers the calibrated model


def test_gauss_markov_bias_covariance_is_honest():
    """A drifting receiver: the bias state keeps the smoothed covariance consistent with the error."""
    t, xy, yaw = switchback()
    rng = np.random.default_rng(2)
    tau, sigma = 120.0, SIGMA_M
    bias = np.zeros(3)
    fixes = []
    for k in range(0, len(t), 2):
        a = np.exp(-1.0 / tau)
        bias = a * bias + np.sqrt(1 - a * a) * sigma * rng.standard_normal(3) * [1, 1, 1.6]
        pos = np.array([*xy[k], 0.0]) + bias + 0.5 * rng.standard_normal(3)
        fixes.append(GpsFix(float(t[k]), 0.0, 0.0, 0.0, pos, np.eye(3), 1.0, 1.6))
    odo = odometric_from(t, xy, yaw, shift=(3.0, 3.0))
    fused = fuse_gps(odo, fixes, config(gps_error_model="markov", gps_markov_tau_s=tau, calibrate_odometry=False))
    err = fused.smoothed.position_m[:, :2] - xy
    cov = fused.smoothed.position_cov_m2[:, :2, :2]
    m2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
    assert np.mean(m2 < 5.991) > 0.8  # one draw of a drift with few independent samples: loose band
    white = fuse_gps(odo, fixes, config(calibrate_odometry=False))
    cov_w = white.smoothed.position_cov_m2[:, :2, :2]
    # the white model believes the fixes independent: far smaller (over-confident) ellipses
    assert np.median(np.trace(cov_w, axis1=1, axis2=2)) < 0.3 * np.median(np.trace(cov, axis1=1, axis2=2))


def test_no_fixes_bad_fixes_and_bad_input():
    t, xy, yaw = switchback(n_legs=1)
    odo = odometric_from(t, xy, yaw)
    nan_fix = GpsFix(1.0, 0.0, 0.0, 0.0, np.full(3, np.nan), np.eye(3), 1.0, 1.6)
    zero_dop = GpsFix(2.0, 0.0, 0.0, 0.0, np.zeros(3), np.eye(3), 0.0, 0.0)
    fused = fuse_gps(odo, [nan_fix, zero_dop], config())
    assert fused.fixes == 0
    assert np.all(np.isfinite(fused.smoothed.position_m))
    np.testing.assert_allclose(fused.smoothed.position_m, odo.position_m, atol=1e-6)  # nothing moves it
    with pytest.raises(ValueError, match="empty"):
        fuse_gps(Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))), [], config())
    bad = Trajectory(t[::-1].copy(), odo.position_m, odo.orientation_wxyz)
    with pytest.raises(ValueError, match="non-decreasing"):
        fuse_gps(bad, [], config())
    with pytest.raises(ValueError, match="iterations"):
        fuse_gps(odo, [], config(), iterations=0)
