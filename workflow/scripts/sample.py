"""Stage sample: a built-in heterogeneous target, written as a window atlas and in SubEdit form."""

from sssfab import io, logs, render, samples
from sssfab.targets import TargetSpec

logs.to_file(snakemake.log[0])
params = snakemake.params
spec = TargetSpec.from_config(params.target)
sample = samples.sample_target(spec.name, spec.size, spec.pitch_mm, spec.window, params.seed, spec.preset_table,
                               spec.eta or params.eta)
windows = sample.profiles.windows().windows
io.write_window_atlas(snakemake.output.atlas, windows, spec.pitch_mm, "windows")
io.write_window_atlas(snakemake.output.profiles, sample.profiles.as_windows(), spec.pitch_mm, "profiles")
render.plot_sample(sample, windows, snakemake.output.plot)
