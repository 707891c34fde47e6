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


def test_skybox_directions_cover_the_sphere_in_mujoco_face_order():
    from arcticnav.sim.textures import skybox_directions

    d = skybox_directions(16)
    assert d.shape == (96, 16, 3)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    # Face centres (rendered check in a MuJoCo prototype): east, west, up, down, south, north.
    centres = d.reshape(6, 16, 16, 3).mean(axis=(1, 2))
    expected = [(1, 0, 0), (-1, 0, 0), (0, 0, 1), (0, 0, -1), (0, -1, 0), (0, 1, 0)]
    for c, e in zip(centres, expected, strict=True):
        assert np.dot(c / np.linalg.norm(c), e) > 0.99


def test_sky_brightens_towards_horizon_and_cloud_cover_is_respected():
    from arcticnav.sim.textures import sky_texture, skybox_directions

    d = skybox_directions(64)
    kwargs = dict(zenith_rgb=(0.2, 0.4, 0.8), horizon_rgb=(0.8, 0.85, 0.9), cloud_rgb=(1.0, 1.0, 1.0), face_px=64)
    clear = sky_texture(cloud_cover=0.0, **kwargs).astype(float)
    high, low = d[..., 2] > 0.9, (d[..., 2] > 0.02) & (d[..., 2] < 0.1)
    assert clear[high, 2].mean() > clear[low, 2].mean() - 40  # blue at the zenith
    assert clear[high, 0].mean() < clear[low, 0].mean() - 60  # less red up high: a gradient
    cloudy = sky_texture(cloud_cover=0.5, **kwargs).astype(float)
    white = (cloudy.min(axis=-1) > 200) & (d[..., 2] > 0.3)
    assert 0.2 < white.sum() / (d[..., 2] > 0.3).sum() < 0.8
