"""Multigrid for 7-point diffusion matrices on thin, finely layered grids: column relaxation, xy coarsening.

The matrices of :mod:`sssfab.diffusion.reference` couple each cell of a grid [nz, ny, nx]
to its 6 neighbours. With 1 x 1 x 0.1 mm cells a z face conducts 100 times
more than an x or y face, which defeats point smoothers and isotropic
coarsening. The cure is semi-coarsening with line relaxation (Trottenberg,
Oosterlee and Schueller, *Multigrid*, 2001, Sec. 5.1 and 7.7):

* smoothing relaxes whole z columns at once, each column's tridiagonal block
  solved exactly (Thomas), in red-black order over the columns (zebra: a
  column's 4 lateral neighbours have the other colour);
* coarsening merges 2 x 2 columns and keeps every z cell, so the z coupling,
  which the smoother resolves, only grows relative to the lateral one down the
  hierarchy. The coarse matrix is the coarse cells' own: the z conductances
  and the diagonal's own terms (absorption, boundary faces) add up over the 4
  merged cells as in the Galerkin product, and the conductance of a coarse
  lateral face is half the sum of the fine faces it joins (the face area
  doubles and so does the distance between centres), where the Galerkin
  product with piecewise-constant transfers would take the whole sum and
  coarse-grid corrections would fall short by half;
* the coarsest grid, a few columns, is solved directly (sparse LU).

One V-cycle from a zero guess, red then black before the coarse correction
and black then red after it, is a symmetric positive definite approximation
of the inverse: the preconditioner of :meth:`ColumnMultigrid.solve`'s
conjugate gradients. It runs in single precision (it need only approximate
the inverse, and moves half the bytes); the iteration's solution and
residual are float64. The cycle also returns M z of its result z at the cost
of half a lateral sweep: its last red sweep leaves M z equal to the
right-hand side on the red columns, and the black ones, solved against the
red values before that sweep, differ by the pull of the red change alone;
conjugate gradients then update M p from M z instead of applying M.

Layout. A batch of k vectors is held as [k, nz, 4, ny/2, nx/2]: the columns
split into the four sublattices of (y, x) parities (0,0), (1,1) (red) and
(0,1), (1,0) (black), an odd ny or nx padded by one row or column of cells
that no face couples (diagonal 1, right-hand side 0, solution 0). A column's
neighbours are then on other sublattices at the same or a neighbouring index,
a colour is a contiguous half, the coarse cell of a 2 x 2 block is one index
of all four sublattices, and every step is vectorised over the batch and the
columns, looping only over z.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

LOG = logging.getLogger(__name__)

PRECISION = np.float32  # of the V-cycle (module docstring)
COARSEST_COLUMNS = 100  # grids of at most this many columns are solved directly
BATCH = 4  # right-hand sides iterated together (each holds some 8 vectors of the grid's size)
MAX_ITERATIONS = 500
DRIFT = 1e-6  # relative drift of the updated residual over a run of single-precision products
LOG_EVERY_S = 5.0
SUBLATTICES = ((0, 0), (1, 1), (0, 1), (1, 0))  # (y, x) parities; the first two are red, the last two black
RED, BLACK = slice(0, 2), slice(2, 4)


@dataclass(frozen=True)
class Stencil:
    """A symmetric 7-point matrix on a grid [nz, ny, nx]: its diagonal and the conductances of its faces.

    ``z[i, j, l]`` couples cells (i, j, l) and (i + 1, j, l), ``y`` and ``x``
    likewise along their axes; the matrix entry of a face is minus its conductance.
    """

    diagonal: np.ndarray  # [nz, ny, nx]
    z: np.ndarray  # [nz - 1, ny, nx]
    y: np.ndarray  # [nz, ny - 1, nx]
    x: np.ndarray  # [nz, ny, nx - 1]

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.diagonal.shape

    @classmethod
    def from_matrix(cls, matrix, shape: tuple[int, int, int]) -> "Stencil":
        """The stencil of a sparse matrix on the C-order cells of a grid ``shape``; ValueError if it has none."""
        nz, ny, nx = shape
        n = nz * ny * nx
        if matrix.shape != (n, n):
            raise ValueError(f"matrix {matrix.shape} does not match the grid {tuple(shape)} of {n} cells")
        matrix = scipy.sparse.csr_matrix(matrix)

        def band(offset: int, length: int) -> np.ndarray:
            """The conductances of the faces ``offset`` cells apart, on an axis of ``length`` cells."""
            if length == 1:
                return np.zeros(shape)
            upper, lower = matrix.diagonal(offset), matrix.diagonal(-offset)
            if not np.array_equal(upper, lower):
                raise ValueError("matrix is not symmetric")
            return -np.concatenate([upper, np.zeros(offset)]).reshape(shape)

        x, y, z = band(1, nx), band(nx, ny), band(nx * ny, nz)
        if np.any(x[..., -1] != 0) or np.any(y[:, -1] != 0):
            raise ValueError(f"matrix couples cells that are not neighbours on the grid {tuple(shape)}")
        stencil = cls(matrix.diagonal().reshape(shape), z[:-1], y[:, :-1], x[..., :-1])
        on_stencil = np.count_nonzero(stencil.diagonal) + 2 * sum(
            np.count_nonzero(c) for c in (stencil.z, stencil.y, stencil.x))
        if matrix.count_nonzero() != on_stencil:
            raise ValueError(f"matrix has entries off the 7-point stencil of the grid {tuple(shape)}")
        return stencil

    def to_matrix(self) -> scipy.sparse.csc_matrix:
        nz, ny, nx = self.shape
        n = nz * ny * nx
        bands, offsets = [self.diagonal.ravel()], [0]
        for conductance, offset, axis in ((self.x, 1, 2), (self.y, nx, 1), (self.z, nx * ny, 0)):
            if conductance.size == 0:
                continue
            pad = [(0, 0)] * 3
            pad[axis] = (0, 1)
            values = -np.pad(conductance, pad).ravel()[: n - offset]
            bands += [values, values]
            offsets += [offset, -offset]
        return scipy.sparse.diags(bands, offsets, shape=(n, n), format="csc")

    def own(self) -> np.ndarray:
        """Each row's sum [nz, ny, nx]: what the diagonal holds beyond the faces (absorption, boundary faces)."""
        own = self.diagonal.copy()
        for conductance, axis in ((self.z, 0), (self.y, 1), (self.x, 2)):
            _add_faces(own, -conductance, axis)
        return own

    def coarsened(self) -> "Stencil":
        """The stencil of 2 x 2 merged columns (module docstring); an odd last row or column merges alone."""
        own, z = merge_columns(self.own()), merge_columns(self.z)
        y = 0.5 * pair_sums(self.y[:, 1::2], axis=2)  # the fine faces between rows 2i + 1 and 2i + 2
        x = 0.5 * pair_sums(self.x[..., 1::2], axis=1)
        diagonal = own
        for conductance, axis in ((z, 0), (y, 1), (x, 2)):
            _add_faces(diagonal, conductance, axis)
        return Stencil(diagonal, z, y, x)


def _add_faces(values: np.ndarray, faces: np.ndarray, axis: int) -> None:
    """Add each face's value to both cells it joins along ``axis``."""
    before = [slice(None)] * 3
    after = [slice(None)] * 3
    before[axis], after[axis] = slice(0, -1), slice(1, None)
    values[tuple(before)] += faces
    values[tuple(after)] += faces


def pair_sums(values: np.ndarray, axis: int) -> np.ndarray:
    """Sums of the pairs (0, 1), (2, 3), ... along ``axis``; an odd last entry stays alone."""
    n = values.shape[axis]
    pad = [(0, 0)] * values.ndim
    pad[axis] = (0, n % 2)
    padded = np.pad(values, pad)
    shape = list(padded.shape)
    shape[axis : axis + 1] = [(n + 1) // 2, 2]
    return padded.reshape(shape).sum(axis=axis + 1)


def merge_columns(values: np.ndarray) -> np.ndarray:
    """Sums over the 2 x 2 blocks of columns of [..., ny, nx]."""
    return pair_sums(pair_sums(values, values.ndim - 2), values.ndim - 1)


def to_sublattices(values: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """[..., ny, nx] as [..., 4, ny/2, nx/2] in the order of SUBLATTICES, odd sizes padded with ``fill``."""
    *lead, ny, nx = values.shape
    h, w = (ny + 1) // 2, (nx + 1) // 2
    out = np.empty((*lead, 4, h, w), dtype=values.dtype)
    for s, (py, px) in enumerate(SUBLATTICES):
        part = values[..., py::2, px::2]
        rows, columns = part.shape[-2:]
        out[..., s, :rows, :columns] = part
        out[..., s, rows:, :] = fill
        out[..., s, :rows, columns:] = fill
    return out


def from_sublattices(values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The inverse of :func:`to_sublattices`: [..., 4, h, w] back to [..., ny, nx]."""
    *lead, _, h, w = values.shape
    blocks = np.empty((*lead, h, 2, w, 2), dtype=values.dtype)
    for s, (py, px) in enumerate(SUBLATTICES):
        blocks[..., :, py, :, px] = values[..., s, :, :]
    return blocks.reshape(*lead, 2 * h, 2 * w)[..., : shape[0], : shape[1]]


# The lateral neighbours of each sublattice: (neighbour sublattice, index shift (dy, dx) to it, the face's
# conductance as (its sublattice in the "x" or "y" faces array of the lower cell, shift to that cell)).
# A face belongs to the cell on its lower-index side.
_NEIGHBOURS = {
    0: ((2, (0, 0), ("x", 0, (0, 0))), (2, (0, -1), ("x", 2, (0, -1))),
        (3, (0, 0), ("y", 0, (0, 0))), (3, (-1, 0), ("y", 3, (-1, 0)))),
    1: ((3, (0, 1), ("x", 1, (0, 0))), (3, (0, 0), ("x", 3, (0, 0))),
        (2, (1, 0), ("y", 1, (0, 0))), (2, (0, 0), ("y", 2, (0, 0)))),
    2: ((0, (0, 1), ("x", 2, (0, 0))), (0, (0, 0), ("x", 0, (0, 0))),
        (1, (0, 0), ("y", 2, (0, 0))), (1, (-1, 0), ("y", 1, (-1, 0)))),
    3: ((1, (0, 0), ("x", 3, (0, 0))), (1, (0, -1), ("x", 1, (0, -1))),
        (0, (1, 0), ("y", 3, (0, 0))), (0, (0, 0), ("y", 0, (0, 0)))),
}


def _window(shift: tuple[int, int], h: int, w: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices (target, source) of the last two axes such that target[i, j] pairs with source[i + dy, j + dx]."""
    dy, dx = shift
    target = (slice(max(0, -dy), h - max(0, dy)), slice(max(0, -dx), w - max(0, dx)))
    source = (slice(max(0, dy), h - max(0, -dy)), slice(max(0, dx), w - max(0, -dx)))
    return target, source


def shifted(values: np.ndarray, shift: tuple[int, int]) -> np.ndarray:
    """out[..., i, j] = values[..., i + dy, j + dx], 0 outside."""
    out = np.zeros_like(values)
    target, source = _window(shift, *values.shape[-2:])
    out[(Ellipsis,) + target] = values[(Ellipsis,) + source]
    return out


def column_factors(diagonal: np.ndarray, z_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thomas elimination of the z columns of a 7-point matrix, for its diagonal [nz, ...] and z conductances
    [nz - 1, ...] (the off-diagonal is minus them): (gain, pivot) [nz, ...], the forward sweep adding gain[z]
    times row z - 1 to row z (gain[0] = 0) and leaving pivot[z] on the diagonal."""
    pivot = np.empty(diagonal.shape)
    pivot[0] = diagonal[0]
    gain = np.zeros(diagonal.shape)
    for z in range(1, diagonal.shape[0]):
        gain[z] = z_faces[z - 1] / pivot[z - 1]
        pivot[z] = diagonal[z] - gain[z] * z_faces[z - 1]
    return gain, pivot


class Level:
    """One grid of the hierarchy in the sublattice layout, in the V-cycle's precision: the columns'
    Thomas factors and, per sublattice, the conductance to each lateral neighbour."""

    def __init__(self, stencil: Stencil):
        self.stencil = stencil
        diagonal = to_sublattices(stencil.diagonal, fill=1.0)  # [nz, 4, h, w]
        z_faces = to_sublattices(stencil.z)
        self.h, self.w = diagonal.shape[-2:]
        faces = {"x": to_sublattices(np.pad(stencil.x, [(0, 0), (0, 0), (0, 1)])),
                 "y": to_sublattices(np.pad(stencil.y, [(0, 0), (0, 1), (0, 0)]))}
        # Per target sublattice, 4 terms (source sublattice, target slices, source slices, conductance),
        # the one whose neighbours are at the same index (it covers every target cell) first.
        self.neighbours = []
        for target in range(4):
            terms = []
            for source, shift, (axis, owner, owner_shift) in _NEIGHBOURS[target]:
                conductance = shifted(faces[axis][:, owner], owner_shift)
                into, out_of = _window(shift, self.h, self.w)
                terms.append((source, into, out_of, conductance[(slice(None),) + into].astype(PRECISION)))
            terms.sort(key=lambda term: term[1] != (slice(0, self.h), slice(0, self.w)))
            self.neighbours.append(terms)
        gain, pivot = column_factors(diagonal, z_faces)
        self.z, self.gain, self.inverse_pivot = (a.astype(PRECISION) for a in (z_faces, gain, 1.0 / pivot))

    def pull(self, colour: slice, v: np.ndarray) -> np.ndarray:
        """(L v) on the sublattices of ``colour``: the lateral neighbours' pull, for v [k, nz, 4, h, w]."""
        every = (slice(None), slice(None))
        out = np.empty(v.shape[:2] + (2, self.h, self.w), dtype=v.dtype)
        scratch = np.empty(v.shape[:2] + (self.h, self.w), dtype=v.dtype)
        for index, target in enumerate(range(4)[colour]):
            (source, _, _, conductance), *others = self.neighbours[target]
            np.multiply(conductance, v[:, :, source], out=out[:, :, index])
            for source, into, out_of, conductance in others:
                product = scratch[every + tuple(slice(0, part.stop - part.start) for part in into)]
                np.multiply(conductance, v[every + (source,) + out_of], out=product)
                out[every + (index,) + into] += product
        return out

    def column_solve(self, colour: slice, rhs: np.ndarray) -> np.ndarray:
        """T^-1 rhs in place for rhs [k, nz, 2, h, w] on the sublattices of ``colour`` (T: the columns' blocks)."""
        gain, inverse_pivot, z_faces = self.gain[:, colour], self.inverse_pivot[:, colour], self.z[:, colour]
        scratch = np.empty_like(rhs[:, 0])
        nz = rhs.shape[1]
        for z in range(1, nz):
            rhs[:, z] += np.multiply(gain[z], rhs[:, z - 1], out=scratch)
        rhs[:, -1] *= inverse_pivot[-1]
        for z in range(nz - 2, -1, -1):
            rhs[:, z] += np.multiply(z_faces[z], rhs[:, z + 1], out=scratch)
            rhs[:, z] *= inverse_pivot[z]
        return rhs

    def relax(self, colour: slice, b: np.ndarray, v: np.ndarray) -> None:
        """Solve the columns of ``colour`` exactly with the other colour's values held: v[colour] =
        T^-1 (b + L v)[colour], in place."""
        rhs = self.pull(colour, v)
        rhs += b[:, :, colour]
        v[:, :, colour] = self.column_solve(colour, rhs)


class ColumnMultigrid:
    """The hierarchy of a 7-point SPD matrix on a grid [nz, ny, nx] (module docstring), its V-cycle
    and conjugate gradients preconditioned by it.

    ``matrix``: sparse, ordered as the C-order cells of ``shape``. Columns are merged
    2 x 2 until at most ``COARSEST_COLUMNS`` remain.
    """

    def __init__(self, matrix, shape: tuple[int, int, int]):
        self.shape = tuple(int(n) for n in shape)
        matrix = scipy.sparse.csr_matrix(matrix)
        stencil = Stencil.from_matrix(matrix, self.shape)
        self.sublattice_matrix = _in_sublattice_order(matrix, self.shape)  # for the true residuals
        self.levels = []
        while stencil.shape[1] * stencil.shape[2] > COARSEST_COLUMNS:
            self.levels.append(Level(stencil))
            stencil = stencil.coarsened()
        self.coarsest_shape = stencil.shape
        self.coarsest = scipy.sparse.linalg.splu(stencil.to_matrix())

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    def _cycle(self, b: np.ndarray, depth: int, product: bool = False):
        """One V-cycle from a zero guess for b [k, nz, 4, h, w] on level ``depth``: v, or (v, M v) if
        ``product`` (module docstring)."""
        level = self.levels[depth]
        v = np.empty_like(b)  # red, then black, all set below
        v[:, :, RED] = level.column_solve(RED, b[:, :, RED].copy())
        level.relax(BLACK, b, v)
        residual = level.pull(RED, v)  # exactly the residual: the red columns were solved with black at 0,
        coarse = residual[:, :, 0] + residual[:, :, 1]  # and the black ones leave none: the 2 x 2 sums
        v[:, :, RED] += self._coarse_correction(coarse, depth + 1)[:, :, None]
        level.relax(BLACK, b, v)
        if not product:
            level.relax(RED, b, v)
            return v
        change = np.empty_like(v)
        change[:, :, RED] = v[:, :, RED]
        level.relax(RED, b, v)
        change[:, :, RED] -= v[:, :, RED]
        applied = b.copy()
        applied[:, :, BLACK] += level.pull(BLACK, change)
        return v, applied

    def _coarse_correction(self, b: np.ndarray, depth: int) -> np.ndarray:
        """The V-cycle's approximation of M_depth^-1 b for b [k, nz, ny, nx] of level ``depth`` (natural layout)."""
        if depth == len(self.levels):
            k, n = b.shape[0], int(np.prod(self.coarsest_shape))
            solution = self.coarsest.solve(b.reshape(k, n).T.astype(float))
            return solution.T.reshape(b.shape).astype(b.dtype)
        return from_sublattices(self._cycle(to_sublattices(b), depth), self.levels[depth].stencil.shape[1:])

    def precondition(self, r: np.ndarray) -> np.ndarray:
        """One V-cycle applied to r [n_cells] or [n_cells, k]; the result (float64) has r's shape."""
        batch = r.reshape(self.n_cells, -1).T.astype(PRECISION).reshape((-1,) + self.shape)
        return self._coarse_correction(batch, 0).reshape(batch.shape[0], -1).T.reshape(r.shape).astype(float)

    def linear_operator(self) -> scipy.sparse.linalg.LinearOperator:
        """The V-cycle as a LinearOperator (matvec and matmat) for scipy's Krylov solvers."""
        n = self.n_cells
        return scipy.sparse.linalg.LinearOperator((n, n), matvec=self.precondition, matmat=self.precondition,
                                                  dtype=float)

    def solve(self, rhs: np.ndarray, tolerance: float, max_iterations: int = MAX_ITERATIONS,
              initial: np.ndarray | None = None):
        """x = M^-1 rhs for rhs [n_cells, k] by conjugate gradients preconditioned with one V-cycle,
        ``BATCH`` right-hand sides at a time, each stopping when |M x - rhs| <= tolerance |rhs| (2-norms).

        ``initial`` [n_cells, k]: where the iterations start (default 0); a right-hand side whose initial
        residual is larger than itself starts from 0 instead.
        Returns (x [n_cells, k], iterations [k]); a zero right-hand side gives 0 in 0 iterations.
        Raises RuntimeError if a right-hand side has not converged after ``max_iterations``.
        """
        if not tolerance > 0:
            raise ValueError(f"tolerance must be positive, got {tolerance}")
        if rhs.ndim != 2 or rhs.shape[0] != self.n_cells:
            raise ValueError(f"rhs {rhs.shape} must be [n_cells, k] with n_cells = {self.n_cells}")
        if initial is not None and initial.shape != rhs.shape:
            raise ValueError(f"initial {initial.shape} must have the shape of rhs {rhs.shape}")
        x = np.empty(rhs.shape)
        iterations = np.zeros(rhs.shape[1], dtype=int)
        for start in range(0, rhs.shape[1], BATCH):
            batch = slice(start, start + BATCH)
            b, guess = (None if a is None else
                        np.ascontiguousarray(a[:, batch].T, dtype=float).reshape((-1,) + self.shape)
                        for a in (rhs, initial))
            solution, iterations[batch] = self._conjugate_gradients(b, tolerance, max_iterations, guess)
            x[:, batch] = solution.reshape(len(b), -1).T
        return x, iterations

    def _residuals(self, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """b - M x in float64 for b and x [k, nz, 4, h, w] (sublattice layout)."""
        residual = np.empty_like(b)
        for out, vector in zip(residual, x):
            out.reshape(-1)[:] = self.sublattice_matrix @ vector.ravel()
        return np.subtract(b, residual, out=residual)

    def _conjugate_gradients(self, b: np.ndarray, tolerance: float, max_iterations: int,
                             initial: np.ndarray | None = None):
        """Solutions [k, nz, ny, nx] and iteration counts [k] for b [k, nz, ny, nx] (float64), from
        ``initial`` (as b; None: 0) where its residual is below |b|, else from 0.

        The directions p and their products M p, updated from M z, are kept in the V-cycle's precision,
        so the updated residual drifts from the true one by some ``DRIFT`` of where it started. Once it
        falls below the tolerance, or below ``DRIFT`` of where it started, the true residual is computed;
        if that misses the tolerance, the iteration goes on from it in a fresh direction.
        """
        k = len(b)
        out = np.zeros_like(b)
        iterations = np.zeros(k, dtype=int)
        norms = np.linalg.norm(b.reshape(k, -1), axis=1)
        active = np.flatnonzero(norms > 0)
        if not self.levels:  # the grid is the coarsest: solve directly
            out[active] = self._coarse_correction(b[active], 0)
            return out, iterations
        threshold = tolerance * norms[active]
        b = to_sublattices(b[active])
        if initial is None:
            x, r = np.zeros_like(b), b.copy()
        else:
            x = to_sublattices(initial[active])
            r = self._residuals(b, x)
            worse = np.flatnonzero(np.sqrt(_dots(r, r)) >= norms[active])  # these start from 0
            x[worse], r[worse] = 0.0, b[worse]
        start_norms = np.sqrt(_dots(r, r))
        done = np.flatnonzero(start_norms <= threshold)  # the guess already meets the tolerance
        if len(done):
            out[active[done]] = from_sublattices(x[done], self.shape[1:])
            keep = np.setdiff1d(np.arange(len(active)), done)
            active, threshold, start_norms, b, x, r = (active[keep], threshold[keep], start_norms[keep], b[keep],
                                                       x[keep], r[keep])
            if len(active) == 0:
                return out, iterations
        checkpoint = np.maximum(threshold, DRIFT * start_norms)  # where the true residual is checked next
        fresh = np.ones(len(active), dtype=bool)  # start (or restart) from the steepest direction
        p = q = rz = scratch = None
        start = last_log = time.perf_counter()
        for iteration in range(1, max_iterations + 1):
            z, applied = self._cycle(r.astype(PRECISION), 0, product=True)
            rz_next = _dots(r, z)
            if p is None:
                p, q, scratch = z, applied, np.empty(z.shape)
            else:
                beta = np.where(fresh, 0.0, rz_next / rz)[:, None, None, None, None]
                p *= beta
                p += z
                q *= beta
                q += applied  # = M p
            rz = rz_next
            alpha = (rz / _dots(p, q))[:, None, None, None, None]
            x += np.multiply(alpha, p, out=scratch)
            r -= np.multiply(alpha, q, out=scratch)
            iterations[active] = iteration
            fresh[:] = False
            small = np.flatnonzero(np.sqrt(_dots(r, r)) <= checkpoint)
            if len(small):
                r[small] = self._residuals(b[small], x[small])
                true = np.sqrt(_dots(r[small], r[small]))
                met = true <= threshold[small]
                fresh[small[~met]] = True
                checkpoint[small] = np.maximum(threshold[small], DRIFT * true)
                done = small[met]
                if len(done):
                    out[active[done]] = from_sublattices(x[done], self.shape[1:])
                    keep = np.setdiff1d(np.arange(len(active)), done)
                    active, threshold, checkpoint, b, x, r, p, q, rz, fresh, scratch = (
                        active[keep], threshold[keep], checkpoint[keep], b[keep], x[keep], r[keep], p[keep], q[keep],
                        rz[keep], fresh[keep], scratch[keep])
                    if len(active) == 0:
                        return out, iterations
            now = time.perf_counter()
            if now - last_log >= LOG_EVERY_S:
                LOG.info("conjugate gradients: iteration %d, %d of %d right-hand sides running after %.0f s",
                         iteration, len(active), k, now - start)
                last_log = now
        raise RuntimeError(f"conjugate gradients did not converge in {max_iterations} iterations for "
                           f"{len(active)} of {k} right-hand sides")


def _in_sublattice_order(matrix: scipy.sparse.csr_matrix, shape: tuple[int, int, int]) -> scipy.sparse.csr_matrix:
    """The matrix on the cells of the sublattice layout [nz, 4, h, w] (module docstring): the padding
    cells' rows and columns are those of the identity, as the V-cycle holds them."""
    order = to_sublattices(np.arange(matrix.shape[0]).reshape(shape), fill=-1).ravel()
    real = np.flatnonzero(order >= 0)
    select = scipy.sparse.csr_matrix((np.ones(len(real)), (real, order[real])), shape=(len(order), matrix.shape[0]))
    padding = scipy.sparse.diags((order < 0).astype(float))
    return scipy.sparse.csr_matrix(select @ matrix @ select.T + padding)


def _dots(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per right-hand side dot products of batches [k, ...], summed in float64."""
    return np.einsum("ij,ij->i", a.reshape(len(a), -1), b.reshape(len(b), -1), dtype=float)
