"""Layers split into pieces that a mill can make, each with one flat side (paper Sec. 5).

A milled layer is one block of one material between two boundary surfaces
(:mod:`sssfab.fab.boundaries`, depths in mm). A layer with a flat side is one
:class:`~sssfab.fab.heightfield.Piece`; a layer shaped on both sides is cut by
a plane into an upper piece (its shaped top, a flat bottom) and a lower piece
(a flat top, its shaped bottom), glued flat to flat. Neighbouring pieces hold
the very same surfaces, so the pieces partition the block exactly.

Piece files are NPZ: a JSON ``header`` ({"pieces": [{name, layer, material,
flat, flat_depth_mm, pitch_mm}, ...], "report": {...}}) and the node depths
of piece k's shaped side as ``surface_k``.
"""

from __future__ import annotations

import json
import logging
import zipfile

import numpy as np

from .. import io
from ..volume import LayeredVolume
from .boundaries import make_feasible
from .heightfield import Heightfield, Piece
from .machining import Stock
from .tools import tool_table

log = logging.getLogger(__name__)

_PIECE_KEYS = ("name", "layer", "material", "flat", "flat_depth_mm", "pitch_mm")


def _is_flat(surface: Heightfield) -> bool:
    return bool(np.all(surface.nodes == surface.nodes.flat[0]))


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


def split_layers(volume_as_made: LayeredVolume, surfaces: list[Heightfield], min_piece_mm: float) -> list[Piece]:
    """The pieces of every present layer, top first (see the module docstring).

    surfaces: the N_l + 1 boundary surfaces whose square means are the
    volume's boundary depths (:func:`sssfab.fab.boundaries.make_feasible`). A
    layer with a flat bottom is one piece with ``flat="bottom"`` (a slab if its
    top is flat too), one with only a flat top one piece with ``flat="top"``;
    a layer shaped on both sides is cut at the depth c that makes the thinner
    of its two pieces thickest. Raises ValueError naming the layer for a layer
    absent in some columns or of several materials, or a piece thinner than
    ``min_piece_mm`` (mm) anywhere.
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
        if _is_flat(bottom):
            piece = Piece(name, layer, material, "bottom", float(bottom.nodes.flat[0]), top)
            pieces.append(_checked(piece, min_piece_mm))
        elif _is_flat(top):
            piece = Piece(name, layer, material, "top", float(top.nodes.flat[0]), bottom)
            pieces.append(_checked(piece, min_piece_mm))
        else:
            # Upper piece c - top >= c - max(top), lower bottom - c >= min(bottom) - c: equal at the mid-plane.
            deepest_top, shallowest_bottom = float(top.nodes.max()), float(bottom.nodes.min())
            gap = shallowest_bottom - deepest_top
            if gap < 2.0 * min_piece_mm - 1e-9:
                raise ValueError(
                    f"layer {layer}: both its sides are shaped, and two pieces of at least min_piece_mm = "
                    f"{min_piece_mm} mm need {2.0 * min_piece_mm} mm between the deepest point of its top "
                    f"({deepest_top:.4f} mm) and the shallowest of its bottom ({shallowest_bottom:.4f} mm); "
                    f"it has {gap:.4f} mm"
                )
            cut = 0.5 * (deepest_top + shallowest_bottom)
            pieces.append(Piece(f"{name}-upper", layer, material, "bottom", cut, top))
            pieces.append(Piece(f"{name}-lower", layer, material, "top", cut, bottom))
    return pieces


def stock_size_mm(piece: Piece, allowance_mm: float) -> tuple[float, float, float]:
    """The raw block (x, y, z in mm) a piece is milled from (:meth:`sssfab.fab.machining.Stock.for_piece`)."""
    stock = Stock.for_piece(piece, allowance_mm)
    return (*stock.size_mm, stock.top_mm)


def check_envelope(pieces: list[Piece], allowance_mm: float, envelope_mm) -> None:
    """Raise ValueError naming the first piece whose stock does not fit the machine's travel (x, y, z in mm)."""
    envelope = tuple(float(e) for e in envelope_mm)
    if len(envelope) != 3:
        raise ValueError(f"envelope_mm must be three lengths (x, y, z in mm), got {envelope_mm}")
    for piece in pieces:
        stock = stock_size_mm(piece, allowance_mm)
        if any(s > e for s, e in zip(stock, envelope)):
            raise ValueError(
                f"piece {piece.name}: its stock of {stock[0]:.1f} x {stock[1]:.1f} x {stock[2]:.1f} mm does not fit "
                f"the machine's travel of {envelope[0]:.1f} x {envelope[1]:.1f} x {envelope[2]:.1f} mm"
            )


def save_pieces(path, pieces: list[Piece], report: dict) -> None:
    """Write the pieces and the report (JSON-able) as one NPZ file (format in the module docstring)."""
    entries = [
        {
            "name": p.name, "layer": p.layer, "material": p.material, "flat": p.flat,
            "flat_depth_mm": p.flat_depth_mm, "pitch_mm": list(p.surface.pitch_mm),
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
        if not isinstance(entry, dict) or set(entry) != set(_PIECE_KEYS):
            raise io.InputError(f"{path}: pieces[{k}] must be an object with the keys {list(_PIECE_KEYS)}")
        nodes = surfaces[f"surface_{k}"]
        if nodes.dtype.kind not in "fiu":
            raise io.InputError(f"{path}: surface_{k} of type {nodes.dtype}: expected numbers (mm)")
        try:
            surface = Heightfield(nodes.astype(float), tuple(float(p) for p in entry["pitch_mm"]))
            pieces.append(
                Piece(str(entry["name"]), int(entry["layer"]), str(entry["material"]), entry["flat"],
                      float(entry["flat_depth_mm"]), surface)
            )
        except (TypeError, ValueError) as error:
            raise io.InputError(f"{path}: pieces[{k}]: {error}") from error
    return pieces, header["report"]


def split_for_mill(volume: LayeredVolume, min_layer_mm: float, mill: dict):
    """The ``split`` stage: boundaries made cuttable, layers split, stocks checked against the machine.

    ``mill``: the ``fabrication.mill`` config section (tools, finishing_tool,
    max_boundary_shift_mm, boundary_tolerance_mm, min_piece_mm,
    stock_allowance_mm, envelope_mm). Returns (pieces, volume_as_made, report);
    the report holds the boundary report of
    :func:`sssfab.fab.boundaries.make_feasible` and one entry per piece.
    """
    finisher = tool_table(mill["tools"])[mill["finishing_tool"]]
    surfaces, as_made, report = make_feasible(
        volume, finisher, mill["max_boundary_shift_mm"], mill["boundary_tolerance_mm"], min_layer_mm
    )
    pieces = split_layers(as_made, surfaces, mill["min_piece_mm"])
    check_envelope(pieces, mill["stock_allowance_mm"], mill["envelope_mm"])
    report["pieces"] = [
        {
            "name": piece.name,
            "layer": piece.layer,
            "material": piece.material,
            "flat": piece.flat,
            "stock_mm": list(stock_size_mm(piece, mill["stock_allowance_mm"])),
            "min_thickness_mm": float(piece.thickness().nodes.min()),
            "volume_mm3": piece.volume_mm3(),
        }
        for piece in pieces
    ]
    log.info("split into %d pieces: %s", len(pieces), ", ".join(piece.name for piece in pieces))
    return pieces, as_made, report
