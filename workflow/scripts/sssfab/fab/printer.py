"""The multi-material printer's job: resin and support meshes, 3MF, STL and PNG slices (paper Sec. 5).

The printer (an Objet Eden250 in the paper) builds the volume with one resin;
its support material fills the rest and is kept as the second basis material.
What it makes is exactly the voxels: each column's layers as stair steps on the
volume's z grid, so every layer boundary must be a whole number of z steps
(``voxel_mm[2]``). Where the top layer is support anywhere, a thin resin cap
covers the whole top, to be removed after printing (paper: "we add an extra
thin resin layer on top of the volume for printing and then remove it after
printing"); the job's report records it.

Build frame, used by every file of the job: x, y in mm from the block's corner
(as in :mod:`sssfab.volume`), Z up from the build tray, Z = T - depth. The
volume's bottom face lies on the tray, its viewed face at Z = T and the cap
above it, up to T + cap_mm.

Meshes: for each material, the boundary of the union of its voxels, built
directly as a stair surface. Horizontal faces are runs of equal cells merged
into rectangles; walls are depth runs on cell edges, merged along their line
where neighbours are equal. Each face's outline carries every vertex that lies
on it, so there are no T-junctions. Where two parts of one solid touch along an edge only (four
faces on that edge), the edge is split at its midpoint into one edge per part
(the parts are kept apart), so every edge of a mesh has exactly two faces.
The 3MF keeps them apart by index; an STL, which has positions only, by
moving each part's midpoint ``STL_SEPARATION_MM`` into that part, so that a
reader that merges equal positions finds every edge in two faces too.

Slices, at the printer's own slice thickness and pixel pitch (x, y): slice 0
lies on the tray; a pixel holds the material at the centre of its
pixel-by-slice cell (a centre on a layer boundary takes the material below it),
and the empty colour where that centre lies beyond the block (the part of a
last column, row or slice that overhangs it). Row 0 of an image is at y = Y,
so an image is the top view.
"""

from __future__ import annotations

import logging
import math
import resource
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import manifold3d
import numpy as np
import trimesh
from PIL import Image

from .. import config, io
from ..logs import Progress
from ..volume import LayeredVolume
from .archive import zip_member
from .colours import material_colours

log = logging.getLogger(__name__)

#: Relative tolerance for lengths that must be whole multiples of a grid step.
GRID_TOLERANCE = 1e-6
SECTION = "fabrication.printer"
#: Rows of columns handled at once when the walls are found (bounds the memory).
WALL_ROWS_PER_CHUNK = 64
#: Relative tolerance of the job's volume checks.
VOLUME_TOLERANCE = 1e-9
#: How far (mm) an STL moves the midpoint of a split edge into its own part: 1 um, far below the printer's
#: resolution and some 60 single-precision steps at 130 mm, so that no reader merges the two parts' midpoints.
STL_SEPARATION_MM = 1e-3


@dataclass(frozen=True)
class PrinterParams:
    """The config's ``fabrication.printer`` section: slice thickness, pixel size (x, y; one number is both) and
    resin cap thickness (mm), the material the printer builds with (``resin``; None: the volume's first) and the
    colour of the pixels where nothing is printed."""

    slice_mm: float
    pixel_mm: float | tuple[float, float]
    cap_mm: float
    resin: str | None = None
    empty_colour: str = "#000000"

    def __post_init__(self):
        pitch = self.pixel_mm if isinstance(self.pixel_mm, (list, tuple)) else (self.pixel_mm, self.pixel_mm)
        object.__setattr__(self, "pixel_mm", tuple(float(v) for v in pitch))
        config.with_defaults("fabrication.printer", dict(asdict(self), pixel_mm=list(self.pixel_mm)))

    @classmethod
    def from_config(cls, section: dict) -> "PrinterParams":
        return cls(**config.with_defaults("fabrication.printer", section))

    @property
    def dpi(self) -> tuple[float, float]:
        """The slice images' resolution (x, y), dots per inch."""
        return (25.4 / self.pixel_mm[0], 25.4 / self.pixel_mm[1])

    def block_problems(self, block_mm: tuple[float, float], hardware) -> list[str]:
        """What keeps this printer from a block of ``block_mm`` (x, y) in mm on ``hardware``'s grid: the cap must
        be whole z steps (slices and pixels need not fit the block: beyond it they are empty)."""
        z_step = hardware.voxel_mm[2]
        if _whole(self.cap_mm, z_step):
            return []
        return [f"{SECTION}.cap_mm = {self.cap_mm:g} mm is not a whole number of z steps hardware.voxel_mm[2] = "
                f"{z_step:g} mm"]

    def material_problems(self, names) -> list[str]:
        """What keeps ``names``, the basis materials, from being this printer's resin and support."""
        if len(names) != 2:
            return [f"materials: the printer builds with a resin and a support, two materials; {len(names)} are given"]
        if self.resin is not None and self.resin not in names:
            return [f"fabrication.printer.resin: '{self.resin}' is not one of the materials {list(names)}"]
        return []


def _whole(length_mm: float, step_mm: float) -> bool:
    """Whether ``length_mm`` is a whole number of ``step_mm`` (to :data:`GRID_TOLERANCE`)."""
    steps = length_mm / step_mm
    return abs(steps - round(steps)) <= GRID_TOLERANCE * max(1.0, abs(steps))


def _whole_steps(length_mm: float, step_mm: float, what: str) -> int:
    """``length_mm / step_mm`` as an int; ValueError naming ``what`` if it is not whole."""
    if not _whole(length_mm, step_mm):
        raise ValueError(f"{what} = {length_mm:g} mm is not a whole number of {step_mm:g} mm steps")
    return int(round(length_mm / step_mm))


@dataclass(frozen=True)
class PrintStack:
    """The volume as the printer builds it, on integer z steps.

    ``depths`` [Ny, Nx, K + 1]: boundary depths in z steps from the viewed face
    (the cap, if any, is a first resin layer from -cap_steps to 0);
    ``materials`` [Ny, Nx, K]: material index of each layer, -1 where absent.
    """

    material_names: tuple[str, ...]
    resin: int
    depths: np.ndarray
    materials: np.ndarray
    column_mm: tuple[float, float]
    z_step_mm: float
    cap_steps: int
    thickness_steps: int

    @property
    def columns(self) -> tuple[int, int]:
        """(Ny, Nx)."""
        return self.materials.shape[:2]

    @property
    def extent_mm(self) -> tuple[float, float, float]:
        """Size of the printed block (x, y, Z) in mm, cap included."""
        ny, nx = self.columns
        return (nx * self.column_mm[0], ny * self.column_mm[1], self.height_steps * self.z_step_mm)

    @property
    def height_steps(self) -> int:
        return self.cap_steps + self.thickness_steps

    @property
    def voxel_mm3(self) -> float:
        return self.column_mm[0] * self.column_mm[1] * self.z_step_mm

    def z_mm(self, depth_steps) -> np.ndarray:
        """Build-frame Z (mm) of a depth in z steps."""
        return (self.thickness_steps - np.asarray(depth_steps, float)) * self.z_step_mm

    def voxel_counts(self) -> np.ndarray:
        """Voxels of each material [n_materials] (int64), the cap included."""
        steps = np.diff(self.depths, axis=-1).astype(np.int64)
        present = self.materials >= 0
        return np.bincount(self.materials[present], weights=steps[present],
                           minlength=len(self.material_names)).astype(np.int64)


def print_stack(volume: LayeredVolume, resin: str, cap_mm: float) -> PrintStack:
    """The volume on its z grid, with a resin cap of ``cap_mm`` where the top layer is support anywhere."""
    names = tuple(volume.material_names)
    if len(names) != 2:
        raise ValueError(f"the printer has two basis materials; the volume has {len(names)}: {list(names)}")
    if resin not in names:
        raise ValueError(f"resin material {resin!r} is not one of the volume's materials {list(names)}")
    resin_index = names.index(resin)
    vz = float(volume.voxel_mm[2])
    steps = volume.boundaries / vz
    depths = np.rint(steps)
    off_grid = np.abs(steps - depths) > GRID_TOLERANCE * np.maximum(1.0, np.abs(steps))
    if np.any(off_grid):
        j, i, k = np.argwhere(off_grid)[0]
        raise ValueError(f"volume boundary {k} of column (y={j}, x={i}) at {volume.boundaries[j, i, k]!r} mm "
                         f"is not on the {vz:g} mm z grid; quantise the volume first")
    depths = depths.astype(np.int32)
    if np.any(depths[..., 0] != 0) or np.any(depths[..., -1] != depths[0, 0, -1]):
        raise ValueError("every column must run from depth 0 to the volume's thickness")
    thickness = int(depths[0, 0, -1])
    materials = volume.materials.astype(np.int16)
    top = _material_below(depths, materials, np.zeros(depths.shape[:2] + (1,), np.int32))[..., 0]
    support_on_top = int(np.count_nonzero(top != resin_index))
    cap_steps = 0
    if support_on_top:
        cap_steps = _whole_steps(cap_mm, vz, f"{SECTION}.cap_mm")
        if cap_steps == 0:
            raise ValueError(f"the top layer is support in {support_on_top} columns: the printer needs a resin cap "
                             f"above it, but {SECTION}.cap_mm is 0")
        ny, nx = depths.shape[:2]
        depths = np.concatenate([np.full((ny, nx, 1), -cap_steps, np.int32), depths], axis=-1)
        materials = np.concatenate([np.full((ny, nx, 1), resin_index, np.int16), materials], axis=-1)
    return PrintStack(names, resin_index, depths, materials, (float(volume.voxel_mm[0]), float(volume.voxel_mm[1])),
                      vz, cap_steps, thickness)


def _material_below(depths: np.ndarray, materials: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Material in the z step just below integer depth ``level`` [..., n]; -1 outside the stack.

    ``depths`` [..., K + 1] and ``materials`` [..., K] broadcast against ``level``'s leading axes.
    """
    layer = np.count_nonzero(depths[..., None, :] <= level[..., None], axis=-1) - 1
    k = materials.shape[-1]
    inside = (layer >= 0) & (layer < k)
    found = np.take_along_axis(materials, np.clip(layer, 0, k - 1), axis=-1)
    return np.where(inside, found, -1)


# ---------------------------------------------------------------------------------------------
# Faces of one material's stair surface, on the integer lattice (cells, nodes, z steps).


def _horizontal_faces(stack: PrintStack, material: int):
    """Cells where the material starts or ends in depth: (level, orientation, j, i), 1-D arrays.

    Orientation +1: the material lies below (the face looks up, +Z); -1: above.
    """
    depths, materials = stack.depths, stack.materials
    levels, orientations, rows, cols = [], [], [], []
    for k in range(depths.shape[-1]):
        level = depths[..., k : k + 1]
        first = np.ones(level.shape[:2], bool) if k == 0 else depths[..., k] != depths[..., k - 1]
        above = _material_below(depths, materials, level - 1)[..., 0] == material
        below = _material_below(depths, materials, level)[..., 0] == material
        j, i = np.nonzero(first & (above != below))
        levels.append(depths[j, i, k])
        orientations.append(np.where(below[j, i], 1, -1).astype(np.int8))
        rows.append(j)
        cols.append(i)
    return tuple(np.concatenate(parts) for parts in (levels, orientations, rows, cols))


def _rectangles(level, orientation, j, i):
    """Merge face cells into rectangles: runs along x, then equal runs in consecutive rows.

    Returns (level, orientation, j0, j1, i0, i1), cell ranges inclusive.
    """
    order = np.lexsort((i, j, orientation, level))
    level, orientation, j, i = level[order], orientation[order], j[order], i[order]
    same = (level[1:] == level[:-1]) & (orientation[1:] == orientation[:-1]) & (j[1:] == j[:-1])
    starts = np.flatnonzero(np.concatenate([[True], ~(same & (i[1:] == i[:-1] + 1))]))
    ends = np.concatenate([starts[1:], [len(i)]]) - 1
    level, orientation, j, i0, i1 = level[starts], orientation[starts], j[starts], i[starts], i[ends]
    order = np.lexsort((j, i1, i0, orientation, level))
    level, orientation, j, i0, i1 = level[order], orientation[order], j[order], i0[order], i1[order]
    same = ((level[1:] == level[:-1]) & (orientation[1:] == orientation[:-1]) & (i0[1:] == i0[:-1])
            & (i1[1:] == i1[:-1]) & (j[1:] == j[:-1] + 1))
    starts = np.flatnonzero(np.concatenate([[True], ~same]))
    ends = np.concatenate([starts[1:], [len(j)]]) - 1
    return level[starts], orientation[starts], j[starts], j[ends], i0[starts], i1[starts]


def _edge_walls(depths_p, materials_p, depths_q, materials_q, material: int):
    """Walls on the edges between cells p and q [..., rows, cols]: depth runs where exactly one holds ``material``.

    Returns (edge index into the flattened edge grid, top level, bottom level,
    state): state +1 where p holds the material (the wall faces q), -1 where q does.
    """
    levels = np.sort(np.concatenate([depths_p, depths_q], axis=-1), axis=-1)
    top, bottom = levels[..., :-1], levels[..., 1:]
    holds_p = _material_below(depths_p, materials_p, top) == material
    holds_q = _material_below(depths_q, materials_q, top) == material
    state = holds_p.astype(np.int8) - holds_q.astype(np.int8)
    n_intervals = top.shape[-1]
    edge = np.broadcast_to(np.arange(top.size // n_intervals)[:, None], (top.size // n_intervals, n_intervals))
    keep = (bottom > top).reshape(-1)
    edge, top, bottom, state = edge.reshape(-1)[keep], top.reshape(-1)[keep], bottom.reshape(-1)[keep], \
        state.reshape(-1)[keep]
    starts = np.flatnonzero(np.concatenate([[True], (edge[1:] != edge[:-1]) | (state[1:] != state[:-1])]))
    ends = np.concatenate([starts[1:], [len(edge)]]) - 1
    walls = state[starts] != 0
    return edge[starts][walls], top[starts][walls], bottom[ends][walls], state[starts][walls]


def _walls(stack: PrintStack, material: int, axis: str):
    """Walls on the cell edges across ``axis`` ("x": edges on lines x = i px, "y": on lines y = j py).

    Returns (j, i, top level, bottom level, state): an x edge (j, i) runs from
    node (j, i) to (j + 1, i) between cells (j, i - 1) and (j, i); a y edge (j, i)
    from node (j, i) to (j, i + 1) between cells (j - 1, i) and (j, i). State +1:
    the wall faces +axis.
    """
    # One cell of outside (no material) around the block, its depths copied from the border.
    depths = np.pad(stack.depths, ((1, 1), (1, 1), (0, 0)), mode="edge")
    materials = np.pad(stack.materials, ((1, 1), (1, 1), (0, 0)), constant_values=-1)
    ny, nx = stack.columns
    n_rows = ny if axis == "x" else ny + 1
    n_cols = nx + 1 if axis == "x" else nx
    parts = []
    for row0 in range(0, n_rows, WALL_ROWS_PER_CHUNK):
        rows = slice(row0, min(row0 + WALL_ROWS_PER_CHUNK, n_rows))
        if axis == "x":
            p = (slice(rows.start + 1, rows.stop + 1), slice(0, nx + 1))
            q = (slice(rows.start + 1, rows.stop + 1), slice(1, nx + 2))
        else:
            p = (slice(rows.start, rows.stop), slice(1, nx + 1))
            q = (slice(rows.start + 1, rows.stop + 1), slice(1, nx + 1))
        edge, top, bottom, state = _edge_walls(depths[p], materials[p], depths[q], materials[q], material)
        parts.append((edge // n_cols + row0, edge % n_cols, top, bottom, state))
    return tuple(np.concatenate(column) for column in zip(*parts))


def _wall_strips(along, across, top, bottom, state):
    """Merge walls of consecutive edges on one line with equal depths and state.

    ``along``: the edge's position along its line (j for x edges, i for y
    edges), ``across``: the line (i for x edges, j for y edges). Returns
    (across, first, last, top, bottom, state): the strip covers edges first..last.
    """
    order = np.lexsort((along, state, bottom, top, across))
    along, across, top, bottom, state = along[order], across[order], top[order], bottom[order], state[order]
    same = ((across[1:] == across[:-1]) & (top[1:] == top[:-1]) & (bottom[1:] == bottom[:-1])
            & (state[1:] == state[:-1]) & (along[1:] == along[:-1] + 1))
    starts = np.flatnonzero(np.concatenate([[True], ~same]))
    ends = np.concatenate([starts[1:], [len(along)]]) - 1
    return across[starts], along[starts], along[ends], top[starts], bottom[starts], state[starts]


# ---------------------------------------------------------------------------------------------
# From faces to a triangle mesh.


@dataclass(frozen=True)
class _Lattice:
    """Keys of lattice vertices (node (j, i), level) in the three orders the face outlines are read in."""

    nx: int
    ny: int
    cap_steps: int
    height_steps: int

    def along_x(self, level, j, i):
        """Key ordered by (level, j, i): runs of i on one x line are contiguous."""
        return ((np.asarray(level, np.int64) + self.cap_steps) * (self.ny + 1) + j) * (self.nx + 1) + i

    def along_y(self, level, j, i):
        """Key ordered by (level, i, j)."""
        return ((np.asarray(level, np.int64) + self.cap_steps) * (self.nx + 1) + i) * (self.ny + 1) + j

    def along_z(self, level, j, i):
        """Key ordered by (j, i, level)."""
        return (np.asarray(j, np.int64) * (self.nx + 1) + i) * (self.height_steps + 1) + level + self.cap_steps

    def decode(self, key_x):
        """(level, j, i) of keys from :meth:`along_x`."""
        rest, i = np.divmod(key_x, self.nx + 1)
        level, j = np.divmod(rest, self.ny + 1)
        return level - self.cap_steps, j, i


def _ragged_arange(starts, counts, reverse):
    """Concatenated ranges start..start+count-1 (descending where ``reverse``)."""
    total = int(counts.sum())
    segment = np.repeat(np.arange(len(counts)), counts)
    offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    offset = np.where(reverse[segment], counts[segment] - 1 - offset, offset)
    return starts[segment] + offset


def _stair_mesh(stack: PrintStack, material: int):
    """Closed stair surface of one material: vertices [n, 3] (mm, build frame), faces [m, 3] (outward), and
    the split edges' midpoints with their directions inward (:func:`_split_touching_edges`)."""
    ny, nx = stack.columns
    lattice = _Lattice(nx, ny, stack.cap_steps, stack.height_steps)
    cells = _horizontal_faces(stack, material)
    if len(cells[0]) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    h_level, h_orient, j0, j1, i0, i1 = _rectangles(*cells)
    x_wall = _walls(stack, material, "x")
    xi, xj0, xj1, x_top, x_bottom, x_state = _wall_strips(x_wall[0], x_wall[1], *x_wall[2:])
    y_wall = _walls(stack, material, "y")
    yj, yi0, yi1, y_top, y_bottom, y_state = _wall_strips(y_wall[1], y_wall[0], *y_wall[2:])
    del x_wall, y_wall

    # Vertices: the corners of every face.
    lx, ly, lz = lattice.along_x, lattice.along_y, lattice.along_z
    corners = np.concatenate([
        lx(h_level, j0, i0), lx(h_level, j0, i1 + 1), lx(h_level, j1 + 1, i0), lx(h_level, j1 + 1, i1 + 1),
        lx(x_top, xj0, xi), lx(x_bottom, xj0, xi), lx(x_top, xj1 + 1, xi), lx(x_bottom, xj1 + 1, xi),
        lx(y_top, yj, yi0), lx(y_bottom, yj, yi0), lx(y_top, yj, yi1 + 1), lx(y_bottom, yj, yi1 + 1),
    ])
    key_x = np.unique(corners)
    del corners
    level, vj, vi = lattice.decode(key_x)
    n_lattice = len(key_x)
    order_y = np.argsort(ly(level, vj, vi), kind="stable")
    key_y = ly(level, vj, vi)[order_y]
    order_z = np.argsort(lz(level, vj, vi), kind="stable")
    key_z = lz(level, vj, vi)[order_z]
    lookup = np.concatenate([np.arange(n_lattice), order_y, order_z])
    vertices = np.column_stack([vi * stack.column_mm[0], vj * stack.column_mm[1], stack.z_mm(level)])

    # Outlines: each side of a face, from its first corner up to the next one, is a range of one
    # sorted key array (lookup blocks 0, 1, 2), read backwards on the way back.
    def side(keys, block, lo, hi, reverse):
        start = np.searchsorted(keys, lo, "right" if reverse else "left")
        stop = np.searchsorted(keys, hi, "right" if reverse else "left")
        return start + block * n_lattice, stop - start, np.full(len(start), reverse)

    h_sides = [
        side(key_x, 0, lx(h_level, j0, i0), lx(h_level, j0, i1 + 1), False),
        side(key_y, 1, ly(h_level, j0, i1 + 1), ly(h_level, j1 + 1, i1 + 1), False),
        side(key_x, 0, lx(h_level, j1 + 1, i0), lx(h_level, j1 + 1, i1 + 1), True),
        side(key_y, 1, ly(h_level, j0, i0), ly(h_level, j1 + 1, i0), True),
    ]
    # Walls: down the first vertical side, along the bottom, up the second side, back along the top.
    x_sides = [
        side(key_z, 2, lz(x_top, xj0, xi), lz(x_bottom, xj0, xi), False),
        side(key_y, 1, ly(x_bottom, xj0, xi), ly(x_bottom, xj1 + 1, xi), False),
        side(key_z, 2, lz(x_top, xj1 + 1, xi), lz(x_bottom, xj1 + 1, xi), True),
        side(key_y, 1, ly(x_top, xj0, xi), ly(x_top, xj1 + 1, xi), True),
    ]
    y_sides = [
        side(key_z, 2, lz(y_top, yj, yi0), lz(y_bottom, yj, yi0), False),
        side(key_x, 0, lx(y_bottom, yj, yi0), lx(y_bottom, yj, yi1 + 1), False),
        side(key_z, 2, lz(y_top, yj, yi1 + 1), lz(y_bottom, yj, yi1 + 1), True),
        side(key_x, 0, lx(y_top, yj, yi0), lx(y_top, yj, yi1 + 1), True),
    ]
    # Outline order: counter-clockwise about +Z for rectangles, about +x for x walls, about -y for y walls.
    flip = np.concatenate([h_orient < 0, x_state < 0, y_state > 0])
    px, py = stack.column_mm
    centres = np.concatenate([
        np.column_stack([(i0 + i1 + 1) * 0.5 * px, (j0 + j1 + 1) * 0.5 * py, stack.z_mm(h_level)]),
        np.column_stack([xi * px, (xj0 + xj1 + 1) * 0.5 * py, stack.z_mm(0.5 * (x_top + x_bottom))]),
        np.column_stack([(yi0 + yi1 + 1) * 0.5 * px, yj * py, stack.z_mm(0.5 * (y_top + y_bottom))]),
    ])
    faces, fans = _triangulate([h_sides, x_sides, y_sides], lookup, flip, n_lattice)
    vertices = np.vstack([vertices, centres[fans]])
    return _split_touching_edges(vertices, faces, n_lattice)


def _triangulate(sides, lookup, flip, n_lattice):
    """Triangles of the face outlines: two per face with only its four corners, else a fan around its centre.

    ``sides``: per group of faces, a list of (start, count, reverse) per side.
    Returns faces [m, 3] (centre of the k-th fan: vertex n_lattice + k) and
    the indices of the fan faces.
    """
    def per_side(field):  # [faces x sides], face by face
        return np.concatenate([np.stack([s[field] for s in group], axis=1).reshape(-1) for group in sides])

    start, count, reverse = per_side(0), per_side(1), per_side(2)
    length = np.concatenate([np.stack([s[1] for s in group], axis=1).sum(axis=1) for group in sides])
    outline = lookup[_ragged_arange(start, count, reverse)]
    first = np.cumsum(length) - length
    quad = length == 4
    corners = outline[first[quad][:, None] + np.arange(4)]
    fans = np.flatnonzero(~quad)
    fan_length = length[fans]
    entry = _ragged_arange(first[fans], fan_length, np.zeros(len(fans), bool))
    position = entry - np.repeat(first[fans], fan_length)
    following = np.where(position == np.repeat(fan_length, fan_length) - 1, entry - position, entry + 1)
    centre = n_lattice + np.repeat(np.arange(len(fans)), fan_length)
    faces = np.concatenate([
        corners[:, [0, 1, 2]], corners[:, [0, 2, 3]],
        np.column_stack([centre, outline[entry], outline[following]]),
    ])
    flipped = np.concatenate([flip[quad], flip[quad], np.repeat(flip[fans], fan_length)])
    faces[flipped] = faces[flipped][:, [0, 2, 1]]
    return faces, fans


def _split_touching_edges(vertices, faces, n_lattice):
    """Split each edge that four faces share (two parts of a solid touching along it) at its midpoint.

    Around such an edge the four faces alternate between the two parts; each
    face is paired with the neighbour that bounds the same occupied quadrant
    (both outward normals point away from it), and each pair gets its own
    midpoint vertex, so the parts touch but share no edge. One axis at a time:
    a triangle has at most one lattice edge along each axis.
    Returns (vertices, faces, midpoints, inward): the midpoint vertices and,
    for each, the unit direction into its part (the quadrant's bisector).
    """
    midpoints, inward = [np.zeros(0, np.int64)], [np.zeros((0, 3))]
    for axis in (2, 0, 1):
        ends = np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1)  # [m, 3 edges, 2]
        candidate = np.all(ends < n_lattice, axis=-1)
        for c in (c for c in range(3) if c != axis):
            candidate &= vertices[ends[..., 0], c] == vertices[ends[..., 1], c]
        tri, local = np.nonzero(candidate)
        a = np.minimum(ends[tri, local, 0], ends[tri, local, 1])
        b = np.maximum(ends[tri, local, 0], ends[tri, local, 1])
        del ends, candidate
        if len(tri) == 0:
            continue
        order = np.argsort(a * len(vertices) + b, kind="stable")
        key = (a * len(vertices) + b)[order]
        starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
        counts = np.diff(np.append(starts, len(key)))
        if np.any((counts != 2) & (counts != 4)):
            raise RuntimeError(f"stair mesh: an edge has {counts[(counts != 2) & (counts != 4)][0]} faces; "
                               "expected 2 or 4")
        members = order[starts[counts == 4][:, None] + np.arange(4)]  # [g, 4] into tri/local
        if len(members) == 0:
            continue
        t, k = tri[members], local[members]
        u, v, w = faces[t, k], faces[t, (k + 1) % 3], faces[t, (k + 2) % 3]
        # Forward faces (u < v) first; each group has two of either direction.
        rank = np.argsort(u > v, axis=1, kind="stable")
        t, k, u, v, w = (np.take_along_axis(x, rank, axis=1) for x in (t, k, u, v, w))
        if not np.all(u[:, :2] < v[:, :2]) or not np.all(u[:, 2:] > v[:, 2:]):
            raise RuntimeError("stair mesh: the faces of a shared edge do not alternate in direction")
        normal = np.cross(vertices[v] - vertices[u], vertices[w] - vertices[u])
        towards = vertices[w] - vertices[u]
        towards[..., axis] = 0.0

        def share_quadrant(f, g):
            return (np.einsum("gc,gc->g", normal[:, f], towards[:, g]) < 0) & \
                   (np.einsum("gc,gc->g", normal[:, g], towards[:, f]) < 0)

        first_with_third = share_quadrant(0, 2)
        pairs_ok = np.where(first_with_third, share_quadrant(1, 3), share_quadrant(0, 3) & share_quadrant(1, 2))
        if not np.all(pairs_ok):
            raise RuntimeError("stair mesh: the faces of a shared edge do not bound two quadrants")
        pair = np.where(first_with_third[:, None], [0, 1, 0, 1], [0, 1, 1, 0])
        midpoint = len(vertices) + 2 * np.arange(len(t))[:, None] + pair
        outward = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
        bisector = -np.stack([(outward * (pair == q)[..., None]).sum(axis=1) for q in (0, 1)], axis=1)
        midpoints.append(len(vertices) + np.arange(2 * len(t)))
        inward.append((bisector / np.linalg.norm(bisector, axis=-1, keepdims=True)).reshape(-1, 3))
        vertices = np.vstack([vertices, np.repeat(0.5 * (vertices[u[:, 0]] + vertices[v[:, 0]]), 2, axis=0)])
        faces[t.ravel()] = np.column_stack([u.ravel(), midpoint.ravel(), w.ravel()])
        faces = np.vstack([faces, np.column_stack([midpoint.ravel(), v.ravel(), w.ravel()])])
    return vertices, faces, np.concatenate(midpoints), np.concatenate(inward)


@dataclass(frozen=True)
class MaterialMesh:
    """A material's solid as a closed triangle mesh in the build frame (mm).

    ``midpoints``: the vertices that split an edge where two parts of the
    solid touch (module docstring), ``inward`` [len(midpoints), 3] the unit
    direction from each into its own part.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    midpoints: np.ndarray
    inward: np.ndarray

    def parts_apart(self, distance_mm: float) -> np.ndarray:
        """The vertices with each split edge's midpoints moved ``distance_mm`` into their own parts."""
        vertices = self.vertices.copy()
        vertices[self.midpoints] += distance_mm * self.inward
        return vertices

    def volume_mm3(self) -> float:
        """Enclosed volume (mm^3), by the divergence theorem, in chunks."""
        total = 0.0
        for first in range(0, len(self.faces), 1 << 20):
            tri = self.vertices[self.faces[first : first + (1 << 20)]]
            total += float(np.einsum("tc,tc->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])))
        return total / 6.0


def material_meshes(stack: PrintStack) -> list[MaterialMesh]:
    """The stair mesh of each material present (module docstring), in the order of ``stack.material_names``."""
    meshes = []
    for index, name in enumerate(stack.material_names):
        start = time.perf_counter()
        vertices, faces, midpoints, inward = _stair_mesh(stack, index)
        if len(faces) == 0:
            log.info("no %s in the volume", name)
            continue
        meshes.append(MaterialMesh(name, vertices, faces, midpoints, inward))
        log.info("mesh of %s: %d triangles, %d vertices (%.1f s)", name, len(faces), len(vertices),
                 time.perf_counter() - start)
    return meshes


def check_meshes(stack: PrintStack, meshes: list[MaterialMesh]) -> dict:
    """Check with manifold3d that the meshes are closed manifolds that exactly partition the block.

    The overlap of two solids is vol(A) + vol(B) - vol(A union B), all three from manifold3d.

    Returns per material the manifold status, the volume of the mesh (manifold3d
    and the divergence theorem) against the exact voxel volume (``relative_error``:
    the difference over the block's volume), the sum against the block, the
    volume of each pairwise intersection, and ``passed``. A material without
    voxels has no mesh.
    """
    exact = dict(zip(stack.material_names, stack.voxel_counts() * stack.voxel_mm3))
    block = float(np.prod(stack.extent_mm))
    solids, materials = {}, {}
    missing = sorted(set(name for name, volume in exact.items() if volume > 0) - set(m.name for m in meshes))
    for mesh in meshes:
        exact_volume = exact[mesh.name]
        solid = manifold3d.Manifold(manifold3d.Mesh64(np.ascontiguousarray(mesh.vertices, np.float64),
                                                      np.ascontiguousarray(mesh.faces, np.uint64)))
        solids[mesh.name] = solid
        own = mesh.volume_mm3()
        materials[mesh.name] = {
            "manifold_status": solid.status().name,
            "manifold_volume_mm3": solid.volume(),
            "mesh_volume_mm3": own,
            "voxel_volume_mm3": float(exact_volume),
            "relative_error": abs(own - exact_volume) / max(block, 1e-300),
            "triangles": len(mesh.faces),
            "vertices": len(mesh.vertices),
        }
    names = [mesh.name for mesh in meshes]
    # vol(A & B) = vol(A) + vol(B) - vol(A | B): the union of solids that touch over their
    # whole surfaces is far cheaper for manifold3d than their (empty) intersection.
    overlaps = {f"{a}/{b}": materials[a]["manifold_volume_mm3"] + materials[b]["manifold_volume_mm3"]
                - (solids[a] + solids[b]).volume() for n, a in enumerate(names) for b in names[n + 1 :]}
    del solids
    total = sum(entry["manifold_volume_mm3"] for entry in materials.values())
    partition_error = abs(total - block) / block
    passed = (not missing and all(entry["manifold_status"] == "NoError" and entry["relative_error"] <= VOLUME_TOLERANCE
                  and abs(entry["manifold_volume_mm3"] - entry["voxel_volume_mm3"]) <= VOLUME_TOLERANCE * block
                  for entry in materials.values())
              and partition_error <= VOLUME_TOLERANCE
              and all(abs(v) <= VOLUME_TOLERANCE * block for v in overlaps.values()))
    return {"materials": materials, "block_volume_mm3": block, "volume_sum_mm3": total,
            "partition_relative_error": partition_error, "overlap_mm3": overlaps,
            "materials_without_mesh": missing, "passed": bool(passed)}


# ---------------------------------------------------------------------------------------------
# Files.


def _hex_colour(rgb) -> str:
    return "#" + "".join(f"{int(round(255 * c)):02X}" for c in rgb)


def write_3mf(path, meshes: list[MaterialMesh], material_names, colours: dict, description: str) -> None:
    """A 3MF package: one object per mesh, each with its base material (of ``material_names``) and colour."""
    material_names = list(material_names)
    core = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
    content_types = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<Types xmlns="http://schemas.openxmlformats.org/package/2006/content-types">'
        '<Default Extension="rels" ContentType="application/vnd.openxmlformats-package.relationships+xml"/>'
        '<Default Extension="model" ContentType="application/vnd.ms-package.3dmanufacturing-3dmodel+xml"/>'
        "</Types>"
    )
    relationships = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
        '<Relationship Target="/3D/3dmodel.model" Id="rel0" '
        'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/>'
        "</Relationships>"
    )
    with io.atomic_path(path) as temporary, zipfile.ZipFile(temporary, "w", zipfile.ZIP_DEFLATED) as package:
        package.writestr(zip_member("[Content_Types].xml"), content_types)
        package.writestr(zip_member("_rels/.rels"), relationships)
        with package.open(zip_member("3D/3dmodel.model"), "w", force_zip64=True) as model:
            model.write((
                f'<?xml version="1.0" encoding="UTF-8"?>\n<model unit="millimeter" xml:lang="en-US" xmlns="{core}">\n'
                f'<metadata name="Title">sssfab printer job</metadata>\n'
                f'<metadata name="Description">{escape(description)}</metadata>\n<resources>\n<basematerials id="1">\n'
                + "".join(f'<base name={quoteattr(name)} displaycolor="{_hex_colour(colours[name])}"/>\n'
                          for name in material_names)
                + "</basematerials>\n").encode())
            for index, mesh in enumerate(meshes):
                model.write(f'<object id="{index + 2}" name={quoteattr(mesh.name)} type="model" pid="1" '
                            f'pindex="{material_names.index(mesh.name)}">\n<mesh>\n<vertices>\n'.encode())
                _write_rows(model, '<vertex x="{:.9g}" y="{:.9g}" z="{:.9g}"/>\n', mesh.vertices)
                model.write(b"</vertices>\n<triangles>\n")
                _write_rows(model, '<triangle v1="{}" v2="{}" v3="{}"/>\n', mesh.faces)
                model.write(b"</triangles>\n</mesh>\n</object>\n")
            model.write(("</resources>\n<build>\n"
                         + "".join(f'<item objectid="{index + 2}"/>\n' for index in range(len(meshes)))
                         + "</build>\n</model>\n").encode())


def _write_rows(stream, row_format: str, rows: np.ndarray, batch: int = 1 << 16) -> None:
    for first in range(0, len(rows), batch):
        chunk = rows[first : first + batch]
        stream.write((row_format * len(chunk)).format(*chunk.ravel().tolist()).encode())


def write_stl(path, mesh: MaterialMesh) -> None:
    """Binary STL of one material's mesh, its touching parts ``STL_SEPARATION_MM`` apart (module docstring)."""
    with io.atomic_path(path) as temporary:
        trimesh.Trimesh(mesh.parts_apart(STL_SEPARATION_MM), mesh.faces, process=False).export(temporary,
                                                                                              file_type="stl")


def slice_grid(stack: PrintStack, params: PrinterParams) -> tuple[int, int, int]:
    """Slice images' width and height (pixels) and the number of slices: enough to cover the block (cap
    included), the last column, row or slice reaching past it where the block is not a whole number of them."""
    width_mm, depth_mm, height_mm = stack.extent_mm
    return tuple(max(1, math.ceil(length / step - GRID_TOLERANCE * max(1.0, length / step)))
                 for length, step in ((width_mm, params.pixel_mm[0]), (depth_mm, params.pixel_mm[1]),
                                      (height_mm, params.slice_mm)))


def _colour_bytes(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[k:k + 2], 16) for k in (1, 3, 5)], np.uint8)


def write_slices(stack: PrintStack, params: PrinterParams, directory, colours: dict) -> dict:
    """One RGB PNG per slice (module docstring), each material in its colour, ``params.empty_colour`` where the
    pixel's centre lies beyond the block; no material takes the empty colour.

    Returns the slice geometry, the colours, the pixel count of each material
    over all slices, and whether the slices refine the voxels exactly (then the
    counts are the voxel counts times the pixels per voxel).
    """
    directory = Path(directory)
    width, height, n_slices = slice_grid(stack, params)
    width_mm, depth_mm, height_mm = stack.extent_mm
    x = (np.arange(width) + 0.5) * params.pixel_mm[0]
    y = depth_mm - (np.arange(height) + 0.5) * params.pixel_mm[1]  # row 0 at y = Y
    column_of_x = np.minimum((x / stack.column_mm[0]).astype(int), stack.columns[1] - 1)
    row_of_y = np.clip((y / stack.column_mm[1]).astype(int), 0, stack.columns[0] - 1)
    outside = (y < 0)[:, None] | (x >= width_mm)[None, :]
    empty = len(stack.material_names)
    palette = np.array([[int(round(255 * c)) for c in colours[name]] for name in stack.material_names]
                       + [_colour_bytes(params.empty_colour)], np.uint8)
    if np.any(np.all(palette[:-1] == palette[-1], axis=1)):
        raise ValueError(f"a material's slice colour is {SECTION}.empty_colour = {params.empty_colour}, which the "
                         "printer reads as empty")
    counts = np.zeros(empty + 1, np.int64)
    progress = Progress("cad: slices", n_slices, "slices")
    for s in range(n_slices):
        centre_mm = (s + 0.5) * params.slice_mm
        depth_steps = stack.thickness_steps - centre_mm / stack.z_step_mm
        level = np.full(stack.columns + (1,), math.floor(depth_steps + GRID_TOLERANCE), np.int32)
        material = _material_below(stack.depths, stack.materials, level)[..., 0]
        if centre_mm < height_mm and np.any(material < 0):
            raise RuntimeError(f"slice {s}: a column has no material at depth {depth_steps} steps")
        pixels = np.where(outside | (centre_mm >= height_mm), empty, material[np.ix_(row_of_y, column_of_x)])
        counts += np.bincount(pixels.ravel(), minlength=len(counts))
        with io.atomic_path(directory / f"slice_{s:05d}.png") as temporary:
            Image.fromarray(palette[pixels]).save(temporary, dpi=params.dpi, compress_level=1)
        progress.advance()
    for stale in directory.glob("slice_*.png"):
        if int(stale.stem.split("_")[1]) >= n_slices:
            stale.unlink()
    refines = all(abs(r - round(r)) <= GRID_TOLERANCE * r and round(r) >= 1 for r in (
        stack.column_mm[0] / params.pixel_mm[0], stack.column_mm[1] / params.pixel_mm[1],
        stack.z_step_mm / params.slice_mm))
    return {
        "directory": directory.name, "count": n_slices, "name_format": "slice_{:05d}.png",
        "order": "slice 0 on the build tray (Z from 0 to slice_mm), Z up",
        "slice_mm": params.slice_mm, "pixel_mm": list(params.pixel_mm), "dpi": [round(d, 3) for d in params.dpi],
        "width_px": width, "height_px": height,
        "image_rows": "row 0 at y = Y (top view); column 0 at x = 0",
        "build_frame": "x, y (mm) from the block's corner, Z up from the build tray; the block's bottom face on the "
                       "tray, its viewed face (then the cap, if any) on top",
        "colours": {name: _hex_colour(colours[name]) for name in stack.material_names},
        "empty_colour": params.empty_colour.upper(),
        "pixel_counts": {name: int(c) for name, c in zip(stack.material_names, counts)},
        "empty_pixels": int(counts[empty]),
        "refines_voxels": bool(refines),
    }


def write_printer_job(volume: LayeredVolume, resin: str, params: PrinterParams, out_dir) -> dict:
    """Write the printer job into ``out_dir``; return its report (also written as ``job.json``).

    Files: ``job.3mf`` (one object per material, with its colour), ``<material>.stl``
    for each material, ``slices/slice_NNNNN.png`` and ``job.json``. The meshes
    are checked (:func:`check_meshes`) before anything is written; a failed
    check raises RuntimeError.
    """
    out_dir = Path(out_dir)
    timings = {}
    start = time.perf_counter()
    stack = print_stack(volume, resin, params.cap_mm)
    slice_grid(stack, params)
    meshes = material_meshes(stack)
    timings["meshes_s"] = time.perf_counter() - start
    mark = time.perf_counter()
    log.info("checking the meshes with manifold3d")
    checks = check_meshes(stack, meshes)
    timings["checks_s"] = time.perf_counter() - mark
    if not checks["passed"]:
        raise RuntimeError(f"printer meshes failed their check: {checks}")
    colours = material_colours(stack.material_names)
    thickness_mm = round(stack.thickness_steps * stack.z_step_mm, 9)
    cap_mm = round(stack.cap_steps * stack.z_step_mm, 9)
    cap = {"present": stack.cap_steps > 0, "material": resin, "thickness_mm": cap_mm,
           "z_mm": [thickness_mm, round(thickness_mm + cap_mm, 9)],
           "volume_mm3": float(np.prod(stack.extent_mm[:2]) * cap_mm),
           "remove_after_printing": stack.cap_steps > 0}
    description = (f"{resin} and {', '.join(n for n in stack.material_names if n != resin)} (support kept as a "
                   f"material); build frame Z = {thickness_mm:g} mm - depth.")
    if cap["present"]:
        description += (f" The top {cap_mm:g} mm of {resin} (Z from {thickness_mm:g} to {thickness_mm + cap_mm:g} mm) "
                        "is a printing cap over support: remove it after printing.")
    mark = time.perf_counter()
    log.info("writing %s and the STL files", out_dir / "job.3mf")
    write_3mf(out_dir / "job.3mf", meshes, stack.material_names, colours, description)
    for mesh in meshes:
        write_stl(out_dir / f"{mesh.name}.stl", mesh)
    timings["meshes_written_s"] = time.perf_counter() - mark
    mark = time.perf_counter()
    slices = write_slices(stack, params, out_dir / "slices", colours)
    timings["slices_s"] = time.perf_counter() - mark
    pixel_mm3 = params.pixel_mm[0] * params.pixel_mm[1] * params.slice_mm
    slice_volumes = {name: count * pixel_mm3 for name, count in slices["pixel_counts"].items()}
    voxel_volumes = dict(zip(stack.material_names, stack.voxel_counts() * stack.voxel_mm3))
    slice_error = max(abs(slice_volumes[name] - voxel_volumes[name])
                      for name in stack.material_names) / checks["block_volume_mm3"]
    checks["slice_volume_mm3"] = slice_volumes
    checks["slices_relative_error"] = slice_error
    checks["slices_match_voxels"] = bool(slices["refines_voxels"] and slice_error <= VOLUME_TOLERANCE)
    timings["total_s"] = time.perf_counter() - start
    report = {
        "resin": resin,
        "materials": {name: {"colour": _hex_colour(colours[name]),
                             "stl": f"{name}.stl" if name in checks["materials"] else None,
                             "volume_mm3": volume}
                      for name, volume in zip(stack.material_names, stack.voxel_counts() * stack.voxel_mm3)},
        "files": {"3mf": "job.3mf", "slices": slices["directory"], "report": "job.json"},
        "frame": "build frame: x, y from the block's corner, Z up from the tray, Z = T - depth (mm)",
        "block_mm": [round(length, 9) for length in stack.extent_mm],
        "cap": cap,
        "slices": slices,
        "checks": checks,
        "timings_s": timings,
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,  # the process's peak RSS
    }
    io.write_json(out_dir / "job.json", report)
    return report
