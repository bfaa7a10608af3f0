"""Adding-doubling radiative transfer: against Chandrasekhar's H-function, conservation, exact
splitting, quadrature convergence and the Monte Carlo stacks of tests/data."""

from pathlib import Path

import numpy as np
import pytest
from sssfab import transport

DATA = Path(__file__).parent / "data" / "mc_layered_stacks.npz"


def one_layer(sigma_a, sigma_s_prime, thickness):
    return (np.array([[sigma_a] * 3]), np.array([[sigma_s_prime] * 3]), np.array([thickness]))


def chandrasekhar_h_at_one(albedo, n=400):
    """H(1) of isotropic scattering by iterating H(mu) = 1 / (1 - albedo/2 mu int_0^1 H(mu')/(mu + mu') dmu')."""
    x, w = np.polynomial.legendre.leggauss(n)
    mu, w = (x + 1) / 2, w / 2
    h = np.ones(n)
    for _ in range(5000):
        new = 1.0 / (1.0 - albedo / 2 * mu * (w * h / (mu[:, None] + mu[None, :])).sum(axis=1))
        if np.abs(new - h).max() < 1e-14:
            break
        h = new
    return 1.0 / (1.0 - albedo / 2 * (w * h / (1.0 + mu)).sum())


@pytest.mark.parametrize("albedo", [0.5, 0.9, 0.99, 0.999])
def test_index_matched_half_space_equals_h_function(albedo):
    """eta = 1, normal incidence: R = 1 - H(1) sqrt(1 - albedo) (Chandrasekhar 1960)."""
    total = transport.total_reflectance(*one_layer(1.0 - albedo, albedo, np.inf), eta=1.0)
    expected = 1.0 - chandrasekhar_h_at_one(albedo) * np.sqrt(1.0 - albedo)
    np.testing.assert_allclose(total, expected, rtol=1e-6)


@pytest.mark.parametrize("eta", [1.0, 1.5])
def test_conservative_half_space_returns_everything(eta):
    total = transport.total_reflectance(*one_layer(0.0, 2.0, np.inf), eta=eta)
    # 1e4 optical depths stand for the half-space; a conservative layer that deep lets 1e-4 (eta 1)
    # to 5e-4 (eta 1.5, light trapped by the face) through
    assert np.all(total > 1.0 - 1e-3) and np.all(total <= 1.0 + 1e-12), total


def test_absorption_lowers_reflectance_and_thickness_raises_it():
    thin = transport.total_reflectance(*one_layer(0.01, 1.0, 1.0))
    thick = transport.total_reflectance(*one_layer(0.01, 1.0, 10.0))
    absorbing = transport.total_reflectance(*one_layer(0.1, 1.0, 10.0))
    assert np.all(thin < thick) and np.all(absorbing < thick) and np.all(thick < 1.0)


def test_splitting_a_slab_changes_nothing():
    """Unlike diffusion adding, transport adding is exact: two layers of one material are one layer."""
    whole = transport.total_reflectance(*one_layer(0.02, 1.5, 3.0))
    sigma_a, sigma_s_prime = np.full((2, 3), 0.02), np.full((2, 3), 1.5)
    split = transport.total_reflectance(sigma_a, sigma_s_prime, np.array([1.1, 1.9]))
    # the first-order start layer (optical depth near 1e-9) leaves O(tau * 1e-9) in each layer
    np.testing.assert_allclose(split, whole, rtol=1e-6)


def test_quadrature_converges():
    stack = one_layer(0.01, 2.0, np.inf)
    coarse = transport.total_reflectance(*stack)
    mu, w = transport.quadrature(1.5, 32)
    original = transport.quadrature
    try:
        transport.quadrature = lambda eta: original(eta, 32)
        fine = transport.total_reflectance(*stack)
    finally:
        transport.quadrature = original
    assert len(mu) == 65 and w[-1] == 0.0 and abs(w.sum() - 1.0) < 1e-12
    np.testing.assert_allclose(coarse, fine, rtol=1e-4)


def test_agrees_with_monte_carlo_stacks():
    """Each stack's total within three Monte Carlo standard errors (0.1 to 0.2 percent)."""
    data = np.load(DATA, allow_pickle=True)
    for name in map(str, data["stacks"]):
        total = transport.total_reflectance(data[f"{name}.sigma_a"], data[f"{name}.sigma_s_prime"],
                                            data[f"{name}.thickness"], float(data[f"{name}.eta"]))
        mc, error = data[f"{name}.R_total"], data[f"{name}.R_total_stderr"]
        assert np.all(np.abs(total - mc) < 3 * error + 1e-4 * mc), (name, total / mc - 1, error / mc)


def test_semi_infinite_table_matches_direct_solution():
    albedo = np.array([0.0, 0.3, 0.9, 0.99, 0.995, 0.9995, 1.0])
    direct = [transport.total_reflectance(*one_layer(1.0 - a, a, np.inf))[0] if a < 1 else 1.0 for a in albedo]
    np.testing.assert_allclose(transport.semi_infinite_total(albedo), direct, rtol=3e-5, atol=1e-12)
    with pytest.raises(ValueError, match="albedo"):
        transport.semi_infinite_total(1.2)


def test_semi_infinite_slope_is_the_tables_derivative():
    albedo = np.array([0.3, 0.9, 0.99, 0.999, 0.99999])
    step = 1e-6 * (1.0 - albedo)
    difference = (transport.semi_infinite_total(albedo + step) - transport.semi_infinite_total(albedo - step)) / (2 * step)
    np.testing.assert_allclose(transport.semi_infinite_slope(albedo), difference, rtol=1e-5)


@pytest.mark.parametrize("air_facing", [False, True])
def test_slab_totals_conserve_energy_and_the_stack_total(air_facing):
    """A conservative slab returns or passes all light, from either side; an absorbing one less. Over a black
    backing an air-facing slab's beam reflectance is the stack total of the one layer."""
    kept = transport.slab_totals(np.zeros(3), np.array([0.5, 2.0, 4.0]), 1.3, air_facing=air_facing)
    np.testing.assert_allclose(kept.r_beam + kept.t_beam + kept.unscattered, 1.0, atol=1e-6)
    np.testing.assert_allclose(kept.r_up + kept.t_up, 1.0, atol=1e-6)
    np.testing.assert_allclose(kept.r_down + kept.t_down, 1.0, atol=1e-6)
    lossy = transport.slab_totals(np.full(3, 0.1), np.array([0.5, 2.0, 4.0]), 1.3, air_facing=air_facing)
    assert np.all(lossy.r_beam + lossy.t_beam + lossy.unscattered < 1.0) and np.all(lossy.r_up + lossy.t_up < 1.0)
    np.testing.assert_allclose(lossy.unscattered, np.exp(-np.array([0.6, 2.1, 4.1]) * 1.3), rtol=1e-6)
    if air_facing:
        stack = transport.total_reflectance(np.full((1, 3), 0.1), np.array([[0.5, 2.0, 4.0]]), np.array([1.3]))
        np.testing.assert_allclose(lossy.r_beam, stack, rtol=1e-9)
    else:  # an inner slab is the same seen from either side
        np.testing.assert_allclose(lossy.r_up, lossy.r_down)
        np.testing.assert_allclose(lossy.t_up, lossy.t_down)


def test_a_thin_inner_slab_scatters_once():
    """Optical depth 1e-3, index-matched: single scattering gives R_beam = T_beam = albedo tau / 2 and, for
    Lambertian light, R_down = albedo tau (the mean path through the slab is 2 d)."""
    slab = transport.slab_totals(np.full(3, 0.1), np.full(3, 0.9), 1e-3)
    np.testing.assert_allclose(slab.r_beam, 0.9e-3 / 2, rtol=2e-3)
    np.testing.assert_allclose(slab.t_beam, 0.9e-3 / 2, rtol=2e-3)
    np.testing.assert_allclose(slab.r_down, 0.9e-3, rtol=1e-2)


def test_a_series_of_slabs_matches_each_slab_alone():
    sigma_a, sigma_s_prime = np.array([[0.01, 0.05, 0.2], [0.004, 0.006, 0.008]]), np.array([[3.0, 1.5, 1.8], [0.9, 1.0, 1.1]])
    air, inner = transport.slab_totals_series(sigma_a, sigma_s_prime, 0.1, 60)
    for steps in (1, 7, 60):
        for series, air_facing in ((air, True), (inner, False)):
            alone = transport.slab_totals(sigma_a, sigma_s_prime, steps * 0.1, air_facing=air_facing)
            for name in transport.SlabTotals.__dataclass_fields__:
                np.testing.assert_allclose(getattr(series, name)[:, steps - 1], getattr(alone, name), atol=1e-6)


def test_tabulated_layer_matrices_are_the_doubling_s():
    """slab_matrices against a doubling of each thickness (0.05 to 200 mm, reduced albedo 0.9 to 0.999): every
    entry within 1e-5, and the stacks' totals within 1e-5 relative (measured: 4e-6); thinner than the table:
    no layer; thicker: an error."""
    rng = np.random.default_rng(12)
    for _ in range(3):
        sigma_s_prime = rng.uniform(0.9, 3.7, 3)
        albedo = rng.uniform(0.9, 0.999, 3)
        sigma_a = sigma_s_prime * (1 - albedo) / albedo
        thickness = np.exp(rng.uniform(np.log(0.05), np.log(200.0), 6))
        reflect, transmit = transport.slab_matrices(sigma_a, sigma_s_prime, thickness)
        _, (exact_r, exact_t) = transport._layer_matrices(np.broadcast_to(sigma_a, (6, 3)),
                                                          np.broadcast_to(sigma_s_prime, (6, 3)), thickness, 1.5)
        np.testing.assert_allclose(reflect, exact_r, atol=1e-5)
        np.testing.assert_allclose(transmit, exact_t, atol=1e-5)
        np.testing.assert_allclose(transport.stack_total(reflect[:, None], transmit[:, None], 1.5),
                                   transport.stack_total(exact_r[:, None], exact_t[:, None], 1.5), rtol=1e-5)
    none_r, none_t = transport.slab_matrices(sigma_a, sigma_s_prime, [0.0, 1e-5])
    np.testing.assert_array_equal(none_r, 0.0)
    np.testing.assert_array_equal(none_t, np.broadcast_to(np.eye(none_t.shape[-1]), none_t.shape))
    with pytest.raises(ValueError, match="layer thickness"):
        transport.slab_matrices(sigma_a, sigma_s_prime, [2000.0])


@pytest.mark.parametrize(
    "sigma_a, sigma_s_prime, thickness, words",
    [
        (np.ones((2, 3)), np.ones((2, 2)), np.ones(2), "must be"),
        (-np.ones((1, 3)), np.ones((1, 3)), np.ones(1), "non-negative"),
        (np.ones((1, 3)), np.ones((1, 3)), np.zeros(1), "positive"),
    ],
)
def test_bad_input(sigma_a, sigma_s_prime, thickness, words):
    with pytest.raises(ValueError, match=words):
        transport.total_reflectance(sigma_a, sigma_s_prime, thickness)
