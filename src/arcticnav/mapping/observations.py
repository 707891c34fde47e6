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

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from arcticnav.mapping.gp import ElevationObs, SlopeObs

FloatArray = NDArray[np.float64]

__all__ = ["LandmarkSelection", "select_landmarks", "landmark_elevations", "grid_slopes", "slope_path_design"]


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
    path_m: ArrayLike | None = None,
    knot_spacing_m: float = 5.0,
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
    path_m : (N,) array_like, optional
        The rover's travelled distance (odometry) when each sample was taken [m]. Adds the attitude-bias
        design to the nodes: knots every ``knot_spacing_m`` of path (the multiples of it next to a
        sample: from below the first to above the last, less those of stretches without samples) and,
        per node, the mean over its samples of their linear-interpolation weights on the knots
        (``SlopeObs.path_knots_m``, ``path_weights``; see :class:`arcticnav.mapping.gp.AttitudeBias`).
        The shared tilt is then modelled, not averaged, so give the white part of the sample variance and
        ``error_correlation=0``.
    knot_spacing_m : float
        Knot spacing of the bias along the path [m] (with ``path_m``). A linear interpolant of an OU
        process of correlation length c between knots d apart keeps ``(1 + exp(-d / c)) / 2`` of its
        variance midway (5 m at 20 m: 0.89), and a node's average over ~10 m of path smooths the rest.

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
    s_path = None
    if path_m is not None:
        s_path = np.array(path_m, dtype=np.float64, copy=True)
        if s_path.shape != (p.shape[0],):
            raise ValueError(f"path_m must have shape ({p.shape[0]},) to match xy, got {s_path.shape}")
        if not np.all(np.isfinite(s_path)):
            raise ValueError("path_m contains NaN or inf (the travelled distance of every sample is needed)")
        if not (math.isfinite(knot_spacing_m) and knot_spacing_m > 0):
            raise ValueError(f"knot_spacing_m must be > 0, got {knot_spacing_m}")
        s_path = s_path[finite]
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
    if s_path is None:
        return SlopeObs(nodes_xy, mean[ok], var_node[ok])
    knots, weights = _path_hat_weights(s_path[sample], inv, uniq.shape[0], count, knot_spacing_m)
    return SlopeObs(nodes_xy, mean[ok], var_node[ok], path_knots_m=knots, path_weights=weights[ok])


def slope_path_design(path_m: ArrayLike, *, knot_spacing_m: float = 5.0) -> tuple[FloatArray, FloatArray]:
    """The attitude-bias design of slope observations that each carry one travelled distance.

    For observations that are already single samples or nodes (e.g. read from a file with a ``path_m``
    column), each row's bias is the linear interpolant of the bias knots at its path distance ``path_m``
    (the rover's odometry distance when it was observed). Returns ``(knots (K,), weights (N, K))`` for
    ``SlopeObs(..., path_knots_m=knots, path_weights=weights)``; :func:`grid_slopes` builds the same for
    grid nodes from their samples. Only the knots next to an observation are kept (a gap in the path adds
    none); ``weights`` is dense, N x K x 8 bytes.
    """
    s = np.array(path_m, dtype=np.float64, copy=True).reshape(-1)
    if s.size == 0:
        raise ValueError("slope_path_design needs at least one path distance")
    if not np.all(np.isfinite(s)):
        raise ValueError("path_m contains NaN or inf (the travelled distance of every observation is needed)")
    if not (math.isfinite(knot_spacing_m) and knot_spacing_m > 0):
        raise ValueError(f"knot_spacing_m must be > 0, got {knot_spacing_m}")
    return _path_hat_weights(s, np.arange(s.size), s.size, np.ones(s.size), knot_spacing_m)


def _path_hat_weights(s: FloatArray, node: NDArray[np.intp], n_nodes: int, count: FloatArray,
                      spacing_m: float) -> tuple[FloatArray, FloatArray]:
    """Knots every ``spacing_m`` of path next to the samples ``s`` and each node's mean hat weights on them.

    ``s`` (P,) is the path distance of each (sample, node) pair and ``node`` (P,) its node; ``count`` the
    samples per node. Only the knots of the regular grid (multiples of ``spacing_m``) that carry weight are
    kept: a stretch of path without slopes (a transit) adds no knots, and the OU prior on the kept ones is
    the exact marginal of the full grid's, so the model is the same. Returns ``knots (K,)`` and
    ``weights (n_nodes, K)``, rows summing to 1.
    """
    k0 = math.floor(float(s.min()) / spacing_m)
    n_grid = max(math.ceil(float(s.max()) / spacing_m), k0 + 1) - k0 + 1
    t = s / spacing_m - k0
    left = np.clip(np.floor(t).astype(np.int64), 0, n_grid - 2)
    frac = t - left
    used, col = np.unique(np.concatenate([left, left + 1]), return_inverse=True)
    col = col.reshape(-1)
    knots = (used + k0).astype(np.float64) * spacing_m
    weights = np.zeros((n_nodes, used.size))
    np.add.at(weights, (node, col[: s.size]), 1.0 - frac)
    np.add.at(weights, (node, col[s.size:]), frac)
    weights /= count[:, None]
    return knots, weights


# ----------------------------------------------------------------------------------------------------
# Camera part (issue 6 item 2): image-plane slopes to world-frame derivative observations, eqs 64-73
# ----------------------------------------------------------------------------------------------------

__all__ += ["project_pixels_to_ground", "image_slopes_to_world", "slope_samples_from_camera"]


def _pixel_rays_world(u_px: NDArray, v_px: NDArray, camera: object, orientation_wxyz: ArrayLike) -> FloatArray:
    """(N, 3) world rays r = q_C K^-1 (u, v, 1) q_C^-1 (thesis eq 71), unit z in the optical frame."""
    from arcticnav.geometry import quat_to_matrix

    x = (np.asarray(u_px, np.float64) - camera.cx_px) / camera.fx_px
    y = (np.asarray(v_px, np.float64) - camera.cy_px) / camera.fy_px
    rays_c = np.stack([x, y, np.ones_like(x)], axis=-1)
    return rays_c @ quat_to_matrix(np.asarray(orientation_wxyz, np.float64)).T


def project_pixels_to_ground(
    u_px: ArrayLike,
    v_px: ArrayLike,
    *,
    camera: object,
    camera_position_m: ArrayLike,
    camera_orientation_wxyz: ArrayLike,
    ground_point_m: ArrayLike,
    ground_normal: ArrayLike = (0.0, 0.0, 1.0),
    max_range_m: float = np.inf,
) -> FloatArray:
    """World points where pixel rays meet the locally planar ground (thesis eqs 70-73).

    The plane passes through ``ground_point_m`` (``x_t``, e.g. the rover's contact point) with normal
    ``ground_normal`` (eq 70: ``n = q_t z q_t^-1``, the rover's up axis; world up by default). For
    each pixel the ray ``r`` (eq 71) gives ``d = -(n.x_C - n.x_t) / (n.r)`` (eq 72, with ``r``
    unnormalised, so ``d`` is a ray parameter) and ``x_P = x_C + d r`` (eq 73).

    Parameters
    ----------
    u_px, v_px : (N,) pixel column, row.
    camera : CameraModel (fx, fy, cx, cy).
    camera_position_m : (3,) optical centre in world ENU [m].
    camera_orientation_wxyz : (4,) optical frame in world ENU (Hamilton).
    ground_point_m : (3,) a point of the ground plane, world ENU [m].
    ground_normal : (3,) plane normal in world ENU (need not be unit).
    max_range_m : points farther than this from the camera are NaN.

    Returns
    -------
    (N, 3) float64 world points [m]; NaN where the ray does not meet the plane in front of the camera.
    """
    rays = _pixel_rays_world(np.ravel(u_px), np.ravel(v_px), camera, camera_orientation_wxyz)
    n = np.asarray(ground_normal, np.float64)
    n = n / np.linalg.norm(n)
    xc = np.asarray(camera_position_m, np.float64).reshape(3)
    xt = np.asarray(ground_point_m, np.float64).reshape(3)
    nr = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        d = -(n @ xc - n @ xt) / nr
    pts = xc + d[:, None] * rays
    bad = ~(d > 0) | (np.linalg.norm(pts - xc, axis=1) > max_range_m)
    pts[bad] = np.nan
    return pts


def image_slopes_to_world(
    slope_deg: ArrayLike,
    u_px: ArrayLike,
    v_px: ArrayLike,
    *,
    camera: object,
    camera_orientation_wxyz: ArrayLike,
    var_deg2: ArrayLike | None = None,
    along_ray_std: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """World-frame derivatives (dz/dx, dz/dy) of image-plane slopes, with propagated covariance.

    The patch is the level plane rolled by the slope ``s`` about the pixel's horizontal ray direction
    (eqs 64-66, with DESIGN.md's slope axis ``r = normalize(ray x up)``): normal ``n = cos(s) up -
    sin(s) r``, so (eqs 68-69) ``dz/dx = -n_x / n_z = tan(s) r_x`` and ``dz/dy = tan(s) r_y``. The
    slope along the ray is not observed and is taken as 0, with standard deviation ``along_ray_std``
    (a tan value) along the horizontal ray direction ``h``. Covariance through the Jacobian
    ``d(dzdxy)/ds = sec^2(s) r``: ``C = sec^4(s) var_s r r^T + along_ray_std^2 h h^T``.

    Parameters
    ----------
    slope_deg : (N,) image-plane slope estimates [deg] (NaN allowed: NaN out).
    u_px, v_px : (N,) pixels.
    camera : CameraModel.
    camera_orientation_wxyz : (4,) optical frame relative to world ENU (or any z-up frame).
    var_deg2 : (N,) or scalar slope variance [deg^2]; None: 0.
    along_ray_std : prior std of the unobserved along-ray derivative [m/m].

    Returns
    -------
    dzdxy : (N, 2) float64 [m/m], world x, y.
    cov : (N, 2, 2) float64 [(m/m)^2].
    """
    s = np.radians(np.ravel(np.asarray(slope_deg, np.float64)))
    rays = _pixel_rays_world(np.ravel(u_px), np.ravel(v_px), camera, camera_orientation_wxyz)
    r = np.stack([rays[:, 1], -rays[:, 0]], axis=-1)  # (ray x up), horizontal, to the right
    with np.errstate(divide="ignore", invalid="ignore"):
        r /= np.linalg.norm(r, axis=-1, keepdims=True)
    h = np.stack([-r[:, 1], r[:, 0]], axis=-1)  # horizontal ray direction (forward)
    t = np.tan(s)
    dzdxy = t[:, None] * r
    var_s = np.zeros_like(s) if var_deg2 is None else np.radians(1.0) ** 2 * np.broadcast_to(
        np.asarray(var_deg2, np.float64), s.shape)
    sec2 = 1.0 + t * t
    cov = (sec2 * sec2 * var_s)[:, None, None] * r[:, :, None] * r[:, None, :]
    cov = cov + along_ray_std**2 * h[:, :, None] * h[:, None, :]
    return dzdxy, cov


def slope_samples_from_camera(
    slope_deg: ArrayLike,
    var_deg2: ArrayLike,
    *,
    camera: object,
    camera_position_m: ArrayLike,
    camera_orientation_wxyz: ArrayLike,
    ground_point_m: ArrayLike,
    ground_normal: ArrayLike = (0.0, 0.0, 1.0),
    stride_px: int = 8,
    min_range_m: float = 1.5,
    max_range_m: float = 15.0,
    along_ray_std: float = 0.1,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A dense (H, W) slope field to world samples ``(xy, dzdxy, var)`` for :func:`grid_slopes`.

    Pixels on a ``stride_px`` grid with finite slope are projected to the ground plane
    (:func:`project_pixels_to_ground`, eqs 70-73) and their slopes turned into world derivatives
    (:func:`image_slopes_to_world`, eqs 64-69); samples outside ``[min_range_m, max_range_m]`` are
    dropped. ``var`` is the diagonal of the propagated covariance, (N, 2) [(m/m)^2].
    """
    field = np.asarray(slope_deg, np.float64)
    var_f = np.broadcast_to(np.asarray(var_deg2, np.float64), field.shape)
    if field.ndim != 2:
        raise ValueError(f"slope field must be (H, W), got {field.shape}")
    vv, uu = np.mgrid[stride_px // 2 : field.shape[0] : stride_px, stride_px // 2 : field.shape[1] : stride_px]
    s = field[vv, uu].ravel()
    var = var_f[vv, uu].ravel()
    u, v = uu.ravel().astype(np.float64), vv.ravel().astype(np.float64)
    ok = np.isfinite(s) & np.isfinite(var)
    u, v, s, var = u[ok], v[ok], s[ok], var[ok]
    pts = project_pixels_to_ground(u, v, camera=camera, camera_position_m=camera_position_m,
                                   camera_orientation_wxyz=camera_orientation_wxyz,
                                   ground_point_m=ground_point_m, ground_normal=ground_normal,
                                   max_range_m=max_range_m)
    rng = np.linalg.norm(pts - np.asarray(camera_position_m, np.float64), axis=1)
    keep = np.isfinite(rng) & (rng >= min_range_m)
    dzdxy, cov = image_slopes_to_world(s[keep], u[keep], v[keep], camera=camera,
                                       camera_orientation_wxyz=camera_orientation_wxyz,
                                       var_deg2=var[keep], along_ray_std=along_ray_std)
    return pts[keep, :2], dzdxy, np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1)
