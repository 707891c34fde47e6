"""Gaussian-process terrain map over elevation and slope (derivative) observations (thesis 5.1-5.2).

The terrain z = f(x, y) is modelled as ``f = m + g`` with a fitted mean surface ``m`` (a weighted plane by
default) and a zero-mean GP ``g`` with the squared-exponential covariance of eq 51,

    k(x_i, x_j) = alpha * exp(-|x_i - x_j|^2 / (2 l^2)),       l^2 = gamma (eq 51's Gamma = I / gamma).

Observations are elevations (eq 62: each with its own noise variance) and directional derivatives
``u . grad f`` at given points (``dz/dx``, ``dz/dy`` and any unit direction), whose covariances are the
derivatives of the kernel (eqs 57-61; in directional form, with d = x_i - x_j)::

    cov(f_i,        f_j)        = k
    cov(u.grad f_i, f_j)        = -(u . d) / l^2 k                                   (eq 59)
    cov(f_i,        v.grad f_j) = +(v . d) / l^2 k                                   (eq 60)
    cov(u.grad f_i, v.grad f_j) = ((u . v) / l^2 - (u . d)(v . d) / l^4) k          (eq 61)

Posterior mean and covariance follow eqs 53-55; the log marginal likelihood is eq 75. A sum of SE
terms (:class:`SumKernel`, e.g. a local and a regional length scale) is supported by both solvers.

Two solvers share this model:

``"exact"``
    Dense (blocked) Cholesky of the full covariance: the reference. O(n^3) time, O(n^2) memory.
    Kernel values whose exponent exceeds :data:`KERNEL_EXP_CLAMP` are set to zero (they would be
    subnormal floats that slow BLAS down by ~4x and carry no information); jitter is added per
    block: ``jitter * alpha`` on elevation rows, ``jitter * alpha / l^2`` on slope rows.
``"scalable"``
    Reduced-rank Hilbert-space GP (Solin & Sarkka 2020, "Hilbert space methods for reduced-rank
    Gaussian process regression"): ``g(x) = sum_j w_j phi_j(x)`` with the Dirichlet Laplacian
    eigenfunctions of a box around the data and ``w_j ~ N(0, S(sqrt(lambda_j)))`` (S is the kernel's
    spectral density). Derivative observations are derivatives of the basis. The posterior is solved in
    the scaled form ``A = I + S^1/2 Phi^T D^-1 Phi S^1/2`` (M x M). The basis and the SE spectral
    density factorise per axis, so observations on a tensor grid (the 5 m slope grid) build ``Phi^T D^-1
    Phi`` per axis, and the grid mean and std are per-axis products. The number of basis functions per
    axis follows the length scale (``M_axis >= basis_factor * 2 L_axis / (pi l)``, i.e. the highest
    basis frequency reaches ``basis_factor / l``), or the std goes wrong before the mean does.

Core code: no file I/O, no plotting, no global state; inputs are never modified.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack, solve_triangular

FloatArray = NDArray[np.float64]

#: Kernel exponents ``|d|^2 / (2 l^2)`` above this give exactly zero covariance (exp(-36) = 2.3e-16,
#: below double precision relative to the diagonal; the neglected mass cannot break positive
#: definiteness at any realistic n given the jitter). Cut-off radius = l * sqrt(2 * 36) = 8.5 l.
KERNEL_EXP_CLAMP = 36.0

MeanKind = Literal["plane", "constant", "zero"]
SolverKind = Literal["exact", "scalable"]

__all__ = [
    "KERNEL_EXP_CLAMP",
    "SquaredExponential",
    "SumKernel",
    "ElevationObs",
    "SlopeObs",
    "AttitudeBias",
    "GridPrediction",
    "TerrainGP",
    "HilbertBasis",
    "covariance",
    "blocked_cholesky",
]


# ---------------------------------------------------------------------------------------------------
# Kernel
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SquaredExponential:
    """Isotropic squared-exponential covariance (thesis eq 51) on world x, y in metres.

    Parameters
    ----------
    variance : float
        Signal variance alpha of eq 51 [m^2]; the prior std of the terrain about its mean is
        ``sqrt(variance)``.
    lengthscale : float
        Length scale l [m]. Eq 51 writes ``Gamma = diag(1/gamma)`` on the *squared* distance, so
        ``l = sqrt(gamma)``: the thesis's gamma = 315 is l = 17.7 m under that reading (use
        :meth:`from_thesis`); the other reading, l = 315 m, is ``SquaredExponential(alpha, 315.0)``.
    """

    variance: float = 10.0
    lengthscale: float = math.sqrt(315.0)

    def __post_init__(self) -> None:
        for name in ("variance", "lengthscale"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value)
                    and value > 0):
                raise ValueError(f"SquaredExponential.{name} must be a finite number > 0, got {value!r}")
        object.__setattr__(self, "variance", float(self.variance))
        object.__setattr__(self, "lengthscale", float(self.lengthscale))

    @classmethod
    def from_thesis(cls, alpha: float, gamma: float) -> SquaredExponential:
        """Eq 51 with ``Gamma = diag(1/gamma)`` on the squared distance: ``l = sqrt(gamma)``."""
        return cls(variance=alpha, lengthscale=math.sqrt(gamma))

    @property
    def slope_variance(self) -> float:
        """Prior variance of a directional derivative, ``alpha / l^2`` [(m/m)^2]."""
        return self.variance / self.lengthscale**2

    @property
    def parts(self) -> tuple[SquaredExponential, ...]:
        """The SE terms of the covariance (one here; several for a :class:`SumKernel`)."""
        return (self,)

    @property
    def min_lengthscale(self) -> float:
        return self.lengthscale

    @property
    def max_lengthscale(self) -> float:
        return self.lengthscale

    def __add__(self, other: SquaredExponential | SumKernel) -> SumKernel:
        return SumKernel(self.parts + other.parts)

    def __call__(self, xy_a: ArrayLike, xy_b: ArrayLike) -> FloatArray:
        """Elevation-elevation covariance matrix (eq 51), (Na, Nb) in m^2."""
        return covariance(self, xy_a, xy_b)

    def spectral_density_1d(self, omega_radpm: ArrayLike) -> FloatArray:
        """Per-axis factor of the 2-D spectral density: ``sqrt(2 pi) l exp(-l^2 w^2 / 2)``.

        The 2-D SE spectral density is ``variance * s(w_x) * s(w_y)``.
        """
        w = np.asarray(omega_radpm, dtype=np.float64)
        l = self.lengthscale
        return math.sqrt(2.0 * math.pi) * l * np.exp(-0.5 * (l * w) ** 2)


@dataclass(frozen=True)
class SumKernel:
    """Sum of squared-exponential terms, e.g. a short and a long length scale: ``k = sum_i k_i``.

    Derivative covariances, spectral densities and the likelihood are sums over the terms. Build it as
    ``SquaredExponential(a1, l1) + SquaredExponential(a2, l2)``.
    """

    parts: tuple[SquaredExponential, ...]

    def __post_init__(self) -> None:
        parts = tuple(self.parts)
        if not parts or not all(isinstance(p, SquaredExponential) for p in parts):
            raise ValueError("SumKernel needs one or more SquaredExponential terms")
        object.__setattr__(self, "parts", parts)

    @property
    def variance(self) -> float:
        """Total prior variance [m^2]."""
        return float(sum(p.variance for p in self.parts))

    @property
    def slope_variance(self) -> float:
        return float(sum(p.slope_variance for p in self.parts))

    @property
    def min_lengthscale(self) -> float:
        return min(p.lengthscale for p in self.parts)

    @property
    def max_lengthscale(self) -> float:
        return max(p.lengthscale for p in self.parts)

    def __add__(self, other: SquaredExponential | SumKernel) -> SumKernel:
        return SumKernel(self.parts + other.parts)

    def __call__(self, xy_a: ArrayLike, xy_b: ArrayLike) -> FloatArray:
        return covariance(self, xy_a, xy_b)


Kernel = SquaredExponential | SumKernel


def _clamped_exp(sq_dist: FloatArray, lengthscale: float) -> FloatArray:
    """``exp(-d^2 / (2 l^2))`` with exponents above :data:`KERNEL_EXP_CLAMP` set to 0 (in place)."""
    q = sq_dist
    q *= 0.5 / lengthscale**2
    far = q > KERNEL_EXP_CLAMP
    np.negative(q, out=q)
    np.exp(q, out=q)
    q[far] = 0.0
    return q


def _cov_block(
    kernel: Kernel,
    xy_a: FloatArray,
    u_a: FloatArray | None,
    xy_b: FloatArray,
    u_b: FloatArray | None,
) -> FloatArray:
    """One covariance block between value rows (``u is None``) or directional-derivative rows.

    ``u_a`` (Na, 2) / ``u_b`` (Nb, 2) are unit directions; eqs 51, 59-61 in directional form.
    """
    dx = xy_a[:, 0:1] - xy_b[None, :, 0]
    dy = xy_a[:, 1:2] - xy_b[None, :, 1]
    if len(kernel.parts) > 1:
        out = _cov_block_se(kernel.parts[0], dx, dy, u_a, u_b)
        for part in kernel.parts[1:]:
            out += _cov_block_se(part, dx, dy, u_a, u_b)
        return out
    return _cov_block_se(kernel.parts[0], dx, dy, u_a, u_b)


def _cov_block_se(kernel: SquaredExponential, dx: FloatArray, dy: FloatArray, u_a: FloatArray | None,
                  u_b: FloatArray | None) -> FloatArray:
    """One SE term of :func:`_cov_block` given the coordinate differences ``dx, dy`` (Na, Nb)."""
    k = _clamped_exp(dx * dx + dy * dy, kernel.lengthscale)
    k *= kernel.variance
    inv_l2 = 1.0 / kernel.lengthscale**2
    if u_a is None and u_b is None:
        return k
    if u_b is None:  # derivative rows vs value columns (eq 59)
        ud = u_a[:, 0:1] * dx
        ud += u_a[:, 1:2] * dy
        ud *= -inv_l2
        ud *= k
        return ud
    if u_a is None:  # value rows vs derivative columns (eq 60)
        vd = u_b[None, :, 0] * dx
        vd += u_b[None, :, 1] * dy
        vd *= inv_l2
        vd *= k
        return vd
    # derivative vs derivative (eq 61)
    ud = u_a[:, 0:1] * dx
    ud += u_a[:, 1:2] * dy
    vd = u_b[None, :, 0] * dx
    vd += u_b[None, :, 1] * dy
    uv = u_a[:, 0:1] * u_b[None, :, 0]
    uv += u_a[:, 1:2] * u_b[None, :, 1]
    ud *= vd
    ud *= -inv_l2
    ud += uv
    ud *= inv_l2
    ud *= k
    return ud


def covariance(
    kernel: Kernel,
    xy_a: ArrayLike,
    xy_b: ArrayLike,
    *,
    direction_a: ArrayLike | None = None,
    direction_b: ArrayLike | None = None,
) -> FloatArray:
    """Covariance between values or directional derivatives of the GP at two point sets.

    Parameters
    ----------
    kernel : SquaredExponential or SumKernel
    xy_a, xy_b : (Na, 2), (Nb, 2) array_like
        World x, y [m].
    direction_a, direction_b : (Na, 2), (Nb, 2) array_like or None
        None: the rows are elevations f(x). Otherwise unit vectors u: the rows are ``u . grad f``
        (``(1, 0)`` is dz/dx, ``(0, 1)`` dz/dy).

    Returns
    -------
    (Na, Nb) ndarray
        Covariances (eqs 51, 57-61) in m^2, m or (m/m)^2 by block type.
    """
    xa = np.asarray(xy_a, dtype=np.float64).reshape(-1, 2)
    xb = np.asarray(xy_b, dtype=np.float64).reshape(-1, 2)
    ua = None if direction_a is None else np.asarray(direction_a, dtype=np.float64).reshape(-1, 2)
    ub = None if direction_b is None else np.asarray(direction_b, dtype=np.float64).reshape(-1, 2)
    return _cov_block(kernel, xa, ua, xb, ub)


# ---------------------------------------------------------------------------------------------------
# Observations
# ---------------------------------------------------------------------------------------------------


def _as_xy(name: str, xy: ArrayLike) -> FloatArray:
    a = np.array(xy, dtype=np.float64, copy=True)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name}.xy must have shape (N, 2) [m], got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty: expected at least one observation")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}.xy contains NaN or inf at {int((~np.isfinite(a).all(1)).sum())} rows")
    return a


def _as_values(name: str, values: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    a = np.array(values, dtype=np.float64, copy=True)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape} to match xy, got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{name} contains NaN or inf ({int(bad.sum())} values)")
    return a


def _as_variance(name: str, var: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    a = np.array(var, dtype=np.float64, copy=True)
    if a.ndim == 0:
        a = np.full(shape, float(a))
    elif a.shape != shape:
        raise ValueError(f"{name} must be a scalar or have shape {shape} to match xy, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    if np.any(a <= 0):
        raise ValueError(f"{name} must be > 0 everywhere (noise variance), got min {a.min():.3g}")
    return a


@dataclass(frozen=True)
class ElevationObs:
    """Elevation observations with independent Gaussian noise (thesis eq 62).

    Parameters
    ----------
    xy : (N, 2) array_like
        World ENU x, y [m].
    z : (N,) array_like
        Elevation, world z [m].
    var : float or (N,) array_like
        Noise variance of each z [m^2], > 0 (e.g. a landmark's marginal sigma_z^2, eq 63).
    """

    xy: FloatArray
    z: FloatArray
    var: FloatArray | float

    def __post_init__(self) -> None:
        xy = _as_xy("ElevationObs", self.xy)
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "z", _as_values("ElevationObs.z", self.z, (xy.shape[0],)))
        object.__setattr__(self, "var", _as_variance("ElevationObs.var", self.var, (xy.shape[0],)))

    def __len__(self) -> int:
        return self.xy.shape[0]

    def subset(self, mask: ArrayLike) -> ElevationObs:
        """The observations selected by a boolean mask or index array."""
        m = np.asarray(mask)
        return ElevationObs(self.xy[m], self.z[m], self.var[m])

    @staticmethod
    def concatenate(parts: list[ElevationObs]) -> ElevationObs:
        """Stack several observation sets into one."""
        if not parts:
            raise ValueError("ElevationObs.concatenate needs at least one part")
        return ElevationObs(
            np.concatenate([p.xy for p in parts]),
            np.concatenate([p.z for p in parts]),
            np.concatenate([p.var for p in parts]),
        )


@dataclass(frozen=True)
class SlopeObs:
    """Terrain-slope (derivative) observations, as tan values (dz per metre), with their own noise.

    Give either ``dzdxy`` (both partial derivatives at each point, eq 56) or ``direction`` and
    ``value`` (the directional derivative ``u . grad z`` along a unit vector u, e.g. the image-plane
    slope direction of DESIGN.md).

    Parameters
    ----------
    xy : (M, 2) array_like
        World x, y [m].
    dzdxy : (M, 2) array_like, optional
        ``(dz/dx, dz/dy)`` [m/m] (tan of the slope angle along x and along y).
    var : float, (M,) or (M, 2) array_like
        Noise variance [(m/m)^2] > 0: per point, or per component for ``dzdxy``. A slope-angle std
        sigma_theta at slope theta maps to ``(sigma_theta / cos(theta)^2)^2``.
    direction : (M, 2) array_like, optional
        Unit vectors u (world x, y).
    value : (M,) array_like, optional
        ``u . grad z`` [m/m].
    path_knots_m : (K,) array_like, optional
        Knots of the rover's attitude bias along its travelled (odometry) distance s [m], strictly
        increasing (:func:`arcticnav.mapping.observations.grid_slopes` with ``path_m=``).
    path_weights : (M, K) array_like, optional
        Per observation, the weights of the bias knots in its error: the error of observation i is
        ``white_i + u_i . sum_k W[i, k] b(s_k)`` with ``b`` the 2-D attitude bias (world x, y) and ``u`` its
        direction (``dzdxy``: ``(1, 0)`` for dz/dx, ``(0, 1)`` for dz/dy). A node that averages samples takes
        the mean of their linear-interpolation ("hat") weights. Given with ``path_knots_m`` or not at all;
        used by :class:`TerrainGP` only with ``attitude_bias=`` (:class:`AttitudeBias`).
    """

    xy: FloatArray
    dzdxy: FloatArray | None = None
    var: FloatArray | float = 0.04**2
    direction: FloatArray | None = None
    value: FloatArray | None = None
    path_knots_m: FloatArray | None = None
    path_weights: FloatArray | None = None

    def __post_init__(self) -> None:
        xy = _as_xy("SlopeObs", self.xy)
        n = xy.shape[0]
        object.__setattr__(self, "xy", xy)
        if (self.dzdxy is None) == (self.direction is None):
            raise ValueError("SlopeObs needs either dzdxy=(M, 2) or direction=(M, 2) with value=(M,), not both")
        if self.dzdxy is not None:
            if self.value is not None:
                raise ValueError("SlopeObs: value= goes with direction=, not with dzdxy=")
            object.__setattr__(self, "dzdxy", _as_values("SlopeObs.dzdxy", self.dzdxy, (n, 2)))
            var = np.asarray(self.var, dtype=np.float64)
            shape = (n, 2) if var.ndim == 2 else (n,)
            v = _as_variance("SlopeObs.var", var, shape)
            object.__setattr__(self, "var", np.repeat(v[:, None], 2, axis=1) if v.ndim == 1 else v)
        else:
            if self.value is None:
                raise ValueError("SlopeObs: direction= needs value=(M,) (the directional derivative)")
            u = _as_values("SlopeObs.direction", self.direction, (n, 2))
            norm = np.hypot(u[:, 0], u[:, 1])
            if np.any(np.abs(norm - 1.0) > 1e-6):
                raise ValueError("SlopeObs.direction must be unit vectors (|u| = 1)")
            object.__setattr__(self, "direction", u)
            object.__setattr__(self, "value", _as_values("SlopeObs.value", self.value, (n,)))
            object.__setattr__(self, "var", _as_variance("SlopeObs.var", self.var, (n,)))
        if (self.path_knots_m is None) != (self.path_weights is None):
            raise ValueError("SlopeObs: path_knots_m= and path_weights= go together (the attitude-bias design)")
        if self.path_knots_m is not None:
            knots = np.array(self.path_knots_m, dtype=np.float64, copy=True)
            if knots.ndim != 1 or knots.size < 2:
                raise ValueError(f"SlopeObs.path_knots_m must have shape (K,) with K >= 2, got {knots.shape}")
            if not np.all(np.isfinite(knots)) or np.any(np.diff(knots) <= 0):
                raise ValueError("SlopeObs.path_knots_m must be finite and strictly increasing [m]")
            wts = _as_values("SlopeObs.path_weights", self.path_weights, (n, knots.size))
            if np.any(wts < 0):
                raise ValueError("SlopeObs.path_weights must be >= 0 (interpolation weights)")
            object.__setattr__(self, "path_knots_m", knots)
            object.__setattr__(self, "path_weights", wts)

    def __len__(self) -> int:
        return self.xy.shape[0]

    def rows(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Directional-derivative rows ``(xy (R, 2), u (R, 2), value (R,), var (R,))``.

        ``dzdxy`` gives two rows per point, ``u = (1, 0)`` then ``u = (0, 1)``.
        """
        if self.dzdxy is not None:
            n = self.xy.shape[0]
            xy = np.concatenate([self.xy, self.xy])
            u = np.zeros((2 * n, 2))
            u[:n, 0] = 1.0
            u[n:, 1] = 1.0
            return xy, u, np.concatenate([self.dzdxy[:, 0], self.dzdxy[:, 1]]), np.concatenate(
                [self.var[:, 0], self.var[:, 1]]
            )
        assert self.direction is not None and self.value is not None
        return self.xy.copy(), self.direction.copy(), self.value.copy(), np.asarray(self.var).copy()

    def path_weight_rows(self) -> FloatArray | None:
        """The bias-knot weights of the rows of :meth:`rows` (R, K), or None without a path design."""
        if self.path_weights is None:
            return None
        if self.dzdxy is not None:
            return np.concatenate([self.path_weights, self.path_weights])
        return self.path_weights.copy()

    def subset(self, mask: ArrayLike) -> SlopeObs:
        """The observations selected by a boolean mask or index array (the bias knots are kept)."""
        m = np.asarray(mask)
        path = {} if self.path_weights is None else {"path_knots_m": self.path_knots_m,
                                                      "path_weights": self.path_weights[m]}
        if self.dzdxy is not None:
            return SlopeObs(self.xy[m], self.dzdxy[m], np.asarray(self.var)[m], **path)
        assert self.direction is not None and self.value is not None
        return SlopeObs(self.xy[m], var=np.asarray(self.var)[m], direction=self.direction[m],
                        value=self.value[m], **path)

    def with_used_knots(self) -> SlopeObs:
        """The same observations with the path design cut to the knots their rows carry weight on.

        The attitude bias's prior on a subset of knots is the exact marginal of its prior on all of them
        (:meth:`AttitudeBias.covariance` at the kept knots), and a knot no row weighs on does not enter any
        observation, so the model is unchanged and the bias columns shrink from all K knots to the used ones
        (e.g. a tile's stretch of path after :meth:`subset`). ``SlopeObs`` keeps K >= 2: where fewer are
        used, the next knot (a zero column) is kept too. Without a path design: ``self``.
        """
        if self.path_weights is None or self.path_knots_m is None:
            return self
        used = np.flatnonzero(np.any(self.path_weights > 0, axis=0))
        if used.size < 2:
            first = int(used[0]) if used.size else 0
            used = np.array([first, first + 1] if first + 1 < self.path_knots_m.size else [first - 1, first])
        if used.size == self.path_knots_m.size:
            return self
        return replace(self, path_knots_m=self.path_knots_m[used], path_weights=self.path_weights[:, used])


@dataclass(frozen=True)
class AttitudeBias:
    """The rover's attitude error in world-frame slope observations: a 2-D Gauss-Markov process of path.

    Every world-frame slope inherits the tilt of the rover at the instant it was measured, shared by all
    samples of that instant and correlated along the travelled distance s (odometry, known to the stack).
    Per world axis, independently, ``b(s)`` is an Ornstein-Uhlenbeck process with
    ``cov(b(s), b(s')) = sigma^2 exp(-|s - s'| / corr_m)``; a slope row along u carries ``u . b``. The map
    represents b by its values at knots along the path (:attr:`SlopeObs.path_knots_m`), with the exact
    discrete OU prior there, interpolated linearly in between (:attr:`SlopeObs.path_weights`), and
    marginalises them: the bias is noise, correlated across the nodes of one stretch of path, and never part
    of the predicted terrain.

    Parameters
    ----------
    sigma : float
        Per-axis std of the bias, as a tan value [m/m] (1 deg = 0.0175), > 0.
    corr_m : float
        Correlation length along the path [m], > 0.
    """

    sigma: float
    corr_m: float

    def __post_init__(self) -> None:
        for name in ("sigma", "corr_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) and v > 0):
                raise ValueError(f"AttitudeBias.{name} must be a finite number > 0, got {v!r}")
        object.__setattr__(self, "sigma", float(self.sigma))
        object.__setattr__(self, "corr_m", float(self.corr_m))

    def covariance(self, knots_m: ArrayLike) -> FloatArray:
        """Prior covariance of one axis's bias at the knots, ``sigma^2 exp(-|s_i - s_j| / corr_m)``: (K, K)."""
        s = np.asarray(knots_m, dtype=np.float64).reshape(-1)
        return self.sigma**2 * np.exp(-np.abs(s[:, None] - s[None, :]) / self.corr_m)


def _bias_columns(design: _Design, bias: AttitudeBias | None) -> FloatArray | None:
    """Whitened attitude-bias columns of the observation rows: ``G L`` (n, 2K), or None.

    ``G`` maps the knot values ``(b_x(s_1..K), b_y(s_1..K))`` to the rows (elevation rows 0, a slope row
    along u: ``u_x w`` and ``u_y w`` with w its knot weights) and ``L L^T`` is one axis's OU covariance at
    the knots, so the columns carry unit prior variance and add ``G Sigma_c G^T`` to the covariance.
    """
    if bias is None or design.n_d == 0:
        return None
    if design.w_d is None or design.knots is None:
        raise ValueError("attitude_bias needs slope observations with a path design (SlopeObs.path_knots_m and "
                         "path_weights, e.g. from grid_slopes(..., path_m=...))")
    chol = np.linalg.cholesky(bias.covariance(design.knots))
    wl = design.w_d @ chol  # (Nd, K)
    k = design.knots.size
    cols = np.zeros((design.n, 2 * k))
    cols[design.n_e:, :k] = design.u_d[:, 0:1] * wl
    cols[design.n_e:, k:] = design.u_d[:, 1:2] * wl
    return cols


@dataclass(frozen=True)
class _Design:
    """Observations stacked for a solver: elevation rows first, then derivative rows.

    ``z``/``v`` are raw values; ``var_*`` are the given noise variances (before noise scaling).
    """

    xy_e: FloatArray  # (Ne, 2)
    z_e: FloatArray  # (Ne,)
    var_e: FloatArray  # (Ne,)
    xy_d: FloatArray  # (Nd, 2)
    u_d: FloatArray  # (Nd, 2)
    v_d: FloatArray  # (Nd,)
    var_d: FloatArray  # (Nd,)
    w_d: FloatArray | None = None  # (Nd, K) attitude-bias knot weights of the slope rows
    knots: FloatArray | None = None  # (K,) their knots along the path [m]

    @property
    def n_e(self) -> int:
        return self.xy_e.shape[0]

    @property
    def n_d(self) -> int:
        return self.xy_d.shape[0]

    @property
    def n(self) -> int:
        return self.n_e + self.n_d

    def bounds(self) -> tuple[float, float, float, float]:
        xy = np.concatenate([self.xy_e, self.xy_d])
        lo, hi = xy.min(0), xy.max(0)
        return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _design(elevations: ElevationObs | None, slopes: SlopeObs | None) -> _Design:
    if elevations is not None and not isinstance(elevations, ElevationObs):
        raise ValueError(f"elevations must be an ElevationObs, got {type(elevations).__name__}")
    if slopes is not None and not isinstance(slopes, SlopeObs):
        raise ValueError(f"slopes must be a SlopeObs, got {type(slopes).__name__}")
    if elevations is None and slopes is None:
        raise ValueError("no observations: give elevations=ElevationObs(...) and/or slopes=SlopeObs(...)")
    if elevations is None:
        xy_e, z_e, var_e = np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    else:
        xy_e, z_e, var_e = elevations.xy, elevations.z, np.asarray(elevations.var)
    w_d = knots = None
    if slopes is None:
        xy_d, u_d, v_d, var_d = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    else:
        xy_d, u_d, v_d, var_d = slopes.rows()
        w_d, knots = slopes.path_weight_rows(), slopes.path_knots_m
    return _Design(xy_e, z_e, var_e, xy_d, u_d, v_d, var_d, w_d, knots)


# ---------------------------------------------------------------------------------------------------
# Mean surface
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Mean:
    """``m(x, y) = c + g . (xy - ref)``; fitted once, independent of the kernel hyperparameters."""

    kind: str
    ref_xy: FloatArray  # (2,)
    offset_m: float
    gradient: FloatArray  # (2,) [m/m]

    def __call__(self, xy: FloatArray) -> FloatArray:
        return self.offset_m + (xy - self.ref_xy) @ self.gradient

    @property
    def n_coef(self) -> int:
        """Number of mean coefficients: 3 (plane), 1 (constant) or 0 (zero)."""
        return {"plane": 3, "constant": 1, "zero": 0}[self.kind]

    def value_basis(self, xy: FloatArray) -> FloatArray:
        """Mean basis functions at points, ``h(x) = (1, x - x0, y - y0)`` for a plane: (N, n_coef)."""
        cols = [np.ones(xy.shape[0]), xy[:, 0] - self.ref_xy[0], xy[:, 1] - self.ref_xy[1]]
        return np.column_stack(cols[: self.n_coef]) if self.n_coef else np.zeros((xy.shape[0], 0))

    def slope_basis(self, u: FloatArray) -> FloatArray:
        """Directional derivatives of the mean basis, ``u . grad h = (0, u_x, u_y)``: (N, n_coef)."""
        cols = [np.zeros(u.shape[0]), u[:, 0], u[:, 1]]
        return np.column_stack(cols[: self.n_coef]) if self.n_coef else np.zeros((u.shape[0], 0))


@dataclass(frozen=True)
class _MeanPrior:
    """Gaussian prior ``N(beta_0, diag(var))`` on the mean coefficients, centred on the fitted mean.

    Marginalising it (Rasmussen & Williams 2006, sec. 2.7, with a proper prior) adds the mean surface's
    own uncertainty to the predictive variance: far from the data the std grows with the uncertainty
    of the extrapolated plane instead of staying at ``sqrt(alpha)``. ``var`` is empty for a fixed mean.
    """

    var: FloatArray  # (p,) [m^2, (m/m)^2, (m/m)^2]
    #: the last ``n_bias`` coefficients are the whitened attitude-bias knots (:func:`_bias_columns`, prior
    #: variance 1): zero at every prediction (the bias is noise, not terrain)
    n_bias: int = 0

    @property
    def n(self) -> int:
        return int(self.var.size)

    @property
    def n_mean(self) -> int:
        """Number of mean-surface coefficients (the first ones)."""
        return self.n - self.n_bias


def _with_bias(prior: _MeanPrior, h_obs: FloatArray, bias_cols: FloatArray | None
               ) -> tuple[_MeanPrior, FloatArray]:
    """Append the attitude-bias columns (unit prior variance) to the marginalised coefficients."""
    if bias_cols is None:
        return prior, h_obs
    return (_MeanPrior(np.concatenate([prior.var, np.ones(bias_cols.shape[1])]), bias_cols.shape[1]),
            np.concatenate([h_obs, bias_cols], axis=1))


def _quad_rows(r: FloatArray, cov: FloatArray, many: bool) -> FloatArray:
    """``diag(R C R^T)`` over the last axis of ``r``; ``many`` (the bias's hundreds of columns) by matmul."""
    if many:
        return np.sum((r @ cov) * r, axis=-1)
    if r.ndim == 3:
        return np.einsum("ijk,kl,ijl->ij", r, cov, r)
    return np.einsum("ij,jk,ik->i", r, cov, r)


def _mean_prior(mean: _Mean, prior_std: tuple[float, float] | None) -> _MeanPrior:
    if prior_std is None or mean.n_coef == 0:
        return _MeanPrior(np.zeros(0))
    offset_std, gradient_std = prior_std
    return _MeanPrior(np.array([offset_std**2, gradient_std**2, gradient_std**2])[: mean.n_coef])


def _mean_design(design: _Design, mean: _Mean) -> FloatArray:
    """Mean basis at every observation row (elevations, then slopes): (n, n_coef)."""
    return np.concatenate([mean.value_basis(design.xy_e), mean.slope_basis(design.u_d)])


def _fit_mean(design: _Design, kind: str, gradient: ArrayLike | None = None) -> _Mean:
    """Weighted least-squares mean fitted to the elevation observations (weights 1 / var).

    With ``kind="plane"`` and elevations that do not fix a plane (fewer than 3 or collinear), the
    gradient comes from the inverse-variance-weighted slope observations instead (0 without any).
    Without elevations the offset is 0 (slopes cannot fix it). ``gradient`` (plane only) holds the
    plane's gradient at a given value [m/m] and fits only the offset (a prior centre set from outside
    the data, or a plane estimated elsewhere).
    """
    if kind not in ("plane", "constant", "zero"):
        raise ValueError(f"mean must be 'plane', 'constant' or 'zero', got {kind!r}")
    xy_all = np.concatenate([design.xy_e, design.xy_d])
    ref = xy_all.mean(0) if kind != "zero" else np.zeros(2)
    grad = np.zeros(2)
    offset = 0.0
    if kind == "zero":
        return _Mean(kind, ref, 0.0, grad)
    w = 1.0 / design.var_e if design.n_e else np.zeros(0)
    if kind == "plane" and gradient is not None:
        grad = np.asarray(gradient, dtype=np.float64).reshape(2).copy()
        if not np.all(np.isfinite(grad)):
            raise ValueError(f"mean gradient must be finite, got {gradient!r}")
        if design.n_e:
            offset = float(np.sum(w * (design.z_e - (design.xy_e - ref) @ grad)) / w.sum())
        return _Mean(kind, ref, offset, grad)
    if kind == "plane":
        plane_ok = False
        if design.n_e >= 3:
            a = np.column_stack([np.ones(design.n_e), design.xy_e - ref]) * np.sqrt(w)[:, None]
            b = design.z_e * np.sqrt(w)
            if np.linalg.matrix_rank(a, tol=1e-8 * np.abs(a).max()) == 3:
                coef = np.linalg.lstsq(a, b, rcond=None)[0]
                offset, grad, plane_ok = float(coef[0]), coef[1:].copy(), True
        if not plane_ok:
            if design.n_d:
                wd = 1.0 / design.var_d
                ata = (design.u_d * wd[:, None]).T @ design.u_d
                if np.linalg.matrix_rank(ata) == 2:
                    grad = np.linalg.solve(ata, (design.u_d * wd[:, None]).T @ design.v_d)
            if design.n_e:
                offset = float(np.sum(w * (design.z_e - (design.xy_e - ref) @ grad)) / w.sum())
        return _Mean(kind, ref, offset, grad)
    # constant
    if design.n_e:
        offset = float(np.sum(w * design.z_e) / w.sum())
    return _Mean(kind, ref, offset, grad)


# ---------------------------------------------------------------------------------------------------
# Exact solver: blocked Cholesky
# ---------------------------------------------------------------------------------------------------


def blocked_cholesky(a: FloatArray, *, block: int = 1024) -> FloatArray:
    """Lower Cholesky factor of a symmetric positive-definite matrix, computed in place by blocks.

    Left-looking block algorithm: only the lower triangle of ``a`` is read, and ``a`` is overwritten
    with L (the strict upper triangle is left as it was; use ``np.tril`` if you need it clean). Works
    where a single LAPACK call on a very large matrix does not (the prototype's ``cho_factor``
    segfaulted at n = 20,000), with temporaries of one block column.

    Parameters
    ----------
    a : (n, n) float64 ndarray, C-contiguous
        Overwritten.
    block : int
        Block size (rows/columns).

    Returns
    -------
    (n, n) ndarray
        ``a`` itself, holding L in its lower triangle.

    Raises
    ------
    numpy.linalg.LinAlgError
        If a diagonal block is not positive definite.
    """
    n = a.shape[0]
    if a.ndim != 2 or a.shape[1] != n or a.dtype != np.float64:
        raise ValueError(f"blocked_cholesky expects a square float64 matrix, got {a.shape} {a.dtype}")
    for k0 in range(0, n, block):
        k1 = min(k0 + block, n)
        if k0 > 0:
            # A[k0:, k0:k1] -= L[k0:, :k0] @ L[k0:k1, :k0]^T
            a[k0:, k0:k1] -= a[k0:, :k0] @ a[k0:k1, :k0].T
        diag = np.array(a[k0:k1, k0:k1], order="F")
        lkk, info = lapack.dpotrf(diag, lower=1, clean=1, overwrite_a=1)
        if info != 0:
            raise np.linalg.LinAlgError(
                f"covariance not positive definite at row {k0 + info - 1} (increase jitter or noise)"
            )
        a[k0:k1, k0:k1] = lkk
        if k1 < n:
            # L[k1:, k0:k1] = A[k1:, k0:k1] @ Lkk^-T   <=>   Lkk @ X^T = A^T
            a[k1:, k0:k1] = solve_triangular(lkk, a[k1:, k0:k1].T, lower=True, check_finite=False).T
    return a


def _forward_solve(l: FloatArray, b: FloatArray, block: int = 1024) -> FloatArray:
    """Solve ``L x = b`` with L lower-triangular (only its lower triangle read)."""
    n = l.shape[0]
    x = np.array(b, dtype=np.float64, copy=True)
    for k0 in range(0, n, block):
        k1 = min(k0 + block, n)
        if k0 > 0:
            x[k0:k1] -= l[k0:k1, :k0] @ x[:k0]
        x[k0:k1] = solve_triangular(l[k0:k1, k0:k1], x[k0:k1], lower=True, check_finite=False)
    return x


def _back_solve(l: FloatArray, b: FloatArray, block: int = 1024) -> FloatArray:
    """Solve ``L^T x = b`` with L lower-triangular."""
    n = l.shape[0]
    x = np.array(b, dtype=np.float64, copy=True)
    starts = list(range(0, n, block))
    for k0 in reversed(starts):
        k1 = min(k0 + block, n)
        if k1 < n:
            x[k0:k1] -= l[k1:, k0:k1].T @ x[k1:]
        x[k0:k1] = solve_triangular(l[k0:k1, k0:k1], x[k0:k1], lower=True, trans="T", check_finite=False)
    return x


def _exact_covariance(design: _Design, kernel: Kernel, scale_e: float, scale_d: float,
                      jitter: float, block: int = 1024, hb: tuple[FloatArray, FloatArray] | None = None
                      ) -> FloatArray:
    """Lower triangle of the full noisy covariance (eq 62, blocks of eqs 51, 59-61), (n, n).

    ``hb = (H (n, p), B (p,))`` adds the marginalised mean's covariance ``H diag(B) H^T``.
    """
    n_e, n = design.n_e, design.n
    xy = np.concatenate([design.xy_e, design.xy_d])
    u = np.concatenate([np.zeros((n_e, 2)), design.u_d])
    k = np.empty((n, n))
    for i0 in range(0, n, block):
        i1 = min(i0 + block, n)
        # rows i0:i1, columns 0:i1 (lower triangle incl. diagonal block)
        parts = []
        for (r0, r1) in ((i0, min(i1, n_e)), (max(i0, n_e), i1)):
            if r1 <= r0:
                continue
            ur = None if r0 < n_e else u[r0:r1]
            row = np.empty((r1 - r0, i1))
            ce = min(i1, n_e)
            if ce > 0:
                row[:, :ce] = _cov_block(kernel, xy[r0:r1], ur, xy[:ce], None)
            if i1 > n_e:
                row[:, n_e:i1] = _cov_block(kernel, xy[r0:r1], ur, xy[n_e:i1], u[n_e:i1])
            parts.append((r0, r1, row))
        for r0, r1, row in parts:
            k[r0:r1, :i1] = row
        if hb is not None and hb[1].size:
            k[i0:i1, :i1] += (hb[0][i0:i1] * hb[1]) @ hb[0][:i1].T
    noise = np.concatenate([scale_e * design.var_e + jitter * kernel.variance,
                            scale_d * design.var_d + jitter * kernel.slope_variance])
    k[np.diag_indices(n)] += noise
    return k


@dataclass(frozen=True)
class _ExactPosterior:
    design: _Design
    kernel: Kernel
    mean: _Mean
    chol: FloatArray  # (n, n) lower triangle valid
    alpha: FloatArray  # (n,) K^-1 (y - mu)
    lml: float
    jitter_used: float
    prior: _MeanPrior
    h_obs: FloatArray  # (n, p) mean basis at the observation rows
    delta_beta: FloatArray  # (p,) posterior mean of the coefficients minus beta_0


def _residuals(design: _Design, mean: _Mean) -> FloatArray:
    re = design.z_e - mean(design.xy_e) if design.n_e else np.zeros(0)
    rd = design.v_d - design.u_d @ mean.gradient if design.n_d else np.zeros(0)
    return np.concatenate([re, rd])


def _exact_fit(design: _Design, kernel: Kernel, mean: _Mean, scale_e: float, scale_d: float,
               jitter: float, block: int = 1024, prior: _MeanPrior | None = None,
               bias: AttitudeBias | None = None) -> _ExactPosterior:
    """Dense fit; ``bias`` adds the attitude bias's ``G Sigma_c G^T`` to the slope block (marginalised
    as extra coefficients with the mean's, :func:`_bias_columns`), which eq 75 then includes."""
    y = _residuals(design, mean)
    prior = prior if prior is not None else _MeanPrior(np.zeros(0))
    h_obs = _mean_design(design, mean)[:, : prior.n]
    prior, h_obs = _with_bias(prior, h_obs, _bias_columns(design, bias))
    jit = jitter
    for _attempt in range(4):
        k = _exact_covariance(design, kernel, scale_e, scale_d, jit, block, hb=(h_obs, prior.var))
        try:
            l = blocked_cholesky(k, block=block)
            break
        except np.linalg.LinAlgError:
            del k
            jit = max(jit * 100.0, 1e-10)
    else:
        raise np.linalg.LinAlgError("covariance is not positive definite even with jitter 1e-2 (duplicate "
                                    "noise-free observations?)")
    w = _forward_solve(l, y, block)
    alpha = _back_solve(l, w, block)
    logdet = 2.0 * float(np.sum(np.log(np.diag(l))))
    lml = -0.5 * float(w @ w) - 0.5 * logdet - 0.5 * design.n * math.log(2.0 * math.pi)  # eq 75
    return _ExactPosterior(design, kernel, mean, l, alpha, lml, jit, prior, h_obs, prior.var * (h_obs.T @ alpha))


def _cross_cov(post_kernel: Kernel, design: _Design, xq: FloatArray,
               select: NDArray[np.bool_] | None = None) -> tuple[FloatArray, NDArray[np.intp]]:
    """Covariance between query values and (a subset of) the observation rows: (Q, n_sel)."""
    n_e = design.n_e
    idx = np.arange(design.n) if select is None else np.flatnonzero(select)
    ie, id_ = idx[idx < n_e], idx[idx >= n_e] - n_e
    out = np.empty((xq.shape[0], idx.size))
    if ie.size:
        out[:, : ie.size] = _cov_block(post_kernel, xq, None, design.xy_e[ie], None)
    if id_.size:
        out[:, ie.size:] = _cov_block(post_kernel, xq, None, design.xy_d[id_], design.u_d[id_])
    return out, idx


def _exact_predict(post: _ExactPosterior, xq: FloatArray, return_std: bool,
                   chunk: int = 1024) -> tuple[FloatArray, FloatArray | None]:
    """Posterior mean (eq 54) and latent std (eq 55) at query points.

    The mean uses only observations within the kernel cut-off radius of each spatial tile of
    queries (exact for the clamped kernel); the std needs the full cross-covariance.
    """
    design, kernel = post.design, post.kernel
    q = xq.shape[0]
    mean = post.mean(xq)
    nm = post.prior.n_mean  # with the attitude bias only the mean surface's columns are nonzero at queries
    h_q = post.mean.value_basis(xq)[:, :nm]
    mean += h_q @ post.delta_beta[:nm]  # the marginalised mean's share: h^T B H^T alpha
    pv, ho = post.prior.var[:nm], post.h_obs[:, :nm]
    std = np.empty(q) if return_std else None
    xy_obs = np.concatenate([design.xy_e, design.xy_d])
    radius = kernel.max_lengthscale * math.sqrt(2.0 * KERNEL_EXP_CLAMP)
    # spatial tiles of queries so that each sees only nearby observations
    tile = max(2.0 * kernel.min_lengthscale, 1e-6)
    key = np.floor((xq - xq.min(0)) / tile).astype(np.int64)
    order = np.lexsort((key[:, 1], key[:, 0]))
    for c0 in range(0, q, chunk):
        sel_q = order[c0:c0 + chunk]
        pts = xq[sel_q]
        lo, hi = pts.min(0) - radius, pts.max(0) + radius
        near = np.all((xy_obs >= lo) & (xy_obs <= hi), axis=1)
        if return_std:
            kq, idx = _cross_cov(kernel, design, pts)
            mean[sel_q] += kq @ post.alpha
            hq = h_q[sel_q]
            if pv.size:
                kq += (hq * pv) @ ho.T
            v = _forward_solve(post.chol, kq.T)
            var = kernel.variance + (hq**2) @ pv - np.einsum("ij,ij->j", v, v)
            std[sel_q] = np.sqrt(np.maximum(var, 0.0))
        else:
            if not near.any():
                continue
            kq, idx = _cross_cov(kernel, design, pts, near)
            mean[sel_q] += kq @ post.alpha[idx]
    return mean, std


# ---------------------------------------------------------------------------------------------------
# Scalable solver: reduced-rank Hilbert-space GP
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HilbertBasis:
    """Dirichlet Laplacian eigenfunctions on the box ``[c - L, c + L]`` (per axis), tensor product.

    1-D: ``phi_j(x) = sin(pi j (x - c + L) / (2 L)) / sqrt(L)``, ``sqrt(lambda_j) = pi j / (2 L)``,
    j = 1..M. 2-D basis index ``(j_x, j_y) -> j_x * M_y + j_y``.
    """

    center_m: tuple[float, float]
    half_width_m: tuple[float, float]
    n_basis: tuple[int, int]

    @classmethod
    def for_region(cls, bounds: tuple[float, float, float, float], lengthscale: float, *,
                   basis_factor: float = 4.5, margin_lengthscales: float = 2.5,
                   max_basis: int = 6400, margin_m: float | None = None) -> HilbertBasis:
        """A basis whose box covers ``bounds`` plus a margin, sized for ``lengthscale``.

        Parameters
        ----------
        bounds : (xmin, xmax, ymin, ymax) [m]
        lengthscale : float
            The smallest length scale the basis must represent [m].
        basis_factor : float
            ``l * omega_max``: 4 (the ``8 L / (pi l)`` rule) leaves exp(-8) of the SE spectrum out and
            suffices for elevations alone; slope observations weigh high frequencies by omega^2 and
            need ~4.5 for centimetre agreement with the exact solver (full thesis problem: 4.0 -> 1.9 cm RMS,
            4.5 -> 0.96 cm, 5.0 -> 0.18 cm).
        margin_lengthscales : float
            Box margin beyond ``bounds`` in length scales (the Dirichlet boundary pulls g to 0).
        max_basis : int
            Largest ``M_x * M_y`` accepted (memory ~ 16 M^2 bytes); past it use the tiled solver.
        margin_m : float, optional
            Margin in metres, overriding ``margin_lengthscales`` (a sum kernel's long term needs more).
        """
        xmin, xmax, ymin, ymax = bounds
        margin = margin_lengthscales * lengthscale if margin_m is None else float(margin_m)
        c = (0.5 * (xmin + xmax), 0.5 * (ymin + ymax))
        half = (0.5 * (xmax - xmin) + margin, 0.5 * (ymax - ymin) + margin)
        m = tuple(max(4, int(math.ceil(basis_factor * 2.0 * h / (math.pi * lengthscale)))) for h in half)
        if m[0] * m[1] > max_basis:
            raise ValueError(
                f"scalable GP would need {m[0]}x{m[1]} = {m[0] * m[1]} basis functions for a "
                f"{2 * half[0]:.0f} m x {2 * half[1]:.0f} m box at length scale {lengthscale:.3g} m "
                f"(max_basis={max_basis}); use the tiled solver (arcticnav.mapping.tiled) or raise max_basis"
            )
        return cls(c, half, (int(m[0]), int(m[1])))

    @property
    def size(self) -> int:
        return self.n_basis[0] * self.n_basis[1]

    def frequencies(self, axis: int) -> FloatArray:
        """``sqrt(lambda_j)`` along one axis [rad/m], (M_axis,)."""
        j = np.arange(1, self.n_basis[axis] + 1)
        return np.pi * j / (2.0 * self.half_width_m[axis])

    def phi(self, axis: int, coord: ArrayLike, *, derivative: bool = False) -> FloatArray:
        """1-D eigenfunctions (or their derivatives) at coordinates along ``axis``: (N, M_axis)."""
        x = np.asarray(coord, dtype=np.float64).reshape(-1)
        half = self.half_width_m[axis]
        w = self.frequencies(axis)
        arg = np.outer(x - self.center_m[axis] + half, w)
        if derivative:
            return np.cos(arg) * (w / math.sqrt(half))
        return np.sin(arg) / math.sqrt(half)

    def contains(self, xy: FloatArray) -> NDArray[np.bool_]:
        """Whether points lie strictly inside the box."""
        c = np.asarray(self.center_m)
        h = np.asarray(self.half_width_m)
        return np.all(np.abs(xy - c) < h, axis=1)

    def spectral_factors(self, kernel: Kernel) -> list[tuple[float, FloatArray, FloatArray]]:
        """Per term ``(variance, s_x, s_y)`` with ``S_(jx, jy) = sum variance * s_x[jx] * s_y[jy]``."""
        wx, wy = self.frequencies(0), self.frequencies(1)
        return [(p.variance, p.spectral_density_1d(wx), p.spectral_density_1d(wy)) for p in kernel.parts]

    def prior_weights(self, kernel: Kernel) -> FloatArray:
        """``S(sqrt(lambda_j))`` for all 2-D basis functions, (M,) [m^2 * m^2]."""
        out = np.zeros(self.size)
        for a, sx, sy in self.spectral_factors(kernel):
            out += a * np.outer(sx, sy).ravel()
        return out


def truncation_variance(basis: HilbertBasis, kernel: Kernel, x: FloatArray, y: FloatArray, *,
                        grid: bool = False) -> FloatArray:
    """Prior variance of the basis functions left out by the truncation, at points or on a grid.

    For each SE term ``alpha s(w_x) s(w_y)`` the box prior variance factorises per axis:
    ``alpha q_x(x) q_y(y)`` with ``q(x) = sum_j s(w_j) phi_j(x)^2``. The truncated sum (j <= M) is what
    the reduced-rank model carries; the series run until the spectrum is negligible (1-D, cheap) gives
    the full Dirichlet-box prior. Their difference, added to the reduced-rank posterior variance, restores
    the high-frequency variance that no sparse data constrain. (Adding back ``alpha - phi^T S phi``
    instead would also add the box's boundary deficit of long length scales, which the data do
    constrain; it overstates the std of a sum kernel's long term.)

    Returns (N,) for points, or (ny, nx) on the grid ``(y[i], x[j])`` with ``grid=True``.
    """
    out = None
    for part in kernel.parts:
        axes = []
        for axis, coord in ((0, x), (1, y)):
            half = basis.half_width_m[axis]
            m = basis.n_basis[axis]
            w_cut = math.sqrt(2.0 * 40.0) / part.lengthscale  # s(w) / s(0) < exp(-40) beyond
            j_big = max(m, int(math.ceil(w_cut * 2.0 * half / math.pi)))
            w = np.pi * np.arange(1, j_big + 1) / (2.0 * half)
            sw = part.spectral_density_1d(w)
            phi2 = np.sin(np.outer(np.asarray(coord) - basis.center_m[axis] + half, w)) ** 2 / half
            q_full = phi2 @ sw
            q_kept = phi2[:, :m] @ sw[:m]
            axes.append((q_full, q_kept))
        (fx, kx), (fy, ky) = axes
        if grid:
            term = part.variance * (np.outer(fy, fx) - np.outer(ky, kx))
        else:
            term = part.variance * (fx * fy - kx * ky)
        out = term if out is None else out + term
    return np.maximum(out, 0.0)


def basis_margin_m(kernel: Kernel, margin_lengthscales: float, long_margin_lengthscales: float = 1.0) -> float:
    """Box margin [m]: ``margin_lengthscales`` of the shortest length scale, and at least
    ``long_margin_lengthscales`` of the longest (a sum kernel's long term)."""
    return max(margin_lengthscales * kernel.min_lengthscale, long_margin_lengthscales * kernel.max_lengthscale)


def _tensor_index(coords: FloatArray) -> tuple[FloatArray, NDArray[np.intp]]:
    vals, inv = np.unique(coords, return_inverse=True)
    return vals, inv.reshape(-1)


def _kron_gram_paired(w: FloatArray, ax_s: FloatArray, ay_s: FloatArray, ax_t: FloatArray,
                      ay_t: FloatArray) -> FloatArray:
    """``sum_ab W[a, b] (ax_s[a] (x) ay_s[b]) (ax_t[a] (x) ay_t[b])^T`` in the paired layout.

    Returns an (Mx * Mx, My * My) matrix indexed ``[(j1, k1), (j2, k2)]``; :func:`_unpair` turns it into
    the (M, M) matrix indexed ``[(j1, j2), (k1, k2)]``. Cost ``O(na nb My^2 + na Mx^2 My^2)``.
    """
    na, mx = ax_s.shape
    nb, my = ay_s.shape
    qx = (ax_s[:, :, None] * ax_t[:, None, :]).reshape(na, mx * mx)
    qy = (ay_s[:, :, None] * ay_t[:, None, :]).reshape(nb, my * my)
    return qx.T @ (w @ qy)


def _unpair(t: FloatArray, mx: int, my: int) -> FloatArray:
    """``[(j1, k1), (j2, k2)] -> [(j1, j2), (k1, k2)]`` (a transposed copy)."""
    return t.reshape(mx, mx, my, my).transpose(0, 2, 1, 3).reshape(mx * my, mx * my)


@dataclass(frozen=True)
class _HilbertStats:
    """Kernel-independent sufficient statistics of one observation set on one basis (unit noise scale).

    ``gram = Phi^T D^-1 Phi``, ``rhs = Phi^T D^-1 y``, ``yy = y^T D^-1 y``, ``logdet = log|D|``.
    """

    gram: FloatArray  # (M, M)
    rhs: FloatArray  # (M,)
    yy: float
    logdet: float
    n: int


def _hilbert_stats(basis: HilbertBasis, xy: FloatArray, u: FloatArray | None, y: FloatArray,
                   var: FloatArray, chunk: int = 4096) -> _HilbertStats:
    """Statistics of value rows (``u is None``) or directional-derivative rows.

    Observations on a tensor grid (few distinct x and y) use the per-axis build; scattered ones build
    the design matrix in chunks of rows.
    """
    m = basis.size
    n = xy.shape[0]
    if n == 0:
        return _HilbertStats(np.zeros((m, m)), np.zeros(m), 0.0, 0.0, 0)
    w = 1.0 / var
    yy = float(np.sum(w * y * y))
    logdet = float(np.sum(np.log(var)))
    ux, ix = _tensor_index(xy[:, 0])
    uy, iy = _tensor_index(xy[:, 1])
    n_pairs = 1 if u is None else 3
    grid_cost = n_pairs * (min(ux.size, uy.size) * m * m + ux.size * uy.size * max(basis.n_basis) ** 2)
    if grid_cost < 0.5 * n * m * m:
        px, py = basis.phi(0, ux), basis.phi(1, uy)
        mx, my = basis.n_basis
        if u is None:
            wg = np.zeros((ux.size, uy.size))
            np.add.at(wg, (ix, iy), w)
            wy = np.zeros_like(wg)
            np.add.at(wy, (ix, iy), w * y)
            gram = _unpair(_kron_gram_paired(wg, px, py, px, py), mx, my)
            rhs = (px.T @ wy @ py).ravel()
            return _HilbertStats(gram, rhs, yy, logdet, n)
        dx, dy = basis.phi(0, ux, derivative=True), basis.phi(1, uy, derivative=True)
        factors = {0: (dx, py), 1: (px, dy)}  # u_x: d/dx term, u_y: d/dy term
        paired = np.zeros((mx * mx, my * my))
        rhs = np.zeros(m)
        cross = None
        for s in (0, 1):
            ws = np.zeros((ux.size, uy.size))
            np.add.at(ws, (ix, iy), w * u[:, s] * y)
            if np.any(ws):
                rhs += (factors[s][0].T @ ws @ factors[s][1]).ravel()
            for t in range(s, 2):
                wst = np.zeros((ux.size, uy.size))
                np.add.at(wst, (ix, iy), w * u[:, s] * u[:, t])
                if not np.any(wst):
                    continue
                g = _kron_gram_paired(wst, factors[s][0], factors[s][1], factors[t][0], factors[t][1])
                if s == t:
                    paired += g
                else:
                    cross = g
        gram = _unpair(paired, mx, my)
        if cross is not None:
            c = _unpair(cross, mx, my)
            gram += c
            gram += c.T
        return _HilbertStats(gram, rhs, yy, logdet, n)
    gram = np.zeros((m, m))
    rhs = np.zeros(m)
    for c0 in range(0, n, chunk):
        sw = np.sqrt(w[c0:c0 + chunk])
        hs = _design_rows(basis, xy[c0:c0 + chunk], None if u is None else u[c0:c0 + chunk], row_scale=sw)
        gram += hs.T @ hs
        rhs += hs.T @ (sw * y[c0:c0 + chunk])
    return _HilbertStats(gram, rhs, yy, logdet, n)


#: above this many right-hand sides :func:`_hilbert_project` works on blocks of columns (the mean's <= 3
#: keep the per-column loop, bit for bit)
_MANY_COLUMNS = 8


def _project_tensor_blocks(out: FloatArray, pairs: list, ix: NDArray[np.intp], iy: NDArray[np.intp],
                           nx: int, ny: int, cols: FloatArray) -> None:
    """``out += sum_pairs fa^T G_k fb`` for every column k, on blocks of columns (bounded memory).

    ``G_k`` (nx, ny) accumulates ``w cols[:, k]`` at the rows' grid indices ``(ix, iy)``.
    """
    p = cols.shape[1]
    lin = ix * ny + iy
    step = max(1, int(4e6 // max(nx * ny, 1)))
    for (fa, fb), wk in pairs:
        mx, my = fa.shape[1], fb.shape[1]
        wc = wk[:, None] * cols
        for k0 in range(0, p, step):
            k1 = min(k0 + step, p)
            g = np.zeros((nx * ny, k1 - k0))
            np.add.at(g, lin, wc[:, k0:k1])
            t1 = np.tensordot(fa, g.reshape(nx, ny, k1 - k0), axes=([0], [0]))  # (mx, ny, pk)
            t2 = np.tensordot(t1, fb, axes=([1], [0]))  # (mx, pk, my)
            out[:, k0:k1] += t2.transpose(0, 2, 1).reshape(mx * my, k1 - k0)


def _hilbert_project(basis: HilbertBasis, xy: FloatArray, u: FloatArray | None, cols: FloatArray,
                     var: FloatArray, chunk: int = 4096) -> FloatArray:
    """``Phi^T D^-1 Y`` for several right-hand sides ``Y`` (n, p) of value or derivative rows: (M, p).

    Observations on a tensor grid use per-axis products; scattered ones build Phi in chunks.
    """
    m = basis.size
    n, p = cols.shape
    out = np.zeros((m, p))
    if n == 0 or p == 0:
        return out
    w = 1.0 / var
    ux, ix = _tensor_index(xy[:, 0])
    uy, iy = _tensor_index(xy[:, 1])
    if ux.size * uy.size <= 4 * n:
        px, py = basis.phi(0, ux), basis.phi(1, uy)
        if u is None:
            pairs = [((px, py), w)]
        else:
            dx, dy = basis.phi(0, ux, derivative=True), basis.phi(1, uy, derivative=True)
            pairs = [((dx, py), w * u[:, 0]), ((px, dy), w * u[:, 1])]
        if p > _MANY_COLUMNS:  # the attitude bias's hundreds of columns: blocks of columns at once
            _project_tensor_blocks(out, pairs, ix, iy, ux.size, uy.size, cols)
            return out
        for (fa, fb), wk in pairs:
            for k in range(p):
                g = np.zeros((ux.size, uy.size))
                np.add.at(g, (ix, iy), wk * cols[:, k])
                out[:, k] += (fa.T @ g @ fb).ravel()
        return out
    for c0 in range(0, n, chunk):
        h = _design_rows(basis, xy[c0:c0 + chunk], None if u is None else u[c0:c0 + chunk])
        out += h.T @ (w[c0:c0 + chunk, None] * cols[c0:c0 + chunk])
    return out


def _design_rows(basis: HilbertBasis, xy: FloatArray, u: FloatArray | None,
                 row_scale: FloatArray | None = None) -> FloatArray:
    """Rows of Phi: basis values (``u is None``) or ``u . grad phi_j`` at points, (N, M).

    ``row_scale`` (N,) multiplies each row (folded into the per-axis factors: one pass over N x M).
    """
    n = xy.shape[0]
    mx, my = basis.n_basis
    px, py = basis.phi(0, xy[:, 0]), basis.phi(1, xy[:, 1])
    if row_scale is not None:
        py = py * row_scale[:, None]
    if u is None:
        return (px[:, :, None] * py[:, None, :]).reshape(n, mx * my)
    dx, dy = basis.phi(0, xy[:, 0], derivative=True), basis.phi(1, xy[:, 1], derivative=True)
    if row_scale is not None:
        dy = dy * row_scale[:, None]
    h = (u[:, 0, None, None] * dx[:, :, None]) * py[:, None, :]
    h += (u[:, 1, None, None] * px[:, :, None]) * dy[:, None, :]
    return h.reshape(n, mx * my)


@dataclass(frozen=True)
class _HilbertPosterior:
    basis: HilbertBasis
    kernel: Kernel
    mean: _Mean
    sqrt_s: FloatArray  # (M,)
    chol_f: FloatArray  # (M, M) Fortran, lower Cholesky of A
    weights: FloatArray  # (M,) posterior mean of w = S^1/2 A^-1 b
    lml: float
    prior: _MeanPrior = field(default_factory=lambda: _MeanPrior(np.zeros(0)))
    delta_beta: FloatArray = field(default_factory=lambda: np.zeros(0))  # (p,) coefficients minus beta_0
    beta_cov: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))  # (p, p) their posterior cov
    e_mat: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))  # (M, p) C Phi^T D^-1 H


def _hilbert_marginal_mean(post: _HilbertPosterior, q: FloatArray, hdh: FloatArray, hdy: FloatArray,
                           rhs: FloatArray) -> _HilbertPosterior:
    """Marginalise the mean coefficients' prior into a reduced-rank posterior (R&W 2006, eqs 2.41-2.42).

    With ``K = Phi S Phi^T + D`` the GP's noisy covariance, ``Q = Phi^T D^-1 H`` (M, p),
    ``C = S^1/2 A^-1 S^1/2`` and ``E = C Q``: ``H^T K^-1 H = H^T D^-1 H - Q^T E``,
    ``H^T K^-1 y = H^T D^-1 y - E^T r``; the coefficients' posterior is ``N(beta_0 + Sigma g,
    Sigma = (B^-1 + H^T K^-1 H)^-1)``, the weights' mean ``C (r - Q delta)``, and each prediction's
    variance gains ``R^T Sigma R`` with ``R = h(x) - E^T phi(x)``. The likelihood becomes that of
    ``K + H B H^T`` (matrix determinant lemma and Woodbury).
    """
    prior = post.prior
    if prior.n == 0:
        return post
    sq = post.sqrt_s
    e_mat = sq[:, None] * lapack.dpotrs(post.chol_f, sq[:, None] * q, lower=1)[0]
    g_mat = hdh - q.T @ e_mat
    g_vec = hdy - e_mat.T @ rhs
    prec = g_mat + np.diag(1.0 / prior.var)
    lp = np.linalg.cholesky(prec)
    beta_cov = np.linalg.inv(prec)
    beta_cov = 0.5 * (beta_cov + beta_cov.T)
    delta = beta_cov @ g_vec
    weights = sq * lapack.dpotrs(post.chol_f, sq * (rhs - q @ delta), lower=1)[0]
    lml = (post.lml - 0.5 * float(np.sum(np.log(prior.var))) - float(np.sum(np.log(np.diag(lp))))
           + 0.5 * float(g_vec @ delta))
    return _HilbertPosterior(post.basis, post.kernel, post.mean, sq, post.chol_f, weights, lml, prior, delta,
                             beta_cov, e_mat)


def _hilbert_solve(stats_e: _HilbertStats, stats_d: _HilbertStats, basis: HilbertBasis,
                   kernel: Kernel, scale_e: float, scale_d: float,
                   jitter: float = 0.0) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """Cholesky of ``A = I + S^1/2 (G_e / s_e + G_d / s_d) S^1/2`` and eq 75 in reduced-rank form.

    Returns ``(sqrt_s, chol_f, beta = A^-1 b, lml)`` with ``b = S^1/2 (r_e / s_e + r_d / s_d)``.
    """
    sqrt_s = np.sqrt(basis.prior_weights(kernel))
    a = stats_e.gram * (1.0 / scale_e)
    if stats_d.n:
        a = a + stats_d.gram * (1.0 / scale_d)
    a = a * sqrt_s[:, None]
    a *= sqrt_s[None, :]
    a[np.diag_indices_from(a)] += 1.0 + jitter
    b = sqrt_s * (stats_e.rhs / scale_e + stats_d.rhs / scale_d)
    chol, info = lapack.dpotrf(a.T, lower=1, clean=1, overwrite_a=1)  # a is symmetric: a.T is F-order
    if info != 0:
        raise np.linalg.LinAlgError("reduced-rank system not positive definite")
    beta = lapack.dpotrs(chol, b, lower=1)[0]
    n = stats_e.n + stats_d.n
    yy = stats_e.yy / scale_e + stats_d.yy / scale_d
    logdet_d = stats_e.logdet + stats_e.n * math.log(scale_e) + stats_d.logdet + stats_d.n * math.log(scale_d)
    logdet_a = 2.0 * float(np.sum(np.log(np.diag(chol))))
    lml = -0.5 * (yy - float(b @ beta)) - 0.5 * (logdet_a + logdet_d) - 0.5 * n * math.log(2.0 * math.pi)
    return sqrt_s, chol, beta, lml


def _hilbert_covariance_of_weights(post: _HilbertPosterior) -> FloatArray:
    """``C = S^1/2 A^-1 S^1/2``, the posterior covariance of the basis weights, (M, M)."""
    ainv, info = lapack.dpotri(post.chol_f, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError("reduced-rank inverse failed")
    # dpotri fills the lower triangle; the upper one is still the zeros of the clean factor
    c = ainv + ainv.T
    c[np.diag_indices_from(c)] *= 0.5
    c *= post.sqrt_s[:, None]
    c *= post.sqrt_s[None, :]
    return c


def _hilbert_predict(post: _HilbertPosterior, xq: FloatArray, return_std: bool,
                     cov_w: FloatArray | None = None, chunk: int = 2048) -> tuple[FloatArray, FloatArray | None]:
    """Mean and latent std at scattered points. Outside the box: the prior (mean surface, sqrt(alpha)).

    With the attitude bias a prediction row's bias columns are zero, so only the mean surface's few
    columns enter ``h^T delta`` and the prior-side ``h^T Sigma h``; ``R = h - E^T phi`` (all columns) is
    formed per chunk of at most ~1e6 numbers.
    """
    basis, kernel = post.basis, post.kernel
    p, nm = post.prior.n, post.prior.n_mean
    many = post.prior.n_bias > 0  # the bias's hundreds of columns: matmul quadratic forms, bounded chunks
    hm = post.mean.value_basis(xq)[:, :nm]  # (Q, n_mean)
    mean = post.mean(xq)
    mean += hm @ post.delta_beta[:nm]
    var = np.full(xq.shape[0], kernel.variance) if return_std else None
    if return_std and p:
        var += _quad_rows(hm, post.beta_cov[:nm, :nm], False)
    inside = np.flatnonzero(basis.contains(xq))
    if return_std and cov_w is None:
        cov_w = _hilbert_covariance_of_weights(post)
    if many:
        chunk = max(1, min(chunk, int(1e6 // p)))
    for c0 in range(0, inside.size, chunk):
        idx = inside[c0:c0 + chunk]
        h = _design_rows(basis, xq[idx], None)
        mean[idx] += h @ post.weights
        if return_std:
            # posterior variance of the truncated model plus the prior variance of the truncated terms
            posterior = np.einsum("ij,ij->i", h @ cov_w, h)
            var[idx] = posterior + truncation_variance(basis, kernel, xq[idx, 0], xq[idx, 1])
            if p:
                r = -(h @ post.e_mat)
                r[:, :nm] += hm[idx]
                var[idx] += _quad_rows(r, post.beta_cov, many)
    std = None if var is None else np.sqrt(np.maximum(var, 0.0))
    return mean, std


def _hilbert_grid_bias_var(post: _HilbertPosterior, x: FloatArray, y: FloatArray, px: FloatArray,
                           py: FloatArray, hm: FloatArray) -> FloatArray:
    """``R^T Sigma R`` on the grid (ny, nx) with the bias columns, by blocks of grid rows.

    ``hm`` (ny * nx, n_mean) is the mean surface's basis (the bias columns are zero at predictions);
    ``E^T phi`` is built per block from the per-axis factors, so memory is bounded by ~1e6 numbers per
    block, not cells x columns.
    """
    mx, my = post.basis.n_basis
    p, nm = post.prior.n, post.prior.n_mean
    e3 = post.e_mat.reshape(mx, my, p)
    out = np.empty((y.size, x.size))
    step = max(1, int(1e6 // (p * max(x.size, mx))))
    hm3 = hm.reshape(y.size, x.size, nm)
    for j0 in range(0, y.size, step):
        j1 = min(j0 + step, y.size)
        ty = np.tensordot(py[j0:j1], e3, axes=([1], [1]))  # (nyc, mx, p)
        r = -np.matmul(px, ty)  # (nyc, nx, p)
        r[:, :, :nm] += hm3[j0:j1]
        out[j0:j1] = _quad_rows(r, post.beta_cov, True)
    return out


def _hilbert_predict_grid(post: _HilbertPosterior, x: FloatArray, y: FloatArray, return_std: bool,
                          cov_w: FloatArray | None = None) -> tuple[FloatArray, FloatArray | None]:
    """Mean and std on the tensor grid ``(y[i], x[j])`` -> arrays (ny, nx), per-axis products."""
    basis, kernel = post.basis, post.kernel
    mx, my = basis.n_basis
    xx, yy = np.meshgrid(x, y)
    cells = np.column_stack([xx.ravel(), yy.ravel()])
    p = post.prior.n
    many, nm = post.prior.n_bias > 0, post.prior.n_mean
    hm = post.mean.value_basis(cells)[:, :nm]  # (ny * nx, n_mean): the bias columns are zero at predictions
    mean = (post.mean(cells) + hm @ post.delta_beta[:nm]).reshape(y.size, x.size)
    px, py = basis.phi(0, x), basis.phi(1, y)  # (nx, mx), (ny, my)
    wmat = post.weights.reshape(mx, my)
    mean += (px @ wmat @ py.T).T
    std = None
    if return_std:
        if cov_w is None:
            cov_w = _hilbert_covariance_of_weights(post)
        c4 = cov_w.reshape(mx, my, mx, my).transpose(0, 2, 1, 3).reshape(mx * mx, my * my)
        qx = (px[:, :, None] * px[:, None, :]).reshape(x.size, mx * mx)
        qy = (py[:, :, None] * py[:, None, :]).reshape(y.size, my * my)
        posterior = ((qx @ c4) @ qy.T).T  # (ny, nx)
        var = posterior + truncation_variance(basis, kernel, x, y, grid=True)
        if many:
            var += _hilbert_grid_bias_var(post, x, y, px, py, hm)
        elif p:
            # R = h(x) - E^T phi(x): per coefficient a per-axis product on the grid
            r = hm.reshape(y.size, x.size, p).copy()
            for k in range(p):
                r[:, :, k] -= (px @ post.e_mat[:, k].reshape(mx, my) @ py.T).T
            var += _quad_rows(r, post.beta_cov, False)
        std = np.sqrt(np.maximum(var, 0.0))
    outside = ~basis.contains(cells).reshape(y.size, x.size)
    if outside.any():
        ho = hm.reshape(y.size, x.size, nm)[outside]
        mean[outside] = post.mean(cells[outside.ravel()]) + ho @ post.delta_beta[:nm]
        if std is not None:
            std[outside] = np.sqrt(kernel.variance + _quad_rows(ho, post.beta_cov[:nm, :nm], False))
    return mean, std


# ---------------------------------------------------------------------------------------------------
# Public model
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GridPrediction:
    """A gridded terrain map, north-up like a GeoTIFF.

    ``mean[i, j]`` and ``std[i, j]`` are at the cell centre ``(x[j], y[i])``; ``x`` increases, ``y``
    decreases (row 0 is the northern edge).

    Attributes
    ----------
    x : (nx,) cell-centre eastings [m]
    y : (ny,) cell-centre northings [m], decreasing
    mean : (ny, nx) posterior mean elevation [m]
    std : (ny, nx) posterior latent std [m], or None
    bounds : (xmin, xmax, ymin, ymax) outer edges of the grid [m]
    resolution_m : cell size [m]
    """

    x: FloatArray
    y: FloatArray
    mean: FloatArray
    std: FloatArray | None
    bounds: tuple[float, float, float, float]
    resolution_m: float


def grid_axes(bounds: tuple[float, float, float, float], resolution_m: float) -> tuple[FloatArray, FloatArray]:
    """Cell-centre axes of a north-up grid: ``x`` increasing, ``y`` decreasing.

    ``bounds = (xmin, xmax, ymin, ymax)`` (the order of ``sim.terrain.Terrain.bounds``) are the outer
    cell edges; the cell count per axis is
    ``round((max - min) / resolution_m)``.
    """
    xmin, xmax, ymin, ymax = (float(b) for b in bounds)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"bounds must be (xmin, xmax, ymin, ymax) with max > min, got {bounds}")
    if not (resolution_m > 0 and math.isfinite(resolution_m)):
        raise ValueError(f"resolution_m must be > 0, got {resolution_m}")
    nx = max(1, int(round((xmax - xmin) / resolution_m)))
    ny = max(1, int(round((ymax - ymin) / resolution_m)))
    x = xmin + (np.arange(nx) + 0.5) * resolution_m
    y = ymax - (np.arange(ny) + 0.5) * resolution_m
    return x, y


@dataclass
class TerrainGP:
    """Gaussian-process terrain map from elevation and slope observations (thesis chapter 5).

    Parameters
    ----------
    kernel : SquaredExponential
        Covariance (eq 51). Default: the thesis's alpha = 10 m^2, gamma = 315 m^2 (l = 17.7 m).
    mean : {"plane", "constant", "zero"}
        Mean surface fitted to the elevation observations by inverse-variance weighted least squares;
        far from the data the map falls back to it.
    solver : {"exact", "scalable"}
        Dense blocked Cholesky (reference) or reduced-rank Hilbert-space GP.
    elevation_noise_scale, slope_noise_scale : float
        Multipliers on the given noise variances (fitted by ``optimize=True``).
    jitter : float
        Relative diagonal jitter: ``jitter * alpha`` on elevation rows, ``jitter * alpha / l^2`` on slope
        rows (exact solver).
    domain : (xmin, xmax, ymin, ymax) or None
        Region the scalable solver's basis must cover besides the data (e.g. the map you will ask for).
        Outside the box (domain or data, plus the margin) the scalable map is the prior.
    basis_factor, margin_lengthscales, max_basis :
        Scalable solver basis (see :meth:`HilbertBasis.for_region`).
    mean_prior_std : (offset_std_m, gradient_std) or None
        Prior std of the mean's coefficients about their prior centre: offset [m] and each
        gradient component [m/m]. The coefficients are marginalised (both solvers), so the posterior mean
        surface is the generalised-least-squares one and its uncertainty (growing with the distance from
        the data) is part of the predictive std. None: the fitted mean is held fixed and certain.
    mean_prior_gradient : (2,) or None
        Centre of the plane gradient's prior [m/m] (``mean="plane"``), e.g. 0 with ``gradient_std`` the
        tilt of site-sized windows of a regional DEM (an informative prior from outside the data). None:
        centred on the weighted least-squares fit to the elevations (with a vague ``gradient_std``).
    attitude_bias : AttitudeBias or None
        Model the rover's attitude error in the slopes as a Gauss-Markov bias along the travelled distance
        (needs slopes with a path design, :func:`arcticnav.mapping.observations.grid_slopes` with
        ``path_m=``): its knot values are marginalised with the mean's coefficients (both solvers; the log
        marginal likelihood includes them), so an error that persists over several nodes is not read as
        terrain. The slopes' own variances should then hold the white part only (``error_correlation=0``).
        None (default): the diagonal noise model.

    Notes
    -----
    ``fit`` stores the posterior on the object and returns it (scikit-learn style); the observations
    are copied, never modified. ``kernel_``, ``elevation_noise_scale_`` and ``slope_noise_scale_`` hold
    the values in use after ``fit`` (the fitted ones when ``optimize=True``).
    """

    kernel: Kernel = field(default_factory=SquaredExponential)
    mean: MeanKind = "plane"
    solver: SolverKind = "exact"
    elevation_noise_scale: float = 1.0
    slope_noise_scale: float = 1.0
    jitter: float = 1e-8
    domain: tuple[float, float, float, float] | None = None
    basis_factor: float = 4.5
    margin_lengthscales: float = 2.5
    max_basis: int = 6400
    mean_prior_std: tuple[float, float] | None = (100.0, 0.5)
    mean_prior_gradient: tuple[float, float] | None = None
    attitude_bias: AttitudeBias | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.kernel, (SquaredExponential, SumKernel)):
            raise ValueError(f"kernel must be a SquaredExponential or SumKernel, got {type(self.kernel).__name__}")
        if self.mean not in ("plane", "constant", "zero"):
            raise ValueError(f"mean must be 'plane', 'constant' or 'zero', got {self.mean!r}")
        if self.solver not in ("exact", "scalable"):
            raise ValueError(f"solver must be 'exact' or 'scalable', got {self.solver!r}")
        for name in ("elevation_noise_scale", "slope_noise_scale", "basis_factor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"TerrainGP.{name} must be > 0, got {v!r}")
        if self.mean_prior_std is not None:
            mp = tuple(float(v) for v in self.mean_prior_std)
            if len(mp) != 2 or not all(math.isfinite(v) and v > 0 for v in mp):
                raise ValueError(f"mean_prior_std must be (offset_std_m, gradient_std) > 0 or None, got "
                                 f"{self.mean_prior_std!r}")
            self.mean_prior_std = mp  # type: ignore[assignment]
        if self.mean_prior_gradient is not None:
            g = tuple(float(v) for v in np.ravel(self.mean_prior_gradient))
            if len(g) != 2 or not all(math.isfinite(v) for v in g):
                raise ValueError(f"mean_prior_gradient must be two finite numbers [m/m], got "
                                 f"{self.mean_prior_gradient!r}")
            self.mean_prior_gradient = g  # type: ignore[assignment]
        if self.attitude_bias is not None and not isinstance(self.attitude_bias, AttitudeBias):
            raise ValueError(f"attitude_bias must be an AttitudeBias or None, got {type(self.attitude_bias).__name__}")
        if not (math.isfinite(self.jitter) and self.jitter >= 0):
            raise ValueError(f"TerrainGP.jitter must be >= 0, got {self.jitter!r}")
        if self.domain is not None:
            d = tuple(float(v) for v in self.domain)
            if len(d) != 4 or not (d[1] > d[0] and d[3] > d[2]):
                raise ValueError(f"domain must be (xmin, xmax, ymin, ymax) with max > min, got {self.domain}")
            self.domain = d  # type: ignore[assignment]
        self._post: _ExactPosterior | _HilbertPosterior | None = None
        self._cov_w: FloatArray | None = None
        self.kernel_ = self.kernel
        self.elevation_noise_scale_ = self.elevation_noise_scale
        self.slope_noise_scale_ = self.slope_noise_scale

    @classmethod
    def from_config(cls, cfg: object) -> TerrainGP:
        """Build from a config object or mapping (kiss-icp style factory).

        Recognised fields (all optional): ``variance_m2``, ``lengthscale_m`` (or ``kernel_terms``: a list of
        ``(variance_m2, lengthscale_m)`` pairs for a sum kernel), ``mean``, ``solver``,
        ``elevation_noise_scale``, ``slope_noise_scale``, ``jitter``, ``domain_m`` (xmin, xmax, ymin, ymax),
        ``basis_factor``, ``margin_lengthscales``, ``max_basis``, ``mean_prior_std``, ``mean_prior_gradient``,
        ``attitude_sigma`` [tan] with ``attitude_corr_m`` [m] (:class:`AttitudeBias`). The intended home of these fields is a
        ``MappingConfig`` model in :mod:`arcticnav.config`.
        """
        get = cfg.get if isinstance(cfg, dict) else (lambda k, d=None: getattr(cfg, k, d))
        terms = get("kernel_terms")
        if terms:
            parts = [SquaredExponential(float(a), float(l)) for a, l in terms]
            kernel: Kernel = parts[0] if len(parts) == 1 else SumKernel(tuple(parts))
        else:
            kernel = SquaredExponential(float(get("variance_m2", 10.0)), float(get("lengthscale_m", math.sqrt(315.0))))
        return cls(kernel=kernel, mean=get("mean", "plane"), solver=get("solver", "exact"),
                   elevation_noise_scale=float(get("elevation_noise_scale", 1.0)),
                   slope_noise_scale=float(get("slope_noise_scale", 1.0)), jitter=float(get("jitter", 1e-8)),
                   domain=get("domain_m"), basis_factor=float(get("basis_factor", 4.5)),
                   margin_lengthscales=float(get("margin_lengthscales", 2.5)),
                   max_basis=int(get("max_basis", 6400)),
                   mean_prior_std=get("mean_prior_std", (100.0, 0.5)),
                   mean_prior_gradient=get("mean_prior_gradient"),
                   attitude_bias=(None if get("attitude_sigma") is None else
                                  AttitudeBias(float(get("attitude_sigma")), float(get("attitude_corr_m", 20.0)))))

    # -- fitting ------------------------------------------------------------------------------------

    def fit(self, elevations: ElevationObs | None = None, slopes: SlopeObs | None = None, *,
            optimize: bool = False) -> TerrainGP:
        """Condition the GP on the observations (eqs 53-55, 62).

        Parameters
        ----------
        elevations : ElevationObs, optional
        slopes : SlopeObs, optional
            At least one of the two, non-empty.
        optimize : bool
            First fit variance(s), length scale(s) and the noise scales by maximising the log marginal
            likelihood (eq 75; :func:`arcticnav.mapping.hyperparameters.fit_hyperparameters`, with its
            default, coarser basis for the scalable solver), starting from ``kernel``.

        Returns
        -------
        TerrainGP
            ``self``, fitted.
        """
        design = _design(elevations, slopes)
        kernel, se, sd = self.kernel, self.elevation_noise_scale, self.slope_noise_scale
        if optimize:
            from arcticnav.mapping.hyperparameters import fit_hyperparameters

            res = fit_hyperparameters(elevations, slopes, kernel=kernel, mean=self.mean,
                                      solver=self.solver, elevation_noise_scale=se, slope_noise_scale=sd,
                                      margin_lengthscales=self.margin_lengthscales,
                                      attitude_bias=self.attitude_bias)
            kernel, se, sd = res.kernel, res.elevation_noise_scale, res.slope_noise_scale
        self._post = self._solve(design, kernel, se, sd)
        self._cov_w = None
        self.kernel_, self.elevation_noise_scale_, self.slope_noise_scale_ = kernel, se, sd
        return self

    def _region(self, design: _Design) -> tuple[float, float, float, float]:
        b = design.bounds()
        if self.domain is not None:
            d = self.domain
            b = (min(b[0], d[0]), max(b[1], d[1]), min(b[2], d[2]), max(b[3], d[3]))
        # a degenerate extent (all points on a line) still needs a box
        return b

    def _solve(self, design: _Design, kernel: Kernel, se: float, sd: float):
        centre = self.mean_prior_gradient if self.mean == "plane" else None
        mean = _fit_mean(design, self.mean, centre)
        prior = _mean_prior(mean, self.mean_prior_std)
        if self.solver == "exact":
            return _exact_fit(design, kernel, mean, se, sd, self.jitter, prior=prior, bias=self.attitude_bias)
        bias_cols = _bias_columns(design, self.attitude_bias)
        basis = HilbertBasis.for_region(self._region(design), kernel.min_lengthscale,
                                        basis_factor=self.basis_factor, max_basis=self.max_basis,
                                        margin_m=basis_margin_m(kernel, self.margin_lengthscales))
        y = _residuals(design, mean)
        n_e = design.n_e
        stats_e = _hilbert_stats(basis, design.xy_e, None, y[:n_e], design.var_e)
        stats_d = _hilbert_stats(basis, design.xy_d, design.u_d, y[n_e:], design.var_d)
        sqrt_s, chol, beta, lml = _hilbert_solve(stats_e, stats_d, basis, kernel, se, sd)
        post = _HilbertPosterior(basis, kernel, mean, sqrt_s, chol, sqrt_s * beta, lml, prior)
        prior, h = _with_bias(prior, _mean_design(design, mean)[:, : prior.n], bias_cols)
        if prior.n == 0:
            return post
        post = replace(post, prior=prior)
        ve, vd = se * design.var_e, sd * design.var_d
        q = (_hilbert_project(basis, design.xy_e, None, h[:n_e], ve)
             + _hilbert_project(basis, design.xy_d, design.u_d, h[n_e:], vd))
        dinv = np.concatenate([1.0 / ve, 1.0 / vd])
        hdh = (h * dinv[:, None]).T @ h
        hdy = (h * dinv[:, None]).T @ y
        rhs = stats_e.rhs / se + stats_d.rhs / sd
        return _hilbert_marginal_mean(post, q, hdh, hdy, rhs)

    # -- queries ------------------------------------------------------------------------------------

    def _require_fit(self):
        if self._post is None:
            raise ValueError("TerrainGP is not fitted: call .fit(elevations=..., slopes=...) first")
        return self._post

    def _weight_cov(self) -> FloatArray:
        if self._cov_w is None:
            self._cov_w = _hilbert_covariance_of_weights(self._post)  # type: ignore[arg-type]
        return self._cov_w

    def predict(self, xy: ArrayLike, return_std: bool = True) -> tuple[FloatArray, FloatArray | None]:
        """Posterior mean elevation and latent std at points.

        Parameters
        ----------
        xy : (Q, 2) array_like
            World x, y [m].
        return_std : bool
            Also return the std (eq 55's diagonal, without observation noise).

        Returns
        -------
        mean : (Q,) ndarray [m]
        std : (Q,) ndarray [m] or None
        """
        post = self._require_fit()
        xq = np.asarray(xy, dtype=np.float64)
        if xq.ndim != 2 or xq.shape[1] != 2:
            raise ValueError(f"xy must have shape (Q, 2) [m], got {xq.shape}")
        if not np.all(np.isfinite(xq)):
            raise ValueError("xy contains NaN or inf")
        if xq.shape[0] == 0:
            return np.zeros(0), (np.zeros(0) if return_std else None)
        if isinstance(post, _ExactPosterior):
            return _exact_predict(post, xq, return_std)
        return _hilbert_predict(post, xq, return_std, self._weight_cov() if return_std else None)

    def predict_grid(self, bounds: tuple[float, float, float, float], resolution: float,
                     return_std: bool = True) -> GridPrediction:
        """Mean (and std) on a north-up grid of cell centres.

        Parameters
        ----------
        bounds : (xmin, xmax, ymin, ymax)
            Outer cell edges [m].
        resolution : float
            Cell size [m].
        return_std : bool

        Returns
        -------
        GridPrediction
        """
        post = self._require_fit()
        x, y = grid_axes(bounds, resolution)
        if isinstance(post, _HilbertPosterior):
            mean, std = _hilbert_predict_grid(post, x, y, return_std,
                                              self._weight_cov() if return_std else None)
        else:
            xx, yy = np.meshgrid(x, y)
            m, s = _exact_predict(post, np.column_stack([xx.ravel(), yy.ravel()]), return_std)
            mean = m.reshape(y.size, x.size)
            std = None if s is None else s.reshape(y.size, x.size)
        return GridPrediction(x, y, mean, std, tuple(float(b) for b in bounds), float(resolution))

    def log_marginal_likelihood(self) -> float:
        """Eq 75 at the fitted hyperparameters, of the residuals about the mean surface [nats]."""
        return float(self._require_fit().lml)

    @property
    def mean_surface(self) -> tuple[float, FloatArray, FloatArray]:
        """Posterior mean surface ``(offset [m], gradient (2,) [m/m], reference xy (2,) [m])``."""
        post = self._require_fit()
        m = post.mean
        coef = np.concatenate([[m.offset_m], m.gradient])
        n_mean = post.prior.n_mean
        coef[:n_mean] += post.delta_beta[:n_mean]
        return float(coef[0]), coef[1:].copy(), m.ref_xy.copy()

    @property
    def n_basis(self) -> int | None:
        """Number of basis functions of the scalable solver (None for the exact one)."""
        post = self._require_fit()
        return post.basis.size if isinstance(post, _HilbertPosterior) else None
