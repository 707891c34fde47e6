"""Contrast enhancement: contrast-limited adaptive histogram equalization (thesis 3.2.1, eqs 17-20).

Glacier images crowd almost every pixel into a few near-white grey levels. Histogram equalization
(eq 18) maps intensity ``i`` through the cumulative histogram, which gives the most output contrast
(eq 17: ``C(i) = f(i) - f(i-1)``) to the most common levels; CLAHE does this per contextual region
(``tiles``) and clips each region's histogram at ``C_max`` (eq 19) before integrating it (eq 20), which
bounds the slope of the mapping and so the amplification of noise. OpenCV's ``cv2.createCLAHE``
implements exactly this (with bilinear blending between tile mappings); this module validates input
and handles colour.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["check_image", "clahe", "to_gray"]


def check_image(image: NDArray, *, caller: str = "") -> NDArray:
    """Validate a (H, W), (H, W, 1) or (H, W, 3) uint8 image; (H, W, 1) comes back as (H, W).

    ``caller`` prefixes the ValueError message (``"extract_horizon: expected ..."``).
    """
    prefix = f"{caller}: " if caller else ""
    image = np.asarray(image)
    if image.size == 0:
        raise ValueError(f"{prefix}expected a non-empty (H, W) or (H, W, 3) uint8 image, got an empty array")
    if image.dtype != np.uint8:
        raise ValueError(f"{prefix}expected a uint8 image, got dtype {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"{prefix}expected a (H, W) or (H, W, 3) uint8 image, got shape {image.shape}")
    return image


def to_gray(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Intensity of an RGB or grey image.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB, (H, W, 1) or (H, W) uint8.

    Returns
    -------
    (H, W) uint8 luma (ITU-R 601 weights, ``cv2.COLOR_RGB2GRAY``); a new array.
    """
    image = check_image(image)
    if image.ndim == 2:
        return image.copy()
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def clahe(
    image: NDArray[np.uint8],
    *,
    clip_limit: float = 2.0,
    tiles: tuple[int, int] = (8, 8),
) -> NDArray[np.uint8]:
    """Contrast-limited adaptive histogram equalization (thesis eqs 19-20).

    Parameters
    ----------
    image : (H, W) uint8 grey, or (H, W, 3) uint8 RGB. Colour images are equalized on the L channel of
        CIE L*a*b* so hue is kept.
    clip_limit : ``C_max`` of eq 19 as a multiple of the mean bin count of a tile's histogram
        (OpenCV's convention: 1.0 = no enhancement beyond a flat histogram's slope). Must be > 0.
    tiles : (rows, columns) of contextual regions (eq 20 is applied per tile, mappings are blended
        bilinearly between tile centres). Each >= 1.

    Returns
    -------
    New array of the same shape and dtype as ``image``.

    Raises
    ------
    ValueError : empty image, wrong dtype or shape, non-positive clip limit or tile count.
    """
    image = check_image(image)
    if not np.isfinite(clip_limit) or clip_limit <= 0:
        raise ValueError(f"clip_limit must be a positive number, got {clip_limit}")
    ty, tx = (int(t) for t in tiles)
    if ty < 1 or tx < 1:
        raise ValueError(f"tiles must be two integers >= 1, got {tiles}")
    op = cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(tx, ty))
    if image.ndim == 2:
        return op.apply(np.ascontiguousarray(image))
    lab = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2LAB)
    lab[..., 0] = op.apply(np.ascontiguousarray(lab[..., 0]))
    return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)
