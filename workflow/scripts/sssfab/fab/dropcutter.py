"""The drop-cutter: the lowest tool-tip height at which a tool does not enter a piece.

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
"""

from __future__ import annotations

import numpy as np

from .heightfield import Heightfield
from .tools import Tool

#: Positions evaluated together by the drop-cutter (bounds its temporary arrays).
DROP_CUTTER_CHUNK = 1 << 15
#: Slack of the point-in-triangle tests (in units of the grid square).
_INSIDE_SLACK = 1e-12


class SurfaceFeatures:
    """The features of a heightfield, arranged on its grid for the drop-cutter.

    Squares (j, i), [ny, nx]: the four triangles (bottom, right, top, left, as
    in :meth:`Heightfield.at`) with their gradients, the four diagonals from
    the corners (0,0), (1,0), (1,1), (0,1) to the centre, and the centre.
    Horizontal edges (j, i) from node (j, i) to (j, i+1) [ny+1, nx], vertical
    edges from (j, i) to (j+1, i) [ny, nx+1], corners [ny+1, nx+1].
    """

    def __init__(self, surface: Heightfield):
        self.surface = surface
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


def _drop_chunk(features: SurfaceFeatures, ball: bool, radius: float, x, y):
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


def drop_cutter(surface: "Heightfield | SurfaceFeatures", tool: Tool, x, y) -> np.ndarray:
    """Lowest tool-tip height Z (mm) at tool-axis positions (x, y) (mm, arrays of one shape).

    The tool, lowered along its axis, touches but does not enter the piece
    under ``surface`` (machine frame): a heightfield, or its
    :class:`SurfaceFeatures` (computed once for many calls). -inf where the
    tool meets no part of the footprint (no material there).
    """
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    features = surface if isinstance(surface, SurfaceFeatures) else SurfaceFeatures(surface)
    ball = tool.kind == "ball"
    flat_x, flat_y = x.ravel(), y.ravel()
    out = np.empty(flat_x.shape)
    for start in range(0, flat_x.size, DROP_CUTTER_CHUNK):
        part = slice(start, start + DROP_CUTTER_CHUNK)
        out[part] = _drop_chunk(features, ball, tool.radius_mm, flat_x[part], flat_y[part])
    if ball:
        out -= tool.radius_mm
    return out.reshape(x.shape)
