"""Properties of the simulated sensors (issue 2, item 5): GPS error statistics, DOP, covariance, outages,
geodetic round trip; odometry kinematics and errors; accelerometer bias and noise; reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.config import GpsConfig, ImuConfig, OdometryConfig
from arcticnav.geometry import geodetic_to_enu, quat_from_euler
from arcticnav.sim.sensors import (
    Accelerometer,
    GpsSimulator,
    OdometrySimulator,
    OutageProcess,
    gauss_markov_series,
    gauss_markov_stats,
    gauss_markov_step,
)
from arcticnav.types import MENDENHALL

N_CLASS_FIXES = 10_000  # fixes through GpsSimulator per run (~0.6 s each)


def run_gps(config: GpsConfig, seed: int, n: int = N_CLASS_FIXES, truth=(0.0, 0.0, 0.0), dt_s: float = 1.0):
    sim = GpsSimulator(config, MENDENHALL, np.random.default_rng(seed))
    return [sim.fix(i * dt_s, np.asarray(truth, dtype=float)) for i in range(n)]


def lag1_autocorrelation(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-1], x[1:]) / np.dot(x, x))


# ------------------------------------------------------------------------------------------------
# Gauss-Markov helpers
# ------------------------------------------------------------------------------------------------


def test_series_equals_repeated_steps_for_irregular_intervals():
    rng_a = np.random.default_rng(5)
    dts = rng_a.uniform(0.0, 3.0, 999)
    dts[10], dts[20] = 0.0, 5000.0  # no time passes; a gap far beyond tau
    series = gauss_markov_series(1000, dts, 7.0, 2.0, rng_a, shape=(2,))

    rng_b = np.random.default_rng(5)
    rng_b.uniform(0.0, 3.0, 999)
    state = 2.0 * rng_b.standard_normal(2)
    stepped = [state]
    for dt in dts:
        state = gauss_markov_step(state, dt, 7.0, 2.0, rng_b)
        stepped.append(state)
    np.testing.assert_allclose(series, np.array(stepped), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(series[11], series[10])  # dt = 0 leaves the state unchanged


def test_long_run_markov_error_std_and_correlation_time_match_config(capsys):
    """200,000 fixes at 1 Hz, hdop_std = 0, HDOP 1, no outages: the GPS error composed exactly as
    GpsSimulator does (sigma*DOP * unit drift + white jitter) has the configured std and tau."""
    cfg = GpsConfig(model="markov", sigma_m=10.0, markov_tau_s=120.0, markov_white_sigma_m=0.5, hdop_std=0.0)
    rng = np.random.default_rng(2011)
    n = 200_000
    dop = np.array([cfg.hdop_mean, cfg.hdop_mean, cfg.vdop_per_hdop * cfg.hdop_mean])
    drift = gauss_markov_series(n, 1.0, cfg.markov_tau_s, 1.0, rng, shape=(3,))
    errors = cfg.sigma_m * dop * drift + cfg.markov_white_sigma_m * rng.standard_normal((n, 3))

    expected_std = np.hypot(cfg.sigma_m * dop, cfg.markov_white_sigma_m)
    stats = [gauss_markov_stats(errors[:, axis], 1.0) for axis in range(3)]
    stds = np.array([s for s, _ in stats])
    taus = np.array([t for _, t in stats])
    with capsys.disabled():
        print(f"\nmarkov long run: std {np.round(stds, 3)} (expected {np.round(expected_std, 3)}) m, "
              f"tau {np.round(taus, 1)} s (expected {cfg.markov_tau_s})")
    np.testing.assert_allclose(stds, expected_std, rtol=0.10)
    assert taus.mean() == pytest.approx(cfg.markov_tau_s, rel=0.10)
    # Without the jitter the lag-1 estimate is also unbiased.
    lag1_taus = [gauss_markov_stats(cfg.sigma_m * drift[:, a], 1.0, method="lag1")[1] for a in range(3)]
    assert np.mean(lag1_taus) == pytest.approx(cfg.markov_tau_s, rel=0.10)


def test_gauss_markov_stats_on_white_noise_and_with_gaps():
    rng = np.random.default_rng(3)
    white = 2.0 * rng.standard_normal(50_000)
    std, tau = gauss_markov_stats(white, 1.0)
    assert std == pytest.approx(2.0, rel=0.02)
    assert tau < 0.5  # decorrelated within one sample
    assert gauss_markov_stats(white, 1.0, method="lag1")[1] < 0.5

    series = gauss_markov_series(100_000, 0.5, 10.0, 3.0, rng)
    gappy = series.copy()
    for start in rng.integers(0, 99_000, 200):  # ~20 % of the epochs lost in 100-sample outages
        gappy[start : start + 100] = np.nan
    std_full, tau_full = gauss_markov_stats(series, 0.5)
    std_gap, tau_gap = gauss_markov_stats(gappy, 0.5)
    assert std_full == pytest.approx(3.0, rel=0.1) and tau_full == pytest.approx(10.0, rel=0.1)
    assert std_gap == pytest.approx(std_full, rel=0.05) and tau_gap == pytest.approx(tau_full, rel=0.05)


# ------------------------------------------------------------------------------------------------
# GPS through the class
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def markov_fixes():
    cfg = GpsConfig(
        model="markov", sigma_m=4.0, markov_tau_s=5.0, markov_white_sigma_m=0.0, hdop_mean=1.2, hdop_std=0.0,
        outage_rate_per_h=0.0,
    )
    return cfg, run_gps(cfg, seed=11)


def test_gps_simulator_markov_error_statistics(markov_fixes):
    cfg, fixes = markov_fixes
    errors = np.array([f.position_enu_m for f in fixes])
    sigma = cfg.sigma_m * cfg.hdop_mean * np.array([1.0, 1.0, cfg.vdop_per_hdop])
    stats = [gauss_markov_stats(errors[:, axis], 1.0) for axis in range(3)]
    np.testing.assert_allclose([s for s, _ in stats], sigma, rtol=0.10)
    assert np.mean([t for _, t in stats]) == pytest.approx(cfg.markov_tau_s, rel=0.10)


def test_constant_dop_and_covariance(markov_fixes):
    cfg, fixes = markov_fixes
    hdop, vdop = cfg.hdop_mean, cfg.vdop_per_hdop * cfg.hdop_mean
    expected = np.diag([(cfg.sigma_m * hdop) ** 2, (cfg.sigma_m * hdop) ** 2, (cfg.sigma_m * vdop) ** 2])
    for f in fixes[:200]:
        assert f.status == 0 and f.valid
        assert f.hdop == hdop  # exactly hdop_mean when hdop_std = 0
        assert f.vdop == pytest.approx(vdop, rel=1e-12)
        np.testing.assert_allclose(f.covariance_enu_m2, expected, rtol=1e-12)


def test_white_model_std_and_no_correlation():
    cfg = GpsConfig(model="white", sigma_m=3.0, hdop_mean=1.3, hdop_std=0.0, vdop_per_hdop=1.5,
                    outage_rate_per_h=0.0)
    errors = np.array([f.position_enu_m for f in run_gps(cfg, seed=4)])
    sigma = cfg.sigma_m * cfg.hdop_mean * np.array([1.0, 1.0, cfg.vdop_per_hdop])
    np.testing.assert_allclose(errors.std(axis=0), sigma, rtol=0.05)
    np.testing.assert_allclose(errors.mean(axis=0), 0.0, atol=4 * sigma.max() / np.sqrt(len(errors)))
    for axis in range(3):
        assert abs(lag1_autocorrelation(errors[:, axis])) < 0.05
    assert abs(np.corrcoef(errors[:, 0], errors[:, 1])[0, 1]) < 0.05


def test_varying_hdop_statistics_and_error_scales_with_it():
    cfg = GpsConfig(model="markov", sigma_m=5.0, markov_tau_s=5.0, markov_white_sigma_m=0.0, hdop_mean=1.5,
                    hdop_std=0.2, hdop_tau_s=10.0, vdop_per_hdop=1.7, outage_rate_per_h=0.0)
    fixes = run_gps(cfg, seed=8)
    hdop = np.array([f.hdop for f in fixes])
    vdop = np.array([f.vdop for f in fixes])
    std, tau = gauss_markov_stats(hdop, 1.0)
    assert hdop.mean() == pytest.approx(cfg.hdop_mean, abs=0.03)
    assert std == pytest.approx(cfg.hdop_std, rel=0.12)
    assert tau == pytest.approx(cfg.hdop_tau_s, rel=0.2)
    np.testing.assert_allclose(vdop, cfg.vdop_per_hdop * hdop, rtol=1e-12)
    covariance = np.array([np.diag(f.covariance_enu_m2) for f in fixes])
    expected = (cfg.sigma_m * np.stack([hdop, hdop, vdop], axis=1)) ** 2
    np.testing.assert_allclose(covariance, expected, rtol=1e-12)
    # The drift's std follows the current DOP: errors normalised by sigma*DOP have unit std.
    normalised = np.array([f.position_enu_m for f in fixes]) / np.sqrt(covariance)
    np.testing.assert_allclose(normalised.std(axis=0), 1.0, rtol=0.10)


def test_hdop_is_clipped_below():
    cfg = GpsConfig(model="white", hdop_mean=0.8, hdop_std=0.5, hdop_tau_s=5.0, outage_rate_per_h=0.0)
    hdop = np.array([f.hdop for f in run_gps(cfg, seed=2, n=2000)])
    assert hdop.min() == cfg.hdop_min == 0.6
    assert np.mean(hdop == cfg.hdop_min) > 0.1  # the clip is active, not just never reached


def test_outage_process_long_run_matches_rate_and_mean_length():
    # Outages much longer than the 1 s sampling, so that few are missed or merged between epochs.
    rate_per_h, mean_s = 30.0, 30.0
    process = OutageProcess(rate_per_h, mean_s, np.random.default_rng(21))
    n = 300_000  # 1 Hz epochs
    out = np.array([process.in_outage(float(t)) for t in range(n)])
    starts = np.flatnonzero(out[1:] & ~out[:-1]) + 1
    assert not out[0]  # the receiver starts with a fix
    assert out.mean() == pytest.approx(rate_per_h / 3600.0 * mean_s, rel=0.05)
    assert len(starts) / (n / 3600.0) == pytest.approx(rate_per_h, rel=0.10)
    assert out.sum() / len(starts) == pytest.approx(mean_s, rel=0.10)


def test_outage_fixes_are_nan_and_the_drift_keeps_evolving():
    base = dict(model="markov", sigma_m=10.0, markov_tau_s=30.0, hdop_std=0.1, outage_mean_s=20.0)
    with_outages = run_gps(GpsConfig(**base, outage_rate_per_h=40.0), seed=6, n=3000, truth=(5.0, -3.0, 2.0))
    without = run_gps(GpsConfig(**base, outage_rate_per_h=0.0), seed=6, n=3000, truth=(5.0, -3.0, 2.0))
    lost = np.array([f.status == -1 for f in with_outages])
    assert 0.1 < lost.mean() < 0.35  # expected 40/3600*20 = 0.22
    for f in np.array(with_outages)[lost]:
        assert not f.valid
        assert np.isnan([f.lat_deg, f.lon_deg, f.alt_m, f.hdop, f.vdop]).all()
        assert np.isnan(f.position_enu_m).all() and np.isnan(f.covariance_enu_m2).all()
    for f, g in zip(with_outages, without, strict=True):
        assert g.status == 0
        if f.status == 0:
            # Same error as the outage-free receiver: the drift and DOP ran on through every outage.
            np.testing.assert_array_equal(f.position_enu_m, g.position_enu_m)
            assert f.hdop == g.hdop


def test_fix_geodetic_round_trip():
    truth = np.array([350.0, -420.0, 25.0])
    for f in run_gps(GpsConfig(), seed=1, n=50, truth=truth):
        if not f.valid:
            continue
        back = geodetic_to_enu(f.lat_deg, f.lon_deg, f.alt_m, MENDENHALL)
        np.testing.assert_allclose(back, f.position_enu_m, atol=1e-6)
        assert np.linalg.norm(f.position_enu_m - truth) > 0  # the fix is noisy, not the truth


def test_gps_reproducible_for_a_seed():
    a = [f.position_enu_m for f in run_gps(GpsConfig(outage_rate_per_h=100.0), seed=9, n=300)]
    b = [f.position_enu_m for f in run_gps(GpsConfig(outage_rate_per_h=100.0), seed=9, n=300)]
    c = [f.position_enu_m for f in run_gps(GpsConfig(outage_rate_per_h=100.0), seed=10, n=300)]
    np.testing.assert_array_equal(np.array(a), np.array(b))
    assert not np.allclose(np.nan_to_num(np.array(a)), np.nan_to_num(np.array(c)))


def test_gps_rejects_bad_input():
    sim = GpsSimulator(GpsConfig(), MENDENHALL, np.random.default_rng(0))
    sim.fix(1.0, np.zeros(3))
    with pytest.raises(ValueError, match="backwards"):
        sim.fix(0.5, np.zeros(3))
    with pytest.raises(ValueError, match=r"\(3,\)"):
        sim.fix(2.0, np.zeros(2))
    impossible = GpsConfig(outage_rate_per_h=400.0, outage_mean_s=10.0)  # 4000 s of outage per hour
    with pytest.raises(ValueError, match="rate"):
        GpsSimulator(impossible, MENDENHALL, np.random.default_rng(0))


# ------------------------------------------------------------------------------------------------
# Odometry
# ------------------------------------------------------------------------------------------------

EXACT_ODOMETRY = OdometryConfig(encoder_noise_frac=0.0, scale_error_std_frac=0.0, effective_track_m=0.5)


def test_straight_line_integrates_to_v_t_along_heading():
    start, yaw, v = np.array([1.0, 2.0, 0.5]), 0.3, 0.7
    odom = OdometrySimulator(
        EXACT_ODOMETRY, np.random.default_rng(0), start_position_m=start, start_yaw_rad=yaw
    )
    times = np.cumsum(np.r_[0.0, np.random.default_rng(1).uniform(0.01, 0.2, 200)])  # irregular updates
    for t in times:
        msg = odom.update(float(t), v, v)
    expected = start + v * times[-1] * np.array([np.cos(yaw), np.sin(yaw), 0.0])
    np.testing.assert_allclose(msg.position_m, expected, atol=1e-12)
    np.testing.assert_allclose(msg.orientation_wxyz, quat_from_euler(0.0, 0.0, yaw), atol=1e-15)
    assert msg.linear_velocity_mps == v and msg.angular_velocity_radps == 0.0


def test_constant_turn_traces_circle_of_radius_v_over_w():
    v, w, yaw = 0.5, 0.4, -0.7
    b = EXACT_ODOMETRY.effective_track_m
    left, right = v - w * b / 2, v + w * b / 2
    odom = OdometrySimulator(EXACT_ODOMETRY, np.random.default_rng(0), start_yaw_rad=yaw)
    radius = v / w
    centre = radius * np.array([-np.sin(yaw), np.cos(yaw)])
    period = 2 * np.pi / w
    times = np.linspace(0.0, period, 41)  # coarse 0.4 s steps: the arc integration is exact anyway
    positions = np.array([odom.update(float(t), left, right).position_m for t in times])
    np.testing.assert_allclose(np.linalg.norm(positions[:, :2] - centre, axis=1), radius, atol=1e-12)
    np.testing.assert_allclose(positions[-1], positions[0], atol=1e-12)  # one revolution closes
    last = odom.update(period + 1.0, left, right)
    assert last.angular_velocity_radps == pytest.approx(w, rel=1e-12)
    np.testing.assert_allclose(last.orientation_wxyz, quat_from_euler(0.0, 0.0, yaw + w * (period + 1.0)),
                               atol=1e-12)


def test_scale_error_is_constant_per_traverse_with_configured_std():
    cfg = OdometryConfig(encoder_noise_frac=0.0, scale_error_std_frac=0.03, effective_track_m=0.5)
    odom = OdometrySimulator(cfg, np.random.default_rng(4))
    msgs = [odom.update(float(t), 0.6, 0.6) for t in np.arange(0.0, 20.0, 0.05)]
    travelled = np.array([m.position_m[0] for m in msgs])
    np.testing.assert_allclose(travelled[1:] / (0.6 * np.array([m.t_s for m in msgs[1:]])), odom.scale,
                               rtol=1e-12)  # the same factor all along the traverse
    assert msgs[-1].linear_velocity_mps == pytest.approx(0.6 * odom.scale, rel=1e-12)
    scales = np.array([OdometrySimulator(cfg, np.random.default_rng(s)).scale for s in range(3000)])
    assert scales.mean() == pytest.approx(1.0, abs=0.003)
    assert scales.std() == pytest.approx(0.03, rel=0.10)


def test_encoder_noise_statistics():
    cfg = OdometryConfig(encoder_noise_frac=0.02, scale_error_std_frac=0.0, effective_track_m=0.5)
    odom = OdometrySimulator(cfg, np.random.default_rng(7))
    msgs = [odom.update(0.05 * i, 1.0, 1.0) for i in range(10_000)]
    v = np.array([m.linear_velocity_mps for m in msgs])
    w = np.array([m.angular_velocity_radps for m in msgs])
    assert v.mean() == pytest.approx(1.0, abs=0.001)
    assert v.std() == pytest.approx(0.02 / np.sqrt(2), rel=0.05)
    assert w.std() == pytest.approx(0.02 * np.sqrt(2) / 0.5, rel=0.05)
    assert abs(lag1_autocorrelation(v)) < 0.05
    stopped = OdometrySimulator(cfg, np.random.default_rng(7)).update(0.0, 0.0, 0.0)
    assert stopped.linear_velocity_mps == 0.0 and stopped.angular_velocity_radps == 0.0


def test_odometry_reproducible_and_rejects_time_going_back():
    cfg = OdometryConfig(effective_track_m=0.5)
    runs = []
    for seed in (3, 3, 4):
        odom = OdometrySimulator(cfg, np.random.default_rng(seed))
        runs.append(np.array([odom.update(0.05 * i, 0.5, 0.6).position_m for i in range(100)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])
    with pytest.raises(ValueError, match="backwards"):
        odom.update(0.0, 0.5, 0.5)


# ------------------------------------------------------------------------------------------------
# Accelerometer
# ------------------------------------------------------------------------------------------------


def test_accelerometer_noise_and_constant_bias():
    cfg = ImuConfig(noise_std_mps2=0.05, bias_std_mps2=0.1)
    imu = Accelerometer(cfg, np.random.default_rng(12))
    truth = np.array([0.3, -0.2, 9.81])
    samples = np.array([imu.sample(0.02 * i, truth).linear_acceleration_mps2 for i in range(20_000)])
    np.testing.assert_array_equal(truth, [0.3, -0.2, 9.81])  # input untouched
    residual = samples - truth
    np.testing.assert_allclose(residual.std(axis=0), cfg.noise_std_mps2, rtol=0.05)
    tol = 5 * cfg.noise_std_mps2 / np.sqrt(10_000)
    np.testing.assert_allclose(residual[:10_000].mean(axis=0), imu.bias_mps2, atol=tol)  # constant bias
    np.testing.assert_allclose(residual[10_000:].mean(axis=0), imu.bias_mps2, atol=tol)
    assert np.all(np.abs(imu.bias_mps2) > 0)
    biases = np.array([Accelerometer(cfg, np.random.default_rng(s)).bias_mps2 for s in range(2000)])
    np.testing.assert_allclose(biases.std(axis=0), cfg.bias_std_mps2, rtol=0.10)
    np.testing.assert_allclose(biases.mean(axis=0), 0.0, atol=5 * cfg.bias_std_mps2 / np.sqrt(2000))


def test_accelerometer_reproducible_and_validates_shape():
    cfg = ImuConfig()
    a = Accelerometer(cfg, np.random.default_rng(1)).sample(0.0, [0.0, 0.0, 9.81])
    b = Accelerometer(cfg, np.random.default_rng(1)).sample(0.0, [0.0, 0.0, 9.81])
    np.testing.assert_array_equal(a.linear_acceleration_mps2, b.linear_acceleration_mps2)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        Accelerometer(cfg, np.random.default_rng(1)).sample(0.0, [0.0, 9.81])
