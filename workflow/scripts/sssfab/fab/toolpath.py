"""Milling toolpaths of one piece: the drop-cutter, roughing, rest machining, finishing.

Frame: the piece's machine frame (:mod:`sssfab.fab.heightfield`): x, y on the
table, Z up, the flat side on the table at Z = 0, the shaped side at Z =
``piece.machining_heights()``; the stock fills the footprint [0, X] x [0, Y]
from Z = 0 to the stock top. Tool positions are tool-tip points (x, y, Z) in mm.

Drop-cutter. The lowest tip height at which a tool does not enter the piece is
the largest requirement over the features of the piecewise-linear surface
within the tool's radius R (the surface's triangles, their edges and their
vertices; the piece's side walls add nothing, since a wall is never higher
than its top edge):

* ball (centre c = Z + R): c is the maximum of the concave function
  p_z + sqrt(R^2 - d^2) over the surface points p at horizontal distance d <=
  R; on a triangle its maximum is the facet contact (plane value + R sqrt(1 +
  |g|^2), valid where the contact point p + R g / sqrt(1 + |g|^2) lies in the
  triangle), else on an edge (the contact of a circle of radius sqrt(R^2 -
  e^2), e the distance to the edge's line, with the edge's slope m: value z +
  m s0 + sqrt(R^2 - e^2) sqrt(1 + m^2), valid where its contact point lies on
  the edge), else at a vertex (z + sqrt(R^2 - d^2));
* flat (the tip plane is the disk): Z is the maximum of the linear surface
  over disk and triangle, reached on the circle (plane value + R |g| at p + R
  g / |g|, valid inside the triangle) or at an end of an edge clipped to the
  disk (which covers the vertices).

Only the grid squares that meet the disk's bounding box are visited, one
offset of that window at a time over all positions at once. Positions whose
tool meets no part of the footprint see no material: -inf.

Planning (:func:`plan`): roughing with a flat end mill in levels from the
top of the thickest block within the stock's tolerance down, rest machining
with smaller tools where the earlier ones left material, both leaving the
finish allowance above their drop-cutter surface; then finishing on the
finishing tool's drop-cutter surface (:func:`_finishing`), each line
running past the footprint's edges (:func:`_edge_overrun`) and sampled at
a spacing proven to keep every straight move within the chord tolerance of
it (:func:`_finishing_spacing`): a ball runs one raster along x, its lines
spaced for the scallop tolerance, and lines along y only where a bound of
what the first leaves (:func:`_raster_left`) exceeds the tolerance and the
second lowers it; a flat end mill runs full rasters along x and along y. A
flat shaped side (a slab) is instead faced: one zig-zag of the flat roughing
tool at the surface's height, rows at most the roughing stepover apart from
edge to edge, which cuts the plane exactly (a flat end mill leaves no
scallop). Cuts are separated by retracts to the safe height; the lines of
one raster are joined by feed moves along their ends that follow the same
surfaces.

Entries. No tool goes straight down into material. A cut that starts on the
footprint's edge where material may stand (every roughing level, the
finishing rasters, the facing, a rest run or a patch of lines along y from
the edge) is led in (:func:`_lead_in`): the tool goes down beside the stock,
more than its radius away, and feeds in sideways at the cut's first height.
A rest run inside the footprint starts where the planner's bound of the
material under the tool is no higher than the tip, so that its plunge meets
none; a patch of finishing lines along y inside it starts above all that
is left there and ramps down onto the surface (:func:`_ramp_in`). The
simulation of :func:`sssfab.fab.machining.verify` checks all of them.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.ndimage

from .heightfield import Heightfield, Piece
from .machining import Stock
from .tools import Tool

if TYPE_CHECKING:
    from .mill import MillSettings

log = logging.getLogger(__name__)

#: Positions evaluated together by the drop-cutter (bounds its temporary arrays).
DROP_CUTTER_CHUNK = 1 << 15
#: Slack of the point-in-triangle tests (in units of the grid square).
_INSIDE_SLACK = 1e-12


class _SurfaceFeatures:
    """The features of a heightfield, arranged on its grid for the drop-cutter.

    Squares (j, i), [ny, nx]: the four triangles (bottom, right, top, left, as
    in :meth:`Heightfield.at`) with their gradients, the four diagonals from
    the corners (0,0), (1,0), (1,1), (0,1) to the centre, and the centre.
    Horizontal edges (j, i) from node (j, i) to (j, i+1) [ny+1, nx], vertical
    edges from (j, i) to (j+1, i) [ny, nx+1], corners [ny+1, nx+1].
    """

    def __init__(self, surface: Heightfield):
        z = surface.nodes
        px, py = surface.pitch_mm
        self.px, self.py = px, py
        self.ny, self.nx = surface.cells
        c = surface.centres()
        z00, z10, z01, z11 = z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]
        self.centre = c.ravel()
        self.corner = z.ravel()
        # Gradients (g_x, g_y) of the bottom, right, top and left triangles: each
        # is the plane through its two corners and the square's centre.
        gx = np.stack([(z10 - z00) / px, (z10 + z11 - 2 * c) / px, (z11 - z01) / px, (2 * c - z00 - z01) / px])
        gy = np.stack([(2 * c - z00 - z10) / py, (z11 - z10) / py, (z01 + z11 - 2 * c) / py, (z01 - z00) / py])
        self.gx = gx.reshape(4, -1)
        self.gy = gy.reshape(4, -1)
        self.slope = np.hypot(gx, gy).max(axis=0)  # steepest triangle of each square [ny, nx]
        half_diagonal = 0.5 * np.hypot(px, py)
        self.diagonal_length = half_diagonal
        # Diagonal k starts at corner (sx, sy) of the square and runs to the centre.
        self.diagonal_start = ((0.0, 0.0), (px, 0.0), (px, py), (0.0, py))
        self.diagonal_direction = tuple(
            ((0.5 * px - sx) / half_diagonal, (0.5 * py - sy) / half_diagonal) for sx, sy in self.diagonal_start
        )
        corners = np.stack([z00, z10, z11, z01]).reshape(4, -1)
        self.diagonal_z = corners
        self.diagonal_slope = (self.centre[None, :] - corners) / half_diagonal
        self.h_slope = ((z[:, 1:] - z[:, :-1]) / px).ravel()  # along +x
        self.v_slope = ((z[1:, :] - z[:-1, :]) / py).ravel()  # along +y


def _edge_ball(best, valid, z0, slope, along, across, length, radius):
    """Raise ``best`` (ball centres) by the contacts with edges of ``slope`` starting at height z0.

    along, across: the position relative to the edge's start, along it and
    across it (mm); length: the edge's horizontal length (mm).
    """
    chord2 = radius**2 - across**2
    valid = valid & (chord2 > 0.0)
    chord = np.sqrt(np.where(valid, chord2, 0.0))
    stretch = np.sqrt(1.0 + slope**2)
    contact = along + chord * slope / stretch
    valid &= (contact >= 0.0) & (contact <= length)
    np.maximum(best, np.where(valid, z0 + slope * along + chord * stretch, -np.inf), out=best)


def _edge_flat(best, valid, z0, slope, along, across, length, radius):
    """Raise ``best`` (flat tips) by the highest point of edges of ``slope`` clipped to the disk."""
    chord2 = radius**2 - across**2
    valid = valid & (chord2 >= 0.0)
    chord = np.sqrt(np.where(valid, chord2, 0.0))
    lo = np.maximum(along - chord, 0.0)
    hi = np.minimum(along + chord, length)
    valid &= lo <= hi
    top = z0 + np.maximum(slope * lo, slope * hi)
    np.maximum(best, np.where(valid, top, -np.inf), out=best)


def _inside_triangle(k, s, t):
    """Whether (s, t), the position in units of the square, lies in its triangle k."""
    a, b = s - t, s + t - 1.0
    e = _INSIDE_SLACK
    if k == 0:
        return (a >= -e) & (b <= e) & (t >= -e)
    if k == 1:
        return (a >= -e) & (b >= -e) & (s <= 1.0 + e)
    if k == 2:
        return (a <= e) & (b >= -e) & (t <= 1.0 + e)
    return (a <= e) & (b <= e) & (s >= -e)


def _drop_chunk(features: _SurfaceFeatures, ball: bool, radius: float, x, y):
    """Drop-cutter of one chunk of positions: ball centres (ball) or flat tips (flat); -inf where nothing."""
    f = features
    px, py, nx, ny = f.px, f.py, f.nx, f.ny
    i_lo = np.floor((x - radius) / px).astype(np.int64)
    j_lo = np.floor((y - radius) / py).astype(np.int64)
    window_i = int((np.floor((x + radius) / px).astype(np.int64) - i_lo).max()) + 1
    window_j = int((np.floor((y + radius) / py).astype(np.int64) - j_lo).max()) + 1
    best = np.full(x.shape, -np.inf)
    edge = _edge_ball if ball else _edge_flat
    for dj in range(window_j):
        j = j_lo + dj
        for di in range(window_i):
            i = i_lo + di
            wx, wy = x - i * px, y - j * py  # position relative to node (j, i)
            in_i, in_j = (i >= 0) & (i < nx), (j >= 0) & (j < ny)
            square = in_i & in_j
            sq = np.where(square, j * nx + i, 0)
            centre = f.centre[sq]
            for k in range(4):
                gx, gy = f.gx[k, sq], f.gy[k, sq]
                plane = centre + gx * (wx - 0.5 * px) + gy * (wy - 0.5 * py)
                if ball:
                    stretch = np.sqrt(1.0 + gx**2 + gy**2)
                    value = plane + radius * stretch
                    sx, sy = wx + radius * gx / stretch, wy + radius * gy / stretch
                else:
                    slope = np.hypot(gx, gy)
                    value = plane + radius * slope
                    unit = np.where(slope > 0.0, radius / np.where(slope > 0.0, slope, 1.0), 0.0)
                    sx, sy = wx + unit * gx, wy + unit * gy
                inside = square & _inside_triangle(k, sx / px, sy / py)
                np.maximum(best, np.where(inside, value, -np.inf), out=best)
                (ox, oy), (ux, uy) = f.diagonal_start[k], f.diagonal_direction[k]
                rx, ry = wx - ox, wy - oy
                edge(best, square, f.diagonal_z[k, sq], f.diagonal_slope[k, sq],
                     rx * ux + ry * uy, ux * ry - uy * rx, f.diagonal_length, radius)
            corner_valid = (i >= 0) & (i <= nx) & (j >= 0) & (j <= ny)
            node = np.where(corner_valid, j * (nx + 1) + i, 0)
            corner = f.corner[node]
            h_valid = in_i & (j >= 0) & (j <= ny)
            edge(best, h_valid, corner, f.h_slope[np.where(h_valid, j * nx + i, 0)], wx, wy, px, radius)
            v_valid = in_j & (i >= 0) & (i <= nx)
            v = np.where(v_valid, j * (nx + 1) + i, 0)
            edge(best, v_valid, corner, f.v_slope[v], wy, wx, py, radius)
            if ball:
                d2 = (wx - 0.5 * px) ** 2 + (wy - 0.5 * py) ** 2
                reach = square & (d2 <= radius**2)
                np.maximum(best, np.where(reach, centre + np.sqrt(np.clip(radius**2 - d2, 0.0, None)), -np.inf),
                           out=best)
                d2 = wx**2 + wy**2
                reach = corner_valid & (d2 <= radius**2)
                np.maximum(best, np.where(reach, corner + np.sqrt(np.clip(radius**2 - d2, 0.0, None)), -np.inf),
                           out=best)
    return best


def drop_cutter(heightfield: Heightfield, tool: Tool, x, y) -> np.ndarray:
    """Lowest tool-tip height Z (mm) at tool-axis positions (x, y) (mm, arrays of one shape).

    The tool, lowered along its axis, touches but does not enter the piece
    under ``heightfield`` (machine frame). -inf where the tool meets no part of
    the footprint (no material there).
    """
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    features = _SurfaceFeatures(heightfield)
    ball = tool.kind == "ball"
    flat_x, flat_y = x.ravel(), y.ravel()
    out = np.empty(flat_x.shape)
    for start in range(0, flat_x.size, DROP_CUTTER_CHUNK):
        part = slice(start, start + DROP_CUTTER_CHUNK)
        out[part] = _drop_chunk(features, ball, tool.radius_mm, flat_x[part], flat_y[part])
    if ball:
        out -= tool.radius_mm
    return out.reshape(x.shape)


# --- Path planning -------------------------------------------------------------------------------

#: Largest roughing and rest sample spacing (mm).
ROUGH_SPACING_MM = 0.1
#: Finest roughing and rest sample spacing (mm); a smaller allowance over a steeper surface is refused.
MIN_ROUGH_SPACING_MM = 0.01
#: Material thinner than this (mm) is not worth a rest pass.
MIN_CUT_MM = 0.01
#: Rapid approach ends this far (mm) above the material known under the tool, then the plunge feed takes over;
#: a lead-in starts this far (mm) beyond the tool's radius outside the footprint.
CLEARANCE_MM = 1.0
#: Most finishing samples a program may need (a flat end mill follows slopes only at a tiny spacing).
MAX_FINISHING_SAMPLES = 1e7
#: A ball's finishing lines run R (sin(theta) + OVERRUN_MARGIN) past the footprint's edges, theta the
#: steepest slope angle there, as far as the sine of the contact angle beyond them stays within
#: MAX_CONTACT_SINE (:func:`_edge_overrun`).
OVERRUN_MARGIN = 0.1
MAX_CONTACT_SINE = 0.95
#: A ball's finishing lines are spaced for the scallop tolerance over slopes up to this across them.
SCALLOP_SLOPE = 0.4
#: Scallops are judged at points SCALLOP_STEP_MM apart along the lines (the tool positions of the bound,
#: too) and SCALLOP_SAMPLES per line spacing across them; a point whose bound exceeds SCALLOP_MARGIN times
#: the tolerance gets the second raster (between the points a scallop's crest is at most 1 / SCALLOP_SAMPLES^2
#: higher); the lines are spaced for SCALLOP_SHARE of it.
SCALLOP_STEP_MM = 0.1
SCALLOP_SAMPLES = 4
SCALLOP_MARGIN = 0.94
SCALLOP_SHARE = 0.9
#: A cut of the second raster that starts over finished surface starts this much (mm) above the most the
#: first leaves, and ramps down at RAMP_SLOPE (rise over run) onto the surface.
CLEARANCE_MARGIN_MM = 0.05
RAMP_SLOPE = 0.2
#: Runs of the second raster's lines closer than this (mm) are joined: cutting on is quicker than a retract.
BRIDGE_MM = 5.0
#: Points dropped from a cut may lie at most this far (mm) from the straight move that replaces them.
COLLINEAR_MM = 1e-6



@dataclass(frozen=True)
class Cut:
    """One continuous cut at feed through tip points [n, 3] (mm).

    ``material_top_mm``: an upper bound of the material near the first point,
    where the rapid approach from the safe height ends (``CLEARANCE_MM``
    above it) and the plunge feed takes the tool down to the first point,
    beside the stock or where no material is left (module docstring).
    """

    points: np.ndarray
    material_top_mm: float


@dataclass(frozen=True)
class Operation:
    """The cuts of one tool: ``name`` is "roughing", "rest", "finishing" or "facing"."""

    name: str
    tool: Tool
    cuts: list[Cut]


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
    cuts = [Cut(_drop_collinear(_lead_in(_over_level(floor_path, level), (1.0, 0.0), tool.radius_mm)), top)
            for level in _levels(top, float(floor[vertices].min()), stepdown)]
    on_lines = np.full((len(rows), len(grid.x)), np.inf)
    line_index = np.searchsorted(rows, path_rows)
    is_line = rows[np.minimum(line_index, len(rows) - 1)] == path_rows
    on_lines[line_index[is_line], path_cols[is_line]] = tips[is_line]
    log.info("roughing with tool %d: %d levels of %d lines, %d samples, %d floor vertices", tool.number, len(cuts),
             len(rows), len(xy), len(vertices))
    return Operation("roughing", tool, cuts), rows, on_lines


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the runs of True in a 1D mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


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
            runs = _runs(visit[k])
            for a, b in (reversed(runs) if k % 2 else runs):
                inner = vertices[k][(vertices[k] > a) & (vertices[k] < b - 1)]
                cols = np.concatenate([[a], inner, [b - 1]]) if b - 1 > a else np.array([a])
                points = _over_level(np.column_stack([grid.x[cols], np.full(len(cols), grid.y[rows[k]]),
                                                      floor[k, cols]]), level)[travel]
                entry = b - 1 if k % 2 else a
                if not clear[k, entry]:  # on the footprint's edge
                    points = _lead_in(points, (-1.0 if k % 2 else 1.0, 0.0), tool.radius_mm)
                cuts.append(Cut(_drop_collinear(points), float(material[k, entry])))
        previous = np.where(visit, z, previous)
        visited_low = np.where(visit, np.minimum(visited_low, z), visited_low)
    log.info("rest machining with tool %d: %d levels, %d cuts", tool.number, len(levels), len(cuts))
    return Operation("rest", tool, cuts), rows, visited_low


def _clear_entries(visit: np.ndarray, clear: np.ndarray) -> np.ndarray:
    """``visit``, one raster line's nodes in the order of travel, with each run started where ``clear`` (no
    material under the tool at its tip) at or before its start, or at the line's first node; a run that
    meets the one before it joins it."""
    visit = visit.copy()
    for start, _ in _runs(visit):
        entry = start
        while entry > 0 and not clear[entry] and not visit[entry - 1]:
            entry -= 1
        visit[entry:start] = True
    return visit


def _ball_spacing(sin_theta: np.ndarray, radius: float, tolerance: float) -> np.ndarray:
    """The largest h (at most R / 4) with h^2 / (8 R cos^3(theta')) <= ``tolerance``, sin(theta') = sin(theta)
    + h / R (:func:`_finishing_spacing`), for each ``sin_theta``."""
    cap = 0.25 * radius

    def rise(h):
        sin = sin_theta + h / radius
        cos2 = np.clip(1.0 - sin**2, 0.0, None)
        return np.where(sin < 1.0, h**2 / (8.0 * radius * np.maximum(cos2, 1e-200) ** 1.5), np.inf)

    lo, hi = np.zeros_like(sin_theta), np.full_like(sin_theta, cap)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        ok = rise(mid) <= tolerance
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return np.where(rise(np.full_like(sin_theta, cap)) <= tolerance, cap, lo)


def _neighbourhood_slope(features: _SurfaceFeatures, tool: Tool) -> np.ndarray:
    """The steepest triangle slope within R + R / 4 of each grid square [ny, nx] (R the tool radius)."""
    reach = int(np.ceil(1.25 * tool.radius_mm / min(features.px, features.py)))
    return scipy.ndimage.maximum_filter(features.slope, size=2 * reach + 1, mode="nearest")


def _finishing_spacing(features: _SurfaceFeatures, tool: Tool, tolerance: float) -> np.ndarray:
    """Sample spacing (mm) along finishing lines from each grid square [ny, nx], proven safe.

    Let s bound the slope of every triangle within R + h of the square (R the
    tool radius, h the spacing) and sin(theta) = s / sqrt(1 + s^2). Ball: at a
    tool position x0 the contact point p, the maximiser of p_z + sqrt(R^2 -
    |x0 - p|^2), satisfies |x0 - p| <= R sin(theta) (the contact normal lies in
    the cone of the adjacent facets' normals). Along a line, that function of the
    position is below the drop-cutter everywhere and equal to it at x0, and its
    second derivative is at most 1 / (R cos^3(theta')) in size within h of x0,
    sin(theta') = sin(theta) + h / R; so the drop-cutter rises above the chord
    between two samples h apart by at most h^2 / (8 R cos^3(theta')).
    Flat: the drop-cutter is s-Lipschitz there, so by at most s h / 2. The
    spacing is the largest h (at most R / 4) with that bound <= ``tolerance``.
    """
    slope = _neighbourhood_slope(features, tool)
    if tool.kind == "flat":
        return np.minimum(0.25 * tool.radius_mm, 2.0 * tolerance / np.maximum(slope, 1e-12))
    return _ball_spacing(slope / np.sqrt(1.0 + slope**2), tool.radius_mm, tolerance)


def _edge_overrun(features: _SurfaceFeatures, tool: Tool, tolerance: float) -> tuple[float, float]:
    """How far (mm) finishing lines run past the footprint's edges, and their sample spacing (mm) there.

    A ball touches a surface whose slope angle is theta R sin(theta) from its
    axis (:func:`_finishing_spacing`), on the uphill side: where the surface
    rises from an edge into the piece, a line that ends on the edge touches it
    only that far inside and leaves a lip between. Running on d = R
    (sin(theta) + ``OVERRUN_MARGIN``) past the edge brings the contact to the
    edge. Beyond it the ball touches the surface near the edge or the edge
    itself, whose points lie d across and, along the edge, at most R
    sin(theta) from the axis: the spacing proof holds with the contact's sine
    sqrt((d / R)^2 + sin(theta)^2), and d is cut back so that it stays within
    ``MAX_CONTACT_SINE``. A flat end mill's disk reaches the edge from an
    axis on it: no overrun.
    """
    if tool.kind == "flat":
        return 0.0, float("inf")
    slope = _neighbourhood_slope(features, tool)
    band = int(np.ceil(tool.radius_mm / min(features.px, features.py)))
    edges = np.ones(slope.shape, bool)
    edges[band:-band, band:-band] = False
    steepest = float(slope[edges].max())
    sin_edge = steepest / math.sqrt(1.0 + steepest**2)
    overrun = min(sin_edge + OVERRUN_MARGIN, math.sqrt(max(MAX_CONTACT_SINE**2 - sin_edge**2, 0.0)))
    contact = math.hypot(overrun, sin_edge)
    spacing = _ball_spacing(np.array([contact]), tool.radius_mm, tolerance)[0]
    return overrun * tool.radius_mm, float(spacing)


def _sample_leg(start: float, stop: float, spacing: np.ndarray, pitch: float, beyond: float) -> np.ndarray:
    """Positions from ``start`` to ``stop`` (both included) along one grid axis.

    ``spacing``: the largest sample spacing (mm) in each grid cell along the
    axis, ``beyond`` the one outside them; each part of the leg inside one
    cell (or outside all) is split evenly at its spacing.
    """
    lo, hi = min(start, stop), max(start, stop)
    inner = np.arange(np.ceil(lo / pitch), np.floor(hi / pitch) + 1) * pitch
    bounds = np.concatenate([[lo], inner[(inner > lo) & (inner < hi)], [hi]])
    cells = np.floor(0.5 * (bounds[:-1] + bounds[1:]) / pitch).astype(int)
    inside = (cells >= 0) & (cells < len(spacing))
    allowed = np.where(inside, spacing[np.clip(cells, 0, len(spacing) - 1)], beyond)
    lengths = np.diff(bounds)
    counts = np.maximum(1, np.ceil(lengths / allowed - 1e-9).astype(int))
    part = np.repeat(np.arange(len(counts)), counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    positions = np.append(bounds[part] + lengths[part] * within / counts[part], hi)
    return positions if start <= stop else positions[::-1]


def _finishing_raster(size_mm, pitch, spacing: np.ndarray, lines: np.ndarray, along: int,
                      overrun: tuple[float, float]) -> np.ndarray:
    """Tool-axis positions [n, 2] of a zig-zag finishing raster along axis ``along`` (0: x, 1: y).

    ``lines``: their positions across, the footprint's two edges included;
    each runs ``overrun`` = (distance, spacing) mm past both ends of the
    footprint (:func:`_edge_overrun`) and is sampled by :func:`_sample_leg`;
    consecutive lines are joined along the other axis there.
    """
    across = 1 - along
    length = size_mm[along]
    distance, beyond = overrun
    # spacing is [ny, nx]: the cells along the line are a row (along x) or a column (along y).
    cells = spacing if along == 0 else spacing.T
    n_across = cells.shape[0]
    parts = []
    for k, line in enumerate(lines):
        row = cells[min(max(int(np.floor(line / pitch[across])), 0), n_across - 1)]
        ends = (-distance, length + distance)
        start, stop = ends if k % 2 == 0 else ends[::-1]
        samples = _sample_leg(start, stop, row, pitch[along], beyond)
        parts.append(np.column_stack([samples, np.full(len(samples), line)]))
        if k + 1 < len(lines):
            edge = cells[:, min(max(int(np.floor(stop / pitch[along])), 0), cells.shape[1] - 1)]
            link = _sample_leg(line, lines[k + 1], np.minimum(edge, beyond), pitch[across], beyond)[1:-1]
            parts.append(np.column_stack([np.full(len(link), stop), link]))
    positions = np.concatenate(parts)
    return positions if along == 0 else positions[:, ::-1]


def _raster_lines(size_mm, stepover: float) -> tuple[np.ndarray, np.ndarray]:
    """Finishing line positions across x (the lines along y) and across y (the lines along x), at most
    ``stepover`` apart, the footprint's edges included."""
    return tuple(np.linspace(0.0, size, int(np.ceil(size / stepover - 1e-9)) + 1) for size in size_mm)


@dataclass(frozen=True)
class _Raster:
    """One finishing raster: its lines' positions across (mm), ``along`` (0: x, 1: y), and on each line the
    tool tips (positions along, heights; mm) of the zig-zag that joins them."""

    along: int
    lines: np.ndarray
    tips: np.ndarray  # [n, 3] tool tips in program order (x, y, Z)

    def line_paths(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per line, the positions along it (increasing) and the tip heights there (mm)."""
        on_line = np.isin(self.tips[:, 1 - self.along], self.lines)
        tips = self.tips[on_line]
        order = np.lexsort((tips[:, self.along], tips[:, 1 - self.along]))
        tips = tips[order]
        bounds = np.searchsorted(tips[:, 1 - self.along], self.lines, side="left").tolist() + [len(tips)]
        return [(tips[a:b, self.along], tips[a:b, 2]) for a, b in zip(bounds[:-1], bounds[1:])]


def _raster(surface, tool, spacing, lines, along, overrun) -> _Raster:
    xy = _finishing_raster(surface.extent_mm, surface.pitch_mm, spacing, lines, along, overrun)
    return _Raster(along, lines, np.column_stack([xy, drop_cutter(surface, tool, xy[:, 0], xy[:, 1])]))


def _scallop_grid(size_mm, lines, along: int) -> tuple[np.ndarray, np.ndarray]:
    """Where a raster's scallops are judged: positions along its lines (at most ``SCALLOP_STEP_MM``
    apart) and across them (``SCALLOP_SAMPLES`` per line spacing), both edges included (mm)."""
    across = 1 - along
    gap = float(np.diff(lines).max()) if len(lines) > 1 else size_mm[across]
    return (np.linspace(0.0, size_mm[along], int(np.ceil(size_mm[along] / SCALLOP_STEP_MM)) + 1),
            np.linspace(0.0, size_mm[across], int(np.ceil(size_mm[across] * SCALLOP_SAMPLES / gap)) + 1))


def _raster_left(surface, tool, raster: _Raster, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """An upper bound [len(y), len(x)] of the material a ball's raster leaves above the surface at (x, y).

    The tool at any tip of its lines (the straight moves through each line's
    samples, taken at the grid's positions along the lines, within its radius
    along and across) removes all above its tip plus the ball's profile at the
    distance; the lowest of these bounds what is left. (On a slope the ball
    touches the surface uphill of its axis, so the tips at a point's own
    position along the nearest lines alone bound it loosely.)
    """
    along, lines = raster.along, raster.lines
    positions, across = (x, y) if along == 0 else (y, x)
    step = float(positions[1] - positions[0])
    paths = raster.line_paths()
    nearest = np.searchsorted(lines, across)
    reach = np.full((len(across), len(positions)), np.inf)
    gap = float(np.diff(lines).min()) if len(lines) > 1 else np.inf
    width = int(np.ceil(tool.radius_mm / gap)) + 1
    reach_steps = int(tool.radius_mm / step)
    for shift in range(-reach_steps, reach_steps + 1):
        at = positions + shift * step
        path = np.array([np.where((at >= where[0]) & (at <= where[-1]), np.interp(at, where, height), np.inf)
                         for where, height in paths])  # [lines, positions]
        for offset in range(-width, width + 1):
            k = np.clip(nearest + offset, 0, len(lines) - 1)
            profile = tool.profile(np.hypot(across - lines[k], shift * step))  # inf beyond the radius
            rows = np.flatnonzero(np.isfinite(profile))
            if len(rows):
                reach[rows] = np.minimum(reach[rows], path[k[rows]] + profile[rows, None])
    if along == 1:
        reach = reach.T
    xx, yy = np.meshgrid(x, y)
    return reach - surface.at(xx, yy)


def _patches(runs: list[list[tuple[float, float]]]) -> list[tuple[int, list[tuple[float, float]]]]:
    """Runs (start, stop) along consecutive lines, grouped into patches: a run joins the patch whose run on
    the line before overlaps it. Returns (first line, its runs line by line) per patch."""
    patches, open_ = [], []
    for k, line_runs in enumerate(runs):
        still_open = []
        for a, b in line_runs:
            for patch in open_:
                last_a, last_b = patch[1][-1]
                if patch[0] + len(patch[1]) == k and a <= last_b and b >= last_a:
                    patch[1].append((a, b))
                    open_.remove(patch)
                    still_open.append(patch)
                    break
            else:
                patch = (k, [(a, b)])
                patches.append(patch)
                still_open.append(patch)
        open_ = still_open
    return patches


def _line_runs(wanted: np.ndarray, positions: np.ndarray, radius: float, extent: tuple[float, float]):
    """(start, stop) along a line (mm) of the runs of ``wanted`` at ``positions``, widened by ``radius``,
    joined across gaps shorter than ``BRIDGE_MM``, running to an end of ``extent`` they come within the
    radius of."""
    runs = []
    for a, b in _runs(wanted):
        start, stop = positions[a] - radius, positions[b - 1] + radius
        start = extent[0] if start <= positions[0] else start
        stop = extent[1] if stop >= positions[-1] else stop
        if runs and start - runs[-1][1] < BRIDGE_MM:
            runs[-1] = (runs[-1][0], stop)
        else:
            runs.append((start, stop))
    return runs


def _second_raster_cuts(surface, tool, first: _Raster, second: _Raster, spacing: np.ndarray, tolerance: float,
                        overrun: tuple[float, float]) -> tuple[list[Cut], dict]:
    """Cuts of ``second`` (the raster across ``first``) where it lowers what ``first`` leaves above
    ``tolerance`` (``SCALLOP_MARGIN`` of it, judged on :func:`_scallop_grid`).

    A line runs where such points lie between its two neighbours
    (:func:`_line_runs`); runs on consecutive lines that overlap make one
    zig-zag (:func:`_patches`), each line running on to where the next one
    starts and joined to it along the line's end, at the drop-cutter height.
    A patch from the footprint's edge is led in from beside the stock; one
    inside starts over finished surface (:func:`_ramp_in`).
    """
    along = second.along
    x, y = _scallop_grid(surface.extent_mm, first.lines, first.along)
    left_first = _raster_left(surface, tool, first, x, y)
    needed = (left_first > SCALLOP_MARGIN * tolerance) & (_raster_left(surface, tool, second, x, y) < left_first)
    # The most left within the tool's radius (and a grid step) of each grid point.
    reach = [2 * int(np.ceil(tool.radius_mm / (c[1] - c[0]))) + 3 for c in (y, x)]
    around = scipy.ndimage.maximum_filter(left_first, size=reach, mode="nearest")
    positions, columns = (y, x) if along == 1 else (x, y)  # along the second raster's lines, across them
    needed, around = (needed, around) if along == 1 else (needed.T, around.T)  # [positions, columns]
    distance, beyond = overrun
    extent = (-distance, surface.extent_mm[along] + distance)
    lines = second.lines
    runs = []
    for k in range(len(lines)):
        lo = lines[k - 1] if k > 0 else -np.inf
        hi = lines[k + 1] if k + 1 < len(lines) else np.inf
        runs.append(_line_runs(needed[:, (columns > lo) & (columns < hi)].any(axis=1), positions, tool.radius_mm,
                               extent))
    cells = spacing if along == 1 else spacing.T  # [across the lines, along them]
    paths = second.line_paths()
    cuts, covered = [], 0.0
    for first_line, patch in _patches(runs):
        # Zig-zag: line n runs forward (n even) or back; it turns onto line n + 1 at the farther end of the two.
        ranges = []
        for n, (a, b) in enumerate(patch):
            before = patch[n - 1] if n else (a, b)
            after = patch[n + 1] if n + 1 < len(patch) else (a, b)
            ranges.append((min(a, before[0]), max(b, after[1])) if n % 2 == 0 else
                          (min(a, after[0]), max(b, before[1])))
        column = int(np.abs(columns - lines[first_line]).argmin())
        entry = _ramp_in(ranges[0][0], around[:, column], positions)
        ranges[0] = (extent[0] if entry is None else entry[0], ranges[0][1])
        tips = []
        for n, (a, b) in enumerate(ranges):
            k = first_line + n
            where, height = paths[k]
            pos = np.concatenate([[a], where[(where > a) & (where < b)], [b]])
            z = np.interp(pos, where, height)
            if n == 0 and entry is not None:
                z += np.maximum(entry[1] - RAMP_SLOPE * (pos - pos[0]), 0.0)
            if n % 2:
                pos, z = pos[::-1], z[::-1]
            tips.append(np.column_stack([pos, np.full(len(pos), lines[k]), z]))
            covered += b - a
            if n + 1 < len(ranges):
                end = pos[-1]
                edge = cells[:, min(max(int(np.floor(end / surface.pitch_mm[along])), 0), cells.shape[1] - 1)]
                link = _sample_leg(lines[k], lines[k + 1], np.minimum(edge, beyond), surface.pitch_mm[1 - along],
                                   beyond)[1:-1]
                link_xy = np.zeros((len(link), 2))
                link_xy[:, along], link_xy[:, 1 - along] = end, link
                tips.append(np.column_stack([np.full(len(link), end), link,
                                             drop_cutter(surface, tool, link_xy[:, 0], link_xy[:, 1])]))
                covered += lines[k + 1] - lines[k]
        points = np.concatenate(tips)  # (along, across, Z)
        points = points[:, [1, 0, 2]] if along == 1 else points
        if entry is None:
            direction = (1.0, 0.0) if along == 0 else (0.0, 1.0)
            cuts.append(Cut(_drop_collinear(_lead_in(points, direction, tool.radius_mm)), float(points[:, 2].max())))
        else:
            cuts.append(Cut(_drop_collinear(points), float(points[0, 2])))
    report = {"judged_points": int(needed.size), "needing_it": int(needed.sum()),
              "most_left_by_first_mm": float(left_first.max()), "cuts": len(cuts), "length_mm": covered}
    return cuts, report


def _ramp_in(start: float, around: np.ndarray, positions: np.ndarray) -> tuple[float, float] | None:
    """Where a run starting at ``start`` (mm along its line) begins its ramp, and how high above the tip path
    (mm); None where the ramp would begin before the footprint (the run is led in from beside the stock).

    The ramp starts h = (the most the first raster leaves within the tool's
    radius there, ``around`` at the line's ``positions``) + ``CLEARANCE_MARGIN_MM``
    above the tip path, h / ``RAMP_SLOPE`` before the run: the ball there lies
    h above the surface everywhere under it, so above all material, and it
    comes down onto the path at ``RAMP_SLOPE``.
    """
    if start <= positions[0]:
        return None
    longest = (float(around.max()) + CLEARANCE_MARGIN_MM) / RAMP_SLOPE
    window = (positions >= start - longest) & (positions <= start)
    height = float(around[window].max() if window.any() else around.max()) + CLEARANCE_MARGIN_MM
    begin = start - height / RAMP_SLOPE
    return None if begin <= positions[0] else (begin, height)


def finishing_stepover(tool: Tool, stepover: float, scallop: float) -> float:
    """The distance (mm) between finishing lines: ``stepover`` for a flat end mill; for a ball at most that,
    and spaced for ``SCALLOP_SHARE`` of ``scallop`` over slopes up to ``SCALLOP_SLOPE`` across the lines
    (:func:`_finishing`)."""
    if tool.kind == "flat":
        return stepover
    return min(stepover, math.sqrt(8.0 * tool.radius_mm * SCALLOP_SHARE * scallop / (1.0 + SCALLOP_SLOPE**2) ** 1.5))


def _finishing(surface, tool, grid, remaining, stepover, tolerance, scallop) -> Operation:
    """Finishing at the drop-cutter height, sampled by :func:`_finishing_spacing`.

    A ball: a zig-zag raster along x, its lines spaced for a scallop of
    ``scallop`` mm over slopes up to ``SCALLOP_SLOPE`` across them (h = s^2 /
    (8 R) on a plane, (1 + g^2)^(3/2) times that across a slope g) and at
    most ``stepover`` apart, then lines along y only where they lower what
    the first leaves above the scallop (:func:`_second_raster_cuts`). A flat
    end mill: a zig-zag along x and one along y, lines ``stepover`` apart.
    """
    features = _SurfaceFeatures(surface)
    spacing = _finishing_spacing(features, tool, tolerance)
    stepover = finishing_stepover(tool, stepover, scallop)
    px, py = surface.pitch_mm
    samples = 2.0 * float(np.sum(px * py / (stepover * spacing)))  # about, both rasters
    if samples > MAX_FINISHING_SAMPLES:
        raise ValueError(f"finishing with tool {tool.number} ({tool.kind}) within fabrication.mill.chord_tolerance_mm = "
                         f"{tolerance} needs about {samples:.3g} samples (at most {MAX_FINISHING_SAMPLES:.0e}); use a "
                         "ball end mill as fabrication.mill.finishing_tool or a larger tolerance")
    material_at_start = float(_material_in_disk(remaining, grid, np.array([0]), tool.radius_mm)[0, 0])
    overrun = _edge_overrun(features, tool, tolerance)
    across_x, across_y = _raster_lines(surface.extent_mm, stepover)
    first = _raster(surface, tool, spacing, across_y, 0, overrun)
    second = _raster(surface, tool, spacing, across_x, 1, overrun)
    cuts = [Cut(_drop_collinear(_lead_in(first.tips, (1.0, 0.0), tool.radius_mm)), material_at_start)]
    log.info("finishing with tool %d along x: %d lines %.3f mm apart, %d moves", tool.number, len(across_y),
             across_y[1] - across_y[0], len(cuts[0].points) - 1)
    if tool.kind == "flat":
        cuts.append(Cut(_drop_collinear(_lead_in(second.tips, (0.0, 1.0), tool.radius_mm)), material_at_start))
        return Operation("finishing", tool, cuts)
    more, report = _second_raster_cuts(surface, tool, first, second, spacing, scallop, overrun)
    log.info("finishing with tool %d along y where the lines along x leave more than %.4f mm (%d of %d points; "
             "at most %.4f mm): %d cuts, %.0f mm", tool.number, scallop, report["needing_it"], report["judged_points"],
             report["most_left_by_first_mm"], report["cuts"], report["length_mm"])
    return Operation("finishing", tool, cuts + more)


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
    return Operation("facing", tool, [Cut(_lead_in(np.array(points), (1.0, 0.0), tool.radius_mm), material_top_mm)])


def _lead_in(points: np.ndarray, direction, radius_mm: float) -> np.ndarray:
    """The cut ``points`` [n, 3] (mm) preceded by a start ``radius_mm`` + CLEARANCE_MM outside the footprint.

    The first point must lie on the footprint's edge or beyond it, and
    ``direction`` (a unit vector along x or y) point into the footprint
    across that edge. The start
    lies back along ``direction`` at the first point's height: the tool goes
    down clear of the stock, then feeds in sideways. Moving out along the
    edge's normal, a tool sees a part of what it sees on the edge, so the
    drop-cutter there is no higher and the lead-in does not enter the piece.
    """
    start = points[0] - (radius_mm + CLEARANCE_MM) * np.array([direction[0], direction[1], 0.0])
    return np.vstack([start, points])


def _drop_collinear(points: np.ndarray) -> np.ndarray:
    """The points of a cut without those inside straight runs.

    A run of points each in line with its neighbours is replaced by the move
    from the point before it to the point after it, if every dropped point lies
    within ``COLLINEAR_MM`` (vertically) of that move.
    """
    if len(points) < 3:
        return points
    d1, d2 = points[1:-1] - points[:-2], points[2:] - points[1:-1]
    n1, n2 = np.linalg.norm(d1, axis=1), np.linalg.norm(d2, axis=1)
    straight = (np.linalg.norm(np.cross(d1, d2), axis=1) <= 1e-9 * n1 * n2) & ((d1 * d2).sum(axis=1) > 0)
    keep = np.ones(len(points), bool)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1))])
    for start, stop in _runs(straight):
        a, b = start, stop + 1  # the run is points[start + 1 : stop + 1], between points a and b
        inner = np.arange(a + 1, b)
        if s[b] <= s[a]:
            continue
        chord = points[a, 2] + (points[b, 2] - points[a, 2]) * (s[inner] - s[a]) / (s[b] - s[a])
        if np.abs(points[inner, 2] - chord).max() <= COLLINEAR_MM:
            keep[inner] = False
    return points[keep]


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
    steepest = float(_SurfaceFeatures(surface).slope.max())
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
        operations.append(_finishing(surface, mill.finishing_tool, grid, remaining, mill.finishing_stepover_mm,
                                     mill.chord_tolerance_mm, mill.finishing_scallop_mm))
    return operations
