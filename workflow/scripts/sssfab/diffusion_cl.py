"""Diffusion responses and their adjoint gradient on an OpenCL device (paper Sec. 4.2, Appendix).

The same discretisation, boundaries, responses and gradient as the float64
reference :mod:`sssfab.diffusion` (its module docstring has the derivations),
with the same public functions :func:`responses` and
:func:`objective_and_gradient`, computed by the kernels of
``kernels/diffusion.cl``:

* the operator M is applied matrix-free (7-point stencil with per-face
  conductances, boundary conductances and sigma_a V on the diagonal) to a batch
  of vectors [n_batch, nz, ny, nx]; a batch holds lights of all 3 channels, each
  right-hand side tagged with its channel;
* every solve is preconditioned conjugate gradients batched over the right-hand
  sides, with the reference's preconditioner (each z column's tridiagonal block
  solved exactly, one work item per right-hand side and column) and its
  stopping rule (|r| < ``diffusion.CG_TOLERANCE`` |b|, per right-hand side;
  converged ones stop updating), so iteration counts match scipy's ``cg``;
* the window gather of the responses, the residuals, the adjoint sources, the
  per-cell accumulation of dE/dkappa and dE/dsigma_a and the per-column source
  and detector terms are kernels too; the column source weights and their
  derivatives come from :func:`sssfab.diffusion.column_sources` (on the host,
  once per solver), and the host only sums the squared residuals (in float64).

Lights are processed in batches sized to a quarter of the device's memory.

Precision. ``precision="double"`` (float64, needs ``cl_khr_fp64``: PoCL's CPU
device and NVIDIA GPUs have it) or ``"single"`` (float32, stopping at
``SINGLE_CG_TOLERANCE``); by default double where the device supports it.

Device selection, first that applies: the ``device`` argument (a
``pyopencl.Device``, a ``pyopencl.Context`` whose first device is used, or
"platform:device" indices such as "0:1"); the environment variable
``SSSFAB_OPENCL_DEVICE`` ("platform:device" indices of
``pyopencl.get_platforms()`` and ``Platform.get_devices()``); ``PYOPENCL_CTX``,
as pyopencl reads it; else the first GPU; else the first CPU device. PoCL's
CPU driver comes with the ``pocl-binary-distribution`` wheel, which pyopencl's
bundled ICD loader finds without vendor files.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from importlib import resources

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from .diffusion import CG_TOLERANCE, CHANNELS, POSITIVE_ABSORPTION, Boundaries, Grid, column_sources
from .optics import boundary_coefficient

LOG = logging.getLogger(__name__)

DEVICE_VARIABLE = "SSSFAB_OPENCL_DEVICE"
SINGLE_CG_TOLERANCE = 1e-6  # relative residual of float32 solves (about where float32 stops improving)
MAX_ITERATIONS = 10_000  # as the reference's cg
CHECK_EVERY = 8  # iterations between reads of the convergence flags
MEMORY_FRACTION = 0.25  # of the device's global memory, for one batch of lights
REDUCTION_LOCAL_SIZE = 256  # largest work-group size of the dot products
REDUCTION_GROUPS = 64  # most work groups per right-hand side in a dot product
LOG_EVERY_S = 5.0


# --------------------------------------------------------------------------- devices


def _platforms() -> list:
    try:
        return cl.get_platforms()
    except cl.Error as error:
        raise RuntimeError(f"no OpenCL platform found ({error}); install pocl-binary-distribution "
                           "or a GPU vendor's OpenCL driver") from error


def _available() -> str:
    return "; ".join(f"{p}:{d} {device.name} ({platform.name})"
                     for p, platform in enumerate(_platforms()) for d, device in enumerate(platform.get_devices()))


def _indexed_device(text: str, name: str) -> cl.Device:
    """The device at "platform:device" indices; ``name`` (the variable or argument) goes in the error."""
    try:
        platform_index, device_index = (int(part) for part in text.split(":"))
        return _platforms()[platform_index].get_devices()[device_index]
    except (ValueError, IndexError) as error:
        raise ValueError(f"{name}={text!r}: expected 'platform:device' indices of an OpenCL device, "
                         f"one of: {_available()}") from error


def opencl_device(device: cl.Device | cl.Context | str | None = None) -> cl.Device:
    """The OpenCL device to use (module docstring, "Device selection")."""
    if isinstance(device, cl.Device):
        return device
    if isinstance(device, cl.Context):
        return device.devices[0]
    if isinstance(device, str):
        return _indexed_device(device, "device")
    if device is not None:
        raise ValueError(f"device must be a pyopencl Device or Context or 'platform:device', got {device!r}")
    if os.environ.get(DEVICE_VARIABLE):
        return _indexed_device(os.environ[DEVICE_VARIABLE], DEVICE_VARIABLE)
    if os.environ.get("PYOPENCL_CTX"):
        return cl.create_some_context(interactive=False).devices[0]
    devices = [d for platform in _platforms() for d in platform.get_devices()]
    for kind in (cl.device_type.GPU, cl.device_type.CPU):
        for candidate in devices:
            if candidate.type & kind:
                return candidate
    raise RuntimeError(f"no OpenCL GPU or CPU device found; available: {_available()}")


def supports_double(device: cl.Device) -> bool:
    """Whether the device has float64 arithmetic (cl_khr_fp64)."""
    return "cl_khr_fp64" in device.extensions.split()


class Compute:
    """A device, its context and queue, and the kernels built for one precision."""

    def __init__(self, device: cl.Device, precision: str):
        self.device, self.precision = device, precision
        self.dtype = np.dtype(np.float64 if precision == "double" else np.float32)
        self.context = cl.Context([device])
        self.queue = cl.CommandQueue(self.context)
        source = (resources.files("sssfab") / "kernels" / "diffusion.cl").read_text()
        program = cl.Program(self.context, source).build(
            options=[f"-DDOUBLE_PRECISION={int(precision == 'double')}"])
        self.kernels = {kernel.function_name: kernel for kernel in program.all_kernels()}
        most = min(self.kernels[name].get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, device)
                   for name in ("dot_partials", "residual_partials"))
        self.reduction_size = 1 << (min(most, REDUCTION_LOCAL_SIZE).bit_length() - 1)

    def real(self, value) -> np.generic:
        return self.dtype.type(value)

    def to_device(self, array: np.ndarray) -> cla.Array:
        return cla.to_device(self.queue, np.ascontiguousarray(array, dtype=self.dtype))

    def integers(self, array) -> cla.Array:
        return cla.to_device(self.queue, np.ascontiguousarray(array, dtype=np.int32))

    def zeros(self, shape) -> cla.Array:
        return cla.zeros(self.queue, shape, self.dtype)

    def run(self, name: str, global_size, *args, local_size=None):
        self.kernels[name](self.queue, tuple(global_size), local_size, *args)


@functools.cache
def _compute(device: cl.Device, precision: str) -> Compute:
    return Compute(device, precision)


def compute_for(device: cl.Device | cl.Context | str | None = None, precision: str | None = None) -> Compute:
    """The (cached) :class:`Compute` of the selected device; precision "double", "single" or None (best)."""
    chosen = opencl_device(device)
    if precision is None:
        precision = "double" if supports_double(chosen) else "single"
    if precision not in ("double", "single"):
        raise ValueError(f"precision must be 'double' or 'single', got {precision!r}")
    if precision == "double" and not supports_double(chosen):
        raise ValueError(f"precision='double' needs cl_khr_fp64, which {chosen.name} lacks; use 'single'")
    return _compute(chosen, precision)


# --------------------------------------------------------------------------- operator and solver


class DiffusionSolver:
    """The operators M of the 3 channels on a device, and batched solves, responses and gradients.

    kappa, sigma_a: [nz, ny, nx, 3] (mm, mm^-1), as :func:`sssfab.diffusion.responses`.
    """

    def __init__(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries = Boundaries(),
                 *, device: cl.Device | cl.Context | str | None = None, precision: str | None = None):
        expected = tuple(grid.shape) + (CHANNELS,)
        if kappa.shape != expected or sigma_a.shape != expected:
            raise ValueError(f"kappa {kappa.shape} and sigma_a {sigma_a.shape} must be [nz, ny, nx, 3] = {expected}")
        if np.any(kappa <= 0) or np.any(sigma_a < 0):
            raise ValueError("kappa must be positive and sigma_a non-negative")
        self.compute = compute_for(device, precision)
        self.grid, self.boundaries = grid, boundaries
        self.n_cells = int(np.prod(grid.shape))
        self.tolerance = CG_TOLERANCE if self.compute.precision == "double" else SINGLE_CG_TOLERANCE
        nz, ny, nx = grid.shape
        hz, hy, hx = grid.spacing
        real = self.compute.real
        self._shape_args = (np.int32(nz), np.int32(ny), np.int32(nx))
        self._boundary_args = (real(boundary_coefficient(boundaries.eta)),
                               real(boundaries.coefficient(boundaries.bottom)),
                               real(boundaries.coefficient(boundaries.sides)))
        self._spacing_args = (real(hz), real(hy), real(hx))
        self.kappa = self.compute.to_device(np.moveaxis(kappa, -1, 0))
        sigma = self.compute.to_device(np.moveaxis(sigma_a, -1, 0))
        self.diagonal, self.cz, self.cy, self.cx, self.factor, self.pivot = (
            self.compute.zeros(CHANNELS * self.n_cells) for _ in range(6))
        self.compute.run("coefficients", (CHANNELS * self.n_cells,), self.kappa.data, sigma.data,
                         self.diagonal.data, self.cz.data, self.cy.data, self.cx.data,
                         *self._shape_args, *self._spacing_args, *self._boundary_args)
        sources = [column_sources(kappa[..., c], sigma_a[..., c], grid, boundaries) for c in range(CHANNELS)]
        self.source, self.source_d_kappa, self.source_d_sigma, self.source_d_depth = (
            self.compute.to_device(np.stack([getattr(channel, field) for channel in sources]))
            for field in ("weights", "d_kappa", "d_sigma_a", "d_depth"))
        self.positive_absorption = bool(np.all(sigma_a > 0))
        self.compute.run("column_factors", (CHANNELS * ny * nx,), self.diagonal.data, self.cz.data,
                         self.factor.data, self.pivot.data, *self._shape_args)

    # ----------------------------------------------------------------- device-side building blocks

    def _apply(self, x: cla.Array, out: cla.Array, channel: cla.Array, active: cla.Array):
        n_batch = channel.size
        self.compute.run("apply_operator", (n_batch * self.n_cells,), x.data, out.data, channel.data, active.data,
                         self.diagonal.data, self.cz.data, self.cy.data, self.cx.data, *self._shape_args,
                         np.int32(n_batch))

    def _precondition(self, r: cla.Array, out: cla.Array, channel: cla.Array, active: cla.Array):
        _, ny, nx = self.grid.shape
        n_batch = channel.size
        self.compute.run("column_solve", (n_batch * ny * nx,), r.data, out.data, channel.data, active.data,
                         self.factor.data, self.pivot.data, self.cz.data, *self._shape_args, np.int32(n_batch))

    def _reduction(self, n_batch: int):
        """(groups per right-hand side, global size, local size) of the dot-product kernels."""
        local = self.compute.reduction_size
        groups = int(min(REDUCTION_GROUPS, max(1, -(-self.n_cells // (16 * local)))))
        return groups, (groups * local, n_batch), (local, 1)

    def _pcg(self, x: cla.Array, r: cla.Array, p: cla.Array, w: cla.Array, channel: cla.Array) -> np.ndarray:
        """Solve M x = b for a batch, b given in r (left holding the residual); p (search direction) and w
        (first M p, then P^-1 r: their lives do not overlap) are work space.

        Returns the iterations of each right-hand side (0 for b = 0, whose x is 0).
        """
        c = self.compute
        n_batch = channel.size
        n = np.int64(self.n_cells)
        batch = np.int32(n_batch)
        groups, reduce_global, reduce_local = self._reduction(n_batch)
        scratch = cl.LocalMemory(c.dtype.itemsize * reduce_local[0])
        partial_a, partial_b = c.zeros(n_batch * groups), c.zeros(n_batch * groups)
        rho, alpha, beta, threshold = (c.zeros(n_batch) for _ in range(4))
        active = cla.zeros(c.queue, n_batch, np.int32) + 1
        iterations = cla.zeros(c.queue, n_batch, np.int32)
        x.fill(0)

        def residual_dots():
            c.run("residual_partials", reduce_global, r.data, w.data, n, active.data, partial_a.data,
                  partial_b.data, scratch, scratch, local_size=reduce_local)

        self._precondition(r, w, channel, active)
        residual_dots()
        c.run("cg_start", (n_batch,), partial_a.data, partial_b.data, np.int32(groups),
              c.real(self.tolerance**2), rho.data, threshold.data, active.data, batch)
        cl.enqueue_copy(c.queue, p.data, w.data)
        start = last_log = time.perf_counter()
        for iteration in range(1, MAX_ITERATIONS + 1):
            self._apply(p, w, channel, active)
            c.run("dot_partials", reduce_global, p.data, w.data, n, active.data, partial_a.data, scratch,
                  local_size=reduce_local)
            c.run("cg_alpha", (n_batch,), partial_a.data, np.int32(groups), rho.data, alpha.data, active.data, batch)
            c.run("cg_update", (n_batch * self.n_cells,), x.data, r.data, p.data, w.data, alpha.data, active.data,
                  n, batch)
            self._precondition(r, w, channel, active)
            residual_dots()
            c.run("cg_beta", (n_batch,), partial_a.data, partial_b.data, np.int32(groups), rho.data, beta.data,
                  threshold.data, active.data, iterations.data, batch)
            c.run("cg_direction", (n_batch * self.n_cells,), p.data, w.data, beta.data, active.data, n, batch)
            if iteration % CHECK_EVERY == 0:
                running = int(np.sum(active.get()))
                if running == 0:
                    break
                now = time.perf_counter()
                if now - last_log >= LOG_EVERY_S:
                    LOG.info("conjugate gradients: iteration %d, %d of %d right-hand sides running after %.0f s",
                             iteration, running, n_batch, now - start)
                    last_log = now
        else:
            running = int(np.sum(active.get()))
            if running:
                raise RuntimeError(f"conjugate gradients did not converge in {MAX_ITERATIONS} iterations for "
                                   f"{running} of {n_batch} right-hand sides")
        return iterations.get()

    def _lights_per_batch(self, vectors: int, n_lights: int) -> int:
        """Lights per channel in one batch when each right-hand side needs ``vectors`` device vectors."""
        device = self.compute.device
        per_rhs = self.n_cells * self.compute.dtype.itemsize
        by_memory = int(MEMORY_FRACTION * device.global_mem_size) // (CHANNELS * vectors * per_rhs)
        by_allocation = device.max_mem_alloc_size // (CHANNELS * per_rhs)
        return max(1, min(n_lights, by_memory, by_allocation))

    def _light_batches(self, vectors: int):
        """Per batch: (lights, channel tags, light tags) with the batch's lights of every channel."""
        n_lights = self.grid.shape[1] * self.grid.shape[2]
        size = self._lights_per_batch(vectors, n_lights)
        for start in range(0, n_lights, size):
            lights = np.arange(start, min(start + size, n_lights))
            channel = np.repeat(np.arange(CHANNELS), len(lights))
            yield lights, self.compute.integers(channel), self.compute.integers(np.tile(lights, CHANNELS))

    def _solve_lights(self, channel: cla.Array, light: cla.Array, phi, r, p, w):
        r.fill(0)
        self.compute.run("light_sources", (channel.size,), r.data, channel.data, light.data, self.source.data,
                         np.int64(self.n_cells), np.int32(self.grid.shape[1] * self.grid.shape[2]),
                         np.int32(channel.size))
        return self._pcg(phi, r, p, w, channel)

    def _vectors(self, n_batch: int, count: int):
        return [self.compute.zeros(n_batch * self.n_cells) for _ in range(count)]

    # ----------------------------------------------------------------- host interface

    def apply(self, vectors: np.ndarray, channels: np.ndarray) -> np.ndarray:
        """M x for vectors [n_batch, nz, ny, nx], vector b taken with channel ``channels[b]``'s operator."""
        n_batch = len(vectors)
        x = self.compute.to_device(vectors)
        out = self.compute.zeros(x.shape)
        active = cla.zeros(self.compute.queue, n_batch, np.int32) + 1
        self._apply(x, out, self.compute.integers(channels), active)
        return out.get().astype(np.float64)

    def solve(self, rhs: np.ndarray, channels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """M^-1 b for rhs [n_batch, nz, ny, nx] (channel per vector as :meth:`apply`), and the iterations of each."""
        r = self.compute.to_device(rhs)
        x, p, w = (self.compute.zeros(r.shape) for _ in range(3))
        iterations = self._pcg(x, r, p, w, self.compute.integers(channels))
        return x.get().astype(np.float64), iterations

    def responses(self, window: int) -> np.ndarray:
        """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2), as :func:`sssfab.diffusion.responses`."""
        if window < 0:
            raise ValueError(f"window must be >= 0, got {window}")
        _, ny, nx = self.grid.shape
        side = 2 * window + 1
        out = self.compute.zeros(ny * nx * side * side * CHANNELS)
        progress = _Progress("responses", ny * nx)
        for lights, channel, light in self._light_batches(vectors=4):
            phi, r, p, w = self._vectors(channel.size, 4)
            self._solve_lights(channel, light, phi, r, p, w)
            self.compute.run("gather_responses", (side * side, channel.size), phi.data, out.data, channel.data,
                             light.data, self.source.data, np.int64(self.n_cells), np.int32(ny), np.int32(nx),
                             np.int32(window))
            progress.advance(len(lights))
        return out.get().astype(np.float64).reshape(ny, nx, side, side, CHANNELS)

    def objective_and_gradient(self, target: np.ndarray):
        """E and dE/dkappa, dE/dsigma_a [nz, ny, nx, 3], as :func:`sssfab.diffusion.objective_and_gradient`."""
        nz, ny, nx = self.grid.shape
        side = target.shape[2] if target.ndim == 5 else 0
        if target.shape != (ny, nx, side, side, CHANNELS) or side % 2 == 0:
            raise ValueError(f"target {target.shape} must be [ny, nx, 2W+1, 2W+1, 3] with ny, nx = {ny}, {nx}")
        if not self.positive_absorption:
            raise ValueError(POSITIVE_ABSORPTION)
        c = self.compute
        window = (side - 1) // 2
        area = self.grid.pixel_area
        target_device = c.to_device(target)
        grad_kappa, grad_sigma = c.zeros(CHANNELS * self.n_cells), c.zeros(CHANNELS * self.n_cells)
        total = 0.0
        progress = _Progress("objective and gradient", ny * nx)
        for lights, channel, light in self._light_batches(vectors=5):
            n_batch = channel.size
            phi, psi, r, p, w = self._vectors(n_batch, 5)
            self._solve_lights(channel, light, phi, r, p, w)
            squares = c.zeros(n_batch * side * side)
            d_response = c.zeros(n_batch * ny * nx)
            r.fill(0)
            c.run("window_residuals", (side * side, n_batch), phi.data, target_device.data, channel.data, light.data,
                  self.source.data, squares.data, d_response.data, r.data, np.int64(self.n_cells), np.int32(ny),
                  np.int32(nx), np.int32(window), c.real(area))
            total += area**2 * float(np.sum(squares.get().astype(np.float64)))
            self._pcg(psi, r, p, w, channel)
            c.run("accumulate_gradient", (CHANNELS * self.n_cells,), phi.data, psi.data, channel.data,
                  self.kappa.data, grad_kappa.data, grad_sigma.data, np.int32(n_batch),
                  *self._shape_args, *self._spacing_args, *self._boundary_args)
            c.run("source_gradient", (CHANNELS * ny * nx,), phi.data, psi.data, channel.data, light.data,
                  d_response.data, self.source.data, self.source_d_kappa.data, self.source_d_sigma.data,
                  self.source_d_depth.data, grad_kappa.data, grad_sigma.data, np.int32(n_batch), *self._shape_args)
            progress.advance(len(lights))
        shape = (CHANNELS,) + tuple(self.grid.shape)

        def to_host(gradient):
            return np.moveaxis(gradient.get().astype(np.float64).reshape(shape), 0, -1)

        return total, to_host(grad_kappa), to_host(grad_sigma)


class _Progress:
    """INFO lines on the lights done, at most one every LOG_EVERY_S seconds."""

    def __init__(self, what: str, total: int):
        self.what, self.total, self.done = what, total, 0
        self.start = self.last = time.perf_counter()

    def advance(self, count: int):
        self.done += count
        now = time.perf_counter()
        if now - self.last >= LOG_EVERY_S and self.done < self.total:
            LOG.info("%s: %d of %d lights in %.0f s", self.what, self.done, self.total, now - self.start)
            self.last = now


# --------------------------------------------------------------------------- public functions


def responses(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, window: int,
              boundaries: Boundaries = Boundaries(), *, device: cl.Device | cl.Context | str | None = None,
              precision: str | None = None) -> np.ndarray:
    """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2), as :func:`sssfab.diffusion.responses`, on a device."""
    return DiffusionSolver(kappa, sigma_a, grid, boundaries, device=device, precision=precision).responses(window)


def objective_and_gradient(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, target: np.ndarray,
                           boundaries: Boundaries = Boundaries(), *,
                           device: cl.Device | cl.Context | str | None = None, precision: str | None = None):
    """E and dE/dkappa, dE/dsigma_a [nz, ny, nx, 3], as :func:`sssfab.diffusion.objective_and_gradient`."""
    solver = DiffusionSolver(kappa, sigma_a, grid, boundaries, device=device, precision=precision)
    return solver.objective_and_gradient(target)


def stencil_throughput(shape: tuple[int, int, int], n_batch: int, repeats: int, *,
                       device: cl.Device | cl.Context | str | None = None, precision: str | None = None,
                       seed: int = 0) -> dict:
    """Time ``repeats`` applications of M to a batch of ``n_batch`` random vectors on a grid ``shape`` (nz, ny, nx).

    Vector b uses channel b mod 3 of a random heterogeneous volume (1 mm x 1 mm x 0.1 mm cells).
    ``bytes_per_apply`` is the least traffic of one batched apply: each vector read and each
    result written once, plus the 4 coefficient arrays of the channels used.
    Returns device, precision, bytes_per_apply, seconds_per_apply, gb_per_s (1e9 bytes/s),
    applies_per_s (batched applies) and vector_applies_per_s.
    """
    if n_batch < 1 or repeats < 1:
        raise ValueError(f"n_batch and repeats must be >= 1, got {n_batch} and {repeats}")
    rng = np.random.default_rng(seed)
    grid = Grid(tuple(shape), (0.1, 1.0, 1.0))
    cells = tuple(shape) + (CHANNELS,)
    solver = DiffusionSolver(rng.uniform(0.1, 0.4, cells), rng.uniform(0.005, 0.05, cells), grid,
                             device=device, precision=precision)
    c = solver.compute
    x = c.to_device(rng.standard_normal((n_batch,) + tuple(shape)))
    out = c.zeros(x.shape)
    channel = c.integers(np.arange(n_batch) % CHANNELS)
    active = cla.zeros(c.queue, n_batch, np.int32) + 1
    solver._apply(x, out, channel, active)
    c.queue.finish()
    start = time.perf_counter()
    for _ in range(repeats):
        solver._apply(x, out, channel, active)
    c.queue.finish()
    seconds = (time.perf_counter() - start) / repeats
    moved = c.dtype.itemsize * solver.n_cells * (2 * n_batch + 4 * min(n_batch, CHANNELS))
    return {
        "device": c.device.name,
        "precision": c.precision,
        "bytes_per_apply": moved,
        "seconds_per_apply": seconds,
        "gb_per_s": moved / seconds / 1e9,
        "applies_per_s": 1.0 / seconds,
        "vector_applies_per_s": n_batch / seconds,
    }
