# A tiny variant for whole-workflow tests: two basis materials given by their
# coefficients (no measurement files), a small volume, a coarse gamut map.
run:
  name: tiny

materials:
  - {name: white, sigma_a: [0.01, 0.01, 0.02], sigma_s_prime: [2.0, 2.0, 2.0]}
  - {name: red, sigma_a: [0.01, 0.3, 0.4], sigma_s_prime: [1.0, 1.0, 1.0]}

hardware:
  name: tiny
  kind: printer
  n_layers: 2
  min_layer_mm: 0.5
  voxel_mm: [0.5, 0.5, 0.5]
  volume_mm: [4.0, 4.0, 4.0]

gamut:
  n_k: 16
  map: {n: 4}

target:
  preset: marble

fabrication:
  printer:
    cap_mm: 0.5  # whole z steps of 0.5 mm
evaluate:
  image_px: 9  # a small patch: the renders of the homogeneous target are checked, not studied

verify:
  enabled: false  # checked on the heterogeneous tiny run (tests/test_workflow_heterogeneous.py)
