"""HL issue 3, third round: the one-row snap of the refinement, the ground-to-top rule, the fog skip and
the mountain-foot skip (docs/roi.md, 4b and 4d). Synthetic scenes only; the cached 100-frame renders
are in docs/roi.md."""

import numpy as np
import pytest

from arcticnav.geometry import matrix_to_quat
from arcticnav.types import CameraModel, Pose
from arcticnav.vision.horizon import extract_horizon, fog_skip, foot_skip, top_rows

H, W = 480, 640
EDGE = 200  # first row of the drivable far snow in the foot scenes


def _camera_pose(pitch_down_deg: float) -> Pose:
    p = np.radians(pitch_down_deg)
    right = np.array([0.0, -1.0, 0.0])
    forward = np.array([np.cos(p), 0.0, -np.sin(p)])
    return Pose(np.zeros(3), matrix_to_quat(np.column_stack([right, np.cross(forward, right), forward])))


def _foot_scene(seed: int, *, step: float, ramp: bool = True, foot_px: int = 16) -> np.ndarray:
    """Overcast sky, a textured rock face, its snowy foot (a 16-row strip, brightening by 30 levels
    towards the ground when ``ramp``, else uniform) and the flat far snow from row ``EDGE`` (212 + a
    gradient towards the rover, grain sd 1.5), ``step`` levels brighter than the foot's lowest row."""
    rng = np.random.default_rng(seed)
    yy = np.arange(H, dtype=np.float64)[:, None]
    img = 225.0 - 0.05 * yy + np.zeros((1, W))
    ridge = 90.0 + np.cumsum(rng.normal(0.0, 1.2, W))
    img = np.where(yy >= ridge[None, :], 85.0 + rng.normal(0.0, 10.0, (H, W)), img)
    top = EDGE - foot_px + np.round(np.cumsum(rng.normal(0.0, 0.4, W)))  # ragged rock / foot boundary
    ground = 212.0
    if ramp:
        frac = np.clip((yy - top[None, :]) / np.maximum(EDGE - top[None, :], 1.0), 0.0, 1.0)
        foot = ground - step - 30.0 + 30.0 * frac
    else:
        foot = np.full((H, W), ground - step)
    img = np.where(yy >= top[None, :], foot + rng.normal(0.0, 1.0, (H, W)), img)
    img = np.where(yy >= EDGE, ground + 0.1 * (yy - EDGE) + rng.normal(0.0, 1.5, (H, W)), img)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _pose_for_row(camera: CameraModel, row: float) -> Pose:
    """A camera pitched so that the flat-ground horizon is at ``row`` (W_dist favours that row)."""
    return _camera_pose(float(np.degrees(np.arctan((camera.cy_px + 0.5 - row) / camera.fy_px))))


def test_foot_skip_finds_the_far_edge_below_a_mountain_foot():
    # a faint (8-12 level) far edge under a brightening snowy foot below strong rock: HL without the
    # skip follows the rock foot on most seeds; with it, the far edge within 1 px
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _pose_for_row(cam, EDGE)
    on, off = [], []
    for step in (8.0, 12.0):
        for seed in range(4):
            img = _foot_scene(seed, step=step)
            on.append(np.mean(np.abs(extract_horizon(img, camera=cam, pose=pose).rows - EDGE) <= 1.0))
            off.append(np.mean(np.abs(extract_horizon(img, camera=cam, pose=pose, foot_depth_px=0).rows - EDGE)
                               <= 1.0))
    assert min(on) >= 0.9, on
    assert sum(v < 0.5 for v in off) >= 5, off  # the scenes are hard without the new stage


def test_foot_skip_leaves_a_uniform_shading_band_alone():
    # a strip only 8 levels darker than the snow below it and uniform is a shading band of the ground,
    # not a mountain foot: the skip must not move there (a uniform strip 25 levels darker is a foot)
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _pose_for_row(cam, EDGE)
    img = _foot_scene(0, step=8.0, ramp=False)
    rows = _foot_top(0)  # the line on the rock / strip boundary
    assert np.array_equal(foot_skip(img, rows), rows)
    moved = foot_skip(_foot_scene(0, step=25.0, ramp=False), rows)
    assert np.mean(moved == EDGE) >= 0.95
    # end to end the skip changes nothing on the faint uniform band
    a = extract_horizon(img, camera=cam, pose=pose)
    b = extract_horizon(img, camera=cam, pose=pose, foot_depth_px=0)
    assert np.array_equal(a.rows, b.rows)


def _foot_top(seed: int) -> np.ndarray:
    """First row of the foot strip of :func:`_foot_scene` (same random stream)."""
    rng = np.random.default_rng(seed)
    np.cumsum(rng.normal(0.0, 1.2, W))
    rng.normal(0.0, 10.0, (H, W))
    return EDGE - 16 + np.round(np.cumsum(rng.normal(0.0, 0.4, W)))


def _strip_image(above: float, strip: list[float], ground: float, *, width: int = 200, seed: int = 0) -> np.ndarray:
    """Columns of: ``above`` rows 0-39, then the ``strip`` rows, then a uniform ``ground`` to the bottom."""
    rng = np.random.default_rng(seed)
    col = np.concatenate([np.full(40, above), np.asarray(strip, dtype=np.float64), np.full(60, ground)])
    img = col[:, None] + rng.normal(0.0, 0.7, (len(col), width))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def test_foot_skip_moves_a_line_with_no_step_under_it():
    # the line (row 52) lies inside a smooth face (210, as above it) that ends 9 levels below the far
    # snow (219) at row 58: a uniform strip too faint for a foot, but the line marks no boundary at all
    img = _strip_image(210.0, [210.0] * 18, 219.0)
    rows = np.full(200, 52.0)
    assert np.mean(foot_skip(img, rows) == 58.0) >= 0.95
    assert np.array_equal(foot_skip(img, rows, edgeless=-1.0), rows)  # the shading-band rule alone keeps it
    # the same strip under a line on a real step (195 above it) is a shading band: no move
    img = _strip_image(195.0, [210.0] * 18, 219.0)
    rows = np.full(200, 40.0)
    assert np.array_equal(foot_skip(img, rows), rows)


def test_foot_skip_rules_on_constructed_columns():
    ramp = list(np.linspace(150.0, 195.0, 12))
    rows = np.full(200, 40.0)
    # rock (80) / brightening foot / snow 210: moved to the step, row 40 + 12
    np.testing.assert_array_equal(foot_skip(_strip_image(80.0, ramp, 210.0), rows), np.full(200, 52.0))
    # the same strip under a bright sky (230 > strip): a shadow band of the ground, not a foot
    np.testing.assert_array_equal(foot_skip(_strip_image(230.0, ramp, 210.0), rows), rows)
    # a strip with a row at the ground's level (ground between the line and the step): no move
    np.testing.assert_array_equal(foot_skip(_strip_image(80.0, ramp[:5] + [210.0] + ramp[6:], 210.0), rows), rows)
    # a run shorter than 4 % of the width (6 of 200 columns; the rest plain snow from row 40): no move
    img = _strip_image(80.0, ramp, 210.0)
    img[40:, 6:] = _strip_image(80.0, [210.0] * 12, 210.0)[40:, 6:]
    np.testing.assert_array_equal(foot_skip(img, rows), rows)
    np.testing.assert_array_equal(foot_skip(img, rows, run_frac=0.02)[:6], np.full(6, 52.0))
    assert np.array_equal(foot_skip(_strip_image(80.0, ramp, 210.0), rows, depth_px=0), rows)


@pytest.mark.parametrize("polarity", [(220, 170), (170, 220)])
def test_snap_makes_a_slanted_edge_exact(polarity):
    # the one-row staircase of a slanted two-tone edge: the along-line smoothing of the refinement puts
    # a quarter of the columns one row off; the snap to the largest one-row step removes that
    rng = np.random.default_rng(0)
    cols = np.arange(W, dtype=np.float64)
    truth = np.ceil(150.0 + 0.2 * cols)
    img = np.where(np.arange(H)[:, None] >= truth[None, :], float(polarity[1]), float(polarity[0]))
    img = np.clip(img + rng.normal(0.0, 6.0, img.shape), 0, 255).astype(np.uint8)
    exact_on = np.mean(extract_horizon(img).rows == truth)
    exact_off = np.mean(extract_horizon(img, snap_px=0).rows == truth)
    assert exact_on >= 0.95, exact_on
    assert exact_off < 0.9, exact_off


def test_sky_mode_is_untouched_by_the_ground_stages():
    img = _foot_scene(1, step=12.0)
    a = extract_horizon(img, mode="sky")
    b = extract_horizon(img, mode="sky", snap_px=0, foot_depth_px=0)
    assert np.array_equal(a.rows, b.rows)


def _fog_image(strip: list[float], *, fog: float = 219.0, ground: float = 212.0, width: int = 200,
               seed: int = 0) -> np.ndarray:
    """Columns of: uniform (clipped) fog rows 0-39, then the ``strip`` rows, then ground with grain."""
    rng = np.random.default_rng(seed)
    img = np.concatenate([np.full((40, width), fog),
                          np.asarray(strip, dtype=np.float64)[:, None] + rng.normal(0.0, 0.7, (len(strip), width)),
                          ground + rng.normal(0.0, 1.5, (60, width))])
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def test_fog_skip_moves_a_line_in_the_ground_up_to_the_fog():
    # the line on a shading band 8 rows below the end of uniform fog; the rows between look like the
    # ground below the line: they are ground, the boundary is the fog's lower end (row 40)
    strip = [215.0, 213.0, 212.0, 210.0, 212.0, 213.0, 213.0, 209.0]
    rows = np.full(200, 48.0)
    np.testing.assert_array_equal(fog_skip(_fog_image(strip), rows), np.full(200, 40.0))
    # a line already at the fog's end stays
    np.testing.assert_array_equal(fog_skip(_fog_image(strip), np.full(200, 40.0)), np.full(200, 40.0))
    # a strip that is not ground-like (a mountain foot 40 levels darker) is not skipped
    np.testing.assert_array_equal(fog_skip(_fog_image([170.0] * 8), rows), rows)
    # no uniform fog above (a textured bright band): no move
    img = _fog_image(strip)
    img[:40] = np.clip(219.0 + np.random.default_rng(1).normal(0.0, 6.0, (40, 200)), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(fog_skip(img, rows), rows)
    # beyond depth_px: no move
    np.testing.assert_array_equal(fog_skip(_fog_image(strip), rows, depth_px=6), rows)


def test_ground_to_top_keeps_a_wall_that_fills_the_view():
    # rising terrain: a rock edge climbs out of the top of the image at column 200; right of it the
    # ground fills the column (the traced line runs above the image), with broken shading creases at
    # rows 5-6 that the refinement snaps to
    rng = np.random.default_rng(3)
    yy = np.arange(H, dtype=np.float64)[:, None]
    edge = 40.0 - 0.2 * np.arange(W, dtype=np.float64)
    img = np.where(yy >= edge[None, :], 205.0 + 0.05 * yy, 90.0) + rng.normal(0.0, 1.5, (H, W))
    img[5:7, 200:] -= 12.0 * (((np.arange(200, W) // 12) % 2) == 0)[None, :]  # short pieces: no candidate
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    cam = CameraModel.from_fovy(W, H, 45.0)
    pose = _pose_for_row(cam, 30.0)
    on = extract_horizon(img, camera=cam, pose=pose)
    off = extract_horizon(img, camera=cam, pose=pose, ground_to_top=False)
    right = slice(260, W)
    assert np.mean(on.rows[right] == 0.0) >= 0.9
    assert np.mean(off.rows[right] == 0.0) < 0.5  # the scene needs the rule
    truth = np.maximum(np.ceil(edge[:180]), 0.0)
    assert np.mean(np.abs(on.rows[:180] - truth) <= 1.0) >= 0.9


def test_top_rows_fills_columns_with_no_boundary_in_view():
    # columns 0-3: snow texture (180-186) fills the top rows, the line sits on it at rows 1-7;
    # columns 4-5: a darker mountain (172) in rows 0-1 above the snow keeps its boundary at row 2;
    # column 6: a boundary deeper than top_px stays; column 7: already at the top
    rng = np.random.default_rng(5)
    gray = rng.integers(180, 187, (40, 8)).astype(np.uint8)
    gray[0:2, 4:6] = 172
    rows = np.array([1.0, 3.0, 5.0, 7.0, 2.0, 2.0, 12.0, 0.0])
    np.testing.assert_array_equal(top_rows(gray, rows), [0.0, 0.0, 0.0, 0.0, 2.0, 2.0, 12.0, 0.0])
    # one pixel above the line outside the ground's range by more than tol keeps the column
    gray[0, 1] = 196
    np.testing.assert_array_equal(top_rows(gray, rows)[1], 3.0)
    # off, and a too-small image, leave the rows alone
    np.testing.assert_array_equal(top_rows(gray, rows, top_px=0), rows)
    np.testing.assert_array_equal(top_rows(gray[:10], rows), rows)
    # the top_px edge (8 moves, 9 stays) and fractional rows (rounded, like the other stages)
    gray = rng.integers(180, 187, (40, 3)).astype(np.uint8)
    np.testing.assert_array_equal(top_rows(gray, [8.0, 9.0, 8.4]), [0.0, 9.0, 0.0])
    sky = gray.copy()
    sky[0:2] = 150  # a darker sky in rows 0-1 over the snow from row 2
    np.testing.assert_array_equal(top_rows(sky, [1.6, 2.0, 2.4]), [1.6, 2.0, 2.4])
    with pytest.raises(ValueError, match="rows must have shape"):
        top_rows(gray, rows[:5])
    with pytest.raises(ValueError, match="finite"):
        top_rows(gray, np.full(3, np.nan))


def test_foot_skip_bridges_stray_columns():
    # sensor noise knocks single columns out of the foot tests; every 8th column here has a ground-level
    # row in the strip, which splits the edge into runs of 7 < 8 columns (4 % of 200): without bridging
    # nothing moves, with it (running median over 2 gap_px + 1 columns) the whole edge does
    ramp = list(np.linspace(150.0, 195.0, 12))
    rows = np.full(200, 40.0)
    img = _strip_image(80.0, ramp, 210.0)
    img[45, 3::8] = 210
    np.testing.assert_array_equal(foot_skip(img, rows, gap_px=0), rows)
    assert np.mean(foot_skip(img, rows) == 52.0) >= 0.99
    # a stray row two columns wide is bridged too, three are not (a real gap in the edge)
    img = _strip_image(80.0, ramp, 210.0)
    img[45, 3::8] = img[45, 4::8] = 210
    assert np.mean(foot_skip(img, rows) == 52.0) >= 0.99
    img[45, 5::8] = 210
    np.testing.assert_array_equal(foot_skip(img, rows), rows)


def test_run_median_matches_its_reference():
    from arcticnav.vision.horizon import _median_filter_1d

    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 64):
        for half in (1, 2, 3):
            v = rng.integers(-1, 9, n).astype(np.int64)
            ref = [np.median(v[x - r:x + r + 1]) for x in range(n) for r in [min(half, x, n - 1 - x)]]
            np.testing.assert_array_equal(_median_filter_1d(v, half), ref)


def test_fog_skip_bridges_stray_columns():
    rows = np.full(200, 50.0)
    img = _strip_image(219.0, [205.0] * 10, 205.0)
    img[:40, 3::8] = np.arange(40)[:, None] % 7 * 3 + 150  # a textured band above in every 8th column
    np.testing.assert_array_equal(fog_skip(img, rows, gap_px=0), rows)
    assert np.mean(fog_skip(img, rows) == 40.0) >= 0.99


@pytest.mark.parametrize("h,w", [(1, 1), (3, 12), (10, 1), (10, 10), (12, 7), (4, 40)])
@pytest.mark.parametrize("level", [0, 255, None])
def test_ground_stages_on_tiny_and_flat_frames(h, w, level):
    # index bounds of the kernels: tiny frames, all-black / all-white / random, rows at 0 and H - 1
    rng = np.random.default_rng(h * 100 + w)
    g = rng.integers(0, 256, (h, w)).astype(np.uint8) if level is None else np.full((h, w), level, np.uint8)
    for rows in (np.zeros(w), np.full(w, h - 1.0), rng.uniform(0.0, h - 1.0, w)):
        for fn in (fog_skip, foot_skip):
            out = fn(g, rows)
            assert out.shape == (w,) and np.all((out >= 0) & (out <= h - 1))
            if level is not None:
                # nothing to find on a flat frame (frames too small for a stage return the rows as given)
                assert np.array_equal(out, np.round(rows)) or np.array_equal(out, rows)
    res = extract_horizon(np.repeat(g[..., None], 3, axis=2), mode="ground")
    assert res.rows.shape == (w,) and res.mask.shape == (h, w)
    assert np.all((res.rows >= 0) & (res.rows <= h))


def test_skips_reject_bad_input():
    img = _strip_image(80.0, [170.0] * 4, 210.0)
    for fn in (fog_skip, foot_skip):
        rows = np.full(img.shape[1], 40.0)
        rows[7] = np.nan  # was cast to int64's minimum and returned as -9.2e18
        with pytest.raises(ValueError):
            fn(img, rows)
        with pytest.raises(ValueError):
            fn(img, np.zeros(img.shape[1]), gap_px=-1)
        with pytest.raises(ValueError):
            fn(img.astype(np.float32), np.zeros(img.shape[1]))
        with pytest.raises(ValueError):
            fn(img, np.zeros(img.shape[1] + 1))
        with pytest.raises(ValueError):
            fn(np.stack([img] * 3, axis=2), np.zeros(img.shape[1]))
