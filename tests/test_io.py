"""Readers and writers of sssfab.io: round trips, every rejected input, atomic writes."""

import json

import numpy as np
import OpenEXR
import pytest
from sssfab import io
from sssfab.material import Material

SIZE = 48
ATTRIBUTES = {"pitch_mm": 0.1, "power_r": 1.5, "power_g": 2.0, "power_b": 0.5, "eta": 1.5, "material": "wax"}


def spot_image(size=SIZE, centre=None, width_px=3.0):
    """A smooth, positive spot [size, size, 3] peaked at ``centre`` (x, y), default the image centre."""
    cx, cy = centre if centre is not None else ((size - 1) / 2 + 0.3, (size - 1) / 2 - 0.2)
    ys, xs = np.mgrid[0:size, 0:size]
    r2 = (xs - cx) ** 2 + (ys - cy) ** 2
    base = 1.0 / (1.0 + r2 / width_px**2) ** 1.5
    return np.stack([base, 0.8 * base, 0.5 * base], axis=-1)


def write_raw(path, image, **overrides):
    """A spot file written without validation, with ATTRIBUTES changed or removed (value None)."""
    attributes = {k: v for k, v in dict(ATTRIBUTES, **overrides).items() if v is not None}
    io.write_exr(path, image, attributes)
    return path


def assert_names(error, *words):
    message = str(error.value)
    for word in words:
        assert str(word) in message, f"{word!r} not in {message!r}"


def test_spot_measurement_round_trip(tmp_path):
    path = tmp_path / "wax.exr"
    image = spot_image()
    io.write_spot_measurement(path, image, pitch_mm=0.1, power=[1.5, 2.0, 0.5], eta=1.5, name="wax")
    spot = io.read_spot_measurement(path)
    assert spot.path == path and spot.name == "wax"
    assert spot.pitch_mm == 0.1 and spot.eta == 1.5
    np.testing.assert_array_equal(spot.power, [1.5, 2.0, 0.5])
    np.testing.assert_allclose(spot.image, image, rtol=1e-7)
    assert spot.image.dtype == np.float64 and spot.image.shape == (SIZE, SIZE, 3)
    x, y = spot.spot_centre()
    assert abs(x - (SIZE - 1) / 2 - 0.3) < 0.05 and abs(y - (SIZE - 1) / 2 + 0.2) < 0.05


def test_exr_round_trip_keeps_attributes(tmp_path):
    path = tmp_path / "image.exr"
    image = np.random.default_rng(0).random((5, 7, 3))
    io.write_exr(path, image, {"comment": "hello", "count": 3, "scale": 0.25})
    read, header = io.read_exr(path)
    np.testing.assert_allclose(read, image, rtol=1e-7)
    assert header["comment"] == "hello" and header["count"] == 3 and header["scale"] == 0.25


def test_read_exr_accepts_interleaved_rgb(tmp_path):
    path = tmp_path / "interleaved.exr"
    image = np.random.default_rng(1).random((4, 6, 3)).astype(np.float32)
    OpenEXR.File({}, {"RGB": image}).write(str(path))
    read, _ = io.read_exr(path)
    np.testing.assert_array_equal(read, image)


def test_sidecar_yaml_takes_precedence(tmp_path):
    path = write_raw(tmp_path / "wax.exr", spot_image(), pitch_mm=None, power_g=-1.0)
    (tmp_path / "wax.exr.yaml").write_text("pitch_mm: 0.123456789\npower_g: 3.0\nmaterial: beeswax\n")
    spot = io.read_spot_measurement(path)
    assert spot.pitch_mm == 0.123456789 and spot.name == "beeswax"
    np.testing.assert_array_equal(spot.power, [1.5, 3.0, 0.5])


def test_sidecar_errors_name_the_sidecar(tmp_path):
    path = write_raw(tmp_path / "wax.exr", spot_image())
    sidecar = tmp_path / "wax.yaml"
    sidecar.write_text("pitch: 0.1\n")
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, sidecar, "pitch")
    sidecar.write_text("pitch_mm: 0\n")
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, sidecar, "pitch_mm", "positive")


def test_material_name_defaults_to_file_stem(tmp_path):
    path = write_raw(tmp_path / "jade.exr", spot_image(), material=None)
    assert io.read_spot_measurement(path).name == "jade"


def test_missing_file(tmp_path):
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(tmp_path / "absent.exr")
    assert_names(error, "absent.exr", "no such file")


def test_not_an_exr(tmp_path):
    path = tmp_path / "text.exr"
    path.write_text("not an image")
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "not an OpenEXR file")


@pytest.mark.parametrize("key", ["pitch_mm", "power_r", "power_g", "power_b", "eta"])
def test_missing_metadata(tmp_path, key):
    path = write_raw(tmp_path / "spot.exr", spot_image(), **{key: None})
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "missing", key)


def test_every_missing_metadata_key_is_named(tmp_path):
    path = write_raw(tmp_path / "spot.exr", spot_image(), pitch_mm=None, power_g=None, eta=None)
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "missing pitch_mm, power_g, eta")


@pytest.mark.parametrize("fraction", [0.99, 0.5, 0.05])
def test_truncated_exr_says_so(tmp_path, fraction):
    path = write_raw(tmp_path / "spot.exr", np.random.default_rng(0).random((128, 128, 3)))
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "truncated")


@pytest.mark.parametrize(
    "key, value, expected",
    [
        ("pitch_mm", 0.0, "positive"),
        ("pitch_mm", -0.1, "positive"),
        ("power_r", 0.0, "positive"),
        ("power_b", -2.0, "positive"),
        ("eta", 0.9, "refractive index"),
        ("pitch_mm", "0.1", "a number"),
    ],
)
def test_bad_metadata(tmp_path, key, value, expected):
    path = write_raw(tmp_path / "spot.exr", spot_image(), **{key: value})
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, key, expected)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_pixels(tmp_path, bad):
    path = tmp_path / "spot.exr"
    image = spot_image().astype(np.float32)
    image[3, 5, 1] = bad
    OpenEXR.File(dict(ATTRIBUTES), {name: image[..., c].copy() for c, name in enumerate("RGB")}).write(str(path))
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "pixels", "NaN or infinite", "x=5, y=3, channel G")


def test_negative_pixels(tmp_path):
    image = spot_image()
    image[2, 4, 2] = -1e-3
    image[10, 10, 0] = -1e-9  # within noise tolerance
    path = write_raw(tmp_path / "spot.exr", image)
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "pixels", "1 pixels below", "x=4, y=2, channel B")


def test_tiny_negative_noise_is_accepted(tmp_path):
    image = spot_image()
    image[0, 0, :] = -1e-7 * image[..., 0].max()
    assert io.read_spot_measurement(write_raw(tmp_path / "spot.exr", image)).image[0, 0, 0] < 0


def test_saturated_plateau(tmp_path):
    image = spot_image()
    image[..., 1] = np.minimum(image[..., 1], 0.5 * image[..., 1].max())
    path = write_raw(tmp_path / "spot.exr", image)
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "pixels", "channel G", "saturated")


def test_saturated_at_float16_maximum(tmp_path):
    path = write_raw(tmp_path / "spot.exr", np.minimum(spot_image() * 1e5, 65504.0))
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "pixels", "65504", "saturated")


def test_four_equal_peak_pixels_are_not_saturation(tmp_path):
    """A spot centred on a pixel corner has four equal brightest pixels."""
    image = spot_image(centre=((SIZE - 1) / 2, (SIZE - 1) / 2))
    io.read_spot_measurement(write_raw(tmp_path / "spot.exr", image))


@pytest.mark.parametrize("centre", [(6.0, 24.0), (24.0, 40.0)])
def test_off_centre_spot(tmp_path, centre):
    path = write_raw(tmp_path / "spot.exr", spot_image(centre=centre))
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "pixels", "off-centre", f"x={centre[0]:.1f}, y={centre[1]:.1f}")


def test_moderately_off_centre_spot_is_accepted(tmp_path):
    spot = io.read_spot_measurement(write_raw(tmp_path / "spot.exr", spot_image(centre=(30.0, 20.0))))
    assert abs(spot.spot_centre()[0] - 30.0) < 0.05


def test_dark_channel(tmp_path):
    image = spot_image()
    image[..., 2] = 0.0
    path = write_raw(tmp_path / "spot.exr", image)
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "channel B", "no positive value")


@pytest.mark.parametrize("channels", [("Y",), ("R", "G", "B", "A"), ("R", "G")])
def test_wrong_channels(tmp_path, channels):
    path = tmp_path / "spot.exr"
    plane = spot_image()[..., 0].astype(np.float32)
    OpenEXR.File(dict(ATTRIBUTES), {name: plane.copy() for name in channels}).write(str(path))
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "channels", "expected exactly R, G and B")


def test_image_too_small(tmp_path):
    path = write_raw(tmp_path / "spot.exr", spot_image(size=8))
    with pytest.raises(io.InputError) as error:
        io.read_spot_measurement(path)
    assert_names(error, path, "8 x 8")


def test_writer_refuses_what_the_reader_would(tmp_path):
    path = tmp_path / "spot.exr"
    with pytest.raises(io.InputError) as error:
        io.write_spot_measurement(path, spot_image(), pitch_mm=0.1, power=[1.0, 0.0, 1.0], eta=1.5, name="wax")
    assert_names(error, path, "power_g")
    with pytest.raises(io.InputError):
        io.write_spot_measurement(path, spot_image()[..., :2], pitch_mm=0.1, power=[1, 1, 1], eta=1.5, name="wax")
    assert list(tmp_path.iterdir()) == []


def test_atomic_path_renames_on_success_and_cleans_up_on_failure(tmp_path):
    target = tmp_path / "out" / "table.npz"
    with io.atomic_path(target) as temporary:
        assert temporary.suffix == ".npz" and temporary.parent == target.parent
        np.savez(temporary, a=np.arange(3))
    assert sorted(p.name for p in target.parent.iterdir()) == ["table.npz"]
    np.testing.assert_array_equal(np.load(target)["a"], np.arange(3))

    with pytest.raises(RuntimeError):
        with io.atomic_path(target) as temporary:
            np.savez(temporary, a=np.zeros(5))
            raise RuntimeError("interrupted")
    assert sorted(p.name for p in target.parent.iterdir()) == ["table.npz"]
    np.testing.assert_array_equal(np.load(target)["a"], np.arange(3))


def test_failed_writers_leave_nothing_behind(tmp_path):
    previous = tmp_path / "kept.json"
    io.write_json(previous, {"a": 1})
    with pytest.raises(TypeError):
        io.write_json(previous, {"a": object()})
    with pytest.raises(ValueError):
        io.write_json(tmp_path / "nan.json", {"a": float("nan")})
    bad = spot_image()
    bad[0, 0, 0] = np.nan
    with pytest.raises(io.InputError):
        io.write_exr(tmp_path / "bad.exr", bad, {})
    with pytest.raises(TypeError):
        io.write_exr(tmp_path / "bad.exr", spot_image(), {"attribute": [1, 2]})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.json"]
    assert io.read_json(previous) == {"a": 1}


def test_exr_writer_interrupted_midway_leaves_nothing(tmp_path, monkeypatch):
    class FailingFile:
        def __init__(self, header, channels):
            pass

        def write(self, path):
            with open(path, "wb") as half_written:
                half_written.write(b"v/1\x01 partial")
            raise OSError("disk full")

    monkeypatch.setattr(io.OpenEXR, "File", FailingFile)
    with pytest.raises(OSError):
        io.write_exr(tmp_path / "image.exr", spot_image(), {})
    assert list(tmp_path.iterdir()) == []


def test_json_round_trip_with_numpy(tmp_path):
    path = tmp_path / "data.json"
    io.write_json(path, {"array": np.arange(3.0), "scalar": np.float32(0.5), "int": np.int64(4), "path": tmp_path})
    assert io.read_json(path) == {"array": [0.0, 1.0, 2.0], "scalar": 0.5, "int": 4, "path": str(tmp_path)}
    assert path.read_text().startswith('{\n  "array"')


def test_read_json_errors(tmp_path):
    with pytest.raises(io.InputError) as error:
        io.read_json(tmp_path / "absent.json")
    assert_names(error, "absent.json", "no such file")
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(io.InputError) as error:
        io.read_json(broken)
    assert_names(error, broken, "not valid JSON")


def test_materials_round_trip(tmp_path):
    path = tmp_path / "materials.json"
    materials = [
        Material("marble", [0.0021, 0.0041, 0.0071], [2.19, 2.62, 3.00], 1.5, "measured marble.exr"),
        Material("skimmilk", [0.0014, 0.0025, 0.0142], [0.70, 1.22, 1.90]),
    ]
    io.write_materials(path, materials)
    assert io.read_materials(path) == materials
    assert json.loads(path.read_text())["materials"][1] == {
        "name": "skimmilk", "sigma_a": [0.0014, 0.0025, 0.0142], "sigma_s_prime": [0.7, 1.22, 1.9],
        "eta": 1.5, "source": "config",
    }


@pytest.mark.parametrize(
    "entry, words",
    [
        ({"name": "m", "sigma_a": [0.1, 0.1], "sigma_s_prime": [1, 1, 1]}, ["materials[0]", "sigma_a", "3"]),
        ({"name": "m", "sigma_a": [-0.1, 0.1, 0.1], "sigma_s_prime": [1, 1, 1]}, ["materials[0]", "sigma_a", ">= 0"]),
        ({"name": "m", "sigma_a": [0.1, 0.1, 0.1], "sigma_s_prime": [1, 0, 1]}, ["sigma_s_prime", "> 0"]),
        ({"name": "m", "sigma_a": [0.1, 0.1, 0.1]}, ["materials[0]", "missing", "sigma_s_prime"]),
        ({"name": "m", "sigma_a": [0.1] * 3, "sigma_s_prime": [1] * 3, "colour": "red"}, ["unknown", "colour"]),
        ({"name": "m", "sigma_a": [0.1] * 3, "sigma_s_prime": [1] * 3, "eta": 0.5}, ["'m'", "eta", "0.5"]),
    ],
)
def test_bad_materials_file(tmp_path, entry, words):
    path = tmp_path / "materials.json"
    path.write_text(json.dumps({"materials": [entry]}))
    with pytest.raises(io.InputError) as error:
        io.read_materials(path)
    assert_names(error, path, *words)


def test_materials_file_structure_and_duplicates(tmp_path):
    path = tmp_path / "materials.json"
    path.write_text(json.dumps([{"name": "m"}]))
    with pytest.raises(io.InputError) as error:
        io.read_materials(path)
    assert_names(error, path, "'materials'")
    entry = {"name": "m", "sigma_a": [0.1] * 3, "sigma_s_prime": [1] * 3}
    path.write_text(json.dumps({"materials": [entry, entry]}))
    with pytest.raises(io.InputError) as error:
        io.read_materials(path)
    assert_names(error, path, "duplicate", "'m'")
