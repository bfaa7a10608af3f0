# Defaults of the workflow: the built-in sample, the milling machine of config/mill.yaml
# mapping the measured marble of Jensen et al. (2001). Every key is described, with its
# default, in workflow/schemas/config.schema.yaml; files given with --configfile are
# deep-merged onto this one (mappings key by key; lists and scalars replace).
# The basis materials' measurements are generated from illustrative optical values
# (see config/samples/), not measured from real substrates.

run:
  name: sample

seed: 0
eta: 1.5

materials:
  - {name: white, measurement: config/samples/measurements/white.exr}
  - {name: translucent, measurement: config/samples/measurements/translucent.exr}
  - {name: red, measurement: config/samples/measurements/red.exr}

calibration:
  r_min_mfp: 1.0
  r_max_mm: null
  noise_floor: 10.0

hardware:
  name: mill
  kind: mill
  n_layers: 3
  min_layer_mm: 1.0
  voxel_mm: [1.0, 1.0, 0.1]
  volume_mm: [130.0, 130.0, 130.0]

gamut:
  cluster_tolerance: 0.01
  max_clusters: 2000
  n_k: 64
  map:
    sigma_s_prime: [0.1, 10.0]
    sigma_a: [0.001, 1.0]
    n: 24
    log_spacing: true
    max_relative_error: 0.25

target:
  preset: marble
  preset_table: config/reference/jensen2001.csv

homogeneous:
  n_probe: 4
  n_starts: 3

diffusion:
  implementation: reference    # or opencl
  device: null                 # "platform:device"; null: SSSFAB_OPENCL_DEVICE, PYOPENCL_CTX, first GPU, first CPU
  precision: auto
  simulation_z_mm: null        # null: the hardware's z voxel (the top cell's depth if graded)
  simulation_z_growth: 1.3     # above 1: each cell this many times deeper than the one above (1: equal cells)
  simulation_z_max_mm: null    # deepest cell of a graded grid
  tolerance: 1.0e-2
  workers: 2
