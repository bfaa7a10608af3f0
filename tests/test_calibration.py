"""Calibration of basis materials from spot measurements: synthetic images of the fit's own model
(the machinery recovers what it models), and the shipped Monte Carlo samples (the physics)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from sssfab import io, render
from sssfab.beam_diffusion import beam_diffusion_profile
from sssfab.calibration import (
    BasisMaterials,
    CalibrationResult,
    CalibrationSettings,
    calibrate,
    calibrate_materials,
)
from sssfab.material import Material

# Jensen et al. (2001), measured coefficients (mm^-1, R G B) and the eta used with them
# (/work/shared/reference/jensen2001.csv); pitch (mm) chosen so that a 96 x 96 image spans
# from about one mean free path to a good part of 1 / sigma_tr in every channel.
JENSEN_2001 = {
    "marble": dict(sigma_s_prime=[2.19, 2.62, 3.00], sigma_a=[0.0021, 0.0041, 0.0071], eta=1.5, pitch_mm=0.2),
    "skimmilk": dict(sigma_s_prime=[0.70, 1.22, 1.90], sigma_a=[0.0014, 0.0025, 0.0142], eta=1.3, pitch_mm=0.3),
    "apple": dict(sigma_s_prime=[2.29, 2.39, 1.97], sigma_a=[0.0030, 0.0034, 0.046], eta=1.3, pitch_mm=0.2),
}
SIZE = 96
POWER = np.array([1.0, 2.0, 0.5])
# One count is this much R (mm^-2): about 4e5 counts in the brightest pixel, tens per pixel at the edge.
QUANTUM = 1e-6


def synthetic_spot(sigma_a, sigma_s_prime, eta, pitch_mm, size=SIZE, offset_px=(0.3, -0.2), quantum=None, seed=7,
                   supersample=8):
    """A spot image [size, size, 3]: each pixel the model's exitance averaged over its area, times POWER.

    The spot sits ``offset_px`` (x, y) from the image centre; with ``quantum``, each pixel is a Poisson
    count of quanta of ``quantum`` x POWER. A pixel is averaged over ``supersample`` x ``supersample``
    points, those within two pixels of the spot in polar coordinates about it (the model goes as 1 / r
    there: r R(r) is smooth in r).
    """
    centre = ((size - 1) / 2 + offset_px[0], (size - 1) / 2 + offset_px[1])
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    ys, xs = np.mgrid[0:size, 0:size]
    sub_x = xs[..., None, None] + offsets[:, None] - centre[0]
    sub_y = ys[..., None, None] + offsets[None, :] - centre[1]
    radius = np.hypot(sub_x, sub_y).ravel() * pitch_mm
    exitance = beam_diffusion_profile(sigma_a, sigma_s_prime, radius, eta)
    image = exitance.reshape(size, size, supersample**2, 3).mean(axis=2)
    r = (np.arange(1000) + 0.5) / 1000 * 3.0  # px: every point of a pixel within two pixels of the spot
    theta = (np.arange(1024) + 0.5) / 1024 * 2.0 * np.pi
    profile = beam_diffusion_profile(sigma_a, sigma_s_prime, r * pitch_mm, eta)
    for y, x in zip(*np.nonzero(np.hypot(xs - centre[0], ys - centre[1]) < 2.0)):
        inside = ((np.abs(centre[0] + np.outer(r, np.cos(theta)) - x) <= 0.5)
                  & (np.abs(centre[1] + np.outer(r, np.sin(theta)) - y) <= 0.5))
        weight = r * inside.sum(axis=1)
        image[y, x] = weight @ profile / weight.sum()
    image = image * POWER
    if quantum is not None:
        quanta = quantum * POWER
        image = np.random.default_rng(seed).poisson(image / quanta) * quanta
    return image


def measure(tmp_path, name, quantum=QUANTUM, **overrides):
    """Write a synthetic measurement of a Jensen et al. material with write_spot_measurement, read it back."""
    truth = dict(JENSEN_2001[name], **overrides)
    image = synthetic_spot(truth["sigma_a"], truth["sigma_s_prime"], truth["eta"], truth["pitch_mm"], quantum=quantum)
    path = tmp_path / f"{name}.exr"
    io.write_spot_measurement(path, image, pitch_mm=truth["pitch_mm"], power=POWER, eta=truth["eta"], name=name)
    return io.read_spot_measurement(path), truth


def relative_errors(material, truth):
    return (np.abs(material.sigma_s_prime / truth["sigma_s_prime"] - 1),
            np.abs(material.sigma_a / np.asarray(truth["sigma_a"]) - 1))


@pytest.mark.parametrize("name", sorted(JENSEN_2001))
def test_recovers_jensen_materials_from_noisy_measurement(tmp_path, name):
    spot, truth = measure(tmp_path, name)
    result = calibrate(spot)
    scattering_error, absorption_error = relative_errors(result.material, truth)
    assert np.all(scattering_error < 0.05), (result.material, scattering_error)
    assert np.all(absorption_error < 0.10), (result.material, absorption_error)
    assert result.material.name == name and result.material.eta == truth["eta"]
    assert result.material.source == f"measured {spot.path}" and result.source_path == spot.path
    assert np.all(result.relative_residual < 0.05)


SAMPLES = Path(__file__).resolve().parents[1] / "config" / "samples"


def sample_truth():
    """Ground truth of the shipped samples: the MATERIALS table of the script that made them."""
    spec = importlib.util.spec_from_file_location("make_measurements", SAMPLES / "make_measurements.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.MATERIALS


@pytest.mark.parametrize("name", ["white", "translucent", "red", "resin", "support"])
def test_recovers_monte_carlo_samples(name):
    """The shipped measurements are Monte Carlo transport plus camera noise (reduced albedo 0.95 to 0.998):
    sigma_s' within 2 % and sigma_a within 5 % of the values they were made from (measured: sigma_s' -1.5 to
    -0.4 %, sigma_a -1.7 to +0.8 %; with the dipole sigma_s' was -4.5 to +1.6 %, sigma_a -4.1 to +3.2 %)."""
    sigma_s_prime, sigma_a, _, _ = sample_truth()[name]
    result = calibrate(io.read_spot_measurement(SAMPLES / "measurements" / f"{name}.exr"))
    scattering_error, absorption_error = relative_errors(result.material, {"sigma_s_prime": sigma_s_prime,
                                                                           "sigma_a": sigma_a})
    assert np.all(scattering_error < 0.02), (name, result.material.sigma_s_prime, scattering_error)
    assert np.all(absorption_error < 0.05), (name, result.material.sigma_a, absorption_error)


@pytest.mark.parametrize("name", sorted(JENSEN_2001))
def test_noiseless_measurement_fits_within_one_percent(tmp_path, name):
    spot, truth = measure(tmp_path, name, quantum=None)
    result = calibrate(spot)
    scattering_error, absorption_error = relative_errors(result.material, truth)
    assert np.all(scattering_error < 0.01) and np.all(absorption_error < 0.01), (scattering_error, absorption_error)
    assert np.all(result.relative_residual < 1e-3)


def test_result_profiles_and_fit_range(tmp_path):
    spot, truth = measure(tmp_path, "marble")
    result = calibrate(spot, r_min_mfp=2.0, r_max_mm=6.0)
    assert isinstance(result, CalibrationResult)
    np.testing.assert_array_equal(result.measured.r, result.fitted.r)
    assert result.fit_range_mm.shape == (3, 2)
    mfp = result.material.mfp_mm
    assert np.all(result.fit_range_mm[:, 0] >= 2.0 * mfp) and np.all(result.fit_range_mm[:, 0] < 2.0 * mfp + 0.2)
    assert np.all(result.fit_range_mm[:, 1] <= 6.0) and np.all(result.fit_range_mm[:, 1] > 5.7)
    # The measured profile is the image over the power, azimuthally averaged: near the model there.
    inside = (result.measured.r > 1.0) & (result.measured.r < 6.0)
    expected = beam_diffusion_profile(truth["sigma_a"], truth["sigma_s_prime"], result.measured.r[inside], truth["eta"])
    np.testing.assert_allclose(result.measured.values[inside], expected, rtol=0.03)


def test_spot_off_image_centre_is_found(tmp_path):
    """An off-centre spot is found within 0.02 px (measured 0.008 and 0.017; the centroid of the peak's pixels
    alone was 0.030 and 0.078 off), and the fit from it is within 1 %."""
    truth = JENSEN_2001["apple"]
    image = synthetic_spot(truth["sigma_a"], truth["sigma_s_prime"], truth["eta"], truth["pitch_mm"],
                           offset_px=(-9.6, 7.25))
    spot = io.SpotMeasurement(tmp_path / "apple.exr", image, truth["pitch_mm"], POWER, truth["eta"], "apple")
    x, y = spot.spot_centre()
    assert abs(x - (47.5 - 9.6)) < 0.02 and abs(y - (47.5 + 7.25)) < 0.02
    scattering_error, absorption_error = relative_errors(calibrate(spot).material, truth)
    assert np.all(scattering_error < 0.01) and np.all(absorption_error < 0.01)


def test_too_few_samples_in_fit_range(tmp_path):
    spot, _ = measure(tmp_path, "marble", quantum=None)
    with pytest.raises(io.InputError) as error:
        calibrate(spot, r_max_mm=1.0)
    message = str(error.value)
    assert str(spot.path) in message and "channel R" in message and "at least 5" in message


@pytest.mark.parametrize("key, value", [("r_min_mfp", -1.0), ("r_max_mm", 0.0), ("noise_floor", "3")])
def test_bad_calibration_settings(tmp_path, key, value):
    spot, _ = measure(tmp_path, "marble", quantum=None)
    with pytest.raises(io.InputError) as error:
        calibrate(spot, **{key: value})
    assert key in str(error.value)


def test_materials_from_config(tmp_path):
    spot, truth = measure(tmp_path, "apple")
    entries = [
        {"name": "given", "sigma_a": [0.01, 0.02, 0.03], "sigma_s_prime": [1.0, 1.1, 1.2]},
        {"name": "fruit", "measurement": str(spot.path), "sigma_a": None, "sigma_s_prime": None},
        {"name": "glass", "sigma_a": [0.0, 0.0, 0.0], "sigma_s_prime": [0.1, 0.1, 0.1], "eta": 1.4},
    ]
    settings = CalibrationSettings.from_config({"r_min_mfp": 1.0, "r_max_mm": None})
    materials, results = calibrate_materials(BasisMaterials.from_config(entries), settings, eta=1.45)
    assert [m.name for m in materials] == ["given", "fruit", "glass"]
    assert materials[0] == Material("given", [0.01, 0.02, 0.03], [1.0, 1.1, 1.2], 1.45, "config")
    assert materials[2].eta == 1.4
    assert len(results) == 1 and results[0].material is materials[1]
    assert materials[1].eta == truth["eta"] and materials[1].source == f"measured {spot.path}"
    scattering_error, absorption_error = relative_errors(materials[1], truth)
    assert np.all(scattering_error < 0.05) and np.all(absorption_error < 0.10)
    assert calibrate_materials(BasisMaterials.from_config(entries[:1]), CalibrationSettings(), eta=1.5)[0][0].eta == 1.5


@pytest.mark.parametrize(
    "entries, settings, words",
    [
        ([{"name": "a", "sigma_a": [0.1] * 3, "sigma_s_prime": [1] * 3}], {"r_min": 1}, ["unknown key", "'r_min'"]),
        ([{"name": "a", "sigma_a": [0.1] * 3, "sigma_s_prime": [1] * 3, "g": 0.9}], {}, ["materials[0]", "'g'"]),
        ([{"name": "a", "measurement": "a.exr", "sigma_a": [0.1] * 3}], {}, ["materials[0]", "'sigma_a'"]),
        ([{"name": "a", "sigma_a": [0.1] * 3}], {}, ["materials[0]", "missing", "sigma_s_prime"]),
        ([{"name": "a", "sigma_a": [-0.1] * 3, "sigma_s_prime": [1] * 3}], {}, ["materials[0]", "sigma_a", ">= 0"]),
        ([{"sigma_a": [0.1] * 3, "sigma_s_prime": [1] * 3}], {}, ["materials[0]", "name"]),
        ([{"name": "a", "sigma_a": [0.1] * 3, "sigma_s_prime": [1] * 3}] * 2, {}, ["duplicate", "'a'"]),
        ([{"name": "a", "measurement": "absent.exr"}], {}, ["absent.exr", "no such file"]),
    ],
)
def test_materials_from_config_errors(entries, settings, words):
    with pytest.raises(io.InputError) as error:
        BasisMaterials.from_config(entries)
        CalibrationSettings.from_config(settings)
    for word in words:
        assert word in str(error.value)


def test_material_properties():
    marble = Material("marble", [0.0021, 0.0041, 0.0071], [2.19, 2.62, 3.00], 1.5)
    np.testing.assert_allclose(marble.sigma_t_prime, [2.1921, 2.6241, 3.0071])
    np.testing.assert_allclose(marble.sigma_tr, np.sqrt(3 * marble.sigma_a * marble.sigma_t_prime))
    np.testing.assert_allclose(marble.albedo, [2.19 / 2.1921, 2.62 / 2.6241, 3.00 / 3.0071])
    np.testing.assert_allclose(marble.mfp_mm, 1 / marble.sigma_t_prime)
    assert Material.from_dict(marble.to_dict()) == marble and hash(Material.from_dict(marble.to_dict())) == hash(marble)
    with pytest.raises(ValueError):
        marble.sigma_a[0] = 1.0


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(sigma_a=[-0.1, 0.1, 0.1]), ["sigma_a", ">= 0"]),
        (dict(sigma_a=[0.1, np.nan, 0.1]), ["sigma_a", "finite"]),
        (dict(sigma_a=[0.1, 0.1]), ["sigma_a", "3"]),
        (dict(sigma_a="much"), ["sigma_a"]),
        (dict(sigma_s_prime=[1.0, 0.0, 1.0]), ["sigma_s_prime", "> 0"]),
        (dict(sigma_s_prime=[1.0, np.inf, 1.0]), ["sigma_s_prime", "finite"]),
        (dict(eta=0.9), ["eta", "0.9", ">= 1"]),
        (dict(eta=float("nan")), ["eta"]),
    ],
)
def test_material_validation(kwargs, words):
    arguments = dict(name="wax", sigma_a=[0.1, 0.1, 0.1], sigma_s_prime=[1.0, 1.0, 1.0], eta=1.5)
    with pytest.raises(ValueError) as error:
        Material(**dict(arguments, **kwargs))
    for word in ["'wax'", *words]:
        assert word in str(error.value)


def test_plot_calibration_writes_png(tmp_path):
    spot, _ = measure(tmp_path, "marble")
    path = tmp_path / "plots" / "calibration.png"
    render.plot_calibration([calibrate(spot), calibrate(spot, r_max_mm=5.0)], path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    empty = tmp_path / "empty.png"
    render.plot_calibration([], empty)
    assert empty.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in path.parent.iterdir()) == ["calibration.png"]


def test_undetermined_absorption_is_reported(tmp_path, caplog):
    """Spectralon (Jensen et al. 2001: sigma_a = 0) drives the fitted sigma_a to its lower bound."""
    sigma_s_prime = [11.6, 20.4, 14.9]
    image = synthetic_spot([0.0, 0.0, 0.0], sigma_s_prime, 1.3, 0.2)
    spot = io.SpotMeasurement(tmp_path / "spectralon.exr", image, 0.2, POWER, 1.3, "spectralon")
    with caplog.at_level("WARNING", logger="sssfab.calibration"):
        material = calibrate(spot).material
    assert np.all(material.sigma_a < 1e-4)
    assert "sigma_a" in caplog.text and "does not determine it" in caplog.text
