"""Stage verify: an independent Monte Carlo check of the volume as it will be made, at the evaluation's points."""

import numpy as np
from sssfab import evaluation_plots, io, logs, montecarlo, verification
from sssfab.volume import LayeredVolume

logs.to_file(snakemake.log[0])
inputs, params, output = snakemake.input, snakemake.params, snakemake.output
settings = verification.VerifySettings.from_config(params.verify)
with np.load(inputs.points) as data:
    windows = {name: data[name] for name in data.files}
checks, skipped = verification.verify(LayeredVolume.load(inputs.volume), io.read_materials(inputs.materials), windows,
                             settings, params.seed)
io.write_json(output.report, verification.summary(checks, skipped, settings, montecarlo.device_name()))
evaluation_plots.plot_verification(checks, float(windows["pitch_mm"]), output.plot)
