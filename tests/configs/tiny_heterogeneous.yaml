# A tiny heterogeneous milling job for whole-workflow tests: two basis materials given by
# their coefficients, the built-in marble sample on 6 x 6 pixels of 1 mm, a 6 x 6 x 4 mm block.
run:
  name: tiny-heterogeneous

materials:
  - {name: white, sigma_a: [0.01, 0.01, 0.02], sigma_s_prime: [2.0, 2.0, 2.0]}
  - {name: red, sigma_a: [0.01, 0.3, 0.4], sigma_s_prime: [1.0, 1.0, 1.0]}

hardware:
  name: tiny-mill
  kind: mill
  n_layers: 2
  min_layer_mm: 1.0
  voxel_mm: [1.0, 1.0, 0.1]
  volume_mm: [6.0, 6.0, 4.0]
  max_boundary_step_mm: 0.3

gamut:
  n_k: 16
  map: {n: 4}

target:
  preset: null
  sample: marble
  size: [6, 6]
  window: 3

mapping:
  max_iterations: 3
  max_evaluations: 12

texture:
  max_rounds: 2
  iterations: 1

fabrication:
  mill:
    verify_pitch_mm: 0.05

verify:
  photons: 1000  # the check runs and is compared; its noise is not studied
