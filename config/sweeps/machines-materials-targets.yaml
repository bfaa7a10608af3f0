# A sweep of the two machines x three basis-material sets x two homogeneous targets: twelve
# variants in one invocation. Variants with the same materials share one calibration (three),
# those with the same machine and materials one gamut (six); each variant has its own mapping,
# job and evaluation, and the compare stage puts all twelve side by side.
#   snakemake --configfile config/mill.yaml config/sweeps/machines-materials-targets.yaml
# Indexes: results/runs/machines-materials-targets/<variant>/index.json; the comparison:
# results/runs/machines-materials-targets/compare/ (comparison.csv, .md, .png).

run:
  name: machines-materials-targets

# The machines, material sets and targets are written out in the first variants that use them
# (YAML anchors, &name) and named by the others (*name).
sweep:
  mill-white-red-marble:
    hardware: &mill {name: mill, kind: mill, n_layers: 3, min_layer_mm: 1.0, voxel_mm: [1.0, 1.0, 0.1],
                     volume_mm: [130.0, 130.0, 130.0], max_boundary_step_mm: null}
    materials: &white-red
      - {name: white, measurement: config/samples/measurements/white.exr}
      - {name: red, measurement: config/samples/measurements/red.exr}
    target: &marble {preset: marble, sample: null}
  mill-white-red-skin1:
    hardware: *mill
    materials: *white-red
    target: &skin1 {preset: skin1, sample: null}
  mill-white-translucent-marble:
    hardware: *mill
    materials: &white-translucent
      - {name: white, measurement: config/samples/measurements/white.exr}
      - {name: translucent, measurement: config/samples/measurements/translucent.exr}
    target: *marble
  mill-white-translucent-skin1: {hardware: *mill, materials: *white-translucent, target: *skin1}
  mill-resin-support-marble:
    hardware: *mill
    materials: &resin-support
      - {name: resin, measurement: config/samples/measurements/resin.exr}
      - {name: support, measurement: config/samples/measurements/support.exr}
    target: *marble
  mill-resin-support-skin1: {hardware: *mill, materials: *resin-support, target: *skin1}
  printer-white-red-marble:
    hardware: &printer {name: printer, kind: printer, n_layers: 6, min_layer_mm: 0.1, voxel_mm: [0.1, 0.1, 0.1],
                        volume_mm: [100.0, 100.0, 30.0], max_boundary_step_mm: null}
    materials: *white-red
    target: *marble
  printer-white-red-skin1: {hardware: *printer, materials: *white-red, target: *skin1}
  printer-white-translucent-marble: {hardware: *printer, materials: *white-translucent, target: *marble}
  printer-white-translucent-skin1: {hardware: *printer, materials: *white-translucent, target: *skin1}
  printer-resin-support-marble: {hardware: *printer, materials: *resin-support, target: *marble}
  printer-resin-support-skin1: {hardware: *printer, materials: *resin-support, target: *skin1}
