"""Probing: window sizing, decay lengths, patterns, and probed responses and gradients against one light at a time."""

import numpy as np
import pytest
from sssfab.diffusion import probing
from sssfab.diffusion import reference as diffusion
from sssfab.material import Material
from sssfab.volume import LayeredVolume, voxelise

MATERIALS = [
    Material("a", [0.05, 0.08, 0.1], [2.0, 1.6, 1.2]),
    Material("b", [0.02, 0.03, 0.04], [1.0, 0.9, 0.7]),
    Material("c", [0.6, 0.4, 0.8], [4.0, 3.0, 3.5]),
]


def layered(ny=32, nx=32, nz=8, thickness=2.0):
    """Three layers with smoothly varying boundaries; the right half has the absorbing material in the
    middle, the left half the translucent one."""
    y, x = np.mgrid[0:ny, 0:nx]
    first = 0.5 + 0.3 * np.sin(2 * np.pi * x / nx) * np.cos(np.pi * y / ny)
    second = first + 0.6 + 0.4 * np.cos(2 * np.pi * (x + y) / nx)
    boundaries = np.stack([np.zeros((ny, nx)), first, second, np.full((ny, nx), thickness)], axis=-1)
    materials = np.broadcast_to(np.array([0, 1, 2], dtype=np.int16), (ny, nx, 3)).copy()
    materials[:, nx // 2 :] = [0, 2, 1]
    volume = LayeredVolume(("a", "b", "c"), materials, boundaries, (1.0, 1.0, thickness / nz))
    kappa, sigma_a, hz = voxelise(volume, MATERIALS, nz)
    return kappa, sigma_a, diffusion.Grid((nz, ny, nx), (hz, 1.0, 1.0))


def heterogeneous(seed, shape):
    rng = np.random.default_rng(seed)
    return (rng.uniform(0.1, 0.4, shape + (3,)), rng.uniform(0.02, 0.1, shape + (3,)),
            diffusion.Grid(shape, (0.2, 1.0, 1.0)))


@pytest.fixture(scope="module")
def volume():
    return layered()


@pytest.fixture(scope="module")
def one_at_a_time(volume):
    """Every light's response over the whole grid, one light per solve (window 31 covers 32 x 32)."""
    kappa, sigma_a, grid = volume
    return probing.responses(kappa, sigma_a, grid, 31, spacing=32)


def test_the_window_of_a_flat_response():
    response = np.ones((9, 9))  # the energy beyond W around the centre is 1 - (2W + 1)^2 / 81
    assert probing.window_radius(response, (4, 4), 0.5) == 3
    assert probing.window_radius(response, (4, 4), 0.3) == 4
    assert probing.window_radius(response, (0, 0), 0.5) == 6  # (W + 1)^2 >= 40.5 in the corner
    with pytest.raises(ValueError, match="tolerance"):
        probing.window_radius(response, (4, 4), 0.0)


def test_one_light_per_pattern_is_the_reference():
    kappa, sigma_a, grid = heterogeneous(0, (6, 7, 8))
    reference = diffusion.responses(kappa, sigma_a, grid, 2)
    probed = probing.responses(kappa, sigma_a, grid, 2, spacing=8)
    np.testing.assert_allclose(probed, reference, rtol=1e-10, atol=1e-14)
    target = reference * (1 + 0.1 * np.random.default_rng(1).standard_normal(reference.shape))
    expected = diffusion.objective_and_gradient(kappa, sigma_a, grid, target)
    found = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=8)
    assert found[0] == pytest.approx(expected[0], rel=1e-12)
    for mine, theirs in zip(found[1:], expected[1:]):
        np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-12 * np.abs(theirs).max())


def test_a_pattern_source_is_the_sum_of_its_lights():
    kappa, sigma_a, grid = heterogeneous(5, (4, 6, 7))
    sources = diffusion.column_sources(kappa[..., 1], sigma_a[..., 1], grid, diffusion.Boundaries())
    group = probing.patterns((6, 7), 3)[:3]
    summed = probing._pattern_sources(sources, group)
    for column, lights in enumerate(group):
        np.testing.assert_array_equal(summed[:, column], diffusion.lights_rhs(sources, lights).sum(axis=1))


@pytest.mark.parametrize("shape, spacing", [((7, 10), 3), ((5, 5), 7)])
def test_patterns_partition_the_pixels_at_the_spacing(shape, spacing):
    lattices = probing.patterns(shape, spacing)
    assert np.array_equal(np.sort(np.concatenate(lattices)), np.arange(shape[0] * shape[1]))
    for lights in lattices:
        y, x = np.divmod(lights, shape[1])
        apart = np.maximum(np.abs(y[:, None] - y), np.abs(x[:, None] - x))
        assert np.all(apart[~np.eye(len(lights), dtype=bool)] >= spacing)


@pytest.mark.parametrize("shape, spacing, count", [((7, 10), 3, 4), ((5, 5), 7, 3), ((12, 9), 4, 8), ((6, 6), 2, 9)])
def test_pattern_runs_walk_every_pattern_once_one_pixel_at_a_time(shape, spacing, count):
    runs = probing.pattern_runs(shape, spacing, count)
    offsets = min(spacing, shape[0]) * min(spacing, shape[1])
    lengths = [len(run) for run in runs]
    assert len(runs) == min(count, offsets) and lengths == sorted(lengths, reverse=True)
    assert lengths[0] - lengths[-1] <= 1
    lights = [lights for run in runs for lights, _ in run]
    assert len(lights) == offsets
    assert np.array_equal(np.sort(np.concatenate(lights)), np.arange(shape[0] * shape[1]))
    for run in runs:
        assert run[0][1] is None
        for (before, _), (lights, shift) in zip(run, run[1:]):
            assert abs(shift[0]) + abs(shift[1]) == 1
            assert np.array_equal(np.divmod(lights[0], shape[1]), np.add(np.divmod(before[0], shape[1]), shift))


def test_a_warm_start_shifts_the_last_field_or_extrapolates_the_last_two():
    shape = (2, 3, 4)
    rng = np.random.default_rng(0)
    older, last = rng.standard_normal((2, np.prod(shape), 2))
    lights = np.array([0])

    def moved(field, dy, dx):
        out = np.zeros(shape)
        out[:, max(dy, 0) : shape[1] + min(dy, 0), max(dx, 0) : shape[2] + min(dx, 0)] = \
            field.reshape(shape)[:, max(-dy, 0) : shape[1] - max(dy, 0), max(-dx, 0) : shape[2] - max(dx, 0)]
        return out.ravel()

    step = [(lights, (0, 1)), (lights, (-1, 0))]
    guess = probing._warm_start([(step, last)], step, shape)
    np.testing.assert_array_equal(guess[:, 0], moved(last[:, 0], 0, 1))
    np.testing.assert_array_equal(guess[:, 1], moved(last[:, 1], -1, 0))
    last_step = [(lights, (0, 1)), (lights, (0, 1))]  # into the last fields the first run moved as now, the second not
    guess = probing._warm_start([(step, older), (last_step, last)], step, shape)
    np.testing.assert_allclose(guess[:, 0], 2 * moved(last[:, 0], 0, 1) - moved(moved(older[:, 0], 0, 1), 0, 1))
    np.testing.assert_array_equal(guess[:, 1], moved(last[:, 1], -1, 0))
    assert probing._warm_start([], step, shape) is None


def test_the_decay_length_is_that_of_a_line_of_light():
    """A row of columns lit at one end: far from the light the field falls by exp(-1/l) per pixel (pixels
    0.25 mm wide and 20 mm long in y, so that the side faces of the row take little)."""
    nz, nx = 8, 90
    grid = diffusion.Grid((nz, 1, nx), (0.25, 20.0, 0.25))
    kappa = np.broadcast_to([0.3, 0.2, 0.15], (nz, 1, nx, 3)).copy()
    sigma_a = np.broadcast_to([0.01, 0.02, 0.04], (nz, 1, nx, 3)).copy()
    kappa[: nz // 2] *= 0.5
    lengths = probing.decay_lengths(kappa, sigma_a, grid)
    assert np.all(lengths[0, 40] > 2.0)
    response, _ = diffusion.point_response(kappa, sigma_a, grid, (0, 0))
    measured = 1.0 / np.log(response[0, 40] / response[0, 41])
    np.testing.assert_allclose(measured, lengths[0, 40], rtol=1e-3)
    np.testing.assert_allclose(lengths[0, 1:-1], np.broadcast_to(lengths[0, 40], (nx - 2, 3)), rtol=1e-12)


def test_the_most_translucent_column_has_the_widest_window(volume):
    kappa, sigma_a, grid = volume
    y, x = probing.most_translucent_column(kappa, sigma_a, grid)
    assert x < grid.shape[2] // 2  # the half with the translucent middle layer
    chosen = probing.stack_window(kappa[:, y, x], sigma_a[:, y, x], grid.spacing)
    for other in [(0, 0), (16, 24)]:
        assert probing.stack_window(kappa[:, other[0], other[1]], sigma_a[:, other[0], other[1]],
                                    grid.spacing) <= chosen


@pytest.mark.parametrize("tolerance", [1e-2, 1e-3])
def test_a_stack_window_holds_all_but_the_tolerance(tolerance):
    kappa, sigma_a, grid = layered()
    column = (kappa[:, 10, 5], sigma_a[:, 10, 5])
    window = probing.stack_window(*column, grid.spacing, tolerance=tolerance)
    half = 3 * window
    wide = diffusion.Grid((grid.shape[0], 2 * half + 1, 2 * half + 1), grid.spacing)
    shape = wide.shape + (3,)
    response, _ = diffusion.point_response(np.broadcast_to(column[0][:, None, None], shape).copy(),
                                           np.broadcast_to(column[1][:, None, None], shape).copy(), wide,
                                           (half, half))
    total = response.sum(axis=(0, 1))
    beyond = [total - response[half - w : half + w + 1, half - w : half + w + 1].sum(axis=(0, 1))
              for w in (window - 1, window)]
    assert np.max(beyond[1] / total) <= tolerance < np.max(beyond[0] / total)


@pytest.mark.parametrize("tolerance, iterative", [(1e-2, False), (1e-3, False), (1e-2, True), (1e-3, True)])
def test_probed_responses_are_one_light_at_a_time_to_the_tolerance(volume, one_at_a_time, tolerance, iterative,
                                                                  monkeypatch):
    """The volume's window (measured: 6 and 9 pixels) holds all but the tolerance of every light's energy
    (measured: at most 0.39 and 0.17 of it beyond), and probing at spacing 2W + 1 reads each window to
    within the tolerance of the light's energy (measured: at most 0.28 and 0.12 of it with direct solves,
    0.30 and 0.71 with the multigrid's)."""
    kappa, sigma_a, grid = volume
    window = probing.volume_window(kappa, sigma_a, grid, tolerance=tolerance)
    assert probing.probing_spacing(kappa, sigma_a, grid, window, tolerance=tolerance) == 2 * window + 1
    assert 2 * window + 1 < grid.shape[2]  # some lights share a solve
    centre = one_at_a_time.shape[2] // 2
    exact = one_at_a_time[:, :, centre - window : centre + window + 1, centre - window : centre + window + 1]
    energy = one_at_a_time.sum(axis=(2, 3))
    assert np.all(energy - exact.sum(axis=(2, 3)) <= tolerance * energy)
    if iterative:  # the multigrid's solves, to a relative residual of SOLVE_FRACTION of the tolerance
        monkeypatch.setattr(diffusion, "DIRECT_SOLVE_CELLS", 0)
    probed = probing.responses(kappa, sigma_a, grid, window, spacing=2 * window + 1, tolerance=tolerance,
                               workers=2)
    assert np.all(np.abs(probed - exact).sum(axis=(2, 3)) <= tolerance * energy)


def test_the_probed_gradient_is_that_of_the_probed_objective():
    rng = np.random.default_rng(2)
    kappa, sigma_a, grid = heterogeneous(3, (5, 11, 12))
    target = diffusion.responses(kappa, sigma_a, grid, 2) * (1 + 0.1 * rng.standard_normal((11, 12, 5, 5, 3)))

    def objective(k, s):
        return probing.objective_and_gradient(k, s, grid, target, spacing=4)[0]  # windows overlap lights

    _, d_kappa, d_sigma = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=4)
    step = 1e-6
    for _ in range(4):
        direction_k = rng.standard_normal(kappa.shape) * kappa
        direction_s = rng.standard_normal(sigma_a.shape) * sigma_a
        numeric_k = (objective(kappa + step * direction_k, sigma_a)
                     - objective(kappa - step * direction_k, sigma_a)) / (2 * step)
        numeric_s = (objective(kappa, sigma_a + step * direction_s)
                     - objective(kappa, sigma_a - step * direction_s)) / (2 * step)
        assert np.sum(d_kappa * direction_k) == pytest.approx(numeric_k, rel=1e-4)
        assert np.sum(d_sigma * direction_s) == pytest.approx(numeric_s, rel=1e-4)


def test_the_probed_gradient_approaches_the_exact_one():
    """Measured: E within 5e-6, the gradients within 5e-5 (relative 2-norms) at tolerance 1e-2."""
    kappa, sigma_a, grid = layered(20, 20)
    window = probing.volume_window(kappa, sigma_a, grid, tolerance=1e-2)
    exact = probing.responses(kappa, sigma_a, grid, window, spacing=20)
    target = exact * (1 + 0.1 * np.random.default_rng(4).standard_normal(exact.shape))
    reference = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=20)
    probed = probing.objective_and_gradient(kappa, sigma_a, grid, target, tolerance=1e-2)
    assert probing.probing_spacing(kappa, sigma_a, grid, window, tolerance=1e-2) < 20
    assert probed[0] == pytest.approx(reference[0], rel=1e-2)
    for mine, theirs in zip(probed[1:], reference[1:]):
        assert np.linalg.norm(mine - theirs) <= 1e-2 * np.linalg.norm(theirs)


def test_adjoint_solves_start_from_the_previous_patterns_and_keep_the_gradient(monkeypatch):
    """With the multigrid's solves (workers 1: each pattern's forward solve, then its adjoint one), every adjoint
    solve after a run's first starts from a guess, they take fewer iterations than from 0, and the gradient is
    the one of direct solves to the solves' accuracy."""
    from sssfab.diffusion import multigrid

    kappa, sigma_a, grid = layered(24, 24)
    exact = probing.responses(kappa, sigma_a, grid, 3, spacing=24)
    target = exact * (1 + 0.1 * np.random.default_rng(6).standard_normal(exact.shape))
    direct = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=8, tolerance=1e-3)
    monkeypatch.setattr(diffusion, "DIRECT_SOLVE_CELLS", 0)
    original = multigrid.ColumnMultigrid.solve
    calls = []

    def spy(self, rhs, tolerance, max_iterations=multigrid.MAX_ITERATIONS, initial=None):
        x, iterations = original(self, rhs, tolerance, max_iterations, initial)
        calls.append((initial is not None, int(iterations.sum())))
        return x, iterations

    monkeypatch.setattr(multigrid.ColumnMultigrid, "solve", spy)
    warm = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=8, tolerance=1e-3)
    adjoint = calls[1::2]  # one worker walks its runs in step: one cold step per channel
    assert sum(started for started, _ in adjoint) == len(adjoint) - 3
    assert warm[0] == pytest.approx(direct[0], rel=1e-4)
    for mine, theirs in zip(warm[1:], direct[1:]):
        assert np.linalg.norm(mine - theirs) <= 1e-3 * np.linalg.norm(theirs)
    calls.clear()
    monkeypatch.setattr(probing, "_warm_start", lambda *args: None)
    probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=8, tolerance=1e-3)
    assert sum(n for _, n in adjoint) < sum(n for _, n in calls[1::2])


def test_grey_channels_share_their_solves_and_keep_their_own_targets():
    """Channels of equal kappa and sigma_a are solved once; each channel's result equals that of the same
    channel computed alone (as channel 0 of a volume whose other channels differ)."""
    rng = np.random.default_rng(5)
    kappa, sigma_a, grid = heterogeneous(6, (4, 9, 10))
    grey_kappa = np.repeat(kappa[..., :1], 3, axis=-1)
    grey_sigma = np.repeat(sigma_a[..., :1], 3, axis=-1)
    assert probing.channel_groups(grey_kappa, grey_sigma) == [[0, 1, 2]]
    assert probing.channel_groups(kappa, sigma_a) == [[0], [1], [2]]
    mixed_kappa, mixed_sigma = grey_kappa.copy(), grey_sigma.copy()
    mixed_kappa[..., 1:] *= [1.2, 0.9]
    assert probing.channel_groups(mixed_kappa, mixed_sigma) == [[0], [1], [2]]
    responses = probing.responses(grey_kappa, grey_sigma, grid, 2, spacing=5)
    alone = probing.responses(mixed_kappa, mixed_sigma, grid, 2, spacing=5)[..., 0]
    for c in range(3):
        assert np.array_equal(responses[..., c], alone)
    target = responses * (1 + 0.1 * rng.standard_normal(responses.shape))
    energy, d_kappa, d_sigma = probing.objective_and_gradient(grey_kappa, grey_sigma, grid, target, spacing=5)
    energies = []
    for c in range(3):
        own = target.copy()
        own[..., 0] = target[..., c]
        own[..., 1:] = alone[..., None]  # channels 1 and 2 of the mixed volume: any target will do
        single, k_single, s_single = probing.objective_and_gradient(mixed_kappa, mixed_sigma, grid, own, spacing=5)
        np.testing.assert_allclose(d_kappa[..., c], k_single[..., 0], rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(d_sigma[..., c], s_single[..., 0], rtol=1e-9, atol=1e-14)
        energies.append(np.sum((responses[..., c] - target[..., c]) ** 2))
    assert energy == pytest.approx(np.sum(energies) * grid.pixel_area**2, rel=1e-9)


def test_tied_channels_get_the_sum_of_their_gradients_from_one_adjoint():
    """Channels 1 and 2 equal, channel 0 not: the tied gradient [..., 2] is channel 0's and the sum of 1 and 2."""
    rng = np.random.default_rng(6)
    kappa, sigma_a, grid = heterogeneous(7, (4, 9, 10))
    kappa[..., 2], sigma_a[..., 2] = kappa[..., 1], sigma_a[..., 1]
    assert probing.channel_groups(kappa, sigma_a) == [[0], [1, 2]]
    target = probing.responses(kappa, sigma_a, grid, 2, spacing=5)
    target *= 1 + 0.1 * rng.standard_normal(target.shape)
    energy, d_kappa, d_sigma = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=5)
    tied = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=5, tied=True, workers=2)
    assert tied[0] == pytest.approx(energy, rel=1e-12)
    for mine, channels in zip(tied[1:], (d_kappa, d_sigma)):
        assert mine.shape == kappa.shape[:-1] + (2,)
        expected = np.stack([channels[..., 0], channels[..., 1] + channels[..., 2]], axis=-1)
        np.testing.assert_allclose(mine, expected, rtol=1e-6, atol=1e-9 * np.abs(expected).max())
