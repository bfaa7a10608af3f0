"""Stage evaluate: the volume as it will be made against the target, under the paper's lights (Sec. 6)."""

import numpy as np
from sssfab import evaluation, evaluation_plots, io, logs
from sssfab.bssrdf import LocalBSSRDF, PixelProfiles
from sssfab.diffusion import Engine
from sssfab.fab import film
from sssfab.gamut import GamutMap
from sssfab.targets import TargetSpec
from sssfab.volume import LayeredVolume

logs.to_file(snakemake.log[0])
inputs, params, output = snakemake.input, snakemake.params, snakemake.output
settings = evaluation.EvaluationSettings.from_config(params.evaluate)
volume, materials = LayeredVolume.load(inputs.volume), io.read_materials(inputs.materials)
gamut_map = GamutMap.load(inputs.gamut_map)
texture = film.texture_per_column(inputs.texture, volume) if "texture" in inputs.keys() else None
if "target" in inputs.keys():
    result = evaluation.evaluate_heterogeneous(
        Engine.from_config(params.diffusion), volume, materials, LocalBSSRDF.load(inputs.target),
        PixelProfiles.load(inputs.profiles), gamut_map, settings, io.read_json(inputs.initialized),
        io.read_json(inputs.optimized), texture, io.read_json(inputs.textured) if "textured" in inputs.keys() else None)
else:
    result = evaluation.evaluate_homogeneous(TargetSpec.from_config(params.target).load(), volume, materials,
                                             gamut_map, settings, io.read_json(inputs.mapped), texture,
                                             volume.voxel_mm[:2])
result.metrics["run_time_s"] = evaluation.stage_times(params.benchmarks)
io.write_json(output.metrics, result.metrics)
io.write_exr(output.renders_exr, evaluation.stacked_renders(result),
             {"pitch_mm": result.target.pitch_mm, "lights": "; ".join(result.metrics["lights"]),
              "layout": "a row per light, top first; the target left, the volume as made right"})
with io.atomic_path(output.points) as temporary:
    np.savez_compressed(temporary, **evaluation.point_windows(result))
evaluation_plots.plot_renders(result, output.renders)
evaluation_plots.plot_errors(result, output.errors)
evaluation_plots.plot_profiles(result, output.profiles)
evaluation_plots.plot_gamut(result, gamut_map, materials, output.gamut)
