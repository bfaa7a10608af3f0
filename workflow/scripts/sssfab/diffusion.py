"""Diffusion in a voxelised volume: point-light responses and their adjoint gradient (paper Sec. 4.2).

This is the float64 NumPy/SciPy reference (direct sparse solves, for volumes of
up to some 1e5 voxels); conventions as in :mod:`sssfab.optics` (mm, mm^-1, z
down from the top, RGB last).

Discretisation. Cell-centred finite volumes on a regular grid of nz x ny x nx
cells of size hz x hy x hx (mm; anisotropic allowed). Eq. 7,
div(kappa grad phi) - sigma_a phi = 0, becomes per cell
sum_faces C_f (phi - phi_neighbour) + sigma_a V phi + sum_boundary G_b (phi - S_b) = 0,
with face conductances C_f = (A_f / h_f) 2 kappa kappa' / (kappa + kappa')
(harmonic mean: flux continuity across material boundaries). The matrix is
symmetric positive definite, so responses are reciprocal.

Boundaries. The top face carries the Robin condition of Eq. 8 with the outward
normal n, phi + 2 c kappa dphi/dn = 4 q / (1 - F_dr), where q is the power
entering per unit area (the paper's L_i). It follows from partial currents
J+- = phi/4 -+ (kappa/2) dphi/dn: the inward current is J- = F_dr J+ + q.
With phi_c at the cell centre, h/2 below the face, the face value is
phi_s = (S + a phi_c) / (1 + a), a = 4 c kappa / h, S = 4 q / (1 - F_dr), and the
net outward flux density is g (phi_c - S) with g = 2 kappa / (h + 4 c kappa).
The bottom and the sides take the same form with no source and c = 1
("black": an index-matched absorbing surround) or c of eta ("air").

Responses. R'_d(x_i, x_o) is the flux density emerging into the air at x_o
per unit power entering at x_i: (1 - F_dr) J+ = g (phi_c - S) + q. (Eq. 10
as printed is J+ / pi; a constant factor aside it is the same quantity, and
this normalisation is that of :func:`sssfab.optics.layered_profile`, in which
targets are given.) A light is q = 1 / (hx hy) on one top pixel.

Objective and gradient. E = sum_i sum_{o in window(i)} A^2 (R'_d(x_i, x_o) -
R_d(x_i, x_o))^2 (Eq. 3 on the pixel grid, A = hx hy). For light i with
M phi_i = b_i, the adjoint field solves M psi_i = dE_i/dphi (M is symmetric;
dE_i/dphi = 2 A^2 (R' - R) g on the top cells). Then, for every cell
parameter p, dE/dp = sum_i [ dE_i/dp|_phi + psi_i . (db_i/dp - dM/dp phi_i) ],
which gives (the derivation of the garbled Eq. 13, 14 and 16):

* dE/dsigma_a(v) = - sum_i V psi_i(v) phi_i(v)                        (Eq. 14);
* dE/dkappa(v)   = - sum_i sum_faces dC_f/dkappa(v) (psi_i(v) - psi_i(v')) (phi_i(v) - phi_i(v'))
  plus the boundary terms of g (Eq. 13: the discrete grad psi . grad phi);
* the adjoint's top condition is Robin with source proportional to
  2 (R' - R) (Eq. 16's right-hand side, with 2 c kappa dpsi/dn on the left).

The signs differ from the printed Eq. 13 and 14 because the adjoint here
solves M psi = +dE/dphi; tests check every term against finite differences.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from .optics import boundary_coefficient, diffuse_fresnel_reflectance

CHANNELS = 3
DIRECT_SOLVE_CELLS = 20_000  # above this, conjugate gradients (a sparse LU fills in badly in 3D)
CG_TOLERANCE = 1e-10  # relative residual of the iterative solves


@dataclass(frozen=True)
class Grid:
    """Cells [nz, ny, nx] of size (hz, hy, hx) in mm."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]

    @property
    def pixel_area(self) -> float:
        return self.spacing[1] * self.spacing[2]

    @property
    def cell_volume(self) -> float:
        return self.spacing[0] * self.spacing[1] * self.spacing[2]


@dataclass(frozen=True)
class Boundaries:
    """Refractive index of the top (air) face and the kind of the bottom and side faces."""

    eta: float = 1.5
    bottom: str = "black"
    sides: str = "black"

    def coefficient(self, kind: str) -> float:
        if kind == "black":
            return 1.0
        if kind == "air":
            return boundary_coefficient(self.eta)
        raise ValueError(f"boundary kind must be 'black' or 'air', got {kind!r}")


def _conductance(kappa, area, length, c):
    """Boundary conductance A 2 kappa / (h + 4 c kappa) and its derivative in kappa."""
    value = area * 2.0 * kappa / (length + 4.0 * c * kappa)
    derivative = area * 2.0 * length / (length + 4.0 * c * kappa) ** 2
    return value, derivative


class Operator:
    """The matrix M of one channel (module docstring) and what its derivatives need."""

    def __init__(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries):
        nz, ny, nx = grid.shape
        if kappa.shape != grid.shape or sigma_a.shape != grid.shape:
            raise ValueError(f"kappa {kappa.shape} and sigma_a {sigma_a.shape} must be the grid's {grid.shape}")
        if np.any(kappa <= 0) or np.any(sigma_a < 0):
            raise ValueError("kappa must be positive and sigma_a non-negative")
        hz, hy, hx = grid.spacing
        self.grid, self.kappa, self.sigma_a, self.boundaries = grid, kappa, sigma_a, boundaries
        index = np.arange(kappa.size).reshape(grid.shape)
        self.index = index
        # Interior faces along z, y, x: (cell, neighbour, area / length).
        self.faces = []
        for axis, (area, length) in enumerate(((hy * hx, hz), (hz * hx, hy), (hz * hy, hx))):
            first = [slice(None)] * 3
            second = [slice(None)] * 3
            first[axis], second[axis] = slice(0, -1), slice(1, None)
            self.faces.append((index[tuple(first)].ravel(), index[tuple(second)].ravel(), area / length))
        # Boundary faces: (cells, area, length to the face times 2, c); the first entry is the top.
        c_top = boundary_coefficient(boundaries.eta)
        c_bottom, c_sides = boundaries.coefficient(boundaries.bottom), boundaries.coefficient(boundaries.sides)
        self.boundary_faces = [
            (index[0].ravel(), hy * hx, hz, c_top),
            (index[-1].ravel(), hy * hx, hz, c_bottom),
            (index[:, 0, :].ravel(), hz * hx, hy, c_sides),
            (index[:, -1, :].ravel(), hz * hx, hy, c_sides),
            (index[:, :, 0].ravel(), hz * hy, hx, c_sides),
            (index[:, :, -1].ravel(), hz * hy, hx, c_sides),
        ]
        k = kappa.ravel()
        rows, cols, values = [], [], []
        diagonal = sigma_a.ravel() * grid.cell_volume
        for a, b, ratio in self.faces:
            conductance = ratio * 2.0 * k[a] * k[b] / (k[a] + k[b])
            rows += [a, b]
            cols += [b, a]
            values += [-conductance, -conductance]
            diagonal = diagonal + np.bincount(a, conductance, k.size) + np.bincount(b, conductance, k.size)
        for cells, area, length, c in self.boundary_faces:
            diagonal = diagonal + np.bincount(cells, _conductance(k[cells], area, length, c)[0], k.size)
        rows.append(np.arange(k.size))
        cols.append(np.arange(k.size))
        values.append(diagonal)
        self.matrix = scipy.sparse.csc_matrix(
            (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(k.size, k.size)
        )
        self.top_cells = index[0].ravel()
        self.g_top, self.dg_top = _conductance(k[self.top_cells], 1.0, hz, c_top)  # per unit area
        self.f_dr = diffuse_fresnel_reflectance(boundaries.eta)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """M^{-1} rhs for rhs [n_cells, n]: a direct solve for small grids, else column-preconditioned CG."""
        if self.kappa.size <= DIRECT_SOLVE_CELLS:
            if not hasattr(self, "_lu"):
                self._lu = scipy.sparse.linalg.splu(self.matrix)
            return self._lu.solve(rhs)
        preconditioner = scipy.sparse.linalg.LinearOperator(self.matrix.shape, self._column_solve, dtype=float)
        out = np.empty_like(rhs)
        for j in range(rhs.shape[1]):
            scale = np.linalg.norm(rhs[:, j])
            if scale == 0:
                out[:, j] = 0.0
                continue
            out[:, j], info = scipy.sparse.linalg.cg(self.matrix, rhs[:, j], rtol=CG_TOLERANCE, atol=0.0,
                                                     maxiter=10000, M=preconditioner)
            if info != 0:
                raise RuntimeError(f"conjugate gradients did not converge ({info})")
        return out

    def _column_solve(self, residual: np.ndarray) -> np.ndarray:
        """Block-Jacobi preconditioner: solve each z column's tridiagonal block exactly (Thomas, all columns at once)."""
        nz = self.grid.shape[0]
        if not hasattr(self, "_columns"):
            diagonal = self.matrix.diagonal().reshape(nz, -1)
            lower = np.zeros_like(diagonal)
            a, b, ratio = self.faces[0]
            k = self.kappa.ravel()
            lower.ravel()[b] = -ratio * 2.0 * k[a] * k[b] / (k[a] + k[b])  # coupling of cell b to the cell above
            factor = np.empty_like(diagonal)
            pivot = np.empty_like(diagonal)
            pivot[0] = diagonal[0]
            for z in range(1, nz):
                factor[z] = lower[z] / pivot[z - 1]
                pivot[z] = diagonal[z] - factor[z] * lower[z]
            self._columns = (lower, factor, pivot)
        lower, factor, pivot = self._columns
        r = residual.reshape(nz, -1)
        forward = np.empty_like(r)
        forward[0] = r[0]
        for z in range(1, nz):
            forward[z] = r[z] - factor[z] * forward[z - 1]
        x = np.empty_like(r)
        x[-1] = forward[-1] / pivot[-1]
        for z in range(nz - 2, -1, -1):
            x[z] = (forward[z] - lower[z + 1] * x[z + 1]) / pivot[z]
        return x.ravel()


def lights_rhs(operator: Operator, lights: np.ndarray) -> np.ndarray:
    """Right-hand sides [n_cells, n_lights] of unit-power lights on top pixels ``lights`` (flat y*nx+x)."""
    rhs = np.zeros((operator.kappa.size, len(lights)))
    rhs[operator.top_cells[lights], np.arange(len(lights))] = 4.0 * operator.g_top[lights] / (1.0 - operator.f_dr)
    return rhs


def _emergent(operator: Operator, phi_top: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """R'_d [n_pixels, n_lights] (mm^-2) from the top-cell fields phi_top [n_pixels, n_lights]."""
    area = operator.grid.pixel_area
    response = operator.g_top[:, None] * phi_top
    columns = np.arange(len(lights))
    response[lights, columns] += 1.0 / area - 4.0 * operator.g_top[lights] / ((1.0 - operator.f_dr) * area)
    return response


def window_offsets(window: int) -> tuple[np.ndarray, np.ndarray]:
    dy, dx = np.mgrid[-window : window + 1, -window : window + 1]
    return dy, dx


def _window_gather(grid: Grid, window: int):
    """For every light pixel, the flat indices of its window's pixels and a mask of those inside the grid."""
    _, ny, nx = grid.shape
    dy, dx = window_offsets(window)
    y, x = np.divmod(np.arange(ny * nx), nx)
    wy, wx = y[:, None, None] + dy, x[:, None, None] + dx
    inside = (wy >= 0) & (wy < ny) & (wx >= 0) & (wx < nx)
    flat = np.where(inside, wy * nx + wx, 0)
    return flat, inside


def responses(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, window: int,
              boundaries: Boundaries = Boundaries()) -> np.ndarray:
    """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2): R'_d of a unit light at each pixel over its window.

    kappa, sigma_a: [nz, ny, nx, 3] (mm, mm^-1). Entries outside the volume are 0.
    """
    _, ny, nx = grid.shape
    flat, inside = _window_gather(grid, window)
    lights = np.arange(ny * nx)
    out = np.zeros((ny * nx,) + flat.shape[1:] + (CHANNELS,))
    for c in range(CHANNELS):
        operator = Operator(kappa[..., c], sigma_a[..., c], grid, boundaries)
        phi = operator.solve(lights_rhs(operator, lights))
        emergent = _emergent(operator, phi[operator.top_cells], lights)  # [pixel o, light i]
        out[..., c] = np.where(inside, emergent[flat, lights[:, None, None]], 0.0)
    return out.reshape(ny, nx, *flat.shape[1:], CHANNELS)


def objective_and_gradient(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, target: np.ndarray,
                           boundaries: Boundaries = Boundaries()):
    """E (Eq. 3 over the windows of ``target`` [ny, nx, 2W+1, 2W+1, 3]) and dE/dkappa, dE/dsigma_a [nz, ny, nx, 3]."""
    nz, ny, nx = grid.shape
    window = (target.shape[2] - 1) // 2
    flat, inside = _window_gather(grid, window)
    area = grid.pixel_area
    lights = np.arange(ny * nx)
    columns = lights[:, None, None]
    total = 0.0
    d_kappa = np.zeros(kappa.shape)
    d_sigma = np.zeros(sigma_a.shape)
    for c in range(CHANNELS):
        op = Operator(kappa[..., c], sigma_a[..., c], grid, boundaries)
        phi = op.solve(lights_rhs(op, lights))
        emergent = _emergent(op, phi[op.top_cells], lights)
        residual = np.where(inside, emergent[flat, columns] - target.reshape(ny * nx, *flat.shape[1:], CHANNELS)[..., c], 0.0)
        total += area**2 * float(np.sum(residual**2))
        # dE/dR' scattered back onto [pixel o, light i].
        d_response = np.zeros_like(emergent)
        np.add.at(d_response, (flat[inside], np.broadcast_to(columns, flat.shape)[inside]), 2.0 * area**2 * residual[inside])
        adjoint_rhs = np.zeros_like(phi)
        adjoint_rhs[op.top_cells] = op.g_top[:, None] * d_response
        psi = op.solve(adjoint_rhs)
        grad_k = np.zeros(kappa[..., c].size)
        k = op.kappa.ravel()
        for a, b, ratio in op.faces:
            d_phi = phi[a] - phi[b]
            d_psi = psi[a] - psi[b]
            product = np.sum(d_phi * d_psi, axis=1)
            sum_k = k[a] + k[b]
            grad_k -= np.bincount(a, ratio * 2.0 * k[b] ** 2 / sum_k**2 * product, k.size)
            grad_k -= np.bincount(b, ratio * 2.0 * k[a] ** 2 / sum_k**2 * product, k.size)
        for cells, area_b, length, cb in op.boundary_faces[1:]:
            derivative = _conductance(k[cells], area_b, length, cb)[1]
            grad_k -= np.bincount(cells, derivative * np.sum(psi[cells] * phi[cells], axis=1), k.size)
        # Top cells: g enters M (diagonal g A), b (4 g / (1 - F_dr) at the lit cell) and R' (g phi, and the lit pixel's constant).
        top = op.top_cells
        dg = op.dg_top
        grad_top = -dg * area * np.sum(psi[top] * phi[top], axis=1)
        grad_top += dg * 4.0 / (1.0 - op.f_dr) * psi[top, lights]
        grad_top += dg * np.sum(d_response * phi[top], axis=1)
        grad_top -= dg * 4.0 / ((1.0 - op.f_dr) * area) * d_response[lights, lights]
        grad_k[top] += grad_top
        d_kappa[..., c] = grad_k.reshape(grid.shape)
        d_sigma[..., c] = -grid.cell_volume * np.sum(psi * phi, axis=1).reshape(grid.shape)
    return total, d_kappa, d_sigma


def point_response(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, pixel: tuple[int, int],
                   boundaries: Boundaries = Boundaries()):
    """R'_d [ny, nx, 3] (mm^-2) of one unit-power light at ``pixel`` (y, x), and the power balance.

    Returns (response, balance) where balance [3] holds, per channel, the
    emerging + absorbed + lost-through-bottom-and-sides power (1 when the
    solve conserves energy).
    """
    _, ny, nx = grid.shape
    light = np.array([pixel[0] * nx + pixel[1]])
    out = np.zeros((ny * nx, CHANNELS))
    balance = np.zeros(CHANNELS)
    for c in range(CHANNELS):
        op = Operator(kappa[..., c], sigma_a[..., c], grid, boundaries)
        phi = op.solve(lights_rhs(op, light))[:, 0]
        out[:, c] = _emergent(op, phi[op.top_cells, None], light)[:, 0]
        k = op.kappa.ravel()
        lost = sum(float(np.sum(_conductance(k[cells], area, length, cb)[0] * phi[cells]))
                   for cells, area, length, cb in op.boundary_faces[1:])
        absorbed = float(np.sum(op.sigma_a.ravel() * phi)) * grid.cell_volume
        balance[c] = float(np.sum(out[:, c])) * grid.pixel_area + absorbed + lost
    return out.reshape(ny, nx, CHANNELS), balance


IMPLEMENTATIONS = ("reference", "opencl")


def implementation(name: str):
    """The module whose ``responses`` and ``objective_and_gradient`` serve: ``name`` is "reference"
    (this float64 NumPy/SciPy module) or "opencl" (:mod:`sssfab.diffusion_cl`, same interface,
    its device chosen by argument or ``SSSFAB_OPENCL_DEVICE``)."""
    if name == "reference":
        from . import diffusion

        return diffusion
    if name == "opencl":
        from . import diffusion_cl

        return diffusion_cl
    raise ValueError(f"diffusion implementation must be one of {IMPLEMENTATIONS}, got {name!r}")
