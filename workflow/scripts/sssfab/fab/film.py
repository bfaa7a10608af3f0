"""The colour texture as an ink image for a transparent film (paper Sec. 5, "Color Texture").

The texture (transmission per surface column, RGB in (0, 1], 1 = clear) is
printed with an ink-jet printer on a transparent film laid on the volume. The
inks are calibrated as in the paper: a pattern of patches is printed, measured
under uniform back light with a calibrated camera, and the transmission of the
inks computed from it.

Calibration file (CSV): a header ``c,m,y,R,G,B``, then one row per patch: the
coverage of each ink (cyan, magenta, yellow; 0 = none, 1 = solid) and the
measured transmission of the printed film in each channel, in (0, 1]. Lines
starting with ``#`` are comments.

Model (Beer-Lambert, per channel c): -ln T_c = base_c + sum_k coverage_k D_kc,
where ``base`` is the bare film's absorbance and D the absorbance of each ink
at full coverage (natural-log optical densities). It ignores dot gain (the fit
residual says how well it holds for a printer). The texture is the transmission
of the inks, relative to the bare film: a texture of ones leaves the film clear
(no ink), and the film's own transmission exp(-base) is reported beside it.

Ink image: an RGB PNG at the film printer's resolution, R = 255 (1 - c),
G = 255 (1 - m), B = 255 (1 - y) (white = no ink), with its dpi in the PNG
header so that it prints at the volume's size. Row 0 is at y = Y: the image is
the top view of the volume.
"""

from __future__ import annotations

import csv
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.ndimage
import scipy.optimize
from PIL import Image

from .. import config, io

INKS = ("c", "m", "y")
CHANNELS = ("R", "G", "B")
#: Patches needed: twice the unknowns per channel (one density per ink and the base).
MIN_PATCHES = 2 * (len(INKS) + 1)
#: A pixel whose best coverages miss its absorbance by more than this is out of gamut.
GAMUT_TOLERANCE = 1e-9
#: Pixels inverted at once (bounds the memory).
PIXELS_PER_CHUNK = 1 << 18
MM_PER_INCH = 25.4


@dataclass(frozen=True)
class FilmSettings:
    """The config's ``fabrication.film`` section: the film printer's resolution (dpi), the texture (an EXR, or
    None: the texture comes from the texture stage, or there is no film) and the ink calibration (CSV)."""

    dpi: float
    texture: str | None
    ink_calibration: str

    @classmethod
    def from_config(cls, section: dict) -> "FilmSettings":
        values = config.with_defaults("fabrication.film", section)
        problems = config.missing_files(values if values["texture"] is not None else {}, "fabrication.film")
        if problems:
            raise config.ConfigError(problems)
        return cls(**values)


def texture_for(path, volume) -> tuple[np.ndarray, tuple[float, float]]:
    """The texture of an EXR [Ny, Nx, 3] for ``volume`` (a :class:`sssfab.volume.LayeredVolume`) and the size of
    its pixels (x, y) in mm: the texture covers the volume's surface, each of its pixels a whole number of the
    volume's columns (one where the texture is per column)."""
    texture = io.read_texture(path)
    rows, columns = volume.materials.shape[:2]
    ty, tx = texture.shape[:2]
    if rows % ty or columns % tx or rows // ty != columns // tx:
        raise io.InputError(f"{path}: texture of {ty} x {tx} pixels: expected the volume's {rows} x {columns} "
                            "columns, or a whole number of them per pixel (the same along x and y)")
    factor = rows // ty
    return texture, (volume.voxel_mm[0] * factor, volume.voxel_mm[1] * factor)


def texture_per_column(path, volume) -> np.ndarray:
    """The texture of ``path`` (:func:`texture_for`) on each of the volume's columns [Ny, Nx, 3]."""
    texture, column_mm = texture_for(path, volume)
    factor = int(round(column_mm[0] / volume.voxel_mm[0]))
    return np.repeat(np.repeat(texture, factor, axis=0), factor, axis=1)


@dataclass(frozen=True)
class InkCalibration:
    """Measured patches: ink coverages [n, 3] in [0, 1] and transmissions [n, 3] in (0, 1]."""

    path: Path
    coverage: np.ndarray
    transmission: np.ndarray


def read_ink_calibration(path) -> InkCalibration:
    """Read and validate an ink calibration CSV (format in the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise io.InputError(f"{path}: no such file; expected an ink calibration CSV")
    header, rows = None, []
    with path.open(newline="") as stream:
        for line_number, fields in enumerate(csv.reader(stream), start=1):
            if not fields or fields[0].lstrip().startswith("#") or not "".join(fields).strip():
                continue
            fields = [field.strip() for field in fields]
            if header is None:
                header = fields
                if header != list(INKS + CHANNELS):
                    raise io.InputError(f"{path}: line {line_number}: header {header}: expected the columns "
                                        f"{', '.join(INKS + CHANNELS)}")
                continue
            rows.append(_patch(path, len(rows) + 1, line_number, fields))
    if header is None:
        raise io.InputError(f"{path}: empty; expected a header {', '.join(INKS + CHANNELS)} and patches")
    if len(rows) < MIN_PATCHES:
        raise io.InputError(f"{path}: {len(rows)} patches; expected at least {MIN_PATCHES}")
    values = np.array(rows)
    coverage, transmission = values[:, : len(INKS)], values[:, len(INKS) :]
    design = np.column_stack([np.ones(len(coverage)), coverage])
    if np.linalg.matrix_rank(design) < design.shape[1]:
        raise io.InputError(f"{path}: the patches do not vary each ink independently; expected patches that "
                            "separate the inks (e.g. a grid of coverages of each)")
    return InkCalibration(path, coverage, transmission)


def _patch(path: Path, row: int, line: int, fields: list[str]) -> list[float]:
    where = f"{path}: row {row} (line {line})"
    if len(fields) != len(INKS + CHANNELS):
        raise io.InputError(f"{where}: {len(fields)} fields; expected {len(INKS + CHANNELS)} "
                            f"({', '.join(INKS + CHANNELS)})")
    values = []
    for column, text in zip(INKS + CHANNELS, fields):
        try:
            value = float(text)
        except ValueError:
            raise io.InputError(f"{where}, column {column}: {text!r} is not a number") from None
        if column in INKS and not 0.0 <= value <= 1.0:
            raise io.InputError(f"{where}, column {column}: coverage {text} outside [0, 1]")
        if column in CHANNELS and not 0.0 < value <= 1.0:
            raise io.InputError(f"{where}, column {column}: transmission {text} not in (0, 1]")
        values.append(value)
    return values


@dataclass(frozen=True)
class InkModel:
    """Beer-Lambert inks (module docstring): ``density`` [ink, channel] and ``base`` [channel], natural log."""

    density: np.ndarray
    base: np.ndarray
    residual_rms: float
    residual_max: float

    def __post_init__(self):
        if np.linalg.matrix_rank(self.density) < len(INKS):
            raise ValueError(f"ink densities {self.density.tolist()} are not independent: no ink mix reaches "
                             "every colour")

    @property
    def film_transmission(self) -> np.ndarray:
        """Transmission [3] of the bare film."""
        return np.exp(-self.base)

    def transmission(self, coverage) -> np.ndarray:
        """Transmission [..., 3] of ink coverages [..., 3], relative to the bare film."""
        return np.exp(-(np.asarray(coverage, float) @ self.density))

    def coverage(self, transmission) -> tuple[np.ndarray, np.ndarray]:
        """Coverages [..., 3] in [0, 1] whose absorbance is nearest (least squares) to that of ``transmission``.

        ``transmission`` [..., 3] is relative to the bare film. Returns (coverage,
        absorbance residual [...], the Euclidean norm over channels). The bounded
        least-squares problem is solved exactly per pixel: at its optimum each
        ink is free, at 0 or at 1, and for each of the 27 such patterns the free
        inks solve an unconstrained problem; the optimum is the best pattern
        whose free inks fall inside [0, 1] (all free, where that is inside, is exact).
        """
        transmission = np.asarray(transmission, float)
        wanted = -np.log(transmission).reshape(-1, len(CHANNELS))
        coverage = wanted @ np.linalg.inv(self.density)  # every ink free: exact where it is inside [0, 1]
        outside = np.flatnonzero(np.any((coverage < -1e-12) | (coverage > 1.0 + 1e-12), axis=1))
        patterns = []  # (fixed coverages, map from the absorbance left to the free inks' coverages)
        for pattern in itertools.product((None, 0.0, 1.0), repeat=len(INKS)):
            free = [k for k, value in enumerate(pattern) if value is None]
            if len(free) < len(INKS):
                fixed = np.array([0.0 if value is None else value for value in pattern])
                solve = np.zeros((len(CHANNELS), len(INKS)))
                if free:
                    solve[:, free] = np.linalg.pinv(self.density[free])
                patterns.append((fixed, fixed @ self.density, solve))
        for first in range(0, len(outside), PIXELS_PER_CHUNK):
            pixels = outside[first : first + PIXELS_PER_CHUNK]
            target = wanted[pixels]
            best, best_residual = np.zeros_like(target), np.full(len(target), np.inf)
            for fixed, fixed_absorbance, solve in patterns:
                candidate = fixed + (target - fixed_absorbance) @ solve
                inside = np.all((candidate >= -1e-12) & (candidate <= 1.0 + 1e-12), axis=1)
                miss = candidate @ self.density - target
                residual = np.einsum("pc,pc->p", miss, miss)
                better = inside & (residual < best_residual)
                best[better] = candidate[better]
                best_residual[better] = residual[better]
            coverage[pixels] = best
        coverage = np.clip(coverage, 0.0, 1.0)
        residual = np.linalg.norm(coverage @ self.density - wanted, axis=1)
        shape = transmission.shape[:-1]
        return coverage.reshape(shape + (len(INKS),)), residual.reshape(shape)


def fit_ink_model(calibration: InkCalibration) -> InkModel:
    """Non-negative least squares of -ln T = base + coverage @ density, per channel.

    ``residual_rms``, ``residual_max``: the fit's error in the measured
    transmission over all patches and channels.
    """
    design = np.column_stack([np.ones(len(calibration.coverage)), calibration.coverage])
    absorbance = -np.log(calibration.transmission)
    solution = np.column_stack([scipy.optimize.nnls(design, absorbance[:, c])[0] for c in range(len(CHANNELS))])
    residual = np.exp(-(design @ solution)) - calibration.transmission
    try:
        return InkModel(solution[1:], solution[0], float(np.sqrt(np.mean(residual**2))),
                        float(np.abs(residual).max()))
    except ValueError as error:
        raise io.InputError(f"{calibration.path}: {error}") from error


def film_texture(texture, column_mm, dpi: float, interpolation: str = "linear") -> np.ndarray:
    """The texture [Ny, Nx, 3] resampled at the pixel centres of a ``dpi`` film of the volume's size [H, W, 3].

    ``interpolation``: "linear" (between column centres) or "nearest" (each
    column's value over its column). Row 0 is at y = Y.
    """
    texture = _check_texture(texture)
    if interpolation not in ("linear", "nearest"):
        raise ValueError(f"film interpolation must be 'linear' or 'nearest', got {interpolation!r}")
    if len(column_mm) != 2 or min(column_mm) <= 0:
        raise ValueError(f"column_mm must be two positive lengths (mm), got {column_mm}")
    if not dpi > 0:
        raise ValueError(f"film dpi must be positive, got {dpi}")
    ny, nx = texture.shape[:2]
    pitch = MM_PER_INCH / dpi
    width = max(1, int(round(nx * column_mm[0] / pitch)))
    height = max(1, int(round(ny * column_mm[1] / pitch)))
    x = (np.arange(width) + 0.5) * pitch / column_mm[0] - 0.5  # in columns, from the first column's centre
    y = (height - 0.5 - np.arange(height)) * pitch / column_mm[1] - 0.5
    if interpolation == "nearest":
        x, y = np.clip(np.floor(x + 0.5), 0, nx - 1), np.clip(np.floor(y + 0.5), 0, ny - 1)
    rows, cols = np.meshgrid(y, x, indexing="ij")
    return np.stack([scipy.ndimage.map_coordinates(texture[..., c], [rows, cols], order=1, mode="nearest")
                     for c in range(len(CHANNELS))], axis=-1)


def _check_texture(texture) -> np.ndarray:
    texture = np.asarray(texture, float)
    if texture.ndim != 3 or texture.shape[-1] != len(CHANNELS):
        raise ValueError(f"texture shape {texture.shape}: expected [Ny, Nx, 3] (R, G, B)")
    if not np.all(np.isfinite(texture) & (texture > 0) & (texture <= 1)):
        raise ValueError("texture transmissions must be in (0, 1]")
    return texture


def write_film(texture, column_mm, calibration: InkCalibration, dpi: float, path,
               interpolation: str = "linear") -> dict:
    """Write the ink image of ``texture`` (module docstring) as a PNG at ``path``; return a report.

    ``texture`` [Ny, Nx, 3]: the wanted transmission on the volume's columns of
    ``column_mm`` (x, y) mm. The report holds the image's size in pixels and mm,
    the ink model and its fit residual, the bare film's transmission, and the
    error of the transmission the printed (8-bit) inks give against the wanted
    one over all pixels and channels (max and RMS), with the pixels out of the
    inks' gamut (given the nearest mix).
    """
    texture = _check_texture(texture)
    model = fit_ink_model(calibration)
    wanted = film_texture(texture, column_mm, dpi, interpolation)
    coverage, residual = model.coverage(wanted)
    levels = np.rint(255.0 * (1.0 - coverage)).astype(np.uint8)
    printed = model.transmission(1.0 - levels / 255.0)
    error = printed - wanted
    outside = residual > GAMUT_TOLERANCE
    with io.atomic_path(path) as temporary:
        Image.fromarray(levels).save(temporary, dpi=(dpi, dpi))
    height, width = levels.shape[:2]
    return {
        "path": str(path),
        "dpi": dpi,
        "size_px": [width, height],
        "size_mm": [width * MM_PER_INCH / dpi, height * MM_PER_INCH / dpi],
        "texture_mm": [texture.shape[1] * column_mm[0], texture.shape[0] * column_mm[1]],
        "interpolation": interpolation,
        "encoding": "R = 255 (1 - c), G = 255 (1 - m), B = 255 (1 - y); row 0 at y = Y",
        "calibration": str(calibration.path),
        "model": {"density": model.density.tolist(), "base": model.base.tolist(),
                  "fit_residual_rms": model.residual_rms, "fit_residual_max": model.residual_max},
        "film_transmission": model.film_transmission.tolist(),
        "error": {"max": float(np.abs(error).max()), "rms": float(np.sqrt(np.mean(error**2)))},
        "out_of_gamut": {"pixels": int(outside.sum()), "fraction": float(outside.mean())},
        "ink_free": bool(np.all(levels == 255)),
    }
