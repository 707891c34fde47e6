"""Region-of-interest baselines against which HL is measured (thesis 3.1.1-3.1.3, Figure 24, Table 2).

All segmenters meet one :class:`Segmenter` protocol: ``segment(image, *, camera=None, pose=None)``
returns a new (H, W) bool mask, True for the region of interest (ground in ``mode="ground"``,
not-sky in ``mode="sky"``). The seed-based methods (AHT-S, RG, SRM) put their trapezoidal seed region
at the bottom of the image in ground mode; in sky mode they run on the vertically flipped image, so the
seed lies in the sky, and return the complement of the grown sky region (the same rule HL uses).

- :class:`AdaptiveHistogramThreshold` (AHT, EREA): the largest peak of the whole-image histogram and
  its boundaries give the threshold band (3.1.1).
- :class:`SeedHistogramThreshold` (AHT-S): the same on the seed region's histogram only.
- :class:`RegionGrowing` (RG, eq 2): pixels within 2 sigma of the seed's mean intensity and gradient,
  connected to the seed region.
- :class:`StatisticalRegionMerging` (SRM, Nock & Nielsen 2004) with the eq 3 pair ordering (pairs of
  4-neighbours sorted by the directional derivative).
- :class:`GaussianMixtureSegmenter` (GMM, eqs 4-10 features, one scikit-learn ``GaussianMixture`` per
  class, trained on labelled frames that the caller draws from *other* sites).
- :class:`HorizonSegmenter`: HL (:func:`arcticnav.vision.horizon.extract_horizon`) behind the same protocol.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import cv2
import numba
import numpy as np
from numpy.typing import NDArray
from sklearn.mixture import GaussianMixture

from arcticnav.types import CameraModel, Pose
from arcticnav.vision.enhance import to_gray
from arcticnav.vision.horizon import MODES, extract_horizon, seed_region_mask

__all__ = [
    "AdaptiveHistogramThreshold",
    "GaussianMixtureSegmenter",
    "HorizonSegmenter",
    "RegionGrowing",
    "SeedHistogramThreshold",
    "Segmenter",
    "StatisticalRegionMerging",
    "gmm_features",
    "make_segmenters",
]


@runtime_checkable
class Segmenter(Protocol):
    """A region-of-interest segmenter: image in, (H, W) bool mask out (True = ground / not sky)."""

    name: str
    mode: str

    def segment(
        self, image: NDArray[np.uint8], *, camera: CameraModel | None = None, pose: Pose | None = None
    ) -> NDArray[np.bool_]: ...


def _gray(image: NDArray, who: str) -> NDArray[np.uint8]:
    image = np.asarray(image)
    if image.size == 0:
        raise ValueError(f"{who}: expected a non-empty (H, W) or (H, W, 3) uint8 image, got an empty array")
    if image.dtype != np.uint8:
        raise ValueError(f"{who}: expected a uint8 image, got dtype {image.dtype}")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
        raise ValueError(f"{who}: expected a (H, W) or (H, W, 3) uint8 image, got shape {image.shape}")
    return to_gray(image)


def _check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return mode


def _peak_band(hist: NDArray[np.float64], *, drop: float) -> tuple[int, int]:
    """Boundaries of the largest histogram peak: walk down from it until the count falls below
    ``drop`` x peak (the adaptive thresholds of 3.1.1)."""
    smooth = np.convolve(hist, np.ones(5) / 5.0, mode="same")
    peak = int(np.argmax(smooth))
    level = drop * smooth[peak]
    below = np.flatnonzero(smooth[:peak] < level)
    above = np.flatnonzero(smooth[peak + 1 :] < level)
    lo = int(below[-1] + 1) if len(below) else 0
    hi = int(peak + 1 + above[0] - 1) if len(above) else 255
    return lo, hi


def _oriented(gray: NDArray[np.uint8], mode: str) -> NDArray[np.uint8]:
    return np.ascontiguousarray(gray[::-1]) if mode == "sky" else gray


def _result(region: NDArray[np.bool_], mode: str) -> NDArray[np.bool_]:
    """Grown region in oriented coordinates -> ROI mask in image coordinates."""
    return ~region[::-1].copy() if mode == "sky" else region


@dataclass(frozen=True)
class AdaptiveHistogramThreshold:
    """AHT (thesis 3.1.1): threshold band around the largest peak of the whole-image histogram.

    In sky mode the peak band is taken to be sky and the mask is its complement.
    """

    mode: str = "ground"
    drop: float = 0.05
    name: str = "AHT"

    def segment(self, image: NDArray[np.uint8], *, camera: CameraModel | None = None,
                pose: Pose | None = None) -> NDArray[np.bool_]:
        gray = _gray(image, self.name)
        _check_mode(self.mode)
        lo, hi = _peak_band(np.bincount(gray.ravel(), minlength=256).astype(np.float64), drop=self.drop)
        band = (gray >= lo) & (gray <= hi)
        return ~band if self.mode == "sky" else band


@dataclass(frozen=True)
class SeedHistogramThreshold:
    """AHT-S (thesis 3.1.1): the AHT band computed on the trapezoidal seed region only."""

    mode: str = "ground"
    drop: float = 0.05
    name: str = "AHT-S"

    def segment(self, image: NDArray[np.uint8], *, camera: CameraModel | None = None,
                pose: Pose | None = None) -> NDArray[np.bool_]:
        gray = _oriented(_gray(image, self.name), _check_mode(self.mode))
        seed = seed_region_mask(*gray.shape)
        lo, hi = _peak_band(np.bincount(gray[seed], minlength=256).astype(np.float64), drop=self.drop)
        return _result((gray >= lo) & (gray <= hi), self.mode)


@dataclass(frozen=True)
class RegionGrowing:
    """RG (thesis 3.1.2, eq 2): grow the seed region through pixels whose intensity and gradient
    magnitude lie within ``k_sigma`` standard deviations of the seed's means (4-connected).

    Growing through a test that depends only on the pixel is the connected component of the passing
    pixels that touches the seed; that is how it is computed (one labelling pass, O(n)).
    """

    mode: str = "ground"
    k_sigma: float = 2.0
    name: str = "RG"

    def segment(self, image: NDArray[np.uint8], *, camera: CameraModel | None = None,
                pose: Pose | None = None) -> NDArray[np.bool_]:
        gray = _oriented(_gray(image, self.name), _check_mode(self.mode))
        g = cv2.magnitude(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
        seed = seed_region_mask(*gray.shape)
        i = gray.astype(np.float32)
        mu_i, sd_i = float(i[seed].mean()), float(i[seed].std())
        mu_g, sd_g = float(g[seed].mean()), float(g[seed].std())
        k = self.k_sigma
        ok = (np.abs(i - mu_i) <= k * sd_i + 0.5) & (np.abs(g - mu_g) <= k * sd_g + 1e-3)
        ok |= seed
        _, labels = cv2.connectedComponents(ok.astype(np.uint8), connectivity=4)
        keep = np.unique(labels[seed & ok])
        keep = keep[keep > 0]
        return _result(np.isin(labels, keep), self.mode)


@numba.njit(cache=True)
def _srm_merge(values: NDArray, order: NDArray, a_idx: NDArray, b_idx: NDArray, n: int, q: float,
               g: float, log_term: float) -> NDArray:
    """Union-find merging in the given pair order with the Nock-Nielsen predicate."""
    parent = np.arange(n)
    size = np.ones(n)
    total = values.astype(np.float64).copy()
    for k in order:
        a, b = a_idx[k], b_idx[k]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a == b:
            continue
        ba = g * g * log_term / (2.0 * q * size[a])
        bb = g * g * log_term / (2.0 * q * size[b])
        if abs(total[a] / size[a] - total[b] / size[b]) <= np.sqrt(ba + bb):
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
            total[a] += total[b]
    for i in range(n):
        r = i
        while parent[r] != r:
            r = parent[r]
        parent[i] = r
    return parent


@dataclass(frozen=True)
class StatisticalRegionMerging:
    """SRM (Nock & Nielsen 2004) on intensity with the eq 3 ordering.

    The 2n 4-neighbour pairs are sorted by the directional derivative (``dI/dx`` for horizontal pairs,
    ``dI/dy`` for vertical ones; eq 3) and merged in that order when
    ``|mean(R1) - mean(R2)| <= sqrt(b(R1)^2 + b(R2)^2)``, ``b(R)^2 = g^2 ln(1/delta) / (2 Q |R|)``,
    ``delta = 1 / (6 n^2)``, ``g = 256``. ``q`` (Q) is the one tuning parameter: larger, more regions;
    Q = 1 was chosen on a 10-frame development render per site (Q = 2-32 over-segments snow grain).
    The region of interest is the region holding most of the seed region.
    """

    mode: str = "ground"
    q: float = 1.0
    name: str = "SRM"

    def segment(self, image: NDArray[np.uint8], *, camera: CameraModel | None = None,
                pose: Pose | None = None) -> NDArray[np.bool_]:
        gray = _oriented(_gray(image, self.name), _check_mode(self.mode))
        h, w = gray.shape
        n = h * w
        idx = np.arange(n).reshape(h, w)
        v = gray.astype(np.float64)
        ca, cb = idx[:, :-1].ravel(), idx[:, 1:].ravel()
        ra, rb = idx[:-1, :].ravel(), idx[1:, :].ravel()
        cost = np.concatenate([np.abs(v[:, 1:] - v[:, :-1]).ravel(), np.abs(v[1:, :] - v[:-1, :]).ravel()])
        a_idx, b_idx = np.concatenate([ca, ra]), np.concatenate([cb, rb])
        order = np.argsort(cost, kind="stable")
        log_term = np.log(6.0 * float(n) * float(n))
        labels = _srm_merge(gray.ravel(), order, a_idx, b_idx, n, self.q, 256.0, log_term).reshape(h, w)
        seed = seed_region_mask(h, w)
        best = np.bincount(labels[seed]).argmax()
        return _result(labels == best, self.mode)


def gmm_features(gray: NDArray[np.uint8], *, window_px: int = 7, bins: int = 16) -> NDArray[np.float32]:
    """Per-pixel texture features of thesis eqs 4-10 over a square window ``R``.

    Returns
    -------
    (H, W, 7) float32: intensity (eq 4), mean (5), standard deviation (6), third moment (7, scaled by
    1/255^2), smoothness ``1 - 1 / (1 + sigma^2)`` with sigma on a 0-1 scale (8), uniformity (9) and
    entropy (10) of the window's ``bins``-bin histogram. Intensities on a 0-1 scale.
    """
    i = gray.astype(np.float32) / 255.0
    k = (window_px, window_px)
    mean = cv2.blur(i, k)
    m2 = cv2.blur(i * i, k)
    m3 = cv2.blur(i * i * i, k)
    var = np.maximum(m2 - mean * mean, 0.0)
    third = m3 - 3.0 * mean * m2 + 2.0 * mean ** 3
    smooth = 1.0 - 1.0 / (1.0 + var)
    q = np.minimum((gray.astype(np.int32) * bins) >> 8, bins - 1)
    uniformity = np.zeros_like(i)
    entropy = np.zeros_like(i)
    for b in range(bins):
        p = cv2.blur((q == b).astype(np.float32), k)
        uniformity += p * p
        entropy -= p * np.log(np.maximum(p, 1e-12))
    return np.stack([i, mean, np.sqrt(var), third * 10.0, smooth * 10.0, uniformity, entropy], axis=-1)


@dataclass
class GaussianMixtureSegmenter:
    """GMM (thesis 3.1.3): two Gaussian mixtures over the eqs 4-10 features, one for the region of
    interest and one for the rest; each pixel takes the class of higher likelihood.

    Call :meth:`fit` on labelled frames (of other sites than those it will be judged on) first.
    """

    mode: str = "ground"
    n_components: int = 4
    samples_per_class: int = 20000
    name: str = "GMM"
    models: tuple[GaussianMixture, GaussianMixture] | None = field(default=None, repr=False)

    def fit(self, images: list[NDArray[np.uint8]], masks: list[NDArray[np.bool_]], *,
            rng: np.random.Generator) -> GaussianMixtureSegmenter:
        """Train on ``images`` with ROI ``masks`` ((H, W) bool, True = ground / not sky); returns self."""
        if len(images) == 0 or len(images) != len(masks):
            raise ValueError(f"GMM.fit: expected as many masks as images (>= 1), got {len(images)} and {len(masks)}")
        pos, neg = [], []
        for image, mask in zip(images, masks):
            f = gmm_features(_gray(image, self.name)).reshape(-1, 7)
            m = np.asarray(mask, dtype=bool).ravel()
            pos.append(f[m])
            neg.append(f[~m])
        models = []
        for data in (np.vstack(pos), np.vstack(neg)):
            if len(data) < self.n_components:
                raise ValueError("GMM.fit: a class has fewer labelled pixels than mixture components")
            pick = rng.choice(len(data), size=min(self.samples_per_class, len(data)), replace=False)
            gm = GaussianMixture(self.n_components, covariance_type="full", reg_covar=1e-4,
                                 random_state=int(rng.integers(2**31 - 1)))
            models.append(gm.fit(data[pick]))
        self.models = (models[0], models[1])
        return self

    def segment(self, image: NDArray[np.uint8], *, camera: CameraModel | None = None,
                pose: Pose | None = None) -> NDArray[np.bool_]:
        gray = _gray(image, self.name)
        if self.models is None:
            raise ValueError("GMM: not trained; call fit(images, masks, rng=...) first")
        f = gmm_features(gray).reshape(-1, 7)
        roi = self.models[0].score_samples(f) >= self.models[1].score_samples(f)
        return roi.reshape(gray.shape)


@dataclass(frozen=True)
class HorizonSegmenter:
    """HL behind the :class:`Segmenter` protocol: ``extract_horizon(...).mask``."""

    mode: str = "ground"
    name: str = "HL"
    options: dict = field(default_factory=dict)

    def segment(self, image: NDArray[np.uint8], *, camera: CameraModel | None = None,
                pose: Pose | None = None) -> NDArray[np.bool_]:
        return extract_horizon(image, mode=self.mode, camera=camera, pose=pose, **self.options).mask


def make_segmenters(mode: str = "ground") -> dict[str, Segmenter]:
    """HL and the untrained-or-trainable baselines in the order of thesis Figure 24 (GMM untrained)."""
    _check_mode(mode)
    return {
        "AHT": AdaptiveHistogramThreshold(mode=mode),
        "AHT-S": SeedHistogramThreshold(mode=mode),
        "RG": RegionGrowing(mode=mode),
        "SRM": StatisticalRegionMerging(mode=mode),
        "GMM": GaussianMixtureSegmenter(mode=mode),
        "HL": HorizonSegmenter(mode=mode),
    }
