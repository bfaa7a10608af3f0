"""Diffusion in a voxelised volume: point-light responses and their adjoint gradient (paper Sec. 4.2).

This is the float64 NumPy/SciPy reference (direct sparse solves, for volumes of
up to some 1e5 voxels); conventions as in :mod:`sssfab.optics` (mm, mm^-1, z
down from the top, RGB last).

Discretisation. Cell-centred finite volumes on a grid of nz x ny x nx cells of
size hz x hy x hx (mm; anisotropic allowed), or graded in z: layer z of cells
hz_z deep (:class:`Grid`). Eq. 7, div(kappa grad phi) - sigma_a phi = 0,
becomes per cell
sum_faces C_f (phi - phi_neighbour) + sigma_a V phi + sum_boundary G_b phi = b (the light's source, below),
with face conductances C_f = A_f / (h / (2 kappa) + h' / (2 kappa')) for cells of
extents h, h' along the face's normal (flux continuity across material
boundaries; on equal cells (A_f / h) 2 kappa kappa' / (kappa + kappa'), the
harmonic mean). The matrix is symmetric positive definite, so responses are
reciprocal.

Boundaries. Every face of the block carries the Robin condition of Eq. 8
without its source term, phi + 2 c kappa dphi/dn = 0 (outward normal n): from
the partial currents J+- = phi/4 -+ (kappa/2) dphi/dn, the light coming back
in is what the face reflects, J- = F_dr J+. With phi_c at the cell centre, h/2
inside the face, the net outward flux density is g phi_c with
g = 2 kappa / (h + 4 c kappa). The top face has c = (1 + F_dr) / (1 - F_dr)
of eta (:func:`sssfab.optics.lambertian_boundary_coefficient`; the optics' A of
the Fresnel moments puts this engine's lit pixel further from Monte Carlo, Eq. 5
0.059 to 0.067 against 0.044 to 0.051 on tests/data/mc_step.npz), the bottom and the sides c = 1
("black": an index-matched absorbing surround) or the same c ("air"). The
light enters through a volume source instead of Eq. 8's surface term.

Sources and responses. A light is unit power entering one top pixel (area
A = hx hy), uniformly over it. Its source, and the detector of the light
emerging from a pixel, are one distribution down the pixel's column: cell z
(top first) holds

    b[z] = nu(alpha'_z) exp(-2 tau_z) (1 - exp(-2 sigma_t'_z hz_z)),

with sigma_t' = 1 / (3 kappa), alpha' = 1 - 3 kappa sigma_a (= sigma_s' / sigma_t')
and tau_z = sum_{z' < z} hz_z' sigma_t'_z' the optical depth of the cell's top
face: the cell's share of an exponential of rate 2 sigma_t' down the column.
The response (mm^-2, per unit power entering at x_i, the normalisation of
:func:`sssfab.optics.layered_profile`, in which targets are given) is

    R'_d(x_i, x_o) = b_o^T M^-1 b_i,

the mean over pixel o of what its detector sees. It is reciprocal: M is
symmetric and the detector of pixel o is the source of a light at o, as the
reciprocity of transport has it (the importance of diffuse detection at the
surface propagates into the medium the way the light does). Eq. 10 instead
detects the flux through the top face, which is not reciprocal with any
source below the face, and Eq. 8's source (all power entering at the face)
puts the light too shallow: totals 8 to 11 percent high and a peak that
sharpens under lateral refinement.

Why rate 2 sigma_t'. The optics (Sec. 4.1) places a point source at the mean
first-interaction depth 1 / sigma_t' and detects at the surface. In a
half-space the Green's function of two depths z, z' falls with the lateral
frequency k as exp(-beta (z + z')), beta = sqrt(sigma_tr^2 + k^2), so the
profile beyond the first millimetres depends on the sum of the source's and
the detector's depths; a detector equal to the source takes half of it, and
each is an exponential of mean depth 1 / (2 sigma_t'). (Rate sigma_t', the
light's own first-interaction distribution, for both counts the depth twice:
its profile is flatter than the optics' and its totals up to 18 percent low
on thin slabs.)

Normalisation. For a half-space of one material (top Robin with
z_b = 2 c kappa) the laterally integrated (k = 0) Green's function of
-kappa phi'' + sigma_a phi = delta(z - z'), phi = z_b phi' at z = 0, is
G(z, z') = u(min(z, z')) exp(-beta max(z, z')) / (kappa beta (1 + beta z_b)),
u(z) = sinh(beta z) + beta z_b cosh(beta z), beta = sigma_tr. With the source
density s(z) = nu q exp(-q z), q = 2 sigma_t', the total reflectance is

    int int s G s dz dz' = 3 nu^2 (1 + 4 a + a x) / ((2 + x)^2 (1 + a x)),
    x = sigma_tr / sigma_t' = sqrt(3 (1 - alpha')),  a = sigma_t' z_b = 2 c / 3,

and equating it to the half-space total R_t(alpha') of radiative transfer
(:func:`sssfab.transport.semi_infinite_total`, which the optics' half-space has too) gives
nu^2 = R_t (2 + x)^2 (1 + a x) / (3 (1 + 4 a + a x)); each cell takes the nu
of its own albedo (:func:`source_normalisation`). A stack of several
materials is not a half-space: each column's weights can carry a gain that
makes its laterally uniform total that of radiative transfer
(:mod:`sssfab.diffusion.normalisation`), a constant of the sources here.

Power balance. Physically the entering light first interacts at rate
sigma_t': of the share exp(-tau_z) (1 - exp(-sigma_t'_z hz)) of cell z,
1 - alpha'_z is absorbed and alpha'_z feeds the diffusion, and exp(-tau) of
the whole column leaves through the bottom unscattered.
:func:`point_response` reports reflected (the detected total) + absorbed +
lost, the diffusion of that physical source giving the absorbed and lost
rest: 1 + (detected - the flux that diffusion lets out of the top), so 1
where the detector agrees with the flux it stands for. For a half-space it is
1 + R_t - alpha' / ((1 + x)(1 + a x)) (the second term is the top flux of
the physical source, int alpha' sigma_t' e^{-sigma_t' z} e^{-beta z} dz / (1 + beta z_b)):
1.004 at alpha' = 0.99, 1.023 at 0.95, 1.037 at 0.9.

Objective and gradient. E = sum_i sum_{o in window(i)} A^2 (R'(i, o) -
R(i, o))^2 (Eq. 3 on the pixel grid). With M phi_i = b_i and D(o, i) =
2 A^2 (R'(i, o) - R(i, o)) (0 outside the window), the adjoint field solves
M psi_i = sum_o D(o, i) b_o (M is symmetric; Eq. 15 and 16 with the detectors
as the adjoint's source in place of Eq. 16's surface term), and for every
cell parameter p

    dE/dp = sum_i [ sum_o D(o, i) phi_i . db_o/dp + psi_i . (db_i/dp - dM/dp phi_i) ],

which gives (the derivation of the garbled Eq. 13 and 14):

* from M: dE/dsigma_a(v) = - sum_i V psi_i(v) phi_i(v) (Eq. 14) and
  dE/dkappa(v) = - sum_i sum_faces dC_f/dkappa(v) (psi_i(v) - psi_i(v')) (phi_i(v) - phi_i(v'))
  - sum_i sum_{boundary faces of v} dG_b/dkappa(v) psi_i(v) phi_i(v) (Eq. 13, the discrete
  grad psi . grad phi);
* from the sources and detectors: b of column c depends on the cells of c alone, and is
  both the light at c and the detector at c, so with U_c[z] = psi_c[z] + sum_i D(c, i) phi_i[z]
  (on column c), dE/dp(v) gains sum_z U_c[z] db_c[z]/dp(v) for v in c. Cell v enters b[v]
  through nu and its share, and every b[z] below it through exp(-2 tau_z): with
  E = exp(-2 tau_v), P = 1 - exp(-2 sigma_t'_v hz) (hz: the depth of v), nu' = dnu/dalpha' and
  dsigma_t'/dkappa = -3 sigma_t'^2, dalpha'/dkappa = -3 sigma_a, dalpha'/dsigma_a = -3 kappa,

      db[v]/dsigma_a(v) = -3 kappa nu' E P,
      db[v]/dkappa(v)   = -3 sigma_a nu' E P - 6 hz sigma_t'^2 nu E (1 - P),
      db[z]/dkappa(v)   = 6 hz sigma_t'(v)^2 b[z]  for z below v.

The signs differ from the printed Eq. 13 and 14 because the adjoint here
solves M psi = +dE/dphi; tests check every term against finite differences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from .. import transport
from ..bssrdf import window_gather
from ..optics import lambertian_boundary_coefficient

CHANNELS = 3
DIRECT_SOLVE_CELLS = 20_000  # above this, conjugate gradients (a sparse LU fills in badly in 3D)
CG_TOLERANCE = 1e-10  # relative residual of the iterative solves
POSITIVE_ABSORPTION = ("sigma_a must be positive for the gradient (the source normalisation's slope is infinite "
                       "at sigma_a = 0)")


@dataclass(frozen=True)
class Grid:
    """Cells [nz, ny, nx] of size (hz, hy, hx) in mm. A graded grid gives each layer of cells its own depth,
    ``z_cells`` [nz] (mm, top first); its ``spacing[0]`` is their mean. Code reads the depths from :attr:`hz`."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    z_cells: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.z_cells is None:
            return
        cells = tuple(float(h) for h in self.z_cells)
        if len(cells) != self.shape[0] or not min(cells) > 0:
            raise ValueError(f"z_cells must hold {self.shape[0]} positive depths (mm), got {len(cells)}: {cells}")
        if not math.isclose(self.spacing[0], sum(cells) / len(cells), rel_tol=1e-9):
            raise ValueError(f"spacing[0] = {self.spacing[0]} must be the mean depth of z_cells, {sum(cells) / len(cells)}")
        object.__setattr__(self, "z_cells", cells)

    @classmethod
    def graded(cls, z_cells, ny: int, nx: int, hy: float, hx: float) -> "Grid":
        """The grid of cells ``z_cells`` [nz] deep (mm, top first) under ny x nx pixels of hy x hx mm."""
        cells = tuple(float(h) for h in z_cells)
        return cls((len(cells), ny, nx), (sum(cells) / len(cells), hy, hx), cells)

    @property
    def hz(self) -> np.ndarray:
        """The depth of each layer of cells [nz] (mm)."""
        if self.z_cells is None:
            return np.full(self.shape[0], float(self.spacing[0]))
        return np.array(self.z_cells)

    @property
    def pixel_area(self) -> float:
        return self.spacing[1] * self.spacing[2]

    @property
    def cell_volumes(self) -> np.ndarray:
        """The volume of the cells of each layer [nz, 1, 1] (mm^3), to broadcast over [nz, ny, nx]."""
        return (self.hz * self.pixel_area)[:, None, None]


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
            return lambertian_boundary_coefficient(self.eta)
        raise ValueError(f"boundary kind must be 'black' or 'air', got {kind!r}")


def _conductance(kappa, area, length, c):
    """Boundary conductance A 2 kappa / (h + 4 c kappa) and its derivative in kappa."""
    value = area * 2.0 * kappa / (length + 4.0 * c * kappa)
    derivative = area * 2.0 * length / (length + 4.0 * c * kappa) ** 2
    return value, derivative


def face_conductance(k_lower, k_upper, area, h_lower, h_upper):
    """The conductance A / (h / (2 k) + h' / (2 k')) of the face between two cells of depths (or widths)
    h, h' along the face's normal (mm), and its derivatives in k and k'."""
    denominator = h_lower * k_upper + h_upper * k_lower
    value = 2.0 * area * k_lower * k_upper / denominator
    return value, 2.0 * area * h_lower * k_upper**2 / denominator**2, 2.0 * area * h_upper * k_lower**2 / denominator**2


class Operator:
    """The matrix M of one channel (module docstring) and what its derivatives need."""

    def __init__(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries):
        nz, ny, nx = grid.shape
        if kappa.shape != grid.shape or sigma_a.shape != grid.shape:
            raise ValueError(f"kappa {kappa.shape} and sigma_a {sigma_a.shape} must be the grid's {grid.shape}")
        if np.any(kappa <= 0) or np.any(sigma_a < 0):
            raise ValueError("kappa must be positive and sigma_a non-negative")
        _, hy, hx = grid.spacing
        hz = grid.hz[:, None, None]  # [nz, 1, 1]: the depth of each layer of cells
        self.grid, self.kappa, self.sigma_a, self.boundaries = grid, kappa, sigma_a, boundaries
        index = np.arange(kappa.size).reshape(grid.shape)
        self.index = index
        # Interior faces along z, y, x: (lower cells, upper cells, area, the two cells' extents along the
        # axis), the last three broadcasting over the faces' slice of the grid.
        self.faces = []
        for axis, geometry in enumerate(((hy * hx, hz[:-1], hz[1:]), (hz * hx, hy, hy), (hz * hy, hx, hx))):
            lower, upper = _face_slices(axis)
            self.faces.append((lower, upper) + geometry)
        # Boundary faces: (cells, area, length to the face times 2, c); the first entry is the top.
        c_top = lambertian_boundary_coefficient(boundaries.eta)
        c_bottom, c_sides = boundaries.coefficient(boundaries.bottom), boundaries.coefficient(boundaries.sides)
        side_y, side_x = np.broadcast_to(hz * hx, (nz, 1, nx)), np.broadcast_to(hz * hy, (nz, ny, 1))
        self.boundary_faces = [
            (index[0].ravel(), hy * hx, hz[0, 0, 0], c_top),
            (index[-1].ravel(), hy * hx, hz[-1, 0, 0], c_bottom),
            (index[:, 0, :].ravel(), side_y.ravel(), hy, c_sides),
            (index[:, -1, :].ravel(), side_y.ravel(), hy, c_sides),
            (index[:, :, 0].ravel(), side_x.ravel(), hx, c_sides),
            (index[:, :, -1].ravel(), side_x.ravel(), hx, c_sides),
        ]
        k = kappa.ravel()
        rows, cols, values = [], [], []
        diagonal = (sigma_a * grid.cell_volumes).ravel()
        for lower, upper, area, h_lower, h_upper in self.faces:
            a, b = index[lower].ravel(), index[upper].ravel()
            conductance = face_conductance(kappa[lower], kappa[upper], area, h_lower, h_upper)[0].ravel()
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

    def solve(self, rhs: np.ndarray, tolerance: float = CG_TOLERANCE, initial: np.ndarray | None = None) -> np.ndarray:
        """M^{-1} rhs for rhs [n_cells, n]: a direct solve for small grids, else conjugate gradients
        preconditioned by a column-relaxing multigrid V-cycle (:mod:`sssfab.diffusion.multigrid`), all right-hand
        sides at once, each to |M x - rhs| <= tolerance |rhs|, starting from ``initial`` (as rhs; default 0,
        :meth:`sssfab.diffusion.multigrid.ColumnMultigrid.solve`; the direct solve needs none)."""
        if self.kappa.size <= DIRECT_SOLVE_CELLS:
            if not hasattr(self, "_lu"):
                self._lu = scipy.sparse.linalg.splu(self.matrix)
            return self._lu.solve(rhs)
        return self.multigrid().solve(rhs, tolerance, initial=initial)[0]

    def multigrid(self):
        """The (cached) :class:`sssfab.diffusion.multigrid.ColumnMultigrid` of the matrix."""
        if not hasattr(self, "_multigrid"):
            from .multigrid import ColumnMultigrid

            self._multigrid = ColumnMultigrid(self.matrix, self.grid.shape)
        return self._multigrid


@dataclass(frozen=True)
class ColumnSources:
    """The source of a light on each top pixel, which is also the detector of that pixel, per column.

    Each array is [nz, ny * nx] (cell z of the column under flat pixel y * nx + x):
    ``weights`` b[z] (dimensionless), and their derivatives in the column's cells
    (module docstring, "Objective and gradient"): ``d_kappa`` = db[z]/dkappa[z] (mm^-1),
    ``d_sigma_a`` = db[z]/dsigma_a[z] (mm), ``d_depth`` = db[z']/dkappa[z] / b[z'] for every
    z' > z (mm^-1).
    """

    weights: np.ndarray
    d_kappa: np.ndarray
    d_sigma_a: np.ndarray
    d_depth: np.ndarray


def _optical_depths(kappa: np.ndarray, sigma_a: np.ndarray, hz: np.ndarray):
    """sigma_t' = 1 / (3 kappa) (mm^-1), alpha' = 1 - 3 kappa sigma_a and the optical depth of each
    cell's top face, tau_z = sum_{z' < z} hz_z' sigma_t'_z', all [nz, ny * nx], of one channel's kappa and
    sigma_a [nz, ny, nx] (mm, mm^-1) on layers of cells hz [nz, 1] (mm) deep."""
    nz = kappa.shape[0]
    kappa = kappa.reshape(nz, -1)
    albedo = 1.0 - 3.0 * kappa * sigma_a.reshape(nz, -1)
    if np.any(albedo <= 0):
        raise ValueError("3 kappa sigma_a must be below 1 in every cell (a positive reduced scattering coefficient)")
    sigma_t = 1.0 / (3.0 * kappa)
    tau = np.concatenate([np.zeros((1, kappa.shape[1])), np.cumsum(sigma_t * hz, axis=0)[:-1]])
    return sigma_t, albedo, tau


def source_normalisation(albedo: np.ndarray, eta: float):
    """nu and dnu/dalpha' of the source and detector weights for reduced albedos ``albedo`` (0 < alpha' <= 1).

    nu^2 = R_t (2 + x)^2 (1 + a x) / (3 (1 + 4 a + a x)), x = sqrt(3 (1 - alpha')), a = 2 c / 3,
    R_t the half-space total of radiative transfer (:func:`sssfab.transport.semi_infinite_total`,
    module docstring, "Normalisation"). The slope is infinite at alpha' = 1 (x = 0), like that of R_t.
    """
    a = 2.0 * lambertian_boundary_coefficient(eta) / 3.0
    x = np.sqrt(3.0 * (1.0 - albedo))
    total = transport.semi_infinite_total(albedo, eta)
    nu = (2.0 + x) * np.sqrt(total * (1.0 + a * x) / (3.0 * (1.0 + 4.0 * a + a * x)))
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = -1.5 / x  # dx/dalpha'
        d_log_nu = (0.5 * transport.semi_infinite_slope(albedo, eta) / total
                    + (1.0 / (2.0 + x) + 0.5 * a / (1.0 + a * x) - 0.5 * a / (1.0 + 4.0 * a + a * x)) * dx)
        return nu, nu * d_log_nu


def column_sources(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries,
                   gains: np.ndarray | None = None) -> ColumnSources:
    """The weights b[z] = nu(alpha'_z) e^{-2 tau_z} (1 - e^{-2 sigma_t'_z hz}) of every column (module docstring)
    for one channel's kappa, sigma_a [nz, ny, nx] (mm, mm^-1), each column's times its gain ``gains`` [ny, nx]
    (:mod:`sssfab.diffusion.normalisation`; constants here: default 1)."""
    hz = grid.hz[:, None]
    sigma_t, albedo, tau = _optical_depths(kappa, sigma_a, hz)
    nu, d_nu = source_normalisation(albedo, boundaries.eta)
    if gains is not None:
        nu, d_nu = nu * np.ravel(gains), d_nu * np.ravel(gains)
    reach = np.exp(-2.0 * tau)
    share = -np.expm1(-2.0 * sigma_t * hz)
    weights = nu * reach * share
    kappa = kappa.reshape(weights.shape)
    sigma_a = sigma_a.reshape(weights.shape)
    # d sigma_t'/d kappa = -3 sigma_t'^2, d alpha'/d kappa = -3 sigma_a, d alpha'/d sigma_a = -3 kappa.
    d_kappa = -3.0 * sigma_a * d_nu * reach * share - 6.0 * hz * sigma_t**2 * nu * reach * (1.0 - share)
    d_sigma_a = -3.0 * kappa * d_nu * reach * share
    return ColumnSources(weights, d_kappa, d_sigma_a, 6.0 * hz * sigma_t**2)


def channel_gains(gains: np.ndarray | None, channel: int) -> np.ndarray | None:
    """Channel ``channel`` of source gains [ny, nx, 3] (None: none)."""
    return None if gains is None else gains[..., channel]


def lights_rhs(sources: ColumnSources | Operator, lights: np.ndarray) -> np.ndarray:
    """Right-hand sides [n_cells, n_lights] of unit-power lights on top pixels ``lights`` (flat y*nx+x), from
    the :func:`column_sources` of an operator (computed here when the operator itself is given)."""
    if isinstance(sources, Operator):
        sources = column_sources(sources.kappa, sources.sigma_a, sources.grid, sources.boundaries)
    nz, n_pixels = sources.weights.shape
    rhs = np.zeros((nz, n_pixels, len(lights)))
    rhs[:, lights, np.arange(len(lights))] = sources.weights[:, lights]
    return rhs.reshape(nz * n_pixels, len(lights))


def _emergent(sources: ColumnSources, phi: np.ndarray) -> np.ndarray:
    """R'_d [n_pixels, n_lights] (mm^-2): every pixel's detector b_o applied to the fields phi [n_cells, n_lights]."""
    nz, n_pixels = sources.weights.shape
    return np.einsum("zo,zoi->oi", sources.weights, phi.reshape(nz, n_pixels, -1))


def _source_gradient(sources: ColumnSources, weight: np.ndarray):
    """sum_z weight[z] db[z]/dkappa(v) and db[z]/dsigma_a(v) for every cell v of every column ([nz, n_pixels] each)."""
    weighted = weight * sources.weights
    below = np.cumsum(weighted[::-1], axis=0)[::-1] - weighted  # sum over z' > z of weight b
    return weight * sources.d_kappa + sources.d_depth * below, weight * sources.d_sigma_a


class GradientSum:
    """dE/dkappa and dE/dsigma_a of one channel's operator, summed over pairs of fields (module docstring,
    "Objective and gradient"); a field may hold the lights of several columns (a probing pattern).

    :meth:`add` takes the forward and adjoint fields phi, psi [n_cells, n], dE/dR' [n_pixels, n] at
    every detector pixel, and the lit columns of each of the n fields; :meth:`result` adds the
    source and detector terms and returns the sums [nz, ny, nx].
    """

    def __init__(self, operator: Operator):
        self.operator = operator
        shape = operator.grid.shape
        k = operator.kappa
        self.kappa, self.sigma_a = np.zeros(shape), np.zeros(shape)
        self.source_weight = np.zeros((shape[0], shape[1] * shape[2]))  # what multiplies each column's b
        # Per axis, dC/dkappa of each face for its lower and its upper cell (:func:`face_conductance`).
        self.face_derivatives = []
        for lower, upper, area, h_lower, h_upper in operator.faces:
            _, d_lower, d_upper = face_conductance(k[lower], k[upper], area, h_lower, h_upper)
            self.face_derivatives.append((lower, upper, d_lower, d_upper))
        # Per boundary face, its cells and dG/dkappa of each.
        flat_k = k.ravel()
        self.boundary_derivatives = [(cells, _conductance(flat_k[cells], area, length, c)[1])
                                     for cells, area, length, c in operator.boundary_faces]

    def add(self, phi: np.ndarray, psi: np.ndarray, d_response: np.ndarray, lit: list[np.ndarray]) -> None:
        op = self.operator
        shape = op.grid.shape + (phi.shape[1],)
        grid_phi, grid_psi = phi.reshape(shape), psi.reshape(shape)
        for lower, upper, d_lower, d_upper in self.face_derivatives:  # M's faces
            product = np.einsum("...j,...j->...", grid_phi[upper] - grid_phi[lower], grid_psi[upper] - grid_psi[lower])
            self.kappa[lower] -= d_lower * product
            self.kappa[upper] -= d_upper * product
        flat_kappa = self.kappa.reshape(-1)
        for cells, derivative in self.boundary_derivatives:  # the cells of one face are distinct
            flat_kappa[cells] -= derivative * np.einsum("ij,ij->i", psi[cells], phi[cells])
        self.sigma_a -= op.grid.cell_volumes * np.einsum("ij,ij->i", psi, phi).reshape(op.grid.shape)
        # Column c's b is the light at c (weighted by its field's psi) and the detector at c (weighted by
        # every field's dE/dR' at c times that field's phi).
        columns = self.source_weight.shape + (phi.shape[1],)
        phi, psi = phi.reshape(columns), psi.reshape(columns)
        self.source_weight += np.einsum("zoi,oi->zo", phi, d_response)
        for field, lights in enumerate(lit):
            self.source_weight[:, lights] += psi[:, lights, field]

    def result(self, sources: "ColumnSources") -> tuple[np.ndarray, np.ndarray]:
        """(dE/dkappa, dE/dsigma_a) [nz, ny, nx] of everything added."""
        source_k, source_s = _source_gradient(sources, self.source_weight)
        shape = self.operator.grid.shape
        return self.kappa + source_k.reshape(shape), self.sigma_a + source_s.reshape(shape)


def _face_slices(axis: int) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    """Index tuples of the lower and the upper cell of every interior face along ``axis`` of [nz, ny, nx]."""
    lower, upper = [slice(None)] * 3, [slice(None)] * 3
    lower[axis], upper[axis] = slice(0, -1), slice(1, None)
    return tuple(lower), tuple(upper)


def _window_gather(grid: Grid, window: int, lights: np.ndarray | None = None):
    """For each light pixel (flat indices; default all), the flat indices of its window's pixels and a mask of
    those inside the grid, each [n_lights, 2W+1, 2W+1] (:func:`sssfab.bssrdf.window_gather`)."""
    return window_gather(grid.shape[1:], window, lights)


def responses(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, window: int,
              boundaries: Boundaries = Boundaries(), gains: np.ndarray | None = None) -> np.ndarray:
    """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2): R'_d of a unit light at each pixel over its window.

    kappa, sigma_a: [nz, ny, nx, 3] (mm, mm^-1); ``gains`` [ny, nx, 3]: the columns' source gains
    (:mod:`sssfab.diffusion.normalisation`), default 1. Entries outside the volume are 0.
    """
    _, ny, nx = grid.shape
    flat, inside = _window_gather(grid, window)
    lights = np.arange(ny * nx)
    out = np.zeros((ny * nx,) + flat.shape[1:] + (CHANNELS,))
    for c in range(CHANNELS):
        operator = Operator(kappa[..., c], sigma_a[..., c], grid, boundaries)
        sources = column_sources(operator.kappa, operator.sigma_a, grid, boundaries, channel_gains(gains, c))
        emergent = _emergent(sources, operator.solve(lights_rhs(sources, lights)))  # [pixel o, light i]
        out[..., c] = np.where(inside, emergent[flat, lights[:, None, None]], 0.0)
    return out.reshape(ny, nx, *flat.shape[1:], CHANNELS)


def objective_and_gradient(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, target: np.ndarray,
                           boundaries: Boundaries = Boundaries(), gains: np.ndarray | None = None):
    """E (Eq. 3 over the windows of ``target`` [ny, nx, 2W+1, 2W+1, 3]) and dE/dkappa, dE/dsigma_a [nz, ny, nx, 3],
    the source gains ``gains`` (as :func:`responses`) held fixed.

    sigma_a must be positive: the source normalisation's slope is infinite at sigma_a = 0.
    """
    if np.any(sigma_a <= 0):
        raise ValueError(POSITIVE_ABSORPTION)
    _, ny, nx = grid.shape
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
        sources = column_sources(op.kappa, op.sigma_a, grid, boundaries, channel_gains(gains, c))
        phi = op.solve(lights_rhs(sources, lights))
        emergent = _emergent(sources, phi)
        residual = np.where(inside, emergent[flat, columns] - target.reshape(ny * nx, *flat.shape[1:], CHANNELS)[..., c], 0.0)
        total += area**2 * float(np.sum(residual**2))
        # D(o, i) = dE/dR'(i, o) scattered back onto [pixel o, light i]; the adjoint source is sum_o D(o, i) b_o.
        d_response = np.zeros_like(emergent)
        np.add.at(d_response, (flat[inside], np.broadcast_to(columns, flat.shape)[inside]), 2.0 * area**2 * residual[inside])
        psi = op.solve((sources.weights[:, :, None] * d_response[None]).reshape(phi.shape))
        gradient = GradientSum(op)
        gradient.add(phi, psi, d_response, [np.array([light]) for light in lights])
        d_kappa[..., c], d_sigma[..., c] = gradient.result(sources)
    return total, d_kappa, d_sigma


def point_response(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, pixel: tuple[int, int],
                   boundaries: Boundaries = Boundaries(), gains: np.ndarray | None = None):
    """R'_d [ny, nx, 3] (mm^-2) of one unit-power light at ``pixel`` (y, x), and the power balance
    (``gains`` as :func:`responses`; the balance is of the physical source, which has none).

    Returns (response, balance) where balance [3] holds, per channel, the reflected
    (the response's total), absorbed and lost (through the bottom and sides) power,
    the last two from the light's physical first interactions and their diffusion
    (module docstring, "Power balance"): 1 where the detector agrees with the flux
    the diffusion lets out through the top.
    """
    nz, ny, nx = grid.shape
    light = pixel[0] * nx + pixel[1]
    out = np.zeros((ny * nx, CHANNELS))
    balance = np.zeros(CHANNELS)
    for c in range(CHANNELS):
        op = Operator(kappa[..., c], sigma_a[..., c], grid, boundaries)
        sources = column_sources(op.kappa, op.sigma_a, grid, boundaries, channel_gains(gains, c))
        out[:, c] = _emergent(sources, op.solve(lights_rhs(sources, np.array([light]))))[:, 0]
        hz = grid.hz
        sigma_t, albedo, tau = (value[:, light] for value in _optical_depths(op.kappa, op.sigma_a, hz[:, None]))
        interacting = np.exp(-tau) * -np.expm1(-sigma_t * hz)  # first interactions per cell
        scattered = np.zeros((nz, ny * nx, 1))
        scattered[:, light, 0] = albedo * interacting
        phi = op.solve(scattered.reshape(-1, 1))[:, 0]
        k = op.kappa.ravel()
        lost = sum(float(np.sum(_conductance(k[cells], area, length, cb)[0] * phi[cells]))
                   for cells, area, length, cb in op.boundary_faces[1:])
        lost += float(np.exp(-tau[-1] - sigma_t[-1] * hz[-1]))  # unscattered through the bottom
        absorbed = (float(np.sum(op.sigma_a * grid.cell_volumes * phi.reshape(grid.shape)))
                    + float(np.sum((1.0 - albedo) * interacting)))
        balance[c] = float(np.sum(out[:, c])) * grid.pixel_area + absorbed + lost
    return out.reshape(ny, nx, CHANNELS), balance

