"""Speed of the gamut stage: build the gamuts of the shipped machines and map a 130 x 130 target field.

Run: ``.venv/bin/python tests/benchmarks/bench_gamut.py`` (prints figures, the load average and the
memory bandwidth measured in the same run; asserts nothing).
The basis materials are the sample's ground truth (config/samples/measurements/README.md),
so the figures do not depend on the calibration. Targets: semi-infinite materials whose
coefficients vary over a 130 x 130 grid between those of the basis materials, as the
per-pixel profiles of a heterogeneous target would.
"""

import math
import os
import platform
import resource
import time

import numpy as np
from bench_mapping import bandwidth_gb_s
from sssfab import gamut, optics
from sssfab.material import Material
from sssfab.volume import Hardware

MILL = [
    Material("white", [0.010, 0.012, 0.015], [3.0, 3.1, 3.2]),
    Material("translucent", [0.004, 0.006, 0.008], [0.9, 1.0, 1.1]),
    Material("red", [0.015, 0.05, 0.07], [1.8, 1.5, 1.4]),
]
PRINTER = [
    Material("resin", [0.010, 0.014, 0.020], [1.2, 1.3, 1.4]),
    Material("support", [0.006, 0.008, 0.010], [3.5, 3.6, 3.7]),
]
SETTINGS = gamut.GamutSettings.from_config({"cluster_tolerance": 0.01, "max_clusters": 2000, "n_k": 64})
MACHINES = {
    "mill": (MILL, {"name": "mill", "kind": "mill", "n_layers": 3, "min_layer_mm": 1.0,
                    "voxel_mm": [1.0, 1.0, 0.1], "volume_mm": [130.0, 130.0, 130.0]}),
    "printer": (PRINTER, {"name": "printer", "kind": "printer", "n_layers": 6, "min_layer_mm": 0.1,
                          "voxel_mm": [0.1, 0.1, 0.1], "volume_mm": [100.0, 100.0, 30.0]}),
}


def brute_force_count(hardware: Hardware, n_materials: int) -> int:
    """Number of valid layouts: compositions of the thickness times material sequences."""
    n, m = hardware.total_steps, hardware.min_steps
    total = 0
    for layers in range(1, hardware.n_layers + 1):
        free = n - layers * m
        if free < 0:
            break
        total += math.comb(free + layers - 1, layers - 1) * n_materials * (n_materials - 1) ** (layers - 1)
    return total


def target_field(materials, size=130, seed=0):
    """Embedded-ready coefficients [size*size, 3] blending the basis materials smoothly (mm^-1)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    weights = np.stack([np.sin(2 * np.pi * (f * x + g * y) + p) + 1.2 for f, g, p in rng.uniform(0.5, 3, (len(materials), 3))])
    weights /= weights.sum(axis=0)
    sigma_a = np.einsum("mij,mc->ijc", weights, np.array([m.sigma_a for m in materials]))
    sigma_s = np.einsum("mij,mc->ijc", weights, np.array([m.sigma_s_prime for m in materials]))
    return sigma_a.reshape(-1, 3), sigma_s.reshape(-1, 3)


def main():
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f}, memory bandwidth {bandwidth_gb_s():.1f} GB/s (numpy copy)")
    for name, (materials, section) in MACHINES.items():
        start = time.perf_counter()
        g = gamut.build_gamut(materials, Hardware.from_config(section), SETTINGS, seed=0)
        build = time.perf_counter() - start
        computed = g.counts["slab_spectra"] + g.counts["group_spectra"] + g.counts["final_spectra"]
        brute = brute_force_count(g.hardware, len(materials))
        print(f"{name}: gamut built in {build:.1f} s; {len(g.final_centres)} final clusters over "
              f"{len(g.final_layouts)} realised layouts")
        print(f"{name}: profile computations {computed:,} ({g.counts}) against {brute:,} layouts by brute force")
        sigma_a, sigma_s = target_field(materials)
        spectra = g.space.embed(optics.slab_responses(sigma_a, sigma_s, np.inf, g.space.k, g.eta, air_facing=True).r_beam)
        start = time.perf_counter()
        _, errors = g.query(spectra, n_probe=4, n_starts=3)
        mapping = time.perf_counter() - start
        print(f"{name}: mapped {len(spectra)} target profiles in {mapping:.1f} s "
              f"(median Eq. 5 error {np.median(errors):.2e}, 90th percentile {np.percentile(errors, 90):.2e}); "
              f"the refinement computed {g.counts['refine_spectra']:,} layout spectra")
    print(f"peak memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
          f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
