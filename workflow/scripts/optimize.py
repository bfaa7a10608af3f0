"""Stage optimize: the layer depths optimised by diffusion against the target, then put on the z grid."""

from pathlib import Path

from sssfab import io, logs, mapping, render
from sssfab.bssrdf import LocalBSSRDF
from sssfab.diffusion import Engine
from sssfab.volume import Hardware, LayeredVolume

logs.to_file(snakemake.log[0])
inputs, params, output = snakemake.input, snakemake.params, snakemake.output
checkpoint = Path(output.volume).parent.with_suffix(".checkpoint.npz")  # outside the outputs: kept if the job fails
settings = mapping.MappingSettings.from_config(params.mapping)
optimized = mapping.optimize_volume(Engine.from_config(params.diffusion), LayeredVolume.load(inputs.volume),
                                    io.read_materials(inputs.materials), LocalBSSRDF.load(inputs.target),
                                    Hardware.from_config(params.hardware), settings, checkpoint)
optimized.volume.save(output.volume)
io.write_json(output.metrics, optimized.to_dict())
render.plot_convergence(optimized.result.history, output.plot, f"{settings.method}: {optimized.result.stopped}")
render.plot_layers(optimized.volume, output.layers, f"optimised volume, Eq. 5 {optimized.relative_error:.4g}")
checkpoint.unlink(missing_ok=True)
