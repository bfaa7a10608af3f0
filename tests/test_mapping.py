"""Heterogeneous mapping (Sec. 4.2): the homogeneous fit, the initialisation, the constraints and their
projection, the optimisers on problems with known minima, and the checkpoint."""

import numpy as np
import pytest
from sssfab import factorize, gamut, io, mapping, samples
from sssfab.bssrdf import PixelProfiles
from sssfab.material import Material
from sssfab.targets import HomogeneousTarget
from sssfab.volume import Hardware, LayeredVolume

MATERIALS = [
    Material("white", [0.010, 0.012, 0.015], [3.0, 3.1, 3.2]),
    Material("translucent", [0.004, 0.006, 0.008], [0.9, 1.0, 1.1]),
    Material("red", [0.015, 0.20, 0.30], [1.8, 1.2, 1.0]),
]
MARBLE = (np.array([0.0021, 0.0041, 0.0071]), np.array([2.19, 2.62, 3.00]))


def hardware(kind="mill", thickness=4.0, minimum=0.3, layers=3, side=6.0):
    return Hardware.from_config({"name": "test", "kind": kind, "n_layers": layers, "min_layer_mm": minimum,
                                 "voxel_mm": [1.0, 1.0, 0.1], "volume_mm": [side, side, thickness]})


def settings(method, **changes):
    values = {"method": method, "max_iterations": 200, "max_evaluations": 400, "tolerance": 1e-12,
              "max_step_mm": 0.5, "line_search_steps": 8}
    return mapping.MappingSettings(**{**values, **changes})


def random_valid_depths(rng, shape, hw: Hardware):
    """Columns of three layers at least the minimal thickness, on no grid."""
    minimum, total = mapping.min_thickness_mm(hw), hw.volume_mm[2]
    cuts = np.sort(rng.uniform(0.0, total - 3 * minimum, shape + (2,)), axis=-1) + minimum * np.array([1.0, 2.0])
    return np.concatenate([np.zeros(shape + (1,)), cuts, np.full(shape + (1,), total)], axis=-1)


def homogeneous_profiles(material, shape, window=6):
    profile = samples.semi_infinite_profiles(*material, 1.5, 1.0, window)
    return PixelProfiles(np.broadcast_to(profile, shape + profile.shape).copy(), 1.0, window)


# --------------------------------------------------------------------------- the homogeneous fit


def test_the_homogeneous_fit_recovers_semi_infinite_materials_over_the_bounds():
    """Seeded random materials over the calibration's bounds (absorbing, clear, dense), one per pixel."""
    rng = np.random.default_rng(5)
    sigma_a = np.exp(rng.uniform(np.log(1e-3), np.log(2.0), (3, 4, 3)))
    sigma_s = np.exp(rng.uniform(np.log(0.3), np.log(30.0), (3, 4, 3)))
    values = samples.semi_infinite_profiles(sigma_a, sigma_s, 1.5, 1.0, 6)
    fit = mapping.fit_homogeneous(PixelProfiles(values, 1.0, 6), 1.5)
    assert np.max(fit.misfit) < 1e-3
    # the albedo-dependent profile fixes both coefficients where the pixel sees the diffusion length
    np.testing.assert_allclose(fit.sigma_s_prime, sigma_s, rtol=0.05)
    seen = np.sqrt(3.0 * sigma_a * (sigma_a + sigma_s)) * 6.0 > 0.3  # the window reaches 1/sigma_tr
    np.testing.assert_allclose(fit.sigma_a[seen], sigma_a[seen], rtol=0.05)


# --------------------------------------------------------------------------- initialisation


@pytest.fixture(scope="module")
def mill_gamut():
    hw = Hardware.from_config({"name": "test", "kind": "mill", "n_layers": 3, "min_layer_mm": 1.0,
                               "voxel_mm": [1.0, 1.0, 0.1], "volume_mm": [8.0, 8.0, 5.0]})
    section = {"cluster_tolerance": 0.01, "max_clusters": 2000, "n_k": 64}
    return gamut.build_gamut(MATERIALS, hw, gamut.GamutSettings.from_config(section), seed=0)


def test_a_homogeneous_target_initialises_to_the_homogeneous_stages_layout(mill_gamut, tmp_path):
    """The marble as a window atlas (its pixel-averaged profile at every pixel), through factorize and initialize."""
    query = gamut.HomogeneousSettings.from_config({})
    expected = gamut.map_homogeneous(mill_gamut, HomogeneousTarget.from_coefficients("marble", *MARBLE, 1.5), query)
    io.write_window_atlas(tmp_path / "marble.exr", homogeneous_profiles(MARBLE, (4, 5)).windows().windows, 1.0,
                          "windows")
    _, profiles, report = factorize.target_profiles(tmp_path / "marble.exr")
    assert report["relative_error"] < 1e-6
    initial = mapping.initialize(profiles, mill_gamut, query)
    layouts = initial.layouts.reshape(-1, *initial.layouts.shape[2:])
    assert np.all(layouts == layouts[0])
    # The same materials, boundaries within one z step: the window (6 mm) does not reach the marble's diffusion
    # length (8 mm), so the pixels' fit leaves sigma_a a flat direction, and the two layouts nearest the target
    # differ by 2e-5 in Eq. 5 (one z step of the middle boundary).
    found = [(int(m), int(s)) for m, s in layouts[0] if m >= 0]
    assert [m for m, _ in found] == [m for m, _ in expected.layout]
    assert max(abs(a - b) for (_, a), (_, b) in zip(found, expected.layout)) <= 1
    assert initial.sequence == tuple(MATERIALS[m].name for m, _ in expected.layout)
    assert initial.volume.boundaries[..., -1].max() == pytest.approx(5.0)


def test_a_printer_initialises_each_material_of_a_target_to_its_own_layout():
    """Left the marble, right skin, on a printer (a material per voxel): each side one layout, the two differ."""
    hw = Hardware.from_config({"name": "test", "kind": "printer", "n_layers": 3, "min_layer_mm": 1.0,
                               "voxel_mm": [1.0, 1.0, 0.1], "volume_mm": [6.0, 6.0, 5.0]})
    section = {"cluster_tolerance": 0.01, "max_clusters": 2000, "n_k": 64}
    printer = gamut.build_gamut(MATERIALS, hw, gamut.GamutSettings.from_config(section), seed=0)
    skin = (np.array([0.032, 0.17, 0.48]), np.array([0.74, 0.88, 1.01]))
    left, right = homogeneous_profiles(MARBLE, (4, 3)), homogeneous_profiles(skin, (4, 3))
    profiles = PixelProfiles(np.concatenate([left.values, right.values], axis=1), 1.0, 6)
    initial = mapping.initialize(profiles, printer, gamut.HomogeneousSettings.from_config({}))
    assert initial.sequence is None
    for side in (initial.layouts[:, :3], initial.layouts[:, 3:]):
        np.testing.assert_array_equal(side, np.broadcast_to(side[0, 0], side.shape))
    assert not np.array_equal(initial.layouts[0, 0], initial.layouts[0, -1])
    np.testing.assert_array_equal(initial.volume.materials[0, 0], initial.layouts[0, 0, :, 0])


# --------------------------------------------------------------------------- constraints


def test_the_projection_is_the_nearest_valid_column():
    """Against a brute-force quadratic programme per column (scipy's SLSQP) on random, partly invalid depths."""
    import scipy.optimize

    rng = np.random.default_rng(2)
    depths = np.concatenate([np.zeros((20, 1)), np.sort(rng.uniform(-1.0, 5.0, (20, 2)), axis=1),
                             np.full((20, 1), 4.0)], axis=1)[:, None, :]
    materials = np.broadcast_to(np.array([0, 1, 2], np.int16), (20, 1, 3))
    projected = mapping.project_columns(depths, materials, 0.5)
    for column in range(20):
        h = depths[column, 0, 1:3]
        constraints = [{"type": "ineq", "fun": lambda g: g[0] - 0.5}, {"type": "ineq", "fun": lambda g: g[1] - g[0] - 0.5},
                       {"type": "ineq", "fun": lambda g: 3.5 - g[1]}]
        best = scipy.optimize.minimize(lambda g: np.sum((g - h) ** 2), np.array([1.0, 2.0]), constraints=constraints,
                                       method="SLSQP", tol=1e-12).x
        np.testing.assert_allclose(projected[column, 0, 1:3], best, atol=1e-6)
    np.testing.assert_allclose(mapping.project_columns(projected, materials, 0.5), projected)
    assert np.all(np.diff(projected, axis=-1) >= 0.5 - 1e-12)


def test_quantised_depths_keep_the_constraints_and_a_broken_volume_is_refused_by_name():
    hw = hardware()
    rng = np.random.default_rng(3)
    depths = random_valid_depths(rng, (5, 6), hw)
    materials = np.broadcast_to(np.array([0, 1, 2], np.int16), (5, 6, 3)).copy()
    quantised = mapping.quantize(depths, materials, hw)
    assert np.max(np.abs(quantised - depths)) <= 0.1 + 1e-12
    volume = LayeredVolume(("a", "b", "c"), materials, quantised, (1.0, 1.0, 0.1))
    mapping.check_constraints(volume, hw)
    broken = quantised.copy()
    broken[2, 4, 2] = broken[2, 4, 1] + 0.2
    with pytest.raises(ValueError, match=r"minimal layer thickness: layer 1 of column \(y=2, x=4\)"):
        mapping.check_constraints(LayeredVolume(("a", "b", "c"), materials, broken, (1.0, 1.0, 0.1)), hw)
    off = quantised.copy()
    off[0, 0, 1] += 0.03
    with pytest.raises(ValueError, match=r"z grid: boundary 1 of column \(y=0, x=0\)"):
        mapping.check_constraints(LayeredVolume(("a", "b", "c"), materials, off, (1.0, 1.0, 0.1)), hw)


def test_stick_breaking_maps_the_box_onto_the_valid_columns_and_its_gradient_is_the_chain_rule():
    hw = hardware()
    rng = np.random.default_rng(4)
    materials = np.broadcast_to(np.array([0, 1, 2], np.int16), (3, 4, 3)).copy()
    materials[0, 0, 2] = -1  # a column of two layers
    depths = random_valid_depths(rng, (3, 4), hw)
    depths[0, 0, 2] = 4.0
    sticks = mapping.StickBreaking(materials, 4.0, 0.3)
    u = sticks.to_u(depths)
    assert np.all((u >= 0) & (u <= 1))
    np.testing.assert_allclose(sticks.to_depths(u, depths), depths, atol=1e-12)
    corners = sticks.to_depths(rng.integers(0, 2, u.size).astype(float), depths)
    assert np.all(np.diff(corners, axis=-1)[materials >= 0] >= 0.3 - 1e-12)
    weights = rng.standard_normal(depths.shape)

    def energy(v):
        return float(np.sum(weights * sticks.to_depths(v, depths) ** 2))

    analytic = sticks.gradient(u, 2.0 * weights * sticks.to_depths(u, depths))
    step = 1e-6
    numeric = np.array([(energy(u + step * e) - energy(u - step * e)) / (2 * step) for e in np.eye(u.size)])
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-8)


def test_the_step_limit_projection_is_the_nearest_volume_whose_boundaries_a_tool_can_follow():
    """Dykstra's projection against SLSQP on a 3 x 3 volume of rough boundaries; for the grid it keeps the
    limit exactly after quantisation."""
    import scipy.optimize

    hw = hardware(minimum=0.3)
    hw = Hardware(**{**hw.to_config(), "max_boundary_step_mm": 0.2})
    rng = np.random.default_rng(8)
    materials = np.broadcast_to(np.array([0, 1, 2], np.int16), (3, 3, 3)).copy()
    depths = random_valid_depths(rng, (3, 3), hw)
    constraints = mapping.Constraints.of(materials, hw)
    projected = constraints.project(depths)
    index = np.arange(depths.size).reshape(depths.shape)
    rows = []
    for axis in (0, 1):
        a, b = index.take(range(2), axis)[..., 1:3].ravel(), index.take(range(1, 3), axis)[..., 1:3].ravel()
        rows += [(i, j) for i, j in zip(a, b)]
    inner = index[..., 1:3].ravel()

    def full(g):
        out = depths.ravel().copy()
        out[inner] = g
        return out

    constraints_qp = [{"type": "ineq", "fun": lambda g: 0.2 - np.abs(np.subtract(*full(g)[np.array(rows)].T))}]
    for column in index[..., 0].ravel():
        top, middle, bottom, end = column, column + 1, column + 2, column + 3
        m = constraints.minimum  # 0.3 mm and the step limit's margin, 0.2 mm
        constraints_qp += [{"type": "ineq", "fun": lambda g, a=top, b=middle: full(g)[b] - full(g)[a] - m},
                           {"type": "ineq", "fun": lambda g, a=middle, b=bottom: full(g)[b] - full(g)[a] - m},
                           {"type": "ineq", "fun": lambda g, a=bottom, b=end: full(g)[b] - full(g)[a] - m}]
    best = scipy.optimize.minimize(lambda g: np.sum((g - depths.ravel()[inner]) ** 2), projected.ravel()[inner],
                                   constraints=constraints_qp, method="SLSQP", tol=1e-14, options={"maxiter": 500}).x
    np.testing.assert_allclose(projected.ravel()[inner], best, atol=1e-4)
    assert constraints.neighbour_violation(projected)[0] <= mapping.DYKSTRA_TOLERANCE_MM
    quantised = mapping.quantize(depths, materials, hw)
    mapping.check_constraints(LayeredVolume(("a", "b", "c"), materials, quantised, (1.0, 1.0, 0.1)), hw)
    rough = quantised.copy()
    rough[1, 1, 1] += 0.5
    broken = r"boundary step: boundary 1 of column \(y=[01], x=1\) differs from a neighbour's by 0.4000 mm"
    with pytest.raises(ValueError, match=broken):
        mapping.check_constraints(LayeredVolume(("a", "b", "c"), materials, rough, (1.0, 1.0, 0.1)), hw)
    with pytest.raises(ValueError, match="mapping.method = 'ccsaq' keeps only per-column constraints"):
        problem = QuadraticProblem(LayeredVolume(("a", "b", "c"), materials, quantised, (1.0, 1.0, 0.1)), depths,
                                   np.ones((3, 3, 2)))
        mapping.optimize(problem, quantised, hw, settings("ccsaq"))


# --------------------------------------------------------------------------- the optimisers


class QuadraticProblem:
    """E = sum w (h - h*)^2 over the free boundaries: the constrained minimum is known (the projection of h* in the
    w-metric, for w constant per column the Euclidean projection)."""

    def __init__(self, start: LayeredVolume, goal: np.ndarray, weight: np.ndarray):
        self.start, self.goal, self.weight = start, goal, weight
        self.target = goal
        self.norm = 1.0
        self.evaluations = {"objective": 0, "gradient": 0}

    def value(self, depths):
        self.evaluations["objective"] += 1
        return float(np.sum(self.weight * (depths - self.goal)[..., 1:-1] ** 2))

    def value_and_gradient(self, depths):
        self.evaluations["gradient"] += 1
        gradient = np.zeros_like(depths)
        gradient[..., 1:-1] = 2.0 * self.weight * (depths - self.goal)[..., 1:-1]
        return float(np.sum(self.weight * (depths - self.goal)[..., 1:-1] ** 2)), gradient


@pytest.mark.parametrize("method", mapping.METHODS)
def test_each_method_reaches_a_constrained_minimum(method):
    """Goals partly outside the constraints (layers thinner than the minimum): the minimum is their projection."""
    hw = hardware()
    rng = np.random.default_rng(6)
    materials = np.broadcast_to(np.array([0, 1, 2], np.int16), (4, 4, 3)).copy()
    goal = random_valid_depths(rng, (4, 4), hw)
    goal[:2, :, 2] = goal[:2, :, 1] + 0.1  # infeasible: the middle layer 0.1 mm
    start = LayeredVolume(("a", "b", "c"), materials, random_valid_depths(rng, (4, 4), hw), (1.0, 1.0, 0.1))
    weight = np.broadcast_to(rng.uniform(0.5, 2.0, (4, 4, 1)), (4, 4, 2))
    problem = QuadraticProblem(start, goal, weight)
    result = mapping.optimize(problem, start.boundaries, hw, settings(method))
    expected = mapping.project_columns(goal, materials, 0.3)
    np.testing.assert_allclose(result.depths, expected, atol=2e-3)
    assert result.history[-1]["E"] <= result.history[0]["E"]
    assert np.all(np.diff(result.depths, axis=-1) >= 0.3 - 1e-9)  # every iterate valid, the last one too


def test_the_paper_method_keeps_the_step_limit_and_reaches_the_projection_of_the_goal():
    hw = Hardware(**{**hardware().to_config(), "max_boundary_step_mm": 0.2})
    rng = np.random.default_rng(9)
    materials = np.broadcast_to(np.array([0, 1, 2], np.int16), (4, 4, 3)).copy()
    goal = random_valid_depths(rng, (4, 4), hw)  # rough: neighbours up to 3 mm apart
    constraints = mapping.Constraints.of(materials, hw)
    start = LayeredVolume(("a", "b", "c"), materials, constraints.project(np.full_like(goal, 0.0) + np.array(
        [0.0, 1.0, 2.0, 4.0])), (1.0, 1.0, 0.1))
    result = mapping.optimize(QuadraticProblem(start, goal, np.ones((4, 4, 2))), start.boundaries, hw,
                              settings("paper", max_iterations=1000, max_evaluations=2000))
    # the coupled faces make the last digits slow; in E the run ends within 1e-3 of the minimum
    minimum = QuadraticProblem(start, goal, np.ones((4, 4, 2))).value(constraints.project(goal))
    assert result.history[0]["E"] > 3.0 * minimum
    assert result.history[-1]["E"] - minimum < 1e-3 * minimum
    assert constraints.neighbour_violation(result.depths)[0] <= mapping.DYKSTRA_TOLERANCE_MM


def test_a_stopped_optimisation_resumes_from_its_checkpoint(tmp_path):
    hw = hardware()
    rng = np.random.default_rng(7)
    materials = np.broadcast_to(np.array([0, 1, 2], np.int16), (3, 3, 3)).copy()
    start = LayeredVolume(("a", "b", "c"), materials, random_valid_depths(rng, (3, 3), hw), (1.0, 1.0, 0.1))
    goal = random_valid_depths(rng, (3, 3), hw)
    checkpoint = tmp_path / "optimize.checkpoint.npz"
    config = settings("paper", max_iterations=6)
    first = mapping.optimize(QuadraticProblem(start, goal, np.ones((3, 3, 2))), start.boundaries, hw, config,
                             checkpoint=checkpoint, max_iterations=3)
    assert len(first.history) == 4 and checkpoint.is_file()
    resumed = mapping.optimize(QuadraticProblem(start, goal, np.ones((3, 3, 2))), start.boundaries, hw, config,
                               checkpoint=checkpoint)
    assert [entry["iteration"] for entry in resumed.history] == list(range(len(resumed.history)))
    assert resumed.history[:4] == first.history
    assert resumed.history[-1]["E"] < first.history[-1]["E"]
    assert sum(resumed.evaluations.values()) > sum(first.evaluations.values())
    other = settings("paper", max_iterations=6, max_step_mm=0.25)  # other settings: a fresh start
    fresh = mapping.optimize(QuadraticProblem(start, goal, np.ones((3, 3, 2))), start.boundaries, hw, other,
                             checkpoint=checkpoint, max_iterations=1)
    assert len(fresh.history) == 2


# --------------------------------------------------------------------------- a recoverable target


@pytest.mark.slow  # hundreds of diffusion evaluations
@pytest.mark.parametrize("method, evaluations", [("paper", 1500), ("ccsaq", 700)])
def test_a_target_made_by_a_known_volume_is_recovered_from_a_perturbed_start(method, evaluations):
    """The engine's responses of an 8 x 8 volume of three materials whose two inner boundaries vary smoothly (about
    0.8 and 1.8 mm deep, by up to 0.3 mm); the start: both flat, each column moved at random by up to 0.3 mm.
    (Measured, one BLAS thread: the paper's method recovers 95 percent of the columns in 1500 evaluations, CCSAQ
    89 percent in 500, 91 in 600 and 92 in 700.)"""
    from sssfab.diffusion import Engine

    n, window = 8, 4
    hw = hardware(side=float(n))
    y, x = np.mgrid[0:n, 0:n]
    first = 0.8 + 0.3 * np.sin(2 * np.pi * x / n) * np.cos(2 * np.pi * y / n)
    second = 1.8 + 0.3 * np.cos(2 * np.pi * (x + y) / n)
    truth = np.stack([np.zeros((n, n)), first, second, np.full((n, n), 4.0)], axis=-1)
    names = ("translucent", "white", "red")
    materials = np.broadcast_to(np.array([0, 1, 2], np.int16), (n, n, 3)).copy()
    volume = LayeredVolume(names, materials, truth, (1.0, 1.0, 0.1))
    basis = [MATERIALS[1], MATERIALS[0], MATERIALS[2]]
    engine = Engine(simulation_z_growth=1.15)
    target = engine.depth_objective(volume, basis, np.zeros((n, n, 2 * window + 1, 2 * window + 1, 3))).responses(truth)
    start = truth.copy()
    start[..., 1], start[..., 2] = 0.8, 1.8
    start[..., 1:3] += np.random.default_rng(1).uniform(-0.3, 0.3, (n, n, 2))
    problem = engine.depth_objective(volume, basis, target)
    result = mapping.optimize(problem, start, hw, settings(method, max_iterations=10000, max_evaluations=evaluations,
                                                           line_search_steps=5))
    initial, final = result.history[0]["relative_error"], result.history[-1]["relative_error"]
    assert final < initial / 10.0
    recovered = np.all(np.abs(result.depths - truth)[..., 1:3] <= 0.1, axis=-1)
    assert recovered.mean() >= 0.9, (method, recovered.mean(), initial / final)
    assert sum(result.evaluations.values()) <= evaluations


def test_on_the_marble_sample_ccsaq_reaches_the_paper_methods_error_with_half_its_evaluations(mill_gamut):
    """The built-in marble at 8 x 8 pixels (W = 4) on the three materials in a 5 mm block, from its initialisation,
    on per-column constraints: both methods lower Eq. 5; ccsaq with half the paper method's evaluations ends at
    least as low."""
    from sssfab.diffusion import Engine

    sample = samples.sample_target("marble", (8, 8), 1.0, 4, seed=0, table_path="config/reference/jensen2001.csv",
                                   eta=1.5)
    target = sample.profiles.windows()
    initial = mapping.initialize(factorize.factorize(target), mill_gamut, gamut.HomogeneousSettings.from_config({})).volume
    basis = mapping.materials_of(initial, MATERIALS)
    engine = Engine(simulation_z_growth=1.3)
    hw = mill_gamut.hardware
    finals = {}
    for method, budget in (("paper", 40), ("ccsaq", 20)):
        problem = engine.depth_objective(initial, basis, target.windows)
        result = mapping.optimize(problem, initial.boundaries, hw, settings(method, max_evaluations=budget,
                                                                            line_search_steps=4))
        assert sum(result.evaluations.values()) <= budget
        finals[method] = (result.history[0]["relative_error"], result.history[-1]["relative_error"])
    print("marble 8 x 8, Eq. 5 initial -> final:", finals)
    assert all(final < first for first, final in finals.values())
    assert finals["ccsaq"][1] <= finals["paper"][1]
