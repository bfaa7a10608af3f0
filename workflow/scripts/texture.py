"""Stage texture: the colour texture of the top film, iterated with the volume (paper Sec. 3)."""

from sssfab import io, logs, render, texture
from sssfab.bssrdf import LocalBSSRDF
from sssfab.diffusion import Engine
from sssfab.mapping import MappingSettings
from sssfab.volume import Hardware, LayeredVolume

logs.to_file(snakemake.log[0])
inputs, params, output = snakemake.input, snakemake.params, snakemake.output
target = LocalBSSRDF.load(inputs.target)
result = texture.texture_volume(Engine.from_config(params.diffusion), LayeredVolume.load(inputs.volume),
                                io.read_materials(inputs.materials), target, Hardware.from_config(params.hardware),
                                texture.TextureSettings.from_config(params.texture),
                                MappingSettings.from_config(params.mapping))
io.write_exr(output.texture, result.texture, {"pitch_mm": target.pitch_mm})
result.volume.save(output.volume)
io.write_json(output.metrics, result.record)
render.plot_texture(result.texture, target, result.predicted, result.seen, output.plot)
