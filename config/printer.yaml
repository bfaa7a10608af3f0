# The multi-material 3D printer of the paper (Sec. 5): a resin and a support material,
# six layers of at least 0.1 mm, voxels of 0.1 mm, a 100 x 100 x 30 mm volume, mapping the
# built-in jade-like target (32 x 32 pixels of 1 mm, each 10 x 10 printer voxels).
# The material measurements are illustrative samples (config/samples/measurements/).
#   snakemake --configfile config/printer.yaml

run:
  name: printer

materials:
  - {name: resin, measurement: config/samples/measurements/resin.exr}
  - {name: support, measurement: config/samples/measurements/support.exr}

hardware:
  name: printer
  kind: printer
  n_layers: 6
  min_layer_mm: 0.1
  voxel_mm: [0.1, 0.1, 0.1]
  volume_mm: [100.0, 100.0, 30.0]

target:
  preset: null
  sample: jade

mapping:
  method: ccsaq  # per-column constraints only: nlopt's CCSAQ lowers Eq. 5 with fewer evaluations
