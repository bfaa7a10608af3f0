"""Stage film: the texture as an ink image for the transparent film (paper Sec. 5)."""

import logging
import sys

sys.stderr = open(snakemake.log[0], "w", buffering=1)
logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

from sssfab import io
from sssfab.fab import film
from sssfab.volume import Hardware

hardware = Hardware.from_config(snakemake.params.hardware)
texture = io.read_texture(snakemake.input.texture, hardware.columns)
calibration = film.read_ink_calibration(snakemake.input.calibration)
report = film.write_film(texture, hardware.voxel_mm[:2], calibration, snakemake.params.film["dpi"],
                         snakemake.output.image)
io.write_json(snakemake.output.report, report)
