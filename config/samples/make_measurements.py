"""Make the sample spot measurements of the basis materials: config/samples/measurements/<name>.exr.

Run from the repository root (a few minutes on 2 CPU cores)::

    PYTHONPATH=workflow/scripts .venv/bin/python config/samples/make_measurements.py

Options: ``--photons N`` (per channel, default 300000), ``--seed S`` (default 2026),
``--only NAME`` (repeatable), ``--output DIR`` (default config/samples/measurements).

Ground truth (illustrative values, not measurements; all eta = 1.5, isotropic scattering so
sigma_s = sigma_s'), in mm^-1, R G B:

============  ===================  ======================  ========  ==========
material      sigma_s'             sigma_a                 pitch mm  set
============  ===================  ======================  ========  ==========
white         3.0, 3.1, 3.2        0.010, 0.012, 0.015     0.25      mill
translucent   0.9, 1.0, 1.1        0.004, 0.006, 0.008     0.50      mill
red           1.8, 1.5, 1.4        0.015, 0.05, 0.07       0.25      mill
resin         1.2, 1.3, 1.4        0.010, 0.014, 0.020     0.30      printer
support       3.5, 3.6, 3.7        0.006, 0.008, 0.010     0.25      printer
============  ===================  ======================  ========  ==========

Each image is 128 x 128 pixels; the pitch is chosen so that the half-width (64 pixels) reaches
about 3 / sigma_tr of the most translucent channel (sigma_tr = sqrt(3 sigma_a (sigma_a + sigma_s'))).

How each image is made.

1. Light transport: :func:`sssfab.montecarlo.simulate_spot_image`, Monte Carlo (pmcxcl) of a
   normally incident pencil beam into the centre of a 100 x 100 x 64 mm block of the material
   (laterally infinite, black below, air above), ``N`` photons per channel; the result is the
   exitance per pixel per unit power entering the block (mm^-2). Its relative Monte Carlo noise
   is about 1 / sqrt(photons leaving through the pixel).
2. Illumination: times the power entering the sample in each channel, ``POWER`` below
   (arbitrary units; R, G, B = 1.0, 0.8, 1.2). The laser power incident on the surface would be
   this divided by the Fresnel transmittance at normal incidence, 1 - ((eta-1)/(eta+1))^2 = 0.96.
3. Camera: a linear sensor with full well ``FULL_WELL`` = 20000 electrons and Gaussian read noise
   ``READ_NOISE`` = 3 electrons rms, the same quantum efficiency in every channel, records an HDR
   bracket of exposures ``EXPOSURES`` = 1, 4, 16, ..., 4096 (relative times). The shortest
   exposure puts the brightest pixel of the image (over the channels) at ``PEAK_FILL`` = 0.8 of
   the full well. In each exposure a pixel holds Poisson(mean electrons) + Normal(0, READ_NOISE)
   electrons; values at or above the full well are saturated. The HDR merge keeps, per pixel and
   channel, the longest unsaturated exposure and divides by its time: shot noise is then at most
   about 1/sqrt(FULL_WELL / 4) = 1.4 % where the long exposures saturate, and grows in the far tail
   once even the longest exposure is below the full well. The background (dark level) is
   subtracted, which leaves zero-mean read noise; negative values are clipped to 0.
   numpy's default_rng seeded from (S, material index) draws the noise; the Monte Carlo seed is
   S * 100 + material index. The same command gives the same files.

File format (written by :func:`sssfab.io.write_spot_measurement`, read by
:func:`sssfab.io.read_spot_measurement`):

* single-part scanline OpenEXR, ZIP compression, 128 x 128 pixels, three FLOAT (32-bit)
  channels named ``R``, ``G``, ``B``; row 0 is the top of the image, pixel (row i, column j)
  is centred on (x = j, y = i) pixels;
* pixel values: exitance of the sample around the spot, background subtracted, in power units
  per mm^2 (the image divided by the entering power of its channel is R(r) in mm^-2 per unit
  power entering the sample); the spot is at the image centre, x = y = 63.5 pixels (the corner
  shared by the four central pixels);
* header attributes: ``pitch_mm`` (float, mm per pixel on the sample), ``power_r``, ``power_g``,
  ``power_b`` (float: power ENTERING the sample per channel, in the image's power units, i.e.
  image units x mm^2), ``eta`` (float, refractive index), ``material`` (string, the name).
  EXR float attributes are single precision.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from sssfab import io, montecarlo

ETA = 1.5
SIZE_PX = 128
POWER = np.array([1.0, 0.8, 1.2])
FULL_WELL = 20_000.0
READ_NOISE = 3.0
PEAK_FILL = 0.8
EXPOSURES = 4.0 ** np.arange(7)  # 1 .. 4096

# name: (sigma_s' [3], sigma_a [3], pitch_mm, set)
MATERIALS = {
    "white": ((3.0, 3.1, 3.2), (0.010, 0.012, 0.015), 0.25, "mill"),
    "translucent": ((0.9, 1.0, 1.1), (0.004, 0.006, 0.008), 0.50, "mill"),
    "red": ((1.8, 1.5, 1.4), (0.015, 0.05, 0.07), 0.25, "mill"),
    "resin": ((1.2, 1.3, 1.4), (0.010, 0.014, 0.020), 0.30, "printer"),
    "support": ((3.5, 3.6, 3.7), (0.006, 0.008, 0.010), 0.25, "printer"),
}


def camera(exitance: np.ndarray, pitch_mm: float, rng: np.random.Generator) -> np.ndarray:
    """HDR-bracketed noisy capture of an exitance image [H, W, 3] (power / mm^2), same units back."""
    signal = exitance * pitch_mm**2  # power per pixel
    electrons_per_power = PEAK_FILL * FULL_WELL / signal.max()  # at the shortest exposure
    merged = np.full(signal.shape, np.nan)
    for exposure in EXPOSURES[::-1]:  # longest first: keep the first unsaturated one
        mean = signal * electrons_per_power * exposure
        counts = rng.poisson(mean) + rng.normal(0.0, READ_NOISE, size=mean.shape)
        usable = np.isnan(merged) & (counts < FULL_WELL)
        merged[usable] = counts[usable] / (electrons_per_power * exposure)
    if np.any(np.isnan(merged)):
        raise RuntimeError("a pixel saturates even the shortest exposure; lower PEAK_FILL")
    return np.clip(merged, 0.0, None) / pitch_mm**2


def make(name: str, index: int, n_photons: int, seed: int, output: Path) -> Path:
    sigma_s, sigma_a, pitch_mm, _ = MATERIALS[name]
    start = time.perf_counter()
    exitance = montecarlo.simulate_spot_image(np.array(sigma_a), np.array(sigma_s), ETA, pitch_mm, SIZE_PX,
                                            n_photons=n_photons, seed=seed * 100 + index)
    rng = np.random.default_rng([seed, index])
    image = camera(exitance * POWER, pitch_mm, rng)
    path = output / f"{name}.exr"
    io.write_spot_measurement(path, image, pitch_mm=pitch_mm, power=POWER, eta=ETA, name=name)
    sigma_tr = np.sqrt(3.0 * np.array(sigma_a) * (np.array(sigma_a) + np.array(sigma_s)))
    print(f"{name}: {n_photons} photons/channel, {time.perf_counter() - start:.0f} s, pitch {pitch_mm} mm, "
          f"half-width {SIZE_PX / 2 * pitch_mm:.1f} mm vs 3/sigma_tr {np.array2string(3 / sigma_tr, precision=1)} mm, "
          f"{path.stat().st_size / 1024:.0f} KiB", flush=True)
    return path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--photons", type=int, default=300_000)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--only", action="append", default=None, choices=sorted(MATERIALS))
    parser.add_argument("--output", type=Path, default=Path(__file__).parent / "measurements")
    args = parser.parse_args(argv)
    args.output.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for name in args.only or list(MATERIALS):
        make(name, list(MATERIALS).index(name), args.photons, args.seed, args.output)
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
