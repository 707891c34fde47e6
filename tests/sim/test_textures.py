"""Procedural textures: seamless, band-limited with the asked std, isotropic grain for slope cues."""

from __future__ import annotations

import numpy as np

from arcticnav.config import TextureConfig
from arcticnav.sim.textures import NoiseBand, periodic_noise, snow_texture


def test_noise_std_and_seamless_wrap():
    rng = np.random.default_rng(0)
    field = periodic_noise(512, rng, [NoiseBand(0.3, 0.05, 0.5), NoiseBand(0.1, 0.02, 0.05)])
    assert abs(field.std() - np.hypot(0.3, 0.1)) < 0.03
    # Across the wrap the field changes no more than between interior neighbours: the tile is seamless.
    wrap = np.abs(field[0] - field[-1]).mean()
    interior = np.abs(np.diff(field, axis=0)).mean()
    assert wrap < 1.2 * interior


def test_snow_grain_is_isotropic_and_bright():
    config = TextureConfig(size_px=1024, streak_strength=0.0)
    tex = snow_texture(config, (1.0, 1.0, 1.0)).astype(np.float64)[..., 0] / 255.0
    assert 0.85 < tex.mean() < 0.95
    gy, gx = np.gradient(tex)
    # Structure tensor of the whole tile: coherence near 0 means no preferred orientation.
    jxx, jyy, jxy = (gx * gx).mean(), (gy * gy).mean(), (gx * gy).mean()
    coherence = np.hypot(jxx - jyy, 2 * jxy) / (jxx + jyy)
    assert coherence < 0.05
    # Energy sits at the finest scales: neighbouring texels differ by a good part of the std.
    assert np.abs(np.diff(tex, axis=1)).mean() > 0.5 * tex.std()


def test_wind_streaks_add_orientation():
    plain = snow_texture(TextureConfig(size_px=1024, streak_strength=0.0), (1.0, 1.0, 1.0))[..., 0]
    streaky = snow_texture(TextureConfig(size_px=1024, streak_strength=0.2), (1.0, 1.0, 1.0))[..., 0]

    def coherence(tex: np.ndarray) -> float:
        small = tex.astype(np.float64).reshape(256, 4, 256, 4).mean(axis=(1, 3))  # streak scale
        gy, gx = np.gradient(small)
        jxx, jyy, jxy = (gx * gx).mean(), (gy * gy).mean(), (gx * gy).mean()
        return float(np.hypot(jxx - jyy, 2 * jxy) / (jxx + jyy))

    assert coherence(streaky) > coherence(plain) + 0.1
