"""Column gains (sssfab.diffusion.normalisation): laterally uniform totals of radiative transfer.

The stacks are drawn at random (seeded) over the ranges the project's materials and machines meet: two to six
layers, reduced albedo 0.9 to 0.999, sigma_s' 0.9 to 3.7 mm^-1, top and inner layers 0.3 to 4 mm, the last
layer either as thin or a translucent base 10 to 30 mm deep.
"""

import numpy as np
import pytest
from sssfab import transport
from sssfab.diffusion import direct, normalisation
from sssfab.diffusion import reference as diffusion
from sssfab.diffusion.engine import Engine
from sssfab.material import Material
from sssfab.volume import LayeredVolume


def random_materials(rng, count):
    """``count`` materials over the module docstring's ranges, and as many translucent ones (for bases)."""
    sigma_s = rng.uniform(0.9, 3.7, (2 * count, 3))
    albedo = np.concatenate([rng.uniform(0.9, 0.999, (count, 3)), rng.uniform(0.995, 0.999, (count, 3))])
    return [Material(f"material {i}", s * (1.0 - a) / a, s) for i, (a, s) in enumerate(zip(albedo, sigma_s))]


def random_stack(rng, pool):
    """(material indices [n] into ``pool`` (:func:`random_materials`), thickness [n] mm) of one random stack."""
    count = len(pool) // 2
    n = int(rng.integers(2, 7))
    index = rng.integers(0, count, n)
    thickness = rng.uniform(0.3, 4.0, n)
    if rng.random() < 0.5:  # a translucent base
        index[-1] = count + rng.integers(0, count)
        thickness[-1] = rng.uniform(10.0, 30.0)
    return index, thickness


def coefficients(pool, index):
    """sigma_a, sigma_s' [n, 3] of the stack's layers."""
    return np.array([pool[i].sigma_a for i in index]), np.array([pool[i].sigma_s_prime for i in index])


def uniform_volume(pool, index, thickness, shape, pitch):
    """The LayeredVolume of one stack over ``shape`` columns of ``pitch`` mm."""
    boundaries = np.broadcast_to(np.concatenate([[0.0], np.cumsum(thickness)]), shape + (len(thickness) + 1,))
    materials = np.broadcast_to(np.asarray(index, dtype=np.int16), shape + (len(thickness),))
    return LayeredVolume(tuple(m.name for m in pool), materials.copy(), boundaries.copy(), (pitch, pitch, 0.1))


def test_the_columns_totals_are_those_of_adding_doubling_with_absent_layers():
    """Each column of a volume of 20 different stacks, absent layers between and below the present ones: its
    total from the tabulated layer matrices equals transport.total_reflectance of its present layers
    (measured: within 3e-6)."""
    rng = np.random.default_rng(11)
    pool = random_materials(rng, 4)
    stacks = [random_stack(rng, pool) for _ in range(20)]
    n_layers = 8
    index = -np.ones((20, n_layers), dtype=np.int16)
    thickness = np.zeros((20, n_layers))
    for column, (materials, depths) in enumerate(stacks):
        slots = np.sort(rng.choice(n_layers - 1, len(depths), replace=False))
        index[column, slots], thickness[column, slots] = materials, depths
    boundaries = np.concatenate([np.zeros((20, 1)), np.cumsum(thickness, axis=1)], axis=1)
    boundaries[:, -1] = boundaries[:, -1].max()  # one thickness: the last slot, absent, takes up the rest
    volume = LayeredVolume(tuple(m.name for m in pool), index.reshape(4, 5, n_layers),
                           boundaries.reshape(4, 5, n_layers + 1), (1.0, 1.0, 0.1))
    totals = normalisation.layered_totals(volume, pool).reshape(20, 3)
    for column, (materials, depths) in enumerate(stacks):
        expected = transport.total_reflectance(*coefficients(pool, materials), depths)
        np.testing.assert_allclose(totals[column], expected, rtol=1e-5)


ABSORBING_TOP = [Material("absorbing top", [0.12, 0.12, 0.12], [1.9, 1.9, 1.9]),
                 Material("white core", [0.002, 0.002, 0.002], [3.0, 3.0, 3.0])]  # reduced albedo 0.94 over 0.999


def test_a_laterally_uniform_volume_reflects_the_total_of_radiative_transfer():
    """12 random stacks and an absorbing top layer (1 and 3 mm) over a white core, each a laterally uniform block
    (21 x 21 pixels of 4 mm, black sides and bottom) on the engine's default graded grid: the centre light's
    whole-face total with the gains is within 1 percent of adding-doubling (measured: within 0.01 percent).
    Without them: -0.6 to +1.6 percent on the random stacks, -5.0 and +0.1 percent under the 1 and 3 mm
    absorbing tops."""
    rng = np.random.default_rng(2026)
    pool = random_materials(rng, 6)
    cases = [(pool,) + random_stack(rng, pool) for _ in range(12)]
    cases += [(ABSORBING_TOP, [0, 1], np.array([top, 10.0 - top])) for top in (1.0, 3.0)]
    engine = Engine()
    with_gains, without = [], []
    for materials, index, thickness in cases:
        volume = uniform_volume(materials, index, thickness, (21, 21), 4.0)
        kappa, absorb, grid = engine.voxelise(volume, materials)
        gains = normalisation.column_gains(volume, materials, kappa, absorb, grid, diffusion.Boundaries())
        exact = transport.total_reflectance(*coefficients(materials, index), thickness)
        for chosen, out in ((gains, with_gains), (None, without)):
            response, _ = diffusion.point_response(kappa, absorb, grid, (10, 10), gains=chosen)
            out.append(response.reshape(-1, 3).sum(axis=0) * grid.pixel_area / exact - 1.0)
    np.testing.assert_array_less(np.abs(with_gains), 0.01)
    assert np.all(np.abs(without[-2]) > 0.02)  # what the half-space normalisation alone gets wrong


def test_the_gradient_holds_the_gains_fixed_and_the_direct_solves_carry_them():
    """With random gains, the reference gradient matches central differences of E at those gains, and the
    direct solves' E and gradient equal the reference's."""
    rng = np.random.default_rng(4)
    grid = diffusion.Grid((5, 4, 4), (0.3, 1.0, 1.0))
    kappa = rng.uniform(0.1, 0.3, grid.shape + (3,))
    sigma_a = rng.uniform(0.01, 0.05, grid.shape + (3,))
    gains = rng.uniform(0.9, 1.1, grid.shape[1:] + (3,))
    target = rng.uniform(0.0, 0.05, (4, 4, 3, 3, 3))
    value, d_kappa, d_sigma = diffusion.objective_and_gradient(kappa, sigma_a, grid, target, gains=gains)
    direction = rng.standard_normal(kappa.shape)
    step = 1e-6
    numeric = (diffusion.objective_and_gradient(kappa + step * direction, sigma_a, grid, target, gains=gains)[0]
               - diffusion.objective_and_gradient(kappa - step * direction, sigma_a, grid, target, gains=gains)[0]) / (2 * step)
    assert np.sum(d_kappa * direction) == pytest.approx(numeric, rel=1e-5)
    direct_value, direct_kappa, direct_sigma, _ = direct.objective_and_gradient(kappa, sigma_a, grid, target,
                                                                               gains=gains)
    assert direct_value == pytest.approx(value, rel=1e-9)
    np.testing.assert_allclose(direct_kappa, d_kappa, rtol=1e-6, atol=1e-9 * np.abs(d_kappa).max())
    np.testing.assert_allclose(direct_sigma, d_sigma, rtol=1e-6, atol=1e-9 * np.abs(d_sigma).max())
    plain = diffusion.objective_and_gradient(kappa, sigma_a, grid, target)[0]
    assert abs(plain - value) > 1e-3 * value  # the gains are not ignored


def test_an_optimisation_keeps_its_start_volumes_gains():
    materials = random_materials(np.random.default_rng(8), 1)
    volume = uniform_volume(materials, [0, 1], np.array([1.0, 5.0]), (3, 3), 1.0)
    target = np.zeros((3, 3, 3, 3, 3))
    problem = Engine().depth_objective(volume, materials, target)
    kappa, absorb, grid = Engine().voxelise(volume, materials)
    np.testing.assert_array_equal(problem.gains, normalisation.column_gains(volume, materials, kappa, absorb, grid,
                                                                            diffusion.Boundaries()))
    moved = volume.boundaries.copy()
    moved[..., 1] = 2.0
    before = problem.gains.copy()
    problem.value_and_gradient(moved)
    np.testing.assert_array_equal(problem.gains, before)
    assert Engine(layered_totals=False).depth_objective(volume, materials, target).gains is None
    with pytest.raises(ValueError, match="black backing"):
        normalisation.column_gains(volume, materials, kappa, absorb, grid, diffusion.Boundaries(bottom="air"))
