# Workflow profile, picked up automatically from profiles/default/ (Snakemake 8+),
# so that `snakemake --configfile config/mill.yaml` runs as typed.
cores: all
# After an interrupted run (killed, power loss), outputs left incomplete are made again by the next run.
rerun-incomplete: true
