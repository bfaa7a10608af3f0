"""Stage split: layer boundaries made cuttable by the finishing tool, and the layers split into pieces."""

from sssfab import io, logs, render
from sssfab.fab import split
from sssfab.volume import Hardware, LayeredVolume

logs.to_file(snakemake.log[0])
params = snakemake.params
volume = LayeredVolume.load(snakemake.input.volume)
hardware = Hardware.from_config(params.hardware)
pieces, as_made, report = split.split_volume(volume, hardware.min_layer_mm, split.SplitSettings.from_config(params.mill))
split.save_pieces(snakemake.output.pieces, pieces, report)
as_made.save(snakemake.output.volume)
io.write_json(snakemake.output.report, report)
render.plot_split(volume, as_made, pieces, snakemake.output.plot)
