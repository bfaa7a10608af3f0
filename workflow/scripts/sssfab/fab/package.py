"""The ``package`` stage: a job's files gathered under their archive names, the manifest, the sheet, the archive.

Archive layout: ``volume.npz`` (the layered volume as it will be made),
``film.png`` (where the job has a film); for the mill ``pieces/<piece>.ngc`` (``.nc``: Fanuc),
``.step`` and ``.stl``, ``assembly.step``, ``tools.tbl`` and ``tools.json``; for the printer ``job.3mf``,
``meshes/<material>.stl`` and ``slices/slice_NNNNN.png``. A mill archive is
re-assembled from its own STLs (:func:`sssfab.fab.reassembly.reassemble`) before
it is kept: the pieces must give the block back exactly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import singledispatch
from pathlib import Path

from ..io import write_json
from ..provenance import installed_versions
from ..targets import TargetSpec
from ..volume import Hardware, LayeredVolume
from . import archive, manifest, reassembly, sheet
from .colours import material_colours
from .heightfield import Piece
from .mill import MillSettings
from .printer import PrinterParams

log = logging.getLogger(__name__)

#: The metrics' key of Eq. 5 of the final volume, by the stage that made it: texture (seen through the film),
#: optimize (on the z grid), homogeneous.
ERROR_KEYS = ("relative_error_with_film", "relative_error_quantised", "relative_error")


@dataclass
class JobContents:
    """What a machine's job holds: the manifest's file roles, archive name -> local file, and the manifest's
    machine-specific parts (stock sizes and tools per piece, ``extra``)."""

    roles: dict
    files: dict
    stock_sizes: dict = field(default_factory=dict)
    tools: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


@singledispatch
def job_contents(machine, cad_report: dict, cad_dir: Path) -> JobContents:
    """The contents of the job ``machine`` ran in the cad stage (its report and folder)."""
    raise TypeError(f"no machine of type {type(machine).__name__}")


@job_contents.register
def _mill_contents(machine: MillSettings, cad_report: dict, cad_dir: Path) -> JobContents:
    roles, files = {}, {}
    for piece in cad_report["pieces"]:
        roles[piece["name"]] = {}
        for role, name in piece["files"].items():
            roles[piece["name"]][role] = f"pieces/{name}"
            files[f"pieces/{name}"] = cad_dir / name
    files["assembly.step"] = cad_dir / cad_report["assembly"]
    for role in ("tool_table", "tool_library"):
        files[cad_report[role]] = cad_dir / cad_report[role]
    made = {entry["name"]: entry for entry in cad_report["pieces"]}
    return JobContents(
        roles={"pieces": roles, "assembly": "assembly.step", "tool_table": cad_report["tool_table"],
               "tool_library": cad_report["tool_library"]}, files=files,
        stock_sizes={name: entry["stock_mm"] for name, entry in made.items()},
        tools={name: [machine.tools[number] for number in entry["tools"]] for name, entry in made.items()},
        extra={"envelope_mm": machine.split.envelope_mm,
               "programs": {name: {"lines": entry["program"]["lines"], "minutes": entry["program"]["minutes"],
                                   "cutting": entry["cutting"]} for name, entry in made.items()},
               "milling": {"work_offset": machine.work_offset, "coolant": machine.coolant,
                           "workholding": manifest.WORKHOLDING,
                           "stock_tolerance_mm": machine.split.stock_tolerance_mm}},
    )


@job_contents.register
def _printer_contents(machine: PrinterParams, cad_report: dict, cad_dir: Path) -> JobContents:
    job = cad_report["job"]
    meshes = {name: f"meshes/{entry['stl']}" for name, entry in job["materials"].items() if entry["stl"]}
    files = {f"meshes/{entry['stl']}": cad_dir / entry["stl"] for entry in job["materials"].values() if entry["stl"]}
    slices = sorted((cad_dir / job["slices"]["directory"]).glob("*.png"))
    files.update({f"slices/{path.name}": path for path in slices})
    files["job.3mf"] = cad_dir / job["files"]["3mf"]
    cap = job["cap"]
    slicing = {key: job["slices"][key] for key in ("slice_mm", "pixel_mm", "dpi", "width_px", "height_px", "order",
                                                    "image_rows", "build_frame", "colours", "empty_colour")}
    extra = {"slicing": slicing}
    if cap["present"]:
        extra["cap"] = {"material": cap["material"], "thickness_mm": cap["thickness_mm"]}
    return JobContents(
        roles={"model_3mf": "job.3mf", "meshes": meshes, "slices": [f"slices/{path.name}" for path in slices]},
        files=files, extra=extra,
    )


def target_entry(target: TargetSpec | None, metrics: dict | None) -> dict:
    """The manifest's ``target``: name, source and given coefficients from the config's target section, and
    Eq. 5 of the final volume from its stage's metrics (:data:`ERROR_KEYS`); {} when neither is known.

    Without the section, a homogeneous stage's metrics still name the target.
    """
    entry = {}
    if target is not None:
        entry.update(name=target.name, source=target.source)
        if target.sigma_a is not None:
            entry.update(sigma_a=list(target.sigma_a), sigma_s_prime=list(target.sigma_s_prime))
    elif metrics and metrics.get("target"):
        entry["name"] = metrics["target"]
    errors = [metrics[key] for key in ERROR_KEYS if (metrics or {}).get(key) is not None]
    if errors:
        entry["relative_error"] = float(errors[0])
    return entry


def package_job(hardware: Hardware, machine: MillSettings | PrinterParams, materials, cad_report: dict, cad_dir,
                volume_path, pieces: list[Piece], film_path, config_key: str, archive_path, manifest_path,
                setup_path, target: TargetSpec | None = None, metrics: dict | None = None,
                provenance: dict | None = None) -> dict:
    """The ``package`` stage: write the job archive, its manifest and setup sheet; return the manifest.

    ``machine``: the settings the cad stage ran with; ``materials``:
    :class:`sssfab.material.Material` list; ``pieces``: the mill's pieces
    (none for the printer); ``film_path``: the film image or None;
    ``target`` and ``metrics`` (of the stage that made the final volume),
    where given, fill the manifest's ``target`` (:func:`target_entry`);
    ``provenance`` (:func:`sssfab.provenance.record`) is kept as it is. Raises
    ValueError if a job's pieces do not re-assemble into the block.
    """
    cad_dir = Path(cad_dir)
    volume = LayeredVolume.load(volume_path)
    contents = job_contents(machine, cad_report, cad_dir)
    roles, files = contents.roles, contents.files
    roles["volume"], files["volume.npz"] = "volume.npz", Path(volume_path)
    if film_path is not None:
        roles["film"], files["film.png"] = "film.png", Path(film_path)
    job = manifest.build_manifest(hardware.kind, hardware, volume.extent_mm, pieces, contents.stock_sizes,
                                  contents.tools, materials, roles, config_key,
                                  installed_versions(), contents.extra)
    described = target_entry(target, metrics)
    if described:
        job["target"] = described
    if provenance is not None:
        job["provenance"] = provenance
    manifest.validate_manifest(job)
    sheet.write_setup_sheet(setup_path, job, pieces, material_colours(volume.material_names), volume)
    archive.write_package(archive_path, job, files, setup_path)
    archive.verify_package(archive_path)
    if pieces:
        report = reassembly.reassemble(archive_path)
        if not report.ok:
            Path(archive_path).unlink()
            raise ValueError(f"{archive_path}: the pieces do not re-assemble into the block: "
                             f"{'; '.join(report.failures)}")
        log.info("re-assembled %d pieces into the block: overlap %.3g mm^3, uncovered %.3g mm^3",
                 len(pieces), report.overlap_mm3, report.uncovered_volume_mm3)
    write_json(manifest_path, job)
    return job
