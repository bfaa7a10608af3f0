"""The spot profile of a semi-infinite block by photon beam diffusion: the model the calibration fits.

A normally incident pencil beam enters a semi-infinite block (air above,
refractive index eta) of reduced coefficients sigma_a, sigma_s' (mm^-1),
sigma_t' = sigma_a + sigma_s', reduced albedo alpha' = sigma_s' / sigma_t'.
The classical dipole (:func:`sssfab.optics.dipole_profile`) puts all of the
beam's scattering at one depth, 1 / sigma_t'. Photon beam diffusion (Habel,
Christensen and Jarosz 2013) keeps the beam: its first interactions lie at
density sigma_t' e^{-sigma_t' t} along it, and each is an isotropic point
source of strength alpha' at depth t (the similarity of reduced scattering).
Each source is treated in the diffusion approximation with

* Grosjean's diffusion coefficient D = (2 sigma_a + sigma_s') / (3 sigma_t'^2),
  which makes the decay sigma_tr = sqrt(sigma_a / D) nearer that of radiative
  transfer in absorbing media than 1 / (3 sigma_t') does;
* the extrapolated boundary phi = 0 at z_b = 2 A D above the face, A = (1 + 3 C_2) / (1 - 2 C_1) from the
  Fresnel moments C_n (:func:`sssfab.optics.fresnel_moments`), so a
  negative image at height t + 2 z_b: with d_r = sqrt(r^2 + t^2) and
  d_v = sqrt(r^2 + (t + 2 z_b)^2),

      phi(r) = (e^{-sigma_tr d_r} / d_r - e^{-sigma_tr d_v} / d_v) / (4 pi D),
      E(r)   = (t (1 + sigma_tr d_r) e^{-sigma_tr d_r} / d_r^3
                + (t + 2 z_b) (1 + sigma_tr d_v) e^{-sigma_tr d_v} / d_v^3) / (4 pi)

  the fluence and the outward flux at the face;
* the exitance of the P1 radiance (phi + 3 E . w) / (4 pi) through the face,
  each direction times its Fresnel transmission 1 - F(mu):
  2 pi int_0^1 (1 - F(mu)) L(mu) mu dmu = C_phi phi + C_E E with
  C_phi = (1 - 2 C_1) / 4 and C_E = (1 - 3 C_2) / 2 (d'Eon's better dipole).

So R_PBD(r) = alpha' int_0^inf sigma_t' e^{-sigma_t' t} (C_phi phi + C_E E) dt.

Its total in closed form. Over the plane, int e^{-s d} / d dA = 2 pi e^{-s z} / s
and int z (1 + s d) e^{-s d} / d^3 dA = 2 pi e^{-s z} (d = sqrt(r^2 + z^2)),
so a source at depth t gives the fluence (e^{-sigma_tr t} - e^{-sigma_tr (t + 2 z_b)}) / (2 D sigma_tr)
and the flux (e^{-sigma_tr t} + e^{-sigma_tr (t + 2 z_b)}) / 2; against the
beam's density, int sigma_t' e^{-sigma_t' t} e^{-sigma_tr t} dt = sigma_t' / (sigma_t' + sigma_tr), so

    T_PBD = alpha' sigma_t' / (sigma_t' + sigma_tr)
            [C_phi (1 - e^{-2 sigma_tr z_b}) / (2 D sigma_tr) + C_E (1 + e^{-2 sigma_tr z_b}) / 2].

As in :func:`sssfab.optics.semi_infinite_profile`, the profile is scaled to
the total of radiative transfer (:func:`sssfab.transport.semi_infinite_total`):
R(r) = R_PBD(r) T_RT / T_PBD, the beam diffusion's shape with the exact total.

Why this and not the dipole. On Monte Carlo spot profiles of two of the
shipped samples' materials (red and white, reduced albedo 0.95 to 0.997,
10^6 photons per channel, pmcxcl) the dipole's log-profile, its mean removed,
is off by up to 0.7 between one and three mean free paths; the beam
diffusion's stays within about 0.05 of a constant from 0.5 to 20 mean free
paths, and the fitted coefficients follow (``config/samples/measurements/README.md``).

Evaluation. In units of the mean free path (rho = sigma_t' r, x = sigma_t' t)
R(r) = sigma_t'^2 f(rho; alpha'), so f is tabulated once per eta
(:func:`_table`) on a grid of log(1 - alpha') and log rho, as
log(f / alpha') + kappa rho with kappa = sigma_tr / sigma_t' (the exponential decay
removed, what remains is smooth in log rho), by the trapezoid rule in log x
(the integrand is smooth there at every rho), and interpolated by a bicubic
spline: within about 1e-4 of the quadrature (tests/test_beam_diffusion.py).
Near the beam R ~ 1 / r, so r = 0 is not a point of the profile.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import scipy.interpolate

from . import optics, transport

#: Table of f: log(1 - alpha') from 1e-7 to 0.999 (alpha' from 1 - 1e-7 down to 1e-3), rho from 1e-6 to 1e4.
TABLE_ONE_MINUS_ALBEDO = (1e-7, 0.999)
TABLE_RHO = (1e-6, 1e4)
_ALBEDO_PER_DECADE = 12
_RHO_PER_DECADE = 16
_X_PER_DECADE = 12
_X_RANGE = (1e-9, 80.0)


def _reduced(one_minus_albedo: np.ndarray, eta: float):
    """kappa = sigma_tr / sigma_t', D sigma_t', z_b sigma_t' (Grosjean's D, the Fresnel moments' A)."""
    albedo = 1.0 - one_minus_albedo
    diffusion = (2.0 - albedo) / 3.0
    kappa = np.sqrt(one_minus_albedo / diffusion)
    return kappa, diffusion, 2.0 * optics.boundary_coefficient(eta) * diffusion


def unscaled_profile(rho, one_minus_albedo, eta: float) -> np.ndarray:
    """f(rho) e^{kappa rho} of R_PBD = sigma_t'^2 f, by quadrature in log x: [n_rho, n_albedo].

    rho: [n_rho] > 0 (mean free paths); one_minus_albedo: [n_albedo] in (0, 1].
    """
    rho = np.asarray(rho, dtype=float)[:, None]
    one_minus = np.asarray(one_minus_albedo, dtype=float)[None, :]
    kappa, diffusion, z_b = _reduced(one_minus, eta)
    c_1, c_2 = optics.fresnel_moments(eta)
    c_phi, c_e = (1.0 - 2.0 * c_1) / 4.0, (1.0 - 3.0 * c_2) / 2.0
    log_x = np.linspace(math.log(_X_RANGE[0]), math.log(_X_RANGE[1]),
                        int(_X_PER_DECADE * math.log10(_X_RANGE[1] / _X_RANGE[0])) + 1)
    step = log_x[1] - log_x[0]
    out = np.zeros(np.broadcast_shapes(rho.shape, one_minus.shape))
    for i, x in enumerate(np.exp(log_x)):
        weight = (0.5 if i in (0, len(log_x) - 1) else 1.0) * step * x * math.exp(-x)
        z_v = x + 2.0 * z_b
        d_r, d_v = np.sqrt(rho**2 + x**2), np.sqrt(rho**2 + z_v**2)
        decay_r, decay_v = np.exp(-kappa * (d_r - rho)), np.exp(-kappa * (d_v - rho))
        fluence = (decay_r / d_r - decay_v / d_v) / (4.0 * np.pi * diffusion)
        flux = (x * (1.0 + kappa * d_r) * decay_r / d_r**3 + z_v * (1.0 + kappa * d_v) * decay_v / d_v**3) / (4.0 * np.pi)
        out += weight * (c_phi * fluence + c_e * flux)
    return (1.0 - one_minus) * out


def unscaled_total(one_minus_albedo, eta: float) -> np.ndarray:
    """T_PBD, the plane integral of R_PBD in closed form (module docstring), for each 1 - alpha' (any shape)."""
    one_minus = np.asarray(one_minus_albedo, dtype=float)
    kappa, diffusion, z_b = _reduced(one_minus, eta)
    c_1, c_2 = optics.fresnel_moments(eta)
    image = np.exp(-2.0 * kappa * z_b)
    with np.errstate(invalid="ignore", divide="ignore"):
        fluence = np.where(kappa > 0, -np.expm1(-2.0 * kappa * z_b) / (2.0 * diffusion * kappa), z_b / diffusion)
    return (1.0 - one_minus) / (1.0 + kappa) * ((1.0 - 2.0 * c_1) / 4.0 * fluence + (1.0 - 3.0 * c_2) / 4.0 * (1.0 + image))


@lru_cache(maxsize=8)
def _table(eta: float) -> scipy.interpolate.RectBivariateSpline:
    """log(f e^{kappa rho} / alpha') of the scaled profile over (log(1 - alpha'), log rho), a bicubic spline
    (f / alpha' stays finite as alpha' -> 0, at the grid's end log(1 - alpha') -> 0)."""
    lo, hi = (math.log10(v) for v in TABLE_ONE_MINUS_ALBEDO)
    one_minus = np.logspace(lo, hi, int(round((hi - lo) * _ALBEDO_PER_DECADE)) + 1)
    lo, hi = (math.log10(v) for v in TABLE_RHO)
    rho = np.logspace(lo, hi, int(round((hi - lo) * _RHO_PER_DECADE)) + 1)
    level = transport.semi_infinite_total(1.0 - one_minus, eta) / unscaled_total(one_minus, eta)
    values = np.log(unscaled_profile(rho, one_minus, eta) * (level / (1.0 - one_minus))[None, :])
    return scipy.interpolate.RectBivariateSpline(np.log(one_minus), np.log(rho), values.T)


def beam_diffusion_profile(sigma_a, sigma_s_prime, r, eta: float = 1.5) -> np.ndarray:
    """R(r) [n_r, ..., 3] (mm^-2 per unit power entering) of a semi-infinite block by photon beam diffusion,
    its total that of radiative transfer (module docstring).

    sigma_a, sigma_s_prime: [..., 3] mm^-1 (elementwise; reduced albedo within 1e-3 and 1 - 1e-7, clamped
    to those beyond); r: [n_r] mm, > 0 (R ~ 1 / r at the beam; radii are clamped to 1e-6 mean free paths).
    """
    sigma_a, sigma_s_prime = np.asarray(sigma_a, dtype=float), np.asarray(sigma_s_prime, dtype=float)
    if np.any(sigma_a < 0) or np.any(sigma_s_prime <= 0):
        raise ValueError("sigma_a must be non-negative and sigma_s_prime positive (mm^-1)")
    sigma_t = sigma_a + sigma_s_prime
    one_minus = np.clip(sigma_a / sigma_t, *TABLE_ONE_MINUS_ALBEDO)
    kappa, _, _ = _reduced(one_minus, eta)
    r = np.asarray(r, dtype=float)
    rho = np.clip(r.reshape(r.shape + (1,) * sigma_t.ndim) * sigma_t, TABLE_RHO[0], TABLE_RHO[1])
    log_one_minus = np.broadcast_to(np.log(one_minus), rho.shape)
    values = _table(float(eta)).ev(log_one_minus.ravel(), np.log(rho).ravel()).reshape(rho.shape)
    return sigma_s_prime * sigma_t * np.exp(values - kappa * rho)
