"""Glacial image features: detection, descriptor matching, essential-matrix consistency (thesis 4.2).

Snow offers few strong gradients, so standard keypoint detectors find almost nothing on the raw
foreground (thesis Figure 39). Contrast-limited adaptive histogram equalisation (CLAHE, 4.2.1, the same
enhancement the slope estimator uses) boosts the foreground texture first; features are then
restricted to the ground region below the horizon (3.1), described, matched between consecutive
frames, and checked for consistency with an essential matrix estimated by RANSAC (Table 4, Table 5).

Detectors behind one interface (:data:`DETECTORS`):

* ``sift`` -- SIFT (difference of Gaussians), 128-float descriptor, L2;
* ``orb`` -- ORB (oriented FAST + rotated BRIEF), 32-byte binary descriptor, Hamming;
* ``akaze`` -- AKAZE (nonlinear scale space), 61-byte MLDB binary descriptor, Hamming;
* ``brisk`` -- BRISK (AGAST in scale space), 64-byte binary descriptor, Hamming;
* ``gftt`` -- Shi-Tomasi "good features to track" corners; ``harris`` -- Harris corners;
* ``mser`` -- maximally stable extremal regions (keypoint = region centre, size = region diameter).

GFTT, Harris and MSER have no descriptor of their own. Corners are described by ORB's rotated-BRIEF
descriptor computed upright (angle 0: the rover is upright and consecutive views barely rotate; a
32-byte binary string, Hamming): it costs ~1 ms per frame, where the SIFT descriptor the thesis used
(4.2.2) needs SIFT's whole scale space and so takes away the one advantage of a corner detector
(measured on the simulated sites: SIFT-described corners gave more inliers but ~20x the time, see
docs/features.md). MSER regions, whose sizes vary, are described by the SIFT descriptor (L2) at the
region's equivalent diameter, upright.
SURF, the thesis's final choice, is patented and absent from the PyPI OpenCV wheels; SIFT and AKAZE
are the free scale-space detectors closest to it.

Budget (:class:`FeatureConfig`): at most ``max_features`` per frame at distinct image locations,
optionally above a response floor ``min_response_frac`` (x the frame's strongest response). Without a
``grid`` the strongest features of the whole frame are kept; on snow these are the near-field grain
low in the image. With ``grid=(cols, rows)`` the frame is cut into cells and each keeps its strongest
features up to an equal share of the budget, the share a sparse cell (sky) cannot use going to the
others (:func:`bucket_quotas`, water filling), so that the far field near the horizon, which
constrains heading, gets features too. Detectors that cap their own output (GFTT, Harris, ORB,
AKAZE) then detect ``8 x max_features`` candidates first; the grid can only choose among what the
detector finds, so a thresholded detector still finds nothing in a cell below its threshold.

Everything here is pure: arrays in, new arrays out, no I/O. The OpenCV detector objects are created
per call (cheap) so that no state is shared between calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from arcticnav.config import FeatureConfig
from arcticnav.types import CameraModel
from arcticnav.vision.enhance import check_image, clahe, to_gray

__all__ = [
    "DETECTORS",
    "Features",
    "bucket_quotas",
    "descriptor_spec",
    "detect_features",
    "essential_inliers",
    "match_features",
]

DETECTORS: tuple[str, ...] = ("gftt", "harris", "sift", "orb", "akaze", "brisk", "mser")
_MIN_ESSENTIAL_POINTS = 5  # the five-point algorithm's minimum
_RANSAC_ATTEMPTS = 3
_ORB_BORDER_PX = 31  # ORB's compute drops keypoints closer than its edgeThreshold (default 31 px) to the border
_GRID_CANDIDATES = 8  # with a grid, detectors with a budget of their own find this many x max_features first
_CORNER_QUALITY = 0.01  # GFTT quality level (fraction of the strongest corner) when none is configured


@dataclass(frozen=True)
class Features:
    """Keypoints of one image and their descriptors.

    Attributes
    ----------
    points_px : (N, 2) float64 pixel coordinates ``(u, v)``: u = column, v = row (OpenCV keypoint order).
    descriptors : (N, D) uint8 (binary, compared by Hamming distance) or float32 (compared by L2).
    norm : ``cv2.NORM_HAMMING`` or ``cv2.NORM_L2``, how to compare ``descriptors``.
    """

    points_px: NDArray[np.float64]
    descriptors: NDArray
    norm: int

    def __post_init__(self) -> None:
        points = np.asarray(self.points_px, dtype=np.float64).reshape(-1, 2)
        desc = np.asarray(self.descriptors)
        if desc.ndim != 2 or desc.shape[0] != points.shape[0]:
            raise ValueError(
                f"Features: expected (N, D) descriptors for N={points.shape[0]} points, got shape {desc.shape}"
            )
        if self.norm not in (cv2.NORM_HAMMING, cv2.NORM_L2):
            raise ValueError(f"Features: norm must be cv2.NORM_HAMMING or cv2.NORM_L2, got {self.norm}")
        expected = np.uint8 if self.norm == cv2.NORM_HAMMING else np.float32
        if desc.dtype != expected:
            raise ValueError(f"Features: norm {self.norm} needs {np.dtype(expected)} descriptors, got {desc.dtype}")
        object.__setattr__(self, "points_px", points)
        object.__setattr__(self, "descriptors", desc)

    def __len__(self) -> int:
        return int(self.points_px.shape[0])

    def subset(self, index: NDArray) -> Features:
        """The features selected by ``index`` (integer indices or a boolean mask), as new arrays."""
        index = np.asarray(index)
        return Features(self.points_px[index].copy(), self.descriptors[index].copy(), self.norm)


def descriptor_spec(detector: str) -> tuple[int, int, type]:
    """``(norm, width, dtype)`` of the descriptors ``detector`` produces (width in elements).

    Raises ValueError for an unknown detector name.
    """
    if detector not in DETECTORS:
        raise ValueError(f"unknown detector {detector!r}; expected one of {', '.join(DETECTORS)}")
    return {
        "gftt": (cv2.NORM_HAMMING, 32, np.uint8),
        "harris": (cv2.NORM_HAMMING, 32, np.uint8),
        "orb": (cv2.NORM_HAMMING, 32, np.uint8),
        "akaze": (cv2.NORM_HAMMING, 61, np.uint8),
        "brisk": (cv2.NORM_HAMMING, 64, np.uint8),
    }.get(detector, (cv2.NORM_L2, 128, np.float32))


def _contrib_factory(name: str):
    """``cv2.<name>`` or, in the OpenCV 5 contrib wheels, ``cv2.xfeatures2d.<name>``."""
    factory = getattr(cv2, name, None)
    if factory is None:
        factory = getattr(getattr(cv2, "xfeatures2d", None), name, None)
    if factory is None:
        raise ValueError(f"this OpenCV build ({cv2.__version__}) has no {name}")
    return factory


def _keep_strongest(keypoints: list, count: int) -> list:
    """At most ``count`` keypoints at distinct locations, strongest response first.

    SIFT returns one keypoint per dominant orientation, often two or three at one location; one
    landmark per image location is what matching and SLAM want, so only the strongest is kept.
    """
    if not keypoints:
        return []
    order = np.argsort([-kp.response for kp in keypoints], kind="stable")
    kept, seen = [], set()
    for i in order:
        key = (round(keypoints[i].pt[0], 2), round(keypoints[i].pt[1], 2))
        if key in seen:
            continue
        seen.add(key)
        kept.append(keypoints[i])
        if len(kept) == count:
            break
    return kept


def _response_floor(keypoints: list, frac: float | None) -> list:
    """The keypoints whose response is at least ``frac`` x the strongest one (all for ``frac=None``)."""
    if frac is None or not keypoints:
        return keypoints
    floor = frac * max(kp.response for kp in keypoints)
    return [kp for kp in keypoints if kp.response >= floor]


def bucket_quotas(counts: NDArray[np.intp], budget: int) -> NDArray[np.intp]:
    """How many features each grid cell keeps: an equal share, the unused share of sparse cells
    going to the others (water filling).

    Parameters
    ----------
    counts : (C,) candidates available per cell.
    budget : total number of features to keep.

    Returns
    -------
    (C,) quotas ``k_c = min(counts_c, q)`` at the largest level ``q`` with ``sum(k) <= budget``
    (``counts`` itself when it fits the budget). The rest of the budget, fewer than the number of cells
    with more than ``q`` candidates, is for the caller to hand out (:func:`_bucket` gives it to the
    strongest next candidates).

    Raises
    ------
    ValueError : negative counts or budget.
    """
    counts = np.asarray(counts, dtype=np.intp)
    if counts.ndim != 1 or (counts < 0).any() or budget < 0:
        raise ValueError(f"bucket_quotas: expected (C,) non-negative counts and budget >= 0, got {counts}, {budget}")
    if counts.sum() <= budget:
        return counts.copy()
    lo, hi = 0, int(counts.max())  # sum(min(counts, lo)) <= budget < sum(min(counts, hi))
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if np.minimum(counts, mid).sum() <= budget:
            lo = mid
        else:
            hi = mid
    return np.minimum(counts, lo)


def _bucket(keypoints: list, count: int, grid: tuple[int, int], shape: tuple[int, int]) -> list:
    """At most ``count`` of ``keypoints`` (sorted strongest first) spread over a ``grid`` of cells.

    Each cell keeps its strongest keypoints up to its quota (:func:`bucket_quotas`); the budget left
    after the level quotas goes to the strongest next keypoints of the cells that have more. The result
    is ordered round-robin over the cells: every cell's strongest keypoint (strongest cell first), then
    every cell's second, and so on, so that any prefix of it (a consumer that takes the first k, as the
    SLAM filter does for new landmarks) is spread over the image too.
    """
    cols, rows = grid
    height, width = shape
    cell_of = [
        min(int(kp.pt[1] * rows / height), rows - 1) * cols + min(int(kp.pt[0] * cols / width), cols - 1)
        for kp in keypoints
    ]
    cells: list[list[int]] = [[] for _ in range(cols * rows)]
    for i, c in enumerate(cell_of):
        cells[c].append(i)  # keypoints come strongest first, so each cell's list is too
    counts = np.array([len(c) for c in cells], dtype=np.intp)
    quotas = bucket_quotas(counts, count)
    rest = count - int(quotas.sum())
    if rest > 0:
        nxt = [c for c in range(len(cells)) if counts[c] > quotas[c]]
        nxt.sort(key=lambda c: -keypoints[cells[c][quotas[c]]].response)
        quotas[nxt[:rest]] += 1
    rank = {i: r for c, q in zip(cells, quotas) for r, i in enumerate(c[:q])}
    kept = sorted(rank, key=lambda i: (rank[i], -keypoints[i].response, i))
    return [keypoints[i] for i in kept]


def _select(keypoints: list, config: FeatureConfig, shape: tuple[int, int]) -> list:
    """The budget of ``config`` applied to detected keypoints: distinct locations, the response
    floor, then the strongest overall or, with ``config.grid``, spread over the grid cells."""
    n = config.max_features
    distinct = _keep_strongest(keypoints, len(keypoints))
    if config.detector not in ("gftt", "harris"):  # the corners' floor is their quality level
        distinct = _response_floor(distinct, config.min_response_frac)
    if config.grid is None:
        return distinct[:n]
    return _bucket(distinct, n, config.grid, shape)


def _mser_keypoints(gray: NDArray[np.uint8], mask_u8: NDArray[np.uint8] | None) -> list:
    """MSER regions as keypoints at their centroid with size = equivalent-circle diameter."""
    regions, _ = cv2.MSER_create().detectRegions(gray)
    keypoints = []
    for region in regions:
        centre = region.mean(axis=0)
        u, v = float(centre[0]), float(centre[1])
        row, col = round(v), round(u)
        if mask_u8 is not None and not mask_u8[row, col]:
            continue
        size = 2.0 * np.sqrt(len(region) / np.pi)
        # larger regions are more stable across thresholds: use the area as the response
        keypoints.append(cv2.KeyPoint(u, v, max(size, 4.0), 0.0, float(len(region))))
    return keypoints


def _detect_and_describe(
    gray: NDArray[np.uint8], mask_u8: NDArray[np.uint8] | None, config: FeatureConfig
) -> tuple[list, NDArray | None]:
    """Keypoints and descriptors of ``config.detector`` (OpenCV types)."""
    n = config.max_features
    budget = n if config.grid is None else _GRID_CANDIDATES * n  # a grid buckets a generous candidate set
    name = config.detector
    if name in ("sift", "orb", "akaze", "brisk"):
        if name == "sift":
            algo = cv2.SIFT_create()  # all keypoints: the budget is applied after removing duplicates
        elif name == "orb":
            algo = cv2.ORB_create(nfeatures=budget)
        elif name == "akaze":
            algo = _contrib_factory("AKAZE_create")(max_points=budget)
        else:
            algo = _contrib_factory("BRISK_create")()
        keypoints = _select(algo.detect(gray, mask_u8), config, gray.shape)
        if not keypoints:
            return [], None
        return algo.compute(gray, keypoints)
    if name in ("gftt", "harris"):
        # ORB's compute drops keypoints within edgeThreshold = 31 px of the border (its patch needs 22 px):
        # detect only where it describes, so that the budget is filled
        usable = np.zeros(gray.shape, np.uint8)
        usable[_ORB_BORDER_PX:-_ORB_BORDER_PX, _ORB_BORDER_PX:-_ORB_BORDER_PX] = 255
        mask_u8 = usable if mask_u8 is None else np.minimum(mask_u8, usable)
        quality = _CORNER_QUALITY if config.min_response_frac is None else config.min_response_frac
        detector = cv2.GFTTDetector_create(
            maxCorners=budget, qualityLevel=quality, minDistance=3.0, blockSize=3, useHarrisDetector=name == "harris"
        )
        keypoints = _select([
            cv2.KeyPoint(kp.pt[0], kp.pt[1], kp.size, 0.0, kp.response) for kp in detector.detect(gray, mask_u8)
        ], config, gray.shape)
        if not keypoints:
            return [], None
        return cv2.ORB_create().compute(gray, keypoints)  # upright rBRIEF (angle 0), 31 px patch
    keypoints = _select(_mser_keypoints(gray, mask_u8), config, gray.shape)  # mser
    if not keypoints:
        return [], None
    return cv2.SIFT_create().compute(gray, keypoints)


def detect_features(
    image: NDArray[np.uint8], config: FeatureConfig, mask: NDArray[np.bool_] | None = None
) -> Features:
    """Detect and describe features of one image (thesis 4.2.1-4.2.2).

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB or (H, W) uint8 grey.
    config : detector name, feature budget (``max_features``, optional ``grid`` buckets and
        ``min_response_frac`` floor, see the module docstring) and CLAHE settings. With ``config.clahe`` the grey image is
        CLAHE-enhanced first (clip ``clahe_clip_limit``, ``clahe_tiles`` x ``clahe_tiles`` tiles); pass
        ``clahe=False`` for an image that is already enhanced (the slope stage computes the same one).
    mask : optional (H, W) bool, True where features may lie (the ground below the horizon).

    Returns
    -------
    :class:`Features` with at most ``config.max_features`` points at distinct locations (strongest
    first for detectors that rank them; with a grid, round-robin over the cells, each cell strongest first; of several SIFT orientations at one point only the strongest). An image without texture (black, white) gives N = 0 with the detector's descriptor width.

    Raises
    ------
    ValueError : bad image dtype or shape, or a mask whose shape differs from the image's.
    """
    image = check_image(image, caller="detect_features")
    gray = to_gray(image)
    mask_u8 = None
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != gray.shape:
            raise ValueError(f"detect_features: expected a {gray.shape} mask, got shape {mask.shape}")
        if mask.dtype != np.bool_:
            raise ValueError(f"detect_features: expected a bool mask, got dtype {mask.dtype}")
        mask_u8 = mask.astype(np.uint8) * 255
    if config.clahe:
        gray = clahe(gray, clip_limit=config.clahe_clip_limit, tiles=(config.clahe_tiles, config.clahe_tiles))
    norm, width, dtype = descriptor_spec(config.detector)
    if mask_u8 is not None and not mask_u8.any():
        keypoints, descriptors = [], None
    else:
        keypoints, descriptors = _detect_and_describe(gray, mask_u8, config)
    if not keypoints or descriptors is None:
        return Features(np.empty((0, 2)), np.empty((0, width), dtype=dtype), norm)
    points = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(-1, 2)
    return Features(points, np.ascontiguousarray(descriptors, dtype=dtype), norm)


def match_features(a: Features, b: Features, *, ratio: float = 0.8, mutual: bool = False) -> NDArray[np.intp]:
    """Match descriptors of ``a`` to ``b`` by nearest neighbour with Lowe's ratio test.

    A feature ``i`` of ``a`` matches its nearest neighbour ``j`` in ``b`` when
    ``d(i, j) < ratio * d(i, j2)`` (``j2`` the second nearest; with a single candidate in ``b`` the
    test passes). ``ratio=1`` disables the test (plain least-distance matching, as in thesis 4.2.1).
    With ``mutual`` the pair must also be mutual: ``i`` is the nearest neighbour of ``j`` in ``a``.

    Returns
    -------
    (M, 2) intp index pairs ``(i, j)`` into ``a`` and ``b``, sorted by ``i``; (0, 2) when either is empty.

    Raises
    ------
    ValueError : a ratio outside (0, 1], or descriptors of a different norm or width.
    """
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    if a.norm != b.norm:
        raise ValueError(f"cannot match features of norm {a.norm} with norm {b.norm}")
    if a.descriptors.shape[1] != b.descriptors.shape[1]:
        raise ValueError(
            f"descriptor widths differ: {a.descriptors.shape[1]} vs {b.descriptors.shape[1]}"
        )
    empty = np.empty((0, 2), dtype=np.intp)
    if len(a) == 0 or len(b) == 0:
        return empty
    matcher = cv2.BFMatcher(a.norm, crossCheck=False)
    pairs = []
    for candidates in matcher.knnMatch(a.descriptors, b.descriptors, k=min(2, len(b))):
        if not candidates:
            continue
        best = candidates[0]
        if len(candidates) > 1 and ratio < 1.0 and not best.distance < ratio * candidates[1].distance:
            continue
        pairs.append((best.queryIdx, best.trainIdx))
    if not pairs:
        return empty
    result = np.array(pairs, dtype=np.intp)
    if mutual:
        back = matcher.match(b.descriptors, a.descriptors)
        nearest_in_a = np.full(len(b), -1, dtype=np.intp)
        for m in back:
            nearest_in_a[m.queryIdx] = m.trainIdx
        result = result[nearest_in_a[result[:, 1]] == result[:, 0]]
    return result[np.argsort(result[:, 0], kind="stable")]


def essential_inliers(
    points_a: NDArray, points_b: NDArray, camera: CameraModel, *, threshold_px: float = 1.0
) -> NDArray[np.bool_]:
    """Which matched points agree with one essential matrix (RANSAC, ``cv2.findEssentialMat``).

    Parameters
    ----------
    points_a, points_b : (M, 2) pixel ``(u, v)`` of matched features in the first and second image.
    camera : intrinsics shared by both images (no distortion).
    threshold_px : largest point-to-epipolar-line distance of an inlier [px].

    Returns
    -------
    (M,) bool, True for matches consistent with the best essential matrix (thesis Table 4 "inliers");
    all False when M < 5 or no essential matrix was found (degenerate configurations).

    Raises
    ------
    ValueError : shapes other than two equal (M, 2) arrays, non-finite points, non-positive threshold.
    """
    pa = np.asarray(points_a, dtype=np.float64)
    pb = np.asarray(points_b, dtype=np.float64)
    if pa.ndim != 2 or pa.shape[1] != 2 or pa.shape != pb.shape:
        raise ValueError(f"essential_inliers: expected two (M, 2) arrays, got {pa.shape} and {pb.shape}")
    if not (np.isfinite(pa).all() and np.isfinite(pb).all()):
        raise ValueError("essential_inliers: points must be finite")
    if not np.isfinite(threshold_px) or threshold_px <= 0:
        raise ValueError(f"essential_inliers: threshold_px must be positive, got {threshold_px}")
    inliers = np.zeros(pa.shape[0], dtype=bool)
    if pa.shape[0] < _MIN_ESSENTIAL_POINTS:
        return inliers
    # A degenerate five-point sample can make OpenCV's polynomial solver assert; RANSAC's sampling is
    # deterministic, so retry on a reordered copy of the points (other samples), then give up.
    m = pa.shape[0]
    for attempt in range(_RANSAC_ATTEMPTS):
        order = np.roll(np.arange(m), attempt * (m // _RANSAC_ATTEMPTS))[:: 1 if attempt % 2 == 0 else -1]
        try:
            essential, mask = cv2.findEssentialMat(
                pa[order], pb[order], camera.matrix, method=cv2.RANSAC, prob=0.999, threshold=float(threshold_px)
            )
        except cv2.error:
            continue
        if essential is None or mask is None:
            return inliers
        inliers[order] = mask.reshape(-1).astype(bool)
        return inliers
    return inliers
