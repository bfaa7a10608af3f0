"""The surfaces pieces are cut to, and the pieces themselves.

A :class:`Heightfield` is a piecewise-linear surface over a rectangular node
grid: node (j, i) sits at x = i * pitch_x, y = j * pitch_y (mm), and every grid
square is split into four triangles that meet at its centre, whose value is the
mean of the square's corners. The split is symmetric, so a mirrored or rotated
heightfield is the same surface (a piece flipped for milling keeps its shape),
and the mean over a square is exactly the mean of its four corners.

A :class:`Piece` is one millable part in the stack frame: x, y in mm from the
block's corner, depth z in mm downward from the viewed surface (as in
:mod:`sssfab.volume`). Its footprint is the rectangle [origin, origin + extent]
(``origin_mm``, the stack-frame corner; ``surface.extent_mm``), with vertical
side walls; its ``surface`` is given in coordinates from that corner, so the
depth of its shaped side at a stack point (x, y) is ``surface.at(x - ox,
y - oy)``. Between its flat side (a plane at ``flat_depth_mm``) and its shaped
side (``surface``, depths) it is solid. ``flat`` says which side is flat:
"bottom" (the shaped side faces the viewer and is milled from above as it
lies) or "top" (the piece is turned over about the x axis for milling).

The machine frame of a piece is its own, whatever its origin: x, y on the
table from its corner (footprint [0, extent]), Z up, the flat side on the
table at Z = 0, the shaped side at Z = :meth:`Piece.machining_heights`.
:meth:`Piece.to_stack` maps machine points to the stack's right-handed frame
(x, y, Z = -depth): for a turned-over piece y is mirrored about the piece's
own extent, then the piece is moved to its origin.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Heightfield:
    """Node values [ny + 1, nx + 1] (mm) on a grid of pitch (x, y) in mm."""

    nodes: np.ndarray
    pitch_mm: tuple[float, float]

    def __post_init__(self):
        if self.nodes.ndim != 2 or min(self.nodes.shape) < 2:
            raise ValueError(f"heightfield nodes must be a 2D grid of at least 2 x 2, got {self.nodes.shape}")
        if not np.all(np.isfinite(self.nodes)):
            raise ValueError("heightfield nodes must be finite")
        if len(self.pitch_mm) != 2 or min(self.pitch_mm) <= 0:
            raise ValueError(f"heightfield pitch must be two positive lengths (mm), got {self.pitch_mm}")

    @property
    def cells(self) -> tuple[int, int]:
        """Grid squares (ny, nx)."""
        return (self.nodes.shape[0] - 1, self.nodes.shape[1] - 1)

    @property
    def extent_mm(self) -> tuple[float, float]:
        """Size (x, y) in mm."""
        ny, nx = self.cells
        return (nx * self.pitch_mm[0], ny * self.pitch_mm[1])

    def centres(self) -> np.ndarray:
        """Values at the square centres [ny, nx]: the mean of each square's corners."""
        z = self.nodes
        return 0.25 * (z[:-1, :-1] + z[:-1, 1:] + z[1:, :-1] + z[1:, 1:])

    def cell_means(self) -> np.ndarray:
        """Mean of the surface over each square [ny, nx] (equal to :meth:`centres`)."""
        return self.centres()

    def mean(self) -> float:
        """Mean over the whole grid; times the area it is the volume under the surface."""
        return float(self.cell_means().mean())

    def at(self, x, y) -> np.ndarray:
        """The surface's value at points (x, y) in mm inside the grid (arrays of one shape)."""
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        ny, nx = self.cells
        u, v = x / self.pitch_mm[0], y / self.pitch_mm[1]
        i = np.clip(np.floor(u).astype(int), 0, nx - 1)
        j = np.clip(np.floor(v).astype(int), 0, ny - 1)
        s, t = u - i, v - j  # position inside the square, [0, 1]^2
        z = self.nodes
        z00, z10, z01, z11 = z[j, i], z[j, i + 1], z[j + 1, i], z[j + 1, i + 1]
        centre = 0.25 * (z00 + z10 + z01 + z11)
        # The triangle holding (s, t): bottom (t < s, t < 1 - s), right, top or left.
        # In each, the value is linear between its two corners and the centre.
        a, b = s - t, s + t - 1.0
        bottom, top = (a >= 0) & (b <= 0), (a <= 0) & (b >= 0)
        right = (a > 0) & (b > 0)
        # Barycentric weights of the centre: 1 - 2 * (distance from the centre along the triangle's axis).
        w_c = np.where(bottom, 2 * t, np.where(top, 2 * (1 - t), np.where(right, 2 * (1 - s), 2 * s)))
        # Along the triangle's edge, the position between its two corners.
        along = np.where(bottom | top, s, t)
        edge_lo = np.where(bottom, z00, np.where(top, z01, np.where(right, z10, z00)))
        edge_hi = np.where(bottom, z10, np.where(top, z11, np.where(right, z11, z01)))
        # Project onto the edge: with the centre weight removed, the remainder splits linearly.
        rest = 1.0 - w_c
        frac = np.where(rest > 0, (along - 0.5 * w_c) / np.where(rest > 0, rest, 1.0), 0.5)
        return w_c * centre + rest * ((1 - frac) * edge_lo + frac * edge_hi)

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """The surface as a triangle mesh: vertices [n, 3] (x, y, value) and faces [m, 3].

        Corner nodes come first (row-major), then one centre per square; faces
        are counter-clockwise seen from +value.
        """
        ny, nx = self.cells
        px, py = self.pitch_mm
        jj, ii = np.mgrid[0 : ny + 1, 0 : nx + 1]
        corners = np.column_stack([ii.ravel() * px, jj.ravel() * py, self.nodes.ravel()])
        cj, ci = np.mgrid[0:ny, 0:nx]
        centres = np.column_stack([(ci.ravel() + 0.5) * px, (cj.ravel() + 0.5) * py, self.centres().ravel()])

        def node(j, i):
            return (j * (nx + 1) + i).ravel()

        c = (nx + 1) * (ny + 1) + np.arange(nx * ny)
        n00, n10, n01, n11 = node(cj, ci), node(cj, ci + 1), node(cj + 1, ci), node(cj + 1, ci + 1)
        faces = np.concatenate(
            [
                np.column_stack([n00, n10, c]),  # bottom edge (y = j)
                np.column_stack([n10, n11, c]),  # right edge
                np.column_stack([n11, n01, c]),  # top edge
                np.column_stack([n01, n00, c]),  # left edge
            ]
        )
        return np.vstack([corners, centres]), faces

    def is_flat(self) -> bool:
        """Whether every node has the same value (a plane parallel to the grid)."""
        return bool(np.all(self.nodes == self.nodes.flat[0]))

    def flipped_y(self) -> "Heightfield":
        """The same surface seen with y mirrored (y -> extent_y - y)."""
        return Heightfield(self.nodes[::-1].copy(), self.pitch_mm)


def _box(x: float, y: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """The box [0, x] x [0, y] x [0, z] as a closed mesh with outward faces."""
    vertices = np.array([[i * x, j * y, k * z] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=float)
    faces = np.array([
        [0, 2, 1], [1, 2, 3],  # bottom (Z = 0), facing down
        [4, 5, 6], [5, 7, 6],  # top
        [0, 1, 4], [1, 5, 4],  # y = 0
        [2, 6, 3], [3, 6, 7],  # y = y
        [0, 4, 2], [2, 4, 6],  # x = 0
        [1, 3, 5], [3, 7, 5],  # x = x
    ])
    return vertices, faces


@dataclass(frozen=True)
class Piece:
    """One millable piece: a flat side and a shaped side over the footprint at ``origin_mm`` (x, y in mm).

    See the module docstring; the default origin is the block's corner.
    """

    name: str
    layer: int
    material: str
    flat: str
    flat_depth_mm: float
    surface: Heightfield
    origin_mm: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        if self.flat not in ("top", "bottom"):
            raise ValueError(f"piece {self.name}: flat must be 'top' or 'bottom', got {self.flat!r}")
        origin = self.origin_mm
        if not (isinstance(origin, (tuple, list, np.ndarray)) and len(origin) == 2
                and all(isinstance(v, numbers.Real) and np.isfinite(v) for v in origin)):
            raise ValueError(f"piece {self.name}: origin_mm must be two finite numbers (x, y in mm), got {origin!r}")
        object.__setattr__(self, "origin_mm", (float(origin[0]), float(origin[1])))
        heights = self.machining_heights().nodes
        if heights.min() < -1e-9:
            raise ValueError(f"piece {self.name}: its shaped side crosses its flat side")

    @property
    def extent_mm(self) -> tuple[float, float]:
        """Size (x, y) of the footprint in mm."""
        return self.surface.extent_mm

    def machining_heights(self) -> Heightfield:
        """Heights of the shaped side above the flat side (mm) in the machine frame."""
        if self.flat == "bottom":
            return Heightfield(self.flat_depth_mm - self.surface.nodes, self.surface.pitch_mm)
        return Heightfield(self.surface.nodes[::-1] - self.flat_depth_mm, self.surface.pitch_mm)

    def to_stack(self) -> np.ndarray:
        """4 x 4 rigid transform: machine frame (x, y, Z up) -> stack frame (x, y, Z = -depth).

        A flat-top piece is turned over about the x axis (y -> extent_y - y,
        Z -> -Z), then every piece is moved to its origin and flat depth.
        """
        transform = np.eye(4)
        x, y = self.origin_mm
        if self.flat == "top":  # turned over about the x axis
            transform[1, 1], transform[2, 2] = -1.0, -1.0
            y += self.extent_mm[1]
        transform[:3, 3] = (x, y, -self.flat_depth_mm)
        return transform

    def thickness(self) -> Heightfield:
        """Thickness of the piece (mm) at the nodes, in the stack frame."""
        return Heightfield(np.abs(self.surface.nodes - self.flat_depth_mm), self.surface.pitch_mm)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Closed triangle mesh of the piece in the machine frame: vertices [n, 3] (mm), faces [m, 3].

        The shaped side is :meth:`Heightfield.triangles` of the machining
        heights; the four side walls join its border nodes to the same nodes
        at Z = 0; the flat side is a fan from its centre to those border nodes
        (it needs no inner nodes, which halves the mesh). Faces point outward.
        A piece whose shaped side is flat too (a slab) is its box: 8 vertices, 12 faces.
        """
        heights = self.machining_heights()
        if heights.is_flat():
            return _box(*heights.extent_mm, float(heights.nodes[0, 0]))
        top_vertices, top_faces = heights.triangles()
        n = len(top_vertices)
        ny, nx = self.surface.cells
        index = np.arange((ny + 1) * (nx + 1)).reshape(ny + 1, nx + 1)
        # The border nodes counter-clockwise seen from +Z: the outside lies to the right of each edge.
        ring = np.concatenate([index[0, :-1], index[:-1, -1], index[-1, :0:-1], index[:0:-1, 0]])
        bottom = top_vertices[ring].copy()
        bottom[:, 2] = 0.0
        ex, ey = heights.extent_mm
        centre = n + len(ring)
        a = np.arange(len(ring))
        b = np.roll(a, -1)
        walls = np.concatenate([np.column_stack([ring[a], n + a, ring[b]]),
                                np.column_stack([ring[b], n + a, n + b])])
        fan = np.column_stack([np.full(len(ring), centre), n + b, n + a])  # clockwise from +Z: facing down
        vertices = np.vstack([top_vertices, bottom, [[0.5 * ex, 0.5 * ey, 0.0]]])
        return vertices, np.concatenate([top_faces, walls, fan])

    def volume_mm3(self) -> float:
        """Exact volume of the piece (mm^3)."""
        ex, ey = self.extent_mm
        return self.thickness().mean() * ex * ey
