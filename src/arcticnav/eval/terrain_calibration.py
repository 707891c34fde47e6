"""Calibration oracle for the terrain map's std (issue 4, "std maps that cover the truth").

The Table 7 experiment (:mod:`arcticnav.eval.terrain`) scores one map's std by its *coverage*, the
fraction of cells whose error is within +-2 std, and asks for 0.9-0.99. For a correctly specified GP the
expected coverage is 0.954, but one map's coverage is one draw of a spatially coherent error field: with
8-37 landmarks along one corridor, a 600 m site and a regional term of 68-129 m plus a random plane tilt,
the far-field error has few effective degrees of freedom, so the fraction can be far from 0.954 even
when the std is exactly right.

:func:`coverage_oracle` measures that spread. Given the observation geometry of one map (positions, noise
variances) and the model the map used (kernel, noise scales, plane prior), it repeatedly

1. draws a terrain from that very model's prior: a plane ``c + g . x`` with ``c ~ N(0, offset_std^2)``,
   ``g ~ N(0, gradient_std^2 I)`` (the eval's plane prior is centred on a zero tilt) plus the GP ``f`` with
   the map's (sum) kernel, sampled *exactly* (dense Cholesky of the joint covariance of the scoring cells,
   the elevation points and the slope rows; values and derivatives jointly, eqs 57-61 via
   :func:`arcticnav.mapping.gp.covariance`);
2. draws observations of it with the model's own noise (``elevation_noise_scale * var`` and
   ``slope_noise_scale * var``; with the round-7 attitude-bias model, ``MapModel.attitude_bias``, the slope
   rows also carry ``u . b(s)``, the bias's knot values drawn from their OU prior and spread over the rows by
   the geometry's path weights, :func:`sample_attitude_bias`);
3. fits :class:`arcticnav.mapping.TerrainGP` with the same hyperparameters (and attitude-bias model) held
   fixed (no ``optimize``);
4. scores coverage and mean z^2 as the eval does, over the whole site, within the landmarks' convex hull
   and outside it.

Nothing here reads a real terrain: the truth of each draw is the draw. The offset draw cannot change the
scores (the map's offset prior is centred on the data's weighted mean, so the map shifts with the terrain),
it is drawn for completeness.

Pure functions; no file I/O (``benchmarks/terrain_calibration.py`` reads the eval's ``metrics.json``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from arcticnav.geometry import path_distance
from arcticnav.mapping.gp import (
    AttitudeBias,
    ElevationObs,
    SlopeObs,
    SquaredExponential,
    SumKernel,
    TerrainGP,
    covariance,
    grid_axes,
)

FloatArray = NDArray[np.float64]
Kernel = SquaredExponential | SumKernel

#: the issue's band for one map's +-2 std coverage
TARGET_BAND: tuple[float, float] = (0.9, 0.99)

__all__ = [
    "TARGET_BAND",
    "MapModel",
    "ObservationGeometry",
    "OracleResult",
    "attitude_slope_noise",
    "band_probability_of_group_mean",
    "cells_for",
    "coverage_oracle",
    "effective_cells",
    "eval_geometries",
    "eval_observations",
    "kernel_from_terms",
    "sample_attitude_bias",
    "sample_prior",
    "summarise",
]


@dataclass(frozen=True)
class ObservationGeometry:
    """Where one map's observations are and how noisy they are said to be (their values are not needed).

    Attributes
    ----------
    elevation_xy : (N, 2) landmark positions [m], N >= 3 (the hull needs a triangle)
    elevation_var : (N,) stated elevation noise variances [m^2] (eq 63's marginal sigma_z^2)
    slope_xy : (K, 2) slope-node positions [m], or None (landmarks-only map)
    slope_var : (K, 2) stated noise variances of (dz/dx, dz/dy) [(m/m)^2], or None
    path_knots_m : (J,) travelled distances of the attitude-bias knots [m], strictly increasing, or None
    path_weights : (K, J) each node's mean hat weights on the knots (:attr:`SlopeObs.path_weights`), or None;
        the slopes' path design, needed by a :class:`MapModel` with ``attitude_bias``
    """

    elevation_xy: FloatArray
    elevation_var: FloatArray
    slope_xy: FloatArray | None = None
    slope_var: FloatArray | None = None
    path_knots_m: FloatArray | None = None
    path_weights: FloatArray | None = None

    def __post_init__(self) -> None:
        xy = np.array(self.elevation_xy, dtype=np.float64)
        var = np.array(self.elevation_var, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 3:
            raise ValueError(f"elevation_xy must be (N, 2) with N >= 3, got {xy.shape}")
        if var.shape != (xy.shape[0],):
            raise ValueError(f"elevation_var must have shape ({xy.shape[0]},), got {var.shape}")
        if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(var)) and np.all(var > 0)):
            raise ValueError("elevation_xy must be finite and elevation_var finite and > 0")
        object.__setattr__(self, "elevation_xy", xy)
        object.__setattr__(self, "elevation_var", var)
        if (self.slope_xy is None) != (self.slope_var is None):
            raise ValueError("give both slope_xy and slope_var, or neither")
        if self.slope_xy is not None:
            sxy = np.array(self.slope_xy, dtype=np.float64)
            svar = np.array(self.slope_var, dtype=np.float64)
            if sxy.ndim != 2 or sxy.shape[1] != 2 or sxy.shape[0] == 0:
                raise ValueError(f"slope_xy must be (K, 2) with K >= 1, got {sxy.shape}")
            if svar.shape != sxy.shape:
                raise ValueError(f"slope_var must have shape {sxy.shape} (per component), got {svar.shape}")
            if not (np.all(np.isfinite(sxy)) and np.all(np.isfinite(svar)) and np.all(svar > 0)):
                raise ValueError("slope_xy must be finite and slope_var finite and > 0")
            object.__setattr__(self, "slope_xy", sxy)
            object.__setattr__(self, "slope_var", svar)
        if (self.path_knots_m is None) != (self.path_weights is None):
            raise ValueError("give both path_knots_m and path_weights (the slopes' path design), or neither")
        if self.path_knots_m is not None:
            if self.slope_xy is None:
                raise ValueError("path_knots_m / path_weights need slope nodes (slope_xy)")
            knots = np.array(self.path_knots_m, dtype=np.float64).reshape(-1)
            wts = np.array(self.path_weights, dtype=np.float64)
            if knots.size < 2 or not np.all(np.isfinite(knots)) or not np.all(np.diff(knots) > 0):
                raise ValueError("path_knots_m must be >= 2 finite, strictly increasing distances [m]")
            if wts.shape != (self.slope_xy.shape[0], knots.size):
                raise ValueError(f"path_weights must have shape ({self.slope_xy.shape[0]}, {knots.size}), got {wts.shape}")
            if not (np.all(np.isfinite(wts)) and np.all(wts >= 0)):
                raise ValueError("path_weights must be finite and >= 0 (interpolation weights)")
            object.__setattr__(self, "path_knots_m", knots)
            object.__setattr__(self, "path_weights", wts)

    def without_slopes(self) -> ObservationGeometry:
        """The same landmarks, no slope nodes (the landmarks-only map)."""
        return ObservationGeometry(self.elevation_xy, self.elevation_var)

    @property
    def has_path_design(self) -> bool:
        return self.path_weights is not None

    def path_weight_rows(self) -> FloatArray:
        """The knot weights of :meth:`slope_rows` (2K, J): the nodes' weights twice (dz/dx rows, dz/dy rows)."""
        if self.path_weights is None:
            raise ValueError("this geometry has no path design (path_knots_m, path_weights)")
        return np.concatenate([self.path_weights, self.path_weights])

    def slope_obs(self, dzdxy: ArrayLike) -> SlopeObs:
        """The map's :class:`SlopeObs` for node values ``dzdxy`` (K, 2), with the path design if there is one."""
        if self.slope_xy is None:
            raise ValueError("this geometry has no slope nodes")
        path = {} if self.path_weights is None else {"path_knots_m": self.path_knots_m, "path_weights": self.path_weights}
        return SlopeObs(self.slope_xy, np.asarray(dzdxy, dtype=np.float64), self.slope_var, **path)

    @property
    def n_slope_nodes(self) -> int:
        return 0 if self.slope_xy is None else int(self.slope_xy.shape[0])

    def slope_rows(self) -> tuple[FloatArray, FloatArray]:
        """Directional-derivative rows in :meth:`SlopeObs.rows` order: ``(xy (2K, 2), u (2K, 2))``."""
        if self.slope_xy is None:
            return np.zeros((0, 2)), np.zeros((0, 2))
        k = self.slope_xy.shape[0]
        u = np.zeros((2 * k, 2))
        u[:k, 0] = 1.0
        u[k:, 1] = 1.0
        return np.concatenate([self.slope_xy, self.slope_xy]), u


@dataclass(frozen=True)
class MapModel:
    """The model one map used, held fixed by the oracle.

    Attributes
    ----------
    kernel : SquaredExponential or SumKernel
        The fitted kernel (short term + regional term in the eval).
    elevation_noise_scale, slope_noise_scale : float
        Fitted multipliers on the stated noise variances.
    mean_prior_std : (offset_std_m, gradient_std)
        The plane's prior std (``TerrainGP.mean_prior_std``); the prior is centred on a zero tilt
        (``mean_prior_gradient = (0, 0)``, the eval's regional gradient prior).
    attitude_bias : AttitudeBias or None
        The along-path attitude-error model of the slopes (round 7, ``TerrainGP(attitude_bias=)``): the prior
        draw adds the bias ``u . b(s)`` to the slope observations and the map marginalises it. Needs a geometry
        with the slopes' path design (:attr:`ObservationGeometry.path_weights`); ignored without slopes.
    """

    kernel: Kernel
    elevation_noise_scale: float = 1.0
    slope_noise_scale: float = 1.0
    mean_prior_std: tuple[float, float] = (100.0, 0.05)
    attitude_bias: AttitudeBias | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.kernel, (SquaredExponential, SumKernel)):
            raise ValueError(  # noqa: TRY004 (the project raises ValueError on bad input)
                f"kernel must be a SquaredExponential or SumKernel, got {type(self.kernel).__name__}")
        for name in ("elevation_noise_scale", "slope_noise_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"MapModel.{name} must be finite and > 0, got {v!r}")
        mp = tuple(float(v) for v in self.mean_prior_std)
        if len(mp) != 2 or not all(math.isfinite(v) and v > 0 for v in mp):
            raise ValueError(f"mean_prior_std must be (offset_std_m, gradient_std) > 0, got {self.mean_prior_std!r}")
        object.__setattr__(self, "mean_prior_std", mp)
        if self.attitude_bias is not None and not isinstance(self.attitude_bias, AttitudeBias):
            raise ValueError(f"attitude_bias must be an AttitudeBias or None, got {type(self.attitude_bias).__name__}")


@dataclass(frozen=True)
class OracleResult:
    """Per-draw scores of :func:`coverage_oracle` (arrays of length ``n_draws``) and its checks.

    ``coverage*``: fraction of cells with ``|error| <= 2 std``; ``z2*``: mean of ``(error / std)^2``;
    ``site`` is the whole grid, ``hull`` the cells (of the finer hull grid) inside the landmarks' convex
    hull, ``outside`` the site cells outside it. ``n_effective_site``: :func:`effective_cells` of the site
    grid. ``prior_check`` compares the sampled field with the
    kernel (see :func:`sample_prior`); ``std_site_median_m`` is the map's median std over the site.
    """

    coverage_site: FloatArray
    coverage_hull: FloatArray
    coverage_outside: FloatArray
    z2_site: FloatArray
    z2_hull: FloatArray
    z2_outside: FloatArray
    n_site_cells: int
    n_hull_cells: int
    std_site_median_m: float
    std_hull_median_m: float
    n_effective_site: float
    prior_check: dict
    std_scale: float


def kernel_from_terms(terms: list[tuple[float, float]] | tuple[tuple[float, float], ...]) -> Kernel:
    """One SE term or their sum from ``(variance_m2, lengthscale_m)`` pairs (the eval's ``kernel`` lists)."""
    if not terms:
        raise ValueError("kernel_from_terms needs at least one (variance_m2, lengthscale_m) pair")
    parts = [SquaredExponential(float(v), float(l)) for v, l in terms]
    return parts[0] if len(parts) == 1 else SumKernel(tuple(parts))


def eval_observations(terrain: object, config: object) -> tuple[object, float]:
    """Re-run the synthesis of :func:`arcticnav.eval.terrain.run_terrain_eval` on ``terrain`` (the mapped
    site, ``site.drivable``): its path, ``np.random.default_rng(config.seed)``, its landmark and slope models.
    Returns the ``SyntheticObservations`` and the path length [m]."""
    from arcticnav.eval.terrain import s_path, synthesise_observations

    bounds = tuple(float(v) for v in terrain.bounds)  # type: ignore[attr-defined]
    rng = np.random.default_rng(config.seed)  # type: ignore[attr-defined]
    path = s_path(bounds, length_m=config.path_length_m)  # type: ignore[attr-defined]
    obs = synthesise_observations(terrain, path, bounds, rng, landmarks=config.landmarks,  # type: ignore[arg-type, attr-defined]
                                  slopes=config.slopes)  # type: ignore[attr-defined]
    return obs, float(path_distance(path)[-1])


def eval_geometries(terrain: object, config: object) -> dict[float, ObservationGeometry]:
    """The observation geometry of each path fraction of :func:`arcticnav.eval.terrain.run_terrain_eval`
    (:func:`eval_observations`, then the eval's landmark selection and slope gridding). Returns
    ``{fraction: geometry with slopes}``; the landmarks-only map uses :meth:`ObservationGeometry.without_slopes`.
    """
    obs, _ = eval_observations(terrain, config)
    attitude = bool(getattr(config, "attitude_bias_model", False)) and config.slopes.attitude_sigma_deg > 0  # type: ignore[attr-defined]
    spacing = float(getattr(config, "attitude_knot_spacing_m", 5.0))
    out: dict[float, ObservationGeometry] = {}
    for frac in config.fractions:  # type: ignore[attr-defined]
        elev = obs.elevations(frac, config.selection)  # type: ignore[attr-defined]
        sl = (obs.slopes(frac, attitude_model=True, knot_spacing_m=spacing) if attitude  # type: ignore[attr-defined]
              else obs.slopes(frac))  # type: ignore[attr-defined]
        out[float(frac)] = ObservationGeometry(elev.xy, np.asarray(elev.var), sl.xy, np.asarray(sl.var),
                                               sl.path_knots_m, sl.path_weights)
    return out


def _active_bias(geometry: ObservationGeometry, model: MapModel) -> AttitudeBias | None:
    """The model's attitude bias where the geometry has slopes (it then needs their path design), else None."""
    if model.attitude_bias is None or geometry.n_slope_nodes == 0:
        return None
    if not geometry.has_path_design:
        raise ValueError("MapModel.attitude_bias needs a geometry with the slopes' path design "
                         "(ObservationGeometry.path_knots_m, path_weights)")
    return model.attitude_bias


def sample_attitude_bias(bias: AttitudeBias, knots_m: ArrayLike, row_weights: ArrayLike, row_u: ArrayLike,
                         n_draws: int, rng: np.random.Generator) -> tuple[FloatArray, dict]:
    """Exact draws of the attitude bias on the slope rows: ``u_i . (W_i c_x, W_i c_y)``.

    Per world axis the knot values ``c ~ N(0, Sigma_c)``, ``Sigma_c = bias.covariance(knots)`` (the discrete OU
    prior, independent across axes); a row along ``u_i`` with knot weights ``W_i`` gets ``u_ix W_i c_x +
    u_iy W_i c_y``, so the rows' covariance is ``G (I_2 (x) Sigma_c) G^T`` exactly (the map's model).

    Parameters
    ----------
    bias : AttitudeBias
    knots_m : (J,) knot distances [m]
    row_weights : (R, J) knot weights of the rows (:meth:`ObservationGeometry.path_weight_rows`)
    row_u : (R, 2) unit directions of the rows
    n_draws : int >= 1
    rng : numpy Generator

    Returns
    -------
    rows : (n_draws, R) the bias on each row [m/m]
    check : dict, ``bias_knot_std_ratio``: empirical std of the knot values / ``bias.sigma``
    """
    if not isinstance(n_draws, (int, np.integer)) or n_draws < 1:
        raise ValueError(f"n_draws must be an integer >= 1, got {n_draws!r}")
    knots = np.asarray(knots_m, dtype=np.float64).reshape(-1)
    w = np.asarray(row_weights, dtype=np.float64)
    u = np.asarray(row_u, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != knots.size or u.shape != (w.shape[0], 2):
        raise ValueError(f"row_weights must be (R, {knots.size}) and row_u (R, 2), got {w.shape}, {u.shape}")
    chol = np.linalg.cholesky(bias.covariance(knots))
    c = np.einsum("jk,dka->dja", chol, rng.standard_normal((int(n_draws), knots.size, 2)))  # (D, J, 2)
    rows = u[None, :, 0] * (c[:, :, 0] @ w.T) + u[None, :, 1] * (c[:, :, 1] @ w.T)
    return rows, {"bias_knot_std_ratio": float(np.sqrt(np.mean(c**2)) / bias.sigma)}


def attitude_slope_noise(
    obs: object,
    fraction: float,
    slopes: object,
    path_length_m: float,
    n_draws: int,
    rng: np.random.Generator,
    *,
    sample_gradient: ArrayLike | None = None,
) -> FloatArray:
    """Node slope errors drawn from the eval's own noise process, not from the map's white-noise model.

    Per sample, as :func:`arcticnav.eval.terrain.synthesise_observations`: the angle error is the rover's
    attitude tilt at the sample's time (a Gauss-Markov process along the path, ``attitude_sigma_deg`` per
    axis, correlation length ``attitude_corr_m``, on 1 m knots) plus ``sigma_deg`` white; in tan space
    ``tan(theta + d) - tan(theta)``. The samples are then averaged on the eval's slope grid (``obs.slopes``).

    Parameters
    ----------
    obs : SyntheticObservations of :func:`eval_observations` (sample positions and times)
    fraction : path fraction of the map
    slopes : the eval's SlopeSynthesis (``sigma_deg``, ``attitude_sigma_deg``, ``attitude_corr_m``)
    path_length_m : float
    n_draws : int >= 1
    rng : numpy Generator
    sample_gradient : (S, 2) true (dz/dx, dz/dy) at the samples, or None (0: flat ground)

    Returns
    -------
    (n_draws, 2K) node errors in :meth:`SlopeObs.rows` order (all dz/dx, then all dz/dy).
    """
    import dataclasses

    if not isinstance(n_draws, (int, np.integer)) or n_draws < 1:
        raise ValueError(f"n_draws must be an integer >= 1, got {n_draws!r}")
    if not (math.isfinite(path_length_m) and path_length_m > 0):
        raise ValueError(f"path_length_m must be > 0, got {path_length_m!r}")
    xy = np.asarray(obs.slope_xy_m)  # type: ignore[attr-defined]
    t = np.asarray(obs.slope_path_frac) * path_length_m  # type: ignore[attr-defined]
    theta = np.zeros_like(xy) if sample_gradient is None else np.arctan(np.asarray(sample_gradient, dtype=np.float64))
    if theta.shape != xy.shape:
        raise ValueError(f"sample_gradient must have shape {xy.shape}, got {theta.shape}")
    sig = math.radians(slopes.sigma_deg)  # type: ignore[attr-defined]
    att = math.radians(slopes.attitude_sigma_deg)  # type: ignore[attr-defined]
    knots = np.arange(0.0, path_length_m + 1.0, 1.0)
    out = []
    for _ in range(int(n_draws)):
        tilt = np.zeros_like(xy)
        if att > 0:
            phi = math.exp(-1.0 / slopes.attitude_corr_m)  # type: ignore[attr-defined]
            drive = rng.normal(size=(knots.size, 2)) * math.sqrt(1.0 - phi**2)
            proc = np.empty_like(drive)
            proc[0] = rng.normal(size=2)
            for i in range(1, knots.size):
                proc[i] = phi * proc[i - 1] + drive[i]
            proc *= att
            tilt = np.column_stack([np.interp(t, knots, proc[:, 0]), np.interp(t, knots, proc[:, 1])])
        err = np.tan(theta + tilt + sig * rng.normal(size=xy.shape)) - np.tan(theta)
        nodes = dataclasses.replace(obs, slope_dzdxy=err).slopes(fraction)  # type: ignore[call-overload]
        out.append(np.concatenate([nodes.dzdxy[:, 0], nodes.dzdxy[:, 1]]))
    return np.stack(out)


def cells_for(
    geometry: ObservationGeometry,
    bounds: tuple[float, float, float, float],
    resolution_m: float,
    hull_resolution_m: float,
) -> tuple[FloatArray, NDArray[np.bool_], FloatArray]:
    """Scoring cells: the site grid (cell centres, :func:`grid_axes`), which of them lie in the landmarks'
    convex hull, and the cells of a finer grid inside the hull (the hull is 0.2-11 % of the site, a few
    coarse cells only)."""
    from scipy.spatial import Delaunay

    if not (resolution_m > 0 and hull_resolution_m > 0):
        raise ValueError(f"resolutions must be > 0, got {resolution_m}, {hull_resolution_m}")
    tri = Delaunay(geometry.elevation_xy)

    def grid(res: float) -> FloatArray:
        x, y = grid_axes(bounds, res)
        xx, yy = np.meshgrid(x, y)
        return np.column_stack([xx.ravel(), yy.ravel()])

    site = grid(resolution_m)
    in_hull = tri.find_simplex(site) >= 0
    fine = grid(hull_resolution_m)
    hull = fine[tri.find_simplex(fine) >= 0]
    return site, in_hull, hull


def _cholesky_with_jitter(cov: FloatArray, scale: FloatArray, start: float = 1e-9) -> tuple[FloatArray, float]:
    """Cholesky of ``cov + j diag(scale)``, ``j`` raised by 10x until it succeeds (SE covariances of
    smooth terms on dense points are numerically rank-deficient); returns the factor and ``j``."""
    j = start
    while j < 1e-2:
        try:
            return np.linalg.cholesky(cov + np.diag(j * scale)), j
        except np.linalg.LinAlgError:
            j *= 10.0
    raise ValueError("prior covariance is not positive definite even with 1e-2 relative jitter")


def sample_prior(
    kernel: Kernel,
    value_xy: ArrayLike,
    slope_xy: ArrayLike,
    slope_u: ArrayLike,
    n_draws: int,
    rng: np.random.Generator,
    *,
    gradient_std: float,
    offset_std_m: float = 100.0,
) -> tuple[FloatArray, FloatArray, dict]:
    """Exact joint draws of terrain values and directional slopes from the map's prior.

    ``z(x) = c + g . x + f(x)``, ``c ~ N(0, offset_std^2)``, ``g ~ N(0, gradient_std^2 I)``,
    ``f ~ GP(0, kernel)``; slope rows are ``u . grad z = g . u + u . grad f``.

    Parameters
    ----------
    kernel : the GP's kernel
    value_xy : (P, 2) points where the value is drawn [m]
    slope_xy, slope_u : (R, 2) points and unit directions of the slope rows (R may be 0)
    n_draws : int >= 1
    rng : numpy Generator
    gradient_std, offset_std_m : the plane's prior std [m/m], [m]

    Returns
    -------
    values : (n_draws, P) [m]
    slopes : (n_draws, R) [m/m]
    check : dict
        ``jitter`` (relative, used by the Cholesky), ``field_variance_ratio`` (empirical variance of ``f``
        over draws, averaged over the points, / ``kernel.variance``), ``slope_variance_ratio`` (same for the
        slope rows / ``kernel.slope_variance``), ``tilt_std_ratio`` (empirical std of ``g`` / gradient_std).
    """
    vxy = np.asarray(value_xy, dtype=np.float64).reshape(-1, 2)
    sxy = np.asarray(slope_xy, dtype=np.float64).reshape(-1, 2)
    su = np.asarray(slope_u, dtype=np.float64).reshape(-1, 2)
    if sxy.shape != su.shape:
        raise ValueError(f"slope_xy and slope_u must have the same shape, got {sxy.shape} and {su.shape}")
    if not isinstance(n_draws, (int, np.integer)) or n_draws < 1:
        raise ValueError(f"n_draws must be an integer >= 1, got {n_draws!r}")
    if not (math.isfinite(gradient_std) and gradient_std >= 0 and math.isfinite(offset_std_m) and offset_std_m >= 0):
        raise ValueError(f"gradient_std and offset_std_m must be finite and >= 0, got {gradient_std}, {offset_std_m}")
    p, r = vxy.shape[0], sxy.shape[0]
    kvv = covariance(kernel, vxy, vxy)
    blocks = [[kvv]]
    if r:
        kvs = covariance(kernel, vxy, sxy, direction_b=su)
        kss = covariance(kernel, sxy, sxy, direction_a=su, direction_b=su)
        blocks = [[kvv, kvs], [kvs.T, kss]]
    cov = np.block(blocks)
    scale = np.concatenate([np.full(p, kernel.variance), np.full(r, kernel.slope_variance)])
    chol, jitter = _cholesky_with_jitter(cov, scale)
    f = (chol @ rng.standard_normal((p + r, n_draws))).T  # (D, P + R)
    g = rng.normal(0.0, gradient_std, (n_draws, 2)) if gradient_std > 0 else np.zeros((n_draws, 2))
    c = rng.normal(0.0, offset_std_m, n_draws) if offset_std_m > 0 else np.zeros(n_draws)
    values = f[:, :p] + c[:, None] + g @ vxy.T
    slopes = f[:, p:] + g @ su.T
    check = {
        "jitter": jitter,
        "n_draws": int(n_draws),
        "field_variance_ratio": float(np.mean(np.var(f[:, :p], axis=0, ddof=1)) / kernel.variance) if n_draws > 1 else float("nan"),
        "slope_variance_ratio": (float(np.mean(np.var(f[:, p:], axis=0, ddof=1)) / kernel.slope_variance)
                                 if r and n_draws > 1 else float("nan")),
        "tilt_std_ratio": float(np.sqrt(np.mean(g**2)) / gradient_std) if gradient_std > 0 else float("nan"),
    }
    return values, slopes, check


def _gp(model: MapModel, solver: str, domain: tuple[float, float, float, float], max_basis: int,
        bias: AttitudeBias | None = None) -> TerrainGP:
    return TerrainGP(model.kernel, mean="plane", solver=solver, domain=domain,
                     elevation_noise_scale=model.elevation_noise_scale, slope_noise_scale=model.slope_noise_scale,
                     mean_prior_std=model.mean_prior_std, mean_prior_gradient=(0.0, 0.0), max_basis=max_basis,
                     attitude_bias=bias)


def _exact_system(geometry: ObservationGeometry, model: MapModel, cells: FloatArray, jitter: float = 1e-8
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The exact map's linear system: Cholesky factor of the observations' covariance, the cells'
    cross-covariance to them and the cells' mean basis ``h(x)`` and prior variances, all with the marginalised
    plane (Rasmussen & Williams 2006, sec. 2.7): ``y ~ N(H b, K + H B H^T + N)``, ``h = (1, x - x0, y - y0)``
    on value rows, ``(0, u)`` on slope rows, ``x0`` the mean of all row positions (as :class:`TerrainGP`).
    With the model's attitude bias the slope block carries ``G (I_2 (x) Sigma_c) G^T`` too (round 7): row i, j
    ``(u_i . u_j) W_i Sigma_c W_j^T`` (the bias is noise: the cells' cross-covariance does not see it)."""
    sxy, su = geometry.slope_rows()
    xe, ve = geometry.elevation_xy, geometry.elevation_var
    n_e, n_d = xe.shape[0], sxy.shape[0]
    kern = model.kernel
    k_ee = covariance(kern, xe, xe)
    ref = np.concatenate([xe, sxy]).mean(axis=0)
    h = np.zeros((n_e + n_d, 3))
    h[:n_e, 0] = 1.0
    h[:n_e, 1:] = xe - ref
    h[n_e:, 1:] = su
    bvar = np.array([model.mean_prior_std[0] ** 2, model.mean_prior_std[1] ** 2, model.mean_prior_std[1] ** 2])
    hq = np.column_stack([np.ones(cells.shape[0]), cells - ref])
    k_qe = covariance(kern, cells, xe)
    if n_d:
        var_d = np.concatenate([geometry.slope_var[:, 0], geometry.slope_var[:, 1]])  # type: ignore[index]
        k_ed = covariance(kern, xe, sxy, direction_b=su)
        k_dd = covariance(kern, sxy, sxy, direction_a=su, direction_b=su)
        bias = _active_bias(geometry, model)
        if bias is not None:
            w = geometry.path_weight_rows()
            k_dd = k_dd + (su @ su.T) * (w @ bias.covariance(geometry.path_knots_m) @ w.T)
        k = np.block([[k_ee, k_ed], [k_ed.T, k_dd]])
        noise = np.concatenate([model.elevation_noise_scale * ve + jitter * kern.variance,
                                model.slope_noise_scale * var_d + jitter * kern.slope_variance])
        k_q = np.concatenate([k_qe, covariance(kern, cells, sxy, direction_b=su)], axis=1)
    else:
        k = k_ee
        noise = model.elevation_noise_scale * ve + jitter * kern.variance
        k_q = k_qe
    k = k + (h * bvar) @ h.T + np.diag(noise)
    k_q = k_q + (hq * bvar) @ h.T
    return np.linalg.cholesky(k), k_q, hq * np.sqrt(bvar)


def _posterior_means(geometry: ObservationGeometry, model: MapModel, cells: FloatArray, z_obs: FloatArray,
                     s_obs: FloatArray) -> FloatArray:
    """The exact map's posterior mean at ``cells`` for many observation vectors at once, (D, Q).

    The model of :class:`TerrainGP` with ``mean="plane"``, ``mean_prior_std`` and a zero-tilt prior centre
    (:func:`_exact_system`); the prior centre of the offset is the inverse-variance weighted mean of the
    elevations, as the map's. The mean is linear in the observations, so one factorisation serves every draw;
    :func:`coverage_oracle` checks it against ``TerrainGP.fit(...).predict(...)`` on its first draws.
    """
    chol, k_q, _ = _exact_system(geometry, model, cells)
    w = 1.0 / geometry.elevation_var
    b0 = z_obs @ w / w.sum()  # (D,)
    resid = np.concatenate([z_obs - b0[:, None], s_obs], axis=1) if s_obs.shape[1] else z_obs - b0[:, None]
    alpha = np.linalg.solve(chol.T, np.linalg.solve(chol, resid.T))  # (n, D)
    return b0[:, None] + (k_q @ alpha).T


def effective_cells(geometry: ObservationGeometry, model: MapModel, cells: ArrayLike) -> tuple[float, FloatArray]:
    """How many independent cells one map's error field is worth, and the exact posterior std.

    ``n_eff = (tr R)^2 / tr(R^2) = Q^2 / |R|_F^2`` with ``R`` the posterior *correlation* matrix of the
    latent terrain at the ``Q`` cells (the correlation of the standardised errors ``(mean - truth) / std``):
    ``Q`` for independent cells, 1 for one shared error. The share of cells within +-2 std of one map
    varies roughly like a binomial fraction of ``n_eff`` cells (std ``sqrt(0.954 * 0.046 / n_eff)``).

    Returns
    -------
    n_eff : float
    std : (Q,) posterior std [m] (the exact solver's; equals ``TerrainGP(solver="exact").predict`` std)
    """
    q = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    chol, k_q, hq_s = _exact_system(geometry, model, q)
    v = np.linalg.solve(chol, k_q.T)  # (n, Q)
    post = covariance(model.kernel, q, q) + hq_s @ hq_s.T - v.T @ v
    std = np.sqrt(np.maximum(np.diag(post), 0.0))
    r = post / np.outer(std, std)
    return float(q.shape[0] ** 2 / np.sum(r**2)), std


def coverage_oracle(
    geometry: ObservationGeometry,
    model: MapModel,
    bounds: tuple[float, float, float, float],
    rng: np.random.Generator,
    *,
    n_draws: int = 200,
    resolution_m: float = 12.0,
    hull_resolution_m: float = 6.0,
    std_scale: float = 1.0,
    n_checked: int = 2,
    check_scalable: bool = False,
    max_basis: int = 9000,
    slope_noise: ArrayLike | None = None,
) -> OracleResult:
    """Coverage and z^2 of maps built by a correctly specified GP, over draws of the terrain and noise.

    Parameters
    ----------
    geometry : ObservationGeometry
        Positions and stated noise variances of the map's observations.
    model : MapModel
        Kernel, noise scales and plane prior of the map, held fixed (the prior the terrain is drawn from
        and the model the map is fitted with are the same).
    bounds : (xmin, xmax, ymin, ymax)
        The mapped site [m] (also the scalable solver's domain).
    rng : numpy Generator
        Source of the terrain and noise draws.
    n_draws : int >= 1
    resolution_m : float
        Site scoring grid [m] (the eval scores 2-4 m grids; the coverage fraction is a spatial average, so a
        grid finer than the short length scale gives nearly the same figure).
    hull_resolution_m : float
        Grid of the within-hull cells [m].
    std_scale : float
        Multiplies the map's std before scoring (1: as the map states it; a mis-scaled std, e.g. 0.5, is the
        test that the oracle can see miscalibration).
    n_checked : int
        Draws whose map is also built with the public ``TerrainGP(solver="exact").fit(...).predict(...)``;
        the batched posterior means must match it (``prior_check["batch_vs_terrain_gp_max_m"]``).
    check_scalable : bool
        Also build the first draw's map with the eval's solver (``"scalable"``, ``max_basis``) and report its
        std ratio to the exact one and its mean difference (``prior_check["scalable_*"]``).
    max_basis : int
        Scalable solver's basis cap (the eval's 9,000).
    slope_noise : (n_draws, 2K) array_like, optional
        The slope errors to add, in :meth:`SlopeObs.rows` order, instead of white noise of the model's
        variance (e.g. :func:`attitude_slope_noise`: the eval's correlated attitude error; the map still
        assumes the white model: a misspecification test). It is the whole slope error: with it the model's
        attitude bias is not drawn (the map still marginalises it).

    Returns
    -------
    OracleResult
        The std scored is the exact solver's, from ``TerrainGP`` (it does not depend on the observed
        values); the mean of each draw is the exact posterior mean (:func:`_posterior_means`).
    """
    if not (math.isfinite(std_scale) and std_scale > 0):
        raise ValueError(f"std_scale must be finite and > 0, got {std_scale!r}")
    if not isinstance(n_draws, (int, np.integer)) or n_draws < 1:
        raise ValueError(f"n_draws must be an integer >= 1, got {n_draws!r}")
    if not isinstance(n_checked, (int, np.integer)) or n_checked < 0:
        raise ValueError(f"n_checked must be an integer >= 0, got {n_checked!r}")
    b = tuple(float(v) for v in bounds)
    if len(b) != 4 or not (b[1] > b[0] and b[3] > b[2]):
        raise ValueError(f"bounds must be (xmin, xmax, ymin, ymax) with max > min, got {bounds}")
    site, in_hull, hull = cells_for(geometry, b, resolution_m, hull_resolution_m)
    cells = np.concatenate([site, hull])
    n_site, n_hull = site.shape[0], hull.shape[0]
    sxy, su = geometry.slope_rows()
    value_xy = np.concatenate([cells, geometry.elevation_xy])
    values, slopes, check = sample_prior(model.kernel, value_xy, sxy, su, int(n_draws), rng,
                                         gradient_std=model.mean_prior_std[1], offset_std_m=model.mean_prior_std[0])
    truth = values[:, : cells.shape[0]]
    z_true = values[:, cells.shape[0]:]
    z_obs = z_true + rng.standard_normal(z_true.shape) * np.sqrt(model.elevation_noise_scale * geometry.elevation_var)
    k = geometry.n_slope_nodes
    bias = _active_bias(geometry, model)
    s_obs = np.zeros((n_draws, 0))
    if k:
        var_rows = np.concatenate([geometry.slope_var[:, 0], geometry.slope_var[:, 1]])  # type: ignore[index]
        if bias is not None and slope_noise is None:
            b_rows, bcheck = sample_attitude_bias(bias, geometry.path_knots_m, geometry.path_weight_rows(), su,  # type: ignore[arg-type]
                                                  int(n_draws), rng)
            slopes = slopes + b_rows  # the observed rows carry the bias; the truth (values) does not
            check.update(bcheck)
            check["bias_row_variance_ratio"] = float(np.mean(np.var(b_rows, axis=0)) / bias.sigma**2)
        if slope_noise is None:
            s_obs = slopes + rng.standard_normal(slopes.shape) * np.sqrt(model.slope_noise_scale * var_rows)
        else:
            noise = np.asarray(slope_noise, dtype=np.float64)
            if noise.shape != slopes.shape:
                raise ValueError(f"slope_noise must have shape {slopes.shape} (draws, 2 x nodes), got {noise.shape}")
            s_obs = slopes + noise
            check["slope_noise_variance_ratio"] = float(np.mean(noise**2) / np.mean(model.slope_noise_scale * var_rows))

    def observations(d: int) -> tuple[ElevationObs, SlopeObs | None]:
        elev = ElevationObs(geometry.elevation_xy, z_obs[d], geometry.elevation_var)
        sl = None if not k else geometry.slope_obs(np.column_stack([s_obs[d, :k], s_obs[d, k:]]))
        return elev, sl

    means = _posterior_means(geometry, model, cells, z_obs, s_obs)
    std0 = None
    worst = 0.0
    for d in range(max(1, min(n_checked, n_draws))):
        gp = _gp(model, "exact", b, max_basis, bias).fit(*observations(d))
        m, s = gp.predict(cells, return_std=True)
        if std0 is None:
            std0 = np.asarray(s)
        else:  # the posterior std does not depend on the observed values
            check["std_change_between_draws"] = float(np.max(np.abs(s - std0) / std0))
        worst = max(worst, float(np.max(np.abs(m - means[d]))))
    assert std0 is not None
    check["batch_vs_terrain_gp_max_m"] = worst
    if check_scalable:
        gps = _gp(model, "scalable", b, max_basis, bias).fit(*observations(0))
        ms, ss = gps.predict(cells, return_std=True)
        ratio = np.asarray(ss) / std0
        check["scalable_std_ratio_q05_q50_q95"] = [float(v) for v in np.percentile(ratio, [5, 50, 95])]
        check["scalable_mean_rms_diff_m"] = float(np.sqrt(np.mean((ms - means[0]) ** 2)))
        check["scalable_n_basis"] = gps.n_basis
        zs = np.abs(ms - truth[0]) <= 2.0 * np.asarray(ss)
        check["scalable_coverage_site_draw0"] = float(np.mean(zs[:n_site]))
    std = std_scale * std0
    z = (means - truth) / std[None, :]
    inside = np.abs(z) <= 2.0
    nan = np.full(n_draws, np.nan)
    sel_site, sel_hull = slice(0, n_site), slice(n_site, n_site + n_hull)
    out = np.flatnonzero(~in_hull)
    cov_hull = inside[:, sel_hull].mean(axis=1) if n_hull else nan
    z2_hull = (z[:, sel_hull] ** 2).mean(axis=1) if n_hull else nan
    cov_out = inside[:, out].mean(axis=1) if out.size else nan
    z2_out = (z[:, out] ** 2).mean(axis=1) if out.size else nan
    check["coverage_draw0_site"] = float(inside[0, sel_site].mean())
    n_eff, std_exact = effective_cells(geometry, model, site)
    check["effective_cells_std_vs_terrain_gp_max_rel"] = float(np.max(np.abs(std_exact - std0[sel_site]) / std0[sel_site]))
    return OracleResult(
        coverage_site=inside[:, sel_site].mean(axis=1), coverage_hull=cov_hull, coverage_outside=cov_out,
        z2_site=(z[:, sel_site] ** 2).mean(axis=1), z2_hull=z2_hull, z2_outside=z2_out,
        n_site_cells=int(n_site), n_hull_cells=int(n_hull),
        std_site_median_m=float(np.median(std[sel_site])),
        std_hull_median_m=float(np.median(std[sel_hull])) if n_hull else float("nan"),
        n_effective_site=n_eff, prior_check=check, std_scale=float(std_scale),
    )


def summarise(values: ArrayLike, band: tuple[float, float] = TARGET_BAND) -> dict:
    """Distribution of one score over draws: ``mean``, ``q05/q25/q50/q75/q95``, ``p_in_band``
    (fraction of draws within ``band``, inclusive), ``p_below``, ``p_above``, ``n`` (NaNs dropped)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("summarise needs at least one finite value")
    lo, hi = band
    if not lo <= hi:
        raise ValueError(f"band must be (low, high) with low <= high, got {band}")
    q = np.percentile(v, [5, 25, 50, 75, 95])
    return {"n": int(v.size), "mean": float(v.mean()), "q05": float(q[0]), "q25": float(q[1]), "q50": float(q[2]),
            "q75": float(q[3]), "q95": float(q[4]), "p_in_band": float(np.mean((v >= lo) & (v <= hi))),
            "p_below": float(np.mean(v < lo)), "p_above": float(np.mean(v > hi))}


def band_probability_of_group_mean(values: ArrayLike, group: int, rng: np.random.Generator, *,
                                   band: tuple[float, float] = TARGET_BAND, n_resample: int = 4000) -> float:
    """P(the mean of ``group`` independent maps lies in ``band``), resampling the draws with replacement.

    The target read as "coverage averaged over ``group`` seeds in 0.9-0.99" instead of one map's.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("band_probability_of_group_mean needs at least one finite value")
    if not isinstance(group, (int, np.integer)) or group < 1:
        raise ValueError(f"group must be an integer >= 1, got {group!r}")
    if not isinstance(n_resample, (int, np.integer)) or n_resample < 1:
        raise ValueError(f"n_resample must be an integer >= 1, got {n_resample!r}")
    means = v[rng.integers(0, v.size, (n_resample, group))].mean(axis=1)
    return float(np.mean((means >= band[0]) & (means <= band[1])))
