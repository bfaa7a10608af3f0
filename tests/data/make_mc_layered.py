"""Make tests/data/mc_layered_stacks.npz: Monte Carlo reference profiles of layered stacks.

Run from the repository root (a few minutes on 2 CPU cores, PoCL OpenCL)::

    PYTHONPATH=workflow/scripts .venv/bin/python tests/data/make_mc_layered.py

Options: ``--photons N`` (per channel and stack, default 500000), ``--batches B`` (independent
seeds the photons are split into, default 4), ``--seed S`` (default 20261212), ``--output PATH``,
``--only NAME`` (repeatable; others are skipped), ``--quick`` (20000 photons, to try it out; writes
nothing unless --output is given).

What it makes. For each stack below, :func:`sssfab.montecarlo.simulate_layered_reflectance`
(isotropic scattering, all layers eta = 1.5, air above, black index-matched backing below,
normally incident pencil beam, laterally infinite) is run ``B`` times with seeds s*1000 + k
(k = 0 .. B-1, s = S + the stack's index in the list below) for ``N / B`` photons each; the stored
values are the means over the batches.
Their standard errors come from the spread of the independent photons (the wrapper's per-photon
estimate: launched photons are independent and each leaves at most once, so this is the batch
estimate with batches of one photon, and smooth); the estimate from the spread of the B batch
means is stored too (``*_stderr_batch``, noisier) and the two are printed side by side.

Keys of the npz, for every stack ``NAME`` (listed in ``stacks``):

* ``NAME.sigma_a``, ``NAME.sigma_s_prime``: [n_layers, 3] mm^-1, top first (R, G, B);
* ``NAME.thickness``: [n_layers] mm; ``NAME.eta``: 1.5;
* ``NAME.r_edges``: [n_bins + 1] mm; ``NAME.r``: [n_bins] bin midpoints (mm);
* ``NAME.R``: [n_bins, 3] mm^-2, the reflected power per unit area AVERAGED OVER EACH ANNULUS
  per unit power entering the medium (the entry Fresnel loss excluded); compare a model
  averaged over the same annuli (near r = 0 the profile is steep);
* ``NAME.R_stderr``: [n_bins, 3] its standard error (``NAME.R_stderr_batch``: from the batches);
* ``NAME.R_total``, ``NAME.R_total_stderr`` (and ``NAME.R_total_stderr_batch``): [3], fraction of
  the entering power leaving the top (all radii);
* ``NAME.T_total``, ``NAME.T_total_stderr``: [3] fraction lost into the backing;
  ``NAME.absorbed``: [3] fraction absorbed (MCX's energy field; R + T + absorbed = 1);
* ``NAME.n_photons`` (per channel, all batches), ``NAME.n_batches``, ``NAME.seed`` (s),
  ``NAME.voxel_mm``, ``NAME.lateral_mm`` (period of the cyclic lateral boundaries),
  ``NAME.description``;
* ``stacks``: the names; ``software``: the pmcxcl version and OpenCL device.

The stacks (sigma_s' ; sigma_a per channel, mm^-1; thickness, top first) are plausible fabrication
substrates with the three channels a little different:

* ``two_layer_a``: 1.5 mm of (1.9, 2.0, 2.1 ; 0.018, 0.020, 0.024) over 5 mm of
  (0.75, 0.80, 0.85 ; 0.004, 0.005, 0.007);
* ``two_layer_b``: 1 mm of (0.45, 0.50, 0.55 ; 0.0020, 0.0025, 0.0030) over 10 mm of
  (2.9, 3.0, 3.1 ; 0.008, 0.010, 0.013);
* ``three_layer_a``: 1 mm (1.9, 2.0, 2.1 ; 0.018, 0.020, 0.025) / 2 mm (0.95, 1.00, 1.05 ;
  0.004, 0.005, 0.006) / 20 mm (3.8, 4.0, 4.2 ; 0.25, 0.30, 0.35);
* ``three_layer_b``: 2 mm (0.75, 0.80, 0.85 ; 0.008, 0.010, 0.013) / 1 mm (2.9, 3.0, 3.1 ;
  0.040, 0.050, 0.065) / 8 mm (1.45, 1.50, 1.55 ; 0.0025, 0.0030, 0.0040);
* ``thick_homogeneous``: 64 mm of (1.0, 2.0, 3.0 ; 0.01, 0.01, 0.01), semi-infinite in effect,
  for the dipole check (its total is printed next to Jensen et al.'s dipole total);
* ``thin_homogeneous``: 2 mm of (1.4, 1.5, 1.6 ; 0.008, 0.010, 0.012).

Radial bins: 0.1 mm wide up to 2 mm, 0.25 mm to 5 mm, 0.5 mm to 10 mm, 1 mm to 20 mm.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from sssfab import montecarlo, opencl_runtime

ETA = 1.5
R_EDGES = np.unique(np.round(np.concatenate([
    np.arange(0.0, 2.0, 0.1), np.arange(2.0, 5.0, 0.25), np.arange(5.0, 10.0, 0.5), np.arange(10.0, 20.001, 1.0),
]), 10))

# name: (description, [(thickness mm, sigma_s' [3], sigma_a [3]), ...] top first)
STACKS = {
    "two_layer_a": ("2 layers: 1.5 mm scattering skin over 5 mm of a more translucent substrate", [
        (1.5, (1.9, 2.0, 2.1), (0.018, 0.020, 0.024)),
        (5.0, (0.75, 0.80, 0.85), (0.004, 0.005, 0.007)),
    ]),
    "two_layer_b": ("2 layers: 1 mm clear film over 10 mm of a white substrate", [
        (1.0, (0.45, 0.50, 0.55), (0.0020, 0.0025, 0.0030)),
        (10.0, (2.9, 3.0, 3.1), (0.008, 0.010, 0.013)),
    ]),
    "three_layer_a": ("3 layers: scattering skin / translucent / dark absorbing base", [
        (1.0, (1.9, 2.0, 2.1), (0.018, 0.020, 0.025)),
        (2.0, (0.95, 1.00, 1.05), (0.004, 0.005, 0.006)),
        (20.0, (3.8, 4.0, 4.2), (0.25, 0.30, 0.35)),
    ]),
    "three_layer_b": ("3 layers: translucent / thin absorbing white / clear base", [
        (2.0, (0.75, 0.80, 0.85), (0.008, 0.010, 0.013)),
        (1.0, (2.9, 3.0, 3.1), (0.040, 0.050, 0.065)),
        (8.0, (1.45, 1.50, 1.55), (0.0025, 0.0030, 0.0040)),
    ]),
    "thick_homogeneous": ("1 layer, 64 mm deep: semi-infinite in effect (dipole check)", [
        (64.0, (1.0, 2.0, 3.0), (0.01, 0.01, 0.01)),
    ]),
    "thin_homogeneous": ("1 layer, 2 mm thin slab on the black backing", [
        (2.0, (1.4, 1.5, 1.6), (0.008, 0.010, 0.012)),
    ]),
}


def dipole_total(sigma_a, sigma_s_prime, eta):
    """Jensen et al. (2001) total diffuse reflectance of the dipole (for the printed check)."""
    albedo = sigma_s_prime / (sigma_a + sigma_s_prime)
    f_dr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    a = (1.0 + f_dr) / (1.0 - f_dr)
    root = np.sqrt(3.0 * (1.0 - albedo))
    return 0.5 * albedo * (1.0 + np.exp(-4.0 / 3.0 * a * root)) * np.exp(-root)


def simulate_stack(layers, n_photons: int, n_batches: int, seed: int, r_edges=R_EDGES, lateral_mm=None) -> dict:
    """Run one stack [(thickness mm, sigma_s' [3], sigma_a [3]), ...] in batches; the npz fields of it.

    ``lateral_mm``: period of the cyclic lateral boundaries (mm); None: the simulation's default.
    Fields starting with ``_`` are for printing only.
    """
    r_edges = np.asarray(r_edges, dtype=float)
    thickness = np.array([layer[0] for layer in layers], dtype=float)
    sigma_s = np.array([layer[1] for layer in layers], dtype=float)
    sigma_a = np.array([layer[2] for layer in layers], dtype=float)
    per_batch = n_photons // n_batches
    runs = []
    for k in range(n_batches):
        runs.append(montecarlo.simulate_layered_reflectance(sigma_a, sigma_s, thickness, r_edges, eta=ETA,
                                                          n_photons=per_batch, seed=seed * 1000 + k,
                                                          lateral_mm=lateral_mm, energy_check=True,
                                                          return_details=True))
    profiles = np.stack([run[0] for run in runs])
    totals = np.stack([run[1] for run in runs])
    transmitted = np.stack([run[2]["T_total"] for run in runs])
    absorbed = np.stack([run[2]["absorbed"] for run in runs])

    def stderr(values):
        return values.std(axis=0, ddof=1) / np.sqrt(n_batches)

    first = runs[0][2]
    return {
        "sigma_a": sigma_a, "sigma_s_prime": sigma_s, "thickness": thickness, "eta": np.float64(ETA),
        "r_edges": r_edges, "r": 0.5 * (r_edges[1:] + r_edges[:-1]),
        "R": profiles.mean(axis=0),
        "R_stderr": np.sqrt(np.mean([run[2]["R_stderr"] ** 2 for run in runs], axis=0) / n_batches),
        "R_stderr_batch": stderr(profiles),
        "R_total": totals.mean(axis=0),
        "R_total_stderr": np.sqrt(np.mean([run[2]["R_total_stderr"] ** 2 for run in runs], axis=0) / n_batches),
        "R_total_stderr_batch": stderr(totals),
        "T_total": transmitted.mean(axis=0), "T_total_stderr": stderr(transmitted),
        "absorbed": absorbed.mean(axis=0),
        "n_photons": np.int64(per_batch * n_batches), "n_batches": np.int64(n_batches), "seed": np.int64(seed),
        "voxel_mm": np.float64(first["voxel_mm"]), "lateral_mm": np.float64(first["lateral_mm"]),
        "_runtime_s": float(sum(run[2]["runtime_s"].sum() for run in runs)),
    }


def report(name: str, result: dict) -> None:
    R, err, err_batch = result["R"], result["R_stderr"], result["R_stderr_batch"]
    sigma_a, sigma_s = result["sigma_a"], result["sigma_s_prime"]
    sigma_tr = np.sqrt(3.0 * sigma_a * (sigma_a + sigma_s))
    fmt = {"float_kind": lambda x: f"{x:.5f}"}
    efmt = {"float_kind": lambda x: f"{x:.1e}"}
    print(f"{name}: {result['n_photons']} photons/channel in {result['n_batches']} batches, "
          f"voxel {result['voxel_mm']} mm, MCX {result['_runtime_s']:.0f} s")
    print(f"  R_total   {np.array2string(result['R_total'], formatter=fmt)}  rel. error "
          f"{np.array2string(result['R_total_stderr'] / result['R_total'], formatter=efmt)} "
          f"(batches: {np.array2string(result['R_total_stderr_batch'] / result['R_total'], formatter=efmt)})")
    balance = result["R_total"] + result["T_total"] + result["absorbed"]
    print(f"  T_total   {np.array2string(result['T_total'], formatter=efmt)}  absorbed "
          f"{np.array2string(result['absorbed'], formatter=fmt)}  R+T+A-1 "
          f"{np.array2string(balance - 1, formatter=efmt)}")
    if len(result["thickness"]) == 1 and result["thickness"][0] >= 50:
        dipole = dipole_total(sigma_a[0], sigma_s[0], ETA)
        print(f"  dipole    {np.array2string(dipole, formatter=fmt)}  MC/dipole - 1 "
              f"{np.array2string(result['R_total'] / dipole - 1, formatter={'float_kind': lambda x: f'{x:+.4f}'})}")
    r = result["r"]
    for c, channel in enumerate("RGB"):
        # 3 / sigma_tr of the top layer (or of the slab), within the binned range
        reach = min(3.0 / sigma_tr[0, c], r[-1])
        window = (r >= 0.5) & (r <= reach) & (R[:, c] > 0)
        relative = err[window, c] / R[window, c]
        ratio = err_batch[window, c] / err[window, c]
        print(f"  {channel}: profile rel. error in [0.5, {reach:.1f}] mm: median {np.median(relative):.3f} max "
              f"{relative.max():.3f} at r = {r[window][np.argmax(relative)]:.2f} mm; batch/photon error ratio "
              f"median {np.median(ratio):.2f}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--photons", type=int, default=500_000)
    parser.add_argument("--batches", type=int, default=4)
    parser.add_argument("--seed", type=int, default=20261212)
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--only", action="append", default=None, choices=sorted(STACKS))
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.photons = 20_000
    output = args.output or (None if args.quick else Path(__file__).with_name("mc_layered_stacks.npz"))
    names = args.only or list(STACKS)
    data = {"stacks": np.array(names)}
    start = time.perf_counter()
    for name in names:
        description, layers = STACKS[name]
        result = simulate_stack(layers, args.photons, args.batches, args.seed + list(STACKS).index(name))
        report(name, result)
        sys.stdout.flush()
        data[f"{name}.description"] = np.array(description)
        data.update({f"{name}.{key}": value for key, value in result.items() if not key.startswith("_")})
    data["software"] = software()
    print(f"total {time.perf_counter() - start:.0f} s")
    if output is not None:
        save(data, output)


def software() -> np.ndarray:
    """The ``software`` entry: pmcxcl version and OpenCL device."""
    pmcxcl = opencl_runtime.load_pmcxcl()
    with opencl_runtime.captured_output():  # both print MCX's banner
        version, devices = pmcxcl.version(), pmcxcl.gpuinfo()
    return np.array(f"pmcxcl {version} on {devices[0]['name']}; sssfab.montecarlo, "
                    f"MAX_PHOTONS_PER_RUN={montecarlo.MAX_PHOTONS_PER_RUN}")


def save(data: dict, output: Path) -> None:
    """Write the npz through a temporary file (no half-written reference on interruption)."""
    temporary = output.with_name(output.name + ".tmp.npz")
    np.savez_compressed(temporary, **data)
    temporary.replace(output)
    print(f"wrote {output} ({output.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
