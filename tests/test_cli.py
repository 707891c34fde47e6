"""The command line: help lists the commands; bad input gives one clear line and exit code 1."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from typer.testing import CliRunner

from arcticnav.cli import app

RUNNER = CliRunner()


def _record(*args: str) -> object:
    return RUNNER.invoke(app, ["sim", "record", *args])


def _one_error_line(result, *fragments: str) -> None:
    assert result.exit_code == 1, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ")
    for fragment in fragments:
        assert fragment in lines[0]
    assert "Traceback" not in result.output


def test_help_lists_commands():
    result = RUNNER.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("demo", "sim"):
        assert command in result.output
    sub = RUNNER.invoke(app, ["sim", "--help"])
    assert "record" in sub.output


def test_unknown_preset(tmp_path):
    _one_error_line(_record("--world", "moon", "--out", str(tmp_path / "t")), "moon")


def test_unknown_weather(tmp_path):
    _one_error_line(_record("--weather", "fog", "--out", str(tmp_path / "t")), "fog")


def test_zero_duration(tmp_path):
    _one_error_line(_record("--duration", "0", "--out", str(tmp_path / "t")), "duration")


def test_missing_dem(tmp_path):
    missing = tmp_path / "nope.tif"
    _one_error_line(_record("--world", str(missing), "--out", str(tmp_path / "t")), "nope.tif")


def test_corrupt_dem(tmp_path):
    bad = tmp_path / "corrupt.tif"
    bad.write_bytes(b"this is not a GeoTIFF" * 10)
    _one_error_line(_record("--world", str(bad), "--out", str(tmp_path / "t")), "corrupt.tif")


def test_all_nan_dem(tmp_path):
    path = tmp_path / "nan.tif"
    with rasterio.open(
        path, "w", driver="GTiff", width=40, height=40, count=1, dtype="float32", crs="EPSG:32607",
        transform=Affine(20.0, 0.0, 500000.0, 0.0, -20.0, 6500000.0), nodata=np.nan,
    ) as dst:
        dst.write(np.full((1, 40, 40), np.nan, dtype=np.float32))
    _one_error_line(_record("--world", str(path), "--out", str(tmp_path / "t")), "nan.tif")


def test_unwritable_output(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    _one_error_line(_record("--duration", "1", "--out", str(blocker / "out")), "a_file")


def test_debug_shows_traceback(tmp_path):
    result = RUNNER.invoke(app, ["--debug", "sim", "record", "--world", "moon", "--out", str(tmp_path / "t")])
    assert result.exit_code != 0
    assert isinstance(result.exception, ValueError)


def test_console_script_exit_code(tmp_path):
    exe = Path(sys.executable).with_name("arcticnav")
    if not exe.exists():
        pytest.skip("console script not installed in this environment")
    proc = subprocess.run(
        [str(exe), "sim", "record", "--world", "moon", "--out", str(tmp_path / "t")],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and proc.stderr.startswith("error: ")


def _snow_scene(path: Path) -> None:
    import cv2

    rng = np.random.default_rng(0)
    image = np.full((120, 160, 3), 235, dtype=np.uint8)
    image[:40] = (150, 170, 200)  # sky above row 40
    image[40:] = np.clip(235 + rng.normal(0, 12, (80, 160, 3)), 0, 255).astype(np.uint8)
    cv2.imwrite(str(path), image[..., ::-1])


def test_horizon_command_writes_mask_and_overlay(tmp_path):
    import cv2

    _snow_scene(tmp_path / "scene.png")
    result = RUNNER.invoke(app, ["horizon", str(tmp_path / "scene.png"), "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    mask = cv2.imread(str(tmp_path / "out" / "scene_mask.png"), cv2.IMREAD_GRAYSCALE)
    assert mask.shape == (120, 160) and set(np.unique(mask)) <= {0, 255}
    assert mask[100].mean() > 200 and mask[10].mean() < 50  # ground below, sky above
    assert (tmp_path / "out" / "scene_overlay.png").exists()


def test_slope_command_writes_float32_field(tmp_path):
    _snow_scene(tmp_path / "scene.png")
    args = ["slope", str(tmp_path / "scene.png"), "--fx", "150", "--fy", "150", "--cx", "79.5", "--cy", "59.5",
            "--out", str(tmp_path / "out")]
    result = RUNNER.invoke(app, args)
    assert result.exit_code == 0, result.output
    field = np.load(tmp_path / "out" / "scene_slope.npy")
    assert field.shape == (120, 160) and field.dtype == np.float32
    assert np.all(np.isnan(field[:30]))  # the sky is not ground


@pytest.mark.parametrize("command", ["horizon", "slope"])
def test_image_commands_reject_unreadable_images(tmp_path, command):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    extra = ["--fx", "1", "--fy", "1", "--cx", "1", "--cy", "1"] if command == "slope" else []
    _one_error_line(RUNNER.invoke(app, [command, str(bad), *extra, "--out", str(tmp_path / "o")]), "bad.png")


def test_map_command_builds_a_geotiff_from_observation_files(tmp_path):
    from arcticnav.io.geotiff import read_map_tif

    rng = np.random.default_rng(1)
    xy = rng.uniform(-30, 30, size=(150, 2))
    z = 0.1 * xy[:, 0] + 0.05 * xy[:, 1]
    np.savetxt(tmp_path / "elev.csv", np.column_stack([xy, z, np.full(150, 0.01)]), delimiter=",",
               header="x_m,y_m,z_m,var_m2", comments="")
    np.savetxt(tmp_path / "slopes.csv", np.column_stack([xy, np.full(150, 0.1), np.full(150, 0.05), np.full(150, 1e-4)]),
               delimiter=",", header="x_m,y_m,dzdx,dzdy,var", comments="")
    args = ["map", "--out", str(tmp_path / "map.tif"), "--bounds", "-20", "20", "-20", "20", "--origin-lat", "58.55",
            "--origin-lon", "-134.45", "--elevations", str(tmp_path / "elev.csv"), "--slopes", str(tmp_path / "slopes.csv"),
            "--resolution", "2"]
    result = RUNNER.invoke(app, args)
    assert result.exit_code == 0, result.output
    m = read_map_tif(tmp_path / "map.tif")
    assert m.mean_m.shape == (20, 20)
    xs = -20 + 2.0 * (np.arange(20) + 0.5)
    ys = 20 - 2.0 * (np.arange(20) + 0.5)
    plane = 0.1 * xs[None, :] + 0.05 * ys[:, None]
    assert np.abs(m.mean_m - plane).max() < 0.05  # a plane is recovered inside the data
    assert np.all(m.std_m > 0) and np.all(m.std_m < 0.5)


def test_map_command_rejects_bad_observation_files(tmp_path):
    (tmp_path / "elev.csv").write_text("x_m,y_m,height\n1,2,3\n")
    args = ["map", "--out", str(tmp_path / "m.tif"), "--bounds", "0", "10", "0", "10", "--origin-lat", "58",
            "--origin-lon", "-134", "--elevations", str(tmp_path / "elev.csv")]
    _one_error_line(RUNNER.invoke(app, args), "z_m")


@pytest.fixture(scope="module")
def short_traverse(tmp_path_factory):
    out = tmp_path_factory.mktemp("loc") / "traverse"
    result = _record("--world", "hummocky", "--weather", "overcast", "--duration", "8", "--path", "straight",
                     "--gps-model", "white", "--out", str(out))
    assert result.exit_code == 0, result.output
    return out


def test_localize_writes_tum_landmarks_and_map(short_traverse, tmp_path):
    from arcticnav.io import ground_truth
    from arcticnav.io.trajectory import read_landmarks_csv, read_tum

    out = tmp_path / "loc"
    result = RUNNER.invoke(app, ["localize", str(short_traverse), "--out", str(out), "--particles", "20"])
    assert result.exit_code == 0, result.output
    est = read_tum(out / "trajectory.tum")
    truth_xy = np.array([t.base_pose.position_m[:2] for t in ground_truth(short_traverse)])
    assert len(est) == len(truth_xy)
    assert np.all(np.isfinite(est.position_m)) and np.allclose(np.linalg.norm(est.orientation_wxyz, axis=1), 1.0, atol=1e-5)
    # 8 s of 1 Hz white GPS at 10 m: the estimate must sit within the GPS error band of the truth
    assert np.mean(np.linalg.norm(est.position_m[:, :2] - truth_xy, axis=1)) < 10.0
    smoothed = read_tum(out / "trajectory_smoothed.tum")  # the whole-log estimate: same frames, same band
    assert np.array_equal(smoothed.t_s, est.t_s) and np.all(np.isfinite(smoothed.position_m))
    assert np.mean(np.linalg.norm(smoothed.position_m[:, :2] - truth_xy, axis=1)) < 10.0
    read_landmarks_csv(out / "landmarks.csv")
    assert (out / "map.png").stat().st_size > 10_000


def test_localize_rejects_bad_input(short_traverse, tmp_path):
    _one_error_line(RUNNER.invoke(app, ["localize", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]))
    _one_error_line(
        RUNNER.invoke(app, ["localize", str(short_traverse), "--out", str(tmp_path / "o"), "--particles", "0"]),
        "--particles",
    )


def test_map_command_models_the_attitude_error_along_the_path(tmp_path):
    from arcticnav.io.geotiff import read_map_tif

    rng = np.random.default_rng(2)
    xy = rng.uniform(-30, 30, size=(150, 2))
    np.savetxt(tmp_path / "elev.csv", np.column_stack([xy, 0.1 * xy[:, 0], np.full(150, 0.01)]), delimiter=",",
               header="x_m,y_m,z_m,var_m2", comments="")
    s = np.arange(0.0, 40.0, 0.5)  # slopes along a straight drive, each with its travelled distance
    cols = np.column_stack([s - 20.0, np.zeros_like(s), np.full(s.size, 0.1), np.zeros_like(s), np.full(s.size, 1e-4), s])
    np.savetxt(tmp_path / "slopes.csv", cols, delimiter=",", header="x_m,y_m,dzdx,dzdy,var,path_m", comments="")
    base = ["map", "--bounds", "-20", "20", "-20", "20", "--origin-lat", "58.55", "--origin-lon", "-134.45",
            "--elevations", str(tmp_path / "elev.csv"), "--slopes", str(tmp_path / "slopes.csv"), "--resolution", "4"]
    for name, extra in (("plain", []), ("att", ["--attitude-sigma-deg", "1.0"])):
        result = RUNNER.invoke(app, [*base, "--out", str(tmp_path / f"{name}.tif"), *extra])
        assert result.exit_code == 0, result.output
    plain, att = read_map_tif(tmp_path / "plain.tif"), read_map_tif(tmp_path / "att.tif")
    assert np.all(att.std_m >= plain.std_m - 1e-6) and np.median(att.std_m / plain.std_m) > 1.01
    _one_error_line(RUNNER.invoke(app, [*base, "--out", str(tmp_path / "x.tif"), "--attitude-sigma-deg", "-1"]),
                    "attitude")
