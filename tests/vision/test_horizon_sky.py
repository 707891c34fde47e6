"""HL in sky mode: the sky cues of docs/roi.md 5b (issue 3, web-skyline robustness).

Synthetic scenes with a known skyline. The failures these guard against were measured on the real
web-skyline photos (out/skyline_dev/failures.md): a bright cloud edge above the skyline, a terrain
boundary below it, and a clipped white sky that left every ``W_column`` at zero (degraded result).
Each scene test also runs the plain eqs 12-15 (``sky_cues=False``) and requires them to fail, so the
test fails if the cues stop doing their work.
"""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.vision.horizon import _sky_column_shares, chroma_image, extract_horizon

H, W = 480, 640


def _skyline(rng: np.random.Generator, base: float = 250.0, step_sd: float = 1.0) -> np.ndarray:
    """A random-walk mountain skyline around row ``base`` (float rows of the boundary)."""
    r = base + np.cumsum(rng.normal(0.0, step_sd, W))
    return r - (r.mean() - base)


def _scene(seed: int, *, colour: bool = True, cloud: bool = True, snow_cap: bool = False,
           sky_level: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sky brightening towards the horizon, optionally a long bright cloud band 100-160 px above the
    skyline, a textured darker mountain below it (optionally snow-capped). Returns (image, truth rows:
    first non-sky row per column)."""
    rng = np.random.default_rng(seed)
    yy = np.arange(H, dtype=np.float64)[:, None, None]
    x = np.arange(W, dtype=np.float64)
    if colour:
        sky = np.array([90.0, 140.0, 215.0]) + (yy / H) * np.array([40.0, 30.0, 20.0])  # blue, lighter lower
        cloud_rgb = np.array([242.0, 242.0, 245.0])
        rock, snow = np.array([125.0, 100.0, 80.0]), np.array([228.0, 230.0, 236.0])
    else:  # overcast: everything grey
        sky = np.full(3, 190.0) + (yy / H) * 20.0
        cloud_rgb, rock, snow = np.full(3, 238.0), np.full(3, 115.0), np.full(3, 225.0)
    if sky_level is not None:
        sky = np.full(3, float(sky_level)) + 0.0 * yy
    img = np.broadcast_to(sky, (H, W, 3)).copy()
    if cloud:
        top = 110 + 6 * np.sin(x / 60.0)
        bottom = top + 45 + 4 * np.cos(x / 45.0)
        inside = (yy[..., 0] >= top[None, :]) & (yy[..., 0] < bottom[None, :])
        img[inside] = cloud_rgb + rng.normal(0.0, 2.0, (int(inside.sum()), 1))
    skyline = _skyline(rng)
    below = yy[..., 0] >= np.ceil(skyline)[None, :]
    mountain = rock + rng.normal(0.0, 14.0, (H, W, 1))
    if snow_cap:
        snowline = skyline + 60 + 10 * np.sin(x / 80.0)
        capped = (yy[..., 0] < snowline[None, :])[..., None]
        mountain = np.where(capped, snow + rng.normal(0.0, 4.0, (H, W, 1)), mountain)
    img = np.where(below[..., None], mountain, img)
    if sky_level is None:
        img += rng.normal(0.0, 1.5, img.shape)
    img = np.clip(img, 0, 255).astype(np.uint8)
    truth = np.clip(np.ceil(skyline), 0, H - 1)
    return (img if colour else np.ascontiguousarray(img[..., 0])), truth


def _row_error(image: np.ndarray, truth: np.ndarray, **kw) -> float:
    return float(np.mean(np.abs(extract_horizon(image, mode="sky", **kw).rows - truth)))


@pytest.mark.parametrize("seed", range(6))
def test_bright_cloud_band_above_a_darker_skyline_colour(seed):
    # blue sky, a long white cloud band 100-160 px above a brown mountain: the skyline within 2 px
    image, truth = _scene(seed)
    assert _row_error(image, truth) <= 2.0
    # the plain eqs 12-15 take the cloud's upper edge (about 140 px off): the cues are what fixes it
    assert _row_error(image, truth, sky_cues=False) > 20.0


def test_bright_cloud_band_above_a_darker_skyline_grey():
    # the same under an overcast (grey) sky: no colour, the one-sided sky test and the sky-side share
    errs_new, errs_old = [], []
    for seed in range(8):
        image, truth = _scene(seed, colour=False)
        errs_new.append(_row_error(image, truth))
        errs_old.append(_row_error(image, truth, sky_cues=False))
    assert max(errs_new) <= 2.0
    assert sum(e > 20.0 for e in errs_old) >= 4  # the plain weights take the cloud edge on most seeds


@pytest.mark.parametrize("seed", range(3))
def test_plain_and_snow_capped_skylines_stay_found(seed):
    # no cloud: the cues must not move a skyline the plain weights find; a snow cap under a blue sky
    # (the cap is as bright as a cloud, but neutral, and has rock, not sky, below it)
    for kw in ({"cloud": False}, {"cloud": False, "snow_cap": True}):
        image, truth = _scene(seed, **kw)
        assert _row_error(image, truth) <= 2.5


def test_grey_snow_cap_no_worse_than_the_plain_weights():
    # overcast glacier case: a snow cap brighter than the grey sky, rock below it. Snow counts as
    # sky-like on the sky side (bright, neutral) but must not count as "sky below the line" on the
    # ground side, or the skyline loses to the snow/rock boundary (a one-sided ground test did so on
    # seeds 0 and 1, which the plain weights get right). Seeds 2-5 fail both ways (snow/rock edge).
    for seed in range(6):
        image, truth = _scene(seed, colour=False, cloud=False, snow_cap=True)
        assert _row_error(image, truth) <= _row_error(image, truth, sky_cues=False) + 1.0
    image, truth = _scene(0, colour=False, cloud=False, snow_cap=True)
    assert _row_error(image, truth) <= 2.0


@pytest.mark.parametrize("seed", range(4))
def test_saturated_white_sky_is_not_degraded(seed):
    # a clipped white sky (seed Q1 = Q3 = 255): eq 14's A = Q1 < I < Q3 is empty, every W_column is 0
    # and the plain weights degrade to the level-camera horizon; the one-sided sky test finds the line
    # (seed 4 of this generator: 4 px, the greedy join bridges one deep dip; not a sky-cue matter)
    image, truth = _scene(seed, cloud=False, sky_level=255.0)
    old = extract_horizon(image, mode="sky", sky_cues=False)
    assert old.degraded
    new = extract_horizon(image, mode="sky")
    assert not new.degraded
    assert float(np.mean(np.abs(new.rows - truth))) <= 2.0


def test_sky_options_leave_ground_mode_alone():
    image, _ = _scene(1)
    base = extract_horizon(image, mode="ground")
    for kw in ({"sky_cues": False}, {"sky_chroma_gain": 0.0, "sky_lowest": 0.0, "sky_above": 1.0}):
        other = extract_horizon(image, mode="ground", **kw)
        assert np.array_equal(base.rows, other.rows)
        assert all(np.array_equal(base.candidates.weights[k], other.candidates.weights[k])
                   for k in base.candidates.weights)
    assert "sky_share" not in base.candidates.weights
    assert "sky_share" in extract_horizon(image, mode="sky").candidates.weights


def test_chroma_image_values():
    rgb = np.array([[[0, 0, 255], [255, 0, 0], [100, 100, 100], [90, 140, 210]]], dtype=np.uint8)
    c = chroma_image(rgb)
    assert c.dtype == np.uint8 and c.shape == (1, 4)
    assert c[0, 0] == 255  # pure blue saturates
    assert c[0, 1] <= 1  # pure red: 128 - 127.5
    assert c[0, 2] == 128  # neutral
    assert c[0, 3] == 188  # 128 + (210 - 90) / 2
    assert chroma_image(np.zeros((3, 4), np.uint8)) is None


def test_sky_column_shares_hand_computed():
    # flipped work image (sky at the bottom), 2 columns of 6 rows; sky-like = I > 100 and C > 120;
    # on the ground side also I < 230 (or C > c_blue)
    gray = np.array([[50, 50], [50, 240], [200, 50], [200, 200], [200, 200], [200, 200]], dtype=np.uint8)
    chroma = np.full_like(gray, 128)
    chroma[4, 1] = 100  # too red: not sky-like
    xi = np.array([[0, 1]], dtype=np.int64)
    yi = np.array([[3, 3]], dtype=np.int64)  # one segment, samples at row 3 of both columns
    sky, ground = _sky_column_shares(gray, chroma, 100.0, 230.0, 120.0, 256.0, xi, yi)
    # sky side (rows 3..5): column 0 has 3 of 3, column 1 has 2 of 3 -> 5 / 6
    assert sky[0] == pytest.approx(5.0 / 6.0)
    # ground side (rows 0..2): column 0 has row 2; column 1's row 1 (240) is too bright -> 1 / 6
    assert ground[0] == pytest.approx(1.0 / 6.0)
    _, ground_unbounded = _sky_column_shares(gray, chroma, 100.0, 256.0, 120.0, 256.0, xi, yi)
    assert ground_unbounded[0] == pytest.approx(2.0 / 6.0)
    chroma[1, 1] = 150  # the bright pixel is blue: it counts again (the pale sky under a cloud)
    _, ground_blue = _sky_column_shares(gray, chroma, 100.0, 230.0, 120.0, 138.0, xi, yi)
    assert ground_blue[0] == pytest.approx(2.0 / 6.0)


def test_sky_cues_keep_grey_and_tiny_inputs_valid():
    image, _ = _scene(0, colour=False)
    res = extract_horizon(image, mode="sky")
    assert res.rows.shape == (W,) and res.mask.any()
    tiny = extract_horizon(np.full((1, 1, 3), 255, np.uint8), mode="sky")
    assert tiny.mask.any()
    white = extract_horizon(np.full((40, 60, 3), 255, np.uint8), mode="sky")
    assert white.mask.any() and white.rows.shape == (60,)


def test_bad_sky_options_are_rejected():
    image, _ = _scene(0)
    for kw in ({"sky_above": -1.0}, {"sky_lowest": -0.5}, {"sky_chroma_gain": -2.0}, {"sky_margins": (4.0,)},
               {"sky_margins": (4.0, -1.0)}, {"sky_ground_upper": -3.0}, {"sky_blue": -1.0}):
        with pytest.raises(ValueError, match="sky_"):
            extract_horizon(image, mode="sky", **kw)
