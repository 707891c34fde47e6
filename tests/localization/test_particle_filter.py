"""The FastSLAM particle filter (thesis Algorithm 1) on synthetic traverses with known truth."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from arcticnav.config import LocalizationConfig
from arcticnav.geometry import quat_from_euler, quat_to_euler, quat_to_matrix
from arcticnav.localization import effective_sample_size, fit_initial_state, localize, systematic_resample
from arcticnav.localization.particle_filter import normalize_log_weights, tempering_exponent
from arcticnav.types import CameraModel, Frame, GpsFix, ImuSample, Odometry, Pose
from arcticnav.vision.features import Features

CAMERA = CameraModel.from_fovy(640, 480, 45.0)
#: base_link -> camera_optical: 0.3 m ahead, 0.24 m up, pitched 10 degrees down (the simulator's mount)
CAMERA_IN_BASE = Pose(
    np.array([0.3, 0.0, 0.24]),
    np.array([0.4545194776720437, -0.541675220419702, 0.541675220419702, -0.4545194776720437]),
)
BASE_HEIGHT_M = 0.16
G = 9.80665


# --------------------------------------------------------------------------------------------------
# A synthetic traverse: known 3-D points seen by a camera on a rover driving over flat ground
# --------------------------------------------------------------------------------------------------


def _observe(points, desc, pose, rng, pixel_sigma_px):
    r_wb = quat_to_matrix(pose.orientation_wxyz)
    r_wc = r_wb @ quat_to_matrix(CAMERA_IN_BASE.orientation_wxyz)
    cam = pose.position_m + r_wb @ CAMERA_IN_BASE.position_m
    pc = (points - cam) @ r_wc
    front = pc[:, 2] > 0.5
    z = np.where(front, pc[:, 2], 1.0)
    u = CAMERA.fx_px * pc[:, 0] / z + CAMERA.cx_px
    v = CAMERA.fy_px * pc[:, 1] / z + CAMERA.cy_px
    ok = front & (u > 2) & (u < CAMERA.width_px - 3) & (v > 2) & (v < CAMERA.height_px - 3)
    uv = np.column_stack([u[ok], v[ok]]) + pixel_sigma_px * rng.standard_normal((ok.sum(), 2))
    return Features(uv, desc[ok], cv2.NORM_L2)


def synthetic_traverse(rng, *, duration_s=12.0, speed_mps=0.6, yaw_rate_radps=0.0, gps_sigma_m=0.0,
                       pixel_sigma_px=0.0, odometry_noise_frac=0.0, pitch_amplitude_rad=0.0):
    """(frames, features, true poses, points): 5 Hz camera, 20 Hz odometry and IMU, 1 Hz GPS."""
    dt = 0.05
    length = speed_mps * duration_s
    ground = np.column_stack([rng.uniform(-2, length + 30, 900), rng.uniform(-10, 10, 900), np.zeros(900)])
    az = rng.uniform(-0.6, 0.6, 100)
    far = np.column_stack([2000 * np.cos(az), 2000 * np.sin(az), rng.uniform(20, 300, 100)])
    points = np.vstack([ground, far])
    desc = rng.random((len(points), 128)).astype(np.float32)
    desc = (512.0 * desc / np.linalg.norm(desc, axis=1, keepdims=True)).astype(np.float32)
    x = y = yaw = ox = oy = oyaw = 0.0
    frames, feats, poses, odo, gps, imu = [], [], [], [], [], []
    for k in range(round(duration_s / dt) + 1):
        t = k * dt
        if k:
            mid = yaw + 0.5 * yaw_rate_radps * dt
            x, y, yaw = x + speed_mps * dt * np.cos(mid), y + speed_mps * dt * np.sin(mid), yaw + yaw_rate_radps * dt
            step = speed_mps * dt * (1 + odometry_noise_frac * rng.standard_normal())
            omid = oyaw + 0.5 * yaw_rate_radps * dt
            ox, oy, oyaw = ox + step * np.cos(omid), oy + step * np.sin(omid), oyaw + yaw_rate_radps * dt
        pitch = pitch_amplitude_rad * np.sin(2 * np.pi * t / 10.0)
        q_true = quat_from_euler(0.0, pitch, yaw)
        odo.append(Odometry(t, np.array([ox, oy, 0.0]), quat_from_euler(0, 0, oyaw), speed_mps, yaw_rate_radps))
        imu.append(ImuSample(t, G * quat_to_matrix(q_true)[2, :]))
        if k % 20 == 0:
            pos = np.array([x, y, BASE_HEIGHT_M]) + gps_sigma_m * rng.standard_normal(3)
            gps.append(GpsFix(t, 0.0, 0.0, 0.0, pos, np.eye(3), 1.0, 1.0))
        if k % 4 == 0:
            pose = Pose(np.array([x, y, BASE_HEIGHT_M]), q_true)
            frames.append(Frame(len(frames), t, np.zeros((8, 8, 3), np.uint8), CAMERA, CAMERA_IN_BASE, gps, odo, imu))
            feats.append(_observe(points, desc, pose, rng, pixel_sigma_px))
            poses.append(pose)
            odo, gps, imu = [], [], []
    return frames, feats, poses, points


def _run(frames, feats, config, seed=0):
    lut = {f.index: fe for f, fe in zip(frames, feats)}
    return localize(frames, config, rng=np.random.default_rng(seed), features_of=lambda f: lut.get(f.index))


KNOWN_START = {"initial_yaw_deg": 0.0, "initial_yaw_sigma_deg": 1e-3,
               "initial_position_enu_m": (0.0, 0.0, BASE_HEIGHT_M), "initial_position_sigma_m": 1e-4}
NOISELESS = {"initial_roll_pitch_sigma_deg": 0.0, "sigma_v_mps": 0.0, "sigma_v_frac": 0.0, "sigma_w_radps": 0.0,
             "sigma_position_m": 0.0, "sigma_attitude_rad": 0.0, "odometry_scale_sigma_frac": 0.0,
             "odometry_scale_walk_frac": 0.0, "sigma_w_frac": 0.0, "drift_sigma_m_per_sqrt_m": 0.0,
             "drift_sigma_min_m": 0.0, "drift_yaw_sigma_rad_per_sqrt_m": 0.0}


# --------------------------------------------------------------------------------------------------
# Weights and resampling
# --------------------------------------------------------------------------------------------------


def test_systematic_resampling_gives_the_expected_counts():
    rng = np.random.default_rng(0)
    w = rng.random(50) ** 3
    w /= w.sum()
    n = len(w)
    total = np.zeros(n)
    for _ in range(2000):
        counts = np.bincount(systematic_resample(w, rng), minlength=n)
        assert np.all(counts >= np.floor(n * w) - 1e-9) and np.all(counts <= np.ceil(n * w) + 1e-9)
        total += counts
    np.testing.assert_allclose(total / 2000, n * w, atol=0.05)
    with pytest.raises(ValueError):
        systematic_resample(np.array([np.nan, 1.0]), rng)


def test_effective_sample_size_and_log_weights():
    assert effective_sample_size(np.full(10, 0.1)) == pytest.approx(10)
    assert effective_sample_size(np.eye(10)[3]) == pytest.approx(1)
    w = normalize_log_weights(np.array([-1e6, -1e6 + np.log(3.0), np.nan]))
    np.testing.assert_allclose(w, [0.25, 0.75, 0.0])
    np.testing.assert_allclose(normalize_log_weights(np.full(4, -np.inf)), 0.25)


def test_tempering_keeps_the_requested_ess():
    rng = np.random.default_rng(2)
    log_lik = 200.0 * rng.standard_normal(100)  # far too peaked: ESS ~ 1 untempered
    assert effective_sample_size(normalize_log_weights(log_lik)) < 2
    b = tempering_exponent(np.zeros(100), log_lik, max_exponent=1.0, min_ess=50.0)
    assert 0 < b < 0.05
    assert effective_sample_size(normalize_log_weights(b * log_lik)) == pytest.approx(50.0, rel=0.02)
    assert tempering_exponent(np.zeros(100), 1e-3 * log_lik, max_exponent=1.0, min_ess=50.0) == 1.0


def test_initial_heading_from_gps_versus_odometry():
    rng = np.random.default_rng(4)
    psi, start = 0.7, np.array([20.0, -5.0])
    odo, fixes = [], []
    for k in range(241):  # 72 m straight along odometry x, fixes every second
        t = 0.5 * k
        o = np.array([0.6 * t, 0.0])
        odo.append(Odometry(t, np.array([o[0], o[1], 0.0]), quat_from_euler(0, 0, 0), 0.6, 0.0))
        if k % 2 == 0:
            w = start + np.array([[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]]) @ o
            fixes.append(GpsFix(t, 0, 0, 0, np.array([*(w + rng.normal(0, 3.0, 2)), 1.0]), np.eye(3), 1.0, 1.0))
    state = fit_initial_state(odo, fixes, 0.0, sigma_rated_m=3.0)
    assert abs(state.yaw_rad - psi) < 3 * state.yaw_sigma_rad
    assert state.yaw_sigma_rad < np.radians(2.0)
    assert np.linalg.norm(state.position_m[:2] - start) < 3 * np.sqrt(state.position_cov_m2[0, 0]) + 0.1


# --------------------------------------------------------------------------------------------------
# The filter
# --------------------------------------------------------------------------------------------------


def test_perfect_odometry_and_no_noise_reproduce_the_true_path():
    frames, feats, poses, points = synthetic_traverse(np.random.default_rng(1), duration_s=10.0, yaw_rate_radps=0.05)
    cfg = LocalizationConfig(particles=10, accelerometer=False, **KNOWN_START, **NOISELESS)
    result = _run(frames, feats, cfg)
    truth = np.array([p.position_m for p in poses])
    assert len(result.trajectory) == len(frames)
    np.testing.assert_allclose(result.trajectory.position_m, truth, atol=0.01)
    yaw_err = quat_to_euler(result.trajectory.orientation_wxyz)[:, 2] - quat_to_euler(np.array([p.orientation_wxyz for p in poses]))[:, 2]
    assert np.max(np.abs(yaw_err)) < np.radians(0.05)
    d = result.diagnostics
    assert np.median(d["associated"][5:]) > 50  # landmarks are tracked from frame to frame
    # exported landmarks lie on the true points
    lm = result.landmarks
    assert len(lm) > 50
    nearest = np.min(np.linalg.norm(lm.position_m[:, None] - points[None, :900], axis=2), axis=1)
    near = lm.initial_range_m < 10
    assert np.median(nearest[near]) < 0.03
    assert np.all(np.isfinite(lm.covariance_m2))


def test_archive_sink_takes_the_culled_landmarks_and_keeps_none():
    """With an ``archive_sink`` the filter hands every culled landmark over and keeps none (flat memory);
    sink batches plus the still-active landmarks equal the in-memory archive of the same run."""
    from arcticnav.localization.particle_filter import ParticleFilter

    frames, feats, poses, _ = synthetic_traverse(np.random.default_rng(1), duration_s=10.0, yaw_rate_radps=0.3)
    cfg = LocalizationConfig(particles=10, accelerometer=False, **KNOWN_START, **NOISELESS)

    def run(sink):
        pf = ParticleFilter(cfg, CAMERA, CAMERA_IN_BASE, rng=np.random.default_rng(0),
                            initial_position_m=poses[0].position_m, initial_position_cov_m2=np.eye(3) * 1e-8,
                            initial_orientation_wxyz=poses[0].orientation_wxyz, initial_attitude_sigma_rad=np.zeros(3),
                            t0_s=frames[0].t_s, archive_sink=sink)
        for frame, fe in zip(frames, feats):
            pf.step(frame, fe)
        return pf

    kept = run(None)
    batches = []
    streamed = run(batches.append)
    assert kept.archived_count > 20 and streamed.archived_count == kept.archived_count  # the turn culls
    assert streamed._archive == [] and sum(len(b) for b in batches) == streamed.archived_count
    ids = np.concatenate([b.ids for b in batches] + [streamed.landmark_map().ids])
    full = kept.landmark_map()
    np.testing.assert_array_equal(ids, full.ids)
    np.testing.assert_allclose(np.concatenate([b.position_m for b in batches] + [streamed.landmark_map().position_m]),
                               full.position_m)


def test_vision_and_accelerometer_track_pitch_over_hummocks():
    rng = np.random.default_rng(2)
    frames, feats, poses, _ = synthetic_traverse(rng, duration_s=12.0, pixel_sigma_px=0.5, odometry_noise_frac=0.05,
                                                 pitch_amplitude_rad=np.radians(5.0))
    cfg = LocalizationConfig(particles=40, **KNOWN_START)
    result = _run(frames, feats, cfg)
    err = quat_to_euler(result.trajectory.orientation_wxyz) - quat_to_euler(np.array([p.orientation_wxyz for p in poses]))
    assert np.degrees(np.median(np.abs(err[:, 1]))) < 1.0
    assert np.degrees(np.median(np.abs(err[:, 0]))) < 1.0
    pos_err = np.linalg.norm(result.trajectory.position_m - np.array([p.position_m for p in poses]), axis=1)
    assert pos_err.max() < 0.3


def test_bad_input_never_yields_a_nan_pose():
    rng = np.random.default_rng(3)
    frames, feats, _, _ = synthetic_traverse(rng, duration_s=8.0, gps_sigma_m=1.0)
    bad_fixes = [
        GpsFix(0.1, 0, 0, 0, np.array([np.nan, np.nan, np.nan]), np.eye(3), 1.0, 1.0, status=-1),
        GpsFix(0.2, 0, 0, 0, np.array([1.0, 2.0, 3.0]), np.eye(3), 0.0, 0.0),  # zero DOP
        GpsFix(0.3, 0, 0, 0, np.array([1.0, np.nan, 3.0]), np.eye(3), 1.0, 1.0),
    ]
    broken = []
    for i, (f, fe) in enumerate(zip(frames, feats)):
        if i in (10, 11, 12):  # missing frames: dropped from the stream
            continue
        gps = list(f.gps) + (bad_fixes if i % 5 == 0 else [])
        odo = [] if i in (20, 21) else f.odometry  # odometry gap
        imu = list(f.imu) + [ImuSample(f.t_s, np.array([np.nan, 0.0, 9.8]))]
        image = np.zeros((480, 640, 3), np.uint8)  # black frame: no features at all
        broken.append((replace(f, gps=gps, odometry=odo, imu=imu, image=image), fe if i % 7 else None))
    lut = {f.index: fe for f, fe in broken}
    cfg = LocalizationConfig(particles=20, initial_yaw_deg=0.0)
    result = localize([f for f, _ in broken], cfg, rng=np.random.default_rng(0), features_of=lambda f: lut[f.index])
    traj = result.trajectory
    assert len(traj) == len(broken)
    for name in ("position_m", "orientation_wxyz", "position_cov_m2", "attitude_cov_rad2"):
        assert np.all(np.isfinite(getattr(traj, name))), name
    # the real front end on black images: no features, no NaN
    black = localize([f for f, _ in broken[:6]], cfg, rng=np.random.default_rng(0))
    assert np.all(np.isfinite(black.trajectory.position_m))
    assert np.all(black.diagnostics["features"] == 0)


def test_gps_corrects_a_wrong_start_and_the_spread_covers_the_error():
    rng = np.random.default_rng(5)
    frames, feats, poses, _ = synthetic_traverse(rng, duration_s=30.0, gps_sigma_m=2.0, pixel_sigma_px=0.5,
                                                 odometry_noise_frac=0.05)
    cfg = LocalizationConfig(particles=60, initial_yaw_deg=0.0, initial_yaw_sigma_deg=1.0,
                             initial_position_enu_m=(4.0, -4.0, BASE_HEIGHT_M), initial_position_sigma_m=3.0,
                             gps_sigma_rated_m=2.0)
    result = _run(frames, feats, cfg)
    err = result.trajectory.position_m - np.array([p.position_m for p in poses])
    e_h = np.linalg.norm(err[:, :2], axis=1)
    assert e_h[0] > 1.0  # one 2 m fix cannot undo a 5.7 m error
    assert np.mean(e_h[-50:]) < 1.0
    # the particle spread is an honest uncertainty: the truth lies inside its 95 % ellipse most of the time
    cov = result.trajectory.position_cov_m2[:, :2, :2]
    m2 = np.einsum("ni,nij,nj->n", err[:, :2], np.linalg.inv(cov), err[:, :2])
    assert np.mean(m2 < 5.991) > 0.7


def test_thesis_gps_weighting_in_the_filter_pulls_toward_the_fixes():
    """gps_fusion='weight' (eqs 48-50 on every particle), camera blind: the GPS alone corrects the start."""
    rng = np.random.default_rng(6)
    frames, _, poses, _ = synthetic_traverse(rng, duration_s=30.0, gps_sigma_m=2.0, odometry_noise_frac=0.02)
    cfg = LocalizationConfig(particles=200, gps_fusion="weight", initial_yaw_deg=0.0, initial_yaw_sigma_deg=0.5,
                             initial_position_enu_m=(4.0, -4.0, BASE_HEIGHT_M), initial_position_sigma_m=3.0,
                             gps_sigma_rated_m=2.0)
    result = _run(frames, [None] * len(frames), cfg)
    e_h = np.linalg.norm(result.trajectory.position_m[:, :2] - np.array([p.position_m for p in poses])[:, :2], axis=1)
    # from a 5.7 m start error to well under half of it (selection alone cannot move the set further:
    # with no motion noise to speak of the particle set impoverishes, the thesis method's weak point)
    assert np.mean(e_h[-50:]) < 0.5 * np.hypot(4.0, 4.0)


def test_exported_landmarks_carry_the_frame_offset_uncertainty():
    """A landmark's world position inherits the GPS-fixed frame's error: its exported covariance must be
    at least the shared offset filter's (here ~(2 m)^2 / 30 fixes), not only its EKF's centimetres."""
    rng = np.random.default_rng(7)
    frames, feats, _poses, _ = synthetic_traverse(rng, duration_s=30.0, gps_sigma_m=2.0, pixel_sigma_px=0.5)
    cfg = LocalizationConfig(particles=30, initial_yaw_deg=0.0, initial_yaw_sigma_deg=1.0, gps_sigma_rated_m=2.0)
    result = _run(frames, feats, cfg)
    lm = result.landmarks
    assert len(lm) > 20
    horizontal_var = lm.covariance_m2[:, 0, 0] + lm.covariance_m2[:, 1, 1]
    assert np.min(horizontal_var) > 2 * (2.0**2 / 30) * 0.5
    # and the filter's own position covariance at the end is of the same order (one shared offset)
    assert np.min(horizontal_var) > 0.5 * np.trace(result.trajectory.position_cov_m2[-1][:2, :2]) * 0.5
