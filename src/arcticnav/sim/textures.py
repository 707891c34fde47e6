"""Procedural textures for the glacier scene: snow and ice detail, melt water, distant mountains.

Why these textures (issue 2, item 3, measured in a MuJoCo prototype): texture-based slope estimation
(thesis 3.2) reads the foreshortening of an isotropic surface grain, so the snow carries a fine,
isotropic grain of about 0.5 cm per texel on the ground. A coarser texel (1.5-3 cm) magnifies the near
field and the orientation signal collapses; strong wind streaks bias it (only very faint ones here); a
plain white texture carries no orientation at all. The grain is band-limited pink noise generated in
the Fourier domain, so the tile is seamless; at 4096 texels x 0.5 cm the tile is 20 m wide and does not
visibly repeat in the near field where the grain is resolved (further out mipmapping averages it away).

All textures are (H, W, 3) uint8 RGB arrays; nothing here touches MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft
from numpy.typing import NDArray

from arcticnav.config import TextureConfig

U8Image = NDArray[np.uint8]


@dataclass(frozen=True)
class NoiseBand:
    """One component of a noise texture: a band-limited power-law spectrum and its std in the sum.

    ``f_min_cpp`` and ``f_max_cpp`` are in cycles per pixel (0 < f_min < f_max <= 0.5); the amplitude
    falls as ``f**-exponent`` inside the band; ``anisotropy`` > 1 stretches features along
    ``angle_rad`` (wind streaks).
    """

    std: float
    f_min_cpp: float
    f_max_cpp: float
    exponent: float = 1.0
    anisotropy: float = 1.0
    angle_rad: float = 0.0

    def amplitude(self, fx: NDArray[np.float32], fy: NDArray[np.float32]) -> NDArray[np.float32]:
        c, s = np.float32(np.cos(self.angle_rad)), np.float32(np.sin(self.angle_rad))
        f = np.sqrt(((fx * c + fy * s) * np.float32(self.anisotropy)) ** 2 + (fy * c - fx * s) ** 2)
        band = (f >= self.f_min_cpp) & (f <= self.f_max_cpp)
        amp = np.zeros_like(f)
        amp[band] = f[band] ** np.float32(-self.exponent)
        return amp


def periodic_noise(size_px: int, rng: np.random.Generator, bands: list[NoiseBand]) -> NDArray[np.float32]:
    """Seamless zero-mean Gaussian noise, the sum of independent ``bands`` each with its own std.

    Generated in the Fourier domain with a single inverse FFT (float32 throughout): the sum of
    independent Gaussian fields is the Gaussian field whose power spectrum is the sum of theirs.
    """
    fy = np.fft.fftfreq(size_px).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(size_px).astype(np.float32)[None, :]
    # Hermitian weight of each rfft column (the columns not stored count twice in the variance).
    weight = np.full(fx.shape, 2.0, dtype=np.float32)
    weight[:, 0] = 1.0
    if size_px % 2 == 0:
        weight[:, -1] = 1.0
    power = np.zeros((size_px, fx.shape[1]), dtype=np.float32)
    for band in bands:
        amp2 = band.amplitude(fx, fy) ** 2
        total = float(np.sum(amp2 * weight))
        if total > 0.0:
            power += np.float32(band.std**2 / total) * amp2
    amp = np.sqrt(power) * np.float32(size_px**2)  # irfft2 divides by size_px**2
    spectrum = np.empty(power.shape, dtype=np.complex64)
    spectrum.real = amp * rng.standard_normal(power.shape, dtype=np.float32)
    spectrum.imag = amp * rng.standard_normal(power.shape, dtype=np.float32)
    spectrum /= np.float32(np.sqrt(2.0))
    return scipy.fft.irfft2(spectrum, s=(size_px, size_px), workers=-1)


def _to_rgb(shade: NDArray[np.float32], tint_rgb: tuple[float, float, float]) -> U8Image:
    shade8 = np.clip(shade * 255.0, 0.0, 255.0)
    rgb = np.empty(shade.shape + (3,), dtype=np.uint8)
    for channel, tint in enumerate(tint_rgb):
        rgb[..., channel] = (shade8 * np.float32(tint) + 0.5).astype(np.uint8)
    return rgb


def snow_texture(config: TextureConfig, tint_rgb: tuple[float, float, float]) -> U8Image:
    """Fine isotropic snow grain (0.5 cm texels) with very faint wind streaks.

    The grain spans wavelengths from two texels to 25 cm with a nearly flat spectrum, so that every range
    from 1 m to ~15 m has texture at the pixel scale, over a faint 0.25-20 m mottling; its mean
    brightness is 0.9 of the tint.
    """
    n, t = config.size_px, config.texel_m
    bands = [
        NoiseBand(0.5 * config.grain_contrast, max(t / 0.25, 1.0 / n), 0.5, exponent=0.35),
        NoiseBand(0.02, 1.0 / n, t / 0.25),
        NoiseBand(config.streak_strength, max(t / 1.0, 1.0 / n), 0.05, anisotropy=6.0, angle_rad=0.6),
    ]
    return _to_rgb(0.90 + periodic_noise(n, np.random.default_rng(config.seed), bands), tint_rgb)


def ice_texture(config: TextureConfig) -> U8Image:
    """Exposed blue glacier ice: pale blue base, fine grain and a soft mottling (air bubbles, cracks)."""
    n, t = config.size_px, config.texel_m
    bands = [
        NoiseBand(0.5 * config.grain_contrast, max(t / 0.3, 1.0 / n), 0.5, exponent=0.9),
        NoiseBand(0.08, 1.0 / n, t / 0.5, exponent=1.5),
    ]
    shade = 0.85 + periodic_noise(n, np.random.default_rng(config.seed + 1), bands)
    return _to_rgb(shade, (0.80, 0.88, 0.94))


def water_texture(size_px: int, seed: int) -> U8Image:
    """Melt water on ice: dark blue-grey with faint ripples."""
    bands = [NoiseBand(0.05, 0.02, 0.2, anisotropy=2.0, angle_rad=1.0)]
    return _to_rgb(0.9 + periodic_noise(size_px, np.random.default_rng(seed + 2), bands), (0.30, 0.45, 0.55))


def mountain_texture(
    elevation_m: NDArray[np.float64],
    slope_deg: NDArray[np.float64],
    *,
    snow_rgb: tuple[float, float, float],
    rock_slope_deg: float = 38.0,
    size_px: int = 2048,
    seed: int = 0,
) -> U8Image:
    """Colour map for the distant terrain: snow where it can lie, dark rock on steep faces.

    ``elevation_m`` and ``slope_deg`` are the background grid (ny, nx), rows south to north; the output
    is an image with row 0 at the *north* edge (image convention), resampled to ``size_px``.
    """
    import cv2

    rng = np.random.default_rng(seed)
    size = (size_px, size_px)
    slope = cv2.resize(slope_deg[::-1].astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    elev = cv2.resize(elevation_m[::-1].astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    noise = periodic_noise(size_px, rng, [NoiseBand(1.0, 2.0 / size_px, 0.25, exponent=1.2)])
    # Rock shows where the face is too steep to hold snow; a little lower on high, wind-scoured ridges.
    threshold = rock_slope_deg - 4.0 * noise - 3.0 * (elev > np.percentile(elev, 90))
    rock = 1.0 / (1.0 + np.exp(-(slope - threshold) / 2.0))
    snow = np.asarray(snow_rgb, dtype=np.float32) * (0.93 + 0.03 * noise[..., None])
    rock_rgb = np.array([0.30, 0.29, 0.30], dtype=np.float32) * (1.0 + 0.25 * noise[..., None])
    rgb = snow * (1.0 - rock[..., None]) + rock_rgb * rock[..., None]
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def skybox_directions(face_px: int) -> NDArray[np.float64]:
    """(6 face_px, face_px, 3) world ENU unit view directions of MuJoCo's skybox texels.

    MuJoCo stores the skybox as the six faces of an OpenGL cube map (+X, -X, +Y, -Y, +Z, -Z) and draws
    it with z up: OpenGL (x, y, z) is world (east, up, south). Checked by rendering marked faces.
    """
    c = (np.arange(face_px) + 0.5) / face_px * 2.0 - 1.0
    tc, sc = np.meshgrid(c, c, indexing="ij")  # texel row -> t, column -> s
    one = np.ones_like(sc)
    faces = [
        (one, -tc, -sc), (-one, -tc, sc), (sc, one, tc), (sc, -one, -tc), (sc, -tc, one), (-sc, -tc, -one)
    ]
    gl = np.concatenate([np.stack(f, axis=-1) for f in faces], axis=0)
    world = np.stack([gl[..., 0], -gl[..., 2], gl[..., 1]], axis=-1)
    return world / np.linalg.norm(world, axis=-1, keepdims=True)


def sky_texture(
    *,
    zenith_rgb: tuple[float, float, float],
    horizon_rgb: tuple[float, float, float],
    cloud_cover: float,
    cloud_rgb: tuple[float, float, float],
    face_px: int = 256,
    seed: int = 0,
) -> U8Image:
    """Skybox: a zenith-to-horizon gradient under a flat cloud deck of the given cover (0-1).

    Clouds are band-limited noise on a horizontal plane seen in perspective, so they crowd and thin
    towards the horizon as real cloud decks do; a full cover leaves a mottled overcast.
    """
    import cv2

    d = skybox_directions(face_px)
    up = np.clip(d[..., 2], 0.0, 1.0)
    t = np.clip(up / np.sin(np.radians(50.0)), 0.0, 1.0)
    t = t * t * (3.0 - 2.0 * t)
    sky = (1.0 - t)[..., None] * np.asarray(horizon_rgb) + t[..., None] * np.asarray(zenith_rgb)
    n = 1024
    noise = periodic_noise(n, np.random.default_rng(seed + 3), [NoiseBand(1.0, 1.0 / n, 0.02, exponent=1.2)])
    height = 0.5 * n  # cloud deck height in noise pixels: two deck heights across one tile
    z = np.maximum(d[..., 2], 0.02)
    u = (d[..., 0] / z * height) % n
    v = (d[..., 1] / z * height) % n
    sample = cv2.remap(noise, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    if cloud_cover >= 0.999:
        density = np.full(sample.shape, 0.95) + 0.05 * np.tanh(sample)
    else:
        threshold = float(np.quantile(noise, 1.0 - cloud_cover)) if cloud_cover > 0 else np.inf
        density = np.clip((sample - threshold) / 0.6, 0.0, 1.0)
    density *= np.clip(d[..., 2] / 0.03, 0.0, 1.0)  # no cloud below the horizon
    shade = 1.0 - 0.12 * np.clip(sample, 0.0, 2.0) / 2.0  # thicker cloud, darker base
    cloud = np.asarray(cloud_rgb) * shade[..., None]
    rgb = sky * (1.0 - density[..., None]) + cloud * density[..., None]
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
