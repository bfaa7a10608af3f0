"""Optics of slabs and stacks, against limits that do not depend on the module's own formulas.

* a thick slab is the dipole of Jensen et al. (2001), written in space;
* the closed-form frequency-domain slab equals a finite-difference solution
  of the same 1D two-point problem, and energy is conserved;
* a slab split into two layers of one material agrees with the unsplit slab
  as far as diffusion adding allows (see the test for the tolerance);
* the numerical Hankel transform of a sampled profile agrees with the exact one.
"""

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.special
from sssfab import bssrdf, optics, transport

# Jensen et al. (2001) measured coefficients (mm^-1): sigma_s', sigma_a per channel.
MARBLE = (np.array([2.19, 2.62, 3.00]), np.array([0.0021, 0.0041, 0.0071]))
SKIM_MILK = (np.array([0.70, 1.22, 1.90]), np.array([0.0014, 0.0025, 0.0142]))
SKIN1 = (np.array([0.74, 0.88, 1.01]), np.array([0.032, 0.17, 0.48]))
KETCHUP = (np.array([0.18, 0.07, 0.03]), np.array([0.061, 0.97, 1.45]))


def moment_boundary_coefficient(eta, n=400001):
    """A = (1 + 3 C_2) / (1 - 2 C_1), the moments of the unpolarised internal Fresnel reflectance by the
    trapezoid rule on a fine grid (written out here independently of sssfab)."""
    mu = np.linspace(0.0, 1.0, n)
    sin_out = eta * np.sqrt(1.0 - mu**2)
    cos_out = np.sqrt(np.clip(1.0 - sin_out**2, 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        r_s = ((eta * mu - cos_out) / (eta * mu + cos_out)) ** 2
        r_p = ((eta * cos_out - mu) / (eta * cos_out + mu)) ** 2
    fresnel = np.where(sin_out >= 1.0, 1.0, np.nan_to_num(0.5 * (r_s + r_p), nan=1.0))
    c1, c2 = np.trapezoid(fresnel * mu, mu), np.trapezoid(fresnel * mu**2, mu)
    return (1 + 3 * c2) / (1 - 2 * c1)


def test_the_boundary_coefficient_is_that_of_the_fresnel_moments():
    assert optics.boundary_coefficient(1.0) == pytest.approx(1.0, abs=1e-12)  # no reflection: z_b = 2 D
    for eta in (1.3, 1.5, 1.7):
        assert optics.boundary_coefficient(eta) == pytest.approx(moment_boundary_coefficient(eta), rel=1e-6)
    # 2 C_1 is the mean reflectance of Lambertian light: the Egan-Hilgeman fit's F_dr at eta = 1.5 is 0.5967
    assert (optics.boundary_coefficient(1.5) - 1) / (optics.boundary_coefficient(1.5) + 1) < 0.5967


def jensen_dipole(sigma_s_prime, sigma_a, r, eta):
    """Jensen et al. (2001) Eq. 4 with the boundary of the Fresnel moments, written out here independently."""
    sigma_t = sigma_a + sigma_s_prime
    alpha = sigma_s_prime / sigma_t
    sigma_tr = np.sqrt(3 * sigma_a * sigma_t)
    a = moment_boundary_coefficient(eta)
    z_r = 1 / sigma_t
    z_v = z_r * (1 + 4 * a / 3)
    r = r[:, None]
    d_r, d_v = np.hypot(r, z_r), np.hypot(r, z_v)
    return alpha / (4 * np.pi) * (
        z_r * (1 + sigma_tr * d_r) * np.exp(-sigma_tr * d_r) / d_r**3
        + z_v * (1 + sigma_tr * d_v) * np.exp(-sigma_tr * d_v) / d_v**3
    )


@pytest.mark.parametrize("material", [MARBLE, SKIM_MILK, SKIN1, KETCHUP], ids=["marble", "skimmilk", "skin1", "ketchup"])
@pytest.mark.parametrize("thickness", [np.inf, 2000.0])
def test_a_thick_slab_is_the_dipole_with_the_total_of_radiative_transfer(material, thickness):
    """Diffusion alone (the classical rule) is the dipole; the model keeps its shape and takes the
    total from adding-doubling."""
    sigma_s, sigma_a = material
    r = np.linspace(0.005, 30.0, 400)
    expected = jensen_dipole(sigma_s, sigma_a, r, 1.5)
    significant = expected > 1e-6 * expected.max(axis=0)  # the transform is exact to ~1e-13 of the peak
    diffusion = optics.layered_profile(sigma_a[None], sigma_s[None], [thickness], r, eta=1.5, rule="classical")
    np.testing.assert_allclose(diffusion[significant], expected[significant], rtol=1e-5)
    dipole_total = optics.dipole_total_reflectance(sigma_a, sigma_s, 1.5)
    np.testing.assert_allclose(optics.layered_total_reflectance(sigma_a[None], sigma_s[None], [thickness], rule="classical"),
                               dipole_total, rtol=1e-9)
    exact = transport.total_reflectance(sigma_a[None], sigma_s[None], np.array([thickness]))
    total = optics.layered_total_reflectance(sigma_a[None], sigma_s[None], [thickness], eta=1.5)
    np.testing.assert_allclose(total, exact, rtol=2e-6)
    profile = optics.layered_profile(sigma_a[None], sigma_s[None], [thickness], r, eta=1.5)
    scaled = expected * exact / dipole_total
    np.testing.assert_allclose(profile[significant], scaled[significant], rtol=1e-5)


def first_interactions(sigma_t, thickness, density):
    """Mean depth (mm) and fraction of the first interactions within a slab, by quadrature of their density."""
    inside = scipy.integrate.quad(density, 0.0, thickness, limit=200)[0]
    moment = scipy.integrate.quad(lambda z: z * density(z), 0.0, thickness, limit=200)[0]
    return moment / inside, inside


def finite_difference_slab(sigma_a, sigma_s_prime, thickness, k, a_top, a_bottom, depth, fraction, n=20000):
    """The 1D two-point problem of one channel solved on a fine grid: (R, T, absorbed) per unit entering power.

    -D phi'' + (sigma_a + D k^2) phi = sources, phi = 0 at the extrapolated boundaries
    (z_b = 2 A D outside each face); the source, of strength alpha' ``fraction``, lies
    at ``depth`` (mm). Fluxes are D phi'(0) and -D phi'(d) by one-sided second-order differences.
    """
    sigma_t = sigma_a + sigma_s_prime
    albedo = sigma_s_prime / sigma_t
    diffusion = 1 / (3 * sigma_t)
    strength = albedo * fraction
    z_top, z_bottom = -2 * a_top * diffusion, thickness + 2 * a_bottom * diffusion
    z = np.linspace(z_top, z_bottom, n)
    h = z[1] - z[0]
    inner = z[1:-1]
    main = np.full(inner.size, 2 * diffusion / h**2 + sigma_a + diffusion * k**2)
    off = np.full(inner.size - 1, -diffusion / h**2)
    rhs = np.zeros(inner.size)
    # The point source shared linearly between its two neighbouring nodes.
    position = (depth - z_top) / h - 1
    left = int(np.floor(position))
    rhs[left] += strength * (1 - (position - left)) / h
    rhs[left + 1] += strength * (position - left) / h
    phi = np.zeros(n)
    phi[1:-1] = scipy.linalg.solve_banded((1, 1), np.vstack([np.r_[0, off], main, np.r_[off, 0]]), rhs)
    derivative = np.gradient(phi, h, edge_order=2)
    reflect = diffusion * np.interp(0.0, z, derivative)
    transmit = -diffusion * np.interp(thickness, z, derivative)
    inside = (z >= 0) & (z <= thickness)
    absorbed = sigma_a * np.trapezoid(phi[inside], z[inside])
    return reflect, transmit, absorbed


@pytest.mark.parametrize("k", [0.0, 0.3, 2.0])
@pytest.mark.parametrize("thickness", [0.3, 2.0, 8.0])
def test_the_closed_form_slab_solves_its_diffusion_problem(k, thickness):
    """The slab with an air face on top, lit by the beam and by diffuse light from above and below.

    The sources lie at the mean depth of the first interactions: e^{-sigma_t z} for the
    beam, 2 E_2(sigma_t z) for Lambertian light. From below, the diffuse light crossing
    unscattered to the air face is reflected back with F = (A - 1)/(A + 1) and then responds as diffuse
    light entering the top; the expected values are assembled from the finite-difference
    solutions in the same way."""
    sigma_s, sigma_a = np.array([1.5, 0.8, 3.0]), np.array([0.01, 0.2, 0.05])
    a_air = optics.boundary_coefficient(1.5)
    f_air = (a_air - 1) / (a_air + 1)
    spectra = optics.slab_spectra(sigma_a, sigma_s, thickness, np.array([k]), a_air)
    for c in range(3):
        sigma_t = sigma_a[c] + sigma_s[c]
        first_loss = 1 - sigma_s[c] / sigma_t  # absorbed at the first interaction, per interacting unit
        beam = first_interactions(sigma_t, thickness, lambda z: sigma_t * np.exp(-sigma_t * z))
        diffuse = first_interactions(sigma_t, thickness, lambda z: 2 * sigma_t * scipy.special.expn(2, sigma_t * z))
        through = 1 - diffuse[1]
        r_beam, t_beam, absorbed_beam = finite_difference_slab(sigma_a[c], sigma_s[c], thickness, k, a_air, 1.0, *beam)
        r_down, t_down, absorbed_down = finite_difference_slab(sigma_a[c], sigma_s[c], thickness, k, a_air, 1.0, *diffuse)
        # From below: the same problem with the index-matched face first and the air face last.
        r_up, t_up, absorbed_up = finite_difference_slab(sigma_a[c], sigma_s[c], thickness, k, 1.0, a_air, *diffuse)
        bounced = f_air * through
        assert spectra.r_beam[0, c] == pytest.approx(r_beam, rel=2e-3)
        assert spectra.t_beam[0, c] == pytest.approx(t_beam, rel=2e-3)
        assert spectra.unscattered[0, c] == pytest.approx(1 - beam[1], rel=1e-9)
        assert spectra.r_down[0, c] == pytest.approx(r_down, rel=2e-3)
        assert spectra.t_down[0, c] == pytest.approx(t_down + through, rel=2e-3)
        assert spectra.r_up[0, c] == pytest.approx(r_up + bounced * (t_down + through), rel=2e-3)
        assert spectra.t_up[0, c] == pytest.approx(t_up + through * (1 - f_air) + bounced * r_down, rel=2e-3)
        if k == 0.0:
            # Energy: reflected + transmitted + absorbed (diffuse and at first interaction) = entering.
            total_beam = (spectra.r_beam[0, c] + spectra.t_beam[0, c] + spectra.unscattered[0, c]
                          + absorbed_beam + first_loss * beam[1])
            total_down = spectra.r_down[0, c] + spectra.t_down[0, c] + absorbed_down + first_loss * diffuse[1]
            total_up = (spectra.r_up[0, c] + spectra.t_up[0, c] + absorbed_up + first_loss * diffuse[1]
                        + bounced * (absorbed_down + first_loss * diffuse[1]))
            for total in (total_beam, total_down, total_up):
                assert total == pytest.approx(1.0, abs=2e-3)


def test_totals_with_absorption_are_below_one_and_fall_with_absorption():
    sigma_s = np.full((1, 3), 2.0)
    totals = [optics.layered_total_reflectance(np.full((1, 3), a), sigma_s, [np.inf])[0] for a in (0.0, 0.01, 0.1, 1.0)]
    # no absorption, semi-infinite: all light comes back (but for what 1e4 optical depths, which stand for the
    # half-space in adding-doubling, let through: 5e-4)
    assert totals[0] == pytest.approx(1.0, abs=1e-3)
    assert all(b < a for a, b in zip(totals, totals[1:]))
    slab = transport.slab_totals(np.array([0.05, 0.1, 0.2]), np.array([1.0, 1.0, 1.0]), 3.0, air_facing=True)
    reflect, transmit = slab.r_beam, slab.t_beam + slab.unscattered
    assert np.all(reflect + transmit < 1.0) and np.all(reflect > 0) and np.all(transmit > 0)


def test_splitting_a_slab_into_two_layers_of_one_material():
    """Diffusion adding re-emits the light crossing an inner face from the next layer's
    first-scatter source, which is exact only when each layer is thick compared with its
    transport mean free path; with every sub-layer at least 3 mean free paths thick the
    split stack is within 3 percent in total reflectance and 1e-2 in Eq. 5 of the unsplit
    slab, and the directional rule is closer than the classical one."""
    sigma_s, sigma_a = np.array([1.0, 1.5, 2.0]), np.array([0.01, 0.02, 0.05])
    r = np.linspace(0.0, 30.0, 1201)
    whole = bssrdf.RadialProfile(r, optics.layered_profile(sigma_a[None], sigma_s[None], [10.0], r))
    whole_total = optics.layered_total_reflectance(sigma_a[None], sigma_s[None], [10.0])
    stack_a, stack_s = np.stack([sigma_a, sigma_a]), np.stack([sigma_s, sigma_s])
    for top in (3.0, 5.0, 7.0):  # 3 mm is 3 mean free paths in the red channel
        errors = {}
        for rule in ("directional", "classical"):
            split = bssrdf.RadialProfile(r, optics.layered_profile(stack_a, stack_s, [top, 10.0 - top], r, rule=rule))
            total = optics.layered_total_reflectance(stack_a, stack_s, [top, 10.0 - top], rule=rule)
            errors[rule] = (bssrdf.relative_error(whole, split), np.abs(total / whole_total - 1).max())
        assert errors["directional"][0] < 1e-2 and errors["directional"][1] < 0.03
        assert errors["directional"][1] < errors["classical"][1]


def random_stacks(count, seed):
    """Stacks over the sample materials' ranges: 2 to 6 layers, sigma_s' 0.9 to 3.7 mm^-1 (channels within
    15 percent), reduced albedo 0.9 to 0.999, the top 0.3 to 4 mm, inner layers 0.1 to 4 mm (log-uniform: many
    thin ones), half of them on a semi-infinite base."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        n = int(rng.integers(2, 7))
        sigma_s = rng.uniform(0.9, 3.7, (n, 1)) * rng.uniform(0.85, 1.15, (n, 3))
        albedo = 1.0 - 10.0 ** rng.uniform(-3.0, -1.0, (n, 1)) * rng.uniform(0.8, 1.0, (n, 3))
        thickness = np.concatenate([rng.uniform(0.3, 4.0, 1), np.exp(rng.uniform(np.log(0.1), np.log(4.0), n - 1))])
        if rng.random() < 0.5:
            thickness[-1] = np.inf
        yield sigma_s * (1.0 - albedo) / albedo, sigma_s, thickness


def test_the_adding_of_radiative_transfer_slab_totals_is_near_the_stack_total_on_random_stacks():
    """200 seeded random stacks: the adding that the gamut does (Eq. 6 of the slabs' totals of radiative
    transfer) within 1.6 percent of adding-doubling (measured: at most 1.43 percent, the Lambertian closure,
    module docstring), where diffusion's own slab totals (the classical rule) are off by up to 50 percent."""
    errors, classical = [], []
    for sigma_a, sigma_s, thickness in random_stacks(200, seed=2026):
        exact = transport.total_reflectance(sigma_a, sigma_s, thickness)
        errors.append(optics.layered_total_reflectance(sigma_a, sigma_s, thickness, exact_total=False) / exact - 1)
        classical.append(optics.layered_total_reflectance(sigma_a, sigma_s, thickness, rule="classical") / exact - 1)
    assert np.abs(errors).max() < 0.016, np.abs(errors).max()
    assert np.abs(classical).max() > 0.2


def test_a_stacks_profile_integrates_to_the_total_of_radiative_transfer():
    """30 seeded random stacks: the integral of R(r) over the plane is adding-doubling's total (measured: to 1e-5)."""
    r = np.geomspace(1e-3, 1e3, 4000)
    for sigma_a, sigma_s, thickness in random_stacks(30, seed=7):
        weighted = 2 * np.pi * r[:, None] * optics.layered_profile(sigma_a, sigma_s, thickness, r)
        integral = np.sum(0.5 * np.diff(r)[:, None] * (weighted[1:] + weighted[:-1]), axis=0)
        np.testing.assert_allclose(integral, transport.total_reflectance(sigma_a, sigma_s, thickness), rtol=1e-4)


def test_a_sampled_profile_transforms_to_the_exact_spectrum():
    sigma_s, sigma_a = MARBLE
    r = np.linspace(0.0, 300.0, 60001)
    k = np.geomspace(1e-3, 50.0, 40)
    sampled = bssrdf.RadialProfile(r, optics.dipole_profile(sigma_a, sigma_s, r)).spectrum(k)
    exact = optics.layered_spectrum(sigma_a[None], sigma_s[None], [np.inf], k, rule="classical")  # the dipole
    np.testing.assert_allclose(sampled, exact, rtol=2e-3, atol=1e-5)


def test_bad_stacks_are_rejected_with_the_reason():
    with pytest.raises(ValueError, match="n_layers"):
        optics.layered_profile(np.zeros((2, 3)), np.ones((1, 3)), [1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="thickness"):
        optics.layered_profile(np.zeros((2, 3)), np.ones((2, 3)), [np.inf, 1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="non-negative"):
        optics.layered_profile(-np.ones((1, 3)), np.ones((1, 3)), [1.0], [0.0, 1.0])
