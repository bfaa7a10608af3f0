"""Built-in heterogeneous targets: a veined marble and a jade-like stone, in SubEdit form from procedural maps.

Each sample mixes measured materials of a preset table (Jensen et al. 2001,
``config/reference/jensen2001.csv``) over the surface: a procedural map
gives each pixel the weights w_m of the materials (summing to 1), its
coefficients are their weighted geometric mean per channel,
sigma_x = prod_m sigma_m^(w_m) (interpolation in log sigma, which keeps the
albedo and the diffusion length between the materials'), and its profile
P_x is the pixel-averaged profile of a semi-infinite block of those coefficients
(:func:`sssfab.bssrdf.pixel_windows`). The target is the factored form
sqrt(P_i P_o) (:class:`sssfab.bssrdf.PixelProfiles`), written as a window
atlas as a measured target would be.

Maps (seeded, smooth on the pixel scale so that the factorisation's
smoothness term holds): fractal noise is a sum of octaves of Gaussian-filtered
white noise; the marble's veins are the level set of a sine of the position
turbulently displaced by that noise, kept where |sin| is small over a soft
width of about ``VEIN_WIDTH_PX`` pixels; the jade's clouds are its noise
thresholded softly, and a second noise tints it.

* ``marble``: marble, veined with skin1 (a warmer, more absorbing material);
* ``jade``: skimmilk (translucent) with clouds of wholemilk (denser), tinted by apple.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage

from . import optics
from .bssrdf import CHANNELS, PixelProfiles, WindowClasses, pixel_windows
from .targets import read_preset_table

SAMPLES = {
    "marble": ("marble", "skin1"),
    "jade": ("skimmilk", "wholemilk", "apple"),
}
VEIN_WIDTH_PX = 2.5
PIXELS_PER_CHUNK = 2048  # pixels whose profiles are evaluated at once (bounds the temporary arrays)


def fractal_noise(shape: tuple[int, int], rng: np.random.Generator, scales=(16.0, 8.0, 4.0)) -> np.ndarray:
    """A smooth random field in [0, 1] of ``shape``: octaves of white noise filtered at ``scales`` pixels."""
    field = np.zeros(shape)
    for octave, scale in enumerate(scales):
        layer = scipy.ndimage.gaussian_filter(rng.standard_normal(shape), scale, mode="wrap")
        field += layer / (layer.std() + 1e-12) * 0.5**octave
    return (field - field.min()) / max(np.ptp(field), 1e-12)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def sample_weights(name: str, shape: tuple[int, int], seed: int) -> np.ndarray:
    """The materials' weights [Ny, Nx, M] of sample ``name`` (module docstring)."""
    rng = np.random.default_rng(seed)
    ny, nx = shape
    y, x = np.mgrid[0:ny, 0:nx].astype(float)
    if name == "marble":
        turbulence = fractal_noise(shape, rng)
        phase = 2.0 * np.pi * (x * 0.9 + y * 0.35) / 24.0 + 5.0 * turbulence
        veins = 1.0 - _smoothstep(np.abs(np.sin(phase)) * 24.0 / (np.pi * VEIN_WIDTH_PX))
        vein = 0.7 * veins
        return np.stack([1.0 - vein, vein], axis=-1)
    if name == "jade":
        clouds = 0.6 * _smoothstep((fractal_noise(shape, rng) - 0.45) / 0.3)
        tint = 0.35 * fractal_noise(shape, rng, scales=(24.0, 12.0))
        base = 1.0 - clouds - tint
        return np.stack([base, clouds, tint], axis=-1)
    raise ValueError(f"target.sample = {name!r}: expected one of {sorted(SAMPLES)}")


@dataclass(frozen=True)
class SampleTarget:
    """A built-in target: its profiles and the coefficients [Ny, Nx, 3] (mm^-1) of each pixel."""

    name: str
    profiles: PixelProfiles
    sigma_a: np.ndarray
    sigma_s_prime: np.ndarray
    eta: float


def semi_infinite_profiles(sigma_a: np.ndarray, sigma_s_prime: np.ndarray, eta: float, pitch_mm: float,
                    window: int) -> np.ndarray:
    """The pixel-averaged profile of a semi-infinite block (:func:`sssfab.optics.semi_infinite_profile`) of each
    pixel's coefficients [..., 3]: profiles [..., n_classes, 3] (mm^-2)."""
    classes = WindowClasses.of(window)
    lead = sigma_a.shape[:-1]
    flat_a, flat_s = sigma_a.reshape(-1, CHANNELS), sigma_s_prime.reshape(-1, CHANNELS)
    out = np.empty((len(flat_a), len(classes.classes), CHANNELS))
    for start in range(0, len(flat_a), PIXELS_PER_CHUNK):
        part = slice(start, start + PIXELS_PER_CHUNK)
        out[part] = pixel_windows(lambda r: optics.semi_infinite_profile(flat_a[part], flat_s[part], r, eta), classes,
                                  pitch_mm)
    return out.reshape(*lead, len(classes.classes), CHANNELS)


def sample_target(name: str, shape: tuple[int, int], pitch_mm: float, window: int, seed: int, table_path,
                  eta: float) -> SampleTarget:
    """The built-in sample ``name`` of ``shape`` pixels of ``pitch_mm``, windows of radius ``window``."""
    if name not in SAMPLES:
        raise ValueError(f"target.sample = {name!r}: expected one of {sorted(SAMPLES)}")
    table = read_preset_table(table_path)
    weights = sample_weights(name, shape, seed)
    sigma_a = np.exp(np.einsum("yxm,mc->yxc", weights, np.log([table[m][0] for m in SAMPLES[name]])))
    sigma_s = np.exp(np.einsum("yxm,mc->yxc", weights, np.log([table[m][1] for m in SAMPLES[name]])))
    profiles = PixelProfiles(semi_infinite_profiles(sigma_a, sigma_s, eta, pitch_mm, window), pitch_mm, window)
    return SampleTarget(name, profiles, sigma_a, sigma_s, eta)
