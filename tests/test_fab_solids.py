"""B-rep solids of pieces (sssfab.fab.solids): exactness against the heightfield, STEP/STL files, the assembly."""

import re
import time

import cadquery as cq
import numpy as np
import pytest
import trimesh
from OCP.BRepAlgoAPI import BRepAlgoAPI_Fuse
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeSolid
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepGProp import BRepGProp
from OCP.GProp import GProp_GProps
from OCP.Interface import Interface_Static
from OCP.STEPControl import STEPControl_Controller
from OCP.TopAbs import TopAbs_SHELL
from OCP.TopExp import TopExp_Explorer
from OCP.TopoDS import TopoDS
from OCP.TopTools import TopTools_ListOfShape
from sssfab.fab import solids
from sssfab.fab.colours import material_colours
from sssfab.fab.heightfield import Heightfield, Piece
from sssfab.io import InputError

PITCH = (1.0, 1.2)
NODES = (10, 12)  # (ny + 1, nx + 1)


def volume(shape) -> float:
    properties = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, properties)
    return properties.Mass()


def random_piece(flat: str, seed: int = 1, name: str = "piece") -> Piece:
    """A heterogeneous piece of 12 x 10 nodes, 1 to 4 mm thick."""
    thickness = np.random.default_rng(seed).uniform(1.0, 4.0, NODES)
    if flat == "bottom":  # flat side at depth 5, shaped side above it
        return Piece(name, 1, "wax", "bottom", 5.0, Heightfield(5.0 - thickness, PITCH))
    return Piece(name, 1, "wax", "top", 0.5, Heightfield(0.5 + thickness, PITCH))


def assert_passes(report: dict):
    assert report["valid"]
    assert report["volume_relative_error"] <= 1e-6
    assert report["probe_misses"] == 0
    assert report["max_height_error_mm"] <= 1e-6
    solids.require_valid(report, report["piece"])


def test_flat_slab_is_a_box():
    piece = Piece("slab", 0, "wax", "bottom", 3.0, Heightfield(np.full(NODES, 0.5), PITCH))
    solid = solids.piece_solid(piece)
    assert len(solid.Faces()) == 6  # every coplanar triangle merged
    box = solid.BoundingBox()
    assert (box.xmin, box.ymin, box.zmin) == pytest.approx((0, 0, 0), abs=1e-6)
    assert (box.xmax, box.ymax, box.zmax) == pytest.approx((11 * 1.0, 9 * 1.2, 2.5), abs=1e-6)
    report = solids.check_solid(solid, piece)
    assert report["expected_volume_mm3"] == pytest.approx(11 * 9 * 1.2 * 2.5, rel=1e-12)
    assert_passes(report)


@pytest.mark.parametrize("flat", ["bottom", "top"])
def test_heterogeneous_piece_is_exact_and_survives_step(flat, tmp_path):
    piece = random_piece(flat)
    solid = solids.piece_solid(piece)
    # Random heights: no two shaped-side triangles are coplanar; the flat side and each wall are one face.
    assert len(solid.Faces()) == 4 * 11 * 9 + 1 + 4
    assert_passes(solids.check_solid(solid, piece))

    path = tmp_path / f"{flat}.step"
    STEPControl_Controller.Init_s()  # defines OCCT's global STEP settings
    Interface_Static.SetCVal_s("write.surfacecurve.mode", "On")
    solids.write_step(path, solid, piece.name)
    assert Interface_Static.CVal_s("write.surfacecurve.mode") == "On"  # restored after the write
    text = path.read_text()
    assert re.search(r"PRODUCT\('piece'", text) and "SI_UNIT(.MILLI.,.METRE.)" in text and "PCURVE" not in text
    assert not [p for p in tmp_path.iterdir() if p != path]  # no temporary left
    reread = solids.read_step(path)
    assert_passes(solids.check_solid(reread, piece, seed=7))


def test_plateaus_merge_into_faces_with_holes():
    """Whole-millimetre heights: flat regions, some enclosing others, become single faces."""
    rng = np.random.default_rng(3)
    thickness = rng.integers(1, 4, NODES).astype(float)
    thickness[2:8, 2:10] = 2.0
    thickness[4:6, 5:7] = 3.0  # a plateau inside a ring-shaped one: a face with a hole
    piece = Piece("steps", 2, "milk", "bottom", 4.0, Heightfield(4.0 - thickness, PITCH))
    solid = solids.piece_solid(piece)
    assert len(solid.Faces()) < 4 * 11 * 9 + 5
    assert any(len(face.innerWires()) > 0 for face in solid.Faces())
    assert_passes(solids.check_solid(solid, piece, n_probes=400))


def test_check_finds_a_solid_that_does_not_match_its_piece():
    piece = random_piece("bottom")
    solid = solids.piece_solid(piece)
    nodes = piece.surface.nodes.copy()
    nodes[2:8, 3:9] -= 0.01  # the shaped side raised by 0.01 mm over a patch
    other = Piece("other", 1, "wax", "bottom", piece.flat_depth_mm, Heightfield(nodes, PITCH))
    report = solids.check_solid(solid, other)
    assert report["valid"]
    assert report["volume_relative_error"] > 1e-4
    assert report["max_height_error_mm"] == pytest.approx(0.01, rel=1e-6)
    with pytest.raises(ValueError, match="piece other: .*volume.*heightfield"):
        solids.require_valid(report, "other")


def test_inside_out_shell_is_turned_outward():
    box = cq.Solid.makeBox(1, 2, 3).wrapped
    shell = TopoDS.Shell_s(TopExp_Explorer(box, TopAbs_SHELL).Current())
    assert volume(BRepBuilderAPI_MakeSolid(TopoDS.Shell_s(shell.Reversed())).Solid()) == pytest.approx(-6)
    solid = solids._solid_from_shell(TopoDS.Shell_s(shell.Reversed()), "box")
    assert volume(solid) == pytest.approx(6.0, rel=1e-12)
    assert BRepCheck_Analyzer(solid).IsValid()


def test_zero_thickness_is_rejected():
    thickness = np.random.default_rng(0).uniform(1.0, 2.0, NODES)
    thickness[0, 4] = 0.0
    piece = Piece("thin", 0, "wax", "bottom", 2.0, Heightfield(2.0 - thickness, PITCH))
    with pytest.raises(ValueError, match="piece thin: its thickness reaches zero"):
        solids.piece_solid(piece)


@pytest.mark.parametrize("flat", ["bottom", "top"])
def test_stl_is_watertight_with_the_piece_volume(flat, tmp_path):
    piece = random_piece(flat)
    path = tmp_path / "piece.stl"
    solids.write_stl(path, piece)
    vertices, faces = piece.mesh()
    assert path.read_text().startswith("solid")  # ASCII, full precision
    mesh = trimesh.load(path)  # merges the vertices STL repeats per face
    assert len(mesh.faces) == len(faces) and mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(piece.volume_mm3(), rel=1e-12)
    assert np.array_equal(np.unique(mesh.vertices, axis=0), np.unique(vertices, axis=0))


def stack_of_three() -> tuple[list[Piece], float]:
    """A 12 x 10.8 x 4 mm block: a wax top layer over a milk layer split at depth 2.5 into two pieces."""
    boundary = np.random.default_rng(5).uniform(1.0, 2.0, NODES)
    pieces = [
        Piece("l0", 0, "wax", "top", 0.0, Heightfield(boundary, PITCH)),
        Piece("l1-upper", 1, "milk", "bottom", 2.5, Heightfield(boundary, PITCH)),
        Piece("l1-lower", 1, "milk", "top", 2.5, Heightfield(np.full(NODES, 4.0), PITCH)),
    ]
    return pieces, 11 * 1.0 * 9 * 1.2 * 4.0


def test_assembly_fills_the_block_with_named_coloured_parts(tmp_path):
    pieces, block_volume = stack_of_three()
    colours = material_colours(["wax", "milk"])
    path = tmp_path / "stack.step"
    built = {"l0": solids.piece_solid(pieces[0])}
    solids.write_assembly_step(path, pieces, colours, solids=built)

    written = re.findall(r"COLOUR_RGB\('',([^,]+),([^,]+),([^)]+)\)", path.read_text())
    assert np.allclose(sorted(tuple(map(float, rgb)) for rgb in written), sorted(colours.values()), atol=1e-6)
    assembly = cq.Assembly.importStep(str(path))
    parts = {name: part for name, part in assembly.traverse() if part.shapes}
    assert sorted(parts) == sorted(piece.name for piece in pieces)
    placed = []
    for piece in pieces:
        part = parts[piece.name]
        assert len(part.shapes) == 1 and isinstance(part.shapes[0], cq.Solid)
        assert part.color.toTuple()[:3] == pytest.approx(colours[piece.material], abs=1e-6)
        placed.append(part.shapes[0].moved(part.loc))
    volumes = [volume(solid.wrapped) for solid in placed]
    assert volumes == pytest.approx([piece.volume_mm3() for piece in pieces], rel=1e-9)
    assert sum(volumes) == pytest.approx(block_volume, rel=1e-9)
    # No overlap and no gap: the union is the block itself.
    fuse = BRepAlgoAPI_Fuse()
    arguments, tools = TopTools_ListOfShape(), TopTools_ListOfShape()
    arguments.Append(placed[0].wrapped)
    for solid in placed[1:]:
        tools.Append(solid.wrapped)
    fuse.SetArguments(arguments)
    fuse.SetTools(tools)
    fuse.Build()
    assert volume(fuse.Shape()) == pytest.approx(block_volume, rel=1e-9)
    box = cq.Compound.makeCompound(placed).BoundingBox()
    assert (box.xmin, box.ymin, box.zmin, box.xmax, box.ymax, box.zmax) == pytest.approx(
        (0, 0, -4.0, 11 * 1.0, 9 * 1.2, 0), abs=1e-6)


def test_assembly_without_a_colour_writes_nothing(tmp_path):
    pieces, _ = stack_of_three()
    with pytest.raises(ValueError, match="piece l1-upper: no colour for its material 'milk'"):
        solids.write_assembly_step(tmp_path / "stack.step", pieces, {"wax": (0.1, 0.2, 0.3)})
    assert not list(tmp_path.iterdir())


def test_read_step_rejects_bad_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        solids.read_step(tmp_path / "missing.step")
    garbage = tmp_path / "garbage.step"
    garbage.write_text("not a STEP file\n")
    with pytest.raises(InputError, match="garbage.step: not a readable STEP file"):
        solids.read_step(garbage)
    pieces, _ = stack_of_three()
    stack = tmp_path / "stack.step"
    solids.write_assembly_step(stack, pieces, material_colours(["wax", "milk"]))
    with pytest.raises(InputError, match="stack.step: 3 solids; expected exactly one"):
        solids.read_step(stack)


def test_step_files_are_byte_reproducible(tmp_path, monkeypatch):
    """The same pieces give the same STEP bytes at another time and from solids built anew: the header's
    time stamp is fixed, the colours' presentations keep one order and the assembly usages are numbered
    1, 2, 3 however many files the process wrote before."""
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    pieces, _ = stack_of_three()
    colours = material_colours(["wax", "milk"])

    def written(name):
        solids.write_step(tmp_path / f"{name}.step", solids.piece_solid(pieces[0]), pieces[0].name)
        solids.write_assembly_step(tmp_path / f"{name}-stack.step", pieces, colours)
        return (tmp_path / f"{name}.step").read_bytes(), (tmp_path / f"{name}-stack.step").read_bytes()

    first = written("first")
    time.sleep(1.1)  # the header's time stamp has whole seconds
    assert written("second") == first
    for data in first:
        assert b"FILE_NAME('Open CASCADE Shape Model','1980-01-01T00:00:00'" in data
    assert re.findall(rb"NEXT_ASSEMBLY_USAGE_OCCURRENCE\('(\d+)'", first[1]) == [b"1", b"2", b"3"]
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    dated = written("dated")
    assert b"'2023-11-14T22:13:20'" in dated[0] and dated[1].replace(b"2023-11-14T22:13:20", b"1980-01-01T00:00:00") \
        == first[1]
