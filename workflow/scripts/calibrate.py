"""Stage calibrate: the basis materials, fitted from their measurements or as given."""

from sssfab import io, logs, render
from sssfab.calibration import BasisMaterials, CalibrationSettings, calibrate_materials

logs.to_file(snakemake.log[0])
params = snakemake.params
materials, results = calibrate_materials(BasisMaterials.from_config(params.materials),
                                         CalibrationSettings.from_config(params.calibration), params.eta)
io.write_materials(snakemake.output.materials, materials)
render.plot_calibration(results, snakemake.output.plot)
