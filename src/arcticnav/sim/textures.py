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

import numpy as np
import scipy.fft
from numpy.typing import NDArray

from arcticnav.config import TextureConfig

U8Image = NDArray[np.uint8]


def periodic_noise(
    size_px: int,
    rng: np.random.Generator,
    *,
    f_min_cpp: float,
    f_max_cpp: float,
    exponent: float = 1.0,
    anisotropy: float = 1.0,
    angle_rad: float = 0.0,
) -> NDArray[np.float32]:
    """Seamless zero-mean unit-std noise with a band-limited power-law amplitude spectrum.

    Parameters
    ----------
    size_px : side of the square output.
    f_min_cpp, f_max_cpp : pass band in cycles per pixel (0 < f_min < f_max <= 0.5).
    exponent : amplitude falls as ``f**-exponent`` inside the band (1 = pink).
    anisotropy : > 1 stretches the features along ``angle_rad`` (wind streaks); 1 is isotropic.
    """
    fy = np.fft.fftfreq(size_px).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(size_px).astype(np.float32)[None, :]
    c, s = np.float32(np.cos(angle_rad)), np.float32(np.sin(angle_rad))
    f = np.sqrt(((fx * c + fy * s) * np.float32(anisotropy)) ** 2 + (fy * c - fx * s) ** 2)
    band = (f >= f_min_cpp) & (f <= f_max_cpp)
    amp = np.zeros_like(f)
    amp[band] = f[band] ** np.float32(-exponent)
    # White complex Gaussian coefficients shaped by the amplitude spectrum (float32 throughout).
    spectrum = np.empty(f.shape, dtype=np.complex64)
    spectrum.real = amp * rng.standard_normal(f.shape, dtype=np.float32)
    spectrum.imag = amp * rng.standard_normal(f.shape, dtype=np.float32)
    field = scipy.fft.irfft2(spectrum, s=(size_px, size_px), workers=-1)
    field -= field.mean()
    return field / max(float(field.std()), 1e-12)


def _to_rgb(shade: NDArray[np.float32], tint_rgb: tuple[float, float, float]) -> U8Image:
    rgb = np.clip(shade[..., None] * np.asarray(tint_rgb, dtype=np.float32), 0.0, 1.0)
    return (rgb * 255.0 + 0.5).astype(np.uint8)


def snow_texture(config: TextureConfig, tint_rgb: tuple[float, float, float]) -> U8Image:
    """Fine isotropic snow grain (0.5 cm texels) with very faint wind streaks.

    The grain spans wavelengths from two texels to 25 cm with a nearly flat spectrum, so that every range
    from 1 m to ~15 m has texture at the pixel scale, over a faint 0.25-20 m mottling; its mean
    brightness is 0.9 of the tint.
    """
    rng = np.random.default_rng(config.seed)
    n = config.size_px
    grain = periodic_noise(n, rng, f_min_cpp=max(config.texel_m / 0.25, 1.0 / n), f_max_cpp=0.5, exponent=0.35)
    mottling = periodic_noise(n, rng, f_min_cpp=1.0 / n, f_max_cpp=config.texel_m / 0.25, exponent=1.0)
    streaks = periodic_noise(
        n, rng, f_min_cpp=max(config.texel_m / 1.0, 1.0 / n), f_max_cpp=0.05, anisotropy=6.0, angle_rad=0.6
    )
    shade = (
        0.90 + 0.5 * config.grain_contrast * np.tanh(0.7 * grain) + 0.02 * mottling
        + config.streak_strength * streaks
    )
    return _to_rgb(shade, tint_rgb)


def ice_texture(config: TextureConfig) -> U8Image:
    """Exposed blue glacier ice: smooth blue base, fine grain, sparse bright air-bubble flecks."""
    rng = np.random.default_rng(config.seed + 1)
    n = config.size_px
    grain = periodic_noise(n, rng, f_min_cpp=max(config.texel_m / 0.3, 1.0 / n), f_max_cpp=0.5, exponent=0.9)
    mottling = periodic_noise(n, rng, f_min_cpp=1.0 / n, f_max_cpp=config.texel_m / 0.5, exponent=1.5)
    flecks = (periodic_noise(n, rng, f_min_cpp=0.15, f_max_cpp=0.5) > 2.6).astype(np.float32)
    shade = 0.80 + 0.5 * config.grain_contrast * np.tanh(0.7 * grain) + 0.08 * mottling + 0.25 * flecks
    return _to_rgb(shade, (0.62, 0.78, 0.90))


def water_texture(size_px: int, seed: int) -> U8Image:
    """Melt water on ice: dark blue-grey with faint ripples."""
    rng = np.random.default_rng(seed + 2)
    ripples = periodic_noise(size_px, rng, f_min_cpp=0.02, f_max_cpp=0.2, anisotropy=2.0, angle_rad=1.0)
    return _to_rgb(0.9 + 0.05 * ripples, (0.30, 0.45, 0.55))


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
    noise = periodic_noise(size_px, rng, f_min_cpp=2.0 / size_px, f_max_cpp=0.25, exponent=1.2)
    # Rock shows where the face is too steep to hold snow; a little lower on high, wind-scoured ridges.
    threshold = rock_slope_deg - 4.0 * noise - 3.0 * (elev > np.percentile(elev, 90))
    rock = 1.0 / (1.0 + np.exp(-(slope - threshold) / 2.0))
    snow = np.asarray(snow_rgb, dtype=np.float32) * (0.93 + 0.03 * noise[..., None])
    rock_rgb = np.array([0.30, 0.29, 0.30], dtype=np.float32) * (1.0 + 0.25 * noise[..., None])
    rgb = snow * (1.0 - rock[..., None]) + rock_rgb * rock[..., None]
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
