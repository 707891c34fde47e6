"""GPS-fused FastSLAM particle filter with inverse-depth landmarks (thesis 4.3, Algorithm 1).

Each of N particles holds a ``base_link`` pose (world ENU position, Hamilton quaternion), an odometry
scale factor, a log weight and its own map of inverse-depth landmarks, each a 3x3 EKF (eqs 40-41).
One camera frame runs the steps of Algorithm 1:

1. sample the new pose of every particle from the odometry (or commands) motion model (eqs 35-38);
2. accelerometer (beyond the thesis, its future work): roll and pitch are drawn from their posterior
   given the gravity direction and the particle weighted by its predictive likelihood (or, with
   ``accelerometer_proposal=False``, only weighted);
3. predict every active landmark's pixel and innovation covariance, associate features by the 3-sigma
   gate then the descriptor distance (4.3.6) -- or, with ``association="track"`` (the default), by the
   gate and the track id of a feature tracker (:mod:`arcticnav.vision.tracks`: the feature of the track
   that created a landmark is its one candidate, and a landmark ends with its track) -- update the
   associated landmark EKFs and weight by eq 47, ``p_missing`` for landmarks in view but unobserved and
   ``p_new`` for unassociated features;
4. create landmarks from unassociated features (with tracks: of tracks without a landmark) on the local
   ground plane (eqs 42-46);
5. GPS: weight every particle by each fix (eqs 48-50, ``gps_fusion="weight"``), or (default,
   ``"eskf"``) correct the drift shared by all particles with a small error-state Kalman filter
   (:class:`arcticnav.localization.gps.GpsOffsetFilter`) and move the particles with their maps;
6. normalise the log weights, resample systematically when the ESS falls below the threshold;
7. cull landmarks behind the camera (Algorithm 2) and archive them for the terrain map.

Two departures from the thesis, both because the per-feature likelihoods of eq 47 are not independent
(one pose error moves every feature): the visual log-likelihood is tempered so that it lowers the ESS
by ``vision_min_ess_frac`` at most per frame (otherwise one particle takes all the weight every
frame); and the global offset, which the camera cannot see, is estimated by the error-state filter
rather than by selecting particles, which resampling on the visual weights leaves without diversity.

Storage: landmark *slots* are shared by all particles. A slot is created for one feature of one frame
and keeps that feature's descriptor; each particle holds its own estimate of it (or none) in
preallocated ``(N, S, ...)`` arrays. Association therefore computes descriptor distances once per frame,
and resampling is one vectorised gather of those arrays (no per-particle Python objects to copy).
The filter state has a fixed size; only the archive of culled landmarks grows, by one row (112 bytes)
per landmark observed at least ``min_observations_export`` times, unless an ``archive_sink`` takes the
culled landmarks as they retire (e.g. to append them to a file): then the memory is flat.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from arcticnav.config import CompassConfig, LocalizationConfig
from arcticnav.geometry import quat_from_euler, quat_multiply, quat_to_euler, quat_to_matrix, wrap_angle
from arcticnav.localization.association import (
    DEFAULT_MAX_DISTANCE,
    descriptor_distances,
    ekf_update,
    nearest_candidates,
    predict_and_gate,
    resolve_conflicts,
    track_candidates,
)
from arcticnav.localization.gps import GpsOffsetFilter, gps_log_likelihood, usable
from arcticnav.localization.landmarks import behind_camera_active, initialize, to_euclidean
from arcticnav.localization.motion import (
    MotionIncrement,
    MotionNoise,
    attitude_from_gravity,
    command_increment,
    gravity_log_likelihood,
    gravity_proposal,
    odometry_increment,
    sample_motion,
)
from arcticnav.types import (
    CameraModel,
    Frame,
    GpsFix,
    LandmarkMap,
    Odometry,
    Pose,
    Trajectory,
    VelocityCommand,
)
from arcticnav.vision import compass
from arcticnav.vision.features import Features, detect_features
from arcticnav.vision.tracks import FeatureTracker, Tracks

FloatArray = NDArray[np.float64]

GRAVITY_MPS2 = 9.80665
#: Landmarks nearer to infinity than this inverse depth are not exported (no usable position) [1/m].
MIN_EXPORT_RHO = 1.0 / 500.0


# --------------------------------------------------------------------------------------------------
# Resampling and weights
# --------------------------------------------------------------------------------------------------


def effective_sample_size(weights: FloatArray) -> float:
    """ESS = 1 / sum(w^2) of normalised weights."""
    w = np.asarray(weights, dtype=np.float64)
    return float(1.0 / np.sum(w * w))


def normalize_log_weights(log_weights: FloatArray) -> FloatArray:
    """Normalised weights (sum 1) from log weights; non-finite entries get zero weight.

    If every entry is non-finite the weights are uniform (no particle is preferred).
    """
    lw = np.asarray(log_weights, dtype=np.float64)
    finite = np.isfinite(lw)
    if not finite.any():
        return np.full(lw.shape, 1.0 / lw.size)
    w = np.where(finite, np.exp(lw - np.max(lw[finite])), 0.0)
    return w / np.sum(w)


def tempering_exponent(
    log_weights: FloatArray, log_likelihood: FloatArray, *, max_exponent: float, min_ess: float | None,
    iterations: int = 20,
) -> float:
    """Largest exponent ``b <= max_exponent`` with ``ESS(w * L^b) >= min(min_ess, ESS(w))`` (bisection).

    Likelihood tempering: the per-feature likelihoods of eq 47 are treated as independent, which they
    are not (one pose error moves every feature), so their product is far too peaked and one particle
    would take all the weight every frame. Tempering keeps the ESS at ``min_ess`` so the particle set
    keeps the spread that the GPS weighting needs. Returns ``max_exponent`` when ``min_ess`` is None or
    already met.
    """
    if min_ess is None or max_exponent <= 0:
        return float(max_exponent)
    def ess(b: float) -> float:
        return effective_sample_size(normalize_log_weights(log_weights + b * log_likelihood))
    target = min(min_ess, 0.999 * ess(0.0))
    if ess(max_exponent) >= target:
        return float(max_exponent)
    lo, hi = 0.0, float(max_exponent)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if ess(mid) >= target:
            lo = mid
        else:
            hi = mid
    return lo


def systematic_resample(weights: FloatArray, rng: np.random.Generator) -> NDArray[np.intp]:
    """Systematic resampling: N indices, particle i drawn ``floor(N w_i)`` or ``ceil(N w_i)`` times.

    One uniform offset ``u ~ U[0, 1/N)`` and the comb ``u + k / N`` over the cumulative weights.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.size == 0 or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("weights must be a non-empty 1-D array of finite non-negative numbers, not all 0")
    n = w.size
    cumulative = np.cumsum(w / w.sum())
    cumulative[-1] = 1.0
    comb = (rng.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(cumulative, comb, side="right"), n - 1).astype(np.intp)


# --------------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseEstimate:
    """Weighted particle mean and spread at one frame (base_link in world ENU)."""

    t_s: float
    position_m: FloatArray  # (3,)
    orientation_wxyz: FloatArray  # (4,)
    position_cov_m2: FloatArray  # (3, 3)
    attitude_cov_rad2: FloatArray  # (3, 3), small rotation about the world axes
    ess: float
    active_landmarks: float  # weighted mean count per particle
    associated: float  # weighted mean associated features per particle
    features: int
    resampled: bool
    vision_exponent: float = 1.0
    # the same pose in the odometric frame (before the shared GPS corrections) and the particle spread alone
    odometric_position_m: FloatArray | None = None
    odometric_orientation_wxyz: FloatArray | None = None
    spread_position_cov_m2: FloatArray | None = None
    spread_attitude_cov_rad2: FloatArray | None = None


@dataclass(frozen=True)
class SlamResult:
    """Output of :func:`localize`.

    ``trajectory``: one row per camera frame (t = frame time), base_link in world ENU, weighted mean
    pose, ``position_cov_m2`` and ``attitude_cov_rad2`` from the particle spread.
    ``landmarks``: every landmark observed at least ``min_observations_export`` times and not at
    infinity, as the particle-weighted mean estimate when it left the active set (culled, dropped, or
    at the end), world ENU; its covariance is the landmark EKFs' plus their spread over particles plus
    the shared frame offset's (``gps_fusion="eskf"``), which every landmark of that time shares.
    ``diagnostics``: per-frame arrays (``ess``, ``active_landmarks``,
    ``associated``, ``features``, ``resampled``, ``ms_per_frame``) and scalars (``initial_yaw_rad``,
    ``initial_yaw_sigma_rad``, ``init_frames``, ``bad_frames``). ``odometric``: the same weighted mean
    in the odometric frame, i.e. before the shared GPS corrections of ``gps_fusion="eskf"`` (what vision
    and odometry alone estimate, drifting), with the particle spread as its covariance; the input of
    :func:`arcticnav.localization.smoother.fuse_gps`.
    """

    trajectory: Trajectory
    landmarks: LandmarkMap
    diagnostics: dict = field(default_factory=dict)
    odometric: Trajectory | None = None


# --------------------------------------------------------------------------------------------------
# The filter
# --------------------------------------------------------------------------------------------------


class ParticleFilter:
    """FastSLAM 1.0 with inverse-depth landmarks and GPS weighting; one :meth:`step` per camera frame.

    Parameters
    ----------
    config : LocalizationConfig
    camera : CameraModel
    camera_in_base : Pose, base_link -> camera_optical mounting
    rng : numpy.random.Generator
    initial_position_m : (3,) world ENU start position of base_link
    initial_position_cov_m2 : (3, 3) its covariance
    initial_orientation_wxyz : (4,) start orientation
    initial_attitude_sigma_rad : (3,) 1-sigma of roll, pitch, yaw about the body axes
    t0_s : time of the initial state
    archive_sink : called with each batch of culled landmarks (a :class:`LandmarkMap`) instead of keeping
        them in memory; :meth:`landmark_map` then holds only the landmarks still active
    """

    def __init__(
        self,
        config: LocalizationConfig,
        camera: CameraModel,
        camera_in_base: Pose,
        *,
        rng: np.random.Generator,
        initial_position_m: FloatArray,
        initial_position_cov_m2: FloatArray,
        initial_orientation_wxyz: FloatArray,
        initial_attitude_sigma_rad: FloatArray,
        t0_s: float = 0.0,
        archive_sink: Callable[[LandmarkMap], None] | None = None,
    ) -> None:
        p0 = np.asarray(initial_position_m, dtype=np.float64).reshape(3)
        cov0 = np.asarray(initial_position_cov_m2, dtype=np.float64).reshape(3, 3)
        if not (np.all(np.isfinite(p0)) and np.all(np.isfinite(cov0))):
            raise ValueError("initial position and covariance must be finite")
        n, s = config.particles, config.max_landmarks
        self.config = config
        self.camera = camera
        self._rng = rng
        self._t_base_cam = np.asarray(camera_in_base.position_m, dtype=np.float64)
        self._r_base_cam = quat_to_matrix(camera_in_base.orientation_wxyz)
        self._noise = MotionNoise(
            config.sigma_v_mps, config.sigma_v_frac, config.sigma_w_radps, config.sigma_position_m,
            config.sigma_attitude_rad, config.odometry_scale_walk_frac, config.sigma_w_frac,
        )
        sig = np.asarray(initial_attitude_sigma_rad, dtype=np.float64).reshape(3).copy()
        self.gps_filter: GpsOffsetFilter | None = None
        if config.gps_fusion == "eskf":  # the start uncertainty lives in the shared offset filter
            self.gps_filter = GpsOffsetFilter(
                cov0, float(sig[2]), drift_frac=config.drift_sigma_m_per_sqrt_m, drift_min_m=config.drift_sigma_min_m,
                yaw_drift_rad_per_m=config.drift_yaw_sigma_rad_per_sqrt_m,
                bias_tau_s=config.gps_markov_tau_s if config.gps_error_model == "markov" else None,
                white_sigma_m=config.gps_white_sigma_m, sigma_rated_m=config.gps_sigma_rated_m,
            )
            cov0 = np.eye(3) * min(1e-4, float(np.trace(cov0)) / 3)
            sig[2] = min(sig[2], np.radians(0.1))
        # particle poses
        chol = np.linalg.cholesky(cov0 + 1e-12 * np.eye(3))
        self.positions_m = p0[None, :] + rng.standard_normal((n, 3)) @ chol.T
        d = rng.standard_normal((n, 3)) * sig
        dq = np.array([quat_from_euler(*row) for row in d])
        self.orientations_wxyz = quat_multiply(np.asarray(initial_orientation_wxyz, dtype=np.float64)[None], dq)
        self.odometry_scale = 1.0 + config.odometry_scale_sigma_frac * rng.standard_normal(n)
        self.log_weights = np.zeros(n)
        # landmark slots (shared) and per-particle landmark EKFs
        self.slot_alive = np.zeros(s, dtype=bool)
        self.slot_ids = np.full(s, -1, dtype=np.int64)
        self.slot_track_ids = np.full(s, -1, dtype=np.int64)  # association="track": the creating track
        self.slot_last_seen = np.zeros(s, dtype=np.int64)  # frame count when last associated (any particle)
        self._frame_count = 0
        self.slot_descriptors: NDArray | None = None
        self._norm: int | None = None
        self.lm = np.zeros((n, s, 3))
        self.lm_cov = np.zeros((n, s, 3, 3))
        self.lm_origin = np.zeros((n, s, 3))
        self.lm_range0 = np.zeros((n, s))
        self.lm_active = np.zeros((n, s), dtype=bool)
        self.lm_obs = np.zeros((n, s), dtype=np.int32)
        self.lm_miss = np.zeros((n, s), dtype=np.int32)
        self._next_id = 0
        self._vision_exponent = float(config.vision_weight_exponent)
        self._intrinsics = np.array([camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px])
        self._size = np.array([float(camera.width_px), float(camera.height_px)])
        self._buffers = {
            "feature": np.full((n, s), -1, dtype=np.intp), "d2": np.zeros((n, s)),
            "visible": np.zeros((n, s), dtype=bool), "uv": np.zeros((n, s, 2)), "jac": np.zeros((n, s, 2, 3)),
            "zinv": np.zeros((n, s, 2, 2)), "logdet": np.zeros((n, s)), "behind": np.zeros((n, s), dtype=bool),
        }
        self._archive: list[LandmarkMap] = []
        self._archive_sink = archive_sink
        self._archived = 0
        # the rigid GPS corrections applied so far, composed: world <- odometric frame (yaw about z, shift)
        self._frame_yaw_rad = 0.0
        self._frame_shift_m = np.zeros(3)
        self._t_s = float(t0_s)
        self._last_odometry: Odometry | None = None
        self._last_command: VelocityCommand | None = None

    # ---- geometry helpers ------------------------------------------------------------------------

    def _camera_poses(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(N, 3) camera positions, (N, 3, 3) camera->world rotations, (N, 3, 3) body->world rotations."""
        r_wb = quat_to_matrix(self.orientations_wxyz)
        cam = self.positions_m + r_wb @ self._t_base_cam
        return cam, r_wb @ self._r_base_cam, r_wb

    def weights(self) -> FloatArray:
        return normalize_log_weights(self.log_weights)

    # ---- one frame --------------------------------------------------------------------------------

    def step(
        self, frame: Frame, features: Features | None, compass_yaw_rad: float | None = None,
        track_ids: NDArray[np.int64] | None = None,
    ) -> PoseEstimate:
        """Run Algorithm 1 for one camera frame (its image is not read; ``features`` are its features).

        ``compass_yaw_rad``: the body yaw change since the previous frame measured by the visual compass
        (:mod:`arcticnav.vision.compass`); it replaces the odometry's yaw change in the motion model.
        ``track_ids``: (J,) distinct track ids of the features (a :class:`arcticnav.vision.tracks.Tracks`);
        with them a feature is associated with the landmark of its track (gated, eq 47) instead of by
        descriptor (``config.association = "track"`` in :func:`localize`).
        """
        cfg = self.config
        # 1. motion model (eqs 35-38)
        self._predict(frame, compass_yaw_rad)
        # 2. accelerometer gravity direction weighting (beyond the thesis)
        if cfg.accelerometer:
            self._weight_gravity(frame)
        # 3-4. landmark prediction, association, EKF update, weights (eq 47), new landmarks (eqs 42-46)
        associated = np.zeros(cfg.particles)
        n_features = 0
        if track_ids is not None:
            track_ids = np.asarray(track_ids, dtype=np.int64).reshape(-1)
            if features is None or track_ids.shape[0] != len(features):
                raise ValueError("step: track_ids must give one id per feature")
            self._end_lost_tracks(track_ids)
        if features is not None and len(features) > 0 and np.all(np.isfinite(features.points_px)):
            n_features = len(features)
            associated = self._observe(features, track_ids)
        # 5. GPS weighting (eqs 48-50), or the shared error-state filter
        if self.gps_filter is None:
            for fix in frame.gps:
                self._weight_gps(fix)
        else:
            self._fuse_gps(frame.gps)
        # 6. normalise, estimate, resample (SIR)
        w = self.weights()
        ess = effective_sample_size(w)
        estimate = self._estimate(w, frame.t_s, ess, associated, n_features)
        resampled = ess < cfg.ess_threshold_frac * cfg.particles
        if resampled:
            self._resample(systematic_resample(w, self._rng))
        else:
            self.log_weights = np.log(np.maximum(w, 1e-300))
        # 7. cull landmarks behind the camera (Algorithm 2)
        self._cull()
        self._t_s = float(frame.t_s)
        self._frame_count += 1
        return replace(estimate, resampled=bool(resampled), vision_exponent=self._vision_exponent)

    def _predict(self, frame: Frame, compass_yaw_rad: float | None = None) -> None:
        cfg = self.config
        odo = odometry_increment(self._last_odometry, frame.odometry)
        cmd = command_increment(self._last_command, frame.commands, frame.t_s)
        usable_odometry = [o for o in frame.odometry if np.all(np.isfinite(o.position_m))]
        if usable_odometry:
            self._last_odometry = usable_odometry[-1]
        usable_commands = [c for c in frame.commands if np.isfinite(c.linear_mps) and np.isfinite(c.angular_radps)]
        if usable_commands:
            self._last_command = usable_commands[-1]
        first, second = (odo, cmd) if cfg.motion_source == "odometry" else (cmd, odo)
        increment = first or second or MotionIncrement(0.0, 0.0, max(frame.t_s - self._t_s, 0.0))
        noise = self._noise
        yaw_drift = None
        if compass_yaw_rad is not None and np.isfinite(compass_yaw_rad):
            # the camera measured the turn: its noise replaces the odometry's yaw-rate noise and slip
            increment = replace(increment, yaw_change_rad=float(compass_yaw_rad))
            noise = replace(noise, sigma_w_radps=cfg.compass.sigma_rad / max(increment.dt_s, 1e-3), sigma_w_frac=0.0)
            yaw_drift = cfg.compass.yaw_drift_rad_per_sqrt_m
        if self._noise.scale_walk_frac > 0:
            self.odometry_scale = self.odometry_scale + self._noise.scale_walk_frac * self._rng.standard_normal(
                cfg.particles
            )
        before = self.weights() @ self.positions_m
        self.positions_m, self.orientations_wxyz = sample_motion(
            self.positions_m, self.orientations_wxyz, increment, noise, self._rng,
            odometry_scale=self.odometry_scale,
        )
        if self.gps_filter is not None:
            self.gps_filter.predict(self.weights() @ self.positions_m - before, frame.t_s - self._t_s,
                                    yaw_drift_rad_per_m=yaw_drift)
        else:
            self._gauge_jitter(abs(increment.distance_m), yaw_drift)

    def _gauge_jitter(self, distance_m: float, yaw_drift_rad_per_sqrt_m: float | None = None) -> None:
        """Move each particle *with its map* by a small random rigid transform (beyond the thesis).

        A translation, or a yaw about the particle, applied to a particle's pose and all its landmarks
        together changes no predicted pixel (inverse-depth origins move with it, azimuths turn with it),
        so the camera cannot see it; only the GPS weighting can. The jitter models the slow drift of the
        visual-odometric frame and keeps the particle set spread in exactly the directions the GPS
        corrects, which resampling on the (much sharper) visual weights would otherwise collapse.
        """
        cfg = self.config
        n = cfg.particles
        sigma_t = max(cfg.drift_sigma_m_per_sqrt_m * np.sqrt(distance_m), cfg.drift_sigma_min_m)
        drift = cfg.drift_yaw_sigma_rad_per_sqrt_m if yaw_drift_rad_per_sqrt_m is None else yaw_drift_rad_per_sqrt_m
        sigma_yaw = drift * np.sqrt(distance_m)
        if sigma_t <= 0 and sigma_yaw <= 0:
            return
        shift = sigma_t * self._rng.standard_normal((n, 3)) * np.array([1.0, 1.0, 0.5])
        dyaw = sigma_yaw * self._rng.standard_normal(n)
        self._move_rigidly(shift, dyaw, self.positions_m)

    def _track_frame(self, shift_m: FloatArray, dyaw_rad: float, pivot_m: FloatArray) -> None:
        """Compose one shared correction (yaw ``dyaw_rad`` about ``pivot_m``, then ``shift_m``) into the
        world <- odometric transform, so the uncorrected (odometric) trajectory can be reported."""
        c, s = np.cos(dyaw_rad), np.sin(dyaw_rad)
        rel = self._frame_shift_m - pivot_m
        turned = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        self._frame_shift_m = turned + pivot_m + shift_m
        self._frame_yaw_rad = float(wrap_angle(self._frame_yaw_rad + dyaw_rad))

    def odometric_pose(self, position_m: FloatArray, orientation_wxyz: FloatArray) -> tuple[FloatArray, FloatArray]:
        """A world pose expressed in the odometric frame: the frame before every shared GPS correction.

        The corrections are rigid motions of all particles with their maps, which no camera measurement
        sees, so this trajectory is what vision and odometry alone estimate, in the filter's start frame;
        :func:`arcticnav.localization.smoother.fuse_gps` fuses it with the fixes afterwards.
        """
        c, s = np.cos(-self._frame_yaw_rad), np.sin(-self._frame_yaw_rad)
        rel = np.asarray(position_m, dtype=np.float64) - self._frame_shift_m
        p = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        qz = np.array([np.cos(-0.5 * self._frame_yaw_rad), 0.0, 0.0, np.sin(-0.5 * self._frame_yaw_rad)])
        return p, quat_multiply(qz, np.asarray(orientation_wxyz, dtype=np.float64))

    def _move_rigidly(self, shift_m: FloatArray, dyaw_rad: FloatArray, pivots_m: FloatArray) -> None:
        """Turn each particle and its map by ``dyaw_rad`` (N,) about the world z axis through ``pivots_m``
        (N, 3), then translate both by ``shift_m`` (N, 3). No predicted pixel changes."""
        n = self.config.particles
        shift = np.broadcast_to(np.asarray(shift_m, dtype=np.float64), (n, 3))
        dyaw = np.broadcast_to(np.asarray(dyaw_rad, dtype=np.float64), (n,))
        pivots = np.broadcast_to(np.asarray(pivots_m, dtype=np.float64), (n, 3))
        if np.any(dyaw != 0):
            c, s = np.cos(dyaw), np.sin(dyaw)
            for arr in (self.lm_origin, self.positions_m[:, None, :]):
                rel = arr - pivots[:, None, :]
                x = c[:, None] * rel[..., 0] - s[:, None] * rel[..., 1]
                y = s[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]
                arr[..., 0] = pivots[:, None, 0] + x
                arr[..., 1] = pivots[:, None, 1] + y
            self.lm[..., 1] = wrap_angle(self.lm[..., 1] + dyaw[:, None])
            qz = np.zeros((n, 4))
            qz[:, 0], qz[:, 3] = np.cos(0.5 * dyaw), np.sin(0.5 * dyaw)
            self.orientations_wxyz = quat_multiply(qz, self.orientations_wxyz)
        self.positions_m = self.positions_m + shift
        self.lm_origin += shift[:, None, :]

    def _weight_gravity(self, frame: Frame) -> None:
        cfg = self.config
        samples = [s.linear_acceleration_mps2 for s in frame.imu if np.all(np.isfinite(s.linear_acceleration_mps2))]
        if not samples:
            return
        f = np.mean(np.asarray(samples, dtype=np.float64), axis=0)
        if abs(np.linalg.norm(f) - GRAVITY_MPS2) > cfg.accel_reject_mps2:
            return
        if cfg.accelerometer_proposal:
            self.orientations_wxyz, log_w = gravity_proposal(
                self.orientations_wxyz, f, self._rng, sigma_prior_rad=cfg.sigma_attitude_rad,
                sigma_mps2=cfg.accel_sigma_mps2,
            )
        else:
            log_w = gravity_log_likelihood(self.orientations_wxyz, f, sigma_mps2=cfg.accel_sigma_mps2, dof=cfg.accel_dof)
        self.log_weights = self.log_weights + log_w

    def _weight_gps(self, fix: GpsFix) -> None:
        ll = gps_log_likelihood(self.positions_m, fix, sigma_rated_m=self.config.gps_sigma_rated_m)
        if ll is not None:
            self.log_weights = self.log_weights + self.config.gps_weight_exponent * ll

    def _fuse_gps(self, fixes: list[GpsFix]) -> None:
        w = self.weights()
        mean = w @ self.positions_m
        dp = self.positions_m - mean
        spread = (w[:, None] * dp).T @ dp
        if not any(self.gps_filter.update(fix, mean, spread) for fix in fixes):
            return
        shift, dyaw = self.gps_filter.take_correction()
        self._move_rigidly(shift, dyaw, mean)
        self._track_frame(shift, dyaw, mean)

    def _end_lost_tracks(self, track_ids: NDArray[np.int64]) -> None:
        """Retire (archive) the slots whose track is not among this frame's: a lost track never returns."""
        alive = np.flatnonzero(self.slot_alive)
        if alive.size == 0:
            return
        lost = alive[~np.isin(self.slot_track_ids[alive], track_ids)]
        if lost.size:
            self._retire(lost)

    def _observe(self, features: Features, track_ids: NDArray[np.int64] | None = None) -> FloatArray:
        cfg = self.config
        n, s_count = cfg.particles, cfg.max_landmarks
        j_count = len(features)
        if track_ids is None:  # (association by track id does not use descriptors)
            if self._norm is None:
                self._norm = features.norm
                self.slot_descriptors = np.zeros((s_count, features.descriptors.shape[1]),
                                                 dtype=features.descriptors.dtype)
            elif features.norm != self._norm or features.descriptors.shape[1] != self.slot_descriptors.shape[1]:
                raise ValueError("feature descriptors changed kind during the run")
        cam, r_wc, r_wb = self._camera_poses()
        unassociated = np.ones((n, j_count), dtype=bool)
        associated_count = np.zeros(n)
        log_lik = np.zeros(n)
        if self.slot_alive.any():
            # predicted measurements and the gate (eqs 40-41, 4.3.6), fused in one compiled pass
            if track_ids is None:
                max_d = cfg.max_descriptor_distance or DEFAULT_MAX_DISTANCE[self._norm]
                dist = descriptor_distances(self.slot_descriptors, features.descriptors, self._norm)
                cand, _ = nearest_candidates(dist, cfg.gate_candidates, max_distance=max_d)
                cand[~self.slot_alive] = -1
            else:  # the one candidate of a slot is its track's feature: no two slots share one
                cand = track_candidates(self.slot_track_ids, self.slot_alive, track_ids)
            b = self._buffers
            predict_and_gate(
                self.lm, self.lm_cov, self.lm_origin, self.lm_active, cam, r_wc, self._intrinsics, self._size,
                cfg.pixel_sigma_px**2, features.points_px, cand, cfg.gate_sigma**2,
                b["feature"], b["d2"], b["visible"], b["uv"], b["jac"], b["zinv"], b["logdet"],
            )
            feature_of_slot, d2, visible = b["feature"], b["d2"], b["visible"]
            # one landmark per feature and particle: the lower descriptor distance, then d^2, wins
            if track_ids is None:
                resolve_conflicts(feature_of_slot, d2, dist, j_count)
            hit = feature_of_slot >= 0
            pn, ps = np.nonzero(hit)
            if pn.size:
                pj = feature_of_slot[pn, ps]
                # association probability (eq 47), before the update
                log_p = -0.5 * d2[pn, ps] - np.log(2.0 * np.pi) - 0.5 * b["logdet"][pn, ps]
                log_lik += np.bincount(pn, weights=log_p, minlength=n)
                # landmark EKF update (Algorithm 1)
                ekf_update(self.lm, self.lm_cov, pn, ps, pj, b["uv"], b["jac"], b["zinv"], features.points_px,
                           cfg.pixel_sigma_px**2)
                self.lm_obs[pn, ps] += 1
                self.slot_last_seen[ps] = self._frame_count
                unassociated[pn, pj] = False
                associated_count = np.bincount(pn, minlength=n).astype(np.float64)
            missed = visible & ~hit
            # unobserved landmarks keep their state; p_missing for those in view
            log_lik += missed.sum(axis=1) * np.log(cfg.p_missing)
            self.lm_miss = np.where(hit, 0, self.lm_miss + missed)
            self.lm_active &= self.lm_miss < cfg.miss_limit
        log_lik += unassociated.sum(axis=1) * np.log(cfg.p_new)
        self._vision_exponent = tempering_exponent(
            self.log_weights, log_lik, max_exponent=cfg.vision_weight_exponent,
            min_ess=None if cfg.vision_min_ess_frac is None
            else cfg.vision_min_ess_frac * effective_sample_size(self.weights()),
        )
        self.log_weights = self.log_weights + self._vision_exponent * log_lik
        new = unassociated.mean(axis=0) > 0.5
        if track_ids is not None:  # a track that has a landmark is not a new one, associated or not
            new &= ~np.isin(track_ids, self.slot_track_ids[self.slot_alive])
        self._create_landmarks(features, new, unassociated, cam, r_wc, r_wb, track_ids)
        return associated_count

    def _create_landmarks(
        self, features: Features, new: NDArray[np.bool_], unassociated: NDArray[np.bool_], cam: FloatArray,
        r_wc: FloatArray, r_wb: FloatArray, track_ids: NDArray[np.int64] | None = None,
    ) -> None:
        cfg = self.config
        wanted = np.flatnonzero(new)[: cfg.max_new_landmarks]
        free = np.flatnonzero(~self.slot_alive)
        if len(free) < len(wanted):  # full: recycle the least recently seen slots not seen this frame
            stale = np.flatnonzero(self.slot_alive & (self.slot_last_seen < self._frame_count))
            oldest = stale[np.argsort(self.slot_last_seen[stale], kind="stable")][: len(wanted) - len(free)]
            if oldest.size:
                self._retire(oldest)
                free = np.flatnonzero(~self.slot_alive)
        count = min(len(free), len(wanted))
        if count == 0:
            return
        feats = wanted[:count]
        slots = free[:count]
        up = r_wb[:, :, 2]
        ground = self.positions_m - cfg.base_above_ground_m * up
        tilt_deg = cfg.rho_tilt_sigma_deg
        lm, cov, r0 = initialize(
            features.points_px[feats][None], cam[:, None], r_wc[:, None], up[:, None], ground[:, None],
            self.camera, pixel_sigma_px=cfg.pixel_sigma_px, rho_sigma_frac=cfg.rho_sigma_frac,
            rho_far_sigma_per_m=cfg.rho_far_sigma_per_m, max_range_m=cfg.max_init_range_m,
            tilt_sigma_rad=(float(np.radians(tilt_deg[0])), float(np.radians(tilt_deg[1]))),
            forward_axes=r_wb[:, None, :, 0],
        )
        self.lm[:, slots] = lm
        self.lm_cov[:, slots] = cov
        self.lm_origin[:, slots] = cam[:, None, :]
        self.lm_range0[:, slots] = r0
        self.lm_active[:, slots] = unassociated[:, feats]
        self.lm_obs[:, slots] = 1
        self.lm_miss[:, slots] = 0
        self.slot_alive[slots] = True
        self.slot_last_seen[slots] = self._frame_count
        self.slot_ids[slots] = np.arange(self._next_id, self._next_id + count)
        self._next_id += count
        if track_ids is None:
            self.slot_descriptors[slots] = features.descriptors[feats]
        else:
            self.slot_track_ids[slots] = track_ids[feats]

    def _estimate(
        self, w: FloatArray, t_s: float, ess: float, associated: FloatArray, n_features: int
    ) -> PoseEstimate:
        mean = w @ self.positions_m
        dp = self.positions_m - mean
        pos_cov = (w[:, None] * dp).T @ dp
        q = self.orientations_wxyz
        ref = q[np.argmax(w)]
        signs = np.where(q @ ref < 0, -1.0, 1.0)
        q_mean = (w * signs) @ q
        q_mean /= np.linalg.norm(q_mean)
        q_inv = q_mean * np.array([1.0, -1.0, -1.0, -1.0])
        dq = quat_multiply(q * signs[:, None], q_inv[None])  # world-frame small rotations
        rot = 2.0 * dq[:, 1:] * np.sign(dq[:, :1] + 1e-300)
        att_cov = (w[:, None] * rot).T @ rot
        active = float(w @ self.lm_active.sum(axis=1))
        odo_p, odo_q = self.odometric_pose(mean, q_mean)
        spread_pos, spread_att = pos_cov, att_cov
        if self.gps_filter is not None:
            pos_cov = pos_cov + self.gps_filter.position_cov_m2
            att_cov = att_cov.copy()
            att_cov[2, 2] += self.gps_filter.yaw_var_rad2
        return PoseEstimate(
            t_s=float(t_s), position_m=mean, orientation_wxyz=q_mean, position_cov_m2=pos_cov,
            attitude_cov_rad2=att_cov, ess=ess, active_landmarks=active, associated=float(w @ associated),
            features=n_features, resampled=False, odometric_position_m=odo_p, odometric_orientation_wxyz=odo_q,
            spread_position_cov_m2=spread_pos, spread_attitude_cov_rad2=spread_att,
        )

    def _resample(self, index: NDArray[np.intp]) -> None:
        """Gather every per-particle array by ``index`` (maps are array rows, not objects)."""
        self.positions_m = self.positions_m[index]
        self.orientations_wxyz = self.orientations_wxyz[index]
        self.odometry_scale = self.odometry_scale[index]
        for name in ("lm", "lm_cov", "lm_origin", "lm_range0", "lm_active", "lm_obs", "lm_miss"):
            setattr(self, name, getattr(self, name)[index])
        self.log_weights = np.zeros(self.config.particles)

    def _cull(self) -> None:
        alive = np.flatnonzero(self.slot_alive)
        if alive.size == 0:
            return
        cam, r_wc, _ = self._camera_poses()
        behind_all = self._buffers["behind"]
        behind_camera_active(self.lm, self.lm_origin, self.lm_active, cam, np.ascontiguousarray(r_wc[:, :, 2]),
                             float(self.config.cull_distance_m), behind_all)
        behind = behind_all[:, alive]
        was_active = self.lm_active[:, alive]
        now_active = was_active & ~behind
        self.lm_active[:, alive] = now_active
        dead = ~now_active.any(axis=0)
        if dead.any():
            self._retire(alive[dead], was_active[:, dead])

    def _retire(self, slots: NDArray[np.intp], was_active: NDArray[np.bool_] | None = None) -> None:
        """Archive ``slots`` (as active in ``was_active``, default: now) and free them."""
        self._archive_slots(slots, self.lm_active[:, slots] if was_active is None else was_active)
        self.slot_alive[slots] = False
        self.lm_active[:, slots] = False

    def _archive_slots(self, slots: NDArray[np.intp], was_active: NDArray[np.bool_]) -> None:
        """Archive the weighted-mean world estimates of dying slots (kept, or handed to the sink)."""
        for batch in self._weighted_estimates(slots, was_active):
            self._archived += len(batch)
            if self._archive_sink is None:
                self._archive.append(batch)
            else:
                self._archive_sink(batch)

    def _weighted_estimates(self, slots: NDArray[np.intp], was_active: NDArray[np.bool_]) -> list[LandmarkMap]:
        """The weighted-mean world estimates of ``slots`` observed often enough (none or one batch)."""
        cfg = self.config
        w = self.weights()
        rho = self.lm[:, slots, 2]
        usable_lm = was_active & (rho > MIN_EXPORT_RHO) & (self.lm_obs[:, slots] >= cfg.min_observations_export)
        wm = w[:, None] * usable_lm
        total = wm.sum(axis=0)
        keep = total > 0
        if not keep.any():
            return []
        slots, wm, total = slots[keep], wm[:, keep], total[keep]
        lm = self.lm[:, slots].copy()
        lm[..., 2] = np.maximum(lm[..., 2], MIN_EXPORT_RHO)
        pos, cov = to_euclidean(lm, self.lm_cov[:, slots], self.lm_origin[:, slots])
        wn = wm / total
        mean = np.einsum("ns,nsi->si", wn, pos)
        dp = pos - mean[None]
        spread = np.einsum("ns,nsi,nsj->sij", wn, dp, dp)
        cov_mean = np.einsum("ns,nsij->sij", wn, cov) + spread
        if self.gps_filter is not None:  # the world position also carries the frame's offset uncertainty
            cov_mean = cov_mean + self.gps_filter.position_cov_m2[None]
        r0 = np.einsum("ns,ns->s", wn, np.where(np.isfinite(self.lm_range0[:, slots]), self.lm_range0[:, slots], 0))
        return [LandmarkMap(self.slot_ids[slots].astype(np.int64), mean, cov_mean, r0)]

    # ---- outputs ----------------------------------------------------------------------------------

    def landmark_map(self) -> LandmarkMap:
        """Archived landmarks (none with an ``archive_sink``) plus the currently active ones (weighted over
        particles), world ENU."""
        parts = list(self._archive)
        alive = np.flatnonzero(self.slot_alive)
        if alive.size:
            parts += self._weighted_estimates(alive, self.lm_active[:, alive])
        if not parts:
            return LandmarkMap(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0))
        return LandmarkMap(
            np.concatenate([p.ids for p in parts]), np.concatenate([p.position_m for p in parts]),
            np.concatenate([p.covariance_m2 for p in parts]), np.concatenate([p.initial_range_m for p in parts]),
        )

    @property
    def archived_count(self) -> int:
        """Landmarks archived so far (kept or handed to the ``archive_sink``)."""
        return self._archived


# --------------------------------------------------------------------------------------------------
# Initialisation without ground truth
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InitialState:
    """Start pose of the filter at the first frame, from GPS vs odometry (or a heading prior)."""

    position_m: FloatArray
    position_cov_m2: FloatArray
    yaw_rad: float
    yaw_sigma_rad: float
    roll_rad: float
    pitch_rad: float


def _odometry_at(odometry: list[Odometry], t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Odometry (x, y) (T, 2) and yaw (T,) linearly interpolated at times ``t_s`` (clamped to the ends)."""
    ts = np.array([o.t_s for o in odometry])
    xy = np.array([o.position_m[:2] for o in odometry])
    quats = np.array([o.orientation_wxyz for o in odometry])
    yaw = np.unwrap(2.0 * np.arctan2(quats[:, 3], quats[:, 0]))
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    return np.stack([np.interp(t, ts, xy[:, 0]), np.interp(t, ts, xy[:, 1])], axis=-1), np.interp(t, ts, yaw)


def fit_initial_state(
    odometry: list[Odometry], fixes: list[GpsFix], t0_s: float, *, sigma_rated_m: float,
    yaw_prior: tuple[float, float] | None = None, roll_pitch_rad: tuple[float, float] = (0.0, 0.0),
) -> InitialState | None:
    """Start pose from a 2-D rigid fit of the odometry track onto the GPS fixes.

    Finds the heading offset ``psi`` and translation that map odometry (x, y) at the fix times onto the
    fixes in least squares (Procrustes); ``sigma_psi^2 ~ sigma_h^2 / sum |o - o_mean|^2``. The start
    position is the fitted image of the odometry at ``t0_s``; z is the mean GPS altitude. With a
    ``yaw_prior`` (yaw, sigma) only the position is fitted. Returns None without usable fixes (or with
    fewer than two odometry messages when no prior is given).
    """
    good = [f for f in fixes if usable(f)]
    if not good:
        return None
    g = np.array([f.position_enu_m for f in good], dtype=np.float64)
    var_h = np.mean([(sigma_rated_m * f.hdop) ** 2 for f in good])
    var_v = np.mean([(sigma_rated_m * f.vdop) ** 2 for f in good])
    odo = [o for o in odometry if np.all(np.isfinite(o.position_m))]
    if len(odo) < 2:
        if yaw_prior is None:
            return None
        first = good[0]
        return InitialState(np.asarray(first.position_enu_m, dtype=float), np.diag([var_h, var_h, var_v]),
                            yaw_prior[0], yaw_prior[1], *roll_pitch_rad)
    o = _odometry_at(odo, np.array([f.t_s for f in good]))[0]
    o0_all, yaw0_all = _odometry_at(odo, np.array([t0_s]))
    o0, odo_yaw0 = o0_all[0], float(yaw0_all[0])
    oc = o - o.mean(axis=0)
    gc = g[:, :2] - g[:, :2].mean(axis=0)
    spread = float(np.sum(oc * oc))
    if yaw_prior is not None:
        yaw0, yaw_sigma = yaw_prior
        psi = yaw0 - odo_yaw0
    else:
        psi = float(np.arctan2(np.sum(oc[:, 0] * gc[:, 1] - oc[:, 1] * gc[:, 0]), np.sum(oc * gc)))
        yaw_sigma = float(np.sqrt(var_h / spread)) if spread > 0 else np.pi
        yaw_sigma = min(yaw_sigma, np.pi)
        yaw0 = psi + odo_yaw0
    c, s = np.cos(psi), np.sin(psi)
    rot = np.array([[c, -s], [s, c]])
    translation = g[:, :2].mean(axis=0) - rot @ o.mean(axis=0)
    xy0 = rot @ o0 + translation
    lever = float(np.sum((o0 - o.mean(axis=0)) ** 2))
    var_xy = var_h / len(good) + yaw_sigma**2 * lever
    z0 = float(np.mean(g[:, 2]))
    cov = np.diag([var_xy, var_xy, var_v / len(good)])
    yaw0 = float(wrap_angle(yaw0))
    return InitialState(np.array([xy0[0], xy0[1], z0]), cov, yaw0, yaw_sigma, *roll_pitch_rad)


# --------------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------------


def _features_of(frame: Frame, config: LocalizationConfig) -> Features | None:
    image = frame.image
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3) or image.size == 0:
        return None
    try:
        return detect_features(image, config.features)
    except ValueError:
        return None


class _TrackFront:
    """The feature tracker over a frame stream (``association="track"``): each frame's :class:`Tracks`, or
    None for an unreadable image (which ends every track). The tracker's flow prior gets the body motion
    since the previous frame: the odometry's distance and the compass's yaw change where it has one."""

    def __init__(self, config: LocalizationConfig) -> None:
        self.tracker = FeatureTracker(config.tracker)
        self._last: Odometry | None = None
        self.ms: list[float] = []

    def tracks(self, frame: Frame, compass_yaw_rad: float | None) -> Tracks | None:
        t = time.perf_counter()
        inc = odometry_increment(self._last, frame.odometry)
        usable_odometry = [o for o in frame.odometry if np.all(np.isfinite(o.position_m))]
        if usable_odometry:
            self._last = usable_odometry[-1]
        motion = None
        if inc is not None:
            yaw = inc.yaw_change_rad if compass_yaw_rad is None else compass_yaw_rad
            motion = (inc.distance_m, yaw)
        try:
            result = self.tracker.track(frame.image, frame.camera, frame.camera_in_base, motion)
        except ValueError:
            self.tracker.reset()
            return None
        self.ms.append(1e3 * (time.perf_counter() - t))
        return result


class _Compass:
    """The visual compass over a frame stream: the yaw change since the previous frame, or None (first
    frame, compass disabled, unreadable image, too few far-field tracks, or rejected by the odometry:
    :func:`arcticnav.vision.compass.agrees_with_odometry`; ``rejected`` counts those)."""

    def __init__(self, config: CompassConfig) -> None:
        self.config = config
        self._previous: NDArray[np.uint8] | None = None
        self._last_odometry: Odometry | None = None
        self.ms: list[float] = []
        self.rejected = 0

    def yaw_change(self, frame: Frame) -> float | None:
        if not self.config.enabled:
            return None
        odometry = [o for o in frame.odometry if np.all(np.isfinite(o.position_m))]
        wheels = odometry_increment(self._last_odometry, odometry)
        if odometry:
            self._last_odometry = odometry[-1]
        t = time.perf_counter()
        try:
            grey = compass.prepare(frame.image, self.config)
        except ValueError:
            self._previous = None
            return None
        earlier, self._previous = self._previous, grey
        if earlier is None or earlier.shape != grey.shape:
            return None
        rows = compass.far_field_rows(frame.camera, frame.camera_in_base, self.config.margin_px)
        result = compass.relative_rotation(earlier, grey, frame.camera, rows, self.config)
        self.ms.append(1e3 * (time.perf_counter() - t))
        if not result.ok:
            return None
        yaw = compass.body_yaw_change(result.rotation, frame.camera_in_base)
        if wheels is not None:  # without odometry there is nothing to check against
            moving = wheels.distance_m != 0.0 or wheels.yaw_change_rad != 0.0
            if not compass.agrees_with_odometry(yaw, wheels.yaw_change_rad, moving=moving, config=self.config):
                self.rejected += 1
                return None
        return yaw


class _CompassTrack:
    """The odometry track with the visual compass's heading, one message per frame, for the start-pose
    fit: wheel odometry's yaw rate is biased in skid-steer turns (10 % on a 12 m loop), the compass's
    is not, so the GPS-vs-track heading fit is not biased by the turns driven while it buffers."""

    def __init__(self) -> None:
        self._messages: list[Odometry] = []
        self._last: Odometry | None = None
        self._heading: float | None = None
        self._xy = np.zeros(2)
        self._compass_frames = 0

    def add(self, frame: Frame, compass_yaw_rad: float | None) -> None:
        usable_odometry = [o for o in frame.odometry if np.all(np.isfinite(o.position_m))]
        if self._heading is None:
            if not usable_odometry:
                return
            first = usable_odometry[0]
            self._heading = float(quat_to_euler(first.orientation_wxyz)[2])
            self._xy = np.asarray(first.position_m[:2], dtype=np.float64).copy()
            self._last = first
            self._messages.append(Odometry(first.t_s, np.array([self._xy[0], self._xy[1], 0.0]),
                                           quat_from_euler(0.0, 0.0, self._heading), 0.0, 0.0))
            usable_odometry = usable_odometry[1:]
        inc = odometry_increment(self._last, usable_odometry)
        if usable_odometry:
            self._last = usable_odometry[-1]
        if inc is None:
            return
        dyaw = inc.yaw_change_rad if compass_yaw_rad is None else compass_yaw_rad
        self._compass_frames += compass_yaw_rad is not None
        mid = self._heading + 0.5 * dyaw
        self._xy = self._xy + inc.distance_m * np.array([np.cos(mid), np.sin(mid)])
        self._heading += dyaw
        self._messages.append(Odometry(frame.t_s, np.array([self._xy[0], self._xy[1], 0.0]),
                                       quat_from_euler(0.0, 0.0, self._heading), 0.0, 0.0))

    def track(self, odometry: list[Odometry]) -> list[Odometry]:
        """The compass track once the compass measured most of its frames, else the raw ``odometry``."""
        if len(self._messages) >= 3 and self._compass_frames >= 0.8 * (len(self._messages) - 1):
            return self._messages
        return odometry


def _light(frame: Frame) -> Frame:
    """The frame without its image (buffered frames keep only sensors and features)."""
    return replace(frame, image=np.zeros((1, 1, 3), dtype=np.uint8))


def localize(
    frames: Iterable[Frame],
    config: LocalizationConfig,
    *,
    rng: np.random.Generator,
    on_frame: Callable[[int], None] | None = None,
    features_of: Callable[[Frame], Features | Tracks | None] | None = None,
) -> SlamResult:
    """Run the GPS-fused particle filter over a frame stream (Algorithm 1 per frame).

    Initialisation (no ground truth): frames are buffered (sensors and features, not images) until the
    heading offset between the odometry track and the GPS fixes is known to ``init_yaw_max_sigma_deg``
    (or a heading prior ``initial_yaw_deg`` is configured and one fix arrived, or ``init_max_frames``
    passed); the start pose is that fit's (:func:`fit_initial_state`), roll and pitch from the first
    accelerometer readings. The buffered frames are then filtered from the first one on, so every frame
    gets a pose.

    ``features_of`` overrides the feature front end (e.g. cached features; :class:`Tracks` are
    associated by track id); by default, with ``config.association == "descriptor"``,
    :func:`arcticnav.vision.features.detect_features` with ``config.features`` on each frame's image,
    and with ``"track"`` the :class:`arcticnav.vision.tracks.FeatureTracker` with ``config.tracker``
    (its flow prior gets the odometry's distance and the compass's yaw change).
    A frame whose image cannot be read gets no visual update (counted in ``bad_frames``).
    """
    track_front = _TrackFront(config) if features_of is None and config.association == "track" else None
    visual_compass = _Compass(config.compass)

    def detect(frame: Frame, yaw: float | None) -> tuple[Features | None, NDArray[np.int64] | None]:
        if track_front is not None:
            out: Features | Tracks | None = track_front.tracks(frame, yaw)
        elif features_of is not None:
            out = features_of(frame)
        else:
            out = _features_of(frame, config)
        if isinstance(out, Tracks):
            return out.features, out.track_ids
        return out, None

    heading_track = _CompassTrack()
    buffer: list[tuple[Frame, Features | None, float | None, NDArray[np.int64] | None]] = []
    odometry: list[Odometry] = []
    fixes: list[GpsFix] = []
    imu: list[FloatArray] = []
    yaw_prior = None
    if config.initial_yaw_deg is not None:
        yaw_prior = (np.radians(config.initial_yaw_deg), np.radians(config.initial_yaw_sigma_deg))
    pf: ParticleFilter | None = None
    estimates: list[PoseEstimate] = []
    ms: list[float] = []
    bad = 0
    init_frames = 0
    init_state: InitialState | None = None

    used_compass: list[bool] = []
    issued: list[int] = []  # landmark ids issued so far, per estimate

    def run(frame: Frame, feats: Features | None, yaw: float | None, ids: NDArray[np.int64] | None) -> None:
        t = time.perf_counter()
        estimates.append(pf.step(frame, feats, yaw, ids))
        ms.append(1e3 * (time.perf_counter() - t))
        used_compass.append(yaw is not None)
        issued.append(pf._next_id)

    def start(first: Frame) -> ParticleFilter:
        roll_pitch = attitude_from_gravity(np.mean(imu[: max(1, min(len(imu), 10))], axis=0)) if imu else (0.0, 0.0)
        state = fit_initial_state(
            heading_track.track(odometry), fixes, first.t_s, sigma_rated_m=config.gps_sigma_rated_m,
            yaw_prior=yaw_prior, roll_pitch_rad=roll_pitch,
        )
        if state is None:  # no GPS at all: start at the origin, heading unknown
            state = InitialState(np.zeros(3), np.eye(3), 0.0 if yaw_prior is None else yaw_prior[0],
                                 np.pi if yaw_prior is None else yaw_prior[1], *roll_pitch)
        cov = state.position_cov_m2
        if config.initial_position_enu_m is not None:
            state = replace(state, position_m=np.asarray(config.initial_position_enu_m, dtype=np.float64))
        if config.initial_position_sigma_m is not None:
            cov = np.eye(3) * config.initial_position_sigma_m**2
        nonlocal init_state
        init_state = state
        return ParticleFilter(
            config, first.camera, first.camera_in_base, rng=rng, initial_position_m=state.position_m,
            initial_position_cov_m2=cov,
            initial_orientation_wxyz=quat_from_euler(state.roll_rad, state.pitch_rad, state.yaw_rad),
            initial_attitude_sigma_rad=np.array([np.radians(config.initial_roll_pitch_sigma_deg)] * 2
                                                + [state.yaw_sigma_rad]),
            t0_s=first.t_s,
        )

    for frame in frames:
        yaw = visual_compass.yaw_change(frame)
        feats, ids = detect(frame, yaw)
        if feats is None:
            bad += 1
        if pf is None:
            buffer.append((_light(frame), feats, yaw, ids))
            odometry.extend(frame.odometry)
            heading_track.add(frame, yaw)
            fixes.extend(f for f in frame.gps if usable(f))
            imu.extend(s.linear_acceleration_mps2 for s in frame.imu if np.all(np.isfinite(s.linear_acceleration_mps2)))
            ready = False
            pose_prior = yaw_prior is not None and config.initial_position_enu_m is not None
            if pose_prior or (fixes and (yaw_prior is not None or len(buffer) >= config.init_max_frames)):
                ready = True
            elif len(fixes) >= 3:
                state = fit_initial_state(heading_track.track(odometry), fixes, buffer[0][0].t_s,
                                          sigma_rated_m=config.gps_sigma_rated_m)
                ready = state is not None and state.yaw_sigma_rad <= np.radians(config.init_yaw_max_sigma_deg)
            if ready:
                pf = start(buffer[0][0])
                init_frames = len(buffer)
                for f, fe, y, i in buffer:
                    run(f, fe, y, i)
                buffer = []
        else:
            run(frame, feats, yaw, ids)
        if on_frame is not None:
            on_frame(frame.index)
    if pf is None and buffer:
        pf = start(buffer[0][0])
        init_frames = len(buffer)
        for f, fe, y, i in buffer:
            run(f, fe, y, i)
    if pf is None:
        raise ValueError("localize: the frame stream is empty")
    traj = Trajectory(
        t_s=np.array([e.t_s for e in estimates]),
        position_m=np.array([e.position_m for e in estimates]),
        orientation_wxyz=np.array([e.orientation_wxyz for e in estimates]),
        position_cov_m2=np.array([e.position_cov_m2 for e in estimates]),
        attitude_cov_rad2=np.array([e.attitude_cov_rad2 for e in estimates]),
    )
    odometric = Trajectory(
        t_s=traj.t_s,
        position_m=np.array([e.odometric_position_m for e in estimates]),
        orientation_wxyz=np.array([e.odometric_orientation_wxyz for e in estimates]),
        position_cov_m2=np.array([e.spread_position_cov_m2 for e in estimates]),
        attitude_cov_rad2=np.array([e.spread_attitude_cov_rad2 for e in estimates]),
    )
    diagnostics = {
        "ess": np.array([e.ess for e in estimates]),
        "active_landmarks": np.array([e.active_landmarks for e in estimates]),
        "associated": np.array([e.associated for e in estimates]),
        "features": np.array([e.features for e in estimates]),
        "resampled": np.array([e.resampled for e in estimates]),
        "vision_exponent": np.array([e.vision_exponent for e in estimates]),
        "ms_per_frame": np.array(ms),
        "compass": np.array(used_compass),
        "compass_ms_per_frame": np.array(visual_compass.ms),
        "compass_rejected": visual_compass.rejected,
        "tracker_ms_per_frame": np.array(track_front.ms if track_front is not None else []),
        "initial_yaw_rad": init_state.yaw_rad,
        "initial_yaw_sigma_rad": init_state.yaw_sigma_rad,
        "init_frames": init_frames,
        "bad_frames": bad,
        "landmarks_created": pf._next_id,
        # ids issued up to each estimate's frame: landmark ``i`` was created at the first frame with issued > i
        "landmarks_issued": np.array(issued, dtype=np.int64),
    }
    return SlamResult(traj, pf.landmark_map(), diagnostics, odometric)
