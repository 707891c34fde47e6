"""Feature tracks: ground corners followed from frame to frame by pyramidal Lucas-Kanade optical flow.

Beyond the thesis. Snow-grain corners detected independently in each frame barely re-associate by
descriptor between frames 0.5 m apart (docs/localization.md: a median of 5 essential-matrix inliers
per consecutive pair with Harris + rBRIEF), so the landmark map of the SLAM filter hardly works. A
tracker keeps a corner's identity instead: Shi-Tomasi corners below the camera mount's flat-ground
horizon (the ground) are followed with pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``), checked
forward-backward, and each carries an integer track id for as long as it is followed; new corners
top the set up to ``max_tracks`` away from the live ones.

Near the bottom of the image the ground moves tens of pixels per frame at 1 m/s and 2 Hz. With a
body motion (forward distance and yaw change, from odometry and the visual compass) the tracker
warps the previous image onto the current view of the flat ground below the camera (the ground-plane
homography of that motion, :func:`ground_homography`) and tracks from the warped image, starting at
each point's predicted position: the warp takes out the 1.2-1.5x scale change and the shear of the
near ground that plain Lucas-Kanade (a translation per window) cannot follow, and the flow only has
to find the prediction's error (pose noise, relief). The prediction is for the search only; the
measurement is the flow's. (Measured on the 2 Hz switchback, docs/localization_tracks.md: without
the warp the forward-backward check passes for 20-30 % of the corners with a median 4-9 px; with it
for 90-98 %, within 0.2-0.4 px of the truth.)

New corners are taken only where they can live a few frames: between the flat-ground horizon (+
``horizon_margin_px``) and the row where the ground lies ``min_corner_range_m`` ahead (nearer ground
leaves the image within a frame or two). They are found in the CLAHE-enhanced image (the quality
level is relative to the strongest corner in view) but followed in the plain grey one: CLAHE's tiles
stay in the image while the ground moves under them, which breaks the flow's brightness constancy.

:class:`FeatureTracker` is the only stateful object (the previous image and the live tracks); the
geometry is in pure functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from arcticnav.config import TrackerConfig
from arcticnav.geometry import quat_to_matrix
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.enhance import check_image, clahe, to_gray
from arcticnav.vision.features import Features

FloatArray = NDArray[np.float64]

__all__ = ["FeatureTracker", "Tracks", "flat_horizon_row", "ground_homography", "ground_range_row", "predict_flat_ground"]


@dataclass(frozen=True)
class Tracks:
    """The tracked features of one frame.

    ``features``: points (N, 2) [px] with an empty (N, 0) Hamming descriptor (tracks carry identity, not
    appearance); ``track_ids``: (N,) int64, the same for one corner in every frame it was followed;
    ``ages``: (N,) int32 frames since the track began (0 for corners detected in this frame). The tracks
    followed from the previous frame come first, then the new ones.
    """

    features: Features
    track_ids: NDArray[np.int64]
    ages: NDArray[np.int32]

    def __post_init__(self) -> None:
        ids = np.asarray(self.track_ids, dtype=np.int64).reshape(-1)
        ages = np.asarray(self.ages, dtype=np.int32).reshape(-1)
        if ids.shape[0] != len(self.features) or ages.shape[0] != len(self.features):
            raise ValueError(f"Tracks: {len(self.features)} features but {ids.shape[0]} ids, {ages.shape[0]} ages")
        object.__setattr__(self, "track_ids", ids)
        object.__setattr__(self, "ages", ages)

    def __len__(self) -> int:
        return len(self.features)


def _empty_features(n: int = 0) -> Features:
    return Features(np.zeros((n, 2)), np.zeros((n, 0), dtype=np.uint8), cv2.NORM_HAMMING)


def flat_horizon_row(camera: CameraModel, camera_in_base: Pose) -> float:
    """Image row of the flat-ground horizon of the camera mount (level rover), may lie outside the image."""
    r_bc = quat_to_matrix(camera_in_base.orientation_wxyz)
    depression = float(np.arcsin(np.clip(-r_bc[2, 2], -1.0, 1.0)))  # optical axis below the horizontal
    return float(camera.cy_px - camera.fy_px * np.tan(depression))


def ground_range_row(camera: CameraModel, camera_in_base: Pose, range_m: float, base_above_ground_m: float) -> float:
    """Image row (centre column, level rover) where flat ground lies ``range_m`` ahead of the camera.

    Ground nearer than that lies below it; at 0.5 m per frame a corner there leaves the image (or grows
    past what Lucas-Kanade follows) within a few frames.
    """
    if not range_m > 0:
        raise ValueError(f"ground_range_row: range_m must be positive, got {range_m}")
    r_bc = quat_to_matrix(camera_in_base.orientation_wxyz)
    depression = float(np.arcsin(np.clip(-r_bc[2, 2], -1.0, 1.0)))
    drop = float(camera_in_base.position_m[2]) + base_above_ground_m
    below = np.arctan2(drop, range_m)  # ray angle below the horizontal
    return float(camera.cy_px + camera.fy_px * np.tan(below - depression))


def ground_homography(
    camera: CameraModel, camera_in_base: Pose, distance_m: float, yaw_change_rad: float, *, base_above_ground_m: float,
) -> FloatArray:
    """(3, 3) homography of the flat ground from the earlier image to the later one after a planar motion.

    The motion is that of :func:`predict_flat_ground`; the ground is the plane ``z = -base_above_ground_m``
    of the earlier base_link. ``x_later ~ H x_earlier`` for pixels of ground points (homogeneous).
    """
    if not (np.isfinite(distance_m) and np.isfinite(yaw_change_rad)):
        raise ValueError("ground_homography: the motion must be finite")
    r_bc = quat_to_matrix(camera_in_base.orientation_wxyz)
    t_bc = np.asarray(camera_in_base.position_m, dtype=np.float64)
    c, s = np.cos(yaw_change_rad), np.sin(yaw_change_rad)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    shift = distance_m * np.array([np.cos(0.5 * yaw_change_rad), np.sin(0.5 * yaw_change_rad), 0.0])
    rotation = r_bc.T @ rz.T @ r_bc  # earlier camera -> later camera
    translation = r_bc.T @ (rz.T @ (t_bc - shift) - t_bc)
    normal = r_bc.T @ np.array([0.0, 0.0, 1.0])  # ground normal in the earlier camera frame
    offset = -(base_above_ground_m + t_bc[2])  # normal . x = offset on the ground
    k = camera.matrix
    return k @ (rotation + np.outer(translation, normal) / offset) @ np.linalg.inv(k)


def predict_flat_ground(
    points_px: FloatArray, camera: CameraModel, camera_in_base: Pose, distance_m: float, yaw_change_rad: float,
    *, base_above_ground_m: float, max_range_m: float,
) -> FloatArray:
    """Where pixels of the earlier frame appear after a planar body motion, if they lie on flat ground.

    The body moves ``distance_m`` forward along an arc turning by ``yaw_change_rad`` (left positive):
    the later base_link sits at ``distance_m (cos(psi/2), sin(psi/2), 0)`` in the earlier one, turned by
    ``psi``. Each pixel's ray is cut with the ground plane ``z = -base_above_ground_m`` of the earlier
    base_link; rays that miss it (above the horizon) or meet it beyond ``max_range_m`` are moved by the
    rotation alone (points at infinity).

    Parameters
    ----------
    points_px : (M, 2) pixels (u, v) in the earlier image.
    camera, camera_in_base : intrinsics and the base_link -> camera_optical mounting.

    Returns
    -------
    (M, 2) predicted pixels in the later image (may lie outside it; NaN where the point ends up behind
    the camera).
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if not (np.isfinite(distance_m) and np.isfinite(yaw_change_rad)):
        raise ValueError("predict_flat_ground: the motion must be finite")
    if pts.shape[0] == 0:
        return pts.copy()
    r_bc = quat_to_matrix(camera_in_base.orientation_wxyz)
    t_bc = np.asarray(camera_in_base.position_m, dtype=np.float64)
    k_inv = np.linalg.inv(camera.matrix)
    rays = (np.column_stack([pts, np.ones(len(pts))]) @ k_inv.T) @ r_bc.T  # body-frame directions
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    drop = t_bc[2] + base_above_ground_m  # camera above the ground plane
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(rays[:, 2] < -1e-9, drop / -rays[:, 2], np.inf)
    finite = lam <= max_range_m
    c, s = np.cos(yaw_change_rad), np.sin(yaw_change_rad)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    shift = distance_m * np.array([np.cos(0.5 * yaw_change_rad), np.sin(0.5 * yaw_change_rad), 0.0])
    # later camera frame: x_c' = R_bc^T (Rz^T (X_b - shift) - t_bc); directions only rotate
    near = t_bc[None] + np.where(finite, lam, 0.0)[:, None] * rays
    later_near = ((near - shift) @ rz - t_bc) @ r_bc
    later_far = (rays @ rz) @ r_bc
    cam = np.where(finite[:, None], later_near, later_far)
    out = np.full(pts.shape, np.nan)
    front = cam[:, 2] > 1e-6
    out[front, 0] = camera.fx_px * cam[front, 0] / cam[front, 2] + camera.cx_px
    out[front, 1] = camera.fy_px * cam[front, 1] / cam[front, 2] + camera.cy_px
    return out


class FeatureTracker:
    """Lucas-Kanade tracks of ground corners over a frame stream; one :meth:`track` call per frame.

    State: the previous (enhanced) grey image, the live points, their ids and ages, the next id.
    A frame of another size, or an image without texture, ends every track (no crash, no tracks).
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config if config is not None else TrackerConfig()
        self._previous: NDArray[np.uint8] | None = None
        self._points = np.zeros((0, 2), dtype=np.float32)
        self._ids = np.zeros(0, dtype=np.int64)
        self._ages = np.zeros(0, dtype=np.int32)
        self._next_id = 0

    def reset(self) -> None:
        """End every track (the next frame starts afresh; ids keep counting up)."""
        self._previous = None
        self._points = np.zeros((0, 2), dtype=np.float32)
        self._ids = np.zeros(0, dtype=np.int64)
        self._ages = np.zeros(0, dtype=np.int32)

    def prepare(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """The grey images the tracker works on: (tracked, searched for new corners); each CLAHE-enhanced
        or plain as ``config.track_clahe`` and ``config.detect_clahe`` say."""
        grey = np.ascontiguousarray(to_gray(check_image(image, caller="FeatureTracker")))
        cfg = self.config
        enhanced = None
        if cfg.track_clahe or cfg.detect_clahe:
            enhanced = clahe(grey, clip_limit=cfg.clahe_clip_limit, tiles=(cfg.clahe_tiles, cfg.clahe_tiles))
        return (enhanced if cfg.track_clahe else grey), (enhanced if cfg.detect_clahe else grey)

    def track(
        self, image: NDArray[np.uint8], camera: CameraModel, camera_in_base: Pose,
        motion: tuple[float, float] | None = None,
    ) -> Tracks:
        """Follow the live tracks into ``image``, drop the lost ones, add new corners; the frame's tracks.

        ``motion``: the body motion since the previous frame, (forward distance [m], yaw change [rad]),
        for the flow prior (``config.flow_prior``); None starts the flow at the old positions.

        Raises ValueError for a bad image (dtype, shape).
        """
        cfg = self.config
        grey, search = self.prepare(image)
        h, w = grey.shape
        if (h, w) != (camera.height_px, camera.width_px):
            raise ValueError(f"FeatureTracker: image {w}x{h} does not match the camera {camera.width_px}x{camera.height_px}")
        previous, self._previous = self._previous, grey
        if previous is None or previous.shape != grey.shape:
            self._points = np.zeros((0, 2), dtype=np.float32)
            self._ids = np.zeros(0, dtype=np.int64)
            self._ages = np.zeros(0, dtype=np.int32)
        horizon = flat_horizon_row(camera, camera_in_base)
        top = int(np.clip(np.ceil(horizon + cfg.horizon_margin_px), 0, h))
        bottom = h if cfg.min_corner_range_m is None else int(np.clip(np.floor(
            ground_range_row(camera, camera_in_base, cfg.min_corner_range_m, cfg.base_above_ground_m)), 0, h))
        if len(self._points):
            self._follow(previous, grey, camera, camera_in_base, motion, top)
        self._add_corners(search, top, bottom)
        pts = self._points.astype(np.float64)
        return Tracks(Features(pts, np.zeros((len(pts), 0), dtype=np.uint8), cv2.NORM_HAMMING),
                      self._ids.copy(), self._ages.copy())

    def _follow(
        self, previous: NDArray[np.uint8], grey: NDArray[np.uint8], camera: CameraModel, camera_in_base: Pose,
        motion: tuple[float, float] | None, top: int,
    ) -> None:
        cfg = self.config
        h, w = grey.shape
        p0 = self._points.astype(np.float32)
        lk = {"winSize": (cfg.window_px, cfg.window_px), "maxLevel": cfg.pyramid_levels,
              "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
              "minEigThreshold": cfg.min_eig_threshold}
        valid = np.ones(len(p0), dtype=bool)
        source, start = previous, p0
        if cfg.flow_prior and motion is not None and np.all(np.isfinite(motion)):
            # pre-warp the previous image onto the current view of the flat ground: scale and shear of
            # the ground patches are taken out, the flow only has to find the prediction's error
            hom = ground_homography(camera, camera_in_base, float(motion[0]), float(motion[1]),
                                    base_above_ground_m=cfg.base_above_ground_m)
            source = cv2.warpPerspective(previous, hom, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            mapped = np.column_stack([p0, np.ones(len(p0))]) @ hom.T
            valid = mapped[:, 2] > 1e-9  # on the ground side of the horizon
            start = (mapped[:, :2] / np.where(valid, mapped[:, 2], 1.0)[:, None]).astype(np.float32)
            valid &= np.all(np.isfinite(start), axis=1) & (start[:, 0] >= 0) & (start[:, 0] <= w - 1) \
                & (start[:, 1] >= 0) & (start[:, 1] <= h - 1)
            start = np.where(valid[:, None], start, p0).astype(np.float32)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(source, grey, start.reshape(-1, 1, 2), None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(grey, source, p1, None, **lk)
        p1 = p1.reshape(-1, 2)
        fb = np.linalg.norm(back.reshape(-1, 2) - start, axis=1)
        b = cfg.border_px
        keep = (valid & (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < cfg.fb_threshold_px)
                & np.all(np.isfinite(p1), axis=1) & (p1[:, 0] >= b) & (p1[:, 0] <= w - 1 - b)
                & (p1[:, 1] >= max(b, top - cfg.window_px)) & (p1[:, 1] <= h - 1 - b))
        self._points = np.ascontiguousarray(p1[keep], dtype=np.float32)
        self._ids = self._ids[keep]
        self._ages = self._ages[keep] + 1

    def _add_corners(self, grey: NDArray[np.uint8], top: int, bottom: int) -> None:
        cfg = self.config
        h, w = grey.shape
        room = cfg.max_tracks - len(self._points)
        b = cfg.border_px
        if room <= 0 or top >= min(h - b, bottom):
            return
        mask = np.zeros((h, w), dtype=np.uint8)
        mask[max(top, b): min(h - b, bottom), b: w - b] = 255
        radius = max(1, round(cfg.min_distance_px))
        for u, v in np.rint(self._points).astype(np.int64):
            cv2.circle(mask, (int(u), int(v)), radius, 0, -1)
        corners = cv2.goodFeaturesToTrack(grey, room, cfg.quality, cfg.min_distance_px, mask=mask,
                                          blockSize=cfg.block_size_px)
        if corners is None or len(corners) == 0:
            return
        corners = corners.reshape(-1, 2).astype(np.float32)
        n = len(corners)
        self._points = np.vstack([self._points, corners])
        self._ids = np.concatenate([self._ids, np.arange(self._next_id, self._next_id + n, dtype=np.int64)])
        self._ages = np.concatenate([self._ages, np.zeros(n, dtype=np.int32)])
        self._next_id += n
