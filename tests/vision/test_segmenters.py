"""One contract for HL and every baseline (DESIGN.md style 8: a shared contract test base)."""

import numpy as np
import pytest

from arcticnav.vision.segment_baselines import (
    AdaptiveHistogramThreshold,
    GaussianMixtureSegmenter,
    HorizonSegmenter,
    RegionGrowing,
    SeedHistogramThreshold,
    Segmenter,
    StatisticalRegionMerging,
    gmm_features,
)

H, W = 120, 160


def two_tone(row=50, top=225, bottom=150, noise=3.0, seed=0, shape=(H, W)):
    rng = np.random.default_rng(seed)
    img = np.where(np.arange(shape[0])[:, None] >= row, float(bottom), float(top)) * np.ones(shape)
    return np.clip(img + rng.normal(0, noise, shape), 0, 255).astype(np.uint8)


def truth(row=50, shape=(H, W)):
    return np.arange(shape[0])[:, None] >= row * np.ones(shape, bool)


class SegmenterContract:
    """Subclasses set ``make(mode)``; every segmenter must pass these."""

    tolerance_pct = 2.0

    def make(self, mode: str) -> Segmenter:
        raise NotImplementedError

    def test_meets_protocol(self):
        assert isinstance(self.make("ground"), Segmenter)

    def test_separates_two_tone_ground(self):
        img = two_tone()
        mask = self.make("ground").segment(np.repeat(img[..., None], 3, axis=2))
        assert mask.shape == (H, W) and mask.dtype == bool
        assert 100 * np.mean(mask != truth()) <= self.tolerance_pct

    def test_separates_two_tone_sky(self):
        mask = self.make("sky").segment(two_tone())
        assert 100 * np.mean(mask != truth()) <= self.tolerance_pct

    def test_input_untouched(self):
        img = two_tone()
        before = img.copy()
        self.make("ground").segment(img)
        assert np.array_equal(img, before)

    @pytest.mark.parametrize("bad", [np.zeros((0, 4), np.uint8), np.zeros((8, 8), np.float32), np.zeros((4, 4, 5), np.uint8)])
    def test_bad_input_raises(self, bad):
        with pytest.raises(ValueError):
            self.make("ground").segment(bad)

    @pytest.mark.parametrize("shape", [(1, 1), (6, 9), (48, 64, 3)])
    def test_degenerate_frames_give_valid_masks(self, shape):
        mask = self.make("ground").segment(np.full(shape, 255, np.uint8))
        assert mask.shape == shape[:2] and mask.dtype == bool


class TestAHT(SegmenterContract):
    def make(self, mode):
        return AdaptiveHistogramThreshold(mode=mode)

    def test_separates_two_tone_ground(self):
        # AHT keeps the *largest* histogram peak: make the ground the majority.
        mask = AdaptiveHistogramThreshold().segment(two_tone(row=40))
        assert 100 * np.mean(mask != truth(40)) <= self.tolerance_pct

    def test_separates_two_tone_sky(self):
        mask = AdaptiveHistogramThreshold(mode="sky").segment(two_tone(row=80))
        assert 100 * np.mean(mask != truth(80)) <= self.tolerance_pct


class TestAHTS(SegmenterContract):
    def make(self, mode):
        return SeedHistogramThreshold(mode=mode)


class TestRG(SegmenterContract):
    # eq 2's 2-sigma bands reject the noise tails (~9 % of ground pixels fail the intensity or gradient
    # test), leaving pinholes in the grown region: a looser band than the other methods.
    tolerance_pct = 6.0

    def make(self, mode):
        return RegionGrowing(mode=mode)

    def test_connectivity_excludes_ground_coloured_cloud(self):
        img = two_tone()
        img[5:20, 20:60] = 150  # a ground-coloured cloud not touching the ground
        mask = RegionGrowing().segment(img)
        assert not mask[5:20, 20:60].any()


class TestSRM(SegmenterContract):
    def make(self, mode):
        return StatisticalRegionMerging(mode=mode)


class TestHL(SegmenterContract):
    def make(self, mode):
        return HorizonSegmenter(mode=mode)


class TestGMM(SegmenterContract):
    tolerance_pct = 3.0

    def make(self, mode):
        imgs = [two_tone(row=r, seed=s) for s, r in enumerate((40, 60, 70))]
        masks = [truth(r) for r in (40, 60, 70)]
        if mode == "sky":
            masks = [m.copy() for m in masks]
        return GaussianMixtureSegmenter(mode=mode, n_components=2, samples_per_class=3000).fit(
            imgs, masks, rng=np.random.default_rng(0))

    def test_untrained_raises(self):
        with pytest.raises(ValueError, match="fit"):
            GaussianMixtureSegmenter().segment(two_tone())

    def test_features_of_a_flat_patch(self):
        f = gmm_features(np.full((20, 20), 128, np.uint8))
        c = f[10, 10]
        np.testing.assert_allclose(c[:3], [128 / 255, 128 / 255, 0.0], atol=1e-4)  # eqs 4-6
        np.testing.assert_allclose(c[5:], [1.0, 0.0], atol=1e-5)  # uniformity 1, entropy 0 (eqs 9-10)
