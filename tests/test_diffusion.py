"""The diffusion reference solver: reciprocity, energy, the adjoint gradient against finite differences, and
consistency with the layered optics (the source and detector of the module docstring)."""

import numpy as np
import pytest
from sssfab import optics, transport
from sssfab.diffusion import reference as diffusion
from sssfab.diffusion.engine import Engine
from sssfab.material import Material
from sssfab.volume import LayeredVolume, boundary_gradient, voxelise

MATERIALS = [
    Material("a", [0.02, 0.01, 0.05], [2.0, 1.5, 3.0]),
    Material("b", [0.005, 0.03, 0.01], [1.0, 0.8, 0.6]),
    Material("c", [0.3, 0.1, 0.2], [4.0, 3.0, 2.5]),
]


GRADED_CELLS = (0.1, 0.12, 0.17, 0.25, 0.4, 0.6)  # mm, top first


def heterogeneous(rng, shape=(6, 5, 5), spacing=(0.2, 1.0, 1.0), z_cells=None):
    """A random volume; ``z_cells``: on the graded grid of those depths instead of ``spacing[0]``."""
    grid = (diffusion.Grid(shape, spacing) if z_cells is None
            else diffusion.Grid.graded(z_cells, shape[1], shape[2], spacing[1], spacing[2]))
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


@pytest.mark.parametrize("z_cells", [None, GRADED_CELLS], ids=["uniform", "graded"])
def test_responses_are_reciprocal(z_cells):
    grid, kappa, sigma_a = heterogeneous(np.random.default_rng(0), z_cells=z_cells)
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
def test_power_balances_within_the_detector_model_and_reflection_is_below_one(sides, bottom):
    """reflected + absorbed + lost is 1 + (detected - the diffusion's top flux): for a half-space
    R_t - alpha' / ((1 + x)(1 + a x)), up to 0.028 for these albedos (0.94 to 0.998); this 1.6 mm slab
    measured 1.029 to 1.036 on black faces, 1.035 to 1.044 on air ones."""
    grid, kappa, sigma_a = heterogeneous(np.random.default_rng(1), shape=(8, 7, 7))
    response, balance = diffusion.point_response(kappa, sigma_a, grid, (3, 3), diffusion.Boundaries(1.5, bottom, sides))
    np.testing.assert_array_less(np.abs(balance - 1.0), 0.05)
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


@pytest.mark.parametrize("z_cells", [None, GRADED_CELLS], ids=["uniform", "graded"])
def test_the_adjoint_gradient_matches_finite_differences_per_channel(z_cells):
    rng = np.random.default_rng(3)
    grid, kappa, sigma_a = heterogeneous(rng, z_cells=z_cells)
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


@pytest.mark.parametrize("z_cells", [None, (0.05, 0.07, 0.1, 0.13, 0.17, 0.23, 0.45)], ids=["uniform", "graded"])
def test_the_boundary_depth_gradient_matches_finite_differences(z_cells):
    """Eq. 11 and 12: the chain from cell properties to boundary depths, through the blended voxels."""
    rng = np.random.default_rng(4)
    volume = layered_volume(rng)
    nz = 12 if z_cells is None else len(z_cells)
    kappa, sigma_a, hz = voxelise(volume, MATERIALS, nz, z_cells)
    grid = diffusion.Grid((nz, 4, 4), (hz, 1.0, 1.0), z_cells)
    target = diffusion.responses(kappa, sigma_a, grid, 1) * (1 + 0.1 * rng.standard_normal((4, 4, 3, 3, 3)))

    def error(boundaries):
        moved = LayeredVolume(volume.material_names, volume.materials, boundaries, volume.voxel_mm)
        k, s, _ = voxelise(moved, MATERIALS, nz, z_cells)
        return diffusion.objective_and_gradient(k, s, grid, target)[0]

    _, d_kappa, d_sigma = diffusion.objective_and_gradient(kappa, sigma_a, grid, target)
    gradient = boundary_gradient(volume, MATERIALS, grid.hz, d_kappa, d_sigma)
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
    from sssfab.diffusion import opencl as diffusion_cl

    for name in ("responses", "objective_and_gradient"):
        assert callable(getattr(diffusion, name)) and callable(getattr(diffusion_cl, name))


# --------------------------------------------------------------------------- consistency with the layered optics

TWO_LAYERS = [(1.0, (2.0, 1.5, 3.0), (0.02, 0.01, 0.05)), (2.0, (1.0, 0.8, 0.6), (0.005, 0.03, 0.01))]
THREE_LAYERS = [(1.0, (2.0, 1.5, 3.0), (0.02, 0.01, 0.05)), (2.0, (1.0, 0.8, 0.6), (0.005, 0.003, 0.01)),
                (2.0, (4.0, 3.5, 3.0), (0.3, 0.2, 0.4))]


def laterally_uniform(layers, grid):
    """kappa, sigma_a [nz, ny, nx, 3] of ``layers`` [(thickness mm, sigma_s' [3], sigma_a [3]), ...], top first,
    on the black backing at their total thickness (each layer a whole number of cells)."""
    depth = np.cumsum(grid.hz) - 0.5 * grid.hz  # the cells' centres
    bottoms = np.cumsum([layer[0] for layer in layers])
    index = np.searchsorted(bottoms, depth)
    sigma_s = np.array([layer[1] for layer in layers])[index]
    sigma_a = np.array([layer[2] for layer in layers])[index]
    kappa = 1.0 / (3.0 * (sigma_a + sigma_s))
    expand = (slice(None), None, None, slice(None))
    return (np.broadcast_to(kappa[expand], grid.shape + (3,)).copy(),
            np.broadcast_to(sigma_a[expand], grid.shape + (3,)).copy())


def stack(layers):
    """(sigma_a [n, 3], sigma_s' [n, 3], thickness [n]) for :mod:`sssfab.optics`."""
    return (np.array([layer[2] for layer in layers]), np.array([layer[1] for layer in layers]),
            np.array([layer[0] for layer in layers]))


def pixel_averaged_optics(layers, pitch, window):
    """optics.layered_profile [2W+1, 2W+1, 3] (mm^-2) averaged over the points of the lit pixel and of each
    window pixel: the pixels' offset is a tent on [-pitch, pitch] per axis (Gauss-Legendre on each half)."""
    nodes, weights = np.polynomial.legendre.leggauss(16)
    offset = np.concatenate([(nodes - 1) * pitch / 2, (nodes + 1) * pitch / 2])
    weight = np.concatenate([weights, weights]) * pitch / 2 * (pitch - np.abs(offset)) / pitch**2
    dy, dx = np.mgrid[-window : window + 1, -window : window + 1]
    x = dx[..., None, None] * pitch + offset[:, None]
    y = dy[..., None, None] * pitch + offset[None, :]
    r = np.hypot(x, y)
    profile = optics.layered_profile(*stack(layers), r.ravel()).reshape(r.shape + (3,))
    return np.einsum("yxabc,a,b->yxc", profile, weight, weight)


def eq5(model, reference, skip_lit=False):
    """Eq. 5 per channel over a window [2W+1, 2W+1, 3]: sum (R' - R)^2 / sum R^2 (equal pixel areas)."""
    keep = np.ones(model.shape[:2], bool)
    if skip_lit:
        keep[model.shape[0] // 2, model.shape[1] // 2] = False
    return np.sum(((model - reference) ** 2)[keep], axis=0) / np.sum((reference**2)[keep], axis=0)


def centre_window(response, window):
    y, x = response.shape[0] // 2, response.shape[1] // 2
    return response[y - window : y + window + 1, x - window : x + window + 1]


@pytest.mark.parametrize("alpha", [0.999, 0.99, 0.95, 0.8])
def test_the_normalisation_gives_a_half_space_the_total_of_radiative_transfer(alpha):
    """The derivation of nu, checked by an independent fine 1D finite-volume solve of the laterally
    integrated half-space (sigma_t' = 1 mm^-1, 400 mm deep, 4e-4 mm cells): int int s G s = R_t (measured: to 2e-8)."""
    import scipy.linalg

    eta, h, depth = 1.5, 4e-4, 400.0
    n = int(depth / h)
    kappa, sigma_a = 1.0 / 3.0, 1.0 - alpha
    c = optics.lambertian_boundary_coefficient(eta)
    nu = diffusion.source_normalisation(np.array(alpha), eta)[0]
    top = np.arange(n) * h
    source = nu * np.exp(-2.0 * top) * -np.expm1(-2.0 * h)  # cell integrals of nu q e^{-q z}, q = 2 sigma_t'
    diagonal = np.full(n, sigma_a * h + 2.0 * kappa / h)
    diagonal[0] += 2.0 * kappa / (h + 4.0 * c * kappa) - kappa / h
    diagonal[-1] += 2.0 * kappa / (h + 4.0 * kappa) - kappa / h
    bands = np.zeros((3, n))
    bands[0, 1:] = bands[2, :-1] = -kappa / h
    bands[1] = diagonal
    total = source @ scipy.linalg.solve_banded((1, 1), bands, source)
    assert total == pytest.approx(float(transport.semi_infinite_total(alpha, eta)), rel=1e-6)


def test_a_half_space_reflects_the_total_of_radiative_transfer_and_balances_power():
    """A deep homogeneous block at 1 mm x 1 mm x 0.1 mm cells: the total reflectance is the optics'
    within the discretisation error (measured: +0.3 to +1.1 percent), and the power balance is
    1 + R_t - alpha' / ((1 + x)(1 + a x)) (module docstring, "Power balance"; measured within 0.15 percent)."""
    sigma_s, sigma_a = np.array([2.0, 1.5, 3.0]), np.array([0.05, 0.08, 0.1])
    grid = diffusion.Grid((120, 25, 25), (0.1, 1.0, 1.0))
    kappa, absorb = laterally_uniform([(12.0, sigma_s, sigma_a)], grid)
    response, balance = diffusion.point_response(kappa, absorb, grid, (12, 12))
    exact = transport.semi_infinite_total(sigma_s / (sigma_a + sigma_s))
    total = response.reshape(-1, 3).sum(axis=0) * grid.pixel_area
    np.testing.assert_array_less(np.abs(total / exact - 1), 0.015)
    albedo = sigma_s / (sigma_a + sigma_s)
    x, a = np.sqrt(3 * (1 - albedo)), 2 * optics.lambertian_boundary_coefficient(1.5) / 3
    np.testing.assert_allclose(balance, 1 + total - albedo / ((1 + x) * (1 + a * x)), atol=0.003)


@pytest.mark.parametrize("layers", [TWO_LAYERS, THREE_LAYERS], ids=["two layers", "three layers"])
def test_layered_responses_agree_with_the_optics_at_1mm_pixels(layers):
    """Eq. 5 of the centre light's responses against optics.layered_profile averaged over the same pixels,
    over 11 x 11 pixels (1 mm, hz 0.1 mm, black sides 8 mm out), with and without the lit pixel
    (measured: at most 0.054 and 0.056; the optics' boundary of the Fresnel moments, which the engine does not
    share, moved its near field towards Monte Carlo), and the window's totals (measured: -1.2 to +4.1 percent)."""
    window = 5
    grid = diffusion.Grid((int(round(sum(layer[0] for layer in layers) / 0.1)), 17, 17), (0.1, 1.0, 1.0))
    response, _ = diffusion.point_response(*laterally_uniform(layers, grid), grid, (8, 8))
    model, reference = centre_window(response, window), pixel_averaged_optics(layers, 1.0, window)
    np.testing.assert_array_less(eq5(model, reference), 0.06)
    np.testing.assert_array_less(eq5(model, reference, skip_lit=True), 0.09)
    np.testing.assert_array_less(np.abs(model.sum(axis=(0, 1)) / reference.sum(axis=(0, 1)) - 1), 0.06)


def responses_on_1mm_pixels(layers, pitch, size, window):
    """R' [2W+1, 2W+1, 3] of a light spread over the centre 1 mm pixel, averaged over 1 mm pixels, on a grid of
    pitch x pitch x pitch/10 mm cells ``size`` mm square (by linearity: one solve of the mean of its
    fine pixels' sources, and the mean of the detectors of each 1 mm pixel's fine pixels)."""
    m = int(round(1.0 / pitch))
    n = size * m
    grid = diffusion.Grid((int(round(sum(layer[0] for layer in layers) / (0.1 * pitch))), n, n),
                          (0.1 * pitch, pitch, pitch))
    kappa, sigma_a = laterally_uniform(layers, grid)
    centre = size // 2 * m
    lit = (np.arange(centre, centre + m)[:, None] * n + np.arange(centre, centre + m)).ravel()
    out = np.zeros((size, size, 3))
    for c in range(3):
        operator = diffusion.Operator(kappa[..., c], sigma_a[..., c], grid, diffusion.Boundaries())
        sources = diffusion.column_sources(kappa[..., c], sigma_a[..., c], grid, operator.boundaries)
        phi = operator.solve(diffusion.lights_rhs(sources, lit).mean(axis=1, keepdims=True))
        out[..., c] = diffusion._emergent(sources, phi)[:, 0].reshape(size, m, size, m).mean(axis=(1, 3))
    return centre_window(out, window)


def test_the_responses_converge_under_lateral_refinement():
    """hx = hy = 1, 0.5, 0.25 mm with hz = hx / 10, on the same 1 mm pixels: the responses change less at
    each step (measured relative L2 changes 0.23, then 0.10) and their Eq. 5 against the optics, without
    the lit pixel, falls (measured 0.075, 0.052, 0.045 in the worst channel). With the lit pixel it rises
    (0.035, 0.096, 0.131): the optics' near field, which Monte Carlo does not bear out, is not diffusion's."""
    window = 5
    reference = pixel_averaged_optics(THREE_LAYERS, 1.0, window)
    levels = [responses_on_1mm_pixels(THREE_LAYERS, pitch, 11, window) for pitch in (1.0, 0.5, 0.25)]
    changes = [np.sqrt(np.sum((b - a) ** 2, axis=(0, 1)) / np.sum(b**2, axis=(0, 1))) for a, b in zip(levels, levels[1:])]
    assert np.all(changes[1] < 0.6 * changes[0])
    errors = [eq5(level, reference, skip_lit=True) for level in levels]
    assert np.all(errors[1] < errors[0]) and np.all(errors[2] < errors[1])
    np.testing.assert_array_less(errors[-1], 0.06)


def test_sources_need_scattering_and_the_gradient_absorption():
    grid, kappa, sigma_a = heterogeneous(np.random.default_rng(5), shape=(3, 3, 3))
    operator = diffusion.Operator(kappa[..., 0], sigma_a[..., 0], grid, diffusion.Boundaries())
    sources = diffusion.column_sources(kappa[..., 0], sigma_a[..., 0], grid, diffusion.Boundaries())
    np.testing.assert_array_equal(diffusion.lights_rhs(operator, [4, 2]), diffusion.lights_rhs(sources, [4, 2]))
    with pytest.raises(ValueError, match="3 kappa sigma_a"):
        diffusion.point_response(kappa, np.full(sigma_a.shape, 4.0), grid, (1, 1))
    target = np.zeros((3, 3, 3, 3, 3))
    with pytest.raises(ValueError, match="sigma_a must be positive"):
        diffusion.objective_and_gradient(kappa, np.where(np.arange(3) == 0, 0.0, sigma_a), grid, target)


def test_a_graded_grid_is_near_fine_equal_cells_with_fewer_cells_than_coarse_ones():
    """Three layers (boundaries at 1.05 and 2.95 mm, on 5 mm) of 1 mm pixels: the centre light's whole response
    on 0.05 mm cells against a graded grid (0.1 mm on top, each cell 1.15 times deeper, at most 0.4 mm) and
    against equal 0.1 and 0.2 mm cells (measured, largest channel: Eq. 5 1.2e-5 graded with 18 cells,
    4.7e-6 for 0.1 mm with 50, 4.0e-4 for 0.2 mm with 25)."""
    materials = [Material(f"layer {i}", layer[2], layer[1]) for i, layer in enumerate(THREE_LAYERS)]
    ny = nx = 17
    boundaries = np.broadcast_to([0.0, 1.05, 2.95, 5.0], (ny, nx, 4)).copy()
    index = np.broadcast_to(np.arange(3, dtype=np.int16), (ny, nx, 3)).copy()
    volume = LayeredVolume(("a", "b", "c"), index, boundaries, (1.0, 1.0, 0.05))

    def response(engine):
        kappa, sigma_a, grid = engine.voxelise(volume, materials)
        return diffusion.point_response(kappa, sigma_a, grid, (8, 8))[0], grid.shape[0]

    fine, _ = response(Engine(simulation_z_mm=0.05, simulation_z_growth=1.0))
    graded, cells = response(Engine(simulation_z_mm=0.1, simulation_z_growth=1.15, simulation_z_max_mm=0.4))
    errors = {"graded": eq5(graded, fine).max()}
    for hz in (0.1, 0.2):
        errors[hz] = eq5(response(Engine(simulation_z_mm=hz, simulation_z_growth=1.0))[0], fine).max()
    assert cells < 5.0 / 0.2 and errors["graded"] < 3e-5
    assert errors[0.1] < errors[0.2] and errors["graded"] < 0.1 * errors[0.2]
