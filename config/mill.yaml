# The milling machine of the paper (Sec. 5): three basis materials milled from substrate
# blocks, at most three layers of at least 1 mm, voxels 1.0 x 1.0 x 0.1 mm, a 130 mm cube,
# mapping the built-in veined marble (32 x 32 pixels of 1 mm, a heterogeneous target).
# The material measurements are illustrative samples (config/samples/measurements/).
#   snakemake --configfile config/mill.yaml

run:
  name: mill

materials:
  - {name: white, measurement: config/samples/measurements/white.exr}
  - {name: translucent, measurement: config/samples/measurements/translucent.exr}
  - {name: red, measurement: config/samples/measurements/red.exr}

hardware:
  name: mill
  kind: mill
  n_layers: 3
  min_layer_mm: 1.0
  voxel_mm: [1.0, 1.0, 0.1]
  volume_mm: [130.0, 130.0, 130.0]
  max_boundary_step_mm: 0.3  # what the 2 mm ball finishing tool cuts at 1 mm columns

target:
  preset: null
  sample: marble

fabrication:
  mill:
    # A layer shaped on both sides is made of two pieces glued flat to flat (sssfab.fab.split):
    # 0.5 mm pieces keep such a layer makeable down to the machine's 1 mm layers.
    min_piece_mm: 0.5
