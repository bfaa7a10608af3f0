"""Stage calibrate: the basis materials, fitted from their measurements or as given."""

import logging
import sys

sys.stderr = open(snakemake.log[0], "w", buffering=1)
logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

from sssfab import io, materials, render

params = snakemake.params
settings = dict(params["calibration"], eta=params["eta"])  # eta: of the materials given by their coefficients
mats, results = materials.materials_from_config(params["materials"], settings)
io.write_materials(snakemake.output.materials, mats)
render.plot_calibration(results, snakemake.output.plot)
