"""Time and peak memory of a mill job for a heterogeneous 3-layer 130 x 130 volume: split, cad, package.

Run: ``nice -n 10 .venv/bin/python tests/benchmarks/bench_mill.py [columns]`` (default 130:
the paper's 130 mm block at 1 mm columns, 0.1 mm z steps). Prints figures; asserts nothing.
The volume is the mill sample's three materials (white over translucent over red); its two
inner boundaries vary smoothly over the surface (1.5 to 3.5 mm and 7 to 9 mm deep) with 5
percent of the columns stepped by 1 mm, quantised to the 0.1 mm z grid, so that the middle
layer's pieces can be cut apart by a plane. The settings are
the defaults of ``fabrication.mill`` (2 mm ball finisher), with two worker processes.

``BEFORE`` holds the programs of the same volume and settings from commit b9fa168, before the
finishing ran one raster along x spaced for ``finishing_scallop_mm`` with lines along y only where
those leave more (a raster along x and one along y, lines 0.2 mm apart, then): lines, bytes and
estimated minutes per piece, measured by planning and writing each program (``toolpath.plan`` and
``gcode.program_text``) at that commit; the run prints its own beside them.
"""

import logging
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from sssfab import io
from sssfab.fab import cad, package, split
from sssfab.fab.mill import MillSettings
from sssfab.material import Material
from sssfab.volume import Hardware, LayeredVolume

#: Per piece at b9fa168: (lines, bytes, minutes) of its program (module docstring).
BEFORE = {
    "layer0": (886566, 15133817, 413.8),
    "layer1-upper": (883338, 15078487, 403.5),
    "layer1-lower": (883329, 15032514, 411.9),
    "layer2": (886083, 16821507, 419.7),
}

MATERIALS = [
    Material("white", [0.010, 0.012, 0.015], [3.0, 3.1, 3.2]),
    Material("translucent", [0.004, 0.006, 0.008], [0.9, 1.0, 1.1]),
    Material("red", [0.015, 0.05, 0.07], [1.8, 1.5, 1.4]),
]


def heterogeneous_volume(columns: int, seed: int = 0) -> LayeredVolume:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:columns, 0:columns] / columns
    wave = np.sin(2 * np.pi * (1.1 * x + 0.3 * y)) * np.cos(2 * np.pi * 0.8 * y)
    first = np.round((2.5 + 1.0 * wave + (rng.random((columns, columns)) < 0.05)) * 10) / 10
    second = np.round((8.0 + 1.0 * np.sin(2 * np.pi * 1.7 * x) - (rng.random((columns, columns)) < 0.05)) * 10) / 10
    boundaries = np.stack([np.zeros_like(first), first, second, np.full_like(first, 130.0)], axis=-1)
    materials = np.broadcast_to(np.arange(3, dtype=np.int16), (columns, columns, 3)).copy()
    return LayeredVolume(tuple(m.name for m in MATERIALS), materials, boundaries, (1.0, 1.0, 0.1))


def main(columns: int) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", stream=sys.stdout)
    mill = MillSettings.from_config({})  # the schema's defaults
    volume = heterogeneous_volume(columns)
    hardware = Hardware("mill", "mill", 3, 1.0, (1.0, 1.0, 0.1), (float(columns), float(columns), 130.0))
    timings = {}
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        start = time.perf_counter()
        pieces, as_made, report = split.split_volume(volume, hardware.min_layer_mm, mill.split)
        as_made.save(work / "volume.npz")
        timings["split"] = time.perf_counter() - start
        mark = time.perf_counter()
        cad_report = cad.make_job_files(mill, volume, pieces, work / "files", workers=2)
        timings["cad"] = time.perf_counter() - mark
        mark = time.perf_counter()
        io.write_json(work / "cad.json", cad_report)
        package.package_job(hardware, mill, MATERIALS, cad_report, work / "files", work / "volume.npz", pieces, None,
                            "0" * 12, work / "job.zip", work / "manifest.json", work / "setup.html")
        timings["package"] = time.perf_counter() - mark
        total = time.perf_counter() - start
        archive_mb = (work / "job.zip").stat().st_size / 2**20
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f} at the end")
    print(f"volume: {columns} x {columns} columns x 3 layers, 130 mm thick; pieces: "
          + ", ".join(f"{p.name} ({p.flat} flat)" for p in pieces))
    for entry in report["boundaries"]:
        print(f"boundary {entry['boundary']}: interference {entry['raw_interference_mm']:.3f} -> "
              f"{entry['interference_mm']:.4f} mm, max shift {entry['max_shift_mm']:.3f} mm")
    totals = np.zeros((2, 3))
    for piece in cad_report["pieces"]:
        v, program = piece["verification"], piece["program"]
        now = (program["lines"], program["bytes"], program["minutes"])
        before = BEFORE.get(piece["name"]) if columns == 130 else None
        print(f"{piece['name']}: {now[0]} lines, {now[1] / 1e6:.1f} MB, {now[2]:.0f} min milling ("
              + ", ".join(f"{op['operation']} {op['minutes']:.0f}" for op in program["operations"]) + ")"
              + (f"; before {before[0]} lines, {before[1] / 1e6:.1f} MB, {before[2]:.0f} min" if before else "")
              + f"; overcut {v['overcut_mm']:.4f} mm, undercut max {v['undercut_mm']['max']:.3f} mm, "
              f"p99 {v['undercut_mm']['p99']:.4f} mm, made in {piece['seconds']:.1f} s")
        if before:
            totals += np.array([now, before])
    if totals[1, 2] > 0:
        print(f"job: {totals[0, 0]:.0f} lines, {totals[0, 1] / 1e6:.0f} MB, {totals[0, 2] / 60:.1f} h milling; before "
              f"{totals[1, 0]:.0f} lines, {totals[1, 1] / 1e6:.0f} MB, {totals[1, 2] / 60:.1f} h "
              f"({totals[0, 2] / totals[1, 2]:.0%} of the time)")
    print("time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()) + f", total {total:.1f}")
    own, workers = (resource.getrusage(who).ru_maxrss / 1024 for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    print(f"archive {archive_mb:.0f} MB; peak RSS of this process {own:.0f} MB, of the workers {workers:.0f} MB")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 130)
