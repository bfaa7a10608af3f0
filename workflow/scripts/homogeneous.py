"""Stage homogeneous: the layout of the gamut nearest to a homogeneous target."""

import logging
import sys

sys.stderr = open(snakemake.log[0], "w", buffering=1)
logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

from sssfab import gamut, io, render, targets

params = snakemake.params
g = gamut.Gamut.load(snakemake.input.gamut)
target = targets.load_target(params["target"])
result = gamut.map_homogeneous(g, target, params["mapping"])
result.volume.save(snakemake.output.volume)
io.write_json(snakemake.output.metrics, result.to_dict())
title = f"{target.name}: relative error (Eq. 5) {result.relative_error:.3g}"
render.plot_profiles(target, result.predicted, snakemake.output.plot, title=title)
