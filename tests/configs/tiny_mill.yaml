# A tiny milling job for whole-workflow tests of the fabrication stages: two basis
# materials given by their coefficients, an 8 x 6 x 6 mm block of 1 mm columns.
run:
  name: tiny-mill

materials:
  - {name: white, sigma_a: [0.01, 0.01, 0.02], sigma_s_prime: [2.0, 2.0, 2.0]}
  - {name: red, sigma_a: [0.01, 0.3, 0.4], sigma_s_prime: [1.0, 1.0, 1.0]}

hardware:
  name: tiny-mill
  kind: mill
  n_layers: 2
  min_layer_mm: 1.0
  voxel_mm: [1.0, 1.0, 0.1]
  volume_mm: [8.0, 6.0, 6.0]

gamut:
  n_k: 16
  map: {n: 4}

target:
  preset: marble

fabrication:
  mill:
    verify_pitch_mm: 0.05

evaluate:
  image_px: 9  # a small patch: the renders of the homogeneous target are checked, not studied

verify:
  enabled: false  # checked on the heterogeneous tiny run (tests/test_workflow_heterogeneous.py)
