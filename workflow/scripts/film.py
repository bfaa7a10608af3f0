"""Stage film: the texture as an ink image for the transparent film (paper Sec. 5)."""

from sssfab import io, logs
from sssfab.fab import film
from sssfab.volume import LayeredVolume

logs.to_file(snakemake.log[0])
settings = film.FilmSettings.from_config(snakemake.params.film)
volume = LayeredVolume.load(snakemake.input.volume)
texture, column_mm = film.texture_for(snakemake.input.texture, volume)
calibration = film.read_ink_calibration(snakemake.input.ink_calibration)
report = film.write_film(texture, column_mm, calibration, settings.dpi, snakemake.output.image)
io.write_json(snakemake.output.report, report)
