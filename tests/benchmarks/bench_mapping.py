"""The heterogeneous mapping, factorize to texture: time, diffusion evaluations, Eq. 5 and peak memory.

Run: ``nice -n 10 .venv/bin/python tests/benchmarks/bench_mapping.py [part ...]`` with parts

* ``mapping:N`` (default ``mapping:32``): the built-in marble at N x N pixels of 1 mm on the
  mill of ``config/mill.yaml`` (its three sample materials, calibrated from their measurements;
  130 mm block, 0.3 mm step limit), every stage with the config's settings;
* ``grid``: the graded z grid of the default diffusion settings against finer ones, on the 32 x 32
  marble's initial volume (a 12 x 12 crop: responses of a uniform 0.1 mm grid, 1300 cells, take
  the direct solver too much memory at 32 x 32);
* ``methods:N``: the paper method against ccsaq on the N x N marble on a machine of the mill's
  materials without a step limit (a printer's per-column constraints): the evaluations ccsaq
  needs to reach the paper method's final error;
* ``factorize:N``: the SubEdit factorisation of the N x N marble's windows (130: the paper's block),
  its Eq. 5 against the windows and how far its profiles are from the sample's own;
* ``evaluation:N``: one objective and one objective with its gradient of the N x N marble's
  initial volume (130: the paper's block; volumes over ``diffusion.direct_max_columns`` columns
  are probed), initialised from the sample's own profiles (its SubEdit form, not factorised).

Prints figures, the machine, its load average and the memory bandwidth measured in the same run;
asserts nothing.
"""

import dataclasses
import logging
import os
import platform
import resource
import sys
import time

import numpy as np
from sssfab import config, factorize, mapping, samples, texture
from sssfab.calibration import calibrate_materials
from sssfab.diffusion.reference import Boundaries
from sssfab.gamut import build_gamut
from sssfab.settings import RunSettings
from sssfab.volume import Hardware, LayeredVolume

CONFIGS = ["config/config.yaml", "config/mill.yaml"]


def bandwidth_gb_s() -> float:
    """Copy bandwidth of a 256 MB array (GB/s, read plus write), best of three."""
    a = np.ones(2**25)
    b = np.empty_like(a)
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - start)
    return 2 * a.nbytes / best / 1e9


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Mill:
    """The mill job of config/mill.yaml, the target at a chosen size."""

    def __init__(self, size: int):
        cfg = config.load(CONFIGS)
        cfg["target"]["size"] = [size, size]
        self.cfg = cfg
        self.settings = RunSettings.from_config(cfg)
        started = time.perf_counter()
        self.materials, _ = calibrate_materials(self.settings.materials, self.settings.calibration, cfg["eta"])
        self.seconds = {"calibrate": time.perf_counter() - started}
        self.engine = self.settings.diffusion

    def timed(self, stage, make):
        """``make()``, its time kept under ``stage`` and printed as it ends (long runs show where they are)."""
        started = time.perf_counter()
        result = make()
        self.seconds[stage] = time.perf_counter() - started
        print(f"  {stage}: {self.seconds[stage]:.1f} s, load average {os.getloadavg()[0]:.1f}", flush=True)
        return result

    def target(self, factorized: bool = True):
        """The sample's windows and their profiles: factorised, or (``factorized`` False) the sample's own SubEdit
        form, as a profiles atlas gives them."""
        spec = self.settings.target
        sample = self.timed("sample", lambda: samples.sample_target(spec.name, spec.size, spec.pitch_mm, spec.window,
                                                                    self.cfg["seed"], spec.preset_table,
                                                                    self.cfg["eta"]))
        windows = sample.profiles.windows()
        if not factorized:
            return windows, sample.profiles
        profiles = self.timed("factorize", lambda: factorize.factorize(windows))
        return windows, profiles

    def gamut(self, hardware: Hardware):
        return self.timed("gamut", lambda: build_gamut(self.materials, hardware, self.settings.gamut, self.cfg["seed"]))


def part_mapping(size: int) -> None:
    mill = Mill(size)
    s = mill.settings
    target, profiles = mill.target()
    gamut = mill.gamut(s.hardware)
    initial = mill.timed("initialize", lambda: mapping.initialize(profiles, gamut, s.homogeneous))
    optimized = mill.timed("optimize", lambda: mapping.optimize_volume(mill.engine, initial.volume, mill.materials,
                                                                       target, s.hardware, s.mapping))
    textured = mill.timed("texture", lambda: texture.texture_volume(mill.engine, optimized.volume, mill.materials,
                                                                    target, s.hardware, s.texture, s.mapping))
    heterogeneous = sum(mill.seconds[k] for k in ("factorize", "initialize", "optimize", "texture"))
    print(f"mapping {size} x {size} (W = {target.window}, {s.mapping.method}, sequence "
          f"{' / '.join(initial.sequence or ())}):")
    print("  time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in mill.seconds.items())
          + f"; factorize to texture {heterogeneous:.0f} s")
    result = optimized.result
    print(f"  Eq. 5: initial {result.history[0]['relative_error']:.4f}, optimised (z grid) "
          f"{optimized.relative_error:.4f}, with the film {textured.record['relative_error_with_film']:.4f}")
    print(f"  diffusion evaluations: optimize {result.evaluations}, texture {textured.record['evaluations']}")
    print(f"  peak RSS {peak_mb():.0f} MB")


def part_grid() -> None:
    mill = Mill(32)
    target, profiles = mill.target()
    initial = mapping.initialize(profiles, mill.gamut(mill.settings.hardware), mill.settings.homogeneous)
    crop = slice(10, 22)
    volume = LayeredVolume(initial.volume.material_names, initial.volume.materials[crop, crop],
                           initial.volume.boundaries[crop, crop], initial.volume.voxel_mm)
    window = np.zeros((12, 12) + target.windows.shape[2:])
    basis = mapping.materials_of(volume, mill.materials)
    reference = None
    print("z grid (12 x 12 crop of the 32 x 32 marble's initial volume, 130 mm): cells, seconds, Eq. 5 against "
          "the finest, total reflectance against the finest")
    for growth in (1.0, 1.05, 1.15, 1.3, 1.5):
        engine = dataclasses.replace(mill.engine, simulation_z_growth=growth)
        started = time.perf_counter()
        problem = engine.depth_objective(volume, basis, window, Boundaries(eta=basis[0].eta))
        responses = problem.responses(volume.boundaries)
        seconds = time.perf_counter() - started
        if reference is None:
            reference = responses
        error = np.sum((responses - reference) ** 2) / np.sum(reference**2)
        totals = responses.sum(axis=(0, 1, 2, 3)) / reference.sum(axis=(0, 1, 2, 3)) - 1.0
        print(f"  growth {growth}: {problem.grid.shape[0]} cells, {seconds:.1f} s, Eq. 5 {error:.2e}, totals "
              + " / ".join(f"{100 * t:+.2f}%" for t in totals))


def part_methods(size: int) -> None:
    mill = Mill(size)
    s = mill.settings
    printer = Hardware(**{**s.hardware.to_config(), "kind": "printer", "max_boundary_step_mm": None})
    target, profiles = mill.target()
    # the mill's one material sequence (the printer's own initialisation would pick one per column)
    initial = mapping.initialize(profiles, mill.gamut(s.hardware), s.homogeneous).volume
    basis = mapping.materials_of(initial, mill.materials)
    runs = {}
    for method, budget in (("paper", 60), ("ccsaq", 60)):
        settings = dataclasses.replace(s.mapping, method=method, max_iterations=1000, max_evaluations=budget,
                                       tolerance=1e-9)
        problem = mill.engine.depth_objective(initial, basis, target.windows, Boundaries(eta=basis[0].eta))
        started = time.perf_counter()
        runs[method] = (mapping.optimize(problem, initial.boundaries, printer, settings), time.perf_counter() - started)
    paper, ccsaq = runs["paper"][0], runs["ccsaq"][0]
    goal = paper.history[-1]["relative_error"]
    reached = next((entry["evaluations"] for entry in ccsaq.history if entry["relative_error"] <= goal), None)
    print(f"methods on the {size} x {size} marble (mill materials, no step limit), Eq. 5 from "
          f"{paper.history[0]['relative_error']:.4f}:")
    for method, (result, seconds) in runs.items():
        print(f"  {method}: Eq. 5 {result.history[-1]['relative_error']:.4f} after {result.evaluations} "
              f"({len(result.history) - 1} iterations, {seconds:.0f} s; {result.stopped})")
    print(f"  ccsaq reaches the paper method's final error after {reached} of the paper method's "
          f"{sum(paper.evaluations.values())} evaluations" if reached else "  ccsaq does not reach it")


def part_factorize(size: int) -> None:
    mill = Mill(size)
    target, truth = mill.target(factorized=False)
    profiles = mill.timed("factorize", lambda: factorize.factorize(target))
    difference = np.sqrt(np.sum((profiles.values - truth.values) ** 2) / np.sum(truth.values**2))
    print(f"factorize {size} x {size} (W = {target.window}, {len(profiles.classes.classes)} classes): "
          f"{mill.seconds['factorize']:.1f} s; Eq. 5 of the factored form {target.relative_error(profiles.windows()):.3g}, "
          f"profiles' relative L2 from the sample's own {difference:.3g}; peak RSS {peak_mb():.0f} MB")


def part_evaluation(size: int) -> None:
    mill = Mill(size)
    target, profiles = mill.target(factorized=False)
    gamut = mill.gamut(mill.settings.hardware)
    initial = mill.timed("initialize", lambda: mapping.initialize(profiles, gamut, mill.settings.homogeneous)).volume
    basis = mapping.materials_of(initial, mill.materials)
    problem = mill.engine.depth_objective(initial, basis, target.windows, Boundaries(eta=basis[0].eta))
    started = time.perf_counter()
    problem.value(initial.boundaries)
    value_s = time.perf_counter() - started
    started = time.perf_counter()
    problem.value_and_gradient(initial.boundaries)
    gradient_s = time.perf_counter() - started
    solver = "direct" if problem.direct else f"probed, spacing {problem.spacing}"
    print(f"evaluation {size} x {size} ({problem.grid.shape[0]} z cells, W = {problem.window}, {solver}): objective "
          f"{value_s:.1f} s, objective and gradient {gradient_s:.1f} s; target windows "
          f"{target.windows.nbytes / 2**20:.0f} MB; peak RSS {peak_mb():.0f} MB; before it (s): "
          + ", ".join(f"{stage} {seconds:.0f}" for stage, seconds in mill.seconds.items()))


PARTS = {"mapping": part_mapping, "grid": part_grid, "methods": part_methods, "factorize": part_factorize,
         "evaluation": part_evaluation}


def main(parts: list[str]) -> None:
    logging.basicConfig(level=logging.WARNING)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f}, memory bandwidth {bandwidth_gb_s():.1f} GB/s (numpy copy)")
    for part in parts or ["mapping:32"]:
        name, _, size = part.partition(":")
        PARTS[name](*([int(size)] if size else []))
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main(sys.argv[1:])
