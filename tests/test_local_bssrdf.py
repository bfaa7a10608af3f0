"""Local BSSRDFs on pixels: the classes of window offsets, the pixel-averaged profile, the SubEdit form, and the
window atlas files with their checks."""

import numpy as np
import pytest
from sssfab import io, optics
from sssfab.bssrdf import LocalBSSRDF, PixelProfiles, WindowClasses, pixel_windows
from sssfab.io import InputError

MARBLE = (np.array([0.0021, 0.0041, 0.0071]), np.array([2.19, 2.62, 3.00]))
SKIN = (np.array([0.032, 0.17, 0.48]), np.array([0.74, 0.88, 1.01]))


def dipole(material):
    return lambda r: optics.dipole_profile(*material, r, 1.5)


def test_window_classes_group_the_offsets_by_the_squares_symmetries():
    classes = WindowClasses.of(4)
    assert classes.count.sum() == 81 and len(classes.classes) == 15
    index = classes.index
    for symmetric in (index[::-1], index[:, ::-1], index.T):
        np.testing.assert_array_equal(symmetric, index)
    windows = np.random.default_rng(0).random((2, 3, 9, 9, 3))
    means = classes.class_means(windows)
    np.testing.assert_allclose(classes.window_of(means).sum(axis=(2, 3)), windows.sum(axis=(2, 3)))


def test_pixel_averaging_keeps_the_total_and_converges_in_its_quadrature(monkeypatch):
    """Averaged over pairs of pixels the profile keeps its integral (the window's sum times the pixel area is the
    dipole's total, beyond the window's reach), and finer quadrature changes it by far less than the pixel does."""
    classes = WindowClasses.of(60)
    windows = pixel_windows(dipole(SKIN), classes, 1.0)
    total = np.sum(windows * classes.count[:, None], axis=0)
    np.testing.assert_allclose(total, optics.dipole_total_reflectance(*SKIN), rtol=2e-3)
    near = WindowClasses.of(3)
    coarse = pixel_windows(dipole(MARBLE), near, 1.0)
    import sssfab.bssrdf as bssrdf

    monkeypatch.setattr(bssrdf, "NEAR_POINTS", 2 * bssrdf.NEAR_POINTS)
    monkeypatch.setattr(bssrdf, "FAR_POINTS", 3 * bssrdf.FAR_POINTS)
    fine = pixel_windows(dipole(MARBLE), near, 1.0)
    np.testing.assert_allclose(coarse, fine, rtol=2e-4)
    at_centre = optics.dipole_profile(*MARBLE, np.array([0.0]), 1.5)[0]
    assert np.all(coarse[0] < 0.6 * at_centre)  # the lit pixel averages the peak over its area


def test_the_factored_form_of_equal_profiles_is_their_window():
    profile = pixel_windows(dipole(MARBLE), WindowClasses.of(3), 1.0)
    profiles = PixelProfiles(np.broadcast_to(profile, (7, 8) + profile.shape).copy(), 1.0, 3)
    windows = profiles.windows().windows
    np.testing.assert_allclose(windows[3, 3], profiles.as_windows()[3, 3])
    assert np.all(windows[0, 0, :3] == 0) and np.all(windows[0, 0, :, :3] == 0)  # off the surface
    assert LocalBSSRDF(windows, 1.0).relative_error(windows) == 0.0


def test_an_atlas_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    profiles = PixelProfiles(rng.uniform(0.1, 1.0, (3, 4, len(WindowClasses.of(2).classes), 3)), 0.5, 2)
    target = profiles.windows()
    io.write_window_atlas(tmp_path / "target.exr", target.windows, 0.5, "windows")
    windows, pitch, form = io.read_window_atlas(tmp_path / "target.exr")
    assert (pitch, form) == (0.5, "windows")
    np.testing.assert_allclose(windows, target.windows, rtol=1e-6)
    io.write_window_atlas(tmp_path / "profiles.exr", profiles.as_windows(), 0.5, "profiles")
    windows, _, form = io.read_window_atlas(tmp_path / "profiles.exr")
    assert form == "profiles"
    np.testing.assert_allclose(PixelProfiles.from_windows(windows, 0.5).values, profiles.values, rtol=1e-6)


def atlas(tmp_path, image, **attributes):
    path = tmp_path / "atlas.exr"
    io.write_exr(path, image, attributes)
    return path


@pytest.mark.parametrize("image, attributes, words", [
    (np.ones((10, 10, 3)), {}, ["missing header attribute(s) pitch_mm, window, form"]),
    (np.ones((10, 10, 3)), {"pitch_mm": 1.0, "window": 1}, ["missing header attribute(s) form"]),
    (np.ones((10, 10, 3)), {"pitch_mm": 1.0, "window": 1, "form": "windows"}, ["10 x 10", "whole tiles of 3 x 3"]),
    (np.ones((9, 9, 3)), {"pitch_mm": -1.0, "window": 1, "form": "windows"}, ["pitch_mm", "positive"]),
    (np.ones((9, 9, 3)), {"pitch_mm": 1.0, "window": 1, "form": "pixels"}, ["form = 'pixels'"]),
    (np.where(np.arange(81).reshape(9, 9, 1) == 40, -1.0, 1.0) * np.ones((9, 9, 3)),
     {"pitch_mm": 1.0, "window": 1, "form": "windows"}, ["3 values below", "tile (y=1, x=1)", "offset (dy=0, dx=0)"]),
    (np.arange(81.0).reshape(9, 9, 1) * np.ones((9, 9, 3)) + 1, {"pitch_mm": 1.0, "window": 1, "form": "profiles"},
     ["not symmetric"]),
    (np.zeros((9, 9, 3)), {"pitch_mm": 1.0, "window": 1, "form": "windows"}, ["no positive value"]),
])
def test_a_bad_atlas_is_refused_naming_the_file_and_field(tmp_path, image, attributes, words):
    path = atlas(tmp_path, image, **attributes)
    with pytest.raises(InputError) as error:
        io.read_window_atlas(path)
    assert str(path) in str(error.value)
    for word in words:
        assert word in str(error.value)


def test_a_nan_in_an_atlas_is_refused(tmp_path):
    image = np.ones((9, 9, 3))
    image[4, 4, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        io.read_window_atlas(atlas(tmp_path, image, pitch_mm=1.0, window=1, form="windows"))
