"""The diffusion engine of the config: its section in the schema, the simulation grid, and the implementations."""

from pathlib import Path

import jsonschema
import numpy as np
import pytest
import yaml
from sssfab.diffusion import probing
from sssfab.diffusion import reference as diffusion
from sssfab.diffusion.engine import Engine
from sssfab.material import Material
from sssfab.volume import LayeredVolume, boundary_gradient

SCHEMA = Path(__file__).parents[1] / "workflow" / "schemas" / "config.schema.yaml"
MATERIALS = [Material("a", [0.05, 0.08, 0.1], [2.0, 1.6, 1.2]), Material("b", [0.3, 0.2, 0.4], [3.0, 2.5, 2.0])]


@pytest.fixture(scope="module")
def section_schema():
    return yaml.safe_load(SCHEMA.read_text())["properties"]["diffusion"]


def defaults(schema) -> dict:
    return {key: value["default"] for key, value in schema["properties"].items()}


def test_the_schema_defaults_are_the_engine_defaults(section_schema):
    assert Engine.from_config(defaults(section_schema)) == Engine()
    assert Engine.from_config({}) == Engine()


@pytest.mark.parametrize("key, value", [("implementation", "cuda"), ("device", "first"), ("precision", "half"),
                                        ("simulation_z_mm", 0), ("simulation_z_growth", 0.9),
                                        ("simulation_z_growth", 2.5), ("simulation_z_max_mm", 0), ("tolerance", 0.5),
                                        ("workers", 0), ("speed", 1)])
def test_the_schema_and_the_engine_refuse_bad_settings_naming_the_key(section_schema, key, value):
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({key: value}, section_schema)
    with pytest.raises(ValueError, match=key):
        Engine.from_config({key: value})


def two_layers(voxel_z=0.1) -> LayeredVolume:
    y, x = np.mgrid[0:6, 0:7]
    first = 0.6 + 0.1 * x
    boundaries = np.stack([np.zeros((6, 7)), first, np.full((6, 7), 2.0)], axis=-1)
    materials = np.broadcast_to(np.array([0, 1], dtype=np.int16), (6, 7, 2)).copy()
    return LayeredVolume(("a", "b"), materials, boundaries, (1.0, 0.8, voxel_z))


@pytest.mark.parametrize("simulation_z_mm, nz", [(None, 20), (0.25, 8), (0.3, 7)])
def test_the_simulation_grid_has_the_chosen_cell_depth(simulation_z_mm, nz):
    kappa, sigma_a, grid = Engine(simulation_z_mm=simulation_z_mm, simulation_z_growth=1.0).voxelise(two_layers(),
                                                                                                  MATERIALS)
    assert grid.shape == (nz, 6, 7) and kappa.shape == sigma_a.shape == (nz, 6, 7, 3)
    assert grid.spacing == pytest.approx((2.0 / nz, 0.8, 1.0))
    # The cells hold each material by its depth share: the column means are the layers' thickness-weighted ones.
    column = sigma_a[:, 0, 3]
    first = 0.6 + 0.1 * 3
    expected = (first * MATERIALS[0].sigma_a + (2.0 - first) * MATERIALS[1].sigma_a) / 2.0
    np.testing.assert_allclose(column.mean(axis=0), expected, rtol=1e-12)


def test_the_reference_engine_probes_to_its_tolerance():
    kappa, sigma_a, grid = Engine().voxelise(two_layers(0.2), MATERIALS)
    engine = Engine(tolerance=1e-2, workers=1)
    window = engine.window(kappa, sigma_a, grid)
    probed = engine.responses(kappa, sigma_a, grid, window)
    exact = diffusion.responses(kappa, sigma_a, grid, window)
    energy = exact.sum(axis=(2, 3))
    assert np.all(np.abs(probed - exact).sum(axis=(2, 3)) <= 1e-2 * energy)


@pytest.fixture(scope="module")
def double_device():
    """Skips where no OpenCL device with double precision is found."""
    pytest.importorskip("pyopencl")
    from sssfab.diffusion import opencl as diffusion_cl

    try:
        device = diffusion_cl.opencl_device()
    except RuntimeError as error:
        pytest.skip(str(error))
    if not diffusion_cl.supports_double(device):
        pytest.skip(f"{device.name} lacks cl_khr_fp64")
    return device


def test_the_opencl_engine_agrees_with_the_reference(double_device):
    kappa, sigma_a, grid = Engine().voxelise(two_layers(0.25), MATERIALS)
    reference, opencl = Engine(), Engine(implementation="opencl", precision="double")
    window = reference.window(kappa, sigma_a, grid)
    expected = reference.responses(kappa, sigma_a, grid, window)
    np.testing.assert_allclose(opencl.responses(kappa, sigma_a, grid, window), expected, rtol=1e-4)
    target = expected * 1.05
    value, d_kappa, d_sigma = opencl.objective_and_gradient(kappa, sigma_a, grid, target)
    exact = reference.objective_and_gradient(kappa, sigma_a, grid, target)
    assert value == pytest.approx(exact[0], rel=1e-4)
    np.testing.assert_allclose(d_kappa, exact[1], rtol=1e-4, atol=1e-4 * np.abs(exact[1]).max())
    np.testing.assert_allclose(d_sigma, exact[2], rtol=1e-4, atol=1e-4 * np.abs(exact[2]).max())


GREY = [Material("a", [0.05] * 3, [2.0] * 3), Material("b", [0.3] * 3, [3.0] * 3)]


def off_faces(volume: LayeredVolume, rng) -> LayeredVolume:
    """The volume with its inner boundaries moved off the cell faces (where the blend has a kink)."""
    boundaries = volume.boundaries.copy()
    boundaries[..., 1:-1] += rng.uniform(0.02, 0.08, boundaries[..., 1:-1].shape)
    return LayeredVolume(volume.material_names, volume.materials, boundaries, volume.voxel_mm)


@pytest.mark.parametrize("materials, adjoints, growth", [(MATERIALS, 3, 1.0), (GREY, 1, 1.0), (GREY, 1, 1.3)],
                         ids=["colour", "grey", "grey graded"])
def test_the_depth_gradient_matches_finite_differences(materials, adjoints, growth, monkeypatch):
    """Eq. 11 and 12 through the engine; grey materials tie the channels (one adjoint for all three),
    which must give the per-channel result; also on a graded simulation grid."""
    rng = np.random.default_rng(8)
    volume = off_faces(two_layers(0.25), rng)
    engine = Engine(tolerance=1e-2, workers=1, simulation_z_mm=0.1 if growth > 1 else None, simulation_z_growth=growth)
    kappa, sigma_a, grid = engine.voxelise(volume, materials)
    target = engine.responses(kappa, sigma_a, grid, engine.window(kappa, sigma_a, grid))
    target *= 1 + 0.1 * rng.standard_normal(target.shape)
    gradients = []  # what the probed gradient returns: one entry per adjoint field of a pattern
    original = probing.objective_and_gradient

    def counted(*args, **keywords):
        result = original(*args, **keywords)
        gradients.append(result[1].shape[-1])
        return result

    monkeypatch.setattr(probing, "objective_and_gradient", counted)
    value, gradient = engine.objective_and_depth_gradient(volume, materials, target)
    assert gradients == [adjoints]
    _, d_kappa, d_sigma = engine.objective_and_gradient(kappa, sigma_a, grid, target)
    np.testing.assert_allclose(gradient, boundary_gradient(volume, materials, grid.hz, d_kappa, d_sigma),
                               rtol=1e-9, atol=1e-12 * np.abs(gradient).max())

    def error(boundaries):
        moved = LayeredVolume(volume.material_names, volume.materials, boundaries, volume.voxel_mm)
        return engine.objective_and_gradient(*engine.voxelise(moved, materials), target)[0]

    assert value == pytest.approx(error(volume.boundaries), rel=1e-12)
    for _ in range(4):
        direction = np.zeros(volume.boundaries.shape)
        direction[..., 1:-1] = rng.standard_normal(direction[..., 1:-1].shape)
        step = 1e-6
        numeric = (error(volume.boundaries + step * direction) - error(volume.boundaries - step * direction)) / (2 * step)
        assert np.sum(gradient * direction) == pytest.approx(numeric, rel=1e-4)


def test_tied_channels_need_equal_coefficients_in_every_material():
    volume = two_layers(0.25)
    kappa, sigma_a, grid = Engine().voxelise(volume, MATERIALS)
    gradient = np.zeros(kappa.shape[:-1] + (1,))
    with pytest.raises(ValueError, match=r"channels \[0, 1, 2\] are tied"):
        boundary_gradient(volume, MATERIALS, grid.spacing[0], gradient, gradient, [[0, 1, 2]])


def test_the_window_is_computed_once_per_volume(monkeypatch):
    kappa, sigma_a, grid = Engine().voxelise(two_layers(0.25), MATERIALS)
    engine = Engine(tolerance=1e-2)
    calls = []
    original = probing.volume_window
    monkeypatch.setattr(probing, "volume_window", lambda *a: calls.append(1) or original(*a))
    window = engine.window(kappa, sigma_a, grid)
    engine.responses(kappa, sigma_a, grid, window)
    assert len(calls) == 1
    engine.window(kappa, 1.1 * sigma_a, grid)
    assert len(calls) == 2


@pytest.mark.parametrize("materials", [MATERIALS, GREY])
def test_the_opencl_depth_gradient_agrees_with_the_reference(materials, double_device):
    volume = off_faces(two_layers(0.25), np.random.default_rng(9))
    reference, opencl = Engine(), Engine(implementation="opencl", precision="double")
    kappa, sigma_a, grid = reference.voxelise(volume, materials)
    target = 1.05 * reference.responses(kappa, sigma_a, grid, reference.window(kappa, sigma_a, grid))
    value, gradient = opencl.objective_and_depth_gradient(volume, materials, target)
    expected_value, expected = reference.objective_and_depth_gradient(volume, materials, target)
    assert value == pytest.approx(expected_value, rel=1e-4)
    np.testing.assert_allclose(gradient, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


def test_a_graded_grid_grows_from_the_top_cell_to_the_deepest_and_fills_the_thickness():
    cells = Engine(simulation_z_growth=1.2, simulation_z_max_mm=0.5).z_cells(6.0, 0.1)
    assert cells.sum() == pytest.approx(6.0, rel=1e-12)
    scale = cells[0] / 0.1  # the one factor that makes them fill the thickness
    assert 0.9 < scale <= 1.0
    np.testing.assert_allclose(cells, scale * np.minimum(0.1 * 1.2 ** np.arange(len(cells)), 0.5), rtol=1e-12)
    kappa, sigma_a, grid = Engine(simulation_z_mm=0.25, simulation_z_growth=1.2).voxelise(two_layers(), MATERIALS)
    assert grid.shape[0] == len(grid.z_cells) == kappa.shape[0] and grid.hz.sum() == pytest.approx(2.0)
    # Every cell holds its materials by their depth share: the column's mean is the thickness-weighted one.
    column = np.sum(sigma_a[:, 0, 3] * grid.hz[:, None], axis=0) / 2.0
    first = 0.6 + 0.1 * 3
    np.testing.assert_allclose(column, (first * MATERIALS[0].sigma_a + (2.0 - first) * MATERIALS[1].sigma_a) / 2.0,
                               rtol=1e-12)
