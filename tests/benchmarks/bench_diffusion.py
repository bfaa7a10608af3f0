"""Speed of diffusion at the mill's grid: memory bandwidth, stencil throughput, and one probed forward
evaluation and one gradient of a 130 x 130 x 60 volume (1 x 1 x 0.1 mm voxels).

Run: ``nice -n 10 .venv/bin/python tests/benchmarks/bench_diffusion.py [--quick] [--sets reference translucent]
[--workers N] [--steps forward opencl-forward gradient channel-gradient] [--no-opencl] [--z-mm Z] [--z-accuracy Z ...]``
(prints figures; asserts nothing). ``--quick``, a smoke test of a minute: 40 x 40 columns of 0.3 mm cells in
z, windows for 1e-2, the reference set unless ``--sets`` names others. A simulation grid Z over the same
volume is "HZ" (equal cells, mm) or "TOP:GROWTH:MAX" (graded, :meth:`sssfab.diffusion.engine.Engine.z_cells`):
``--z-mm`` for the timings, ``--z-accuracy 0.05 0.1 0.2 0.05:1.15:0.3``: what each grid costs, as Eq. 5
against the first (no timings).
Channels of equal coefficients (both sets are grey) share their forward solves, and for the gradient with
respect to the boundary depths (what an optimiser needs) also their adjoint solves (tied channels).

The volume has three layers whose thicknesses vary smoothly across it (1 to 2 mm, 2 to 3 mm, the rest of
6 mm), of one of two material sets (sigma_s' / sigma_a in mm^-1, top first, the same in every channel):
reference 2 / 0.02, 1 / 0.005, 4 / 0.3 and translucent 0.5 / 0.002, 0.3 / 0.001, 1 / 0.05. The window
holds all but 1e-3 of every light's energy (:func:`sssfab.diffusion.probing.volume_window`); the forward evaluation is
:func:`sssfab.diffusion.probing.responses` (all lights, all channels), the gradient
:func:`sssfab.diffusion.probing.objective_and_gradient` against the forward responses perturbed by 5 %: tied and
chained to the depths (:func:`sssfab.volume.boundary_gradient`), or per channel.
Peak memory: the resident peak during each step (sampled), and that of the whole process.
"""

import argparse
import os
import platform
import resource
import threading
import time

import numpy as np
from sssfab.diffusion import probing
from sssfab.diffusion import reference as diffusion
from sssfab.diffusion.engine import Engine
from sssfab.material import Material
from sssfab.volume import LayeredVolume, boundary_gradient

THICKNESS_MM = 6.0
VOXEL_MM = (1.0, 1.0, 0.1)
SETS = {
    "reference": ((2.0, 0.02), (1.0, 0.005), (4.0, 0.3)),
    "translucent": ((0.5, 0.002), (0.3, 0.001), (1.0, 0.05)),
}
TRIAD_ELEMENTS = 2**26  # 512 MB per array: three of them are far beyond the caches
TRIAD_BYTES = 5 * 8  # per element: c * s reads c and writes a, then a + b reads a and b and writes a


def bandwidth(elements: int, repeats: int = 5) -> float:
    """Memory bandwidth (1e9 bytes/s) of a numpy triad a = b + s c, best of ``repeats``."""
    b = np.random.default_rng(0).random(elements)
    c = np.random.default_rng(1).random(elements)
    a = np.empty_like(b)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        np.multiply(c, 3.0, out=a)
        np.add(a, b, out=a)
        best = min(best, time.perf_counter() - start)
    return TRIAD_BYTES * elements / best / 1e9


def layered_volume(columns: int, layers) -> tuple:
    """The benchmark's LayeredVolume with ``layers`` (sigma_s', sigma_a), and its materials."""
    materials = [Material(f"layer {i}", [a] * 3, [s] * 3) for i, (s, a) in enumerate(layers)]
    y, x = (np.mgrid[0:columns, 0:columns] + 0.5) / columns
    first = 1.5 + 0.5 * np.sin(2 * np.pi * x) * np.cos(np.pi * y)
    second = first + 2.5 + 0.5 * np.cos(2 * np.pi * (x + 0.5 * y))
    boundaries = np.stack([np.zeros_like(x), first, second, np.full_like(x, THICKNESS_MM)], axis=-1)
    index = np.broadcast_to(np.arange(3, dtype=np.int16), (columns, columns, 3)).copy()
    return LayeredVolume(tuple(m.name for m in materials), index, boundaries, VOXEL_MM), materials


def z_engine(spec: str) -> Engine:
    """The engine whose simulation grid ``spec`` names: "HZ" (mm, equal cells) or "TOP:GROWTH:MAX" (graded)."""
    values = [float(part) for part in spec.split(":")]
    if len(values) == 1:
        return Engine(simulation_z_mm=values[0])
    top, growth, largest = values
    return Engine(simulation_z_mm=top, simulation_z_growth=growth, simulation_z_max_mm=largest)


def volume(columns: int, layers, z: str = str(VOXEL_MM[2])) -> tuple:
    """kappa, sigma_a [nz, n, n, 3] and the grid of the benchmark volume with ``layers`` (sigma_s', sigma_a)
    on the simulation grid ``z`` (:func:`z_engine`)."""
    return z_engine(z).voxelise(*layered_volume(columns, layers))


def resident_mb() -> float:
    """The process's resident memory now (MB; Linux /proc)."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def measured(step):
    """(result, seconds, peak resident MB) of step(): the resident memory sampled every 20 ms by a thread
    (tracemalloc would slow NumPy's many small allocations, and the threads that make them, down)."""
    peak, done = [resident_mb()], threading.Event()

    def sample():
        while not done.wait(0.02):
            peak[0] = max(peak[0], resident_mb())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    start = time.perf_counter()
    try:
        result = step()
    finally:
        seconds = time.perf_counter() - start
        done.set()
        sampler.join()
    return result, seconds, max(peak[0], resident_mb())


def stencil_reference(kappa, sigma_a, grid, memory: float):
    operator = diffusion.Operator(kappa[..., 0], sigma_a[..., 0], grid, diffusion.Boundaries())
    matrix = operator.matrix.tocsr()
    x = np.random.default_rng(2).standard_normal(matrix.shape[0])
    seconds = np.inf
    for _ in range(21):  # the best of 20 after one that warms up, as the triad and the OpenCL stencil
        start = time.perf_counter()
        matrix @ x
        seconds = min(seconds, time.perf_counter() - start)
    moved = matrix.data.nbytes + matrix.indices.nbytes + matrix.indptr.nbytes + 2 * x.nbytes
    rate = moved / seconds / 1e9
    print(f"  reference (scipy CSR matvec, float64): {seconds * 1e3:.1f} ms per apply, {rate:.1f} GB/s "
          f"({rate / memory:.0%} of the triad's), {matrix.shape[0] / seconds / 1e6:.0f} M cells/s")


def stencil_opencl(shape, memory: float):
    try:
        from sssfab.diffusion import opencl as diffusion_cl

        figures = diffusion_cl.stencil_throughput(shape, n_batch=6, repeats=10)
    except Exception as error:  # no OpenCL platform or device: say so and go on
        print(f"  opencl: not measured ({type(error).__name__}: {error})")
        return
    print(f"  opencl ({figures['device']}, {figures['precision']}, a work item per {figures['layout'][:-1]}): "
          f"{figures['seconds_per_apply'] * 1e3:.1f} ms per "
          f"batched apply of 6, {figures['gb_per_s']:.1f} GB/s ({figures['gb_per_s'] / memory:.0%} of the triad's), "
          f"{figures['vector_applies_per_s'] * np.prod(shape) / 1e6:.0f} M cells/s")


def evaluate(name: str, columns: int, z: str, tolerance: float, workers: int, steps: list[str]):
    kappa, sigma_a, grid = volume(columns, SETS[name], z)
    print(f"{name} set, {grid.shape[2]} x {grid.shape[1]} x {grid.shape[0]} cells, {workers} worker(s):", flush=True)
    window, seconds, peak = measured(lambda: probing.volume_window(kappa, sigma_a, grid, tolerance=tolerance))
    spacing = probing.spacing_of(window, window)
    solves = len(probing.channel_groups(kappa, sigma_a)) * len(probing.patterns(grid.shape[1:], spacing))
    print(f"  window W = {window} for {tolerance:g} (spacing {spacing}, {solves} solves per evaluation): "
          f"{seconds:.1f} s, resident peak {peak:.0f} MB", flush=True)
    options = dict(spacing=spacing, tolerance=tolerance, workers=workers)
    side = 2 * window + 1
    if "forward" in steps:
        local, seconds, peak = measured(lambda: probing.responses(kappa, sigma_a, grid, window, **options))
        print(f"  forward (responses [{', '.join(map(str, local.shape))}]): {seconds:.1f} s, resident peak {peak:.0f} MB "
              f"({seconds / solves * 1e3:.0f} ms per solve)", flush=True)
    if "opencl-forward" in steps:
        opencl_forward(kappa, sigma_a, grid, window, spacing, tolerance, local if "forward" in steps else None)
    if "forward" in steps:
        local *= 1.0 + 0.05 * np.random.default_rng(3).standard_normal(local.shape)
    else:  # the gradient's cost does not depend on the target's values
        local = np.zeros(grid.shape[1:] + (side, side, diffusion.CHANNELS))
    if "gradient" in steps:
        layered, materials = layered_volume(columns, SETS[name])

        def depth_gradient():
            value, d_kappa, d_sigma = probing.objective_and_gradient(kappa, sigma_a, grid, local, tied=True,
                                                                     **options)
            groups = probing.channel_groups(kappa, sigma_a)
            return value, boundary_gradient(layered, materials, grid.hz, d_kappa, d_sigma, groups)

        (objective, gradient), seconds, peak = measured(depth_gradient)
        print(f"  depth gradient, channels tied (E = {objective:.3e}, |dE/dh| = {np.linalg.norm(gradient):.3e}): "
              f"{seconds:.1f} s, resident peak {peak:.0f} MB ({seconds / solves * 1e3:.0f} ms per pair of solves)", flush=True)
    if "channel-gradient" in steps:
        (objective, d_kappa, _), seconds, peak = measured(
            lambda: probing.objective_and_gradient(kappa, sigma_a, grid, local, **options))
        print(f"  gradient per channel (E = {objective:.3e}, |dE/dkappa| = {np.linalg.norm(d_kappa):.3e}): "
              f"{seconds:.1f} s, resident peak {peak:.0f} MB ({seconds / solves * 1e3:.0f} ms per forward and 3 adjoint solves)",
              flush=True)


def opencl_forward(kappa, sigma_a, grid, window: int, spacing: int, tolerance: float, reference):
    """The probed forward evaluation by the OpenCL solver (multigrid-preconditioned, solved to the reference
    probing's accuracy), and how far it is from the reference's ``reference`` responses (if given)."""
    try:
        from sssfab.diffusion import opencl as diffusion_cl

        solver = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, tolerance=probing.SOLVE_FRACTION * tolerance)
    except Exception as error:  # no OpenCL platform or device: say so and go on
        print(f"  opencl forward: not measured ({type(error).__name__}: {error})")
        return
    local, seconds, peak = measured(lambda: solver.responses(window, spacing))
    against = ""
    if reference is not None:
        largest = np.max(np.abs(local - reference)) / np.max(reference)
        against = f", largest difference from the reference's {largest:.1e} of its largest entry"
    print(f"  opencl forward ({solver.compute.device.name}, {solver.compute.precision}): {seconds:.1f} s, "
          f"resident peak {peak:.0f} MB{against}", flush=True)


def z_accuracy(name: str, columns: int, grids: list[str]):
    """Eq. 5 error of the responses on the simulation grids ``grids`` (:func:`z_engine`) against the first:
    16 lights on a 4 x 4 lattice of the benchmark volume at ``columns`` x ``columns``, every light's whole
    response."""
    lights = np.array([(y * columns + x) for y in range(columns // 8, columns, columns // 4)
                       for x in range(columns // 8, columns, columns // 4)])
    reference = None
    for z in grids:
        kappa, sigma_a, grid = volume(columns, SETS[name], z)
        start = time.perf_counter()
        out = np.zeros((columns * columns, len(lights), diffusion.CHANNELS))
        for c in probing.channel_groups(kappa, sigma_a):
            operator = diffusion.Operator(kappa[..., c[0]], sigma_a[..., c[0]], grid, diffusion.Boundaries())
            sources = diffusion.column_sources(operator.kappa, operator.sigma_a, grid, operator.boundaries)
            emergent = diffusion._emergent(sources, operator.solve(diffusion.lights_rhs(sources, lights), 1e-8))
            out[..., c] = emergent[..., None]
        seconds = time.perf_counter() - start
        reference = out if reference is None else reference
        error = np.sum((out - reference) ** 2, axis=0) / np.sum(reference**2, axis=0)
        total = np.sum(out, axis=0) / np.sum(reference, axis=0) - 1.0
        print(f"  {name} set, z grid {z} ({grid.shape[0]} cells deep): Eq. 5 against {grids[0]} "
              f"mean {error.mean():.2e}, max {error.max():.2e}; totals {total.min():+.2%} to {total.max():+.2%}; "
              f"{seconds:.1f} s for {len(lights)} lights", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="40 x 40 columns, 0.3 mm in z, windows for 1e-2")
    parser.add_argument("--sets", nargs="+", choices=sorted(SETS), help="default: both, or reference if --quick")
    parser.add_argument("--workers", type=int, default=1, help="threads solving patterns at once")
    parser.add_argument("--steps", nargs="+", choices=("forward", "opencl-forward", "gradient", "channel-gradient"),
                        default=["forward", "gradient"],
                        help="opencl-forward: the forward evaluation by the OpenCL solver; gradient: with respect to "
                             "the boundary depths, the grey channels tied (one adjoint "
                             "solve per pattern); channel-gradient: dE/dkappa, dE/dsigma_a per channel (three); "
                             "a gradient alone takes a zero target")
    parser.add_argument("--no-opencl", action="store_true", help="skip the OpenCL stencil throughput")
    parser.add_argument("--z-mm", metavar="HZ | TOP:GROWTH:MAX",
                        help="the simulation grid: cell depth (mm; default 0.1, 0.3 if --quick), or a graded grid's "
                             "top cell, growth and deepest cell")
    parser.add_argument("--z-accuracy", nargs="+", metavar="HZ | TOP:GROWTH:MAX",
                        help="instead of the timings: Eq. 5 of responses on these simulation grids against the first, "
                             "on 40 x 40 columns")
    args = parser.parse_args()
    if args.z_accuracy:
        for name in args.sets or list(SETS):
            z_accuracy(name, 40, args.z_accuracy)
        return
    columns, z, tolerance = (40, "0.3", 1e-2) if args.quick else (130, str(VOXEL_MM[2]), probing.TOLERANCE)
    z = args.z_mm or z
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f} at the start")
    memory = bandwidth(TRIAD_ELEMENTS // (16 if args.quick else 1))
    print(f"memory bandwidth (numpy triad, {TRIAD_BYTES} bytes moved per element): {memory:.1f} GB/s", flush=True)
    kappa, sigma_a, grid = volume(columns, SETS["reference"], z)
    print(f"stencil throughput on {grid.shape[2]} x {grid.shape[1]} x {grid.shape[0]} cells:", flush=True)
    stencil_reference(kappa, sigma_a, grid, memory)
    if not args.no_opencl:
        stencil_opencl(grid.shape, memory)
    for name in args.sets or (["reference"] if args.quick else list(SETS)):
        evaluate(name, columns, z, tolerance, args.workers, args.steps)
    print(f"load average {os.getloadavg()[0]:.1f} at the end; "
          f"resident peak {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6:.0f} MB")


if __name__ == "__main__":
    main()
