"""Layer boundaries that the finishing tool can cut from both sides.

Two pieces that meet at a boundary are milled separately and glued. Heights
here are up (h = -depth, mm), as a mill sees the piece below the boundary. That
lower piece is milled from above: the tool cannot enter features narrower than
itself, so it leaves the grey *closing* of h by the tool's shape. The upper
piece is turned over and milled from the other side: it leaves the *opening*.
Where closing > opening the two pieces overlap; the largest overlap is the
boundary's *interference* (mm).

Morphology uses the tool as a non-flat structuring element s(u) = -profile(|u|)
on the disk |u| <= radius (flat for a flat end mill): dilation then erosion
(the lowest tool tip that does not gouge, then the envelope of the tool over
those tips) is the closing, erosion then dilation the opening. The surface is
sampled on a grid aligned with its nodes, so the samples hold every node and
square centre, where its creases cross. Outside the block the tool runs free:
the stock around a piece is cut away down to its flat side.

:func:`feasible_boundary` turns a boundary's column depths (the stair a
:class:`sssfab.volume.LayeredVolume` holds) into a piecewise-linear
:class:`~sssfab.fab.heightfield.Heightfield` whose interference is within a
tolerance and whose square means fit the column depths in least squares:
node depths minimise the squared misfit of the square means plus a locally
weighted penalty on the slope changes (second differences of the nodes); the
weights grow where the surface still interferes, until it does nowhere.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.sparse.linalg

from ..volume import LayeredVolume
from .heightfield import Heightfield
from .tools import Tool

log = logging.getLogger(__name__)

#: Default samples per tool radius (or per grid pitch, if smaller) of the interference check.
SAMPLES_PER_RADIUS = 8
#: Weight of the slope-change penalty before any round, relative to the misfit of the square means.
INITIAL_WEIGHT = 1e-3
#: A weight grows in one round by (interference / tolerance) ** WEIGHT_GROWTH_POWER, clipped to
#: [MIN_WEIGHT_GROWTH, MAX_WEIGHT_GROWTH], where the interference exceeds the tolerance.
WEIGHT_GROWTH_POWER = 1.5
MIN_WEIGHT_GROWTH = 2.0
MAX_WEIGHT_GROWTH = 64.0
#: Rounds of reweighting before a boundary is declared infeasible.
MAX_ROUNDS = 40
#: The coarse sampling (times the fine spacing) of the first rounds, used while the interference exceeds
#: COARSE_UNTIL times the tolerance.
COARSE_SAMPLING = 2.0
COARSE_UNTIL = 4.0
#: Side (grid squares) of the tiles in which the interference is recomputed after a change.
TILE_SQUARES = 16
#: Above this fraction of stale tiles, the whole grid is recomputed at once (cheaper than the tiles' margins).
FULL_RECOMPUTE = 0.4
#: Seconds between progress lines.
LOG_INTERVAL_S = 5.0


def default_sample_mm(pitch_mm, tool: Tool) -> float:
    """The sample spacing (mm) of the interference check: min(pitch, radius) / SAMPLES_PER_RADIUS."""
    return min(min(pitch_mm), tool.radius_mm) / SAMPLES_PER_RADIUS


def _corners(values: np.ndarray) -> list[np.ndarray]:
    """The four corners' values [ny, nx] of each square of a node array [ny + 1, nx + 1]."""
    return [values[:-1, :-1], values[:-1, 1:], values[1:, :-1], values[1:, 1:]]


def _samples_per_square(pitch_mm, sample_mm) -> tuple[int, int]:
    """Samples per grid square along (x, y): even, so the square centres are samples, and spaced <= sample_mm."""
    if not sample_mm > 0:
        raise ValueError(f"sample_mm must be positive, got {sample_mm}")
    return tuple(2 * max(1, math.ceil(p / (2.0 * sample_mm))) for p in pitch_mm)


def _sample_indices(n_squares: int, per_square: int) -> tuple[np.ndarray, np.ndarray]:
    """For the samples 0 .. n * per along one axis: the square each lies in, and its place in that square."""
    k = np.arange(n_squares * per_square + 1)
    square = np.minimum(k // per_square, n_squares - 1)
    return square, k - square * per_square


def _sample_surface(surface: Heightfield, per_square: tuple[int, int]) -> np.ndarray:
    """The surface's values on the sample grid [ny * my + 1, nx * mx + 1].

    The surface is linear in its nodes, so the value at a sample is a fixed
    combination of its square's four corners; the weights come from
    :meth:`Heightfield.at` of the four unit corner fields on one square.
    """
    (mx, my), (ny, nx) = per_square, surface.cells
    px, py = surface.pitch_mm
    local_y, local_x = np.mgrid[0 : my + 1, 0 : mx + 1]
    ix, bx = _sample_indices(nx, mx)
    iy, by = _sample_indices(ny, my)
    z = surface.nodes
    values = np.zeros((len(iy), len(ix)))
    for dj, di in ((0, 0), (0, 1), (1, 0), (1, 1)):
        unit = np.zeros((2, 2))
        unit[dj, di] = 1.0
        weight = Heightfield(unit, (px, py)).at(local_x * (px / mx), local_y * (py / my))
        values += weight[by[:, None], bx[None, :]] * z[(iy + dj)[:, None], (ix + di)[None, :]]
    return values


def _sample_stair(depths: np.ndarray, per_square: tuple[int, int]) -> np.ndarray:
    """Column depths [ny, nx] as a stair on the sample grid (a sample between two squares takes the later one's)."""
    (mx, my), (ny, nx) = per_square, depths.shape
    return depths[_sample_indices(ny, my)[0][:, None], _sample_indices(nx, mx)[0][None, :]]


def _structuring_element(tool: Tool, step_mm: tuple[float, float]):
    """(footprint, structure or None for a flat tool) of the tool on the sample grid of spacing step_mm (x, y)."""
    sx, sy = step_mm
    ax, ay = math.floor(tool.radius_mm / sx + 1e-9), math.floor(tool.radius_mm / sy + 1e-9)
    v, u = np.mgrid[-ay : ay + 1, -ax : ax + 1]
    profile = tool.profile(np.hypot(u * sx, v * sy))
    footprint = np.isfinite(profile)
    if np.all(profile[footprint] == 0.0):
        return footprint, None
    return footprint, np.where(footprint, -profile, 0.0)


def _interference_map(depth_samples: np.ndarray, tool: Tool, step_mm) -> np.ndarray:
    """Closing minus opening (mm) of the heights -depth_samples by the tool, on the sample grid."""
    heights = -depth_samples
    footprint, structure = _structuring_element(tool, step_mm)
    # Around the block, heights far below (for the closing) or above (for the opening) any the tool
    # meets there: it runs free beyond the edges. The pad holds the tool centres that reach into the block.
    pad = (footprint.shape[0] // 2, footprint.shape[1] // 2)
    margin = float(np.ptp(heights)) + tool.radius_mm + 1.0
    crop = (slice(pad[0], pad[0] + heights.shape[0]), slice(pad[1], pad[1] + heights.shape[1]))

    def padded(value):
        return np.pad(heights, [(pad[0],) * 2, (pad[1],) * 2], constant_values=value)

    closing = scipy.ndimage.grey_closing(
        padded(heights.min() - margin), footprint=footprint, structure=structure, mode="nearest"
    )[crop]
    opening = scipy.ndimage.grey_opening(
        padded(heights.max() + margin), footprint=footprint, structure=structure, mode="nearest"
    )[crop]
    return closing - opening


def _sample_steps(pitch_mm, per_square) -> tuple[float, float]:
    return (pitch_mm[0] / per_square[0], pitch_mm[1] / per_square[1])


def interference_mm(surface: Heightfield, tool: Tool, sample_mm: float) -> float:
    """Largest closing minus opening (mm) of a boundary surface (depths) by the tool, sampled at <= sample_mm."""
    per_square = _samples_per_square(surface.pitch_mm, sample_mm)
    samples = _sample_surface(surface, per_square)
    return float(_interference_map(samples, tool, _sample_steps(surface.pitch_mm, per_square)).max())


def stair_interference_mm(depths: np.ndarray, pitch_mm, tool: Tool, sample_mm: float) -> float:
    """Largest closing minus opening (mm) of column depths [ny, nx] taken as a stair."""
    per_square = _samples_per_square(pitch_mm, sample_mm)
    samples = _sample_stair(np.asarray(depths, float), per_square)
    return float(_interference_map(samples, tool, _sample_steps(pitch_mm, per_square)).max())


def _stencil(nodes: list[np.ndarray], coefficients, n_nodes: int) -> scipy.sparse.csr_matrix:
    """Sparse operator whose row r is sum_k coefficients[k] * z[nodes[k].flat[r]] (nodes: flat node indices)."""
    n_rows = nodes[0].size
    rows = np.tile(np.arange(n_rows), len(nodes))
    columns = np.concatenate([n.ravel() for n in nodes])
    values = np.repeat(np.asarray(coefficients, float), n_rows)
    return scipy.sparse.csr_matrix((values, (rows, columns)), shape=(n_rows, n_nodes))


class _SmoothFit:
    """Node depths minimising |square means - depths|^2 + the weighted squared slope changes.

    The slope changes are the second differences of the nodes along x and
    along y (at the inner nodes) and the twist of each square (z00 - z10 -
    z01 + z11: the crease across its diagonals, none where its corners are
    coplanar), each divided by its span; times the tool radius they are
    lengths (mm), so the weights are plain numbers.
    """

    def __init__(self, depths: np.ndarray, pitch_mm, radius_mm: float):
        ny, nx = depths.shape
        px, py = pitch_mm
        index = np.arange((ny + 1) * (nx + 1)).reshape(ny + 1, nx + 1)
        corners = _corners(index)
        bend = np.array([1.0, -2.0, 1.0]) * radius_mm
        self.mean = _stencil(corners, [0.25] * 4, index.size)
        self.twist = _stencil(corners, np.array([1.0, -1.0, -1.0, 1.0]) * radius_mm / math.hypot(px, py), index.size)
        self.bend_x = _stencil([index[:, :-2], index[:, 1:-1], index[:, 2:]], bend / px, index.size)
        self.bend_y = _stencil([index[:-2], index[1:-1], index[2:]], bend / py, index.size)
        self.right_side = self.mean.T @ depths.ravel()
        self.node_shape = index.shape

    def solve(self, node_weight: np.ndarray, square_weight: np.ndarray) -> np.ndarray:
        """Node depths [ny + 1, nx + 1] for the weights of the bends at the nodes and of the squares' twists."""
        normal = self.mean.T @ self.mean
        for operator, weight in (
            (self.twist, square_weight),
            (self.bend_x, node_weight[:, 1:-1]),
            (self.bend_y, node_weight[1:-1]),
        ):
            normal = normal + operator.T @ scipy.sparse.diags(weight.ravel()) @ operator
        factor = scipy.sparse.linalg.splu(normal.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        return factor.solve(self.right_side).reshape(self.node_shape)


def _square_excess(interference: np.ndarray, per_square, shape) -> np.ndarray:
    """Largest interference over each closed grid square [ny, nx] of a sample map."""
    (mx, my), (ny, nx) = per_square, shape
    inner = interference[: ny * my, : nx * mx].reshape(ny, my, nx, mx).max(axis=(1, 3))
    # The samples on each square's far edges (x = (i + 1) px, y = (j + 1) py).
    far_x = interference[: ny * my, mx::mx].reshape(ny, my, nx).max(axis=1)
    far_y = interference[my::my, : nx * mx].reshape(ny, nx, mx).max(axis=2)
    corner = interference[my::my, mx::mx]
    return np.maximum.reduce([inner, far_x, far_y, corner])


class _SquareInterference:
    """The interference over each grid square of successive surfaces, recomputed only where it may exceed a bound.

    Closing and opening at a point depend on the surface within twice the
    tool radius (``reach`` squares), and both move by at most the largest
    change of the surface there. So after the nodes change by dz, a square's
    interference is at most its last value plus twice the largest |dz| within
    reach; only the tiles holding a changed square whose bound exceeds
    ``limit_mm`` are recomputed, each with a margin of ``reach`` squares.
    """

    def __init__(self, tool: Tool, pitch_mm, per_square, shape, limit_mm: float):
        self.tool, self.pitch_mm, self.per_square = tool, pitch_mm, per_square
        self.shape, self.limit_mm = shape, limit_mm
        self.steps = _sample_steps(pitch_mm, per_square)
        self.reach = tuple(math.ceil(2.0 * tool.radius_mm / p) for p in pitch_mm[::-1])  # squares (y, x)
        self.nodes = None
        self.excess = None

    def _window(self, nodes, rows: slice, columns: slice) -> np.ndarray:
        """Exact interference over the squares [rows, columns], from the surface around them."""
        (ry, rx), (ny, nx) = self.reach, self.shape
        j0, j1 = max(rows.start - ry, 0), min(rows.stop + ry, ny)
        i0, i1 = max(columns.start - rx, 0), min(columns.stop + rx, nx)
        part = Heightfield(nodes[j0 : j1 + 1, i0 : i1 + 1], self.pitch_mm)
        interference = _interference_map(_sample_surface(part, self.per_square), self.tool, self.steps)
        excess = _square_excess(interference, self.per_square, part.cells)
        return excess[rows.start - j0 : rows.stop - j0, columns.start - i0 : columns.stop - i0]

    def update(self, nodes: np.ndarray) -> np.ndarray:
        """Per-square interference [ny, nx] of the surface with these nodes: exact, or a bound below ``limit_mm``.

        A square above ``limit_mm`` is exact (an unchanged one keeps its last value).
        """
        ny, nx = self.shape
        if self.nodes is None:
            self.excess = self._window(nodes, slice(0, ny), slice(0, nx))
        else:
            change = np.maximum.reduce(_corners(np.abs(nodes - self.nodes)))
            size = (2 * self.reach[0] + 1, 2 * self.reach[1] + 1)
            near_change = scipy.ndimage.maximum_filter(change, size=size, mode="nearest")
            bound = self.excess + 2.0 * near_change
            tiles = [
                (slice(j, min(j + TILE_SQUARES, ny)), slice(i, min(i + TILE_SQUARES, nx)))
                for j in range(0, ny, TILE_SQUARES)
                for i in range(0, nx, TILE_SQUARES)
            ]
            stale = [tile for tile in tiles if np.any((bound[tile] > self.limit_mm) & (near_change[tile] > 0))]
            if len(stale) > FULL_RECOMPUTE * len(tiles):
                self.excess = self._window(nodes, slice(0, ny), slice(0, nx))
            else:
                self.excess = bound
                for tile in stale:
                    self.excess[tile] = self._window(nodes, *tile)
        self.nodes = nodes
        return self.excess


def feasible_boundary(
    depths, pitch_mm, tool: Tool, tolerance_mm: float = 0.02, sample_mm: float | None = None
) -> Heightfield:
    """A boundary surface (depths, nodes at the columns' corners) that both sides can cut with ``tool``.

    depths: column depths [Ny, Nx] (mm); column (y, x) is the square
    [x px, (x + 1) px] x [y py, (y + 1) py]. The result's interference
    (:func:`interference_mm` at ``sample_mm``, default :func:`default_sample_mm`)
    is at most ``tolerance_mm`` and its square means fit ``depths`` as closely
    as the slope-change penalty that feasibility needs allows. A flat boundary
    comes back unchanged. Raises ValueError if no feasible surface is found
    in MAX_ROUNDS rounds.
    """
    depths = np.asarray(depths, float)
    if depths.ndim != 2 or not np.all(np.isfinite(depths)):
        raise ValueError(f"boundary depths must be a finite 2D array [Ny, Nx], got shape {depths.shape}")
    if not tolerance_mm > 0:
        raise ValueError(f"tolerance_mm must be positive, got {tolerance_mm}")
    pitch_mm = (float(pitch_mm[0]), float(pitch_mm[1]))
    if not min(pitch_mm) > 0:
        raise ValueError(f"pitch_mm must be two positive lengths (mm), got {pitch_mm}")
    if np.all(depths == depths.flat[0]):
        return Heightfield(np.full((depths.shape[0] + 1, depths.shape[1] + 1), depths.flat[0]), pitch_mm)
    sample_mm = default_sample_mm(pitch_mm, tool) if sample_mm is None else sample_mm
    fit = _SmoothFit(depths, pitch_mm, tool.radius_mm)
    # Far from feasible, a coarser sampling tells well enough where to smooth.
    coarse = _SquareInterference(
        tool, pitch_mm, _samples_per_square(pitch_mm, COARSE_SAMPLING * sample_mm), depths.shape, tolerance_mm
    )
    fine = _SquareInterference(tool, pitch_mm, _samples_per_square(pitch_mm, sample_mm), depths.shape, tolerance_mm)
    squares = coarse
    square_weight = np.full(depths.shape, INITIAL_WEIGHT)
    node_weight = np.full((depths.shape[0] + 1, depths.shape[1] + 1), INITIAL_WEIGHT)
    last_log = time.monotonic()
    for round_ in range(1, MAX_ROUNDS + 1):
        nodes = fit.solve(node_weight, square_weight)
        excess = squares.update(nodes)
        if squares is coarse and excess.max() <= COARSE_UNTIL * tolerance_mm:
            squares = fine
            excess = squares.update(nodes)
        worst = float(excess.max())
        if time.monotonic() - last_log > LOG_INTERVAL_S:
            log.info("boundary round %d: interference %.4f mm (tolerance %.4f mm)", round_, worst, tolerance_mm)
            last_log = time.monotonic()
        if squares is fine and worst <= tolerance_mm:
            return Heightfield(nodes, pitch_mm)
        growth = np.clip((excess / tolerance_mm) ** WEIGHT_GROWTH_POWER, MIN_WEIGHT_GROWTH, MAX_WEIGHT_GROWTH)
        growth = np.where(excess > tolerance_mm, growth, 1.0)
        # A square's interference comes from the creases along its edges and diagonals:
        # the bends at its corners and its twist, and those of its neighbours.
        square_growth = scipy.ndimage.maximum_filter(growth, size=3, mode="nearest")
        node_growth = np.maximum.reduce(_corners(np.pad(square_growth, 1, mode="edge")))
        square_weight = square_weight * square_growth
        node_weight = node_weight * node_growth
    raise ValueError(
        f"no boundary surface within the interference tolerance {tolerance_mm} mm found in {MAX_ROUNDS} rounds "
        f"(the last interferes by {worst:.4f} mm)"
    )


def _check_layer_thickness(before: np.ndarray, surfaces: list[Heightfield], min_layer_mm: float) -> None:
    """Raise ValueError where a layer made from the surfaces is thinner than allowed.

    A column whose layer was at least ``min_layer_mm`` thick must stay so over
    its whole square (the least of its corners: the thickness is piecewise
    linear too); elsewhere the layer's boundaries must not cross.
    """
    for layer in range(before.shape[-1]):
        thickness = surfaces[layer + 1].nodes - surfaces[layer].nodes
        least = np.minimum.reduce(_corners(thickness))
        was_thick = before[..., layer] >= min_layer_mm - 1e-9
        for mask, limit, what in (
            (was_thick, min_layer_mm - 1e-9, f"less than min_layer_mm = {min_layer_mm} mm"),
            (~was_thick, -1e-12, "its boundaries cross"),
        ):
            bad = mask & (least < limit)
            if np.any(bad):
                j, i = np.argwhere(bad)[0]
                raise ValueError(
                    f"layer {layer}: at column (y={j}, x={i}) it is {least[j, i]:.4f} mm thick where its boundaries "
                    f"are made cuttable ({what}; it was {before[j, i, layer]:.4f} mm)"
                )


def make_feasible(
    volume: LayeredVolume, tool: Tool, max_shift_mm: float, tolerance_mm: float, min_layer_mm: float,
    sample_mm: float | None = None,
):
    """Every inner boundary of ``volume`` made cuttable from both sides by ``tool`` (:func:`feasible_boundary`).

    Returns (surfaces, volume_as_made, report): the N_l + 1 boundary surfaces
    (Heightfields of depths, the outer faces flat at 0 and the thickness); the
    LayeredVolume whose boundary depths are the square means of those
    surfaces, i.e. the volume that will really be made; and a JSON-able report
    with, per inner boundary, the largest and RMS shift of the column depths
    (mm), the interference of the column depths as a stair and that of the
    surface (mm). Raises ValueError naming the boundary and column if a column
    moves more than ``max_shift_mm`` (or no feasible surface is found), and
    naming the layer and column if a column whose layer was at least
    ``min_layer_mm`` thick gets thinner than that anywhere over its square, or
    a layer's boundaries cross.
    """
    if not max_shift_mm > 0:
        raise ValueError(f"max_shift_mm must be positive, got {max_shift_mm}")
    depths = volume.boundaries
    pitch_mm = (float(volume.voxel_mm[0]), float(volume.voxel_mm[1]))
    if not np.all(depths[..., 0] == 0.0):
        raise ValueError("volume boundaries[..., 0] must be 0 (the top face) in every column")
    thickness_mm = float(depths[0, 0, -1])
    if not np.all(depths[..., -1] == thickness_mm):
        raise ValueError("volume boundaries[..., -1] must be one thickness in every column (a flat bottom face)")
    sample_mm = default_sample_mm(pitch_mm, tool) if sample_mm is None else sample_mm
    ny, nx, n_layers = volume.materials.shape
    surfaces = [Heightfield(np.zeros((ny + 1, nx + 1)), pitch_mm)]
    entries = []
    for boundary in range(1, n_layers):
        started = time.monotonic()
        try:
            surface = feasible_boundary(depths[..., boundary], pitch_mm, tool, tolerance_mm, sample_mm)
        except ValueError as error:
            raise ValueError(f"boundary {boundary} (between layers {boundary - 1} and {boundary}): {error}") from error
        shift = surface.cell_means() - depths[..., boundary]
        j, i = np.unravel_index(np.argmax(np.abs(shift)), shift.shape)
        if abs(shift[j, i]) > max_shift_mm:
            raise ValueError(
                f"boundary {boundary} (between layers {boundary - 1} and {boundary}): column (y={j}, x={i}) moves "
                f"{shift[j, i]:+.4f} mm to be cuttable by tool {tool.number}, more than max_shift_mm = {max_shift_mm}"
            )
        entries.append(
            {
                "boundary": boundary,
                "max_shift_mm": float(abs(shift[j, i])),
                "rms_shift_mm": float(np.sqrt(np.mean(shift**2))),
                "raw_interference_mm": stair_interference_mm(depths[..., boundary], pitch_mm, tool, sample_mm),
                "interference_mm": interference_mm(surface, tool, sample_mm),
            }
        )
        log.info(
            "boundary %d: shift up to %.3f mm, interference %.3f -> %.4f mm (%.1f s)", boundary,
            entries[-1]["max_shift_mm"], entries[-1]["raw_interference_mm"], entries[-1]["interference_mm"],
            time.monotonic() - started,
        )
        surfaces.append(surface)
    surfaces.append(Heightfield(np.full((ny + 1, nx + 1), thickness_mm), pitch_mm))
    _check_layer_thickness(volume.thickness_mm, surfaces, min_layer_mm)
    as_made = np.stack([depths[..., 0]] + [s.cell_means() for s in surfaces[1:-1]] + [depths[..., -1]], axis=-1)
    volume_as_made = LayeredVolume(volume.material_names, volume.materials.copy(), as_made, volume.voxel_mm)
    report = {
        "tool": {"number": tool.number, "kind": tool.kind, "diameter_mm": tool.diameter_mm},
        "tolerance_mm": tolerance_mm,
        "sample_mm": sample_mm,
        "boundaries": entries,
    }
    return surfaces, volume_as_made, report
