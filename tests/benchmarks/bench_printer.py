"""Time and peak memory of a printer job for a heterogeneous 6-layer volume.

Run: ``nice -n 10 .venv/bin/python tests/benchmarks/bench_printer.py [columns] [--native]`` (default
1000: the paper's 100 x 100 x 30 mm volume at 0.1 mm voxels; ``--native``: slices at a PolyJet printer's
own 0.027 mm layers and 600 x 300 dpi instead of the voxels' 0.1 mm). Prints figures; asserts nothing.
The volume alternates support and resin from the top (so it needs the resin cap); its
five inner boundaries vary smoothly over the surface and are quantised to the 0.1 mm z grid,
every layer at least one step thick.
"""

import logging
import os
import platform
import resource
import sys
import tempfile
import time

import numpy as np
from sssfab.fab.printer import PrinterParams, write_printer_job
from sssfab.volume import LayeredVolume

VOXEL_MM = 0.1
THICKNESS_MM = 30.0
N_LAYERS = 6
PARAMS = PrinterParams(slice_mm=0.1, pixel_mm=0.1, cap_mm=0.3)
NATIVE = PrinterParams(slice_mm=0.027, pixel_mm=(25.4 / 600, 25.4 / 300), cap_mm=0.3)


def smooth_volume(columns: int) -> LayeredVolume:
    """Alternating support/resin layers whose thicknesses vary as products of sines over the surface."""
    y, x = np.mgrid[0:columns, 0:columns] / columns
    steps = int(round(THICKNESS_MM / VOXEL_MM))
    weights = np.stack([1.0 + 0.6 * np.sin(2 * np.pi * (1.3 * x + 0.7 * y + 0.21 * l))
                        * np.cos(2 * np.pi * (0.9 * y - 0.4 * x + 0.13 * l)) for l in range(N_LAYERS)], axis=-1)
    cumulative = np.cumsum(weights, axis=-1) / weights.sum(axis=-1, keepdims=True) * steps
    boundaries = np.zeros((columns, columns, N_LAYERS + 1))
    boundaries[..., 1:] = np.rint(cumulative)
    for l in range(1, N_LAYERS):  # at least one step per layer
        boundaries[..., l] = np.clip(boundaries[..., l], boundaries[..., l - 1] + 1, steps - (N_LAYERS - l))
    boundaries[..., -1] = steps
    materials = np.broadcast_to(np.arange(N_LAYERS) % 2, (columns, columns, N_LAYERS)).astype(np.int16)
    return LayeredVolume(("support", "resin"), materials.copy(), boundaries * VOXEL_MM, (VOXEL_MM,) * 3)


def main(columns: int, params: PrinterParams) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    volume = smooth_volume(columns)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with tempfile.TemporaryDirectory() as out_dir:
        start = time.perf_counter()
        report = write_printer_job(volume, "resin", params, out_dir)
        slice_mb = sum(entry.stat().st_size for entry in os.scandir(os.path.join(out_dir, "slices"))) / 2**20
        elapsed = time.perf_counter() - start
        sizes = {name: os.path.getsize(os.path.join(out_dir, name)) / 2**20
                 for name in ("job.3mf", "resin.stl", "support.stl")}
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print(f"volume: {columns} x {columns} columns x {N_LAYERS} layers, {THICKNESS_MM:g} mm at {VOXEL_MM:g} mm voxels")
    print(f"total: {elapsed:.1f} s; peak RSS {report['peak_memory_mb']:.0f} MB (before the job: {before:.0f} MB)")
    print("stages (s): " + ", ".join(f"{k} {v:.1f}" for k, v in report["timings_s"].items()))
    for name, entry in report["checks"]["materials"].items():
        print(f"{name}: {entry['triangles']} triangles, {entry['vertices']} vertices, "
              f"{entry['mesh_volume_mm3']:.3f} mm^3 (voxels {entry['voxel_volume_mm3']:.3f})")
    checks = report["checks"]
    print(f"partition error {checks['partition_relative_error']:.2e}, overlap {checks['overlap_mm3']}, "
          f"slices match voxels: {checks['slices_match_voxels']}, passed: {checks['passed']}")
    slices = report["slices"]
    print(f"slices: {slices['count']} of {slices['width_px']} x {slices['height_px']} px, {slices['slice_mm']:g} mm, "
          f"{slices['dpi'][0]:g} x {slices['dpi'][1]:g} dpi, {slice_mb:.0f} MB; cap {report['cap']}")
    print(f"load average: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print("files (MB): " + ", ".join(f"{k} {v:.0f}" for k, v in sizes.items()))


if __name__ == "__main__":
    arguments = [a for a in sys.argv[1:] if a != "--native"]
    main(int(arguments[0]) if arguments else 1000, NATIVE if "--native" in sys.argv[1:] else PARAMS)
