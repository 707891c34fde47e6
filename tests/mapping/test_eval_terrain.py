"""The Table 7 experiment's pieces: path, synthetic observations, shapefile reader, end-to-end run."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from arcticnav.eval.terrain import (
    LandmarkSynthesis,
    SlopeSynthesis,
    read_point_shapefile,
    regional_prior,
    s_path,
    slam_landmark_statistics,
    synthesise_observations,
)
from arcticnav.types import LandmarkMap

BOUNDS = (-300.0, 300.0, -300.0, 300.0)


class _Plane:
    def elevation(self, x, y):
        return 0.1 * np.asarray(x) - 0.05 * np.asarray(y)

    def gradient(self, x, y):
        x = np.asarray(x)
        return np.stack([np.full(x.shape, 0.1), np.full(x.shape, -0.05)], axis=-1)


def test_s_path_has_the_requested_length_and_two_bends():
    path = s_path(BOUNDS, length_m=540.0)
    length = np.sum(np.hypot(*np.diff(path, axis=0).T))
    assert length == pytest.approx(540.0, abs=1.5)
    assert np.all(np.abs(path) < 300)
    dx = np.diff(path[:, 0])
    assert np.sum(np.diff(np.sign(dx[np.abs(dx) > 1e-3])) != 0) == 2  # east, west, east


def test_synthetic_landmarks_get_worse_with_range_and_slopes_have_2p3_deg_noise():
    rng = np.random.default_rng(0)
    obs = synthesise_observations(_Plane(), s_path(BOUNDS), BOUNDS, rng,
                                  landmarks=LandmarkSynthesis.thesis_density(n_candidates=6000),
                                  slopes=SlopeSynthesis.thesis_geometry())
    true_z = _Plane().elevation(obs.landmark_mean_m[:, 0], obs.landmark_mean_m[:, 1])
    # z error against the terrain under the estimated xy (the xy error adds slope * |dxy|)
    err = obs.landmark_mean_m[:, 2] - true_z
    r = obs.landmark_init_range_m
    near, far = err[r < 30], err[r > 70]
    assert np.std(far) > 2 * np.std(near)
    assert np.all(np.diff(obs.landmark_path_frac) >= 0)
    elev = obs.elevations(0.5)
    assert len(elev) < len(obs.elevations(1.0))
    slope_err = np.degrees(np.arctan(obs.slope_dzdxy[:, 0]) - np.arctan(0.1))
    assert np.std(slope_err) == pytest.approx(2.3, rel=0.05)
    grid = obs.slopes(1.0)
    np.testing.assert_allclose(np.round(grid.xy / 5.0) * 5.0, grid.xy, atol=1e-9)


def test_default_landmarks_match_the_slam_archive_statistics():
    # the particle filter's archive on the 549 m switchback: 0.067 per metre with 1-sigma <= 5 m, median 3 m
    # (90 %: 17 m) from the path, 3.7 m RMS elevation error
    path = s_path(BOUNDS)
    obs = synthesise_observations(_Plane(), path, BOUNDS, np.random.default_rng(1))
    lm = LandmarkMap(np.arange(len(obs.landmark_init_range_m)), obs.landmark_mean_m, obs.landmark_cov_m2,
                     obs.landmark_init_range_m)
    st = slam_landmark_statistics(lm, path, _Plane())
    sel = st["selected"]
    assert sel["n"] == st["all"]["n"]  # all pass 1-sigma <= 5 m
    assert 0.05 < sel["per_m"] < 0.09
    assert sel["dist_to_path_m"][1] < 6.0 and sel["dist_to_path_m"][2] < 25.0
    assert 2.5 < sel["z_error_m"]["rms"] < 5.0
    # the thesis-sized set is two orders of magnitude richer
    rich = synthesise_observations(_Plane(), path, BOUNDS, np.random.default_rng(1),
                                   landmarks=LandmarkSynthesis.thesis_density())
    assert len(rich.elevations(1.0)) > 80 * sel["n"]


def test_slam_landmark_statistics_counts_and_errors():
    path = np.column_stack([np.linspace(0.0, 100.0, 101), np.zeros(101)])
    pos = np.array([[10.0, 2.0, 1.0], [50.0, -4.0, -1.0], [90.0, 30.0, 0.0]])
    cov = np.stack([np.eye(3) * 0.25, np.eye(3) * 4.0, np.eye(3) * 100.0])
    lm = LandmarkMap(np.arange(3), pos, cov, np.array([25.0, 30.0, 40.0]))
    flat = type("Flat", (), {"elevation": staticmethod(lambda x, y: np.zeros(np.shape(x)))})()
    st = slam_landmark_statistics(lm, path, flat)
    assert st["path_length_m"] == pytest.approx(100.0)
    assert st["all"]["n"] == 3 and st["selected"]["n"] == 2  # sigma 10 m is dropped
    assert st["selected"]["per_m"] == pytest.approx(0.02)
    assert st["selected"]["z_error_m"]["rms"] == pytest.approx(1.0)
    assert st["selected"]["dist_to_path_m"][1] == pytest.approx(3.0)
    with pytest.raises(ValueError, match="path"):
        slam_landmark_statistics(lm, path[:1], flat)


def test_slopes_carry_a_correlated_attitude_error():
    sp = SlopeSynthesis(samples_per_m=30.0)
    obs = synthesise_observations(_Plane(), s_path(BOUNDS), BOUNDS, np.random.default_rng(2), slopes=sp)
    err = np.degrees(np.arctan(obs.slope_dzdxy[:, 0]) - np.arctan(0.1))
    assert np.std(err) == pytest.approx(np.hypot(2.3, 1.0), rel=0.1)
    # samples made at nearly the same place on the path share the tilt: their mean error does not average out
    frac = obs.slope_path_frac
    bins = np.floor(frac * 540.0 / 2.0).astype(int)  # 2 m of path
    means = np.array([err[bins == b].mean() for b in np.unique(bins) if np.sum(bins == b) > 20])
    assert np.std(means) == pytest.approx(1.0, rel=0.3)
    assert sp.error_correlation == pytest.approx(1.0 / (1.0 + 2.3**2))
    assert obs.slope_error_correlation == pytest.approx(sp.error_correlation)
    near = np.hypot(*(obs.slope_xy_m[:200] - s_path(BOUNDS)[0]).T)
    assert near.max() < 15.0 + 15.0  # 15 m ahead of a rover within the first metres


class _Tilted:
    def __init__(self, gx, gy):
        self.g = (gx, gy)

    def elevation(self, x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        return self.g[0] * x + self.g[1] * y + 2.0 * np.sin(x / 40.0) * np.cos(y / 55.0)

    def gradient(self, x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        gx = self.g[0] + 2.0 / 40.0 * np.cos(x / 40.0) * np.cos(y / 55.0)
        gy = self.g[1] - 2.0 / 55.0 * np.sin(x / 40.0) * np.sin(y / 55.0)
        return np.stack([gx, gy], axis=-1)


def test_regional_prior_reports_the_tilt_of_its_windows():
    sites = [_Tilted(0.03, -0.01), _Tilted(-0.05, 0.02)]
    reg = regional_prior(sites, np.zeros((1, 2)), window_m=400.0)
    expected = np.sqrt(np.mean(np.square([0.03, -0.01, -0.05, 0.02])))
    assert reg["gradient_rms"] == pytest.approx(expected, rel=0.15)
    assert reg["n_windows"] == 2 and reg["variance_m2"] > 0
    # the two windows hold the same undulation: their variances agree, the prior factor is ~1
    assert len(reg["window_variances_m2"]) == 2
    assert 1.0 <= reg["variance_factor"] < 1.3


def test_robust_tilt_diagnostic_ignores_one_steep_window():
    """The reported robust scale is 1.4826 median |g| over the windows' tilt components: one valley-wall
    window inflates the RMS (the plane prior's std) several-fold but moves the robust scale by one rank only."""
    gentle = [(0.03, -0.02), (-0.04, 0.01), (0.02, 0.04), (-0.01, -0.03), (0.05, 0.02), (-0.02, -0.05), (0.01, 0.03)]
    sites = [_Tilted(gx, gy) for gx, gy in gentle] + [_Tilted(0.6, -0.5)]
    reg = regional_prior(sites, np.zeros((1, 2)), window_m=400.0)
    tilts = np.array(reg["window_tilts"])
    assert tilts.shape == (8, 2)
    assert np.abs(tilts).ravel() == pytest.approx(np.abs(np.array(gentle + [(0.6, -0.5)])).ravel(), abs=0.01)
    comps = np.abs(np.array(gentle + [(0.6, -0.5)])).ravel()
    assert reg["gradient_median_std"] == pytest.approx(1.4826 * np.median(comps), rel=0.1)
    assert reg["gradient_std"] == reg["gradient_rms"]
    # the gentle windows' own spread is ~0.03 m/m; the steep window drives the RMS to ~0.2
    gentle_rms = np.sqrt(np.mean(np.square(gentle)))
    assert reg["gradient_median_std"] < 1.5 * gentle_rms
    assert reg["gradient_rms"] > 4.0 * gentle_rms


def test_robust_and_rms_tilt_agree_on_gaussian_tilts():
    """For tilts drawn from N(0, s^2) both statistics estimate s (the robust one is consistent, not biased)."""
    rng = np.random.default_rng(4)
    s = 0.05
    sites = [_Tilted(*rng.normal(0.0, s, 2)) for _ in range(40)]
    med = regional_prior(sites, np.zeros((1, 2)), window_m=400.0)
    assert med["gradient_median_std"] == pytest.approx(s, rel=0.25)
    assert med["gradient_rms"] == pytest.approx(s, rel=0.2)


def _write_point_shapefile(stem, xy, values):
    n = len(xy)
    recs = b"".join(struct.pack(">ii", i + 1, 10) + struct.pack("<i2d", 1, *p) for i, p in enumerate(xy))
    header = struct.pack(">i", 9994) + b"\0" * 20 + struct.pack(">i", (100 + len(recs)) // 2)
    header += struct.pack("<ii4d4d", 1000, 1, 0, 0, 0, 0, 0, 0, 0, 0)
    stem.with_suffix(".shp").write_bytes(header + recs)
    field = b"z_dem".ljust(11, b"\0") + b"N" + b"\0" * 4 + bytes([12, 3]) + b"\0" * 14
    hl = 32 + 32 + 1
    dbf = struct.pack("<BBBBIHH", 3, 0, 1, 1, n, hl, 13) + b"\0" * 20 + field + b"\r"
    dbf += b"".join(b" " + f"{v:12.3f}".encode() for v in values) + b"\x1a"
    stem.with_suffix(".dbf").write_bytes(dbf)


def test_point_shapefile_round_trip(tmp_path):
    xy = np.array([[-139.1, 60.8], [-139.2, 60.81]])
    _write_point_shapefile(tmp_path / "pts", xy, [2643.93, 2700.5])
    got, fields = read_point_shapefile(tmp_path / "pts.shp")
    np.testing.assert_allclose(got, xy)
    np.testing.assert_allclose(fields["z_dem"], [2643.93, 2700.5])
    with pytest.raises(ValueError, match="not found"):
        read_point_shapefile(tmp_path / "missing.shp")


@pytest.mark.slow
def test_terrain_eval_end_to_end(tmp_path):
    pytest.importorskip("arcticnav.sim.terrain")
    from arcticnav.eval.terrain import run_terrain_eval
    from arcticnav.mapping.observations import LandmarkSelection

    # the thesis-sized landmark set: with the SLAM-matched default (8 landmarks at 25 %) the hull is a few
    # 10 m cells, too few to compare the GP with the mesh
    m = run_terrain_eval(tmp_path, fractions=(0.25, 1.0), resolution_m=10.0, sweep=False,
                         landmarks=LandmarkSynthesis.thesis_density(), selection=LandmarkSelection())
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["checks"] == json.loads(json.dumps(m["checks"]))
    assert m["checks"]["pass_gp_hull_le_1p1_trimesh"]
    assert m["table7"][-1]["gp_landmarks_slopes"]["rms_site_m"] < m["table7"][0]["gp_landmarks_slopes"]["rms_site_m"]
    assert (tmp_path / "table7_025.png").is_file() and (tmp_path / "truth.png").is_file()


def test_hyperprior_is_centred_on_the_thesis_and_the_regional_prior():
    from arcticnav.eval.terrain import TerrainEvalConfig, hyperprior_for

    regional = {"variance_m2": 430.0, "lengthscale_m": 91.0, "gradient_rms": 0.2, "variance_factor": 3.2}
    hp = hyperprior_for(TerrainEvalConfig(), regional)
    assert [p.median for p in hp.variances] == [10.0, 430.0]
    assert hp.variances[1].factor == 3.2  # the windows' spread
    assert hyperprior_for(TerrainEvalConfig(), {**regional, "variance_factor": 1.2}).variances[1].factor == 2.0
    assert hyperprior_for(TerrainEvalConfig(regional_variance_factor=5.0), regional).variances[1].factor == 5.0
    assert hp.lengthscales[0].median == pytest.approx(np.sqrt(315.0), rel=1e-3)
    assert hp.lengthscales[1] is None  # the regional length scale is held, not fitted
    assert hp.elevation_noise_scale.median == 1.0 and hp.slope_noise_scale.median == 1.0
    assert hyperprior_for(TerrainEvalConfig(fit_regional_variance=False), regional).variances[1] is None
    assert hyperprior_for(TerrainEvalConfig(hyperprior=False), regional) is None
    assert len(hyperprior_for(TerrainEvalConfig(), None).variances) == 1


def test_map_fit_keeps_the_short_term_on_a_few_landmarks():
    """8 SLAM-matched landmarks (25 % of the path): the MAP fit keeps a short-term variance near its prior
    and fits the regional variance within its own (the ML fit collapsed the short term to ~0 on such sets)."""
    from arcticnav.eval.terrain import TerrainEvalConfig, _fit_gp

    cfg = TerrainEvalConfig()
    path = s_path(BOUNDS)
    obs = synthesise_observations(_Tilted(0.03, -0.01), path, BOUNDS, np.random.default_rng(0))
    elev = obs.elevations(0.25, cfg.selection)
    assert 4 <= len(elev) <= 15
    regional = {"variance_m2": 4.0, "lengthscale_m": 50.0, "gradient_rms": 0.03}
    lo, hi = elev.xy.min(0) - 50.0, elev.xy.max(0) + 50.0  # a small map box keeps the test fast
    gp, _ = _fit_gp(cfg, (lo[0], hi[0], lo[1], hi[1]), elev, None, regional)
    short, reg = gp.kernel_.parts
    assert 10.0 / 5.0**3 < short.variance < 10.0 * 5.0**2
    assert 4.0 / 3.0**3 < reg.variance < 4.0 * 3.0**3
    assert reg.lengthscale == pytest.approx(50.0)


@pytest.mark.parametrize("regional_l", [None, 68.0, 129.0])
def test_fit_lengthscale_floor_is_what_the_map_basis_resolves(regional_l):
    from arcticnav.eval.terrain import TerrainEvalConfig, _min_lengthscale
    from arcticnav.mapping import SquaredExponential
    from arcticnav.mapping.gp import HilbertBasis, basis_margin_m

    cfg = TerrainEvalConfig()
    regional = None if regional_l is None else {"lengthscale_m": regional_l}
    l_min = _min_lengthscale(cfg, BOUNDS, regional)
    assert 8.0 < l_min < 16.0

    def basis(l):
        k = SquaredExponential(1.0, l)
        if regional_l is not None:
            k = k + SquaredExponential(1.0, regional_l)
        return HilbertBasis.for_region(BOUNDS, l, max_basis=cfg.max_basis, margin_m=basis_margin_m(k, 2.5))

    assert basis(l_min).size <= cfg.max_basis
    with pytest.raises(ValueError, match="basis functions"):
        basis(0.9 * l_min)


def test_attitude_model_slopes_carry_the_path_design_and_the_white_share():
    from arcticnav.eval.terrain import TerrainEvalConfig, _attitude_bias

    sp = SlopeSynthesis(samples_per_m=20.0)
    obs = synthesise_observations(_Plane(), s_path(BOUNDS), BOUNDS, np.random.default_rng(5), slopes=sp)
    assert obs.slope_path_m is not None
    assert np.allclose(obs.slope_path_m / obs.slope_path_m.max(), obs.slope_path_frac / obs.slope_path_frac.max())
    diag = obs.slopes(0.5)
    model = obs.slopes(0.5, attitude_model=True)
    assert diag.path_weights is None and model.path_weights is not None
    assert np.array_equal(diag.xy, model.xy) and np.allclose(diag.dzdxy, model.dzdxy)
    # the model's nodes keep the white share only: var (1 - rho) / n instead of var (rho + (1 - rho) / n)
    # (diag / model = (rho n + 1 - rho) / (1 - rho), n the node's sample count)
    rho = sp.error_correlation
    n = ((diag.var / model.var) * (1.0 - rho) - 1.0 + rho) / rho
    assert np.all(n > 0.999) and np.allclose(n, np.round(n), atol=1e-6)
    assert model.path_knots_m[-1] <= 0.5 * 540.0 + 5.0 + 1e-6
    assert np.allclose(model.path_weights.sum(1), 1.0)
    cfg = TerrainEvalConfig(attitude_bias_model=True)
    bias = _attitude_bias(cfg, model)
    assert bias.sigma == pytest.approx(np.tan(np.radians(1.0))) and bias.corr_m == 20.0
    assert _attitude_bias(cfg, diag) is None
    assert _attitude_bias(TerrainEvalConfig(attitude_bias_model=False), model) is None


def test_map_holds_the_regional_tilt_prior():
    """With the regional gradient prior (the default) the map's plane-tilt prior std is the regional one."""
    from arcticnav.eval.terrain import TerrainEvalConfig, _fit_gp

    cfg = TerrainEvalConfig(optimize=False)
    path = s_path(BOUNDS)
    obs = synthesise_observations(_Tilted(0.03, -0.01), path, BOUNDS, np.random.default_rng(0))
    elev = obs.elevations(0.5, cfg.selection)
    regional = {"variance_m2": 4.0, "lengthscale_m": 50.0, "gradient_rms": 0.3}
    lo, hi = elev.xy.min(0) - 50.0, elev.xy.max(0) + 50.0
    plain, _ = _fit_gp(cfg, (lo[0], hi[0], lo[1], hi[1]), elev, None, regional)
    assert plain.mean_prior_std == (100.0, 0.3)
    held, _ = _fit_gp(cfg, (lo[0], hi[0], lo[1], hi[1]), elev, None, {**regional, "gradient_std": 0.05})
    assert held.mean_prior_std == (100.0, 0.05)
