"""The stack end to end on one recorded traverse: localization, region of interest, slopes, terrain map.

:func:`run_stack` reads a traverse's sensors only (never ``/truth``, never ``terrain.tif``) and runs, in
the thesis's order (docs/pipeline.md):

1. **Localization** (chapter 4): the GPS-fused particle filter over the frame stream, then the
   fixed-interval GPS smoother of its odometric trajectory
   (:func:`arcticnav.localization.traverse.localize_frames`).
2. **Per camera frame** (every ``frame_stride``-th), with the estimated pose (``pose_source``: the
   smoothed whole-log estimate by default; its roll and pitch are the filter's, which the accelerometer's
   gravity direction holds, composed with the camera mount from ``/tf_static``):
   the ground-mode horizon (3.1) gives the region of interest; the dense slope field (3.2) inside it is
   projected to world slope samples (eqs 64-73), each tagged with the wheel-odometry distance travelled
   so far (``path_m``, for the attitude-error model).
3. **Terrain map** (chapter 5): the selected SLAM landmarks as elevations (eq 63), the slope samples
   gridded with their path design, and the GP (:func:`arcticnav.mapping.build.build_map`) over the path's
   bounding box plus a margin.

Outputs in ``out_dir``: ``trajectory.tum``, ``trajectory_smoothed.tum``, ``landmarks.csv``, ``map.tif``
(band 1 mean, band 2 std, the traverse's CRS), ``elevations.csv`` and ``slopes.csv`` (what ``arcticnav
map`` reads), ``map.png``, ``horizon_rows.npz``, ``roi_contact_sheet.png``, ``config.yaml`` (the resolved
configuration) and ``summary.json``. The stack never imports :mod:`arcticnav.sim` or :mod:`arcticnav.eval`.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from arcticnav.config import StackConfig, save_yaml
from arcticnav.geometry import hillshade, in_box, path_distance, quat_multiply, quat_to_matrix
from arcticnav.mapping.gp import ElevationObs, SlopeObs
from arcticnav.types import Frame, Pose, Trajectory

FloatArray = NDArray[np.float64]
ProgressFn = Callable[[str, float], None]

__all__ = ["STAGES", "FrameObservations", "StackError", "TruncatedTraverse", "camera_pose", "filter_attitude_sigma",
           "frame_alignment", "frame_observations", "landmark_shifts_by_time", "map_bounds", "placement_variance_m2",
           "run_stack"]

#: The stages reported to ``on_progress(stage, fraction)``, in order.
STAGES = ("localize", "roi + slopes", "map", "outputs")

#: Overlay colours of the ROI contact sheet (RGB).
_ROI_TINT = np.array([40, 200, 80], dtype=np.float64)


class StackError(ValueError):
    """The traverse cannot be run through the stack (no frames, no GPS, ...): one line says why."""


# ------------------------------------------------------------------------------------------ pieces


def camera_pose(body_position_m: FloatArray, body_orientation_wxyz: FloatArray, mount: Pose) -> Pose:
    """World pose of ``camera_optical`` from the body pose in world ENU and the ``base_link`` mount."""
    r_body = quat_to_matrix(body_orientation_wxyz)
    q = quat_multiply(body_orientation_wxyz, mount.orientation_wxyz)
    return Pose(np.asarray(body_position_m, np.float64) + r_body @ mount.position_m, q / np.linalg.norm(q))


@dataclass(frozen=True)
class FrameObservations:
    """What one camera frame gives the map: its horizon and its world slope samples.

    ``rows``: (W,) first ground row per column (the ROI); ``degraded``: the horizon fell back;
    ``slope_xy_m`` (K, 2), ``slope_dzdxy`` (K, 2) [m/m], ``slope_var`` (K, 2) [(m/m)^2]: world samples;
    ``roi_fraction``: share of the image in the ROI; ``slope_fraction``: share of the ROI with a slope.
    """

    rows: FloatArray
    degraded: bool
    slope_xy_m: FloatArray
    slope_dzdxy: FloatArray
    slope_var: FloatArray
    roi_fraction: float
    slope_fraction: float
    mask: NDArray[np.bool_] | None = field(default=None, repr=False)


def frame_observations(frame: Frame, body: Pose, *, config: StackConfig,
                       previous_rows: FloatArray | None = None, keep_mask: bool = False) -> FrameObservations:
    """Region of interest and world slope samples of one frame at the estimated body pose ``body``.

    The horizon (thesis 3.1.4) is extracted in ground mode with the camera's world pose, whose flat-ground
    horizon weights the candidates (eq 16); the dense slope field (3.2.3) is estimated inside it relative
    to gravity and projected (eqs 64-73) on the rover's local ground plane (eq 70: through the contact
    point, normal the rover's up axis).
    """
    from arcticnav.mapping.observations import slope_samples_from_camera
    from arcticnav.vision.horizon import extract_horizon
    from arcticnav.vision.slope import dense_slopes

    cam = camera_pose(body.position_m, body.orientation_wxyz, frame.camera_in_base)
    horizon = extract_horizon(frame.image, mode="ground", camera=frame.camera, pose=cam,
                              previous_rows=previous_rows)
    r_body = quat_to_matrix(body.orientation_wxyz)
    up = r_body[:, 2]
    ground_point = body.position_m - config.localization.base_above_ground_m * up
    height = float(np.dot(cam.position_m - ground_point, up))
    field_ = dense_slopes(frame.image, horizon.mask, camera=frame.camera, camera_orientation_wxyz=cam.orientation_wxyz,
                          camera_height_m=max(height, 0.05))
    var = field_.variance_deg2.astype(np.float64) + config.slope_sigma_floor_deg**2
    xy, dzdxy, svar = slope_samples_from_camera(
        field_.slope_deg, var, camera=frame.camera, camera_position_m=cam.position_m,
        camera_orientation_wxyz=cam.orientation_wxyz, ground_point_m=ground_point, ground_normal=up,
        stride_px=config.slope_stride_px, min_range_m=config.slope_min_range_m,
        max_range_m=config.slope_max_range_m, along_ray_std=config.slope_along_ray_std,
    )
    ok = np.all(np.isfinite(xy), 1) & np.all(np.isfinite(dzdxy), 1) & np.all(np.isfinite(svar), 1)
    roi = float(horizon.mask.mean())
    n_roi = int(horizon.mask.sum())
    slope_frac = float(np.isfinite(field_.slope_deg).sum() / n_roi) if n_roi else 0.0
    return FrameObservations(np.asarray(horizon.rows, np.float64), bool(horizon.degraded), xy[ok], dzdxy[ok],
                             svar[ok], roi, slope_frac, horizon.mask if keep_mask else None)


def map_bounds(path_xy_m: FloatArray, *, margin_m: float, resolution_m: float) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) [m]: the path's bounding box plus ``margin_m``, on multiples of the cell."""
    xy = np.asarray(path_xy_m, np.float64).reshape(-1, 2)
    xy = xy[np.all(np.isfinite(xy), 1)]
    if xy.size == 0:
        raise StackError("no finite path position: cannot place the map")
    lo, hi = xy.min(0) - margin_m, xy.max(0) + margin_m
    lo = np.floor(lo / resolution_m) * resolution_m
    hi = np.maximum(np.ceil(hi / resolution_m) * resolution_m, lo + resolution_m)
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def frame_alignment(source: Trajectory, target: Trajectory) -> FloatArray:
    """The mean horizontal shift (2,) [m] from ``source`` positions to ``target``'s over their common times.

    The SLAM landmarks are estimated in the live filter's frame; the smoothed trajectory places the rover
    (and so the slopes) in a frame shifted by the GPS fusion: this moves the landmarks with it. Only the
    horizontal mean shift: a rotation fitted over a short path is ill-conditioned (15 deg on a 6 m drive)
    and the smoothed height is no better than the filter's.
    """
    _t, diff = _position_differences(source, target)
    return np.mean(diff[:, :2], axis=0) if len(diff) else np.zeros(2)


def _position_differences(source: Trajectory, target: Trajectory) -> tuple[FloatArray, FloatArray]:
    """(K,) times and (K, 3) ``target - source`` positions [m] at the poses both trajectories hold."""
    _common, i_s, i_t = np.intersect1d(np.round(source.t_s, 6), np.round(target.t_s, 6), return_indices=True)
    return source.t_s[i_s], target.position_m[i_t] - source.position_m[i_s]


def filter_attitude_sigma(traj: Trajectory) -> float | None:
    """Per-axis roll/pitch std [rad] the particle filter claims: sqrt(mean over frames of (var_x + var_y) / 2).

    ``attitude_cov_rad2`` (N, 3, 3) is the cloud's spread as small rotations about the world axes; its
    horizontal (x, y) diagonal is the roll/pitch uncertainty the slopes inherit. None without covariances.
    """
    cov = traj.attitude_cov_rad2
    if cov is None or len(cov) == 0:
        return None
    c = np.asarray(cov, np.float64)
    v = 0.5 * (c[:, 0, 0] + c[:, 1, 1])
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v))) if v.size else None


class TruncatedTraverse:
    """The first ``until_s`` seconds of a traverse: its frames stamped <= ``until_s``, and nothing after.

    Each frame carries the GPS, odometry and IMU messages up to its own stamp, so stopping the frame
    stream stops every sensor there (``gps_fixes()`` is cut the same way). ``len()`` is exact once the
    frames were iterated; before that it is the bag's count scaled by ``until_s / duration`` (progress only).
    Everything else (``camera``, ``origin``, ``path``, ...) is the wrapped traverse's.
    """

    def __init__(self, traverse: Any, until_s: float) -> None:
        if not (math.isfinite(until_s) and until_s > 0):
            raise ValueError(f"until_s must be a positive number of seconds, got {until_s!r}")
        self._traverse = traverse
        self.until_s = float(until_s)
        self._count: int | None = None

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "_traverse":  # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self._traverse, name)

    def __len__(self) -> int:
        if self._count is not None:
            return self._count
        n = len(self._traverse)
        odom = self._traverse.odometry()
        duration = float(odom[-1].t_s) if odom else 0.0
        return n if duration <= self.until_s or duration <= 0 else max(1, math.ceil(n * self.until_s / duration))

    def __iter__(self) -> Any:
        count = 0
        for frame in self._traverse:
            if frame.t_s > self.until_s + 1e-9:
                break
            count += 1
            yield frame
        self._count = count

    def gps_fixes(self) -> list[Any]:
        """The ``/gps/fix`` messages stamped <= ``until_s``."""
        return [f for f in self._traverse.gps_fixes() if f.t_s <= self.until_s + 1e-9]


def landmark_shifts_by_time(ids: NDArray[np.int64], issued: NDArray[np.int64], source: Trajectory,
                            target: Trajectory) -> FloatArray:
    """(M, 3) shift [m] of each landmark from ``source``'s frame to ``target``'s, at its creation time.

    ``issued`` (N,) is the filter's count of landmark ids issued up to each of ``source``'s N estimates
    (``SlamResult.diagnostics["landmarks_issued"]``; ids are issued in order), so landmark ``i`` was
    created at the first estimate with ``issued > i``. Its shift is ``target - source`` position there
    (x, y and z), interpolated in time onto ``target``'s poses. Unlike the mean shift of
    :func:`frame_alignment`, this follows a difference that drifts along a long traverse (800 s: the live
    filter's height error wanders over 7 m while the smoothed one stays within 0.3 m of constant).
    """
    issued = np.asarray(issued, np.int64)
    if issued.shape != source.t_s.shape:
        raise ValueError(f"issued must have one count per estimate ({source.t_s.shape}), got {issued.shape}")
    ids = np.asarray(ids, np.int64)
    t, diff = _position_differences(source, target)
    if t.size == 0 or ids.size == 0:
        return np.zeros((ids.size, 3))
    created = np.minimum(np.searchsorted(issued, ids, side="right"), issued.size - 1)
    t_created = source.t_s[created]
    return np.column_stack([np.interp(t_created, t, diff[:, k]) for k in range(3)])


def _moved_landmarks(lm: Any, shift_m: FloatArray) -> Any:
    """Landmarks moved by one (2,) horizontal shift or per-landmark (M, 3) shifts."""
    from arcticnav.types import LandmarkMap

    shifted = lm.position_m.copy()
    shift = np.asarray(shift_m, np.float64)
    if shift.ndim == 1:
        shifted[:, :2] += shift
    else:
        shifted += shift
    return LandmarkMap(lm.ids.copy(), shifted, lm.covariance_m2.copy(), lm.initial_range_m.copy())


def _path_elevations(traj: Trajectory, *, spacing_m: float, base_above_ground_m: float) -> ElevationObs:
    """Ground heights under the estimated path every ``spacing_m`` of travel (the map's fallback datum)."""
    p = traj.position_m
    s = path_distance(p[:, :2])
    picks = np.unique(np.searchsorted(s, np.arange(0.0, s[-1] + 1e-9, spacing_m)).clip(0, len(s) - 1))
    var = (np.asarray(traj.position_cov_m2)[picks, 2, 2] if traj.position_cov_m2 is not None
           else np.full(picks.size, 25.0))
    return ElevationObs(p[picks, :2], p[picks, 2] - base_above_ground_m, np.maximum(var, 1e-4))


# ------------------------------------------------------------------------------------------ the run


def run_stack(traverse_dir: str | Path, out_dir: str | Path, *, config: StackConfig | None = None,
              on_progress: ProgressFn | None = None) -> dict:
    """Run the stack on a recorded traverse and write its outputs; returns the summary (``summary.json``).

    Parameters
    ----------
    traverse_dir : a traverse directory (``bag/`` + ``traverse.yaml``) or its bag.
    out_dir : output directory (created).
    config : StackConfig (default ``StackConfig()``).
    on_progress : ``(stage, fraction)``, stage one of :data:`STAGES`, fraction in [0, 1].

    Raises
    ------
    StackError (a ValueError)
        No camera frames, no valid GPS fix, or an unreadable traverse. A map that cannot be built (too
        few landmarks and slopes) is not an error: it is skipped and ``summary["skipped"]["map"]`` says why.
    """
    from arcticnav.io.bag import open_traverse
    from arcticnav.io.trajectory import write_landmarks_csv, write_tum
    from arcticnav.localization.traverse import localize_frames

    cfg = config or StackConfig()
    report: ProgressFn = on_progress or (lambda _stage, _fraction: None)
    traverse: Any = open_traverse(traverse_dir)
    out = Path(out_dir)
    if len(traverse) == 0:
        raise StackError(f"{traverse.bag_path}: no camera frames on /camera/image/compressed")
    if cfg.until_s is not None:  # the map as early in the traverse as until_s: every sensor stops there
        traverse = TruncatedTraverse(traverse, cfg.until_s)
        first = next(iter(traverse._traverse.odometry()), None)
        if first is not None and cfg.until_s < first.t_s:
            raise StackError(f"until_s = {cfg.until_s:g} s is before the log's first odometry ({first.t_s:.2f} s)")
    out.mkdir(parents=True, exist_ok=True)
    if not any(f.valid for f in traverse.gps_fixes()):
        raise StackError(f"{traverse.bag_path}: no valid GPS fix on /gps/fix (the stack needs GPS to place the rover)")
    # the traverse's rated GPS sigma unless the configuration names one
    loc_cfg = cfg.localization
    if "gps_sigma_rated_m" not in loc_cfg.model_fields_set and math.isfinite(traverse.gps_sigma_rated_m) \
            and traverse.gps_sigma_rated_m > 0:
        loc_cfg = loc_cfg.model_copy(update={"gps_sigma_rated_m": traverse.gps_sigma_rated_m})
    cfg = cfg.model_copy(update={"localization": loc_cfg})
    save_yaml(cfg, out / "config.yaml")
    timings: dict[str, float] = {}
    skipped: dict[str, str] = {}
    summary: dict[str, Any] = {"traverse": str(traverse.path), "out": str(out), "complete": False,
                               "timings_s": timings, "skipped": skipped}

    def checkpoint() -> None:  # after each stage: an interrupted run leaves a readable summary
        (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))

    # 1. localization (thesis ch. 4): particle filter, then the GPS smoother of its odometric estimate
    t0 = time.perf_counter()
    try:
        loc = localize_frames(traverse, loc_cfg, rng=np.random.default_rng(cfg.seed), n_frames=len(traverse),
                              on_progress=lambda f: report("localize", f))
    except ValueError as exc:
        if cfg.until_s is None:
            raise
        raise StackError(f"{traverse.bag_path}: until_s = {cfg.until_s:g} s: {exc}") from exc
    live, smoothed = loc.slam.trajectory, loc.fusion.smoothed
    write_tum(out / "trajectory.tum", live)
    write_tum(out / "trajectory_smoothed.tum", smoothed)
    write_landmarks_csv(out / "landmarks.csv", loc.slam.landmarks)
    timings["localize_s"] = time.perf_counter() - t0
    report("localize", 1.0)
    poses = smoothed if cfg.pose_source == "smoothed" else live
    summary["localization"] = {
        "frames": len(live), "skipped_frames": traverse.skipped_frames, "landmarks": len(loc.slam.landmarks),
        "gps_fixes": len(loc.gps_xy_m), "particles": loc_cfg.particles,
        "gps_sigma_rated_m": loc_cfg.gps_sigma_rated_m, "pose_source": cfg.pose_source,
        "odometry_scale_error_frac": loc.fusion.scale_error,
        "t_end_s": float(live.t_s[-1]), "until_s": cfg.until_s,
        "path_length_m": float(path_distance(poses.position_m[:, :2])[-1]),
        "filter_attitude_sigma_deg": _degrees(filter_attitude_sigma(live)),
    }
    if cfg.until_s is not None:
        skipped["after_until_s"] = (f"the log after until_s = {cfg.until_s:g} s: {len(live)} of "
                                    f"{len(traverse._traverse)} camera frames used")
    checkpoint()

    # 2. per frame: region of interest (3.1), dense slopes inside it (3.2), world slope samples (eqs 64-73)
    t0 = time.perf_counter()
    vision = _vision_pass(traverse, poses, cfg, report)
    timings["roi_slopes_s"] = time.perf_counter() - t0
    report("roi + slopes", 1.0)
    np.savez_compressed(out / "horizon_rows.npz", t_s=vision["t_s"], frame_index=vision["index"],
                        rows=vision["rows"].astype(np.float32), degraded=vision["degraded"],
                        height_px=np.int64(traverse.camera.height_px), width_px=np.int64(traverse.camera.width_px))
    if cfg.frame_stride > 1:
        skipped["roi_frames"] = (f"ROI and slopes on every {cfg.frame_stride}th frame (frame_stride): "
                                 f"{len(vision['t_s'])} of {len(live)}")
    if traverse.skipped_frames:
        skipped["undecodable_frames"] = f"{traverse.skipped_frames} images could not be decoded or had the wrong size"
    if vision["no_pose"]:
        skipped["frames_without_pose"] = f"{vision['no_pose']} frames had no pose in the trajectory"
    summary["roi"] = {
        "frames": len(vision["t_s"]), "frame_stride": cfg.frame_stride, "odometry_distance_m": vision["distance_m"],
        "degraded_frames": int(np.sum(vision["degraded"])),
        "roi_fraction_median": _median(vision["roi_fraction"]),
        "slope_fraction_of_roi_median": _median(vision["slope_fraction"]),
    }
    checkpoint()

    # 3. terrain map (ch. 5): landmark elevations (eq 63), gridded slopes with their path design, the GP
    t0 = time.perf_counter()
    report("map", 0.0)
    map_info = _terrain_map(loc, poses, vision, traverse.origin, cfg, out, skipped)
    timings["map_s"] = time.perf_counter() - t0
    report("map", 1.0)
    map_elevations_xy = map_info.pop("elevations_xy", np.zeros((0, 2)))
    map_slopes_xy = map_info.pop("slopes_xy", np.zeros((0, 2)))
    summary["map"] = map_info
    checkpoint()

    # 4. figures
    t0 = time.perf_counter()
    report("outputs", 0.0)
    _roi_contact_sheet(out / "roi_contact_sheet.png", vision["sheet"])
    if map_info.get("written"):
        _map_figure(out / "map.png", out / "map.tif", poses, map_elevations_xy, map_slopes_xy, map_info)
    timings["figures_s"] = time.perf_counter() - t0
    report("outputs", 1.0)

    outputs = ["trajectory.tum", "trajectory_smoothed.tum", "landmarks.csv", "horizon_rows.npz",
               "roi_contact_sheet.png", "config.yaml", "summary.json"]
    if map_info.get("written"):
        outputs += ["map.tif", "elevations.csv", "slopes.csv" if map_info["slope_nodes"] else None, "map.png"]
    summary.update({"complete": True, "outputs": [o for o in outputs if o]})
    checkpoint()
    return _jsonable(summary)


def _degrees(rad: float | None) -> float | None:
    return None if rad is None else math.degrees(rad)


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


def _vision_pass(traverse: Any, poses: Trajectory, cfg: StackConfig, report: ProgressFn) -> dict[str, Any]:
    """Second pass over the frames: horizon, slopes and world samples at the estimated poses."""
    n = len(traverse)
    t_pose = poses.t_s
    n_run = (n + cfg.frame_stride - 1) // cfg.frame_stride  # frames the ROI runs on
    picks = np.linspace(0, max(n_run - 1, 0), min(cfg.contact_sheet_frames, n_run)).round().astype(int)
    wanted_sheet = {int(p) * cfg.frame_stride for p in picks} if cfg.contact_sheet_frames else set()
    res: dict[str, Any] = {"t_s": [], "index": [], "rows": [], "degraded": [], "roi_fraction": [],
                           "slope_fraction": [], "xy": [], "dzdxy": [], "var": [], "path_m": [], "sheet": [],
                           "no_pose": 0}
    total = 0.0
    last: FloatArray | None = None
    previous: FloatArray | None = None
    for k, frame in enumerate(traverse):
        for m in frame.odometry:  # the travelled distance (wheel odometry), over every frame
            p = np.asarray(m.position_m, np.float64)[:2]
            if np.all(np.isfinite(p)):
                if last is not None:
                    total += float(np.hypot(*(p - last)))
                last = p
        report("roi + slopes", min(1.0, (k + 1) / max(n, 1)))
        if k % cfg.frame_stride:
            continue
        j = int(np.argmin(np.abs(t_pose - frame.t_s)))
        if abs(t_pose[j] - frame.t_s) > 1e-3:
            res["no_pose"] += 1  # the filter skipped this frame
            continue
        body = Pose(poses.position_m[j], poses.orientation_wxyz[j])
        keep = k in wanted_sheet
        obs = frame_observations(frame, body, config=cfg, previous_rows=previous, keep_mask=keep)
        previous = obs.rows
        res["t_s"].append(frame.t_s)
        res["index"].append(frame.index)
        res["rows"].append(obs.rows)
        res["degraded"].append(obs.degraded)
        res["roi_fraction"].append(obs.roi_fraction)
        res["slope_fraction"].append(obs.slope_fraction)
        res["xy"].append(obs.slope_xy_m)
        res["dzdxy"].append(obs.slope_dzdxy)
        res["var"].append(obs.slope_var)
        res["path_m"].append(np.full(len(obs.slope_xy_m), total))
        if keep:
            res["sheet"].append((frame.t_s, frame.image, obs.rows, obs.mask))
    w = traverse.camera.width_px
    res["distance_m"] = total
    res["rows"] = np.array(res["rows"], np.float64).reshape(-1, w)
    for key in ("t_s", "index", "degraded"):
        res[key] = np.asarray(res[key])
    for key, width in (("xy", 2), ("dzdxy", 2), ("var", 2), ("path_m", None)):
        parts = res[key]
        shape = (0, width) if width else (0,)
        res[key] = np.concatenate(parts) if parts else np.zeros(shape)
    return res


def _terrain_map(loc: Any, poses: Trajectory, vision: dict[str, Any], origin: Any, cfg: StackConfig, out: Path,
                 skipped: dict[str, str]) -> dict[str, Any]:
    """Elevation and slope observations, the GP map and its files; returns the summary's ``map`` part."""
    from arcticnav.io.geotiff import write_map_tif
    from arcticnav.io.observations import write_columns
    from arcticnav.mapping.build import build_map
    from arcticnav.mapping.observations import LandmarkSelection, grid_slopes, select_landmarks

    mcfg = cfg.mapping
    if cfg.attitude_sigma_source == "filter" and mcfg.attitude_sigma is not None:
        # the particle cloud's own roll/pitch std, never below the configured floor
        own = filter_attitude_sigma(loc.slam.trajectory)
        if own is not None:
            mcfg = mcfg.model_copy(update={"attitude_sigma": max(own, mcfg.attitude_sigma)})
    bounds = map_bounds(poses.position_m[:, :2], margin_m=cfg.map_margin_m, resolution_m=mcfg.resolution_m)
    info: dict[str, Any] = {"bounds": list(bounds), "resolution_m": mcfg.resolution_m, "written": False,
                            "attitude_sigma": mcfg.attitude_sigma, "attitude_corr_m": mcfg.attitude_corr_m,
                            "attitude_sigma_source": cfg.attitude_sigma_source, "use_slopes": cfg.use_slopes,
                            "optimize": mcfg.optimize}
    # elevations: SLAM landmarks with a compact ellipsoid, initialised far enough (thesis 5.3), in the map
    lm = loc.slam.landmarks
    if cfg.pose_source == "smoothed" and len(lm):  # into the frame the slopes were placed in
        shift = frame_alignment(loc.slam.trajectory, poses)
        info["landmark_shift_xy_m"] = [float(v) for v in shift]
        info["landmark_alignment"] = cfg.landmark_alignment
        if cfg.landmark_alignment == "by_time":
            shifts = landmark_shifts_by_time(lm.ids, loc.slam.diagnostics["landmarks_issued"],
                                             loc.slam.trajectory, poses)
            info["landmark_shift_m_rms"] = [float(v) for v in np.sqrt(np.mean(shifts**2, axis=0))]
            lm = _moved_landmarks(lm, shifts)
        else:
            lm = _moved_landmarks(lm, shift)
    selection = LandmarkSelection(mcfg.landmark_max_sigma_m, mcfg.landmark_min_init_range_m)
    elevations: ElevationObs | None = None
    info["landmarks_total"] = len(lm)
    if len(lm):
        ok = np.all(np.isfinite(lm.position_m), 1) & np.all(np.isfinite(lm.covariance_m2), (1, 2))
        keep = np.zeros(len(lm), dtype=bool)
        keep[ok] = select_landmarks(lm.covariance_m2[ok], lm.initial_range_m[ok], selection=selection)
        keep &= in_box(lm.position_m[:, :2], bounds)
        info["landmarks_selected"] = int(keep.sum())
        if keep.sum() >= cfg.min_landmarks:
            elevations = ElevationObs(lm.position_m[keep, :2], lm.position_m[keep, 2], lm.covariance_m2[keep, 2, 2])
            info["elevation_source"] = "landmarks"
    else:
        info["landmarks_selected"] = 0
    # slopes: samples averaged on the 5 m grid, with the attitude-bias design along the travelled distance
    slopes: SlopeObs | None = None
    xy, g, v, s = vision["xy"], vision["dzdxy"], vision["var"], vision["path_m"]
    info["slope_samples"] = len(xy)
    info["slope_nodes"] = 0
    if not cfg.use_slopes:
        skipped["slopes"] = "use_slopes = false: the map from the elevations alone"
        xy = xy[:0]
    if len(xy):
        in_map = in_box(xy, bounds)
        xy, g, v, s = xy[in_map], g[in_map], v[in_map], s[in_map]
    if len(xy):
        with_path = mcfg.attitude_sigma is not None
        nodes = grid_slopes(xy, g, v, spacing_m=mcfg.slope_grid_spacing_m, radius_m=mcfg.slope_grid_radius_m,
                            error_correlation=mcfg.slope_error_correlation,
                            path_m=s if with_path else None, knot_spacing_m=cfg.slope_knot_spacing_m)
        if len(nodes.xy) >= cfg.min_slope_nodes:
            slopes = nodes
            info["slope_nodes"] = len(nodes.xy)
        else:
            skipped["slopes"] = f"only {len(nodes.xy)} slope grid nodes (< min_slope_nodes = {cfg.min_slope_nodes})"
    elif cfg.use_slopes:
        skipped["slopes"] = "no slope sample inside the map (no textured ground in the regions of interest)"
    if elevations is None:
        why = (f"{info['landmarks_selected']} of {len(lm)} landmarks pass the selection (1-sigma <= "
               f"{selection.max_sigma_m} m, initialised beyond {selection.min_init_range_m} m; "
               f"min_landmarks = {cfg.min_landmarks})")
        if cfg.elevation_fallback == "path":
            elevations = _path_elevations(poses, spacing_m=cfg.path_elevation_spacing_m,
                                          base_above_ground_m=cfg.localization.base_above_ground_m)
            info["elevation_source"] = "path"
            skipped["landmark_elevations"] = why + ": the map is anchored on the ground under the estimated path"
        else:
            skipped["map"] = why + " and elevation_fallback = 'skip': no map written"
            return info
    info["elevations"] = len(elevations.z)
    map_cfg = mcfg if slopes is not None or mcfg.attitude_sigma is None else mcfg.model_copy(
        update={"attitude_sigma": None})  # the attitude model needs slopes
    info["attitude_sigma"] = map_cfg.attitude_sigma  # the one the map used
    grid, build_info = build_map(elevations, slopes, bounds, config=map_cfg)
    mean, std_gp = np.asarray(grid.mean), np.asarray(grid.std)
    info["hyperparameters"] = {k: build_info.get(k) for k in ("kernel", "elevation_noise_scale", "slope_noise_scale")}
    # the map is placed by the GPS: its datum (height) error is shared by every cell, and its horizontal
    # placement error moves the relief under the cells by about |grad mean| * sigma_h
    datum, sigma_h = _georeference_sigma_m(loc.fixes, cfg)
    std = np.sqrt(std_gp**2 + datum**2 + placement_variance_m2(mean, sigma_h, mcfg.resolution_m,
                                                               mode=cfg.placement_term))
    write_map_tif(out / "map.tif", mean, std, bounds=bounds, resolution_m=mcfg.resolution_m, origin=origin)
    write_columns(out / "elevations.csv", {"x_m": elevations.xy[:, 0], "y_m": elevations.xy[:, 1],
                                           "z_m": elevations.z, "var_m2": np.broadcast_to(elevations.var,
                                                                                         elevations.z.shape)})
    if slopes is not None:
        cols = {"x_m": slopes.xy[:, 0], "y_m": slopes.xy[:, 1], "dzdx": slopes.dzdxy[:, 0],
                "dzdy": slopes.dzdxy[:, 1], "var": np.mean(np.broadcast_to(slopes.var, slopes.dzdxy.shape), axis=1)}
        if slopes.path_weights is not None:  # a node's mean travelled distance (the hat weights' centre)
            cols["path_m"] = slopes.path_weights @ slopes.path_knots_m
        write_columns(out / "slopes.csv", cols)
    info.update({"written": True, "cells": [int(mean.shape[1]), int(mean.shape[0])],
                 "mean_m_range": [float(np.nanmin(mean)), float(np.nanmax(mean))],
                 "std_m_median": float(np.nanmedian(std)), "gp_std_m_median": float(np.nanmedian(std_gp)),
                 "datum_sigma_m": datum, "horizontal_sigma_m": sigma_h, "kernel": build_info.get("kernel"),
                 "gp_seconds": build_info.get("seconds"), "elevations_xy": elevations.xy,
                 "slopes_xy": np.zeros((0, 2)) if slopes is None else slopes.xy})
    return info


def placement_variance_m2(mean_m: FloatArray, sigma_h_m: float, resolution_m: float, *,
                          mode: str = "gradient") -> FloatArray:
    """Variance [m^2] a horizontal placement error N(0, sigma_h^2 I) adds to each cell of a map ``mean_m``.

    ``"gradient"``: the linearisation ``sigma_h^2 |grad mean|^2``. ``"window"``: the expectation over the
    shift itself, ``E[(mean(x + d) - mean(x))^2]`` = ``G*mean^2 - 2 mean G*mean + mean^2`` with ``G`` the
    Gaussian of the shift (std ``sigma_h``): exact for the mean surface where the shift is not small
    against its curvature (the 5-10 m of a consumer GPS against hummocks of tens of metres).
    """
    z = np.asarray(mean_m, np.float64)
    if sigma_h_m <= 0:
        return np.zeros_like(z)
    if mode == "gradient":
        dzdy, dzdx = np.gradient(z, resolution_m)
        return sigma_h_m**2 * (dzdx**2 + dzdy**2)
    if mode == "window":
        from scipy.ndimage import gaussian_filter

        s = sigma_h_m / resolution_m
        return np.maximum(gaussian_filter(z**2, s, mode="nearest") - 2.0 * z * gaussian_filter(z, s, mode="nearest")
                          + z**2, 0.0)
    raise ValueError(f"placement mode must be 'gradient' or 'window', got {mode!r}")


def _georeference_sigma_m(fixes: list[Any], cfg: StackConfig) -> tuple[float, float]:
    """(vertical, horizontal per-axis) std [m] of where the GPS places the map.

    A consumer receiver's error is correlated over minutes (``gps_height_correlation_s``), so a short
    traverse averages few independent errors: ``sigma / sqrt(max(1, duration / correlation))``, with
    ``sigma`` the median of the fixes' ``sqrt(cov_zz)`` (sigma_rated * VDOP, DESIGN.md), resp. ``sqrt(cov_xx)``.
    With ``placement_sigma = "per_fix"`` the horizontal one is not divided: each part of the map is displaced
    by the receiver's error when it was seen, whose marginal std is the fixes' own however long the log.
    """
    good = [f for f in fixes if f.valid and np.all(np.isfinite(np.diag(f.covariance_enu_m2)))]
    if not good:
        return 0.0, 0.0
    cov = np.array([np.diag(f.covariance_enu_m2) for f in good])
    sigma = np.sqrt(np.maximum(np.median(cov, axis=0), 0.0))
    duration = float(good[-1].t_s - good[0].t_s)
    shrink = math.sqrt(max(1.0, duration / cfg.gps_height_correlation_s))
    shrink_h = shrink if cfg.placement_sigma == "averaged" else 1.0
    return float(sigma[2] / shrink), float(np.sqrt(0.5 * (sigma[0] ** 2 + sigma[1] ** 2)) / shrink_h)


# ------------------------------------------------------------------------------------------ figures


def _map_figure(path: Path, tif: Path, poses: Trajectory, elevations_xy: FloatArray, slopes_xy: FloatArray,
                info: dict[str, Any]) -> None:
    """Mean (hillshade + contours) and std panels with the estimated path and the map's elevations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arcticnav.io.geotiff import read_map_tif

    m = read_map_tif(tif)
    xmin, xmax, ymin, ymax = m.bounds
    extent = (xmin, xmax, ymin, ymax)
    res = m.resolution_m
    xs = xmin + res * (0.5 + np.arange(m.mean_m.shape[1]))
    ys = ymax - res * (0.5 + np.arange(m.mean_m.shape[0]))
    fig, axes = plt.subplots(1, 2, figsize=(14, 6.5))
    ax = axes[0]
    shade = hillshade(m.mean_m[::-1], res)[::-1]  # the raster is north-up, hillshade wants south-up rows
    ax.imshow(shade, extent=extent, cmap="gray", vmin=0, vmax=1.2)
    im = ax.imshow(m.mean_m, extent=extent, cmap="terrain", alpha=0.45)
    cs = ax.contour(xs, ys, m.mean_m, levels=15, colors="k", linewidths=0.4, alpha=0.6)
    ax.clabel(cs, fontsize=6, fmt="%.0f")
    fig.colorbar(im, ax=ax, shrink=0.8, label="mean elevation [m]")
    ax.set_title("terrain map: posterior mean")
    ax2 = axes[1]
    datum = float(info.get("datum_sigma_m") or 0.0)
    relief_std = np.sqrt(np.maximum(m.std_m**2 - datum**2, 0.0))
    im2 = ax2.imshow(relief_std, extent=extent, cmap="magma")
    fig.colorbar(im2, ax=ax2, shrink=0.8, label="std [m]")
    ax2.set_title(f"posterior std of the relief (map.tif band 2 adds the datum's {datum:.1f} m)")
    exy = np.asarray(elevations_xy).reshape(-1, 2)
    sxy = np.asarray(slopes_xy).reshape(-1, 2)
    for a in axes:
        if len(sxy):
            a.plot(sxy[:, 0], sxy[:, 1], "+", ms=4, color="tab:orange", label=f"slope nodes ({len(sxy)})")
        if len(exy):
            a.plot(exy[:, 0], exy[:, 1], ".", ms=2, color="tab:blue",
                   label=f"elevations ({info.get('elevation_source')}, {len(exy)})")
        a.plot(poses.position_m[:, 0], poses.position_m[:, 1], "-", color="tab:red", lw=1.5, label="estimated path")
        a.set_xlim(xmin, xmax)
        a.set_ylim(ymin, ymax)
        a.set_xlabel("east [m]")
        a.set_ylabel("north [m]")
        a.set_aspect("equal")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"arcticnav run: GP terrain map, {info.get('slope_nodes', 0)} slope nodes, "
                 f"attitude model sigma={info.get('attitude_sigma')}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _roi_contact_sheet(path: Path, shots: list[tuple[float, NDArray[np.uint8], FloatArray, NDArray[np.bool_]]],
                       cols: int = 4) -> None:
    """A few frames with the region of interest tinted and the horizon drawn."""
    if not shots:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = math.ceil(len(shots) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.1 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (t_s, image, horizon_rows, mask) in zip(axes.ravel(), shots, strict=False):
        shown = image.astype(np.float64)
        shown[mask] = 0.7 * shown[mask] + 0.3 * _ROI_TINT
        ax.imshow(shown.astype(np.uint8))
        ax.plot(np.arange(horizon_rows.size), horizon_rows - 0.5, color="yellow", lw=1.0)
        ax.set_title(f"t = {t_s:5.1f} s", fontsize=9)
    fig.suptitle("region of interest (green) and horizon (yellow), ground mode", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items() if not isinstance(v, np.ndarray) or v.size < 64}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
