"""The setup sheet of a job (HTML): the machinist's or print operator's page, pictures included.

It is written from the manifest (:mod:`sssfab.fab.manifest`), the mill's
pieces and the layered volume, one self-contained file (images as data URIs).
Every material is drawn in its colour (:mod:`sssfab.fab.colours`), with a
legend; plan views have y up (origin at the lower left), as the split's plot.
"""

from __future__ import annotations

import base64
import html
import io as bytes_io
from dataclasses import dataclass

import numpy as np
from matplotlib import cm, colors
from matplotlib.colors import LightSource
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from ..io import atomic_path
from ..render import MIN_COLOUR_SPAN_MM, colour_range, plain_colourbar, thickness_text
from ..volume import LayeredVolume
from .heightfield import Piece
from .manifest import validate_manifest
from .tools import CENTRE_CUTTING_NOTE

PICTURE_PX = 240
#: The least drawn height of a layer in a section, as a share of the block's thickness (thin layers show).
MIN_LAYER_SHARE = 0.12
JOB_TITLES = {"mill": "Milling job", "printer": "Printing job"}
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


@dataclass(frozen=True)
class StretchedDepth:
    """A section's depth axis, piecewise linear between the layers' faces so that thin layers show.

    ``faces_mm``: increasing depths (mm) of the faces, 0 and the block's
    thickness among them; ``drawn``: the drawn depth of each face (drawing units).
    """

    faces_mm: np.ndarray
    drawn: np.ndarray

    @classmethod
    def of(cls, faces_mm, thickness_mm: float) -> "StretchedDepth":
        """Between consecutive faces (depths, mm), drawn as deep as they lie apart but at least
        :data:`MIN_LAYER_SHARE` of ``thickness_mm``."""
        faces = np.unique(np.clip(np.concatenate([[0.0, thickness_mm], np.ravel(faces_mm)]), 0.0, thickness_mm))
        faces = faces[np.concatenate([[True], np.diff(faces) > 1e-6 * thickness_mm])]
        drawn = np.concatenate([[0.0], np.cumsum(np.maximum(np.diff(faces), MIN_LAYER_SHARE * thickness_mm))])
        return cls(faces, drawn)

    def z(self, depth_mm) -> np.ndarray:
        """Drawn Z (down is negative) of depths (mm)."""
        return -np.interp(depth_mm, self.faces_mm, self.drawn)

    def depth_mm(self, z) -> np.ndarray:
        """Depths (mm) at drawn Z."""
        return np.interp(-np.asarray(z), self.drawn, self.faces_mm)

    @property
    def stretched(self) -> bool:
        """Whether some layer is drawn thicker than it is."""
        return not np.allclose(np.diff(self.drawn), np.diff(self.faces_mm))

    def label_faces(self, axes) -> None:
        """Ticks at the faces, labelled with their Z = -depth (mm)."""
        axes.set_yticks(self.z(self.faces_mm), [f"{0.0 - depth:.3g}" for depth in self.faces_mm])
        axes.set_ylabel("Z = -depth (mm) at the layer faces" + (",\nthin layers drawn thicker" if self.stretched else ""))


def _material_legend(figure: Figure, names, colours: dict) -> None:
    handles = [Patch(facecolor=colours[name], edgecolor="black", label=name) for name in sorted(names)]
    figure.legend(handles=handles, loc="outside lower center", ncol=len(handles))


def piece_figure(piece: Piece, colours: dict) -> Figure:
    """Shaded view of the piece's machining heights (machine frame, y up), with a height scale (mm) of at
    least :data:`sssfab.render.MIN_COLOUR_SPAN_MM` and its material's colour in the legend."""
    heights = piece.machining_heights()
    (ex, ey), (_, nx) = heights.extent_mm, heights.cells
    columns = min(PICTURE_PX, 8 * nx + 1)
    rows = max(2, int(round(columns * ey / ex)))
    x, y = np.meshgrid(np.linspace(0.0, ex, columns), np.linspace(0.0, ey, rows))
    z = heights.at(x, y)
    norm = colors.Normalize(*colour_range(z, MIN_COLOUR_SPAN_MM))
    shaded = LightSource(azdeg=315, altdeg=45).shade(z, cmap=cm.viridis, norm=norm, blend_mode="soft",
                                                      dx=ex / (columns - 1), dy=ey / (rows - 1))
    figure = Figure(figsize=(5.2, 3.6 * ey / ex + 1.3), layout="constrained")  # the colourbar as tall as the map
    axes = figure.add_subplot()
    axes.imshow(shaded, origin="lower", extent=(0, ex, 0, ey), interpolation="bilinear")
    plain_colourbar(figure, cm.ScalarMappable(norm=norm, cmap=cm.viridis), axes, "height above the table (mm)", z)
    axes.set(xlabel="x (mm)", ylabel="y (mm)", title=f"{piece.name} ({piece.material}) as milled")
    _material_legend(figure, [piece.material], colours)
    return figure


def stack_figure(manifest: dict, pieces: dict, colours: dict) -> Figure:
    """Section of the stack at y = Y / 2 through the pieces whose footprint it crosses: assembled, and
    exploded (glued bottom first), each piece in its material's colour and numbered by its step, with its
    thickness in the section.

    The depth axis is :class:`StretchedDepth` through the layers' faces (a
    layer from its pieces' highest mean top to their lowest mean bottom), so a
    thin layer shows; ticks give Z (mm) at the layers' faces and, exploded, at
    each piece's faces.
    """
    size_x, size_y, thickness = manifest["block"]["size_mm"]
    section_y = 0.5 * size_y
    x = np.linspace(0.0, size_x, 8 * PICTURE_PX + 1)
    sections = []  # (step, piece, x, top depth, bottom depth), bottom piece first
    for step, name in enumerate(manifest["assembly_order"], start=1):
        piece = pieces[name]
        (origin_x, origin_y), (extent_x, extent_y) = piece.origin_mm, piece.extent_mm
        if not origin_y <= section_y < origin_y + extent_y:
            continue
        inner = x[(x > origin_x) & (x < origin_x + extent_x)]
        along = np.concatenate([[origin_x], inner, [origin_x + extent_x]])
        surface = piece.surface.at(along - origin_x, np.full_like(along, section_y - origin_y))
        sections.append((step, piece, along, np.minimum(surface, piece.flat_depth_mm),
                         np.maximum(surface, piece.flat_depth_mm)))
    layers = sorted({piece.layer for _, piece, *_ in sections})
    faces = [[min(top.mean() for _, piece, _, top, _ in sections if piece.layer == layer),
              max(bottom.mean() for _, piece, *_, bottom in sections if piece.layer == layer)] for layer in layers]
    depth = StretchedDepth.of(faces, thickness)
    figure = Figure(figsize=(10, 4.6), layout="constrained")
    assembled, exploded = figure.subplots(1, 2)
    gap = MIN_LAYER_SHARE * depth.drawn[-1]
    ticks = {}  # drawn Z -> label of the exploded view's face ticks
    for lift_index, (step, piece, along, top, bottom) in enumerate(sections):
        style = {"facecolor": colours[piece.material], "edgecolor": "black", "linewidth": 0.4}
        lift = lift_index * gap
        middle = 0.5 * float(np.mean(depth.z(top) + depth.z(bottom)))
        for axes, shift, text in ((assembled, 0.0, f"piece {step}: {thickness_text(bottom - top)}"),
                                  (exploded, lift, f"{step}. {piece.name}")):
            axes.fill_between(along, depth.z(bottom) + shift, depth.z(top) + shift, **style)
            axes.text(float(np.mean(along)), middle + shift, text, ha="center", va="center", fontsize=8)
        for face in (top, bottom):
            ticks[float(np.mean(depth.z(face))) + lift] = f"{0.0 - float(np.mean(face)):.3g}"
    assembled.set(xlabel="x (mm)", title=f"section at y = {section_y:g} mm: piece, thickness", xlim=(0, size_x),
                  ylim=(-depth.drawn[-1], 0))
    depth.label_faces(assembled)
    span = depth.drawn[-1] + len(sections) * gap
    kept = []
    for z in sorted(ticks):
        if not kept or z - kept[-1] > 0.04 * span:
            kept.append(z)
    exploded.set(xlabel="x (mm)", title="exploded, glued bottom first", xlim=(0, size_x),
                 ylim=(-depth.drawn[-1] - 0.5 * gap, span - depth.drawn[-1]),
                 ylabel="Z of the piece's faces in the stack (mm)")
    exploded.set_yticks(kept, [ticks[z] for z in kept])
    _material_legend(figure, {piece.material for _, piece, *_ in sections}, colours)
    return figure


def volume_figure(manifest: dict, volume: LayeredVolume, colours: dict) -> Figure:
    """Section of the layered volume at its middle row, coloured by material, the printer's cap above it;
    the depth axis is :class:`StretchedDepth` through the row's mean layer faces, so a thin layer shows."""
    size_x, _, thickness = manifest["block"]["size_mm"]
    ny, _, _ = volume.materials.shape
    row = ny // 2
    boundaries = volume.boundaries[row]  # [Nx, N_l + 1]
    depth = StretchedDepth.of(boundaries.mean(axis=0), thickness)
    depths = depth.depth_mm(-(np.arange(PICTURE_PX) + 0.5) * depth.drawn[-1] / PICTURE_PX)
    layer = np.array([np.searchsorted(b, depths, side="right") - 1 for b in boundaries]).T  # [depth, Nx]
    layer = np.clip(layer, 0, volume.materials.shape[2] - 1)
    index = np.take_along_axis(volume.materials[row].T, layer, axis=0)
    palette = np.array([colours[name] for name in volume.material_names] + [(1.0, 1.0, 1.0)])
    cap = manifest["printer"].get("cap")
    top = max(cap["thickness_mm"], MIN_LAYER_SHARE * thickness) if cap else 0.0
    figure = Figure(figsize=(7, 3.6), layout="constrained")
    axes = figure.add_subplot()
    axes.imshow(palette[index], extent=(0, size_x, -depth.drawn[-1], 0), aspect="auto", interpolation="nearest")
    for l, face in enumerate(boundaries.mean(axis=0)[:-1]):
        thick = volume.thickness_mm[row, :, l]
        if thick.max() > 0:
            axes.text(0.5 * size_x, float(depth.z(face + 0.5 * thick.mean())), f"layer {l}: {thickness_text(thick)}",
                      ha="center", va="center", fontsize=8)
    if cap:
        axes.fill_between([0, size_x], 0, top, facecolor=colours[cap["material"]], hatch="//", edgecolor="black")
        axes.text(0.5 * size_x, 0.5 * top, f"cap, {cap['thickness_mm']:g} mm: removed after printing", ha="center",
                  va="center", fontsize=8, bbox={"facecolor": "white", "edgecolor": "none", "pad": 1})
    axes.set(xlabel="x (mm)", ylim=(-depth.drawn[-1], top),
             title=f"section at row {row} (y = {(row + 0.5) * volume.voxel_mm[1]:g} mm)")
    depth.label_faces(axes)
    if cap:
        axes.set_yticks([*axes.get_yticks(), top], [*(t.get_text() for t in axes.get_yticklabels()),
                                                     f"{cap['thickness_mm']:g}"])
    _material_legend(figure, set(volume.material_names), colours)
    return figure


def _table(rows) -> str:
    cells = "".join(f"<tr><th>{html.escape(str(key))}</th><td>{value}</td></tr>" for key, value in rows)
    return f"<table>{cells}</table>"


def _swatch(colour) -> str:
    return f'<span style="background:{colors.to_hex(colour)};border:1px solid #000;padding:0 1em"></span>'


def _material_cell(material: dict, colours: dict) -> str:
    """A colour swatch and, where known, the optics of a manifest material."""
    cell = _swatch(colours[material["name"]])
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
    The heading and the table name the manifest's ``target`` and its predicted
    Eq. 5 where the manifest has them.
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
    heading = f"{JOB_TITLES[manifest['kind']]}: {_job_name(manifest)}"
    voxel = " x ".join(f"{v:g}" for v in machine["voxel_mm"])
    body = [f"<h1>{html.escape(heading)}</h1>", _table([
        ("machine", f"{html.escape(machine['name'])} ({machine['kind']}; up to {machine['n_layers']} layers of at "
                    f"least {machine['min_layer_mm']:g} mm; voxels {voxel} mm)"),
        ("block", _mm(block["size_mm"]) + f" ({block['volume_mm3']:g} mm^3)"),
        *_target_rows(manifest.get("target", {})),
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
    page = ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>" + html.escape(heading) + "</title><style>"
            "body{font-family:sans-serif;max-width:60em;margin:auto} table{border-collapse:collapse;margin:1em 0}"
            "th,td{border:1px solid #999;padding:0.2em 0.6em;text-align:left;vertical-align:top}</style></head>"
            "<body>\n" + "\n".join(body) + "\n</body></html>\n")
    with atomic_path(path) as temporary:
        temporary.write_text(page, encoding="utf-8")


def _job_name(manifest: dict) -> str:
    """The job's target where the manifest names it, else its stage key."""
    return manifest.get("target", {}).get("name") or f"stage key {manifest['config_hash']}"


def _target_rows(target: dict) -> list[tuple[str, str]]:
    """The sheet's rows for the manifest's ``target`` (what is reproduced, and the predicted Eq. 5)."""
    described = html.escape(target.get("name", "not recorded in the manifest"))
    if "source" in target:
        described += f" ({html.escape(target['source'])})"
    for key, label in (("sigma_a", "sigma_a"), ("sigma_s_prime", "sigma_s'")):
        if key in target:
            described += f"; {label} = {', '.join(f'{v:.4g}' for v in target[key])} mm^-1 (R, G, B)"
    error = (f"{target['relative_error']:.3g} (Eq. 5, the final volume against the target)"
             if "relative_error" in target else "not recorded in the manifest")
    return [("target", described), ("predicted error", error)]


def _program_words(program: dict | None) -> str:
    """A piece's program at a glance: its machining time, lines and cutting data."""
    if program is None:
        return ""
    tools = "; ".join(f"T{entry['tool']} at {entry['spindle_rpm']:.0f} rpm, feed {entry['feed_mm_min']:g}, plunge "
                      f"{entry['plunge_mm_min']:g} mm/min" for entry in program["cutting"])
    return f": {program['minutes']:.0f} min at the programmed feeds, {program['lines']} lines; {tools}"


def _mill_sections(manifest: dict, pieces: dict, colours: dict) -> list[str]:
    tools = {tool["number"]: tool for tool in manifest["tools"]}

    def describe(n):
        return f"T{n}: {tools[n]['kind']} {tools[n]['diameter_mm']:g} mm"

    def stick_out(t):
        return "stick-out not given" if t.get("stick_out_mm") is None else f"stick-out {t['stick_out_mm']:g} mm"

    files = (f"Tool table for LinuxCNC: {html.escape(manifest['tool_table'])} (mm; each tool in the pocket of its "
             f"number; measure each tool's length offset Z, which the programs apply with G43 H); the same tools as "
             f"a JSON library: {html.escape(manifest['tool_library'])}. {html.escape(CENTRE_CUTTING_NOTE)}")
    sections = ["<h2>Tools</h2>" + _table([(f"T{n}", f"{t['kind']} end mill, diameter {t['diameter_mm']:g} mm, "
                                                     f"{t['flutes']} flutes, flute length {t['flute_length_mm']:g} mm, "
                                                     f"{stick_out(t)}")
                                           for n, t in tools.items()]) + f"<p>{files}</p>"]
    milling = manifest.get("milling")
    if milling:
        coolant = ("dry: no coolant is commanded" if milling["coolant"] == "dry"
                   else f"{milling['coolant']} ({'M8' if milling['coolant'] == 'flood' else 'M7'}), on while cutting")
        sections.append("<h2>Set-up</h2>" + _table([
            ("work offset", f"{milling['work_offset']}: x = y = 0 at the stock's front left corner (its lowest x and "
                            "y), Z = 0 on the table under the piece's flat side (touch off the table or the "
                            "spoil board the stock stands on)"),
            ("stock", f"blocks of the thickness each piece lists, within +-{milling['stock_tolerance_mm']:g} mm "
                      "(every program starts from the thickest: no rapid meets it, no cut is deeper than the step "
                      "down), sawn to the piece's footprint; the flat side down on the table"),
            ("workholding", html.escape(milling["workholding"])), ("coolant", coolant)]))
    entries = {piece["name"]: piece for piece in manifest["pieces"]}
    for step, name in enumerate(manifest["assembly_order"], start=1):
        piece = entries[name]
        milled, placed = _placing(piece)
        origin_x, origin_y = piece["origin_mm"]
        footprint = (f"{_mm(pieces[name].extent_mm)} from x = {origin_x:g}, y = {origin_y:g} mm "
                     "(its place in the stack)")
        sections.append(f"<h2>Piece {step}: {html.escape(name)}</h2>" + _table([
            ("material", f'{_swatch(colours[piece["material"]])} {html.escape(piece["material"])}'),
            ("layer", piece["layer"]),
            ("footprint", footprint), ("stock", _mm(piece["stock_mm"])),
            ("program", html.escape(piece["files"]["gcode"]) + _program_words(piece.get("program"))),
            ("tools", ", ".join(describe(n) for n in piece["tools"])),
            ("flat side", piece["flat"]), ("milling", milled), ("placing", placed),
            ("solid", f"{html.escape(piece['files']['step'])}, {html.escape(piece['files']['stl'])}"),
        ]) + f'<img alt="piece {html.escape(name)}" src="{_png_data_uri(piece_figure(pieces[name], colours))}">')
    order = "".join(f"<li>{html.escape(name)}</li>" for name in manifest["assembly_order"])
    sections.append(f"<h2>Assembly</h2><p>{html.escape(GLUE_NOTE)}</p><ol>{order}</ol>"
                    f'<img alt="stack" src="{_png_data_uri(stack_figure(manifest, pieces, colours))}">')
    return sections


def _slicing_rows(slicing: dict | None) -> list[tuple[str, str]]:
    """The slices' geometry and colours, for the printer's operator."""
    if slicing is None:
        return []
    (px, py), (dx, dy) = slicing["pixel_mm"], slicing["dpi"]
    colours = ", ".join(f"{_swatch(colour)} {html.escape(name)} {colour}" for name, colour in slicing["colours"].items())
    return [("slice images", f"{slicing['width_px']} x {slicing['height_px']} px of {px:.5g} x {py:.5g} mm "
                             f"({dx:g} x {dy:g} dpi), {slicing['slice_mm']:g} mm per slice; "
                             f"{html.escape(slicing['image_rows'])}"),
            ("build frame", html.escape(slicing["build_frame"])),
            ("colours", f"{colours}; nothing printed: {slicing['empty_colour']}")]


def _printer_sections(manifest: dict, colours: dict, volume: LayeredVolume | None) -> list[str]:
    if volume is None:
        raise ValueError("volume: a printer job's sheet shows a section of the layered volume; got none")
    printer = manifest["printer"]
    sections = ["<h2>Files</h2>" + _table(
        [("3MF", html.escape(printer["model_3mf"]))]
        + [(f"mesh of {m['material']}", html.escape(m["file"])) for m in printer["meshes"]]
        + [("slices", f"{len(printer['slices'])} images in print order: {html.escape(printer['slices'][0])} lies on "
                      f"the build tray (the block's bottom face), {html.escape(printer['slices'][-1])} is the top "
                      "slice")]
        + _slicing_rows(printer.get("slicing"))
    )]
    cap = printer.get("cap")
    if cap:
        sections.append(f"<h2>Cap</h2><p>The top {cap['thickness_mm']:g} mm of {html.escape(cap['material'])} is a "
                        "cap added for printing only (the support material cannot be the top layer of a print, "
                        "paper Sec. 5): remove it after printing, down to the block's top face, before the colour "
                        "film is applied.</p>")
    sections.append(f'<h2>Stack</h2><img alt="stack" src="{_png_data_uri(volume_figure(manifest, volume, colours))}">')
    return sections
