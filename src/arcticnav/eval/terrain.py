"""Terrain-map evaluation (thesis 5.3, Table 7, Figures 52-57) and the synthetic observations it uses.

Observations are synthesised from the true terrain along an S-shaped switchback traverse, with the
statistics of what this stack produces (:func:`slam_landmark_statistics` of the particle filter's archive
on the 549 m switchback run; the camera-slope projection's range and the filter's attitude error):

* landmarks: points seen 2-30 m from the rover (range log-uniform, ahead and aside), 0.068 per metre of
  path, with a 3x3 covariance elongated along the viewing ray and an elevation std of 3 m + 5 % of the
  range; the estimate is the true point plus a draw from that covariance, turned into elevation
  observations by eq 63 (:func:`arcticnav.mapping.observations.landmark_elevations`). The thesis-sized set
  (about 5,000 landmarks 20-100 m out, metre-level accuracy) is :meth:`LandmarkSynthesis.thesis_density`;
* slopes: world-frame ``(dz/dx, dz/dy)`` samples of ground 1.5-15 m ahead within the camera's field of
  view, with 2.3 deg angle noise plus the rover's attitude error (1 deg, correlated over 20 m of path),
  averaged on a 5 m grid within 2.5 m of each node (:func:`arcticnav.mapping.observations.grid_slopes`).
  The map with slopes models the attitude share as a Gauss-Markov bias along the travelled distance,
  marginalised by the GP (``TerrainEvalConfig.attitude_bias_model``, round 7; the nodes then keep the
  white share only); without it, as a node-level correlation that does not average down within a node.

The GP's kernel is a short SE term plus, by default, a regional SE term whose length scale and prior
come from terrain other than the mapped site (:func:`regional_prior`). The hyperparameters are a
maximum-a-posteriori fit (eq 75 plus weak log-normal hyperpriors, :func:`hyperprior_for`: the short term
centred on the thesis's alpha = 10 m^2, l = sqrt(315) m, the noise scales on 1, the regional variance on
the regional prior's); the landmarks-only fit rescales the regional variance and the map with slopes
holds that value. The mean plane is marginalised (``TerrainGP.mean_prior_std``), its gradient with the
prior ``N(0, gradient_std^2)`` of the same regional windows (the RMS of their tilts), in the map and in
the fit's likelihood alike, so its uncertainty is part of the std that the coverage figures score.

This module does file I/O and plotting (it is ``eval/``); the mapping core does neither.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from arcticnav.geometry import path_distance
from arcticnav.mapping.gp import AttitudeBias, ElevationObs, SlopeObs, SquaredExponential, TerrainGP
from arcticnav.mapping.observations import LandmarkSelection, grid_slopes, landmark_elevations

FloatArray = NDArray[np.float64]


class TrueTerrain(Protocol):
    """What the evaluation needs of a ground-truth terrain (``arcticnav.sim.terrain.Terrain`` fits)."""

    def elevation(self, x: Any, y: Any) -> FloatArray: ...

    def gradient(self, x: Any, y: Any) -> FloatArray: ...


# ----------------------------------------------------------------------------------------------- path


def s_path(
    bounds: tuple[float, float, float, float],
    *,
    length_m: float = 540.0,
    extent_frac: float = 0.6,
    step_m: float = 1.0,
) -> FloatArray:
    """An S-shaped traverse (one sine period across the site, two switchback bends), south to north.

    Parameters
    ----------
    bounds : (xmin, xmax, ymin, ymax) of the site [m]
    length_m : float
        Path length [m] (the thesis's traverse: 537 m).
    extent_frac : float
        Fraction of the site's height the path spans.
    step_m : float
        Spacing of the returned vertices along the path [m].

    Returns
    -------
    (N, 2) ndarray
        Vertices every ``step_m`` metres, world x, y [m].
    """
    xmin, xmax, ymin, ymax = bounds
    cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    span = extent_frac * (ymax - ymin)
    if length_m <= span:
        raise ValueError(f"path length {length_m} m must exceed its north-south span {span:.0f} m")
    t = np.linspace(0.0, 1.0, 4001)

    def curve(amp: float) -> FloatArray:
        return np.column_stack([cx + amp * np.sin(2 * np.pi * t), cy - span / 2 + span * t])

    def length(amp: float) -> float:
        return float(path_distance(curve(amp))[-1])

    lo, hi = 0.0, 0.5 * (xmax - xmin)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if length(mid) < length_m else (lo, mid)
    pts = curve(0.5 * (lo + hi))
    s = path_distance(pts)
    si = np.arange(0.0, s[-1] + 1e-9, step_m)
    return np.column_stack([np.interp(si, s, pts[:, 0]), np.interp(si, s, pts[:, 1])])


def _headings(path: FloatArray) -> FloatArray:
    d = np.gradient(path, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


# ------------------------------------------------------------------------------ synthetic observations


@dataclass(frozen=True)
class LandmarkSynthesis:
    """Noise model of synthesised SLAM landmarks (ranges in metres from the camera).

    The defaults match what this stack's particle filter archives for the map (:func:`slam_landmark_statistics`
    of the 549 m switchback run, ``out/loc_eval_final/switchback540_white``): 37 landmarks with a 1-sigma
    ellipsoid within 5 m, i.e. 0.067 per metre of path, median 3 m (90 %: 17 m) from the path, elevation
    error 3.7 m RMS. :meth:`thesis_density` is the earlier, far richer set (about 9 per metre kept, 20-100 m
    from the rover, 0.9-3.3 m elevation std: the thesis's ~5,000 landmarks with metre-level accuracy).
    """

    n_candidates: int = 9000
    #: candidates per metre of path; when set it replaces ``n_candidates``
    per_m: float | None = 0.068
    range_m: tuple[float, float] = (2.0, 30.0)
    half_fov_deg: float = 60.0  # ahead and aside
    sigma_z_m: tuple[float, float] = (3.0, 0.05)  # sigma_z = a + b * range
    sigma_range_frac: float = 0.02  # along the ray
    sigma_cross_frac: float = 0.004  # across the ray, horizontal

    @classmethod
    def thesis_density(cls, **overrides: Any) -> LandmarkSynthesis:
        """The thesis-5.3-sized set: 9,000 candidates (about 5,000 kept beyond 20 m), 5-100 m, 0.3 m + 3 %."""
        return cls(**{"n_candidates": 9000, "per_m": None, "range_m": (5.0, 100.0), "sigma_z_m": (0.3, 0.03),
                      **overrides})


@dataclass(frozen=True)
class SlopeSynthesis:
    """Noise model of synthesised world-frame slope samples.

    Range and field of view are those of the stack's camera-slope projection
    (:func:`arcticnav.mapping.observations.slope_samples_from_camera`: 1.5-15 m, beyond which the flat-ground
    projection of eqs 70-73 misplaces a sample by metres from a 0.4 m camera height; the camera's 640 x 480
    px, 45 deg vertical field of view is 58 deg wide). Each world-frame slope inherits the rover's attitude
    error: a shared tilt per instant, ``attitude_sigma_deg`` per axis, exponentially correlated over
    ``attitude_corr_m`` of path (the particle filter's roll/pitch error on the 549 m switchback run: 1.0 deg
    RMS, autocorrelation 0.5 at 10 m and 0.3 at 25 m). ``sigma_deg`` is the per-sample slope error (thesis 3.2).
    """

    samples_per_m: float = 60.0
    range_m: tuple[float, float] = (1.5, 15.0)
    half_fov_deg: float = 29.0
    sigma_deg: float = 2.3
    attitude_sigma_deg: float = 1.0
    attitude_corr_m: float = 20.0

    @classmethod
    def thesis_geometry(cls, **overrides: Any) -> SlopeSynthesis:
        """The earlier synthesis: 3-60 m ahead, +-25 deg, independent 2.3 deg errors (no attitude error)."""
        return cls(**{"range_m": (3.0, 60.0), "half_fov_deg": 25.0, "attitude_sigma_deg": 0.0, **overrides})

    @property
    def error_correlation(self) -> float:
        """Share of a sample's error variance common to the samples of one node (the attitude tilt)."""
        a, s = math.radians(self.attitude_sigma_deg) ** 2, math.radians(self.sigma_deg) ** 2
        return a / (a + s)

    def attitude_bias(self) -> AttitudeBias | None:
        """The map's model of the attitude error (:class:`arcticnav.mapping.gp.AttitudeBias`): these are the
        stack's measured roll/pitch statistics (1 deg = tan 0.0175 per axis, over 20 m of path), not the
        site's truth. None without an attitude error."""
        if self.attitude_sigma_deg <= 0:
            return None
        return AttitudeBias(math.tan(math.radians(self.attitude_sigma_deg)), self.attitude_corr_m)


@dataclass(frozen=True)
class SyntheticObservations:
    """Synthesised observations, each tagged with the path fraction at which it was made."""

    landmark_mean_m: FloatArray  # (N, 3)
    landmark_cov_m2: FloatArray  # (N, 3, 3)
    landmark_init_range_m: FloatArray  # (N,)
    landmark_path_frac: FloatArray  # (N,)
    slope_xy_m: FloatArray  # (K, 2)
    slope_dzdxy: FloatArray  # (K, 2)
    slope_var: FloatArray  # (K, 2)
    slope_path_frac: FloatArray  # (K,)
    #: share of the slope error variance that the samples of one node have in common (attitude)
    slope_error_correlation: float = 0.0
    #: travelled distance when each slope sample was taken [m] (the odometry's; here the path's own length)
    slope_path_m: FloatArray | None = None

    def elevations(self, frac: float = 1.0, selection: LandmarkSelection = LandmarkSelection()) -> ElevationObs:
        """Eq 63 elevation observations from the landmarks seen up to path fraction ``frac``."""
        m = self.landmark_path_frac <= frac
        return landmark_elevations(self.landmark_mean_m[m], self.landmark_cov_m2[m],
                                   self.landmark_init_range_m[m], selection=selection)

    def slopes(self, frac: float = 1.0, *, spacing_m: float = 5.0, radius_m: float = 2.5,
               attitude_model: bool = False, knot_spacing_m: float = 5.0) -> SlopeObs:
        """Grid-averaged slope observations from the samples made up to path fraction ``frac``.

        ``attitude_model``: for a map with the along-path attitude bias (:class:`AttitudeBias`): the nodes
        carry the bias design (``grid_slopes(..., path_m=)``) and the white part of the variance only
        (``var (1 - rho)``, ``rho = 0``); otherwise the attitude share is a node-level correlation ``rho``.
        """
        m = self.slope_path_frac <= frac
        if attitude_model:
            if self.slope_path_m is None:
                raise ValueError("attitude_model needs the samples' path distances (slope_path_m)")
            white = self.slope_var[m] * (1.0 - self.slope_error_correlation)
            return grid_slopes(self.slope_xy_m[m], self.slope_dzdxy[m], white, spacing_m=spacing_m,
                               radius_m=radius_m, error_correlation=0.0, path_m=self.slope_path_m[m],
                               knot_spacing_m=knot_spacing_m)
        return grid_slopes(self.slope_xy_m[m], self.slope_dzdxy[m], self.slope_var[m],
                           spacing_m=spacing_m, radius_m=radius_m, error_correlation=self.slope_error_correlation)


def slam_landmark_statistics(
    landmarks: Any,
    path_xy_m: FloatArray,
    terrain: TrueTerrain | None = None,
    *,
    max_sigma_m: float = 5.0,
) -> dict:
    """What a SLAM landmark archive offers the map, to set :class:`LandmarkSynthesis` from (thesis 5.3).

    Parameters
    ----------
    landmarks : LandmarkMap
        ``position_m`` (M, 3), ``covariance_m2`` (M, 3, 3), ``initial_range_m`` (M,), world ENU.
    path_xy_m : (N, 2)
        The rover's true path [m] (evaluation only).
    terrain : optional
        The true terrain: adds the elevation error ``z - terrain(x, y)`` of the landmarks.
    max_sigma_m : float
        The map's selection: largest 1-sigma semi-axis [m] (thesis: 5 m).

    Returns
    -------
    dict
        ``path_length_m``; for ``all`` and for ``selected`` (1-sigma <= max_sigma_m): ``n``, ``per_m``,
        ``dist_to_path_m`` (10/50/90 % quantiles), ``initial_range_m`` (same), ``sigma_z_m`` (median stated)
        and, with ``terrain``, ``z_error_m`` (``rms``, ``mean``, ``std``).
    """
    from scipy.spatial import cKDTree

    pos = np.asarray(landmarks.position_m, dtype=np.float64)
    cov = np.asarray(landmarks.covariance_m2, dtype=np.float64)
    r0 = np.asarray(landmarks.initial_range_m, dtype=np.float64)
    path = np.asarray(path_xy_m, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
        raise ValueError(f"landmark positions must be (M, 3) with M >= 1, got {pos.shape}")
    if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] < 2:
        raise ValueError(f"path must be (N, 2) with N >= 2, got {path.shape}")
    length = float(path_distance(path)[-1])
    sigma = np.sqrt(np.maximum(np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, 1, 2)))[:, -1], 0.0))
    dist = cKDTree(path).query(pos[:, :2])[0]
    err = None if terrain is None else pos[:, 2] - np.asarray(terrain.elevation(pos[:, 0], pos[:, 1]), dtype=np.float64)

    def summary(m: NDArray[np.bool_]) -> dict:
        q = (10, 50, 90)
        out: dict[str, Any] = {"n": int(m.sum()), "per_m": float(m.sum() / length)}
        if m.any():
            out["dist_to_path_m"] = np.percentile(dist[m], q).tolist()
            out["initial_range_m"] = np.percentile(r0[m], q).tolist()
            out["sigma_z_m"] = float(np.median(np.sqrt(np.maximum(cov[m, 2, 2], 0.0))))
            if err is not None:
                e = err[m]
                out["z_error_m"] = {"rms": float(np.sqrt(np.mean(e**2))), "mean": float(e.mean()),
                                    "std": float(e.std())}
        return out

    return {"path_length_m": length, "all": summary(np.ones(pos.shape[0], dtype=bool)),
            "selected": summary(sigma <= max_sigma_m), "max_sigma_m": max_sigma_m}


def synthesise_observations(
    terrain: TrueTerrain,
    path: FloatArray,
    bounds: tuple[float, float, float, float],
    rng: np.random.Generator,
    *,
    landmarks: LandmarkSynthesis = LandmarkSynthesis(),
    slopes: SlopeSynthesis = SlopeSynthesis(),
) -> SyntheticObservations:
    """Landmark estimates and slope samples along ``path`` from the true terrain (see module notes)."""
    xmin, xmax, ymin, ymax = bounds
    s = path_distance(path)
    total = s[-1]
    heading = _headings(path)

    def rover_at(si: FloatArray) -> tuple[FloatArray, FloatArray]:
        xy = np.column_stack([np.interp(si, s, path[:, 0]), np.interp(si, s, path[:, 1])])
        h = np.interp(si, s, np.unwrap(heading))
        return xy, h

    def inside(p: FloatArray) -> NDArray[np.bool_]:
        return (p[:, 0] > xmin) & (p[:, 0] < xmax) & (p[:, 1] > ymin) & (p[:, 1] < ymax)

    # landmarks ------------------------------------------------------------------------------------------
    lm = landmarks
    n = lm.n_candidates if lm.per_m is None else max(1, round(lm.per_m * total))
    si = np.sort(rng.uniform(0.0, total, n))
    rover, h = rover_at(si)
    r = np.exp(rng.uniform(math.log(lm.range_m[0]), math.log(lm.range_m[1]), n))
    bearing = h + np.radians(rng.uniform(-lm.half_fov_deg, lm.half_fov_deg, n))
    ray = np.column_stack([np.cos(bearing), np.sin(bearing)])
    true_xy = rover + r[:, None] * ray
    ok = inside(true_xy)
    rover, r, ray, true_xy, si = rover[ok], r[ok], ray[ok], true_xy[ok], si[ok]
    true_z = terrain.elevation(true_xy[:, 0], true_xy[:, 1])
    # covariance in (along-ray, across-ray, up), rotated to ENU
    sr, sc = lm.sigma_range_frac * r, lm.sigma_cross_frac * r
    sz = lm.sigma_z_m[0] + lm.sigma_z_m[1] * r
    rot = np.zeros((r.size, 3, 3))
    rot[:, 0, 0], rot[:, 1, 0] = ray[:, 0], ray[:, 1]
    rot[:, 0, 1], rot[:, 1, 1] = -ray[:, 1], ray[:, 0]
    rot[:, 2, 2] = 1.0
    local = np.zeros_like(rot)
    local[:, 0, 0], local[:, 1, 1], local[:, 2, 2] = sr**2, sc**2, sz**2
    cov = rot @ local @ np.swapaxes(rot, 1, 2)
    err = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(r.size, 3)))
    mean = np.column_stack([true_xy, true_z]) + err

    # slopes ------------------------------------------------------------------------------------------
    sp = slopes
    k = int(sp.samples_per_m * total)
    ti = np.sort(rng.uniform(0.0, total, k))
    rover_s, hs = rover_at(ti)
    rs = rng.uniform(sp.range_m[0], sp.range_m[1], k)
    bs = hs + np.radians(rng.uniform(-sp.half_fov_deg, sp.half_fov_deg, k))
    pxy = rover_s + rs[:, None] * np.column_stack([np.cos(bs), np.sin(bs)])
    ok = inside(pxy)
    pxy, ti = pxy[ok], ti[ok]
    grad = terrain.gradient(pxy[:, 0], pxy[:, 1])
    # 2.3 deg on the slope angle of each component: tan-space std sigma / cos^2(theta); plus the rover's
    # attitude error at the time of the sample, a Gauss-Markov tilt along the path shared by all samples then
    theta = np.arctan(grad)
    tilt = np.zeros((ti.size, 2))
    if sp.attitude_sigma_deg > 0:
        knots = np.arange(0.0, total + 1.0, 1.0)
        phi = math.exp(-1.0 / sp.attitude_corr_m)
        drive = rng.normal(size=(knots.size, 2)) * math.sqrt(1.0 - phi**2)
        proc = np.empty_like(drive)
        proc[0] = rng.normal(size=2)
        for i in range(1, knots.size):
            proc[i] = phi * proc[i - 1] + drive[i]
        proc *= math.radians(sp.attitude_sigma_deg)
        tilt = np.column_stack([np.interp(ti, knots, proc[:, 0]), np.interp(ti, knots, proc[:, 1])])
    sig_rad = math.hypot(math.radians(sp.sigma_deg), math.radians(sp.attitude_sigma_deg))
    sig = sig_rad / np.cos(theta) ** 2
    noisy = np.tan(theta + tilt + np.radians(sp.sigma_deg) * rng.normal(size=grad.shape))
    return SyntheticObservations(
        landmark_mean_m=mean,
        landmark_cov_m2=cov,
        landmark_init_range_m=r,
        landmark_path_frac=si / total,
        slope_xy_m=pxy,
        slope_dzdxy=noisy,
        slope_var=sig**2,
        slope_path_frac=ti / total,
        slope_error_correlation=sp.error_correlation,
        slope_path_m=ti,
    )


# ----------------------------------------------------------------------------------------- experiment


@dataclass(frozen=True)
class TerrainEvalConfig:
    """Settings of the Table 7 experiment (all lengths in metres)."""

    preset: str = "undulating"
    seed: int = 0
    dem_path: str | None = None
    dem_center_lat_deg: float | None = None
    dem_center_lon_deg: float | None = None
    site_size_m: float = 600.0
    path_length_m: float = 540.0
    fractions: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    resolution_m: float = 2.0
    solver: str = "scalable"
    optimize: bool = True
    #: initial SE terms (variance [m^2], length scale [m]), fitted by eq 75
    kernel_terms: tuple[tuple[float, float], ...] = ((10.0, 30.0),)
    #: per term: hold its length scale
    fixed_lengthscales: tuple[bool, ...] | None = None
    #: add a regional SE term set from other terrain of the same kind (:func:`regional_prior`), held fixed
    regional_prior: bool = True
    #: mean surface of the GP ("plane": the issue's default; "constant" extrapolates no trend)
    mean: str = "plane"
    #: prior std of the mean plane's (offset [m], gradient [m/m]), marginalised; None: a fixed plane
    mean_prior_std: tuple[float, float] | None = (100.0, 0.5)
    #: with the regional prior: the plane gradient's prior is N(0, gradient_std^2) of the regional windows
    #: (:func:`regional_prior`) instead of a vague one centred on the elevations' own plane
    regional_gradient_prior: bool = True
    #: refits of the hyperparameters about the generalised-least-squares plane of the previous fit (which
    #: uses the slopes too); 0: the fit holds the elevations' least-squares plane fixed
    plane_refits: int = 1
    #: the fit's likelihood marginalises the plane with the map's own prior (``mean_prior_std``), as the map
    #: does: one fit of the map's model, no refits (``plane_refits`` then unused); False: a fixed plane
    fit_marginalises_plane: bool = True
    #: lower bound of the fitted slope noise scale: the stated node variance includes the attitude error,
    #: which is correlated across neighbouring nodes, so a white-noise fit reads it as terrain and scales it down
    min_slope_noise_scale: float = 0.0
    #: fit the two noise scales (eq 75); False keeps the stated landmark and slope variances
    fit_noise: bool = True
    fit_max_iter: int = 40
    #: maximum a posteriori fit: weak log-normal priors on the hyperparameters (``mapping.hyperparameters.
    #: Hyperprior``), centred on values that do not read the mapped site; False: maximum likelihood (eq 75)
    hyperprior: bool = True
    #: (median, factor) of the short SE term's variance [m^2] and length scale [m]: the thesis's alpha = 10,
    #: gamma = 315 (l = sqrt(315) = 17.7 m), a factor 5 and 3 at 1 sigma
    short_variance_prior: tuple[float, float] = (10.0, 5.0)
    short_lengthscale_prior: tuple[float, float] = (math.sqrt(315.0), 3.0)
    #: factor of the noise scales' prior (median 1: the stated variances); None: flat
    noise_scale_prior_factor: float | None = 3.0
    #: with the regional prior and ``hyperprior``: fit the regional term's variance too, within a log-normal
    #: prior at the regional value (its length scale stays fixed); False: hold it at the regional value
    fit_regional_variance: bool = True
    #: that prior's factor; None: the spread of the regional windows' own variances
    #: (``regional_prior(...)["variance_factor"]``), at least ``min_regional_variance_factor``
    regional_variance_factor: float | None = None
    min_regional_variance_factor: float = 2.0
    #: the map with slopes holds the regional variance that the landmarks-only fit found (the slope nodes
    #: carry gradient power at every scale between the two terms, which a fixed-length regional term soaks
    #: up at 10-100x its prior variance); False: the slopes' fit rescales it too
    regional_variance_from_landmarks: bool = True
    #: the map uses each fitted variance's posterior mean (Laplace approximation about the MAP fit:
    #: ``alpha exp(s^2 / 2)``), not its mode: the far-field predictive variance is linear in the variances,
    #: so this averages the std over their uncertainty (a corridor of data pins a 100 m term's variance to
    #: within a factor ~2 at best); False (default): the mode. Measured on Hintereisferner (6 m grid): the
    #: GP/trimesh hull ratio 0.98 -> 1.15 and the tightest coverage 0.78 -> 0.82, so not adopted
    variance_posterior_mean: bool = False
    #: round 7: the map with slopes models the rover's attitude error as a Gauss-Markov bias along the
    #: travelled distance (``TerrainGP.attitude_bias``, knots every ``attitude_knot_spacing_m`` of path), with
    #: ``slopes``' attitude sigma and correlation length as the model's values (the stack's measured
    #: roll/pitch statistics); the nodes then carry the white share of the error only. False: the diagonal
    #: node noise ``var (rho + (1 - rho) / n)`` (rounds 1-6)
    attitude_bias_model: bool = True
    attitude_knot_spacing_m: float = 5.0
    landmarks: LandmarkSynthesis = field(default_factory=LandmarkSynthesis)
    slopes: SlopeSynthesis = field(default_factory=SlopeSynthesis)
    #: 1-sigma <= 5 m as in the thesis; no initial-range test: the SLAM archive at 0.07 landmarks per metre has
    #: no redundant near landmarks to drop (use LandmarkSelection() with LandmarkSynthesis.thesis_density())
    selection: LandmarkSelection = field(default_factory=lambda: LandmarkSelection(min_init_range_m=0.0))
    max_basis: int = 9000
    sweep: bool = True
    figures: bool = True


def regional_prior(
    terrain: TrueTerrain | list[TrueTerrain],
    centres_xy_m: FloatArray,
    *,
    window_m: float = 600.0,
    cell_m: float = 10.0,
    lags_m: tuple[float, float] = (60.0, 300.0),
    lengthscales_m: FloatArray | None = None,
) -> dict:
    """A regional SE term (variance, length scale) from terrain *other than* the mapped site.

    One traverse that spans less than a regional length scale cannot estimate that term's variance
    (its marginal-likelihood estimate swings by orders of magnitude, and a large one makes the regional
    term extrapolate curvature hundreds of metres out). So it is set, like a prior, from terrain of the
    same kind: a regional DEM around the site (real glaciers), or another procedural site of the same
    preset (simulation). In each ``window_m`` window the least-squares plane is removed (the map
    marginalises its own plane) and the median over windows of the residual's semivariogram along x and y
    is taken (windows differ by orders of magnitude: a valley wall beside the glacier); the SE
    variogram ``v (1 - exp(-h^2 / (2 l^2)))`` is fitted on lags in ``lags_m``.

    The windows' least-squares tilts give the prior of the map's plane gradient: ``gradient_rms``, the
    RMS of their gradient components (about 0; a site-sized window of this terrain is tilted by about
    that much), which keeps a plane fitted to a few hundred metres of traverse from extrapolating a
    local gradient across the site as if any tilt up to 0.5 m/m were as likely. The robust scale
    ``gradient_median_std = 1.4826 median |g|`` over the tilt components (consistent for ``g ~ N(0, s^2)``:
    ``median |g| = 0.6745 s``) is reported as a diagnostic only (round 6 tried it as the prior's std: not
    adopted, docs/terrain.md).

    Returns
    -------
    dict
        ``variance_m2``, ``lengthscale_m``, ``n_windows``, ``residual_std_m`` (mean over windows),
        ``gradient_rms`` and ``gradient_median_std`` [m/m], ``gradient_std`` (the plane gradient prior's
        std: ``gradient_rms``), ``window_tilts`` (per window, x and y).
    """
    half = 0.5 * window_m
    ax = np.arange(-half + 0.5 * cell_m, half, cell_m)
    gx, gy = np.meshgrid(ax, ax)
    a = np.column_stack([np.ones(gx.size), gx.ravel(), gy.ravel()])
    kmax = int(lags_m[1] // cell_m)
    gammas, resid_var, tilts = [], [], []
    terrains = terrain if isinstance(terrain, (list, tuple)) else [terrain]
    for t in terrains:
        for cx, cy in np.asarray(centres_xy_m, dtype=np.float64).reshape(-1, 2):
            z = np.asarray(t.elevation(gx + cx, gy + cy), dtype=np.float64)
            coef = np.linalg.lstsq(a, z.ravel(), rcond=None)[0]
            tilts.append(coef[1:])
            r = (z.ravel() - a @ coef).reshape(z.shape)
            resid_var.append(float(r.var()))
            gammas.append([0.25 * (np.mean((r[:, k:] - r[:, :-k]) ** 2) + np.mean((r[k:] - r[:-k]) ** 2))
                           for k in range(1, kmax + 1)])
    n = len(resid_var)
    if n == 0:
        raise ValueError("regional_prior needs at least one window centre")
    # the median variogram: windows differ by orders of magnitude (a valley wall next to a glacier)
    gamma = np.median(np.asarray(gammas), axis=0)
    h = cell_m * np.arange(1, kmax + 1)
    use = h >= lags_m[0]
    best = (np.inf, 0.0, 0.0)
    for l in (np.geomspace(20.0, 2000.0, 80) if lengthscales_m is None else np.asarray(lengthscales_m)):
        b = 1.0 - np.exp(-0.5 * (h[use] / l) ** 2)
        v = float(b @ gamma[use] / (b @ b))
        sse = float(np.sum((v * b - gamma[use]) ** 2))
        if sse < best[0]:
            best = (sse, v, float(l))
    # the spread of the windows' own variances at that length scale: how far one site-sized draw of this
    # terrain strays from the median (the width of the map's prior on the regional variance); the
    # predictive spread of a new draw from n windows is sqrt(1 + 1/n) times the sample's
    b = 1.0 - np.exp(-0.5 * (h[use] / best[2]) ** 2)
    per_window = np.maximum(np.asarray(gammas)[:, use] @ b / (b @ b), 1e-12)
    log_sd = float(np.std(np.log(per_window), ddof=1)) if n > 1 else 0.0
    # the plane gradient prior's std: RMS; its robust analogue (median |g| of N(0, s^2) is 0.6745 s) for diagnosis
    g_abs = np.abs(np.asarray(tilts)).ravel()
    g_rms = float(np.sqrt(np.mean(g_abs ** 2)))
    g_med = float(np.median(g_abs) / 0.6744897501960817)
    return {"variance_m2": best[1], "lengthscale_m": best[2], "n_windows": n,
            "residual_std_m": float(np.sqrt(np.mean(resid_var))),
            "gradient_rms": g_rms, "gradient_median_std": g_med,
            "gradient_std": g_rms,
            "window_tilts": np.asarray(tilts).tolist(),
            "window_variances_m2": per_window.tolist(),
            "variance_factor": math.exp(log_sd * math.sqrt(1.0 + 1.0 / n))}


def _training_terrain(cfg: TerrainEvalConfig) -> tuple[TrueTerrain | list[TrueTerrain], FloatArray, str]:
    """Terrain to set the regional prior from, never the mapped site itself (see :func:`regional_prior`)."""
    if cfg.dem_path:
        from arcticnav.sim.terrain import load_dem

        site = load_dem(cfg.dem_path, center_lat_deg=cfg.dem_center_lat_deg, center_lon_deg=cfg.dem_center_lon_deg,
                        size_m=cfg.site_size_m, cell_m=1.0)
        d = cfg.site_size_m
        centres = np.array([(i * d, j * d) for i in (-1, 0, 1) for j in (-1, 0, 1) if (i, j) != (0, 0)])
        return site.background, centres, "regional DEM: the 8 site-sized windows around the site"
    from arcticnav.sim.terrain import generate

    seeds = [cfg.seed + 1000 + k for k in range(8)]  # as many windows as around a real site
    sites = [generate(cfg.preset, seed=s, size_m=cfg.site_size_m, cell_m=1.0).drivable for s in seeds]
    return sites, np.zeros((1, 2)), f"8 other {cfg.preset} sites (seeds {seeds[0]}-{seeds[-1]})"


def _load_site(cfg: TerrainEvalConfig):
    if cfg.dem_path:
        from arcticnav.sim.terrain import load_dem

        site = load_dem(cfg.dem_path, center_lat_deg=cfg.dem_center_lat_deg, center_lon_deg=cfg.dem_center_lon_deg,
                        size_m=cfg.site_size_m, cell_m=1.0)
    else:
        from arcticnav.sim.terrain import generate

        site = generate(cfg.preset, seed=cfg.seed, size_m=cfg.site_size_m, cell_m=1.0)
    return site.drivable


def _score(pred: FloatArray, truth: FloatArray, mask: NDArray[np.bool_]) -> float:
    ok = mask & np.isfinite(pred)
    return float(np.sqrt(np.mean((pred[ok] - truth[ok]) ** 2))) if ok.any() else float("nan")


def initial_kernel(cfg: TerrainEvalConfig):
    """The starting kernel of the fit: one SE term or a sum of them."""
    parts = [SquaredExponential(a, l) for a, l in cfg.kernel_terms]
    k = parts[0]
    for p in parts[1:]:
        k = k + p
    return k


def _kernel_summary(kernel) -> list[dict]:
    return [{"variance_m2": p.variance, "lengthscale_m": p.lengthscale} for p in kernel.parts]


def hyperprior_for(cfg: TerrainEvalConfig, regional: dict | None = None):
    """The MAP fit's priors: per short term the thesis-centred ones of ``cfg``; the regional term's variance
    at the regional value, as wide as the regional windows' own variances spread (or
    ``regional_variance_factor``); the noise scales at 1. None if ``cfg.hyperprior`` is off. Nothing here
    reads the mapped site."""
    from arcticnav.mapping.hyperparameters import Hyperprior, LogNormal

    if not cfg.hyperprior:
        return None
    n_short = len(cfg.kernel_terms)
    variances: list[LogNormal | None] = [LogNormal(*cfg.short_variance_prior)] * n_short
    lengthscales: list[LogNormal | None] = [LogNormal(*cfg.short_lengthscale_prior)] * n_short
    if regional is not None:
        f = cfg.regional_variance_factor
        if f is None:
            f = max(float(regional.get("variance_factor", 0.0)), cfg.min_regional_variance_factor)
        variances.append(LogNormal(regional["variance_m2"], f) if cfg.fit_regional_variance else None)
        lengthscales.append(None)
    noise = None if cfg.noise_scale_prior_factor is None else LogNormal(1.0, cfg.noise_scale_prior_factor)
    return Hyperprior(tuple(variances), tuple(lengthscales), noise, noise)


def _min_lengthscale(cfg: TerrainEvalConfig, bounds, regional: dict | None) -> float:
    """Shortest short-term length scale the site's map can represent within ``cfg.max_basis`` (the
    reduced-rank basis needs ``M`` per axis ``>= 4.5 * 2 L / (pi l)`` over the site plus its margin, the
    longer of 2.5 short or 1 regional length scale); the fit is bounded by it (a few landmarks alone can
    put the short term at 8 m, which the 600 m map cannot resolve)."""
    factor, per_axis = 4.5, math.floor(math.sqrt(cfg.max_basis))
    side = max(bounds[1] - bounds[0], bounds[3] - bounds[2])
    long = 0.0 if regional is None else float(regional["lengthscale_m"])
    # half = side / 2 + max(2.5 l, long); l >= factor * 2 * half / (pi * per_axis), solved for l
    k = factor * 2.0 / (math.pi * per_axis)
    l_min = k * (0.5 * side + long)
    if 2.5 * l_min > long:
        l_min = k * 0.5 * side / (1.0 - 2.5 * k)
    return 1.02 * l_min


def _attitude_bias(cfg: TerrainEvalConfig, slopes: SlopeObs | None) -> AttitudeBias | None:
    """The map's attitude-bias model: with ``cfg.attitude_bias_model`` and slopes that carry a path design."""
    if not cfg.attitude_bias_model or slopes is None or slopes.path_weights is None:
        return None
    return cfg.slopes.attitude_bias()


def _fit_gp(cfg: TerrainEvalConfig, bounds, elev: ElevationObs, slopes: SlopeObs | None,
            regional: dict | None = None, regional_variance_m2: float | None = None) -> tuple[TerrainGP, float]:
    """Fit the hyperparameters (MAP or eq 75) and build the map; ``regional_variance_m2`` holds the regional
    term at that variance (e.g. the landmarks-only fit's) instead of fitting it."""
    from arcticnav.mapping.hyperparameters import fit_hyperparameters

    t0 = time.perf_counter()
    if regional is not None and regional_variance_m2 is not None:
        regional = {**regional, "variance_m2": float(regional_variance_m2)}
    kernel, se, sd = initial_kernel(cfg), 1.0, 1.0
    fixed_l, fixed_v = cfg.fixed_lengthscales, None
    prior_std, centre = cfg.mean_prior_std, None
    hyperprior = hyperprior_for(cfg, regional)
    if regional is not None:
        kernel = kernel + SquaredExponential(regional["variance_m2"], regional["lengthscale_m"])
        n = len(kernel.parts)
        fixed_l = tuple(cfg.fixed_lengthscales or (False,) * (n - 1)) + (True,)
        fit_regional = hyperprior is not None and cfg.fit_regional_variance and regional_variance_m2 is None
        fixed_v = (False,) * (n - 1) + (not fit_regional,)
        if cfg.regional_gradient_prior and cfg.mean == "plane" and prior_std is not None:
            prior_std, centre = (prior_std[0], regional.get("gradient_std", regional["gradient_rms"])), (0.0, 0.0)

    bias = _attitude_bias(cfg, slopes)

    def build(kernel, se: float, sd: float) -> TerrainGP:
        return TerrainGP(kernel, mean=cfg.mean, solver=cfg.solver, domain=bounds, elevation_noise_scale=se,
                         slope_noise_scale=sd, max_basis=cfg.max_basis, mean_prior_std=prior_std,
                         mean_prior_gradient=centre, attitude_bias=bias).fit(elevations=elev, slopes=slopes)

    if cfg.optimize:
        marginal = cfg.fit_marginalises_plane and prior_std is not None and cfg.mean != "zero"
        gradient = centre if marginal else None
        refits = 0 if marginal or cfg.mean != "plane" else cfg.plane_refits
        for k in range(1 + refits):
            if k:
                # the map's plane: the GLS one of the last fit, slopes included (its gradient), held fixed
                gradient = build(kernel, se, sd).mean_surface[1]
            res = fit_hyperparameters(elev, slopes, kernel=kernel, solver=cfg.solver, mean=cfg.mean,
                                      mean_gradient=gradient, mean_prior_std=prior_std if marginal else None,
                                      elevation_noise_scale=se, slope_noise_scale=sd,
                                      fit_noise=cfg.fit_noise,
                                      fixed_lengthscales=fixed_l, fixed_variances=fixed_v,
                                      hyperprior=hyperprior, max_iter=cfg.fit_max_iter,
                                      lengthscale_bounds_m=(_min_lengthscale(cfg, bounds, regional), 5000.0),
                                      laplace=cfg.variance_posterior_mean and k == refits, attitude_bias=bias)
            kernel, se, sd = res.kernel, res.elevation_noise_scale, max(res.slope_noise_scale,
                                                                         cfg.min_slope_noise_scale)
            if res.log_std is not None and cfg.variance_posterior_mean:
                kernel = res.posterior_mean_kernel()
    return build(kernel, se, sd), time.perf_counter() - t0


def run_terrain_eval(out_dir: str | Path, config: TerrainEvalConfig | None = None, **overrides: Any) -> dict:
    """Thesis Table 7 / Figures 52-57: trimesh vs GP (landmarks) vs GP (landmarks + slopes).

    Synthesises landmark and slope observations along an S-shaped ~540 m traverse on a 600 m x 600 m
    site (a procedural preset, or a real DEM with ``dem_path``), builds the three maps from the data of
    the first 25/50/75/100 % of the path, and scores them against the true terrain inside the landmarks'
    convex hull and over the whole site. The GP's std map is checked for coverage (fraction of cells
    whose error is within +-2 std).

    Parameters
    ----------
    out_dir : path
        Receives ``metrics.json``, ``config.json`` and the figures (``table7_<pct>.png``, ``truth.png``,
        ``std_100.png``, ``hyperparameter_sweep.png``).
    config : TerrainEvalConfig, optional
    **overrides
        Fields of :class:`TerrainEvalConfig`.

    Returns
    -------
    dict
        The metrics written to ``metrics.json``.
    """
    cfg = config or TerrainEvalConfig()
    if overrides:
        cfg = TerrainEvalConfig(**{**asdict_shallow(cfg), **overrides})
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(_jsonable(asdict(cfg)), indent=2))
    terrain = _load_site(cfg)
    xmin, xmax, ymin, ymax = terrain.bounds
    bounds = (xmin, xmax, ymin, ymax)
    rng = np.random.default_rng(cfg.seed)
    path = s_path(bounds, length_m=cfg.path_length_m)
    obs = synthesise_observations(terrain, path, bounds, rng, landmarks=cfg.landmarks, slopes=cfg.slopes)

    from arcticnav.mapping.gp import grid_axes
    from arcticnav.mapping.trimesh import TriMesh

    gx, gy = grid_axes(bounds, cfg.resolution_m)
    xx, yy = np.meshgrid(gx, gy)
    cells = np.column_stack([xx.ravel(), yy.ravel()])
    truth = terrain.elevation(xx, yy)
    site_mask = np.ones_like(truth, dtype=bool)
    rows: list[dict] = []
    maps: dict[float, dict[str, Any]] = {}
    regional = None
    if cfg.regional_prior:
        train, centres, source = _training_terrain(cfg)
        regional = {**regional_prior(train, centres, window_m=cfg.site_size_m), "source": source}
    for frac in cfg.fractions:
        elev = obs.elevations(frac, cfg.selection)
        slopes = obs.slopes(frac, attitude_model=cfg.attitude_bias_model and cfg.slopes.attitude_sigma_deg > 0,
                            knot_spacing_m=cfg.attitude_knot_spacing_m)
        mesh = TriMesh.from_observations(elev)
        hull_mask = mesh.contains(cells).reshape(truth.shape)
        tri = mesh.predict_grid(bounds, cfg.resolution_m)
        gp_l, t_l = _fit_gp(cfg, bounds, elev, None, regional)
        held = None
        if regional is not None and cfg.hyperprior and cfg.fit_regional_variance and cfg.regional_variance_from_landmarks:
            held = gp_l.kernel_.parts[-1].variance
        gp_ls, t_ls = _fit_gp(cfg, bounds, elev, slopes, regional, held)
        g_l = gp_l.predict_grid(bounds, cfg.resolution_m)
        g_ls = gp_ls.predict_grid(bounds, cfg.resolution_m)
        row = {"fraction": frac, "n_landmarks": len(elev), "n_slope_nodes": len(slopes),
               "hull_area_frac": float(hull_mask.mean()),
               "trimesh": {"rms_hull_m": _score(tri, truth, hull_mask)}}
        for name, gp, grid, secs in (("gp_landmarks", gp_l, g_l, t_l), ("gp_landmarks_slopes", gp_ls, g_ls, t_ls)):
            err = grid.mean - truth
            row[name] = {
                "rms_hull_m": _score(grid.mean, truth, hull_mask),
                "rms_site_m": _score(grid.mean, truth, site_mask),
                "coverage_2std": float(np.mean(np.abs(err) <= 2.0 * grid.std)),
                "coverage_2std_hull": float(np.mean(np.abs(err[hull_mask]) <= 2.0 * grid.std[hull_mask])),
                "coverage_2std_outside_hull": float(np.mean(np.abs(err[~hull_mask]) <= 2.0 * grid.std[~hull_mask])),
                "rms_outside_hull_m": _score(grid.mean, truth, ~hull_mask),
                # mean squared standardised error: 1 for an honest std in the RMS sense (the +-2 std fraction
                # of one map is one draw of a spatially coherent error field, far from independent cells)
                "z2_mean": float(np.mean((err / grid.std) ** 2)),
                "z2_mean_hull": float(np.mean((err[hull_mask] / grid.std[hull_mask]) ** 2)),
                "median_std_hull_m": float(np.median(grid.std[hull_mask])),
                "median_std_outside_hull_m": float(np.median(grid.std[~hull_mask])),
                "kernel": _kernel_summary(gp.kernel_),
                "mean_prior_std": None if gp.mean_prior_std is None else list(gp.mean_prior_std),
                "elevation_noise_scale": gp.elevation_noise_scale_, "slope_noise_scale": gp.slope_noise_scale_,
                "lml": gp.log_marginal_likelihood(), "fit_s": secs,
                "attitude_bias": None if gp.attitude_bias is None else asdict(gp.attitude_bias),
            }
        rows.append(row)
        maps[frac] = {"trimesh": tri, "gp_l": g_l, "gp_ls": g_ls, "hull": mesh.hull(), "hull_mask": hull_mask}

    first = rows[0]
    checks = {
        "slope_reduction_site_at_first": 1.0 - first["gp_landmarks_slopes"]["rms_site_m"]
        / first["gp_landmarks"]["rms_site_m"],
        "gp_vs_trimesh_hull_ratio_max": max(
            max(r["gp_landmarks"]["rms_hull_m"], r["gp_landmarks_slopes"]["rms_hull_m"]) / r["trimesh"]["rms_hull_m"]
            for r in rows),
        "coverage_2std_range": [min(min(r["gp_landmarks"]["coverage_2std"], r["gp_landmarks_slopes"]["coverage_2std"])
                                    for r in rows),
                                max(max(r["gp_landmarks"]["coverage_2std"], r["gp_landmarks_slopes"]["coverage_2std"])
                                    for r in rows)],
    }
    checks["coverage_2std_hull_range"] = [
        min(min(r["gp_landmarks"]["coverage_2std_hull"], r["gp_landmarks_slopes"]["coverage_2std_hull"]) for r in rows),
        max(max(r["gp_landmarks"]["coverage_2std_hull"], r["gp_landmarks_slopes"]["coverage_2std_hull"]) for r in rows)]
    checks["pass_slope_reduction_ge_20pct"] = bool(checks["slope_reduction_site_at_first"] >= 0.2)
    checks["pass_gp_hull_le_1p1_trimesh"] = bool(checks["gp_vs_trimesh_hull_ratio_max"] <= 1.1)
    checks["pass_coverage_0p9_0p99"] = bool(0.9 <= checks["coverage_2std_range"][0]
                                            and checks["coverage_2std_range"][1] <= 0.99)
    # the two readings of the thesis's gamma = 315, on all the data
    elev_all, slopes_all = obs.elevations(1.0, cfg.selection), obs.slopes(1.0)
    readings = {}
    for label, k in (("gamma_on_squared_distance_l17.7m", SquaredExponential.from_thesis(10.0, 315.0)),
                     ("gamma_as_lengthscale_l315m", SquaredExponential(10.0, 315.0))):
        gp = TerrainGP(k, solver=cfg.solver, domain=bounds).fit(elevations=elev_all, slopes=slopes_all)
        readings[label] = {"lml": gp.log_marginal_likelihood(),
                           "rms_site_m": _score(gp.predict_grid(bounds, cfg.resolution_m, return_std=False).mean,
                                                truth, site_mask)}
    metrics = {
        "site": {"name": getattr(terrain, "name", cfg.preset), "bounds_m": list(bounds),
                 "dem_path": cfg.dem_path, "truth_std_m": float(truth.std()),
                 "path_length_m": float(path_distance(path)[-1])},
        "regional_prior": regional,
        "hyperprior": None if hyperprior_for(cfg, regional) is None else asdict(hyperprior_for(cfg, regional)),
        "mean_prior_std": cfg.mean_prior_std,
        "table7": rows,
        "checks": checks,
        "thesis_gamma_readings": readings,
    }
    sweep = None
    if cfg.sweep:
        from arcticnav.mapping.hyperparameters import sweep_hyperparameters

        elev_q = obs.elevations(cfg.fractions[0], cfg.selection)
        coarse = grid_axes(bounds, 20.0)
        cx, cy = np.meshgrid(*coarse)
        cxy = np.column_stack([cx.ravel(), cy.ravel()])
        sweep = sweep_hyperparameters(elev_q, None, np.geomspace(1.0, 1000.0, 7), np.geomspace(8.0, 400.0, 9),
                                      truth_xy=cxy, truth_z=terrain.elevation(cxy[:, 0], cxy[:, 1]),
                                      solver="exact")
        i, j = np.unravel_index(np.nanargmin(sweep.rms_m), sweep.rms_m.shape)
        k, m = np.unravel_index(np.nanargmax(sweep.lml), sweep.lml.shape)
        metrics["sweep"] = {"data": f"landmarks of the first {int(100 * cfg.fractions[0])} % of the path",
                            "best_rms": {"variance_m2": float(sweep.variances_m2[i]),
                                         "lengthscale_m": float(sweep.lengthscales_m[j]),
                                         "rms_m": float(sweep.rms_m[i, j])},
                            "best_lml": {"variance_m2": float(sweep.variances_m2[k]),
                                         "lengthscale_m": float(sweep.lengthscales_m[m]),
                                         "lml": float(sweep.lml[k, m])}}
    (out / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2))
    if cfg.figures:
        plot_terrain_eval(out, bounds, truth, path, obs, maps, rows)
        if sweep is not None:
            plot_hyperparameter_sweep(sweep, out / "hyperparameter_sweep.png")
    return metrics


def asdict_shallow(cfg: TerrainEvalConfig) -> dict:
    """Field values of a config without recursing into nested dataclasses."""
    return {f: getattr(cfg, f) for f in cfg.__dataclass_fields__}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


# ------------------------------------------------------------------------------------------- figures


def plot_hyperparameter_sweep(sweep: Any, path: str | Path) -> None:
    """Figure 52: contour of the map error (and the likelihood) over alpha and gamma = l^2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2 if sweep.rms_m is not None else 1, figsize=(11, 4.5), squeeze=False)
    gamma = sweep.lengthscales_m**2
    panels = [("log marginal likelihood (eq 75) [nats]", sweep.lml)]
    if sweep.rms_m is not None:
        panels.insert(0, ("RMS map error [m]", sweep.rms_m))
    for ax, (title, val) in zip(axes[0], panels):
        v = np.where(np.isfinite(val), val, np.nan)
        if "likelihood" in title:
            top = np.nanmax(v)
            v = np.maximum(v, top - 5000.0)
        cs = ax.contourf(gamma, sweep.variances_m2, v, levels=20, cmap="viridis")
        fig.colorbar(cs, ax=ax)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("gamma = l^2 [m^2] (eq 51)")
        ax.set_ylabel("alpha [m^2]")
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_terrain_eval(out: Path, bounds, truth: FloatArray, path: FloatArray, obs: SyntheticObservations,
                      maps: dict, rows: list[dict]) -> None:
    """Figures 53-57: reconstructions and error maps per path fraction, the truth, the std map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extent = (bounds[0], bounds[1], bounds[2], bounds[3])
    vmin, vmax = float(np.nanmin(truth)), float(np.nanmax(truth))
    for frac, m in maps.items():
        n_path = max(2, int(round(frac * (len(path) - 1))) + 1)
        fig, axes = plt.subplots(2, 3, figsize=(15, 9.5))
        for col, (name, grid) in enumerate((("trimesh", m["trimesh"]), ("GP landmarks", m["gp_l"].mean),
                                            ("GP landmarks + slopes", m["gp_ls"].mean))):
            for r, (img, cmap, lims) in enumerate(((grid, "terrain", (vmin, vmax)),
                                                   (grid - truth, "RdBu_r", (-20.0, 20.0)))):
                ax = axes[r, col]
                im = ax.imshow(img, extent=extent, origin="upper", cmap=cmap, vmin=lims[0], vmax=lims[1])
                ax.plot(path[:n_path, 0], path[:n_path, 1], "k-", lw=1.5)
                hull = np.vstack([m["hull"], m["hull"][:1]])
                ax.plot(hull[:, 0], hull[:, 1], "k--", lw=1.0)
                ax.set_title(f"{name}: {'elevation' if r == 0 else 'error'} [m]")
                fig.colorbar(im, ax=ax, shrink=0.8)
        fig.suptitle(f"Terrain reconstruction from the first {int(round(100 * frac))} % of the traverse "
                     "(thesis Figures 53-56)")
        fig.tight_layout()
        fig.savefig(out / f"table7_{int(round(100 * frac)):03d}.png", dpi=90)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    im = ax.imshow(truth, extent=extent, origin="upper", cmap="terrain")
    ax.plot(path[:, 0], path[:, 1], "k-", lw=1.5)
    ax.set_title("Ground-truth elevation [m] (thesis Figure 57)")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(out / "truth.png", dpi=90)
    plt.close(fig)
    last = maps[max(maps)]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, (name, g) in zip(axes, (("GP landmarks", last["gp_l"]), ("GP landmarks + slopes", last["gp_ls"]))):
        im = ax.imshow(g.std, extent=extent, origin="upper", cmap="magma")
        ax.plot(path[:, 0], path[:, 1], "c-", lw=1.0)
        ax.set_title(f"{name}: posterior std [m]")
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(out / "std_100.png", dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------ real data (radar survey)


def read_point_shapefile(path: str | Path) -> tuple[FloatArray, dict[str, FloatArray]]:
    """Points and numeric attributes of an ESRI point shapefile (``.shp`` + ``.dbf``), no GDAL/OGR.

    Returns
    -------
    xy : (N, 2) coordinates in the file's CRS (see the ``.prj``)
    fields : name -> (N,) float64 values of the numeric (N/F) attributes
    """
    import struct

    shp = Path(path).with_suffix(".shp")
    dbf = Path(path).with_suffix(".dbf")
    for p in (shp, dbf):
        if not p.is_file():
            raise ValueError(f"shapefile part not found: {p}")
    b = shp.read_bytes()
    if len(b) < 100 or struct.unpack(">i", b[:4])[0] != 9994:
        raise ValueError(f"{shp} is not a shapefile (bad header)")
    pts = []
    o = 100
    while o + 8 <= len(b):
        length = struct.unpack(">i", b[o + 4:o + 8])[0] * 2
        kind = struct.unpack("<i", b[o + 8:o + 12])[0]
        if kind not in (1, 11, 21):
            raise ValueError(f"{shp}: expected point records (type 1/11/21), got type {kind}")
        pts.append(struct.unpack("<2d", b[o + 12:o + 28]))
        o += 8 + length
    d = dbf.read_bytes()
    n = struct.unpack("<I", d[4:8])[0]
    header_len, rec_len = struct.unpack("<HH", d[8:12])
    specs = []
    o = 32
    while d[o] != 0x0D:
        specs.append((d[o:o + 11].split(b"\0")[0].decode(), chr(d[o + 11]), d[o + 16]))
        o += 32
    fields: dict[str, list[float]] = {name: [] for name, kind, _ in specs if kind in "NF"}
    for i in range(n):
        rec = d[header_len + i * rec_len: header_len + (i + 1) * rec_len]
        pos = 1
        for name, kind, width in specs:
            raw = rec[pos:pos + width]
            pos += width
            if kind in "NF":
                try:
                    fields[name].append(float(raw.strip() or "nan"))
                except ValueError:
                    fields[name].append(float("nan"))
    xy = np.asarray(pts, dtype=np.float64)
    if len(xy) != n:
        raise ValueError(f"{shp}: {len(xy)} shapes but {n} attribute records")
    return xy, {k: np.asarray(v) for k, v in fields.items()}


def run_radar_eval(
    out_dir: str | Path,
    *,
    survey_path: str | Path,
    dem_path: str | Path,
    block_m: float = 300.0,
    holdout_frac: float = 0.25,
    elevation_std_m: float = 1.0,
    seed: int = 0,
    solver: str = "scalable",
    initial_lengthscale_m: float = 200.0,
    figures: bool = True,
) -> dict:
    """GP map from the South Glacier radar-survey surface elevations (``z_dem``), scored on held-out points.

    The survey points (lon/lat) are projected into the DEM's CRS; square blocks of ``block_m`` are held
    out at random (``holdout_frac`` of the blocks, so the held-out points are not next to training points
    of the same track); the GP (one SE term, hyperparameters fitted by eq 75) and the Delaunay
    baseline are fitted on the rest and scored at the held-out points, and the GP over the DEM cells
    within the survey's convex hull.
    """
    import rasterio
    from pyproj import CRS, Transformer

    from arcticnav.mapping.trimesh import TriMesh

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lonlat, fields = read_point_shapefile(survey_path)
    if "z_dem" not in fields:
        raise ValueError(f"{survey_path}: no z_dem field (have {sorted(fields)})")
    with rasterio.open(dem_path) as ds:
        dem = ds.read(1, masked=True).astype(np.float64).filled(np.nan)
        transform, crs = ds.transform, CRS.from_wkt(ds.crs.to_wkt())
    tr = Transformer.from_crs(CRS.from_epsg(4326), crs, always_xy=True)
    ex, ey = tr.transform(lonlat[:, 0], lonlat[:, 1])
    xy = np.column_stack([ex, ey])
    z = fields["z_dem"]
    ok = np.isfinite(z) & np.all(np.isfinite(xy), 1)
    xy, z = xy[ok], z[ok]
    rng = np.random.default_rng(seed)
    blocks = np.floor((xy - xy.min(0)) / block_m).astype(np.int64)
    keys, inv = np.unique(blocks, axis=0, return_inverse=True)
    held_blocks = rng.random(keys.shape[0]) < holdout_frac
    test = held_blocks[inv.reshape(-1)]
    train = ~test
    elev = ElevationObs(xy[train], z[train], elevation_std_m**2)
    lo, hi = xy.min(0) - 200.0, xy.max(0) + 200.0
    bounds = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    k0 = SquaredExponential(float(np.var(z)), initial_lengthscale_m)
    t0 = time.perf_counter()
    gp = TerrainGP(k0, solver=solver, domain=bounds).fit(elevations=elev, optimize=True)
    fit_s = time.perf_counter() - t0
    m, s = gp.predict(xy[test])
    err = m - z[test]
    mesh = TriMesh.from_observations(elev)
    tri = mesh.predict(xy[test])
    both = np.isfinite(tri)
    # DEM cells inside the survey hull
    rows, cols = np.indices(dem.shape)
    cx, cy = rasterio.transform.xy(transform, rows.ravel(), cols.ravel(), offset="center")
    cells = np.column_stack([np.asarray(cx), np.asarray(cy)])
    inside = mesh.contains(cells) & np.isfinite(dem.ravel())
    gm, gs = gp.predict(cells[inside])
    derr = gm - dem.ravel()[inside]
    # the survey's z_dem and the DEM are two measurements of the surface: their difference at the survey
    # points is part of the error against the DEM, so the DEM is scored with the predictive std
    # (latent std plus the fitted observation noise), and by distance from the nearest training point
    from scipy.spatial import cKDTree

    pr, pc = rasterio.transform.rowcol(transform, xy[:, 0], xy[:, 1])
    pr, pc = np.asarray(pr), np.asarray(pc)
    on = (pr >= 0) & (pr < dem.shape[0]) & (pc >= 0) & (pc < dem.shape[1])
    d_pts = z[on] - dem[pr[on], pc[on]]
    d_pts = d_pts[np.isfinite(d_pts)]
    noise_var = gp.elevation_noise_scale_ * elevation_std_m**2
    gsp = np.sqrt(gs**2 + noise_var)
    dist = cKDTree(xy[train]).query(cells[inside])[0]
    by_distance = {}
    for lo_d, hi_d in ((0.0, 50.0), (50.0, 200.0), (200.0, np.inf)):
        sel = (dist >= lo_d) & (dist < hi_d)
        if sel.any():
            by_distance[f"{lo_d:.0f}-{hi_d:.0f}m"] = {
                "cells_frac": float(sel.mean()), "rms_m": float(np.sqrt(np.mean(derr[sel] ** 2))),
                "coverage_2std_predictive": float(np.mean(np.abs(derr[sel]) <= 2 * gsp[sel])),
                "median_std_m": float(np.median(gs[sel]))}
    metrics = {
        "data": {"survey": str(survey_path), "dem": str(dem_path), "n_points": int(len(z)),
                 "n_train": int(train.sum()), "n_test": int(test.sum()), "block_m": block_m},
        "gp": {"kernel": _kernel_summary(gp.kernel_), "elevation_noise_scale": gp.elevation_noise_scale_,
               "lml": gp.log_marginal_likelihood(), "fit_s": fit_s,
               "rms_heldout_m": float(np.sqrt(np.mean(err**2))),
               "rms_heldout_in_hull_m": float(np.sqrt(np.mean(err[both] ** 2))) if both.any() else None,
               "coverage_2std_heldout": float(np.mean(np.abs(err) <= 2 * np.sqrt(s**2 + elevation_std_m**2))),
               "rms_dem_in_hull_m": float(np.sqrt(np.mean(derr**2))),
               "coverage_2std_dem_in_hull": float(np.mean(np.abs(derr) <= 2 * gs)),
               "coverage_2std_predictive_dem_in_hull": float(np.mean(np.abs(derr) <= 2 * gsp)),
               "dem_in_hull_by_distance_to_track": by_distance},
        "survey_minus_dem_at_points_m": {"mean": float(d_pts.mean()), "std": float(d_pts.std()),
                                         "n": int(d_pts.size)},
        "trimesh": {"rms_heldout_in_hull_m": float(np.sqrt(np.mean((tri[both] - z[test][both]) ** 2)))
                    if both.any() else None, "heldout_in_hull_frac": float(both.mean())},
    }
    (out / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2))
    if figures:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        grid = gp.predict_grid(bounds, 20.0)
        fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
        ext = bounds
        im = axes[0].imshow(grid.mean, extent=ext, origin="upper", cmap="terrain")
        axes[0].plot(xy[train, 0], xy[train, 1], "k.", ms=0.5)
        axes[0].plot(xy[test, 0], xy[test, 1], "r.", ms=0.5)
        axes[0].set_title("GP map from radar-track surface elevations [m] (red: held out)")
        fig.colorbar(im, ax=axes[0])
        im = axes[1].imshow(grid.std, extent=ext, origin="upper", cmap="magma")
        axes[1].set_title("posterior std [m]")
        fig.colorbar(im, ax=axes[1])
        fig.tight_layout()
        fig.savefig(out / "radar_map.png", dpi=90)
        plt.close(fig)
    return metrics
