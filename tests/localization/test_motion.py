"""Motion model (thesis eqs 35-38), odometry/command increments and the accelerometer terms."""

import numpy as np
import pytest

from arcticnav.geometry import quat_from_euler, quat_to_euler
from arcticnav.localization.motion import (
    MotionIncrement,
    MotionNoise,
    attitude_from_gravity,
    command_increment,
    gravity_log_likelihood,
    gravity_proposal,
    odometry_increment,
    quat_from_euler_batch,
    sample_motion,
)
from arcticnav.types import Odometry, VelocityCommand

QUIET = MotionNoise(0.0, 0.0, 0.0, 0.0, 0.0)


def _odometry_arc(speed: float, yaw_rate: float, steps: int, dt: float = 0.05) -> list[Odometry]:
    out, x, y, yaw = [], 0.0, 0.0, 0.3
    for k in range(steps + 1):
        if k:
            mid = yaw + 0.5 * yaw_rate * dt
            chord = speed * dt * np.sinc(0.5 * yaw_rate * dt / np.pi)
            x, y, yaw = x + chord * np.cos(mid), y + chord * np.sin(mid), yaw + yaw_rate * dt
        out.append(Odometry(k * dt, np.array([x, y, 0.0]), quat_from_euler(0, 0, yaw), speed, yaw_rate))
    return out


def test_noise_free_motion_moves_along_the_heading_and_turns():
    q0 = quat_from_euler(0.0, 0.0, 0.5)[None]
    p, q = sample_motion(np.zeros((1, 3)), q0, MotionIncrement(2.0, 0.2, 1.0), QUIET, np.random.default_rng(0))
    # midpoint heading 0.6 rad
    np.testing.assert_allclose(p[0], [2 * np.cos(0.6), 2 * np.sin(0.6), 0.0], atol=1e-12)
    np.testing.assert_allclose(quat_to_euler(q[0]), [0.0, 0.0, 0.7], atol=1e-12)
    assert np.isclose(np.linalg.norm(q[0]), 1.0)


def test_motion_follows_pitch_uphill():
    q0 = quat_from_euler(0.0, -0.2, 0.0)[None]  # nose up (REP 103: negative pitch)
    p, _ = sample_motion(np.zeros((1, 3)), q0, MotionIncrement(1.0, 0.0, 1.0), QUIET, np.random.default_rng(0))
    np.testing.assert_allclose(p[0], [np.cos(0.2), 0.0, np.sin(0.2)], atol=1e-12)


def test_motion_noise_has_the_configured_spread():
    n = 20000
    noise = MotionNoise(sigma_v_mps=0.1, sigma_v_frac=0.0, sigma_w_radps=0.05, sigma_position_m=0.0,
                        sigma_attitude_rad=0.0)
    q0 = np.tile(quat_from_euler(0, 0, 0), (n, 1))
    p, q = sample_motion(np.zeros((n, 3)), q0, MotionIncrement(1.0, 0.0, 2.0), noise, np.random.default_rng(1))
    assert np.std(p[:, 0]) == pytest.approx(0.2, rel=0.05)  # sigma_v * dt
    assert np.std(quat_to_euler(q)[:, 2]) == pytest.approx(0.1, rel=0.05)  # sigma_w * dt
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)


def test_scale_factor_scales_the_distance_and_inputs_are_not_mutated():
    p0 = np.zeros((2, 3))
    q0 = np.tile(quat_from_euler(0, 0, 0), (2, 1))
    p, _ = sample_motion(p0, q0, MotionIncrement(1.0, 0.0, 1.0), QUIET, np.random.default_rng(0),
                         odometry_scale=np.array([1.0, 1.1]))
    np.testing.assert_allclose(p[:, 0], [1.0, 1.1])
    assert np.all(p0 == 0)


def test_odometry_increment_recovers_an_arc_and_skips_nan():
    odo = _odometry_arc(0.6, 0.2, 40)
    odo.insert(5, Odometry(0.26, np.array([np.nan, 0, 0]), quat_from_euler(0, 0, 0), 0.0, 0.0))
    inc = odometry_increment(None, odo)
    assert inc.yaw_change_rad == pytest.approx(0.2 * 2.0, abs=1e-9)
    # chord-sum of a 1.2 m arc of curvature 1/3: within a millimetre of the arc length
    assert inc.distance_m == pytest.approx(1.2, abs=1e-3)
    assert inc.dt_s == pytest.approx(2.0)
    assert odometry_increment(None, odo[:1]) is None
    chained = odometry_increment(odo[0], odo[1:2])
    assert chained.distance_m == pytest.approx(0.03, abs=1e-6)


def test_command_increment_integrates_piecewise_constant_commands():
    cmds = [VelocityCommand(0.0, 0.5, 0.1), VelocityCommand(1.0, 1.0, -0.1)]
    inc = command_increment(None, cmds, 3.0)
    assert inc.distance_m == pytest.approx(0.5 + 2.0)
    assert inc.yaw_change_rad == pytest.approx(0.1 - 0.2)
    assert command_increment(None, [], 1.0) is None


def test_attitude_from_gravity_round_trip():
    for roll, pitch in [(0.1, -0.2), (-0.3, 0.05), (0.0, 0.0)]:
        q = quat_from_euler(roll, pitch, 1.0)
        w, x, y, z = q
        up = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
        r, p = attitude_from_gravity(9.81 * up)
        assert (r, p) == pytest.approx((roll, pitch), abs=1e-9)


def test_gravity_terms_prefer_the_true_attitude():
    truth = quat_from_euler(0.05, -0.08, 0.3)
    w, x, y, z = truth
    f = 9.81 * np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    offsets = np.radians(np.array([0.0, 1.0, 3.0, 10.0]))
    qs = quat_from_euler_batch(0.05 + offsets, -0.08 + 0 * offsets, 0.3 + 0 * offsets)
    ll = gravity_log_likelihood(qs, f, sigma_mps2=0.1)
    assert np.all(np.diff(ll) < 0)
    rng = np.random.default_rng(0)
    q_new, lw = gravity_proposal(qs, f, rng, sigma_prior_rad=0.05, sigma_mps2=0.1)
    err_before = np.abs(quat_to_euler(qs)[:, 0] - 0.05)
    err_after = np.abs(quat_to_euler(q_new)[:, 0] - 0.05)
    assert err_after[-1] < 0.25 * err_before[-1]  # pulled toward gravity (gain 0.96)
    np.testing.assert_allclose(quat_to_euler(q_new)[:, 2], 0.3, atol=1e-9)  # yaw untouched
    assert np.all(np.diff(lw) < 0)
    with pytest.raises(ValueError):
        gravity_proposal(qs, np.array([np.nan, 0, 9.8]), rng, sigma_prior_rad=0.01, sigma_mps2=0.1)
