"""End to end: record a short simulated traverse, read it back, check it against the simulation."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.config import CameraConfig, SimConfig, TextureConfig
from arcticnav.geometry import quat_to_euler
from arcticnav.io import ground_truth, open_traverse
from arcticnav.io.geotiff import read_terrain_tif
from arcticnav.sim.record import record_traverse


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("traverse")
    cfg = SimConfig(
        world="plateau", weather="overcast", seed=4, duration_s=4.0,
        camera=CameraConfig(width_px=160, height_px=120, rate_hz=5.0), textures=TextureConfig(size_px=256),
    )
    progress = []
    summary = record_traverse(cfg, out, path="straight", progress=progress.append)
    return cfg, out, summary, progress


def test_counts_and_timing(recorded):
    cfg, out, summary, progress = recorded
    traverse = open_traverse(out)
    frames = list(traverse)
    assert len(frames) == summary.frames == int(cfg.duration_s * cfg.camera.rate_hz) + 1
    t = np.array([f.t_s for f in frames])
    assert np.allclose(np.diff(t), 1.0 / cfg.camera.rate_hz, atol=1e-6)
    fixes = traverse.gps_fixes()
    assert len(fixes) == summary.gps_fixes == int(cfg.duration_s * cfg.gps.rate_hz) + 1
    assert len(traverse.odometry()) == pytest.approx(cfg.duration_s * cfg.odometry.rate_hz, abs=2)
    assert len(traverse.imu()) == pytest.approx(cfg.duration_s * cfg.imu.rate_hz, abs=2)
    assert frames[0].image.shape == (120, 160, 3)
    assert progress[-1] == pytest.approx(1.0)
    assert (out / "terrain.tif").exists() and (out / "traverse.yaml").exists()


def test_truth_follows_the_path_and_the_terrain(recorded):
    cfg, out, summary, _ = recorded
    truths = list(ground_truth(out))
    xyz = np.array([t.base_pose.position_m for t in truths])
    assert np.allclose(xyz, summary.trajectory_xyz_m)
    # A straight path at the cruise speed: the distance grows by about speed * time.
    travelled = np.linalg.norm(xyz[-1, :2] - xyz[0, :2])
    assert 0.7 * cfg.cruise_speed_mps * cfg.duration_s < travelled < 1.05 * cfg.cruise_speed_mps * cfg.duration_s
    heading = np.arctan2(*(summary.path_xy_m[1] - summary.path_xy_m[0])[::-1])
    yaw = quat_to_euler(truths[-1].base_pose.orientation_wxyz)[2]
    assert abs((yaw - heading + np.pi) % (2 * np.pi) - np.pi) < np.radians(5)
    # The body rides on the terrain written beside the bag.
    terrain = read_terrain_tif(out / "terrain.tif")
    ground = terrain.elevation(xyz[:, 0], xyz[:, 1])
    assert np.all(np.abs(xyz[:, 2] - ground - 0.16) < 0.05)
    for t in truths:
        assert t.ground_mask.mean() > 0.4
        assert np.all(np.isfinite(t.slope_deg[t.ground_mask]))
        assert np.all(np.isnan(t.slope_deg[~t.ground_mask]))


def test_gps_errors_are_bounded_and_odometry_moves(recorded):
    cfg, out, _, _ = recorded
    traverse = open_traverse(out)
    truths = list(ground_truth(out))
    fixes = [f for f in traverse.gps_fixes() if f.valid]
    assert fixes
    start = truths[0].base_pose.position_m
    for f in fixes:
        assert np.linalg.norm(f.position_enu_m[:2] - start[:2]) < 6 * cfg.gps.sigma_m
        assert f.covariance_enu_m2[0, 0] == pytest.approx((cfg.gps.sigma_m * f.hdop) ** 2)
    odom = traverse.odometry()
    assert np.linalg.norm(odom[-1].position_m[:2] - odom[0].position_m[:2]) > 1.0


def test_demo_figures_draw_the_traverse(recorded, tmp_path):
    import cv2

    from arcticnav.eval.sim_figures import contact_sheet, traverse_map, truth_panel

    _, out, _, _ = recorded
    for draw, name in ((contact_sheet, "sheet.png"), (traverse_map, "map.png"), (truth_panel, "truth.png")):
        png = draw(out, tmp_path / name)
        image = cv2.imread(str(png))
        assert image is not None and image.shape[0] > 200 and image.shape[1] > 200
        assert image.std() > 10  # not a blank canvas
    # The contact sheet draws the true horizon in red on the frames.
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    red = (sheet[..., 2] > 200) & (sheet[..., 1] < 60) & (sheet[..., 0] < 60)
    assert red.sum() > 100


def test_recorded_traverse_is_a_registered_source(recorded, tmp_path):
    from arcticnav.io import FrameSource, open_source

    _, out, summary, _ = recorded
    source = open_source(out)
    assert isinstance(source, FrameSource)
    assert sum(1 for _ in source) == summary.frames
    with pytest.raises(ValueError, match="not a recognised data source"):
        open_source(tmp_path)


def test_is_complete_only_for_a_cleanly_closed_recording(recorded, tmp_path):
    from arcticnav.io.bag import is_complete

    assert is_complete(recorded[1])
    assert not is_complete(tmp_path / "nowhere")
    half = tmp_path / "half"
    (half / "bag").mkdir(parents=True)
    (half / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (half / "traverse.yaml").write_text("complete: false\n")
    assert not is_complete(half)  # the writer was killed before close()
    (half / "traverse.yaml").write_text("complete: true\n")
    assert is_complete(half)
    (half / "bag" / "metadata.yaml").unlink()
    assert not is_complete(half)  # no bag metadata: a killed writer
