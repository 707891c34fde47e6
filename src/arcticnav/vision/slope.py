"""Terrain slope from foreshortened surface texture, sparse and dense (thesis 3.2, eqs 17-25).

A fine isotropic surface texture (snow grain) seen in perspective is compressed along the direction in
which the surface recedes from the camera, so its local image-gradient orientation carries the
surface's orientation. Two estimators measure that orientation:

- :func:`dense_slopes`: per pixel, the least-squares orientation of the image gradient over a window
  (the fingerprint ridge-orientation method, eqs 23-25), with its coherence;
- :func:`sparse_slopes`: per block, the dominant line of a Hough transform of the CLAHE-enhanced,
  Canny-edged image (eqs 21-22), with its vote count.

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
]

FloatArray = NDArray[np.float64]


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
    return quat_to_matrix(q).T @ np.array([0.0, 0.0, 1.0])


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


@numba.njit(cache=True, inline="always")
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
def _dense_kernel(  # pragma: no cover - compiled
    jxx: NDArray, jxy: NDArray, jyy: NDArray, mask: NDArray, fx: float, fy: float, cx: float, cy: float,
    ux: float, uy: float, uz: float, correct: bool,
    slope: NDArray, coherence: NDArray,
) -> None:
    h, w = jxx.shape
    for i in range(h):
        y = (i - cy) / fy
        for j in range(w):
            if not mask[i, j]:
                continue
            a = jxx[i, j]
            b = jxy[i, j]
            c = jyy[i, j]
            tr = a + c
            if tr <= 0.0:
                continue
            d = a - c
            aniso = np.sqrt(d * d + 4.0 * b * b)
            coherence[i, j] = aniso / tr
            if aniso <= 0.0:
                continue
            # dominant gradient direction, eqs 23-25: 2 phi = atan2(2 Jxy, Jxx - Jyy), by half angles
            c2p = d / aniso
            f0 = np.sqrt(max(0.5 * (1.0 + c2p), 0.0))
            f1 = np.sqrt(max(0.5 * (1.0 - c2p), 0.0))
            if b < 0:
                f1 = -f1
            if correct:
                slope[i, j] = np.degrees(_invert_cs(f0, f1, (j - cx) / fx, y, fx, fy, ux, uy, uz))
            else:
                phi = np.arctan2(f1, f0)
                # thesis reading: the texture elongation's angle from the image rows, up-right positive
                # (elongation = phi + 90 deg; image v points down)
                ang = -(phi + 0.5 * np.pi)
                ang = (ang + 0.5 * np.pi) % np.pi - 0.5 * np.pi
                slope[i, j] = np.degrees(ang)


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
    frames x 3 sites x overcast/flat_light, gated pixels): z-score std 1.04, 95 % of errors within 2
    predicted std.
    """

    base_deg: float = 1.36
    per_m_deg: float = 0.026
    ref_coherence: float = 0.8
    coherence_power: float = 0.64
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
DEFAULT_SPARSE_VARIANCE = SlopeVarianceModel(base_deg=2.0, per_m_deg=0.15, ref_coherence=1.0,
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


def _windows_by_range(
    windows: tuple[int, ...], range_edges_m: tuple[float, ...], rng: NDArray[np.float32]
) -> NDArray[np.intp]:
    """Index into ``windows`` per pixel from the flat-ground range."""
    idx = np.searchsorted(np.asarray(range_edges_m, dtype=np.float32), np.nan_to_num(rng, nan=np.inf))
    return np.minimum(idx, len(windows) - 1)


@numba.njit(cache=True)
def _cell_sums(  # pragma: no cover - compiled
    g: NDArray, inner: NDArray, m: NDArray, s: int, r0: int, hc: int, wc: int
) -> tuple[NDArray, NDArray]:
    """Scharr gradient products of the enhanced image ``g`` (uint8) summed over ``s`` x ``s`` cells.

    Only pixels where ``inner`` (the eroded ground mask) is set vote. Rows from ``r0`` (a multiple of
    ``s``). Returns ``(sums (hc, wc, 3) float64 [Jxx, Jxy, Jyy], ground pixel count per cell)``; image
    borders are replicated.
    """
    h, w = g.shape
    sums = np.zeros((hc, wc, 3))
    count = np.zeros((hc, wc), np.int32)
    for i in range(r0, h):
        ci = (i - r0) // s
        if ci >= hc:
            break
        im = i - 1 if i > 0 else 0
        ip = i + 1 if i < h - 1 else h - 1
        for j in range(w):
            if m[i, j]:
                count[ci, j // s] += 1
            if not inner[i, j]:
                continue
            jm = j - 1 if j > 0 else 0
            jp = j + 1 if j < w - 1 else w - 1
            a00 = np.float64(g[im, jm])
            a01 = np.float64(g[im, j])
            a02 = np.float64(g[im, jp])
            a10 = np.float64(g[i, jm])
            a12 = np.float64(g[i, jp])
            a20 = np.float64(g[ip, jm])
            a21 = np.float64(g[ip, j])
            a22 = np.float64(g[ip, jp])
            gx = 3.0 * (a02 - a00 + a22 - a20) + 10.0 * (a12 - a10)  # Scharr 3x3
            gy = 3.0 * (a20 - a00 + a22 - a02) + 10.0 * (a21 - a01)
            cj = j // s
            sums[ci, cj, 0] += gx * gx
            sums[ci, cj, 1] += gx * gy
            sums[ci, cj, 2] += gy * gy
    return sums, count


@numba.njit(cache=True)
def _upsample(  # pragma: no cover - compiled
    m: NDArray, slope_c: NDArray, coh_c: NDArray, var_c: NDArray, win_c: NDArray, s: int, r0: int,
    slope: NDArray, coh: NDArray, var: NDArray, win: NDArray,
) -> None:
    """Bilinear, NaN-aware up-sampling of the coarse fields (cell centres at ``r0 + k s + (s-1)/2``)
    to the masked full-resolution pixels; the window side is taken from the pixel's own cell."""
    h, w = m.shape
    hc, wc = slope_c.shape
    # premultiplied planes: [slope w, var w, w, coh wc, wc] with w = finite slope, wc = finite coherence
    pl = np.zeros((hc, wc, 5), np.float32)
    for i in range(hc):
        for j in range(wc):
            if np.isfinite(slope_c[i, j]):
                pl[i, j, 0] = slope_c[i, j]
                pl[i, j, 1] = var_c[i, j]
                pl[i, j, 2] = 1.0
            if np.isfinite(coh_c[i, j]):
                pl[i, j, 3] = coh_c[i, j]
                pl[i, j, 4] = 1.0
    ja = np.empty(w, np.int64)
    jb = np.empty(w, np.int64)
    bw = np.empty(w, np.float32)
    for j in range(w):
        fj = (j + 0.5) / s - 0.5
        j0 = int(np.floor(fj))
        bw[j] = fj - j0
        ja[j] = min(max(j0, 0), wc - 1)
        jb[j] = min(max(j0 + 1, 0), wc - 1)
    rb = np.empty((wc, 5), np.float32)  # the coarse planes interpolated to the current row
    for i in range(r0, h):
        fi = (i - r0 + 0.5) / s - 0.5
        i0 = int(np.floor(fi))
        a = np.float32(fi - i0)
        ia = min(max(i0, 0), hc - 1)
        ib = min(max(i0 + 1, 0), hc - 1)
        own_i = min((i - r0) // s, hc - 1)
        for jc in range(wc):
            for ch in range(5):
                rb[jc, ch] = (1 - a) * pl[ia, jc, ch] + a * pl[ib, jc, ch]
        for j in range(w):
            if not m[i, j]:
                continue
            b = bw[j]
            j1 = ja[j]
            j2 = jb[j]
            ws = (1 - b) * rb[j1, 2] + b * rb[j2, 2]
            if ws > 1e-3:
                slope[i, j] = ((1 - b) * rb[j1, 0] + b * rb[j2, 0]) / ws
                var[i, j] = ((1 - b) * rb[j1, 1] + b * rb[j2, 1]) / ws
            wcoh = (1 - b) * rb[j1, 4] + b * rb[j2, 4]
            if wcoh > 1e-3:
                coh[i, j] = ((1 - b) * rb[j1, 3] + b * rb[j2, 3]) / wcoh
            win[i, j] = win_c[own_i, min(j // s, wc - 1)]


def dense_slopes(
    image: NDArray,
    mask: NDArray | None = None,
    *,
    camera: CameraModel | None = None,
    camera_orientation_wxyz: NDArray | None = None,
    window: int | tuple[int, ...] = (91, 121),
    range_edges_m: tuple[float, ...] = (5.0,),
    camera_height_m: float = 0.4,
    enhance: bool = True,
    clip_limit: float = 2.0,
    tiles: tuple[int, int] = (8, 8),
    correct: bool = True,
    min_coherence: float = DEFAULT_MIN_COHERENCE,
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
        the flat-ground range (growing with range; see ``range_edges_m``). Rounded to an odd number of
        ``stride`` cells (91 -> 92 px, 121 -> 124 px at stride 4; ``window_px`` reports the side used).
    range_edges_m : ``len(window) - 1`` range edges [m] between consecutive windows.
    camera_height_m : camera height above the ground for the flat-ground range [m].
    enhance : apply CLAHE first (thesis 3.2.1).
    clip_limit, tiles : CLAHE settings.
    correct : apply the per-pixel perspective correction (module docstring); False gives the thesis's
        direct reading of the orientation (valid near a level camera's centre column only).
    min_coherence : the confidence gate: where the window's coherence is below this, the texture
        carries no usable orientation (untextured ice or water, mixed orientations at a surface
        outline) and the slope is NaN (coherence is still returned). 0 disables the gate. The default
        is chosen in the accuracy study (docs/slope.md).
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
        On wrong image dtype/shape, a mask of another shape, missing or mismatched intrinsics.
    """
    gray = _gray_u8(image)
    shape = gray.shape
    m = _check_mask(mask, shape)
    _check_camera(camera, shape, correct)
    windows = (window,) if isinstance(window, (int, np.integer)) else tuple(int(w) for w in window)
    if not windows or any(w < 3 for w in windows):
        raise ValueError(f"window sides must be >= 3 px, got {window}")
    if len(range_edges_m) != len(windows) - 1:
        raise ValueError(f"range_edges_m needs {len(windows) - 1} edges for windows {windows}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if len(windows) > 1 and camera is None:
        raise ValueError("range-dependent windows need camera=; pass a single window otherwise")
    nan = np.full(shape, np.nan, dtype=np.float32)
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return DenseSlopes(nan, nan.copy(), nan.copy(), np.zeros(shape, np.int16))
    up = up_in_optical(camera_orientation_wxyz)
    s = int(stride)
    # Preprocessing (3.2.1): CLAHE; Scharr gradients inside the ground only (eroded by 2 px, so the
    # horizon edge does not vote), their products summed per stride x stride cell (eqs 23-24).
    g = _clahe(gray, clip_limit=clip_limit, tiles=tiles) if enhance else gray
    m = np.ascontiguousarray(m)
    inner = cv2.erode(m.view(np.uint8), np.ones((5, 5), np.uint8))
    r0 = (int(rows[0]) // s) * s  # cells above the ground hold no votes
    hc, wc = -(-(shape[0] - r0) // s), -(-shape[1] // s)
    sums, count = _cell_sums(g, inner, m, s, r0, hc, wc)
    # Coarse pixel k sits at the centre of its cell, full-resolution r0 + k s + (s - 1) / 2.
    off = 0.5 * (s - 1)
    if camera is not None:
        fx, fy = camera.fx_px / s, camera.fy_px / s
        cx, cy = (camera.cx_px - off) / s, (camera.cy_px - r0 - off) / s
        rng_c = flat_ground_range_m(CameraModel(wc, hc, fx, fy, cx, cy), up, camera_height_m=camera_height_m)
    else:
        fx = fy = 1.0
        cx = cy = 0.0
        rng_c = np.full((hc, wc), 5.0, np.float32)
    # Eqs 23-24: window sums over an odd number of cells per window size, chosen by range.
    cells = [max(1, int(round(w / s))) | 1 for w in windows]
    sel_c = np.zeros((hc, wc), np.intp) if len(windows) == 1 else _windows_by_range(windows, range_edges_m, rng_c)
    j = None
    for k, nw in enumerate(cells):
        pick = sel_c == k
        if not pick.any():
            continue
        box = cv2.boxFilter(sums, -1, (nw, nw), normalize=False, borderType=cv2.BORDER_CONSTANT)
        j = box if j is None else np.where(pick[..., None], box, j)
    evaluate = cv2.dilate((count > 0).view(np.uint8), np.ones((3, 3), np.uint8)).view(np.bool_)
    slope_c = np.full((hc, wc), np.nan, np.float32)
    coh_c = np.full((hc, wc), np.nan, np.float32)
    # Eq 25, the perspective correction and the coherence gate per cell.
    _dense_kernel(np.ascontiguousarray(j[..., 0]), np.ascontiguousarray(j[..., 1]),
                  np.ascontiguousarray(j[..., 2]), evaluate, fx, fy, cx, cy,
                  up[0], up[1], up[2], correct, slope_c, coh_c)
    if min_coherence > 0:
        slope_c[~(coh_c >= min_coherence)] = np.nan
    var_c = variance_model.variance_deg2(rng_c, coh_c)
    win_c = (np.asarray(cells, np.int16) * s)[sel_c]
    slope, coherence, var = nan, nan.copy(), nan.copy()
    win = np.zeros(shape, np.int16)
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
    slope_deg : (N,) float64 image-plane slope [deg] of the block's dominant Hough line (NaN: none).
    votes : (N,) int64 accumulator value of that line (eq 22's vote strength).
    variance_deg2 : (N,) float64 error variance [deg^2].
    field_deg : (H, W) float32 each block's slope painted over its masked pixels, NaN elsewhere.
    block_px : block side [px].
    """

    u_px: FloatArray
    v_px: FloatArray
    slope_deg: FloatArray
    votes: NDArray[np.int64]
    variance_deg2: FloatArray
    field_deg: NDArray[np.float32]
    block_px: int


def sparse_slopes(
    image: NDArray,
    mask: NDArray | None = None,
    *,
    camera: CameraModel | None = None,
    camera_orientation_wxyz: NDArray | None = None,
    block: int = 64,
    min_fill: float = 0.9,
    enhance: bool = True,
    clip_limit: float = 2.0,
    tiles: tuple[int, int] = (8, 8),
    canny_low: float = 60.0,
    canny_high: float = 150.0,
    theta_step_deg: float = 2.0,
    peak: str = "energy",
    linear_votes: bool = False,
    camera_height_m: float = 0.4,
    correct: bool = True,
    variance_model: SlopeVarianceModel = DEFAULT_SPARSE_VARIANCE,
) -> SparseSlopes:
    """Sparse per-block slope from the dominant Hough line of the texture edges (thesis eqs 21-22).

    The image is enhanced (CLAHE), edged (Canny) and cut into ``block`` x ``block`` blocks; in each block
    whose ground fraction is at least ``min_fill``, the edges inside the block's inscribed disc (so that
    every direction has the same chord length and the diagonals are not favoured) are Hough-transformed,
    ``rho = u cos(theta) + v sin(theta)`` (eq 22), rho in 1 px bins. The block's line direction is either
    the accumulator's single maximum (``peak="max"``, the thesis) or the theta whose accumulator column
    has the most energy, ``sum_rho votes^2`` (``peak="energy"``: all collinear edge runs at that angle
    count, not only the longest, which is far steadier on fine grain), refined by a parabola through the
    neighbouring bins. The line normal ``theta`` is the dominant gradient direction, which the
    perspective correction turns into a slope at the block centre.

    Parameters
    ----------
    image, mask, camera, camera_orientation_wxyz, enhance, clip_limit, tiles, correct :
        as in :func:`dense_slopes`.
    block : block side [px].
    min_fill : minimum ground fraction of a block.
    canny_low, canny_high : Canny hysteresis thresholds.
    theta_step_deg : Hough angle resolution [deg] (rho resolution 1 px).
    peak : "energy" or "max" (see above).
    linear_votes : split each vote between the two nearest rho bins (otherwise the nearest bin). With
        nearest-bin votes the energy favours the pixel grid's axes and diagonals (at a 1 deg theta step
        the study frames' error std rose to 30 deg; at the default 2 deg, which misses 45 deg, it does
        not matter, and on the simulator frames neither is better: docs/slope.md).

    Returns
    -------
    SparseSlopes
        Empty arrays (and an all-NaN field) when no block has enough ground.
    """
    gray = _gray_u8(image)
    shape = gray.shape
    m = _check_mask(mask, shape)
    _check_camera(camera, shape, correct)
    if block < 8:
        raise ValueError(f"block must be >= 8 px, got {block}")
    up = up_in_optical(camera_orientation_wxyz)
    g = _clahe(gray, clip_limit=clip_limit, tiles=tiles) if enhance else gray
    # Canny on the rows from just above the ground down (the rest is masked out anyway)
    rows = np.flatnonzero(m.any(axis=1))
    edges = np.zeros(shape, np.uint8)
    if rows.size:
        r0 = max(int(rows[0]) - 4, 0)
        edges[r0:] = cv2.Canny(np.ascontiguousarray(g[r0:]), canny_low, canny_high)
    inner = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8))
    edges = cv2.bitwise_and(edges, edges, mask=inner)
    rad = (block - 1) / 2.0
    n_theta = max(8, int(round(180.0 / theta_step_deg)))
    mode = {"max": 0, "energy": 1}.get(peak)
    if mode is None:
        raise ValueError(f"peak must be 'max' or 'energy', got {peak!r}")
    u, v, phi, votes = _block_hough(edges, m, int(block), float(min_fill), n_theta, mode, bool(linear_votes))
    if correct:
        slope = slope_from_orientation(phi, u, v, camera=camera, up_optical=up) if u.size else u.copy()
    else:
        ang = -(phi + 0.5 * np.pi)
        slope = np.degrees((ang + 0.5 * np.pi) % np.pi - 0.5 * np.pi)
    field = np.full(shape, np.nan, np.float32)
    for k in range(u.size):
        i0, j0 = int(v[k] - rad), int(u[k] - rad)
        sub = field[i0 : i0 + block, j0 : j0 + block]
        sub[m[i0 : i0 + block, j0 : j0 + block]] = slope[k]
    if camera is not None and u.size:
        x, y = (u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px
        ray_up = x * up[0] + y * up[1] + up[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            rng = np.where(ray_up < 0, camera_height_m * np.sqrt(x * x + y * y + 1.0) / -ray_up, np.nan)
    else:
        rng = np.full(u.shape, 5.0)
    var = variance_model.variance_deg2(rng, np.ones_like(u)).astype(np.float64)
    var[~np.isfinite(slope)] = np.nan
    return SparseSlopes(u, v, slope, votes, var, field, block)
