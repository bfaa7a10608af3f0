"""Stage factorize: the target's per-pixel scattering profiles (SubEdit form) and the factorisation's error."""

from sssfab import factorize, io, logs, render
from sssfab.targets import TargetSpec

logs.to_file(snakemake.log[0])
spec = TargetSpec.from_config(snakemake.params.target)
source = snakemake.input.atlas if "atlas" in snakemake.input.keys() else snakemake.input.profiles
target, profiles, report = factorize.target_profiles(source)
target.save(snakemake.output.target)
profiles.save(snakemake.output.profiles)
io.write_json(snakemake.output.report, dict(report, target=spec.name))
render.plot_factorization(target, profiles, factorize.sample_pixels(profiles.shape), snakemake.output.plot)
