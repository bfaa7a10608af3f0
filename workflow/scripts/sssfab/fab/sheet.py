"""The setup sheet of a job (HTML): the machinist's or print operator's page, pictures included.

It is written from the manifest (:mod:`sssfab.fab.manifest`), the mill's
pieces and the layered volume, one self-contained file (images as data URIs).
"""

from __future__ import annotations

import base64
import html
import io as bytes_io

import numpy as np
from matplotlib import cm, colors
from matplotlib.colors import LightSource
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from ..io import atomic_path
from ..volume import LayeredVolume
from .heightfield import Piece
from .manifest import validate_manifest

PICTURE_PX = 240
GLUE_NOTE = (
    "Glue the pieces in the order below with UV-sensitive glass glue (paper Sec. 5): a thin, even film on "
    "the upper face of the part already placed, the next piece laid on it at its place in the stack (its "
    "corner at its origin, measured from the block's corner x = 0, y = 0), pressed out and cured under UV light "
    "before the next piece."
)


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

    def describe(n):
        return f"T{n}: {tools[n]['kind']} {tools[n]['diameter_mm']:g} mm"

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
