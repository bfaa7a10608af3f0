"""Milling toolpaths of one piece: roughing, rest machining, finishing or facing (:func:`plan`).

Frame: the piece's machine frame (:mod:`sssfab.fab.heightfield`): x, y on the
table, Z up, the flat side on the table at Z = 0, the shaped side at Z =
``piece.machining_heights()``; the stock fills the footprint [0, X] x [0, Y]
from Z = 0 to the stock top. Tool positions are tool-tip points (x, y, Z) in
mm; tool heights over the surface come from :mod:`sssfab.fab.dropcutter`.

Planning: roughing with a flat end mill in levels from the top of the
thickest block within the stock's tolerance down, rest machining with
smaller tools where the earlier ones left material, both leaving the finish
allowance above their drop-cutter surface; then finishing
(:func:`sssfab.fab.finishing.finish`). A flat shaped side (a slab) is
instead faced: one zig-zag of the flat roughing tool at the surface's
height, rows at most the roughing stepover apart from edge to edge, which
cuts the plane exactly (a flat end mill leaves no scallop). Cuts are
separated by retracts to the safe height.

Entries. No tool goes straight down into material. A cut that starts on the
footprint's edge where material may stand (every roughing level, the
finishing rasters, the facing, a rest run from the edge) is led in
(:func:`sssfab.fab.cuts.lead_in`): the tool goes down beside the stock, more
than its radius away, and feeds in sideways at the cut's first height. A
rest run inside the footprint starts where the planner's bound of the
material under the tool is no higher than the tip, so that its plunge meets
none; finishing lines inside it ramp down over finished surface. The
simulation of :func:`sssfab.fab.machining.verify` checks all of them.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.ndimage

from . import finishing
from .cuts import Cut, Operation, drop_collinear, lead_in, mask_runs
from .dropcutter import SurfaceFeatures, drop_cutter
from .heightfield import Piece
from .machining import Stock
from .tools import Tool

if TYPE_CHECKING:
    from .mill import MillSettings

log = logging.getLogger(__name__)

#: Largest roughing and rest sample spacing (mm).
ROUGH_SPACING_MM = 0.1
#: Finest roughing and rest sample spacing (mm); a smaller allowance over a steeper surface is refused.
MIN_ROUGH_SPACING_MM = 0.01
#: Material thinner than this (mm) is not worth a rest pass.
MIN_CUT_MM = 0.01
@dataclass(frozen=True)
class _Grid:
    """The planning grid: nodes x [nx], y [ny] (mm) over the footprint; roughing and rest positions are nodes."""

    x: np.ndarray
    y: np.ndarray

    @classmethod
    def over(cls, size_mm, spacing_mm) -> "_Grid":
        nx, ny = (int(np.ceil(extent / spacing_mm - 1e-9)) + 1 for extent in size_mm)
        return cls(np.linspace(0.0, size_mm[0], nx), np.linspace(0.0, size_mm[1], ny))

    @property
    def spacing(self) -> tuple[float, float]:
        return (self.x[1] - self.x[0], self.y[1] - self.y[0])

    @property
    def half_diagonal(self) -> float:
        """Farthest any footprint point lies from its nearest node (mm)."""
        return 0.5 * float(np.hypot(*self.spacing))


def _raster_rows(n_rows: int, stepover_mm: float, spacing_mm: float) -> np.ndarray:
    """Row indices of raster lines at most ``stepover_mm`` apart, the first and the last row included."""
    step = max(1, int(np.floor(stepover_mm / spacing_mm + 1e-9)))
    rows = np.arange(0, n_rows, step)
    return rows if rows[-1] == n_rows - 1 else np.append(rows, n_rows - 1)


def _material_in_disk(remaining: np.ndarray, grid: _Grid, rows: np.ndarray, radius_mm: float) -> np.ndarray:
    """Upper bound [len(rows), nx] of the material under a tool of ``radius_mm`` at the nodes of ``rows``.

    ``remaining`` bounds the material within half a grid diagonal of each node
    (see :func:`_lower_remaining`), so the maximum over the nodes of a square
    window of half-width radius + half diagonal bounds the whole disk.
    """
    gx, gy = grid.spacing
    reach = radius_mm + grid.half_diagonal
    wide = scipy.ndimage.maximum_filter1d(remaining, 2 * int(np.ceil(reach / gy)) + 1, axis=0, mode="nearest")
    return scipy.ndimage.maximum_filter1d(wide[rows], 2 * int(np.ceil(reach / gx)) + 1, axis=1, mode="nearest")


def _lower_remaining(remaining: np.ndarray, grid: _Grid, rows: np.ndarray, z_rows: np.ndarray, tool: Tool):
    """Lower ``remaining`` (in place) by what a tool removed with its tip at nodes (rows, :) at heights ``z_rows``.

    ``z_rows`` [len(rows), nx], inf where the tool did not go. After it, every
    point within half a grid diagonal (delta) of a node q holds no material above
    remaining[q]: the tool at p removed everything above z(p) + profile(d) at
    distance d <= R, and a point near q is at most |q - p| + delta from p.
    """
    gx, gy = grid.spacing
    delta = grid.half_diagonal
    reach = tool.radius_mm - delta
    if reach <= 0.0:
        return
    wy = int(np.floor(reach / gy))
    for row, z in zip(rows, z_rows):
        if not np.isfinite(z).any():
            continue
        for dy in range(-wy, wy + 1):
            target = row + dy
            if not 0 <= target < len(grid.y):
                continue
            wx = int(np.floor(np.sqrt(reach**2 - (dy * gy) ** 2) / gx))
            distance = np.hypot(np.arange(-wx, wx + 1) * gx, dy * gy)
            lowered = scipy.ndimage.grey_erosion(z, structure=-tool.profile(distance + delta), mode="constant",
                                                 cval=np.inf)
            np.minimum(remaining[target], lowered, out=remaining[target])


def _zigzag(rows: np.ndarray, n_cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Node indices (row, col) of a zig-zag raster along x over ``rows``, linked along the edge columns."""
    row_parts, col_parts = [], []
    for k, row in enumerate(rows):
        cols = np.arange(n_cols) if k % 2 == 0 else np.arange(n_cols - 1, -1, -1)
        row_parts.append(np.full(n_cols, row))
        col_parts.append(cols)
        if k + 1 < len(rows):
            link = np.arange(row + 1, rows[k + 1])
            row_parts.append(link)
            col_parts.append(np.full(len(link), cols[-1]))
    return np.concatenate(row_parts), np.concatenate(col_parts)


def _levels(top: float, bottom: float, step: float) -> np.ndarray:
    """Heights from below ``top`` down to ``bottom``, at most ``step`` apart, ``bottom`` last."""
    count = max(1, int(np.ceil((top - bottom) / step - 1e-9)))
    return top - (top - bottom) * np.arange(1, count + 1) / count


def _corridor_vertices(s, lo, hi, z) -> list[int]:
    """Samples (first and last kept) whose polyline through ``z`` stays within [lo, hi] at every sample.

    s: positions along a straight leg; greedy: from each kept sample, the
    farthest next sample whose chord from it passes every sample in between
    within its bounds (the cone of feasible slopes, narrowed sample by sample).
    """
    s, lo, hi, z = s.tolist(), lo.tolist(), hi.tolist(), z.tolist()
    kept, k, n = [0], 0, len(s)
    while k < n - 1:
        low, high, reach, i = -math.inf, math.inf, k + 1, k + 1
        while i < n:
            run = s[i] - s[k]
            if low <= (z[i] - z[k]) / run <= high:
                reach = i
            low, high = max(low, (lo[i] - z[k]) / run), min(high, (hi[i] - z[k]) / run)
            if low > high:
                break
            i += 1
        kept.append(reach)
        k = reach
    return kept


def _floor_vertices(xy: np.ndarray, floor: np.ndarray, slack_below: float, slack_above: float) -> np.ndarray:
    """Vertices (sample indices) of a simplified floor along a path of straight legs through samples ``xy`` [n, 2].

    The polyline through floor[vertices] stays within [floor - slack_below,
    floor + slack_above] at every sample; the corners of the path are vertices.
    """
    step = np.sign(np.diff(xy, axis=0))
    corners = np.flatnonzero(np.any(step[1:] != step[:-1], axis=1)) + 1
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    vertices = [np.array([0])]
    for first, last in zip(np.concatenate([[0], corners]), np.concatenate([corners, [len(xy) - 1]])):
        leg = slice(first, last + 1)
        kept = _corridor_vertices(along[leg], floor[leg] - slack_below, floor[leg] + slack_above, floor[leg])
        vertices.append(first + np.array(kept[1:]))
    return np.concatenate(vertices)


def _over_level(points: np.ndarray, level: float) -> np.ndarray:
    """The polyline max(level, z) of a polyline [n, 3], with the points where it crosses the level added."""
    z = points[:, 2]
    a, b = points[:-1], points[1:]
    crossing = (z[:-1] - level) * (z[1:] - level) < 0.0
    t = ((level - a[crossing, 2]) / (b[crossing, 2] - a[crossing, 2]))[:, None]
    added = a[crossing] + t * (b[crossing] - a[crossing])
    order = np.concatenate([np.arange(len(points)), np.flatnonzero(crossing) + 0.5])
    out = np.concatenate([points, added])[np.argsort(order, kind="stable")]
    out[:, 2] = np.maximum(out[:, 2], level)
    return out


def _interpolated(xy: np.ndarray, vertices: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """The simplified floor's height at every sample of the path."""
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    return np.interp(along, along[vertices], floor[vertices])


def _roughing(surface, tool, grid, stock, allowance, stepdown, stepover,
              gap) -> tuple[Operation, np.ndarray, np.ndarray]:
    """Levels of zig-zag rasters from the stock top down; each follows max(level, floor).

    The floor is drop-cutter + allowance at the samples, simplified within
    [allowance / 2 + gap, 1.5 allowance] above the drop-cutter (``gap``: how far
    the drop-cutter can rise above a straight line between samples), so it
    never comes nearer than half the allowance to the piece. Every level
    follows the same floor over the same path, so none cuts deeper than the
    step between levels. Returns the operation, its raster rows and the tip
    heights of its last level at their nodes.
    """
    rows = _raster_rows(len(grid.y), stepover * tool.diameter_mm, grid.spacing[1])
    path_rows, path_cols = _zigzag(rows, len(grid.x))
    xy = np.column_stack([grid.x[path_cols], grid.y[path_rows]])
    floor = drop_cutter(surface, tool, xy[:, 0], xy[:, 1]) + allowance
    vertices = _floor_vertices(xy, floor, 0.5 * allowance - gap, 0.5 * allowance)
    floor_path = np.column_stack([xy[vertices], floor[vertices]])
    tips = _interpolated(xy, vertices, floor)
    top = stock.max_top_mm
    cuts = [Cut(drop_collinear(lead_in(_over_level(floor_path, level), (1.0, 0.0), tool.radius_mm)), top)
            for level in _levels(top, float(floor[vertices].min()), stepdown)]
    on_lines = np.full((len(rows), len(grid.x)), np.inf)
    line_index = np.searchsorted(rows, path_rows)
    is_line = rows[np.minimum(line_index, len(rows) - 1)] == path_rows
    on_lines[line_index[is_line], path_cols[is_line]] = tips[is_line]
    log.info("roughing with tool %d: %d levels of %d lines, %d samples, %d floor vertices", tool.number, len(cuts),
             len(rows), len(xy), len(vertices))
    return Operation("roughing", tool, cuts), rows, on_lines


def _rest(surface, tool, grid, remaining, allowance, stepdown, stepover,
          gap) -> tuple[Operation | None, np.ndarray, np.ndarray]:
    """Rest machining: zig-zag rasters of ``tool``, in levels, only where it would remove material.

    The floor along each raster line is simplified as in :func:`_roughing`.
    The material under the tool at a node is bounded by
    :func:`_material_in_disk` of what earlier tools left (``remaining``) and by
    the tool's own tip at the previous level there; a level visits the nodes
    where that bound exceeds its tip by more than ``MIN_CUT_MM``, each run
    extended by the tool radius and runs closer than two diameters joined.
    A run starts where the bound is no higher than the tip (:func:`_clear_entries`),
    else on the footprint's edge, led in from beside the stock. Levels are
    spaced ``stepdown - MIN_CUT_MM`` apart, so no pass cuts deeper than the
    step down.
    """
    gx = grid.spacing[0]
    rows = _raster_rows(len(grid.y), stepover * tool.diameter_mm, grid.spacing[1])
    xx, yy = np.meshgrid(grid.x, grid.y[rows])
    exact = drop_cutter(surface, tool, xx, yy) + allowance
    line = np.column_stack([grid.x, np.zeros_like(grid.x)])
    vertices = [_floor_vertices(line, row, 0.5 * allowance - gap, 0.5 * allowance) for row in exact]
    floor = np.array([_interpolated(line, v, row) for v, row in zip(vertices, exact)])
    material = _material_in_disk(remaining, grid, rows, tool.radius_mm)
    needed = material - floor > MIN_CUT_MM
    visited_low = np.full(floor.shape, np.inf)
    if not needed.any():
        log.info("rest machining with tool %d: nothing left for it", tool.number)
        return None, rows, visited_low
    extend = int(np.ceil(tool.radius_mm / gx))
    bridge = int(np.ceil(2 * tool.diameter_mm / gx))
    previous = np.full(floor.shape, np.inf)
    cuts = []
    levels = _levels(float(material[needed].max()), float(floor[needed].min()), stepdown - MIN_CUT_MM)
    for level in levels:
        z = np.maximum(level, floor)
        bound = np.minimum(material, previous)
        cutting = bound - z > MIN_CUT_MM
        visit = scipy.ndimage.binary_dilation(cutting, structure=np.ones((1, 2 * extend + 1), bool))
        visit = scipy.ndimage.binary_closing(visit, structure=np.ones((1, bridge + 1), bool)) | visit
        clear = bound <= z
        for k in range(len(rows)):
            travel = slice(None) if k % 2 == 0 else slice(None, None, -1)  # the row's nodes in the order of travel
            visit[k, travel] = _clear_entries(visit[k, travel], clear[k, travel])
            runs = mask_runs(visit[k])
            for a, b in (reversed(runs) if k % 2 else runs):
                inner = vertices[k][(vertices[k] > a) & (vertices[k] < b - 1)]
                cols = np.concatenate([[a], inner, [b - 1]]) if b - 1 > a else np.array([a])
                points = _over_level(np.column_stack([grid.x[cols], np.full(len(cols), grid.y[rows[k]]),
                                                      floor[k, cols]]), level)[travel]
                entry = b - 1 if k % 2 else a
                if not clear[k, entry]:  # on the footprint's edge
                    points = lead_in(points, (-1.0 if k % 2 else 1.0, 0.0), tool.radius_mm)
                cuts.append(Cut(drop_collinear(points), float(material[k, entry])))
        previous = np.where(visit, z, previous)
        visited_low = np.where(visit, np.minimum(visited_low, z), visited_low)
    log.info("rest machining with tool %d: %d levels, %d cuts", tool.number, len(levels), len(cuts))
    return Operation("rest", tool, cuts), rows, visited_low


def _clear_entries(visit: np.ndarray, clear: np.ndarray) -> np.ndarray:
    """``visit``, one raster line's nodes in the order of travel, with each run started where ``clear`` (no
    material under the tool at its tip) at or before its start, or at the line's first node; a run that
    meets the one before it joins it."""
    visit = visit.copy()
    for start, _ in mask_runs(visit):
        entry = start
        while entry > 0 and not clear[entry] and not visit[entry - 1]:
            entry -= 1
        visit[entry:start] = True
    return visit


def _facing(height_mm: float, tool: Tool, size_mm, stepover: float, material_top_mm: float) -> Operation:
    """One zig-zag of a flat end mill at ``height_mm`` over the footprint [0, X] x [0, Y] (mm): rows along
    x from y = 0 to y = Y at most ``stepover`` tool diameters apart, so the disks cover the footprint."""
    width, depth = (float(v) for v in size_mm)
    n_rows = max(2, math.ceil(depth / (stepover * tool.diameter_mm)) + 1)
    points = []
    for row, y in enumerate(np.linspace(0.0, depth, n_rows)):
        xs = (0.0, width) if row % 2 == 0 else (width, 0.0)
        points += [(xs[0], y, height_mm), (xs[1], y, height_mm)]
    log.info("facing with tool %d at %.4f mm: %d rows", tool.number, height_mm, n_rows)
    return Operation("facing", tool, [Cut(lead_in(np.array(points), (1.0, 0.0), tool.radius_mm), material_top_mm)])


def plan(piece: Piece, stock: Stock, mill: "MillSettings") -> list[Operation]:
    """The operations that mill ``piece`` from ``stock``: roughing, rest machining with each rest tool, and
    finishing, or facing where the shaped side is flat (module docstring).

    Roughing and rest passes run over the nodes of a planning grid at most
    allowance / (steepest slope) apart: between two samples the flat
    drop-cutter (which is steepest-Lipschitz) rises at most half the spacing
    times the steepest slope above the straight line, and their floors keep
    that much more than half the allowance above it at the samples.
    """
    surface = piece.machining_heights()
    if not np.allclose(stock.size_mm, surface.extent_mm, rtol=0.0, atol=1e-9):
        raise ValueError(f"stock {stock.size_mm} mm: expected the footprint of piece {piece.name}, "
                         f"{surface.extent_mm} mm")
    if stock.min_top_mm < surface.nodes.max():
        raise ValueError(f"stock of {stock.top_mm} +- {stock.tolerance_mm} mm: its thinnest block is below the highest "
                         f"point of piece {piece.name}, {surface.nodes.max():.4f} mm")
    allowance = mill.finish_allowance_mm
    steepest = float(SurfaceFeatures(surface).slope.max())
    spacing = min(ROUGH_SPACING_MM, allowance / max(steepest, 1e-9))
    if spacing < MIN_ROUGH_SPACING_MM:
        raise ValueError(f"fabrication.mill.finish_allowance_mm = {allowance}: over slopes up to {steepest:.3g} the roughing "
                         f"samples would have to be {spacing:.3g} mm apart (at least {MIN_ROUGH_SPACING_MM} mm); "
                         "raise the allowance")
    grid = _Grid.over(stock.size_mm, spacing)
    remaining = np.full((len(grid.y), len(grid.x)), stock.max_top_mm)
    gap = 0.5 * steepest * max(grid.spacing)  # the flat drop-cutter is steepest-Lipschitz
    roughing_tool = mill.roughing_tool
    operation, rows, z_rows = _roughing(surface, roughing_tool, grid, stock, allowance, mill.stepdown_mm,
                                        mill.roughing_stepover, gap)
    operations = [operation]
    _lower_remaining(remaining, grid, rows, z_rows, roughing_tool)
    for tool in mill.rest_tools:
        operation, rows, z_rows = _rest(surface, tool, grid, remaining, allowance, mill.stepdown_mm,
                                        mill.roughing_stepover, gap)
        if operation is not None:
            operations.append(operation)
            _lower_remaining(remaining, grid, rows, z_rows, tool)
    if surface.is_flat():
        operations.append(_facing(float(surface.nodes[0, 0]), roughing_tool, stock.size_mm,
                                  mill.roughing_stepover, float(remaining.max())))
    else:
        material = float(_material_in_disk(remaining, grid, np.array([0]), mill.finishing_tool.radius_mm)[0, 0])
        operations.append(finishing.finish(surface, mill.finishing_tool, material, mill.finishing_stepover_mm,
                                           mill.chord_tolerance_mm, mill.finishing_scallop_mm))
    return operations
