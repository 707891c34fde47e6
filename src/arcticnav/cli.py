"""Command-line front end (typer). Thin: lazy imports, domain errors become one line and exit code 1.

``arcticnav --debug COMMAND ...`` shows the traceback instead.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    add_completion=False, no_args_is_help=True,
    help="arcticnav: vision-based navigation for low-cost glacier rovers, and its glacier simulator.",
)
sim_app = typer.Typer(no_args_is_help=True, help="Glacier simulator: record traverses with ground truth.")
app.add_typer(sim_app, name="sim")
eval_app = typer.Typer(no_args_is_help=True, help="Thesis experiments on simulated and real data: figures + metrics.json.")
app.add_typer(eval_app, name="eval")

@app.callback()
def _main(
    ctx: typer.Context, debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False
) -> None:
    """arcticnav: vision-based navigation for low-cost glacier rovers, and its glacier simulator."""
    ctx.obj = {"debug": debug}


@contextmanager
def _domain_errors(ctx: typer.Context) -> Iterator[None]:
    """Turn bad input into one clear line on stderr and exit code 1 (a traceback with --debug)."""
    try:
        yield
    except (ValueError, OSError) as exc:
        if (ctx.find_root().obj or {}).get("debug"):
            raise
        message = str(exc) or exc.__class__.__name__
        typer.echo(f"error: {message.splitlines()[0]}", err=True)
        raise typer.Exit(1) from None


@contextmanager
def _progress(description: str) -> Iterator:
    """One progress bar; yields ``update(fraction)``."""
    with _stage_progress() as update:
        update(description, 0.0)
        yield lambda fraction: update(description, fraction)


def _sim_config(
    *, config_file: Path | None, world: str, weather: str, seed: int, duration: float, gps_model: str,
    gps_sigma: float,
):
    from arcticnav.config import SimConfig, load_yaml, weather_preset

    weather_preset(weather)  # validates the name
    base = load_yaml(config_file, SimConfig) if config_file is not None else SimConfig()
    if duration <= 0:
        raise ValueError(f"--duration must be positive, got {duration}")
    if gps_model not in ("white", "markov"):
        raise ValueError(f"--gps-model must be 'white' or 'markov', got {gps_model!r}")
    if gps_sigma < 0:
        raise ValueError(f"--gps-sigma must be >= 0, got {gps_sigma}")
    return base.model_copy(
        update={
            "world": world, "weather": weather, "seed": seed, "duration_s": duration,
            "gps": base.gps.model_copy(update={"model": gps_model, "sigma_m": gps_sigma}),
        }
    )


@sim_app.command("record")
def sim_record(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="output traverse directory")],
    world: Annotated[str, typer.Option(help="terrain preset or GeoTIFF DEM")] = "hummocky",
    weather: Annotated[str, typer.Option(help="clear | overcast | flat_light | whiteout")] = "overcast",
    seed: int = 0,
    duration: Annotated[float, typer.Option(help="seconds of driving")] = 60.0,
    path: Annotated[str, typer.Option(help="straight | loop | switchback | waypoints.csv")] = "switchback",
    gps_model: Annotated[str, typer.Option(help="white | markov")] = "markov",
    gps_sigma: Annotated[float, typer.Option(help="rated GPS 1-sigma per axis [m]")] = 10.0,
    config: Annotated[Path | None, typer.Option(help="YAML SimConfig (CLI options override)")] = None,
    center_lat: Annotated[float | None, typer.Option(help="DEM worlds: centre latitude [deg]")] = None,
    center_lon: Annotated[float | None, typer.Option(help="DEM worlds: centre longitude [deg]")] = None,
    shadows: Annotated[bool, typer.Option(help="cast shadows (3x slower to render)")] = False,
    overwrite: Annotated[bool, typer.Option(help="replace an existing traverse in --out")] = False,
) -> None:
    """Simulate a traverse and write it as a ROS 2 bag (MCAP) + terrain.tif + traverse.yaml."""
    with _domain_errors(ctx):
        from arcticnav.sim.record import load_site, record_traverse

        cfg = _sim_config(
            config_file=config, world=world, weather=weather, seed=seed, duration=duration,
            gps_model=gps_model, gps_sigma=gps_sigma,
        )
        site = load_site(cfg.world, seed=cfg.seed, center_lat_deg=center_lat, center_lon_deg=center_lon)
        with _progress(f"recording {cfg.world} / {cfg.weather}") as update:
            summary = record_traverse(
                cfg, out, path=path, overwrite=overwrite, progress=update, site=site, shadows=shadows
            )
        typer.echo(
            f"wrote {summary.frames} frames, {summary.gps_fixes} GPS fixes, {summary.distance_m:.1f} m "
            f"driven to {summary.out_dir}"
        )


@contextmanager
def _stage_progress() -> Iterator:
    """One rich progress bar per stage; yields ``update(stage, fraction)``."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    with Progress(
        TextColumn("{task.description:<14}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(), TimeRemainingColumn(), transient=False,
    ) as bar:
        tasks: dict[str, object] = {}

        def update(stage: str, fraction: float) -> None:
            if stage not in tasks:
                for earlier in tasks.values():  # a new stage: the earlier ones are done
                    bar.update(earlier, completed=1.0)
                tasks[stage] = bar.add_task(stage, total=1.0)
            bar.update(tasks[stage], completed=fraction)

        yield update
        for task in tasks.values():
            bar.update(task, completed=1.0)


def _stack_config(config_file: Path | None):
    from arcticnav.config import StackConfig, load_yaml

    return StackConfig() if config_file is None else load_yaml(config_file, StackConfig)


def _echo_stack_summary(summary: dict, out: Path) -> None:
    loc, roi, mp = summary["localization"], summary["roi"], summary["map"]
    typer.echo(f"localization: {loc['frames']} poses, {loc['landmarks']} landmarks, {loc['gps_fixes']} GPS fixes "
               f"-> {out}/trajectory.tum, trajectory_smoothed.tum, landmarks.csv")
    typer.echo(f"region of interest: {roi['frames']} frames ({roi['degraded_frames']} degraded) -> horizon_rows.npz, "
               "roi_contact_sheet.png")
    if mp.get("written"):
        typer.echo(f"terrain map: {mp['cells'][0]} x {mp['cells'][1]} cells of {mp['resolution_m']:g} m from "
                   f"{mp['elevations']} elevations ({mp['elevation_source']}) and {mp['slope_nodes']} slope nodes "
                   f"-> map.tif, map.png, elevations.csv, slopes.csv")
    for what, why in summary.get("skipped", {}).items():
        typer.echo(f"skipped {what}: {why}", err=True)
    t = summary["timings_s"]
    typer.echo("timings [s]: " + ", ".join(f"{k.removesuffix('_s')} {v:.1f}" for k, v in t.items()))


@app.command("run")
def run_stack_command(
    ctx: typer.Context,
    traverse: Annotated[Path, typer.Argument(help="recorded traverse (folder with traverse.yaml, or the bag)")],
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("out/run"),
    config_file: Annotated[Path | None, typer.Option("--config", help="StackConfig YAML")] = None,
) -> None:
    """The whole stack on a recorded traverse: localization, region of interest, slopes, terrain map."""
    with _domain_errors(ctx):
        from arcticnav.pipeline import run_stack

        cfg = _stack_config(config_file)
        with _stage_progress() as update:
            summary = run_stack(traverse, out, config=cfg, on_progress=update)
        _echo_stack_summary(summary, out)


@app.command()
def demo(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("out/demo"),
    duration: Annotated[float, typer.Option(help="seconds of driving")] = 60.0,
    world: str = "hummocky",
    weather: str = "overcast",
    seed: int = 0,
    config_file: Annotated[Path | None, typer.Option("--config", help="StackConfig YAML for the stack run")] = None,
) -> None:
    """The main job on the embedded default world: simulate a traverse, run the stack on it, score it."""
    with _domain_errors(ctx):
        import time

        from arcticnav.eval.sim_figures import contact_sheet, traverse_map
        from arcticnav.eval.stack import report_table, score_stack
        from arcticnav.pipeline import run_stack
        from arcticnav.sim.record import record_traverse

        t0 = time.perf_counter()
        cfg = _sim_config(
            config_file=None, world=world, weather=weather, seed=seed, duration=duration, gps_model="markov",
            gps_sigma=10.0,
        )
        stack_cfg = _stack_config(config_file)
        traverse = out / "traverse"
        with _progress(f"simulating {cfg.duration_s:.0f} s on {cfg.world} / {cfg.weather}") as update:
            summary = record_traverse(cfg, traverse, path="switchback", overwrite=True, progress=update)
        sheet = contact_sheet(traverse, out / "contact_sheet.png")
        top = traverse_map(traverse, out / "map.png")
        typer.echo(f"traverse: {traverse} ({summary.frames} frames, {summary.distance_m:.1f} m); "
                   f"truth figures: {sheet}, {top}")
        stack_out = out / "stack"
        with _stage_progress() as update:
            stack_summary = run_stack(traverse, stack_out, config=stack_cfg, on_progress=update)
        _echo_stack_summary(stack_summary, stack_out)
        with _progress("scoring against the truth") as update:
            report = score_stack(traverse, stack_out, out_path=out / "report.json")
            update(1.0)
        typer.echo(report_table(report))
        typer.echo(f"report: {out / 'report.json'} (demo took {time.perf_counter() - t0:.0f} s)")


@app.command()
def horizon(
    ctx: typer.Context,
    images: Annotated[list[Path], typer.Argument(help="image files (any size, RGB or grey)")],
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    mode: Annotated[str, typer.Option(help="ground (traversable foreground) | sky (skyline)")] = "ground",
) -> None:
    """Horizon-line extraction (thesis 3.1.4): <stem>_mask.png (255 = below the horizon), <stem>_overlay.png."""
    with _domain_errors(ctx):
        from arcticnav.eval.roi import run_horizon_cli

        if mode not in ("ground", "sky"):
            raise ValueError(f"--mode must be 'ground' or 'sky', got {mode!r}")
        written = run_horizon_cli(images, mode, out)
        typer.echo(f"wrote {len(written)} files to {out}")


@app.command()
def slope(
    ctx: typer.Context,
    images: Annotated[list[Path], typer.Argument(help="image files")],
    fx: Annotated[float, typer.Option(help="focal length x [px]")],
    fy: Annotated[float, typer.Option(help="focal length y [px]")],
    cx: Annotated[float, typer.Option(help="principal point x [px]")],
    cy: Annotated[float, typer.Option(help="principal point y [px]")],
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    roll_deg: Annotated[float, typer.Option(help="camera roll relative to gravity [deg]")] = 0.0,
    pitch_deg: Annotated[float, typer.Option(help="camera pitch relative to gravity, + down [deg]")] = 0.0,
) -> None:
    """Dense image-plane slope from texture (thesis 3.2.3): <stem>_slope.npy (deg, NaN off ground), overlay."""
    with _domain_errors(ctx):
        from arcticnav.eval.slope import run_slope_cli

        written = run_slope_cli(
            images, fx=fx, fy=fy, cx=cx, cy=cy, roll_deg=roll_deg, pitch_deg=pitch_deg, out_dir=out
        )
        typer.echo(f"wrote {len(written)} files to {out}")


@eval_app.command("roi")
def eval_roi(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("out/eval/roi"),
    images: Annotated[Path | None, typer.Option(help="folder of real photos (with --masks)")] = None,
    masks: Annotated[Path | None, typer.Option(help="folder of masks: PNG 255 = ground, or row-per-column txt")] = None,
    mode: Annotated[str, typer.Option(help="mode for the real photos: sky | ground")] = "sky",
    frames: Annotated[int, typer.Option(help="frames per simulated site")] = 100,
) -> None:
    """Region of interest (thesis 3.1.5, Figure 24, Table 2): HL and the five baselines."""
    with _domain_errors(ctx):
        from arcticnav.eval.roi import run_roi_eval

        if (images is None) != (masks is None):
            raise ValueError("--images and --masks go together")
        run_roi_eval(out, images=images, masks=masks, mode=mode, n_frames=frames)
        typer.echo(f"wrote {out / 'metrics.json'}")


@eval_app.command("slope")
def eval_slope(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("out/eval/slope"),
    frames: Annotated[int, typer.Option(help="frames per site and weather")] = 100,
) -> None:
    """Slope from texture (thesis 3.2.3, Figures 30 and 34): accuracy per method, site and range."""
    with _domain_errors(ctx):
        from arcticnav.eval.slope import run_slope_eval

        run_slope_eval(out, n_frames=frames)
        typer.echo(f"wrote {out / 'metrics.json'}")


@eval_app.command("terrain")
def eval_terrain(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("out/eval/terrain"),
    preset: Annotated[str, typer.Option(help="terrain preset for the simulated site")] = "undulating",
    dem: Annotated[Path | None, typer.Option(help="a real DEM (GeoTIFF) instead of the preset")] = None,
    radar: Annotated[Path | None, typer.Option(help="South Glacier radar survey .shp (with --dem)")] = None,
    resolution: Annotated[float, typer.Option(help="map cell size [m]")] = 2.0,
) -> None:
    """Terrain map (thesis Table 7, Figures 52-57): trimesh vs GP landmarks vs GP landmarks + slopes."""
    with _domain_errors(ctx):
        from arcticnav.eval.terrain import run_radar_eval, run_terrain_eval

        if radar is not None and dem is None:
            raise ValueError("--radar needs --dem (the DEM the survey is scored against)")
        run_terrain_eval(
            out, preset=preset, dem_path=None if dem is None else str(dem), resolution_m=resolution
        )
        if radar is not None:
            run_radar_eval(out / "radar", survey_path=radar, dem_path=dem)
        typer.echo(f"wrote {out / 'metrics.json'}")


@app.command()
def localize(
    ctx: typer.Context,
    traverse: Annotated[Path, typer.Argument(help="recorded traverse (folder with traverse.yaml, or the bag)")],
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("out/localize"),
    particles: Annotated[int | None, typer.Option(help="particles (default: the config's, 100)")] = None,
    gps_sigma: Annotated[float | None, typer.Option(help="rated GPS sigma at HDOP 1 [m] (default: the traverse's)")] = None,
    config_file: Annotated[Path | None, typer.Option("--config", help="LocalizationConfig YAML")] = None,
    seed: Annotated[int, typer.Option(help="random seed of the particle filter")] = 0,
) -> None:
    """GPS-fused particle-filter SLAM (thesis ch. 4): trajectory.tum, landmarks.csv, map.png."""
    with _domain_errors(ctx):
        from arcticnav.eval.localize_cli import run_localize_cli

        with _progress("localize") as bar:
            summary = run_localize_cli(traverse, out, particles=particles, gps_sigma_m=gps_sigma,
                                       config_file=config_file, seed=seed, on_progress=bar)
        typer.echo(f"wrote {out}/trajectory.tum ({summary['frames']} poses), landmarks.csv "
                   f"({summary['landmarks']} landmarks), map.png")


@eval_app.command("features")
def eval_features(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("out/eval/features"),
    frames: Annotated[int, typer.Option(help="frame pairs per site")] = 15,
    seed: Annotated[int, typer.Option(help="simulation seed")] = 0,
) -> None:
    """Glacial features (thesis Tables 4 and 5, Figure 41): raw vs CLAHE, per detector."""
    with _domain_errors(ctx):
        from arcticnav.eval.features import run_features_eval

        if frames < 1:
            raise ValueError(f"--frames must be >= 1, got {frames}")
        with _progress("eval features") as bar:
            run_features_eval(out, frames_per_site=frames, seed=seed, on_progress=lambda fraction, _msg: bar(fraction))
        typer.echo(f"wrote {out / 'metrics.json'}")


@eval_app.command("localization")
def eval_localization(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="output directory")] = Path("out/eval/localization"),
    particles: Annotated[int, typer.Option(help="SLAM particles")] = 100,
    quick: Annotated[bool, typer.Option(help="short traverses: a smoke run of a few minutes")] = False,
    gps_model: Annotated[list[str] | None, typer.Option(help="white and/or markov (repeatable)")] = None,
    seed: Annotated[int, typer.Option(help="random seed")] = 0,
    resume: Annotated[bool, typer.Option(help="re-use the estimates saved in OUT by an earlier run")] = False,
    cache: Annotated[Path, typer.Option(help="where the recorded traverses are cached")] = Path("out/loc_traverses"),
    camera_hz: Annotated[float, typer.Option(help="camera rate of the recordings [Hz]")] = 2.0,
) -> None:
    """Localization (thesis Figures 43-47, Table 6): SLAM vs GPS only, dead reckoning, an EKF, smoothers."""
    with _domain_errors(ctx):
        from arcticnav.eval.localization import run_localization_eval

        run_localization_eval(out, particles=particles, quick=quick, seed=seed, resume=resume, cache_dir=cache,
                              gps_models=tuple(gps_model or ("white", "markov")), on_progress=typer.echo,
                              camera_rate_hz=camera_hz)
        typer.echo(f"wrote {out / 'metrics.json'}")


@app.command("map")
def build_map(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", help="output GeoTIFF (band 1 mean, band 2 std)")],
    bounds: Annotated[tuple[float, float, float, float], typer.Option(help="xmin xmax ymin ymax [m]")],
    origin_lat: Annotated[float, typer.Option(help="geodetic origin of the world frame [deg]")],
    origin_lon: Annotated[float, typer.Option(help="geodetic origin of the world frame [deg]")],
    elevations: Annotated[Path | None, typer.Option(help="CSV or Parquet: x_m,y_m,z_m,var_m2")] = None,
    slopes: Annotated[Path | None, typer.Option(help="CSV or Parquet: x_m,y_m,dzdx,dzdy,var")] = None,
    resolution: Annotated[float, typer.Option(help="cell size [m]")] = 1.0,
    lengthscale: Annotated[float, typer.Option(help="kernel length scale [m] (thesis: sqrt(315))")] = 17.7,
    variance: Annotated[float, typer.Option(help="kernel variance [m^2]")] = 10.0,
    optimize: Annotated[bool, typer.Option(help="fit the hyperparameters first (eq 75)")] = False,
    origin_alt: Annotated[float, typer.Option(help="altitude of world z = 0 [m]")] = 0.0,
    tiled: Annotated[bool, typer.Option(help="tiled solver on dask.distributed (large maps)")] = False,
    scheduler: Annotated[str | None, typer.Option(help="dask scheduler address (default: a LocalCluster)")] = None,
    workers: Annotated[int, typer.Option(help="LocalCluster workers with --tiled")] = 2,
    tile_m: Annotated[float, typer.Option(help="tile core side with --tiled [m]")] = 500.0,
    config_file: Annotated[Path | None, typer.Option("--config", help="MappingConfig YAML (options override it)")] = None,
    attitude_sigma_deg: Annotated[float | None, typer.Option(
        help="model the rover's attitude error in the slopes: per-axis std [deg] (needs a path_m column)")] = None,
    attitude_corr_m: Annotated[float, typer.Option(help="correlation length of that error along the path [m]")] = 20.0,
) -> None:
    """Gaussian-process terrain map (thesis ch. 5) from elevation and slope observation files."""
    with _domain_errors(ctx):
        import numpy as np

        from arcticnav.config import MappingConfig, load_yaml
        from arcticnav.io.geotiff import write_map_tif
        from arcticnav.io.observations import read_elevations, read_slopes
        from arcticnav.mapping.build import build_map as build
        from arcticnav.types import GeodeticOrigin

        if elevations is None:
            raise ValueError("--elevations is required (the map's mean is fitted to elevation observations)")
        base = load_yaml(config_file, MappingConfig) if config_file is not None else MappingConfig()
        cfg = base.model_copy(update={
            "variance_m2": variance, "lengthscale_m": lengthscale, "optimize": optimize, "resolution_m": resolution,
            "tiled": tiled, "scheduler": scheduler, "n_workers": workers, "tile_m": tile_m,
        })
        if attitude_sigma_deg is not None:
            if not 0.0 < attitude_sigma_deg < 45.0:
                raise ValueError(f"--attitude-sigma-deg must be in (0, 45), got {attitude_sigma_deg}")
            cfg = cfg.model_copy(update={"attitude_sigma": float(np.tan(np.radians(attitude_sigma_deg))),
                                         "attitude_corr_m": attitude_corr_m})
        cfg = MappingConfig.model_validate(cfg.model_dump())  # re-validate the overrides
        slope_obs = (None if slopes is None else
                     read_slopes(slopes, path_design=cfg.attitude_sigma is not None))  # the design only when used
        grid, _info = build(read_elevations(elevations), slope_obs, bounds, config=cfg)
        mean, std = np.asarray(grid.mean), np.asarray(grid.std)
        write_map_tif(out, mean, std, bounds=bounds, resolution_m=resolution,
                      origin=GeodeticOrigin(origin_lat, origin_lon, origin_alt))
        typer.echo(f"wrote {out} ({mean.shape[1]} x {mean.shape[0]} cells)")


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
