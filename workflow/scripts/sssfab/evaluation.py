"""How close the volume as it will be made comes to its target (paper Sec. 6, Figures 5 to 8).

The target and the volume as made are compared as local BSSRDFs (windows
[Ny, Nx, 2W+1, 2W+1, 3], mm^-2, :class:`sssfab.bssrdf.LocalBSSRDF`):

* heterogeneous target: the factorised target's windows, and the made volume's
  from one diffusion evaluation at its depths (:func:`made_responses`), seen
  through the film, T(x_i) T(x_o) R'_d(x_i, x_o) (:func:`sssfab.texture.apply`),
  where the texture stage made one;
* homogeneous target: its R(r) and the made layout's (:func:`sssfab.optics.layered_profile`)
  averaged over pairs of pixels (:func:`sssfab.bssrdf.pixel_windows`) on a square
  patch of ``image_px`` pixels of ``image_pitch_mm``, windows reaching across it
  (:func:`patch_windows`); light entering off the patch is not rendered.

Lights (:func:`lights`) are irradiance maps L(x_i) (power per mm^2, uniform over
each pixel). The image under L is the light leaving each pixel,

    I(x_o) = sum_i L(x_i) R_d(x_i, x_o) A,    A = pitch^2 (mm^2),

every light at once through the sparse matrix R_d(x_i, x_o) (:func:`sssfab.bssrdf.images`; its
uniform light, L = 1, is :func:`sssfab.render.diffuse_image`):
uniform light L = 1; a spot of unit power into one pixel, L = 1/A there (its
image is that pixel's window); a line of unit power into each pixel of one
column; a disc, L = 1 on the pixels whose centres lie within ``disc_radius_mm``
of the surface's centre (Figure 7). The line scanned across the sample, a
column every ``line_step_px`` pixels, gives the paper's E_r (Sec. 6),

    E_r = sum_i (I_i - I'_i)^2 / sum_i I_i^2,

I the target's images, I' the volume's, i over every pixel and channel of every
image of the scan (per channel: over that channel's).

The share of the target out of the gamut is the mapping's: of the pixels whose
best layout's Eq. 5 exceeds ``homogeneous.warn_relative_error`` (the initialize
stage's count; a homogeneous target is in or out as a whole), what the run's
warning names. The target's pixels are also placed on the gamut map
(:class:`sssfab.gamut.GamutMap`) by their homogeneous fit
(:func:`sssfab.mapping.fit_homogeneous`, the initialisation's): per channel the
map's cell of the grid material nearest to (sigma_s', sigma_a) in each axis
(the plotted cells); ``map_share_channels`` is the share of pixels whose cell in
that channel is outside the map's gamut or off the map.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass

import numpy as np

from . import config, optics
from .bssrdf import LocalBSSRDF, PixelProfiles, RadialProfile, WindowClasses, channel_errors, images, pixel_windows, window_gather
from .bssrdf import relative_error as profile_relative_error
from .diffusion.reference import Boundaries
from .gamut import GamutMap
from .mapping import HomogeneousFit, fit_homogeneous, materials_of
from .texture import apply
from .volume import LayeredVolume


@dataclass(frozen=True)
class EvaluationSettings:
    """The config's ``evaluate`` section (module docstring; schema for each key)."""

    points: tuple[tuple[int, int], ...] | None
    line_step_px: int
    disc_radius_mm: float
    image_px: int
    image_pitch_mm: float

    @classmethod
    def from_config(cls, section: dict) -> "EvaluationSettings":
        values = config.with_defaults("evaluate", section)
        points = None if values["points"] is None else tuple(tuple(point) for point in values["points"])
        return cls(**dict(values, points=points))

    def shape_problems(self, shape: tuple[int, int]) -> list[str]:
        """The given points that lie off a surface of ``shape`` (pixels y, x)."""
        ny, nx = shape
        return [f"evaluate.points[{index}] = [{y}, {x}] lies off the target's {ny} x {nx} pixels ([y, x], from 0)"
                for index, (y, x) in enumerate(self.points or ()) if not (y < ny and x < nx)]

    def target_problems(self, target) -> list[str]:
        """:meth:`shape_problems` of a target (:class:`sssfab.targets.TargetSpec`) whose surface is known before
        it is read: a sample's size, a homogeneous target's patch; an atlas's is checked by the stage."""
        if target.source == "sample":
            return self.shape_problems(target.size)
        return [] if target.heterogeneous else self.shape_problems((self.image_px, self.image_px))

    def points_of(self, shape: tuple[int, int]) -> tuple[tuple[int, int], ...]:
        """The pixels (y, x) of the spots, the drawn lines and the profiles on a surface of ``shape``."""
        problems = self.shape_problems(shape)
        if problems:
            raise config.ConfigError(problems)
        ny, nx = shape
        return self.points or tuple(dict.fromkeys([(ny // 2, nx // 2), (ny // 4, nx // 4), (3 * ny // 4, 3 * nx // 4)]))


# --------------------------------------------------------------------------- lights and images


@dataclass(frozen=True)
class Light:
    """A light's name and its irradiance [Ny, Nx] (power per mm^2) (module docstring)."""

    name: str
    irradiance: np.ndarray


def spot(shape: tuple[int, int], point: tuple[int, int], pitch_mm: float) -> Light:
    """Unit power into pixel ``point`` (y, x)."""
    irradiance = np.zeros(shape)
    irradiance[point] = 1.0 / pitch_mm**2
    return Light(f"spot at (y={point[0]}, x={point[1]})", irradiance)


def line(shape: tuple[int, int], x: int, pitch_mm: float) -> Light:
    """Unit power into each pixel of column ``x``."""
    irradiance = np.zeros(shape)
    irradiance[:, x] = 1.0 / pitch_mm**2
    return Light(f"line at x={x}", irradiance)


def disc(shape: tuple[int, int], radius_mm: float, pitch_mm: float) -> Light:
    """Unit irradiance on the pixels whose centres lie within ``radius_mm`` of the surface's centre."""
    ny, nx = shape
    y, x = np.mgrid[0:ny, 0:nx]
    distance = pitch_mm * np.hypot(y + 0.5 - 0.5 * ny, x + 0.5 - 0.5 * nx)
    return Light(f"disc of {radius_mm:g} mm radius", (distance <= radius_mm).astype(float))


def lights(shape: tuple[int, int], pitch_mm: float, points, settings: EvaluationSettings) -> list[Light]:
    """The rendered lights: uniform, a spot at each point, a line through each point's column, the disc."""
    columns = dict.fromkeys(x for _, x in points)
    return ([Light("uniform", np.ones(shape))] + [spot(shape, point, pitch_mm) for point in points]
            + [line(shape, x, pitch_mm) for x in columns] + [disc(shape, settings.disc_radius_mm, pitch_mm)])


def line_scan(windows: np.ndarray, pitch_mm: float, step_px: int) -> tuple[np.ndarray, np.ndarray]:
    """The columns x of the scan and its images [n, Ny, Nx, 3] (module docstring)."""
    shape = windows.shape[:2]
    columns = np.arange(0, shape[1], step_px)
    return columns, images(windows, np.stack([line(shape, int(x), pitch_mm).irradiance for x in columns]), pitch_mm)


def scan_error(target: np.ndarray, predicted: np.ndarray) -> tuple[float, np.ndarray]:
    """E_r (module docstring) of images [..., 3] against the target's, over all channels and per channel [3]."""
    squared = (target - predicted) ** 2
    axes = tuple(range(target.ndim - 1))
    return float(squared.sum() / np.sum(target**2)), squared.sum(axis=axes) / np.sum(target**2, axis=axes)


# --------------------------------------------------------------------------- errors, profiles, gamut


def pixel_errors(target: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Eq. 5 of each pixel's window [Ny, Nx] (over its offsets and channels)."""
    return np.sum((predicted - target) ** 2, axis=(2, 3, 4)) / np.sum(target**2, axis=(2, 3, 4))


def window_channel_errors(target: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Eq. 5 of each channel [3] of windows."""
    return np.sum((predicted - target) ** 2, axis=(0, 1, 2, 3)) / np.sum(target**2, axis=(0, 1, 2, 3))


def window_profile(window: np.ndarray, on: np.ndarray, pitch_mm: float,
                   total: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A window [2W+1, 2W+1, C] as a profile: the mean (with ``total``, the sum) over each class of offsets
    (:class:`sssfab.bssrdf.WindowClasses`) of those where ``on`` [2W+1, 2W+1] holds [n, C] (mm^-2), and the
    classes' distances [n] (mm, ascending; classes at one distance are kept apart)."""
    classes = WindowClasses.of((window.shape[0] - 1) // 2)
    n = len(classes.classes)
    index = classes.index[on]
    counts = np.bincount(index, minlength=n)
    sums = np.stack([np.bincount(index, window[on][:, c], n) for c in range(window.shape[-1])], 1)
    order = np.argsort(classes.radius_px)
    order = order[counts[order] > 0]
    return classes.radius_px[order] * pitch_mm, sums[order] / (1 if total else counts[order, None])


def point_profile(windows: np.ndarray, point: tuple[int, int], pitch_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The window of pixel ``point`` (y, x) of windows [Ny, Nx, 2W+1, 2W+1, 3] as a profile
    (:func:`window_profile`) over its offsets that lie on the surface."""
    ny, nx, side = windows.shape[:3]
    _, inside = window_gather((ny, nx), (side - 1) // 2, [point[0] * nx + point[1]])
    return window_profile(windows[point], inside[0], pitch_mm)


def gamut_cells(gamut_map: GamutMap, sigma_s_prime: np.ndarray, sigma_a: np.ndarray):
    """Per pixel and channel ([..., 3], mm^-1) whether the point lies on the map and whether its cell is in the
    gamut (module docstring): (on_map, inside), boolean [..., 3]."""
    channel = np.arange(3)
    cells, on_map = [], np.ones(np.shape(sigma_a), dtype=bool)
    for axis, values in ((gamut_map.sigma_s_prime, sigma_s_prime), (gamut_map.sigma_a, sigma_a)):
        cells.append(np.searchsorted(0.5 * (axis[1:] + axis[:-1]), values))
        on_map &= (values >= axis[0]) & (values <= axis[-1])
    return on_map, on_map & gamut_map.inside[channel, cells[0], cells[1]]


# --------------------------------------------------------------------------- the two kinds of target


def made_responses(engine, volume: LayeredVolume, materials, target: LocalBSSRDF) -> tuple[np.ndarray, dict]:
    """The windows (mm^-2) of a volume at its own depths, one diffusion evaluation of the engine
    (:class:`sssfab.diffusion.engine.DepthObjective`), and the evaluations it counted."""
    materials = materials_of(volume, materials)
    problem = engine.depth_objective(volume, materials, target.windows, Boundaries(eta=materials[0].eta))
    return problem.responses(volume.boundaries), dict(problem.evaluations)


def layout_profile(volume: LayeredVolume, materials, r: np.ndarray) -> RadialProfile:
    """R(r) on ``r`` (mm) of a volume with one layout under every column (:func:`sssfab.optics.layered_profile`)."""
    if np.ptp(volume.boundaries, axis=(0, 1)).max() > 1e-9 or np.ptp(volume.materials, axis=(0, 1)).max() > 0:
        raise ValueError("the volume's columns differ: a homogeneous target's volume has one layout")
    materials = materials_of(volume, materials)
    present = volume.materials[0, 0] >= 0
    layers = [materials[m] for m in volume.materials[0, 0][present]]
    values = optics.layered_profile(np.array([m.sigma_a for m in layers]), np.array([m.sigma_s_prime for m in layers]),
                                    volume.thickness_mm[0, 0][present], r, layers[0].eta)
    return RadialProfile(r, values)


def patch_windows(profile: RadialProfile, settings: EvaluationSettings) -> LocalBSSRDF:
    """A homogeneous R(r)'s windows on the settings' square patch (module docstring), 0 off the patch."""
    n = settings.image_px
    classes = WindowClasses.of(n - 1)
    values = pixel_windows(lambda r: profile.resampled(r).values, classes, settings.image_pitch_mm)
    _, inside = window_gather((n, n), n - 1)
    windows = np.where(inside[..., None], classes.window_of(values)[None], 0.0)
    return LocalBSSRDF(windows.reshape(n, n, 2 * n - 1, 2 * n - 1, 3), settings.image_pitch_mm)


# --------------------------------------------------------------------------- the evaluation


@dataclass(frozen=True)
class Evaluation:
    """The target's and the made volume's windows (mm^-2; the volume's as seen), the points, the lights and
    their images [n_lights, Ny, Nx, 3] (target, volume), the target's homogeneous fit, its cells on the gamut map
    (:func:`gamut_cells`), the metrics, the film's factor T(x_i) T(x_o) of each window (None without a film)
    and where the surface's corner lies on the volume's top (x, y mm)."""

    target: LocalBSSRDF
    predicted: np.ndarray
    points: tuple
    lights: list
    target_images: np.ndarray
    predicted_images: np.ndarray
    fit: HomogeneousFit
    on_map: np.ndarray
    inside: np.ndarray
    metrics: dict
    film: np.ndarray | None
    origin_mm: tuple[float, float]


def evaluate(target: LocalBSSRDF, predicted: np.ndarray, fit: HomogeneousFit, gamut_map: GamutMap,
             settings: EvaluationSettings, errors: dict, out_of_gamut: dict, film: np.ndarray | None = None,
             origin_mm: tuple[float, float] = (0.0, 0.0)) -> Evaluation:
    """Renders, scan, gamut placement and metrics of ``predicted`` windows against ``target``; ``errors``: the
    Eq. 5 values of the mapping's steps, put first in the metrics; ``out_of_gamut``: the mapping's share out of
    the gamut and its threshold (module docstring); ``film`` and ``origin_mm``: as in :class:`Evaluation`."""
    pitch = target.pitch_mm
    points = settings.points_of(target.shape)
    shown = lights(target.shape, pitch, points, settings)
    irradiance = np.stack([light.irradiance for light in shown])
    rendered = [images(windows, irradiance, pitch) for windows in (target.windows, predicted)]
    columns, scans = zip(*(line_scan(windows, pitch, settings.line_step_px) for windows in (target.windows, predicted)))
    e_r, e_r_channels = scan_error(*scans)
    uniform, uniform_channels = scan_error(rendered[0][0], rendered[1][0])
    on_map, inside = gamut_cells(gamut_map, fit.sigma_s_prime, fit.sigma_a)
    metrics = {
        "relative_error": errors,
        "relative_error_channels": window_channel_errors(target.windows, predicted),
        "line_scan": {"E_r": e_r, "E_r_channels": e_r_channels, "columns": columns[0]},
        "uniform_light": {"E_r": uniform, "E_r_channels": uniform_channels},
        "out_of_gamut": {"share": out_of_gamut["share"], "threshold": out_of_gamut["threshold"],
                         "map_share_channels": np.mean(~inside, axis=(0, 1)),
                         "off_map_share": float(np.mean(~on_map.all(axis=-1)))},
        "points": [list(point) for point in points],
        "lights": [light.name for light in shown],
    }
    return Evaluation(target, predicted, points, shown, rendered[0], rendered[1], fit, on_map, inside, metrics,
                      film, tuple(origin_mm))


def evaluate_heterogeneous(engine, volume: LayeredVolume, materials, target: LocalBSSRDF, profiles: PixelProfiles,
                           gamut_map: GamutMap, settings: EvaluationSettings, initialized: dict, optimized: dict,
                           texture: np.ndarray | None = None, textured: dict | None = None) -> Evaluation:
    """The evaluation of a heterogeneous target's volume as made (module docstring); ``initialized``, ``optimized``
    and ``textured``: the initialize, optimize and texture stages' metrics; ``texture`` [Ny, Nx, 3]: the film's,
    if any."""
    bare, evaluations = made_responses(engine, volume, materials, target)
    film = None if texture is None else apply(np.ones_like(bare), texture)
    seen = bare if film is None else bare * film
    fit = fit_homogeneous(profiles, materials[0].eta)
    errors = {"initialised": optimized["relative_error_initial"], "optimised": optimized["relative_error_quantised"],
              "textured": None if textured is None else textured["relative_error_with_film"],
              "as_made": target.relative_error(seen), "as_made_without_film": target.relative_error(bare)}
    result = evaluate(target, seen, fit, gamut_map, settings, errors, initialized["out_of_gamut"], film)
    counts = {"optimize": optimized["evaluations"], "evaluate": evaluations}
    if textured is not None:
        counts["texture"] = textured["evaluations"]
    counts["total"] = sum(sum(count.values()) for count in counts.values())
    result.metrics["diffusion_evaluations"] = counts
    return result


def evaluate_homogeneous(target, volume: LayeredVolume, materials, gamut_map: GamutMap, settings: EvaluationSettings,
                         mapped: dict, texture: np.ndarray | None = None,
                         column_mm: tuple[float, float] | None = None) -> Evaluation:
    """The evaluation of a homogeneous target (:class:`sssfab.targets.HomogeneousTarget`) and its volume as made
    (module docstring); ``mapped``: the homogeneous mapping's metrics; ``texture`` [Ny, Nx, 3]: the user's film
    (``fabrication.film.texture``), if any, on pixels ``column_mm`` (x, y) wide from the volume's corner. Eq. 5
    as made is that of the profiles on the target's r grid, the mapping's measure; ``as_made_pixels`` that of the
    patch's windows, seen through the film where there is one."""
    predicted = layout_profile(volume, materials, target.profile.r)
    windows, made = patch_windows(target.profile, settings), patch_windows(predicted, settings)
    classes, pitch = WindowClasses.of(windows.window), windows.pitch_mm
    values = pixel_windows(lambda r: target.profile.resampled(r).values, classes, pitch)
    fit = fit_homogeneous(PixelProfiles(values[None, None], pitch, classes.window), materials[0].eta)
    fit = HomogeneousFit(*(np.broadcast_to(part, (*windows.shape, 3)) for part in
                           (fit.sigma_a, fit.sigma_s_prime, fit.misfit)))
    width = np.array(volume.materials.shape[1::-1]) * np.array(volume.voxel_mm[:2])
    origin = tuple(0.5 * (width - settings.image_px * settings.image_pitch_mm))
    film = None if texture is None else apply(np.ones_like(made.windows),
                                              patch_texture(texture, column_mm, origin, settings))
    seen = made.windows if film is None else made.windows * film
    errors = {"mapped": mapped["relative_error"], "as_made": profile_relative_error(target.profile, predicted),
              "as_made_pixels": windows.relative_error(seen)}
    if film is not None:
        errors["as_made_pixels_without_film"] = windows.relative_error(made)
    result = evaluate(windows, seen, fit, gamut_map, settings, errors, mapped["out_of_gamut"], film, origin)
    result.metrics["relative_error_channels"] = channel_errors(target.profile, predicted)
    result.metrics["diffusion_evaluations"] = {"total": 0}
    return result


def patch_texture(texture: np.ndarray, column_mm: tuple[float, float], origin_mm: tuple[float, float],
                  settings: EvaluationSettings) -> np.ndarray:
    """The film's transmission [n, n, 3] over a homogeneous target's patch whose corner lies at ``origin_mm`` (x, y)
    on the volume's top: at each patch pixel's centre, the texture's pixel there (1, no film, off the texture)."""
    centres = (np.arange(settings.image_px) + 0.5) * settings.image_pitch_mm
    ny, nx = texture.shape[:2]
    columns, rows = (np.floor((origin_mm[a] + centres) / column_mm[a]).astype(int) for a in range(2))
    on = ((rows >= 0) & (rows < ny))[:, None] & ((columns >= 0) & (columns < nx))[None, :]
    sampled = texture[np.clip(rows, 0, ny - 1)][:, np.clip(columns, 0, nx - 1)]
    return np.where(on[..., None], sampled, 1.0)


def point_windows(evaluation: Evaluation) -> dict:
    """What the Monte Carlo check (:mod:`sssfab.verification`) needs of the points: their windows [n, 2W+1, 2W+1, 3]
    (mm^-2) of the target and of the volume as seen, the film's factor (1 without a film), which offsets
    lie on the surface [n, 2W+1, 2W+1], the points [n, 2] (y, x), the pitch (mm) and ``origin_mm``."""
    ny, nx = evaluation.target.shape
    flat = [y * nx + x for y, x in evaluation.points]
    _, on_surface = window_gather((ny, nx), evaluation.target.window, flat)
    at = tuple(np.array(evaluation.points).T)
    film = np.ones_like(evaluation.predicted[at]) if evaluation.film is None else evaluation.film[at]
    return {"target": evaluation.target.windows[at], "predicted": evaluation.predicted[at], "film": film,
            "on_surface": on_surface, "points": np.array(evaluation.points), "pitch_mm": evaluation.target.pitch_mm,
            "origin_mm": np.array(evaluation.origin_mm)}


def stage_times(benchmarks: dict) -> dict:
    """Stage -> its run time (s: the mean of column ``s`` of its Snakemake benchmark TSV), None where the file
    is absent (a result made before benchmarks were kept)."""
    times = {}
    for stage, path in sorted(benchmarks.items()):
        try:
            with open(path, newline="") as handle:
                seconds = [float(row["s"]) for row in csv.DictReader(handle, delimiter="\t")]
        except FileNotFoundError:
            seconds = []
        times[stage] = float(np.mean(seconds)) if seconds else None
    return times


def stacked_renders(evaluation: Evaluation) -> np.ndarray:
    """The linear images as one [n_lights Ny, 2 Nx, 3]: a row per light, the target left, the volume right."""
    return np.concatenate([np.concatenate(pair, axis=1)
                           for pair in zip(evaluation.target_images, evaluation.predicted_images)], axis=0)
