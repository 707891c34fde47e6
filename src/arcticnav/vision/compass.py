"""Visual compass: the camera's rotation between consecutive frames from features at infinity.

Beyond the thesis (its future work asks for external orientation data). On a glacier the far field
(mountains, nunataks, cloud banks, the far snow) is hundreds of metres away while the rover moves
decimetres per frame, so its image motion is a pure rotation: bearings ``b' = R b``. Corners are
taken above the flat-ground horizon of the camera mount (plus a margin; far snow just below it is far
too), tracked with pyramidal Lucas-Kanade optical flow, and the rotation is fitted to the bearing
pairs by RANSAC over two-point Kabsch solutions, then refined on the inliers. Near points (parallax)
and mistracks fall out as outliers. Wheel odometry overstates the yaw rate in skid-steer turns by
several per cent; this measures it to hundredths of a degree per frame where the far field has
texture, and says so (``ok=False``) where it has none (white-out), so the caller falls back to
odometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from arcticnav.config import CompassConfig
from arcticnav.geometry import quat_to_matrix
from arcticnav.types import CameraModel, Pose

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CompassResult:
    """``rotation``: (3, 3) camera-optical rotation mapping bearings of the earlier frame to the later
    one (``b_later = rotation @ b_earlier``); ``inliers``: tracks consistent with it; ``ok``: enough of
    them (``rotation`` is the identity otherwise)."""

    rotation: FloatArray
    inliers: int
    ok: bool


def far_field_rows(camera: CameraModel, camera_in_base: Pose, margin_px: float) -> int:
    """Image rows ``[0, n)`` above the flat-ground horizon of the camera mount, plus ``margin_px``."""
    r_bc = quat_to_matrix(camera_in_base.orientation_wxyz)
    optical_z = r_bc[:, 2]  # viewing direction in the body frame
    depression = float(np.arcsin(np.clip(-optical_z[2], -1.0, 1.0)))
    row = camera.cy_px - camera.fy_px * np.tan(depression) + margin_px
    return int(np.clip(np.floor(row), 0, camera.height_px))


def prepare(image: NDArray, config: CompassConfig) -> NDArray[np.uint8]:
    """Grey, downscaled by ``config.scale`` (the frame the compass tracks in)."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or img.size == 0 or min(img.shape[:2]) < 8:
        raise ValueError(f"compass: expected a uint8 grey or RGB image of at least 8x8, got {img.dtype} {img.shape}")
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    if config.scale != 1.0:
        grey = cv2.resize(grey, None, fx=config.scale, fy=config.scale, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(grey)


def _kabsch(a: FloatArray, b: FloatArray) -> FloatArray:
    """Rotation R minimising sum |b - R a|^2 over unit bearings (rows)."""
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)))])
    return u @ d @ vt


def relative_rotation(
    earlier: NDArray[np.uint8], later: NDArray[np.uint8], camera: CameraModel, rows: int, config: CompassConfig,
    *, rng: np.random.Generator | None = None,
) -> CompassResult:
    """Rotation of the camera between two :func:`prepare`-d frames from far-field tracks.

    ``rows``: full-resolution image rows ``[0, rows)`` taken as far field (:func:`far_field_rows`).
    ``rng`` seeds the RANSAC samples (default: a fixed seed, so results are reproducible).
    """
    if earlier.shape != later.shape:
        raise ValueError(f"compass: frames differ in size: {earlier.shape} vs {later.shape}")
    none = CompassResult(np.eye(3), 0, False)
    top = round(rows * config.scale)
    if top < 8:
        return none
    # only the far-field band (and a window of slack below it) is read: a third of the frame or less
    band = slice(0, min(earlier.shape[0], top + config.window_px))
    first, second = earlier[band], later[band]
    mask = np.zeros(first.shape, dtype=np.uint8)
    mask[:top] = 255
    p0 = cv2.goodFeaturesToTrack(first, config.max_corners, config.quality, config.min_distance_px * config.scale,
                                 mask=mask)
    if p0 is None or len(p0) < config.min_inliers:
        return none
    p1, status, _ = cv2.calcOpticalFlowPyrLK(first, second, p0, None, winSize=(config.window_px, config.window_px),
                                             maxLevel=config.pyramid_levels)
    good = status.ravel() == 1
    if good.sum() < config.min_inliers:
        return none
    k_inv = np.linalg.inv(camera.matrix)
    s = config.scale

    def bearings(points: NDArray) -> FloatArray:
        # back to full-resolution pixels (pixel centres: INTER_AREA maps u to (u + 0.5) / s - 0.5)
        uv = (points.reshape(-1, 2).astype(np.float64) + 0.5) / s - 0.5
        rays = np.column_stack([uv, np.ones(len(uv))]) @ k_inv.T
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    a, b = bearings(p0[good]), bearings(p1[good])
    threshold = config.threshold_px / camera.fx_px  # bearing residual of that many pixels
    gen = rng if rng is not None else np.random.default_rng(0)
    best = np.zeros(len(a), dtype=bool)
    for _ in range(config.ransac_iterations):
        pick = gen.choice(len(a), 2, replace=False)
        r = _kabsch(a[pick], b[pick])
        inl = np.linalg.norm(b - a @ r.T, axis=1) < threshold
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < config.min_inliers:
        return CompassResult(np.eye(3), int(best.sum()), False)
    r = _kabsch(a[best], b[best])
    inl = np.linalg.norm(b - a @ r.T, axis=1) < threshold
    if inl.sum() >= config.min_inliers:
        r, best = _kabsch(a[inl], b[inl]), inl
    return CompassResult(r, int(best.sum()), True)


def body_yaw_change(rotation: FloatArray, camera_in_base: Pose) -> float:
    """Yaw change of base_link [rad] (about its z axis, left positive) from a camera rotation
    (bearings of the earlier frame to the later one, camera-optical axes)."""
    r_bc = quat_to_matrix(camera_in_base.orientation_wxyz)
    body = r_bc @ np.asarray(rotation, dtype=np.float64).T @ r_bc.T  # later body frame in the earlier one
    return float(np.arctan2(body[1, 0], body[0, 0]))


def agrees_with_odometry(compass_yaw_rad: float, odometry_yaw_rad: float, *, moving: bool,
                         config: CompassConfig) -> bool:
    """Whether a compass yaw change may replace the odometry's for this frame.

    The compass fits the largest rigidly rotating set of far-field tracks; a cloud bank drifting across
    a textured sky, or a bright patch holding most of the corners, can outvote the mountains. Two checks
    the odometry can make: a rover whose wheels did not move did not turn (``moving=False``: keep the
    odometry's zero, whatever the sky does), and a turn the tracks report must agree with the wheels'
    within ``odometry_gate_rad + odometry_gate_frac * |odometry yaw|`` (skid-steer slip makes the
    odometry's yaw rate a few to ten per cent high in turns, so the gate grows with the turn).
    """
    if not moving:
        return False
    gate = config.odometry_gate_rad + config.odometry_gate_frac * abs(odometry_yaw_rad)
    return bool(abs(compass_yaw_rad - odometry_yaw_rad) <= gate)
