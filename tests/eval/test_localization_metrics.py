"""Localization metrics on constructed trajectories whose answers are known, and the study's plumbing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from arcticnav.eval.localization import (
    QUICK_SITES,
    SITES,
    ape,
    attitude_errors,
    check_targets,
    confidence_radius_95,
    coverage_fraction,
    error_stats,
    gps_information_bound,
    match_times,
    plot_map,
    plot_pose_panels,
    rpe,
    table6,
    trajectory_metrics,
)
from arcticnav.geometry import quat_from_euler
from arcticnav.io.trajectory import read_tum, write_tum
from arcticnav.types import Trajectory


def line(n: int = 101, *, step_m: float = 0.5, yaw_rad: float = 0.0, cov: np.ndarray | None = None) -> Trajectory:
    """Straight drive east, one row per 1 s, ``step_m`` per row."""
    t = np.arange(n, dtype=float)
    p = np.zeros((n, 3))
    p[:, 0] = step_m * t
    q = np.tile(quat_from_euler(0.0, 0.0, yaw_rad), (n, 1))
    c = None if cov is None else np.tile(cov, (n, 1, 1))
    return Trajectory(t, p, q, position_cov_m2=c)


def shifted(traj: Trajectory, offset: np.ndarray) -> Trajectory:
    return Trajectory(traj.t_s, traj.position_m + offset, traj.orientation_wxyz, traj.position_cov_m2)


def test_error_stats_of_known_values() -> None:
    s = error_stats(np.array([3.0, 4.0, np.nan]))
    assert s["mean"] == 3.5 and s["median"] == 3.5 and s["max"] == 4.0 and s["n"] == 2
    assert s["rmse"] == pytest.approx(np.sqrt(12.5))
    assert np.isnan(error_stats(np.array([]))["mean"])


def test_ape_of_a_constant_offset() -> None:
    truth = line()
    est = shifted(truth, np.array([3.0, 4.0, 12.0]))
    a = ape(est, truth)
    assert a["mean"] == pytest.approx(13.0) and a["max"] == pytest.approx(13.0) and a["rmse"] == pytest.approx(13.0)
    assert ape(est, truth, horizontal=True)["median"] == pytest.approx(5.0)


def test_match_times_pairs_rows_and_rejects_foreign_clocks() -> None:
    ie, it = match_times(np.array([0.0, 1.0, 2.5, 3.0]), np.array([3.0, 2.0, 1.0, 0.0]))
    assert ie.tolist() == [0, 1, 3] and it.tolist() == [3, 2, 0]
    with pytest.raises(ValueError, match="no estimate time"):
        match_times(np.array([100.0]), np.array([0.0, 1.0]))


def test_rpe_ignores_a_constant_offset_and_measures_scale_error() -> None:
    truth = line(step_m=0.5)  # 50 m
    offset = shifted(truth, np.array([7.0, -2.0, 1.0]))
    r = rpe(offset, truth, delta_m=10.0)
    assert r["translation_m"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert r["translation_m"]["n"] == 101 - 20  # every row with 10 m of travel ahead of it
    scaled = Trajectory(truth.t_s, truth.position_m * 1.1, truth.orientation_wxyz)
    assert rpe(scaled, truth, delta_m=10.0)["translation_m"]["mean"] == pytest.approx(1.0)
    assert rpe(truth, truth, delta_m=1000.0)["translation_m"]["n"] == 0


def test_rpe_of_a_heading_error() -> None:
    truth = line(step_m=0.5)
    yaw = np.radians(10.0)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    est = Trajectory(truth.t_s, truth.position_m @ rot.T, np.tile(quat_from_euler(0, 0, yaw), (101, 1)))
    r = rpe(est, truth, delta_m=10.0)
    # the whole trajectory is rotated consistently: relative motions agree, no error
    assert r["translation_m"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert r["rotation_deg"]["max"] == pytest.approx(0.0, abs=1e-6)
    # rotated positions with the true headings: the step seen from the body is off by 10 deg
    est2 = Trajectory(truth.t_s, truth.position_m @ rot.T, truth.orientation_wxyz)
    assert rpe(est2, truth, delta_m=10.0)["translation_m"]["mean"] == pytest.approx(2 * 10.0 * np.sin(yaw / 2))


def test_attitude_errors_wrap_and_separate_axes() -> None:
    est = np.array([quat_from_euler(np.radians(2.0), np.radians(-1.0), np.radians(350.0))])
    tru = np.array([quat_from_euler(0.0, 0.0, np.radians(10.0))])
    err = np.degrees(attitude_errors(est, tru))[0]
    assert err == pytest.approx([2.0, -1.0, -20.0], abs=1e-9)


def test_confidence_radius_and_coverage_of_a_known_gaussian() -> None:
    cov = np.array([[4.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 100.0]])
    assert confidence_radius_95(cov[None])[0] == pytest.approx(np.sqrt(5.991 * 4.0))
    rng = np.random.default_rng(0)
    errors = rng.multivariate_normal(np.zeros(3), cov, 40000)
    covs = np.tile(cov, (len(errors), 1, 1))
    assert coverage_fraction(errors, covs) == pytest.approx(0.95, abs=0.005)
    # twice the error of its covariance: P(chi2_2 <= 5.991 / 4) = 1 - exp(-5.991 / 8)
    assert coverage_fraction(errors * 2.0, covs) == pytest.approx(1 - np.exp(-5.991 / 8), abs=0.01)
    with pytest.raises(ValueError):
        confidence_radius_95(np.eye(3))


def test_trajectory_metrics_bundle() -> None:
    truth = line()
    est = shifted(line(cov=np.diag([1.0, 1.0, 1.0])), np.array([1.0, 0.0, 0.0]))
    m = trajectory_metrics(est, truth)
    assert m["ape_xy_m"]["mean"] == pytest.approx(1.0)
    assert m["coverage95"] == 1.0 and m["coverage95_radius"] == 1.0  # 1 m error, 2.45 m radius
    assert m["radius95_m"]["mean"] == pytest.approx(np.sqrt(5.991))
    assert m["yaw_error_deg"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert m["rpe_10m"]["translation_m"]["max"] == pytest.approx(0.0, abs=1e-9)
    no_cov = trajectory_metrics(line(), truth)
    assert np.isnan(no_cov["coverage95"])


def test_tum_round_trip_of_an_estimate(tmp_path: Path) -> None:
    est = line(yaw_rad=0.3)
    back = read_tum(write_tum(tmp_path / "est.tum", est))
    assert np.allclose(back.position_m, est.position_m, atol=1e-6)
    assert ape(back, est)["max"] < 1e-5


def _fake_run(ape_mean: float, rpe_mean: float, coverage: float, yaw: float = 1.0) -> dict:
    def s(v: float) -> dict:
        return {"mean": v, "median": v, "rmse": v, "std": 0.0, "max": v, "n": 1}

    return {
        "ape_m": s(ape_mean), "ape_xy_m": s(ape_mean), "rpe_10m": {"translation_m": s(rpe_mean)},
        "roll_error_deg": s(0.5), "pitch_error_deg": s(0.5), "yaw_error_deg": s(yaw),
        "coverage95": coverage, "radius95_m": s(2.0),
    }


def test_targets_and_table6() -> None:
    runs = {
        "switchback540": {
            "white": {"_distance_m": 540.0, "slam": _fake_run(0.4, 0.2, 0.95), "ekf": _fake_run(2.0, 1.0, 0.9)},
            "markov": {"_distance_m": 540.0, "slam": _fake_run(5.0, 0.3, 0.97, yaw=3.0),
                       "ekf": _fake_run(8.0, 1.0, 0.5)},
        }
    }
    t = check_targets(runs, estimator="slam")
    assert t["white_ape_mean_le_0.5m"]["met"] is True
    assert t["markov_ape_ratio_le_0.7"]["value"] == pytest.approx(5.0 / 8.0) and t["markov_ape_ratio_le_0.7"]["met"]
    assert t["markov_rpe10_ratio_le_0.5"]["met"] is True
    assert t["markov_median_yaw_le_2deg"]["met"] is False
    assert t["white_coverage95_in_0.90_0.99"]["met"] is True
    json.dumps(t)  # JSON-ready
    md = table6(runs, SITES)
    assert md.count("\n") == 2 + 4 and "| switchback540 |" in md
    runs["switchback540"]["white"]["slam"] = {"error": "RuntimeError: boom"}  # a failed run is skipped
    assert "white_ape_mean_le_0.5m" not in check_targets(runs, estimator="slam")
    assert table6(runs, SITES).count("\n") == 2 + 3


def test_sites_cover_the_thesis_table() -> None:
    main, *others = SITES
    assert 500.0 <= main.distance_m <= 560.0 and main.path == "switchback"
    assert len(others) == 4 and {s.world for s in others}.isdisjoint({main.world})
    assert all(38.0 <= s.distance_m <= 195.0 for s in others)
    assert all(s.distance_m < 60.0 for s in QUICK_SITES)


def test_figures_are_written(tmp_path: Path) -> None:
    truth = line()
    est = shifted(line(cov=np.diag([4.0, 1.0, 1.0])), np.array([0.5, 0.5, 0.0]))
    p1 = plot_pose_panels(tmp_path / "fig47.png", truth, {"ekf": est})
    p2 = plot_map(tmp_path / "fig43.png", truth, truth.position_m[::5, :2] + 3.0, {"ekf": est}, ellipse_every=10)
    assert p1.stat().st_size > 10_000 and p2.stat().st_size > 10_000


@pytest.mark.slow
def test_quick_study_end_to_end(tmp_path: Path) -> None:
    """Records (or re-uses) the short traverses and runs the baselines on them (minutes)."""
    from arcticnav.eval.localization import run_localization_eval

    cache = Path(__file__).resolve().parents[2] / "out" / "loc_traverses"
    m = run_localization_eval(tmp_path, quick=True, estimators=["gps_only", "dead_reckoning", "ekf", "odometry_smoothed"],
                              cache_dir=cache)
    run = m["runs"]["quick_switchback"]["white"]
    assert run["ekf"]["ape_xy_m"]["mean"] < run["gps_only"]["ape_xy_m"]["mean"]
    # the whole-log smoother of the odometry is smooth (odometry-like RPE) and GPS-anchored
    assert run["odometry_smoothed"]["rpe_10m"]["translation_m"]["mean"] < run["ekf"]["rpe_10m"]["translation_m"]["mean"]
    assert run["odometry_smoothed"]["ape_xy_m"]["mean"] < run["gps_only"]["ape_xy_m"]["mean"]
    bound = run["_gps_information_bound"]
    assert 0 < bound["smoothed_ape_m"] < 0.5 * run["gps_only"]["ape_m"]["mean"]  # averaging beats single fixes
    assert (tmp_path / "metrics.json").is_file() and (tmp_path / "table6.md").is_file()
    assert (tmp_path / "quick_switchback_white" / "ekf.tum").is_file()


def test_estimate_round_trip_keeps_covariances(tmp_path: Path) -> None:
    from arcticnav.eval.localization import load_estimate, save_estimate

    est = line(cov=np.diag([4.0, 1.0, 9.0]))
    back = load_estimate(save_estimate(tmp_path / "ekf.npz", est))
    assert np.array_equal(back.position_cov_m2, est.position_cov_m2) and back.attitude_cov_rad2 is None
    assert np.array_equal(back.orientation_wxyz, est.orientation_wxyz)


@pytest.mark.slow
def test_sensor_frames_without_decoding_match_the_reader(tmp_path: Path) -> None:
    """The fast frame loader splits the sensors exactly as ``open_traverse`` does (records 6 s)."""
    from arcticnav.eval.localization import SiteSpec, ensure_traverse, load_sensor_frames, load_truth

    path = ensure_traverse(tmp_path, SiteSpec("tiny", "plateau", "straight", 6.0, 3, "-"), "markov")
    fast = load_sensor_frames(path)
    slow = load_sensor_frames(path, decode_images=True)
    assert len(fast) == len(slow) == len(load_truth(path)) >= 10
    for a, b in zip(fast, slow):
        assert a.t_s == pytest.approx(b.t_s, abs=1e-9)
        for key in ("gps", "odometry", "imu", "commands"):
            assert [m.t_s for m in getattr(a, key)] == [m.t_s for m in getattr(b, key)]


def test_resimulated_gps_keeps_times_and_follows_the_receiver_model() -> None:
    from arcticnav.config import GpsConfig
    from arcticnav.eval.localization import resimulate_gps
    from arcticnav.types import MENDENHALL, CameraModel, Frame, GpsFix, Pose

    truth = line(n=41)  # 1 s rows, 0.5 m/s east
    cam = CameraModel(4, 4, 2.0, 2.0, 1.5, 1.5)
    mount = Pose(np.zeros(3), np.array([1.0, 0, 0, 0]))
    nan3 = np.full(3, np.nan)
    frames = [
        Frame(i, float(i), np.zeros((4, 4, 3), np.uint8), cam, mount,
              gps=[GpsFix(float(i), np.nan, np.nan, np.nan, nan3, np.full((3, 3), np.nan), np.nan, np.nan, -1)])
        for i in range(41)
    ]
    exact = GpsConfig(model="white", sigma_m=0.0, hdop_std=0.0, outage_rate_per_h=0.0)
    out = list(resimulate_gps(frames, truth, gps_config=exact, origin=MENDENHALL, seed=1))
    assert [f.gps[0].t_s for f in out] == [f.t_s for f in frames]
    assert np.allclose([f.gps[0].position_enu_m for f in out], truth.position_m, atol=1e-6)
    noisy = GpsConfig(model="markov", sigma_m=10.0, outage_rate_per_h=0.0)
    a = [f.gps[0].position_enu_m for f in resimulate_gps(frames, truth, gps_config=noisy, origin=MENDENHALL, seed=1)]
    b = [f.gps[0].position_enu_m for f in resimulate_gps(frames, truth, gps_config=noisy, origin=MENDENHALL, seed=1)]
    c = [f.gps[0].position_enu_m for f in resimulate_gps(frames, truth, gps_config=noisy, origin=MENDENHALL, seed=2)]
    assert np.array_equal(a, b) and not np.allclose(a, c)
    assert frames[0].gps[0].status == -1  # inputs untouched


def test_gps_information_bound_of_known_fix_errors() -> None:
    """Fixes with a constant error e: the whole-log oracle's error is |e|; alternating errors +-a average out."""
    from arcticnav.types import Frame, GpsFix

    truth = line(21)
    cam = None

    def frames_with(errors):
        out = []
        for k, t in enumerate(truth.t_s):
            fix = GpsFix(float(t), 0.0, 0.0, 0.0, truth.position_m[k] + errors[k], np.eye(3), 1.0, 1.6)
            out.append(Frame(k, float(t), np.zeros((1, 1, 3), np.uint8), cam, None, [fix], [], []))
        return out

    const = np.tile([3.0, -4.0, 0.0], (21, 1))
    b = gps_information_bound(truth, frames_with(const))
    assert b["smoothed_ape_m"] == pytest.approx(5.0)
    assert b["causal_ape_mean_m"] == pytest.approx(5.0)
    alternating = np.array([[2.0 * (-1) ** k, 0.0, 0.0] for k in range(21)])
    b = gps_information_bound(truth, frames_with(alternating))
    assert b["smoothed_ape_m"] == pytest.approx(2.0 / 21)  # one unpaired +2 over 21 fixes
    assert b["causal_ape_mean_m"] > b["smoothed_ape_m"]  # the running mean starts at a single fix
    assert gps_information_bound(truth, []) == {}


def test_gps_information_bound_heading_is_the_rotation_of_the_fixes() -> None:
    """The heading reference is the rotation of the rigid fit of the true path to the fixes seen so far:
    equal to a brute-force Kabsch fit per prefix on noisy fixes, 3 deg for fixes turned by 3 deg, 0 for a
    pure shift, and undefined (left out) while the rover is parked."""
    from arcticnav.types import Frame, GpsFix

    truth = line(61)
    truth.position_m[:10] = truth.position_m[10]  # parked for the first 10 s
    truth.position_m[40:, 0] = truth.position_m[40, 0]
    truth.position_m[40:, 1] = 0.5 * np.arange(21)  # an L-shaped drive: both legs fix the heading

    def frames_with(positions):
        return [Frame(k, float(t), np.zeros((1, 1, 3), np.uint8), None, None,
                      [GpsFix(float(t), 0.0, 0.0, 0.0, positions[k], np.eye(3), 1.0, 1.6)], [], [])
                for k, t in enumerate(truth.t_s)]

    def kabsch_deg(a, b):
        h = (a - a.mean(0)).T @ (b - b.mean(0))
        return abs(np.degrees(np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])))

    noisy = truth.position_m + np.random.default_rng(5).normal(0.0, 2.0, truth.position_m.shape)
    b = gps_information_bound(truth, frames_with(noisy))
    p, f = truth.position_m[:, :2], noisy[:, :2]
    spread = np.array([np.sqrt(np.mean(np.sum((p[: k + 1] - p[: k + 1].mean(0)) ** 2, axis=1))) for k in range(61)])
    brute = [kabsch_deg(p[: k + 1], f[: k + 1]) for k in range(61) if spread[k] >= 1.0]
    assert len(brute) < 61 - 10  # the parked start is left out
    assert b["causal_yaw_median_deg"] == pytest.approx(np.median(brute), abs=1e-9)
    assert b["smoothed_yaw_deg"] == pytest.approx(kabsch_deg(p, f), abs=1e-9)

    a = np.radians(3.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    b = gps_information_bound(truth, frames_with((truth.position_m - [4.0, 1.0, 0.0]) @ rot.T + [7.0, -2.0, 0.5]))
    assert b["smoothed_yaw_deg"] == pytest.approx(3.0, abs=1e-9)
    assert b["causal_yaw_median_deg"] == pytest.approx(3.0, abs=1e-6)  # not pulled down by the parked start
    b = gps_information_bound(truth, frames_with(truth.position_m + [7.0, -2.0, 0.5]))
    assert b["smoothed_yaw_deg"] == pytest.approx(0.0, abs=1e-9)
    assert b["causal_yaw_median_deg"] == pytest.approx(0.0, abs=1e-6)


def test_traverse_cache_names_keep_the_default_rate_and_separate_others() -> None:
    from arcticnav.eval.localization import traverse_dir

    site = SITES[0]
    assert traverse_dir(Path("c"), site, "white") == Path("c") / f"{site.name}_white"  # existing caches stay valid
    assert traverse_dir(Path("c"), site, "white", 5.0) == Path("c") / f"{site.name}_white_5hz"
