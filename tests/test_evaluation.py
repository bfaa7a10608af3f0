"""The evaluation (sssfab.evaluation): its lights against independent limits, E_r, the gamut placement, the
settings' checks and the metrics of a small evaluation."""

import numpy as np
import pytest
from sssfab import bssrdf, config, evaluation, evaluation_plots, optics, render
from sssfab.bssrdf import LocalBSSRDF, WindowClasses, pixel_windows, window_gather
from sssfab.gamut import GamutMap
from sssfab.mapping import HomogeneousFit
from sssfab.material import Material
from sssfab.targets import HomogeneousTarget, TargetSpec
from sssfab.volume import LayeredVolume

SETTINGS = evaluation.EvaluationSettings.from_config({})


def random_windows(ny=7, nx=9, window=3, seed=0):
    """Positive windows, 0 off the surface."""
    rng = np.random.default_rng(seed)
    side = 2 * window + 1
    _, inside = window_gather((ny, nx), window)
    values = rng.uniform(0.1, 1.0, (ny * nx, side, side, 3)) * inside[..., None]
    return values.reshape(ny, nx, side, side, 3)


def test_a_spot_renders_its_pixel_window():
    windows, pitch = random_windows(), 0.5
    y, x = 2, 6
    (image,) = bssrdf.images(windows, evaluation.spot((7, 9), (y, x), pitch).irradiance[None], pitch)
    for dy in range(-3, 4):
        for dx in range(-3, 4):
            if 0 <= y + dy < 7 and 0 <= x + dx < 9:
                np.testing.assert_allclose(image[y + dy, x + dx], windows[y, x, 3 + dy, 3 + dx], rtol=1e-12)
    assert np.count_nonzero(image.sum(axis=-1)) == np.count_nonzero(windows[y, x].sum(axis=-1))


def test_uniform_light_is_the_diffuse_render_and_a_line_the_sum_of_its_spots():
    windows, pitch = random_windows(), 0.5
    uniform, line = bssrdf.images(windows, np.stack([np.ones((7, 9)), evaluation.line((7, 9), 4, pitch).irradiance]),
                                      pitch)
    np.testing.assert_allclose(uniform, render.diffuse_image(windows, pitch), rtol=1e-12)
    spots = bssrdf.images(windows, np.stack([evaluation.spot((7, 9), (y, 4), pitch).irradiance for y in range(7)]),
                              pitch)
    np.testing.assert_allclose(line, spots.sum(axis=0), rtol=1e-12)


def test_uniform_light_on_a_homogeneous_medium_is_its_total_diffuse_reflectance_away_from_the_edges():
    sigma_a, sigma_s, eta, pitch, window = np.array([0.5, 0.8, 1.2]), np.array([2.0, 2.5, 3.0]), 1.5, 0.5, 10
    classes = WindowClasses.of(window)
    values = pixel_windows(lambda r: optics.dipole_profile(sigma_a, sigma_s, r, eta), classes, pitch)
    n = 2 * window + 5
    windows = np.broadcast_to(classes.window_of(values), (n, n, 2 * window + 1, 2 * window + 1, 3))
    (image,) = bssrdf.images(np.ascontiguousarray(windows), np.ones((1, n, n)), pitch)
    centre = image[window + 2, window + 2]  # its whole window lies on the surface
    np.testing.assert_allclose(centre, optics.dipole_total_reflectance(sigma_a, sigma_s, eta), rtol=2e-3)


def test_the_disc_lights_the_pixels_within_its_radius():
    light = evaluation.disc((9, 9), 2.0, 1.0)
    assert light.irradiance[4, 4] == 1.0 and light.irradiance.sum() == 13  # |(dy, dx)| <= 2 pixels
    assert set(np.unique(light.irradiance)) == {0.0, 1.0}


def test_e_r_of_identical_renders_is_zero_and_of_scaled_ones_the_square_of_the_scale_minus_one():
    windows, pitch = random_windows(), 0.5
    _, scan = evaluation.line_scan(windows, pitch, 2)
    assert scan.shape == (5, 7, 9, 3)
    assert evaluation.scan_error(scan, scan)[0] == 0.0
    e_r, channels = evaluation.scan_error(scan, 0.8 * scan)
    assert e_r == pytest.approx(0.04) and channels == pytest.approx([0.04] * 3)


def grid_map(inside_cell):
    """A 3 x 3 map over sigma_s' in {1, 2, 4}, sigma_a in {0.01, 0.1, 1} (mm^-1) with one cell in the gamut."""
    errors = np.ones((3, 3, 3))
    errors[:, inside_cell[0], inside_cell[1]] = 0.0
    return GamutMap(np.array([1.0, 2.0, 4.0]), np.array([0.01, 0.1, 1.0]), errors, 1e-4, np.ones((3, 3)),
                    np.zeros((1, 3)), np.zeros((1, 3)))


def test_the_target_pixels_fall_in_the_map_cells_they_are_drawn_in():
    gamut_map = grid_map((1, 1))
    sigma_s = np.array([[[2.2, 1.1, 5.0]]])
    sigma_a = np.array([[[0.09, 0.1, 0.1]]])
    on_map, inside = evaluation.gamut_cells(gamut_map, sigma_s, sigma_a)
    assert on_map.tolist() == [[[True, True, False]]]
    assert inside.tolist() == [[[True, False, False]]]  # sigma_s' 1.1 is nearest the cell of 1


def test_points_off_the_target_are_config_errors_before_any_job():
    settings = evaluation.EvaluationSettings.from_config({"points": [[1, 2], [6, 0]]})
    assert settings.shape_problems((6, 6)) == [
        "evaluate.points[1] = [6, 0] lies off the target's 6 x 6 pixels ([y, x], from 0)"]
    with pytest.raises(config.ConfigError):
        settings.points_of((6, 6))
    sample = TargetSpec.from_config({"preset": None, "sample": "marble", "size": [6, 6]})
    assert len(settings.target_problems(sample)) == 1
    assert SETTINGS.points_of((6, 6)) == ((3, 3), (1, 1), (4, 4))
    assert SETTINGS.points_of((1, 1)) == ((0, 0),)


def test_stage_times_read_the_benchmarks_and_tolerate_a_missing_one(tmp_path):
    (tmp_path / "gamut.tsv").write_text("s\th:m:s\tmax_rss\n12.5\t0:00:12\t100\n13.5\t0:00:13\t100\n")
    times = evaluation.stage_times({"gamut": tmp_path / "gamut.tsv", "calibrate": tmp_path / "missing.tsv"})
    assert times == {"calibrate": None, "gamut": 13.0}


def test_a_volume_that_is_its_target_evaluates_to_no_error():
    windows = LocalBSSRDF(random_windows(), 0.5)
    fit = HomogeneousFit(np.full((7, 9, 3), 0.1), np.full((7, 9, 3), 2.0), np.zeros((7, 9, 3)))
    result = evaluation.evaluate(windows, windows.windows, fit, grid_map((1, 1)), SETTINGS, {"as_made": 0.0},
                                 {"share": 0.0, "threshold": 0.25})
    metrics = result.metrics
    assert metrics["relative_error"] == {"as_made": 0.0}
    assert metrics["line_scan"]["E_r"] == 0.0 and list(metrics["line_scan"]["columns"]) == list(range(9))
    assert metrics["out_of_gamut"] == {"share": 0.0, "threshold": 0.25, "map_share_channels": pytest.approx([0, 0, 0]),
                                       "off_map_share": 0.0}
    assert metrics["lights"][0] == "uniform" and metrics["lights"][-1] == "disc of 4 mm radius"
    assert result.target_images.shape == (len(metrics["lights"]), 7, 9, 3)
    stacked = evaluation.stacked_renders(result)
    assert stacked.shape == (7 * len(metrics["lights"]), 18, 3)
    np.testing.assert_array_equal(stacked[:7, :9], stacked[:7, 9:])


def test_a_homogeneous_target_made_of_its_own_material_evaluates_to_the_mapping_error(tmp_path):
    material = Material("marble", np.array([0.08, 0.1, 0.12]), np.array([2.0, 2.5, 2.8]), 1.5)
    target = HomogeneousTarget.from_coefficients("marble", material.sigma_a, material.sigma_s_prime, 1.5)
    volume = LayeredVolume(("marble",), np.zeros((2, 2, 1), dtype=np.int16),
                           np.broadcast_to([0.0, 100.0], (2, 2, 2)).copy(), (1.0, 1.0, 0.1))
    settings = evaluation.EvaluationSettings.from_config({"image_px": 9})
    result = evaluation.evaluate_homogeneous(target, volume, [material], grid_map((1, 1)), settings,
                                             {"relative_error": 1e-3,
                                              "out_of_gamut": {"share": 0.0, "threshold": 0.25}})
    errors = result.metrics["relative_error"]
    assert errors["mapped"] == 1e-3 and errors["as_made"] < 1e-3 and errors["as_made_pixels"] < 1e-3
    # the fit finds the material on the map: sigma_s' 2 to 2.8, sigma_a 0.08 to 0.12 fall in the cell (2, 0.1)
    np.testing.assert_allclose(result.fit.sigma_a[0, 0], material.sigma_a, rtol=1e-3)
    assert result.metrics["out_of_gamut"]["share"] == 0.0
    for plot in (evaluation_plots.plot_renders, evaluation_plots.plot_errors, evaluation_plots.plot_profiles):
        plot(result, tmp_path / f"{plot.__name__}.png")
    evaluation_plots.plot_gamut(result, grid_map((1, 1)), [material], tmp_path / "gamut.png")
    assert all((tmp_path / name).stat().st_size > 0 for name in ("plot_renders.png", "gamut.png"))


def test_a_homogeneous_target_is_seen_through_the_users_film_over_the_patch_it_covers():
    material = Material("marble", np.array([0.08, 0.1, 0.12]), np.array([2.0, 2.5, 2.8]), 1.5)
    target = HomogeneousTarget.from_coefficients("marble", material.sigma_a, material.sigma_s_prime, 1.5)
    volume = LayeredVolume(("marble",), np.zeros((20, 20, 1), dtype=np.int16),
                           np.broadcast_to([0.0, 100.0], (20, 20, 2)).copy(), (1.0, 1.0, 0.1))
    texture = np.broadcast_to((0.5 + 0.02 * np.arange(20))[None, :, None], (20, 20, 3)).copy()
    settings = evaluation.EvaluationSettings.from_config({"image_px": 9})
    mapped = {"relative_error": 1e-3, "out_of_gamut": {"share": 0.0, "threshold": 0.25}}
    bare = evaluation.evaluate_homogeneous(target, volume, [material], grid_map((1, 1)), settings, mapped)
    seen = evaluation.evaluate_homogeneous(target, volume, [material], grid_map((1, 1)), settings, mapped, texture,
                                           (1.0, 1.0))
    assert seen.origin_mm == (5.5, 5.5)  # the 9 mm patch centred on the 20 mm top: pixel i over column 6 + i
    window = 8
    for dx in (-2, 0, 3):  # the light at patch pixel x = 4 (column 10), leaving at 4 + dx (column 10 + dx)
        factor = (0.5 + 0.02 * 10) * (0.5 + 0.02 * (10 + dx))
        np.testing.assert_allclose(seen.predicted[4, 4, window, window + dx],
                                   factor * bare.predicted[4, 4, window, window + dx], rtol=1e-12)
    errors = seen.metrics["relative_error"]
    assert errors["as_made_pixels_without_film"] == bare.metrics["relative_error"]["as_made_pixels"]
    assert errors["as_made_pixels"] > 0.1  # a film of 0.6 to 0.8 darkens the volume by a third or more
    points = evaluation.point_windows(seen)
    np.testing.assert_allclose(points["film"][0][window, window], (0.5 + 0.02 * (6 + seen.points[0][1])) ** 2)
