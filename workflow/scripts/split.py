"""Stage split: layer boundaries made cuttable by the finishing tool, and the layers split into pieces."""

import logging
import sys

sys.stderr = open(snakemake.log[0], "w", buffering=1)
logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

from sssfab import io, render
from sssfab.fab import split
from sssfab.volume import LayeredVolume

params = snakemake.params
volume = LayeredVolume.load(snakemake.input.volume)
pieces, as_made, report = split.split_for_mill(volume, params["hardware"]["min_layer_mm"], params["mill"])
split.save_pieces(snakemake.output.pieces, pieces, report)
as_made.save(snakemake.output.volume)
io.write_json(snakemake.output.report, report)
render.plot_split(volume, as_made, pieces, snakemake.output.plot)
