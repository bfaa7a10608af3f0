"""The Monte Carlo reference (sssfab.montecarlo, pmcxcl on PoCL): physics and bookkeeping checks.

Small photon counts: each test takes seconds on 2 CPU cores. Tolerances are a few standard
errors of the Monte Carlo estimate, which the wrapper reports.
"""

import numpy as np
import pytest
from sssfab import montecarlo

pytestmark = pytest.mark.slow  # Monte Carlo photon transport

EDGES = np.array([0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0])


def dipole_total(sigma_a, sigma_s_prime, eta):
    """Jensen et al. (2001) total diffuse reflectance of the dipole, written out here on purpose."""
    sigma_a, sigma_s_prime = np.asarray(sigma_a, float), np.asarray(sigma_s_prime, float)
    albedo = sigma_s_prime / (sigma_a + sigma_s_prime)
    f_dr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    a = (1.0 + f_dr) / (1.0 - f_dr)
    root = np.sqrt(3.0 * (1.0 - albedo))
    return 0.5 * albedo * (1.0 + np.exp(-4.0 / 3.0 * a * root)) * np.exp(-root)


def run(sigma_a, sigma_s, thickness, n_photons=20_000, seed=1, **kwargs):
    return montecarlo.simulate_layered_reflectance(np.atleast_2d(sigma_a), np.atleast_2d(sigma_s), thickness, EDGES,
                                                 eta=1.5, n_photons=n_photons, seed=seed, return_details=True,
                                                 **kwargs)


def test_no_absorption_thin_slab_conserves_energy():
    # Three channels, three scattering strengths; nothing absorbs, so every photon leaves
    # through the top or into the black backing.
    profile, r_total, details = run([0.0, 0.0, 0.0], [0.5, 2.0, 8.0], [1.0], energy_check=True)
    total = r_total + details["T_total"]
    error = np.hypot(details["R_total_stderr"], details["T_total_stderr"])
    assert np.all(np.abs(total - 1.0) <= 3.0 * error + 1e-6), (r_total, details["T_total"])
    assert np.all(np.abs(details["absorbed"]) < 1e-6)
    # More scattering sends more light back up.
    assert r_total[0] < r_total[1] < r_total[2]
    # The binned profile plus what falls outside the bins is the total.
    area = np.pi * np.diff(EDGES**2)
    np.testing.assert_allclose((profile * area[:, None]).sum(axis=0) + details["R_outside"], r_total, rtol=1e-12)


def test_absorbing_stack_energy_balance():
    # R + T + absorbed (MCX's deposited-energy field, tallied independently of the exits) = 1.
    sigma_a = [[0.02, 0.05, 0.2], [0.005, 0.01, 0.02]]
    sigma_s = [[2.0, 1.5, 1.0], [0.8, 0.9, 1.0]]
    _, r_total, details = run(sigma_a, sigma_s, [1.5, 3.0], n_photons=10_000, energy_check=True)
    balance = r_total + details["T_total"] + details["absorbed"]
    np.testing.assert_allclose(balance, 1.0, atol=1e-5)
    assert np.all(np.abs(details["lost"]) < 1e-5)


def test_non_scattering_slab_is_beer_lambert():
    # No scattering: the beam crosses the slab straight into the backing, no light comes back.
    sigma_a = np.array([0.0, 0.1, 1.0])
    _, r_total, details = run(sigma_a, [0.0, 0.0, 0.0], [2.0], n_photons=2_000)
    np.testing.assert_array_equal(r_total, 0.0)
    np.testing.assert_allclose(details["T_total"], np.exp(-sigma_a * 2.0), rtol=1e-5)


def test_fixed_seed_is_deterministic():
    a = run([0.01, 0.02, 0.04], [1.0, 1.5, 2.0], [2.0], n_photons=5_000, seed=11)
    b = run([0.01, 0.02, 0.04], [1.0, 1.5, 2.0], [2.0], n_photons=5_000, seed=11)
    c = run([0.01, 0.02, 0.04], [1.0, 1.5, 2.0], [2.0], n_photons=5_000, seed=12)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_more_absorption_lowers_reflectance():
    # Same scattering in every channel, absorption growing from R to B.
    profile, r_total, details = run([0.005, 0.05, 0.5], [1.0, 1.0, 1.0], [10.0], n_photons=20_000)
    margin = 3.0 * np.hypot(details["R_total_stderr"][:-1], details["R_total_stderr"][1:])
    assert np.all(r_total[:-1] - r_total[1:] > margin)
    # Far from the beam the difference is largest.
    far = EDGES[:-1] >= 2.0
    assert np.all(profile[far, 0] > profile[far, 1]) and np.all(profile[far, 1] > profile[far, 2])


def test_thick_block_matches_dipole_total_reflectance():
    # High-albedo materials in a 64 mm deep block (semi-infinite for them): MC total diffuse
    # reflectance within 4 % of the dipole's (measured here: +0.2 %, +1.0 %, +1.1 %).
    sigma_a = np.array([0.01, 0.01, 0.01])
    sigma_s = np.array([1.0, 2.0, 3.0])
    _, r_total, details = run(sigma_a, sigma_s, [64.0], n_photons=20_000)
    dipole = dipole_total(sigma_a, sigma_s, 1.5)
    np.testing.assert_allclose(r_total, dipole, rtol=0.04)
    assert np.all(details["T_total"] < 1e-3)


def test_spot_image_is_centred_and_holds_the_total_reflectance():
    sigma_a, sigma_s = np.array([0.05, 0.1, 0.2]), np.array([3.0, 3.0, 3.0])
    size, pitch = 48, 0.5  # 24 mm field: over 15 / sigma_tr in every channel
    image = montecarlo.simulate_spot_image(sigma_a, sigma_s, 1.5, pitch, size, n_photons=10_000, seed=3)
    assert image.shape == (size, size, 3) and np.all(image >= 0)
    _, r_total, details = montecarlo.simulate_layered_reflectance(sigma_a[None], sigma_s[None], [64.0], [0.0, 12.0],
                                                                n_photons=10_000, seed=4, return_details=True)
    captured = image.sum(axis=(0, 1)) * pitch**2
    np.testing.assert_allclose(captured, r_total, atol=4.0 * np.sqrt(2.0) * details["R_total_stderr"].max())
    ys, xs = np.indices((size, size))
    for c in range(3):
        weights = image[..., c] / image[..., c].sum()
        centre = ((weights * xs).sum(), (weights * ys).sum())
        np.testing.assert_allclose(centre, ((size - 1) / 2, (size - 1) / 2), atol=0.1)
    # The four central pixels (around the spot) are the brightest.
    middle = image[size // 2 - 1:size // 2 + 1, size // 2 - 1:size // 2 + 1, 0]
    assert middle.min() >= image[..., 0].max() * 0.5


@pytest.mark.parametrize("kwargs, message", [
    (dict(sigma_a=[[0.01, 0.01]], sigma_s_prime=[[1.0, 1.0, 1.0]], thickness=[1.0]), "sigma_a"),
    (dict(sigma_a=[[0.01, 0.01, -1.0]], sigma_s_prime=[[1.0, 1.0, 1.0]], thickness=[1.0]), "non-negative"),
    (dict(sigma_a=[[0.01] * 3], sigma_s_prime=[[1.0] * 3], thickness=[0.0]), "thickness"),
    (dict(sigma_a=[[0.01] * 3], sigma_s_prime=[[1.0] * 3], thickness=[1.0], voxel_mm=0.3), "voxel_mm"),
    (dict(sigma_a=[[0.01] * 3], sigma_s_prime=[[1.0] * 3], thickness=[1.0], r_edges=[0.0, 2.0, 1.0]), "r_edges"),
    (dict(sigma_a=[[0.01] * 3], sigma_s_prime=[[1.0] * 3], thickness=[1.0], eta=0.9), "eta"),
    (dict(sigma_a=[[0.01] * 3], sigma_s_prime=[[1.0] * 3], thickness=[1.0], seed=-1), "seed"),
])
def test_invalid_inputs_are_rejected(kwargs, message):
    kwargs = {"r_edges": EDGES, "n_photons": 100, **kwargs}
    with pytest.raises(ValueError, match=message):
        montecarlo.simulate_layered_reflectance(**kwargs)
