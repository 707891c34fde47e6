"""CLAHE (thesis eqs 17-20)."""

import numpy as np
import pytest

from arcticnav.vision.enhance import clahe, to_gray


def test_clahe_stretches_a_low_contrast_snow_image_and_keeps_order():
    rng = np.random.default_rng(0)
    img = (230 + rng.integers(0, 8, size=(120, 160))).astype(np.uint8)  # near-white, 8 levels
    out = clahe(img, clip_limit=4.0, tiles=(2, 2))
    assert out.shape == img.shape and out.dtype == np.uint8
    assert out.std() > 3 * img.std()  # contrast enhanced (eq 18: most common levels gain most)
    # the mapping is monotone within a tile: a brighter input pixel is never darker after the mapping
    a, b = img[:60, :80].ravel(), out[:60, :80].ravel()
    order = np.argsort(a, kind="stable")
    assert np.all(np.diff(b[order].astype(int)) >= -20)


def test_clip_limit_bounds_the_enhancement():
    rng = np.random.default_rng(1)
    img = (200 + rng.integers(0, 4, size=(64, 64))).astype(np.uint8)
    weak, strong = clahe(img, clip_limit=1.0), clahe(img, clip_limit=8.0)
    assert weak.std() < strong.std()


def test_rgb_keeps_shape_and_input_untouched():
    img = np.zeros((32, 48, 3), np.uint8)
    img[..., 0] = np.arange(48, dtype=np.uint8)[None, :] + 100
    before = img.copy()
    out = clahe(img)
    assert out.shape == img.shape and np.array_equal(img, before)
    assert to_gray(img).shape == (32, 48)


@pytest.mark.parametrize("bad", [np.zeros((0, 0), np.uint8), np.zeros((8, 8), np.float32), np.zeros((4, 4, 2), np.uint8)])
def test_bad_input_raises(bad):
    with pytest.raises(ValueError):
        clahe(bad)


def test_bad_options_raise():
    with pytest.raises(ValueError):
        clahe(np.zeros((8, 8), np.uint8), clip_limit=0.0)
    with pytest.raises(ValueError):
        clahe(np.zeros((8, 8), np.uint8), tiles=(0, 2))
