"""Column gains: each column's sources and detectors scaled so that its laterally integrated total is the
layered model's (radiative transfer at k = 0).

Why. The source weights' nu (:mod:`sssfab.diffusion.reference`, "Normalisation") gives a half-space of one
material the total of radiative transfer, but a stack is not a half-space: where a layer is absorbing or thin,
diffusion's own transport through it is off. Laterally uniform, a 1 mm top layer of reduced albedo 0.94 over a
white core reflects 5 percent less in the engine than by radiative transfer, random stacks of the materials'
ranges -0.6 to +1.6 percent (``tests/test_normalisation.py``). The layered model (:mod:`sssfab.optics`, "Totals
from radiative transfer") has its totals from adding-doubling, so the gamut and the engine would disagree by
that much about the same stack.

What. For column c of one channel let

* R_1D be the engine's own total of the column made laterally uniform: the k = 0 problem of its cells,
  per unit area, T x = b with T the column's z faces, absorption sigma_a hz and top and bottom faces of
  :class:`sssfab.diffusion.reference.Operator` (the lateral faces carry nothing when every column is the same),
  so R_1D = b^T T^-1 b for the column's weights b;
* R_L the total of radiative transfer of the column's layers, which the layered model's profiles are scaled
  to (:mod:`sssfab.optics`, "Totals from radiative transfer"; adding-doubling, :func:`layered_totals`).

The column's weights become g_c b with g_c = sqrt(R_L / R_1D). A laterally uniform volume then reflects
g^2 R_1D = R_L over its whole face, less what its sides take; a column's source and its detector get the same
factor, so the responses stay reciprocal, and in a heterogeneous volume each column keeps the correction its
own stack needs. On the Monte Carlo step with that absorbing top layer (``tests/test_diffusion_montecarlo.py``)
the lights' totals are -0.7 to +0.9 percent from Monte Carlo with the gains, -2.8 to +0.3 without.

The gains are constants of the sources: the engine's gradient holds them fixed. An optimisation fixes them at
its start volume, as it does the window and the probing spacing
(:class:`sssfab.diffusion.engine.DepthObjective`), so E stays one smooth function of the depths with an exact
gradient; each volume that is evaluated on its own (a texture round's start, the evaluation) gets its own.
The layered model has a black, index-matched backing: a volume on an air bottom has no gains.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from .. import optics, transport
from ..volume import LayeredVolume
from .reference import Boundaries, Grid, _conductance, column_sources, face_conductance

COLUMNS_PER_CHUNK = 512  # columns whose layer matrices are held at once (about 80 MB for 3 layers)


def layered_totals(volume: LayeredVolume, materials, eta: float = 1.5) -> np.ndarray:
    """The total reflectance [Ny, Nx, 3] of radiative transfer of every column of ``volume``: the adding-doubling
    of :mod:`sssfab.transport` over the column's layers (their matrices interpolated in thickness,
    :func:`sssfab.transport.slab_matrices`; absent layers none), the air (index ``eta``) above and a black backing
    below. ``materials``: the :class:`sssfab.material.Material` of each index of ``volume.materials``."""
    n_layers = volume.materials.shape[2]
    index = volume.materials.reshape(-1, n_layers)
    thickness = np.where(index >= 0, np.diff(volume.boundaries, axis=-1).reshape(index.shape), 0.0)
    stacks, column_stack = np.unique(np.concatenate([index, thickness], axis=1), axis=0, return_inverse=True)
    index, thickness = stacks[:, :n_layers].astype(int), stacks[:, n_layers:]
    n = len(transport.quadrature(eta)[0])
    totals = np.zeros((len(stacks), 3))
    for start in range(0, len(stacks), COLUMNS_PER_CHUNK):
        part = slice(start, start + COLUMNS_PER_CHUNK)
        chunk_index, chunk_thickness = index[part], thickness[part]
        reflect = np.zeros(chunk_index.shape + (3, n, n))
        transmit = np.broadcast_to(np.eye(n), reflect.shape).copy()  # absent layers: none
        for material in np.unique(chunk_index[chunk_index >= 0]):
            where = chunk_index == material
            reflect[where], transmit[where] = transport.slab_matrices(
                materials[material].sigma_a, materials[material].sigma_s_prime, chunk_thickness[where], eta)
        totals[part] = transport.stack_total(reflect, transmit, eta)
    return totals[column_stack.ravel()].reshape(volume.materials.shape[:2] + (3,))


def column_totals(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries) -> np.ndarray:
    """R_1D [ny * nx] of one channel (module docstring): each column's total made laterally uniform, from its
    cells' kappa, sigma_a [nz, ny, nx] (mm, mm^-1) and weights (:func:`sssfab.diffusion.reference.column_sources`)."""
    nz = grid.shape[0]
    hz = grid.hz[:, None]
    k, s = kappa.reshape(nz, -1), sigma_a.reshape(nz, -1)
    coupling = face_conductance(k[:-1], k[1:], 1.0, hz[:-1], hz[1:])[0]  # [nz - 1, columns], per unit area
    diagonal = s * hz
    diagonal[:-1] += coupling
    diagonal[1:] += coupling
    diagonal[0] += _conductance(k[0], 1.0, hz[0], optics.lambertian_boundary_coefficient(boundaries.eta))[0]
    diagonal[-1] += _conductance(k[-1], 1.0, hz[-1], boundaries.coefficient(boundaries.bottom))[0]
    # One tridiagonal system per column, the columns' cells contiguous (column-major over [nz, columns]).
    off = np.vstack([coupling, np.zeros((1, k.shape[1]))]).T.ravel()[:-1]
    matrix = scipy.sparse.diags([-off, diagonal.T.ravel(), -off], [-1, 0, 1], format="csc")
    weights = column_sources(kappa, sigma_a, grid, boundaries).weights.T.ravel()
    return np.sum((weights * scipy.sparse.linalg.spsolve(matrix, weights)).reshape(k.shape[1], nz), axis=1)


def column_gains(volume: LayeredVolume, materials, kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid,
                 boundaries: Boundaries) -> np.ndarray:
    """g = sqrt(R_L / R_1D) [ny, nx, 3] of every column and channel (module docstring) of ``volume`` voxelised
    as kappa, sigma_a [nz, ny, nx, 3] on ``grid``."""
    if boundaries.bottom != "black":
        raise ValueError("column gains need the black backing of the layered model (boundaries.bottom 'black')")
    layered = layered_totals(volume, materials, boundaries.eta)
    own = np.stack([column_totals(kappa[..., c], sigma_a[..., c], grid, boundaries) for c in range(3)], axis=-1)
    return np.sqrt(layered / own.reshape(layered.shape))
