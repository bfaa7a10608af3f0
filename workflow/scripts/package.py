"""Stage package: one job archive for the machine (manifest, setup sheet, files, checksums)."""

import logging
import sys

sys.stderr = open(snakemake.log[0], "w", buffering=1)
logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

from sssfab import io
from sssfab.fab import jobs, split
from sssfab.volume import Hardware

inputs, params, output = snakemake.input, snakemake.params, snakemake.output
pieces = split.load_pieces(inputs.pieces)[0] if "pieces" in inputs.keys() else []
jobs.package_job(
    Hardware.from_config(params["hardware"]),
    params["machine"],
    io.read_materials(inputs.materials),
    io.read_json(inputs.cad_report),
    inputs.cad_files,
    inputs.volume,
    pieces,
    inputs.film if "film" in inputs.keys() else None,
    params["config_key"],
    output.archive,
    output.manifest,
    output.setup,
)
