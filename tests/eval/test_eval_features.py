"""Feature evaluation (thesis Tables 4 and 5): the experiment's pieces on synthetic data, and one
end-to-end run on a recorded traverse (slow)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy import ndimage

from arcticnav.config import FeatureConfig
from arcticnav.eval.features import SitePairs, choose_detector, evaluate_config, run_features_eval
from arcticnav.types import CameraModel

CAMERA = CameraModel.from_fovy(320, 240, 45.0)


def _synthetic_site(contrast: float) -> SitePairs:
    """Three frames of a textured plane seen while the camera moves towards it; the top rows are 'sky'."""
    rng = np.random.default_rng(0)
    noise = ndimage.gaussian_filter(rng.normal(size=(240, 320)), 1.5)
    base = np.clip(200 + contrast * noise / noise.std(), 0, 255).astype(np.uint8)
    k = CAMERA.matrix
    images = []
    for step in range(3):
        t = np.array([0.02 * step, 0.0, 0.03 * step])
        h = k @ (np.eye(3) - np.outer(t, [0.0, 0.0, 1.0])) @ np.linalg.inv(k)
        gray = cv2.warpPerspective(base, h, (320, 240), borderValue=200)
        gray[:60] = 225  # flat sky
        images.append(np.repeat(gray[..., None], 3, axis=2))
    masks = [np.r_[np.zeros((60, 320), bool), np.ones((180, 320), bool)] for _ in images]
    return SitePairs("synthetic", images, masks, masks, CAMERA, 1.0)


def test_evaluate_config_counts_are_consistent_and_clahe_helps_faint_texture():
    site = _synthetic_site(contrast=6.0)
    raw = evaluate_config(site, FeatureConfig(detector="sift", clahe=False, max_features=100000))
    enh = evaluate_config(site, FeatureConfig(detector="sift", clahe=True, max_features=100000))
    for r in (raw, enh):
        assert r["features"] >= r["matches"] >= r["inliers"] >= r["min_inliers"] >= 0
        assert len(r["per_pair"]["inliers"]) == 2 and r["detect_ms"] > 0
    assert enh["on_truth_ground_pct"] == 100.0  # the mask keeps every feature on the ground
    assert enh["inliers"] >= 5 * max(raw["inliers"], 1) and enh["inliers"] > 100


def test_choose_detector_prefers_inliers_per_ms_above_the_floor():
    def row(inliers, rate):
        return {"inliers": inliers, "inliers_per_ms_best": rate, "inliers_per_ms": 1.0}

    table = {"A": {"fast": row(80, 9.0), "ok": row(150, 3.0), "slow": row(900, 1.0)},
             "B": {"fast": row(300, 9.0), "ok": row(120, 4.0), "slow": row(800, 1.5)}}
    choice = choose_detector(table)
    assert choice["detector"] == "ok"  # "fast" misses 100 inliers on site A
    assert choice["eligible"] == ["ok", "slow"]
    none_ok = choose_detector(table, min_inliers=1000)
    assert none_ok["detector"] == "slow"  # fallback: best worst-site inliers
    # all rates equal: a tie, settled by the mean inliers per pair
    assert choose_detector(table, rate_key="inliers_per_ms")["detector"] == "slow"
    close = {"A": {"a": row(200, 5.0), "b": row(220, 4.5)}, "B": {"a": row(200, 5.2), "b": row(220, 4.4)}}
    assert choose_detector(close)["detector"] == "b"  # 12 % slower: within timing noise, more inliers
    assert choose_detector(close, tie_fraction=0.05)["detector"] == "a"


def test_run_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError):
        run_features_eval(tmp_path, frames_per_site=0)
    with pytest.raises(ValueError):
        run_features_eval(tmp_path, sites=())
    with pytest.raises(ValueError):
        run_features_eval(tmp_path, detectors=("surf",))


@pytest.mark.slow
def test_end_to_end_on_one_recorded_site(tmp_path):
    """Records a 30 s plateau traverse (about a minute), then Table 4/5 on three pairs."""
    metrics = run_features_eval(tmp_path / "eval", sites=(("plateau", "flat_light"),), frames_per_site=3,
                                detectors=("sift", "orb"), cache_dir=tmp_path / "cache", faint_grain_contrast=None)
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["choice"]["detector"] in ("sift", "orb")
    assert (tmp_path / "eval" / "features_fig41.png").stat().st_size > 10_000
    t4 = metrics["table4"]["plateau/flat_light"]
    assert t4["clahe"]["inliers"] > t4["raw"]["inliers"]  # CLAHE helps even on the contrasty default snow
    assert metrics["snow_sites"] == ["plateau/flat_light"]
    assert metrics["table5"]["plateau/flat_light"]["sift"]["inliers"] >= 100


def test_inlier_coverage_counts_ground_cells():
    from arcticnav.eval.features import inlier_coverage

    mask = np.zeros((240, 320), bool)
    mask[120:] = True  # 3 x 8 ground cells of 40 px
    assert inlier_coverage(np.empty((0, 2)), mask) == 0.0
    one_corner = np.array([[5.0, 230.0], [6.0, 231.0]])
    assert inlier_coverage(one_corner, mask) == pytest.approx(100.0 / 24)
    grid = np.array([[20.0 + 40 * i, 140.0 + 40 * j] for i in range(8) for j in range(3)])
    assert inlier_coverage(grid, mask) == 100.0
    assert np.isnan(inlier_coverage(grid, np.zeros_like(mask)))
