"""The column multigrid: the stencil it reads, its layout, its V-cycle, and conjugate gradients with it."""

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg
from sssfab.diffusion import multigrid
from sssfab.diffusion import reference as diffusion

BOUNDARIES = [diffusion.Boundaries(), diffusion.Boundaries(1.4, bottom="air", sides="air")]


def operator(shape, spacing=(0.1, 1.0, 1.0), seed=None, boundaries=diffusion.Boundaries()):
    """The diffusion operator of a homogeneous (seed None) or random heterogeneous grid."""
    if seed is None:
        kappa = np.full(shape, 1.0 / (3.0 * 2.02))
        sigma_a = np.full(shape, 0.02)
    else:
        rng = np.random.default_rng(seed)
        kappa = np.exp(rng.uniform(np.log(0.05), np.log(0.5), shape))  # a 10:1 contrast from cell to cell
        sigma_a = rng.uniform(0.002, 0.3, shape)
    return diffusion.Operator(kappa, sigma_a, diffusion.Grid(shape, spacing), boundaries)


def top_lights(op, count, seed=0):
    """Right-hand sides [n_cells, count] of lights on random top pixels."""
    rng = np.random.default_rng(seed)
    return diffusion.lights_rhs(op, rng.choice(op.grid.shape[1] * op.grid.shape[2], count, replace=False))


@pytest.mark.parametrize("shape", [(5, 7, 6), (4, 1, 9), (1, 6, 5)])
def test_the_stencil_rebuilds_the_operator_matrix(shape):
    op = operator(shape, seed=0)
    stencil = multigrid.Stencil.from_matrix(op.matrix, shape)
    assert abs(stencil.to_matrix() - op.matrix).max() == 0
    np.testing.assert_allclose(stencil.own().ravel(), op.matrix @ np.ones(op.kappa.size), rtol=1e-12, atol=1e-15)


def test_a_matrix_off_the_stencil_is_refused():
    shape = (3, 4, 5)
    matrix = operator(shape, seed=0).matrix.tolil()
    matrix[0, 7] = matrix[7, 0] = -0.1  # (0, 0, 0) and (0, 1, 2) are not neighbours
    with pytest.raises(ValueError, match="7-point"):
        multigrid.Stencil.from_matrix(matrix.tocsr(), shape)
    with pytest.raises(ValueError, match="grid"):
        multigrid.Stencil.from_matrix(matrix.tocsr(), (3, 5, 5))
    matrix[0, 1] = -0.5
    with pytest.raises(ValueError, match="symmetric"):
        multigrid.Stencil.from_matrix(matrix.tocsr(), shape)


def test_the_coarse_stencil_of_a_homogeneous_grid_is_its_rediscretisation():
    """Merging 2 x 2 columns of 1 x 1 mm gives the operator of 2 x 2 mm columns, but for the side faces
    (the merged cells keep the fine faces' boundary conductances)."""
    fine = multigrid.Stencil.from_matrix(operator((6, 8, 10)).matrix, (6, 8, 10))
    coarse = fine.coarsened()
    direct = multigrid.Stencil.from_matrix(operator((6, 4, 5), (0.1, 2.0, 2.0)).matrix, (6, 4, 5))
    for name in ("z", "y", "x"):
        np.testing.assert_allclose(getattr(coarse, name), getattr(direct, name), rtol=1e-12)
    np.testing.assert_allclose(coarse.diagonal[:, 1:-1, 1:-1], direct.diagonal[:, 1:-1, 1:-1], rtol=1e-12)


@pytest.mark.parametrize("columns", [(6, 8), (7, 5), (1, 3)])
def test_the_sublattice_layout_round_trips_and_merging_sums_blocks(columns):
    rng = np.random.default_rng(1)
    values = rng.standard_normal((2, 3) + columns)
    quad = multigrid.to_sublattices(values)
    assert quad.shape == (2, 3, 4, (columns[0] + 1) // 2, (columns[1] + 1) // 2)
    np.testing.assert_array_equal(multigrid.from_sublattices(quad, columns), values)
    np.testing.assert_allclose(quad.sum(axis=2), multigrid.merge_columns(values), rtol=1e-14)
    assert np.sum(quad) == pytest.approx(np.sum(values))


@pytest.mark.parametrize("shape", [(5, 9, 7), (3, 12, 12)])
def test_the_pull_of_the_lateral_neighbours_is_the_matrix_off_its_columns(shape):
    op = operator(shape, seed=2)
    stencil = multigrid.Stencil.from_matrix(op.matrix, shape)
    lateral = multigrid.Stencil(np.zeros(shape), np.zeros_like(stencil.z), stencil.y, stencil.x).to_matrix()
    level = multigrid.Level(stencil)
    vectors = np.random.default_rng(3).standard_normal((2,) + shape)
    quad = multigrid.to_sublattices(vectors)
    pulled = np.empty_like(quad)
    pulled[:, :, multigrid.RED] = level.pull(multigrid.RED, quad)
    pulled[:, :, multigrid.BLACK] = level.pull(multigrid.BLACK, quad)
    exact = -(lateral @ vectors.reshape(2, -1).T).T.reshape(vectors.shape)
    np.testing.assert_allclose(multigrid.from_sublattices(pulled, shape[1:]), exact, rtol=1e-6,
                               atol=1e-6 * np.abs(exact).max())  # conductances in single precision


@pytest.mark.parametrize("boundaries", BOUNDARIES)
def test_the_v_cycle_is_symmetric_and_positive_definite(boundaries):
    shape = (8, 23, 21)  # odd sizes: padded sublattices on every level
    op = operator(shape, (0.1, 1.0, 1.0), seed=4, boundaries=boundaries)
    cycle = multigrid.ColumnMultigrid(op.matrix, shape).linear_operator()
    rng = np.random.default_rng(5)
    u, w = rng.standard_normal((2, op.kappa.size))
    assert u @ cycle.matvec(w) == pytest.approx(w @ cycle.matvec(u), rel=1e-5)  # in single precision
    block = rng.standard_normal((op.kappa.size, 6))
    assert np.all(np.einsum("ij,ij->j", block, cycle.matmat(block)) > 0)
    np.testing.assert_allclose(cycle.matmat(block)[:, 2], cycle.matvec(block[:, 2]), rtol=1e-6)


@pytest.mark.parametrize("seed", [None, 6])
def test_iterations_stay_few_under_refinement(seed):
    """The same 1.2 x 12 x 12 mm block at 1, 2 and 4 times the resolution, cells 10 times thinner than wide,
    to relative residuals of 1e-4 and 1e-10 (measured: 3, 4, 4 and 8, 10, 11 iterations homogeneous,
    3, 4, 4 and 7, 10, 11 for random cells of 10:1 contrast)."""
    for tolerance, most in ((1e-4, 5), (1e-10, 12)):
        counts = []
        for refine in (1, 2, 4):
            shape = (12 * refine,) * 3
            op = operator(shape, (0.1 / refine, 1.0 / refine, 1.0 / refine), seed)
            _, iterations = multigrid.ColumnMultigrid(op.matrix, shape).solve(top_lights(op, 2), tolerance)
            counts.append(int(iterations.max()))
        assert max(counts) <= most
        assert all(abs(later - earlier) <= 3 for earlier, later in zip(counts, counts[1:]))


@pytest.mark.parametrize("boundaries", BOUNDARIES)
def test_the_solve_matches_the_direct_solve(boundaries):
    shape = (12, 19, 22)
    op = operator(shape, seed=7, boundaries=boundaries)
    rhs = np.concatenate([top_lights(op, 5), np.zeros((op.kappa.size, 1)),
                          np.random.default_rng(8).standard_normal((op.kappa.size, 1))], axis=1)
    solution, iterations = multigrid.ColumnMultigrid(op.matrix, shape).solve(rhs, 1e-10)
    exact = scipy.sparse.linalg.splu(op.matrix.tocsc()).solve(rhs)
    residual = np.linalg.norm(rhs - op.matrix @ solution, axis=0)
    assert np.all(residual[:5] <= 1e-10 * np.linalg.norm(rhs[:, :5], axis=0))
    assert iterations[5] == 0 and np.all(solution[:, 5] == 0)
    scale = np.abs(exact).max(axis=0)
    scale[5] = 1.0
    assert np.all(np.abs(solution - exact).max(axis=0) <= 1e-8 * scale)


def test_scipy_cg_with_the_v_cycle_takes_the_same_iterations():
    """Down to 1e-6, before the single-precision products drift (ColumnMultigrid._conjugate_gradients)."""
    shape = (10, 17, 16)
    op = operator(shape, seed=9)
    hierarchy = multigrid.ColumnMultigrid(op.matrix, shape)
    rhs = top_lights(op, 1)
    _, iterations = hierarchy.solve(rhs, 1e-6)
    steps = []
    scipy.sparse.linalg.cg(op.matrix, rhs[:, 0], rtol=1e-6, atol=0.0, M=hierarchy.linear_operator(),
                           callback=steps.append)
    assert abs(len(steps) - int(iterations[0])) <= 1


def test_operator_solve_uses_the_multigrid_beyond_the_direct_size(monkeypatch):
    shape = (10, 12, 13)
    op = operator(shape, seed=10)
    rhs = top_lights(op, 3)
    direct = op.solve(rhs)
    monkeypatch.setattr(diffusion, "DIRECT_SOLVE_CELLS", 0)
    iterative = operator(shape, seed=10).solve(rhs, tolerance=1e-11)
    np.testing.assert_allclose(iterative, direct, rtol=1e-7, atol=1e-9 * np.abs(direct).max())


def test_a_tolerance_that_is_not_positive_is_refused():
    shape = (4, 12, 12)
    op = operator(shape)
    with pytest.raises(ValueError, match="tolerance"):
        multigrid.ColumnMultigrid(op.matrix, shape).solve(top_lights(op, 1), 0.0)


def test_a_good_initial_guess_saves_iterations_and_a_bad_one_is_ignored():
    shape = (8, 24, 22)
    op = operator(shape, seed=1)
    solver = multigrid.ColumnMultigrid(op.matrix, shape)
    b = top_lights(op, 3)
    cold, cold_iterations = solver.solve(b, 1e-8)
    exact = scipy.sparse.linalg.spsolve(op.matrix.tocsc(), b)
    rng = np.random.default_rng(3)
    near = exact * (1.0 + 1e-3 * rng.standard_normal(exact.shape))
    warm, warm_iterations = solver.solve(b, 1e-8, initial=near)
    assert np.all(warm_iterations < cold_iterations)
    residual = np.linalg.norm(op.matrix @ warm - b, axis=0)
    assert np.all(residual <= 1e-8 * np.linalg.norm(b, axis=0))
    _, exact_iterations = solver.solve(b, 1e-8, initial=exact)
    assert np.all(exact_iterations == 0)
    far, far_iterations = solver.solve(b, 1e-8, initial=1e3 * rng.standard_normal(b.shape))
    assert np.array_equal(far_iterations, cold_iterations) and np.array_equal(far, cold)  # started from 0
    with pytest.raises(ValueError, match="initial"):
        solver.solve(b, 1e-8, initial=near[:, :2])
