"""Heterogeneous material mapping (paper Sec. 4.2): the volume initialisation and the optimisation of the depths.

Initialisation. Each pixel's profile P_x (:mod:`sssfab.factorize`) is fitted
by a homogeneous BSSRDF, R_x = argmin_R int (P_x(r) - R(r))^2 r dr over
semi-infinite materials (:func:`sssfab.optics.semi_infinite_profile`, :func:`fit_homogeneous`: on the pixels,
the classes of offsets weighted by their number, the discrete form of that
integral), and R_x is mapped by the gamut as a homogeneous target is: its
nearest cluster, and inside it the layout most similar to those already
assigned to the pixel's neighbours (left and above, in scanline order), by
sum_z delta(b_x(z), b_y(z)), the number of z steps at which the two columns
hold the same material (ties: the smaller error). Where every layer of a
machine must be one material across the volume (the mill cuts a layer from
one block, :attr:`sssfab.volume.Hardware.one_material_per_layer`), one material
sequence is chosen for the whole volume instead: among those the scanline
assignment and the homogeneous query (:meth:`sssfab.gamut.Gamut.query`) pick
for the pixels, the one whose best layouts (queried within it, refined)
give the smallest total error, and each pixel gets its best layout of it.

Optimisation (:func:`optimize`) minimises Eq. 3 over the inner boundary depths
h of every column, the materials fixed, with the diffusion engine's adjoint
gradient (:class:`sssfab.diffusion.engine.DepthObjective`). The constraints hold
at every iterate (:class:`Constraints`): every present layer at least m thick
(m: the machine's minimal thickness on its z grid), the top at 0 and the
bottom at the volume's thickness T, the layers in order; and on a machine
with a step limit s (a mill, whose finishing tool must cut every boundary
from both sides, :attr:`sssfab.volume.Hardware.max_boundary_step_mm`), every
boundary within s of the same boundary in the neighbouring columns, and m
larger by s (:func:`min_thickness_mm`: the tool rounds the steps). The
initial volume is brought into them by the Euclidean projection. Methods:

* ``paper`` (Table 1): Polak-Ribiere conjugate gradients, preconditioned:
  with r_t = -grad E and p_t the steepest descent of M grad E that keeps the
  constraints, beta = max(p_t . (r_t - r_{t-1}) / p_{t-1} . r_{t-1}, 0),
  d_t = p_t + beta d_{t-1}. M is diagonal, per boundary (the l-th of every
  column): the largest RMS over the columns of the first gradient's
  components divided by that boundary's. The light that reaches a boundary,
  and with it E's sensitivity to it, falls by orders of magnitude with its
  depth, so that plain CG barely moves the deep boundaries (on the
  recoverable test: 53 against 81 percent of deep boundaries within one z
  step after 600 evaluations). Then a golden-section search
  over h(lambda) = P(h_t + lambda d_t), lambda in [0, lambda_max], lambda_max
  moving no boundary more than ``max_step_mm``; P is the Euclidean projection
  onto the constraints (:meth:`Constraints.project`), so that every point the
  search tries is a valid volume. The paper sets the gradient to 0 "when the
  thickness reaches the minimal thickness constraint"; with P the same aim,
  a descent that keeps the constraints, is met by projecting -M grad E onto
  their tangent cone, p_t = (P(h_t - tau M grad E) - h_t) / tau for a small tau:
  at one layer at the minimum this is the paper's rule for the boundary that
  would thin it alone, and where both of its boundaries would, it slides the
  layer instead of stopping both (tests: quadratic problems with active
  constraints reach their known minima).
* ``ccsaq``, ``mma`` (nlopt's LD_CCSAQ, LD_MMA: conservative convex separable
  approximations), for machines without a step limit, on a reparametrisation
  in which the per-column constraints are bounds: per column of K present
  layers with slack S = T - K m, the layers' excess thicknesses s_j = t_j - m
  are a stick broken by u in [0, 1]^(K-1), s_j = u_j (S - sum_{i<j} s_i) and
  s_{K-1} the rest, so that every u in the box is a valid column and every
  valid column has one u (:class:`StickBreaking`); the gradient follows by
  the chain rule.

Every diffusion evaluation (an objective, or an objective with its gradient)
is counted; each iteration is logged (E, Eq. 5, the largest boundary move,
the evaluations so far, the time) and, with a checkpoint path, written there,
so that a run that is stopped resumes from its last iterate. At the end the
depths are quantised to the z grid (:func:`quantize`) and every constraint is
checked (:func:`check_constraints`): a volume that breaks one is refused,
naming the constraint and the column.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import nlopt
import numpy as np
from sklearn.neighbors import NearestNeighbors

from . import config, io, optics
from .bssrdf import CHANNELS, PixelProfiles, WindowClasses, pixel_windows
from .calibration import SIGMA_A_BOUNDS, SIGMA_S_PRIME_BOUNDS
from .gamut import Gamut, HomogeneousSettings, material_sequences, relative_errors
from .logs import Progress
from .volume import Hardware, LayeredVolume, free_boundaries

LOG = logging.getLogger(__name__)

METHODS = ("paper", "ccsaq", "mma")
FIT_GRID = 96  # table points per decade-spanning axis of the homogeneous fit's start
FIT_ITERATIONS = 20  # Levenberg-Marquardt steps of the homogeneous fit at most
FIT_STEP = 1e-7  # the fit stops when no pixel's step moves log sigma_a or log sigma_s' more
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
PROBE_MM = 1e-3  # the move (mm) that probes the constraints' tangent cone for the descent direction


@dataclass(frozen=True)
class MappingSettings:
    """The config's ``mapping`` section: how the depths are optimised (module docstring)."""

    method: str
    max_iterations: int
    max_evaluations: int
    tolerance: float
    max_step_mm: float
    line_search_steps: int

    @classmethod
    def from_config(cls, section: dict) -> "MappingSettings":
        return cls(**config.with_defaults("mapping", section))

    def hardware_problems(self, hardware: Hardware) -> list[str]:
        """Why this method cannot keep ``hardware``'s constraints: the nlopt methods' bounds are per column."""
        if self.method != "paper" and hardware.max_boundary_step_mm is not None:
            return [f"mapping.method = {self.method!r} keeps only per-column constraints, not "
                    f"hardware.max_boundary_step_mm = {hardware.max_boundary_step_mm} mm; use method: paper"]
        return []


# --------------------------------------------------------------------------- the homogeneous fit


@dataclass(frozen=True)
class HomogeneousFit:
    """Per pixel the semi-infinite material whose pixel-averaged profile best fits its profile (mm^-1, [Ny, Nx, 3]),
    and the fit's relative misfit [Ny, Nx, 3] (weighted L2 over the classes, relative to the profile)."""

    sigma_a: np.ndarray
    sigma_s_prime: np.ndarray
    misfit: np.ndarray


def _block_classes(sigma_a: np.ndarray, sigma_s_prime: np.ndarray, eta: float, classes: WindowClasses,
                    pitch_mm: float) -> np.ndarray:
    """The pixel-averaged semi-infinite profile [..., n_classes] of one channel's coefficients (any shape)."""
    a, s = np.asarray(sigma_a)[..., None], np.asarray(sigma_s_prime)[..., None]
    return pixel_windows(lambda r: optics.semi_infinite_profile(a, s, r, eta), classes, pitch_mm)[..., 0]


def fit_homogeneous(profiles: PixelProfiles, eta: float) -> HomogeneousFit:
    """The homogeneous fit of every pixel's profile (module docstring), per channel.

    In x = (log sigma_a, log sigma_s') within the calibration's bounds: the best
    point of a table over the bounds starts a Levenberg-Marquardt minimisation
    of sum_c n_c (P[c] - R_dipole[c](x))^2 (n_c the offsets of class c), with
    finite-difference derivatives, until no profile's step exceeds ``FIT_STEP``. Equal profiles are fitted
    once.
    """
    classes, pitch = profiles.classes, profiles.pitch_mm
    weight = classes.count.astype(float)
    flat = profiles.values.transpose(0, 1, 3, 2).reshape(-1, len(classes.classes))  # [pixels x channels, classes]
    unique, inverse = np.unique(flat, axis=0, return_inverse=True)
    lower = np.log([SIGMA_A_BOUNDS[0], SIGMA_S_PRIME_BOUNDS[0]])
    upper = np.log([SIGMA_A_BOUNDS[1], SIGMA_S_PRIME_BOUNDS[1]])
    axes = [np.linspace(lo, hi, FIT_GRID) for lo, hi in zip(lower, upper)]
    grid_a, grid_s = (values.ravel() for values in np.meshgrid(*axes, indexing="ij"))
    table = _block_classes(np.exp(grid_a), np.exp(grid_s), eta, classes, pitch)  # [table, classes]

    def misfit(models):
        return np.sum(weight * (models - unique) ** 2, axis=-1)

    scaled = np.sqrt(weight)
    # The table point of least misfit: the nearest in the metric of the weights (scikit-learn works in chunks,
    # where the whole distance matrix would take some 7 GB at 130 x 130).
    nearest = NearestNeighbors(n_neighbors=1, algorithm="brute").fit(table * scaled)
    x = np.stack([grid_a, grid_s], axis=1)[nearest.kneighbors(unique * scaled, return_distance=False)[:, 0]]
    damping = np.full(len(unique), 1e-3)
    model = _block_classes(np.exp(x[:, 0]), np.exp(x[:, 1]), eta, classes, pitch)
    current = misfit(model)
    step = 1e-6
    for _ in range(FIT_ITERATIONS):
        jacobian = np.stack([(_block_classes(np.exp(x[:, 0] + step * (k == 0)), np.exp(x[:, 1] + step * (k == 1)),
                                              eta, classes, pitch) - model) / step for k in range(2)], axis=-1)
        j = jacobian * scaled[None, :, None]
        residual = (unique - model) * scaled
        normal = np.einsum("fck,fcl->fkl", j, j)
        gradient = np.einsum("fck,fc->fk", j, residual)
        # Marquardt's scaling (the damping times the normal matrix's diagonal): the albedo's direction is far
        # flatter than sigma_tr's, and a damping of the trace would freeze it.
        diagonal = np.einsum("fkk->fk", normal)[..., None] * np.eye(2) + 1e-300
        trial = x + np.linalg.solve(normal + damping[:, None, None] * diagonal, gradient[..., None])[..., 0]
        trial = np.clip(trial, lower, upper)
        if np.max(np.abs(trial - x)) < FIT_STEP:
            break
        trial_model = _block_classes(np.exp(trial[:, 0]), np.exp(trial[:, 1]), eta, classes, pitch)
        value = misfit(trial_model)
        better = value < current
        x = np.where(better[:, None], trial, x)
        model = np.where(better[:, None], trial_model, model)
        current = np.where(better, value, current)
        damping = np.where(better, damping / 3.0, damping * 4.0)
    relative = np.sqrt(current / np.maximum(misfit(np.zeros_like(unique)), 1e-300))
    ny, nx = profiles.shape
    shape = (ny, nx, CHANNELS)
    return HomogeneousFit(np.exp(x[inverse, 0]).reshape(shape), np.exp(x[inverse, 1]).reshape(shape),
                          relative[inverse].reshape(shape))


# --------------------------------------------------------------------------- initialisation


@dataclass(frozen=True)
class Initialization:
    """The initial volume, the gamut's layouts it was made of [Ny, Nx, N_l, 2] (material, z steps; the volume's
    boundaries are theirs brought within the machine's step limit, if it has one), their errors (Eq. 5 against
    the pixels' homogeneous fits, in the gamut's spectral space), the error above which a pixel is out of the
    gamut (``homogeneous.warn_relative_error``) and, for a machine of one material per layer, the material
    sequence chosen for the volume."""

    volume: LayeredVolume
    fit: HomogeneousFit
    layouts: np.ndarray
    errors: np.ndarray
    warn_relative_error: float
    sequence: tuple[str, ...] | None
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        outside = self.errors > self.warn_relative_error
        return {
            "warnings": list(self.warnings),
            "out_of_gamut": {"share": float(outside.mean()), "pixels": int(outside.sum()),
                             "threshold": self.warn_relative_error},
            "sequence": list(self.sequence) if self.sequence is not None else None,
            "gamut_relative_error": {"median": float(np.median(self.errors)), "max": float(np.max(self.errors))},
            "fit_relative_misfit": {"median": float(np.median(self.fit.misfit)), "max": float(np.max(self.fit.misfit))},
            "sigma_a_range": [self.fit.sigma_a.min(axis=(0, 1)).tolist(), self.fit.sigma_a.max(axis=(0, 1)).tolist()],
            "sigma_s_prime_range": [self.fit.sigma_s_prime.min(axis=(0, 1)).tolist(),
                                    self.fit.sigma_s_prime.max(axis=(0, 1)).tolist()],
        }


def _spectra(gamut: Gamut, fit: HomogeneousFit) -> np.ndarray:
    """The embedded spectra [n_pixels, D] of the pixels' fitted semi-infinite materials."""
    slab = optics.slab_responses(fit.sigma_a.reshape(-1, CHANNELS), fit.sigma_s_prime.reshape(-1, CHANNELS), np.inf,
                                 gamut.space.k, gamut.eta, air_facing=True)
    return gamut.space.embed(slab.r_beam)


def _materials_by_step(layouts: np.ndarray, total_steps: int) -> np.ndarray:
    """The material at each z step [n, total_steps] of layouts [n, N_l, 2]."""
    ends = np.cumsum(layouts[..., 1], axis=-1)
    steps = np.arange(total_steps)
    layer = np.sum(steps[None, :, None] >= ends[:, None, :], axis=-1)  # [n, steps]
    layer = np.minimum(layer, layouts.shape[1] - 1)
    return np.take_along_axis(layouts[..., 0], layer, axis=1)


def scanline_assignment(gamut: Gamut, spectra: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel (scanline order) a layout of its nearest cluster, the one most similar to its left and upper
    neighbours' (module docstring): final-set indices [n] and their Eq. 5 errors [n]."""
    ny, nx = shape
    nearest = gamut.nearest_clusters(spectra, 1)[:, 0]
    steps = _materials_by_step(gamut.final_layouts, gamut.hardware.total_steps)
    chosen = np.empty(ny * nx, dtype=np.int64)
    errors = np.empty(ny * nx)
    for pixel in range(ny * nx):
        y, x = divmod(pixel, nx)
        members = gamut.cluster_members(nearest[pixel])
        error = relative_errors(spectra[pixel], gamut.final_exact[members])
        neighbours = [chosen[pixel - 1]] * (x > 0) + [chosen[pixel - nx]] * (y > 0)
        similarity = sum(np.sum(steps[members] == steps[n], axis=1) for n in neighbours) if neighbours else 0
        best = np.lexsort((error, -np.asarray(similarity) * np.ones(len(members))))[0]
        chosen[pixel], errors[pixel] = members[best], error[best]
    return chosen, errors


def initialize(profiles: PixelProfiles, gamut: Gamut, settings: HomogeneousSettings) -> Initialization:
    """The initial volume of ``profiles`` on the gamut's machine (module docstring)."""
    hardware = gamut.hardware
    ny, nx = profiles.shape
    started = time.perf_counter()
    fit = fit_homogeneous(profiles, gamut.eta)
    LOG.info("homogeneous fit of %d pixels in %.1f s: relative misfit median %.3g, max %.3g", ny * nx,
             time.perf_counter() - started, np.median(fit.misfit), np.max(fit.misfit))
    spectra = _spectra(gamut, fit)
    chosen, errors = scanline_assignment(gamut, spectra, (ny, nx))
    layouts = gamut.final_layouts[chosen]
    sequence = None
    if hardware.one_material_per_layer:
        codes = material_sequences(gamut.final_layouts, len(gamut.materials))
        queried, _ = gamut.query(spectra, settings.n_probe, settings.n_starts)
        candidates = np.unique(np.concatenate([codes[chosen], material_sequences(queried, len(gamut.materials))]))
        norms = np.sum(spectra**2, axis=1)
        best = None
        for code in candidates:
            found, found_errors = gamut.query(spectra, settings.n_probe, settings.n_starts, sequence=int(code))
            total = float(np.sum(found_errors * norms))
            LOG.info("sequence %s: total error %.4g (Eq. 3, spectral)", _sequence_names(gamut, found[0]), total)
            if best is None or total < best[0]:
                best = (total, found, found_errors)
        _, layouts, errors = best
        sequence = _sequence_names(gamut, layouts[0])
        LOG.info("one material sequence for the volume: %s", " / ".join(sequence))
    volume = volume_of_layouts(layouts.reshape(ny, nx, hardware.n_layers, 2), hardware, profiles.pitch_mm,
                               [m.name for m in gamut.materials])
    constraints = Constraints.of(volume.materials, hardware)
    if constraints.max_step_mm is not None:
        depths = quantize(volume.boundaries, volume.materials, hardware)
        moved = np.abs(depths - volume.boundaries)
        LOG.info("boundaries brought within hardware.max_boundary_step_mm = %g mm of their neighbours': moved "
                 "%.3g mm at most, %.3g mm RMS", constraints.max_step_mm, moved.max(), np.sqrt(np.mean(moved**2)))
        volume = LayeredVolume(volume.material_names, volume.materials, depths, volume.voxel_mm)
    check_constraints(volume, hardware)
    outside = errors > settings.warn_relative_error
    warnings = []
    if outside.any():
        warnings.append(f"{outside.mean():.0%} of the target's pixels ({outside.sum()} of {outside.size}) are outside "
                        f"the gamut of these materials on this machine: their best layout's error (Eq. 5) exceeds "
                        f"homogeneous.warn_relative_error = {settings.warn_relative_error:g} (at most {errors.max():.3g})")
        LOG.warning("%s", warnings[-1])
    return Initialization(volume, fit, layouts.reshape(ny, nx, hardware.n_layers, 2), errors.reshape(ny, nx),
                          settings.warn_relative_error,
                          sequence, tuple(warnings))


def _sequence_names(gamut: Gamut, layout: np.ndarray) -> tuple[str, ...]:
    return tuple(gamut.materials[m].name for m in layout[:, 0] if m >= 0)


def volume_of_layouts(layouts: np.ndarray, hardware: Hardware, pitch_mm: float, names) -> LayeredVolume:
    """The volume of per-column layouts [Ny, Nx, N_l, 2] (material or -1, z steps), columns ``pitch_mm`` wide."""
    present = layouts[..., 0] >= 0
    steps = np.where(present, layouts[..., 1], 0)
    depths = np.concatenate([np.zeros(steps.shape[:2] + (1,)), np.cumsum(steps, axis=-1)], axis=-1)
    depths = depths * hardware.z_step_mm
    depths[..., -1] = hardware.volume_mm[2]
    return LayeredVolume(tuple(names), np.where(present, layouts[..., 0], -1).astype(np.int16), depths,
                         (pitch_mm, pitch_mm, hardware.z_step_mm))


# --------------------------------------------------------------------------- constraints


def min_thickness_mm(hardware: Hardware) -> float:
    """The least thickness of a layer in a column (mm): the machine's minimum on its z grid and, with a step
    limit s, s more. Where a boundary steps by up to s between columns the finishing tool rounds it, within a
    column by up to about s, and the split (:func:`sssfab.fab.boundaries.make_feasible`) must still find every
    layer at least ``hardware.min_layer_mm`` thick over the whole column."""
    return (hardware.min_steps * hardware.z_step_mm) + (hardware.max_boundary_step_mm or 0.0)


def _groups(materials: np.ndarray) -> dict[int, np.ndarray]:
    """Columns (flat indices) by their number of present layers K."""
    counts = np.sum(materials >= 0, axis=-1).ravel()
    return {int(k): np.flatnonzero(counts == k) for k in np.unique(counts)}


def project_columns(depths: np.ndarray, materials: np.ndarray, minimum: float) -> np.ndarray:
    """The nearest depths (Euclidean, per column) that keep every present layer at least ``minimum`` thick,
    the top at 0 and the bottom where it is: g_l = h_l - l m must rise from 0 to T - K m, an isotonic
    regression of the inner g clipped to [0, T - K m] (the box-constrained isotonic projection)."""
    out = np.array(depths, dtype=float)
    flat = out.reshape(-1, out.shape[-1])
    for k, columns in _groups(materials).items():
        if k < 2:
            continue
        total = flat[columns, k]
        g = flat[columns, 1:k] - minimum * np.arange(1, k)
        # isotonic regression: g_i = max_{j <= i} min_{l >= i} mean(g_j .. g_l)
        sums = np.concatenate([np.zeros((len(columns), 1)), np.cumsum(g, axis=1)], axis=1)
        n = k - 1
        fitted = np.empty_like(g)
        for i in range(n):
            lows = []
            for j in range(i + 1):
                highs = [(sums[:, l + 1] - sums[:, j]) / (l + 1 - j) for l in range(i, n)]
                lows.append(np.min(highs, axis=0))
            fitted[:, i] = np.max(lows, axis=0)
        fitted = np.clip(fitted, 0.0, (total - k * minimum)[:, None])
        flat[columns, 1:k] = fitted + minimum * np.arange(1, k)
    return out


DYKSTRA_CYCLES = 20000  # most cycles of the projection onto the coupled constraints
DYKSTRA_TOLERANCE_MM = 1e-6  # it stops when a cycle moves no depth, and no pair exceeds its limit, by more (mm)
STEP_MARGIN = 0.05  # z steps the projection before quantisation keeps under the step limit (Constraints.project)


@dataclass(frozen=True)
class Constraints:
    """What every iterate of the depths keeps: per column, every present layer at least ``minimum`` thick (mm)
    between the top at 0 and the bottom; with ``max_step_mm``, every free boundary within that (mm) of the same
    boundary in each of the 4 neighbouring columns (:attr:`sssfab.volume.Hardware.max_boundary_step_mm`), on a
    z grid of ``z_step_mm``."""

    materials: np.ndarray
    minimum: float
    max_step_mm: float | None
    z_step_mm: float

    @classmethod
    def of(cls, materials: np.ndarray, hardware: Hardware) -> "Constraints":
        return cls(materials, min_thickness_mm(hardware), hardware.max_boundary_step_mm, hardware.z_step_mm)

    def _neighbour_pairs(self):
        """The pairs (flat indices into the depths) of one free boundary in two neighbouring columns, in four
        sets of disjoint pairs: along y and along x, from the even and from the odd rows or columns."""
        free = free_boundaries(self.materials)
        index = np.arange(free.size).reshape(free.shape)
        sets = []
        for axis in (0, 1):
            for parity in (0, 1):
                first = np.arange(parity, free.shape[axis] - 1, 2)
                both = free.take(first, axis) & free.take(first + 1, axis)
                sets.append((index.take(first, axis)[both], index.take(first + 1, axis)[both]))
        return sets

    def project(self, depths: np.ndarray, for_grid: bool = False) -> np.ndarray:
        """The nearest depths (Euclidean) that keep the constraints.

        Without a step limit: :func:`project_columns`. With one, the constraints
        are the intersection of five convex sets, the columns' and four sets of
        disjoint neighbour pairs |h_a - h_b| <= s (each projected exactly: a pair
        that is further apart moves symmetrically to s). Dykstra's alternating
        projections (whose increments make the limit the projection onto the
        intersection, not just a point of it) end with the columns' set, once a
        cycle moves no depth and no pair exceeds s by more than
        ``DYKSTRA_TOLERANCE_MM``. ``for_grid``: the
        depths are to be quantised (:func:`quantize`), which keeps s only if it
        holds exactly: s is taken ``STEP_MARGIN`` z steps smaller, and the
        pairs may exceed that by half of it.
        """
        if self.max_step_mm is None:
            return project_columns(depths, self.materials, self.minimum)
        shape = np.shape(depths)
        pairs = self._neighbour_pairs()
        margin = STEP_MARGIN * self.z_step_mm if for_grid else 0.0
        limit = self.max_step_mm - margin
        tolerance = margin / 2.0 if for_grid else DYKSTRA_TOLERANCE_MM

        def neighbours(which):
            a, b = pairs[which]

            def apply(x):
                out = x.copy()
                difference = x[a] - x[b]
                excess = np.sign(difference) * np.maximum(np.abs(difference) - limit, 0.0)
                out[a] -= excess / 2.0
                out[b] += excess / 2.0
                return out

            return apply

        def columns(x):
            return project_columns(x.reshape(shape), self.materials, self.minimum).ravel()

        projections = [neighbours(k) for k in range(len(pairs))] + [columns]
        x = columns(np.array(depths, dtype=float).ravel())
        increments = [np.zeros_like(x) for _ in projections]
        for _ in range(DYKSTRA_CYCLES):
            start = x
            for k, projection in enumerate(projections):
                shifted = x + increments[k]
                x = projection(shifted)
                increments[k] = shifted - x
            if (np.max(np.abs(x - start)) <= DYKSTRA_TOLERANCE_MM
                    and all(np.all(np.abs(x[a] - x[b]) <= limit + tolerance) for a, b in pairs)):
                return x.reshape(shape)
        raise RuntimeError(f"the projection onto the step limit did not converge in {DYKSTRA_CYCLES} cycles")

    def neighbour_violation(self, depths: np.ndarray):
        """(largest excess over the step limit in mm, flat index of a depth it is at) of ``depths``; (0, None)
        without a limit or an excess."""
        if self.max_step_mm is None:
            return 0.0, None
        flat = np.ravel(depths)
        worst, where = 0.0, None
        for a, b in self._neighbour_pairs():
            if a.size:
                excess = np.abs(flat[a] - flat[b]) - self.max_step_mm
                k = int(np.argmax(excess))
                if excess[k] > worst:
                    worst, where = float(excess[k]), int(a[k])
        return worst, where


def check_constraints(volume: LayeredVolume, hardware: Hardware, tolerance_mm: float = 1e-6) -> None:
    """Raise ValueError naming the constraint and the column of the first one ``volume`` breaks: every present
    layer at least the machine's minimal thickness, the total its volume's, at most its number of layers, the
    boundaries on its z grid and, with a step limit, within it of their neighbours'."""
    thickness = volume.thickness_mm
    present = volume.materials >= 0
    minimum = min_thickness_mm(hardware)
    problems = []
    thin = present & (thickness < minimum - tolerance_mm)
    if thin.any():
        y, x, l = np.argwhere(thin)[0]
        problems.append(f"minimal layer thickness: layer {l} of column (y={y}, x={x}) is {thickness[y, x, l]:.4f} mm, "
                        f"under hardware.min_layer_mm on the z grid, with the step limit's margin ({minimum:.4f} mm); "
                        f"{int(thin.sum())} layers")
    total = volume.boundaries[..., -1]
    wrong = np.abs(total - hardware.volume_mm[2]) > tolerance_mm
    if wrong.any():
        y, x = np.argwhere(wrong)[0]
        problems.append(f"total thickness: column (y={y}, x={x}) is {total[y, x]:.4f} mm deep, not "
                        f"hardware.volume_mm[2] = {hardware.volume_mm[2]} mm")
    if volume.materials.shape[-1] > hardware.n_layers:
        problems.append(f"number of layers: {volume.materials.shape[-1]}, more than hardware.n_layers = "
                        f"{hardware.n_layers}")
    steps = volume.boundaries / hardware.z_step_mm
    off = np.abs(steps - np.rint(steps)) > 1e-6
    if off.any():
        y, x, l = np.argwhere(off)[0]
        problems.append(f"z grid: boundary {l} of column (y={y}, x={x}) at {volume.boundaries[y, x, l]:.6f} mm is "
                        f"not on the machine's z step of {hardware.z_step_mm} mm")
    excess, where = Constraints.of(volume.materials, hardware).neighbour_violation(volume.boundaries)
    if excess > tolerance_mm:
        y, x, l = np.unravel_index(where, volume.boundaries.shape)
        problems.append(f"boundary step: boundary {l} of column (y={y}, x={x}) differs from a neighbour's by "
                        f"{hardware.max_boundary_step_mm + excess:.4f} mm, more than hardware.max_boundary_step_mm = "
                        f"{hardware.max_boundary_step_mm} mm")
    if problems:
        raise ValueError("the volume breaks the machine's constraints: " + "; ".join(problems))


def quantize(depths: np.ndarray, materials: np.ndarray, hardware: Hardware) -> np.ndarray:
    """Depths rounded to the z grid, half steps up: floor(h / dz + 1/2) is monotone and commutes with whole
    steps, so every difference of at least (at most) n steps stays so: a valid volume's layers keep the minimal
    thickness and its boundaries the step limit (with one, the depths are first projected for the grid,
    :meth:`Constraints.project`). Depths a little off a valid volume are then pushed down where a layer above
    became too thin and up where one below did."""
    step = hardware.z_step_mm
    minimum = hardware.min_steps
    if hardware.max_boundary_step_mm is not None:
        depths = Constraints.of(materials, hardware).project(depths, for_grid=True)
    out = np.floor(np.asarray(depths) / step + 0.5 + 1e-9)
    flat = out.reshape(-1, out.shape[-1])
    for k, columns in _groups(materials).items():
        for l in range(1, k):
            flat[columns, l] = np.maximum(flat[columns, l], flat[columns, l - 1] + minimum)
        for l in range(k - 1, 0, -1):
            flat[columns, l] = np.minimum(flat[columns, l], flat[columns, l + 1] - minimum)
    return out * step


# --------------------------------------------------------------------------- optimisation


class StickBreaking:
    """The inner depths of every column as u in [0, 1]^(K-1) per column (module docstring), and back."""

    def __init__(self, materials: np.ndarray, thickness_mm: float, minimum: float):
        self.materials, self.minimum = materials, minimum
        self.groups = {k: columns for k, columns in _groups(materials).items() if k >= 2}
        self.slack = {k: thickness_mm - k * minimum for k in self.groups}
        self.size = sum((k - 1) * len(columns) for k, columns in self.groups.items())

    def _parts(self, u: np.ndarray):
        start = 0
        for k, columns in self.groups.items():
            count = (k - 1) * len(columns)
            yield k, columns, u[start : start + count].reshape(len(columns), k - 1)
            start += count

    def to_u(self, depths: np.ndarray) -> np.ndarray:
        flat = depths.reshape(-1, depths.shape[-1])
        parts = []
        for k, columns in self.groups.items():
            excess = np.diff(flat[columns, : k + 1], axis=1) - self.minimum  # [c, K]
            remaining = self.slack[k] - np.concatenate([np.zeros((len(columns), 1)), np.cumsum(excess, axis=1)], 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.where(remaining[:, : k - 1] > 0, excess[:, : k - 1] / remaining[:, : k - 1], 0.0)
            parts.append(np.clip(u, 0.0, 1.0).ravel())
        return np.concatenate(parts) if parts else np.zeros(0)

    def to_depths(self, u: np.ndarray, template: np.ndarray) -> np.ndarray:
        out = np.array(template, dtype=float)
        flat = out.reshape(-1, out.shape[-1])
        for k, columns, part in self._parts(u):
            remaining = np.full(len(columns), self.slack[k])
            depth = np.zeros(len(columns))
            for j in range(k - 1):
                excess = part[:, j] * remaining
                remaining = remaining - excess
                depth = depth + self.minimum + excess
                flat[columns, j + 1] = depth
        return out

    def lengths(self, u: np.ndarray) -> np.ndarray:
        """The stick R_j (mm) each u_j breaks: a change du_j moves boundaries by up to R_j du_j."""
        parts = []
        for k, columns, part in self._parts(u):
            stick = [np.full(len(columns), self.slack[k])]
            for j in range(k - 2):
                stick.append(stick[-1] * (1.0 - part[:, j]))
            parts.append(np.stack(stick, axis=1).ravel())
        return np.concatenate(parts) if parts else np.zeros(0)

    def gradient(self, u: np.ndarray, depth_gradient: np.ndarray) -> np.ndarray:
        """dE/du from dE/d(depth) [Ny, Nx, N_l + 1] at u.

        With R_0 = S, s_j = u_j R_j, R_{j+1} = R_j (1 - u_j) and h_l = l m + sum_{j<l} s_j:
        a_j = dE/ds_j = sum_{l > j} dE/dh_l; in reverse, rho_j = dE/dR_j = a_j u_j + rho_{j+1} (1 - u_j)
        (rho_{K-1} = 0: the last layer takes the rest), and dE/du_j = R_j (a_j - rho_{j+1}).
        """
        flat = depth_gradient.reshape(-1, depth_gradient.shape[-1])
        parts = []
        for k, columns, part in self._parts(u):
            a = np.cumsum(flat[columns, 1:k][:, ::-1], axis=1)[:, ::-1]
            stick = [np.full(len(columns), self.slack[k])]
            for j in range(k - 2):
                stick.append(stick[-1] * (1.0 - part[:, j]))
            rho = np.zeros(len(columns))
            d_u = np.zeros((len(columns), k - 1))
            for j in range(k - 2, -1, -1):
                d_u[:, j] = stick[j] * (a[:, j] - rho)
                rho = a[:, j] * part[:, j] + rho * (1.0 - part[:, j])
            parts.append(d_u.ravel())
        return np.concatenate(parts) if parts else np.zeros(0)


@dataclass
class OptimizationResult:
    """The depths an optimisation ended at (continuous, mm), its iterations and its diffusion evaluations."""

    depths: np.ndarray
    method: str
    history: list = field(default_factory=list)  # per iteration: iteration, E, relative_error, step_mm, ...
    evaluations: dict = field(default_factory=dict)
    stopped: str = ""

    def summary(self) -> dict:
        return {"method": self.method, "iterations": len(self.history) - 1, "evaluations": self.evaluations,
                "stopped": self.stopped, "history": self.history}


class _Run:
    """The bookkeeping of one optimisation: the best iterate, the log, the history and the checkpoint."""

    def __init__(self, problem, method: str, checkpoint: Path | None, start_digest: str, max_evaluations: int):
        self.problem, self.method, self.checkpoint, self.digest = problem, method, checkpoint, start_digest
        self.progress = Progress(f"optimisation ({method})", max_evaluations, "diffusion evaluations at most")
        self.started = time.perf_counter()
        self.history: list[dict] = []
        self.best_depths, self.best_value = None, math.inf
        self.resumed = {"objective": 0, "gradient": 0}

    def evaluations(self) -> dict:
        return {kind: self.resumed[kind] + count for kind, count in self.problem.evaluations.items()}

    def record(self, depths: np.ndarray, value: float, step_mm: float) -> None:
        if value < self.best_value:
            self.best_depths, self.best_value = np.array(depths), value
        entry = {"iteration": len(self.history), "E": value, "relative_error": value / self.problem.norm,
                 "step_mm": step_mm, "evaluations": sum(self.evaluations().values()),
                 "seconds": time.perf_counter() - self.started}
        self.history.append(entry)
        LOG.info("%s iteration %d: Eq. 5 %.5g (E %.5g), largest move %.3g mm, %d diffusion evaluations, %.0f s",
                 self.method, entry["iteration"], entry["relative_error"], value, step_mm, entry["evaluations"],
                 entry["seconds"])
        self.progress.update(entry["evaluations"], f"Eq. 5 {entry['relative_error']:.5g}")
        if self.checkpoint is not None:
            state = json.dumps({"digest": self.digest, "history": self.history, "evaluations": self.evaluations()})
            with io.atomic_path(self.checkpoint) as temporary:
                np.savez(temporary, depths=self.best_depths, state=np.array(state))

    def resume(self) -> np.ndarray | None:
        """The depths of a checkpoint of this very optimisation, with its history; None without one."""
        if self.checkpoint is None or not Path(self.checkpoint).is_file():
            return None
        try:
            with np.load(self.checkpoint) as data:
                state, depths = json.loads(str(data["state"])), data["depths"]
        except (OSError, KeyError, ValueError):
            return None
        if state.get("digest") != self.digest:
            return None
        self.history, self.resumed = state["history"], state["evaluations"]
        self.best_depths, self.best_value = depths, self.history[-1]["E"] if self.history else math.inf
        LOG.info("resuming from the checkpoint %s at iteration %d", self.checkpoint, len(self.history) - 1)
        return depths


class _BudgetSpent(Exception):
    """Every diffusion evaluation the settings allow has been made."""


class _Budgeted:
    """The objective of an optimisation that refuses an evaluation beyond ``mapping.max_evaluations``."""

    def __init__(self, problem, run: _Run, limit: int):
        self.problem, self.run, self.limit = problem, run, limit
        self.start, self.target, self.norm = problem.start, problem.target, problem.norm

    def _check(self):
        if sum(self.run.evaluations().values()) >= self.limit:
            raise _BudgetSpent

    def value(self, depths):
        self._check()
        return self.problem.value(depths)

    def value_and_gradient(self, depths):
        self._check()
        return self.problem.value_and_gradient(depths)


def _digest(depths: np.ndarray, settings: MappingSettings, target: np.ndarray) -> str:
    import hashlib

    digest = hashlib.blake2b(digest_size=12)
    for array in (np.ascontiguousarray(depths, float), np.ascontiguousarray(target, float)):
        digest.update(array.tobytes())
    digest.update(json.dumps(asdict(settings), sort_keys=True).encode())
    return digest.hexdigest()


def optimize(problem, start: np.ndarray, hardware: Hardware, settings: MappingSettings,
             checkpoint: Path | None = None, max_iterations: int | None = None) -> OptimizationResult:
    """Minimise ``problem`` (:class:`sssfab.diffusion.engine.DepthObjective`) over the inner depths from ``start``
    [Ny, Nx, N_l + 1] (module docstring); ``max_iterations`` overrides the settings'."""
    problems = settings.hardware_problems(hardware)
    if problems:
        raise ValueError("; ".join(problems))
    constraints = Constraints.of(problem.start.materials, hardware)
    depths = constraints.project(start)
    run = _Run(problem, settings.method, checkpoint, _digest(depths, settings, problem.target), settings.max_evaluations)
    resumed = run.resume()
    if resumed is not None:
        depths = resumed
    iterations = settings.max_iterations if max_iterations is None else max_iterations
    remaining = iterations - max(len(run.history) - 1, 0)
    if remaining > 0:
        solver = _paper if settings.method == "paper" else _nlopt
        try:
            stopped = solver(_Budgeted(problem, run, settings.max_evaluations), depths, constraints, settings, run,
                             remaining)
        except _BudgetSpent:
            stopped = f"mapping.max_evaluations = {settings.max_evaluations} reached"
    else:
        stopped = "resumed after the last iteration"
    result = OptimizationResult(np.array(run.best_depths if run.best_depths is not None else depths), settings.method,
                                run.history, run.evaluations(), stopped)
    LOG.info("%s: %s after %d iterations and %s diffusion evaluations", settings.method, stopped,
             len(run.history) - 1, result.evaluations)
    return result


def _descent(gradient: np.ndarray, depths: np.ndarray, constraints: Constraints) -> np.ndarray:
    """The steepest descent that keeps the constraints: -gradient (on the free boundaries) projected onto their
    tangent cone at ``depths``, (P(h - tau g) - h) / tau for a tau that moves no boundary more than
    ``PROBE_MM`` (module docstring)."""
    g = np.where(free_boundaries(constraints.materials), gradient, 0.0)
    largest = float(np.max(np.abs(g)))
    if largest == 0.0:
        return np.zeros_like(g)
    tau = PROBE_MM / largest
    return (constraints.project(depths - tau * g) - depths) / tau


def _paper(problem, depths, constraints: Constraints, settings: MappingSettings, run: _Run, iterations: int) -> str:
    """Table 1: Polak-Ribiere conjugate gradients with a golden-section line search (module docstring).

    The search brackets the largest boundary move by ``max_step_mm`` at first and then by three times the last
    step's. A direction that is no descent (r . d <= 0: the projection onto the constraints' tangent cone keeps
    descent only in the unpreconditioned metric), or along which the search finds nothing lower, gives way to
    the plain steepest descent that keeps the constraints (a restart); the run stops when that finds nothing
    lower either.
    """
    value, gradient = problem.value_and_gradient(depths)
    if not run.history:
        run.record(depths, value, 0.0)
    free = free_boundaries(constraints.materials)
    rms = np.sqrt(np.sum(np.where(free, gradient, 0.0) ** 2, axis=(0, 1)) / np.maximum(free.sum(axis=(0, 1)), 1))
    scale = np.where(rms > 0, rms.max() / np.maximum(rms, 1e-300), 1.0)  # the preconditioner, per boundary
    p = _descent(gradient * scale, depths, constraints)
    r = -np.where(free, gradient, 0.0)
    d, p_previous, r_previous = p, None, None
    bracket_mm = settings.max_step_mm
    for iteration in range(iterations):
        if p_previous is not None:
            beta = max(float(np.sum(p * (r - r_previous)) / max(np.sum(p_previous * r_previous), 1e-300)), 0.0)
            d = np.where(p == 0.0, 0.0, p + beta * d)
        if np.sum(d * r) <= 0.0:  # no descent: restart
            d = p if np.sum(p * r) > 0.0 else _descent(gradient, depths, constraints)
        if float(np.max(np.abs(d))) == 0.0:
            return "no descent direction"
        found = _line_search(problem, depths, d, value, bracket_mm, constraints, settings)
        if found is None:  # restart along the steepest descent that keeps the constraints, unpreconditioned
            d = _descent(gradient, depths, constraints)
            if float(np.max(np.abs(d))) > 0.0:
                found = _line_search(problem, depths, d, value, settings.max_step_mm, constraints, settings)
        if found is None:
            return "the line search found no lower error"
        moved, moved_value = found
        step = float(np.max(np.abs(moved - depths)))
        bracket_mm = min(settings.max_step_mm, 3.0 * step)
        depths, previous_value, value = moved, value, moved_value
        run.record(depths, value, step)
        if previous_value - value < settings.tolerance * previous_value:
            return f"the error fell by less than mapping.tolerance = {settings.tolerance}"
        if iteration == iterations - 1:  # the line search's value is the iterate's: no gradient is needed
            break
        if sum(run.evaluations().values()) >= settings.max_evaluations:
            return f"mapping.max_evaluations = {settings.max_evaluations} reached"
        value, gradient = problem.value_and_gradient(depths)
        p_previous, p = p, _descent(gradient * scale, depths, constraints)
        r_previous, r = r, -np.where(free, gradient, 0.0)
    return "mapping.max_iterations reached"


def _line_search(problem, depths, d, value, bracket_mm, constraints: Constraints, settings: MappingSettings):
    """The depths P(h + lambda d) of a golden-section search over lambda moving no boundary more than
    ``bracket_mm`` (then a tenth of it, twice, while nothing lower is found) and their E; None if nothing is
    lower."""
    largest = float(np.max(np.abs(d)))

    def along(lam):
        return constraints.project(depths + lam * d)

    for _ in range(3):
        lam, found = _golden_section(lambda lam: problem.value(along(lam)), bracket_mm / largest, value,
                                     settings.line_search_steps)
        if found < value * (1.0 - 1e-12):
            return along(lam), found
        bracket_mm /= 10.0
    return None


def _golden_section(f, upper: float, at_zero: float, steps: int) -> tuple[float, float]:
    """The best lambda in [0, upper] of ``steps`` evaluations of a golden-section search of f (f(0) = at_zero):
    (lambda, f(lambda)); (0, at_zero) if no point was lower."""
    a, b = 0.0, upper
    c, e = b - GOLDEN * (b - a), a + GOLDEN * (b - a)
    fc, fe = f(c), f(e)
    best = min([(0.0, at_zero), (c, fc), (e, fe)], key=lambda item: item[1])
    for _ in range(max(steps - 2, 0)):
        if fc < fe:
            b, e, fe = e, c, fc
            c = b - GOLDEN * (b - a)
            fc = f(c)
            candidate = (c, fc)
        else:
            a, c, fc = c, e, fe
            e = a + GOLDEN * (b - a)
            fe = f(e)
            candidate = (e, fe)
        best = min(best, candidate, key=lambda item: item[1])
    return best


_NLOPT = {"ccsaq": nlopt.LD_CCSAQ, "mma": nlopt.LD_MMA}


def _nlopt(problem, depths, constraints: Constraints, settings: MappingSettings, run: _Run, iterations: int) -> str:
    """nlopt's method on the stick-breaking variables (module docstring); an iteration is an improvement.

    CCSA's steps scale with the objective (its first is sigma^2 grad / rho with rho = 1), so E is handed to nlopt
    divided by the largest |dE/du_j| sigma_j at the start: the first step then moves the most sensitive boundary
    by about ``max_step_mm`` whatever the units of E.
    """
    sticks = StickBreaking(constraints.materials, problem.start.boundaries[..., -1].max(), constraints.minimum)
    if sticks.size == 0:
        return "no free boundary"
    template = np.array(depths)
    start = sticks.to_u(depths)
    # A first step that moves no boundary by more than max_step_mm: u_j scales the stick R_j (mm).
    sigma = np.clip(settings.max_step_mm / np.maximum(sticks.lengths(start), 1e-12), 1e-9, 0.5)
    value, gradient = problem.value_and_gradient(sticks.to_depths(start, template))
    first = {"u": start.copy(), "value": value, "gradient": sticks.gradient(start, gradient)}
    scale = 1.0 / max(float(np.max(np.abs(first["gradient"]) * sigma)), 1e-300)
    state = {"depths": depths, "improvements": 0}
    if not run.history:
        run.record(sticks.to_depths(start, template), value, 0.0)

    def objective(u, grad):
        current = sticks.to_depths(u, template)
        if np.array_equal(u, first["u"]):
            value, gradient_u = first["value"], first["gradient"]
        else:
            value, gradient = problem.value_and_gradient(current)
            gradient_u = sticks.gradient(u, gradient)
        if grad.size:
            grad[:] = scale * gradient_u
        if value < run.best_value:
            step = float(np.max(np.abs(current - state["depths"])))
            state["depths"] = current
            state["improvements"] += 1
            run.record(current, value, step)
            if state["improvements"] >= iterations:
                raise nlopt.ForcedStop
        if sum(run.evaluations().values()) >= settings.max_evaluations:
            raise nlopt.ForcedStop
        return scale * value

    optimiser = nlopt.opt(_NLOPT[settings.method], sticks.size)
    optimiser.set_lower_bounds(np.zeros(sticks.size))
    optimiser.set_upper_bounds(np.ones(sticks.size))
    optimiser.set_min_objective(objective)
    optimiser.set_ftol_rel(settings.tolerance)
    optimiser.set_maxeval(max(1, settings.max_evaluations - sum(run.evaluations().values()) + 1))
    optimiser.set_initial_step(sigma)
    try:
        optimiser.optimize(start)
        result = optimiser.last_optimize_result()
    except nlopt.ForcedStop:
        return ("mapping.max_iterations reached" if state["improvements"] >= iterations
                else f"mapping.max_evaluations = {settings.max_evaluations} reached")
    except nlopt.RoundoffLimited:
        return "nlopt: round-off limited"
    return {nlopt.FTOL_REACHED: f"the error fell by less than mapping.tolerance = {settings.tolerance}",
            nlopt.MAXEVAL_REACHED: f"mapping.max_evaluations = {settings.max_evaluations} reached"}.get(
        result, f"nlopt result {result}")


@dataclass(frozen=True)
class Optimized:
    """The optimise stage's result: the volume on the z grid, the run, and its errors."""

    volume: LayeredVolume
    result: OptimizationResult
    relative_error: float  # Eq. 5 of the quantised volume

    def to_dict(self) -> dict:
        history = self.result.history
        return {
            "relative_error_initial": history[0]["relative_error"] if history else None,
            "relative_error_optimised": min(entry["relative_error"] for entry in history) if history else None,
            "relative_error_quantised": self.relative_error,
            **self.result.summary(),
        }


def materials_of(volume: LayeredVolume, materials) -> list:
    """The :class:`sssfab.material.Material` of each of the volume's material names (from the calibrated list)."""
    by_name = {material.name: material for material in materials}
    missing = [name for name in volume.material_names if name not in by_name]
    if missing:
        raise ValueError(f"the volume's materials {missing} are not among the calibrated ones {sorted(by_name)}")
    return [by_name[name] for name in volume.material_names]


def optimize_volume(engine, volume: LayeredVolume, materials, target, hardware: Hardware, settings: MappingSettings,
                    checkpoint: Path | None = None) -> Optimized:
    """The optimise stage: the depths of ``volume`` optimised against ``target`` (a LocalBSSRDF), quantised to
    the z grid, re-evaluated there, and checked (module docstring)."""
    from .diffusion.reference import Boundaries

    materials = materials_of(volume, materials)
    problem = engine.depth_objective(volume, materials, target.windows, Boundaries(eta=materials[0].eta))
    result = optimize(problem, volume.boundaries, hardware, settings, checkpoint)
    before = dict(problem.evaluations)
    quantised = problem.volume(quantize(result.depths, volume.materials, hardware))
    check_constraints(quantised, hardware)
    error = problem.value(quantised.boundaries) / problem.norm
    result.evaluations = {kind: count + problem.evaluations[kind] - before[kind]
                          for kind, count in result.evaluations.items()}
    LOG.info("quantised to the %.3g mm z grid: Eq. 5 %.5g", hardware.z_step_mm, error)
    return Optimized(quantised, result, error)
