"""Diffusion responses and their adjoint gradient on an OpenCL device (paper Sec. 4.2, Appendix).

The same discretisation, boundaries, responses and gradient as the float64
reference :mod:`sssfab.diffusion.reference` (its module docstring has the derivations),
with the same public functions :func:`responses` and
:func:`objective_and_gradient`, computed by the kernels of
``kernels/diffusion.cl``:

* the operator M is applied matrix-free (7-point stencil with per-face
  conductances, boundary conductances and sigma_a V on the diagonal) to a batch
  of vectors [n_batch, nz, ny, nx]; a batch holds right-hand sides of all 3
  channels, each tagged with its channel; one work item per cell on GPUs,
  per row along x on CPUs (whose compilers vectorise the row's loops: about
  twice the throughput on PoCL);
* every solve is preconditioned conjugate gradients batched over the right-hand
  sides, stopping per right-hand side when |r| < tolerance |b| (converged ones
  stop updating). The preconditioner (``preconditioner``) is

  - ``"multigrid"`` (default): one V-cycle of the column multigrid of
    :mod:`sssfab.diffusion.multigrid` (zebra relaxation of whole z columns, 2 x 2
    coarsening in x and y with the coarse stencils of
    :meth:`sssfab.diffusion.multigrid.Stencil.coarsened`), red then black before the
    coarse correction and black then red after it, from a zero guess, down to
    a single column, which one column solve inverts exactly. After the
    pre-sweeps the residual lies on the red columns only (the lateral pull of
    their black neighbours): the coarse right-hand side sums it over each 2 x 2
    block, and the correction is added back to the red columns piecewise
    constant, the black ones being solved afresh against it. A symmetric
    positive definite preconditioner, run in single precision (it need only
    approximate M^-1; the iteration stays in the solver's precision), that
    needs a few iterations at any grid size (4 to a relative residual of 1e-4
    on the 130 x 130 benchmark volume, as the reference's);
  - ``"columns"``: each z column's tridiagonal block solved exactly (block
    Jacobi, one work item per right-hand side and column). Its iteration counts
    match scipy's ``cg`` with that preconditioner; they grow with the grid's width;
* the window gather of the responses, the residuals, the adjoint sources, the
  per-cell accumulation of dE/dkappa and dE/dsigma_a and the per-column source
  and detector terms are kernels too; the column source weights and their
  derivatives come from :func:`sssfab.diffusion.reference.column_sources` (on the host,
  once per solver), and the host only sums the squared residuals (in float64).

Probing (:mod:`sssfab.diffusion.probing`). A right-hand side is a pattern of lights of one
channel: with ``spacing`` an int, the lattices of :func:`sssfab.diffusion.probing.patterns`
(spacing^2 x 3 right-hand sides instead of ny nx x 3); with ``spacing=None`` one light
each (the one-pixel patterns of a spacing of max(ny, nx), the reference
:mod:`sssfab.diffusion.reference`). Each right-hand side carries a map of its lit pixels
and its lattice's first light: each (right-hand side, top pixel) work item
detects the pattern's field at its pixel once and serves every light whose
window holds it (the lattice points within the window radius), so the probed
objective E_p and its adjoint source (the sum over the lights' windows, which may
overlap when spacing < 2W + 1) are formed without write races; the gradient is
then that of :func:`sssfab.diffusion.probing.objective_and_gradient`, exactly. Channels of
equal kappa and sigma_a (:func:`sssfab.diffusion.probing.channel_groups`) share the forward
solves; the adjoint ones are per channel, or per group where the channels are tied
(``tied=True``: the group's adjoint sources and detector weights summed into its
first channel's block, :mod:`sssfab.diffusion.probing`, "Tied channels").

Patterns are processed in batches sized to a quarter of the device's memory, on
CPU devices at most ``CPU_PATTERNS_PER_BATCH`` (whose solves are no faster in
larger batches, which only leave the caches and take more memory).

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
from dataclasses import dataclass
from importlib import resources

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from ..optics import lambertian_boundary_coefficient
from .multigrid import Stencil, column_factors
from .probing import channel_groups, patterns
from .reference import CG_TOLERANCE, CHANNELS, POSITIVE_ABSORPTION, Boundaries, Grid, channel_gains, column_sources

LOG = logging.getLogger(__name__)

DEVICE_VARIABLE = "SSSFAB_OPENCL_DEVICE"
SINGLE_CG_TOLERANCE = 1e-6  # relative residual of float32 solves (about where float32 stops improving)
MAX_ITERATIONS = 10_000  # as the reference's cg
CHECK_EVERY = 8  # iterations between reads of the convergence flags
MEMORY_FRACTION = 0.25  # of the device's global memory, for one batch of lights
CPU_PATTERNS_PER_BATCH = 16  # PoCL on 2 cores: the same time per solve from 4 to 48, 3.1x less memory than 89
REDUCTION_LOCAL_SIZE = 256  # largest work-group size of the dot products
REDUCTION_GROUPS = 64  # most work groups per right-hand side in a dot product
LOG_EVERY_S = 5.0
PRECONDITIONERS = ("multigrid", "columns")
CYCLE_PRECISION = np.float32  # of the multigrid's V-cycle (kernels: cycle_real)
RED, BLACK = 0, 1  # column colours of the multigrid's zebra sweeps: parity of y + x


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
        source = (resources.files("sssfab.diffusion") / "kernels" / "diffusion.cl").read_text()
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

    kappa, sigma_a: [nz, ny, nx, 3] (mm, mm^-1), as :func:`sssfab.diffusion.reference.responses`;
    ``preconditioner``: one of ``PRECONDITIONERS`` (module docstring); ``tolerance``: the relative residual
    of the solves (default ``diffusion.CG_TOLERANCE``, or ``SINGLE_CG_TOLERANCE`` in single precision, which
    is also the least a single-precision solve is run to); ``gains`` [ny, nx, 3]: the columns' source gains
    (:mod:`sssfab.diffusion.normalisation`, default 1).
    """

    def __init__(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries = Boundaries(),
                 *, device: cl.Device | cl.Context | str | None = None, precision: str | None = None,
                 preconditioner: str = "multigrid", tolerance: float | None = None, gains: np.ndarray | None = None):
        expected = tuple(grid.shape) + (CHANNELS,)
        if kappa.shape != expected or sigma_a.shape != expected:
            raise ValueError(f"kappa {kappa.shape} and sigma_a {sigma_a.shape} must be [nz, ny, nx, 3] = {expected}")
        if np.any(kappa <= 0) or np.any(sigma_a < 0):
            raise ValueError("kappa must be positive and sigma_a non-negative")
        if preconditioner not in PRECONDITIONERS:
            raise ValueError(f"preconditioner must be one of {PRECONDITIONERS}, got {preconditioner!r}")
        if tolerance is not None and not 0 < tolerance < 1:
            raise ValueError(f"tolerance must be in (0, 1), got {tolerance}")
        self.compute = compute_for(device, precision)
        self.stencil_rows = bool(self.compute.device.type & cl.device_type.CPU)  # the stencil's layout (kernels)
        self.grid, self.boundaries = grid, boundaries
        self.n_cells = int(np.prod(grid.shape))
        if self.compute.precision == "double":
            self.tolerance = CG_TOLERANCE if tolerance is None else tolerance
        else:
            self.tolerance = max(SINGLE_CG_TOLERANCE, tolerance or 0.0)
        self.preconditioner = preconditioner
        nz, ny, nx = grid.shape
        _, hy, hx = grid.spacing
        real = self.compute.real
        self._shape_args = (np.int32(nz), np.int32(ny), np.int32(nx))
        self._boundary_args = (real(lambertian_boundary_coefficient(boundaries.eta)),
                               real(boundaries.coefficient(boundaries.bottom)),
                               real(boundaries.coefficient(boundaries.sides)))
        self.hz = self.compute.to_device(grid.hz)
        self._spacing_args = (self.hz.data, real(hy), real(hx))
        self.kappa = self.compute.to_device(np.moveaxis(kappa, -1, 0))
        sigma = self.compute.to_device(np.moveaxis(sigma_a, -1, 0))
        self.diagonal, self.cz, self.cy, self.cx, self.factor, self.pivot = (
            self.compute.zeros(CHANNELS * self.n_cells) for _ in range(6))
        self.compute.run("coefficients", (CHANNELS * self.n_cells,), self.kappa.data, sigma.data,
                         self.diagonal.data, self.cz.data, self.cy.data, self.cx.data,
                         *self._shape_args, *self._spacing_args, *self._boundary_args)
        sources = [column_sources(kappa[..., c], sigma_a[..., c], grid, boundaries, channel_gains(gains, c))
                   for c in range(CHANNELS)]
        self.source, self.source_d_kappa, self.source_d_sigma, self.source_d_depth = (
            self.compute.to_device(np.stack([getattr(channel, field) for channel in sources]))
            for field in ("weights", "d_kappa", "d_sigma_a", "d_depth"))
        self.positive_absorption = bool(np.all(sigma_a > 0))
        # Channels of equal kappa and sigma_a share forward solves: a batch's right-hand sides are blocks of
        # one channel each, the first channel of every group first (those are solved), then the others
        # (copied from their group's first block).
        self.channel_groups = channel_groups(kappa, sigma_a)
        self._channel_order = [group[0] for group in self.channel_groups] + [
            c for group in self.channel_groups for c in group[1:]]
        self._channel_copies = [(self._channel_order.index(c), self._channel_order.index(group[0]))
                                for group in self.channel_groups for c in group[1:]]
        self.compute.run("column_factors", (CHANNELS * ny * nx,), self.diagonal.data, self.cz.data,
                         self.factor.data, self.pivot.data, *self._shape_args)
        self.levels = self._hierarchy() if preconditioner == "multigrid" else []
        self._level_vectors: dict[int, list[tuple[cla.Array, cla.Array]]] = {}

    def _hierarchy(self) -> list["_Level"]:
        """The multigrid's grids in its precision: the operator's own, then 2 x 2 columns merged each
        (:meth:`sssfab.diffusion.multigrid.Stencil.coarsened` of the device's coefficients, per group of equal
        channels) down to one column."""
        shape = tuple(self.grid.shape)
        fields = [array.get().astype(np.float64, copy=False).reshape((CHANNELS,) + shape)
                  for array in (self.diagonal, self.cz, self.cy, self.cx)]
        stencils = [Stencil(fields[0][c], fields[1][c][:-1], fields[2][c][:, :-1], fields[3][c][..., :-1])
                    for c in (group[0] for group in self.channel_groups)]
        group_of = [next(g for g, group in enumerate(self.channel_groups) if c in group) for c in range(CHANNELS)]
        levels = [_Level.upload(self.compute.queue, [stencils[g] for g in group_of])]
        while shape[1] * shape[2] > 1:
            stencils = [stencil.coarsened() for stencil in stencils]
            shape = stencils[0].shape
            levels.append(_Level.upload(self.compute.queue, [stencils[g] for g in group_of]))
        return levels

    # ----------------------------------------------------------------- device-side building blocks

    def _apply(self, x: cla.Array, out: cla.Array, channel: cla.Array, active: cla.Array):
        n_batch = channel.size
        nz, ny, _ = self.grid.shape
        if self.stencil_rows:
            name, size = "apply_operator_rows", n_batch * nz * ny
        else:
            name, size = "apply_operator", n_batch * self.n_cells
        self.compute.run(name, (size,), x.data, out.data, channel.data, active.data,
                         self.diagonal.data, self.cz.data, self.cy.data, self.cx.data, *self._shape_args,
                         np.int32(n_batch))

    def _precondition(self, r: cla.Array, out: cla.Array, channel: cla.Array, active: cla.Array):
        if self.preconditioner == "multigrid":
            n = np.int64(channel.size * self.n_cells)
            b, v = self._cycle_vectors(channel.size)[0]
            self.compute.run("to_cycle", (int(n),), r.data, b.data, n)
            self._cycle(0, b, v, channel, active)
            self.compute.run("from_cycle", (int(n),), v.data, out.data, n)
            return
        _, ny, nx = self.grid.shape
        n_batch = channel.size
        self.compute.run("column_solve", (n_batch * ny * nx,), r.data, out.data, channel.data, active.data,
                         self.factor.data, self.pivot.data, self.cz.data, *self._shape_args, np.int32(n_batch))

    def _cycle_vectors(self, n_batch: int) -> list[tuple[cla.Array, cla.Array]]:
        """(right-hand side, solution) work vectors of each level, in the cycle's precision, for batches of
        ``n_batch``."""
        if n_batch not in self._level_vectors:
            self._level_vectors.clear()  # batches mostly keep one size
            self._level_vectors[n_batch] = [
                tuple(cla.zeros(self.compute.queue, n_batch * level.cells, CYCLE_PRECISION) for _ in range(2))
                for level in self.levels]
        return self._level_vectors[n_batch]

    def _relax(self, level: "_Level", b: cla.Array, v: cla.Array, channel: cla.Array, active: cla.Array,
               colour: int, from_zero: bool = False):
        nz, ny, nx = level.shape
        n_batch = channel.size
        self.compute.run("zebra_relax", (n_batch * ny * ((nx + 1) // 2),), b.data, v.data, channel.data,
                         active.data, level.cz.data, level.cy.data, level.cx.data, level.factor.data,
                         level.inverse_pivot.data, np.int32(nz), np.int32(ny), np.int32(nx), np.int32(n_batch),
                         np.int32(colour), np.int32(from_zero))

    def _cycle(self, depth: int, b: cla.Array, v: cla.Array, channel: cla.Array, active: cla.Array):
        """v = one V-cycle from a zero guess applied to b on level ``depth`` (module docstring; vectors in
        the cycle's precision)."""
        level = self.levels[depth]
        if depth == len(self.levels) - 1:  # one column (the red one), solved exactly
            self._relax(level, b, v, channel, active, RED, from_zero=True)
            return
        n_batch = channel.size
        nz, ny, nx = level.shape
        shape_args = (np.int32(nz), np.int32(ny), np.int32(nx), np.int32(n_batch))
        coarse_b, coarse_v = self._cycle_vectors(n_batch)[depth + 1]
        red_columns = n_batch * ny * ((nx + 1) // 2)
        self._relax(level, b, v, channel, active, RED, from_zero=True)
        self._relax(level, b, v, channel, active, BLACK)
        self.compute.run("restrict_pull", (n_batch * ((ny + 1) // 2) * ((nx + 1) // 2),), v.data, coarse_b.data,
                         channel.data, active.data, level.cy.data, level.cx.data, *shape_args)
        self._cycle(depth + 1, coarse_b, coarse_v, channel, active)
        self.compute.run("prolong_red", (red_columns,), v.data, coarse_v.data, active.data, *shape_args)
        self._relax(level, b, v, channel, active, BLACK)
        self._relax(level, b, v, channel, active, RED)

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

    def _patterns_per_batch(self, vectors: int, n_patterns: int) -> int:
        """Patterns in one batch (each with a right-hand side per channel) when each right-hand side needs
        ``vectors`` device vectors."""
        device = self.compute.device
        per_rhs = self.n_cells * self.compute.dtype.itemsize
        vectors += 2 * (self.preconditioner == "multigrid")  # the cycle's two vectors per level, in single precision
        by_memory = int(MEMORY_FRACTION * device.global_mem_size) // (CHANNELS * vectors * per_rhs)
        by_allocation = device.max_mem_alloc_size // (CHANNELS * per_rhs)
        by_kind = CPU_PATTERNS_PER_BATCH if device.type & cl.device_type.CPU else n_patterns
        return max(1, min(n_patterns, by_memory, by_allocation, by_kind))

    def _batches(self, spacing: int | None, vectors: int):
        """The patterns of lights of ``spacing`` (None: one light each) in batches (:class:`_Batch`)."""
        _, ny, nx = self.grid.shape
        spacing = max(ny, nx) if spacing is None else spacing
        every = patterns((ny, nx), spacing)
        size = self._patterns_per_batch(vectors, len(every))
        forward = len(self.channel_groups)
        for start in range(0, len(every), size):
            group = every[start : start + size]
            lit = np.zeros((len(group), ny * nx), np.int32)
            for row, lights in enumerate(group):
                lit[row, lights] = 1
            offset = np.array([divmod(int(lights[0]), nx) for lights in group])
            channels = np.repeat(self._channel_order, len(group))
            yield _Batch(len(group), sum(map(len, group)), self.compute.integers(channels),
                         self.compute.integers(channels[: forward * len(group)]),
                         self.compute.integers(np.tile(lit, (CHANNELS, 1))),
                         self.compute.integers(np.tile(offset, (CHANNELS, 1))), np.int32(spacing))

    def _solve_patterns(self, batch: _Batch, phi, r, p, w):
        """phi = the fields of the batch's pattern sources: solved for the first channel of each group of
        equal channels, copied to the others."""
        c = self.compute
        pixels = self.grid.shape[1] * self.grid.shape[2]
        c.run("light_sources", (pixels, batch.forward_channel.size), r.data, batch.channel.data, batch.lit.data,
              self.source.data, np.int64(self.n_cells), np.int32(pixels))
        self._pcg(phi, r, p, w, batch.forward_channel)
        block = batch.patterns * self.n_cells * c.dtype.itemsize
        for copy, origin in self._channel_copies:
            cl.enqueue_copy(c.queue, phi.data, phi.data, byte_count=block, src_offset=origin * block,
                            dst_offset=copy * block)

    def _with_vectors(self, batches, count: int):
        """(batch, ``count`` work vectors of its size) for each of ``batches``: the vectors are allocated once,
        for the first batch (the largest), and smaller batches take their leading parts."""
        pool = None
        for batch in batches:
            size = batch.channel.size * self.n_cells
            if pool is None:
                pool = [self.compute.zeros(size) for _ in range(count)]
            yield batch, [vector[:size] for vector in pool]

    # ----------------------------------------------------------------- host interface

    def apply(self, vectors: np.ndarray, channels: np.ndarray) -> np.ndarray:
        """M x for vectors [n_batch, nz, ny, nx], vector b taken with channel ``channels[b]``'s operator."""
        n_batch = len(vectors)
        x = self.compute.to_device(vectors)
        out = self.compute.zeros(x.shape)
        active = cla.zeros(self.compute.queue, n_batch, np.int32) + 1
        self._apply(x, out, self.compute.integers(channels), active)
        return out.get().astype(np.float64, copy=False)

    def solve(self, rhs: np.ndarray, channels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """M^-1 b for rhs [n_batch, nz, ny, nx] (channel per vector as :meth:`apply`), and the iterations of each."""
        r = self.compute.to_device(rhs)
        x, p, w = (self.compute.zeros(r.shape) for _ in range(3))
        iterations = self._pcg(x, r, p, w, self.compute.integers(channels))
        return x.get().astype(np.float64, copy=False), iterations

    def responses(self, window: int, spacing: int | None = None) -> np.ndarray:
        """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2), as :func:`sssfab.diffusion.reference.responses` for
        ``spacing`` None (one light per solve), as :func:`sssfab.diffusion.probing.responses` for an int spacing
        (the lights of each pattern :func:`sssfab.diffusion.probing.patterns` share a solve)."""
        if window < 0:
            raise ValueError(f"window must be >= 0, got {window}")
        _check_spacing(spacing)
        _, ny, nx = self.grid.shape
        side = 2 * window + 1
        out = self.compute.zeros(ny * nx * side * side * CHANNELS)
        progress = _Progress("responses", ny * nx)
        for batch, (phi, r, p, w) in self._with_vectors(self._batches(spacing, vectors=4), 4):
            self._solve_patterns(batch, phi, r, p, w)
            self.compute.run("gather_responses", (ny * nx, batch.channel.size), phi.data, out.data,
                             batch.channel.data, batch.offset.data, batch.spacing, self.source.data,
                             np.int64(self.n_cells), np.int32(ny), np.int32(nx), np.int32(window))
            progress.advance(batch.lights)
        return out.get().astype(np.float64, copy=False).reshape(ny, nx, side, side, CHANNELS)

    def objective_and_gradient(self, target: np.ndarray, spacing: int | None = None, tied: bool = False):
        """E and dE/dkappa, dE/dsigma_a [nz, ny, nx, 3], as :func:`sssfab.diffusion.reference.objective_and_gradient`
        for ``spacing`` None, and the probed E_p and its exact gradient, as
        :func:`sssfab.diffusion.probing.objective_and_gradient`, for an int spacing (windows may overlap);
        ``tied``: [nz, ny, nx, G], per group of equal channels, as there."""
        nz, ny, nx = self.grid.shape
        side = target.shape[2] if target.ndim == 5 else 0
        if target.shape != (ny, nx, side, side, CHANNELS) or side % 2 == 0:
            raise ValueError(f"target {target.shape} must be [ny, nx, 2W+1, 2W+1, 3] with ny, nx = {ny}, {nx}")
        if not self.positive_absorption:
            raise ValueError(POSITIVE_ABSORPTION)
        _check_spacing(spacing)
        c = self.compute
        window = (side - 1) // 2
        pixels = ny * nx
        area = self.grid.pixel_area
        target_device = c.to_device(target)
        grad_kappa, grad_sigma = c.zeros(CHANNELS * self.n_cells), c.zeros(CHANNELS * self.n_cells)
        total = 0.0
        progress = _Progress("objective and gradient", pixels)
        for batch, (phi, psi, r, p, w) in self._with_vectors(self._batches(spacing, vectors=5), 5):
            n_batch = batch.channel.size
            self._solve_patterns(batch, phi, r, p, w)
            squares, d_response = c.zeros(n_batch * pixels), c.zeros(n_batch * pixels)
            c.run("window_residuals", (pixels, n_batch), phi.data, target_device.data, batch.channel.data,
                  batch.offset.data, batch.spacing, self.source.data, squares.data, d_response.data, r.data,
                  np.int64(self.n_cells), np.int32(ny), np.int32(nx), np.int32(window), c.real(area))
            total += area**2 * float(np.sum(squares.get().astype(np.float64, copy=False)))
            solved = batch.channel
            if tied:  # each group's adjoint sources and detector weights, summed into its first block
                cells, columns = batch.patterns * self.n_cells, batch.patterns * pixels
                for copy, origin in self._channel_copies:
                    r[origin * cells : (origin + 1) * cells] += r[copy * cells : (copy + 1) * cells]
                    d_response[origin * columns : (origin + 1) * columns] += d_response[copy * columns : (copy + 1) * columns]
                solved = batch.forward_channel
            self._pcg(psi, r, p, w, solved)
            c.run("accumulate_gradient", (CHANNELS * self.n_cells,), phi.data, psi.data, solved.data,
                  self.kappa.data, grad_kappa.data, grad_sigma.data, np.int32(solved.size),
                  *self._shape_args, *self._spacing_args, *self._boundary_args)
            c.run("source_gradient", (CHANNELS * pixels,), phi.data, psi.data, solved.data, batch.lit.data,
                  d_response.data, self.source.data, self.source_d_kappa.data, self.source_d_sigma.data,
                  self.source_d_depth.data, grad_kappa.data, grad_sigma.data, np.int32(solved.size), *self._shape_args)
            progress.advance(batch.lights)
        shape = (CHANNELS,) + tuple(self.grid.shape)
        kept = [group[0] for group in self.channel_groups] if tied else list(range(CHANNELS))

        def to_host(gradient):
            return np.moveaxis(gradient.get().astype(np.float64, copy=False).reshape(shape)[kept], 0, -1)

        return total, to_host(grad_kappa), to_host(grad_sigma)


def _check_spacing(spacing):
    if spacing is not None and (isinstance(spacing, bool) or not isinstance(spacing, (int, np.integer))
                                or spacing < 1):
        raise ValueError(f"spacing must be None (one light per solve) or an int >= 1, got {spacing!r}")


@dataclass(frozen=True)
class _Level:
    """One grid [nz, ny, nx] of the multigrid hierarchy on the device, in the cycle's precision: the
    conductances to the next cell along z, y, x (0 at the last) and the Thomas elimination's factors and
    inverse pivots of the z columns (as ``column_factors``), each [3, nz, ny, nx]."""

    shape: tuple[int, int, int]
    cz: cla.Array
    cy: cla.Array
    cx: cla.Array
    factor: cla.Array
    inverse_pivot: cla.Array

    @property
    def cells(self) -> int:
        return int(np.prod(self.shape))

    @classmethod
    def upload(cls, queue: cl.CommandQueue, stencils: list[Stencil]) -> "_Level":
        """The level of one stencil per channel (all of one shape)."""
        shape = stencils[0].shape

        def faces(part: str, axis: int) -> np.ndarray:
            pad = [(0, 0)] * 3
            pad[axis] = (0, 1)
            return np.stack([np.pad(getattr(stencil, part), pad) for stencil in stencils])

        cz, cy, cx = faces("z", 0), faces("y", 1), faces("x", 2)
        gain, pivot = column_factors(np.stack([stencil.diagonal for stencil in stencils], axis=1), cz.swapaxes(0, 1))
        arrays = [cla.to_device(queue, np.ascontiguousarray(a, dtype=CYCLE_PRECISION))
                  for a in (cz, cy, cx, -gain.swapaxes(0, 1), 1.0 / pivot.swapaxes(0, 1))]  # factor = -gain
        return cls(shape, *arrays)


@dataclass(frozen=True)
class _Batch:
    """Right-hand sides of ``patterns`` patterns holding ``lights`` lights, a block of them per channel:
    ``channel`` [n_rhs] (device int), ``forward_channel`` its prefix of the blocks that are solved (the first
    channel of each group of equal channels), ``lit`` [n_rhs, ny nx] (device int, 1 on the pattern's lights),
    ``offset`` [n_rhs, 2] (device int, (y, x) of its first light) and the lattice's ``spacing``."""

    patterns: int
    lights: int
    channel: cla.Array
    forward_channel: cla.Array
    lit: cla.Array
    offset: cla.Array
    spacing: np.int32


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
              boundaries: Boundaries = Boundaries(), *, spacing: int | None = None,
              device: cl.Device | cl.Context | str | None = None, precision: str | None = None,
              preconditioner: str = "multigrid", tolerance: float | None = None,
              gains: np.ndarray | None = None) -> np.ndarray:
    """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2) on a device: as :func:`sssfab.diffusion.reference.responses`
    (``spacing`` None) or probed as :func:`sssfab.diffusion.probing.responses` (:meth:`DiffusionSolver.responses`);
    the solver's keywords as :class:`DiffusionSolver`."""
    solver = DiffusionSolver(kappa, sigma_a, grid, boundaries, device=device, precision=precision,
                             preconditioner=preconditioner, tolerance=tolerance, gains=gains)
    return solver.responses(window, spacing)


def objective_and_gradient(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, target: np.ndarray,
                           boundaries: Boundaries = Boundaries(), *, spacing: int | None = None,
                           device: cl.Device | cl.Context | str | None = None, precision: str | None = None,
                           tied: bool = False, preconditioner: str = "multigrid", tolerance: float | None = None,
                           gains: np.ndarray | None = None):
    """E and dE/dkappa, dE/dsigma_a [nz, ny, nx, 3] on a device: as
    :func:`sssfab.diffusion.reference.objective_and_gradient` (``spacing`` None) or the probed E_p of
    :func:`sssfab.diffusion.probing.objective_and_gradient` (:meth:`DiffusionSolver.objective_and_gradient`;
    ``tied`` as there); the solver's keywords as :class:`DiffusionSolver`."""
    solver = DiffusionSolver(kappa, sigma_a, grid, boundaries, device=device, precision=precision,
                             preconditioner=preconditioner, tolerance=tolerance, gains=gains)
    return solver.objective_and_gradient(target, spacing, tied)


def stencil_throughput(shape: tuple[int, int, int], n_batch: int, repeats: int, *,
                       device: cl.Device | cl.Context | str | None = None, precision: str | None = None,
                       seed: int = 0) -> dict:
    """The best time of ``repeats`` applications of M (after one more that warms up) to a batch of ``n_batch``
    random vectors on a grid ``shape`` (nz, ny, nx), as the triad of the benchmark takes its best.

    Vector b uses channel b mod 3 of a random heterogeneous volume (1 mm x 1 mm x 0.1 mm cells).
    ``bytes_per_apply`` is the least traffic of one batched apply: each vector read and each
    result written once, plus the 4 coefficient arrays of the channels used.
    Returns device, precision, layout (of the stencil's work items: "cells" or "rows"), bytes_per_apply,
    seconds_per_apply, gb_per_s (1e9 bytes/s), applies_per_s (batched applies) and vector_applies_per_s.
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
    seconds = np.inf
    for _ in range(repeats + 1):  # the first warms the device up
        start = time.perf_counter()
        solver._apply(x, out, channel, active)
        c.queue.finish()
        seconds = min(seconds, time.perf_counter() - start)
    moved = c.dtype.itemsize * solver.n_cells * (2 * n_batch + 4 * min(n_batch, CHANNELS))
    return {
        "device": c.device.name,
        "precision": c.precision,
        "layout": "rows" if solver.stencil_rows else "cells",
        "bytes_per_apply": moved,
        "seconds_per_apply": seconds,
        "gb_per_s": moved / seconds / 1e9,
        "applies_per_s": 1.0 / seconds,
        "vector_applies_per_s": n_batch / seconds,
    }
