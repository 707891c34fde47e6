"""Localization evaluation (thesis 4.4, Figures 43-47, Table 6; issue 5 item 5).

Runs localization estimators (the baselines of :mod:`arcticnav.localization.baselines` and, once it
imports, the SLAM filter ``arcticnav.localization.particle_filter.localize``) on simulated traverses and
compares them with the simulator's ``/truth/pose``:

* sites (:data:`SITES`): the ~540 m switchback traverse of thesis Figure 46 and four shorter Table 6
  analogs (38-194 m) on other terrain presets, each recorded twice, with white GPS (as the thesis
  simulated) and with Gauss-Markov correlated drift (as real receivers behave): 1 Hz, sigma 10 m,
  tau 120 s. Recordings are cached (``cache_dir``) and re-used; missing ones are recorded. The camera
  runs at 2 Hz and the rover cruises at 1 m/s to keep rendering time sane (the defaults are 5 Hz and
  0.6 m/s).
* estimators: causal (``gps_only``, ``dead_reckoning``, ``ekf``, ``slam``: each pose from the data up
  to its time, what runs live) and non-causal (``odometry_smoothed``, ``slam_smoothed``: the
  smoother of :mod:`arcticnav.localization.smoother` over the dead-reckoning track or the filter's
  odometric trajectory, every fix informing every pose, what a log gives afterwards). Each run also
  records ``_gps_information_bound``: the error of an oracle that knows the true path up to a constant
  offset and estimates it from the same fixes (causal and whole-log), the floor that no estimator
  whose frame only the GPS fixes can beat on that draw, and the heading error of that oracle when it
  also fits the heading (a least-squares reference for the yaw error without a heading sensor, white
  GPS).
* metrics (pure functions, no alignment since GPS fixes the frame): APE mean/median/RMSE/max (3D and
  horizontal), RPE over 10 m of travelled distance, roll/pitch/yaw errors, the horizontal 95 %
  confidence radius from ``position_cov_m2`` (chi-square 2 dof, 5.991) and the fraction of frames whose
  truth lies inside the 95 % ellipse.
* outputs in ``out_dir``: ``metrics.json`` (rewritten after every run), per run
  ``RUN/ESTIMATOR.tum`` and ``RUN/truth.tum`` (``evo_ape tum RUN/truth.tum RUN/ekf.tum``),
  ``RUN/fig47_pose.png`` (six panels: x, y, z, roll, pitch, yaw vs time, thesis Figure 47),
  ``RUN/fig43_map.png`` (truth, GPS fixes, estimates, 95 % ellipses, thesis Figure 43),
  ``table6.md`` (the per-site Table 6 analog) and ``eval_config.json``.

This module does file I/O and plotting (it is ``eval/``); it alone reads the ground truth.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import path_distance, quat_to_euler, quat_to_matrix, wrap_angle
from arcticnav.io.bag import is_complete
from arcticnav.types import Frame, Trajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class SiteSpec:
    """One simulated traverse of the study: terrain preset, path shape and length, seed."""

    name: str
    world: str
    path: str
    distance_m: float
    seed: int
    thesis_site: str  # the Table 6 site (or figure) it stands for


#: The study: the ~540 m switchback traverse of Figure 46 and four Table 6 analogs (38-194 m).
SITES: tuple[SiteSpec, ...] = (
    SiteSpec("switchback540", "plateau", "switchback", 540.0, 11, "Fig. 46 (537 m)"),
    SiteSpec("site_a", "lake_basin", "straight", 38.4, 12, "A (38.4 m)"),
    SiteSpec("site_c", "hummocky", "switchback", 194.2, 13, "C (194.2 m)"),
    SiteSpec("site_e", "undulating", "loop", 167.0, 14, "E (167.0 m)"),
    SiteSpec("site_f", "cirque", "switchback", 100.1, 15, "F (100.1 m)"),
)
#: Short traverses for ``quick=True`` (a smoke run of a few minutes).
QUICK_SITES: tuple[SiteSpec, ...] = (
    SiteSpec("quick_switchback", "plateau", "switchback", 40.0, 21, "Fig. 46 (short)"),
    SiteSpec("quick_site_a", "lake_basin", "straight", 20.0, 22, "A (short)"),
)

CRUISE_SPEED_MPS = 1.0  # faster than the 0.6 m/s default to keep render time sane
CAMERA_RATE_HZ = 2.0  # lower than the 5 Hz default, same reason
GPS_SIGMA_M = 10.0
GPS_TAU_S = 120.0


def traverse_dir(cache_dir: Path, site: SiteSpec, gps_model: str, camera_rate_hz: float = CAMERA_RATE_HZ) -> Path:
    """Cache location of a site's recording under one GPS error model (and camera rate, if not the
    study's default)."""
    rate = "" if camera_rate_hz == CAMERA_RATE_HZ else f"_{camera_rate_hz:g}hz"
    return Path(cache_dir) / f"{site.name}_{gps_model}{rate}"


def ensure_traverse(
    cache_dir: Path, site: SiteSpec, gps_model: str, *, progress: Callable[[float], None] | None = None,
    camera_rate_hz: float = CAMERA_RATE_HZ,
) -> Path:
    """The recorded traverse of ``site`` with GPS error model ``gps_model``; recorded if not cached.

    Camera at ``camera_rate_hz`` (default :data:`CAMERA_RATE_HZ`), cruise :data:`CRUISE_SPEED_MPS`, GPS
    1 Hz, sigma 10 m, Gauss-Markov correlation time 120 s. The duration is the site distance over the
    cruise speed (+2 %).
    """
    if not camera_rate_hz > 0:
        raise ValueError(f"camera_rate_hz must be positive, got {camera_rate_hz}")
    if gps_model not in ("white", "markov"):
        raise ValueError(f"gps_model must be 'white' or 'markov', got {gps_model!r}")
    out = traverse_dir(cache_dir, site, gps_model, camera_rate_hz)
    if is_complete(out):
        return out
    os.environ.setdefault("MUJOCO_GL", "egl")
    from arcticnav.config import CameraConfig, GpsConfig, SimConfig
    from arcticnav.sim.record import record_traverse

    config = SimConfig(
        world=site.world, seed=site.seed, duration_s=round(1.02 * site.distance_m / CRUISE_SPEED_MPS, 1),
        cruise_speed_mps=CRUISE_SPEED_MPS,
        gps=GpsConfig(rate_hz=1.0, model=gps_model, sigma_m=GPS_SIGMA_M, markov_tau_s=GPS_TAU_S),
        camera=CameraConfig(rate_hz=camera_rate_hz),
    )
    record_traverse(config, out, path=site.path, overwrite=True, progress=progress)
    return out


# ------------------------------------------------------------------------------------------- metrics

CHI2_2DOF_95 = 5.991  # 95 % quantile of chi-square with 2 degrees of freedom


def match_times(t_est_s: FloatArray, t_truth_s: FloatArray, *, tol_s: float = 1e-3) -> tuple[IntArray, IntArray]:
    """Indices (est, truth) of rows whose times agree within ``tol_s`` (nearest truth per estimate).

    Raises
    ------
    ValueError
        When no time agrees (the trajectories are of different traverses or clocks).
    """
    te = np.asarray(t_est_s, dtype=np.float64)
    tt = np.asarray(t_truth_s, dtype=np.float64)
    if tt.size == 0 or te.size == 0:
        raise ValueError("cannot match an empty trajectory")
    order = np.argsort(tt)
    pos = np.clip(np.searchsorted(tt[order], te), 1, len(tt) - 1) if len(tt) > 1 else np.zeros(len(te), int)
    if len(tt) > 1:
        left, right = order[pos - 1], order[pos]
        nearest = np.where(np.abs(tt[left] - te) <= np.abs(tt[right] - te), left, right)
    else:
        nearest = np.zeros(len(te), dtype=np.int64)
    ok = np.abs(tt[nearest] - te) <= tol_s
    if not np.any(ok):
        raise ValueError(f"no estimate time matches a truth time within {tol_s} s")
    return np.flatnonzero(ok), nearest[ok]


def error_stats(values: FloatArray) -> dict[str, float]:
    """mean, median, rmse, std, max and count of non-negative error values (NaNs ignored)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        nan = float("nan")
        return {"mean": nan, "median": nan, "rmse": nan, "std": nan, "max": nan, "n": 0}
    return {
        "mean": float(np.mean(v)), "median": float(np.median(v)), "rmse": float(np.sqrt(np.mean(v**2))),
        "std": float(np.std(v)), "max": float(np.max(v)), "n": int(v.size),
    }


def position_errors(estimate: Trajectory, truth: Trajectory) -> FloatArray:
    """(N, 3) estimate minus truth positions [m] at matched times, world ENU, no alignment."""
    ie, it = match_times(estimate.t_s, truth.t_s)
    return estimate.position_m[ie] - truth.position_m[it]


def ape(estimate: Trajectory, truth: Trajectory, *, horizontal: bool = False) -> dict[str, float]:
    """Absolute position error statistics [m] without alignment (GPS fixes the frame); 3D or horizontal."""
    err = position_errors(estimate, truth)
    return error_stats(np.linalg.norm(err[:, :2] if horizontal else err, axis=1))


def _relative(p_i: FloatArray, q_i: FloatArray, p_j: FloatArray, q_j: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pose j in the frame of pose i: (translation (K, 3), rotation matrices (K, 3, 3))."""
    r_i = quat_to_matrix(q_i)
    r_j = quat_to_matrix(q_j)
    t = np.einsum("kba,kb->ka", r_i, p_j - p_i)
    return t, np.einsum("kba,kbc->kac", r_i, r_j)


def rpe(estimate: Trajectory, truth: Trajectory, *, delta_m: float = 10.0) -> dict[str, dict[str, float]]:
    """Relative pose error over ``delta_m`` of travelled (true) distance, evo ``--delta_unit m`` style.

    For every row i, j is the first later row whose true travelled distance exceeds that of i by
    ``delta_m``; the error is ``(T_i^-1 T_j)_truth^-1 (T_i^-1 T_j)_est``. Returns translation [m] and
    rotation-angle [deg] statistics (``n`` = 0 when the traverse is shorter than ``delta_m``).
    """
    if delta_m <= 0:
        raise ValueError(f"delta_m must be positive, got {delta_m}")
    ie, it = match_times(estimate.t_s, truth.t_s)
    pe, qe = estimate.position_m[ie], estimate.orientation_wxyz[ie]
    pt, qt = truth.position_m[it], truth.orientation_wxyz[it]
    s = path_distance(pt)
    j = np.searchsorted(s, s + delta_m)
    i = np.flatnonzero(j < len(s))
    j = j[i]
    if i.size == 0:
        return {"translation_m": error_stats(np.array([])), "rotation_deg": error_stats(np.array([]))}
    te, re = _relative(pe[i], qe[i], pe[j], qe[j])
    tt, rt = _relative(pt[i], qt[i], pt[j], qt[j])
    # E = rel_truth^-1 rel_est: translation rt^T (te - tt), rotation rt^T re
    t_err = np.linalg.norm(np.einsum("kba,kb->ka", rt, te - tt), axis=1)
    r_err = np.einsum("kba,kbc->kac", rt, re)
    cos = np.clip((np.trace(r_err, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return {"translation_m": error_stats(t_err), "rotation_deg": error_stats(np.degrees(np.arccos(cos)))}


def attitude_errors(estimate_wxyz: FloatArray, truth_wxyz: FloatArray) -> FloatArray:
    """(N, 3) roll, pitch, yaw errors [rad], estimate minus truth (ROS RPY angles), wrapped to (-pi, pi]."""
    e = quat_to_euler(np.asarray(estimate_wxyz, dtype=np.float64))
    t = quat_to_euler(np.asarray(truth_wxyz, dtype=np.float64))
    return wrap_angle(e - t)


def confidence_radius_95(position_cov_m2: FloatArray) -> FloatArray:
    """(N,) radius [m] of the circle holding the horizontal 95 % ellipse: sqrt(5.991 * largest eigenvalue).

    ``position_cov_m2`` is (N, 3, 3) (or (N, 2, 2)); only its horizontal block is used.
    """
    cov = np.asarray(position_cov_m2, dtype=np.float64)
    if cov.ndim != 3 or cov.shape[1] < 2 or cov.shape[1] != cov.shape[2]:
        raise ValueError(f"expected (N, 3, 3) position covariances, got {cov.shape}")
    return np.sqrt(CHI2_2DOF_95 * np.linalg.eigvalsh(cov[:, :2, :2])[:, -1].clip(min=0.0))


def coverage_fraction(errors_xy_m: FloatArray, position_cov_m2: FloatArray) -> float:
    """Fraction of rows whose horizontal error lies inside the 95 % ellipse (Mahalanobis^2 <= 5.991)."""
    err = np.asarray(errors_xy_m, dtype=np.float64)[:, :2]
    cov = np.asarray(position_cov_m2, dtype=np.float64)[:, :2, :2]
    if len(err) != len(cov):
        raise ValueError(f"{len(err)} errors but {len(cov)} covariances")
    ok = np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(err), axis=1)
    if not np.any(ok):
        return float("nan")
    d2 = np.einsum("ka,kab,kb->k", err[ok], np.linalg.pinv(cov[ok]), err[ok])
    return float(np.mean(d2 <= CHI2_2DOF_95))


def trajectory_metrics(estimate: Trajectory, truth: Trajectory, *, rpe_delta_m: float = 10.0) -> dict[str, Any]:
    """All metrics of one estimate: APE (3D and horizontal), RPE, attitude errors, 95 % radius, coverage.

    ``coverage95`` is the share of frames with the truth inside the horizontal 95 % ellipse;
    ``coverage95_radius`` inside the circle of ``radius95_m`` around the estimate (>= the former).
    """
    ie, it = match_times(estimate.t_s, truth.t_s)
    err = estimate.position_m[ie] - truth.position_m[it]
    att = np.degrees(np.abs(attitude_errors(estimate.orientation_wxyz[ie], truth.orientation_wxyz[it])))
    out: dict[str, Any] = {
        "ape_m": error_stats(np.linalg.norm(err, axis=1)),
        "ape_xy_m": error_stats(np.linalg.norm(err[:, :2], axis=1)),
        "error_z_m": error_stats(np.abs(err[:, 2])),
        f"rpe_{rpe_delta_m:g}m": rpe(estimate, truth, delta_m=rpe_delta_m),
        "roll_error_deg": error_stats(att[:, 0]),
        "pitch_error_deg": error_stats(att[:, 1]),
        "yaw_error_deg": error_stats(att[:, 2]),
    }
    if estimate.position_cov_m2 is not None:
        cov = estimate.position_cov_m2[ie]
        radius = confidence_radius_95(cov)
        out["radius95_m"] = error_stats(radius)
        out["coverage95"] = coverage_fraction(err, cov)
        out["coverage95_radius"] = float(np.mean(np.linalg.norm(err[:, :2], axis=1) <= radius))
    else:
        out["radius95_m"] = error_stats(np.array([]))
        out["coverage95"] = float("nan")
        out["coverage95_radius"] = float("nan")
    return out


# ------------------------------------------------------------------------------------------- data


def load_truth(traverse_path: Path) -> Trajectory:
    """The simulator's ``/truth/pose`` of a traverse as a Trajectory (base_link in world ENU).

    Reads only the pose topic (not the truth images), so it is quick.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore

    from arcticnav.io.bag import TOPIC_TRUTH_POSE, TYPESTORE, open_traverse

    traverse = open_traverse(traverse_path)
    rows: list[list[float]] = []
    with AnyReader([traverse.bag_path], default_typestore=get_typestore(TYPESTORE)) as reader:
        conns = [c for c in reader.connections if c.topic == TOPIC_TRUTH_POSE]
        if not conns:
            raise ValueError(f"{traverse.bag_path} has no {TOPIC_TRUTH_POSE}: not a simulated traverse")
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            p, q = msg.pose.position, msg.pose.orientation
            rows.append([(ns - traverse.start_ns) / 1e9, p.x, p.y, p.z, q.w, q.x, q.y, q.z])
    a = np.array(rows, dtype=np.float64)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return Trajectory(t_s=a[:, 0], position_m=a[:, 1:4], orientation_wxyz=a[:, 4:8])


_NO_IMAGE = np.zeros((1, 1, 3), dtype=np.uint8)


def load_sensor_frames(traverse_path: Path, *, decode_images: bool = False) -> list[Frame]:
    """All frames of a traverse with their sensors and a 1x1 placeholder image (the baselines need none).

    Without ``decode_images`` the frame stamps come from ``/camera/camera_info`` (written with every
    image, same stamp) and the sensor messages are split between frames by the reader's rule (those
    stamped in (previous frame, this frame]; the first frame gets everything before it), which skips
    decoding ~1000 PNGs. With it, :func:`arcticnav.io.open_traverse` is iterated and images dropped.
    """
    from bisect import bisect_right

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore

    from arcticnav.io.bag import TOPIC_CAMERA_INFO, TYPESTORE, open_traverse

    traverse = open_traverse(traverse_path)
    if decode_images:
        return [replace(frame, image=_NO_IMAGE) for frame in traverse]
    stamps: list[int] = []
    with AnyReader([traverse.bag_path], default_typestore=get_typestore(TYPESTORE)) as reader:
        conns = [c for c in reader.connections if c.topic == TOPIC_CAMERA_INFO]
        for conn, _, raw in reader.messages(connections=conns):
            header = reader.deserialize(raw, conn.msgtype).header
            stamps.append(int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec))
    if not stamps:
        return [replace(frame, image=_NO_IMAGE) for frame in traverse]
    t_frames = [(ns - traverse.start_ns) / 1e9 for ns in sorted(stamps)]
    streams = {"gps": traverse.gps_fixes(), "odometry": traverse.odometry(), "imu": traverse.imu(),
               "commands": traverse.commands()}
    split: dict[str, list[list[Any]]] = {}
    for key, items in streams.items():
        times = [m.t_s for m in items]
        cuts = [0] + [bisect_right(times, t + 1e-9) for t in t_frames]
        split[key] = [items[cuts[k]:cuts[k + 1]] for k in range(len(t_frames))]
    return [
        Frame(index=k, t_s=t, image=_NO_IMAGE, camera=traverse.camera, camera_in_base=traverse.camera_in_base,
              gps=split["gps"][k], odometry=split["odometry"][k], imu=split["imu"][k],
              commands=split["commands"][k])
        for k, t in enumerate(t_frames)
    ]


def resimulate_gps(
    frames: Iterable[Frame], truth: Trajectory, *, gps_config: Any, origin: Any, seed: int
) -> Iterator[Frame]:
    """The frames with every GPS fix replaced by a new draw of the simulator's receiver model.

    Each fix keeps its time; the antenna's true position there is interpolated from ``truth`` (exact
    here: the fixes fall on camera frames). ``gps_config`` is the traverse's GpsConfig, ``seed`` seeds
    the receiver (``default_rng([seed, 1])``, as the recorder does). Re-drawing the GPS is a Monte Carlo
    over receiver errors on one rendered drive, without re-rendering. Evaluation only: it reads truth.
    """
    from arcticnav.sim.sensors import GpsSimulator

    sim = GpsSimulator(gps_config, origin, np.random.default_rng([seed, 1]))
    t, p = truth.t_s, truth.position_m
    for frame in frames:
        fixes = [sim.fix(g.t_s, np.array([np.interp(g.t_s, t, p[:, i]) for i in range(3)])) for g in frame.gps]
        yield replace(frame, gps=fixes)


def traverse_gps_config(traverse_path: Path) -> tuple[Any, Any]:
    """(GpsConfig, GeodeticOrigin) a simulated traverse was recorded with (from traverse.yaml)."""
    from arcticnav.config import GpsConfig
    from arcticnav.io.bag import open_traverse

    traverse = open_traverse(traverse_path)
    gps = traverse.metadata.get("config", {}).get("gps")
    if gps is None:
        raise ValueError(f"{traverse.path}: traverse.yaml has no config.gps (not a simulated traverse)")
    return GpsConfig.model_validate(gps), traverse.origin


# ------------------------------------------------------------------------------------------- estimators

BASELINE_NAMES = ("gps_only", "dead_reckoning", "ekf", "odometry_smoothed")
ALL_ESTIMATORS = (*BASELINE_NAMES, "slam", "slam_smoothed")
#: Estimators that use the whole log (non-causal): compared with each other, not with the causal ones.
SMOOTHED_ESTIMATORS = ("odometry_smoothed", "slam_smoothed")


def slam_available() -> bool:
    """Whether ``arcticnav.localization.particle_filter.localize`` imports."""
    try:
        from arcticnav.localization.particle_filter import localize  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "not available yet"
        return False
    return True


def available_estimators() -> tuple[str, ...]:
    """The baselines, plus ``"slam"`` and ``"slam_smoothed"`` when the SLAM filter imports."""
    return ALL_ESTIMATORS if slam_available() else BASELINE_NAMES


def _slam_config(particles: int, gps_model: str = "white") -> Any:
    """The default LocalizationConfig with ``particles`` particles and the receiver's error model.

    The filter is told the receiver's error model (white, or Gauss-Markov with the default
    ``gps_markov_tau_s``), as a user who characterised their receiver would configure it; the EKF
    baseline, like robot_localization, assumes independent fixes either way.
    """
    from arcticnav.config import LocalizationConfig

    return LocalizationConfig(particles=particles, gps_error_model=gps_model)


def smoothed_odometry(frames: list[Frame], config: Any) -> Trajectory:
    """Baseline: wheel odometry (dead reckoning) fused with every fix by the smoother of
    :mod:`arcticnav.localization.smoother` (what a user without a camera gets from a log)."""
    from arcticnav.localization import baselines
    from arcticnav.localization.smoother import fuse_gps

    dr = baselines.dead_reckoning(frames)
    track = Trajectory(dr.t_s, dr.position_m, dr.orientation_wxyz)  # its absolute covariance is not relative
    return fuse_gps(track, [g for f in frames for g in f.gps], config).smoothed


def smoothed_slam(odometric: Trajectory, compass: Any, frames: list[Frame], config: Any) -> Trajectory:
    """``slam_smoothed``: the filter's odometric trajectory (and its per-frame compass flags, or None)
    fused with every fix of ``frames`` by the smoother."""
    from arcticnav.localization.smoother import fuse_gps

    return fuse_gps(odometric, [g for f in frames for g in f.gps], config, compass=compass).smoothed


def gps_information_bound(truth: Trajectory, frames: list[Frame]) -> dict[str, float]:
    """Mean position error of an oracle that knows the true trajectory up to a constant offset, which it
    estimates from the fixes: the running mean of (fix - truth) up to each frame (causal) or over the
    whole traverse (smoothed). No estimator whose frame only GPS fixes does better on this GPS draw
    without knowing the receiver's error; evaluation only (it reads truth).
    """
    from arcticnav.localization.gps import usable

    fixes = [f for fr in frames for f in fr.gps if usable(f)]
    if not fixes:
        return {}
    tf = np.array([f.t_s for f in fixes])
    fix_enu = np.array([f.position_enu_m for f in fixes])
    truth_at_fix = np.column_stack([np.interp(tf, truth.t_s, truth.position_m[:, k]) for k in range(3)])
    err = fix_enu - truth_at_fix
    running = np.cumsum(err, axis=0) / np.arange(1, len(err) + 1)[:, None]
    seen = np.searchsorted(tf, truth.t_s, side="right") - 1
    causal = running[seen[seen >= 0]]
    total = err.mean(axis=0)
    return {
        "causal_ape_mean_m": float(np.mean(np.linalg.norm(causal, axis=1))),
        "causal_ape_xy_mean_m": float(np.mean(np.linalg.norm(causal[:, :2], axis=1))),
        "smoothed_ape_m": float(np.linalg.norm(total)),
        "smoothed_ape_xy_m": float(np.linalg.norm(total[:2])),
        **_heading_bound(truth_at_fix[:, :2], fix_enu[:, :2], seen),
    }


def _heading_bound(truth_xy: FloatArray, fix_xy: FloatArray, seen: IntArray, *,
                   min_spread_m: float = 1.0) -> dict[str, float]:
    """Heading error of the oracle of :func:`gps_information_bound` when it also fits the heading: the
    rotation of the 2-D rigid (Kabsch) fit of the true path at the fix times to the fixes seen so far
    (causal, median over the frames where it is defined) or to all of them (whole log). Its yaw error is
    that rotation: the truth is in the world frame already. Undefined (NaN, left out of the median)
    while the true path's RMS distance from its centroid is under ``min_spread_m``: a parked rover's
    fixes hold no heading."""
    n = np.arange(1, len(fix_xy) + 1, dtype=np.float64)
    sum_a, sum_b = np.cumsum(truth_xy, axis=0), np.cumsum(fix_xy, axis=0)
    cross = np.cumsum(truth_xy[:, :, None] * fix_xy[:, None, :], axis=0) - sum_a[:, :, None] * sum_b[:, None, :] / n[:, None, None]
    spread_m2 = (np.cumsum(np.sum(truth_xy**2, axis=1)) - np.sum(sum_a**2, axis=1) / n) / n
    theta = np.abs(np.arctan2(cross[:, 0, 1] - cross[:, 1, 0], cross[:, 0, 0] + cross[:, 1, 1]))
    theta[spread_m2 < min_spread_m**2] = np.nan
    causal = theta[seen[seen >= 0]]
    causal = causal[np.isfinite(causal)]
    return {
        "causal_yaw_median_deg": float(np.degrees(np.median(causal))) if causal.size else float("nan"),
        "smoothed_yaw_deg": float(np.degrees(theta[-1])),
    }


def run_estimator(
    name: str,
    traverse_path: Path,
    *,
    frames: list[Frame] | None = None,
    particles: int = 100,
    seed: int = 0,
    slam_config: Any = None,
    landmarks_csv: Path | None = None,
    stream: Iterable[Frame] | None = None,
    gps_model: str = "white",
    odometric_out: Path | None = None,
) -> tuple[Trajectory, dict[str, Any]]:
    """Run estimator ``name`` on a traverse: (trajectory, extra info such as runtime and diagnostics).

    ``slam_config`` (a LocalizationConfig) replaces the default one with ``particles`` particles and
    the ``gps_model`` receiver model (also used by the smoothers); ``landmarks_csv`` receives the SLAM
    landmark map, ``odometric_out`` (an ``.npz``) the SLAM's odometric trajectory. ``stream`` replaces
    the traverse's own frames (with images) for SLAM, ``frames`` (images not needed) for the baselines.
    ``"slam_smoothed"`` runs the filter and smooths its odometric trajectory with every fix.
    """
    from arcticnav.localization import baselines

    t0 = time.perf_counter()
    info: dict[str, Any] = {}
    cfg = slam_config if slam_config is not None else _slam_config(particles, gps_model)
    if name == "odometry_smoothed":
        traj = smoothed_odometry(frames if frames is not None else load_sensor_frames(traverse_path), cfg)
    elif name in BASELINE_NAMES:
        traj = baselines.BASELINES[name](frames if frames is not None else load_sensor_frames(traverse_path))
    elif name in ("slam", "slam_smoothed"):
        from arcticnav.io.bag import open_traverse
        from arcticnav.localization.particle_filter import localize

        source = stream if stream is not None else open_traverse(traverse_path)
        result = localize(source, cfg, rng=np.random.default_rng(seed))
        traj = result.trajectory
        compass = result.diagnostics.get("compass")
        if odometric_out is not None:
            save_estimate(odometric_out, result.odometric)
            np.save(odometric_out.with_suffix(".compass.npy"), np.asarray(compass, dtype=bool))
        if name == "slam_smoothed":
            traj = smoothed_slam(result.odometric, compass, frames or load_sensor_frames(traverse_path), cfg)
        if landmarks_csv is not None:
            from arcticnav.io.trajectory import write_landmarks_csv

            write_landmarks_csv(landmarks_csv, result.landmarks)
            info["landmarks"] = len(result.landmarks)
        diag = getattr(result, "diagnostics", None)
        if isinstance(diag, dict):
            info["diagnostics"] = _jsonable(diag)
    else:
        raise ValueError(f"unknown estimator {name!r}; expected one of {list(ALL_ESTIMATORS)}")
    info["runtime_s"] = time.perf_counter() - t0
    return traj, info


def _jsonable(value: Any) -> Any:
    """Plain JSON values (numbers, strings, lists, dicts) of a diagnostics structure; arrays summarised."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value][:1000]
    if isinstance(value, np.ndarray):
        if value.size <= 16:
            return _jsonable(value.tolist())
        return {"shape": list(value.shape), "mean": float(np.nanmean(value)) if value.size else None}
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer, int, bool, str)) or value is None:
        return value.item() if isinstance(value, np.generic) else value
    return str(value)


# ------------------------------------------------------------------------------------------- figures

_COLOURS = {"gps_only": "tab:orange", "dead_reckoning": "tab:green", "ekf": "tab:blue", "slam": "tab:red",
            "odometry_smoothed": "tab:cyan", "slam_smoothed": "tab:purple"}


def plot_pose_panels(path: Path, truth: Trajectory, estimates: dict[str, Trajectory], *, title: str = "") -> Path:
    """Thesis Figure 47: x, y, z [m] and roll, pitch, yaw [deg] of the estimates and the truth vs time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    truth_rpy = np.degrees(quat_to_euler(truth.orientation_wxyz))
    labels = ("x [m]", "y [m]", "z [m]", "roll [deg]", "pitch [deg]", "yaw [deg]")
    for k in range(6):
        ax = axes[k % 3, k // 3]
        values = truth.position_m[:, k] if k < 3 else truth_rpy[:, k - 3]
        if k == 5:
            values = np.degrees(np.unwrap(np.radians(values)))
        ax.plot(truth.t_s, values, "k-", lw=1.5, label="truth")
        for name, est in estimates.items():
            ev = est.position_m[:, k] if k < 3 else np.degrees(quat_to_euler(est.orientation_wxyz))[:, k - 3]
            if k == 5:  # unwrap yaw next to the truth for readability
                ie, it = match_times(est.t_s, truth.t_s)
                d = (ev[ie] - values[it] + 180.0) % 360.0 - 180.0
                ax.plot(est.t_s[ie], values[it] + d, lw=0.9, color=_COLOURS.get(name), label=name)
            else:
                ax.plot(est.t_s, ev, lw=0.9, color=_COLOURS.get(name), label=name)
        ax.set_ylabel(labels[k])
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8, loc="best")
    fig.suptitle(title or "localization vs ground truth (thesis Fig. 47)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_ellipses_95(ax: Any, trajectory: Trajectory, *, every: int, colour: Any = None) -> None:
    """Horizontal 95 % ellipses (chi-square 2 dof) of ``trajectory`` every ``every`` rows on ``ax``."""
    from matplotlib.patches import Ellipse

    if trajectory.position_cov_m2 is None:
        return
    for i in range(0, len(trajectory), max(1, every)):
        cov = trajectory.position_cov_m2[i, :2, :2]
        if not np.all(np.isfinite(cov)):
            continue
        w, v = np.linalg.eigh(cov)
        w = np.sqrt(CHI2_2DOF_95 * w.clip(min=0.0))
        angle = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
        ax.add_patch(Ellipse(trajectory.position_m[i, :2], 2 * w[1], 2 * w[0], angle=angle, fill=False,
                             color=colour, lw=0.7, alpha=0.8))


def plot_map(
    path: Path,
    truth: Trajectory,
    gps_xy_m: FloatArray,
    estimates: dict[str, Trajectory],
    *,
    ellipse_every: int = 40,
    title: str = "",
) -> Path:
    """Thesis Figure 43: truth, GPS fixes, estimates and their horizontal 95 % ellipses every N frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8))
    if len(gps_xy_m):
        ax.plot(gps_xy_m[:, 0], gps_xy_m[:, 1], ".", color="0.6", ms=3, label="GPS fixes")
    ax.plot(truth.position_m[:, 0], truth.position_m[:, 1], "k-", lw=1.8, label="truth")
    for name, est in estimates.items():
        if name == "gps_only":  # the fixes themselves are on the map
            continue
        colour = _COLOURS.get(name)
        ax.plot(est.position_m[:, 0], est.position_m[:, 1], "-", lw=1.0, color=colour, label=name)
        if name != "dead_reckoning":
            draw_ellipses_95(ax, est, every=ellipse_every, colour=colour)
    return finish_enu_map(fig, ax, path, title or "localization map with 95 % ellipses (thesis Fig. 43)")


def finish_enu_map(fig: Any, ax: Any, path: Path, title: str) -> Path:
    """Equal-aspect east/north axes, grid, legend and title; save ``fig`` to ``path`` and close it."""
    import matplotlib.pyplot as plt

    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------- the study


def check_targets(runs: dict[str, dict[str, dict[str, Any]]], *, estimator: str = "slam",
                  site: str = "switchback540", reference: str = "ekf") -> dict[str, Any]:
    """The issue's acceptance targets for ``estimator`` on ``site`` (missing runs give None).

    white: mean 3D position error <= 0.5 m; markov: APE mean >= 30 % lower and RPE(10 m) mean >= 2x lower
    than ``reference``; both: median |yaw| error <= 2 deg, |roll| and |pitch| <= 1 deg, truth inside the
    95 % region 90-99 % of the time.
    """
    out: dict[str, Any] = {"estimator": estimator, "site": site, "reference": reference}
    def get(model: str, name: str) -> dict[str, Any] | None:
        run = runs.get(site, {}).get(model, {}).get(name)
        return run if run and "ape_m" in run else None  # failed runs carry only "error"

    white, markov, ref = get("white", estimator), get("markov", estimator), get("markov", reference)

    def verdict(value: float | None, ok: bool | None) -> dict[str, Any]:
        return {"value": value, "met": ok}

    if white:
        m = white["ape_m"]["mean"]
        out["white_ape_mean_le_0.5m"] = verdict(m, bool(m <= 0.5))
        bound = runs.get(site, {}).get("white", {}).get("_gps_information_bound", {})
        key = "smoothed_ape_m" if estimator in SMOOTHED_ESTIMATORS else "causal_ape_mean_m"
        if key in bound:  # what an oracle with perfect relative motion gets from the same fixes
            out["white_ape_information_bound_m"] = bound[key]
        # the same oracle's heading fitted to the fixes (white GPS only: with correlated errors a
        # least-squares fit is not the best use of the fixes, and the filter beats it on some runs)
        key = "smoothed_yaw_deg" if estimator in SMOOTHED_ESTIMATORS else "causal_yaw_median_deg"
        if key in bound:
            out["white_yaw_information_bound_deg"] = bound[key]
    if markov and ref:
        ratio = markov["ape_m"]["mean"] / ref["ape_m"]["mean"]
        out["markov_ape_ratio_le_0.7"] = verdict(ratio, bool(ratio <= 0.7))
        r = markov["rpe_10m"]["translation_m"]["mean"] / ref["rpe_10m"]["translation_m"]["mean"]
        out["markov_rpe10_ratio_le_0.5"] = verdict(r, bool(r <= 0.5))
    for model, run in (("white", white), ("markov", markov)):
        if not run:
            continue
        yaw = run["yaw_error_deg"]["median"]
        rp = max(run["roll_error_deg"]["median"], run["pitch_error_deg"]["median"])
        cov = run["coverage95"]
        out[f"{model}_median_yaw_le_2deg"] = verdict(yaw, bool(yaw <= 2.0))
        out[f"{model}_median_roll_pitch_le_1deg"] = verdict(rp, bool(rp <= 1.0))
        out[f"{model}_coverage95_in_0.90_0.99"] = verdict(cov, bool(0.90 <= cov <= 0.99))
    return out


def table6(runs: dict[str, dict[str, dict[str, Any]]], sites: Sequence[SiteSpec]) -> str:
    """The Table 6 analog as Markdown: per site and GPS model, distance and each estimator's 95 % radius
    (mean), APE mean and coverage."""
    lines = [
        (
            "| site | thesis site | terrain | GPS | distance [m] | estimator | 95 % radius mean [m] "
            "| APE mean [m] | APE xy mean [m] | RPE 10 m [m] | coverage 95 % |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for site in sites:
        for model, per_est in runs.get(site.name, {}).items():
            for name, m in per_est.items():
                if name.startswith("_") or "ape_m" not in m:
                    continue
                lines.append(
                    f"| {site.name} | {site.thesis_site} | {site.world} | {model} | "
                    f"{per_est['_distance_m']:.1f} | {name} | {m['radius95_m']['mean']:.2f} | "
                    f"{m['ape_m']['mean']:.2f} | {m['ape_xy_m']['mean']:.2f} | "
                    f"{m['rpe_10m']['translation_m']['mean']:.2f} | {m['coverage95']:.2f} |"
                )
    return "\n".join(lines) + "\n"


def save_estimate(path: Path, trajectory: Trajectory) -> Path:
    """Save a trajectory with its covariances (``.npz``; TUM files carry no covariance)."""
    arrays = {"t_s": trajectory.t_s, "position_m": trajectory.position_m,
              "orientation_wxyz": trajectory.orientation_wxyz}
    if trajectory.position_cov_m2 is not None:
        arrays["position_cov_m2"] = trajectory.position_cov_m2
    if trajectory.attitude_cov_rad2 is not None:
        arrays["attitude_cov_rad2"] = trajectory.attitude_cov_rad2
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return path


def load_compass(odometric_path: Path) -> NDArray[np.bool_] | None:
    """The per-frame visual-compass flags saved beside a SLAM run's odometric trajectory, if any."""
    path = Path(odometric_path).with_suffix(".compass.npy")
    return np.load(path) if path.is_file() else None


def load_estimate(path: Path) -> Trajectory:
    """A trajectory written by :func:`save_estimate`."""
    with np.load(path) as data:
        return Trajectory(
            t_s=data["t_s"], position_m=data["position_m"], orientation_wxyz=data["orientation_wxyz"],
            position_cov_m2=data.get("position_cov_m2"),
            attitude_cov_rad2=data.get("attitude_cov_rad2"),
        )


def _write_json_atomic(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=True))
    tmp.replace(path)


def run_localization_eval(
    out_dir: Path,
    *,
    sites: Sequence[SiteSpec] | Sequence[str] | None = None,
    gps_models: Sequence[str] = ("white", "markov"),
    estimators: Sequence[str] | None = None,
    particles: int = 100,
    seed: int = 0,
    quick: bool = False,
    on_progress: Callable[[str], None] | None = None,
    cache_dir: Path | None = None,
    figures: bool = True,
    slam_config: Any = None,
    resume: bool = False,
    gps_seeds: Sequence[int] = (),
    camera_rate_hz: float = CAMERA_RATE_HZ,
) -> dict[str, Any]:
    """The localization study (module docstring); returns the metrics written to ``metrics.json``.

    Parameters
    ----------
    out_dir : results directory (created).
    sites : SiteSpecs or names from :data:`SITES` / :data:`QUICK_SITES`; None: all of :data:`SITES`
        (or :data:`QUICK_SITES` when ``quick``).
    gps_models : GPS error models to run, of ``"white"``, ``"markov"``.
    estimators : of ``"gps_only"``, ``"dead_reckoning"``, ``"ekf"``, ``"slam"``; None: all available
        (``"slam"`` only once the SLAM filter imports). Asking for ``"slam"`` before then is an error.
    particles, seed : SLAM particle count and RNG seed.
    quick : short traverses (a smoke run of a few minutes).
    on_progress : called with one-line progress messages.
    cache_dir : where recordings are cached; default ``out/loc_traverses`` under the working directory.
    figures : write the Figure 43/47 plots of every run.
    slam_config : LocalizationConfig for ``"slam"``; None: the defaults with ``particles`` particles.
    resume : re-use an estimate already saved in ``out_dir`` (``RUN/ESTIMATOR.npz`` + ``.json``, written
        after every estimator run) instead of running the estimator again.
    gps_seeds : extra receiver seeds for a Monte Carlo over GPS errors on the first site
        (:func:`resimulate_gps`, no re-rendering), summarised under ``metrics["gps_monte_carlo"]``.
    camera_rate_hz : camera rate of the recordings (default 2 Hz; other rates are cached separately).
        The SLAM's feature map associates far more features at 5 Hz (docs/localization.md).
    """
    say = on_progress or (lambda message: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache_dir) if cache_dir is not None else Path("out") / "loc_traverses"
    pool = {s.name: s for s in (*SITES, *QUICK_SITES)}
    if sites is None:
        chosen = list(QUICK_SITES if quick else SITES)
    else:
        chosen = []
        for s in sites:
            if isinstance(s, SiteSpec):
                chosen.append(s)
            elif s in pool:
                chosen.append(pool[s])
            else:
                raise ValueError(f"unknown site {s!r}; expected one of {sorted(pool)}")
    for model in gps_models:
        if model not in ("white", "markov"):
            raise ValueError(f"unknown GPS model {model!r}; expected 'white' or 'markov'")
    names = list(estimators) if estimators is not None else list(available_estimators())
    for name in names:
        if name not in ALL_ESTIMATORS:
            raise ValueError(f"unknown estimator {name!r}; expected one of {list(ALL_ESTIMATORS)}")
    if "slam" in names and not slam_available():
        raise ValueError("estimator 'slam' asked for, but arcticnav.localization.particle_filter does not import")

    config = {
        "sites": [asdict(s) for s in chosen], "gps_models": list(gps_models), "estimators": names,
        "particles": particles, "seed": seed, "quick": quick, "cache_dir": str(cache),
        "camera_rate_hz": camera_rate_hz, "cruise_speed_mps": CRUISE_SPEED_MPS, "gps_sigma_m": GPS_SIGMA_M,
        "gps_markov_tau_s": GPS_TAU_S, "gps_rate_hz": 1.0, "rpe_delta_m": 10.0,
        "slam_config": slam_config.model_dump(mode="json") if hasattr(slam_config, "model_dump") else None,
    }
    (out / "eval_config.json").write_text(json.dumps(config, indent=1))
    runs: dict[str, dict[str, dict[str, Any]]] = {}
    metrics: dict[str, Any] = {"config": config, "runs": runs}
    main_site = chosen[0].name
    for site in chosen:
        for model in gps_models:
            say(f"{site.name}/{model}: traverse")
            traverse = ensure_traverse(cache, site, model, camera_rate_hz=camera_rate_hz)
            truth = load_truth(traverse)
            frames = load_sensor_frames(traverse)
            gps_xy = np.array([f.position_enu_m[:2] for fr in frames for f in fr.gps if f.valid]).reshape(-1, 2)
            run_dir = out / f"{site.name}_{model}"
            run_dir.mkdir(exist_ok=True)
            from arcticnav.io.trajectory import write_tum

            write_tum(run_dir / "truth.tum", truth)
            per_est: dict[str, Any] = {
                "_distance_m": float(path_distance(truth.position_m[:, :2])[-1]),
                "_frames": len(frames),
                "_duration_s": float(truth.t_s[-1] - truth.t_s[0]),
            }
            per_est["_gps_information_bound"] = gps_information_bound(truth, frames)
            runs.setdefault(site.name, {})[model] = per_est
            estimates: dict[str, Trajectory] = {}
            for name in names:
                saved = run_dir / f"{name}.npz"
                if resume and saved.is_file() and saved.with_suffix(".json").is_file():
                    say(f"{site.name}/{model}: {name} (re-used {saved})")
                    traj = load_estimate(saved)
                    info = json.loads(saved.with_suffix(".json").read_text())
                elif name == "slam_smoothed" and (run_dir / "slam_odometric.npz").is_file() and "slam" in estimates:
                    say(f"{site.name}/{model}: {name} (smoothing the filter's odometric trajectory)")
                    t0 = time.perf_counter()
                    cfg = slam_config if slam_config is not None else _slam_config(particles, model)
                    odometric_path = run_dir / "slam_odometric.npz"
                    traj = smoothed_slam(load_estimate(odometric_path), load_compass(odometric_path), frames, cfg)
                    info = {"runtime_s": time.perf_counter() - t0, "smoothed_from": "slam_odometric.npz"}
                    save_estimate(saved, traj)
                    saved.with_suffix(".json").write_text(json.dumps(info, indent=1))
                else:
                    say(f"{site.name}/{model}: {name}")
                    try:
                        traj, info = run_estimator(
                            name, traverse, frames=frames, particles=particles, seed=seed,
                            slam_config=slam_config, landmarks_csv=run_dir / "slam_landmarks.csv",
                            gps_model=model, odometric_out=run_dir / "slam_odometric.npz",
                        )
                    except Exception as exc:  # noqa: BLE001 - one failing estimator must not lose the study
                        per_est[name] = {"error": f"{type(exc).__name__}: {exc}"}
                        say(f"{site.name}/{model}: {name} failed: {per_est[name]['error']}")
                        _write_json_atomic(out / "metrics.json", metrics)
                        continue
                    save_estimate(saved, traj)
                    saved.with_suffix(".json").write_text(json.dumps(info, indent=1))
                estimates[name] = traj
                write_tum(run_dir / f"{name}.tum", traj)
                m = trajectory_metrics(traj, truth)
                m.update(info)
                per_est[name] = m
                say(f"{site.name}/{model}: {name}: APE mean {m['ape_m']['mean']:.2f} m, "
                    f"RPE10 {m['rpe_10m']['translation_m']['mean']:.2f} m, coverage {m['coverage95']:.2f}")
                metrics["targets"] = {e: check_targets(runs, estimator=e, site=main_site) for e in names}
                _write_json_atomic(out / "metrics.json", metrics)
            if figures:
                title = f"{site.name} ({site.world}, {per_est['_distance_m']:.0f} m), GPS {model}"
                shown = {k: v for k, v in estimates.items() if k != "gps_only"}
                plot_pose_panels(run_dir / "fig47_pose.png", truth, shown, title=title)
                plot_map(run_dir / "fig43_map.png", truth, gps_xy, estimates, title=title,
                         ellipse_every=max(1, len(frames) // 25))
    if gps_seeds:
        metrics["gps_monte_carlo"] = gps_monte_carlo(
            ensure_traverse_pair(cache, chosen[0], gps_models, camera_rate_hz), gps_seeds, names, particles=particles,
            seed=seed,
            slam_config=slam_config, say=say, site=chosen[0].name,
        )
        _write_json_atomic(out / "metrics.json", metrics)
    (out / "table6.md").write_text(table6(runs, chosen))
    metrics["targets"] = {e: check_targets(runs, estimator=e, site=main_site) for e in names}
    _write_json_atomic(out / "metrics.json", metrics)
    return metrics


def ensure_traverse_pair(cache: Path, site: SiteSpec, gps_models: Sequence[str],
                         camera_rate_hz: float = CAMERA_RATE_HZ) -> dict[str, Path]:
    """The cached recordings of ``site`` under each GPS model."""
    return {model: ensure_traverse(cache, site, model, camera_rate_hz=camera_rate_hz) for model in gps_models}


_MC_KEYS = ("ape_mean_m", "ape_xy_mean_m", "rpe10_mean_m", "coverage95", "yaw_median_deg")


def gps_monte_carlo(
    traverses: dict[str, Path],
    gps_seeds: Sequence[int],
    estimators: Sequence[str],
    *,
    particles: int = 100,
    seed: int = 0,
    slam_config: Any = None,
    say: Callable[[str], None] = lambda message: None,
    site: str = "",
) -> dict[str, Any]:
    """Estimators on re-drawn GPS streams of recorded traverses: per seed metrics and their mean/std.

    Also the per-seed ratios to the EKF of the SLAM filter's APE mean and RPE(10 m) mean, when both ran.
    """
    result: dict[str, Any] = {"site": site, "seeds": list(gps_seeds)}
    for model, path in traverses.items():
        truth = load_truth(path)
        frames = load_sensor_frames(path)
        gps_config, origin = traverse_gps_config(path)
        per_seed: dict[str, dict[str, dict[str, float]]] = {}
        for gps_seed in gps_seeds:
            redrawn = list(resimulate_gps(frames, truth, gps_config=gps_config, origin=origin, seed=gps_seed))
            per_seed[str(gps_seed)] = {}
            odometric: tuple[Trajectory, Any] | None = None
            for name in estimators:
                say(f"monte carlo {site}/{model} gps seed {gps_seed}: {name}")
                try:
                    if name == "slam_smoothed" and odometric is not None:  # the slam run's, smoothed
                        cfg = slam_config if slam_config is not None else _slam_config(particles, model)
                        traj = smoothed_slam(*odometric, redrawn, cfg)
                    else:
                        stream = None
                        if name in ("slam", "slam_smoothed"):
                            from arcticnav.io.bag import open_traverse

                            stream = resimulate_gps(open_traverse(path), truth, gps_config=gps_config,
                                                    origin=origin, seed=gps_seed)
                        with tempfile.TemporaryDirectory() as tmp:
                            odo_path = Path(tmp) / "odometric.npz"
                            traj, _ = run_estimator(name, path, frames=redrawn, particles=particles, seed=seed,
                                                    slam_config=slam_config, stream=stream, gps_model=model,
                                                    odometric_out=odo_path)
                            if name == "slam":
                                odometric = (load_estimate(odo_path), load_compass(odo_path))
                except Exception as exc:  # noqa: BLE001 - keep the other seeds
                    per_seed[str(gps_seed)][name] = {"error": f"{type(exc).__name__}: {exc}"}
                    continue
                m = trajectory_metrics(traj, truth)
                per_seed[str(gps_seed)][name] = {
                    "ape_mean_m": m["ape_m"]["mean"], "ape_xy_mean_m": m["ape_xy_m"]["mean"],
                    "rpe10_mean_m": m["rpe_10m"]["translation_m"]["mean"], "coverage95": m["coverage95"],
                    "yaw_median_deg": m["yaw_error_deg"]["median"],
                }
        summary: dict[str, Any] = {}
        for name in estimators:
            rows = [r[name] for r in per_seed.values() if name in r and "error" not in r[name]]
            summary[name] = {
                k: {"mean": float(np.mean([r[k] for r in rows])), "std": float(np.std([r[k] for r in rows]))}
                for k in _MC_KEYS
            } if rows else {}
        ratios = [
            (r["slam"]["ape_mean_m"] / r["ekf"]["ape_mean_m"], r["slam"]["rpe10_mean_m"] / r["ekf"]["rpe10_mean_m"])
            for r in per_seed.values()
            if "error" not in r.get("slam", {"error": 1}) and "error" not in r.get("ekf", {"error": 1})
        ]
        if ratios:
            a = np.array(ratios)
            summary["slam_over_ekf"] = {"ape": a[:, 0].tolist(), "rpe10": a[:, 1].tolist()}
        result[model] = {"per_seed": per_seed, "summary": summary}
    return result
