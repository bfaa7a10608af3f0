"""The manifest of a job: what is made, from which stock, with which tools and programs, how it goes together.

A manifest is JSON, checked against its JSON Schema
(``workflow/schemas/manifest.schema.yaml``) and :func:`validate_manifest`.
Frames as in :mod:`sssfab.fab.heightfield`: a piece's files are in its
machine frame; the manifest's ``to_stack`` (4 x 4, row-major) maps them to
the stack frame (x, y, Z = -depth), where the block spans
[0, X] x [0, Y] x [-T, 0] (mm), and its ``origin_mm`` is the stack-frame
corner (x, y) of the piece's footprint, which lies inside the block's (a
layer tiled laterally has pieces smaller than the block). Pieces are glued
bottom piece first with UV-sensitive glass glue (paper Sec. 5).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import jsonschema
import numpy as np
import yaml

from ..volume import Hardware
from .heightfield import Piece
from .tools import Tool

FORMAT = "sssfab-job/1"
SCHEMA_PATH = Path(__file__).resolve().parents[3] / "schemas" / "manifest.schema.yaml"


@lru_cache(maxsize=1)
def manifest_schema() -> dict:
    """The manifest's JSON Schema (draft 2020-12)."""
    return yaml.safe_load(SCHEMA_PATH.read_text())


def _json_path(path) -> str:
    return "$" + "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in path)


def _schema_message(error: jsonschema.ValidationError) -> str:
    """The error's message, shortened (it quotes the failing value); a forbidden key's description."""
    if error.validator == "not" and "description" in error.schema:
        return error.schema["description"]
    return error.message if len(error.message) <= 200 else error.message[:197] + "..."


def validate_manifest(manifest: dict) -> None:
    """Raise ValueError naming the field if ``manifest`` breaks the schema or refers to what it lacks.

    Beyond the schema: the machine's kind is the job's, names are unique, the
    assembly order lists every piece once, pieces use tools of the table and
    materials of the list, no file is named twice, the block's volume is the
    product of its size and every ``to_stack`` is a rigid motion (a rotation,
    not a mirror, and a translation).
    """
    validator = jsonschema.Draft202012Validator(manifest_schema())
    errors = sorted(validator.iter_errors(manifest), key=lambda error: list(map(str, error.absolute_path)))
    if errors:
        raise ValueError("manifest: " + "; ".join(f"{_json_path(e.absolute_path)}: {_schema_message(e)}"
                                                  for e in errors))
    problems = []
    if manifest["machine"]["kind"] != manifest["kind"]:
        problems.append(f"$.machine.kind: {manifest['machine']['kind']!r} differs from $.kind {manifest['kind']!r}")
    size = manifest["block"]["size_mm"]
    if not np.isclose(manifest["block"]["volume_mm3"], np.prod(size), rtol=1e-12, atol=0):
        problems.append(f"$.block.volume_mm3: {manifest['block']['volume_mm3']} is not the product of size_mm {size}")
    materials = [m["name"] for m in manifest["materials"]]
    problems += _repeated(materials, "$.materials", "material name")
    pieces = manifest.get("pieces", [])
    names = [piece["name"] for piece in pieces]
    problems += _repeated(names, "$.pieces", "piece name")
    tools = [tool["number"] for tool in manifest.get("tools", [])]
    problems += _repeated(tools, "$.tools", "tool number")
    for index, piece in enumerate(pieces):
        where = f"$.pieces[{index}]"
        if piece["material"] not in materials:
            problems.append(f"{where}.material: {piece['material']!r} is not in $.materials")
        problems += [f"{where}.tools: tool {n} is not in $.tools" for n in piece["tools"] if n not in tools]
        transform = np.array(piece["to_stack"], float)
        rotation = transform[:3, :3]
        if not (np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-12) and np.linalg.det(rotation) > 0):
            problems.append(f"{where}.to_stack: {transform[:3, :3].tolist()} is not a rotation")
    if "assembly_order" in manifest and sorted(manifest["assembly_order"]) != sorted(names):
        problems.append(f"$.assembly_order: {manifest['assembly_order']} must list every piece {names} once")
    printer = manifest.get("printer", {})
    used = [mesh["material"] for mesh in printer.get("meshes", [])] + [printer.get("cap", {}).get("material")]
    problems += [f"$.printer: material {name!r} is not in $.materials" for name in used
                 if name is not None and name not in materials]
    problems += _repeated(manifest_files(manifest), "manifest", "file")
    if problems:
        raise ValueError("manifest: " + "; ".join(problems))


def _repeated(values, where: str, what: str) -> list[str]:
    seen, problems = set(), []
    for value in values:
        if value in seen:
            problems.append(f"{where}: {what} {value!r} appears twice")
        seen.add(value)
    return problems


def manifest_files(manifest: dict) -> list[str]:
    """Every file the manifest names, in the manifest's order."""
    files = [manifest["volume"]] + ([manifest["film"]] if "film" in manifest else [])
    for piece in manifest.get("pieces", []):
        files += [piece["files"][role] for role in ("gcode", "step", "stl")]
    for role in ("assembly_step", "tool_table", "tool_library"):
        if role in manifest:
            files.append(manifest[role])
    printer = manifest.get("printer")
    if printer:
        files += [printer["model_3mf"]] + [mesh["file"] for mesh in printer["meshes"]] + list(printer["slices"])
    return files


#: How a piece is held on the machine: its program machines the whole top and runs the tool past every edge.
WORKHOLDING = ("vacuum table or double-sided tape under the flat side, no clamps: the program machines the whole "
               "top and runs the tool past every edge of the stock")


def _mean_depth(piece: Piece) -> float:
    """Depth (mm) of the piece's mid-surface, averaged over its area."""
    return 0.5 * (piece.flat_depth_mm + piece.surface.mean())


def assembly_order(pieces) -> list[str]:
    """Piece names, bottom piece first: deeper layers first, and within a layer the deeper piece first."""
    return [piece.name for piece in sorted(pieces, key=lambda piece: (-piece.layer, -_mean_depth(piece)))]


def _material_entry(material) -> dict:
    if isinstance(material, str):
        return {"name": material}
    return {"name": material.name, "sigma_a": material.sigma_a.tolist(),
            "sigma_s_prime": material.sigma_s_prime.tolist(), "eta": float(material.eta)}


def _tool_entry(tool: Tool) -> dict:
    return {"number": tool.number, "kind": tool.kind, "diameter_mm": tool.diameter_mm,
            "flute_length_mm": tool.flute_length_mm, "flutes": tool.flutes, "stick_out_mm": tool.stick_out_mm}


def _piece_entry(piece: Piece, block_mm, stock, tools, files) -> dict:
    block_x, block_y, thickness = block_mm
    slack = 1e-9 * max(block_x, block_y)
    origin, extent = np.array(piece.origin_mm), np.array(piece.extent_mm)
    if np.any(origin < -slack) or np.any(origin + extent > np.array([block_x, block_y]) + slack):
        raise ValueError(f"piece {piece.name}: its footprint from {piece.origin_mm} mm over {piece.extent_mm} mm "
                         f"leaves the block's [0, {block_x}] x [0, {block_y}] mm")
    if not 0 <= piece.flat_depth_mm <= thickness:
        raise ValueError(f"piece {piece.name}: flat_depth_mm {piece.flat_depth_mm} outside the block [0, {thickness}]")
    max_height = float(piece.machining_heights().nodes.max())
    stock = [float(v) for v in stock]
    needed = (*piece.extent_mm, max_height)
    if len(stock) != 3 or any(s < n * (1 - 1e-9) for s, n in zip(stock, needed)):
        raise ValueError(f"stock_sizes[{piece.name!r}] = {stock}: expected (x, y, z) mm of at least {needed}")
    if not tools:
        raise ValueError(f"tools[{piece.name!r}]: expected the tools of the piece's program, got none")
    return {
        "name": piece.name, "layer": int(piece.layer), "material": piece.material, "flat": piece.flat,
        "flat_depth_mm": float(piece.flat_depth_mm), "origin_mm": list(piece.origin_mm), "stock_mm": stock,
        "max_height_mm": max_height, "volume_mm3": piece.volume_mm3(), "tools": [tool.number for tool in tools],
        "files": dict(files), "to_stack": piece.to_stack().tolist(),
    }


def build_manifest(kind, hardware: Hardware, block_mm, pieces, stock_sizes, tools, materials, files, config_hash,
                   versions, extra=None) -> dict:
    """The job's manifest (JSON-ready), validated by :func:`validate_manifest`.

    kind: "mill" or "printer" (the hardware's kind); block_mm: the size (x,
    y, z) of the block the job makes, the volume's
    (:attr:`sssfab.volume.LayeredVolume.extent_mm`, at most the machine's
    ``hardware.volume_mm``); pieces: the
    :class:`Piece` objects (none for the printer); stock_sizes: piece name ->
    stock (x, y, z) mm; tools: piece name -> the :class:`Tool` objects its
    program uses, in order; materials: :class:`sssfab.material.Material`
    objects or names; files: the job's file names in the archive by role:
    "volume" (the LayeredVolume NPZ), optionally "film"; for the mill
    "pieces": piece name -> {"gcode", "step", "stl"}, "assembly" (the
    stack's STEP), "tool_table" and "tool_library"; for the printer
    "model_3mf", "meshes" (material name -> mesh file) and "slices" (in print
    order, slice 0 on the build tray); config_hash: the stage's key; versions: package -> version
    ("sssfab" among them); extra: optionally "envelope_mm" (the machine's
    working range); for the mill "programs" (piece name -> {"lines", "minutes",
    "cutting": per tool {"tool", "spindle_rpm", "feed_mm_min", "plunge_mm_min"}}) and "milling" ({"work_offset",
    "coolant", "workholding"}); for the printer "slicing" (the slices' geometry and
    colours, :func:`sssfab.fab.printer.write_slices`) and "cap" ({"material", "thickness_mm"}).
    """
    extra = dict(extra or {})
    unknown = sorted(set(extra) - {"envelope_mm", "cap", "programs", "milling", "slicing"})
    if unknown:
        raise ValueError(f"extra: unknown key(s) {unknown}: expected envelope_mm, cap, programs, milling, slicing")
    if kind != hardware.kind:
        raise ValueError(f"kind {kind!r} differs from hardware.kind {hardware.kind!r}")
    machine = {"name": hardware.name, "kind": hardware.kind, "voxel_mm": list(hardware.voxel_mm),
               "n_layers": hardware.n_layers, "min_layer_mm": hardware.min_layer_mm}
    if "envelope_mm" in extra:
        machine["envelope_mm"] = [float(v) for v in extra["envelope_mm"]]
    size = [float(v) for v in block_mm]
    if any(s > limit * (1 + 1e-9) for s, limit in zip(size, hardware.volume_mm)):
        raise ValueError(f"block_mm {size} exceeds the machine's hardware.volume_mm {list(hardware.volume_mm)}")
    manifest = {
        "format": FORMAT, "kind": kind, "units": "mm", "machine": machine,
        "block": {"size_mm": size, "volume_mm3": float(np.prod(size))},
        "materials": [_material_entry(material) for material in materials],
        "volume": files["volume"],
    }
    if "film" in files:
        manifest["film"] = files["film"]
    if kind == "mill":
        pieces = list(pieces)
        missing = [p.name for p in pieces if p.name not in stock_sizes or p.name not in tools
                   or p.name not in files.get("pieces", {})]
        if missing:
            raise ValueError(f"pieces {missing}: each needs stock_sizes, tools and files['pieces'] entries")
        table = {}
        for name, used in tools.items():
            for tool in used:
                if table.setdefault(tool.number, tool) != tool:
                    raise ValueError(f"tools[{name!r}]: tool {tool.number} differs from another of that number")
        manifest["tools"] = [_tool_entry(table[number]) for number in sorted(table)]
        manifest["pieces"] = [_piece_entry(p, size, stock_sizes[p.name], tools[p.name], files["pieces"][p.name])
                              for p in pieces]
        for entry in manifest["pieces"]:
            if entry["name"] in extra.get("programs", {}):
                entry["program"] = dict(extra["programs"][entry["name"]])
        if "milling" in extra:
            manifest["milling"] = dict(extra["milling"])
        manifest["assembly_order"] = assembly_order(pieces)
        manifest["assembly_step"] = files["assembly"]
        manifest["tool_table"], manifest["tool_library"] = files["tool_table"], files["tool_library"]
    else:
        if list(pieces):
            raise ValueError("a printer job has no pieces: the printer makes the whole block")
        manifest["printer"] = {
            "model_3mf": files["model_3mf"],
            "meshes": [{"material": name, "file": file} for name, file in files["meshes"].items()],
            "slices": list(files["slices"]),
        }
        if "slicing" in extra:
            manifest["printer"]["slicing"] = dict(extra["slicing"])
        if "cap" in extra:
            manifest["printer"]["cap"] = {"material": extra["cap"]["material"],
                                          "thickness_mm": float(extra["cap"]["thickness_mm"])}
    manifest["config_hash"] = config_hash
    manifest["versions"] = dict(versions)
    validate_manifest(manifest)
    return manifest
