"""The OpenCL diffusion solver against the float64 reference: operator, solves, responses, gradient, devices."""

import numpy as np
import pyopencl as cl
import pytest
import scipy.sparse
import scipy.sparse.linalg
from sssfab.diffusion import multigrid, probing
from sssfab.diffusion import opencl as diffusion_cl
from sssfab.diffusion import reference as diffusion


def _has_platform() -> bool:
    try:
        return bool(cl.get_platforms())
    except cl.Error:
        return False


pytestmark = pytest.mark.skipif(not _has_platform(),
                                reason="no OpenCL platform (pocl-binary-distribution or a GPU driver)")

BOUNDARIES = [diffusion.Boundaries(), diffusion.Boundaries(1.4, bottom="air", sides="air")]


@pytest.fixture(autouse=True)
def default_device(monkeypatch):
    monkeypatch.delenv(diffusion_cl.DEVICE_VARIABLE, raising=False)
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)


@pytest.fixture
def double():
    if not diffusion_cl.supports_double(diffusion_cl.opencl_device()):
        pytest.skip("the default OpenCL device lacks cl_khr_fp64")
    return "double"


GRADED_CELLS = (0.08, 0.1, 0.14, 0.2, 0.3, 0.45)  # mm, top first


def heterogeneous(seed, shape=(6, 7, 8), spacing=(0.15, 0.9, 1.1), z_cells=None):
    """A random volume; ``z_cells``: on the graded grid of those depths instead of ``spacing[0]``."""
    rng = np.random.default_rng(seed)
    grid = (diffusion.Grid(shape, spacing) if z_cells is None
            else diffusion.Grid.graded(z_cells, shape[1], shape[2], spacing[1], spacing[2]))
    kappa = rng.uniform(0.1, 0.4, shape + (3,))
    sigma_a = rng.uniform(0.005, 0.05, shape + (3,))
    return rng, grid, kappa, sigma_a


def noisy_target(rng, kappa, sigma_a, grid, window):
    reference = diffusion.responses(kappa, sigma_a, grid, window)
    return reference * (1 + 0.1 * rng.standard_normal(reference.shape))


def max_relative(value, reference):
    """Largest |value - reference| / |reference| over the entries where the reference is non-zero."""
    nonzero = reference != 0
    return float(np.max(np.abs(value[nonzero] - reference[nonzero]) / np.abs(reference[nonzero])))


@pytest.mark.parametrize("z_cells", [None, GRADED_CELLS], ids=["uniform", "graded"])
@pytest.mark.parametrize("rows", [False, True], ids=["cells", "rows"])
@pytest.mark.parametrize("boundaries", BOUNDARIES)
def test_operator_apply_equals_the_reference_matrix(double, boundaries, rows, z_cells):
    """Both stencil layouts (one work item per cell or per row), whichever the device would use."""
    rng, grid, kappa, sigma_a = heterogeneous(0, z_cells=z_cells)
    channels = np.array([0, 1, 2, 2, 0])
    vectors = rng.standard_normal((len(channels),) + grid.shape)
    solver = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, boundaries, precision=double)
    solver.stencil_rows = rows
    applied = solver.apply(vectors, channels)
    for b, c in enumerate(channels):
        matrix = diffusion.Operator(kappa[..., c], sigma_a[..., c], grid, boundaries).matrix
        exact = matrix @ vectors[b].ravel()
        scale = abs(matrix) @ np.abs(vectors[b].ravel())  # the rounding error bound's scale
        assert np.all(np.abs(applied[b].ravel() - exact) <= 1e-12 * scale)


def test_batched_cg_takes_the_iterations_of_scipy_cg_with_the_column_preconditioner(double):
    rng, grid, kappa, sigma_a = heterogeneous(1, shape=(10, 9, 9), spacing=(0.1, 1.0, 1.0))
    channels = np.array([0, 1, 2, 1])
    rhs = rng.standard_normal((len(channels),) + grid.shape)
    rhs[3] = 0.0
    solver = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double, preconditioner="columns")
    solution, iterations = solver.solve(rhs, channels)
    plane = grid.shape[1] * grid.shape[2]
    for b, c in enumerate(channels[:3]):
        matrix = diffusion.Operator(kappa[..., c], sigma_a[..., c], grid, diffusion.Boundaries()).matrix.tocoo()
        same_column = matrix.row % plane == matrix.col % plane
        columns = scipy.sparse.csc_matrix(
            (matrix.data[same_column], (matrix.row[same_column], matrix.col[same_column])), shape=matrix.shape)
        preconditioner = scipy.sparse.linalg.LinearOperator(matrix.shape, scipy.sparse.linalg.splu(columns).solve)
        steps = []
        scipy.sparse.linalg.cg(matrix.tocsr(), rhs[b].ravel(), rtol=diffusion.CG_TOLERANCE, atol=0.0, M=preconditioner,
                               callback=steps.append)
        assert abs(int(iterations[b]) - len(steps)) <= 1
        exact = scipy.sparse.linalg.spsolve(matrix.tocsc(), rhs[b].ravel())
        assert np.max(np.abs(solution[b].ravel() - exact)) < 1e-8 * np.max(np.abs(exact))
    assert iterations[3] == 0 and np.all(solution[3] == 0)


def _cycle(solver, vectors, channels):
    """The OpenCL V-cycle applied to vectors [n, nz, ny, nx] (float64 on the host)."""
    c = solver.compute
    r, out = c.to_device(vectors), c.zeros(vectors.shape)
    active = c.integers(np.ones(len(vectors)))
    solver._precondition(r, out, c.integers(channels), active)
    return out.get().astype(np.float64)


@pytest.mark.parametrize("shape", [(8, 16, 13), (5, 1, 7), (6, 11, 1), (4, 1, 1)])
def test_the_opencl_v_cycle_equals_the_reference_cycle_down_to_one_column(double, shape, monkeypatch):
    """The same cycle as sssfab.diffusion.multigrid's (float32, zebra sweeps, 2 x 2 coarsening), when that one too
    recurses down to a single column instead of solving a coarse grid directly; odd sizes and thin grids."""
    rng, grid, kappa, sigma_a = heterogeneous(4, shape=shape, spacing=(0.1, 1.0, 1.0))
    solver = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double)
    channels = np.array([2, 0, 1])
    vectors = rng.standard_normal((len(channels),) + grid.shape)
    cycled = _cycle(solver, vectors, channels)
    monkeypatch.setattr(multigrid, "COARSEST_COLUMNS", 1)
    for b, c in enumerate(channels):
        matrix = diffusion.Operator(kappa[..., c], sigma_a[..., c], grid, diffusion.Boundaries()).matrix
        expected = multigrid.ColumnMultigrid(matrix, grid.shape).precondition(vectors[b].ravel())
        assert np.max(np.abs(cycled[b].ravel() - expected)) < 1e-5 * np.max(np.abs(expected))


def test_the_opencl_v_cycle_is_symmetric_positive_definite(double):
    """u . B v = v . B u and v . B v > 0: what conjugate gradients need of a preconditioner."""
    rng, grid, kappa, sigma_a = heterogeneous(5, shape=(7, 12, 10), spacing=(0.1, 1.0, 1.0))
    solver = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double)
    for c in range(3):
        u, v = rng.standard_normal((2,) + grid.shape)
        bu, bv = _cycle(solver, np.stack([u, v]), np.array([c, c]))
        assert abs(np.vdot(u, bv) - np.vdot(v, bu)) < 1e-5 * np.sqrt(np.vdot(u, bu) * np.vdot(v, bv))
        assert np.vdot(u, bu) > 0 and np.vdot(v, bv) > 0


@pytest.mark.parametrize("z_cells", [None, GRADED_CELLS], ids=["uniform", "graded"])
def test_multigrid_cg_solves_in_few_iterations_where_column_jacobi_needs_many(double, z_cells):
    """On a translucent volume (light spreads laterally far beyond a column) of 40 x 36 columns."""
    rng, grid, kappa, sigma_a = heterogeneous(6, shape=(6, 40, 36), spacing=(0.1, 1.0, 1.0), z_cells=z_cells)
    kappa, sigma_a = 10.0 * kappa, 0.2 * sigma_a
    channels = np.array([0, 1, 2])
    rhs = rng.standard_normal((len(channels),) + grid.shape)
    solution, iterations = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double).solve(rhs, channels)
    _, column_iterations = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double,
                                                        preconditioner="columns").solve(rhs, channels)
    assert np.all(iterations <= 12) and np.all(column_iterations > 3 * iterations)  # measured: 9 to 10 and 48 to 69
    for b, c in enumerate(channels):
        matrix = diffusion.Operator(kappa[..., c], sigma_a[..., c], grid, diffusion.Boundaries()).matrix
        exact = scipy.sparse.linalg.spsolve(matrix.tocsc(), rhs[b].ravel())
        assert np.max(np.abs(solution[b].ravel() - exact)) < 1e-8 * np.max(np.abs(exact))


def test_the_solver_refuses_an_unknown_preconditioner_and_a_bad_tolerance(double):
    _, grid, kappa, sigma_a = heterogeneous(0)
    with pytest.raises(ValueError, match="preconditioner"):
        diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double, preconditioner="jacobi")
    with pytest.raises(ValueError, match="tolerance"):
        diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double, tolerance=0.0)


@pytest.mark.parametrize("boundaries", BOUNDARIES)
def test_responses_agree_with_the_reference(double, boundaries):
    _, grid, kappa, sigma_a = heterogeneous(2)
    reference = diffusion.responses(kappa, sigma_a, grid, 2, boundaries)
    local = diffusion_cl.responses(kappa, sigma_a, grid, 2, boundaries, precision=double)
    assert np.all(local[reference == 0] == 0)  # the window entries outside the grid
    assert max_relative(local, reference) < 1e-4  # measured: 4.8e-9


def test_responses_are_reciprocal(double):
    _, grid, kappa, sigma_a = heterogeneous(3)
    window = 2
    local = diffusion_cl.responses(kappa, sigma_a, grid, window, precision=double)
    _, ny, nx = grid.shape
    forth, back = [], []
    for y in range(ny):
        for x in range(nx):
            for dy in range(-window, window + 1):
                for dx in range(-window, window + 1):
                    if 0 <= y + dy < ny and 0 <= x + dx < nx:
                        forth.append(local[y, x, dy + window, dx + window])
                        back.append(local[y + dy, x + dx, window - dy, window - dx])
    assert max_relative(np.array(back), np.array(forth)) < 1e-6


def test_the_column_gains_reach_the_device(double):
    """Sources with column gains (:mod:`sssfab.diffusion.normalisation`): E and its gradient as the reference's."""
    rng, grid, kappa, sigma_a = heterogeneous(4)
    target = noisy_target(rng, kappa, sigma_a, grid, 2)
    gains = rng.uniform(0.9, 1.1, grid.shape[1:] + (3,))
    total, d_kappa, d_sigma = diffusion_cl.objective_and_gradient(kappa, sigma_a, grid, target, precision=double,
                                                                  gains=gains)
    expected = diffusion.objective_and_gradient(kappa, sigma_a, grid, target, gains=gains)
    assert total == pytest.approx(expected[0], rel=1e-4)
    assert total != pytest.approx(diffusion.objective_and_gradient(kappa, sigma_a, grid, target)[0], rel=1e-3)
    np.testing.assert_allclose(d_kappa, expected[1], rtol=1e-4)
    np.testing.assert_allclose(d_sigma, expected[2], rtol=1e-4)


@pytest.mark.parametrize("z_cells", [None, GRADED_CELLS], ids=["uniform", "graded"])
def test_objective_and_gradient_agree_with_the_reference(double, z_cells):
    rng, grid, kappa, sigma_a = heterogeneous(4, z_cells=z_cells)
    target = noisy_target(rng, kappa, sigma_a, grid, 2)
    total, d_kappa, d_sigma = diffusion_cl.objective_and_gradient(kappa, sigma_a, grid, target, precision=double)
    reference_total, reference_kappa, reference_sigma = diffusion.objective_and_gradient(kappa, sigma_a, grid, target)
    assert total == pytest.approx(reference_total, rel=1e-4)
    np.testing.assert_allclose(d_kappa, reference_kappa, rtol=1e-4)  # measured: 4.8e-9 per entry
    np.testing.assert_allclose(d_sigma, reference_sigma, rtol=1e-4)  # measured: 2.4e-8 per entry


@pytest.mark.parametrize("per_batch", [1, 7])  # 7: the last of the batches of 30 patterns is smaller
@pytest.mark.parametrize("spacing", [None, 2])
def test_patterns_split_over_many_batches_give_the_same_results(double, monkeypatch, spacing, per_batch):
    rng, grid, kappa, sigma_a = heterogeneous(5, shape=(4, 5, 6))
    target = noisy_target(rng, kappa, sigma_a, grid, 1)
    whole = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double)
    if whole.compute.device.type & cl.device_type.CPU:
        assert whole._patterns_per_batch(5, 30) == diffusion_cl.CPU_PATTERNS_PER_BATCH
        monkeypatch.setattr(diffusion_cl, "CPU_PATTERNS_PER_BATCH", 30)
    assert whole._patterns_per_batch(5, 30) == 30
    one_batch = whole.responses(1, spacing), whole.objective_and_gradient(target, spacing)
    if per_batch == 1:
        monkeypatch.setattr(diffusion_cl, "MEMORY_FRACTION", 1e-12)  # one pattern (of each channel) per batch
    else:
        monkeypatch.setattr(diffusion_cl.DiffusionSolver, "_patterns_per_batch",
                            lambda self, vectors, n_patterns: min(n_patterns, per_batch))
    split = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double)
    assert split._patterns_per_batch(5, 30) == per_batch
    np.testing.assert_allclose(split.responses(1, spacing), one_batch[0], rtol=1e-12)
    total, d_kappa, d_sigma = split.objective_and_gradient(target, spacing)
    assert total == pytest.approx(one_batch[1][0], rel=1e-12)
    np.testing.assert_allclose(d_kappa, one_batch[1][1], rtol=1e-9)
    np.testing.assert_allclose(d_sigma, one_batch[1][2], rtol=1e-9)


def test_single_precision_agrees_to_about_1e_3():
    rng, grid, kappa, sigma_a = heterogeneous(6)
    target = noisy_target(rng, kappa, sigma_a, grid, 2)
    reference = diffusion.responses(kappa, sigma_a, grid, 2)
    local = diffusion_cl.responses(kappa, sigma_a, grid, 2, precision="single")
    assert max_relative(local, reference) < 2e-3  # measured: 5.5e-5
    total, d_kappa, d_sigma = diffusion_cl.objective_and_gradient(kappa, sigma_a, grid, target, precision="single")
    reference_total, reference_kappa, reference_sigma = diffusion.objective_and_gradient(kappa, sigma_a, grid, target)
    assert total == pytest.approx(reference_total, rel=1e-4)  # measured: 7e-8
    for value, exact in ((d_kappa, reference_kappa), (d_sigma, reference_sigma)):
        assert np.max(np.abs(value - exact)) < 1e-3 * np.max(np.abs(exact))  # measured: at most 3.1e-6


def max_gradient_error(value, exact):
    """Largest |value - exact| as a fraction of the largest |exact|."""
    return float(np.max(np.abs(value - exact)) / np.max(np.abs(exact)))


# Window 2: windows of a pattern's lights are disjoint at spacing 5 and overlap at spacing 3.
@pytest.mark.parametrize("spacing", [3, 5])
@pytest.mark.parametrize("boundaries", BOUNDARIES)
def test_probed_responses_agree_with_the_probing_reference(double, boundaries, spacing):
    _, grid, kappa, sigma_a = heterogeneous(8)
    reference = probing.responses(kappa, sigma_a, grid, 2, boundaries, spacing=spacing)
    local = diffusion_cl.responses(kappa, sigma_a, grid, 2, boundaries, spacing=spacing, precision=double)
    assert np.all(local[reference == 0] == 0)
    assert max_relative(local, reference) < 1e-6  # measured: at most 4.9e-9
    # The probed responses hold the pattern's other lights: far from those of one light per solve.
    assert max_relative(diffusion.responses(kappa, sigma_a, grid, 2, boundaries), reference) > 0.1


@pytest.mark.parametrize("spacing", [3, 5])
def test_probed_objective_and_gradient_agree_with_the_probing_reference(double, spacing):
    rng, grid, kappa, sigma_a = heterogeneous(9)
    target = noisy_target(rng, kappa, sigma_a, grid, 2)
    total, d_kappa, d_sigma = diffusion_cl.objective_and_gradient(kappa, sigma_a, grid, target, spacing=spacing,
                                                                  precision=double)
    reference = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=spacing)
    assert total == pytest.approx(reference[0], rel=1e-6)  # measured: at most 2.6e-11
    assert max_gradient_error(d_kappa, reference[1]) < 1e-5  # measured: 1.8e-10
    assert max_gradient_error(d_sigma, reference[2]) < 1e-5  # measured: 1.6e-10


def test_equal_channels_share_forward_solves_and_keep_the_probed_gradient(double):
    rng, grid, kappa, sigma_a = heterogeneous(10)
    kappa[..., 1], sigma_a[..., 1] = kappa[..., 0], sigma_a[..., 0]
    target = noisy_target(rng, kappa, sigma_a, grid, 2)
    solver = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double)
    assert solver.channel_groups == [[0, 1], [2]]  # channel 1's fields are copied from channel 0's
    reference = probing.responses(kappa, sigma_a, grid, 2, spacing=3)
    assert max_relative(solver.responses(2, spacing=3), reference) < 1e-6
    total, d_kappa, d_sigma = solver.objective_and_gradient(target, spacing=3)
    expected = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=3)
    assert total == pytest.approx(expected[0], rel=1e-6)  # measured: 2e-12
    assert max_gradient_error(d_kappa, expected[1]) < 1e-5  # measured: 2.3e-10
    assert max_gradient_error(d_sigma, expected[2]) < 1e-5


@pytest.mark.parametrize("spacing", [3, 5])
def test_probed_single_precision_agrees_to_about_1e_3(spacing):
    rng, grid, kappa, sigma_a = heterogeneous(9)
    target = noisy_target(rng, kappa, sigma_a, grid, 2)
    reference = probing.responses(kappa, sigma_a, grid, 2, spacing=spacing)
    local = diffusion_cl.responses(kappa, sigma_a, grid, 2, spacing=spacing, precision="single")
    assert max_relative(local, reference) < 1e-3  # measured: at most 6.8e-5
    total, d_kappa, d_sigma = diffusion_cl.objective_and_gradient(kappa, sigma_a, grid, target, spacing=spacing,
                                                                  precision="single")
    expected = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=spacing)
    assert total == pytest.approx(expected[0], rel=1e-3)  # measured: at most 8.6e-7
    assert max_gradient_error(d_kappa, expected[1]) < 1e-3  # measured: 6.5e-6
    assert max_gradient_error(d_sigma, expected[2]) < 1e-3  # measured: 4.7e-6


@pytest.mark.parametrize("spacing", [0, 2.5, True])
def test_a_bad_spacing_is_named_in_the_error(spacing):
    _, grid, kappa, sigma_a = heterogeneous(7, shape=(2, 2, 2))
    with pytest.raises(ValueError, match="spacing"):
        diffusion_cl.responses(kappa, sigma_a, grid, 1, spacing=spacing)


def test_precision_must_be_double_or_single():
    _, grid, kappa, sigma_a = heterogeneous(7, shape=(2, 2, 2))
    with pytest.raises(ValueError, match="precision"):
        diffusion_cl.responses(kappa, sigma_a, grid, 1, precision="half")


def test_the_device_is_chosen_by_the_environment(monkeypatch):
    platforms = cl.get_platforms()
    last = len(platforms) - 1
    wanted = platforms[last].get_devices()[-1]
    monkeypatch.setenv(diffusion_cl.DEVICE_VARIABLE, f"{last}:{len(platforms[last].get_devices()) - 1}")
    assert diffusion_cl.opencl_device() == wanted
    assert diffusion_cl.compute_for().device == wanted
    monkeypatch.delenv(diffusion_cl.DEVICE_VARIABLE)
    monkeypatch.setenv("PYOPENCL_CTX", f"{last}:{len(platforms[last].get_devices()) - 1}")
    assert diffusion_cl.opencl_device() == wanted
    monkeypatch.setenv(diffusion_cl.DEVICE_VARIABLE, "0:0")  # the project's variable comes first
    assert diffusion_cl.opencl_device() == platforms[0].get_devices()[0]


@pytest.mark.parametrize("value", ["9:0", "0:99", "gpu", "0"])
def test_a_bad_device_variable_is_named_in_the_error(monkeypatch, value):
    monkeypatch.setenv(diffusion_cl.DEVICE_VARIABLE, value)
    with pytest.raises(ValueError, match=f"{diffusion_cl.DEVICE_VARIABLE}='{value}'.*platform:device"):
        diffusion_cl.opencl_device()


def test_stencil_throughput_reports_consistent_rates():
    shape, n_batch = (4, 5, 6), 2
    result = diffusion_cl.stencil_throughput(shape, n_batch, repeats=3)
    itemsize = 8 if result["precision"] == "double" else 4
    assert result["bytes_per_apply"] == itemsize * 120 * (2 * n_batch + 4 * n_batch)
    assert result["gb_per_s"] == pytest.approx(result["bytes_per_apply"] / result["seconds_per_apply"] / 1e9)
    assert result["vector_applies_per_s"] == pytest.approx(n_batch * result["applies_per_s"])
    assert result["layout"] in ("cells", "rows")


def test_tied_channels_sum_their_adjoints_as_the_probing_reference(double):
    rng, grid, kappa, sigma_a = heterogeneous(11)
    kappa[..., 2], sigma_a[..., 2] = kappa[..., 0], sigma_a[..., 0]
    target = noisy_target(rng, kappa, sigma_a, grid, 2)
    solver = diffusion_cl.DiffusionSolver(kappa, sigma_a, grid, precision=double)
    assert solver.channel_groups == [[0, 2], [1]]
    total, d_kappa, d_sigma = solver.objective_and_gradient(target, spacing=3, tied=True)
    expected = probing.objective_and_gradient(kappa, sigma_a, grid, target, spacing=3, tied=True)
    assert d_kappa.shape == d_sigma.shape == kappa.shape[:-1] + (2,)
    assert total == pytest.approx(expected[0], rel=1e-6)
    assert max_gradient_error(d_kappa, expected[1]) < 1e-5
    assert max_gradient_error(d_sigma, expected[2]) < 1e-5
