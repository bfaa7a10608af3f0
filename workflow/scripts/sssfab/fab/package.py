"""The job archive of one machine job, and the check that its pieces re-assemble into the block.

An archive (zip) holds ``manifest.json`` (what is made, from which stock,
with which tools and programs, how the parts go together; JSON Schema
``workflow/schemas/manifest.schema.yaml``), ``setup.html`` (the machinist's
sheet), the job's files under the relative names the manifest gives, and
``SHA256SUMS`` (``sha256sum -c`` format) over every other member. Members are
written in a fixed order with a fixed timestamp, so the same job gives the
same bytes.

Frames as in :mod:`sssfab.fab.heightfield`: a piece's files are in its
machine frame; the manifest's ``to_stack`` (4 x 4, row-major) maps them to
the stack frame (x, y, Z = -depth), where the block spans
[0, X] x [0, Y] x [-T, 0] (mm), and its ``origin_mm`` is the stack-frame
corner (x, y) of the piece's footprint, which lies inside the block's (a
layer tiled laterally has pieces smaller than the block). Pieces are glued
bottom piece first with UV-sensitive glass glue (paper Sec. 5).

:func:`reassemble` re-builds the block from the archive alone: each piece's
STL placed by its transform must start at its recorded origin and the pieces
must tile the block (volumes add up to the block's, no two pieces overlap,
the union covers the block and its bounds are the block's), and a point
inside each piece must hold the piece's material in the archive's layered
volume. The check is as exact as the STL's coordinates:
ASCII STL as trimesh writes it keeps them in double precision; binary STL
rounds them to single precision (about 1e-7 relative), and then ``rel_tol``
must be raised to match.
"""

from __future__ import annotations

import base64
import hashlib
import html
import io as bytes_io
import itertools
import json
import logging
import re
import zipfile
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import jsonschema
import manifold3d
import numpy as np
import trimesh
import yaml
from matplotlib import cm, colors
from matplotlib.colors import LightSource
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from ..io import InputError, atomic_path
from ..volume import Hardware, LayeredVolume
from .heightfield import Piece
from .tools import Tool

LOG = logging.getLogger(__name__)

FORMAT = "sssfab-job/1"
MANIFEST = "manifest.json"
SETUP_SHEET = "setup.html"
CHECKSUMS = "SHA256SUMS"
RESERVED = (MANIFEST, SETUP_SHEET, CHECKSUMS)
SCHEMA_PATH = Path(__file__).resolve().parents[3] / "schemas" / "manifest.schema.yaml"
ZIP_DATE = (1980, 1, 1, 0, 0, 0)
SAMPLE_COLUMNS = 32
"""At most this many volume columns per axis are probed for a point inside a piece."""
SAMPLE_OFFSET = (0.6180, 0.5772)
"""Where in a column (fractions of the voxel) the probe passes: off the mesh's grid lines and diagonals."""
PICTURE_PX = 240
GLUE_NOTE = (
    "Glue the pieces in the order below with UV-sensitive glass glue (paper Sec. 5): a thin, even film on "
    "the upper face of the part already placed, the next piece laid on it at its place in the stack (its "
    "corner at its origin, measured from the block's corner x = 0, y = 0), pressed out and cured under UV light "
    "before the next piece."
)


def installed_versions(packages) -> dict[str, str]:
    """Package name -> installed version, for the manifest's ``versions``; ValueError if one is missing."""
    versions = {}
    for name in packages:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError as error:
            raise ValueError(f"versions: package {name!r} is not installed") from error
    return versions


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
    if "assembly_step" in manifest:
        files.append(manifest["assembly_step"])
    printer = manifest.get("printer")
    if printer:
        files += [printer["model_3mf"]] + [mesh["file"] for mesh in printer["meshes"]] + list(printer["slices"])
    return files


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
            "flute_length_mm": tool.flute_length_mm}


def _piece_entry(piece: Piece, hardware: Hardware, stock, tools, files) -> dict:
    block_x, block_y, thickness = hardware.volume_mm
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


def build_manifest(kind, hardware: Hardware, pieces, stock_sizes, tools, materials, files, config_hash,
                   versions, extra=None) -> dict:
    """The job's manifest (JSON-ready), validated by :func:`validate_manifest`.

    kind: "mill" or "printer" (the hardware's kind); pieces: the
    :class:`Piece` objects (none for the printer); stock_sizes: piece name ->
    stock (x, y, z) mm; tools: piece name -> the :class:`Tool` objects its
    program uses, in order; materials: :class:`sssfab.materials.Material`
    objects or names; files: the job's file names in the archive by role:
    "volume" (the LayeredVolume NPZ), optionally "film"; for the mill
    "pieces": piece name -> {"gcode", "step", "stl"} and "assembly" (the
    stack's STEP); for the printer
    "model_3mf", "meshes" (material name -> mesh file) and "slices" (top slice
    first); config_hash: the stage's key; versions: package -> version
    ("sssfab" among them); extra: optionally "envelope_mm" (the machine's
    working range) and, for the printer, "cap" ({"material", "thickness_mm"}).
    """
    extra = dict(extra or {})
    unknown = sorted(set(extra) - {"envelope_mm", "cap"})
    if unknown:
        raise ValueError(f"extra: unknown key(s) {unknown}: expected envelope_mm, cap")
    if kind != hardware.kind:
        raise ValueError(f"kind {kind!r} differs from hardware.kind {hardware.kind!r}")
    machine = {"name": hardware.name, "kind": hardware.kind, "voxel_mm": list(hardware.voxel_mm),
               "n_layers": hardware.n_layers, "min_layer_mm": hardware.min_layer_mm}
    if "envelope_mm" in extra:
        machine["envelope_mm"] = [float(v) for v in extra["envelope_mm"]]
    size = [float(v) for v in hardware.volume_mm]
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
        manifest["pieces"] = [_piece_entry(p, hardware, stock_sizes[p.name], tools[p.name], files["pieces"][p.name])
                              for p in pieces]
        manifest["assembly_order"] = assembly_order(pieces)
        manifest["assembly_step"] = files["assembly"]
    else:
        if list(pieces):
            raise ValueError("a printer job has no pieces: the printer makes the whole block")
        manifest["printer"] = {
            "model_3mf": files["model_3mf"],
            "meshes": [{"material": name, "file": file} for name, file in files["meshes"].items()],
            "slices": list(files["slices"]),
        }
        if "cap" in extra:
            manifest["printer"]["cap"] = {"material": extra["cap"]["material"],
                                          "thickness_mm": float(extra["cap"]["thickness_mm"])}
    manifest["config_hash"] = config_hash
    manifest["versions"] = dict(versions)
    validate_manifest(manifest)
    return manifest


def _png_data_uri(figure: Figure) -> str:
    buffer = bytes_io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _piece_picture(piece: Piece) -> str:
    """Shaded view of the piece's machining heights (machine frame), with a height scale (mm)."""
    heights = piece.machining_heights()
    (ex, ey), (_, nx) = heights.extent_mm, heights.cells
    columns = min(PICTURE_PX, 8 * nx + 1)
    rows = max(2, int(round(columns * ey / ex)))
    x, y = np.meshgrid(np.linspace(0.0, ex, columns), np.linspace(0.0, ey, rows))
    z = heights.at(x, y)
    low, high = float(z.min()), float(z.max())
    norm = colors.Normalize(low, high if high > low else low + 1.0)
    shaded = LightSource(azdeg=315, altdeg=45).shade(z, cmap=cm.viridis, norm=norm, blend_mode="soft",
                                                      dx=ex / (columns - 1), dy=ey / (rows - 1))
    figure = Figure(figsize=(4.5, 4.5 * ey / ex + 0.8))
    axes = figure.add_subplot()
    axes.imshow(shaded, origin="lower", extent=(0, ex, 0, ey), interpolation="bilinear")
    figure.colorbar(cm.ScalarMappable(norm=norm, cmap=cm.viridis), ax=axes, label="height above the table (mm)")
    axes.set(xlabel="x (mm)", ylabel="y (mm)", title=f"{piece.name} ({piece.material}) as milled")
    return _png_data_uri(figure)


def _stack_picture(manifest: dict, pieces: dict, colours: dict) -> str:
    """Section of the stack at y = Y / 2 through the pieces whose footprint it crosses: assembled and exploded."""
    size_x, size_y, thickness = manifest["block"]["size_mm"]
    section_y = 0.5 * size_y
    x = np.linspace(0.0, size_x, 8 * PICTURE_PX + 1)
    figure = Figure(figsize=(9, 3.8), layout="constrained")
    assembled, exploded = figure.subplots(1, 2, sharey=False)
    gap = 0.3 * thickness
    label_heights, labels = [], []
    for step, name in enumerate(manifest["assembly_order"]):
        piece = pieces[name]
        (origin_x, origin_y), (extent_x, extent_y) = piece.origin_mm, piece.extent_mm
        if not origin_y <= section_y < origin_y + extent_y:
            continue
        inner = x[(x > origin_x) & (x < origin_x + extent_x)]
        along = np.concatenate([[origin_x], inner, [origin_x + extent_x]])
        surface = piece.surface.at(along - origin_x, np.full_like(along, section_y - origin_y))
        top, bottom = -np.minimum(surface, piece.flat_depth_mm), -np.maximum(surface, piece.flat_depth_mm)
        style = {"facecolor": colours[piece.material], "edgecolor": "black", "linewidth": 0.4}
        assembled.fill_between(along, bottom, top, **style)
        lift = len(labels) * gap
        exploded.fill_between(along, bottom + lift, top + lift, **style)
        label_heights.append(0.5 * float(np.mean(top + bottom)) + lift)
        labels.append(f"{step + 1}. {name}")
    assembled.set(xlabel="x (mm)", ylabel="Z = -depth (mm)", title=f"section at y = {section_y:g} mm",
                  xlim=(0, size_x), ylim=(-thickness, 0))
    exploded.set(xlabel="x (mm)", title="exploded, glued bottom first", xlim=(0, size_x), yticks=label_heights,
                 yticklabels=labels)
    exploded.yaxis.tick_right()
    _material_legend(figure, {piece.material for piece in pieces.values()}, colours)
    return _png_data_uri(figure)


def _volume_picture(manifest: dict, volume: LayeredVolume, colours: dict) -> str:
    """Section of the layered volume at its middle row, coloured by material; the printer's cap above it."""
    size_x, _, thickness = manifest["block"]["size_mm"]
    ny, _, _ = volume.materials.shape
    row = ny // 2
    depths = (np.arange(PICTURE_PX) + 0.5) * thickness / PICTURE_PX
    boundaries = volume.boundaries[row]  # [Nx, N_l + 1]
    layer = np.array([np.searchsorted(b, depths, side="right") - 1 for b in boundaries]).T  # [depth, Nx]
    layer = np.clip(layer, 0, volume.materials.shape[2] - 1)
    index = np.take_along_axis(volume.materials[row].T, layer, axis=0)
    palette = np.array([colours[name] for name in volume.material_names] + [(1.0, 1.0, 1.0)])
    cap = manifest["printer"].get("cap")
    top = cap["thickness_mm"] if cap else 0.0
    figure = Figure(figsize=(7, 3.3), layout="constrained")
    axes = figure.add_subplot()
    axes.imshow(palette[index], extent=(0, size_x, -thickness, 0), aspect="auto", interpolation="nearest")
    if cap:
        axes.fill_between([0, size_x], 0, top, facecolor=colours[cap["material"]], hatch="//", edgecolor="black")
        axes.text(0.5 * size_x, 0.5 * top, "cap: removed after printing", ha="center", va="center", fontsize=8)
    axes.set(xlabel="x (mm)", ylabel="Z = -depth (mm)", ylim=(-thickness, top),
             title=f"section at row {row} (y = {(row + 0.5) * volume.voxel_mm[1]:g} mm)")
    _material_legend(figure, set(volume.material_names), colours)
    return _png_data_uri(figure)


def _material_legend(figure: Figure, names, colours: dict) -> None:
    handles = [Patch(facecolor=colours[name], edgecolor="black", label=name) for name in sorted(names)]
    figure.legend(handles=handles, loc="outside lower center", ncol=len(handles))


def _table(rows) -> str:
    cells = "".join(f"<tr><th>{html.escape(str(key))}</th><td>{value}</td></tr>" for key, value in rows)
    return f"<table>{cells}</table>"


def _material_cell(material: dict, colours: dict) -> str:
    """A colour swatch and, where known, the optics of a manifest material."""
    cell = f'<span style="background:{colors.to_hex(colours[material["name"]])};padding:0 1em"></span>'
    for key, label in (("sigma_a", "sigma_a"), ("sigma_s_prime", "sigma_s'")):
        if key in material:
            cell += f" {label} = {', '.join(f'{v:.4g}' for v in material[key])} mm^-1 (R, G, B);"
    return cell


def _mm(values) -> str:
    return " x ".join(f"{v:g}" for v in values) + " mm"


def _placing(piece: dict) -> tuple[str, str]:
    """(how it is milled, how it goes into the stack) for a manifest piece."""
    milled = (f"flat side down on the table (Z = 0 at the table face), shaped side up to "
              f"{piece['max_height_mm']:.3f} mm; the piece's corner x = 0, y = 0 at the program's origin")
    origin_x, origin_y = piece["origin_mm"]
    if piece["flat"] == "bottom":
        return milled, (f"as milled: shaped side up, the milled x = 0, y = 0 corner at x = {origin_x:g}, "
                        f"y = {origin_y:g} mm from the block's corner")
    return milled, (f"turned over about the x axis: flat side up, shaped side down; the milled edge y = 0 "
                    f"goes to y = {piece['to_stack'][1][3]:g} mm, the milled edge x = 0 to x = {origin_x:g} mm")


def write_setup_sheet(path, manifest: dict, pieces, colours: dict, volume: LayeredVolume | None = None) -> None:
    """Write the machinist's HTML sheet (pictures embedded as PNG) for a validated manifest.

    pieces: the manifest's :class:`Piece` objects (a mill job); colours:
    material name -> RGB in [0, 1] (:func:`sssfab.fab.colours.material_colours`);
    volume: the layered volume, whose section is the printer job's picture.
    """
    validate_manifest(manifest)
    pieces = {piece.name: piece for piece in pieces}
    expected = [piece["name"] for piece in manifest.get("pieces", [])]
    if sorted(pieces) != sorted(expected):
        raise ValueError(f"pieces {sorted(pieces)}: expected the manifest's pieces {sorted(expected)}")
    missing = sorted({m["name"] for m in manifest["materials"]} - set(colours))
    if missing:
        raise ValueError(f"colours: no colour for material(s) {missing}")
    machine, block = manifest["machine"], manifest["block"]
    body = [f"<h1>{html.escape(manifest['kind'])} job on {html.escape(machine['name'])}</h1>", _table([
        ("block", _mm(block["size_mm"]) + f" ({block['volume_mm3']:g} mm^3)"),
        ("stage key", html.escape(manifest["config_hash"])),
        ("layered volume", html.escape(manifest["volume"])),
        ("colour film", html.escape(manifest.get("film", "none"))),
        ("versions", html.escape(", ".join(f"{k} {v}" for k, v in sorted(manifest["versions"].items())))),
    ])]
    body.append("<h2>Materials</h2>" + _table([(m["name"], _material_cell(m, colours)) for m in manifest["materials"]]))
    if manifest["kind"] == "mill":
        body += _mill_sections(manifest, pieces, colours)
    else:
        body += _printer_sections(manifest, colours, volume)
    page = ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>setup sheet</title><style>"
            "body{font-family:sans-serif;max-width:60em;margin:auto} table{border-collapse:collapse;margin:1em 0}"
            "th,td{border:1px solid #999;padding:0.2em 0.6em;text-align:left;vertical-align:top}</style></head>"
            "<body>\n" + "\n".join(body) + "\n</body></html>\n")
    with atomic_path(path) as temporary:
        temporary.write_text(page, encoding="utf-8")


def _mill_sections(manifest: dict, pieces: dict, colours: dict) -> list[str]:
    tools = {tool["number"]: tool for tool in manifest["tools"]}
    describe = lambda n: f"T{n}: {tools[n]['kind']} {tools[n]['diameter_mm']:g} mm"
    sections = ["<h2>Tools</h2>" + _table([(f"T{n}", f"{t['kind']} end mill, diameter {t['diameter_mm']:g} mm, "
                                                     f"flute length {t['flute_length_mm']:g} mm")
                                           for n, t in tools.items()])]
    entries = {piece["name"]: piece for piece in manifest["pieces"]}
    for step, name in enumerate(manifest["assembly_order"], start=1):
        piece = entries[name]
        milled, placed = _placing(piece)
        origin_x, origin_y = piece["origin_mm"]
        footprint = (f"{_mm(pieces[name].extent_mm)} from x = {origin_x:g}, y = {origin_y:g} mm "
                     "(its place in the stack)")
        sections.append(f"<h2>Piece {step}: {html.escape(name)}</h2>" + _table([
            ("material", html.escape(piece["material"])), ("layer", piece["layer"]),
            ("footprint", footprint), ("stock", _mm(piece["stock_mm"])),
            ("program", html.escape(piece["files"]["gcode"])),
            ("tools", ", ".join(describe(n) for n in piece["tools"])),
            ("flat side", piece["flat"]), ("milling", milled), ("placing", placed),
            ("solid", f"{html.escape(piece['files']['step'])}, {html.escape(piece['files']['stl'])}"),
        ]) + f'<img alt="piece {html.escape(name)}" src="{_piece_picture(pieces[name])}">')
    order = "".join(f"<li>{html.escape(name)}</li>" for name in manifest["assembly_order"])
    sections.append(f"<h2>Assembly</h2><p>{html.escape(GLUE_NOTE)}</p><ol>{order}</ol>"
                    f'<img alt="stack" src="{_stack_picture(manifest, pieces, colours)}">')
    return sections


def _printer_sections(manifest: dict, colours: dict, volume: LayeredVolume | None) -> list[str]:
    if volume is None:
        raise ValueError("volume: a printer job's sheet shows a section of the layered volume; got none")
    printer = manifest["printer"]
    sections = ["<h2>Files</h2>" + _table(
        [("3MF", html.escape(printer["model_3mf"]))]
        + [(f"mesh of {m['material']}", html.escape(m["file"])) for m in printer["meshes"]]
        + [("slices", f"{len(printer['slices'])} images, top slice first: {html.escape(printer['slices'][0])} ...")]
    )]
    cap = printer.get("cap")
    if cap:
        sections.append(f"<h2>Cap</h2><p>The top {cap['thickness_mm']:g} mm of {html.escape(cap['material'])} is a "
                        "cap added for printing only (the support material cannot be the top layer of a print, "
                        "paper Sec. 5): remove it after printing, down to the block's top face, before the colour "
                        "film is applied.</p>")
    sections.append(f'<h2>Stack</h2><img alt="stack" src="{_volume_picture(manifest, volume, colours)}">')
    return sections


def _zip_info(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = 0o644 << 16
    return info


def write_package(path, manifest: dict, files, setup_sheet) -> None:
    """Write the job archive (zip): manifest.json, setup.html, the files, SHA256SUMS.

    files: archive name -> local path, exactly the files the manifest names;
    setup_sheet: the path of the sheet written by :func:`write_setup_sheet`.
    """
    validate_manifest(manifest)
    files = {name: Path(local) for name, local in files.items()}
    named = manifest_files(manifest)
    if sorted(files) != sorted(named):
        extra, missing = sorted(set(files) - set(named)), sorted(set(named) - set(files))
        raise ValueError(f"files: not named in the manifest {extra}, named but not given {missing}")
    members = [(MANIFEST, (json.dumps(manifest, indent=2, allow_nan=False) + "\n").encode()),
               (SETUP_SHEET, Path(setup_sheet).read_bytes())]
    members += [(name, files[name].read_bytes()) for name in sorted(files)]
    sums = "".join(f"{hashlib.sha256(data).hexdigest()}  {name}\n" for name, data in members)
    with atomic_path(path) as temporary, zipfile.ZipFile(temporary, "w") as archive:
        for name, data in members + [(CHECKSUMS, sums.encode())]:
            archive.writestr(_zip_info(name), data)


def _read_member(archive: zipfile.ZipFile, name: str, path) -> bytes:
    try:
        return archive.read(name)
    except KeyError as error:
        raise InputError(f"{path}: member {name}: missing from the archive") from error
    except (zipfile.BadZipFile, OSError) as error:
        raise InputError(f"{path}: member {name}: unreadable ({error})") from error


def _open_archive(path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as error:
        raise InputError(f"{path}: not a readable zip archive ({error})") from error


def verify_package(path) -> dict:
    """Check a job archive's checksums, manifest and members; return the manifest.

    Raises :class:`InputError` naming the member that fails: a checksum that
    differs, a member without a checksum or a checksum without a member, an
    invalid manifest, a file the manifest names that is missing, a member it
    does not name.
    """
    with _open_archive(path) as archive:
        names = archive.namelist()
        if len(set(names)) != len(names):
            raise InputError(f"{path}: a member name appears twice: {sorted(names)}")
        if CHECKSUMS not in names:
            raise InputError(f"{path}: member {CHECKSUMS}: missing; expected sha256 sums of every other member")
        listed = {}
        for number, line in enumerate(_read_member(archive, CHECKSUMS, path).decode().splitlines(), start=1):
            match = re.fullmatch(r"([0-9a-f]{64}) [ *](.+)", line)
            if not match:
                raise InputError(f"{path}: member {CHECKSUMS}: line {number} {line!r}: expected '<sha256>  <name>'")
            listed[match.group(2)] = match.group(1)
        for name in names:
            if name != CHECKSUMS and name not in listed:
                raise InputError(f"{path}: member {name}: no checksum in {CHECKSUMS}")
        for name, expected in listed.items():
            actual = hashlib.sha256(_read_member(archive, name, path)).hexdigest()
            if actual != expected:
                raise InputError(f"{path}: member {name}: sha256 {actual} differs from {CHECKSUMS} ({expected})")
        try:
            manifest = json.loads(_read_member(archive, MANIFEST, path))
            validate_manifest(manifest)
        except ValueError as error:  # JSON and schema errors alike
            raise InputError(f"{path}: member {MANIFEST}: {error}") from error
    named = set(manifest_files(manifest)) | set(RESERVED)
    missing, stray = sorted(named - set(names)), sorted(set(names) - named)
    if missing:
        raise InputError(f"{path}: member {missing[0]}: named in {MANIFEST} but missing from the archive")
    if stray:
        raise InputError(f"{path}: member {stray[0]}: not named in {MANIFEST}")
    return manifest


@dataclass
class PieceCheck:
    """One piece as re-assembled: its STL's volume (mm^3), the recorded one, and the material at a point inside."""

    name: str
    material: str
    volume_mm3: float
    recorded_volume_mm3: float
    sample_point: list[float] | None
    material_at_sample: str | None


@dataclass
class ReassemblyReport:
    """The pieces of a mill job placed in the stack frame and compared with the block (mm, mm^3).

    overlap_mm3: the pieces' volumes less their union's, their total overlap
    (no pair shares more); overlapping_pairs_mm3: "a & b" -> the volume two
    pieces share, for the pairs that overlap (measured only when the total
    overlap is over tolerance); uncovered_volume_mm3: the block less the union.
    """

    package: str
    rel_tol: float
    block_mm: list[float]
    block_volume_mm3: float
    pieces_volume_mm3: float
    union_volume_mm3: float
    overlap_mm3: float
    overlapping_pairs_mm3: dict[str, float]
    uncovered_volume_mm3: float
    union_bounds: list[float]
    pieces: list[PieceCheck]
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict:
        return {"ok": self.ok, **asdict(self)}


def _piece_solid(data: bytes, file_type: str, transform: np.ndarray, where: str) -> manifold3d.Manifold:
    try:
        mesh = trimesh.load_mesh(bytes_io.BytesIO(data), file_type=file_type)
    except Exception as error:  # trimesh raises many kinds on a broken file
        raise InputError(f"{where}: not a readable {file_type} mesh ({error})") from error
    vertices = mesh.vertices @ transform[:3, :3].T + transform[:3, 3]
    solid = manifold3d.Manifold(manifold3d.Mesh64(np.ascontiguousarray(vertices, dtype=np.float64),
                                                  np.ascontiguousarray(mesh.faces, dtype=np.uint64)))
    if solid.status() != manifold3d.Error.NoError or solid.is_empty():
        raise InputError(f"{where}: not a closed, oriented mesh ({solid.status()})")
    return solid


def _sampled(low_mm: float, high_mm: float, voxel_mm: float, offset: float, count: int) -> np.ndarray:
    """At most SAMPLE_COLUMNS indices of the columns in [0, count) whose probe line lies in [low, high] (mm)."""
    first = max(0, int(np.ceil(low_mm / voxel_mm - offset)))
    last = min(count - 1, int(np.floor(high_mm / voxel_mm - offset)))
    if last < first:
        return np.zeros(0, int)
    return np.unique(np.linspace(first, last, min(last - first + 1, SAMPLE_COLUMNS)).round().astype(int))


def _inside_point(solid: manifold3d.Manifold, volume: LayeredVolume, thickness: float):
    """(point, (row, column)) in the middle of the solid's thickest vertical run, or None.

    Probed in at most SAMPLE_COLUMNS x SAMPLE_COLUMNS volume columns within the solid's footprint.
    """
    ny, nx, _ = volume.materials.shape
    vx, vy, _ = volume.voxel_mm
    x_min, y_min, _, x_max, y_max, _ = solid.bounding_box()
    rows = _sampled(y_min, y_max, vy, SAMPLE_OFFSET[1], ny)
    columns = _sampled(x_min, x_max, vx, SAMPLE_OFFSET[0], nx)
    best, best_run = None, 0.0
    for j, i in itertools.product(rows, columns):
        x, y = (i + SAMPLE_OFFSET[0]) * vx, (j + SAMPLE_OFFSET[1]) * vy
        hits = solid.ray_cast((x, y, thickness), (x, y, -2.0 * thickness))
        if len(hits) >= 2 and hits[0].position[2] - hits[1].position[2] > best_run:
            best_run = hits[0].position[2] - hits[1].position[2]
            best = ([x, y, 0.5 * (hits[0].position[2] + hits[1].position[2])], (int(j), int(i)))
    return best


def _boxes_meet(a: manifold3d.Manifold, b: manifold3d.Manifold) -> bool:
    """Whether the bounding boxes share interior (else the solids' intersection is empty)."""
    box_a, box_b = np.reshape(a.bounding_box(), (2, 3)), np.reshape(b.bounding_box(), (2, 3))
    return bool(np.all(np.maximum(box_a[0], box_b[0]) < np.minimum(box_a[1], box_b[1])))


def _material_at(volume: LayeredVolume, column, depth: float) -> str | None:
    j, i = column
    layer = int(np.clip(np.searchsorted(volume.boundaries[j, i], depth, side="right") - 1,
                        0, volume.materials.shape[2] - 1))
    index = int(volume.materials[j, i, layer])
    return volume.material_names[index] if index >= 0 else None


def reassemble(package_path, rel_tol: float = 1e-9) -> ReassemblyReport:
    """Re-assemble a mill job's pieces from its archive alone and compare them with the block.

    Volumes are compared within ``rel_tol`` x the block's volume, bounds
    within ``rel_tol`` x its largest size. Failures are listed in the
    report (``ok`` is False); a damaged archive raises :class:`InputError`.
    """
    manifest = verify_package(package_path)
    if manifest["kind"] != "mill":
        raise ValueError(f"{package_path}: a {manifest['kind']} job has no pieces to re-assemble")
    size = np.array(manifest["block"]["size_mm"], float)
    block_volume = float(np.prod(size))
    volume_tol, length_tol = rel_tol * block_volume, rel_tol * float(size.max())
    failures, checks, solids = [], [], {}
    with _open_archive(package_path) as archive:
        where = f"{package_path}: member {manifest['volume']}"
        try:
            volume = LayeredVolume.load(bytes_io.BytesIO(_read_member(archive, manifest["volume"], package_path)))
        except InputError as error:
            raise InputError(f"{where}: {error}") from error
        ny, nx, _ = volume.materials.shape
        extent = np.array([nx * volume.voxel_mm[0], ny * volume.voxel_mm[1], volume.boundaries[..., -1].max()])
        if not np.allclose(extent, size, rtol=rel_tol, atol=0):
            failures.append(f"the layered volume spans {extent.tolist()} mm, the block {size.tolist()} mm")
        for piece in manifest["pieces"]:
            stl = piece["files"]["stl"]
            LOG.info("placing piece %s (%s)", piece["name"], stl)
            solid = _piece_solid(_read_member(archive, stl, package_path), Path(stl).suffix.lstrip("."),
                                 np.array(piece["to_stack"], float), f"{package_path}: member {stl}")
            solids[piece["name"]] = solid
            corner = list(solid.bounding_box()[:2])
            if not np.allclose(corner, piece["origin_mm"], rtol=0, atol=length_tol):
                failures.append(f"piece {piece['name']}: its STL placed by to_stack starts at {corner} mm, "
                                f"the manifest's origin_mm is {piece['origin_mm']} mm")
            sample = _inside_point(solid, volume, float(size[2]))
            found = _material_at(volume, sample[1], -sample[0][2]) if sample else None
            checks.append(PieceCheck(piece["name"], piece["material"], solid.volume(), piece["volume_mm3"],
                                     sample[0] if sample else None, found))
            if abs(solid.volume() - piece["volume_mm3"]) > rel_tol * piece["volume_mm3"]:
                failures.append(f"piece {piece['name']}: its STL holds {solid.volume():.9g} mm^3, the manifest "
                                f"records {piece['volume_mm3']:.9g} mm^3")
            if found != piece["material"]:
                failures.append(f"piece {piece['name']}: the volume holds {found!r} at {checks[-1].sample_point}, "
                                f"the piece is {piece['material']!r}")
    pieces_volume = float(sum(check.volume_mm3 for check in checks))
    if abs(pieces_volume - block_volume) > volume_tol:
        failures.append(f"the pieces hold {pieces_volume:.9g} mm^3, the block {block_volume:.9g} mm^3")
    LOG.info("union of %d pieces", len(solids))
    union = manifold3d.Manifold.batch_boolean(list(solids.values()), manifold3d.OpType.Add)
    # The volumes' sum less the union's is the pieces' total overlap, at least any one pair's:
    # when it is within tolerance no pair overlaps, else each pair is measured to name the culprits.
    overlap = pieces_volume - union.volume()
    overlapping = {}
    if overlap > volume_tol:
        for (a, solid_a), (b, solid_b) in itertools.combinations(solids.items(), 2):
            pair = (solid_a ^ solid_b).volume() if _boxes_meet(solid_a, solid_b) else 0.0
            if pair > volume_tol:
                overlapping[f"{a} & {b}"] = pair
                failures.append(f"pieces {a} and {b} overlap by {pair:.6g} mm^3")
    block = manifold3d.Manifold.cube(tuple(size)).translate((0.0, 0.0, -float(size[2])))
    uncovered = (block - union).volume()
    if uncovered > volume_tol:
        failures.append(f"the pieces leave {uncovered:.6g} mm^3 of the block uncovered")
    bounds = list(union.bounding_box())
    block_bounds = [0.0, 0.0, -float(size[2]), float(size[0]), float(size[1]), 0.0]
    if not np.allclose(bounds, block_bounds, rtol=0, atol=length_tol):
        failures.append(f"the pieces' bounds {bounds} differ from the block's {block_bounds}")
    return ReassemblyReport(str(package_path), rel_tol, size.tolist(), block_volume, pieces_volume,
                            union.volume(), overlap, overlapping, uncovered, bounds, checks, failures)
