"""Layers split into pieces that a mill can make, each with one flat side (paper Sec. 5).

A milled layer is one block of one material between two boundary surfaces
(:mod:`sssfab.fab.boundaries`, depths in mm). A layer with a flat side is one
:class:`~sssfab.fab.heightfield.Piece`; a layer shaped on both sides is cut by
a plane at depth c into an upper piece (its shaped top, a flat bottom) and a
lower piece (a flat top, its shaped bottom), glued flat to flat. Both pieces
must be at least ``min_piece_mm`` = m thick, so the plane needs
max(top) + m <= c <= min(bottom) - m over the nodes it spans.

Where the layer's top dips deeper than its bottom rises elsewhere, no one
plane fits: the layer's footprint is tiled into rectangles of grid squares,
each with its own plane, by guillotine bisection. A rectangle that admits a
plane is a tile; another is cut along the node line (of either axis) that
leaves its two parts the largest smaller gap min(bottom) - max(top), ties
going to the more central cut, and each part is tiled in turn. Tiles share
the surface's nodes on their common walls, which are vertical planes, so the
pieces of all tiles still partition the block exactly. A single square that
admits no plane cannot be made (no tiling helps: a part of a tile admits the
tile's plane).

Piece files are NPZ: a JSON ``header`` ({"pieces": [{name, layer, material,
flat, flat_depth_mm, pitch_mm, origin_mm}, ...], "report": {...}}) and the
node depths of piece k's shaped side as ``surface_k``.
"""

from __future__ import annotations

import json
import logging
import zipfile
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .. import config, io
from ..volume import LayeredVolume
from .boundaries import make_feasible
from .heightfield import Heightfield, Piece
from .machining import Stock
from .tools import Tool, tool_table

log = logging.getLogger(__name__)

_PIECE_KEYS = ("name", "layer", "material", "flat", "flat_depth_mm", "pitch_mm", "origin_mm")


@dataclass(frozen=True)
class SplitSettings:
    """The part of the ``fabrication.mill`` section the split reads (:data:`KEYS`); lengths in mm.

    ``finishing_tool`` makes the layer boundaries cuttable; ``tools`` is the
    table it is chosen from (tool number -> :class:`Tool`).
    """

    KEYS: ClassVar[tuple[str, ...]] = ("envelope_mm", "min_piece_mm", "max_boundary_shift_mm", "boundary_tolerance_mm",
                                       "stock_allowance_mm", "stock_heights_mm", "stock_tolerance_mm", "tools",
                                       "finishing_tool")

    tools: dict[int, Tool]
    finishing_tool: Tool
    envelope_mm: tuple[float, float, float]
    min_piece_mm: float
    max_boundary_shift_mm: float
    boundary_tolerance_mm: float
    stock_allowance_mm: float
    stock_heights_mm: tuple[float, ...]
    stock_tolerance_mm: float

    def stock(self, piece: Piece) -> Stock:
        """The block ``piece`` is milled from (:meth:`sssfab.fab.machining.Stock.for_piece`)."""
        return Stock.for_piece(piece, self.stock_allowance_mm, self.stock_heights_mm, self.stock_tolerance_mm)

    @classmethod
    def from_config(cls, section: dict) -> "SplitSettings":
        """The split settings of (the :data:`KEYS` of) a ``fabrication.mill`` section."""
        values = config.with_defaults("fabrication.mill", {key: section[key] for key in cls.KEYS if key in section})
        try:
            tools = tool_table(values["tools"])
        except ValueError as error:
            raise config.ConfigError([str(error)]) from error
        if values["finishing_tool"] not in tools:
            raise config.ConfigError([f"fabrication.mill.finishing_tool: tool {values['finishing_tool']} is not in "
                                      f"fabrication.mill.tools (numbers {sorted(tools)})"])
        return cls(tools=tools, finishing_tool=tools[values["finishing_tool"]],
                   envelope_mm=tuple(values["envelope_mm"]), min_piece_mm=values["min_piece_mm"],
                   max_boundary_shift_mm=values["max_boundary_shift_mm"],
                   boundary_tolerance_mm=values["boundary_tolerance_mm"],
                   stock_allowance_mm=values["stock_allowance_mm"],
                   stock_heights_mm=tuple(sorted(values["stock_heights_mm"])),
                   stock_tolerance_mm=values["stock_tolerance_mm"])


def _layer_material(volume: LayeredVolume, layer: int) -> str | None:
    """The one material of a layer, None where it is absent everywhere; ValueError otherwise."""
    materials = volume.materials[..., layer]
    absent = materials < 0
    if absent.all():
        return None
    if absent.any():
        raise ValueError(
            f"layer {layer} is absent in {int(absent.sum())} of {absent.size} columns: "
            "a milled layer must cover the block"
        )
    present = np.unique(materials)
    if present.size > 1:
        names = [volume.material_names[m] for m in present]
        raise ValueError(f"layer {layer} holds the materials {names}: a milled layer is one block of one material")
    return volume.material_names[int(present[0])]


def _check_surfaces(volume: LayeredVolume, surfaces: list[Heightfield]) -> None:
    ny, nx, n_layers = volume.materials.shape
    if len(surfaces) != n_layers + 1:
        raise ValueError(f"{len(surfaces)} boundary surfaces for {n_layers} layers: expected {n_layers + 1}")
    for boundary, surface in enumerate(surfaces):
        if surface.cells != (ny, nx):
            raise ValueError(
                f"boundary surface {boundary} has {surface.cells} squares: expected the columns {(ny, nx)}"
            )
        if not np.allclose(surface.cell_means(), volume.boundaries[..., boundary], rtol=0.0, atol=1e-9):
            raise ValueError(f"boundary surface {boundary}: its square means differ from the volume's boundary depths")


def _checked(piece: Piece, min_piece_mm: float) -> Piece:
    thinnest = float(piece.thickness().nodes.min())
    if thinnest < min_piece_mm - 1e-9:
        raise ValueError(
            f"layer {piece.layer}: piece {piece.name} needs min_piece_mm = {min_piece_mm} mm everywhere, "
            f"it has {thinnest:.4f} mm at its thinnest"
        )
    return piece


@dataclass(frozen=True)
class Tile:
    """Grid squares rows [j0, j1) x columns [i0, i1) of a layer's footprint; its nodes are [j0, j1] x [i0, i1]."""

    j0: int
    j1: int
    i0: int
    i1: int

    def nodes(self, surface: Heightfield) -> np.ndarray:
        """The tile's node values of ``surface`` [j1 - j0 + 1, i1 - i0 + 1]."""
        return surface.nodes[self.j0 : self.j1 + 1, self.i0 : self.i1 + 1]


def _gap(top: np.ndarray, bottom: np.ndarray) -> float:
    """min(bottom) - max(top) (mm) over nodes: the room a cut plane has between the two sides."""
    return float(bottom.min() - top.max())


def _admits_plane(gap_mm: float, min_piece_mm: float) -> bool:
    """Whether a plane leaves both pieces ``min_piece_mm`` thick in a gap of ``gap_mm`` (:func:`_gap`)."""
    return gap_mm >= 2.0 * min_piece_mm - 1e-9


def _best_cut(top: np.ndarray, bottom: np.ndarray):
    """The cut of a node block [rows, columns] along one node line: (axis, index of the line).

    Among all inner node lines of both axes (axis 0: a row, axis 1: a
    column), the one whose two parts' smaller gap is largest; ties go to the
    cut nearest the middle of its side (as a fraction of the side), then to
    the row.
    """
    best = None
    for axis in (0, 1):
        # Per node line across the axis, the deepest top and the shallowest bottom.
        line_top = top.max(axis=1 - axis)
        line_bottom = bottom.min(axis=1 - axis)
        before = np.minimum.accumulate(line_bottom) - np.maximum.accumulate(line_top)
        after = (np.minimum.accumulate(line_bottom[::-1]) - np.maximum.accumulate(line_top[::-1]))[::-1]
        squares = len(line_top) - 1
        for k in range(1, squares):  # node line k: the parts hold nodes [0, k] and [k, squares]
            key = (min(before[k], after[k]), -abs(k / squares - 0.5))
            if best is None or key > best[0]:
                best = (key, axis, k)
    _, axis, k = best
    return axis, k


def tile_layer(top: Heightfield, bottom: Heightfield, min_piece_mm: float, layer: int) -> list[Tile]:
    """The tiles of a layer between two shaped sides, each admitting a cut plane (see the module docstring).

    Tiles are in row-major order of their origins (j0, then i0). Raises
    ValueError naming the layer and the square (column y, x) where a single
    square admits no plane: less than 2 * ``min_piece_mm`` (mm) between its
    top's deepest and its bottom's shallowest node.
    """
    ny, nx = top.cells
    tiles, pending = [], [Tile(0, ny, 0, nx)]
    while pending:
        tile = pending.pop()
        top_nodes, bottom_nodes = tile.nodes(top), tile.nodes(bottom)
        gap = _gap(top_nodes, bottom_nodes)
        if _admits_plane(gap, min_piece_mm):
            tiles.append(tile)
            continue
        if tile.j1 - tile.j0 == 1 and tile.i1 - tile.i0 == 1:
            thinnest = float((bottom_nodes - top_nodes).min())
            raise ValueError(
                f"layer {layer}: both its sides are shaped, and no plane cuts it into two pieces of at least "
                f"min_piece_mm = {min_piece_mm} mm even square by square: its square at column (y={tile.j0}, "
                f"x={tile.i0}) has {gap:.4f} mm between the deepest node of its top and the shallowest of its "
                f"bottom (thinnest at a node: {thinnest:.4f} mm), two pieces need {2.0 * min_piece_mm} mm"
            )
        axis, k = _best_cut(top_nodes, bottom_nodes)
        if axis == 0:
            pending += [Tile(tile.j0, tile.j0 + k, tile.i0, tile.i1), Tile(tile.j0 + k, tile.j1, tile.i0, tile.i1)]
        else:
            pending += [Tile(tile.j0, tile.j1, tile.i0, tile.i0 + k), Tile(tile.j0, tile.j1, tile.i0 + k, tile.i1)]
    return sorted(tiles, key=lambda tile: (tile.j0, tile.i0))


def _cut_pair(name: str, layer: int, material: str, top: Heightfield, bottom: Heightfield,
              origin_mm=(0.0, 0.0)) -> list[Piece]:
    """Upper and lower piece cut at the mid-plane between the deepest top and the shallowest bottom node.

    The upper piece is c - top >= c - max(top) thick, the lower bottom - c >=
    min(bottom) - c: the mid-plane makes the thinner of the two thickest.
    """
    cut = 0.5 * (float(top.nodes.max()) + float(bottom.nodes.min()))
    return [Piece(f"{name}-upper", layer, material, "bottom", cut, top, origin_mm),
            Piece(f"{name}-lower", layer, material, "top", cut, bottom, origin_mm)]


def _tiled_pieces(name: str, layer: int, material: str, top: Heightfield, bottom: Heightfield,
                  min_piece_mm: float) -> list[Piece]:
    """The upper and lower piece of every tile of a layer no one plane can cut, tile by tile."""
    tiles = tile_layer(top, bottom, min_piece_mm, layer)
    px, py = top.pitch_mm
    pieces = []
    for k, tile in enumerate(tiles):
        tile_top, tile_bottom = (Heightfield(tile.nodes(side).copy(), side.pitch_mm) for side in (top, bottom))
        pieces += _cut_pair(f"{name}-t{k}", layer, material, tile_top, tile_bottom, (tile.i0 * px, tile.j0 * py))
    smallest = min(pieces, key=lambda piece: np.prod(piece.extent_mm))
    log.info("layer %d: no one plane leaves both pieces min_piece_mm thick; tiled into %d tiles, a plane each, "
             "the smallest %g x %g mm", layer, len(tiles), *smallest.extent_mm)
    return pieces


def split_layers(volume_as_made: LayeredVolume, surfaces: list[Heightfield], min_piece_mm: float) -> list[Piece]:
    """The pieces of every present layer, top first (see the module docstring).

    surfaces: the N_l + 1 boundary surfaces whose square means are the
    volume's boundary depths (:func:`sssfab.fab.boundaries.make_feasible`). A
    layer with a flat bottom is one piece with ``flat="bottom"`` (a slab if its
    top is flat too), one with only a flat top one piece with ``flat="top"``;
    a layer shaped on both sides is cut at the depth c that makes the thinner
    of its two pieces thickest (``layerN-upper``, ``layerN-lower``), or, where
    no one plane leaves both ``min_piece_mm`` (mm) thick, tiled with a plane
    per tile (``layerN-tK-upper``, ``layerN-tK-lower``, K in the tiles'
    row-major order). Raises ValueError naming the layer for a layer absent in
    some columns or of several materials, a piece thinner than
    ``min_piece_mm`` anywhere, or a square no plane can cut.
    """
    if not min_piece_mm > 0:
        raise ValueError(f"min_piece_mm must be positive, got {min_piece_mm}")
    _check_surfaces(volume_as_made, surfaces)
    pieces = []
    for layer in range(volume_as_made.materials.shape[-1]):
        material = _layer_material(volume_as_made, layer)
        if material is None:
            continue
        top, bottom = surfaces[layer], surfaces[layer + 1]
        name = f"layer{layer}"
        if bottom.is_flat():
            piece = Piece(name, layer, material, "bottom", float(bottom.nodes.flat[0]), top)
            pieces.append(_checked(piece, min_piece_mm))
        elif top.is_flat():
            piece = Piece(name, layer, material, "top", float(top.nodes.flat[0]), bottom)
            pieces.append(_checked(piece, min_piece_mm))
        elif _admits_plane(_gap(top.nodes, bottom.nodes), min_piece_mm):
            pieces += _cut_pair(name, layer, material, top, bottom)
        else:
            pieces += _tiled_pieces(name, layer, material, top, bottom, min_piece_mm)
    return pieces


def check_envelope(pieces: list[Piece], settings: SplitSettings) -> list[Stock]:
    """The stock of each piece; ValueError naming the first piece whose stock (the thickest block within its
    tolerance) does not fit the machine's travel (x, y, z in mm), or for which no stock thickness is listed."""
    envelope = settings.envelope_mm
    stocks = [settings.stock(piece) for piece in pieces]
    for piece, stock in zip(pieces, stocks):
        size = (*stock.size_mm, stock.max_top_mm)
        if any(s > e for s, e in zip(size, envelope)):
            raise ValueError(
                f"piece {piece.name}: its stock of {size[0]:.1f} x {size[1]:.1f} x {size[2]:.1f} mm does not fit "
                f"the machine's travel of {envelope[0]:.1f} x {envelope[1]:.1f} x {envelope[2]:.1f} mm"
            )
    return stocks


def save_pieces(path, pieces: list[Piece], report: dict) -> None:
    """Write the pieces and the report (JSON-able) as one NPZ file (format in the module docstring)."""
    entries = [
        {
            "name": p.name, "layer": p.layer, "material": p.material, "flat": p.flat,
            "flat_depth_mm": p.flat_depth_mm, "pitch_mm": list(p.surface.pitch_mm), "origin_mm": list(p.origin_mm),
        }
        for p in pieces
    ]
    header = json.dumps({"pieces": entries, "report": report}, allow_nan=False)
    arrays = {f"surface_{k}": p.surface.nodes for k, p in enumerate(pieces)}
    with io.atomic_path(path) as temporary, open(temporary, "wb") as stream:
        np.savez_compressed(stream, header=np.array(header), **arrays)


def load_pieces(path) -> tuple[list[Piece], dict]:
    """Read a file of :func:`save_pieces`: (pieces, report); InputError naming the file if it is not one."""
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            surfaces = {key: np.asarray(data[key]) for key in data.files if key != "header"}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
        raise io.InputError(f"{path}: not a pieces file ({error})") from error
    if not isinstance(header, dict) or set(header) != {"pieces", "report"} or not isinstance(header["pieces"], list):
        raise io.InputError(f"{path}: header must be an object with 'pieces' (a list) and 'report'")
    if not isinstance(header["report"], dict):
        raise io.InputError(f"{path}: header 'report' must be an object")
    expected = [f"surface_{k}" for k in range(len(header["pieces"]))]
    if set(surfaces) != set(expected):
        raise io.InputError(f"{path}: arrays {sorted(surfaces)}: expected {expected}")
    pieces = []
    for k, entry in enumerate(header["pieces"]):
        if not isinstance(entry, dict):
            raise io.InputError(f"{path}: pieces[{k}] must be an object with the keys {list(_PIECE_KEYS)}")
        missing, unknown = [key for key in _PIECE_KEYS if key not in entry], sorted(set(entry) - set(_PIECE_KEYS))
        if missing or unknown:
            raise io.InputError(f"{path}: pieces[{k}]: missing key(s) {missing}, unknown key(s) {unknown}; "
                                f"expected the keys {list(_PIECE_KEYS)}")
        nodes = surfaces[f"surface_{k}"]
        if nodes.dtype.kind not in "fiu":
            raise io.InputError(f"{path}: surface_{k} of type {nodes.dtype}: expected numbers (mm)")
        try:
            surface = Heightfield(nodes.astype(float), tuple(float(p) for p in entry["pitch_mm"]))
            pieces.append(
                Piece(str(entry["name"]), int(entry["layer"]), str(entry["material"]), entry["flat"],
                      float(entry["flat_depth_mm"]), surface, entry["origin_mm"])
            )
        except (TypeError, ValueError) as error:
            raise io.InputError(f"{path}: pieces[{k}]: {error}") from error
    return pieces, header["report"]


def split_volume(volume: LayeredVolume, min_layer_mm: float, settings: SplitSettings):
    """The ``split`` stage: boundaries made cuttable, layers split, stocks checked against the machine.

    Returns (pieces, volume_as_made, report); the report holds the boundary
    report of :func:`sssfab.fab.boundaries.make_feasible` and one entry per piece.
    """
    surfaces, as_made, report = make_feasible(
        volume, settings.finishing_tool, settings.max_boundary_shift_mm, settings.boundary_tolerance_mm, min_layer_mm
    )
    pieces = split_layers(as_made, surfaces, settings.min_piece_mm)
    stocks = check_envelope(pieces, settings)
    report["pieces"] = [
        {
            "name": piece.name,
            "layer": piece.layer,
            "material": piece.material,
            "flat": piece.flat,
            "origin_mm": list(piece.origin_mm),
            "stock_mm": [*stock.size_mm, stock.top_mm],
            "stock_tolerance_mm": stock.tolerance_mm,
            "min_thickness_mm": float(piece.thickness().nodes.min()),
            "volume_mm3": piece.volume_mm3(),
        }
        for piece, stock in zip(pieces, stocks)
    ]
    log.info("split into %d pieces: %s", len(pieces), ", ".join(piece.name for piece in pieces))
    return pieces, as_made, report
