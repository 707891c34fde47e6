"""Localization baselines on constructed sensor streams whose true trajectory is known."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from arcticnav.geometry import quat_from_euler, quat_to_euler
from arcticnav.localization.baselines import (
    GRAVITY_MPS2,
    EkfOptions,
    accel_model,
    dead_reckoning,
    ekf,
    ekf_motion,
    gps_only,
    initial_pose,
    procrustes_yaw,
)
from arcticnav.localization.motion import attitude_from_gravity
from arcticnav.types import CameraModel, Frame, GpsFix, ImuSample, Odometry, Pose

CAMERA = CameraModel(8, 6, 5.0, 5.0, 3.5, 2.5)
MOUNT = Pose(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
NO_IMAGE = np.zeros((6, 8, 3), dtype=np.uint8)


def synthetic_frames(
    *,
    duration_s: float = 120.0,
    speed_mps: float = 1.0,
    yaw_rate_radps=lambda t: 0.0,
    yaw0_rad: float = 0.7,
    start_xy_m=(100.0, -50.0),
    roll_rad: float = 0.0,
    gps_sigma_m: float = 10.0,
    odom_yaw_offset_rad: float = -0.7,
    odom_scale: float = 1.0,
    rng: np.random.Generator | None = None,
    gps_from_s: float = 0.0,
    outlier_at_s: float | None = None,
    camera_hz: float = 2.0,
) -> tuple[list[Frame], np.ndarray, np.ndarray, np.ndarray]:
    """A planar drive (z = 0, constant roll, pitch 0) with perfect or scaled odometry, noisy GPS, IMU.

    The odometry frame is rotated by ``odom_yaw_offset_rad`` from the world (its yaw starts at
    ``yaw0 + offset``) and starts at the origin, as a real robot's odom frame does.
    Returns (frames, frame times, true xy at frame times, true yaw at frame times).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    dt = 0.002
    steps = round(duration_s / dt)
    x, y = start_xy_m
    yaw = yaw0_rad
    ox, oy, oyaw = 0.0, 0.0, yaw0_rad + odom_yaw_offset_rad
    pending: dict[str, list] = {"gps": [], "odom": [], "imu": []}
    frames: list[Frame] = []
    t_frames, xy_frames, yaw_frames = [], [], []
    f_body = np.array([0.0, GRAVITY_MPS2 * np.sin(roll_rad), GRAVITY_MPS2 * np.cos(roll_rad)])
    for k in range(steps + 1):
        t = k * dt
        w = float(yaw_rate_radps(t))
        if k % 50 == 0:  # odometry 20 Hz
            pending["odom"].append(
                Odometry(t, np.array([ox, oy, 0.0]), quat_from_euler(0.0, 0.0, oyaw), odom_scale * speed_mps, w)
            )
        if k % 20 == 0:  # accelerometer 50 Hz, with the centripetal term
            pending["imu"].append(ImuSample(t, f_body + np.array([0.0, speed_mps * w, 0.0])))
        if k % 500 == 0 and t >= gps_from_s:  # GPS 1 Hz
            err = rng.normal(0.0, gps_sigma_m, 3) * np.array([1.0, 1.0, 1.6])
            if outlier_at_s is not None and abs(t - outlier_at_s) < 1e-9:
                err = np.array([500.0, 500.0, 0.0])
            s = gps_sigma_m
            pending["gps"].append(
                GpsFix(t, 0.0, 0.0, 0.0, np.array([x, y, 0.0]) + err, np.diag([s**2, s**2, (1.6 * s) ** 2]), 1.0, 1.6)
            )
        if k % round(1.0 / (camera_hz * dt)) == 0:
            frames.append(
                Frame(len(frames), t, NO_IMAGE, CAMERA, MOUNT, gps=pending["gps"], odometry=pending["odom"],
                      imu=pending["imu"])
            )
            pending = {"gps": [], "odom": [], "imu": []}
            t_frames.append(t)
            xy_frames.append((x, y))
            yaw_frames.append(yaw)
        x += speed_mps * np.cos(yaw) * dt
        y += speed_mps * np.sin(yaw) * dt
        yaw += w * dt
        ox += odom_scale * speed_mps * np.cos(oyaw) * dt
        oy += odom_scale * speed_mps * np.sin(oyaw) * dt
        oyaw += w * dt
    return frames, np.array(t_frames), np.array(xy_frames), np.array(yaw_frames)


@pytest.fixture(scope="module")
def straight() -> tuple:
    return synthetic_frames(duration_s=120.0, roll_rad=np.radians(5.0), rng=np.random.default_rng(1))


@pytest.fixture(scope="module")
def turning() -> tuple:
    """S-curves: yaw rate 0.1 rad/s switching sign every 30 s."""
    return synthetic_frames(
        duration_s=240.0, yaw_rate_radps=lambda t: 0.1 * np.sign(np.sin(np.pi * t / 30.0)),
        rng=np.random.default_rng(2),
    )


def horizontal_errors(traj, xy: np.ndarray) -> np.ndarray:
    return np.linalg.norm(traj.position_m[:, :2] - xy, axis=1)


# ------------------------------------------------------------------------------------------- helpers


def test_attitude_from_gravity_recovers_roll_and_pitch() -> None:
    roll, pitch = np.radians(7.0), np.radians(-4.0)
    f = np.array([-GRAVITY_MPS2 * np.sin(pitch), GRAVITY_MPS2 * np.cos(pitch) * np.sin(roll),
                  GRAVITY_MPS2 * np.cos(pitch) * np.cos(roll)])
    assert np.allclose(attitude_from_gravity(f), (roll, pitch), atol=1e-12)


def test_accel_model_is_gravity_in_body_frame_at_rest() -> None:
    state = np.zeros(12)
    state[3:6] = (np.radians(7.0), np.radians(-4.0), 1.0)
    assert np.allclose(attitude_from_gravity(accel_model(state)), state[3:5], atol=1e-12)
    state[6], state[11] = 1.0, 0.2  # forward 1 m/s turning left 0.2 rad/s: centripetal +0.2 m/s^2 on y
    assert accel_model(state)[1] - accel_model(np.where(np.arange(12) >= 6, 0.0, state))[1] == pytest.approx(0.2)


def test_procrustes_yaw_recovers_a_rotation() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(-20, 20, (30, 2))
    theta = 1.1
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    b = a @ rot.T + np.array([5.0, -3.0]) + rng.normal(0, 0.1, (30, 2))
    est, sigma = procrustes_yaw(a, b)
    assert est == pytest.approx(theta, abs=0.01)
    assert 0.0 < sigma < 0.01
    assert procrustes_yaw(np.zeros((5, 2)), b[:5])[1] == np.inf  # no motion: no yaw


def test_motion_model_drives_forward_along_yaw() -> None:
    state = np.zeros(12)
    state[5] = np.pi / 2  # facing north
    state[6] = 2.0
    out = ekf_motion(state, 3.0)
    assert np.allclose(out[:3], (0.0, 6.0, 0.0), atol=1e-9)
    assert np.allclose(state[:3], 0.0)  # input untouched


def test_initial_pose_yaw_from_first_metres(straight) -> None:
    frames, _, _, yaw = straight
    init = initial_pose(frames)
    assert np.allclose(init.position_m[:2], frames[0].gps[0].position_enu_m[:2])
    # 50 m of 10 m-sigma fixes: the heading is known to ~10 / sqrt(51 * 50^2 / 12) rad = 5.6 deg
    assert 0.0 < init.yaw_sigma_rad < np.radians(8.0)
    assert abs(init.rpy_rad[2] - yaw[0]) < 3.0 * init.yaw_sigma_rad
    assert init.rpy_rad[0] == pytest.approx(np.radians(5.0), abs=1e-6)


# ------------------------------------------------------------------------------------------- baselines


def test_gps_only_holds_the_latest_fix(straight) -> None:
    frames, t, _, _ = straight
    traj = gps_only(frames)
    assert len(traj) == len(frames) and np.allclose(traj.t_s, t)
    latest = None
    for i, frame in enumerate(frames):
        latest = frame.gps[-1] if frame.gps else latest
        assert np.allclose(traj.position_m[i], latest.position_enu_m)
        assert np.allclose(traj.position_cov_m2[i], latest.covariance_enu_m2)
    # the rated sigma from the config (or keyword) replaces the fix covariance: (sigma * HDOP)^2
    assert np.allclose(gps_only(frames, gps_sigma_m=3.0).position_cov_m2[:, 0, 0], 9.0)


def test_gps_only_before_the_first_fix_gets_it() -> None:
    frames, *_ = synthetic_frames(duration_s=20.0, gps_from_s=5.0)
    traj = gps_only(frames)
    first = next(f for fr in frames for f in fr.gps)
    assert np.allclose(traj.position_m[0], first.position_enu_m)


def test_dead_reckoning_follows_perfect_odometry_in_the_world_frame(turning) -> None:
    frames, _, xy, yaw = turning
    traj = dead_reckoning(frames)
    err = horizontal_errors(traj, xy)
    offset = traj.position_m[0, :2] - xy[0]  # the first fix's error, carried along
    # the shape is right: after removing the start offset the error comes only from the fitted yaw
    init = initial_pose(frames)
    yaw_err = abs(init.rpy_rad[2] - yaw[0])
    travelled = np.arange(len(xy)) * 0.5
    assert np.all(np.linalg.norm(traj.position_m[:, :2] - offset - xy, axis=1) <= yaw_err * travelled + 0.05)
    assert err[0] == pytest.approx(np.linalg.norm(offset))
    # covariance grows with distance
    assert traj.position_cov_m2[-1, 0, 0] + traj.position_cov_m2[-1, 1, 1] > traj.position_cov_m2[0, 0, 0]


def test_ekf_beats_gps_and_estimates_roll(straight) -> None:
    frames, _, xy, _ = straight
    est = ekf(frames)
    gps = gps_only(frames)
    late = slice(len(frames) // 2, None)
    e_ekf = horizontal_errors(est, xy)[late].mean()
    e_gps = horizontal_errors(gps, xy)[late].mean()
    assert e_ekf < 0.4 * e_gps
    assert e_ekf < 4.0  # golden band: 120 s of 10 m GPS on a straight line
    rpy = np.degrees(quat_to_euler(est.orientation_wxyz))
    assert np.median(np.abs(rpy[late, 0] - 5.0)) < 0.5
    assert np.median(np.abs(rpy[late, 1])) < 0.5
    # the reported horizontal covariance is consistent: most errors inside the 95 % ellipse
    err = est.position_m[:, :2] - xy
    d2 = np.einsum("ka,kab,kb->k", err, np.linalg.inv(est.position_cov_m2[:, :2, :2]), err)
    assert 0.75 <= np.mean(d2 <= 5.991) <= 1.0


def test_ekf_tracks_turns_and_scale_error() -> None:
    frames, _, xy, yaw = synthetic_frames(
        duration_s=240.0, yaw_rate_radps=lambda t: 0.1 * np.sign(np.sin(np.pi * t / 30.0)), odom_scale=1.05,
        rng=np.random.default_rng(4),
    )
    est = ekf(frames)
    late = slice(len(frames) // 3, None)
    assert horizontal_errors(est, xy)[late].mean() < 4.0
    yaw_err = (quat_to_euler(est.orientation_wxyz)[:, 2] - yaw + np.pi) % (2 * np.pi) - np.pi
    assert np.degrees(np.median(np.abs(yaw_err[late]))) < 8.0


def test_ekf_gates_a_gps_outlier() -> None:
    kw = {"duration_s": 60.0, "rng": np.random.default_rng(5)}
    frames, *_ = synthetic_frames(**kw, outlier_at_s=40.0)
    clean, *_ = synthetic_frames(**{**kw, "rng": np.random.default_rng(5)})
    gated = ekf(frames)
    ref = ekf(clean)
    after = slice(81, None)  # frames after t = 40 s
    assert np.abs(gated.position_m[after] - ref.position_m[after]).max() < 2.0
    ungated = ekf(frames, options=EkfOptions(gate_gps=np.inf))
    assert np.abs(ungated.position_m[after] - ref.position_m[after]).max() > 10.0


def test_baselines_do_not_mutate_frames(straight) -> None:
    frames = straight[0][:40]
    before = copy.deepcopy(frames)
    for fn in (gps_only, dead_reckoning, ekf):
        fn(frames)
    for a, b in zip(frames, before):
        assert a.t_s == b.t_s and len(a.gps) == len(b.gps)
        for fa, fb in zip(a.gps, b.gps):
            assert np.array_equal(fa.position_enu_m, fb.position_enu_m)


@pytest.mark.parametrize("fn", [gps_only, dead_reckoning, ekf])
def test_bad_input_is_a_value_error(fn) -> None:
    with pytest.raises(ValueError, match="empty"):
        fn([])
    frames, *_ = synthetic_frames(duration_s=5.0, gps_from_s=100.0)
    with pytest.raises(ValueError, match="GPS"):
        fn(frames)


@pytest.mark.parametrize("name", ["gps_only", "dead_reckoning", "ekf"])
def test_contract_one_row_per_frame_with_covariance(name, straight) -> None:
    from arcticnav.localization.baselines import BASELINES

    frames = straight[0][:60]
    traj = BASELINES[name](frames)
    assert np.array_equal(traj.t_s, [f.t_s for f in frames])
    assert np.allclose(np.linalg.norm(traj.orientation_wxyz, axis=1), 1.0)
    assert traj.position_cov_m2 is not None and np.all(np.isfinite(traj.position_cov_m2))
    assert np.all(np.linalg.eigvalsh(traj.position_cov_m2) > 0)
