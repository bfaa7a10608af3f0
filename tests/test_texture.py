"""The surface texture (Eq. 4): its least-squares update, the film's modulation, and the iteration with the volume."""

import numpy as np
import pytest
from sssfab import texture
from sssfab.bssrdf import window_gather
from sssfab.diffusion import Engine
from sssfab.material import Material
from sssfab.volume import Hardware, LayeredVolume

SETTINGS = texture.TextureSettings(enabled=True, t_min=0.2, tolerance=1e-4, max_rounds=4, iterations=2)


def smooth_windows(rng, shape, window):
    """Positive windows of a radial falloff times a smooth per-pixel brightness, zero off the surface."""
    ny, nx = shape
    dy, dx = np.mgrid[-window : window + 1, -window : window + 1]
    falloff = np.exp(-np.hypot(dy, dx))[None, None, :, :, None] * np.array([1.0, 0.8, 0.6])
    brightness = rng.uniform(0.5, 1.5, (ny, nx, 1, 1, 3))
    _, inside = window_gather(shape, window)
    return np.where(inside.reshape(ny, nx, 2 * window + 1, 2 * window + 1, 1), falloff * brightness, 0.0)


def test_the_film_modulation_and_its_inverse():
    rng = np.random.default_rng(0)
    windows = smooth_windows(rng, (5, 6), 2)
    film = rng.uniform(0.3, 1.0, (5, 6, 3))
    seen = texture.apply(windows, film)
    np.testing.assert_allclose(texture.modulated(seen, film), windows, rtol=1e-12)
    # the centre of each window is lit and seen through the same pixel of film: T^2
    np.testing.assert_allclose(seen[:, :, 2, 2], film**2 * windows[:, :, 2, 2])
    np.testing.assert_allclose(seen[1, 1, 2, 3], film[1, 1] * film[1, 2] * windows[1, 1, 2, 3])


def test_eq4_recovers_an_exact_texture():
    """A target that is exactly T* T* R': the update from a clear film converges to T*."""
    rng = np.random.default_rng(1)
    predicted = smooth_windows(rng, (6, 7), 3)
    truth = rng.uniform(0.3, 1.0, (6, 7, 3))
    target = texture.apply(predicted, truth)
    found = texture.update(target, predicted, np.ones((6, 7, 3)), t_min=0.2, sweeps=200)
    np.testing.assert_allclose(found, truth, rtol=1e-6)


def test_eq4_is_the_least_squares_minimum_of_eq3():
    """For a target no texture reaches, the update's fixed point has zero gradient of E(T) where it is not clipped."""
    rng = np.random.default_rng(2)
    predicted = smooth_windows(rng, (5, 5), 2)
    target = smooth_windows(rng, (5, 5), 2) * 0.6
    found = texture.update(target, predicted, np.ones((5, 5, 3)), t_min=0.05, sweeps=400)

    def energy(t):
        return float(np.sum((target - texture.apply(predicted, t)) ** 2))

    step = 1e-6
    free = (found > 0.05 + 1e-6) & (found < 1.0 - 1e-6)
    assert free.mean() > 0.5
    for index in zip(*np.nonzero(free)):
        bumped = found.copy()
        bumped[index] += step
        lowered = found.copy()
        lowered[index] -= step
        slope = (energy(bumped) - energy(lowered)) / (2 * step)
        assert abs(slope) < 1e-6 * np.sum(target**2)


def test_the_film_only_absorbs():
    """A target brighter than the volume anywhere asks for T > 1: the film stays clear there."""
    rng = np.random.default_rng(3)
    predicted = smooth_windows(rng, (4, 4), 1)
    found = texture.update(predicted * 1.5, predicted, np.ones((4, 4, 3)), t_min=0.2)
    np.testing.assert_array_equal(found, 1.0)
    found = texture.update(predicted * 1e-3, predicted, np.ones((4, 4, 3)), t_min=0.2)
    np.testing.assert_array_equal(found, 0.2)


class FixedVolume:
    """A depth objective whose volume does not move: its responses are fixed windows."""

    def __init__(self, predicted):
        self.predicted = predicted

    def responses(self, depths):
        return self.predicted


def test_the_iteration_converges_to_the_exact_texture_of_a_fixed_volume():
    rng = np.random.default_rng(4)
    predicted = smooth_windows(rng, (5, 6), 2)
    truth = rng.uniform(0.3, 1.0, (5, 6, 3))
    result = texture.iterate(lambda target: FixedVolume(predicted), np.zeros((5, 6, 4)),
                             texture.apply(predicted, truth), SETTINGS, lambda problem, depths: depths)
    assert np.max(np.abs(result.texture - truth)) < 0.02
    assert [entry["round"] for entry in result.rounds] == list(range(len(result.rounds)))
    assert result.rounds[-1]["relative_error"] < result.rounds[0]["relative_error"]


def test_the_texture_stage_finds_the_film_of_a_filmed_volume():
    """Target: a real two-layer volume seen through a known film. From that very volume, the stage recovers the
    film within 2 percent and the error through it falls by orders of magnitude."""
    materials = [Material("clear", [0.004, 0.006, 0.008], [0.9, 1.0, 1.1]),
                 Material("white", [0.01, 0.012, 0.015], [3.0, 3.1, 3.2])]
    hw = Hardware.from_config({"name": "test", "kind": "printer", "n_layers": 2, "min_layer_mm": 0.3,
                               "voxel_mm": [1.0, 1.0, 0.1], "volume_mm": [5.0, 5.0, 3.0]})
    ny = nx = 5
    y, x = np.mgrid[0:ny, 0:nx]
    boundaries = np.stack([np.zeros((ny, nx)), 1.0 + 0.1 * ((x + y) % 3), np.full((ny, nx), 3.0)], axis=-1)
    volume = LayeredVolume(("clear", "white"), np.broadcast_to(np.array([0, 1], np.int16), (ny, nx, 2)).copy(),
                           boundaries, (1.0, 1.0, 0.1))
    engine = Engine(simulation_z_growth=1.3)
    bare = engine.depth_objective(volume, materials, np.zeros((ny, nx, 5, 5, 3))).responses(boundaries)
    film = 0.4 + 0.5 * np.stack([x / (nx - 1), y / (ny - 1), (x + y) / (nx + ny - 2)], axis=-1)
    from sssfab.bssrdf import LocalBSSRDF
    from sssfab.mapping import MappingSettings

    target = LocalBSSRDF(texture.apply(bare, film), 1.0)
    mapping_settings = MappingSettings(method="ccsaq", max_iterations=2, max_evaluations=4, tolerance=1e-4,
                                       max_step_mm=0.5, line_search_steps=6)
    result = texture.texture_volume(engine, volume, materials, target, hw, SETTINGS, mapping_settings)
    np.testing.assert_allclose(result.texture, film, rtol=0.02)
    assert result.record["relative_error_with_film"] < 1e-3 * result.record["relative_error_volume"]
    assert result.record["relative_error_with_film"] == pytest.approx(target.relative_error(result.seen))
