"""GPS weighting (thesis eqs 48-50)."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from arcticnav.localization.gps import GpsOffsetFilter, fix_covariance, gps_log_likelihood, usable
from arcticnav.localization.particle_filter import normalize_log_weights, systematic_resample
from arcticnav.types import GpsFix


def _fix(position, hdop=1.2, vdop=1.9, status=0):
    return GpsFix(0.0, 0.0, 0.0, 0.0, np.asarray(position, dtype=float), np.eye(3), hdop, vdop, status)


def test_covariance_is_sigma_times_dop_squared():
    cov = fix_covariance(_fix([0, 0, 0], 1.5, 2.0), 10.0)
    np.testing.assert_allclose(np.diag(cov), [225.0, 225.0, 400.0])  # (sigma*HDOP)^2, not HDOP^2


def test_log_likelihood_is_the_gaussian_of_eq_48():
    rng = np.random.default_rng(0)
    fix = _fix([3.0, -2.0, 1.0])
    positions = rng.normal(0, 5, (10, 3))
    ll = gps_log_likelihood(positions, fix, sigma_rated_m=10.0)
    expected = multivariate_normal(fix.position_enu_m, fix_covariance(fix, 10.0)).logpdf(positions)
    np.testing.assert_allclose(ll, expected, rtol=1e-12)


@pytest.mark.parametrize(
    "fix",
    [_fix([np.nan, 0, 0]), _fix([0, 0, 0], hdop=0.0), _fix([0, 0, 0], vdop=np.nan), _fix([0, 0, 0], status=-1)],
)
def test_unusable_fixes_are_skipped(fix):
    assert not usable(fix)
    assert gps_log_likelihood(np.zeros((3, 3)), fix, sigma_rated_m=10.0) is None


def test_gps_weighting_pulls_a_biased_particle_set_toward_the_fix():
    rng = np.random.default_rng(1)
    particles = rng.normal([8.0, -6.0, 0.0], 3.0, (2000, 3))  # biased 10 m from the truth at 0
    log_w = np.zeros(len(particles))
    for _ in range(5):  # five fixes at the truth, 10 m rated
        fix = _fix(rng.normal(0, 1.0, 3), hdop=1.0, vdop=1.0)
        log_w += gps_log_likelihood(particles, fix, sigma_rated_m=10.0)
    w = normalize_log_weights(log_w)
    before = np.linalg.norm(particles.mean(axis=0)[:2])
    after = np.linalg.norm((w @ particles)[:2])
    resampled = particles[systematic_resample(w, rng)]
    assert after < 0.85 * before
    assert np.linalg.norm(resampled.mean(axis=0)[:2]) < 0.85 * before
    # the posterior mean of a Gaussian prior (3 m) and 5 fixes (10 m): shrink factor 9 / (9 + 100/5)
    assert after == pytest.approx(before * 20 / 29, rel=0.1)


def test_offset_filter_averages_white_gps_and_removes_a_heading_error():
    """An estimated frame off by 3.6 m and 2 degrees is pulled onto the truth by noisy 1 Hz fixes."""
    rng = np.random.default_rng(2)
    kf = GpsOffsetFilter(np.eye(3) * 9.0, np.radians(3.0), drift_frac=0.02, drift_min_m=0.0,
                         yaw_drift_rad_per_m=0.002)
    truth = np.zeros(3)
    est = truth + np.array([3.0, -2.0, 0.0])
    heading_error = np.radians(2.0)
    for _ in range(300):
        step_true = np.array([0.6, 0.0, 0.0])
        c, s = np.cos(heading_error), np.sin(heading_error)
        step_est = np.array([c * 0.6, s * 0.6, 0.0])
        truth, est = truth + step_true, est + step_est
        kf.predict(step_est, 1.0)
        assert kf.update(_fix(truth + rng.normal(0, 2.0, 3), hdop=0.2, vdop=0.2), est, np.zeros((3, 3)))
        shift, turn = kf.take_correction()
        est = est + shift  # (the turn's pivot is the estimate itself)
        heading_error += turn
    assert abs(np.degrees(heading_error)) < 0.5
    assert np.linalg.norm((est - truth)[:2]) < 1.0
    assert np.sqrt(np.trace(kf.position_cov_m2[:2, :2])) < 1.0
    assert not kf.update(_fix([np.nan, 0, 0]), est, np.zeros((3, 3)))
