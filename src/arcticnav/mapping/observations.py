"""Map-building observations from SLAM landmarks and world-frame slope estimates (thesis 5.2.1-5.2.2).

This module holds the landmark and slope-grid parts of issue 4, item 3: landmark estimates (mean and
3x3 covariance) become elevation observations by marginalising x, y (eq 63), and world-frame slope
samples are averaged on a regular grid (thesis 5.3: a 5 m grid, samples within 2.5 m of each node).
Projecting image-plane slopes into the world (eqs 64-73) is the camera part and lives elsewhere
(functions named ``*_from_camera`` / ``project_*`` when added); it produces the ``(xy, dzdxy)`` samples
that :func:`grid_slopes` takes.

Pure functions; inputs are never modified.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from arcticnav.mapping.gp import ElevationObs, SlopeObs

FloatArray = NDArray[np.float64]

__all__ = ["LandmarkSelection", "select_landmarks", "landmark_elevations", "grid_slopes"]


@dataclass(frozen=True)
class LandmarkSelection:
    """Filter of landmark estimates for the map (thesis 5.3).

    Attributes
    ----------
    max_sigma_m : float
        Keep landmarks whose 1-sigma ellipsoid lies within this radius: the largest semi-axis,
        sqrt(max eigenvalue of the 3x3 covariance), <= max_sigma_m [m] (thesis: 5 m).
    min_init_range_m : float
        Keep landmarks initialised farther than this from the rover [m] (thesis: 20 m; the near ones are
        many and redundant).
    """

    max_sigma_m: float = 5.0
    min_init_range_m: float = 20.0


def _landmark_arrays(mean_m: ArrayLike, cov_m2: ArrayLike) -> tuple[FloatArray, FloatArray]:
    mean = np.array(mean_m, dtype=np.float64, copy=True)
    cov = np.array(cov_m2, dtype=np.float64, copy=True)
    if mean.ndim != 2 or mean.shape[1] != 3:
        raise ValueError(f"landmark means must have shape (N, 3) [m], got {mean.shape}")
    if cov.shape != (mean.shape[0], 3, 3):
        raise ValueError(f"landmark covariances must have shape ({mean.shape[0]}, 3, 3) [m^2], got {cov.shape}")
    if mean.shape[0] == 0:
        raise ValueError("no landmarks: expected at least one landmark estimate")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ValueError("landmark means or covariances contain NaN or inf")
    return mean, cov


def select_landmarks(
    cov_m2: ArrayLike,
    init_range_m: ArrayLike | None = None,
    *,
    selection: LandmarkSelection = LandmarkSelection(),
) -> NDArray[np.bool_]:
    """Which landmarks enter the map: compact 1-sigma ellipsoid, initialised far enough away.

    Parameters
    ----------
    cov_m2 : (N, 3, 3) array_like
        Landmark position covariances in world ENU [m^2].
    init_range_m : (N,) array_like, optional
        Distance from the rover when each landmark was initialised [m]; None skips that test.
    selection : LandmarkSelection

    Returns
    -------
    (N,) bool ndarray
    """
    cov = np.asarray(cov_m2, dtype=np.float64)
    if cov.ndim != 3 or cov.shape[1:] != (3, 3):
        raise ValueError(f"landmark covariances must have shape (N, 3, 3) [m^2], got {cov.shape}")
    sym = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    largest = np.linalg.eigvalsh(sym)[:, -1]
    keep = np.sqrt(np.maximum(largest, 0.0)) <= selection.max_sigma_m
    keep &= sym[:, 2, 2] > 0
    if init_range_m is not None:
        r = np.asarray(init_range_m, dtype=np.float64)
        if r.shape != (cov.shape[0],):
            raise ValueError(f"init_range_m must have shape ({cov.shape[0]},), got {r.shape}")
        keep &= r > selection.min_init_range_m
    return keep


def landmark_elevations(
    mean_m: ArrayLike,
    cov_m2: ArrayLike,
    init_range_m: ArrayLike | None = None,
    *,
    selection: LandmarkSelection = LandmarkSelection(),
) -> ElevationObs:
    """Elevation observations from landmark estimates by marginalising x, y (thesis eq 63).

    The marginal of a joint Gaussian over (x, y, z) is ``N(mu_z, sigma_z^2)``: the observation is the
    landmark's mean elevation at its mean x, y, with variance ``cov[2, 2]`` (the error-in-variables
    coupling is dropped, as in the thesis; the selection keeps only compact estimates so that the
    neglected horizontal error stays small).

    Parameters
    ----------
    mean_m : (N, 3) array_like
        Landmark means, world ENU [m].
    cov_m2 : (N, 3, 3) array_like
        Landmark covariances [m^2].
    init_range_m : (N,) array_like, optional
        Range from the rover at initialisation [m].
    selection : LandmarkSelection

    Returns
    -------
    ElevationObs
        Of the selected landmarks.

    Raises
    ------
    ValueError
        On bad shapes or values, or when no landmark passes the selection.
    """
    mean, cov = _landmark_arrays(mean_m, cov_m2)
    keep = select_landmarks(cov, init_range_m, selection=selection)
    if not keep.any():
        raise ValueError(
            f"no landmark passes the selection (1-sigma <= {selection.max_sigma_m} m, initialised beyond "
            f"{selection.min_init_range_m} m) out of {mean.shape[0]}"
        )
    return ElevationObs(mean[keep, :2], mean[keep, 2], cov[keep, 2, 2])


def grid_slopes(
    xy: ArrayLike,
    dzdxy: ArrayLike,
    var: ArrayLike,
    *,
    spacing_m: float = 5.0,
    radius_m: float = 2.5,
    origin_xy_m: tuple[float, float] = (0.0, 0.0),
    min_count: int = 1,
    error_correlation: float = 0.0,
) -> SlopeObs:
    """Average world-frame slope samples on a regular grid (thesis 5.3: 5 m grid, 2.5 m radius).

    Every sample within ``radius_m`` of a node ``origin + (i, j) * spacing_m`` contributes to that node's
    mean ``(dz/dx, dz/dy)``. The nodes form a tensor grid, which the scalable GP solver builds per axis.

    Parameters
    ----------
    xy : (N, 2) array_like
        Sample positions, world x, y [m].
    dzdxy : (N, 2) array_like
        Sample slopes as tan values [m/m].
    var : float, (N,) or (N, 2) array_like
        Sample noise variances [(m/m)^2].
    spacing_m, radius_m : float
        Grid spacing and averaging radius [m].
    origin_xy_m : (2,) tuple
        A grid node [m].
    min_count : int
        Nodes with fewer samples are dropped.
    error_correlation : float in [0, 1]
        Correlation rho of the sample errors at one node: the mean's variance is
        ``mean(var) * (rho + (1 - rho) / n)``. 0 treats samples as independent; image-slope errors from
        one frame are correlated (texture, pose), so real data want rho > 0.

    Returns
    -------
    SlopeObs
        One observation per node that has samples, ``dzdxy`` the mean, ``var`` per component.
    """
    p = np.array(xy, dtype=np.float64, copy=True)
    g = np.array(dzdxy, dtype=np.float64, copy=True)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] == 0:
        raise ValueError(f"slope samples xy must have shape (N, 2) with N >= 1, got {p.shape}")
    if g.shape != p.shape:
        raise ValueError(f"slope samples dzdxy must have shape {p.shape} to match xy, got {g.shape}")
    v = np.asarray(var, dtype=np.float64)
    v = np.broadcast_to(v[:, None] if v.ndim == 1 else v, p.shape).astype(np.float64)
    finite = np.all(np.isfinite(p), 1) & np.all(np.isfinite(g), 1) & np.all(np.isfinite(v), 1)
    if np.any(v[finite] <= 0):
        raise ValueError("slope sample variances must be > 0")
    if not (spacing_m > 0 and radius_m > 0):
        raise ValueError(f"spacing_m and radius_m must be > 0, got {spacing_m}, {radius_m}")
    if not 0.0 <= error_correlation <= 1.0:
        raise ValueError(f"error_correlation must be in [0, 1], got {error_correlation}")
    p, g, v = p[finite], g[finite], v[finite]  # NaN samples (off-ground pixels) are skipped
    if p.shape[0] == 0:
        raise ValueError("all slope samples are NaN")
    o = np.asarray(origin_xy_m, dtype=np.float64)
    rel = (p - o) / spacing_m
    base = np.rint(rel).astype(np.int64)
    reach = int(np.ceil(radius_m / spacing_m))
    keys, rows = [], []
    for di in range(-reach, reach + 1):
        for dj in range(-reach, reach + 1):
            node = base + np.array([di, dj])
            d = np.hypot(*(p - (o + node * spacing_m)).T)
            hit = np.flatnonzero(d <= radius_m)
            keys.append(node[hit])
            rows.append(hit)
    node_ij = np.concatenate(keys)
    sample = np.concatenate(rows)
    if sample.size == 0:
        raise ValueError(f"no slope sample lies within {radius_m} m of a grid node")
    uniq, inv = np.unique(node_ij, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    count = np.bincount(inv, minlength=uniq.shape[0]).astype(np.float64)
    mean = np.stack([np.bincount(inv, g[sample, c], uniq.shape[0]) for c in range(2)], axis=1) / count[:, None]
    vmean = np.stack([np.bincount(inv, v[sample, c], uniq.shape[0]) for c in range(2)], axis=1) / count[:, None]
    rho = error_correlation
    var_node = vmean * (rho + (1.0 - rho) / count[:, None])
    ok = count >= min_count
    if not ok.any():
        raise ValueError(f"no grid node has {min_count} or more slope samples")
    nodes_xy = o + uniq[ok] * spacing_m
    return SlopeObs(nodes_xy, mean[ok], var_node[ok])
