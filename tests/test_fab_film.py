"""The colour film: the ink calibration's reader and fit, the per-pixel inversion, the ink image."""

import importlib.util
import itertools
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize
from PIL import Image
from sssfab import io
from sssfab.fab import film

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "config" / "samples" / "film"
DENSITY = np.array([[1.2, 0.3, 0.05], [0.2, 1.1, 0.25], [0.05, 0.15, 0.9]])
BASE = np.array([0.05, 0.03, 0.06])
MODEL = film.InkModel(DENSITY, BASE, 0.0, 0.0)


def write_csv(path, rows, header="c,m,y,R,G,B"):
    path.write_text("\n".join([header] + [",".join(repr(float(v)) for v in row) for row in rows]) + "\n")
    return path


def patches(levels=(0.0, 0.5, 1.0)):
    coverage = np.array(list(itertools.product(levels, repeat=3)))
    return coverage, np.exp(-(BASE + coverage @ DENSITY))


def test_fit_recovers_the_densities_of_a_synthetic_calibration(tmp_path):
    coverage, transmission = patches()
    calibration = film.read_ink_calibration(write_csv(tmp_path / "inks.csv", np.hstack([coverage, transmission])))
    model = film.fit_ink_model(calibration)
    assert np.allclose(model.density, DENSITY, atol=1e-12) and np.allclose(model.base, BASE, atol=1e-12)
    assert model.residual_max < 1e-12


def test_fit_of_the_shipped_sample_is_near_its_documented_densities():
    spec = importlib.util.spec_from_file_location("make_ink_calibration", SAMPLE / "make_ink_calibration.py")
    maker = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(maker)
    model = film.fit_ink_model(film.read_ink_calibration(SAMPLE / "ink_calibration.csv"))
    assert np.allclose(model.density, maker.DENSITY, atol=0.02)
    assert np.allclose(model.base, maker.BASE, atol=0.01)
    assert model.residual_rms < 2 * maker.NOISE


def test_inversion_round_trips_reachable_transmissions():
    coverage = np.random.default_rng(0).uniform(0.0, 1.0, (500, 3))
    coverage[:10] = np.array(list(itertools.product((0.0, 1.0), repeat=3)) + [[0.0, 0.5, 1.0], [1.0, 0.3, 0.0]])
    found, residual = MODEL.coverage(MODEL.transmission(coverage))
    assert np.allclose(found, coverage, atol=1e-9)
    assert residual.max() < 1e-9


def test_unreachable_transmissions_get_the_nearest_mix():
    wanted = np.array([[0.01, 0.01, 0.01], [0.05, 1.0, 1.0], [1.0, 0.2, 0.9], [0.7, 0.3, 0.02]])
    found, residual = MODEL.coverage(wanted)
    assert np.all((found >= 0) & (found <= 1)) and np.all(residual > 1e-3)
    for target, mix, distance in zip(-np.log(wanted), found, residual):
        reference = scipy.optimize.lsq_linear(DENSITY.T, target, bounds=(0.0, 1.0), tol=1e-14, method="bvls")
        assert np.allclose(mix, reference.x, atol=1e-8)
        assert distance == pytest.approx(np.linalg.norm(DENSITY.T @ reference.x - target), rel=1e-9)


@pytest.mark.parametrize("edit, message", [
    (lambda rows: rows.__setitem__(2, "1.2,0,0,0.5,0.5,0.5"), r"row 3 \(line 4\), column c: coverage 1.2 outside"),
    (lambda rows: rows.__setitem__(0, "0,0,0,0.5,0,0.5"), r"row 1 \(line 2\), column G: transmission 0 not in"),
    (lambda rows: rows.__setitem__(4, "0,0,0,1.5,0.5,0.5"), r"row 5 \(line 6\), column R: transmission 1.5"),
    (lambda rows: rows.__setitem__(1, "0,0,x,0.5,0.5,0.5"), r"row 2 \(line 3\), column y: 'x' is not a number"),
    (lambda rows: rows.__setitem__(3, "0,0,0.5,0.5"), r"row 4 \(line 5\): 4 fields; expected 6"),
    (lambda rows: rows.__delitem__(slice(5, None)), "5 patches; expected at least 8"),
    (lambda rows: rows.__setitem__(slice(None), [f"0.5,{m},{y},0.5,0.5,0.5" for m in (0, 1) for y in (0, .5, 1)] * 2),
     "do not vary each ink independently"),
])
def test_bad_calibration_files_name_the_row(tmp_path, edit, message):
    coverage, transmission = patches()
    rows = [",".join(str(v) for v in row) for row in np.hstack([coverage, transmission])]
    edit(rows)
    path = tmp_path / "inks.csv"
    path.write_text("\n".join(["c,m,y,R,G,B"] + rows) + "\n")
    with pytest.raises(io.InputError, match=message) as error:
        film.read_ink_calibration(path)
    assert str(path) in str(error.value)


def test_bad_header_and_missing_file(tmp_path):
    coverage, transmission = patches()
    with pytest.raises(io.InputError, match=r"line 1: header \['c', 'm', 'k'"):
        film.read_ink_calibration(write_csv(tmp_path / "a.csv", np.hstack([coverage, transmission]), "c,m,k,R,G,B"))
    with pytest.raises(io.InputError, match="no such file"):
        film.read_ink_calibration(tmp_path / "missing.csv")


@pytest.fixture
def calibration(tmp_path):
    coverage, transmission = patches()
    return film.read_ink_calibration(write_csv(tmp_path / "inks.csv", np.hstack([coverage, transmission])))


def test_clear_texture_gives_a_film_without_ink(tmp_path, calibration):
    report = film.write_film(np.ones((30, 40, 3)), (0.1, 0.1), calibration, 600, tmp_path / "film.png")
    image = Image.open(tmp_path / "film.png")
    assert image.mode == "RGB" and np.all(np.asarray(image) == 255)
    assert report["ink_free"] and report["error"]["max"] < 1e-12 and report["out_of_gamut"]["pixels"] == 0
    assert report["film_transmission"] == pytest.approx(np.exp(-BASE).tolist(), rel=1e-9)


@pytest.mark.parametrize("dpi, size_mm", [(600, (4.0, 3.0)), (300, (25.0, 12.5)), (1200, (1.3, 2.2))])
def test_image_size_follows_the_dpi(tmp_path, calibration, dpi, size_mm):
    columns = (int(round(size_mm[1] / 0.1)), int(round(size_mm[0] / 0.1)))
    report = film.write_film(np.full(columns + (3,), 0.5), (0.1, 0.1), calibration, dpi, tmp_path / "film.png")
    image = Image.open(tmp_path / "film.png")
    expected = tuple(int(round(mm / 25.4 * dpi)) for mm in size_mm)
    assert image.size == expected == tuple(report["size_px"])
    assert image.info["dpi"] == pytest.approx((dpi, dpi), abs=0.01)
    assert np.allclose(report["size_mm"], size_mm, atol=25.4 / dpi / 2)


def test_ink_image_reproduces_the_texture(tmp_path, calibration):
    # Each column's inks are known; with nearest resampling every pixel must decode to its column's inks.
    rng = np.random.default_rng(1)
    coverage = rng.uniform(0.0, 1.0, (6, 8, 3))
    texture = MODEL.transmission(coverage)
    report = film.write_film(texture, (0.5, 0.5), calibration, 254, tmp_path / "film.png", interpolation="nearest")
    levels = np.asarray(Image.open(tmp_path / "film.png")).astype(float)
    assert levels.shape == (30, 40, 3)
    decoded = 1.0 - levels / 255.0
    # 254 dpi: 0.1 mm pixels, 5 per column; row 0 at y = Y.
    expected = coverage[::-1].repeat(5, axis=0).repeat(5, axis=1)
    assert np.abs(decoded - expected).max() <= 0.5 / 255 + 1e-12
    assert report["out_of_gamut"]["pixels"] == 0
    # The reported error is the 8-bit quantisation's, no more.
    bound = np.max(DENSITY.sum(axis=0)) * 0.5 / 255
    assert 0 < report["error"]["max"] <= bound


def test_linear_resampling_stays_between_neighbouring_columns():
    texture = np.ones((2, 2, 3))
    texture[:, 1] = 0.5
    resampled = film.film_texture(texture, (1.0, 1.0), 25.4 * 4)  # 4 pixels per column
    assert resampled.shape == (8, 8, 3)
    row = resampled[0, :, 0]
    assert np.all(row[:2] == 1.0) and np.all(row[-2:] == 0.5) and np.all(np.diff(row) <= 0)
    assert row[3] == pytest.approx(1.0 - 0.5 * (3.5 / 4 - 0.5), rel=1e-12)


@pytest.mark.parametrize("texture, message", [
    (np.zeros((3, 4, 3)), r"in \(0, 1\]"), (np.full((3, 4, 3), 1.5), r"in \(0, 1\]"),
    (np.ones((3, 4)), r"expected \[Ny, Nx, 3\]"),
])
def test_bad_textures_are_rejected(texture, message):
    with pytest.raises(ValueError, match=message):
        film.film_texture(texture, (0.1, 0.1), 600)
