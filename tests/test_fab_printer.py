"""The printer job: stair meshes that partition the block, the resin cap, 3MF, STL and slices.

Every volume is checked against an independent voxelisation: each column's layers
written into a z-step array by plain loops.
"""

import time
import xml.etree.ElementTree as ElementTree
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from sssfab.fab import printer
from sssfab.fab.colours import material_colours
from sssfab.volume import Hardware, LayeredVolume

NAMES = ("resin", "support")
RESIN, SUPPORT = 0, 1
VOXEL = 0.1
PARAMS = printer.PrinterParams(slice_mm=0.1, pixel_mm=0.1, cap_mm=0.3)


def hardware(nx=40, ny=30, steps=20):
    return Hardware("printer", "printer", 6, 0.1, (VOXEL,) * 3, (nx * VOXEL, ny * VOXEL, steps * VOXEL))


def random_volume(seed, ny=30, nx=40, n_layers=6, steps=20):
    """Alternating materials with random boundaries on the z grid; coincident boundaries leave absent layers."""
    rng = np.random.default_rng(seed)
    first = rng.integers(0, 2, (ny, nx))
    materials = ((first[..., None] + np.arange(n_layers)) % 2).astype(np.int16)
    cuts = np.zeros((ny, nx, n_layers + 1))
    cuts[..., 1:-1] = np.sort(rng.integers(0, steps + 1, (ny, nx, n_layers - 1)), axis=-1)
    cuts[..., -1] = steps
    materials[np.diff(cuts, axis=-1) == 0] = -1
    return LayeredVolume(NAMES, materials, cuts * VOXEL, (VOXEL,) * 3)


def voxelise(volume, cap_steps):
    """Material of every voxel [Ny, Nx, cap + T] from the top of the cap down, by loops over the layers."""
    steps = np.rint(volume.boundaries / VOXEL).astype(int)
    ny, nx, n_layers = volume.materials.shape
    voxels = np.full((ny, nx, cap_steps + steps[0, 0, -1]), -1)
    voxels[..., :cap_steps] = RESIN
    for j in range(ny):
        for i in range(nx):
            for l in range(n_layers):
                voxels[j, i, cap_steps + steps[j, i, l] : cap_steps + steps[j, i, l + 1]] = volume.materials[j, i, l]
    return voxels


def assert_closed(mesh):
    """Every edge in exactly two faces (by vertex index), consistently wound, every vertex used."""
    surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert surface.is_watertight and surface.is_winding_consistent
    edges = np.sort(np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]), axis=1)
    assert set(np.unique(edges, axis=0, return_counts=True)[1]) == {2}
    assert np.array_equal(np.unique(mesh.faces), np.arange(len(mesh.vertices)))
    return surface


def assert_partition(stack, meshes, voxels):
    """Mesh volumes equal the voxel counts; manifold3d: closed, summing to the block, no overlap."""
    block = np.prod(stack.extent_mm)
    for mesh in meshes:
        surface = assert_closed(mesh)
        exact = np.count_nonzero(voxels == NAMES.index(mesh.name)) * VOXEL**3
        assert surface.volume == pytest.approx(exact, rel=1e-9, abs=1e-9 * block)
    checks = printer.check_meshes(stack, meshes)
    assert checks["passed"], checks
    assert all(entry["manifold_status"] == "NoError" for entry in checks["materials"].values())
    assert checks["volume_sum_mm3"] == pytest.approx(block, rel=1e-9)
    assert abs(checks["overlap_mm3"]["resin/support"]) <= 1e-9 * block
    return checks


def test_homogeneous_resin_top_needs_no_cap():
    volume = LayeredVolume.homogeneous(((RESIN, 5), (SUPPORT, 10), (RESIN, 5)), hardware(), NAMES)
    stack = printer.print_stack(volume, "resin", 0.3)
    assert stack.cap_steps == 0 and stack.extent_mm[2] == pytest.approx(2.0)
    meshes = printer.material_meshes(stack)
    assert_partition(stack, meshes, voxelise(volume, 0))
    resin = next(m for m in meshes if m.name == "resin")
    assert resin.volume_mm3() == pytest.approx(4.0 * 3.0 * 1.0, rel=1e-12)
    # Flat layers merge into boxes of 12 triangles.
    assert {m.name: len(m.faces) for m in meshes} == {"resin": 24, "support": 12}


def test_support_on_top_gets_a_resin_cap(tmp_path):
    volume = LayeredVolume.homogeneous(((SUPPORT, 4), (RESIN, 16)), hardware(), NAMES)
    report = printer.write_printer_job(volume, "resin", PARAMS, tmp_path)
    assert report["cap"]["present"] and report["cap"]["remove_after_printing"]
    assert report["cap"]["z_mm"] == pytest.approx([2.0, 2.3])
    assert report["block_mm"] == pytest.approx([4.0, 3.0, 2.3])
    resin = trimesh.load(tmp_path / "resin.stl")
    assert resin.volume == pytest.approx(4.0 * 3.0 * (1.6 + 0.3), rel=1e-6)
    assert resin.bounds[1, 2] == pytest.approx(2.3, abs=1e-6)
    with zipfile.ZipFile(tmp_path / "job.3mf") as package:
        assert "remove it after printing" in package.read("3D/3dmodel.model").decode()
    # The top three slices are the cap: all resin.
    palette = material_colours(NAMES)
    for s in (20, 21, 22):
        image = np.asarray(Image.open(tmp_path / "slices" / f"slice_{s:05d}.png"))
        assert np.all(image == np.rint(255 * np.array(palette["resin"])))
    image = np.asarray(Image.open(tmp_path / "slices" / "slice_00019.png"))
    assert np.all(image == np.rint(255 * np.array(palette["support"])))


def test_cap_only_where_the_top_is_support():
    volume = random_volume(3)
    assert printer.print_stack(volume, "resin", 0.3).cap_steps == 3
    materials = volume.materials.copy()
    materials[..., 0] = RESIN
    boundaries = volume.boundaries.copy()
    boundaries[..., 1] = np.maximum(boundaries[..., 1], VOXEL)  # a present resin layer on top everywhere
    boundaries = np.maximum.accumulate(boundaries, axis=-1)
    resin_top = LayeredVolume(NAMES, np.where(np.diff(boundaries, axis=-1) > 0, materials, -1), boundaries,
                              (VOXEL,) * 3)
    assert printer.print_stack(resin_top, "resin", 0.3).cap_steps == 0


@pytest.mark.parametrize("seed, ny, nx", [(0, 30, 40), (1, 7, 9), (2, 1, 5), (4, 12, 3)])
def test_heterogeneous_meshes_partition_the_block(seed, ny, nx):
    volume = random_volume(seed, ny, nx)
    stack = printer.print_stack(volume, "resin", 0.2)
    meshes = printer.material_meshes(stack)
    assert [m.name for m in meshes] == list(NAMES)
    assert_partition(stack, meshes, voxelise(volume, stack.cap_steps))


def test_solids_touching_along_an_edge_get_an_edge_each():
    # Resin in the top half of two diagonal columns and in the bottom half of the other two:
    # the four resin blocks touch along the centre line and along edges at half depth.
    materials = np.array([[[RESIN, SUPPORT], [SUPPORT, RESIN]], [[SUPPORT, RESIN], [RESIN, SUPPORT]]], np.int16)
    boundaries = np.broadcast_to(np.array([0.0, 1.0, 2.0]), (2, 2, 3)).copy()
    volume = LayeredVolume(NAMES, materials, boundaries, (VOXEL,) * 3)
    stack = printer.print_stack(volume, "resin", 0.3)
    meshes = printer.material_meshes(stack)
    assert_partition(stack, meshes, voxelise(volume, stack.cap_steps))
    resin = meshes[0]
    # The centre line's upper part (depth 0 to 1 mm, Z 1 to 2 mm) is split at its midpoint, once per block.
    at_midpoint = np.all(np.isclose(resin.vertices, [VOXEL, VOXEL, 1.5]), axis=1)
    assert np.count_nonzero(at_midpoint) == 2


def test_an_absent_material_has_no_mesh():
    volume = LayeredVolume.homogeneous(((RESIN, 20),), hardware(), NAMES)
    stack = printer.print_stack(volume, "resin", 0.3)
    meshes = printer.material_meshes(stack)
    assert [m.name for m in meshes] == ["resin"]
    assert printer.check_meshes(stack, meshes)["passed"]


def read_slice_materials(path, palette):
    image = np.asarray(Image.open(path))
    assert image.ndim == 3 and image.shape[-1] == 3
    assert not np.any(np.all(image == 0, axis=-1)), "a black pixel"
    index = np.full(image.shape[:2], -1)
    for m, name in enumerate(NAMES):
        index[np.all(image == np.rint(255 * np.array(palette[name])), axis=-1)] = m
    assert np.all(index >= 0), "a pixel of no material's colour"
    return index


def _hex(rgb):
    return "#" + "".join(f"{int(round(255 * c)):02X}" for c in rgb)


def read_3mf(path):
    """({base material name: display colour}, {object name: (pindex, mesh)}) read with zipfile and ElementTree."""
    ns = {"m": "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"}
    with zipfile.ZipFile(path) as package:
        assert {"[Content_Types].xml", "_rels/.rels", "3D/3dmodel.model"} <= set(package.namelist())
        model = ElementTree.fromstring(package.read("3D/3dmodel.model"))
    assert model.get("unit") == "millimeter"
    bases = {b.get("name"): b.get("displaycolor") for b in model.findall("m:resources/m:basematerials/m:base", ns)}
    objects = {}
    for item in model.findall("m:resources/m:object", ns):
        vertices = np.array([[float(v.get(a)) for a in "xyz"] for v in item.findall("m:mesh/m:vertices/m:vertex", ns)])
        faces = np.array([[int(t.get(a)) for a in ("v1", "v2", "v3")]
                          for t in item.findall("m:mesh/m:triangles/m:triangle", ns)])
        objects[item.get("name")] = (int(item.get("pindex")), trimesh.Trimesh(vertices, faces, process=False))
    items = [int(i.get("objectid")) for i in model.findall("m:build/m:item", ns)]
    assert sorted(items) == sorted(int(o.get("id")) for o in model.findall("m:resources/m:object", ns))
    return bases, objects


def test_job_files_agree_with_the_voxels(tmp_path):
    volume = random_volume(5)
    params = printer.PrinterParams(slice_mm=0.05, pixel_mm=0.05, cap_mm=0.3)
    report = printer.write_printer_job(volume, "resin", params, tmp_path)
    assert report["checks"]["passed"] and report["checks"]["slices_match_voxels"]
    cap = report["cap"]["present"] * 3
    voxels = voxelise(volume, cap)
    exact = {name: np.count_nonzero(voxels == m) * VOXEL**3 for m, name in enumerate(NAMES)}

    # Slices: 2 per z step, 2 x 2 pixels per column, slice 0 at the bottom, row 0 at y = Y.
    palette = material_colours(NAMES)
    n_slices = 2 * voxels.shape[-1]
    assert sorted(p.name for p in (tmp_path / "slices").iterdir()) == [f"slice_{s:05d}.png" for s in range(n_slices)]
    counts = np.zeros(2, int)
    for s in range(n_slices):
        image = Image.open(tmp_path / "slices" / f"slice_{s:05d}.png")
        assert image.size == (80, 60) and image.info["dpi"] == pytest.approx((508, 508), abs=0.01)
        index = read_slice_materials(tmp_path / "slices" / f"slice_{s:05d}.png", palette)
        expected = voxels[::-1, :, voxels.shape[-1] - 1 - s // 2].repeat(2, axis=0).repeat(2, axis=1)
        assert np.array_equal(index, expected), f"slice {s}"
        counts += np.bincount(index.ravel(), minlength=2)
    assert list(counts) == [8 * np.count_nonzero(voxels == m) for m in range(2)]
    assert report["slices"]["pixel_counts"] == dict(zip(NAMES, counts.tolist()))

    # 3MF: one object per material, its base material and colour; volumes as the voxels.
    bases, objects = read_3mf(tmp_path / "job.3mf")
    assert bases == {name: _hex(palette[name]) for name in NAMES}
    assert {name: pindex for name, (pindex, _) in objects.items()} == {"resin": 0, "support": 1}
    for name, (_, surface) in objects.items():
        assert surface.is_watertight and surface.volume == pytest.approx(exact[name], rel=1e-9)

    # STL per material (single precision), watertight in a reader that merges equal positions: the parts of
    # a solid that touch along an edge (the random volume has many) lie 1 um apart at its midpoint.
    meshes = {mesh.name: mesh for mesh in printer.material_meshes(printer.print_stack(volume, "resin", 0.3))}
    for name in NAMES:
        stl = trimesh.load(tmp_path / f"{name}.stl")  # vertices merged by position
        assert stl.is_watertight and stl.is_winding_consistent
        mesh = meshes[name]
        assert len(mesh.midpoints) > 0
        assert not trimesh.Trimesh(mesh.vertices, mesh.faces).is_watertight  # the midpoints on the edge merge
        apart = mesh.parts_apart(printer.STL_SEPARATION_MM)
        moved = np.linalg.norm(apart - mesh.vertices, axis=1)
        assert np.allclose(moved[mesh.midpoints], printer.STL_SEPARATION_MM) and moved.sum() == pytest.approx(
            printer.STL_SEPARATION_MM * len(mesh.midpoints))
        # Each moved midpoint, inward, takes from its part at most a cone of its faces' area times the distance.
        separated = trimesh.Trimesh(apart, mesh.faces, process=False)
        assert stl.volume == pytest.approx(separated.volume, rel=1e-6)
        touching = np.isin(mesh.faces, mesh.midpoints).any(axis=1)
        bound = printer.STL_SEPARATION_MM * trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).area_faces[
            touching].sum() / 3.0
        assert 0.0 < exact[name] - separated.volume <= bound
    assert (tmp_path / "job.json").is_file()


def test_the_job_files_are_byte_reproducible(tmp_path):
    volume = random_volume(7, ny=6, nx=8)
    printer.write_printer_job(volume, "resin", PARAMS, tmp_path / "first")
    time.sleep(2.1)  # zip dates have a resolution of 2 s
    printer.write_printer_job(volume, "resin", PARAMS, tmp_path / "second")
    files = sorted(path.relative_to(tmp_path / "first") for path in (tmp_path / "first").rglob("*") if path.is_file())
    assert Path("job.3mf") in files and Path("resin.stl") in files
    for name in files:
        if name.name != "job.json":  # its timings differ
            assert (tmp_path / "first" / name).read_bytes() == (tmp_path / "second" / name).read_bytes(), name


def test_coarse_slices_sample_the_voxels_at_their_centres(tmp_path):
    # 0.2 mm slices: each centre lies on a z step boundary and takes the voxel below it.
    volume = random_volume(9, ny=5, nx=6)
    report = printer.write_printer_job(volume, "resin", printer.PrinterParams(0.2, 0.1, 0.4), tmp_path)
    assert not report["slices"]["refines_voxels"] and not report["checks"]["slices_match_voxels"]
    voxels = voxelise(volume, 4)
    assert report["slices"]["count"] == voxels.shape[-1] // 2
    palette = material_colours(NAMES)
    for s in range(report["slices"]["count"]):
        below_centre = voxels.shape[-1] - 2 * s - 1  # z steps from the top of the cap to the centre, floored
        index = read_slice_materials(tmp_path / "slices" / f"slice_{s:05d}.png", palette)
        assert np.array_equal(index, voxels[::-1, :, below_centre]), f"slice {s}"


def test_rewriting_a_job_removes_stale_slices(tmp_path):
    volume = random_volume(6, ny=4, nx=5)
    printer.write_printer_job(volume, "resin", printer.PrinterParams(0.05, 0.1, 0.3), tmp_path)
    report = printer.write_printer_job(volume, "resin", printer.PrinterParams(0.1, 0.1, 0.3), tmp_path)
    assert len(list((tmp_path / "slices").iterdir())) == report["slices"]["count"]


def test_bad_volumes_and_parameters_are_rejected(tmp_path):
    volume = random_volume(7, ny=3, nx=4)
    with pytest.raises(ValueError, match="resin material 'wax'"):
        printer.print_stack(volume, "wax", 0.3)
    boundaries = volume.boundaries.copy()
    boundaries[1, 2, 3] += 0.03
    off_grid = LayeredVolume(NAMES, volume.materials, np.maximum.accumulate(boundaries, axis=-1), (VOXEL,) * 3)
    with pytest.raises(ValueError, match=r"column \(y=1, x=2\).*z grid"):
        printer.print_stack(off_grid, "resin", 0.3)
    support_top = LayeredVolume.homogeneous(((SUPPORT, 4), (RESIN, 16)), hardware(4, 3), NAMES)
    with pytest.raises(ValueError, match="cap_mm is 0"):
        printer.print_stack(support_top, "resin", 0.0)
    with pytest.raises(ValueError, match="cap_mm = 0.25 mm is not a whole number"):
        printer.print_stack(support_top, "resin", 0.25)
    three = LayeredVolume(NAMES + ("wax",), volume.materials, volume.boundaries, (VOXEL,) * 3)
    with pytest.raises(ValueError, match="two basis materials"):
        printer.print_stack(three, "resin", 0.3)
    resin_colour = printer._hex_colour(material_colours(NAMES)["resin"])
    with pytest.raises(ValueError, match="reads as empty"):
        printer.write_printer_job(volume, "resin", printer.PrinterParams(0.1, 0.1, 0.3, empty_colour=resin_colour),
                                  tmp_path)
    with pytest.raises(ValueError, match="slice_mm must be positive"):
        printer.PrinterParams(0.0, 0.1, 0.3)


def test_slices_at_the_printers_layers_and_dpi_sample_the_voxels_and_leave_the_overhang_empty(tmp_path):
    """0.027 mm slices of 600 x 300 dpi over 0.1 mm voxels: neither divides the other, so each pixel takes the
    voxel at its centre, and the pixels whose centre overhangs the block are empty (black)."""
    volume = random_volume(11, ny=5, nx=6, steps=10)
    params = printer.PrinterParams(slice_mm=0.027, pixel_mm=(25.4 / 600, 25.4 / 300), cap_mm=0.3)
    report = printer.write_printer_job(volume, "resin", params, tmp_path)["slices"]
    stack = printer.print_stack(volume, "resin", 0.3)
    voxels = voxelise(volume, stack.cap_steps)  # [y, x, from the top of the cap]
    width, depth, height = stack.extent_mm  # 0.6 x 0.5 x 1.3 mm
    assert (report["width_px"], report["height_px"], report["count"]) == (15, 6, 49)  # ceil(0.6 / 0.0423), ...
    assert report["dpi"] == [600.0, 300.0] and not report["refines_voxels"]
    palette = material_colours(NAMES)
    colours = np.array([np.rint(255 * np.array(palette[name])) for name in NAMES] + [[0, 0, 0]])
    x = (np.arange(15) + 0.5) * params.pixel_mm[0]
    y = depth - (np.arange(6) + 0.5) * params.pixel_mm[1]
    empty = 0
    for s in range(49):
        image = np.asarray(Image.open(tmp_path / "slices" / f"slice_{s:05d}.png"))
        assert Image.open(tmp_path / "slices" / f"slice_{s:05d}.png").info["dpi"] == pytest.approx((600, 300), abs=0.01)
        z = (s + 0.5) * 0.027
        k = int(np.floor((height - z) / VOXEL + 1e-9))
        for r in range(6):
            for c in range(15):
                beyond = x[c] >= width or y[r] < 0 or z >= height
                expected = 2 if beyond else voxels[int(y[r] / VOXEL), int(x[c] / VOXEL), k]
                assert np.array_equal(image[r, c], colours[expected]), (s, r, c)
                empty += beyond
    assert report["empty_pixels"] == empty > 0 and report["empty_colour"] == "#000000"


def test_3mf_loads_in_trimesh(tmp_path):
    for module in ("networkx", "lxml"):  # what trimesh reads 3MF scenes with
        pytest.importorskip(module)
    volume = random_volume(8, ny=6, nx=7)
    printer.write_printer_job(volume, "resin", PARAMS, tmp_path)
    voxels = voxelise(volume, printer.print_stack(volume, "resin", 0.3).cap_steps)
    scene = trimesh.load(tmp_path / "job.3mf")
    assert sorted(scene.geometry) == sorted(NAMES)
    for m, name in enumerate(NAMES):
        assert scene.geometry[name].volume == pytest.approx(np.count_nonzero(voxels == m) * VOXEL**3, rel=1e-9)
