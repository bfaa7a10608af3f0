# Workflow profile, picked up automatically from profiles/default/ (Snakemake 8+),
# so that `snakemake --configfile config/mill.yaml` runs as typed.
cores: all
