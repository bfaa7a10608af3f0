"""Stage homogeneous: the layout of the gamut nearest to a homogeneous target."""

from sssfab import gamut, io, logs, render
from sssfab.targets import TargetSpec

logs.to_file(snakemake.log[0])
params = snakemake.params
built = gamut.Gamut.load(snakemake.input.gamut)
target = TargetSpec.from_config(params.target).load()
result = gamut.map_homogeneous(built, target, gamut.HomogeneousSettings.from_config(params.homogeneous))
result.volume.save(snakemake.output.volume)
metrics = result.to_dict()
io.write_json(snakemake.output.metrics, metrics)
title = f"{target.name}: relative error (Eq. 5) {result.relative_error:.3g}"
layout = [(layer["material"], layer["thickness_mm"]) for layer in metrics["layout"]]
render.plot_profiles(target, result.predicted, snakemake.output.plot, title=title, layout=layout)
