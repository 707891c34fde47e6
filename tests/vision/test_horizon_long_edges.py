"""HL issue 3, second round: the long faint-edge pass (2b), the thin-line skip of the refinement, and the
bit-exact helpers added for speed (docs/roi.md)."""

import numpy as np
import pytest

from arcticnav.geometry import matrix_to_quat, quat_to_matrix
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.horizon import (
    _area_taps,
    _column_share,
    _gravity_row,
    _gather_band,
    _line_skip,
    _ramp_shift,
    extract_horizon,
    predicted_horizon_rows,
    refine_rows,
)

H, W = 480, 640


def _camera_pose(pitch_down_deg: float) -> Pose:
    p = np.radians(pitch_down_deg)
    right = np.array([0.0, -1.0, 0.0])
    forward = np.array([np.cos(p), 0.0, -np.sin(p)])
    return Pose(np.zeros(3), matrix_to_quat(np.column_stack([right, np.cross(forward, right), forward])))


def _rock_over_faint_edge(seed: int, edge: int) -> np.ndarray:
    """Fog (219) over a high-contrast rock face with a ragged foot, a band of distant snow (204) between
    the foot and the far ground edge at ``edge``, and near snow (215) with grain that grows towards the
    camera: the first pass's adaptive Canny threshold is set by rock and grain and misses the faint edge."""
    rng = np.random.default_rng(seed)
    yy = np.arange(H)[:, None]
    img = np.full((H, W), 219.0)
    top = edge - 40 - np.abs(np.cumsum(rng.normal(0, 3.0, W)))
    foot = edge - 12 - np.abs(np.cumsum(rng.normal(0, 1.5, W)))
    rock = (yy >= top[None, :] - 80) & (yy < foot[None, :])
    img[rock] = (110 + rng.normal(0, 25, (H, W)))[rock]
    img[(yy >= foot[None, :]) & (yy < edge)] = 204.0
    img[edge:] = 215.0
    img += np.clip(0.2 * (yy - edge), 0, 14) * (yy >= edge) * rng.normal(0, 1, (H, W))
    return np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)


def test_long_pass_recovers_a_faint_ground_edge_under_rock():
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _camera_pose(10.0)
    edge = round(predicted_horizon_rows(cam, pose)[0])
    hits_on = hits_off = 0
    for seed in range(12):
        img = _rock_over_faint_edge(seed, edge)
        on = extract_horizon(img, camera=cam, pose=pose)
        off = extract_horizon(img, camera=cam, pose=pose, long_edge_percentile=None)
        hits_on += np.median(np.abs(on.rows - edge)) <= 2.0
        hits_off += np.median(np.abs(off.rows - edge)) <= 2.0
    # at the time of writing: 7 of 12 with the long pass, 4 of 12 without
    assert hits_on >= 6
    assert hits_on >= hits_off + 2


def test_long_pass_needs_a_pose_and_ground_mode():
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _camera_pose(10.0)
    img = _rock_over_faint_edge(0, round(predicted_horizon_rows(cam, pose)[0]))
    for kwargs in ({}, {"mode": "sky", "camera": cam, "pose": pose}):
        a = extract_horizon(img, **kwargs)
        b = extract_horizon(img, long_edge_percentile=None, **kwargs)
        assert np.array_equal(a.rows, b.rows)
        assert len(a.candidates.segments) == len(b.candidates.segments)


def test_long_pass_is_dropped_when_the_first_choice_is_far_from_the_prediction():
    # Rising terrain: the strong snow/sky boundary lies 100 px above the flat-ground prediction; the
    # first pass's best candidate gets its W_dist from the tail (< long_gate), so the faint long crease
    # at the prediction must not become the horizon.
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _camera_pose(10.0)
    pred = round(predicted_horizon_rows(cam, pose)[0])
    rng = np.random.default_rng(5)
    yy = np.arange(H)[:, None]
    img = np.where(yy < pred - 100, 232.0, 200.0) + np.where(yy >= pred, 6.0, 0.0) + np.zeros((1, W))
    img += np.clip(0.1 * (yy - pred + 100), 0, 10) * (yy >= pred - 100) * rng.normal(0, 1, (H, W))
    img = np.clip(img, 0, 255).astype(np.uint8)
    gated = extract_horizon(img, camera=cam, pose=pose)
    off = extract_horizon(img, camera=cam, pose=pose, long_edge_percentile=None)
    assert np.array_equal(gated.rows, off.rows)
    assert np.median(np.abs(gated.rows - (pred - 100))) <= 2.0


def test_thin_dark_line_at_the_ground_edge_belongs_above_it():
    # fog 219 over ground 216 (smooth near the edge, grainy near the camera), with a two-row dark line
    # (200, 208) on top of the ground: the ground (the homogeneous near region) starts below the line
    rng = np.random.default_rng(1)
    edge = 250
    img = np.full((H, W), 219.0)
    img[edge - 2] = 200.0
    img[edge - 1] = 208.0
    img[edge:] = 216.0
    yy = np.arange(H)[:, None]
    img += np.clip(0.1 * (yy - edge), 0, 8) * (yy >= edge) * rng.normal(0, 1, (H, W))  # grain near the camera
    img = np.clip(img + rng.normal(0, 0.4, img.shape), 0, 255).astype(np.uint8)
    res = extract_horizon(img)
    assert np.mean(res.rows == edge) >= 0.95
    plain = extract_horizon(img, line_skip_px=0)
    assert np.mean(plain.rows == edge - 2) >= 0.95  # strongest step: the top of the line (as in sky mode)


def test_line_skip_leaves_a_transition_row_and_texture_alone():
    ncol = 4
    # rows of the band (columns identical); k = 4 is the first row below the boundary
    transition = [219, 219, 219, 219, 212, 205, 205, 205, 205, 205]  # 212 lies between 219 and 205
    line = [219, 219, 219, 219, 190, 198, 205, 205, 205, 205]
    textured = [219, 219, 219, 219, 190, 198, 185, 225, 205, 190]  # no uniform ground below
    raw = np.array([transition, line, textured, transition], dtype=np.float32).T.copy()
    k = np.full(ncol, 4, np.int64)
    skip = _line_skip(raw, k, np.arange(ncol), max_px=2, tol=2.0)
    assert skip.tolist() == [0, 2, 0, 0]


def test_line_skip_polarity_keeps_a_bright_rim_as_ground():
    # the lit crest of the ground: two rows brighter than both the background (216) and the ground
    # below (220), a ramp that darkens away from the edge (as on the simulated cirque sites)
    rim = np.array([216, 216, 216, 216, 225, 224, 221, 220, 220, 220], dtype=np.float32)
    dark = np.array([219, 219, 219, 219, 190, 198, 205, 205, 205, 205], dtype=np.float32)
    raw = np.stack([rim, dark], axis=1).copy()
    k = np.full(2, 4, np.int64)
    cols = np.arange(2)
    assert _line_skip(raw, k, cols, max_px=2, tol=2.0).tolist() == [0, 2]  # default: dark lines only
    assert _line_skip(raw, k, cols, max_px=2, tol=2.0, polarity=0).tolist() == [2, 2]
    assert _line_skip(raw, k, cols, max_px=2, tol=2.0, polarity=1).tolist() == [2, 0]
    with pytest.raises(ValueError, match="line_skip_polarity"):
        extract_horizon(np.full((48, 64), 200, np.uint8), line_skip_polarity=2)
    with pytest.raises(ValueError, match="line_polarity"):
        refine_rows(np.full((48, 64), 200, np.uint8), np.full(64, 20.0), radius_px=3, line_px=2, line_polarity=5)


def test_column_share_matches_the_numpy_formula():
    rng = np.random.default_rng(3)
    gray = rng.integers(0, 256, (37, 29), dtype=np.uint8)
    xi = rng.integers(0, 29, (11, 16))
    yi = rng.integers(0, 37, (11, 16))
    q1, q3 = 80.0, 170.0
    a = (gray > q1) & (gray < q3)
    col = np.zeros((38, 29), np.int64)
    col[1:] = np.cumsum(a, axis=0)
    expected = (col[37][xi] - col[yi, xi]).sum(axis=1) / np.maximum((37 - yi).sum(axis=1), 1)
    assert np.array_equal(_column_share(gray, q1, q3, xi, yi), expected)


def _area_taps_reference(n_in, n_out):
    g = int(np.gcd(n_in, n_out))
    p, q = n_in // g, n_out // g
    firsts, counts, rows = [], [], []
    for blk in range(g):
        for o in range(q):
            ov = [max(min((i + 1) * q, (o + 1) * p) - max(i * q, o * p), 0) for i in range(p)]
            nz = [i for i in range(p) if ov[i] > 0]
            firsts.append(blk * p + nz[0])
            counts.append(len(nz))
            rows.append([ov[i] for i in nz])
    k = max(counts)
    taps = np.zeros((len(rows), k), np.float32)
    for r, t in enumerate(rows):
        taps[r, : len(t)] = t
    return np.array(firsts), np.array(counts), taps, p


@pytest.mark.parametrize("sizes", [(640, 240), (480, 180), (1388, 160), (750, 300), (100, 7), (7, 3)])
def test_area_taps_match_the_overlap_definition(sizes):
    got, ref = _area_taps(*sizes), _area_taps_reference(*sizes)
    for a, b in zip(got[:3], ref[:3]):
        assert np.array_equal(a, b)
    assert got[2].dtype == np.float32
    assert got[3] == ref[3]


def test_gravity_row_is_quat_to_matrix_bit_for_bit():
    rng = np.random.default_rng(4)
    for q in list(rng.normal(size=(500, 4))) + [_camera_pose(10.0).orientation_wxyz]:
        assert tuple(quat_to_matrix(q)[2]) == _gravity_row(q)


@pytest.mark.parametrize("shape", [(180, 240), (120, 160), (7, 5), (1, 1), (2, 9), (481, 641)])
def test_default_seed_statistics_match_the_mask_form(shape):
    from arcticnav.vision.horizon import _seed_statistics_default, seed_region_mask, seed_statistics

    gray = np.random.default_rng(6).integers(0, 256, shape, dtype=np.uint8)
    assert _seed_statistics_default(gray) == seed_statistics(gray, seed_region_mask(*shape))


def _ramp_shift_reference(raw, k, cols, *, walk_px, departure=0.25, texture=0.05):
    """The array form of the ramp walk that ``_ramp_shift``'s kernel replaced (float32 throughout)."""
    nrow, ncol = raw.shape
    pix = np.ascontiguousarray(raw).ravel()
    at = k * ncol + cols

    def row(o):
        return pix.take(at + o * ncol)

    ref = np.stack([row(-walk_px - 3), row(-walk_px - 2), row(-walk_px - 1)])
    a = ref.mean(axis=0)
    step = 0.5 * (row(1) + pix.take(np.minimum(k + 2, nrow - 1) * ncol + cols)) - a
    tol = departure * np.abs(step)
    sgn = np.sign(step)
    grain = np.abs(np.diff(ref, axis=1)).mean(axis=0)
    grain = np.append(grain, grain[-1])
    flat = (np.ptp(ref, axis=0) <= tol) & (grain <= texture * np.abs(step) + 1.0) & (step < 0)
    above = np.stack([(row(-j) - a) * sgn > tol for j in range(1, walk_px + 1)])
    up = np.cumprod(above, axis=0).sum(axis=0) * flat
    down = ((row(0) - a) * sgn <= tol) & (up == 0) & flat
    return down.astype(np.int64) - up


def test_ramp_kernel_matches_the_array_form_bit_for_bit():
    rng = np.random.default_rng(7)
    moved = 0
    for _ in range(2000):
        w = int(rng.integers(2, 40))
        raw = rng.normal(200.0, rng.uniform(0.1, 6.0), (30, w)).astype(np.float32)
        raw[int(rng.integers(5, 25)):] -= np.float32(rng.uniform(-20.0, 20.0))  # a step, either polarity
        if rng.random() < 0.7:
            raw = np.round(np.clip(raw, 0, 255)).astype(np.float32)  # grey levels, as from an 8-bit image
        k = rng.integers(8, 27, w).astype(np.int64)
        cols = rng.permutation(w) if rng.random() < 0.2 else np.arange(w)
        expected = _ramp_shift_reference(raw, k, cols, walk_px=4)
        np.testing.assert_array_equal(_ramp_shift(raw, k, cols, walk_px=4), expected)
        moved += int(np.count_nonzero(expected))
    assert moved > 500  # the cases exercise the walk, not only its early exits


def test_gather_band_matches_clipped_fancy_indexing():
    rng = np.random.default_rng(8)
    gray = rng.integers(0, 256, (37, 23), dtype=np.uint8)
    base = rng.integers(-5, 42, 23).astype(np.int64)
    offs = np.arange(-17, 13)
    yy = np.clip(base[None, :] + offs[:, None], 0, 36)
    expected = gray[yy, np.arange(23)[None, :]].astype(np.float32)
    np.testing.assert_array_equal(_gather_band(gray, base, -17, 13), expected)
