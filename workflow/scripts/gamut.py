"""Stage gamut: the clustered layouts of the basis materials and the gamut map."""

from sssfab import gamut, io, logs, render
from sssfab.volume import Hardware

logs.to_file(snakemake.log[0])
params = snakemake.params
materials = io.read_materials(snakemake.input.materials)
settings = gamut.GamutSettings.from_config(params.gamut)
built = gamut.build_gamut(materials, Hardware.from_config(params.hardware), settings, params.seed)
built.save(snakemake.output.gamut)
gamut_map = gamut.gamut_map(built, settings.map)
gamut_map.save(snakemake.output.map_data)
render.plot_gamut_map(gamut_map, materials, snakemake.output.map_plot)
