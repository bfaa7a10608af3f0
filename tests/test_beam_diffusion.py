"""Photon beam diffusion, the calibration's model: its closed-form total, its table, its exact total.

Its agreement with Monte Carlo is tested through the calibration of the shipped Monte Carlo
samples (tests/test_calibration.py::test_recovers_monte_carlo_samples)."""

import numpy as np
import pytest
from sssfab import beam_diffusion, transport
from sssfab.beam_diffusion import beam_diffusion_profile

RNG_SEED = 2026


def plane_integral(values, rho):
    """int f 2 pi rho d rho by the trapezoid rule in log rho; values [n_rho, ...] on log-spaced rho."""
    return np.trapezoid(values * 2.0 * np.pi * (rho**2)[:, None], np.log(rho), axis=0)


@pytest.mark.parametrize("eta", [1.0, 1.33, 1.5])
def test_closed_form_total_is_the_plane_integral(eta):
    """T_PBD of the module docstring against the plane integral of the quadrature's profile, reduced albedo
    1e-3 to 1 - 1e-6 (drawn at random)."""
    one_minus = np.sort(10.0 ** np.random.default_rng(RNG_SEED).uniform(-6.0, -0.001, 12))
    rho = np.geomspace(1e-7, 3e4, 8000)
    kappa = beam_diffusion._reduced(one_minus, eta)[0]
    profile = beam_diffusion.unscaled_profile(rho, one_minus, eta) * np.exp(-kappa[None, :] * rho[:, None])
    np.testing.assert_allclose(plane_integral(profile, rho), beam_diffusion.unscaled_total(one_minus, eta), rtol=2e-5)


def test_quadrature_converged(monkeypatch):
    """The trapezoid rule in log x at its resolution against four times as many points: within 1e-7."""
    rng = np.random.default_rng(RNG_SEED)
    one_minus, rho = 10.0 ** rng.uniform(-7.0, -0.001, 200), 10.0 ** rng.uniform(-6.0, 4.0, 200)
    coarse = np.diag(beam_diffusion.unscaled_profile(rho, one_minus, 1.5))
    monkeypatch.setattr(beam_diffusion, "_X_PER_DECADE", 4 * beam_diffusion._X_PER_DECADE)
    fine = np.diag(beam_diffusion.unscaled_profile(rho, one_minus, 1.5))
    np.testing.assert_allclose(coarse, fine, rtol=1e-7)


def test_table_matches_quadrature():
    """The bicubic table against the quadrature at random points over its whole range: within 1e-4
    (measured 3e-5)."""
    rng = np.random.default_rng(RNG_SEED)
    one_minus, rho = 10.0 ** rng.uniform(-7.0, -0.001, 400), 10.0 ** rng.uniform(-6.0, 4.0, 400)
    sigma_t = 10.0 ** rng.uniform(-1.0, 1.5, 400)
    sigma_a = one_minus * sigma_t
    level = transport.semi_infinite_total(1.0 - one_minus, 1.5) / beam_diffusion.unscaled_total(one_minus, 1.5)
    kappa = beam_diffusion._reduced(one_minus, 1.5)[0]
    direct = (np.diag(beam_diffusion.unscaled_profile(rho, one_minus, 1.5)) * np.exp(-kappa * rho) * level
              * sigma_t**2)
    tabled = np.array([beam_diffusion_profile(sigma_a[i], sigma_t[i] - sigma_a[i], [rho[i] / sigma_t[i]])[0]
                       for i in range(rho.size)])
    np.testing.assert_allclose(tabled, direct, rtol=1e-4)


def test_total_is_radiative_transfer():
    """The plane integral of the profile equals the semi-infinite total of adding-doubling, for random
    materials over the calibration's range (reduced albedo 0.8 to 0.9999)."""
    rng = np.random.default_rng(RNG_SEED)
    sigma_s = rng.uniform(0.3, 10.0, (4, 3))
    sigma_a = sigma_s * 10.0 ** rng.uniform(-4.0, -0.6, (4, 3))
    r = np.geomspace(1e-6, 2e4, 6000)
    profile = beam_diffusion_profile(sigma_a, sigma_s, r)
    integral = np.trapezoid(profile * (2.0 * np.pi * r**2)[:, None, None], np.log(r), axis=0)
    np.testing.assert_allclose(integral, transport.semi_infinite_total(sigma_s / (sigma_a + sigma_s)), rtol=1e-3)


def test_far_field_decays_at_grosjean_rate():
    """Far from the beam the profile falls as exp(-sigma_tr r) / r^p: the log slope tends to -sigma_tr with
    Grosjean's sigma_tr = sqrt(sigma_a / D), D = (2 sigma_a + sigma_s') / (3 sigma_t'^2)."""
    sigma_a, sigma_s = np.array([0.01, 0.05, 0.2]), np.array([2.0, 1.5, 1.0])
    sigma_t = sigma_a + sigma_s
    sigma_tr = np.sqrt(sigma_a * 3.0 * sigma_t**2 / (2.0 * sigma_a + sigma_s))
    r = 60.0 / sigma_tr
    slope = np.log(beam_diffusion_profile(sigma_a, sigma_s, r * 1.001) / beam_diffusion_profile(sigma_a, sigma_s, r))
    slope = np.diag(slope) / (0.001 * r)
    np.testing.assert_allclose(slope, -sigma_tr * (1.0 + 2.0 / 60.0), rtol=0.02)


def test_bad_coefficients():
    with pytest.raises(ValueError, match="sigma_a must be non-negative"):
        beam_diffusion_profile([-0.1, 0.1, 0.1], [1.0, 1.0, 1.0], [1.0])
    with pytest.raises(ValueError, match="sigma_s_prime positive"):
        beam_diffusion_profile([0.1, 0.1, 0.1], [1.0, 0.0, 1.0], [1.0])
