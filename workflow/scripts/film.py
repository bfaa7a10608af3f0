"""Stage film: the texture as an ink image for the transparent film (paper Sec. 5)."""

from sssfab import io, logs
from sssfab.fab import film
from sssfab.volume import Hardware

logs.to_file(snakemake.log[0])
params = snakemake.params
hardware = Hardware.from_config(params.hardware)
settings = film.FilmSettings.from_config(params.film)
texture = io.read_texture(snakemake.input.texture, hardware.columns)
calibration = film.read_ink_calibration(snakemake.input.ink_calibration)
report = film.write_film(texture, hardware.voxel_mm[:2], calibration, settings.dpi, snakemake.output.image)
io.write_json(snakemake.output.report, report)
