"""Tests of the visual slope estimates (thesis 3.2) on analytically rendered textured planes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from arcticnav.eval.slope import render_textured_plane
from arcticnav.types import CameraModel
from arcticnav.vision.slope import (
    camera_orientation_from_roll_pitch,
    dense_slopes,
    slope_from_orientation,
    sparse_slopes,
    up_in_optical,
)

CAM = CameraModel.from_fovy(640, 480, 45.0)


def _plane(roll_deg: float, **kw):
    kw.setdefault("camera", CAM)
    kw.setdefault("wavelengths_m", (0.01, 0.25))
    kw.setdefault("n_waves", 400)
    return render_textured_plane(np.radians(roll_deg), **kw)


def _u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def planes():
    return {r: _plane(r, rng=np.random.default_rng(i)) for i, r in enumerate((-25, 0, 12, 25))}


@pytest.mark.parametrize("roll_deg", [-25, 0, 12, 25])
def test_dense_rolled_plane_gives_its_roll(planes, roll_deg):
    pr = planes[roll_deg]
    d = dense_slopes(_u8(pr.image), pr.mask, camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    ctl = pr.mask & (pr.range_m > 1.5) & (pr.range_m < 15)
    err = d.slope_deg[ctl] - pr.slope_deg[ctl]
    assert np.isfinite(err).mean() > 0.99
    assert abs(np.nanmedian(err)) < 1.5
    # the centre column reads the roll itself (there the truth equals the roll)
    centre = ctl & (np.abs(np.arange(640) - 319.5) < 40)[None, :]
    assert abs(np.nanmedian(d.slope_deg[centre]) - roll_deg) < 1.5
    assert np.nanstd(err) < 2.5


def test_correction_beats_the_direct_reading(planes):
    pr = planes[25]
    args = dict(camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    corr = dense_slopes(_u8(pr.image), pr.mask, **args).slope_deg
    raw = dense_slopes(_u8(pr.image), pr.mask, correct=False, **args).slope_deg
    corner = pr.mask & (pr.range_m < 3) & (np.arange(640) > 540)[None, :]
    e_corr = np.nanmedian(np.abs(corr[corner] - pr.slope_deg[corner]))
    e_raw = np.nanmedian(np.abs(raw[corner] - pr.slope_deg[corner]))
    assert e_corr < 2.0 < e_raw


def test_orientation_inversion_is_exact_on_the_model():
    """The forward model (minor eigenvector of M(n)) inverted through slope_from_orientation."""
    up = up_in_optical(camera_orientation_from_roll_pitch(np.radians(4), np.radians(12)))
    rng = np.random.default_rng(3)
    for _ in range(50):
        u, v = rng.uniform(0, 639), rng.uniform(300, 479)
        s = np.radians(rng.uniform(-30, 30))
        x, y = (u - CAM.cx_px) / CAM.fx_px, (v - CAM.cy_px) / CAM.fy_px
        d = np.array([x, y, 1.0])
        r = np.cross(d, up)
        r /= np.linalg.norm(r)
        n = np.cos(s) * up - np.sin(s) * r
        p = np.array([[CAM.fx_px, 0, -CAM.fx_px * x], [0, CAM.fy_px, -CAM.fy_px * y]])
        m = p @ (np.eye(3) - np.outer(n, n)) @ p.T
        w, vec = np.linalg.eigh(m)
        f = vec[:, 0]  # minor eigenvector: the dominant gradient direction
        got = slope_from_orientation(np.array([np.arctan2(f[1], f[0])]), np.array([u]), np.array([v]),
                                     camera=CAM, up_optical=up)
        assert got[0] == pytest.approx(np.degrees(s), abs=1e-6)


def test_camera_roll_is_taken_from_gravity():
    """A level plane seen by a rolled camera has zero slope relative to gravity."""
    pr = _plane(0.0, camera_roll_rad=np.radians(8.0), rng=np.random.default_rng(7))
    d = dense_slopes(_u8(pr.image), pr.mask, camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    ctl = pr.mask & (pr.range_m > 1.5) & (pr.range_m < 15)
    assert abs(np.nanmedian(d.slope_deg[ctl])) < 1.5
    level = dense_slopes(_u8(pr.image), pr.mask, camera=pr.camera)  # wrongly assumed level
    assert abs(np.nanmedian(level.slope_deg[ctl])) > 4.0


@pytest.mark.parametrize("roll_deg", [-25, 0, 25])
def test_sparse_rolled_plane(planes, roll_deg):
    pr = planes[roll_deg]
    sp = sparse_slopes(_u8(pr.image), pr.mask, camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    truth = pr.slope_deg[sp.v_px.astype(int), sp.u_px.astype(int)]
    assert sp.slope_deg.size > 20
    near = pr.range_m[sp.v_px.astype(int), sp.u_px.astype(int)] < 15
    err = (sp.slope_deg - truth)[near]
    assert np.isfinite(err).mean() > 0.9
    assert abs(np.nanmedian(err)) < 1.5 and np.nanstd(err) < 2.5
    assert np.all(sp.votes > 0)
    assert np.all((sp.coherence >= 0) & (sp.coherence <= 1))
    assert np.all(np.isnan(sp.field_deg[~pr.mask]))
    assert np.all(np.isnan(sp.variance_deg2) == np.isnan(sp.slope_deg))
    # every block has 64 x 64 px and at least 90 % ground
    assert np.all(sp.votes >= 0.9 * 64 * 64) and np.all(sp.votes <= 64 * 64)


@pytest.mark.parametrize("roll_deg", [-25, 25])
def test_sparse_hough_thesis_variant(planes, roll_deg):
    pr = planes[roll_deg]
    sp = sparse_slopes(_u8(pr.image), pr.mask, camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz,
                       method="hough")
    truth = pr.slope_deg[sp.v_px.astype(int), sp.u_px.astype(int)]
    assert sp.slope_deg.size > 20
    assert abs(np.nanmedian(sp.slope_deg - truth)) < 2.0
    assert np.all(sp.votes >= 0) and np.all(np.isnan(sp.coherence))


def test_sparse_agrees_with_dense(planes):
    pr = planes[12]
    args = dict(camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    sp = sparse_slopes(_u8(pr.image), pr.mask, **args)
    d = dense_slopes(_u8(pr.image), pr.mask, **args)
    at = d.slope_deg[sp.v_px.astype(int), sp.u_px.astype(int)]
    ok = np.isfinite(at) & np.isfinite(sp.slope_deg)
    assert ok.sum() > 20 and np.median(np.abs(at[ok] - sp.slope_deg[ok])) < 1.5


def test_masked_out_pixels_are_nan(planes):
    pr = planes[12]
    mask = pr.mask.copy()
    mask[:, :200] = False
    d = dense_slopes(_u8(pr.image), mask, camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    assert np.all(np.isnan(d.slope_deg[~mask]))
    assert np.all(np.isnan(d.variance_deg2[~mask]))
    assert np.isfinite(d.slope_deg[mask]).mean() > 0.99
    assert np.all(d.variance_deg2[np.isfinite(d.slope_deg)] > 0)
    assert d.slope_deg.dtype == np.float32


def test_float_image_and_inputs_unchanged(planes):
    pr = planes[0]
    img = pr.image.copy()
    mask = pr.mask.copy()
    d = dense_slopes(img, mask, camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    assert np.isfinite(d.slope_deg[mask]).mean() > 0.99
    np.testing.assert_array_equal(img, pr.image)
    np.testing.assert_array_equal(mask, pr.mask)


def test_bad_input():
    img = np.zeros((480, 640, 3), np.uint8)
    mask = np.ones((480, 640), bool)
    with pytest.raises(ValueError, match="uint8"):
        dense_slopes(img.astype(np.int32), mask, camera=CAM)
    with pytest.raises(ValueError, match="shape"):
        dense_slopes(img, mask[:-1], camera=CAM)
    with pytest.raises(ValueError, match="intrinsics"):
        dense_slopes(img, mask)
    with pytest.raises(ValueError, match="640x480"):
        dense_slopes(img[:100], mask[:100], camera=CAM)
    with pytest.raises(ValueError, match="uint8"):
        sparse_slopes(np.zeros((4, 4, 2)), camera=CAM)
    # no ground pixels: all-NaN, no crash
    d = dense_slopes(img, np.zeros_like(mask), camera=CAM)
    assert np.all(np.isnan(d.slope_deg))
    sp = sparse_slopes(img, np.zeros_like(mask), camera=CAM)
    assert sp.slope_deg.size == 0 and np.all(np.isnan(sp.field_deg)) and sp.coherence.size == 0
    with pytest.raises(ValueError, match="method"):
        sparse_slopes(img, mask, camera=CAM, method="fft")
    with pytest.raises(ValueError, match="multiple of stride"):
        sparse_slopes(img, mask, camera=CAM, block=62)
    with pytest.raises(ValueError, match="increase"):
        dense_slopes(img, mask, camera=CAM, window=(91, 61, 45), range_edges_m=(5.0, 2.0))
    with pytest.raises(ValueError, match="stride"):
        dense_slopes(img, mask, camera=CAM, stride=0)
    # a textureless image: no orientation, NaN rather than garbage (also with a single window, for
    # which the range edges are ignored)
    d = dense_slopes(img, mask, camera=CAM)
    assert np.all(np.isnan(d.slope_deg))
    d = dense_slopes(img, mask, camera=CAM, window=61)
    assert np.all(np.isnan(d.slope_deg)) and np.all(d.window_px[mask] == 60)
    sp = sparse_slopes(img, mask, camera=CAM)
    assert sp.slope_deg.size > 0 and np.all(np.isnan(sp.slope_deg))


def test_coherence_gate_drops_orientationless_texture(planes):
    """Isotropic image noise (no foreshortened grain, like untextured ice) has no orientation: gated to
    NaN, while the textured half keeps its slopes; coherence is still reported under the gate."""
    pr = planes[12]
    img = _u8(pr.image).copy()
    rng = np.random.default_rng(5)
    noise = np.clip(180 + rng.normal(0, 20, img.shape), 0, 255).astype(np.uint8)
    img[:, 320:] = noise[:, 320:]
    args = dict(camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    d = dense_slopes(img, pr.mask, **args)
    left = pr.mask & (np.arange(640) < 200)[None, :] & (pr.range_m > 1.5) & (pr.range_m < 15)
    right = pr.mask & (np.arange(640) > 440)[None, :]
    assert np.isfinite(d.slope_deg[left]).mean() > 0.99
    assert np.isnan(d.slope_deg[right]).mean() > 0.95
    assert np.isfinite(d.coherence[right]).all()
    assert np.nanmedian(d.coherence[right]) < 0.4 < np.nanmedian(d.coherence[left])
    ungated = dense_slopes(img, pr.mask, min_coherence=0.0, max_slope_deg=np.inf, **args)
    assert np.isfinite(ungated.slope_deg[right]).mean() > 0.95
    # the noise's random orientations mostly invert to implausible slopes: the plausibility gate
    implausible = dense_slopes(img, pr.mask, min_coherence=0.0, **args)
    assert np.isnan(implausible.slope_deg[right]).mean() > 0.2
    assert np.isfinite(implausible.slope_deg[left]).mean() > 0.99


def test_stride_agrees_with_every_pixel(planes):
    pr = planes[-25]
    args = dict(camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz, normalize_cells=False,
                grow_below_coherence=0.0, range_edges_m=(5.0,))
    a = dense_slopes(_u8(pr.image), pr.mask, stride=4, window=(91, 121), **args)
    b = dense_slopes(_u8(pr.image), pr.mask, stride=1, window=(92, 124), **args)
    ctl = pr.mask & (pr.range_m > 1.5) & (pr.range_m < 15)
    diff = np.abs(a.slope_deg[ctl] - b.slope_deg[ctl])
    assert np.nanmedian(diff) < 0.3 and np.nanpercentile(diff, 95) < 1.0
    assert set(np.unique(a.window_px[pr.mask])) <= {92, 124}


def test_windows_follow_range_and_grow_on_faint_texture(planes):
    """Default windows: 124 px below 1.5 m, 92 px to 5 m, 76 px to 15 m, 44 px beyond, by flat-ground
    range; on the analytic plane's far field the blurred grain has too little orientation for the small
    windows, which grow, and that is what keeps the far field's error down."""
    pr = planes[0]
    args = dict(camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    d = dense_slopes(_u8(pr.image), pr.mask, **args)
    fixed = dense_slopes(_u8(pr.image), pr.mask, grow_below_coherence=0.0, **args)
    near = pr.mask & (pr.range_m < 1.2)
    far = pr.mask & (pr.range_m > 10) & (pr.range_m < 15)
    assert np.all(fixed.window_px[near] == 124) and np.all(d.window_px[near] == 124)
    assert np.median(fixed.window_px[far]) <= 76
    assert np.median(d.window_px[far]) > np.median(fixed.window_px[far])
    def err(x):
        return np.nanstd(x.slope_deg[far] - pr.slope_deg[far])

    assert err(d) < 0.8 * err(fixed)
    assert np.isfinite(d.slope_deg[far]).mean() > np.isfinite(fixed.slope_deg[far]).mean()


def test_cell_normalisation_resists_a_straight_outline(planes):
    """A flat, textureless patch (a melt pond) with a straight, high-contrast diagonal outline: with
    energy-weighted cells the outline's gradient dominates every window it touches; normalised cells
    give it one vote per cell, which halves the bias beside it (it does not remove it: the outline's
    cells are more coherent than the grain's). Without the pond the same pixels err by ~1 deg."""
    pr = planes[0]
    img = _u8(pr.image).copy()
    vv, uu = np.mgrid[0:480, 0:640]
    pond = pr.mask & (vv > 300) & (uu > 380) & (vv - 300 > 0.6 * (640 - uu))
    img[pond] = 60
    args = dict(camera=pr.camera, camera_orientation_wxyz=pr.camera_orientation_wxyz)
    dist = cv2.distanceTransform((~pond).astype(np.uint8), cv2.DIST_L2, 5)
    near = pr.mask & ~pond & (dist > 2) & (dist < 40)
    e_norm = np.nanmedian(np.abs(dense_slopes(img, pr.mask, **args).slope_deg[near] - pr.slope_deg[near]))
    e_raw = np.nanmedian(np.abs(dense_slopes(img, pr.mask, normalize_cells=False, **args).slope_deg[near]
                                - pr.slope_deg[near]))
    assert e_norm < 4.5 and e_norm < 0.6 * e_raw


def test_variance_model_grows_with_range_and_falls_with_coherence():
    from arcticnav.vision.slope import DEFAULT_DENSE_VARIANCE as m

    v = m.variance_deg2(np.array([2.0, 10.0, 10.0]), np.array([0.8, 0.8, 0.5]))
    assert v[0] < v[1] <= v[2] and np.all(v > 0)


def test_fit_variance_model_recovers_known_constants():
    from arcticnav.eval.slope import fit_variance_model

    rng = np.random.default_rng(0)
    n = 200_000
    r = rng.uniform(0.5, 40, n).astype(np.float32)
    c = rng.uniform(0.4, 1.0, n).astype(np.float32)
    std = (0.8 + 0.05 * r) * (0.8 / c) ** 1.5
    t = rng.uniform(-10, 10, n).astype(np.float32)
    e = (t + rng.normal(0, std)).astype(np.float32)
    fit = fit_variance_model({"truth": t, "dense": e, "coherence": c, "flat_range": r})
    assert fit["base_deg"] == pytest.approx(0.8, rel=0.15)
    assert fit["per_m_deg"] == pytest.approx(0.05, rel=0.15)
    assert fit["coherence_power"] == pytest.approx(1.5, rel=0.15)
    assert abs(fit["fitted"]["z_std"] - 1.0) < 0.1
