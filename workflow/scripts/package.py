"""Stage package: one job archive for the machine (manifest, setup sheet, files, checksums).

The provenance's git state is that of the workflow this script belongs to (workflow/scripts/ under its root):
no parameter of the job, so that a moved or cloned checkout does not rerun it.
"""

from pathlib import Path

from sssfab import io, logs, provenance
from sssfab.fab import machine_settings, package, split
from sssfab.targets import TargetSpec
from sssfab.volume import Hardware

logs.to_file(snakemake.log[0])
inputs, params, output = snakemake.input, snakemake.params, snakemake.output
hardware = Hardware.from_config(params.hardware)
package.package_job(
    hardware,
    machine_settings(hardware.kind, params.machine),
    io.read_materials(inputs.materials),
    io.read_json(inputs.cad_report),
    inputs.cad_files,
    inputs.volume,
    split.load_pieces(inputs.pieces)[0] if "pieces" in inputs.keys() else [],
    inputs.film if "film" in inputs.keys() else None,
    snakemake.wildcards.key,
    output.archive,
    output.manifest,
    output.setup,
    target=TargetSpec.from_config(params.target),
    metrics=io.read_json(inputs.metrics),
    provenance=provenance.record(Path(snakemake.scriptdir).parents[1], params.provenance),
)
