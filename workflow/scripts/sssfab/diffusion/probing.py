"""Probing: many point lights share one diffusion solve, and the window that keeps it exact to a tolerance.

Conventions, lights, responses and the objective are those of
:mod:`sssfab.diffusion.reference`, whose operator, sources and detector this module
calls; only the grouping of lights into solves is new.

Window. A light's response R'_d(x_i, x_o) falls off with the distance from
x_i. The window radius W(tolerance) is the smallest W (pixels) whose square
window [-W, W]^2 holds all but ``tolerance`` of the light's reflected energy
(sum over pixels of R'_d times the pixel area). :func:`stack_window` measures
it on a laterally uniform stack of one column of cells, solving for one light
on a grid wide enough (black sides at least 2W from the light, so the
surround takes no more than a fraction of the tail).

Which column. Far from a light, the field of a stack decays laterally as
exp(-r / l), where l follows from the smallest generalised eigenvalue mu of
the column's tridiagonal block (without the lateral faces) against its
lateral face conductances: 2 (cosh(1 / l) - 1) = mu (l in pixels; a plane
wave exp(i theta x) sees 2 c (1 - cos theta) from the two faces of each
cell). :func:`most_translucent_column` returns the column of the slowest
decay over channels and both lateral directions, computing mu of every
column exactly by Sturm bisection; :func:`volume_window` is the window of
its stack. The tail of a heterogeneous volume's response decays no slower
than that of its slowest column (the decay rate of an elliptic problem's
Green's function is bounded below by the smallest local rate, Agmon's
estimate), and it is the tail that fixes W at small tolerances. That is a
bound on the rate, not a proof for every prefactor; tests check the energy
beyond W against the tolerance on heterogeneous volumes.

Probing. The lights of a pattern, a lattice of spacing s in x and y at one of
the s^2 offsets, share one solve: the right-hand side is the sum of their
sources (:func:`sssfab.diffusion.reference.lights_rhs`), the solution the sum of their
fields, and each light's window is read from the common solution
(:func:`sssfab.diffusion.reference._emergent`). Light i's window of radius W then also
holds the responses of the pattern's other lights j at pixels at least
s - W from them; with s = W + W(tolerance) + 1 those pixels lie beyond j's
window W(tolerance), where all of j's responses together hold ``tolerance``
of its energy, spread over the windows of j's neighbours: each window takes
a fraction of ``tolerance`` of a light's energy from each neighbour. The
solves run to a relative residual of ``SOLVE_FRACTION`` times the tolerance.

Warm starts. Neighbouring offsets hold the same lattice shifted by one pixel,
so where the volume changes little over a pixel, a pattern's field is close to
its neighbour's shifted by that pixel. :func:`pattern_runs` orders the offsets
as a serpentine (rows of offsets left to right, then right to left), each one
pixel from the one before, and cuts it into runs; the solves of a run start
(:meth:`sssfab.diffusion.multigrid.ColumnMultigrid.solve`'s ``initial``) from the field
of its previous pattern shifted by one pixel, S(phi_1), or where the two
previous steps moved the same way, from the linear extrapolation
2 S(phi_1) - S(S(phi_2)) of the last two fields (phi_1 the last). On the
benchmark volume's interior offsets the shifted field leaves a relative
residual of about 1e-2 (1e-1 at the sides, where lights enter and leave)
instead of 1, and the extrapolation 2e-3 to 4e-3. The stopping rule is
unchanged (relative to the right-hand side), and so is the accuracy.
Each worker walks ``PATTERNS_PER_SOLVE`` runs in step, solving their next
patterns together. The adjoint fields start in the same way from those of
the run's previous patterns: their sources, the residuals of the lights'
windows, shift with the lights where the volume and the target change
little over a pixel (on the 64 x 64 mill marble 2.9 iterations per adjoint
solve instead of 3.4 from 0; a guess whose residual exceeds its right-hand
side is dropped for 0).

Channels. Channels whose kappa and sigma_a are equal everywhere (grey
materials) have the same operator and sources: their lights' fields are
solved once (:func:`channel_groups`), and only the adjoint fields, whose
sources hold each channel's own target, are solved per channel (together,
as one batch of right-hand sides).

Tied channels. Where the equal channels' coefficients also move together
(the boundary depths of grey materials: every channel's kappa and sigma_a
change by the same amount), only the sum over a group of its channels'
gradients is needed. With Phi shared, every term of the gradient below is
linear in (Psi_c, D_c), so the sum is the gradient of one adjoint field
Psi = M^-1 sum_c (adjoint source of c) with D = sum_c D_c: one adjoint solve
per pattern and group instead of one per channel (``tied=True``).

Gradient. The probed objective E_p sums Eq. 3 over the windows read from the
pattern fields Phi_p = M^-1 sum_{i in p} b_i. Its adjoint right-hand side is
the sum of the lights' adjoint sources over their (disjoint) windows, and
dE_p/dp = sum_p [sum_o D_p(o) Phi_p . db_o/dp + Psi_p . (db_p/dp - dM/dp Phi_p)]
with the terms of :mod:`sssfab.diffusion.reference` (face products of Phi and Psi, the
boundary faces, and the sources and detectors of the columns). This is the
exact gradient of E_p; it differs from that of E by the cross terms of
different lights of a pattern (Psi_j with Phi_i, D_j with Phi_i), which meet
only in the lights' tails.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from . import reference as diffusion
from .multigrid import Stencil, shifted
from .reference import CHANNELS, Boundaries, Grid, Operator

LOG = logging.getLogger(__name__)

TOLERANCE = 1e-3  # energy fraction of a light allowed beyond its window, and the probing error it bounds
SOLVE_FRACTION = 0.1  # relative residual of the probed solves, as a fraction of the tolerance
PATTERNS_PER_SOLVE = 4  # patterns whose fields are solved together (runs each worker walks in step)
MIN_HALF_WIDTH = 16  # smallest half width (pixels) of the grid on which a stack's window is measured
BISECTION_STEPS = 60
LOG_EVERY_S = 5.0


# --------------------------------------------------------------------------- windows


def window_radius(response: np.ndarray, pixel: tuple[int, int], tolerance: float = TOLERANCE) -> int:
    """The smallest W such that the square [-W, W]^2 around ``pixel`` holds all but ``tolerance`` of the
    summed ``response`` [ny, nx] (ValueError if even the whole grid does not)."""
    if not 0 < tolerance < 1:
        raise ValueError(f"tolerance must be in (0, 1), got {tolerance}")
    ny, nx = response.shape
    y, x = pixel
    total = float(np.sum(response))
    if not total > 0:
        raise ValueError("the response holds no energy")
    for w in range(max(ny, nx)):
        inside = float(np.sum(response[max(0, y - w) : y + w + 1, max(0, x - w) : x + w + 1]))
        if total - inside <= tolerance * total:
            return w
    raise ValueError(f"no window on the {ny} x {nx} grid holds all but {tolerance} of the response")


def stack_window(kappa: np.ndarray, sigma_a: np.ndarray, spacing: tuple[float, float, float],
                 boundaries: Boundaries = Boundaries(), tolerance: float = TOLERANCE, z_cells=None) -> int:
    """W(tolerance) (pixels) of a laterally uniform stack of the column kappa, sigma_a [nz, 3] (mm, mm^-1)
    with cells ``spacing`` (hz, hy, hx) mm (``z_cells``: their depths on a graded grid, as
    :class:`sssfab.diffusion.reference.Grid`); the largest over channels (module docstring)."""
    nz = kappa.shape[0]
    if kappa.shape != (nz, CHANNELS) or sigma_a.shape != (nz, CHANNELS):
        raise ValueError(f"kappa {kappa.shape} and sigma_a {sigma_a.shape} must be one column [nz, 3]")
    surround = dataclasses.replace(boundaries, sides="black")
    half = MIN_HALF_WIDTH
    while True:
        side = 2 * half + 1
        grid = Grid((nz, side, side), tuple(spacing), z_cells)
        shape = (nz, side, side, CHANNELS)
        response, _ = diffusion.point_response(np.broadcast_to(kappa[:, None, None], shape).copy(),
                                               np.broadcast_to(sigma_a[:, None, None], shape).copy(),
                                               grid, (half, half), surround)
        window = max(window_radius(response[..., c], (half, half), tolerance) for c in range(CHANNELS))
        if 2 * window <= half:
            return window
        half = 2 * window


def _smallest_generalised_eigenvalue(diagonal, coupling, weight):
    """Smallest mu of T v = mu D v per column by Sturm bisection; T symmetric tridiagonal with ``diagonal``
    [nz, n] and off-diagonal -``coupling`` [nz - 1, n], D = diag(``weight`` [nz, n] > 0)."""
    low = np.zeros(diagonal.shape[1])
    high = (np.sum(diagonal, axis=0) - 2.0 * np.sum(coupling, axis=0)) / np.sum(weight, axis=0)  # at v = 1
    tiny = np.finfo(float).tiny
    for _ in range(BISECTION_STEPS):
        mu = 0.5 * (low + high)
        pivot = diagonal[0] - mu * weight[0]
        below = pivot < 0  # an eigenvalue below mu: some pivot of the LDL^T of T - mu D is negative
        for z in range(1, diagonal.shape[0]):
            pivot = diagonal[z] - mu * weight[z] - coupling[z - 1] ** 2 / np.where(pivot == 0, tiny, pivot)
            below |= pivot < 0
        high = np.where(below, mu, high)
        low = np.where(below, low, mu)
    return 0.5 * (low + high)


def decay_lengths(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid,
                  boundaries: Boundaries = Boundaries()) -> np.ndarray:
    """The lateral decay length l (pixels) [ny, nx, 3] of each column's stack: the longer of x and y
    (module docstring; 0 along an axis of one column)."""
    nz, ny, nx = grid.shape
    lengths = np.zeros((ny, nx, CHANNELS))
    for c in range(CHANNELS):
        stencil = Stencil.from_matrix(Operator(kappa[..., c], sigma_a[..., c], grid, boundaries).matrix,
                                      grid.shape)
        column = stencil.own()
        column[:-1] += stencil.z
        column[1:] += stencil.z
        for faces, axis, count in ((stencil.x, 2, nx), (stencil.y, 1, ny)):
            if count < 2:
                continue
            pad = [(0, 0)] * 3
            pad[axis] = (1, 1)
            padded = np.pad(faces, pad)
            before = np.take(padded, range(count), axis=axis)
            after = np.take(padded, range(1, count + 1), axis=axis)
            weight = (before + after) / ((before > 0).astype(float) + (after > 0))  # mean of its faces
            mu = _smallest_generalised_eigenvalue(column.reshape(nz, -1), stencil.z.reshape(nz - 1, -1),
                                                  weight.reshape(nz, -1))
            lengths[..., c] = np.maximum(lengths[..., c], 1.0 / np.arccosh(1.0 + 0.5 * mu).reshape(ny, nx))
    return lengths


def most_translucent_column(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid,
                            boundaries: Boundaries = Boundaries()) -> tuple[int, int]:
    """(y, x) of the column whose stack decays most slowly laterally (module docstring)."""
    lengths = decay_lengths(kappa, sigma_a, grid, boundaries).max(axis=-1)
    y, x = np.unravel_index(int(np.argmax(lengths)), lengths.shape)
    return int(y), int(x)


def volume_window(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, boundaries: Boundaries = Boundaries(),
                  tolerance: float = TOLERANCE) -> int:
    """W(tolerance) (pixels) of a volume kappa, sigma_a [nz, ny, nx, 3]: that of its most translucent column."""
    y, x = most_translucent_column(kappa, sigma_a, grid, boundaries)
    return stack_window(kappa[:, y, x], sigma_a[:, y, x], grid.spacing, boundaries, tolerance, grid.z_cells)


# --------------------------------------------------------------------------- patterns


def patterns(shape: tuple[int, int], spacing: int) -> list[np.ndarray]:
    """The flat pixel indices (y nx + x) of each pattern: the lattice of ``spacing`` at each offset, in the
    order of :func:`serpentine_offsets`."""
    if spacing < 1:
        raise ValueError(f"spacing must be at least 1, got {spacing}")
    index = np.arange(shape[0] * shape[1]).reshape(shape)
    return [index[oy::spacing, ox::spacing].ravel() for oy, ox in serpentine_offsets(shape, spacing)]


def spacing_of(window: int, tolerance_window: int) -> int:
    """s = window + W(tolerance) + 1: the spacing at which neighbours' tails hold the probing error to the
    tolerance (module docstring), for windows of radius ``window`` and W(tolerance) = ``tolerance_window``."""
    return window + tolerance_window + 1


def probing_spacing(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, window: int,
                    boundaries: Boundaries = Boundaries(), tolerance: float = TOLERANCE) -> int:
    """:func:`spacing_of` the window and the volume's W(tolerance) (:func:`volume_window`)."""
    return spacing_of(window, volume_window(kappa, sigma_a, grid, boundaries, tolerance))


def _pattern_sources(sources: diffusion.ColumnSources, group: list[np.ndarray]) -> np.ndarray:
    """Right-hand sides [n_cells, len(group)]: the sum of :func:`sssfab.diffusion.reference.lights_rhs` over each
    pattern's lights, which lie in distinct columns."""
    nz, n_pixels = sources.weights.shape
    rhs = np.zeros((nz, n_pixels, len(group)))
    for column, lights in enumerate(group):
        rhs[:, lights, column] = sources.weights[:, lights]
    return rhs.reshape(nz * n_pixels, len(group))


def _read_windows(emergent: np.ndarray, flat: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """R'_d [n_lights, 2W+1, 2W+1] over the lights' windows (:func:`sssfab.diffusion.reference._window_gather`) from their
    pattern's detected field [n_pixels]."""
    return np.where(inside, emergent[flat], 0.0)


class _Progress:
    """INFO lines on the patterns done, at most one every LOG_EVERY_S seconds."""

    def __init__(self, what: str, total: int):
        self.what, self.total, self.done = what, total, 0
        self.start = self.last = time.perf_counter()
        self.lock = threading.Lock()

    def advance(self, count: int):
        with self.lock:
            self.done += count
            now = time.perf_counter()
            if now - self.last >= LOG_EVERY_S and self.done < self.total:
                LOG.info("%s: %d of %d pattern solves in %.0f s", self.what, self.done, self.total,
                         now - self.start)
                self.last = now


def serpentine_offsets(shape: tuple[int, int], spacing: int) -> list[tuple[int, int]]:
    """The offsets (y, x) of the lattices of ``spacing`` on a grid ``shape``, rows of offsets left to right,
    then right to left: each one pixel from the one before."""
    ny, nx = (min(spacing, n) for n in shape)
    return [(oy, ox if oy % 2 == 0 else nx - 1 - ox) for oy in range(ny) for ox in range(nx)]


def pattern_runs(shape: tuple[int, int], spacing: int, count: int) -> list[list[tuple[np.ndarray, tuple | None]]]:
    """The patterns of ``spacing`` in ``count`` runs of consecutive :func:`serpentine_offsets` (as equal as
    can be, the longer first); per pattern its lights (flat pixel indices) and its shift (dy, dx) from the
    previous pattern of its run (None for the first)."""
    offsets, lattices = serpentine_offsets(shape, spacing), patterns(shape, spacing)
    count = max(1, min(count, len(offsets)))
    bounds = np.linspace(0, len(offsets), count + 1).round().astype(int)
    runs = []
    for begin, end in zip(bounds[:-1], bounds[1:]):
        shifts = [None] + [(offsets[i][0] - offsets[i - 1][0], offsets[i][1] - offsets[i - 1][1])
                           for i in range(begin + 1, end)]
        runs.append(list(zip(lattices[begin:end], shifts)))
    return sorted(runs, key=len, reverse=True)


def _warm_start(history: list, step: list, shape) -> np.ndarray | None:
    """Initial guesses [n_cells, len(step)] for a step's patterns from ``history``, the run's last (at most
    two) steps as (step, fields [n_cells, >= len(step)]), the last one last (module docstring, "Warm
    starts"); None without history."""
    if not history:
        return None
    guesses = []
    for j, (_, (dy, dx)) in enumerate(step):
        guess = shifted(history[-1][1][:, j].reshape(shape), (-dy, -dx))
        if len(history) == 2 and history[-1][0][j][1] == (dy, dx):
            guess = 2.0 * guess - shifted(shifted(history[0][1][:, j].reshape(shape), (-dy, -dx)), (-dy, -dx))
        guesses.append(guess.ravel())
    return np.stack(guesses, axis=1)


def _forward_fields(operator: Operator, sources: diffusion.ColumnSources, step: list, history: list,
                    tolerance: float):
    """The lights of a step's patterns (:func:`_walk`) and their fields [n_cells, len(step)], solved to
    ``SOLVE_FRACTION`` of the tolerance from the guesses of :func:`_warm_start`."""
    group = [lights for lights, _ in step]
    initial = _warm_start(history, step, operator.grid.shape)
    return group, operator.solve(_pattern_sources(sources, group), SOLVE_FRACTION * tolerance, initial)


def _walk(task, runs: list, workers: int) -> None:
    """Each worker walks ``PATTERNS_PER_SOLVE`` of the ``runs`` in step: fields = task(step, history) with
    step the list of (lights, shift) of their next patterns and history the last two steps as (step,
    fields), the last one last (empty at the first step); fields are whatever task returns. The first step
    runs in this thread (it builds the operator's solver), the workers on ``workers`` threads (NumPy
    releases the interpreter lock in its loops)."""
    sets = [runs[i : i + PATTERNS_PER_SOLVE] for i in range(0, len(runs), PATTERNS_PER_SOLVE)]

    def walk(chosen, history=()):
        history = list(history)
        steps = [[run[t] for run in chosen if t < len(run)] for t in range(len(chosen[0]))]
        for step in steps[len(history) :]:
            history = (history + [(step, task(step, history))])[-2:]

    first_step = [run[0] for run in sets[0]]
    first = [(first_step, task(first_step, []))]
    if workers == 1:
        for index, chosen in enumerate(sets):
            walk(chosen, first if index == 0 else ())
        return
    with ThreadPoolExecutor(workers) as pool:
        futures = [pool.submit(walk, chosen, first if index == 0 else ()) for index, chosen in enumerate(sets)]
        for future in futures:
            future.result()


def channel_groups(kappa: np.ndarray, sigma_a: np.ndarray) -> list[list[int]]:
    """The channels [0, 3) grouped by equal kappa and sigma_a [..., 3] (each group's first channel stands
    for its operator), in channel order."""
    groups: list[list[int]] = []
    for c in range(CHANNELS):
        for group in groups:
            first = group[0]
            if np.array_equal(kappa[..., c], kappa[..., first]) and np.array_equal(sigma_a[..., c], sigma_a[..., first]):
                group.append(c)
                break
        else:
            groups.append([c])
    return groups


def _check(kappa, sigma_a, grid, window, workers):
    expected = tuple(grid.shape) + (CHANNELS,)
    if kappa.shape != expected or sigma_a.shape != expected:
        raise ValueError(f"kappa {kappa.shape} and sigma_a {sigma_a.shape} must be [nz, ny, nx, 3] = {expected}")
    if window < 0:
        raise ValueError(f"window must be >= 0, got {window}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")


def responses(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, window: int,
              boundaries: Boundaries = Boundaries(), *, spacing: int | None = None,
              tolerance: float = TOLERANCE, workers: int = 1, gains: np.ndarray | None = None) -> np.ndarray:
    """The local BSSRDF [ny, nx, 2W+1, 2W+1, 3] (mm^-2) of :func:`sssfab.diffusion.reference.responses`, by probing.

    ``gains``: the columns' source gains [ny, nx, 3] (default 1); ``spacing``: of the lights that share a
    solve (default :func:`probing_spacing`);
    ``tolerance``: the probing error it is chosen for, and the solves' accuracy (module docstring);
    ``workers``: threads solving patterns at once (:func:`_walk`).
    """
    _check(kappa, sigma_a, grid, window, workers)
    if spacing is None:
        spacing = probing_spacing(kappa, sigma_a, grid, window, boundaries, tolerance)
    _, ny, nx = grid.shape
    side = 2 * window + 1
    runs = pattern_runs((ny, nx), spacing, workers * PATTERNS_PER_SOLVE)
    out = np.zeros((ny * nx, side, side, CHANNELS))
    channels = channel_groups(kappa, sigma_a)
    progress = _Progress("probed responses", len(channels) * sum(map(len, runs)))
    for same in channels:
        c = same[0]
        operator = Operator(kappa[..., c], sigma_a[..., c], grid, boundaries)
        sources = diffusion.column_sources(operator.kappa, operator.sigma_a, grid, boundaries,
                                           diffusion.channel_gains(gains, c))

        def solve(step, history):
            group, phi = _forward_fields(operator, sources, step, history, tolerance)
            emergent = diffusion._emergent(sources, phi)
            for column, lights in enumerate(group):
                flat, inside = diffusion._window_gather(grid, window, lights)
                out[lights, ..., c] = _read_windows(emergent[:, column], flat, inside)
            progress.advance(len(group))
            return phi

        _walk(solve, runs, workers)
        for other in same[1:]:
            out[..., other] = out[..., c]
    return out.reshape(ny, nx, side, side, CHANNELS)


def objective_and_gradient(kappa: np.ndarray, sigma_a: np.ndarray, grid: Grid, target: np.ndarray,
                           boundaries: Boundaries = Boundaries(), *, spacing: int | None = None,
                           tolerance: float = TOLERANCE, workers: int = 1, tied: bool = False,
                           gains: np.ndarray | None = None):
    """E_p and its gradient dE_p/dkappa, dE_p/dsigma_a [nz, ny, nx, 3] by probing (module docstring), for
    ``target`` [ny, nx, 2W+1, 2W+1, 3] as :func:`sssfab.diffusion.reference.objective_and_gradient` (sigma_a > 0);
    the keywords as :func:`responses`.

    ``tied``: the gradients are [nz, ny, nx, G] instead, entry g the sum over the channels of group g of
    :func:`channel_groups` (module docstring, "Tied channels").
    """
    nz, ny, nx = grid.shape
    side = target.shape[2] if target.ndim == 5 else 0
    if target.shape != (ny, nx, side, side, CHANNELS) or side % 2 == 0:
        raise ValueError(f"target {target.shape} must be [ny, nx, 2W+1, 2W+1, 3] with ny, nx = {ny}, {nx}")
    window = (side - 1) // 2
    _check(kappa, sigma_a, grid, window, workers)
    if np.any(sigma_a <= 0):
        raise ValueError("sigma_a must be positive for the gradient (the source normalisation has an infinite "
                         "slope at sigma_a = 0)")
    if spacing is None:
        spacing = probing_spacing(kappa, sigma_a, grid, window, boundaries, tolerance)
    runs = pattern_runs((ny, nx), spacing, workers * PATTERNS_PER_SOLVE)
    area = grid.pixel_area
    target = target.reshape(ny * nx, side, side, CHANNELS)
    squares = []
    channels = channel_groups(kappa, sigma_a)
    d_kappa = np.zeros(kappa.shape[:-1] + (len(channels) if tied else CHANNELS,))
    d_sigma = np.zeros(d_kappa.shape)
    progress = _Progress("probed objective and gradient", len(channels) * sum(map(len, runs)))
    lock = threading.Lock()
    for index, same in enumerate(channels):
        operator = Operator(kappa[..., same[0]], sigma_a[..., same[0]], grid, boundaries)
        sources = diffusion.column_sources(operator.kappa, operator.sigma_a, grid, boundaries,
                                           diffusion.channel_gains(gains, same[0]))
        adjoints = [same] if tied else [[c] for c in same]  # the channels whose adjoint sources each field sums
        gradients = [diffusion.GradientSum(operator) for _ in adjoints]

        def solve(step, history):
            group, phi = _forward_fields(operator, sources, step, [(s, f[0]) for s, f in history], tolerance)
            n = len(group)
            emergent = diffusion._emergent(sources, phi)
            d_response = np.zeros((ny * nx, n * len(adjoints)))  # dE_p/dR' on every pixel, per pattern and adjoint
            for column, lights in enumerate(group):
                flat, inside = diffusion._window_gather(grid, window, lights)
                windows = _read_windows(emergent[:, column], flat, inside)  # the same for every channel
                for k, summed in enumerate(adjoints):
                    for c in summed:
                        residual = windows - np.where(inside, target[lights, ..., c], 0.0)
                        squares.append(area**2 * float(np.sum(residual**2)))
                        d_response[:, k * n + column] += np.bincount(
                            flat[inside], 2.0 * area**2 * residual[inside], ny * nx)
            adjoint_rhs = (sources.weights[:, :, None] * d_response[None]).reshape(phi.shape[0], -1)
            guesses = [_warm_start([(s, f[1][k]) for s, f in history], step, grid.shape) for k in range(len(adjoints))]
            psi = operator.solve(adjoint_rhs, SOLVE_FRACTION * tolerance,
                                 None if guesses[0] is None else np.concatenate(guesses, axis=1))
            psis = [psi[:, k * n : (k + 1) * n] for k in range(len(adjoints))]
            with lock:
                for k, (gradient, part) in enumerate(zip(gradients, psis)):
                    gradient.add(phi, part, d_response[:, k * n : (k + 1) * n], group)
            progress.advance(n)
            return phi, psis

        _walk(solve, runs, workers)
        for out, gradient in zip([index] if tied else same, gradients):
            d_kappa[..., out], d_sigma[..., out] = gradient.result(sources)
    return math.fsum(squares), d_kappa, d_sigma
