"""Reading user images for the command-line tools: any size, 8/16-bit, grey, RGB or RGBA."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray


def read_image(path: str | Path) -> NDArray[np.uint8]:
    """An image file as (H, W, 3) uint8 RGB or (H, W) uint8 grey.

    Raises ValueError naming the file if it cannot be decoded.
    """
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise ValueError(f"cannot read image {path}: {exc.strerror or exc}") from exc
    data = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
    if data is None:
        raise ValueError(f"cannot read image {path}: expected a PNG/JPEG/TIFF file")
    if data.dtype == np.uint16:
        data = (data >> 8).astype(np.uint8)
    if data.dtype != np.uint8:
        raise ValueError(f"{path}: expected an 8- or 16-bit image, got {data.dtype}")
    if data.ndim == 3 and data.shape[2] == 4:
        data = data[..., :3]
    if data.ndim == 3 and data.shape[2] == 1:
        data = data[..., 0]
    return cv2.cvtColor(data, cv2.COLOR_BGR2RGB) if data.ndim == 3 else data
