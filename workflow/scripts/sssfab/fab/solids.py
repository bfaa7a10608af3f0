"""Exact B-rep solids of millable pieces, their check, and the files made of them (STEP, STL).

A piece's solid is built in its machine frame (:mod:`sssfab.fab.heightfield`)
from :meth:`Piece.mesh`: every triangle becomes a planar face sharing its
edges with its neighbours (OCCT's ``BRepBuilderAPI_MakeShapeOnMesh``), and
coplanar neighbours are merged into one face (``ShapeUpgrade_UnifySameDomain``),
so the flat side and the walls are single faces and the shaped side is the
heightfield's own piecewise-linear surface, not an approximation of it.

A solid is accepted only if three independent checks agree (:func:`check_solid`):
OCCT's topological and geometric validity, its volume against the piece's exact
volume, and its top surface, probed by vertical lines, against the heightfield.

The assembly STEP holds every piece placed in the stack frame (x, y, Z = -depth)
by :meth:`Piece.to_stack`, named by the piece and coloured by its material.
The same pieces give the same STEP bytes: the header's time stamp is
:func:`sssfab.fab.archive.source_date`, not the time of writing, and what OCCT
orders or numbers by its process is put in a fixed order (:func:`_number_usages`,
:func:`_order_styles`).
"""

from __future__ import annotations

import contextlib
import logging
import re
import time
from pathlib import Path

import cadquery as cq
import numpy as np
import trimesh
from cadquery.occ_impl.assembly import toCAF
from OCP.APIHeaderSection import APIHeaderSection_MakeHeader
from OCP.Bnd import Bnd_Box
from OCP.BRep import BRep_Builder
from OCP.BRepBndLib import BRepBndLib
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeShapeOnMesh, BRepBuilderAPI_MakeSolid
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepGProp import BRepGProp
from OCP.BRepLib import BRepLib
from OCP.gp import gp_Dir, gp_Lin, gp_Pnt, gp_Trsf
from OCP.GProp import GProp_GProps
from OCP.IFSelect import IFSelect_RetDone
from OCP.IntCurvesFace import IntCurvesFace_Intersector
from OCP.Interface import Interface_Static
from OCP.Poly import Poly_Triangle, Poly_Triangulation
from OCP.ShapeUpgrade import ShapeUpgrade_UnifySameDomain
from OCP.STEPCAFControl import STEPCAFControl_Writer
from OCP.STEPControl import STEPControl_AsIs, STEPControl_Controller, STEPControl_Reader
from OCP.StepData import StepData_StepModel
from OCP.StepRepr import StepRepr_NextAssemblyUsageOccurrence
from OCP.TCollection import TCollection_ExtendedString, TCollection_HAsciiString
from OCP.TDataStd import TDataStd_Name
from OCP.TDocStd import TDocStd_Document
from OCP.TopAbs import TopAbs_FACE, TopAbs_SOLID
from OCP.TopExp import TopExp_Explorer
from OCP.TopoDS import TopoDS, TopoDS_Shell, TopoDS_Solid
from OCP.XCAFDoc import XCAFDoc_DocumentTool

from ..io import InputError, atomic_path
from .archive import source_date
from .heightfield import Piece

log = logging.getLogger(__name__)

#: Largest accepted relative error of a solid's volume against the piece's exact volume.
VOLUME_RELATIVE_TOLERANCE = 1e-6
#: Largest accepted error (mm) of a probed top height against the heightfield.
HEIGHT_TOLERANCE_MM = 1e-6
#: Probes keep this far (mm) inside the footprint, so a vertical line never runs along a wall.
PROBE_MARGIN_MM = 1e-3
#: Intersection tolerance (mm) of the probe lines.
PROBE_TOLERANCE_MM = 1e-7
#: STEP output in mm; planar faces need no curves in their parameter space (without them
#: the file is 2.5 times smaller).
STEP_WRITE_SETTINGS = {"xstep.cascade.unit": "MM", "write.step.unit": "MM", "write.surfacecurve.mode": "0"}


def _triangulation(vertices: np.ndarray, faces: np.ndarray) -> Poly_Triangulation:
    """An OCCT triangulation of a mesh: vertices [n, 3] (mm), faces [m, 3] (0-based)."""
    mesh = Poly_Triangulation(len(vertices), len(faces), False)
    for i, (x, y, z) in enumerate(vertices.tolist(), start=1):
        mesh.SetNode(i, gp_Pnt(x, y, z))
    for i, (a, b, c) in enumerate((faces + 1).tolist(), start=1):
        mesh.SetTriangle(i, Poly_Triangle(a, b, c))
    return mesh


def _faces(shape) -> list:
    """The faces of an OCCT shape."""
    faces = []
    explorer = TopExp_Explorer(shape, TopAbs_FACE)
    while explorer.More():
        faces.append(TopoDS.Face_s(explorer.Current()))
        explorer.Next()
    return faces


def _volume(shape) -> float:
    """Volume (mm^3) of an OCCT shape; negative for a solid turned inside out."""
    properties = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, properties)
    return properties.Mass()


def _solid_from_shell(shell: TopoDS_Shell, name: str) -> TopoDS_Solid:
    """The solid a closed shell bounds, oriented with its matter inside."""
    solid = BRepBuilderAPI_MakeSolid(shell).Solid()
    if not BRepLib.OrientClosedSolid_s(solid):
        raise ValueError(f"piece {name}: its faces do not close a solid")
    return solid


def piece_solid(piece: Piece) -> cq.Solid:
    """The exact solid of ``piece`` in its machine frame (mm), built from :meth:`Piece.mesh`.

    Raises ValueError if the piece's thickness reaches zero somewhere (its
    sides would touch and the solid would not be a manifold).
    """
    if piece.machining_heights().nodes.min() <= 0.0:
        raise ValueError(f"piece {piece.name}: its thickness reaches zero; a solid needs a positive thickness")
    start = time.monotonic()
    vertices, triangles = piece.mesh()
    builder = BRepBuilderAPI_MakeShapeOnMesh(_triangulation(vertices, triangles))
    builder.Build()
    # The triangles' faces share their edges; together they form one closed shell.
    shell = TopoDS_Shell()
    topology = BRep_Builder()
    topology.MakeShell(shell)
    for face in _faces(builder.Shape()):
        topology.Add(shell, face)
    shell.Closed(True)
    # Merge coplanar faces; edges stay as they are (merging them gains nothing and is slow).
    unify = ShapeUpgrade_UnifySameDomain(shell, False, True, False)
    unify.SetSafeInputMode(False)
    unify.Build()
    solid = _solid_from_shell(TopoDS.Shell_s(unify.Shape()), piece.name)
    log.info("piece %s: solid of %d faces from %d triangles in %.1f s", piece.name, len(_faces(solid)),
             len(triangles), time.monotonic() - start)
    return cq.Solid(solid)


def _probe_points(piece: Piece, n_probes: int, seed: int) -> np.ndarray:
    """Random points (x, y) [n_probes, 2] (mm) inside the piece's footprint."""
    extent = np.array(piece.extent_mm)
    margin = min(PROBE_MARGIN_MM, 0.25 * extent.min())
    return margin + np.random.default_rng(seed).random((n_probes, 2)) * (extent - 2 * margin)


def _footprints(faces) -> np.ndarray:
    """Bounding rectangles [n, 4] (x min, y min, x max, y max; mm) of faces, widened by their tolerance."""
    rectangles = np.empty((len(faces), 4))
    for k, face in enumerate(faces):
        box = Bnd_Box()
        BRepBndLib.Add_s(face, box, False)
        x_min, y_min, _, x_max, y_max, _ = box.Get()
        rectangles[k] = (x_min, y_min, x_max, y_max)
    return rectangles


def probe_top_heights(solid: cq.Solid, points: np.ndarray) -> np.ndarray:
    """The highest Z (mm) where a vertical line through each point (x, y) (mm) meets the solid; NaN for a miss.

    Each line is intersected with every face whose bounding rectangle holds the point.
    """
    faces = _faces(solid.wrapped)
    rectangles = _footprints(faces)
    intersectors = {}
    tops = np.full(len(points), np.nan)
    for k, (x, y) in enumerate(np.asarray(points, float).tolist()):
        line = gp_Lin(gp_Pnt(x, y, 0.0), gp_Dir(0.0, 0.0, 1.0))
        hits = []
        x_min, y_min, x_max, y_max = rectangles.T
        under = (x_min <= x) & (x <= x_max) & (y_min <= y) & (y <= y_max)
        for f in np.flatnonzero(under).tolist():
            if f not in intersectors:
                intersectors[f] = IntCurvesFace_Intersector(faces[f], PROBE_TOLERANCE_MM)
            intersector = intersectors[f]
            intersector.Perform(line, -np.inf, np.inf)
            if intersector.IsDone():
                hits.extend(intersector.Pnt(i).Z() for i in range(1, intersector.NbPnt() + 1))
        if hits:
            tops[k] = max(hits)
    return tops


def check_solid(solid: cq.Solid, piece: Piece, n_probes: int = 200, seed: int = 0) -> dict:
    """Check a solid against its piece; raise nothing, return the figures.

    Returns {"piece", "valid" (BRepCheck_Analyzer), "volume_mm3", "expected_volume_mm3",
    "volume_relative_error", "n_probes", "probe_misses" (lines that missed the solid),
    "max_height_error_mm" (top hit against :meth:`Piece.machining_heights`, inf if a line missed)}.
    ``n_probes`` vertical lines at random (x, y) inside the footprint (``seed``).
    """
    if n_probes < 1:
        raise ValueError(f"n_probes must be at least 1, got {n_probes}")
    start = time.monotonic()
    valid = bool(BRepCheck_Analyzer(solid.wrapped, True, True).IsValid())
    volume, expected = _volume(solid.wrapped), piece.volume_mm3()
    points = _probe_points(piece, n_probes, seed)
    tops = probe_top_heights(solid, points)
    misses = int(np.isnan(tops).sum())
    heights = piece.machining_heights().at(points[:, 0], points[:, 1])
    height_error = float(np.max(np.abs(tops - heights))) if misses == 0 else np.inf
    log.info("piece %s: solid checked in %.1f s", piece.name, time.monotonic() - start)
    return {
        "piece": piece.name,
        "valid": valid,
        "volume_mm3": volume,
        "expected_volume_mm3": expected,
        "volume_relative_error": abs(volume - expected) / expected,
        "n_probes": n_probes,
        "probe_misses": misses,
        "max_height_error_mm": height_error,
    }


def require_valid(report: dict, name: str) -> None:
    """Raise ValueError naming piece ``name`` if a figure of :func:`check_solid`'s ``report`` fails."""
    failures = []
    if not report["valid"]:
        failures.append("BRepCheck finds it invalid")
    if not report["volume_relative_error"] <= VOLUME_RELATIVE_TOLERANCE:
        failures.append(f"volume {report['volume_mm3']:.9g} mm^3 against {report['expected_volume_mm3']:.9g} "
                        f"(relative error {report['volume_relative_error']:.3g}, at most "
                        f"{VOLUME_RELATIVE_TOLERANCE:g} expected)")
    if report["probe_misses"]:
        failures.append(f"{report['probe_misses']} of {report['n_probes']} vertical probes miss it")
    elif not report["max_height_error_mm"] <= HEIGHT_TOLERANCE_MM:
        failures.append(f"its top is up to {report['max_height_error_mm']:.3g} mm off the heightfield "
                        f"(at most {HEIGHT_TOLERANCE_MM:g} mm expected)")
    if failures:
        raise ValueError(f"piece {name}: solid rejected: " + "; ".join(failures))


@contextlib.contextmanager
def _step_settings(settings: dict):
    """Set OCCT's global STEP translation settings for a block, then restore them."""
    STEPControl_Controller.Init_s()  # defines the settings, once per process
    previous = {key: Interface_Static.CVal_s(key) for key in settings}
    try:
        for key, value in settings.items():
            Interface_Static.SetCVal_s(key, value)
        yield
    finally:
        for key, value in previous.items():
            Interface_Static.SetCVal_s(key, value)


_MDGPR = "MECHANICAL_DESIGN_GEOMETRIC_PRESENTATION_REPRESENTATION("
#: An entity of a STEP file's data section as OCCT writes it, from the start of a line: number, body.
_STEP_ENTITY = re.compile(r"^#(\d+) = (.*?);$", re.MULTILINE | re.DOTALL)
#: A string (skipped) or a reference (group 1) in an entity's body.
_STEP_TOKEN = re.compile(r"'(?:[^']|'')*'|#(\d+)")


def _number_usages(model: StepData_StepModel) -> None:
    """Number the assembly usages (NAUO ids, which OCCT counts per process) 1, 2, ... in the model's order."""
    entities = (model.Value(k) for k in range(1, model.NbEntities() + 1))
    usages = [e for e in entities if isinstance(e, StepRepr_NextAssemblyUsageOccurrence)]
    for number, usage in enumerate(usages, start=1):
        usage.SetId(TCollection_HAsciiString(str(number)))


def _order_styles(text: str) -> str:
    """The STEP file ``text`` with its colours' presentations in a fixed order.

    OCCT writes the presentations (MDGPR) and the entities they bring last, in
    the order of a map hashed by the shapes' addresses. Here they follow in
    the order of the entities they colour, each with what it brings in
    depth-first order (as OCCT adds them), renumbered from where the first one
    stood; entities after them that they do not reach keep their order. (The
    text, not OCP's model: there, Number and AddWithRefs miss the model's own
    entities, so it cannot be reordered.)
    """
    start = text.find(" = " + _MDGPR)
    if start < 0:
        return text
    start = text.rindex("\n", 0, start) + 1
    end = text.index("ENDSEC;", start)
    tail = {int(number): body for number, body in _STEP_ENTITY.findall(text, start, end)}

    def references(number):
        return [int(m.group(1)) for m in _STEP_TOKEN.finditer(tail[number]) if m.group(1)]

    def closure(number):  # the tail entities it reaches, depth first
        order, stack = {}, [number]
        while stack:
            current = stack.pop()
            if current not in order:
                order[current] = None
                stack.extend(reversed([n for n in references(current) if n in tail]))
        return list(order)

    def coloured(number):  # the entities outside the tail that a presentation reaches
        return [n for m in closure(number) for n in references(m) if n not in tail]

    styles = sorted((n for n, body in tail.items() if body.startswith(_MDGPR)), key=coloured)
    order = list(dict.fromkeys([m for n in styles for m in closure(n)] + sorted(tail)))
    new = {old: min(tail) + k for k, old in enumerate(order)}

    def renumbered(match):
        return f"#{new.get(int(match.group(1)), int(match.group(1)))}" if match.group(1) else match.group(0)

    rows = "".join(f"#{new[n]} = {_STEP_TOKEN.sub(renumbered, tail[n])};\n" for n in order)
    return text[:start] + rows + text[end:]


def _write_document(path, document: TDocStd_Document, what: str) -> None:
    """Write an XCAF document (its shapes, names and colours) to a STEP file (AP214, mm), reproducibly.

    The header's time stamp is :func:`source_date` (ISO 8601, seconds); ``what``
    names the document in errors.
    """
    writer = STEPCAFControl_Writer()
    writer.SetColorMode(True)
    writer.SetNameMode(True)
    with _step_settings(STEP_WRITE_SETTINGS):
        if not writer.Transfer(document, STEPControl_AsIs):
            raise ValueError(f"{path}: {what} could not be translated to STEP")
    model = writer.ChangeWriter().Model()
    _number_usages(model)
    header = APIHeaderSection_MakeHeader(model)
    header.SetTimeStamp(TCollection_HAsciiString(source_date().strftime("%Y-%m-%dT%H:%M:%S")))
    with atomic_path(path) as temporary:
        if writer.Write(str(temporary)) != IFSelect_RetDone:
            raise OSError(f"{path}: the STEP writer failed")
        temporary.write_bytes(_order_styles(temporary.read_bytes().decode("latin-1")).encode("latin-1"))


def write_step(path, solid: cq.Solid, name: str) -> None:
    """Write one solid to a STEP file (AP214, mm), its product named ``name``."""
    document = TDocStd_Document(TCollection_ExtendedString("XmlXCAF"))
    label = XCAFDoc_DocumentTool.ShapeTool_s(document.Main()).AddShape(solid.wrapped, False)
    TDataStd_Name.Set_s(label, TCollection_ExtendedString(name))
    _write_document(path, document, f"piece {name}: the solid")


def read_step(path) -> cq.Solid:
    """Read a STEP file holding exactly one solid."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file; expected a STEP file")
    reader = STEPControl_Reader()
    if reader.ReadFile(str(path)) != IFSelect_RetDone:
        raise InputError(f"{path}: not a readable STEP file")
    with _step_settings({"xstep.cascade.unit": "MM"}):
        reader.TransferRoots()
    solids = []
    explorer = TopExp_Explorer(reader.OneShape(), TopAbs_SOLID)
    while explorer.More():
        solids.append(TopoDS.Solid_s(explorer.Current()))
        explorer.Next()
    if len(solids) != 1:
        raise InputError(f"{path}: {len(solids)} solids; expected exactly one")
    return cq.Solid(solids[0])


def write_stl(path, piece: Piece) -> None:
    """Write the piece's closed mesh (:meth:`Piece.mesh`, machine frame, mm) as an ASCII STL.

    ASCII keeps the coordinates' full precision, so that pieces re-assembled
    from their STLs give the block back exactly (binary STL rounds to single
    precision, 1e-5 mm at 130 mm, and mating faces would no longer meet).
    """
    vertices, faces = piece.mesh()
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    with atomic_path(path) as temporary:
        mesh.export(temporary, file_type="stl_ascii")


def _location(transform: np.ndarray) -> cq.Location:
    """A cadquery location from a 4 x 4 rigid transform."""
    trsf = gp_Trsf()
    trsf.SetValues(*np.asarray(transform, float)[:3].ravel().tolist())
    return cq.Location(trsf)


def write_assembly_step(path, pieces, colours: dict, solids: dict | None = None) -> None:
    """Write every piece's solid, placed in the stack frame, to one STEP assembly (mm).

    Each part is named by its piece and coloured by its material's sRGB in
    [0, 1] (``colours``: material name -> RGB, :func:`sssfab.fab.colours.material_colours`),
    as the file's COLOUR_RGB values.
    ``solids``: piece name -> its solid from :func:`piece_solid`, where already
    built; the others are built here.
    """
    solids = solids or {}
    assembly = cq.Assembly(name="stack")
    for piece in pieces:
        if piece.material not in colours:
            raise ValueError(f"piece {piece.name}: no colour for its material {piece.material!r}")
        solid = solids[piece.name] if piece.name in solids else piece_solid(piece)
        colour = cq.Color(*colours[piece.material])  # sRGB
        assembly.add(solid, name=piece.name, loc=_location(piece.to_stack()), color=colour)
    _write_document(path, toCAF(assembly, coloredSTEP=True)[1], "the assembly")
