"""Simulated rover sensors: consumer GPS, track odometry and a 3-axis accelerometer (issue 2, item 5).

Each simulator is fed the true quantity at its own rate and returns the message a real rover would
log (:mod:`arcticnav.types`). All randomness comes from the ``rng`` passed in: at construction a
simulator spawns its own child generators from it (``Generator.spawn``), so the noise of one sensor
does not depend on how often the others are sampled, and one seed reproduces a traverse.

GPS (thesis 4.3.7): 1 Hz fixes with HDOP/VDOP, reported covariance
``diag((sigma*HDOP)^2, (sigma*HDOP)^2, (sigma*VDOP)^2)`` (thesis eq. 50, DESIGN.md), and two error models:

``"white"``
    independent N(0, (sigma*HDOP)^2) per horizontal axis and N(0, (sigma*VDOP)^2) vertically at every fix,
    as the thesis simulated its GPS (4.4).
``"markov"``
    a first-order Gauss-Markov drift per axis (stationary std sigma*HDOP, vertical sigma*VDOP, correlation
    time ``markov_tau_s``), like the slowly wandering error of a real consumer receiver, plus white jitter
    of std ``markov_white_sigma_m`` on every axis.

A Gauss-Markov process x with stationary std s and correlation time tau is stepped exactly over any
interval dt: ``x' = phi x + w``, ``phi = exp(-dt/tau)``, ``w ~ N(0, s^2 (1 - phi^2))``; its
autocorrelation is ``exp(-|lag|/tau)``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from arcticnav.config import GpsConfig, ImuConfig, OdometryConfig
from arcticnav.geometry import enu_to_geodetic, quat_from_euler
from arcticnav.types import GeodeticOrigin, GpsFix, ImuSample, Odometry

FloatArray = NDArray[np.float64]

SECONDS_PER_HOUR = 3600.0  # [s/h]
#: Largest decay (sum of dt/tau) handled in one vectorised block of :func:`gauss_markov_series`; keeps
#: the block's scale factors below e^30 so the closed form stays accurate to ~1e-12.
_MAX_BLOCK_DECAY = 30.0


# --------------------------------------------------------------------------------------------------
# Gauss-Markov processes
# --------------------------------------------------------------------------------------------------


def _check_interval(dt_s: ArrayLike) -> FloatArray:
    dt = np.asarray(dt_s, dtype=np.float64)
    if not np.all(np.isfinite(dt)) or np.any(dt < 0):
        raise ValueError(f"expected finite, non-negative time steps [s], got {dt_s!r}")
    return dt


def gauss_markov_step(
    state: ArrayLike, dt_s: float, tau_s: float, std: float, rng: np.random.Generator
) -> FloatArray:
    """Advance a first-order Gauss-Markov process exactly over ``dt_s``.

    Parameters
    ----------
    state : array_like
        Current value(s), any shape; each element is an independent process.
    dt_s : float
        Interval since ``state`` [s], >= 0 (0 returns ``state`` unchanged).
    tau_s : float
        Correlation time [s], > 0.
    std : float
        Stationary standard deviation, in the unit of ``state``.
    rng : numpy.random.Generator
        Source of the driving noise (one standard normal per element).

    Returns
    -------
    numpy.ndarray
        ``phi * state + N(0, std^2 (1 - phi^2))`` with ``phi = exp(-dt_s / tau_s)``, same shape as ``state``.
    """
    dt = float(_check_interval(dt_s))
    x = np.asarray(state, dtype=np.float64)
    phi = np.exp(-dt / tau_s)
    q_std = std * np.sqrt(-np.expm1(-2.0 * dt / tau_s))
    return phi * x + q_std * rng.standard_normal(x.shape)


def gauss_markov_series(
    n_samples: int,
    dt_s: float | ArrayLike,
    tau_s: float,
    std: float,
    rng: np.random.Generator,
    *,
    shape: tuple[int, ...] = (),
    initial: ArrayLike | None = None,
) -> FloatArray:
    """Sample a first-order Gauss-Markov process at ``n_samples`` epochs, vectorised.

    The same exact discretisation as :func:`gauss_markov_step` and the same draws: with a generator in
    the same state, ``gauss_markov_series`` equals a stationary draw followed by ``n_samples - 1`` calls
    of :func:`gauss_markov_step` (the GPS simulator's drift), to rounding.

    Parameters
    ----------
    n_samples : int
        Number of epochs, >= 1.
    dt_s : float or array_like
        Interval between consecutive epochs [s]: a scalar, or ``(n_samples - 1,)`` intervals.
    tau_s : float
        Correlation time [s], > 0.
    std : float
        Stationary standard deviation.
    rng : numpy.random.Generator
        Noise source.
    shape : tuple of int, optional
        Shape of one sample (independent processes), e.g. ``(3,)`` for three axes.
    initial : array_like, optional
        Value at the first epoch (broadcast to ``shape``); default: a draw from the stationary
        distribution N(0, std^2), so the series is stationary from the start.

    Returns
    -------
    numpy.ndarray
        ``(n_samples, *shape)`` float64.
    """
    if n_samples < 1:
        raise ValueError(f"expected n_samples >= 1, got {n_samples}")
    if tau_s <= 0:
        raise ValueError(f"expected a correlation time tau_s > 0 [s], got {tau_s}")
    dt = _check_interval(dt_s)
    decay = np.broadcast_to(dt / tau_s, (n_samples - 1,)).astype(np.float64)
    if initial is None:
        x0 = std * rng.standard_normal(shape)
    else:
        x0 = np.broadcast_to(np.asarray(initial, dtype=np.float64), shape).copy()
    noise = rng.standard_normal((n_samples - 1, *shape))
    innovations = noise * (std * np.sqrt(-np.expm1(-2.0 * decay))).reshape((-1,) + (1,) * len(shape))
    out = np.empty((n_samples, *shape))
    out[0] = x0
    out[1:] = _linear_recursion(x0, decay, innovations)
    return out


def _linear_recursion(x0: FloatArray, decay: FloatArray, innovations: FloatArray) -> FloatArray:
    """``x_k = exp(-decay_k) x_{k-1} + e_k`` for k = 1..m, vectorised in blocks.

    Within a block, ``x_k = P_k (x_b + sum_{j<=k} e_j / P_j)`` with ``P_k`` the product of the
    block's factors; blocks end before that product falls below ``exp(-_MAX_BLOCK_DECAY)``.
    """
    m = decay.shape[0]
    out = np.empty_like(innovations)
    if m == 0:
        return out
    extra_dims = (1,) * (innovations.ndim - 1)
    cumulative = np.cumsum(decay)
    block = np.floor(cumulative / _MAX_BLOCK_DECAY)
    starts = np.flatnonzero(np.r_[True, block[1:] != block[:-1]])
    ends = np.r_[starts[1:], m]
    x = x0
    for s, e in zip(starts, ends, strict=True):
        # The block's first step may decay by any amount: do it explicitly ...
        x = np.exp(-decay[s]) * x + innovations[s]
        out[s] = x
        if e > s + 1:
            # ... the rest decay by less than _MAX_BLOCK_DECAY in total relative to it.
            p = np.exp(-(cumulative[s + 1 : e] - cumulative[s])).reshape((-1,) + extra_dims)
            out[s + 1 : e] = p * (x + np.cumsum(innovations[s + 1 : e] / p, axis=0))
            x = out[e - 1]
    return out


def gauss_markov_stats(
    errors: ArrayLike, dt_s: float, *, method: Literal["efold", "lag1"] = "efold"
) -> tuple[float, float]:
    """Standard deviation and correlation time of a 1-D error series, as a Gauss-Markov process.

    Parameters
    ----------
    errors : array_like
        ``(n,)`` error series sampled every ``dt_s``; NaN entries (e.g. GPS outages) are gaps and are
        left out of every sum.
    dt_s : float
        Sampling interval [s], > 0.
    method : {"efold", "lag1"}
        ``"efold"`` (default): the lag where the autocorrelation function first falls below 1/e,
        interpolated log-linearly between samples; insensitive to white noise added to the process.
        ``"lag1"``: ``-dt / ln(rho_1)`` from the lag-1 autocorrelation, the efficient estimate for a pure
        Gauss-Markov series, but biased low when white jitter is added.

    Returns
    -------
    std : float
        Standard deviation about the mean, in the unit of ``errors``.
    tau_s : float
        Correlation time [s]. 0.0 when the series is uncorrelated at lag 1 (rho_1 <= 0), values below
        ``dt_s`` mean "decorrelated within one sample"; ``inf`` when the autocorrelation never drops
        below 1/e (``efold``) or rho_1 >= 1 (``lag1``).
    """
    x = np.asarray(errors, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"expected a 1-D error series, got shape {x.shape}")
    if not dt_s > 0:
        raise ValueError(f"expected a sampling interval dt_s > 0 [s], got {dt_s}")
    valid = np.isfinite(x)
    if valid.sum() < 3:
        raise ValueError(f"expected at least 3 finite errors, got {int(valid.sum())}")
    centred = np.where(valid, x - x[valid].mean(), 0.0)
    std = float(np.sqrt(np.mean(centred[valid] ** 2)))
    if std == 0.0:
        return 0.0, 0.0
    acf = _autocorrelation(centred, valid.astype(np.float64))
    if method == "lag1":
        rho1 = acf[1]
        if rho1 <= 0:
            return std, 0.0
        if rho1 >= 1:
            return std, float("inf")
        return std, float(-dt_s / np.log(rho1))
    if method != "efold":
        raise ValueError(f"unknown method {method!r}; expected 'efold' or 'lag1'")
    below = np.flatnonzero(acf < np.exp(-1.0))
    if below.size == 0:
        return std, float("inf")
    k = int(below[0])  # >= 1 since acf[0] == 1
    log_prev = np.log(acf[k - 1])
    fraction = (log_prev + 1.0) / (log_prev - np.log(acf[k])) if acf[k] > 0 else 0.0
    return std, float(dt_s * (k - 1 + fraction))


def _autocorrelation(centred: FloatArray, weights: FloatArray) -> FloatArray:
    """Autocorrelation at lags 0..n-1 of a zero-filled series with 0/1 ``weights`` (gaps), via FFT.

    Each lag's products are averaged over the pairs where both samples exist; lag 0 is 1.
    """
    n = centred.shape[0]
    n_fft = 1 << int(2 * n - 1).bit_length()
    f_x = np.fft.rfft(centred, n_fft)
    f_w = np.fft.rfft(weights, n_fft)
    products = np.fft.irfft(f_x * np.conj(f_x), n_fft)[:n]
    pairs = np.rint(np.fft.irfft(f_w * np.conj(f_w), n_fft)[:n])
    with np.errstate(invalid="ignore", divide="ignore"):
        covariance = np.where(pairs > 0, products / np.maximum(pairs, 1.0), np.nan)
    return covariance / covariance[0]


# --------------------------------------------------------------------------------------------------
# GPS
# --------------------------------------------------------------------------------------------------


class OutageProcess:
    """Two-state fix / no-fix process of a GPS receiver in continuous time.

    Outages have exponential lengths of mean ``mean_s``. While the fix is held, an outage starts with
    the constant hazard ``R / (1 - R * mean_s)`` (``R = rate_per_h / 3600``), chosen so that the long-run
    number of outages per hour is ``rate_per_h`` and the fraction of time without a fix is exactly
    ``R * mean_s``. The receiver has a fix at the first query.

    Parameters
    ----------
    rate_per_h : float
        Mean number of outages per hour [1/h], >= 0, with ``rate_per_h / 3600 * mean_s < 1``.
    mean_s : float
        Mean outage length [s], > 0.
    rng : numpy.random.Generator
        Source of the start and length draws.
    """

    def __init__(self, rate_per_h: float, mean_s: float, rng: np.random.Generator) -> None:
        rate_per_s = rate_per_h / SECONDS_PER_HOUR
        if rate_per_h < 0 or mean_s <= 0 or rate_per_s * mean_s >= 1.0:
            raise ValueError(
                f"expected outage_rate_per_h >= 0 and outage_mean_s > 0 with rate * mean < 1 "
                f"(the no-fix time fraction), got {rate_per_h} /h and {mean_s} s"
            )
        self._mean_s = mean_s
        # Mean time between outages while the fix is held [s]; inf: never.
        self._mean_up_s = (1.0 - rate_per_s * mean_s) / rate_per_s if rate_per_s > 0 else np.inf
        self._rng = rng
        self._next_start_s: float | None = None
        self._end_s = -np.inf
        self._t_prev_s = -np.inf

    def in_outage(self, t_s: float) -> bool:
        """Whether the receiver has no fix at ``t_s`` [s] (non-decreasing between calls)."""
        if t_s < self._t_prev_s:
            raise ValueError(f"time went backwards: {t_s} s after {self._t_prev_s} s")
        self._t_prev_s = t_s
        if self._next_start_s is None:
            self._next_start_s = t_s + self._draw_up_s()
        while t_s >= self._next_start_s:
            self._end_s = self._next_start_s + self._rng.exponential(self._mean_s)
            self._next_start_s = self._end_s + self._draw_up_s()
        return t_s < self._end_s

    def _draw_up_s(self) -> float:
        return float(self._rng.exponential(self._mean_up_s)) if np.isfinite(self._mean_up_s) else np.inf


class GpsSimulator:
    """Consumer GPS receiver: noisy fixes with DOP, two error models and outages (thesis 4.3.7).

    Error at each fix, world ENU [m]:

    - ``"white"``: ``(sigma*HDOP*n_e, sigma*HDOP*n_n, sigma*VDOP*n_u)``, n ~ N(0, 1) independent per fix.
    - ``"markov"``: ``(sigma*HDOP*z_e, sigma*HDOP*z_n, sigma*VDOP*z_u) + markov_white_sigma_m * n``,
      z a unit-variance Gauss-Markov process per axis with correlation time ``markov_tau_s`` (started
      from its stationary distribution, stepped exactly over the actual interval between calls, and
      kept evolving through outages), n white. The drift's std follows the current DOP; the jitter is
      DOP-independent. At constant HDOP the horizontal error std is
      ``sqrt((sigma*HDOP)^2 + markov_white_sigma_m^2)``.

    HDOP is ``hdop_mean + hdop_std * h`` with h its own unit Gauss-Markov process (``hdop_tau_s``), clipped
    below at ``min(hdop_min, hdop_mean)``, so ``hdop_std = 0`` gives exactly ``hdop_mean``;
    ``VDOP = vdop_per_hdop * HDOP``. The reported covariance is the convention of DESIGN.md (eq. 50):
    ``diag((sigma*HDOP)^2, (sigma*HDOP)^2, (sigma*VDOP)^2)``; it does not include the jitter.

    During an outage (:class:`OutageProcess`) the fix has ``status = -1`` and NaN position, lat/lon/alt,
    DOP and covariance.

    Parameters
    ----------
    config : GpsConfig
        Receiver model; ``rate_hz`` is the caller's business (call :meth:`fix` at that rate).
    origin : GeodeticOrigin
        Geodetic anchor of the world ENU frame.
    rng : numpy.random.Generator
        Noise source; four child generators (drift, white noise, HDOP, outages) are spawned from it.
    """

    def __init__(self, config: GpsConfig, origin: GeodeticOrigin, rng: np.random.Generator) -> None:
        self.config = config
        self.origin = origin
        self._drift_rng, self._white_rng, self._hdop_rng, outage_rng = rng.spawn(4)
        self._outages = OutageProcess(config.outage_rate_per_h, config.outage_mean_s, outage_rng)
        self._t_prev_s: float | None = None
        self._drift = np.zeros(3)  # unit-variance Gauss-Markov state per ENU axis (markov model)
        self._hdop_state = 0.0  # unit-variance Gauss-Markov state of the HDOP variation

    def fix(self, t_s: float, true_position_enu_m: ArrayLike) -> GpsFix:
        """One fix at ``t_s`` [s] of an antenna truly at ``true_position_enu_m`` ((3,) world ENU [m]).

        Times must not decrease between calls; the processes are stepped over the actual interval.
        """
        truth = np.asarray(true_position_enu_m, dtype=np.float64)
        if truth.shape != (3,) or not np.all(np.isfinite(truth)):
            raise ValueError(f"expected a finite (3,) true ENU position [m], got {true_position_enu_m!r}")
        if not np.isfinite(t_s):
            raise ValueError(f"expected a finite time [s], got {t_s}")
        cfg = self.config
        # Advance the slowly varying processes (they evolve whether or not there is a fix).
        if self._t_prev_s is None:
            self._hdop_state = float(self._hdop_rng.standard_normal())
            self._drift = self._drift_rng.standard_normal(3)
        else:
            dt_s = t_s - self._t_prev_s
            if dt_s < 0:
                raise ValueError(f"time went backwards: {t_s} s after {self._t_prev_s} s")
            self._hdop_state = float(
                gauss_markov_step(self._hdop_state, dt_s, cfg.hdop_tau_s, 1.0, self._hdop_rng)
            )
            if cfg.model == "markov":
                self._drift = gauss_markov_step(self._drift, dt_s, cfg.markov_tau_s, 1.0, self._drift_rng)
        self._t_prev_s = t_s
        no_fix = self._outages.in_outage(t_s)

        hdop = self._hdop(self._hdop_state)
        vdop = cfg.vdop_per_hdop * hdop
        axis_sigma_m = cfg.sigma_m * np.array([hdop, hdop, vdop])
        white = self._white_rng.standard_normal(3)
        if cfg.model == "white":
            error_m = axis_sigma_m * white
        else:
            error_m = axis_sigma_m * self._drift + cfg.markov_white_sigma_m * white

        if no_fix:
            nan3 = np.full(3, np.nan)
            return GpsFix(
                t_s=t_s, lat_deg=np.nan, lon_deg=np.nan, alt_m=np.nan, position_enu_m=nan3,
                covariance_enu_m2=np.full((3, 3), np.nan), hdop=np.nan, vdop=np.nan, status=-1,
            )
        position_m = truth + error_m
        lat_deg, lon_deg, alt_m = enu_to_geodetic(position_m, self.origin)
        return GpsFix(
            t_s=t_s,
            lat_deg=float(lat_deg),
            lon_deg=float(lon_deg),
            alt_m=float(alt_m),
            position_enu_m=position_m,
            covariance_enu_m2=np.diag(axis_sigma_m**2),
            hdop=hdop,
            vdop=vdop,
            status=0,
        )

    def _hdop(self, unit_state: float) -> float:
        cfg = self.config
        if cfg.hdop_std == 0:
            return float(cfg.hdop_mean)
        return float(max(cfg.hdop_mean + cfg.hdop_std * unit_state, min(cfg.hdop_min, cfg.hdop_mean)))


# --------------------------------------------------------------------------------------------------
# Odometry and accelerometer
# --------------------------------------------------------------------------------------------------


class OdometrySimulator:
    """Dead-reckoned track odometry of a skid-steered rover, in the planar odom frame.

    The inputs are the true track surface speeds (what ideal encoders would measure); the physics
    already makes the body slip relative to them. This adds the encoder errors: one per-traverse scale
    factor ``1 + N(0, scale_error_std_frac^2)`` common to both tracks (drawn once), and white noise
    ``N(0, (encoder_noise_frac * speed)^2)`` on each track at each update (a stopped track reads 0).
    Then ``v = (l + r) / 2``, ``w = (r - l) / effective_track_m`` and the pose is advanced along the
    exact arc of constant (v, w) over the interval since the previous call (chord ``v dt sinc(w dt/2)``
    along the mid-interval heading). The speeds given at a call are taken as the mean over the interval
    that ends there; the first call sets the time origin and returns the start pose.

    Parameters
    ----------
    config : OdometryConfig
        Error model and effective track separation.
    rng : numpy.random.Generator
        Noise source (a child generator is spawned from it).
    start_position_m : array_like, optional
        (3,) start position in the odom frame [m]; z stays constant (planar odometry).
    start_yaw_rad : float, optional
        Start heading [rad], counter-clockwise from the odom x axis.
    """

    def __init__(
        self,
        config: OdometryConfig,
        rng: np.random.Generator,
        *,
        start_position_m: ArrayLike = (0.0, 0.0, 0.0),
        start_yaw_rad: float = 0.0,
    ) -> None:
        start = np.asarray(start_position_m, dtype=np.float64)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"expected a finite (3,) start position [m], got {start_position_m!r}")
        if config.effective_track_m is None:
            raise ValueError("odometry needs effective_track_m (the recorder sets it from the rover geometry)")
        self.config = config
        (self._rng,) = rng.spawn(1)
        #: Per-traverse track-speed scale factor (1 = perfect encoders calibration).
        self.scale = float(1.0 + config.scale_error_std_frac * self._rng.standard_normal())
        self._x_m, self._y_m, self._z_m = (float(c) for c in start)
        self._yaw_rad = float(start_yaw_rad)
        self._t_prev_s: float | None = None

    def update(self, t_s: float, left_track_mps: float, right_track_mps: float) -> Odometry:
        """Integrate the measured track speeds up to ``t_s`` [s] and return the odometry message."""
        if not (np.isfinite(t_s) and np.isfinite(left_track_mps) and np.isfinite(right_track_mps)):
            raise ValueError(
                f"expected finite time and track speeds, got t={t_s}, l={left_track_mps}, r={right_track_mps}"
            )
        cfg = self.config
        noise = self._rng.standard_normal(2)
        left = self.scale * left_track_mps * (1.0 + cfg.encoder_noise_frac * noise[0])
        right = self.scale * right_track_mps * (1.0 + cfg.encoder_noise_frac * noise[1])
        v_mps = 0.5 * (left + right)
        w_radps = (right - left) / cfg.effective_track_m

        dt_s = 0.0 if self._t_prev_s is None else t_s - self._t_prev_s
        if dt_s < 0:
            raise ValueError(f"time went backwards: {t_s} s after {self._t_prev_s} s")
        self._t_prev_s = t_s
        half_turn_rad = 0.5 * w_radps * dt_s
        chord_m = v_mps * dt_s * np.sinc(half_turn_rad / np.pi)  # np.sinc(x) = sin(pi x) / (pi x)
        heading_rad = self._yaw_rad + half_turn_rad
        self._x_m += chord_m * np.cos(heading_rad)
        self._y_m += chord_m * np.sin(heading_rad)
        self._yaw_rad += 2.0 * half_turn_rad

        return Odometry(
            t_s=t_s,
            position_m=np.array([self._x_m, self._y_m, self._z_m]),
            orientation_wxyz=quat_from_euler(0.0, 0.0, self._yaw_rad),
            linear_velocity_mps=float(v_mps),
            angular_velocity_radps=float(w_radps),
        )


class Accelerometer:
    """3-axis accelerometer: true specific force + a constant per-axis bias + white noise.

    Parameters
    ----------
    config : ImuConfig
        ``bias_std_mps2`` (per-axis bias drawn once, N(0, bias_std^2)) and ``noise_std_mps2``.
    rng : numpy.random.Generator
        Noise source (a child generator is spawned from it).
    """

    def __init__(self, config: ImuConfig, rng: np.random.Generator) -> None:
        self.config = config
        (self._rng,) = rng.spawn(1)
        #: (3,) constant bias of this unit, body frame [m/s^2].
        self.bias_mps2 = config.bias_std_mps2 * self._rng.standard_normal(3)

    def sample(self, t_s: float, specific_force_body_mps2: ArrayLike) -> ImuSample:
        """Measured specific force at ``t_s`` [s] given the true (3,) body-frame one [m/s^2]."""
        f = np.asarray(specific_force_body_mps2, dtype=np.float64)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(
                f"expected a finite (3,) specific force [m/s^2], got {specific_force_body_mps2!r}"
            )
        noise = self.config.noise_std_mps2 * self._rng.standard_normal(3)
        return ImuSample(t_s=t_s, linear_acceleration_mps2=f + self.bias_mps2 + noise)
