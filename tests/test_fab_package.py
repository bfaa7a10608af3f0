"""The job archive: manifest schema, checksums, setup sheet, and re-assembly of the block from the archive."""

import base64
import copy
import hashlib
import io
import json
import re
import shutil
import subprocess
import time
import zipfile

import jsonschema
import numpy as np
import pytest
import trimesh
from matplotlib import colors
from PIL import Image
from sssfab import provenance
from sssfab.fab import archive as job_archive
from sssfab.fab import manifest as job_manifest
from sssfab.fab import package as job_package
from sssfab.fab import reassembly, solids, split
from sssfab.fab import sheet as setup_sheet
from sssfab.fab.colours import PALETTE, material_colours
from sssfab.fab.heightfield import Heightfield, Piece
from sssfab.fab.tools import tool_table
from sssfab.io import InputError
from sssfab.material import Material
from sssfab.targets import TargetSpec
from sssfab.volume import Hardware, LayeredVolume

PITCH = (1.0, 0.9)
NODES = (8, 10)  # rows (y) x columns (x): a 10 x 8 node grid, 9 x 7 columns
THICKNESS = 3.0
SPLIT_DEPTH = 1.5  # layer 1 is cut at this plane into an upper and a lower piece
MATERIALS = ("marble", "jade", "wax")
HASH = "0123456789ab"
VERSIONS = {"sssfab": "0.1.0", "trimesh": trimesh.__version__}
BOTTOM_FIRST = ["layer2", "layer1-lower", "layer1-upper", "layer0"]
TILED_THICKNESS = 4.0


def boundary(mean, amplitude, phase) -> Heightfield:
    j, i = np.mgrid[0 : NODES[0], 0 : NODES[1]]
    return Heightfield(mean + amplitude * np.sin(0.7 * i + phase) * np.cos(0.5 * j + phase), PITCH)


def make_job():
    """The 3-layer stack's pieces, its volume and its hardware."""
    upper, lower = boundary(1.0, 0.3, 0.2), boundary(2.0, 0.3, 1.1)  # depths of boundaries 0|1 and 1|2 (mm)
    pieces = [
        Piece("layer0", 0, "marble", "top", 0.0, upper),
        Piece("layer1-upper", 1, "jade", "bottom", SPLIT_DEPTH, upper),
        Piece("layer1-lower", 1, "jade", "top", SPLIT_DEPTH, lower),
        Piece("layer2", 2, "wax", "bottom", THICKNESS, lower),
    ]
    ny, nx = upper.cells
    boundaries = np.stack([np.zeros((ny, nx)), upper.cell_means(), lower.cell_means(),
                           np.full((ny, nx), THICKNESS)], axis=-1)
    materials = np.broadcast_to(np.arange(3, dtype=np.int16), (ny, nx, 3)).copy()
    volume = LayeredVolume(MATERIALS, materials, boundaries, (PITCH[0], PITCH[1], 0.1))
    hardware = Hardware("test-mill", "mill", 3, 0.1, (PITCH[0], PITCH[1], 0.1),
                        (nx * PITCH[0], ny * PITCH[1], THICKNESS))
    return pieces, volume, hardware


def write_job_files(directory, pieces, volume):
    """STL (ASCII, exact coordinates), dummy STEP and G-code per piece and the volume: archive name -> path."""
    files, roles = {}, piece_roles(pieces)
    for piece in pieces:
        vertices, faces = piece.mesh()
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        for role, text in (("stl", mesh.export(file_type="stl_ascii")),
                           ("step", f"ISO-10303-21; dummy solid of {piece.name}\n"),
                           ("gcode", f"(program of {piece.name})\nG21 G90\nT1 M6\nG0 Z5\nM30\n")):
            name = roles[piece.name][role]
            (directory / name).parent.mkdir(exist_ok=True)
            (directory / name).write_text(text)
            files[name] = directory / name
    volume.save(directory / "volume.npz")
    files["volume.npz"] = directory / "volume.npz"
    (directory / "assembly.step").write_text("ISO-10303-21; dummy assembly\n")
    files["assembly.step"] = directory / "assembly.step"
    for name in ("tools.tbl", "tools.json"):
        (directory / name).write_text(f"dummy {name}\n")
        files[name] = directory / name
    return files


def piece_roles(pieces):
    return {p.name: {"gcode": f"gcode/{p.name}.nc", "step": f"step/{p.name}.step", "stl": f"stl/{p.name}.stl"}
            for p in pieces}


def mill_manifest(pieces, hardware, stock_z=4.0):
    tools = tool_table([{"number": 1, "kind": "flat", "diameter_mm": 6.0, "flute_length_mm": 20.0},
                        {"number": 4, "kind": "ball", "diameter_mm": 1.0, "flute_length_mm": 8.0}])
    return job_manifest.build_manifest(
        "mill", hardware, hardware.volume_mm, pieces,
        stock_sizes={p.name: (p.extent_mm[0] + 1.0, p.extent_mm[1] + 1.0, stock_z) for p in pieces},
        tools={p.name: [tools[1], tools[4]] for p in pieces},
        materials=MATERIALS,
        files={"volume": "volume.npz", "pieces": piece_roles(pieces), "assembly": "assembly.step",
               "tool_table": "tools.tbl", "tool_library": "tools.json"},
        config_hash=HASH, versions=VERSIONS, extra={"envelope_mm": (660, 460, 610)},
    )


def make_tiled_job():
    """A 3-layer stack of 8 x 6 columns whose middle layer's sides overlap in depth, split by the splitter."""
    j, i = np.mgrid[0:7, 0:9]
    top = 0.5 + 1.4 * np.exp(-((i - 1.0) ** 2 + (j - 2.0) ** 2) / 3.0)  # dips to 1.9 mm near x = 1
    bottom = 3.2 - 1.6 * np.exp(-((i - 7.0) ** 2 + (j - 4.0) ** 2) / 3.0)  # rises to 1.6 mm near x = 7
    surfaces = [Heightfield(nodes, PITCH) for nodes in (0.0 * top, top, bottom, 0.0 * top + TILED_THICKNESS)]
    depths = np.stack([surface.cell_means() for surface in surfaces], axis=-1)
    ny, nx = depths.shape[:2]
    materials = np.broadcast_to(np.arange(3, dtype=np.int16), (ny, nx, 3)).copy()
    volume = LayeredVolume(MATERIALS, materials, depths, (PITCH[0], PITCH[1], 0.1))
    hardware = Hardware("test-mill", "mill", 3, 0.1, (PITCH[0], PITCH[1], 0.1),
                        (nx * PITCH[0], ny * PITCH[1], TILED_THICKNESS))
    return split.split_layers(volume, surfaces, 0.4), volume, hardware


def packaged(directory, pieces, volume, hardware):
    """The job's files, manifest, setup sheet and archive written into ``directory``."""
    files = write_job_files(directory, pieces, volume)
    manifest = mill_manifest(pieces, hardware)
    sheet = directory / "setup.html"
    setup_sheet.write_setup_sheet(sheet, manifest, pieces, material_colours(MATERIALS))
    archive = directory / "job.zip"
    job_archive.write_package(archive, manifest, files, sheet)
    return {"dir": directory, "pieces": pieces, "volume": volume, "hardware": hardware, "files": files,
            "manifest": manifest, "sheet": sheet, "archive": archive}


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    return packaged(tmp_path_factory.mktemp("job"), *make_job())


@pytest.fixture(scope="module")
def tiled_job(tmp_path_factory):
    return packaged(tmp_path_factory.mktemp("tiled"), *make_tiled_job())


def repackage(job, manifest, name):
    path = job["dir"] / name
    job_archive.write_package(path, manifest, job["files"], job["sheet"])
    return path


def rewrite_zip(source, target, change):
    """Copy an archive member by member; ``change(name, data)`` returns the new bytes or None to drop it."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for name in old.namelist():
            data = change(name, old.read(name))
            if data is not None:
                new.writestr(name, data)


def test_manifest_follows_the_schema_and_the_pieces(job):
    manifest, pieces = job["manifest"], job["pieces"]
    jsonschema.validate(json.loads(json.dumps(manifest)), job_manifest.manifest_schema())
    assert manifest["assembly_order"] == BOTTOM_FIRST
    assert manifest["block"]["size_mm"] == [9.0, 7 * 0.9, THICKNESS]
    for entry, piece in zip(manifest["pieces"], pieces):
        assert entry["name"] == piece.name and entry["material"] == piece.material
        np.testing.assert_array_equal(np.array(entry["to_stack"]), piece.to_stack())
        assert entry["tools"] == [1, 4]
        assert entry["max_height_mm"] == pytest.approx(piece.thickness().nodes.max(), abs=1e-12)
    assert [t["number"] for t in manifest["tools"]] == [1, 4]


@pytest.mark.parametrize("path, named", [
    (("config_hash",), r"\$: 'config_hash' is a required property"),
    (("versions", "sssfab"), r"\$\.versions: 'sssfab' is a required property"),
    (("pieces", 1, "to_stack"), r"\$\.pieces\[1\]: 'to_stack' is a required property"),
    (("machine", "name"), r"\$\.machine: 'name' is a required property"),
])
def test_missing_required_field_is_named(job, path, named):
    manifest = copy.deepcopy(job["manifest"])
    holder = manifest
    for key in path[:-1]:
        holder = holder[key]
    del holder[path[-1]]
    with pytest.raises(ValueError, match=named):
        job_manifest.validate_manifest(manifest)


def test_inconsistent_manifest_is_rejected(job):
    unknown_tool = copy.deepcopy(job["manifest"])
    unknown_tool["pieces"][2]["tools"] = [1, 9]
    with pytest.raises(ValueError, match=r"\$\.pieces\[2\]\.tools: tool 9 is not in \$\.tools"):
        job_manifest.validate_manifest(unknown_tool)
    mirrored = copy.deepcopy(job["manifest"])
    mirrored["pieces"][0]["to_stack"][1][1] = 1.0  # a mirror in z only: not a rigid motion
    with pytest.raises(ValueError, match=r"\$\.pieces\[0\]\.to_stack: .* is not a rotation"):
        job_manifest.validate_manifest(mirrored)
    bad_row = copy.deepcopy(job["manifest"])
    bad_row["pieces"][0]["to_stack"][3] = [0, 0, 1, 1]
    with pytest.raises(ValueError, match=r"\$\.pieces\[0\]\.to_stack\[3\]: .* was expected"):
        job_manifest.validate_manifest(bad_row)


def test_stock_lower_than_the_piece_is_rejected(job):
    thickest = max(p.machining_heights().nodes.max() for p in job["pieces"])
    with pytest.raises(ValueError, match=r"stock_sizes\['layer\d.*'\]"):
        mill_manifest(job["pieces"], job["hardware"], stock_z=0.5 * thickest)


def test_package_checksums_verify_with_sha256sum(job, tmp_path):
    assert job_archive.verify_package(job["archive"]) == job["manifest"]
    with zipfile.ZipFile(job["archive"]) as archive:
        names = set(archive.namelist())
        archive.extractall(tmp_path)
    assert names == {"manifest.json", "setup.html", "SHA256SUMS", *job["files"]}
    listed = (tmp_path / "SHA256SUMS").read_text().splitlines()
    assert {line.split("  ", 1)[1] for line in listed} == names - {"SHA256SUMS"}
    for line in listed:
        digest, name = line.split("  ", 1)
        assert hashlib.sha256((tmp_path / name).read_bytes()).hexdigest() == digest
    if shutil.which("sha256sum"):
        subprocess.run(["sha256sum", "--quiet", "-c", "SHA256SUMS"], cwd=tmp_path, check=True)


def test_package_holds_exactly_the_named_files(job):
    files = dict(job["files"])
    del files["stl/layer2.stl"]
    with pytest.raises(ValueError, match=r"named but not given \['stl/layer2\.stl'\]"):
        job_archive.write_package(job["dir"] / "short.zip", job["manifest"], files, job["sheet"])
    assert not (job["dir"] / "short.zip").exists()


def test_installed_versions():
    assert provenance.installed_versions(["numpy", "trimesh"]) == {"numpy": np.__version__, "trimesh": trimesh.__version__}
    with pytest.raises(ValueError, match="'no-such-package' is not installed"):
        provenance.installed_versions(["no-such-package"])


def test_package_is_reproducible(job):
    again = repackage(job, job["manifest"], "again.zip")
    assert again.read_bytes() == job["archive"].read_bytes()


def test_archive_of_real_files_is_byte_reproducible(tmp_path, monkeypatch):
    """The same job made again later, its solids, STEP files and setup sheet included, gives the same archive
    bytes: members in a fixed order, each with the fixed date and permissions."""
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    pieces, volume, hardware = make_job()

    def made(directory):
        directory.mkdir()
        files = write_job_files(directory, pieces, volume)
        for piece in pieces:
            solids.write_step(files[piece_roles(pieces)[piece.name]["step"]], solids.piece_solid(piece), piece.name)
        solids.write_assembly_step(files["assembly.step"], pieces, material_colours(MATERIALS))
        manifest = mill_manifest(pieces, hardware)
        setup_sheet.write_setup_sheet(directory / "setup.html", manifest, pieces, material_colours(MATERIALS))
        job_archive.write_package(directory / "job.zip", manifest, files, directory / "setup.html")
        return (directory / "job.zip").read_bytes()

    first = made(tmp_path / "first")
    time.sleep(2.1)  # zip dates have two-second steps
    assert made(tmp_path / "second") == first
    with zipfile.ZipFile(io.BytesIO(first)) as archive:
        members = archive.infolist()
    names = [member.filename for member in members]
    assert names[:2] == ["manifest.json", "setup.html"] and names[-1] == "SHA256SUMS"
    assert names[2:-1] == sorted(names[2:-1])
    assert {(m.date_time, m.create_system, m.external_attr >> 16) for m in members} == {((1980, 1, 1, 0, 0, 0), 3, 0o644)}


def test_source_date_epoch_dates_the_members(job, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    with zipfile.ZipFile(repackage(job, job["manifest"], "dated.zip")) as archive:
        assert {member.date_time for member in archive.infolist()} == {(2023, 11, 14, 22, 13, 20)}
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "0")  # before 1980: zip cannot hold it
    assert job_archive.source_date() == job_archive.EPOCH
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "soon")
    with pytest.raises(ValueError, match="SOURCE_DATE_EPOCH = 'soon': expected whole seconds"):
        job_archive.source_date()


def test_tampered_member_is_named(job, tmp_path):
    tampered = tmp_path / "tampered.zip"
    rewrite_zip(job["archive"], tampered,
                lambda name, data: data.replace(b"G0 Z5", b"G0 Z0") if name == "gcode/layer1-lower.nc" else data)
    with pytest.raises(InputError, match=r"member gcode/layer1-lower\.nc: sha256 .* differs"):
        job_archive.verify_package(tampered)
    unlisted = tmp_path / "unlisted.zip"
    rewrite_zip(job["archive"], unlisted, lambda name, data: data)
    with zipfile.ZipFile(unlisted, "a") as archive:
        archive.writestr("notes.txt", "stray")
    with pytest.raises(InputError, match=r"member notes\.txt: no checksum"):
        job_archive.verify_package(unlisted)
    invalid = tmp_path / "invalid.zip"
    manifest = copy.deepcopy(job["manifest"])
    del manifest["config_hash"]
    text = json.dumps(manifest).encode()
    rewrite_zip(job["archive"], invalid, lambda name, data: text if name == "manifest.json" else re.sub(
        rb"[0-9a-f]{64}(?=  manifest.json)", hashlib.sha256(text).hexdigest().encode(), data)
        if name == "SHA256SUMS" else data)
    with pytest.raises(InputError, match=r"member manifest\.json: manifest: \$: 'config_hash' is a required"):
        job_archive.verify_package(invalid)
    dropped = tmp_path / "dropped.zip"
    rewrite_zip(job["archive"], dropped, lambda name, data: None if name == "stl/layer0.stl" else data)
    with pytest.raises(InputError, match=r"member stl/layer0\.stl: missing"):
        job_archive.verify_package(dropped)


def test_reassembly_gives_the_block_back_exactly(job):
    report = reassembly.reassemble(job["archive"])
    assert report.ok, report.failures
    block = 9.0 * 7 * 0.9 * THICKNESS
    assert abs(report.pieces_volume_mm3 - block) <= 1e-9 * block
    assert abs(report.union_volume_mm3 - block) <= 1e-9 * block
    assert report.uncovered_volume_mm3 <= 1e-9 * block
    assert abs(report.overlap_mm3) <= 1e-9 * block and report.overlapping_pairs_mm3 == {}
    np.testing.assert_allclose(report.union_bounds, [0, 0, -THICKNESS, 9.0, 6.3, 0], atol=1e-12)
    for check, piece in zip(report.pieces, job["pieces"]):
        assert check.volume_mm3 == pytest.approx(piece.volume_mm3(), rel=1e-12)
        assert check.material_at_sample == piece.material
        x, y, z = check.sample_point
        depth = piece.surface.at(x, y)
        assert min(depth, piece.flat_depth_mm) < -z < max(depth, piece.flat_depth_mm)  # inside the piece
    assert json.loads(json.dumps(report.to_dict()))["ok"] is True


def test_a_piece_left_unflipped_fails_reassembly(job):
    manifest = copy.deepcopy(job["manifest"])
    entry = next(p for p in manifest["pieces"] if p["name"] == "layer1-lower")
    assert entry["flat"] == "top"
    offset = np.eye(4)
    offset[2, 3] = -(entry["flat_depth_mm"] + entry["max_height_mm"])  # inside the block's depth, not turned over
    entry["to_stack"] = offset.tolist()
    report = reassembly.reassemble(repackage(job, manifest, "unflipped.zip"))
    assert not report.ok
    assert report.overlap_mm3 > 0.01
    assert any(re.search(r"pieces .*layer1-lower.* overlap", failure) for failure in report.failures)
    assert all("layer1-lower" in pair for pair in report.overlapping_pairs_mm3)
    assert any("uncovered" in failure for failure in report.failures)


def test_a_piece_of_the_wrong_material_fails_reassembly(job):
    manifest = copy.deepcopy(job["manifest"])
    manifest["pieces"][0]["material"] = "wax"
    report = reassembly.reassemble(repackage(job, manifest, "wrong-material.zip"))
    assert report.failures == [f"piece layer0: the volume holds 'marble' at {report.pieces[0].sample_point}, "
                               "the piece is 'wax'"]


def test_tiled_pieces_reassemble_into_the_block_exactly(tiled_job):
    pieces, manifest = tiled_job["pieces"], tiled_job["manifest"]
    tiled = [p for p in pieces if "-t" in p.name]
    assert len(tiled) >= 4 and any(p.origin_mm != (0.0, 0.0) for p in tiled)
    for entry, piece in zip(manifest["pieces"], pieces):
        assert entry["origin_mm"] == list(piece.origin_mm)
        np.testing.assert_array_equal(np.array(entry["to_stack"]), piece.to_stack())
    report = reassembly.reassemble(tiled_job["archive"])
    assert report.ok, report.failures
    size = 8 * PITCH[0], 6 * PITCH[1], TILED_THICKNESS
    block = float(np.prod(size))
    assert abs(report.pieces_volume_mm3 - block) <= 1e-9 * block
    assert abs(report.union_volume_mm3 - block) <= 1e-9 * block
    assert report.uncovered_volume_mm3 <= 1e-9 * block and abs(report.overlap_mm3) <= 1e-9 * block
    np.testing.assert_allclose(report.union_bounds, [0, 0, -size[2], size[0], size[1], 0], atol=1e-12)
    for check, piece in zip(report.pieces, pieces):
        assert check.material_at_sample == piece.material
        x, y, z = check.sample_point
        (ox, oy), (ex, ey) = piece.origin_mm, piece.extent_mm
        assert ox < x < ox + ex and oy < y < oy + ey
        depth = piece.surface.at(x - ox, y - oy)
        assert min(depth, piece.flat_depth_mm) < -z < max(depth, piece.flat_depth_mm)  # inside the piece
    text = tiled_job["sheet"].read_text()
    for piece in pieces:
        assert f"from x = {piece.origin_mm[0]:g}, y = {piece.origin_mm[1]:g} mm (its place in the stack)" in text


def test_a_wrong_origin_fails_reassembly(tiled_job):
    manifest = copy.deepcopy(tiled_job["manifest"])
    entry = next(p for p in manifest["pieces"] if p["origin_mm"][0] > 0)
    entry["origin_mm"] = [entry["origin_mm"][0] - PITCH[0], entry["origin_mm"][1]]
    report = reassembly.reassemble(repackage(tiled_job, manifest, "wrong-origin.zip"))
    assert len(report.failures) == 1  # the pieces themselves still tile the block
    assert re.fullmatch(rf"piece {entry['name']}: its STL placed by to_stack starts at \[.*\] mm, "
                        rf"the manifest's origin_mm is \[{entry['origin_mm'][0]}, {entry['origin_mm'][1]}\] mm",
                        report.failures[0])
    # Moved with its origin, the piece overlaps its neighbour and leaves its own place uncovered.
    entry["to_stack"][0][3] -= PITCH[0]
    report = reassembly.reassemble(repackage(tiled_job, manifest, "moved.zip"))
    assert not report.ok and report.overlap_mm3 > 0.01 and report.uncovered_volume_mm3 > 0.01
    assert all(entry["name"] in pair for pair in report.overlapping_pairs_mm3)


def test_a_piece_outside_the_block_is_rejected(tiled_job):
    pieces = list(tiled_job["pieces"])
    piece = next(p for p in pieces if p.origin_mm[0] > 0)
    moved = Piece(piece.name, piece.layer, piece.material, piece.flat, piece.flat_depth_mm, piece.surface,
                  (piece.origin_mm[0] + PITCH[0], piece.origin_mm[1]))
    pieces[pieces.index(piece)] = moved
    with pytest.raises(ValueError, match=rf"piece {piece.name}: its footprint from .* leaves the block's"):
        mill_manifest(pieces, tiled_job["hardware"])


def embedded_images(text):
    return [Image.open(io.BytesIO(base64.b64decode(data)))
            for data in re.findall(r'<img [^>]*src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)]


def test_setup_sheet_shows_each_piece_and_the_stack(job):
    text = job["sheet"].read_text()
    images = embedded_images(text)
    assert len(images) == len(job["pieces"]) + 1 == text.count("<img ")
    assert all(image.format == "PNG" and min(image.size) > 50 for image in images)
    assert "UV-sensitive glass glue" in text
    for step, name in enumerate(BOTTOM_FIRST, start=1):
        assert f"<h2>Piece {step}: {name}</h2>" in text and f"gcode/{name}.nc" in text
    assert "turned over about the x axis" in text and "as milled" in text


def test_printer_job_has_no_pieces_and_a_cap_note(job, tmp_path):
    _, volume, _ = make_job()
    hardware = Hardware("test-printer", "printer", 3, 0.1, (PITCH[0], PITCH[1], 0.1), (9.0, 6.3, THICKNESS))
    files = {"volume": "volume.npz", "model_3mf": "job.3mf", "meshes": {"marble": "marble.stl", "jade": "jade.stl"},
             "slices": [f"slices/{k:03d}.png" for k in range(30)]}
    cap = {"material": "marble", "thickness_mm": 0.3}
    marble = Material("marble", np.array([0.0021, 0.0041, 0.0071]), np.array([2.19, 2.62, 3.00]))  # Jensen 2001
    manifest = job_manifest.build_manifest("printer", hardware, hardware.volume_mm, [], {}, {},
                                           [marble, "jade", "wax"], files, HASH, VERSIONS, extra={"cap": cap})
    jsonschema.validate(manifest, job_manifest.manifest_schema())
    assert manifest["printer"]["cap"] == cap and "pieces" not in manifest
    assert manifest["materials"][0] == {"name": "marble", "sigma_a": [0.0021, 0.0041, 0.0071],
                                        "sigma_s_prime": [2.19, 2.62, 3.0], "eta": 1.5}
    sheet = tmp_path / "setup.html"
    setup_sheet.write_setup_sheet(sheet, manifest, [], material_colours(MATERIALS), volume=volume)
    text = sheet.read_text()
    assert len(embedded_images(text)) == 1
    assert "The top 0.3 mm of marble is a cap added for printing only" in text
    assert "sigma_s' = 2.19, 2.62, 3 mm^-1" in text
    assert "<h1>Printing job: stage key 0123456789ab</h1>" in text
    assert ("30 images in print order: slices/000.png lies on the build tray (the block's bottom face), "
            "slices/029.png is the top slice") in text and "top slice first" not in text
    with pytest.raises(ValueError, match="a printer job has no pieces to re-assemble"):
        job_archive.write_package(tmp_path / "printer.zip", manifest, {name: sheet for name in job_manifest.manifest_files(
            manifest)}, sheet)
        reassembly.reassemble(tmp_path / "printer.zip")
    with_pieces = dict(manifest, pieces=job["manifest"]["pieces"])
    with pytest.raises(ValueError, match=r"\$\.pieces: a printer job has no pieces"):
        job_manifest.validate_manifest(with_pieces)
    with pytest.raises(ValueError, match=r"\$\.printer: material 'wood' is not in \$\.materials"):
        job_manifest.validate_manifest(dict(manifest, printer=dict(manifest["printer"], cap={**cap, "material": "wood"})))


MILL_MATERIALS = ("white", "translucent", "red")  # config/mill.yaml's
FLAT_SIZE = (10.0, 8.0, 130.0)


def flat_mill_job(target=None):
    """(pieces, manifest) of a 1 mm red layer on a 129 mm white one, both pieces flat, 10 x 8 mm."""
    nodes = np.zeros((9, 11))
    pieces = [Piece("layer0", 0, "red", "bottom", 1.0, Heightfield(nodes, (1.0, 1.0))),
              Piece("layer1", 1, "white", "bottom", FLAT_SIZE[2], Heightfield(nodes + 1.0, (1.0, 1.0)))]
    hardware = Hardware("mill", "mill", 3, 1.0, (1.0, 1.0, 0.1), FLAT_SIZE)
    tool = tool_table([{"number": 1, "kind": "flat", "diameter_mm": 6.0, "flute_length_mm": 30.0}])[1]
    manifest = job_manifest.build_manifest(
        "mill", hardware, FLAT_SIZE, pieces,
        stock_sizes={p.name: (*FLAT_SIZE[:2], p.machining_heights().nodes.max() + 1.0) for p in pieces},
        tools={p.name: [tool] for p in pieces}, materials=MILL_MATERIALS,
        files={"volume": "volume.npz", "pieces": piece_roles(pieces), "assembly": "assembly.step",
               "tool_table": "tools.tbl", "tool_library": "tools.json"},
        config_hash=HASH, versions=VERSIONS)
    if target:
        manifest["target"] = target
    return pieces, manifest


def drawn_png(figure):
    """Draw ``figure`` as the sheet does (so that its ticks and labels are final)."""
    figure.savefig(io.BytesIO(), format="png")
    return figure


def test_material_colours_follow_the_names():
    colours = material_colours(MILL_MATERIALS)
    white, translucent, red = (np.array(colours[name]) for name in MILL_MATERIALS)
    assert np.allclose(white, 0.92)  # white, but not the page's white
    assert red[0] > 0.9 and red[1:].max() < 0.1
    assert translucent.min() > 0.6 and translucent[2] > translucent[0]  # a pale glass blue
    unnamed = material_colours(("red_resin", "jade", "wax"))
    assert unnamed["red_resin"] == colours["red"]
    for name in ("jade", "wax"):  # palette colours, unlike the named red
        assert np.linalg.norm(np.subtract(unnamed[name], unnamed["red_resin"])) >= 0.3
    twice = material_colours(("white", "white-2", "black"))
    assert len(set(twice.values())) == 3 and min(max(rgb) for rgb in twice.values()) > 0  # distinct, none black
    # no colour names: the palette, in the names' order, whatever the order they are listed in
    assert material_colours(MATERIALS) == dict(zip(sorted(MATERIALS), PALETTE[:3]))
    assert material_colours(MATERIALS[::-1]) == material_colours(MATERIALS)


def test_mill_sheet_draws_each_material_in_its_colour():
    pieces, manifest = flat_mill_job()
    colours = material_colours(MILL_MATERIALS)
    figure = setup_sheet.stack_figure(manifest, {p.name: p for p in pieces}, colours)
    assembled, exploded = figure.axes[:2]
    bottom_first = ["white", "red"]  # layer1, then layer0 on it
    for axes in (assembled, exploded):
        assert [tuple(c.get_facecolor()[0][:3]) for c in axes.collections] == [colours[m] for m in bottom_first]
    legend = {text.get_text(): tuple(patch.get_facecolor()[:3])
              for text, patch in zip(figure.legends[0].get_texts(), figure.legends[0].get_patches())}
    assert legend == {"red": colours["red"], "white": colours["white"]}
    for piece in pieces:
        patch = setup_sheet.piece_figure(piece, colours).legends[0].get_patches()[0]
        assert tuple(patch.get_facecolor()[:3]) == colours[piece.material]


def test_height_map_of_a_flat_face_shows_its_one_height():
    pieces, _ = flat_mill_job()
    for piece, height in zip(pieces, ("1", "129")):
        figure = drawn_png(setup_sheet.piece_figure(piece, material_colours(MILL_MATERIALS)))
        bar = figure.axes[1]
        low, high = bar.get_ylim()
        assert high - low >= 0.1 - 1e-12 and low < float(height) < high
        assert [label.get_text() for label in bar.get_yticklabels()] == [height]
        assert bar.yaxis.get_offset_text().get_text() == ""
        assert figure.axes[0].images[0].origin == "lower"  # y up, as the split's plot


def test_stretched_depth_keeps_thin_layers_visible():
    depth = setup_sheet.StretchedDepth.of([1.0, 1.0 + 1e-12], 130.0)
    share = setup_sheet.MIN_LAYER_SHARE
    assert np.allclose(depth.faces_mm, [0.0, 1.0, 130.0]) and np.allclose(depth.drawn, [0.0, 130 * share, 130 * share + 129])
    assert depth.stretched and not setup_sheet.StretchedDepth.of([50.0], 100.0).stretched
    some = np.linspace(0.0, 130.0, 27)
    assert np.allclose(depth.depth_mm(depth.z(some)), some) and np.all(np.diff(depth.z(some)) < 0)


def test_mill_section_shows_the_thin_layer_with_thicknesses_and_a_scale():
    pieces, manifest = flat_mill_job()
    figure = drawn_png(setup_sheet.stack_figure(manifest, {p.name: p for p in pieces}, material_colours(MILL_MATERIALS)))
    assembled, exploded = figure.axes[:2]
    span = np.ptp(assembled.get_ylim())
    heights = [np.ptp(c.get_paths()[0].vertices[:, 1]) for c in assembled.collections]
    assert min(heights) >= setup_sheet.MIN_LAYER_SHARE * FLAT_SIZE[2] - 1e-9 and min(heights) > 0.1 * span
    assert [label.get_text() for label in assembled.get_yticklabels()] == ["0", "-1", "-130"]
    assert "thin layers drawn thicker" in assembled.get_ylabel()
    assert {text.get_text() for text in assembled.texts} == {"piece 1: 129 mm", "piece 2: 1 mm"}
    assert sorted(label.get_text() for label in exploded.get_yticklabels()) == ["-1", "-1", "-130", "0"]
    assert "(mm)" in exploded.get_ylabel()


def test_sheet_heading_target_and_predicted_error(tmp_path):
    pieces, manifest = flat_mill_job()
    sheet = tmp_path / "setup.html"
    setup_sheet.write_setup_sheet(sheet, manifest, pieces, material_colours(MILL_MATERIALS))
    text = sheet.read_text()
    assert "<h1>Milling job: stage key 0123456789ab</h1>" in text and " job on " not in text
    assert "<th>predicted error</th><td>not recorded in the manifest</td>" in text
    assert f"background:{colors.to_hex(material_colours(MILL_MATERIALS)['red'])}" in text
    marble = TargetSpec("preset", "marble", (0.0021, 0.0041, 0.0071), (2.19, 2.62, 3.0), 1.5)
    target = job_package.target_entry(marble, {"target": "marble", "relative_error": 0.0685})
    pieces, manifest = flat_mill_job(target)
    job_manifest.validate_manifest(manifest)
    setup_sheet.write_setup_sheet(sheet, manifest, pieces, material_colours(MILL_MATERIALS))
    text = sheet.read_text()
    assert "<h1>Milling job: marble</h1>" in text and "<title>Milling job: marble</title>" in text
    assert "<th>target</th><td>marble (preset); sigma_a = 0.0021, 0.0041, 0.0071 mm^-1 (R, G, B)" in text
    assert "<th>predicted error</th><td>0.0685 (Eq. 5, the final volume against the target)</td>" in text


def test_target_entry_reads_each_volume_stage_metrics():
    sample = TargetSpec("sample", "marble", eta=1.3, size=(32, 32), pitch_mm=1.0, window=7)
    assert job_package.target_entry(None, {"target": "marble", "relative_error": 0.0685}) == {
        "name": "marble", "relative_error": 0.0685}
    assert job_package.target_entry(sample, {"relative_error_initial": 0.1, "relative_error_quantised": 0.02}) == {
        "name": "marble", "source": "sample", "relative_error": 0.02}
    assert job_package.target_entry(sample, {"relative_error_volume": 0.03, "relative_error_with_film": 0.01}) == {
        "name": "marble", "source": "sample", "relative_error": 0.01}
    assert job_package.target_entry(None, None) == {}
    for bad in ({"relative_error": -1.0}, {"name": "marble", "colour": "red"}, {}):
        with pytest.raises(ValueError, match=r"\$\.target"):
            job_manifest.validate_manifest(dict(flat_mill_job()[1], target=bad))


def test_provenance_names_the_commit_the_machine_and_the_versions(tmp_path):
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    record = provenance.record(".", {"calibrate": {"key": "0" * 12, "params": {}, "files": {}}})
    assert record["commit"] == head and isinstance(record["modified"], bool)
    assert record["machine"]["cpus"] >= 1 and record["versions"]["numpy"] == np.__version__
    assert provenance.git_state(tmp_path) == {"commit": None, "modified": None}  # not a git work tree
