"""GPS weighting of pose particles (thesis 4.3.7, eqs 48-50).

Each fix gives every particle the Gaussian weight of its position under the fix: covariance
``diag((sigma_rated HDOP)^2, (sigma_rated HDOP)^2, (sigma_rated VDOP)^2)`` (eq 50, DESIGN.md). The
particle trajectories are not moved, so landmarks need no correction. Fixes without a position (no fix,
NaN), or with a non-positive or non-finite DOP, are skipped (DESIGN.md reliability policy).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from arcticnav.types import GpsFix

FloatArray = NDArray[np.float64]


def usable(fix: GpsFix) -> bool:
    """True when the fix has a finite position and positive, finite HDOP and VDOP."""
    return bool(
        fix.valid
        and np.isfinite(fix.hdop) and fix.hdop > 0
        and np.isfinite(fix.vdop) and fix.vdop > 0
    )


def fix_covariance(fix: GpsFix, sigma_rated_m: float) -> FloatArray:
    """(3, 3) ENU covariance of eq 50 [m^2]."""
    if sigma_rated_m <= 0:
        raise ValueError(f"sigma_rated_m must be > 0, got {sigma_rated_m}")
    h2 = (sigma_rated_m * fix.hdop) ** 2
    return np.diag([h2, h2, (sigma_rated_m * fix.vdop) ** 2])


def gps_log_likelihood(positions_m: FloatArray, fix: GpsFix, *, sigma_rated_m: float) -> FloatArray | None:
    """log w_GPS (eq 48) of (N, 3) particle positions, or None when the fix is not usable.

    Parameters
    ----------
    positions_m : (N, 3) float64, base_link positions in world ENU [m]
    fix : GpsFix, with ``position_enu_m`` in the same world frame
    sigma_rated_m : rated accuracy sigma_GPS of the receiver [m]
    """
    p = np.asarray(positions_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"expected (N, 3) positions, got {p.shape}")
    if not usable(fix):
        return None
    var = np.diag(fix_covariance(fix, sigma_rated_m))
    dx = p - np.asarray(fix.position_enu_m, dtype=np.float64)[None, :]  # eq 49
    return -0.5 * np.sum(dx * dx / var, axis=1) - 0.5 * float(np.sum(np.log(2.0 * np.pi * var)))


class GpsOffsetFilter:
    """Error-state Kalman filter of the drift of the particle filter's frame, corrected by GPS.

    Beyond the thesis: a rigid translation of a particle *with its map* (or a yaw about it) changes no
    predicted pixel, so the camera cannot observe it and resampling on the visual weights collapses the
    particle set along it; GPS weighting (eqs 48-50) then has nothing left to select from. This filter
    carries that unobservable part as a small Gaussian state shared by all particles -- the position
    offset ``dp`` (3), the heading offset ``dpsi`` and, for a time-correlated (Gauss-Markov) receiver,
    the GPS bias ``b`` (3) -- and is applied to the particles and their maps after each fix.

    State ``x = (dp_x, dp_y, dp_z, dpsi[, b_x, b_y, b_z])``; ``dp``/``dpsi`` have zero mean after each
    correction (it is applied), ``b`` keeps its estimate.

    Parameters
    ----------
    position_cov_m2 : (3, 3) initial uncertainty of the start position
    yaw_sigma_rad : initial heading uncertainty
    drift_frac : translation random walk, sigma after d metres driven = drift_frac * sqrt(d) [m/sqrt(m)]
    drift_min_m : translation drift sigma per prediction at least
    yaw_drift_rad_per_m : heading random walk, sigma after d metres = this * sqrt(d) [rad/sqrt(m)]
    bias_tau_s : correlation time of the GPS error; None: white GPS (no bias state)
    white_sigma_m : with a bias state, the white part of the receiver error [m]
    """

    def __init__(
        self, position_cov_m2: FloatArray, yaw_sigma_rad: float, *, drift_frac: float, drift_min_m: float,
        yaw_drift_rad_per_m: float, bias_tau_s: float | None = None, white_sigma_m: float = 0.5,
        sigma_rated_m: float = 10.0,
    ) -> None:
        self.biased = bias_tau_s is not None
        dim = 7 if self.biased else 4
        self.mean = np.zeros(dim)
        self.cov = np.zeros((dim, dim))
        self.cov[:3, :3] = np.asarray(position_cov_m2, dtype=np.float64)
        self.cov[3, 3] = yaw_sigma_rad**2
        if self.biased:
            # the start position came from averaging fixes, so it carries their (unknown) bias b:
            # dp and b start anti-correlated, cov(dp) = cov(fit) + cov(b), cov(dp, b) = -cov(b)
            cov_b = np.diag([sigma_rated_m**2, sigma_rated_m**2, (1.6 * sigma_rated_m) ** 2])
            self.cov[4:, 4:] = cov_b
            self.cov[:3, :3] += cov_b
            self.cov[:3, 4:] = self.cov[4:, :3] = -cov_b
        self.drift_frac = drift_frac
        self.drift_min_m = drift_min_m
        self.yaw_drift = yaw_drift_rad_per_m
        self.bias_tau_s = bias_tau_s
        self.white_sigma_m = white_sigma_m
        self.sigma_rated_m = sigma_rated_m

    def predict(self, displacement_m: FloatArray, dt_s: float, *, yaw_drift_rad_per_m: float | None = None) -> None:
        """Propagate over a mean particle displacement (3,) [m] and ``dt_s`` [s]; ``yaw_drift_rad_per_m``
        replaces the heading random walk for this step (e.g. while the visual compass measures the turn)."""
        d = np.asarray(displacement_m, dtype=np.float64)
        dim = len(self.mean)
        f = np.eye(dim)
        f[0, 3], f[1, 3] = -d[1], d[0]  # a heading error turns the displacement
        dist = float(np.hypot(d[0], d[1]))
        q = np.zeros((dim, dim))
        s_t = max(self.drift_frac * np.sqrt(dist), self.drift_min_m)
        q[:3, :3] = np.diag([s_t**2, s_t**2, (0.5 * s_t) ** 2])
        q[3, 3] = (self.yaw_drift if yaw_drift_rad_per_m is None else yaw_drift_rad_per_m) ** 2 * dist
        if self.biased:
            a = np.exp(-max(dt_s, 0.0) / self.bias_tau_s)
            f[4:, 4:] *= a
            var_b = np.array([1.0, 1.0, 1.6**2]) * self.sigma_rated_m**2
            q[4:, 4:] = np.diag(var_b * (1.0 - a * a))
        self.mean = f @ self.mean
        self.cov = f @ self.cov @ f.T + q

    def update(self, fix: GpsFix, mean_position_m: FloatArray, particle_cov_m2: FloatArray) -> bool:
        """Kalman update with one fix against the particle mean; False (and no change) if unusable."""
        if not usable(fix):
            return False
        dim = len(self.mean)
        h = np.zeros((3, dim))
        h[:, :3] = np.eye(3)
        var = np.diag(fix_covariance(fix, self.sigma_rated_m))
        if self.biased:
            h[:, 4:] = np.eye(3)
            scale = var / np.array([1.0, 1.0, 1.6**2]) / self.sigma_rated_m**2  # DOP^2 per axis
            var = self.white_sigma_m**2 * np.maximum(scale, 1e-6)
        r = np.diag(var) + np.asarray(particle_cov_m2, dtype=np.float64)
        innovation = np.asarray(fix.position_enu_m, dtype=np.float64) - np.asarray(mean_position_m) - h @ self.mean
        s = h @ self.cov @ h.T + r
        gain = np.linalg.solve(s, h @ self.cov).T
        self.mean = self.mean + gain @ innovation
        ikh = np.eye(dim) - gain @ h
        self.cov = ikh @ self.cov @ ikh.T + gain @ r @ gain.T
        return True

    def take_correction(self) -> tuple[FloatArray, float]:
        """The estimated (3,) position offset and heading offset, reset to zero (they get applied)."""
        dp, dpsi = self.mean[:3].copy(), float(self.mean[3])
        self.mean[:4] = 0.0
        return dp, dpsi

    @property
    def position_cov_m2(self) -> FloatArray:
        return self.cov[:3, :3].copy()

    @property
    def yaw_var_rad2(self) -> float:
        return float(self.cov[3, 3])
