"""Stage cad: the machine's files, each checked (STEP, STL and G-code per milled piece; the printer's job)."""

from sssfab import io, logs
from sssfab.fab import cad, machine_settings, split
from sssfab.volume import Hardware, LayeredVolume

logs.to_file(snakemake.log[0])
inputs, params = snakemake.input, snakemake.params
hardware = Hardware.from_config(params.hardware)
pieces = split.load_pieces(inputs.pieces)[0] if "pieces" in inputs.keys() else []
report = cad.make_job_files(machine_settings(hardware.kind, params.machine), LayeredVolume.load(inputs.volume), pieces,
                            snakemake.output.files, workers=snakemake.threads)
io.write_json(snakemake.output.report, report)
