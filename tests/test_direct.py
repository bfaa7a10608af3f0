"""The direct solver (every light at once by block elimination over the cell layers) against the reference
solver, and the optimiser's depth objective on it: its gradient against finite differences, on and off the cell
faces."""

import numpy as np
import pytest
from sssfab.diffusion import direct
from sssfab.diffusion import reference as diffusion
from sssfab.diffusion.engine import Engine
from sssfab.material import Material
from sssfab.volume import LayeredVolume, cell_tops

MATERIALS = [Material("a", [0.02, 0.01, 0.05], [2.0, 1.5, 3.0]), Material("b", [0.3, 0.1, 0.2], [4.0, 3.0, 2.5])]


def random_field(rng, shape, z_cells):
    grid = diffusion.Grid.graded(z_cells, shape[1], shape[2], 1.0, 1.0)
    return grid, rng.uniform(0.1, 0.4, shape + (3,)), rng.uniform(0.005, 0.05, shape + (3,))


@pytest.fixture(scope="module")
def field():
    return random_field(np.random.default_rng(0), (5, 4, 6), (0.1, 0.15, 0.2, 0.4, 0.8))


def test_responses_are_the_reference_solvers(field):
    grid, kappa, sigma_a = field
    np.testing.assert_allclose(direct.responses(kappa, sigma_a, grid, 2), diffusion.responses(kappa, sigma_a, grid, 2),
                               rtol=1e-10, atol=1e-14)


def test_the_objective_and_its_gradients_are_the_reference_solvers_and_a_subset_of_layers_is_exact(field):
    grid, kappa, sigma_a = field
    rng = np.random.default_rng(1)
    target = diffusion.responses(kappa, sigma_a, grid, 2) * (1.0 + 0.2 * rng.standard_normal((4, 6, 5, 5, 3)))
    expected = diffusion.objective_and_gradient(kappa, sigma_a, grid, target)
    value, d_kappa, d_sigma, predicted = direct.objective_and_gradient(kappa, sigma_a, grid, target)
    assert value == pytest.approx(expected[0], rel=1e-10)
    for found, exact in ((d_kappa, expected[1]), (d_sigma, expected[2])):
        np.testing.assert_allclose(found, exact, rtol=1e-9, atol=1e-12 * np.abs(exact).max())
    np.testing.assert_allclose(predicted, diffusion.responses(kappa, sigma_a, grid, 2), rtol=1e-10, atol=1e-14)
    _, some_kappa, some_sigma, _ = direct.objective_and_gradient(kappa, sigma_a, grid, target, layers=[1, 2])
    for found, exact in ((some_kappa, expected[1]), (some_sigma, expected[2])):
        np.testing.assert_allclose(found[1:3], exact[1:3], rtol=1e-9, atol=1e-12 * np.abs(exact).max())
        assert np.all(found[[0, 3, 4]] == 0.0)


def test_tied_channels_give_the_per_channel_result():
    """Grey materials: one elimination serves the three channels."""
    grid, kappa, sigma_a = random_field(np.random.default_rng(2), (3, 3, 4), (0.2, 0.3, 0.5))
    kappa[...] = kappa[..., :1]
    sigma_a[...] = sigma_a[..., :1]
    np.testing.assert_allclose(direct.responses(kappa, sigma_a, grid, 1), diffusion.responses(kappa, sigma_a, grid, 1),
                               rtol=1e-10, atol=1e-14)


def two_layer_volume(first_mm):
    ny, nx = 4, 5
    boundaries = np.stack([np.zeros((ny, nx)), first_mm, np.full((ny, nx), 2.0)], axis=-1)
    materials = np.broadcast_to(np.array([0, 1], np.int16), (ny, nx, 2)).copy()
    return LayeredVolume(("a", "b"), materials, boundaries, (1.0, 1.0, 0.1))


@pytest.mark.parametrize("on_faces", [False, True], ids=["inside cells", "on cell faces"])
def test_the_depth_objectives_gradient_matches_finite_differences(on_faces):
    """Off the faces E is smooth in the depth; on a face it has a kink and the gradient is its central
    derivative: the mean of the one-sided slopes, which central differences also give."""
    rng = np.random.default_rng(3)
    engine = Engine(simulation_z_growth=1.3)
    start = two_layer_volume(np.full((4, 5), 0.7))
    problem = engine.depth_objective(start, MATERIALS, np.zeros((4, 5, 5, 5, 3)))
    tops = cell_tops(problem.grid.hz)
    cells = rng.integers(2, 5, (4, 5))
    first = tops[cells] if on_faces else tops[cells] + rng.uniform(0.2, 0.8, (4, 5)) * problem.grid.hz[cells]
    volume = two_layer_volume(first)
    target = problem.responses(volume.boundaries) * (1.0 + 0.1 * rng.standard_normal((4, 5, 5, 5, 3)))
    problem = engine.depth_objective(volume, MATERIALS, target)
    assert problem.direct
    value, gradient = problem.value_and_gradient(volume.boundaries)
    assert value == pytest.approx(problem.value(volume.boundaries), rel=1e-12)
    assert np.all(gradient[..., [0, 2]] == 0.0)
    step = 1e-7
    for _ in range(3):
        direction = np.zeros(volume.boundaries.shape)
        direction[..., 1] = rng.standard_normal((4, 5))
        numeric = (problem.value(volume.boundaries + step * direction)
                   - problem.value(volume.boundaries - step * direction)) / (2 * step)
        assert np.sum(gradient * direction) == pytest.approx(numeric, rel=1e-5)
    assert problem.evaluations == {"objective": 7, "gradient": 1}
