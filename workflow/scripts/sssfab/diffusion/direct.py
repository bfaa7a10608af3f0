"""Direct solves for every light at once: block elimination of the diffusion matrix in depth (small volumes).

The matrix M of one channel (:mod:`sssfab.diffusion.reference`, on a grid of
nz layers of n = ny nx cells) is block tridiagonal in depth: the block A_z of
layer z holds its lateral faces, absorption and boundary faces (the layer's
5-point matrix), and layer z couples to layer z + 1 through the diagonal
matrix C_z of the conductances of the z faces between them (M_{z,z+1} = -C_z).
Eliminating the layers from the bottom up factors M = U D U^T with
D = diag(S_z) and U unit upper block bidiagonal, U_{z,z+1} = -C_z S_{z+1}^-1:

    S_{nz-1} = A_{nz-1},   S_z = A_z - C_z S_{z+1}^-1 C_z

(check: (U D U^T)_zz = S_z + C_z S_{z+1}^-1 C_z = A_z, (U D U^T)_{z,z+1} = -C_z).
The lights' sources are B = [B_z], B_z = diag(b_z) (the source of the light at
pixel o, and the detector of o, lie in column o: :func:`reference.column_sources`),
so with G = U^-1 B, i.e. G_{nz-1} = B_{nz-1}, G_z = B_z + C_z S_{z+1}^-1 G_{z+1},
the response of every light at every detector is

    R' = B^T M^-1 B = G^T D^-1 G = sum_z G_z^T S_z^-1 G_z,   R'[o, i] = R'_d(x_i, x_o),

and the fields X = M^-1 B follow top down: X_0 = S_0^-1 G_0,
X_{z+1} = S_{z+1}^-1 (G_{z+1} + C_z X_z). The sources fall as exp(-2 tau) with
depth; the layers below the last one where some column's weight exceeds
``SOURCE_CUTOFF`` of the largest hold none (their share of any response is
below that; on the 32 x 32 mill marble's initial volume the responses move
by 7e-10 of the largest against a cutoff of 1e-12, with 11 source layers
instead of 13 of 23, a quarter faster), so G starts there and only the
layers above carry matrix products. Each layer costs one Cholesky factorisation and inverse of a dense
n x n matrix (LAPACK potrf, potri; only their lower triangles are formed and
used): volumes of up to a couple of thousand columns, where the probed
iterative solves of :mod:`sssfab.diffusion.probing` would solve every light
alone, become a few seconds per channel.

Gradient. With D[o, i] = dE/dR'[o, i] the adjoint fields are Psi = M^-1 B D = X D,
and dE/dp is the sum over the lights of the terms of
:class:`reference.GradientSum` (the face products of X and Psi, absorption, the
boundary faces, and the sources and detectors of the columns), evaluated here
in chosen cell layers only (the depth gradient needs only the cells its
boundaries cross): the fields X are formed down to the layer below the
deepest of them, the adjoint fields only in and next to them, and the
sources' terms (in the layers that hold sources) need only rows of X, as
Psi[c, c] + (X D^T)[c, c] = sum_i X[c, i] (D + D^T)[i, c].
"""

from __future__ import annotations

import numpy as np
import scipy.linalg.blas as blas
import scipy.linalg.lapack as lapack

from ..bssrdf import window_gather
from .multigrid import Stencil
from .reference import (
    CHANNELS,
    Boundaries,
    Grid,
    Operator,
    _conductance,
    _source_gradient,
    channel_gains,
    column_sources,
    face_conductance,
)

SOURCE_CUTOFF = 1e-6  # relative source weight below which a layer holds no source


class LayeredFactor:
    """The block elimination of one channel's matrix, the responses of all its lights, and their fields.

    ``kappa``, ``sigma_a``: [nz, ny, nx] (mm, mm^-1); ``gains`` [ny, nx]: the columns' source gains
    (:mod:`sssfab.diffusion.normalisation`, default 1); ``keep``: the layers z <
    keep whose S_z^-1 are kept for :meth:`fields` (at least those holding sources and the one below, if any
    are kept). In float64: single precision is no faster here, its factorisations meeting subnormal numbers.
    """

    def __init__(self, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries, keep: int = 0,
                 gains: np.ndarray | None = None):
        self.grid = grid
        self.operator = Operator(kappa, sigma_a, grid, boundaries)
        self.stencil = Stencil.from_matrix(self.operator.matrix, grid.shape)
        self.sources = column_sources(self.operator.kappa, self.operator.sigma_a, grid, boundaries, gains)
        nz, ny, nx = grid.shape
        self.n = ny * nx
        weights = self.sources.weights
        self.source_layers = int(np.flatnonzero(weights.max(axis=1) > SOURCE_CUTOFF * weights.max()).max()) + 1
        keep = min(nz, max(keep, self.source_layers + 1)) if keep > 0 else 0
        index = np.arange(self.n).reshape(ny, nx)
        # Lateral faces as (later, earlier) cells: entries of the lower triangle.
        self._faces = ((index[:, 1:].ravel(), index[:, :-1].ravel()), (index[1:].ravel(), index[:-1].ravel()))
        self.inverses: dict[int, np.ndarray] = {}  # z -> S_z^-1 (lower triangle), for z < keep
        self.condensed: dict[int, np.ndarray] = {}  # z -> G_z, for the layers with sources
        self.response = np.zeros((self.n, self.n), order="F")
        inverse, h = None, None
        for z in range(nz - 1, -1, -1):
            factor, info = lapack.dpotrf(self._schur(z, inverse), lower=1, clean=0, overwrite_a=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"layer {z}: the Schur complement of the diffusion matrix is not positive "
                                            f"definite (potrf info {info})")
            inverse, info = lapack.dpotri(factor, lower=1, overwrite_c=1)
            if z < keep:
                self.inverses[z] = inverse
            if z < self.source_layers:
                if h is None:
                    g = np.asfortranarray(np.diag(weights[z]))
                else:  # G_z = B_z + C_z S_{z+1}^-1 G_{z+1}
                    g = h * self._coupling(z)[:, None]
                    g[np.arange(self.n), np.arange(self.n)] += weights[z]
                h = blas.dsymm(1.0, inverse, g, side=0, lower=1)
                self.response = blas.dgemm(1.0, g, h, beta=1.0, c=self.response, trans_a=1, overwrite_c=1)
                self.condensed[z] = g

    def _coupling(self, z: int) -> np.ndarray:
        """The conductances [n] of the z faces between layers z and z + 1."""
        return self.stencil.z[z].ravel()

    def _schur(self, z: int, inverse_below: np.ndarray | None) -> np.ndarray:
        """The lower triangle of S_z = A_z - C_z S_{z+1}^-1 C_z as a new Fortran-ordered array."""
        if inverse_below is None:
            s = np.zeros((self.n, self.n), order="F")
        else:
            c = self._coupling(z)
            s = np.multiply(inverse_below, -c[:, None], order="F")
            s *= c[None, :]
        for cells, faces in zip(self._faces, (self.stencil.x[z], self.stencil.y[z])):
            s[cells] -= faces.ravel()
        diagonal = np.arange(self.n)
        s[diagonal, diagonal] += self.stencil.diagonal[z].ravel()
        return s

    def fields(self, depth: int):
        """X_z = (M^-1 B)_z [n cells, n lights] for z = 0 .. depth - 1 (``keep`` at least ``depth``)."""
        x = None
        for z in range(depth):
            rhs = self.condensed.get(z) if x is None else x * self._coupling(z - 1)[:, None]
            if x is not None and z in self.condensed:
                rhs += self.condensed[z]
            x = blas.dsymm(1.0, self.inverses[z], rhs, side=0, lower=1)
            yield x


class _Derivatives:
    """dC/dkappa of one channel's faces, per axis, and the summed dG/dkappa of each cell's boundary faces."""

    def __init__(self, operator: Operator):
        k = operator.kappa
        self.faces = [face_conductance(k[lower], k[upper], area, h_lower, h_upper)[1:]
                      for lower, upper, area, h_lower, h_upper in operator.faces]  # z, y, x: (d_lower, d_upper)
        boundary = np.zeros(k.size)
        for cells, area, length, c in operator.boundary_faces:
            boundary += np.bincount(cells, _conductance(k.ravel()[cells], area, length, c)[1], k.size)
        self.boundary = boundary.reshape(k.shape)


def _pair_products(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum over lights of a * b, per cell: rows of [n, n_lights]."""
    return np.einsum("ij,ij->i", a, b, dtype=np.float64)


def _gradients(factor: LayeredFactor, d_responses: list[np.ndarray], layers) -> list[tuple[np.ndarray, np.ndarray]]:
    """dE/dkappa, dE/dsigma_a [nz, ny, nx] of one channel's operator for each dE/dR' of ``d_responses`` ([n, n]
    each: the channels that share the operator), exact in the cell layers ``layers`` and 0 in the others (module
    docstring). The fields are formed down to the layer below the deepest of ``layers``; the adjoint fields
    Psi = X D only in and next to ``layers``; the sources' terms need only the rows of X."""
    grid = factor.grid
    nz, ny, nx = grid.shape
    layers = sorted({int(z) for z in layers if 0 <= z < nz})
    wanted = set(layers)
    adjoint = wanted | {z - 1 for z in layers} | {z + 1 for z in layers}
    depth = min(nz, max(max(layers, default=-1) + 2, factor.source_layers))
    derivatives = _Derivatives(factor.operator)
    count = len(d_responses)
    d_kappa, d_sigma = np.zeros((count,) + grid.shape), np.zeros((count,) + grid.shape)
    source_weight = np.zeros((count, nz, factor.n))
    symmetric = [d + d.T for d in d_responses]
    volumes = grid.cell_volumes[:, 0, 0]
    d_z = derivatives.faces[0]
    lateral = ((derivatives.faces[2], (slice(None), slice(0, -1)), (slice(None), slice(1, None))),  # x faces
               (derivatives.faces[1], (slice(0, -1),), (slice(1, None),)))  # y faces
    above = None  # (X, Psi per channel) of the layer above, where formed
    for z, x in enumerate(factor.fields(depth)):
        if z < factor.source_layers:  # column c's b: the light at c (its Psi) and the detector at c (D X)
            for k, d in enumerate(symmetric):
                source_weight[k, z] = _pair_products(x, d)
        psis = [x @ d for d in d_responses] if z in adjoint else None
        if z in wanted:
            grid_x = x.reshape(ny, nx, -1)
            for k, psi in enumerate(psis):
                product = _pair_products(x, psi).reshape(ny, nx)
                d_sigma[k, z] -= volumes[z] * product
                d_kappa[k, z] -= derivatives.boundary[z] * product
                grid_psi = psi.reshape(ny, nx, -1)
                for (d_lower, d_upper), lower, upper in lateral:
                    face = np.einsum("...j,...j->...", grid_x[upper] - grid_x[lower], grid_psi[upper] - grid_psi[lower])
                    d_kappa[k, z][lower] -= d_lower[z] * face
                    d_kappa[k, z][upper] -= d_upper[z] * face
        if above is not None and psis is not None and (z in wanted or z - 1 in wanted):
            for k, psi in enumerate(psis):
                face = _pair_products(x - above[0], psi - above[1][k]).reshape(ny, nx)
                if z - 1 in wanted:
                    d_kappa[k, z - 1] -= d_z[0][z - 1] * face
                if z in wanted:
                    d_kappa[k, z] -= d_z[1][z - 1] * face
        above = (x, psis) if psis is not None else None
    gradients = []
    keep = np.zeros(nz, dtype=bool)
    keep[layers] = True
    for k in range(count):
        source_k, source_s = _source_gradient(factor.sources, source_weight[k])
        d_kappa[k] += source_k.reshape(grid.shape)
        d_sigma[k] += source_s.reshape(grid.shape)
        d_kappa[k, ~keep] = 0.0
        d_sigma[k, ~keep] = 0.0
        gradients.append((d_kappa[k], d_sigma[k]))
    return gradients


def to_windows(response: np.ndarray, shape: tuple[int, int], window: int) -> np.ndarray:
    """R'[o, i] [n, n] as the local BSSRDF [ny, nx, 2W+1, 2W+1] (0 outside the volume)."""
    flat, inside = window_gather(shape, window)
    lights = np.arange(flat.shape[0])[:, None, None]
    return np.where(inside, response[flat, lights], 0.0).reshape(*shape, *flat.shape[1:])


def from_windows(windows: np.ndarray) -> np.ndarray:
    """The local BSSRDF [ny, nx, 2W+1, 2W+1] as [n, n] (o, i), 0 outside the windows."""
    ny, nx, side, _ = windows.shape
    flat, inside = window_gather((ny, nx), (side - 1) // 2)
    out = np.zeros((ny * nx, ny * nx))
    lights = np.broadcast_to(np.arange(ny * nx)[:, None, None], inside.shape)
    out[flat[inside], lights[inside]] = windows.reshape(ny * nx, side, side)[inside]
    return out


def _groups(kappa: np.ndarray, sigma_a: np.ndarray) -> list[list[int]]:
    from .probing import channel_groups

    return channel_groups(kappa, sigma_a)


def responses(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, window: int,
              boundaries: Boundaries = Boundaries(), gains: np.ndarray | None = None) -> np.ndarray:
    """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2) of :func:`reference.responses`, by direct solves."""
    _, ny, nx = grid.shape
    out = np.zeros((ny, nx, 2 * window + 1, 2 * window + 1, CHANNELS))
    for group in _groups(kappa, sigma_a):
        factor = LayeredFactor(kappa[..., group[0]], sigma_a[..., group[0]], grid, boundaries,
                               gains=channel_gains(gains, group[0]))
        out[..., group] = to_windows(factor.response, (ny, nx), window)[..., None]
    return out


def objective_and_gradient(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, target: np.ndarray,
                           boundaries: Boundaries = Boundaries(), layers=None, gains: np.ndarray | None = None):
    """E (Eq. 3 over the windows of ``target`` [ny, nx, 2W+1, 2W+1, 3], mm^-2), dE/dkappa and dE/dsigma_a
    [nz, ny, nx, 3] as :func:`reference.objective_and_gradient` (``gains`` held fixed), and the responses in the
    target's form.

    The gradients are exact in the cell layers ``layers`` (default all) and 0 in the others.
    """
    nz, ny, nx = grid.shape
    window = (target.shape[2] - 1) // 2
    area = grid.pixel_area
    _, inside = window_gather((ny, nx), window)
    d_kappa, d_sigma = np.zeros(kappa.shape), np.zeros(sigma_a.shape)
    predicted = np.zeros(target.shape)
    total = 0.0
    inside = inside.reshape(ny, nx, *inside.shape[1:])
    layers = range(nz) if layers is None else [int(z) for z in layers]
    for group in _groups(kappa, sigma_a):
        c = group[0]
        factor = LayeredFactor(kappa[..., c], sigma_a[..., c], grid, boundaries, keep=max(layers, default=0) + 2,
                               gains=channel_gains(gains, c))
        windows = to_windows(factor.response, (ny, nx), window)
        d_responses = []
        for k in group:
            residual = np.where(inside, windows - target[..., k], 0.0)
            total += area**2 * float(np.sum(residual**2))
            predicted[..., k] = windows
            d_responses.append(from_windows(2.0 * area**2 * residual))
        for k, (gk, gs) in zip(group, _gradients(factor, d_responses, layers)):
            d_kappa[..., k], d_sigma[..., k] = gk, gs
    return total, d_kappa, d_sigma, predicted
