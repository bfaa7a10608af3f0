# A sweep: the milling machine with two and with three layers, each mapping two targets.
# One invocation runs all four variants; they share one calibration, the two layer counts
# give two gamuts, and each (layers, target) pair one homogeneous mapping.
#   snakemake --configfile config/mill.yaml config/sweeps/mill-layers-targets.yaml
# Indexes: results/runs/mill-layers-targets/<variant>/index.json

run:
  name: mill-layers-targets

sweep:
  2layers-marble: {hardware: {n_layers: 2}, target: {preset: marble, sample: null}}
  2layers-skin1: {hardware: {n_layers: 2}, target: {preset: skin1, sample: null}}
  3layers-marble: {hardware: {n_layers: 3}, target: {preset: marble, sample: null}}
  3layers-skin1: {hardware: {n_layers: 3}, target: {preset: skin1, sample: null}}
