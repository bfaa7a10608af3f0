"""Stage initialize: the initial volume from the per-pixel profiles and the gamut (paper Sec. 4.2)."""

from sssfab import io, logs, mapping, render
from sssfab.bssrdf import PixelProfiles
from sssfab.gamut import Gamut, HomogeneousSettings

logs.to_file(snakemake.log[0])
initial = mapping.initialize(PixelProfiles.load(snakemake.input.profiles), Gamut.load(snakemake.input.gamut),
                             HomogeneousSettings.from_config(snakemake.params.homogeneous))
initial.volume.save(snakemake.output.volume)
io.write_json(snakemake.output.metrics, initial.to_dict())
render.plot_layers(initial.volume, snakemake.output.plot, "initial volume")
