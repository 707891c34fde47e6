"""Localize one recorded traverse from its sensors alone: the particle filter, then the GPS smoother.

The sensor-only core of ``arcticnav localize`` (:func:`arcticnav.eval.localize_cli.run_localize_cli`) and
of the stack (:func:`arcticnav.pipeline.run_stack`): :func:`arcticnav.localization.particle_filter.localize`
over the frame stream (the causal estimate, as the rover had it live), then
:func:`arcticnav.localization.smoother.fuse_gps` of its odometric trajectory with every fix (the whole-log
estimate). Reads no ``/truth`` topic and writes no file.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from arcticnav.config import LocalizationConfig, load_yaml
from arcticnav.localization.particle_filter import SlamResult, localize
from arcticnav.localization.smoother import GpsFusion, fuse_gps
from arcticnav.types import Frame, GpsFix

__all__ = ["TraverseLocalization", "localization_config", "localize_frames"]


@dataclass(frozen=True)
class TraverseLocalization:
    """What :func:`localize_frames` estimates.

    ``slam``: the filter's output (``trajectory`` live, ``landmarks``, ``diagnostics``, ``odometric``);
    ``fusion``: the GPS fusion of ``slam.odometric`` (``fusion.smoothed`` is the whole-log estimate);
    ``fixes``: every GPS message the frames carried (invalid ones included, in order);
    ``gps_xy_m``: (K, 2) world x, y of the valid fixes [m].
    """

    slam: SlamResult
    fusion: GpsFusion
    fixes: list[GpsFix]
    gps_xy_m: NDArray[np.float64]


def localization_config(config_file: Path | None, *, particles: int | None, gps_sigma_m: float | None,
                        traverse_gps_sigma_m: float) -> LocalizationConfig:
    """The filter's configuration: a YAML file (or the defaults), then the command-line overrides.

    The rated GPS sigma comes from ``gps_sigma_m`` (``--gps-sigma``), else the file, else the traverse's
    own metadata (``gps_sigma_rated_m``, recorded by the simulator or the logger), else the default 10 m.
    """
    cfg = load_yaml(config_file, LocalizationConfig) if config_file is not None else LocalizationConfig()
    update: dict = {}
    if particles is not None:
        if particles < 1:
            raise ValueError(f"--particles must be >= 1, got {particles}")
        update["particles"] = particles
    if gps_sigma_m is not None:
        if not gps_sigma_m > 0:
            raise ValueError(f"--gps-sigma must be positive, got {gps_sigma_m}")
        update["gps_sigma_rated_m"] = gps_sigma_m
    elif config_file is None and math.isfinite(traverse_gps_sigma_m) and traverse_gps_sigma_m > 0:
        update["gps_sigma_rated_m"] = traverse_gps_sigma_m
    return cfg.model_copy(update=update)


def localize_frames(frames: Iterable[Frame], config: LocalizationConfig, *, rng: np.random.Generator,
                    n_frames: int | None = None,
                    on_progress: Callable[[float], None] | None = None) -> TraverseLocalization:
    """Particle filter over ``frames``, then the fixed-interval GPS smoother of its odometric trajectory.

    Parameters
    ----------
    frames : iterable of Frame (e.g. :func:`arcticnav.io.open_traverse`), in time order.
    config : LocalizationConfig.
    rng : the filter's random generator.
    n_frames : number of frames expected, for ``on_progress`` (completed fraction in [0, 1]).

    Raises
    ------
    ValueError
        When the stream holds no frame or no valid GPS fix (the filter's start needs fixes).
    """
    gps: list[NDArray[np.float64]] = []
    fixes: list[GpsFix] = []
    count = [0]
    n = max(int(n_frames or 1), 1)

    def stream() -> Iterable[Frame]:
        for frame in frames:
            count[0] += 1
            gps.extend(f.position_enu_m[:2] for f in frame.gps if f.valid and np.all(np.isfinite(f.position_enu_m)))
            fixes.extend(frame.gps)
            yield frame

    def progress(index: int) -> None:
        if on_progress is not None:
            on_progress(min(1.0, (index + 1) / n))

    result = localize(stream(), config, rng=rng, on_frame=progress)
    if count[0] == 0 or len(result.trajectory) == 0:
        raise ValueError("no camera frames to localize: the traverse holds no decodable image")
    if not gps:
        raise ValueError("no valid GPS fix in the traverse (/gps/fix): the filter needs fixes to place the rover")
    fusion = fuse_gps(result.odometric, fixes, config, compass=result.diagnostics.get("compass"))
    return TraverseLocalization(result, fusion, fixes, np.array(gps, dtype=np.float64).reshape(-1, 2))
