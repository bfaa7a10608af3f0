"""Make tests/data/mc_random_stacks.npz: Monte Carlo reference of randomly drawn layered stacks.

Run from the repository root (about 25 minutes on 2 CPU cores, PoCL OpenCL)::

    PYTHONPATH=workflow/scripts nice .venv/bin/python tests/data/make_mc_random_stacks.py

Options: ``--photons N`` (least photons per channel and stack, default 350000), ``--batches B``
(default 4), ``--seed S`` (Monte Carlo seed, default 20270101), ``--output PATH``, ``--only NAME``
(repeatable), ``--quick`` (20000 photons, writes nothing unless --output is given), ``--draws``
(print the drawn stacks and exit).

The simulation is that of make_mc_layered.py (its ``simulate_stack``: eta = 1.5, isotropic
scattering, air above, black index-matched backing, pencil beam, cyclic lateral boundaries; B
batches with seeds s*1000 + k, s = S + the stack's index), on other stacks and wider bins.

The draw: ``numpy.random.default_rng(DRAW_SEED)``, DRAW_SEED = 20261220, stacks in this order:

* ``random_00`` .. ``random_10``: 2 to 6 layers (2, 3, 4, 5, 6 twice in a shuffled order, then one
  more drawn uniformly);
* ``absorbing_top``: 2 to 4 mm of albedo 0.90 to 0.94 over a white core (albedo 0.995 to 0.999,
  sigma_s' 3.3 to 3.7 mm^-1, 20 to 40 mm);
* ``thin_layers``: a 0.3 to 0.5 mm top, three layers of 0.1 to 0.3 mm, a 1 to 3 mm last layer;
* ``translucent_base``: two layers over 20 to 40 mm of sigma_s' 0.9 to 1.0 mm^-1, albedo 0.9977
  to 0.9983.

A layer's channels are a base value times per-channel factors in [1 - w, 1 + w], w = 0.15 (less
where the range is narrower than that allows), the base drawn so that every channel stays in the
range: sigma_s' uniform in [0.9, 3.7] mm^-1, 1 - albedo log-uniform in [0.001, 0.1] (reduced
albedo sigma_s' / (sigma_a + sigma_s') in [0.9, 0.999]; sigma_a = sigma_s' (1 - albedo) / albedo)
unless a stack above says otherwise. Thickness (mm) uniform: top layer [0.3, 4], inner layers
[0.1, 4], last layer finite [1, 10] or thick [20, 40] (probability 1/2 each).

Thicknesses are rounded to multiples of a grid g: the finest of 0.05, 0.1, 0.25, 0.5 mm for which
(lateral period / g)^2 x depth / g stays within VOXEL_BUDGET = 5e7 voxels, keeping each thickness
in its range (g = 0.25 mm here, 0.1 mm for ``thin_layers``; the voxel, the largest edge dividing
every thickness, is 0.1 to 1 mm). The lateral period is the smallest multiple of 10 mm, at least
100 and at most 200, at which the far field of a dipole, (1 + s x) exp(-s x) / x^3, at the nearest
periodic image (distance period - r_w) is below 1e-3 of its value at r_w = min(40, 3 / s);
s = sqrt(sigma_tr,min^2 + (pi / (depth + 2 z_b))^2) is the slowest lateral decay of the stack (the
most translucent layer, or the slab's lowest mode; z_b = 2 A / (3 min sigma_t'), A = 3.96 at eta
1.5). Photons per channel: at least N, and at least (1 - R) / (R 0.0019^2) (R: the
adding-doubling total of the stack's darkest channel; a bound of the relative variance), rounded
up to 50000, so that the totals' standard errors stay below 0.2 percent. The run prints, per
stack, the totals next to those of :func:`sssfab.transport.total_reflectance` (adding-doubling):
they differ by 0.13 percent rms, 0.38 at most (random_01, blue: 3.2 standard errors).

Radial bins (mm): 0.1 wide up to 2, 0.25 to 5, 0.5 to 10, 1 to 20, 2 to 40.

Keys of the npz: those of mc_layered_stacks.npz (see make_mc_layered.py) for every stack ``NAME``
in ``stacks``: ``NAME.sigma_a``, ``NAME.sigma_s_prime`` [n_layers, 3] mm^-1, ``NAME.thickness``
[n_layers] mm, ``NAME.eta``, ``NAME.r_edges``, ``NAME.r`` (mm), ``NAME.R``, ``NAME.R_stderr``,
``NAME.R_stderr_batch`` [n_bins, 3] mm^-2 (annulus means per unit entering power),
``NAME.R_total``, ``NAME.R_total_stderr``, ``NAME.R_total_stderr_batch``, ``NAME.T_total``,
``NAME.T_total_stderr``, ``NAME.absorbed`` [3], ``NAME.n_photons``, ``NAME.n_batches``,
``NAME.seed``, ``NAME.voxel_mm``, ``NAME.lateral_mm``, ``NAME.description``; ``stacks``,
``software``; and ``draw_seed`` (DRAW_SEED) and ``ranges`` (the draw's ranges, in words).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from sssfab import transport

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_mc_layered as layered  # noqa: E402  (the shared simulation, report and output)

DRAW_SEED = 20261220
ETA = layered.ETA
R_EDGES = np.unique(np.round(np.concatenate([layered.R_EDGES, np.arange(20.0, 40.001, 2.0)]), 10))

SIGMA_S_MM = (0.9, 3.7)  # sigma_s' (mm^-1)
ONE_MINUS_ALBEDO = (0.001, 0.1)  # reduced albedo 0.9 .. 0.999, drawn log-uniform in 1 - albedo
CHANNEL_SPREAD = 0.15  # per-channel factors in [1 - w, 1 + w]
TOP_MM, INNER_MM, FINITE_LAST_MM, THICK_LAST_MM = (0.3, 4.0), (0.1, 4.0), (1.0, 10.0), (20.0, 40.0)
GRIDS_MM = (0.05, 0.1, 0.25, 0.5)
VOXEL_BUDGET = 5e7
LATERAL_MM = (100.0, 200.0)
IMAGE_TOLERANCE = 1e-3
TOTAL_REL_STDERR = 0.0019
PHOTON_STEP = 50_000
RANGES = (
    "default_rng(draw_seed); random_00..10: 2-6 layers; per layer a base value times per-channel factors in "
    "[1-w, 1+w], w = 0.15 or less, every channel in range: sigma_s' uniform in [0.9, 3.7] mm^-1, 1 - albedo "
    "log-uniform in [0.001, 0.1] (albedo sigma_s'/(sigma_a+sigma_s') in [0.9, 0.999]); thickness uniform: top "
    "[0.3, 4] mm, inner [0.1, 4] mm, last [1, 10] or [20, 40] mm (1/2 each); absorbing_top: 2-4 mm of albedo "
    "0.90-0.94 over 20-40 mm of albedo 0.995-0.999, sigma_s' 3.3-3.7; thin_layers: top 0.3-0.5 mm, 3 layers "
    "of 0.1-0.3 mm, last 1-3 mm; translucent_base: 2 layers over 20-40 mm of sigma_s' 0.9-1.0, albedo "
    "0.9977-0.9983; thicknesses multiples of a grid of 0.05, 0.1, 0.25 or 0.5 mm (the finest within 5e7 voxels)"
)


def channels(rng, low, high, log=False) -> np.ndarray:
    """[3] values in [low, high]: a base value times per-channel factors in [1 - w, 1 + w]."""
    spread = min(CHANNEL_SPREAD, (high - low) / (high + low))
    lo, hi = low / (1.0 - spread), high / (1.0 + spread)
    base = math.exp(rng.uniform(math.log(lo), math.log(hi))) if log else rng.uniform(lo, hi)
    return np.clip(base * rng.uniform(1.0 - spread, 1.0 + spread, 3), low, high)  # clip: round-off only


def material(rng, sigma_s=SIGMA_S_MM, one_minus_albedo=ONE_MINUS_ALBEDO) -> tuple[np.ndarray, np.ndarray]:
    """One layer's sigma_s' and sigma_a [3] (mm^-1)."""
    s = channels(rng, *sigma_s)
    q = channels(rng, *one_minus_albedo, log=True)
    return s, s * q / (1.0 - q)


def draw() -> dict:
    """name: (description, [(raw thickness mm, (low, high) mm, sigma_s' [3], sigma_a [3]), ...] top first)."""
    rng = np.random.default_rng(DRAW_SEED)
    counts = np.concatenate([rng.permutation(np.tile(np.arange(2, 7), 2)), rng.integers(2, 7, 1)])
    stacks = {}
    for i, n_layers in enumerate(counts):
        layers = []
        for k in range(n_layers):
            if k == 0:
                limits = TOP_MM
            elif k < n_layers - 1:
                limits = INNER_MM
            else:
                limits = THICK_LAST_MM if rng.uniform() < 0.5 else FINITE_LAST_MM
            layers.append((rng.uniform(*limits), limits, *material(rng)))
        stacks[f"random_{i:02d}"] = (f"random draw, {n_layers} layers", layers)
    stacks["absorbing_top"] = ("absorbing top (albedo 0.90-0.94, 2-4 mm) over a thick white core", [
        (rng.uniform(2.0, 4.0), (2.0, 4.0), *material(rng, one_minus_albedo=(0.06, 0.10))),
        (rng.uniform(*THICK_LAST_MM), THICK_LAST_MM, *material(rng, (3.3, 3.7), (0.001, 0.005))),
    ])
    stacks["thin_layers"] = ("thin layers: 0.3-0.5 mm top, three of 0.1-0.3 mm, 1-3 mm last", [
        (rng.uniform(0.3, 0.5), (0.3, 0.5), *material(rng)),
        *[(rng.uniform(0.1, 0.3), (0.1, 0.3), *material(rng)) for _ in range(3)],
        (rng.uniform(1.0, 3.0), (1.0, 3.0), *material(rng)),
    ])
    stacks["translucent_base"] = ("two layers over a thick translucent base (sigma_s' ~0.95, albedo ~0.998)", [
        (rng.uniform(*TOP_MM), TOP_MM, *material(rng)),
        (rng.uniform(*INNER_MM), INNER_MM, *material(rng)),
        (rng.uniform(*THICK_LAST_MM), THICK_LAST_MM, *material(rng, (0.9, 1.0), (0.0017, 0.0023))),
    ])
    return stacks


def lateral_period(sigma_a, sigma_s, depth) -> float:
    """Lateral period (mm) at which the nearest periodic image adds below IMAGE_TOLERANCE (module doc)."""
    sigma_t = sigma_a + sigma_s
    f_dr = -1.440 / ETA**2 + 0.710 / ETA + 0.668 + 0.0636 * ETA
    z_b = 2.0 * (1.0 + f_dr) / (1.0 - f_dr) / (3.0 * sigma_t.min())
    s = math.hypot(float(np.sqrt(3.0 * sigma_a * sigma_t).min()), math.pi / (depth + 2.0 * z_b))
    r_w = min(R_EDGES[-1], 3.0 / s)

    def far(x):
        return (1.0 + s * x) * math.exp(-s * x) / x**3

    period = LATERAL_MM[0]
    while far(period - r_w) > IMAGE_TOLERANCE * far(r_w) and period < LATERAL_MM[1]:
        period += 10.0
    return period


def rounded(raw, limits, grid):
    """Thicknesses rounded to multiples of grid within their limits (mm), or None if one cannot be."""
    result = []
    for t, (low, high) in zip(raw, limits):
        k_low, k_high = math.ceil(low / grid - 1e-9), math.floor(high / grid + 1e-9)
        if k_low > k_high:
            return None
        result.append(round(min(max(round(t / grid), k_low), k_high) * grid, 10))
    return result


def prepare(stacks: dict, min_photons: int, n_batches: int) -> dict:
    """name: (description, layers [(thickness, sigma_s', sigma_a)], lateral_mm, grid_mm, voxels, photons, R_ad)."""
    prepared = {}
    for name, (description, drawn) in stacks.items():
        sigma_s = np.array([layer[2] for layer in drawn])
        sigma_a = np.array([layer[3] for layer in drawn])
        raw, limits = [layer[0] for layer in drawn], [layer[1] for layer in drawn]
        for grid in GRIDS_MM:
            thickness = rounded(raw, limits, grid)
            if thickness is None:
                continue
            lateral = lateral_period(sigma_a, sigma_s, sum(thickness))
            voxels = round(lateral / grid) ** 2 * round(sum(thickness) / grid)
            if voxels <= VOXEL_BUDGET:
                break
        else:
            raise RuntimeError(f"{name}: no thickness grid within {VOXEL_BUDGET:.0e} voxels")
        total = transport.total_reflectance(sigma_a, sigma_s, np.array(thickness), eta=ETA)
        # the standard error of a total R is at most sqrt((1 - R) / (R n)) relative (weights 0 or 1)
        darkest = float(total.min())
        needed = (1.0 - darkest) / (darkest * TOTAL_REL_STDERR**2)
        photons = max(min_photons, math.ceil(needed / PHOTON_STEP) * PHOTON_STEP)
        photons += -photons % n_batches
        layers = [(t, tuple(s), tuple(a)) for t, s, a in zip(thickness, sigma_s, sigma_a)]
        prepared[name] = (description, layers, lateral, grid, voxels, photons, total)
    return prepared


def show(name, description, layers, lateral, grid, voxels, photons, total) -> None:
    print(f"{name}: {description}; lateral {lateral:.0f} mm, grid {grid} mm ({voxels:.2e} voxels), "
          f"{photons} photons/channel")
    for thickness, sigma_s, sigma_a in layers:
        albedo = np.array(sigma_s) / (np.array(sigma_s) + np.array(sigma_a))
        print(f"  {thickness:6.2f} mm  sigma_s' {np.array2string(np.array(sigma_s), precision=3)}  "
              f"sigma_a {np.array2string(np.array(sigma_a), precision=5)}  albedo "
              f"{np.array2string(albedo, precision=4)}")
    print(f"  adding-doubling R_total {np.array2string(total, precision=5)}")


def main(argv=None) -> None:
    stacks = draw()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--photons", type=int, default=350_000)
    parser.add_argument("--batches", type=int, default=4)
    parser.add_argument("--seed", type=int, default=20270101)
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--only", action="append", default=None, choices=list(stacks))
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--draws", action="store_true")
    args = parser.parse_args(argv)
    quick_photons = 20_000 if args.quick else None
    output = args.output or (None if args.quick or args.draws else Path(__file__).with_name("mc_random_stacks.npz"))
    prepared = prepare(stacks, args.photons, args.batches)
    names = args.only or list(stacks)
    if args.draws:
        for name in names:
            show(name, *prepared[name])
        return
    data = {"stacks": np.array(names), "draw_seed": np.int64(DRAW_SEED), "ranges": np.array(RANGES)}
    start = time.perf_counter()
    worst = 0.0
    for name in names:
        description, layers, lateral, grid, voxels, photons, total = prepared[name]
        show(name, description, layers, lateral, grid, voxels, photons, total)
        began = time.perf_counter()
        result = layered.simulate_stack(layers, quick_photons or photons, args.batches,
                                        args.seed + list(stacks).index(name), r_edges=R_EDGES, lateral_mm=lateral)
        layered.report(name, result)
        difference = result["R_total"] / total - 1.0
        worst = max(worst, float(np.abs(difference).max()))
        fmt = {"float_kind": lambda x: f"{x:.5f}"}
        print(f"  R_total MC {np.array2string(result['R_total'], formatter=fmt)} +- "
              f"{np.array2string(result['R_total_stderr'], formatter=fmt)}, adding-doubling "
              f"{np.array2string(total, formatter=fmt)}: MC/AD - 1 "
              f"{np.array2string(difference, formatter={'float_kind': lambda x: f'{x:+.4f}'})} = "
              f"{np.array2string((result['R_total'] - total) / result['R_total_stderr'], precision=1)} stderr "
              f"({time.perf_counter() - began:.0f} s)")
        sys.stdout.flush()
        data[f"{name}.description"] = np.array(description)
        data.update({f"{name}.{key}": value for key, value in result.items() if not key.startswith("_")})
    data["software"] = layered.software()
    print(f"total {time.perf_counter() - start:.0f} s; largest |MC/adding-doubling - 1| {worst:.4f}")
    if output is not None:
        layered.save(data, output)


if __name__ == "__main__":
    main()
