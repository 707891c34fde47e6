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
the full 0-255 range; the Gaussian kernel of eq 16 is unnormalised (peak 1).

Everything here is pure: arrays in, new arrays out, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import quat_to_matrix
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.enhance import check_image, clahe, to_gray

__all__ = [
    "HorizonCandidates",
    "HorizonResult",
    "candidate_weights",
    "extract_horizon",
    "mask_from_rows",
    "predicted_horizon_rows",
    "refine_rows",
    "rows_from_mask",
    "seed_region_mask",
    "seed_statistics",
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
    r = quat_to_matrix(pose.orientation_wxyz)
    if abs(r[2, 1]) < 1e-3:
        return None
    xn = (np.arange(w, dtype=np.float64) - cx) / fx
    yn = -(r[2, 0] * xn + r[2, 2]) / r[2, 1]
    # Which side is ground: the side where rays point down (world z < 0 below the line iff r21 < 0).
    if r[2, 1] > 0:  # camera upside down: the "ground" lies above the line; not a horizon we can use
        return None
    return cy + fy * yn + 0.5


def mask_from_rows(rows: NDArray[np.float64], height_px: int) -> NDArray[np.bool_]:
    """(H, W) bool mask, True at and below ``rows`` (first ground row per column, rounded)."""
    rows = np.asarray(rows, dtype=np.float64)
    start = np.clip(np.ceil(rows - 0.5), 0, height_px).astype(np.int32)
    return np.arange(height_px, dtype=np.int32)[:, None] >= start[None, :]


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
    rows = np.arange(h, dtype=np.float64)[:, None]
    cols = np.arange(w, dtype=np.float64)[None, :]
    top = h * (1.0 - height_frac)
    t = np.clip((rows - top) / max(h * height_frac, 1e-9), 0.0, 1.0)  # 0 at the top edge, 1 at the bottom
    half = 0.5 * w * (top_frac + (bottom_frac - top_frac) * t)
    mask = (rows >= top) & (np.abs(cols - (w - 1) / 2.0) <= half)
    if not mask.any():
        mask[h - 1, w // 2] = True
    return mask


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
# candidates and weights


def _candidate_segments(gray: NDArray[np.uint8], *, min_length_px: float, rdp_epsilon_px: float,
                        max_slope: float, canny_percentile: float, blur_sigma_px: tuple[float, float]
                        ) -> NDArray[np.float64]:
    """Canny edges -> RDP piecewise-linear pieces -> (S, 4) segments ``x1 <= x2`` of a minimum length.

    The smoothing before the gradient is anisotropic (``blur_sigma_px = (sigma_x, sigma_y)``): wider
    along rows, so that snow grain (short, random orientation) loses more contrast than a horizon
    (long, near horizontal). Canny's high threshold is a percentile of the gradient magnitude, so the
    detector adapts to the frame's contrast (white-out included).
    """
    blurred = cv2.GaussianBlur(gray, (0, 0), sigmaX=blur_sigma_px[0], sigmaY=blur_sigma_px[1])
    dx = cv2.Sobel(blurred, cv2.CV_16S, 1, 0, ksize=3)
    dy = cv2.Sobel(blurred, cv2.CV_16S, 0, 1, ksize=3)
    mag = np.abs(dx[::3, ::3]).astype(np.int32) + np.abs(dy[::3, ::3])
    high = max(float(np.percentile(mag, canny_percentile)), 8.0)
    edges = cv2.Canny(dx, dy, 0.4 * high, high, L2gradient=False)
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    polys = [cv2.approxPolyDP(c, rdp_epsilon_px, False) for c in contours if len(c) >= 2 * min_length_px]
    pieces = [p.reshape(-1, 2) for p in polys if len(p) >= 2]
    if not pieces:
        return np.zeros((0, 4))
    starts = np.concatenate([p[:-1] for p in pieces]).astype(np.float64)
    ends = np.concatenate([p[1:] for p in pieces]).astype(np.float64)
    seg = np.hstack([starts, ends])
    swap = seg[:, 0] > seg[:, 2]
    seg[swap] = seg[swap][:, [2, 3, 0, 1]]
    ddx, ddy = seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]
    keep = (np.hypot(ddx, ddy) >= min_length_px) & (ddx >= 1.0) & (np.abs(ddy) <= max_slope * ddx)
    seg = seg[keep]
    # findContours walks each thin edge out and back: drop the duplicates.
    _, first = np.unique(np.round(seg).astype(np.int64), axis=0, return_index=True)
    return seg[np.sort(first)]


def _quartiles(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """(S, 3) quartiles of each row of (S, N) values (nearest rank on the sorted row)."""
    s = np.sort(values, axis=1)
    n = s.shape[1]
    idx = np.clip(np.round(np.array([0.25, 0.5, 0.75]) * (n - 1)).astype(np.int64), 0, n - 1)
    return s[:, idx]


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
    xi = np.clip(np.round(xs).astype(np.int64), 0, w - 1)
    q_s = np.array([seed_stats["q1"], seed_stats["median"], seed_stats["q3"]])

    # eq 11: length relative to the image width.
    w_len = np.hypot(x2 - x1, y2 - y1) / w

    # eqs 12-13: quartiles of small areas B below and U above the segment against Q_S.
    offsets = np.arange(2, 2 + band_px, dtype=np.float64)
    def band(sign: float) -> NDArray[np.float64]:
        yy = np.clip(np.round(ys[:, :, None] + sign * offsets), 0, h - 1).astype(np.int64)
        return gray[yy, xi[:, :, None]].reshape(s, -1).astype(np.float64)
    q_b = _quartiles(band(+1.0))
    q_u = _quartiles(band(-1.0))
    w_below = np.clip(1.0 - alpha * np.linalg.norm(q_b - q_s, axis=1), 0.0, 1.0)
    w_above = np.clip(alpha * np.linalg.norm(q_u - q_s, axis=1), 0.0, 1.0)

    # eqs 14-15: share of seed-coloured pixels between the segment and the bottom of the image.
    a = (gray > seed_stats["q1"]) & (gray < seed_stats["q3"])
    column_a = np.zeros((h + 1, w), np.int32)  # column_a[y, x] = sum of A over rows < y
    np.cumsum(a, axis=0, dtype=np.int32, out=column_a[1:])
    yi = np.clip(np.ceil(ys).astype(np.int64), 0, h - 1)
    below_count = column_a[h][xi] - column_a[yi, xi]  # sum of A over rows >= y
    count = below_count.sum(axis=1)
    total = (h - yi).sum(axis=1)
    w_column = count / np.maximum(total, 1)

    # eq 16: Gaussian kernel on the distance to the predicted horizon (first ground row - 0.5 = line).
    y_est = predicted_rows[xi] - 0.5
    w_dist = np.exp(-0.5 * ((y_est - ys) / sigma_dist_px) ** 2).mean(axis=1)
    if dist_tail > 0.0 and sigma_tail_px:
        tail = np.exp(-0.5 * ((y_est - ys) / sigma_tail_px) ** 2).mean(axis=1)
        w_dist = np.maximum(w_dist, dist_tail * tail)

    product = w_len * w_below * w_above * w_column * w_dist
    return {"len": w_len, "below": w_below, "above": w_above, "column": w_column, "dist": w_dist,
            "total": product}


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
    m = float(np.clip(slope, -max_slope, max_slope))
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
                m = float(np.clip(seg_m[best], -max_slope, max_slope))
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
    acc = np.empty((nb, nw), np.float32)
    back = np.zeros((nb, nw), np.int32)
    for b in range(nb):
        acc[b, 0] = score[b, 0]
    for x in range(1, nw):
        for b in range(nb):
            best = -1e30
            arg = b
            for d in range(-max_step, max_step + 1):
                k = b + d
                if 0 <= k < nb:
                    v = acc[k, x - 1] - step_cost * abs(d)
                    if v > best:
                        best = v
                        arg = k
            acc[b, x] = best + score[b, x]
            back[b, x] = arg
    path = np.empty(nw, np.int64)
    best = -1e30
    for b in range(nb):
        if acc[b, nw - 1] > best:
            best = acc[b, nw - 1]
            path[nw - 1] = b
    for x in range(nw - 1, 0, -1):
        path[x - 1] = back[path[x], x]
    return path


def refine_rows(gray: NDArray[np.uint8], rows: NDArray[np.float64], *, radius_px: int, max_step: int = 2,
                step_cost: float = 0.15, offset_cost: float = 0.3, smooth_px: float = 2.0
                ) -> NDArray[np.float64]:
    """Snap a coarse horizon to the strongest vertical step edge in a band around it, at full resolution.

    Per column ``x`` and offset ``o`` in ``[-radius_px, radius_px]`` the step response at the boundary
    above row ``y = round(rows[x]) + o`` is ``d = mean(I[y], I[y+1]) - mean(I[y-2], I[y-1])`` (after
    smoothing the band along the line with a Gaussian of ``smooth_px``). Its polarity is taken locally
    (the sign of the band's summed response over a window of about 1/16 of the width), so sky-over-ground
    and ground-over-sky both work and the polarity may flip along the horizon. The score is the response
    of that polarity, normalised by its 95th percentile and clipped to [0, 1], minus ``offset_cost`` x
    ``|o| / radius_px`` (a weak pull to the coarse line where there is no edge, as in white-out); a
    dynamic programme then finds the best path whose offset changes by at most ``max_step`` px per column
    at ``step_cost`` per px. Returns refined rows (first row below the boundary), integer-valued floats.
    """
    h, w = gray.shape
    if h < 8 or w < 2 or radius_px < 1:
        return rows
    base = np.round(rows).astype(np.int64)
    pad = _REFINE_PAD
    offs = np.arange(-radius_px - pad, radius_px + 4)  # d at offsets -R..R needs y-2..y+1; pad for the walk
    cols = np.arange(w)
    yy = np.clip(base[None, :] + offs[:, None], 0, h - 1)
    raw = gray[yy, cols[None, :]].astype(np.float32)  # (2R+pad+4, W)
    band = raw
    if smooth_px > 0:
        band = cv2.GaussianBlur(band, (0, 0), sigmaX=smooth_px, sigmaY=1e-3,
                                borderType=cv2.BORDER_REPLICATE)
    n = 2 * radius_px + 1
    d = (band[pad:pad + n] + band[pad + 1:pad + 1 + n]) - (band[pad - 2:pad - 2 + n] + band[pad - 1:pad - 1 + n])
    polarity = cv2.blur(d.sum(axis=0, keepdims=True), (max(3, w // 16) | 1, 1),
                        borderType=cv2.BORDER_REPLICATE)[0]
    resp = np.maximum(d * np.sign(polarity)[None, :], 0.0)
    scale = float(np.percentile(resp, 95)) if resp.size else 0.0
    if scale <= 1e-6:
        return rows
    score = np.minimum(resp / scale, 1.0)
    score -= offset_cost * (np.abs(np.arange(-radius_px, radius_px + 1, dtype=np.float32)) / radius_px)[:, None]
    path = _dp_path(np.ascontiguousarray(score, dtype=np.float32), int(max_step), float(step_cost))
    k = path + pad  # band index of the first row below the steepest step
    return np.clip(base + path - radius_px + _ramp_shift(raw, k, cols, walk_px=pad - 4), 0, h - 1
                   ).astype(np.float64)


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
    ref = raw[[k - walk_px - 3, k - walk_px - 2, k - walk_px - 1], cols]
    a = ref.mean(axis=0)
    g = 0.5 * (raw[k + 1, cols] + raw[np.minimum(k + 2, raw.shape[0] - 1), cols])
    step = g - a
    tol = departure * np.abs(step)
    rows_ref = np.stack([k - walk_px - 3, k - walk_px - 2, k - walk_px - 1])
    grain = np.abs(np.diff(raw[rows_ref, cols[None, :]], axis=1)).mean(axis=0)  # horizontal texture
    grain = np.append(grain, grain[-1])
    # only where the background above is uniform (sky, fog), not a textured mountain face
    flat = (np.ptp(ref, axis=0) <= tol) & (grain <= texture * np.abs(step) + 1.0) & (step < 0)
    above = np.stack([(raw[k - j, cols] - a) * np.sign(step) > tol for j in range(1, walk_px + 1)])
    up = np.cumprod(above, axis=0).sum(axis=0) * flat
    down = ((raw[k, cols] - a) * np.sign(step) <= tol) & (up == 0) & flat
    return down.astype(np.int64) - up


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

    Returns
    -------
    HorizonResult ``.rows`` (W,), ``.mask`` (H, W) bool (never empty), ``.degraded``, ``.candidates``.

    Raises
    ------
    ValueError : empty image, wrong dtype or shape, unknown mode.
    """
    image = check_image(image, caller="extract_horizon")
    if mode not in MODES:
        raise ValueError(f"extract_horizon: mode must be one of {MODES}, got {mode!r}")
    h_full, w_full = image.shape[:2]
    gray_full = to_gray(image)
    if work_width_px is None:
        work_width_px = 160 if mode == "sky" else 240
    scale = min(1.0, work_width_px / w_full) if w_full > work_width_px else 1.0
    if scale < 1.0:
        w, h = max(1, int(round(w_full * scale))), max(1, int(round(h_full * scale)))
        gray = cv2.resize(gray_full, (w, h), interpolation=cv2.INTER_AREA)
    else:
        w, h, gray = w_full, h_full, gray_full
    sx, sy = w / w_full, h / h_full
    if enhance and min(h, w) >= 8:
        gray = clahe(gray, clip_limit=2.0, tiles=(4, 4))
    sky = mode == "sky"
    if sky:
        gray = np.ascontiguousarray(gray[::-1])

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
    seed_mask = seed_region_mask(h, w)
    stats = seed_statistics(gray, seed_mask)
    # Step 2: candidate segments.
    if min(h, w) >= 8:
        segments = _candidate_segments(
            gray, min_length_px=max(3.0, min_length_frac * w), rdp_epsilon_px=rdp_epsilon_px,
            max_slope=max_slope, canny_percentile=canny_percentile, blur_sigma_px=blur_sigma_px,
        )
    else:
        segments = np.zeros((0, 4))
    # Step 3: weights.
    sub = gray[::2, ::2]
    lo, hi = np.percentile(sub, [1.0, 99.0]) if sub.size else (0.0, 0.0)
    alpha = 1.0 / (np.sqrt(3.0) * max(float(hi - lo), 8.0))
    weights = candidate_weights(
        gray, segments, seed_stats=stats, predicted_rows=pred, sigma_dist_px=max(sigma_dist_frac * h, 1.0),
        band_px=max(2, int(round(band_frac * h))), alpha=alpha,
        dist_tail=dist_tail, sigma_tail_px=sigma_tail_frac * h,
    )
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
        if refine_px is None:
            refine_px = int(np.ceil(2.5 / min(sx, sy))) + 2
        if refine_px > 0:
            rows = refine_rows(gray_full, np.clip(rows, 0.0, h_full - 1.0), radius_px=refine_px)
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
    rows = np.clip(rows, 0.0, h_full - 1.0)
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
