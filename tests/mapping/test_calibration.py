"""The std map covers the truth when the model is right; the regional prior reads a terrain's scale."""

from __future__ import annotations

import numpy as np
import pytest

from arcticnav.eval.terrain import regional_prior
from arcticnav.mapping import ElevationObs, SquaredExponential, TerrainGP
from arcticnav.mapping.gp import covariance

KERNEL = SquaredExponential(4.0, 12.0)


@pytest.mark.parametrize("solver", ["exact", "scalable"])
def test_two_sigma_coverage_of_gp_samples_is_about_95_percent(solver):
    """Terrain drawn from the model (a tilted plane + the SE prior): ~95 % of cells within +-2 std."""
    g = np.arange(1.25, 100.0, 2.5)
    gx, gy = np.meshgrid(g, g)
    cells = np.column_stack([gx.ravel(), gy.ravel()])
    chol = np.linalg.cholesky(covariance(KERNEL, cells, cells) + 1e-8 * np.eye(cells.shape[0]))
    inside = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        truth = 50.0 + cells @ rng.normal(0, 0.1, 2) + chol @ rng.normal(size=cells.shape[0])
        idx = rng.choice(cells.shape[0], 120, replace=False)
        # observations in the south-west quarter: the rest of the map is extrapolation
        idx = idx[(cells[idx, 0] < 60) & (cells[idx, 1] < 60)]
        obs = ElevationObs(cells[idx], truth[idx] + rng.normal(0, 0.3, idx.size), 0.09)
        gp = TerrainGP(KERNEL, solver=solver, domain=(0, 100, 0, 100)).fit(elevations=obs)
        m, s = gp.predict(cells)
        inside.append(np.abs(m - truth) <= 2 * s)
    coverage = float(np.mean(inside))
    assert 0.9 <= coverage <= 0.99, coverage


def test_fixed_plane_std_undercovers_far_from_the_data():
    """Without the mean's own uncertainty, the std of an extrapolated tilt is too small far out."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 40, (80, 2))
    z = xy @ np.array([0.3, -0.2]) + rng.normal(0, 1.0, 80)
    obs = ElevationObs(xy, z, 1.0)
    far = np.array([[400.0, 400.0]])
    s_fixed = TerrainGP(KERNEL, solver="exact", mean_prior_std=None).fit(elevations=obs).predict(far)[1][0]
    s_marg = TerrainGP(KERNEL, solver="exact").fit(elevations=obs).predict(far)[1][0]
    assert s_fixed == pytest.approx(2.0, rel=1e-3)
    assert s_marg > 2.0 * s_fixed


class _Waves:
    """A plane plus sinusoids of wavelengths 150-400 m in several directions, scaled by ``amplitude``."""

    def __init__(self, amplitude: float) -> None:
        self.amplitude = amplitude

    def elevation(self, x, y):
        x, y = np.asarray(x), np.asarray(y)
        z = 0.05 * x + 0.02 * y
        for lam, ang, ph in ((150.0, 0.3, 0.1), (230.0, 1.4, 2.0), (400.0, 2.5, 4.0), (180.0, 4.0, 1.0)):
            z = z + self.amplitude * np.sin(2 * np.pi * (x * np.cos(ang) + y * np.sin(ang)) / lam + ph)
        return z


def test_regional_prior_reads_the_residual_scale():
    centres = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]])
    r1 = regional_prior(_Waves(1.0), centres, window_m=600.0)
    r2 = regional_prior(_Waves(2.0), centres, window_m=600.0)
    assert r1["n_windows"] == 3
    assert 0.5 < r1["variance_m2"] / r1["residual_std_m"] ** 2 < 2.0
    assert r2["variance_m2"] == pytest.approx(4.0 * r1["variance_m2"], rel=1e-6)  # scales with amplitude^2
    assert r2["lengthscale_m"] == pytest.approx(r1["lengthscale_m"])
    assert 25.0 < r1["lengthscale_m"] < 300.0
    flat = regional_prior(_Waves(0.0), centres, window_m=600.0)
    assert flat["variance_m2"] < 1e-12
