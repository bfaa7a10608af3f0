"""The diffusion reference solver: reciprocity, energy, and the adjoint gradient against finite differences."""

import numpy as np
import pytest

from sssfab import diffusion
from sssfab.materials import Material
from sssfab.volume import LayeredVolume, boundary_gradient, voxelise

MATERIALS = [
    Material("a", [0.02, 0.01, 0.05], [2.0, 1.5, 3.0]),
    Material("b", [0.005, 0.03, 0.01], [1.0, 0.8, 0.6]),
    Material("c", [0.3, 0.1, 0.2], [4.0, 3.0, 2.5]),
]


def heterogeneous(rng, shape=(6, 5, 5), spacing=(0.2, 1.0, 1.0)):
    grid = diffusion.Grid(shape, spacing)
    kappa = rng.uniform(0.1, 0.4, shape + (3,))
    sigma_a = rng.uniform(0.005, 0.05, shape + (3,))
    return grid, kappa, sigma_a


def layered_volume(rng, ny=4, nx=4, thickness=1.2):
    """Three layers whose two inner boundaries vary per column, boundaries off the cell faces."""
    b1 = rng.uniform(0.25, 0.45, (ny, nx))
    b2 = rng.uniform(0.65, 0.95, (ny, nx))
    boundaries = np.stack([np.zeros((ny, nx)), b1, b2, np.full((ny, nx), thickness)], axis=-1)
    materials = np.broadcast_to(np.array([0, 1, 2], dtype=np.int16), (ny, nx, 3)).copy()
    materials[0, 0] = [1, 2, 0]
    return LayeredVolume(("a", "b", "c"), materials, boundaries, (1.0, 1.0, 0.1))


def test_responses_are_reciprocal():
    grid, kappa, sigma_a = heterogeneous(np.random.default_rng(0))
    window = 2
    local = diffusion.responses(kappa, sigma_a, grid, window)
    _, ny, nx = grid.shape
    worst = 0.0
    for y in range(ny):
        for x in range(nx):
            for dy in range(-window, window + 1):
                for dx in range(-window, window + 1):
                    if 0 <= y + dy < ny and 0 <= x + dx < nx:
                        forth = local[y, x, dy + window, dx + window]
                        back = local[y + dy, x + dx, window - dy, window - dx]
                        worst = max(worst, float(np.max(np.abs(forth - back) / np.abs(forth))))
    assert worst < 1e-6


@pytest.mark.parametrize("sides, bottom", [("black", "black"), ("air", "air")])
def test_power_is_conserved_and_reflection_is_below_one(sides, bottom):
    grid, kappa, sigma_a = heterogeneous(np.random.default_rng(1), shape=(8, 7, 7))
    response, balance = diffusion.point_response(kappa, sigma_a, grid, (3, 3), diffusion.Boundaries(1.5, bottom, sides))
    np.testing.assert_allclose(balance, 1.0, atol=1e-9)
    reflected = response.reshape(-1, 3).sum(axis=0) * grid.pixel_area
    assert np.all(reflected < 1.0) and np.all(reflected > 0.0)


def test_iterative_and_direct_solves_agree(monkeypatch):
    grid, kappa, sigma_a = heterogeneous(np.random.default_rng(2), shape=(10, 9, 9), spacing=(0.1, 1.0, 1.0))
    direct, _ = diffusion.point_response(kappa, sigma_a, grid, (4, 4))
    monkeypatch.setattr(diffusion, "DIRECT_SOLVE_CELLS", 0)
    iterative, _ = diffusion.point_response(kappa, sigma_a, grid, (4, 4))
    np.testing.assert_allclose(iterative, direct, rtol=1e-6)  # CG stops at 1e-10 relative residual


def central_difference(function, x, direction, step):
    return (function(x + step * direction) - function(x - step * direction)) / (2 * step)


def test_the_adjoint_gradient_matches_finite_differences_per_channel():
    rng = np.random.default_rng(3)
    grid, kappa, sigma_a = heterogeneous(rng)
    target = diffusion.responses(kappa, sigma_a, grid, 2) * (1 + 0.1 * rng.standard_normal((5, 5, 5, 5, 3)))
    _, d_kappa, d_sigma = diffusion.objective_and_gradient(kappa, sigma_a, grid, target)
    for channel in range(3):
        for _ in range(10):
            direction_k = np.zeros(kappa.shape)
            direction_s = np.zeros(sigma_a.shape)
            direction_k[..., channel] = rng.standard_normal(grid.shape) * kappa[..., channel]
            direction_s[..., channel] = rng.standard_normal(grid.shape) * sigma_a[..., channel]
            numeric_k = central_difference(
                lambda k: diffusion.objective_and_gradient(k, sigma_a, grid, target)[0], kappa, direction_k, 1e-6)
            numeric_s = central_difference(
                lambda s: diffusion.objective_and_gradient(kappa, s, grid, target)[0], sigma_a, direction_s, 1e-6)
            assert np.sum(d_kappa * direction_k) == pytest.approx(numeric_k, rel=1e-4)
            assert np.sum(d_sigma * direction_s) == pytest.approx(numeric_s, rel=1e-4)


def test_the_boundary_depth_gradient_matches_finite_differences():
    """Eq. 11 and 12: the chain from cell properties to boundary depths, through the blended voxels."""
    rng = np.random.default_rng(4)
    volume = layered_volume(rng)
    nz = 12
    kappa, sigma_a, hz = voxelise(volume, MATERIALS, nz)
    grid = diffusion.Grid((nz, 4, 4), (hz, 1.0, 1.0))
    target = diffusion.responses(kappa, sigma_a, grid, 1) * (1 + 0.1 * rng.standard_normal((4, 4, 3, 3, 3)))

    def error(boundaries):
        moved = LayeredVolume(volume.material_names, volume.materials, boundaries, volume.voxel_mm)
        k, s, _ = voxelise(moved, MATERIALS, nz)
        return diffusion.objective_and_gradient(k, s, grid, target)[0]

    _, d_kappa, d_sigma = diffusion.objective_and_gradient(kappa, sigma_a, grid, target)
    gradient = boundary_gradient(volume, MATERIALS, hz, d_kappa, d_sigma)
    assert np.all(gradient[..., [0, -1]] == 0)
    for _ in range(10):
        direction = np.zeros(volume.boundaries.shape)
        direction[..., 1:-1] = rng.standard_normal((4, 4, 2))
        numeric = central_difference(error, volume.boundaries, direction, 1e-7)
        assert np.sum(gradient * direction) == pytest.approx(numeric, rel=1e-4)


def test_voxelisation_blends_the_cell_a_boundary_crosses():
    boundaries = np.array([[[0.0, 0.25, 1.0]]])
    volume = LayeredVolume(("a", "b"), np.array([[[0, 1]]], dtype=np.int16), boundaries, (1.0, 1.0, 0.1))
    kappa, sigma_a, hz = voxelise(volume, MATERIALS[:2], 10)
    assert hz == pytest.approx(0.1)
    kappa_a, kappa_b = 1 / (3 * MATERIALS[0].sigma_t_prime), 1 / (3 * MATERIALS[1].sigma_t_prime)
    np.testing.assert_allclose(kappa[1, 0, 0], kappa_a)
    np.testing.assert_allclose(kappa[2, 0, 0], 0.5 * kappa_a + 0.5 * kappa_b)
    np.testing.assert_allclose(sigma_a[3, 0, 0], MATERIALS[1].sigma_a)


def test_the_total_reflectance_converges_with_the_depth_step():
    """Halving hz shrinks the change of a layered volume's total reflectance (measured: by about
    four times, the scheme's second order)."""
    sigma_a = np.array([[0.02, 0.01, 0.05], [0.005, 0.03, 0.01]])
    sigma_s = np.array([[2.0, 1.5, 3.0], [1.0, 0.8, 0.6]])
    totals = []
    for nz in (15, 30, 60):
        grid = diffusion.Grid((nz, 15, 15), (3.0 / nz, 1.0, 1.0))
        depth = (np.arange(nz) + 0.5) * 3.0 / nz
        layer = (depth > 1.0).astype(int)
        kappa = np.broadcast_to((1 / (3 * (sigma_a + sigma_s)))[layer][:, None, None, :], grid.shape + (3,)).copy()
        absorb = np.broadcast_to(sigma_a[layer][:, None, None, :], grid.shape + (3,)).copy()
        response, _ = diffusion.point_response(kappa, absorb, grid, (7, 7))
        totals.append(response.reshape(-1, 3).sum(axis=0) * grid.pixel_area)
    first, second = np.abs(totals[1] - totals[0]), np.abs(totals[2] - totals[1])
    assert np.all(second < 0.5 * first)


def test_implementations_share_one_interface():
    from sssfab import diffusion_cl

    assert diffusion.implementation("reference") is diffusion
    assert diffusion.implementation("opencl") is diffusion_cl
    for name in ("responses", "objective_and_gradient"):
        assert callable(getattr(diffusion_cl, name))
    with pytest.raises(ValueError, match="reference"):
        diffusion.implementation("cuda")
