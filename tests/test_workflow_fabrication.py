"""The fabrication stages in the workflow: a tiny milling job run end to end, with a film, and its reruns."""

import hashlib
import json
import zipfile

import numpy as np
import pytest
from sssfab import io
from sssfab.fab import archive as job_archive
from sssfab.fab import gcode, reassembly
from test_workflow_dag import SnakemakeFailed, copy_workflow, keys_of, overrides, planned, snakemake

pytestmark = pytest.mark.slow  # whole-workflow runs of the fabrication stages

TINY_MILL = "tests/configs/tiny_mill.yaml"


def with_film(workdir):
    """An override that gives the job a film: a texture of one pixel per column (6 x 8)."""
    texture = np.linspace(0.3, 1.0, 6 * 8 * 3).reshape(6, 8, 3)
    io.write_exr(workdir / "texture.exr", texture, {})
    return overrides(workdir, "film", {"fabrication": {"film": {"texture": "texture.exr", "dpi": 100}}})


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    workdir = copy_workflow(tmp_path_factory.mktemp("mill"))
    film = with_film(workdir)
    snakemake(workdir, TINY_MILL, film, dry_run=False)
    return workdir, film


def test_the_job_archive_holds_verified_programs_and_re_assembles(made):
    workdir, _ = made
    keys = keys_of(workdir, "tiny-mill")
    assert set(keys) == {"calibrate", "gamut", "homogeneous", "split", "cad", "film", "package", "evaluate"}
    archive = workdir / f"results/package/{keys['package']}/job.zip"
    manifest = job_archive.verify_package(archive)
    assert manifest["kind"] == "mill" and manifest["config_hash"] == keys["package"]
    assert manifest["film"] == "film.png" and manifest["assembly_step"] == "assembly.step"
    assert [piece["name"] for piece in manifest["pieces"]] == list(reversed(manifest["assembly_order"]))
    assert reassembly.reassemble(archive).ok
    # the shop's tool files: LinuxCNC's table and the JSON library of the programs' tools
    with zipfile.ZipFile(archive) as job:
        table = job.read(manifest["tool_table"]).decode().splitlines()
        library = json.loads(job.read(manifest["tool_library"]))
    used = sorted({number for piece in manifest["pieces"] for number in piece["tools"]})
    diameters = {tool["number"]: tool["diameter_mm"] for tool in manifest["tools"]}
    assert [line.split()[:2] for line in table] == [[f"T{n}", f"P{n}"] for n in used]
    assert [float(line.split()[2][1:]) for line in table] == [diameters[n] for n in used]
    assert [tool["number"] for tool in library["tools"]] == used and library["units"] == "mm"
    # provenance: every stage that led to the archive, its key and settings (the copy is no git work tree)
    provenance = manifest["provenance"]
    upstream = ("calibrate", "gamut", "homogeneous", "split", "cad", "film", "package")
    assert {stage: entry["key"] for stage, entry in provenance["stages"].items()} == {s: keys[s] for s in upstream}
    assert provenance["stages"]["homogeneous"]["params"]["target"]["preset"] == "marble"
    texture_sha256 = hashlib.sha256((workdir / "texture.exr").read_bytes()).hexdigest()
    assert provenance["stages"]["film"]["files"]["texture.exr"] == texture_sha256
    assert provenance["commit"] is None and provenance["versions"]["sssfab"]
    cad = json.loads((workdir / f"results/cad/{keys['cad']}/cad.json").read_text())
    # per piece on the manifest and the sheet: machining time, lines, cutting data; the set-up once
    programs = {piece["name"]: piece["program"] for piece in manifest["pieces"]}
    assert programs == {piece["name"]: {"lines": piece["program"]["lines"], "minutes": piece["program"]["minutes"],
                                        "cutting": piece["cutting"]} for piece in cad["pieces"]}
    assert all([entry["tool"] for entry in program["cutting"]] == piece["tools"]
               for program, piece in zip(programs.values(), manifest["pieces"]))
    assert manifest["milling"]["work_offset"] == "G54" and manifest["milling"]["coolant"] == "air"
    sheet = (workdir / f"results/package/{keys['package']}/setup.html").read_text()
    assert "Set-up" in sheet and "no clamps" in sheet and "min at the programmed feeds" in sheet
    for piece in cad["pieces"]:
        assert piece["verification"]["ok"] and piece["verification"]["overcut_mm"] <= 0.005
        assert piece["solid"]["valid"] and piece["solid"]["volume_relative_error"] <= 1e-6
        text = (workdir / f"results/cad/{keys['cad']}/files/{piece['files']['gcode']}").read_text()
        assert gcode.parse_program(text)[-1].kind in ("rapid", "feed")


def test_a_feed_change_reruns_only_the_programs_and_the_package(made):
    workdir, film = made
    feed = overrides(workdir, "feed", {"fabrication": {"mill": {"cutting": {"default": {
        "surface_speed_m_min": 200, "chip_load_per_mm": 0.004, "plunge_fraction": 0.2}}}}})
    assert set(planned(snakemake(workdir, TINY_MILL, film, feed))) == {"cad", "package", "all"}


def test_a_finishing_tool_change_reruns_the_split(made):
    workdir, film = made
    tool = overrides(workdir, "tool", {"fabrication": {"mill": {"finishing_tool": 4}}})
    assert set(planned(snakemake(workdir, TINY_MILL, film, tool))) == {"split", "cad", "package", "evaluate", "all"}


def test_a_film_resolution_change_reruns_only_the_film_and_the_package(made):
    workdir, film = made
    dpi = overrides(workdir, "dpi", {"fabrication": {"film": {"dpi": 150}}})
    assert set(planned(snakemake(workdir, TINY_MILL, film, dpi))) == {"film", "package", "all"}


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"fabrication": {"mill": {"finishing_tool": 9}}}, "fabrication.mill.finishing_tool: tool 9 is not in"),
        ({"fabrication": {"mill": {"roughing_tool": 3}}}, "fabrication.mill.roughing_tool: tool 3 is a ball"),
        ({"fabrication": {"film": {"texture": "missing.exr"}}}, "fabrication.film.texture: file 'missing.exr'"),
        ({"fabrication": {"mill": {"stepdown_mm": -1}}}, "stepdown_mm"),
    ],
)
def test_bad_fabrication_settings_stop_before_any_job(tmp_path, settings, message):
    workdir = copy_workflow(tmp_path)
    with pytest.raises(SnakemakeFailed, match=message):
        snakemake(workdir, TINY_MILL, overrides(workdir, "bad", settings))
    assert not (workdir / "results").exists()
