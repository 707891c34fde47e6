"""Terrain slope from foreshortened surface texture, sparse and dense (thesis 3.2, eqs 17-25).

A fine isotropic surface texture (snow grain) seen in perspective is compressed along the direction in
which the surface recedes from the camera, so its local image-gradient orientation carries the
surface's orientation. Two estimators measure that orientation:

- :func:`dense_slopes`: per pixel, the least-squares orientation of the image gradient over a window
  (the fingerprint ridge-orientation method, eqs 23-25), with its coherence; the structure tensor is
  summed per 4x4 cell, each cell normalised to one vote, and the window grows with range;
- :func:`sparse_slopes`: per block, the block's summed structure tensor (default), or the dominant
  line of a Hough transform of the CLAHE-enhanced, Canny-edged image (eqs 21-22, the thesis).

**From orientation to image-plane slope (the perspective correction).** The thesis reads the slope
directly off the orientation angle. That is right only in the centre column of a level camera. Here the
orientation is inverted through the projection at each pixel. For a locally planar patch with unit
normal ``n`` (optical frame) seen at normalised image point ``(x, y)``, the projection's Jacobian from
the patch to the image is ``J ~ P T`` with ``P = [[fx, 0, -fx x], [0, fy, -fy y]]`` and ``T`` an
orthonormal tangent basis of the patch (the range factor drops out of the orientation), so
``J J^T ~ M(n) = P (I - n n^T) P^T``. An isotropic texture's gradient structure tensor is then
``~ M^-1``: the dominant gradient direction ``f`` is the minor eigenvector of ``M`` and the texture
elongation ``e`` (perpendicular to ``f``) its major eigenvector. The patches compatible with a single
orientation measurement form a one-parameter family; the image-plane slope (DESIGN.md: the terrain's
angle along the horizontal direction ``r = normalize(ray x up)`` to the right of the pixel's ray) fixes
it: ``n(s) = cos(s) up - sin(s) r`` is the level patch rolled by ``s`` about the horizontal direction
of the ray, whose gradient is ``tan(s) r`` and whose image-plane slope is exactly ``s``. (The slope
along the ray, which texture orientation cannot see, is taken as zero, as in thesis eqs 64-66.)
``e`` is an eigenvector of ``M`` iff ``f^T M e = 0``; with ``m = P n = cos(s) A - sin(s) B``,
``A = P up``, ``B = P r``, ``q = f^T P P^T e`` this is the quadratic in ``t = tan(s)``::

    (q - (f.B)(e.B)) t^2 + ((f.A)(e.B) + (f.B)(e.A)) t + (q - (f.A)(e.A)) = 0

whose root with ``f`` the *minor* eigenvector (and the smallest ``|s|`` if two qualify) is the slope.
``up`` is gravity's up direction in the optical frame (camera roll and pitch from the accelerometer or
a pose; level when not given), so the slope is relative to gravity.

Gradients are Scharr 3x3 (Sobel 3x3 under-reads the orientation of a compressed texture by about 10 %:
its frequency response is not isotropic). Pure functions: no I/O, no global state; inputs are never
modified.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import R_BODY_FROM_OPTICAL, quat_from_euler, quat_to_matrix
from arcticnav.types import CameraModel
from arcticnav.vision.enhance import clahe as _clahe
from arcticnav.vision.enhance import to_gray

__all__ = [
    "DenseSlopes",
    "SparseSlopes",
    "SlopeVarianceModel",
    "dense_slopes",
    "sparse_slopes",
    "slope_from_orientation",
    "up_in_optical",
    "camera_orientation_from_roll_pitch",
    "flat_ground_range_m",
    "DEFAULT_DENSE_VARIANCE",
    "DEFAULT_SPARSE_VARIANCE",
    "DEFAULT_MIN_COHERENCE",
    "DEFAULT_SPARSE_MIN_COHERENCE",
    "DEFAULT_MAX_SLOPE_DEG",
    "DEFAULT_GROW_BELOW_COHERENCE",
    "DEFAULT_WINDOWS_PX",
    "DEFAULT_RANGE_EDGES_M",
]

FloatArray = NDArray[np.float64]
# LLVM fast-math flags for the compiled kernels: reassociation, reciprocals, fused multiply-adds and
# approximate functions, but not "nnan"/"ninf": NaN marks "no estimate" and must survive.
_FASTMATH = {"reassoc", "arcp", "contract", "afn", "nsz"}


# ----------------------------------------------------------------------------------------------------
# Camera orientation relative to gravity
# ----------------------------------------------------------------------------------------------------


def camera_orientation_from_roll_pitch(roll_rad: float = 0.0, pitch_rad: float = 0.0) -> FloatArray:
    """Orientation (w, x, y, z) of the optical frame in a gravity-aligned frame (z up, yaw 0).

    Roll and pitch are those of a camera "body" frame (x along the optical axis, y left, z up; REP 103):
    pitch > 0 looks down (the simulator's camera is pitch 10 deg), roll > 0 lowers the right side of the
    image. Level (0, 0): optical axis horizontal, image rows horizontal.
    """
    r_body = quat_to_matrix(quat_from_euler(roll_rad, pitch_rad, 0.0))
    from arcticnav.geometry import matrix_to_quat

    return matrix_to_quat(r_body @ R_BODY_FROM_OPTICAL)


def up_in_optical(camera_orientation_wxyz: NDArray | None = None) -> FloatArray:
    """Gravity's up direction in the optical frame (x right, y down, z forward), unit (3,).

    Parameters
    ----------
    camera_orientation_wxyz : (4,) optical frame in any frame whose z is up (world ENU, or
        :func:`camera_orientation_from_roll_pitch`); None: level camera, up = (0, -1, 0).
    """
    if camera_orientation_wxyz is None:
        return np.array([0.0, -1.0, 0.0])
    q = np.asarray(camera_orientation_wxyz, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) == 0:
        raise ValueError(f"camera_orientation_wxyz must be a finite non-zero (4,) quaternion, got {q!r}")
    w, x, y, z = (q / np.linalg.norm(q)).tolist()
    # R^T (0, 0, 1): the last row of R = quat_to_matrix(q), written out (this runs once per frame)
    return np.array([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)])


def flat_ground_range_m(
    camera: CameraModel, up_optical: NDArray, *, camera_height_m: float = 0.4
) -> NDArray[np.float32]:
    """(H, W) distance [m] from the camera to a level ground plane ``camera_height_m`` below it, per pixel.

    NaN above the horizon. Used by the variance model as the range of a pixel when no depth is known.
    """
    h, w = camera.height_px, camera.width_px
    u = (np.arange(w, dtype=np.float64) - camera.cx_px) / camera.fx_px
    v = (np.arange(h, dtype=np.float64) - camera.cy_px) / camera.fy_px
    up = np.asarray(up_optical, dtype=np.float64)
    ray_up = u[None, :] * up[0] + v[:, None] * up[1] + up[2]  # ray (x, y, 1) . up
    norm = np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rng = np.where(ray_up < 0, camera_height_m * norm / -ray_up, np.nan)
    return rng.astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# The perspective correction
# ----------------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always", fastmath=_FASTMATH)
def _invert_cs(  # pragma: no cover - compiled
    f0: float, f1: float, x: float, y: float, fx: float, fy: float, ux: float, uy: float, uz: float
) -> float:
    """Image-plane slope [rad] at normalised point (x, y) whose dominant gradient direction is the
    unit vector (f0, f1) in pixel coordinates (see the module docstring); NaN if no patch fits."""
    # r = normalize(d x up), d = (x, y, 1)
    rx = y * uz - uy
    ry = ux - x * uz
    rz = x * uy - y * ux
    rn = np.sqrt(rx * rx + ry * ry + rz * rz)
    if rn < 1e-12:
        return np.nan
    rx /= rn
    ry /= rn
    rz /= rn
    # A = P up, B = P r, Q = P P^T
    a0 = fx * (ux - x * uz)
    a1 = fy * (uy - y * uz)
    b0 = fx * (rx - x * rz)
    b1 = fy * (ry - y * rz)
    q00 = fx * fx * (1.0 + x * x)
    q01 = fx * fy * x * y
    q11 = fy * fy * (1.0 + y * y)
    e0 = -f1
    e1 = f0
    q = f0 * (q00 * e0 + q01 * e1) + f1 * (q01 * e0 + q11 * e1)
    fa = f0 * a0 + f1 * a1
    ea = e0 * a0 + e1 * a1
    fb = f0 * b0 + f1 * b1
    eb = e0 * b0 + e1 * b1
    c2 = q - fb * eb
    c1 = fa * eb + fb * ea
    c0 = q - fa * ea
    scale = abs(c2) + abs(c1) + abs(c0)
    if scale == 0.0:
        return np.nan
    t0 = np.nan
    t1 = np.nan
    if abs(c2) < 1e-12 * scale:
        if abs(c1) > 1e-12 * scale:
            t0 = -c0 / c1
    else:
        disc = c1 * c1 - 4.0 * c2 * c0
        if disc >= 0.0:
            sq = np.sqrt(disc)
            qq = -0.5 * (c1 + (sq if c1 >= 0 else -sq))  # numerically stable pair of roots
            t0 = qq / c2
            if qq != 0.0:
                t1 = c0 / qq
    ff = f0 * (q00 * f0 + q01 * f1) + f1 * (q01 * f0 + q11 * f1)
    ee = e0 * (q00 * e0 + q01 * e1) + e1 * (q01 * e0 + q11 * e1)
    best = np.nan
    best_abs = np.inf
    for k in range(2):
        t = t0 if k == 0 else t1
        if not np.isfinite(t):
            continue
        c = 1.0 / np.sqrt(1.0 + t * t)
        sn = t * c
        m0 = c * a0 - sn * b0
        m1 = c * a1 - sn * b1
        fm = f0 * m0 + f1 * m1
        em = e0 * m0 + e1 * m1
        # f must be the minor eigenvector of M = Q - m m^T (the compressed direction)
        if ff - fm * fm < ee - em * em and abs(t) < best_abs:
            best = t
            best_abs = abs(t)
    return np.arctan(best)


@numba.njit(cache=True)
def _invert_pixel(  # pragma: no cover - compiled
    phi: float, x: float, y: float, fx: float, fy: float, ux: float, uy: float, uz: float
) -> float:
    """:func:`_invert_cs` with the gradient direction as an angle ``phi`` [rad]."""
    return _invert_cs(np.cos(phi), np.sin(phi), x, y, fx, fy, ux, uy, uz)


@numba.njit(cache=True)
def _integral(sums: NDArray) -> NDArray:  # pragma: no cover - compiled
    """(H + 1, W + 1, C) float64 summed-area table of ``sums`` (H, W, C)."""
    h, w, nc = sums.shape
    out = np.zeros((h + 1, w + 1, nc))
    for i in range(h):
        for c in range(nc):
            run = 0.0
            for j in range(w):
                run += sums[i, j, c]
                out[i + 1, j + 1, c] = out[i, j + 1, c] + run
    return out


@numba.njit(cache=True, fastmath=_FASTMATH)
def _dense_kernel(  # pragma: no cover - compiled
    integ: NDArray, sizes: NDArray, edges: NDArray, band_start: NDArray, grow_below: float,
    evaluate: NDArray, fx: float, fy: float, cx: float, cy: float, ux: float, uy: float, uz: float,
    correct: bool, has_range: bool, cam_h: float, min_coherence: float, max_slope: float,
    slope: NDArray, coherence: NDArray, rng_out: NDArray, chosen: NDArray,
) -> None:
    """Per (coarse) pixel where ``evaluate`` is set: the window, eq 25, the correction and the gates.

    ``integ``: summed-area table of the cell tensors [Jxx, Jxy, Jyy] (zero outside the grid, as a
    constant border). The flat-ground range (camera ``cam_h`` above a level plane; NaN above the
    horizon counts as beyond every edge; 5 m without ``has_range``) picks the range band, whose window
    is ``sizes[band_start[band]]`` cells (``sizes`` increasing, odd); while that window's coherence is
    below ``grow_below`` the next larger size is taken. Writes ``slope`` [deg] (NaN where the
    coherence is below ``min_coherence`` or ``|slope| > max_slope``), ``coherence``, ``rng_out`` (the
    flat-ground range, inf above the horizon) and ``chosen`` (the index into ``sizes``).
    """
    h, w = evaluate.shape
    nk = sizes.size
    ne = edges.size
    for i in range(h):
        y = (i - cy) / fy
        for j in range(w):
            if not evaluate[i, j]:
                continue
            x = (j - cx) / fx
            rng = 5.0
            if has_range:
                ray_up = x * ux + y * uy + uz
                rng = cam_h * np.sqrt(x * x + y * y + 1.0) / -ray_up if ray_up < 0.0 else np.inf
            rng_out[i, j] = rng
            band = 0
            for e in range(ne):
                if edges[e] < rng:
                    band += 1
            k = band_start[band]
            while True:
                half = sizes[k] // 2
                i1 = max(i - half, 0)
                i2 = min(i + half + 1, h)
                j1 = max(j - half, 0)
                j2 = min(j + half + 1, w)
                a = integ[i2, j2, 0] - integ[i1, j2, 0] - integ[i2, j1, 0] + integ[i1, j1, 0]
                b = integ[i2, j2, 1] - integ[i1, j2, 1] - integ[i2, j1, 1] + integ[i1, j1, 1]
                c = integ[i2, j2, 2] - integ[i1, j2, 2] - integ[i2, j1, 2] + integ[i1, j1, 2]
                tr = a + c
                d = a - c
                aniso = np.sqrt(d * d + 4.0 * b * b)
                coh = aniso / tr if tr > 0.0 else 0.0
                if coh >= grow_below or k == nk - 1:
                    break
                k += 1
            chosen[i, j] = k
            if tr <= 0.0:
                continue
            coherence[i, j] = coh
            if aniso <= 0.0 or coh < min_coherence:
                continue
            # dominant gradient direction, eqs 23-25: 2 phi = atan2(2 Jxy, Jxx - Jyy), by half angles
            c2p = d / aniso
            f0 = np.sqrt(max(0.5 * (1.0 + c2p), 0.0))
            f1 = np.sqrt(max(0.5 * (1.0 - c2p), 0.0))
            if b < 0:
                f1 = -f1
            if correct:
                sl = np.degrees(_invert_cs(f0, f1, x, y, fx, fy, ux, uy, uz))
            else:
                phi = np.arctan2(f1, f0)
                # thesis reading: the texture elongation's angle from the image rows, up-right positive
                # (elongation = phi + 90 deg; image v points down)
                ang = -(phi + 0.5 * np.pi)
                ang = (ang + 0.5 * np.pi) % np.pi - 0.5 * np.pi
                sl = np.degrees(ang)
            if abs(sl) <= max_slope:
                slope[i, j] = sl


def _run_kernel(
    sums: NDArray, evaluate: NDArray, sizes: list[int], edges: tuple[float, ...], band_start: list[int],
    grow_below: float, camera: CameraModel | None, up: FloatArray, s: float, r0: int, cam_h: float,
    correct: bool, min_coherence: float, max_slope_deg: float, model: SlopeVarianceModel,
) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """:func:`_dense_kernel` on a grid of cells ``s`` px wide whose first row starts at image row
    ``r0`` (cell centres at ``r0 + k s + (s - 1) / 2``). Returns ``(slope, coherence, variance,
    chosen size index)`` per cell."""
    hc, wc = evaluate.shape
    off = 0.5 * (s - 1)
    if camera is not None:
        fx, fy = camera.fx_px / s, camera.fy_px / s
        cx, cy = (camera.cx_px - off) / s, (camera.cy_px - r0 - off) / s
    else:
        fx = fy = 1.0
        cx = cy = 0.0
    slope_c = np.full((hc, wc), np.nan, np.float32)
    coh_c = np.full((hc, wc), np.nan, np.float32)
    rng_c = np.full((hc, wc), np.nan, np.float32)
    chosen = np.zeros((hc, wc), np.int64)
    _dense_kernel(_integral(sums), np.asarray(sizes, np.int64), np.asarray(edges, np.float64),
                  np.asarray(band_start, np.int64), float(grow_below), evaluate, fx, fy, cx, cy,
                  float(up[0]), float(up[1]), float(up[2]), bool(correct), camera is not None,
                  float(cam_h), float(min_coherence), float(max_slope_deg),
                  slope_c, coh_c, rng_c, chosen)
    return slope_c, coh_c, model.variance_deg2(rng_c, coh_c), chosen


def slope_from_orientation(
    gradient_angle_rad: NDArray,
    u_px: NDArray,
    v_px: NDArray,
    *,
    camera: CameraModel,
    up_optical: NDArray | None = None,
) -> NDArray[np.float64]:
    """Image-plane slope [deg] from the dominant texture-gradient direction at pixels (the correction).

    Parameters
    ----------
    gradient_angle_rad : (N,) angle of the dominant image-gradient direction, atan2(dv, du) in pixel
        coordinates (u right, v down), modulo pi [rad]. The texture elongation is perpendicular to it.
    u_px, v_px : (N,) pixel coordinates (column, row).
    camera : intrinsics.
    up_optical : (3,) gravity up in the optical frame (:func:`up_in_optical`); None = level camera.

    Returns
    -------
    (N,) float64 image-plane slope [deg] (DESIGN.md), NaN where no patch fits the orientation.
    """
    up = np.array([0.0, -1.0, 0.0]) if up_optical is None else np.asarray(up_optical, dtype=np.float64)
    phi = np.asarray(gradient_angle_rad, dtype=np.float64).ravel()
    u = np.broadcast_to(np.asarray(u_px, dtype=np.float64), phi.shape).ravel()
    v = np.broadcast_to(np.asarray(v_px, dtype=np.float64), phi.shape).ravel()
    out = np.full(phi.shape, np.nan)
    for k in range(phi.size):
        if np.isfinite(phi[k]):
            out[k] = np.degrees(_invert_pixel(phi[k], (u[k] - camera.cx_px) / camera.fx_px,
                                              (v[k] - camera.cy_px) / camera.fy_px,
                                              camera.fx_px, camera.fy_px, up[0], up[1], up[2]))
    return out


# ----------------------------------------------------------------------------------------------------
# Variance model
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SlopeVarianceModel:
    """Error variance of a slope estimate [deg^2] as a function of range and coherence.

    ``std = base_deg + per_m_deg * range_m``, divided by ``max(coherence, min_coherence) /
    ref_coherence`` to the power ``coherence_power``; fitted in the accuracy study
    (``arcticnav eval slope``, docs/slope.md). Range is the flat-ground range when no depth is known.
    The defaults are the dense estimator's fit (:func:`arcticnav.eval.slope.fit_variance_model`, 100
    frames x 3 sites x overcast/flat_light, gated pixels, the estimator of docs/slope.md): z-score
    std 1.04, 76 % of the errors within 1 predicted std and 95 % within 2.
    """

    base_deg: float = 1.13
    per_m_deg: float = 0.019
    ref_coherence: float = 0.8
    coherence_power: float = 0.61
    min_coherence: float = 0.02
    far_range_m: float = 50.0

    def variance_deg2(self, range_m: NDArray, coherence: NDArray) -> NDArray[np.float32]:
        """(..) variance [deg^2]; NaN where coherence is NaN. NaN range (above the flat-ground horizon)
        counts as ``far_range_m``."""
        r = np.nan_to_num(np.asarray(range_m, dtype=np.float32), nan=self.far_range_m)
        r = np.minimum(r, self.far_range_m)
        c = np.maximum(np.asarray(coherence, dtype=np.float32), self.min_coherence)
        std = (self.base_deg + self.per_m_deg * r) * (self.ref_coherence / c) ** self.coherence_power
        return (std * std).astype(np.float32)


DEFAULT_DENSE_VARIANCE = SlopeVarianceModel()
DEFAULT_MIN_COHERENCE = 0.4  #: dense confidence gate (docs/slope.md)
DEFAULT_MAX_SLOPE_DEG = 45.0  #: plausibility gate (docs/slope.md)
DEFAULT_GROW_BELOW_COHERENCE = 0.7  #: dense windows grow below this coherence (docs/slope.md)
DEFAULT_SPARSE_MIN_COHERENCE = 0.4  #: sparse (block tensor) confidence gate (docs/slope.md)
DEFAULT_WINDOWS_PX: tuple[int, ...] = (121, 91, 75, 45)  #: dense windows by flat-ground range
DEFAULT_RANGE_EDGES_M: tuple[float, ...] = (1.5, 5.0, 15.0)  #: their range edges (docs/slope.md)
#: sparse (block tensor) model: ``std = base + per_m * range`` fitted to the study's block errors
#: (:func:`arcticnav.eval.slope.fit_range_variance`; 1.4-2.0 deg measured per range bin)
DEFAULT_SPARSE_VARIANCE = SlopeVarianceModel(base_deg=1.59, per_m_deg=0.0082, ref_coherence=1.0,
                                             coherence_power=0.0)


# ----------------------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------------------


def _gray_u8(image: NDArray) -> NDArray[np.uint8]:
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return to_gray(image)
    if image.dtype == np.float32 and image.ndim == 2:
        if image.size == 0:
            raise ValueError("expected a non-empty image")
        finite = np.nan_to_num(image, nan=0.0, posinf=1.0, neginf=0.0)
        scale = 255.0 if float(finite.max(initial=0.0)) <= 1.0 else 1.0
        return np.clip(finite * scale, 0, 255).astype(np.uint8)
    raise ValueError(
        f"expected an (H, W, 3) uint8 RGB, (H, W) uint8 or (H, W) float32 image, got {image.dtype} "
        f"{image.shape}"
    )


def _check_mask(mask: NDArray | None, shape: tuple[int, int]) -> NDArray[np.bool_]:
    if mask is None:
        m = np.zeros(shape, dtype=bool)
        m[shape[0] // 3 :, :] = True  # lower two thirds (no horizon extractor given)
        return m
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(f"mask must have the image's shape {shape}, got {m.shape}")
    if m.dtype != np.bool_:
        if m.dtype.kind not in "biu":
            raise ValueError(f"mask must be bool (or 0/255 integers), got {m.dtype}")
        m = m != 0
    return m


def _check_camera(camera: CameraModel | None, shape: tuple[int, int], correct: bool) -> None:
    if camera is None:
        if correct:
            raise ValueError("the perspective correction needs the camera intrinsics: pass camera= "
                             "(or correct=False for the thesis's uncorrected reading)")
        return
    if (camera.height_px, camera.width_px) != shape:
        raise ValueError(f"camera is {camera.width_px}x{camera.height_px} but the image is "
                         f"{shape[1]}x{shape[0]}")


# ----------------------------------------------------------------------------------------------------
# Dense estimates (eqs 23-25)
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DenseSlopes:
    """Dense slope field of one image.

    Attributes
    ----------
    slope_deg : (H, W) float32 image-plane slope [deg], NaN outside the mask or where undefined.
    coherence : (H, W) float32 in [0, 1], (l1 - l2) / (l1 + l2) of the windowed structure tensor; NaN
        outside the mask.
    variance_deg2 : (H, W) float32 error variance [deg^2] from the variance model; NaN where slope is.
    window_px : (H, W) int16 side of the averaging window used at each pixel [px].
    """

    slope_deg: NDArray[np.float32]
    coherence: NDArray[np.float32]
    variance_deg2: NDArray[np.float32]
    window_px: NDArray[np.int16]


@numba.njit(cache=True)
def _cell_sums(  # pragma: no cover - compiled
    g: NDArray, inner: NDArray, m: NDArray, s: int, r0: int, hc: int, wc: int
) -> tuple[NDArray, NDArray]:
    """Scharr gradient products of the enhanced image ``g`` (uint8) summed over ``s`` x ``s`` cells.

    Only pixels where ``inner`` (the eroded ground mask, 0/1) is set vote. Rows from ``r0`` (a multiple
    of ``s``). Returns ``(sums (hc, wc, 3) float64 [Jxx, Jxy, Jyy], ground pixel count per cell)``;
    image borders are replicated. Row by row: the products of a row in int32 (|Scharr| <= 4080, so a
    product and a sum of four fit), then summed per cell.
    """
    h, w = g.shape
    sums = np.zeros((hc, wc, 3))
    count = np.zeros((hc, wc), np.int32)
    pxx = np.zeros(w + s, np.int32)  # per-pixel products of the current row, padded to whole cells
    pxy = np.zeros(w + s, np.int32)
    pyy = np.zeros(w + s, np.int32)
    mk = np.zeros(w + s, np.int32)
    for i in range(r0, min(h, r0 + hc * s)):
        ci = (i - r0) // s
        im = i - 1 if i > 0 else 0
        ip = i + 1 if i < h - 1 else h - 1
        gm, gc, gp, ii, mi = g[im], g[i], g[ip], inner[i], m[i]
        for j in range(1, w - 1):  # interior columns, no clamping (vectorises)
            d0 = np.int32(gp[j - 1]) - np.int32(gm[j - 1])
            d1 = np.int32(gp[j]) - np.int32(gm[j])
            d2 = np.int32(gp[j + 1]) - np.int32(gm[j + 1])
            e0 = np.int32(gm[j + 1]) - np.int32(gm[j - 1])
            e1 = np.int32(gc[j + 1]) - np.int32(gc[j - 1])
            e2 = np.int32(gp[j + 1]) - np.int32(gp[j - 1])
            k = np.int32(ii[j])
            x = k * (3 * (e0 + e2) + 10 * e1)  # Scharr 3x3
            y = k * (3 * (d0 + d2) + 10 * d1)
            pxx[j] = x * x
            pxy[j] = x * y
            pyy[j] = y * y
            mk[j] = np.int32(mi[j])
        for j in (0, w - 1):  # border columns, replicated
            jm = j - 1 if j > 0 else 0
            jp = j + 1 if j < w - 1 else w - 1
            x = 3 * (np.int32(gm[jp]) - np.int32(gm[jm]) + np.int32(gp[jp]) - np.int32(gp[jm])) \
                + 10 * (np.int32(gc[jp]) - np.int32(gc[jm]))
            y = 3 * (np.int32(gp[jm]) - np.int32(gm[jm]) + np.int32(gp[jp]) - np.int32(gm[jp])) \
                + 10 * (np.int32(gp[j]) - np.int32(gm[j]))
            k = np.int32(ii[j])
            pxx[j] = k * x * x
            pxy[j] = k * x * y
            pyy[j] = k * y * y
            mk[j] = np.int32(mi[j])
        if s == 4:  # the default, unrolled
            for cj in range(wc):
                j = 4 * cj
                sums[ci, cj, 0] += pxx[j] + pxx[j + 1] + pxx[j + 2] + pxx[j + 3]
                sums[ci, cj, 1] += pxy[j] + pxy[j + 1] + pxy[j + 2] + pxy[j + 3]
                sums[ci, cj, 2] += pyy[j] + pyy[j + 1] + pyy[j + 2] + pyy[j + 3]
                count[ci, cj] += mk[j] + mk[j + 1] + mk[j + 2] + mk[j + 3]
        else:
            for cj in range(wc):
                for j in range(cj * s, cj * s + s):
                    sums[ci, cj, 0] += pxx[j]
                    sums[ci, cj, 1] += pxy[j]
                    sums[ci, cj, 2] += pyy[j]
                    count[ci, cj] += mk[j]
    return sums, count


@numba.njit(cache=True, fastmath=_FASTMATH)
def _upsample(  # pragma: no cover - compiled
    m: NDArray, slope_c: NDArray, coh_c: NDArray, var_c: NDArray, win_c: NDArray, s: int, r0: int,
    slope: NDArray, coh: NDArray, var: NDArray, win: NDArray,
) -> None:
    """Bilinear, NaN-aware up-sampling of the coarse fields (cell centres at ``r0 + k s + (s-1)/2``)
    to the masked full-resolution pixels; the window side is taken from the pixel's own cell. Every
    output pixel is written (NaN, or 0 for ``win``, off the mask and where no estimate is near).

    Separable: each output row first interpolates the coarse rows (values weighted by their
    finiteness, then normalised), then each pixel its two coarse columns; where both columns have the
    same weight (all neighbours finite, the common case) that is a plain linear interpolation."""
    h, w = m.shape
    hc, wc = slope_c.shape
    fin = np.isfinite(slope_c)
    finc = np.isfinite(coh_c)
    ja = np.empty(w, np.int64)
    jb = np.empty(w, np.int64)
    jo = np.empty(w, np.int64)
    bw = np.empty(w, np.float32)
    for j in range(w):
        jo[j] = min(j // s, wc - 1)
        fj = (j + 0.5) / s - 0.5
        j0 = int(np.floor(fj))
        bw[j] = fj - j0
        ja[j] = min(max(j0, 0), wc - 1)
        jb[j] = min(max(j0 + 1, 0), wc - 1)
    # per coarse column of the current row: normalised slope, variance, coherence and their weights
    nan = np.float32(np.nan)
    slope[:r0] = nan
    coh[:r0] = nan
    var[:r0] = nan
    win[:r0] = 0
    rs = np.empty(wc, np.float32)
    rv = np.empty(wc, np.float32)
    rw = np.empty(wc, np.float32)
    rc = np.empty(wc, np.float32)
    rcw = np.empty(wc, np.float32)
    for i in range(r0, h):
        fi = (i - r0 + 0.5) / s - 0.5
        i0 = int(np.floor(fi))
        a = np.float32(fi - i0)
        ia = min(max(i0, 0), hc - 1)
        ib = min(max(i0 + 1, 0), hc - 1)
        own_i = min((i - r0) // s, hc - 1)
        for jc in range(wc):
            wa = np.float32(1.0 - a) if fin[ia, jc] else np.float32(0.0)
            wb = a if fin[ib, jc] else np.float32(0.0)
            ws = wa + wb
            rw[jc] = ws
            if ws > 0:
                sa = slope_c[ia, jc] if wa > 0 else np.float32(0.0)
                sb = slope_c[ib, jc] if wb > 0 else np.float32(0.0)
                va = var_c[ia, jc] if wa > 0 else np.float32(0.0)
                vb = var_c[ib, jc] if wb > 0 else np.float32(0.0)
                rs[jc] = (wa * sa + wb * sb) / ws
                rv[jc] = (wa * va + wb * vb) / ws
            else:
                rs[jc] = 0.0
                rv[jc] = 0.0
            wa = np.float32(1.0 - a) if finc[ia, jc] else np.float32(0.0)
            wb = a if finc[ib, jc] else np.float32(0.0)
            ws = wa + wb
            rcw[jc] = ws
            if ws > 0:
                ca = coh_c[ia, jc] if wa > 0 else np.float32(0.0)
                cb = coh_c[ib, jc] if wb > 0 else np.float32(0.0)
                rc[jc] = (wa * ca + wb * cb) / ws
            else:
                rc[jc] = 0.0
        mi = m[i]
        wi = win_c[own_i]
        for j in range(w):
            if not mi[j]:
                slope[i, j] = nan
                var[i, j] = nan
                coh[i, j] = nan
                win[i, j] = 0
                continue
            slope[i, j] = nan
            var[i, j] = nan
            coh[i, j] = nan
            b = bw[j]
            j1 = ja[j]
            j2 = jb[j]
            w1 = rw[j1]
            w2 = rw[j2]
            if w1 == w2:
                if w1 > 0:
                    slope[i, j] = rs[j1] + b * (rs[j2] - rs[j1])
                    var[i, j] = rv[j1] + b * (rv[j2] - rv[j1])
            else:
                p1 = (1 - b) * w1
                p2 = b * w2
                ws = p1 + p2
                if ws > 1e-3:
                    slope[i, j] = (p1 * rs[j1] + p2 * rs[j2]) / ws
                    var[i, j] = (p1 * rv[j1] + p2 * rv[j2]) / ws
            w1 = rcw[j1]
            w2 = rcw[j2]
            if w1 == w2:
                if w1 > 0:
                    coh[i, j] = rc[j1] + b * (rc[j2] - rc[j1])
            else:
                p1 = (1 - b) * w1
                p2 = b * w2
                ws = p1 + p2
                if ws > 1e-3:
                    coh[i, j] = (p1 * rc[j1] + p2 * rc[j2]) / ws
            win[i, j] = wi[jo[j]]


def _enhanced(gray: NDArray[np.uint8], first_row: int, enhance: bool, clip_limit: float,
              tiles: tuple[int, int]) -> NDArray[np.uint8]:
    """CLAHE (thesis 3.2.1) of the rows from the first ground row down (the masked foreground, as in
    thesis Figure 27; the sky's histogram does not take part), tiles of the same height as over the
    whole image. Rows above are returned unenhanced (no ground pixel's gradient reads them)."""
    if not enhance:
        return gray
    h = gray.shape[0]
    ty = max(1, round(tiles[0] * (h - first_row) / h))
    g = gray.copy()
    g[first_row:] = _clahe(np.ascontiguousarray(gray[first_row:]), clip_limit=clip_limit,
                           tiles=(ty, int(tiles[1])))
    return g


def _tensor_cells(
    g: NDArray[np.uint8], m: NDArray[np.bool_], s: int, r0: int, normalize: bool, floor: float
) -> tuple[NDArray, NDArray, int, int]:
    """Structure-tensor sums (eqs 23-24) per ``s`` x ``s`` cell from row ``r0``, optionally normalised.

    Scharr gradients inside the ground eroded by 2 px (the horizon and mask edges do not vote).
    ``normalize``: each cell's tensor is divided by its trace plus ``floor`` times the median cell trace,
    so that every textured cell has about one vote whatever its contrast: a few strong straight edges
    (a melt pond's or an ice patch's outline, a cast shadow) no longer outweigh the grain of the whole
    window, and near-textureless cells (trace under the floor) keep a small weight.
    Returns ``(sums (hc, wc, 3), ground pixel count (hc, wc), hc, wc)``.
    """
    h, w = g.shape
    inner = cv2.erode(m.view(np.uint8), np.ones((5, 5), np.uint8))
    hc, wc = -(-(h - r0) // s), -(-w // s)
    sums, count = _cell_sums(g, inner, m, s, r0, hc, wc)
    if normalize:
        tr = sums[..., 0] + sums[..., 2]
        pos = tr[tr > 0]
        if pos.size:
            ref = float(np.partition(pos, pos.size // 2)[pos.size // 2])
            sums *= (1.0 / (tr + floor * ref))[..., None]
    return sums, count, hc, wc


def dense_slopes(
    image: NDArray,
    mask: NDArray | None = None,
    *,
    camera: CameraModel | None = None,
    camera_orientation_wxyz: NDArray | None = None,
    window: int | tuple[int, ...] = DEFAULT_WINDOWS_PX,
    range_edges_m: tuple[float, ...] = DEFAULT_RANGE_EDGES_M,
    camera_height_m: float = 0.4,
    enhance: bool = True,
    clip_limit: float = 2.0,
    tiles: tuple[int, int] = (8, 8),
    correct: bool = True,
    normalize_cells: bool = True,
    cell_floor: float = 0.03,
    grow_below_coherence: float = DEFAULT_GROW_BELOW_COHERENCE,
    min_coherence: float = DEFAULT_MIN_COHERENCE,
    max_slope_deg: float = DEFAULT_MAX_SLOPE_DEG,
    stride: int = 4,
    variance_model: SlopeVarianceModel = DEFAULT_DENSE_VARIANCE,
) -> DenseSlopes:
    """Dense per-pixel slope from the least-squares texture orientation (thesis eqs 23-25).

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB, (H, W) uint8 or (H, W) float32 (0-1 or 0-255) image.
    mask : (H, W) bool ground mask (region of interest, thesis 3.2.1); None: the lower two thirds.
    camera : intrinsics (needed for the perspective correction).
    camera_orientation_wxyz : (4,) orientation of the optical frame relative to gravity (any z-up frame;
        e.g. the world ENU camera pose or :func:`camera_orientation_from_roll_pitch`); None: level.
    window : side [px] of the square averaging window of eqs 23-24, or several sides chosen per pixel by
        the flat-ground range (see ``range_edges_m``; pixels above the flat-ground horizon take the
        last). Rounded to an odd number of ``stride`` cells (121 -> 124 px, 91 -> 92 px, 75 -> 76 px,
        45 -> 44 px at stride 4; ``window_px`` reports the side used). The default is from the accuracy
        study (docs/slope.md): large near the camera, where the grain is coarse in the image, small
        far away, where the terrain varies within few pixels.
    range_edges_m : ``len(window) - 1`` increasing range edges [m] between consecutive windows
        (ignored for a single window).
    camera_height_m : camera height above the ground for the flat-ground range [m].
    enhance : apply CLAHE first (thesis 3.2.1), over the rows from the first ground row down.
    clip_limit, tiles : CLAHE settings (``tiles`` as over the whole image).
    correct : apply the per-pixel perspective correction (module docstring); False gives the thesis's
        direct reading of the orientation (valid near a level camera's centre column only).
    normalize_cells : give each ``stride`` x ``stride`` cell's structure tensor one vote (its tensor
        divided by its trace plus ``cell_floor`` times the median cell trace) instead of a vote
        proportional to its gradient energy, so strong straight edges (surface outlines, shadows) do not
        dominate a window. Not meaningful at ``stride=1`` (single pixels carry no orientation).
    cell_floor : see ``normalize_cells``.
    grow_below_coherence : where the range's window has a coherence below this, the next larger of
        the ``window`` sides is used instead (repeatedly): small windows only where the texture
        carries a clear orientation at that scale. 0: windows by range only.
    min_coherence : the confidence gate: where the window's coherence is below this, the texture
        carries no usable orientation (untextured ice or water, mixed orientations at a surface
        outline) and the slope is NaN (coherence is still returned). 0 disables the gate.
    max_slope_deg : plausibility gate: estimates steeper than this are NaN. The inversion of an
        orientation no ground-like patch explains (rock streaks on a wall, a camera looking up a cliff)
        runs off towards +-90 deg; the study's true image-plane slopes never exceed 40 deg.
        ``inf`` disables it.
    stride : the structure tensor is summed over ``stride`` x ``stride`` cells, the window sums, eq 25
        and the correction are evaluated once per cell and bilinearly up-sampled (the window sums vary
        on the window's scale, tens of pixels); 1 = every pixel.
    variance_model : maps range and coherence to an error variance.

    Returns
    -------
    DenseSlopes
        All-NaN fields when the mask is empty.

    Raises
    ------
    ValueError
        On wrong image dtype/shape, a mask of another shape, missing or mismatched intrinsics, bad
        windows, edges or stride.
    """
    gray = _gray_u8(image)
    shape = gray.shape
    m = _check_mask(mask, shape)
    _check_camera(camera, shape, correct)
    windows = (window,) if isinstance(window, (int, np.integer)) else tuple(int(w) for w in window)
    if not windows or any(w < 3 for w in windows):
        raise ValueError(f"window sides must be >= 3 px, got {window}")
    range_edges_m = () if len(windows) == 1 else tuple(float(e) for e in range_edges_m)
    if len(range_edges_m) != len(windows) - 1:
        raise ValueError(f"range_edges_m needs {len(windows) - 1} edges for windows {windows}")
    if any(b <= a for a, b in itertools.pairwise(range_edges_m)):
        raise ValueError(f"range_edges_m must increase, got {range_edges_m}")
    if not 1 <= stride <= 32:
        raise ValueError(f"stride must be in [1, 32], got {stride}")
    if not cell_floor > 0:
        raise ValueError(f"cell_floor must be > 0, got {cell_floor}")
    if len(windows) > 1 and camera is None:
        raise ValueError("range-dependent windows need camera=; pass a single window otherwise")
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        nan = np.full(shape, np.nan, dtype=np.float32)
        return DenseSlopes(nan, nan.copy(), nan.copy(), np.zeros(shape, np.int16))
    up = up_in_optical(camera_orientation_wxyz)
    s = int(stride)
    m = np.ascontiguousarray(m)
    g = _enhanced(gray, int(rows[0]), enhance, clip_limit, tiles)
    r0 = (int(rows[0]) // s) * s  # cells above the ground hold no votes
    sums, count, _, _ = _tensor_cells(g, m, s, r0, normalize_cells, cell_floor)
    # Eqs 23-24: window sums over an odd number of cells per window size; the window chosen by
    # range, grown where its coherence is low; eq 25, the perspective correction, the gates and the
    # variance per cell.
    cells = [max(1, round(w / s)) | 1 for w in windows]
    sizes = sorted(set(cells))
    evaluate = cv2.dilate((count > 0).view(np.uint8), np.ones((3, 3), np.uint8)).view(np.bool_)
    slope_c, coh_c, var_c, chosen = _run_kernel(
        sums, evaluate, sizes, range_edges_m, [sizes.index(c) for c in cells], grow_below_coherence,
        camera, up, s, r0, camera_height_m, correct, min_coherence, max_slope_deg, variance_model)
    win_c = (np.asarray(sizes, np.int16) * s)[chosen]
    slope, coherence, var = (np.empty(shape, np.float32) for _ in range(3))
    win = np.empty(shape, np.int16)
    _upsample(m, slope_c, coh_c, var_c, win_c, s, r0, slope, coherence, var, win)
    return DenseSlopes(slope, coherence, var, win)


# ----------------------------------------------------------------------------------------------------
# Sparse estimates (eqs 21-22)
# ----------------------------------------------------------------------------------------------------



@numba.njit(cache=True)
def _block_hough(  # pragma: no cover - compiled
    edges: NDArray, mask: NDArray, block: int, min_fill: float, n_theta: int, mode: int, linear: bool
) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Per-block Hough transform of edge pixels inside each block's inscribed disc (eqs 21-22).

    ``linear``: each vote is split between the two nearest rho bins by its fractional rho (otherwise
    it goes to the nearest bin). Nearest-bin voting favours the pixel grid's axes and diagonals, where
    whole rows of edge pixels fall into one bin, in the energy score."""
    h, w = edges.shape
    nbi, nbj = h // block, w // block
    rad = (block - 1) / 2.0
    n_rho = 2 * int(np.ceil(rad)) + 3
    off = n_rho // 2
    # rho in fixed point: doubled offsets from the (half-integer) disc centre times cos/sin * 2^10,
    # so rho + 1/2 rounded down is one integer multiply-add and a shift per vote
    cos_t = np.empty(n_theta, np.int64)
    sin_t = np.empty(n_theta, np.int64)
    for t in range(n_theta):
        cos_t[t] = int(np.round(np.cos(t * np.pi / n_theta) * 1024.0))
        sin_t[t] = int(np.round(np.sin(t * np.pi / n_theta) * 1024.0))
    us = np.empty(nbi * nbj)
    vs = np.empty(nbi * nbj)
    phis = np.empty(nbi * nbj)
    votes = np.zeros(nbi * nbj, np.int64)
    acc = np.zeros((n_theta, n_rho), np.int32)
    score = np.zeros(n_theta)
    nb = 0
    r2 = rad * rad
    for bi in range(nbi):
        for bj in range(nbj):
            i0, j0 = bi * block, bj * block
            filled = 0
            for i in range(i0, i0 + block):
                for j in range(j0, j0 + block):
                    if mask[i, j]:
                        filled += 1
            if filled < min_fill * block * block:
                continue
            acc[:, :] = 0
            n_edge = 0
            for i in range(block):
                dy = i - rad
                ddy = 2 * i - (block - 1)
                for j in range(block):
                    dx = j - rad
                    if dx * dx + dy * dy > r2 or edges[i0 + i, j0 + j] == 0:
                        continue
                    n_edge += 1
                    ddx = 2 * j - (block - 1)
                    if linear:
                        for t in range(n_theta):
                            rf = ddx * cos_t[t] + ddy * sin_t[t]  # rho * 2048
                            r = (rf >> 11) + off
                            fr = rf & 2047
                            acc[t, r] += 2048 - fr
                            acc[t, r + 1] += fr
                    else:
                        for t in range(n_theta):
                            r = ((ddx * cos_t[t] + ddy * sin_t[t] + 1024) >> 11) + off
                            acc[t, r] += 2048
            us[nb] = j0 + rad
            vs[nb] = i0 + rad
            if n_edge < 3:
                phis[nb] = np.nan
                nb += 1
                continue
            best_t = 0
            best_v = -1.0
            vmax = 0
            for t in range(n_theta):
                sc = 0.0
                mx = 0
                for r in range(n_rho):
                    a = acc[t, r]
                    sc += np.float64(a) * np.float64(a)
                    if a > mx:
                        mx = a
                score[t] = mx if mode == 0 else sc
                if score[t] > best_v:
                    best_v = score[t]
                    best_t = t
                if mx > vmax:
                    vmax = mx
            sm = score[(best_t - 1) % n_theta]
            sp = score[(best_t + 1) % n_theta]
            den = sm - 2.0 * score[best_t] + sp
            frac = 0.5 * (sm - sp) / den if den < 0 else 0.0
            phis[nb] = (best_t + frac) * np.pi / n_theta
            votes[nb] = (vmax + 1024) // 2048
            nb += 1
    return us[:nb], vs[:nb], phis[:nb], votes[:nb]


@dataclass(frozen=True)
class SparseSlopes:
    """Per-block slope estimates of one image.

    Attributes
    ----------
    u_px, v_px : (N,) float64 block centres (column, row) [px].
    slope_deg : (N,) float64 image-plane slope [deg] of the block (NaN: none, or gated).
    votes : (N,) int64 the estimate's support: ``method="tensor"``: the block's ground pixels;
        ``method="hough"``: the accumulator value of the dominant line (eq 22's vote strength).
    variance_deg2 : (N,) float64 error variance [deg^2] (NaN where the slope is).
    field_deg : (H, W) float32 each block's slope painted over its masked pixels, NaN elsewhere.
    block_px : block side [px].
    coherence : (N,) float64 the block structure tensor's coherence (``method="tensor"``; NaN for
        ``"hough"``).
    """

    u_px: FloatArray
    v_px: FloatArray
    slope_deg: FloatArray
    votes: NDArray[np.int64]
    variance_deg2: FloatArray
    field_deg: NDArray[np.float32]
    block_px: int
    coherence: FloatArray


def _empty_sparse(shape: tuple[int, int], block: int) -> SparseSlopes:
    e = np.zeros(0)
    return SparseSlopes(e, e.copy(), e.copy(), np.zeros(0, np.int64), e.copy(),
                        np.full(shape, np.nan, np.float32), block, e.copy())


def _block_tensor_slopes(
    g: NDArray[np.uint8], m: NDArray[np.bool_], camera: CameraModel | None, up: FloatArray, block: int,
    min_fill: float, stride: int, normalize: bool, floor: float, correct: bool, min_coherence: float,
    max_slope_deg: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.int64]]:
    """Per-block structure tensor (the cells' tensors of :func:`_tensor_cells` summed over the block),
    its orientation (eq 25), the perspective correction at the block centre and the gates.
    Returns ``(u, v, slope_deg, coherence, ground pixel count)`` of the blocks with enough ground."""
    h, w = g.shape
    rows = np.flatnonzero(m.any(axis=1))
    r0 = (int(rows[0]) // block) * block  # the block grid starts at the image origin
    sums, count, _, _ = _tensor_cells(g, m, stride, r0, normalize, floor)
    k = block // stride
    nbi, nbj = (h - r0) // block, w // block
    if nbi == 0 or nbj == 0:
        z = np.zeros(0)
        return z, z.copy(), z.copy(), z.copy(), np.zeros(0, np.int64)
    bs = sums[: nbi * k, : nbj * k].reshape(nbi, k, nbj, k, 3).sum(axis=(1, 3))
    bc = count[: nbi * k, : nbj * k].reshape(nbi, k, nbj, k).sum(axis=(1, 3))
    full = bc >= min_fill * block * block
    rad = 0.5 * (block - 1)
    # (the kernel's variance is not used: the caller applies the sparse model to the block centres)
    slope_b, coh_b, _, _ = _run_kernel(bs, full, [1], (), [0], 0.0, camera, up, block, r0, 0.4, correct,
                                       min_coherence, max_slope_deg, DEFAULT_SPARSE_VARIANCE)
    bi, bj = np.nonzero(full)
    return (bj * block + rad, r0 + bi * block + rad, slope_b[bi, bj].astype(np.float64),
            coh_b[bi, bj].astype(np.float64), bc[bi, bj].astype(np.int64))


def sparse_slopes(
    image: NDArray,
    mask: NDArray | None = None,
    *,
    camera: CameraModel | None = None,
    camera_orientation_wxyz: NDArray | None = None,
    block: int = 64,
    method: str = "tensor",
    min_fill: float = 0.9,
    enhance: bool = True,
    clip_limit: float = 2.0,
    tiles: tuple[int, int] = (8, 8),
    min_coherence: float = DEFAULT_SPARSE_MIN_COHERENCE,
    max_slope_deg: float = DEFAULT_MAX_SLOPE_DEG,
    normalize_cells: bool = True,
    cell_floor: float = 0.03,
    stride: int = 4,
    canny_low: float = 60.0,
    canny_high: float = 150.0,
    theta_step_deg: float = 2.0,
    peak: str = "energy",
    linear_votes: bool = False,
    camera_height_m: float = 0.4,
    correct: bool = True,
    variance_model: SlopeVarianceModel = DEFAULT_SPARSE_VARIANCE,
) -> SparseSlopes:
    """Sparse per-block slope: one estimate per ``block`` x ``block`` block (thesis 3.2.2).

    The image is enhanced (CLAHE) and cut into blocks on a grid from the image origin; blocks whose
    ground fraction is at least ``min_fill`` get one slope each, at the block centre, through the same
    perspective correction as :func:`dense_slopes`. Two ways to find the block's texture orientation:

    - ``method="tensor"`` (default): the block's structure tensor (eqs 23-24 summed over the block,
      cells normalised as in :func:`dense_slopes`) and its orientation (eq 25), gated by coherence
      and plausibility like the dense estimate. This replaces the thesis's Hough vote: on the
      simulator frames it correlates with the truth at r 0.9-0.99 where the Hough peak gave 0.5-0.9
      (docs/slope.md).
    - ``method="hough"`` (the thesis, eqs 21-22): Canny edges inside the block's inscribed disc (so no
      direction is favoured) are Hough-transformed, ``rho = u cos(theta) + v sin(theta)``, rho in
      1 px bins. The block's line direction is either the accumulator's single maximum
      (``peak="max"``, the thesis) or the theta whose accumulator column has the most energy,
      ``sum_rho votes^2`` (``peak="energy"``), refined by a parabola through the neighbouring bins.
      The line normal ``theta`` is the dominant gradient direction. No gates.

    Parameters
    ----------
    image, mask, camera, camera_orientation_wxyz, enhance, clip_limit, tiles, correct,
    normalize_cells, cell_floor, max_slope_deg, stride :
        as in :func:`dense_slopes` (``method="tensor"``; ``block`` must be a multiple of ``stride``).
    block : block side [px].
    method : "tensor" or "hough" (above).
    min_fill : minimum ground fraction of a block.
    min_coherence : coherence gate of ``method="tensor"`` (0 disables).
    canny_low, canny_high : Canny hysteresis thresholds (``"hough"``).
    theta_step_deg : Hough angle resolution [deg] (rho resolution 1 px).
    peak : "energy" or "max" (``"hough"``, above).
    linear_votes : split each Hough vote between the two nearest rho bins (otherwise the nearest bin).
        With nearest-bin votes the energy favours the pixel grid's axes and diagonals at a 1 deg theta
        step; at the default 2 deg it does not matter (docs/slope.md).
    camera_height_m : camera height for the flat-ground range of the variance model [m].
    variance_model : maps the flat-ground range (and the coherence, ``"tensor"``) to a variance.

    Returns
    -------
    SparseSlopes
        Empty arrays (and an all-NaN field) when no block has enough ground.

    Raises
    ------
    ValueError
        On wrong image dtype/shape, mask shape, missing intrinsics, ``block`` < 8 or not a multiple of
        ``stride``, an unknown ``method`` or ``peak``.
    """
    gray = _gray_u8(image)
    shape = gray.shape
    m = np.ascontiguousarray(_check_mask(mask, shape))
    _check_camera(camera, shape, correct)
    if block < 8:
        raise ValueError(f"block must be >= 8 px, got {block}")
    if method not in ("tensor", "hough"):
        raise ValueError(f"method must be 'tensor' or 'hough', got {method!r}")
    if method == "tensor" and (not 1 <= stride <= 32 or block % stride):
        raise ValueError(f"block ({block}) must be a multiple of stride ({stride}, 1-32)")
    mode = {"max": 0, "energy": 1}.get(peak)
    if mode is None:
        raise ValueError(f"peak must be 'max' or 'energy', got {peak!r}")
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return _empty_sparse(shape, int(block))
    up = up_in_optical(camera_orientation_wxyz)
    g = _enhanced(gray, int(rows[0]), enhance, clip_limit, tiles)
    rad = (block - 1) / 2.0
    if method == "tensor":
        u, v, slope, coh, votes = _block_tensor_slopes(g, m, camera, up, int(block), float(min_fill),
                                                       int(stride), normalize_cells, cell_floor, correct,
                                                       min_coherence, max_slope_deg)
    else:
        # Canny on the rows from just above the ground down (the rest is masked out anyway)
        edges = np.zeros(shape, np.uint8)
        r0 = max(int(rows[0]) - 4, 0)
        edges[r0:] = cv2.Canny(np.ascontiguousarray(g[r0:]), canny_low, canny_high)
        inner = cv2.erode(m.view(np.uint8), np.ones((5, 5), np.uint8))
        edges = cv2.bitwise_and(edges, edges, mask=inner)
        n_theta = max(8, int(round(180.0 / theta_step_deg)))
        u, v, phi, votes = _block_hough(edges, m, int(block), float(min_fill), n_theta, mode,
                                        bool(linear_votes))
        coh = np.full(u.shape, np.nan)
        if correct:
            slope = slope_from_orientation(phi, u, v, camera=camera, up_optical=up) if u.size else u.copy()
        else:
            ang = -(phi + 0.5 * np.pi)
            slope = np.degrees((ang + 0.5 * np.pi) % np.pi - 0.5 * np.pi)
    if u.size == 0:
        return _empty_sparse(shape, int(block))
    field = np.full(shape, np.nan, np.float32)
    for k in range(u.size):
        i0, j0 = int(v[k] - rad), int(u[k] - rad)
        sub = field[i0 : i0 + block, j0 : j0 + block]
        sub[m[i0 : i0 + block, j0 : j0 + block]] = slope[k]
    if camera is not None:
        x, y = (u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px
        ray_up = x * up[0] + y * up[1] + up[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            rng = np.where(ray_up < 0, camera_height_m * np.sqrt(x * x + y * y + 1.0) / -ray_up, np.nan)
    else:
        rng = np.full(u.shape, 5.0)
    var = variance_model.variance_deg2(rng, np.where(np.isfinite(coh), coh, 1.0)).astype(np.float64)
    var[~np.isfinite(slope)] = np.nan
    return SparseSlopes(u, v, slope, votes, var, field, int(block), coh)
