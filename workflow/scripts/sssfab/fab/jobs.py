"""The ``package`` stage: a job's files gathered under their archive names, the manifest, the sheet, the archive.

Archive layout: ``volume.npz`` (the layered volume as it will be made),
``film.png`` (where the job has a film); for the mill ``pieces/<piece>.ngc``,
``.step`` and ``.stl`` and ``assembly.step``; for the printer ``job.3mf``,
``meshes/<material>.stl`` and ``slices/slice_NNNNN.png``. A mill archive is
re-assembled from its own STLs (:func:`sssfab.fab.package.reassemble`) before
it is kept: the pieces must give the block back exactly.
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..io import write_json
from ..volume import Hardware, LayeredVolume
from . import package
from .colours import material_colours
from .tools import tool_table

log = logging.getLogger(__name__)

VERSIONED = ("sssfab", "numpy", "scipy", "cadquery", "cadquery-ocp", "trimesh", "manifold3d", "snakemake")


def _mill_files(cad_report: dict, cad_dir: Path):
    roles, files = {}, {}
    for piece in cad_report["pieces"]:
        roles[piece["name"]] = {}
        for role, name in piece["files"].items():
            roles[piece["name"]][role] = f"pieces/{name}"
            files[f"pieces/{name}"] = cad_dir / name
    files["assembly.step"] = cad_dir / cad_report["assembly"]
    return {"pieces": roles, "assembly": "assembly.step"}, files


def _printer_files(cad_report: dict, cad_dir: Path):
    job = cad_report["job"]
    meshes = {name: f"meshes/{entry['stl']}" for name, entry in job["materials"].items() if entry["stl"]}
    files = {f"meshes/{entry['stl']}": cad_dir / entry["stl"] for entry in job["materials"].values() if entry["stl"]}
    slices = sorted((cad_dir / job["slices"]["directory"]).glob("*.png"))
    files.update({f"slices/{path.name}": path for path in slices})
    files["job.3mf"] = cad_dir / job["files"]["3mf"]
    return {"model_3mf": "job.3mf", "meshes": meshes, "slices": [f"slices/{path.name}" for path in slices]}, files


def package_job(hardware: Hardware, machine: dict, materials, cad_report: dict, cad_dir, volume_path, pieces,
                film_path, config_key: str, archive, manifest_path, setup_path) -> dict:
    """Write the job archive, its manifest and setup sheet; return the manifest.

    ``machine``: the ``fabrication.mill`` (or ``.printer``) config section the
    cad stage ran with; ``materials``: :class:`sssfab.materials.Material` list;
    ``pieces``: the mill's :class:`Piece` list (empty for the printer);
    ``film_path``: the film image or None. Raises ValueError if a mill job's
    pieces do not re-assemble into the block.
    """
    cad_dir = Path(cad_dir)
    volume = LayeredVolume.load(volume_path)
    if hardware.kind == "mill":
        roles, files = _mill_files(cad_report, cad_dir)
        table = tool_table(machine["tools"])
        made = {entry["name"]: entry for entry in cad_report["pieces"]}
        stock_sizes = {name: entry["stock_mm"] for name, entry in made.items()}
        tools = {name: [table[number] for number in entry["tools"]] for name, entry in made.items()}
        extra = {"envelope_mm": machine["envelope_mm"]}
    else:
        roles, files = _printer_files(cad_report, cad_dir)
        stock_sizes, tools, pieces = {}, {}, []
        cap = cad_report["job"]["cap"]
        extra = {"cap": {"material": cap["material"], "thickness_mm": cap["thickness_mm"]}} if cap["present"] else {}
    roles["volume"], files["volume.npz"] = "volume.npz", Path(volume_path)
    if film_path is not None:
        roles["film"], files["film.png"] = "film.png", Path(film_path)
    manifest = package.build_manifest(hardware.kind, hardware, pieces, stock_sizes, tools, materials, roles,
                                      config_key, package.installed_versions(VERSIONED), extra)
    colours = material_colours(volume.material_names)
    package.write_setup_sheet(setup_path, manifest, pieces, colours, volume)
    package.write_package(archive, manifest, files, setup_path)
    package.verify_package(archive)
    if hardware.kind == "mill":
        report = package.reassemble(archive)
        if not report.ok:
            Path(archive).unlink()
            raise ValueError(f"{archive}: the pieces do not re-assemble into the block: {'; '.join(report.failures)}")
        log.info("re-assembled %d pieces into the block: overlap %.3g mm^3, uncovered %.3g mm^3",
                 len(pieces), report.overlap_mm3, report.uncovered_volume_mm3)
    write_json(manifest_path, manifest)
    return manifest
