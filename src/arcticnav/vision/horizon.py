"""Horizon-line extraction (HL), thesis 3.1.4, eqs 11-16, Figures 21-23.

The region of interest of a glacier image is the traversable ground below the horizon. Colour alone
cannot find it under overcast skies or white-out, where ground, cloud and snow-covered mountains share
one grey. HL instead looks for *strong line segments* and extends them into ambiguous parts, as a person
does:

1. seed statistics: an intensity histogram of a trapezoidal seed region ``S`` in front of the rover
   gives the median, the quartiles ``Q_S = (Q1, Q2, Q3)`` and the central 95 % range;
2. Canny edges, simplified into piecewise-linear pieces by Ramer-Douglas-Peucker (``cv2.approxPolyDP``);
   pieces shorter than a minimum length are dropped; the rest are the candidate segments;
3. five weights per candidate: ``W_len`` (eq 11), ``W_below`` (eq 12), ``W_above`` (eq 13),
   ``W_column`` (eqs 14-15) and ``W_dist`` (eq 16, distance to the horizon predicted from the camera
   pose, or to the level-camera horizon when no pose is given); their product ranks the candidates;
4. the best candidate seeds the horizon; from each of its ends a greedy search compares *joining* the
   next candidate (connection cost minus the candidate's weight) with *extending* the current line to
   that candidate's far end, executes the cheaper, and repeats until the image edge.

``mode="ground"`` returns the traversable foreground (thesis ROI: mountains are background);
``mode="sky"`` runs the same machinery on the vertically flipped image with the seed region in the
sky, so the result is the skyline (everything that is not sky is "below the horizon").

Choices the thesis leaves open (documented in docs/roi.md): the work is done on a copy scaled to at
most ``work_width_px`` columns (240 in ground mode, 160 in sky mode: the horizon is a large structure)
and the chosen horizon is then refined at full resolution (:func:`refine_rows`);
the normalisation constant ``alpha`` of eqs 12-13 is ``1 / (sqrt(3) * (p99 - p1))`` of the image
intensity, so the colour weights adapt to the contrast of the frame (white-out included) instead of to
the full 0-255 range; the Gaussian kernel of eq 16 is unnormalised (peak 1). With a pose in ground
mode a second edge pass adds long, faint edges near the predicted horizon (step 2b), and the refined
line is moved below a thin dark line at the boundary (:func:`_line_skip`). In ground mode the
refinement also snaps each column to the nearest one-row step, and region stages then move runs of
columns where the line is off the drivable surface's far edge: up to the lower end of uniform fog
(:func:`fog_skip`), down past a mountain's snowy foot (:func:`foot_skip`), and to the top row where
the traced line leaves the image or lies in the top rows with nothing above it but ground (rising
terrain; :func:`top_rows`). In sky mode eqs 12-15
take colour and the shape of the sky into account (:func:`_sky_weights`): a blue-red chroma channel
in the band statistics, one-sided "sky-like" tests, and the checks that the region above a candidate
is sky and that the candidate is the lowest boundary of the sky (a cloud edge has sky below it).

Speed (docs/roi.md "Timing"): the hot path uses bit-exact replacements of a few library calls
(:func:`gaussian_blur_u8`, :func:`resize_area_u8`, :func:`percentile_int`, :func:`percentile_float`)
and small numba kernels; they change no result.

Everything here is pure: arrays in, new arrays out, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from arcticnav.types import CameraModel, Pose
from arcticnav.vision.enhance import check_image, clahe, to_gray

__all__ = [
    "HorizonCandidates",
    "HorizonResult",
    "candidate_weights",
    "chroma_image",
    "extract_horizon",
    "fog_skip",
    "foot_skip",
    "gaussian_blur_u8",
    "mask_from_rows",
    "percentile_float",
    "percentile_int",
    "predicted_horizon_rows",
    "refine_rows",
    "resize_area_u8",
    "rows_from_mask",
    "seed_region_mask",
    "seed_statistics",
    "top_rows",
]

MODES = ("ground", "sky")
_SAMPLES_PER_SEGMENT = 16


@dataclass(frozen=True)
class HorizonCandidates:
    """What HL weighed, for figures (thesis Figure 22) and diagnostics. Full-image pixel coordinates.

    Attributes
    ----------
    segments : (S, 4) float64 ``x1, y1, x2, y2`` of each candidate, ``x1 <= x2``.
    weights : dict name -> (S,) float64: ``len``, ``below``, ``above``, ``column``, ``dist`` and the
        product ``total``.
    seed : index of the seed segment, -1 when there was none.
    path : (P, 4) float64 pieces of the final horizon polyline ``x1, y1, x2, y2``.
    path_inferred : (P,) bool, True for inferred pieces (connections and extensions), False for pieces
        that lie on a candidate segment.
    predicted_rows : (W,) float64 predicted horizon used by ``W_dist`` (row of the first ground pixel).
    """

    segments: NDArray[np.float64]
    weights: dict[str, NDArray[np.float64]]
    seed: int
    path: NDArray[np.float64]
    path_inferred: NDArray[np.bool_]
    predicted_rows: NDArray[np.float64]


@dataclass(frozen=True)
class HorizonResult:
    """The extracted horizon.

    Attributes
    ----------
    rows : (W,) float64, per column the row index of the first pixel below the horizon (the boundary
        lies half a pixel above it); the same convention as ``FrameTruth.horizon_rows``. In
        ``[0, H - 1]``, so the mask is never empty.
    mask : (H, W) bool, True below the horizon (ground in ``mode="ground"``, not-sky in ``"sky"``).
    degraded : True when no usable candidate was found and ``rows`` is the previous, the predicted or
        the level-camera horizon (``reason`` says which and why).
    candidates : the weighed candidates, for figures.
    mode : ``"ground"`` or ``"sky"``.
    reason : empty, or why the result is degraded.
    """

    rows: NDArray[np.float64]
    mask: NDArray[np.bool_]
    degraded: bool
    candidates: HorizonCandidates
    mode: str = "ground"
    reason: str = ""
    extras: dict = field(default_factory=dict)


def _clip(values: NDArray, lo: float, hi: float) -> NDArray:
    """``np.clip`` for NaN-free arrays as two ufunc calls (np.clip's Python wrapper costs ~10 us a call)."""
    return np.minimum(np.maximum(values, lo), hi)


# --------------------------------------------------------------------------------------------------
# geometry helpers


def predicted_horizon_rows(
    camera: CameraModel, pose: Pose, *, width_px: int | None = None, height_px: int | None = None
) -> NDArray[np.float64] | None:
    """Horizon of a flat, infinite ground plane seen from a camera with orientation ``pose``.

    Parameters
    ----------
    camera : pinhole intrinsics; scaled to ``width_px`` x ``height_px`` when those differ.
    pose : ``camera_optical`` in a z-up, gravity-aligned frame (world ENU, or a level ``base_link``);
        only the orientation is used (the camera height is negligible against horizon distances).

    Returns
    -------
    (W,) float64 row of the first pixel below the horizon line (rays with zero elevation), or None when
    the optical y axis is (nearly) vertical and the horizon is not a function of the column.
    """
    w = int(width_px or camera.width_px)
    h = int(height_px or camera.height_px)
    sx, sy = w / camera.width_px, h / camera.height_px
    fx, fy = camera.fx_px * sx, camera.fy_px * sy
    cx, cy = (camera.cx_px + 0.5) * sx - 0.5, (camera.cy_px + 0.5) * sy - 0.5
    r20, r21, r22 = _gravity_row(pose.orientation_wxyz)
    if abs(r21) < 1e-3:
        return None
    xn = (np.arange(w, dtype=np.float64) - cx) / fx
    yn = -(r20 * xn + r22) / r21
    # Which side is ground: the side where rays point down (world z < 0 below the line iff r21 < 0).
    if r21 > 0:  # camera upside down: the "ground" lies above the line; not a horizon we can use
        return None
    return cy + fy * yn + 0.5


def _gravity_row(q_wxyz) -> tuple[float, float, float]:
    """Bottom row ``R[2, :]`` of :func:`arcticnav.geometry.quat_to_matrix` (the world z axis in the
    camera frame), in Python floats with the same operations in the same order, so equal to the last
    bit, without the ~40 us of NumPy calls of the general function."""
    w, x, y, z = (float(v) for v in np.asarray(q_wxyz, dtype=np.float64).reshape(4))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)


def mask_from_rows(rows: NDArray[np.float64], height_px: int) -> NDArray[np.bool_]:
    """(H, W) bool mask, True at and below ``rows`` (first ground row per column, rounded)."""
    rows = np.asarray(rows, dtype=np.float64)
    dtype = np.int16 if height_px < 2**15 else np.int32  # a narrower compare is a faster one
    start = _clip(np.ceil(rows - 0.5), 0, height_px).astype(dtype)
    return np.arange(height_px, dtype=dtype)[:, None] >= start[None, :]


def rows_from_mask(mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """First True row per column of an (H, W) bool mask; ``H`` where a column has none."""
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"expected a (H, W) bool mask, got shape {mask.shape}")
    first = np.argmax(mask, axis=0).astype(np.float64)
    first[~mask.any(axis=0)] = mask.shape[0]
    return first


def seed_region_mask(
    height_px: int, width_px: int, *, height_frac: float = 0.2, bottom_frac: float = 0.8, top_frac: float = 0.4
) -> NDArray[np.bool_]:
    """The trapezoidal seed region ``S`` directly in front of the rover (thesis 3.1.1, 3.1.4).

    Parameters
    ----------
    height_frac : trapezoid height as a fraction of the image height (from the bottom row).
    bottom_frac, top_frac : widths of its bottom and top edges as fractions of the image width, centred.

    Returns
    -------
    (H, W) bool, True inside the trapezoid (at least one pixel).
    """
    h, w = int(height_px), int(width_px)
    r0, suffix = _seed_rows(h, w, height_frac=height_frac, bottom_frac=bottom_frac, top_frac=top_frac)
    mask = np.zeros((h, w), dtype=bool)
    mask[r0:] = suffix
    if not mask.any():
        mask[h - 1, w // 2] = True
    return mask


def _seed_rows(h: int, w: int, *, height_frac: float = 0.2, bottom_frac: float = 0.8, top_frac: float = 0.4
               ) -> tuple[int, NDArray[np.bool_]]:
    """The rows of :func:`seed_region_mask` that hold the trapezoid: first row ``r0`` and the
    (H - r0, W) mask of rows ``r0..H-1`` (possibly empty)."""
    top = h * (1.0 - height_frac)
    rows = np.arange(h, dtype=np.float64)
    r0 = int(np.searchsorted(rows, top, side="left"))  # rows >= top: a suffix of the rows
    rows = rows[r0:, None]
    cols = np.arange(w, dtype=np.float64)[None, :]
    t = _clip((rows - top) / max(h * height_frac, 1e-9), 0.0, 1.0)  # 0 at the top edge, 1 at the bottom
    half = 0.5 * w * (top_frac + (bottom_frac - top_frac) * t)
    return r0, np.abs(cols - (w - 1) / 2.0) <= half


def _seed_statistics_default(gray: NDArray[np.uint8]) -> dict[str, float]:
    """:func:`seed_statistics` of the default :func:`seed_region_mask`, without building the full mask
    (the histogram does not depend on the pixel order; same result to the last bit)."""
    h, w = gray.shape
    r0, suffix = _seed_rows(h, w)
    values = gray[r0:][suffix]
    if values.size == 0:
        values = gray[h - 1:h, w // 2]
    hist = np.bincount(values.ravel(), minlength=256).astype(np.float64)
    cdf = np.cumsum(hist) / max(hist.sum(), 1.0)
    return {"p2_5": float(np.searchsorted(cdf, 0.025)), "q1": float(np.searchsorted(cdf, 0.25)),
            "median": float(np.searchsorted(cdf, 0.5)), "q3": float(np.searchsorted(cdf, 0.75)),
            "p97_5": float(np.searchsorted(cdf, 0.975))}


def seed_statistics(gray: NDArray[np.uint8], seed: NDArray[np.bool_]) -> dict[str, float]:
    """Median, quartiles and central 95 % range of the seed region's intensity histogram (3.1.4).

    Returns
    -------
    dict with ``q1, median, q3, p2_5, p97_5`` (intensity levels, 0-255).
    """
    hist = np.bincount(gray[seed].ravel(), minlength=256).astype(np.float64)
    cdf = np.cumsum(hist) / max(hist.sum(), 1.0)
    level = lambda p: float(np.searchsorted(cdf, p))  # noqa: E731 - tiny local helper
    return {"p2_5": level(0.025), "q1": level(0.25), "median": level(0.5), "q3": level(0.75), "p97_5": level(0.975)}


# --------------------------------------------------------------------------------------------------
# fast, bit-exact replacements of the library calls on HL's hot path (docs/roi.md "Timing")


def _gaussian_kernel_fixed(sigma: float) -> NDArray[np.float32]:
    """1-D Gaussian kernel of ``cv2.GaussianBlur`` on uint8 images, as integers summing to 256.

    The size is OpenCV's for 8-bit images (``round(6 sigma + 1) | 1``); the normalised Gaussian is
    rounded to 1/256 from the outside in, carrying each rounding error to the next tap, and the centre
    tap takes what is left so that the taps sum to exactly 256 (the 8-bit fixed-point kernel of
    OpenCV's bit-exact smoothing). Returned as float32 for :func:`cv2.sepFilter2D`.
    """
    n = round(6.0 * sigma + 1.0) | 1
    x = np.arange(n, dtype=np.float64) - (n - 1) / 2.0
    g = np.exp(-0.5 * x * x / (sigma * sigma))
    g *= 256.0 / g.sum()
    taps = np.zeros(n, np.int64)
    err = 0.0
    for i in range(n // 2):
        v = float(g[i]) + err
        q = round(v)  # half to even, as np.rint
        err = v - q
        taps[i] = taps[n - 1 - i] = q
    taps[n // 2] = 256 - 2 * int(taps[: n // 2].sum())
    return taps.astype(np.float32)


def gaussian_blur_u8(image: NDArray[np.uint8], sigma_x: float, sigma_y: float) -> NDArray[np.uint8]:
    """``cv2.GaussianBlur(image, (0, 0), sigma_x, sigma_y)`` of a 2-D uint8 image, bit for bit, ~4x faster.

    OpenCV smooths 8-bit images in fixed point: integer taps summing to 256 per axis and one rounding
    of the 16-fractional-bit sum at the end. That sum is an integer below 2**24, so float32
    :func:`cv2.sepFilter2D` with the integer taps computes it exactly (same reflect-101 border); the
    result is rounded half up. ``tests/vision/test_horizon.py`` checks the equality.
    """
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"gaussian_blur_u8: expected a (H, W) uint8 image, got {image.dtype} {image.shape}")
    if not (sigma_x > 0 and sigma_y > 0):
        raise ValueError(f"gaussian_blur_u8: sigmas must be > 0, got {sigma_x}, {sigma_y}")
    kx, ky = _gaussian_kernel_fixed(float(sigma_x)), _gaussian_kernel_fixed(float(sigma_y))
    acc = cv2.sepFilter2D(image.astype(np.float32), cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT_101)
    acc *= np.float32(1.0 / 65536.0)
    acc += np.float32(0.5)
    return np.floor(acc, out=acc).astype(np.uint8)


@numba.njit(cache=True)
def _area_taps(n_in: int, n_out: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32], int]:
    """Tap tables of an area (box) downscale of one axis from ``n_in`` to ``n_out`` pixels.

    The axis is cut into ``g = gcd(n_in, n_out)`` blocks of ``p = n_in / g`` input and ``q = n_out / g``
    output pixels; within a block, output ``o`` overlaps input ``i`` by an integer number of units
    (an input pixel is ``q`` units, an output pixel ``p``). Returns per output pixel its first input
    pixel, its tap count and its integer tap weights (padded with zeros; each row sums to ``p``), and
    ``p``. (numba: the NumPy version cost ~25 us a call, more than a tenth of the resize.)
    """
    a, b = n_in, n_out
    while b:
        a, b = b, a % b
    g = a
    p, q = n_in // g, n_out // g
    first_blk = np.zeros(q, np.int64)
    count_blk = np.zeros(q, np.int64)
    for o in range(q):
        found = False
        for i in range(p):
            ov = min((i + 1) * q, (o + 1) * p) - max(i * q, o * p)
            if ov > 0:
                if not found:
                    first_blk[o] = i
                    found = True
                count_blk[o] += 1
    k = 1
    for o in range(q):
        k = max(k, count_blk[o])
    first = np.empty(g * q, np.int64)
    count = np.empty(g * q, np.int64)
    taps = np.zeros((g * q, k), np.float32)
    for o in range(q):
        for c in range(count_blk[o]):
            i = first_blk[o] + c
            ov = min((i + 1) * q, (o + 1) * p) - max(i * q, o * p)
            for blk in range(g):
                taps[blk * q + o, c] = ov
        for blk in range(g):
            first[blk * q + o] = blk * p + first_blk[o]
            count[blk * q + o] = count_blk[o]
    return first, count, taps, p


@numba.njit(cache=True)
def _area_kernel(image: NDArray[np.uint8], fy: NDArray[np.int64], cy: NDArray[np.int64], ty: NDArray[np.float32],
                 fx: NDArray[np.int64], cx: NDArray[np.int64], tx: NDArray[np.float32], inv: float
                 ) -> NDArray[np.uint8]:
    """Separable weighted sums of :func:`_area_taps` (rows first), scaled by ``inv``, rounded half to even."""
    w0 = image.shape[1]
    h, w = fy.shape[0], fx.shape[0]
    out = np.empty((h, w), np.uint8)
    acc = np.empty(w0, np.float32)
    scale = np.float32(inv)
    for oy in range(h):
        acc[:] = 0.0
        for k in range(cy[oy]):
            wk = ty[oy, k]
            row = image[fy[oy] + k]
            for x in range(w0):
                acc[x] += wk * np.float32(row[x])
        for ox in range(w):
            x0 = fx[ox]
            v = np.float32(0.0)
            for k in range(cx[ox]):
                v += tx[ox, k] * acc[x0 + k]
            out[oy, ox] = np.uint8(np.rint(v * scale))
    return out


def resize_area_u8(image: NDArray[np.uint8], width_px: int, height_px: int) -> NDArray[np.uint8]:
    """``cv2.resize(image, (width_px, height_px), interpolation=cv2.INTER_AREA)`` of a 2-D uint8 image.

    Downscaling by a non-integer rational factor ``p / q`` per axis gives each output pixel integer
    overlap weights summing to ``p`` (:func:`_area_taps`); the output is ``sum(w_x w_y I) / (p_x p_y)``
    rounded half to even. When both ``p`` are powers of two (640 -> 240 and 480 -> 180: ``p = 8``)
    OpenCV's float weights are exact dyadic fractions and all sums are exact in float32, so this
    numba kernel (single-threaded, ~2x faster) returns OpenCV's result bit for bit (checked in the
    tests). Other sizes, integer factors (OpenCV's fast path rounds half up) and upscaling go to
    ``cv2.resize``.
    """
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"resize_area_u8: expected a (H, W) uint8 image, got {image.dtype} {image.shape}")
    h0, w0 = image.shape
    w, h = int(width_px), int(height_px)
    if w < 1 or h < 1:
        raise ValueError(f"resize_area_u8: target size must be positive, got {w} x {h}")
    px, qx = w0 // int(np.gcd(w0, w)), w // int(np.gcd(w0, w))
    py, qy = h0 // int(np.gcd(h0, h)), h // int(np.gcd(h0, h))

    def dyadic(n: int) -> bool:  # a power of two, and small enough that all sums are exact in float32
        return 2 <= n <= 256 and n & (n - 1) == 0

    if not (w < w0 and h < h0 and dyadic(px) and dyadic(py) and qx > 1 and qy > 1):
        return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    fy, cy, ty, _ = _area_taps(h0, h)
    fx, cx, tx, _ = _area_taps(w0, w)
    return _area_kernel(np.ascontiguousarray(image), fy, cy, ty, fx, cx, tx, 1.0 / (px * py))


def percentile_int(values: NDArray[np.integer], q: float | list[float]) -> float | list[float]:
    """``np.percentile(values, q)`` (linear method) of non-negative integers, via a histogram.

    Same order statistics and the same interpolation formula as NumPy, so the result is equal to the
    last bit (checked in the tests), without sorting or partitioning: O(N + max value).
    """
    v = np.asarray(values).ravel()
    if v.size == 0:
        raise ValueError("percentile_int: empty input")
    counts = np.bincount(v)
    cum = np.cumsum(counts)
    n = v.size
    qs = [q] if np.isscalar(q) else list(q)
    idx = [float(p) / 100.0 * (n - 1) for p in qs]
    lows = [int(np.floor(i)) for i in idx]
    ranks = lows + [min(lo + 1, n - 1) for lo in lows]
    levels = np.searchsorted(cum, ranks, side="right").astype(np.float64).tolist()  # value at each rank
    out = []
    for i, lo, a, b in zip(idx, lows, levels[: len(qs)], levels[len(qs):]):
        t = i - lo
        d = b - a
        out.append(b - d * (1.0 - t) if t >= 0.5 else a + d * t)
    return out[0] if np.isscalar(q) else out


def percentile_float(values: NDArray[np.floating], q: float) -> np.floating:
    """``np.percentile(values, q)`` (linear method, scalar ``q``) of a NaN-free float array, via one
    :func:`np.partition` without NumPy's general-purpose wrapper; equal to the last bit, same dtype
    (NumPy interpolates in the array's precision with a Python-float weight; checked in the tests).
    """
    v = np.asarray(values).ravel()
    if v.size == 0:
        raise ValueError("percentile_float: empty input")
    idx = (q / 100) * (v.size - 1)
    lo = int(np.floor(idx))
    hi = min(lo + 1, v.size - 1)
    part = np.partition(v, [lo, hi] if hi != lo else lo)
    a, b = part[lo], part[hi]
    t = float(idx - lo)
    d = b - a
    f = v.dtype.type
    return b - d * f(1.0 - t) if t >= 0.5 else a + d * f(t)


# --------------------------------------------------------------------------------------------------
# candidates and weights


def _candidate_segments(gray: NDArray[np.uint8], *, min_length_px: float, rdp_epsilon_px: float,
                        max_slope: float, canny_percentile: float, blur_sigma_px: tuple[float, float],
                        gradients_out: list | None = None) -> NDArray[np.float64]:
    """Canny edges -> RDP piecewise-linear pieces -> (S, 4) segments ``x1 <= x2`` of a minimum length.

    The smoothing before the gradient is anisotropic (``blur_sigma_px = (sigma_x, sigma_y)``): wider
    along rows, so that snow grain (short, random orientation) loses more contrast than a horizon
    (long, near horizontal). Canny's high threshold is a percentile of the gradient magnitude, so the
    detector adapts to the frame's contrast (white-out included). With ``gradients_out`` (a list) the
    Sobel derivatives and the subsampled magnitude are appended to it as ``(dx, dy, mag)`` for
    :func:`_long_faint_segments`.
    """
    blurred = gaussian_blur_u8(gray, blur_sigma_px[0], blur_sigma_px[1])
    dx = cv2.Sobel(blurred, cv2.CV_16S, 1, 0, ksize=3)
    dy = cv2.Sobel(blurred, cv2.CV_16S, 0, 1, ksize=3)
    mag = np.abs(dx[::3, ::3]).astype(np.int32) + np.abs(dy[::3, ::3])
    if gradients_out is not None:
        gradients_out.append((dx, dy, mag))
    high = max(percentile_int(mag.ravel(), canny_percentile), 8.0)
    edges = cv2.Canny(dx, dy, 0.4 * high, high, L2gradient=False)
    return _segments_from_edges(edges, min_length_px=min_length_px, rdp_epsilon_px=rdp_epsilon_px,
                                max_slope=max_slope, size=int(max(gray.shape)))


def _segments_from_edges(edges: NDArray[np.uint8], *, min_length_px: float, rdp_epsilon_px: float,
                         max_slope: float, size: int, row_offset: int = 0) -> NDArray[np.float64]:
    """Edge map -> contours -> RDP pieces -> (S, 4) segments ``x1 <= x2`` at least ``min_length_px``
    long and at most ``max_slope`` steep, without duplicates; rows shifted by ``row_offset``."""
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    min_points = 2 * min_length_px
    polys = [cv2.approxPolyDP(c, rdp_epsilon_px, False) for c in contours if len(c) >= min_points]
    polys = [p for p in polys if len(p) >= 2]  # (n, 1, 2) int32 each
    if not polys:
        return np.zeros((0, 4))
    lengths = np.fromiter(map(len, polys), np.int64, len(polys))
    points = np.concatenate(polys).reshape(-1, 2)
    return _pieces_to_segments(points, lengths, float(min_length_px), float(max_slope), int(size),
                               int(row_offset))


@numba.njit(cache=True)
def _pieces_to_segments(points: NDArray[np.int32], lengths: NDArray[np.int64], min_length_px: float,
                        max_slope: float, size: int, row_offset: int) -> NDArray[np.float64]:
    """Consecutive points of each RDP piece -> (S, 4) segments ``x1 <= x2`` at least ``min_length_px``
    long and at most ``max_slope`` steep, in piece order, each distinct segment once (its first
    occurrence: findContours walks each thin edge out and back). Rows are shifted by ``row_offset``."""
    n = points.shape[0] - lengths.shape[0]
    seg = np.empty((max(n, 0), 4))
    key = np.empty(max(n, 0), np.int64)
    base = size + 1
    m = 0
    start = 0
    for piece in range(lengths.shape[0]):
        for i in range(start, start + lengths[piece] - 1):
            xa, ya = float(points[i, 0]), float(points[i, 1] + row_offset)
            xb, yb = float(points[i + 1, 0]), float(points[i + 1, 1] + row_offset)
            if xa > xb:
                xa, ya, xb, yb = xb, yb, xa, ya
            ddx, ddy = xb - xa, yb - ya
            if math.hypot(ddx, ddy) >= min_length_px and ddx >= 1.0 and abs(ddy) <= max_slope * ddx:
                seg[m, 0], seg[m, 1], seg[m, 2], seg[m, 3] = xa, ya, xb, yb
                key[m] = ((int(xa) * base + int(ya)) * base + int(xb)) * base + int(yb)
                m += 1
        start += lengths[piece]
    order = np.argsort(key[:m], kind="mergesort")  # stable: the first of equal keys comes first
    first = np.zeros(m, np.bool_)
    for j in range(m):
        if j == 0 or key[order[j]] != key[order[j - 1]]:
            first[order[j]] = True
    return seg[:m][first]


def _long_faint_segments(gradients: tuple[NDArray[np.int16], NDArray[np.int16], NDArray[np.int32]],
                         predicted_rows: NDArray[np.float64], *, band_px: float, percentile: float,
                         min_length_px: float, rdp_epsilon_px: float, max_slope: float
                         ) -> NDArray[np.float64]:
    """Long, faint edges near the predicted horizon: the second edge pass of HL (docs/roi.md, 2b).

    Canny on the first pass's Sobel derivatives, with the high threshold at ``percentile`` of the
    gradient magnitude (never below the first pass's floor of 8, about a 2-grey-level step), only in
    the rows within ``band_px`` of the predicted horizon, and only pieces at least ``min_length_px``
    long. In a frame with high-contrast rock, the first pass's adaptive threshold drops the faint
    but long boundary where flat snow ends against distant snow or fog; this pass gives it back as a
    candidate, and eqs 11-16 weigh it like any other.
    """
    dx, dy, mag = gradients
    h = dx.shape[0]
    r0 = max(0, int(np.floor(float(predicted_rows.min()) - band_px)))
    r1 = min(h, int(np.ceil(float(predicted_rows.max()) + band_px)) + 1)
    if r1 - r0 < 3:
        return np.zeros((0, 4))
    high = max(percentile_int(mag.ravel(), percentile), 8.0)
    edges = cv2.Canny(dx[r0:r1], dy[r0:r1], 0.4 * high, high, L2gradient=False)
    return _segments_from_edges(edges, min_length_px=min_length_px, rdp_epsilon_px=rdp_epsilon_px,
                                max_slope=max_slope, size=int(max(dx.shape)), row_offset=r0)


@numba.njit(cache=True)
def _band_quartiles(gray: NDArray[np.uint8], xi: NDArray[np.int64], ys: NDArray[np.float64],
                    offsets: NDArray[np.float64], sign: float, ranks: NDArray[np.int64]) -> NDArray[np.int64]:
    """Order statistics ``ranks`` of each segment's band of pixels (eqs 12-13), one segment at a time.

    Segment ``i``'s band holds ``gray[clip(rint(ys[i, j] + sign * offsets[k])), xi[i, j]]`` for all
    samples ``j`` and offsets ``k`` (rows rounded half to even and clipped like NumPy's
    ``clip(round(.))``); returns (S, len(ranks)) of the sorted band at ``ranks`` (ascending, nearest
    rank).
    """
    h = gray.shape[0]
    s, n = xi.shape
    m = offsets.shape[0]
    out = np.empty((s, ranks.shape[0]), np.int64)
    counts = np.zeros(256, np.int64)  # a histogram per band: uint8 order statistics without sorting
    for i in range(s):
        lo, hi = 255, 0  # the band's range: the walk starts at its minimum, the reset clears only it
        for j in range(n):
            for k in range(m):
                y = min(max(np.rint(ys[i, j] + sign * offsets[k]), 0.0), h - 1.0)
                v = gray[int(y), xi[i, j]]
                counts[v] += 1
                lo = min(lo, v)
                hi = max(hi, v)
        level, below = lo, counts[lo]  # below = number of band pixels <= level
        for r in range(ranks.shape[0]):  # ranks ascending
            while below <= ranks[r]:
                level += 1
                below += counts[level]
            out[i, r] = level
        counts[lo:hi + 1] = 0
    return out


@numba.njit(cache=True)
def _column_share(gray: NDArray[np.uint8], q1: float, q3: float, xi: NDArray[np.int64], yi: NDArray[np.int64]
                  ) -> NDArray[np.float64]:
    """Eqs 14-15 per segment: the share of pixels ``A = Q1 < I < Q3`` among all pixels from each sample
    ``(yi[i, j], xi[i, j])`` down to the bottom row, over the segment's samples (integer counts, so the
    same to the last bit as the NumPy column-cumsum form it replaces)."""
    h, w = gray.shape
    below = np.zeros((h + 1, w), np.int32)  # below[y, x] = number of A pixels in rows >= y of column x
    for y in range(h - 1, -1, -1):
        for x in range(w):
            v = gray[y, x]
            below[y, x] = below[y + 1, x] + (1 if (v > q1 and v < q3) else 0)
    s, n = xi.shape
    out = np.empty(s, np.float64)
    for i in range(s):
        count = 0
        total = 0
        for j in range(n):
            count += below[yi[i, j], xi[i, j]]
            total += h - yi[i, j]
        out[i] = count / max(total, 1)
    return out


def candidate_weights(
    gray: NDArray[np.uint8],
    segments: NDArray[np.float64],
    *,
    seed_stats: dict[str, float],
    predicted_rows: NDArray[np.float64],
    sigma_dist_px: float,
    band_px: int,
    alpha: float,
    dist_tail: float = 0.0,
    sigma_tail_px: float | None = None,
) -> dict[str, NDArray[np.float64]]:
    """The five HL weights of each candidate segment (thesis eqs 11-16) and their product.

    Parameters
    ----------
    gray : (H, W) uint8 intensity ``I``.
    segments : (S, 4) ``x1, y1, x2, y2`` with ``x1 <= x2`` (pixel centres, row = y).
    seed_stats : :func:`seed_statistics` of the seed region (``Q_S = (q1, median, q3)``).
    predicted_rows : (W,) ``y_est`` of eq 16 (first row below the predicted horizon).
    sigma_dist_px : sigma of the Gaussian kernel ``G_sigma`` of eq 16 [px].
    band_px : height of the areas ``B`` (below) and ``U`` (above) of eqs 12-13 [px].
    alpha : normalisation constant of eqs 12-13 [1 / intensity level].

    Returns
    -------
    dict of (S,) float64: ``len`` (eq 11), ``below`` (eq 12), ``above`` (eq 13), ``column`` (eq 15,
    with ``A`` of eq 14), ``dist`` (eq 16), ``total`` (their product). ``below`` and ``above`` are
    clipped to [0, 1].
    """
    h, w = gray.shape
    s = len(segments)
    if s == 0:
        empty = np.zeros(0)
        return {k: empty for k in ("len", "below", "above", "column", "dist", "total")}
    x1, y1, x2, y2 = segments.T
    t = np.linspace(0.0, 1.0, _SAMPLES_PER_SEGMENT)
    xs = x1[:, None] + (x2 - x1)[:, None] * t  # (S, n)
    ys = y1[:, None] + (y2 - y1)[:, None] * t
    xi = _clip(np.round(xs).astype(np.int64), 0, w - 1)
    q_s = np.array([seed_stats["q1"], seed_stats["median"], seed_stats["q3"]])

    # eq 11: length relative to the image width.
    w_len = np.hypot(x2 - x1, y2 - y1) / w

    # eqs 12-13: quartiles of small areas B below and U above the segment against Q_S.
    offsets = np.arange(2, 2 + band_px, dtype=np.float64)
    n_band = xi.shape[1] * band_px
    ranks = _clip(np.round(np.array([0.25, 0.5, 0.75]) * (n_band - 1)).astype(np.int64), 0, n_band - 1)
    gray_c = np.ascontiguousarray(gray)
    q_b = _band_quartiles(gray_c, xi, ys, offsets, 1.0, ranks).astype(np.float64)
    q_u = _band_quartiles(gray_c, xi, ys, offsets, -1.0, ranks).astype(np.float64)
    w_below = _clip(1.0 - alpha * np.linalg.norm(q_b - q_s, axis=1), 0.0, 1.0)
    w_above = _clip(alpha * np.linalg.norm(q_u - q_s, axis=1), 0.0, 1.0)

    # eqs 14-15: share of seed-coloured pixels between the segment and the bottom of the image.
    yi = _clip(np.ceil(ys).astype(np.int64), 0, h - 1)
    w_column = _column_share(gray_c, float(seed_stats["q1"]), float(seed_stats["q3"]), xi, yi)

    # eq 16: Gaussian kernel on the distance to the predicted horizon (first ground row - 0.5 = line).
    y_est = predicted_rows[xi] - 0.5
    w_dist = np.exp(-0.5 * ((y_est - ys) / sigma_dist_px) ** 2).mean(axis=1)
    if dist_tail > 0.0 and sigma_tail_px:
        tail = np.exp(-0.5 * ((y_est - ys) / sigma_tail_px) ** 2).mean(axis=1)
        w_dist = np.maximum(w_dist, dist_tail * tail)

    product = w_len * w_below * w_above * w_column * w_dist
    return {"len": w_len, "below": w_below, "above": w_above, "column": w_column, "dist": w_dist,
            "total": product}


@numba.njit(cache=True)
def _sky_column_shares(gray: NDArray[np.uint8], chroma: NDArray[np.uint8], g_lo: float, g_hi_ground: float,
                       c_lo: float, c_blue: float, xi: NDArray[np.int64], yi: NDArray[np.int64]
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Sky mode's eqs 14-15 on the flipped work image (sky at the bottom), per segment over its samples:

    * ``sky``: the share of sky-like pixels (``I > g_lo`` and ``C > c_lo``) from each sample down to
      the bottom row (the sky side, towards the seed);
    * ``ground``: the share of pixels that are sky-like and also sky-coloured (``I < g_hi_ground`` or
      ``C > c_blue``) from the top row down to the row above the sample (the ground side).

    Integer counts per column (cumulative from the bottom), as :func:`_column_share`.
    """
    h, w = gray.shape
    sky_below = np.zeros((h + 1, w), np.int32)  # sky_below[y, x]: sky-like pixels in rows >= y
    gnd_below = np.zeros((h + 1, w), np.int32)  # the same for the ground-side test
    for y in range(h - 1, -1, -1):
        for x in range(w):
            v = gray[y, x]
            c = chroma[y, x]
            like = v > g_lo and c > c_lo
            sky_below[y, x] = sky_below[y + 1, x] + (1 if like else 0)
            gnd_below[y, x] = gnd_below[y + 1, x] + (1 if (like and (v < g_hi_ground or c > c_blue)) else 0)
    s, n = xi.shape
    sky = np.empty(s, np.float64)
    ground = np.empty(s, np.float64)
    for i in range(s):
        n_sky, t_sky, n_gnd, t_gnd = 0, 0, 0, 0
        for j in range(n):
            y, x = yi[i, j], xi[i, j]
            n_sky += sky_below[y, x]
            t_sky += h - y
            n_gnd += gnd_below[0, x] - gnd_below[y, x]
            t_gnd += y
        sky[i] = n_sky / max(t_sky, 1)
        ground[i] = n_gnd / max(t_gnd, 1)
    return sky, ground


def chroma_image(image: NDArray[np.uint8]) -> NDArray[np.uint8] | None:
    """Blue-red opponent colour ``C = 128 + (B - R) / 2`` (rounded, saturated) of an RGB image; None
    for a grey one.

    Clear sky is blue (Rayleigh scattering) and rock, soil and vegetation are redder than it, while
    overcast sky, cloud and snow are all neutral (``C`` near 128): the cue separates sky from terrain
    where colour carries that information and fades out where it does not.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        return None
    m = np.array([[-0.5, 0.0, 0.5, 128.0]])  # one pass over the pixels: -R/2 + B/2 + 128, saturated
    return cv2.transform(np.ascontiguousarray(image), m)


def _sky_weights(gray: NDArray[np.uint8], chroma: NDArray[np.uint8] | None, segments: NDArray[np.float64],
                 weights: dict[str, NDArray[np.float64]], *, seed_stats: dict[str, float], band_px: int,
                 alpha: float, chroma_gain: float, margins: tuple[float, float], lowest: float,
                 above: float, ground_upper: float | None, blue: float | None
                 ) -> dict[str, NDArray[np.float64]]:
    """Sky-mode versions of eqs 12-15 on the flipped work image, seed in the sky (docs/roi.md,
    "Web skyline").

    * Colour (with ``chroma``, :func:`chroma_image`): the quartile distances of eqs 12-13 are taken
      over intensity and ``chroma_gain`` x chroma, ``sqrt(|dQ_I|^2 + gain^2 |dQ_C|^2)``.
    * Sky-like pixels (eq 14's ``A``): instead of ``Q1 < I < Q3`` of the seed, one-sided tests,
      ``I > Q1_I - margins[0]`` and ``C > min(Q1_C, 128) - margins[1]``: the sky brightens towards
      the horizon (air light) and clouds are brighter than the sky around them, but neither is
      darker or redder than the seed by more than noise; terrain usually is. (A clipped, saturated
      seed with ``Q1 = Q3 = 255`` left eq 14's ``A`` empty and every ``W_column`` zero.)
    * The region above the skyline is sky: the share of sky-like pixels on the sky side enters as
      ``share ** above`` (``above > 1`` makes a line with terrain above it lose more).
    * The skyline is the *lowest* boundary of the sky: ``W_column`` is also multiplied by
      ``(1 - share of sky-coloured pixels on the ground side) ** lowest``; a cloud edge has the rest
      of the sky below it. On the ground side a sky-like pixel counts only if it is no brighter than
      the seed's 97.5th percentile plus ``ground_upper`` levels or bluer than neutral by more than
      ``blue`` chroma levels (None: no bound / no blue test): snow below a skyline is often brighter
      than the sky and neutral, and is no evidence of sky; the pale sky under a cumulus is blue.

    Returns a new weights dict (``below``, ``above``, ``column``, ``total`` replaced; ``sky_share`` and
    ``ground_share`` added).
    """
    if len(segments) == 0:
        return weights
    h, w = gray.shape
    x1, y1, x2, y2 = segments.T
    t = np.linspace(0.0, 1.0, _SAMPLES_PER_SEGMENT)
    xs = x1[:, None] + (x2 - x1)[:, None] * t
    ys = y1[:, None] + (y2 - y1)[:, None] * t
    xi = _clip(np.round(xs).astype(np.int64), 0, w - 1)
    yi = _clip(np.ceil(ys).astype(np.int64), 0, h - 1)
    gray = np.ascontiguousarray(gray)
    out = dict(weights)
    g_lo = seed_stats["q1"] - margins[0]
    g_hi = 256.0 if ground_upper is None else seed_stats["p97_5"] + ground_upper
    has_colour = chroma is not None
    if chroma is None:
        chroma, c_lo = gray, -1.0  # no colour test: every pixel passes C > -1
    else:
        chroma = np.ascontiguousarray(chroma)
        c_stats = _seed_statistics_default(chroma)
        c_lo = min(c_stats["q1"], 128.0) - margins[1]
        if chroma_gain > 0.0:
            offsets = np.arange(2, 2 + band_px, dtype=np.float64)
            n_band = xi.shape[1] * band_px
            ranks = np.round(np.array([0.25, 0.5, 0.75]) * (n_band - 1)).astype(np.int64)
            ranks = _clip(ranks, 0, n_band - 1)
            q_s = np.array([seed_stats["q1"], seed_stats["median"], seed_stats["q3"]])
            c_s = np.array([c_stats["q1"], c_stats["median"], c_stats["q3"]])
            for name, sign in (("below", 1.0), ("above", -1.0)):
                dg = _band_quartiles(gray, xi, ys, offsets, sign, ranks).astype(np.float64) - q_s
                dc = _band_quartiles(chroma, xi, ys, offsets, sign, ranks).astype(np.float64) - c_s
                dist = alpha * np.sqrt((dg * dg).sum(axis=1) + chroma_gain ** 2 * (dc * dc).sum(axis=1))
                out[name] = _clip(1.0 - dist, 0.0, 1.0) if sign > 0 else _clip(dist, 0.0, 1.0)
    c_blue = 128.0 + blue if (blue is not None and has_colour) else 256.0  # 256: no pixel is that blue
    sky, ground = _sky_column_shares(gray, chroma, float(g_lo), float(g_hi), float(c_lo), float(c_blue),
                                     xi, yi)
    out["column"] = sky ** above * (1.0 - ground) ** lowest
    out["sky_share"], out["ground_share"] = sky, ground
    out["total"] = out["len"] * out["below"] * out["above"] * out["column"] * out["dist"]
    return out


# --------------------------------------------------------------------------------------------------
# greedy join (thesis 3.1.4, last paragraph)


def _grow(segments: NDArray[np.float64], weights_rel: NDArray[np.float64], start: tuple[float, float],
          slope: float, width: int, *, deviation_cost: float, window_px: float, max_slope: float
          ) -> list[tuple[float, float, float, float, bool]]:
    """Grow the horizon rightwards from ``start`` to column ``width - 1``.

    At each step every candidate ``c`` ahead is costed two ways, in units of the image width:
    joining, ``(|connection| + deviation_cost * |deviation from the trajectory|) / W - w_rel(c)``, and
    extending the current line straight to the candidate's far end, ``(x2(c) - x) / W``. The candidate
    with the largest saving is joined when joining is cheaper; when no candidate is, the line is
    extended straight to the image edge. ``w_rel`` is the product weight relative to the seed's.

    Returns pieces ``(x1, y1, x2, y2, inferred)``.
    """
    x, y = start
    m = min(max(float(slope), -max_slope), max_slope)
    pieces: list[tuple[float, float, float, float, bool]] = []
    end = float(width - 1)
    x1, y1, x2, y2 = segments.T if len(segments) else (np.zeros(0),) * 4
    while x < end - 0.5:
        ahead = (x2 > x + 2.0) & (x1 < x + window_px)
        if ahead.any():
            idx = np.flatnonzero(ahead)
            sx1, sy1, sx2, sy2 = x1[idx], y1[idx], x2[idx], y2[idx]
            seg_m = (sy2 - sy1) / np.maximum(sx2 - sx1, 1e-9)
            ax = np.maximum(sx1, x)  # where the join lands on the candidate (clipped if it overlaps)
            ay = sy1 + seg_m * (ax - sx1)
            predicted = y + m * (ax - x)
            deviation = np.abs(ay - predicted)
            gap = np.hypot(ax - x, ay - y)
            join_cost = (gap + deviation_cost * deviation) / width - weights_rel[idx]
            extend_cost = (sx2 - x) / width  # unsupported straight line from x to the candidate's far end
            advantage = extend_cost - join_cost
            best = int(np.argmax(advantage))
            if advantage[best] > 0.0:
                if gap[best] > 0.5:
                    pieces.append((x, y, ax[best], ay[best], True))
                fx = min(sx2[best], end)
                fy = ay[best] + seg_m[best] * (fx - ax[best])
                pieces.append((ax[best], ay[best], fx, fy, False))
                x, y = fx, fy
                m = min(max(float(seg_m[best]), -max_slope), max_slope)
                continue
        pieces.append((x, y, end, y + m * (end - x), True))
        break
    return pieces


def _trace(segments: NDArray[np.float64], weights: NDArray[np.float64], seed: int, width: int, **kw
           ) -> list[tuple[float, float, float, float, bool]]:
    """Seed segment plus greedy growth to both image edges; pieces in left-to-right order."""
    sx1, sy1, sx2, sy2 = segments[seed]
    rel = weights / max(weights[seed], 1e-12)
    others = np.ones(len(segments), dtype=bool)
    others[seed] = False
    m = (sy2 - sy1) / max(sx2 - sx1, 1e-9)
    right = _grow(segments[others], rel[others], (sx2, sy2), m, width, **kw)
    mirrored = segments[others][:, [2, 3, 0, 1]].copy()
    mirrored[:, [0, 2]] = (width - 1) - mirrored[:, [0, 2]]
    left = _grow(mirrored, rel[others], ((width - 1) - sx1, sy1), -m, width, **kw)
    left_pieces = [((width - 1) - bx, by, (width - 1) - ax, ay, inf) for ax, ay, bx, by, inf in reversed(left)]
    return left_pieces + [(sx1, sy1, sx2, sy2, False)] + right


def _rows_from_pieces(pieces: list[tuple[float, float, float, float, bool]], width: int) -> NDArray[np.float64]:
    xs = np.concatenate([[p[0], p[2]] for p in pieces])
    ys = np.concatenate([[p[1], p[3]] for p in pieces])
    order = np.argsort(xs, kind="stable")
    return np.interp(np.arange(width, dtype=np.float64), xs[order], ys[order])



# --------------------------------------------------------------------------------------------------
# full-resolution refinement


@numba.njit(cache=True)
def _dp_path(score: NDArray[np.float32], max_step: int, step_cost: float) -> NDArray[np.int64]:
    """Best path through (B, W) ``score`` (one band offset per column, higher is better) whose offset
    changes by at most ``max_step`` between neighbouring columns, paying ``step_cost`` per unit of change
    (Viterbi / dynamic programming, O(B W max_step))."""
    nb, nw = score.shape
    acc = np.empty((nw, nb), np.float32)  # column-major in the band: the inner loops read contiguously
    back = np.zeros((nw, nb), np.int32)
    for b in range(nb):
        acc[0, b] = score[b, 0]
    for x in range(1, nw):
        for b in range(nb):
            best = -1e30
            arg = b
            for k in range(max(0, b - max_step), min(nb, b + max_step + 1)):  # ascending, as d = k - b
                v = acc[x - 1, k] - step_cost * abs(k - b)
                if v > best:
                    best = v
                    arg = k
            acc[x, b] = best + score[b, x]
            back[x, b] = arg
    path = np.empty(nw, np.int64)
    best = -1e30
    for b in range(nb):
        if acc[nw - 1, b] > best:
            best = acc[nw - 1, b]
            path[nw - 1] = b
    for x in range(nw - 1, 0, -1):
        path[x - 1] = back[x, path[x]]
    return path


def refine_rows(gray: NDArray[np.uint8], rows: NDArray[np.float64], *, radius_px: int, max_step: int = 2,
                step_cost: float = 0.15, offset_cost: float = 0.3, smooth_px: float = 2.0,
                line_px: int = 0, line_tol: float = 2.0, line_polarity: int = -1, snap_px: int = 0,
                snap_margin: float = 3.0) -> NDArray[np.float64]:
    """Snap a coarse horizon to the strongest vertical step edge in a band around it, at full resolution.

    Per column ``x`` and offset ``o`` in ``[-radius_px, radius_px]`` the step response at the boundary
    above row ``y = round(rows[x]) + o`` is ``d = mean(I[y], I[y+1]) - mean(I[y-2], I[y-1])`` (after
    smoothing the band along the line with a Gaussian of ``smooth_px``). Its polarity is taken locally
    (the sign of the band's summed response over a window of about 1/16 of the width), so sky-over-ground
    and ground-over-sky both work and the polarity may flip along the horizon. The score is the response
    of that polarity, normalised by its 95th percentile and clipped to [0, 1], minus ``offset_cost`` x
    ``|o| / radius_px`` (a weak pull to the coarse line where there is no edge, as in white-out); a
    dynamic programme then finds the best path whose offset changes by at most ``max_step`` px per column
    at ``step_cost`` per px. With ``line_px > 0`` the boundary then moves down over up to ``line_px``
    rows of a thin extremal line (:func:`_line_skip`, tolerance ``line_tol``, ``line_polarity``) where
    the ramp walk did not move it. With ``snap_px > 0`` each column's boundary is first moved, within
    ``snap_px`` rows, to the largest one-row step of the unsmoothed band (of the local polarity) where
    that step exceeds the one at the path by more than ``snap_margin`` levels (:func:`_snap_kernel`):
    the smoothing along the line blurs the one-row staircase of a slanted edge, and the path can sit
    one row off on it.
    Returns refined rows (first row below the boundary), integer-valued floats.
    """
    if line_polarity not in (-1, 0, 1):
        raise ValueError(f"refine_rows: line_polarity must be -1, 0 or 1, got {line_polarity!r}")
    h, w = gray.shape
    if h < 8 or w < 2 or radius_px < 1:
        return rows
    base = np.round(rows).astype(np.int64)
    pad = _REFINE_PAD
    cols = np.arange(w)
    # rows base - R - pad .. base + R + 3 per column, clipped: d at offsets -R..R needs y-2..y+1; pad for the walk
    raw = _gather_band(np.ascontiguousarray(gray), base, -radius_px - pad, radius_px + 4)  # (2R+pad+4, W)
    band = raw
    if smooth_px > 0:
        band = cv2.GaussianBlur(band, (0, 0), sigmaX=smooth_px, sigmaY=1e-3,
                                borderType=cv2.BORDER_REPLICATE)
    n = 2 * radius_px + 1
    d = (band[pad:pad + n] + band[pad + 1:pad + 1 + n]) - (band[pad - 2:pad - 2 + n] + band[pad - 1:pad - 1 + n])
    polarity = cv2.blur(d.sum(axis=0, keepdims=True), (max(3, w // 16) | 1, 1),
                        borderType=cv2.BORDER_REPLICATE)[0]
    resp = np.maximum(d * np.sign(polarity)[None, :], 0.0)
    scale = float(percentile_float(resp, 95)) if resp.size else 0.0
    if scale <= 1e-6:
        return rows
    score = np.minimum(resp / scale, 1.0)
    score -= offset_cost * (np.abs(np.arange(-radius_px, radius_px + 1, dtype=np.float32)) / radius_px)[:, None]
    path = _dp_path(np.ascontiguousarray(score, dtype=np.float32), int(max_step), float(step_cost))
    k = path + pad  # band index of the first row below the steepest step
    if snap_px > 0:
        k = _snap_kernel(np.ascontiguousarray(raw), k, np.sign(polarity).astype(np.float32), int(snap_px),
                         float(snap_margin), pad, n)
        path = k - pad
    shift = _ramp_shift(raw, k, cols, walk_px=pad - 4)
    if line_px > 0:
        shift = shift + _line_skip(raw, k, cols, max_px=line_px, tol=line_tol,
                                       polarity=line_polarity) * (shift == 0)
    return _clip(base + path - radius_px + shift, 0, h - 1).astype(np.float64)


@numba.njit(cache=True)
def _gather_band(gray: NDArray[np.uint8], base: NDArray[np.int64], lo: int, hi: int) -> NDArray[np.float32]:
    """(hi - lo, W) float32: per column ``x``, the rows ``base[x] + lo .. base[x] + hi - 1`` of ``gray``,
    clipped to the image (:func:`refine_rows`)."""
    h, w = gray.shape
    out = np.empty((hi - lo, w), np.float32)
    for i in range(hi - lo):
        for x in range(w):
            out[i, x] = gray[min(max(base[x] + lo + i, 0), h - 1), x]
    return out


@numba.njit(cache=True)
def _snap_kernel(raw: NDArray[np.float32], k: NDArray[np.int64], sgn: NDArray[np.float32], radius: int,
                 margin: float, lo: int, n: int) -> NDArray[np.int64]:
    """Per column, move band row ``k[x]`` (first row below the boundary) by at most ``radius`` rows, within
    band rows ``[lo, lo + n)``, to the row ``j`` with the largest one-row step ``(raw[j] - raw[j - 1]) *
    sgn[x]``, when that step exceeds the one at ``k[x]`` by more than ``margin`` (:func:`refine_rows`)."""
    nrow, ncol = raw.shape
    out = k.copy()
    for x in range(ncol):
        kk = k[x]
        if kk < 1 or kk >= nrow:
            continue
        d0 = (raw[kk, x] - raw[kk - 1, x]) * sgn[x]
        best, arg = d0, kk
        for j in range(max(lo, kk - radius, 1), min(lo + n, kk + radius + 1, nrow)):
            d = (raw[j, x] - raw[j - 1, x]) * sgn[x]
            if d > best:
                best, arg = d, j
        if arg != kk and best > d0 + margin:
            out[x] = arg
    return out


def _line_skip(raw: NDArray[np.float32], k: NDArray[np.int64], cols: NDArray[np.int64], *, max_px: int,
               tol: float, departure: float = 0.25, polarity: int = -1) -> NDArray[np.int64]:
    """Rows to move each column's boundary down over a thin extremal line at the boundary.

    A far ground edge often shows as a thin line one or two rows high, darker (or brighter) than both
    the background above and the ground below (the shadowed foot of distant terrain, a seam of snow
    beyond the drivable surface). The strongest step is then the top of that line, but the line is
    not part of the homogeneous near region: the ground starts below it. Per column (band rows,
    ``k`` = first row below the boundary), with the background level ``a`` (mean of the three rows
    above the boundary) and the ground level ``g`` (mean of rows ``k + max_px .. k + max_px + 2``),
    row ``k + i`` (``i < max_px``, consecutively from ``i = 0``) is skipped when it lies outside
    ``[min(a, g) - t, max(a, g) + t]`` with ``t = tol + departure * |g - a|``, while the three ground
    rows stay within ``t`` of ``g`` (a uniform region, not texture). ``polarity`` picks the lines
    skipped: -1 (default) only lines darker than the interval, +1 only brighter ones, 0 both. A bright
    line is more often the lit crest of the drivable ground itself, the first rows of a ramp that
    darkens away from the edge: skipping both polarities cost the simulated cirque/overcast site 10 of
    its pixel-exact frames (docs/roi.md). Returns the shift in rows (>= 0).
    """
    return _line_skip_kernel(np.ascontiguousarray(raw, dtype=np.float32), np.asarray(k, np.int64),
                             np.asarray(cols, np.int64), int(max_px), float(tol), float(departure), int(polarity))


@numba.njit(cache=True)
def _line_skip_kernel(raw: NDArray[np.float32], k: NDArray[np.int64], cols: NDArray[np.int64], max_px: int,
                      tol: float, departure: float, polarity: int) -> NDArray[np.int64]:
    """Per-column loop of :func:`_line_skip` (rows clipped to the band)."""
    nrow = raw.shape[0]
    skip = np.zeros(cols.shape[0], np.int64)
    for c in range(cols.shape[0]):
        x = cols[c]
        px = np.empty(max_px + 6, np.float64)  # rows k-3 .. k+max_px+2 of this column
        for j in range(max_px + 6):
            px[j] = raw[min(max(k[c] - 3 + j, 0), nrow - 1), x]
        a = (px[2] + px[1] + px[0]) / 3.0  # rows k-1, k-2, k-3
        g0, g1, g2 = px[max_px + 3], px[max_px + 4], px[max_px + 5]
        g = (g0 + g1 + g2) / 3.0
        t = tol + departure * abs(g - a)
        if abs(g0 - g) > t or abs(g1 - g) > t or abs(g2 - g) > t:
            continue  # no uniform ground below: texture, not a line on a homogeneous region
        lo, hi = min(a, g) - t, max(a, g) + t
        for i in range(max_px):
            v = px[3 + i]
            if lo <= v <= hi or (polarity > 0 and v < lo) or (polarity < 0 and v > hi):
                break
            skip[c] += 1
    return skip


@numba.njit(cache=True)
def _foot_kernel(gray: NDArray[np.uint8], rows: NDArray[np.int64], depth: int, plateau: int, plateau_tol: float,
                 margin: float, min_step: float, ramp: float, dark: float, edgeless: float) -> NDArray[np.int64]:
    """Per column of :func:`foot_skip`: the lowest qualifying far-edge row within ``depth`` rows below
    ``rows[x]``, or -1."""
    h, w = gray.shape
    out = np.full(w, -1, np.int64)
    for x in range(w):
        r = rows[x]
        if r < 1 or r >= h - 2:
            continue
        y_end = min(r + depth + 1, h - plateau + 1)
        m = 0.0  # the brightest row any plateau can hold: p <= m (exact early exits below)
        for j in range(r + 2, y_end - 1 + plateau):
            m = max(m, float(gray[j, x]))
        if float(gray[r, x]) > m - margin:
            continue  # the strip starts with row r, which must be darker than p - margin
        a = 0.0  # level just above the line (mean of up to 3 rows)
        na = 0
        for j in range(max(r - 3, 0), r):
            a += gray[j, x]
            na += 1
        a /= max(na, 1)
        if a >= m - margin:
            continue
        b = (float(gray[r, x]) + float(gray[r + 1, x]) + float(gray[r + 2, x])) / 3.0
        unsupported = abs(b - a) <= edgeless  # no step at the line: it lies inside one smooth region
        smax, smin, ssum = float(gray[r, x]), float(gray[r, x]), float(gray[r, x])  # strip rows r..y-1
        for y in range(r + 1, y_end):
            if y >= r + 2 and float(gray[y, x]) - float(gray[y - 1, x]) >= min_step:
                p = 0.0
                for j in range(plateau):
                    p += gray[y + j, x]
                p /= plateau
                ok = smax <= p - margin
                if ok:
                    for j in range(plateau):
                        if abs(gray[y + j, x] - p) > plateau_tol:
                            ok = False
                            break
                if ok:
                    sm = ssum / (y - r)
                    if a < p - margin and (smax - smin >= ramp or p - sm >= dark or unsupported):
                        out[x] = y
            v = float(gray[y, x])
            smax, smin, ssum = max(smax, v), min(smin, v), ssum + v
            if smax > m - margin:
                break  # no plateau further down can be brighter than the strip by the margin
    return out


@numba.njit(cache=True)
def _fog_kernel(gray: NDArray[np.uint8], rows: NDArray[np.int64], depth: int, fog_tol: float, margin: float,
                ground_tol: float) -> NDArray[np.int64]:
    """Per column of :func:`fog_skip`: the first row below the nearest uniform fog above ``rows[x]``
    (within ``depth`` rows) when the strip between them is ground-like, or -1."""
    h, w = gray.shape
    out = np.full(w, -1, np.int64)
    for x in range(w):
        r = rows[x]
        if r < 4 or r > h - 5:
            continue
        g = 0.0  # ground level: the five rows from the line down
        for j in range(r, r + 5):
            g += gray[j, x]
        g /= 5.0
        y_stop = max(r - depth - 1, 2)
        m = 0.0  # the brightest row any fog level can reach: a <= m (exact early exits)
        for j in range(y_stop - 1, r):
            m = max(m, float(gray[j, x]))
        if g > m - margin:
            continue
        smax, smin, ssum = -1.0, 1e9, 0.0  # strip rows y0 + 1 .. r - 1
        for y0 in range(r - 1, y_stop, -1):
            v0, v1, v2 = float(gray[y0, x]), float(gray[y0 - 1, x]), float(gray[y0 - 2, x])
            a = (v0 + v1 + v2) / 3.0
            uniform = max(abs(v0 - a), abs(v1 - a), abs(v2 - a)) <= fog_tol
            if (uniform and y0 < r - 1 and smax <= a - margin and g <= a - margin
                    and abs(ssum / (r - 1 - y0) - g) <= ground_tol and smax - smin <= 2.0 * ground_tol):
                out[x] = y0 + 1
                break
            smax, smin, ssum = max(smax, v0), min(smin, v0), ssum + v0
            if smax > m - margin:
                break
    return out


def _check_skip_input(gray: NDArray, rows: NDArray, gap_px: int, caller: str) -> None:
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"{caller}: expected a (H, W) uint8 image, got {gray.dtype} {gray.shape}")
    if np.shape(rows) != (gray.shape[1],):
        raise ValueError(f"{caller}: rows must have shape ({gray.shape[1]},), got {np.shape(rows)}")
    if not np.isfinite(rows).all():  # a NaN row would be cast to int64's minimum and returned as such
        raise ValueError(f"{caller}: rows must be finite")
    if gap_px < 0:
        raise ValueError(f"{caller}: gap_px must be >= 0, got {gap_px}")


def _skip_runs(gray: NDArray[np.uint8], rows: NDArray[np.float64], kernel: Callable[..., NDArray[np.int64]],
               run_frac: float, gap_px: int) -> NDArray[np.float64]:
    """The skips' common frame: ``kernel(gray, base_rows)`` proposes a new row per column (-1: none) and
    only long, smooth runs of proposals are taken (:func:`_apply_runs`)."""
    base = _clip(np.round(rows), 0, gray.shape[0] - 1).astype(np.int64)
    found = kernel(np.ascontiguousarray(gray), base)
    min_run = max(1, int(run_frac * gray.shape[1]))
    return _apply_runs(base, found, min_run, 2, int(gap_px)).astype(np.float64)


def fog_skip(gray: NDArray[np.uint8], rows: NDArray[np.float64], *, depth_px: int = 12, run_frac: float = 0.04,
             fog_tol: float = 1.0, margin: float = 3.0, ground_tol: float = 6.0, gap_px: int = 2
             ) -> NDArray[np.float64]:
    """Move a ground-mode horizon that lies inside the ground below fog up to the fog's lower end.

    Fog or overcast sky over the far snow is a uniform bright region (often clipped to one level) and
    the ground begins at the first row below it that is darker by a few levels; when the refinement
    took a shading band of the ground a few rows further down, the rows between belong to the ground
    (they are connected to it and look like it). Per column, above the boundary ``r = rows[x]``, the
    nearest row ``y0`` within ``depth_px`` rows is taken whose three rows ``y0 - 2 .. y0`` are uniform
    (within ``fog_tol`` of their mean ``a``) while every row of the strip ``y0 + 1 .. r - 1`` and the
    ground level ``g`` (mean of rows ``r .. r + 4``) are darker than ``a - margin``, the strip's mean
    lies within ``ground_tol`` of ``g`` and its range within ``2 ground_tol`` (ground, not a
    mountain foot or a ramp); the boundary moves to ``y0 + 1``. As in :func:`foot_skip`, only runs of
    at least ``run_frac`` x the width of consecutive columns whose new rows change by at most 2 per
    column are moved, after bridging up to ``gap_px`` stray columns (:func:`_apply_runs`).
    ``depth_px <= 0`` returns ``rows`` unchanged.
    """
    _check_skip_input(gray, rows, gap_px, "fog_skip")
    h, w = gray.shape
    if depth_px <= 0 or h < 10 or w < 1:
        return rows
    return _skip_runs(gray, rows, lambda g, base: _fog_kernel(g, base, int(depth_px), float(fog_tol), float(margin),
                                                              float(ground_tol)), run_frac, gap_px)


def top_rows(gray: NDArray[np.uint8], rows: NDArray[np.float64], *, top_px: int = 8, ground_px: int = 6,
             tol: float = 2.0) -> NDArray[np.float64]:
    """Move boundaries near the top of the image with no boundary in view to row 0.

    Where rising ground fills a column up to the top of the image, the refinement has no step to snap
    to and follows snow texture a few rows below the top, continuing the boundary of the neighbouring
    columns (on the simulated cirque/overcast site, most of the near-exact frames' errors). Per column
    with its boundary ``k = round(rows[x])`` (first ground row) in ``1..top_px``, the rows above it are
    ground too when every one of them lies within ``tol`` grey levels of the range of the ``ground_px``
    rows from ``k`` down: nothing above the line differs from the ground below it. Those columns get
    row 0; a sky, cloud or mountain above the line that differs from the snow keeps it. Unlike the fog
    and foot skips this is decided per column, without a minimum run: the test needs no edge to follow,
    and on the simulated sites a sky within 2 levels of the snow's range in those few rows was rare
    (docs/roi.md, fourth round). Returns new rows (float64).
    """
    rows = np.asarray(rows, dtype=np.float64)
    _check_skip_input(gray, rows, 0, "top_rows")
    out = rows.copy()
    if top_px < 1 or gray.shape[0] < top_px + ground_px + 1:
        return out
    k_all = np.round(rows).astype(np.int64)
    cols = np.flatnonzero((k_all >= 1) & (k_all <= top_px))
    if not cols.size:  # the common case: no boundary near the top
        return out
    k = k_all[cols][None, :]
    band = gray[: top_px + ground_px, cols].astype(np.int16)  # (top_px + ground_px, columns near the top)
    r = np.arange(band.shape[0])[:, None]
    ground = (r >= k) & (r < k + ground_px)
    above = r < k
    big, small = np.int16(32767), np.int16(-32768)
    g_lo, g_hi = np.where(ground, band, big).min(axis=0), np.where(ground, band, small).max(axis=0)
    a_lo, a_hi = np.where(above, band, big).min(axis=0), np.where(above, band, small).max(axis=0)
    out[cols[(a_lo >= g_lo - tol) & (a_hi <= g_hi + tol)]] = 0.0
    return out


@numba.njit(cache=True)
def _median_filter_1d(v: NDArray[np.int64], half: int) -> NDArray[np.int64]:
    """Running median over ``2 half + 1`` neighbouring entries (the window shrinks symmetrically at the
    ends, so ``v[0]`` and ``v[-1]`` are kept): removes runs of up to ``half`` outliers, keeps steps."""
    w = v.shape[0]
    out = v.copy()
    buf = np.empty(2 * half + 1, np.int64)
    for x in range(w):
        r = min(half, x, w - 1 - x)
        for j in range(2 * r + 1):  # insertion sort into buf (no allocation per column)
            val = v[x - r + j]
            i = j
            while i > 0 and buf[i - 1] > val:
                buf[i] = buf[i - 1]
                i -= 1
            buf[i] = val
        out[x] = buf[r]
    return out


@numba.njit(cache=True)
def _apply_runs(rows: NDArray[np.int64], found: NDArray[np.int64], min_run: int, max_jump: int,
                gap: int = 0) -> NDArray[np.int64]:
    """``found`` where it lies in a run of at least ``min_run`` consecutive columns whose rows change by at
    most ``max_jump`` per column, else ``rows``. With ``gap > 0``, ``found`` (-1: nothing found) is first
    median-filtered over ``2 gap + 1`` columns, so a run is not broken by up to ``gap`` columns that
    sensor noise pushed off it or out of the kernel's tests."""
    w = rows.shape[0]
    out = rows.copy()
    if gap > 0 and w > 2 and found.max() >= 0:  # (nothing found, the common case: nothing to filter)
        found = _median_filter_1d(found, gap)
    x = 0
    while x < w:
        if found[x] < 0:
            x += 1
            continue
        s0 = x
        while x + 1 < w and found[x + 1] >= 0 and abs(found[x + 1] - found[x]) <= max_jump:
            x += 1
        if x - s0 + 1 >= min_run:
            out[s0:x + 1] = found[s0:x + 1]
        x += 1
    return out


def foot_skip(gray: NDArray[np.uint8], rows: NDArray[np.float64], *, depth_px: int = 30, run_frac: float = 0.04,
              plateau_px: int = 5, plateau_tol: float = 5.0, margin: float = 4.0, min_step: float = 3.0,
              ramp: float = 4.0, dark: float = 12.0, edgeless: float = 2.0, gap_px: int = 2) -> NDArray[np.float64]:
    """Move a ground-mode horizon that follows the foot of a mountain down to the far edge of the ground.

    Under overcast skies the drivable snow often ends against the snowy foot of distant terrain: the
    foot is a strip below the rock, darker than the flat far snow and either brightening towards it (a
    ramp) or clearly darker, and the far edge is a one-row step up to a uniform plateau (the far snow,
    compressed into a few rows). The strongest edge there is the rock/foot boundary above, which eqs
    12-13 prefer (its ``W_above`` is large, the far edge's small: the foot is nearly seed-coloured).
    Per column, below the boundary ``r = rows[x]`` (first ground row), the *lowest* row ``y`` within
    ``depth_px`` rows is taken for which

    * ``I[y] - I[y - 1] >= min_step`` (a step up to the ground),
    * rows ``y .. y + plateau_px - 1`` lie within ``plateau_tol`` of their mean ``p`` (a uniform plateau),
    * every row ``r .. y - 1`` is darker than ``p - margin`` (no ground between the line and ``y``),
    * the three rows above ``r`` are darker than ``p - margin`` too (rock or foot above the line: a
      shadow band under a bright sky or fog is no foot), and the strip is a ramp (range ``>= ramp``)
      or clearly darker (``p - mean >= dark``) (a uniform strip only a few levels darker is a shading
      band of the ground itself), or the line has no step at all: the mean of the three rows from ``r``
      down is within ``edgeless`` levels of the mean of the three above (the line lies inside one
      smooth region, the mountain face or its foot, and marks no boundary; a shading band's top is a
      step). ``edgeless < 0`` turns that case off.

    Segment-level evidence: the move is made only on runs of at least ``run_frac`` x the width of
    consecutive columns whose new rows change by at most 2 per column (a long edge, not grain); up to
    ``gap_px`` stray columns in a run (sensor noise knocks single columns out of the tests or onto
    another row) are bridged by a running median of the found rows (:func:`_apply_runs`).
    Returns new rows (integer-valued floats); ``depth_px <= 0`` returns ``rows`` unchanged.
    """
    _check_skip_input(gray, rows, gap_px, "foot_skip")
    if plateau_px < 1:
        raise ValueError(f"foot_skip: plateau_px must be >= 1, got {plateau_px}")
    h, w = gray.shape
    if depth_px <= 0 or h < plateau_px + 3 or w < 1:
        return rows
    return _skip_runs(gray, rows, lambda g, base: _foot_kernel(g, base, int(depth_px), int(plateau_px),
                                                               float(plateau_tol), float(margin), float(min_step),
                                                               float(ramp), float(dark), float(edgeless)),
                      run_frac, gap_px)


#: Rows of band kept above the refinement search range: the ramp walk and its clean reference above.
_REFINE_PAD = 8


def _ramp_shift(raw: NDArray[np.float32], k: NDArray[np.int64], cols: NDArray[np.int64], *, walk_px: int,
                departure: float = 0.25, texture: float = 0.05) -> NDArray[np.int64]:
    """Move each column's boundary from the steepest step to the top of the intensity ramp.

    A far horizon in fog or flat light is a ramp of a few pixels from the background level to the
    ground's, and the ground begins where the intensity first departs from the background, not where it
    changes fastest. On the unsmoothed band ``raw`` (rows = offsets, ``k`` = first row below the step
    per column), the background level ``a`` is the mean of the three rows above the walk range and the
    ground level ``g`` that of the two rows below the step; the boundary moves up over each consecutive
    row (at most ``walk_px``) that differs from ``a`` by more than ``departure`` x ``|g - a|`` towards
    ``g``, and down by one when the first row below the step still looks like background. Only where
    the background is uniform (vertical spread under that tolerance, horizontal grain under ``texture``
    x the step plus one grey level) and brighter than the ground (sky or fog over snow): a mountain face
    that brightens towards its foot is no fog ramp (on the simulated sites walking there cost more
    columns than it fixed; the walk cut plateau/white-out's misclassified pixels from 0.24 % to 0.03 %
    on 12 frames). Returns the shift in rows.
    """
    return _ramp_kernel(np.ascontiguousarray(raw, dtype=np.float32), np.asarray(k, np.int64),
                        np.asarray(cols, np.int64), int(walk_px), float(departure), float(texture))


@numba.njit(cache=True)
def _ramp_kernel(raw: NDArray[np.float32], k: NDArray[np.int64], cols: NDArray[np.int64], walk_px: int,
                 departure: float, texture: float) -> NDArray[np.int64]:
    """Per-column loop of :func:`_ramp_shift`, in float32 like the array form it replaced (bit for bit:
    the same sums in the same order; ``tests/vision/test_horizon_long_edges.py`` keeps that form as the
    reference). The horizontal grain of column ``c`` is taken against column ``c + 1`` at that column's
    own rows; the last column repeats its neighbour's."""
    nrow = raw.shape[0]
    m = cols.shape[0]
    three, half, one = np.float32(3.0), np.float32(0.5), np.float32(1.0)
    dep, tex = np.float32(departure), np.float32(texture)
    ref = np.empty((3, m), np.float32)  # the background rows above the walk range, per column
    a = np.empty(m, np.float32)
    for c in range(m):
        for i in range(3):
            ref[i, c] = raw[k[c] - walk_px - 3 + i, cols[c]]
        a[c] = (ref[0, c] + ref[1, c] + ref[2, c]) / three
    out = np.zeros(m, np.int64)
    for c in range(m):
        x, kk = cols[c], k[c]
        step = half * (raw[kk + 1, x] + raw[min(kk + 2, nrow - 1), x]) - a[c]
        tol = dep * abs(step)
        sgn = one if step > 0 else (-one if step < 0 else np.float32(0.0))
        cg = min(c, m - 2)
        grain = (abs(ref[0, cg + 1] - ref[0, cg]) + abs(ref[1, cg + 1] - ref[1, cg])
                 + abs(ref[2, cg + 1] - ref[2, cg])) / three
        spread = max(ref[0, c], ref[1, c], ref[2, c]) - min(ref[0, c], ref[1, c], ref[2, c])
        if not (spread <= tol and grain <= tex * abs(step) + one and step < 0):
            continue  # a textured or darker background: no fog ramp
        up = 0
        for j in range(1, walk_px + 1):
            if (raw[kk - j, x] - a[c]) * sgn <= tol:
                break
            up += 1
        if up > 0:
            out[c] = -up
        elif (raw[kk, x] - a[c]) * sgn <= tol:
            out[c] = 1
    return out


# --------------------------------------------------------------------------------------------------
# public entry point


def extract_horizon(
    image: NDArray[np.uint8],
    *,
    mode: str = "ground",
    camera: CameraModel | None = None,
    pose: Pose | None = None,
    previous_rows: NDArray[np.float64] | None = None,
    work_width_px: int | None = None,
    enhance: bool = False,
    min_length_frac: float = 0.03,
    rdp_epsilon_px: float = 1.0,
    canny_percentile: float = 92.0,
    blur_sigma_px: tuple[float, float] = (4.0, 1.5),
    band_frac: float = 0.03,
    sigma_dist_frac: float | None = None,
    dist_tail: float | None = None,
    sigma_tail_frac: float = 0.25,
    deviation_cost: float = 6.0,
    window_frac: float = 0.4,
    max_slope: float = 3.0,
    min_seed_weight: float = 1e-4,
    refine_px: int | None = None,
    long_edge_percentile: float | None = 70.0,
    long_min_length_frac: float = 0.08,
    long_gate: float = 0.25,
    line_skip_px: int = 2,
    line_skip_tol: float = 2.0,
    line_skip_polarity: int = -1,
    snap_px: int = 1,
    ground_to_top: bool = True,
    ground_to_top_px: int = 8,
    fog_depth_px: int = 12,
    foot_depth_px: int = 30,
    foot_run_frac: float = 0.04,
    foot_edgeless: float = 2.0,
    skip_gap_px: int = 2,
    sky_cues: bool = True,
    sky_chroma_gain: float = 2.0,
    sky_margins: tuple[float, float] = (4.0, 4.0),
    sky_lowest: float = 2.0,
    sky_above: float = 4.0,
    sky_ground_upper: float | None = 16.0,
    sky_blue: float | None = 10.0,
) -> HorizonResult:
    """Horizon-line extraction (thesis 3.1.4, eqs 11-16).

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB or (H, W) uint8 grey, any size.
    mode : ``"ground"`` (traversable foreground below the horizon) or ``"sky"`` (below the skyline:
        everything that is not sky).
    camera, pose : intrinsics and the orientation of ``camera_optical`` in a gravity-aligned z-up frame;
        with both, ``W_dist`` (eq 16) uses the flat-ground horizon they predict (and that is the
        fallback when nothing is found); without, the level-camera horizon (the centre row).
    previous_rows : (W,) horizon of the previous frame; the preferred fallback when degraded.
    work_width_px : images wider than this are processed on a scaled copy (candidates and weights; the
        chosen horizon is then refined at full resolution). Default 240 in ground mode, 160 in sky
        mode: the skyline is a large structure, and on a coarser copy the texture of rock, vegetation and
        cloud below and above it loses contrast against it; the far ground edge in fog is fainter and
        thinner and needs the finer copy.
    enhance : apply CLAHE (eqs 19-20) before edge detection.
    min_length_frac : minimum candidate length as a fraction of the image width.
    rdp_epsilon_px : Ramer-Douglas-Peucker tolerance [work px].
    canny_percentile : Canny's high threshold is this percentile of the gradient magnitude (low = 0.4 x).
    blur_sigma_px : (sigma_x, sigma_y) of the Gaussian smoothing before Canny [work px].
    band_frac : height of the areas ``B`` and ``U`` (eqs 12-13) as a fraction of the image height.
    sigma_dist_frac : sigma of ``G_sigma`` (eq 16) as a fraction of the image height; default 0.04 with
        a pose, 0.5 without (ground), 0.35 / 0.6 in sky mode (skylines stand above the horizon).
    dist_tail, sigma_tail_frac : ``W_dist = max(G_sigma(d), dist_tail * G_tail(d))`` with the broad kernel
        ``G_tail`` of sigma ``sigma_tail_frac`` x H: with a pose the gravity-predicted flat-ground horizon
        is accurate to a few pixels where the ground is level (a narrow core, so snow-to-rock ridges
        tens of pixels above it lose to the faint ground edge), while rising terrain (cirque margins)
        can put the true ground edge 50-100 px above it (the tail keeps those candidates alive).
        Default 0.2 in ground mode with a pose, else 0 (plain eq 16).
    deviation_cost : greedy join: cost of one pixel of deviation from the current trajectory relative
        to one pixel of connection.
    window_frac : greedy join: how far ahead (fraction of the width) a candidate may start.
    max_slope : steepest candidate (|dy/dx|) kept and steepest trajectory extended.
    min_seed_weight : below this product weight the seed is not trusted and the result degrades.
    refine_px : half-height [full px] of the band around the chosen horizon in which
        :func:`refine_rows` snaps it to the strongest step edge at full resolution; default
        ``ceil(2.5 / scale) + 2`` (9 px for a 640-wide image on a 240-wide work copy); 0 turns it off.
    long_edge_percentile, long_min_length_frac, long_gate : the second edge pass (ground mode with a
        pose only; :func:`_long_faint_segments`): Canny on the same gradients with the high threshold
        at this percentile (floored at 8, about a 2-grey-level step), in the rows within 3 sigma of the
        predicted horizon, keeping pieces at least ``long_min_length_frac`` x the width long. Its
        candidates are kept only when the first pass's best candidate has ``W_dist >= long_gate``
        (it lies in the prediction's core, |d| <= 1.67 sigma: flat ground, where the prediction is
        trusted); otherwise (rising terrain) they are dropped. ``long_edge_percentile=None`` turns the
        pass off.
    line_skip_px, line_skip_tol : ground mode: after the refinement, the boundary moves down over up to
        this many rows of a thin line at the boundary that is darker than both the background above
        and the uniform ground below (:func:`_line_skip`); 0 turns it off.
    line_skip_polarity : the lines skipped: -1 (default) dark ones, +1 bright ones, 0 both.
    snap_px : ground mode: the refinement moves each column's boundary by up to this many rows to the
        largest one-row step nearby (:func:`refine_rows`; the along-line smoothing blurs the staircase of
        a slanted edge); 0 turns it off.
    ground_to_top : ground mode: where the traced horizon lies above the image (rising terrain fills
        the column), the ground reaches the top row; the refinement is not allowed to move it down.
    ground_to_top_px : with ``ground_to_top``, a refined boundary within this many rows of the top with
        nothing above it that the ground below does not have also moves to the top row
        (:func:`top_rows`); 0: only where the traced horizon lies above the image.
    fog_depth_px : ground mode: after the refinement, runs where the line lies up to this many rows
        below the lower end of uniform fog, with ground-like rows between, are moved up to the fog's
        end (:func:`fog_skip`); 0 turns it off.
    foot_depth_px, foot_run_frac : ground mode: after that, runs of at least ``foot_run_frac`` x the
        width where the line follows a mountain foot are moved down, by up to ``foot_depth_px`` rows,
        to the far edge of the ground below it (:func:`foot_skip`; ``foot_run_frac`` is also the
        minimum run of :func:`fog_skip`); 0 turns it off.
    foot_edgeless : the foot skip also moves a line that has no step under it (within this many grey
        levels) over a uniform strip only a few levels darker than the ground (:func:`foot_skip`); < 0: off.
    skip_gap_px : ground mode: runs of the fog and foot skips bridge up to this many stray columns
        (sensor noise knocks single columns out of their per-column tests; docs/roi.md "Third round:
        robustness to camera effects"); 0: the third round's unbridged runs.
    sky_cues : sky mode only (docs/roi.md "Web skyline", :func:`_sky_weights`): colour in eqs 12-13,
        one-sided sky-like tests in eqs 14-15, and the checks that the region above the line is sky
        and that the line is the lowest boundary of the sky. False: the plain eqs 12-15 of ground mode.
    sky_chroma_gain : weight of the blue-red chroma (:func:`chroma_image`) against intensity in the
        quartile distances of eqs 12-13 (RGB input only; 0: intensity only).
    sky_margins : (intensity, chroma) levels by which a sky-like pixel may be darker / redder than the
        seed's first quartile (noise, JPEG).
    sky_above, sky_lowest : ``W_column = sky_share ** sky_above * (1 - ground_share) ** sky_lowest``.
    sky_ground_upper, sky_blue : on the ground side a sky-like pixel counts as sky only when it is no
        brighter than the seed's 97.5th percentile plus ``sky_ground_upper`` levels, or bluer than
        neutral by more than ``sky_blue`` chroma levels (snow brighter than the sky is no sky; the
        pale sky below a cloud is blue); None: no bound / no blue test.

    Returns
    -------
    HorizonResult ``.rows`` (W,), ``.mask`` (H, W) bool (never empty), ``.degraded``, ``.candidates``.

    Raises
    ------
    ValueError : empty image, wrong dtype or shape, unknown mode, negative sky-cue gains or exponents.
    """
    image = check_image(image, caller="extract_horizon")
    if mode not in MODES:
        raise ValueError(f"extract_horizon: mode must be one of {MODES}, got {mode!r}")
    if line_skip_polarity not in (-1, 0, 1):
        raise ValueError(f"extract_horizon: line_skip_polarity must be -1, 0 or 1, got {line_skip_polarity!r}")
    if min(sky_chroma_gain, sky_lowest, sky_above) < 0.0:
        raise ValueError("extract_horizon: sky_chroma_gain, sky_lowest and sky_above must be >= 0, got "
                         f"{sky_chroma_gain}, {sky_lowest}, {sky_above}")
    if len(sky_margins) != 2 or min(sky_margins) < 0.0:
        raise ValueError(f"extract_horizon: sky_margins must be two levels >= 0, got {sky_margins}")
    if (sky_ground_upper is not None and sky_ground_upper < 0.0) or (sky_blue is not None and sky_blue < 0.0):
        raise ValueError("extract_horizon: sky_ground_upper and sky_blue must be >= 0 or None, got "
                         f"{sky_ground_upper}, {sky_blue}")
    h_full, w_full = image.shape[:2]
    gray_full = to_gray(image)
    if work_width_px is None:
        work_width_px = 160 if mode == "sky" else 240
    scale = min(1.0, work_width_px / w_full) if w_full > work_width_px else 1.0
    if scale < 1.0:
        w, h = max(1, int(round(w_full * scale))), max(1, int(round(h_full * scale)))
        gray = resize_area_u8(gray_full, w, h)
    else:
        w, h, gray = w_full, h_full, gray_full
    sx, sy = w / w_full, h / h_full
    if enhance and min(h, w) >= 8:
        gray = clahe(gray, clip_limit=2.0, tiles=(4, 4))
    sky = mode == "sky"
    chroma = None
    if sky:
        gray = np.ascontiguousarray(gray[::-1])
        if sky_cues:
            # Colour is a smooth cue: on a large photo, a nearest-neighbour copy of 1 / k the size
            # (k <= 1 / (4 scale)) before the area resize is enough and costs a fraction of the
            # full-resolution pass (a strided NumPy copy costs more than the whole colour pass).
            step = max(1, int(1.0 / (4.0 * scale)))
            small = image
            if step > 1 and image.ndim == 3:
                small = cv2.resize(image, (max(w, w_full // step), max(h, h_full // step)),
                                   interpolation=cv2.INTER_NEAREST)
            chroma = chroma_image(small)
            if chroma is not None:
                if chroma.shape != (h, w):
                    chroma = cv2.resize(chroma, (w, h), interpolation=cv2.INTER_AREA)
                chroma = np.ascontiguousarray(chroma[::-1])

    # Predicted horizon for W_dist (eq 16) and as the fallback, in work coordinates (flipped in sky mode).
    predicted_full = None
    if camera is not None and pose is not None:
        predicted_full = predicted_horizon_rows(camera, pose, width_px=w_full, height_px=h_full)
    have_prediction = predicted_full is not None
    if predicted_full is None:
        predicted_full = np.full(w_full, h_full / 2.0)
    cols_work = (np.arange(w) + 0.5) / sx - 0.5
    pred = np.interp(cols_work, np.arange(w_full), predicted_full) * sy  # boundary rows scale with the image
    if sky:
        pred = h - pred
    if sigma_dist_frac is None:
        sigma_dist_frac = (0.35 if have_prediction else 0.6) if sky else (0.04 if have_prediction else 0.5)
    if dist_tail is None:
        dist_tail = 0.2 if have_prediction and not sky else 0.0

    # Step 1: seed region statistics.
    stats = _seed_statistics_default(gray)  # == seed_statistics(gray, seed_region_mask(h, w))
    # Step 2: candidate segments (2b: with a pose in ground mode, plus long faint edges near the
    # predicted horizon, kept only if the first pass's best candidate agrees with the prediction).
    long_pass = long_edge_percentile is not None and have_prediction and not sky
    gradients: list = []
    if min(h, w) >= 8:
        segments = _candidate_segments(
            gray, min_length_px=max(3.0, min_length_frac * w), rdp_epsilon_px=rdp_epsilon_px,
            max_slope=max_slope, canny_percentile=canny_percentile, blur_sigma_px=blur_sigma_px,
            gradients_out=gradients if long_pass else None,
        )
    else:
        segments = np.zeros((0, 4))
    n_first = len(segments)
    if gradients:
        extra = _long_faint_segments(
            gradients[0], pred, band_px=3.0 * max(sigma_dist_frac * h, 1.0), percentile=long_edge_percentile,
            min_length_px=max(3.0, long_min_length_frac * w), rdp_epsilon_px=rdp_epsilon_px,
            max_slope=max_slope,
        )
        if len(extra):
            segments = np.vstack([segments, extra])
    # Step 3: weights.
    sub = gray[::2, ::2]
    lo, hi = percentile_int(sub, [1.0, 99.0]) if sub.size else (0.0, 0.0)
    alpha = 1.0 / (np.sqrt(3.0) * max(float(hi - lo), 8.0))
    weights = candidate_weights(
        gray, segments, seed_stats=stats, predicted_rows=pred, sigma_dist_px=max(sigma_dist_frac * h, 1.0),
        band_px=max(2, int(round(band_frac * h))), alpha=alpha,
        dist_tail=dist_tail, sigma_tail_px=sigma_tail_frac * h,
    )
    if sky and sky_cues:
        weights = _sky_weights(gray, chroma, segments, weights, seed_stats=stats,
                               band_px=max(2, round(band_frac * h)), alpha=alpha,
                               chroma_gain=sky_chroma_gain, margins=sky_margins, lowest=sky_lowest,
                               above=sky_above, ground_upper=sky_ground_upper, blue=sky_blue)
    total = weights["total"]
    first_best = int(np.argmax(total[:n_first])) if n_first else -1
    if n_first < len(total) and (first_best < 0 or weights["dist"][first_best] < long_gate):
        # The first pass's best candidate lies outside the prediction's core (rising terrain, where a
        # faint edge at the flat-ground horizon is as likely a shading crease of the drivable floor):
        # no second-pass candidates.
        segments = segments[:n_first]
        weights = {k: v[:n_first] for k, v in weights.items()}
        total = weights["total"]
    seed = int(np.argmax(total)) if len(total) else -1
    reason = ""
    if seed < 0:
        reason = "no candidate segments"
    elif total[seed] < min_seed_weight:
        reason = f"best candidate weight {total[seed]:.2g} below {min_seed_weight:.2g}"
    # Step 4: greedy join from the seed to both edges.
    if not reason:
        pieces = _trace(segments, total, seed, w, deviation_cost=deviation_cost,
                        window_px=window_frac * w, max_slope=max_slope)
        rows_work = _rows_from_pieces(pieces, w) + 1.0  # Canny marks the last pixel above a step edge
        if sky:
            rows_work = h - rows_work
        rows = np.interp(np.arange(w_full), cols_work, rows_work) / sy
        above_image = rows <= 0.0  # the traced horizon leaves the image at the top there
        if refine_px is None:
            refine_px = int(np.ceil(2.5 / min(sx, sy))) + 2
        if refine_px > 0:
            rows = refine_rows(gray_full, _clip(rows, 0.0, h_full - 1.0), radius_px=refine_px,
                               line_px=line_skip_px if not sky else 0, line_tol=line_skip_tol,
                               line_polarity=line_skip_polarity,
                               snap_px=snap_px if not sky else 0)
        if not sky and ground_to_top:
            rows = np.where(above_image, 0.0, rows)  # no boundary in view: the refinement has none to snap to
        if not sky and fog_depth_px > 0:
            rows = fog_skip(gray_full, _clip(rows, 0.0, h_full - 1.0), depth_px=fog_depth_px,
                            run_frac=foot_run_frac, gap_px=skip_gap_px)
        if not sky and foot_depth_px > 0:
            rows = foot_skip(gray_full, _clip(rows, 0.0, h_full - 1.0), depth_px=foot_depth_px,
                             run_frac=foot_run_frac, edgeless=foot_edgeless, gap_px=skip_gap_px)
        if not sky and ground_to_top and ground_to_top_px > 0:
            # last: a line the foot skip moved off a mountain's top rows is no boundary-free column
            rows = top_rows(gray_full, _clip(rows, 0.0, h_full - 1.0), top_px=ground_to_top_px)
        degraded = False
    else:
        pieces = []
        if previous_rows is not None and np.shape(previous_rows) == (w_full,) and np.all(np.isfinite(previous_rows)):
            rows, reason = np.asarray(previous_rows, dtype=np.float64).copy(), reason + "; previous horizon"
        elif have_prediction:
            rows, reason = predicted_full.copy(), reason + "; predicted horizon"
        else:
            rows, reason = np.full(w_full, h_full / 2.0), reason + "; level-camera horizon"
        degraded = True
    rows = _clip(rows, 0.0, h_full - 1.0)
    mask = mask_from_rows(rows, h_full)

    # Candidates in full-image coordinates (unflipped) for figures.
    def to_full(seg: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.asarray(seg, dtype=np.float64).reshape(-1, 4).copy()
        if sky:
            out[:, [1, 3]] = (h - 1) - out[:, [1, 3]]
        out[:, [0, 2]] = (out[:, [0, 2]] + 0.5) / sx - 0.5
        out[:, [1, 3]] = (out[:, [1, 3]] + 0.5) / sy - 0.5
        return out

    candidates = HorizonCandidates(
        segments=to_full(segments),
        weights=weights,
        seed=seed,
        path=to_full(np.array([p[:4] for p in pieces])) if pieces else np.zeros((0, 4)),
        path_inferred=np.array([p[4] for p in pieces], dtype=bool),
        predicted_rows=predicted_full,
    )
    return HorizonResult(rows=rows, mask=mask, degraded=degraded, candidates=candidates, mode=mode, reason=reason)
