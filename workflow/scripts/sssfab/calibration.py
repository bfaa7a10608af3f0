"""Basis materials and their calibration from a measured spot profile (paper Sec. 5).

A basis material is homogeneous: reduced scattering sigma_s' and absorption
sigma_a per channel (mm^-1) and a refractive index eta. The paper measures
them as Jensen et al. (2001) do: a laser spot at normal incidence on a thick
block, the radial profile of the light leaving the surface around it, and a
fit of a diffusion model to that profile. The model here is photon beam
diffusion with its total made exact by radiative transfer
(:func:`sssfab.beam_diffusion.beam_diffusion_profile`), not the dipole: on
Monte Carlo spot profiles the dipole's shape is off by up to a factor of 1.6
within a few mean free paths of the spot, and with it the fitted sigma_s' came
out 4.5 percent low at reduced albedo 0.95 (the red sample's blue channel).

Calibration (:func:`calibrate`), per channel:

1. The spot centre is the sub-pixel centroid of the peak region
   (:func:`sssfab.io.spot_centre`); the image divided by the power entering
   is R(r) in mm^-2, averaged over one-pixel-wide annuli out to the largest
   circle inside the image (:func:`sssfab.bssrdf.radial_average`).
2. The model of each annulus is the model profile averaged over the same
   pixels, each pixel integrated over its area (``SUPERSAMPLE`` x
   ``SUPERSAMPLE`` points): a pixel's value is the exitance averaged over the
   pixel, and near the spot the profile curves too much across a pixel for
   its centre value to stand for it.
3. The fit minimises, in x = (log sigma_a, log sigma_s') within
   ``SIGMA_A_BOUNDS`` and ``SIGMA_S_PRIME_BOUNDS``, the misfit of the
   profile's *shape* over the fit range (log R_meas - log R_model with its
   mean removed: the fall-off, which gives sigma_tr) plus ``TOTAL_WEIGHT``
   times the misfit of the power reflected inside the largest full circle
   (which gives the albedo). As Jensen et al. (2001) do, the level comes from
   the total diffuse reflectance and not from the profile near the source,
   where diffusion is off. The beam diffusion's own total is 0.2 to 1.3
   percent below radiative transfer at reduced albedos 0.95 to 0.999 (the
   dipole's 0.1 to 11 percent above), and sigma_s' is about six times as
   sensitive to it, so the model's total is that of
   :func:`sssfab.transport.semi_infinite_total`. A coarse
   grid over the bounds gives the start, nlopt's BOBYQA the optimum.
4. The fit range starts at ``r_min_mfp`` transport mean free paths
   1/sigma_t' (diffusion does not hold near the source; sigma_t' comes from
   the fit, so fit and range are iterated until the range is stable), and at
   least ``MIN_FIT_RADIUS_PX`` pixels (inside that the centre estimate's error
   dominates). It ends where the signal drops into the noise: at the first
   annulus, outward from the one of best signal-to-noise ratio, whose mean is
   below ``noise_floor`` times its standard error (the scatter of its pixels
   over the square root of their number; this follows shot noise, which grows
   with the signal, where one noise level taken from the image's corners
   would not), or at ``r_max_mm``, whichever comes first.

A coefficient that ends on its bound is not determined by the measurement
(typically sigma_a of a material whose absorption length 1/sigma_tr is much
longer than the field of view); :func:`calibrate` logs a warning then.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import nlopt
import numpy as np
import scipy.sparse

from . import config, transport
from .beam_diffusion import beam_diffusion_profile
from .bssrdf import RadialProfile, radial_average
from .io import CHANNEL_NAMES, InputError, SpotMeasurement, full_circle_radius_px, read_spot_measurement
from .material import Material

CHANNELS = 3
LOG = logging.getLogger(__name__)
_DEFAULTS = config.defaults("calibration")

SIGMA_A_BOUNDS = (1e-5, 10.0)
SIGMA_S_PRIME_BOUNDS = (0.01, 100.0)
SUPERSAMPLE = 4
MIN_FIT_RADIUS_PX = 2.0
MIN_FIT_SAMPLES = 5
TOTAL_WEIGHT = 100.0  # weight of the disc-power misfit per fitted annulus (see _log_misfit)
_NODES_PER_PIXEL = 8
_GRID_STEP_DECADES = 0.2
_MAX_RANGE_ITERATIONS = 6
_MIN_NOISE_PIXELS = 8
_TAIL_POINTS = 256


@dataclass(frozen=True)
class CalibrationResult:
    """The fit of one material to one spot measurement.

    measured, fitted: R(r) on the same r grid (mm, mm^-2); fit_range_mm: [3, 2]
    (r_min, r_max) of the radii used per channel; relative_residual: [3] RMS of
    log R_meas - log R_fit over the fit range (about the typical relative
    deviation); source_path: the measurement file.
    """

    material: Material
    measured: RadialProfile
    fitted: RadialProfile
    fit_range_mm: np.ndarray
    relative_residual: np.ndarray
    source_path: Path

    def to_dict(self) -> dict:
        """A summary for a report (JSON-ready)."""
        return {
            "material": self.material.to_dict(),
            "source_path": str(self.source_path),
            "fit_range_mm": np.asarray(self.fit_range_mm).tolist(),
            "relative_residual": np.asarray(self.relative_residual).tolist(),
        }


@dataclass(frozen=True)
class _Footprint:
    """Which points each annulus averages: model annulus means = weights @ R(r_nodes).

    r_nodes: [n_nodes] mm, evenly spaced by h, but the first at h / 4, not 0: the profile goes as
    c / r at the beam, and its value at h / 4 gives the linear interpolation over [0, h] the integral
    2 pi c h of c / r; weights: sparse [n_bins, n_nodes]
    (linear interpolation of R between nodes, averaged over the supersampled
    pixels of each annulus); r: [n_bins] the mean pixel-centre radius of each
    annulus, as :func:`radial_average` reports it; counts: [n_bins] pixels; pixel_mm2: a pixel's area;
    disc_radius_mm: the radius of a circle of the annuli's area.
    """

    r_nodes: np.ndarray
    weights: scipy.sparse.csr_array
    r: np.ndarray
    counts: np.ndarray
    pixel_mm2: float
    disc_radius_mm: float


def _pixel_footprint(shape, centre_px, pitch_mm, r_edges_mm, supersample=SUPERSAMPLE) -> _Footprint:
    """The footprint of :func:`radial_average`'s annuli (same binning of pixel centres)."""
    height, width = shape[:2]
    ys, xs = np.mgrid[0:height, 0:width]
    dx, dy = (xs - centre_px[0]).ravel(), (ys - centre_px[1]).ravel()
    radius = np.hypot(dx, dy) * pitch_mm
    which = np.digitize(radius, r_edges_mm) - 1
    inside = (which >= 0) & (which < len(r_edges_mm) - 1)
    dx, dy, which, radius = dx[inside], dy[inside], which[inside], radius[inside]
    n_bins = len(r_edges_mm) - 1
    counts = np.bincount(which, minlength=n_bins)
    spacing = pitch_mm / _NODES_PER_PIXEL
    n_nodes = int((radius.max() + pitch_mm) / spacing) + 2  # a subsample is < pitch / sqrt(2) from its centre
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    weights = np.zeros(n_bins * n_nodes)
    for chunk in np.array_split(np.arange(which.size), max(1, which.size // 65536)):
        sub_r = np.hypot(dx[chunk, None, None] + offsets[None, :, None],
                         dy[chunk, None, None] + offsets[None, None, :]).reshape(chunk.size, -1) * pitch_mm
        lower = np.floor(sub_r / spacing).astype(int)
        fraction = sub_r / spacing - lower
        share = 1.0 / (counts[which[chunk]] * supersample**2)[:, None]
        flat = which[chunk, None] * n_nodes + lower
        weights += np.bincount(flat.ravel(), ((1.0 - fraction) * share).ravel(), weights.size)
        weights += np.bincount(flat.ravel() + 1, (fraction * share).ravel(), weights.size)
    keep = counts > 0
    return _Footprint(
        r_nodes=spacing * np.concatenate([[0.25], np.arange(1, n_nodes)]),
        weights=scipy.sparse.csr_array(weights.reshape(n_bins, n_nodes)[keep]),
        r=np.bincount(which, radius, n_bins)[keep] / counts[keep],
        counts=counts[keep],
        pixel_mm2=pitch_mm**2,
        disc_radius_mm=pitch_mm * math.sqrt(counts.sum() / math.pi),
    )


def _model(footprint: _Footprint, sigma_a: float, sigma_s_prime: float, eta: float) -> tuple[np.ndarray, float]:
    """The model (:func:`sssfab.beam_diffusion.beam_diffusion_profile`) of one channel (mm^-1): its annulus means
    [n_bins] and the disc's sum of annulus mean times pixel count.

    The profile goes as c / r at the beam, which no set of points per pixel integrates, so the disc's
    sum is not the annuli's but the exact total (:func:`sssfab.transport.semi_infinite_total`) less
    the profile's power beyond the disc's radius (that of a circle of the disc's area), over the
    pixel area.
    """
    means = footprint.weights @ beam_diffusion_profile(sigma_a, sigma_s_prime, footprint.r_nodes, eta)
    decay = math.sqrt(3.0 * sigma_a * (sigma_a + sigma_s_prime))  # Grosjean's sigma_tr is at least decay / sqrt(2)
    log_r = np.linspace(math.log(footprint.disc_radius_mm), math.log(footprint.disc_radius_mm + 60.0 / decay),
                        _TAIL_POINTS)
    r_tail = np.exp(log_r)
    tail = np.trapezoid(beam_diffusion_profile(sigma_a, sigma_s_prime, r_tail, eta) * 2.0 * np.pi * r_tail**2, log_r)
    total = transport.semi_infinite_total(sigma_s_prime / (sigma_a + sigma_s_prime), eta)
    return means, float(total - tail) / footprint.pixel_mm2


def _log_misfit(footprint, log_measured, in_range, x, eta, log_disc) -> float:
    """Shape misfit of the profile over the fit range plus the misfit of the power inside the disc.

    The profile enters with its mean log offset removed, so it fixes the fall-off
    (sigma_tr) but not the level; the level comes from the power reflected inside
    the largest full circle (``log_disc``: log of sum over annuli of R times pixel
    count), which the model predicts well even where it misses the profile's shape.
    """
    return _misfit(*_model(footprint, math.exp(x[0]), math.exp(x[1]), eta), log_measured, in_range, log_disc)


def _misfit(model, disc, log_measured, in_range, log_disc) -> float:
    """:func:`_log_misfit` of the model's annulus means ``model`` [n_bins] and disc sum ``disc`` (one channel)."""
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        residual = log_measured[in_range] - np.log(model[in_range])
        disc = math.log(disc) - log_disc if disc > 0 else math.inf
        value = float(np.sum((residual - residual.mean()) ** 2) + TOTAL_WEIGHT * residual.size * disc**2)
    return value if math.isfinite(value) else 1e300


def _log_bounds():
    return np.log([SIGMA_A_BOUNDS[0], SIGMA_S_PRIME_BOUNDS[0]]), np.log([SIGMA_A_BOUNDS[1], SIGMA_S_PRIME_BOUNDS[1]])


def _grid_start(footprint, log_measured, in_range, eta, log_disc) -> np.ndarray:
    """The best point [3, 2] of a coarse log grid over the bounds, per channel (the fit's start)."""
    lower, upper = _log_bounds()
    step = _GRID_STEP_DECADES * math.log(10.0)
    axes = [np.linspace(lo, hi, int(round((hi - lo) / step)) + 1) for lo, hi in zip(lower, upper)]
    best = np.full(CHANNELS, np.inf)
    start = np.zeros((CHANNELS, 2))
    for log_a in axes[0]:
        for log_s in axes[1]:
            model, disc = _model(footprint, math.exp(log_a), math.exp(log_s), eta)  # the same for every channel
            cost = np.array([_misfit(model, disc, log_measured[:, c], in_range[:, c], log_disc[c])
                             for c in range(CHANNELS)])
            better = cost < best
            best[better] = cost[better]
            start[better] = (log_a, log_s)
    return start


def _fit_channel(footprint, log_measured, in_range, start, eta, log_disc) -> np.ndarray:
    """Local optimum (log sigma_a, log sigma_s') of one channel's log misfit from ``start``."""
    lower, upper = _log_bounds()
    best = {"x": np.clip(start, lower, upper), "f": math.inf}

    def objective(x, grad):
        value = _log_misfit(footprint, log_measured, in_range, x, eta, log_disc)
        if value < best["f"]:
            best["x"], best["f"] = np.array(x), value
        return value

    optimiser = nlopt.opt(nlopt.LN_BOBYQA, 2)
    optimiser.set_lower_bounds(lower)
    optimiser.set_upper_bounds(upper)
    optimiser.set_min_objective(objective)
    optimiser.set_initial_step(0.1)
    optimiser.set_xtol_abs(1e-8)
    optimiser.set_ftol_rel(1e-14)
    optimiser.set_maxeval(4000)
    try:
        optimiser.optimize(best["x"])
    except nlopt.RoundoffLimited:
        pass  # the best point seen so far is as good as round-off allows
    return best["x"]


def _signal_limit_mm(measured: RadialProfile, second_moment: RadialProfile, counts, noise_floor) -> np.ndarray:
    """Per channel [3], the outer radius (mm) of the annuli that stand above the noise.

    The signal-to-noise ratio of an annulus is its mean over its standard
    error (the scatter of its pixels over the square root of their number).
    Near the spot that scatter is mostly the profile's slope across the
    annulus, not noise, so the count starts at the annulus of highest ratio
    (among those of at least ``_MIN_NOISE_PIXELS`` pixels) and the limit is
    the last annulus before the first one outward from it below ``noise_floor``.
    """
    variance = np.maximum(second_moment.values - measured.values**2, 0.0)
    standard_error = np.sqrt(variance / counts[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(standard_error > 0, measured.values / standard_error, np.inf)
    ratio[counts < _MIN_NOISE_PIXELS] = np.nan
    limit = np.empty(CHANNELS)
    for c in range(CHANNELS):
        best = int(np.nanargmax(np.where(np.isinf(ratio[:, c]), np.finfo(float).max, ratio[:, c])))
        lost = np.flatnonzero(ratio[best:, c] < noise_floor)
        limit[c] = measured.r[best + lost[0] - 1] if lost.size else measured.r[-1]
    return limit


def _warn_undetermined_absorption(path, sigma_a, sigma_s_prime, r_high) -> None:
    """Warn where the absorption length 1/sigma_tr is over three times the fitted field (mm)."""
    sigma_tr = np.sqrt(3.0 * sigma_a * (sigma_a + sigma_s_prime))
    for c in np.flatnonzero(sigma_tr * r_high < 1.0 / 3.0):
        LOG.warning("%s: channel %s: fitted sigma_a = %.3g mm^-1 gives an absorption length of %.3g mm, over three "
                    "times the fitted field (%.3g mm): the measurement does not determine it", path,
                    CHANNEL_NAMES[c], sigma_a[c], 1.0 / max(sigma_tr[c], 1e-300), r_high[c])


def _warn_at_bounds(path, sigma_a, sigma_s_prime) -> None:
    for values, field, bounds in ((sigma_a, "sigma_a", SIGMA_A_BOUNDS),
                                  (sigma_s_prime, "sigma_s_prime", SIGMA_S_PRIME_BOUNDS)):
        for c, value in enumerate(values):
            if not bounds[0] * 1.001 < value < bounds[1] / 1.001:
                LOG.warning("%s: channel %s: fitted %s = %.3g mm^-1 is at its bound %s: the measurement does not "
                            "determine it", path, CHANNEL_NAMES[c], field, value, bounds)


def _annuli(measurement: SpotMeasurement):
    """R = image / power (mm^-2 per unit power entering), the spot centre (px) and one-pixel annulus edges (mm)."""
    reflectance = measurement.image / measurement.power
    centre = measurement.spot_centre()
    n_bins = int(math.floor(full_circle_radius_px(reflectance.shape, centre)))
    return reflectance, centre, measurement.pitch_mm * np.arange(n_bins + 1)


def measured_profile(measurement: SpotMeasurement) -> RadialProfile:
    """The azimuthally averaged R(r) of a spot measurement, out to the largest full circle in the image."""
    reflectance, centre, edges = _annuli(measurement)
    return radial_average(reflectance, measurement.pitch_mm, centre, edges)


def calibrate(measurement: SpotMeasurement, r_min_mfp: float = _DEFAULTS["r_min_mfp"],
              r_max_mm: float | None = _DEFAULTS["r_max_mm"], noise_floor: float = _DEFAULTS["noise_floor"]
              ) -> CalibrationResult:
    """Fit sigma_a and sigma_s' per channel of the block's profile to a spot measurement (module docstring).

    r_min_mfp: the fit starts this many transport mean free paths from the
    spot; r_max_mm: optional outer limit of the fit (mm); noise_floor: an
    annulus is signal while its mean is above this many standard errors.
    Raises :class:`InputError` naming the file when a channel's fit range has
    fewer than ``MIN_FIT_SAMPLES`` annuli.
    """
    CalibrationSettings(r_min_mfp, r_max_mm, noise_floor)
    pitch = measurement.pitch_mm
    reflectance, centre, edges = _annuli(measurement)
    measured = radial_average(reflectance, pitch, centre, edges)
    second_moment = radial_average(reflectance**2, pitch, centre, edges)
    footprint = _pixel_footprint(reflectance.shape, centre, pitch, edges)
    if not np.allclose(footprint.r, measured.r):
        raise RuntimeError("the footprint's annuli differ from radial_average's")

    r_high = _signal_limit_mm(measured, second_moment, footprint.counts, noise_floor)
    if r_max_mm is not None:
        r_high = np.minimum(r_high, r_max_mm)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_measured = np.log(measured.values)
    log_disc = np.log(np.sum(measured.values * footprint.counts[:, None], axis=0))
    r_floor = MIN_FIT_RADIUS_PX * pitch
    r_low = np.full(CHANNELS, r_floor)
    x = None
    for _ in range(_MAX_RANGE_ITERATIONS):
        in_range = (measured.r[:, None] >= r_low) & (measured.r[:, None] <= r_high)
        for c in range(CHANNELS):
            if in_range[:, c].sum() < MIN_FIT_SAMPLES:
                raise InputError(
                    f"{measurement.path}: channel {CHANNEL_NAMES[c]}: only {int(in_range[:, c].sum())} radial "
                    f"samples between {r_low[c]:.3g} mm and {r_high[c]:.3g} mm (from {r_min_mfp:g} mean free "
                    f"paths to where the signal meets the noise): expected at least {MIN_FIT_SAMPLES}; use a "
                    "finer pitch, a larger field of view or a longer exposure"
                )
        start = _grid_start(footprint, log_measured, in_range, measurement.eta, log_disc) if x is None else x
        x = np.array([_fit_channel(footprint, log_measured[:, c], in_range[:, c], start[c], measurement.eta, log_disc[c])
                      for c in range(CHANNELS)])
        sigma_a, sigma_s_prime = np.exp(x[:, 0]), np.exp(x[:, 1])
        new_low = np.maximum(r_min_mfp / (sigma_a + sigma_s_prime), r_floor)
        new_range = (measured.r[:, None] >= new_low) & (measured.r[:, None] <= r_high)
        r_low = new_low
        if np.array_equal(new_range, in_range):
            break

    _warn_at_bounds(measurement.path, sigma_a, sigma_s_prime)
    _warn_undetermined_absorption(measurement.path, sigma_a, sigma_s_prime, r_high)
    fitted = np.stack([_model(footprint, sigma_a[c], sigma_s_prime[c], measurement.eta)[0] for c in range(CHANNELS)],
                      axis=1)
    residual = np.array([
        math.sqrt(np.mean((log_measured[in_range[:, c], c] - np.log(fitted[in_range[:, c], c])) ** 2))
        for c in range(CHANNELS)
    ])
    fit_range = np.array([[measured.r[in_range[:, c]].min(), measured.r[in_range[:, c]].max()]
                          for c in range(CHANNELS)])
    material = Material(name=measurement.name, sigma_a=sigma_a, sigma_s_prime=sigma_s_prime, eta=measurement.eta,
                        source=f"measured {measurement.path}")
    return CalibrationResult(material=material, measured=measured, fitted=RadialProfile(measured.r, fitted),
                             fit_range_mm=fit_range, relative_residual=residual, source_path=measurement.path)


@dataclass(frozen=True)
class CalibrationSettings:
    """The config's ``calibration`` section: the fit range (module docstring, step 4); checked by the schema."""

    r_min_mfp: float = _DEFAULTS["r_min_mfp"]
    r_max_mm: float | None = _DEFAULTS["r_max_mm"]
    noise_floor: float = _DEFAULTS["noise_floor"]

    def __post_init__(self):
        config.with_defaults("calibration", asdict(self))

    @classmethod
    def from_config(cls, section: dict) -> "CalibrationSettings":
        return cls(**config.with_defaults("calibration", section))


@dataclass(frozen=True)
class MaterialEntry:
    """One basis material of the config: measured (``measurement``, a spot EXR) or given (sigma_a, sigma_s_prime)."""

    name: str
    measurement: str | None = None
    sigma_a: tuple | None = None
    sigma_s_prime: tuple | None = None
    eta: float | None = None


@dataclass(frozen=True)
class BasisMaterials:
    """The config's ``materials`` section: the basis materials in order, each measured or given."""

    entries: tuple[MaterialEntry, ...]

    @classmethod
    def from_config(cls, section: list) -> "BasisMaterials":
        """The materials of a ``materials`` section; ConfigError names every entry that cannot be made."""
        section = config.with_defaults("materials", section)
        problems, seen = [], {}
        for index, entry in enumerate(section):
            where = f"materials[{index}] ({entry['name']!r})"
            given = [key for key in ("sigma_a", "sigma_s_prime", "eta") if entry[key] is not None]
            if entry["name"] in seen:
                problems.append(f"materials[{index}].name: duplicate name {entry['name']!r} (also "
                                f"materials[{seen[entry['name']]}]); names must be unique")
            seen.setdefault(entry["name"], index)
            if entry["measurement"] is not None and given:
                problems.append(f"{where}: {given} given beside 'measurement': give either measurement or sigma_a "
                                "and sigma_s_prime, not both")
            elif entry["measurement"] is not None:
                continue
            elif entry["sigma_a"] is None or entry["sigma_s_prime"] is None:
                missing = [key for key in ("sigma_a", "sigma_s_prime") if entry[key] is None]
                problems.append(f"{where}: give a measurement, or both sigma_a and sigma_s_prime (three values each, "
                                f"mm^-1); missing {' and '.join(missing)}")
            else:
                try:
                    Material(entry["name"], entry["sigma_a"], entry["sigma_s_prime"], entry["eta"] or 1.0)
                except ValueError as error:
                    problems.append(f"materials[{index}]: {error}")
        problems += config.missing_files(section, "materials")
        if problems:
            raise config.ConfigError(problems)
        return cls(tuple(MaterialEntry(**{key: (tuple(value) if isinstance(value, list) else value)
                                          for key, value in entry.items()}) for entry in section))

    @property
    def names(self) -> list[str]:
        return [entry.name for entry in self.entries]


def calibrate_materials(materials: BasisMaterials, settings: CalibrationSettings, eta: float
                        ) -> tuple[list[Material], list[CalibrationResult]]:
    """The basis materials, in order: measured ones calibrated from their spot EXR (eta from the file), given
    ones as given (eta: their own, else ``eta``, the config's). Returns them and the calibration results of the
    measured ones."""
    found, results = [], []
    for index, entry in enumerate(materials.entries):
        if entry.measurement is None:
            found.append(Material(entry.name, entry.sigma_a, entry.sigma_s_prime, entry.eta or eta, "config"))
            continue
        result = calibrate(read_spot_measurement(entry.measurement), settings.r_min_mfp, settings.r_max_mm,
                           settings.noise_floor)
        result = replace(result, material=replace(result.material, name=entry.name))
        if result.material.eta != eta:
            LOG.warning("materials[%d] (%r): %s was measured with eta = %g, the other basis materials use %g", index,
                        entry.name, entry.measurement, result.material.eta, eta)
        results.append(result)
        found.append(result.material)
    return found, results
