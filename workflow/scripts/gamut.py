"""Stage gamut: the clustered layouts of the basis materials and the gamut map."""

import logging
import sys

sys.stderr = open(snakemake.log[0], "w", buffering=1)
logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

from sssfab import gamut, io, render

params = snakemake.params
mats = io.read_materials(snakemake.input.materials)
g = gamut.build_gamut(mats, params["hardware"], dict(params["gamut"], seed=params["seed"]))
g.save(snakemake.output.gamut)
gm = gamut.gamut_map(g, params["gamut"]["map"])
gm.save(snakemake.output.map_data)
render.plot_gamut_map(gm, mats, snakemake.output.map_plot)
