"""Reference paths for simulated traverses and the built-in pure-pursuit path follower.

The slope-aware controller (thesis 3.3) comes later; this follower only keeps the rover on a given
polyline so that recorded traverses have known, repeatable shapes: ``straight``, ``loop``,
``switchback`` (thesis Figure 46 style) or a CSV of waypoints.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import path_distance, wrap_angle

PATH_KINDS = ("straight", "loop", "switchback")


def straight_path(length_m: float, *, start_xy_m: NDArray, heading_rad: float) -> NDArray[np.float64]:
    """Two-point polyline of ``length_m`` from ``start_xy_m`` along ``heading_rad`` (CCW from east)."""
    d = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    return np.array([start_xy_m, start_xy_m + length_m * d], dtype=np.float64)


def loop_path(length_m: float, *, start_xy_m: NDArray, heading_rad: float, radius_m: float = 12.0) -> NDArray:
    """Counter-clockwise circles of ``radius_m`` starting at ``start_xy_m`` tangent to the heading."""
    turns = length_m / (2.0 * np.pi * radius_m)
    a = np.linspace(0.0, 2.0 * np.pi * turns, max(int(turns * 72), 8) + 1)
    centre = start_xy_m + radius_m * np.array([-np.sin(heading_rad), np.cos(heading_rad)])
    phase = heading_rad - np.pi / 2.0
    return centre + radius_m * np.stack([np.cos(phase + a), np.sin(phase + a)], axis=-1)


def switchback_path(
    length_m: float, *, start_xy_m: NDArray, heading_rad: float, leg_m: float = 60.0, spacing_m: float = 15.0
) -> NDArray[np.float64]:
    """S-shaped back-and-forth legs of ``leg_m`` joined by half circles ``spacing_m`` apart."""
    leg_m = min(leg_m, max(length_m / 3.0, 5.0))
    along = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    left = np.array([-along[1], along[0]])
    r = spacing_m / 2.0
    points = [np.asarray(start_xy_m, dtype=np.float64)]
    travelled, direction, base = 0.0, 1.0, np.asarray(start_xy_m, dtype=np.float64)
    while travelled < length_m:
        end = base + direction * leg_m * along
        points.append(end)
        travelled += leg_m + np.pi * r
        centre = end + r * left
        for a in np.linspace(0.0, np.pi, 13)[1:]:
            points.append(centre - r * np.cos(a) * left + direction * r * np.sin(a) * along)
        base = end + spacing_m * left
        direction = -direction
    return np.array(points)


def read_waypoints(path: str | Path) -> NDArray[np.float64]:
    """Waypoints from a CSV with header columns ``x_m,y_m`` (world ENU metres)."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise ValueError(f"cannot read waypoints {path}: {exc.strerror}") from exc
    try:
        xy = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: expected a CSV with numeric columns x_m,y_m") from exc
    if len(xy) < 2 or not np.all(np.isfinite(xy)):
        raise ValueError(f"{path}: expected at least two finite waypoints")
    return xy


def make_path(
    spec: str, length_m: float, *, start_xy_m: NDArray, heading_rad: float
) -> NDArray[np.float64]:
    """Polyline (N, 2) for a path kind in :data:`PATH_KINDS` or a waypoints CSV file path."""
    start = np.asarray(start_xy_m, dtype=np.float64)
    if spec == "straight":
        return straight_path(length_m, start_xy_m=start, heading_rad=heading_rad)
    if spec == "loop":
        return loop_path(length_m, start_xy_m=start, heading_rad=heading_rad)
    if spec == "switchback":
        return switchback_path(length_m, start_xy_m=start, heading_rad=heading_rad)
    if spec.endswith(".csv") or Path(spec).is_file():
        return read_waypoints(spec)
    raise ValueError(f"unknown path {spec!r}; expected one of {list(PATH_KINDS)} or a waypoints .csv file")


@dataclass
class PurePursuit:
    """Pure-pursuit follower of a polyline: speed and yaw-rate commands from the body pose.

    The follower never goes backwards along the path: it tracks the arc length it has reached.
    """

    path_xy_m: NDArray[np.float64]
    speed_mps: float
    lookahead_m: float = 2.0
    max_yaw_rate_radps: float = 0.8

    def __post_init__(self) -> None:
        self._s = path_distance(self.path_xy_m)
        self._progress_m = 0.0

    @property
    def length_m(self) -> float:
        return float(self._s[-1])

    @property
    def progress_m(self) -> float:
        return self._progress_m

    def _point_at(self, s: float) -> NDArray[np.float64]:
        s = float(np.clip(s, 0.0, self._s[-1]))
        return np.array([np.interp(s, self._s, self.path_xy_m[:, 0]), np.interp(s, self._s, self.path_xy_m[:, 1])])

    def command(self, xy_m: NDArray, yaw_rad: float) -> tuple[float, float]:
        """(v [m/s], omega [rad/s]) towards the lookahead point; (0, 0) at the end of the path."""
        window = np.linspace(self._progress_m, min(self._progress_m + 3.0 * self.lookahead_m, self.length_m), 60)
        pts = np.stack([np.interp(window, self._s, self.path_xy_m[:, i]) for i in (0, 1)], axis=-1)
        self._progress_m = float(window[np.argmin(np.linalg.norm(pts - xy_m, axis=1))])
        if self._progress_m >= self.length_m - 0.3:
            return 0.0, 0.0
        target = self._point_at(self._progress_m + self.lookahead_m)
        dx, dy = target - xy_m
        alpha = np.arctan2(dy, dx) - yaw_rad
        alpha = float(wrap_angle(alpha))
        distance = max(float(np.hypot(dx, dy)), 1e-6)
        speed = self.speed_mps * max(0.3, np.cos(alpha))
        omega = 2.0 * speed * np.sin(alpha) / distance
        return float(speed), float(np.clip(omega, -self.max_yaw_rate_radps, self.max_yaw_rate_radps))
