"""The Monte Carlo check of the volume as made (sssfab.verification): the block it simulates, and its agreement
with the diffusion engine on a step volume, oriented (the mirrored volume disagrees), reciprocal."""

import numpy as np
import pytest
from sssfab import montecarlo, verification
from sssfab.bssrdf import window_gather
from sssfab.diffusion import Engine
from sssfab.diffusion.reference import Boundaries
from sssfab.material import Material
from sssfab.volume import LayeredVolume

WHITE = Material("white", np.array([0.01, 0.01, 0.02]), np.array([2.0, 2.0, 2.0]))
RED = Material("red", np.array([0.01, 0.3, 0.4]), np.array([1.0, 1.0, 1.0]))


def step_volume(nx=8, ny=6, thickness=4.0) -> LayeredVolume:
    """White over red: the white 0.5 mm deep where x < nx / 2, 2.0 mm beyond; columns of 1 mm, z step 0.1 mm."""
    top = np.where(np.arange(nx) < nx // 2, 0.5, 2.0)
    boundaries = np.zeros((ny, nx, 3))
    boundaries[..., 1], boundaries[..., 2] = top[None, :], thickness
    return LayeredVolume(("white", "red"), np.broadcast_to(np.array([0, 1], np.int16), (ny, nx, 2)).copy(),
                         boundaries, (1.0, 1.0, 0.1))


def settings(**values) -> verification.VerifySettings:
    return verification.VerifySettings.from_config(values)


def test_the_block_holds_the_material_at_each_voxel_centre_and_names_its_cut_faces():
    volume = step_volume()
    volume.boundaries[2, 5, 1] = 1.23  # off the 0.2 mm voxel faces: to the nearest, 1.2
    block = verification.block_of(volume, (7.0, 2.5), settings(extent_mm=2.0, depth_mm=3.0, voxel_mm=0.2))
    assert block.corner_mm == pytest.approx((5.0, 0.4)) and block.labels.shape == (15, 21, 15)  # x 5..8, y 0.4..4.6
    assert block.cut == (True, True, False, False, True, True)  # x reaches the volume's +x side at 8 mm
    assert block.boundary_shift_mm == pytest.approx(0.03)
    z = (np.arange(15) + 0.5) * 0.2
    for i, x in enumerate(5.0 + (np.arange(15) + 0.5) * 0.2):
        for j, y in enumerate(0.4 + (np.arange(21) + 0.5) * 0.2):
            column = volume.boundaries[int(y), int(x)]
            np.testing.assert_array_equal(block.labels[i, j], np.where(z < column[1], 1, 2))


def engine_windows(volume: LayeredVolume, window: int) -> np.ndarray:
    materials = [WHITE, RED]
    target = np.zeros(volume.materials.shape[:2] + (2 * window + 1, 2 * window + 1, 3))
    return Engine().depth_objective(volume, materials, target, Boundaries(eta=1.5)).responses(volume.boundaries)


def points_file(volume: LayeredVolume, predicted: np.ndarray, points) -> dict:
    ny, nx, side = predicted.shape[:3]
    _, on_surface = window_gather((ny, nx), (side - 1) // 2, [y * nx + x for y, x in points])
    at = tuple(np.array(points).T)
    return {"target": predicted[at], "predicted": predicted[at], "film": np.ones_like(predicted[at]),
            "on_surface": on_surface, "points": np.array(points), "pitch_mm": 1.0, "origin_mm": np.zeros(2)}


@pytest.mark.slow
def test_monte_carlo_of_a_step_agrees_with_the_engine_and_its_mirror_image_does_not():
    volume, window = step_volume(), 3
    windows = points_file(volume, engine_windows(volume, window), [(3, 3), (3, 4)])  # either side of the step
    check = settings(photons=20_000, extent_mm=20.0)
    checks, skipped = verification.verify(volume, [WHITE, RED], windows, check, seed=1)
    mirrored = LayeredVolume(volume.material_names, volume.materials, volume.boundaries[:, ::-1].copy(),
                             volume.voxel_mm)
    mirror, _ = verification.verify(mirrored, [WHITE, RED], windows, check, seed=1)
    assert not skipped
    for right, wrong in zip(checks, mirror):
        metrics = right.metrics
        # Measured: Eq. 5 0.020 and 0.034 (noise 0.002), the lit pixel's 10 to 20 % below diffusion's dominating.
        assert metrics["to_prediction"] < 0.05 and metrics["noise"] < 0.005
        # Window totals: within 2.6 to 6.5 % of the prediction; the mirrored volume's 9 to 29 % off (the
        # red base absorbs green and blue: 24 to 29 % there).
        totals = {name: np.array(values) for name, values in metrics["window_total"].items()}
        mirrored_total = np.array(wrong.metrics["window_total"]["monte_carlo"])
        assert np.all(np.abs(totals["monte_carlo"] / totals["predicted"] - 1) < 0.08)
        assert np.all(np.abs(mirrored_total[1:] / totals["predicted"][1:] - 1) > 0.2)
        assert metrics["cut_share"] == [0.0, 0.0, 0.0] and metrics["cut_faces"] == []
        faces = np.array(list(metrics["faces"].values()))
        assert np.all(faces.sum(axis=0) < 1.0) and np.all(faces >= 0)  # the rest is absorbed


@pytest.mark.slow
def test_monte_carlo_pixel_lights_are_reciprocal():
    """R(a -> b) = R(b -> a) (Helmholtz reciprocity) across the step, for any medium: a check of where the
    light enters and where it is tallied."""
    volume = step_volume()
    block = verification.block_of(volume, (4.0, 3.0), settings(extent_mm=10.0))
    coefficients = (np.array([WHITE.sigma_a, RED.sigma_a]), np.array([WHITE.sigma_s_prime, RED.sigma_s_prime]))
    edges_x, edges_y = np.arange(9.0), np.arange(7.0)
    a, b = (3, 3), (2, 4)  # (y, x) pixels: diagonal neighbours, the thin side and the thick one
    images = [montecarlo.simulate_pixel_light(block.labels, *coefficients, 1.5, block.voxel_mm,
                                              (x, y, x + 1.0, y + 1.0), edges_x, edges_y, 100_000, seed)
              for seed, (y, x) in enumerate((a, b))]
    forward, backward = images[0]["image"][b], images[1]["image"][a]
    error = np.hypot(images[0]["image_stderr"][b], images[1]["image_stderr"][a])
    assert np.all(np.abs(forward - backward) < 4 * error)
    assert np.all(error < 0.05 * forward)  # a test that can fail: the tallies resolve a 20 % asymmetry
