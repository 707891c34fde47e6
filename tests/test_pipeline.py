"""The stack end to end (``arcticnav.pipeline.run_stack``, ``arcticnav run``) on a short simulated traverse.

One 10 s traverse is recorded per module and run through the stack once, with every way to read the truth
made to raise; the tests then check the outputs against the truth (which tests may read).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from arcticnav.config import StackConfig, load_yaml

RUNNER = CliRunner()
SRC = Path(__file__).resolve().parents[1] / "src" / "arcticnav"
#: small and quick: 30 particles, a 40 m margin
FAST = {"localization": {"particles": 30}, "map_margin_m": 40.0}


class _TruthRead(AssertionError):
    pass


def _no_truth(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every way of reading the simulator's truth raise: ground_truth, /truth topics, terrain.tif."""
    import rasterio
    from rosbags.highlevel import AnyReader

    import arcticnav.io
    from arcticnav.io import bag, geotiff

    def refuse(*_args, **_kwargs):
        raise _TruthRead("the stack read ground truth")

    for module, name in ((bag, "ground_truth"), (bag, "_iter_truth"), (arcticnav.io, "ground_truth"),
                         (geotiff, "read_terrain_tif"), (geotiff, "read_dem")):
        monkeypatch.setattr(module, name, refuse)
    real_messages = AnyReader.messages

    def messages(self, connections=None, *args, **kwargs):
        conns = list(self.connections if connections is None else connections)
        if any(c.topic.startswith("/truth") for c in conns):
            raise _TruthRead(f"the stack read {[c.topic for c in conns if c.topic.startswith('/truth')]}")
        return real_messages(self, connections, *args, **kwargs)

    monkeypatch.setattr(AnyReader, "messages", messages)
    real_open = rasterio.open

    def open_(path, *args, **kwargs):
        if Path(str(path)).name == "terrain.tif":
            raise _TruthRead(f"the stack opened {path}")
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(rasterio, "open", open_)


@pytest.fixture(scope="module")
def traverse(tmp_path_factory) -> Path:
    from arcticnav.config import SimConfig
    from arcticnav.sim.record import record_traverse

    out = tmp_path_factory.mktemp("pipe") / "traverse"
    base = SimConfig()
    cfg = base.model_copy(update={"world": "hummocky", "weather": "overcast", "seed": 3, "duration_s": 10.0,
                                  "gps": base.gps.model_copy(update={"model": "white"})})
    record_traverse(cfg, out, path="straight")
    return out


@pytest.fixture(scope="module")
def stack(traverse, tmp_path_factory) -> tuple[Path, dict]:
    from arcticnav.pipeline import STAGES, run_stack

    out = tmp_path_factory.mktemp("pipe_out") / "stack"
    seen: list[tuple[str, float]] = []
    with pytest.MonkeyPatch.context() as mp:
        _no_truth(mp)
        summary = run_stack(traverse, out, config=StackConfig(**FAST),
                            on_progress=lambda stage, f: seen.append((stage, f)))
    assert [s for s in STAGES if any(stage == s for stage, _ in seen)] == list(STAGES)
    assert all(0.0 <= f <= 1.0 for _, f in seen)
    return out, summary


def test_truth_guards_work(traverse):
    """The guards used by the fixture do catch a truth read (else the never-reads-truth test proves nothing)."""
    from arcticnav.io import bag
    from arcticnav.io.geotiff import read_map_tif

    with pytest.MonkeyPatch.context() as mp:
        _no_truth(mp)
        with pytest.raises(_TruthRead):
            next(iter(bag.ground_truth(traverse)))
        with pytest.raises(_TruthRead):
            read_map_tif(traverse / "terrain.tif")
        t = bag.open_traverse(traverse)
        with pytest.raises(_TruthRead), t._reader() as reader:
            list(reader.messages())


def test_outputs_exist_and_parse(stack, traverse):
    from arcticnav.io.bag import open_traverse
    from arcticnav.io.observations import read_elevations, read_slopes
    from arcticnav.io.trajectory import read_landmarks_csv, read_tum

    out, summary = stack
    written = json.loads((out / "summary.json").read_text())
    assert written["outputs"] == summary["outputs"] and written["complete"] is True
    for name in ("trajectory.tum", "trajectory_smoothed.tum", "landmarks.csv", "horizon_rows.npz", "map.tif",
                 "elevations.csv", "slopes.csv", "map.png", "roi_contact_sheet.png", "config.yaml"):
        assert name in summary["outputs"] and (out / name).stat().st_size > 0, name
    n = len(open_traverse(traverse))
    live, smoothed = read_tum(out / "trajectory.tum"), read_tum(out / "trajectory_smoothed.tum")
    assert len(live) == len(smoothed) == n == summary["localization"]["frames"]
    assert len(read_landmarks_csv(out / "landmarks.csv")) == summary["localization"]["landmarks"] > 0
    rows = np.load(out / "horizon_rows.npz")
    assert rows["rows"].shape == (n, int(rows["width_px"])) and rows["t_s"].shape == (n,)
    assert np.all((rows["rows"] >= 0) & (rows["rows"] < int(rows["height_px"])))
    elev = read_elevations(out / "elevations.csv")
    assert len(elev.z) == summary["map"]["elevations"]
    slopes = read_slopes(out / "slopes.csv")
    assert len(slopes.xy) == summary["map"]["slope_nodes"] >= 3 and slopes.path_weights is not None
    assert np.all(np.abs(slopes.dzdxy) < 1.0)  # tan of < 45 deg: the hummocky site is gentle
    cfg = load_yaml(out / "config.yaml", StackConfig)
    assert cfg.localization.particles == 30 and cfg.localization.gps_sigma_rated_m == pytest.approx(10.0)
    assert set(summary["timings_s"]) == {"localize_s", "roi_slopes_s", "map_s", "figures_s"}
    assert summary["skipped"] == {}


def test_map_round_trips_with_the_traverse_crs(stack, traverse):
    from pyproj import CRS

    from arcticnav.geometry import local_crs
    from arcticnav.io.bag import open_traverse
    from arcticnav.io.geotiff import read_map_tif

    out, summary = stack
    m = read_map_tif(out / "map.tif")
    assert CRS.from_wkt(m.crs_wkt) == local_crs(open_traverse(traverse).origin)
    assert m.bounds == pytest.approx(tuple(summary["map"]["bounds"]))
    assert m.resolution_m == pytest.approx(2.0)
    assert m.mean_m.shape == (summary["map"]["cells"][1], summary["map"]["cells"][0])
    assert np.all(np.isfinite(m.mean_m))
    assert m.std_m is not None and np.all(np.isfinite(m.std_m)) and np.all(m.std_m > 0)
    # the path lies inside the map with the margin
    path = np.loadtxt(out / "trajectory_smoothed.tum", comments="#")[:, 1:3]
    xmin, xmax, ymin, ymax = m.bounds
    assert xmin <= path[:, 0].min() - 39 and xmax >= path[:, 0].max() + 39
    assert ymin <= path[:, 1].min() - 39 and ymax >= path[:, 1].max() + 39


def test_map_matches_the_true_terrain_in_the_corridor(stack, traverse):
    from arcticnav.eval.stack import score_stack

    out, _ = stack
    report = score_stack(traverse, out)
    corridor = report["map"]["corridor"]
    assert corridor["cells"] > 50
    # golden bands (measured 0.77 m relief RMS, 6.3 m datum offset from 10 s of 10 m GPS, 100 % coverage)
    assert corridor["relief_rms_m"] < 1.5
    assert abs(corridor["bias_m"]) < 3.0 * report["map"]["datum_sigma_m"]
    assert corridor["coverage_2std"] >= 0.9 and corridor["relief_coverage_2std"] >= 0.8
    # the corridor is where the map is sure: its relief std is below the whole map's
    assert corridor["relief_std_median_m"] < report["map"]["whole_map"]["relief_std_median_m"]
    # the horizon: a few % of the pixels misclassified on overcast hummocky (measured 1.8 %)
    assert report["horizon"]["misclassified_pct_median"] < 5.0
    # the smoothed estimate beats GPS alone
    tr = report["trajectory"]
    assert tr["smoothed"]["rms_xy_m"] < tr["gps_only"]["rms_xy_m"]
    assert (out / "report.json").exists()


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_the_stack_imports_no_sim_or_eval():
    for path in (SRC / "pipeline.py", SRC / "localization" / "traverse.py"):
        bad = {n for n in _imports(path) if n.startswith(("arcticnav.sim", "arcticnav.eval"))}
        assert not bad, f"{path.name} imports {bad}"
    # and transitively: everything run_stack imports, in a fresh interpreter
    code = ("import sys, arcticnav.pipeline, arcticnav.localization.traverse, arcticnav.vision.horizon, "
            "arcticnav.vision.slope, arcticnav.mapping.build, arcticnav.mapping.observations, arcticnav.io.bag, "
            "arcticnav.io.geotiff, arcticnav.io.observations, arcticnav.io.trajectory\n"
            "bad = [m for m in sys.modules if m.startswith(('arcticnav.sim', 'arcticnav.eval'))]\n"
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_pure_pieces():
    from arcticnav.eval.stack import horizon_masks_from_rows
    from arcticnav.geometry import quat_from_euler
    from arcticnav.pipeline import camera_pose, map_bounds
    from arcticnav.types import Pose

    b = map_bounds(np.array([[0.3, -1.0], [10.2, 5.0]]), margin_m=10.0, resolution_m=2.0)
    assert b == (-10.0, 22.0, -12.0, 16.0)
    with pytest.raises(ValueError, match="no finite path"):
        map_bounds(np.full((3, 2), np.nan), margin_m=1.0, resolution_m=1.0)
    # a mount 0.3 m ahead, 0.2 m up: with the body yawed 90 deg, the camera is 0.3 m north of it
    mount = Pose(np.array([0.3, 0.0, 0.2]), np.array([1.0, 0.0, 0.0, 0.0]))
    cam = camera_pose(np.array([1.0, 2.0, 3.0]), quat_from_euler(0.0, 0.0, np.pi / 2), mount)
    assert cam.position_m == pytest.approx([1.0, 2.3, 3.2])
    mask = horizon_masks_from_rows(np.array([0.0, 2.0, np.nan]), 3)
    assert mask.tolist() == [[True, False, False], [True, False, False], [True, True, False]]
    # the placement term: on a plane the windowed form is the linearised one; on a bump it is larger at the top
    from arcticnav.pipeline import filter_attitude_sigma, placement_variance_m2
    from arcticnav.types import Trajectory

    x = np.arange(200) * 2.0
    plane = np.tile(0.1 * x, (50, 1))
    lin = placement_variance_m2(plane, 5.0, 2.0)
    win = placement_variance_m2(plane, 5.0, 2.0, mode="window")
    assert lin[25, 100] == pytest.approx(0.25) and win[25, 100] == pytest.approx(0.25, rel=0.01)
    assert not placement_variance_m2(plane, 0.0, 2.0, mode="window").any()
    xx, yy = np.meshgrid(x - 200.0, x[:100] - 100.0)
    bump = 5.0 * np.exp(-(xx**2 + yy**2) / (2 * 15.0**2))
    assert placement_variance_m2(bump, 8.0, 2.0)[50, 100] == pytest.approx(0.0, abs=1e-6)  # flat top
    assert placement_variance_m2(bump, 8.0, 2.0, mode="window")[50, 100] > 0.5
    with pytest.raises(ValueError, match="placement mode"):
        placement_variance_m2(bump, 8.0, 2.0, mode="cubic")
    att = np.zeros((3, 3, 3))
    att[:, 0, 0], att[:, 1, 1] = np.radians(1.0) ** 2, np.radians(2.0) ** 2
    traj = Trajectory(np.arange(3.0), np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)), attitude_cov_rad2=att)
    assert np.degrees(filter_attitude_sigma(traj)) == pytest.approx(np.sqrt(2.5))
    # landmarks move by the smoothed - live difference at their creation time (the first estimate whose
    # issued-id count exceeds the id)
    from arcticnav.pipeline import landmark_shifts_by_time

    t = np.linspace(0.0, 100.0, 101)
    live = Trajectory(t, np.zeros((101, 3)), np.tile([1.0, 0, 0, 0], (101, 1)))
    drift = np.column_stack([0.1 * t, np.full(101, -2.0), 0.05 * t])  # a drifting difference
    smooth = Trajectory(t, drift, np.tile([1.0, 0, 0, 0], (101, 1)))
    issued = np.zeros(101, np.int64)
    issued[10:], issued[60:], issued[90:] = 5, 8, 12  # ids 0-4 at t = 10 s, 5-7 at 60 s, 8-11 at 90 s
    shifts = landmark_shifts_by_time(np.array([0, 4, 5, 11]), issued, live, smooth)
    assert shifts == pytest.approx(np.array([[1.0, -2.0, 0.5], [1.0, -2.0, 0.5], [6.0, -2.0, 3.0],
                                             [9.0, -2.0, 4.5]]))
    assert landmark_shifts_by_time(np.array([], dtype=np.int64), issued, live, smooth).shape == (0, 3)
    with pytest.raises(ValueError, match="one count per estimate"):
        landmark_shifts_by_time(np.array([0]), issued[:50], live, smooth)


def test_fallback_and_skip_when_landmarks_are_too_few(traverse, tmp_path):
    from arcticnav.pipeline import run_stack

    quick = {**FAST, "frame_stride": 5, "contact_sheet_frames": 0, "min_landmarks": 10**6}
    s = run_stack(traverse, tmp_path / "path", config=StackConfig(**quick))
    assert s["map"]["elevation_source"] == "path" and s["map"]["written"]
    assert "landmark_elevations" in s["skipped"] and "roi_frames" in s["skipped"]
    assert (tmp_path / "path" / "map.tif").exists()
    assert s["roi"]["frames"] == int(np.ceil(s["localization"]["frames"] / 5))
    s = run_stack(traverse, tmp_path / "skip", config=StackConfig(**quick, elevation_fallback="skip"))
    assert not s["map"]["written"] and "landmarks pass the selection" in s["skipped"]["map"]
    assert not (tmp_path / "skip" / "map.tif").exists() and (tmp_path / "skip" / "trajectory.tum").exists()


def test_until_s_truncates_the_log(stack, traverse, tmp_path):
    """``until_s`` = half the log: fewer frames, a shorter path, a smaller map, and the summary says so."""
    from arcticnav.eval.stack import score_map
    from arcticnav.io.trajectory import read_tum
    from arcticnav.pipeline import run_stack

    full_out, full = stack
    t_end = full["localization"]["t_end_s"]
    half = 0.5 * t_end
    with pytest.MonkeyPatch.context() as mp:
        _no_truth(mp)
        s = run_stack(traverse, tmp_path / "half", config=StackConfig(**FAST, until_s=half, frame_stride=2,
                                                                 contact_sheet_frames=0))
    loc, loc_full = s["localization"], full["localization"]
    assert loc["until_s"] == half and loc["t_end_s"] <= half and loc_full["until_s"] is None
    assert 0.4 * loc_full["frames"] <= loc["frames"] <= 0.6 * loc_full["frames"]
    assert loc["gps_fixes"] < loc_full["gps_fixes"]
    assert str(loc["frames"]) in s["skipped"]["after_until_s"] and "until_s" in s["skipped"]["after_until_s"]
    assert read_tum(tmp_path / "half" / "trajectory_smoothed.tum").t_s.max() <= half
    assert 0.3 < loc["path_length_m"] / loc_full["path_length_m"] < 0.7
    assert 0.3 < s["roi"]["odometry_distance_m"] / full["roi"]["odometry_distance_m"] < 0.7
    assert s["roi"]["frames"] == int(np.ceil(loc["frames"] / 2)) and s["map"]["written"]

    def area(b):
        return (b[1] - b[0]) * (b[3] - b[2])

    assert area(s["map"]["bounds"]) < area(full["map"]["bounds"])
    assert s["map"]["slope_samples"] < full["map"]["slope_samples"]
    # the map is scored against the true path driven up to the run's last frame
    half_scores, full_scores = score_map(traverse, tmp_path / "half"), score_map(traverse, full_out)
    assert 0.3 < half_scores["path_length_m"] / full_scores["path_length_m"] < 0.7
    assert half_scores["corridor"]["cells"] < full_scores["corridor"]["cells"]
    assert half_scores["corridor"]["relief_rms_m"] < 2.0


def test_map_without_slopes_and_bad_until_values(traverse, tmp_path):
    from arcticnav.cli import app
    from arcticnav.pipeline import TruncatedTraverse, run_stack

    quick = {**FAST, "frame_stride": 5, "contact_sheet_frames": 0, "until_s": 4.0}
    s = run_stack(traverse, tmp_path / "noslopes", config=StackConfig(**quick, use_slopes=False))
    assert s["map"]["written"] and s["map"]["slope_nodes"] == 0 and s["map"]["attitude_sigma"] is None
    assert "use_slopes" in s["skipped"]["slopes"] and not (tmp_path / "noslopes" / "slopes.csv").exists()
    for bad in (0.0, -3.0, float("nan")):
        with pytest.raises(ValueError, match="until_s"):
            StackConfig(until_s=bad)
    with pytest.raises(ValueError, match="until_s must be a positive"):
        TruncatedTraverse(object(), float("inf"))
    (tmp_path / "bad.yaml").write_text("until_s: -5\n")
    result = RUNNER.invoke(app, ["run", str(traverse), "--out", str(tmp_path / "o"), "--config",
                                 str(tmp_path / "bad.yaml")])
    assert result.exit_code == 1 and "until_s" in result.stderr


def _tiny_traverse(out: Path, *, gps: bool, images: bool) -> Path:
    from arcticnav.io.bag import TraverseWriter
    from arcticnav.types import CameraModel, GeodeticOrigin, GpsFix, Odometry, Pose

    rng = np.random.default_rng(0)
    with TraverseWriter(out, origin=GeodeticOrigin(58.55, -134.45, 1100.0),
                        camera=CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5),
                        camera_in_base=Pose(np.zeros(3), np.array([0.5, -0.5, 0.5, -0.5])), gps_sigma_m=10.0,
                        start_ns=10**18, metadata={}) as w:
        for j in range(4):
            t = 0.5 * j
            w.write_odometry(Odometry(t, np.array([0.3 * t, 0.0, 0.0]), np.array([1.0, 0, 0, 0]), 0.3, 0.0))
            if gps:
                w.write_gps(GpsFix(t, 58.55, -134.45, 1100.0, np.zeros(3), np.diag([100.0, 100.0, 256.0]),
                                   1.0, 1.6))
            if images:
                w.write_image(t, rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    return out


def test_bad_input_errors(tmp_path):
    from arcticnav.cli import app
    from arcticnav.pipeline import StackError, run_stack

    with pytest.raises(ValueError, match="not a traverse"):
        run_stack(tmp_path / "nowhere", tmp_path / "o")
    with pytest.raises(StackError, match="no valid GPS fix"):
        run_stack(_tiny_traverse(tmp_path / "nogps", gps=False, images=True), tmp_path / "o")
    with pytest.raises(ValueError, match="/camera/image/compressed"):
        run_stack(_tiny_traverse(tmp_path / "noimg", gps=True, images=False), tmp_path / "o")
    # the CLI: one line, exit code 1
    for args in (["run", str(tmp_path / "nogps"), "--out", str(tmp_path / "o")],
                 ["run", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]):
        result = RUNNER.invoke(app, args)
        assert result.exit_code == 1, result.output
        lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in result.output
    (tmp_path / "bad.yaml").write_text("frame_stride: 0\n")
    result = RUNNER.invoke(app, ["run", str(tmp_path / "nogps"), "--out", str(tmp_path / "o"),
                                 "--config", str(tmp_path / "bad.yaml")])
    assert result.exit_code == 1 and "frame_stride" in result.stderr


def test_run_command(traverse, tmp_path):
    from arcticnav.cli import app

    (tmp_path / "cfg.yaml").write_text("localization:\n  particles: 20\nframe_stride: 10\nmap_margin_m: 20\n"
                                       "contact_sheet_frames: 2\n")
    result = RUNNER.invoke(app, ["run", str(traverse), "--out", str(tmp_path / "o"), "--config",
                                 str(tmp_path / "cfg.yaml")])
    assert result.exit_code == 0, result.output
    assert "terrain map:" in result.output and (tmp_path / "o" / "map.tif").exists()
    assert load_yaml(tmp_path / "o" / "config.yaml", StackConfig).frame_stride == 10


@pytest.mark.slow
def test_demo_end_to_end(tmp_path):
    """``arcticnav demo`` on a 30 s traverse: simulate, run the stack, score it (about a minute)."""
    from arcticnav.cli import app

    result = RUNNER.invoke(app, ["demo", "--out", str(tmp_path / "demo"), "--duration", "30"])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert report["map"]["written"] and report["map"]["corridor"]["relief_rms_m"] < 2.0
    assert report["trajectory"]["smoothed"]["rms_xy_m"] < 15.0
    assert "horizontal RMS" in result.output
