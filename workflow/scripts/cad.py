"""Stage cad: the machine's files, each checked (STEP, STL and G-code per milled piece; the printer's job)."""

import logging
import sys

sys.stderr = open(snakemake.log[0], "w", buffering=1)
logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

from sssfab import io
from sssfab.fab import cad, split
from sssfab.volume import LayeredVolume

params, out_dir = snakemake.params, snakemake.output.files
volume = LayeredVolume.load(snakemake.input.volume)
if params["hardware"]["kind"] == "mill":
    pieces, _ = split.load_pieces(snakemake.input.pieces)
    report = cad.mill_job(pieces, volume.material_names, params["machine"], out_dir, workers=snakemake.threads)
else:
    report = cad.printer_job(volume, params["machine"], out_dir)
io.write_json(snakemake.output.report, report)
