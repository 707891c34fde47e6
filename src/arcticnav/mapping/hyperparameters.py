"""GP hyperparameters: maximum log marginal likelihood (thesis eq 75) and the grid sweep of Figure 52.

The free parameters are the SE variance alpha, the length scale l (eq 51) and two noise scales that
multiply the given elevation and slope variances (eq 62). The mean surface is fitted to the elevations
once (it does not depend on these parameters) and either held fixed during the fit or, with
``mean_prior_std``, marginalised with the same prior as the map's (``TerrainGP.mean_prior_std``): its
basis functions are appended to the reduced-rank basis with their prior variances.

Reading of the thesis's gamma: eq 51 puts ``Gamma = diag(1/gamma)`` on the *squared* distance, so gamma =
315 is l = sqrt(315) = 17.7 m (the reading used by default, :meth:`SquaredExponential.from_thesis`); read
as a length scale it would be l = 315 m. The thesis's text ("length scales in the tens to hundreds of
meters", a map that predicts a hill 300 m away) fits either; :func:`fit_hyperparameters` lets the data
decide, and the terrain evaluation reports the likelihood of both readings.

For the scalable solver the likelihood and its gradient are evaluated in the reduced-rank form
(``log|K| = log|D| + log|A|``, ``y^T K^-1 y = y^T D^-1 y - b^T A^-1 b``) from kernel-independent
statistics ``Phi^T D^-1 Phi`` built once per basis; the basis is re-sized when the length scale leaves
the range it was built for. The exact solver's likelihood is the dense Cholesky one, with
finite-difference gradients (small problems only).

Maximum a posteriori (``hyperprior=``). On 8-15 landmarks the likelihood alone often drives a variance
to its lower bound (the map is then the mean plus whatever fixed terms remain); a weak log-normal
prior on each parameter (:class:`LogNormal`, collected in :class:`Hyperprior`) adds
``-1/2 ((log theta - log median) / log factor)^2`` per parameter to eq 75, so the fit returns the
prior's median with no information in the data and the maximum-likelihood values with much of it.
The prior is a density in the log parameters (its mode there is the median).

Pure functions; no plotting here (see ``arcticnav.eval.terrain.plot_hyperparameter_sweep``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import optimize
from scipy.linalg import lapack

from arcticnav.mapping.gp import (
    AttitudeBias,
    ElevationObs,
    HilbertBasis,
    Kernel,
    SlopeObs,
    SquaredExponential,
    SumKernel,
    TerrainGP,
    _bias_columns,
    _design,
    _exact_fit,
    _fit_mean,
    _hilbert_project,
    _hilbert_stats,
    _HilbertStats,
    _mean_design,
    _mean_prior,
    _residuals,
    _with_bias,
    basis_margin_m,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "HyperparameterFit",
    "HyperparameterSweep",
    "Hyperprior",
    "LogNormal",
    "fit_hyperparameters",
    "reduced_rank_lml",
    "sweep_hyperparameters",
]


@dataclass(frozen=True)
class LogNormal:
    """A log-normal prior on one positive hyperparameter: ``log theta ~ N(log median, log(factor)^2)``.

    Attributes
    ----------
    median : float
        Centre (the prior's median, and its mode in ``log theta``), in the parameter's unit.
    factor : float
        Multiplicative 1-sigma width (> 1): 68 % of the prior mass lies within ``[median / factor,
        median * factor]``.
    """

    median: float
    factor: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.median) and self.median > 0):
            raise ValueError(f"LogNormal.median must be a finite number > 0, got {self.median!r}")
        if not (math.isfinite(self.factor) and self.factor > 1):
            raise ValueError(f"LogNormal.factor must be a finite number > 1, got {self.factor!r}")

    @property
    def log_std(self) -> float:
        """Standard deviation of ``log theta``."""
        return math.log(self.factor)


@dataclass(frozen=True)
class Hyperprior:
    """Priors of the fitted hyperparameters for a maximum-a-posteriori fit (None: that parameter is flat).

    Attributes
    ----------
    variances, lengthscales : tuple of (LogNormal or None)
        One entry per kernel term (in the kernel's order), or empty: no prior on any term.
    elevation_noise_scale, slope_noise_scale : LogNormal, optional
        Priors of the two noise multipliers (e.g. ``LogNormal(1.0, 3.0)``: the stated variances are right
        to within a factor 3).
    """

    variances: tuple[LogNormal | None, ...] = ()
    lengthscales: tuple[LogNormal | None, ...] = ()
    elevation_noise_scale: LogNormal | None = None
    slope_noise_scale: LogNormal | None = None

    def vectors(self, n_parts: int) -> tuple[FloatArray, FloatArray]:
        """Prior means of the log parameters and their precisions (0: flat), in the fit's order
        ``(log alpha_i, log l_i, ..., log s_e, log s_d)``."""
        for name in ("variances", "lengthscales"):
            v = getattr(self, name)
            if len(v) not in (0, n_parts):
                raise ValueError(f"Hyperprior.{name} needs one entry per kernel term ({n_parts}) or none, "
                                 f"got {len(v)}")
        pri: list[LogNormal | None] = []
        for i in range(n_parts):
            pri.append(self.variances[i] if self.variances else None)
            pri.append(self.lengthscales[i] if self.lengthscales else None)
        pri += [self.elevation_noise_scale, self.slope_noise_scale]
        mu = np.array([math.log(p.median) if p is not None else 0.0 for p in pri])
        prec = np.array([1.0 / p.log_std**2 if p is not None else 0.0 for p in pri])
        return mu, prec


def _log_prior(x: FloatArray, mu: FloatArray, prec: FloatArray) -> tuple[float, FloatArray]:
    """Gaussian log density of the log parameters (normalised over the parameters with a prior) and its gradient."""
    d = x - mu
    on = prec > 0
    value = -0.5 * float(np.sum(prec * d**2)) + 0.5 * float(np.sum(np.log(prec[on] / (2.0 * math.pi))))
    return value, -prec * d


@dataclass(frozen=True)
class HyperparameterFit:
    """Result of :func:`fit_hyperparameters`.

    Attributes
    ----------
    kernel : SquaredExponential or SumKernel
        Fitted variance(s) [m^2] and length scale(s) [m].
    elevation_noise_scale, slope_noise_scale : float
        Fitted multipliers of the given noise variances.
    lml : float
        Log marginal likelihood at the optimum (eq 75) [nats].
    log_prior : float
        Log density of the hyperprior at the optimum (0 for a plain maximum-likelihood fit) [nats]; the
        fit maximised ``lml + log_prior``.
    log_std : tuple of float, optional
        With ``laplace=True``: the Laplace approximation's posterior std of each log parameter, in the
        order ``(log alpha_i, log l_i, ..., log s_e, log s_d)`` (NaN for a parameter held fixed or one
        whose curvature is not positive). ``exp(log alpha + log_std^2 / 2)`` is then the posterior mean
        of a variance (:meth:`posterior_mean_kernel`).
    n_evaluations : int
        Likelihood evaluations.
    success : bool
    message : str
    """

    kernel: Kernel
    elevation_noise_scale: float
    slope_noise_scale: float
    lml: float
    n_evaluations: int
    success: bool
    message: str
    log_prior: float = 0.0
    log_std: tuple[float, ...] | None = None

    def posterior_mean_kernel(self) -> Kernel:
        """The kernel with each variance replaced by its posterior mean under the Laplace approximation
        (``alpha exp(s^2 / 2)``, s the log variance's std; unchanged where s is NaN). The predictive
        variance far from the data is linear in the variances, so this is the std that averages over their
        uncertainty, where the fit's mode alone is over-confident. Needs ``laplace=True``."""
        if self.log_std is None:
            raise ValueError("posterior_mean_kernel needs a fit with laplace=True")
        parts = []
        for i, p in enumerate(self.kernel.parts):
            sd = self.log_std[2 * i]
            f = math.exp(0.5 * sd * sd) if math.isfinite(sd) else 1.0
            parts.append(SquaredExponential(p.variance * f, p.lengthscale))
        return parts[0] if len(parts) == 1 else SumKernel(tuple(parts))


def _kernel_from(x: FloatArray, n_parts: int) -> Kernel:
    parts = [SquaredExponential(math.exp(x[2 * i]), math.exp(x[2 * i + 1])) for i in range(n_parts)]
    return parts[0] if n_parts == 1 else SumKernel(tuple(parts))


def _log_params(kernel: Kernel, se: float, sd: float) -> FloatArray:
    vals = [v for p in kernel.parts for v in (p.variance, p.lengthscale)] + [se, sd]
    return np.log(vals)


def _augmented_stats(stats: _HilbertStats, basis: HilbertBasis, xy: FloatArray, u: FloatArray | None,
                     y: FloatArray, var: FloatArray, h: FloatArray) -> _HilbertStats:
    """Statistics on the basis extended by the mean's basis functions ``h`` (n, p) as ``p`` more columns.

    With the mean coefficients' prior variances appended to the spectrum, the reduced-rank likelihood of
    the extended basis is the likelihood with the mean marginalised (``K + H B H^T``).
    """
    m, p = basis.size, h.shape[1]
    gram = np.zeros((m + p, m + p))
    rhs = np.zeros(m + p)
    gram[:m, :m] = stats.gram
    rhs[:m] = stats.rhs
    if stats.n:
        w = 1.0 / var
        q = _hilbert_project(basis, xy, u, h, var)
        gram[:m, m:] = q
        gram[m:, :m] = q.T
        gram[m:, m:] = (h * w[:, None]).T @ h
        rhs[m:] = (h * w[:, None]).T @ y
    return _HilbertStats(gram, rhs, stats.yy, stats.logdet, stats.n)


def reduced_rank_lml(
    stats_e: _HilbertStats,
    stats_d: _HilbertStats,
    basis: HilbertBasis,
    log_params: FloatArray,
    *,
    gradient: bool = True,
    extra_var: FloatArray | None = None,
) -> tuple[float, FloatArray | None]:
    """Eq 75 in reduced-rank form and its gradient in ``(log alpha_i, log l_i, ..., log s_e, log s_d)``.

    ``extra_var`` (p,): prior variances of ``p`` fixed extra columns of the statistics (the mean's basis
    functions, :func:`_augmented_stats`): the likelihood then marginalises the mean's coefficients.

    With ``A = I + S^1/2 P S^1/2``, ``P = G_e / s_e + G_d / s_d``, ``b = S^1/2 r``, ``beta = A^-1 b``::

        d lml / d log S_j = -1/2 (1 - (A^-1)_jj - beta_j^2)
        d lml / d log s_e = -1/2 (n_e - tr(A^-1 S^1/2 G_e S^1/2) / s_e
                                  - yy_e / s_e + 2 m^T r_e / s_e - m^T G_e m / s_e),   m = S^1/2 beta

    and, with ``S_j = sum_i S_ij`` over the SE terms, ``d log S_j / d log alpha_i = S_ij / S_j`` and
    ``d log S_j / d log l_i = S_ij / S_j (2 - l_i^2 |omega_j|^2)`` (SE spectrum).
    """
    x = np.asarray(log_params, dtype=np.float64)
    n_parts = (x.size - 2) // 2
    kernel = _kernel_from(x, n_parts)
    log_se, log_sd = float(x[-2]), float(x[-1])
    se, sd = math.exp(log_se), math.exp(log_sd)
    terms = [a * np.outer(sx, sy).ravel() for a, sx, sy in basis.spectral_factors(kernel)]
    s = np.sum(terms, axis=0)
    s = np.maximum(s, 1e-300)
    sq = np.sqrt(s if extra_var is None else np.concatenate([s, np.asarray(extra_var, dtype=np.float64)]))
    p = stats_e.gram / se
    if stats_d.n:
        p = p + stats_d.gram / sd
    a = p * sq[:, None]
    a *= sq[None, :]
    a[np.diag_indices_from(a)] += 1.0
    r = stats_e.rhs / se + stats_d.rhs / sd
    b = sq * r
    chol, info = lapack.dpotrf(a.T, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        return -np.inf, (np.zeros(x.size) if gradient else None)
    beta = lapack.dpotrs(chol, b, lower=1)[0]
    n = stats_e.n + stats_d.n
    yy = stats_e.yy / se + stats_d.yy / sd
    logdet_d = stats_e.logdet + stats_e.n * log_se + stats_d.logdet + stats_d.n * log_sd
    logdet_a = 2.0 * float(np.sum(np.log(np.diag(chol))))
    lml = -0.5 * (yy - float(b @ beta)) - 0.5 * (logdet_a + logdet_d) - 0.5 * n * math.log(2.0 * math.pi)
    if not gradient:
        return lml, None
    ainv, info = lapack.dpotri(chol, lower=1)
    ainv = ainv + ainv.T
    ainv[np.diag_indices_from(ainv)] *= 0.5
    dls = (-0.5 * (1.0 - np.diag(ainv) - beta**2))[: s.size]  # d lml / d log S_j, the kernel's columns
    wx, wy = basis.frequencies(0), basis.frequencies(1)
    omega2 = (wx[:, None] ** 2 + wy[None, :] ** 2).ravel()
    grad = np.zeros(x.size)
    for i, (part, term) in enumerate(zip(kernel.parts, terms)):
        share = dls * (term / s)
        grad[2 * i] = float(np.sum(share))
        grad[2 * i + 1] = float(share @ (2.0 - part.lengthscale**2 * omega2))
    c = ainv * sq[:, None]
    c *= sq[None, :]  # C = S^1/2 A^-1 S^1/2
    m = sq * beta

    def noise_grad(stats: _HilbertStats, scale: float) -> float:
        if stats.n == 0:
            return 0.0
        tr = float(np.sum(c * stats.gram))
        d_logdet = stats.n - tr / scale
        d_quad = -stats.yy / scale + 2.0 * float(m @ stats.rhs) / scale - float(m @ stats.gram @ m) / scale
        return -0.5 * (d_quad + d_logdet)

    grad[-2] = noise_grad(stats_e, se)
    grad[-1] = noise_grad(stats_d, sd)
    return lml, grad


def _initial_variance(elevations: ElevationObs | None) -> float:
    if elevations is None or len(elevations) < 2:
        return 1.0
    return max(float(np.var(elevations.z)), 1e-2)


def fit_hyperparameters(
    elevations: ElevationObs | None = None,
    slopes: SlopeObs | None = None,
    *,
    kernel: Kernel | None = None,
    mean: str = "plane",
    mean_gradient: FloatArray | tuple[float, float] | None = None,
    mean_prior_std: tuple[float, float] | None = None,
    solver: str = "scalable",
    elevation_noise_scale: float = 1.0,
    slope_noise_scale: float = 1.0,
    fit_noise: bool = True,
    fixed_lengthscales: tuple[bool, ...] | None = None,
    fixed_variances: tuple[bool, ...] | None = None,
    lengthscale_bounds_m: tuple[float, float] = (1.0, 5000.0),
    variance_bounds_m2: tuple[float, float] = (1e-4, 1e7),
    noise_scale_bounds: tuple[float, float] = (1e-3, 1e3),
    hyperprior: Hyperprior | None = None,
    laplace: bool = False,
    basis_factor: float = 3.5,
    margin_lengthscales: float = 2.5,
    range_factor: float = 1.3,
    max_rounds: int = 6,
    max_iter: int = 60,
    attitude_bias: AttitudeBias | None = None,
) -> HyperparameterFit:
    """Maximise the log marginal likelihood (eq 75) over variances, length scales and noise scales.

    Parameters
    ----------
    elevations, slopes : ElevationObs, SlopeObs
        The observations (at least one).
    kernel : SquaredExponential or SumKernel, optional
        Starting point (a SumKernel fits every term); default: variance of the elevations, l = 17.7 m.
    mean : {"plane", "constant", "zero"}
        Mean surface (fixed during the fit, or marginalised with ``mean_prior_std``).
    mean_gradient : (2,), optional
        With ``mean="plane"``: hold the plane's gradient at this value [m/m] and fit only its offset to
        the elevations (e.g. the generalised-least-squares plane of a first fit that used the slopes
        too; default: the weighted least-squares plane of the elevations alone).
    mean_prior_std : (offset [m], gradient [m/m]), optional
        Marginalise the mean's coefficients in the likelihood with the prior ``N(mean, diag(std^2))``
        centred on the mean above, as :class:`TerrainGP` does with the same ``mean_prior_std`` (and
        ``mean_prior_gradient`` = ``mean_gradient``): the fit then scores the map's own model, and a
        tilt the fixed mean gets wrong is not read as kernel variance. None: the mean is held fixed.
    solver : {"scalable", "exact"}
        Likelihood evaluation: reduced-rank with analytic gradients (any size) or dense Cholesky with
        finite-difference gradients (a few thousand rows at most).
    elevation_noise_scale, slope_noise_scale : float
        Starting noise scales (kept fixed if ``fit_noise`` is False).
    fixed_lengthscales : tuple of bool, optional
        Per kernel term: keep its length scale at the start value (e.g. a long regional term that the
        data along one traverse cannot pin down; its variance is still fitted).
    fixed_variances : tuple of bool, optional
        Per kernel term: keep its variance at the start value (a term set from prior knowledge, e.g. a
        regional term from a regional DEM: :func:`arcticnav.eval.terrain.regional_prior`).
    lengthscale_bounds_m, variance_bounds_m2, noise_scale_bounds : (low, high)
        Search box (per term).
    hyperprior : Hyperprior, optional
        Log-normal priors on the parameters: the fit maximises ``lml + log prior`` (maximum a posteriori)
        instead of the likelihood alone. None (default): maximum likelihood.
    laplace : bool
        Also return the posterior std of the free log parameters (``HyperparameterFit.log_std``) from
        the curvature of the objective at the optimum (central differences of its analytic gradient;
        scalable solver only).
    basis_factor, margin_lengthscales :
        Reduced-rank basis for the fit (coarser than for the map: the likelihood's optimum is insensitive
        to the highest, truncated frequencies).
    range_factor : float
        Each round searches every ``l_i`` within ``[l_i / range_factor, l_i * range_factor]`` on a basis
        built for that range; a round that ends on a range edge starts another one there.
    max_rounds, max_iter : int
    attitude_bias : AttitudeBias, optional
        Marginalise the slopes' along-path attitude bias in the likelihood, as :class:`TerrainGP` does with
        the same ``attitude_bias`` (its knot values become extra columns of unit prior variance, whitened by
        the OU prior's Cholesky factor); its sigma and correlation length are held, not fitted. The slope
        noise scale then scales the white part only.

    Returns
    -------
    HyperparameterFit
    """
    design = _design(elevations, slopes)
    if kernel is None:
        kernel = SquaredExponential(_initial_variance(elevations), math.sqrt(315.0))
    n_parts = len(kernel.parts)
    mean_fn = _fit_mean(design, mean, mean_gradient if mean == "plane" else None)
    y = _residuals(design, mean_fn)
    mean_prior = _mean_prior(mean_fn, mean_prior_std)
    mean_prior, h_all = _with_bias(mean_prior, _mean_design(design, mean_fn)[:, : mean_prior.n],
                                   _bias_columns(design, attitude_bias))
    h_obs = h_all if mean_prior.n else None
    lo = np.log([variance_bounds_m2[0], lengthscale_bounds_m[0]] * n_parts + [noise_scale_bounds[0]] * 2)
    hi = np.log([variance_bounds_m2[1], lengthscale_bounds_m[1]] * n_parts + [noise_scale_bounds[1]] * 2)
    x0 = np.clip(_log_params(kernel, elevation_noise_scale, slope_noise_scale), lo, hi)
    free = np.ones(x0.size, dtype=bool)
    free[-2] = fit_noise and design.n_e > 0
    free[-1] = fit_noise and design.n_d > 0
    l_idx = np.arange(1, 2 * n_parts, 2)
    if fixed_lengthscales is not None:
        if len(fixed_lengthscales) != n_parts:
            raise ValueError(f"fixed_lengthscales needs one flag per kernel term ({n_parts}), got {len(fixed_lengthscales)}")
        free[l_idx[np.asarray(fixed_lengthscales, dtype=bool)]] = False
    if fixed_variances is not None:
        if len(fixed_variances) != n_parts:
            raise ValueError(f"fixed_variances needs one flag per kernel term ({n_parts}), got {len(fixed_variances)}")
        free[(l_idx - 1)[np.asarray(fixed_variances, dtype=bool)]] = False

    if hyperprior is None:
        mu, prec = np.zeros(x0.size), np.zeros(x0.size)
    else:
        mu, prec = hyperprior.vectors(n_parts)

    def result(x: FloatArray, objective: float, n_eval: int, success: bool, message: str,
               log_std: tuple[float, ...] | None = None) -> HyperparameterFit:
        lp = _log_prior(x, mu, prec)[0] if hyperprior is not None else 0.0
        return HyperparameterFit(_kernel_from(x, n_parts), math.exp(x[-2]), math.exp(x[-1]), objective - lp,
                                 n_eval, success, message, lp, log_std)

    if solver == "exact":
        def negative(xf: FloatArray) -> float:
            x = x0.copy()
            x[free] = xf
            try:
                post = _exact_fit(design, _kernel_from(x, n_parts), mean_fn, math.exp(x[-2]), math.exp(x[-1]), 1e-8,
                                  prior=_mean_prior(mean_fn, mean_prior_std), bias=attitude_bias)
            except np.linalg.LinAlgError:
                return 1e300
            lp = _log_prior(x, mu, prec)[0] if hyperprior is not None else 0.0
            return -(post.lml + lp)

        res = optimize.minimize(negative, x0[free], method="L-BFGS-B", bounds=list(zip(lo[free], hi[free])),
                                options={"maxiter": max_iter})
        x = x0.copy()
        x[free] = res.x
        return result(x, float(-res.fun), int(res.nfev), bool(res.success), str(res.message))
    if solver != "scalable":
        raise ValueError(f"solver must be 'exact' or 'scalable', got {solver!r}")

    region = design.bounds()
    n_eval = 0
    x = x0.copy()
    lml = -np.inf
    success, message = False, "no round run"
    for _round in range(max_rounds):
        lc = np.exp(x[l_idx])
        widen = np.where(free[l_idx], range_factor, 1.0)
        l_lo = np.maximum(lc / widen, math.exp(lo[1]))
        l_hi = np.minimum(lc * widen, math.exp(hi[1]))
        # the basis must resolve the shortest length scale the round may reach and span the longest
        probe = SumKernel(tuple(SquaredExponential(1.0, float(v)) for v in np.concatenate([l_lo, l_hi])))
        basis = HilbertBasis.for_region(region, float(l_lo.min()), basis_factor=basis_factor, max_basis=9000,
                                        margin_m=basis_margin_m(probe, margin_lengthscales))
        stats_e = _hilbert_stats(basis, design.xy_e, None, y[: design.n_e], design.var_e)
        stats_d = _hilbert_stats(basis, design.xy_d, design.u_d, y[design.n_e:], design.var_d)
        extra = None
        if h_obs is not None:
            ne = design.n_e
            stats_e = _augmented_stats(stats_e, basis, design.xy_e, None, y[:ne], design.var_e, h_obs[:ne])
            stats_d = _augmented_stats(stats_d, basis, design.xy_d, design.u_d, y[ne:], design.var_d, h_obs[ne:])
            extra = mean_prior.var
        bounds = list(zip(lo, hi))
        for k, i in enumerate(l_idx):
            bounds[i] = (math.log(l_lo[k]), math.log(l_hi[k]))

        def negative(xf: FloatArray, stats_e=stats_e, stats_d=stats_d, basis=basis,
                     extra=extra) -> tuple[float, FloatArray]:
            nonlocal n_eval
            n_eval += 1
            xx = x.copy()
            xx[free] = xf
            value, grad = reduced_rank_lml(stats_e, stats_d, basis, xx, extra_var=extra)
            if not np.isfinite(value):
                return 1e300, np.zeros(xf.size)
            if hyperprior is not None:
                lp, dlp = _log_prior(xx, mu, prec)
                value, grad = value + lp, grad + dlp
            return -value, -grad[free]

        fb = [b for b, f in zip(bounds, free) if f]
        start = np.clip(x[free], [b[0] for b in fb], [b[1] for b in fb])
        res = optimize.minimize(negative, start, jac=True, method="L-BFGS-B", bounds=fb,
                                options={"maxiter": max_iter})
        x[free] = res.x
        lml, success, message = float(-res.fun), bool(res.success), str(res.message)
        ls = x[l_idx]
        moving = free[l_idx]
        at_low = moving & (ls <= np.log(l_lo) + 0.01) & (l_lo > math.exp(lo[1]) * 1.0001)
        at_high = moving & (ls >= np.log(l_hi) - 0.01) & (l_hi < math.exp(hi[1]) * 0.9999)
        if not (at_low.any() or at_high.any()):
            break
    else:
        message = f"length scale still on the edge of the search range after {max_rounds} rounds"
    log_std = _laplace_log_std(negative, x[free], free) if laplace else None
    return result(x, lml, n_eval, success, message, log_std)


def _laplace_log_std(negative, xf: FloatArray, free: NDArray[np.bool_], step: float = 1e-3) -> tuple[float, ...]:
    """Posterior std of the free log parameters: the inverse curvature of ``negative`` (minus the log
    posterior, with its gradient) at its minimum ``xf``, by central differences of the gradient."""
    k = xf.size
    hess = np.zeros((k, k))
    for i in range(k):
        e = np.zeros(k)
        e[i] = step
        hess[:, i] = (negative(xf + e)[1] - negative(xf - e)[1]) / (2.0 * step)
    hess = 0.5 * (hess + hess.T)
    out = np.full(free.size, np.nan)
    try:
        np.linalg.cholesky(hess)
        cov = np.linalg.inv(hess)
        out[free] = np.sqrt(np.diag(cov))
    except np.linalg.LinAlgError:
        d = np.diag(hess)
        out[free] = np.where(d > 0, 1.0 / np.sqrt(np.maximum(d, 1e-300)), np.nan)
    return tuple(float(v) for v in out)


@dataclass(frozen=True)
class HyperparameterSweep:
    """The thesis's Figure 52 grid: likelihood and (with a truth) map error over (alpha, l).

    Attributes
    ----------
    variances_m2 : (A,) alpha values [m^2]
    lengthscales_m : (L,) length scales [m] (gamma = l^2 in eq 51)
    lml : (A, L) log marginal likelihood [nats]
    rms_m : (A, L) RMS of the map mean against the truth [m], or None
    """

    variances_m2: FloatArray
    lengthscales_m: FloatArray
    lml: FloatArray
    rms_m: FloatArray | None


def sweep_hyperparameters(
    elevations: ElevationObs | None,
    slopes: SlopeObs | None,
    variances_m2: FloatArray,
    lengthscales_m: FloatArray,
    *,
    truth_xy: FloatArray | None = None,
    truth_z: FloatArray | None = None,
    mean: str = "plane",
    solver: str = "exact",
    domain: tuple[float, float, float, float] | None = None,
) -> HyperparameterSweep:
    """Fit the map at every (alpha, l) of a grid; record eq 75 and, given a truth, the RMS error.

    Parameters
    ----------
    elevations, slopes : observations
    variances_m2 : (A,) array_like
    lengthscales_m : (L,) array_like
    truth_xy : (Q, 2), truth_z : (Q,), optional
        Points and true elevations to score the map mean on (Figure 52 plots this error).
    mean, solver, domain : as in :class:`TerrainGP`.
    """
    va = np.asarray(variances_m2, dtype=np.float64)
    ls = np.asarray(lengthscales_m, dtype=np.float64)
    lml = np.empty((va.size, ls.size))
    rms = None if truth_xy is None else np.empty((va.size, ls.size))
    for i, a in enumerate(va):
        for j, l in enumerate(ls):
            gp = TerrainGP(SquaredExponential(float(a), float(l)), mean=mean, solver=solver, domain=domain)
            gp.fit(elevations=elevations, slopes=slopes)
            lml[i, j] = gp.log_marginal_likelihood()
            if rms is not None:
                m, _ = gp.predict(truth_xy, return_std=False)
                rms[i, j] = float(np.sqrt(np.mean((m - np.asarray(truth_z)) ** 2)))
    return HyperparameterSweep(va, ls, lml, rms)
